"""The motion update (codgs_warp.motion.MotionUpdater and kernels lift / voxel_hash / kabsch / update).

Each stage is compared with its NumPy twin in tests/reference_motion.py on fresh random inputs; hand-built cases
carry a comment naming what they pin and the tolerance they hold. Scenes are a textured plane z = 0 (|x|, |y| < 1 m)
seen by a few cameras at 64 x 48 px, with analytic depth maps and motion vectors synthesised by projection.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from codgs_warp.cameras import CameraRig
from codgs_warp.config import UpdateConfig, chi2_quantile, scene_length_scale
from codgs_warp.gaussians import Gaussians
from codgs_warp.motion import MotionUpdater
from tests import reference_motion as ref

W, H = 64, 48
HALF = 1.0  # plane half-size, metres


# ----------------------------------------------------------------------------------------------- scene helpers
def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """world->camera 4x4 (OpenCV axes: x right, y down, z forward)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    V = np.eye(4)
    V[:3, :3] = R
    V[:3, 3] = -R @ eye
    return V


def make_rig(n=4, dist=3.0, elev=1.0, offset=(0.0, 0.0, 0.0), f=60.0):
    """n cameras on a ring above the plane, looking at its centre (+ ``offset``)."""
    off = np.asarray(offset, np.float64)
    V = [
        look_at(
            off + dist * np.array([math.cos(a) * math.cos(elev), math.sin(a) * math.cos(elev), math.sin(elev)]), off
        )
        for a in np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.3
    ]
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return CameraRig.from_arrays(Ks=np.repeat(K[None], n, 0), viewmats=np.stack(V), width=W, height=H)


def make_down_rig(n=4, height=3.0, radius=0.4, offset=(0.0, 0.0, 0.0), f=60.0):
    """n cameras at ``height`` above the plane looking straight down (fronto-parallel: constant depth)."""
    off = np.asarray(offset, np.float64)
    V = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = off + np.array([radius * math.cos(a), radius * math.sin(a), height])
        V.append(look_at(eye, eye - [0.0, 0.0, height], up=(math.cos(a + 1), math.sin(a + 1), 0.0)))
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return CameraRig.from_arrays(Ks=np.repeat(K[None], n, 0), viewmats=np.stack(V), width=W, height=H)


def rigid(angle_z=0.0, t=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)):
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + math.sin(angle_z) * K + (1 - math.cos(angle_z)) * K @ K
    return R, np.asarray(t, np.float64)


def plane_hits(rig, c, uv, R=np.eye(3), t=np.zeros(3), offset=np.zeros(3)):  # noqa: B008 - read-only defaults
    """z-depth and world point where pixels ``uv`` [M,2] of camera c hit the plane moved by (R, t) about ``offset``.

    The plane is {offset + (x, y, 0)}, |x|, |y| < HALF, moved as X -> R (X - offset) + offset + t.
    Returns depth [M] (0 = miss) and X [M,3]."""
    c2w = np.linalg.inv(rig.viewmats[c])
    C = c2w[:3, 3]
    rays = (c2w[:3, :3] @ (np.linalg.inv(rig.Ks[c]) @ np.c_[uv, np.ones(len(uv))].T)).T  # per unit z-depth
    p0 = offset + t
    n = R @ np.array([0.0, 0.0, 1.0])
    lam = ((p0 - C) @ n) / (rays @ n)
    X = C + lam[:, None] * rays
    local = (X - p0) @ R  # plane coordinates
    hit = (lam > 0) & (np.abs(local[:, 0]) < HALF) & (np.abs(local[:, 1]) < HALF)
    return np.where(hit, lam, 0.0), X


def plane_depth(rig, offset=np.zeros(3)):  # noqa: B008 - read-only defaults
    """Analytic depth and alpha [C,H,W] of the static plane."""
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    uv = np.c_[jj.ravel(), ii.ravel()]
    depth = np.stack([plane_hits(rig, c, uv, offset=offset)[0].reshape(H, W) for c in range(len(rig))]).astype(
        np.float32
    )
    return depth, (depth > 0).astype(np.float32)


def project(rig, c, X):
    V = rig.viewmats[c]
    Xc = X @ V[:3, :3].T + V[:3, 3]
    uv = Xc @ rig.Ks[c].T
    return uv[:, :2] / uv[:, 2:3]


def plane_motion_vectors(rig, R, t, offset=np.zeros(3), block=8, noise_px=0.0, rng=None):  # noqa: B008 - read-only defaults
    """Exact backward MVs of the plane moving by (R, t): per block, dst = its centre, src = where the surface point
    seen at dst in frame t was in frame t-1. Blocks that miss the moved plane are absent (as intra blocks)."""
    out = []
    xs = np.arange(block / 2, W, block)
    ys = np.arange(block / 2, H, block)
    gx, gy = np.meshgrid(xs, ys)
    dst = np.c_[gx.ravel(), gy.ravel()]
    for c in range(len(rig)):
        d, X = plane_hits(rig, c, dst, R, t, offset)
        hit = d > 0
        X0 = (X[hit] - offset - t) @ R + offset  # inverse motion
        src = project(rig, c, X0)
        if noise_px:
            src = src + rng.normal(0, noise_px, src.shape)
        m = int(hit.sum())
        out.append(
            SimpleNamespace(
                dst=dst[hit].astype(np.float32), src=src.astype(np.float32), size=np.full((m, 2), block, np.int32)
            )
        )
    return out


def plane_gaussians(n_side=24, offset=np.zeros(3), device="cpu", rng=None):  # noqa: B008 - read-only defaults
    """A grid of flat Gaussians on the plane with random orientations about z."""
    g = np.linspace(-HALF * 0.95, HALF * 0.95, n_side)
    x, y = np.meshgrid(g, g)
    means = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)] + offset
    N = len(means)
    ang = rng.uniform(0, 2 * np.pi, N) if rng is not None else np.zeros(N)
    quats = np.c_[np.cos(ang / 2), np.zeros(N), np.zeros(N), np.sin(ang / 2)]
    scales = np.tile([0.06, 0.06, 0.005], (N, 1))
    return Gaussians.from_arrays(
        means=means, quats=quats, scales=scales, opacities=np.full(N, 0.99), colors=np.full((N, 3), 0.5), device=device
    )


def random_motions(rig, rng, blocks_per_cam=30, max_mv=3.0):
    """Random blocks (sizes 8/16, random positions, MVs up to ``max_mv`` px), some partly outside the image."""
    out = []
    for _ in range(len(rig)):
        m = blocks_per_cam
        size = rng.choice([8, 16], (m, 2)).astype(np.int32)
        dst = np.c_[rng.uniform(0, W, m), rng.uniform(0, H, m)].astype(np.float32)
        src = (dst + rng.uniform(-max_mv, max_mv, (m, 2))).astype(np.float32)
        out.append(SimpleNamespace(dst=dst, src=src, size=size))
    return out


def concat_motions(motions):
    dst = np.concatenate([m.dst for m in motions])
    src = np.concatenate([m.src for m in motions])
    size = np.concatenate([m.size for m in motions])
    cam = np.concatenate([np.full(len(m.dst), c, np.int32) for c, m in enumerate(motions)])
    return dst, src, size, cam


def reference_pipeline(up, cfg, rig, motions, depth, alpha, means, quats):
    """The whole update through the NumPy twins, with the updater's keyframe-derived parameters."""
    dst, src, size, cam = concat_motions(motions)
    ps, pd, pc, kept = ref.lift_reference(
        dst,
        src,
        size,
        cam,
        cfg.samples_per_axis,
        rig.Ks,
        rig.cam_to_world,
        depth,
        alpha,
        cfg.lift.alpha_threshold,
        up.tau_mot_m,
        W,
        H,
    )
    spo = float(max(cfg.samples_per_axis**2, 1)) if cfg.samples_per_axis else (len(ps) / max(len(dst), 1))
    fields = []
    for s_i, s in enumerate(up.scales_m):
        vox = ref.accumulate_reference(ps, pd, pc, kept, up.grid_origins[s_i], s)
        solved = {}
        for cell, v in vox.items():
            if cfg.rigid.fit == "ray":
                r = ref.solve_voxel_ray_reference(
                    v,
                    ps,
                    pd,
                    pc,
                    rig.centers,
                    cfg.rigid.ray_epsilon,
                    up.floor[s_i],
                    cfg.voxels.consensus,
                    cfg.rigid.significance,
                    spo,
                    up.tau_in_m,
                )
            else:
                r = ref.solve_voxel_reference(
                    v, ps, pd, up.floor[s_i], cfg.voxels.consensus, cfg.rigid.significance, spo, up.tau_in_m
                )
            r["center"] = v["center"]
            r["mask"] = sum(1 << c for c in v["cams"])
            solved[cell] = r
        fields.append(solved)
    m2, q2, sel = ref.select_and_apply_reference(means, quats, up.scales_m, up.grid_origins, fields, cfg.select.rule)
    return dict(ps=ps[kept], pd=pd[kept], cam=pc[kept], fields=fields, means=m2, quats=q2, selected=sel)


def field_by_cell(up, s_i):
    f = up.voxel_field(s_i)
    cells = np.floor((f.centers - up.grid_origins[s_i]) / f.scale).astype(np.int64)
    return f, {tuple(int(x) for x in c): k for k, c in enumerate(cells)}


# ----------------------------------------------------------------------------------------------- config
def test_config_presets_and_lengths():
    # the paper's presets carry 1, 2, 3 scales, ours three fine ones that trade samples (codec and guard); relative
    # lengths scale with L; absolute overrides win; fields are frozen
    assert [len(UpdateConfig.preset(p).voxels.scales) for p in ("paper-light", "paper-medium", "paper-heavy")] == [
        1,
        2,
        3,
    ]
    assert [UpdateConfig.preset(p).lift.samples_per_block for p in ("light", "medium", "heavy")] == [4, 16, 16]
    # medium is the tracker, heavy the tracker reading every keyframe pixel (four times the samples)
    assert UpdateConfig.preset("heavy") == UpdateConfig.preset("medium", track_stride=1)
    assert UpdateConfig.preset("medium").track.stride == 2 and UpdateConfig.preset("medium-guard").photo.stride == 2
    assert UpdateConfig.preset("medium").track.enabled and not UpdateConfig.preset("medium").photo.enabled
    assert all(UpdateConfig.preset(p).lift.anchor == "keyframe" for p in ("light", "medium", "heavy"))
    cfg = UpdateConfig.preset("paper-heavy")
    assert cfg.scales_metres(10.0) == pytest.approx((4.0, 2.0, 1.0))
    assert cfg.with_(scales_m=(0.3, 0.6)).scales_metres(10.0) == (0.6, 0.3)
    assert cfg.tau_mot_metres(4.0) == pytest.approx(0.2) and cfg.with_(tau_mot_m=0.5).tau_mot_metres(4.0) == 0.5
    assert cfg.fixed_floor((2.0, 1.0, 0.5)) == (64.0, 16.0, 8.0)  # Eq. 8 with tau_0 = 64, tau_min = 8
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.select.rule = "ff"
    for bad in (dict(rule="xx"), dict(samples_per_block=3), dict(scales=()), dict(significance=2.0), dict(svd="half")):
        with pytest.raises(ValueError):
            UpdateConfig(fit="kabsch", **bad)
    with pytest.raises(ValueError, match="unknown preset"):
        UpdateConfig.preset("ultra")


def test_scene_length_scale_and_chi2():
    # robust extent ignores 1 % far outliers; chi-square quantiles within 2 % of the tabulated values
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 2.0, (10000, 3)) * np.array([1.0, 0.5, 0.1])
    pts[:100] = 1e6
    assert scene_length_scale(pts) == pytest.approx(0.9 * 2.0, rel=0.03)
    assert chi2_quantile(1e-3, 3) == pytest.approx(16.266, rel=0.02)
    assert chi2_quantile(1e-3, 6) == pytest.approx(22.458, rel=0.02)
    assert chi2_quantile(0.05, 6) == pytest.approx(12.592, rel=0.02)


def test_more_than_64_cameras_is_refused(device):
    rig = make_rig(65)
    with pytest.raises(ValueError, match="64"):
        MotionUpdater(UpdateConfig(fit="kabsch"), rig, device=device)


# ----------------------------------------------------------------------------------------------- lift
@pytest.mark.parametrize("spb,factor", [(1, 1.0), (4, 0.5), (16, 1.0), ("all", 0.75)])
def test_lift_matches_reference(device, rng, spb, factor):
    # random blocks (some off-image, some over background holes) on the analytic plane depth at resolution factor
    # ``factor``: kept set identical, p_s and p_d equal to the twin to 1e-9 m
    rig = make_rig(3)
    depth, alpha = plane_depth(rig.resized(factor))
    alpha[:, ::5, ::3] = 0.2  # background holes below the 0.5 threshold
    cfg = UpdateConfig(fit="kabsch", samples_per_block=spb, tau_mot_m=0.08, significance=None)
    up = MotionUpdater(cfg, rig, device=device)
    g = plane_gaussians(8, device=device, rng=rng)
    motions = random_motions(rig, rng)
    up.step_with_depth(g, motions, depth, alpha)
    ps, pd, cam = up.correspondences()
    dst, src, size, bc = concat_motions(motions)
    rps, rpd, rcam, kept = ref.lift_reference(
        dst, src, size, bc, cfg.samples_per_axis, rig.Ks, rig.cam_to_world, depth, alpha, 0.5, 0.08, W, H
    )
    assert 0 < kept.sum() < len(kept)  # the case exercises both kept and dropped samples
    assert len(ps) == kept.sum()
    np.testing.assert_array_equal(cam, rcam[kept])
    np.testing.assert_allclose(ps, rps[kept], atol=1e-9)
    np.testing.assert_allclose(pd, rpd[kept], atol=1e-9)


def test_lift_sample_positions_and_tau_mot(device):
    # one 16x8 block, 4 samples: the 2x2 grid sits at centre +-(4, 2) px; a 1-px MV at depth 3 m keeps (length
    # 0.05 m < 0.06) and a 2-px MV drops (0.1 m > 0.06); pins sample placement and the tau_mot test
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    rig = CameraRig.from_arrays(Ks=K[None], viewmats=np.eye(4)[None], width=W, height=H)
    depth = np.full((1, H, W), 3.0, np.float32)
    alpha = np.ones_like(depth)
    up = MotionUpdater(UpdateConfig(fit="kabsch", samples_per_block=4, tau_mot_m=0.06, consensus=1), rig, device=device)
    g = plane_gaussians(4, device=device)
    mv = SimpleNamespace(
        dst=np.array([[20.0, 20.0], [40.0, 30.0]], np.float32),
        src=np.array([[21.0, 20.0], [40.0, 32.0]], np.float32),
        size=np.array([[16, 8], [16, 8]], np.int32),
    )
    st = up.step_with_depth(g, [mv], depth, alpha)
    ps, pd, cam = up.correspondences()
    assert st.samples == 8 and st.correspondences == 4
    u = pd[:, 0] / pd[:, 2] * 60 + 32
    v = pd[:, 1] / pd[:, 2] * 60 + 24
    np.testing.assert_allclose(np.c_[u, v], [[16, 18], [24, 18], [16, 22], [24, 22]], atol=1e-9)
    np.testing.assert_allclose(pd - ps, np.tile([-0.05, 0, 0], (4, 1)), atol=1e-12)


# ----------------------------------------------------------------------------------------------- voxels + Kabsch
@pytest.mark.parametrize("fit,significance", [("kabsch", None), ("kabsch", 1e-3), ("ray", None), ("ray", 1e-3)])
def test_voxel_moments_and_fits_match_reference(device, rng, fit, significance):
    # a plane turning 2 deg + 3 cm with 0.3 px MV noise, three scales, Kabsch or ray fit: per voxel the exact count,
    # camera set,
    # validity and the R, t (1e-9), rho and eta (exact) of the twin; rho to 1e-7 m: its closed form from the moments
    # (Eq. 10 via S_aa + S_bb - 2 tr(R H)) cancels, leaving sqrt(eps * spread^2) ~ 1e-9 m on perfectly fit voxels
    rig = make_rig(4)
    depth, alpha = plane_depth(rig)
    cfg = UpdateConfig(
        scales_m=(1.0, 0.5, 0.25),
        tau_obs="fixed",
        tau_min=3,
        tau_0=20,
        samples_per_block=4,
        significance=significance,
        tau_in_m=0.01,
        fit=fit,
    )
    up = MotionUpdater(cfg, rig, device=device)
    g = plane_gaussians(16, device=device, rng=rng)
    R, t = rigid(0.035, (0.03, 0.0, 0.0))
    motions = plane_motion_vectors(rig, R, t, noise_px=0.3, rng=rng)
    means0, quats0 = g.means_numpy().copy(), g.quats_numpy().copy()
    st = up.step_with_depth(g, motions, depth, alpha)
    rp = reference_pipeline(up, cfg, rig, motions, depth, alpha, means0, quats0)
    assert st.correspondences == len(rp["ps"])
    assert st.failed_inserts == (0, 0, 0)
    for s_i in range(3):
        f, index = field_by_cell(up, s_i)
        rf = rp["fields"][s_i]
        assert set(index) == set(rf)
        assert st.occupied_voxels[s_i] == len(rf)
        assert st.valid_voxels[s_i] == sum(v["valid"] > 0 for v in rf.values())
        assert st.moving_voxels[s_i] == sum(v["valid"] == 2 for v in rf.values())
        for cell, v in rf.items():
            k = index[cell]
            assert f.count[k] == v["count"] and f.camera_mask[k] == v["mask"] and f.n_cams[k] == v["n_cams"]
            assert int(f.valid[k]) + int(f.moving[k]) == v["valid"]
            np.testing.assert_allclose(f.R[k], v["R"], atol=1e-9)
            t_world = v["center"] + v["t"] - v["R"] @ v["center"]
            np.testing.assert_allclose(f.t[k], t_world, atol=1e-9)
            assert abs(f.rho[k] - v["rho"]) < 1e-7
            assert abs(f.eta[k] - v["eta"]) < 1e-12
            assert abs(np.linalg.det(f.R[k]) - 1) < 1e-5 and np.abs(f.R[k].T @ f.R[k] - np.eye(3)).max() < 1e-5
    if significance is not None:
        assert sum(st.moving_voxels) > 0  # the motion is significant where observed


@pytest.mark.parametrize("rule", ["ff", "fr", "ir"])
def test_select_and_apply_matches_reference(device, rng, rule):
    # the per-Gaussian choice (Eq. 11) and the rigid update (Eq. 12) equal the twin: selected scale exact except
    # at float ties of rho / eta (then the two candidates must agree to 1e-9), means to 1e-5 m, quats to 1e-5
    rig = make_rig(4)
    depth, alpha = plane_depth(rig)
    cfg = UpdateConfig(
        fit="kabsch",
        scales_m=(1.0, 0.5, 0.25),
        tau_obs="fixed",
        tau_min=3,
        tau_0=30,
        rule=rule,
        samples_per_block=4,
        tau_in_m=0.01,
    )
    up = MotionUpdater(cfg, rig, device=device)
    g = plane_gaussians(20, device=device, rng=rng)
    R, t = rigid(0.05, (0.02, -0.01, 0.0))
    motions = plane_motion_vectors(rig, R, t, noise_px=0.3, rng=rng)
    means0, quats0 = g.means_numpy().copy(), g.quats_numpy().copy()
    st = up.step_with_depth(g, motions, depth, alpha)
    rp = reference_pipeline(up, cfg, rig, motions, depth, alpha, means0, quats0)
    sel = up.selected_scale()
    assert (sel >= 0).mean() > 0.5 and len(set(sel.tolist()) - {-1}) >= 2  # several scales in use
    same = sel == rp["selected"]
    for i in np.flatnonzero(~same):  # only float ties may differ
        vals = []
        for s_i in (sel[i], rp["selected"][i]):
            v = rp["fields"][s_i][ref.voxel_cell_reference(means0[i], up.grid_origins[s_i], up.scales_m[s_i])]
            vals.append(-v["rho"] if rule == "fr" else v["eta"])
        assert abs(vals[0] - vals[1]) < 1e-9
    np.testing.assert_allclose(g.means_numpy()[same], rp["means"][same], atol=1e-5)
    np.testing.assert_allclose(g.quats_numpy()[same], rp["quats"][same], atol=1e-5)
    assert sum(st.moved_gaussians) == int(np.sum(np.any(g.means_numpy() != means0, axis=1)))
    # untouched where no valid scale: bit-for-bit
    np.testing.assert_array_equal(g.means_numpy()[sel == -1], means0[sel == -1])


def _drive_correspondences(up, g, ps, pd):
    """Run the voxel -> Kabsch -> update stages of ``up`` on hand-made correspondences (cameras 0 and 1 alternate),
    written into the buffers the lift fills (``step_from_correspondences``, voxels keyed by p_d); for motions that no
    constant-depth lift produces."""
    return up.step_from_correspondences(g, ps, pd, np.arange(len(ps)) % 2, index_by="pd")


def _two_camera_rig():
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    return CameraRig.from_arrays(
        Ks=np.repeat(K[None], 2, 0), viewmats=np.stack([np.eye(4), np.eye(4)]), width=W, height=H
    )


def _one_gaussian(mean, quat, device):
    return Gaussians.from_arrays(
        means=[mean], quats=[quat], scales=[[0.1] * 3], opacities=[0.9], colors=[[0.5] * 3], device=device
    )


def test_quaternion_update_of_a_half_turn(device):
    # Eq. 12 for 180 deg about x through the voxel centre c (trace -1: Shepperd's x branch): g' = c + R (g - c) to
    # 1e-5 m and q' = (0,1,0,0) (x) q to 1e-6; pins the quaternion path at the half turn
    up = MotionUpdater(
        UpdateConfig(fit="kabsch", scales_m=(4.0,), tau_obs="fixed", tau_min=3, tau_0=3, significance=None),
        _two_camera_rig(),
        device=device,
    )
    q0 = [math.cos(0.3), 0.0, 0.0, math.sin(0.3)]
    g = _one_gaussian([1.2, 0.7, 0.4], q0, device)
    up.set_keyframe(g)
    c = up.grid_origins[0] + 2.0  # centre of the 4 m voxel holding the Gaussian
    Rx = np.diag([1.0, -1.0, -1.0])
    pts = c + np.random.default_rng(1).uniform(-1, 1, (20, 3))
    pts_d = (pts - c) @ Rx.T + c
    _drive_correspondences(up, g, pts, pts_d)
    assert up.selected_scale()[0] == 0
    np.testing.assert_allclose(g.means_numpy()[0], c + Rx @ (np.array([1.2, 0.7, 0.4]) - c), atol=1e-5)
    q_ref = np.asarray(ref.quat_multiply_reference([0.0, 1.0, 0.0, 0.0], q0), np.float64)
    q = g.quats_numpy()[0].astype(np.float64)
    # q and -q are the same rotation; at an exact half turn the sign is rounding's
    q = q if np.dot(q, q_ref) >= 0 else -q
    np.testing.assert_allclose(q, q_ref, atol=1e-6)


@pytest.mark.parametrize("shift", [1e-6, 1.0])
def test_tiny_and_large_motions(device, rng, shift):
    # a voxel of points moved by 1e-6 m (and turned 1e-6 rad) or by 1 m (turned 0.5 rad): the field holds R, t of
    # the Kabsch twin to 1e-9, and a Gaussian near the origin moves by the same transform to 1e-3 of the motion
    from tests.test_kabsch import random_rotation

    up = MotionUpdater(
        UpdateConfig(fit="kabsch", scales_m=(4.0,), tau_obs="fixed", tau_min=3, tau_0=3, significance=None),
        _two_camera_rig(),
        device=device,
    )
    g = _one_gaussian([0.01, 0.02, 0.01], [1.0, 0, 0, 0], device)
    R0 = random_rotation(rng, 1e-6 if shift < 1e-3 else 0.5)
    t0 = np.array([shift, -shift, shift]) / math.sqrt(3)
    pts = rng.uniform(0.5, 1.5, (40, 3))
    pd = pts @ R0.T + t0
    _drive_correspondences(up, g, pts, pd)
    f = up.voxel_field(0)
    Rr, tr = ref.kabsch_reference(pts, pd)
    np.testing.assert_allclose(f.R[0], Rr, atol=1e-9)
    np.testing.assert_allclose(f.t[0], tr, atol=1e-9)
    expect = R0 @ np.array([0.01, 0.02, 0.01]) + t0
    moved = np.linalg.norm(expect - [0.01, 0.02, 0.01])
    assert np.linalg.norm(g.means_numpy()[0] - expect) < 1e-3 * moved + 1e-9


# ----------------------------------------------------------------------------------------------- edge cases
def test_no_correspondences(device, rng):
    # an I-frame-like input (no blocks) and a frame whose MVs all hit background: nothing moves, all counts 0
    rig = make_rig(3)
    depth, alpha = plane_depth(rig)
    up = MotionUpdater(UpdateConfig.preset("paper-medium"), rig, device=device)
    g = plane_gaussians(8, device=device, rng=rng)
    m0 = g.means_numpy().copy()
    empty = [
        SimpleNamespace(
            dst=np.zeros((0, 2), np.float32), src=np.zeros((0, 2), np.float32), size=np.zeros((0, 2), np.int32)
        )
    ] * 3
    st = up.step_with_depth(g, empty, depth, alpha)
    assert st.samples == 0 and st.correspondences == 0 and st.occupied_voxels == (0, 0) and st.moved_gaussians == (0, 0)
    st = up.step_with_depth(g, random_motions(rig, rng), np.zeros_like(depth), alpha)
    assert st.samples > 0 and st.correspondences == 0
    np.testing.assert_array_equal(g.means_numpy(), m0)
    assert (up.selected_scale() == -1).all()


def test_all_correspondences_in_one_voxel(device, rng):
    # a voxel of 16 m holds the whole plane (centred in the cell [0, 16)^3): one occupied voxel with every kept
    # correspondence; cameras looking straight down at an in-plane motion make the lift exact, so the plane's motion
    # (1 deg about z + 2 cm) is recovered at the Gaussians to 1e-5 m
    off = np.array([8.0, 8.0, 8.0])
    rig = make_down_rig(4, offset=off)
    depth, alpha = plane_depth(rig, offset=off)
    cfg = UpdateConfig(
        fit="kabsch", scales_m=(16.0,), tau_obs="fixed", tau_min=3, tau_0=3, significance=None, samples_per_block=1
    )
    up = MotionUpdater(cfg, rig, device=device)
    g = plane_gaussians(10, offset=off, device=device, rng=rng)
    R, t = rigid(math.radians(1.0), (0.02, 0.0, 0.0))
    m0 = g.means_numpy().astype(np.float64)
    st = up.step_with_depth(g, plane_motion_vectors(rig, R, t, offset=off), depth, alpha)
    assert st.occupied_voxels == (1,) and up.voxel_field(0).count[0] == st.correspondences > 0
    err = np.linalg.norm(g.means_numpy() - ((m0 - off) @ R.T + off + t), axis=1)
    assert err.max() < 1e-5


def test_one_and_two_point_voxels_translate_only(device):
    # two cameras, one centre sample each, on the same voxel: a 2-point voxel -> R = I, t = mean(p_d - p_s) exactly
    # (1e-12); with one camera's sample alone, a 1-point voxel fails consensus K = 2 and nothing moves
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    rig = CameraRig.from_arrays(
        Ks=np.repeat(K[None], 2, 0), viewmats=np.stack([np.eye(4), np.eye(4)]), width=W, height=H
    )
    depth = np.full((2, H, W), 3.0, np.float32)
    alpha = np.ones_like(depth)
    cfg = UpdateConfig(
        fit="kabsch",
        scales_m=(4.0,),
        tau_obs="fixed",
        tau_min=1,
        tau_0=1,
        samples_per_block=1,
        tau_mot_m=1.0,
        significance=None,
    )
    g = Gaussians.from_arrays(
        means=[[0.01, 0.0, 3.0]],
        quats=[[1, 0, 0, 0]],
        scales=[[0.1] * 3],
        opacities=[0.9],
        colors=[[0.5] * 3],
        device=device,
    )
    up = MotionUpdater(cfg, rig, device=device)

    def mk(d, s):
        return SimpleNamespace(
            dst=np.array([d], np.float32), src=np.array([s], np.float32), size=np.array([[8, 8]], np.int32)
        )

    st = up.step_with_depth(g, [mk([32.5, 24.0], [32.0, 24.0]), mk([33.5, 24.0], [32.5, 24.0])], depth, alpha)
    f = up.voxel_field(0)
    assert st.occupied_voxels == (1,) and f.count[0] == 2 and f.n_cams[0] == 2 and f.valid[0]
    np.testing.assert_array_equal(f.R[0], np.eye(3))
    ps, pd, _ = up.correspondences()
    np.testing.assert_allclose(f.t[0], (pd - ps).mean(0), atol=1e-12)
    np.testing.assert_allclose(g.means_numpy()[0], np.array([0.01, 0.0, 3.0]) + (pd - ps).mean(0), atol=1e-6)
    empty = SimpleNamespace(
        dst=np.zeros((0, 2), np.float32), src=np.zeros((0, 2), np.float32), size=np.zeros((0, 2), np.int32)
    )
    m1 = g.means_numpy().copy()
    st = up.step_with_depth(g, [mk([32.5, 24.0], [32.0, 24.0]), empty], depth, alpha)
    assert st.occupied_voxels == (1,) and st.valid_voxels == (0,)
    np.testing.assert_array_equal(g.means_numpy(), m1)


def test_failed_inserts_are_counted(device, rng):
    # a voxel capacity of 3 with many occupied voxels: failed inserts = kept correspondences not in the 3 voxels,
    # reported in the stats with a RuntimeWarning
    rig = make_rig(3)
    depth, alpha = plane_depth(rig)
    up = MotionUpdater(UpdateConfig(fit="kabsch", scales_m=(0.1,), max_voxels=3), rig, device=device)
    g = plane_gaussians(6, device=device, rng=rng)
    with pytest.warns(RuntimeWarning, match="could not be inserted"):
        st = up.step_with_depth(g, plane_motion_vectors(rig, *rigid(0.0, (0.01, 0, 0))), depth, alpha)
    f = up.voxel_field(0)
    assert len(f.count) == 3
    assert st.failed_inserts[0] == st.correspondences - int(f.count.sum()) > 0


def test_keys_beyond_the_packed_range_fail_cleanly(device):
    # pins the 21-bit key range: with 1 mm voxels, points 500 m from the grid origin (5e5 cells) are stored and fitted,
    # points 2 km away (2e6 cells > 2^20) are counted as failed inserts, never aliased into another voxel
    up = MotionUpdater(
        UpdateConfig(
            fit="kabsch", scales_m=(1e-3,), tau_obs="fixed", tau_min=1, tau_0=1, consensus=1, significance=None
        ),
        _two_camera_rig(),
        device=device,
    )
    g = _one_gaussian([0.0, 0.0, 0.0], [1.0, 0, 0, 0], device)
    near = np.array([[500.0002, 0.0002, 0.0002]] * 3)
    far = np.array([[2000.0002, 0.0002, 0.0002]] * 4)
    ps = np.r_[near, far]
    with pytest.warns(RuntimeWarning):
        st = _drive_correspondences(up, g, ps, ps + 1e-5)
    assert st.failed_inserts == (4,) and st.occupied_voxels == (1,)
    f = up.voxel_field(0)
    assert f.count[0] == 3
    go, sz = up.grid_origins[0], up.scales_m[0]
    np.testing.assert_allclose(f.centers[0], go + (np.floor((near[0] - go) / sz) + 0.5) * sz, atol=1e-9)


def test_far_from_origin_scene_loses_no_precision(device, rng):
    # the same scene and motion 1e4 m from the origin: the voxel fits (R, rho) agree with the near-origin run to
    # 1e-6, and the Gaussians' displacement to 2 float32 ulps at 1e4 m (2e-3 m)
    R, t = rigid(0.03, (0.02, 0.01, 0.0))
    res = []
    for off in (np.full(3, 8.0), np.array([1e4, -1e4, 1e4]) + 8.0):  # the plane inside one 16 m cell
        rig = make_rig(4, offset=off)
        depth, alpha = plane_depth(rig, offset=off)
        up = MotionUpdater(
            UpdateConfig(fit="kabsch", scales_m=(16.0,), tau_obs="fixed", tau_min=3, tau_0=3, significance=None),
            rig,
            device=device,
        )
        g = plane_gaussians(10, offset=off, device=device)
        m0 = g.means_numpy().astype(np.float64)
        up.step_with_depth(g, plane_motion_vectors(rig, R, t, offset=off), depth, alpha)
        f = up.voxel_field(0)
        res.append((f.R[0], f.rho[0], g.means_numpy().astype(np.float64) - m0))
    np.testing.assert_allclose(res[1][0], res[0][0], atol=1e-6)
    assert abs(res[1][1] - res[0][1]) < 1e-6
    np.testing.assert_allclose(res[1][2], res[0][2], atol=2e-3)


# ----------------------------------------------------------------------------------------------- beyond the paper
def test_static_content_does_not_drift_under_noisy_mvs(device, rng):
    # a static plane, MVs = 0 + 0.4 px zero-mean noise per block, 4 frames: with the significance test (default) no
    # voxel moves and the Gaussians stay bit-for-bit; with it off (the paper) they drift
    rig = make_rig(4)
    depth, alpha = plane_depth(rig)
    drift = {}
    for sig in (1e-3, None):
        up = MotionUpdater(
            UpdateConfig(fit="kabsch", scales_m=(0.5, 0.25), tau_obs="fixed", tau_min=3, tau_0=10, significance=sig),
            rig,
            device=device,
        )
        g = plane_gaussians(12, device=device, rng=np.random.default_rng(5))
        m0 = g.means_numpy().copy()
        noise_rng = np.random.default_rng(11)
        for _ in range(4):
            st = up.step_with_depth(
                g, plane_motion_vectors(rig, np.eye(3), np.zeros(3), noise_px=0.4, rng=noise_rng), depth, alpha
            )
            assert sum(st.valid_voxels) > 0
        drift[sig] = np.linalg.norm(g.means_numpy() - m0, axis=1)
    assert drift[None].mean() > 1e-3  # the paper's update drifts (mm per frame here)
    assert drift[1e-3].mean() < 0.05 * drift[None].mean()
    assert (drift[1e-3] == 0).mean() > 0.9


def test_auto_floor_formula(device):
    # one camera facing a plane of means at z = 5 m: E(s) = 1/4 fx fy s^2 / z^2 * (samples / 256), floor =
    # max(tau_min, auto_fraction E(s)) per scale (exact)
    K = np.array([[500.0, 0, 32], [0, 400.0, 24], [0, 0, 1]])
    rig = CameraRig.from_arrays(Ks=K[None], viewmats=np.eye(4)[None], width=W, height=H)
    g = Gaussians.from_arrays(
        means=np.c_[np.random.default_rng(0).uniform(-0.2, 0.2, (200, 2)), np.full(200, 5.0)],
        quats=np.tile([1.0, 0, 0, 0], (200, 1)),
        scales=np.full((200, 3), 0.01),
        opacities=np.full(200, 0.9),
        colors=np.full((200, 3), 0.5),
        device=device,
    )
    cfg = UpdateConfig(fit="kabsch", scales_m=(0.4, 0.1, 0.01), samples_per_block=16, tau_min=2.0, auto_fraction=0.5)
    up = MotionUpdater(cfg, rig, device=device)
    up.set_keyframe(g)
    for s, fl in zip((0.4, 0.1, 0.01), up.floor):
        E = 0.25 * 500 * 400 * s * s / 25.0 * (16 / 256)
        assert fl == pytest.approx(max(2.0, 0.5 * E), rel=1e-12)


# ----------------------------------------------------------------------------------------------- end to end
def test_moving_plane_end_to_end(device, rng):
    # a textured plane of Gaussians turns 3 deg about z and shifts 3 cm in its plane, seen by 5 cameras looking down
    # (constant depth: Eq. 4 is exact); exact MVs by projection, one sample per block (the block centre, where the
    # MV is exact; other samples carry the block's translation-only approximation), analytic depth, two scales:
    # every Gaussian that some valid voxel covers moves to its true position to 1e-4 m, its quaternion to 1e-5
    rig = make_down_rig(5)
    depth, alpha = plane_depth(rig)
    cfg = UpdateConfig(fit="kabsch", scales_m=(1.0, 0.5), tau_obs="fixed", tau_min=5, tau_0=10, samples_per_block=1)
    up = MotionUpdater(cfg, rig, device=device)
    g = plane_gaussians(20, device=device, rng=rng)
    R, t = rigid(math.radians(3.0), (0.03, -0.01, 0.0))
    m0, q0 = g.means_numpy().astype(np.float64), g.quats_numpy().astype(np.float64)
    st = up.step_with_depth(g, plane_motion_vectors(rig, R, t), depth, alpha)
    moved = up.selected_scale() >= 0
    assert moved.mean() > 0.8 and sum(st.moving_voxels) > 0
    err = np.linalg.norm(g.means_numpy() - (m0 @ R.T + t), axis=1)
    assert err[moved].max() < 1e-4
    qR = ref.quat_from_rotation_reference(R)
    for i in np.flatnonzero(moved):
        qt = ref.quat_multiply_reference(qR, q0[i])
        q = g.quats_numpy()[i].astype(np.float64)
        assert min(np.abs(qt - q).max(), np.abs(qt + q).max()) < 1e-5


@pytest.mark.parametrize("fit", ["kabsch", "ray"])
def test_oblique_views_lift_bias(device, rng, fit):
    # the same plane seen obliquely (57 deg elevation) moving in its plane: Eq. 4 takes the source depth for the
    # destination, so each correspondence is off by the depth change along its view ray, and pooling 5 views does not
    # cancel it. This pins the size of that bias of the paper's lift (a characterisation, not a target): with Kabsch
    # the Gaussians move most of the way, median error < 40 % and 90th percentile < 60 % of the true displacement;
    # the ray fit (fit="ray") trusts each correspondence across its ray only: median < 20 %, p90 < 30 %
    rig = make_rig(5)
    depth, alpha = plane_depth(rig)
    up = MotionUpdater(
        UpdateConfig(scales_m=(1.0, 0.5), tau_obs="fixed", tau_min=5, tau_0=40, fit=fit), rig, device=device
    )
    g = plane_gaussians(20, device=device, rng=rng)
    R, t = rigid(math.radians(2.0), (0.03, -0.01, 0.0))
    m0 = g.means_numpy().astype(np.float64)
    up.step_with_depth(g, plane_motion_vectors(rig, R, t), depth, alpha)
    moved = up.selected_scale() >= 0
    assert moved.mean() > 0.8
    truth = m0 @ R.T + t
    ratio = np.linalg.norm(g.means_numpy() - truth, axis=1)[moved] / np.linalg.norm(truth - m0, axis=1)[moved]
    if fit == "kabsch":
        assert np.median(ratio) < 0.4 and np.percentile(ratio, 90) < 0.6
    else:  # the ray fit removes most of the bias (measured here: median 0.11, p90 0.21, vs 0.33 and 0.42)
        assert np.median(ratio) < 0.2 and np.percentile(ratio, 90) < 0.3


@pytest.mark.parametrize("timing, parts", [(True, False), ("parts", True)])
def test_lift_parts_are_timed_only_when_asked(timing, parts):
    # timing=True gives the stage times without the lift's four part syncs; "parts" adds lift_parts_ms
    rig = make_rig(4)
    cfg = UpdateConfig.preset("light")
    up = MotionUpdater(cfg, rig, device="cpu", timing=timing)
    g = plane_gaussians(40, device="cpu")
    R, t = rigid(0.0, (0.02, 0.0, 0.0))
    up.step(g, plane_motion_vectors(rig, R, t))
    assert {"lift", "voxels", "kabsch", "update"} <= set(up.stage_ms)
    assert set(up.lift_parts_ms) == ({"upload", "chain", "samples", "votes"} if parts else set())
    with pytest.raises(ValueError, match="timing must be False, True or 'parts'"):
        MotionUpdater(cfg, rig, device="cpu", timing="yes")


def test_step_renders_depth_with_the_rasterizer(device, rng):
    # step() = Rasterizer depth on cameras.resized(depth_factor) + step_with_depth: a dense plane translating 2 cm
    # in-plane moves by 2 cm, within 2.5 mm (median) and 12 mm (max) where selected (rendered expected depth is smooth
    # at the plane's border, not analytic)
    rig = make_rig(4)
    cfg = UpdateConfig(fit="kabsch", scales_m=(1.0,), tau_obs="fixed", tau_min=5, tau_0=20, depth_factor=0.5)
    up = MotionUpdater(cfg, rig, device=device, timing=True)
    g = plane_gaussians(40, device=device)
    m0 = g.means_numpy().astype(np.float64)
    R, t = rigid(0.0, (0.02, 0.0, 0.0))
    st = up.step(g, plane_motion_vectors(rig, R, t))
    assert st.correspondences > 0
    assert set(up.stage_ms) == {"depth", "lift", "voxels", "kabsch", "update"}
    sel = up.selected_scale() >= 0
    assert sel.mean() > 0.5
    d = g.means_numpy().astype(np.float64) - m0
    err = np.abs(d[sel] - t)
    # measured 1.5 / 8.8 mm: the voxel holding the plane's border sees the smoothed depth there
    assert np.median(err) < 2.5e-3 and err.max() < 1.2e-2


def test_near_plane_is_a_read_only_property(device):
    # pins the public near plane of the update's depth renders: the Rasterizer's default until set_near, which
    # validates like Rasterizer.near and reaches the depth rasterizer (made lazily at that plane); `near` has no setter
    from codgs_warp.rendering import DEFAULT_NEAR
    from codgs_warp.stages import UPDATE_STAGES

    up = MotionUpdater(UpdateConfig(), make_rig(2), device=device)
    assert up.near == DEFAULT_NEAR
    up.set_near(0.25)
    assert up.near == 0.25 and up.depth_rasterizer().near == 0.25
    with pytest.raises(ValueError, match="near"):
        up.set_near(-1.0)
    with pytest.raises(AttributeError):
        up.near = 1.0
    assert UPDATE_STAGES == (
        "depth",
        "lift",
        "voxels",
        "kabsch",
        "update",
        "photo",
    )  # MotionUpdater.stage_ms's keys (photo: photo_iterations > 0)
