"""Lift codec motion vectors to 3D correspondences (CoDGS Eq. 2-4).

One thread per codec block writes the correspondences of that block's samples into the fixed slots
``block_offset[b] .. block_offset[b] + samples(b) - 1`` (no compaction: slot order is deterministic), with a
``corr_valid`` flag; kept correspondences are counted on the device.

Coordinates: pixels are continuous (pixel (row i, col j) has centre (j + 0.5, i + 0.5)); world positions are
float64 metres.
"""

from __future__ import annotations

import warp as wp


@wp.struct
class MotionVectorsArg:
    """This frame's codec blocks, [B] each (B the block capacity, ``num_blocks[0]`` of them in use)."""

    dst: wp.array(dtype=wp.vec2)  # [B] block centre in frame t, pixels
    src: wp.array(dtype=wp.vec2)  # [B] block centre in frame t-1, pixels
    size: wp.array(dtype=wp.vec2i)  # [B] block (w, h), pixels
    cam: wp.array(dtype=wp.int32)  # [B] camera index (rig order)
    offset: wp.array(dtype=wp.int32)  # [B] first correspondence slot of the block
    num_blocks: wp.array(dtype=wp.int32)  # [1] blocks this frame


@wp.struct
class RigArg:
    """The input rig, [C] each: what back-projects a full-resolution pixel."""

    K_inv: wp.array(dtype=wp.mat33d)  # [C] inverse intrinsics of the full-resolution camera
    cam_R: wp.array(dtype=wp.mat33d)  # [C] camera->world rotation
    cam_c: wp.array(dtype=wp.vec3d)  # [C] camera centre, metres, world


@wp.struct
class CorrespondencesArg:
    """What a lift writes, one slot per MV sample, [P] each (P the correspondence capacity)."""

    ps: wp.array(dtype=wp.vec3d)  # [P] p_s, metres, world
    pd: wp.array(dtype=wp.vec3d)  # [P] p_d, metres, world
    cam: wp.array(dtype=wp.int32)  # [P] camera index
    valid: wp.array(dtype=wp.int32)  # [P] 1 = kept
    is_static: wp.array(dtype=wp.int32)  # [P] 1 where the block's vector is exactly zero (static vote)


@wp.func
def block_sample_count(size: wp.vec2i, samples_per_axis: int) -> int:
    """Samples of a block of ``size`` (w, h) pixels: samples_per_axis^2, or w*h when samples_per_axis == 0."""
    if samples_per_axis == 0:
        return size[0] * size[1]
    return samples_per_axis * samples_per_axis


@wp.func
def block_sample_offset(size: wp.vec2i, samples_per_axis: int, j: int) -> wp.vec2d:
    """Offset (pixels) of sample ``j`` from the block centre: a regular n x n grid of cell centres
    ((k + 0.5) w / n - w / 2), n = samples_per_axis, or every pixel centre when samples_per_axis == 0."""
    nx = samples_per_axis
    ny = samples_per_axis
    if samples_per_axis == 0:
        nx = size[0]
        ny = size[1]
    kx = j % nx
    ky = j // nx
    w = wp.float64(size[0])
    h = wp.float64(size[1])
    ox = (wp.float64(kx) + wp.float64(0.5)) * w / wp.float64(nx) - wp.float64(0.5) * w
    oy = (wp.float64(ky) + wp.float64(0.5)) * h / wp.float64(ny) - wp.float64(0.5) * h
    return wp.vec2d(ox, oy)


@wp.func
def back_project(K_inv: wp.mat33d, cam_R: wp.mat33d, cam_c: wp.vec3d, u: wp.vec2d, d: wp.float64) -> wp.vec3d:
    """Eq. 2: world point (metres) of continuous pixel ``u`` at z-depth ``d`` (metres) for camera-to-world
    rotation ``cam_R`` and centre ``cam_c``."""
    ray = K_inv * wp.vec3d(u[0], u[1], wp.float64(1.0))
    return cam_R * (ray * d) + cam_c


@wp.func
def lift_block_sample(
    depth: wp.array3d(dtype=wp.float32),
    alpha: wp.array3d(dtype=wp.float32),
    c: int,
    us: wp.vec2d,
    ud: wp.vec2d,
    depth_scale: wp.vec2d,
    alpha_threshold: float,
    K_inv: wp.mat33d,
    cam_R: wp.mat33d,
    cam_c: wp.vec3d,
    tau_mot: wp.float64,
):
    """Eq. 2-4 for one sample of camera ``c``: (kept, p_s, p_d), p_s the source pixel ``us`` back-projected at the
    depth of G(t-1) there (``depth``, ``alpha`` [C, Hd, Wd], metres), p_d the destination ``ud`` at that same depth;
    kept (1) where the depth is opaque and |p_d - p_s| <= ``tau_mot`` (metres), else 0 with p_s, p_d unset."""
    Hd = depth.shape[1]
    Wd = depth.shape[2]
    ok = int(0)
    ps = wp.vec3d()
    pd = wp.vec3d()
    xs = wp.floor(us[0] * depth_scale[0])
    ys = wp.floor(us[1] * depth_scale[1])
    if xs >= wp.float64(0.0) and ys >= wp.float64(0.0) and xs < wp.float64(Wd) and ys < wp.float64(Hd):
        ix = int(xs)
        iy = int(ys)
        d = depth[c, iy, ix]
        a = alpha[c, iy, ix]
        if d > 0.0 and a >= alpha_threshold:
            dd = wp.float64(d)
            ps = back_project(K_inv, cam_R, cam_c, us, dd)
            pd = back_project(K_inv, cam_R, cam_c, ud, dd)
            # |p_d - p_s| from the pixel difference (exact, no cancellation far from the origin)
            dv = K_inv * wp.vec3d(ud[0] - us[0], ud[1] - us[1], wp.float64(0.0))
            if wp.length(dv) * dd <= tau_mot:
                ok = 1
    return ok, ps, pd


@wp.kernel
def lift_motion_vectors(
    blocks: MotionVectorsArg,  # this frame's blocks
    samples_per_axis: int,  # 1, 2, 4, or 0 = every pixel
    rig: RigArg,  # the input rig
    depth: wp.array3d(dtype=wp.float32),  # [C, Hd, Wd] z-depth of G(t-1), metres, 0 = nothing hit
    alpha: wp.array3d(dtype=wp.float32),  # [C, Hd, Wd] accumulated opacity
    depth_scale: wp.vec2d,  # (Wd / W, Hd / H): full-res pixel -> depth-map pixel
    alpha_threshold: float,
    tau_mot: wp.float64,  # metres
    corr: CorrespondencesArg,  # out: p_s, p_d, camera, kept, static of every sample slot
    counters: wp.array(dtype=wp.int32),  # [>=1] counters[0] += kept correspondences
):
    """One thread per codec block: each of its samples back-projected at the depth of G(t-1) at its source (p_s) and
    at its destination with the same depth (p_d), kept where the depth is opaque and |p_d - p_s| <= tau_mot."""
    mv_dst = blocks.dst
    mv_src = blocks.src
    mv_size = blocks.size
    K_inv = rig.K_inv
    cam_R = rig.cam_R
    cam_c = rig.cam_c
    corr_ps = corr.ps
    corr_pd = corr.pd
    corr_cam = corr.cam
    corr_valid = corr.valid
    corr_static = corr.is_static
    b = wp.tid()
    if b >= blocks.num_blocks[0]:
        return
    size = mv_size[b]
    n = block_sample_count(size, samples_per_axis)
    c = blocks.cam[b]
    dst_c = wp.vec2d(wp.float64(mv_dst[b][0]), wp.float64(mv_dst[b][1]))
    mv = wp.vec2d(wp.float64(mv_src[b][0]), wp.float64(mv_src[b][1])) - dst_c
    zero = int(0)
    if mv[0] == wp.float64(0.0) and mv[1] == wp.float64(0.0):
        zero = 1
    base = blocks.offset[b]
    kept = int(0)
    for j in range(n):
        slot = base + j
        ud = dst_c + block_sample_offset(size, samples_per_axis, j)
        us = ud + mv
        corr_cam[slot] = c
        ok, ps, pd = lift_block_sample(
            depth, alpha, c, us, ud, depth_scale, alpha_threshold, K_inv[c], cam_R[c], cam_c[c], tau_mot
        )
        if ok == 1:
            corr_ps[slot] = ps
            corr_pd[slot] = pd
        corr_valid[slot] = ok
        corr_static[slot] = zero
        kept += ok
    if kept > 0:
        wp.atomic_add(counters, 0, kept)
