"""Photometric refinement (beyond the paper): the update's loop closed on the decoded train pictures.

Why: the codec update is open loop. Whatever a frame's lift misses stays missed, so the gain over the static keyframe
shrinks through the GOP. Every P-frame the decoder also hands over the decoded picture of every train camera; this
stage compares the model with it and corrects each voxel's rigid motion by a few Gauss-Newton steps on a robust
photometric residual.

Reference samples (once per GOP, at the I-frame, :func:`build_photo_samples`): train-camera pixels on a regular grid
(``stride`` pixels apart) where the keyframe's render is opaque, back-projected at the keyframe's depth to a surface
point ``X_0`` (float64 metres), with the keyframe picture's blurred luminance there (``ref``) and the Gaussian that
owns the pixel (largest compositing weight). Each sample belongs to the voxel of its owner's keyframe mean (scale
``UpdateConfig.photo_scale``); the voxel ids are fixed for the GOP.

Per P-frame, after the codec update:

* a sample is where its owner has it now: ``X_t = mu_g + R_g (X_0 - mu_key)`` with ``R_g = R(q_g) R(q_key)^T``;
* each voxel v carries a rigid correction about its centre ``c_v`` (the mean of its Gaussians' current means):
  ``X' = c_v + d_v + R_v (X_t - c_v)``, starting at the identity (the codec fit);
* the residual of a sample is ``r = I_t(pi_c(X')) - (a_c ref + b_c)``: the frame-t blurred luminance at its
  projection against its keyframe colour under the camera's exposure gain ``a_c`` and bias ``b_c``;
* :func:`accumulate_photo_normals` adds ``w J^T J`` (21 upper-triangle terms), ``w J^T r`` (6), the Huber cost and
  the count to the voxel, ``J = dr / d(eps_d, eps_w)`` of the left perturbation ``X' + eps_d + eps_w x (X' - c_v -
  d_v)``;
  Huber weights ``w = min(1, k sigma / |r|)`` with ``sigma`` the measured noise of the decoded pictures;
* :func:`solve_photo_step` solves the damped 6x6 system with a prior that pulls toward the codec fit in the directions
  the pictures leave weak (a fraction of the mean eigenvalue of each block, so it matters only where the data is
  silent) and a ray prior along the voxel's mean view direction, weighted by how aligned its cameras are (a
  forward-facing rig sees motion along its view direction barely), and composes the step;
* :func:`accumulate_photo_costs` evaluates three candidate poses of every sample: the keyframe pose ("staying put"),
  the codec fit, and the refined one, over the same samples; :func:`select_photo_motion` keeps the refined motion
  only where it beats both others by a margin derived from the data: the pictures' noise (``z sigma^2 sqrt(n)``) and,
  since its six parameters were fitted to those samples, an F-test-like share of its own remaining cost
  (``F 6 C_refined / (n - 6)``); it puts a voxel back to the keyframe pose where that beats the codec fit by the
  noise margin: the model is never worse than static by more than the noise;
* :func:`apply_photo_motion` moves the Gaussians of every voxel by its choice.

Noise: ``sigma`` is 1.4826 x the median absolute residual of the samples whose owner the codec update left at its
keyframe pose (static content), from a 512-bin histogram on the device (:func:`histogram_residuals`,
:func:`noise_from_histogram`), floored at :data:`SIGMA_FLOOR`.

Occlusion: with a depth render of the codec-updated model, a sample enters the normal equations only where its
projected depth is within ``occlusion_tol`` (relative) of the rendered depth there; the guard tests the refined pose
against a depth render of the tentatively refined model, so a neighbour that the refinement moved over a sample hides
it there. Intra blocks (new content): with the anchored update's
block coverage map, a sample whose pixel no codec block covers at frame t is left out.

Coordinates: pixels are continuous (pixel (row i, col j) has centre (j + 0.5, i + 0.5)); intensities are luminance
in [0, 1]; world points float64 metres.
"""

from __future__ import annotations

import warp as wp

from .anchor import quat_wxyz_to_rotation_f64, vec3_f64
from .attribution import GAUSS_HOME, GAUSS_STILL
from .fixed_point import fixed_add, fixed_clear, fixed_value
from .kabsch import cholesky_solve6, mat66d, vec6d
from .lift import back_project
from .update import quat_wxyz_from_rotation, quat_wxyz_multiply

PHOTO_MOMENTS = 32
"""Per-voxel accumulator width: 21 upper-triangle terms of J^T W J (row-major), 6 of J^T W r, the cost, the count, and
the sum of the samples' unit view directions (3; the ray prior's direction)."""
HIST_BINS = 512
"""Bins of the residual histogram (:func:`histogram_residuals`)."""
HIST_MAX = wp.constant(0.25)
"""Largest absolute residual the histogram resolves (luminance); larger ones fall in the last bin."""
SIGMA_FLOOR = wp.constant(1.0e-3)
"""Smallest noise level, luminance: below the 8-bit quantisation step's standard deviation (1/255/sqrt(12))."""
LM_DAMPING = 1.0e-2
"""Levenberg-Marquardt damping of the solve: this fraction of the normal matrix's diagonal is added."""
QUIET_FACTOR = 1.5
"""A voxel whose mean cost at the codec fit is within this factor of the noise's (sigma^2 / 2) is not refined."""
MAX_STEP_ANGLE = 0.2
"""Largest rotation of one Gauss-Newton step, radians (the translation's is half a voxel)."""


@wp.func
def rgb_luminance(img: wp.array4d(dtype=wp.uint8), c: int, y: int, x: int) -> float:
    """Rec. 601 luminance in [0, 1] of pixel (y, x) of camera c of a uint8 [C, H, W, 3] picture."""
    r = float(img[c, y, x, 0])
    g = float(img[c, y, x, 1])
    b = float(img[c, y, x, 2])
    return (0.299 * r + 0.587 * g + 0.114 * b) / 255.0


@wp.kernel
def blur_luminance(
    img: wp.array4d(dtype=wp.uint8),  # [C, H, W, 3] decoded picture, RGB
    lum: wp.array3d(dtype=wp.float32),  # [C, H, W] out: luminance under the 3 x 3 binomial blur, [0, 1]
):
    """Luminance blurred by the 3 x 3 binomial filter ([1 2 1] / 4 on each axis, edges clamped): the light blur
    widens the basin of the Gauss-Newton steps and averages the codec's block noise."""
    c, y, x = wp.tid()
    H = img.shape[1]
    W = img.shape[2]
    acc = float(0.0)
    for j in range(3):
        yy = wp.clamp(y + j - 1, 0, H - 1)
        wy = 1.0
        if j == 1:
            wy = 2.0
        for i in range(3):
            xx = wp.clamp(x + i - 1, 0, W - 1)
            wx = 1.0
            if i == 1:
                wx = 2.0
            acc += wx * wy * rgb_luminance(img, c, yy, xx)
    lum[c, y, x] = acc / 16.0


@wp.kernel
def blur_tent(
    src: wp.array3d(dtype=wp.float32),  # [C, H, W]
    radius: int,  # tent radius, pixels (weights radius + 1 - |i|; variance about radius^2 / 6)
    axis: int,  # 0: along x, 1: along y
    dst: wp.array3d(dtype=wp.float32),  # [C, H, W] out
):
    """One separable pass of a tent blur (edges clamped): the coarse levels of the refinement see the pictures
    blurred in proportion to their voxels, so a voxel that lags by several pixels is still inside the basin of its
    Gauss-Newton steps."""
    c, y, x = wp.tid()
    H = src.shape[1]
    W = src.shape[2]
    acc = float(0.0)
    wsum = float(0.0)
    for i in range(-radius, radius + 1):
        w = float(radius + 1 - wp.abs(i))
        if axis == 0:
            acc += w * src[c, y, wp.clamp(x + i, 0, W - 1)]
        else:
            acc += w * src[c, wp.clamp(y + i, 0, H - 1), x]
        wsum += w
    dst[c, y, x] = acc / wsum


@wp.kernel
def sample_reference_luminance(
    lum: wp.array3d(dtype=wp.float32),  # [C, H, W] the keyframe's luminance at one level's blur
    stride: int,
    gid: wp.array(dtype=wp.int32),  # [P] samples' owners (-1: empty slot)
    ref: wp.array(dtype=wp.float32),  # [P] out: the luminance at each sample's pixel
):
    """The reference luminance of every sample slot (:func:`build_photo_samples`' layout) at a level's blur."""
    c, j, i = wp.tid()
    Hs = (lum.shape[1] + stride - 1) // stride
    Ws = (lum.shape[2] + stride - 1) // stride
    slot = (c * Hs + j) * Ws + i
    if gid[slot] >= 0:
        ref[slot] = lum[c, j * stride, i * stride]


@wp.kernel
def luminance_gradient(
    lum: wp.array3d(dtype=wp.float32),  # [C, H, W] blurred luminance
    grad: wp.array3d(dtype=wp.vec2),  # [C, H, W] out: (d/dx, d/dy), luminance per pixel (Sobel / 8, edges clamped)
):
    c, y, x = wp.tid()
    H = lum.shape[1]
    W = lum.shape[2]
    x0 = wp.max(x - 1, 0)
    x1 = wp.min(x + 1, W - 1)
    y0 = wp.max(y - 1, 0)
    y1 = wp.min(y + 1, H - 1)
    gx = (lum[c, y0, x1] - lum[c, y0, x0]) + 2.0 * (lum[c, y, x1] - lum[c, y, x0]) + (lum[c, y1, x1] - lum[c, y1, x0])
    gy = (lum[c, y1, x0] - lum[c, y0, x0]) + 2.0 * (lum[c, y1, x] - lum[c, y0, x]) + (lum[c, y1, x1] - lum[c, y0, x1])
    grad[c, y, x] = wp.vec2(gx / 8.0, gy / 8.0)


@wp.func
def inside_bilinear(u: wp.vec2d, W: int, H: int) -> bool:
    """True when the continuous pixel ``u`` lies at least one pixel inside the image border: bilinear reads stay in
    the image, the clamped border gradients are never read, and no pixel centre (x.5) lies on the bound."""
    one = wp.float64(1.0)
    return u[0] >= one and u[1] >= one and u[0] <= wp.float64(W) - one and u[1] <= wp.float64(H) - one


@wp.func
def bilinear_cell(u: wp.vec2d, W: int, H: int) -> wp.vec4d:
    """(x0, y0, ax, ay): the top-left pixel of the 2 x 2 cell around the continuous pixel ``u`` (clamped into the
    image) and the bilinear weights of its right / lower neighbours."""
    fx = u[0] - wp.float64(0.5)
    fy = u[1] - wp.float64(0.5)
    x0 = wp.max(wp.min(int(wp.floor(fx)), W - 2), 0)
    y0 = wp.max(wp.min(int(wp.floor(fy)), H - 2), 0)
    return wp.vec4d(wp.float64(x0), wp.float64(y0), fx - wp.float64(x0), fy - wp.float64(y0))


@wp.func
def bilinear_lum(lum: wp.array3d(dtype=wp.float32), c: int, u: wp.vec2d) -> wp.float64:
    """Bilinear luminance of camera c at the continuous pixel ``u`` (:func:`inside_bilinear` must hold)."""
    H = lum.shape[1]
    W = lum.shape[2]
    q = bilinear_cell(u, W, H)
    x0 = int(q[0])
    y0 = int(q[1])
    ax = q[2]
    ay = q[3]
    x1 = wp.min(x0 + 1, W - 1)
    y1 = wp.min(y0 + 1, H - 1)
    one = wp.float64(1.0)
    top = wp.float64(lum[c, y0, x0]) * (one - ax) + wp.float64(lum[c, y0, x1]) * ax
    bottom = wp.float64(lum[c, y1, x0]) * (one - ax) + wp.float64(lum[c, y1, x1]) * ax
    return top * (one - ay) + bottom * ay


@wp.func
def bilinear_grad(grad: wp.array3d(dtype=wp.vec2), c: int, u: wp.vec2d) -> wp.vec2d:
    """Bilinear luminance gradient (per pixel) of camera c at the continuous pixel ``u``."""
    H = grad.shape[1]
    W = grad.shape[2]
    q = bilinear_cell(u, W, H)
    x0 = int(q[0])
    y0 = int(q[1])
    ax = wp.float32(q[2])
    ay = wp.float32(q[3])
    x1 = wp.min(x0 + 1, W - 1)
    y1 = wp.min(y0 + 1, H - 1)
    g = (grad[c, y0, x0] * (1.0 - ax) + grad[c, y0, x1] * ax) * (1.0 - ay) + (
        grad[c, y1, x0] * (1.0 - ax) + grad[c, y1, x1] * ax
    ) * ay
    return wp.vec2d(wp.float64(g[0]), wp.float64(g[1]))


@wp.func
def huber_cost(r: wp.float64, s: wp.float64) -> wp.float64:
    """Huber cost of residual r at scale s: r^2 / 2 inside, s (|r| - s / 2) outside."""
    a = wp.abs(r)
    if a <= s:
        return wp.float64(0.5) * r * r
    return s * (a - wp.float64(0.5) * s)


@wp.func
def huber_weight(r: wp.float64, s: wp.float64) -> wp.float64:
    """IRLS weight of the Huber cost: min(1, s / |r|)."""
    a = wp.abs(r)
    if a <= s:
        return wp.float64(1.0)
    return s / a


@wp.func
def rotation_from_vector(w: wp.vec3d) -> wp.mat33d:
    """Rodrigues: the rotation by |w| radians about w (float64; the identity for w = 0)."""
    th = wp.length(w)
    if th < wp.float64(1.0e-12):
        return wp.identity(n=3, dtype=wp.float64)
    k = w / th
    K = wp.mat33d(wp.float64(0.0), -k[2], k[1], k[2], wp.float64(0.0), -k[0], -k[1], k[0], wp.float64(0.0))
    return wp.identity(n=3, dtype=wp.float64) + wp.sin(th) * K + (wp.float64(1.0) - wp.cos(th)) * (K * K)


@wp.kernel
def build_photo_samples(
    lum: wp.array3d(dtype=wp.float32),  # [C, H, W] blurred keyframe luminance (the decoded I-frame pictures)
    key_depth: wp.array3d(dtype=wp.float32),  # [C, Hd, Wd] keyframe z-depth, metres (0: nothing hit)
    key_alpha: wp.array3d(dtype=wp.float32),  # [C, Hd, Wd] keyframe accumulated opacity
    key_id: wp.array3d(dtype=wp.int32),  # [C, Hd, Wd] keyframe Gaussian of the largest weight (-1: none)
    depth_scale: wp.vec2d,  # (Wd / W, Hd / H)
    stride: int,  # pixels between samples on each axis
    alpha_threshold: float,
    K_inv: wp.array(dtype=wp.mat33d),  # [C] inverse intrinsics, full resolution
    cam_R: wp.array(dtype=wp.mat33d),  # [C] camera->world rotation
    cam_c: wp.array(dtype=wp.vec3d),  # [C] camera centre, metres, world
    gauss_vid: wp.array(dtype=wp.int32),  # [N] voxel of each Gaussian's keyframe mean (-1: none)
    # a pixel whose 3 x 3 neighbours' depth differs by more than this (relative) is a silhouette (<= 0: off)
    edge_tol: float,
    sample_point: wp.array(dtype=wp.vec3d),  # [P] out: X_0, the keyframe surface point, metres
    sample_ref: wp.array(dtype=wp.float32),  # [P] out: keyframe luminance at the sample pixel
    sample_gid: wp.array(dtype=wp.int32),  # [P] out: owning Gaussian (-1: no sample in this slot)
    sample_vid: wp.array(dtype=wp.int32),  # [P] out: the owner's voxel (-1: no sample)
    sample_cam: wp.array(dtype=wp.int32),  # [P] out: camera
):
    """One thread per grid pixel (c, j, i) at pixel (i stride, j stride); slot (c Hs + j) Ws + i (fixed, no compaction).
    With ``edge_tol``, pixels at depth discontinuities of the keyframe (silhouettes) give no sample."""
    c, j, i = wp.tid()
    Hs = (lum.shape[1] + stride - 1) // stride
    Ws = (lum.shape[2] + stride - 1) // stride
    slot = (c * Hs + j) * Ws + i
    px = i * stride
    py = j * stride
    sample_gid[slot] = -1
    sample_vid[slot] = -1
    sample_cam[slot] = c
    Hd = key_depth.shape[1]
    Wd = key_depth.shape[2]
    u = wp.vec2d(wp.float64(px) + wp.float64(0.5), wp.float64(py) + wp.float64(0.5))
    kx = int(wp.floor(u[0] * depth_scale[0]))
    ky = int(wp.floor(u[1] * depth_scale[1]))
    if kx < 0 or ky < 0 or kx >= Wd or ky >= Hd:
        return
    d = key_depth[c, ky, kx]
    a = key_alpha[c, ky, kx]
    g = key_id[c, ky, kx]
    if d <= 0.0 or a < alpha_threshold or g < 0:
        return
    v = gauss_vid[g]
    if v < 0:
        return
    if edge_tol > 0.0:
        # silhouettes: the pixel's colour blends surfaces that move apart, and its expected depth lies between them;
        # such a pixel is no sample of one rigid surface
        for jj in range(3):
            for ii in range(3):
                yy = wp.clamp(ky + jj - 1, 0, Hd - 1)
                xx = wp.clamp(kx + ii - 1, 0, Wd - 1)
                dn = key_depth[c, yy, xx]
                if key_alpha[c, yy, xx] < alpha_threshold or wp.abs(dn - d) > edge_tol * d:
                    return
    sample_point[slot] = back_project(K_inv[c], cam_R[c], cam_c[c], u, wp.float64(d))
    sample_ref[slot] = lum[c, py, px]
    sample_gid[slot] = g
    sample_vid[slot] = v


@wp.func
def carried_point(
    X0: wp.vec3d,
    g: int,
    key_means: wp.array(dtype=wp.vec3),
    key_quats: wp.array(dtype=wp.vec4),
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
) -> wp.vec3d:
    """The keyframe surface point X_0 carried by its owner's rigid motion since the keyframe (metres)."""
    Rg = quat_wxyz_to_rotation_f64(quats[g]) * wp.transpose(quat_wxyz_to_rotation_f64(key_quats[g]))
    return vec3_f64(means[g]) + Rg * (X0 - vec3_f64(key_means[g]))


@wp.func
def project_point(K: wp.mat33d, view_R: wp.mat33d, view_t: wp.vec3d, X: wp.vec3d) -> wp.vec3d:
    """(u, v, z): continuous pixel and z-depth (metres) of world point X; z <= 0 behind the camera."""
    Xc = view_R * X + view_t
    z = Xc[2]
    if z <= wp.float64(0.0):
        return wp.vec3d(wp.float64(0.0), wp.float64(0.0), z)
    p = K * Xc
    return wp.vec3d(p[0] / z, p[1] / z, z)


@wp.func
def depth_pixel(u: wp.vec2d, W: int, H: int, Wd: int, Hd: int) -> int:
    """The pixel ``y Wd + x`` of a ``Wd`` x ``Hd`` depth map that holds the continuous pixel ``u`` of a ``W`` x ``H``
    picture (clamped to the map): where the occlusion test reads the model's depth."""
    dx = int(wp.floor(u[0] * wp.float64(Wd) / wp.float64(W)))
    dy = int(wp.floor(u[1] * wp.float64(Hd) / wp.float64(H)))
    dx = wp.clamp(dx, 0, Wd - 1)
    dy = wp.clamp(dy, 0, Hd - 1)
    return dy * Wd + dx


@wp.func
def sample_usable(
    uvz: wp.vec3d,
    c: int,
    W: int,
    H: int,
    near: wp.float64,
    depth: wp.array3d(dtype=wp.float32),
    use_depth: int,
    occlusion_tol: wp.float64,
    covered: wp.array3d(dtype=wp.int32),
    use_covered: int,
) -> bool:
    """A projected sample is usable when it lies inside the image in front of the near plane, not behind the current
    model's surface (``use_depth``: projected depth within ``occlusion_tol`` relative of the rendered depth, at the
    depth map's own resolution) and, with ``use_covered``, on a pixel a codec block covers (not an intra block)."""
    if uvz[2] <= near:
        return False
    u = wp.vec2d(uvz[0], uvz[1])
    if not inside_bilinear(u, W, H):
        return False
    if use_covered != 0:
        if covered[c, int(wp.floor(u[1])), int(wp.floor(u[0]))] == 0:
            return False
    if use_depth != 0:
        Wd = depth.shape[2]
        px = depth_pixel(u, W, H, Wd, depth.shape[1])
        D = wp.float64(depth[c, px // Wd, px % Wd])
        if D > wp.float64(0.0) and uvz[2] > D * (wp.float64(1.0) + occlusion_tol):
            return False
    return True


@wp.struct
class PhotoRig:
    """The train cameras as the photometric stage reads them (float64)."""

    K: wp.array(dtype=wp.mat33d)  # [C] intrinsics, full resolution, pixels
    view_R: wp.array(dtype=wp.mat33d)  # [C] world->camera rotation
    view_t: wp.array(dtype=wp.vec3d)  # [C] world->camera translation, metres
    width: int  # W, pixels
    height: int  # H, pixels
    near: wp.float64  # near plane, metres


@wp.struct
class PhotoSamples:
    """The GOP's reference samples (:func:`build_photo_samples`), one fixed slot each."""

    point: wp.array(dtype=wp.vec3d)  # [P] X_0, metres, world
    ref: wp.array(dtype=wp.float32)  # [P] keyframe luminance
    gid: wp.array(dtype=wp.int32)  # [P] owner (-1: empty slot)
    vid: wp.array(dtype=wp.int32)  # [P] owner's voxel (-1: empty slot)
    cam: wp.array(dtype=wp.int32)  # [P] camera


@wp.struct
class PhotoPose:
    """The Gaussians' keyframe and current pose (what carries a sample to frame t)."""

    key_means: wp.array(dtype=wp.vec3)  # [N] metres
    key_quats: wp.array(dtype=wp.vec4)  # [N] wxyz
    means: wp.array(dtype=wp.vec3)  # [N] metres, after the codec update
    quats: wp.array(dtype=wp.vec4)  # [N] wxyz, after the codec update


@wp.struct
class PhotoFrame:
    """Frame t's pictures and visibility aids."""

    lum: wp.array3d(dtype=wp.float32)  # [C, H, W] blurred luminance of frame t
    grad: wp.array3d(dtype=wp.vec2)  # [C, H, W] its gradient, per pixel
    exposure: wp.array(dtype=wp.vec2d)  # [C] (gain a_c, bias b_c): keyframe luminance -> frame t
    depth: wp.array3d(dtype=wp.float32)  # [C, Hd, Wd] depth of the codec-updated model (use_depth), metres
    use_depth: int
    occlusion_tol: wp.float64  # relative depth tolerance of the occlusion test
    covered: wp.array3d(dtype=wp.int32)  # [C, H, W] 1 where a codec block covers the pixel (use_covered)
    use_covered: int
    depth_refined: wp.array3d(dtype=wp.float32)  # [C, Hd, Wd] depth of the refined model (the guard's occlusion test)
    camera_ok: wp.array(dtype=wp.int32)  # [C] 1 where the camera's picture of frame t decoded (0: its samples sit out)


@wp.func
def usable_in_frame(uvz: wp.vec3d, c: int, rig: PhotoRig, frame: PhotoFrame) -> bool:
    """:func:`sample_usable` against frame t's own aids: the rig's image and near plane, the current model's depth
    (``frame.use_depth``) and the codec's coverage (``frame.use_covered``)."""
    return sample_usable(
        uvz,
        c,
        rig.width,
        rig.height,
        rig.near,
        frame.depth,
        frame.use_depth,
        frame.occlusion_tol,
        frame.covered,
        frame.use_covered,
    )


@wp.struct
class PhotoVoxels:
    """Per-voxel state of the refinement (V voxels of the GOP)."""

    center: wp.array(dtype=wp.vec3d)  # [V] c_v: mean of the voxel's current means, metres
    count: wp.array(dtype=wp.int32)  # [V] Gaussians in the voxel
    rot: wp.array(dtype=wp.mat33d)  # [V] R_v of the correction
    shift: wp.array(dtype=wp.vec3d)  # [V] d_v of the correction, metres
    omega: wp.array(dtype=wp.vec3d)  # [V] sum of the rotation steps (the prior's rotation), radians
    active: wp.array(dtype=wp.int32)  # [V] 1 while the voxel is refined
    # [V, 2 PHOTO_MOMENTS] normal equations of the current iteration, fixed point (kernels/fixed_point.py; the unit of
    # each term in :func:`moment_unit`), so that no order of the samples changes them
    moments: wp.array2d(dtype=wp.int64)
    # [V, 2 x 7] Huber cost at the (keyframe, codec, refined) pose, samples, squared residual sums at the three; fixed
    # point of unit 1 (luminance^2)
    costs: wp.array2d(dtype=wp.int64)
    size: wp.float64  # the voxel size, metres: the unit of the translation terms of ``moments``
    choice: wp.array(dtype=wp.int32)  # [V] 0 keyframe pose, 1 codec fit, 2 refined


@wp.kernel
def accumulate_voxel_centers(
    gauss_vid: wp.array(dtype=wp.int32),  # [N] voxel of each Gaussian (-1: none)
    means: wp.array(dtype=wp.vec3),  # [N] current means, metres
    vox: PhotoVoxels,
    # [V, 2 x 3] out (zeroed before): sum of the means relative to ``anchor``, fixed point in units of the voxel size
    centre_sum: wp.array2d(dtype=wp.int64),
    anchor: wp.vec3d,  # the keyframe's reference point, metres (keeps the sums small far from the origin)
):
    g = wp.tid()
    v = gauss_vid[g]
    if v < 0:
        return
    d = vec3_f64(means[g]) - anchor
    for a in range(3):
        fixed_add(centre_sum, v, a, d[a], vox.size)
    wp.atomic_add(vox.count, v, 1)


@wp.kernel
def reset_photo_voxels(
    centre_sum: wp.array2d(dtype=wp.int64),  # [V, 2 x 3] sum of the current means relative to ``anchor``, fixed point
    anchor: wp.vec3d,
    vox: PhotoVoxels,
):
    """Per voxel: the centre of this frame, the correction at the identity (the codec fit), the voxel active."""
    v = wp.tid()
    n = vox.count[v]
    c = anchor
    if n > 0:
        sv = vox.size
        c = anchor + wp.vec3d(
            fixed_value(centre_sum, v, 0, sv), fixed_value(centre_sum, v, 1, sv), fixed_value(centre_sum, v, 2, sv)
        ) / wp.float64(n)
    vox.center[v] = c
    vox.rot[v] = wp.identity(n=3, dtype=wp.float64)
    vox.shift[v] = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    vox.omega[v] = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    vox.active[v] = 1
    vox.choice[v] = 1
    fixed_clear(vox.costs, v)


@wp.func
def refined_point(Xt: wp.vec3d, v: int, vox: PhotoVoxels) -> wp.vec3d:
    """X' = c_v + d_v + R_v (X_t - c_v)."""
    c = vox.center[v]
    return c + vox.shift[v] + vox.rot[v] * (Xt - c)


@wp.kernel
def histogram_residuals(
    samples: PhotoSamples,
    pose: PhotoPose,
    rig: PhotoRig,
    frame: PhotoFrame,
    hist: wp.array(dtype=wp.int32),  # [HIST_BINS] out (zeroed before): |r| at the codec pose of static-owned samples
    hist_all: wp.array(dtype=wp.int32),  # [HIST_BINS] out (zeroed before): the same over every usable sample
):
    """The residual histograms the noise level is read from (:func:`noise_from_histogram`): samples whose owner the
    codec update left at its keyframe pose are static content; their residual is the pictures' noise."""
    p = wp.tid()
    g = samples.gid[p]
    if g < 0:
        return
    c = samples.cam[p]
    if frame.camera_ok[c] == 0:
        return
    Xt = carried_point(samples.point[p], g, pose.key_means, pose.key_quats, pose.means, pose.quats)
    uvz = project_point(rig.K[c], rig.view_R[c], rig.view_t[c], Xt)
    if not usable_in_frame(uvz, c, rig, frame):
        return
    e = frame.exposure[c]
    r = bilinear_lum(frame.lum, c, wp.vec2d(uvz[0], uvz[1])) - (e[0] * wp.float64(samples.ref[p]) + e[1])
    b = int(wp.abs(r) / wp.float64(HIST_MAX) * wp.float64(HIST_BINS))
    # wp.int32(HIST_BINS): in warp-lang 1.19.0 the wp.float64(HIST_BINS) above leaves this function's later uses of
    # the module-level int HIST_BINS typed float64, and wp.min would then mix types
    b = wp.min(b, wp.int32(HIST_BINS) - 1)
    wp.atomic_add(hist_all, b, 1)
    km = pose.key_means[g]
    m = pose.means[g]
    if km[0] == m[0] and km[1] == m[1] and km[2] == m[2]:
        wp.atomic_add(hist, b, 1)


@wp.kernel
def noise_from_histogram(
    hist: wp.array(dtype=wp.int32),  # [HIST_BINS] static-owned samples
    hist_all: wp.array(dtype=wp.int32),  # [HIST_BINS] every usable sample (used where fewer than min_count are static)
    min_count: int,
    sigma: wp.array(dtype=wp.float64),  # [1] out: 1.4826 x the median |r| (bin centre), >= SIGMA_FLOOR
):
    """One thread: the robust noise level of this frame's pictures, luminance."""
    total = int(0)
    for b in range(HIST_BINS):
        total += hist[b]
    use_all = total < min_count
    if use_all:
        total = int(0)
        for b in range(HIST_BINS):
            total += hist_all[b]
    s = wp.float64(SIGMA_FLOOR)
    if total > 0:
        half = (total + 1) // 2
        run = int(0)
        found = int(-1)
        for b in range(HIST_BINS):
            if found < 0:
                if use_all:
                    run += hist_all[b]
                else:
                    run += hist[b]
                if run >= half:
                    found = b
        med = (wp.float64(found) + wp.float64(0.5)) * wp.float64(HIST_MAX) / wp.float64(HIST_BINS)
        s = wp.max(wp.float64(1.4826) * med, wp.float64(SIGMA_FLOOR))
    sigma[0] = s


@wp.kernel
def accumulate_exposure(
    samples: PhotoSamples,
    pose: PhotoPose,
    rig: PhotoRig,
    frame: PhotoFrame,
    # [C, 2 x 5] out (zeroed before): n, sum x, sum y, sum x^2, sum x y; fixed point of unit 1
    sums: wp.array2d(dtype=wp.int64),
):
    """Per camera, the least-squares sums of frame t's luminance y against the keyframe's x over static-owned samples
    (owner at its keyframe pose): a brightness change of the camera is then a gain and a bias, not motion."""
    p = wp.tid()
    g = samples.gid[p]
    if g < 0:
        return
    km = pose.key_means[g]
    m = pose.means[g]
    if km[0] != m[0] or km[1] != m[1] or km[2] != m[2]:
        return
    c = samples.cam[p]
    if frame.camera_ok[c] == 0:
        return
    X0 = samples.point[p]
    uvz = project_point(rig.K[c], rig.view_R[c], rig.view_t[c], X0)
    if not usable_in_frame(uvz, c, rig, frame):
        return
    x = wp.float64(samples.ref[p])
    y = bilinear_lum(frame.lum, c, wp.vec2d(uvz[0], uvz[1]))
    one = wp.float64(1.0)
    fixed_add(sums, c, 0, one, one)
    fixed_add(sums, c, 1, x, one)
    fixed_add(sums, c, 2, y, one)
    fixed_add(sums, c, 3, x * x, one)
    fixed_add(sums, c, 4, x * y, one)


@wp.kernel
def solve_exposure(
    sums: wp.array2d(dtype=wp.int64),  # [C, 2 x 5] fixed point (:func:`accumulate_exposure`)
    min_count: int,
    exposure: wp.array(dtype=wp.vec2d),  # [C] out: (gain, bias); (1, 0) where the camera has too few samples
):
    c = wp.tid()
    one = wp.float64(1.0)
    n = fixed_value(sums, c, 0, one)
    a = wp.float64(1.0)
    b = wp.float64(0.0)
    if n >= wp.float64(min_count):
        mx = fixed_value(sums, c, 1, one) / n
        my = fixed_value(sums, c, 2, one) / n
        vxx = fixed_value(sums, c, 3, one) / n - mx * mx
        vxy = fixed_value(sums, c, 4, one) / n - mx * my
        if vxx > wp.float64(1.0e-4):
            a = wp.clamp(vxy / vxx, wp.float64(0.5), wp.float64(2.0))
            b = my - a * mx
    exposure[c] = wp.vec2d(a, b)


@wp.kernel
def accumulate_photo_normals(
    samples: PhotoSamples,
    pose: PhotoPose,
    rig: PhotoRig,
    frame: PhotoFrame,
    vox: PhotoVoxels,
    sigma: wp.array(dtype=wp.float64),  # [1] noise level, luminance
    huber_k: wp.float64,  # Huber scale in units of sigma
):
    """One thread per sample of an active voxel: its weighted normal-equation terms at the voxel's current
    correction, added to ``vox.moments`` (zeroed before)."""
    p = wp.tid()
    g = samples.gid[p]
    if g < 0:
        return
    v = samples.vid[p]
    if vox.active[v] == 0:
        return
    c = samples.cam[p]
    if frame.camera_ok[c] == 0:
        return
    Xt = carried_point(samples.point[p], g, pose.key_means, pose.key_quats, pose.means, pose.quats)
    X = refined_point(Xt, v, vox)
    Rw = rig.view_R[c]
    K = rig.K[c]
    uvz = project_point(K, Rw, rig.view_t[c], X)
    if not usable_in_frame(uvz, c, rig, frame):
        return
    u = wp.vec2d(uvz[0], uvz[1])
    e = frame.exposure[c]
    r = bilinear_lum(frame.lum, c, u) - (e[0] * wp.float64(samples.ref[p]) + e[1])
    gi = bilinear_grad(frame.grad, c, u)
    z = uvz[2]
    Xc = Rw * X + rig.view_t[c]
    # d pixel / d X_cam (pinhole; K's skew ignored), then d r / d X_world = grad^T dpi R_w
    du = wp.vec3d(K[0, 0] / z, wp.float64(0.0), -K[0, 0] * Xc[0] / (z * z))
    dv = wp.vec3d(wp.float64(0.0), K[1, 1] / z, -K[1, 1] * Xc[1] / (z * z))
    jc = gi[0] * du + gi[1] * dv
    jd = wp.transpose(Rw) * jc  # d r / d eps_d, luminance per metre
    lever = X - (vox.center[v] + vox.shift[v])
    jw = wp.cross(lever, jd)  # d r / d eps_w, luminance per radian
    s = huber_k * sigma[0]
    w = huber_weight(r, s)
    J = vec6d(jd[0], jd[1], jd[2], jw[0], jw[1], jw[2])
    k = int(0)
    for a in range(6):
        for b in range(a, 6):
            fixed_add(vox.moments, v, k, w * J[a] * J[b], moment_unit(a, b, vox.size))
            k += 1
    one = wp.float64(1.0)
    for a in range(6):
        fixed_add(vox.moments, v, 21 + a, w * J[a] * r, moment_unit(a, 6, vox.size))
    fixed_add(vox.moments, v, 27, huber_cost(r, s), one)
    fixed_add(vox.moments, v, 28, one, one)
    # the view direction (camera centre -Rw^T t -> X): the pictures barely see motion along it
    ray = wp.normalize(X + wp.transpose(Rw) * rig.view_t[c])
    for a in range(3):
        fixed_add(vox.moments, v, 29 + a, ray[a], one)


@wp.func
def moment_unit(a: int, b: int, size: wp.float64) -> wp.float64:
    """The fixed-point unit of the normal-equation term of parameters ``a``, ``b`` (0-2 translation, 3-5 rotation, 6
    the residual): 1 / size per translation index, so the terms are dimensionless and mm- and km-scale scenes keep
    the same relative precision."""
    u = wp.float64(1.0)
    if a < 3:
        u = u / size
    if b < 3:
        u = u / size
    return u


@wp.func
def moment(vox: PhotoVoxels, v: int, k: int) -> wp.float64:
    """Normal-equation sum ``k`` (27 cost, 28 samples, 29-31 the view direction: unit 1) of voxel ``v``."""
    return fixed_value(vox.moments, v, k, wp.float64(1.0))


@wp.func
def build_photo_system(
    vox: PhotoVoxels, v: int, n: wp.float64, prior: wp.float64, ray_prior: wp.float64, damping: wp.float64
):
    """Voxel ``v``'s damped normal equations with the priors, (A, g) of (A) eps = -g, eps = (translation (metres),
    rotation (radians)): the moments' H and gradient, each block's prior toward the codec fit (``prior`` of its mean
    eigenvalue, on the correction so far) and the ray prior along the samples' mean view direction (``n`` samples)."""
    A = mat66d()
    k = int(0)
    for a in range(6):
        for b in range(a, 6):
            A[a, b] = fixed_value(vox.moments, v, k, moment_unit(a, b, vox.size))
            A[b, a] = A[a, b]
            k += 1
    trd = (A[0, 0] + A[1, 1] + A[2, 2]) / wp.float64(3.0)
    trw = (A[3, 3] + A[4, 4] + A[5, 5]) / wp.float64(3.0)
    tiny = wp.float64(1.0e-12)
    sh = vox.shift[v]
    om = vox.omega[v]
    g = vec6d()
    for a in range(6):
        g[a] = fixed_value(vox.moments, v, 21 + a, moment_unit(a, 6, vox.size))
    for a in range(3):
        pd = prior * trd + tiny * (wp.float64(1.0) + trd)
        pw = prior * trw + tiny * (wp.float64(1.0) + trw)
        A[a, a] = A[a, a] * (wp.float64(1.0) + damping) + pd
        A[a + 3, a + 3] = A[a + 3, a + 3] * (wp.float64(1.0) + damping) + pw
        g[a] = g[a] + pd * sh[a]
        g[a + 3] = g[a + 3] + pw * om[a]
    # the ray prior: m = the mean of the samples' unit view directions; |m| ~ 1 where every camera looks the same way
    # (a forward-facing rig: motion along the view is nearly invisible to the pictures), ~ 0 inside a dome, so it
    # holds the codec fit along the rays only where the rig leaves that direction unseen
    m = wp.vec3d(moment(vox, v, 29), moment(vox, v, 30), moment(vox, v, 31)) / n
    for a in range(3):
        for b in range(3):
            pr = ray_prior * trd * m[a] * m[b]
            A[a, b] = A[a, b] + pr
            g[a] = g[a] + pr * sh[b]
    return A, g


@wp.func
def clamp_photo_step(x: vec6d, max_shift: wp.float64, max_angle: wp.float64):
    """The step ``x`` = (translation, rotation) split and clamped: (translation of length <= ``max_shift`` metres,
    rotation vector of length <= ``max_angle`` radians), each scaled down along its own direction."""
    ed = wp.vec3d(x[0], x[1], x[2])
    ew = wp.vec3d(x[3], x[4], x[5])
    ld = wp.length(ed)
    if ld > max_shift:
        ed = ed * (max_shift / ld)
    lw = wp.length(ew)
    if lw > max_angle:
        ew = ew * (max_angle / lw)
    return ed, ew


@wp.kernel
def solve_photo_step(
    vox: PhotoVoxels,
    sigma: wp.array(dtype=wp.float64),  # [1] noise level, luminance
    min_samples: int,  # a voxel with fewer usable samples is not refined
    prior: wp.float64,  # prior weight: fraction of each block's mean eigenvalue (trace / 3) added to its diagonal
    ray_prior: wp.float64,  # translation prior along the voxel's mean view direction m: ray_prior (trace / 3) m m^T
    damping: wp.float64,  # Levenberg-Marquardt: this fraction of the diagonal added
    quiet: wp.float64,  # a voxel whose mean cost is within this factor of the noise's (sigma^2 / 2) is not refined
    first: int,  # 1 on the first iteration (the moments are at the codec fit: the quiet test reads them)
    max_shift: wp.float64,  # largest translation step, metres
    max_angle: wp.float64,  # largest rotation step, radians
):
    """Per active voxel: (H + prior + damping) eps = -(g + prior x) with x the correction so far, then the step
    composed into (R_v, d_v). The prior pulls toward the codec fit only in directions the pictures leave weak."""
    v = wp.tid()
    if vox.active[v] == 0:
        return
    n = moment(vox, v, 28)
    s = sigma[0]
    if n < wp.float64(min_samples):
        vox.active[v] = 0
        return
    if first != 0 and moment(vox, v, 27) / n <= quiet * wp.float64(0.5) * s * s:
        vox.active[v] = 0  # already at the noise level: nothing to refine
        return
    A, g = build_photo_system(vox, v, n, prior, ray_prior, damping)
    ed, ew = clamp_photo_step(cholesky_solve6(A, -g), max_shift, max_angle)
    vox.shift[v] = vox.shift[v] + ed
    vox.rot[v] = rotation_from_vector(ew) * vox.rot[v]
    vox.omega[v] = vox.omega[v] + ew


@wp.func
def project_photo_candidates(
    X0: wp.vec3d, Xt: wp.vec3d, v: int, c: int, rig: PhotoRig, frame: PhotoFrame, vox: PhotoVoxels, refined: int
):
    """A sample's three candidates projected into camera ``c``: (usable at all three, (u, v, z) of the keyframe pose
    ``X0``, of the codec pose ``Xt``, of the refined pose (``Xt`` itself without ``refined``)). Each candidate's
    visibility is tested in its own model: the codec pose against the codec-updated model's depth, the refined pose
    against the refined model's (a neighbour that the refinement moved over a sample hides it); the keyframe pose is a
    keyframe sample, seen there by construction (only its image bounds and near plane)."""
    K = rig.K[c]
    Rw = rig.view_R[c]
    tw = rig.view_t[c]
    u0 = project_point(K, Rw, tw, X0)
    u1 = project_point(K, Rw, tw, Xt)
    W = rig.width
    H = rig.height
    if not usable_in_frame(u1, c, rig, frame):
        return False, u0, u1, u1
    u2 = u1
    if refined != 0:
        u2 = project_point(K, Rw, tw, refined_point(Xt, v, vox))
        if not sample_usable(
            u2, c, W, H, rig.near, frame.depth_refined, frame.use_depth, frame.occlusion_tol, frame.covered, 0
        ):
            return False, u0, u1, u2
    if u0[2] <= rig.near or not inside_bilinear(wp.vec2d(u0[0], u0[1]), W, H):
        return False, u0, u1, u2
    return True, u0, u1, u2


@wp.func
def add_candidate_costs(
    vox: PhotoVoxels,
    totals: wp.array2d(dtype=wp.int64),
    gauss_costs: wp.array2d(dtype=wp.int64),
    attribute: int,
    g: int,
    v: int,
    r0: wp.float64,
    r1: wp.float64,
    r2: wp.float64,
    s: wp.float64,
):
    """A sample's residuals at the keyframe, codec and refined pose (``r0``, ``r1``, ``r2``, luminance) added as
    Huber costs (scale ``s``) and squares to voxel ``v``'s ``vox.costs``, as squares to ``totals`` and, with
    ``attribute``, as Huber costs to its owner ``g``'s ``gauss_costs`` (fixed point of unit 1)."""
    one = wp.float64(1.0)
    h0 = huber_cost(r0, s)
    h1 = huber_cost(r1, s)
    h2 = huber_cost(r2, s)
    fixed_add(vox.costs, v, 0, h0, one)
    fixed_add(vox.costs, v, 1, h1, one)
    fixed_add(vox.costs, v, 2, h2, one)
    fixed_add(vox.costs, v, 3, one, one)
    fixed_add(vox.costs, v, 4, r0 * r0, one)
    fixed_add(vox.costs, v, 5, r1 * r1, one)
    fixed_add(vox.costs, v, 6, r2 * r2, one)
    fixed_add(totals, 0, 0, r0 * r0, one)
    fixed_add(totals, 0, 1, r1 * r1, one)
    fixed_add(totals, 0, 2, r2 * r2, one)
    fixed_add(totals, 0, 3, one, one)
    if attribute != 0:
        fixed_add(gauss_costs, g, 0, h1, one)
        fixed_add(gauss_costs, g, 1, h2, one)
        fixed_add(gauss_costs, g, 2, one, one)
        fixed_add(gauss_costs, g, 3, h0, one)


@wp.kernel
def accumulate_photo_costs(
    samples: PhotoSamples,
    pose: PhotoPose,
    rig: PhotoRig,
    frame: PhotoFrame,
    vox: PhotoVoxels,
    sigma: wp.array(dtype=wp.float64),  # [1]
    huber_k: wp.float64,
    # [1, 2 x 5] out (zeroed before): squared residual sums at the 3 poses, samples; fixed point of unit 1
    totals: wp.array2d(dtype=wp.int64),
    # [N, 2 x 4] out (zeroed before): each owner's cost at the codec / refined pose, its samples, its cost at the
    # keyframe pose; fixed point of unit 1
    gauss_costs: wp.array2d(dtype=wp.int64),
    attribute: int,  # 1: fill gauss_costs (per-Gaussian attribution of the refined or the keyframe pose)
    # 0: no Gauss-Newton step ran (the guard alone), so the refined candidate is the codec pose itself and takes its
    # cost without a second projection, look-up and depth test
    refined: int,
):
    """Per sample: the Huber cost of its three candidate poses (keyframe, codec, refined) into ``vox.costs``, over the
    samples usable at all three (the same samples for each candidate), and the squared residuals into ``totals``;
    with ``attribute``, its owner's own costs (per-Gaussian attribution, :func:`apply_photo_motion`)."""
    p = wp.tid()
    g = samples.gid[p]
    if g < 0:
        return
    v = samples.vid[p]
    c = samples.cam[p]
    if frame.camera_ok[c] == 0:
        return
    X0 = samples.point[p]
    Xt = carried_point(X0, g, pose.key_means, pose.key_quats, pose.means, pose.quats)
    usable, u0, u1, u2 = project_photo_candidates(X0, Xt, v, c, rig, frame, vox, refined)
    if not usable:
        return
    e = frame.exposure[c]
    ref = e[0] * wp.float64(samples.ref[p]) + e[1]
    r0 = bilinear_lum(frame.lum, c, wp.vec2d(u0[0], u0[1])) - ref
    r1 = bilinear_lum(frame.lum, c, wp.vec2d(u1[0], u1[1])) - ref
    r2 = r1
    if refined != 0:
        r2 = bilinear_lum(frame.lum, c, wp.vec2d(u2[0], u2[1])) - ref
    add_candidate_costs(vox, totals, gauss_costs, attribute, g, v, r0, r1, r2, huber_k * sigma[0])


@wp.kernel
def select_photo_motion(
    vox: PhotoVoxels,
    sigma: wp.array(dtype=wp.float64),  # [1]
    margin: wp.float64,  # z: the noise margin is z sigma^2 sqrt(n) (Huber cost units)
    f_ratio: wp.float64,  # F: the refined fit's six parameters must buy more than F x 6 x its own cost per residual dof
    # samples that count as one independent observation (neighbours share blur and codec blocks)
    samples_per_obs: wp.float64,
    min_samples: int,
    counts: wp.array(dtype=wp.int32),  # [3] out (zeroed before): voxels choosing keyframe, codec, refined
    totals: wp.array2d(dtype=wp.int64),  # [1, 2 x 5] fixed point: sum 4 += the squared residuals of the chosen pose
):
    """Per voxel: the refined correction where its cost beats both the keyframe pose and the codec fit by the margin;
    else the keyframe pose where that beats the codec fit by the margin; else the codec fit (also with fewer than
    ``min_samples`` usable samples: the pictures say nothing there)."""
    v = wp.tid()
    one = wp.float64(1.0)
    n = fixed_value(vox.costs, v, 3, one)
    choice = int(1)
    if n >= wp.float64(min_samples):
        s = sigma[0]
        m = margin * s * s * wp.sqrt(n)
        c0 = fixed_value(vox.costs, v, 0, one)
        c1 = fixed_value(vox.costs, v, 1, one)
        c2 = fixed_value(vox.costs, v, 2, one)
        # the refined pose has six parameters fitted to these very samples: like an F test, its cost drop must exceed
        # what six free parameters buy from residuals of the size it leaves (outliers a voxel cannot explain, such as
        # samples occluded by a neighbour that moved, make its own cost large, so it does not chase them). Neighbouring
        # samples share the blur and the codec's transform blocks: the test counts independent observations, and a
        # voxel with fewer than seven keeps the codec fit (its pictures cannot tell six parameters apart)
        n_obs = n / samples_per_obs
        dof = n_obs - wp.float64(6.0)
        m2 = wp.max(m, f_ratio * wp.float64(6.0) * c2 / wp.max(dof, wp.float64(1.0e-9)))
        if dof < wp.float64(1.0):
            m2 = wp.float64(1.0e300)
        if c2 < wp.min(c0, c1) - m2:
            choice = 2
        elif c0 < c1 - m:
            choice = 0
    vox.choice[v] = choice
    if vox.count[v] > 0:
        wp.atomic_add(counts, choice, 1)
    if n > wp.float64(0.0):
        fixed_add(totals, 0, 4, fixed_value(vox.costs, v, 4 + choice, one), one)


@wp.func
def gauss_cost(gauss_costs: wp.array2d(dtype=wp.int64), g: int, k: int) -> wp.float64:
    """Sum ``k`` of Gaussian ``g``'s own costs (:func:`accumulate_photo_costs`)."""
    return fixed_value(gauss_costs, g, k, wp.float64(1.0))


@wp.func
def correct_gaussian_pose(vox: PhotoVoxels, v: int, mean: wp.vec3, quat: wp.vec4):
    """Voxel ``v``'s refined correction applied to one Gaussian (float64, returned as float32): (mu', q'),
    mu' = c_v + d_v + R_v (mu - c_v) metres, q' = q(R_v) q renormalised (wxyz; left as is where its norm is 0)."""
    c = vox.center[v]
    R = vox.rot[v]
    m = c + vox.shift[v] + R * (vec3_f64(mean) - c)
    qd = wp.vec4d(wp.float64(quat[0]), wp.float64(quat[1]), wp.float64(quat[2]), wp.float64(quat[3]))
    qn = quat_wxyz_multiply(quat_wxyz_from_rotation(R), qd)
    ln = wp.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
    if ln > wp.float64(0.0):
        qn = qn / ln
    return wp.vec3(float(m[0]), float(m[1]), float(m[2])), wp.vec4(
        float(qn[0]), float(qn[1]), float(qn[2]), float(qn[3])
    )


@wp.kernel
def apply_photo_motion(
    gauss_vid: wp.array(dtype=wp.int32),  # [N] voxel of each Gaussian (-1: none)
    vox: PhotoVoxels,
    key_means: wp.array(dtype=wp.vec3),  # [N] keyframe means, metres
    key_quats: wp.array(dtype=wp.vec4),  # [N] keyframe quaternions wxyz
    force_refined: int,  # 1: apply every voxel's refined correction whatever its choice (the tentative refined model)
    # [N, 2 x 4] each Gaussian's own cost at the codec / refined pose, its samples, its cost at the keyframe pose
    # (fixed point of unit 1, :func:`accumulate_photo_costs`)
    gauss_costs: wp.array2d(dtype=wp.int64),
    attribute: int,  # 1: a Gaussian whose own samples are worse at the refined pose keeps the codec pose
    attribute_keyframe: int,  # 1: a Gaussian whose own samples are worse at the keyframe pose keeps the codec pose
    gauss_state: wp.array(dtype=wp.int32),  # [N] the codec update's per-Gaussian state (kernels/attribution.py)
    use_state: int,  # 1: a Gaussian the codec update observed still (or home) keeps the codec pose
    means: wp.array(dtype=wp.vec3),  # [N] in/out, metres
    quats: wp.array(dtype=wp.vec4),  # [N] in/out, wxyz
):
    """Per Gaussian, its voxel's choice: back to the keyframe pose (0), unchanged (1), or the refined correction (2):
    mu' = c_v + d_v + R_v (mu - c_v), q' = q(R_v) q. With ``attribute`` (the refined correction) and
    ``attribute_keyframe`` (the keyframe pose), the voxel's choice is a proposal to each Gaussian: one whose own
    samples cost more at it than at the codec pose stays (a voxel that straddles a moving part's edge neither drags the
    static content beside it along nor sends the part back to the keyframe with the static content); one without
    samples follows its voxel.
    With ``use_state``, a Gaussian whose own codec observations showed no image motion this frame (still, or home)
    keeps the codec pose too: where the codec sees no motion, the pictures' residual is the decoder's noise."""
    g = wp.tid()
    v = gauss_vid[g]
    if v < 0:
        return
    ch = vox.choice[v]
    own = wp.float64(0.0)  # the Gaussian's own samples
    if attribute != 0 or attribute_keyframe != 0:
        own = gauss_cost(gauss_costs, g, 2)
    if force_refined != 0:
        ch = 2
    elif ch == 0:
        # the keyframe pose is a proposal too: a Gaussian whose own samples cost less at the codec pose keeps it
        if attribute_keyframe != 0:
            if own > wp.float64(0.0) and gauss_cost(gauss_costs, g, 3) >= gauss_cost(gauss_costs, g, 0):
                ch = 1
    elif ch == 2:
        if attribute != 0:
            if own > wp.float64(0.0) and gauss_cost(gauss_costs, g, 1) > gauss_cost(gauss_costs, g, 0):
                ch = 1
        if use_state != 0:
            st = gauss_state[g]
            if st == GAUSS_STILL or st == GAUSS_HOME:
                ch = 1
    if ch == 0:
        means[g] = key_means[g]
        quats[g] = key_quats[g]
    elif ch == 2:
        mean, quat = correct_gaussian_pose(vox, v, means[g], quats[g])
        means[g] = mean
        quats[g] = quat


# ---------------------------------------------------------------------------------------------------------------------
# Entry (``photo_enter="moved"``): a voxel enters the stage only where the codec moved it or (with Gauss-Newton steps)
# its pictures' cost at its start is above the quiet test's; the samples of the voxels that enter are gathered, the
# rest read nothing. The guard alone needs no cost screen: a still voxel's keyframe pose is its codec fit, so its
# choice is the codec fit whatever its pictures.


@wp.kernel
def mark_moved_voxels(
    gauss_vid: wp.array(dtype=wp.int32),  # [N] voxel of each Gaussian (-1: none)
    key_means: wp.array(dtype=wp.vec3),  # [N] keyframe means, metres
    key_quats: wp.array(dtype=wp.vec4),  # [N] keyframe quaternions, wxyz
    means: wp.array(dtype=wp.vec3),  # [N] current means (the codec fit), metres
    quats: wp.array(dtype=wp.vec4),  # [N] current quaternions
    moved: wp.array(dtype=wp.int32),  # [V] out (zeroed before): 1 where a Gaussian of the voxel left its keyframe pose
):
    """Per Gaussian: its voxel is moved where the Gaussian is not bit for bit at its keyframe pose (a plain store of
    1, the same whatever the order)."""
    g = wp.tid()
    v = gauss_vid[g]
    if v < 0:
        return
    km = key_means[g]
    m = means[g]
    kq = key_quats[g]
    q = quats[g]
    same = km[0] == m[0] and km[1] == m[1] and km[2] == m[2]
    same = same and kq[0] == q[0] and kq[1] == q[1] and kq[2] == q[2] and kq[3] == q[3]
    if not same:
        moved[v] = 1


@wp.func
def still_slot_residual(
    c: int, j: int, i: int, stride: int, lum: wp.array3d(dtype=wp.float32), key_lum: wp.array3d(dtype=wp.float32)
) -> wp.vec2d:
    """(keyframe luminance x, frame t's y) at the pixel of sample slot (c, j, i): a sample whose voxel stayed at its
    keyframe pose projects there (the cameras are fixed), so ``y - (a x + b)`` is its residual at the start."""
    py = j * stride
    px = i * stride
    return wp.vec2d(wp.float64(key_lum[c, py, px]), wp.float64(lum[c, py, px]))


@wp.kernel
def screen_exposure(
    slot_vid: wp.array(dtype=wp.int32),  # [C Hs Ws] each sample slot's voxel (-1: empty), the slot layout
    moved: wp.array(dtype=wp.int32),  # [V] 1 where the codec moved the voxel
    lum: wp.array3d(dtype=wp.float32),  # [C, H, W] frame t's blurred luminance
    key_lum: wp.array3d(dtype=wp.float32),  # [C, H, W] the keyframe's
    camera_ok: wp.array(dtype=wp.int32),  # [C]
    stride: int,
    sums: wp.array2d(dtype=wp.int64),  # [C, 2 x 5] out (zeroed before), as :func:`accumulate_exposure`
):
    """:func:`accumulate_exposure` over the pictures at the slots of the still voxels (no sample read)."""
    c, j, i = wp.tid()
    Hs = slot_vid.shape[0] // (lum.shape[0] * ((lum.shape[2] + stride - 1) // stride))
    Ws = (lum.shape[2] + stride - 1) // stride
    v = slot_vid[(c * Hs + j) * Ws + i]
    if v < 0 or camera_ok[c] == 0:
        return
    if moved[v] != 0:
        return
    xy = still_slot_residual(c, j, i, stride, lum, key_lum)
    one = wp.float64(1.0)
    fixed_add(sums, c, 0, one, one)
    fixed_add(sums, c, 1, xy[0], one)
    fixed_add(sums, c, 2, xy[1], one)
    fixed_add(sums, c, 3, xy[0] * xy[0], one)
    fixed_add(sums, c, 4, xy[0] * xy[1], one)


@wp.func
def residual_bin(r: wp.float64) -> int:
    """The histogram bin of residual ``r`` (:func:`histogram_residuals`)."""
    b = int(wp.abs(r) / wp.float64(HIST_MAX) * wp.float64(HIST_BINS))
    return wp.min(b, wp.int32(HIST_BINS) - 1)


@wp.kernel
def screen_residuals(
    slot_vid: wp.array(dtype=wp.int32),  # [C Hs Ws] each sample slot's voxel (-1: empty)
    moved: wp.array(dtype=wp.int32),  # [V]
    lum: wp.array3d(dtype=wp.float32),
    key_lum: wp.array3d(dtype=wp.float32),
    exposure: wp.array(dtype=wp.vec2d),  # [C] (gain, bias)
    camera_ok: wp.array(dtype=wp.int32),
    stride: int,
    hist: wp.array(dtype=wp.int32),  # [HIST_BINS] out (zeroed before): |r| of the still voxels' slots
    hist_all: wp.array(dtype=wp.int32),  # [HIST_BINS] out (zeroed before): every filled slot's
):
    """:func:`histogram_residuals` on the pictures at the slots (the noise of the still voxels; no sample read)."""
    c, j, i = wp.tid()
    Hs = slot_vid.shape[0] // (lum.shape[0] * ((lum.shape[2] + stride - 1) // stride))
    Ws = (lum.shape[2] + stride - 1) // stride
    v = slot_vid[(c * Hs + j) * Ws + i]
    if v < 0 or camera_ok[c] == 0:
        return
    xy = still_slot_residual(c, j, i, stride, lum, key_lum)
    e = exposure[c]
    b = residual_bin(xy[1] - (e[0] * xy[0] + e[1]))
    wp.atomic_add(hist_all, b, 1)
    if moved[v] == 0:
        wp.atomic_add(hist, b, 1)


@wp.kernel
def screen_costs(
    slot_vid: wp.array(dtype=wp.int32),  # [C Hs Ws] each sample slot's voxel of the level (-1: empty)
    lum: wp.array3d(dtype=wp.float32),
    key_lum: wp.array3d(dtype=wp.float32),
    exposure: wp.array(dtype=wp.vec2d),
    camera_ok: wp.array(dtype=wp.int32),
    stride: int,
    sigma: wp.array(dtype=wp.float64),  # [1] the noise
    huber_k: wp.float64,  # Huber scale in units of sigma
    costs: wp.array2d(dtype=wp.int64),  # [V, 2 x 2] out (zeroed before): Huber cost, slots; fixed point of unit 1
):
    """Per slot: the Huber cost of its pixel's difference to the keyframe's (under the exposure), which is the cost at
    its start of a sample whose voxel stayed still, added to its voxel (fixed-point sums, no sample read)."""
    c, j, i = wp.tid()
    if camera_ok[c] == 0:
        return
    Hs = slot_vid.shape[0] // (lum.shape[0] * ((lum.shape[2] + stride - 1) // stride))
    Ws = (lum.shape[2] + stride - 1) // stride
    v = slot_vid[(c * Hs + j) * Ws + i]
    if v < 0:
        return
    xy = still_slot_residual(c, j, i, stride, lum, key_lum)
    e = exposure[c]
    one = wp.float64(1.0)
    fixed_add(costs, v, 0, huber_cost(xy[1] - (e[0] * xy[0] + e[1]), huber_k * sigma[0]), one)
    fixed_add(costs, v, 1, one, one)


@wp.kernel
def enter_photo_voxels(
    moved: wp.array(dtype=wp.int32),  # [V] 1 where the codec moved the voxel
    costs: wp.array2d(dtype=wp.int64),  # [V, 2 x 2] the still cost sums (:func:`screen_costs`)
    start: wp.array(dtype=wp.int32),  # [V + 1] the voxel's samples in the voxel-sorted order
    sigma: wp.array(dtype=wp.float64),  # [1] the noise
    quiet: wp.float64,  # the quiet test's factor (:func:`solve_photo_step`); <= 0: the moved voxels only
    min_samples: int,  # a still voxel with fewer samples is never refined (:func:`solve_photo_step`), so never enters
    counts: wp.array(dtype=wp.int32),  # [V] out: the voxel's samples where it enters, else 0
    totals: wp.array(dtype=wp.int32),  # [2] out (zeroed before): voxels entered, samples entered
):
    """Per voxel: it enters where the codec moved it or, with ``quiet`` > 0, where its mean Huber cost at its start
    exceeds the quiet test's ``quiet sigma^2 / 2`` (the Gauss-Newton steps would not call it still) over at least
    ``min_samples`` samples."""
    v = wp.tid()
    n = start[v + 1] - start[v]
    enter = moved[v] != 0
    if not enter and quiet > wp.float64(0.0) and n >= min_samples:
        one = wp.float64(1.0)
        m = fixed_value(costs, v, 1, one)
        s = sigma[0]
        enter = m > wp.float64(0.0) and fixed_value(costs, v, 0, one) / m > quiet * wp.float64(0.5) * s * s
    counts[v] = 0
    if enter and n > 0:
        counts[v] = n
        wp.atomic_add(totals, 0, 1)
        wp.atomic_add(totals, 1, n)


@wp.kernel
def gather_entered_samples(
    ends: wp.array(dtype=wp.int32),  # [V] inclusive scan of the entered voxels' sample counts
    counts: wp.array(dtype=wp.int32),  # [V]
    start: wp.array(dtype=wp.int32),  # [V + 1] the voxels' samples in ``order``
    order: wp.array(dtype=wp.int32),  # [P'] the filled slots sorted by voxel
    src: PhotoSamples,  # the level's samples, slot layout
    dst: PhotoSamples,  # out: the entered voxels' samples, voxel by voxel
):
    """One thread per entered sample k: its voxel is the first whose scan end exceeds k (a binary search, no atomics),
    its slot the voxel's (k - its first entered index)-th; its sample copied to ``dst[k]``."""
    k = wp.tid()
    lo = int(0)
    hi = ends.shape[0] - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if ends[mid] > k:
            hi = mid
        else:
            lo = mid + 1
    s = order[start[lo] + k - (ends[lo] - counts[lo])]
    dst.point[k] = src.point[s]
    dst.ref[k] = src.ref[s]
    dst.gid[k] = src.gid[s]
    dst.vid[k] = src.vid[s]
    dst.cam[k] = src.cam[s]


# ------------------------------------------------------------------ the occlusion test's depth where it is read
@wp.func
def depth_pixel_read(uvz: wp.vec3d, c: int, rig: PhotoRig, frame: PhotoFrame, Wd: int, Hd: int) -> int:
    """The depth-map pixel (``y Wd + x``) that :func:`usable_in_frame` reads for the projected sample ``uvz`` of
    camera ``c``, or -1 where it returns before reading the depth (behind the near plane, outside the image, on an
    intra block): the same tests and the same arithmetic, so the pixel is the one the test reads."""
    if uvz[2] <= rig.near:
        return -1
    u = wp.vec2d(uvz[0], uvz[1])
    if not inside_bilinear(u, rig.width, rig.height):
        return -1
    if frame.use_covered != 0:
        if frame.covered[c, int(wp.floor(u[1])), int(wp.floor(u[0]))] == 0:
            return -1
    return depth_pixel(u, rig.width, rig.height, Wd, Hd)


@wp.kernel
def codec_depth_points(
    samples: PhotoSamples,
    pose: PhotoPose,
    rig: PhotoRig,
    frame: PhotoFrame,
    Wd: int,  # the depth map's width, pixels
    Hd: int,  # its height, pixels
    points: wp.array(dtype=wp.vec2),  # [P] out: the centre of the depth-map pixel the test reads (x + 0.5, y + 0.5)
    cams: wp.array(dtype=wp.int32),  # [P] out: its camera (-1: the test reads no depth for this sample)
    pixels: wp.array(dtype=wp.int32),  # [P] out: that pixel, y Wd + x
):
    """Per sample: the depth-map pixel the occlusion test of its codec pose reads (:func:`accumulate_photo_costs`
    without Gauss-Newton steps, where the codec pose is the only one tested against the model's depth), so that the
    depth is composited at those pixels only (``Rasterizer.sample_depth``) instead of over every train picture."""
    p = wp.tid()
    cams[p] = -1
    g = samples.gid[p]
    if g < 0:
        return
    c = samples.cam[p]
    if frame.camera_ok[c] == 0:
        return
    Xt = carried_point(samples.point[p], g, pose.key_means, pose.key_quats, pose.means, pose.quats)
    uvz = project_point(rig.K[c], rig.view_R[c], rig.view_t[c], Xt)
    px = depth_pixel_read(uvz, c, rig, frame, Wd, Hd)
    if px < 0:
        return
    x = px % Wd
    y = px // Wd
    points[p] = wp.vec2(float(x) + 0.5, float(y) + 0.5)
    cams[p] = c
    pixels[p] = px


@wp.kernel
def scatter_depth_points(
    cams: wp.array(dtype=wp.int32),  # [P] camera of each point (-1: none)
    pixels: wp.array(dtype=wp.int32),  # [P] its depth-map pixel, y Wd + x
    values: wp.array(dtype=wp.float32),  # [P] the model's depth there, metres
    depth: wp.array3d(dtype=wp.float32),  # [C, Hd, Wd] out: written at those pixels only
):
    """The sampled depths into the depth map at their pixels (points of one pixel carry the same value: the same
    composite); the other pixels are not read by the test and keep whatever they held."""
    p = wp.tid()
    c = cams[p]
    if c < 0:
        return
    Wd = depth.shape[2]
    px = pixels[p]
    depth[c, px // Wd, px % Wd] = values[p]
