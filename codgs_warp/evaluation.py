"""The measuring side of a stream: its baselines, the ground truth, and the metrics of every method's render.

:class:`Evaluator` is the part of :class:`codgs_warp.stream.StreamController` that measures the codec update. It makes
the run's baselines (:mod:`codgs_warp.baselines`) and takes them through every keyframe and frame (step "baselines":
static, oracle and optical flow, in the same pass on the same frames, outside the codec loop's wall time), reads the
ground truth of synthetic datasets (its labels at every keyframe, :func:`~codgs_warp.baselines.ground_truth_labels`,
its state at every frame, :func:`~codgs_warp.baselines.ground_truth_state`), and computes the metrics (step
"evaluate", :mod:`codgs_warp.metrics`): PSNR and SSIM of every method's render of the test cameras against
``dataset.reference_images(t)``, and on synthetic datasets the motion error (mean, p95, mm) of all Gaussians, of those
seen by some train camera at frame 0, of the rest, and per motion kind.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from . import metrics as _metrics
from .baselines import BASELINE_REGISTRY, Baseline, ground_truth_labels, ground_truth_state
from .gaussians import Gaussians
from .results import MethodFrame
from .run_info import RunInfo

__all__ = ["Evaluator"]


class Evaluator:
    """The baselines, ground truth and metrics of one controller's runs.

    Args:
        stream: the :class:`~codgs_warp.stream.StreamController` (each :class:`~codgs_warp.baselines.Baseline` is
            made with it and reads its states, configuration and cameras).
        baselines: the baseline names of the run (checked), in order.
        record: the run's :class:`~codgs_warp.run_info.RunInfo` (the held-out cameras whose reference ends are
            noted there).
        evaluate: compute PSNR/SSIM/motion error (False: a timing run; the baselines still run).
    """

    def __init__(self, stream, baselines: tuple[str, ...], record: RunInfo, *, evaluate: bool = True):
        self.dataset = stream.dataset
        self.record = record
        self.evaluate = evaluate
        self.baselines = baselines
        """The baselines that take part (the oracle leaves when the keyframe is not the ground truth's)."""
        self.methods = ("codec",) + baselines
        """Every method of the run: the codec, then the baselines."""
        self.impls: dict[str, Baseline] = {b: BASELINE_REGISTRY[b](stream) for b in baselines}
        """Baseline name -> its :class:`~codgs_warp.baselines.Baseline` (those of :attr:`baselines` take part)."""
        self.gt_ok = False
        """Whether the ground truth describes the installed keyframe (the same Gaussians)."""
        self.visible: np.ndarray | None = None
        """bool [N]: the keyframe's Gaussians seen by some train camera at frame 0 (None without ground truth)."""
        self.kinds: dict[str, np.ndarray] | None = None
        """Motion kind -> bool [N] of the keyframe's Gaussians (None without labels)."""

    # ------------------------------------------------------------------ the baselines
    def active(self) -> list[Baseline]:
        """The :class:`~codgs_warp.baselines.Baseline` of every baseline of this run, in order."""
        return [self.impls[b] for b in self.baselines]

    def needs_truth(self) -> bool:
        """Whether a baseline of this run needs the ground truth (the oracle)."""
        return any(impl.needs_ground_truth for impl in self.active())

    def reads_pictures(self) -> bool:
        """Whether a baseline of this run reads the decoded train pictures (the reader then decodes them to RGB)."""
        return any(impl.reads_pictures for impl in self.active())

    def updated(self) -> list[str]:
        """The baselines a ``MotionUpdater`` moves (double-buffered by the stream, like the codec method)."""
        return [b for b in self.baselines if self.impls[b].updated]

    def updaters(self) -> list:
        """The baselines' own ``MotionUpdater`` objects (their near plane follows the stream's)."""
        return [up for impl in self.active() for up in impl.updaters()]

    def build(self) -> None:
        """Allocate every baseline's building blocks (after the stream's own)."""
        for impl in self.active():
            impl.build()

    def start(self) -> None:
        """A new stream begins: every baseline forgets the previous one's frames."""
        for impl in self.active():
            impl.start()

    def close(self) -> None:
        """The stream ended: every baseline releases its threads or pools."""
        for impl in self.impls.values():
            impl.close()

    def keyframe(self, g: Gaussians, images) -> None:
        """Keyframe ``g`` is installed (``images``: its decoded train pictures, or None): every baseline starts from it,
        and the ground truth's labels are checked against it (a mismatch is warned about when the truth is needed)."""
        for impl in self.active():
            impl.keyframe(g, images)
        self.gt_ok, self.visible, self.kinds = ground_truth_labels(
            self.dataset, g.count, warn_mismatch=self.needs_truth() or self.evaluate
        )

    def truth_unusable(self) -> bool:
        """Whether a baseline needs the ground truth and the installed keyframe is not the ground truth's."""
        return self.needs_truth() and not self.gt_ok

    def drop_truth_baselines(self) -> list[str]:
        """Remove the baselines that need ground truth (the oracle) from this run (the keyframe is not the ground
        truth's): no oracle row, rather than one that shows the keyframe under the oracle's name. Returns their
        names."""
        gone = [b for b in self.baselines if self.impls[b].needs_ground_truth]
        self.baselines = tuple(b for b in self.baselines if b not in gone)
        self.methods = ("codec",) + self.baselines
        return gone

    def run_baselines(
        self,
        frame,
        is_key: bool,
        mfs: dict[str, MethodFrame],
        renders: dict,
        decode_ms: float,
        states: dict[str, Gaussians],
        render: Callable[[Gaussians], tuple[np.ndarray | None, float]],
    ) -> np.ndarray | None:
        """Step "baselines": every baseline of the run sees the decoded frame and the ground truth, moves its Gaussians
        on a P-frame (the oracle to the truth, the flow update from the decoded images) and is rendered with
        ``render`` (``renders``, ``ms``; ``states``: method -> its current Gaussians). Returns the ground-truth means
        of the frame (float32 [N,3]; None where there are none)."""
        t, p_frame = int(frame.index), frame.kind == "P" and not is_key
        active = self.active()
        for impl in active:
            impl.gather(frame)
        gt_means = None
        if self.gt_ok and (self.evaluate or self.needs_truth()):
            state = ground_truth_state(self.dataset, t)
            gt_means = None if state is None else state[0]
            for impl in active:
                impl.truth(state, mfs[impl.name], decode_ms)
        for impl in active:
            b = impl.name
            if not impl.available(gt_means):
                continue
            if p_frame:
                mfs[b].ms["decode"] = decode_ms
                impl.p_frame(mfs[b], t)
            renders[b], mfs[b].ms["render"] = render(states[b])
        for impl in active:
            impl.finish_frame()
        return gt_means

    # ------------------------------------------------------------------ the metrics
    def evaluate_frame(
        self,
        t: int,
        mfs: dict[str, MethodFrame],
        renders: dict,
        gt_means: np.ndarray | None,
        states: dict[str, Gaussians],
    ) -> np.ndarray | None:
        """Step "evaluate": every rendered method's metrics against the reference images of frame ``t`` (and the
        ground truth ``gt_means``); returns the references (uint8 [C_test,H,W,3], or None)."""
        if not self.evaluate:
            return None
        ref = self.dataset.reference_images(t)
        ref = None if ref is None else np.asarray(ref)
        missing = list(getattr(self.dataset, "missing_references", lambda t: ())(t))
        self.record.end_test_cameras(missing, t)
        for m in self.methods:
            if m in renders:
                self.evaluate_method(mfs[m], states[m], renders[m], ref, gt_means, missing)
        return ref

    def evaluate_method(
        self,
        mf: MethodFrame,
        g: Gaussians,
        rgb: np.ndarray,
        ref: np.ndarray | None,
        gt_means: np.ndarray | None,
        missing: Sequence[int] = (),
    ) -> None:
        """One method's metrics at one frame into ``mf``: PSNR/SSIM of its render ``rgb`` (float32 [C_test,H,W,3] in
        [0,1]) against ``ref`` (uint8, same shape; the cameras in ``missing`` have no reference and no value), and its
        motion error against ``gt_means`` (float32 [N,3]) where there is ground truth."""
        if ref is not None:
            self._image_metrics(mf, rgb, ref, missing)
        if gt_means is not None:
            self._motion_error(mf, g.means_numpy(), gt_means)

    def _image_metrics(self, mf: MethodFrame, rgb: np.ndarray, ref: np.ndarray, missing: Sequence[int]) -> None:
        """PSNR and SSIM per held-out camera (None where its reference ended) and their means (the PSNR mean over the
        finite values: inf when every camera's render is exact)."""
        if ref.shape != rgb.shape:
            raise ValueError(
                f"{getattr(self.dataset, 'root', 'dataset')}: reference images have shape {ref.shape}, renders "
                f"{rgb.shape}"
            )
        have = [c for c in range(ref.shape[0]) if c not in set(missing)]  # cameras whose reference ended have no value
        p = np.full(ref.shape[0], np.nan)
        s = np.full(ref.shape[0], np.nan)
        if have:
            p[have] = np.atleast_1d(_metrics.psnr(rgb[have], ref[have]))
            s[have] = np.atleast_1d(_metrics.ssim(rgb[have], ref[have]))
        mf.psnr_per_camera = [float(v) if c in have else None for c, v in enumerate(p)]
        mf.ssim_per_camera = [float(v) if c in have else None for c, v in enumerate(s)]
        ph = p[have]
        finite = ph[np.isfinite(ph)]
        mf.psnr = float(finite.mean()) if finite.size else (math.inf if ph.size else math.nan)
        mf.ssim = float(s[have].mean()) if have else math.nan

    def _motion_error(self, mf: MethodFrame, means: np.ndarray, gt_means: np.ndarray) -> None:
        """Motion error (mean and p95, mm) of the Gaussians ``means`` (float32 [N,3]) against the ground truth: of all,
        of those seen at frame 0 and the rest, and the mean per motion kind."""
        mf.motion_error_mm, mf.motion_error_p95_mm = _metrics.motion_error_mm(means, gt_means)
        if self.visible is not None and self.visible.shape[0] == means.shape[0]:
            mf.motion_error_seen_mm, mf.motion_error_seen_p95_mm = _metrics.motion_error_mm(
                means, gt_means, self.visible
            )
            mf.motion_error_unseen_mm, mf.motion_error_unseen_p95_mm = _metrics.motion_error_mm(
                means, gt_means, ~self.visible
            )
        for kind, mask in (self.kinds or {}).items():
            if mask.shape[0] == means.shape[0] and mask.any():
                mf.motion_error_kinds_mm[kind] = _metrics.motion_error_mm(means, gt_means, mask)[0]
