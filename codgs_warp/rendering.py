"""Tile-binned rendering of colour, expected depth and alpha for every camera of a rig in one pass.

The stages of a render, one launcher function each (below, beside the kernels of ``codgs_warp.kernels.raster``
they launch), in order: :func:`project_splats` -> :func:`scan_tile_counts` -> :func:`emit_intersections` (emit and
pad) -> :func:`sort_intersections` -> :func:`find_tile_ranges` -> :func:`composite_tiles` (or
:func:`sample_points` at given image points). They read and write a :class:`SplatBuffers` for a :class:`TileGrid`.
:class:`Rasterizer` owns the buffers (grown when a scene needs more, reused across calls), calls the stages and
handles the capacity; :func:`render` is the one-call numpy front end. The conventions (EWA projection, 0.3 px^2
low-pass, 3-sigma tile rectangles, front-to-back alpha compositing) are written out in the docstring of
``codgs_warp.kernels.raster`` and pinned by ``tests/reference_raster.py``.

All cameras are projected, binned, sorted and composited together: the work of a render is a fixed sequence of
launches whose sizes depend only on ``N``, ``C``, the image size and the intersection capacity, with the
intersection count kept on the device.

Intersection capacity: the sort runs over a fixed capacity (unused entries hold a key that sorts last).
If a scene produces more camera-tile intersections than the capacity, the emit kernel drops the excess and
the device-side total records the overflow.  With ``check_overflow=True`` (default) :meth:`Rasterizer.render`
reads that one int64 counter back after all launches are queued (the only host read of a render); on
overflow it grows the capacity to 1.15x the total and redoes binning and compositing (the projection is kept);
when a render needs under 0.65x the capacity, later renders sort a smaller one (1.15x; the memory is kept).
With ``check_overflow=False`` nothing is read back (a render can then be captured into a CUDA graph); call
:meth:`Rasterizer.overflowed` afterwards (a host read) to learn whether the last render dropped intersections,
and :meth:`Rasterizer.reserve` to size the capacity up front.

Near plane: Gaussians closer to a camera than ``near`` (metres along its z axis) are culled. The fixed default
(:data:`DEFAULT_NEAR`, 1 cm) suits metre-scale captures; a scene in other units, or cameras millimetres from it,
needs one that follows the scene: :func:`scene_near_plane` gives a fraction (:data:`NEAR_FRACTION`) of the
cameras' distance to it, and the stream sets it from every keyframe.  The projection counts the camera-Gaussian
pairs that lie in front of a camera but before its near plane; with ``check_overflow=True`` that count comes back
with the intersection total (no extra read), and a render that loses more than half of all pairs to the near plane
warns (once per rasterizer and near value); :meth:`Rasterizer.near_culled` reads it otherwise.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import warp as wp

from ._warp import get_device
from .cameras import CameraRig
from .gaussians import Gaussians
from .kernels import raster as _k

__all__ = [
    "Rasterizer",
    "RenderBuffers",
    "RenderOutput",
    "SampleBuffers",
    "render",
    "RenderMode",
    "scene_near_plane",
    "check_near",
    "DEFAULT_NEAR",
    "NEAR_FRACTION",
    "TileGrid",
    "SplatBuffers",
    "project_splats",
    "scan_tile_counts",
    "emit_intersections",
    "sort_intersections",
    "find_tile_ranges",
    "composite_tiles",
    "sample_points",
]

RenderMode = Literal["rgb+depth", "depth", "rgb", "depth+id"]
_MODES = ("rgb+depth", "depth", "rgb", "depth+id")


@dataclass
class RenderBuffers:
    """Device results of one :meth:`Rasterizer.render` (owned by the rasterizer, overwritten by the next call).

    Attributes:
        rgb: ``wp.vec3`` [C,H,W] colour in [0, 1] (background added); None in "depth" mode.
        depth: ``float32`` [C,H,W] expected depth sum(w z)/sum(w), metres along the camera z axis,
            0 where nothing is hit; None in "rgb" mode.
        alpha: ``float32`` [C,H,W] accumulated opacity 1 - T.
        gaussian_id: ``int32`` [C,H,W] index of the Gaussian with the largest compositing weight at each pixel
            (-1 where none contributes); only in "depth+id" mode, else None.
    """

    rgb: wp.array | None
    depth: wp.array | None
    alpha: wp.array
    gaussian_id: wp.array | None = None


@dataclass
class SampleBuffers:
    """Device results of :meth:`Rasterizer.sample_depth` (owned by the rasterizer, overwritten by the next call).

    Attributes:
        depth: ``float32`` [P] expected depth at each point, metres (0 where nothing is hit).
        alpha: ``float32`` [P] accumulated opacity at each point.
    """

    depth: wp.array
    alpha: wp.array


@dataclass
class RenderOutput:
    """Host copies of a render.

    Attributes:
        rgb: float32 [C,H,W,3] in [0, 1], or None in the depth modes.
        depth: float32 [C,H,W] metres (0 where nothing is hit), or None in "rgb" mode.
        alpha: float32 [C,H,W].
        gaussian_id: int32 [C,H,W] Gaussian of the largest weight (-1: none), "depth+id" mode only.
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    alpha: np.ndarray
    gaussian_id: np.ndarray | None = None


DEFAULT_NEAR = 0.01
"""Near plane of a render that is given none, metres: 1 cm, for metre-scale captures (cameras metres away)."""

NEAR_FRACTION = 0.002
""":func:`scene_near_plane`: the near plane as a fraction of the cameras' (median) depth to the scene; 1/500 gives the
1 cm of :data:`DEFAULT_NEAR` for cameras 5 m from it, and 10 um for cameras 5 mm from it."""

NEAR_LOSS_WARN = 0.5
"""A render warns when more than this fraction of its camera-Gaussian pairs lie in front of the camera but before the
near plane (culled by the near plane rather than by the view)."""


def check_near(near, where: str = "render") -> float:
    """``near`` as a float, metres; ValueError naming ``where`` unless it is a positive finite distance."""
    try:
        value = float(near)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: 'near' must be a distance in metres, got {near!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{where}: 'near' must be a positive finite distance in metres, got {near!r}")
    return value


def scene_near_plane(means, cameras: CameraRig, *, fraction: float = NEAR_FRACTION) -> float:
    """A near plane that follows the scene: ``fraction`` times the smallest, over cameras, of the median z-depth of the
    points each camera sees.

    Args:
        means: [N,3] points, metres, world (a keyframe's means), or a :class:`~codgs_warp.gaussians.Gaussians`
            (one host read of its means).
        cameras: the rig (or rigs' union) that will render them.
        fraction: of the depth, dimensionless in (0, 1).

    Returns:
        the near plane, metres. Cameras that see no point (in front and inside the image) do not count; where no
        camera sees any, the median distance of the points from the camera centres stands in; with no finite
        point, :data:`DEFAULT_NEAR`. The median makes it robust to a few points close to a camera; the fraction
        keeps every Gaussian beyond 1/``fraction`` of the scene's depth.
    """
    if not 0.0 < float(fraction) < 1.0:
        raise ValueError(f"scene_near_plane: 'fraction' must lie in (0, 1), got {fraction!r}")
    if isinstance(means, Gaussians):
        means = means.means_numpy()
    m = np.asarray(means).reshape(-1, 3)
    if m.shape[0] > 8192:  # a median needs no more (and this runs on the host at every keyframe)
        m = m[:: -(-m.shape[0] // 8192)]
    m = m.astype(np.float64)
    m = m[np.isfinite(m).all(axis=1)]
    if m.shape[0] == 0 or len(cameras) == 0:
        return DEFAULT_NEAR
    depths, dists = [], []
    for c in range(len(cameras)):
        V, K = cameras.viewmats[c], cameras.Ks[c]
        X = np.einsum("ij,nj->ni", V[:3, :3], m) + V[:3, 3]  # einsum: no BLAS threads for a [n,3] x [3,3] product
        dists.append(float(np.median(np.sqrt(np.einsum("ni,ni->n", X, X)))))
        z = X[:, 2]
        front = z > 0
        if not front.any():
            continue
        Xf, zf = X[front], z[front]
        u = (K[0, 0] * Xf[:, 0] + K[0, 1] * Xf[:, 1]) / zf + K[0, 2]
        v = (K[1, 0] * Xf[:, 0] + K[1, 1] * Xf[:, 1]) / zf + K[1, 2]
        inside = (u >= 0) & (u < cameras.width) & (v >= 0) & (v < cameras.height)
        if inside.any():
            depths.append(float(np.median(zf[inside])))
    d = min(depths) if depths else min(dists)
    near = float(fraction) * d
    return near if np.isfinite(near) and near > 0 else DEFAULT_NEAR


_GROW = 1.15
"""Capacity after an overflow, as a multiple of the intersection count (plus 1024)."""


def _grow(n: int, old: int) -> int:
    """Allocation size for ``n`` elements when ``old`` are held: at least 1.25x the old size (so that a slowly
    growing scene does not reallocate every call), rounded up to a multiple of 4096."""
    n = max(int(n), int(old * 1.25), 1)
    return -(-n // 4096) * 4096


# ---------------------------------------------------------------------------------------------- the stages
@dataclass(frozen=True)
class TileGrid:
    """The layout of one render: ``cameras`` C of ``width`` x ``height`` pixels cut into ``tiles_x`` x ``tiles_y``
    tiles of ``TILE_SIZE`` px; ``splats`` M = C x N camera-Gaussian pairs (index ``n * C + cam``)."""

    cameras: int
    width: int
    height: int
    gaussians: int

    @property
    def tiles_x(self) -> int:
        return (self.width + _k.TILE_SIZE - 1) // _k.TILE_SIZE

    @property
    def tiles_y(self) -> int:
        return (self.height + _k.TILE_SIZE - 1) // _k.TILE_SIZE

    @property
    def tiles_per_camera(self) -> int:
        """T, the tiles of one camera."""
        return self.tiles_x * self.tiles_y

    @property
    def splats(self) -> int:
        """M = C x N."""
        return self.cameras * self.gaussians

    @classmethod
    def of(cls, gaussians: Gaussians, cameras: CameraRig) -> "TileGrid":
        """The grid of rendering ``gaussians`` for ``cameras``; ValueError past the 31-bit tile id of the sort key or
        the int32 splat index."""
        grid = cls(len(cameras), int(cameras.width), int(cameras.height), gaussians.count)
        if grid.cameras * grid.tiles_per_camera >= 2**31 - 1:
            raise ValueError(
                f"render: {grid.cameras} cameras x {grid.tiles_per_camera} tiles exceed the 31-bit tile id of the sort "
                "key"
            )
        if grid.splats >= 2**31 - 1:
            raise ValueError(
                f"render: {grid.cameras} cameras x {grid.gaussians} Gaussians exceed the int32 splat index"
            )
        return grid


@dataclass
class SplatBuffers:
    """The device arrays the stages pass along (allocated and grown by a :class:`Rasterizer`; sizes are capacities).

    Attributes:
        splats: ``vec8`` [>= M] projected splats (u, v, conic A, B, C, opacity, depth z, radius).
        colors: ``wp.vec3`` [>= M] RGB of each splat (rgb modes).
        tiles_touched: ``int64`` [>= M] tiles of each splat's rectangle (0: culled).
        tile_offsets: ``int64`` [>= M] inclusive prefix sum of ``tiles_touched``.
        tile_start, tile_end: ``int32`` [>= C*T] each camera tile's range of sorted intersections.
        tile_mask: ``int32`` [>= C*T] the tiles a masked bin fills (:meth:`Rasterizer.sample_depth`, ``tiles_only``).
        keys: ``int64`` [2 * capacity] (camera tile id << 32 | depth bits), the first half sorted.
        values: ``int32`` [2 * capacity] splat index of each key.
        counts: ``int64`` [3] intersections in total, intersections kept (at most the capacity), camera-Gaussian pairs
            in front of the camera but before the near plane.
    """

    splats: wp.array
    colors: wp.array
    tiles_touched: wp.array
    tile_offsets: wp.array
    tile_start: wp.array
    tile_end: wp.array
    tile_mask: wp.array
    keys: wp.array
    values: wp.array
    counts: wp.array


def project_splats(
    buf: SplatBuffers,
    grid: TileGrid,
    gaussians: Gaussians,
    Ks: wp.array,
    viewmats: wp.array,
    near: float,
    *,
    sh: wp.array,
    with_rgb: bool,
) -> None:
    """Stage 1: one thread per camera x Gaussian: the 2D splat, its tile rectangle (``tiles_touched``) and, with
    ``with_rgb``, its SH colour (``sh`` the Gaussians' [N,K] coefficients, else a [1,1] stand-in). Zeroes and then
    counts ``counts[2]`` (pairs before the near plane). ``Ks`` wp.mat33 [C], ``viewmats`` wp.mat44 [C]; ``near`` m."""
    kernel = _k.project_gaussians_rgb if with_rgb else _k.project_gaussians_depth
    buf.counts.zero_()
    wp.launch(
        kernel,
        dim=grid.splats,
        inputs=[
            gaussians.means,
            gaussians.quats,
            gaussians.log_scales,
            gaussians.opacity_logits,
            sh,
            Ks,
            viewmats,
            grid.cameras,
            grid.width,
            grid.height,
            grid.tiles_x,
            grid.tiles_y,
            near,
        ],
        outputs=[buf.splats, buf.colors, buf.tiles_touched, buf.counts],
        device=buf.splats.device,
    )


def mask_tile_counts(buf: SplatBuffers, grid: TileGrid, points: wp.array, camera_index: wp.array) -> None:
    """Stage 1b of a masked bin (:meth:`Rasterizer.sample_depth`, ``tiles_only``): ``tile_mask`` = the camera tiles
    that hold one of the P ``points`` (wp.vec2 [P], cameras ``camera_index`` wp.int32 [P]), and each splat's
    ``tiles_touched`` cut to them: every marked tile then gets the same sorted list as in a whole bin, the others
    none."""
    T = grid.cameras * grid.tiles_per_camera
    buf.tile_mask[:T].zero_()
    d = buf.keys.device
    if points.shape[0] > 0:
        dims = [grid.cameras, grid.width, grid.height, grid.tiles_x, grid.tiles_per_camera]
        wp.launch(
            _k.mark_point_tiles, dim=points.shape[0], inputs=[points, camera_index, *dims, buf.tile_mask], device=d
        )
    wp.launch(
        _k.mask_tiles_touched,
        dim=grid.splats,
        inputs=[buf.splats, buf.tile_mask, grid.cameras, grid.tiles_x, grid.tiles_y, buf.tiles_touched],
        device=d,
    )


def scan_tile_counts(buf: SplatBuffers, grid: TileGrid) -> None:
    """Stage 2: ``tile_offsets`` = inclusive prefix sum of ``tiles_touched`` over the M splats."""
    wp.utils.array_scan(buf.tiles_touched[: grid.splats], buf.tile_offsets[: grid.splats], inclusive=True)


def emit_intersections(buf: SplatBuffers, grid: TileGrid, capacity: int, masked: bool = False) -> None:
    """Stage 3: one (key, value) per camera tile a splat touches (``masked``: per tile of ``tile_mask``), at most
    ``capacity`` (the rest are dropped and counted: ``counts[0]`` is the total, ``counts[1]`` the entries kept); the
    keys past the count are padded with a sentinel that sorts last, so that the sort can cover the whole capacity
    without a host read."""
    d = buf.keys.device
    wp.launch(
        _k.emit_intersections,
        dim=grid.splats,
        inputs=[
            buf.splats,
            buf.tiles_touched,
            buf.tile_offsets,
            grid.cameras,
            grid.tiles_x,
            grid.tiles_y,
            wp.int64(capacity),
            buf.tile_mask,
            int(masked),
        ],
        outputs=[buf.keys, buf.values],
        device=d,
    )
    sentinel = ((grid.cameras * grid.tiles_per_camera) << 32) | 0xFFFFFFFF
    wp.launch(
        _k.pad_intersections,
        dim=capacity,
        inputs=[buf.tile_offsets[: grid.splats], wp.int64(capacity), wp.int64(sentinel)],
        outputs=[buf.keys, buf.values, buf.counts],
        device=d,
    )


def sort_intersections(buf: SplatBuffers, grid: TileGrid, capacity: int) -> None:
    """Stage 4: radix sort of the ``capacity`` keys (with their values) on the key bits in use: 32 depth bits and the
    bits of the largest camera tile id."""
    wp.utils.radix_sort_pairs(
        buf.keys, buf.values, capacity, 0, 32 + int(grid.cameras * grid.tiles_per_camera).bit_length()
    )


def find_tile_ranges(buf: SplatBuffers, grid: TileGrid, capacity: int) -> None:
    """Stage 5: each camera tile's [start, end) in the sorted keys (``tile_start`` / ``tile_end`` zeroed first, so
    that a tile no splat touches has an empty range)."""
    buf.tile_start.zero_()
    buf.tile_end.zero_()
    wp.launch(
        _k.find_tile_ranges,
        dim=capacity,
        inputs=[buf.keys, buf.counts],
        outputs=[buf.tile_start, buf.tile_end],
        device=buf.keys.device,
    )


_COMPOSITE = {
    "rgb+depth": _k.composite_tiles_rgb_depth,
    "rgb": _k.composite_tiles_rgb,
    "depth": _k.composite_tiles_depth,
    "depth+id": _k.composite_tiles_depth_id,
}
"""The compositing kernel of each mode (``wp.static`` variants of one kernel)."""


def composite_tiles(
    buf: SplatBuffers, grid: TileGrid, mode: str, background: wp.vec3, out: RenderBuffers, stand_ins: RenderBuffers
) -> None:
    """Stage 6: one block per camera tile composites its sorted splats front to back into ``out``'s arrays
    ([C,H,W]); the outputs the mode does not compute are written to ``stand_ins`` ([1,1,1] arrays) instead."""
    wp.launch_tiled(
        _COMPOSITE[mode],
        dim=[grid.cameras * grid.tiles_per_camera],
        inputs=[
            buf.tile_start,
            buf.tile_end,
            buf.values,
            buf.splats,
            buf.colors,
            grid.width,
            grid.height,
            grid.tiles_x,
            grid.tiles_per_camera,
            grid.cameras,
            background,
        ],
        outputs=[
            stand_ins.rgb if out.rgb is None else out.rgb,
            stand_ins.depth if out.depth is None else out.depth,
            out.alpha,
            stand_ins.gaussian_id if out.gaussian_id is None else out.gaussian_id,
        ],
        block_dim=_k.BLOCK_DIM,
        device=buf.keys.device,
    )


def sample_points(
    buf: SplatBuffers, grid: TileGrid, points: wp.array, camera_index: wp.array, out: SampleBuffers
) -> None:
    """Stage 6 at P continuous image points instead of every pixel: expected depth and alpha of ``points``
    (wp.vec2 [P]) of cameras ``camera_index`` (wp.int32 [P]) into ``out`` (float32 [>= P])."""
    if points.shape[0] > 0:
        wp.launch(
            _k.sample_depth_points,
            dim=points.shape[0],
            inputs=[
                buf.tile_start,
                buf.tile_end,
                buf.values,
                buf.splats,
                points,
                camera_index,
                grid.cameras,
                grid.width,
                grid.height,
                grid.tiles_x,
                grid.tiles_per_camera,
            ],
            outputs=[out.depth, out.alpha],
            device=buf.keys.device,
        )


def _sample_arrays(points, camera_index, cameras: CameraRig, d) -> tuple[wp.array, wp.array]:
    """``points`` / ``camera_index`` of :meth:`Rasterizer.sample_depth` as Warp arrays on device ``d`` (uploaded when
    given as array-likes): ``wp.vec2`` [P] and ``wp.int32`` [P]; TypeError for a wrong dtype, ValueError for a wrong
    shape, value or device."""
    if not isinstance(points, wp.array):
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise ValueError(
                f"sample_depth: 'points' must be finite [P, 2] (u, v) pixel coordinates, got shape {pts.shape}"
            )
        points = wp.array(pts, dtype=wp.vec2, device=d)
    elif points.dtype != wp.vec2:
        raise TypeError(f"sample_depth: 'points' must be a wp.vec2 array, got dtype {wp.types.type_repr(points.dtype)}")
    elif points.ndim != 1 or points.device != d:
        raise ValueError(f"sample_depth: 'points' must be a 1-d wp.vec2 array on {d}")
    if not isinstance(camera_index, wp.array):
        ci = np.asarray(camera_index)
        if not np.issubdtype(ci.dtype, np.integer):
            raise TypeError(f"sample_depth: 'camera_index' must hold integers, got {ci.dtype}")
        if ci.shape != (points.shape[0],):
            raise ValueError(
                f"sample_depth: 'camera_index' must be [P] = [{points.shape[0]}] integers, got shape {ci.shape}"
            )
        if ci.size and (ci.min() < 0 or ci.max() >= len(cameras)):
            raise ValueError(f"sample_depth: 'camera_index' values must lie in [0, {len(cameras)})")
        camera_index = wp.array(ci.astype(np.int32), dtype=wp.int32, device=d)
    elif camera_index.dtype != wp.int32:
        raise TypeError(
            f"sample_depth: 'camera_index' must be a wp.int32 array, got dtype {wp.types.type_repr(camera_index.dtype)}"
        )
    elif camera_index.shape != (points.shape[0],) or camera_index.device != d:
        raise ValueError(f"sample_depth: 'camera_index' must be a wp.int32 array of shape [{points.shape[0]}] on {d}")
    return points, camera_index


class Rasterizer:
    """Renders :class:`~codgs_warp.gaussians.Gaussians` for a :class:`~codgs_warp.cameras.CameraRig`.

    Args:
        device: Warp device (None: CUDA if present, else CPU).
        check_overflow: read the device-side intersection total back after each render and, if it exceeded
            the capacity, grow and re-render (see the module docstring).  Turn off for CUDA graph capture.
        initial_capacity: intersections (camera x tile x Gaussian) to allocate for before the first render.
        timing: record per-stage device times of each render in :attr:`stage_ms` (CUDA events on a GPU,
            synchronise + wall clock on the CPU); for benchmarks, off by default.
        near: the near plane of renders that are given none, metres (:attr:`near`, settable; see the module
            docstring and :func:`scene_near_plane`).
    """

    def __init__(
        self,
        device=None,
        *,
        check_overflow: bool = True,
        initial_capacity: int = 1 << 16,
        timing: bool = False,
        near: float = DEFAULT_NEAR,
    ):
        self.device = d = get_device(device)
        self.near = near
        self.check_overflow = bool(check_overflow)
        self.timing = bool(timing)
        self.stage_ms: dict[str, float] = {}
        """Milliseconds per stage of the last render (``timing=True``): project, scan, emit, sort, ranges,
        composite, readback (the overflow check); a re-render after an overflow adds to the same keys."""
        self._marks: list = []
        self._capacity = max(1024, int(initial_capacity))
        self._min_capacity = self._capacity
        self._splat_cap = 0  # C*N buffers
        self._tile_cap = 0  # C*T buffers
        self._isect_alloc = 0
        none = {
            dtype: wp.zeros(0, dtype=dtype, device=d) for dtype in (_k.vec8, wp.vec3, wp.int64, wp.int32)
        }  # until the first render
        self._buf = SplatBuffers(
            splats=none[_k.vec8],
            colors=none[wp.vec3],
            tiles_touched=none[wp.int64],
            tile_offsets=none[wp.int64],
            tile_start=none[wp.int32],
            tile_end=none[wp.int32],
            tile_mask=none[wp.int32],
            keys=none[wp.int64],
            values=none[wp.int32],
            counts=wp.zeros(3, dtype=wp.int64, device=d),
        )
        self._out_shape = None
        self._out_rgb = self._out_depth = self._out_alpha = self._out_id = None
        self._near_warned: set[float] = set()
        self._dummy_sh = wp.zeros((1, 1), dtype=wp.vec3, device=d)
        # what the compositing kernel writes for the outputs a mode does not compute ([1,1,1]; alpha is always computed)
        self._stand_ins = RenderBuffers(
            rgb=wp.zeros((1, 1, 1), dtype=wp.vec3, device=d),
            depth=wp.zeros((1, 1, 1), dtype=wp.float32, device=d),
            alpha=None,
            gaussian_id=wp.zeros((1, 1, 1), dtype=wp.int32, device=d),
        )
        self._sample_cap = 0
        self._last: TileGrid | None = None  # the grid of the last render, for overflowed() / intersection_count()
        self.renders = 0
        """Number of renders; ``regrows`` counts those that overflowed and were redone."""
        self.regrows = 0

    # ------------------------------------------------------------------ settings
    @property
    def near(self) -> float:
        """Near plane of the renders that are given none, metres (positive, finite)."""
        return self._near

    @near.setter
    def near(self, value) -> None:
        self._near = check_near(value, "Rasterizer")

    # ------------------------------------------------------------------ buffers
    @property
    def capacity(self) -> int:
        """Current intersection capacity (entries the sort covers)."""
        return self._capacity

    @property
    def buffers(self) -> SplatBuffers:
        """The stages' device arrays as the last render left them (overwritten by the next render)."""
        return self._buf

    def reserve(self, intersections: int) -> None:
        """Make the intersection capacity at least ``intersections`` from now on (it no longer shrinks below)."""
        self._capacity = max(self._capacity, int(intersections))
        self._min_capacity = max(self._min_capacity, int(intersections))
        self._ensure_isect()

    def _ensure_splats(self, m: int) -> None:
        if m > self._splat_cap:
            cap = _grow(m, self._splat_cap)
            d, b = self.device, self._buf
            b.splats = wp.zeros(cap, dtype=_k.vec8, device=d)
            b.colors = wp.zeros(cap, dtype=wp.vec3, device=d)
            b.tiles_touched = wp.zeros(cap, dtype=wp.int64, device=d)
            b.tile_offsets = wp.zeros(cap, dtype=wp.int64, device=d)
            self._splat_cap = cap

    def _ensure_tiles(self, n: int) -> None:
        if n > self._tile_cap:
            cap = _grow(n, self._tile_cap)
            self._buf.tile_start = wp.zeros(cap, dtype=wp.int32, device=self.device)
            self._buf.tile_end = wp.zeros(cap, dtype=wp.int32, device=self.device)
            self._buf.tile_mask = wp.zeros(cap, dtype=wp.int32, device=self.device)
            self._tile_cap = cap

    def _ensure_isect(self) -> None:
        if self._capacity > self._isect_alloc:
            self._buf.keys = wp.zeros(2 * self._capacity, dtype=wp.int64, device=self.device)
            self._buf.values = wp.zeros(2 * self._capacity, dtype=wp.int32, device=self.device)
            self._isect_alloc = self._capacity

    def _ensure_outputs(self, C: int, H: int, W: int, mode: str) -> None:
        d = self.device
        if self._out_shape != (C, H, W):
            self._out_rgb = self._out_depth = self._out_id = None
            self._out_alpha = wp.zeros((C, H, W), dtype=wp.float32, device=d)
            self._out_shape = (C, H, W)
        if "rgb" in mode and self._out_rgb is None:
            self._out_rgb = wp.zeros((C, H, W), dtype=wp.vec3, device=d)
        if "depth" in mode and self._out_depth is None:
            self._out_depth = wp.zeros((C, H, W), dtype=wp.float32, device=d)
        if "id" in mode and self._out_id is None:
            self._out_id = wp.zeros((C, H, W), dtype=wp.int32, device=d)

    # ------------------------------------------------------------------ checks
    def _check(self, gaussians, cameras, mode, near, background):
        """(background float64 [3], near m) of a render's arguments: TypeError for a wrong type, ValueError for a
        wrong value (a mode, near plane or background out of range, another device, no camera)."""
        if not isinstance(gaussians, Gaussians):
            raise TypeError(f"render: 'gaussians' must be a codgs_warp.Gaussians, got {type(gaussians).__name__}")
        if not isinstance(cameras, CameraRig):
            raise TypeError(f"render: 'cameras' must be a codgs_warp.CameraRig, got {type(cameras).__name__}")
        if mode not in _MODES:
            raise ValueError(f"render: 'mode' must be one of {_MODES}, got {mode!r}")
        near = self._near if near is None else check_near(near)
        try:
            bg = np.asarray(background, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"render: 'background' must be 3 finite values (RGB), got {background!r}") from None
        if bg.size != 3 or not np.all(np.isfinite(bg)):
            raise ValueError(f"render: 'background' must be 3 finite values (RGB), got {background!r}")
        if gaussians.device != self.device:
            raise ValueError(
                f"render: the Gaussians live on {gaussians.device}, the rasterizer on {self.device}; use "
                "gaussians.to(device)"
            )
        if len(cameras) == 0:
            raise ValueError("render: 'cameras' holds no camera")
        return bg, near

    # ------------------------------------------------------------------ render
    def render(
        self,
        gaussians: Gaussians,
        cameras: CameraRig,
        *,
        mode: RenderMode = "rgb+depth",
        near: float | None = None,
        background=(0.0, 0.0, 0.0),
        camera_arrays: tuple[wp.array, wp.array] | None = None,
    ) -> RenderBuffers:
        """Render every camera of ``cameras``.

        Args:
            gaussians: the scene, on this rasterizer's device.
            cameras: C cameras sharing one image size W x H.
            mode: "rgb+depth", "depth" (no colour work), "rgb", or "depth+id" (depth, alpha and the index of the
                Gaussian with the largest compositing weight per pixel).
            near: near plane, metres; Gaussians with camera depth z < near are culled (None: :attr:`near`).
            background: RGB in [0, 1] composited behind the Gaussians.
            camera_arrays: optional ``cameras.warp_arrays(device)`` computed once by the caller (skips the
                per-call upload, e.g. for graph capture).

        Returns:
            :class:`RenderBuffers` owned by the rasterizer (overwritten by the next render).
        """
        bg, near = self._check(gaussians, cameras, mode, near, background)
        grid = TileGrid.of(gaussians, cameras)
        self._ensure_outputs(grid.cameras, grid.height, grid.width, mode)
        out = RenderBuffers(
            rgb=self._out_rgb if "rgb" in mode else None,
            depth=self._out_depth if "depth" in mode else None,
            alpha=self._out_alpha,
            gaussian_id=self._out_id if mode == "depth+id" else None,
        )
        bgv = wp.vec3(*(float(x) for x in bg))
        self._project_and_bin(grid, gaussians, cameras, camera_arrays, float(near), with_rgb="rgb" in mode)
        self._composite(grid, mode, bgv, out)
        if self._after_render(grid, float(near)):  # the capacity overflowed and grew: bin and composite again
            self._bin(grid)
            self._composite(grid, mode, bgv, out)
        self._finish_marks()
        return out

    def sample_depth(
        self,
        gaussians: Gaussians,
        cameras: CameraRig,
        points,
        camera_index,
        *,
        near: float | None = None,
        camera_arrays: tuple[wp.array, wp.array] | None = None,
        tiles_only: bool = False,
    ) -> SampleBuffers:
        """Expected depth and alpha at P continuous image points, without rendering whole images.

        The same projection, binning and compositing as :meth:`render`, evaluated at ``(u, v)`` itself instead
        of at pixel centres: at ``(j + 0.5, i + 0.5)`` it gives the depth and alpha of pixel (i, j) of a
        render.  Binning costs what it costs for a render; compositing scales with P instead of C x H x W.

        Args:
            gaussians: the scene, on this rasterizer's device.
            cameras: C cameras sharing one image size.
            points: [P, 2] continuous pixel coordinates (u, v) (``wp.vec2`` array on this device, or array-like).
            camera_index: [P] int32 camera of each point (``wp.int32`` array on this device, or array-like).
                Points outside the image or with a camera index outside [0, C) get depth 0 and alpha 0.
            near: near plane, metres (None: :attr:`near`).
            camera_arrays: optional ``cameras.warp_arrays(device)`` computed once.
            tiles_only: bin the splats only into the tiles that hold a point (:func:`mask_tile_counts`): the same
                values, bit for bit, at a binning cost that follows the points' tiles (the intersections counted,
                sorted and, from the next call on, the sort's capacity).

        Returns:
            :class:`SampleBuffers` (depth, alpha: float32 [P]) owned by the rasterizer.
        """
        _, near = self._check(gaussians, cameras, "depth", near, (0.0, 0.0, 0.0))
        points, camera_index = _sample_arrays(points, camera_index, cameras, self.device)
        P = points.shape[0]
        if P > self._sample_cap or self._sample_cap == 0:  # a first call with no points still gets its buffers
            self._sample_cap = _grow(P, self._sample_cap)
            self._sample_depth = wp.zeros(self._sample_cap, dtype=wp.float32, device=self.device)
            self._sample_alpha = wp.zeros(self._sample_cap, dtype=wp.float32, device=self.device)
        out = SampleBuffers(depth=self._sample_depth, alpha=self._sample_alpha)
        grid = TileGrid.of(gaussians, cameras)
        mask = (points, camera_index) if tiles_only else None
        self._project_and_bin(grid, gaussians, cameras, camera_arrays, float(near), with_rgb=False, mask=mask)
        self._sample(grid, points, camera_index, out)
        if self._after_render(grid, float(near)):  # the capacity overflowed and grew: bin and sample again
            self._bin(grid, masked=tiles_only)
            self._sample(grid, points, camera_index, out)
        self._finish_marks()
        return SampleBuffers(depth=self._sample_depth[:P], alpha=self._sample_alpha[:P])

    # ------------------------------------------------------------------ the stages, in order
    def _project_and_bin(
        self,
        grid: TileGrid,
        gaussians: Gaussians,
        cameras: CameraRig,
        camera_arrays,
        near: float,
        *,
        with_rgb: bool,
        mask=None,
    ) -> None:
        """Stages 1-5: the buffers sized for ``grid``, then project, scan and bin (emit, sort, ranges); ``mask``:
        (points, camera_index) whose tiles alone are binned (:func:`mask_tile_counts`)."""
        if camera_arrays is None:
            Ks, viewmats = cameras.warp_arrays(self.device)
        else:
            Ks, viewmats = camera_arrays
            if Ks.shape[0] != grid.cameras or viewmats.shape[0] != grid.cameras:
                raise ValueError(f"render: 'camera_arrays' hold {Ks.shape[0]} cameras, the rig {grid.cameras}")
        self._ensure_splats(max(grid.splats, 1))
        self._ensure_tiles(grid.cameras * grid.tiles_per_camera)
        self._ensure_isect()
        self._marks = []
        self._mark("start")
        if grid.splats > 0:
            project_splats(
                self._buf,
                grid,
                gaussians,
                Ks,
                viewmats,
                near,
                sh=gaussians.sh if with_rgb else self._dummy_sh,
                with_rgb=with_rgb,
            )
            self._mark("project")
            if mask is not None:
                mask_tile_counts(self._buf, grid, *mask)
            scan_tile_counts(self._buf, grid)
            self._mark("scan")
        self._bin(grid, masked=mask is not None)

    def _bin(self, grid: TileGrid, masked: bool = False) -> None:
        """Stages 3-5 over the current capacity (with no splat, only empty tile ranges and zero counts; ``masked``:
        into ``tile_mask``'s tiles only)."""
        b = self._buf
        if grid.splats == 0:
            b.tile_start.zero_()
            b.tile_end.zero_()
            b.counts.zero_()
            return
        emit_intersections(b, grid, self._capacity, masked)
        self._mark("emit")
        sort_intersections(b, grid, self._capacity)
        self._mark("sort")
        find_tile_ranges(b, grid, self._capacity)
        self._mark("ranges")

    def _composite(self, grid: TileGrid, mode: str, background: wp.vec3, out: RenderBuffers) -> None:
        """Stage 6 of a render."""
        composite_tiles(self._buf, grid, mode, background, out, self._stand_ins)
        self._mark("composite")

    def _sample(self, grid: TileGrid, points: wp.array, camera_index: wp.array, out: SampleBuffers) -> None:
        """Stage 6 of :meth:`sample_depth`."""
        sample_points(self._buf, grid, points, camera_index, out)
        self._mark("composite")

    def _after_render(self, grid: TileGrid, near: float) -> bool:
        """After the last stage is queued: with ``check_overflow``, read the counts back (the render's one host read),
        warn when the near plane culled more than half of the pairs, and size the capacity: True when it overflowed
        and grew (the caller bins and finishes again), shrunk for the next render when far too large."""
        self._last = grid
        self.renders += 1
        if not (self.check_overflow and grid.splats > 0):
            return False
        counts = self._buf.counts.numpy()
        total, near_lost, M = int(counts[0]), int(counts[2]), grid.splats
        self._mark("readback")
        if near_lost > NEAR_LOSS_WARN * M and near not in self._near_warned:
            self._near_warned.add(near)
            warnings.warn(
                f"render: {near_lost / M:.0%} of the {M} camera-Gaussian pairs lie in front of the camera but closer "
                f"than the near plane ({near:g} m) and are culled: the near plane does not fit the scene (other "
                "units, or cameras very close to it); pass near= (codgs_warp.rendering.scene_near_plane(means, "
                "cameras) follows the scene)",
                RuntimeWarning,
                stacklevel=3,
            )
        if total > self._capacity:
            self._capacity = int(total * _GROW) + 1024
            self._ensure_isect()
            self.regrows += 1
            return True
        if total * _GROW + 1024 < 0.75 * self._capacity and self._capacity > self._min_capacity:
            # far fewer intersections than sorted: sort less from the next render on (memory is kept)
            self._capacity = max(self._min_capacity, int(total * _GROW) + 1024)
        return False

    # ------------------------------------------------------------------ timing
    def _mark(self, name: str) -> None:
        """Stage boundary ``name`` of :attr:`stage_ms` (timing=True): a CUDA event, or a synchronised wall clock on the
        CPU."""
        if not self.timing:
            return
        if self.device.is_cuda:
            ev = wp.Event(self.device, enable_timing=True)
            wp.record_event(ev)
            self._marks.append((name, ev))
        else:
            wp.synchronize_device(self.device)
            self._marks.append((name, time.perf_counter()))

    def _finish_marks(self) -> None:
        """:attr:`stage_ms` of the marks of the last render (a stage marked twice, after an overflow, adds up)."""
        if not self.timing:
            return
        self.stage_ms = {}
        for (_, a), (name, b) in zip(self._marks[:-1], self._marks[1:]):
            ms = wp.get_event_elapsed_time(a, b) if self.device.is_cuda else (b - a) * 1e3
            self.stage_ms[name] = self.stage_ms.get(name, 0.0) + float(ms)

    def overflowed(self) -> bool:
        """Whether the last render produced more intersections than the capacity (a host read)."""
        if self._last is None or self._last.splats == 0:
            return False
        return int(self._buf.counts.numpy()[0]) > self._capacity

    def intersection_count(self) -> int:
        """Camera-tile-Gaussian intersections of the last render (a host read)."""
        return int(self._buf.counts.numpy()[0]) if self._last is not None else 0

    def near_culled(self) -> int:
        """Camera-Gaussian pairs of the last render in front of the camera but before the near plane (a host read)."""
        return int(self._buf.counts.numpy()[2]) if self._last is not None and self._last.splats > 0 else 0


_default_rasterizers: dict[str, Rasterizer] = {}


def render(
    gaussians: Gaussians,
    cameras: CameraRig,
    *,
    mode: RenderMode = "rgb+depth",
    device=None,
    near: float | None = None,
    background=(0.0, 0.0, 0.0),
) -> RenderOutput:
    """Render ``gaussians`` for every camera of ``cameras`` and return numpy copies.

    Args:
        gaussians: the scene (moved to ``device`` if it lives elsewhere).
        cameras: C cameras sharing one image size W x H.
        mode: "rgb+depth", "depth", "rgb" or "depth+id".
        device: Warp device (None: the Gaussians' device).
        near: near plane, metres (None: :data:`DEFAULT_NEAR`; :func:`scene_near_plane` follows the scene).
        background: RGB in [0, 1].

    Returns:
        :class:`RenderOutput` with rgb [C,H,W,3], depth [C,H,W] (metres), alpha [C,H,W], gaussian_id [C,H,W]
        (None where not computed).
    """
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"render: 'gaussians' must be a codgs_warp.Gaussians, got {type(gaussians).__name__}")
    dev = get_device(device if device is not None else gaussians.device)
    if gaussians.device != dev:
        gaussians = gaussians.to(dev)
    key = str(dev)
    if key not in _default_rasterizers:
        _default_rasterizers[key] = Rasterizer(dev)
    out = _default_rasterizers[key].render(gaussians, cameras, mode=mode, near=near, background=background)
    C, H, W = len(cameras), cameras.height, cameras.width
    return RenderOutput(
        rgb=None if out.rgb is None else _to_host(out.rgb).reshape(C, H, W, 3),
        depth=None if out.depth is None else _to_host(out.depth),
        alpha=_to_host(out.alpha),
        gaussian_id=None if out.gaussian_id is None else _to_host(out.gaussian_id),
    )


def _to_host(a: wp.array) -> np.ndarray:
    """A numpy copy of ``a`` that the next render does not overwrite: ``.numpy()`` of a CUDA array is already
    a fresh host copy; of a CPU array it is a view of the rasterizer's buffer, so that one is copied."""
    host = a.numpy()
    return host.copy() if a.device.is_cpu else host
