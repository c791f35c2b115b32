"""The motion-vector refinement on the decoded pictures (kernels/mv_refine.py, UpdateConfig.mv_refine).

The tile kernel against its NumPy twin (below) on fresh random pictures and fields, then hand-built cases, each
naming what it pins and its tolerance: static content stays bit for bit, uncovered pixels and cameras without
pictures are copied through, a block over an edge gives its tiles the neighbour's vector, Lucas-Kanade finds a
sub-pixel shift, and the update reads the pictures through the stream's path.
"""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from codgs_warp.config import UpdateConfig
from codgs_warp.kernels import mv_refine as km
from codgs_warp.motion import MotionUpdater
from codgs_warp.update_strategies import stages_read_pictures

TILE = km.TILE


# ---------------------------------------------------------------------------------------------------------- twin
def _bilinear(lum, x, y):
    """float64 bilinear read of [H, W] at continuous pixels, edges clamped as the kernel's lum_at."""
    H, W = lum.shape
    fx = np.clip(x - 0.5, 0.0, W - 1.001)
    fy = np.clip(y - 0.5, 0.0, H - 1.001)
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    ax, ay = fx - x0, fy - y0
    top = lum[y0, x0] * (1 - ax) + lum[y0, x0 + 1] * ax
    bot = lum[y0 + 1, x0] * (1 - ax) + lum[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bot * ay


def _window(cx, cy, n, H, W):
    k = np.arange(n) + 0.5 - 0.5 * n
    x, y = np.meshgrid(cx + k, cy + k)
    x, y = x.ravel(), y.ravel()
    inside = (x > 0) & (y > 0) & (x < W) & (y < H)
    return x[inside], y[inside]


def _sad(cur, prev, cx, cy, n, v):
    x, y = _window(cx, cy, n, *cur.shape)
    if x.size == 0:
        return 1e9
    return float(np.mean(np.abs(_bilinear(cur, x, y) - _bilinear(prev, x + v[0], y + v[1]))))


def _lk_step(cur, prev, cx, cy, n, v):
    x, y = _window(cx, cy, n, *cur.shape)
    sx, sy = x + v[0], y + v[1]
    r = _bilinear(prev, sx, sy) - _bilinear(cur, x, y)
    gx = 0.5 * (_bilinear(prev, sx + 1, sy) - _bilinear(prev, sx - 1, sy))
    gy = 0.5 * (_bilinear(prev, sx, sy + 1) - _bilinear(prev, sx, sy - 1))
    a, b, d = gx @ gx + 1e-4, gx @ gy, gy @ gy + 1e-4
    ex, ey = gx @ r, gy @ r
    lam = 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)
    if lam <= 1e-3 / 64.0 * n * n:
        return np.zeros(2)
    det = a * d - b * b
    return np.array([-(d * ex - b * ey) / det, -(a * ey - b * ex) / det])


def refine_twin(pixel_mv, covered, cur, prev, camera_ok, iterations, select_window, window):
    """NumPy twin of refine_tile_motion: [C, H, W, 2] refined field."""
    C, H, W = covered.shape
    out = pixel_mv.astype(np.float64).copy()
    for c in range(C):
        if not camera_ok[c]:
            continue
        for y0 in range(0, H, TILE):
            for x0 in range(0, W, TILE):
                if not covered[c, y0, x0]:
                    continue
                cx, cy = x0 + 0.5 * TILE, y0 + 0.5 * TILE
                v = pixel_mv[c, y0, x0].astype(np.float64)
                bar = _sad(cur[c], prev[c], cx, cy, select_window, v) * (1 - 0.05) - 1 / 255
                for j in range(5):
                    for i in range(5):
                        px, py = x0 + (i - 2) * TILE, y0 + (j - 2) * TILE
                        if (i, j) == (2, 2) or not (0 <= px < W and 0 <= py < H) or not covered[c, py, px]:
                            continue
                        cand = pixel_mv[c, py, px].astype(np.float64)
                        cost = _sad(cur[c], prev[c], cx, cy, select_window, cand)
                        if cost < bar:
                            bar, v = cost, cand
                if iterations > 0 and (v[0] != 0 or v[1] != 0):
                    w = v.copy()
                    for _ in range(iterations):
                        w = w + _lk_step(cur[c], prev[c], cx, cy, window, w)
                    if np.linalg.norm(w - v) <= 2.0 and _sad(cur[c], prev[c], cx, cy, window, w) < _sad(
                        cur[c], prev[c], cx, cy, window, v
                    ):
                        v = w
                tile = covered[c, y0 : y0 + TILE, x0 : x0 + TILE] != 0
                out[c, y0 : y0 + TILE, x0 : x0 + TILE][tile] = v
    return out


# ---------------------------------------------------------------------------------------------------------- inputs
def _texture(rng, H, W, blur=2):
    """A smooth random luminance picture in [0.1, 0.9] (box-blurred noise): Lucas-Kanade has gradients to use."""
    a = rng.random((H + 2 * blur, W + 2 * blur))
    for axis in (0, 1):
        a = sum(np.roll(a, s, axis=axis) for s in range(-blur, blur + 1)) / (2 * blur + 1)
    a = a[blur:-blur, blur:-blur]
    return 0.1 + 0.8 * (a - a.min()) / (np.ptp(a) + 1e-12)


def _shifted(prev, vx, vy):
    """Frame t whose pixel u shows frame t-1 at u + (vx, vy) (backward vectors, as the codec's)."""
    H, W = prev.shape
    y, x = np.mgrid[0:H, 0:W] + 0.5
    return _bilinear(prev, x + vx, y + vy)


def _painted(blocks, C, H, W):
    """[C, H, W, 2] field and [C, H, W] coverage from per camera lists of (x0, y0, w, h, (vx, vy))."""
    mv = np.zeros((C, H, W, 2), np.float32)
    cov = np.zeros((C, H, W), np.int32)
    for c, bl in enumerate(blocks):
        for x0, y0, w, h, v in bl:
            mv[c, y0 : y0 + h, x0 : x0 + w] = v
            cov[c, y0 : y0 + h, x0 : x0 + w] = 1
    return mv, cov


def _run(device, mv, cov, cur, prev, ok, iterations, select_window=8, window=12):
    out = wp.zeros(cov.shape, dtype=wp.vec2, device=device)
    C, H, W = cov.shape
    wp.launch(
        km.refine_tile_motion,
        dim=(C, (H + TILE - 1) // TILE, (W + TILE - 1) // TILE),
        inputs=[
            wp.array(mv, dtype=wp.vec2, device=device),
            wp.array(cov, dtype=wp.int32, device=device),
            wp.array(cur.astype(np.float32), dtype=wp.float32, device=device),
            wp.array(prev.astype(np.float32), dtype=wp.float32, device=device),
            wp.array(np.asarray(ok, np.int32), dtype=wp.int32, device=device),
            int(iterations),
            int(select_window),
            int(window),
        ],
        outputs=[out],
        device=device,
    )
    return out.numpy()


def _random_case(rng, C=2, H=40, W=52):
    """Random pictures and a codec-like field: 16x16 / 8x8 blocks (a few absent), each vector its region's true
    shift plus quarter-pel noise; frame t is frame t-1 shifted by one of two motions split at a random column."""
    prev = np.stack([_texture(rng, H, W) for _ in range(C)])
    cur = np.empty_like(prev)
    blocks = []
    for c in range(C):
        split = int(rng.integers(12, W - 12))
        va, vb = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        left, right = _shifted(prev[c], *va), _shifted(prev[c], *vb)
        cur[c] = np.where(np.arange(W)[None, :] < split, left, right)
        bl = []
        for by in range(0, H, 16):
            for bx in range(0, W, 16):
                sizes = (
                    [(bx, by, 16, 16)]
                    if rng.random() < 0.5
                    else [(bx + i, by + j, 8, 8) for j in (0, 8) for i in (0, 8)]
                )
                for x0, y0, w, h in sizes:
                    if rng.random() < 0.1:
                        continue  # intra
                    v = va if x0 + w / 2 < split else vb
                    bl.append((x0, y0, w, h, np.round((v + rng.normal(0, 0.3, 2)) * 4) / 4))
        blocks.append(bl)
    mv, cov = _painted(blocks, C, H, W)
    return mv, cov, cur.astype(np.float32), prev.astype(np.float32)


# ---------------------------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("iterations", [0, 3])
def test_refine_tile_motion_matches_twin(device, rng, iterations):
    # float32 pictures in both; the kernel's bilinear reads and SADs are float32, the twin's float64, so a selection
    # within float32 rounding of a tie may differ: >= 97 % of tiles agree within 2e-3 px, and the mean difference over
    # all pixels is below 0.02 px
    mv, cov, cur, prev = _random_case(rng)
    ok = np.ones(cov.shape[0], np.int32)
    got = _run(device, mv, cov, cur, prev, ok, iterations)
    want = refine_twin(mv, cov, cur.astype(np.float64), prev.astype(np.float64), ok, iterations, 8, 12)
    err = np.linalg.norm(got - want, axis=-1)[:, ::TILE, ::TILE]
    assert np.mean(err <= 2e-3) >= 0.97, np.mean(err <= 2e-3)
    assert np.linalg.norm(got - want, axis=-1).mean() < 0.02
    assert np.isfinite(got).all()


def test_picture_luminance_matches_twin(device, rng):
    # Rec. 601 luminance of random uint8 pictures against NumPy in float64: within 1e-6 (float32 rounding)
    img = rng.integers(0, 256, (2, 7, 9, 3), dtype=np.uint8)
    out = wp.zeros((2, 7, 9), dtype=wp.float32, device=device)
    src = wp.array(img, dtype=wp.uint8, device=device)
    wp.launch(km.picture_luminance, dim=out.shape, inputs=[src], outputs=[out], device=device)
    want = (img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])) / 255.0
    np.testing.assert_allclose(out.numpy(), want, atol=1e-6)


def test_static_field_stays_bit_for_bit(device, rng):
    # zero vectors over a static picture (the codec's skip blocks): no tile moves; the output is the input, bit for bit
    H, W = 32, 48
    prev = _texture(rng, H, W)[None].astype(np.float32)
    noisy = (prev + rng.normal(0, 2 / 255, prev.shape)).astype(np.float32)  # decoder noise
    mv, cov = np.zeros((1, H, W, 2), np.float32), np.ones((1, H, W), np.int32)
    got = _run(device, mv, cov, noisy, prev, [1], iterations=4)
    np.testing.assert_array_equal(got, mv)


def test_uncovered_pixels_and_cameras_without_pictures_are_copied(device, rng):
    # intra pixels (no block) keep whatever the field holds there; a camera whose pictures are missing is copied whole
    mv, cov, cur, prev = _random_case(rng)
    mv[cov == 0] = (7.25, -3.5)
    got = _run(device, mv, cov, cur, prev, [0, 1], iterations=3)
    np.testing.assert_array_equal(got[0], mv[0])
    np.testing.assert_array_equal(got[1][cov[1] == 0], mv[1][cov[1] == 0])


def test_tiles_over_an_edge_take_the_neighbours_vector(device, rng):
    # a 16x16 block straddles a motion edge at x = 24 and carries the left motion; the tiles right of the edge
    # (x 24..31) take the right block's vector (exactly: selection only), the tiles left of it keep their own
    H, W = 32, 64
    prev = _texture(rng, H, W)[None]
    va, vb = np.array([1.0, 0.0]), np.array([-1.5, 0.5])
    cur = np.where(np.arange(W)[None, None, :] < 24, _shifted(prev[0], *va)[None], _shifted(prev[0], *vb)[None])
    blocks = [[(x0, y0, 16, 16, va if x0 < 32 else vb) for y0 in (0, 16) for x0 in (0, 16, 32, 48)]]
    mv, cov = _painted(blocks, 1, H, W)
    got = _run(device, mv, cov, cur.astype(np.float32), prev.astype(np.float32), [1], iterations=0)
    np.testing.assert_array_equal(got[0, 4:28, 26], np.broadcast_to(vb.astype(np.float32), (24, 2)))
    np.testing.assert_array_equal(got[0, 4:28, 18], np.broadcast_to(va.astype(np.float32), (24, 2)))


def test_lucas_kanade_finds_a_sub_pixel_shift(device, rng):
    # frame t shows frame t-1 shifted by (1.3, -0.7) px; the codec says (1.0, -0.75) (quarter-pel, off by 0.3 px):
    # three steps bring the interior tiles within 0.05 px of the true shift
    H, W = 48, 48
    prev = _texture(rng, H, W, blur=3)[None]
    cur = _shifted(prev[0], 1.3, -0.7)[None]
    mv = np.zeros((1, H, W, 2), np.float32)
    mv[...] = (1.0, -0.75)
    cov = np.ones((1, H, W), np.int32)
    got = _run(device, mv, cov, cur.astype(np.float32), prev.astype(np.float32), [1], iterations=3)
    inner = got[0, 12:36:TILE, 12:36:TILE]
    err = np.linalg.norm(inner - np.array([1.3, -0.7]), axis=-1)
    assert err.max() < 0.05, err.max()


def test_mv_refine_config_and_pictures():
    # the knob's range, and that turning it on makes the stream decode the train pictures (the paper's update never)
    assert (
        UpdateConfig.preset("medium").anchored.mv_refine == -1 and UpdateConfig.preset("light").anchored.mv_refine == 0
    )
    assert stages_read_pictures(UpdateConfig.preset("medium"))
    assert not stages_read_pictures(UpdateConfig.preset("light"))
    assert stages_read_pictures(UpdateConfig.preset("medium", mv_refine=4))
    assert stages_read_pictures(UpdateConfig.preset("medium", mv_refine=-1))
    assert not stages_read_pictures(UpdateConfig.preset("paper-medium", mv_refine=4))
    for bad in (17, -2, 1.5, True):
        with pytest.raises(ValueError, match="mv_refine"):
            UpdateConfig(mv_refine=bad)
    for bad in (3, 33, 8.0):
        with pytest.raises(ValueError, match="mv_refine_window"):
            UpdateConfig(mv_refine_window=bad)
    cfg = UpdateConfig.from_spec("medium:mv_refine=4;mv_refine_window=16")
    assert (cfg.anchored.mv_refine, cfg.anchored.mv_refine_window) == (4, 16)
    with pytest.raises(ValueError, match="not knob=value"):
        UpdateConfig.from_spec("medium:no_such_knob=1")


def _plane_frames(rng, rig, n):
    """Pictures of the textured plane seen by ``rig`` sliding 1 cm a frame, and the codec-like vectors of each frame
    (8x8 blocks with quarter-pel rounding): (images per frame [C][H,W,3] uint8, motions per frame)."""
    from tests.test_motion import plane_motion_vectors, rigid

    C, H, W = len(rig), int(rig.height), int(rig.width)
    tex = np.stack([_texture(rng, H + 40, W + 40, blur=2) for _ in range(C)])
    images, motions = [], []
    for t in range(n):
        shift = 1.5 * t  # px a frame in the pictures (a stand-in for the plane's projection)
        im = [
            np.repeat((255 * _shifted(tex[c], shift, 0.0)[20 : 20 + H, 20 : 20 + W])[..., None], 3, axis=2)
            .round()
            .astype(np.uint8)
            for c in range(C)
        ]
        images.append(im)
        R, tr = rigid(0.0, (0.01, 0.0, 0.0))
        mvs = plane_motion_vectors(rig, R, tr, block=8)
        motions.append([SimpleNamespace(dst=m.dst, src=m.src, size=m.size, image=im[c]) for c, m in enumerate(mvs)])
    return images, motions


def test_update_with_mv_refine_reads_the_pictures(device, rng):
    # through MotionUpdater: off (medium-guard without it), no picture is read; on, the refinement runs from the
    # keyframe's pictures on, the state stays finite, and a frame without pictures is warned about once, not refined
    # (medium-guard's photometric guard off: the vectors alone are under test)
    from tests.test_motion import make_down_rig, plane_gaussians

    rig = make_down_rig(3)
    images, motions = _plane_frames(rng, rig, 3)
    base = dict(scales_m=(1.0, 0.5), tau_obs="fixed", tau_min=5, tau_0=5, significance=None, photo_iterations=0)
    g_off = plane_gaussians(20, device=device, rng=np.random.default_rng(1))
    g_on = plane_gaussians(20, device=device, rng=np.random.default_rng(1))
    off = MotionUpdater(UpdateConfig.preset("medium-guard", mv_refine=0, **base), rig, device=device)
    on = MotionUpdater(UpdateConfig.preset("medium-guard", mv_refine=3, **base), rig, device=device)
    off.set_keyframe(g_off, images=images[0])
    on.set_keyframe(g_on, images=images[0])
    for t in (1, 2):
        off.step(g_off, motions[t])
        on.step(g_on, motions[t])
    assert np.isfinite(g_on.means_numpy()).all()
    assert not np.array_equal(g_on.means_numpy(), g_off.means_numpy())  # the refined vectors moved it otherwise
    blind = [SimpleNamespace(dst=m.dst, src=m.src, size=m.size, image=None) for m in motions[1]]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        on.step(g_on, blind)
        on.step(g_on, blind)
    assert sum("mv_refine is on" in str(x.message) for x in w) == 1
    # what a command-line user can do about it, not only the API call
    assert all("--preset" in str(x.message) for x in w if "mv_refine is on" in str(x.message))
    assert np.isfinite(g_on.means_numpy()).all()
