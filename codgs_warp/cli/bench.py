"""``codgs-warp bench`` (also ``python -m codgs_warp.bench``): run :func:`codgs_warp.benchmark.run_bench` on one or more
scenes, write its JSON (as it grows, row by row) and the Pareto plot beside it, print the table."""

from __future__ import annotations

import argparse
import os

from ..benchmark import DEFAULT_FRAMES, QUICK_FRAMES, SCENES, SWEEP_KNOBS, format_table, run_bench, sweep_configs
from .options import add_decoder_arguments

__all__ = ["register", "bench_command", "BENCH_COLUMNS", "bench_columns_help"]

BENCH_COLUMNS = {
    "label": "the row: a baseline (static, oracle, flow), a preset, or a sweep variant knob=value around medium",
    "decode, flow, depth, lift, voxels, kabsch, update, photo, render": "ms per stage, median over the P-frames "
    "(codgs_warp.stages: decode of every train camera, the flow baseline's optical flow, depth render, lift of the "
    "motion vectors, voxel hashing and moments, the per-voxel fit, selection and rigid update, the photometric "
    "refinement against the decoded train pictures, render of the held-out views)",
    "e2e": "ms, median end-to-end time of a P-frame (the stages above one after the other)",
    "fps": "frames per second of the loop in a separate timing pass (no metrics, no baselines; presets only)",
    "PSNR": "held-out cameras' PSNR, mean over the P-frames, dB",
    "SSIM": "held-out cameras' SSIM, mean over the P-frames",
    "dPSNR": "PSNR gain over the static keyframe, mean over the P-frames, dB",
    "oracle%": "share of the oracle's PSNR gain over static that the row achieves, summed over the P-frames, %",
    "disp%": "share of the moving parts' true displacement recovered (1 - their error / static's), mean over the "
    "P-frames, %",
    "err mm": "motion error: mean distance of the Gaussians to their true positions, mean over the P-frames, mm",
    "seen": "the same for the Gaussians some train camera sees at the keyframe, mm",
    "unseen": "the same for the others, mm",
    "drift": "static drift: mean error of the Gaussians that do not move, at the last frame, mm",
}
"""The columns of the benchmark table (``bench --help`` and the README list them)."""


def bench_columns_help() -> str:
    import textwrap

    lines = ["The table, one row per baseline, preset or sweep variant (one I-frame, then P-frames):"]
    for k, v in BENCH_COLUMNS.items():
        lines.append(f"  {k}")
        lines += [f"      {b}" for b in textwrap.wrap(v, 96)]
    return "\n".join(lines)


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scene", default=None, help=f"comma list of {', '.join(SCENES)} (default panoptic-like; --quick: tiny)"
    )
    p.add_argument(
        "--presets",
        default=None,
        help="comma list of presets (or variants: PRESET:knob=value;knob=value), or none (default light,medium,heavy; "
        "--quick: light,medium; --zoo: medium)",
    )
    p.add_argument(
        "--sweep",
        nargs="?",
        const="all",
        default=None,
        metavar="KNOBS",
        help="vary knobs one at a time around the medium preset: all (default) or a comma list of "
        f"{', '.join(SWEEP_KNOBS)}, encoder",
    )
    p.add_argument("--device", default=None, help="Warp device (default CUDA when present; --quick: cpu)")
    p.add_argument(
        "--frames", type=int, default=None, help=f"frames per stream (default {DEFAULT_FRAMES}; --quick {QUICK_FRAMES})"
    )
    add_decoder_arguments(p)
    p.add_argument("--no-flow", action="store_true", help="skip the optical-flow baseline")
    p.add_argument(
        "--json", default=None, help="JSON output (default bench-<scene>.json); the Pareto PNG is written beside it"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="the tiny scene on the CPU, light and medium presets: the smoke test "
        "(with --zoo: a few frames of each zoo scene)",
    )
    p.add_argument(
        "--zoo",
        action="store_true",
        help="run the scene zoo (codgs_warp.zoo) on the CPU with --presets (default medium), "
        "writing --json (default benchmarks/results/zoo_cpu_quality.json)",
    )
    p.add_argument(
        "--zoo-scenes",
        default=None,
        metavar="A,B",
        help="with --zoo: a comma list of zoo scenes, or small / large for a tier (default all)",
    )
    p.add_argument(
        "--seeds",
        default="0,1",
        metavar="0,1",
        help="with --zoo: the scene seeds, each scene streamed once per seed (default 0,1: the zoo rule needs two to "
        "measure its noise); the summary takes per scene the mean over the seeds and reports their spread",
    )
    p.add_argument(
        "--zoo-reference",
        default=None,
        metavar="PRESET",
        help="with --zoo: the preset the zoo rule judges the others against (default medium when run, else the first)",
    )
    p.add_argument(
        "--zoo-crf",
        type=float,
        default=None,
        metavar="CRF",
        help="with --zoo: the x264 CRF of every scene's videos (default the writer's 20; another value makes "
        "datasets of their own): how much the decoded pictures' fidelity limits the closed loop",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="with --zoo: scenes run at once, one process each (default 1; "
        "the quality does not depend on it, the ms do)",
    )


def split_presets(text: str) -> list[str]:
    """``--presets``'s comma list of preset specs (``UpdateConfig.from_spec``), where a comma inside brackets belongs to
    a knob's list value: ``medium,medium:scales=[0.05,0.025]`` is two specs."""
    out, depth, start = [], 0, 0
    for i, ch in enumerate(text + ","):
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth <= 0:
            out.append(text[start:i].strip())
            start = i + 1
    return [s for s in out if s]


def bench_command(args) -> int:
    from ..outputs import write_json
    from ..viz import plot_pareto, save_figure

    if args.zoo:
        return _zoo_command(args)
    scenes = [s.strip() for s in (args.scene or ("tiny" if args.quick else "panoptic-like")).split(",") if s.strip()]
    # the defaults apply only where --presets is not given (light,medium,heavy asked for is run as asked)
    spec = args.presets if args.presets is not None else ("light,medium" if args.quick else "light,medium,heavy")
    presets = [s for s in split_presets(spec) if s.lower() != "none"]
    device = args.device or ("cpu" if args.quick else None)
    frames = args.frames or (QUICK_FRAMES if args.quick else DEFAULT_FRAMES)
    if frames < 2:
        raise ValueError(f"--frames must be at least 2 (one I-frame and a P-frame), got {frames}")
    for s in scenes:
        if s not in SCENES:
            raise ValueError(f"--scene: unknown scene {s!r}; choose from {', '.join(SCENES)}")
    for pr in presets:  # a preset, or a variant of one (PRESET:knob=value;...): a bad one fails now
        from ..config import UpdateConfig

        try:
            UpdateConfig.from_spec(pr)
        except ValueError as e:
            raise ValueError(f"--presets: {e}") from None
    sweep = (
        True
        if args.sweep == "all"
        else ([k.strip() for k in args.sweep.split(",") if k.strip()] if args.sweep else False)
    )
    if sweep and sweep is not True:
        from ..config import UpdateConfig

        sweep_configs(UpdateConfig.preset("medium"), [k for k in sweep if k != "encoder"])  # unknown knobs fail now
    for scene in scenes:
        json_path = (
            args.json
            if args.json and len(scenes) == 1
            else (args.json.replace(".json", f"-{scene}.json") if args.json else f"bench-{scene}.json")
        )
        d = os.path.dirname(json_path)
        if d:
            os.makedirs(d, exist_ok=True)
        out = run_bench(
            scene,
            presets=presets,
            sweep=sweep,
            device=device,
            frames=frames,
            threads=args.threads,
            decode_backend=args.decode_backend,
            flow=not args.no_flow,
            on_row=lambda partial, path=json_path: write_json(partial, path),
        )
        write_json(out, json_path)
        png = os.path.splitext(json_path)[0] + ".png"
        fig = plot_pareto(out, title=f"{scene}: {out['card']}, {out['frames']} frames")
        save_figure(fig, png)
        print(
            f"\n{scene} on {out['card']} ({out['train_cameras']} train / {out['test_cameras']} test cameras, "
            f"{out['resolution'][0]}x{out['resolution'][1]}, {out['gaussians']} Gaussians, {out['p_frames']} P-frames)"
        )
        print(format_table(out["rows"]))
        print(f"wrote {json_path} and {png}")
    return 0


def _zoo_command(args) -> int:
    """``--zoo``: :func:`codgs_warp.zoo.run_zoo`, its JSON written after every scene, the table printed."""
    from ..outputs import write_json
    from ..zoo import DEFAULT_ZOO_JSON, format_zoo_table, run_zoo

    presets = ["medium"] if args.presets is None else split_presets(args.presets)
    path = args.json or DEFAULT_ZOO_JSON
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    out = run_zoo(
        args.zoo_scenes,
        presets=presets,
        device=args.device or "cpu",
        quick=args.quick,
        threads=args.threads,
        decode_backend=args.decode_backend,
        jobs=args.jobs,
        on_scene=lambda partial: write_json(partial, path),
        crf=args.zoo_crf,
        seeds=args.seeds,
        reference=args.zoo_reference,
    )
    write_json(out, path)
    print(format_zoo_table(out))
    print(f"wrote {path} ({out['wall_s']:.0f} s)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench",
        help="speed-accuracy benchmark of the update on synthetic scenes",
        description="The speed-accuracy trade of the CoDGS update on synthetic scenes: baselines, presets and "
        "(--sweep) knobs varied one at a time; a table, a JSON and a Pareto plot.",
        epilog=bench_columns_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(p)
    p.set_defaults(func=bench_command)
