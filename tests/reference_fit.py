"""NumPy twins of ``kernels/fit_loss.py`` (the L1 + D-SSIM loss and its gradient) and ``kernels/adam.py``, in
float64."""

from __future__ import annotations

import math

import numpy as np


def ssim_window_reference(radius=5, sigma=1.5) -> np.ndarray:
    w = np.array([math.exp(-(k * k) / (2 * sigma * sigma)) for k in range(-radius, radius + 1)])
    return w / w.sum()


def blur_reference(img: np.ndarray) -> np.ndarray:
    """[C,H,W,3] -> the separable window applied along x then y, zero padding, same size (a plain loop over taps)."""
    w = ssim_window_reference()
    r = len(w) // 2
    C, H, W, _ = img.shape
    tmp = np.zeros_like(img, dtype=np.float64)
    for k, wk in enumerate(w):
        o = k - r
        lo, hi = max(0, -o), min(W, W - o)
        tmp[:, :, lo:hi] += wk * img[:, :, lo + o : hi + o]
    out = np.zeros_like(tmp)
    for k, wk in enumerate(w):
        o = k - r
        lo, hi = max(0, -o), min(H, H - o)
        out[:, lo:hi] += wk * tmp[:, lo + o : hi + o]
    return out


def loss_reference(x: np.ndarray, y: np.ndarray, lam=0.2) -> tuple[float, float, float]:
    """(loss, L1, SSIM) of render ``x`` against target ``y`` ([C,H,W,3])."""
    c1, c2 = 0.01**2, 0.03**2
    mx, my = blur_reference(x), blur_reference(y)
    sxx = blur_reference(x * x) - mx * mx
    syy = blur_reference(y * y) - my * my
    sxy = blur_reference(x * y) - mx * my
    S = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    l1 = float(np.mean(np.abs(x - y)))
    ssim = float(np.mean(S))
    return (1 - lam) * l1 + lam * (1 - ssim), l1, ssim


def loss_gradient_reference(x: np.ndarray, y: np.ndarray, lam=0.2) -> np.ndarray:
    """dL/dx [C,H,W,3] of :func:`loss_reference`, by the chain rule through the blurred moments."""
    c1, c2 = 0.01**2, 0.03**2
    n = x.size
    mx, my = blur_reference(x), blur_reference(y)
    sxx = blur_reference(x * x) - mx * mx
    syy = blur_reference(y * y) - my * my
    sxy = blur_reference(x * y) - mx * my
    a1, a2 = 2 * mx * my + c1, 2 * sxy + c2
    b1, b2 = mx * mx + my * my + c1, sxx + syy + c2
    S = a1 * a2 / (b1 * b2)
    g = -lam / n
    d_mx = 2 * my * a2 / (b1 * b2) - S * 2 * mx / b1
    d_sxx = -S / b2
    d_sxy = 2 * a1 / (b1 * b2)
    grad = (
        blur_reference(g * (d_mx - 2 * mx * d_sxx - my * d_sxy))
        + 2 * x * blur_reference(g * d_sxx)
        + y * blur_reference(g * d_sxy)
    )
    return grad + (1 - lam) / n * np.where(x - y < 0, -1.0, 1.0)


def adam_reference(p, g, m, v, t, lr, b1=0.9, b2=0.999, eps=1e-15):
    """One Adam step at step number ``t`` (1-based): (p, m, v) updated."""
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    p = p - lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
    return p, m, v
