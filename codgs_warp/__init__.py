"""codgs_warp: training-free codec-driven 3D Gaussian Splatting streaming (CoDGS) on NVIDIA Warp.

Public names are imported lazily from the module that defines them (one import path per name)::

    import codgs_warp as cw
    g = cw.Gaussians.load_ply("keyframes/000000.ply")
    out = cw.render(g, rig, mode="rgb+depth")

Sub-packages: ``codgs_warp.codec`` (H.264 encode / motion vectors), ``codgs_warp.io`` (dataset layouts),
``codgs_warp.synth`` (synthetic scenes), ``codgs_warp.metrics``, ``codgs_warp.viz``, ``codgs_warp.benchmark``; the
command line is ``codgs_warp.cli`` (on top: the library never imports it).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys

__version__ = "0.1.0"


def _source_tree_kernels() -> None:
    """In a source checkout (``codgs_warp/`` beside ``kernels/``), make ``codgs_warp.kernels`` that folder.

    Installed, the kernels are the sub-package ``codgs_warp.kernels`` (setuptools package-dir); run from the
    repository root without installing (or with the checkout shadowing an installed copy), this gives the same
    import path.
    """
    if "codgs_warp.kernels" in sys.modules:
        return
    here = os.path.dirname(os.path.abspath(__file__))
    if os.path.isdir(os.path.join(here, "kernels")):
        return  # installed layout
    init = os.path.join(os.path.dirname(here), "kernels", "__init__.py")
    if not os.path.isfile(init):
        return
    spec = importlib.util.spec_from_file_location(
        "codgs_warp.kernels", init, submodule_search_locations=[os.path.dirname(init)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules["codgs_warp.kernels"] = module
    spec.loader.exec_module(module)


_source_tree_kernels()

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
