"""Procedural dynamic multi-view scenes with exact ground truth (the project's own test bed).

    from codgs_warp.synth import make_scene, write_dataset
    scene = make_scene("tiny", seed=0)          # rig, train/test cameras, Gaussians, motion
    means, quats = scene.state(5)               # ground truth of frame 5, keyframe order
    write_dataset("out/tiny", preset="tiny", frames=10)   # PanopticSports layout + videos + ground truth

See :mod:`codgs_warp.synth.scene` for the content, :data:`PRESETS` for the presets, :mod:`codgs_warp.synth.dataset`
for the folder layout and :mod:`codgs_warp.synth.truth` for the true image motion of codec MV blocks.
"""

from .presets import PRESETS, SynthPreset, get_preset
from .scene import MOTION_KINDS, Part, SynthScene, make_scene

__all__ = ["MOTION_KINDS", "PRESETS", "Part", "SynthPreset", "SynthScene", "get_preset", "make_scene", "write_dataset"]


def __getattr__(name):
    if name == "write_dataset":
        from .dataset import write_dataset  # deferred: the command line's startup imports synth, not the writer's codec

        return write_dataset
    raise AttributeError(f"module 'codgs_warp.synth' has no attribute '{name}'")
