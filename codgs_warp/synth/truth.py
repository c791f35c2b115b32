"""Ground-truth image motion of a synthetic scene, to grade codec motion vectors against.

:func:`true_block_motion` gives, for each block of a :class:`~codgs_warp.codec.FrameMotion` of frame t, where the
surface seen in the block was in frame t-1: the median over the Gaussians that camera sees inside the block of
their projection at t-1 minus their projection at t (pixels, the same backward convention as ``src - dst``).
"""

from __future__ import annotations

import numpy as np

from .dataset import visible_mask
from .scene import SynthScene

__all__ = ["project", "true_block_motion"]


def project(rig, c: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (u, v) [M,2] and camera depth z [M] (metres) of world points [M,3] in camera c."""
    V, K = rig.viewmats[c], rig.Ks[c]
    p = np.asarray(points, dtype=np.float64) @ V[:3, :3].T + V[:3, 3]
    z = p[:, 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    uv = np.stack(
        [
            K[0, 0] * p[:, 0] / zs + K[0, 1] * p[:, 1] / zs + K[0, 2],
            K[1, 0] * p[:, 0] / zs + K[1, 1] * p[:, 1] / zs + K[1, 2],
        ],
        1,
    )
    return uv, z


def true_block_motion(
    scene: SynthScene,
    t: int,
    camera: int,
    dst: np.ndarray,
    size: np.ndarray,
    *,
    depth: np.ndarray,
    alpha: np.ndarray,
    min_gaussians: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """True backward image motion of the blocks of frame ``t`` (t >= 1) in camera ``camera`` (an index into
    ``scene.rig``).

    Args:
        dst: [M,2] block centres, continuous pixels; size: [M,2] block (width, height), pixels.
        depth, alpha: [H,W] a render of the ground truth of frame ``t`` for that camera (metres, opacity): they
            decide which Gaussians the camera sees.
        min_gaussians: a block needs this many visible Gaussian centres to get a motion.
    Returns:
        (motion [M,2] float32 pixels: median of proj_{t-1} - proj_t over the visible Gaussians in the block, NaN where
        fewer than ``min_gaussians``; count [M] int32 of those Gaussians).
    """
    if t < 1:
        raise ValueError(f"true_block_motion: frame {t} has no previous frame")
    rig = scene.rig
    m1, _ = scene.state(t)
    m0, _ = scene.state(t - 1)
    sub = rig.subset([camera])
    vis = visible_mask(m1, scene.scales, sub, np.asarray(depth)[None], np.asarray(alpha)[None])
    p1, _ = project(rig, camera, m1[vis])
    p0, _ = project(rig, camera, m0[vis])
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 2)
    size = np.asarray(size, dtype=np.float64).reshape(-1, 2)
    motion = np.full((dst.shape[0], 2), np.nan, np.float32)
    count = np.zeros(dst.shape[0], np.int32)
    if p1.shape[0] == 0 or dst.shape[0] == 0:
        return motion, count
    cells = _CellBuckets(p1, rig.width, rig.height)
    for b in range(dst.shape[0]):
        x0, y0 = dst[b] - size[b] / 2
        x1, y1 = dst[b] + size[b] / 2
        idx = cells.inside(x0, y0, x1, y1)
        count[b] = idx.size
        if idx.size >= min_gaussians:
            motion[b] = np.median(p0[idx] - p1[idx], axis=0)
    return motion, count


class _CellBuckets:
    """Projected points [M,2] (pixels) bucketed by ``cell`` x ``cell`` pixel cells of a ``width`` x ``height`` image,
    so that a block looks only at the points of its own cells."""

    def __init__(self, points: np.ndarray, width: int, height: int, cell: int = 8):
        self.points, self.cell = points, cell
        self.cx, self.cy = (width + cell - 1) // cell, (height + cell - 1) // cell
        ij = np.floor(points / cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.cx) & (ij[:, 1] >= 0) & (ij[:, 1] < self.cy)
        key = np.where(ok, ij[:, 1] * self.cx + ij[:, 0], -1)
        self.order = np.argsort(key, kind="stable")
        self.key_sorted = key[self.order]

    def inside(self, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        """Indices (int64, in cell then point order) of the points inside the pixel box [x0, x1) x [y0, y1)."""
        cell, cx, cy, order, key_sorted = self.cell, self.cx, self.cy, self.order, self.key_sorted
        cells = [
            j * cx + i
            for j in range(max(0, int(y0 // cell)), min(cy, int(np.ceil(y1 / cell))))
            for i in range(max(0, int(x0 // cell)), min(cx, int(np.ceil(x1 / cell))))
        ]
        idx = (
            np.concatenate(
                [order[np.searchsorted(key_sorted, k) : np.searchsorted(key_sorted, k, side="right")] for k in cells]
            )
            if cells
            else np.zeros(0, np.int64)
        )
        if idx.size:
            q = self.points[idx]
            idx = idx[(q[:, 0] >= x0) & (q[:, 0] < x1) & (q[:, 1] >= y0) & (q[:, 1] < y1)]
        return idx
