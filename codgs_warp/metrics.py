"""Image and motion metrics of the streaming loop: PSNR, SSIM and the Gaussians' motion error.

Images are RGB ``[..., H, W, 3]``: float in [0, 1], or uint8 (divided by 255). The leading dimensions are a
batch (e.g. the test cameras of one frame); the functions return one value per image (a Python float for a
single ``[H, W, 3]`` image, a float64 array of the leading shape otherwise).

SSIM is the standard one of Wang et al. (2004) as 3DGS papers report it: an 11x11 Gaussian window of
sigma 1.5 (the 1-D kernel ``exp(-x^2 / 2 sigma^2)``, x in -5..5, normalised), K1 = 0.01, K2 = 0.03, data range 1,
population (not sample) covariances, the SSIM map over the windows that lie wholly inside the image ("valid"),
averaged per channel and then over the three channels. This equals scikit-image's
``structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1,
channel_axis=-1)``, which crops the same 5-pixel border.
"""

from __future__ import annotations

import numpy as np

try:
    import cv2
except ImportError:  # pragma: no cover - opencv is a dependency; filter_valid falls back to the NumPy loop
    cv2 = None

__all__ = [
    "psnr",
    "ssim",
    "mse",
    "motion_error_mm",
    "gaussian_window",
    "filter_valid",
    "filter_valid_numpy",
    "SSIM_WINDOW",
    "SSIM_SIGMA",
]

SSIM_WINDOW = 11
"""Side of the SSIM window, pixels."""
SSIM_SIGMA = 1.5
"""Standard deviation of the SSIM Gaussian window, pixels."""
_K1 = 0.01
_K2 = 0.03


def gaussian_window(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> np.ndarray:
    """The normalised 1-D Gaussian kernel ``[size]`` float64 (the SSIM window is its outer product)."""
    if size < 1 or size % 2 == 0:
        raise ValueError(f"gaussian_window: size must be a positive odd integer, got {size}")
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(x * x) / (2.0 * sigma * sigma))
    return g / g.sum()


def _as_float_images(a, b, where: str, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """Both images as ``dtype`` in [0,1] with matching shapes [..., H, W, 3]."""
    arrs = []
    for name, x in (("a", a), ("b", b)):
        x = np.asarray(x)
        if x.dtype == np.uint8:
            x = x.astype(dtype) * dtype(1.0 / 255.0)
        elif np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer):
            x = x.astype(dtype, copy=False)
        else:
            raise ValueError(f"{where}: image '{name}' has dtype {x.dtype}, expected uint8 or float")
        if x.ndim < 3 or x.shape[-1] != 3:
            raise ValueError(f"{where}: image '{name}' has shape {x.shape}, expected [..., H, W, 3] RGB")
        arrs.append(x)
    if arrs[0].shape != arrs[1].shape:
        raise ValueError(f"{where}: image shapes differ: {arrs[0].shape} vs {arrs[1].shape}")
    return arrs[0], arrs[1]


def _result(values: np.ndarray):
    values = np.asarray(values, dtype=np.float64)
    return float(values) if values.ndim == 0 else values


def mse(a, b):
    """Mean squared error over pixels and channels per image, on [0,1] RGB ``[..., H, W, 3]``."""
    a, b = _as_float_images(a, b, "mse")
    return _result(np.mean((a - b) ** 2, axis=(-3, -2, -1)))


def psnr(a, b):
    """Peak signal-to-noise ratio in dB per image, data range 1: ``-10 log10(MSE)`` (inf for identical images).

    Args:
        a, b: RGB images ``[..., H, W, 3]``, float in [0, 1] or uint8.
    Returns:
        float (one image) or float64 ``[...]`` (a batch), decibels.
    """
    a, b = _as_float_images(a, b, "psnr")
    m = np.mean((a - b) ** 2, axis=(-3, -2, -1))
    with np.errstate(divide="ignore"):
        out = np.where(m > 0, -10.0 * np.log10(np.maximum(m, 1e-300)), np.inf)
    return _result(out)


def filter_valid_numpy(x: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Separable 'valid' correlation of [H, W, C] with the kernel g along H and W -> [H-k+1, W-k+1, C] (plain loop)."""
    k = g.shape[0]
    H, W = x.shape[0], x.shape[1]
    Ho, Wo = H - k + 1, W - k + 1
    tmp = np.zeros((Ho, W, x.shape[2]), dtype=x.dtype)
    for i in range(k):
        tmp += g[i] * x[i : i + Ho]
    out = np.zeros((Ho, Wo, x.shape[2]), dtype=x.dtype)
    for j in range(k):
        out += g[j] * tmp[:, j : j + Wo]
    return out


def filter_valid(x: np.ndarray, g: np.ndarray) -> np.ndarray:
    """The same 'valid' correlation through OpenCV's ``sepFilter2D`` (SIMD, threads), border cropped.

    The kept outputs read only image pixels (the padding enters only the cropped border), so they equal
    :func:`filter_valid_numpy` up to rounding.
    """
    if cv2 is None:  # pragma: no cover - opencv is a dependency; the NumPy loop is the fallback
        return filter_valid_numpy(x, g)
    r = (g.shape[0] - 1) // 2
    H, W = x.shape[0], x.shape[1]
    depth = cv2.CV_64F if x.dtype == np.float64 else cv2.CV_32F
    kernel = np.ascontiguousarray(g, dtype=x.dtype).reshape(-1, 1)
    f = cv2.sepFilter2D(np.ascontiguousarray(x), depth, kernel, kernel, borderType=cv2.BORDER_REFLECT)
    return f.reshape(H, W, -1)[r : H - r, r : W - r]


def ssim(a, b, *, return_map: bool = False, precision: str = "float32"):
    """Structural similarity per image (11x11 Gaussian window, sigma 1.5, K1 0.01, K2 0.03, data range 1).

    Args:
        a, b: RGB images ``[..., H, W, 3]``, float in [0, 1] or uint8; H and W at least 11.
        return_map: also return the SSIM map ``[..., H-10, W-10, 3]`` (the valid windows).
        precision: "float32" (default: the faster one; within 1e-6 of float64 on [0,1] images) or "float64".
    Returns:
        float (one image) or float64 ``[...]`` (a batch): the mean over valid windows of each channel, averaged
        over the channels; with ``return_map`` a tuple (value, map).
    """
    if precision not in ("float32", "float64"):
        raise ValueError(f"ssim: precision must be 'float32' or 'float64', got {precision!r}")
    dt = np.float32 if precision == "float32" else np.float64
    a, b = _as_float_images(a, b, "ssim", dt)
    lead = a.shape[:-3]
    H, W = a.shape[-3], a.shape[-2]
    if H < SSIM_WINDOW or W < SSIM_WINDOW:
        raise ValueError(f"ssim: images of {W}x{H} pixels are smaller than the {SSIM_WINDOW}x{SSIM_WINDOW} window")
    a = a.reshape((-1, H, W, 3))
    b = b.reshape((-1, H, W, 3))
    g = gaussian_window().astype(dt)
    c1 = dt(_K1**2)
    c2 = dt(_K2**2)
    values = np.empty(a.shape[0], dtype=np.float64)
    maps = []
    for i in range(a.shape[0]):  # one image at a time keeps the temporaries small
        x, y = a[i], b[i]
        mu_x = filter_valid(x, g)
        mu_y = filter_valid(y, g)
        var_x = filter_valid(x * x, g) - mu_x * mu_x
        var_y = filter_valid(y * y, g) - mu_y * mu_y
        cov = filter_valid(x * y, g) - mu_x * mu_y
        smap = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2))
        values[i] = smap.astype(np.float64).mean(axis=(0, 1)).mean()
        if return_map:
            maps.append(smap)
    value = _result(values.reshape(lead))
    if return_map:
        return value, np.stack(maps).reshape(lead + maps[0].shape)
    return value


def motion_error_mm(means, gt_means, mask=None) -> tuple[float, float]:
    """Mean and 95th-percentile distance of Gaussian centres from their true positions, in millimetres.

    Args:
        means: [N,3] centres, metres (numpy, or a ``wp.array`` of vec3).
        gt_means: [N,3] true centres, metres, same order.
        mask: optional bool [N]; only the Gaussians where it is True count.
    Returns:
        (mean_mm, p95_mm); (nan, nan) when no Gaussian is selected.
    """
    means = _as_points(means, "means")
    gt = _as_points(gt_means, "gt_means")
    if means.shape != gt.shape:
        raise ValueError(f"motion_error_mm: means {means.shape} and gt_means {gt.shape} differ in shape")
    d = np.linalg.norm(means - gt, axis=1) * 1000.0
    if mask is not None:
        mask = np.asarray(mask, dtype=bool).reshape(-1)
        if mask.shape[0] != d.shape[0]:
            raise ValueError(f"motion_error_mm: mask has {mask.shape[0]} entries for {d.shape[0]} Gaussians")
        d = d[mask]
    if d.size == 0:
        return float("nan"), float("nan")
    return float(d.mean()), float(np.percentile(d, 95.0))


def _as_points(x, name: str) -> np.ndarray:
    if hasattr(x, "numpy") and not isinstance(x, np.ndarray):
        x = x.numpy()
    x = np.asarray(x, dtype=np.float64)
    if x.size % 3 != 0:
        raise ValueError(f"motion_error_mm: '{name}' has {x.size} values, not a multiple of 3 ([N,3] expected)")
    return x.reshape(-1, 3)
