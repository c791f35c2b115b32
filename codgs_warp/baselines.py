"""The baselines a run measures the codec update against, in the same pass on the same frames:

* ``"static"`` — the keyframe frozen for the whole GOP (nothing to compute; :class:`StaticBaseline`);
* ``"oracle"`` — the true motion: the ground-truth state of every frame (synthetic datasets only),
  :func:`ground_truth_state` (:class:`OracleBaseline`);
* ``"flow"`` — dense optical flow (OpenCV DIS) between the decoded train-camera frames t and t-1, one
  ``FrameMotion`` per camera with one sample per :data:`FLOW_BLOCK` x :data:`FLOW_BLOCK` block
  (:class:`FlowEstimator`), lifted through the same ``MotionUpdater`` configuration as the codec's vectors
  (:class:`FlowBaseline`).

Each is a :class:`Baseline` in :data:`BASELINE_REGISTRY`: what it needs (ground truth, decoded pictures, an updater
of its own) are its class attributes, what it does per keyframe and frame its methods, which the stream calls for
every baseline of a run without knowing their names. A new baseline is a subclass registered with
:func:`register_baseline` (docs/EXTENDING.md).
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import ClassVar, Sequence

import numpy as np
import warp as wp

__all__ = [
    "Baseline",
    "StaticBaseline",
    "OracleBaseline",
    "FlowBaseline",
    "BASELINE_REGISTRY",
    "register_baseline",
    "METHODS",
    "BASELINES",
    "FLOOR",
    "CEILING",
    "FLOW_BLOCK",
    "DIS_PRESETS",
    "FlowEstimator",
    "flow_motions",
    "check_baselines",
    "ground_truth_state",
    "ground_truth_labels",
]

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
        import cv2  # deferred: --help imports this module; OpenCV loads with the flow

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
                self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="codgs-flow")
            return list(self._pool.map(lambda c: self._one(c, images_t[c], images_prev[c], index), jobs))
        return [self._one(c, images_t[c], images_prev[c], index) for c in jobs]

    def _one(self, cam: int, a, b, index: int):
        import cv2  # deferred: --help imports this module; OpenCV loads with the flow

        from .codec import FrameMotion  # deferred: --help imports this module; PyAV loads with the flow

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


class Baseline:
    """One baseline of a run: a method whose Gaussians start from every keyframe as the codec's do and are moved (or
    not) by its own rule, rendered and evaluated as the codec's.

    The stream (:class:`~codgs_warp.stream.StreamController`) makes one instance per baseline of the run and calls,
    in order: :meth:`build` (once, before the first frame), :meth:`start` (at every ``stream()``), :meth:`keyframe`
    (at every keyframe installed), per frame :meth:`gather` (the decoded frame), :meth:`truth` (where the stream
    read the frame's ground truth), :meth:`available`, :meth:`p_frame` (P-frames), then its render, and
    :meth:`close` at the end of a stream. The class attributes say what it needs.
    """

    name: ClassVar[str] = ""
    """The method name (``baselines=``, ``metrics.json`` ``methods``, the bench rows)."""
    needs_ground_truth: ClassVar[bool] = False
    """Only on datasets with ground truth; dropped from a run whose keyframe is not the ground truth's."""
    reads_pictures: ClassVar[bool] = False
    """The decoded pictures of the train cameras are needed (the reader decodes them to RGB)."""
    updated: ClassVar[bool] = False
    """A ``MotionUpdater`` moves its Gaussians (double-buffered by the stream, rolled back when not finite)."""
    style: ClassVar[dict] = {}
    """How the plots draw it: ``color``, ``label``, ``marker`` (``viz.METHOD_STYLE``)."""

    def __init__(self, stream):
        self.stream = stream

    def build(self) -> None:
        """Allocate what the baseline needs (after the stream's own building blocks)."""

    def start(self) -> None:
        """A new ``stream()`` begins: forget the previous one's frames."""

    def updaters(self) -> list:
        """The ``MotionUpdater`` objects of the baseline (their near plane follows the stream's)."""
        return []

    def keyframe(self, gaussians, images) -> None:
        """Keyframe ``gaussians`` is installed (``images``: its decoded train pictures, or None)."""

    def gather(self, frame) -> None:
        """Frame ``frame`` (a ``MultiViewFrame``) was decoded: keep what :meth:`p_frame` will read."""

    def truth(self, state, mf, decode_ms: float) -> None:
        """The frame's ground truth ((means [N,3], quats [N,4]) or None where unusable), read by the stream."""

    def available(self, gt_means) -> bool:
        """Whether the baseline has a value at this frame (``gt_means``: the frame's true means, or None)."""
        return True

    def p_frame(self, mf, t: int) -> None:
        """P-frame ``t``: move the baseline's Gaussians, recording its times in ``mf.ms``."""

    def finish_frame(self) -> None:
        """The frame is done (rendered): what :meth:`gather` kept becomes the previous frame's."""

    def close(self) -> None:
        """The stream ended: release threads or pools."""


BASELINE_REGISTRY: dict[str, type[Baseline]] = {}
"""The baselines by name, in the order runs list them."""


def register_baseline(cls: type[Baseline]) -> type[Baseline]:
    """Class decorator: add ``cls`` to :data:`BASELINE_REGISTRY` under ``cls.name`` (ValueError for a taken name)."""
    if not cls.name or cls.name in BASELINE_REGISTRY or cls.name == "codec":
        raise ValueError(f"register_baseline: the name {cls.name!r} is empty or taken")
    BASELINE_REGISTRY[cls.name] = cls
    return cls


@register_baseline
class StaticBaseline(Baseline):
    """The keyframe frozen for the whole GOP: nothing to compute, the floor every update is measured from."""

    name = "static"
    style = {"color": "#7f7f7f", "label": "static keyframe", "marker": "s"}


@register_baseline
class OracleBaseline(Baseline):
    """The true motion: the ground-truth state of every frame (synthetic datasets; :func:`ground_truth_state`), the
    ceiling of what any update of the keyframe's Gaussians can reach."""

    name = "oracle"
    needs_ground_truth = True
    style = {"color": "#2ca02c", "label": "oracle (true motion)", "marker": "^"}

    def truth(self, state, mf, decode_ms: float) -> None:
        """Move the oracle's Gaussians to the frame's ground truth (``update`` ms: the upload)."""
        st = self.stream
        ms = 0.0
        if state is not None:
            means, quats = state
            g = st.states[self.name]
            t0 = time.perf_counter()
            g.means.assign(wp.array(means, dtype=wp.vec3, device=st.device))
            g.quats.assign(wp.array(quats, dtype=wp.vec4, device=st.device))
            wp.synchronize_device(st.device)
            ms = (time.perf_counter() - t0) * 1000.0
        mf.ms.setdefault("decode", decode_ms)
        mf.ms["update"] = ms

    def available(self, gt_means) -> bool:
        """No usable ground truth at this frame (warned): no oracle value, not the keyframe's."""
        return gt_means is not None


@register_baseline
class FlowBaseline(Baseline):
    """Dense optical flow (:class:`FlowEstimator`, OpenCV DIS) between the decoded train pictures of frames t and t-1,
    lifted through a ``MotionUpdater`` of its own with the codec's configuration: the paper's open-loop comparison
    (its update never reads the pictures), unless the stream's ``flow_photo`` puts it through the same closed loop."""

    name = "flow"
    reads_pictures = True
    updated = True
    style = {"color": "#1f77b4", "label": "optical flow (DIS)", "marker": "D"}

    def __init__(self, stream):
        super().__init__(stream)
        self.updater = None
        self.estimator: FlowEstimator | None = None
        self.images: list | None = None
        self.previous: list | None = None

    def build(self) -> None:
        from .motion import MotionUpdater  # deferred: --help imports this module; the update loads with the flow

        st = self.stream
        # open loop: no photometric stage, and no re-choice of block vectors by the pictures (mv_refine refines the
        # codec's 16x16 block vectors; the flow's are per pixel, and this updater is given no pictures to read)
        cfg = st.config if st.flow_photo else st.config.with_(photo_iterations=0, mv_refine=0)
        self.updater = MotionUpdater(cfg, st.train, device=st.device, timing=True)

    def start(self) -> None:
        self.previous = None

    def updaters(self) -> list:
        return [self.updater] if self.updater is not None else []

    def keyframe(self, gaussians, images) -> None:
        # scene length scale, voxel grid origins and floor from this keyframe; the photometric refinement's reference
        # samples only where the flow runs the closed loop
        self.updater.set_keyframe(gaussians, images=images if self.stream.flow_photo else None)

    def gather(self, frame) -> None:
        # a camera that dropped out keeps its last picture (no flow from it)
        prev = self.previous or [None] * len(frame.motions)
        self.images = [m.image if m.image is not None else p for m, p in zip(frame.motions, prev)]

    def p_frame(self, mf, t: int) -> None:
        """DIS flow between this frame's and the previous frame's images, lifted through the baseline's updater
        (``flow`` ms, then the update's stages)."""
        st, images = self.stream, self.images
        if self.previous is None:
            raise ValueError(
                f"{getattr(st.dataset, 'root', 'dataset')}: the flow baseline has no previous frame at frame {t}"
            )
        t0 = time.perf_counter()
        if self.estimator is None:
            self.estimator = FlowEstimator(st.train.count, preset=st.flow_preset, threads=st.threads)
        live = [c for c, im in enumerate(images) if im is not None and self.previous[c] is not None]
        if len(live) == len(images):
            fm = self.estimator(images, self.previous, t)
        else:  # cameras without pictures (dropped out of the stream) give no vectors
            from .codec import FrameMotion  # deferred: --help imports this module; PyAV loads with the flow

            z = np.zeros((0, 2), np.float32)
            blank = np.zeros((st.train.height, st.train.width, 3), np.uint8)
            fm = self.estimator(
                [im if im is not None else blank for im in images],
                [im if im is not None else blank for im in self.previous],
                t,
            )
            fm = [
                f if c in live else FrameMotion(t, "P", z, z.copy(), np.zeros((0, 2), np.int32))
                for c, f in enumerate(fm)
            ]
        if st.flow_photo:  # the closed loop reads frame t's pictures (None for a dropped camera: it sits out)
            fm = [dataclasses.replace(m, image=images[c] if c in live else None) for c, m in enumerate(fm)]
        mf.ms["flow"] = (time.perf_counter() - t0) * 1000.0
        ms, mf.skipped, mf.stats = st.update_method(self.updater, self.name, fm, t)
        mf.ms.update(ms)

    def finish_frame(self) -> None:
        """The frame's pictures become the previous ones."""
        self.previous = self.images

    def close(self) -> None:
        if self.estimator is not None:
            self.estimator.close()
            self.estimator = None


FLOOR: str = StaticBaseline.name
"""The baseline every gain is measured from (``delta_*_vs_static`` in ``metrics.json``): the keyframe held still."""

CEILING: str = OracleBaseline.name
"""The baseline that bounds every update from above (``oracle_gain_share_*``): the true motion."""

BASELINES: tuple[str, ...] = tuple(BASELINE_REGISTRY)
"""The baselines a run can add (:data:`BASELINE_REGISTRY`'s names): static, oracle, flow."""

METHODS: tuple[str, ...] = ("codec",) + BASELINES
"""Every method a run can report: ``codec`` always, the others as baselines."""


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
