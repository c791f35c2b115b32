"""Frozen configuration dataclasses and presets.

:class:`UpdateConfig` configures the CoDGS motion update (paper sections 3.3-3.6, Algorithm 1).

Lengths are given *relative to a scene length scale* ``L`` so that one preset serves scenes of different size;
every relative length has an absolute override in metres (``*_m``; ``None`` = use the relative one).
``L`` is measured from the keyframe Gaussians by :func:`scene_length_scale`: the largest per-axis spread between
the 5th and 95th percentiles of the Gaussian means (a robust extent that ignores stray floaters), in metres.
"""

from __future__ import annotations

import functools
import math
import typing
from dataclasses import dataclass, fields, replace
from typing import Literal, Union

import numpy as np

__all__ = [
    "UpdateConfig",
    "AnchoredConfig",
    "TrackKnobs",
    "PRESETS",
    "DEFAULT_PRESET",
    "scene_length_scale",
    "chi2_quantile",
]

SamplesPerBlock = Union[Literal[1, 4, 16], Literal["all"]]


def scene_length_scale(means: np.ndarray, *, max_points: int = 200_000) -> float:
    """Robust extent of a point set, metres: ``max_k (q95_k - q5_k)`` over the axes k of ``means`` [N,3].

    A deterministic stride subsample of at most ``max_points`` points is used. Returns 1.0 for an empty set
    and never less than 1e-6.
    """
    m = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    if m.shape[0] == 0:
        return 1.0
    if m.shape[0] > max_points:
        m = m[:: int(math.ceil(m.shape[0] / max_points))]
    q = np.percentile(m, [5.0, 95.0], axis=0)
    return float(max(np.max(q[1] - q[0]), 1e-6))


def chi2_quantile(p_false: float, dof: int) -> float:
    """Upper ``p_false`` quantile of the chi-square distribution with ``dof`` degrees of freedom.

    Wilson-Hilferty approximation (relative error < 2 % for dof >= 3 and p_false >= 1e-6), with the normal
    quantile from Acklam's rational approximation; no SciPy needed.
    """
    if not 0.0 < p_false < 1.0:
        raise ValueError(f"chi2_quantile: p_false must lie in (0, 1), got {p_false}")
    z = _normal_upper_quantile(p_false)
    k = float(dof)
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


def _normal_upper_quantile(p: float) -> float:
    # Acklam's approximation of the inverse normal CDF at 1 - p (|error| < 1.2e-9).
    a = [
        -3.969683028665376e01,
        2.209460984245205e02,
        -2.759285104469687e02,
        1.383577518672690e02,
        -3.066479806614716e01,
        2.506628277459239e00,
    ]
    b = [
        -5.447609879822406e01,
        1.615858368580409e02,
        -1.556989798598866e02,
        6.680131188771972e01,
        -1.328068155288572e01,
    ]
    c = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e00,
        -2.549732539343734e00,
        4.374664141464968e00,
        2.938163982698783e00,
    ]
    d = [7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00]
    q = 1.0 - p
    if q < 0.02425:
        r = math.sqrt(-2.0 * math.log(q))
        return (((((c[0] * r + c[1]) * r + c[2]) * r + c[3]) * r + c[4]) * r + c[5]) / (
            (((d[0] * r + d[1]) * r + d[2]) * r + d[3]) * r + 1.0
        )
    if q > 1.0 - 0.02425:
        r = math.sqrt(-2.0 * math.log(1.0 - q))
        return -(((((c[0] * r + c[1]) * r + c[2]) * r + c[3]) * r + c[4]) * r + c[5]) / (
            (((d[0] * r + d[1]) * r + d[2]) * r + d[3]) * r + 1.0
        )
    r = q - 0.5
    t = r * r
    return (
        (((((a[0] * t + a[1]) * t + a[2]) * t + a[3]) * t + a[4]) * t + a[5])
        * r
        / (((((b[0] * t + b[1]) * t + b[2]) * t + b[3]) * t + b[4]) * t + 1.0)
    )


@functools.cache
def _closed_choices() -> dict[str, tuple]:
    """{field: its allowed values} for every field of :class:`UpdateConfig` annotated with a ``Literal`` (the closed
    choices), read from the annotations so that a new choice is declared once, in its type."""
    hints = typing.get_type_hints(UpdateConfig)
    return {name: typing.get_args(h) for name, h in hints.items() if typing.get_origin(h) is Literal}


@dataclass(frozen=True)
class TrackKnobs:
    """The photometric tracker's knobs (codgs_warp/track.py, kernels/track.py; ``track_iterations`` > 0 turns it on),
    a base of :class:`UpdateConfig` (whose fields they are). Beyond the paper: each voxel's rigid motion since the
    keyframe is tracked on the decoded train pictures from the cheapest of three starts (its own previous transform at
    constant velocity, the codec fit, staying put), not refined toward the codec fit."""

    track_iterations: int = 0
    """Damped Gauss-Newton steps per level and P-frame of the tracker (0: off; each accepted only where the cost
    falls, and a voxel stops once at the noise level)."""
    track_levels: int = 2
    """Levels of blur refined coarse to fine on the same voxels (1..4; each coarser level blurs twice as wide)."""
    track_scale: float = 0.05
    """Tracker voxel size, relative to L."""
    track_stride: int = 2
    """Pixels between the tracker's reference samples on each axis of the keyframe pictures."""
    track_huber: float = 3.0
    """Huber scale of the luminance residual, in units of the measured noise sigma (static content's residual)."""
    track_margin: float = 2.0
    """Guard: a voxel keeps its tracked pose where its Huber cost beats staying put's by ``z sigma^2 sqrt(n)`` (this
    z, >= 0; n its samples)."""
    track_f: float = 4.0
    """Guard: the tracked pose's six parameters must also buy more than ``track_f x 6`` x its own cost per residual
    degree of freedom (independent observations - 6; >= 0), like an F test: a voxel with few samples does not chase
    the noise."""
    track_weak: float = 0.02
    """Eigen-truncation: a step has no component along eigen-directions of the normal matrix below this fraction of
    its largest eigenvalue (motion the pictures barely see, such as along a forward-facing rig's rays), in [0, 1)."""
    track_quiet: float = 1.5
    """A voxel whose mean cost is within this factor of pure noise's (sigma^2 / 2) takes no step (>= 0)."""
    track_occlusion: bool = True
    """Occlusion test: a sample enters only where its moved depth is within ``track_occlusion_tol`` of the depth the
    model renders at the start pose (one depth render per P-frame)."""
    track_occlusion_tol: float = 0.03
    """Relative depth tolerance of the tracker's occlusion test (> 0)."""
    track_hold: bool = True
    """A voxel the codec update left at its keyframe pose (every Gaussian) stays put, at no cost."""
    track_velocity: bool = True
    """The t-1 start candidate is extrapolated at constant velocity (False: t-1's transform itself)."""
    track_compose: bool = False
    """A tracked voxel moves its Gaussians' codec poses by its correction of the codec's voxel fit (T_track T_codec^-1),
    keeping what the codec moved apart inside the voxel (False: every Gaussian takes the voxel's transform of its
    keyframe pose)."""
    track_attribution: bool = True
    """A Gaussian of a tracked voxel whose own samples cost no more at staying put stays put (a voxel straddling a
    moving part's edge does not drag the static content beside it); Gaussians without samples follow their voxel."""
    track_min_samples: int = 16
    """A voxel with fewer samples takes the codec fit (the pictures cannot tell six parameters apart)."""
    track_edge_tol: float | None = 0.02
    """Reference samples: a keyframe pixel whose 3 x 3 neighbours' depth differs by more than this (relative) is a
    silhouette and gives no sample (None: off)."""

    def _check_track(self) -> None:
        """The tracker's knobs (ValueError naming them)."""
        for name, lo, hi in (("track_iterations", 0, 64), ("track_levels", 1, 4), ("track_stride", 1, 64)) + (
            ("track_min_samples", 1, 1 << 20),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"UpdateConfig: {name} must be an integer in {lo}..{hi}, got {v!r}")
        if not (
            self.track_scale > 0
            and self.track_huber > 0
            and self.track_margin >= 0
            and self.track_f >= 0
            and 0 <= self.track_weak < 1
            and self.track_quiet >= 0
            and self.track_occlusion_tol > 0
            and (self.track_edge_tol is None or self.track_edge_tol > 0)
        ):
            raise ValueError(
                "UpdateConfig: track_scale, track_huber, track_occlusion_tol (and track_edge_tol when set) must be "
                "> 0, "
                "track_margin and track_quiet >= 0, track_weak in [0, 1); got "
                f"{self.track_scale}, {self.track_huber}, {self.track_occlusion_tol}, {self.track_edge_tol}, "
                f"{self.track_margin}, {self.track_quiet}, {self.track_weak}"
            )


@dataclass(frozen=True)
class UpdateConfig(TrackKnobs):
    """Configuration of one CoDGS P-frame update (lift -> voxels -> Kabsch -> select -> apply).

    Relative lengths are fractions of the scene length scale ``L`` (see the module docstring); set the
    matching ``*_m`` field to give the length in metres instead.
    """

    scales: tuple[float, ...] = (0.05,)
    """Voxel sizes s_1 > s_2 > ..., as fractions of L (dimensionless). Sorted descending on use."""
    scales_m: tuple[float, ...] | None = None
    """Absolute voxel sizes, metres; overrides ``scales`` when set."""

    tau_obs: Literal["auto", "fixed"] = "auto"
    """Observation floor: "fixed" is the paper's Eq. 8, max(tau_min, tau_0 (s/s_1)^2); "auto" derives it from the
    camera geometry (see :meth:`codgs_warp.motion.MotionUpdater.observation_floor`)."""
    tau_min: float = 8.0
    """Lower bound of the observation floor, correspondences (both modes)."""
    tau_0: float = 64.0
    """Floor at the coarsest scale s_1 in "fixed" mode, correspondences."""
    auto_fraction: float = 0.5
    """"auto" mode: the floor is this fraction of the expected correspondence count of a patch of size s
    (dimensionless)."""
    nominal_block_px: float = 256.0
    """"auto" mode: the mean codec block area assumed for the expected count, pixels (16x16 macroblocks)."""

    consensus: int = 2
    """K: minimum number of distinct cameras contributing to a valid voxel (Eq. 9)."""
    tau_mot: float = 0.05
    """Largest accepted correspondence length |p_d - p_s|, fraction of L (dimensionless)."""
    tau_mot_m: float | None = None
    """Absolute tau_mot, metres; overrides ``tau_mot`` when set."""
    tau_in: float = 0.005
    """Inlier tolerance on the fit residual r_i (Eq. 10), fraction of L (dimensionless)."""
    tau_in_m: float | None = None
    """Absolute tau_in, metres; overrides ``tau_in`` when set."""

    rule: Literal["ff", "fr", "ir", "own"] = "fr"
    """Per-Gaussian scale selection (Eq. 11): finest-first, fit-residual or inlier-ratio; ties go to the finer scale.
    Beyond the paper, "own" (``anchor="keyframe"``, voxels keyed by owner): the fit-residual rule evaluated on each
    Gaussian's own observations, not its voxel's average (FR for Gaussians that own none)."""
    samples_per_block: SamplesPerBlock = 4
    """MV samples per codec block: 1 (centre), 4 (2x2 grid), 16 (4x4 grid) or "all" (every pixel)."""
    depth_factor: float = 1.0
    """Depth is rendered on ``cameras.resized(depth_factor)`` and sampled at scaled pixel coordinates
    (dimensionless)."""
    alpha_threshold: float = 0.5
    """A depth sample whose accumulated alpha is below this counts as background and is dropped (dimensionless)."""

    significance: float | None = 1e-3
    """Beyond the paper: false-alarm probability of the test that a valid voxel moves at all. A voxel whose rigid
    fit does not explain significantly more than "static" (chi-square test on the residual drop, with the noise
    estimated from the rigid fit's residual and the samples of one block counted as one observation) gets the
    identity transform, so static content does not drift from codec noise. None = off (the paper's behaviour)."""
    fit: Literal["kabsch", "ray"] = "ray"
    """Per-voxel motion model: "ray" (beyond the paper; the default) fits R, t to the correspondences across their
    view rays only, removing the bias of Eq. 4's constant-depth lift (see kernels/kabsch.py); linearised at R = I
    (``refine_passes`` re-linearise it at the motion found). "kabsch" is the paper's Eq. 5-7."""
    anchor: Literal["previous", "keyframe"] = "previous"
    """Where each frame's motion vectors are lifted (see kernels/anchor.py). "previous": at the depth of the current
    Gaussians G(t-1), frame t's vectors only (the paper's Eq. 3-4). "keyframe" (beyond the paper): every pixel is
    traced back to the keyframe image through the GOP's vectors, lifted at the keyframe's own depth, carried to where
    the model has it now by its owning Gaussian's motion, and fitted against its view ray at frame t (needs
    ``fit="ray"``): a lag of the model is observed, and corrected, the next frame, and no depth is rendered per
    P-frame."""
    index_by: Literal["auto", "pd", "ps", "owner"] = "auto"
    """The point that picks a correspondence's voxel: "pd" its destination (the paper, Sec. 3.4), "ps" its source
    (the surface of G(t-1) that the lift read: the Gaussians are looked up at their t-1 positions, so the voxel then
    holds the Gaussians that rendered the observation), or "owner" (``anchor="keyframe"`` only) the current mean of the
    Gaussian that owns the observation in the keyframe, so an observation always reaches its own Gaussian's voxel
    (its surface point can lie a Gaussian's size away, across a cell border). "auto": "pd" for ``anchor="previous"``,
    "owner" for ``anchor="keyframe"``."""
    refine_passes: int = 0
    """Beyond the paper, ray fit only: Gauss-Newton passes after the first solve, each re-linearised at the motion
    found so far (one more pass over the correspondences each): large per-voxel rotations (a rolling ball turns ~20
    degrees a frame) are then fitted exactly instead of to first order. 0 = the single linearised solve."""
    robust_k: float | None = None
    """Beyond the paper, with ``refine_passes``: Huber weights in the refinement passes, min(1, k rho / |r_i|) with
    rho the voxel's RMS ray residual of the previous pass (dimensionless; None = plain least squares): correspondences
    that disagree with their voxel (a keyframe surface revealed behind a moving object) count less."""
    gaussian_prior: float | None = None
    """Beyond the paper, ``anchor="keyframe"`` only: per-Gaussian attribution (kernels/attribution.py). After the voxel
    motion, every Gaussian that it moved is translated by what its own observations still show across their rays,
    shrunk to the voxel's motion by a prior worth this many observations (dimensionless, > 0; None = off): a part that
    shares a voxel with another motion follows its own observations."""
    static_vote_by: Literal["voxel", "gaussian"] = "voxel"
    """Where ``static_vote`` is counted: per voxel (a voxel is held static), or, ``anchor="keyframe"`` only, per voxel
    and also per Gaussian over the observations it owns: a Gaussian observed still is held where it is (static content
    stays bit for bit), one observed moving takes no static voxel (in a voxel it shares with the floor it falls to a
    scale that moves), one not observed takes its voxels as the rule says."""
    moving_frames: int = 1
    """With ``static_vote_by="gaussian"``: frames in a row a Gaussian must be observed moving before it moves (>= 1;
    1 = at once). The codec's quarter-pel noise on static content comes and goes, real motion persists."""
    static_vote: float | None = None
    """Beyond the paper: a valid voxel is held static (identity) when at least this fraction of its correspondences
    show no image motion in this frame: their block's codec vector is exactly zero (dimensionless, in (0, 1]; None =
    off). The codec gives static content exact zero vectors, so this holds it still where the quarter-pel noise of the
    vectors (and, anchored, of the chains they build) would otherwise move it."""
    mv_smoothing: int = 0
    """Beyond the paper, ``anchor="keyframe"``: before chaining, the block-constant vectors are interpolated across
    each block from the 3 x 3 taps this many pixels apart that agree with the pixel's own vector (kernels/anchor.py,
    smooth_block_motion; pixels, 0 = off, 8 = half a macroblock): a turning part's vectors then vary inside a block
    as its motion does, and the chains drift less."""
    mv_refine: int = 0
    """Beyond the paper, ``anchor="keyframe"``: the painted block vectors re-estimated per 4x4 tile on the decoded
    pictures of frames t and t-1 before the origin maps are chained (kernels/mv_refine.py): each tile takes the vector
    of the blocks around it that matches its pixels best, then this many Lucas-Kanade steps of a translation (0 = off;
    -1 = the selection alone). A 16x16 block carries one vector over an object's edge and across a turning part; the
    loss ladder's rung 2d_true_fine measures what that costs. The stream then decodes the train pictures."""
    mv_refine_window: int = 12
    """``mv_refine``: side of the Lucas-Kanade window, pixels (the selection compares an 8-pixel window)."""
    ray_epsilon: float = 0.05
    """"ray" fit: weight kept on the along-ray residual (dimensionless, in (0, 1]; 1 = Kabsch's objective)."""
    photo_iterations: int = 0
    """Beyond the paper: Gauss-Newton iterations per P-frame of the photometric refinement (codgs_warp/photo.py,
    kernels/photo.py), which closes the loop on the decoded train pictures after the codec fit: each voxel's rigid
    motion is corrected against what the train cameras see now, and kept only where it beats both the keyframe pose
    and the codec fit by a margin derived from the pictures' noise (0 = off: the open-loop update; -1 = the guard
    alone, no Gauss-Newton step: each voxel, and within it each Gaussian by its own samples, keeps the codec fit or
    goes back to its keyframe pose, whichever the pictures prefer, and the frame falls back to the keyframe where the
    chosen state is worse than static on the train views: drift the codec adds to static content is undone)."""
    photo_stride: int = 2
    """Refinement: pixels between reference samples on each axis of the keyframe pictures (>= 1)."""
    photo_scale: float = 0.05
    """Refinement: voxel size of the rigid corrections, fraction of L (dimensionless); the Gaussians are grouped by
    their keyframe mean, so the groups are fixed for the GOP."""
    photo_levels: int = 1
    """Refinement: scales refined coarse to fine, each twice the size of the next, the finest ``photo_scale`` (>= 1):
    a coarse level pools the samples of a whole part, a fine one corrects locally where its samples support it."""
    photo_scale_m: float | None = None
    """Absolute refinement voxel size, metres; overrides ``photo_scale`` when set."""
    photo_huber: float = 5.0
    """Refinement: Huber scale of the photometric residual, in units of the measured noise sigma (dimensionless)."""
    photo_prior: float = 0.05
    """Refinement: weight of the prior toward the codec fit, a fraction of each block's mean eigenvalue of the normal
    matrix (translation, rotation) added to its diagonal (dimensionless, >= 0): it decides only the directions the
    pictures leave weak (the view direction of a forward-facing rig)."""
    photo_ray_prior: float = 3.0
    """Refinement: translation prior along each voxel's mean view direction m (the mean of its samples' unit rays),
    ``photo_ray_prior (trace / 3) m m^T`` (dimensionless, >= 0): |m| is near 1 where every camera looks the same way, so
    a forward-facing rig's depth direction, which its pictures barely see, keeps the codec fit; inside a dome |m| is
    near 0 and the prior vanishes."""
    photo_margin: float = 2.0
    """Refinement: a candidate pose must beat another by z sigma^2 sqrt(n) in Huber cost (n usable samples), this z
    (dimensionless, >= 0): the guard that keeps the model no worse than static beyond the pictures' noise."""
    photo_f: float = 4.0
    """Refinement: the refined motion's six parameters must lower its voxel's cost by more than this many times what
    six free parameters buy from the residual it leaves (``F 6 C_refined / (n - 6)``, an F test's ratio;
    dimensionless, >= 0): a voxel does not chase residuals its motion cannot explain (occlusions, new content)."""
    photo_correlation_px: float = 9.0
    """Refinement: image area, pixels, over which residuals are correlated (the 3 x 3 blur's footprint; the codec's
    transform blocks are 4 x 4); the guard counts ``n stride^2 / this`` independent observations of a voxel's n samples
    (>= 1)."""
    photo_edge_tol: float | None = 0.02
    """Refinement: keyframe pixels whose 3 x 3 neighbourhood spans a relative depth step above this (silhouettes,
    whose colour blends surfaces that move apart) give no reference sample (dimensionless; None = keep them)."""
    photo_min_samples: int = 16
    """Refinement: a voxel with fewer usable reference samples keeps the codec fit (>= 1)."""
    photo_occlusion: bool = True
    """Refinement: render the codec-updated model's depth for the train cameras and drop samples that project
    behind its surface (occluded at frame t)."""
    photo_occlusion_tol: float = 0.05
    """Refinement: relative depth tolerance of the occlusion test (dimensionless, > 0)."""
    photo_attribution: bool = True
    """Refinement: a voxel's refined correction is a proposal to each of its Gaussians, which a Gaussian whose own
    reference samples (those it owns in the keyframe) cost more there than at the codec pose declines: a voxel that
    straddles a moving part's edge does not drag the static content beside it along."""
    photo_keyframe_attribution: bool = True
    """Refinement: a voxel's return to its keyframe pose (the guard's choice where that pose beats the codec fit) is a
    proposal to each of its Gaussians too, which a Gaussian whose own samples cost more there than at the codec fit
    declines: a moving part in a voxel of mostly static content is not sent back with it (False: the whole voxel goes
    back)."""
    photo_hold: bool = True
    """Refinement: a Gaussian whose own codec observations show no image motion this frame (the codec update's still
    and home Gaussians, ``static_vote_by="gaussian"``) keeps the codec pose: where the codec sees no motion, the
    pictures' residual is the decoder's noise, not motion."""
    photo_exposure: bool = True
    """Refinement: estimate a per-camera gain and bias of the luminance from static-owned samples each frame, so a
    brightness change is not read as motion."""
    svd: Literal["float64", "float32"] = "float64"
    """Kabsch SVD precision: float64 ``wp.svd3`` + two float64 Newton steps, or float32 ``wp.svd3`` + four float64
    Newton steps (kernels/kabsch.py); both agree with np.linalg.svd to ~1e-12 in the tests. Choose by speed."""
    max_voxels: int = 1 << 18
    """Capacity of the voxel arrays per scale (voxels); more occupied voxels count as failed inserts."""
    max_probes: int = 64
    """Longest linear-probe sequence of the voxel hash table before an insert counts as failed."""

    def __post_init__(self):
        """Every field checked (ValueError naming it), in four groups read in this order: the lift and the fit, the
        anchored update's knobs and the tests, the photometric refinement, the tracker."""
        self._check_lift_and_fit()
        self._check_anchored_and_tests()
        self._check_photo()
        self._check_track()

    def _check_lift_and_fit(self) -> None:
        """Scales, the closed choices, the rule, samples per block, the fit and its refinement passes."""
        sc = self.scales_m if self.scales_m is not None else self.scales
        if len(sc) == 0 or any(not (float(s) > 0) for s in sc):
            raise ValueError(f"UpdateConfig: scales must be a non-empty tuple of positive sizes, got {sc}")
        for name, options in _closed_choices().items():  # every Literal-typed field, checked by one rule
            value = getattr(self, name)
            if value not in options:
                listed = ", ".join(repr(o) for o in options[:-1]) + f" or {options[-1]!r}"
                raise ValueError(f"UpdateConfig: {name} must be {listed}, got {value!r}")
        if self.rule == "own" and (self.anchor != "keyframe" or self.index_by not in ("auto", "owner")):
            raise ValueError(
                "UpdateConfig: rule='own' needs anchor='keyframe' with voxels keyed by owner (index_by 'auto' or "
                "'owner')"
            )
        if self.samples_per_block not in (1, 4, 16, "all"):
            raise ValueError(
                f"UpdateConfig: samples_per_block must be 1, 4, 16 or 'all', got {self.samples_per_block!r}"
            )
        if self.anchor == "keyframe" and self.fit != "ray":
            raise ValueError(
                "UpdateConfig: anchor='keyframe' needs fit='ray' (its correspondences are known across their view rays "
                "only)"
            )
        if (
            isinstance(self.refine_passes, bool)
            or not isinstance(self.refine_passes, int)
            or not 0 <= self.refine_passes <= 8
        ):
            raise ValueError(f"UpdateConfig: refine_passes must be an integer in 0..8, got {self.refine_passes!r}")
        if self.refine_passes and self.fit != "ray":
            raise ValueError("UpdateConfig: refine_passes refines the ray fit; it needs fit='ray'")
        if self.robust_k is not None and not self.robust_k > 0:
            raise ValueError(f"UpdateConfig: robust_k must be None or > 0, got {self.robust_k}")

    def _check_anchored_and_tests(self) -> None:
        """The anchored update's knobs (they need anchor='keyframe'), the static vote, the ray and consensus tests."""
        if self.index_by == "owner" and self.anchor != "keyframe":
            raise ValueError(
                "UpdateConfig: index_by='owner' needs anchor='keyframe' (only the anchored lift knows each "
                "observation's Gaussian)"
            )
        if self.gaussian_prior is not None and (self.anchor != "keyframe" or not self.gaussian_prior > 0):
            raise ValueError(
                "UpdateConfig: gaussian_prior must be None or > 0 and needs anchor='keyframe', got "
                f"{self.gaussian_prior!r}"
            )
        if self.static_vote_by == "gaussian" and self.anchor != "keyframe":
            raise ValueError(
                "UpdateConfig: static_vote_by='gaussian' needs anchor='keyframe' (only the anchored lift knows each "
                "observation's Gaussian)"
            )
        if (
            isinstance(self.mv_smoothing, bool)
            or not isinstance(self.mv_smoothing, int)
            or not 0 <= self.mv_smoothing <= 64
        ):
            raise ValueError(
                f"UpdateConfig: mv_smoothing must be an integer number of pixels in 0..64, got {self.mv_smoothing!r}"
            )
        if isinstance(self.mv_refine, bool) or not isinstance(self.mv_refine, int) or not -1 <= self.mv_refine <= 16:
            raise ValueError(
                f"UpdateConfig: mv_refine must be an integer in -1..16 (Lucas-Kanade steps; 0 off, -1 selection only), "
                f"got {self.mv_refine!r}"
            )
        if (
            isinstance(self.mv_refine_window, bool)
            or not isinstance(self.mv_refine_window, int)
            or not 4 <= self.mv_refine_window <= 32
        ):
            raise ValueError(
                f"UpdateConfig: mv_refine_window must be an integer number of pixels in 4..32, got "
                f"{self.mv_refine_window!r}"
            )
        if isinstance(self.moving_frames, bool) or not isinstance(self.moving_frames, int) or self.moving_frames < 1:
            raise ValueError(f"UpdateConfig: moving_frames must be an integer >= 1, got {self.moving_frames!r}")
        if self.static_vote is not None and not 0.0 < self.static_vote <= 1.0:
            raise ValueError(f"UpdateConfig: static_vote must be None or in (0, 1], got {self.static_vote}")
        if not 0.0 < self.ray_epsilon <= 1.0:
            raise ValueError(f"UpdateConfig: ray_epsilon must lie in (0, 1], got {self.ray_epsilon}")
        if not (self.depth_factor > 0):
            raise ValueError(f"UpdateConfig: depth_factor must be > 0, got {self.depth_factor}")
        if self.consensus < 1:
            raise ValueError(f"UpdateConfig: consensus must be >= 1, got {self.consensus}")
        if self.significance is not None and not 0.0 < self.significance < 1.0:
            raise ValueError(f"UpdateConfig: significance must be None or in (0, 1), got {self.significance}")

    def _check_photo(self) -> None:
        """The photometric refinement's knobs, and the voxel capacities."""
        if (
            isinstance(self.photo_levels, bool)
            or not isinstance(self.photo_levels, int)
            or not 1 <= self.photo_levels <= 4
        ):
            raise ValueError(f"UpdateConfig: photo_levels must be an integer in 1..4, got {self.photo_levels!r}")
        for name in ("photo_iterations", "photo_stride", "photo_min_samples"):
            v = getattr(self, name)
            lo = -1 if name == "photo_iterations" else 1
            if (
                isinstance(v, bool)
                or not isinstance(v, int)
                or not lo <= v <= (32 if name == "photo_iterations" else 1 << 20)
            ):
                raise ValueError(
                    f"UpdateConfig: {name} must be an integer >= "
                    f"{lo}{' and <= 32' if name == 'photo_iterations' else ''}, got {v!r}"
                )
        if not (self.photo_scale > 0) or (self.photo_scale_m is not None and not self.photo_scale_m > 0):
            raise ValueError(
                f"UpdateConfig: photo_scale (and photo_scale_m when set) must be > 0, got {self.photo_scale}, "
                f"{self.photo_scale_m}"
            )
        if (
            not (self.photo_huber > 0)
            or not (self.photo_prior >= 0)
            or not (self.photo_margin >= 0)
            or not (self.photo_f >= 0)
            or not (self.photo_ray_prior >= 0)
            or not (self.photo_correlation_px >= 1)
            or (self.photo_edge_tol is not None and not self.photo_edge_tol > 0)
            or not (self.photo_occlusion_tol > 0)
        ):
            raise ValueError(
                "UpdateConfig: photo_huber and photo_occlusion_tol must be > 0, photo_prior and photo_margin >= 0, got "
                f"{self.photo_huber}, {self.photo_occlusion_tol}, {self.photo_prior}, {self.photo_margin}"
            )
        if self.max_voxels < 1 or self.max_probes < 1:
            raise ValueError("UpdateConfig: max_voxels and max_probes must be >= 1")

    # ------------------------------------------------------------------ resolved lengths
    def scales_metres(self, length_scale: float) -> tuple[float, ...]:
        """Voxel sizes in metres, sorted descending (s_1 > s_2 > ...), for scene length scale L (metres)."""
        sc = self.scales_m if self.scales_m is not None else tuple(float(s) * length_scale for s in self.scales)
        return tuple(sorted((float(s) for s in sc), reverse=True))

    def tau_mot_metres(self, length_scale: float) -> float:
        """tau_mot in metres for scene length scale L (metres)."""
        return float(self.tau_mot_m) if self.tau_mot_m is not None else float(self.tau_mot) * length_scale

    def tau_in_metres(self, length_scale: float) -> float:
        """tau_in in metres for scene length scale L (metres)."""
        return float(self.tau_in_m) if self.tau_in_m is not None else float(self.tau_in) * length_scale

    def photo_scale_metres(self, length_scale: float) -> float:
        """The refinement's voxel size in metres for scene length scale L (metres)."""
        return float(self.photo_scale_m) if self.photo_scale_m is not None else float(self.photo_scale) * length_scale

    def fixed_floor(self, scales_m: tuple[float, ...]) -> tuple[float, ...]:
        """Eq. 8: max(tau_min, tau_0 (s/s_1)^2) per scale, correspondences."""
        s1 = scales_m[0]
        return tuple(max(float(self.tau_min), float(self.tau_0) * (s / s1) ** 2) for s in scales_m)

    @property
    def voxel_key(self) -> str:
        """The resolved ``index_by``: "pd", "ps" or "owner"."""
        if self.index_by != "auto":
            return self.index_by
        return "owner" if self.anchor == "keyframe" else "pd"

    @property
    def samples_per_axis(self) -> int:
        """Samples per block along each axis: 1, 2, 4, or 0 for "all" (every pixel)."""
        return {1: 1, 4: 2, 16: 4, "all": 0}[self.samples_per_block]

    @classmethod
    def compose(cls, *groups, **values) -> "UpdateConfig":
        """A configuration from groups of fields (frozen dataclasses whose fields are fields of this one, such as
        :class:`AnchoredConfig`) and single ``values``: the presets are composed so."""
        merged = {f.name: getattr(g, f.name) for g in groups for f in fields(g)}
        return cls(**merged, **values)

    def with_(self, **changes) -> "UpdateConfig":
        """A copy with ``changes`` applied (``dataclasses.replace``)."""
        return replace(self, **changes)

    @classmethod
    def preset(cls, name: str, **overrides) -> "UpdateConfig":
        """A preset of :data:`PRESETS` ("light" | "medium" | "heavy", or the paper's own "paper-light" |
        "paper-medium" | "paper-heavy"); ``overrides`` replace fields of the preset."""
        if name not in PRESETS:
            raise ValueError(f"UpdateConfig.preset: unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        return replace(PRESETS[name], **overrides)

    @classmethod
    def from_spec(cls, spec: str) -> "UpdateConfig":
        """A preset with knobs changed, written ``PRESET`` or ``PRESET:knob=value;knob=value`` (values as JSON, a bare
        word as a string: ``medium:mv_refine=4;mv_refine_window=16``): the benchmarks' way to name a variant of a
        preset beside the presets themselves. Raises ValueError naming an unknown preset, knob or a bad value."""
        import json

        name, _, rest = str(spec).partition(":")
        overrides = {}
        for kv in filter(None, (x.strip() for x in rest.split(";"))):
            key, eq, value = kv.partition("=")
            key = key.strip()
            if not eq or key not in {f.name for f in fields(cls)}:
                raise ValueError(
                    f"UpdateConfig.from_spec({spec!r}): {kv!r} is not knob=value with a knob of UpdateConfig"
                )
            try:
                overrides[key] = json.loads(value)
            except json.JSONDecodeError:
                overrides[key] = value.strip()  # a bare word: a string option (fixed, keyframe, all)
            if isinstance(overrides[key], list):
                overrides[key] = tuple(overrides[key])
        return cls.preset(name.strip(), **overrides)


@dataclass(frozen=True)
class AnchoredConfig:
    """The knobs only the keyframe-anchored update reads (:class:`~codgs_warp.update_strategies.AnchoredUpdate`),
    each documented on the :class:`UpdateConfig` field of the same name; the defaults leave them off. Presets compose
    it into an :class:`UpdateConfig` (:meth:`UpdateConfig.compose`); :meth:`of` reads it back from one."""

    static_vote_by: Literal["voxel", "gaussian"] = "voxel"
    """"gaussian": per-Gaussian static votes (kernels/attribution.py); "voxel": per voxel."""
    moving_frames: int = 1
    """Frames a Gaussian must be observed moving before it takes no static voxel (hysteresis)."""
    gaussian_prior: float | None = None
    """Per-Gaussian corrections towards their own observations, damped by this many observations' worth (None: off)."""
    mv_smoothing: int = 0
    """Smoothing radius of the painted block vectors before the origin maps are chained, pixels (0: off)."""
    mv_refine: int = 0
    """Lucas-Kanade steps of the per-tile vector refinement on the decoded pictures (0: off, -1: selection only)."""
    mv_refine_window: int = 12
    """Side of the refinement's Lucas-Kanade window, pixels."""

    @classmethod
    def of(cls, config: UpdateConfig) -> "AnchoredConfig":
        """The anchored knobs of ``config``."""
        return cls(**{f.name: getattr(config, f.name) for f in fields(cls)})


_PAPER = dict(
    fit="kabsch",
    significance=None,
    tau_obs="fixed",
    anchor="previous",
    index_by="pd",
    static_vote=None,
    refine_passes=0,
)

_ANCHORED_KNOBS = AnchoredConfig(static_vote_by="gaussian", gaussian_prior=4.0)
"""The anchored update's own knobs in this project's presets: per-Gaussian votes and corrections."""

_ANCHORED = dict(
    anchor="keyframe",
    scales=(0.05, 0.025, 0.0125),
    tau_mot=0.01,
    significance=None,
    static_vote=0.5,
    rule="own",
)

PRESETS: dict[str, UpdateConfig] = {
    "light": UpdateConfig.compose(_ANCHORED_KNOBS, samples_per_block=4, **_ANCHORED),
    "medium": UpdateConfig.compose(
        replace(_ANCHORED_KNOBS, mv_refine=-1), samples_per_block=16, photo_iterations=-1, **_ANCHORED
    ),
    "heavy": UpdateConfig.compose(
        replace(_ANCHORED_KNOBS, mv_refine=-1), samples_per_block=16, photo_iterations=-1, photo_stride=1, **_ANCHORED
    ),
    "medium-photo": UpdateConfig.compose(
        _ANCHORED_KNOBS, samples_per_block=16, photo_iterations=3, photo_keyframe_attribution=False, **_ANCHORED
    ),
    "medium-track": UpdateConfig.compose(
        replace(_ANCHORED_KNOBS, mv_refine=-1), samples_per_block=16, track_iterations=4, track_scale=0.025, **_ANCHORED
    ),
    "paper-light": UpdateConfig(scales=(0.2,), **_PAPER),
    "paper-medium": UpdateConfig(scales=(0.2, 0.1), **_PAPER),
    "paper-heavy": UpdateConfig(scales=(0.4, 0.2, 0.1), **_PAPER),
}
"""Update presets, relative to the scene length scale L.

"light" / "medium" / "heavy" are this project's update: the keyframe-anchored lift (``anchor="keyframe"``) at three
voxel scales (0.05, 0.025, 0.0125) L with per-Gaussian attribution (votes, the "own" rule, ``gaussian_prior``); they
trade speed for accuracy by the samples per codec block (4 / 16) and the closed loop's guard. Medium also re-chooses
each 4x4 tile's vector among its neighbours' on the decoded pictures (``mv_refine=-1``, kernels/mv_refine.py) and
runs the photometric guard alone on them (``photo_iterations=-1``: each voxel, and within it each Gaussian by its own
samples, keeps the codec fit or goes back to its keyframe pose, and the frame falls back to the keyframe where it is
worse than static on the train views), both of which the zoo favoured (benchmarks/results/
zoo_cpu_quality_variant_mv_refine.json, zoo_cpu_quality_variant_photo_guard.json). "heavy" is medium with the guard
reading every pixel of the keyframe pictures (``photo_stride=1``, four times medium's samples): on the zoo its
GOP-mean gain is medium's within the metric's noise on every scene but the 300-frame GOP, where it is 0.5 dB higher
(benchmarks/results/zoo_cpu_quality_variant_heavy.json; the previous heavy, two robust refinement passes of the ray
fit, was below medium on every zoo scene, zoo_cpu_quality_variant_light_heavy_guard.json).
"medium-photo" is the photometric refinement (the loop closed on the decoded train pictures, codgs_warp/photo.py) on
medium without the re-choice, which the zoo did not favour together with the refinement
(zoo_cpu_quality_variant_mv_refine_photo.json), and with the keyframe pose chosen per voxel
(``photo_keyframe_attribution=False``: per Gaussian it cost tiny-300's 300-frame GOP,
zoo_cpu_quality_variant_photo_guard.json).
"medium-track" is medium with the photometric tracker (codgs_warp/track.py) in place of the guard: each voxel's motion
since the keyframe tracked on the decoded train pictures from the cheapest of its own constant-velocity transform, the
codec fit and staying put, with the occlusion test at the start pose and a noise-margin guard, on voxels of 0.025 L
(on dome8, room10-arm and dome6-smooth its GOP-mean gain was higher there than at 0.05 L on each: +3.56 / +2.34 /
+2.99 dB against +3.13 / +2.28 / +2.30). On the zoo (benchmarks/results/zoo_cpu_quality_variant_track.json) its
GOP-mean gain is above medium's on 7 of the 8 domes (median +3.25 against +2.99 dB) but its last-frame median is lower
(+2.18 against +2.49) and it loses on the smooth and forward-facing scenes and the 300-frame GOP (worst -1.54 / -2.90
dB on tiny-300 against -0.35 / -0.31, static drift 24.7 mm there): "medium" stays the guard.
"paper-light" / "paper-medium" / "paper-heavy" are the paper's own update (Algorithm 1: the lift
at the depth of G(t-1), Kabsch, the fixed floor of Eq. 8, no significance test) at its 1 / 2 / 3 scales of 0.2 L and
half / twice that. What each costs and gains is measured in benchmarks/results/ (docs/RESULTS.md)."""

DEFAULT_PRESET: str = "medium"
"""The preset a run uses unless told otherwise (``codgs-warp run --preset``; the README's results table shows it)."""
