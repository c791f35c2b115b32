"""Pinhole cameras and camera rigs (OpenCV axes: x right, y down, z forward).

A pixel (row i, col j) is sampled at image-plane point (j + 0.5, i + 0.5): pixel centres sit at half-integers,
so ``K @ [x/z, y/z, 1]`` gives continuous pixel coordinates whose integer part is the pixel index.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

__all__ = ["Camera", "CameraRig"]


@dataclass(frozen=True)
class Camera:
    """One pinhole camera.

    Attributes:
        K: [3,3] intrinsics, pixels.
        viewmat: [4,4] world->camera transform (OpenCV axes), metres.
        width, height: image size in pixels.
        name: a label (e.g. the dataset's camera id).
    """

    K: np.ndarray
    viewmat: np.ndarray
    width: int
    height: int
    name: str = ""


def _check_K(K: np.ndarray, i: int, where: str) -> None:
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{where}: K of camera {i} has non-finite values")
    if abs(K[0, 0]) < 1e-9 or abs(K[1, 1]) < 1e-9 or abs(np.linalg.det(K)) < 1e-12:
        raise ValueError(f"{where}: K of camera {i} is not invertible (fx={K[0, 0]}, fy={K[1, 1]})")
    if abs(K[2, 2] - 1.0) > 1e-6 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9:
        raise ValueError(f"{where}: K of camera {i} has a last row {K[2].tolist()}, expected [0, 0, 1]")


def _check_viewmat(V: np.ndarray, i: int, where: str) -> None:
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{where}: w2c of camera {i} has non-finite values")
    R = V[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: w2c of camera {i} has a rotation block that is not a proper rotation")
    if np.abs(V[3] - np.array([0, 0, 0, 1.0])).max() > 1e-6:
        raise ValueError(f"{where}: w2c of camera {i} has last row {V[3].tolist()}, expected [0, 0, 0, 1]")


@dataclass(frozen=True)
class CameraRig:
    """C cameras that share one image size.

    Attributes:
        Ks: [C,3,3] float64 intrinsics, pixels.
        viewmats: [C,4,4] float64 world->camera (OpenCV axes), metres.
        width, height: the shared image size, pixels.
        names: C labels.
    """

    Ks: np.ndarray
    viewmats: np.ndarray
    width: int
    height: int
    names: tuple[str, ...] = field(default=())

    @classmethod
    def from_arrays(cls, *, Ks, viewmats, width, height, names=None, where: str = "CameraRig") -> "CameraRig":
        """Build a rig; ``width``/``height`` may be ints or per-camera sequences (which must all agree).

        Raises ``ValueError`` for mismatched shapes, mixed image sizes, non-invertible K or a w2c whose rotation
        block is not a rotation. ``where`` names the source (a file) in the messages.
        """
        Ks = np.asarray(Ks, dtype=np.float64)
        viewmats = np.asarray(viewmats, dtype=np.float64)
        if Ks.ndim == 2:
            Ks = Ks[None]
        if viewmats.ndim == 2:
            viewmats = viewmats[None]
        if Ks.ndim != 3 or Ks.shape[1:] != (3, 3):
            raise ValueError(f"{where}: Ks has shape {Ks.shape}, expected [C,3,3]")
        if viewmats.ndim != 3 or viewmats.shape[1:] != (4, 4):
            raise ValueError(f"{where}: viewmats has shape {viewmats.shape}, expected [C,4,4]")
        C = Ks.shape[0]
        if viewmats.shape[0] != C:
            raise ValueError(f"{where}: {C} intrinsics but {viewmats.shape[0]} viewmats")
        ws = np.atleast_1d(np.asarray(width)).astype(np.int64)
        hs = np.atleast_1d(np.asarray(height)).astype(np.int64)
        if ws.size not in (1, C) or hs.size not in (1, C):
            raise ValueError(f"{where}: width/height must be one value or one per camera ({C})")
        if len(set(ws.tolist())) > 1 or len(set(hs.tolist())) > 1:
            sizes = sorted({(int(w), int(h)) for w, h in zip(np.broadcast_to(ws, C), np.broadcast_to(hs, C))})
            raise ValueError(
                f"{where}: all cameras of a rig must share one image size, got {sizes}; resize the images or split the "
                "rig"
            )
        W, H = int(ws[0]), int(hs[0])
        if W <= 0 or H <= 0:
            raise ValueError(f"{where}: image size {W}x{H} is not positive")
        for i in range(C):
            _check_K(Ks[i], i, where)
            _check_viewmat(viewmats[i], i, where)
        if names is None:
            names = tuple(f"cam{i:02d}" for i in range(C))
        names = tuple(str(n) for n in names)
        if len(names) != C:
            raise ValueError(f"{where}: {len(names)} names for {C} cameras")
        return cls(Ks=Ks, viewmats=viewmats, width=W, height=H, names=names)

    @classmethod
    def from_cameras(cls, cameras: list[Camera]) -> "CameraRig":
        """Build a rig from :class:`Camera` objects (mixed sizes are refused)."""
        return cls.from_arrays(
            Ks=np.stack([c.K for c in cameras]) if cameras else np.zeros((0, 3, 3)),
            viewmats=np.stack([c.viewmat for c in cameras]) if cameras else np.zeros((0, 4, 4)),
            width=[c.width for c in cameras] or [1],
            height=[c.height for c in cameras] or [1],
            names=[c.name or f"cam{i:02d}" for i, c in enumerate(cameras)],
        )

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return self.Ks.shape[0]

    @property
    def count(self) -> int:
        return self.Ks.shape[0]

    def __getitem__(self, i: int) -> Camera:
        return Camera(K=self.Ks[i], viewmat=self.viewmats[i], width=self.width, height=self.height, name=self.names[i])

    def subset(self, indices) -> "CameraRig":
        """A rig of the cameras at ``indices`` (order kept)."""
        idx = [int(i) for i in indices]
        return CameraRig(
            Ks=self.Ks[idx],
            viewmats=self.viewmats[idx],
            width=self.width,
            height=self.height,
            names=tuple(self.names[i] for i in idx),
        )

    @property
    def cam_to_world(self) -> np.ndarray:
        """[C,4,4] camera->world transforms."""
        return np.linalg.inv(self.viewmats)

    @property
    def centers(self) -> np.ndarray:
        """[C,3] camera centres, metres, world."""
        R = self.viewmats[:, :3, :3]
        t = self.viewmats[:, :3, 3]
        return -np.einsum("cji,cj->ci", R, t)

    def resized(self, factor: float) -> "CameraRig":
        """The same rig at ``factor`` times the resolution (K scaled about the pixel-corner origin)."""
        W = max(1, int(round(self.width * factor)))
        H = max(1, int(round(self.height * factor)))
        sx, sy = W / self.width, H / self.height
        Ks = self.Ks.copy()
        Ks[:, 0, :] *= sx
        Ks[:, 1, :] *= sy
        Ks[:, 2, :] = [0.0, 0.0, 1.0]
        return CameraRig(Ks=Ks, viewmats=self.viewmats.copy(), width=W, height=H, names=self.names)

    def warp_arrays(self, device=None) -> tuple[wp.array, wp.array]:
        """(Ks as wp.mat33 [C], viewmats as wp.mat44 [C]) float32 on ``device``."""
        return (
            wp.array(self.Ks.astype(np.float32), dtype=wp.mat33, device=device),
            wp.array(self.viewmats.astype(np.float32), dtype=wp.mat44, device=device),
        )
