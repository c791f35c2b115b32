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

``gap_closure``: at each I-frame after the first, the held-out PSNR of the keyframe as installed (the render of that
frame) for every row, and the share of the gap between the streamed model (N = 0) and a reference that each N closes,
``(psnr_N - psnr_0) / (psnr_ref - psnr_0)``. The references: the dataset's true keyframe (always) and, with
``--cold-iterations K``, a cold fit (``fast`` preset, K iterations from a random cloud; at ``--cold-frames``, default
every later I-frame) to the same train pictures (the
issue's target: N = 200 closes >= 90 % of the gap to a full cold fit). A share is None where the gap is under 0.1 dB.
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


def _synth_preset(name: str):
    """``--preset``: a synthetic preset's name, or ``zoo:NAME`` for the scene of a zoo entry (its SynthPreset)."""
    if not name.startswith("zoo:"):
        return name
    from codgs_warp.zoo import zoo_scene

    try:
        return zoo_scene(name[4:]).synth
    except ValueError as e:
        raise SystemExit(f"refit: {e}") from None


def _closure(psnr_n: float, psnr_0: float, psnr_ref: float) -> float | None:
    """The share of the gap ``psnr_ref - psnr_0`` (dB) that ``psnr_n`` closes; None where the gap is under 0.1 dB."""
    gap = psnr_ref - psnr_0
    return None if abs(gap) < 0.1 else float((psnr_n - psnr_0) / gap)


def _cold_fits(ds, frames: list[int], iterations: int, device) -> dict[int, dict]:
    """Per I-frame: a cold fit (``fast`` preset, random cloud) to the train pictures and its held-out PSNR (dB)."""
    from codgs_warp.keyframes_fit import fit_capture_keyframe

    out = {}
    for t in frames:
        rep = fit_capture_keyframe(ds, t, iterations=iterations, config="fast", device=device, init="random")
        out[t] = {
            "iterations": iterations,
            "seconds": rep.seconds,
            "gaussians": int(rep.gaussians.count),
            "train_psnr": rep.train_psnr,
            "test_psnr": float(np.mean(rep.test_psnr)),
        }
        print(f"cold fit of frame {t} ({iterations} it, {rep.seconds:.0f} s): held-out {out[t]['test_psnr']:.2f} dB")
    return out


def _gap_closure(rows: list[dict], frames: list[int], cold: dict[int, dict]) -> list[dict]:
    """Per later I-frame ``t``: every row's held-out PSNR at ``t`` and each N's share of the gap to the true keyframe
    (and to the cold fit, where there is one); ``rows`` are those of :func:`_row`, ``true`` and ``N=0`` among them."""
    by = {r["keyframes"]: r for r in rows}
    out = []
    for t in frames:
        ps = {k: r["psnr_per_frame"][t] for k, r in by.items()}
        rec = {"frame": t, "test_psnr": ps, "closure_vs_true": {}, "closure_vs_cold": {}}
        if t in cold:
            rec["cold_fit"] = cold[t]
        for k, v in ps.items():
            if k in ("true", "N=0") or "N=0" not in ps:
                continue
            rec["closure_vs_true"][k] = _closure(v, ps["N=0"], ps["true"])
            if t in cold:
                rec["closure_vs_cold"][k] = _closure(v, ps["N=0"], cold[t]["test_psnr"])
        print(
            f"I-frame {t}: held-out "
            + ", ".join(f"{k} {v:.2f}" for k, v in ps.items())
            + f"; closure {rec['closure_vs_true']}"
        )
        out.append(rec)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None)
    ap.add_argument(
        "--preset",
        default="tiny",
        help="synthetic preset (default tiny), or zoo:NAME for a zoo scene's (zoo:dome31: 27 train cameras, small)",
    )
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--gop", type=int, default=10)
    ap.add_argument("--iterations", default="0,50,200,1000", help="comma list of N")
    ap.add_argument("--quick", action="store_true", help="8 frames, GOP 4, N = 0, 10")
    ap.add_argument("--cold-iterations", type=int, default=0, help="K > 0: a cold fit of K iterations per I-frame")
    ap.add_argument("--cold-frames", default=None, help="comma list of the I-frames to cold-fit (default all later)")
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
            os.path.join(tmp, "ds"), preset=_synth_preset(args.preset), frames=frames, gop=gop, device=device,
            progress=False,
        )  # fmt: skip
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
        later = list(range(gop, frames, gop))
        cold_at = later if args.cold_frames is None else [int(v) for v in args.cold_frames.split(",")]
        cold = _cold_fits(ds, cold_at, args.cold_iterations, device) if args.cold_iterations > 0 else {}
        out["gap_closure"] = _gap_closure(out["rows"], later, cold)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
