"""Keyframe-anchored lifting (beyond the paper): per camera, an origin map chained through the GOP by the motion
vectors, and correspondences lifted at the keyframe's own depth.

Why: the paper lifts frame t's motion vectors at the depth of the current Gaussians G(t-1). Once the Gaussians trail
the images, that depth belongs to the wrong surfaces and every later frame recovers less (the lag compounds). Here
every pixel of frame t is traced back to the keyframe image instead:

* ``O_t(u)`` (the origin map of a camera) is the continuous pixel of the keyframe image whose content is at pixel
  ``u`` of frame t: ``O_0(u) = u`` and ``O_t(u) = O_{t-1}(u + mv_t(u))`` with ``mv_t(u) = src - dst`` of the codec block
  covering ``u`` (:func:`chain_origin_map`). Pixels of intra blocks (no exported vector), and those whose source
  leaves the image or lands on unknown pixels, become unknown (:data:`UNKNOWN`) for the rest of the GOP.
* The keyframe's depth, alpha and owning Gaussian (the one of the largest compositing weight; render mode
  "depth+id") at ``O_t(u)`` give a surface point ``p_k`` of the keyframe, exact where the keyframe is.
* The owning Gaussian's accumulated rigid motion since the keyframe, read from its current and keyframe pose
  (``R_g = R(q) R(q_key)^T``, ``g = R_g (p - mu_key) + mu``), carries ``p_k`` to where the model has it now: ``p_s``.
* The surface point is on the view ray of ``u`` at frame t; ``p_d`` is the point of that ray nearest to ``p_s``.
  The ray fit (kernels/kabsch.py) then trusts only the across-ray part of ``p_d - p_s``: the motion of frame t plus
  whatever lag the model had, so the loop is closed (a lag is seen, and corrected, the next frame).

Coordinates: pixels are continuous (pixel (row i, col j) has centre (j + 0.5, i + 0.5)); world points float64 metres.
"""

from __future__ import annotations

import warp as wp

from .lift import CorrespondencesArg, MotionVectorsArg, RigArg, back_project, block_sample_count, block_sample_offset

UNKNOWN = wp.constant(-1.0e9)
"""Origin-map value (both coordinates) of a pixel whose keyframe origin is unknown."""
HOME_PX = wp.constant(1.0e-3)
"""A sample whose origin is within this many pixels of itself shows the content of its own keyframe pixel (a chain of
zero vectors keeps the origin exact): it votes that its Gaussian is where the keyframe has it."""
CONSISTENT_PX = wp.constant(0.5)
"""Bilinear chaining needs the origins of the four neighbours to keep their pixel spacing to within this many pixels;
otherwise (an object edge, a block border with two motions) the nearest neighbour's origin is taken."""


@wp.func
def origin_known(o: wp.vec2) -> bool:
    """True when ``o`` is a keyframe pixel, not :data:`UNKNOWN`."""
    return o[0] > UNKNOWN * 0.5


@wp.kernel
def reset_origin_map(origin: wp.array3d(dtype=wp.vec2)):  # [C, H, W] out: O_0(u) = u
    c, y, x = wp.tid()
    origin[c, y, x] = wp.vec2(float(x) + 0.5, float(y) + 0.5)


@wp.kernel
def fill_block_motion(
    mv_dst: wp.array(dtype=wp.vec2),  # [B] block centre in frame t, pixels
    mv_src: wp.array(dtype=wp.vec2),  # [B] block centre in frame t-1, pixels
    mv_size: wp.array(dtype=wp.vec2i),  # [B] block (w, h), pixels
    mv_cam: wp.array(dtype=wp.int32),  # [B] camera index
    num_blocks: wp.array(dtype=wp.int32),  # [1] blocks this frame
    pixel_mv: wp.array3d(dtype=wp.vec2),  # [C, H, W] out: src - dst of the block covering the pixel, pixels
    pixel_covered: wp.array3d(dtype=wp.int32),  # [C, H, W] out: 1 where a block covers the pixel (zeroed before)
):
    """Paint each block's vector onto its pixels: the block spans [dst - size/2, dst + size/2) (pixel centres
    inside)."""
    b = wp.tid()
    if b >= num_blocks[0]:
        return
    size = mv_size[b]
    c = mv_cam[b]
    d = mv_dst[b]
    mv = mv_src[b] - d
    x0 = int(wp.floor(d[0] - 0.5 * float(size[0]) + 0.5))
    y0 = int(wp.floor(d[1] - 0.5 * float(size[1]) + 0.5))
    H = pixel_mv.shape[1]
    W = pixel_mv.shape[2]
    for yy in range(size[1]):
        py = y0 + yy
        if py >= 0 and py < H:
            for xx in range(size[0]):
                px = x0 + xx
                if px >= 0 and px < W:
                    pixel_mv[c, py, px] = mv
                    pixel_covered[c, py, px] = 1


@wp.kernel
def smooth_block_motion(
    pixel_mv: wp.array3d(dtype=wp.vec2),  # [C, H, W] block-constant vectors (fill_block_motion), pixels
    pixel_covered: wp.array3d(dtype=wp.int32),  # [C, H, W]
    radius: int,  # tap spacing, pixels (half a macroblock: 8)
    agree_px: float,  # a tap is used where its vector is within this of the pixel's own
    smoothed: wp.array3d(dtype=wp.vec2),  # [C, H, W] out
):
    """Edge-preserving interpolation of the block-constant field: a tent-weighted mean over the 3 x 3 taps at
    +-``radius`` that carry a vector within ``agree_px`` of the pixel's own. Inside a moving part that turns or
    deforms, the field then varies across a block as the motion does (a block's single vector is right at its centre
    only, and the error at its edges, up to half the block times the rotation per frame, adds up along a chain); at a
    motion boundary the taps of the other motion are left out, so the boundary stays sharp."""
    c, y, x = wp.tid()
    m0 = pixel_mv[c, y, x]
    out = m0
    if pixel_covered[c, y, x] != 0:
        H = pixel_mv.shape[1]
        W = pixel_mv.shape[2]
        acc = wp.vec2(0.0, 0.0)
        wsum = float(0.0)
        for j in range(3):
            for i in range(3):
                dx = (i - 1) * radius
                dy = (j - 1) * radius
                xx = x + dx
                yy = y + dy
                if xx >= 0 and yy >= 0 and xx < W and yy < H:
                    if pixel_covered[c, yy, xx] != 0:
                        m = pixel_mv[c, yy, xx]
                        if wp.length(m - m0) <= agree_px:
                            w = (1.0 - wp.abs(float(dx)) / (2.0 * float(radius))) * (
                                1.0 - wp.abs(float(dy)) / (2.0 * float(radius))
                            )
                            acc = acc + m * w
                            wsum = wsum + w
        if wsum > 0.0:
            out = acc / wsum
    smoothed[c, y, x] = out


@wp.func
def sample_origin(origin: wp.array3d(dtype=wp.vec2), c: int, s: wp.vec2) -> wp.vec2:
    """The origin map of camera ``c`` at the continuous pixel ``s``: bilinear between the four pixel centres around
    ``s`` when all four are known and keep their spacing (:data:`CONSISTENT_PX`), else the nearest pixel's origin
    moved by the offset of ``s`` from its centre; :data:`UNKNOWN` outside the image or on an unknown pixel."""
    H = origin.shape[1]
    W = origin.shape[2]
    out = wp.vec2(UNKNOWN, UNKNOWN)
    if s[0] >= 0.0 and s[1] >= 0.0 and s[0] < float(W) and s[1] < float(H):
        fx = s[0] - 0.5
        fy = s[1] - 0.5
        x0 = int(wp.floor(fx))
        y0 = int(wp.floor(fy))
        ax = fx - float(x0)
        ay = fy - float(y0)
        bilinear = False
        if x0 >= 0 and y0 >= 0 and x0 + 1 < W and y0 + 1 < H:
            o00 = origin[c, y0, x0]
            o10 = origin[c, y0, x0 + 1]
            o01 = origin[c, y0 + 1, x0]
            o11 = origin[c, y0 + 1, x0 + 1]
            if origin_known(o00) and origin_known(o10) and origin_known(o01) and origin_known(o11):
                e1 = wp.length(o10 - o00 - wp.vec2(1.0, 0.0))
                e2 = wp.length(o01 - o00 - wp.vec2(0.0, 1.0))
                e3 = wp.length(o11 - o00 - wp.vec2(1.0, 1.0))
                if wp.max(e1, wp.max(e2, e3)) <= CONSISTENT_PX:
                    bilinear = True
                    out = (o00 * (1.0 - ax) + o10 * ax) * (1.0 - ay) + (o01 * (1.0 - ax) + o11 * ax) * ay
        if not bilinear:
            nx = int(wp.floor(s[0]))
            ny = int(wp.floor(s[1]))
            o = origin[c, ny, nx]
            if origin_known(o):
                out = o + (s - wp.vec2(float(nx) + 0.5, float(ny) + 0.5))
    return out


@wp.kernel
def chain_origin_map(
    origin_prev: wp.array3d(dtype=wp.vec2),  # [C, H, W] O_{t-1}: keyframe pixel of each pixel's content at t-1
    pixel_mv: wp.array3d(dtype=wp.vec2),  # [C, H, W] src - dst of frame t, pixels
    pixel_covered: wp.array3d(dtype=wp.int32),  # [C, H, W] 1 where a block (with a vector) covers the pixel
    origin_next: wp.array3d(dtype=wp.vec2),  # [C, H, W] out: O_t(u) = O_{t-1}(u + mv_t(u)), UNKNOWN where lost
):
    c, y, x = wp.tid()
    o = wp.vec2(UNKNOWN, UNKNOWN)
    if pixel_covered[c, y, x] != 0:
        s = wp.vec2(float(x) + 0.5, float(y) + 0.5) + pixel_mv[c, y, x]
        o = sample_origin(origin_prev, c, s)
    origin_next[c, y, x] = o


@wp.func
def quat_wxyz_to_rotation_f64(q: wp.vec4) -> wp.mat33d:
    """Rotation matrix (float64) of the wxyz quaternion ``q`` (normalised here; zero gives the identity)."""
    w = wp.float64(q[0])
    x = wp.float64(q[1])
    y = wp.float64(q[2])
    z = wp.float64(q[3])
    n = wp.sqrt(w * w + x * x + y * y + z * z)
    one = wp.float64(1.0)
    two = wp.float64(2.0)
    if n == wp.float64(0.0):
        return wp.identity(n=3, dtype=wp.float64)
    w = w / n
    x = x / n
    y = y / n
    z = z / n
    return wp.mat33d(
        one - two * (y * y + z * z),
        two * (x * y - w * z),
        two * (x * z + w * y),
        two * (x * y + w * z),
        one - two * (x * x + z * z),
        two * (y * z - w * x),
        two * (x * z - w * y),
        two * (y * z + w * x),
        one - two * (x * x + y * y),
    )


@wp.func
def vec3_f64(v: wp.vec3) -> wp.vec3d:
    """float32 -> float64 3-vector."""
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.struct
class KeyframeArg:
    """The keyframe maps the anchored lift reads: the origin maps at full resolution, the keyframe's depth, opacity
    and owner at the depth render's, and the keyframe pose of every Gaussian."""

    origin: wp.array3d(dtype=wp.vec2)  # [C, H, W] O_t, keyframe pixels (full resolution)
    depth: wp.array3d(dtype=wp.float32)  # [C, Hd, Wd] keyframe z-depth, metres (0: nothing hit)
    alpha: wp.array3d(dtype=wp.float32)  # [C, Hd, Wd] keyframe accumulated opacity
    gid: wp.array3d(dtype=wp.int32)  # [C, Hd, Wd] keyframe Gaussian of the largest weight (-1: none)
    depth_scale: wp.vec2d  # (Wd / W, Hd / H): full-res pixel -> depth-map pixel
    means: wp.array(dtype=wp.vec3)  # [N] keyframe means, metres
    quats: wp.array(dtype=wp.vec4)  # [N] keyframe quaternions wxyz


@wp.struct
class AnchorLinksArg:
    """What the anchored lift writes beyond the correspondences, one slot per MV sample, [P] each."""

    owner: wp.array(dtype=wp.vec3d)  # [P] the current mean of the owning Gaussian, metres (its voxel key)
    gid: wp.array(dtype=wp.int32)  # [P] the owning Gaussian (per-Gaussian attribution)
    home: wp.array(dtype=wp.int32)  # [P] 1 where the origin is the sample itself (no image motion since the keyframe)
    pk: wp.array(dtype=wp.vec3d)  # [P] the keyframe surface point, metres (per-Gaussian attribution)


@wp.func
def trace_keyframe_pixel(origin: wp.array3d(dtype=wp.vec2), c: int, ud: wp.vec2d):
    """Where the content at continuous pixel ``ud`` of frame t was in the keyframe of camera ``c``: (known, O_t(ud),
    home), the origin map's value at ``ud``'s pixel moved by ``ud``'s offset from that pixel's centre (full-resolution
    pixels), known 0 outside the image or where the origin is :data:`UNKNOWN`, home 1 where the origin is within
    :data:`HOME_PX` of ``ud`` itself."""
    H = origin.shape[1]
    W = origin.shape[2]
    known = int(0)
    home = int(0)
    ox = wp.float64(0.0)
    oy = wp.float64(0.0)
    ix = int(wp.floor(ud[0]))
    iy = int(wp.floor(ud[1]))
    if ix >= 0 and iy >= 0 and ix < W and iy < H:
        o = origin[c, iy, ix]
        if origin_known(o):
            known = 1
            ox = wp.float64(o[0]) + ud[0] - (wp.float64(ix) + wp.float64(0.5))
            oy = wp.float64(o[1]) + ud[1] - (wp.float64(iy) + wp.float64(0.5))
            if wp.abs(ox - ud[0]) < wp.float64(HOME_PX) and wp.abs(oy - ud[1]) < wp.float64(HOME_PX):
                home = 1
    return known, wp.vec2d(ox, oy), home


@wp.func
def carry_keyframe_point(
    key: KeyframeArg,
    c: int,
    o: wp.vec2d,
    ud: wp.vec2d,
    alpha_threshold: float,
    Ki: wp.mat33d,
    Rc: wp.mat33d,
    C: wp.vec3d,
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    tau_mot: wp.float64,
):
    """The keyframe surface point at origin ``o`` (keyframe pixels) of camera ``c`` carried to frame t: (kept, p_s,
    p_d, owner, p_k), p_k back-projected at the keyframe's depth, p_s = p_k moved by its owner's rigid motion since the
    keyframe, p_d the point of ``ud``'s view ray nearest to p_s (metres, world); kept 1 where the keyframe is opaque
    there with an owner and |p_d - p_s| <= ``tau_mot``, else 0 (owner -1 where none was read)."""
    Hd = key.depth.shape[1]
    Wd = key.depth.shape[2]
    ok = int(0)
    g = int(-1)
    ps = wp.vec3d()
    pd = wp.vec3d()
    pk = wp.vec3d()
    xs = wp.floor(o[0] * key.depth_scale[0])
    ys = wp.floor(o[1] * key.depth_scale[1])
    if xs >= wp.float64(0.0) and ys >= wp.float64(0.0) and xs < wp.float64(Wd) and ys < wp.float64(Hd):
        kx = int(xs)
        ky = int(ys)
        d = key.depth[c, ky, kx]
        a = key.alpha[c, ky, kx]
        g = key.gid[c, ky, kx]
        if d > 0.0 and a >= alpha_threshold and g >= 0:
            pk = back_project(Ki, Rc, C, wp.vec2d(o[0], o[1]), wp.float64(d))
            Rg = quat_wxyz_to_rotation_f64(quats[g]) * wp.transpose(quat_wxyz_to_rotation_f64(key.quats[g]))
            ps = vec3_f64(means[g]) + Rg * (pk - vec3_f64(key.means[g]))
            r = wp.normalize(Rc * (Ki * wp.vec3d(ud[0], ud[1], wp.float64(1.0))))
            pd = C + r * wp.dot(ps - C, r)
            if wp.length(pd - ps) <= tau_mot:
                ok = 1
    return ok, ps, pd, g, pk


@wp.kernel
def lift_anchored_samples(
    blocks: MotionVectorsArg,  # this frame's blocks (src: for the static vote)
    samples_per_axis: int,  # 1, 2, 4, or 0 = every pixel
    key: KeyframeArg,  # the keyframe maps and pose
    alpha_threshold: float,
    rig: RigArg,  # the input rig (full resolution)
    means: wp.array(dtype=wp.vec3),  # [N] current means G(t-1), metres
    quats: wp.array(dtype=wp.vec4),  # [N] current quaternions
    tau_mot: wp.float64,  # largest accepted |p_d - p_s|, metres
    corr: CorrespondencesArg,  # out: p_s (the keyframe surface point where the model has it now), p_d (the point of
    # the sample's view ray nearest to p_s), camera, kept, static (the block's vector of frame t is exactly zero)
    links: AnchorLinksArg,  # out: owner, owning Gaussian, home, keyframe point of every sample slot
    counters: wp.array(dtype=wp.int32),  # [>= 1] counters[0] += kept correspondences
):
    """One thread per codec block of frame t: for each of its samples u, the keyframe surface point at O_t(u) carried
    by its owning Gaussian's motion so far (p_s) and the nearest point of u's ray (p_d) (module docstring)."""
    mv_dst = blocks.dst
    mv_src = blocks.src
    corr_cam = corr.cam
    b = wp.tid()
    if b >= blocks.num_blocks[0]:
        return
    size = blocks.size[b]
    n = block_sample_count(size, samples_per_axis)
    c = blocks.cam[b]
    dst_c = wp.vec2d(wp.float64(mv_dst[b][0]), wp.float64(mv_dst[b][1]))
    still = int(0)
    if mv_src[b][0] == mv_dst[b][0] and mv_src[b][1] == mv_dst[b][1]:
        still = 1
    Ki = rig.K_inv[c]
    Rc = rig.cam_R[c]
    C = rig.cam_c[c]
    base = blocks.offset[b]
    kept = int(0)
    for j in range(n):
        slot = base + j
        ud = dst_c + block_sample_offset(size, samples_per_axis, j)
        corr_cam[slot] = c
        ok = int(0)
        known, o, home = trace_keyframe_pixel(key.origin, c, ud)
        if known == 1:
            ok, ps, pd, g, pk = carry_keyframe_point(key, c, o, ud, alpha_threshold, Ki, Rc, C, means, quats, tau_mot)
            if ok == 1:
                corr.ps[slot] = ps
                corr.pd[slot] = pd
                links.owner[slot] = vec3_f64(means[g])
                links.gid[slot] = g
                links.pk[slot] = pk
        corr.valid[slot] = ok
        corr.is_static[slot] = still
        links.home[slot] = home
        kept += ok
    if kept > 0:
        wp.atomic_add(counters, 0, kept)
