"""PSNR, SSIM and motion error against independent references (a per-window loop; scikit-image if present)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from codgs_warp import metrics


def _ssim_reference(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM as the plain loop over every 11x11 window wholly inside the image, each channel, then averaged.

    Written from Wang et al. (2004): weights w = 2-D Gaussian (sigma 1.5) normalised to sum 1, weighted means,
    population variances and covariance, C1 = (0.01)^2, C2 = (0.03)^2.
    """
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    r = 5
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    w = np.exp(-(xx**2 + yy**2) / (2 * 1.5**2))
    w /= w.sum()
    H, W, C = a.shape
    c1, c2 = 0.01**2, 0.03**2
    per_channel = []
    for c in range(C):
        vals = []
        for i in range(r, H - r):
            for j in range(r, W - r):
                pa = a[i - r : i + r + 1, j - r : j + r + 1, c]
                pb = b[i - r : i + r + 1, j - r : j + r + 1, c]
                ma = (w * pa).sum()
                mb = (w * pb).sum()
                va = (w * (pa - ma) ** 2).sum()
                vb = (w * (pb - mb) ** 2).sum()
                cab = (w * (pa - ma) * (pb - mb)).sum()
                vals.append(((2 * ma * mb + c1) * (2 * cab + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
        per_channel.append(np.mean(vals))
    return float(np.mean(per_channel))


def _pair(rng, H=19, W=23, noise=0.1):
    a = rng.random((H, W, 3))
    # smooth a bit so that the windows have structure, then perturb
    a = (a + np.roll(a, 1, 0) + np.roll(a, 1, 1)) / 3.0
    b = np.clip(a + noise * rng.standard_normal(a.shape), 0.0, 1.0)
    return a, b


def test_ssim_matches_per_window_loop(rng):
    for noise in (0.02, 0.2):
        a, b = _pair(rng, noise=noise)
        ref = _ssim_reference(a, b)
        assert metrics.ssim(a, b, precision="float64") == pytest.approx(ref, abs=1e-12)
        assert metrics.ssim(a, b) == pytest.approx(ref, abs=1e-6)  # the float32 default


def test_ssim_matches_skimage(rng):
    skm = pytest.importorskip("skimage.metrics")
    a, b = _pair(rng, H=40, W=57, noise=0.1)
    ref = skm.structural_similarity(
        a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1
    )
    assert metrics.ssim(a, b, precision="float64") == pytest.approx(ref, abs=1e-12)
    assert metrics.ssim(a, b) == pytest.approx(ref, abs=1e-6)


def test_ssim_identity_batch_and_uint8(rng):
    a, b = _pair(rng)
    assert metrics.ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    batch = metrics.ssim(np.stack([a, a]), np.stack([a, b]))
    assert batch.shape == (2,)
    assert batch[0] == pytest.approx(1.0) and batch[1] == pytest.approx(metrics.ssim(a, b))
    a8 = (a * 255).round().astype(np.uint8)
    b8 = (b * 255).round().astype(np.uint8)
    assert metrics.ssim(a8, b8) == pytest.approx(metrics.ssim(a8 / 255.0, b8 / 255.0), abs=1e-6)
    value, smap = metrics.ssim(a, b, return_map=True, precision="float64")
    assert smap.shape == (a.shape[0] - 10, a.shape[1] - 10, 3)
    assert value == pytest.approx(smap.mean())


def test_filter_paths_agree(rng):
    # the OpenCV separable filter with its border cropped equals the plain NumPy loop over the taps
    x = rng.random((17, 29, 3))
    g = metrics.gaussian_window()
    np.testing.assert_allclose(metrics.filter_valid(x, g), metrics.filter_valid_numpy(x, g), rtol=0, atol=1e-14)


def test_ssim_window_is_the_standard_one():
    g = metrics.gaussian_window()
    assert g.shape == (11,) and g.sum() == pytest.approx(1.0)
    # pins sigma = 1.5: ratio of the centre tap to the first neighbour is exp(1 / (2 * 1.5^2))
    assert g[5] / g[6] == pytest.approx(math.exp(1 / 4.5))


def test_psnr_against_formula(rng):
    a, b = _pair(rng)
    mse = np.mean((a - b) ** 2)
    assert metrics.psnr(a, b) == pytest.approx(10 * math.log10(1.0 / mse))
    assert metrics.psnr(a, a) == math.inf
    # one grey level of error everywhere on uint8: 20 log10(255)
    x = np.full((4, 5, 3), 100, np.uint8)
    assert metrics.psnr(x, x + 1) == pytest.approx(20 * math.log10(255.0))
    out = metrics.psnr(np.stack([a, b]), np.stack([b, b]))
    assert out.shape == (2,) and out[1] == math.inf


def test_metrics_refuse_bad_shapes(rng):
    with pytest.raises(ValueError, match="shapes differ"):
        metrics.psnr(np.zeros((4, 4, 3)), np.zeros((4, 5, 3)))
    with pytest.raises(ValueError, match="RGB"):
        metrics.ssim(np.zeros((20, 20)), np.zeros((20, 20)))
    with pytest.raises(ValueError, match="smaller than"):
        metrics.ssim(np.zeros((8, 20, 3)), np.zeros((8, 20, 3)))


def test_motion_error_mm(rng):
    gt = rng.standard_normal((200, 3))
    d = rng.random(200) * 0.01  # up to 1 cm
    dirs = rng.standard_normal((200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    means = gt + dirs * d[:, None]
    mean, p95 = metrics.motion_error_mm(means, gt)
    assert mean == pytest.approx(d.mean() * 1000)
    assert p95 == pytest.approx(np.percentile(d, 95) * 1000)
    mask = d > 0.005
    mean_m, _ = metrics.motion_error_mm(means, gt, mask)
    assert mean_m == pytest.approx(d[mask].mean() * 1000)
    nan_mean, nan_p95 = metrics.motion_error_mm(means, gt, np.zeros(200, bool))
    assert math.isnan(nan_mean) and math.isnan(nan_p95)
    with pytest.raises(ValueError, match="mask"):
        metrics.motion_error_mm(means, gt, np.ones(3, bool))
