"""The alignment check: does the keyframe match the calibration and the videos before anything is streamed?

The keyframe of frame 0 is rendered at every train camera and compared with the decoded frame 0 of that camera's
stream, on two counts, each judged against what the data itself allows (nothing is a fixed number of dB):

* **structure**: the correlation of the render's luminance gradients with those of the camera's own frame, against
  the best *wrong* assignment (the same render against every other camera's frame). It must beat the wrong one by
  half the way to the correlation that the pictures' noise floor allows (a perfect render of a noisy frame). A
  keyframe shifted or turned, of another coordinate frame, or videos assigned to the wrong cameras fail here.
* **colour**: the render's PSNR against the frame must be a quarter of the way (in dB) from the frame's own mean
  colour (the PSNR of a flat picture of that colour: what a keyframe of the right brightness but no content scores)
  to the noise floor (the PSNR of the frame's own noise, estimated from its finest detail, at most
  :data:`CODEC_FLOOR_DB`). A keyframe with the
  right structure and the wrong colours fails here. ``min_psnr`` replaces this threshold when given.

The noise floor (sigma, 8-bit levels) is estimated per picture from the residual of a 3x3 Laplacian-difference
filter (Immerkaer's estimator). The check fails when half the cameras or more fail a test, or when renders match
other cameras' videos (swapped videos); fewer cameras failing alone are named (a damaged frame 0, or a foreign
video) without failing it. A failed check names the failing cameras, the figures and thresholds, and the likely
causes (:meth:`AlignmentReport.message`); the stream controller stops with it unless told to go on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .codec.encode import iter_video_frames
from .codec.errors import CodecError
from .rendering import Rasterizer

__all__ = [
    "AlignmentReport",
    "check_alignment",
    "first_frames",
    "noise_sigma",
    "DEFAULT_MIN_PSNR",
    "COLOUR_SHARE",
    "STRUCTURE_SHARE",
]

DEFAULT_MIN_PSNR = None
"""No fixed threshold: by default the PSNR threshold of each camera is derived from its frame (module doc)."""

CODEC_FLOOR_DB = 40.0
"""dB: the noise floor's PSNR is taken as at most this. A lossy stream decodes to about 40 dB of its source at the
qualities cameras and our re-encodes use, and it smooths the sensor noise that the estimator sees, so a clean
picture's floor is the codec's, not its noise's."""

COLOUR_SHARE = 0.25
"""The colour test: the share, in dB, of the way from the frame's mean-colour PSNR to its noise-floor PSNR that the
render must reach."""

STRUCTURE_SHARE = 0.5
"""The structure test: the share of the way from the best wrong assignment's gradient correlation to the noise
floor's that the camera's own must reach (the margin)."""


@dataclass
class AlignmentReport:
    """Result of :func:`check_alignment`.

    Attributes:
        frame: the frame compared (0).
        names: the C train cameras compared.
        psnr_per_camera: [C] dB of the keyframe's render against the decoded frame.
        coverage_per_camera: [C] fraction of the pixels the keyframe covers (alpha > 0.5).
        psnr: mean of ``psnr_per_camera`` (dB); threshold: mean of ``threshold_per_camera``.
        ok: every camera passes both tests (module doc), or fewer than half fail and no videos are swapped (those
            cameras are then named in ``failed`` and ``causes``: a damaged frame or a foreign video, not a wrong
            keyframe).
        causes: the likely causes when not ok, most likely first (each a sentence naming what to check).
        threshold_per_camera: [C] dB the render must reach (derived, or ``min_psnr``).
        noise_sigma_per_camera: [C] noise floor of the decoded frame, std in 8-bit levels.
        noise_psnr_per_camera / flat_psnr_per_camera: [C] dB of the noise floor / of the frame's mean colour.
        structure_per_camera: [C] gradient correlation of the render with the camera's own frame.
        structure_wrong_per_camera: [C] the best of it with any other camera's frame (0 for a single camera; a camera
            whose frame is this one's up to noise, a duplicate, is not counted).
        structure_needed_per_camera: [C] what the own correlation must reach (the wrong one plus the margin).
        failed: names of the cameras that fail, each with "structure" and / or "colour".
    """

    frame: int
    names: list[str]
    psnr_per_camera: list[float]
    coverage_per_camera: list[float]
    psnr: float
    threshold: float
    ok: bool
    causes: list[str] = field(default_factory=list)
    threshold_per_camera: list[float] = field(default_factory=list)
    noise_sigma_per_camera: list[float] = field(default_factory=list)
    noise_psnr_per_camera: list[float] = field(default_factory=list)
    flat_psnr_per_camera: list[float] = field(default_factory=list)
    structure_per_camera: list[float] = field(default_factory=list)
    structure_wrong_per_camera: list[float] = field(default_factory=list)
    structure_needed_per_camera: list[float] = field(default_factory=list)
    failed: dict = field(default_factory=dict)

    def rule(self) -> str:
        """How the thresholds were derived, with this frame's figures (one sentence)."""
        if not self.names:
            return ""
        sig = float(np.mean(self.noise_sigma_per_camera)) if self.noise_sigma_per_camera else float("nan")
        flat = float(np.mean(self.flat_psnr_per_camera)) if self.flat_psnr_per_camera else float("nan")
        noise = float(np.mean(self.noise_psnr_per_camera)) if self.noise_psnr_per_camera else float("nan")
        return (
            f"colour: PSNR >= {self.threshold:.1f} dB, a quarter of the way from the frames' mean colour ({flat:.1f} "
            f"dB) to their noise floor ({noise:.1f} dB: noise sigma {sig:.2f} levels, at most the codec's "
            f"{CODEC_FLOOR_DB:g} dB); structure: gradient correlation with the camera's own frame at least halfway "
            "from the best wrong camera's to the noise floor's"
        )

    def failures(self, limit: int = 4) -> str:
        """The failing cameras (up to ``limit``) with their figures and what they needed, "; "-separated."""
        parts = []
        for n, why in list(self.failed.items())[:limit]:
            c = self.names.index(n)
            bits = []
            if "structure" in why:
                bits.append(
                    f"structure {self.structure_per_camera[c]:.2f} (best wrong camera "
                    f"{self.structure_wrong_per_camera[c]:.2f}, needs {self.structure_needed_per_camera[c]:.2f})"
                )
            if "colour" in why:
                bits.append(f"PSNR {self.psnr_per_camera[c]:.1f} dB (needs {self.threshold_per_camera[c]:.1f})")
            parts.append(f"{n}: " + ", ".join(bits))
        more = f" and {len(self.failed) - limit} more" if len(self.failed) > limit else ""
        return "; ".join(parts) + more

    def message(self) -> str:
        """One paragraph: the failing cameras with their figures and thresholds, and the likely causes."""
        head = (
            "alignment check failed: the keyframe rendered at the train cameras does not match their decoded frame "
            f"{self.frame} ({self.psnr:.1f} dB PSNR, mean over {len(self.names)} cameras; {len(self.failed)} fail: "
            f"{self.failures()}). Thresholds from the data: {self.rule()}"
        )
        if not self.causes:
            return head
        return head + ". Likely causes: " + " ".join(f"({k}) {c}" for k, c in enumerate(self.causes, 1))

    def to_dict(self) -> dict:
        return {
            "frame": self.frame,
            "ok": self.ok,
            "psnr": _num(self.psnr),
            "threshold": _num(self.threshold),
            "cameras": list(self.names),
            "psnr_per_camera": [_num(v) for v in self.psnr_per_camera],
            "coverage_per_camera": [_num(v) for v in self.coverage_per_camera],
            "causes": list(self.causes),
            "threshold_per_camera": [_num(v) for v in self.threshold_per_camera],
            "noise_sigma_per_camera": [_num(v) for v in self.noise_sigma_per_camera],
            "noise_psnr_per_camera": [_num(v) for v in self.noise_psnr_per_camera],
            "flat_psnr_per_camera": [_num(v) for v in self.flat_psnr_per_camera],
            "structure_per_camera": [_num(v) for v in self.structure_per_camera],
            "structure_wrong_per_camera": [_num(v) for v in self.structure_wrong_per_camera],
            "structure_needed_per_camera": [_num(v) for v in self.structure_needed_per_camera],
            "failed": {k: list(v) for k, v in self.failed.items()},
        }


def _num(v):
    v = float(v)
    return round(v, 4) if math.isfinite(v) else None


def first_frames(videos: Sequence[str], *, missing: str = "raise"):
    """uint8 [C,H,W,3] RGB: the first decoded frame of each video (all of one size).

    ``missing="skip"``: a video whose first frame does not decode is left out instead of raising ValueError; returns
    (uint8 [C',H,W,3], the indices of the C' videos that gave a frame)."""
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


def noise_sigma(image: np.ndarray) -> float:
    """Noise floor of a picture, std in 8-bit levels per channel (Immerkaer's estimator: the mean absolute response of
    the 3x3 Laplacian-difference mask, which cancels planes and ramps, on each channel; the median over channels).

    ``image``: [H,W,3] float in [0,1] or uint8."""
    a = np.asarray(image)
    x = a.astype(np.float64) * (1.0 if a.dtype == np.uint8 else 255.0)
    H, W = x.shape[:2]
    if H < 3 or W < 3:
        return 0.0
    # mask [[1,-2,1],[-2,4,-2],[1,-2,1]], valid part only
    r = (
        x[:-2, :-2]
        - 2 * x[:-2, 1:-1]
        + x[:-2, 2:]
        - 2 * x[1:-1, :-2]
        + 4 * x[1:-1, 1:-1]
        - 2 * x[1:-1, 2:]
        + x[2:, :-2]
        - 2 * x[2:, 1:-1]
        + x[2:, 2:]
    )
    sig = math.sqrt(math.pi / 2.0) * np.abs(r).reshape(-1, x.shape[2]).mean(0) / 6.0
    return float(np.median(sig))


def _gradients(x: np.ndarray) -> np.ndarray:
    """Luminance gradients (forward differences), mean removed: [H-1, W-1, 2]."""
    y = x.mean(-1)
    g = np.stack([np.diff(y, axis=1)[:-1], np.diff(y, axis=0)[:, :-1]], -1)
    return g - g.mean((0, 1))


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    den = math.sqrt(float((a * a).sum()) * float((b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


def check_alignment(
    gaussians,
    rig,
    images: np.ndarray,
    *,
    background=(0.0, 0.0, 0.0),
    min_psnr: float | None = DEFAULT_MIN_PSNR,
    rasterizer=None,
    training_cameras: dict | None = None,
    frame: int = 0,
) -> AlignmentReport:
    """Render ``gaussians`` at every camera of ``rig`` and compare with ``images`` (the module doc says how).

    Args:
        gaussians: the keyframe, on the rasterizer's device.
        rig: the C train cameras (the calibration).
        images: uint8 [C,H,W,3] their decoded frame ``frame``, rig order.
        background: RGB in [0,1] of the dataset.
        min_psnr: a fixed PSNR threshold, dB, instead of the one derived from each frame (None).
        rasterizer: a :class:`~codgs_warp.rendering.Rasterizer` to reuse (None: a new one on the keyframe's device).
        training_cameras: the cameras the keyframe was trained with, as
        :func:`codgs_warp.io.keyframes.read_inria_cameras`
            returns them (an INRIA ``cameras.json``), to tell a keyframe of another coordinate frame apart.
    Returns:
        an :class:`AlignmentReport`; ``causes`` lists, when the check fails: cameras whose render matches another
        camera's video (swapped or misnamed videos), a training ``cameras.json`` that places the cameras elsewhere,
        a keyframe that covers little of the views, and the general causes (another coordinate frame, wrong colours,
        another image scale).
    """
    images = np.asarray(images)
    rgb, alpha, ref = _render_at_cameras(gaussians, rig, images, background, rasterizer)
    C = rig.count
    coverage = [float((alpha[c] > 0.5).mean()) for c in range(C)]
    colour = _colour_test(images, rgb, ref, min_psnr)
    own, wrong, needed = _structure_test(rgb, ref, colour["sigma"])
    psnr, thresholds = colour["psnr"], colour["thresholds"]
    failed = _failed_cameras(rig.names, own, needed, psnr, thresholds)
    finite = [p for p in psnr if math.isfinite(p)]
    mean = float(np.mean(finite)) if finite else math.inf
    ok, causes = _verdict(rig, rgb, ref, psnr, coverage, thresholds, training_cameras, failed)
    return AlignmentReport(
        frame=int(frame),
        names=list(rig.names),
        psnr_per_camera=psnr,
        coverage_per_camera=coverage,
        psnr=mean,
        threshold=float(np.mean(thresholds)) if thresholds else 0.0,
        ok=bool(ok),
        causes=causes,
        threshold_per_camera=thresholds,
        noise_sigma_per_camera=colour["sigma"],
        noise_psnr_per_camera=colour["noise_db"],
        flat_psnr_per_camera=colour["flat_db"],
        structure_per_camera=own,
        structure_wrong_per_camera=wrong,
        structure_needed_per_camera=needed,
        failed=failed,
    )


def _render_at_cameras(
    gaussians, rig, images: np.ndarray, background, rasterizer
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keyframe rendered at the C cameras of ``rig`` and their frames to compare with: (rgb float32 [C,H,W,3]
    clipped to [0,1], alpha float32 [C,H,W], the frames as float32 [C,H,W,3] in [0,1]). ValueError when ``images``
    (uint8 [C,H,W,3]) is not one frame per camera at the calibration's size."""
    C, H, W = rig.count, rig.height, rig.width
    if images.shape != (C, H, W, 3):
        raise ValueError(
            f"alignment check: {images.shape[0] if images.ndim == 4 else '?'} frames of shape {images.shape[1:]} "
            f"for {C} cameras of {W}x{H}"
        )
    raster = rasterizer or Rasterizer(device=gaussians.device)
    buf = raster.render(gaussians, rig, mode="rgb", background=background)
    rgb = np.clip(buf.rgb.numpy().reshape(C, H, W, 3), 0.0, 1.0)
    alpha = buf.alpha.numpy().reshape(C, H, W)
    ref = images.astype(np.float32) / 255.0
    return rgb, alpha, ref


def _colour_test(images: np.ndarray, rgb: np.ndarray, ref: np.ndarray, min_psnr: float | None) -> dict[str, list]:
    """The colour test's figures per camera (module doc): ``psnr`` of the render (dB), the frame's noise ``sigma``
    (8-bit levels), its noise floor ``noise_db`` (at most :data:`CODEC_FLOOR_DB`) and mean-colour ``flat_db``, and the
    ``thresholds`` the render must reach (derived from those two, or ``min_psnr`` for every camera)."""
    C = rgb.shape[0]
    psnr = [_psnr(rgb[c], ref[c]) for c in range(C)]
    sigma = [noise_sigma(images[c]) for c in range(C)]
    noise_db = [min(20.0 * math.log10(255.0 / max(s, 1e-3)), CODEC_FLOOR_DB) for s in sigma]
    flat_db = [_psnr(np.broadcast_to(ref[c].mean((0, 1)), ref[c].shape), ref[c]) for c in range(C)]
    if min_psnr is None:
        thresholds = [f + COLOUR_SHARE * max(n - f, 0.0) for f, n in zip(flat_db, noise_db)]
    else:
        thresholds = [float(min_psnr)] * C
    return {"psnr": psnr, "sigma": sigma, "noise_db": noise_db, "flat_db": flat_db, "thresholds": thresholds}


def _structure_test(
    rgb: np.ndarray, ref: np.ndarray, sigma: list[float]
) -> tuple[list[float], list[float], list[float]]:
    """The structure test's figures per camera (module doc): (the render's gradient correlation with the camera's own
    frame, the best of it with any other camera's frame, what the own one must reach: the wrong one plus
    :data:`STRUCTURE_SHARE` of the way to the ceiling that the frame's noise ``sigma``, 8-bit levels, allows)."""
    C = rgb.shape[0]
    g_ref = [_gradients(ref[c]) for c in range(C)]
    g_rnd = [_gradients(rgb[c]) for c in range(C)]
    own = [_correlation(g_rnd[c], g_ref[c]) for c in range(C)]
    ceilings = []
    for c in range(C):
        # gradient power of the frame; its noise's is 2 sigma^2 (two pixels) per component
        var = float((g_ref[c] ** 2).mean())
        noise_var = 2.0 * (sigma[c] / 255.0) ** 2 / 3.0  # luminance: the mean of three channels' independent noise
        ceilings.append(math.sqrt(max(0.0, 1.0 - noise_var / var)) if var > 0 else 0.0)
    wrong, needed = [], []
    for c in range(C):
        # another camera whose frame is this one's up to noise (a duplicated camera) is no wrong assignment
        others = [d for d in range(C) if d != c and _correlation(g_ref[c], g_ref[d]) < 0.95 * ceilings[c]]
        wrong.append(max([_correlation(g_rnd[c], g_ref[d]) for d in others] or [0.0]))
        needed.append(wrong[c] + STRUCTURE_SHARE * max(ceilings[c] - wrong[c], 0.0))
    return own, wrong, needed


def _failed_cameras(
    names: list[str], own: list[float], needed: list[float], psnr: list[float], thresholds: list[float]
) -> dict[str, list[str]]:
    """The cameras that fail a test: name -> "structure" (own gradient correlation below what it needs) and / or
    "colour" (PSNR, dB, below the threshold), in rig order."""
    failed: dict[str, list[str]] = {}
    for c, name in enumerate(names):
        why = []
        if own[c] < needed[c]:
            why.append("structure")
        if psnr[c] < thresholds[c]:
            why.append("colour")
        if why:
            failed[name] = why
    return failed


def _verdict(
    rig,
    rgb: np.ndarray,
    ref: np.ndarray,
    psnr: list[float],
    coverage: list[float],
    thresholds: list[float],
    training_cameras: dict | None,
    failed: dict,
) -> tuple[bool, list[str]]:
    """(ok, causes) of the check from the ``failed`` cameras (name -> the tests it fails): the keyframe is wrong when
    half the cameras or more fail, or videos are swapped; a few cameras failing alone are named as their own problem
    (a damaged frame 0, another camera's video), not a verdict on the keyframe."""
    C = rig.count
    outliers = [c for c in range(C) if rig.names[c] in failed]
    causes = (
        _likely_causes(rig, rgb, ref, psnr, coverage, outliers, thresholds, training_cameras, failed) if failed else []
    )
    swapped = any(c.startswith("wrong camera order") for c in causes)
    ok = not failed or (2 * len(failed) < C and not swapped)
    if ok and failed:
        causes = [
            f"{', '.join(failed)} alone do{'es' if len(failed) == 1 else ''} not match the keyframe while the other "
            f"{C - len(failed)} cameras do: a damaged frame 0, or the video of another camera"
        ]
    return ok, causes


def _likely_causes(
    rig,
    rgb: np.ndarray,
    ref: np.ndarray,
    psnr: list[float],
    coverage: list[float],
    bad: list[int],
    thresholds: list[float],
    training_cameras: dict | None,
    failed: dict,
) -> list[str]:
    """Why a failed check failed, most specific first: renders that match another camera's video (swapped videos), a
    training ``cameras.json`` that places the cameras elsewhere, wrong colours on the right structure, and the
    general causes (another coordinate frame, little coverage, another image scale)."""
    C = rig.count
    causes: list[str] = []
    swaps = []
    for c in bad:
        scores = [(_psnr(rgb[c], ref[d]), d) for d in range(C) if d != c]
        if scores:
            best, d = max(scores)
            if best >= thresholds[d] and best > psnr[c] + 3.0:
                swaps.append(f"{rig.names[c]}'s render matches the video of {rig.names[d]} ({best:.1f} dB)")
    if swaps:
        causes.append(
            "wrong camera order: " + "; ".join(swaps[:4]) + " — the videos are assigned to the wrong cameras "
            "(check the video names against the calibration's camera / image names)."
        )
    if training_cameras:
        common = [n for n in rig.names if n in training_cameras]
        if common:
            centers = rig.centers
            extent = max(float(np.ptp(centers, axis=0).max()), 1e-6)
            d = [float(np.linalg.norm(training_cameras[n]["center"] - centers[rig.names.index(n)])) for n in common]
            if max(d) > 0.01 * extent:
                causes.append(
                    f"the keyframe's cameras.json places the cameras up to {max(d):.3g} units from the calibration's "
                    f"({len(common)} cameras compared, rig extent {extent:.3g}): the keyframe was trained with another "
                    "calibration or in another coordinate frame."
                )
    colour_only = [n for n, why in failed.items() if why == ["colour"]]
    if colour_only and len(colour_only) >= len(failed) / 2:
        causes.append(
            "wrong colours on the right structure: the keyframe is in place but its colours do not match the videos "
            "(another frame or capture's keyframe, colour channels swapped (BGR / RGB), another exposure or white "
            "balance, or SH coefficients written in another convention)."
        )
    structural = [n for n, why in failed.items() if "structure" in why]
    if structural and (len(structural) > C // 2 or not swaps):
        cov = float(np.mean(coverage))
        where = f" (it covers {cov:.0%} of the views on average)" if cov < 0.05 else ""
        causes.append(
            f"keyframe trained in another coordinate frame{where}: train it on frame 0 in this calibration's frame "
            "(the same COLMAP model; no re-centring, re-orientation or re-scaling by the trainer)."
        )
        causes.append(
            "wrong image scale: the calibration's intrinsics describe another resolution than the keyframe was "
            "trained at or the videos show (e.g. a model of downsampled images)."
        )
    return causes
