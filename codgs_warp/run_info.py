"""The record of a stream: its cameras, the near plane in use, the alignment check and the cameras that dropped out.

:class:`RunInfo` is the part of :class:`codgs_warp.stream.StreamController` that describes the run rather than plays
it. It holds the dataset's train and held-out cameras and background, fixes the near plane of every render at each
keyframe (:meth:`RunInfo.set_near`), runs the alignment check of frame 0's keyframe against the decoded frame 0 of the
train streams (:meth:`RunInfo.check_alignment`, :mod:`codgs_warp.alignment`), and writes the description that
``metrics.json`` opens with (:attr:`RunInfo.info`: the dataset, the cameras, the configuration, the warm-up, the
alignment report, the near plane, the train cameras that dropped out and the held-out cameras whose reference ended).
"""

from __future__ import annotations

import warnings
from typing import Any, Literal, Sequence

from ._warp import kernel_cache_dir
from .alignment import DEFAULT_MIN_PSNR, AlignmentReport, check_alignment, first_frames
from .gaussians import Gaussians
from .rendering import check_near, scene_near_plane
from .results import config_dict, run_info

__all__ = ["RunInfo"]


class RunInfo:
    """The record of one controller's runs (:class:`codgs_warp.stream.StreamController` makes one).

    Args:
        dataset: the ``codgs_warp.io.Dataset`` streamed.
        near: near plane of every render, metres, or "auto" (at every keyframe, a fraction of the cameras' distance to
            the scene: :func:`codgs_warp.rendering.scene_near_plane`).
        alignment_check, min_alignment_psnr, on_misalignment: the alignment check's switch, its fixed PSNR threshold
            (dB; None: derived from the frames) and what a failed check does ("error" or "warn").
    """

    def __init__(
        self,
        dataset,
        *,
        near: float | Literal["auto"] = "auto",
        alignment_check: bool = True,
        min_alignment_psnr: float | None = None,
        on_misalignment: Literal["error", "warn"] = "error",
    ):
        self.dataset = dataset
        self.root = getattr(dataset, "root", "dataset")
        """The dataset's folder (the prefix of every warning)."""
        self.alignment_check = bool(alignment_check)
        self.min_alignment_psnr = DEFAULT_MIN_PSNR if min_alignment_psnr is None else float(min_alignment_psnr)
        if on_misalignment not in ("error", "warn"):
            raise ValueError(f"on_misalignment must be 'error' or 'warn', got {on_misalignment!r}")
        self.on_misalignment = on_misalignment
        self.alignment: AlignmentReport | None = None
        """The report of the alignment check, when it ran."""
        self.near = near if near == "auto" else check_near(near, "StreamController")
        self.near_m: float | None = None
        """The near plane in use, metres (set at every keyframe)."""
        self.train, self.test = dataset.train, dataset.test
        self.background = tuple(getattr(dataset, "background", (0.0, 0.0, 0.0)))
        self.info: dict[str, Any] | None = None
        """The current stream's description (``metrics.json``'s top level; None before the first stream)."""

    def describe(self, device, config, baselines: Sequence[str], keyframe_source, frames: int | None) -> dict:
        """A new stream's description: versions and device (:func:`codgs_warp.results.run_info`), the dataset, its
        cameras (held out, train, left out, and those dropped from frame 0: no frame of their video decodes), the
        configuration, the baselines, the keyframe source and the frames asked for. :meth:`begin` makes it the
        record."""
        ds = self.dataset
        info = run_info(device)
        info.update(
            dataset=str(self.root),
            layout=getattr(ds, "layout", None),
            fps=getattr(ds, "fps", None),
            train_cameras=int(self.train.count),
            test_cameras=int(self.test.count),
            resolution=[int(self.train.width), int(self.train.height)],
            config=config_dict(config),
            baselines=list(baselines),
            has_ground_truth=bool(getattr(ds, "has_ground_truth", False)),
            keyframe_source=keyframe_source.describe() if keyframe_source is not None else "dataset",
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
        return info

    def begin(self, info: dict, prepared: dict, kernels_compiled: int) -> None:
        """Add what ran before frame 0 to ``info`` (``warmup_ms``, the modules compiled and the kernel cache, the
        alignment report) and make it the record of the stream that now begins (``prepared``: the controller's
        ``prepare()``)."""
        info["warmup_ms"] = prepared["warmup_ms"]
        if prepared["warmup_ms"] is not None:
            info["warmup_compiled_modules"] = int(kernels_compiled)
            info["kernel_cache"] = kernel_cache_dir()
        if prepared["alignment"] is not None:
            info["alignment"] = prepared["alignment"].to_dict()
        self.info = info

    def set_near(self, g: Gaussians) -> float:
        """The near plane (metres) of every render from keyframe ``g`` on: fixed, or the nearer of
        :func:`~codgs_warp.rendering.scene_near_plane` for the train and the test cameras; kept in :attr:`near_m` and
        the record (``near_m``: the last keyframe's)."""
        if self.near == "auto":
            means = g.means_numpy()
            near = min(scene_near_plane(means, self.train), scene_near_plane(means, self.test))
        else:
            near = float(self.near)
        self.near_m = near
        if self.info is not None:
            self.info["near_m"] = near  # the last keyframe's
        return near

    def check_alignment(self, g: Gaussians, rasterizer, keyframe_source) -> AlignmentReport:
        """The alignment check of keyframe ``g`` against frame 0 of the train streams (a camera without frame 0 drops
        out of it), rendered with ``rasterizer`` at the near plane in use, with the cameras the keyframe was trained
        with where ``keyframe_source`` has them (an INRIA ``cameras.json``). A failed check raises ValueError
        (``on_misalignment="error"``) or warns; cameras failing alone are warned about."""
        images, have = first_frames(list(self.dataset.train_videos), missing="skip")
        if not have:
            raise ValueError(f"{self.root}: frame 0 decodes in none of the {self.train.count} train cameras' videos")
        # a camera without frame 0 drops out
        rig = self.train if len(have) == self.train.count else self.train.subset(have)
        cams = getattr(keyframe_source, "cameras", None)
        report = check_alignment(
            g,
            rig,
            images,
            background=self.background,
            min_psnr=self.min_alignment_psnr,
            rasterizer=rasterizer,
            training_cameras=cams,
        )
        if not report.ok:
            if self.on_misalignment == "error":
                raise ValueError(
                    f"{self.root}: {report.message()} — nothing was streamed; to stream anyway pass --force "
                    "(on_misalignment='warn')"
                )
            warnings.warn(f"{self.root}: {report.message()}")
        elif report.failed:
            warnings.warn(f"{self.root}: alignment check: {report.causes[0]} ({report.failures()})")
        return report

    def drop_cameras(self, dropped: dict[str, int]) -> None:
        """Record train cameras that dropped out of the update (name -> the first frame they lack: their stream ended
        early): ``metrics.json``'s ``dropped_cameras``."""
        self.info.setdefault("dropped_cameras", {}).update(dropped)

    def end_test_cameras(self, missing: Sequence[int], t: int) -> None:
        """Record, and warn once about, the held-out cameras (indices ``missing``) whose reference video ends at frame
        ``t`` (cut or damaged): ``metrics.json``'s ``ended_test_cameras`` (name -> first frame without reference)."""
        if not missing:
            return
        ended = self.info.setdefault("ended_test_cameras", {})
        for c in missing:
            name = self.test.names[c]
            if name not in ended:
                ended[name] = t
                warnings.warn(
                    f"{self.root}: held-out camera {name}'s video does not decode "
                    f"from frame {t} on (cut or damaged); "
                    + (f"its metrics end at frame {t - 1}" if t else "it has no reference, so no metrics")
                    + " (on COLMAP and N3DV captures --test-cameras holds out another camera)"
                )
