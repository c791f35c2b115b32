"""codgs_warp: training-free codec-driven 3D Gaussian Splatting streaming (CoDGS) on NVIDIA Warp.

Public names are imported lazily from the module that defines them (one import path per name)::

    import codgs_warp as cw
    g = cw.Gaussians.load_ply("keyframes/000000.ply")
    out = cw.render(g, rig, mode="rgb+depth")

Sub-packages: ``codgs_warp.codec`` (H.264 encode / motion vectors), ``codgs_warp.io`` (dataset layouts),
``codgs_warp.synth`` (synthetic scenes), ``codgs_warp.kernels`` (every Warp kernel, one module per stage),
``codgs_warp.metrics``, ``codgs_warp.viz``, ``codgs_warp.benchmark``; the
command line is ``codgs_warp.cli`` (on top: the library never imports it).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"


_PUBLIC = {
    "Gaussians": "codgs_warp.gaussians",
    "Camera": "codgs_warp.cameras",
    "CameraRig": "codgs_warp.cameras",
    "Rasterizer": "codgs_warp.rendering",
    "RenderOutput": "codgs_warp.rendering",
    "render": "codgs_warp.rendering",
    "UpdateConfig": "codgs_warp.config",
    "MotionUpdater": "codgs_warp.motion",
    "UpdateStats": "codgs_warp.motion",
    "VoxelField": "codgs_warp.motion",
    "kabsch": "codgs_warp.motion",
    "StreamController": "codgs_warp.stream",
}

__all__ = sorted(_PUBLIC) + ["__version__"]


def __getattr__(name: str):
    mod = _PUBLIC.get(name)
    if mod is None:
        raise AttributeError(f"module 'codgs_warp' has no attribute '{name}'")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
