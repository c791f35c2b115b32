"""Per-voxel Kabsch fits, fit statistics and validity (CoDGS Eq. 5-10).

All quantities are float64 and relative to the voxel centre c: a = p_s - c, b = p_d - c, and the fitted motion
is b = R a + t_rel (world: p_d = R p_s + (c + t_rel - R c)).

Ray fit (beyond the paper, ``use_ray = 1``): Eq. 4 puts p_d at the source depth, so each correspondence is wrong
along its view ray by the depth change of the motion, and pooling cameras does not cancel that bias. The ray fit
minimises sum |P_i (R a_i + t - b_i)|^2 with P_i = I - (1 - eps) r_i r_i^T (r_i the unit view ray of p_d), i.e. it
trusts each correspondence across its ray only (eps keeps a little of the along-ray term so a voxel seen from one
direction stays determined), linearised at R = I (per-frame rotations are small): 6x6 normal equations from the
moments, R = exp([omega]x). rho and the significance test then use the ray-projected residuals (2 dof per
correspondence).

Reflection handling for Warp's SVD convention. ``wp.svd3(H)`` returns H = U diag(sigma) V^T with U, V proper
rotations (det +1), sigma sorted by decreasing magnitude and the sign of det(H) carried by sigma_3. Eq. 5 maximises
tr(R H) over R in SO(3) (H = sum a' b'^T, centred). Put Q = V^T R U, which is in SO(3) because U and V are; then
tr(R H) = tr(Q diag(sigma)) = sum_i Q_ii sigma_i. The diagonals of SO(3) fill the convex hull of the sign vectors
with an even number of -1 (Horn's lemma), so the maximum is at a diagonal Q = diag(q), q_i = sign(sigma_i), with the
q of the smallest |sigma_i| flipped when prod(q) = -1. With Warp's convention this is always Q = I, i.e. R = V U^T,
including the case det(H) < 0 whose best fit would be a reflection (the textbook diag(1, 1, det(V U^T)) fix must
not be applied on top: det(V U^T) is always +1 here). :func:`rotation_from_svd` implements the general rule, so it
stays correct should the convention change.
"""

from __future__ import annotations

import warp as wp

from .voxel_hash import (
    VoxelMoments,
    moment_ray,
    moment_sum_a,
    moment_sum_ab,
    moment_sum_b,
    moment_sum_sq,
    ray_projector,
)

mat66d = wp.types.matrix(shape=(6, 6), dtype=wp.float64)
vec6d = wp.types.vector(length=6, dtype=wp.float64)

VALID_NONE = wp.constant(0)
VALID_STATIC = wp.constant(1)
VALID_MOVING = wp.constant(2)


@wp.func
def rotation_from_svd(U: wp.mat33d, sigma: wp.vec3d, V: wp.mat33d) -> wp.mat33d:
    """argmax_{R in SO(3)} tr(R H) for H = U diag(sigma) V^T with U, V in SO(3): R = V diag(q) U^T (module doc)."""
    q = wp.vec3d(wp.float64(1.0), wp.float64(1.0), wp.float64(1.0))
    kmin = int(0)
    amin = wp.abs(sigma[0])
    for k in range(3):
        if sigma[k] < wp.float64(0.0):
            q[k] = wp.float64(-1.0)
        if wp.abs(sigma[k]) < amin:
            amin = wp.abs(sigma[k])
            kmin = k
    if q[0] * q[1] * q[2] < wp.float64(0.0):
        q[kmin] = -q[kmin]
    D = wp.mat33d(
        q[0],
        wp.float64(0.0),
        wp.float64(0.0),
        wp.float64(0.0),
        q[1],
        wp.float64(0.0),
        wp.float64(0.0),
        wp.float64(0.0),
        q[2],
    )
    return V * D * wp.transpose(U)


@wp.func
def rotation_from_svd_f32(U: wp.mat33, sigma: wp.vec3, V: wp.mat33) -> wp.mat33:
    """float32 twin of :func:`rotation_from_svd`."""
    q = wp.vec3(1.0, 1.0, 1.0)
    kmin = int(0)
    amin = wp.abs(sigma[0])
    for k in range(3):
        if sigma[k] < 0.0:
            q[k] = -1.0
        if wp.abs(sigma[k]) < amin:
            amin = wp.abs(sigma[k])
            kmin = k
    if q[0] * q[1] * q[2] < 0.0:
        q[kmin] = -q[kmin]
    return V * wp.diag(q) * wp.transpose(U)


@wp.func
def rodrigues(w: wp.vec3d) -> wp.mat33d:
    """Rotation matrix exp([w]x) of rotation vector ``w`` (radians)."""
    th = wp.length(w)
    I = wp.identity(n=3, dtype=wp.float64)
    K = wp.skew(w)
    if th < wp.float64(1e-12):
        return I + K
    return I + K * (wp.sin(th) / th) + (K * K) * ((wp.float64(1.0) - wp.cos(th)) / (th * th))


@wp.func
def refine_rotation(R0: wp.mat33d, H: wp.mat33d, iters: int) -> wp.mat33d:
    """Newton steps towards argmax_{R in SO(3)} tr(R H) from a nearby proper rotation ``R0``.

    Stationarity is "A = R H symmetric". With S = sym(A), a = vee(A - A^T) and R <- exp([w]x) R, linearising
    gives (tr(S) I - S) w = -a (since [w]x S + S [w]x = [(tr(S) I - S) w]x for symmetric S); convergence is
    quadratic. A step whose system is singular (collinear points: rotation about the line is free) is skipped.
    """
    R = R0
    for _it in range(iters):
        A = R * H
        S = (A + wp.transpose(A)) * wp.float64(0.5)
        a = wp.vec3d(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])
        M = wp.identity(n=3, dtype=wp.float64) * wp.trace(S) - S
        det = wp.determinant(M)
        w = wp.vec3d()
        if wp.abs(det) > wp.float64(1e-9):
            w = -(wp.inverse(M) * a)
        R = rodrigues(w) * R
    return R


@wp.func
def mat33_to_f64(m: wp.mat33) -> wp.mat33d:
    """float32 -> float64 3x3 matrix."""
    return wp.mat33d(
        wp.float64(m[0, 0]),
        wp.float64(m[0, 1]),
        wp.float64(m[0, 2]),
        wp.float64(m[1, 0]),
        wp.float64(m[1, 1]),
        wp.float64(m[1, 2]),
        wp.float64(m[2, 0]),
        wp.float64(m[2, 1]),
        wp.float64(m[2, 2]),
    )


@wp.func
def mat33_to_f32(m: wp.mat33d) -> wp.mat33:
    """float64 -> float32 3x3 matrix."""
    return wp.mat33(
        wp.float32(m[0, 0]),
        wp.float32(m[0, 1]),
        wp.float32(m[0, 2]),
        wp.float32(m[1, 0]),
        wp.float32(m[1, 1]),
        wp.float32(m[1, 2]),
        wp.float32(m[2, 0]),
        wp.float32(m[2, 1]),
        wp.float32(m[2, 2]),
    )


@wp.func
def kabsch_rotation_f64(H: wp.mat33d) -> wp.mat33d:
    """Eq. 7 with a float64 SVD: proper rotation maximising tr(R H), polished by two Newton steps
    (:func:`refine_rotation`; float64 ``svd3`` alone is off by up to ~4e-9 on near-collinear voxels)."""
    nrm = wp.sqrt(wp.ddot(H, H))
    if nrm == wp.float64(0.0):
        return wp.identity(n=3, dtype=wp.float64)
    Hn = H / nrm
    U = wp.mat33d()
    sig = wp.vec3d()
    V = wp.mat33d()
    wp.svd3(Hn, U, sig, V)
    return refine_rotation(rotation_from_svd(U, sig, V), Hn, 2)


@wp.func
def kabsch_rotation_f32(H: wp.mat33d) -> wp.mat33d:
    """Eq. 7 with a float32 SVD of H / |H|_F: the float32 rotation is made orthonormal in float64 by two polar
    steps, then refined by four float64 Newton steps (:func:`refine_rotation`; two are not enough on
    near-collinear voxels, where the float32 start is ~1e-3 rad off about the weak axis)."""
    nrm = wp.sqrt(wp.ddot(H, H))
    if nrm == wp.float64(0.0):
        return wp.identity(n=3, dtype=wp.float64)
    Hn = H / nrm
    U = wp.mat33()
    sig = wp.vec3()
    V = wp.mat33()
    wp.svd3(mat33_to_f32(Hn), U, sig, V)
    if wp.abs(sig[1]) < 1e-5 * wp.abs(sig[0]):
        # near-collinear voxel: the directions across the line are below float32 resolution, the float32 start can
        # be far from the optimum about the line and Newton may not recover it: solve in float64 instead
        return kabsch_rotation_f64(H)
    R = mat33_to_f64(rotation_from_svd_f32(U, sig, V))
    for _k in range(2):  # float32 rounding leaves R 3e-7 off orthonormal: polar steps R <- (R + R^-T) / 2
        R = (R + wp.transpose(wp.inverse(R))) * wp.float64(0.5)
    return refine_rotation(R, Hn, 4)


@wp.func
def cholesky_solve6(A: mat66d, y: vec6d) -> vec6d:
    """Solve A x = y for a symmetric positive (semi-)definite 6x6 A (Cholesky; pivots floored at 1e-300)."""
    L = mat66d()
    for j in range(6):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        d = wp.sqrt(wp.max(d, wp.float64(1e-300)))
        L[j, j] = d
        for i in range(j + 1, 6):
            v = A[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / d
    z = vec6d()
    for i in range(6):
        v = y[i]
        for k in range(i):
            v -= L[i, k] * z[k]
        z[i] = v / L[i, i]
    x = vec6d()
    for ii in range(6):
        i = 5 - ii
        v = z[i]
        for k in range(i + 1, 6):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]
    return x


@wp.func
def regularized_ray_system(A: mat66d) -> mat66d:
    """The ray fit's normal matrix with each diagonal block lifted by 1e-12 of its own trace: the rotation block
    (rows 0-2) is in m^2, the translation block (rows 3-5) dimensionless, so one shared trace would mix units and the
    fit would change with the scene's scale; per block it is invariant to the unit of length."""
    tr_r = A[0, 0] + A[1, 1] + A[2, 2]
    tr_t = A[3, 3] + A[4, 4] + A[5, 5]
    B = mat66d()
    for ii in range(6):
        for jj in range(6):
            B[ii, jj] = A[ii, jj]
    for ii in range(3):
        B[ii, ii] = B[ii, ii] + wp.float64(1e-12) * tr_r
        B[ii + 3, ii + 3] = B[ii + 3, ii + 3] + wp.float64(1e-12) * tr_t
    return B


@wp.func
def popcount64(m: wp.int64) -> int:
    """Number of set bits of ``m``."""
    n = int(0)
    for k in range(64):
        n += int((m >> wp.int64(k)) & wp.int64(1))
    return n


@wp.func
def fit_ray_motion(moments: VoxelMoments, s: int, v: int, u: wp.float64, n: int):
    """The ray fit of voxel ``v`` of scale ``s`` (module docstring) from its ray moments (unit ``u``, metres): (R, t,
    ss0, ss1), ss0 and ss1 the ray-projected squared residual sums (m^2) of the static motion and of the fit;
    translation only (R = I) with fewer than three correspondences."""
    # minimise sum |P_i (R a_i + t - b_i)|^2 linearised at R = I: A x = y, x = (omega, t)
    R = wp.identity(n=3, dtype=wp.float64)
    t = wp.vec3d()
    A = mat66d()
    y = vec6d()
    for ii in range(6):
        y[ii] = moment_ray(moments, s, v, 36 + ii, u)
        for jj in range(6):
            A[ii, jj] = moment_ray(moments, s, v, ii * 6 + jj, u)
    x = vec6d()
    if n >= 3:
        x = cholesky_solve6(regularized_ray_system(A), y)
        R = rodrigues(wp.vec3d(x[0], x[1], x[2]))
        t = wp.vec3d(x[3], x[4], x[5])
    else:  # translation only: the t-block A22 t = y2
        A22 = wp.mat33d(A[3, 3], A[3, 4], A[3, 5], A[4, 3], A[4, 4], A[4, 5], A[5, 3], A[5, 4], A[5, 5])
        t = wp.inverse(A22) * wp.vec3d(y[3], y[4], y[5])
        for ii in range(3):
            x[3 + ii] = t[ii]
    c0 = moment_ray(moments, s, v, 42, u)
    ss1 = wp.max(c0 - wp.float64(2.0) * wp.dot(x, y) + wp.dot(x, A * x), wp.float64(0.0))
    return R, t, c0, ss1


@wp.func
def fit_kabsch_motion(H: wp.mat33d, ma: wp.vec3d, mb: wp.vec3d, saa: wp.float64, sbb: wp.float64, n: int, use_f32: int):
    """Eq. 5-7 and 10 from the centred moments (cross-covariance ``H``, means ``ma``, ``mb``, centred sums of squares
    ``saa``, ``sbb``, metres): (R, t_rel, sum |R a'_i - b'_i|^2), R = I with fewer than three correspondences."""
    R = wp.identity(n=3, dtype=wp.float64)
    if n >= 3:
        if use_f32 == 1:
            R = kabsch_rotation_f32(H)
        else:
            R = kabsch_rotation_f64(H)
    t = mb - R * ma  # Eq. 7 (R = I for fewer than three correspondences)
    # Eq. 10 in closed form: sum |R a'_i - b'_i|^2 = S_aa + S_bb - 2 tr(R H)
    ss1 = wp.max(saa + sbb - wp.float64(2.0) * wp.trace(R * H), wp.float64(0.0))
    return R, t, ss1


@wp.func
def fit_voxel_motion(moments: VoxelMoments, s: int, v: int, u: wp.float64, n: int, use_ray: int, use_f32: int):
    """The motion of voxel ``v`` of scale ``s`` from its ``n`` > 0 correspondences' moments (unit ``u``, metres): (R,
    t_rel, ss0, ss1, residual dimensions per correspondence), ss0 and ss1 the squared residual sums (m^2) of the
    static motion (R = I, t = 0) and of the fit; the ray fit with ``use_ray``, else Kabsch (float32 SVD with
    ``use_f32``)."""
    fn = wp.float64(n)
    ma = moment_sum_a(moments, s, v, u) / fn
    mb = moment_sum_b(moments, s, v, u) / fn
    sab = moment_sum_ab(moments, s, v, u)
    sq = moment_sum_sq(moments, s, v, u)
    H = sab - wp.outer(ma, mb) * fn  # Eq. 6, centred cross-covariance
    saa = wp.max(sq[0] - fn * wp.dot(ma, ma), wp.float64(0.0))
    sbb = wp.max(sq[1] - fn * wp.dot(mb, mb), wp.float64(0.0))
    # residual of "static" (R = I, t = 0): sum |a_i - b_i|^2 from the raw moments
    ss0 = wp.max(sq[0] + sq[1] - wp.float64(2.0) * wp.trace(sab), wp.float64(0.0))
    if use_ray == 1:
        R, t, c0, ss1 = fit_ray_motion(moments, s, v, u, n)
        return R, t, c0, ss1, wp.float64(2.0)
    R, t, ss1 = fit_kabsch_motion(H, ma, mb, saa, sbb, n, use_f32)
    return R, t, ss0, ss1, wp.float64(3.0)


@wp.func
def check_significance(
    n: int,
    fn: wp.float64,
    obs_dims: wp.float64,
    ss0: wp.float64,
    ss1: wp.float64,
    chi2_trans: wp.float64,
    chi2_rigid: wp.float64,
    obs_per_corr: wp.float64,
) -> bool:
    """The significance test: the fit's gain ss0 - ss1 over the static motion (m^2) beats the chi-square threshold of
    its dof (3 translation only, below three correspondences; 6 rigid) times its residual variance, counted in
    independent observations (``obs_per_corr`` correspondences each; ``obs_dims`` residual dimensions per
    correspondence)."""
    dof = wp.float64(6.0)
    thr = chi2_rigid
    if n < 3:
        dof = wp.float64(3.0)
        thr = chi2_trans
    dof_res = wp.max(obs_dims * fn - dof, wp.float64(1.0))
    sigma2 = ss1 / dof_res
    gain = ss0 - ss1
    return gain > thr * sigma2 * obs_per_corr and ss0 > wp.float64(0.0)


@wp.kernel
def solve_voxel_kabsch(
    # reads voxels allocated [base + 5 s], adds valid [base + 5 s + 1] and moving [base + 5 s + 4] voxels
    counters: wp.array(dtype=wp.int32),
    counter_base: int,
    moments: VoxelMoments,  # [S, V] per voxel (kernels/voxel_hash.py), relative to the voxel centre
    unit: wp.array(dtype=wp.float64),  # [S] the moments' fixed-point unit, metres (the voxel size)
    floor: wp.array(dtype=wp.float64),  # [S] observation floor tau_obs(s), correspondences
    consensus: int,  # K
    use_significance: int,  # 0 = paper (no test)
    chi2_trans: wp.float64,  # chi-square threshold, 3 dof (translation-only voxels)
    chi2_rigid: wp.float64,  # chi-square threshold, 6 dof
    frame_params: wp.array(dtype=wp.float64),  # [1] correspondences per independent observation (samples/block)
    use_f32: int,  # 1 = float32 SVD + refinement
    use_ray: int,  # 1 = ray-projected fit from the ray moments (voxel_hash docstring), not Kabsch (beyond the paper)
    static_vote: wp.float64,  # a valid voxel with votes >= static_vote * count is held static; 0 = off
    voxel_R: wp.array2d(dtype=wp.mat33d),  # [S, V] out
    voxel_t: wp.array2d(dtype=wp.vec3d),  # [S, V] out: t_rel, metres
    voxel_rho: wp.array2d(dtype=wp.float64),  # [S, V] out: RMS residual (Eq. 10), metres
    voxel_valid: wp.array2d(dtype=wp.int32),  # [S, V] out: 0 invalid, 1 valid static (identity), 2 valid moving
    voxel_ncams: wp.array2d(dtype=wp.int32),  # [S, V] out: distinct cameras
    voxel_inliers: wp.array2d(dtype=wp.int32),  # [S, V] out: zeroed for the eta pass
):
    s, v = wp.tid()
    nvox = wp.min(counters[counter_base + 5 * s], moments.count.shape[1])
    if v >= nvox:
        return
    n = moments.count[s, v]
    voxel_inliers[s, v] = 0
    fn = wp.float64(n)
    ncam = popcount64(moments.mask[s, v])
    voxel_ncams[s, v] = ncam
    R = wp.identity(n=3, dtype=wp.float64)
    t = wp.vec3d()
    rho = wp.float64(0.0)
    valid = VALID_NONE
    if n > 0:
        R, t, ss0, ss1, obs_dims = fit_voxel_motion(moments, s, v, unit[s], n, use_ray, use_f32)
        rho = wp.sqrt(ss1 / fn)
        if fn >= floor[s] and ncam >= consensus:
            valid = VALID_MOVING
            if static_vote > wp.float64(0.0) and wp.float64(moments.votes[s, v]) >= static_vote * fn:
                valid = VALID_STATIC
            elif use_significance == 1:
                if not check_significance(n, fn, obs_dims, ss0, ss1, chi2_trans, chi2_rigid, frame_params[0]):
                    valid = VALID_STATIC
        if valid == VALID_STATIC:
            R = wp.identity(n=3, dtype=wp.float64)
            t = wp.vec3d()
            rho = wp.sqrt(ss0 / fn)
    voxel_R[s, v] = R
    voxel_t[s, v] = t
    voxel_rho[s, v] = rho
    voxel_valid[s, v] = valid
    if valid != VALID_NONE:
        wp.atomic_add(counters, counter_base + 5 * s + 1, 1)
    if valid == VALID_MOVING:
        wp.atomic_add(counters, counter_base + 5 * s + 4, 1)


@wp.kernel
def count_voxel_inliers(
    corr_ps: wp.array(dtype=wp.vec3d),  # [P] metres, world
    corr_pd: wp.array(dtype=wp.vec3d),  # [P] metres, world
    num_corr: wp.array(dtype=wp.int32),  # [1]
    corr_vid: wp.array2d(dtype=wp.int32),  # [S, P] voxel id (-1: none)
    voxel_center: wp.array2d(dtype=wp.vec3d),  # [S, V] metres, world
    voxel_R: wp.array2d(dtype=wp.mat33d),  # [S, V]
    voxel_t: wp.array2d(dtype=wp.vec3d),  # [S, V] t_rel, metres
    tau_in: wp.float64,  # inlier tolerance, metres
    corr_cam: wp.array(dtype=wp.int32),  # [P] camera index (ray fit)
    cam_center: wp.array(dtype=wp.vec3d),  # [C] metres, world (ray fit)
    use_ray: int,  # 1: the residual is the ray-projected P r_i
    ray_eps: wp.float64,
    voxel_inliers: wp.array2d(dtype=wp.int32),  # [S, V] += 1 per r_i < tau_in (Eq. 10)
):
    s, i = wp.tid()
    if i >= num_corr[0]:
        return
    vid = corr_vid[s, i]
    if vid < 0:
        return
    c = voxel_center[s, vid]
    r = voxel_R[s, vid] * (corr_ps[i] - c) + voxel_t[s, vid] - (corr_pd[i] - c)
    if use_ray == 1:
        r = ray_projector(wp.normalize(corr_pd[i] - cam_center[corr_cam[i]]), ray_eps) * r
    if wp.length(r) < tau_in:
        wp.atomic_add(voxel_inliers, s, vid, 1)


@wp.kernel
def refine_voxel_ray(
    counters: wp.array(dtype=wp.int32),  # reads voxels allocated [base + 5 s]
    counter_base: int,
    voxel_count: wp.array2d(dtype=wp.int32),  # [S, V]
    voxel_valid: wp.array2d(dtype=wp.int32),  # [S, V] only moving voxels (2) are refined
    voxel_ray: wp.array3d(dtype=wp.float64),  # [S, V, 43] the pass's weighted normal equations
    voxel_weight: wp.array2d(dtype=wp.float64),  # [S, V] sum of the weights
    voxel_R: wp.array2d(dtype=wp.mat33d),  # [S, V] in/out
    voxel_t: wp.array2d(dtype=wp.vec3d),  # [S, V] in/out, t_rel metres
    voxel_rho: wp.array2d(dtype=wp.float64),  # [S, V] out: weighted RMS ray residual after the pass, metres
):
    """Compose the pass's increment with the previous motion: b = dR (R a + t) + dt, so R <- dR R, t <- dR t + dt."""
    s, v = wp.tid()
    nvox = wp.min(counters[counter_base + 5 * s], voxel_count.shape[1])
    if v >= nvox:
        return
    if voxel_valid[s, v] != 2 or voxel_count[s, v] < 3:
        return
    A = mat66d()
    y = vec6d()
    for ii in range(6):
        y[ii] = voxel_ray[s, v, 36 + ii]
        for jj in range(6):
            A[ii, jj] = voxel_ray[s, v, ii * 6 + jj]
    x = cholesky_solve6(regularized_ray_system(A), y)
    dR = rodrigues(wp.vec3d(x[0], x[1], x[2]))
    dt = wp.vec3d(x[3], x[4], x[5])
    voxel_R[s, v] = dR * voxel_R[s, v]
    voxel_t[s, v] = dR * voxel_t[s, v] + dt
    ss = wp.max(voxel_ray[s, v, 42] - wp.float64(2.0) * wp.dot(x, y) + wp.dot(x, A * x), wp.float64(0.0))
    voxel_rho[s, v] = wp.sqrt(ss / wp.max(voxel_weight[s, v], wp.float64(1e-300)))
