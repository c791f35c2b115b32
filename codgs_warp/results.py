"""Results of a streamed run and their JSON: per method and frame (:class:`MethodFrame`), per frame
(:class:`FrameResult`), the whole run (:class:`StreamResult`, whose :meth:`~StreamResult.to_dict` is ``metrics.json``),
and the helpers that make values JSON-ready (finite numbers or null, dataclass configs and statistics as dicts).

:class:`codgs_warp.stream.StreamController` fills them; the command line and the bench read them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import subprocess
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from . import __version__
from ._warp import get_device
from .baselines import CEILING, FLOOR
from .stages import REQUIRED_STAGES, STAGES

__all__ = [
    "MethodFrame",
    "FrameResult",
    "StreamResult",
    "METRIC_SERIES",
    "json_number",
    "nanmean",
    "config_dict",
    "stats_dict",
    "json_ready",
    "run_info",
]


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
        ms: stage name -> milliseconds (:data:`codgs_warp.stages.STAGES`).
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


METRIC_SERIES = (
    "psnr",
    "ssim",
    "motion_error_mm",
    "motion_error_p95_mm",
    "motion_error_seen_mm",
    "motion_error_seen_p95_mm",
    "motion_error_unseen_mm",
    "motion_error_unseen_p95_mm",
)
"""The per-frame scalar metrics of a :class:`MethodFrame`, one series each in ``metrics.json`` (and one CSV column)."""


def json_number(v) -> float | None:
    """``v`` as a float, or None where it is None, NaN or infinite (JSON has no NaN)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def nanmean(values) -> float | None:
    """Mean of the finite values (None counts as missing); None when there is none."""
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
        """The ``metrics.json`` dict: the run's description (``info``), the frames, and per method
        (:meth:`method_dict`) its series, stage times and summary. Non-finite values are written as null."""
        out = dict(self.info)
        out["frames"] = len(self.frames)
        out["frame_indices"] = [f.index for f in self.frames]
        out["kinds"] = [f.kind for f in self.frames]
        out["keyframes_used"] = [f.index for f in self.frames if f.keyframe]
        out["methods"] = {name: self.method_dict(name) for name in self.methods}
        return out

    def method_dict(self, name: str) -> dict[str, Any]:
        """One method's entry of ``metrics.json``: per-frame metric series (motion errors only with ground truth),
        per-camera values, ``ms`` per stage (every required stage, and the others that ran), their means over the
        P-frames, skipped frames, update statistics, frame rates and the :meth:`summary`."""
        frames = [f.methods[name] for f in self.frames]
        has_gt = bool(self.info.get("has_ground_truth"))
        m: dict[str, Any] = {}
        for key in METRIC_SERIES:
            if key.startswith("motion_error") and not has_gt:
                continue
            m[key] = [json_number(v) for v in self.series(name, key)]
        if has_gt and any(f.motion_error_kinds_mm for f in frames):
            kinds = sorted({k for f in frames for k in f.motion_error_kinds_mm})
            m["motion_error_kinds_mm"] = {
                k: [json_number(f.motion_error_kinds_mm.get(k)) for f in frames] for k in kinds
            }
        m["psnr_per_camera"] = [[json_number(v) for v in f.psnr_per_camera] for f in frames]
        m["ssim_per_camera"] = [[json_number(v) for v in f.ssim_per_camera] for f in frames]
        stages = [s for s in STAGES if s in REQUIRED_STAGES or any(s in f.ms for f in frames)]
        m["ms"] = {s: [round(float(f.ms.get(s, 0.0)), 4) for f in frames] for s in stages}
        p_frames = [f.methods[name] for f in self.frames if f.kind == "P"]
        m["ms_mean_p_frames"] = {s: nanmean([f.ms.get(s, 0.0) for f in p_frames]) for s in stages}
        m["skipped_frames"] = [f.index for f in self.frames if f.methods[name].skipped]
        if any(f.stats for f in frames):
            m["stats"] = [f.stats for f in frames]
        e2e = m["ms_mean_p_frames"].get("end_to_end")
        m["fps_serial"] = (1000.0 / e2e) if e2e else None
        loop = m["ms_mean_p_frames"].get("loop")
        if loop:
            m["fps_loop"] = 1000.0 / loop
        m["summary"] = self.summary(name)
        return m

    def summary(self, method: str) -> dict[str, Any]:
        """Means over the P-frames, the last frame's values and the gains over static / share of the oracle's gain."""
        p = [f for f in self.frames if f.kind == "P"]
        last = self.frames[-1].methods[method] if self.frames else MethodFrame()
        s: dict[str, Any] = {
            "psnr_mean_p": nanmean([f.methods[method].psnr for f in p]),
            "ssim_mean_p": nanmean([f.methods[method].ssim for f in p]),
            "psnr_last": json_number(last.psnr),
            "ssim_last": json_number(last.ssim),
            "end_to_end_ms_mean_p": nanmean([f.methods[method].ms.get("end_to_end", 0.0) for f in p]),
        }
        if self.info.get("has_ground_truth"):
            s["motion_error_mm_mean_p"] = nanmean([f.methods[method].motion_error_mm for f in p])
            s["motion_error_mm_last"] = json_number(last.motion_error_mm)
            s["motion_error_seen_mm_last"] = json_number(last.motion_error_seen_mm)
            s["motion_error_unseen_mm_last"] = json_number(last.motion_error_unseen_mm)
            if last.motion_error_kinds_mm:
                s["motion_error_kinds_mm_last"] = {k: json_number(v) for k, v in last.motion_error_kinds_mm.items()}
        s.update(self._per_gop(method))
        if FLOOR in self.methods and self.frames:
            s.update(self._gains_over_static(method, p, last))
        return s

    def gops(self) -> list[list[FrameResult]]:
        """The frames streamed, cut into GOPs: a GOP starts at each I-frame (or keyframe) and runs to the frame before
        the next; only GOPs with a P-frame count (the last one may end where the stream stopped)."""
        out: list[list[FrameResult]] = []
        for f in self.frames:
            if f.kind == "I" or f.keyframe or not out:
                out.append([])
            out[-1].append(f)
        return [g for g in out if any(f.kind == "P" for f in g)]

    def _per_gop(self, method: str) -> dict[str, Any]:
        """The summary's per-GOP figures, each averaged over the GOPs (every GOP weighs the same): at the GOP's last
        frame (``*_end_gop``, where drift is largest) and, against static, the mean gain over the GOP's P-frames
        (``delta_psnr_mean_gop_vs_static``) and at its end (``delta_psnr_end_gop_vs_static``); the oracle's share
        of the end-of-GOP gain; on synthetic data the motion error at the GOP's end."""
        gops = self.gops()
        s: dict[str, Any] = {"gops": len(gops), "gop_starts": [g[0].index for g in gops]}
        ends = [g[-1].methods[method] for g in gops]
        s["psnr_end_gop"] = nanmean([m.psnr for m in ends])
        s["ssim_end_gop"] = nanmean([m.ssim for m in ends])
        if self.info.get("has_ground_truth"):
            for key in ("motion_error_mm", "motion_error_seen_mm", "motion_error_unseen_mm"):
                s[f"{key}_end_gop"] = nanmean([getattr(m, key) for m in ends])
        if FLOOR in self.methods and gops:
            st_ends = [g[-1].methods[FLOOR] for g in gops]
            s["delta_psnr_end_gop_vs_static"] = nanmean([m.psnr - t.psnr for m, t in zip(ends, st_ends)])
            s["delta_ssim_end_gop_vs_static"] = nanmean([m.ssim - t.ssim for m, t in zip(ends, st_ends)])
            s["delta_psnr_mean_gop_vs_static"] = nanmean(
                [nanmean([f.methods[method].psnr - f.methods[FLOOR].psnr for f in g if f.kind == "P"]) for g in gops]
            )
            if CEILING in self.methods:
                num = [m.psnr - t.psnr for m, t in zip(ends, st_ends)]
                den = [g[-1].methods[CEILING].psnr - t.psnr for g, t in zip(gops, st_ends)]
                pairs = [(a, b) for a, b in zip(num, den) if math.isfinite(a) and math.isfinite(b)]
                d = sum(b for _, b in pairs)
                s["oracle_gain_share_end_gop"] = (sum(a for a, _ in pairs) / d) if abs(d) > 1e-6 else None
        return s

    def _gains_over_static(self, method: str, p: list[FrameResult], last: MethodFrame) -> dict[str, Any]:
        """The summary's comparisons with the static keyframe (and the oracle, when it ran): gains at the last frame
        and over the P-frames, the share of the moving parts' displacement recovered, the share of the oracle's gain."""
        s: dict[str, Any] = {}
        st = self.frames[-1].methods[FLOOR]
        s["delta_psnr_last_vs_static"] = json_number(last.psnr - st.psnr)
        s["delta_ssim_last_vs_static"] = json_number(last.ssim - st.ssim)
        s["delta_psnr_mean_p_vs_static"] = nanmean([f.methods[method].psnr - f.methods[FLOOR].psnr for f in p])
        for kind, key in (
            ("moving", "displacement_recovered_last"),
            ("moving_seen", "displacement_recovered_seen_last"),
        ):
            # of the moving parts' true displacement; of the parts seen at the keyframe (the entering one excluded)
            mv, ms_ = last.motion_error_kinds_mm.get(kind), st.motion_error_kinds_mm.get(kind)
            if mv is not None and ms_ is not None and ms_ > 1e-9:
                s[key] = json_number(1.0 - mv / ms_)
        if CEILING in self.methods:
            orc = self.frames[-1].methods[CEILING]
            gain = orc.psnr - st.psnr
            s["oracle_gain_share_last"] = json_number((last.psnr - st.psnr) / gain) if abs(gain) > 1e-6 else None
            gains = [
                (f.methods[method].psnr - f.methods[FLOOR].psnr, f.methods[CEILING].psnr - f.methods[FLOOR].psnr)
                for f in p
            ]
            num = sum(g for g, o in gains if math.isfinite(g) and math.isfinite(o))
            den = sum(o for g, o in gains if math.isfinite(g) and math.isfinite(o))
            s["oracle_gain_share_mean_p"] = (num / den) if abs(den) > 1e-6 else None
        return s


def run_info(device=None) -> dict[str, Any]:
    """Versions (python, codgs_warp, warp, numpy, av, opencv), the git commit of the package and the device's name."""
    versions = {
        "python": platform.python_version(),
        "codgs_warp": __version__,
        "warp": wp.config.version,
        "numpy": np.__version__,
    }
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
            dirty = subprocess.run(
                ["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=5,
            )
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


def config_dict(config) -> dict[str, Any]:
    """A config (a dataclass, or any object with attributes) as a JSON-ready dict; tuples become lists."""
    if hasattr(config, "flat"):  # a nested UpdateConfig: its flat knob names
        d = config.flat()
    elif dataclasses.is_dataclass(config):
        d = dataclasses.asdict(config)
    else:
        d = dict(getattr(config, "__dict__", {}))
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def stats_dict(stats) -> dict | None:
    """Update statistics (``UpdateStats``, a dict or an object) as a JSON-ready dict (:func:`json_ready`)."""
    if stats is None:
        return None
    if dataclasses.is_dataclass(stats):
        d = dataclasses.asdict(stats)
    elif isinstance(stats, dict):
        d = dict(stats)
    else:
        d = {k: v for k, v in vars(stats).items() if not k.startswith("_")}
    return json_ready(d)


def json_ready(v):
    """``v`` with every value JSON can hold: NumPy arrays and tuples as lists, NumPy scalars as Python numbers,
    dict keys as strings, NaN/Inf as None (recursively)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): json_ready(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_ready(x) for x in v]
    if isinstance(v, np.ndarray):
        return json_ready(v.tolist())
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return json_ready(float(v))
    if isinstance(v, np.bool_):
        return bool(v)
    return v
