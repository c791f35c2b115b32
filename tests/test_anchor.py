"""The keyframe-anchored update (kernels/anchor.py, UpdateConfig.anchor="keyframe") and the ray fit's refinement passes.

Each kernel against its NumPy twin in tests/reference_motion.py on fresh random inputs, then hand-built cases (each
names what it pins and its tolerance) on the textured plane of tests/test_motion.py.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from codgs_warp.config import UpdateConfig
from codgs_warp.kernels import anchor as ka
from codgs_warp.kernels import kabsch as kk
from codgs_warp.kernels import lift as kl
from codgs_warp.kernels import voxel_hash as kh
from codgs_warp.motion import MotionUpdater
from tests import reference_motion as ref
from tests.test_motion import H, W, make_down_rig, make_rig, plane_gaussians, plane_motion_vectors, rigid


def _tiled_blocks(rng, C, drop=0.1, max_mv=3.0):
    """A codec-like partition of every camera's image into 16x16 / 8x8 blocks with random vectors; ``drop`` of them
    absent (intra). Returns per-camera SimpleNamespace(dst, src, size)."""
    out = []
    for _ in range(C):
        dst, size = [], []
        for by in range(0, H, 16):
            for bx in range(0, W, 16):
                if rng.random() < 0.5:
                    dst.append((bx + 8.0, by + 8.0))
                    size.append((16, 16))
                else:
                    for oy in (0, 8):
                        for ox in (0, 8):
                            dst.append((bx + ox + 4.0, by + oy + 4.0))
                            size.append((8, 8))
        dst = np.asarray(dst, np.float32)
        size = np.asarray(size, np.int32)
        keep = rng.random(len(dst)) >= drop
        src = dst + np.round(rng.uniform(-max_mv, max_mv, dst.shape) * 4) / 4  # quarter-pel
        out.append(SimpleNamespace(dst=dst[keep], src=src[keep].astype(np.float32), size=size[keep]))
    return out


def _concat(motions):
    dst = np.concatenate([m.dst for m in motions])
    src = np.concatenate([m.src for m in motions])
    size = np.concatenate([m.size for m in motions])
    cam = np.concatenate([np.full(len(m.dst), c, np.int32) for c, m in enumerate(motions)])
    return dst, src, size, cam


def test_fill_block_motion_matches_twin(device, rng):
    C = 3
    dst, src, size, cam = _concat(_tiled_blocks(rng, C))
    B = len(dst)
    mv = wp.zeros((C, H, W), dtype=wp.vec2, device=device)
    cov = wp.zeros((C, H, W), dtype=wp.int32, device=device)
    wp.launch(
        ka.fill_block_motion,
        dim=B + 5,
        inputs=[
            wp.array(dst, dtype=wp.vec2, device=device),
            wp.array(src, dtype=wp.vec2, device=device),
            wp.array(size, dtype=wp.vec2i, device=device),
            wp.array(cam, dtype=wp.int32, device=device),
            wp.array([B], dtype=wp.int32, device=device),
        ],
        outputs=[mv, cov],
        device=device,
    )
    mv_r, cov_r = ref.fill_block_motion_reference(dst, src, size, cam, C, H, W)
    np.testing.assert_array_equal(cov.numpy() != 0, cov_r)
    np.testing.assert_allclose(mv.numpy().reshape(C, H, W, 2)[cov_r], mv_r[cov_r], atol=1e-6)
    assert 0.8 < cov_r.mean() < 0.97  # some blocks are intra


def _random_origin(rng, C):
    """A smooth origin field (identity + a few px of warp) with unknown patches and a seam where it jumps by 6 px."""
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    o = np.stack([jj, ii], -1)[None].repeat(C, 0).astype(np.float64)
    for c in range(C):
        o[c, ..., 0] += 2.0 * np.sin(ii / 9.0 + c)
        o[c, ..., 1] += 1.5 * np.cos(jj / 11.0 - c)
        o[c, :, W // 2 :, 0] += 6.0  # a seam: the neighbours across it are inconsistent
        y, x = rng.integers(0, H - 6), rng.integers(0, W - 6)
        o[c, y : y + 6, x : x + 6] = ref.UNKNOWN
    return o


def test_chain_origin_map_matches_twin(device, rng):
    # the bilinear / nearest rule, unknown pixels and the image border: the kernel equals the twin to float32 rounding
    # (1e-3 px: origins of ~60 px in float32)
    C = 2
    origin = _random_origin(rng, C)
    motions = _tiled_blocks(rng, C, drop=0.1, max_mv=4.0)
    dst, src, size, cam = _concat(motions)
    mv_r, cov_r = ref.fill_block_motion_reference(dst, src, size, cam, C, H, W)
    o_prev = wp.array(origin.astype(np.float32), dtype=wp.vec2, device=device)
    o_next = wp.zeros((C, H, W), dtype=wp.vec2, device=device)
    wp.launch(
        ka.chain_origin_map,
        dim=(C, H, W),
        inputs=[
            o_prev,
            wp.array(mv_r.astype(np.float32), dtype=wp.vec2, device=device),
            wp.array(cov_r.astype(np.int32), dtype=wp.int32, device=device),
        ],
        outputs=[o_next],
        device=device,
    )
    got = o_next.numpy().reshape(C, H, W, 2)
    want = ref.chain_origin_reference(origin.astype(np.float32).astype(np.float64), mv_r, cov_r)
    known = want[..., 0] > ref.UNKNOWN * 0.5
    np.testing.assert_array_equal(got[..., 0] > ref.UNKNOWN * 0.5, known)
    np.testing.assert_allclose(got[known], want[known], atol=1e-3)
    assert 0.5 < known.mean() < 0.95


def test_chain_of_zero_vectors_keeps_origins_exact(device):
    # pins the static case: a chain of zero vectors leaves O_t(u) = u bit for bit (so the static vote can use equality),
    # and an uncovered (intra) pixel becomes unknown and stays unknown
    C = 1
    o = wp.zeros((C, H, W), dtype=wp.vec2, device=device)
    wp.launch(ka.reset_origin_map, dim=(C, H, W), inputs=[], outputs=[o], device=device)
    ident = o.numpy().copy()
    mv = wp.zeros((C, H, W), dtype=wp.vec2, device=device)
    cov = np.ones((C, H, W), np.int32)
    cov[0, 5, 7] = 0
    cov_w = wp.array(cov, dtype=wp.int32, device=device)
    nxt = wp.zeros_like(o)
    for _ in range(10):
        wp.launch(ka.chain_origin_map, dim=(C, H, W), inputs=[o, mv, cov_w], outputs=[nxt], device=device)
        o, nxt = nxt, o
        cov_w = wp.ones((C, H, W), dtype=wp.int32, device=device)
    got = o.numpy()
    unknown = got[..., 0] <= ref.UNKNOWN * 0.5
    assert unknown[0, 5, 7] and unknown.sum() == 1
    np.testing.assert_array_equal(got[~unknown], ident[~unknown])


def test_anchored_lift_matches_twin(device, rng):
    # random origin maps, keyframe maps and Gaussian poses (current = keyframe moved by random rigid motions): p_s, p_d,
    # the kept flags and the static votes of the kernel equal the twin's (1e-6 m; kept/vote flags exact)
    rig = make_rig(3)
    C = len(rig)
    motions = _tiled_blocks(rng, C, drop=0.05)
    dst, src, size, cam = _concat(motions)
    src[::5] = dst[::5]  # some blocks without motion: their samples vote static
    origin = _random_origin(rng, C)
    N = 40
    key_depth = rng.uniform(2.0, 4.0, (C, H, W)).astype(np.float32)
    key_alpha = rng.uniform(0.2, 1.0, (C, H, W)).astype(np.float32)
    key_id = rng.integers(-1, N, (C, H, W)).astype(np.int32)
    key_means = rng.normal(0, 0.5, (N, 3))
    key_quats = rng.normal(size=(N, 4))
    key_quats /= np.linalg.norm(key_quats, axis=1, keepdims=True)
    means = key_means + rng.normal(0, 0.02, (N, 3))
    quats = np.array(
        [
            ref.quat_multiply_reference(
                ref.quat_from_rotation_reference(rigid(rng.uniform(-0.1, 0.1), axis=rng.normal(size=3))[0]), q
            )
            for q in key_quats
        ]
    )
    tau = 0.3
    per_block = np.full(len(dst), 4)
    offset = np.r_[0, np.cumsum(per_block)[:-1]].astype(np.int32)
    P = int(per_block.sum())
    outs = [
        wp.zeros(P, dtype=wp.vec3d, device=device),
        wp.zeros(P, dtype=wp.vec3d, device=device),
        wp.zeros(P, dtype=wp.int32, device=device),
        wp.zeros(P, dtype=wp.int32, device=device),
        wp.zeros(P, dtype=wp.int32, device=device),
        wp.zeros(P, dtype=wp.vec3d, device=device),
        wp.zeros(P, dtype=wp.int32, device=device),
        wp.zeros(P, dtype=wp.int32, device=device),
        wp.zeros(P, dtype=wp.vec3d, device=device),
        wp.zeros(1, dtype=wp.int32, device=device),
    ]
    d = device
    mv = kl.MotionVectorsArg()
    mv.dst = wp.array(dst, dtype=wp.vec2, device=d)
    mv.src = wp.array(src, dtype=wp.vec2, device=d)
    mv.size = wp.array(size, dtype=wp.vec2i, device=d)
    mv.cam = wp.array(cam, dtype=wp.int32, device=d)
    mv.offset = wp.array(offset, dtype=wp.int32, device=d)
    mv.num_blocks = wp.array([len(dst)], dtype=wp.int32, device=d)
    key = ka.KeyframeArg()
    key.origin = wp.array(origin.astype(np.float32), dtype=wp.vec2, device=d)
    key.depth = wp.array(key_depth, dtype=wp.float32, device=d)
    key.alpha = wp.array(key_alpha, dtype=wp.float32, device=d)
    key.gid = wp.array(key_id, dtype=wp.int32, device=d)
    key.depth_scale = wp.vec2d(1.0, 1.0)
    key.means = wp.array(key_means.astype(np.float32), dtype=wp.vec3, device=d)
    key.quats = wp.array(key_quats.astype(np.float32), dtype=wp.vec4, device=d)
    rig_arg = kl.RigArg()
    rig_arg.K_inv = wp.array(np.linalg.inv(rig.Ks), dtype=wp.mat33d, device=d)
    rig_arg.cam_R = wp.array(rig.cam_to_world[:, :3, :3].copy(), dtype=wp.mat33d, device=d)
    rig_arg.cam_c = wp.array(rig.cam_to_world[:, :3, 3].copy(), dtype=wp.vec3d, device=d)
    corr = kl.CorrespondencesArg()
    corr.ps, corr.pd, corr.cam, corr.valid, corr.is_static = outs[:5]
    links = ka.AnchorLinksArg()
    links.owner, links.gid, links.home, links.pk = outs[5:9]
    wp.launch(
        ka.lift_anchored_samples,
        dim=len(dst) + 3,
        inputs=[
            mv,
            2,
            key,
            0.5,
            rig_arg,
            wp.array(means.astype(np.float32), dtype=wp.vec3, device=d),
            wp.array(quats.astype(np.float32), dtype=wp.vec4, device=d),
            tau,
        ],
        outputs=[corr, links, outs[9]],
        device=d,
    )
    want = ref.lift_anchored_reference(
        dst,
        src,
        size,
        cam,
        2,
        origin.astype(np.float32).astype(np.float64),
        key_depth,
        key_alpha,
        key_id,
        0.5,
        rig.Ks,
        rig.cam_to_world,
        key_means.astype(np.float32),
        key_quats.astype(np.float32),
        means.astype(np.float32),
        quats.astype(np.float32),
        tau,
        W,
        H,
    )
    kept = np.array([w[3] for w in want])
    still = np.array([w[4] for w in want])
    np.testing.assert_array_equal(outs[3].numpy() != 0, kept)
    np.testing.assert_array_equal(outs[4].numpy() != 0, still)
    ps_w = np.array([w[0] for w in want])[kept]
    pd_w = np.array([w[1] for w in want])[kept]
    np.testing.assert_allclose(outs[0].numpy()[kept], ps_w, atol=1e-6)
    np.testing.assert_allclose(outs[1].numpy()[kept], pd_w, atol=1e-6)
    np.testing.assert_array_equal(outs[5].numpy()[kept], np.array([w[5] for w in want])[kept])
    np.testing.assert_array_equal(outs[7].numpy() != 0, np.array([w[6] for w in want]))
    assert int(outs[9].numpy()[0]) == kept.sum() and 0.2 < kept.mean() < 0.95 and still.sum() >= 4


@pytest.mark.parametrize("robust_k", [0.0, 1.5])
def test_refinement_pass_matches_twin(device, rng, robust_k):
    # one Gauss-Newton / IRLS pass of the ray fit from a given (R, t): the kernels' composed motion and rho equal the
    # twin's (1e-9); with exact correspondences of a 25-degree turn the pass lands on the exact motion (1e-6), where the
    # first linearised solve is off by ~1e-2
    S, n = 1, 60
    cams = rng.normal(size=(4, 3)) * 3
    a = rng.normal(0, 0.2, (n, 3))
    R_true, t_true = rigid(math.radians(25.0), (0.02, 0.01, -0.03), axis=(0.3, 1.0, 0.2))
    b = a @ R_true.T + t_true
    cam = np.arange(n) % 4
    center = np.zeros(3)
    d = device
    ps = wp.array(a, dtype=wp.vec3d, device=d)
    pd = wp.array(b, dtype=wp.vec3d, device=d)
    v = dict(members=list(range(n)), center=center)
    R0, t0 = rigid(math.radians(20.0), (0.0, 0.0, 0.0), axis=(0.3, 1.0, 0.2))
    fit = dict(R=R0, t=t0, rho=0.01)
    Rw = wp.array(R0[None, None], dtype=wp.mat33d, device=d)
    tw = wp.array(t0[None, None], dtype=wp.vec3d, device=d)
    rho = wp.array([[0.01]], dtype=wp.float64, device=d)
    valid = wp.array([[2]], dtype=wp.int32, device=d)
    ray = wp.zeros((S, 1, kh.RAY_MOMENTS), dtype=wp.float64, device=d)
    wsum = wp.zeros((S, 1), dtype=wp.float64, device=d)
    fixed = wp.zeros((S, 2 * (kh.RAY_MOMENTS + 1)), dtype=wp.int64, device=d)
    unit = wp.array([0.5], dtype=wp.float64, device=d)  # the points' extent (a 0.2 m cloud), the fixed point's unit
    counters = wp.array([0, 1, 0, 0, 0, 0], dtype=wp.int32, device=d)
    wp.launch(
        kh.accumulate_voxel_refinement,
        dim=(S, n),
        inputs=[
            ps,
            pd,
            wp.array(cam, dtype=wp.int32, device=d),
            wp.array([n], dtype=wp.int32, device=d),
            wp.zeros((S, n), dtype=wp.int32, device=d),
            wp.array(center[None, None], dtype=wp.vec3d, device=d),
            valid,
            Rw,
            tw,
            rho,
            wp.array(cams, dtype=wp.vec3d, device=d),
            0.05,
            robust_k,
            unit,
        ],
        outputs=[fixed],
        device=d,
    )
    wp.launch(kh.resolve_voxel_refinement, dim=(S, 1), inputs=[counters, 1, unit, fixed], outputs=[ray, wsum], device=d)
    wp.launch(
        kk.refine_voxel_ray,
        dim=(S, 1),
        inputs=[counters, 1, wp.array([[n]], dtype=wp.int32, device=d), valid, ray, wsum],
        outputs=[Rw, tw, rho],
        device=d,
    )
    R1, t1, rho1 = ref.refine_ray_reference(fit, v, a, b, cam, cams, 0.05, robust_k)
    np.testing.assert_allclose(Rw.numpy().reshape(3, 3), R1, atol=1e-9)
    np.testing.assert_allclose(tw.numpy().reshape(3), t1, atol=1e-9)
    assert abs(float(rho.numpy()[0, 0]) - rho1) < 1e-9
    if robust_k == 0.0:  # Gauss-Newton from 20 deg off by 5: quadratic convergence, one more pass is exact
        fit2 = dict(R=R1, t=t1, rho=rho1)
        R2, t2, _ = ref.refine_ray_reference(fit2, v, a, b, cam, cams, 0.05, 0.0)
        assert np.abs(R2 - R_true).max() < 1e-6 and np.abs(t2 - t_true).max() < 1e-6


def _anchored_plane(device, rng, cfg, frames, R_step, t_step, lag=None):
    """The textured plane moving by (R_step, t_step) a frame under 5 oblique cameras, exact block vectors; the anchored
    update from the keyframe. Returns (Gaussians, the truth of the last frame [N,3])."""
    rig = make_rig(5)
    g = plane_gaussians(28, device=device, rng=rng)
    up = MotionUpdater(cfg, rig, device=device)
    up.set_keyframe(g)
    m0 = g.means_numpy().astype(np.float64)
    if lag is not None:  # the model starts off the truth: the closed loop must see and remove it
        g.means.assign(wp.array((m0 + lag).astype(np.float32), dtype=wp.vec3, device=device))
    R, t = np.eye(3), np.zeros(3)
    for _ in range(frames):
        R_prev, t_prev = R, t
        R, t = R_step @ R, R_step @ t + t_step
        up.step(g, _vectors_between(rig, (R_prev, t_prev), (R, t)))
    return g, m0 @ R.T + t


def _vectors_between(rig, pose0, pose1, block=8):
    """Exact backward block vectors of the plane moving from pose0 to pose1 (each a rigid (R, t) of the rest plane)."""
    from tests.test_motion import plane_hits, project

    R0, t0 = pose0
    R1, t1 = pose1
    xs = np.arange(block / 2, W, block)
    ys = np.arange(block / 2, H, block)
    gx, gy = np.meshgrid(xs, ys)
    dst = np.c_[gx.ravel(), gy.ravel()]
    out = []
    for c in range(len(rig)):
        dep, X = plane_hits(rig, c, dst, R1, t1)
        hit = dep > 0
        rest = (X[hit] - t1) @ R1  # the rest-plane point seen at dst in frame t
        src = project(rig, c, rest @ R0.T + t0)
        out.append(
            SimpleNamespace(
                dst=dst[hit].astype(np.float32),
                src=src.astype(np.float32),
                size=np.full((int(hit.sum()), 2), block, np.int32),
            )
        )
    return out


def test_anchored_update_tracks_a_moving_plane(device, rng):
    # 6 frames of a plane turning 1 deg and sliding 1.5 cm a frame, exact vectors: the anchored update (ray fit, two
    # refinement passes) follows it; the median error of the selected Gaussians stays under 8 % of the total
    # displacement (9 cm) at the end, where an open-loop update of the same per-frame quality would compound
    cfg = UpdateConfig(
        anchor="keyframe",
        scales_m=(1.0, 0.5),
        tau_obs="fixed",
        tau_min=8,
        tau_0=8,
        samples_per_block=4,
        refine_passes=2,
        significance=None,
    )
    R_step, t_step = rigid(math.radians(1.0), (0.015, 0.0, 0.0))
    g, truth = _anchored_plane(device, rng, cfg, 6, R_step, t_step)
    m0 = plane_gaussians(28, device="cpu", rng=np.random.default_rng(0)).means_numpy()  # positions only (same grid)
    err = np.linalg.norm(g.means_numpy() - truth, axis=1)
    disp = np.linalg.norm(truth - m0, axis=1)
    assert np.median(err / disp) < 0.08, np.median(err / disp)


def test_anchored_update_removes_a_lag(device, rng):
    # pins the closed loop: the model starts 4 cm off the keyframe (a lag) while the images show a static plane (zero
    # vectors): the anchored correspondences see the offset and the first step removes most of it (median error < 5 mm)
    cfg = UpdateConfig(
        anchor="keyframe",
        scales_m=(1.0, 0.5),
        tau_obs="fixed",
        tau_min=8,
        tau_0=8,
        samples_per_block=4,
        refine_passes=1,
        significance=None,
    )
    g, truth = _anchored_plane(device, rng, cfg, 1, np.eye(3), np.zeros(3), lag=np.array([0.04, -0.02, 0.0]))
    err = np.linalg.norm(g.means_numpy() - truth, axis=1)
    assert np.median(err) < 5e-3, np.median(err)


def test_static_vote_holds_still_content_bit_for_bit(device, rng):
    # zero vectors everywhere and static_vote: every valid voxel is held static, so no Gaussian moves at all
    rig = make_down_rig(4)
    g = plane_gaussians(20, device=device, rng=rng)
    m0 = g.means_numpy().copy()
    cfg = UpdateConfig(
        anchor="keyframe", scales_m=(1.0, 0.5), tau_obs="fixed", tau_min=5, tau_0=5, static_vote=0.5, significance=None
    )
    up = MotionUpdater(cfg, rig, device=device)
    zero = [
        SimpleNamespace(dst=m.dst, src=m.dst.copy(), size=m.size)
        for m in plane_motion_vectors(rig, np.eye(3), np.zeros(3))
    ]
    for _ in range(3):
        st = up.step(g, zero)
    assert sum(st.valid_voxels) > 0 and sum(st.moving_voxels) == 0
    np.testing.assert_array_equal(g.means_numpy(), m0)


def test_anchor_needs_the_ray_fit_and_keyframe_gaussians(device):
    with pytest.raises(ValueError, match="fit='ray'"):
        UpdateConfig(anchor="keyframe", fit="kabsch")
    with pytest.raises(ValueError, match="refine_passes"):
        UpdateConfig(refine_passes=1, fit="kabsch")
    up = MotionUpdater(UpdateConfig(anchor="keyframe"), make_rig(2), device=device)
    with pytest.raises(ValueError, match="keyframe Gaussians"):
        up.set_keyframe(np.zeros((10, 3)))


def test_smooth_block_motion_matches_twin(device, rng):
    # two motions (a left and a right region) with block-wise noise: taps of the other motion are left out (the
    # boundary stays sharp), the rest is tent-weighted (1e-5 px)
    from codgs_warp.kernels import anchor as ka_

    C = 2
    motions = _tiled_blocks(rng, C, drop=0.1, max_mv=0.3)
    for m in motions:
        m.src = (m.src + np.where(m.dst[:, :1] > W / 2, 3.0, 0.0)).astype(np.float32)
    dst, src, size, cam = _concat(motions)
    mv, cov = ref.fill_block_motion_reference(dst, src, size, cam, C, H, W)
    out = wp.zeros((C, H, W), dtype=wp.vec2, device=device)
    wp.launch(
        ka_.smooth_block_motion,
        dim=(C, H, W),
        inputs=[
            wp.array(mv.astype(np.float32), dtype=wp.vec2, device=device),
            wp.array(cov.astype(np.int32), dtype=wp.int32, device=device),
            8,
            1.0,
        ],
        outputs=[out],
        device=device,
    )
    want = ref.smooth_block_motion_reference(mv, cov, 8, 1.0)
    np.testing.assert_allclose(out.numpy().reshape(C, H, W, 2), want, atol=1e-5)


def test_gaussian_votes_and_corrections_match_twin(device, rng):
    # the per-Gaussian static votes (state 0 / 1 / 2) and the attribution correction equal their twins (exact; 1e-6 m)
    from codgs_warp.kernels import attribution as kat

    d = device
    N, P = 30, 400
    gid = rng.integers(-1, N, P).astype(np.int32)
    kept = (rng.random(P) < 0.9).astype(np.int32)
    still = (rng.random(P) < 0.4).astype(np.int32)
    home = (still * (rng.random(P) < 0.5)).astype(np.int32)
    obs = wp.zeros(N, dtype=wp.int32, device=d)
    st = wp.zeros(N, dtype=wp.int32, device=d)
    hm = wp.zeros(N, dtype=wp.int32, device=d)
    state = wp.zeros(N, dtype=wp.int32, device=d)
    num = wp.array([P], dtype=wp.int32, device=d)
    gid_w = wp.array(gid, dtype=wp.int32, device=d)
    kept_w = wp.array(kept, dtype=wp.int32, device=d)
    wp.launch(
        kat.count_gaussian_votes,
        dim=P + 3,
        inputs=[
            gid_w,
            kept_w,
            wp.array(still, dtype=wp.int32, device=d),
            wp.array(home, dtype=wp.int32, device=d),
            num,
        ],
        outputs=[obs, st, hm],
        device=d,
    )
    wp.launch(
        kat.classify_gaussians,
        dim=N,
        inputs=[obs, st, hm, 0.3, 1],
        outputs=[wp.zeros(N, dtype=wp.int32, device=d), state],
        device=d,
    )
    o_r, s_r, h_r, state_r = ref.gaussian_votes_reference(gid, kept, still, home, N, 0.3)
    np.testing.assert_array_equal(hm.numpy(), h_r)
    assert {1, 2, 3} <= set(state_r.tolist())
    np.testing.assert_array_equal(obs.numpy(), o_r)
    np.testing.assert_array_equal(st.numpy(), s_r)
    np.testing.assert_array_equal(state.numpy(), state_r)

    rig = make_rig(3)
    cams = rng.integers(0, 3, P).astype(np.int32)
    key_means = rng.normal(0, 0.5, (N, 3)).astype(np.float32)
    key_quats = rng.normal(size=(N, 4)).astype(np.float32)
    key_quats /= np.linalg.norm(key_quats, axis=1, keepdims=True)
    means = (key_means + rng.normal(0, 0.05, (N, 3))).astype(np.float32)
    quats = np.array(
        [
            ref.quat_multiply_reference(
                ref.quat_from_rotation_reference(rigid(rng.uniform(-0.2, 0.2), axis=rng.normal(size=3))[0]), q
            )
            for q in key_quats
        ],
        np.float32,
    )
    pk = key_means[np.maximum(gid, 0)] + rng.normal(0, 0.02, (P, 3))
    pd = rng.normal(0, 0.5, (P, 3))
    moved = (rng.random(N) < 0.7).astype(np.int32)
    fixed = wp.zeros((N, 2 * kat.CORRECTION_SUMS), dtype=wp.int64, device=d)
    means_w = wp.array(means, dtype=wp.vec3, device=d)
    quats_w = wp.array(quats, dtype=wp.vec4, device=d)
    moved_w = wp.array(moved, dtype=wp.int32, device=d)
    wp.launch(
        kat.accumulate_gaussian_residuals,
        dim=P,
        inputs=[
            wp.array(pk, dtype=wp.vec3d, device=d),
            wp.array(pd, dtype=wp.vec3d, device=d),
            wp.array(cams, dtype=wp.int32, device=d),
            gid_w,
            kept_w,
            num,
            wp.array(key_means, dtype=wp.vec3, device=d),
            wp.array(key_quats, dtype=wp.vec4, device=d),
            means_w,
            quats_w,
            moved_w,
            wp.array(rig.centers, dtype=wp.vec3d, device=d),
            0.05,
            0.1,
        ],
        outputs=[fixed],
        device=d,
    )
    n_corr = wp.zeros(1, dtype=wp.int32, device=d)
    wp.launch(
        kat.apply_gaussian_corrections,
        dim=N,
        inputs=[fixed, 0.1, moved_w, 3.0, 0.1],
        outputs=[means_w, n_corr],
        device=d,
    )
    want = ref.gaussian_corrections_reference(
        pk, pd, cams, gid, kept, key_means, key_quats, means, quats, moved, rig.centers, 0.05, 3.0, 0.1
    )
    np.testing.assert_allclose(means_w.numpy(), want, atol=1e-6)
    assert 0 < int(n_corr.numpy()[0]) <= moved.sum()


def _half_moving_plane_step(device, rng, cfg, t=np.array([0.03, 0.0, 0.0]), edge=0.5, noise_px=0.3):  # noqa: B008 - read-only
    """One anchored step of the plane whose part x > ``edge`` slides by ``t`` while the rest stays, block vectors with
    ``noise_px`` of noise. Returns (state per Gaussian or None, means before, after, mask of the moving part)."""
    from tests.test_motion import plane_hits, project

    rig = make_rig(5)  # oblique views: each ray constrains the motion across it, together all three axes
    g = plane_gaussians(24, device=device, rng=np.random.default_rng(3))
    up = MotionUpdater(cfg, rig, device=device)
    up.set_keyframe(g)
    m0 = g.means_numpy().copy()
    mv = []
    for c, m in enumerate(plane_motion_vectors(rig, np.eye(3), np.zeros(3), block=8)):
        _, X = plane_hits(rig, c, m.dst)
        src = m.dst.astype(np.float64).copy()
        mov = X[:, 0] > edge + t[0]  # the content seen at dst at frame t came from X - t
        src[mov] = project(rig, c, X[mov] - t) + rng.normal(0, noise_px, (int(mov.sum()), 2))
        mv.append(SimpleNamespace(dst=m.dst, src=src.astype(np.float32), size=m.size))
    up.step(g, mv)
    state = up.gaussian_states() if cfg.anchored.static_vote_by == "gaussian" else None
    return state, m0, g.means_numpy(), m0[:, 0] > edge + 0.05


def test_per_gaussian_votes_hold_static_content_and_track_the_moving_part(device, rng):
    # a plane whose quarter x > 0.5 slides 3 cm, vectors with 0.1 px noise, two scales (the coarse voxel spans the
    # plane):
    # with per-Gaussian votes and the "own" rule the Gaussians observed still are held bit for bit, fewer static
    # Gaussians move than with the voxel vote alone, and the moving quarter's median error is under 45 % of its motion
    base = dict(
        anchor="keyframe",
        scales_m=(2.0, 0.25),
        tau_obs="fixed",
        tau_min=6,
        tau_0=6,
        samples_per_block=4,
        significance=None,
        static_vote=0.5,
    )
    t = np.array([0.03, 0.0, 0.0])
    state, m0, own, right = _half_moving_plane_step(
        device, rng, UpdateConfig(**base, static_vote_by="gaussian", rule="own"), t, noise_px=0.1
    )
    _, _, vox, _ = _half_moving_plane_step(
        device, rng, UpdateConfig(**base, static_vote_by="voxel", rule="fr"), t, noise_px=0.1
    )
    held = (state == 1) | (state == 3)
    assert np.all(own[held] == m0[held]) and held.sum() > 100
    moved_static = lambda m: np.mean(np.any(m[~right] != m0[~right], axis=1))  # noqa: E731
    assert moved_static(own) <= moved_static(vox), (moved_static(own), moved_static(vox))
    e_own = np.median(np.linalg.norm(own[right] - (m0[right] + t), axis=1))
    assert e_own < 0.45 * 0.03, e_own
