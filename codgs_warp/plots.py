"""Plots of a streaming run and of a benchmark, as plain functions returning a matplotlib ``Figure``.

* :func:`plot_gop` — PSNR and SSIM of every method over the frames of a run, and their gain over the static
  baseline (the layout of the paper's figure 3), from a ``metrics.json``-like dict.
* :func:`plot_pareto` — end-to-end ms per frame against PSNR for the rows of a benchmark, the Pareto front marked.

Nothing here draws on screen: the figures use the object-oriented API (no pyplot state), so they work headless.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

__all__ = ["plot_gop", "plot_pareto", "pareto_front", "save_figure", "METHOD_STYLE"]

METHOD_STYLE = {
    "codec": {"color": "#d62728", "label": "codec MVs (CoDGS)", "marker": "o"},
    "static": {"color": "#7f7f7f", "label": "static keyframe", "marker": "s"},
    "oracle": {"color": "#2ca02c", "label": "oracle (true motion)", "marker": "^"},
    "flow": {"color": "#1f77b4", "label": "optical flow (DIS)", "marker": "D"},
}


def _series(values) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)


def plot_gop(metrics: Mapping[str, Any], *, title: str | None = None) -> Figure:
    """PSNR / SSIM over the frames for every method, and the gain over ``static`` when it ran.

    The curves join the P-frames of each GOP; the I-frames (where every method is reset to the keyframe, and scores
    far higher) are hollow markers with a dotted vertical line ("I-frame (keyframe)" in the legend), and the axis
    range follows the P-frames so that the I-frames do not flatten the curves: an I-frame point above it sits on the
    top edge with its value written beside it. A reference curve far off the others' range (the oracle's) is left
    out and its mean over the P-frames written in the corner.

    Args:
        metrics: a dict shaped like ``metrics.json``: ``{"methods": {name: {"psnr": [T], "ssim": [T]}}, ...}``,
            optionally ``"kinds"`` [T] ("I" / "P") and ``"frame_indices"``.
        title: figure title (default: the dataset name when present).
    Returns:
        a Figure with 2 axes (PSNR, SSIM) or 4 (plus Delta PSNR, Delta SSIM over static).
    """
    methods = metrics.get("methods") or {}
    if not methods:
        raise ValueError("plot_gop: the metrics hold no method")
    T = max(len(m.get("psnr", [])) for m in methods.values())
    x = np.asarray(metrics.get("frame_indices") or list(range(T)), dtype=np.float64)[:T]
    kinds = list(metrics.get("kinds") or [])[:T]
    is_i = np.array([k == "I" for k in kinds] + [False] * (T - len(kinds)), dtype=bool)
    has_static = "static" in methods
    ncols = 2 if has_static and len(methods) > 1 else 1
    fig = Figure(figsize=(5.0 * ncols, 6.5), layout="constrained")
    axes = fig.subplots(2, ncols, squeeze=False)
    for row, key, unit in ((0, "psnr", "PSNR (dB)"), (1, "ssim", "SSIM")):
        series = {name: _series(m.get(key, [])) for name, m in methods.items()}
        _draw_gop_axis(axes[row, 0], x, is_i, series, sign="")
        axes[row, 0].set_ylabel(unit)
        if ncols == 2:
            base = series["static"]
            deltas = {}
            for name, y in series.items():
                if name == "static":
                    continue
                n = min(len(y), len(base))
                deltas[name] = y[:n] - base[:n]
            _draw_gop_axis(axes[row, 1], x, is_i, deltas, sign="+", around_zero=True)
            axes[row, 1].axhline(0.0, color="k", lw=0.8)
            axes[row, 1].set_ylabel(f"Δ{unit.split()[0]} over static")
    for ax in axes.ravel():
        first = ax is axes[0, 0]
        for xi in x[is_i]:
            ax.axvline(xi, color="k", ls=":", lw=0.8, label="I-frame (keyframe)" if first else None)
            first = False
        ax.grid(alpha=0.3)
    from matplotlib.ticker import MaxNLocator

    for ax in axes.ravel():
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for ax in axes[-1]:
        ax.set_xlabel("frame")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title if title is not None else str(metrics.get("dataset", "")))
    return fig


def _draw_gop_axis(ax, x: np.ndarray, is_i: np.ndarray, series: Mapping[str, np.ndarray], *, sign: str, around_zero: bool = False) -> None:
    """One panel of :func:`plot_gop`: P-frame curves per GOP, I-frames as hollow markers, the range from the P-frames."""
    p_mask = ~is_i
    has_p = bool(p_mask[: max((len(y) for y in series.values()), default=0)].any())
    on_p = {k: (v[p_mask[: len(v)]] if has_p else v) for k, v in series.items()}
    off = _off_axis(on_p, around_zero=around_zero)
    shown = {k: v for k, v in series.items() if k not in off}
    vals = np.concatenate([v for v in on_p.values() if v.size] + [np.zeros(1)] * around_zero) if on_p else np.zeros(0)
    vals = np.concatenate([on_p[k] for k in shown if on_p[k].size] + ([np.zeros(1)] if around_zero else [])) if shown else vals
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
            ax.plot(x[ii], y[ii], ls="none", marker=style.get("marker", "o"), ms=5, mfc="none", color=style.get("color"))
    if vals.size:
        lo, hi = float(vals.min()), float(vals.max())
        pad = max(0.08 * (hi - lo), 1e-3 * max(abs(hi), 1.0), 1e-6)
        lo, hi = lo - pad, hi + pad
        ax.set_ylim(lo, hi)
        if has_p:  # I-frame points outside the P-frames' range: on the edge, value written beside
            notes = {}
            for name, y in shown.items():
                for i in np.flatnonzero(is_i[: len(y)] & np.isfinite(y)):
                    if y[i] > hi or y[i] < lo:
                        notes.setdefault(int(i), []).append(y[i])
            for i, v in notes.items():
                edge = hi if v[0] > hi else lo
                ax.plot([x[i]], [edge], ls="none", marker="^" if edge == hi else "v", ms=6, color="k", clip_on=False)
                ax.annotate(f"I {np.mean(v):{sign}.3g}", (x[i], edge), xytext=(3, -9 if edge == hi else 3), textcoords="offset points", fontsize=7)
    _note_off_axis(ax, {n: on_p[n] for n in off}, sign)


def _off_axis(series: Mapping[str, np.ndarray], *, around_zero: bool = False) -> list[str]:
    """The reference curves ("oracle") so far from the others that drawing them would flatten the others: their
    range lies more than one span of the others beyond them (the others would get less than half of the axis).
    Only "oracle" is ever left out (it is an upper bound)."""
    if "oracle" not in series or len(series) < 2:
        return []
    rest = np.concatenate([v for k, v in series.items() if k != "oracle"] + ([np.zeros(1)] if around_zero else []))
    rest = rest[np.isfinite(rest)]
    o = series["oracle"]
    o = o[np.isfinite(o)]
    if rest.size == 0 or o.size == 0:
        return []
    lo, hi = rest.min(), rest.max()
    span = max(hi - lo, 1e-9)
    return ["oracle"] if (o.max() > hi + span or o.min() < lo - span) else []


def _note_off_axis(ax, series: Mapping[str, np.ndarray], sign: str) -> None:
    """Write the mean of each left-out curve (its P-frame values, as the caller passes them) in the corner."""
    lines = []
    for name, y in series.items():
        y = y[np.isfinite(y)]
        if y.size:
            label = METHOD_STYLE.get(name, {"label": name})["label"]
            lines.append(f"{label}: {y.mean():{sign}.3g} on the P-frames (mean; off the axis)")
    if lines:
        ax.text(0.99, 0.02, "\n".join(lines), transform=ax.transAxes, ha="right", va="bottom", fontsize=7, color=METHOD_STYLE["oracle"]["color"])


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


_REFERENCE_METHODS = ("static", "oracle")


def plot_pareto(rows: Sequence[Mapping[str, Any]] | Mapping[str, Any], *, x: str = "end_to_end_ms", y: str = "psnr", title: str | None = None) -> Figure:
    """Speed against quality for benchmark rows, Pareto front joined.

    Args:
        rows: a list of dicts with ``"label"``, ``x`` (ms per frame) and ``y`` (dB), optionally ``"group"`` (one
            colour per group, e.g. "preset" / "sweep:scales"); or a bench JSON dict with ``"rows"``. Rows with
            ``"method"`` "static" or "oracle" are drawn as horizontal reference levels (no ms needed), not as
            operating points; "flow" rows are points of their own colour. The front joins the operating points.
        x, y: the keys plotted.
    Returns:
        a Figure with one axis.
    """
    if isinstance(rows, Mapping):
        title = title if title is not None else str(rows.get("scene", ""))
        rows = rows.get("rows", [])
    rows = [r for r in rows if r.get(y) is not None and (r.get(x) is not None or r.get("method") in _REFERENCE_METHODS)]
    points = [r for r in rows if r.get("method") not in _REFERENCE_METHODS and r.get(x) is not None]
    if not points:
        raise ValueError(f"plot_pareto: no row has both '{x}' and '{y}'")
    fig = Figure(figsize=(7.0, 5.0), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    refs = [r for r in rows if r.get("method") in _REFERENCE_METHODS]
    vals = [float(r[y]) for r in points] + [float(r[y]) for r in refs if r["method"] == "static"]
    lo, hi = min(vals), max(vals)
    pad = max(0.1 * (hi - lo), 0.05 * max(abs(hi), 1e-3) if hi == lo else 0.0, 1e-3)
    ylim = (lo - pad, hi + pad)
    notes = []
    for r in refs:  # static and oracle: reference levels, not operating points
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
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in points:
        groups.setdefault(str(r.get("group", r.get("method", ""))) if r.get("method") != "flow" else "flow", []).append(r)
    for gname, grows in groups.items():
        style = METHOD_STYLE["flow"] if gname == "flow" else {}
        ax.scatter([float(r[x]) for r in grows], [float(r[y]) for r in grows], s=28, marker=style.get("marker", "o"), color=style.get("color"), label=(style.get("label") if gname == "flow" else gname) or None, zorder=3)
        for r in grows:
            ax.annotate(str(r.get("label", "")), (float(r[x]), float(r[y])), fontsize=7, xytext=(3, 3), textcoords="offset points")
    xs = [float(r[x]) for r in points]
    ys = [float(r[y]) for r in points]
    front = pareto_front(xs, ys)
    if len(front) > 1:
        ax.step([xs[i] for i in front], [ys[i] for i in front], where="post", color="k", lw=1.0, alpha=0.6, label="Pareto front")
    ax.set_xlabel("end-to-end ms per frame" if x == "end_to_end_ms" else x)
    ax.set_ylabel("PSNR (dB)" if y == "psnr" else y)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title)
    return fig


def save_figure(fig: Figure, path, *, dpi: int = 120) -> None:
    """Write a figure as PNG atomically (temporary file renamed into place)."""
    import os

    path = os.fspath(path)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)
