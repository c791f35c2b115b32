"""The tracker's per-frame chunk list (kernels/track_schedule.py, ``update_state.TrackSchedule``) against its NumPy
twin, and the guarantee it exists for: the tracker's output does not change by a bit when its passes launch over the
list instead of the GOP's whole chunk table, while the threads launched follow the voxels that can enter.

Tolerances: the lists are integers and compared exactly; the occlusion test is a comparison per sample and compared
exactly (the twin projects in float64 as the kernel does); the tracker's output is compared bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp
from reference_photo import _project
from reference_track import chunk_table_reference
from test_photo import moved, pictures, plane_gaussians, plane_rig
from test_track import CFG, _chunked_scene, tracker_for

import codgs_warp.track as track_module
from codgs_warp.kernels import track as k_track
from codgs_warp.kernels import track_schedule as k_schedule
from codgs_warp.photo import DepthProbe
from codgs_warp.rendering import Rasterizer
from codgs_warp.update_state import TrackKeyframe, TrackSchedule

CHUNK = k_track.TRACK_CHUNK


def schedule_reference(start, still, hold):
    """(chunk_voxel, chunk_begin) of this frame's list by a plain loop: the GOP's chunk table (voxel ``v``'s segment
    ``start[v]`` .. ``start[v + 1]`` - 1 in chunks of TRACK_CHUNK) restricted to the voxels not held (``hold`` and
    ``still[v]``), in table order."""
    cv, cb = chunk_table_reference(start, CHUNK)
    keep = np.array([not (hold and still[v]) for v in cv], bool)
    return cv[keep], cb[keep]


def _listed(device, segments, still, hold):
    """The device list of voxels of ``segments`` samples with ``still`` flags: (chunk_voxel, chunk_begin, count)."""
    start = np.concatenate([[0], np.cumsum(segments)]).astype(np.int32)
    sm = k_track.TrackSamples()
    sm.start = wp.array(start, dtype=wp.int32, device=device)
    vox = k_track.TrackVoxels()
    vox.still = wp.array(np.asarray(still, np.int32), dtype=wp.int32, device=device)
    K = len(TrackKeyframe.chunk_table(start, CHUNK)[0])
    sched = TrackSchedule(sm, len(segments), K, device)
    sched.build(vox, hold)
    n = sched.read_count()
    return sched.samples.chunk_voxel.numpy()[:n], sched.samples.chunk_begin.numpy()[:n], n, start


@pytest.mark.parametrize(
    "segments, still",
    [
        ((5, 9, 0, 33), (1, 1, 1, 1)),  # no voxel can enter: an empty list
        ((0,), (0,)),  # one voxel without samples: no chunk
        ((1,), (0,)),  # one sample: one chunk
        ((16,), (0,)),  # one full chunk
        ((17,), (0,)),  # a full chunk and one sample
        ((0, 1, 16, 17, 45, 3, 0, 33), (0,) * 8),  # every voxel can enter: the whole table
        ((0, 1, 16, 17, 45, 3, 0, 33), (1, 0, 1, 0, 0, 1, 0, 1)),
    ],
)
def test_schedule_hand_built(device, segments, still):
    # the hand-built cases, hold on and off (off: every voxel listed whatever its still flag)
    for hold in (True, False):
        cv, cb, n, start = _listed(device, segments, still, hold)
        want_v, want_b = schedule_reference(start, still, hold)
        assert n == len(want_v)
        np.testing.assert_array_equal(cv, want_v)
        np.testing.assert_array_equal(cb, want_b)
    if not any(still):  # nothing held: the list is the GOP's own table
        np.testing.assert_array_equal(np.stack(TrackKeyframe.chunk_table(start, CHUNK)), np.stack([cv, cb]))


def test_schedule_matches_its_twin_on_random_voxels(device, rng):
    # fresh random segments (many empty, short, exactly 16 / 17, long) and still flags at three densities: the lists
    # equal the twin's exactly, and a rebuild after the flags change lists the new voxels only (nothing stale)
    V = 300
    segments = rng.choice([0, 1, 2, 15, 16, 17, 31, 32, 33, 200], size=V)
    sm = k_track.TrackSamples()
    start = np.concatenate([[0], np.cumsum(segments)]).astype(np.int32)
    sm.start = wp.array(start, dtype=wp.int32, device=device)
    K = len(TrackKeyframe.chunk_table(start, CHUNK)[0])
    sched = TrackSchedule(sm, V, K, device)
    vox = k_track.TrackVoxels()
    for p_still in (0.97, 0.5, 0.0):
        still = (rng.random(V) < p_still).astype(np.int32)
        vox.still = wp.array(still, dtype=wp.int32, device=device)
        sched.build(vox, True)
        n = sched.read_count()
        want_v, want_b = schedule_reference(start, still, True)
        assert n == len(want_v)
        np.testing.assert_array_equal(sched.samples.chunk_voxel.numpy()[:n], want_v)
        np.testing.assert_array_equal(sched.samples.chunk_begin.numpy()[:n], want_b)


def visibility_reference(S, center, rot, shift, enter, depth, rig, tol):
    """The occlusion test per sample (kernels/track.py ``sample_visibility``) by a plain loop in float64: 1 where the
    sample's voxel enters and its moved depth is not behind ``depth`` [C, Hd, Wd] by more than ``tol`` of it."""
    Ks, Vm, W, H, near, _ = rig
    Hd, Wd = depth.shape[1:]
    out = np.zeros(len(S["cam"]), np.int32)
    for p in range(len(S["cam"])):
        v, cam = S["vid"][p], S["cam"][p]
        if not enter[v]:
            continue
        u, z, _ = _project(Ks[cam], Vm[cam], center[v] + shift[v] + rot[v] @ (S["point"][p] - center[v]))
        if u is None or z <= near:
            continue
        dx = int(np.clip(math.floor(u[0] * Wd / W), 0, Wd - 1))
        dy = int(np.clip(math.floor(u[1] * Hd / H), 0, Hd - 1))
        D = float(depth[cam, dy, dx])
        out[p] = 0 if (D > 0 and z > D * (1 + tol)) else 1
    return out


def test_chunk_visibility_matches_its_twin(device, rng):
    # hand-built voxels (0, 1, 16, 17, 45, 3, 0, 33 samples), random poses, enter and still flags, and a random depth
    # map around the samples' depths (a fifth of it empty): on the listed chunks every sample's test equals the twin's;
    # the samples of voxels not listed keep the value they had (no pass reads it: their voxels do not enter)
    tr, sm, vox, gauss_vid, tw = _chunked_scene(device, rng)
    V = len(tw["flags"]["still"])
    S = dict(tw["S"], vid=gauss_vid[tw["S"]["gid"]])
    C, Hd, Wd = len(tr.cameras), 24, 40
    depth = rng.uniform(0.5, 2.0, (C, Hd, Wd)).astype(np.float32) * (rng.random((C, Hd, Wd)) > 0.2)
    before = sm.visible.numpy().copy()
    K = len(sm.chunk_voxel)
    sched = TrackSchedule(sm, V, K, device)
    sched.build(vox, True)
    n = sched.read_count()
    tol = 0.03
    wp.launch(
        k_schedule.track_chunk_visibility,
        dim=n,
        inputs=[sched.samples, tr.rig, vox, wp.array(depth, dtype=wp.float32, device=device), wp.float64(tol)],
        device=device,
    )
    got = sm.visible.numpy()
    P = tw["poses"]
    enter = tw["flags"]["enter"].astype(bool)
    want = visibility_reference(S, vox.center.numpy(), P["rot"], P["shift"], enter, depth, tw["rig"], tol)
    listed = ~tw["flags"]["still"].astype(bool)[S["vid"]]
    np.testing.assert_array_equal(got[listed], want[listed])
    np.testing.assert_array_equal(got[~listed], before[~listed])
    # the per-sample kernel over every sample gives the same tests on the listed samples (and 0 on the others)
    wp.launch(
        k_track.track_visibility,
        dim=len(got),
        inputs=[sm, tr.rig, vox, wp.array(depth, dtype=wp.float32, device=device), wp.float64(tol)],
        device=device,
    )
    np.testing.assert_array_equal(sm.visible.numpy(), want)


def _two_frames(device, monkeypatch, full: bool, hold: bool, probe: bool = False):
    """Two tracked P-frames of the plane scene's box sliding (the codec fit 60 % of the way), the passes over the
    frame's list or (``full``) over the GOP's whole chunk table, the occlusion test on a whole depth render or
    (``probe``) on the depth sampled at the pixels it reads: the Gaussians, the voxels' state and the stats."""
    if full:
        monkeypatch.setattr(track_module, "listed_chunks", lambda key: (key.samples, key.num_chunks))
    cfg = CFG.with_(track_hold=hold)
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    tr = tracker_for(device, cfg, rig, g, pictures(rast, g, rig), rast)
    dr = Rasterizer(device)
    state, out = g.copy(), []
    for f in (1, 2):
        truth = np.array([0.012, -0.008, 0.0]) * f
        codec = moved(state, 0.6 * np.array([0.012, -0.008, 0.0]))
        imgs = pictures(rast, moved(g, truth), rig)
        if probe:
            sampler = DepthProbe(
                lambda m, p, c: dr.sample_depth(m, rig, p, c, tiles_only=True).depth, rig.width, rig.height
            )
            stats = tr.track(codec, imgs, render_depth=sampler)
        else:
            stats = tr.track(codec, imgs, render_depth=lambda m: dr.render(m, rig, mode="depth").depth)
        v = tr.voxels
        out.append(
            [codec.means_numpy(), codec.quats_numpy(), v.rot.numpy(), v.shift.numpy(), v.choice.numpy()]
            + [v.stats.numpy(), tr.stay.numpy(), stats]
        )
        state = codec
    monkeypatch.undo()
    return out, tr


@pytest.mark.parametrize("hold", [True, False])
def test_listed_passes_change_no_bit(device, monkeypatch, hold):
    # the whole tracker, two frames (its state carries), with the occlusion test: launched over the list, every
    # Gaussian, voxel transform, choice, statistic and stay flag equals, bit for bit, the run over the whole table;
    # with the hold on, the list holds only the moving box's voxels' chunks
    got, tr = _two_frames(device, monkeypatch, False, hold)
    want, _ = _two_frames(device, monkeypatch, True, hold)
    for a, b in zip(got, want):
        for x, y in zip(a[:-1], b[:-1]):
            np.testing.assert_array_equal(x, y)
        assert a[-1] == b[-1]
    seg = np.diff(tr.samples.start.numpy())
    still = tr.voxels.still.numpy()[: len(seg)].astype(bool)
    listed = ((seg + CHUNK - 1) // CHUNK)[~still if hold else np.ones_like(still)].sum()
    assert tr.key.schedule.count == listed
    if hold:
        assert 0 < tr.key.schedule.count < tr.key.num_chunks


@pytest.mark.parametrize("hold", [True, False])
def test_depth_probe_changes_no_bit(device, monkeypatch, hold):
    # the occlusion test on the depth sampled at the pixel centres it reads (TRACK_CHUNK points per listed chunk)
    # against the test on a whole render of every camera: the whole tracker's output, two frames, bit for bit
    got, _ = _two_frames(device, monkeypatch, False, hold, probe=True)
    want, _ = _two_frames(device, monkeypatch, False, hold)
    for a, b in zip(got, want):
        for x, y in zip(a[:-1], b[:-1]):
            np.testing.assert_array_equal(x, y)
        assert a[-1] == b[-1]


def test_sample_depth_is_the_render_bit_for_bit(device):
    # what the probe relies on: Rasterizer.sample_depth at every pixel centre of the plane scene's cameras equals the
    # depth render exactly (tests/test_render.py pins it at 1e-6 on random scenes)
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    full = rast.render(g, rig, mode="depth").depth.numpy()
    C, H, W = full.shape
    cc, ii, jj = np.meshgrid(np.arange(C), np.arange(H), np.arange(W), indexing="ij")
    pts = np.stack([jj.ravel() + 0.5, ii.ravel() + 0.5], 1)
    got = Rasterizer(device).sample_depth(g, rig, pts, cc.ravel()).depth.numpy()
    np.testing.assert_array_equal(got, full.ravel())


def test_depth_points_and_sampled_visibility_match_their_twin(device, rng):
    # the probe's two kernels on hand-built voxels with random poses and flags: each listed sample's slot holds the
    # centre of the depth-map pixel its test reads (or camera -1), and the test against the depth map read at those
    # slots equals the twin's on the whole map (exact)
    tr, sm, vox, gauss_vid, tw = _chunked_scene(device, rng)
    V = len(tw["flags"]["still"])
    S = dict(tw["S"], vid=gauss_vid[tw["S"]["gid"]])
    C, Hd, Wd = len(tr.cameras), 24, 40
    dmap = rng.uniform(0.5, 2.0, (C, Hd, Wd)).astype(np.float32) * (rng.random((C, Hd, Wd)) > 0.2)
    sched = TrackSchedule(sm, V, len(sm.chunk_voxel), device)
    sched.build(vox, True)
    n = sched.read_count()
    pts, cams = sched.points[: n * CHUNK], sched.camera_index[: n * CHUNK]
    wp.launch(
        k_schedule.track_chunk_depth_points,
        dim=n,
        inputs=[sched.samples, tr.rig, vox, Wd, Hd, pts, cams],
        device=device,
    )
    u, c = pts.numpy(), cams.numpy()
    ok = c >= 0
    assert ok.any() and np.all((u[ok] % 1.0) == 0.5)
    slots = np.zeros(n * CHUNK, np.float32)
    slots[ok] = dmap[c[ok], u[ok, 1].astype(int), u[ok, 0].astype(int)]
    wp.launch(
        k_schedule.track_chunk_visibility_at,
        dim=n,
        inputs=[sched.samples, tr.rig, vox, Wd, Hd, wp.array(slots, dtype=wp.float32, device=device), wp.float64(0.03)],
        device=device,
    )
    P, enter = tw["poses"], tw["flags"]["enter"].astype(bool)
    want = visibility_reference(S, vox.center.numpy(), P["rot"], P["shift"], enter, dmap, tw["rig"], 0.03)
    listed = ~tw["flags"]["still"].astype(bool)[S["vid"]]
    np.testing.assert_array_equal(sm.visible.numpy()[listed], want[listed])
    # a slot's camera: -1 past its chunk's end and for a voxel that does not enter; else the sample's own, or -1 for a
    # point behind the near plane (then not visible)
    cv, cb = sched.samples.chunk_voxel.numpy()[:n], sched.samples.chunk_begin.numpy()[:n]
    start = tw["S"]["start"]
    for k in range(n):
        for i in range(CHUNK):
            p, got = cb[k] + i, c[k * CHUNK + i]
            if p >= start[cv[k] + 1] or not enter[cv[k]]:
                assert got == -1
            else:
                assert got == tw["S"]["cam"][p] or (got == -1 and want[p] == 0)


def test_nothing_can_enter_renders_nothing(device):
    # hold on and a codec fit that left every Gaussian still: the list is empty, and the occlusion render is not
    # called (nothing could read it); the Gaussians stay bit for bit
    rig, rast = plane_rig(), Rasterizer(device)
    g = plane_gaussians(device)
    imgs = pictures(rast, g, rig)
    tr = tracker_for(device, CFG.with_(track_hold=True), rig, g, imgs, rast)
    calls = []
    state = g.copy()
    tr.track(state, pictures(rast, moved(g, (0.01, 0.0, 0.0)), rig), render_depth=lambda m: calls.append(m))
    assert tr.key.schedule.count == 0 and not calls
    np.testing.assert_array_equal(state.means_numpy(), g.means_numpy())
