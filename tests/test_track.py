"""The photometric tracker (kernels/track.py, codgs_warp/track.py) against its NumPy twin, and its guarantees: it
follows a known motion over frames (its state carries), the eigen-truncated step makes no motion along a
forward-facing rig's view rays, no motion where the pictures do not change (also over a 1000-frame GOP), static
content costs nothing, the result does not depend on the Gaussians' order, and the held-out cameras are never read.

Scene: tests/test_photo.py's textured floor under a moving square, seen by cameras looking straight down (a
forward-facing rig: every view ray is nearly -z)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from reference_motion import rotation_from_quat_reference
from reference_track import (
    _attribute,
    apply_reference,
    chunk_table_reference,
    fixed_sums_reference,
    level_pictures_reference,
    track_frame_reference,
    unseen_donors_reference,
    voxel_system_reference,
)
from test_photo import BOX, moved, pictures, plane_gaussians, plane_rig

from codgs_warp.config import UpdateConfig
from codgs_warp.gaussians import Gaussians
from codgs_warp.kernels import track as k_track
from codgs_warp.rendering import Rasterizer
from codgs_warp.track import PhotoTracker, sort_samples_by_voxel, unseen_donors
from codgs_warp.update_state import TrackKeyframe

SCALE = 0.2
"""Tracker voxel size of the tests, metres (the 1 m plane scene: 45 voxels)."""
CFG = UpdateConfig.preset("medium", track_scale=SCALE, track_hold=False)


def tracker_for(device, cfg, rig, g, images, rast, maps=None):
    """A :class:`PhotoTracker` at the keyframe ``g`` with its pictures ``images`` (``maps``: its depth, alpha and
    owner maps; None: rendered here)."""
    if maps is None:
        buf = rast.render(g, rig, mode="depth+id")
        maps = (wp.clone(buf.depth), wp.clone(buf.alpha), wp.clone(buf.gaussian_id))
    tr = PhotoTracker(cfg, rig, wp.get_device(device))
    ref = np.median(g.means_numpy().astype(np.float64), axis=0)
    tr.set_keyframe(
        g,
        images,
        *maps,
        reference=ref,
        scale_m=SCALE,
        alpha_threshold=cfg.lift.alpha_threshold,
        near=0.05,
    )
    return tr


def _twin_inputs(tr):
    """The tracker's keyframe products and state, as the twin reads them (numpy)."""
    s, v = tr.samples, tr.voxels
    S = dict(point=s.point.numpy(), ref=s.ref.numpy(), cam=s.cam.numpy(), vid=s.vid.numpy(), start=s.start.numpy())
    S["gid"] = s.gid.numpy()
    names = ("center", "gstart", "gorder", "rot_prev", "shift_prev", "rot_prev2", "shift_prev2")
    return S, {
        n: getattr(v, n).numpy().astype(np.float64)
        if "rot" in n or "shift" in n or n == "center"
        else getattr(v, n).numpy()
        for n in names
    }


def _rig_tuple(rig):
    return (
        np.asarray(rig.Ks, np.float64),
        np.asarray(rig.viewmats, np.float64),
        rig.width,
        rig.height,
        0.05,
        [1] * len(rig),
    )


@pytest.mark.parametrize(
    "variant",
    [
        {},
        {"track_few": "guard"},
        {"track_few": "guard", "track_unseen": "follow"},
        {"track_few": "guard", "track_unseen": "follow", "track_beat_codec": True},
    ],
    ids=["default", "few-guard", "few-guard-follow", "few-guard-follow-beat-codec"],
)
def test_tracker_matches_its_twin(device, variant):
    # two P-frames of a box sliding 1.2 cm / frame, the codec fit (the input pose) 60 % of the way, with the occlusion
    # test on the depth the tracker renders: per voxel the choice, the transform (1e-6 m / rad: float32 pictures read
    # in float64 by both) and the moved Gaussians (1e-6 m) match the float64 twin; frame 2 checks the state carried.
    # few-guard: the codec fit also drifts the floor 8 mm, and the 18 of 45 voxels with 1..15 samples (under
    # track_min_samples) choose between staying put and the codec fit by the noise margin, as the twin does (some stay
    # put); follow: the 2 voxels without samples take their nearest sampled neighbour's choice, as the twin does;
    # beat-codec: the tracked pose must beat the codec fit by the margin too
    cfg = CFG.with_(**variant)
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    tr = tracker_for(device, cfg, rig, g, pictures(rast, g, rig), rast)
    dr = Rasterizer(device)
    state = g.copy()
    km, kq = g.means_numpy().astype(np.float64), g.quats_numpy().astype(np.float64)
    for f in (1, 2):
        truth = np.array([0.012, -0.008, 0.0]) * f
        codec = moved(state, 0.6 * np.array([0.012, -0.008, 0.0]))
        if variant:
            drift = codec.means_numpy().copy()
            drift[:-BOX, 0] += 0.008
            codec.means.assign(wp.array(drift, dtype=wp.vec3, device=device))
        imgs = pictures(rast, moved(g, truth), rig)
        S, vox = _twin_inputs(tr)
        seen = {}

        def render(m, seen=seen):
            seen["depth"] = dr.render(m, rig, mode="depth").depth
            return seen["depth"]

        m_in, q_in = codec.means_numpy().copy(), codec.quats_numpy().copy()
        stats = tr.track(codec, imgs, render_depth=render)
        pics = level_pictures_reference(np.stack(imgs), tr.blur)
        twin = track_frame_reference(
            S,
            vox,
            km,
            kq,
            m_in,
            q_in,
            pics,
            _rig_tuple(rig),
            cfg,
            SCALE,
            depth=seen["depth"].numpy(),
            donor=None if tr.key.donor is None else tr.key.donor.numpy(),
        )
        assert stats.sigma == pytest.approx(twin["sigma"], rel=1e-9)
        np.testing.assert_array_equal(tr.voxels.choice.numpy(), twin["choice"])
        np.testing.assert_allclose(tr.voxels.rot.numpy(), twin["rot"], atol=1e-6)
        np.testing.assert_allclose(tr.voxels.shift.numpy(), twin["shift"], atol=1e-6)
        np.testing.assert_array_equal(tr.stay.numpy(), twin["stay"])
        m, q = apply_reference(
            tr.gauss_vid.numpy(),
            twin["rot"],
            twin["shift"],
            vox["center"],
            twin["choice"],
            km,
            kq,
            m_in,
            q_in,
            twin["stay"],
            twin["codec"] if cfg.track.compose else None,
        )
        np.testing.assert_allclose(codec.means_numpy(), m, atol=1e-6)
        np.testing.assert_allclose(codec.quats_numpy(), q, atol=1e-6)
        assert stats.voxels_refined > 0 and not stats.fell_back
        few = (tr.voxels.enter.numpy() == 0) & (np.diff(S["start"]) > 0)
        if variant:  # some few-sample voxels stay put, by the margin, where the codec fit drifted them
            assert (few & (twin["choice"] == 0)).any()
        if "track_unseen" in variant:
            assert (tr.key.donor.numpy() >= 0).sum() == (np.diff(S["start"]) == 0).sum() == 2
        state = codec


def test_tracker_follows_a_slide_and_its_state_carries(device):
    # from the keyframe pose (a codec fit that saw nothing, hold off), the box slides 1.2 cm / frame for 4 frames
    # (~0.6 px / frame, 2.9 px by the end): the box's mean error stays under 15 % of its displacement, frames 2-4
    # start from the constant-velocity candidate for some voxels, and the floor beyond x < -0.3 m (no voxel
    # shared with the box) stays bit for bit at its keyframe pose
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    tr = tracker_for(device, CFG, rig, g, pictures(rast, g, rig), rast)
    dr = Rasterizer(device)
    state = g.copy()
    far = g.means_numpy()[:-BOX, 0] < -0.3
    for f in range(1, 5):
        truth = np.array([0.012, -0.008, 0.0]) * f
        stats = tr.track(
            state, pictures(rast, moved(g, truth), rig), render_depth=lambda m: dr.render(m, rig, mode="depth").depth
        )
        err = np.linalg.norm(state.means_numpy()[-BOX:] - (g.means_numpy()[-BOX:] + truth), axis=1).mean()
        assert err < 0.15 * np.linalg.norm(truth), (f, err)
        if f > 1:
            assert stats.start_velocity > 0, stats
    np.testing.assert_array_equal(state.means_numpy()[:-BOX][far], g.means_numpy()[:-BOX][far])


def test_eigen_truncated_step_makes_no_motion_along_the_view_rays(device):
    # forward-facing rig (three cameras 2 m above, 0.3 m apart, looking down; depth sensitivity ~ (0.15)^2 of the
    # lateral one): a lateral 14 mm slide of the box is recovered within 30 %, and with the truncation (the default
    # track_weak) the box moves < 1 mm on average along z, the view rays (< 2.5 mm at any Gaussian, rotations
    # included); without it (track_weak = 0) the noisy depth direction takes steps: measured 2.3 mm mean, 12 mm max
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    imgs0 = pictures(rast, g, rig)
    truth = np.array([0.012, -0.008, 0.0])
    out = {}
    for weak in (CFG.track.weak, 0.0):
        tr = tracker_for(device, CFG.with_(track_weak=weak), rig, g, imgs0, rast)
        state = g.copy()
        tr.track(state, pictures(rast, moved(g, truth), rig))
        out[weak] = state.means_numpy()[-BOX:] - g.means_numpy()[-BOX:]
    d = out[CFG.track.weak]
    assert np.abs(d[:, :2].mean(0) - truth[:2]).max() < 0.3 * np.abs(truth).max(), d.mean(0)
    assert np.abs(d[:, 2]).mean() < 1e-3 and np.abs(d[:, 2]).max() < 2.5e-3, np.abs(d[:, 2]).max()
    assert np.abs(out[0.0][:, 2]).mean() > 2.0 * np.abs(d[:, 2]).mean()


def test_unchanged_pictures_move_nothing(device):
    # frame t's pictures equal the keyframe's: every voxel stays put, bit for bit, and (hold off) the solver stops at
    # once at the noise level
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    imgs = pictures(rast, g, rig)
    tr = tracker_for(device, CFG, rig, g, imgs, rast)
    state = g.copy()
    stats = tr.track(state, imgs)
    np.testing.assert_array_equal(state.means_numpy(), g.means_numpy())
    np.testing.assert_array_equal(state.quats_numpy(), g.quats_numpy())
    assert stats.voxels_refined == 0 and stats.steps_accepted == 0


def test_static_content_costs_nothing(device):
    # hold on (the default): a codec fit that left every Gaussian at its keyframe pose holds every voxel, so no sample
    # is read beyond the noise histogram's, and the Gaussians stay bit for bit
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    imgs = pictures(rast, g, rig)
    tr = tracker_for(device, CFG.with_(track_hold=True), rig, g, imgs, rast)
    state = g.copy()
    stats = tr.track(state, pictures(rast, moved(g, (0.01, 0.0, 0.0)), rig))
    assert (
        stats.voxels_entered == 0 and stats.samples_entered == 0 and stats.sample_passes == 0 and stats.bytes_read == 0
    )
    assert stats.voxels_held == stats.voxels == tr.num_voxels
    np.testing.assert_array_equal(state.means_numpy(), g.means_numpy())


def test_thousand_frame_static_gop_does_not_drift():
    # 1000 P-frames of a static scene whose pictures carry +-2 levels of fresh noise each frame, hold off (every voxel
    # is tracked, the worst case): nothing accumulates. The plane ends within 0.1 mm of its keyframe pose, over 95 % of
    # the frames within 0.1 mm too, and no frame is ever more than 1 mm off (0.1 % of its 1 m size; measured: one
    # frame's transient 0.57 mm lock on the noise of a small edge voxel, undone the frame after). Cheap: 2 cameras,
    # one level, stride 4
    device = "cpu"
    rig, rast = plane_rig(n=2), Rasterizer(device)
    g = plane_gaussians(device)
    imgs = pictures(rast, g, rig)
    cfg = CFG.with_(track_levels=1, track_stride=4, track_iterations=2, track_min_samples=8)
    tr = tracker_for(device, cfg, rig, g, imgs, rast)
    state = g.copy()
    noise = np.random.default_rng(7)
    err = []
    for _ in range(1000):
        frame = [np.clip(im.astype(np.int16) + noise.integers(-2, 3, im.shape), 0, 255).astype(np.uint8) for im in imgs]
        tr.track(state, frame)
        err.append(float(np.abs(state.means_numpy() - g.means_numpy()).max()))
    assert np.isfinite(state.means_numpy()).all()
    err = np.array(err)
    assert err[-1] <= 1e-4 and np.mean(err <= 1e-4) >= 0.95 and err.max() <= 1e-3, (
        err[-1],
        np.mean(err <= 1e-4),
        err.max(),
    )


def test_result_does_not_depend_on_the_gaussians_order(device):
    # the Gaussians permuted, with the same keyframe maps (owners relabelled; a render of the permuted set could break
    # the floor's depth ties otherwise): samples are stored by voxel, owner and pixel, and each voxel reduces its own
    # segment, so the tracked transforms agree to float64 rounding (1e-9 m / rad) and the choices exactly
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    perm = np.random.default_rng(1).permutation(g.count)
    inv = np.argsort(perm)
    gp = Gaussians.from_arrays(
        means=g.means_numpy()[perm],
        quats=g.quats_numpy()[perm],
        scales=g.scales_numpy()[perm],
        opacities=g.opacities_numpy()[perm],
        sh=g.sh_numpy()[perm],
        device=device,
    )
    buf = rast.render(g, rig, mode="depth+id")
    ids = buf.gaussian_id.numpy()
    ids_p = np.where(ids >= 0, inv[np.maximum(ids, 0)], -1).astype(np.int32)
    maps = (wp.clone(buf.depth), wp.clone(buf.alpha), wp.clone(buf.gaussian_id))
    maps_p = (wp.clone(buf.depth), wp.clone(buf.alpha), wp.array(ids_p, dtype=wp.int32, device=device))
    imgs0 = pictures(rast, g, rig)
    imgs1 = pictures(rast, moved(g, (0.012, -0.008, 0.0)), rig)
    codec_means = moved(g, (0.006, -0.004, 0.0)).means_numpy()
    out = []
    for gg, mp, m in ((g, maps, codec_means), (gp, maps_p, codec_means[perm])):
        tr = tracker_for(device, CFG, rig, gg, imgs0, rast, maps=mp)
        codec = gg.copy()
        codec.means.assign(wp.array(m, dtype=wp.vec3, device=device))
        tr.track(codec, imgs1)
        out.append((tr.voxels.choice.numpy(), tr.voxels.shift.numpy(), tr.voxels.rot.numpy(), codec.means_numpy()))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    assert (out[0][0] == 2).any()
    np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-9)
    np.testing.assert_allclose(out[0][2], out[1][2], atol=1e-9)
    np.testing.assert_allclose(out[0][3][perm], out[1][3], atol=1e-6)


def test_samples_sort_by_voxel_then_owner_in_slot_order():
    # pins the storage the per-voxel reductions and the per-Gaussian runs rely on: empty slots (-1) dropped, voxels
    # ascending, within a voxel owners ascending, ties (owner 4's two samples) in slot order, and an empty voxel (1)
    # a zero-length segment
    gid = np.array([5, -1, 3, 4, 7, 2, 4])
    vid = np.array([2, -1, 0, 2, 0, 3, 2])
    order, start = sort_samples_by_voxel(gid, vid, 4)
    np.testing.assert_array_equal(order, [2, 4, 3, 6, 0, 5])
    np.testing.assert_array_equal(start, [0, 2, 2, 5, 6])


@pytest.mark.parametrize(
    "bad",
    [
        dict(track_iterations=-1),
        dict(track_levels=0),
        dict(track_stride=0),
        dict(track_scale=0.0),
        dict(track_margin=-1.0),
        dict(track_weak=1.0),
        dict(track_occlusion_tol=0.0),
        dict(track_iterations=True),
        dict(track_few="stay"),
        dict(track_unseen="nearest"),
    ],
)
def test_track_config_is_validated(bad):
    with pytest.raises(ValueError, match="track_"):
        UpdateConfig(**bad)


SEGMENTS = (0, 1, 16, 17, 45, 3, 0, 33)
"""Hand-built voxel segments of the chunked passes' twin test (TRACK_CHUNK = 16): a voxel without samples (0, 6),
with one (1), exactly one full chunk (2), a full chunk and one sample (3), three chunks with a short last one (4), a
short chunk (5), three chunks with a one-sample last one (7)."""
RUNS = {1: (1,), 2: (16,), 3: (5, 12), 4: (10, 20, 15), 5: (3,), 7: (32, 1)}
"""The owners' runs of samples per voxel (a Gaussian's samples are contiguous; runs of 12, 20 and 32 span a chunk
boundary)."""


def _random_rotations(rng, n, angle):
    q = np.concatenate([np.ones((n, 1)), rng.normal(0.0, angle / 2.0, (n, 3))], axis=1)
    return np.stack([rotation_from_quat_reference(x / np.linalg.norm(x)) for x in q])


def _chunked_scene(device, rng):
    """A tracker after one frame (its pictures at every level on the device, its Huber scale set), and a hand-built
    sample set over its first samples: :data:`SEGMENTS`' voxels, :data:`RUNS`' owners, random visibility, and
    random poses (current, trial, codec, t-1, t-2) within a few degrees and centimetres."""
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    tr = tracker_for(device, CFG, rig, g, pictures(rast, g, rig), rast)
    tr.track(moved(g, (0.012, -0.008, 0.0)), pictures(rast, moved(g, (0.012, -0.008, 0.0)), rig))
    V, P = len(SEGMENTS), sum(SEGMENTS)
    start = np.concatenate([[0], np.cumsum(SEGMENTS)]).astype(np.int32)
    owners = [(v, n) for v in range(V) for n in RUNS.get(v, ())]
    gid = np.repeat(np.arange(len(owners)), [n for _, n in owners]).astype(np.int32)
    gauss_vid = np.array([v for v, _ in owners], np.int32)
    src = tr.samples
    pick = rng.permutation(tr.num_samples)[:P]
    sm = k_track.TrackSamples()
    for name in ("point", "cam"):
        setattr(sm, name, wp.array(getattr(src, name).numpy()[pick], dtype=getattr(src, name).dtype, device=device))
    sm.ref = wp.array(np.ascontiguousarray(src.ref.numpy()[:, pick]), dtype=wp.float32, device=device)
    sm.gid = wp.array(gid, dtype=wp.int32, device=device)
    sm.vid = wp.array(gauss_vid[gid], dtype=wp.int32, device=device)
    visible = (rng.random(P) < 0.8).astype(np.int32)
    sm.visible = wp.array(visible, dtype=wp.int32, device=device)
    sm.start = wp.array(start, dtype=wp.int32, device=device)
    cv, cb = TrackKeyframe.chunk_table(start, k_track.TRACK_CHUNK)
    sm.chunk_voxel = wp.array(cv, dtype=wp.int32, device=device)
    sm.chunk_begin = wp.array(cb, dtype=wp.int32, device=device)
    centers = tr.voxels.center.numpy()[rng.integers(0, tr.num_voxels, V)]
    vox = tr.key.voxels_value(V, centers, np.zeros(V + 1, np.int64), np.zeros(1, np.int64))
    poses = {}
    for r, t in (("rot", "shift"), ("trial_rot", "trial_shift"), ("rot_codec", "shift_codec")):
        poses[r], poses[t] = _random_rotations(rng, V, 0.05), rng.normal(0.0, 0.01, (V, 3))
    for r, t in (("rot_prev", "shift_prev"), ("rot_prev2", "shift_prev2")):
        poses[r], poses[t] = _random_rotations(rng, V, 0.05), rng.normal(0.0, 0.01, (V, 3))
    for name, x in poses.items():
        setattr(vox, name, wp.array(x, dtype=wp.mat33d if "rot" in name else wp.vec3d, device=device))
    flags = {n: rng.integers(0, 2, V).astype(np.int32) for n in ("still", "enter", "active")}
    flags["choice"] = rng.integers(0, 3, V).astype(np.int32)
    for name, x in flags.items():
        setattr(vox, name, wp.array(x, dtype=wp.int32, device=device))
    S = dict(point=sm.point.numpy(), ref=sm.ref.numpy(), cam=sm.cam.numpy(), start=start, gid=gid)
    pics = [(tr.buffers.lum[i].numpy(), tr.buffers.grad[i].numpy()) for i in range(len(tr.blur))]
    twin = dict(S=S, pics=pics, rig=_rig_tuple(rig), visible=visible.astype(bool), poses=poses, flags=flags)
    return tr, sm, vox, gauss_vid, twin


def test_chunk_table_hand_built():
    # voxels of 0, 1, 16, 17 and 33 samples at TRACK_CHUNK 16: none, one, one, two (16 + 1) and three (16 + 16 + 1)
    # chunks, in voxel order, each beginning at its voxel's start plus whole chunks
    start = np.array([0, 0, 1, 17, 34, 67])
    cv, cb = TrackKeyframe.chunk_table(start, 16)
    np.testing.assert_array_equal(cv, [1, 2, 3, 3, 4, 4, 4])
    np.testing.assert_array_equal(cb, [0, 1, 17, 33, 34, 50, 66])
    np.testing.assert_array_equal(np.stack(chunk_table_reference(start, 16)), np.stack([cv, cb]))
    cv, cb = TrackKeyframe.chunk_table(np.zeros(4, np.int64), 16)  # no samples at all: no chunk
    assert len(cv) == len(cb) == 0


def test_chunked_passes_match_their_twin(device, rng):
    # fresh random poses and visibility over SEGMENTS' hand-built voxels: per voxel, the chunks' fixed-point sums
    # equal the float64 twin's serial sums over its whole segment (normal equations at the current pose for the
    # entered voxels and at the trial pose for the active ones; the three start candidates of the voxels not held;
    # the guard's three poses of the entered voxels): costs, samples and squares to 1e-9 relative, the normal
    # equations to the float32 gradient's 1e-5; voxels that take no part keep zero sums
    tr, sm, vox, _, tw = _chunked_scene(device, rng)
    frame, lever = tr.buffers.frame_value(-1, True), SCALE
    K, V, huber = len(sm.chunk_voxel), len(SEGMENTS), tr.buffers.huber
    P, F = tw["poses"], tw["flags"]
    S, pics, rig, vis = tw["S"], tw["pics"], tw["rig"], tw["visible"]
    center = vox.center.numpy()

    def twin(v, R, t, jac):
        return voxel_system_reference(S, v, R, t, center[v], -1, pics, rig, huber, lever, jac, vis)

    for at_current, on, (r, t) in ((1, F["enter"], ("rot", "shift")), (0, F["active"], ("trial_rot", "trial_shift"))):
        wp.launch(k_track.track_chunk_systems, dim=K, inputs=[sm, tr.rig, frame, vox, lever, at_current], device=device)
        got = fixed_sums_reference(vox.sums.numpy(), lever)
        vox.sums.zero_()
        for v in range(V):
            A, g, cost, n, sq = twin(v, P[r][v], P[t][v], True) if on[v] else (np.zeros((6, 6)), np.zeros(6), 0, 0, 0)
            want = np.concatenate([A[np.triu_indices(6)], g, [cost, n, sq]])
            # the Jacobian's gradient is read bilinearly in float32 on the device, in float64 by the twin: 1e-5
            tol = 1e-5 * (1.0 + np.abs(want[:27]).max())
            np.testing.assert_allclose(got[v, :27], want[:27], rtol=1e-5, atol=tol)
            np.testing.assert_allclose(got[v, 27:], want[27:], rtol=1e-9, atol=1e-15)
    ident = (np.eye(3), np.zeros(3))
    for mode, hold in ((k_track.START_POSES, 1), (k_track.GUARD_POSES, 0)):
        wp.launch(k_track.track_chunk_costs, dim=K, inputs=[sm, tr.rig, frame, vox, mode, hold, 1], device=device)
        got = fixed_sums_reference(vox.sums.numpy(), lever, poses=3)
        vox.sums.zero_()
        for v in range(V):
            vel = (
                P["rot_prev"][v] @ P["rot_prev2"][v].T @ P["rot_prev"][v],
                2 * P["shift_prev"][v] - P["shift_prev2"][v],
            )
            codec = (P["rot_codec"][v], P["shift_codec"][v])
            cur = (P["rot"][v], P["shift"][v])
            on = not F["still"][v] if mode == k_track.START_POSES else F["enter"][v]
            want = np.zeros(9)
            if on:
                cands = (vel, codec, ident) if mode == k_track.START_POSES else (cur, ident, codec)
                want = np.concatenate([twin(v, R, t, False)[2:] for R, t in cands])
            np.testing.assert_allclose(got[v], want, rtol=1e-9, atol=1e-15)


def test_chunked_attribution_matches_its_twin(device, rng):
    # RUNS' owners (runs spanning chunk boundaries): per Gaussian of a tracked voxel (choice 2), its own samples'
    # costs at the tracked pose and at staying put, summed over its chunks, decide as the twin's serial sums do; the
    # per-Gaussian sums are cleared once read (zero for the next frame)
    tr, sm, vox, gauss_vid, tw = _chunked_scene(device, rng)
    frame, K = tr.buffers.frame_value(-1, True), len(sm.chunk_voxel)
    N = len(gauss_vid)
    gsums = wp.zeros((N, 6), dtype=wp.int64, device=device)
    stay = wp.zeros(N, dtype=wp.int32, device=device)
    wp.launch(k_track.track_chunk_attribute, dim=K, inputs=[sm, tr.rig, frame, vox, gsums], device=device)
    raw = gsums.numpy().copy()
    gv = wp.array(gauss_vid, dtype=wp.int32, device=device)
    wp.launch(k_track.track_attribute_decide, dim=N, inputs=[gv, vox, gsums, stay], device=device)
    want = np.zeros(N, np.int32)
    P, choice = tw["poses"], tw["flags"]["choice"]
    center = vox.center.numpy()
    for v in np.nonzero(choice == 2)[0]:
        _attribute(
            tw["S"],
            v,
            P["rot"][v],
            P["shift"][v],
            center[v],
            tw["pics"],
            tw["rig"],
            tr.buffers.huber,
            tw["visible"],
            want,
        )
    np.testing.assert_array_equal(stay.numpy(), want)
    assert (raw[choice[gauss_vid] != 2] == 0).all() and not gsums.numpy().any()


def test_unseen_donors_match_their_twin(rng):
    # random occupied cells of a 5^3 grid (a third without samples) with centroids inside their cells: the vectorised
    # table equals the brute-force twin exactly; edge cases: no voxel with samples (all -1), a voxel two cells away
    # (no donor), a tie in distance (the lower id), a voxel with samples (-1)
    for _ in range(5):
        cells = rng.permutation(np.stack(np.meshgrid(*[np.arange(5)] * 3, indexing="ij"), -1).reshape(-1, 3))[:60]
        centers = (cells + rng.uniform(0.05, 0.95, cells.shape)) * 0.1
        counts = np.where(rng.uniform(size=60) < 0.33, 0, rng.integers(1, 50, 60))
        np.testing.assert_array_equal(
            unseen_donors(cells, centers, counts), unseen_donors_reference(cells, centers, counts)
        )
    np.testing.assert_array_equal(unseen_donors(cells, centers, np.zeros(60, int)), np.full(60, -1))
    cells = np.array([[0, 0, 0], [2, 0, 0], [1, 1, 0], [1, -1, 0], [1, 0, 0]])
    centers = cells + 0.5
    counts = np.array([3, 0, 5, 5, 0])
    # voxel 1: its neighbours 2, 3 (tie at sqrt(2)) and 4 (no samples): 2; voxel 4: 0, 2, 3 at 1 (tie): 0
    np.testing.assert_array_equal(unseen_donors(cells, centers, counts), [-1, 2, -1, -1, 0])
    np.testing.assert_array_equal(unseen_donors_reference(cells, centers, counts), [-1, 2, -1, -1, 0])
    far = np.array([[0, 0, 0], [2, 0, 0]])
    np.testing.assert_array_equal(unseen_donors(far, far + 0.5, np.array([1, 0])), [-1, -1])
