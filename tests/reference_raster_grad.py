"""NumPy twin of ``kernels/raster_grad.py``: the backward pass of the rasterizer, as plain loops in float64.

Forward splats come from ``reference_raster.project_reference`` (one camera, one Gaussian at a time); compositing
walks each pixel's splats in stable depth order (those whose 3-sigma tile rectangle holds the pixel's tile), then
back to front for the gradients, one pixel at a time; the projection's chain rule is written per splat. The
finite-difference tests (tests/test_raster_grad.py) check both this twin and the kernels against the forward.
"""

from __future__ import annotations

import math

import numpy as np
from reference_raster import SH_C0, SH_C1, SH_C2, SH_C3, TILE, project_reference, quat_to_rotation_reference


def sh_basis_reference(d) -> np.ndarray:
    """[16] real SH basis values at the unit direction ``d`` (signs of kernels/sh.py)."""
    x, y, z = (float(v) for v in d)
    xx, yy, zz = x * x, y * y, z * z
    return np.array(
        [
            SH_C0,
            -SH_C1 * y,
            SH_C1 * z,
            -SH_C1 * x,
            SH_C2[0] * x * y,
            SH_C2[1] * y * z,
            SH_C2[2] * (2 * zz - xx - yy),
            SH_C2[3] * x * z,
            SH_C2[4] * (xx - yy),
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    )


def sh_basis_jacobian_reference(d) -> np.ndarray:
    """[16, 3] d basis / d d, by central differences of :func:`sh_basis_reference` (a cubic: exact to rounding)."""
    d = np.asarray(d, np.float64)
    J = np.zeros((16, 3))
    h = 1e-5
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        J[:, a] = (sh_basis_reference(d + e) - sh_basis_reference(d - e)) / (2 * h)
    return J


def _alpha(s, px, py):
    """(alpha, exp(-sigma), clamped, dx, dy) of splat record ``s`` at (px, py); alpha 0 where skipped."""
    A, B, C = s["conic"]
    dx, dy = s["u"] - px, s["v"] - py
    sigma = 0.5 * (A * dx * dx + C * dy * dy) + B * dx * dy
    if sigma < 0 or sigma > 5.5413 + 1e-3:
        return 0.0, 0.0, False, dx, dy
    G = math.exp(-sigma)
    a = s["opacity"] * G
    clamped = a > 0.99
    a = min(a, 0.99)
    if a < 1.0 / 255.0:
        return 0.0, 0.0, False, dx, dy
    return a, G, clamped, dx, dy


def composite_backward_reference(splats, width, height, grad_rgb, grad_alpha, grad_depth, background=(0.0, 0.0, 0.0)):
    """One camera: per-splat gradients dL/d(u, v), d(A, B, C), d opacity, d depth, d colour (dicts of [N] arrays)
    from the per-pixel ``grad_rgb`` [H,W,3], ``grad_alpha`` [H,W], ``grad_depth`` [H,W]."""
    N = len(splats)
    out = {
        "xy": np.zeros((N, 2)),
        "conic": np.zeros((N, 3)),
        "opacity": np.zeros(N),
        "depth": np.zeros(N),
        "color": np.zeros((N, 3)),
    }
    order = sorted((k for k, s in enumerate(splats) if s is not None), key=lambda k: (splats[k]["z"], k))
    bg = np.asarray(background, np.float64)
    for i in range(height):
        for j in range(width):
            px, py = j + 0.5, i + 0.5
            tx, ty = j // TILE, i // TILE
            # forward: the contributors, in order
            T = 1.0
            used = []
            for k in order:
                s = splats[k]
                x0, x1, y0, y1 = s["rect"]
                if not (x0 <= tx < x1 and y0 <= ty < y1):
                    continue
                a, G, clamped, dx, dy = _alpha(s, px, py)
                if a == 0.0:
                    continue
                if T * (1 - a) < 1e-4:
                    break
                used.append((k, a, G, clamped, dx, dy, T))
                T *= 1 - a
            T_final = T
            Wsum = 1.0 - T_final
            D = sum(a * t * splats[k]["z"] for k, a, _, _, _, _, t in used) / Wsum if Wsum > 0 else 0.0
            gC, gA, gD = grad_rgb[i, j], grad_alpha[i, j], grad_depth[i, j]
            rest_rgb = T_final * bg
            rest_z = rest_w = 0.0
            for k, a, G, clamped, dx, dy, Ti in reversed(used):
                s = splats[k]
                w = a * Ti
                c = s["color"]
                out["color"][k] += w * gC
                dalpha = float(np.dot(gC, Ti * c - rest_rgb / (1 - a))) + gA * T_final / (1 - a)
                if Wsum > 0:
                    dalpha += gD * ((Ti * s["z"] - rest_z / (1 - a)) - D * (Ti - rest_w / (1 - a))) / Wsum
                    out["depth"][k] += gD * w / Wsum
                rest_rgb = rest_rgb + w * c
                rest_z += w * s["z"]
                rest_w += w
                if not clamped:
                    A, B, C = s["conic"]
                    out["opacity"][k] += dalpha * G
                    dsig = -dalpha * a
                    out["xy"][k] += dsig * np.array([A * dx + B * dy, C * dy + B * dx])
                    out["conic"][k] += dsig * np.array([0.5 * dx * dx, dx * dy, 0.5 * dy * dy])
    return out


def project_backward_reference(
    means, quats, log_scales, opacity_logits, sh, K, viewmat, width, height, near, splat_grads
):
    """One camera: per-Gaussian gradients (means [N,3], quats [N,4], log_scales [N,3], opacity_logits [N], sh [N,K,3])
    from the per-splat ones of :func:`composite_backward_reference`."""
    N = len(means)
    Kc = sh.shape[1]
    out = {
        "means": np.zeros((N, 3)),
        "quats": np.zeros((N, 4)),
        "log_scales": np.zeros((N, 3)),
        "opacity_logits": np.zeros(N),
        "sh": np.zeros((N, Kc, 3)),
    }
    R = np.asarray(viewmat, np.float64)[:3, :3]
    t = np.asarray(viewmat, np.float64)[:3, 3]
    K = np.asarray(K, np.float64)
    fx, fy, sk, k10 = K[0, 0], K[1, 1], K[0, 1], K[1, 0]
    centre = -R.T @ t
    lim_x, lim_y = 1.3 * 0.5 * width / fx, 1.3 * 0.5 * height / fy
    for n in range(N):
        g = np.asarray(means[n], np.float64)
        p = R @ g + t
        z = p[2]
        if z < near:
            continue
        q = np.asarray(quats[n], np.float64)
        Rq = quat_to_rotation_reference(q)
        s = np.exp(np.asarray(log_scales[n], np.float64))
        M = Rq @ np.diag(s)
        cov = R @ M @ M.T @ R.T
        rx, ry = p[0] / z, p[1] / z
        tx, ty = min(max(rx, -lim_x), lim_x), min(max(ry, -lim_y), lim_y)
        J = np.array([[fx / z, sk / z, -(fx * tx + sk * ty) / z], [k10 / z, fy / z, -(k10 * tx + fy * ty) / z]])
        cov2 = J @ cov @ J.T + 0.3 * np.eye(2)
        a, b, c = cov2[0, 0], cov2[0, 1], cov2[1, 1]
        det = a * c - b * b
        if det <= 0:
            continue
        o = 1 / (1 + math.exp(-float(opacity_logits[n])))
        out["opacity_logits"][n] += splat_grads["opacity"][n] * o * (1 - o)
        # colour
        v = g - centre
        d = v / np.linalg.norm(v)
        basis = sh_basis_reference(d)[:Kc]
        raw = basis @ np.asarray(sh[n], np.float64) + 0.5
        gc = np.where(raw > 0, splat_grads["color"][n], 0.0)
        out["sh"][n] += basis[:, None] * gc[None, :]
        gdir = sh_basis_jacobian_reference(d)[:Kc].T @ (np.asarray(sh[n], np.float64) @ gc)
        dmean = (gdir - d * (d @ gdir)) / np.linalg.norm(v)
        # conic -> (a, b, c) by the derivative of the 2x2 inverse: d(S^-1) = -S^-1 dS S^-1
        Q = np.linalg.inv(cov2)
        gA, gB, gC = splat_grads["conic"][n]
        Gq = np.array([[gA, 0.5 * gB], [0.5 * gB, gC]])
        dcov2 = -Q @ Gq @ Q  # symmetric gradient w.r.t. the symmetric matrix
        # cov2 = J cov J^T: with a symmetric dcov2, dJ = 2 dcov2 J cov, dcov = J^T dcov2 J
        dJ = 2 * dcov2 @ J @ cov
        dcov = J.T @ dcov2 @ J
        dp = np.array([0.0, 0.0, splat_grads["depth"][n]])
        # J = A Jn / z -entries: all scale as 1/z at fixed tangents
        dp[2] -= np.sum(dJ * J) / z
        dtx = -(dJ[0, 2] * fx + dJ[1, 2] * k10) / z
        dty = -(dJ[0, 2] * sk + dJ[1, 2] * fy) / z
        if -lim_x < rx < lim_x:
            dp[0] += dtx / z
            dp[2] -= dtx * rx / z
        if -lim_y < ry < lim_y:
            dp[1] += dty / z
            dp[2] -= dty * ry / z
        gu, gv = splat_grads["xy"][n]
        dp[0] += (gu * fx + gv * k10) / z
        dp[1] += (gu * sk + gv * fy) / z
        dp[2] -= (gu * (fx * p[0] + sk * p[1]) + gv * (k10 * p[0] + fy * p[1])) / z**2
        out["means"][n] += R.T @ dp + dmean
        dW = R.T @ dcov @ R
        dM = (dW + dW.T) @ M
        out["log_scales"][n] += np.sum(dM * Rq, axis=0) * s
        dRq = dM @ np.diag(s)
        # rotation of the normalised quaternion, differentiated numerically per component (a quadratic: exact to
        # rounding)
        qn = np.linalg.norm(q)
        qh = q / qn
        gqh = np.zeros(4)
        for e in range(4):
            dq = np.zeros(4)
            dq[e] = 1e-6
            gqh[e] = np.sum(dRq * (_rot_unnormalised(qh + dq) - _rot_unnormalised(qh - dq)) / 2e-6)
        out["quats"][n] += (gqh - qh * (qh @ gqh)) / qn
    return out


def _rot_unnormalised(q) -> np.ndarray:
    """The rotation formula of a wxyz quaternion without normalising (its polynomial)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def render_backward_reference(
    means,
    quats,
    log_scales,
    opacity_logits,
    sh,
    Ks,
    viewmats,
    width,
    height,
    grad_rgb,
    grad_alpha,
    grad_depth,
    *,
    near=0.01,
    background=(0.0, 0.0, 0.0),
):
    """All cameras: per-Gaussian gradients (dict as :func:`project_backward_reference`, summed over cameras) of
    ``L = sum grad_rgb * rgb + sum grad_alpha * alpha + sum grad_depth * depth`` ([C,H,W(,3)] each)."""
    total = None
    for c in range(len(Ks)):
        splats = project_reference(
            means, quats, log_scales, opacity_logits, sh, Ks[c], viewmats[c], width, height, near
        )
        sg = composite_backward_reference(splats, width, height, grad_rgb[c], grad_alpha[c], grad_depth[c], background)
        g = project_backward_reference(
            means, quats, log_scales, opacity_logits, sh, Ks[c], viewmats[c], width, height, near, sg
        )
        total = g if total is None else {k: total[k] + g[k] for k in total}
    return total
