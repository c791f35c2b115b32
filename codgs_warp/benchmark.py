"""The benchmark runner: the speed-accuracy trade of the CoDGS update on synthetic scenes (``codgs-warp bench``,
``python -m codgs_warp.bench``).

For each scene (generated once by :mod:`codgs_warp.synth` and cached: :mod:`codgs_warp.synth.cache`),
one I-frame followed by P-frames:

1. the baselines once — static keyframe, oracle (true motion) and optical flow (OpenCV DIS, lifted through the
   ``light`` configuration);
2. every preset (``--presets``) and, with ``--sweep``, every knob of :class:`codgs_warp.config.UpdateConfig` varied
   one at a time around the ``medium`` preset: voxel scales, MV samples per block, depth resolution, consensus K,
   selection rule, fixed vs auto observation floor, significance test on/off. Each configuration runs a quality pass
   (PSNR / SSIM on the test cameras, motion error against the ground truth, device-synchronised ms per stage); every
   preset also runs a timing pass with nothing else in the loop (throughput with decode overlapped);
3. a table (ms per stage, end-to-end ms, PSNR, SSIM, ΔPSNR over static, share of the oracle's gain recovered, motion
   error), a JSON with versions, card and commit, and a Pareto plot (end-to-end ms against PSNR) as PNG.

Before timing, a short warm-up stream compiles the kernels; times are medians over the P-frames with the 10th and
90th percentiles as spread. PSNR / SSIM / ΔPSNR are means over the P-frames; ``*_last`` the last frame's.
``--quick`` runs the tiny scene on the CPU: the CI smoke test.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from typing import Any, Sequence

import numpy as np

from .baselines import CEILING, FLOOR, FlowBaseline
from .config import UpdateConfig
from .io import open_dataset
from .results import config_dict, json_number, nanmean, run_info
from .stages import P_FRAME_STAGES
from .stream import StreamController
from .synth.cache import synthetic_dataset

__all__ = [
    "run_bench",
    "bench_plan",
    "bench_baselines_unit",
    "bench_config_unit",
    "sweep_configs",
    "bench_row",
    "method_series",
    "format_table",
    "SCENES",
    "SWEEP_KNOBS",
    "SWEEP_VALUES",
    "NOT_SWEPT",
    "ENCODER_VARIANTS",
    "DEFAULT_FRAMES",
    "QUICK_FRAMES",
    "ROW_STAGES",
]

SCENES = ("panoptic-like", "n3dv-like", "tiny")
"""The synthetic scenes the bench runs (presets of :mod:`codgs_warp.synth`)."""
DEFAULT_FRAMES = 16
"""Frames per stream: one I-frame + 15 P-frames, as in the paper's experiments."""
QUICK_FRAMES = 6
"""Frames per stream of ``--quick``."""
WARMUP_FRAMES = 3
"""Frames of the warm-up stream that compiles the kernels before anything is timed."""
ROW_STAGES = P_FRAME_STAGES + ("end_to_end", "loop")
"""The stages a row reports (medians over the P-frames): the summed P-frame stages, their sum and the loop's wall
time."""


SWEEP_VALUES: dict[str, list] = {
    "anchor": ["previous", "keyframe"],
    "scales": [
        (0.05,),
        (0.05, 0.025),
        (0.1, 0.05, 0.025, 0.0125),
        (0.025, 0.0125, 0.00625),
        (0.2, 0.1),
        (0.1, 0.05),
    ],
    "samples_per_block": [1, 4, 16, "all"],
    "depth_factor": [1.0, 0.5, 0.25],
    "consensus": [1, 2, 3],
    "rule": ["ff", "fr", "ir", "own"],
    "tau_obs": ["fixed", "auto"],
    "tau_mot": [0.005, 0.01, 0.02, 0.05],
    "significance": [None, 1e-3],
    "static_vote": [None, 0.3, 0.5, 0.7],
    "static_vote_by": ["voxel", "gaussian"],
    "moving_frames": [1, 2, 3],
    "gaussian_prior": [None, 1.0, 4.0, 16.0],
    "refine_passes": [0, 1, 2],
    "robust_k": [None, 2.0],
    "mv_smoothing": [0, 8],
    "mv_refine": [0, -1, 2, 4],
    "mv_refine_window": [8, 12, 16],
    "index_by": ["pd", "ps"],
    "fit": ["kabsch", "ray"],
    "ray_epsilon": [0.02, 0.05, 0.2],
    "photo_iterations": [-1, 0, 1, 3, 6],
    "photo_stride": [1, 2, 4],
    "photo_scale": [0.025, 0.05, 0.1],
    "photo_levels": [1, 2, 3],
    "photo_huber": [2.0, 5.0, 20.0],
    "photo_prior": [0.0, 0.05, 0.2, 1.0, 3.0],
    "photo_ray_prior": [0.0, 1.0, 3.0, 10.0],
    "photo_margin": [0.0, 2.0, 8.0],
    "photo_f": [0.0, 4.0, 10.0, 20.0],
    "photo_correlation_px": [1.0, 4.0, 16.0, 64.0],
    "photo_edge_tol": [None, 0.005, 0.02, 0.1],
    "photo_min_samples": [6, 16, 32],
    "photo_occlusion": [False, True],
    "photo_occlusion_tol": [0.02, 0.05, 0.2],
    "photo_exposure": [False, True],
    "photo_attribution": [False, True],
    "photo_keyframe_attribution": [False, True],
    "photo_hold": [False, True],
    "photo_enter": ["all", "moved"],
    "track_iterations": [0, 2, 4, 8],
    "track_levels": [1, 2, 3],
    "track_scale": [0.025, 0.05, 0.1],
    "track_stride": [1, 2, 4],
    "track_huber": [1.5, 3.0, 10.0],
    "track_margin": [0.0, 2.0, 8.0],
    "track_f": [0.0, 4.0, 10.0],
    "track_weak": [0.0, 0.02, 0.1],
    "track_quiet": [0.0, 1.5, 4.0],
    "track_occlusion": [False, True],
    "track_occlusion_tol": [0.01, 0.03, 0.05, 0.1],
    "track_hold": [False, True],
    "track_velocity": [False, True],
    "track_attribution": [False, True],
    "track_compose": [False, True],
    "track_min_samples": [6, 16, 32],
    "track_few": ["codec", "guard"],
    "track_unseen": ["codec", "follow"],
    "track_beat_codec": [False, True],
    "track_edge_tol": [None, 0.02, 0.1],
}
"""The values ``--sweep`` gives each knob (flat names of :data:`codgs_warp.config.FLAT`), one at a time around the
medium preset, in the order the rows run."""

SWEEP_KNOBS = tuple(SWEEP_VALUES)
"""The UpdateConfig knobs ``--sweep`` varies (one at a time around the medium preset); the knobs it leaves out are
:data:`NOT_SWEPT`."""

NOT_SWEPT = {
    "scales_m": "an absolute override of scales (swept)",
    "tau_mot_m": "an absolute override of tau_mot (swept)",
    "tau_in": "the inlier tolerance: read only by the 'ir' rule (rule is swept)",
    "tau_in_m": "an absolute override of tau_in",
    "photo_scale_m": "an absolute override of photo_scale (swept)",
    "tau_min": "the floor's lower bound (tau_obs is swept)",
    "tau_0": "the fixed floor's coarsest value (tau_obs is swept)",
    "auto_fraction": "the auto floor's fraction (tau_obs is swept)",
    "nominal_block_px": "the auto floor's assumed block area (tau_obs is swept)",
    "alpha_threshold": "the background cut of the depth samples",
    "svd": "a precision switch: both agree to ~1e-12",
    "max_voxels": "a capacity: changes nothing until exceeded",
    "max_probes": "a capacity: changes nothing until exceeded",
}
"""The flat knobs :data:`SWEEP_KNOBS` leaves out, each with why (a test keeps the two covering every knob)."""


ENCODER_VARIANTS = {
    "ultrafast": {"x264_preset": "ultrafast"},
    "medium+umh": {"x264_preset": "medium", "x264_params": {"me": "umh", "subme": 7, "merange": 24}},
}
"""Sender-side knob ``--sweep encoder``: the x264 motion search of the train streams (the base is ``veryfast``,
the synthetic writer's default); each variant is a dataset of its own (same scene, re-encoded)."""


def sweep_configs(base, knobs=SWEEP_KNOBS) -> list[tuple[str, str, Any]]:
    """(group, label, UpdateConfig) for every knob varied one at a time around ``base`` (the base itself excluded).

    Knobs: :data:`SWEEP_KNOBS` (every knob of :class:`~codgs_warp.config.UpdateConfig` that changes the result, by
    its flat name), each over its values in :data:`SWEEP_VALUES`; variants that cannot exist around ``base`` are left
    out (:func:`_variant`).
    """
    out = []
    for knob in knobs:
        if knob not in SWEEP_VALUES:
            raise ValueError(f"bench: unknown sweep knob {knob!r}; choose from {', '.join(SWEEP_KNOBS)}, encoder")
        for v in SWEEP_VALUES[knob]:
            cur = base.flat()[knob]
            if (tuple(cur) if isinstance(cur, (list, tuple)) else cur) == v:
                continue
            cfg = _variant(base, knob, v)
            if cfg is None:
                continue
            label = f"{knob}={'x'.join(f'{s:g}' for s in v) if isinstance(v, tuple) else v}"
            out.append((f"sweep:{knob}", label, cfg))
    return out


_ANCHORED_ONLY = {
    "gaussian_prior": None,
    "static_vote_by": "voxel",
    "index_by": "auto",
    "mv_smoothing": 0,
    "mv_refine": 0,
}
"""What a variant that leaves the anchored update (``anchor="previous"``, ``fit="kabsch"``) resets: the knobs that
need ``anchor="keyframe"`` (rule "own" becomes "fr")."""


def _variant(base, knob, value):
    """``base`` with ``knob = value``; leaving the anchored update also resets what needs it (:data:`_ANCHORED_ONLY`),
    and robust weights come with a refinement pass. None where the combination cannot exist (a knob of the anchored
    update around a base that is not anchored)."""
    changes = {knob: value}
    if (knob == "anchor" and value == "previous") or (knob == "fit" and value == "kabsch"):
        changes.update({k: v for k, v in _ANCHORED_ONLY.items() if k != knob})
        changes["anchor"] = "previous"
        if base.select.rule == "own":
            changes["rule"] = "fr"
        if knob == "fit":
            changes["refine_passes"] = 0
    if knob == "index_by" and value in ("pd", "ps") and base.select.rule == "own":
        changes["rule"] = "fr"  # the "own" rule scores voxels keyed by owner
    if knob == "robust_k" and value is not None and base.rigid.refine_passes == 0:
        changes["refine_passes"] = 1
    if knob.startswith("photo_") and knob != "photo_iterations" and base.photo.iterations == 0:
        changes["photo_iterations"] = 3  # a refinement knob acts only with the refinement on
    if knob.startswith("track_") and knob != "track_iterations" and base.track.iterations == 0:
        changes.update(track_iterations=4, photo_iterations=0)  # a tracker knob acts only with the tracker on
    if knob == "mv_refine_window" and base.anchored.mv_refine == 0:
        changes["mv_refine"] = 4  # the window acts only with the vector refinement on
    try:
        return base.with_(**changes)
    except ValueError:
        return None


def _recovered(row: dict, key: str, pairs) -> None:
    """``row[key]`` (mean over the P-frames) and ``row[key + "_last"]``: 1 - error / the static keyframe's error, from
    (method's, static's) mean errors per P-frame (pairs with a missing or zero static error are left out)."""
    mv = [(a, b) for a, b in pairs if a is not None and b is not None and b > 1e-9]
    if mv:
        row[key] = float(np.mean([1.0 - a / b for a, b in mv]))
        a, b = mv[-1]
        row[key + "_last"] = 1.0 - a / b


def _stats(values) -> tuple[float | None, float | None, float | None]:
    """(median, p10, p90) of the finite values, or Nones."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return None, None, None
    return float(np.median(a)), float(np.percentile(a, 10)), float(np.percentile(a, 90))


def bench_row(result, method: str, *, label: str, group: str, config, static=None, oracle=None) -> dict[str, Any]:
    """One table row of a :class:`~codgs_warp.results.StreamResult`'s method: medians (and p10/p90) of ms per stage of
    :data:`ROW_STAGES` over the P-frames, quality means over the P-frames and at the last frame, and with the
    :func:`method_series` of ``static`` (and ``oracle``) the gains over static and the share of the oracle's."""
    p = [f for f in result.frames if f.kind == "P"]
    row: dict[str, Any] = {"label": label, "group": group, "method": method}
    if config is not None:
        row["config"] = config_dict(config)
    ms, spread = {}, {}
    for s in ROW_STAGES:
        vals = [f.methods[method].ms[s] for f in p if s in f.methods[method].ms]
        if vals:
            med, lo, hi = _stats(vals)
            ms[s], spread[s] = med, [lo, hi]
    row["ms"], row["ms_p10_p90"] = ms, spread
    row["end_to_end_ms"] = ms.get("end_to_end")
    mf = [f.methods[method] for f in p]
    last = result.frames[-1].methods[method]
    row["psnr"] = nanmean([m.psnr for m in mf])
    row["ssim"] = nanmean([m.ssim for m in mf])
    row["psnr_last"] = json_number(last.psnr)
    row["ssim_last"] = json_number(last.ssim)
    for key in ("motion_error_mm", "motion_error_p95_mm", "motion_error_seen_mm", "motion_error_unseen_mm"):
        row[key] = nanmean([getattr(m, key) for m in mf])
        row[key + "_last"] = json_number(getattr(last, key))
    if any(m.motion_error_kinds_mm for m in mf):
        kinds = sorted({k for m in mf for k in m.motion_error_kinds_mm})
        row["motion_error_kinds_mm"] = {k: nanmean([m.motion_error_kinds_mm.get(k) for m in mf]) for k in kinds}
    if last.motion_error_kinds_mm:
        row["motion_error_kinds_mm_last"] = {k: json_number(v) for k, v in last.motion_error_kinds_mm.items()}
    row["skipped_frames"] = sum(m.skipped for m in mf)
    if static is not None:
        row.update(_gains(mf, last, static, oracle))
    return row


def _gains(mf, last, static: dict[str, Any], oracle: dict[str, Any] | None) -> dict[str, Any]:
    """A row's comparisons with the static keyframe's (and the oracle's) :func:`method_series`: ΔPSNR / ΔSSIM over the
    P-frames and at the last frame, the share of the moving parts' displacement recovered, the share of the oracle's
    gain."""
    row: dict[str, Any] = {}
    sp = static["psnr_p"]
    row["delta_psnr"] = nanmean([m.psnr - s for m, s in zip(mf, sp)])
    row["delta_ssim"] = nanmean([m.ssim - s for m, s in zip(mf, static["ssim_p"])])
    row["delta_psnr_last"] = json_number(last.psnr - static["psnr_last"])
    for kind, key in (("moving", "displacement_recovered"), ("moving_seen", "displacement_recovered_visible")):
        _recovered(
            row, key, [(m.motion_error_kinds_mm.get(kind), e) for m, e in zip(mf, static.get(f"{kind}_err_p", []))]
        )
    if oracle is not None:
        gains = [
            (m.psnr - s, o - s)
            for m, s, o in zip(mf, sp, oracle["psnr_p"])
            if math.isfinite(m.psnr - s) and math.isfinite(o - s)
        ]
        den = sum(g[1] for g in gains)
        row["oracle_share"] = (sum(g[0] for g in gains) / den) if abs(den) > 1e-6 else None
        dl = oracle["psnr_last"] - static["psnr_last"]
        row["oracle_share_last"] = (
            (row["delta_psnr_last"] / dl) if row["delta_psnr_last"] is not None and abs(dl) > 1e-6 else None
        )
    return row


def method_series(result, method: str) -> dict[str, Any]:
    """What :func:`bench_row` compares other rows with: a method's PSNR, SSIM and moving parts' error per P-frame
    (``psnr_p``, ``ssim_p``, ``moving_err_p``) and its last frame's PSNR (``psnr_last``)."""
    p = [f for f in result.frames if f.kind == "P"]
    return {
        "psnr_p": [f.methods[method].psnr for f in p],
        "ssim_p": [f.methods[method].ssim for f in p],
        "psnr_last": result.frames[-1].methods[method].psnr,
        "moving_err_p": [f.methods[method].motion_error_kinds_mm.get("moving") for f in p],
        "moving_seen_err_p": [f.methods[method].motion_error_kinds_mm.get("moving_seen") for f in p],
    }


def _timing_pass(ds, cfg, device, frames, decode: dict[str, Any]) -> dict[str, Any]:
    """Stream with nothing else in the loop (no metrics, no baselines, no per-stage device synchronisation: the host
    queues each stage while the device runs the previous one, as a player streams): loop ms and throughput.
    ``decode``: the StreamController's decoder arguments (threads, decode_backend)."""
    ctl = StreamController(ds, cfg, device=device, evaluate=False, stage_timing=False, **decode)
    t0 = time.perf_counter()
    res = ctl.run(frames)
    wall = time.perf_counter() - t0
    p = [f.methods["codec"] for f in res.frames if f.kind == "P"]
    loop_med, lo, hi = _stats([m.ms.get("loop") for m in p])
    return {
        "loop_ms": loop_med,
        "loop_ms_p10_p90": [lo, hi],
        "decode_wait_ms": _stats([m.ms.get("decode_wait") for m in p])[0],
        "throughput_fps": (1000.0 / loop_med) if loop_med else None,
        "wall_s": wall,
    }


def _fmt(v, spec):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The benchmark table: one line per row, ms per stage (medians over the P-frames), end-to-end ms, the
    throughput of the timing pass (presets only), and quality (means over the P-frames)."""
    head = [
        "label",
        *P_FRAME_STAGES,
        "e2e",
        "fps",
        "PSNR",
        "SSIM",
        "dPSNR",
        "oracle%",
        "disp%",
        "err mm",
        "seen",
        "unseen",
        "drift",
    ]
    lines = []
    for r in rows:
        ms = r.get("ms", {})
        fps = r.get("throughput_fps")  # measured in the timing pass (presets); none for the other rows
        lines.append(
            [
                str(r["label"]),
                *[_fmt(ms.get(s), ".2f") for s in P_FRAME_STAGES],
                _fmt(r.get("end_to_end_ms"), ".2f"),
                _fmt(fps, ".1f"),
                _fmt(r.get("psnr"), ".2f"),
                _fmt(r.get("ssim"), ".4f"),
                _fmt(r.get("delta_psnr"), "+.2f"),
                _fmt(None if r.get("oracle_share") is None else 100 * r["oracle_share"], ".0f"),
                _fmt(None if r.get("displacement_recovered") is None else 100 * r["displacement_recovered"], ".0f"),
                _fmt(r.get("motion_error_mm"), ".1f"),
                _fmt(r.get("motion_error_seen_mm"), ".1f"),
                _fmt(r.get("motion_error_unseen_mm"), ".1f"),
                _fmt((r.get("motion_error_kinds_mm_last") or {}).get("static"), ".2f"),
            ]
        )
    widths = [max(len(h), *(len(ln[i]) for ln in lines)) if lines else len(h) for i, h in enumerate(head)]
    out = ["  ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(head, widths)))]
    out += ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(ln, widths))) for ln in lines]
    return "\n".join(out)


def run_bench(
    scene: str = "tiny",
    *,
    presets=("light", "medium", "heavy"),
    sweep: bool | Sequence[str] = False,
    device=None,
    frames: int = DEFAULT_FRAMES,
    threads: int | None = None,
    decode_backend: str = "thread",
    flow: bool = True,
    timing_pass: bool = True,
    progress: bool = True,
    on_row=None,
) -> dict[str, Any]:
    """Run the benchmark of one synthetic scene; returns the JSON dict (``rows`` hold the table).

    Args:
        scene: "panoptic-like" | "n3dv-like" | "tiny".
        presets: UpdateConfig presets to run.
        sweep: True (every knob of :data:`SWEEP_KNOBS` and the encoder) or a list of knob names ("encoder" for the
            sender-side motion search, :data:`ENCODER_VARIANTS`), varied one at a time around the medium preset.
        device: Warp device (None: CUDA when present).
        frames: frames streamed (frame 0 the only I-frame).
        threads: decoder threads (or processes).
        decode_backend: "thread" or "process" (the MultiViewReader backend; processes scale past 8 cores).
        flow: run the optical-flow baseline.
        timing_pass: measure the throughput of every preset in a pass without metrics or baselines.
        on_row: called with the partial result dict after every row (e.g. to write the JSON as it grows, so that
            an interrupted run keeps its rows).
    """
    _check_scene(scene)
    configs, knobs = _configs(presets, sweep)
    t_start = time.perf_counter()
    decode = {"threads": threads, "decode_backend": decode_backend}
    run = _scene_runner(scene, device, frames, decode, progress, announce=True)
    run.warm_up()
    rows, static, oracle = run.baseline_rows(flow)
    out = _header(scene, run.ds, run.frames, device, decode, rows)

    def done_row():
        out["wall_s"] = time.perf_counter() - t_start
        if on_row is not None:
            on_row(out)

    done_row()
    for i, (group, label, cfg) in enumerate(configs):
        run.say(f"[{i + 1}/{len(configs)}] {label}")
        rows.append(run.config_row(group, label, cfg, static, oracle, timing=group == "preset" and timing_pass))
        done_row()
    if "encoder" in knobs:
        for row in run.encoder_rows(scene, progress, static, oracle):
            rows.append(row)
            done_row()
    out["complete"] = True
    out["wall_s"] = time.perf_counter() - t_start
    return out


def _check_scene(scene: str) -> None:
    """ValueError for a scene that is not one of :data:`SCENES` (before anything runs)."""
    if scene not in SCENES:
        raise ValueError(f"bench: unknown scene {scene!r}; choose from {', '.join(SCENES)}")


def _scene_runner(scene: str, device, frames: int, decode: dict[str, Any], progress: bool, *, announce=False):
    """The :class:`_Runner` of ``scene``: its synthetic dataset of ``frames`` frames (generated once, then cached)
    opened, the frames bounded by the dataset's; ``announce``: say so on stderr first (with ``progress``)."""
    _check_scene(scene)
    say = (lambda msg: sys.stderr.write(f"[bench {scene}] {msg}\n")) if progress else (lambda msg: None)
    if announce:
        say(f"dataset: {frames} frames (cached after the first run)")
    ds = open_dataset(synthetic_dataset(scene, frames=frames, gop=None, seed=0, device=device, progress=progress))
    return _Runner(ds, device, min(frames, ds.num_frames), decode, say)


def _configs(presets, sweep) -> tuple[list[tuple[str, str, Any]], list[str]]:
    """(group, label, UpdateConfig) of every preset and swept knob (an unknown preset or knob fails now, not after the
    baselines), and the knobs swept ("encoder" among them when the encoder is)."""
    knobs = list(SWEEP_KNOBS) + ["encoder"] if sweep is True else list(sweep or [])
    configs = [("preset", name, UpdateConfig.from_spec(name)) for name in presets]  # or PRESET:knob=value;...
    configs += sweep_configs(UpdateConfig.preset("medium"), [k for k in knobs if k != "encoder"])
    return configs, knobs


class _Runner:
    """The streams of one bench scene: the warm-up, the baselines' run, one run per configuration, the encoder
    variants."""

    def __init__(self, ds, device, frames: int, decode: dict[str, Any], say):
        self.ds, self.device, self.frames, self.decode, self.say = ds, device, frames, decode, say

    def stream(self, cfg, *, ds=None, **options):
        """One :class:`~codgs_warp.stream.StreamController` run of ``cfg`` over the bench's frames."""
        return StreamController(ds or self.ds, cfg, device=self.device, **self.decode, **options).run(self.frames)

    def warm_up(self) -> None:
        """A short stream without metrics that loads (on a first run compiles) the kernels before anything is timed."""
        self.say("warm-up (kernel compilation)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            StreamController(
                self.ds, UpdateConfig.preset("medium"), device=self.device, evaluate=False, **self.decode
            ).run(min(WARMUP_FRAMES, self.frames))

    def config_row(self, group: str, label: str, cfg, static, oracle, *, timing: bool) -> dict[str, Any]:
        """The row of one configuration: a run of its own (not the codec method of the baselines' run, whose decode
        also converts images for the flow), and with ``timing`` the throughput of a pass with nothing else in the
        loop."""
        row = bench_row(self.stream(cfg), "codec", label=label, group=group, config=cfg, static=static, oracle=oracle)
        if timing:
            row.update(_timing_pass(self.ds, cfg, self.device, self.frames, self.decode))
        return row

    def baseline_rows(self, flow: bool):
        """The baselines' run (through the light preset): rows of static, oracle (and flow), and the static and
        oracle :func:`method_series` every other row is compared with."""
        baselines = (FLOOR, CEILING) + ((FlowBaseline.name,) if flow else ())
        self.say(f"baselines: {', '.join(baselines)} (through the light preset)")
        light = UpdateConfig.preset("light")
        res = self.stream(light, baselines=baselines)
        static, oracle = method_series(res, FLOOR), method_series(res, CEILING)
        rows = [
            bench_row(res, FLOOR, label=FLOOR, group="baseline", config=None, static=static, oracle=oracle),
            bench_row(res, CEILING, label=CEILING, group="baseline", config=None, static=static, oracle=oracle),
        ]
        if flow:
            name = FlowBaseline.name
            rows.append(
                bench_row(
                    res,
                    name,
                    label=f"{name} (DIS, light)",
                    group="baseline",
                    config=light,
                    static=static,
                    oracle=oracle,
                )
            )
        return rows, static, oracle

    def encoder_rows(self, scene: str, progress: bool, static, oracle):
        """One row per :data:`ENCODER_VARIANTS` entry: the medium preset on the scene re-encoded with that motion
        search."""
        for name in ENCODER_VARIANTS:
            yield self.encoder_row(scene, name, progress, static, oracle)

    def encoder_row(self, scene: str, name: str, progress: bool, static, oracle) -> dict[str, Any]:
        """The row of the encoder variant ``name`` of :data:`ENCODER_VARIANTS`."""
        medium = UpdateConfig.preset("medium")
        enc = ENCODER_VARIANTS[name]
        self.say(f"encoder {name}: re-encoded dataset (cached)")
        path = synthetic_dataset(
            scene,
            frames=self.frames,
            gop=None,
            seed=0,
            device=self.device,
            progress=progress,
            name=f"{scene}-f{self.frames}-g0-s0-x264{name}",
            **enc,
        )
        res = self.stream(medium, ds=open_dataset(path))
        row = bench_row(
            res,
            "codec",
            label=f"encoder={name}",
            group="sweep:encoder",
            config=medium,
            static=static,
            oracle=oracle,
        )
        row["encoder"] = {k: v for k, v in enc.items()}
        return row


def _header(scene: str, ds, frames: int, device, decode: dict[str, Any], rows: list) -> dict[str, Any]:
    """The bench JSON around its rows: the scene, its size, the device and versions, the decoder settings, the notes."""
    info = run_info(device)
    return {
        "scene": scene,
        "frames": frames,
        "p_frames": frames - 1,
        "train_cameras": int(ds.train.count),
        "test_cameras": int(ds.test.count),
        "resolution": [int(ds.train.width), int(ds.train.height)],
        "gaussians": int(ds.load_keyframe(0).count),
        **{k: info[k] for k in ("device", "card", "versions", "commit")},
        "threads": decode["threads"],
        "decode_backend": decode["decode_backend"],
        "complete": False,
        "wall_s": None,
        "rows": rows,
        "notes": "ms: medians over the P-frames (p10/p90 in ms_p10_p90), device-synchronised per stage, decode as wall "
        "time; end_to_end = decode + update stages + render, run one after the other; loop_ms/throughput_fps from a "
        "pass with nothing else in the loop (decode of t+1 overlapped, no per-stage synchronisation). "
        "psnr/ssim/delta_psnr: means over the P-frames "
        "on the test cameras; oracle_share = sum of the PSNR gain over static / sum of the oracle's; "
        "displacement_recovered = 1 - motion error of the moving parts / that of the static keyframe (mean over the "
        "P-frames); the table's 'drift' column is the error of the static content at the last frame, mm.",
    }


# ---------------------------------------------------------------------------------------------------- units
# The bench cut into units that run apart (codgs_warp.distributed): the baselines' run first, then one unit per row,
# each compared with the baselines' static and oracle series. Rows are those of run_bench (the same streams).


def bench_plan(presets, sweep) -> list[tuple[str, str, Any, str | None]]:
    """(group, label, UpdateConfig, encoder variant or None) of every row after the baselines, in run_bench's order
    (an unknown preset or knob fails now)."""
    configs, knobs = _configs(presets, sweep)
    plan = [(group, label, cfg, None) for group, label, cfg in configs]
    if "encoder" in knobs:
        plan += [("sweep:encoder", f"encoder={n}", UpdateConfig.preset("medium"), n) for n in ENCODER_VARIANTS]
    return plan


_WARM: set = set()
"""(scene, frames, device) whose kernels this process has warmed up (once per worker process)."""


def _unit_runner(scene: str, device, frames: int, decode: dict[str, Any], progress: bool) -> _Runner:
    """The runner of a unit: :func:`_scene_runner`, warmed up once per (scene, frames, device) and process."""
    run = _scene_runner(scene, device, frames, decode, progress)
    if (scene, frames, str(device)) not in _WARM:
        run.warm_up()
        _WARM.add((scene, frames, str(device)))
    return run


def bench_baselines_unit(
    scene: str, *, device=None, frames: int = DEFAULT_FRAMES, decode=None, flow: bool = True, progress: bool = False
) -> dict[str, Any]:
    """The bench's first unit: the dataset (generated once, cached), the warm-up and the baselines' run. Returns
    ``{"bench": the JSON without the other rows, "share": {"static", "oracle"}}``: the series every other row is
    compared with (:func:`bench_config_unit`). ``decode``: {threads, decode_backend}."""
    decode = dict(decode or {"threads": None, "decode_backend": "thread"})
    run = _unit_runner(scene, device, frames, decode, progress)
    rows, static, oracle = run.baseline_rows(flow)
    return {
        "bench": _header(scene, run.ds, run.frames, device, decode, rows),
        "share": {"static": static, "oracle": oracle},
    }


def bench_config_unit(
    scene: str,
    share: dict[str, Any],
    *,
    group: str,
    label: str,
    config,
    encoder: str | None = None,
    device=None,
    frames: int = DEFAULT_FRAMES,
    decode=None,
    timing: bool = True,
    progress: bool = False,
) -> dict[str, Any]:
    """One row of the bench after the baselines (a preset, a swept knob or an encoder variant), against
    :func:`bench_baselines_unit`'s ``share``; presets with ``timing`` also get the timing pass, as in run_bench."""
    decode = dict(decode or {"threads": None, "decode_backend": "thread"})
    run = _unit_runner(scene, device, frames, decode, progress)
    static, oracle = share["static"], share["oracle"]
    if encoder is not None:
        return run.encoder_row(scene, encoder, progress, static, oracle)
    return run.config_row(group, label, config, static, oracle, timing=group == "preset" and timing)
