"""Benchmark of the differentiable rasterizer and the fitter (issue 23; see benchmarks/README.md "fit.py").

    python benchmarks/fit.py --device cuda:0 --json benchmarks/results/fit_<card>.json
    python benchmarks/fit.py --device cpu --quick           # small sizes: checks that the script works

Sections (--quick shrinks every size):

* ``iteration``: one fitting step (from the perturbed copy of ``refit`` below) on the panoptic-like scene of
benchmarks/render.py (200k surface Gaussians, 27 dome
  cameras at 640x360, degree-3 SH): forward (binning + values + compositing), loss (L1 + 0.2 D-SSIM and its gradient),
  backward (compositing + projection), Adam; median (p10, p90) of synchronised runs after warm-up, per stage and whole.
* ``refit``: a warm refit (``refit`` preset) of that scene from a perturbed copy (means jittered by 5 mm, colours
  shifted by 0.05) to the true renders, N = 50 and 200 iterations: wall time and train PSNR before / after. The issue's
  target is <= 2 s for N = 200 on an H100.
* ``cold_fit``: the keyframe of frame 0 of a synthetic dataset (tiny preset; --cold-preset) fitted from a random cloud
  (``fast`` preset) against the true keyframe's render, on the train and the held-out cameras.

Checks before timing (the script stops when one fails): the forward colour equals ``Rasterizer.render`` (PSNR >= 40 dB
against it), the gradients are finite and a small step against them lowers the loss.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from render import _time, capture_scene, dome_rig  # noqa: E402  (the scenes and the timer of the render benchmark)

from codgs_warp.differentiable import DifferentiableRasterizer  # noqa: E402
from codgs_warp.fitting import FIT_PRESETS, KeyframeFitter, PhotometricLoss  # noqa: E402
from codgs_warp.gaussians import Gaussians  # noqa: E402
from codgs_warp.rendering import Rasterizer, scene_near_plane  # noqa: E402
from codgs_warp.results import run_info  # noqa: E402


def _psnr(a, b) -> float:
    mse = float(np.mean((np.clip(np.asarray(a, np.float64), 0, 1) - np.asarray(b, np.float64)) ** 2))
    return 99.0 if mse == 0 else -10 * np.log10(mse)


def _perturbed(g: Gaussians, rng, device) -> Gaussians:
    n = g.count
    sh = g.sh_numpy().copy()
    sh[:, 0] += 0.05 / 0.28209479177387814 * rng.choice([-1.0, 1.0], (n, 3))
    return Gaussians.from_native(
        means=g.means_numpy() + rng.normal(0, 0.005, (n, 3)).astype(np.float32),
        quats=g.quats_numpy(),
        log_scales=g.log_scales.numpy(),
        opacity_logits=g.opacity_logits.numpy(),
        sh=sh,
        device=device,
    )


def bench_iteration(g, rig, targets, device, runs, warmup) -> dict:
    """The four stages of a step, timed apart and together, after the checks."""
    near = scene_near_plane(g, rig)
    dr = DifferentiableRasterizer(device, near=near)
    loss = PhotometricLoss(targets, rig.width, rig.height, device=device)
    cams = dr.camera_arrays(rig)
    fitter_state = {}
    # checks: the forward against the renderer; a step against the gradient lowers the loss
    img = dr.forward(g, rig, camera_arrays=cams)
    ras = Rasterizer(device, near=near)
    ref = ras.render(g, rig, mode="rgb").rgb.numpy().reshape(len(rig), rig.height, rig.width, 3)
    fwd = img.rgb.numpy().reshape(ref.shape)
    agree = _psnr(fwd, np.clip(ref, 0, 1))
    if agree < 40.0:
        raise SystemExit(
            f"check failed: the differentiable forward differs from Rasterizer.render (PSNR {agree:.1f} dB < 40)"
        )
    gl = loss.backward(img.rgb)
    l0 = loss.value()[0]
    grads = dr.backward(gl).numpy()
    if not all(np.all(np.isfinite(v)) for v in grads.values()):
        raise SystemExit("check failed: non-finite gradients")
    step = 1e-3 / max(float(np.abs(grads["sh"]).max()), 1e-12)
    g2 = Gaussians.from_native(
        means=g.means_numpy(),
        quats=g.quats_numpy(),
        log_scales=g.log_scales.numpy(),
        opacity_logits=g.opacity_logits.numpy(),
        sh=g.sh_numpy() - step * grads["sh"],
        device=device,
    )
    loss.backward(dr.forward(g2, rig, camera_arrays=cams).rgb)
    l1 = loss.value()[0]
    if not l1 < l0:
        raise SystemExit(f"check failed: a step against the SH gradient does not lower the loss ({l0:.6f} -> {l1:.6f})")
    fitter_state["check"] = {"forward_vs_render_psnr_db": agree, "loss_before_step": l0, "loss_after_step": l1}

    out = {"gaussians": g.count, "cameras": len(rig), "size": [rig.width, rig.height], "checks": fitter_state["check"]}
    out["forward_ms"] = _time(lambda: dr.forward(g, rig, camera_arrays=cams), device, runs, warmup)
    dr.forward(g, rig, camera_arrays=cams)
    out["loss_ms"] = _time(lambda: loss.backward(img.rgb), device, runs, warmup)
    gl = loss.backward(img.rgb)
    out["backward_ms"] = _time(lambda: dr.backward(gl), device, runs, warmup)
    fit = KeyframeFitter(rig, targets, config="refit", device=device)
    fit.set_state(
        {
            "means": g.means_numpy(),
            "quats": g.quats_numpy(),
            "log_scales": g.log_scales.numpy().reshape(-1, 3),
            "opacity_logits": g.opacity_logits.numpy(),
            "sh": g.sh_numpy(),
        }
    )
    gr = dr.backward(gl)
    out["adam_ms"] = _time(lambda: fit.adam_step(10, gr), device, runs, warmup)

    def whole():
        im = dr.forward(g, rig, camera_arrays=cams)
        dr.backward(loss.backward(im.rgb))

    out["forward_loss_backward_ms"] = _time(whole, device, runs, warmup)
    out["intersections"] = dr.raster.intersection_count()
    return out


def bench_refit(g, rig, targets, device, iterations) -> list[dict]:
    rows = []
    rng = np.random.default_rng(1)
    start = _perturbed(g, rng, device)
    for n in iterations:
        cfg = replace(FIT_PRESETS["refit"], max_gaussians=int(1.2 * g.count), log_every=max(1, n))
        fitter = KeyframeFitter(rig, targets, config=cfg, device=device)
        fitter.fit(start, iterations=2)  # warm-up: kernels loaded, buffers sized
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        res = fitter.fit(start, iterations=n)
        wp.synchronize_device(device)
        s = time.perf_counter() - t0
        rows.append(
            {
                "iterations": n,
                "seconds": s,
                "ms_per_iteration": 1e3 * s / n,
                "train_psnr_before": res.history[0]["psnr"],
                "train_psnr_after": res.train_psnr,
                "gaussians_after": res.gaussians.count,
            }
        )
        print(
            f"refit N={n}: {s:.2f} s ({1e3 * s / n:.1f} ms/it), train PSNR {res.history[0]['psnr']:.2f} -> "
            f"{res.train_psnr:.2f} dB",
            flush=True,
        )
    return rows


def bench_cold_fit(preset: str, iterations: int, device, random_points: int | None) -> dict:
    from codgs_warp.io import open_dataset
    from codgs_warp.keyframes_fit import decode_train_frame, fit_capture_keyframe, held_out_psnr
    from codgs_warp.synth.dataset import write_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = write_dataset(os.path.join(tmp, "ds"), preset=preset, frames=1, device=device, progress=False)
        ds = open_dataset(root)
        t0 = time.perf_counter()
        rep = fit_capture_keyframe(
            ds, 0, iterations=iterations, config="fast", device=device, random_points=random_points
        )
        secs = time.perf_counter() - t0
        imgs = decode_train_frame(ds.train_videos, ds.train.names, 0, ds.train.width, ds.train.height)
        true = ds.load_keyframe(0, device=device)
        true_train = float(np.mean(held_out_psnr(true, ds.train, imgs, background=ds.background)))
        fit_train = float(np.mean(held_out_psnr(rep.gaussians, ds.train, imgs, background=ds.background)))
    return {
        "preset": preset,
        "iterations": iterations,
        "seconds": secs,
        "gaussians": rep.gaussians.count,
        "train_psnr": fit_train,
        "true_keyframe_train_psnr": true_train,
        "test_psnr": float(np.mean(rep.test_psnr)),
        "true_keyframe_test_psnr": float(np.mean(rep.true_test_psnr)),
        "train_gap_db": true_train - fit_train,
        "test_gap_db": float(np.mean(rep.true_test_psnr)) - float(np.mean(rep.test_psnr)),
        "init": rep.init,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--quick", action="store_true", help="small sizes (checks that the script works)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--cold-preset", default="tiny", help="synthetic preset of the cold fit (default tiny)")
    ap.add_argument(
        "--cold-iterations", type=int, default=None, help="iterations of the cold fit (default 2000; --quick 60)"
    )
    ap.add_argument("--skip", default="", help="comma list of sections to skip: iteration, refit, cold_fit")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    if args.quick:
        n, C, W, H, runs, refit_its, cold_its, cold_pts = 4000, 4, 128, 72, 3, (5, 20), 60, 300
    else:
        n, C, W, H, runs, refit_its, cold_its, cold_pts = 200_000, 27, 640, 360, args.runs, (50, 200), 2000, None
    if args.cold_iterations is not None:
        cold_its = args.cold_iterations
    info = run_info(device)
    out = {"benchmark": "fit", "info": info, "device": info.get("device"), "quick": bool(args.quick)}
    print(f"device: {info.get('device')}", flush=True)
    g = capture_scene(n, wall=False, seed=1, device=device)
    rig = dome_rig(C, W, H)
    targets = np.clip(
        Rasterizer(device, near=scene_near_plane(g, rig)).render(g, rig, mode="rgb").rgb.numpy().reshape(C, H, W, 3),
        0,
        1,
    )
    if "iteration" not in skip:  # a step of a fit from a perturbed copy to the true renders
        out["iteration"] = bench_iteration(
            _perturbed(g, np.random.default_rng(2), device), rig, targets, device, runs, min(args.warmup, runs)
        )
        it = out["iteration"]
        print(
            "iteration: "
            + ", ".join(
                f"{k} {it[k]['median']:.1f} ms"
                for k in ("forward_ms", "loss_ms", "backward_ms", "adam_ms", "forward_loss_backward_ms")
            ),
            flush=True,
        )
    if "refit" not in skip:
        out["refit"] = bench_refit(g, rig, targets, device, refit_its)
    if "cold_fit" not in skip:
        out["cold_fit"] = bench_cold_fit(args.cold_preset, cold_its, device, cold_pts)
        cf = out["cold_fit"]
        print(
            f"cold fit ({cf['preset']}, {cf['iterations']} it, {cf['seconds']:.0f} s): train "
            f"{cf['train_psnr']:.2f} dB vs the true "
            f"keyframe's {cf['true_keyframe_train_psnr']:.2f}; held-out {cf['test_psnr']:.2f} vs "
            f"{cf['true_keyframe_test_psnr']:.2f}",
            flush=True,
        )
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
