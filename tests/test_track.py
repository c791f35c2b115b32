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
from reference_track import apply_reference, level_pictures_reference, track_frame_reference
from test_photo import BOX, moved, pictures, plane_gaussians, plane_rig

from codgs_warp.config import UpdateConfig
from codgs_warp.gaussians import Gaussians
from codgs_warp.rendering import Rasterizer
from codgs_warp.track import PhotoTracker, sort_samples_by_voxel

SCALE = 0.2
"""Tracker voxel size of the tests, metres (the 1 m plane scene: 45 voxels)."""
CFG = UpdateConfig.preset("medium-track", track_scale=SCALE, track_hold=False)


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


def test_tracker_matches_its_twin(device):
    # two P-frames of a box sliding 1.2 cm / frame, the codec fit (the input pose) 60 % of the way, with the occlusion
    # test on the depth the tracker renders: per voxel the choice, the transform (1e-6 m / rad: float32 pictures read
    # in float64 by both) and the moved Gaussians (1e-6 m) match the float64 twin; frame 2 checks the state carried
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    tr = tracker_for(device, CFG, rig, g, pictures(rast, g, rig), rast)
    dr = Rasterizer(device)
    state = g.copy()
    km, kq = g.means_numpy().astype(np.float64), g.quats_numpy().astype(np.float64)
    for f in (1, 2):
        truth = np.array([0.012, -0.008, 0.0]) * f
        codec = moved(state, 0.6 * np.array([0.012, -0.008, 0.0]))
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
            S, vox, km, kq, m_in, q_in, pics, _rig_tuple(rig), CFG, SCALE, depth=seen["depth"].numpy()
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
            twin["codec"] if CFG.track.compose else None,
        )
        np.testing.assert_allclose(codec.means_numpy(), m, atol=1e-6)
        np.testing.assert_allclose(codec.quats_numpy(), q, atol=1e-6)
        assert stats.voxels_refined > 0 and not stats.fell_back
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
    ],
)
def test_track_config_is_validated(bad):
    with pytest.raises(ValueError, match="track_"):
        UpdateConfig(**bad)
