"""Odd motion-vector frames fed straight to MotionUpdater.step on the tiny scene: vectors far outside the frame,
P-frames of intra blocks only, all-background depth, NaN/Inf vectors. The Gaussians stay finite with unit
quaternions, and where there is no usable evidence they do not move."""

from __future__ import annotations

import numpy as np
import pytest
from robustness_cli import assert_finite_gaussians
from robustness_corpus import FakeMotion, far_outside_motions, nan_motions, no_motions, shifted_motions

from codgs_warp.config import UpdateConfig
from codgs_warp.io import open_dataset
from codgs_warp.motion import MotionUpdater


@pytest.fixture(scope="module")
def scene(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    return ds, ds.load_keyframe(0, device="cpu")


def _updater(ds, preset="light"):
    return MotionUpdater(UpdateConfig.from_spec(preset), ds.train, device="cpu")


ROBUST = "medium:refine_passes=2;robust_k=2.0"
"""The robust refinement passes of the ray fit (heavy's until it took the guard on every pixel)."""


@pytest.mark.parametrize("preset", ["light", "heavy", ROBUST])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_far_outside_vectors(scene, preset, seed):
    ds, key = scene
    g = key.copy()
    before = g.means_numpy().copy()
    stats = _updater(ds, preset).step(g, far_outside_motions(ds.train.count, ds.train.width, ds.train.height, seed))
    assert_finite_gaussians(g, "far-outside MVs")
    # sources off the image read no depth: nothing lifts, nothing may move far
    assert np.abs(g.means_numpy() - before).max() < 0.5, stats


def test_all_intra_p_frame(scene):
    ds, key = scene
    g = key.copy()
    before_m, before_q = g.means_numpy().copy(), g.quats_numpy().copy()
    upd = _updater(ds)
    stats = upd.step(g, no_motions(ds.train.count))
    assert stats.samples == 0 and stats.correspondences == 0
    np.testing.assert_array_equal(g.means_numpy(), before_m)
    np.testing.assert_array_equal(g.quats_numpy(), before_q)
    # and the updater is still usable after an empty frame
    upd.step(g, shifted_motions(ds.train.count, ds.train.width, ds.train.height))
    assert_finite_gaussians(g, "after an empty frame")


def test_some_cameras_without_vectors(scene):
    ds, key = scene
    g = key.copy()
    ms = shifted_motions(ds.train.count, ds.train.width, ds.train.height)
    ms[0] = no_motions(1)[0]
    ms[3] = no_motions(1)[0]
    _updater(ds).step(g, ms)
    assert_finite_gaussians(g, "partial intra")


def test_all_background_depth(scene):
    """Depth 0 / alpha 0 everywhere (no Gaussian in any view): no correspondence, no motion."""
    ds, key = scene
    g = key.copy()
    before = g.means_numpy().copy()
    C, H, W = ds.train.count, ds.train.height, ds.train.width
    zeros = np.zeros((C, H, W), np.float32)
    stats = _updater(ds).step_with_depth(g, shifted_motions(C, W, H, (3.0, 1.0)), zeros, zeros)
    assert stats.correspondences == 0
    np.testing.assert_array_equal(g.means_numpy(), before)


def test_scene_behind_every_camera(scene):
    """The keyframe is measured, then the Gaussians are moved 1 km away: every depth sample the render gives is
    background; step leaves them where they are, finite."""
    ds, key = scene
    upd = _updater(ds)
    upd.set_keyframe(key)
    far = key.copy()
    m = far.means_numpy() + np.float32(1000.0)
    import warp as wp

    far.means.assign(wp.array(m, dtype=wp.vec3, device="cpu"))
    stats = upd.step(far, shifted_motions(ds.train.count, ds.train.width, ds.train.height))
    assert stats.correspondences == 0
    np.testing.assert_array_equal(far.means_numpy(), m)


def test_nonfinite_vectors(scene):
    """NaN/Inf in dst/src (a broken MV source): the update must refuse them by name or ignore them, never write
    NaN into the Gaussians."""
    ds, key = scene
    g = key.copy()
    try:
        _updater(ds).step(g, nan_motions(ds.train.count, ds.train.width, ds.train.height))
    except ValueError as e:
        assert "finite" in str(e) or "NaN" in str(e), e
        return
    assert_finite_gaussians(g, "NaN MVs")


def test_wrong_camera_count_and_shapes(scene):
    ds, key = scene
    g = key.copy()
    upd = _updater(ds)
    with pytest.raises(ValueError, match="cameras"):
        upd.step(g, shifted_motions(ds.train.count - 1, ds.train.width, ds.train.height))
    bad = shifted_motions(ds.train.count, ds.train.width, ds.train.height)
    bad[2] = FakeMotion(bad[2].dst, bad[2].src[:-1], bad[2].size)
    with pytest.raises(ValueError, match="camera 2"):
        upd.step(g, bad)
    bad = shifted_motions(ds.train.count, ds.train.width, ds.train.height)
    bad[1].size[0] = 0
    with pytest.raises(ValueError, match="block sizes"):
        upd.step(g, bad)


def test_huge_blocks(scene):
    """Blocks claiming 4096x4096 pixels (a damaged size field): a bounded number of samples, finite result."""
    ds, key = scene
    g = key.copy()
    ms = shifted_motions(ds.train.count, ds.train.width, ds.train.height)
    for m in ms:
        m.size[:] = 4096
    _updater(ds).step(g, ms)
    assert_finite_gaussians(g, "huge blocks")


@pytest.mark.parametrize("case", ["nan_depth", "inf_depth", "negative_depth", "huge_depth", "nan_alpha"])
def test_nonfinite_or_negative_depth(scene, case):
    """A depth render gone wrong (NaN/Inf, negative, 1e30, NaN alpha) lifts nothing: no correspondence, no motion."""
    ds, key = scene
    g = key.copy()
    before = g.means_numpy().copy()
    C, H, W = ds.train.count, ds.train.height, ds.train.width
    value, a = {
        "nan_depth": (np.nan, 1.0),
        "inf_depth": (np.inf, 1.0),
        "negative_depth": (-3.0, 1.0),
        "huge_depth": (1e30, 1.0),
        "nan_alpha": (4.0, np.nan),
    }[case]
    depth, alpha = np.full((C, H, W), value, np.float32), np.full((C, H, W), a, np.float32)
    stats = _updater(ds, "medium").step_with_depth(g, shifted_motions(C, W, H, (3.0, 0.0)), depth, alpha)
    assert stats.correspondences == 0
    np.testing.assert_array_equal(g.means_numpy(), before)


@pytest.mark.parametrize("case", ["collapsed", "single"])
def test_degenerate_keyframe(scene, case):
    """A keyframe whose Gaussians all sit at one point (scene length scale 1e-6 m), or a single Gaussian."""
    import warp as wp

    from codgs_warp.gaussians import Gaussians

    ds, key = scene
    if case == "collapsed":
        g = key.copy()
        g.means.assign(wp.array(np.zeros((g.count, 3), np.float32), dtype=wp.vec3, device="cpu"))
    else:
        g = Gaussians.from_arrays(
            means=[[0.0, 0.0, 1.0]],
            quats=[[1, 0, 0, 0]],
            scales=[[0.05] * 3],
            opacities=[0.9],
            colors=[[1, 0, 0]],
            device="cpu",
        )
    _updater(ds, ROBUST).step(g, shifted_motions(ds.train.count, ds.train.width, ds.train.height, (3.0, 0.0)))
    assert_finite_gaussians(g, case)
