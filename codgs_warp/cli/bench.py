"""``codgs-warp bench`` (also ``python -m codgs_warp.bench``): run :func:`codgs_warp.benchmark.run_bench` on one or more
scenes, write its JSON (as it grows, row by row) and the Pareto plot beside it, print the table."""

from __future__ import annotations

import argparse
import os
import textwrap

from ..benchmark import DEFAULT_FRAMES, QUICK_FRAMES, SCENES, SWEEP_KNOBS, format_table, run_bench, sweep_configs
from ..config import UpdateConfig
from ..distributed import run_sweep_units, run_zoo_units
from ..outputs import write_json
from ..zoo import DEFAULT_ZOO_JSON, format_zoo_table, run_zoo, zoo_compact
from .options import add_decoder_arguments, add_ray_argument

__all__ = ["register", "bench_command", "BENCH_COLUMNS", "bench_columns_help", "sweep_knobs_help", "HELP_GROUPS"]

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
"""The columns of the benchmark table (``bench --help`` and docs/OUTPUTS.md list them)."""


def bench_columns_help() -> str:
    lines = ["The table, one row per baseline, preset or sweep variant (one I-frame, then P-frames):"]
    for k, v in BENCH_COLUMNS.items():
        lines.append(f"  {k}")
        lines += [f"      {b}" for b in textwrap.wrap(v, 96)]
    return "\n".join(lines)


HELP_GROUPS = ("what to run", "the scene zoo", "device and decoding", "output")
"""The argument groups of ``bench --help``, in order."""


def sweep_knobs_help() -> str:
    """The knobs ``--sweep`` takes, wrapped (the epilog of ``bench --help``: one per line would be 40 lines)."""
    body = textwrap.wrap(", ".join([*SWEEP_KNOBS, "encoder"]), 96)
    return "\n".join(
        ["The knobs of --sweep (each varied alone around medium; all: every one):"] + [f"  {b}" for b in body]
    )


def _add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "what to run", "scenes, presets and knobs\nexample: --scene tiny --presets light,medium --sweep scales"
    )
    g.add_argument(
        "--scene", default=None, help=f"comma list of {', '.join(SCENES)} (default panoptic-like; --quick: tiny)"
    )
    g.add_argument(
        "--presets",
        default=None,
        help="comma list of presets (or variants: PRESET:knob=value;knob=value), or none (default light,medium,heavy; "
        "--quick: light,medium; --zoo: medium)",
    )
    g.add_argument(
        "--sweep",
        nargs="?",
        const="all",
        default=None,
        metavar="KNOBS",
        help="vary knobs one at a time around the medium preset: all (default) or a comma list of the knobs listed "
        "below",
    )
    g.add_argument(
        "--frames", type=int, default=None, help=f"frames per stream (default {DEFAULT_FRAMES}; --quick {QUICK_FRAMES})"
    )
    g.add_argument("--no-flow", action="store_true", help="skip the optical-flow baseline")
    g.add_argument(
        "--quick",
        action="store_true",
        help="the tiny scene on the CPU, light and medium presets: the smoke test "
        "(with --zoo: a few frames of each zoo scene)",
    )
    _add_zoo_arguments(p)
    g = p.add_argument_group("device and decoding", "where it runs\nexample: --device cuda:0 --decode-backend process")
    g.add_argument("--device", default=None, help="Warp device (default CUDA when present; --quick: cpu)")
    add_decoder_arguments(g)
    g = p.add_argument_group("output", "what is written\nexample: --json runs/bench-tiny.json")
    g.add_argument(
        "--json",
        default=None,
        help="JSON output (default bench-<scene>.json; with --zoo runs/zoo_cpu_quality.json); the Pareto PNG is "
        "written beside it",
    )


def _add_zoo_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "the scene zoo", "the small scenes presets are chosen on (codgs_warp.zoo)\nexample: --zoo --zoo-scenes dome8"
    )
    g.add_argument(
        "--zoo",
        action="store_true",
        help="run the scene zoo on the CPU with --presets (default medium), writing --json (default "
        "runs/zoo_cpu_quality.json; the committed results are replaced only when --json names them)",
    )
    g.add_argument(
        "--zoo-scenes",
        default=None,
        metavar="A,B",
        help="with --zoo: a comma list of zoo scenes, or small / large for a tier (default all)",
    )
    g.add_argument(
        "--seeds",
        default="0,1",
        metavar="0,1",
        help="with --zoo: the scene seeds, each scene streamed once per seed (default 0,1: the zoo rule needs two to "
        "measure its noise); the summary takes per scene the mean over the seeds and reports their spread",
    )
    g.add_argument(
        "--zoo-reference",
        default=None,
        metavar="PRESET",
        help="with --zoo: the preset the zoo rule judges the others against (default medium when run, else the first)",
    )
    g.add_argument(
        "--zoo-crf",
        type=float,
        default=None,
        metavar="CRF",
        help="with --zoo: the x264 CRF of every scene's videos (default the writer's 20; another value makes "
        "datasets of their own): how much the decoded pictures' fidelity limits the closed loop",
    )
    g.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="with --zoo (or --sweep): units run at once, one process each (default 1; "
        "the quality does not depend on it, the ms do)",
    )
    add_ray_argument(p, "with --zoo or --sweep")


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
        sweep_configs(UpdateConfig.preset("medium"), [k for k in sweep if k != "encoder"])  # unknown knobs fail now
    paths = {}
    for scene in scenes:
        paths[scene] = (
            args.json
            if args.json and len(scenes) == 1
            else (args.json.replace(".json", f"-{scene}.json") if args.json else f"bench-{scene}.json")
        )
        d = os.path.dirname(paths[scene])
        if d:
            os.makedirs(d, exist_ok=True)
    if args.ray is not None or (sweep and args.jobs > 1):
        return _units_command(args, scenes, presets, sweep, device, frames, paths)
    for scene in scenes:
        json_path = paths[scene]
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
        _write_bench(out, scene, json_path)
    return 0


def _write_bench(out, scene: str, json_path: str) -> None:
    """The bench JSON of one scene, its Pareto PNG beside it, the table printed."""
    from ..viz import plot_pareto, save_figure  # matplotlib, imported only where a plot is written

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


def _units_command(args, scenes, presets, sweep, device, frames, paths) -> int:
    """The bench as units (codgs_warp.distributed) on Ray (--ray) or a local pool (--jobs N): every scene's rows at
    once; a rerun with the same --json skips the rows already written at this commit. Exit 1 when a row is missing."""
    outs, totals = run_sweep_units(
        scenes,
        presets=presets,
        sweep=sweep,
        device=device,
        frames=frames,
        threads=args.threads,
        decode_backend=args.decode_backend,
        flow=not args.no_flow,
        ray=args.ray,
        jobs=args.jobs if args.ray is None or args.jobs > 1 else None,
        json_paths=paths,
        on_update=lambda scene, partial: write_json(partial, paths[scene]),
    )
    missing = []
    for scene in scenes:
        out = outs[scene]
        if out is None:
            missing.append(f"{scene}: baselines")
            continue
        _write_bench(out, scene, paths[scene])
        missing += [m["unit"] for m in out["missing"]]
    if missing:
        print(f"missing {len(missing)} unit(s): {', '.join(missing)} (a rerun with the same --json runs only these)")
        return 1
    return 0


def _zoo_command(args) -> int:
    """``--zoo``: :func:`codgs_warp.zoo.run_zoo`, its JSON written after every scene, the table printed."""
    presets = ["medium"] if args.presets is None else split_presets(args.presets)
    path = args.json or DEFAULT_ZOO_JSON
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    if args.ray is not None or args.jobs > 1:
        return _zoo_units_command(args, presets, path)
    out = run_zoo(
        args.zoo_scenes,
        presets=presets,
        device=args.device or "cpu",
        quick=args.quick,
        threads=args.threads,
        decode_backend=args.decode_backend,
        jobs=args.jobs,
        on_scene=lambda partial: write_json(zoo_compact(partial), path, compact=True),
        crf=args.zoo_crf,
        seeds=args.seeds,
        reference=args.zoo_reference,
    )
    write_json(zoo_compact(out), path, compact=True)
    print(format_zoo_table(out))
    print(f"wrote {path} ({out['wall_s']:.0f} s)")
    return 0


def _zoo_units_command(args, presets, path: str) -> int:
    """``--zoo --ray [ADDRESS]`` or ``--zoo --jobs N``: the zoo as units (a scene x a preset,
    codgs_warp.distributed); a rerun with the same --json skips the units written at this commit. Exit 1 when a unit
    is missing."""
    out = run_zoo_units(
        args.zoo_scenes,
        presets=presets,
        device=args.device or "cpu",
        quick=args.quick,
        threads=args.threads,
        decode_backend=args.decode_backend,
        crf=args.zoo_crf,
        seeds=args.seeds,
        reference=args.zoo_reference,
        ray=args.ray,
        jobs=args.jobs if args.ray is None or args.jobs > 1 else None,
        json_path=path,
        on_update=lambda partial: write_json(zoo_compact(partial), path, compact=True),
    )
    write_json(zoo_compact(out), path, compact=True)
    print(format_zoo_table(out))
    print(f"wrote {path} ({out['wall_s']:.0f} s)")
    if out["missing"]:
        names = ", ".join(m["unit"] for m in out["missing"])
        print(f"missing {len(out['missing'])} unit(s): {names} (a rerun with the same --json runs only these)")
        return 1
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench",
        help="speed-accuracy benchmark of the update on synthetic scenes",
        description="The speed-accuracy trade of the CoDGS update on synthetic scenes: baselines, presets and "
        "(--sweep) knobs varied one at a time; a table, a JSON and a Pareto plot.",
        epilog=sweep_knobs_help() + "\n\n" + bench_columns_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(p)
    p.set_defaults(func=bench_command)
