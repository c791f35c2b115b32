"""Differentiable rendering: colour, alpha and expected depth of every camera, and their gradients with respect to the
Gaussians' parameters (means, log-scales, quaternions, opacity logits, SH coefficients).

The stages, one launcher each (kernels in ``codgs_warp.kernels.raster_grad``), in order:

1. binning: the :class:`~codgs_warp.rendering.Rasterizer`'s own projection, scan, emit, sort and tile ranges (a
   :meth:`~codgs_warp.rendering.Rasterizer.sample_depth` at one point outside the images), so that the gradients follow
   the sorted per-tile lists of a render, its capacity handling included;
2. :func:`project_values`: splat means, conics, opacities, depths and SH colours in the working precision;
3. :func:`composite_forward`: images, plus each pixel's final transmittance and list end;
4. :func:`composite_backward`: per-splat gradients from the per-pixel ones (back to front);
5. :func:`project_backward`: per-Gaussian gradients.

:class:`DifferentiableRasterizer` owns the buffers (grown as the scene grows) and sequences the stages. It runs in
float32 (fitting) or float64 (``precision="float64"``: the finite-difference checks of the tests; the binning stays
float32, the values and gradients are float64).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import warp as wp

from ._warp import get_device
from .cameras import CameraRig
from .gaussians import Gaussians
from .kernels.raster_grad import make_raster_grad_kernels
from .rendering import DEFAULT_NEAR, Rasterizer, TileGrid, check_near

__all__ = [
    "DifferentiableRasterizer",
    "ForwardImages",
    "GaussianGrads",
    "SplatValues",
    "SplatGrads",
    "Precision",
    "project_values",
    "composite_forward",
    "composite_backward",
    "project_backward",
    "gaussians_as",
]

Precision = Literal["float32", "float64"]


@dataclass
class SplatValues:
    """Per splat (index ``n * C + cam``, [M] = [N*C]) values of stage 2 in the working precision.

    Attributes:
        xy: vec2 [M] image mean (u, v), px.  conic: vec3 [M] (A, B, C) of the inverse 2D covariance, px^-2.
        opacity: [M] in (0, 1).  depth: [M] camera z, metres.  color: vec3 [M] RGB (>= 0).
    """

    xy: wp.array
    conic: wp.array
    opacity: wp.array
    depth: wp.array
    color: wp.array


@dataclass
class SplatGrads:
    """Gradients of the loss with respect to the :class:`SplatValues` (same shapes)."""

    xy: wp.array
    conic: wp.array
    opacity: wp.array
    depth: wp.array
    color: wp.array

    def zero_(self) -> None:
        for a in (self.xy, self.conic, self.opacity, self.depth, self.color):
            a.zero_()


@dataclass
class ForwardImages:
    """Device images of :meth:`DifferentiableRasterizer.forward`, flat camera-major ``[C*H*W]`` (pixel ``(c, i, j)``
    at ``(c * H + i) * W + j``); owned by the rasterizer and overwritten by the next forward.

    Attributes:
        rgb: vec3 [C*H*W] colour (background added).  alpha: [C*H*W] ``1 - T``.  depth: [C*H*W] expected depth, m
        (0 where nothing contributes).  transmittance: [C*H*W] final T.  last: int32 [C*H*W] one past the last
        contributor's position in the sorted list (what the backward pass starts from).
    """

    rgb: wp.array
    alpha: wp.array
    depth: wp.array
    transmittance: wp.array
    last: wp.array


@dataclass
class GaussianGrads:
    """Gradients with respect to the parameters of a :class:`~codgs_warp.gaussians.Gaussians`, in the working
    precision: means vec3 [N], quats vec4 [N] (raw quaternion: the renderer normalises), log_scales vec3 [N],
    opacity_logits [N], sh vec3 [N, K]."""

    means: wp.array
    quats: wp.array
    log_scales: wp.array
    opacity_logits: wp.array
    sh: wp.array

    def zero_(self) -> None:
        for a in (self.means, self.quats, self.log_scales, self.opacity_logits, self.sh):
            a.zero_()

    def numpy(self) -> dict[str, np.ndarray]:
        """Host copies: means [N,3], quats [N,4], log_scales [N,3], opacity_logits [N], sh [N,K,3]."""
        n = self.means.shape[0]
        return {
            "means": self.means.numpy().reshape(n, 3).copy(),
            "quats": self.quats.numpy().reshape(n, 4).copy(),
            "log_scales": self.log_scales.numpy().reshape(n, 3).copy(),
            "opacity_logits": self.opacity_logits.numpy().reshape(n).copy(),
            "sh": self.sh.numpy().reshape(n, self.sh.shape[1], 3).copy(),
        }


# ---------------------------------------------------------------------------------------------- the stages
def project_values(
    k, gaussians: Gaussians, Ks: wp.array, viewmats: wp.array, grid: TileGrid, near: float, out: SplatValues
) -> None:
    """Stage 2: one thread per splat (``k`` the kernels of the precision; ``gaussians`` in that precision; ``Ks``
    [C] mat33, ``viewmats`` [C] mat44 of it; ``near`` m)."""
    wp.launch(
        k.project_values,
        dim=grid.splats,
        inputs=[
            gaussians.means,
            gaussians.quats,
            gaussians.log_scales,
            gaussians.opacity_logits,
            gaussians.sh,
            Ks,
            viewmats,
            grid.cameras,
            grid.width,
            grid.height,
            k.scalar(near),
        ],
        outputs=[out.xy, out.conic, out.opacity, out.depth, out.color],
        device=out.xy.device,
    )


def composite_forward(
    k, raster: Rasterizer, grid: TileGrid, values: SplatValues, background, out: ForwardImages
) -> None:
    """Stage 3: one thread per pixel walks its tile's sorted list (``raster.buffers``) front to back."""
    b = raster.buffers
    wp.launch(
        k.composite_forward,
        dim=grid.cameras * grid.height * grid.width,
        inputs=[
            b.tile_start,
            b.tile_end,
            b.values,
            values.xy,
            values.conic,
            values.opacity,
            values.depth,
            values.color,
            grid.width,
            grid.height,
            grid.tiles_x,
            grid.tiles_per_camera,
            k.vec3(*background),
        ],
        outputs=[out.rgb, out.alpha, out.depth, out.transmittance, out.last],
        device=out.rgb.device,
    )


def composite_backward(
    k,
    raster: Rasterizer,
    grid: TileGrid,
    values: SplatValues,
    background,
    images: ForwardImages,
    grad_rgb: wp.array,
    grad_alpha: wp.array,
    grad_depth: wp.array,
    out: SplatGrads,
) -> None:
    """Stage 4: one thread per pixel walks its list back to front, adding into ``out`` (zeroed by the caller)."""
    b = raster.buffers
    wp.launch(
        k.composite_backward,
        dim=grid.cameras * grid.height * grid.width,
        inputs=[
            b.tile_start,
            b.values,
            values.xy,
            values.conic,
            values.opacity,
            values.depth,
            values.color,
            grid.width,
            grid.height,
            grid.tiles_x,
            grid.tiles_per_camera,
            k.vec3(*background),
            images.transmittance,
            images.last,
            images.depth,
            grad_rgb,
            grad_alpha,
            grad_depth,
        ],
        outputs=[out.xy, out.conic, out.opacity, out.depth, out.color],
        device=out.xy.device,
    )


def project_backward(
    k,
    gaussians: Gaussians,
    Ks: wp.array,
    viewmats: wp.array,
    grid: TileGrid,
    near: float,
    splat_grads: SplatGrads,
    out: GaussianGrads,
) -> None:
    """Stage 5: one thread per splat, adding into ``out`` (zeroed by the caller)."""
    wp.launch(
        k.project_backward,
        dim=grid.splats,
        inputs=[
            gaussians.means,
            gaussians.quats,
            gaussians.log_scales,
            gaussians.opacity_logits,
            gaussians.sh,
            Ks,
            viewmats,
            grid.cameras,
            grid.width,
            grid.height,
            k.scalar(near),
            splat_grads.xy,
            splat_grads.conic,
            splat_grads.opacity,
            splat_grads.depth,
            splat_grads.color,
        ],
        outputs=[out.means, out.quats, out.log_scales, out.opacity_logits, out.sh],
        device=out.means.device,
    )


# ---------------------------------------------------------------------------------------------- the class
class DifferentiableRasterizer:
    """Forward and backward rendering of :class:`~codgs_warp.gaussians.Gaussians` for a
    :class:`~codgs_warp.cameras.CameraRig`.

    Args:
        device: Warp device (None: CUDA if present, else CPU).
        precision: "float32" (the Gaussians' own arrays are read) or "float64" (give :meth:`forward` a
            :class:`Gaussians` whose arrays are float64: ``wp.vec3d`` means, ...; see :func:`gaussians_as`).

    Usage::

        dr = DifferentiableRasterizer("cpu")
        img = dr.forward(g, rig, background=(0, 0, 0))      # ForwardImages, flat [C*H*W]
        grads = dr.backward(grad_rgb)                      # GaussianGrads ([N] arrays)
    """

    def __init__(self, device=None, *, precision: Precision = "float32", near: float = DEFAULT_NEAR):
        if precision not in ("float32", "float64"):
            raise ValueError(f"DifferentiableRasterizer: 'precision' must be 'float32' or 'float64', got {precision!r}")
        self.device = get_device(device)
        self.precision = precision
        self.near = check_near(near, "DifferentiableRasterizer")
        self.kernels = make_raster_grad_kernels(wp.float32 if precision == "float32" else wp.float64)
        self.np_dtype = np.float32 if precision == "float32" else np.float64
        self.raster = Rasterizer(self.device)
        d = self.device
        # sample_depth at one point outside every image: binning with (almost) no compositing
        self._no_points = wp.array([[-1.0, -1.0]], dtype=wp.vec2, device=d)
        self._no_cams = wp.zeros(1, dtype=wp.int32, device=d)
        self._m_cap = -1
        self._p_cap = -1
        self._g_shape = None
        self._state = None

    # ------------------------------------------------------------------ buffers
    def _ensure(self, grid: TileGrid, K: int) -> None:
        k, d = self.kernels, self.device
        m = max(grid.splats, 1)
        if m > self._m_cap:
            cap = -(-int(m * 1.25) // 4096) * 4096
            self.values = SplatValues(
                *(wp.zeros(cap, dtype=t, device=d) for t in (k.vec2, k.vec3, k.scalar, k.scalar, k.vec3))
            )
            self.splat_grads = SplatGrads(
                *(wp.zeros(cap, dtype=t, device=d) for t in (k.vec2, k.vec3, k.scalar, k.scalar, k.vec3))
            )
            self._m_cap = cap
        p = grid.cameras * grid.height * grid.width
        if p != self._p_cap:
            self.images = ForwardImages(
                wp.zeros(p, dtype=k.vec3, device=d),
                wp.zeros(p, dtype=k.scalar, device=d),
                wp.zeros(p, dtype=k.scalar, device=d),
                wp.zeros(p, dtype=k.scalar, device=d),
                wp.zeros(p, dtype=wp.int32, device=d),
            )
            self._zero_alpha = wp.zeros(p, dtype=k.scalar, device=d)
            self._p_cap = p
        if self._g_shape != (grid.gaussians, K):
            n = grid.gaussians
            self.grads = GaussianGrads(
                wp.zeros(n, dtype=k.vec3, device=d),
                wp.zeros(n, dtype=k.vec4, device=d),
                wp.zeros(n, dtype=k.vec3, device=d),
                wp.zeros(n, dtype=k.scalar, device=d),
                wp.zeros((n, K), dtype=k.vec3, device=d),
            )
            self._g_shape = (grid.gaussians, K)

    def _camera_arrays(self, cameras: CameraRig) -> tuple[wp.array, wp.array]:
        k = self.kernels
        Ks = wp.array(np.asarray(cameras.Ks, self.np_dtype), dtype=k.mat33, device=self.device)
        Vs = wp.array(np.asarray(cameras.viewmats, self.np_dtype), dtype=k.mat44, device=self.device)
        return Ks, Vs

    def _binning_gaussians(self, gaussians: Gaussians) -> Gaussians:
        if self.precision == "float32":
            return gaussians
        return Gaussians.from_native(
            means=gaussians.means.numpy(),
            quats=gaussians.quats.numpy(),
            log_scales=gaussians.log_scales.numpy(),
            opacity_logits=gaussians.opacity_logits.numpy(),
            sh=gaussians.sh.numpy()[:, :1],
            device=self.device,
        )

    # ------------------------------------------------------------------ passes
    def forward(
        self,
        gaussians: Gaussians,
        cameras: CameraRig,
        *,
        background=(0.0, 0.0, 0.0),
        near: float | None = None,
        camera_arrays: tuple[wp.array, wp.array] | None = None,
    ) -> ForwardImages:
        """Render every camera (stages 1-3) and keep what :meth:`backward` needs.

        Args:
            gaussians: the scene, arrays of the working precision, on this device.
            cameras: C cameras sharing one image size.
            background: RGB in [0, 1].
            near: near plane, m (None: :attr:`near`).
            camera_arrays: ``(Ks, viewmats)`` of the working precision (from :meth:`camera_arrays`) to skip the upload.

        Returns:
            :class:`ForwardImages` (flat [C*H*W], owned by the rasterizer).
        """
        if gaussians.device != self.device:
            raise ValueError(
                f"DifferentiableRasterizer: the Gaussians live on {gaussians.device}, the rasterizer on {self.device}"
            )
        if not wp.types.types_equal(gaussians.means.dtype, self.kernels.vec3):
            raise TypeError(
                f"DifferentiableRasterizer({self.precision}): the Gaussians' means are "
                f"{wp.types.type_repr(gaussians.means.dtype)}"
            )
        near = self.near if near is None else check_near(near, "DifferentiableRasterizer.forward")
        grid = TileGrid.of(gaussians, cameras)
        self._ensure(grid, gaussians.sh.shape[1])
        cams = camera_arrays if camera_arrays is not None else self._camera_arrays(cameras)
        self.raster.sample_depth(self._binning_gaussians(gaussians), cameras, self._no_points, self._no_cams, near=near)
        bg = tuple(float(x) for x in background)
        if grid.splats > 0:
            project_values(self.kernels, gaussians, cams[0], cams[1], grid, near, self.values)
        composite_forward(self.kernels, self.raster, grid, self.values, bg, self.images)
        self._state = (gaussians, cams, grid, near, bg)
        return self.images

    def camera_arrays(self, cameras: CameraRig) -> tuple[wp.array, wp.array]:
        """``(Ks, viewmats)`` of ``cameras`` in the working precision on this device (upload once, pass to
        :meth:`forward`)."""
        return self._camera_arrays(cameras)

    def backward(
        self, grad_rgb: wp.array, grad_alpha: wp.array | None = None, grad_depth: wp.array | None = None
    ) -> GaussianGrads:
        """Gradients of a loss with respect to the parameters of the last :meth:`forward`'s Gaussians (stages 4-5).

        Args:
            grad_rgb: vec3 [C*H*W] dL/d rgb (working precision).
            grad_alpha, grad_depth: [C*H*W] dL/d alpha, dL/d depth (None: 0).

        Returns:
            :class:`GaussianGrads` (owned by the rasterizer, overwritten by the next backward); :attr:`splat_grads`
            holds the per-splat gradients (the screen-space ones drive densification).
        """
        if self._state is None:
            raise RuntimeError("DifferentiableRasterizer.backward: call forward first")
        gaussians, cams, grid, near, bg = self._state
        p = grid.cameras * grid.height * grid.width
        for name, a in (("grad_rgb", grad_rgb), ("grad_alpha", grad_alpha), ("grad_depth", grad_depth)):
            if a is not None and a.shape[0] != p:
                raise ValueError(
                    f"DifferentiableRasterizer.backward: '{name}' has {a.shape[0]} pixels, the forward {p}"
                )
        self.splat_grads.zero_()
        self.grads.zero_()
        if grid.splats == 0:
            return self.grads
        composite_backward(
            self.kernels,
            self.raster,
            grid,
            self.values,
            bg,
            self.images,
            grad_rgb,
            self._zero_alpha if grad_alpha is None else grad_alpha,
            self._zero_alpha if grad_depth is None else grad_depth,
            self.splat_grads,
        )
        project_backward(self.kernels, gaussians, cams[0], cams[1], grid, near, self.splat_grads, self.grads)
        return self.grads

    @property
    def grid(self) -> TileGrid | None:
        """The layout of the last forward."""
        return None if self._state is None else self._state[2]


def gaussians_as(gaussians: Gaussians, precision: Precision, device=None) -> Gaussians:
    """A copy of ``gaussians`` whose arrays are of ``precision`` ("float32": wp.vec3 ...; "float64": wp.vec3d ...), on
    ``device`` (None: the same), for a :class:`DifferentiableRasterizer` of that precision."""
    dt = np.float32 if precision == "float32" else np.float64
    v3, v4, sc = (wp.vec3, wp.vec4, wp.float32) if precision == "float32" else (wp.vec3d, wp.vec4d, wp.float64)
    d = get_device(device if device is not None else gaussians.device)
    n = gaussians.count
    return Gaussians(
        means=wp.array(gaussians.means.numpy().reshape(n, 3).astype(dt), dtype=v3, device=d),
        quats=wp.array(gaussians.quats.numpy().reshape(n, 4).astype(dt), dtype=v4, device=d),
        log_scales=wp.array(gaussians.log_scales.numpy().reshape(n, 3).astype(dt), dtype=v3, device=d),
        opacity_logits=wp.array(gaussians.opacity_logits.numpy().reshape(n).astype(dt), dtype=sc, device=d),
        sh=wp.array(gaussians.sh.numpy().reshape(n, gaussians.sh.shape[1], 3).astype(dt), dtype=v3, device=d),
    )
