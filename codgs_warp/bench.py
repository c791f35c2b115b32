"""``python -m codgs_warp.bench``: the speed-accuracy trade of the CoDGS update on synthetic scenes.

For each scene (generated once by :mod:`codgs_warp.synth` and cached, see :func:`codgs_warp.stream_cli.cache_dir`),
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
``--quick`` runs the tiny scene on the CPU (about a minute): the CI smoke test.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings
from typing import Any, Sequence

import numpy as np

__all__ = ["main", "register", "run_bench", "sweep_configs", "format_table", "SCENES", "SWEEP_KNOBS", "ENCODER_VARIANTS", "UPDATE_STAGES"]

SCENES = ("panoptic-like", "n3dv-like", "tiny")
UPDATE_STAGES = ("decode", "flow", "depth", "lift", "voxels", "kabsch", "update", "render")
DEFAULT_FRAMES = 16  # one I-frame + 15 P-frames, as in the paper's experiments
QUICK_FRAMES = 6
WARMUP_FRAMES = 3


SWEEP_KNOBS = ("anchor", "scales", "samples_per_block", "depth_factor", "consensus", "rule", "tau_obs", "tau_mot", "significance", "static_vote",
               "static_vote_by", "gaussian_prior", "refine_passes", "robust_k", "mv_smoothing", "index_by", "fit")
"""The UpdateConfig knobs ``--sweep`` varies (one at a time around the medium preset)."""

_ANCHORED_ONLY = {"gaussian_prior": None, "static_vote_by": "voxel", "index_by": "auto", "mv_smoothing": 0}
"""What a variant that leaves the anchored update (``anchor="previous"``, ``fit="kabsch"``) resets: the knobs that
need ``anchor="keyframe"`` (rule "own" becomes "fr")."""

ENCODER_VARIANTS = {
    "ultrafast": {"x264_preset": "ultrafast"},
    "medium+umh": {"x264_preset": "medium", "x264_params": {"me": "umh", "subme": 7, "merange": 24}},
}
"""Sender-side knob ``--sweep encoder``: the x264 motion search of the train streams (the base is ``veryfast``,
the synthetic writer's default); each variant is a dataset of its own (same scene, re-encoded)."""


def sweep_configs(base, knobs=SWEEP_KNOBS) -> list[tuple[str, str, Any]]:
    """(group, label, UpdateConfig) for every knob varied one at a time around ``base`` (the base itself excluded).

    Knobs: ``scales`` (relative to the scene length), ``samples_per_block``, ``depth_factor``, ``consensus`` (K),
    ``rule``, ``tau_obs`` (fixed / auto), ``significance`` (on / off), ``fit`` (Kabsch / ray-projected).
    """
    variants = {
        "anchor": ["previous", "keyframe"],
        "scales": [(0.05,), (0.05, 0.025), (0.1, 0.05, 0.025, 0.0125), (0.025, 0.0125, 0.00625), (0.2, 0.1), (0.1, 0.05)],
        "samples_per_block": [1, 4, 16, "all"],
        "depth_factor": [1.0, 0.5, 0.25],
        "consensus": [1, 2, 3],
        "rule": ["ff", "fr", "ir", "own"],
        "tau_obs": ["fixed", "auto"],
        "tau_mot": [0.005, 0.01, 0.02, 0.05],
        "significance": [None, 1e-3],
        "static_vote": [None, 0.3, 0.5, 0.7],
        "static_vote_by": ["voxel", "gaussian"],
        "gaussian_prior": [None, 1.0, 4.0, 16.0],
        "refine_passes": [0, 1, 2],
        "robust_k": [None, 2.0],
        "mv_smoothing": [0, 8],
        "index_by": ["ps", "owner"],
        "fit": ["kabsch", "ray"],
    }
    out = []
    for knob in knobs:
        if knob not in variants:
            raise ValueError(f"bench: unknown sweep knob {knob!r}; choose from {', '.join(SWEEP_KNOBS)}, encoder")
        for v in variants[knob]:
            cur = getattr(base, knob)
            if (tuple(cur) if isinstance(cur, (list, tuple)) else cur) == v:
                continue
            cfg = _variant(base, knob, v)
            if cfg is None:
                continue
            label = f"{knob}={'x'.join(f'{s:g}' for s in v) if isinstance(v, tuple) else v}"
            out.append((f"sweep:{knob}", label, cfg))
    return out


def _variant(base, knob, value):
    """``base`` with ``knob = value``; leaving the anchored update also resets what needs it (:data:`_ANCHORED_ONLY`),
    and robust weights come with a refinement pass. None where the combination cannot exist (a knob of the anchored
    update around a base that is not anchored)."""
    changes = {knob: value}
    if (knob == "anchor" and value == "previous") or (knob == "fit" and value == "kabsch"):
        changes.update({k: v for k, v in _ANCHORED_ONLY.items() if k != knob})
        changes["anchor"] = "previous"
        if base.rule == "own":
            changes["rule"] = "fr"
        if knob == "fit":
            changes["refine_passes"] = 0
    if knob == "robust_k" and value is not None and base.refine_passes == 0:
        changes["refine_passes"] = 1
    try:
        return base.with_(**changes)
    except ValueError:
        return None


def _stats(values) -> tuple[float | None, float | None, float | None]:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return None, None, None
    return float(np.median(a)), float(np.percentile(a, 10)), float(np.percentile(a, 90))


def _row(result, method: str, *, label: str, group: str, config, static=None, oracle=None) -> dict[str, Any]:
    """One table row from a StreamResult's method: medians of ms per stage, mean quality over the P-frames."""
    from .stream import _config_dict, _json_number, _nanmean as _mean  # the finite-only mean and null of metrics.json

    p = [f for f in result.frames if f.kind == "P"]
    row: dict[str, Any] = {"label": label, "group": group, "method": method}
    if config is not None:
        row["config"] = _config_dict(config)
    ms, spread = {}, {}
    for s in UPDATE_STAGES + ("end_to_end", "loop"):
        vals = [f.methods[method].ms[s] for f in p if s in f.methods[method].ms]
        if vals:
            med, lo, hi = _stats(vals)
            ms[s], spread[s] = med, [lo, hi]
    row["ms"], row["ms_p10_p90"] = ms, spread
    row["end_to_end_ms"] = ms.get("end_to_end")
    mf = [f.methods[method] for f in p]
    last = result.frames[-1].methods[method]
    row["psnr"] = _mean([m.psnr for m in mf])
    row["ssim"] = _mean([m.ssim for m in mf])
    row["psnr_last"] = _json_number(last.psnr)
    row["ssim_last"] = _json_number(last.ssim)
    for key in ("motion_error_mm", "motion_error_p95_mm", "motion_error_seen_mm", "motion_error_unseen_mm"):
        row[key] = _mean([getattr(m, key) for m in mf])
        row[key + "_last"] = _json_number(getattr(last, key))
    if any(m.motion_error_kinds_mm for m in mf):
        kinds = sorted({k for m in mf for k in m.motion_error_kinds_mm})
        row["motion_error_kinds_mm"] = {k: _mean([m.motion_error_kinds_mm.get(k) for m in mf]) for k in kinds}
    if last.motion_error_kinds_mm:
        row["motion_error_kinds_mm_last"] = {k: _json_number(v) for k, v in last.motion_error_kinds_mm.items()}
    row["skipped_frames"] = sum(m.skipped for m in mf)
    if static is not None:
        sp = static["psnr_p"]
        row["delta_psnr"] = _mean([m.psnr - s for m, s in zip(mf, sp)])
        row["delta_ssim"] = _mean([m.ssim - s for m, s in zip(mf, static["ssim_p"])])
        row["delta_psnr_last"] = _json_number(last.psnr - static["psnr_last"])
        for kind, key in (("moving", "displacement_recovered"), ("moving_seen", "displacement_recovered_visible")):
            mv = [(m.motion_error_kinds_mm.get(kind), e) for m, e in zip(mf, static.get(f"{kind}_err_p", []))]
            mv = [(a, b) for a, b in mv if a is not None and b is not None and b > 1e-9]
            if mv:
                row[key] = float(np.mean([1.0 - a / b for a, b in mv]))
                a, b = mv[-1]
                row[key + "_last"] = 1.0 - a / b
        if oracle is not None:
            gains = [(m.psnr - s, o - s) for m, s, o in zip(mf, sp, oracle["psnr_p"]) if math.isfinite(m.psnr - s) and math.isfinite(o - s)]
            den = sum(g[1] for g in gains)
            row["oracle_share"] = (sum(g[0] for g in gains) / den) if abs(den) > 1e-6 else None
            dl = oracle["psnr_last"] - static["psnr_last"]
            row["oracle_share_last"] = (row["delta_psnr_last"] / dl) if row["delta_psnr_last"] is not None and abs(dl) > 1e-6 else None
    return row


def _method_series(result, method: str) -> dict[str, Any]:
    p = [f for f in result.frames if f.kind == "P"]
    return {
        "psnr_p": [f.methods[method].psnr for f in p],
        "ssim_p": [f.methods[method].ssim for f in p],
        "psnr_last": result.frames[-1].methods[method].psnr,
        "moving_err_p": [f.methods[method].motion_error_kinds_mm.get("moving") for f in p],
        "moving_seen_err_p": [f.methods[method].motion_error_kinds_mm.get("moving_seen") for f in p],
    }


def _timing_pass(ds, cfg, device, frames, decode: dict[str, Any]) -> dict[str, Any]:
    """Stream with nothing else in the loop (no metrics, no baselines): loop ms and throughput. ``decode``: the
    StreamController's decoder arguments (threads, decode_backend)."""
    from .stream import StreamController

    ctl = StreamController(ds, cfg, device=device, evaluate=False, **decode)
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
    head = ["label", *UPDATE_STAGES, "e2e", "fps", "PSNR", "SSIM", "dPSNR", "oracle%", "disp%", "err mm", "seen", "unseen", "drift"]
    lines = []
    for r in rows:
        ms = r.get("ms", {})
        fps = r.get("throughput_fps")  # measured in the timing pass (presets); none for the other rows
        lines.append(
            [
                str(r["label"]),
                *[_fmt(ms.get(s), ".2f") for s in UPDATE_STAGES],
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
    from .config import UpdateConfig
    from .io import open_dataset
    from .stream import StreamController, run_info
    from .stream_cli import synthetic_dataset

    if scene not in SCENES:
        raise ValueError(f"bench: unknown scene {scene!r}; choose from {', '.join(SCENES)}")
    for name in presets:
        UpdateConfig.preset(name)  # an unknown preset fails now, not after the baselines
    knobs = list(SWEEP_KNOBS) + ["encoder"] if sweep is True else list(sweep or [])
    configs = [("preset", name, UpdateConfig.preset(name)) for name in presets]
    configs += sweep_configs(UpdateConfig.preset("medium"), [k for k in knobs if k != "encoder"])
    say = (lambda msg: sys.stderr.write(f"[bench {scene}] {msg}\n")) if progress else (lambda msg: None)
    t_start = time.perf_counter()
    decode = {"threads": threads, "decode_backend": decode_backend}
    say(f"dataset: {frames} frames (cached after the first run)")
    path = synthetic_dataset(scene, frames=frames, gop=None, seed=0, device=device, progress=progress)
    ds = open_dataset(path)
    frames = min(frames, ds.num_frames)

    say("warm-up (kernel compilation)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        StreamController(ds, UpdateConfig.preset("medium"), device=device, evaluate=False, **decode).run(min(WARMUP_FRAMES, frames))

    baselines = ("static", "oracle") + (("flow",) if flow else ())
    say(f"baselines: {', '.join(baselines)} (through the light preset)")
    light = UpdateConfig.preset("light")
    base_res = StreamController(ds, light, device=device, baselines=baselines, **decode).run(frames)
    static = _method_series(base_res, "static")
    oracle = _method_series(base_res, "oracle")
    rows = [
        _row(base_res, "static", label="static", group="baseline", config=None, static=static, oracle=oracle),
        _row(base_res, "oracle", label="oracle", group="baseline", config=None, static=static, oracle=oracle),
    ]
    if flow:
        rows.append(_row(base_res, "flow", label="flow (DIS, light)", group="baseline", config=light, static=static, oracle=oracle))

    info = run_info(device)
    out = {
        "scene": scene,
        "frames": frames,
        "p_frames": frames - 1,
        "train_cameras": int(ds.train.count),
        "test_cameras": int(ds.test.count),
        "resolution": [int(ds.train.width), int(ds.train.height)],
        "gaussians": int(ds.load_keyframe(0).count),
        **{k: info[k] for k in ("device", "card", "versions", "commit")},
        "threads": threads,
        "decode_backend": decode_backend,
        "complete": False,
        "wall_s": None,
        "rows": rows,
        "notes": "ms: medians over the P-frames (p10/p90 in ms_p10_p90), device-synchronised per stage, decode as wall "
        "time; end_to_end = decode + update stages + render, run one after the other; loop_ms/throughput_fps from a "
        "pass with nothing else in the loop (decode of t+1 overlapped). psnr/ssim/delta_psnr: means over the P-frames "
        "on the test cameras; oracle_share = sum of the PSNR gain over static / sum of the oracle's; displacement_recovered = "
        "1 - motion error of the moving parts / that of the static keyframe (mean over the P-frames); the table's "
        "'drift' column is the error of the static content at the last frame, mm.",
    }

    def done_row():
        out["wall_s"] = time.perf_counter() - t_start
        if on_row is not None:
            on_row(out)

    done_row()
    for i, (group, label, cfg) in enumerate(configs):
        say(f"[{i + 1}/{len(configs)}] {label}")
        # a run of its own (not the codec method of the baseline run, whose decode also converts images for the flow)
        res = StreamController(ds, cfg, device=device, **decode).run(frames)
        row = _row(res, "codec", label=label, group=group, config=cfg, static=static, oracle=oracle)
        if group == "preset" and timing_pass:
            row.update(_timing_pass(ds, cfg, device, frames, decode))
        rows.append(row)
        done_row()
    if "encoder" in knobs:
        medium = UpdateConfig.preset("medium")
        for name, enc in ENCODER_VARIANTS.items():
            say(f"encoder {name}: re-encoded dataset (cached)")
            p_enc = synthetic_dataset(scene, frames=frames, gop=None, seed=0, device=device, progress=progress, name=f"{scene}-f{frames}-g0-s0-x264{name}", **enc)
            res = StreamController(open_dataset(p_enc), medium, device=device, **decode).run(frames)
            row = _row(res, "codec", label=f"encoder={name}", group="sweep:encoder", config=medium, static=static, oracle=oracle)
            row["encoder"] = {k: v for k, v in enc.items()}
            rows.append(row)
            done_row()

    out["complete"] = True
    out["wall_s"] = time.perf_counter() - t_start
    return out


def _add_arguments(p: argparse.ArgumentParser) -> None:
    from .stream_cli import add_decoder_arguments

    p.add_argument("--scene", default=None, help=f"comma list of {', '.join(SCENES)} (default panoptic-like; --quick: tiny)")
    p.add_argument("--presets", default="light,medium,heavy", help="comma list of presets, or none (default light,medium,heavy)")
    p.add_argument("--sweep", nargs="?", const="all", default=None, metavar="KNOBS",
                   help=f"vary knobs one at a time around the medium preset: all (default) or a comma list of {', '.join(SWEEP_KNOBS)}, encoder")
    p.add_argument("--device", default=None, help="Warp device (default CUDA when present; --quick: cpu)")
    p.add_argument("--frames", type=int, default=None, help=f"frames per stream (default {DEFAULT_FRAMES}; --quick {QUICK_FRAMES})")
    add_decoder_arguments(p)
    p.add_argument("--no-flow", action="store_true", help="skip the optical-flow baseline")
    p.add_argument("--json", default=None, help="JSON output (default bench-<scene>.json); the Pareto PNG is written beside it")
    p.add_argument("--quick", action="store_true", help="the tiny scene on the CPU, light and medium presets (about a minute)")


def bench_command(args) -> int:
    from .plots import plot_pareto, save_figure
    from .stream_cli import write_json

    scenes = [s.strip() for s in (args.scene or ("tiny" if args.quick else "panoptic-like")).split(",") if s.strip()]
    presets = [s.strip() for s in args.presets.split(",") if s.strip() and s.strip().lower() != "none"]
    if args.quick and args.presets == "light,medium,heavy":
        presets = ["light", "medium"]
    device = args.device or ("cpu" if args.quick else None)
    frames = args.frames or (QUICK_FRAMES if args.quick else DEFAULT_FRAMES)
    if frames < 2:
        raise ValueError(f"--frames must be at least 2 (one I-frame and a P-frame), got {frames}")
    for s in scenes:
        if s not in SCENES:
            raise ValueError(f"--scene: unknown scene {s!r}; choose from {', '.join(SCENES)}")
    for pr in presets:
        from .config import PRESETS

        if pr not in PRESETS:
            raise ValueError(f"--presets: unknown preset {pr!r}; choose from {', '.join(PRESETS)}")
    sweep = True if args.sweep == "all" else ([k.strip() for k in args.sweep.split(",") if k.strip()] if args.sweep else False)
    if sweep and sweep is not True:
        from .config import UpdateConfig

        sweep_configs(UpdateConfig.preset("medium"), [k for k in sweep if k != "encoder"])  # unknown knobs fail now
    for scene in scenes:
        json_path = args.json if args.json and len(scenes) == 1 else (args.json.replace(".json", f"-{scene}.json") if args.json else f"bench-{scene}.json")
        d = os.path.dirname(json_path)
        if d:
            os.makedirs(d, exist_ok=True)
        out = run_bench(scene, presets=presets, sweep=sweep, device=device, frames=frames, threads=args.threads, decode_backend=args.decode_backend, flow=not args.no_flow,
                        on_row=lambda partial, path=json_path: write_json(partial, path))
        write_json(out, json_path)
        png = os.path.splitext(json_path)[0] + ".png"
        fig = plot_pareto(out, title=f"{scene}: {out['card']}, {out['frames']} frames")
        save_figure(fig, png)
        print(f"\n{scene} on {out['card']} ({out['train_cameras']} train / {out['test_cameras']} test cameras, {out['resolution'][0]}x{out['resolution'][1]}, {out['gaussians']} Gaussians, {out['p_frames']} P-frames)")
        print(format_table(out["rows"]))
        print(f"wrote {json_path} and {png}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="speed-accuracy benchmark of the update on synthetic scenes", description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=bench_command)


def main(argv=None) -> int:
    from .cli import main as cli_main

    return cli_main(["bench", *(sys.argv[1:] if argv is None else list(argv))])


if __name__ == "__main__":
    sys.exit(main())
