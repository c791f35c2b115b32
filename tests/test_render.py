"""The tile-binned rasterizer against its NumPy twin (tests/reference_raster.py) and hand-built closed forms.

Images are tiny (48x32, three 16-px tiles by two) so that the float64 twin stays fast.  Tolerances: the kernels run in
float32, the twin in float64; a pixel can only differ beyond rounding where a Gaussian sits exactly on a threshold
(alpha = 1/255, the 1e-4 transmittance stop, a tile-rectangle edge), which changes that pixel by at most
~o exp(-4.5) ~ 0.011 -- hence the "almost everywhere tight, everywhere loose" checks below.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import warp as wp
from reference_raster import (
    TILE,
    composite_pixel_reference,
    composite_point_reference,
    project_reference,
    quat_to_rotation_reference,
    render_reference,
    sh_color_reference,
    tight_rect_reference,
)

from codgs_warp.cameras import CameraRig
from codgs_warp.gaussians import Gaussians
from codgs_warp.kernels import raster as kr
from codgs_warp.kernels import sh as ksh
from codgs_warp.rendering import Rasterizer, render

W, H = 48, 32
F = 40.0


def _K(f=F, w=W, h=H):
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def _look_at(eye, target, up=(0.0, -1.0, 0.0)):
    """world->camera (OpenCV: z forward, y down) for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    V = np.eye(4)
    V[:3, :3] = np.stack([x, y, z])
    V[:3, 3] = -V[:3, :3] @ eye
    return V


def _rig(C, rng=None):
    """C cameras around the origin at 3-4 m; camera 0 sits on the -z axis looking down +z."""
    Vs = []
    for c in range(C):
        if c == 0:
            eye = np.array([0.0, 0.0, -3.5])
        else:
            a = rng.uniform(-0.6, 0.6)
            e = rng.uniform(-0.3, 0.3)
            r = rng.uniform(3.0, 4.0)
            eye = r * np.array([np.sin(a) * np.cos(e), np.sin(e), -np.cos(a) * np.cos(e)])
        Vs.append(_look_at(eye, (0.0, 0.0, 0.0)))
    return CameraRig.from_arrays(Ks=np.stack([_K()] * C), viewmats=np.stack(Vs), width=W, height=H)


def _random_scene(rng, n, device, sh_degree=3):
    means = rng.uniform([-1.2, -0.8, -0.8], [1.2, 0.8, 0.8], (n, 3))
    quats = rng.normal(size=(n, 4))
    scales = np.exp(rng.uniform(np.log(0.01), np.log(0.25), (n, 3)))
    opac = rng.uniform(0.05, 1.0, n)
    sh = rng.normal(0.0, 0.4, (n, (sh_degree + 1) ** 2, 3))
    return Gaussians.from_arrays(means=means, quats=quats, scales=scales, opacities=opac, sh=sh, device=device)


def _ref(g, rig, **kw):
    return render_reference(
        g.means_numpy(),
        g.quats_numpy(),
        g.log_scales.numpy(),
        g.opacity_logits.numpy(),
        g.sh_numpy(),
        rig.Ks,
        rig.viewmats,
        rig.width,
        rig.height,
        **kw,
    )


def _psnr(a, b):
    mse = float(np.mean((np.asarray(a, np.float64) - b) ** 2))
    return 99.0 if mse == 0 else 10 * math.log10(1.0 / mse)


def _assert_close_to_twin(out, ref, what=""):
    rgb_r, depth_r, alpha_r = ref
    if out.rgb is not None:
        assert _psnr(out.rgb, rgb_r) >= 40.0, what
    da = np.abs(out.alpha - alpha_r)
    assert np.mean(da <= 1e-4) >= 0.995 and da.max() <= 0.05, (what, da.max())
    if out.depth is not None:
        hit = alpha_r > 0.01
        dd = np.abs(out.depth - depth_r)[hit]
        assert dd.size == 0 or (np.mean(dd <= 1e-4) >= 0.995 and dd.max() <= 0.5), (what, dd.max() if dd.size else 0)
        assert np.all(out.depth[alpha_r == 0] == 0.0) or np.all(out.alpha[alpha_r == 0] < 0.02)


@pytest.fixture(params=[False, True], ids=["cpu_blocks_off", "cpu_blocks_on"])
def cpu_blocks(request):
    """Toggle ``wp.config.enable_cpu_blocks``.

    Warp resolves the tiled launch's block_dim at launch time (1 on the CPU with the flag off, 256 with it on)
    and builds a separate module variant per block_dim, so flipping the flag between launches in one process
    really runs the other code path (the composite kernel then loops 256 pixel groups of 1 lane, or runs 256
    cooperative CPU lanes).
    """
    old = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = request.param
    yield request.param
    wp.config.enable_cpu_blocks = old


# ---------------------------------------------------------------------------------------------- SH
@pytest.mark.parametrize("K", [1, 4, 9, 16])
def test_sh_kernel_matches_twin(device, rng, K):
    n = 64
    sh = rng.normal(0.0, 0.5, (n, K, 3)).astype(np.float32)
    dirs = rng.normal(size=(n, 3)).astype(np.float32)
    out = wp.zeros(n, dtype=wp.vec3, device=device)
    wp.launch(
        ksh.evaluate_sh_colors,
        dim=n,
        inputs=[wp.array(sh, dtype=wp.vec3, device=device), wp.array(dirs, dtype=wp.vec3, device=device)],
        outputs=[out],
        device=device,
    )
    ref = np.stack([sh_color_reference(sh[i], dirs[i] / np.linalg.norm(dirs[i])) for i in range(n)])
    np.testing.assert_allclose(out.numpy(), ref, atol=2e-5)


def test_sh_sign_conventions(device):
    # pins the INRIA/gsplat signs: basis_1 = -C1 y, basis_2 = +C1 z, basis_3 = -C1 x; +0.5 offset; clamp at 0
    sh = np.zeros((4, 4, 3), np.float32)
    sh[0, 2] = 1.0  # z coefficient, seen along +z
    sh[1, 1] = 1.0  # y coefficient, seen along -y
    sh[2, 3] = 1.0  # x coefficient, seen along +x
    sh[3, 0] = -10.0  # very negative DC clamps to 0
    dirs = np.array([[0, 0, 1], [0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32)
    out = wp.zeros(4, dtype=wp.vec3, device=device)
    wp.launch(
        ksh.evaluate_sh_colors,
        dim=4,
        inputs=[wp.array(sh, dtype=wp.vec3, device=device), wp.array(dirs, dtype=wp.vec3, device=device)],
        outputs=[out],
        device=device,
    )
    c1 = ksh.SH_C1
    np.testing.assert_allclose(out.numpy(), [[0.5 + c1] * 3, [0.5 + c1] * 3, [0.5 - c1] * 3, [0.0] * 3], atol=1e-6)


# ---------------------------------------------------------------------------------------------- projection and binning
@pytest.mark.parametrize("skew", [False, True], ids=["K", "skewed_K"])
def test_projection_kernel_matches_twin(device, rng, skew):
    # with skew: random K[0,1] and K[1,0] up to 0.5 fx (the full K projects, in the kernel as in the twin)
    g = _random_scene(rng, 200, device)
    rig = _rig(2, rng)
    if skew:
        Ks = rig.Ks.copy()
        Ks[:, 0, 1] = rng.uniform(-0.5, 0.5, 2) * F
        Ks[:, 1, 0] = rng.uniform(-0.2, 0.2, 2) * F
        rig = CameraRig.from_arrays(Ks=Ks, viewmats=rig.viewmats, width=W, height=H)
    C, N = 2, g.count
    tiles_x, tiles_y = (W + 15) // 16, (H + 15) // 16
    Ks, Vs = rig.warp_arrays(device)
    splats = wp.zeros(C * N, dtype=kr.vec8, device=device)
    colors = wp.zeros(C * N, dtype=wp.vec3, device=device)
    touched = wp.zeros(C * N, dtype=wp.int64, device=device)
    counts = wp.zeros(3, dtype=wp.int64, device=device)
    wp.launch(
        kr.project_gaussians_rgb,
        dim=C * N,
        inputs=[g.means, g.quats, g.log_scales, g.opacity_logits, g.sh, Ks, Vs, C, W, H, tiles_x, tiles_y, 0.01],
        outputs=[splats, colors, touched, counts],
        device=device,
    )
    # Gaussian-major layout: index n * C + cam
    s = splats.numpy().reshape(N, C, 8).transpose(1, 0, 2)
    col = colors.numpy().reshape(N, C, 3).transpose(1, 0, 2)
    cnt = touched.numpy().reshape(N, C).T
    visible = 0
    for c in range(C):
        ref = project_reference(
            g.means_numpy(),
            g.quats_numpy(),
            g.log_scales.numpy(),
            g.opacity_logits.numpy(),
            g.sh_numpy(),
            rig.Ks[c],
            rig.viewmats[c],
            W,
            H,
            0.01,
        )
        for n, r in enumerate(ref):
            if r is None:
                assert cnt[c, n] == 0
                continue
            x0, x1, y0, y1 = r["rect_tight"]
            assert abs(s[c, n, 7] - r["radius"]) <= 1  # ceil() of a float32 vs float64 value
            if s[c, n, 7] == r["radius"]:
                assert cnt[c, n] == (x1 - x0) * (y1 - y0)
            if cnt[c, n] == 0:  # binned nowhere (all its pixels would get alpha < 1/255)
                continue
            visible += 1
            np.testing.assert_allclose(s[c, n, :2], [r["u"], r["v"]], rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(s[c, n, 2:5], r["conic"], rtol=1e-3, atol=1e-5)
            np.testing.assert_allclose(s[c, n, 5:7], [r["opacity"], r["z"]], rtol=1e-5)
            np.testing.assert_allclose(col[c, n], r["color"], atol=2e-5)
    assert visible > 100  # the scene is mostly in view: the comparison covers real splats


def test_binning_sorted_by_tile_then_depth(device, rng):
    # pins emit + pad + radix sort + tile ranges, given the projected splats: every (camera tile, splat) pair of
    # the splats' tile rectangles, in (tile, float32 depth, index) order, and each tile's [start, end) range
    g = _random_scene(rng, 150, device)
    rig = _rig(2, rng)
    ras = Rasterizer(device)
    ras.render(g, rig, mode="depth")
    used = ras.intersection_count()
    buf = ras.buffers
    keys = buf.keys.numpy()[:used]
    vals = buf.values.numpy()[:used]
    M = 2 * g.count
    splats = buf.splats.numpy()[:M]
    touched = buf.tiles_touched.numpy()[:M]
    T = ((W + 15) // 16) * ((H + 15) // 16)
    expect = []
    for i in range(M):
        if touched[i] == 0:
            continue
        u, v, A, B, Cc, o, z, r = (float(x) for x in splats[i])
        det = A * Cc - B * B
        x0, x1, y0, y1 = tight_rect_reference(u, v, r, Cc / det, A / det, o, 3, 2)
        assert touched[i] == (x1 - x0) * (y1 - y0)
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                expect.append(((i % 2) * T + ty * 3 + tx, np.float32(z), i))  # splat i = n * C + cam
    assert len(expect) > 100
    expect.sort(key=lambda e: (e[0], e[1], e[2]))
    assert used == len(expect)
    np.testing.assert_array_equal(keys >> 32, [e[0] for e in expect])
    np.testing.assert_array_equal(vals, [e[2] for e in expect])
    starts, ends = buf.tile_start.numpy()[: 2 * T], buf.tile_end.numpy()[: 2 * T]
    tiles = keys >> 32
    for t in range(2 * T):
        sel = np.flatnonzero(tiles == t)
        if sel.size:
            assert (starts[t], ends[t]) == (sel[0], sel[-1] + 1)
        else:
            assert starts[t] == ends[t]


# ---------------------------------------------------------------------------------------------- full renders vs twin
def test_random_scene_matches_twin(device, rng, cpu_blocks):
    g = _random_scene(rng, 300, device)
    rig = _rig(3, rng)
    out = render(g, rig, mode="rgb+depth", device=device)
    ref = _ref(g, rig)
    assert out.rgb.shape == (3, H, W, 3) and out.depth.shape == (3, H, W) and out.alpha.shape == (3, H, W)
    assert ref[2].mean() > 0.2  # the scene covers a good part of the images
    _assert_close_to_twin(out, ref)


def test_scalar_pixel_twin_agrees_with_vectorised_twin(rng):
    # the vectorised twin is the scalar per-pixel loop, element-wise: check a few pixels
    g = _random_scene(rng, 80, "cpu")
    rig = _rig(1, rng)
    rgb, depth, alpha = _ref(g, rig, background=(0.1, 0.2, 0.3))
    splats = project_reference(
        g.means_numpy(),
        g.quats_numpy(),
        g.log_scales.numpy(),
        g.opacity_logits.numpy(),
        g.sh_numpy(),
        rig.Ks[0],
        rig.viewmats[0],
        W,
        H,
        0.01,
    )
    for i, j in [(0, 0), (16, 24), (31, 47), (10, 15), (10, 16), (20, 33)]:
        c, d, a = composite_pixel_reference(splats, i, j, background=(0.1, 0.2, 0.3))
        np.testing.assert_allclose(c, rgb[0, i, j], atol=1e-12)
        assert abs(d - depth[0, i, j]) < 1e-12 and abs(a - alpha[0, i, j]) < 1e-12


@pytest.mark.parametrize("mode", ["depth", "rgb"])
def test_modes_agree_with_full_render(device, rng, mode):
    g = _random_scene(rng, 200, device, sh_degree=1)
    rig = _rig(2, rng)
    full = render(g, rig, mode="rgb+depth", device=device, background=(0.2, 0.3, 0.4))
    part = render(g, rig, mode=mode, device=device, background=(0.2, 0.3, 0.4))
    np.testing.assert_array_equal(part.alpha, full.alpha)
    if mode == "depth":
        assert part.rgb is None
        np.testing.assert_array_equal(part.depth, full.depth)
    else:
        assert part.depth is None
        np.testing.assert_array_equal(part.rgb, full.rgb)
    _assert_close_to_twin(full, _ref(g, rig, background=(0.2, 0.3, 0.4)))


def test_depth_id_mode_matches_twin(device, rng, cpu_blocks):
    # the id of the largest-weight Gaussian: equal to the twin's wherever the two largest weights differ by more than
    # float32 rounding (ties within 1e-5 may go either way); depth and alpha are those of "depth" mode
    g = _random_scene(rng, 250, device, sh_degree=0)
    rig = _rig(3, rng)
    out = render(g, rig, mode="depth+id", device=device)
    plain = render(g, rig, mode="depth", device=device)
    np.testing.assert_array_equal(out.depth, plain.depth)
    np.testing.assert_array_equal(out.alpha, plain.alpha)
    assert out.rgb is None and out.gaussian_id.dtype == np.int32 and out.gaussian_id.shape == (3, H, W)
    _, _, alpha_r, ids_r, best_r = _ref(g, rig, return_id=True)
    agree = out.gaussian_id == ids_r
    assert np.mean(agree) >= 0.995, np.mean(agree)
    assert np.all(out.gaussian_id[alpha_r == 0] == -1)
    assert (out.gaussian_id >= -1).all() and (out.gaussian_id < g.count).all()
    # where they disagree, the kernel's choice carries (almost) the twin's largest weight
    for c, i, j in zip(*np.nonzero(~agree)):
        k = int(out.gaussian_id[c, i, j])
        assert k >= 0 and best_r[c, i, j] > 0


def test_depth_id_of_two_overlapping_gaussians(device):
    # hand-built: a small opaque Gaussian in front of a large one; its pixels are its own, the rest the large one's
    g = Gaussians.from_arrays(
        means=[[0.0, 0.0, 0.0], [0.0, 0.0, -0.5]],
        quats=[[1, 0, 0, 0]] * 2,
        scales=[[1.0, 1.0, 0.01], [0.05, 0.05, 0.01]],
        opacities=[0.9, 0.95],
        sh=np.full((2, 1, 3), 0.5),
        device=device,
    )
    rig = _rig(1)
    out = render(g, rig, mode="depth+id", device=device)
    ids = out.gaussian_id[0]
    assert ids[H // 2, W // 2] == 1  # the small front Gaussian at the image centre
    assert ids[2, 2] == 0 and ids[H - 3, W - 3] == 0  # the large one elsewhere


def test_many_cameras_at_once_equal_one_at_a_time(device, rng):
    g = _random_scene(rng, 200, device)
    rig = _rig(4, rng)
    ras = Rasterizer(device)
    allc = ras.render(g, rig, mode="rgb+depth")
    rgb_all, d_all, a_all = allc.rgb.numpy(), allc.depth.numpy(), allc.alpha.numpy()
    for c in range(4):
        one = render(g, rig.subset([c]), device=device)
        np.testing.assert_allclose(one.rgb[0], rgb_all[c], atol=1e-6)
        np.testing.assert_allclose(one.depth[0], d_all[c], atol=1e-6)
        np.testing.assert_allclose(one.alpha[0], a_all[c], atol=1e-6)


# ---------------------------------------------------------------------------------------------- hand-built cases
def _one(mean, scale, opacity, color=(0.2, 0.6, 0.9), quat=(1.0, 0.0, 0.0, 0.0), device="cpu"):
    return Gaussians.from_arrays(
        means=[mean], quats=[quat], scales=[scale], opacities=[opacity], colors=[color], device=device
    )


def _identity_rig():
    return CameraRig.from_arrays(Ks=_K(), viewmats=np.eye(4), width=W, height=H)


def test_one_gaussian_closed_form(device, cpu_blocks):
    # pins the pixel-centre convention (j+0.5, i+0.5), the 0.3 px^2 low-pass, the sigmoid opacity, alpha =
    # o exp(-r^2/2s^2), the 1/255 cut, the 3-sigma radius and its tile rectangle, depth = z of the centre.
    # Tolerance: float32 rounding, 1e-5 absolute.
    z, s, o, col = 3.0, 0.1, 0.8, np.array([0.2, 0.6, 0.9])
    out = render(_one((0.0, 0.0, z), (s, s, s), o, col, device=device), _identity_rig(), device=device)
    var = (F * s / z) ** 2 + 0.3
    r = math.ceil(3 * math.sqrt(var))
    u, v = W / 2, H / 2
    ii, jj = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    a = np.minimum(0.99, o * np.exp(-0.5 * ((jj + 0.5 - u) ** 2 + (ii + 0.5 - v) ** 2) / var))
    a[a < 1 / 255] = 0.0
    tx, ty = jj // TILE, ii // TILE
    in_rect = (
        (tx >= math.floor((u - r) / TILE))
        & (tx <= math.floor((u + r) / TILE))
        & (ty >= math.floor((v - r) / TILE))
        & (ty <= math.floor((v + r) / TILE))
    )
    a[~in_rect] = 0.0
    np.testing.assert_allclose(out.alpha[0], a, atol=1e-5)
    np.testing.assert_allclose(out.rgb[0], a[..., None] * col, atol=1e-5)
    np.testing.assert_allclose(out.depth[0], np.where(a > 0, z, 0.0), atol=1e-5)
    assert out.alpha[0, 15, 23] > 0.7  # the peak pixel (centre at (24, 16) lies on a pixel corner)


def test_gaussian_larger_than_image(device):
    # pins tile rectangles clipped to the image (every tile gets the Gaussian) and the closed form far from
    # the mean; tolerance 1e-5
    z, s, o = 2.0, 5.0, 0.5
    out = render(_one((0.0, 0.0, z), (s, s, s), o, device=device), _identity_rig(), device=device)
    var = (F * s / z) ** 2 + 0.3
    ii, jj = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    a = o * np.exp(-0.5 * ((jj + 0.5 - W / 2) ** 2 + (ii + 0.5 - H / 2) ** 2) / var)
    np.testing.assert_allclose(out.alpha[0], a, atol=1e-5)
    np.testing.assert_allclose(out.depth[0], z, atol=1e-5)


def test_behind_camera_and_near_plane(device):
    # pins the near-plane cull on the centre's depth: a Gaussian behind the camera or with its centre in
    # front of the camera but nearer than `near` renders nothing, however large; one just past `near`, far
    # off axis (the EWA clamp engages: x/z = 2.5 > 1.3 tan(fov/2) = 0.78) renders finite values that match
    # the twin (tolerance as in the random-scene test).
    rig = _identity_rig()
    for mean in [(0.0, 0.0, -2.0), (0.0, 0.0, 0.005), (0.3, 0.2, 0.0)]:
        ras = Rasterizer(device)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = ras.render(_one(mean, (0.5, 0.5, 0.5), 0.99, device=device), rig)
        assert np.all(out.alpha.numpy() == 0) and np.all(out.depth.numpy() == 0) and np.all(out.rgb.numpy() == 0), mean
        # the one Gaussian in front of the camera but before the near plane is counted, and the render says so
        near_lost = mean[2] == 0.005
        assert ras.near_culled() == int(near_lost)
        assert len([w for w in caught if "near plane" in str(w.message)]) == int(near_lost), mean
    g = Gaussians.from_arrays(
        means=[(0.05, 0.0, 0.02), (0.0, 0.01, 0.011), (0.0, 0.0, 2.0)],
        quats=[(1, 0, 0, 0)] * 3,
        scales=[(0.1, 0.1, 0.1), (0.02, 0.05, 0.01), (0.3, 0.3, 0.3)],
        opacities=[0.7, 0.6, 0.9],
        colors=[(1, 0, 0), (0, 1, 0), (0, 0, 1)],
        device=device,
    )
    out = render(g, rig, device=device)
    assert np.all(np.isfinite(out.rgb)) and np.all(np.isfinite(out.depth)) and out.alpha.max() > 0.5
    _assert_close_to_twin(out, _ref(g, rig))


def test_zero_gaussians(device):
    # pins the empty scene: background everywhere, alpha 0, depth 0, no launch on empty arrays
    g = Gaussians.from_arrays(
        means=np.zeros((0, 3)),
        quats=np.zeros((0, 4)),
        scales=np.zeros((0, 3)),
        opacities=np.zeros(0),
        colors=np.zeros((0, 3)),
        device=device,
    )
    out = render(g, _rig(2, np.random.default_rng(0)), device=device, background=(0.25, 0.5, 1.0))
    assert np.all(out.alpha == 0) and np.all(out.depth == 0)
    np.testing.assert_array_equal(out.rgb, np.broadcast_to(np.float32([0.25, 0.5, 1.0]), out.rgb.shape))


def test_zero_scale_axis(device, rng):
    # pins flat Gaussians (scale 0 on one axis -> log-scale floor, rank-2 covariance) seen face-on, obliquely
    # and edge-on: finite, positive-definite after the low-pass, equal to the twin (random-scene tolerances)
    quats = [(1, 0, 0, 0), (np.cos(0.5), np.sin(0.5), 0, 0), (np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0)]
    g = Gaussians.from_arrays(
        means=[(-0.5, 0.0, 3.0), (0.0, 0.1, 3.0), (0.5, -0.1, 3.0)],
        quats=quats,
        scales=[(0.2, 0.1, 0.0)] * 3,
        opacities=[0.9] * 3,
        colors=[(1, 0, 0), (0, 1, 0), (0, 0, 1)],
        device=device,
    )
    rig = _identity_rig()
    out = render(g, rig, device=device)
    assert np.all(np.isfinite(out.rgb)) and out.alpha.max() > 0.5
    _assert_close_to_twin(out, _ref(g, rig))
    # edge-on: the third Gaussian's zero axis (rotated onto camera x) leaves only the 0.3 px^2 low-pass across:
    # a vertical line at u = 24 + 40*0.5/3 = 30.67 px, v = 16 - 40*0.1/3 = 14.67 px, 1.33 px tall sigma
    assert out.alpha[0, 14, 30] > 0.5 and out.alpha[0, 14, 33] < 1e-3 and out.alpha[0, 12, 30] > 0.2


def test_unnormalised_quaternions(device, rng):
    # pins normalisation inside the kernel: quats scaled by arbitrary factors render as the unit ones (1e-6)
    g = _random_scene(rng, 100, device, sh_degree=0)
    q = g.quats_numpy()
    f = rng.uniform(0.2, 5.0, (g.count, 1)).astype(np.float32)
    g2 = Gaussians.from_native(
        means=g.means_numpy(),
        quats=q * f,
        log_scales=g.log_scales.numpy(),
        opacity_logits=g.opacity_logits.numpy(),
        sh=g.sh_numpy(),
        device=device,
    )
    rig = _rig(2, rng)
    a, b = render(g, rig, device=device), render(g2, rig, device=device)
    np.testing.assert_allclose(b.rgb, a.rgb, atol=1e-5)
    np.testing.assert_allclose(b.alpha, a.alpha, atol=1e-5)


# ---------------------------------------------------------------------------------------------- capacity and buffers
def test_overflow_grows_and_rerenders(device, rng):
    # pins the overflow protocol: a capacity too small is detected from the device-side total, grown, and the
    # render redone; with check_overflow=False the caller sees overflowed() and can reserve()
    g = _random_scene(rng, 300, device)
    rig = _rig(3, rng)
    ref = render(g, rig, device=device)
    ras = Rasterizer(device, initial_capacity=1024)
    out = ras.render(g, rig)
    assert ras.regrows == 1 and ras.intersection_count() > 1024 and ras.capacity >= ras.intersection_count()
    np.testing.assert_array_equal(out.alpha.numpy(), ref.alpha)
    lazy = Rasterizer(device, check_overflow=False, initial_capacity=1024)
    lazy.render(g, rig)
    assert lazy.overflowed()
    lazy.reserve(lazy.intersection_count())
    out2 = lazy.render(g, rig)
    assert not lazy.overflowed()
    np.testing.assert_array_equal(out2.rgb.numpy().reshape(ref.rgb.shape), ref.rgb)
    # a much smaller scene afterwards: the sorted capacity shrinks (not below the reserve) and stays correct
    big = ras.capacity
    small = Gaussians.from_arrays(
        means=g.means_numpy()[:20],
        quats=g.quats_numpy()[:20],
        scales=g.scales_numpy()[:20],
        opacities=g.opacities_numpy()[:20],
        sh=g.sh_numpy()[:20],
        device=device,
    )
    ras.render(small, rig)
    assert ras.capacity < big
    _assert_close_to_twin(render(small, rig, device=device), _ref(small, rig))
    np.testing.assert_array_equal(ras.render(small, rig).alpha.numpy(), render(small, rig, device=device).alpha)


def test_buffers_reused_across_calls(device, rng):
    g = _random_scene(rng, 100, device)
    rig = _rig(2, rng)
    ras = Rasterizer(device)
    a = ras.render(g, rig)
    first = (a.rgb.ptr, a.depth.ptr, a.alpha.ptr, ras.buffers.keys.ptr)
    b = ras.render(g, rig)
    assert (b.rgb.ptr, b.depth.ptr, b.alpha.ptr, ras.buffers.keys.ptr) == first


def test_bad_input_raises(device, rng):
    g = _random_scene(rng, 10, device)
    rig = _rig(1, rng)
    with pytest.raises(ValueError, match="mode"):
        render(g, rig, mode="normals", device=device)
    with pytest.raises(ValueError, match="near"):
        render(g, rig, near=0.0, device=device)
    with pytest.raises(ValueError, match="near"):
        render(g, rig, near="far", device=device)
    with pytest.raises(ValueError, match="background"):
        render(g, rig, background=(1, 2), device=device)
    with pytest.raises(ValueError, match="background"):
        render(g, rig, background="black", device=device)
    if device != "cpu" and "cpu" in [
        d.alias for d in wp.get_devices()
    ]:  # Gaussians on another device than the rasterizer's
        with pytest.raises(ValueError, match="live on"):
            Rasterizer("cpu").render(g, rig)
    with pytest.raises(TypeError, match="cameras"):
        render(g, "cam", device=device)
    with pytest.raises(TypeError, match="gaussians"):
        render(np.zeros((3, 3)), rig, device=device)
    with pytest.raises(TypeError, match="gaussians"):
        Rasterizer(device).render(np.zeros((3, 3)), rig)


def test_graph_capture_replays_the_render(device, rng):
    # pins the no-host-read property: with check_overflow=False and camera arrays given, a whole render is
    # captured into a graph (CPU APIC or CUDA graph) and replaying it reproduces the eager render exactly
    dev = wp.get_device(device)
    if dev.is_cuda and not dev.is_mempool_enabled:
        pytest.skip("CUDA graph capture of the scan/sort temporaries needs the stream-ordered memory pool")
    g = _random_scene(rng, 200, device)
    rig = _rig(3, rng)
    ref = render(g, rig, device=device)
    ras = Rasterizer(device, check_overflow=False)
    ras.reserve(100_000)
    cams = rig.warp_arrays(device)
    first = ras.render(g, rig, camera_arrays=cams)  # allocate, load the kernels
    first.alpha.zero_()  # the rasterizer's own output buffer, which the captured render writes again
    with wp.ScopedCapture(device=device) as cap:
        bufs = ras.render(g, rig, camera_arrays=cams)
    bufs.alpha.zero_()
    wp.capture_launch(cap.graph)
    assert not ras.overflowed()
    np.testing.assert_array_equal(bufs.alpha.numpy(), ref.alpha)
    np.testing.assert_array_equal(bufs.depth.numpy(), ref.depth)
    np.testing.assert_array_equal(bufs.rgb.numpy().reshape(ref.rgb.shape), ref.rgb)


def test_stage_timing(device, rng):
    g = _random_scene(rng, 50, device)
    ras = Rasterizer(device, timing=True)
    ras.render(g, _rig(2, rng), mode="depth")
    assert set(ras.stage_ms) == {"project", "scan", "emit", "sort", "ranges", "composite", "readback"}
    assert all(v >= 0 for v in ras.stage_ms.values())


def test_render_cli_writes_pngs(tmp_path):
    import cv2

    from codgs_warp.cli import main

    rc = main(
        [
            "render",
            "--out",
            str(tmp_path),
            "--device",
            "cpu",
            "--cameras",
            "2",
            "--width",
            "64",
            "--height",
            "40",
            "--gaussians",
            "1500",
        ]
    )
    assert rc == 0
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["cam00_depth.png", "cam00_rgb.png", "cam01_depth.png", "cam01_rgb.png"]
    im = cv2.imread(str(tmp_path / "cam00_rgb.png"))
    assert im.shape == (40, 64, 3) and im.std() > 10  # the scene is in view and textured
    assert main(["render", "--out", str(tmp_path), "--device", "cpu", "--gaussians", "5"]) == 2  # one-line error


def test_tight_binning_keeps_every_pixel(device, rng):
    # pins splat_tile_rect: binning to the bounding box of the alpha >= 1/255 ellipse (instead of the 3-sigma
    # square) changes no pixel.  Single elongated, tilted, faint-to-opaque Gaussians (opacity 0.003 is below
    # 1/255 everywhere and is binned nowhere) against the twin's 3-sigma rule; tolerance 1e-5 everywhere.
    rig = _identity_rig()
    ras = Rasterizer(device)
    for k in range(16):
        o = [0.003, 0.01, 0.05, 0.3, 0.9, 1.0][k % 6]
        ang = rng.uniform(0, np.pi)
        g = Gaussians.from_arrays(
            means=[(rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), rng.uniform(2.0, 4.0))],
            quats=[(np.cos(ang / 2), 0.0, 0.0, np.sin(ang / 2))],
            scales=[(rng.uniform(0.1, 0.5), rng.uniform(0.005, 0.03), 0.01)],
            opacities=[o],
            colors=[(1.0, 1.0, 1.0)],
            device=device,
        )
        out = ras.render(g, rig, mode="depth")
        _, _, alpha_r = _ref(g, rig)
        np.testing.assert_allclose(out.alpha.numpy(), alpha_r, atol=1e-5, err_msg=f"opacity {o}")
        if o < 1 / 255:
            assert ras.intersection_count() == 0


def test_sample_depth_at_pixel_centres_equals_render(device, rng):
    # pins sample_depth against render: at (j + 0.5, i + 0.5) a point gets its pixel's depth and alpha (1e-6)
    g = _random_scene(rng, 200, device)
    rig = _rig(3, rng)
    full = render(g, rig, mode="depth", device=device)
    cam = rng.integers(0, 3, 400)
    ii, jj = rng.integers(0, H, 400), rng.integers(0, W, 400)
    ras = Rasterizer(device)
    out = ras.sample_depth(g, rig, np.stack([jj + 0.5, ii + 0.5], 1), cam)
    np.testing.assert_allclose(out.depth.numpy(), full.depth[cam, ii, jj], atol=1e-6)
    np.testing.assert_allclose(out.alpha.numpy(), full.alpha[cam, ii, jj], atol=1e-6)


def test_sample_depth_subpixel_matches_twin(device, rng):
    # pins compositing at arbitrary continuous points (quarter-pel MV sources) against the scalar twin
    # (random-scene tolerances: 1e-4 almost everywhere); points outside the image give 0
    g = _random_scene(rng, 200, device)
    rig = _rig(2, rng)
    P = 300
    pts = np.stack([rng.uniform(0, W, P), rng.uniform(0, H, P)], 1).astype(np.float32)
    pts[:5] = [(-0.25, 3.0), (W, 5.0), (10.0, H + 0.1), (5.0, -1.0), (1e9, 1e9)]
    cam = rng.integers(0, 2, P)
    ras = Rasterizer(device)
    out = ras.sample_depth(g, rig, pts, cam)
    depth, alpha = out.depth.numpy(), out.alpha.numpy()
    assert np.all(depth[:5] == 0) and np.all(alpha[:5] == 0)
    projected = [
        project_reference(
            g.means_numpy(),
            g.quats_numpy(),
            g.log_scales.numpy(),
            g.opacity_logits.numpy(),
            g.sh_numpy(),
            rig.Ks[c],
            rig.viewmats[c],
            W,
            H,
            0.01,
            with_color=False,
        )
        for c in range(2)
    ]
    ref = np.array(
        [composite_point_reference(projected[cam[k]], float(pts[k, 0]), float(pts[k, 1]))[1:] for k in range(5, P)]
    )
    da, dd = np.abs(alpha[5:] - ref[:, 1]), np.abs(depth[5:] - ref[:, 0])[ref[:, 1] > 0.01]
    assert np.mean(da <= 1e-4) >= 0.99 and da.max() <= 0.05
    assert np.mean(dd <= 1e-4) >= 0.99 and dd.max() <= 0.5
    assert ref[:, 1].mean() > 0.2
    with pytest.raises(ValueError, match="camera_index"):
        ras.sample_depth(g, rig, pts, np.full(P, 2))
    with pytest.raises(ValueError, match="points"):
        ras.sample_depth(g, rig, pts[:, :1], cam)
    with pytest.raises(TypeError, match="camera_index"):
        ras.sample_depth(g, rig, pts, np.zeros(P, np.float32))
    with pytest.raises(TypeError, match="points"):
        ras.sample_depth(g, rig, wp.zeros(P, dtype=wp.vec3, device=device), cam)
    with pytest.raises(TypeError, match="camera_index"):
        ras.sample_depth(g, rig, pts, wp.zeros(P, dtype=wp.int64, device=device))


def test_render_output_owns_its_arrays(device, rng):
    # pins the numpy front end's copies: a later render (same default rasterizer, same shapes) leaves the
    # arrays of an earlier one untouched (exact)
    rig = _rig(2, rng)
    first = render(_random_scene(rng, 100, device), rig, device=device)
    kept = (first.rgb.copy(), first.depth.copy(), first.alpha.copy())
    render(_random_scene(rng, 100, device), rig, device=device)
    for a, b in zip((first.rgb, first.depth, first.alpha), kept):
        np.testing.assert_array_equal(a, b)


@wp.kernel
def _quat_to_rotation_kernel(q: wp.array(dtype=wp.vec4), out: wp.array(dtype=wp.mat33)):
    i = wp.tid()
    out[i] = kr.quat_to_rotation(q[i])


def test_quat_to_rotation_matches_twin(device, rng):
    # kr.quat_to_rotation against quat_to_rotation_reference on unnormalised random quaternions, plus the zero
    # quaternion (pins: identity); float32 rounding, 1e-6
    q = rng.normal(size=(64, 4)) * rng.uniform(0.1, 10.0, (64, 1))
    q[0] = 0.0
    out = wp.zeros(64, dtype=wp.mat33, device=device)
    wp.launch(
        _quat_to_rotation_kernel,
        dim=64,
        inputs=[wp.array(q.astype(np.float32), dtype=wp.vec4, device=device)],
        outputs=[out],
        device=device,
    )
    ref = np.stack([quat_to_rotation_reference(qi) for qi in q.astype(np.float32)])
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-6)
    np.testing.assert_array_equal(out.numpy()[0], np.eye(3))


@pytest.mark.parametrize("points_per_camera", [0, 1, 7, 60])
def test_sample_depth_tiles_only_is_bit_identical(device, rng, points_per_camera):
    # tiles_only bins the splats into the tiles that hold a point only: at fresh random points (and at pixel centres)
    # of a random scene the depth and alpha are the whole bin's bit for bit, and the intersections sorted are at most
    # the whole bin's (none where no point lies in a camera)
    g = _random_scene(rng, 300, device)
    rig = _rig(3, rng)
    n = max(3 * points_per_camera, 3)
    cam = rng.integers(-1, 3, n) if points_per_camera else np.full(n, -1)  # -1: a point of no camera (depth 0)
    pts = np.stack([rng.uniform(-2.0, W + 2.0, n), rng.uniform(-2.0, H + 2.0, n)], 1)
    pts[: n // 2] = np.floor(pts[: n // 2]) + 0.5
    pts = wp.array(pts.astype(np.float32), dtype=wp.vec2, device=device)
    cam = wp.array(cam.astype(np.int32), dtype=wp.int32, device=device)  # as arrays: camera -1 allowed
    whole, masked = Rasterizer(device), Rasterizer(device)
    a = whole.sample_depth(g, rig, pts, cam)
    b = masked.sample_depth(g, rig, pts, cam, tiles_only=True)
    np.testing.assert_array_equal(b.depth.numpy(), a.depth.numpy())
    np.testing.assert_array_equal(b.alpha.numpy(), a.alpha.numpy())
    assert masked.intersection_count() <= whole.intersection_count()
    if not points_per_camera:  # no point in any camera: nothing is binned
        assert masked.intersection_count() == 0


def test_sample_depth_with_no_points(device, rng):
    # an empty frame's probe: zero points on a fresh rasterizer (and after a call with points) give empty depth and
    # alpha arrays, whole bin or tiles only, and bin nothing with tiles_only (exact)
    g = _random_scene(rng, 50, device)
    rig = _rig(2, rng)
    none_pts, none_cam = np.zeros((0, 2), np.float32), np.zeros(0, np.int32)
    for tiles_only in (False, True):
        ras = Rasterizer(device)
        out = ras.sample_depth(g, rig, none_pts, none_cam, tiles_only=tiles_only)
        assert out.depth.shape == (0,) and out.alpha.shape == (0,)
        if tiles_only:
            assert ras.intersection_count() == 0
        ras.sample_depth(g, rig, np.full((4, 2), 8.5, np.float32), np.zeros(4, np.int32), tiles_only=tiles_only)
        assert ras.sample_depth(g, rig, none_pts, none_cam, tiles_only=tiles_only).depth.shape == (0,)


def test_tile_mask_kernels_match_their_twin(device, rng):
    # mark_point_tiles marks exactly the tiles of the valid points (the twin: the same tile arithmetic in NumPy);
    # mask_tiles_touched cuts each splat's count to the marked tiles of its rectangle, so the masked emission gives
    # every marked tile the whole bin's entries in the whole bin's order (the twin: the whole bin filtered to them)
    g = _random_scene(rng, 200, device)
    rig = _rig(3, rng)
    C, n = 3, 40
    cam = rng.integers(-1, 3, n)
    pts = np.stack([rng.uniform(-2.0, W + 2.0, n), rng.uniform(-2.0, H + 2.0, n)], 1).astype(np.float32)
    tx_n, ty_n = (W + TILE - 1) // TILE, (H + TILE - 1) // TILE
    T = tx_n * ty_n
    want = np.zeros(C * T, np.int32)
    for (u, v), c in zip(pts, cam):
        if 0 <= c < C and 0 <= u < W and 0 <= v < H:
            want[c * T + (int(v) // TILE) * tx_n + min(int(u) // TILE, tx_n - 1)] = 1
    mask = wp.zeros(C * T, dtype=wp.int32, device=device)
    pts = wp.array(pts, dtype=wp.vec2, device=device)
    cam = wp.array(cam.astype(np.int32), dtype=wp.int32, device=device)
    wp.launch(kr.mark_point_tiles, dim=n, inputs=[pts, cam, C, W, H, tx_n, T, mask], device=device)
    np.testing.assert_array_equal(mask.numpy(), want)
    whole, masked = Rasterizer(device), Rasterizer(device)
    whole.sample_depth(g, rig, pts, cam)
    masked.sample_depth(g, rig, pts, cam, tiles_only=True)
    full, cut = _bins(whole, C * T), _bins(masked, C * T)
    for t in range(C * T):
        assert cut[t] == (full[t] if want[t] else []), t


def _bins(ras, tiles):
    """Each camera tile's sorted splat indices after the rasterizer's last bin (its SplatBuffers)."""
    b = ras.buffers
    start, end, values = b.tile_start.numpy()[:tiles], b.tile_end.numpy()[:tiles], b.values.numpy()
    return [values[start[t] : end[t]].tolist() for t in range(tiles)]
