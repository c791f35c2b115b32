"""Record, or compare, what the stream computes: the check that a refactoring changed no result.

``record`` streams synthetic scenes (one I-frame + P-frames, the bench's datasets) with every preset on one device
and writes, per scene and preset, the codec method's Gaussians (means, quats) after the last frame, every baseline's
Gaussians, the ``metrics.json`` dict of the run without its timings (PSNR, SSIM, motion errors, update statistics,
skipped frames, the summary) and the names of the timed stages, plus the bench's table rows of the run (their
quality columns). ``compare`` reads two recordings and reports every array or value that differs, bit for bit.

    python benchmarks/identity.py record OUT_DIR [--scenes tiny,panoptic-like] [--presets light,medium,heavy]
    python benchmarks/identity.py compare BEFORE_DIR AFTER_DIR

On the CPU device the pipeline is deterministic (every kernel runs its threads in order), so two recordings of the
same code and the same cached dataset are identical; ``compare`` exits 1 when anything differs. A configuration knob
that only the later recording has, at its default value, is a knob added since and not a difference.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

import numpy as np

TIMING_KEYS = (
    "ms",
    "ms_mean_p_frames",
    "fps_serial",
    "fps_loop",
    "end_to_end_ms_mean_p",
    "warmup_ms",
    "commit",
    "versions",
    "ms_p10_p90",
    "end_to_end_ms",
    "wall_s",
)
"""Keys whose values are wall-clock times or describe the checkout (left out of the comparison)."""


def _strip(obj):
    """``obj`` without the timing keys (recursively); the stage names of each ``ms`` dict are kept apart."""
    if isinstance(obj, dict):
        out = {k: _strip(v) for k, v in obj.items() if k not in TIMING_KEYS}
        if isinstance(obj.get("ms"), dict):
            out["ms_stage_names"] = sorted(obj["ms"])
        return out
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _imports():
    """The library entry points this script uses."""
    from codgs_warp import StreamController
    from codgs_warp.benchmark import bench_row, method_series
    from codgs_warp.io import open_dataset
    from codgs_warp.results import json_ready
    from codgs_warp.synth.cache import synthetic_dataset

    return StreamController, open_dataset, synthetic_dataset, bench_row, method_series, json_ready


def record(out: str, scenes, presets, *, frames: int, device: str) -> None:
    StreamController, open_dataset, synthetic_dataset, bench_row, method_series, json_ready = _imports()
    os.makedirs(out, exist_ok=True)
    for scene in scenes:
        ds = open_dataset(synthetic_dataset(scene, frames=frames, gop=None, seed=0, device=device, progress=False))
        baselines = ("static", "oracle", "flow") if scene == "tiny" else ("static", "oracle")
        for preset in presets:
            sys.stderr.write(f"[identity] {scene} {preset}\n")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ctl = StreamController(ds, preset, device=device, baselines=baselines)
                arrays = {}
                for _fr in ctl.stream(frames):
                    pass
                for name, g in ctl.states.items():
                    arrays[f"{name}_means"] = g.means_numpy().copy()
                    arrays[f"{name}_quats"] = g.quats_numpy().copy()
                res = ctl.result
            metrics = _strip(json_ready(res.to_dict()))
            static, oracle = method_series(res, "static"), method_series(res, "oracle")
            rows = [
                _strip(
                    json_ready(
                        bench_row(
                            res,
                            m,
                            label=m,
                            group="identity",
                            config=ctl.config if m != "static" else None,
                            static=static,
                            oracle=oracle,
                        )
                    )
                )
                for m in res.methods
            ]
            tag = f"{scene}_{preset}"
            np.savez(os.path.join(out, f"{tag}.npz"), **arrays)
            with open(os.path.join(out, f"{tag}.json"), "w", encoding="utf-8") as f:
                json.dump({"metrics": metrics, "rows": rows}, f, indent=1, sort_keys=True)


def _new_knob_at_default(key: str, value) -> bool:
    """Whether ``key`` is a configuration knob that the code under test has and the recording before did not, with
    its default value: a knob added since, which leaves the run as it was (a recording made before a knob existed
    cannot hold it)."""
    from codgs_warp.config import UpdateConfig

    defaults = UpdateConfig().flat()
    return key in defaults and defaults[key] == value


def _diff(a, b, where: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a and _new_knob_at_default(k, b[k]):
                continue
            if k not in a or k not in b:
                out.append(f"{where}.{k}: only in {'after' if k not in a else 'before'}")
            else:
                _diff(a[k], b[k], f"{where}.{k}", out)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: length {len(a)} -> {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{where}[{i}]", out)
    elif a != b and not (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b)):
        out.append(f"{where}: {a!r} -> {b!r}")


def compare(before: str, after: str) -> int:
    tags = sorted(os.path.splitext(n)[0] for n in os.listdir(before) if n.endswith(".npz"))
    if not tags:
        print(f"{before}: no recording")
        return 1
    problems: list[str] = []
    for tag in tags:
        pa, pb = os.path.join(before, tag), os.path.join(after, tag)
        if not os.path.isfile(pb + ".npz"):
            problems.append(f"{tag}: not recorded in {after}")
            continue
        A, B = np.load(pa + ".npz"), np.load(pb + ".npz")
        for k in sorted(set(A.files) | set(B.files)):
            if k not in A.files or k not in B.files:
                problems.append(f"{tag}: array {k} only in {'after' if k not in A.files else 'before'}")
            elif A[k].shape != B[k].shape or A[k].tobytes() != B[k].tobytes():
                d = (
                    np.abs(A[k].astype(np.float64) - B[k].astype(np.float64)).max()
                    if A[k].shape == B[k].shape
                    else None
                )
                problems.append(f"{tag}: array {k} differs (max |diff| {d})")
        with open(pa + ".json", encoding="utf-8") as f:
            ja = json.load(f)
        with open(pb + ".json", encoding="utf-8") as f:
            jb = json.load(f)
        _diff(ja, jb, tag, problems)
        print(f"{tag}: {len(A.files)} arrays, metrics and {len(ja['rows'])} bench rows compared")
    for p in problems:
        print("DIFFERS", p)
    print("identical" if not problems else f"{len(problems)} differences")
    return 1 if problems else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out")
    r.add_argument("--scenes", default="tiny")
    r.add_argument("--presets", default="light,medium,heavy")
    r.add_argument("--frames", type=int, default=16)
    r.add_argument("--device", default="cpu")
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    args = ap.parse_args(argv)
    if args.cmd == "compare":
        return compare(args.before, args.after)
    record(
        args.out,
        [s for s in args.scenes.split(",") if s],
        [p for p in args.presets.split(",") if p],
        frames=args.frames,
        device=args.device,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
