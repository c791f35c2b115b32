"""Tile-binned 3D Gaussian splatting for many cameras in one pass (projection, binning, compositing).

Conventions (docs/INTERFACES.md, "Rendering"; the NumPy twin is ``tests/reference_raster.py``):

* Camera c has intrinsics ``K_c`` (pixels; last row ``[0, 0, 1]``, any skew) and world->camera
  ``V_c = [R | t]`` (OpenCV axes). A Gaussian with centre ``g`` lands at camera point ``p = R g + t`` with depth
  ``z = p.z`` (metres); it is culled when ``z < near``; those with ``0 < z < near`` are counted (``counts[2]``) so
  that the caller can tell when the near plane, not the view, removed the scene.
* 3D covariance ``Sigma = Rq S S^T Rq^T`` with ``Rq`` from the wxyz quaternion (normalised here too) and
  ``S = diag(exp(log_scales))``.  The full K projects: with ``A = K[:2, :2]`` (``[[fx, s], [k10, fy]]``, skew ``s``)
  the mean is ``(u, v) = A (p.x/z, p.y/z) + (cx, cy)`` and the EWA Jacobian ``J = A [[1/z, 0, -tx/z], [0, 1/z, -ty/z]]``
  with ``tx = clamp(p.x/z, -1.3 tan(fovx/2), +1.3 tan(fovx/2))`` (likewise ty), ``tan(fovx/2) = W / (2 fx)``,
  ``tan(fovy/2) = H / (2 fy)``; ``cov2d = J R Sigma R^T J^T + 0.3 I`` (px^2).  Without skew this is the usual
  ``J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]]``, ``(u, v) = (fx p.x/z + cx, fy p.y/z + cy)``.
  A Gaussian with ``det(cov2d) <= 0`` is culled.
* Radius ``r = ceil(3 sqrt(lambda_max(cov2d)))`` px; tile rectangle (16x16 px tiles)
  ``[floor((u-r)/16), floor((u+r)/16)]`` x ``[floor((v-r)/16), floor((v+r)/16)]`` clipped to the image's tiles;
  an empty rectangle culls the Gaussian (off screen).  A Gaussian contributes only to the pixels of its tiles.
  The kernels bin to a tighter rectangle that provably gives the same pixels (:func:`splat_tile_rect`).
* Pixel (row i, col j) is sampled at ``(j + 0.5, i + 0.5)``; with ``d = (u, v) - pixel`` the Gaussian's
  ``sigma = 0.5 (A dx^2 + C dy^2) + B dx dy`` (conic ``(A, B, C)`` = inverse of cov2d), skipped if
  ``sigma < 0``; ``alpha = min(0.99, o exp(-sigma))``, skipped if ``alpha < 1/255``.
* Front-to-back by depth (ties: lower Gaussian index first); compositing stops, without the Gaussian,
  when ``T (1 - alpha) < 1e-4``.  Outputs: ``rgb = sum w c + T bg``, ``alpha = 1 - T``,
  ``depth = sum w z / sum w`` (0 where ``sum w = 0``) with ``w = alpha T``, and (depth+id mode) the index of the
  Gaussian of the largest ``w`` (the first in depth order among equal weights; -1 where none contributes).

Pipeline (one launcher per stage in ``codgs_warp.rendering``, sequenced by its ``Rasterizer``): ``project_gaussians_*``
(one thread per camera x Gaussian) -> inclusive ``wp.utils.array_scan`` of the tile counts -> ``emit_intersections``
(int64 keys: camera tile id ``cam * tiles_per_cam + ty * tiles_x + tx`` in the high 32 bits, depth float bits low;
values: the Gaussian-major splat index ``n * C + cam``) -> ``pad_intersections`` (device-side count, sentinel keys past
it) -> ``wp.utils.radix_sort_pairs`` -> ``find_tile_ranges`` -> ``composite_tiles_*`` (``wp.launch_tiled``, one block
per camera tile, shared-memory batches of :data:`BATCH` splats).
"""

from __future__ import annotations

import warp as wp

from .sh import eval_sh_color

TILE_SIZE = 16
"""Tile edge in pixels."""
TILE_PIXELS = TILE_SIZE * TILE_SIZE
BATCH = 256
"""Splats loaded into shared memory per compositing batch."""
BLOCK_DIM = 256
"""Threads per compositing block on CUDA (one per tile pixel)."""
LOWPASS = 0.3
"""Screen-space low-pass added to the 2D covariance diagonal, px^2."""
FOV_CLAMP = 1.3
"""EWA Jacobian clamp, in units of tan(fov/2)."""
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1.0e-4
SIGMA_MAX = 5.5413 + 1.0e-3
"""ln(255) plus a margin: splats with a larger Mahalanobis term cannot reach alpha = 1/255."""

vec8 = wp.types.vector(length=8, dtype=wp.float32)
"""A projected splat: (u, v, conic_A, conic_B, conic_C, opacity, depth z, radius)."""


@wp.func
def quat_to_rotation(q: wp.vec4) -> wp.mat33:
    """Rotation matrix of the wxyz quaternion ``q`` (normalised here; a zero quaternion gives identity)."""
    n = wp.length(q)
    w = float(1.0)
    x = float(0.0)
    y = float(0.0)
    z = float(0.0)
    if n > 0.0:
        w = q[0] / n
        x = q[1] / n
        y = q[2] / n
        z = q[3] / n
    return wp.mat33(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )


@wp.func
def splat_tile_rect(s: vec8, tiles_x: int, tiles_y: int) -> wp.vec4i:
    """Tiles ``[x0, x1) x [y0, y1)`` a projected splat is binned to: its 3-sigma square, tightened without
    changing any pixel.  A pixel receives the splat only if ``alpha = o exp(-sigma) >= 1/255``, i.e. inside the
    ellipse ``sigma <= L = ln(255 o)``, whose bounding box has half-widths ``sqrt(2 L cov_xx)``,
    ``sqrt(2 L cov_yy)``; the rectangle is that box (L + 0.01 for float rounding) clipped to the square, and
    empty when ``255 o <= 1``.  See the module docstring for the 3-sigma rule."""
    r = s[7]
    L = wp.log(255.0 * s[5]) + 0.01
    if L <= 0.01:
        return wp.vec4i(0, 0, 0, 0)
    det_conic = s[2] * s[4] - s[3] * s[3]
    ex = r
    ey = r
    if det_conic > 0.0:
        ex = wp.min(r, wp.sqrt(2.0 * L * s[4] / det_conic))
        ey = wp.min(r, wp.sqrt(2.0 * L * s[2] / det_conic))
    ts = float(TILE_SIZE)
    fx0 = wp.clamp(wp.floor((s[0] - ex) / ts), -1.0, float(tiles_x) + 1.0)
    fx1 = wp.clamp(wp.floor((s[0] + ex) / ts) + 1.0, -1.0, float(tiles_x) + 1.0)
    fy0 = wp.clamp(wp.floor((s[1] - ey) / ts), -1.0, float(tiles_y) + 1.0)
    fy1 = wp.clamp(wp.floor((s[1] + ey) / ts) + 1.0, -1.0, float(tiles_y) + 1.0)
    return wp.vec4i(
        wp.clamp(int(fx0), 0, tiles_x),
        wp.clamp(int(fx1), 0, tiles_x),
        wp.clamp(int(fy0), 0, tiles_y),
        wp.clamp(int(fy1), 0, tiles_y),
    )


@wp.func
def transform_covariance(R: wp.mat33, q: wp.vec4, ls: wp.vec3) -> wp.mat33:
    """The 3D covariance ``Rq S S^T Rq^T`` (m^2) of the Gaussian of wxyz quaternion ``q`` and log-scales ``ls``,
    turned into the camera frame by the world->camera rotation ``R``."""
    Rq = quat_to_rotation(q)
    M = Rq * wp.diag(wp.vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2])))
    cov_w = M * wp.transpose(M)
    return R * cov_w * wp.transpose(R)


@wp.func
def project_covariance(p: wp.vec3, K: wp.mat33, cov_c: wp.mat33, width: int, height: int) -> wp.vec3:
    """(a, b, c) of ``cov2d = J cov_c J^T + 0.3 I`` = [[a, b], [b, c]] (px^2) at the camera point ``p`` (metres,
    z > 0), J the EWA Jacobian of the full K with the tangents clamped (module docstring)."""
    z = p[2]
    fx = K[0, 0]
    fy = K[1, 1]
    sk = K[0, 1]  # skew
    k10 = K[1, 0]
    lim_x = float(FOV_CLAMP) * 0.5 * float(width) / fx
    lim_y = float(FOV_CLAMP) * 0.5 * float(height) / fy
    txz = wp.clamp(p[0] / z, -lim_x, lim_x)
    tyz = wp.clamp(p[1] / z, -lim_y, lim_y)
    # J = A Jn, A = K[:2, :2], Jn = [[1/z, 0, -tx/z], [0, 1/z, -ty/z]] (= the skew-free J when sk = k10 = 0)
    j0 = wp.vec3(fx / z, sk / z, -(fx * txz + sk * tyz) / z)
    j1 = wp.vec3(k10 / z, fy / z, -(k10 * txz + fy * tyz) / z)
    a = wp.dot(j0, cov_c * j0) + float(LOWPASS)
    b = wp.dot(j0, cov_c * j1)
    c = wp.dot(j1, cov_c * j1) + float(LOWPASS)
    return wp.vec3(a, b, c)


@wp.func
def pack_splat(p: wp.vec3, K: wp.mat33, abc: wp.vec3, det: float, opacity_logit: float) -> vec8:
    """The projected splat (:data:`vec8`) of camera point ``p`` (metres) with image covariance ``abc`` (px^2,
    determinant ``det`` > 0): image mean, conic, opacity, depth and the 3-sigma radius (module docstring)."""
    z = p[2]
    a = abc[0]
    b = abc[1]
    c = abc[2]
    u = (K[0, 0] * p[0] + K[0, 1] * p[1]) / z + K[0, 2]  # skew-free: fx p.x / z + cx, bit for bit
    v = (K[1, 0] * p[0] + K[1, 1] * p[1]) / z + K[1, 2]
    mid = 0.5 * (a + c)
    lam = mid + wp.sqrt(wp.max(mid * mid - det, 0.0))
    r = wp.ceil(3.0 * wp.sqrt(lam))
    inv = 1.0 / det
    s = vec8()
    s[0] = u
    s[1] = v
    s[2] = c * inv
    s[3] = -b * inv
    s[4] = a * inv
    s[5] = 1.0 / (1.0 + wp.exp(-opacity_logit))
    s[6] = z
    s[7] = r
    return s


def _make_project_kernel(with_color: bool):
    """The projection kernel, with the SH colour per camera (``with_color``, rgb modes) or without (depth mode)."""

    @wp.kernel(enable_backward=False)
    def project_gaussians(
        means: wp.array[wp.vec3],  # [N] metres, world
        quats: wp.array[wp.vec4],  # [N] wxyz
        log_scales: wp.array[wp.vec3],  # [N] log metres
        opacity_logits: wp.array[wp.float32],  # [N]
        sh: wp.array2d[wp.vec3],  # [N, K]
        Ks: wp.array[wp.mat33],  # [C] pixels
        viewmats: wp.array[wp.mat44],  # [C] world->camera
        num_cameras: int,
        width: int,
        height: int,
        tiles_x: int,
        tiles_y: int,
        near: float,
        splats: wp.array[vec8],  # [N*C] out, index n * C + cam
        colors: wp.array[wp.vec3],  # [N*C] out (written only when with_color)
        tiles_touched: wp.array[wp.int64],  # [N*C] out: tiles of the rectangle, 0 = culled
        counts: wp.array[wp.int64],  # [3] in/out: counts[2] += pairs with 0 < z < near (zeroed by the caller)
    ):
        i = wp.tid()  # Gaussian-major: the C threads of one Gaussian are adjacent (its SH is read once per warp)
        n = i // num_cameras
        cam = i - n * num_cameras
        V = viewmats[cam]
        R = wp.mat33(V[0, 0], V[0, 1], V[0, 2], V[1, 0], V[1, 1], V[1, 2], V[2, 0], V[2, 1], V[2, 2])
        t = wp.vec3(V[0, 3], V[1, 3], V[2, 3])
        g = means[n]
        p = R * g + t
        z = p[2]
        count = wp.int64(0)
        if z > 0.0 and z < near:
            wp.atomic_add(counts, 2, wp.int64(1))  # rare unless the near plane does not fit the scene
        if z >= near:
            K = Ks[cam]
            abc = project_covariance(p, K, transform_covariance(R, quats[n], log_scales[n]), width, height)
            det = abc[0] * abc[2] - abc[1] * abc[1]
            if det > 0.0:
                s = pack_splat(p, K, abc, det, opacity_logits[n])
                rect = splat_tile_rect(s, tiles_x, tiles_y)
                count = wp.int64((rect[1] - rect[0]) * (rect[3] - rect[2]))
                if count > wp.int64(0):
                    splats[i] = s
                    if wp.static(with_color):
                        # camera centre -R^T t; view direction normalize(mean - centre)
                        centre = -(wp.transpose(R) * t)
                        d = wp.normalize(g - centre)
                        colors[i] = eval_sh_color(sh, n, sh.shape[1], d)
        tiles_touched[i] = count

    return project_gaussians


project_gaussians_rgb = _make_project_kernel(True)
"""Projection that also evaluates the SH colour per camera (rgb modes)."""
project_gaussians_depth = _make_project_kernel(False)
"""Projection without colour work (depth mode)."""


@wp.kernel(enable_backward=False)
def emit_intersections(
    splats: wp.array[vec8],  # [C*N]
    tiles_touched: wp.array[wp.int64],  # [C*N]
    tile_offsets: wp.array[wp.int64],  # [C*N] inclusive scan of tiles_touched
    num_cameras: int,
    tiles_x: int,
    tiles_y: int,
    capacity: wp.int64,
    tile_mask: wp.array[wp.int32],  # [C*T] with ``masked``: 1 where a tile is binned (mask_tiles_touched's counts)
    masked: int,  # 1: only the tiles of ``tile_mask`` get entries; 0: every tile of the rectangle
    keys: wp.array[wp.int64],  # [2*capacity] out: (cam tile id << 32) | depth bits
    values: wp.array[wp.int32],  # [2*capacity] out: splat index
):
    """Write one (key, value) per tile of each splat's rectangle (with ``masked``, per tile of it in ``tile_mask``);
    entries at or past ``capacity`` are dropped (the caller detects that from the total in ``tile_offsets[-1]``)."""
    i = wp.tid()
    cnt = tiles_touched[i]
    if cnt == wp.int64(0):
        return
    k = tile_offsets[i] - cnt
    if k >= capacity:
        return
    s = splats[i]
    cam = i % num_cameras
    rect = splat_tile_rect(s, tiles_x, tiles_y)
    depth_bits = wp.int64(wp.cast(s[6], wp.int32))  # z > 0: its IEEE bits order like the floats
    tile_base = cam * tiles_x * tiles_y
    for ty in range(rect[2], rect[3]):
        for tx in range(rect[0], rect[1]):
            tid = tile_base + ty * tiles_x + tx
            if masked == 0 or tile_mask[tid] != 0:
                if k < capacity:
                    keys[k] = (wp.int64(tid) << wp.int64(32)) | depth_bits
                    values[k] = i
                k += wp.int64(1)


@wp.func
def point_tile(
    p: wp.vec2, cam: int, num_cameras: int, width: int, height: int, tiles_x: int, tiles_per_cam: int
) -> int:
    """The tile (camera-major index into [C*T]) that holds the continuous point ``p`` = (u, v) of camera ``cam``; -1
    for a camera outside [0, C) or a point outside the image."""
    if cam >= 0 and cam < num_cameras and p[0] >= 0.0 and p[0] < float(width) and p[1] >= 0.0 and p[1] < float(height):
        tx = wp.min(int(p[0]) // TILE_SIZE, tiles_x - 1)
        ty = int(p[1]) // TILE_SIZE
        return cam * tiles_per_cam + ty * tiles_x + tx
    return -1


@wp.kernel(enable_backward=False)
def mark_point_tiles(
    points: wp.array[wp.vec2],  # [P] continuous pixel coordinates (u, v)
    camera_index: wp.array[wp.int32],  # [P]
    num_cameras: int,
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_cam: int,
    tile_mask: wp.array[wp.int32],  # [C*T] in/out (zeroed before): 1 at each tile that holds a point
):
    """Per point of :func:`sample_depth_points`: its camera tile marked (:func:`point_tile`, as there)."""
    k = wp.tid()
    blk = point_tile(points[k], camera_index[k], num_cameras, width, height, tiles_x, tiles_per_cam)
    if blk >= 0:
        tile_mask[blk] = 1


@wp.kernel(enable_backward=False)
def mask_tiles_touched(
    splats: wp.array[vec8],  # [C*N]
    tile_mask: wp.array[wp.int32],  # [C*T] mark_point_tiles'
    num_cameras: int,
    tiles_x: int,
    tiles_y: int,
    tiles_touched: wp.array[wp.int64],  # [C*N] in/out: a splat's tiles, then those of them in ``tile_mask``
):
    """Per splat: its count of tiles cut to the marked ones (a masked bin gives every marked tile the very list, in
    the very order, of a whole bin: the same splats, and the sort keeps equal keys in splat order)."""
    i = wp.tid()
    if tiles_touched[i] == wp.int64(0):
        return
    rect = splat_tile_rect(splats[i], tiles_x, tiles_y)
    tile_base = (i % num_cameras) * tiles_x * tiles_y
    count = wp.int64(0)
    for ty in range(rect[2], rect[3]):
        for tx in range(rect[0], rect[1]):
            if tile_mask[tile_base + ty * tiles_x + tx] != 0:
                count += wp.int64(1)
    tiles_touched[i] = count


@wp.kernel(enable_backward=False)
def pad_intersections(
    tile_offsets: wp.array[wp.int64],  # [M] inclusive scan (M >= 1)
    capacity: wp.int64,
    sentinel_key: wp.int64,
    keys: wp.array[wp.int64],  # [2*capacity] in/out
    values: wp.array[wp.int32],  # [2*capacity] in/out
    counts: wp.array[wp.int64],  # [>= 2] out: (total intersections, used = min(total, capacity))
):
    """Fill entries ``[used, capacity)`` with a key that sorts last; record the device-side counts."""
    i = wp.tid()
    total = tile_offsets[tile_offsets.shape[0] - 1]
    used = wp.min(total, capacity)
    if i == 0:
        counts[0] = total
        counts[1] = used
    if wp.int64(i) >= used:
        keys[i] = sentinel_key
        values[i] = -1


@wp.kernel(enable_backward=False)
def find_tile_ranges(
    keys: wp.array[wp.int64],  # [>= capacity] sorted
    counts: wp.array[wp.int64],  # [2] (total, used)
    tile_start: wp.array[wp.int32],  # [C*T] out (zeroed before)
    tile_end: wp.array[wp.int32],  # [C*T] out (zeroed before)
):
    """Per camera tile, the range ``[start, end)`` of its sorted intersections."""
    i = wp.tid()
    used = int(counts[1])
    if i >= used:
        return
    tile = int(keys[i] >> wp.int64(32))
    if i == 0:
        tile_start[tile] = 0
    else:
        prev = int(keys[i - 1] >> wp.int64(32))
        if prev != tile:
            tile_start[tile] = i
            tile_end[prev] = i
    if i == used - 1:
        tile_end[tile] = used


@wp.func
def splat_alpha(s: vec8, x: float, y: float) -> float:
    """Opacity of splat ``s`` at image point (x, y): ``min(0.99, o exp(-sigma))``, or 0 where it is skipped
    (``sigma < 0`` or ``alpha < 1/255``)."""
    dx = s[0] - x
    dy = s[1] - y
    sigma = 0.5 * (s[2] * dx * dx + s[4] * dy * dy) + s[3] * dx * dy
    alpha = float(0.0)
    # sigma > ln(255) (+ rounding margin) gives o exp(-sigma) < 1/255 for any o <= 1: no exp for far splats
    if sigma >= 0.0 and sigma <= float(SIGMA_MAX):
        a = wp.min(float(ALPHA_MAX), s[5] * wp.exp(-sigma))
        if a >= float(ALPHA_MIN):
            alpha = a
    return alpha


@wp.kernel(enable_backward=False)
def sample_depth_points(
    tile_start: wp.array[wp.int32],  # [C*T]
    tile_end: wp.array[wp.int32],  # [C*T]
    values: wp.array[wp.int32],  # [>= capacity] sorted splat indices
    splats: wp.array[vec8],  # [C*N]
    points: wp.array[wp.vec2],  # [P] continuous pixel coordinates (u, v)
    camera_index: wp.array[wp.int32],  # [P]
    num_cameras: int,
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_cam: int,
    out_depth: wp.array[wp.float32],  # [P] metres, 0 where nothing is hit
    out_alpha: wp.array[wp.float32],  # [P]
):
    """Expected depth and alpha at arbitrary image points: the compositing of ``composite_tiles_*`` at (u, v),
    one thread per point, walking the sorted list of the tile that contains the point."""
    k = wp.tid()
    p = points[k]
    d = float(0.0)
    T = float(1.0)
    blk = point_tile(p, camera_index[k], num_cameras, width, height, tiles_x, tiles_per_cam)
    if blk >= 0:
        acc_z = float(0.0)
        acc_w = float(0.0)
        for j in range(tile_start[blk], tile_end[blk]):
            s = splats[values[j]]
            alpha = splat_alpha(s, p[0], p[1])
            if alpha > 0.0:
                next_T = T * (1.0 - alpha)
                if next_T < float(T_MIN):
                    break
                w = alpha * T
                acc_z = acc_z + w * s[6]
                acc_w = acc_w + w
                T = next_T
        if acc_w > 0.0:
            d = acc_z / acc_w
    out_depth[k] = d
    out_alpha[k] = 1.0 - T


def _make_composite_kernel(with_rgb: bool, with_depth: bool, with_id: bool = False):
    """The compositing kernel of one output set; over 60 lines, as the per-tile loop (shared-memory batch load,
    per-pixel front-to-back compositing, the block-uniform stop) must stay in one kernel body: every lane has to reach
    every tile operation, which a split into functions that return early would break."""

    @wp.kernel(enable_backward=False)
    def composite_tiles(
        tile_start: wp.array[wp.int32],  # [C*T]
        tile_end: wp.array[wp.int32],  # [C*T]
        values: wp.array[wp.int32],  # [>= capacity] sorted splat indices
        splats: wp.array[vec8],  # [C*N]
        colors: wp.array[wp.vec3],  # [C*N]
        width: int,
        height: int,
        tiles_x: int,
        tiles_per_cam: int,
        num_cameras: int,
        background: wp.vec3,
        out_rgb: wp.array3d[wp.vec3],  # [C, H, W]
        out_depth: wp.array3d[wp.float32],  # [C, H, W] metres
        out_alpha: wp.array3d[wp.float32],  # [C, H, W]
        out_id: wp.array3d[wp.int32],  # [C, H, W] Gaussian of the largest weight w (-1: none); with_id only
    ):
        blk, lane = wp.tid()
        bd = wp.block_dim()
        cam = blk // tiles_per_cam
        t = blk - cam * tiles_per_cam
        ty = t // tiles_x
        tx = t - ty * tiles_x
        start = tile_start[blk]
        end = tile_end[blk]
        num_batches = (end - start + BATCH - 1) // BATCH
        groups = (TILE_PIXELS + bd - 1) // bd  # 1 on CUDA (bd = 256); 256 on the CPU without blocks
        for grp in range(groups):
            p = grp * bd + lane
            px = tx * TILE_SIZE + p % TILE_SIZE
            py = ty * TILE_SIZE + p // TILE_SIZE
            inside = p < TILE_PIXELS and px < width and py < height
            fpx = float(px) + 0.5
            fpy = float(py) + 0.5
            T = float(1.0)
            acc_rgb = wp.vec3(0.0, 0.0, 0.0)
            acc_z = float(0.0)
            acc_w = float(0.0)
            best_w = float(0.0)
            best_id = int(-1)
            done = int(0)
            if not inside:
                done = 1
            for b in range(num_batches):
                # block-uniform exit: every lane reaches the tile ops of every iteration it runs
                if wp.tile_sum(wp.tile(done))[0] == bd:
                    break
                base = start + b * BATCH
                ids = wp.tile_load(values, shape=BATCH, offset=base, storage="shared")
                batch = wp.tile_load_indexed(splats, indices=ids, shape=(BATCH,), storage="shared")
                if wp.static(with_rgb):
                    batch_rgb = wp.tile_load_indexed(colors, indices=ids, shape=(BATCH,), storage="shared")
                n_here = wp.min(BATCH, end - base)
                if done == 0:
                    for j in range(n_here):
                        s = batch[j]
                        alpha = splat_alpha(s, fpx, fpy)
                        if alpha > 0.0:
                            next_T = T * (1.0 - alpha)
                            if next_T < float(T_MIN):
                                done = 1
                                break
                            w = alpha * T
                            if wp.static(with_rgb):
                                acc_rgb = acc_rgb + w * batch_rgb[j]
                            if wp.static(with_depth):
                                acc_z = acc_z + w * s[6]
                                acc_w = acc_w + w
                            if wp.static(with_id):
                                if w > best_w:  # strict: of equal weights the front-most wins
                                    best_w = w
                                    best_id = ids[j] // num_cameras
                            T = next_T
            if inside:
                out_alpha[cam, py, px] = 1.0 - T
                if wp.static(with_rgb):
                    out_rgb[cam, py, px] = acc_rgb + T * background
                if wp.static(with_depth):
                    d = float(0.0)
                    if acc_w > 0.0:
                        d = acc_z / acc_w
                    out_depth[cam, py, px] = d
                if wp.static(with_id):
                    out_id[cam, py, px] = best_id

    return composite_tiles


composite_tiles_rgb_depth = _make_composite_kernel(True, True)
composite_tiles_rgb = _make_composite_kernel(True, False)
composite_tiles_depth = _make_composite_kernel(False, True)
composite_tiles_depth_id = _make_composite_kernel(False, True, True)
"""Depth, alpha and the index of the Gaussian with the largest compositing weight ``w = alpha T`` per pixel (the
Gaussian that "owns" the pixel, -1 where none contributes): the keyframe maps of the anchored update."""
