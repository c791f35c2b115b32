"""Fitting 3D Gaussians to pictures: the keyframe of an I-frame from the decoded pictures of the train cameras.

The method is that of 3DGS (Kerbl et al. 2023), on the differentiable rasterizer of :mod:`codgs_warp.differentiable`:

* loss ``(1 - lambda) L1 + lambda (1 - SSIM)``, lambda = 0.2 (:class:`PhotometricLoss`, kernels in
  ``codgs_warp.kernels.fit_loss``), over every train camera at once (one batch per iteration);
* Adam per parameter kind (``codgs_warp.kernels.adam``) with its own learning rate; the means' rate decays
  exponentially from ``lr_means`` to ``lr_means_final`` over the iterations and both are multiplied by the scene's
  length scale (:func:`scene_extent`: 1.1 times the largest distance of a camera centre from their mean);
* densification every ``densify_every`` iterations from ``densify_from`` to ``densify_until``: Gaussians whose mean
  screen-space gradient (NDC units, averaged over the views that see them) exceeds ``densify_grad`` are cloned when
  small (largest scale <= ``percent_dense`` x extent) and split in two when large (samples of the Gaussian, scales
  /1.6); pruning of those with opacity below ``min_opacity`` or, after the first opacity reset, a scale above
  ``prune_scale`` x extent; the count is bounded by ``max_gaussians``;
* opacity reset to at most ``reset_opacity`` every ``opacity_reset_every`` iterations;
* initialisation (:func:`init_gaussians`) from points with colours (COLMAP's ``points3D``) or from a random cloud inside
  the cameras' common frustum (:func:`random_cloud_in_frustum`), scales from the distance to the 3 nearest neighbours.

A seed fixes the random initialisation and the split samples; on the CPU device the whole fit is then reproducible
(its kernels run in a fixed order); on a GPU, float atomics add in a varying order and fits differ in the last bits.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import warp as wp

from ._warp import get_device
from .cameras import CameraRig
from .differentiable import DifferentiableRasterizer
from .gaussians import SH_C0, Gaussians, normalize_quats
from .kernels import adam as _adam
from .kernels.fit_loss import make_loss_kernels
from .kernels.raster_grad import make_raster_grad_kernels
from .rendering import scene_near_plane

__all__ = [
    "FitConfig",
    "FIT_PRESETS",
    "FitResult",
    "KeyframeFitter",
    "PhotometricLoss",
    "init_gaussians",
    "random_cloud_in_frustum",
    "scene_extent",
    "nearest_neighbour_distance",
    "fit_keyframe",
    "images_to_float",
]


@dataclass(frozen=True)
class FitConfig:
    """The settings of a fit (3DGS's names and values where it has them; see the module docstring).

    Iteration counts (``densify_*``, ``opacity_reset_every``) are absolute; :meth:`for_iterations` rescales them to
    another length of fit.
    """

    iterations: int = 30000
    """Adam steps; each renders every train camera."""
    lambda_dssim: float = 0.2
    """Weight of the D-SSIM term."""
    lr_means: float = 1.6e-4
    """Initial learning rate of the means, in units of the scene extent (metres / extent)."""
    lr_means_final: float = 1.6e-6
    """Final learning rate of the means (exponential decay over the iterations), same units."""
    lr_log_scales: float = 5e-3
    """Learning rate of the log-scales (log metres)."""
    lr_quats: float = 1e-3
    """Learning rate of the raw quaternions."""
    lr_opacity: float = 5e-2
    """Learning rate of the opacity logits."""
    lr_sh: float = 2.5e-3
    """Learning rate of the degree-0 SH coefficient; the higher degrees use ``lr_sh * sh_rest_factor``."""
    sh_rest_factor: float = 1.0 / 20.0
    """Learning-rate factor of the SH coefficients of degree >= 1."""
    sh_degree: int = 3
    """SH degree of the fitted Gaussians (0..3); coefficients above degree 0 start at zero."""
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    densify_grad: float = 2e-4
    """Mean screen-space gradient norm (NDC units) above which a Gaussian is cloned or split."""
    percent_dense: float = 0.01
    """Largest scale (fraction of the extent) of a Gaussian that is cloned rather than split."""
    min_opacity: float = 0.005
    """Pruned below this opacity."""
    prune_scale: float = 0.1
    """Pruned above this largest scale (fraction of the extent), after the first opacity reset."""
    opacity_reset_every: int = 3000
    reset_opacity: float = 0.01
    max_gaussians: int = 1_000_000
    """Densification never grows the count past this."""
    init_opacity: float = 0.1
    random_points: int = 5000
    """Points of the random initial cloud when there are no SfM points."""
    max_init_points: int = 40000
    """SfM points beyond this are subsampled (the neighbour search is quadratic in chunks)."""
    log_every: int = 10
    """Iterations between two reads of the loss and the train PSNR (a host read each)."""

    def __post_init__(self):
        if self.iterations < 0:
            raise ValueError(f"FitConfig: 'iterations' must be >= 0, got {self.iterations}")
        if not 0 <= self.sh_degree <= 3:
            raise ValueError(f"FitConfig: 'sh_degree' must lie in 0..3, got {self.sh_degree}")
        if not 0.0 <= self.lambda_dssim <= 1.0:
            raise ValueError(f"FitConfig: 'lambda_dssim' must lie in [0, 1], got {self.lambda_dssim}")
        if self.densify_every < 1 or self.log_every < 1:
            raise ValueError("FitConfig: 'densify_every' and 'log_every' must be >= 1")

    def for_iterations(self, iterations: int) -> "FitConfig":
        """A copy for a fit of ``iterations`` steps, with the densification window and the opacity resets scaled by
        ``iterations / self.iterations``; the interval between densifications is kept up to a tenth of the fit, and
        never below 25 iterations (the gradient statistics need a few steps: a fit under 25 steps does not densify)."""
        iterations = int(iterations)
        if iterations == self.iterations or self.iterations == 0:
            return replace(self, iterations=iterations)
        f = iterations / self.iterations
        every = min(self.densify_every, max(25, iterations // 10))
        return replace(
            self,
            iterations=iterations,
            densify_from=int(self.densify_from * f),
            densify_until=int(self.densify_until * f),
            densify_every=every,
            opacity_reset_every=max(1, int(self.opacity_reset_every * f)),
        )


FIT_PRESETS: dict[str, FitConfig] = {
    "3dgs": FitConfig(),
    "fast": FitConfig(
        iterations=2000,
        lr_means=1.6e-3,
        lr_means_final=1.6e-5,
        lr_log_scales=1e-2,
        lr_quats=2e-3,
        lr_sh=5e-3,
        sh_degree=1,
        densify_from=100,
        densify_until=1500,
        densify_every=100,
        opacity_reset_every=1000,
    ),
    "refit": FitConfig(
        iterations=200,
        lr_means=1.6e-4,
        lr_means_final=1.6e-5,
        lr_log_scales=2.5e-3,
        lr_quats=1e-3,
        lr_opacity=2.5e-2,
        lr_sh=2.5e-3,
        densify_from=50,
        densify_until=150,
        densify_every=50,
        opacity_reset_every=10**9,
    ),
}
"""``3dgs``: the paper's 30k iterations; ``fast``: 2000 iterations with larger rates and degree-1 SH (keyframes on the
CPU, quick checks); ``refit``: the warm refit of a streamed model (lower rates, no opacity reset)."""


# ---------------------------------------------------------------------------------------------- scene geometry
def scene_extent(cameras: CameraRig) -> float:
    """The length scale of a rig, metres: 1.1 x the largest distance of a camera centre from their mean (3DGS's
    ``cameras_extent``); for a single camera (or coincident ones), 1.0 m."""
    c = cameras.centers
    r = float(np.max(np.linalg.norm(c - c.mean(0), axis=1))) if len(c) else 0.0
    return 1.1 * r if r > 1e-9 else 1.0


def nearest_neighbour_distance(points: np.ndarray, k: int = 3, chunk: int = 2048) -> np.ndarray:
    """[P] root mean square distance of each point to its ``k`` nearest others (brute force in chunks; P x P work)."""
    x = np.asarray(points, np.float64).reshape(-1, 3)
    P = x.shape[0]
    if P <= 1:
        return np.full(P, 0.01)
    k = min(k, P - 1)
    sq = np.einsum("ij,ij->i", x, x)
    out = np.empty(P)
    for a in range(0, P, chunk):
        b = min(P, a + chunk)
        d2 = sq[a:b, None] + sq[None, :] - 2.0 * (x[a:b] @ x.T)
        d2[np.arange(b - a), np.arange(a, b)] = np.inf
        part = np.partition(d2, k - 1, axis=1)[:, :k]
        out[a:b] = np.sqrt(np.maximum(part, 0.0).mean(1))
    return out


def _in_view(points: np.ndarray, cameras: CameraRig, margin: float = 0.0) -> np.ndarray:
    """bool [C, P]: point in front of camera c and inside its image (shrunk by ``margin`` of the size)."""
    X = np.einsum("cij,pj->cpi", cameras.viewmats[:, :3, :3], points) + cameras.viewmats[:, None, :3, 3]
    z = X[..., 2]
    safe = np.where(z > 1e-9, z, 1.0)
    K = cameras.Ks
    u = (K[:, None, 0, 0] * X[..., 0] + K[:, None, 0, 1] * X[..., 1]) / safe + K[:, None, 0, 2]
    v = (K[:, None, 1, 0] * X[..., 0] + K[:, None, 1, 1] * X[..., 1]) / safe + K[:, None, 1, 2]
    mw, mh = margin * cameras.width, margin * cameras.height
    return (z > 1e-9) & (u >= mw) & (u < cameras.width - mw) & (v >= mh) & (v < cameras.height - mh)


def random_cloud_in_frustum(cameras: CameraRig, count: int, rng: np.random.Generator) -> np.ndarray:
    """[count, 3] points, metres, inside the frustum every camera shares (or, where that holds fewer than a tenth
    of the samples, the frusta of at least half of them): uniform samples of a ball around the point nearest to all
    optical axes (least squares), of radius half the cameras' median distance to it, that the cameras see."""
    C = len(cameras)
    R = cameras.viewmats[:, :3, :3]
    axes = R[:, 2, :]  # camera z axes in the world
    centres = cameras.centers
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in range(C):
        P = np.eye(3) - np.outer(axes[c], axes[c])
        A += P
        b += P @ centres[c]
    if C >= 2 and np.linalg.cond(A) < 1e8:
        target = np.linalg.solve(A, b)
    else:  # parallel axes (or one camera): a point in front, at the extent's distance
        target = centres.mean(0) + axes.mean(0) * scene_extent(cameras)
    dist = np.linalg.norm(centres - target, axis=1)
    radius = 0.5 * float(np.median(dist))
    out = []
    need = int(count)
    for _ in range(50):
        u = rng.normal(size=(4 * need, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        pts = target + u * radius * rng.uniform(0.0, 1.0, (4 * need, 1)) ** (1.0 / 3.0)
        seen = _in_view(pts, cameras).sum(0)
        keep = seen == C
        if keep.mean() < 0.1:
            keep = seen >= max(1, (C + 1) // 2)
        out.append(pts[keep])
        if sum(len(o) for o in out) >= need:
            break
    pts = np.concatenate(out)[:need] if out else np.zeros((0, 3))
    if len(pts) == 0:
        raise ValueError(
            "random_cloud_in_frustum: the cameras share no view of any point around the centre of their optical axes"
        )
    return pts


def init_gaussians(
    points: np.ndarray, colors: np.ndarray | None, *, config: FitConfig, rng: np.random.Generator, device=None
) -> Gaussians:
    """Initial Gaussians at ``points`` [P,3] (metres): isotropic scale = the RMS distance to the 3 nearest points,
    identity rotation, opacity ``config.init_opacity``, degree-0 SH of ``colors`` ([P,3] RGB in [0,1] or uint8; None:
    random in [0.25, 0.75]) and zero higher coefficients up to ``config.sh_degree``."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if pts.shape[0] == 0:
        raise ValueError("init_gaussians: no point to start from")
    keep = np.all(np.isfinite(pts), axis=1)
    pts = pts[keep]
    if colors is not None:
        cols = np.asarray(colors)
        cols = (cols.astype(np.float64) / 255.0 if cols.dtype == np.uint8 else cols.astype(np.float64)).reshape(-1, 3)[
            keep
        ]
    else:
        cols = rng.uniform(0.25, 0.75, (pts.shape[0], 3))
    if pts.shape[0] > config.max_init_points:
        sel = np.sort(rng.choice(pts.shape[0], config.max_init_points, replace=False))
        pts, cols = pts[sel], cols[sel]
    d = np.clip(nearest_neighbour_distance(pts), 1e-7, None)
    n = pts.shape[0]
    K = (config.sh_degree + 1) ** 2
    sh = np.zeros((n, K, 3), np.float32)
    sh[:, 0] = (cols - 0.5) / SH_C0
    p = float(config.init_opacity)
    return Gaussians.from_native(
        means=pts.astype(np.float32),
        quats=np.tile(np.array([1.0, 0, 0, 0], np.float32), (n, 1)),
        log_scales=np.repeat(np.log(d)[:, None], 3, 1).astype(np.float32),
        opacity_logits=np.full(n, math.log(p / (1 - p)), np.float32),
        sh=sh,
        device=device,
    )


def images_to_float(images, where: str = "images", dtype=np.float32) -> np.ndarray:
    """uint8 (0..255) or float (0..1) pictures [C,H,W,3] as ``dtype`` in [0, 1]; ValueError for another shape."""
    a = np.asarray(images)
    if a.ndim != 4 or a.shape[-1] != 3:
        raise ValueError(f"{where}: expected pictures [C,H,W,3], got shape {a.shape}")
    if a.dtype == np.uint8:
        return a.astype(dtype) / dtype(255.0)
    return np.clip(a.astype(dtype), 0.0, 1.0)


# ---------------------------------------------------------------------------------------------- the loss
class PhotometricLoss:
    """``(1 - lambda) L1 + lambda (1 - SSIM)`` of renders against fixed targets and its gradient (device buffers for
    P = C x H x W pixels; the conventions in ``codgs_warp.kernels.fit_loss``).

    Args:
        targets: [C,H,W,3] pictures (uint8, or float in [0, 1]), or a device array vec3 [P] of the precision.
        width, height: the image size (the targets' W, H).
        lambda_dssim: the weight of the D-SSIM term.
        precision: "float32" or "float64".
    """

    def __init__(
        self, targets, width: int, height: int, *, lambda_dssim: float = 0.2, device=None, precision: str = "float32"
    ):
        self.device = get_device(device)
        self.k = make_loss_kernels(wp.float32 if precision == "float32" else wp.float64)
        self.np_dtype = np.float32 if precision == "float32" else np.float64
        self.width, self.height = int(width), int(height)
        self.lambda_dssim = float(lambda_dssim)
        if isinstance(targets, wp.array):
            self.target = targets
        else:
            t = images_to_float(targets, "PhotometricLoss", self.np_dtype)
            if t.shape[1:3] != (self.height, self.width):
                raise ValueError(
                    f"PhotometricLoss: targets are {t.shape[2]}x{t.shape[1]}, the renders {self.width}x{self.height}"
                )
            self.target = wp.array(t.reshape(-1, 3).astype(self.np_dtype), dtype=self.k.vec3, device=self.device)
        P = self.target.shape[0]
        d, v3 = self.device, self.k.vec3
        self._mom = wp.zeros((5, P), dtype=v3, device=d)
        self._tmp = wp.zeros((5, P), dtype=v3, device=d)
        self._blur = wp.zeros((5, P), dtype=v3, device=d)
        self._terms = wp.zeros((3, P), dtype=v3, device=d)
        self._tmp3 = wp.zeros((3, P), dtype=v3, device=d)
        self._bterms = wp.zeros((3, P), dtype=v3, device=d)
        self.grad = wp.zeros(P, dtype=v3, device=d)
        self.sums = wp.zeros(2, dtype=self.k.scalar, device=d)

    @property
    def pixels(self) -> int:
        return self.target.shape[0]

    def _blur2(self, src, tmp, dst) -> None:
        q, P = src.shape
        wp.launch(
            self.k.blur_axis, dim=(q, P), inputs=[src, self.width, self.height, 0], outputs=[tmp], device=self.device
        )
        wp.launch(
            self.k.blur_axis, dim=(q, P), inputs=[tmp, self.width, self.height, 1], outputs=[dst], device=self.device
        )

    def backward(self, rgb: wp.array) -> wp.array:
        """dL/d rgb (vec3 [P], owned by the loss) of the render ``rgb`` (vec3 [P]); the loss's sums stay on the device
        until :meth:`value` reads them."""
        P = self.pixels
        if rgb.shape[0] != P:
            raise ValueError(f"PhotometricLoss: the render has {rgb.shape[0]} pixels, the targets {P}")
        S = self.k.scalar
        self.sums.zero_()
        wp.launch(self.k.moments, dim=P, inputs=[rgb, self.target], outputs=[self._mom], device=self.device)
        self._blur2(self._mom, self._tmp, self._blur)
        wp.launch(
            self.k.ssim_terms,
            dim=P,
            inputs=[self._blur, rgb, self.target, S(-self.lambda_dssim / (3.0 * P))],
            outputs=[self._terms, self.sums],
            device=self.device,
        )
        self._blur2(self._terms, self._tmp3, self._bterms)
        wp.launch(
            self.k.loss_gradient,
            dim=P,
            inputs=[self._bterms, rgb, self.target, S((1.0 - self.lambda_dssim) / (3.0 * P))],
            outputs=[self.grad],
            device=self.device,
        )
        return self.grad

    def value(self) -> tuple[float, float, float]:
        """(loss, L1, SSIM) of the last :meth:`backward` (a host read)."""
        s = self.sums.numpy()
        n = 3.0 * self.pixels
        ssim, l1 = float(s[0]) / n, float(s[1]) / n
        return (1.0 - self.lambda_dssim) * l1 + self.lambda_dssim * (1.0 - ssim), l1, ssim


# ---------------------------------------------------------------------------------------------- the fitter
@dataclass
class FitResult:
    """What :meth:`KeyframeFitter.fit` returns.

    Attributes:
        gaussians: the fitted model (float32, unit quaternions) on the fitter's device.
        history: one dict per log step: iteration, loss, l1, ssim, psnr (train, dB, on the clamped renders), gaussians.
        train_psnr: PSNR of the final model over the train cameras, dB.
        seconds: wall time of the fit.
        iterations: steps run.
    """

    gaussians: Gaussians
    history: list[dict] = field(default_factory=list)
    train_psnr: float = float("nan")
    seconds: float = 0.0
    iterations: int = 0


_KINDS = ("means", "quats", "log_scales", "opacity_logits", "sh")


class KeyframeFitter:
    """Fits Gaussians to the pictures of a rig with Adam (module docstring).

    Args:
        cameras: the C train cameras.
        images: [C,H,W,3] their pictures (uint8, or float in [0, 1]), the rig's size.
        config: a :class:`FitConfig` (or the name of a :data:`FIT_PRESETS` entry).
        device: Warp device.
        background: RGB in [0, 1] behind the Gaussians (the capture's).
        seed: seeds the split samples (and nothing else here: the initial cloud is the caller's).
    """

    def __init__(
        self,
        cameras: CameraRig,
        images,
        *,
        config: FitConfig | str = "fast",
        device=None,
        background=(0.0, 0.0, 0.0),
        seed: int = 0,
    ):
        if isinstance(config, str):
            if config not in FIT_PRESETS:
                raise ValueError(f"KeyframeFitter: unknown preset {config!r}, expected one of {sorted(FIT_PRESETS)}")
            config = FIT_PRESETS[config]
        self.config = self.base_config = config
        self.device = get_device(device)
        self.cameras = cameras
        imgs = images_to_float(images, "KeyframeFitter")
        if imgs.shape[0] != len(cameras) or imgs.shape[1:3] != (cameras.height, cameras.width):
            raise ValueError(
                f"KeyframeFitter: {imgs.shape[0]} pictures of {imgs.shape[2]}x{imgs.shape[1]} for "
                f"{len(cameras)} cameras of "
                f"{cameras.width}x{cameras.height}"
            )
        self.images = imgs
        self.background = tuple(float(x) for x in background)
        self.rng = np.random.default_rng(seed)
        self.extent = scene_extent(cameras)
        self.dr = DifferentiableRasterizer(self.device)
        self.loss = PhotometricLoss(
            imgs, cameras.width, cameras.height, lambda_dssim=config.lambda_dssim, device=self.device
        )
        self.cams = self.dr.camera_arrays(cameras)
        self._grad_k = make_raster_grad_kernels(wp.float32)

    # ------------------------------------------------------------------ state
    def set_state(
        self, arrays: dict[str, np.ndarray], moments: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    ) -> None:
        """Upload parameters (and Adam moments; zero when None) as device arrays: ``arrays`` holds means [N,3] (metres),
        quats [N,4] (wxyz), log_scales [N,3], opacity_logits [N] and sh [N,K,3]. Public so that a benchmark can time
        one :meth:`adam_step` on a model of its own."""
        d = self.device
        n = arrays["means"].shape[0]
        K = arrays["sh"].shape[1]
        dtypes = {
            "means": wp.vec3,
            "quats": wp.vec4,
            "log_scales": wp.vec3,
            "opacity_logits": wp.float32,
            "sh": wp.vec3,
        }
        self.params = {
            k: wp.array(np.ascontiguousarray(arrays[k], np.float32), dtype=dtypes[k], device=d) for k in _KINDS
        }
        self.m, self.v = {}, {}
        for k in _KINDS:
            if moments is not None:
                self.m[k] = wp.array(np.ascontiguousarray(moments[k][0], np.float32), dtype=dtypes[k], device=d)
                self.v[k] = wp.array(np.ascontiguousarray(moments[k][1], np.float32), dtype=dtypes[k], device=d)
            else:
                self.m[k] = wp.zeros_like(self.params[k])
                self.v[k] = wp.zeros_like(self.params[k])
        self.gaussians = Gaussians(*(self.params[k] for k in _KINDS))
        self.grad_sum = wp.zeros(n, dtype=wp.float32, device=d)
        self.grad_count = wp.zeros(n, dtype=wp.int32, device=d)
        self._flat = {
            k: (
                self.params[k].view(wp.float32).flatten(),
                self.m[k].view(wp.float32).flatten(),
                self.v[k].view(wp.float32).flatten(),
            )
            for k in _KINDS
        }
        self._K = K

    def _host_state(self) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, np.ndarray]]]:
        n = self.params["means"].shape[0]
        shapes = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,), "sh": (n, self._K, 3)}
        arrays = {k: self.params[k].numpy().reshape(shapes[k]).copy() for k in _KINDS}
        moments = {
            k: (self.m[k].numpy().reshape(shapes[k]).copy(), self.v[k].numpy().reshape(shapes[k]).copy())
            for k in _KINDS
        }
        return arrays, moments

    # ------------------------------------------------------------------ steps
    def _lr_means(self, it: int) -> float:
        c, T = self.config, max(1, self.config.iterations)
        a = min(1.0, it / T)
        return self.extent * math.exp((1 - a) * math.log(c.lr_means) + a * math.log(c.lr_means_final))

    def adam_step(self, it: int, grads) -> None:
        """One Adam update of every parameter kind from ``grads`` (the differentiable rasterizer's gradients) at
        iteration ``it`` (its bias corrections and the means' decaying rate)."""
        c = self.config
        b1, b2, eps = 0.9, 0.999, 1e-15
        t = it + 1
        c1, c2 = 1.0 - b1**t, 1.0 - b2**t
        lrs = {
            "means": self._lr_means(it),
            "quats": c.lr_quats,
            "log_scales": c.lr_log_scales,
            "opacity_logits": c.lr_opacity,
        }
        gflat = {
            "means": grads.means,
            "quats": grads.quats,
            "log_scales": grads.log_scales,
            "opacity_logits": grads.opacity_logits,
            "sh": grads.sh,
        }
        for k in _KINDS:
            p, m, v = self._flat[k]
            g = gflat[k].view(wp.float32).flatten()
            if k == "sh":  # degree 0 at lr_sh, the higher degrees at lr_sh * sh_rest_factor
                rates = (c.lr_sh, c.lr_sh * c.sh_rest_factor, 3 * self._K, 3)
            else:
                rates = (lrs[k], lrs[k], 1, 1)
            wp.launch(
                _adam.adam_step, dim=p.shape[0], inputs=[p, g, m, v, *rates, b1, b2, eps, c1, c2], device=self.device
            )

    def _densify(self, it: int, reset_seen: bool) -> None:
        """Clone / split / prune on the host (every ``densify_every`` iterations of the window)."""
        c = self.config
        arrays, moments = self._host_state()
        n = arrays["means"].shape[0]
        cnt = self.grad_count.numpy().astype(np.float64)
        g = np.where(cnt > 0, self.grad_sum.numpy() / np.maximum(cnt, 1), 0.0)
        scales = np.exp(arrays["log_scales"].astype(np.float64))
        smax = scales.max(1)
        cand = g >= c.densify_grad
        room = max(0, c.max_gaussians - n)
        if cand.sum() > room:  # the largest gradients first, within the bound (a split adds one, a clone one)
            order = np.argsort(-g)
            keep = np.zeros(n, bool)
            keep[order[:room]] = True
            cand &= keep
        small = smax <= c.percent_dense * self.extent
        clone = cand & small
        split = cand & ~small
        new_parts = []
        if clone.any():
            new_parts.append({k: arrays[k][clone] for k in _KINDS})
        if split.any():
            idx = np.flatnonzero(split)
            R = np.stack([_quat_rotation(q) for q in normalize_quats(arrays["quats"][idx])])
            for _ in range(2):
                local = self.rng.normal(size=(len(idx), 3)) * scales[idx]
                part = {k: arrays[k][idx].copy() for k in _KINDS}
                part["means"] = (arrays["means"][idx] + np.einsum("nij,nj->ni", R, local)).astype(np.float32)
                part["log_scales"] = (arrays["log_scales"][idx] - math.log(1.6)).astype(np.float32)
                new_parts.append(part)
        opac = 1.0 / (1.0 + np.exp(-arrays["opacity_logits"].astype(np.float64)))
        prune = (opac < c.min_opacity) | split
        if reset_seen:
            prune |= smax > c.prune_scale * self.extent
        keep = ~prune
        if keep.sum() == 0 and not new_parts:
            keep = opac >= np.sort(opac)[-1]  # never prune everything: keep the most opaque
        out = {k: [arrays[k][keep]] for k in _KINDS}
        mom = {k: ([moments[k][0][keep]], [moments[k][1][keep]]) for k in _KINDS}
        for part in new_parts:
            for k in _KINDS:
                out[k].append(part[k])
                z = np.zeros_like(part[k])
                mom[k][0].append(z)
                mom[k][1].append(z)
        arrays = {k: np.concatenate(out[k]) for k in _KINDS}
        moments = {k: (np.concatenate(mom[k][0]), np.concatenate(mom[k][1])) for k in _KINDS}
        self.set_state(arrays, moments)

    def _reset_opacity(self) -> None:
        c = self.config
        lo = self.params["opacity_logits"].numpy()
        cap = math.log(c.reset_opacity / (1 - c.reset_opacity))
        self.params["opacity_logits"].assign(np.minimum(lo, cap).astype(np.float32))
        self.m["opacity_logits"].zero_()
        self.v["opacity_logits"].zero_()

    def _train_psnr(self, rgb: wp.array) -> float:
        x = np.clip(rgb.numpy().reshape(self.images.shape), 0.0, 1.0)
        mse = float(np.mean((x.astype(np.float64) - self.images) ** 2))
        return 99.0 if mse <= 0 else -10.0 * math.log10(mse)

    # ------------------------------------------------------------------ the fit
    def fit(
        self, init: Gaussians, *, iterations: int | None = None, progress: bool = False, desc: str = "fit"
    ) -> FitResult:
        """Run the fit from ``init`` (copied; float32 Gaussians on any device) for ``iterations`` steps (None: the
        config's; the schedule is that of :meth:`FitConfig.for_iterations`). A progress bar (tqdm, on stderr) shows
        the loss, the train PSNR and the count with ``progress``."""
        self.config = self.base_config if iterations is None else self.base_config.for_iterations(int(iterations))
        c = self.config
        self._load_init(init)
        t0 = time.perf_counter()
        history: list[dict] = []
        bar = None
        if progress:
            from tqdm import tqdm  # deferred: the command line's startup imports this module, tqdm only draws a bar

            bar = tqdm(total=c.iterations, desc=desc, unit="it", leave=False, dynamic_ncols=True)
        reset_seen = False
        rgb = None
        try:
            for it in range(c.iterations):
                img = self.dr.forward(self.gaussians, self.cameras, background=self.background, camera_arrays=self.cams)
                rgb = img.rgb
                grad_rgb = self.loss.backward(rgb)
                grads = self.dr.backward(grad_rgb)
                if it < c.densify_until:
                    self._accumulate_screen_grads()
                self.adam_step(it, grads)
                if it % c.log_every == 0 or it == c.iterations - 1:
                    history.append(self._record(it, rgb, bar))
                step = it + 1
                if c.densify_from <= step < c.densify_until and step % c.densify_every == 0 and step < c.iterations:
                    self._densify(step, reset_seen)
                if step % c.opacity_reset_every == 0 and step < c.densify_until and step < c.iterations:
                    self._reset_opacity()
                    reset_seen = True
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
        arrays, _ = self._host_state()
        arrays["quats"] = normalize_quats(arrays["quats"], what="fit: quaternions")
        out = Gaussians.from_native(**arrays, device=self.device)
        img = self.dr.forward(out, self.cameras, background=self.background, camera_arrays=self.cams)
        psnr = self._train_psnr(img.rgb)
        return FitResult(
            gaussians=out, history=history, train_psnr=psnr, seconds=time.perf_counter() - t0, iterations=c.iterations
        )

    def _load_init(self, init: Gaussians) -> None:
        """Start the fit's state from ``init`` (copied to the host; its SH padded with zeros to the config's degree)
        and set the rasterizer's near plane for its scene."""
        K = (self.config.sh_degree + 1) ** 2
        src = init.to("cpu") if init.device != wp.get_device("cpu") else init
        n = src.count
        sh = np.zeros((n, max(K, src.sh_coeffs), 3), np.float32)
        sh[:, : src.sh_coeffs] = src.sh_numpy()
        self.set_state(
            {
                "means": src.means_numpy(),
                "quats": src.quats_numpy(),
                "log_scales": src.log_scales.numpy().reshape(n, 3),
                "opacity_logits": src.opacity_logits.numpy().reshape(n),
                "sh": sh,
            }
        )
        self.dr.near = scene_near_plane(src.means_numpy(), self.cameras)

    def _accumulate_screen_grads(self) -> None:
        """Add this iteration's screen-space gradient norms (NDC units) of every Gaussian, and the number of views
        that see it, to the densification's sums (``grad_sum``, ``grad_count``)."""
        C, W, H = len(self.cameras), self.cameras.width, self.cameras.height
        wp.launch(
            self._grad_k.accumulate_screen_grads,
            dim=self.dr.grid.splats,
            inputs=[
                self.dr.splat_grads.xy,
                self.dr.raster.buffers.tiles_touched,
                C,
                0.5 * W * C,
                0.5 * H * C,
            ],
            outputs=[self.grad_sum, self.grad_count],
            device=self.device,
        )

    def _record(self, it: int, rgb: wp.array, bar) -> dict:
        """The history record of iteration ``it`` (loss, L1, SSIM, train PSNR of the render ``rgb``, count), shown on
        the progress ``bar`` (or None)."""
        loss, l1, ssim = self.loss.value()
        rec = {
            "iteration": it,
            "loss": loss,
            "l1": l1,
            "ssim": ssim,
            "psnr": self._train_psnr(rgb),
            "gaussians": self.params["means"].shape[0],
        }
        if bar is not None:
            bar.set_postfix(loss=f"{loss:.4f}", psnr=f"{rec['psnr']:.2f}", n=rec["gaussians"])
        return rec


def _quat_rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def fit_keyframe(
    cameras: CameraRig,
    images,
    *,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    config: FitConfig | str = "fast",
    iterations: int | None = None,
    device=None,
    background=(0.0, 0.0, 0.0),
    seed: int = 0,
    progress: bool = False,
) -> FitResult:
    """A cold fit: initial Gaussians from ``points`` [P,3] (and ``colors``) or, without points, from
    :func:`random_cloud_in_frustum`, then :meth:`KeyframeFitter.fit`."""
    fitter = KeyframeFitter(cameras, images, config=config, device=device, background=background, seed=seed)
    rng = np.random.default_rng(seed)
    if points is None or len(points) == 0:
        points = random_cloud_in_frustum(cameras, fitter.config.random_points, rng)
        colors = None
    init = init_gaussians(points, colors, config=fitter.config, rng=rng, device=fitter.device)
    return fitter.fit(init, iterations=iterations, progress=progress)
