"""Write a synthetic scene as a dataset folder (the layout ``codgs_warp.io`` reads as "synthetic").

::

    OUT/
      dataset.json                 layout, preset, seed, frames, gop, fps, crf, cameras, parts
      train_meta.json test_meta.json   PanopticSports (Dynamic 3D Gaussians) calibration: w, h, k, w2c, fn, cam_id
      videos/<cam>.mp4             one low-delay H.264 stream per camera (train and test), frame t = render of state t
      keyframes/%06d.ply           INRIA 3DGS PLY of the ground truth at every I-frame (0, gop, 2 gop, ...)
      gt/%06d.npz                  means [N,3], quats [N,4] (float32, keyframe order), visible [N] bool
      gt/labels.npz                kind [N] int8 (index into MOTION_KINDS), part [N] int32 (into dataset.json parts)
      gt_images/<cam>/%06d.png     the test cameras' renders (lossless), the reference of the held-out views
      ims/<cam>/%06d.jpg           every camera's frames as JPEG, only with ``images=True`` (a full PanopticSports set)

``fn`` in the meta files names ``<cam>/%06d.jpg`` as in PanopticSports; without ``images=True`` the train frames
exist only in ``videos/`` and the test frames in ``gt_images/``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import shutil
import threading
import time

import cv2
import numpy as np
from tqdm import tqdm

from .._warp import get_device
from ..codec import encode_video
from ..io.panoptic import write_meta
from ..rendering import DEFAULT_NEAR, Rasterizer
from .scene import MOTION_KINDS, SynthScene, make_scene

__all__ = ["write_dataset", "visible_mask", "exposure_cameras", "preset_spec", "DATASET_FORMAT"]

DATASET_FORMAT = 2
"""Version of what :func:`write_dataset` writes, recorded as ``format`` in dataset.json; caches of another version are
regenerated. 2: the streams are encoded with one x264 thread (machine-independent bitstreams)."""

_END = object()


class _EncoderThread:
    """Feeds frames to ``encode_video`` on a thread through a short queue (frames are streamed, not held)."""

    def __init__(self, path: str, *, fps, gop, crf, preset, x264_params):
        self.path = path
        self.q: queue.Queue = queue.Queue(maxsize=3)
        self.error: BaseException | None = None
        self.summary = None
        self.seconds = 0.0
        self.ended = False  # the encoder has taken the end-of-stream marker
        self.kw = dict(fps=fps, gop=gop, crf=crf, preset=preset, x264_params=x264_params)
        self.thread = threading.Thread(target=self._run, name=f"encode {os.path.basename(path)}", daemon=True)
        self.thread.start()

    def _frames(self):
        while True:
            f = self.q.get()
            if f is _END:
                self.ended = True
                return
            t0 = time.perf_counter()
            yield f
            self.seconds += time.perf_counter() - t0

    def _run(self):
        try:
            self.summary = encode_video(self._frames(), self.path, **self.kw)
        except BaseException as e:  # reported by put()/close() on the main thread
            self.error = e
            # drain so that the producer never blocks, until the end-of-stream marker (which the encoder may
            # already have taken: then the error came after the last frame, e.g. from the check of the file)
            while not self.ended:
                try:
                    if self.q.get(timeout=0.1) is _END:
                        break
                except queue.Empty:
                    continue

    def put(self, frame) -> None:
        while True:
            if self.error is not None:
                raise self.error
            try:
                self.q.put(frame, timeout=0.2)
                return
            except queue.Full:
                continue

    def close(self):
        if self.error is None:
            self.put(_END)
        else:
            try:
                self.q.put_nowait(_END)
            except queue.Full:
                pass
        self.thread.join()
        if self.error is not None:
            raise self.error
        return self.summary


def visible_mask(
    means: np.ndarray, scales: np.ndarray, rig, depth: np.ndarray, alpha: np.ndarray, *, unit: float = 1.0
) -> np.ndarray:
    """bool [N]: Gaussians whose centre some camera of ``rig`` sees (in the image, in front, not occluded).

    Args:
        means: [N,3] world, metres; scales: [N,3] metres.
        rig: the C cameras of ``depth``.
        depth: [C,H,W] expected depth of a render of these Gaussians, metres; alpha: [C,H,W].
        unit: the scene's length scale (``SynthPreset.length_scale``): the absolute lengths below (1 cm) are times it,
            so that a scene in millimetres is judged as the same scene in metres.

    A centre counts as seen by camera c where it projects inside the image, the render is opaque there
    (alpha > 0.5) and its camera depth is within ``1 cm + its largest scale + 1% of the depth`` of the rendered
    depth (the surface it lies on is the visible one).
    """
    means = np.asarray(means, dtype=np.float64)
    tol_g = 0.01 * unit + np.asarray(scales, dtype=np.float64).max(1)
    vis = np.zeros(means.shape[0], bool)
    H, W = rig.height, rig.width
    for c in range(rig.count):
        V, K = rig.viewmats[c], rig.Ks[c]
        pc = means @ V[:3, :3].T + V[:3, 3]
        z = pc[:, 2]
        ok = z > 0.01 * unit
        zs = np.where(ok, z, 1.0)
        u = K[0, 0] * pc[:, 0] / zs + K[0, 1] * pc[:, 1] / zs + K[0, 2]
        v = K[1, 0] * pc[:, 0] / zs + K[1, 1] * pc[:, 1] / zs + K[1, 2]
        ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx = np.flatnonzero(ok)
        j = np.clip(u[idx].astype(np.int64), 0, W - 1)
        i = np.clip(v[idx].astype(np.int64), 0, H - 1)
        d = depth[c, i, j]
        a = alpha[c, i, j]
        seen = (a > 0.5) & (z[idx] <= d + tol_g[idx] + 0.01 * d)
        vis[idx[seen]] = True
    return vis


def exposure_cameras(scene: SynthScene) -> list[int]:
    """Indices (into the rig) of the cameras whose pictures ``scene.preset.exposure`` changes: its ``cameras``, or every
    train camera; [] without an exposure change."""
    exp = scene.preset.exposure
    if exp is None:
        return []
    cams = list(scene.train_indices) if exp.cameras is None else [int(c) for c in exp.cameras]
    if any(not 0 <= c < scene.rig.count for c in cams):
        raise ValueError(f"preset '{scene.preset.name}': exposure cameras {cams} outside 0..{scene.rig.count - 1}")
    return cams


def _check_out(out: str, overwrite: bool) -> None:
    """Refuse to write into ``out`` unless it is absent, empty or (with ``overwrite``) an earlier dataset, whose files
    are then removed (so that no stale frame survives). Raises ``ValueError``."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"{out}: exists and is not a folder")
    if os.path.isdir(out):
        entries = [e for e in os.listdir(out) if not e.startswith(".")]
        if entries and not os.path.isfile(os.path.join(out, "dataset.json")):
            raise ValueError(
                f"{out}: the folder is not empty and holds no dataset.json; refusing to write a dataset into it"
            )
        if entries and not overwrite:
            raise ValueError(
                f"{out}: a dataset is already there (dataset.json); pass overwrite=True / --overwrite to replace it"
            )
        if entries:  # replace: remove what a previous run wrote, so that no stale frame survives
            os.unlink(os.path.join(out, "dataset.json"))
            for sub in ("videos", "keyframes", "gt", "gt_images", "ims", ".codgs_cache"):
                shutil.rmtree(os.path.join(out, sub), ignore_errors=True)
            for f in ("train_meta.json", "test_meta.json"):
                if os.path.isfile(os.path.join(out, f)):
                    os.unlink(os.path.join(out, f))


def write_dataset(
    out,
    *,
    preset="tiny",
    frames: int,
    gop: int | None = None,
    seed: int = 0,
    device=None,
    crf: float = 20,
    x264_preset: str = "veryfast",
    x264_params=None,
    images: bool = False,
    noise: float = 1.0,
    overwrite: bool = False,
    progress: bool = True,
) -> str:
    """Render and encode ``frames`` frames of the synthetic scene ``preset`` into the folder ``out``.

    Every frame renders all C cameras in one batched call on ``device`` (None: CUDA if present, else CPU) and
    streams each camera's image into its own low-delay encoder (no B-frames, one reference, I-frames exactly
    at 0, gop, 2 gop, ...; ``gop=None``: only frame 0), so memory stays at a few frames. The ground truth of
    frame t (``gt/%06d.npz``) is the state that renders to frame t of every video.

    Args:
        out: output folder (created; an existing dataset is replaced only with ``overwrite``).
        preset: a name in :data:`~codgs_warp.synth.PRESETS` or a :class:`~codgs_warp.synth.SynthPreset`.
        frames: number of frames T >= 1.
        gop: I-frame interval in frames, or None for a single I-frame.
        seed: scene seed.
        crf: x264 constant rate factor (lower = better); ``x264_preset`` / ``x264_params``: the encoder's
            preset and extra options (motion search: ``me``, ``subme``, ``merange``).
        images: also write every camera's frames as ``ims/<cam>/%06d.jpg`` (a complete PanopticSports set).
        noise: standard deviation of the sensor noise added to the captured frames (videos and ``ims/``), in 8-bit
            levels, Gaussian, independent per pixel, channel and frame (seeded): real cameras are never noise-free,
            and without noise the codec's motion search returns exact zeros on the static set. The ground-truth
            images ``gt_images/`` stay clean renders. 0 disables it.
        progress: show a tqdm bar over frames (render + encode).

    Returns:
        ``out`` as a string.
    """
    out = os.fspath(out)
    frames, gop = _check_write_args(frames, gop, noise)
    noise_rng = np.random.default_rng([int(seed), 0x5E2501])
    scene: SynthScene = make_scene(preset, seed=seed)
    _check_out(out, overwrite)  # dataset.json is written last: its presence marks a complete dataset
    dev = get_device(device)
    _write_layout(out, scene, frames, images)
    i_frames = [t for t in range(frames) if (t == 0 if gop is None else t % gop == 0)]
    encoder = {"gop": gop, "crf": crf, "preset": x264_preset, "x264_params": x264_params}  # every stream's x264
    encoded = _render_and_encode(out, scene, dev, frames, i_frames, encoder, noise, noise_rng, images, progress)
    info = _dataset_info(scene, seed, frames, noise, encoder, encoded, i_frames, dev)
    tmp = os.path.join(out, ".dataset.json.tmp")
    with open(tmp, "w") as f:
        json.dump(info, f, indent=1)
    os.replace(tmp, os.path.join(out, "dataset.json"))
    return out


def _render_and_encode(
    out: str,
    scene: SynthScene,
    dev,
    frames: int,
    i_frames: list[int],
    encoder: dict,
    noise: float,
    noise_rng,
    images: bool,
    progress: bool,
) -> tuple[list, float]:
    """Every frame through :func:`_write_frame`, one encoder thread per camera (``encoder``: the x264 settings of
    :func:`~codgs_warp.codec.encode_video`: gop, crf, preset, x264_params); returns (the encoders' summaries, the
    renders' seconds). On any error the encoders are closed and the error raised."""
    p, names = scene.preset, list(scene.rig.names)
    g = scene.gaussians_at(0, dev)
    raster = Rasterizer(dev, near=DEFAULT_NEAR * p.length_scale)  # 1 cm at scale 1, the same in any unit
    cam_arrays = scene.rig.warp_arrays(dev)
    encoders = [_EncoderThread(os.path.join(out, "videos", f"{n}.mp4"), fps=p.fps, **encoder) for n in names]
    render_s = 0.0
    bar = tqdm(
        total=frames, desc=f"synth {p.name}: render + encode {len(names)} cameras", unit="frame", disable=not progress
    )
    ok = False
    try:
        for t in range(frames):
            render_s += _write_frame(
                out, scene, t, g, raster, cam_arrays, encoders, noise, noise_rng, images, t in i_frames
            )
            bar.update(1)
            bar.set_postfix(render_ms=f"{1000 * render_s / (t + 1):.0f}")
        summaries = [enc.close() for enc in encoders]
        ok = True
    finally:
        bar.close()
        if not ok:
            _close_quietly(encoders)
    return summaries, render_s


def _close_quietly(encoders) -> None:
    """Close every encoder after an error, ignoring theirs: the first error is the one raised."""
    for enc in encoders:
        try:
            enc.close()
        except BaseException:
            pass


def _check_write_args(frames, gop, noise) -> tuple[int, int | None]:
    """``frames`` and ``gop`` of :func:`write_dataset` as ints (gop may be None); TypeError for a value that is not an
    integer, ValueError for one out of range."""
    for name, v in (("frames", frames), ("gop", gop)):
        if v is None and name == "gop":
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(
                f"write_dataset: '{name}' must be a positive integer{' or None' if name == 'gop' else ''}, got {v!r}"
            )
        if v < 1:
            raise ValueError(
                f"write_dataset: '{name}' must be a positive integer{' or None' if name == 'gop' else ''}, got {v!r}"
            )
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(
            f"write_dataset: 'noise' must be a finite standard deviation >= 0 (8-bit levels), got {noise!r}"
        )
    return int(frames), None if gop is None else int(gop)


def _write_layout(out: str, scene: SynthScene, frames: int, images: bool) -> None:
    """The dataset's folders, its PanopticSports metadata (train / test) and the motion labels ``gt/labels.npz``."""
    rig = scene.rig
    names = list(rig.names)
    for sub in ("videos", "keyframes", "gt"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    for i in scene.test_indices:
        os.makedirs(os.path.join(out, "gt_images", names[i]), exist_ok=True)
    if images:
        for n in names:
            os.makedirs(os.path.join(out, "ims", n), exist_ok=True)
    for fname, idx in (("train_meta.json", scene.train_indices), ("test_meta.json", scene.test_indices)):
        write_meta(
            os.path.join(out, fname),
            rig.subset(idx),
            frames=frames,
            cam_ids=[int(names[i]) for i in idx],
            fn_pattern="{cam}/{frame:06d}.jpg",
        )
    kind_code = np.zeros(scene.num_gaussians, np.int8)
    part_code = np.zeros(scene.num_gaussians, np.int32)
    for i, part in enumerate(scene.parts):
        kind_code[part.start : part.stop] = MOTION_KINDS.index(part.kind)
        part_code[part.start : part.stop] = i
    np.savez(os.path.join(out, "gt", "labels.npz"), kind=kind_code, part=part_code)


def _write_frame(
    out: str,
    scene: SynthScene,
    t: int,
    g,
    raster,
    cam_arrays,
    encoders,
    noise: float,
    noise_rng,
    images: bool,
    keyframe: bool,
) -> float:
    """Frame ``t``: render every camera, hand the captured (noisy) images to the encoders, write the ground truth,
    the test cameras' clean images (and ``ims/``, and the keyframe PLY at an I-frame). Returns the render's seconds."""
    rig, names = scene.rig, list(scene.rig.names)
    means, quats = scene.state(t)
    g.means.assign(means)
    g.quats.assign(quats)
    t0 = time.perf_counter()
    buf = raster.render(g, rig, mode="rgb+depth", camera_arrays=cam_arrays)
    rgb = buf.rgb.numpy().reshape(len(names), rig.height, rig.width, 3)
    depth = buf.depth.numpy()
    alpha = buf.alpha.numpy()
    render_s = time.perf_counter() - t0
    clean = np.clip(rgb, 0.0, 1.0) * 255.0
    # the light of frame t: the captured pictures (and listed test cameras' references)
    if scene.preset.exposure is not None:
        gain, bias = scene.preset.exposure.at(t)
        cams = exposure_cameras(scene)
        clean[cams] = np.clip(clean[cams] * np.float32(gain) + np.float32(255.0 * bias), 0.0, 255.0)
    img = (clean + 0.5).astype(np.uint8)
    if noise > 0:
        # float32 draws in place: a third of the time of float64 draws
        sensor = noise_rng.standard_normal(clean.shape, dtype=np.float32)
        sensor *= np.float32(noise)
        sensor += clean
        cap = (np.clip(sensor, 0, 255, out=sensor) + 0.5).astype(np.uint8)
    else:
        cap = img
    for c, enc in enumerate(encoders):
        enc.put(cap[c])
    train_idx = np.asarray(scene.train_indices)
    visible = visible_mask(
        means, scene.scales, scene.train_rig, depth[train_idx], alpha[train_idx], unit=scene.preset.length_scale
    )
    np.savez(os.path.join(out, "gt", f"{t:06d}.npz"), means=means, quats=quats, visible=visible)
    for c in scene.test_indices:
        cv2.imwrite(os.path.join(out, "gt_images", names[c], f"{t:06d}.png"), img[c][:, :, ::-1])
    if images:
        for c, n in enumerate(names):
            cv2.imwrite(os.path.join(out, "ims", n, f"{t:06d}.jpg"), cap[c][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    if keyframe:
        g.save_ply(os.path.join(out, "keyframes", f"{t:06d}.ply"))
    return render_s


def _dataset_info(
    scene: SynthScene, seed, frames: int, noise, encoder: dict, encoded: tuple, i_frames: list[int], device
) -> dict:
    """The ``dataset.json`` of a written dataset: the settings (``encoder``: the streams' gop, crf, preset and
    x264_params), the rig's cameras, the parts and their motion kinds, the encoders' bytes per frame (``encoded``:
    :func:`_render_and_encode`'s summaries and render seconds)."""
    p, names = scene.preset, list(scene.rig.names)
    summaries, render_s = encoded
    gop, crf, x264_preset = encoder["gop"], encoder["crf"], encoder["preset"]
    return {
        "layout": "synthetic",
        "format": DATASET_FORMAT,
        "preset": p.name,
        "seed": int(seed),
        "frames": frames,
        "gop": gop,
        "fps": p.fps,
        "crf": float(crf),
        "noise": float(noise),
        "x264_preset": x264_preset,
        "x264_params": summaries[0].x264_params,
        "width": scene.rig.width,
        "height": scene.rig.height,
        "cameras": names,
        "train_cameras": [names[i] for i in scene.train_indices],
        "test_cameras": [names[i] for i in scene.test_indices],
        "i_frames": i_frames,
        "num_gaussians": scene.num_gaussians,
        "background": [0.0, 0.0, 0.0],
        "motion_kinds": list(MOTION_KINDS),
        "parts": [{"name": q.name, "kind": q.kind, "start": q.start, "stop": q.stop} for q in scene.parts],
        "bytes_per_frame": {n: s.bytes_per_frame for n, s in zip(names, summaries)},
        "device": str(device),
        "render_s": render_s,
        "synth_preset": preset_spec(p),
    }


def preset_spec(p) -> dict:
    """The :class:`~codgs_warp.synth.SynthPreset` ``p`` as a JSON-ready dict (``dataset.json`` key ``synth_preset``:
    what the cache compares, so that a dataset of a changed preset is written again)."""
    return json.loads(json.dumps(dataclasses.asdict(p)))
