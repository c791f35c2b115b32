"""A cold fit by our fitter beside gsplat's trainer on the same pictures (issue 23's held-out target, see
benchmarks/README.md "fit_gsplat.py").

    python benchmarks/fit_gsplat.py --device cuda:0 --json benchmarks/results/fit_gsplat_<card>.json
    python benchmarks/fit_gsplat.py --device cpu --quick     # ours only (gsplat runs on CUDA): checks the script

Both fits read the same decoded frame-0 pictures of the train cameras of a synthetic dataset (``--preset``), start
from the same Gaussians (a random cloud in the train cameras' common frustum, ``init_gaussians``) and follow the same
schedule, ``FIT_PRESETS[--config]`` scaled to ``--iterations`` by ``FitConfig.for_iterations``: the learning rate of
each kind (the means' decaying exponentially from ``lr_means`` to ``lr_means_final`` times the scene extent), the SH
degree, the densification window, interval and gradient threshold (both normalise the screen-space gradient by half
the image size times the camera count), the clone/split scale, pruning by opacity and size and the opacity resets.
The loss is the same, ``(1 - 0.2) L1 + 0.2 (1 - SSIM)`` with 3DGS's 11-tap window (zero padding, as ours).
Our side is :class:`codgs_warp.fitting.KeyframeFitter`; gsplat's is ``gsplat.rasterization`` with PyTorch's Adam and
``gsplat.strategy.DefaultStrategy`` (its densification), the loop of gsplat's own trainer. Both fitted models are
then rendered by our rasterizer for the held-out cameras and compared with the dataset's reference pictures, so the
evaluation is the same too. The issue's target: ours within 1 dB of gsplat's held-out PSNR.

The gsplat side takes ``rasterization``, the strategy class and the torch device as arguments
(:func:`gsplat_fit`): the tests pass a small dense PyTorch splatting function in gsplat's place, so that everything
but gsplat's own CUDA call runs on a machine without a GPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from render import gsplat_unavailable as render_gsplat_unavailable  # noqa: E402  (the render benchmark's check)

from codgs_warp.fitting import (  # noqa: E402
    FIT_PRESETS,
    FitConfig,
    KeyframeFitter,
    images_to_float,
    init_gaussians,
    random_cloud_in_frustum,
    scene_extent,
)
from codgs_warp.gaussians import Gaussians  # noqa: E402
from codgs_warp.kernels.fit_loss import SSIM_C1, SSIM_C2, ssim_window  # noqa: E402
from codgs_warp.rendering import scene_near_plane  # noqa: E402
from codgs_warp.results import run_info  # noqa: E402


def torch_ssim(x, y):
    """Mean SSIM of renders ``x`` and targets ``y`` (torch [C,H,W,3] in [0,1]) with the fitting loss's window: the
    11-tap Gaussian of sigma 1.5 px, separable, zero padding at the edges (``codgs_warp.kernels.fit_loss``)."""
    import torch
    import torch.nn.functional as F

    w = torch.tensor(ssim_window(), dtype=x.dtype, device=x.device)
    r = len(w) // 2
    a = x.permute(0, 3, 1, 2)
    b = y.permute(0, 3, 1, 2)
    ch = a.shape[1]

    def blur(z):
        z = F.conv2d(z, w.view(1, 1, 1, -1).expand(ch, 1, 1, -1), padding=(0, r), groups=ch)
        return F.conv2d(z, w.view(1, 1, -1, 1).expand(ch, 1, -1, 1), padding=(r, 0), groups=ch)

    mx, my = blur(a), blur(b)
    sxx = blur(a * a) - mx * mx
    syy = blur(b * b) - my * my
    sxy = blur(a * b) - mx * my
    s = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))
    return s.mean()


def gsplat_fit(
    init: Gaussians,
    rig,
    images,
    config: FitConfig,
    *,
    background=(0.0, 0.0, 0.0),
    rasterization,
    strategy_cls,
    torch_device,
    synchronize=lambda: None,
) -> dict:
    """Fit ``init`` to ``images`` ([C,H,W,3] uint8 or float in [0,1], the train cameras ``rig``'s pictures) for
    ``config.iterations`` steps with gsplat's loop: ``rasterization`` (gsplat 1.5's signature) of every camera at
    once, the loss, PyTorch's Adam per kind (eps 1e-15 as gsplat's trainer), then ``strategy_cls``
    (``gsplat.strategy.DefaultStrategy``) after the step with ``config``'s densification settings.

    Returns ``gaussians`` (the fitted model as our :class:`Gaussians`, on the CPU), ``seconds`` (wall time of the
    loop, synchronised), ``history`` (loss and count every 10% of the fit) and ``strategy`` (the settings passed)."""
    import torch

    c = config
    n = init.count
    K = (c.sh_degree + 1) ** 2
    sh = np.zeros((n, max(K, init.sh_coeffs), 3), np.float32)
    sh[:, : init.sh_coeffs] = init.sh_numpy()

    def tensor(a):
        return torch.tensor(np.ascontiguousarray(a, np.float32), device=torch_device)

    params = torch.nn.ParameterDict(
        {
            "means": torch.nn.Parameter(tensor(init.means_numpy())),
            "scales": torch.nn.Parameter(tensor(init.log_scales.numpy().reshape(n, 3))),  # gsplat keeps the logs too
            "quats": torch.nn.Parameter(tensor(init.quats_numpy())),
            "opacities": torch.nn.Parameter(tensor(init.opacity_logits.numpy().reshape(n))),
            "sh0": torch.nn.Parameter(tensor(sh[:, :1])),
            "shN": torch.nn.Parameter(tensor(sh[:, 1:K])),
        }
    )
    extent = scene_extent(rig)
    rates = {
        "means": c.lr_means * extent,
        "scales": c.lr_log_scales,
        "quats": c.lr_quats,
        "opacities": c.lr_opacity,
        "sh0": c.lr_sh,
        "shN": c.lr_sh * c.sh_rest_factor,
    }
    optimizers = {
        k: torch.optim.Adam([{"params": params[k], "lr": lr, "name": k}], eps=1e-15) for k, lr in rates.items()
    }
    decay = torch.optim.lr_scheduler.ExponentialLR(
        optimizers["means"], gamma=(c.lr_means_final / c.lr_means) ** (1.0 / max(1, c.iterations))
    )
    settings = dict(
        prune_opa=c.min_opacity,
        grow_grad2d=c.densify_grad,
        grow_scale3d=c.percent_dense,
        prune_scale3d=c.prune_scale,
        refine_start_iter=c.densify_from,
        refine_stop_iter=c.densify_until,
        refine_every=c.densify_every,
        reset_every=c.opacity_reset_every,
        absgrad=False,
        revised_opacity=False,
        verbose=False,
    )
    strategy = strategy_cls(**settings)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=extent)
    C, H, W = len(rig), rig.height, rig.width
    target = tensor(images_to_float(images, "gsplat_fit"))
    viewmats, Ks = tensor(rig.viewmats), tensor(rig.Ks)
    bg = tensor(np.asarray(background, np.float32)).reshape(1, 3).expand(C, 3).contiguous()
    near = float(scene_near_plane(init.means_numpy(), rig))
    lam = float(c.lambda_dssim)
    history = []
    synchronize()
    t0 = time.perf_counter()
    for step in range(c.iterations):
        colors = torch.cat([params["sh0"], params["shN"]], 1)
        renders, _, info = rasterization(
            means=params["means"],
            quats=params["quats"],
            scales=torch.exp(params["scales"]),
            opacities=torch.sigmoid(params["opacities"]),
            colors=colors,
            viewmats=viewmats,
            Ks=Ks,
            width=W,
            height=H,
            near_plane=near,
            sh_degree=c.sh_degree,
            backgrounds=bg,
            packed=False,
            rasterize_mode="classic",
        )
        strategy.step_pre_backward(params, optimizers, state, step, info)
        loss = (1.0 - lam) * (renders - target).abs().mean() + lam * (1.0 - torch_ssim(renders, target))
        loss.backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        decay.step()
        strategy.step_post_backward(params, optimizers, state, step, info, packed=False)
        if step % max(1, c.iterations // 10) == 0 or step == c.iterations - 1:
            history.append(
                {"iteration": step, "loss": float(loss.detach()), "gaussians": int(params["means"].shape[0])}
            )
    synchronize()
    secs = time.perf_counter() - t0
    with torch.no_grad():
        host = {k: v.detach().float().cpu().numpy() for k, v in params.items()}
    q = host["quats"].astype(np.float64)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    fitted = Gaussians.from_native(
        means=host["means"],
        quats=q.astype(np.float32),
        log_scales=host["scales"],
        opacity_logits=host["opacities"],
        sh=np.concatenate([host["sh0"], host["shN"]], 1),
        device="cpu",
    )
    return {"gaussians": fitted, "seconds": secs, "history": history, "strategy": settings}


def gsplat_unavailable(device) -> str | None:
    """Why gsplat's trainer cannot run beside our fit on ``device`` (a sentence), or None: what the render benchmark
    needs (our side on CUDA, torch with CUDA, gsplat's rasterization) and gsplat's DefaultStrategy."""
    why = render_gsplat_unavailable(device)
    if why is not None:
        return why
    try:
        from gsplat.strategy import DefaultStrategy  # noqa: F401
    except Exception as e:  # noqa: BLE001 - any import failure means: no gsplat side
        return f"gsplat's DefaultStrategy does not import ({type(e).__name__}: {e})"
    return None


def _scores(g: Gaussians, ds, train_images, refs, device) -> dict:
    from codgs_warp.keyframes_fit import held_out_psnr

    g = g.to(device) if g.device != wp.get_device(device) else g
    train = held_out_psnr(g, ds.train, train_images, background=ds.background, device=device)
    test = held_out_psnr(g, ds.test, refs, background=ds.background, device=device) if refs is not None else []
    return {
        "train_psnr": float(np.mean(train)),
        "test_psnr": float(np.mean(test)) if test else None,
        "test_psnr_per_camera": test,
        "gaussians": int(g.count),
    }


def run(args, device) -> dict:
    from codgs_warp.io import open_dataset
    from codgs_warp.keyframes_fit import decode_train_frame
    from codgs_warp.synth.dataset import write_dataset

    cfg = FIT_PRESETS[args.config].for_iterations(args.iterations)
    out: dict = {"preset": args.preset, "config": args.config, "iterations": args.iterations, "seed": args.seed}
    with tempfile.TemporaryDirectory() as tmp:
        root = write_dataset(os.path.join(tmp, "ds"), preset=args.preset, frames=1, device=device, progress=False)
        ds = open_dataset(root)
        images = decode_train_frame(ds.train_videos, ds.train.names, 0, ds.train.width, ds.train.height)
        refs = ds.reference_images(0) if ds.test.count else None
        rng = np.random.default_rng(args.seed)
        points = random_cloud_in_frustum(ds.train, args.random_points or cfg.random_points, rng)
        init = init_gaussians(points, None, config=cfg, rng=rng, device="cpu")
        out.update(
            train_cameras=len(ds.train),
            test_cameras=int(ds.test.count),
            resolution=[ds.train.width, ds.train.height],
            init_gaussians=int(init.count),
            schedule={k: getattr(cfg, k) for k in ("densify_from", "densify_until", "densify_every")}
            | {"opacity_reset_every": cfg.opacity_reset_every, "sh_degree": cfg.sh_degree},
        )
        out["true_keyframe"] = _scores(ds.load_keyframe(0, device=device), ds, images, refs, device)
        print(f"true keyframe: held-out {out['true_keyframe']['test_psnr']:.2f} dB", flush=True)
        fitter = KeyframeFitter(
            ds.train, images, config=FIT_PRESETS[args.config], device=device, background=ds.background
        )
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        res = fitter.fit(init.to(device), iterations=args.iterations)
        wp.synchronize_device(device)
        out["ours"] = _scores(res.gaussians, ds, images, refs, device) | {"seconds": time.perf_counter() - t0}
        print(f"ours: held-out {out['ours']['test_psnr']:.2f} dB, {out['ours']['seconds']:.1f} s", flush=True)
        why = "--skip-gsplat" if args.skip_gsplat else gsplat_unavailable(device)
        if why is not None:
            out["gsplat"] = {"skipped": why}
            print(f"gsplat: not run ({why})", flush=True)
            return out
        import gsplat
        import torch
        from gsplat.strategy import DefaultStrategy

        fit = gsplat_fit(
            init,
            ds.train,
            images,
            cfg,
            background=ds.background,
            rasterization=gsplat.rasterization,
            strategy_cls=DefaultStrategy,
            torch_device=torch.device("cuda:0"),
            synchronize=torch.cuda.synchronize,
        )
        out["gsplat"] = _scores(fit["gaussians"], ds, images, refs, device) | {
            "seconds": fit["seconds"],
            "version": getattr(gsplat, "__version__", None),
            "strategy": fit["strategy"],
            "history": fit["history"],
        }
        ours, theirs = out["ours"]["test_psnr"], out["gsplat"]["test_psnr"]
        if ours is not None and theirs is not None:
            out["ours_minus_gsplat_test_db"] = ours - theirs
            out["target_met"] = bool(ours - theirs >= -1.0)
        print(
            f"gsplat {out['gsplat']['version']}: held-out {theirs:.2f} dB, {fit['seconds']:.1f} s; ours - gsplat "
            f"{out.get('ours_minus_gsplat_test_db', math.nan):+.2f} dB",
            flush=True,
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None, help="Warp device of our fit (default: cuda:0 if present, else cpu)")
    ap.add_argument("--preset", default="tiny", help="synthetic dataset preset (default tiny)")
    ap.add_argument("--config", default="3dgs", choices=sorted(FIT_PRESETS), help="fit preset (default 3dgs)")
    ap.add_argument("--iterations", type=int, default=None, help="steps of both fits (default 2000; --quick 30)")
    ap.add_argument("--random-points", type=int, default=None, help="initial cloud (default the config's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-gsplat", action="store_true", help="our fit only")
    ap.add_argument("--quick", action="store_true", help="a few steps from a small cloud: checks that the script works")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args()
    if args.iterations is None:
        args.iterations = 30 if args.quick else 2000
    if args.quick and args.random_points is None:
        args.random_points = 300
    if args.iterations < 1:
        raise SystemExit(f"--iterations must be >= 1, got {args.iterations}")
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    info = run_info(device)
    out = {"benchmark": "fit_gsplat", "info": info, "device": info.get("device"), "quick": bool(args.quick)}
    out.update(run(args, device))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, default=float)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
