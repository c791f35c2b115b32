"""The fitting loss ``L = (1 - lambda) L1 + lambda (1 - SSIM)`` of 3DGS and its gradient with respect to the render.

Images are flat camera-major ``[C*H*W]`` arrays of RGB (pixel ``(c, i, j)`` at ``(c * H + i) * W + j``), as the
differentiable rasterizer writes them. ``L1 = mean |x - y|`` and ``SSIM = mean S`` over every pixel and channel, with
the SSIM map of 3DGS: an 11-tap Gaussian window of sigma 1.5 px applied per channel as two 1D passes with zero padding
("same" size: the window is cut at the image edge, and the statistics there are those of the zero-padded image),
``C1 = 0.01^2``, ``C2 = 0.03^2``::

    S = (2 mx my + C1)(2 sxy + C2) / ((mx^2 + my^2 + C1)(sxx + syy + C2)),  mx = G*x, sxx = G*(x^2) - mx^2, sxy =
    G*(xy) - mx my

(``codgs_warp.metrics.ssim``, the evaluation metric, uses the valid part of the window instead). The gradient:
with ``g = -lambda / (3 C H W)`` per element, ``dL/dx = G*(g dS/dmx') + 2 x G*(g dS/dExx) + y G*(g dS/dExy)``, where
``mx'`` is the total derivative through ``sxx`` and ``sxy`` and ``Exx = G*(x^2)``, ``Exy = G*(xy)``; the window is
symmetric, so its transpose is itself. The NumPy twin is ``tests/reference_fit.py``.

Built per scalar type by :func:`make_loss_kernels` (float32 to fit, float64 for the finite-difference test).
"""

import math
from types import SimpleNamespace

import warp as wp

SSIM_RADIUS = 5
"""Half-width of the 11-tap window."""
SSIM_SIGMA = 1.5
"""Window standard deviation, px."""
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def ssim_window() -> list[float]:
    """The normalised 1D window, 2 * SSIM_RADIUS + 1 taps."""
    w = [math.exp(-(k * k) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)) for k in range(-SSIM_RADIUS, SSIM_RADIUS + 1)]
    s = sum(w)
    return [v / s for v in w]


_CACHE: dict = {}


def make_loss_kernels(scalar) -> SimpleNamespace:
    """Kernels ``blur_axis``, ``ssim_terms``, ``loss_gradient`` for ``scalar`` (wp.float32 or wp.float64), built
    once."""
    key = wp.types.type_repr(scalar)
    if key not in _CACHE:
        _CACHE[key] = _build(scalar)
    return _CACHE[key]


def _build(S):
    """The kernels of scalar type ``S``; one closure, over 100 lines, as Warp needs each precision's kernels defined
    in a closure of their own."""
    vec3 = wp.vec3 if S is wp.float32 else wp.vec3d
    win = ssim_window()
    taps = wp.types.vector(len(win), S)
    window = taps(*[S(v) for v in win])  # a constant of the kernels

    @wp.kernel(enable_backward=False)
    def blur_axis(
        src: wp.array2d(dtype=vec3),  # [Q, C*H*W] Q maps
        width: int,
        height: int,
        axis: int,  # 0: along rows (x), 1: along columns (y)
        dst: wp.array2d(dtype=vec3),  # [Q, C*H*W] out
    ):
        """One pass of the separable window, zero padding."""
        q, idx = wp.tid()
        hw = width * height
        cam = idx // hw
        rem = idx - cam * hw
        py = rem // width
        px = rem - py * width
        acc = vec3(S(0.0), S(0.0), S(0.0))
        for k in range(2 * SSIM_RADIUS + 1):
            o = k - SSIM_RADIUS
            if axis == 0:
                x = px + o
                if x >= 0 and x < width:
                    acc = acc + window[k] * src[q, idx + o]
            else:
                y = py + o
                if y >= 0 and y < height:
                    acc = acc + window[k] * src[q, idx + o * width]
        dst[q, idx] = acc

    @wp.kernel(enable_backward=False)
    def moments(
        x: wp.array(dtype=vec3),  # [P] render
        y: wp.array(dtype=vec3),  # [P] target
        out: wp.array2d(dtype=vec3),  # [5, P] out: x, y, x^2, y^2, xy (per channel)
    ):
        i = wp.tid()
        a = x[i]
        b = y[i]
        out[0, i] = a
        out[1, i] = b
        out[2, i] = wp.cw_mul(a, a)
        out[3, i] = wp.cw_mul(b, b)
        out[4, i] = wp.cw_mul(a, b)

    @wp.kernel(enable_backward=False)
    def ssim_terms(
        blurred: wp.array2d(dtype=vec3),  # [5, P] G * (x, y, x^2, y^2, xy)
        x: wp.array(dtype=vec3),  # [P]
        y: wp.array(dtype=vec3),  # [P]
        g_ssim: S,  # dL/dS per element: -lambda / (3 P)
        terms: wp.array2d(dtype=vec3),  # [3, P] out: g dS/dmx', g dS/dExx, g dS/dExy
        sums: wp.array(dtype=S),  # [2] in/out: sum of S, sum of |x - y| over the elements
    ):
        i = wp.tid()
        ssum = S(0.0)
        d = x[i] - y[i]
        tm = vec3(S(0.0), S(0.0), S(0.0))
        txx = vec3(S(0.0), S(0.0), S(0.0))
        txy = vec3(S(0.0), S(0.0), S(0.0))
        for c in range(3):
            mx = blurred[0, i][c]
            my = blurred[1, i][c]
            sxx = blurred[2, i][c] - mx * mx
            syy = blurred[3, i][c] - my * my
            sxy = blurred[4, i][c] - mx * my
            a1 = S(2.0) * mx * my + S(SSIM_C1)
            a2 = S(2.0) * sxy + S(SSIM_C2)
            b1 = mx * mx + my * my + S(SSIM_C1)
            b2 = sxx + syy + S(SSIM_C2)
            s = a1 * a2 / (b1 * b2)
            ssum = ssum + s
            ds_mx = S(2.0) * my * a2 / (b1 * b2) - s * S(2.0) * mx / b1
            ds_sxx = -s / b2
            ds_sxy = S(2.0) * a1 / (b1 * b2)
            tm[c] = g_ssim * (ds_mx - S(2.0) * mx * ds_sxx - my * ds_sxy)
            txx[c] = g_ssim * ds_sxx
            txy[c] = g_ssim * ds_sxy
        terms[0, i] = tm
        terms[1, i] = txx
        terms[2, i] = txy
        wp.atomic_add(sums, 0, ssum)
        wp.atomic_add(sums, 1, wp.abs(d[0]) + wp.abs(d[1]) + wp.abs(d[2]))

    @wp.kernel(enable_backward=False)
    def loss_gradient(
        blurred_terms: wp.array2d(dtype=vec3),  # [3, P] G * terms
        x: wp.array(dtype=vec3),  # [P]
        y: wp.array(dtype=vec3),  # [P]
        g_l1: S,  # (1 - lambda) / (3 P)
        grad: wp.array(dtype=vec3),  # [P] out: dL/dx
    ):
        i = wp.tid()
        a = x[i]
        b = y[i]
        d = a - b
        s = vec3(wp.sign(d[0]), wp.sign(d[1]), wp.sign(d[2]))
        grad[i] = (
            g_l1 * s
            + blurred_terms[0, i]
            + S(2.0) * wp.cw_mul(a, blurred_terms[1, i])
            + wp.cw_mul(b, blurred_terms[2, i])
        )

    return SimpleNamespace(
        scalar=S, vec3=vec3, blur_axis=blur_axis, moments=moments, ssim_terms=ssim_terms, loss_gradient=loss_gradient
    )


F32 = make_loss_kernels(wp.float32)
"""The float32 kernels (built at import, so that ``codgs_warp._warp.load_kernels`` loads them with the module)."""
