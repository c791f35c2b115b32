"""The PanopticSports layout as published by Dynamic 3D Gaussians (Luiten et al.).

::

    ROOT/
      train_meta.json   {"w": W, "h": H, "k": [T][C][3][3], "w2c": [T][C][4][4], "fn": [T][C] str, "cam_id": [T][C] int}
      test_meta.json    the same for the held-out cameras (PanopticSports: cameras 0, 10, 15, 30)
      ims/<fn>          the frames, e.g. ims/27/000000.jpg (fn is relative to ims/)
      params.npz        optional keyframe source (Dynamic 3D Gaussians output): means3D [T,N,3] or [N,3],
                        unnorm_rotations [T,N,4] or [N,4] (wxyz, not normalised), log_scales [N,3] or [N,1],
                        logit_opacities [N,1] or [N], rgb_colors [T,N,3] or [N,3]
      keyframes/%06d.ply  optional keyframe source (INRIA PLYs), used instead of params.npz when present

``k`` and ``w2c`` are per frame; CoDGS needs static cameras, so every frame must repeat frame 0's matrices.
``w2c`` is world->camera with OpenCV axes, as the rig's viewmats. Camera names are ``str(cam_id)``.

Each train camera's frames are encoded once to a low-delay H.264 stream and cached in the user cache,
``<cache>/datasets/<name>-<hash>/panoptic-<settings>/<cam>.mp4`` (:func:`codgs_warp.io.base.cache_root`); a change of
images or encoder settings re-encodes.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

from .._warp import get_device
from ..cameras import CameraRig
from ..gaussians import Gaussians, normalize_quats, rgb_to_sh
from .base import Dataset, cache_root, cache_tag, encode_cached, load_json, require

__all__ = ["PanopticDataset", "read_meta", "write_meta", "load_params_keyframe", "params_keyframe_count"]


def write_meta(path, rig: CameraRig, *, frames: int, cam_ids=None, fn_pattern: str = "{cam}/{frame:06d}.jpg") -> None:
    """Write ``rig`` as a Dynamic 3D Gaussians meta file (static cameras repeated over ``frames`` frames).

    Args:
        path: the JSON file (train_meta.json / test_meta.json).
        rig: the cameras; cam_ids: int id per camera (default: ``int(name)``).
        fn_pattern: file name per camera and frame relative to ``ims/``, formatted with ``cam`` (the id) and ``frame``.
    """
    path = os.fspath(path)
    if cam_ids is None:
        try:
            cam_ids = [int(n) for n in rig.names]
        except ValueError:
            raise ValueError(f"{path}: camera names {rig.names[:4]} are not integers; pass cam_ids") from None
    cam_ids = [int(c) for c in cam_ids]
    if len(cam_ids) != rig.count:
        raise ValueError(f"{path}: {len(cam_ids)} cam_ids for {rig.count} cameras")
    k = [K.tolist() for K in rig.Ks]
    w2c = [V.tolist() for V in rig.viewmats]
    md = {
        "w": int(rig.width),
        "h": int(rig.height),
        "k": [k for _ in range(frames)],
        "w2c": [w2c for _ in range(frames)],
        "fn": [[fn_pattern.format(cam=c, frame=t) for c in cam_ids] for t in range(frames)],
        "cam_id": [list(cam_ids) for _ in range(frames)],
    }
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(md, f)
    os.replace(tmp, path)


def _array(md: dict, key: str, path: str, tail: tuple, dtype=np.float64) -> np.ndarray:
    v = require(md, key, path)
    try:
        a = np.asarray(v, dtype=dtype)
    except (ValueError, TypeError):
        raise ValueError(
            f"{path}: key '{key}' is not a [T][C]{''.join(f'[{n}]' for n in tail)} array (ragged or not numeric)"
        ) from None
    if a.ndim != 2 + len(tail) or a.shape[2:] != tail:
        raise ValueError(
            f"{path}: key '{key}' has shape {list(a.shape)}, expected [T, C{''.join(f', {n}' for n in tail)}]"
        )
    return a


def read_meta(path) -> tuple[CameraRig, list[list[str]], int]:
    """Read a Dynamic 3D Gaussians meta file -> (rig, fn [T][C] relative to ims/, T).

    Raises ``ValueError`` naming the file and the key for a missing key, a wrong matrix shape, per-key camera or
    frame counts that disagree, a non-invertible ``k``, a ``w2c`` that is not a rigid transform, cameras that
    move between frames or cam_ids that change order.
    """
    path = os.fspath(path)
    md = load_json(path)
    for key in ("w", "h"):
        v = require(md, key, path)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v <= 0:
            raise ValueError(f"{path}: key '{key}' must be a positive integer, got {v!r}")
    W, H = int(md["w"]), int(md["h"])
    k = _array(md, "k", path, (3, 3))
    w2c = _array(md, "w2c", path, (4, 4))
    fn, ids = _names_and_ids(md, path)
    T, C = _check_counts(path, k, w2c, fn, ids)
    _check_intrinsics(path, k, ids)
    if T > 1:
        _check_static(path, k, w2c, ids)
    try:
        rig = CameraRig.from_arrays(
            Ks=k[0],
            viewmats=w2c[0],
            width=W,
            height=H,
            names=[str(int(i)) for i in ids[0]],
            where=f"{path} (keys 'k', 'w2c')",
        )
    except ValueError as e:
        raise ValueError(str(e)) from None
    return rig, [list(r) for r in fn], T


def _names_and_ids(md: dict, path: str) -> tuple[list, np.ndarray]:
    """The meta file's ``fn`` ([T][C] file names) and ``cam_id`` ([T,C] integers), checked for their types."""
    fn = require(md, "fn", path)
    cam_id = require(md, "cam_id", path)
    if not isinstance(fn, list) or not all(isinstance(r, list) and all(isinstance(s, str) for s in r) for r in fn):
        raise ValueError(f"{path}: key 'fn' must be a [T][C] list of file names")
    try:
        ids = np.asarray(cam_id)
    except ValueError:
        ids = None
    if ids is None or ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"{path}: key 'cam_id' must be a [T][C] list of integers")
    return fn, ids


def _check_counts(path: str, k: np.ndarray, w2c: np.ndarray, fn: list, ids: np.ndarray) -> tuple[int, int]:
    """(T, C): the frames and cameras of ``k`` [T,C,3,3], once every key agrees with them and they are not zero."""
    T, C = k.shape[:2]
    for key, shape in (("w2c", w2c.shape[:2]), ("fn", (len(fn), len(fn[0]) if fn else 0)), ("cam_id", ids.shape)):
        if shape[0] != T:
            raise ValueError(f"{path}: key '{key}' has {shape[0]} frames but 'k' has {T}")
        if shape[1] != C:
            raise ValueError(f"{path}: key '{key}' has {shape[1]} cameras but 'k' has {C}")
    for t, row in enumerate(fn):
        if len(row) != C:
            raise ValueError(f"{path}: key 'fn' frame {t} has {len(row)} cameras, expected {C}")
    if T == 0 or C == 0:
        raise ValueError(f"{path}: key 'k' holds no frame or no camera")
    return T, C


def _check_intrinsics(path: str, k: np.ndarray, ids: np.ndarray) -> None:
    """``ValueError`` for a camera whose frame-0 ``k`` is not a finite invertible intrinsic matrix."""
    for c in range(k.shape[1]):
        K = k[0, c]
        if not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-12 or abs(K[0, 0]) < 1e-9 or abs(K[1, 1]) < 1e-9:
            raise ValueError(
                f"{path}: key 'k' camera {c} (cam_id {int(ids[0, c])}) is not an invertible intrinsic matrix: "
                f"{K.tolist()}"
            )


def _check_static(path: str, k: np.ndarray, w2c: np.ndarray, ids: np.ndarray) -> None:
    """``ValueError`` for cameras whose ``k`` or ``w2c`` change after frame 0 (beyond 1e-6 of their scale) or whose
    ``cam_id`` order changes: CoDGS needs a static rig."""
    dk = np.abs(k - k[:1]).max(axis=(1, 2, 3))
    dv = np.abs(w2c - w2c[:1]).max(axis=(1, 2, 3))
    for key, d, scale in (("k", dk, max(1.0, np.abs(k[0]).max())), ("w2c", dv, max(1.0, np.abs(w2c[0]).max()))):
        bad = np.flatnonzero(d > 1e-6 * scale)
        if bad.size:
            raise ValueError(
                f"{path}: key '{key}' changes between frame 0 and frame {int(bad[0])}; CoDGS needs static cameras"
            )
    if np.any(ids != ids[:1]):
        t = int(np.flatnonzero(np.any(ids != ids[:1], axis=1))[0])
        raise ValueError(f"{path}: key 'cam_id' changes order between frame 0 and frame {t}")


# ---------------------------------------------------------------------------------------------------------
# params.npz (Dynamic 3D Gaussians output) as a keyframe source

_PARAM_KEYS = ("means3D", "unnorm_rotations", "log_scales", "logit_opacities", "rgb_colors")


def _load_params(path: str) -> dict:
    try:
        z = np.load(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read as an npz archive ({e})") from None
    with z:
        out = {}
        for key in _PARAM_KEYS:
            if key not in z.files:
                raise ValueError(f"{path}: missing key '{key}' (Dynamic 3D Gaussians params: {', '.join(_PARAM_KEYS)})")
            out[key] = np.asarray(z[key])
    m = out["means3D"]
    if m.ndim not in (2, 3) or m.shape[-1] != 3:
        raise ValueError(f"{path}: key 'means3D' has shape {list(m.shape)}, expected [N,3] or [T,N,3]")
    N = m.shape[-2]
    for key, last in (("unnorm_rotations", (4,)), ("rgb_colors", (3,))):
        a = out[key]
        if a.ndim not in (2, 3) or a.shape[-1:] != last or a.shape[-2] != N:
            raise ValueError(
                f"{path}: key '{key}' has shape {list(a.shape)}, expected [N,{last[0]}] or [T,N,{last[0]}] with N={N}"
            )
    ls = out["log_scales"]
    if ls.ndim != 2 or ls.shape[0] != N or ls.shape[1] not in (1, 3):
        raise ValueError(f"{path}: key 'log_scales' has shape {list(ls.shape)}, expected [N,3] or [N,1] with N={N}")
    op = out["logit_opacities"]
    if op.reshape(-1).shape[0] != N or (op.ndim == 2 and op.shape[1] != 1) or op.ndim > 2:
        raise ValueError(f"{path}: key 'logit_opacities' has shape {list(op.shape)}, expected [N] or [N,1] with N={N}")
    for key, a in out.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: key '{key}' holds NaN or Inf")
    return out


def params_keyframe_count(path) -> int:
    """Frames of ``params.npz`` with a full state: T for time-varying means3D [T,N,3], else 1."""
    p = _load_params(os.fspath(path))
    return p["means3D"].shape[0] if p["means3D"].ndim == 3 else 1


def load_params_keyframe(path, t: int = 0, device=None):
    """The Gaussians of frame ``t`` of a Dynamic 3D Gaussians ``params.npz`` (colours as degree-0 SH)."""
    path = os.fspath(path)
    p = _load_params(path)

    def at(key):
        a = p[key]
        if a.ndim == 3:
            if not 0 <= t < a.shape[0]:
                raise ValueError(f"{path}: key '{key}' has {a.shape[0]} frames, no frame {t}")
            return a[t]
        return a

    means = at("means3D").astype(np.float32)
    N = means.shape[0]
    quats = normalize_quats(at("unnorm_rotations"), what=f"{path}: key 'unnorm_rotations'")
    ls = p["log_scales"].astype(np.float32)
    if ls.shape[1] == 1:
        ls = np.repeat(ls, 3, axis=1)
    sh = rgb_to_sh(at("rgb_colors")).reshape(N, 1, 3)
    return Gaussians.from_native(
        means=means,
        quats=quats,
        log_scales=ls,
        opacity_logits=p["logit_opacities"].reshape(N).astype(np.float32),
        sh=sh,
        device=device,
    )


def ply_keyframes(folder: str) -> dict[int, str]:
    """{frame: path} of ``folder/%06d.ply`` files (empty if the folder is absent)."""
    out = {}
    if os.path.isdir(folder):
        for f in os.listdir(folder):
            stem, ext = os.path.splitext(f)
            if ext.lower() == ".ply" and stem.isdigit():
                out[int(stem)] = os.path.join(folder, f)
    return out


def load_ply_keyframe(plys: dict[int, str], t: int, device=None):
    """The Gaussians of ``plys[t]`` (a :func:`ply_keyframes` dict) on ``device``, or None when frame ``t`` has none."""
    if t not in plys:
        return None
    return Gaussians.load_ply(plys[t], device=get_device(device))


def read_image(path: str, width: int, height: int, where: str) -> np.ndarray:
    """uint8 [H,W,3] RGB of an image file, checked against the calibrated size."""
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise OSError(f"{path}: cannot read as an image")
    if img.shape[:2] != (height, width):
        raise ValueError(f"{path}: image is {img.shape[1]}x{img.shape[0]} but {where} says w={width}, h={height}")
    return np.ascontiguousarray(img[:, :, ::-1])


class PanopticDataset(Dataset):
    """A PanopticSports-layout dataset (see the module docstring).

    Args:
        root: the dataset folder.
        fps: frames per second (the layout does not record it; PanopticSports is 30).
        gop, crf, preset, x264_params: settings of the low-delay encoding of the train cameras' frames.
        cache_dir: where to cache the streams (default: see :func:`codgs_warp.io.base.cache_root`).
        progress: show a progress bar while encoding.
    """

    layout = "panoptic"

    def __init__(
        self,
        root,
        *,
        fps: float = 30.0,
        gop: int | None = None,
        crf: float = 20,
        preset: str = "veryfast",
        x264_params=None,
        cache_dir=None,
        progress: bool = True,
    ):
        root = os.fspath(root)
        train, self.train_fn, T = read_meta(os.path.join(root, "train_meta.json"))
        test, self.test_fn, T_test = read_meta(os.path.join(root, "test_meta.json"))
        if T_test != T:
            raise ValueError(
                f"{os.path.join(root, 'test_meta.json')}: key 'fn' has {T_test} frames but train_meta.json has {T}"
            )
        overlap = set(train.names) & set(test.names)
        if overlap:
            raise ValueError(
                f"{os.path.join(root, 'test_meta.json')}: key 'cam_id' repeats train cameras {sorted(overlap)[:4]}"
            )
        self._plys = ply_keyframes(os.path.join(root, "keyframes"))
        self._params = os.path.join(root, "params.npz")
        if self._plys:
            kf = [t for t in self._plys if t < T]
        elif os.path.isfile(self._params):
            kf = list(range(min(T, params_keyframe_count(self._params))))
        else:
            kf = []
        super().__init__(root, train=train, test=test, num_frames=T, fps=fps, keyframe_indices=kf)
        self._encode = dict(fps=float(fps), gop=gop, crf=float(crf), preset=preset, x264_params=x264_params)
        self._cache_dir = cache_dir
        self._progress = progress
        self._videos: list[str] | None = None

    def _images(self, fn: list[list[str]], c: int) -> list[str]:
        return [os.path.join(self.root, "ims", fn[t][c]) for t in range(self.num_frames)]

    @property
    def train_videos(self) -> list[str]:
        if self._videos is None:
            meta = os.path.join(self.root, "train_meta.json")
            jobs = []
            for c, name in enumerate(self.train.names):
                files = self._images(self.train_fn, c)
                for f in files:
                    if not os.path.isfile(f):
                        raise OSError(f"{f}: image of camera {name} listed in {meta} (key 'fn') not found")

                def frames(files=files, W=self.train.width, H=self.train.height):
                    for f in files:
                        yield read_image(f, W, H, meta)

                jobs.append((name, files, frames))
            folder = os.path.join(cache_root(self.root, self._cache_dir), cache_tag("panoptic", self._encode))
            self._videos = encode_cached(
                jobs,
                folder,
                dict(self._encode, layout="panoptic"),
                progress=self._progress,
                desc=f"encode {os.path.basename(self.root)} (once, cached)",
            )
        return list(self._videos)

    def load_keyframe(self, t: int, device=None):
        t = self.check_frame(t)
        if t not in self.keyframe_indices:
            return None
        if self._plys:
            return load_ply_keyframe(self._plys, t, device)
        return load_params_keyframe(self._params, t, device=get_device(device))

    def reference_images(self, t: int) -> np.ndarray:
        t = self.check_frame(t)
        meta = os.path.join(self.root, "test_meta.json")
        return np.stack(
            [
                read_image(os.path.join(self.root, "ims", self.test_fn[t][c]), self.test.width, self.test.height, meta)
                for c in range(self.test.count)
            ]
        )
