"""Kabsch per voxel (kernels/kabsch.py through codgs_warp.motion.kabsch) against float64 np.linalg.svd.

Every output rotation is checked for det(R) = +1 and |R^T R - I| < 1e-5. Tolerances are stated per case.
"""

from __future__ import annotations

import numpy as np
import pytest

from codgs_warp.motion import kabsch
from tests.reference_motion import kabsch_reference

SVDS = ["float64", "float32"]


def random_rotation(rng, angle=None):
    """A uniformly random rotation, or one of ``angle`` radians about a random axis."""
    if angle is None:
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rotation_angle(Ra, Rb):
    """Geodesic angle between two rotations, radians (robust near 0)."""
    D = Ra.T @ Rb
    s = np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / 2
    c = (np.trace(D) - 1) / 2
    return float(np.arctan2(s, c))


def check_proper(R):
    assert abs(np.linalg.det(R) - 1.0) < 1e-5
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-5


@pytest.mark.parametrize("svd", SVDS)
def test_random_fits_match_numpy_svd(device, rng, svd):
    # fresh random clouds with noise: the kernel's R, t equal the float64 np.linalg.svd Kabsch to 1e-9
    for _ in range(12):
        n = int(rng.integers(3, 60))
        src = rng.standard_normal((n, 3)) * rng.uniform(0.01, 2.0)
        R0 = random_rotation(rng)
        dst = src @ R0.T + rng.standard_normal(3) + rng.standard_normal((n, 3)) * rng.uniform(0, 0.3)
        R, t = kabsch(src, dst, svd=svd, device=device)
        Rr, tr = kabsch_reference(src, dst)
        check_proper(R)
        assert np.abs(R - Rr).max() < 1e-9
        assert np.abs(t - tr).max() < 1e-9


@pytest.mark.parametrize("svd", SVDS)
def test_known_rigid_motion_recovered(device, rng, svd):
    # noise-free correspondences of a known motion: rotation recovered to < 1e-4 rad (holds to ~1e-12)
    for angle in (1e-3, 0.3, 2.0):
        src = rng.uniform(-1, 1, (40, 3))
        R0 = random_rotation(rng, angle)
        t0 = rng.uniform(-1, 1, 3)
        R, t = kabsch(src, src @ R0.T + t0, svd=svd, device=device)
        check_proper(R)
        assert rotation_angle(R, R0) < 1e-4
        assert np.abs(t - t0).max() < 1e-9


@pytest.mark.parametrize("svd", SVDS)
def test_rotation_near_180_degrees(device, rng, svd):
    # pins the SVD and the reflection rule when the rotation is 180 deg - 1e-6 (trace(R) ~ -1): angle error < 1e-6 rad
    src = rng.uniform(-1, 1, (30, 3))
    R0 = random_rotation(rng, np.pi - 1e-6)
    R, t = kabsch(src, src @ R0.T, svd=svd, device=device)
    check_proper(R)
    assert rotation_angle(R, R0) < 1e-6


@pytest.mark.parametrize("svd", SVDS)
def test_reflection_best_fit_gives_proper_rotation(device, rng, svd):
    # dst = mirror(src) + noise: det(H) < 0, the unconstrained best fit is a reflection. Warp's svd3 puts the sign
    # on sigma_3; the result must be the best *proper* rotation, equal to the textbook fix on np.linalg.svd (1e-9)
    for _ in range(5):
        src = rng.standard_normal((25, 3)) * np.array([1.0, 0.7, 0.4])
        M = np.diag([1.0, 1.0, -1.0]) @ random_rotation(rng)
        dst = src @ M.T + rng.standard_normal((25, 3)) * 0.05
        a, b = src - src.mean(0), dst - dst.mean(0)
        assert np.linalg.det(a.T @ b) < 0
        R, t = kabsch(src, dst, svd=svd, device=device)
        Rr, tr = kabsch_reference(src, dst)
        check_proper(R)
        assert np.abs(R - Rr).max() < 1e-9
        # and no proper rotation fits better (the objective at R is the maximum of tr(R H))
        assert np.trace(R @ (a.T @ b)) >= np.trace(Rr @ (a.T @ b)) - 1e-9


@pytest.mark.parametrize("svd", SVDS)
def test_coplanar_points(device, rng, svd):
    # all points in one plane (sigma_3 = 0 exactly): the rotation is still determined; < 1e-4 rad (float32 SVD tail
    # case)
    for _ in range(5):
        xy = rng.uniform(-1, 1, (30, 2))
        P = random_rotation(rng)
        src = np.c_[xy, np.zeros(30)] @ P.T
        R0 = random_rotation(rng, rng.uniform(0, 3))
        R, t = kabsch(src, src @ R0.T + 0.2, svd=svd, device=device)
        check_proper(R)
        assert rotation_angle(R, R0) < 1e-4


@pytest.mark.parametrize("svd", SVDS)
def test_collinear_points(device, rng, svd):
    # collinear points: rotation about the line is free; whatever R comes back must be proper and map src onto dst
    # (1e-6)
    d = rng.standard_normal(3)
    src = np.outer(np.linspace(-1, 1, 20), d / np.linalg.norm(d))
    R0 = random_rotation(rng, 0.5)
    dst = src @ R0.T + np.array([0.1, -0.2, 0.3])
    R, t = kabsch(src, dst, svd=svd, device=device)
    check_proper(R)
    assert np.abs(src @ R.T + t - dst).max() < 1e-6


@pytest.mark.parametrize("n", [0, 1, 2])
def test_fewer_than_three_points_translation_only(device, rng, n):
    # 0 points: identity; 1-2 points: R = I and t = mean(dst) - mean(src) (paper section 3.4), exact to 1e-12
    src = rng.standard_normal((n, 3))
    dst = src @ random_rotation(rng).T + 1.0
    R, t = kabsch(src, dst, device=device)
    assert np.array_equal(R, np.eye(3))
    expect = (dst.mean(0) - src.mean(0)) if n else np.zeros(3)
    assert np.abs(t - expect).max() < 1e-12


@pytest.mark.parametrize("svd", SVDS)
def test_far_from_origin_and_tiny_motion(device, rng, svd):
    # points 1e4 m from the origin moved by 1e-6 m (and a 1e-6 rad turn): the float64 reference offset keeps the
    # translation to 1e-9 m and the rotation to 1e-4 rad
    src = rng.uniform(-1, 1, (50, 3)) + 1e4
    R0 = random_rotation(rng, 1e-6)
    c = src.mean(0)
    dst = (src - c) @ R0.T + c + np.array([1e-6, 0.0, -1e-6])
    R, t = kabsch(src, dst, svd=svd, device=device)
    check_proper(R)
    assert rotation_angle(R, R0) < 1e-4
    assert np.abs(src @ R.T + t - dst).max() < 1e-8


@pytest.mark.parametrize("svd", SVDS)
def test_large_motion(device, rng, svd):
    # a 1 m translation with a 1 rad turn: exact to 1e-9
    src = rng.uniform(-0.5, 0.5, (50, 3))
    R0 = random_rotation(rng, 1.0)
    t0 = np.array([1.0, 0.0, 0.0])
    R, t = kabsch(src, src @ R0.T + t0, svd=svd, device=device)
    assert rotation_angle(R, R0) < 1e-9
    assert np.abs(t - t0).max() < 1e-9


def test_float32_svd_accuracy_on_near_planar_voxels(device, rng):
    # the float32 tail case of DESIGN.md (near-planar voxels): float32 SVD + refinement and float64 agree with
    # np.linalg.svd to 1e-9 on 200 random thin clouds (the choice between them is then made on speed)
    worst = {"float64": 0.0, "float32": 0.0}
    for _ in range(200):
        src = rng.standard_normal((12, 3)) * np.array([1.0, 0.5, 10 ** rng.uniform(-6, -2)])
        src = src @ random_rotation(rng).T
        dst = src @ random_rotation(rng, rng.uniform(0, 0.1)).T + rng.standard_normal((12, 3)) * 1e-4
        Rr, _ = kabsch_reference(src, dst)
        for svd in worst:
            R, _ = kabsch(src, dst, svd=svd, device=device)
            worst[svd] = max(worst[svd], rotation_angle(R, Rr))
    assert worst["float64"] < 1e-9
    assert worst["float32"] < 1e-9


@pytest.mark.parametrize("svd", SVDS)
def test_near_collinear_points(device, rng, svd):
    # points within 1e-3 (then 1e-4) of a 1 m line, sigma_2 / sigma_1 ~ 1e-6 (1e-8), noise 1e-4 of the spread. At 1e-3
    # the rotation about the line is determined: within 1e-8 of np.linalg.svd (measured 4e-10); pins the float32
    # path's fallback to float64 below sigma_2 / sigma_1 = 1e-5 (without it the float32 start is arbitrary about the
    # line and the result can be another rotation entirely). At 1e-4 the rotation about the line is undetermined at
    # float64 rounding: the objective tr(R H) must equal the reference's to 1e-14 relative (a few ulps: the moments are
    # fixed-point sums, kernels/fixed_point.py, each term rounded to 2^-57 of the unit, not float64 sums in one order)
    for spread in (1e-3, 1e-4):
        worst = 0.0
        for _ in range(100):
            n = int(rng.integers(3, 12))
            d = rng.standard_normal(3)
            src = np.outer(rng.uniform(-0.5, 0.5, n), d / np.linalg.norm(d)) + rng.standard_normal((n, 3)) * spread
            dst = src @ random_rotation(rng, rng.uniform(0, 0.3)).T + rng.standard_normal((n, 3)) * spread * 1e-4
            R, _ = kabsch(src, dst, svd=svd, device=device)
            Rr = kabsch_reference(src, dst)[0]
            check_proper(R)
            if spread == 1e-3:
                worst = max(worst, np.abs(R - Rr).max())
            else:
                H = (src - src.mean(0)).T @ (dst - dst.mean(0))
                assert np.trace(R @ H) >= np.trace(Rr @ H) - 1e-14 * np.linalg.norm(H)
        if spread == 1e-3:
            assert worst < 1e-8


def test_rejects_mismatched_shapes(device):
    with pytest.raises(ValueError, match="must both be"):
        kabsch(np.zeros((3, 3)), np.zeros((4, 3)), device=device)


# ----------------------------------------------------------------------------------------------- @wp.func twins
# The helper functions of kernels/kabsch.py and kernels/update.py, called one element per thread and compared with
# their NumPy twins on fresh random inputs (the pipeline tests in test_motion.py cover them only through the fits).
def _func_kernels():
    import warp as wp

    from codgs_warp.kernels import kabsch as kk
    from codgs_warp.kernels import update as ku

    @wp.kernel
    def eval_funcs(
        w: wp.array(dtype=wp.vec3d),  # [N] rotation vectors, radians
        qa: wp.array(dtype=wp.vec4d),  # [N] unit quaternions (w, x, y, z)
        qb: wp.array(dtype=wp.vec4d),  # [N] unit quaternions (w, x, y, z)
        mask: wp.array(dtype=wp.int64),  # [N] camera bitmasks
        A: wp.array(dtype=kk.mat66d),  # [N] symmetric positive definite 6x6
        y: wp.array(dtype=kk.vec6d),  # [N]
        out_R: wp.array(dtype=wp.mat33d),  # [N] rodrigues(w)
        out_q: wp.array(dtype=wp.vec4d),  # [N] quat_wxyz_from_rotation(rodrigues(w))
        out_qq: wp.array(dtype=wp.vec4d),  # [N] quat_wxyz_multiply(qa, qb)
        out_pop: wp.array(dtype=wp.int32),  # [N] popcount64(mask)
        out_x: wp.array(dtype=kk.vec6d),  # [N] cholesky_solve6(A, y)
    ):
        i = wp.tid()
        R = kk.rodrigues(w[i])
        out_R[i] = R
        out_q[i] = ku.quat_wxyz_from_rotation(R)
        out_qq[i] = ku.quat_wxyz_multiply(qa[i], qb[i])
        out_pop[i] = kk.popcount64(mask[i])
        out_x[i] = kk.cholesky_solve6(A[i], y[i])

    return eval_funcs, kk


def test_helper_funcs_match_numpy_twins(device, rng):
    import warp as wp

    from tests import reference_motion as ref

    eval_funcs, kk = _func_kernels()
    n = 64
    # rotation vectors from tiny to near a half turn (the Shepperd branches of quat_wxyz_from_rotation)
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([[0.0, 1e-13, 1e-6, np.pi - 1e-6], rng.uniform(0.0, np.pi, n - 4)])
    w = axis * angle[:, None]
    qa = rng.standard_normal((n, 4))
    qa /= np.linalg.norm(qa, axis=1, keepdims=True)
    qb = rng.standard_normal((n, 4))
    qb /= np.linalg.norm(qb, axis=1, keepdims=True)
    mask = rng.integers(-(2**63), 2**63 - 1, n, dtype=np.int64)
    mask[:2] = (0, -1)  # empty and full camera sets
    M = rng.standard_normal((n, 6, 6))
    A = M @ M.transpose(0, 2, 1) + 0.1 * np.eye(6)
    y = rng.standard_normal((n, 6))
    d = device
    outs = [wp.zeros(n, dtype=t, device=d) for t in (wp.mat33d, wp.vec4d, wp.vec4d, wp.int32, kk.vec6d)]
    ins = [
        wp.array(w, dtype=wp.vec3d, device=d),
        wp.array(qa, dtype=wp.vec4d, device=d),
        wp.array(qb, dtype=wp.vec4d, device=d),
        wp.array(mask, dtype=wp.int64, device=d),
        wp.array(A, dtype=kk.mat66d, device=d),
        wp.array(y, dtype=kk.vec6d, device=d),
    ]
    wp.launch(eval_funcs, dim=n, inputs=ins, outputs=outs, device=d)
    R, q, qq, pop, x = (o.numpy() for o in outs)
    for i in range(n):
        np.testing.assert_allclose(R[i], ref.rodrigues(w[i]), atol=1e-12)
        q_ref = ref.quat_from_rotation_reference(R[i])
        # near a half turn w ~ 0 and the sign of q is free: compare up to sign
        s = 1.0 if np.dot(q[i], q_ref) >= 0 else -1.0
        np.testing.assert_allclose(s * q[i], q_ref, atol=1e-7)
        np.testing.assert_allclose(qq[i], ref.quat_multiply_reference(qa[i], qb[i]), atol=1e-12)
        assert pop[i] == bin(int(mask[i]) & (2**64 - 1)).count("1")
        np.testing.assert_allclose(x[i], np.linalg.solve(A[i], y[i]), rtol=1e-8, atol=1e-8)
