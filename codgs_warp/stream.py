"""The streaming loop: GOP control, keyframes, per-stage timing, decode overlap, baselines and metrics.

:class:`StreamController` plays a multi-view H.264 dataset (``codgs_warp.io.open_dataset``) frame by frame:

* **I-frame** — the Gaussians of every method are replaced by that frame's keyframe (from ``keyframes`` when
  given: any form :func:`codgs_warp.io.keyframes.open_keyframes` takes, a ``%06d.ply`` folder, a single PLY, an
  INRIA output folder or a ``params.npz``; else the dataset's own keyframe source). With no keyframe for an I-frame
  the stream stops with an error, or (``on_missing_keyframe="propagate"``) warns and keeps propagating.
* **before frame 0** — the Warp kernels are loaded (compiled on a first run) before the clock starts, timed apart
  as ``warmup_ms``; the alignment check (:mod:`codgs_warp.alignment`) renders frame 0's keyframe at the train
  cameras and compares it with their decoded frame 0, warning with the PSNR and the likely causes when it fails.
* **P-frame** — the codec method (``"codec"``) is moved by :class:`codgs_warp.motion.MotionUpdater` from the
  frame's motion vectors. If the update leaves a NaN/Inf in the Gaussians, the frame's update is skipped with a
  warning and the previous state restored: a NaN never propagates.
* decode of frame t+1 runs on the CPU threads (or spawned processes, whose vectors come back through shared
  memory) of :class:`codgs_warp.codec.MultiViewReader` while the device works on frame t; the train cameras'
  decoders skip deblocking unless the flow baseline needs their pictures.

Baselines, run in the same pass on the same frames:

* ``"static"`` — the keyframe frozen for the whole GOP;
* ``"oracle"`` — the true motion: the ground-truth state of every frame (synthetic datasets only);
* ``"flow"`` — dense optical flow (OpenCV DIS) between the decoded train-camera frames t and t-1, one
  FrameMotion per camera with one sample per 4x4 block, lifted through the same MotionUpdater configuration;
  the flow time is counted in its ``flow`` stage and its end-to-end time. The flow needs the decoded images, so in a
  run with this baseline every method's ``decode`` also includes the conversion of the frames to RGB.

Per frame and method it records (milliseconds) ``decode`` (wall time of the multi-camera decode), ``flow``,
``depth``, ``lift``, ``voxels``, ``kabsch``, ``update`` (device-synchronised, from the updater),
``render`` (the test views, device-synchronised), ``keyframe`` (loading an I-frame's keyframe) and
``end_to_end`` = their sum: the latency of the frame when decode, update and render run one after the other
(the paper's unified protocol). ``decode_wait`` is how long the codec path blocked for the prefetched decode
(not in ``end_to_end``). ``loop`` is the wall time the codec path spent on the frame including the wait
for the prefetched decode; with baselines or metrics running between frames the prefetch gets extra time, so
:mod:`codgs_warp.bench` measures throughput in a separate pass with ``evaluate=False`` and no baselines.

Metrics per frame on the test cameras: PSNR and SSIM (:mod:`codgs_warp.metrics`) against
``dataset.reference_images(t)``, and on synthetic datasets the motion error (mean, p95, mm) of all
Gaussians, of those seen by some train camera at frame 0 and of the rest.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterator, Literal, Sequence

import numpy as np
import warp as wp

from . import metrics as _metrics
from ._warp import get_device
from .gaussians import Gaussians

__all__ = ["StreamController", "FrameResult", "MethodFrame", "StreamResult", "FlowEstimator", "flow_motions", "METHODS", "STAGES", "run_info"]

METHODS = ("codec", "static", "oracle", "flow")
"""Every method a run can report: ``codec`` always, the others as baselines."""

STAGES = ("decode", "decode_wait", "flow", "keyframe", "depth", "lift", "voxels", "kabsch", "update", "render", "end_to_end", "loop")
"""Per-frame timer names (ms); see the module docstring."""

_UPDATE_STAGES = ("depth", "lift", "voxels", "kabsch", "update")
_REQUIRED_MS = ("decode", "depth", "lift", "voxels", "kabsch", "update", "render", "end_to_end")  # always in metrics.json (0 where not run)
_E2E_STAGES = ("decode", "flow", "keyframe", "depth", "lift", "voxels", "kabsch", "update", "render")

FLOW_BLOCK = 4
"""Side of the blocks (pixels) at which the optical-flow baseline samples its dense flow."""


@dataclass
class MethodFrame:
    """What one method produced at one frame.

    Attributes:
        psnr, ssim: mean over the test cameras (nan when the frame has no reference images).
        psnr_per_camera, ssim_per_camera: [C_test] values.
        motion_error_mm, motion_error_p95_mm: over all Gaussians (nan without ground truth).
        motion_error_seen_mm / _seen_p95_mm: Gaussians seen by some train camera at frame 0.
        motion_error_unseen_mm / _unseen_p95_mm: the rest.
        motion_error_kinds_mm: mean error per motion kind of the synthetic scene ("static", "rigid", ...), when the
            dataset labels them (``ground_truth_kinds()``): the static drift is the "static" entry; "moving" is every
            Gaussian not labelled static.
        ms: stage name -> milliseconds (see :data:`STAGES`).
        skipped: True when the update produced NaN/Inf and was rolled back.
        stats: the updater's statistics of this frame as a dict (codec and flow, P-frames), else None.
        render: float32 [C_test,H,W,3] rendered test views in [0,1] (None with ``keep_renders=False``).
    """

    psnr: float = math.nan
    ssim: float = math.nan
    psnr_per_camera: list[float] = field(default_factory=list)
    ssim_per_camera: list[float] = field(default_factory=list)
    motion_error_mm: float = math.nan
    motion_error_p95_mm: float = math.nan
    motion_error_seen_mm: float = math.nan
    motion_error_seen_p95_mm: float = math.nan
    motion_error_unseen_mm: float = math.nan
    motion_error_unseen_p95_mm: float = math.nan
    motion_error_kinds_mm: dict[str, float] = field(default_factory=dict)
    ms: dict[str, float] = field(default_factory=dict)
    skipped: bool = False
    stats: dict | None = None
    render: np.ndarray | None = None


@dataclass
class FrameResult:
    """One frame of the stream: ``index``, ``kind`` ("I" | "P"), ``methods`` name -> :class:`MethodFrame`,
    ``reference`` uint8 [C_test,H,W,3] (or None), ``keyframe`` True when the Gaussians were reset here."""

    index: int
    kind: str
    methods: dict[str, MethodFrame]
    reference: np.ndarray | None = None
    keyframe: bool = False


_MF_SERIES = (
    "psnr",
    "ssim",
    "motion_error_mm",
    "motion_error_p95_mm",
    "motion_error_seen_mm",
    "motion_error_seen_p95_mm",
    "motion_error_unseen_mm",
    "motion_error_unseen_p95_mm",
)


def _json_number(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _nanmean(values) -> float | None:
    a = np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


@dataclass
class StreamResult:
    """All frames of a run plus its description; :meth:`to_dict` gives the ``metrics.json`` structure."""

    frames: list[FrameResult]
    info: dict[str, Any]
    methods: tuple[str, ...]

    def series(self, method: str, key: str) -> list[float]:
        """Per-frame values of one :class:`MethodFrame` attribute (or ``ms:<stage>``)."""
        if key.startswith("ms:"):
            return [f.methods[method].ms.get(key[3:], 0.0) for f in self.frames]
        return [getattr(f.methods[method], key) for f in self.frames]

    def to_dict(self) -> dict[str, Any]:
        """The ``metrics.json`` dict: frames, device, versions, config, methods{psnr, ssim, motion_error_mm, ms{...}}.

        Non-finite values (no reference, no ground truth, identical images) are written as null.
        """
        out = dict(self.info)
        out["frames"] = len(self.frames)
        out["frame_indices"] = [f.index for f in self.frames]
        out["kinds"] = [f.kind for f in self.frames]
        out["keyframes_used"] = [f.index for f in self.frames if f.keyframe]
        has_gt = bool(self.info.get("has_ground_truth"))
        methods: dict[str, Any] = {}
        for name in self.methods:
            m: dict[str, Any] = {}
            for key in _MF_SERIES:
                if key.startswith("motion_error") and not has_gt:
                    continue
                m[key] = [_json_number(v) for v in self.series(name, key)]
            if has_gt and any(f.methods[name].motion_error_kinds_mm for f in self.frames):
                kinds = sorted({k for f in self.frames for k in f.methods[name].motion_error_kinds_mm})
                m["motion_error_kinds_mm"] = {k: [_json_number(f.methods[name].motion_error_kinds_mm.get(k)) for f in self.frames] for k in kinds}
            m["psnr_per_camera"] = [[_json_number(v) for v in f.methods[name].psnr_per_camera] for f in self.frames]
            m["ssim_per_camera"] = [[_json_number(v) for v in f.methods[name].ssim_per_camera] for f in self.frames]
            stages = [s for s in STAGES if s in _REQUIRED_MS or any(s in f.methods[name].ms for f in self.frames)]
            m["ms"] = {s: [round(float(f.methods[name].ms.get(s, 0.0)), 4) for f in self.frames] for s in stages}
            p_frames = [f for f in self.frames if f.kind == "P"]
            m["ms_mean_p_frames"] = {s: _nanmean([f.methods[name].ms.get(s, 0.0) for f in p_frames]) for s in stages}
            m["skipped_frames"] = [f.index for f in self.frames if f.methods[name].skipped]
            if any(f.methods[name].stats for f in self.frames):
                m["stats"] = [f.methods[name].stats for f in self.frames]
            e2e = m["ms_mean_p_frames"].get("end_to_end")
            m["fps_serial"] = (1000.0 / e2e) if e2e else None
            loop = m["ms_mean_p_frames"].get("loop")
            if loop:
                m["fps_loop"] = 1000.0 / loop
            m["summary"] = self.summary(name)
            methods[name] = m
        out["methods"] = methods
        return out

    def summary(self, method: str) -> dict[str, Any]:
        """Means over the P-frames, the last frame's values and the gains over static / share of the oracle's gain."""
        p = [f for f in self.frames if f.kind == "P"]
        last = self.frames[-1].methods[method] if self.frames else MethodFrame()
        s: dict[str, Any] = {
            "psnr_mean_p": _nanmean([f.methods[method].psnr for f in p]),
            "ssim_mean_p": _nanmean([f.methods[method].ssim for f in p]),
            "psnr_last": _json_number(last.psnr),
            "ssim_last": _json_number(last.ssim),
            "end_to_end_ms_mean_p": _nanmean([f.methods[method].ms.get("end_to_end", 0.0) for f in p]),
        }
        if self.info.get("has_ground_truth"):
            s["motion_error_mm_mean_p"] = _nanmean([f.methods[method].motion_error_mm for f in p])
            s["motion_error_mm_last"] = _json_number(last.motion_error_mm)
            s["motion_error_seen_mm_last"] = _json_number(last.motion_error_seen_mm)
            s["motion_error_unseen_mm_last"] = _json_number(last.motion_error_unseen_mm)
            if last.motion_error_kinds_mm:
                s["motion_error_kinds_mm_last"] = {k: _json_number(v) for k, v in last.motion_error_kinds_mm.items()}
        if "static" in self.methods and self.frames:
            st = self.frames[-1].methods["static"]
            s["delta_psnr_last_vs_static"] = _json_number(last.psnr - st.psnr)
            s["delta_ssim_last_vs_static"] = _json_number(last.ssim - st.ssim)
            s["delta_psnr_mean_p_vs_static"] = _nanmean([f.methods[method].psnr - f.methods["static"].psnr for f in p])
            mv, ms_ = last.motion_error_kinds_mm.get("moving"), st.motion_error_kinds_mm.get("moving")
            if mv is not None and ms_ is not None and ms_ > 1e-9:
                s["displacement_recovered_last"] = _json_number(1.0 - mv / ms_)  # of the moving parts' true displacement
            mv, ms_ = last.motion_error_kinds_mm.get("moving_seen"), st.motion_error_kinds_mm.get("moving_seen")
            if mv is not None and ms_ is not None and ms_ > 1e-9:
                s["displacement_recovered_seen_last"] = _json_number(1.0 - mv / ms_)  # of the parts seen at the keyframe (entering excluded)
            if "oracle" in self.methods:
                orc = self.frames[-1].methods["oracle"]
                gain = orc.psnr - st.psnr
                s["oracle_gain_share_last"] = _json_number((last.psnr - st.psnr) / gain) if abs(gain) > 1e-6 else None
                gains = [(f.methods[method].psnr - f.methods["static"].psnr, f.methods["oracle"].psnr - f.methods["static"].psnr) for f in p]
                num = sum(g for g, o in gains if math.isfinite(g) and math.isfinite(o))
                den = sum(o for g, o in gains if math.isfinite(g) and math.isfinite(o))
                s["oracle_gain_share_mean_p"] = (num / den) if abs(den) > 1e-6 else None
        return s


_DIS_PRESETS = ("ultrafast", "fast", "medium")


class FlowEstimator:
    """Dense optical flow (OpenCV DIS) between consecutive decoded frames of every camera, as FrameMotion samples.

    One DIS object per camera (they are not thread-safe); cameras run in parallel on a thread pool (OpenCV
    releases the interpreter lock), as a client would run it.

    Args:
        cameras: number of cameras C.
        preset: DIS preset "ultrafast" | "fast" | "medium".
        block: block side, pixels: the flow is averaged over ``block`` x ``block`` blocks, one sample each.
        threads: worker threads (None: min(C, CPU count)).
    """

    def __init__(self, cameras: int, *, preset: str = "medium", block: int = FLOW_BLOCK, threads: int | None = None):
        import cv2

        if preset not in _DIS_PRESETS:
            raise ValueError(f"optical flow baseline: unknown DIS preset {preset!r}; choose from {', '.join(_DIS_PRESETS)}")
        code = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST, "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[preset]
        self._dis = [cv2.DISOpticalFlow_create(code) for _ in range(cameras)]
        self.block = int(block)
        self.threads = max(1, min(cameras, threads or os.cpu_count() or 1))
        self._pool = None

    def __call__(self, images_t: Sequence[np.ndarray], images_prev: Sequence[np.ndarray], index: int):
        """Flow from frame t to t-1 per camera -> list of ``codgs_warp.codec.FrameMotion`` (kind "P").

        For camera c the flow ``f`` with ``I_t(x) ~ I_{t-1}(x + f(x))`` is averaged per block; each block gives
        dst = the block centre in frame t, src = dst + mean flow (the codec's convention: src in frame t-1),
        size = (block, block). ``images_t`` / ``images_prev``: per camera uint8 [H,W,3] RGB.
        """
        if len(images_t) != len(self._dis) or len(images_prev) != len(self._dis):
            raise ValueError(f"optical flow baseline: {len(images_t)} / {len(images_prev)} images for {len(self._dis)} cameras")
        jobs = list(range(len(self._dis)))
        if self.threads > 1:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="codgs-flow")
            return list(self._pool.map(lambda c: self._one(c, images_t[c], images_prev[c], index), jobs))
        return [self._one(c, images_t[c], images_prev[c], index) for c in jobs]

    def _one(self, cam: int, a, b, index: int):
        import cv2

        from .codec import FrameMotion

        if a is None or b is None:
            raise ValueError(f"optical flow baseline: camera {cam} has no decoded image at frame {index}")
        ga = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY)
        gb = cv2.cvtColor(np.ascontiguousarray(b), cv2.COLOR_RGB2GRAY)
        flow = self._dis[cam].calc(ga, gb, None)  # [H,W,2] (dx, dy): ga(x) ~ gb(x + flow)
        block = self.block
        H, W = ga.shape
        hb, wb = H // block, W // block
        f = flow[: hb * block, : wb * block].reshape(hb, block, wb, block, 2).mean(axis=(1, 3))
        jj, ii = np.meshgrid(np.arange(wb), np.arange(hb))
        dst = np.stack([jj * block + block / 2.0, ii * block + block / 2.0], -1).reshape(-1, 2).astype(np.float32)
        src = (dst + f.reshape(-1, 2)).astype(np.float32)
        size = np.full((dst.shape[0], 2), block, np.int32)
        return FrameMotion(index=index, kind="P", dst=dst, src=src, size=size)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def flow_motions(images_t: Sequence[np.ndarray], images_prev: Sequence[np.ndarray], index: int, *, block: int = FLOW_BLOCK, preset: str = "medium"):
    """One-shot :class:`FlowEstimator` (single thread): per camera FrameMotion samples of the flow t -> t-1."""
    return FlowEstimator(len(images_t), preset=preset, block=block, threads=1)(images_t, images_prev, index)


def run_info(device=None) -> dict[str, Any]:
    """Versions (python, codgs_warp, warp, numpy, av, opencv), the git commit of the package and the device's name."""
    import platform
    import subprocess

    from . import __version__

    versions = {"python": platform.python_version(), "codgs_warp": __version__, "warp": wp.config.version, "numpy": np.__version__}
    for mod, key in (("av", "av"), ("cv2", "opencv")):
        try:
            versions[key] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - a missing optional module is reported as absent
            versions[key] = None
    commit = None
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        r = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if r.returncode == 0:
            commit = r.stdout.strip()
            dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5)
            if dirty.returncode == 0 and dirty.stdout.strip():
                commit += "+dirty"
    except (OSError, subprocess.SubprocessError):
        pass
    dev = get_device(device)
    return {
        "device": str(dev),
        "card": getattr(dev, "name", str(dev)),
        "versions": versions,
        "commit": commit,
    }


def _config_dict(config) -> dict[str, Any]:
    if dataclasses.is_dataclass(config):
        d = dataclasses.asdict(config)
    else:
        d = dict(getattr(config, "__dict__", {}))
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _stats_dict(stats) -> dict | None:
    if stats is None:
        return None
    if dataclasses.is_dataclass(stats):
        d = dataclasses.asdict(stats)
    elif isinstance(stats, dict):
        d = dict(stats)
    else:
        d = {k: v for k, v in vars(stats).items() if not k.startswith("_")}

    def clean(v):
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, (np.integer, np.floating)):
            return v.item()
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    return {k: clean(v) for k, v in d.items()}


class StreamController:
    """Plays a dataset's train-camera streams through the CoDGS update and renders the test cameras.

    Args:
        dataset: a ``codgs_warp.io.Dataset`` (or a path, opened with ``open_dataset``).
        config: ``codgs_warp.config.UpdateConfig`` (or a preset name "light" | "medium" | "heavy").
        device: Warp device (None: CUDA when present, else CPU).
        keyframes: a keyframe source overriding the dataset's: a path in any form of
            :func:`codgs_warp.io.keyframes.open_keyframes` (a ``%06d.ply`` folder, one PLY for frame 0, an INRIA 3DGS
            output folder, a Dynamic 3D Gaussians ``params.npz``) or a :class:`~codgs_warp.io.keyframes.KeyframeSource`.
        on_missing_keyframe: "error" (stop with a ValueError) or "propagate" (warn, keep the current Gaussians).
            Frame 0 always needs a keyframe.
        baselines: any of "static", "oracle" (needs ground truth), "flow".
        evaluate: compute PSNR/SSIM/motion error (False: only the timings, e.g. for throughput).
        keep_renders: keep the rendered test views in each :class:`MethodFrame` (for videos).
        threads: decoder threads (or processes) of the MultiViewReader (None: its default).
        decode_backend: "thread" or "process" (spawned decoder processes; see ``codgs_warp.codec.multiview``).
        flow_preset: DIS preset of the flow baseline.
        near: near plane of every render (the updates' depth and the test views), metres, or "auto": at every
            keyframe, :func:`codgs_warp.render.scene_near_plane` of that keyframe for the train and test cameras
            (a fraction of their distance to the scene, so that a scene in millimetres renders as one in metres).
            :attr:`near_m` holds the value in use.
        alignment_check: run the alignment check before streaming (default True); min_alignment_psnr: its threshold (dB).
        warmup: load the Warp kernels before the first frame (default True), so that compilation is not timed.
    """

    def __init__(
        self,
        dataset,
        config,
        *,
        device=None,
        keyframes=None,
        on_missing_keyframe: Literal["error", "propagate"] = "error",
        baselines: Sequence[str] = (),
        evaluate: bool = True,
        keep_renders: bool = False,
        threads: int | None = None,
        decode_backend: Literal["thread", "process"] = "thread",
        flow_preset: str = "medium",
        near: float | Literal["auto"] = "auto",
        alignment_check: bool = True,
        min_alignment_psnr: float | None = None,
        warmup: bool = True,
    ):
        from .config import UpdateConfig

        if isinstance(dataset, (str, os.PathLike)):
            from .io import open_dataset

            dataset = open_dataset(dataset)
        if isinstance(config, str):
            config = UpdateConfig.preset(config)
        if on_missing_keyframe not in ("error", "propagate"):
            raise ValueError(f"on_missing_keyframe must be 'error' or 'propagate', got {on_missing_keyframe!r}")
        baselines = tuple(dict.fromkeys(b.strip() for b in baselines if b and b.strip()))
        for b in baselines:
            if b not in ("static", "oracle", "flow"):
                raise ValueError(f"unknown baseline {b!r}: choose from static, oracle, flow")
        root = getattr(dataset, "root", "dataset")
        if "oracle" in baselines and not getattr(dataset, "has_ground_truth", False):
            raise ValueError(f"{root}: the oracle baseline needs ground truth (a synthetic dataset)")
        self.dataset = dataset
        self.config = config
        self.device = get_device(device)
        from .io.keyframes import KeyframeSource, open_keyframes

        if keyframes is None or isinstance(keyframes, KeyframeSource):
            self.keyframe_source = keyframes
        else:
            self.keyframe_source = open_keyframes(keyframes)
        self.keyframes_dir = None if self.keyframe_source is None else self.keyframe_source.path  # the path read
        from .alignment import DEFAULT_MIN_PSNR

        self.alignment_check = bool(alignment_check)
        self.min_alignment_psnr = DEFAULT_MIN_PSNR if min_alignment_psnr is None else float(min_alignment_psnr)
        self.warmup = bool(warmup)
        self.alignment = None  # the AlignmentReport of prepare(), when the check ran
        self._prepared: dict | None = None
        self.on_missing_keyframe = on_missing_keyframe
        self.baselines = baselines
        self.methods = ("codec",) + baselines
        self.evaluate = evaluate
        self.keep_renders = keep_renders
        self.threads = threads
        self.decode_backend = decode_backend
        if flow_preset not in _DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {flow_preset!r}: choose from {', '.join(_DIS_PRESETS)}")
        self.flow_preset = flow_preset
        if near != "auto":
            from .render import _as_near

            near = _as_near(near, "StreamController")
        self.near = near
        self.near_m: float | None = None
        """The near plane in use, metres (set at every keyframe)."""
        self._check_streams()
        self.train = dataset.train
        self.test = dataset.test
        self.background = tuple(getattr(dataset, "background", (0.0, 0.0, 0.0)))
        self.states: dict[str, Gaussians] = {}
        self._backup: Gaussians | None = None
        self._visible: np.ndarray | None = None
        self._kinds: dict[str, np.ndarray] | None = None
        self._gt_ok = False
        self._updater = None
        self._flow_updater = None
        self._rasterizer = None
        self.result: StreamResult | None = None
        self._motions: list | None = None

    # ------------------------------------------------------------------ checks
    def _check_streams(self) -> None:
        ds = self.dataset
        root = getattr(ds, "root", "dataset")
        videos = list(ds.train_videos)
        C = ds.train.count
        if len(videos) != C:
            raise ValueError(f"{root}: {len(videos)} train-camera streams but the calibration has {C} train cameras; every calibrated camera needs exactly one stream")
        from .codec import probe

        for name, path in zip(ds.train.names, videos):
            if not os.path.isfile(path):
                raise OSError(f"{path}: stream of train camera {name} not found")
            info = probe(path)
            if (info.width, info.height) != (ds.train.width, ds.train.height):
                raise ValueError(f"{path}: stream of camera {name} is {info.width}x{info.height} but its calibration is {ds.train.width}x{ds.train.height}")

    # ------------------------------------------------------------------ state
    @property
    def gaussians(self) -> Gaussians | None:
        """The codec method's current Gaussians (those of the frame last yielded by :meth:`stream`)."""
        return self.states.get("codec")

    @property
    def motions(self) -> list | None:
        """The decoded ``FrameMotion`` of every train camera (rig order) of the frame last yielded by :meth:`stream`
        (not kept for earlier frames)."""
        return self._motions

    @property
    def updater(self):
        """The codec method's :class:`~codgs_warp.motion.MotionUpdater` (None before the first :meth:`stream`): its
        ``voxel_field()``, ``correspondences()`` and ``selected_scale()`` describe the last P-frame's update."""
        return self._updater

    def _load_keyframe(self, t: int) -> Gaussians | None:
        if self.keyframe_source is not None:
            return self.keyframe_source.load(t, device=self.device)
        if t in set(self.dataset.keyframe_indices):
            g = self.dataset.load_keyframe(t, device=self.device)
            return g.to(self.device) if g is not None and g.device != self.device else g
        return None

    def _reset(self, g: Gaussians) -> None:
        self.states = {"codec": g}
        for b in self.baselines:
            self.states[b] = g.copy()
        self._backup = g.copy()
        self._set_near(g)
        for up in (self._updater, self._flow_updater):
            if up is not None:
                up.set_keyframe(g)  # scene length scale, voxel grid origins and floor from this keyframe
        ds = self.dataset
        self._gt_ok = False
        self._visible = None
        self._kinds = None
        if getattr(ds, "has_ground_truth", False):
            gt_means, _ = ds.ground_truth(0)
            if gt_means.shape[0] == g.count:
                self._gt_ok = True
                vis = ds.ground_truth_visible()
                self._visible = None if vis is None else np.asarray(vis, dtype=bool).reshape(-1)
                if hasattr(ds, "ground_truth_kinds"):
                    try:
                        self._kinds = {str(k): np.asarray(v, dtype=bool).reshape(-1) for k, v in ds.ground_truth_kinds().items()}
                        if "static" in self._kinds:
                            self._kinds["moving"] = ~self._kinds["static"]  # every part that moves, for the share recovered
                            if self._visible is not None and self._visible.shape == self._kinds["moving"].shape:
                                # what motion vectors can move at all: moving, seen at the keyframe, not entering the view later
                                self._kinds["moving_seen"] = self._kinds["moving"] & self._visible & ~self._kinds.get("entering", np.zeros_like(self._visible))
                    except (OSError, ValueError) as e:
                        warnings.warn(f"{getattr(ds, 'root', 'dataset')}: no motion-kind labels ({e}); motion error per kind not reported")
            elif "oracle" in self.baselines or self.evaluate:
                warnings.warn(f"{getattr(ds, 'root', 'dataset')}: the keyframe has {g.count} Gaussians but the ground truth {gt_means.shape[0]}: no motion error, no oracle")

    def _set_near(self, g: Gaussians) -> None:
        """The near plane of every render from this keyframe on: fixed, or a fraction of the cameras' distance to it."""
        from .render import Rasterizer, scene_near_plane

        if self.near == "auto":
            means = g.means_numpy()
            near = min(scene_near_plane(means, self.train), scene_near_plane(means, self.test))
        else:
            near = float(self.near)
        self.near_m = near
        if self.result is not None:
            self.result.info["near_m"] = near  # the last keyframe's
        if self._rasterizer is not None:
            self._rasterizer.near = near
        for up in (self._updater, self._flow_updater):
            if up is not None:
                # MotionUpdater.step renders depth with its own Rasterizer at that rasterizer's near plane
                if up._rasterizer is None:
                    up._rasterizer = Rasterizer(up.device)
                up._rasterizer.near = near

    def _warn_configuration(self, g: Gaussians) -> None:
        """Warn once, at the stream's first keyframe, of what makes the update unable to move anything
        (:func:`codgs_warp.checks.configuration_warnings`)."""
        from .checks import configuration_warnings

        root = getattr(self.dataset, "root", "dataset")
        for msg in configuration_warnings(self.train, self.test, self.config, g, near=self.near_m or 0.01):
            warnings.warn(f"{root}: {msg}", stacklevel=3)

    def _drop_oracle(self, mfs: dict) -> None:
        """Remove the oracle baseline from this run (the keyframe is not the ground truth's): no oracle row, rather
        than one that shows the keyframe under the oracle's name."""
        self.baselines = tuple(b for b in self.baselines if b != "oracle")
        self.methods = ("codec",) + self.baselines
        self.states.pop("oracle", None)
        mfs.pop("oracle", None)
        if self.result is not None:
            self.result.methods = self.methods
            self.result.info["baselines"] = list(self.baselines)

    def _missing_keyframe_message(self, t: int, *, i_frame: bool = False) -> str:
        """The error for a frame without keyframe: which source was read and every form a keyframe can take."""
        from .io.keyframes import KEYFRAME_FORMS

        ds = self.dataset
        root = getattr(ds, "root", "dataset")
        if self.keyframe_source is not None:
            src = self.keyframe_source.describe()
        else:
            src = f"{root} (the dataset's keyframes: {'frames ' + str(list(ds.keyframe_indices)[:8]) if ds.keyframe_indices else 'none'})"
        how = f"give --keyframes PATH (keyframes=...): {KEYFRAME_FORMS}; the keyframe is a 3DGS trained on frame 0 in the calibration's coordinate frame"
        if not i_frame:
            return f"{src}: no keyframe for frame {t}, the first frame of the stream; the stream needs one to start from: {how}"
        return (f"{src}: frame {t} is an I-frame but has no keyframe; {how}; or let the stream propagate through it "
                "(--propagate, on_missing_keyframe='propagate'), or re-encode with a longer I-frame period (--gop)")

    def prepare(self) -> dict:
        """What :meth:`stream` does once before its first frame: load the kernels (``warmup=True``) and run the
        alignment check (``alignment_check=True``). Call it first to do that outside a progress bar; a later
        ``stream()`` reuses the result. Returns {"warmup_ms": float | None, "alignment": AlignmentReport | None}."""
        if self._prepared is None:
            warm = self._warm_up() if self.warmup else None
            self.alignment = self._check_alignment() if self.alignment_check else None
            self._prepared = {"warmup_ms": warm, "alignment": self.alignment}
        return self._prepared

    def _warm_up(self) -> float:
        """Load (on a first run compile) every kernel module on the device (:func:`codgs_warp._warp.load_kernels`)
        before the first frame, so that no stage's time includes it; returns ms."""
        from ._warp import load_kernels

        if self._rasterizer is None:
            self._build()
        t0 = time.perf_counter()
        load_kernels(self.device)
        self._sync()
        return (time.perf_counter() - t0) * 1000.0

    def _check_alignment(self):
        """The alignment check of frame 0's keyframe against frame 0 of the train streams (None when frame 0 has no
        keyframe: the loop then stops with the missing-keyframe error). Warns when it fails."""
        from .alignment import check_alignment, first_frames

        g = self._load_keyframe(0)
        if g is None:
            return None
        if self._rasterizer is None:
            self._build()
        self._set_near(g)  # the check renders the keyframe: at the near plane the stream will use
        images = first_frames(list(self.dataset.train_videos))
        cams = getattr(self.keyframe_source, "cameras", None)
        report = check_alignment(g, self.train, images, background=self.background, min_psnr=self.min_alignment_psnr,
                                 rasterizer=self._rasterizer, training_cameras=cams)
        if not report.ok:
            warnings.warn(f"{getattr(self.dataset, 'root', 'dataset')}: {report.message()}")
        return report

    # ------------------------------------------------------------------ building blocks
    def _build(self) -> None:
        from .motion import MotionUpdater
        from .render import Rasterizer

        self._updater = MotionUpdater(self.config, self.train, device=self.device, timing=True)
        if "flow" in self.baselines:
            self._flow_updater = MotionUpdater(self.config, self.train, device=self.device, timing=True)
        self._rasterizer = Rasterizer(device=self.device)
        self._test_arrays = self.test.warp_arrays(self.device)

    def _sync(self) -> None:
        wp.synchronize_device(self.device)

    def _render(self, g: Gaussians) -> tuple[np.ndarray | None, float]:
        """Render the test views: (float32 [C_test,H,W,3] in [0,1], or None when nothing needs them on the host; ms)."""
        self._sync()
        t0 = time.perf_counter()
        buf = self._rasterizer.render(g, self.test, mode="rgb", background=self.background, camera_arrays=self._test_arrays)
        self._sync()
        ms = (time.perf_counter() - t0) * 1000.0
        if not (self.evaluate or self.keep_renders):
            return None, ms  # a timing run: the views stay on the device, as a viewer would display them
        rgb = buf.rgb.numpy().reshape(self.test.count, self.test.height, self.test.width, 3)  # float32
        return np.clip(rgb, 0.0, 1.0).astype(np.float32, copy=False), ms  # clip makes the only copy (off the rasterizer's buffer)

    def _step(self, updater, g: Gaussians, motions, what: str, t: int) -> tuple[dict[str, float], bool, Any]:
        """Run one update on ``g``; roll back on NaN/Inf. Returns (stage ms, skipped, stats)."""
        self._backup.assign(g)
        self._sync()
        t0 = time.perf_counter()
        stats = updater.step(g, motions)
        self._sync()
        wall = (time.perf_counter() - t0) * 1000.0
        ms = {s: float(v) for s, v in (getattr(updater, "stage_ms", None) or {}).items() if s in _UPDATE_STAGES}
        if not ms:
            ms = {"update": wall}
        if not self._all_finite(g):
            means, quats = g.means_numpy(), g.quats_numpy()
            bad = int((~np.isfinite(means).all(1) | ~np.isfinite(quats).all(1)).sum())
            warnings.warn(f"frame {t}: the {what} update produced NaN/Inf in {bad} Gaussians; update skipped, previous state kept")
            g.assign(self._backup)
            return ms, True, _stats_dict(stats)
        return ms, False, _stats_dict(stats)

    @staticmethod
    def _all_finite(g: Gaussians) -> bool:
        """True when no mean or quaternion holds NaN/Inf: a device-side sum (one NaN/Inf makes it non-finite),
        so only two small vectors come back to the host."""
        if g.count == 0:
            return True
        return bool(np.isfinite(np.asarray(wp.utils.array_sum(g.means))).all() and np.isfinite(np.asarray(wp.utils.array_sum(g.quats))).all())

    def _evaluate(self, mf: MethodFrame, g: Gaussians, rgb: np.ndarray, ref: np.ndarray | None, gt_means: np.ndarray | None) -> None:
        if ref is not None:
            if ref.shape != rgb.shape:
                raise ValueError(f"{getattr(self.dataset, 'root', 'dataset')}: reference images have shape {ref.shape}, renders {rgb.shape}")
            p = np.atleast_1d(_metrics.psnr(rgb, ref))
            s = np.atleast_1d(_metrics.ssim(rgb, ref))
            mf.psnr_per_camera = [float(v) for v in p]
            mf.ssim_per_camera = [float(v) for v in s]
            finite = p[np.isfinite(p)]
            mf.psnr = float(finite.mean()) if finite.size else (math.inf if p.size else math.nan)
            mf.ssim = float(s.mean())
        if gt_means is not None:
            means = g.means_numpy()
            mf.motion_error_mm, mf.motion_error_p95_mm = _metrics.motion_error_mm(means, gt_means)
            if self._visible is not None and self._visible.shape[0] == means.shape[0]:
                mf.motion_error_seen_mm, mf.motion_error_seen_p95_mm = _metrics.motion_error_mm(means, gt_means, self._visible)
                mf.motion_error_unseen_mm, mf.motion_error_unseen_p95_mm = _metrics.motion_error_mm(means, gt_means, ~self._visible)
            for kind, mask in (self._kinds or {}).items():
                if mask.shape[0] == means.shape[0] and mask.any():
                    mf.motion_error_kinds_mm[kind] = _metrics.motion_error_mm(means, gt_means, mask)[0]

    def _set_oracle(self, t: int) -> tuple[np.ndarray | None, float]:
        """Move the oracle to the ground truth of frame t; returns (gt means [N,3], upload ms), or (None, 0) where
        the ground truth of frame t holds NaN/Inf (warned: that frame has no motion error and no oracle value)."""
        if not self._gt_ok:
            return None, 0.0
        means, quats = self.dataset.ground_truth(t)
        means = np.ascontiguousarray(means, dtype=np.float32).reshape(-1, 3)
        bad = ~(np.isfinite(means).all(axis=1) & np.isfinite(np.asarray(quats, dtype=np.float32).reshape(-1, 4)).all(axis=1))
        if bad.any():
            ds = self.dataset
            root = getattr(ds, "root", "dataset")
            src = os.path.join(root, "gt", f"{t:06d}.npz") if getattr(ds, "layout", None) == "synthetic" else f"{root}: ground truth"
            warnings.warn(f"{src}: the ground truth of frame {t} has NaN/Inf in {int(bad.sum())} of {bad.size} Gaussians; "
                          f"frame {t} is left out of the motion error and the oracle")
            return None, 0.0
        if "oracle" in self.states:
            g = self.states["oracle"]
            t0 = time.perf_counter()
            g.means.assign(wp.array(means, dtype=wp.vec3, device=self.device))
            g.quats.assign(wp.array(np.ascontiguousarray(quats, dtype=np.float32).reshape(-1, 4), dtype=wp.vec4, device=self.device))
            self._sync()
            return means, (time.perf_counter() - t0) * 1000.0
        return means, 0.0

    # ------------------------------------------------------------------ the loop
    def stream(self, frames: int | None = None, *, start: int = 0) -> Iterator[FrameResult]:
        """Play the stream, yielding one :class:`FrameResult` per decoded frame (frames start .. frames-1; more frames
        than the stream has warn, and ``metrics.json`` keeps both counts: ``frames_requested``, ``frames``).

        ``start``: frames before it are decoded but neither updated, rendered nor evaluated, and the stream begins
        at frame ``start``, which needs a keyframe (an I-frame): a restart from a later I-frame.

        While a result is being handled by the caller, :attr:`gaussians` holds the codec state of that frame and
        the reader decodes the next frame. After the last frame, :attr:`result` holds the :class:`StreamResult`.
        """
        from .codec import MultiViewReader

        ds = self.dataset
        root = getattr(ds, "root", "dataset")
        total = int(ds.num_frames) if frames is None else min(int(frames), int(ds.num_frames))
        if frames is not None and int(frames) > int(ds.num_frames):
            warnings.warn(f"{root}: {int(frames)} frames requested but the stream has {ds.num_frames}; streaming {ds.num_frames}")
        if total <= 0:
            raise ValueError(f"{root}: nothing to stream ({total} frames)")
        if not 0 <= int(start) < total:
            raise ValueError(f"{root}: cannot start the stream at frame {start}: it has frames 0..{total - 1}")
        if self._rasterizer is None:
            self._build()
        info = run_info(self.device)
        info.update(
            dataset=str(root),
            layout=getattr(ds, "layout", None),
            fps=getattr(ds, "fps", None),
            train_cameras=int(self.train.count),
            test_cameras=int(self.test.count),
            resolution=[int(self.train.width), int(self.train.height)],
            config=_config_dict(self.config),
            baselines=list(self.baselines),
            has_ground_truth=bool(getattr(ds, "has_ground_truth", False)),
            keyframe_source=self.keyframe_source.describe() if self.keyframe_source is not None else "dataset",
            frames_requested=int(ds.num_frames) if frames is None else int(frames),
            frames_available=int(ds.num_frames),
        )
        prep = self.prepare()
        info["warmup_ms"] = prep["warmup_ms"]
        if prep["alignment"] is not None:
            info["alignment"] = prep["alignment"].to_dict()
        self.states = {}  # a second stream() starts again from the first keyframe
        results: list[FrameResult] = []
        self.result = StreamResult(frames=results, info=info, methods=self.methods)
        with_images = "flow" in self.baselines
        # copy=False: with the process backend the vectors are views of the decoders' shared memory, read before the
        # next frame is (the flow baseline keeps the previous frame's images, so it needs frames of their own)
        reader = MultiViewReader(list(ds.train_videos), names=list(self.train.names), with_images=with_images, threads=self.threads, prefetch=True, backend=self.decode_backend, copy=with_images)
        prev_images = None
        flow = None
        it = iter(reader)
        try:
            expected = 0
            while expected < total:
                loop_t0 = time.perf_counter()
                frame = next(it, None)
                if frame is None:
                    warnings.warn(f"{root}: the train streams end after frame {expected - 1}; {total} frames were expected, stopping there")
                    break
                t = int(frame.index)
                if t >= total:
                    break
                if t < expected:
                    raise ValueError(f"{root}: the reader went back from frame {expected - 1} to frame {t}")
                if t > expected:
                    gap = f"frame {expected}" if t == expected + 1 else f"frames {expected}..{t - 1}"
                    warnings.warn(f"{root}: {gap} did not decode and {'is' if t == expected + 1 else 'are'} skipped; frame {t} is applied to the last state")
                expected = t + 1
                if t < start:
                    continue  # decoded only: the stream begins at the keyframe `start`
                decode_ms = float(frame.decode_ms)
                wait_ms = float(getattr(frame, "wait_ms", 0.0))
                kind = frame.kind
                mfs = {m: MethodFrame() for m in self.methods}
                is_key = False
                if kind == "I" or not self.states:
                    first = not self.states
                    t0 = time.perf_counter()
                    g = self._load_keyframe(t)
                    if g is None:
                        if not self.states:
                            raise ValueError(self._missing_keyframe_message(t))
                        if self.on_missing_keyframe == "error":
                            raise ValueError(self._missing_keyframe_message(t, i_frame=True))
                        warnings.warn(f"{root}: no keyframe for I-frame {t}; propagating the current Gaussians")
                        for m in self.methods:
                            mfs[m].ms.update(decode=decode_ms)
                    else:
                        self._reset(g)
                        self._sync()
                        key_ms = (time.perf_counter() - t0) * 1000.0
                        if first:
                            self._warn_configuration(g)
                            if "oracle" in self.baselines and not self._gt_ok:
                                self._drop_oracle(mfs)  # warned in _reset: the keyframe is not the ground truth's
                        is_key = True
                        for m in self.methods:
                            mfs[m].ms.update(decode=decode_ms, keyframe=key_ms)
                else:
                    mfs["codec"].ms["decode"] = decode_ms
                    ms, skipped, stats = self._step(self._updater, self.states["codec"], frame.motions, "codec", t)
                    mfs["codec"].ms.update(ms)
                    mfs["codec"].skipped, mfs["codec"].stats = skipped, stats
                rgb_codec, render_ms = self._render(self.states["codec"])
                mfs["codec"].ms["render"] = render_ms
                mfs["codec"].ms["loop"] = (time.perf_counter() - loop_t0) * 1000.0
                mfs["codec"].ms["decode_wait"] = wait_ms

                # ---- baselines (outside the codec loop's wall time)
                images = [m.image for m in frame.motions] if with_images else None
                renders = {"codec": rgb_codec}
                gt_means = None
                if self._gt_ok and (self.evaluate or "oracle" in self.baselines):
                    gt_means, oracle_ms = self._set_oracle(t)
                    if "oracle" in self.states:
                        mfs["oracle"].ms.setdefault("decode", decode_ms)
                        mfs["oracle"].ms["update"] = oracle_ms
                for b in self.baselines:
                    if b == "oracle" and gt_means is None:
                        continue  # no usable ground truth at this frame (warned): no oracle value, not the keyframe's
                    if kind == "P" and not is_key and b == "flow":
                        mfs[b].ms["decode"] = decode_ms
                        if prev_images is None:
                            raise ValueError(f"{root}: the flow baseline has no previous frame at frame {t}")
                        t0 = time.perf_counter()
                        if flow is None:
                            flow = FlowEstimator(self.train.count, preset=self.flow_preset, threads=self.threads)
                        fm = flow(images, prev_images, t)
                        mfs[b].ms["flow"] = (time.perf_counter() - t0) * 1000.0
                        ms, skipped, stats = self._step(self._flow_updater, self.states[b], fm, "flow", t)
                        mfs[b].ms.update(ms)
                        mfs[b].skipped, mfs[b].stats = skipped, stats
                    elif kind == "P" and not is_key:
                        mfs[b].ms["decode"] = decode_ms
                    renders[b], mfs[b].ms["render"] = self._render(self.states[b])
                prev_images = images
                for m in self.methods:
                    mfs[m].ms["end_to_end"] = sum(mfs[m].ms.get(s, 0.0) for s in _E2E_STAGES)

                ref = None
                if self.evaluate:
                    ref = ds.reference_images(t)
                    ref = None if ref is None else np.asarray(ref)
                    for m in self.methods:
                        if m in renders:
                            self._evaluate(mfs[m], self.states[m], renders[m], ref, gt_means)
                if self.keep_renders:
                    for m in self.methods:
                        mfs[m].render = renders.get(m)
                fr = FrameResult(index=t, kind=kind, methods=mfs, reference=ref if self.keep_renders else None, keyframe=is_key)
                results.append(fr)
                self._motions = frame.motions
                yield fr
        finally:
            close = getattr(reader, "close", None)
            if close is not None:
                close()
            if flow is not None:
                flow.close()

    def run(self, frames: int | None = None) -> StreamResult:
        """Play the whole stream (or its first ``frames`` frames) and return the :class:`StreamResult`."""
        for _ in self.stream(frames):
            pass
        return self.result
