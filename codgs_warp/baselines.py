"""The baselines a run measures the codec update against, in the same pass on the same frames:

* ``"static"`` — the keyframe frozen for the whole GOP (nothing to compute);
* ``"oracle"`` — the true motion: the ground-truth state of every frame (synthetic datasets only),
  :func:`ground_truth_state`;
* ``"flow"`` — dense optical flow (OpenCV DIS) between the decoded train-camera frames t and t-1, one
  ``FrameMotion`` per camera with one sample per :data:`FLOW_BLOCK` x :data:`FLOW_BLOCK` block
  (:class:`FlowEstimator`), lifted through the same ``MotionUpdater`` configuration as the codec's vectors.
"""

from __future__ import annotations

import os
import warnings
from typing import Sequence

import numpy as np

__all__ = [
    "METHODS",
    "BASELINES",
    "FLOW_BLOCK",
    "DIS_PRESETS",
    "FlowEstimator",
    "flow_motions",
    "check_baselines",
    "ground_truth_state",
    "ground_truth_labels",
]

METHODS = ("codec", "static", "oracle", "flow")
"""Every method a run can report: ``codec`` always, the others as baselines."""

BASELINES = METHODS[1:]
"""The baselines a run can add: static, oracle, flow."""

FLOW_BLOCK = 4
"""Side of the blocks (pixels) at which the optical-flow baseline samples its dense flow."""


DIS_PRESETS = ("ultrafast", "fast", "medium")
"""The OpenCV DIS presets the flow baseline takes."""


class FlowEstimator:
    """Dense optical flow (OpenCV DIS) between consecutive decoded frames of every camera, as FrameMotion samples.

    One DIS object per camera (they are not thread-safe); cameras run in parallel on a thread pool (OpenCV
    releases the interpreter lock), as a client would run it.

    Args:
        cameras: number of cameras C.
        preset: DIS preset "ultrafast" | "fast" | "medium".
        block: block side, pixels: the flow is averaged over ``block`` x ``block`` blocks, one sample each.
        threads: worker threads (None: min(C, CPU count)).
    """

    def __init__(self, cameras: int, *, preset: str = "medium", block: int = FLOW_BLOCK, threads: int | None = None):
        import cv2

        if preset not in DIS_PRESETS:
            raise ValueError(
                f"optical flow baseline: unknown DIS preset {preset!r}; choose from {', '.join(DIS_PRESETS)}"
            )
        code = {
            "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
            "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
        }[preset]
        self._dis = [cv2.DISOpticalFlow_create(code) for _ in range(cameras)]
        self.block = int(block)
        self.threads = max(1, min(cameras, threads or os.cpu_count() or 1))
        self._pool = None

    def __call__(self, images_t: Sequence[np.ndarray], images_prev: Sequence[np.ndarray], index: int):
        """Flow from frame t to t-1 per camera -> list of ``codgs_warp.codec.FrameMotion`` (kind "P").

        For camera c the flow ``f`` with ``I_t(x) ~ I_{t-1}(x + f(x))`` is averaged per block; each block gives
        dst = the block centre in frame t, src = dst + mean flow (the codec's convention: src in frame t-1),
        size = (block, block). ``images_t`` / ``images_prev``: per camera uint8 [H,W,3] RGB.
        """
        if len(images_t) != len(self._dis) or len(images_prev) != len(self._dis):
            raise ValueError(
                f"optical flow baseline: {len(images_t)} / {len(images_prev)} images for {len(self._dis)} cameras"
            )
        jobs = list(range(len(self._dis)))
        if self.threads > 1:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="codgs-flow")
            return list(self._pool.map(lambda c: self._one(c, images_t[c], images_prev[c], index), jobs))
        return [self._one(c, images_t[c], images_prev[c], index) for c in jobs]

    def _one(self, cam: int, a, b, index: int):
        import cv2

        from .codec import FrameMotion

        if a is None or b is None:
            raise ValueError(f"optical flow baseline: camera {cam} has no decoded image at frame {index}")
        ga = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY)
        gb = cv2.cvtColor(np.ascontiguousarray(b), cv2.COLOR_RGB2GRAY)
        flow = self._dis[cam].calc(ga, gb, None)  # [H,W,2] (dx, dy): ga(x) ~ gb(x + flow)
        block = self.block
        H, W = ga.shape
        hb, wb = H // block, W // block
        f = flow[: hb * block, : wb * block].reshape(hb, block, wb, block, 2).mean(axis=(1, 3))
        jj, ii = np.meshgrid(np.arange(wb), np.arange(hb))
        dst = np.stack([jj * block + block / 2.0, ii * block + block / 2.0], -1).reshape(-1, 2).astype(np.float32)
        src = (dst + f.reshape(-1, 2)).astype(np.float32)
        size = np.full((dst.shape[0], 2), block, np.int32)
        return FrameMotion(index=index, kind="P", dst=dst, src=src, size=size)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def flow_motions(
    images_t: Sequence[np.ndarray],
    images_prev: Sequence[np.ndarray],
    index: int,
    *,
    block: int = FLOW_BLOCK,
    preset: str = "medium",
):
    """One-shot :class:`FlowEstimator` (single thread): per camera FrameMotion samples of the flow t -> t-1."""
    return FlowEstimator(len(images_t), preset=preset, block=block, threads=1)(images_t, images_prev, index)


def check_baselines(baselines: Sequence[str], *, where: str = "baselines") -> tuple[str, ...]:
    """The baseline names, stripped, empty ones dropped, duplicates removed (order kept); ValueError naming ``where``
    and the choices for an unknown one."""
    out = tuple(dict.fromkeys(b.strip() for b in baselines if b and b.strip()))
    for b in out:
        if b not in BASELINES:
            raise ValueError(f"{where}: unknown baseline {b!r}; choose from {', '.join(BASELINES)}")
    return out


def ground_truth_state(dataset, t: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The true state of frame ``t`` (means float32 [N,3], quats float32 [N,4], C-contiguous), or None (with a
    warning naming the file) where it holds NaN/Inf: that frame then has no motion error and no oracle value."""
    means, quats = dataset.ground_truth(t)
    means = np.ascontiguousarray(means, dtype=np.float32).reshape(-1, 3)
    quats = np.ascontiguousarray(quats, dtype=np.float32).reshape(-1, 4)
    bad = ~(np.isfinite(means).all(axis=1) & np.isfinite(quats).all(axis=1))
    if bad.any():
        root = getattr(dataset, "root", "dataset")
        src = (
            os.path.join(root, "gt", f"{t:06d}.npz")
            if getattr(dataset, "layout", None) == "synthetic"
            else f"{root}: ground truth"
        )
        warnings.warn(
            f"{src}: the ground truth of frame {t} has NaN/Inf in {int(bad.sum())} of {bad.size} Gaussians; "
            f"frame {t} is left out of the motion error and the oracle"
        )
        return None
    return means, quats


def ground_truth_labels(
    dataset, count: int, *, warn_mismatch: bool = True
) -> tuple[bool, np.ndarray | None, dict[str, np.ndarray] | None]:
    """What the ground truth of a synthetic dataset offers a keyframe of ``count`` Gaussians: (usable, visible bool [N]
    or None: seen by some train camera at frame 0, kinds {motion kind: bool [N]} or None, with "moving" = not
    "static" and "moving_seen" = moving, seen at frame 0 and not entering the view later). Not usable without ground
    truth, or (warned when ``warn_mismatch``) when its Gaussians are not the
    keyframe's: no motion error and no oracle then."""
    if not getattr(dataset, "has_ground_truth", False):
        return False, None, None
    root = getattr(dataset, "root", "dataset")
    gt_means, _ = dataset.ground_truth(0)
    if gt_means.shape[0] != count:
        if warn_mismatch:
            warnings.warn(
                f"{root}: the keyframe has {count} Gaussians but the ground truth {gt_means.shape[0]}: no motion "
                "error, no oracle"
            )
        return False, None, None
    vis = dataset.ground_truth_visible()
    visible = None if vis is None else np.asarray(vis, dtype=bool).reshape(-1)
    kinds = None
    if hasattr(dataset, "ground_truth_kinds"):
        try:
            kinds = {str(k): np.asarray(v, dtype=bool).reshape(-1) for k, v in dataset.ground_truth_kinds().items()}
            if "static" in kinds:
                kinds["moving"] = ~kinds["static"]  # every part that moves, for the share recovered
                if visible is not None and visible.shape == kinds["moving"].shape:
                    # what motion vectors can move at all: moving, seen at the keyframe, not entering the view later
                    kinds["moving_seen"] = kinds["moving"] & visible & ~kinds.get("entering", np.zeros_like(visible))
        except (OSError, ValueError) as e:
            warnings.warn(f"{root}: no motion-kind labels ({e}); motion error per kind not reported")
    return True, visible, kinds
