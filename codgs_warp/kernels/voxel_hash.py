"""Multi-scale voxel hash table and per-voxel moment accumulation (CoDGS section 3.4, Eq. 6 inputs).

Per scale s (one row of every 2D array), voxels are the cells ``floor((p - grid_origin[s]) / s)`` where
``grid_origin[s]`` is a multiple of s near the scene (so the grid is the world-aligned ``floor(p / s)`` grid,
indexed relative to a cell near the data). The cell index is packed into a non-negative int64 key
(21 bits per axis, range +-2^20 cells around the origin cell); ``EMPTY_KEY = -1`` marks a free slot.
The table is open-addressed with linear probing over a power-of-two capacity T (load <= 0.5 by construction:
T >= 2 x the correspondence capacity). A new key takes the next compact voxel id from a device counter.

Moments are accumulated relative to the voxel's own centre (computed from its key), so a scene far from the world
origin loses no precision: count, camera bitmask (int64, cameras 0..63), sum a, sum b, sum a b^T, sum |a|^2,
sum |b|^2 with a = p_s - centre, b = p_d - centre. The float sums add as two-word fixed point in int64 atomics, in
units of the voxel size (kernels/fixed_point.py: each term to s 2^-56, and no order of the correspondences changes a
sum, so CUDA runs are reproducible bit for bit); the fit reads them back as float64 (:func:`moment_sum_a` ...).
They travel as one ``@wp.struct`` (:class:`VoxelMoments`, with the ray normal equations and the static votes).

With the ray fit (``use_ray = 1``, beyond the paper) each correspondence also adds its ray-projected normal
equations to ``voxel_ray[s, v, :]`` (float64 [43]: the 6x6 A row-major, then y [6], then c): with a, b as above,
delta = b - a, r the unit ray from the camera centre to p_d, P = I - (1 - eps) r r^T and J = [-[a]x, I] (3x6),
A += J^T P J, y += J^T P delta, c += delta^T P delta (the linearised least squares of sum |P (R a + t - b)|^2 in
x = (omega, t), R = exp([omega]x)).

Counters (int32, ``counters[base + 5 s + k]``): k = 0 voxels allocated (may exceed the voxel capacity V),
k = 1 valid voxels, k = 2 Gaussians moved, k = 3 failed inserts (correspondences not accumulated at s),
k = 4 valid voxels that move (significance test passed).
"""

from __future__ import annotations

import warp as wp

from .fixed_point import fixed_add, fixed_clear, fixed_value

EMPTY_KEY = wp.constant(wp.int64(-1))
KEY_BIAS = wp.constant(wp.int64(1 << 20))
KEY_RANGE = wp.constant(wp.int64(1 << 21))


@wp.func
def point_cell(p: wp.vec3d, origin: wp.vec3d, s: wp.float64) -> wp.vec3l:
    """Integer cell (relative to the origin cell) holding world point ``p`` (metres) at voxel size ``s`` (m)."""
    q = (p - origin) / s
    return wp.vec3l(wp.int64(wp.floor(q[0])), wp.int64(wp.floor(q[1])), wp.int64(wp.floor(q[2])))


@wp.func
def cell_in_range(cell: wp.vec3l) -> bool:
    """True when every component of ``cell`` fits the 21-bit packed key."""
    ok = True
    for k in range(3):
        v = cell[k] + KEY_BIAS
        if v < wp.int64(0) or v >= KEY_RANGE:
            ok = False
    return ok


@wp.func
def pack_cell(cell: wp.vec3l) -> wp.int64:
    """Non-negative int64 key of an in-range cell: 21 bits per axis, x in the high bits."""
    return ((cell[0] + KEY_BIAS) << wp.int64(42)) | ((cell[1] + KEY_BIAS) << wp.int64(21)) | (cell[2] + KEY_BIAS)


@wp.func
def cell_center(cell: wp.vec3l, origin: wp.vec3d, s: wp.float64) -> wp.vec3d:
    """World centre (metres) of ``cell``."""
    h = wp.float64(0.5)
    return origin + wp.vec3d(wp.float64(cell[0]) + h, wp.float64(cell[1]) + h, wp.float64(cell[2]) + h) * s


@wp.func
def hash_slot(key: wp.int64, capacity_mask: wp.int64) -> int:
    """Home slot of ``key`` in a table of capacity ``capacity_mask + 1`` (splitmix64 finaliser)."""
    x = wp.uint64(key)
    x = (x ^ (x >> wp.uint64(30))) * wp.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> wp.uint64(27))) * wp.uint64(0x94D049BB133111EB)
    x = x ^ (x >> wp.uint64(31))
    return int(wp.int64(x >> wp.uint64(1)) & capacity_mask)


@wp.struct
class VoxelHash:
    """The open-addressed voxel table of every scale (one row per scale): ``keys`` int64 [S, T] packed cell keys
    (EMPTY_KEY = free), ``vid`` int32 [S, T] the compact voxel id of the slot's key (-1: over the voxel capacity), and
    ``max_probes``, the linear-probing limit of an insert or a look-up. T is a power of two."""

    keys: wp.array2d(dtype=wp.int64)
    vid: wp.array2d(dtype=wp.int32)
    max_probes: int


@wp.func
def find_voxel(table: VoxelHash, s: int, key: wp.int64) -> int:
    """Compact voxel id of ``key`` at scale row ``s``, or -1 when absent."""
    T = table.keys.shape[1]
    mask = wp.int64(T - 1)
    slot = hash_slot(key, mask)
    vid = int(-1)
    for _p in range(table.max_probes):
        k = table.keys[s, slot]
        if k == key:
            vid = table.vid[s, slot]
            break
        if k == EMPTY_KEY:
            break
        slot = (slot + 1) & (T - 1)
    return vid


RAY_MOMENTS = wp.constant(43)
PLAIN_MOMENTS = wp.constant(17)
"""The fixed-point sums of every voxel before the ray moments: sum a [0:3], sum b [3:6], sum a b^T [6:15] (row-major),
(sum |a|^2, sum |b|^2) [15:17]; the ray fit's 43 follow (``VoxelMoments.fixed``)."""


@wp.func
def ray_moment_unit(k: int, s: wp.float64) -> wp.float64:
    """The unit of ray moment ``k`` (metres^p: s^p) at voxel size ``s``: the 6x6 A has m^2 (J^T P J's rotation block),
    m (its off-diagonal blocks) and 1 (P); y has m^2 then m; c m^2."""
    p = 2
    if k < 36:
        i = k // 6
        j = k - 6 * i
        p = wp.where(i < 3, 1, 0) + wp.where(j < 3, 1, 0)
    elif k >= 39 and k < 42:
        p = 1
    return wp.where(p == 2, s * s, wp.where(p == 1, s, wp.float64(1.0)))


@wp.func
def ray_projector(r: wp.vec3d, eps: wp.float64) -> wp.mat33d:
    """P = I - (1 - eps) r r^T for a unit ray r: keeps the components across the ray, eps of the one along it."""
    return wp.identity(n=3, dtype=wp.float64) - wp.outer(r, r) * (wp.float64(1.0) - eps)


@wp.struct
class VoxelMoments:
    """What the correspondences of each voxel add up to, every scale (one row per scale, [S, V]; V the voxel
    capacity): the inputs of the fit (kernels/kabsch.py), cleared by :func:`insert_voxel_keys` for each new voxel and
    accumulated by :func:`accumulate_voxel_moments`, relative to the voxel's centre (a = p_s - c, b = p_d - c)."""

    count: wp.array2d(dtype=wp.int32)  # correspondences
    mask: wp.array2d(dtype=wp.int64)  # camera bitmask (bit c = camera c)
    votes: wp.array2d(dtype=wp.int32)  # correspondences without image motion (static vote)
    # [S * V, 2 (17 + 43 with the ray fit)] row s V + v: sum a, sum b (metres), sum a b^T, (sum |a|^2, sum |b|^2) (m^2),
    # then the ray normal equations (PLAIN_MOMENTS), as two-word fixed point in units of the voxel size
    # (kernels/fixed_point.py), so no order of the correspondences changes them; read with moment_sum_a ... moment_ray
    fixed: wp.array2d(dtype=wp.int64)


@wp.kernel
def insert_voxel_keys(
    # [P] the point each correspondence is indexed by, metres, world: p_d as the paper (p_s in the anchored update)
    corr_pd: wp.array(dtype=wp.vec3d),
    corr_valid: wp.array(dtype=wp.int32),  # [P] 1 = kept correspondence
    num_corr: wp.array(dtype=wp.int32),  # [1] correspondence slots in use this frame
    grid_origin: wp.array(dtype=wp.vec3d),  # [S] origin of each scale's grid (a multiple of s), metres
    grid_size: wp.array(dtype=wp.float64),  # [S] voxel size s, metres
    counter_base: int,
    table: VoxelHash,  # in/out: keys claimed, their voxel ids written (-1: over capacity)
    corr_slot: wp.array2d(dtype=wp.int32),  # [S, P] out: table slot of the correspondence's voxel (-1: none)
    voxel_center: wp.array2d(dtype=wp.vec3d),  # [S, V] out: voxel centre, metres, world
    moments: VoxelMoments,  # zeroed for new voxels
    use_ray: int,  # unused (the fixed-point row holds the ray moments when the buffers have them)
    counters: wp.array(dtype=wp.int32),
):
    s, i = wp.tid()
    if i >= num_corr[0]:
        return
    corr_slot[s, i] = -1
    if corr_valid[i] == 0:
        return
    origin = grid_origin[s]
    size = grid_size[s]
    cell = point_cell(corr_pd[i], origin, size)
    if not cell_in_range(cell):
        wp.atomic_add(counters, counter_base + 5 * s + 3, 1)
        return
    key = pack_cell(cell)
    T = table.keys.shape[1]
    V = moments.count.shape[1]
    slot = hash_slot(key, wp.int64(T - 1))
    found = int(-1)
    for _p in range(table.max_probes):
        old = wp.atomic_cas(table.keys, s, slot, EMPTY_KEY, key)
        if old == EMPTY_KEY:
            # this thread created the voxel: allocate its compact id and clear its moments
            vid = wp.atomic_add(counters, counter_base + 5 * s + 0, 1)
            if vid < V:
                table.vid[s, slot] = vid
                voxel_center[s, vid] = cell_center(cell, origin, size)
                moments.count[s, vid] = 0
                moments.mask[s, vid] = wp.int64(0)
                moments.votes[s, vid] = 0
                fixed_clear(moments.fixed, s * V + vid)
            else:
                table.vid[s, slot] = -1
            found = slot
            break
        if old == key:
            found = slot
            break
        slot = (slot + 1) & (T - 1)
    if found < 0:
        wp.atomic_add(counters, counter_base + 5 * s + 3, 1)
    corr_slot[s, i] = found


@wp.kernel
def accumulate_voxel_moments(
    corr_ps: wp.array(dtype=wp.vec3d),  # [P] p_s, metres, world
    corr_pd: wp.array(dtype=wp.vec3d),  # [P] p_d, metres, world
    corr_cam: wp.array(dtype=wp.int32),  # [P] camera index, 0..63
    num_corr: wp.array(dtype=wp.int32),  # [1]
    corr_slot: wp.array2d(dtype=wp.int32),  # [S, P] table slot (-1: not inserted)
    table_vid: wp.array2d(dtype=wp.int32),  # [S, T]
    voxel_center: wp.array2d(dtype=wp.vec3d),  # [S, V] metres, world
    counter_base: int,
    cam_center: wp.array(dtype=wp.vec3d),  # [C] camera centres, metres, world (ray fit)
    use_ray: int,
    ray_eps: wp.float64,
    corr_static: wp.array(dtype=wp.int32),  # [P] 1 = the correspondence shows no image motion (static vote)
    unit: wp.array(dtype=wp.float64),  # [S] the fixed-point sums' unit, metres: the voxel size
    corr_vid: wp.array2d(dtype=wp.int32),  # [S, P] out: voxel id (-1: none)
    # += count, |= 1 << cam, votes; fixed += a, b, a b^T, (|a|^2, |b|^2), ray normal equations (use_ray)
    moments: VoxelMoments,
    counters: wp.array(dtype=wp.int32),
):
    s, i = wp.tid()
    if i >= num_corr[0]:
        return
    slot = corr_slot[s, i]
    vid = int(-1)
    if slot >= 0:
        vid = table_vid[s, slot]
        if vid < 0:
            wp.atomic_add(counters, counter_base + 5 * s + 3, 1)
    corr_vid[s, i] = vid
    if vid < 0:
        return
    c = voxel_center[s, vid]
    a = corr_ps[i] - c
    b = corr_pd[i] - c
    wp.atomic_add(moments.count, s, vid, 1)
    if corr_static[i] != 0:
        wp.atomic_add(moments.votes, s, vid, 1)
    wp.atomic_or(moments.mask, s, vid, wp.int64(1) << wp.int64(corr_cam[i]))
    u = unit[s]
    u2 = u * u
    row = s * moments.count.shape[1] + vid
    acc = moments.fixed
    for ii in range(3):
        fixed_add(acc, row, ii, a[ii], u)
        fixed_add(acc, row, 3 + ii, b[ii], u)
        for jj in range(3):
            fixed_add(acc, row, 6 + 3 * ii + jj, a[ii] * b[jj], u2)
    fixed_add(acc, row, 15, wp.dot(a, a), u2)
    fixed_add(acc, row, 16, wp.dot(b, b), u2)
    if use_ray == 1:
        r = wp.normalize(corr_pd[i] - cam_center[corr_cam[i]])
        add_ray_moments(acc, row, PLAIN_MOMENTS, a, b - a, ray_projector(r, ray_eps), wp.float64(1.0), u)


@wp.func
def add_ray_moments(
    acc: wp.array2d(dtype=wp.int64),
    row: int,
    base: int,
    a: wp.vec3d,
    delta: wp.vec3d,
    P: wp.mat33d,
    w: wp.float64,
    u: wp.float64,
):
    """Add w J^T P J, w J^T P delta, w delta^T P delta (J = [-[a]x, I]; the module docstring's layout) to the
    fixed-point sums ``base + k`` of ``row`` (unit ``u``, the voxel size)."""
    K = -wp.skew(a)
    PK = P * K
    KtPK = wp.transpose(K) * PK
    Pd = P * delta
    KtPd = wp.transpose(K) * Pd
    u2 = u * u
    one = wp.float64(1.0)
    for ii in range(3):
        for jj in range(3):
            fixed_add(acc, row, base + ii * 6 + jj, w * KtPK[ii, jj], u2)
            fixed_add(acc, row, base + ii * 6 + 3 + jj, w * PK[jj, ii], u)
            fixed_add(acc, row, base + (ii + 3) * 6 + jj, w * PK[ii, jj], u)
            fixed_add(acc, row, base + (ii + 3) * 6 + 3 + jj, w * P[ii, jj], one)
        fixed_add(acc, row, base + 36 + ii, w * KtPd[ii], u2)
        fixed_add(acc, row, base + 39 + ii, w * Pd[ii], u)
    fixed_add(acc, row, base + 42, w * wp.dot(delta, Pd), u2)


@wp.func
def moment_sum_a(moments: VoxelMoments, s: int, v: int, u: wp.float64) -> wp.vec3d:
    """sum a of voxel ``v`` at scale row ``s``, metres (``u``: the voxel size, the sums' unit)."""
    row = s * moments.count.shape[1] + v
    acc = moments.fixed
    return wp.vec3d(fixed_value(acc, row, 0, u), fixed_value(acc, row, 1, u), fixed_value(acc, row, 2, u))


@wp.func
def moment_sum_b(moments: VoxelMoments, s: int, v: int, u: wp.float64) -> wp.vec3d:
    """sum b of voxel ``v`` at scale row ``s``, metres."""
    row = s * moments.count.shape[1] + v
    acc = moments.fixed
    return wp.vec3d(fixed_value(acc, row, 3, u), fixed_value(acc, row, 4, u), fixed_value(acc, row, 5, u))


@wp.func
def moment_sum_ab(moments: VoxelMoments, s: int, v: int, u: wp.float64) -> wp.mat33d:
    """sum a b^T of voxel ``v`` at scale row ``s``, m^2."""
    row = s * moments.count.shape[1] + v
    m = wp.mat33d()
    for ii in range(3):
        for jj in range(3):
            m[ii, jj] = fixed_value(moments.fixed, row, 6 + 3 * ii + jj, u * u)
    return m


@wp.func
def moment_sum_sq(moments: VoxelMoments, s: int, v: int, u: wp.float64) -> wp.vec2d:
    """(sum |a|^2, sum |b|^2) of voxel ``v`` at scale row ``s``, m^2."""
    row = s * moments.count.shape[1] + v
    return wp.vec2d(fixed_value(moments.fixed, row, 15, u * u), fixed_value(moments.fixed, row, 16, u * u))


@wp.func
def moment_ray(moments: VoxelMoments, s: int, v: int, k: int, u: wp.float64) -> wp.float64:
    """Ray moment ``k`` (0..42, the module docstring's layout) of voxel ``v`` at scale row ``s``, metres^p."""
    row = s * moments.count.shape[1] + v
    return fixed_value(moments.fixed, row, PLAIN_MOMENTS + k, ray_moment_unit(k, u))


@wp.kernel
def accumulate_voxel_refinement(
    corr_ps: wp.array(dtype=wp.vec3d),  # [P] p_s, metres, world
    corr_pd: wp.array(dtype=wp.vec3d),  # [P] p_d, metres, world
    corr_cam: wp.array(dtype=wp.int32),  # [P] camera index
    num_corr: wp.array(dtype=wp.int32),  # [1]
    corr_vid: wp.array2d(dtype=wp.int32),  # [S, P] voxel id (-1: none)
    voxel_center: wp.array2d(dtype=wp.vec3d),  # [S, V] metres, world
    voxel_valid: wp.array2d(dtype=wp.int32),  # [S, V] 2 = moving: only those are refined
    voxel_R: wp.array2d(dtype=wp.mat33d),  # [S, V] the previous pass's rotation
    voxel_t: wp.array2d(dtype=wp.vec3d),  # [S, V] the previous pass's t_rel, metres
    voxel_rho: wp.array2d(dtype=wp.float64),  # [S, V] the previous pass's RMS ray residual, metres
    cam_center: wp.array(dtype=wp.vec3d),  # [C] metres, world
    ray_eps: wp.float64,
    robust_k: wp.float64,  # Huber threshold in units of the voxel's rho (0: plain least squares)
    unit: wp.array(dtype=wp.float64),  # [S] the fixed-point sums' unit, metres: the voxel size
    # [S V, 2 x 44] += the weighted normal equations around the previous pass [0:43] and the sum of the weights [43],
    # fixed point (kernels/fixed_point.py; zeroed before, read by resolve_voxel_refinement); row s V + v
    refine_fixed: wp.array2d(dtype=wp.int64),
):
    """One Gauss-Newton / IRLS pass of the ray fit: the normal equations of sum w_i |P_i (dR a'_i + dt - b_i)|^2 at
    a'_i = R a_i + t (the previous pass's motion), with Huber weights w_i = min(1, k rho / |P_i (a'_i - b_i)|)."""
    s, i = wp.tid()
    if i >= num_corr[0]:
        return
    vid = corr_vid[s, i]
    if vid < 0:
        return
    if voxel_valid[s, vid] != 2:
        return
    c = voxel_center[s, vid]
    a = voxel_R[s, vid] * (corr_ps[i] - c) + voxel_t[s, vid]
    b = corr_pd[i] - c
    r = wp.normalize(corr_pd[i] - cam_center[corr_cam[i]])
    P = ray_projector(r, ray_eps)
    delta = b - a
    Pd = P * delta
    w = wp.float64(1.0)
    if robust_k > wp.float64(0.0):
        res = wp.length(Pd)
        lim = robust_k * voxel_rho[s, vid]
        if res > lim:
            w = lim / res
    row = s * voxel_valid.shape[1] + vid
    add_ray_moments(refine_fixed, row, 0, a, delta, P, w, unit[s])
    fixed_add(refine_fixed, row, RAY_MOMENTS, w, wp.float64(1.0))


@wp.kernel
def zero_voxel_refinement(
    counters: wp.array(dtype=wp.int32),  # reads voxels allocated [base + 5 s]
    counter_base: int,
    num_voxels: int,  # V, the voxel capacity per scale
    refine_fixed: wp.array2d(dtype=wp.int64),  # [S V, 2 x 44] out: zeroed rows of the allocated voxels
):
    """Clear the refinement sums of the voxels in use (not the whole capacity)."""
    s, v = wp.tid()
    if v >= wp.min(counters[counter_base + 5 * s], num_voxels):
        return
    fixed_clear(refine_fixed, s * num_voxels + v)


@wp.kernel
def resolve_voxel_refinement(
    counters: wp.array(dtype=wp.int32),  # reads voxels allocated [base + 5 s]
    counter_base: int,
    unit: wp.array(dtype=wp.float64),  # [S] the unit accumulate_voxel_refinement used, metres
    refine_fixed: wp.array2d(dtype=wp.int64),  # [S V, 2 x 44] the pass's fixed-point sums
    voxel_ray: wp.array3d(dtype=wp.float64),  # [S, V, 43] out: the weighted normal equations
    voxel_weight: wp.array2d(dtype=wp.float64),  # [S, V] out: the sum of the weights
):
    """The float64 normal equations and weight sums of one refinement pass from its order-independent sums."""
    s, v = wp.tid()
    V = voxel_weight.shape[1]
    if v >= wp.min(counters[counter_base + 5 * s], V):
        return
    row = s * V + v
    u = unit[s]
    for k in range(RAY_MOMENTS):
        voxel_ray[s, v, k] = fixed_value(refine_fixed, row, k, ray_moment_unit(k, u))
    voxel_weight[s, v] = fixed_value(refine_fixed, row, RAY_MOMENTS, wp.float64(1.0))
