"""The differentiable rasterizer: forward values and backward pass of the tile rasterizer, in float32 or float64.

The forward conventions are those of :mod:`codgs_warp.kernels.raster` (EWA projection with the full K, 0.3 px^2
low-pass, alpha ``min(0.99, o exp(-sigma))`` skipped below 1/255, front-to-back compositing that stops without the
Gaussian when ``T (1 - alpha) < 1e-4``); the per-tile sorted lists come from that module's binning (the same
``tile_start`` / ``tile_end`` / ``values`` a render uses), so that the backward pass differentiates exactly the
compositing order of the forward one. The NumPy twin is ``tests/reference_raster_grad.py``.

Each kernel is built by :func:`make_raster_grad_kernels` for one scalar type (closures of one Warp module; a new
precision adds its variants to it): float32 to fit (:data:`F32`), float64 for the
finite-difference checks of the tests (every literal is cast to the scalar type, as Warp does not mix the two).

Stages (one launcher each in ``codgs_warp.differentiable``):

* ``project_values`` (one thread per camera x Gaussian, splat index ``n * C + cam``): the splat's image mean
  (u, v) px, conic (A, B, C) px^-2, opacity, depth z (m) and SH colour; zeros where the splat is culled.
* ``composite_forward`` (one thread per pixel of every camera): colour, alpha, expected depth, and what the
  backward pass needs: the final transmittance and the end of the list the pixel read (one past its last
  contributor).
* ``composite_backward`` (one thread per pixel): walks its list back to front from that end, recovering each
  ``T_i`` by division (alpha <= 0.99), and adds ``dL/d(u, v, conic, opacity, depth, colour)`` of every splat it
  crosses (atomics: many pixels touch one splat).
* ``project_backward`` (one thread per splat): the chain rule through the projection to the Gaussian's mean,
  log-scales, raw (unnormalised) quaternion, opacity logit and SH coefficients (atomics: C splats per Gaussian),
  including the view-direction term of the SH colour and the clamp of the EWA Jacobian's tangent.

The depth gradient is that of the expected depth ``D = sum w z / sum w`` (``sum w = 1 - T``).  Discontinuities
(the alpha threshold and the 0.99 clamp, the transmittance stop, the colour clamp at 0, tile edges) have
gradient 0 on their flat side, as in 3DGS.
"""

from types import SimpleNamespace

import warp as wp

from .raster import ALPHA_MAX, ALPHA_MIN, FOV_CLAMP, LOWPASS, SIGMA_MAX, T_MIN, TILE_SIZE
from .sh import (
    SH_C0,
    SH_C1,
    SH_C2_0,
    SH_C2_1,
    SH_C2_2,
    SH_C2_3,
    SH_C2_4,
    SH_C3_0,
    SH_C3_1,
    SH_C3_2,
    SH_C3_3,
    SH_C3_4,
    SH_C3_5,
    SH_C3_6,
)

_CACHE: dict = {}


def make_raster_grad_kernels(scalar) -> SimpleNamespace:
    """The kernels and functions of this module for ``scalar`` (``wp.float32`` or ``wp.float64``), built once each.

    Returns a namespace with the types ``vec2``, ``vec3``, ``vec4``, ``mat33`` of that scalar, the functions
    ``quat_rotation``, ``sh_basis``, ``splat_alpha`` and the kernels ``project_values``, ``composite_forward``,
    ``composite_backward``, ``project_backward``, ``accumulate_screen_grads``.
    """
    key = wp.types.type_repr(scalar)
    if key in _CACHE:
        return _CACHE[key]
    ns = _build(scalar)
    _CACHE[key] = ns
    return ns


def _build(S):  # noqa: C901 (one factory: every kernel of one precision)
    """Every kernel and function of scalar type ``S``; one closure, over 100 lines, as Warp needs each precision's
    kernels and their ``@wp.func`` steps defined in a closure of their own."""
    if S is wp.float32:
        vec2, vec3, vec4, mat33, mat44 = wp.vec2, wp.vec3, wp.vec4, wp.mat33, wp.mat44
    else:
        vec2, vec3, vec4, mat33, mat44 = wp.vec2d, wp.vec3d, wp.vec4d, wp.mat33d, wp.mat44d
    vec16 = wp.types.vector(16, S)

    @wp.func
    def quat_rotation(q: vec4) -> mat33:
        """Rotation of the wxyz quaternion ``q`` normalised (zero: identity)."""
        n = wp.length(q)
        w = S(1.0)
        x = S(0.0)
        y = S(0.0)
        z = S(0.0)
        if n > S(0.0):
            w = q[0] / n
            x = q[1] / n
            y = q[2] / n
            z = q[3] / n
        one = S(1.0)
        two = S(2.0)
        return mat33(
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
    def sh_basis(d: vec3) -> vec16:
        """The 16 real SH basis values (degree <= 3, the signs of ``kernels/sh.py``) at the unit direction ``d``."""
        x = d[0]
        y = d[1]
        z = d[2]
        xx = x * x
        yy = y * y
        zz = z * z
        b = vec16()
        b[0] = S(SH_C0)
        b[1] = -S(SH_C1) * y
        b[2] = S(SH_C1) * z
        b[3] = -S(SH_C1) * x
        b[4] = S(SH_C2_0) * x * y
        b[5] = S(SH_C2_1) * y * z
        b[6] = S(SH_C2_2) * (S(2.0) * zz - xx - yy)
        b[7] = S(SH_C2_3) * x * z
        b[8] = S(SH_C2_4) * (xx - yy)
        b[9] = S(SH_C3_0) * y * (S(3.0) * xx - yy)
        b[10] = S(SH_C3_1) * x * y * z
        b[11] = S(SH_C3_2) * y * (S(4.0) * zz - xx - yy)
        b[12] = S(SH_C3_3) * z * (S(2.0) * zz - S(3.0) * xx - S(3.0) * yy)
        b[13] = S(SH_C3_4) * x * (S(4.0) * zz - xx - yy)
        b[14] = S(SH_C3_5) * z * (xx - yy)
        b[15] = S(SH_C3_6) * x * (xx - S(3.0) * yy)
        return b

    @wp.func
    def sh_basis_grad(k: int, d: vec3) -> vec3:
        """d basis_k / d d (the gradient of the polynomial, not projected onto the sphere)."""
        x = d[0]
        y = d[1]
        z = d[2]
        xx = x * x
        yy = y * y
        zz = z * z
        g = vec3(S(0.0), S(0.0), S(0.0))
        if k == 1:
            g = vec3(S(0.0), -S(SH_C1), S(0.0))
        elif k == 2:
            g = vec3(S(0.0), S(0.0), S(SH_C1))
        elif k == 3:
            g = vec3(-S(SH_C1), S(0.0), S(0.0))
        elif k == 4:
            g = S(SH_C2_0) * vec3(y, x, S(0.0))
        elif k == 5:
            g = S(SH_C2_1) * vec3(S(0.0), z, y)
        elif k == 6:
            g = S(SH_C2_2) * vec3(-S(2.0) * x, -S(2.0) * y, S(4.0) * z)
        elif k == 7:
            g = S(SH_C2_3) * vec3(z, S(0.0), x)
        elif k == 8:
            g = S(SH_C2_4) * vec3(S(2.0) * x, -S(2.0) * y, S(0.0))
        elif k == 9:
            g = S(SH_C3_0) * vec3(S(6.0) * x * y, S(3.0) * xx - S(3.0) * yy, S(0.0))
        elif k == 10:
            g = S(SH_C3_1) * vec3(y * z, x * z, x * y)
        elif k == 11:
            g = S(SH_C3_2) * vec3(-S(2.0) * x * y, S(4.0) * zz - xx - S(3.0) * yy, S(8.0) * y * z)
        elif k == 12:
            g = S(SH_C3_3) * vec3(-S(6.0) * x * z, -S(6.0) * y * z, S(6.0) * zz - S(3.0) * xx - S(3.0) * yy)
        elif k == 13:
            g = S(SH_C3_4) * vec3(S(4.0) * zz - S(3.0) * xx - yy, -S(2.0) * x * y, S(8.0) * x * z)
        elif k == 14:
            g = S(SH_C3_5) * vec3(S(2.0) * x * z, -S(2.0) * y * z, xx - yy)
        elif k == 15:
            g = S(SH_C3_6) * vec3(S(3.0) * xx - S(3.0) * yy, -S(6.0) * x * y, S(0.0))
        return g

    @wp.func
    def splat_alpha(xy: vec2, conic: vec3, opacity: S, px: S, py: S) -> S:
        """``min(0.99, o exp(-sigma))`` at (px, py), 0 where skipped (sigma < 0, or alpha < 1/255)."""
        dx = xy[0] - px
        dy = xy[1] - py
        sigma = S(0.5) * (conic[0] * dx * dx + conic[2] * dy * dy) + conic[1] * dx * dy
        alpha = S(0.0)
        if sigma >= S(0.0) and sigma <= S(SIGMA_MAX):
            a = wp.min(S(ALPHA_MAX), opacity * wp.exp(-sigma))
            if a >= S(ALPHA_MIN):
                alpha = a
        return alpha

    @wp.func
    def camera_rt(V: mat44) -> mat33:
        return mat33(V[0, 0], V[0, 1], V[0, 2], V[1, 0], V[1, 1], V[1, 2], V[2, 0], V[2, 1], V[2, 2])

    @wp.func
    def locate_pixel(idx: int, width: int, height: int, tiles_x: int, tiles_per_cam: int):
        """Pixel ``idx`` of the camera-major [C*H*W] images: (its tile's index in the [C*T] lists, the pixel centre's
        x, y in px)."""
        hw = width * height
        cam = idx // hw
        rem = idx - cam * hw
        py = rem // width
        px = rem - py * width
        blk = cam * tiles_per_cam + (py // TILE_SIZE) * tiles_x + px // TILE_SIZE
        return blk, S(px) + S(0.5), S(py) + S(0.5)

    @wp.func
    def evaluate_splat_alpha(xy: vec2, conic: vec3, o: S, px: S, py: S):
        """:func:`splat_alpha` with what its derivative needs: (alpha (0 where skipped), G = exp(-sigma), 1 where
        alpha was clamped at ALPHA_MAX (gradient 0), dx, dy: the splat mean's offset from (px, py), px)."""
        dx = xy[0] - px
        dy = xy[1] - py
        sigma = S(0.5) * (conic[0] * dx * dx + conic[2] * dy * dy) + conic[1] * dx * dy
        alpha = S(0.0)
        G = S(0.0)
        clamped = int(0)
        if sigma >= S(0.0) and sigma <= S(SIGMA_MAX):
            G = wp.exp(-sigma)
            a = o * G
            if a > S(ALPHA_MAX):
                a = S(ALPHA_MAX)
                clamped = 1
            if a >= S(ALPHA_MIN):
                alpha = a
        return alpha, G, clamped, dx, dy

    @wp.func
    def differentiate_depth(T: S, z: S, rest_z: S, rest_w: S, one_m: S, D: S) -> S:
        """W dD/dalpha (metres) of a splat of depth ``z`` in front of ``rest_z`` = sum w z and ``rest_w`` = sum w of
        the splats behind it: D = Z / W, dZ/dalpha = T z - rest_z / (1 - alpha), dW/dalpha = T - rest_w / (1 - alpha)
        (``one_m`` = 1 - alpha)."""
        dZ = T * z - rest_z / one_m
        dW = T - rest_w / one_m
        return dZ - D * dW

    @wp.func
    def add_sigma_grads(
        g_xy: wp.array(dtype=vec2), g_conic: wp.array(dtype=vec3), s: int, dsigma: S, conic: vec3, dx: S, dy: S
    ):
        """dL/d sigma = ``dsigma`` of splat ``s`` at offset (dx, dy) px carried to its image mean (``g_xy``) and its
        conic (``g_conic``), added (atomics: many pixels touch one splat)."""
        wp.atomic_add(
            g_xy,
            s,
            vec2(dsigma * (conic[0] * dx + conic[1] * dy), dsigma * (conic[2] * dy + conic[1] * dx)),
        )
        wp.atomic_add(g_conic, s, vec3(S(0.5) * dsigma * dx * dx, dsigma * dx * dy, S(0.5) * dsigma * dy * dy))

    @wp.func
    def transform_covariance(R: mat33, Rq: mat33, sc: vec3) -> mat33:
        """The Gaussian's covariance in the camera frame, R (M M^T) R^T with M = Rq diag(scales), m^2."""
        M = Rq * wp.diag(sc)
        return R * (M * wp.transpose(M)) * wp.transpose(R)

    @wp.func
    def linearize_projection(p: vec3, K: mat33, width: int, height: int):
        """The two rows (j0, j1) of d(u, v) / d p at the camera-frame mean ``p`` (px per metre), with the tangents
        p_x / z, p_y / z clamped to FOV_CLAMP times the half image (as 3DGS does for splats far off-screen)."""
        z = p[2]
        fx = K[0, 0]
        fy = K[1, 1]
        sk = K[0, 1]
        k10 = K[1, 0]
        lim_x = S(FOV_CLAMP) * S(0.5) * S(width) / fx
        lim_y = S(FOV_CLAMP) * S(0.5) * S(height) / fy
        txz = wp.clamp(p[0] / z, -lim_x, lim_x)
        tyz = wp.clamp(p[1] / z, -lim_y, lim_y)
        j0 = vec3(fx / z, sk / z, -(fx * txz + sk * tyz) / z)
        j1 = vec3(k10 / z, fy / z, -(k10 * txz + fy * tyz) / z)
        return j0, j1

    @wp.func
    def propagate_covariance(j0: vec3, j1: vec3, cov_c: mat33) -> vec3:
        """(a, b, c) of the splat's image covariance [[a, b], [b, c]] (px^2), the 0.3 px^2 low-pass added."""
        a = wp.dot(j0, cov_c * j0) + S(LOWPASS)
        b = wp.dot(j0, cov_c * j1)
        c = wp.dot(j1, cov_c * j1) + S(LOWPASS)
        return vec3(a, b, c)

    @wp.func
    def backprop_color(
        g: vec3, centre: vec3, sh: wp.array2d(dtype=vec3), n: int, gc: vec3, grad_sh: wp.array2d(dtype=vec3)
    ) -> vec3:
        """The SH colour's chain rule for Gaussian ``n`` (mean ``g``, camera centre ``centre``, metres) from
        dL/d colour ``gc``: dL/d sh added to ``grad_sh[n]``, and dL/d mean through the view direction returned
        (the colour's clamp at 0 has gradient 0)."""
        v = g - centre
        vn = wp.length(v)
        d = v / vn
        basis = sh_basis(d)
        raw = vec3(S(0.5), S(0.5), S(0.5))
        for k in range(sh.shape[1]):
            raw = raw + basis[k] * sh[n, k]
        gcm = vec3(S(0.0), S(0.0), S(0.0))
        if raw[0] > S(0.0):
            gcm[0] = gc[0]
        if raw[1] > S(0.0):
            gcm[1] = gc[1]
        if raw[2] > S(0.0):
            gcm[2] = gc[2]
        gdir = vec3(S(0.0), S(0.0), S(0.0))
        for k in range(sh.shape[1]):
            wp.atomic_add(grad_sh, n, k, basis[k] * gcm)
            if k > 0:
                gdir = gdir + wp.dot(gcm, sh[n, k]) * sh_basis_grad(k, d)
        return (gdir - d * wp.dot(d, gdir)) / vn

    @wp.func
    def backprop_covariance(gq: vec3, abc: vec3, det: S, j0: vec3, j1: vec3, cov_c: mat33):
        """(dL/d cov_c, dL/d j0, dL/d j1) from dL/d conic ``gq``: conic (A, B, C) = (c, -b, a) / det of the image
        covariance (a, b, c) = (j0 cov_c j0 + low-pass, j0 cov_c j1, j1 cov_c j1 + low-pass)."""
        a = abc[0]
        b = abc[1]
        c = abc[2]
        i2 = S(1.0) / (det * det)
        ga = (-gq[0] * c * c + gq[1] * b * c - gq[2] * b * b) * i2
        gb = (S(2.0) * gq[0] * b * c - gq[1] * (det + S(2.0) * b * b) + S(2.0) * gq[2] * a * b) * i2
        gcc = (-gq[0] * b * b + gq[1] * a * b - gq[2] * a * a) * i2
        gcov = ga * wp.outer(j0, j0) + gb * wp.outer(j0, j1) + gcc * wp.outer(j1, j1)
        dj0 = S(2.0) * ga * (cov_c * j0) + gb * (cov_c * j1)
        dj1 = S(2.0) * gcc * (cov_c * j1) + gb * (cov_c * j0)
        return gcov, dj0, dj1

    @wp.func
    def backprop_view_point(
        dj0: vec3, dj1: vec3, j0: vec3, j1: vec3, p: vec3, K: mat33, width: int, height: int, gxy: vec2, gz: S
    ) -> vec3:
        """dL/d p (the camera-frame mean, metres) from the Jacobian rows' gradients ``dj0``, ``dj1`` (through z and
        the tangents, 0 where clamped), the image mean's ``gxy`` and the depth's ``gz``."""
        z = p[2]
        fx = K[0, 0]
        fy = K[1, 1]
        sk = K[0, 1]
        k10 = K[1, 0]
        lim_x = S(FOV_CLAMP) * S(0.5) * S(width) / fx
        lim_y = S(FOV_CLAMP) * S(0.5) * S(height) / fy
        rx = p[0] / z
        ry = p[1] / z
        # Jacobian rows -> z and the (clamped) tangents
        dp = vec3(S(0.0), S(0.0), gz)
        dp[2] = dp[2] - (wp.dot(dj0, j0) + wp.dot(dj1, j1)) / z
        dtx = -(dj0[2] * fx + dj1[2] * k10) / z
        dty = -(dj0[2] * sk + dj1[2] * fy) / z
        if rx > -lim_x and rx < lim_x:
            dp[0] = dp[0] + dtx / z
            dp[2] = dp[2] - dtx * rx / z
        if ry > -lim_y and ry < lim_y:
            dp[1] = dp[1] + dty / z
            dp[2] = dp[2] - dty * ry / z
        # image mean
        dp[0] = dp[0] + (gxy[0] * fx + gxy[1] * k10) / z
        dp[1] = dp[1] + (gxy[0] * sk + gxy[1] * fy) / z
        dp[2] = dp[2] - (gxy[0] * (fx * p[0] + sk * p[1]) + gxy[1] * (k10 * p[0] + fy * p[1])) / (z * z)
        return dp

    @wp.func
    def backprop_shape(gcov: mat33, R: mat33, Rq: mat33, sc: vec3):
        """(dL/d log-scales, dL/d Rq) from dL/d cov_c, cov_c = R M M^T R^T with M = Rq diag(sc)."""
        gw = wp.transpose(R) * gcov * R
        dM = (gw + wp.transpose(gw)) * (Rq * wp.diag(sc))
        gls = vec3(S(0.0), S(0.0), S(0.0))
        for kk in range(3):
            acc = S(0.0)
            for r in range(3):
                acc = acc + dM[r, kk] * Rq[r, kk]
            gls[kk] = acc * sc[kk]
        return gls, dM * wp.diag(sc)

    @wp.func
    def backprop_quat(q: vec4, qn: S, dRq: mat33) -> vec4:
        """dL/d q of the raw quaternion ``q`` (norm ``qn`` > 0) from dL/d Rq: through the rotation of the unit
        quaternion, then projected across it and divided by the norm (the normalisation's Jacobian)."""
        w = q[0] / qn
        x = q[1] / qn
        y = q[2] / qn
        zq = q[3] / qn
        two = S(2.0)
        four = S(4.0)
        gwq = two * (-zq * dRq[0, 1] + y * dRq[0, 2] + zq * dRq[1, 0] - x * dRq[1, 2] - y * dRq[2, 0] + x * dRq[2, 1])
        gxq = two * (
            y * dRq[0, 1] + zq * dRq[0, 2] + y * dRq[1, 0] - w * dRq[1, 2] + zq * dRq[2, 0] + w * dRq[2, 1]
        ) - four * x * (dRq[1, 1] + dRq[2, 2])
        gyq = two * (
            x * dRq[0, 1] + w * dRq[0, 2] + x * dRq[1, 0] + zq * dRq[1, 2] - w * dRq[2, 0] + zq * dRq[2, 1]
        ) - four * y * (dRq[0, 0] + dRq[2, 2])
        gzq = two * (
            -w * dRq[0, 1] + x * dRq[0, 2] + w * dRq[1, 0] + y * dRq[1, 2] + x * dRq[2, 0] + y * dRq[2, 1]
        ) - four * zq * (dRq[0, 0] + dRq[1, 1])
        gqh = vec4(gwq, gxq, gyq, gzq)
        qh = vec4(w, x, y, zq)
        return (gqh - qh * wp.dot(qh, gqh)) / qn

    @wp.kernel(enable_backward=False)
    def project_values(
        means: wp.array(dtype=vec3),  # [N] metres, world
        quats: wp.array(dtype=vec4),  # [N] wxyz (any norm)
        log_scales: wp.array(dtype=vec3),  # [N] log metres
        opacity_logits: wp.array(dtype=S),  # [N]
        sh: wp.array2d(dtype=vec3),  # [N, K]
        Ks: wp.array(dtype=mat33),  # [C] pixels
        viewmats: wp.array(dtype=mat44),  # [C] world->camera
        num_cameras: int,
        width: int,
        height: int,
        near: S,
        out_xy: wp.array(dtype=vec2),  # [N*C] px
        out_conic: wp.array(dtype=vec3),  # [N*C] px^-2
        out_opacity: wp.array(dtype=S),  # [N*C]
        out_depth: wp.array(dtype=S),  # [N*C] metres
        out_color: wp.array(dtype=vec3),  # [N*C]
    ):
        i = wp.tid()
        n = i // num_cameras
        cam = i - n * num_cameras
        V = viewmats[cam]
        R = camera_rt(V)
        t = vec3(V[0, 3], V[1, 3], V[2, 3])
        g = means[n]
        p = R * g + t
        z = p[2]
        xy = vec2(S(0.0), S(0.0))
        conic = vec3(S(0.0), S(0.0), S(0.0))
        color = vec3(S(0.0), S(0.0), S(0.0))
        opacity = S(0.0)
        if z >= near:
            K = Ks[cam]
            ls = log_scales[n]
            cov_c = transform_covariance(R, quat_rotation(quats[n]), vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2])))
            j0, j1 = linearize_projection(p, K, width, height)
            abc = propagate_covariance(j0, j1, cov_c)
            a = abc[0]
            b = abc[1]
            c = abc[2]
            det = a * c - b * b
            if det > S(0.0):
                xy = vec2(
                    (K[0, 0] * p[0] + K[0, 1] * p[1]) / z + K[0, 2], (K[1, 0] * p[0] + K[1, 1] * p[1]) / z + K[1, 2]
                )
                conic = vec3(c / det, -b / det, a / det)
                opacity = S(1.0) / (S(1.0) + wp.exp(-opacity_logits[n]))
                centre = -(wp.transpose(R) * t)
                d = wp.normalize(g - centre)
                basis = sh_basis(d)
                raw = vec3(S(0.5), S(0.5), S(0.5))
                for k in range(sh.shape[1]):
                    raw = raw + basis[k] * sh[n, k]
                color = vec3(wp.max(raw[0], S(0.0)), wp.max(raw[1], S(0.0)), wp.max(raw[2], S(0.0)))
        out_xy[i] = xy
        out_conic[i] = conic
        out_opacity[i] = opacity
        out_depth[i] = z
        out_color[i] = color

    @wp.kernel(enable_backward=False)
    def composite_forward(
        tile_start: wp.array(dtype=wp.int32),  # [C*T]
        tile_end: wp.array(dtype=wp.int32),  # [C*T]
        values: wp.array(dtype=wp.int32),  # [>= capacity] sorted splat indices
        xys: wp.array(dtype=vec2),  # [N*C]
        conics: wp.array(dtype=vec3),  # [N*C]
        opacities: wp.array(dtype=S),  # [N*C]
        depths: wp.array(dtype=S),  # [N*C]
        colors: wp.array(dtype=vec3),  # [N*C]
        width: int,
        height: int,
        tiles_x: int,
        tiles_per_cam: int,
        background: vec3,
        out_rgb: wp.array(dtype=vec3),  # [C*H*W] (camera-major, then row, then column)
        out_alpha: wp.array(dtype=S),  # [C*H*W]
        out_depth: wp.array(dtype=S),  # [C*H*W] metres, 0 where nothing contributes
        out_T: wp.array(dtype=S),  # [C*H*W] final transmittance
        out_last: wp.array(dtype=wp.int32),  # [C*H*W] one past the last contributor's position in the sorted list
    ):
        idx = wp.tid()
        blk, fpx, fpy = locate_pixel(idx, width, height, tiles_x, tiles_per_cam)
        T = S(1.0)
        acc = vec3(S(0.0), S(0.0), S(0.0))
        acc_z = S(0.0)
        start = tile_start[blk]
        last = start
        for j in range(start, tile_end[blk]):
            s = values[j]
            alpha = splat_alpha(xys[s], conics[s], opacities[s], fpx, fpy)
            if alpha > S(0.0):
                next_T = T * (S(1.0) - alpha)
                if next_T < S(T_MIN):
                    break
                w = alpha * T
                acc = acc + w * colors[s]
                acc_z = acc_z + w * depths[s]
                T = next_T
                last = j + 1
        out_rgb[idx] = acc + T * background
        out_alpha[idx] = S(1.0) - T
        d = S(0.0)
        if T < S(1.0):
            d = acc_z / (S(1.0) - T)
        out_depth[idx] = d
        out_T[idx] = T
        out_last[idx] = last

    @wp.kernel(enable_backward=False)
    def composite_backward(
        tile_start: wp.array(dtype=wp.int32),  # [C*T]
        values: wp.array(dtype=wp.int32),  # [>= capacity]
        xys: wp.array(dtype=vec2),  # [N*C]
        conics: wp.array(dtype=vec3),  # [N*C]
        opacities: wp.array(dtype=S),  # [N*C]
        depths: wp.array(dtype=S),  # [N*C]
        colors: wp.array(dtype=vec3),  # [N*C]
        width: int,
        height: int,
        tiles_x: int,
        tiles_per_cam: int,
        background: vec3,
        pix_T: wp.array(dtype=S),  # [C*H*W] final transmittance (forward)
        pix_last: wp.array(dtype=wp.int32),  # [C*H*W] (forward)
        pix_depth: wp.array(dtype=S),  # [C*H*W] expected depth (forward)
        grad_rgb: wp.array(dtype=vec3),  # [C*H*W] dL/d rgb
        grad_alpha: wp.array(dtype=S),  # [C*H*W] dL/d alpha
        grad_depth: wp.array(dtype=S),  # [C*H*W] dL/d depth
        g_xy: wp.array(dtype=vec2),  # [N*C] out (accumulated)
        g_conic: wp.array(dtype=vec3),  # [N*C] out
        g_opacity: wp.array(dtype=S),  # [N*C] out: dL/d opacity (not the logit)
        g_depth: wp.array(dtype=S),  # [N*C] out
        g_color: wp.array(dtype=vec3),  # [N*C] out
    ):
        idx = wp.tid()
        blk, fpx, fpy = locate_pixel(idx, width, height, tiles_x, tiles_per_cam)
        T_final = pix_T[idx]
        W = S(1.0) - T_final  # sum of the weights
        D = pix_depth[idx]
        gC = grad_rgb[idx]
        gA = grad_alpha[idx]
        gD = grad_depth[idx]
        T = T_final
        rest_rgb = T_final * background  # sum over the splats behind i of w c, plus T_final bg
        rest_z = S(0.0)  # sum over the splats behind i of w z
        rest_w = S(0.0)  # sum over the splats behind i of w
        start = tile_start[blk]
        last = pix_last[idx]
        for jj in range(last - start):
            s = values[last - 1 - jj]  # back to front
            conic = conics[s]
            alpha, G, clamped, dx, dy = evaluate_splat_alpha(xys[s], conic, opacities[s], fpx, fpy)
            if alpha > S(0.0):
                one_m = S(1.0) - alpha
                T = T / one_m  # the transmittance in front of this splat
                w = alpha * T
                c = colors[s]
                z = depths[s]
                wp.atomic_add(g_color, s, w * gC)
                dalpha = wp.dot(gC, T * c - rest_rgb / one_m) + gA * T_final / one_m
                if W > S(0.0):
                    dalpha = dalpha + gD * differentiate_depth(T, z, rest_z, rest_w, one_m, D) / W
                    wp.atomic_add(g_depth, s, gD * w / W)
                rest_rgb = rest_rgb + w * c
                rest_z = rest_z + w * z
                rest_w = rest_w + w
                if clamped == 0:
                    wp.atomic_add(g_opacity, s, dalpha * G)
                    add_sigma_grads(g_xy, g_conic, s, -dalpha * alpha, conic, dx, dy)

    @wp.kernel(enable_backward=False)
    def project_backward(
        means: wp.array(dtype=vec3),  # [N]
        quats: wp.array(dtype=vec4),  # [N]
        log_scales: wp.array(dtype=vec3),  # [N]
        opacity_logits: wp.array(dtype=S),  # [N]
        sh: wp.array2d(dtype=vec3),  # [N, K]
        Ks: wp.array(dtype=mat33),  # [C]
        viewmats: wp.array(dtype=mat44),  # [C]
        num_cameras: int,
        width: int,
        height: int,
        near: S,
        g_xy: wp.array(dtype=vec2),  # [N*C] from composite_backward
        g_conic: wp.array(dtype=vec3),  # [N*C]
        g_opacity: wp.array(dtype=S),  # [N*C]
        g_depth: wp.array(dtype=S),  # [N*C]
        g_color: wp.array(dtype=vec3),  # [N*C]
        grad_means: wp.array(dtype=vec3),  # [N] out (accumulated)
        grad_quats: wp.array(dtype=vec4),  # [N] out
        grad_log_scales: wp.array(dtype=vec3),  # [N] out
        grad_opacity_logits: wp.array(dtype=S),  # [N] out
        grad_sh: wp.array2d(dtype=vec3),  # [N, K] out
    ):
        i = wp.tid()
        n = i // num_cameras
        cam = i - n * num_cameras
        V = viewmats[cam]
        R = camera_rt(V)
        t = vec3(V[0, 3], V[1, 3], V[2, 3])
        g = means[n]
        p = R * g + t
        z = p[2]
        if z < near:
            return
        K = Ks[cam]
        q = quats[n]
        Rq = quat_rotation(q)
        ls = log_scales[n]
        sc = vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2]))
        cov_c = transform_covariance(R, Rq, sc)
        j0, j1 = linearize_projection(p, K, width, height)
        abc = propagate_covariance(j0, j1, cov_c)
        det = abc[0] * abc[2] - abc[1] * abc[1]
        if det <= S(0.0):
            return
        # opacity
        o = S(1.0) / (S(1.0) + wp.exp(-opacity_logits[n]))
        wp.atomic_add(grad_opacity_logits, n, g_opacity[i] * o * (S(1.0) - o))
        # colour: SH coefficients and the view direction
        dmean = backprop_color(g, -(wp.transpose(R) * t), sh, n, g_color[i], grad_sh)
        # conic -> (a, b, c) -> the camera covariance and the two Jacobian rows
        gcov, dj0, dj1 = backprop_covariance(g_conic[i], abc, det, j0, j1, cov_c)
        dp = backprop_view_point(dj0, dj1, j0, j1, p, K, width, height, g_xy[i], g_depth[i])
        wp.atomic_add(grad_means, n, wp.transpose(R) * dp + dmean)
        # covariance: cov_c = R M M^T R^T, M = Rq diag(s)
        gls, dRq = backprop_shape(gcov, R, Rq, sc)
        wp.atomic_add(grad_log_scales, n, gls)
        qn = wp.length(q)
        if qn > S(0.0):
            wp.atomic_add(grad_quats, n, backprop_quat(q, qn, dRq))

    @wp.kernel(enable_backward=False)
    def accumulate_screen_grads(
        g_xy: wp.array(dtype=vec2),  # [N*C] dL/d(u, v) of each splat, px^-1
        tiles_touched: wp.array(dtype=wp.int64),  # [N*C] 0: the splat was culled
        num_cameras: int,
        scale_x: S,
        scale_y: S,
        grad_sum: wp.array(dtype=S),  # [N] in/out: sum over visible splats of |(scale_x gu, scale_y gv)|
        visible_count: wp.array(dtype=wp.int32),  # [N] in/out: splats of the Gaussian that were binned
    ):
        """Densification statistics: the screen-space gradient norm of each splat (scaled to NDC units by
        ``scale_*`` = half the image size, times the batch size) summed per Gaussian, and how many splats counted."""
        i = wp.tid()
        if tiles_touched[i] > wp.int64(0):
            n = i // num_cameras
            gv = g_xy[i]
            wp.atomic_add(
                grad_sum, n, wp.sqrt((scale_x * gv[0]) * (scale_x * gv[0]) + (scale_y * gv[1]) * (scale_y * gv[1]))
            )
            wp.atomic_add(visible_count, n, 1)

    return SimpleNamespace(
        scalar=S,
        vec2=vec2,
        vec3=vec3,
        vec4=vec4,
        mat33=mat33,
        mat44=mat44,
        quat_rotation=quat_rotation,
        sh_basis=sh_basis,
        sh_basis_grad=sh_basis_grad,
        splat_alpha=splat_alpha,
        project_values=project_values,
        composite_forward=composite_forward,
        composite_backward=composite_backward,
        project_backward=project_backward,
        accumulate_screen_grads=accumulate_screen_grads,
    )


F32 = make_raster_grad_kernels(wp.float32)
"""The float32 kernels (built at import, so that ``codgs_warp._warp.load_kernels`` loads them with the module)."""
