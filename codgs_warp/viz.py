"""Matplotlib figures of the CoDGS pipeline: the rig, codec motion vectors, lifted correspondences, the voxel
motion field of each scale, the per-Gaussian scale selection, the GOP metrics and the speed-accuracy trade.

Every function takes what the library already produces (a :class:`~codgs_warp.cameras.CameraRig`, a
``FrameMotion``, the arrays of ``MotionUpdater.correspondences()``, a ``VoxelField``, ``selected_scale()``
arrays, a ``metrics.json`` dict, a bench JSON) and returns a :class:`matplotlib.figure.Figure`; nothing here
recomputes the pipeline. The figures are built with the object-oriented API on a non-interactive canvas, so
the module works headless (no display, no ``pyplot`` state) and a figure is saved with ``fig.savefig(path)``.
Inside a notebook, a returned figure displays itself as the cell's value (:func:`enable_notebook_png` makes that a
compact PNG). It is the one plotting module: the GOP and Pareto figures that ``codgs-warp run`` and the bench write,
the notebooks' figures and the viewer's colours are all drawn here.

World coordinates are metres; a "top" view projects onto the two world axes other than ``up``.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from types import SimpleNamespace
from typing import Any, Literal

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import BoundaryNorm, ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d.art3d import Line3DCollection
from PIL import Image

from .baselines import BASELINE_REGISTRY, CEILING, FLOOR
from .stages import END_TO_END_STAGES

__all__ = [
    "new_figure",
    "figure_png",
    "enable_notebook_png",
    "plot_rig",
    "plot_motion_vectors",
    "plot_correspondences",
    "plot_voxel_field",
    "true_voxel_field",
    "visible_arrow_scale",
    "plot_scale_selection",
    "plot_gaussian_motion",
    "plot_images",
    "plot_kabsch_precision",
    "plot_gop",
    "plot_pareto",
    "pareto_front",
    "save_figure",
    "METHOD_STYLE",
    "plot_stage_times",
    "plot_motion_error",
    "voxel_displacements",
    "voxel_values",
    "voxel_colours",
    "camera_colours",
    "bounds_of",
    "INVALID_GREY",
]

Axis = Literal["x", "y", "z"]
_AXIS = {"x": 0, "y": 1, "z": 2}
INVALID_GREY = (0.62, 0.62, 0.62)
"""RGB in [0, 1] of what is drawn as invalid (voxels that fail the tests, Gaussians without a valid scale)."""
_SCALE_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"]


# ----------------------------------------------------------------------------------------------- helpers
def new_figure(width: float = 6.4, height: float = 4.8, *, dpi: int = 100) -> Figure:
    """A figure attached to an Agg canvas (headless; no pyplot global state). Size in inches."""
    fig = Figure(figsize=(width, height), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig: Figure, *, dpi: int = 64, colors: int | None = 256) -> bytes:
    """The figure as PNG bytes (tight box, white background). With ``colors`` the image is reduced to a palette of
    that many colours (no dithering), which about halves the size of a plot: what keeps committed notebooks small."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", facecolor="white")
    if not colors:
        return buf.getvalue()
    buf.seek(0)
    im = Image.open(buf).convert("RGB").quantize(colors=int(colors), dither=Image.Dither.NONE)
    out = io.BytesIO()
    im.save(out, format="png", optimize=True)
    return out.getvalue()


def enable_notebook_png(*, dpi: int = 64, colors: int | None = 256) -> bool:
    """In IPython / Jupyter, display every matplotlib Figure (those returned here) as
    a :func:`figure_png` image. Returns False outside IPython (nothing to do)."""
    try:
        from IPython import get_ipython  # optional dependency: only inside a notebook
    except ImportError:
        return False
    ip = get_ipython()
    if ip is None:
        return False
    ip.display_formatter.formatters["image/png"].for_type(Figure, lambda f: figure_png(f, dpi=dpi, colors=colors))
    return True


def _np(x, dtype=None) -> np.ndarray:
    """A numpy copy of a numpy / Warp array (anything with ``.numpy()``) or a sequence."""
    if x is None:
        return None
    if hasattr(x, "numpy") and not isinstance(x, np.ndarray):
        x = x.numpy()
    return np.asarray(x, dtype=dtype)


def _plane(up: Axis) -> tuple[int, int]:
    """The two world axes a top view shows when ``up`` points at the viewer (right-handed order)."""
    if up not in _AXIS:
        raise ValueError(f"viz: up must be 'x', 'y' or 'z', got {up!r}")
    return {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[up]


def _subsample(n: int, max_n: int | None, seed: int = 0) -> np.ndarray:
    """Indices of at most ``max_n`` of ``n`` items (a fixed random subset, sorted), all if ``max_n`` is None."""
    if max_n is None or n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_n, replace=False))


def _inside(points: np.ndarray, bounds) -> np.ndarray:
    """bool [P]: which points ``[P,3]`` lie inside ``bounds`` ([2,3] lower and upper corner, metres; None = all)."""
    if bounds is None:
        return np.ones(len(points), bool)
    b = np.asarray(bounds, np.float64).reshape(2, 3)
    return np.all((points >= b[0]) & (points <= b[1]), axis=1)


def bounds_of(points, *, margin: float = 0.1):
    """``[2,3]`` box around the points ``[P,3]`` (metres) grown by ``margin`` times its largest side on every face:
    the ``bounds`` to zoom a plot onto, e.g. the Gaussians that move. None for no points."""
    P = _np(points, np.float64).reshape(-1, 3)
    if len(P) == 0:
        return None
    lo, hi = P.min(0), P.max(0)
    pad = margin * max(float((hi - lo).max()), 1e-6)
    return np.stack([lo - pad, hi + pad])


def _set_equal_3d(ax, pts: np.ndarray) -> None:
    """Equal metric aspect on a 3D axis around the points ``[P,3]``."""
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-6) * 1.05
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def _label_plane(ax, up: Axis) -> None:
    a, b = _plane(up)
    ax.set_xlabel(f"{'xyz'[a]} (m)")
    ax.set_ylabel(f"{'xyz'[b]} (m)")
    ax.set_aspect("equal", adjustable="box")


def _segments3d(ax, a: np.ndarray, b: np.ndarray, colors, lw: float = 1.0, alpha: float = 1.0):
    segs = np.stack([a, b], axis=1)
    lc = Line3DCollection(segs, colors=colors, linewidths=lw, alpha=alpha)
    ax.add_collection3d(lc)
    return lc


def _load_json(obj) -> dict:
    if isinstance(obj, Mapping):
        return dict(obj)
    if isinstance(obj, (str, os.PathLike)):
        with open(obj) as f:
            return json.load(f)
    raise TypeError(f"viz: expected a dict or a path to a JSON file, got {type(obj).__name__}")


# ----------------------------------------------------------------------------------------------- rig
def plot_rig(
    rig,
    *,
    test=None,
    points=None,
    highlight: Sequence[int] | None = None,
    frustum_depth: float | None = None,
    max_points: int = 5000,
    labels: bool = True,
    title: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """The camera rig in 3D: each camera's centre, its viewing frustum and optionally the scene points.

    Args:
        rig: a CameraRig (``Ks`` [C,3,3] px, ``viewmats`` [C,4,4] world->camera, ``width``/``height`` px), drawn
            in blue (the input / train cameras).
        test: optional second CameraRig drawn in red (the held-out test cameras).
        points: optional ``[N,3]`` metres, world (e.g. ``gaussians.means_numpy()``), drawn as a point cloud
            (a fixed random subset of at most ``max_points``).
        highlight: indices into ``rig`` drawn in orange (e.g. the camera of a later plot).
        frustum_depth: frustum length in metres; default 15 % of the extent of the cameras and points.
        labels: write each camera's name beside its centre.
    """
    fig = fig or new_figure(6.4, 5.6)
    ax = fig.add_subplot(projection="3d")
    rigs = [(rig, "tab:blue")] + ([(test, "tab:red")] if test is not None else [])
    centres_of = [np.asarray(r.centers, np.float64).reshape(-1, 3) for r, _ in rigs]
    allpts = list(centres_of)
    P = None
    if points is not None:
        P = _np(points, np.float64).reshape(-1, 3)
        P = P[_subsample(len(P), max_points)]
        allpts.append(P)
    span = np.concatenate(allpts)
    extent = float(np.ptp(span, axis=0).max()) if len(span) > 1 else 1.0
    d = frustum_depth if frustum_depth is not None else 0.15 * max(extent, 1e-3)
    hl = set(int(i) for i in (highlight or ()))
    for k, ((r, colour), centres) in enumerate(zip(rigs, centres_of)):
        _draw_frustums(ax, r, centres, colour, d, hl if k == 0 else set(), labels, "train" if k == 0 else "test")
    if P is not None and len(P):
        ax.scatter(*P.T, s=1, c="0.3", alpha=0.4, depthshade=False)
    _set_equal_3d(ax, span)
    if test is not None:
        ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title or f"camera rig: {len(rig)} cameras, {rig.width}x{rig.height} px")
    return fig


def _draw_frustums(ax, r, centres: np.ndarray, colour, d: float, highlight: set, labels: bool, kind: str) -> None:
    """Rig ``r``'s cameras on the 3D axis ``ax``: each frustum (centre to the image corners at depth ``d`` metres, and
    the image rectangle there), the centres (``centres`` [C,3] m) as dots labelled ``kind`` in the legend, the
    cameras of ``highlight`` in orange, the names beside the centres with ``labels``."""
    Ks = np.asarray(r.Ks, np.float64)
    c2w = np.linalg.inv(np.asarray(r.viewmats, np.float64)) if len(Ks) else np.zeros((0, 4, 4))
    W, H = r.width, r.height
    corners_px = np.array([[0, 0, 1], [W, 0, 1], [W, H, 1], [0, H, 1]], np.float64)
    cols = ["tab:orange" if i in highlight else colour for i in range(len(Ks))]
    for i in range(len(Ks)):
        rays = (np.linalg.inv(Ks[i]) @ corners_px.T).T * d  # camera frame, at depth d
        world = (c2w[i, :3, :3] @ rays.T).T + centres[i]
        _segments3d(ax, np.repeat(centres[i][None], 4, 0), world, cols[i], lw=0.8)
        _segments3d(ax, world, np.roll(world, -1, axis=0), cols[i], lw=0.8)
        if labels and len(r.names) == len(Ks):
            ax.text(*centres[i], f" {r.names[i]}", fontsize=6, color=cols[i])
    if len(Ks):
        ax.scatter(*centres.T, s=12, c=cols, depthshade=False, label=kind + f" ({len(Ks)})")


# ----------------------------------------------------------------------------------------------- 2-D MVs
def plot_motion_vectors(
    frame_motion,
    image=None,
    *,
    min_magnitude: float = 0.0,
    max_arrows: int | None = 3000,
    arrow_scale: float = 1.0,
    image_alpha: float = 0.55,
    title: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """One camera's codec motion vectors over its decoded image, as arrows coloured by magnitude.

    Each arrow starts at the block's source pixel in frame t-1 (``src``) and ends at its destination in frame t
    (``dst``): it shows where the content moved (the codec's vector is the backward one, dst -> src).

    Args:
        frame_motion: a ``FrameMotion`` (``dst``/``src`` float32 [M,2] continuous pixels, ``size`` int32 [M,2]
            block w,h px, ``image`` uint8 [H,W,3] or None, ``index``, ``kind``).
        image: uint8 [H,W,3] (or float [0,1]) drawn below the arrows; default ``frame_motion.image``.
        min_magnitude: blocks moving less than this many pixels are drawn as dots only.
        max_arrows: at most this many arrows (a fixed random subset), None for all.
        arrow_scale: arrows are drawn ``arrow_scale`` times their length (1 = true pixel length).
        image_alpha: opacity of the image under the arrows (dimmed so that the arrows stand out).
    """
    dst = _np(frame_motion.dst, np.float64).reshape(-1, 2)
    src = _np(frame_motion.src, np.float64).reshape(-1, 2)
    img = image if image is not None else getattr(frame_motion, "image", None)
    img = _np(img)
    fig = fig or new_figure(7.0, 4.6)
    ax = fig.add_subplot()
    if img is not None:
        H, W = img.shape[:2]
        ax.imshow(img, extent=(0, W, H, 0), interpolation="nearest", alpha=image_alpha)
    else:
        ext = np.concatenate([dst, src]) if len(dst) else np.ones((1, 2))
        W, H = float(np.ceil(ext[:, 0].max())), float(np.ceil(ext[:, 1].max()))
        ax.set_facecolor("0.92")
    mag, moving = _draw_block_motion(
        fig, ax, dst, src, min_magnitude=min_magnitude, max_arrows=max_arrows, arrow_scale=arrow_scale
    )
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    kind = getattr(frame_motion, "kind", "?")
    idx = getattr(frame_motion, "index", "?")
    med = float(np.median(mag[moving])) if moving.any() else 0.0
    ax.set_title(
        title
        or f"frame {idx} ({kind}): {len(dst)} blocks, {int(moving.sum())} moving, median {med:.2f} px"
        + (f", arrows x{arrow_scale:g}" if arrow_scale != 1 else "")
    )
    return fig


def _draw_block_motion(
    fig, ax, dst: np.ndarray, src: np.ndarray, *, min_magnitude: float, max_arrows: int | None, arrow_scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Arrows src -> dst coloured by |motion| (px) for the blocks moving more than ``min_magnitude``, dots for the
    others; returns (|motion| [M], moving bool [M])."""
    mv = dst - src
    mag = np.linalg.norm(mv, axis=1)
    moving = mag > min_magnitude
    sel = np.flatnonzero(moving)[_subsample(int(moving.sum()), max_arrows)]
    if len(sel):
        norm = Normalize(0.0, max(float(mag[sel].max()), 1e-6))
        q = ax.quiver(
            src[sel, 0],
            src[sel, 1],
            arrow_scale * mv[sel, 0],
            arrow_scale * mv[sel, 1],
            mag[sel],
            cmap="plasma",
            norm=norm,
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.005,
            edgecolor="k",
            linewidth=0.3,
        )
        fig.colorbar(q, ax=ax, label="|motion| (px)", shrink=0.8)
    still = np.flatnonzero(~moving)
    if len(still):
        still = still[_subsample(len(still), max_arrows)]
        ax.scatter(dst[still, 0], dst[still, 1], s=1, c="white", alpha=0.5, linewidths=0)
    return mag, moving


# ----------------------------------------------------------------------------------------------- 3-D correspondences
def plot_correspondences(
    p_s,
    p_d,
    cam,
    *,
    rig=None,
    view: Literal["3d", "top"] = "3d",
    up: Axis = "z",
    max_points: int | None = 4000,
    arrow_scale: float = 1.0,
    camera_names: Sequence[str] | None = None,
    bounds=None,
    title: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """The lifted 3D correspondences p_s -> p_d, one segment each, coloured by the camera that produced it.

    Args:
        p_s, p_d: ``[P,3]`` metres, world: positions at t-1 and t (``MotionUpdater.correspondences()``).
        cam: ``[P]`` int camera index of each correspondence.
        rig: optional CameraRig, to mark the camera centres and name the cameras in the legend.
        view: "3d" or "top" (projection onto the plane normal to ``up``).
        max_points: at most this many correspondences (fixed random subset), None for all.
        arrow_scale: segments drawn ``arrow_scale`` times their length (displacements are often millimetres).
        bounds: optional ``[2,3]`` box (metres, see :func:`bounds_of`): only correspondences whose p_d lies inside
            are drawn (the counts in the legend and title are of all of them).
    """
    p_s = _np(p_s, np.float64).reshape(-1, 3)
    p_d = _np(p_d, np.float64).reshape(-1, 3)
    cam = _np(cam, np.int64).reshape(-1)
    if not (len(p_s) == len(p_d) == len(cam)):
        raise ValueError(f"plot_correspondences: p_s {p_s.shape}, p_d {p_d.shape} and cam {cam.shape} disagree")
    inside = np.flatnonzero(_inside(p_d, bounds))
    sel = inside[_subsample(len(inside), max_points)]
    a, b, c = p_s[sel], p_d[sel], cam[sel]
    tip = a + arrow_scale * (b - a)
    names = camera_names or (tuple(rig.names) if rig is not None else None)
    cams = np.unique(cam)
    cmap = ListedColormap(_tab_colours(max(len(cams), 1)))
    colour_of = {int(k): cmap(i) for i, k in enumerate(cams)}
    cols = [colour_of[int(k)] for k in c]
    fig = fig or new_figure(6.4, 5.4)
    if view not in ("3d", "top"):
        raise ValueError(f"plot_correspondences: view must be '3d' or 'top', got {view!r}")
    ax = _draw_segments(fig, view, up, a, tip, cols, rig.centers if rig is not None and bounds is None else None)
    _camera_legend(ax, cams, cam, colour_of, names)
    disp = np.linalg.norm(p_d - p_s, axis=1)
    med = float(np.median(disp)) * 1e3 if len(disp) else 0.0
    ax.set_title(
        title
        or f"{len(p_s)} correspondences from {len(cams)} cameras, median |p_d - p_s| {med:.2f} mm"
        + (f", drawn x{arrow_scale:g}" if arrow_scale != 1 else ""),
        fontsize=9,
    )
    return fig


def _camera_legend(ax, cams: np.ndarray, cam: np.ndarray, colour_of: dict, names) -> None:
    """The legend of :func:`plot_correspondences`: one line per camera (the first 12 of ``cams``), in its colour, with
    its name (``names``, else "cam k") and how many of the correspondences ``cam`` [P] it produced."""
    handles = [
        Line2D(
            [],
            [],
            color=colour_of[int(k)],
            lw=2,
            label=(names[int(k)] if names is not None and int(k) < len(names) else f"cam {int(k)}")
            + f" ({int((cam == k).sum())})",
        )
        for k in cams[:12]
    ]
    if handles:
        ax.legend(handles=handles, fontsize=6, loc="upper left", title="camera (count)", title_fontsize=6)


def _draw_segments(fig, view: str, up: Axis, a: np.ndarray, tip: np.ndarray, cols, centers):
    """Segments a -> tip (one colour each) with a dot at the tip, in 3D or in the top view; the camera centres as
    black triangles when given. Returns the axis."""
    if view == "3d":
        ax = fig.add_subplot(projection="3d")
        if len(a):
            _segments3d(ax, a, tip, cols, lw=0.8)
            ax.scatter(*tip.T, s=2, c=cols, depthshade=False)
        pts = [a, tip]
        if centers is not None:
            cen = np.asarray(centers)
            ax.scatter(*cen.T, marker="^", s=25, c="k", depthshade=False)
            pts.append(cen)
        _set_equal_3d(ax, np.concatenate(pts) if len(a) or centers is not None else np.zeros((1, 3)))
        return ax
    i, j = _plane(up)
    ax = fig.add_subplot()
    if len(a):
        ax.add_collection(LineCollection(np.stack([a[:, [i, j]], tip[:, [i, j]]], 1), colors=cols, linewidths=0.8))
        ax.scatter(tip[:, i], tip[:, j], s=2, c=cols)
    if centers is not None:
        cen = np.asarray(centers)
        ax.scatter(cen[:, i], cen[:, j], marker="^", s=25, c="k")
    ax.autoscale_view()
    _label_plane(ax, up)
    return ax


def _tab_colours(n: int):
    base = colormaps["tab10" if n <= 10 else "tab20"]
    return [base(i % base.N) for i in range(n)]


# ----------------------------------------------------------------------------------------------- voxel field
def voxel_displacements(field) -> np.ndarray:
    """``[V,3]`` metres: how each voxel's transform moves its own centre, ``R c + t - c``.

    ``field`` is a VoxelField (``centers`` [V,3] m, ``R`` [V,3,3], ``t`` [V,3] m, world: p_d = R p_s + t).
    """
    c = _centers(field)
    R = _np(field.R, np.float64).reshape(-1, 3, 3)
    t = _np(field.t, np.float64).reshape(-1, 3)
    return np.einsum("vij,vj->vi", R, c) + t - c


def _centers(field) -> np.ndarray:
    c = getattr(field, "centers", None)
    if c is None:
        c = field.centres
    return _np(c, np.float64).reshape(-1, 3)


_COLOR_BY = {
    "rho": ("fit residual rho (mm)", 1e3, "viridis"),
    "eta": ("inlier ratio eta", 1.0, "plasma"),
    "count": ("correspondences", 1.0, "cividis"),
    "n_cams": ("cameras", 1.0, "plasma"),
    "motion": ("|R c + t - c| (mm)", 1e3, "viridis"),
}


def voxel_values(field, color_by: Literal["rho", "eta", "count", "n_cams", "motion"] = "rho") -> np.ndarray:
    """``[V]`` float64: what :func:`plot_voxel_field` colours each voxel of one field by, in the colour bar's units
    (``rho`` and ``motion`` in mm, the others as stored; ``motion`` is ``|R c + t - c|``,
    :func:`voxel_displacements`)."""
    if color_by not in _COLOR_BY:
        raise ValueError(f"voxel_values: color_by must be one of {sorted(_COLOR_BY)}, got {color_by!r}")
    unit = _COLOR_BY[color_by][1]
    if color_by == "motion":
        return np.linalg.norm(voxel_displacements(field), axis=1) * unit
    return _np(getattr(field, color_by), np.float64).reshape(-1) * unit


def _value_norm(values: np.ndarray) -> Normalize:
    """The colour scale of :func:`plot_voxel_field` over the valid voxels' values (a unit span when they agree)."""
    v = np.asarray(values, np.float64)
    if not len(v):
        return Normalize(0.0, 1.0)
    lo, hi = float(v.min()), float(v.max())
    return Normalize(lo, hi if hi > lo else lo + 1)


def voxel_colours(
    field, color_by: Literal["rho", "eta", "count", "n_cams", "motion"] = "rho"
) -> tuple[np.ndarray, tuple[float, float], str]:
    """The colours :func:`plot_voxel_field` gives the voxels of one field, for other renderers (the browser viewer).

    Returns ``(rgb [V,3] float in [0,1], (vmin, vmax), label)``: valid voxels on the figure's colour map over the
    valid voxels' range of :func:`voxel_values`, invalid ones grey; the range and colour-bar label of that scale.
    """
    val = voxel_values(field, color_by)  # checks color_by
    label, _, cmap = _COLOR_BY[color_by]
    valid = _np(field.valid, bool).reshape(-1)
    norm = _value_norm(val[valid])
    rgb = np.tile(np.asarray(INVALID_GREY, np.float64), (len(val), 1))
    if valid.any():
        rgb[valid] = colormaps[cmap](norm(val[valid]))[:, :3]
    return rgb, (float(norm.vmin), float(norm.vmax)), label


def camera_colours(n: int) -> np.ndarray:
    """``[n,3]`` RGB in [0,1]: one distinct colour per camera index (tab10, tab20 past ten cameras), the palette the
    figures here use for cameras."""
    return np.asarray(_tab_colours(max(int(n), 1)), np.float64)[: int(n), :3]


def plot_voxel_field(
    field,
    *,
    color_by: Literal["rho", "eta", "count", "n_cams", "motion"] = "rho",
    view: Literal["3d", "top"] = "3d",
    up: Axis = "z",
    arrow_scale: float | Literal["auto"] = "auto",
    show_invalid: bool = True,
    bounds=None,
    title: str | None = None,
    panel_titles: Sequence[str] | None = None,
    value_range: tuple[float, float] | None = None,
    fig: Figure | None = None,
) -> Figure:
    """The voxel motion field of one or several scales: voxel centres with their displacement arrows.

    Valid voxels (Eq. 9) are coloured by ``color_by``: circles where the voxel moves, squares where it is valid but
    keeps the identity (``moving`` False: its fit is not significant); invalid ones are grey (their fits are unused).

    Args:
        field: a VoxelField, or a sequence of them (one panel per scale, side by side). A VoxelField has
            ``centers`` [V,3] m, ``R`` [V,3,3], ``t`` [V,3] m, ``rho`` [V] m, ``eta`` [V] in [0,1], ``count`` [V],
            ``n_cams`` [V], ``valid`` bool [V], optionally ``moving`` bool [V] (valid and significantly moving),
            ``scale`` (voxel edge, m): what ``MotionUpdater.voxel_field(i)`` returns.
        color_by: "rho" (RMS fit residual, shown in mm), "eta" (inlier ratio), "count" (correspondences),
            "n_cams" (distinct cameras) or "motion" (length of the centre's displacement, mm).
        view: "3d", or "top" (projection onto the plane normal to ``up``).
        arrow_scale: arrows are drawn ``arrow_scale`` times the true displacement; "auto" makes the longest
            valid arrow of each panel as long as that panel's voxel edge. The factor is written in the title.
        show_invalid: draw the invalid voxels (grey dots) too.
        bounds: optional ``[2,3]`` box (metres, see :func:`bounds_of`): only voxels whose centre lies inside are
            drawn (the counts in the titles are of all of them).
        panel_titles: one title per panel, each followed by the arrow factor (e.g. "true motion", "recovered").
        value_range: (low, high) of the colour scale, in the colour bar's units, shared by every panel (default: each
            panel spans its valid voxels' values); values beyond it saturate.
    """
    fields = list(field) if isinstance(field, (list, tuple)) else [field]
    if color_by not in _COLOR_BY:
        raise ValueError(f"plot_voxel_field: color_by must be one of {sorted(_COLOR_BY)}, got {color_by!r}")
    if view not in ("3d", "top"):
        raise ValueError(f"plot_voxel_field: view must be '3d' or 'top', got {view!r}")
    n = len(fields)
    fig = fig or new_figure(4.6 * n + 0.6, 4.4)
    label, _, cmap = _COLOR_BY[color_by]
    for k, f in enumerate(fields):
        v = _voxel_panel_data(f, color_by, cmap, arrow_scale, bounds, value_range)
        if view == "3d":
            ax, sc = _voxel_panel_3d(fig.add_subplot(1, n, k + 1, projection="3d"), v, show_invalid)
        else:
            ax, sc = _voxel_panel_top(fig.add_subplot(1, n, k + 1), v, show_invalid, up)
        if v.valid.any():
            fig.colorbar(sc, ax=ax, label=label, shrink=0.7, pad=0.12 if view == "3d" else 0.02)
        if k == 0:
            _voxel_legend(ax)
        ax.set_title(
            _voxel_panel_title(f, v, panel_titles[k] if panel_titles is not None else None, title, n), fontsize=9
        )
    if title and n > 1:
        fig.suptitle(title)
    return fig


def _voxel_legend(ax) -> None:
    """The marker legend of :func:`plot_voxel_field`'s first panel: valid moving, valid static, invalid."""
    ax.legend(
        handles=[
            Line2D([], [], ls="", marker="o", mfc="w", mec="k", label="valid, moving"),
            Line2D([], [], ls="", marker="s", mfc="w", mec="k", label="valid, static (identity)"),
            Line2D([], [], ls="", marker="o", mfc=INVALID_GREY, mec=INVALID_GREY, ms=4, label="invalid"),
        ],
        fontsize=6,
        loc="upper left",
    )


def _voxel_panel_title(f, v, panel_title: str | None, title: str | None, n: int) -> str:
    """The title of a :func:`plot_voxel_field` panel (one of ``n``): its ``panel_title`` with the edge and the arrow
    factor; else the figure's ``title`` when it is the only panel; else the edge, valid (and moving) voxels of all of
    ``f`` and the arrow factor of the panel data ``v``."""
    if panel_title is not None:
        return f"{panel_title} (s = {v.s:.3g} m, arrows x{v.k_arrow:.3g})"
    if title and n == 1:
        return title
    mv = getattr(f, "moving", None)
    moving = f", {int(np.sum(mv))} moving" if mv is not None else ""
    return f"s = {v.s:.3g} m: {int(v.valid_all.sum())}/{len(v.valid_all)} valid{moving}, arrows x{v.k_arrow:.3g}"


def true_voxel_field(field, means_from, means_to, *, min_motion: float = 1e-3):
    """The true motion field on the voxels of ``field`` (synthetic scenes): for each voxel, the mean true displacement
    ``means_to - means_from`` of the Gaussians whose ``means_from`` lie in its cell (the cube of edge ``field.scale``
    about its centre), as a field :func:`plot_voxel_field` draws beside the recovered one.

    Args:
        field: a VoxelField (``centers`` [V,3] m, ``scale`` m).
        means_from, means_to: [N,3] m, the Gaussians at the field's reference (the keyframe for the anchored update)
            and at frame t (the ground truth).
        min_motion: m; a voxel is ``moving`` when its mean displacement is longer.
    Returns:
        a field with ``centers``, ``R`` (identity), ``t`` (the mean displacement), ``count`` (Gaussians in the cell),
        ``valid`` (the cell holds some), ``moving``, ``rho`` = 0, ``eta`` = 1, ``n_cams`` = 0 and ``scale``.
    """
    c = _centers(field)
    s = float(field.scale)
    a = np.asarray(means_from, np.float64).reshape(-1, 3)
    d = np.asarray(means_to, np.float64).reshape(-1, 3) - a
    V = len(c)
    t = np.zeros((V, 3))
    count = np.zeros(V, np.int64)
    if V and len(a):
        # the centres lie on a grid of pitch s: a Gaussian is in the voxel whose grid index it rounds to
        origin = c[0]
        index = {tuple(k): i for i, k in enumerate(np.round((c - origin) / s).astype(np.int64).tolist())}
        for j, k in enumerate(np.floor((a - origin) / s + 0.5).astype(np.int64).tolist()):
            i = index.get(tuple(k))
            if i is not None:
                t[i] += d[j]
                count[i] += 1
        t[count > 0] /= count[count > 0, None]
    valid = count > 0
    return SimpleNamespace(
        centers=c,
        R=np.broadcast_to(np.eye(3), (V, 3, 3)).copy(),
        t=t,
        count=count,
        valid=valid,
        moving=valid & (np.linalg.norm(t, axis=1) > min_motion),
        rho=np.zeros(V),
        eta=np.ones(V),
        n_cams=np.zeros(V),
        scale=s,
    )


def visible_arrow_scale(
    fields, *, share: float = 0.9, edges: float = 1.0, view_share: float = 0.06, bounds=None
) -> float:
    """An arrow factor for :func:`plot_voxel_field` that makes the arrows visible: the ``share`` quantile of the
    moving voxels' displacement (over every field, inside ``bounds``) is drawn as long as the larger of ``edges``
    voxel edges and ``view_share`` of the drawn extent (the larger side of ``bounds``, else of the voxel centres),
    so that neither one large outlier nor a wide view shrinks every arrow to a dot (what "auto", the longest arrow
    one voxel edge, does on a scene metres wide)."""
    fields = list(fields) if isinstance(fields, (list, tuple)) else [fields]
    lengths, edge = [], min(float(f.scale) for f in fields)
    for f in fields:
        keep = _inside(_centers(f), bounds)
        mv = getattr(f, "moving", None)
        sel = keep & (_np(mv, bool).reshape(-1) if mv is not None else _np(f.valid, bool).reshape(-1))
        lengths.append(np.linalg.norm(voxel_displacements(f)[sel], axis=1))
    L = np.concatenate(lengths) if lengths else np.zeros(0)
    L = L[L > 0]
    if bounds is not None:
        b = np.asarray(bounds, np.float64).reshape(2, 3)
        extent = float(np.max(b[1] - b[0]))
    else:
        c = np.concatenate([_centers(f) for f in fields])
        extent = float(np.ptp(c, axis=0).max()) if len(c) else 0.0
    target = max(edges * edge, view_share * extent)
    return float(target / np.quantile(L, share)) if L.size else 1.0


def _voxel_panel_data(f, color_by: str, cmap: str, arrow_scale, bounds, value_range=None):
    """What one panel of :func:`plot_voxel_field` draws: the voxels inside ``bounds`` (centres ``c``, displacements
    ``d``, ``valid``; of the valid ones ``moving_v`` and the values ``vv`` with their ``norm``, colour map ``cm`` and
    colours ``cols``), the arrow factor ``k_arrow`` and tips ``tip``, the edge ``s`` and ``valid_all`` (all voxels)."""
    c_all = _centers(f)
    valid_all = _np(f.valid, bool).reshape(-1)
    keep = _inside(c_all, bounds)
    c = c_all[keep]
    d = voxel_displacements(f)[keep]
    valid = valid_all[keep]
    mv_all = getattr(f, "moving", None)
    moving_v = (_np(mv_all, bool).reshape(-1)[keep] if mv_all is not None else valid)[valid]  # [valid] bool
    val = voxel_values(f, color_by)[keep]
    s = float(f.scale)
    dl = np.linalg.norm(d[valid], axis=1) if valid.any() else np.zeros(0)
    if arrow_scale == "auto":
        k_arrow = s / float(dl.max()) if len(dl) and dl.max() > 0 else 1.0
    else:
        k_arrow = float(arrow_scale)
    vv = val[valid]
    norm = _value_norm(vv) if value_range is None else Normalize(float(value_range[0]), float(value_range[1]))
    cm = colormaps[cmap]
    return SimpleNamespace(
        c=c,
        d=d,
        valid=valid,
        valid_all=valid_all,
        moving_v=moving_v,
        vv=vv,
        s=s,
        k_arrow=k_arrow,
        tip=c + k_arrow * d,
        norm=norm,
        cm=cm,
        cols=cm(norm(vv)),
    )


def _voxel_panel_3d(ax, v, show_invalid: bool):
    """A 3D panel of :func:`plot_voxel_field`: invalid voxels grey, valid ones with their arrows (circles moving,
    squares static). Returns (axis, the last scatter, for the colour bar)."""
    c, valid, sc = v.c, v.valid, None
    inv = ~valid
    if show_invalid and inv.any():
        ax.scatter(*c[inv].T, s=3, c=[INVALID_GREY], alpha=0.35, depthshade=False)
    if valid.any():
        _segments3d(ax, c[valid], v.tip[valid], v.cols, lw=1.2)
        cv = c[valid]
        for sel_m, marker in ((v.moving_v, "o"), (~v.moving_v, "s")):
            if sel_m.any():
                sc = ax.scatter(
                    *cv[sel_m].T,
                    s=14,
                    c=v.vv[sel_m],
                    cmap=v.cm,
                    norm=v.norm,
                    marker=marker,
                    depthshade=False,
                    edgecolors="k",
                    linewidths=0.3,
                )
    pts = np.concatenate([c, v.tip[valid]]) if len(c) else np.zeros((1, 3))
    _set_equal_3d(ax, pts)
    return ax, sc


def _voxel_panel_top(ax, v, show_invalid: bool, up: Axis):
    """A top-view panel of :func:`plot_voxel_field` (projection onto the plane normal to ``up``, low voxels drawn
    first). Returns (axis, the last scatter, for the colour bar)."""
    c, valid, s, sc = v.c, v.valid, v.s, None
    inv = ~valid
    i, j = _plane(up)
    if show_invalid and inv.any():
        ax.scatter(c[inv, i], c[inv, j], s=4, c=[INVALID_GREY], alpha=0.4, linewidths=0)
    if valid.any():
        order = np.argsort(c[valid][:, 3 - i - j])  # draw low voxels first
        cv, dv, mo = c[valid][order], v.d[valid][order], v.moving_v[order]
        ax.quiver(
            cv[:, i],
            cv[:, j],
            v.k_arrow * dv[:, i],
            v.k_arrow * dv[:, j],
            color=v.cols[order],
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.004,
        )
        for sel_m, marker in ((mo, "o"), (~mo, "s")):
            if sel_m.any():
                sc = ax.scatter(
                    cv[sel_m, i],
                    cv[sel_m, j],
                    s=16,
                    c=v.vv[order][sel_m],
                    cmap=v.cm,
                    norm=v.norm,
                    marker=marker,
                    edgecolors="k",
                    linewidths=0.3,
                )
    if len(c):
        ax.set_xlim(c[:, i].min() - s, c[:, i].max() + s)
        ax.set_ylim(c[:, j].min() - s, c[:, j].max() + s)
    _label_plane(ax, up)
    return ax, sc


# ----------------------------------------------------------------------------------------------- selection
def plot_scale_selection(
    means,
    selections: Mapping[str, np.ndarray],
    scales: Sequence[float],
    *,
    up: Axis = "z",
    max_points: int | None = 1500,
    bounds=None,
    title: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """Which voxel scale each Gaussian chose, one top-view panel per selection rule (e.g. FF, FR, IR), with a bar
    chart of how many Gaussians took each scale.

    Args:
        means: ``[N,3]`` metres, world: the Gaussians' centres at t-1 (where the selection was made).
        selections: rule name -> int ``[N]`` index into ``scales`` of the chosen scale, -1 where no scale was valid
            (``MotionUpdater.selected_scale()`` of an updater run with that rule).
        scales: the voxel edges, metres, in the config's order (s1 > s2 > ...).
        max_points: at most this many Gaussians drawn per panel (a fixed random subset); the bars count all.
        bounds: optional ``[2,3]`` box (metres, see :func:`bounds_of`): only Gaussians inside are drawn.
    """
    means = _np(means, np.float64).reshape(-1, 3)
    scales = [float(s) for s in scales]
    L = len(scales)
    if L > len(_SCALE_COLOURS):
        raise ValueError(f"plot_scale_selection: at most {len(_SCALE_COLOURS)} scales, got {L}")
    rules = list(selections)
    n = len(rules)
    fig = fig or new_figure(3.0 * n + 0.6, 4.8)
    gs = fig.add_gridspec(2, n, height_ratios=[3, 1.2])
    cmap = ListedColormap([INVALID_GREY] + _SCALE_COLOURS[:L])
    norm = BoundaryNorm(np.arange(-1.5, L + 0.5), cmap.N)
    inside = np.flatnonzero(_inside(means, bounds))
    sel_pts = inside[_subsample(len(inside), max_points)]
    i, j = _plane(up)
    counts_all = {}
    for k, rule in enumerate(rules):
        s = _np(selections[rule], np.int64).reshape(-1)
        if len(s) != len(means):
            raise ValueError(
                f"plot_scale_selection: selection '{rule}' has {len(s)} entries for {len(means)} Gaussians"
            )
        if s.max(initial=-1) >= L or s.min(initial=0) < -1:
            raise ValueError(f"plot_scale_selection: selection '{rule}' has indices outside -1..{L - 1}")
        ax = fig.add_subplot(gs[0, k])
        m, ss = means[sel_pts], s[sel_pts]
        order = np.argsort(m[:, 3 - i - j])
        ax.scatter(m[order, i], m[order, j], c=ss[order], cmap=cmap, norm=norm, s=3, linewidths=0)
        _label_plane(ax, up)
        ax.set_title(f"{rule.upper()}: {int((s >= 0).sum())}/{len(s)} with a valid scale", fontsize=9)
        counts_all[rule] = np.array([(s == q).sum() for q in range(-1, L)])
    _selection_bars(fig.add_subplot(gs[1, :]), counts_all, scales)
    if title:
        fig.suptitle(title)
    return fig


def _selection_bars(bar_ax, counts_all: Mapping[str, np.ndarray], scales: list[float]) -> None:
    """The bar chart under :func:`plot_scale_selection`'s panels: per rule, the Gaussians that took each scale (or
    none)."""
    rules, L = list(counts_all), len(scales)
    n = len(rules)
    width = 0.8 / max(n, 1)
    x = np.arange(L + 1)
    for k, rule in enumerate(rules):
        xs = x + (k - (n - 1) / 2) * width
        bar_ax.bar(xs, counts_all[rule], width, color=[INVALID_GREY] + _SCALE_COLOURS[:L], edgecolor="k", linewidth=0.5)
        for xi, h in zip(xs, counts_all[rule]):
            bar_ax.text(xi, h, rule.upper(), ha="center", va="bottom", fontsize=7)
    bar_ax.set_xticks(x, ["none valid"] + [f"s{q + 1} = {s:.3g} m" for q, s in enumerate(scales)])
    bar_ax.set_ylabel("Gaussians")
    bar_ax.margins(y=0.15)


# ----------------------------------------------------------------------------------------------- moved Gaussians
def plot_gaussian_motion(
    before,
    after,
    *,
    truth=None,
    up: Axis = "z",
    max_arrows: int | None = 3000,
    min_motion: float = 1e-4,
    arrow_scale: float = 1.0,
    bounds=None,
    title: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """How the update moved the Gaussians (top view: arrows before -> after coloured by distance, the true motion as
    black arrows beneath), and, when the true positions are known, the motion error of the Gaussians that truly
    moved, before and after the update.

    Args:
        before, after: ``[N,3]`` metres, the centres at t-1 and after the update to t.
        truth: optional ``[N,3]`` metres, the true centres at t (synthetic scenes).
        min_motion: metres; Gaussians the update moved less than this are grey dots, and only Gaussians whose true
            motion exceeds it enter the error panel.
        arrow_scale: arrows drawn ``arrow_scale`` times the displacement.
        bounds: optional ``[2,3]`` box (metres, see :func:`bounds_of`): only Gaussians inside are drawn in the
            top view (the error panel counts all).
    """
    b = _np(before, np.float64).reshape(-1, 3)
    a = _np(after, np.float64).reshape(-1, 3)
    d = a - b
    dist = np.linalg.norm(d, axis=1)
    t = _np(truth, np.float64).reshape(-1, 3) if truth is not None else None
    ncol = 2 if t is not None else 1
    fig = fig or new_figure(4.8 * ncol + 0.6, 4.2)
    ax = fig.add_subplot(1, ncol, 1)
    i, j = _plane(up)
    inside = _inside(b, bounds)
    moved = dist > min_motion
    still = ~moved & inside
    ax.scatter(b[still, i], b[still, j], s=1, c=[INVALID_GREY], linewidths=0)
    if t is not None:
        _true_motion_arrows(ax, b, t - b, inside, (i, j), min_motion, max_arrows, arrow_scale)
    sel = np.flatnonzero(moved & inside)
    sel = sel[_subsample(len(sel), max_arrows)]
    q = _top_arrows(ax, b[sel], arrow_scale * d[sel], (i, j), dist[sel] * 1e3, cmap="viridis", width=0.003)
    if q is not None:
        fig.colorbar(q, ax=ax, label="moved by the update (mm)", shrink=0.8)
    _label_plane(ax, up)
    ax.set_title(
        f"{int(moved.sum())}/{len(b)} Gaussians moved, max {dist.max(initial=0) * 1e3:.1f} mm"
        + (f", arrows x{arrow_scale:g}" if arrow_scale != 1 else "")
        + ("; true motion in black" if t is not None else ""),
        fontsize=8,
    )
    if t is not None:
        _motion_error_histogram(fig.add_subplot(1, ncol, 2), b, a, t, min_motion)
    if title:
        fig.suptitle(title)
    return fig


def _true_motion_arrows(ax, b, td, inside, plane, min_motion: float, max_arrows: int | None, arrow_scale: float):
    """The true motion ``td`` [N,3] m of the Gaussians at ``b`` [N,3] m as faint black arrows in the top view, for
    those ``inside`` the bounds that truly move more than ``min_motion`` m (at most ``max_arrows``)."""
    true_moving = np.flatnonzero((np.linalg.norm(td, axis=1) > min_motion) & inside)
    true_moving = true_moving[_subsample(len(true_moving), max_arrows)]
    _top_arrows(ax, b[true_moving], arrow_scale * td[true_moving], plane, color="k", alpha=0.35, width=0.002)


def _top_arrows(ax, start: np.ndarray, vec: np.ndarray, plane: tuple[int, int], *values, **style):
    """Arrows from ``start`` [K,3] along ``vec`` [K,3] (metres, already scaled) in the top view of the world axes
    ``plane``, at their true length in axis units, optionally coloured by ``values`` [K]; returns the quiver (None
    when K = 0: nothing is drawn)."""
    if not len(start):
        return None
    i, j = plane
    return ax.quiver(
        start[:, i], start[:, j], vec[:, i], vec[:, j], *values, angles="xy", scale_units="xy", scale=1.0, **style
    )


def _motion_error_histogram(ax2, b: np.ndarray, a: np.ndarray, t: np.ndarray, min_motion: float) -> None:
    """The error panel of :func:`plot_gaussian_motion`: for the Gaussians whose true motion exceeds ``min_motion``,
    the distance to the true centre without the update and after it (mm), and the share of their motion recovered."""
    d, td = a - b, t - b
    tn = np.linalg.norm(td, axis=1)
    mv = tn > min_motion
    if mv.any():
        e0 = tn[mv] * 1e3
        e1 = np.linalg.norm(a[mv] - t[mv], axis=1) * 1e3
        share = float(np.sum(np.einsum("ij,ij->i", d[mv], td[mv])) / np.sum(tn[mv] ** 2))
        bins = np.linspace(0, max(float(np.percentile(np.concatenate([e0, e1]), 99.5)), 1e-3), 30)
        ax2.hist(e0, bins=bins, alpha=0.6, label=f"static (no update): mean {e0.mean():.2f} mm")
        ax2.hist(e1, bins=bins, alpha=0.6, label=f"after the update: mean {e1.mean():.2f} mm")
        ax2.legend(fontsize=7)
        ax2.set_title(
            f"{int(mv.sum())} Gaussians truly moved; the update recovered {100 * share:.0f} % of their motion",
            fontsize=8,
        )
    else:
        ax2.set_title("no Gaussian truly moved", fontsize=8)
    ax2.set_xlabel("distance to the true centre (mm)")
    ax2.set_ylabel("Gaussians")


# ----------------------------------------------------------------------------------------------- images
def plot_images(
    images: Sequence,
    titles: Sequence[str] | None = None,
    *,
    ncols: int | None = None,
    width: float = 2.4,
    title: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """A grid of images (uint8 [H,W,3], float RGB in [0,1] or a float [H,W] map drawn with a colour bar)."""
    imgs = [_np(im) for im in images]
    n = len(imgs)
    ncols = ncols or min(n, 4)
    nrows = int(np.ceil(n / max(ncols, 1)))
    h0 = imgs[0].shape[0] / imgs[0].shape[1] if n else 1.0
    fig = fig or new_figure(width * ncols, width * h0 * nrows + 0.5 * nrows)
    for k, im in enumerate(imgs):
        ax = fig.add_subplot(nrows, ncols, k + 1)
        if im.ndim == 2:
            m = ax.imshow(im, cmap="magma")
            fig.colorbar(m, ax=ax, shrink=0.7)
        else:
            ax.imshow(np.clip(im, 0, 1) if im.dtype != np.uint8 else im)
        ax.set_axis_off()
        if titles is not None and k < len(titles):
            ax.set_title(titles[k], fontsize=8)
    if title:
        fig.suptitle(title)
    return fig


# ----------------------------------------------------------------------------------------------- Kabsch precision
def plot_kabsch_precision(
    errors: Mapping[str, Mapping[str, np.ndarray]],
    *,
    quantity: str = "rotation error (rad)",
    floor: float = 1e-16,
    title: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """Error distributions of Kabsch solvers on named test cases: one group per case, one box per solver path.

    Args:
        errors: case name -> {path name (e.g. "float32", "float64") -> [T] errors of T trials}.
        quantity: the y-axis label (what the errors measure, with its unit).
        floor: errors are clipped below at this value so that exact results show on the log axis.
    """
    cases = list(errors)
    paths = sorted({p for c in cases for p in errors[c]})
    fig = fig or new_figure(max(6.0, 1.5 * len(cases) + 1.5), 4.2)
    ax = fig.add_subplot()
    w = 0.8 / max(len(paths), 1)
    cols = _tab_colours(max(len(paths), 1))
    for k, p in enumerate(paths):
        data, pos = [], []
        for ci, c in enumerate(cases):
            if p in errors[c]:
                data.append(np.maximum(np.asarray(errors[c][p], np.float64).reshape(-1), floor))
                pos.append(ci + (k - (len(paths) - 1) / 2) * w)
        if data:
            bp = ax.boxplot(data, positions=pos, widths=w * 0.9, patch_artist=True, whis=(0, 100), manage_ticks=False)
            for patch in bp["boxes"]:
                patch.set_facecolor(cols[k])
                patch.set_alpha(0.7)
            ax.plot([], [], color=cols[k], lw=6, alpha=0.7, label=p)
    ax.set_yscale("log")
    ax.set_xticks(range(len(cases)), cases, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel(quantity)
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", which="major", alpha=0.3)
    ax.set_title(title or "Kabsch precision per case (whiskers: min..max)", fontsize=9)
    return fig


# ----------------------------------------------------------------------------------------------- GOP and Pareto
# The figures `codgs-warp run` and the bench write (gop_psnr_ssim.png, the Pareto PNG), shown as they are in the
# notebooks.
METHOD_STYLE = {
    "codec": {"color": "#d62728", "label": "codec MVs (CoDGS)", "marker": "o"},
    **{name: dict(cls.style) for name, cls in BASELINE_REGISTRY.items()},
}
"""Colour, label and marker per method: the codec's, and each baseline's ``Baseline.style``."""

_OWN_GROUP = tuple(b for b in BASELINE_REGISTRY if b not in (FLOOR, CEILING))
"""Baselines drawn as operating points of their own group in the Pareto plot (not as reference levels)."""


def _series(values) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)


def plot_gop(metrics, *, title: str | None = None, path: str | os.PathLike | None = None) -> Figure:
    """PSNR / SSIM over the frames for every method, and the gain over ``static`` when it ran (the layout of the
    paper's figure 3): the figure ``codgs-warp run`` writes as ``gop_psnr_ssim.png``.

    The curves join the P-frames of each GOP; the I-frames (where every method is reset to the keyframe, and scores
    far higher) are hollow markers with a dotted vertical line ("I-frame (keyframe)" in the legend), and the axis
    range follows the P-frames so that the I-frames do not flatten the curves: an I-frame point above it sits on the
    top edge with its value written beside it. A reference curve far off the others' range (the oracle's) is left
    out and its mean over the P-frames written in the corner.

    Args:
        metrics: the ``metrics.json`` dict of a run (or its path): ``{"methods": {name: {"psnr": [T], "ssim": [T]}},
            ...}``, optionally ``"kinds"`` [T] ("I" / "P") and ``"frame_indices"``.
        title: figure title (default: the dataset name when present).
        path: if given, the figure is also written there as PNG (:func:`save_figure`).
    Returns:
        a Figure with 2 axes (PSNR, SSIM) or 4 (plus Delta PSNR, Delta SSIM over static).
    """
    metrics = _load_json(metrics)
    methods = metrics.get("methods") or {}
    if not methods:
        raise ValueError("plot_gop: the metrics hold no method")
    T = max(len(m.get("psnr", [])) for m in methods.values())
    x = np.asarray(metrics.get("frame_indices") or list(range(T)), dtype=np.float64)[:T]
    kinds = list(metrics.get("kinds") or [])[:T]
    is_i = np.array([k == "I" for k in kinds] + [False] * (T - len(kinds)), dtype=bool)
    has_static = FLOOR in methods
    ncols = 2 if has_static and len(methods) > 1 else 1
    fig = new_figure(5.0 * ncols, 6.5)
    axes = fig.subplots(2, ncols, squeeze=False)
    for row, key, unit in ((0, "psnr", "PSNR (dB)"), (1, "ssim", "SSIM")):
        series = {name: _series(m.get(key, [])) for name, m in methods.items()}
        _draw_gop_axis(axes[row, 0], x, is_i, series, sign="")
        axes[row, 0].set_ylabel(unit)
        if ncols == 2:
            base = series[FLOOR]
            deltas = {}
            for name, y in series.items():
                if name == FLOOR:
                    continue
                n = min(len(y), len(base))
                deltas[name] = y[:n] - base[:n]
            _draw_gop_axis(axes[row, 1], x, is_i, deltas, sign="+", around_zero=True)
            axes[row, 1].axhline(0.0, color="k", lw=0.8)
            axes[row, 1].set_ylabel(f"Δ{unit.split()[0]} over static")
    _mark_i_frames(axes, x[is_i])
    fig.suptitle(title if title is not None else str(metrics.get("dataset", "")))
    if path is not None:
        save_figure(fig, path)
    return fig


def _mark_i_frames(axes, x_i: np.ndarray) -> None:
    """The GOP figure's common decoration: a dotted line at every I-frame, a grid, integer frame ticks, "frame" under
    the bottom row, and in the first panel the legend of every curve drawn on any panel."""
    for ax in axes.ravel():
        first = ax is axes[0, 0]
        for xi in x_i:
            ax.axvline(xi, color="k", ls=":", lw=0.8, label="I-frame (keyframe)" if first else None)
            first = False
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for ax in axes[-1]:
        ax.set_xlabel("frame")
    # one legend for every panel: a curve drawn on some panel only (the oracle, off the PSNR axis but on the SSIM
    # one) still gets its entry
    handles, labels = [], []
    for ax in axes.ravel():
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    axes[0, 0].legend(handles, labels, fontsize=8)


def _draw_gop_axis(
    ax, x: np.ndarray, is_i: np.ndarray, series: Mapping[str, np.ndarray], *, sign: str, around_zero: bool = False
) -> None:
    """One panel of :func:`plot_gop`: P-frame curves per GOP, I-frames as hollow markers, the range from the
    P-frames."""
    p_mask = ~is_i
    has_p = bool(p_mask[: max((len(y) for y in series.values()), default=0)].any())
    on_p = {k: (v[p_mask[: len(v)]] if has_p else v) for k, v in series.items()}
    off = _off_axis(on_p, around_zero=around_zero)
    shown = {k: v for k, v in series.items() if k not in off}
    vals = np.concatenate([v for v in on_p.values() if v.size] + [np.zeros(1)] * around_zero) if on_p else np.zeros(0)
    vals = (
        np.concatenate([on_p[k] for k in shown if on_p[k].size] + ([np.zeros(1)] if around_zero else []))
        if shown
        else vals
    )
    vals = vals[np.isfinite(vals)]
    for name, y in shown.items():
        style = METHOD_STYLE.get(name, {"label": name})
        n = len(y)
        line = y.copy()
        if has_p:
            line[is_i[:n]] = np.nan  # break the curve at the I-frames: each GOP's P-frames join
        ax.plot(x[:n], line, marker=style.get("marker", "."), ms=3, color=style.get("color"), label=style["label"])
        ii = np.flatnonzero(is_i[:n] & np.isfinite(y))
        if has_p and ii.size:
            ax.plot(
                x[ii], y[ii], ls="none", marker=style.get("marker", "o"), ms=5, mfc="none", color=style.get("color")
            )
    if vals.size:
        lo, hi = float(vals.min()), float(vals.max())
        pad = max(0.08 * (hi - lo), 1e-3 * max(abs(hi), 1.0), 1e-6)
        lo, hi = lo - pad, hi + pad
        ax.set_ylim(lo, hi)
        if has_p:  # I-frame points outside the P-frames' range: on the edge, value written beside
            notes = {}
            for _name, y in shown.items():
                for i in np.flatnonzero(is_i[: len(y)] & np.isfinite(y)):
                    if y[i] > hi or y[i] < lo:
                        notes.setdefault(int(i), []).append(y[i])
            for i, v in notes.items():
                edge = hi if v[0] > hi else lo
                ax.plot([x[i]], [edge], ls="none", marker="^" if edge == hi else "v", ms=6, color="k", clip_on=False)
                ax.annotate(
                    f"I {np.mean(v):{sign}.3g}",
                    (x[i], edge),
                    xytext=(3, -9 if edge == hi else 3),
                    textcoords="offset points",
                    fontsize=7,
                )
    _note_off_axis(ax, {n: on_p[n] for n in off}, sign)


def _off_axis(series: Mapping[str, np.ndarray], *, around_zero: bool = False) -> list[str]:
    """The reference curves ("oracle") so far from the others that drawing them would flatten the others: their
    range lies more than one span of the others beyond them (the others would get less than half of the axis).
    Only "oracle" is ever left out (it is an upper bound)."""
    if CEILING not in series or len(series) < 2:
        return []
    rest = np.concatenate([v for k, v in series.items() if k != CEILING] + ([np.zeros(1)] if around_zero else []))
    rest = rest[np.isfinite(rest)]
    o = series[CEILING]
    o = o[np.isfinite(o)]
    if rest.size == 0 or o.size == 0:
        return []
    lo, hi = rest.min(), rest.max()
    span = max(hi - lo, 1e-9)
    return [CEILING] if (o.max() > hi + span or o.min() < lo - span) else []


def _note_off_axis(ax, series: Mapping[str, np.ndarray], sign: str) -> None:
    """Write the mean of each left-out curve (its P-frame values, as the caller passes them) in the corner."""
    lines = []
    for name, y in series.items():
        y = y[np.isfinite(y)]
        if y.size:
            label = METHOD_STYLE.get(name, {"label": name})["label"]
            lines.append(f"{label}: {y.mean():{sign}.3g} on the P-frames (mean; off the axis)")
    if lines:
        ax.text(
            0.99,
            0.02,
            "\n".join(lines),
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=7,
            color=METHOD_STYLE[CEILING]["color"],
        )


def pareto_front(ms: Sequence[float], quality: Sequence[float]) -> list[int]:
    """Indices of the points not dominated by another (lower or equal ms and higher or equal quality, one strictly),
    sorted by ms. NaN points are never on the front."""
    ms = np.asarray(ms, dtype=np.float64)
    q = np.asarray(quality, dtype=np.float64)
    front = []
    for i in range(ms.size):
        if not (math.isfinite(ms[i]) and math.isfinite(q[i])):
            continue
        dominated = False
        for j in range(ms.size):
            if j == i or not (math.isfinite(ms[j]) and math.isfinite(q[j])):
                continue
            if ms[j] <= ms[i] and q[j] >= q[i] and (ms[j] < ms[i] or q[j] > q[i]):
                dominated = True
                break
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: (ms[i], -q[i]))


_REFERENCE_METHODS = (FLOOR, CEILING)


def plot_pareto(
    bench, *, x: str = "end_to_end_ms", y: str = "psnr", title: str | None = None, path: str | os.PathLike | None = None
) -> Figure:
    """The speed-accuracy trade of a benchmark: ms per frame against PSNR, one colour per row group (the presets,
    each swept knob), the Pareto front joined: the figure the bench writes beside its JSON.

    Args:
        bench: the JSON dict of the bench (or its path), or its list of rows: dicts with ``"label"``, ``x`` (ms per
            frame) and ``y`` (dB), optionally ``"group"``. Rows with ``"method"`` "static" or "oracle" are drawn as
            horizontal reference levels (no ms needed), not as operating points; "flow" rows are points of their own
            colour. The front joins the operating points.
        x, y: the row keys plotted (default end-to-end ms per frame and PSNR in dB).
        path: if given, the figure is also written there as PNG (:func:`save_figure`).
    Returns:
        a Figure with one axis.
    """
    rows = bench if isinstance(bench, (list, tuple)) else _load_json(bench)
    if isinstance(rows, Mapping):
        title = title if title is not None else str(rows.get("scene", ""))
        rows = rows.get("rows", [])
    rows = [r for r in rows if r.get(y) is not None and (r.get(x) is not None or r.get("method") in _REFERENCE_METHODS)]
    points = [r for r in rows if r.get("method") not in _REFERENCE_METHODS and r.get(x) is not None]
    if not points:
        raise ValueError(f"plot_pareto: no row has both '{x}' and '{y}'")
    fig = new_figure(7.0, 5.0)
    ax = fig.add_subplot(1, 1, 1)
    refs = [r for r in rows if r.get("method") in _REFERENCE_METHODS]
    _reference_levels(ax, refs, [float(r[y]) for r in points], y)
    _operating_points(ax, points, x, y)
    ax.set_xlabel("end-to-end ms per frame" if x == "end_to_end_ms" else x)
    ax.set_ylabel("PSNR (dB)" if y == "psnr" else y)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title)
    if path is not None:
        save_figure(fig, path)
    return fig


def _reference_levels(ax, refs, point_values: list[float], y: str) -> None:
    """Static and oracle as horizontal levels (not operating points); the y range spans the points and static, and
    a level far above it is written in the corner instead."""
    vals = point_values + [float(r[y]) for r in refs if r["method"] == FLOOR]
    lo, hi = min(vals), max(vals)
    pad = max(0.1 * (hi - lo), 0.05 * max(abs(hi), 1e-3) if hi == lo else 0.0, 1e-3)
    ylim = (lo - pad, hi + pad)
    notes = []
    for r in refs:
        style = METHOD_STYLE[r["method"]]
        v = float(r[y])
        if ylim[0] <= v <= ylim[1] + 2 * (ylim[1] - ylim[0]):
            ax.axhline(v, color=style["color"], ls="--", lw=1.0, label=f"{style['label']} ({v:.2f})")
            ylim = (ylim[0], max(ylim[1], v + pad))
        else:
            notes.append(f"{style['label']}: {v:.2f}, off the axis")
    ax.set_ylim(*ylim)
    if notes:
        ax.text(0.01, 0.99, "\n".join(notes), transform=ax.transAxes, va="top", fontsize=7)


def _operating_points(ax, points, x: str, y: str) -> None:
    """One scatter per row group (a baseline that is an operating point, the flow, in its own style), each point
    labelled, and the Pareto front as a step line."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in points:
        own = r.get("method") in _OWN_GROUP
        groups.setdefault(r["method"] if own else str(r.get("group", r.get("method", ""))), []).append(r)
    for gname, grows in groups.items():
        style = METHOD_STYLE[gname] if gname in _OWN_GROUP else {}
        ax.scatter(
            [float(r[x]) for r in grows],
            [float(r[y]) for r in grows],
            s=28,
            marker=style.get("marker", "o"),
            color=style.get("color"),
            label=(style.get("label") if gname in _OWN_GROUP else gname) or None,
            zorder=3,
        )
        for r in grows:
            ax.annotate(
                str(r.get("label", "")),
                (float(r[x]), float(r[y])),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
    xs = [float(r[x]) for r in points]
    ys = [float(r[y]) for r in points]
    front = pareto_front(xs, ys)
    if len(front) > 1:
        ax.step(
            [xs[i] for i in front],
            [ys[i] for i in front],
            where="post",
            color="k",
            lw=1.0,
            alpha=0.6,
            label="Pareto front",
        )


def save_figure(fig: Figure, path, *, dpi: int = 120) -> None:
    """Write a figure as PNG atomically (temporary file renamed into place)."""
    path = os.fspath(path)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)


def plot_stage_times(metrics, *, method: str = "codec", title: str | None = None, fig: Figure | None = None) -> Figure:
    """Where the time of each frame goes: stacked bars of the per-stage milliseconds of one method of a run.

    Args:
        metrics: the ``metrics.json`` dict of ``codgs-warp run`` (or its path); reads
            ``methods[method]["ms"][stage]`` ([F] ms per frame, stages ``decode``, ``depth``, ``lift``, ``voxels``,
            ``kabsch``, ``update``, ``render``, ...; the bars stack the stages ``end_to_end`` sums, those that never
            took time left out) and ``kinds`` ([F] "I" | "P", written under the bars).
        method: which method's timings ("codec", "static", "oracle", "flow").
    """
    m = _load_json(metrics)
    methods = m.get("methods") or {}
    if method not in methods:
        raise ValueError(f"plot_stage_times: no method {method!r} in the metrics (have {sorted(methods)})")
    ms = methods[method].get("ms") or {}
    stages = [s for s in END_TO_END_STAGES if s in ms and any(v for v in ms[s])]
    if not stages:
        raise ValueError(f"plot_stage_times: method {method!r} has no stage timings")
    F = max(len(ms[s]) for s in stages)
    x = np.asarray(m.get("frame_indices") or range(F))[:F]
    kinds = list(m.get("kinds") or [])[:F]
    fig = fig or new_figure(7.0, 3.8)
    ax = fig.add_subplot()
    bottom = np.zeros(F)
    cols = _tab_colours(len(stages))
    for k, s in enumerate(stages):
        v = np.array([np.nan if a is None else float(a) for a in ms[s]] + [0.0] * (F - len(ms[s])))
        v = np.nan_to_num(v)
        ax.bar(x, v, bottom=bottom, color=cols[k], label=s, width=0.8)
        bottom += v
    if kinds:
        ax.set_xticks(x, [f"{i}\n{k}" for i, k in zip(x, kinds)], fontsize=7)
    ax.set_xlabel("frame (kind)")
    ax.set_ylabel("ms")
    ax.legend(fontsize=7, ncols=min(len(stages), 5))
    ax.grid(alpha=0.3, axis="y")
    p = [i for i, k in enumerate(kinds) if k == "P"]
    mean_p = float(np.mean(bottom[p])) if p else float(np.mean(bottom))
    ax.set_title(
        title or f"{method}: {mean_p:.1f} ms per P-frame (sum of stages) on {m.get('device', '?')}", fontsize=9
    )
    return fig


def plot_motion_error(metrics, *, title: str | None = None, fig: Figure | None = None) -> Figure:
    """Distance of the Gaussians from their true positions over the frames of a run (synthetic scenes), per method:
    mean over all Gaussians, over those some train camera saw at frame 0, and over the rest (the far faces that no
    correspondence reaches), one panel each.

    Args:
        metrics: the ``metrics.json`` dict of ``codgs-warp run`` (or its path); reads ``methods[name]`` series
            ``motion_error_mm``, ``motion_error_seen_mm`` and ``motion_error_unseen_mm`` ([F] mm, null where absent)
            and ``frame_indices`` / ``kinds`` (I-frames dotted).
    """
    m = _load_json(metrics)
    methods = {k: v for k, v in (m.get("methods") or {}).items() if v.get("motion_error_mm")}
    if not methods:
        raise ValueError("plot_motion_error: no method has a motion error (a dataset without ground truth?)")
    panels = [
        ("motion_error_mm", "all Gaussians"),
        ("motion_error_seen_mm", "seen by a train camera"),
        ("motion_error_unseen_mm", "seen by none"),
    ]
    panels = [p for p in panels if any(v.get(p[0]) for v in methods.values())]
    fig = fig or new_figure(3.6 * len(panels) + 0.4, 3.4)
    kinds = list(m.get("kinds") or [])
    for k, (key, name) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        for meth, v in methods.items():
            y = np.array([np.nan if a is None else float(a) for a in v.get(key) or []])
            if not len(y):
                continue
            x = np.asarray(m.get("frame_indices") or range(len(y)))[: len(y)]
            st = METHOD_STYLE.get(meth, {"label": meth})
            ax.plot(x, y, marker=st.get("marker", "."), ms=3, color=st.get("color"), label=st["label"])
        for xi, kd in zip(np.asarray(m.get("frame_indices") or range(len(kinds))), kinds):
            if kd == "I":
                ax.axvline(xi, color="k", ls=":", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("frame")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.set_ylabel("mean distance to the true centre (mm)")
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig
