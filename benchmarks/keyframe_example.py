"""What makes a usable keyframe, measured on the README's worked example: the fitted keyframe of frame 0 against the
true one, and what streaming with it gains over the static keyframe.

Runs the README's commands: ``codgs-warp synth WORK/example --layout colmap --frames 30``, then for each iteration count
``codgs-warp keyframe WORK/example --frame 0 --out WORK/kfN --iterations N --test-cameras cam00`` and
``codgs-warp run WORK/example --keyframes WORK/kfN --test-cameras cam00 --baselines static --no-video``, and the same
run with the true keyframe (``WORK/example/model``). A step whose output is already in ``WORK`` is read, not run again
(``--work`` keeps the folder between runs). Writes ``--json``: per keyframe, the train cameras, the iterations, the
fit's seconds and Gaussians, its train and held-out PSNR (and the true keyframe's), the alignment check's PSNR, and
the stream's held-out PSNR and its gain over static (mean over the P-frames and at the last frame).

    python benchmarks/keyframe_example.py --iterations 100,300,1000 --json benchmarks/results/keyframe_example_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(argv: list[str]) -> None:
    from codgs_warp.cli import main

    rc = main([str(a) for a in argv])
    if rc != 0:
        raise SystemExit(f"keyframe_example: codgs-warp {' '.join(map(str, argv))} exited {rc}")


def _stream(example: str, keyframes: str, out: str, device: str) -> dict:
    """The run's metrics (run once, then read from ``out``)."""
    path = os.path.join(out, "metrics.json")
    if not os.path.isfile(path):
        args = ["run", example, "--keyframes", keyframes, "--test-cameras", "cam00", "--baselines", "static"]
        _cli(args + ["--no-video", "--out", out, "--overwrite", "--device", device])
    with open(path) as f:
        m = json.load(f)
    s = m["methods"]["codec"]["summary"]
    return {
        "keyframe_held_out_psnr": m["methods"]["codec"]["psnr"][0],  # frame 0: the keyframe itself, held out
        "static_psnr_mean_p": m["methods"]["static"]["summary"].get("psnr_mean_p"),
        "alignment_psnr": (m.get("alignment") or {}).get("psnr"),
        "stream_psnr_mean_p": s.get("psnr_mean_p"),
        "delta_psnr_mean_p_vs_static": s.get("delta_psnr_mean_p_vs_static"),
        "delta_psnr_last_vs_static": s.get("delta_psnr_last_vs_static"),
        "frames": m.get("frames"),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iterations", default="100,300,1000", help="comma list of fit iterations (default 100,300,1000)")
    p.add_argument("--work", default=None, help="working folder, kept (default: a temporary one, removed)")
    p.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    p.add_argument("--json", default=os.path.join("runs", "keyframe_example.json"), help="the results JSON")
    args = p.parse_args(argv)
    iterations = [int(t) for t in args.iterations.split(",") if t.strip()]
    tmp = None if args.work else tempfile.TemporaryDirectory()
    work = args.work or tmp.name
    os.makedirs(work, exist_ok=True)
    os.makedirs(os.path.join(work, "runs"), exist_ok=True)
    example = os.path.join(work, "example")
    if not os.path.isfile(os.path.join(example, "export.json")):
        _cli(["synth", example, "--layout", "colmap", "--frames", "30", "--device", args.device, "--quiet"])
    from codgs_warp.results import run_info

    out = {"example": "codgs-warp synth example --layout colmap --frames 30", "device": args.device, "rows": []}
    out.update(run_info(args.device))
    d = os.path.dirname(args.json)
    if d:
        os.makedirs(d, exist_ok=True)

    def write() -> None:  # after every row: a long run keeps what it measured
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)

    true = {"keyframe": "true (synth's)", "iterations": None, "fit_s": None}
    true.update(_stream(example, os.path.join(example, "model"), os.path.join(work, "runs", "true"), args.device))
    out["rows"].append(true)
    for n in iterations:
        kf = os.path.join(work, f"kf{n}")
        fit_json = os.path.join(kf, "fit_000000.json")
        if not os.path.isfile(fit_json):
            t0 = time.perf_counter()
            _cli(["keyframe", example, "--frame", 0, "--out", kf, "--iterations", n, "--test-cameras", "cam00"])
            print(f"keyframe_example: {n} iterations fitted in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        with open(fit_json) as f:
            fit = json.load(f)
        row = {
            "keyframe": f"fitted, {n} iterations",
            "iterations": fit["iterations"],
            "train_cameras": len(fit["train_cameras"]),
            "fit_s": fit.get("fit_seconds"),
            "gaussians": fit["gaussians"],
            "train_psnr": fit["train_psnr"],
            "held_out_psnr": fit["test_psnr_mean"],
        }
        row.update(_stream(example, kf, os.path.join(work, "runs", f"kf{n}"), args.device))
        out["rows"].append(row)
        true.update(train_cameras=row["train_cameras"], train_psnr=None)
        write()
    write()
    print(f"keyframe_example: wrote {args.json}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
