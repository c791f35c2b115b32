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
    grid_origin = grid.origin
    grid_size = grid.size
    voxel_center = fit.center
    voxel_R = fit.R
    voxel_t = fit.t
    voxel_rho = fit.rho
    voxel_valid = fit.valid
    voxel_count = fit.count
    voxel_inliers = fit.inliers
    gauss_state = votes.state
    use_state = votes.use_state
    gauss_score = votes.score
    gauss_count = votes.score_count
    key_means = votes.key_means
    key_quats = votes.key_quats
    i = wp.tid()
    gf = means[i]
    g = wp.vec3d(wp.float64(gf[0]), wp.float64(gf[1]), wp.float64(gf[2]))
    S = grid_size.shape[0]
    best_s = int(-1)
    best_v = int(-1)
    best_score = wp.float64(0.0)
    for s in range(S):
        cell = point_cell(g, grid_origin[s], grid_size[s])
        if cell_in_range(cell):
            vid = find_voxel(table, s, pack_cell(cell))
            if vid >= 0:
                skip = False
                if use_state == 1:
                    skip = gauss_state[i] == 2 and voxel_valid[s, vid] != VALID_MOVING
                if voxel_valid[s, vid] != VALID_NONE and not skip:
                    score = wp.float64(0.0)
                    if rule == 1:
                        score = -voxel_rho[s, vid]
                    elif rule == 3:
                        # own: the mean residual of this scale's motion on the Gaussian's own observations (FR without
                        # them)
                        score = -voxel_rho[s, vid]
                        if gauss_count[i, s] > 0:
                            score = -wp.sqrt(gauss_score[i, s] / wp.float64(gauss_count[i, s]))
                    elif rule == 2:
                        score = wp.float64(voxel_inliers[s, vid]) / wp.float64(wp.max(voxel_count[s, vid], 1))
                    # scales are descending, so a later s is finer: ">=" sends ties to the finer scale
                    if best_s < 0 or score >= best_score:
                        best_s = s
                        best_v = vid
                        best_score = score
    selected[i] = best_s
    moved[i] = 0
    held = False
    if use_state == 1:
        held = gauss_state[i] == 1 or gauss_state[i] == 3
        if gauss_state[i] == 3:
            means[i] = key_means[i]
            quats[i] = key_quats[i]
    if best_s >= 0 and not held:
        if voxel_valid[best_s, best_v] == VALID_MOVING:
            c = voxel_center[best_s, best_v]
            R = voxel_R[best_s, best_v]
            gn = c + voxel_t[best_s, best_v] + R * (g - c)
            means[i] = wp.vec3(wp.float32(gn[0]), wp.float32(gn[1]), wp.float32(gn[2]))
            qf = quats[i]
            q = wp.vec4d(wp.float64(qf[0]), wp.float64(qf[1]), wp.float64(qf[2]), wp.float64(qf[3]))
            qn = wp.normalize(quat_wxyz_multiply(quat_wxyz_from_rotation(R), q))
            quats[i] = wp.vec4(wp.float32(qn[0]), wp.float32(qn[1]), wp.float32(qn[2]), wp.float32(qn[3]))
            wp.atomic_add(counters, counter_base + 5 * best_s + 2, 1)
            moved[i] = 1
