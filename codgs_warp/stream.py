"""The streaming loop: GOP control, keyframes, per-stage timing, decode overlap, baselines and metrics.

:class:`StreamController` plays a multi-view H.264 dataset (``codgs_warp.io.open_dataset``) frame by frame. Each
frame goes through named steps, one method each:

* **next frame** (:func:`_next_frames`) — the decoded frames in order: decode of frame t+1 runs on
  the CPU threads (or spawned processes, whose vectors come back through shared memory) of
  :class:`codgs_warp.codec.MultiViewReader` while the device works on frame t; the train cameras' decoders skip
  deblocking unless the flow baseline needs their pictures. A frame that did not decode is skipped with a warning; a
  train camera whose stream ends early (a cut or damaged file) drops out of the update from the first frame it lacks
  (warned; ``metrics.json``'s ``dropped_cameras``), and a held-out camera whose reference ends there ends its
  metrics there (``ended_test_cameras``).
* **keyframe** (:meth:`~StreamController._keyframe`) — at an I-frame the Gaussians of every method are replaced by
  that frame's keyframe (from ``keyframes`` when given: any form :func:`codgs_warp.io.keyframes.open_keyframes`
  takes; else the dataset's own). With no keyframe for an I-frame the stream stops with an error, or
  (``on_missing_keyframe="propagate"``) warns and keeps propagating.
* **P-frame** (:meth:`~StreamController._p_frame`) — the codec method (``"codec"``) is moved by
  :class:`codgs_warp.motion.MotionUpdater` from the frame's motion vectors, on a scratch copy of its state
  (:class:`DoubleBufferedGaussians`): the copy becomes the state only when it is finite, so a frame whose update
  leaves a NaN/Inf is skipped with a warning at no cost, and a NaN never propagates.
* **baselines** (:meth:`Evaluator.run_baselines <codgs_warp.evaluation.Evaluator.run_baselines>`,
  :mod:`codgs_warp.baselines`) — static, oracle and optical flow, in the same pass on the same frames, outside the
  codec loop's wall time.
* **evaluate** (:meth:`Evaluator.evaluate_frame <codgs_warp.evaluation.Evaluator.evaluate_frame>`) — PSNR and SSIM
  (:mod:`codgs_warp.metrics`) of every method's render of the test cameras against ``dataset.reference_images(t)``,
  and on synthetic datasets the motion error (mean, p95, mm) of all Gaussians, of those seen by some train camera at
  frame 0 and of the rest.

Before frame 0 the Warp kernels are loaded (compiled on a first run) before the clock starts, timed apart as
``warmup_ms``, and the alignment check (:mod:`codgs_warp.alignment`) renders frame 0's keyframe at the train cameras
and compares it with their decoded frame 0; a failed check stops with its figures and the likely causes (or, with
``on_misalignment="warn"``, warns and streams on).

Per frame and method the stream records the timers of :mod:`codgs_warp.stages` (milliseconds): the update's stages
(device-synchronised, from the updater), ``render`` (the test views), ``decode``, ``flow``, ``keyframe``, their sum
``end_to_end`` (the latency of the frame when decode, update and render run one after the other, the paper's unified
protocol), ``decode_wait`` and ``loop`` (the codec path's wall time including the wait for the prefetched decode).
With baselines or metrics running between frames the prefetch gets extra time, so :mod:`codgs_warp.benchmark`
measures throughput in a separate pass with ``evaluate=False`` and no baselines. The flow baseline needs the decoded
images, so in a run with it every method's ``decode`` also includes the conversion of the frames to RGB.

The controller is the frame loop (the reader, the keyframes, the codec update and the test views' render) and has two
parts: :attr:`StreamController.evaluator`, an :class:`~codgs_warp.evaluation.Evaluator` (the baselines, the ground
truth, the metrics), and :attr:`StreamController.record`, a :class:`~codgs_warp.run_info.RunInfo` (the cameras, the
near plane, the alignment check, the dropped cameras and ``metrics.json``'s description of the run). Results and their
JSON (``metrics.json``) are :mod:`codgs_warp.results`.
"""

from __future__ import annotations

import os
import time
import warnings
from typing import Any, Iterator, Literal, Sequence

import numpy as np
import warp as wp

from ._warp import get_device, kernel_cache_entries, load_kernels
from .baselines import BASELINE_REGISTRY, DIS_PRESETS, check_baselines
from .checks import configuration_warnings
from .codec import MultiViewReader, probe
from .config import UpdateConfig
from .evaluation import Evaluator
from .gaussians import Gaussians
from .io import open_dataset
from .io.keyframes import KEYFRAME_FORMS, KeyframeSource, open_keyframes
from .motion import MotionUpdater
from .rendering import Rasterizer
from .results import FrameResult, MethodFrame, StreamResult, stats_dict
from .run_info import RunInfo
from .stages import END_TO_END_STAGES, UPDATE_STAGES
from .update_strategies import stages_read_pictures

__all__ = ["StreamController", "DoubleBufferedGaussians"]


class DoubleBufferedGaussians:
    """The Gaussians of one updated method, with a rollback that costs nothing: :attr:`current` (the state of the last
    frame) and a scratch state that shares the arrays the update never moves (log-scales, opacity logits, SH; the
    update's contract, ``docs/INTERFACES.md``, is ``g' = R g + t, q' = q(R) q``) and holds means and quaternions of its
    own.

    A frame's update runs on :meth:`prepare`'s scratch (a copy of the current means and quaternions, the one copy of
    the frame, as the in-place ``MotionUpdater.step`` needs its input in its output); :meth:`commit` then swaps the two
    states. A bad frame is not committed, and the current state is what it was.
    """

    def __init__(self, gaussians: Gaussians):
        self.current = gaussians
        self._scratch = Gaussians(
            wp.clone(gaussians.means),
            wp.clone(gaussians.quats),
            gaussians.log_scales,
            gaussians.opacity_logits,
            gaussians.sh,
        )

    def prepare(self) -> Gaussians:
        """The scratch state holding a copy of the current means and quaternions, for the update to move in place."""
        self._scratch.assign(self.current)
        return self._scratch

    def commit(self) -> Gaussians:
        """Make the scratch (as the update left it) the current state; the former current becomes the scratch."""
        self.current, self._scratch = self._scratch, self.current
        return self.current


class _Forward:
    """An attribute of :class:`StreamController` that lives on one of its parts (``"evaluator"`` or ``"record"``): read
    and written there, so that the controller's public attributes stay where users read them."""

    def __init__(self, part: str, doc: str):
        self.part, self.__doc__ = part, doc

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, objtype=None):
        return self if obj is None else getattr(getattr(obj, self.part), self.name)

    def __set__(self, obj, value) -> None:
        setattr(getattr(obj, self.part), self.name, value)


class StreamController:
    """Plays a dataset's train-camera streams through the CoDGS update and renders the test cameras.

    Args:
        dataset: a ``codgs_warp.io.Dataset`` (or a path, opened with ``open_dataset``).
        config: ``codgs_warp.config.UpdateConfig`` (or a preset name "light" | "medium" | "heavy").
        device: Warp device (None: CUDA when present, else CPU).
        keyframes: a keyframe source overriding the dataset's: a path in any form of
            :func:`codgs_warp.io.keyframes.open_keyframes` (a ``%06d.ply`` folder, one PLY for frame 0, an INRIA 3DGS
            output folder, a Dynamic 3D Gaussians ``params.npz``) or a :class:`~codgs_warp.io.keyframes.KeyframeSource`.
        on_missing_keyframe: "error" (stop with a ValueError) or "propagate" (warn, keep the current Gaussians).
            Frame 0 always needs a keyframe.
        baselines: any of "static", "oracle" (needs ground truth), "flow".
        evaluate: compute PSNR/SSIM/motion error (False: only the timings, e.g. for throughput).
        keep_renders: keep the rendered test views in each :class:`MethodFrame` (for videos).
        threads: decoder threads (or processes) of the MultiViewReader (None: its default).
        decode_backend: "thread" or "process" (spawned decoder processes; see ``codgs_warp.codec.multiview``).
        flow_preset: DIS preset of the flow baseline.
        flow_photo: the flow baseline's update runs the photometric refinement of ``config`` too ("flow+photo": the
            flow vectors through the same closed loop as the codec's, so the codec's advantage is measured at equal
            design); False (default): the open-loop flow update of the paper's comparison.
        near: near plane of every render (the updates' depth and the test views), metres, or "auto": at every
            keyframe, :func:`codgs_warp.rendering.scene_near_plane` of that keyframe for the train and test cameras
            (a fraction of their distance to the scene, so that a scene in millimetres renders as one in metres).
            :attr:`near_m` holds the value in use.
        alignment_check: run the alignment check before streaming (default True); min_alignment_psnr: a fixed PSNR
            threshold (dB) instead of the one derived from the frames (:mod:`codgs_warp.alignment`).
        on_misalignment: "error" (default: a failed alignment check raises ValueError with its figures and the likely
            causes, before anything is streamed) or "warn" (warn and stream on; the report says it failed).
        warmup: load the Warp kernels before the first frame (default True), so that compilation is not timed.
        stage_timing: time each stage of the update with a device synchronisation at its end (default True: the
            stage ms of every :class:`MethodFrame`). False: the update runs without those waits, so the host queues
            a stage's launches while the device still runs the previous one, as a player streams; the update's
            ms are then one figure, ``update`` (what the bench's throughput pass measures).

    :attr:`baselines`, :attr:`methods` and :attr:`evaluate` are those of :attr:`evaluator`; :attr:`train`,
    :attr:`test`, :attr:`background`, :attr:`near`, :attr:`near_m` and the alignment check's attributes those of
    :attr:`record`.
    """

    def __init__(
        self,
        dataset,
        config,
        *,
        device=None,
        keyframes=None,
        on_missing_keyframe: Literal["error", "propagate"] = "error",
        baselines: Sequence[str] = (),
        evaluate: bool = True,
        keep_renders: bool = False,
        threads: int | None = None,
        decode_backend: Literal["thread", "process"] = "thread",
        flow_preset: str = "medium",
        flow_photo: bool = False,
        near: float | Literal["auto"] = "auto",
        alignment_check: bool = True,
        min_alignment_psnr: float | None = None,
        on_misalignment: Literal["error", "warn"] = "error",
        warmup: bool = True,
        stage_timing: bool = True,
    ):
        self.dataset, self.config, baselines = _resolve(dataset, config, baselines)
        if on_missing_keyframe not in ("error", "propagate"):
            raise ValueError(f"on_missing_keyframe must be 'error' or 'propagate', got {on_missing_keyframe!r}")
        if flow_preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {flow_preset!r}: choose from {', '.join(DIS_PRESETS)}")
        self.device = get_device(device)
        self.keyframe_source = _keyframe_source(keyframes)
        self.keyframes_dir = None if self.keyframe_source is None else self.keyframe_source.path  # the path read
        # the streams first: resolving them takes a camera whose video does not decode at all out of the dataset's
        # train rig, which the record then reads
        _check_streams(self.dataset)
        self.record = RunInfo(
            self.dataset,
            near=near,
            alignment_check=alignment_check,
            min_alignment_psnr=min_alignment_psnr,
            on_misalignment=on_misalignment,
        )
        """The run's record (:class:`~codgs_warp.run_info.RunInfo`): cameras, near plane, alignment, dropped cameras."""
        self.warmup, self.stage_timing = bool(warmup), bool(stage_timing)
        self.kernels_compiled = 0
        """Kernel modules that :meth:`warm_up` compiled (0: every one came from Warp's kernel cache)."""
        self._prepared: dict | None = None
        self.on_missing_keyframe, self.keep_renders = on_missing_keyframe, keep_renders
        self.threads, self.decode_backend, self.flow_preset = threads, decode_backend, flow_preset
        self.flow_photo = bool(flow_photo)
        self.states: dict[str, Gaussians] = {}
        """Method -> its current Gaussians (those of the frame last yielded)."""
        self._buffers: dict[str, DoubleBufferedGaussians] = {}
        self._updater = self._rasterizer = None
        self.result: StreamResult | None = None
        self._motions: list | None = None
        self._stages_read_pictures = stages_read_pictures(self.config)
        """Whether a refinement stage of the update reads the decoded pictures (keyframes' go to set_keyframe)."""
        self.evaluator = Evaluator(self, baselines, self.record, evaluate=evaluate)
        """The baselines, ground truth and metrics (:class:`~codgs_warp.evaluation.Evaluator`)."""
        # the decoded train pictures of the current I-frame (photometric refinement)
        self._key_images: list | None = None

    baselines = _Forward("evaluator", "The baselines that take part, in order (the oracle leaves without truth).")
    methods = _Forward("evaluator", 'Every method of the run: "codec", then :attr:`baselines`.')
    evaluate = _Forward("evaluator", "Whether PSNR/SSIM/motion error are computed (False: only the timings).")
    train = _Forward("record", "The train cameras (a :class:`~codgs_warp.cameras.CameraRig`).")
    test = _Forward("record", "The held-out (test) cameras, rendered and evaluated.")
    background = _Forward("record", "The dataset's background, RGB in [0,1].")
    near = _Forward("record", 'The near plane asked for: metres, or "auto".')
    near_m = _Forward("record", "The near plane in use, metres (set at every keyframe).")
    alignment = _Forward("record", "The AlignmentReport of :meth:`prepare`, when the check ran.")
    alignment_check = _Forward("record", "Whether :meth:`prepare` runs the alignment check.")
    min_alignment_psnr = _Forward("record", "The alignment check's fixed PSNR threshold, dB (None: derived).")
    on_misalignment = _Forward("record", 'What a failed alignment check does: "error" or "warn".')

    # ------------------------------------------------------------------ state
    @property
    def gaussians(self) -> Gaussians | None:
        """The codec method's current Gaussians (those of the frame last yielded by :meth:`stream`)."""
        return self.states.get("codec")

    @property
    def motions(self) -> list | None:
        """The decoded ``FrameMotion`` of every train camera (rig order) of the frame last yielded by :meth:`stream`
        (not kept for earlier frames)."""
        return self._motions

    @property
    def rasterizer(self):
        """The :class:`~codgs_warp.rendering.Rasterizer` of the test views (None before the first :meth:`stream` or
        :meth:`prepare`); its ``near`` is the stream's near plane."""
        return self._rasterizer

    @property
    def updater(self):
        """The codec method's :class:`~codgs_warp.motion.MotionUpdater` (None before the first :meth:`stream`): its
        ``voxel_field()``, ``correspondences()`` and ``selected_scale()`` describe the last P-frame's update."""
        return self._updater

    def _load_keyframe(self, t: int) -> Gaussians | None:
        if self.keyframe_source is not None:
            return self.keyframe_source.load(t, device=self.device)
        if t in set(self.dataset.keyframe_indices):
            g = self.dataset.load_keyframe(t, device=self.device)
            return g.to(self.device) if g is not None and g.device != self.device else g
        return None

    def _reset(self, g: Gaussians) -> None:
        """Install keyframe ``g``: every method starts from it (the codec method from ``g`` itself, the others from
        copies), the near plane and the updaters' scene scale follow it, the ground-truth labels are checked against
        it."""
        self.states = {"codec": g}
        for b in self.baselines:
            self.states[b] = g.copy()
        updated = ["codec"] + self.evaluator.updated()
        self._buffers = {m: DoubleBufferedGaussians(self.states[m]) for m in updated}
        self._set_near(g)
        if self._updater is not None:
            # scene length scale, voxel grid origins and floor from this keyframe; the photometric refinement's
            # reference samples from the decoded I-frame pictures of the train cameras
            self._updater.set_keyframe(g, images=self._key_images)
        self.evaluator.keyframe(g, self._key_images)

    def _set_near(self, g: Gaussians) -> None:
        """The near plane of every render from this keyframe on (:meth:`RunInfo.set_near
        <codgs_warp.run_info.RunInfo.set_near>`): the test views' rasterizer and every updater take it."""
        near = self.record.set_near(g)
        if self._rasterizer is not None:
            self._rasterizer.near = near
        baseline_updaters = self.evaluator.updaters()
        for up in [self._updater] + baseline_updaters:
            if up is not None:
                up.set_near(near)  # MotionUpdater.step renders depth with its own Rasterizer, at MotionUpdater.near

    def _warn_configuration(self, g: Gaussians) -> None:
        """Warn once, at the stream's first keyframe, of what makes the update unable to move anything
        (:func:`codgs_warp.checks.configuration_warnings`)."""
        root = getattr(self.dataset, "root", "dataset")
        for msg in configuration_warnings(self.train, self.test, self.config, g, near=self.near_m or 0.01):
            warnings.warn(f"{root}: {msg}", stacklevel=3)

    def _drop_truth_baselines(self, mfs: dict) -> None:
        """Remove the baselines that need ground truth (the oracle) from this run, their states, this frame's rows
        and the result's list (:meth:`Evaluator.drop_truth_baselines <codgs_warp.evaluation.Evaluator>`)."""
        gone = self.evaluator.drop_truth_baselines()
        for b in gone:
            self.states.pop(b, None)
            mfs.pop(b, None)
        if self.result is not None:
            self.result.methods = self.methods
            self.result.info["baselines"] = list(self.baselines)

    def prepare(self) -> dict:
        """What :meth:`stream` does once before its first frame: load the kernels (``warmup=True``) and run the
        alignment check (``alignment_check=True``). Call it first to do that outside a progress bar; a later
        ``stream()`` reuses the result. Returns {"warmup_ms": float | None, "alignment": AlignmentReport | None}."""
        if self._prepared is None:
            warm = self.warm_up() if self.warmup else None
            self.record.alignment = self._check_alignment() if self.alignment_check else None
            self._prepared = {"warmup_ms": warm, "alignment": self.record.alignment}
        return self._prepared

    def warm_up(self) -> float:
        """Load (on a first run compile) every kernel module on the device (:func:`codgs_warp._warp.load_kernels`)
        before the first frame, so that no stage's time includes it; returns ms."""
        if self._rasterizer is None:
            self._build()
        before = kernel_cache_entries()
        t0 = time.perf_counter()
        load_kernels(self.device)
        self._sync()
        self.kernels_compiled = len(kernel_cache_entries() - before)
        return (time.perf_counter() - t0) * 1000.0

    def _check_alignment(self):
        """The alignment check of frame 0's keyframe against frame 0 of the train streams
        (:meth:`RunInfo.check_alignment <codgs_warp.run_info.RunInfo.check_alignment>`, at the near plane the stream
        will use; None when frame 0 has no keyframe: the loop then stops with the missing-keyframe error)."""
        g = self._load_keyframe(0)
        if g is None:
            return None
        if self._rasterizer is None:
            self._build()
        self._set_near(g)  # the check renders the keyframe: at the near plane the stream will use
        return self.record.check_alignment(g, self._rasterizer, self.keyframe_source)

    # ------------------------------------------------------------------ building blocks
    def _build(self) -> None:
        """The updaters (codec, and flow when it runs), the test views' rasterizer and their camera arrays."""
        self._updater = MotionUpdater(self.config, self.train, device=self.device, timing=self.stage_timing)
        self.evaluator.build()
        self._rasterizer = Rasterizer(device=self.device)
        self._test_arrays = self.test.warp_arrays(self.device)

    def _sync(self) -> None:
        wp.synchronize_device(self.device)

    def _render(self, g: Gaussians) -> tuple[np.ndarray | None, float]:
        """Render the test views: (float32 [C_test,H,W,3] in [0,1], or None when nothing needs them on the host; ms)."""
        self._sync()
        t0 = time.perf_counter()
        buf = self._rasterizer.render(
            g, self.test, mode="rgb", background=self.background, camera_arrays=self._test_arrays
        )
        self._sync()
        ms = (time.perf_counter() - t0) * 1000.0
        if not (self.evaluate or self.keep_renders):
            return None, ms  # a timing run: the views stay on the device, as a viewer would display them
        rgb = buf.rgb.numpy().reshape(self.test.count, self.test.height, self.test.width, 3)  # float32
        # clip makes the only copy (off the rasterizer's buffer)
        return np.clip(rgb, 0.0, 1.0).astype(np.float32, copy=False), ms

    def update_method(self, updater, method: str, motions, t: int) -> tuple[dict[str, float], bool, Any]:
        """Update ``method``'s Gaussians (the codec's, or an updated baseline's) from ``motions`` with ``updater`` on
        the scratch state; commit it when finite, else keep the current state (warned). Returns (stage ms, skipped,
        stats)."""
        buf = self._buffers[method]
        g = buf.prepare()
        self._sync()
        t0 = time.perf_counter()
        stats = updater.step(g, motions)
        self._sync()
        wall = (time.perf_counter() - t0) * 1000.0
        ms = {s: float(v) for s, v in (getattr(updater, "stage_ms", None) or {}).items() if s in UPDATE_STAGES}
        if not ms:
            ms = {"update": wall}
        if not _all_finite(g):
            means, quats = g.means_numpy(), g.quats_numpy()
            bad = int((~np.isfinite(means).all(1) | ~np.isfinite(quats).all(1)).sum())
            warnings.warn(
                f"frame {t}: the {method} update produced NaN/Inf in {bad} Gaussians; update skipped, previous state "
                "kept"
            )
            return ms, True, stats_dict(stats)
        self.states[method] = buf.commit()
        return ms, False, stats_dict(stats)

    # ------------------------------------------------------------------ the loop
    def stream(self, frames: int | None = None, *, start: int = 0) -> Iterator[FrameResult]:
        """Play the stream, yielding one :class:`~codgs_warp.results.FrameResult` per decoded frame (frames start ..
        frames-1; more frames than the stream has warn, and ``metrics.json`` keeps both counts: ``frames_requested``,
        ``frames``).

        ``start``: frames before it are decoded but neither updated, rendered nor evaluated, and the stream begins
        at frame ``start``, which needs a keyframe (an I-frame): a restart from a later I-frame.

        While a result is being handled by the caller, :attr:`gaussians` holds the codec state of that frame and
        the reader decodes the next frame. After the last frame, :attr:`result` holds the
        :class:`~codgs_warp.results.StreamResult`.
        """
        total = _frame_count(self.dataset, frames, start)
        self._begin(frames)
        reader = _open_reader(
            self.dataset,
            with_images=self.evaluator.reads_pictures() or self._stages_read_pictures,
            threads=self.threads,
            backend=self.decode_backend,
            keeps_pictures=self.evaluator.reads_pictures(),
        )
        try:
            for frame, loop_t0 in _next_frames(reader, total, start, getattr(self.dataset, "root", "dataset")):
                fr = self._frame(frame, loop_t0)
                self.result.frames.append(fr)
                if getattr(reader, "dropped", None):
                    self.record.drop_cameras(reader.dropped)
                self._motions = frame.motions
                yield fr
        finally:
            close = getattr(reader, "close", None)
            if close is not None:
                close()
            self.evaluator.close()

    def run(self, frames: int | None = None) -> StreamResult:
        """Play the whole stream (or its first ``frames`` frames) and return the :class:`StreamResult`."""
        for _ in self.stream(frames):
            pass
        return self.result

    def _begin(self, frames: int | None) -> None:
        """Before the first frame: the building blocks, the run's description (``metrics.json``'s top level,
        :meth:`RunInfo.describe <codgs_warp.run_info.RunInfo.describe>`), the warm-up and the alignment check
        (:meth:`prepare`), an empty :attr:`result`; a second stream() starts again."""
        if self._rasterizer is None:
            self._build()
        info = self.record.describe(self.device, self.config, self.baselines, self.keyframe_source, frames)
        prep = self.prepare()
        self.record.begin(info, prep, self.kernels_compiled)
        self.states = {}
        self._buffers = {}
        self.evaluator.start()
        self.result = StreamResult(frames=[], info=info, methods=self.methods)

    def _frame(self, frame, loop_t0: float) -> FrameResult:
        """One frame through the steps: keyframe or P-frame for the codec method, its render (the end of the codec
        loop's wall time), the baselines, the end-to-end sums, the evaluation."""
        t, kind = int(frame.index), frame.kind
        decode_ms = float(frame.decode_ms)
        mfs = {m: MethodFrame() for m in self.methods}
        if kind == "I" or not self.states:
            self._key_images = [m.image for m in frame.motions] if self._stages_read_pictures else None
            if self._key_images is not None and any(im is None for im in self._key_images):
                self._key_images = None  # a reader without pictures (the refinement then warns once and stays off)
            is_key = self._keyframe(t, mfs, decode_ms)
        else:
            is_key = False
            self._p_frame(frame, mfs["codec"], decode_ms, t)
        codec = mfs["codec"]
        renders = {}
        renders["codec"], codec.ms["render"] = self._render(self.states["codec"])
        codec.ms["loop"] = (time.perf_counter() - loop_t0) * 1000.0
        codec.ms["decode_wait"] = float(getattr(frame, "wait_ms", 0.0))
        gt_means = self.evaluator.run_baselines(frame, is_key, mfs, renders, decode_ms, self.states, self._render)
        for m in self.methods:
            mfs[m].ms["end_to_end"] = sum(mfs[m].ms.get(s, 0.0) for s in END_TO_END_STAGES)
        ref = self.evaluator.evaluate_frame(t, mfs, renders, gt_means, self.states)
        if self.keep_renders:
            for m in self.methods:
                mfs[m].render = renders.get(m)
        return FrameResult(
            index=t, kind=kind, methods=mfs, reference=ref if self.keep_renders else None, keyframe=is_key
        )

    def _keyframe(self, t: int, mfs: dict[str, MethodFrame], decode_ms: float) -> bool:
        """Step "keyframe" (an I-frame, or the first frame): install frame ``t``'s keyframe for every method; True when
        one was installed. Without one: an error at the first frame, else an error or (``propagate``) a warning."""
        first = not self.states
        t0 = time.perf_counter()
        g = self._load_keyframe(t)
        if g is None:
            if first:
                raise ValueError(_missing_keyframe_message(self.dataset, self.keyframe_source, t))
            if self.on_missing_keyframe == "error":
                raise ValueError(_missing_keyframe_message(self.dataset, self.keyframe_source, t, i_frame=True))
            warnings.warn(
                f"{getattr(self.dataset, 'root', 'dataset')}: no keyframe for I-frame {t}; propagating the current "
                "Gaussians"
            )
            for m in self.methods:
                mfs[m].ms.update(decode=decode_ms)
            return False
        self._reset(g)
        self._sync()
        key_ms = (time.perf_counter() - t0) * 1000.0
        if first:
            self._warn_configuration(g)
            if self.evaluator.truth_unusable():
                self._drop_truth_baselines(mfs)  # warned in _reset: the keyframe is not the ground truth's
        for m in self.methods:
            mfs[m].ms.update(decode=decode_ms, keyframe=key_ms)
        return True

    def _p_frame(self, frame, mf: MethodFrame, decode_ms: float, t: int) -> None:
        """Step "P-frame": the codec update from the frame's motion vectors (rolled back when not finite)."""
        mf.ms["decode"] = decode_ms
        ms, mf.skipped, mf.stats = self.update_method(self._updater, "codec", frame.motions, t)
        mf.ms.update(ms)


# ---------------------------------------------------------------------- the reader and the keyframes
def _resolve(dataset, config, baselines):
    """(dataset, UpdateConfig, baselines) from a dataset or its path, a config or a preset name, baseline names."""
    if isinstance(dataset, (str, os.PathLike)):
        dataset = open_dataset(dataset)
    if isinstance(config, str):
        config = UpdateConfig.preset(config)
    baselines = check_baselines(baselines, where="StreamController")
    for b in baselines:
        if BASELINE_REGISTRY[b].needs_ground_truth and not getattr(dataset, "has_ground_truth", False):
            raise ValueError(
                f"{getattr(dataset, 'root', 'dataset')}: the {b} baseline needs ground truth (a synthetic dataset)"
            )
    return dataset, config, baselines


def _keyframe_source(keyframes):
    """None (the dataset's keyframes), or a KeyframeSource (as given, or opened from a path)."""
    if keyframes is None or isinstance(keyframes, KeyframeSource):
        return keyframes
    return open_keyframes(keyframes)


def _check_streams(ds) -> None:
    """Every calibrated train camera has exactly one stream, that file exists and its pictures are the calibration's
    size (ValueError / OSError naming the camera otherwise)."""
    root = getattr(ds, "root", "dataset")
    videos = list(ds.train_videos)
    C = ds.train.count
    if len(videos) != C:
        raise ValueError(
            f"{root}: {len(videos)} train-camera streams but the calibration has {C} train cameras; every "
            "calibrated camera needs exactly one stream"
        )
    for name, path in zip(ds.train.names, videos):
        if not os.path.isfile(path):
            raise OSError(f"{path}: stream of train camera {name} not found")
        info = probe(path)
        if (info.width, info.height) != (ds.train.width, ds.train.height):
            raise ValueError(
                f"{path}: stream of camera {name} is {info.width}x{info.height} but its calibration is "
                f"{ds.train.width}x{ds.train.height}"
            )


def _frame_count(ds, frames: int | None, start: int) -> int:
    """How many frames a stream of ``ds`` plays (``frames``, at most the dataset's; warned when more were asked for)."""
    root = getattr(ds, "root", "dataset")
    total = int(ds.num_frames) if frames is None else min(int(frames), int(ds.num_frames))
    if frames is not None and int(frames) > int(ds.num_frames):
        warnings.warn(
            f"{root}: {int(frames)} frames requested but the stream has {ds.num_frames}; streaming {ds.num_frames}"
        )
    if total <= 0:
        raise ValueError(f"{root}: nothing to stream ({total} frames)")
    if not 0 <= int(start) < total:
        raise ValueError(f"{root}: cannot start the stream at frame {start}: it has frames 0..{total - 1}")
    return total


def _open_reader(
    ds, *, with_images: bool, threads: int | None, backend: str, keeps_pictures: bool = False
) -> MultiViewReader:
    """The train cameras' MultiViewReader of ``ds``, prefetching one frame (``with_images``: the pictures decoded to RGB
    too). ``copy=False`` unless a frame's pictures are kept past the next frame (``keeps_pictures``: the flow baseline
    keeps the previous frame's images, so it needs frames of their own): with the process backend the vectors and the
    pictures are then views of the decoders' shared memory, read before the next frame is (the update copies the
    pictures once, into its upload staging, within the frame), and no frame allocates a copy of them."""
    return MultiViewReader(
        list(ds.train_videos),
        names=list(ds.train.names),
        with_images=with_images,
        threads=threads,
        prefetch=True,
        backend=backend,
        copy=bool(keeps_pictures),
        on_camera_end="drop",
    )


def _next_frames(reader, total: int, start: int, root) -> Iterator[tuple[Any, float]]:
    """Step "next frame": yields (MultiViewFrame, loop start time) for frames ``start`` .. ``total``-1 in order; a
    gap (frames that did not decode) is warned about and the next frame applied to the last state; an early end of
    the streams is warned about and ends the stream (``root``: the dataset's folder, for the warnings)."""
    it = iter(reader)
    expected = 0
    while expected < total:
        loop_t0 = time.perf_counter()
        frame = next(it, None)
        if frame is None:
            warnings.warn(
                f"{root}: the train streams end after frame {expected - 1}; {total} frames were expected, stopping "
                "there"
            )
            return
        t = int(frame.index)
        if t >= total:
            return
        if t < expected:
            raise ValueError(f"{root}: the reader went back from frame {expected - 1} to frame {t}")
        if t > expected:
            gap = f"frame {expected}" if t == expected + 1 else f"frames {expected}..{t - 1}"
            warnings.warn(
                f"{root}: {gap} did not decode and {'is' if t == expected + 1 else 'are'} skipped; frame {t} is "
                "applied to the last state"
            )
        expected = t + 1
        if t >= start:  # the frames before `start` are decoded only: the stream begins at the keyframe `start`
            yield frame, loop_t0


def _missing_keyframe_message(ds, keyframe_source, t: int, *, i_frame: bool = False) -> str:
    """The error for a frame without keyframe: which source was read and every form a keyframe can take."""
    root = getattr(ds, "root", "dataset")
    if keyframe_source is not None:
        src = keyframe_source.describe()
    else:
        listed = "frames " + str(list(ds.keyframe_indices)[:8]) if ds.keyframe_indices else "none"
        src = f"{root} (the dataset's keyframes: {listed})"
    how = (
        f"give --keyframes PATH (keyframes=...): {KEYFRAME_FORMS}; "
        "the keyframe is a 3DGS trained on frame 0 in the calibration's coordinate frame"
    )
    if not i_frame:
        return (
            f"{src}: no keyframe for frame {t}, the first frame of the stream; "
            f"the stream needs one to start from: {how}"
        )
    return (
        f"{src}: frame {t} is an I-frame but has no keyframe; {how}; or let the stream propagate through it "
        "(--propagate, on_missing_keyframe='propagate'), or re-encode with a longer I-frame period (--gop)"
    )


def _all_finite(g: Gaussians) -> bool:
    """True when no mean or quaternion holds NaN/Inf: a device-side sum (one NaN/Inf makes it non-finite), so only two
    small vectors come back to the host."""
    if g.count == 0:
        return True
    return bool(
        np.isfinite(np.asarray(wp.utils.array_sum(g.means))).all()
        and np.isfinite(np.asarray(wp.utils.array_sum(g.quats))).all()
    )
