"""Order-independent accumulation (issue 32): the fixed-point sums of kernels/fixed_point.py against math.fsum, and the
voxel update giving the same Gaussians bit for bit whatever order its inputs arrive in.

On CUDA the order of float atomics changes from run to run; on the CPU device Warp runs a launch's threads in index
order, so a permutation of the inputs is the CPU's stand-in for another CUDA schedule: with float atomics it changes
the last bits of the moments (and, through a discrete choice, a Gaussian by centimetres), with fixed point nothing.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from codgs_warp.config import UpdateConfig
from codgs_warp.kernels import fixed_point as kf
from codgs_warp.motion import MotionUpdater
from tests.test_motion import make_rig, plane_gaussians, plane_hits, plane_motion_vectors, project


@wp.kernel
def _add_terms(
    x: wp.array(dtype=wp.float64), row: wp.array(dtype=wp.int32), unit: wp.float64, acc: wp.array2d(dtype=wp.int64)
):
    i = wp.tid()
    kf.fixed_add(acc, row[i], 0, x[i], unit)


@wp.kernel
def _read_sums(acc: wp.array2d(dtype=wp.int64), unit: wp.float64, out: wp.array(dtype=wp.float64)):
    r = wp.tid()
    out[r] = kf.fixed_value(acc, r, 0, unit)


def _fixed_sums(x, row, rows, unit, device):
    acc = wp.zeros((rows, 2), dtype=wp.int64, device=device)
    wp.launch(
        _add_terms,
        dim=len(x),
        inputs=[wp.array(x, dtype=wp.float64, device=device), wp.array(row, dtype=wp.int32, device=device), unit],
        outputs=[acc],
        device=device,
    )
    out = wp.zeros(rows, dtype=wp.float64, device=device)
    wp.launch(_read_sums, dim=rows, inputs=[acc, unit], outputs=[out], device=device)
    return acc.numpy(), out.numpy()


@pytest.mark.parametrize("unit", [1e-3, 1.0, 1e3])  # a mm-, m- and km-scale voxel
def test_fixed_point_sums_match_fsum_in_any_order(device, rng, unit):
    # fresh random terms over 8 decades of magnitude (1e-6 to 50 voxel sizes), both signs, 8 sums: the words are the
    # same integers in any order, and each sum is within N u 2^-57 (the per-term rounding) + 4 ulps (the read-back) of
    # math.fsum of the float64 terms
    n, rows = 4000, 8
    x = np.exp(rng.uniform(np.log(1e-6), np.log(50.0), n)) * rng.choice([-1.0, 1.0], n) * unit
    row = rng.integers(0, rows, n).astype(np.int32)
    acc, got = _fixed_sums(x, row, rows, unit, device)
    perm = rng.permutation(n)
    acc_p, got_p = _fixed_sums(x[perm], row[perm], rows, unit, device)
    np.testing.assert_array_equal(acc_p, acc)
    np.testing.assert_array_equal(got_p, got)
    for r in range(rows):
        terms = x[row == r]
        want = math.fsum(terms)
        bound = len(terms) * unit * 2.0**-57 + 4 * np.finfo(np.float64).eps * np.abs(terms).sum()
        assert abs(got[r] - want) <= bound, (r, got[r], want, bound)


def test_fixed_point_sums_hand_built(device):
    u = 0.05
    q = u * 2.0 ** -(kf.HI_BITS + kf.LO_BITS)  # the quantum
    cases = [
        ([0.0], 0.0),  # nothing added: both words stay 0
        ([3.0 * u, -3.0 * u], 0.0),  # exact cancellation: hi words cancel, lo words are 0
        ([1e-30], 0.0),  # below half a quantum: rounds to 0
        ([-1e-30], 0.0),  # just below 0: hi = -1, lo = 2^32 (a carry): the sum is still exactly 0
        ([7 * q, -2 * q], 5 * q),  # whole quanta are exact
        ([0.1 * u] * 10, math.fsum([0.1 * u] * 10)),  # 0.1 u is no binary fraction: within one quantum per term
        ([-(2.0**30) * u, 2.0**30 * u], 0.0),  # near the range's edge (|x / u| 2^24 = 2^54): cancels exactly
    ]
    for terms, want in cases:
        x = np.asarray(terms, np.float64)
        _, got = _fixed_sums(x, np.zeros(len(x), np.int32), 1, u, device)
        assert abs(got[0] - want) <= len(x) * q + 2 * np.finfo(np.float64).eps * abs(want), (terms, got[0], want)


def _plane_vectors(rig, rng, t, edge=0.5, noise_px=0.1):
    """Per camera, block vectors of a plane whose part x > ``edge`` slid by ``t``, with ``noise_px`` of noise."""
    mv = []
    for c, m in enumerate(plane_motion_vectors(rig, np.eye(3), np.zeros(3), block=8)):
        _, X = plane_hits(rig, c, m.dst)
        src = m.dst.astype(np.float64).copy()
        mov = X[:, 0] > edge + t[0]
        src[mov] = project(rig, c, X[mov] - t) + rng.normal(0, noise_px, (int(mov.sum()), 2))
        mv.append(SimpleNamespace(dst=m.dst, src=src.astype(np.float32), size=m.size))
    return mv


def _anchored_steps(cfg, rig, frames):
    g = plane_gaussians(24, device="cpu", rng=np.random.default_rng(3))
    up = MotionUpdater(cfg, rig, device="cpu")
    up.set_keyframe(g)
    for mv in frames:
        up.step(g, mv)
    return g.means_numpy(), g.quats_numpy()


@pytest.mark.parametrize("preset", ["light", "refine", "paper"])
def test_voxel_update_does_not_depend_on_the_order_of_its_inputs(rng, preset):
    # two frames of a plane whose quarter slides, every camera's blocks streamed in their order and in a random
    # permutation (so every correspondence, voxel insert and atomic sum comes in another order): the Gaussians are
    # the same bit for bit. "light": the anchored update with per-Gaussian votes, scores and corrections (the light
    # preset's knobs at the plane's scale); "refine": light with two robust refinement passes of the ray fit; "paper":
    # the paper's update (lift at the depth of G(t-1), Kabsch)
    if preset in ("light", "refine"):
        cfg = UpdateConfig(
            anchor="keyframe",
            scales_m=(2.0, 0.25, 0.125),
            tau_obs="fixed",
            tau_min=6,
            tau_0=6,
            samples_per_block=4,
            significance=None,
            static_vote=0.5,
            static_vote_by="gaussian",
            rule="own",
            gaussian_prior=4.0,
            refine_passes=2 if preset == "refine" else 0,
            robust_k=2.0 if preset == "refine" else None,
        )
    else:
        cfg = UpdateConfig(scales_m=(0.5, 0.25), tau_obs="fixed", tau_min=6, tau_0=6, fit="kabsch", significance=None)
    rig = make_rig(5)
    frames = [_plane_vectors(rig, rng, np.array([0.02 * k, 0.0, 0.0])) for k in (1, 2)]
    shuffled = []
    for mv in frames:
        shuffled.append([])
        for m in mv:
            p = rng.permutation(len(m.dst))
            shuffled[-1].append(SimpleNamespace(dst=m.dst[p], src=m.src[p], size=m.size[p]))
    means, quats = _anchored_steps(cfg, rig, frames)
    means_p, quats_p = _anchored_steps(cfg, rig, shuffled)
    g0 = plane_gaussians(24, device="cpu", rng=np.random.default_rng(3)).means_numpy()
    assert np.any(means != g0)  # the update moved something
    np.testing.assert_array_equal(means_p, means)
    np.testing.assert_array_equal(quats_p, quats)


def test_tracker_does_not_depend_on_the_order_its_chunks_run_in(rng):
    # the photometric tracker (kernels/track.py) streams two frames of a sliding box twice, the second time with its
    # chunk table permuted (every chunk's fixed-point sums arrive at its voxel in another order, the CPU's stand-in
    # for another CUDA schedule): the voxels' transforms, choices, statistics and the Gaussians are the same bit for bit
    from codgs_warp.rendering import Rasterizer
    from tests.test_photo import moved, pictures, plane_gaussians, plane_rig
    from tests.test_track import CFG, tracker_for

    rig, rast = plane_rig(), Rasterizer("cpu")
    g = plane_gaussians("cpu")
    key_pics = pictures(rast, g, rig)
    frames = [pictures(rast, moved(g, np.array([0.012, -0.008, 0.0]) * f), rig) for f in (1, 2)]
    out = []
    for permute in (False, True):
        tr = tracker_for("cpu", CFG, rig, g, key_pics, rast)
        if permute:
            p = rng.permutation(tr.key.num_chunks)
            sm = tr.samples
            sm.chunk_voxel = wp.array(sm.chunk_voxel.numpy()[p], dtype=wp.int32, device="cpu")
            sm.chunk_begin = wp.array(sm.chunk_begin.numpy()[p], dtype=wp.int32, device="cpu")
        state, got = g.copy(), []
        for imgs in frames:
            stats = tr.track(state, imgs, render_depth=lambda m: rast.render(m, rig, mode="depth").depth)
            v = tr.voxels
            got.append([v.rot.numpy(), v.shift.numpy(), v.choice.numpy(), v.stats.numpy(), tr.stay.numpy()])
            got[-1] += [state.means_numpy().copy(), state.quats_numpy().copy()]
        assert stats.voxels_refined > 0
        out.append(got)
    for a, b in zip(out[0], out[1], strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
