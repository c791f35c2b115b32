"""The alignment check: does the keyframe match the calibration and the videos before anything is streamed?

The keyframe of frame 0 is rendered at every train camera and compared with the decoded frame 0 of that camera's
stream. A keyframe trained in another coordinate frame, videos assigned to the wrong cameras or intrinsics of
another image scale all show as a low PSNR; streaming on would then produce numbers that mean nothing, so the
stream controller warns with the figure and the likely causes (:meth:`AlignmentReport.message`) and records the
report in ``metrics.json`` (``alignment``).

The threshold :data:`DEFAULT_MIN_PSNR` separates a keyframe trained on these views (a trained 3DGS scores 25 dB and
more on its own training views, after H.264 too) from one in another coordinate frame, of the wrong camera or of
another image scale, which score near an image of the wrong content; a camera far below the others fails it too
(one misassigned video). What it catches on the synthetic scenes is measured in the tests and the README.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = ["AlignmentReport", "check_alignment", "first_frames", "DEFAULT_MIN_PSNR"]

DEFAULT_MIN_PSNR = 20.0
"""dB: a mean PSNR of the keyframe against frame 0 of the train cameras below this fails the check."""


@dataclass
class AlignmentReport:
    """Result of :func:`check_alignment`.

    Attributes:
        frame: the frame compared (0).
        names: the C train cameras compared.
        psnr_per_camera: [C] dB of the keyframe's render against the decoded frame.
        coverage_per_camera: [C] fraction of the pixels the keyframe covers (alpha > 0.5).
        psnr: mean of ``psnr_per_camera`` (dB); threshold: the minimum it must reach.
        ok: ``psnr >= threshold`` and no camera more than 10 dB below the others' median.
        causes: the likely causes when not ok, most likely first (each a sentence naming what to check).
    """

    frame: int
    names: list[str]
    psnr_per_camera: list[float]
    coverage_per_camera: list[float]
    psnr: float
    threshold: float
    ok: bool
    causes: list[str] = field(default_factory=list)

    def message(self) -> str:
        """One paragraph for a warning: the figure, the worst cameras and the likely causes."""
        order = np.argsort(self.psnr_per_camera)
        worst = ", ".join(f"{self.names[i]} {self.psnr_per_camera[i]:.1f} dB" for i in order[:3])
        head = (f"alignment check failed: the keyframe rendered at the train cameras matches their decoded frame {self.frame} at "
                f"{self.psnr:.1f} dB PSNR (mean over {len(self.names)} cameras; worst {worst}; at least {self.threshold:g} dB expected)")
        if not self.causes:
            return head
        return head + ". Likely causes: " + " ".join(f"({k}) {c}" for k, c in enumerate(self.causes, 1))

    def to_dict(self) -> dict:
        return {"frame": self.frame, "ok": self.ok, "psnr": _num(self.psnr), "threshold": self.threshold,
                "cameras": list(self.names), "psnr_per_camera": [_num(v) for v in self.psnr_per_camera],
                "coverage_per_camera": [_num(v) for v in self.coverage_per_camera], "causes": list(self.causes)}


def _num(v):
    v = float(v)
    return round(v, 4) if math.isfinite(v) else None


def first_frames(videos: Sequence[str], *, missing: str = "raise"):
    """uint8 [C,H,W,3] RGB: the first decoded frame of each video (all of one size).

    ``missing="skip"``: a video whose first frame does not decode is left out instead of raising ValueError; returns
    (uint8 [C',H,W,3], the indices of the C' videos that gave a frame)."""
    from .codec.encode import iter_video_frames
    from .codec.errors import CodecError

    out, have = [], []
    for i, p in enumerate(videos):
        it = iter_video_frames(p)
        try:
            frame = next(it, None)
        except CodecError:
            if missing != "skip":
                raise
            frame = None
        finally:
            it.close()
        if frame is None:
            if missing == "skip":
                continue
            raise ValueError(f"{p}: no frame decodes")
        out.append(frame)
        have.append(i)
    if missing == "skip":
        return (np.stack(out) if out else np.zeros((0, 1, 1, 3), np.uint8)), have
    return np.stack(out)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    m = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if m == 0 else -10.0 * math.log10(m)


def check_alignment(gaussians, rig, images: np.ndarray, *, background=(0.0, 0.0, 0.0), min_psnr: float = DEFAULT_MIN_PSNR,
                    rasterizer=None, training_cameras: dict | None = None, frame: int = 0) -> AlignmentReport:
    """Render ``gaussians`` at every camera of ``rig`` and compare with ``images``.

    Args:
        gaussians: the keyframe, on the rasterizer's device.
        rig: the C train cameras (the calibration).
        images: uint8 [C,H,W,3] their decoded frame ``frame``, rig order.
        background: RGB in [0,1] of the dataset.
        min_psnr: the threshold, dB.
        rasterizer: a :class:`~codgs_warp.rendering.Rasterizer` to reuse (None: a new one on the keyframe's device).
        training_cameras: the cameras the keyframe was trained with, as :func:`codgs_warp.io.keyframes.read_inria_cameras`
            returns them (an INRIA ``cameras.json``), to tell a keyframe of another coordinate frame apart.
    Returns:
        an :class:`AlignmentReport`; ``causes`` lists, when the check fails: cameras whose render matches another
        camera's video (swapped or misnamed videos), a training ``cameras.json`` that places the cameras elsewhere,
        a keyframe that covers little of the views, and the general causes (another coordinate frame, another
        image scale).
    """
    from .rendering import Rasterizer

    images = np.asarray(images)
    C, H, W = rig.count, rig.height, rig.width
    if images.shape != (C, H, W, 3):
        raise ValueError(f"alignment check: {images.shape[0] if images.ndim == 4 else '?'} frames of shape {images.shape[1:]} "
                         f"for {C} cameras of {W}x{H}")
    raster = rasterizer or Rasterizer(device=gaussians.device)
    buf = raster.render(gaussians, rig, mode="rgb", background=background)
    rgb = np.clip(buf.rgb.numpy().reshape(C, H, W, 3), 0.0, 1.0)
    alpha = buf.alpha.numpy().reshape(C, H, W)
    ref = images.astype(np.float32) / 255.0
    psnr = [_psnr(rgb[c], ref[c]) for c in range(C)]
    coverage = [float((alpha[c] > 0.5).mean()) for c in range(C)]
    finite = [p for p in psnr if math.isfinite(p)]
    mean = float(np.mean(finite)) if finite else math.inf
    med = float(np.median(finite)) if finite else math.inf
    outliers = [c for c in range(C) if psnr[c] < min(min_psnr, med - 10.0)]
    ok = mean >= min_psnr and not outliers
    causes = [] if ok else _likely_causes(rig, rgb, ref, psnr, coverage, outliers, min_psnr, training_cameras)
    return AlignmentReport(frame=int(frame), names=list(rig.names), psnr_per_camera=psnr, coverage_per_camera=coverage,
                           psnr=mean, threshold=float(min_psnr), ok=bool(ok), causes=causes)


def _likely_causes(rig, rgb: np.ndarray, ref: np.ndarray, psnr: list[float], coverage: list[float], outliers: list[int],
                   min_psnr: float, training_cameras: dict | None) -> list[str]:
    """Why a failed check failed, most specific first: renders that match another camera's video (swapped videos), a
    training ``cameras.json`` that places the cameras elsewhere, and the general causes (another coordinate frame,
    little coverage, another image scale)."""
    C = rig.count
    causes: list[str] = []
    bad = [c for c in range(C) if psnr[c] < min_psnr] or outliers
    swaps = []
    for c in bad:
        scores = [(_psnr(rgb[c], ref[d]), d) for d in range(C) if d != c]
        if scores:
            best, d = max(scores)
            if best >= min_psnr and best > psnr[c] + 3.0:
                swaps.append(f"{rig.names[c]}'s render matches the video of {rig.names[d]} ({best:.1f} dB)")
    if swaps:
        causes.append("wrong camera order: " + "; ".join(swaps[:4]) + " — the videos are assigned to the wrong cameras "
                      "(check the video names against the calibration's camera / image names).")
    if training_cameras:
        common = [n for n in rig.names if n in training_cameras]
        if common:
            centers = rig.centers
            extent = max(float(np.ptp(centers, axis=0).max()), 1e-6)
            d = [float(np.linalg.norm(training_cameras[n]["center"] - centers[rig.names.index(n)])) for n in common]
            if max(d) > 0.01 * extent:
                causes.append(f"the keyframe's cameras.json places the cameras up to {max(d):.3g} units from the calibration's "
                              f"({len(common)} cameras compared, rig extent {extent:.3g}): the keyframe was trained with another "
                              "calibration or in another coordinate frame.")
    if len(bad) > C // 2 or not swaps:
        cov = float(np.mean(coverage))
        where = f" (it covers {cov:.0%} of the views on average)" if cov < 0.05 else ""
        causes.append(f"keyframe trained in another coordinate frame{where}: train it on frame 0 in this calibration's frame "
                      "(the same COLMAP model; no re-centring, re-orientation or re-scaling by the trainer).")
        causes.append("wrong image scale: the calibration's intrinsics describe another resolution than the keyframe was "
                      "trained at or the videos show (e.g. a model of downsampled images).")
    return causes
