"""Real spherical-harmonics colour up to degree 3 (INRIA 3DGS / gsplat basis constants and signs).

Colour of a Gaussian seen along the unit direction ``d = normalize(mean - camera_centre)``::

    rgb = max(0, sum_k basis_k(d) * sh_k + 0.5)

with ``sh`` the [N, K] array of ``wp.vec3`` coefficients, ``K = (deg+1)^2``.
"""

from __future__ import annotations

import warp as wp

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2_0 = 1.0925484305920792
SH_C2_1 = -1.0925484305920792
SH_C2_2 = 0.31539156525252005
SH_C2_3 = -1.0925484305920792
SH_C2_4 = 0.5462742152960396
SH_C3_0 = -0.5900435899266435
SH_C3_1 = 2.890611442640554
SH_C3_2 = -0.4570457994644658
SH_C3_3 = 0.3731763325901154
SH_C3_4 = -0.4570457994644658
SH_C3_5 = 1.445305721320277
SH_C3_6 = -0.5900435899266435


@wp.func
def eval_sh_color(sh: wp.array2d[wp.vec3], n: int, num_coeffs: int, d: wp.vec3) -> wp.vec3:
    """RGB of Gaussian ``n`` along the unit direction ``d`` (world frame); uses the first ``num_coeffs``
    coefficients (1, 4, 9 or 16 -> degree 0..3); clamped at 0, not above."""
    c = float(SH_C0) * sh[n, 0]
    if num_coeffs >= 4:
        x = d[0]
        y = d[1]
        z = d[2]
        c = c - float(SH_C1) * y * sh[n, 1] + float(SH_C1) * z * sh[n, 2] - float(SH_C1) * x * sh[n, 3]
        if num_coeffs >= 9:
            xx = x * x
            yy = y * y
            zz = z * z
            xy = x * y
            yz = y * z
            xz = x * z
            c = (
                c
                + float(SH_C2_0) * xy * sh[n, 4]
                + float(SH_C2_1) * yz * sh[n, 5]
                + float(SH_C2_2) * (2.0 * zz - xx - yy) * sh[n, 6]
                + float(SH_C2_3) * xz * sh[n, 7]
                + float(SH_C2_4) * (xx - yy) * sh[n, 8]
            )
            if num_coeffs >= 16:
                c = (
                    c
                    + float(SH_C3_0) * y * (3.0 * xx - yy) * sh[n, 9]
                    + float(SH_C3_1) * xy * z * sh[n, 10]
                    + float(SH_C3_2) * y * (4.0 * zz - xx - yy) * sh[n, 11]
                    + float(SH_C3_3) * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[n, 12]
                    + float(SH_C3_4) * x * (4.0 * zz - xx - yy) * sh[n, 13]
                    + float(SH_C3_5) * z * (xx - yy) * sh[n, 14]
                    + float(SH_C3_6) * x * (xx - 3.0 * yy) * sh[n, 15]
                )
    c = c + wp.vec3(0.5, 0.5, 0.5)
    return wp.vec3(wp.max(c[0], 0.0), wp.max(c[1], 0.0), wp.max(c[2], 0.0))


@wp.kernel(enable_backward=False)
def evaluate_sh_colors(
    sh: wp.array2d[wp.vec3],  # [N, K] SH coefficients
    dirs: wp.array[wp.vec3],  # [N] view directions (normalised here)
    colors: wp.array[wp.vec3],  # [N] out: RGB, >= 0
):
    """Per-Gaussian SH colour for one direction each (a standalone entry point of :func:`eval_sh_color`)."""
    n = wp.tid()
    d = dirs[n]
    ln = wp.length(d)
    if ln > 0.0:
        d = d / ln
    colors[n] = eval_sh_color(sh, n, sh.shape[1], d)
