"""Photometric tracking (beyond the paper): each voxel's rigid motion since the keyframe, tracked on the decoded train
pictures with a state that carries across frames (codgs_warp/track.py runs it).

Why: the photometric refinement of kernels/photo.py corrects the codec fit, and is held to it (it starts there and its
guard asks it to beat it). The codec's estimates are biased low, so a refinement anchored to them inherits the bias.
The tracker instead keeps, per voxel v of the keyframe, its own rigid transform since the keyframe,
``X' = c_v + t_v + R_v (X - c_v)`` (``c_v`` the centroid of the voxel's keyframe means, ``X`` a keyframe point), and
per P-frame:

* :func:`track_codec_fit`: the codec fit as a voxel transform (the mean displacement of the voxel's Gaussians and
  the normalised mean of their rotations since the keyframe), and whether the codec left the voxel at its keyframe
  pose (still: held there, it costs nothing);
* :func:`track_start`: the cheapest of three start candidates by photometric cost (its own transform of frame t-1 at
  constant velocity, the codec fit, staying put; :func:`track_chunk_costs` sums them); a voxel with too few samples
  takes the codec fit;
* :func:`track_visibility`: a sample enters only where its moved depth lies within ``occlusion_tol`` (relative) of
  the depth the model renders at the start pose (a moving part that now covers the background hides its samples);
* :func:`track_solve_update`: damped Gauss-Newton (Levenberg-Marquardt) on the Huber luminance residual, one
  iteration per launch after a pass of :func:`track_chunk_systems`, each step accepted only where the cost falls,
  iterated only while it falls and the voxel is above the noise; the step is truncated to the eigen-directions of
  the normal matrix the pictures constrain (a forward-facing rig barely sees motion along its view rays: that
  direction gets no step rather than a noisy one);
* :func:`track_guard` (after :func:`track_chunk_costs`): the tracked pose is kept where it beats staying put by a
  margin from the measured noise, else staying put where that beats the codec fit by the margin, else the codec fit
  (the pictures cannot tell);
* :func:`track_follow` (optional): a voxel no train view sees takes the choice of its nearest neighbour with samples;
* :func:`track_chunk_attribute` then :func:`track_attribute_decide` (optional): a Gaussian whose own samples cost no
  more staying put stays put;
* :func:`track_apply`: every Gaussian of a voxel takes its transform from the keyframe pose (Gaussians no train view
  sees follow their voxel), and :func:`track_commit` shifts the state (t-1 becomes t-2).

Parallel sums: samples are stored contiguously per voxel (``TrackSamples.start``), within it by owner, and cut into
chunks of at most :data:`TRACK_CHUNK` contiguous samples of one voxel (``TrackSamples.chunk_voxel`` /
``chunk_begin``). Every pass over the samples is one thread per chunk (``track_chunk_*``): it sums its samples'
residuals, costs and normal equations in sample order in float64 and adds the chunk's sums to its voxel's row of
``TrackVoxels.sums`` as two-word fixed point (kernels/fixed_point.py). One thread per voxel then reads the row (and
clears it for the next pass) and decides: the start candidate, the Levenberg-Marquardt accept / reject and its next
step (``track_solve_update``: the 6 x 6 eigen-solve stays per voxel), the guard. Integer addition is associative, so
the sums, and every decision on them, are the same bits whatever order the chunks run in (on CUDA too); no float
atomic feeds a decision (the noise histogram counts in integers). A thread's serial chain is at most
:data:`TRACK_CHUNK` samples per pass, whatever a voxel's size.

Units: world points float64 metres, luminance in [0, 1], pixels continuous (pixel (row i, col j) has centre
(j + 0.5, i + 0.5)). The rotation parameters of a step are scaled by the voxel size (``lever``, metres) so that the
eigen-truncation compares translation and rotation in the same unit (metres of motion at the voxel's edge).
"""

from __future__ import annotations

import warp as wp

from .anchor import quat_wxyz_to_rotation_f64, vec3_f64
from .fixed_point import fixed_add, fixed_clear, fixed_value
from .kabsch import mat66d, vec6d
from .photo import (
    HIST_BINS,
    HIST_MAX,
    PhotoRig,
    bilinear_grad,
    bilinear_lum,
    huber_cost,
    huber_weight,
    inside_bilinear,
    project_point,
    rotation_from_vector,
)
from .update import quat_wxyz_from_rotation, quat_wxyz_multiply

TRACK_STATS = 8
"""Per-voxel statistics width (``TrackVoxels.stats``): samples of the guard, Huber cost and squared residual sum at
staying put and at the kept pose, the start candidate (0 velocity, 1 codec, 2 staying put, -1 none), the steps
accepted, the cost passes over the voxel's samples (a pass that costs three poses counts three; a Jacobian pass,
which also gives its pose's cost, one)."""
NOISE_SUBSAMPLE = 4
"""Every this many-th sample of a still voxel enters the noise histogram (static content is plentiful)."""
JACOBI_SWEEPS = 10
"""Cyclic Jacobi sweeps of the 6 x 6 eigen-decomposition (converged to float64 precision well before)."""

TRACK_CHUNK = 16
"""Samples one thread of a pass sums in sequence: a voxel's segment is cut into chunks of at most this many contiguous
samples (the longest serial chain per thread and pass, against a voxel's whole segment before)."""
TRACK_SUMS = 30
"""Fixed-point sums per voxel row of ``TrackVoxels.sums``: a Jacobian pass's 21 entries of J^T W J (upper triangle,
row by row; unit lever^-2), 6 of J^T W r (unit lever^-1), the Huber cost, the samples and the squared residual sum
(unit 1); a pass over three poses (:func:`track_chunk_costs`) uses sums 3 j + (0 cost, 1 samples, 2 squares) of
pose j."""
START_POSES = 0
"""``track_chunk_costs`` mode: the start candidates (velocity, codec fit, staying put) of the voxels not held."""
GUARD_POSES = 1
"""``track_chunk_costs`` mode: the guard's poses (tracked, staying put, codec fit) of the entered voxels."""

mat77d = wp.types.matrix(shape=(7, 7), dtype=wp.float64)
"""A voxel's normal equations at one pose: [0:6, 0:6] J^T W J, [0:6, 6] J^T W r, [6, 6] the Huber cost, [6, 0] the
samples, [6, 1] the squared residual sum."""


@wp.struct
class TrackSamples:
    """The GOP's reference samples, stored contiguously per voxel (``start``)."""

    point: wp.array(dtype=wp.vec3d)  # [P] X_0: keyframe surface point, metres, world
    ref: wp.array2d(dtype=wp.float32)  # [L, P] keyframe luminance at each level's blur
    gid: wp.array(dtype=wp.int32)  # [P] owning Gaussian
    vid: wp.array(dtype=wp.int32)  # [P] the owner's voxel
    cam: wp.array(dtype=wp.int32)  # [P] camera
    visible: wp.array(dtype=wp.int32)  # [P] 1 where the sample passed this frame's occlusion test
    start: wp.array(dtype=wp.int32)  # [V + 1] voxel v's samples are start[v] .. start[v + 1] - 1 (sorted by owner)
    chunk_voxel: wp.array(dtype=wp.int32)  # [K] the voxel of chunk k (chunks of a voxel in order, voxels ascending)
    chunk_begin: wp.array(dtype=wp.int32)  # [K] its first sample; it ends at min(+ TRACK_CHUNK, its voxel's end)


@wp.struct
class TrackVoxels:
    """The tracker's per-voxel state (V voxels of the GOP)."""

    center: wp.array(dtype=wp.vec3d)  # [V] c_v: centroid of the voxel's keyframe means, metres
    gstart: wp.array(dtype=wp.int32)  # [V + 1] voxel v's Gaussians are gorder[gstart[v] .. gstart[v + 1] - 1]
    gorder: wp.array(dtype=wp.int32)  # [N'] Gaussian ids sorted by voxel
    rot: wp.array(dtype=wp.mat33d)  # [V] R_v of frame t (being solved, then kept)
    shift: wp.array(dtype=wp.vec3d)  # [V] t_v of frame t, metres
    rot_prev: wp.array(dtype=wp.mat33d)  # [V] frame t-1's kept transform
    shift_prev: wp.array(dtype=wp.vec3d)  # [V]
    rot_prev2: wp.array(dtype=wp.mat33d)  # [V] frame t-2's
    shift_prev2: wp.array(dtype=wp.vec3d)  # [V]
    rot_codec: wp.array(dtype=wp.mat33d)  # [V] the codec fit as a voxel transform
    shift_codec: wp.array(dtype=wp.vec3d)  # [V]
    still: wp.array(dtype=wp.int32)  # [V] 1 where the codec left every Gaussian of the voxel at its keyframe pose
    enter: wp.array(dtype=wp.int32)  # [V] 1 where the voxel is tracked this frame
    choice: wp.array(dtype=wp.int32)  # [V] 0 staying put, 1 the codec fit, 2 tracked
    stats: wp.array2d(dtype=wp.float64)  # [V, TRACK_STATS]
    sums: wp.array2d(dtype=wp.int64)  # [V, 2 TRACK_SUMS] this pass's sums, fixed point (zero between passes)
    system: wp.array(dtype=mat77d)  # [V] the normal equations at the accepted pose (track_solve_update)
    trial_rot: wp.array(dtype=wp.mat33d)  # [V] the pose of the step under trial
    trial_shift: wp.array(dtype=wp.vec3d)  # [V] metres
    active: wp.array(dtype=wp.int32)  # [V] 1 where the voxel's chunks sum the trial pose in this pass
    damping: wp.array(dtype=wp.float64)  # [V] the Levenberg-Marquardt damping of the voxel's next step
    rejected: wp.array(dtype=wp.int32)  # [V] steps rejected in a row


@wp.struct
class TrackFrame:
    """Frame t's pictures at one level of blur and the per-frame constants."""

    lum: wp.array3d(dtype=wp.float32)  # [C, H, W] luminance of frame t at this level's blur
    grad: wp.array3d(dtype=wp.vec2)  # [C, H, W] its gradient, luminance per pixel
    camera_ok: wp.array(dtype=wp.int32)  # [C] 1 where camera c's picture of frame t decoded
    level: int  # row of TrackSamples.ref
    huber: wp.float64  # Huber scale, luminance (k sigma)
    use_visible: int  # 1: only samples with TrackSamples.visible take part


@wp.func
def moved_point(X: wp.vec3d, R: wp.mat33d, t: wp.vec3d, c: wp.vec3d) -> wp.vec3d:
    """X' = c + t + R (X - c)."""
    return c + t + R * (X - c)


@wp.func
def quat_to_rotation_d(q: wp.vec4d) -> wp.mat33d:
    """Rotation (float64) of a wxyz quaternion (normalised here; zero gives the identity)."""
    return quat_wxyz_to_rotation_f64(wp.vec4(float(q[0]), float(q[1]), float(q[2]), float(q[3])))


@wp.func
def sample_residual(
    samples: TrackSamples, rig: PhotoRig, frame: TrackFrame, p: int, R: wp.mat33d, t: wp.vec3d, c: wp.vec3d
) -> wp.vec2d:
    """(r, 1): sample p's luminance residual at the pose (R, t) about c, or (0, 0) where it is not usable (camera
    without a picture, occluded, behind the near plane or outside the image)."""
    cam = samples.cam[p]
    if frame.camera_ok[cam] == 0 or (frame.use_visible != 0 and samples.visible[p] == 0):
        return wp.vec2d()
    X = moved_point(samples.point[p], R, t, c)
    uvz = project_point(rig.K[cam], rig.view_R[cam], rig.view_t[cam], X)
    u = wp.vec2d(uvz[0], uvz[1])
    if uvz[2] <= rig.near or not inside_bilinear(u, rig.width, rig.height):
        return wp.vec2d()
    return wp.vec2d(bilinear_lum(frame.lum, cam, u) - wp.float64(samples.ref[frame.level, p]), wp.float64(1.0))


@wp.func
def range_system(
    samples: TrackSamples,
    rig: PhotoRig,
    frame: TrackFrame,
    begin: int,
    end: int,
    R: wp.mat33d,
    t: wp.vec3d,
    c: wp.vec3d,
    lever: wp.float64,
) -> mat77d:
    """The normal equations (:data:`mat77d`) of samples ``begin`` .. ``end`` - 1 of one voxel at the pose (R, t)
    about c, summed in sample order; the rotation columns are scaled by 1 / ``lever``."""
    out = mat77d()
    for p in range(begin, end):
        cam = samples.cam[p]
        if frame.camera_ok[cam] == 0 or (frame.use_visible != 0 and samples.visible[p] == 0):
            continue
        X = moved_point(samples.point[p], R, t, c)
        uvz = project_point(rig.K[cam], rig.view_R[cam], rig.view_t[cam], X)
        u = wp.vec2d(uvz[0], uvz[1])
        if uvz[2] <= rig.near or not inside_bilinear(u, rig.width, rig.height):
            continue
        r = bilinear_lum(frame.lum, cam, u) - wp.float64(samples.ref[frame.level, p])
        out[6, 6] = out[6, 6] + huber_cost(r, frame.huber)
        out[6, 0] = out[6, 0] + wp.float64(1.0)
        out[6, 1] = out[6, 1] + r * r
        K = rig.K[cam]
        Rw = rig.view_R[cam]
        z = uvz[2]
        Xc = Rw * X + rig.view_t[cam]
        gi = bilinear_grad(frame.grad, cam, u)
        du = wp.vec3d(K[0, 0] / z, wp.float64(0.0), -K[0, 0] * Xc[0] / (z * z))
        dv = wp.vec3d(wp.float64(0.0), K[1, 1] / z, -K[1, 1] * Xc[1] / (z * z))
        jd = wp.transpose(Rw) * (gi[0] * du + gi[1] * dv)  # d r / d (translation), per metre
        jw = wp.cross(X - (c + t), jd) / lever  # d r / d (rotation x lever), per metre at the lever
        J = vec6d(jd[0], jd[1], jd[2], jw[0], jw[1], jw[2])
        w = huber_weight(r, frame.huber)
        for a in range(6):
            for b in range(6):
                out[a, b] = out[a, b] + w * J[a] * J[b]
            out[a, 6] = out[a, 6] + w * J[a] * r
    return out


@wp.func
def chunk_range(samples: TrackSamples, k: int) -> wp.vec2i:
    """(begin, end) of chunk k's samples."""
    b = samples.chunk_begin[k]
    return wp.vec2i(b, wp.min(b + TRACK_CHUNK, samples.start[samples.chunk_voxel[k] + 1]))


@wp.func
def add_system(sums: wp.array2d(dtype=wp.int64), v: int, S: mat77d, lever: wp.float64):
    """Add the normal equations ``S`` to row v of ``sums`` (:data:`TRACK_SUMS`' layout)."""
    one = wp.float64(1.0)
    ua = one / (lever * lever)
    ug = one / lever
    k = int(0)
    for a in range(6):
        for b in range(a, 6):
            fixed_add(sums, v, k, S[a, b], ua)
            k += 1
        fixed_add(sums, v, 21 + a, S[a, 6], ug)
    fixed_add(sums, v, 27, S[6, 6], one)
    fixed_add(sums, v, 28, S[6, 0], one)
    fixed_add(sums, v, 29, S[6, 1], one)


@wp.func
def read_system(sums: wp.array2d(dtype=wp.int64), v: int, lever: wp.float64) -> mat77d:
    """Row v of ``sums`` as normal equations (the inverse of :func:`add_system`), and the row cleared."""
    one = wp.float64(1.0)
    ua = one / (lever * lever)
    ug = one / lever
    S = mat77d()
    k = int(0)
    for a in range(6):
        for b in range(a, 6):
            x = fixed_value(sums, v, k, ua)
            S[a, b] = x
            S[b, a] = x
            k += 1
        S[a, 6] = fixed_value(sums, v, 21 + a, ug)
    S[6, 6] = fixed_value(sums, v, 27, one)
    S[6, 0] = fixed_value(sums, v, 28, one)
    S[6, 1] = fixed_value(sums, v, 29, one)
    fixed_clear(sums, v)
    return S


@wp.func
def read_pose_cost(sums: wp.array2d(dtype=wp.int64), v: int, j: int) -> wp.vec3d:
    """(Huber cost, samples, squared residual sum) of pose j of a three-pose pass (row v of ``sums``)."""
    one = wp.float64(1.0)
    return wp.vec3d(
        fixed_value(sums, v, 3 * j, one), fixed_value(sums, v, 3 * j + 1, one), fixed_value(sums, v, 3 * j + 2, one)
    )


@wp.kernel
def track_chunk_systems(
    samples: TrackSamples,
    rig: PhotoRig,
    frame: TrackFrame,
    vox: TrackVoxels,
    lever: wp.float64,  # voxel size, metres
    at_current: int,  # 1: the entered voxels at their current pose (rot, shift); 0: the active ones at the trial pose
):
    """Per chunk: its samples' normal equations at its voxel's pose, added to the voxel's ``sums`` row."""
    k = wp.tid()
    v = samples.chunk_voxel[k]
    if (at_current != 0 and vox.enter[v] == 0) or (at_current == 0 and vox.active[v] == 0):
        return
    R = vox.trial_rot[v]
    t = vox.trial_shift[v]
    if at_current != 0:
        R = vox.rot[v]
        t = vox.shift[v]
    e = chunk_range(samples, k)
    add_system(vox.sums, v, range_system(samples, rig, frame, e[0], e[1], R, t, vox.center[v], lever), lever)


@wp.kernel
def track_codec_fit(
    vox: TrackVoxels,
    key_means: wp.array(dtype=wp.vec3),  # [N] keyframe means, metres
    key_quats: wp.array(dtype=wp.vec4),  # [N] keyframe quaternions, wxyz
    means: wp.array(dtype=wp.vec3),  # [N] after the codec update
    quats: wp.array(dtype=wp.vec4),  # [N]
):
    """Per voxel: the codec fit as (rot_codec, shift_codec) and ``still`` (every Gaussian exactly at its keyframe
    pose). Rotation: the normalised mean of the Gaussians' rotation quaternions since the keyframe (sign-aligned);
    translation: their mean displacement (the centroid moves by t_v)."""
    v = wp.tid()
    q = wp.vec4d()
    d = wp.vec3d()
    still = int(1)
    n = vox.gstart[v + 1] - vox.gstart[v]
    for i in range(vox.gstart[v], vox.gstart[v + 1]):
        g = vox.gorder[i]
        m = means[g]
        km = key_means[g]
        if m[0] != km[0] or m[1] != km[1] or m[2] != km[2] or quats[g][0] != key_quats[g][0]:
            still = 0
        d = d + vec3_f64(m) - vec3_f64(km)
        Rg = quat_wxyz_to_rotation_f64(quats[g]) * wp.transpose(quat_wxyz_to_rotation_f64(key_quats[g]))
        qg = quat_wxyz_from_rotation(Rg)
        if wp.dot(qg, q) < wp.float64(0.0):
            qg = -qg
        q = q + qg
    vox.still[v] = still
    vox.rot_codec[v] = wp.identity(n=3, dtype=wp.float64)
    vox.shift_codec[v] = wp.vec3d()
    if n > 0 and still == 0:
        vox.rot_codec[v] = quat_to_rotation_d(q)
        vox.shift_codec[v] = d / wp.float64(n)


@wp.func
def velocity_pose_rot(vox: TrackVoxels, v: int, velocity: int) -> wp.mat33d:
    """Frame t-1's rotation at constant velocity: (R_1 R_2^T) R_1 (``velocity`` 0: R_1)."""
    R1 = vox.rot_prev[v]
    if velocity == 0:
        return R1
    return R1 * wp.transpose(vox.rot_prev2[v]) * R1


@wp.func
def velocity_pose_shift(vox: TrackVoxels, v: int, velocity: int) -> wp.vec3d:
    """Frame t-1's translation at constant velocity: t_1 + (t_1 - t_2) (``velocity`` 0: t_1)."""
    t1 = vox.shift_prev[v]
    if velocity == 0:
        return t1
    return t1 + (t1 - vox.shift_prev2[v])


@wp.func
def add_pose_costs(
    samples: TrackSamples,
    rig: PhotoRig,
    frame: TrackFrame,
    sums: wp.array2d(dtype=wp.int64),
    v: int,
    begin: int,
    end: int,
    R: wp.mat33d,
    t: wp.vec3d,
    c: wp.vec3d,
    j: int,
):
    """Add the Huber cost, the usable samples and the squared residuals of samples ``begin`` .. ``end`` - 1 at the
    pose (R, t) about c, summed in sample order, to sums 3 j .. 3 j + 2 of row v (unit 1)."""
    cost = wp.float64(0.0)
    n = wp.float64(0.0)
    sq = wp.float64(0.0)
    for p in range(begin, end):
        rr = sample_residual(samples, rig, frame, p, R, t, c)
        if rr[1] != wp.float64(0.0):
            cost += huber_cost(rr[0], frame.huber)
            n += wp.float64(1.0)
            sq += rr[0] * rr[0]
    one = wp.float64(1.0)
    fixed_add(sums, v, 3 * j, cost, one)
    fixed_add(sums, v, 3 * j + 1, n, one)
    fixed_add(sums, v, 3 * j + 2, sq, one)


@wp.kernel
def track_chunk_costs(
    samples: TrackSamples,
    rig: PhotoRig,
    frame: TrackFrame,
    vox: TrackVoxels,
    mode: int,  # START_POSES or GUARD_POSES
    hold: int,  # START_POSES: 1 where a still voxel is held (no pass)
    velocity: int,  # START_POSES: 1 where the t-1 candidate is extrapolated at constant velocity
):
    """Per chunk: the costs of its samples at three poses of its voxel into the voxel's ``sums`` row: at
    ``START_POSES`` (voxels not held) the constant-velocity candidate, the codec fit and staying put; at
    ``GUARD_POSES`` (entered voxels) the tracked pose, staying put and the codec fit."""
    k = wp.tid()
    v = samples.chunk_voxel[k]
    if (mode == START_POSES and vox.still[v] != 0 and hold != 0) or (mode != START_POSES and vox.enter[v] == 0):
        return
    ident = wp.identity(n=3, dtype=wp.float64)
    R0 = vox.rot[v]
    t0 = vox.shift[v]
    R1 = ident
    t1 = wp.vec3d()
    R2 = vox.rot_codec[v]
    t2 = vox.shift_codec[v]
    if mode == START_POSES:
        R0 = velocity_pose_rot(vox, v, velocity)
        t0 = velocity_pose_shift(vox, v, velocity)
        R1 = vox.rot_codec[v]
        t1 = vox.shift_codec[v]
        R2 = ident
        t2 = wp.vec3d()
    e = chunk_range(samples, k)
    c = vox.center[v]
    add_pose_costs(samples, rig, frame, vox.sums, v, e[0], e[1], R0, t0, c, 0)
    add_pose_costs(samples, rig, frame, vox.sums, v, e[0], e[1], R1, t1, c, 1)
    add_pose_costs(samples, rig, frame, vox.sums, v, e[0], e[1], R2, t2, c, 2)


@wp.func
def few_sample_choice(vox: TrackVoxels, v: int, ci: wp.vec3d, cc: wp.vec3d, s: wp.float64, margin: wp.float64):
    """Voxel v, with too few samples to track: staying put (choice 0 at the identity) where its Huber cost ``ci`` (cost,
    samples, squares) beats the codec fit's ``cc`` by the noise margin ``margin s^2 sqrt(n)``; else it keeps the codec
    fit. Both are fixed poses (nothing is fitted to these samples), so the noise margin alone guards the choice."""
    n = ci[1]
    if n > wp.float64(0.0) and ci[0] < cc[0] - margin * s * s * wp.sqrt(n):
        vox.rot[v] = wp.identity(n=3, dtype=wp.float64)
        vox.shift[v] = wp.vec3d()
        vox.choice[v] = 0


@wp.kernel
def track_start(
    vox: TrackVoxels,  # sums: the three candidates' costs (track_chunk_costs at START_POSES)
    hold: int,  # 1: a still voxel (the codec saw no motion) stays put and costs nothing
    velocity: int,  # 1: the t-1 candidate is extrapolated at constant velocity
    min_samples: int,
    few: int,  # 1: a voxel with too few samples stays put where that beats the codec fit by the noise margin
    sigma: wp.array(dtype=wp.float64),  # [1] noise level, luminance (``few``)
    margin: wp.float64,  # z of the noise margin z sigma^2 sqrt(n) (``few``; Huber cost)
):
    """Per voxel: the cheapest start candidate into (rot, shift), ``enter`` and the choice so far (its ``sums`` row
    read and cleared). A voxel with fewer than ``min_samples`` samples is not entered: it keeps the codec fit, or
    with ``few`` :func:`few_sample_choice`."""
    v = wp.tid()
    vox.enter[v] = 0
    vox.stats[v, 4] = wp.float64(-1.0)
    ident = wp.identity(n=3, dtype=wp.float64)
    zero = wp.vec3d()
    vox.rot[v] = vox.rot_codec[v]
    vox.shift[v] = vox.shift_codec[v]
    vox.choice[v] = 1
    if vox.still[v] != 0 and hold != 0:
        vox.rot[v] = ident
        vox.shift[v] = zero
        vox.choice[v] = 0
        return
    cv = read_pose_cost(vox.sums, v, 0)
    cc = read_pose_cost(vox.sums, v, 1)
    ci = read_pose_cost(vox.sums, v, 2)
    fixed_clear(vox.sums, v)
    vox.stats[v, 7] = wp.float64(3.0)
    if ci[1] < wp.float64(min_samples):
        if few != 0:
            few_sample_choice(vox, v, ci, cc, sigma[0], margin)
        return  # the pictures say too little here to track: the codec fit (or staying put, ``few``)
    best = int(1)
    if cv[0] < cc[0]:
        best = 0
    if ci[0] < wp.min(cv[0], cc[0]):
        best = 2
    if best == 0:
        vox.rot[v] = velocity_pose_rot(vox, v, velocity)
        vox.shift[v] = velocity_pose_shift(vox, v, velocity)
    elif best == 2:
        vox.rot[v] = ident
        vox.shift[v] = zero
    vox.stats[v, 4] = wp.float64(best)
    vox.enter[v] = 1
    vox.choice[v] = 2


@wp.func
def occlusion_probe(samples: TrackSamples, rig: PhotoRig, vox: TrackVoxels, p: int, Wd: int, Hd: int) -> wp.vec3d:
    """(dx, dy, z) of the occlusion test of sample p: the pixel of a ``Wd`` x ``Hd`` depth map that its moved point
    falls in (clamped to the map) and its z-depth, metres; (0, 0, 0) where its voxel does not enter or the point lies
    at or behind the near plane (the sample is then not visible; an accepted z is above the positive near plane)."""
    v = samples.vid[p]
    if vox.enter[v] == 0:
        return wp.vec3d()
    cam = samples.cam[p]
    X = moved_point(samples.point[p], vox.rot[v], vox.shift[v], vox.center[v])
    uvz = project_point(rig.K[cam], rig.view_R[cam], rig.view_t[cam], X)
    if uvz[2] <= rig.near:
        return wp.vec3d()
    dx = wp.clamp(int(wp.floor(uvz[0] * wp.float64(Wd) / wp.float64(rig.width))), 0, Wd - 1)
    dy = wp.clamp(int(wp.floor(uvz[1] * wp.float64(Hd) / wp.float64(rig.height))), 0, Hd - 1)
    return wp.vec3d(wp.float64(dx), wp.float64(dy), uvz[2])


@wp.func
def probe_visible(probe: wp.vec3d, D: wp.float64, occlusion_tol: wp.float64) -> int:
    """1 where the probed sample (:func:`occlusion_probe`) is usable and its depth is not behind the model's depth
    ``D`` at its pixel (metres, 0: none) by more than ``occlusion_tol`` of it, else 0."""
    if probe[2] == wp.float64(0.0):
        return 0
    if D > wp.float64(0.0) and probe[2] > D * (wp.float64(1.0) + occlusion_tol):
        return 0
    return 1


@wp.func
def sample_visibility(
    samples: TrackSamples,
    rig: PhotoRig,
    vox: TrackVoxels,
    depth: wp.array3d(dtype=wp.float32),
    occlusion_tol: wp.float64,
    p: int,
) -> int:
    """1 where sample p's voxel enters and its moved depth is not behind the rendered ``depth`` [C, Hd, Wd] by more
    than ``occlusion_tol`` of it (at the depth map's own resolution), else 0."""
    probe = occlusion_probe(samples, rig, vox, p, depth.shape[2], depth.shape[1])
    if probe[2] == wp.float64(0.0):
        return 0
    D = wp.float64(depth[samples.cam[p], int(probe[1]), int(probe[0])])
    return probe_visible(probe, D, occlusion_tol)


@wp.kernel
def track_visibility(
    samples: TrackSamples,
    rig: PhotoRig,
    vox: TrackVoxels,
    depth: wp.array3d(dtype=wp.float32),  # [C, Hd, Wd] z-depth of the model at the start pose, metres (0: none)
    occlusion_tol: wp.float64,  # relative
):
    """Per sample: visible where its voxel enters and its moved depth is not behind the rendered depth by more than
    ``occlusion_tol`` of it (:func:`sample_visibility`; the tracker runs kernels/track_schedule.py
    ``track_chunk_visibility`` on its listed chunks instead)."""
    p = wp.tid()
    samples.visible[p] = sample_visibility(samples, rig, vox, depth, occlusion_tol, p)


@wp.func
def jacobi_eigen6(A: mat66d, sweeps: int, n: int) -> mat66d:
    """Eigenvectors (columns) of the symmetric 6 x 6 ``A`` by ``sweeps`` cyclic Jacobi rotations over its leading
    ``n`` x ``n`` block (6), in a fixed order.

    The counts are arguments, not constants, so that Warp keeps these loops as loops: unrolled (10 sweeps x 15 pairs x
    3 row/column updates, each a copy of the 36-entry matrix) the module took NVRTC over fifteen minutes to compile
    for one GPU. The floating-point operations and their order are the same either way."""
    V = wp.identity(n=6, dtype=wp.float64)
    B = A
    for _sweep in range(sweeps):
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = B[p, q]
                if wp.abs(apq) > wp.float64(1.0e-300):
                    theta = (B[q, q] - B[p, p]) / (wp.float64(2.0) * apq)
                    sg = wp.float64(1.0)
                    if theta < wp.float64(0.0):
                        sg = wp.float64(-1.0)
                    tt = sg / (wp.abs(theta) + wp.sqrt(theta * theta + wp.float64(1.0)))
                    cs = wp.float64(1.0) / wp.sqrt(tt * tt + wp.float64(1.0))
                    sn = tt * cs
                    for k in range(n):  # B <- B G (columns p, q)
                        bkp = B[k, p]
                        bkq = B[k, q]
                        B[k, p] = cs * bkp - sn * bkq
                        B[k, q] = sn * bkp + cs * bkq
                    for k in range(n):  # B <- G^T B (rows p, q)
                        bpk = B[p, k]
                        bqk = B[q, k]
                        B[p, k] = cs * bpk - sn * bqk
                        B[q, k] = sn * bpk + cs * bqk
                    for k in range(n):
                        vkp = V[k, p]
                        vkq = V[k, q]
                        V[k, p] = cs * vkp - sn * vkq
                        V[k, q] = sn * vkp + cs * vkq
    return V


@wp.func
def truncated_step(S: mat77d, damping: wp.float64, weak: wp.float64) -> vec6d:
    """The damped Gauss-Newton step -sum_i u_i (u_i . g) / (l_i + damping mean(l)) over the eigenpairs (l_i, u_i) of
    J^T W J with l_i > ``weak`` max(l): directions the pictures barely constrain get no step."""
    A = mat66d()
    for a in range(6):
        for b in range(6):
            A[a, b] = S[a, b]
    U = jacobi_eigen6(A, JACOBI_SWEEPS, 6)
    lam = vec6d()
    lmax = wp.float64(0.0)
    lsum = wp.float64(0.0)
    for i in range(6):
        ui = vec6d(U[0, i], U[1, i], U[2, i], U[3, i], U[4, i], U[5, i])
        lam[i] = wp.dot(ui, A * ui)
        lmax = wp.max(lmax, lam[i])
        lsum += lam[i]
    x = vec6d()
    if lmax <= wp.float64(0.0):
        return x
    mu = damping * lsum / wp.float64(6.0)
    for i in range(6):
        if lam[i] > weak * lmax:
            ui = vec6d(U[0, i], U[1, i], U[2, i], U[3, i], U[4, i], U[5, i])
            gi = wp.float64(0.0)
            for a in range(6):
                gi += ui[a] * S[a, 6]
            x = x - ui * (gi / (lam[i] + mu))
    return x


@wp.func
def set_trial_pose(
    vox: TrackVoxels, v: int, S: mat77d, damping: wp.float64, weak: wp.float64, lever: wp.float64, max_angle: wp.float64
):
    """Voxel v's trial pose: the damped, eigen-truncated step of the normal equations ``S`` from its pose (rot,
    shift), the translation held to half a voxel and the rotation to ``max_angle``."""
    x = truncated_step(S, damping, weak)
    ed = wp.vec3d(x[0], x[1], x[2])
    ew = wp.vec3d(x[3], x[4], x[5]) / lever
    if wp.length(ed) > wp.float64(0.5) * lever:
        ed = ed * (wp.float64(0.5) * lever / wp.length(ed))
    if wp.length(ew) > max_angle:
        ew = ew * (max_angle / wp.length(ew))
    vox.trial_rot[v] = rotation_from_vector(ew) * vox.rot[v]
    vox.trial_shift[v] = vox.shift[v] + ed


@wp.kernel
def track_solve_update(
    vox: TrackVoxels,  # sums: the normal equations of this pass (track_chunk_systems)
    first: int,  # 1: the pass was at the current pose (a level's start); 0: at the trial pose of the last step
    last: int,  # 1: no further step (the level's last pass)
    damping: wp.float64,  # initial Levenberg-Marquardt damping (fraction of the mean eigenvalue)
    weak: wp.float64,  # eigen-truncation: directions below this fraction of the largest eigenvalue get no step
    quiet: wp.float64,  # a voxel whose mean cost is within this factor of the noise's (sigma^2 / 2) stops
    noise_cost: wp.float64,  # sigma^2 / 2, the mean Huber cost of pure noise
    lever: wp.float64,  # voxel size, metres
    max_angle: wp.float64,  # largest rotation of one step, radians (the translation's: half a voxel)
):
    """Per entered voxel, after a pass of :func:`track_chunk_systems`: one damped, eigen-truncated Gauss-Newton
    iteration of the Levenberg-Marquardt loop. The trial step is accepted only where the cost falls (rejected: the
    damping grows tenfold; two rejections in a row end the solve), then, unless ``last``, the next step is set where
    the voxel is still above the noise (``active``). A level is a pass at the current pose (``first``), then up to
    ``iterations`` pairs (pass at the trial pose, this kernel), the last with ``last``."""
    v = wp.tid()
    if vox.enter[v] == 0 or (first == 0 and vox.active[v] == 0):
        return
    T = read_system(vox.sums, v, lever)
    vox.stats[v, 7] += wp.float64(1.0)
    vox.active[v] = 0
    if first != 0:
        vox.system[v] = T
        vox.damping[v] = damping
        vox.rejected[v] = 0
    elif T[6, 6] < vox.system[v][6, 6]:
        vox.rot[v] = vox.trial_rot[v]
        vox.shift[v] = vox.trial_shift[v]
        vox.system[v] = T
        vox.stats[v, 5] += wp.float64(1.0)
        vox.damping[v] = wp.max(vox.damping[v] * wp.float64(0.3), wp.float64(1.0e-6))
        vox.rejected[v] = 0
    else:
        vox.damping[v] = vox.damping[v] * wp.float64(10.0)
        vox.rejected[v] += 1
    S = vox.system[v]
    n = S[6, 0]
    if last != 0 or n <= wp.float64(0.0) or S[6, 6] <= quiet * noise_cost * n or vox.rejected[v] >= 2:
        return
    set_trial_pose(vox, v, S, vox.damping[v], weak, lever, max_angle)
    vox.active[v] = 1


@wp.kernel
def track_guard(
    vox: TrackVoxels,  # sums: the costs at the tracked pose, staying put and the codec fit (GUARD_POSES)
    sigma: wp.array(dtype=wp.float64),  # [1] noise level, luminance
    margin: wp.float64,  # z of the noise margin sigma^2 (z sqrt(n) + 3 dof_samples) (Huber cost)
    dof_samples: wp.float64,  # samples per independent observation (neighbours share the blur)
    f_ratio: wp.float64,  # F: the tracked pose's six parameters must also buy F x 6 x its cost per residual dof
    beat_codec: int,  # 1: the tracked pose must beat the codec fit by the same margin too (``track_beat_codec``)
):
    """Per entering voxel, over the same samples (the finest level, with the occlusion test; its ``sums`` row read
    and cleared): the tracked pose where it beats staying put by the margin (the
    noise's ``z sigma^2 sqrt(n)`` plus what six parameters fitted to pure noise buy, ``6 x sigma^2 / 2`` per
    independent observation, and at least the F-test share of its own cost); else staying put where that beats the
    codec fit by the noise margin; else the codec fit (the pictures cannot tell: the codec's estimate stands). With
    ``beat_codec`` the tracked pose must beat the codec fit by the same margin as well. The statistics of the kept
    pose and of staying put."""
    v = wp.tid()
    if vox.enter[v] == 0:
        return
    ident = wp.identity(n=3, dtype=wp.float64)
    sf = read_pose_cost(vox.sums, v, 0)
    si = read_pose_cost(vox.sums, v, 1)
    sc = read_pose_cost(vox.sums, v, 2)
    fixed_clear(vox.sums, v)
    vox.stats[v, 7] += wp.float64(3.0)
    n = si[1]
    s = sigma[0]
    m = s * s * (margin * wp.sqrt(n) + wp.float64(3.0) * dof_samples)
    vox.stats[v, 0] = n
    vox.stats[v, 1] = si[0]
    vox.stats[v, 2] = si[2]
    # like an F test: six parameters fitted to these very samples must buy more than F x 6 x the cost they leave per
    # residual degree of freedom (independent observations - 6); a voxel with fewer than 7 observations is not tracked
    dof = n / dof_samples - wp.float64(6.0)
    mt = wp.max(m, f_ratio * wp.float64(6.0) * sf[0] / wp.max(dof, wp.float64(1.0e-9)))
    if dof < wp.float64(1.0):
        mt = wp.float64(1.0e300)
    kept = sf
    if n > wp.float64(0.0) and sf[0] < si[0] - mt and (beat_codec == 0 or sf[0] < sc[0] - mt):
        kept = sf
    elif n > wp.float64(0.0) and si[0] < sc[0] - m:
        vox.choice[v] = 0
        vox.rot[v] = ident
        vox.shift[v] = wp.vec3d()
        kept = si
    else:
        vox.choice[v] = 1
        vox.rot[v] = vox.rot_codec[v]
        vox.shift[v] = vox.shift_codec[v]
        kept = sc
    vox.stats[v, 3] = kept[2]
    vox.stats[v, 6] = kept[0]


@wp.kernel
def track_follow(
    vox: TrackVoxels,  # the choices of the voxels with samples made (track_start, track_guard)
    donor: wp.array(dtype=wp.int32),  # [V] the nearest voxel with samples of a voxel without any (-1: none, or has)
    hold: int,  # 1: a still voxel stays held
):
    """Per voxel without samples (``donor`` >= 0; ``track_unseen="follow"``): the choice of its donor, the nearest
    neighbour the pictures decided: staying put, the codec fit (its own), or the donor's tracked rigid motion about
    the donor's centre, ``X' = c_d + t_d + R_d (X - c_d)``, as the voxel's own (R_d, c_d + t_d + R_d (c_v - c_d) -
    c_v). Donors have samples and followers none, so no thread reads what another writes."""
    v = wp.tid()
    d = donor[v]
    if d < 0 or (hold != 0 and vox.still[v] != 0):
        return
    ch = vox.choice[d]
    if ch == 0:
        vox.rot[v] = wp.identity(n=3, dtype=wp.float64)
        vox.shift[v] = wp.vec3d()
        vox.choice[v] = 0
    elif ch == 2:
        R = vox.rot[d]
        vox.rot[v] = R
        vox.shift[v] = vox.center[d] + vox.shift[d] + R * (vox.center[v] - vox.center[d]) - vox.center[v]
        vox.choice[v] = 2


@wp.kernel
def track_chunk_attribute(
    samples: TrackSamples,
    rig: PhotoRig,
    frame: TrackFrame,  # the finest level, with the occlusion test
    vox: TrackVoxels,
    # [N, 2 x 3] out (zero before; track_attribute_decide clears what it reads): per Gaussian the Huber cost of its
    # own samples at the tracked pose and at staying put, and their count (those usable at both); fixed point, unit 1
    gauss_sums: wp.array2d(dtype=wp.int64),
):
    """Per chunk of a tracked voxel: each owner's run of samples in it (samples are sorted by voxel, then owner: a
    Gaussian's samples are contiguous, and may span chunks) costed at the tracked pose and at staying put, the run's
    sums added to its owner's row."""
    k = wp.tid()
    v = samples.chunk_voxel[k]
    if vox.choice[v] != 2:
        return
    c = vox.center[v]
    R = vox.rot[v]
    t = vox.shift[v]
    ident = wp.identity(n=3, dtype=wp.float64)
    e = chunk_range(samples, k)
    one = wp.float64(1.0)
    p = e[0]
    while p < e[1]:
        g = samples.gid[p]
        ct = wp.float64(0.0)
        ci = wp.float64(0.0)
        n = wp.float64(0.0)
        while p < e[1] and samples.gid[p] == g:
            a = sample_residual(samples, rig, frame, p, R, t, c)
            b = sample_residual(samples, rig, frame, p, ident, wp.vec3d(), c)
            if a[1] > wp.float64(0.0) and b[1] > wp.float64(0.0):
                ct += huber_cost(a[0], frame.huber)
                ci += huber_cost(b[0], frame.huber)
                n += one
            p += 1
        fixed_add(gauss_sums, g, 0, ct, one)
        fixed_add(gauss_sums, g, 1, ci, one)
        fixed_add(gauss_sums, g, 2, n, one)


@wp.kernel
def track_attribute_decide(
    gauss_vid: wp.array(dtype=wp.int32),  # [N] voxel of each Gaussian's keyframe mean (-1: none)
    vox: TrackVoxels,
    gauss_sums: wp.array2d(dtype=wp.int64),  # [N, 2 x 3] track_chunk_attribute's sums (read and cleared)
    stay: wp.array(dtype=wp.int32),  # [N] out (zeroed before): 1 where a Gaussian's own samples prefer staying put
):
    """Per Gaussian of a tracked voxel: it stays put where its own samples cost no more staying put than at the
    tracked pose (a voxel that straddles a moving part's edge does not drag the static content beside it along).
    Gaussians without samples follow their voxel."""
    g = wp.tid()
    v = gauss_vid[g]
    if v < 0:
        return
    if vox.choice[v] != 2:
        return
    one = wp.float64(1.0)
    ct = fixed_value(gauss_sums, g, 0, one)
    ci = fixed_value(gauss_sums, g, 1, one)
    n = fixed_value(gauss_sums, g, 2, one)
    fixed_clear(gauss_sums, g)
    if n > wp.float64(0.0) and ci <= ct:
        stay[g] = 1


@wp.kernel
def track_noise_histogram(
    samples: TrackSamples,
    rig: PhotoRig,
    frame: TrackFrame,  # the finest level
    vox: TrackVoxels,  # ``still`` set (track_codec_fit)
    hist: wp.array(dtype=wp.int32),  # [HIST_BINS] out (zeroed before): |r| at the keyframe pose, still voxels
    hist_all: wp.array(dtype=wp.int32),  # [HIST_BINS] out (zeroed before): every voxel's (the fallback)
):
    """Every :data:`NOISE_SUBSAMPLE`-th sample: its residual at the keyframe pose in the histograms the noise level is
    read from (kernels/photo.py ``noise_from_histogram``); integer counts, so the result is order-independent."""
    i = wp.tid()
    p = i * NOISE_SUBSAMPLE
    if p >= samples.point.shape[0]:
        return
    cam = samples.cam[p]
    if frame.camera_ok[cam] == 0:
        return
    uvz = project_point(rig.K[cam], rig.view_R[cam], rig.view_t[cam], samples.point[p])
    u = wp.vec2d(uvz[0], uvz[1])
    if uvz[2] <= rig.near or not inside_bilinear(u, rig.width, rig.height):
        return
    r = bilinear_lum(frame.lum, cam, u) - wp.float64(samples.ref[frame.level, p])
    b = wp.min(int(wp.abs(r) / wp.float64(HIST_MAX) * wp.float64(HIST_BINS)), wp.int32(HIST_BINS) - 1)
    wp.atomic_add(hist_all, b, 1)
    if vox.still[samples.vid[p]] != 0:
        wp.atomic_add(hist, b, 1)


@wp.kernel
def track_apply(
    gauss_vid: wp.array(dtype=wp.int32),  # [N] voxel of each Gaussian's keyframe mean (-1: none)
    vox: TrackVoxels,
    key_means: wp.array(dtype=wp.vec3),  # [N] metres
    key_quats: wp.array(dtype=wp.vec4),  # [N] wxyz
    stay: wp.array(
        dtype=wp.int32
    ),  # [N] 1: the Gaussian stays put whatever its voxel's choice (track_attribute_decide)
    codec_means: wp.array(dtype=wp.vec3),  # [N] the codec update's pose (the choice "codec fit"), metres
    codec_quats: wp.array(dtype=wp.vec4),  # [N] wxyz
    means: wp.array(dtype=wp.vec3),  # [N] out: the voxel's choice, metres
    quats: wp.array(dtype=wp.vec4),  # [N] in/out, wxyz
    compose: int,  # 1: a tracked voxel moves its Gaussians' codec poses by T_track T_codec^-1 (keeps their detail)
):
    """Per Gaussian: its voxel's choice (staying put: the keyframe pose; tracked: the voxel's transform of it; the codec
    fit: the codec update's own pose of the Gaussian).
    mu = c + t + R (mu_key - c), q = q(R) q_key; with ``compose``, R = R_t R_c^T applied about c + t_c to the codec
    pose: mu = c + t_t + R (mu_codec - c - t_c), q = q(R) q_codec (the same for a voxel the codec moved rigidly; where
    it moved its Gaussians apart, the tracker corrects the voxel and keeps their relative motion)."""
    g = wp.tid()
    v = gauss_vid[g]
    if v < 0:
        return
    if vox.choice[v] == 1:
        means[g] = codec_means[g]
        quats[g] = codec_quats[g]
        return
    if vox.choice[v] == 0 or stay[g] != 0:  # staying put: the keyframe pose bit for bit
        means[g] = key_means[g]
        quats[g] = key_quats[g]
        return
    R = vox.rot[v]
    base = vec3_f64(key_means[g])
    q = key_quats[g]
    if compose != 0:
        R = R * wp.transpose(vox.rot_codec[v])
        base = vec3_f64(codec_means[g]) - vox.shift_codec[v]
        q = codec_quats[g]
    m = moved_point(base, R, vox.shift[v], vox.center[v])
    means[g] = wp.vec3(float(m[0]), float(m[1]), float(m[2]))
    qd = wp.vec4d(wp.float64(q[0]), wp.float64(q[1]), wp.float64(q[2]), wp.float64(q[3]))
    qn = quat_wxyz_multiply(quat_wxyz_from_rotation(R), qd)
    ln = wp.length(qn)
    if ln > wp.float64(0.0):
        qn = qn / ln
    quats[g] = wp.vec4(float(qn[0]), float(qn[1]), float(qn[2]), float(qn[3]))


@wp.kernel
def track_commit(vox: TrackVoxels, reset: int):
    """Per voxel: the state shifts (t-1 -> t-2, t -> t-1); ``reset`` (the frame fell back to the keyframe): every
    state is the identity."""
    v = wp.tid()
    ident = wp.identity(n=3, dtype=wp.float64)
    if reset != 0:
        vox.rot[v] = ident
        vox.shift[v] = wp.vec3d()
        vox.rot_prev[v] = ident
        vox.shift_prev[v] = wp.vec3d()
    elif vox.choice[v] == 1:
        vox.rot[v] = vox.rot_codec[v]
        vox.shift[v] = vox.shift_codec[v]
    vox.rot_prev2[v] = vox.rot_prev[v]
    vox.shift_prev2[v] = vox.shift_prev[v]
    vox.rot_prev[v] = vox.rot[v]
    vox.shift_prev[v] = vox.shift[v]
