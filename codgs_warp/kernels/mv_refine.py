"""Motion-vector refinement on the decoded pictures (beyond the paper): the codec's block vectors re-estimated per
4x4 tile against frames t and t-1 of the same camera, before the anchored update chains its origin maps.

Why: an H.264 block carries one vector for up to 16x16 pixels, chosen for the rate it costs as much as for the motion
it predicts. Over an object's edge the block takes one side's motion for both, and across a part that turns or
deforms the vector is right at one point only. The loss ladder (benchmarks/loss_ladder.py, rungs 2d_true_fine and
codec) measures that granularity as the largest loss between the exact motion of the visible surface and the codec
fit; the decoded pictures of both frames are at hand, so each tile asks them:

1. **Selection.** Among its own block's vector and those of the blocks around it (the painted field at offsets of
   0, +-4 and +-8 pixels on each axis), the tile takes the one with the lowest mean absolute luminance difference
   (SAD) over a ``select_window`` square centred on it, frame t against frame t-1 at ``u + mv``; another vector must
   beat its own by ``SELECT_MARGIN`` (relative) plus ``SELECT_FLOOR`` (absolute), the decoded pictures' noise.
2. **Lucas-Kanade.** ``iterations`` Gauss-Newton steps on the translation over a ``window`` square (frame t-1's
   luminance and its central-difference gradient read bilinearly at ``u + mv``), each skipped where the window's 2x2
   normal matrix is ill-conditioned (smallest eigenvalue below ``MIN_EIGEN`` per pixel). The result is kept where it
   lowers the window's SAD and stays within ``MAX_STEP_PX`` of the selected vector, else the selected vector stays.

Static content stays exact: a tile whose selected vector is exactly zero (the codec's skip blocks) takes no steps, so
the anchored update's "home" samples (kernels/anchor.py, HOME_PX) keep their meaning. Pixels that no block covers
(intra blocks) are copied through.

Coordinates: pixels are continuous (pixel (row i, col j) has centre (j + 0.5, i + 0.5)); vectors are ``src - dst``
in pixels (frame t to frame t-1); luminance in [0, 1] (Rec. 601 of the decoded RGB).
"""

from __future__ import annotations

import warp as wp

from .photo import rgb_luminance

SELECT_WINDOW = 8
"""Side of the selection's SAD window, pixels (two tiles: a tile's own 16 pixels are too few against the codec's
noise, a macroblock's 256 would blur the edge the selection is for)."""
TILE = 4
"""Tile side, pixels: H.264 partitions are multiples of 4 on a 4-pixel grid, so a tile never straddles two blocks."""
SELECT_MARGIN = wp.constant(0.05)
"""A neighbour's vector replaces the tile's own only where its SAD is below (1 - this) times the own vector's..."""
SELECT_FLOOR = wp.constant(1.0 / 255.0)
"""...minus this much luminance (one grey level): the decoded pictures' noise."""
MAX_STEP_PX = wp.constant(2.0)
"""The Lucas-Kanade steps may move the selected vector by at most this many pixels (beyond it, their basin is lost)."""
MIN_EIGEN = wp.constant(1.0e-3 / 64.0)
"""Smallest eigenvalue of the 2x2 normal matrix per window pixel (luminance^2 / pixel^2) for a step to be taken."""
DAMPING = wp.constant(1.0e-4)
"""Added to the normal matrix's diagonal (luminance^2 / pixel^2)."""


@wp.kernel
def picture_luminance(
    img: wp.array4d(dtype=wp.uint8),  # [C, H, W, 3] decoded picture, RGB
    lum: wp.array3d(dtype=wp.float32),  # [C, H, W] out: Rec. 601 luminance, [0, 1]
):
    c, y, x = wp.tid()
    lum[c, y, x] = rgb_luminance(img, c, y, x)


@wp.func
def lum_at(lum: wp.array3d(dtype=wp.float32), c: int, x: float, y: float) -> float:
    """Bilinear luminance of camera ``c`` at the continuous pixel (x, y), edges clamped."""
    H = lum.shape[1]
    W = lum.shape[2]
    fx = wp.clamp(x - 0.5, 0.0, float(W) - 1.001)
    fy = wp.clamp(y - 0.5, 0.0, float(H) - 1.001)
    x0 = int(wp.floor(fx))
    y0 = int(wp.floor(fy))
    ax = fx - float(x0)
    ay = fy - float(y0)
    top = lum[c, y0, x0] * (1.0 - ax) + lum[c, y0, x0 + 1] * ax
    bot = lum[c, y0 + 1, x0] * (1.0 - ax) + lum[c, y0 + 1, x0 + 1] * ax
    return top * (1.0 - ay) + bot * ay


@wp.func
def window_point(cx: float, cy: float, window: int, k: int) -> wp.vec2:
    """Pixel centre ``k`` (row by row) of the ``window`` square centred at the continuous pixel (cx, cy)."""
    half = 0.5 * float(window)
    return wp.vec2(cx - half + float(k % window) + 0.5, cy - half + float(k // window) + 0.5)


@wp.func
def inside_image(p: wp.vec2, W: int, H: int) -> bool:
    """Whether the continuous pixel ``p`` lies strictly inside a W x H image."""
    return p[0] > 0.0 and p[1] > 0.0 and p[0] < float(W) and p[1] < float(H)


@wp.func
def window_sad(
    cur: wp.array3d(dtype=wp.float32),
    prev: wp.array3d(dtype=wp.float32),
    c: int,
    cx: float,
    cy: float,
    window: int,
    v: wp.vec2,
) -> float:
    """Mean |cur(u) - prev(u + v)| over the pixel centres u of the ``window`` square centred at (cx, cy) that lie in
    the image (a large value where none does)."""
    H = cur.shape[1]
    W = cur.shape[2]
    acc = float(0.0)
    n = int(0)
    for k in range(window * window):
        p = window_point(cx, cy, window, k)
        if inside_image(p, W, H):
            acc += wp.abs(lum_at(cur, c, p[0], p[1]) - lum_at(prev, c, p[0] + v[0], p[1] + v[1]))
            n += 1
    if n == 0:
        return 1.0e9
    return acc / float(n)


@wp.func
def lucas_kanade_step(
    cur: wp.array3d(dtype=wp.float32),
    prev: wp.array3d(dtype=wp.float32),
    c: int,
    cx: float,
    cy: float,
    window: int,
    v: wp.vec2,
) -> wp.vec2:
    """One Gauss-Newton step of the translation ``v`` (frame t -> t-1) on the ``window`` square: the increment, zero
    where the normal matrix's smallest eigenvalue is below ``MIN_EIGEN`` per pixel. Sums in float64."""
    H = cur.shape[1]
    W = cur.shape[2]
    a = wp.float64(0.0)
    b = wp.float64(0.0)
    d = wp.float64(0.0)
    ex = wp.float64(0.0)
    ey = wp.float64(0.0)
    for k in range(window * window):
        p = window_point(cx, cy, window, k)
        if inside_image(p, W, H):
            sx = p[0] + v[0]
            sy = p[1] + v[1]
            r = wp.float64(lum_at(prev, c, sx, sy) - lum_at(cur, c, p[0], p[1]))
            gx = wp.float64(0.5 * (lum_at(prev, c, sx + 1.0, sy) - lum_at(prev, c, sx - 1.0, sy)))
            gy = wp.float64(0.5 * (lum_at(prev, c, sx, sy + 1.0) - lum_at(prev, c, sx, sy - 1.0)))
            a += gx * gx
            b += gx * gy
            d += gy * gy
            ex += gx * r
            ey += gy * r
    a += wp.float64(DAMPING)
    d += wp.float64(DAMPING)
    tr = wp.float64(0.5) * (a + d)
    lam = tr - wp.sqrt(wp.float64(0.25) * (a - d) * (a - d) + b * b)
    out = wp.vec2(0.0, 0.0)
    if lam > wp.float64(MIN_EIGEN) * wp.float64(window * window):
        det = a * d - b * b
        out = wp.vec2(float(-(d * ex - b * ey) / det), float(-(a * ey - b * ex) / det))
    return out


@wp.kernel
def refine_tile_motion(
    pixel_mv: wp.array3d(dtype=wp.vec2),  # [C, H, W] painted block vectors (src - dst), pixels
    covered: wp.array3d(dtype=wp.int32),  # [C, H, W] 1 where a block covers the pixel
    cur: wp.array3d(dtype=wp.float32),  # [C, H, W] frame t luminance, [0, 1]
    prev: wp.array3d(dtype=wp.float32),  # [C, H, W] frame t-1 luminance, [0, 1]
    camera_ok: wp.array(dtype=wp.int32),  # [C] 1 where both pictures of the camera are present
    iterations: int,  # Lucas-Kanade steps (0: selection only)
    select_window: int,  # side of the selection's SAD window, pixels
    window: int,  # side of the Lucas-Kanade window, pixels
    refined: wp.array3d(dtype=wp.vec2),  # [C, H, W] out: the refined field (pixel_mv where nothing changes)
):
    """One thread per 4x4 tile of every camera: selection, then Lucas-Kanade (module docstring); writes the tile's
    pixels of ``refined``."""
    c, ty, tx = wp.tid()
    H = pixel_mv.shape[1]
    W = pixel_mv.shape[2]
    x0 = tx * TILE
    y0 = ty * TILE
    v = pixel_mv[c, y0, x0]
    if covered[c, y0, x0] != 0 and camera_ok[c] != 0:
        cx = float(x0) + 0.5 * float(TILE)
        cy = float(y0) + 0.5 * float(TILE)
        own_v = v
        bar = float(0.0)
        have_own = int(0)  # the own vector's SAD is computed only once a candidate differs from it
        for j in range(5):
            for i in range(5):
                px = x0 + (i - 2) * TILE
                py = y0 + (j - 2) * TILE
                if px >= 0 and py >= 0 and px < W and py < H and (i != 2 or j != 2):
                    if covered[c, py, px] != 0:
                        cand = pixel_mv[c, py, px]
                        # a repeat of the own or the best vector cannot win (its cost is not below the bar): skipped
                        if (cand[0] != own_v[0] or cand[1] != own_v[1]) and (cand[0] != v[0] or cand[1] != v[1]):
                            if have_own == 0:
                                own = window_sad(cur, prev, c, cx, cy, select_window, own_v)
                                bar = own * (1.0 - SELECT_MARGIN) - SELECT_FLOOR
                                have_own = 1
                            cost = window_sad(cur, prev, c, cx, cy, select_window, cand)
                            if cost < bar:
                                bar = cost
                                v = cand
        if iterations > 0 and (v[0] != 0.0 or v[1] != 0.0):
            w = v
            for _k in range(iterations):
                w = w + lucas_kanade_step(cur, prev, c, cx, cy, window, w)
            if wp.length(w - v) <= MAX_STEP_PX:
                if window_sad(cur, prev, c, cx, cy, window, w) < window_sad(cur, prev, c, cx, cy, window, v):
                    v = w
    for yy in range(TILE):
        for xx in range(TILE):
            x = x0 + xx
            y = y0 + yy
            if x < W and y < H:
                if covered[c, y, x] != 0:
                    refined[c, y, x] = v
                else:
                    refined[c, y, x] = pixel_mv[c, y, x]
