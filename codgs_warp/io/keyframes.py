"""Keyframe sources as users have them: the Gaussians that replace the scene at an I-frame.

:func:`open_keyframes` takes any of

* a folder of INRIA 3DGS PLYs named by frame, ``%06d.ply`` (``000000.ply`` is frame 0's keyframe);
* a single PLY file: the keyframe of frame 0;
* an INRIA 3DGS output folder (what the reference trainer and its forks write): ``point_cloud/iteration_<N>/
  point_cloud.ply`` for one or more N, the highest N wins, frame 0; its ``cameras.json`` (the cameras the keyframe
  was trained with) is read too, for the alignment check's diagnosis;
* a Dynamic 3D Gaussians ``params.npz`` (PanopticSports' pretrained output ships it beside the data folder), or a
  folder holding one: one keyframe per frame of its time-varying arrays, else frame 0.

A keyframe must be in the calibration's coordinate frame (trained on frame 0 of the same cameras, without
re-centring or re-scaling the scene); :mod:`codgs_warp.alignment` checks it before streaming.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field

import numpy as np

from .._warp import get_device
from ..gaussians import Gaussians
from .panoptic import load_params_keyframe, params_keyframe_count, ply_keyframes

__all__ = [
    "KeyframeSource",
    "open_keyframes",
    "KEYFRAME_FORMS",
    "inria_point_cloud",
    "read_inria_cameras",
    "write_inria_output",
]

KEYFRAME_FORMS = (
    "a folder of %06d.ply named by frame, a single .ply (frame 0), an INRIA 3DGS output folder "
    "(point_cloud/iteration_<N>/point_cloud.ply, the highest N) or a Dynamic 3D Gaussians params.npz"
)
"""How the forms :func:`open_keyframes` takes are listed in error messages."""

_ITER = re.compile(r"^iteration_(\d+)$")


def inria_point_cloud(folder) -> tuple[str, int] | None:
    """(path of ``point_cloud.ply``, N) of the highest ``point_cloud/iteration_<N>`` under the INRIA output
    ``folder`` (or under ``folder`` itself when it is the ``point_cloud`` folder); None when there is none."""
    f = os.fspath(folder)
    for pc in (os.path.join(f, "point_cloud"), f):
        if not os.path.isdir(pc):
            continue
        its = []
        for e in os.listdir(pc):
            m = _ITER.match(e)
            if m and os.path.isfile(os.path.join(pc, e, "point_cloud.ply")):
                its.append(int(m.group(1)))
        if its:
            n = max(its)
            return os.path.join(pc, f"iteration_{n}", "point_cloud.ply"), n
    return None


def read_inria_cameras(path) -> dict[str, dict]:
    """The cameras of an INRIA ``cameras.json``: {image name without extension: {"center" [3], "c2w_rotation"
    [3,3], "fx", "fy", "width", "height"}} (metres and pixels of the trainer). ``ValueError`` for a malformed file."""
    p = os.fspath(path)
    try:
        with open(p) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except OSError as e:
        raise OSError(f"{p}: cannot read ({e.strerror or e})") from None
    if not isinstance(data, list):
        raise ValueError(f"{p}: expected a list of cameras")
    out = {}
    for i, c in enumerate(data):
        try:
            name = os.path.splitext(str(c["img_name"]))[0]
            out[name] = {
                "center": np.asarray(c["position"], np.float64).reshape(3),
                "c2w_rotation": np.asarray(c["rotation"], np.float64).reshape(3, 3),
                "fx": float(c["fx"]),
                "fy": float(c["fy"]),
                "width": int(c["width"]),
                "height": int(c["height"]),
            }
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(
                f"{p}: camera {i} lacks or mangles a field ({e}); expected img_name, position, rotation, fx, fy, "
                "width, height"
            ) from None
    return out


def write_inria_output(folder, gaussians, rig, *, iteration: int = 30000, image_ext: str = ".png") -> str:
    """Write ``gaussians`` as an INRIA 3DGS output folder: ``point_cloud/iteration_<iteration>/point_cloud.ply`` and
    ``cameras.json`` of ``rig`` (the cameras it was trained with). Returns the folder."""
    f = os.fspath(folder)
    d = os.path.join(f, "point_cloud", f"iteration_{int(iteration)}")
    os.makedirs(d, exist_ok=True)
    gaussians.save_ply(os.path.join(d, "point_cloud.ply"))
    cams = []
    for i in range(rig.count):
        c2w = np.linalg.inv(rig.viewmats[i])
        cams.append(
            {
                "id": i,
                "img_name": f"{rig.names[i]}{image_ext}",
                "width": int(rig.width),
                "height": int(rig.height),
                "position": c2w[:3, 3].tolist(),
                "rotation": c2w[:3, :3].tolist(),
                "fx": float(rig.Ks[i, 0, 0]),
                "fy": float(rig.Ks[i, 1, 1]),
            }
        )
    tmp = os.path.join(f, f".cameras.json.{os.getpid()}.part")
    with open(tmp, "w") as fh:
        json.dump(cams, fh)
    os.replace(tmp, os.path.join(f, "cameras.json"))
    return f


@dataclass
class KeyframeSource:
    """Where keyframes come from (see the module docstring): ``kind`` "ply-folder" | "ply" | "inria" | "params",
    ``path`` the file or folder read, ``indices`` the frames with a keyframe, ``cameras`` the trainer's cameras
    (INRIA ``cameras.json``, {name: ...} of :func:`read_inria_cameras}`) or None."""

    kind: str
    path: str
    indices: list[int]
    cameras: dict | None = None
    _plys: dict = field(default_factory=dict, repr=False)

    def describe(self) -> str:
        """One line: what was found, e.g. ``INRIA output .../point_cloud/iteration_30000/point_cloud.ply (frame 0)``."""
        if self.kind == "ply-folder":
            shown = ", ".join(str(i) for i in self.indices[:6]) + (" ..." if len(self.indices) > 6 else "")
            return f"PLY folder {self.path} (frames {shown})"
        if self.kind == "inria":
            return f"INRIA output {self.path} (frame 0)"
        if self.kind == "params":
            frames = "frames 0.." + str(self.indices[-1]) if len(self.indices) > 1 else "frame 0"
            return f"Dynamic 3D Gaussians {self.path} ({frames})"
        return f"PLY {self.path} (frame 0)"

    def load(self, t: int, device=None):
        """The :class:`~codgs_warp.gaussians.Gaussians` of frame ``t`` on ``device``, or None when ``t`` has none."""
        t = int(t)
        if t not in self.indices:
            return None
        dev = get_device(device)
        if self.kind == "params":
            return load_params_keyframe(self.path, t, device=dev)
        path = self._plys[t] if self.kind == "ply-folder" else self.path
        return Gaussians.load_ply(path, device=dev)


def _params_source(path: str) -> KeyframeSource:
    """The keyframe source of a Dynamic 3D Gaussians ``params.npz``: every frame it holds a full state of."""
    return KeyframeSource("params", path, list(range(params_keyframe_count(path))))


def open_keyframes(path) -> KeyframeSource:
    """The :class:`KeyframeSource` at ``path`` (any form of the module docstring).

    Raises ``OSError`` when ``path`` does not exist and ``ValueError`` naming the forms when it holds none of them.
    """
    p = os.fspath(path)
    if not os.path.exists(p):
        raise OSError(f"{p}: keyframe source not found; give {KEYFRAME_FORMS}")
    if os.path.isfile(p):
        ext = os.path.splitext(p)[1].lower()
        if ext == ".ply":
            return KeyframeSource("ply", p, [0])
        if ext == ".npz":
            return _params_source(p)
        raise ValueError(f"{p}: not a keyframe file (.ply or a Dynamic 3D Gaussians params.npz); give {KEYFRAME_FORMS}")
    inria = inria_point_cloud(p)
    if inria is not None:
        cams = None
        cj = os.path.join(p, "cameras.json")
        if os.path.isfile(cj):
            cams = read_inria_cameras(cj)
        return KeyframeSource("inria", inria[0], [0], cameras=cams)
    plys = ply_keyframes(p)
    if plys:
        return KeyframeSource("ply-folder", p, sorted(plys), _plys=plys)
    if os.path.isfile(os.path.join(p, "params.npz")):
        return _params_source(os.path.join(p, "params.npz"))
    others = sorted(e for e in os.listdir(p) if e.lower().endswith(".ply"))
    hint = f" (it has {', '.join(others[:3])}: name the file itself to use it as frame 0's keyframe)" if others else ""
    raise ValueError(f"{p}: holds no keyframe{hint}; give {KEYFRAME_FORMS}")
