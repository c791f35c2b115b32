"""The streaming loop: GOP control, keyframes, per-stage timing, decode overlap, baselines and metrics.

:class:`StreamController` plays a multi-view H.264 dataset (``codgs_warp.io.open_dataset``) frame by frame. Each
frame goes through named steps, one method each:

* **next frame** (:meth:`StreamController._next_frames`) — the decoded frames in order: decode of frame t+1 runs on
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
* **baselines** (:meth:`~StreamController._baselines`, :mod:`codgs_warp.baselines`) — static, oracle and optical
  flow, in the same pass on the same frames, outside the codec loop's wall time.
* **evaluate** (:meth:`~StreamController._evaluate_frame`) — PSNR and SSIM (:mod:`codgs_warp.metrics`) of every
  method's render of the test cameras against ``dataset.reference_images(t)``, and on synthetic datasets the motion
  error (mean, p95, mm) of all Gaussians, of those seen by some train camera at frame 0 and of the rest.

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

Results and their JSON (``metrics.json``) are :mod:`codgs_warp.results`.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from typing import Any, Iterator, Literal, Sequence

import numpy as np
import warp as wp

from . import metrics as _metrics
from ._warp import get_device
from .baselines import (
    BASELINE_REGISTRY,
    DIS_PRESETS,
    Baseline,
    check_baselines,
    ground_truth_labels,
    ground_truth_state,
)
from .gaussians import Gaussians
from .results import FrameResult, MethodFrame, StreamResult, config_dict, run_info, stats_dict
from .stages import END_TO_END_STAGES, UPDATE_STAGES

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
    ):
        from .alignment import DEFAULT_MIN_PSNR

        self.dataset, self.config, baselines = self._resolve(dataset, config, baselines)
        if on_missing_keyframe not in ("error", "propagate"):
            raise ValueError(f"on_missing_keyframe must be 'error' or 'propagate', got {on_missing_keyframe!r}")
        if flow_preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {flow_preset!r}: choose from {', '.join(DIS_PRESETS)}")
        self.device = get_device(device)
        self.keyframe_source = self._keyframe_source(keyframes)
        self.keyframes_dir = None if self.keyframe_source is None else self.keyframe_source.path  # the path read
        self.alignment_check = bool(alignment_check)
        self.min_alignment_psnr = DEFAULT_MIN_PSNR if min_alignment_psnr is None else float(min_alignment_psnr)
        if on_misalignment not in ("error", "warn"):
            raise ValueError(f"on_misalignment must be 'error' or 'warn', got {on_misalignment!r}")
        self.on_misalignment = on_misalignment
        self.warmup = bool(warmup)
        self.kernels_compiled = 0
        """Kernel modules that :meth:`warm_up` compiled (0: every one came from Warp's kernel cache)."""
        self.alignment = None  # the AlignmentReport of prepare(), when the check ran
        self._prepared: dict | None = None
        self.on_missing_keyframe = on_missing_keyframe
        self.baselines = baselines
        self.methods = ("codec",) + baselines
        self.evaluate, self.keep_renders = evaluate, keep_renders
        self.threads, self.decode_backend, self.flow_preset = threads, decode_backend, flow_preset
        self.flow_photo = bool(flow_photo)
        if near != "auto":
            from .rendering import check_near

            near = check_near(near, "StreamController")
        self.near = near
        self.near_m: float | None = None
        """The near plane in use, metres (set at every keyframe)."""
        self._check_streams()
        self.train, self.test = self.dataset.train, self.dataset.test
        self.background = tuple(getattr(self.dataset, "background", (0.0, 0.0, 0.0)))
        self.states: dict[str, Gaussians] = {}
        """Method -> its current Gaussians (those of the frame last yielded)."""
        self._buffers: dict[str, DoubleBufferedGaussians] = {}
        self._visible: np.ndarray | None = None
        self._kinds: dict[str, np.ndarray] | None = None
        self._gt_ok = False
        self._updater = self._rasterizer = None
        self.result: StreamResult | None = None
        self._motions: list | None = None
        from .update_strategies import stages_read_pictures

        self._stages_read_pictures = stages_read_pictures(self.config)
        """Whether a refinement stage of the update reads the decoded pictures (keyframes' go to set_keyframe)."""
        self._impls: dict[str, Baseline] = {b: BASELINE_REGISTRY[b](self) for b in baselines}
        """Baseline name -> its :class:`~codgs_warp.baselines.Baseline` (those of :attr:`baselines` take part)."""
        # the decoded train pictures of the current I-frame (photometric refinement)
        self._key_images: list | None = None

    @staticmethod
    def _resolve(dataset, config, baselines):
        """(dataset, UpdateConfig, baselines) from a dataset or its path, a config or a preset name, baseline names."""
        from .config import UpdateConfig

        if isinstance(dataset, (str, os.PathLike)):
            from .io import open_dataset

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

    @staticmethod
    def _keyframe_source(keyframes):
        """None (the dataset's keyframes), or a KeyframeSource (as given, or opened from a path)."""
        from .io.keyframes import KeyframeSource, open_keyframes

        if keyframes is None or isinstance(keyframes, KeyframeSource):
            return keyframes
        return open_keyframes(keyframes)

    # ------------------------------------------------------------------ checks
    # ------------------------------------------------------------------ checks
    def _check_streams(self) -> None:
        ds = self.dataset
        root = getattr(ds, "root", "dataset")
        videos = list(ds.train_videos)
        C = ds.train.count
        if len(videos) != C:
            raise ValueError(
                f"{root}: {len(videos)} train-camera streams but the calibration has {C} train cameras; every "
                "calibrated camera needs exactly one stream"
            )
        from .codec import probe

        for name, path in zip(ds.train.names, videos):
            if not os.path.isfile(path):
                raise OSError(f"{path}: stream of train camera {name} not found")
            info = probe(path)
            if (info.width, info.height) != (ds.train.width, ds.train.height):
                raise ValueError(
                    f"{path}: stream of camera {name} is {info.width}x{info.height} but its calibration is "
                    f"{ds.train.width}x{ds.train.height}"
                )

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
        updated = ["codec"] + [b for b in self.baselines if self._impls[b].updated]
        self._buffers = {m: DoubleBufferedGaussians(self.states[m]) for m in updated}
        self._set_near(g)
        if self._updater is not None:
            # scene length scale, voxel grid origins and floor from this keyframe; the photometric refinement's
            # reference samples from the decoded I-frame pictures of the train cameras
            self._updater.set_keyframe(g, images=self._key_images)
        for impl in self._active():
            impl.keyframe(g, self._key_images)
        self._gt_ok, self._visible, self._kinds = ground_truth_labels(
            self.dataset, g.count, warn_mismatch=self._needs_truth() or self.evaluate
        )

    def _active(self) -> list[Baseline]:
        """The :class:`~codgs_warp.baselines.Baseline` of every baseline of this run, in order."""
        return [self._impls[b] for b in self.baselines]

    def _needs_truth(self) -> bool:
        """Whether a baseline of this run needs the ground truth (the oracle)."""
        return any(impl.needs_ground_truth for impl in self._active())

    def _set_near(self, g: Gaussians) -> None:
        """The near plane of every render from this keyframe on: fixed, or a fraction of the cameras' distance to it."""
        from .rendering import scene_near_plane

        if self.near == "auto":
            means = g.means_numpy()
            near = min(scene_near_plane(means, self.train), scene_near_plane(means, self.test))
        else:
            near = float(self.near)
        self.near_m = near
        if self.result is not None:
            self.result.info["near_m"] = near  # the last keyframe's
        if self._rasterizer is not None:
            self._rasterizer.near = near
        baseline_updaters = [up for impl in self._active() for up in impl.updaters()]
        for up in [self._updater] + baseline_updaters:
            if up is not None:
                up.set_near(near)  # MotionUpdater.step renders depth with its own Rasterizer, at MotionUpdater.near

    def _warn_configuration(self, g: Gaussians) -> None:
        """Warn once, at the stream's first keyframe, of what makes the update unable to move anything
        (:func:`codgs_warp.checks.configuration_warnings`)."""
        from .checks import configuration_warnings

        root = getattr(self.dataset, "root", "dataset")
        for msg in configuration_warnings(self.train, self.test, self.config, g, near=self.near_m or 0.01):
            warnings.warn(f"{root}: {msg}", stacklevel=3)

    def _drop_truth_baselines(self, mfs: dict) -> None:
        """Remove the baselines that need ground truth (the oracle) from this run (the keyframe is not the ground
        truth's): no oracle row, rather than one that shows the keyframe under the oracle's name."""
        gone = [b for b in self.baselines if self._impls[b].needs_ground_truth]
        self.baselines = tuple(b for b in self.baselines if b not in gone)
        self.methods = ("codec",) + self.baselines
        for b in gone:
            self.states.pop(b, None)
            mfs.pop(b, None)
        if self.result is not None:
            self.result.methods = self.methods
            self.result.info["baselines"] = list(self.baselines)

    def _missing_keyframe_message(self, t: int, *, i_frame: bool = False) -> str:
        """The error for a frame without keyframe: which source was read and every form a keyframe can take."""
        from .io.keyframes import KEYFRAME_FORMS

        ds = self.dataset
        root = getattr(ds, "root", "dataset")
        if self.keyframe_source is not None:
            src = self.keyframe_source.describe()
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

    def prepare(self) -> dict:
        """What :meth:`stream` does once before its first frame: load the kernels (``warmup=True``) and run the
        alignment check (``alignment_check=True``). Call it first to do that outside a progress bar; a later
        ``stream()`` reuses the result. Returns {"warmup_ms": float | None, "alignment": AlignmentReport | None}."""
        if self._prepared is None:
            warm = self.warm_up() if self.warmup else None
            self.alignment = self._check_alignment() if self.alignment_check else None
            self._prepared = {"warmup_ms": warm, "alignment": self.alignment}
        return self._prepared

    def warm_up(self) -> float:
        """Load (on a first run compile) every kernel module on the device (:func:`codgs_warp._warp.load_kernels`)
        before the first frame, so that no stage's time includes it; returns ms."""
        from ._warp import kernel_cache_entries, load_kernels

        if self._rasterizer is None:
            self._build()
        before = kernel_cache_entries()
        t0 = time.perf_counter()
        load_kernels(self.device)
        self._sync()
        self.kernels_compiled = len(kernel_cache_entries() - before)
        return (time.perf_counter() - t0) * 1000.0

    def _check_alignment(self):
        """The alignment check of frame 0's keyframe against frame 0 of the train streams (None when frame 0 has no
        keyframe: the loop then stops with the missing-keyframe error). Warns when it fails."""
        from .alignment import check_alignment, first_frames

        g = self._load_keyframe(0)
        if g is None:
            return None
        if self._rasterizer is None:
            self._build()
        self._set_near(g)  # the check renders the keyframe: at the near plane the stream will use
        images, have = first_frames(list(self.dataset.train_videos), missing="skip")
        if not have:
            raise ValueError(
                f"{getattr(self.dataset, 'root', 'dataset')}: frame 0 decodes in none of the {self.train.count} train "
                "cameras' videos"
            )
        # a camera without frame 0 drops out
        rig = self.train if len(have) == self.train.count else self.train.subset(have)
        cams = getattr(self.keyframe_source, "cameras", None)
        report = check_alignment(
            g,
            rig,
            images,
            background=self.background,
            min_psnr=self.min_alignment_psnr,
            rasterizer=self._rasterizer,
            training_cameras=cams,
        )
        if not report.ok:
            root = getattr(self.dataset, "root", "dataset")
            if self.on_misalignment == "error":
                raise ValueError(
                    f"{root}: {report.message()} — nothing was streamed; to stream anyway pass --force "
                    "(on_misalignment='warn')"
                )
            warnings.warn(f"{root}: {report.message()}")
        elif report.failed:
            warnings.warn(
                f"{getattr(self.dataset, 'root', 'dataset')}: alignment check: {report.causes[0]} ({report.failures()})"
            )
        return report

    # ------------------------------------------------------------------ building blocks
    def _build(self) -> None:
        """The updaters (codec, and flow when it runs), the test views' rasterizer and their camera arrays."""
        from .motion import MotionUpdater
        from .rendering import Rasterizer

        self._updater = MotionUpdater(self.config, self.train, device=self.device, timing=True)
        for impl in self._active():
            impl.build()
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
        if not self._all_finite(g):
            means, quats = g.means_numpy(), g.quats_numpy()
            bad = int((~np.isfinite(means).all(1) | ~np.isfinite(quats).all(1)).sum())
            warnings.warn(
                f"frame {t}: the {method} update produced NaN/Inf in {bad} Gaussians; update skipped, previous state "
                "kept"
            )
            return ms, True, stats_dict(stats)
        self.states[method] = buf.commit()
        return ms, False, stats_dict(stats)

    @staticmethod
    def _all_finite(g: Gaussians) -> bool:
        """True when no mean or quaternion holds NaN/Inf: a device-side sum (one NaN/Inf makes it non-finite),
        so only two small vectors come back to the host."""
        if g.count == 0:
            return True
        return bool(
            np.isfinite(np.asarray(wp.utils.array_sum(g.means))).all()
            and np.isfinite(np.asarray(wp.utils.array_sum(g.quats))).all()
        )

    def _evaluate(
        self,
        mf: MethodFrame,
        g: Gaussians,
        rgb: np.ndarray,
        ref: np.ndarray | None,
        gt_means: np.ndarray | None,
        missing: Sequence[int] = (),
    ) -> None:
        if ref is not None:
            if ref.shape != rgb.shape:
                raise ValueError(
                    f"{getattr(self.dataset, 'root', 'dataset')}: reference images have shape {ref.shape}, renders "
                    f"{rgb.shape}"
                )
            have = [
                c for c in range(ref.shape[0]) if c not in set(missing)
            ]  # cameras whose reference ended have no value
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
        if gt_means is not None:
            means = g.means_numpy()
            mf.motion_error_mm, mf.motion_error_p95_mm = _metrics.motion_error_mm(means, gt_means)
            if self._visible is not None and self._visible.shape[0] == means.shape[0]:
                mf.motion_error_seen_mm, mf.motion_error_seen_p95_mm = _metrics.motion_error_mm(
                    means, gt_means, self._visible
                )
                mf.motion_error_unseen_mm, mf.motion_error_unseen_p95_mm = _metrics.motion_error_mm(
                    means, gt_means, ~self._visible
                )
            for kind, mask in (self._kinds or {}).items():
                if mask.shape[0] == means.shape[0] and mask.any():
                    mf.motion_error_kinds_mm[kind] = _metrics.motion_error_mm(means, gt_means, mask)[0]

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
        total = self._frame_count(frames, start)
        self._begin(frames)
        reader = self._open_reader()
        try:
            for frame, loop_t0 in self._next_frames(reader, total, start):
                fr = self._frame(frame, loop_t0)
                self.result.frames.append(fr)
                if getattr(reader, "dropped", None):
                    self.result.info.setdefault("dropped_cameras", {}).update(reader.dropped)
                self._motions = frame.motions
                yield fr
        finally:
            close = getattr(reader, "close", None)
            if close is not None:
                close()
            for impl in self._impls.values():
                impl.close()

    def run(self, frames: int | None = None) -> StreamResult:
        """Play the whole stream (or its first ``frames`` frames) and return the :class:`StreamResult`."""
        for _ in self.stream(frames):
            pass
        return self.result

    def _frame_count(self, frames: int | None, start: int) -> int:
        """How many frames this stream plays (``frames``, at most the dataset's; warned when more were asked for)."""
        ds = self.dataset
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

    def _begin(self, frames: int | None) -> None:
        """Before the first frame: the building blocks, the run's description (``metrics.json``'s top level), the
        warm-up and the alignment check (:meth:`prepare`), an empty :attr:`result`; a second stream() starts again."""
        ds = self.dataset
        if self._rasterizer is None:
            self._build()
        info = run_info(self.device)
        info.update(
            dataset=str(getattr(ds, "root", "dataset")),
            layout=getattr(ds, "layout", None),
            fps=getattr(ds, "fps", None),
            train_cameras=int(self.train.count),
            test_cameras=int(self.test.count),
            resolution=[int(self.train.width), int(self.train.height)],
            config=config_dict(self.config),
            baselines=list(self.baselines),
            has_ground_truth=bool(getattr(ds, "has_ground_truth", False)),
            keyframe_source=self.keyframe_source.describe() if self.keyframe_source is not None else "dataset",
            frames_requested=int(ds.num_frames) if frames is None else int(frames),
            frames_available=int(ds.num_frames),
        )
        info["cameras"] = {
            "held_out": list(self.test.names),
            "train": list(self.train.names),
            "left_out": dict(getattr(ds, "left_out", None) or {}),
        }
        dead = {n: 0 for n, k in (getattr(ds, "damaged", None) or {}).items() if k == 0}
        if dead:
            # train cameras whose video has no frame that decodes (left out from frame 0)
            info["dropped_cameras"] = dead
        prep = self.prepare()
        info["warmup_ms"] = prep["warmup_ms"]
        if prep["warmup_ms"] is not None:
            from ._warp import kernel_cache_dir

            info["warmup_compiled_modules"] = int(self.kernels_compiled)
            info["kernel_cache"] = kernel_cache_dir()
        if prep["alignment"] is not None:
            info["alignment"] = prep["alignment"].to_dict()
        self.states = {}
        self._buffers = {}
        for impl in self._active():
            impl.start()
        self.result = StreamResult(frames=[], info=info, methods=self.methods)

    def _open_reader(self):
        """The train cameras' MultiViewReader, prefetching one frame. ``copy=False``: with the process backend the
        vectors are views of the decoders' shared memory, read before the next frame is (the flow baseline keeps the
        previous frame's images, so it needs frames of their own)."""
        from .codec import MultiViewReader

        with_images = any(impl.reads_pictures for impl in self._active()) or self._stages_read_pictures
        return MultiViewReader(
            list(self.dataset.train_videos),
            names=list(self.train.names),
            with_images=with_images,
            threads=self.threads,
            prefetch=True,
            backend=self.decode_backend,
            copy=with_images,
            on_camera_end="drop",
        )

    def _next_frames(self, reader, total: int, start: int):
        """Step "next frame": yields (MultiViewFrame, loop start time) for frames ``start`` .. ``total``-1 in order; a
        gap (frames that did not decode) is warned about and the next frame applied to the last state; an early end of
        the streams is warned about and ends the stream."""
        root = getattr(self.dataset, "root", "dataset")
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
        gt_means = self._baselines(frame, is_key, mfs, renders, decode_ms)
        for m in self.methods:
            mfs[m].ms["end_to_end"] = sum(mfs[m].ms.get(s, 0.0) for s in END_TO_END_STAGES)
        ref = self._evaluate_frame(t, mfs, renders, gt_means)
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
                raise ValueError(self._missing_keyframe_message(t))
            if self.on_missing_keyframe == "error":
                raise ValueError(self._missing_keyframe_message(t, i_frame=True))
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
            if self._needs_truth() and not self._gt_ok:
                self._drop_truth_baselines(mfs)  # warned in _reset: the keyframe is not the ground truth's
        for m in self.methods:
            mfs[m].ms.update(decode=decode_ms, keyframe=key_ms)
        return True

    def _p_frame(self, frame, mf: MethodFrame, decode_ms: float, t: int) -> None:
        """Step "P-frame": the codec update from the frame's motion vectors (rolled back when not finite)."""
        mf.ms["decode"] = decode_ms
        ms, mf.skipped, mf.stats = self.update_method(self._updater, "codec", frame.motions, t)
        mf.ms.update(ms)

    def _baselines(
        self, frame, is_key: bool, mfs: dict[str, MethodFrame], renders: dict, decode_ms: float
    ) -> np.ndarray | None:
        """Step "baselines": every baseline of the run (:mod:`codgs_warp.baselines`) sees the decoded frame and the
        ground truth, moves its Gaussians on a P-frame (the oracle to the truth, the flow update from the decoded
        images) and is rendered (``renders``, ``ms``). Returns the ground-truth means of the frame (None where there
        are none)."""
        t, p_frame = int(frame.index), frame.kind == "P" and not is_key
        active = self._active()
        for impl in active:
            impl.gather(frame)
        gt_means = None
        if self._gt_ok and (self.evaluate or self._needs_truth()):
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
            renders[b], mfs[b].ms["render"] = self._render(self.states[b])
        for impl in active:
            impl.finish_frame()
        return gt_means

    def _evaluate_frame(
        self, t: int, mfs: dict[str, MethodFrame], renders: dict, gt_means: np.ndarray | None
    ) -> np.ndarray | None:
        """Step "evaluate": every rendered method's metrics against the reference images of frame ``t`` (and the
        ground truth); returns the references (uint8 [C_test,H,W,3], or None)."""
        if not self.evaluate:
            return None
        ref = self.dataset.reference_images(t)
        ref = None if ref is None else np.asarray(ref)
        missing = list(getattr(self.dataset, "missing_references", lambda t: ())(t))
        if missing:
            ended = self.result.info.setdefault("ended_test_cameras", {})
            for c in missing:
                name = self.test.names[c]
                if name not in ended:
                    ended[name] = t
                    warnings.warn(
                        f"{getattr(self.dataset, 'root', 'dataset')}: held-out camera {name}'s video does not decode "
                        f"from frame {t} on (cut or damaged); "
                        + (f"its metrics end at frame {t - 1}" if t else "it has no reference, so no metrics")
                        + " (on COLMAP and N3DV captures --test-cameras holds out another camera)"
                    )
        for m in self.methods:
            if m in renders:
                self._evaluate(mfs[m], self.states[m], renders[m], ref, gt_means, missing)
        return ref
