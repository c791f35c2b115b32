"""Presets of the synthetic scenes: one frozen dataclass per preset, all in :data:`PRESETS`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["SynthPreset", "Exposure", "PRESETS", "get_preset"]


@dataclass(frozen=True)
class Exposure:
    """A brightness change of the captured pictures: a light dimming, or a camera's exposure drifting.

    Frame t's picture of an affected camera is ``gain(t) * I + bias(t)`` (then clipped and quantised, before the sensor
    noise), with gain and bias ramping linearly from (1, 0) at frame 0 to (:attr:`gain`, :attr:`bias`) at frame
    :attr:`ramp_frames` and held there. The scene itself (the Gaussians' colours, the ground truth) does not change: the
    update has to tell this apart from motion.
    """

    gain: float = 0.85
    """Brightness factor reached at frame ``ramp_frames`` (dimensionless; 0.85: the light dims by 15 %)."""
    bias: float = 0.0
    """Offset reached at frame ``ramp_frames``, a fraction of full scale (0.02 = 5 of 255 levels)."""
    ramp_frames: int = 15
    """Frames of the linear ramp (frames, >= 1); the change is complete at this frame and held after it."""
    cameras: tuple[int, ...] | None = None
    """Indices of the cameras whose pictures change (train or test); None: every train camera, so that the held-out
    reference pictures keep the light of frame 0 and their PSNR measures the motion alone."""

    def at(self, t: float) -> tuple[float, float]:
        """(gain, bias) of frame ``t``."""
        a = min(max(float(t) / float(self.ramp_frames), 0.0), 1.0)
        return 1.0 + a * (float(self.gain) - 1.0), a * float(self.bias)


@dataclass(frozen=True)
class SynthPreset:
    """What a synthetic scene looks like and how it is captured."""

    name: str
    """The preset's key in :data:`PRESETS`."""
    scene: Literal["dome", "room"]
    """"dome": a capture dome (PanopticSports-like: cameras all around, looking in); "room": a kitchen-like room
    seen by a forward-facing rig (N3DV-like: mostly static, a person-sized moving region)."""
    num_cameras: int
    """C, cameras in the rig (train and test)."""
    width: int
    """Image width, pixels (even, for H.264 4:2:0)."""
    height: int
    """Image height, pixels (even)."""
    focal: float
    """Focal length fx = fy, pixels (principal point at the image centre, up to a few pixels on the dome)."""
    test_cameras: tuple[int, ...]
    """Indices of the held-out cameras; the others are train cameras."""
    num_gaussians: int
    """Target Gaussian count N (the built scene is within a few percent of it)."""
    fps: float = 30.0
    """Capture rate, frames per second (sets the per-frame motion of every moving part)."""
    enter_frame: int = 8
    """First frame at which the entering object's splats (to 3 sigma) reach into some camera's image; before it, the
    object is outside every camera's frustum."""
    camera_distance: float = 4.5
    """Dome radius / rig-to-scene distance, metres."""
    textures: Literal["photographic", "smooth"] = "photographic"
    """"photographic": the textures of :mod:`codgs_warp.synth.textures` (detail at every scale, sharp edges);
    "smooth": every surface gets low-frequency shading between two tones instead (no edges, little gradient: the
    aperture problem of painted, untextured surfaces). The random draws are the same, so the geometry is too."""
    length_scale: float = 1.0
    """Unit of the scene (dimensionless): the whole scene and rig are built in metres and then scaled by this factor
    (1e-3: a scene in millimetres, 1e3: in kilometres; every length of this preset is given at scale 1). The pictures
    are the same up to rounding; what depends on absolute lengths is what changes."""
    part_speed: tuple[tuple[str, float], ...] = ()
    """(part name, factor) pairs: the parts named ``name`` or ``name.*`` move ``factor`` times faster (their motion
    model is evaluated at ``factor * t``; frame 0 is unchanged). A fast part, e.g. ``(("slider", 15.0),)``."""
    arm: bool = False
    """Add a two-segment robot arm (a turning base, a shoulder and an elbow joint): articulated content beside the
    figure. Built after everything else, so the other parts keep their random draws (not their spacing)."""
    exposure: Exposure | None = None
    """A brightness change of the captured pictures (:class:`Exposure`); None: constant exposure."""


PRESETS: dict[str, SynthPreset] = {
    "tiny": SynthPreset(
        name="tiny",
        scene="dome",
        num_cameras=6,
        width=160,
        height=96,
        focal=118.0,
        test_cameras=(0,),
        num_gaussians=5_000,
        enter_frame=4,
    ),
    "panoptic-like": SynthPreset(
        name="panoptic-like",
        scene="dome",
        num_cameras=31,
        width=640,
        height=360,
        focal=470.0,
        test_cameras=(0, 10, 15, 30),
        num_gaussians=200_000,
        enter_frame=8,
    ),
    "n3dv-like": SynthPreset(
        name="n3dv-like",
        scene="room",
        num_cameras=20,
        width=1352,
        height=1014,
        focal=1100.0,
        test_cameras=(0,),
        num_gaussians=150_000,
        enter_frame=8,
        camera_distance=2.8,
    ),
}


def get_preset(preset: "str | SynthPreset") -> SynthPreset:
    """The :class:`SynthPreset` named ``preset`` (or ``preset`` itself); an unknown name raises ``ValueError``."""
    if isinstance(preset, SynthPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown synthetic preset '{preset}', expected one of {sorted(PRESETS)}") from None
