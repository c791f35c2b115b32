"""``benchmarks/fit_gsplat.py``: gsplat's training loop beside our fitter, everything but gsplat's CUDA call.

gsplat's ``rasterization`` is CUDA only; here a dense PyTorch splatting function with its signature and outputs takes
its place (every Gaussian evaluated at every pixel, sorted by depth, composited front to back; the 2D covariance by the
EWA Jacobian plus gsplat's 0.3 px² low-pass; degree-0 colour). gsplat's ``DefaultStrategy`` (pure PyTorch) densifies
for real. PyTorch and gsplat are benchmark dependencies, not the package's: without them these tests skip.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")
strategy_mod = pytest.importorskip("gsplat.strategy")

from codgs_warp.cameras import CameraRig  # noqa: E402
from codgs_warp.fitting import FIT_PRESETS, PhotometricLoss, init_gaussians  # noqa: E402
from codgs_warp.gaussians import Gaussians  # noqa: E402
from codgs_warp.rendering import Rasterizer, scene_near_plane  # noqa: E402
from codgs_warp.synth.geometry import look_at_viewmat  # noqa: E402

_HERE = os.path.dirname(os.path.abspath(__file__))
SH_C0 = 0.28209479177387814


def _load_bench():
    spec = importlib.util.spec_from_file_location(
        "fit_gsplat", os.path.join(_HERE, "..", "benchmarks", "fit_gsplat.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


fg = _load_bench()


def dense_rasterization(
    means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane, sh_degree, backgrounds, packed,
    rasterize_mode,
):  # fmt: skip
    """gsplat 1.5's ``rasterization`` outputs (renders [C,H,W,3], alphas [C,H,W,1], info with means2d, radii
    [C,N,2], width, height, n_cameras, gaussian_ids) from a dense, differentiable evaluation."""
    assert not packed and rasterize_mode == "classic" and sh_degree >= 0
    assert colors.shape[1] >= (sh_degree + 1) ** 2 and colors.shape[2] == 3
    C = viewmats.shape[0]
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    pc = torch.einsum("cij,nj->cni", R, means) + t[:, None]
    x, y, z = pc.unbind(-1)
    valid = z > near_plane
    zc = z.clamp_min(near_plane)
    fx, fy, cx, cy = (Ks[:, i, j, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    means2d = torch.stack([fx * x / zc + cx, fy * y / zc + cy], -1)
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, qx, qy, qz = q.unbind(-1)
    Rq = torch.stack(
        [
            torch.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz), 2 * (qx * qz + w * qy)], -1),
            torch.stack([2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - w * qx)], -1),
            torch.stack([2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)], -1),
        ],
        -2,
    )
    M = Rq * scales[:, None, :]
    cov = M @ M.transpose(1, 2)
    zero = torch.zeros_like(zc)
    J = torch.stack(
        [torch.stack([fx / zc, zero, -fx * x / zc**2], -1), torch.stack([zero, fy / zc, -fy * y / zc**2], -1)], -2
    )
    T = J @ R[:, None]
    cov2 = T @ cov[None] @ T.transpose(-1, -2) + 0.3 * torch.eye(2)
    a, b, c = cov2[..., 0, 0], cov2[..., 0, 1], cov2[..., 1, 1]
    det = a * c - b * b
    lam = 0.5 * (a + c) + torch.sqrt((0.25 * (a - c) ** 2 + b * b).clamp_min(0))
    radius = torch.ceil(3 * torch.sqrt(lam)).int() * valid
    radii = torch.stack([radius, radius], -1)
    rgb = (SH_C0 * colors[:, 0] + 0.5).clamp_min(0)
    jj, ii = torch.meshgrid(torch.arange(width) + 0.5, torch.arange(height) + 0.5, indexing="xy")
    px = torch.stack([jj.reshape(-1), ii.reshape(-1)], -1)
    d = px[None, :, None, :] - means2d[:, None]
    dx, dy = d[..., 0], d[..., 1]
    power = -0.5 * ((c / det)[:, None] * dx * dx + (a / det)[:, None] * dy * dy) + (b / det)[:, None] * dx * dy
    alpha = (opacities[None, None] * torch.exp(power)).clamp(max=0.99)
    alpha = alpha * valid[:, None] * (alpha >= 1.0 / 255.0)
    order = torch.argsort(z, dim=1)
    alpha = torch.gather(alpha, 2, order[:, None, :].expand(-1, alpha.shape[1], -1))
    trans = torch.cumprod(1 - alpha, dim=2)
    before = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], -1)
    img = torch.einsum("cpn,cnk->cpk", before * alpha, rgb[order]) + trans[..., -1:] * backgrounds[:, None]
    info = {"means2d": means2d, "radii": radii, "width": width, "height": height, "n_cameras": C, "gaussian_ids": None}
    return img.reshape(C, height, width, 3), (1 - trans[..., -1]).reshape(C, height, width, 1), info


def small_rig(C=3, W=28, H=24) -> CameraRig:
    K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    Vs = [
        look_at_viewmat((2.5 * np.sin(a), 0.3, 2.5 * np.cos(a)), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
        for a in np.linspace(-0.5, 0.5, C)
    ]
    return CameraRig.from_arrays(Ks=np.stack([K] * C), viewmats=np.stack(Vs), width=W, height=H)


def true_scene(n=30, seed=0) -> Gaussians:
    rng = np.random.default_rng(seed)
    sh = np.zeros((n, 1, 3), np.float32)
    sh[:, 0] = (rng.uniform(0.1, 0.9, (n, 3)) - 0.5) / SH_C0
    return Gaussians.from_native(
        means=rng.uniform(-0.4, 0.4, (n, 3)).astype(np.float32),
        quats=np.tile(np.array([1.0, 0, 0, 0], np.float32), (n, 1)),
        log_scales=np.full((n, 3), np.log(0.08), np.float32),
        opacity_logits=np.full(n, 2.0, np.float32),
        sh=sh,
        device="cpu",
    )


def _pictures(g, rig):
    out = Rasterizer("cpu", near=scene_near_plane(g, rig)).render(g, rig, mode="rgb").rgb.numpy()
    return np.clip(out.reshape(len(rig), rig.height, rig.width, 3), 0, 1).astype(np.float32)


def _psnr(a, b) -> float:
    return float(-10 * np.log10(np.mean((np.clip(a, 0, 1) - b) ** 2)))


def test_stand_in_renders_as_our_rasterizer():
    # the stand-in is only a valid stand-in if it draws what ours draws for the same Gaussians (same projection, pixel
    # centres, low-pass, compositing order): > 60 dB apart on a random scene
    rig = small_rig()
    g = true_scene(25, seed=5)
    img, alphas, info = dense_rasterization(
        torch.tensor(g.means_numpy()), torch.tensor(g.quats_numpy()), torch.tensor(g.scales_numpy()),
        torch.tensor(g.opacities_numpy()), torch.tensor(g.sh_numpy()), torch.tensor(rig.viewmats, dtype=torch.float32),
        torch.tensor(rig.Ks, dtype=torch.float32), rig.width, rig.height, 0.01, 0, torch.zeros(len(rig), 3), False,
        "classic",
    )  # fmt: skip
    assert _psnr(img.numpy(), _pictures(g, rig)) > 60.0
    assert info["radii"].shape == (len(rig), g.count, 2) and alphas.shape == (len(rig), rig.height, rig.width, 1)


def test_ssim_is_the_fitting_loss_ssim():
    # the gsplat side's loss is ours: torch_ssim equals PhotometricLoss's SSIM (same window, zero padding) to 1e-5
    rng = np.random.default_rng(1)
    C, H, W = 2, 17, 23
    x = rng.uniform(0, 1, (C, H, W, 3)).astype(np.float32)
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1).astype(np.float32)
    loss = PhotometricLoss(y, W, H, lambda_dssim=0.2, device="cpu")
    import warp as wp

    loss.backward(wp.array(x.reshape(-1, 3), dtype=wp.vec3, device="cpu"))
    _, _, ssim = loss.value()
    assert abs(float(fg.torch_ssim(torch.tensor(x), torch.tensor(y))) - ssim) < 1e-5


def test_zero_iterations_give_back_the_initial_gaussians():
    # the conversion both ways: gsplat keeps log-scales and logits as ours do, quaternions wxyz, SH [N,K,3] split into
    # sh0 and shN; a fit of no step returns the initial model (quaternions normalised) to float precision
    rig = small_rig()
    init = true_scene(12, seed=3)
    cfg = FIT_PRESETS["3dgs"].for_iterations(0)
    out = fg.gsplat_fit(
        init, rig, _pictures(init, rig), cfg, rasterization=dense_rasterization,
        strategy_cls=strategy_mod.DefaultStrategy, torch_device=torch.device("cpu"),
    )  # fmt: skip
    g = out["gaussians"]
    np.testing.assert_allclose(g.means_numpy(), init.means_numpy(), atol=1e-7)
    np.testing.assert_allclose(g.log_scales.numpy(), init.log_scales.numpy(), atol=1e-7)
    np.testing.assert_allclose(g.opacity_logits.numpy(), init.opacity_logits.numpy(), atol=1e-7)
    sh = g.sh_numpy()
    assert sh.shape[1] == (cfg.sh_degree + 1) ** 2
    np.testing.assert_allclose(sh[:, :1], init.sh_numpy()[:, :1], atol=1e-7)
    assert not np.any(sh[:, 1:])


def test_gsplat_loop_fits_and_densifies():
    # the loop of gsplat's trainer with the stand-in rasterizer: from a random cloud the train PSNR (rendered by our
    # rasterizer) rises by > 5 dB in 150 steps, and DefaultStrategy grows and prunes inside the densification window
    rig = small_rig()
    truth = true_scene()
    images = _pictures(truth, rig)
    cfg = FIT_PRESETS["3dgs"].for_iterations(150)
    rng = np.random.default_rng(0)
    init = init_gaussians(rng.uniform(-0.5, 0.5, (60, 3)), None, config=cfg, rng=rng, device="cpu")
    out = fg.gsplat_fit(
        init, rig, images, cfg, rasterization=dense_rasterization, strategy_cls=strategy_mod.DefaultStrategy,
        torch_device=torch.device("cpu"),
    )  # fmt: skip
    before, after = _psnr(_pictures(init, rig), images), _psnr(_pictures(out["gaussians"], rig), images)
    assert after > before + 5.0, (before, after)
    counts = {h["gaussians"] for h in out["history"]}
    assert len(counts) > 1  # the strategy changed the count
    assert out["strategy"]["refine_start_iter"] == cfg.densify_from
    assert out["strategy"]["reset_every"] == cfg.opacity_reset_every
    assert np.all(np.isfinite(out["gaussians"].means_numpy()))
