"""Presets of the synthetic scenes: one frozen dataclass per preset, all in :data:`PRESETS`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["SynthPreset", "PRESETS", "get_preset"]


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


PRESETS: dict[str, SynthPreset] = {
    "tiny": SynthPreset(
        name="tiny", scene="dome", num_cameras=6, width=160, height=96, focal=118.0, test_cameras=(0,),
        num_gaussians=5_000, enter_frame=4,
    ),
    "panoptic-like": SynthPreset(
        name="panoptic-like", scene="dome", num_cameras=31, width=640, height=360, focal=470.0,
        test_cameras=(0, 10, 15, 30), num_gaussians=200_000, enter_frame=8,
    ),
    "n3dv-like": SynthPreset(
        name="n3dv-like", scene="room", num_cameras=20, width=1352, height=1014, focal=1100.0, test_cameras=(0,),
        num_gaussians=150_000, enter_frame=8, camera_distance=2.8,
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
