"""The bench rows of ``run --refit-keyframes N`` (issue 23): GOP-mean quality and ms per refit for N = 0, 50, 200, 1000,
against the same stream with the dataset's true keyframe at every I-frame.

    python benchmarks/refit.py --device cuda:0 --preset tiny --frames 30 --gop 10 --json
    benchmarks/results/refit_<card>.json
    python benchmarks/refit.py --device cpu --quick          # 8 frames, GOP 4, N = 0, 10: checks that the script works

A synthetic dataset (``--preset``, written into a temporary folder) streams through the ``medium`` update with the
static baseline; the rows are: ``true`` (the dataset's keyframe at every I-frame) and one per N (the first keyframe
true, every later I-frame a warm refit of N iterations of the streamed model to the decoded train pictures,
:mod:`codgs_warp.refit`; N = 0 propagates the streamed model through the I-frame). Per row: held-out PSNR / SSIM
averaged over all frames and over the GOPs after the first (where the refits act), and the mean ms of a refit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np
import warp as wp

from codgs_warp.io import open_dataset
from codgs_warp.refit import RefitKeyframes
from codgs_warp.results import run_info
from codgs_warp.stream import StreamController
from codgs_warp.synth.dataset import write_dataset


def _row(name: str, ctl: StreamController, gop: int, src: RefitKeyframes | None) -> dict:
    res = ctl.result
    ps = np.array([f.methods["codec"].psnr for f in res.frames], np.float64)
    ss = np.array([f.methods["codec"].ssim for f in res.frames], np.float64)
    later = np.array([f.index >= gop for f in res.frames])
    refits = src.refits if src is not None else []
    row = {
        "keyframes": name,
        "psnr_mean": float(np.nanmean(ps)),
        "ssim_mean": float(np.nanmean(ss)),
        "psnr_mean_after_first_gop": float(np.nanmean(ps[later])) if later.any() else None,
        "ssim_mean_after_first_gop": float(np.nanmean(ss[later])) if later.any() else None,
        "psnr_per_frame": [float(v) for v in ps],
        "refits": refits,
        "refit_ms_mean": float(np.mean([r["ms"] for r in refits])) if refits else None,
    }
    print(
        f"{name:>6}: PSNR {row['psnr_mean']:.2f} dB (after the first GOP {row['psnr_mean_after_first_gop']:.2f}), "
        f"SSIM {row['ssim_mean']:.4f}" + (f", {row['refit_ms_mean']:.0f} ms per refit" if refits else ""),
        flush=True,
    )
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--preset", default="tiny", help="synthetic preset (default tiny)")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--gop", type=int, default=10)
    ap.add_argument("--iterations", default="0,50,200,1000", help="comma list of N")
    ap.add_argument("--quick", action="store_true", help="8 frames, GOP 4, N = 0, 10")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    frames, gop, ns = (
        (8, 4, [0, 10]) if args.quick else (args.frames, args.gop, [int(v) for v in args.iterations.split(",")])
    )
    out = {
        "benchmark": "refit",
        "info": run_info(device),
        "preset": args.preset,
        "frames": frames,
        "gop": gop,
        "rows": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        root = write_dataset(
            os.path.join(tmp, "ds"), preset=args.preset, frames=frames, gop=gop, device=device, progress=False
        )
        ds = open_dataset(root)
        for n in [None] + ns:
            src = None if n is None else RefitKeyframes(ds, n)
            ctl = StreamController(
                ds, "medium", device=device, keyframes=src, baselines=("static",), alignment_check=False
            )
            if src is not None:
                src.attach(ctl)
            ctl.run()
            out["rows"].append(_row("true" if n is None else f"N={n}", ctl, gop, src))
            if src is not None:
                src.close()
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
