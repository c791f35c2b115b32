"""NumPy reference twins of ``kernels/raster.py`` and ``kernels/sh.py``, written as plain loops in float64.

The conventions are those of the ``codgs_warp.kernels.raster`` docstring; this file restates them as
independently as possible (one Gaussian, one pixel at a time), so that a disagreement points at a bug in one of
the two.  Compositing is the per-pixel loop; :func:`render_reference` runs it over all pixels at once with numpy
masks (the same per-pixel recurrence, element-wise), :func:`composite_pixel_reference` is the scalar form.
"""

from __future__ import annotations

import math

import numpy as np

TILE = 16
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396]
SH_C3 = [
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
]


def sh_color_reference(sh: np.ndarray, d: np.ndarray) -> np.ndarray:
    """One Gaussian: ``sh`` [K,3], unit direction ``d`` [3] -> RGB [3] = max(0, sum basis_k sh_k + 0.5)."""
    K = sh.shape[0]
    x, y, z = (float(v) for v in d)
    c = SH_C0 * sh[0].astype(np.float64)
    if K >= 4:
        c = c - SH_C1 * y * sh[1] + SH_C1 * z * sh[2] - SH_C1 * x * sh[3]
    if K >= 9:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        c = (
            c
            + SH_C2[0] * xy * sh[4]
            + SH_C2[1] * yz * sh[5]
            + SH_C2[2] * (2 * zz - xx - yy) * sh[6]
            + SH_C2[3] * xz * sh[7]
            + SH_C2[4] * (xx - yy) * sh[8]
        )
    if K >= 16:
        c = (
            c
            + SH_C3[0] * y * (3 * xx - yy) * sh[9]
            + SH_C3[1] * xy * z * sh[10]
            + SH_C3[2] * y * (4 * zz - xx - yy) * sh[11]
            + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[12]
            + SH_C3[4] * x * (4 * zz - xx - yy) * sh[13]
            + SH_C3[5] * z * (xx - yy) * sh[14]
            + SH_C3[6] * x * (xx - 3 * yy) * sh[15]
        )
    return np.maximum(c + 0.5, 0.0)


def quat_to_rotation_reference(q) -> np.ndarray:
    """wxyz quaternion (any norm > 0) -> [3,3] rotation."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    w, x, y, z = q / n if n > 0 else (1.0, 0.0, 0.0, 0.0)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def project_reference(means, quats, log_scales, opacity_logits, sh, K, viewmat, width, height, near, with_color=True):
    """Project N Gaussians into one camera, one Gaussian at a time, with the full K (skew included): the mean is
    ``K @ [x/z, y/z, 1]`` and the EWA Jacobian ``K[:2, :2] @ d(x/z, y/z)/dp``.

    Returns a list of N dicts (None for a culled Gaussian) with u, v (px), conic (A, B, C), opacity, z (m),
    radius (px), rect (x0, x1, y0, y1) in tiles, and color [3] when ``with_color``.
    """
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    R = np.asarray(viewmat, np.float64)[:3, :3]
    t = np.asarray(viewmat, np.float64)[:3, 3]
    K = np.asarray(K, np.float64)
    A = K[:2, :2]  # [[fx, skew], [k10, fy]]: the full K projects
    fx, fy = K[0, 0], K[1, 1]
    centre = -R.T @ t
    out = []
    for n in range(len(means)):
        g = np.asarray(means[n], np.float64)
        p = R @ g + t
        z = p[2]
        if not z >= near:
            out.append(None)
            continue
        Rq = quat_to_rotation_reference(quats[n])
        S = np.diag(np.exp(np.asarray(log_scales[n], np.float64)))
        cov_c = R @ (Rq @ S @ S.T @ Rq.T) @ R.T
        lim_x = 1.3 * 0.5 * width / fx
        lim_y = 1.3 * 0.5 * height / fy
        tx = z * min(max(p[0] / z, -lim_x), lim_x)
        ty = z * min(max(p[1] / z, -lim_y), lim_y)
        J = A @ np.array([[1.0 / z, 0.0, -tx / (z * z)], [0.0, 1.0 / z, -ty / (z * z)]])
        cov2 = J @ cov_c @ J.T + 0.3 * np.eye(2)
        a, b, c = cov2[0, 0], cov2[0, 1], cov2[1, 1]
        det = a * c - b * b
        if not det > 0:
            out.append(None)
            continue
        u, v = K[:2] @ np.array([p[0] / z, p[1] / z, 1.0])
        lam = 0.5 * (a + c) + math.sqrt(max(0.25 * (a + c) ** 2 - det, 0.0))
        r = math.ceil(3.0 * math.sqrt(lam))
        x0 = min(max(math.floor((u - r) / TILE), 0), tiles_x)
        x1 = min(max(math.floor((u + r) / TILE) + 1, 0), tiles_x)
        y0 = min(max(math.floor((v - r) / TILE), 0), tiles_y)
        y1 = min(max(math.floor((v + r) / TILE) + 1, 0), tiles_y)
        if (x1 - x0) * (y1 - y0) <= 0:
            out.append(None)
            continue
        opacity = 1.0 / (1.0 + math.exp(-float(opacity_logits[n])))
        rec = dict(
            u=u,
            v=v,
            conic=(c / det, -b / det, a / det),
            opacity=opacity,
            z=z,
            radius=r,
            rect=(x0, x1, y0, y1),
            rect_tight=tight_rect_reference(u, v, r, a, c, opacity, tiles_x, tiles_y),
        )
        if with_color:
            d = g - centre
            rec["color"] = sh_color_reference(np.asarray(sh[n], np.float64), d / np.linalg.norm(d))
        out.append(rec)
    return out


def tight_rect_reference(u, v, r, cov_xx, cov_yy, opacity, tiles_x, tiles_y):
    """The tiles the kernels bin a splat to: the bounding box of its alpha >= 1/255 ellipse
    (sigma <= ln(255 o) + 0.01), clipped to the 3-sigma square ``r``; (0, 0, 0, 0) when 255 o <= 1.

    Compositing (below) uses the 3-sigma ``rect``; the two give the same pixels, which the render tests check."""
    L = math.log(255.0 * opacity) + 0.01
    if L <= 0.01:
        return (0, 0, 0, 0)
    ex, ey = min(r, math.sqrt(2 * L * cov_xx)), min(r, math.sqrt(2 * L * cov_yy))
    x0 = min(max(math.floor((u - ex) / TILE), 0), tiles_x)
    x1 = min(max(math.floor((u + ex) / TILE) + 1, 0), tiles_x)
    y0 = min(max(math.floor((v - ey) / TILE), 0), tiles_y)
    y1 = min(max(math.floor((v + ey) / TILE) + 1, 0), tiles_y)
    return (x0, x1, y0, y1)


def composite_pixel_reference(splats, i, j, background=(0.0, 0.0, 0.0)):
    """Scalar front-to-back compositing of pixel (row i, col j), sampled at its centre (j + 0.5, i + 0.5).

    ``splats``: the projected records of one camera (None entries skipped), composited in stable depth order.
    Returns (rgb [3], depth, alpha).
    """
    return composite_point_reference(splats, j + 0.5, i + 0.5, background)


def composite_point_reference(splats, px, py, background=(0.0, 0.0, 0.0)):
    """Scalar front-to-back compositing at the continuous image point (px, py) inside the image: the splats
    binned to the tile containing the point.  Returns (rgb [3], depth, alpha)."""
    order = sorted((k for k, s in enumerate(splats) if s is not None), key=lambda k: (splats[k]["z"], k))
    tx, ty = int(math.floor(px)) // TILE, int(math.floor(py)) // TILE
    T = 1.0
    rgb = np.zeros(3)
    wz = 0.0
    wsum = 0.0
    for k in order:
        s = splats[k]
        x0, x1, y0, y1 = s["rect"]
        if not (x0 <= tx < x1 and y0 <= ty < y1):
            continue
        A, B, C = s["conic"]
        dx, dy = s["u"] - px, s["v"] - py
        sigma = 0.5 * (A * dx * dx + C * dy * dy) + B * dx * dy
        if sigma < 0:
            continue
        alpha = min(0.99, s["opacity"] * math.exp(-sigma))
        if alpha < 1.0 / 255.0:
            continue
        if T * (1.0 - alpha) < 1e-4:
            break
        w = alpha * T
        if "color" in s:
            rgb += w * s["color"]
        wz += w * s["z"]
        wsum += w
        T *= 1.0 - alpha
    return rgb + T * np.asarray(background, np.float64), (wz / wsum if wsum > 0 else 0.0), 1.0 - T


def render_reference(
    means,
    quats,
    log_scales,
    opacity_logits,
    sh,
    Ks,
    viewmats,
    width,
    height,
    *,
    near=0.01,
    background=(0.0, 0.0, 0.0),
    return_id=False,
):
    """All cameras, all pixels: rgb [C,H,W,3], depth [C,H,W], alpha [C,H,W] (float64); with ``return_id`` also
    ids [C,H,W] int (the Gaussian of the largest compositing weight w, the first in depth order among equal ones;
    -1 where none contributes) and that weight [C,H,W].

    The loop of :func:`composite_pixel_reference`, run for every pixel at once (numpy masks per pixel).
    """
    C = len(Ks)
    rgb = np.zeros((C, height, width, 3))
    depth = np.zeros((C, height, width))
    alpha_out = np.zeros((C, height, width))
    ids = np.full((C, height, width), -1, np.int64)
    best = np.zeros((C, height, width))
    ii, jj = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    px, py = jj + 0.5, ii + 0.5
    tx, ty = jj // TILE, ii // TILE
    for c in range(C):
        splats = project_reference(
            means, quats, log_scales, opacity_logits, sh, Ks[c], viewmats[c], width, height, near
        )
        order = sorted((k for k, s in enumerate(splats) if s is not None), key=lambda k: (splats[k]["z"], k))
        T = np.ones((height, width))
        acc = np.zeros((height, width, 3))
        wz = np.zeros((height, width))
        ws = np.zeros((height, width))
        done = np.zeros((height, width), bool)
        for k in order:
            s = splats[k]
            x0, x1, y0, y1 = s["rect"]
            A, B, Cc = s["conic"]
            dx, dy = s["u"] - px, s["v"] - py
            sigma = 0.5 * (A * dx * dx + Cc * dy * dy) + B * dx * dy
            alpha = np.minimum(0.99, s["opacity"] * np.exp(-np.maximum(sigma, 0.0)))
            live = (~done) & (tx >= x0) & (tx < x1) & (ty >= y0) & (ty < y1) & (sigma >= 0) & (alpha >= 1.0 / 255.0)
            next_T = T * (1.0 - alpha)
            stop = live & (next_T < 1e-4)
            done |= stop
            live &= ~stop
            w = np.where(live, alpha * T, 0.0)
            take = w > best[c]
            best[c] = np.where(take, w, best[c])
            ids[c] = np.where(take, k, ids[c])
            acc += w[..., None] * s["color"]
            wz += w * s["z"]
            ws += w
            T = np.where(live, next_T, T)
        rgb[c] = acc + T[..., None] * np.asarray(background, np.float64)
        depth[c] = np.where(ws > 0, wz / np.where(ws > 0, ws, 1.0), 0.0)
        alpha_out[c] = 1.0 - T
    if return_id:
        return rgb, depth, alpha_out, ids, best
    return rgb, depth, alpha_out
