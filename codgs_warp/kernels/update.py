"""Per-Gaussian scale selection and rigid update (CoDGS Eq. 11-12).

For each Gaussian g: look up its voxel at every scale (the hash tables of :mod:`voxel_hash`), keep the valid ones,
pick one by the rule (0 = FF finest-first, 1 = FR min rho, 2 = IR max eta; ties go to the finer scale), and apply
g' = R g + t, q' = q(R) (x) q renormalised, computed in float64 relative to the voxel centre c:
g' = c + t_rel + R (g - c). A Gaussian without a valid scale, or whose selected voxel is valid but static
(significance test), is left bit-for-bit unchanged. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import warp as wp

from .kabsch import VALID_MOVING, VALID_NONE
from .voxel_hash import VoxelHash, cell_in_range, find_voxel, pack_cell, point_cell


@wp.func
def quat_wxyz_from_rotation(R: wp.mat33d) -> wp.vec4d:
    """Unit quaternion (w, x, y, z) with w >= 0 of a proper rotation matrix (Shepperd's method: the largest
    diagonal term picks the branch, so rotations near 180 degrees stay accurate)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    one = wp.float64(1.0)
    q = wp.vec4d()
    if tr > wp.float64(0.0):
        S = wp.sqrt(tr + one) * wp.float64(2.0)
        q = wp.vec4d(wp.float64(0.25) * S, (R[2, 1] - R[1, 2]) / S, (R[0, 2] - R[2, 0]) / S, (R[1, 0] - R[0, 1]) / S)
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        S = wp.sqrt(one + R[0, 0] - R[1, 1] - R[2, 2]) * wp.float64(2.0)
        q = wp.vec4d((R[2, 1] - R[1, 2]) / S, wp.float64(0.25) * S, (R[0, 1] + R[1, 0]) / S, (R[0, 2] + R[2, 0]) / S)
    elif R[1, 1] > R[2, 2]:
        S = wp.sqrt(one + R[1, 1] - R[0, 0] - R[2, 2]) * wp.float64(2.0)
        q = wp.vec4d((R[0, 2] - R[2, 0]) / S, (R[0, 1] + R[1, 0]) / S, wp.float64(0.25) * S, (R[1, 2] + R[2, 1]) / S)
    else:
        S = wp.sqrt(one + R[2, 2] - R[0, 0] - R[1, 1]) * wp.float64(2.0)
        q = wp.vec4d((R[1, 0] - R[0, 1]) / S, (R[0, 2] + R[2, 0]) / S, (R[1, 2] + R[2, 1]) / S, wp.float64(0.25) * S)
    if q[0] < wp.float64(0.0):
        q = -q
    return wp.normalize(q)


@wp.func
def quat_wxyz_multiply(a: wp.vec4d, b: wp.vec4d) -> wp.vec4d:
    """Hamilton product a (x) b of (w, x, y, z) quaternions (apply b, then a)."""
    va = wp.vec3d(a[1], a[2], a[3])
    vb = wp.vec3d(b[1], b[2], b[3])
    w = a[0] * b[0] - wp.dot(va, vb)
    v = vb * a[0] + va * b[0] + wp.cross(va, vb)
    return wp.vec4d(w, v[0], v[1], v[2])


@wp.struct
class VoxelGridArg:
    """Where the voxels of every scale lie, [S] each."""

    origin: wp.array(dtype=wp.vec3d)  # [S] grid origin, metres, world
    size: wp.array(dtype=wp.float64)  # [S] voxel size, metres, descending


@wp.struct
class VoxelFitArg:
    """The fit of every occupied voxel of every scale, [S, V] each (kernels/kabsch.py writes it)."""

    center: wp.array2d(dtype=wp.vec3d)  # [S, V] metres, world
    R: wp.array2d(dtype=wp.mat33d)  # [S, V]
    t: wp.array2d(dtype=wp.vec3d)  # [S, V] t_rel, metres
    rho: wp.array2d(dtype=wp.float64)  # [S, V] metres
    valid: wp.array2d(dtype=wp.int32)  # [S, V] 0 / 1 static / 2 moving
    count: wp.array2d(dtype=wp.int32)  # [S, V]
    inliers: wp.array2d(dtype=wp.int32)  # [S, V]


@wp.struct
class GaussianVotesArg:
    """What the anchored update knows of each Gaussian before it picks a scale; [1] placeholders where unused."""

    # [N] per-Gaussian vote: 0 unseen, 1 still (kept where it is), 2 moving (no static voxel), 3 home (back to the
    # keyframe pose); [1] unused
    state: wp.array(dtype=wp.int32)
    use_state: int  # 1: read ``state``
    score: wp.array2d(dtype=wp.float64)  # [N, S] own-observation residual per scale (rule 3); [1, 1] unused
    score_count: wp.array2d(dtype=wp.int32)  # [N, S] observations scored
    key_means: wp.array(dtype=wp.vec3)  # [N] keyframe means (state 3, home: put back); [1] unused
    key_quats: wp.array(dtype=wp.vec4)  # [N] keyframe quaternions


@wp.func
def score_voxel_scale(fit: VoxelFitArg, votes: GaussianVotesArg, rule: int, i: int, s: int, vid: int) -> wp.float64:
    """Score of voxel ``vid`` of scale ``s`` for Gaussian ``i`` under ``rule`` (module docstring; larger is better):
    0 ff, 1 fr -rho (metres), 2 ir the inlier ratio, 3 own -RMS of the Gaussian's own observations (-rho without)."""
    score = wp.float64(0.0)
    if rule == 1:
        score = -fit.rho[s, vid]
    elif rule == 3:
        # own: the mean residual of this scale's motion on the Gaussian's own observations (FR without them)
        score = -fit.rho[s, vid]
        if votes.score_count[i, s] > 0:
            score = -wp.sqrt(votes.score[i, s] / wp.float64(votes.score_count[i, s]))
    elif rule == 2:
        score = wp.float64(fit.inliers[s, vid]) / wp.float64(wp.max(fit.count[s, vid], 1))
    return score


@wp.func
def select_voxel_scale(
    g: wp.vec3d, grid: VoxelGridArg, table: VoxelHash, fit: VoxelFitArg, votes: GaussianVotesArg, rule: int, i: int
):
    """The scale of Gaussian ``i`` (mean ``g``, metres) by ``rule``: (scale, voxel id), (-1, -1) where none of its
    voxels is valid (a moving Gaussian, state 2, takes only moving voxels); ties go to the finer scale."""
    S = grid.size.shape[0]
    best_s = int(-1)
    best_v = int(-1)
    best_score = wp.float64(0.0)
    for s in range(S):
        cell = point_cell(g, grid.origin[s], grid.size[s])
        if cell_in_range(cell):
            vid = find_voxel(table, s, pack_cell(cell))
            if vid >= 0:
                skip = False
                if votes.use_state == 1:
                    skip = votes.state[i] == 2 and fit.valid[s, vid] != VALID_MOVING
                if fit.valid[s, vid] != VALID_NONE and not skip:
                    score = score_voxel_scale(fit, votes, rule, i, s, vid)
                    # scales are descending, so a later s is finer: ">=" sends ties to the finer scale
                    if best_s < 0 or score >= best_score:
                        best_s = s
                        best_v = vid
                        best_score = score
    return best_s, best_v


@wp.func
def move_gaussian_rigidly(c: wp.vec3d, R: wp.mat33d, t: wp.vec3d, g: wp.vec3d, qf: wp.vec4):
    """Eq. 12 about the voxel centre ``c`` (metres): (c + t_rel + R (g - c), q(R) (x) q renormalised), float32 as the
    Gaussians store them, computed in float64."""
    gn = c + t + R * (g - c)
    q = wp.vec4d(wp.float64(qf[0]), wp.float64(qf[1]), wp.float64(qf[2]), wp.float64(qf[3]))
    qn = wp.normalize(quat_wxyz_multiply(quat_wxyz_from_rotation(R), q))
    mean = wp.vec3(wp.float32(gn[0]), wp.float32(gn[1]), wp.float32(gn[2]))
    return mean, wp.vec4(wp.float32(qn[0]), wp.float32(qn[1]), wp.float32(qn[2]), wp.float32(qn[3]))


@wp.kernel
def select_and_apply_voxel_motion(
    means: wp.array(dtype=wp.vec3),  # [N] in/out, metres, world
    quats: wp.array(dtype=wp.vec4),  # [N] in/out, unit wxyz
    grid: VoxelGridArg,  # the grids of every scale
    table: VoxelHash,  # the voxel hash of every scale (kernels/voxel_hash.py)
    fit: VoxelFitArg,  # the voxels' fits
    rule: int,  # 0 ff, 1 fr, 2 ir, 3 own (anchored: each Gaussian's own observations; FR for those without)
    counter_base: int,
    counters: wp.array(dtype=wp.int32),  # [base + 5 s + 2] += Gaussians moved at scale s
    votes: GaussianVotesArg,  # the per-Gaussian states, scores and keyframe pose (anchored)
    selected: wp.array(dtype=wp.int32),  # [N] out: selected scale index, -1 = none
    moved: wp.array(dtype=wp.int32),  # [N] out: 1 where a moving voxel moved the Gaussian
):
    """One thread per Gaussian: its voxel at every scale looked up, one valid scale picked by ``rule`` (module
    docstring), the rigid motion applied in place."""
    i = wp.tid()
    gf = means[i]
    g = wp.vec3d(wp.float64(gf[0]), wp.float64(gf[1]), wp.float64(gf[2]))
    best_s, best_v = select_voxel_scale(g, grid, table, fit, votes, rule, i)
    selected[i] = best_s
    moved[i] = 0
    held = False
    if votes.use_state == 1:
        held = votes.state[i] == 1 or votes.state[i] == 3
        if votes.state[i] == 3:
            means[i] = votes.key_means[i]
            quats[i] = votes.key_quats[i]
    if best_s >= 0 and not held:
        if fit.valid[best_s, best_v] == VALID_MOVING:
            mean, quat = move_gaussian_rigidly(
                fit.center[best_s, best_v], fit.R[best_s, best_v], fit.t[best_s, best_v], g, quats[i]
            )
            means[i] = mean
            quats[i] = quat
            wp.atomic_add(counters, counter_base + 5 * best_s + 2, 1)
            moved[i] = 1
