"""Per-Gaussian attribution (beyond the paper; anchored update): observations reach the Gaussians that produced them,
with the voxel fit as their prior.

A voxel's rigid fit is a compromise where one voxel holds two motions (a box on the floor, a forearm beside the
torso), and it is the same compromise every frame, so a closed loop cannot remove it. But every anchored observation
knows its owner, the Gaussian of the largest weight at its keyframe pixel. After the voxel motion is applied, each
observation's keyframe point is carried again by its owner (now moved), and what is left across the view ray is that
Gaussian's own residual. Per Gaussian g, with its observations i (P_i the ray projector of kernels/voxel_hash.py):

    delta_g = argmin sum_i |P_i (p_s,i + delta - p_d,i)|^2 + lambda |delta|^2 = (sum_i P_i + lambda I)^-1 sum_i P_i
    (p_d,i - p_s,i)

``lambda`` (in observations) shrinks a Gaussian seen by few pixels to its voxel's motion; one seen by many, from
several directions, follows its own observations. Only Gaussians that their voxel moved this frame are corrected
(static content stays bit for bit), and the correction is translation only (the Gaussian keeps its voxel's rotation).
"""

from __future__ import annotations

import warp as wp

from .anchor import quat_wxyz_to_rotation_f64, vec3_f64
from .fixed_point import fixed_add, fixed_value
from .voxel_hash import ray_projector

CORRECTION_SUMS = wp.constant(12)
"""Fixed-point sums per Gaussian of its correction (kernels/fixed_point.py): sum P_i [0:9] (row-major, unit 1), then
sum P_i (p_d - p_s) [9:12] (unit: the ``unit`` argument, metres); [N, 2 x 12] int64, so no order changes them."""


@wp.func
def observation_owner(
    i: int, num_corr: wp.array(dtype=wp.int32), corr_valid: wp.array(dtype=wp.int32), corr_gid: wp.array(dtype=wp.int32)
) -> int:
    """The Gaussian that owns correspondence ``i``, or -1 when ``i`` is past this frame's count, dropped, or owned by
    no Gaussian (the guard every per-observation kernel of this module starts with)."""
    if i >= num_corr[0]:
        return -1
    if corr_valid[i] == 0:
        return -1
    return corr_gid[i]


@wp.kernel
def accumulate_gaussian_residuals(
    corr_pk: wp.array(dtype=wp.vec3d),  # [P] keyframe surface point of the observation, metres
    corr_pd: wp.array(dtype=wp.vec3d),  # [P] nearest point of its view ray at frame t, metres
    corr_cam: wp.array(dtype=wp.int32),  # [P] camera index
    corr_gid: wp.array(dtype=wp.int32),  # [P] owning Gaussian (-1: none)
    corr_valid: wp.array(dtype=wp.int32),  # [P] 1 = kept
    num_corr: wp.array(dtype=wp.int32),  # [1]
    key_means: wp.array(dtype=wp.vec3),  # [N] keyframe means, metres
    key_quats: wp.array(dtype=wp.vec4),  # [N] keyframe quaternions wxyz
    means: wp.array(dtype=wp.vec3),  # [N] means after the voxel motion, metres
    quats: wp.array(dtype=wp.vec4),  # [N] quaternions after the voxel motion
    moved: wp.array(dtype=wp.int32),  # [N] 1 where a moving voxel moved the Gaussian this frame
    cam_center: wp.array(dtype=wp.vec3d),  # [C] metres, world
    ray_eps: wp.float64,
    unit: wp.float64,  # the fixed-point unit of the residual sums, metres (tau_mot)
    # [N, 2 x CORRECTION_SUMS] += sum P_i, sum P_i (p_d - p_s) as fixed point (zeroed before)
    gauss_fixed: wp.array2d(dtype=wp.int64),
):
    i = wp.tid()
    g = observation_owner(i, num_corr, corr_valid, corr_gid)
    if g < 0:
        return
    if moved[g] == 0:
        return
    Rg = quat_wxyz_to_rotation_f64(quats[g]) * wp.transpose(quat_wxyz_to_rotation_f64(key_quats[g]))
    ps = vec3_f64(means[g]) + Rg * (corr_pk[i] - vec3_f64(key_means[g]))
    r = wp.normalize(corr_pd[i] - cam_center[corr_cam[i]])
    P = ray_projector(r, ray_eps)
    Pr = P * (corr_pd[i] - ps)
    one = wp.float64(1.0)
    for ii in range(3):
        for jj in range(3):
            fixed_add(gauss_fixed, g, 3 * ii + jj, P[ii, jj], one)
        fixed_add(gauss_fixed, g, 9 + ii, Pr[ii], unit)


@wp.kernel
def apply_gaussian_corrections(
    gauss_fixed: wp.array2d(dtype=wp.int64),  # [N, 2 x CORRECTION_SUMS] sum P_i, sum P_i (p_d - p_s) (fixed point)
    unit: wp.float64,  # their unit, metres (what accumulate_gaussian_residuals used)
    moved: wp.array(dtype=wp.int32),  # [N] 1 where a moving voxel moved the Gaussian this frame
    prior: wp.float64,  # lambda, observations
    max_step: wp.float64,  # largest correction, metres (tau_mot)
    means: wp.array(dtype=wp.vec3),  # [N] in/out, metres
    corrected: wp.array(dtype=wp.int32),  # [1] += Gaussians corrected
):
    """delta = (A + lambda I)^-1 b, clamped to ``max_step``, added to the mean (module docstring)."""
    g = wp.tid()
    if moved[g] == 0:
        return
    A = wp.mat33d()
    one = wp.float64(1.0)
    for ii in range(3):
        for jj in range(3):
            A[ii, jj] = fixed_value(gauss_fixed, g, 3 * ii + jj, one)
    rhs = wp.vec3d(
        fixed_value(gauss_fixed, g, 9, unit),
        fixed_value(gauss_fixed, g, 10, unit),
        fixed_value(gauss_fixed, g, 11, unit),
    )
    tr = A[0, 0] + A[1, 1] + A[2, 2]
    if tr == wp.float64(0.0):
        return
    M = A + wp.identity(n=3, dtype=wp.float64) * prior
    d = wp.inverse(M) * rhs
    n = wp.length(d)
    if n > max_step:
        d = d * (max_step / n)
    m = vec3_f64(means[g]) + d
    means[g] = wp.vec3(wp.float32(m[0]), wp.float32(m[1]), wp.float32(m[2]))
    wp.atomic_add(corrected, 0, 1)


@wp.kernel
def count_gaussian_votes(
    corr_gid: wp.array(dtype=wp.int32),  # [P] owning Gaussian (-1: none)
    corr_valid: wp.array(dtype=wp.int32),  # [P] 1 = kept
    corr_static: wp.array(dtype=wp.int32),  # [P] 1 = the observation's block vector is zero
    corr_home: wp.array(dtype=wp.int32),  # [P] 1 = the observation's origin is its own pixel
    num_corr: wp.array(dtype=wp.int32),  # [1]
    gauss_obs: wp.array(dtype=wp.int32),  # [N] += observations owned (zeroed before)
    gauss_still: wp.array(dtype=wp.int32),  # [N] += of them without image motion (zeroed before)
    gauss_home: wp.array(dtype=wp.int32),  # [N] += of them showing their own keyframe pixel (zeroed before)
):
    """Per-Gaussian static votes: how many of a Gaussian's own observations show no image motion this frame."""
    i = wp.tid()
    g = observation_owner(i, num_corr, corr_valid, corr_gid)
    if g < 0:
        return
    wp.atomic_add(gauss_obs, g, 1)
    if corr_static[i] != 0:
        wp.atomic_add(gauss_still, g, 1)
    if corr_home[i] != 0:
        wp.atomic_add(gauss_home, g, 1)


GAUSS_UNSEEN = wp.constant(0)
GAUSS_STILL = wp.constant(1)
GAUSS_MOVING = wp.constant(2)
GAUSS_HOME = wp.constant(3)


@wp.kernel
def classify_gaussians(
    gauss_obs: wp.array(dtype=wp.int32),  # [N] observations owned
    gauss_still: wp.array(dtype=wp.int32),  # [N] of them without image motion
    gauss_home: wp.array(dtype=wp.int32),  # [N] of them showing their own keyframe pixel
    fraction: float,  # still when still >= fraction * obs; home when home >= fraction * obs
    moving_frames: int,  # frames in a row a Gaussian must be observed moving before it is "moving"
    moving_run: wp.array(dtype=wp.int32),  # [N] in/out: frames in a row observed moving (reset at the keyframe)
    state: wp.array(dtype=wp.int32),  # [N] out: GAUSS_UNSEEN (no observation), GAUSS_STILL, GAUSS_MOVING
):
    """What a Gaussian's own observations say this frame: nothing (unseen), still (held where it is), or moving (it
    then takes no static voxel's identity: in a voxel shared with static content it falls to a moving scale). A
    Gaussian observed moving for fewer than ``moving_frames`` frames in a row is still held: the quarter-pel noise of
    the vectors of static content is sporadic, real motion is not. A Gaussian whose observations show their own
    keyframe pixels is home: it is put back to its keyframe pose (what a noisy frame moved is undone)."""
    g = wp.tid()
    n = gauss_obs[g]
    s = GAUSS_UNSEEN
    if n > 0:
        if float(gauss_home[g]) >= fraction * float(n):
            s = GAUSS_HOME
            moving_run[g] = 0
        elif float(gauss_still[g]) >= fraction * float(n):
            s = GAUSS_STILL
            moving_run[g] = 0
        else:
            run = moving_run[g] + 1
            moving_run[g] = run
            s = GAUSS_MOVING
            if run < moving_frames:
                s = GAUSS_STILL
    state[g] = s


@wp.kernel
def score_gaussian_scales(
    corr_ps: wp.array(dtype=wp.vec3d),  # [P] p_s, metres
    corr_pd: wp.array(dtype=wp.vec3d),  # [P] p_d, metres
    corr_cam: wp.array(dtype=wp.int32),  # [P] camera index
    corr_gid: wp.array(dtype=wp.int32),  # [P] owning Gaussian (-1: none)
    num_corr: wp.array(dtype=wp.int32),  # [1]
    corr_vid: wp.array2d(dtype=wp.int32),  # [S, P] voxel of the observation (keyed by its owner: the owner's voxel)
    voxel_center: wp.array2d(dtype=wp.vec3d),  # [S, V] metres
    voxel_R: wp.array2d(dtype=wp.mat33d),  # [S, V]
    voxel_t: wp.array2d(dtype=wp.vec3d),  # [S, V] t_rel, metres
    voxel_valid: wp.array2d(dtype=wp.int32),  # [S, V]
    cam_center: wp.array(dtype=wp.vec3d),  # [C] metres
    ray_eps: wp.float64,
    unit: wp.float64,  # the fixed-point unit of the scores, m^2
    # [N, 2 S] += squared ray residual of the scale's motion on the Gaussian's own observations, fixed point (sum s of
    # row g; kernels/fixed_point.py: no order changes it), read by resolve_gaussian_scores
    gauss_score_fixed: wp.array2d(dtype=wp.int64),
    gauss_count: wp.array2d(dtype=wp.int32),  # [N, S] += observations scored
):
    """Per Gaussian and scale, how well the motion of its own voxel at that scale explains its own observations (the
    fit-residual rule of Eq. 11 evaluated on the Gaussian's evidence instead of the whole voxel's: a voxel shared with
    a large static surface scores its average well even where it fails the moving part)."""
    s, i = wp.tid()
    if i >= num_corr[0]:
        return
    g = corr_gid[i]
    if g < 0:
        return
    vid = corr_vid[s, i]
    if vid < 0:
        return
    if voxel_valid[s, vid] == 0:
        return
    c = voxel_center[s, vid]
    r = voxel_R[s, vid] * (corr_ps[i] - c) + voxel_t[s, vid] - (corr_pd[i] - c)
    P = ray_projector(wp.normalize(corr_pd[i] - cam_center[corr_cam[i]]), ray_eps)
    rr = P * r
    fixed_add(gauss_score_fixed, g, s, wp.dot(rr, rr), unit)
    wp.atomic_add(gauss_count, g, s, 1)


@wp.kernel
def resolve_gaussian_scores(
    gauss_score_fixed: wp.array2d(dtype=wp.int64),  # [N, 2 S] the fixed-point scores of score_gaussian_scales
    unit: wp.float64,  # their unit, m^2
    gauss_score: wp.array2d(dtype=wp.float64),  # [N, S] out: the scores, m^2
):
    g, s = wp.tid()
    gauss_score[g, s] = fixed_value(gauss_score_fixed, g, s, unit)
