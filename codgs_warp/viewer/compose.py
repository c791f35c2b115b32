"""What the viewer draws, without the browser: renders of held frames at any camera, side-by-side images, and the
overlay geometry of a P-frame (correspondences, voxel field) and its motion-vector figure.

The colours and quantities come from :mod:`codgs_warp.viz` (``camera_colours``, ``voxel_colours``,
``voxel_displacements``, ``plot_motion_vectors``), so the browser shows what the notebooks plot.
"""

from __future__ import annotations

import contextlib
import time

import cv2
import numpy as np
import warp as wp

from ..cameras import Camera, CameraRig
from ..rendering import Rasterizer
from ..viz import camera_colours, figure_png, plot_motion_vectors, voxel_colours, voxel_displacements
from .history import HistoryFrame

__all__ = [
    "ViewRenderer",
    "to_uint8",
    "fit_cover",
    "side_by_side",
    "put_label",
    "correspondence_segments",
    "voxel_overlay",
    "motion_vector_image",
    "FAR_DEPTH",
]

FAR_DEPTH = 160.0
"""Depth (m) given to pixels nothing covers, for the browser's depth compositing (its encoding ends at 167 m)."""


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """float RGB in [0,1] ``[..., 3]`` -> uint8 (rounded, clipped)."""
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


class ViewRenderer:
    """Renders held frames with the library's :class:`~codgs_warp.rendering.Rasterizer` at arbitrary cameras.

    One instance per render thread: it owns a rasterizer and a working copy of the frame's keyframe Gaussians
    whose means and quaternions are replaced by the frame's (only those change within a GOP).

    Args:
        device: Warp device of the frames' keyframe Gaussians.
        background: RGB in [0,1] behind the Gaussians (the dataset's).
        lock: held around the device work of a render (``StreamPlayer.device_lock``: Warp's CPU tile kernels must
            not run in two threads at once); None for none.
    """

    def __init__(self, device=None, background=(0.0, 0.0, 0.0), *, lock=None):
        self._lock = lock if lock is not None else contextlib.nullcontext()
        self.rasterizer = Rasterizer(device)
        self.device = self.rasterizer.device
        self.background = tuple(float(x) for x in background)
        self._work = None
        self._work_base = None
        self._work_frame = None
        self.last_ms = 0.0
        """Wall time of the last :meth:`render` once it held the device (upload, render, read-back), ms."""

    def gaussians_of(self, frame: HistoryFrame, *, static: bool = False):
        """The Gaussians of ``frame`` on the device (``static``: its keyframe as loaded, the static baseline)."""
        base = frame.base
        if base is None:
            raise ValueError(f"frame {frame.index}: its keyframe Gaussians are not held")
        if static:
            return base
        if self._work is None or self._work_base is not base:
            self._work = base.copy()
            self._work_base = base
            self._work_frame = None
        if self._work_frame is not frame:
            if frame.means.shape[0] != self._work.count:
                raise ValueError(
                    f"frame {frame.index}: {frame.means.shape[0]} Gaussians but its keyframe has {self._work.count}"
                )
            wp.copy(self._work.means, wp.array(frame.means, dtype=wp.vec3, device=self.device))
            wp.copy(self._work.quats, wp.array(frame.quats, dtype=wp.vec4, device=self.device))
            self._work_frame = frame
        return self._work

    def render(
        self, frame: HistoryFrame, camera: Camera, *, static: bool = False, depth: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Render ``frame`` (or its keyframe, ``static``) at ``camera``.

        Returns:
            (uint8 [H,W,3] RGB, float32 [H,W] z-depth in metres with :data:`FAR_DEPTH` where nothing is hit, or None
            without ``depth``).
        """
        rig = CameraRig.from_arrays(
            Ks=camera.K,
            viewmats=camera.viewmat,
            width=camera.width,
            height=camera.height,
            names=[camera.name or "view"],
            where="viewer camera",
        )
        H, W = camera.height, camera.width
        d = alpha = None
        with self._lock:
            t0 = time.perf_counter()  # after the lock: the cost of the render, not of waiting for the stream's frame
            g = self.gaussians_of(frame, static=static)
            buf = self.rasterizer.render(g, rig, mode="rgb+depth" if depth else "rgb", background=self.background)
            img = to_uint8(buf.rgb.numpy().reshape(H, W, 3))
            if depth:
                d = np.array(buf.depth.numpy().reshape(H, W), dtype=np.float32, copy=True)
                alpha = np.array(buf.alpha.numpy().reshape(H, W), copy=True)
            self.last_ms = (time.perf_counter() - t0) * 1000.0
        if depth:
            d[(alpha < 0.5) | ~np.isfinite(d) | (d <= 0)] = FAR_DEPTH
        return img, d


# ----------------------------------------------------------------------------------------- images
def fit_cover(image: np.ndarray, width: int, height: int, background=(0, 0, 0)) -> np.ndarray:
    """``image`` [h,w,3] uint8 scaled to ``height`` rows (aspect kept) and centred in ``width`` columns, cropped or
    padded with ``background`` (uint8 RGB): the same vertical field of view as a render of that height."""
    img = np.asarray(image, dtype=np.uint8)
    h, w = img.shape[:2]
    H, W = int(height), int(width)
    new_w = max(1, int(round(w * H / h)))
    interp = cv2.INTER_AREA if H < h else cv2.INTER_LINEAR
    scaled = cv2.resize(img, (new_w, H), interpolation=interp) if (new_w, H) != (w, h) else img
    out = np.empty((H, W, 3), np.uint8)
    out[:] = np.asarray(background, np.uint8)
    if new_w >= W:
        x0 = (new_w - W) // 2
        out[:] = scaled[:, x0 : x0 + W]
    else:
        x0 = (W - new_w) // 2
        out[:, x0 : x0 + new_w] = scaled
    return out


def side_by_side(left: np.ndarray, right: np.ndarray, *, divider: int = 2) -> np.ndarray:
    """Two uint8 images of one height side by side with a white ``divider`` (pixels) between them."""
    if left.shape[0] != right.shape[0]:
        raise ValueError(f"side_by_side: heights differ ({left.shape[0]} and {right.shape[0]})")
    out = np.concatenate([left, right], axis=1)
    if divider > 0:
        x = left.shape[1]
        out[:, max(0, x - divider // 2) : x + (divider - divider // 2)] = 255
    return out


def put_label(image: np.ndarray, text: str) -> np.ndarray:
    """Write ``text`` in the top-left corner of a uint8 image (in place; white on a dark box) and return it."""
    H = image.shape[0]
    scale = max(0.35, min(1.0, H / 700.0))
    th = max(1, int(round(scale * 2)))
    (tw, tht), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, th)
    pad = 4
    cv2.rectangle(image, (0, 0), (tw + 2 * pad, tht + base + 2 * pad), (0, 0, 0), -1)
    cv2.putText(image, text, (pad, tht + pad), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), th, cv2.LINE_AA)
    return image


# ----------------------------------------------------------------------------------------- overlays
def _subset(n: int, max_n: int | None) -> np.ndarray:
    if max_n is None or n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(0).choice(n, size=max_n, replace=False))


def correspondence_segments(
    p_s, p_d, cam, num_cameras: int, *, exaggerate: float = 1.0, max_segments: int | None = 20000
) -> tuple[np.ndarray, np.ndarray]:
    """Line segments of the lifted correspondences p_s -> p_s + exaggerate (p_d - p_s), coloured by camera.

    Args:
        p_s, p_d: [P,3] metres, world (``MotionUpdater.correspondences()``).
        cam: [P] camera index of each (into a rig of ``num_cameras``; colours of ``viz.camera_colours``).
        exaggerate: drawn length over the true displacement (per-frame motions are millimetres).
        max_segments: at most this many (a fixed random subset).

    Returns:
        (points float32 [P',2,3], colours uint8 [P',2,3]).
    """
    ps = np.asarray(p_s, np.float64).reshape(-1, 3)
    pd = np.asarray(p_d, np.float64).reshape(-1, 3)
    c = np.asarray(cam, np.int64).reshape(-1)
    sel = _subset(len(ps), max_segments)
    ps, pd, c = ps[sel], pd[sel], c[sel]
    pts = np.stack([ps, ps + float(exaggerate) * (pd - ps)], axis=1).astype(np.float32)
    pal = (camera_colours(max(int(num_cameras), int(c.max(initial=0)) + 1)) * 255.0 + 0.5).astype(np.uint8)
    col = np.repeat(pal[np.clip(c, 0, len(pal) - 1)][:, None, :], 2, axis=1)
    return pts, col


def voxel_overlay(field, *, exaggerate: float = 1.0, show_invalid: bool = False) -> dict:
    """Geometry of one scale's voxel motion field: valid voxels coloured by their motion (``viz.voxel_colours`` with
    ``color_by="motion"``) at their centres, each with its displacement ``R c + t - c`` (``viz.voxel_displacements``)
    drawn ``exaggerate`` times as a segment; invalid voxels (grey) only with ``show_invalid``.

    Returns:
        dict with ``points`` float32 [V',3] m, ``colors`` uint8 [V',3], ``segments`` float32 [Vv,2,3] (valid voxels),
        ``segment_colors`` uint8 [Vv,2,3], ``range_mm`` (min, max of the valid voxels' motion, mm), ``valid`` and
        ``occupied`` counts, ``moving`` count and ``scale`` (m).
    """
    c = np.asarray(field.centers, np.float64).reshape(-1, 3)
    valid = np.asarray(field.valid, bool).reshape(-1)
    rgb, _, _ = voxel_colours(field, "motion")
    mm = np.linalg.norm(voxel_displacements(field), axis=1)[valid] * 1e3
    col = (rgb * 255.0 + 0.5).astype(np.uint8)
    d = voxel_displacements(field)
    keep = valid | bool(show_invalid)
    seg = np.stack([c[valid], c[valid] + float(exaggerate) * d[valid]], axis=1).astype(np.float32)
    return {
        "points": c[keep].astype(np.float32),
        "colors": col[keep],
        "segments": seg,
        "segment_colors": np.repeat(col[valid][:, None, :], 2, axis=1),
        "range_mm": (float(mm.min()), float(mm.max())) if len(mm) else (0.0, 0.0),
        "valid": int(valid.sum()),
        "occupied": int(len(valid)),
        "moving": int(np.asarray(getattr(field, "moving", valid), bool).sum()),
        "scale": float(field.scale),
    }


def motion_vector_image(
    frame_motion, image: np.ndarray | None = None, *, dpi: int = 72, title: str | None = None
) -> np.ndarray:
    """``viz.plot_motion_vectors`` of one camera's P-frame (over ``image``, e.g. a render of that camera) as a uint8
    RGB image, for a panel."""
    fig = plot_motion_vectors(frame_motion, image=image, title=title)
    png = figure_png(fig, dpi=dpi, colors=None)
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("motion-vector figure: the PNG could not be decoded")
    return np.ascontiguousarray(bgr[:, :, ::-1])
