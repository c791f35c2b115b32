"""Frozen configuration dataclasses and presets.

:class:`UpdateConfig` configures the CoDGS motion update (paper sections 3.3-3.6, Algorithm 1). It is nested: one
frozen group per algorithm, each declared and validated beside the others here and read by the algorithm it
configures (the table is :data:`GROUPS`):

- ``lift``, :class:`LiftConfig`: the strategies' lift (which strategy, ``anchor``; samples per block, depth,
  tau_mot);
- ``voxels``, :class:`VoxelConfig`: the voxel stage (scales, the hash grid's key and capacity, the observation
  floor, the consensus K);
- ``rigid``, :class:`RigidConfig`: the per-voxel rigid fit (Kabsch or ray fit, its passes, the significance test);
- ``select``, :class:`SelectConfig`: the selection and application (the scale rule, the static vote);
- ``anchored``, :class:`AnchoredConfig`: the keyframe-anchored update's own knobs (``AnchoredUpdate``);
- ``photo``, :class:`PhotoConfig`: the photometric refinement (``photo.PhotometricRefiner``; flat names ``photo_*``);
- ``track``, :class:`TrackConfig`: the photometric tracker (``track.PhotoTracker``; flat names ``track_*``).

Flat names. Every knob keeps the one flat name it always had (``photo_huber`` is ``photo.huber``, ``consensus`` is
``voxels.consensus``): :meth:`UpdateConfig.flat` / :meth:`UpdateConfig.from_flat` convert, and ``metrics.json``,
``bench --presets NAME:knob=value``, ``--sweep``, the command line and the zoo speak only flat names. The constructor,
:meth:`UpdateConfig.with_` and :meth:`UpdateConfig.preset` take flat knobs too (``UpdateConfig(fit="kabsch")``),
applied on top of the groups given.

A group set to None. ``UpdateConfig(photo=None)`` (or a group left out) is that group's defaults, which for the
stages mean "off": ``photo`` and ``track`` are off at their defaults (``iterations=0``, flat ``photo_iterations=0`` /
``track_iterations=0``), and the anchored knobs are each off at theirs. The stored configuration always holds every
group (None is normalised to the defaults), so a reader never tests for None, a knob of a stage that is off keeps
the value it was given (``metrics.json`` records it, as before), and one configuration has one representation:
``from_flat(c.flat()) == c``, and ``from_flat(d).flat() == d`` for every flat dict ``d`` that names every knob. The
stages' own off-values are unchanged: ``photo.iterations`` 0 is off and -1 the guard alone; ``track.iterations`` 0 is
off; ``anchored`` acts only with ``lift.anchor="keyframe"``.

Lengths are given *relative to a scene length scale* ``L`` so that one preset serves scenes of different size;
every relative length has an absolute override in metres (``*_m``; ``None`` = use the relative one).
``L`` is measured from the keyframe Gaussians by :func:`scene_length_scale`: the largest per-axis spread between
the 5th and 95th percentiles of the Gaussian means (a robust extent that ignores stray floaters), in metres.
"""

from __future__ import annotations

import difflib
import functools
import json
import math
import typing
from dataclasses import dataclass, fields, replace
from typing import Literal, Union

import numpy as np

__all__ = [
    "UpdateConfig",
    "LiftConfig",
    "VoxelConfig",
    "RigidConfig",
    "SelectConfig",
    "AnchoredConfig",
    "PhotoConfig",
    "TrackConfig",
    "GROUPS",
    "FLAT",
    "flat_names",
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


def _is_int_in(v, lo: int, hi: int) -> bool:
    """Whether ``v`` is an int (not a bool) in lo..hi."""
    return not isinstance(v, bool) and isinstance(v, int) and lo <= v <= hi


@functools.cache
def _closed_choices(group: type) -> dict[str, tuple]:
    """{field: its allowed values} for every field of ``group`` annotated with a ``Literal`` (the closed choices), read
    from the annotations so that a new choice is declared once, in its type."""
    hints = typing.get_type_hints(group)
    return {name: typing.get_args(h) for name, h in hints.items() if typing.get_origin(h) is Literal}


def _check_choices(group) -> None:
    """Every ``Literal``-typed field of ``group`` holds one of its choices (ValueError naming its flat name)."""
    for name, options in _closed_choices(type(group)).items():
        value = getattr(group, name)
        if value not in options:
            listed = ", ".join(repr(o) for o in options[:-1]) + f" or {options[-1]!r}"
            raise ValueError(f"UpdateConfig: {type(group).PREFIX}{name} must be {listed}, got {value!r}")


@dataclass(frozen=True)
class LiftConfig:
    """The lift (group ``lift``): which strategy lifts the motion vectors to 3-D correspondences, how many samples a
    codec block gives and at what depth (:mod:`codgs_warp.update_strategies`, kernels/lift.py, kernels/anchor.py)."""

    PREFIX = ""
    """Flat names of this group: the field names themselves."""

    anchor: Literal["previous", "keyframe"] = "previous"
    """Where each frame's motion vectors are lifted (see kernels/anchor.py). "previous": at the depth of the current
    Gaussians G(t-1), frame t's vectors only (the paper's Eq. 3-4). "keyframe" (beyond the paper): every pixel is
    traced back to the keyframe image through the GOP's vectors, lifted at the keyframe's own depth, carried to where
    the model has it now by its owning Gaussian's motion, and fitted against its view ray at frame t (needs
    ``fit="ray"``): a lag of the model is observed, and corrected, the next frame, and no depth is rendered per
    P-frame."""
    samples_per_block: SamplesPerBlock = 4
    """MV samples per codec block: 1 (centre), 4 (2x2 grid), 16 (4x4 grid) or "all" (every pixel)."""
    depth_factor: float = 1.0
    """Depth is rendered on ``cameras.resized(depth_factor)`` and sampled at scaled pixel coordinates
    (dimensionless)."""
    alpha_threshold: float = 0.5
    """A depth sample whose accumulated alpha is below this counts as background and is dropped (dimensionless)."""
    tau_mot: float = 0.05
    """Largest accepted correspondence length |p_d - p_s|, fraction of L (dimensionless)."""
    tau_mot_m: float | None = None
    """Absolute tau_mot, metres; overrides ``tau_mot`` when set."""

    def __post_init__(self):
        """The closed choices, samples per block and the depth factor (ValueError naming them)."""
        _check_choices(self)
        if self.samples_per_block not in (1, 4, 16, "all"):
            raise ValueError(
                f"UpdateConfig: samples_per_block must be 1, 4, 16 or 'all', got {self.samples_per_block!r}"
            )
        if not (self.depth_factor > 0):
            raise ValueError(f"UpdateConfig: depth_factor must be > 0, got {self.depth_factor}")

    def tau_mot_metres(self, length_scale: float) -> float:
        """tau_mot in metres for scene length scale L (metres)."""
        return float(self.tau_mot_m) if self.tau_mot_m is not None else float(self.tau_mot) * length_scale

    @property
    def samples_per_axis(self) -> int:
        """Samples per block along each axis: 1, 2, 4, or 0 for "all" (every pixel)."""
        return {1: 1, 4: 2, 16: 4, "all": 0}[self.samples_per_block]


@dataclass(frozen=True)
class VoxelConfig:
    """The voxel stage (group ``voxels``): the scales of the hash grids, what keys a correspondence's voxel, their
    capacity, and when a voxel is valid (the observation floor of Eq. 8 and the consensus of Eq. 9;
    :func:`codgs_warp.update_stages.build_voxels`, kernels/voxel_hash.py)."""

    PREFIX = ""
    """Flat names of this group: the field names themselves."""

    scales: tuple[float, ...] = (0.05,)
    """Voxel sizes s_1 > s_2 > ..., as fractions of L (dimensionless). Sorted descending on use."""
    scales_m: tuple[float, ...] | None = None
    """Absolute voxel sizes, metres; overrides ``scales`` when set."""
    index_by: Literal["auto", "pd", "ps", "owner"] = "auto"
    """The point that picks a correspondence's voxel: "pd" its destination (the paper, Sec. 3.4), "ps" its source
    (the surface of G(t-1) that the lift read: the Gaussians are looked up at their t-1 positions, so the voxel then
    holds the Gaussians that rendered the observation), or "owner" (``anchor="keyframe"`` only) the current mean of the
    Gaussian that owns the observation in the keyframe, so an observation always reaches its own Gaussian's voxel
    (its surface point can lie a Gaussian's size away, across a cell border). "auto": "pd" for ``anchor="previous"``,
    "owner" for ``anchor="keyframe"``."""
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
    max_voxels: int = 1 << 18
    """Capacity of the voxel arrays per scale (voxels); more occupied voxels count as failed inserts."""
    max_probes: int = 64
    """Longest linear-probe sequence of the voxel hash table before an insert counts as failed."""

    def __post_init__(self):
        """The scales, the closed choices, the consensus and the capacities (ValueError naming them)."""
        sc = self.scales_m if self.scales_m is not None else self.scales
        if len(sc) == 0 or any(not (float(s) > 0) for s in sc):
            raise ValueError(f"UpdateConfig: scales must be a non-empty tuple of positive sizes, got {sc}")
        _check_choices(self)
        if self.consensus < 1:
            raise ValueError(f"UpdateConfig: consensus must be >= 1, got {self.consensus}")
        if self.max_voxels < 1 or self.max_probes < 1:
            raise ValueError("UpdateConfig: max_voxels and max_probes must be >= 1")

    def scales_metres(self, length_scale: float) -> tuple[float, ...]:
        """Voxel sizes in metres, sorted descending (s_1 > s_2 > ...), for scene length scale L (metres)."""
        sc = self.scales_m if self.scales_m is not None else tuple(float(s) * length_scale for s in self.scales)
        return tuple(sorted((float(s) for s in sc), reverse=True))

    def fixed_floor(self, scales_m: tuple[float, ...]) -> tuple[float, ...]:
        """Eq. 8: max(tau_min, tau_0 (s/s_1)^2) per scale, correspondences."""
        s1 = scales_m[0]
        return tuple(max(float(self.tau_min), float(self.tau_0) * (s / s1) ** 2) for s in scales_m)


@dataclass(frozen=True)
class RigidConfig:
    """The per-voxel rigid fit (group ``rigid``): the motion model, its refinement passes, the inlier tolerance and
    the test that a voxel moves at all (:func:`codgs_warp.update_stages.fit_voxels`, kernels/kabsch.py)."""

    PREFIX = ""
    """Flat names of this group: the field names themselves."""

    fit: Literal["kabsch", "ray"] = "ray"
    """Per-voxel motion model: "ray" (beyond the paper; the default) fits R, t to the correspondences across their
    view rays only, removing the bias of Eq. 4's constant-depth lift (see kernels/kabsch.py); linearised at R = I
    (``refine_passes`` re-linearise it at the motion found). "kabsch" is the paper's Eq. 5-7."""
    ray_epsilon: float = 0.05
    """"ray" fit: weight kept on the along-ray residual (dimensionless, in (0, 1]; 1 = Kabsch's objective)."""
    refine_passes: int = 0
    """Beyond the paper, ray fit only: Gauss-Newton passes after the first solve, each re-linearised at the motion
    found so far (one more pass over the correspondences each): large per-voxel rotations (a rolling ball turns ~20
    degrees a frame) are then fitted exactly instead of to first order. 0 = the single linearised solve."""
    robust_k: float | None = None
    """Beyond the paper, with ``refine_passes``: Huber weights in the refinement passes, min(1, k rho / |r_i|) with
    rho the voxel's RMS ray residual of the previous pass (dimensionless; None = plain least squares): correspondences
    that disagree with their voxel (a keyframe surface revealed behind a moving object) count less."""
    svd: Literal["float64", "float32"] = "float64"
    """Kabsch SVD precision: float64 ``wp.svd3`` + two float64 Newton steps, or float32 ``wp.svd3`` + four float64
    Newton steps (kernels/kabsch.py); both agree with np.linalg.svd to ~1e-12 in the tests. Choose by speed."""
    tau_in: float = 0.005
    """Inlier tolerance on the fit residual r_i (Eq. 10), fraction of L (dimensionless)."""
    tau_in_m: float | None = None
    """Absolute tau_in, metres; overrides ``tau_in`` when set."""
    significance: float | None = 1e-3
    """Beyond the paper: false-alarm probability of the test that a valid voxel moves at all. A voxel whose rigid
    fit does not explain significantly more than "static" (chi-square test on the residual drop, with the noise
    estimated from the rigid fit's residual and the samples of one block counted as one observation) gets the
    identity transform, so static content does not drift from codec noise. None = off (the paper's behaviour)."""

    def __post_init__(self):
        """The closed choices, the refinement passes and robust weights, the ray weight and the significance."""
        _check_choices(self)
        if not _is_int_in(self.refine_passes, 0, 8):
            raise ValueError(f"UpdateConfig: refine_passes must be an integer in 0..8, got {self.refine_passes!r}")
        if self.refine_passes and self.fit != "ray":
            raise ValueError("UpdateConfig: refine_passes refines the ray fit; it needs fit='ray'")
        if self.robust_k is not None and not self.robust_k > 0:
            raise ValueError(f"UpdateConfig: robust_k must be None or > 0, got {self.robust_k}")
        if not 0.0 < self.ray_epsilon <= 1.0:
            raise ValueError(f"UpdateConfig: ray_epsilon must lie in (0, 1], got {self.ray_epsilon}")
        if self.significance is not None and not 0.0 < self.significance < 1.0:
            raise ValueError(f"UpdateConfig: significance must be None or in (0, 1), got {self.significance}")

    def tau_in_metres(self, length_scale: float) -> float:
        """tau_in in metres for scene length scale L (metres)."""
        return float(self.tau_in_m) if self.tau_in_m is not None else float(self.tau_in) * length_scale


@dataclass(frozen=True)
class SelectConfig:
    """The selection and application (group ``select``): which scale each Gaussian takes, and when a valid voxel is
    held static (:func:`codgs_warp.update_stages.select_and_apply`, kernels/update.py)."""

    PREFIX = ""
    """Flat names of this group: the field names themselves."""

    rule: Literal["ff", "fr", "ir", "own"] = "fr"
    """Per-Gaussian scale selection (Eq. 11): finest-first, fit-residual or inlier-ratio; ties go to the finer scale.
    Beyond the paper, "own" (``anchor="keyframe"``, voxels keyed by owner): the fit-residual rule evaluated on each
    Gaussian's own observations, not its voxel's average (FR for Gaussians that own none)."""
    static_vote: float | None = None
    """Beyond the paper: a valid voxel is held static (identity) when at least this fraction of its correspondences
    show no image motion in this frame: their block's codec vector is exactly zero (dimensionless, in (0, 1]; None =
    off). The codec gives static content exact zero vectors, so this holds it still where the quarter-pel noise of the
    vectors (and, anchored, of the chains they build) would otherwise move it."""

    def __post_init__(self):
        """The rule's choices and the static vote's range (ValueError naming them)."""
        _check_choices(self)
        if self.static_vote is not None and not 0.0 < self.static_vote <= 1.0:
            raise ValueError(f"UpdateConfig: static_vote must be None or in (0, 1], got {self.static_vote}")


@dataclass(frozen=True)
class AnchoredConfig:
    """The knobs only the keyframe-anchored update reads (group ``anchored``;
    :class:`~codgs_warp.update_strategies.AnchoredUpdate`, ``anchor="keyframe"``); the defaults leave each off."""

    PREFIX = ""
    """Flat names of this group: the field names themselves."""

    static_vote_by: Literal["voxel", "gaussian"] = "voxel"
    """Where ``static_vote`` is counted: per voxel (a voxel is held static), or, ``anchor="keyframe"`` only, per voxel
    and also per Gaussian over the observations it owns: a Gaussian observed still is held where it is (static content
    stays bit for bit), one observed moving takes no static voxel (in a voxel it shares with the floor it falls to a
    scale that moves), one not observed takes its voxels as the rule says."""
    moving_frames: int = 1
    """With ``static_vote_by="gaussian"``: frames in a row a Gaussian must be observed moving before it moves (>= 1;
    1 = at once). The codec's quarter-pel noise on static content comes and goes, real motion persists."""
    gaussian_prior: float | None = None
    """Beyond the paper, ``anchor="keyframe"`` only: per-Gaussian attribution (kernels/attribution.py). After the voxel
    motion, every Gaussian that it moved is translated by what its own observations still show across their rays,
    shrunk to the voxel's motion by a prior worth this many observations (dimensionless, > 0; None = off): a part that
    shares a voxel with another motion follows its own observations."""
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

    def __post_init__(self):
        """The closed choices and every knob's range (ValueError naming it); that they need ``anchor="keyframe"`` is
        checked by :class:`UpdateConfig`, which knows the anchor."""
        _check_choices(self)
        if self.gaussian_prior is not None and not self.gaussian_prior > 0:
            raise ValueError(
                "UpdateConfig: gaussian_prior must be None or > 0 and needs anchor='keyframe', got "
                f"{self.gaussian_prior!r}"
            )
        if not _is_int_in(self.mv_smoothing, 0, 64):
            raise ValueError(
                f"UpdateConfig: mv_smoothing must be an integer number of pixels in 0..64, got {self.mv_smoothing!r}"
            )
        if not _is_int_in(self.mv_refine, -1, 16):
            raise ValueError(
                f"UpdateConfig: mv_refine must be an integer in -1..16 (Lucas-Kanade steps; 0 off, -1 selection only), "
                f"got {self.mv_refine!r}"
            )
        if not _is_int_in(self.mv_refine_window, 4, 32):
            raise ValueError(
                f"UpdateConfig: mv_refine_window must be an integer number of pixels in 4..32, got "
                f"{self.mv_refine_window!r}"
            )
        if isinstance(self.moving_frames, bool) or not isinstance(self.moving_frames, int) or self.moving_frames < 1:
            raise ValueError(f"UpdateConfig: moving_frames must be an integer >= 1, got {self.moving_frames!r}")

    @classmethod
    def of(cls, config: UpdateConfig) -> AnchoredConfig:
        """The anchored knobs of ``config`` (its ``anchored`` group)."""
        return config.anchored


@dataclass(frozen=True)
class PhotoConfig:
    """The photometric refinement's knobs (group ``photo``, flat names ``photo_*``; codgs_warp/photo.py,
    kernels/photo.py): the loop closed on the decoded train pictures after the codec fit. Off at its defaults
    (``iterations=0``)."""

    PREFIX = "photo_"
    """Flat names of this group: ``photo_`` + the field name."""
    ENTER = ("all", "moved")
    """The values of ``enter`` (``photo_enter``)."""

    iterations: int = 0
    """Beyond the paper: Gauss-Newton iterations per P-frame of the photometric refinement (codgs_warp/photo.py,
    kernels/photo.py), which closes the loop on the decoded train pictures after the codec fit: each voxel's rigid
    motion is corrected against what the train cameras see now, and kept only where it beats both the keyframe pose
    and the codec fit by a margin derived from the pictures' noise (0 = off: the open-loop update; -1 = the guard
    alone, no Gauss-Newton step: each voxel, and within it each Gaussian by its own samples, keeps the codec fit or
    goes back to its keyframe pose, whichever the pictures prefer, and the frame falls back to the keyframe where the
    chosen state is worse than static on the train views: drift the codec adds to static content is undone)."""
    stride: int = 2
    """Refinement: pixels between reference samples on each axis of the keyframe pictures (>= 1)."""
    scale: float = 0.05
    """Refinement: voxel size of the rigid corrections, fraction of L (dimensionless); the Gaussians are grouped by
    their keyframe mean, so the groups are fixed for the GOP."""
    levels: int = 1
    """Refinement: scales refined coarse to fine, each twice the size of the next, the finest ``photo_scale`` (>= 1):
    a coarse level pools the samples of a whole part, a fine one corrects locally where its samples support it."""
    scale_m: float | None = None
    """Absolute refinement voxel size, metres; overrides ``photo_scale`` when set."""
    huber: float = 5.0
    """Refinement: Huber scale of the photometric residual, in units of the measured noise sigma (dimensionless)."""
    prior: float = 0.05
    """Refinement: weight of the prior toward the codec fit, a fraction of each block's mean eigenvalue of the normal
    matrix (translation, rotation) added to its diagonal (dimensionless, >= 0): it decides only the directions the
    pictures leave weak (the view direction of a forward-facing rig)."""
    ray_prior: float = 3.0
    """Refinement: translation prior along each voxel's mean view direction m (the mean of its samples' unit rays),
    ``photo_ray_prior (trace / 3) m m^T`` (dimensionless, >= 0): |m| is near 1 where every camera looks the same way, so
    a forward-facing rig's depth direction, which its pictures barely see, keeps the codec fit; inside a dome |m| is
    near 0 and the prior vanishes."""
    margin: float = 2.0
    """Refinement: a candidate pose must beat another by z sigma^2 sqrt(n) in Huber cost (n usable samples), this z
    (dimensionless, >= 0): the guard that keeps the model no worse than static beyond the pictures' noise."""
    f: float = 4.0
    """Refinement: the refined motion's six parameters must lower its voxel's cost by more than this many times what
    six free parameters buy from the residual it leaves (``F 6 C_refined / (n - 6)``, an F test's ratio;
    dimensionless, >= 0): a voxel does not chase residuals its motion cannot explain (occlusions, new content)."""
    correlation_px: float = 9.0
    """Refinement: image area, pixels, over which residuals are correlated (the 3 x 3 blur's footprint; the codec's
    transform blocks are 4 x 4); the guard counts ``n stride^2 / this`` independent observations of a voxel's n samples
    (>= 1)."""
    edge_tol: float | None = 0.02
    """Refinement: keyframe pixels whose 3 x 3 neighbourhood spans a relative depth step above this (silhouettes,
    whose colour blends surfaces that move apart) give no reference sample (dimensionless; None = keep them)."""
    min_samples: int = 16
    """Refinement: a voxel with fewer usable reference samples keeps the codec fit (>= 1)."""
    occlusion: bool = True
    """Refinement: render the codec-updated model's depth for the train cameras and drop samples that project
    behind its surface (occluded at frame t)."""
    occlusion_tol: float = 0.05
    """Refinement: relative depth tolerance of the occlusion test (dimensionless, > 0)."""
    attribution: bool = True
    """Refinement: a voxel's refined correction is a proposal to each of its Gaussians, which a Gaussian whose own
    reference samples (those it owns in the keyframe) cost more there than at the codec pose declines: a voxel that
    straddles a moving part's edge does not drag the static content beside it along."""
    keyframe_attribution: bool = True
    """Refinement: a voxel's return to its keyframe pose (the guard's choice where that pose beats the codec fit) is a
    proposal to each of its Gaussians too, which a Gaussian whose own samples cost more there than at the codec fit
    declines: a moving part in a voxel of mostly static content is not sent back with it (False: the whole voxel goes
    back)."""
    hold: bool = True
    """Refinement: a Gaussian whose own codec observations show no image motion this frame (the codec update's still
    and home Gaussians, ``static_vote_by="gaussian"``) keeps the codec pose: where the codec sees no motion, the
    pictures' residual is the decoder's noise, not motion."""
    exposure: bool = True
    """Refinement: estimate a per-camera gain and bias of the luminance from static-owned samples each frame, so a
    brightness change is not read as motion."""
    enter: str = "all"
    """Refinement and guard: which voxels the stage reads each P-frame. ``"all"``: every voxel and reference sample of
    the keyframe. ``"moved"``: only a voxel the codec fit moved this frame (a Gaussian of it off its keyframe pose)
    or, with Gauss-Newton steps, whose pictures' mean Huber cost at its samples' pixels is above the noise's quiet
    level (kernels/photo.py ``enter_photo_voxels``); its samples are gathered per frame, the other voxels keep the
    codec fit and read no sample (static content costs nothing). The exposure and the noise then come from the
    pictures at the still voxels' sample pixels."""

    def __post_init__(self):
        """The refinement's knobs (ValueError naming their flat names)."""
        if not _is_int_in(self.levels, 1, 4):
            raise ValueError(f"UpdateConfig: photo_levels must be an integer in 1..4, got {self.levels!r}")
        for name, lo, hi in (("iterations", -1, 32), ("stride", 1, 1 << 20), ("min_samples", 1, 1 << 20)):
            v = getattr(self, name)
            if not _is_int_in(v, lo, hi):
                raise ValueError(
                    f"UpdateConfig: photo_{name} must be an integer >= {lo}{' and <= 32' if hi == 32 else ''}, "
                    f"got {v!r}"
                )
        if not (self.scale > 0) or (self.scale_m is not None and not self.scale_m > 0):
            raise ValueError(
                f"UpdateConfig: photo_scale (and photo_scale_m when set) must be > 0, got {self.scale}, {self.scale_m}"
            )
        if (
            not (self.huber > 0)
            or not (self.prior >= 0)
            or not (self.margin >= 0)
            or not (self.f >= 0)
            or not (self.ray_prior >= 0)
            or not (self.correlation_px >= 1)
            or (self.edge_tol is not None and not self.edge_tol > 0)
            or not (self.occlusion_tol > 0)
        ):
            raise ValueError(
                "UpdateConfig: photo_huber and photo_occlusion_tol must be > 0, photo_prior and photo_margin >= 0, got "
                f"{self.huber}, {self.occlusion_tol}, {self.prior}, {self.margin}"
            )
        if self.enter not in self.ENTER:
            raise ValueError(f"UpdateConfig: photo_enter must be one of {self.ENTER}, got {self.enter!r}")

    @property
    def enabled(self) -> bool:
        """Whether the stage runs (``iterations`` not 0; -1: the guard alone)."""
        return self.iterations != 0

    def scale_metres(self, length_scale: float) -> float:
        """The refinement's voxel size in metres for scene length scale L (metres)."""
        return float(self.scale_m) if self.scale_m is not None else float(self.scale) * length_scale


@dataclass(frozen=True)
class TrackConfig:
    """The photometric tracker's knobs (group ``track``, flat names ``track_*``; codgs_warp/track.py, kernels/track.py;
    off at its defaults, ``iterations`` > 0 turns it on). Beyond the paper: each voxel's rigid motion since the
    keyframe is tracked on the decoded train pictures from the cheapest of three starts (its own previous transform at
    constant velocity, the codec fit, staying put), not refined toward the codec fit."""

    PREFIX = "track_"
    """Flat names of this group: ``track_`` + the field name."""
    FEW = ("codec", "guard")
    """The values of ``few`` (``track_few``)."""
    UNSEEN = ("codec", "follow")
    """The values of ``unseen`` (``track_unseen``)."""

    iterations: int = 0
    """Damped Gauss-Newton steps per level and P-frame of the tracker (0: off; each accepted only where the cost
    falls, and a voxel stops once at the noise level)."""
    levels: int = 2
    """Levels of blur refined coarse to fine on the same voxels (1..4; each coarser level blurs twice as wide)."""
    scale: float = 0.05
    """Tracker voxel size, relative to L."""
    stride: int = 2
    """Pixels between the tracker's reference samples on each axis of the keyframe pictures."""
    huber: float = 3.0
    """Huber scale of the luminance residual, in units of the measured noise sigma (static content's residual)."""
    margin: float = 2.0
    """Guard: a voxel keeps its tracked pose where its Huber cost beats staying put's by ``z sigma^2 sqrt(n)`` (this
    z, >= 0; n its samples)."""
    f: float = 4.0
    """Guard: the tracked pose's six parameters must also buy more than ``track_f x 6`` x its own cost per residual
    degree of freedom (independent observations - 6; >= 0), like an F test: a voxel with few samples does not chase
    the noise."""
    weak: float = 0.02
    """Eigen-truncation: a step has no component along eigen-directions of the normal matrix below this fraction of
    its largest eigenvalue (motion the pictures barely see, such as along a forward-facing rig's rays), in [0, 1)."""
    quiet: float = 1.5
    """A voxel whose mean cost is within this factor of pure noise's (sigma^2 / 2) takes no step (>= 0)."""
    occlusion: bool = True
    """Occlusion test: a sample enters only where its moved depth is within ``track_occlusion_tol`` of the depth the
    model renders at the start pose (one depth render per P-frame)."""
    occlusion_tol: float = 0.03
    """Relative depth tolerance of the tracker's occlusion test (> 0)."""
    hold: bool = True
    """A voxel the codec update left at its keyframe pose (every Gaussian) stays put, at no cost."""
    velocity: bool = True
    """The t-1 start candidate is extrapolated at constant velocity (False: t-1's transform itself)."""
    compose: bool = False
    """A tracked voxel moves its Gaussians' codec poses by its correction of the codec's voxel fit (T_track T_codec^-1),
    keeping what the codec moved apart inside the voxel (False: every Gaussian takes the voxel's transform of its
    keyframe pose)."""
    attribution: bool = True
    """A Gaussian of a tracked voxel whose own samples cost no more at staying put stays put (a voxel straddling a
    moving part's edge does not drag the static content beside it); Gaussians without samples follow their voxel."""
    min_samples: int = 16
    """A voxel with fewer samples is not tracked (the pictures cannot tell six parameters apart): it takes what
    ``track_few`` says."""
    few: str = "codec"
    """A voxel with too few samples to track (fewer than ``track_min_samples``, at least one): "codec" takes the codec
    fit; "guard" takes staying put where that beats the codec fit on its samples by the noise margin (``track_margin``
    z sigma^2 sqrt(n); two fixed poses, nothing fitted), else the codec fit, as the photometric guard does (small voxels
    on a low-resolution rig are mostly below the count, and the codec's drift there was left unchecked)."""
    edge_tol: float | None = 0.02
    """Reference samples: a keyframe pixel whose 3 x 3 neighbours' depth differs by more than this (relative) is a
    silhouette and gives no sample (None: off)."""
    beat_codec: bool = False
    """Guard: the tracked pose must also beat the codec fit by the same margin (``track_margin``, ``track_f``), else
    the voxel stays put or keeps the codec fit as the guard says (where the pictures barely constrain a voxel, as on
    smooth textures, a lock that only beats staying put can lie far from the motion)."""
    unseen: str = "codec"
    """A voxel no train view sees (no reference sample) that the codec moved: "codec" keeps the codec fit; "follow"
    takes the choice of the nearest voxel with samples among its 26 neighbours (by centroid distance): staying put,
    the codec fit, or its tracked rigid motion (then about the neighbour's centre); none within reach: the codec
    fit."""

    def __post_init__(self):
        """The tracker's knobs (ValueError naming their flat names)."""
        for name, lo, hi in (("iterations", 0, 64), ("levels", 1, 4), ("stride", 1, 64), ("min_samples", 1, 1 << 20)):
            v = getattr(self, name)
            if not _is_int_in(v, lo, hi):
                raise ValueError(f"UpdateConfig: track_{name} must be an integer in {lo}..{hi}, got {v!r}")
        if not (
            self.scale > 0
            and self.huber > 0
            and self.margin >= 0
            and self.f >= 0
            and 0 <= self.weak < 1
            and self.quiet >= 0
            and self.occlusion_tol > 0
            and (self.edge_tol is None or self.edge_tol > 0)
        ):
            raise ValueError(
                "UpdateConfig: track_scale, track_huber, track_occlusion_tol (and track_edge_tol when set) must be "
                "> 0, track_margin and track_quiet >= 0, track_weak in [0, 1); got "
                f"{self.scale}, {self.huber}, {self.occlusion_tol}, {self.edge_tol}, "
                f"{self.margin}, {self.quiet}, {self.weak}"
            )
        if self.few not in self.FEW:
            raise ValueError(f"UpdateConfig: track_few must be one of {self.FEW}, got {self.few!r}")
        if self.unseen not in self.UNSEEN:
            raise ValueError(f"UpdateConfig: track_unseen must be one of {self.UNSEEN}, got {self.unseen!r}")

    @property
    def enabled(self) -> bool:
        """Whether the tracker runs (``iterations`` > 0)."""
        return self.iterations > 0


GROUPS: dict[str, type] = {
    "lift": LiftConfig,
    "voxels": VoxelConfig,
    "rigid": RigidConfig,
    "select": SelectConfig,
    "anchored": AnchoredConfig,
    "photo": PhotoConfig,
    "track": TrackConfig,
}
"""The groups of :class:`UpdateConfig`, by field name, in the order :meth:`UpdateConfig.flat` lists their knobs."""

FLAT: dict[str, tuple[str, str]] = {
    cls.PREFIX + f.name: (group, f.name) for group, cls in GROUPS.items() for f in fields(cls)
}
"""Every flat knob name (``metrics.json``, ``bench --presets NAME:knob=value``, ``--sweep``) -> (group, field):
``"photo_huber"`` -> ``("photo", "huber")``, ``"consensus"`` -> ``("voxels", "consensus")``."""


def flat_names(*groups: str) -> tuple[str, ...]:
    """The flat knob names of ``groups`` (names of :data:`GROUPS`), in declaration order: what an algorithm reads."""
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise ValueError(f"flat_names: unknown group(s) {unknown}; the groups are {', '.join(GROUPS)}")
    return tuple(name for name, (g, _) in FLAT.items() if g in groups)


def _unknown_knob(where: str, name: str) -> ValueError:
    """The error for a knob name that is neither a flat knob nor a group: it names it, with the closest names."""
    if name in FLAT:  # a known knob: ``where`` says what is wrong
        return ValueError(where)
    close = difflib.get_close_matches(name, list(FLAT) + list(GROUPS), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(close)}?" if close else " (see codgs_warp.config.FLAT for the knobs)"
    return ValueError(f"{where}: unknown knob {name!r}{hint}")


@dataclass(frozen=True, init=False)
class UpdateConfig:
    """Configuration of one CoDGS P-frame update (lift -> voxels -> rigid fit -> select -> apply, then the
    photometric stages), one frozen group per algorithm (the module docstring's table; :data:`GROUPS`).

    ``UpdateConfig(lift=LiftConfig(anchor="keyframe"), photo=PhotoConfig(iterations=-1))``: groups left out or None
    are their defaults (a stage off). Flat knobs may follow (``UpdateConfig(fit="kabsch", consensus=1)``, the names
    of :data:`FLAT`) and apply on top of the groups; an unknown name is a ValueError naming it. Relative lengths are
    fractions of the scene length scale ``L`` (see the module docstring); set the matching ``*_m`` knob to give the
    length in metres instead.
    """

    lift: LiftConfig
    """The lift: strategy (``anchor``), samples per block, depth, tau_mot."""
    voxels: VoxelConfig
    """The voxel stage: scales, key, capacity, observation floor, consensus."""
    rigid: RigidConfig
    """The per-voxel rigid fit: model, passes, inlier tolerance, significance."""
    select: SelectConfig
    """The selection: scale rule, static vote."""
    anchored: AnchoredConfig
    """The keyframe-anchored update's own knobs (act only with ``lift.anchor="keyframe"``)."""
    photo: PhotoConfig
    """The photometric refinement (off at its defaults)."""
    track: TrackConfig
    """The photometric tracker (off at its defaults)."""

    def __init__(
        self,
        *,
        lift: LiftConfig | None = None,
        voxels: VoxelConfig | None = None,
        rigid: RigidConfig | None = None,
        select: SelectConfig | None = None,
        anchored: AnchoredConfig | None = None,
        photo: PhotoConfig | None = None,
        track: TrackConfig | None = None,
        **knobs,
    ):
        given = dict(lift=lift, voxels=voxels, rigid=rigid, select=select, anchored=anchored, photo=photo, track=track)
        changes: dict[str, dict] = {g: {} for g in GROUPS}
        for name, value in knobs.items():
            if name not in FLAT:
                raise _unknown_knob("UpdateConfig", name)
            group, field_name = FLAT[name]
            changes[group][field_name] = value
        for group, cls in GROUPS.items():
            value = given[group] if given[group] is not None else cls()
            if not isinstance(value, cls):
                raise TypeError(f"UpdateConfig: {group} must be a {cls.__name__} or None, got {type(value).__name__}")
            object.__setattr__(self, group, replace(value, **changes[group]) if changes[group] else value)
        self._check_across()

    def _check_across(self) -> None:
        """What one group asks of another (ValueError naming the knobs): the anchored lift's needs and the knobs that
        need it."""
        anchored = self.lift.anchor == "keyframe"
        if self.select.rule == "own" and (not anchored or self.voxels.index_by not in ("auto", "owner")):
            raise ValueError(
                "UpdateConfig: rule='own' needs anchor='keyframe' with voxels keyed by owner (index_by 'auto' or "
                "'owner')"
            )
        if anchored and self.rigid.fit != "ray":
            raise ValueError(
                "UpdateConfig: anchor='keyframe' needs fit='ray' (its correspondences are known across their view rays "
                "only)"
            )
        if self.voxels.index_by == "owner" and not anchored:
            raise ValueError(
                "UpdateConfig: index_by='owner' needs anchor='keyframe' (only the anchored lift knows each "
                "observation's Gaussian)"
            )
        if self.anchored.gaussian_prior is not None and not anchored:
            raise ValueError(
                "UpdateConfig: gaussian_prior must be None or > 0 and needs anchor='keyframe', got "
                f"{self.anchored.gaussian_prior!r}"
            )
        if self.anchored.static_vote_by == "gaussian" and not anchored:
            raise ValueError(
                "UpdateConfig: static_vote_by='gaussian' needs anchor='keyframe' (only the anchored lift knows each "
                "observation's Gaussian)"
            )

    # ------------------------------------------------------------------ flat names
    def flat(self) -> dict[str, typing.Any]:
        """Every knob by its flat name (:data:`FLAT`, group by group): what ``metrics.json`` records and what
        :meth:`from_flat` reads back."""
        return {name: getattr(getattr(self, group), field_name) for name, (group, field_name) in FLAT.items()}

    @classmethod
    def from_flat(cls, knobs: typing.Mapping[str, typing.Any]) -> UpdateConfig:
        """The configuration of flat ``knobs`` (names of :data:`FLAT`; a knob left out is its default):
        ``from_flat(c.flat()) == c``. An unknown name is a ValueError naming it (with the closest names)."""
        return cls(**knobs)

    def with_(self, **changes) -> UpdateConfig:
        """A copy with ``changes`` applied: groups by name (``photo=PhotoConfig(...)``) and flat knobs
        (``photo_iterations=0``, applied after the groups)."""
        groups = {name: changes.pop(name) for name in list(changes) if name in GROUPS}
        return type(self)(**{g: getattr(self, g) for g in GROUPS} | groups, **changes)

    @classmethod
    def preset(cls, name: str, **overrides) -> UpdateConfig:
        """A preset of :data:`PRESETS` ("light" | "medium" | "heavy", or the paper's own "paper-light" |
        "paper-medium" | "paper-heavy"); ``overrides`` (flat knobs or groups) replace those of the preset."""
        if name not in PRESETS:
            raise ValueError(f"UpdateConfig.preset: unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        return PRESETS[name].with_(**overrides) if overrides else PRESETS[name]

    @classmethod
    def from_spec(cls, spec: str) -> UpdateConfig:
        """A preset with knobs changed, written ``PRESET`` or ``PRESET:knob=value;knob=value`` (flat knob names,
        values as JSON, a bare word as a string: ``medium:mv_refine=4;mv_refine_window=16``): the benchmarks' way to
        name a variant of a preset beside the presets themselves. Raises ValueError naming an unknown preset, knob
        (with the closest names) or a bad value."""
        name, _, rest = str(spec).partition(":")
        overrides = {}
        for kv in filter(None, (x.strip() for x in rest.split(";"))):
            key, eq, value = kv.partition("=")
            key = key.strip()
            if not eq or key not in FLAT:
                raise _unknown_knob(
                    f"UpdateConfig.from_spec({spec!r}): {kv!r} is not knob=value with a knob of UpdateConfig", key
                )
            try:
                overrides[key] = json.loads(value)
            except json.JSONDecodeError:
                overrides[key] = value.strip()  # a bare word: a string option (fixed, keyframe, all)
            if isinstance(overrides[key], list):
                overrides[key] = tuple(overrides[key])
        return cls.preset(name.strip(), **overrides)

    # ------------------------------------------------------------------ resolved values
    def scales_metres(self, length_scale: float) -> tuple[float, ...]:
        """Voxel sizes in metres, sorted descending (s_1 > s_2 > ...), for scene length scale L (metres)."""
        return self.voxels.scales_metres(length_scale)

    def tau_mot_metres(self, length_scale: float) -> float:
        """tau_mot in metres for scene length scale L (metres)."""
        return self.lift.tau_mot_metres(length_scale)

    def tau_in_metres(self, length_scale: float) -> float:
        """tau_in in metres for scene length scale L (metres)."""
        return self.rigid.tau_in_metres(length_scale)

    def photo_scale_metres(self, length_scale: float) -> float:
        """The refinement's voxel size in metres for scene length scale L (metres)."""
        return self.photo.scale_metres(length_scale)

    def fixed_floor(self, scales_m: tuple[float, ...]) -> tuple[float, ...]:
        """Eq. 8: max(tau_min, tau_0 (s/s_1)^2) per scale, correspondences."""
        return self.voxels.fixed_floor(scales_m)

    @property
    def voxel_key(self) -> str:
        """The resolved ``index_by``: "pd", "ps" or "owner"."""
        if self.voxels.index_by != "auto":
            return self.voxels.index_by
        return "owner" if self.lift.anchor == "keyframe" else "pd"

    @property
    def samples_per_axis(self) -> int:
        """Samples per block along each axis: 1, 2, 4, or 0 for "all" (every pixel)."""
        return self.lift.samples_per_axis


def _paper(*scales: float) -> UpdateConfig:
    """The paper's own update (Algorithm 1) at voxel scales ``scales`` (fractions of L): the lift at the depth of
    G(t-1), Kabsch, the fixed floor of Eq. 8, voxels keyed by destination, no significance test."""
    return UpdateConfig(
        voxels=VoxelConfig(scales=scales, tau_obs="fixed", index_by="pd"),
        rigid=RigidConfig(fit="kabsch", significance=None),
    )


_ANCHORED_KNOBS = AnchoredConfig(static_vote_by="gaussian", gaussian_prior=4.0)
"""The anchored update's own knobs in this project's presets: per-Gaussian votes and corrections."""


def _anchored(samples_per_block: int, anchored: AnchoredConfig, **stages) -> UpdateConfig:
    """This project's update: the keyframe-anchored lift at ``samples_per_block``, three voxel scales (0.05, 0.025,
    0.0125) L, no significance test, the "own" rule and the static vote at 0.5, the ``anchored`` knobs, and the
    photometric ``stages`` (``photo=``, ``track=`` groups)."""
    return UpdateConfig(
        lift=LiftConfig(anchor="keyframe", samples_per_block=samples_per_block, tau_mot=0.01),
        voxels=VoxelConfig(scales=(0.05, 0.025, 0.0125)),
        rigid=RigidConfig(significance=None),
        select=SelectConfig(rule="own", static_vote=0.5),
        anchored=anchored,
        **stages,
    )


_RECHOOSE = replace(_ANCHORED_KNOBS, mv_refine=-1)
"""The anchored knobs with the vectors re-chosen per 4x4 tile on the decoded pictures (``mv_refine=-1``)."""

_TRACKER = TrackConfig(iterations=4, scale=0.025, few="guard", unseen="follow")
"""The tracker of medium and heavy: four steps per level on voxels of 0.025 L, the guard for voxels with few samples
and the nearest sampled neighbour's choice for those without."""

PRESETS: dict[str, UpdateConfig] = {
    "light": _anchored(4, _ANCHORED_KNOBS),
    "medium": _anchored(16, _RECHOOSE, track=_TRACKER),
    "medium-guard": _anchored(16, _RECHOOSE, photo=PhotoConfig(iterations=-1)),
    "heavy": _anchored(16, _RECHOOSE, track=replace(_TRACKER, stride=1)),
    "medium-photo": _anchored(16, _ANCHORED_KNOBS, photo=PhotoConfig(iterations=3, keyframe_attribution=False)),
    "paper-light": _paper(0.2),
    "paper-medium": _paper(0.2, 0.1),
    "paper-heavy": _paper(0.4, 0.2, 0.1),
}
"""Update presets, relative to the scene length scale L.

"light" / "medium" / "heavy" are this project's update: the keyframe-anchored lift (``anchor="keyframe"``) at three
voxel scales (0.05, 0.025, 0.0125) L with per-Gaussian attribution (votes, the "own" rule, ``gaussian_prior``); they
trade speed for accuracy by the samples per codec block (4 / 16) and by what reads the decoded train pictures.
"medium" and "medium-guard" also re-choose each 4x4 tile's vector among its neighbours' on the decoded pictures
(``mv_refine=-1``, kernels/mv_refine.py; the zoo favoured it: benchmarks/results/
zoo_cpu_quality_variant_mv_refine.json).
"medium" is the photometric tracker (codgs_warp/track.py): each voxel of 0.025 L tracks its motion since the keyframe
on the decoded train pictures from the cheapest of its own constant-velocity transform, the codec fit and staying
put, with the occlusion test at the start pose and a noise-margin guard (at 0.025 L its GOP-mean gain was higher than
at 0.05 L on dome8, room10-arm and dome6-smooth: +3.56 / +2.34 / +2.99 dB against +3.13 / +2.28 / +2.30). A voxel
with too few samples to track stays put where that beats the codec fit by the noise margin (``track_few="guard"``),
and one without any sample takes its nearest sampled neighbour's choice (``track_unseen="follow"``): on room10-arm,
room16-smooth, dome8 and dome8-dim with two seeds (zoo_cpu_quality_variant_track_few_unseen.json) the GOP-mean
median / worst went from +3.44 / +2.55 to +3.49 / +2.70 dB with them. The zoo chose it over the guard on all 14
scenes with seeds 0 and 1 (benchmarks/results/zoo_rule_medium_track_vs_medium.json, ``benchmarks/zoo_rule.py``): GOP
mean median +3.63 against +2.98 dB, worst +0.09 against -0.42 (tiny-300); last frame median +2.48 against +2.27,
worst -0.34 against -0.65. It gains most on the domes (dome10-large +1.12 dB) and loses on the forward-facing and
smooth scenes (dome6-smooth -0.68, room10-large -0.49, room16-smooth -0.48, room10-arm -0.27).
"medium-guard" is the previous medium: the photometric guard alone on the codec fit (``photo_iterations=-1``: each
voxel, and within it each Gaussian by its own samples, keeps the codec fit or goes back to its keyframe pose, and the
frame falls back to the keyframe where it is worse than static on the train views;
zoo_cpu_quality_variant_photo_guard.json).
"heavy" is medium with the tracker's reference samples at every keyframe pixel (``track_stride=1``, four times
medium's): on all 14 zoo scenes with seeds 0 and 1 (zoo_rule_track_stride1_vs_medium.json) its GOP-mean median /
worst is +3.70 / +0.23 dB against medium's +3.63 / +0.09 (tiny-300), higher on 11 scenes and lower beyond the noise on
none but dome6-smooth (-0.41, noise 0.29), at about 1.4x medium's CPU update time. (The heavy before it, the guard at
stride 1, was the guard's gain within the noise at twice its GPU time: zoo_cpu_quality_variant_heavy.json.)
"medium-photo" is the photometric refinement (the loop closed on the decoded train pictures, codgs_warp/photo.py)
without the re-choice, which the zoo did not favour together with the refinement
(zoo_cpu_quality_variant_mv_refine_photo.json), and with the keyframe pose chosen per voxel
(``photo_keyframe_attribution=False``: per Gaussian it cost tiny-300's 300-frame GOP,
zoo_cpu_quality_variant_photo_guard.json).
"paper-light" / "paper-medium" / "paper-heavy" are the paper's own update (Algorithm 1: the lift
at the depth of G(t-1), Kabsch, the fixed floor of Eq. 8, no significance test) at its 1 / 2 / 3 scales of 0.2 L and
half / twice that. What each costs and gains is measured in benchmarks/results/ (docs/RESULTS.md)."""

DEFAULT_PRESET: str = "medium"
"""The preset a run uses unless told otherwise (``codgs-warp run --preset``; the README's results table shows it)."""
