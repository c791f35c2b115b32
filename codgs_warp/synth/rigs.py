"""Camera rigs of the synthetic scenes (OpenCV axes; world z up, metres)."""

from __future__ import annotations

import numpy as np

from ..cameras import CameraRig
from .geometry import axis_angle_matrix, look_at_viewmat
from .presets import SynthPreset

__all__ = ["dome_rig", "forward_rig", "make_rig"]


def _K(f: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _rolled(V: np.ndarray, roll: float) -> np.ndarray:
    """``V`` with the camera rolled by ``roll`` radians about its optical axis."""
    out = V.copy()
    Rz = axis_angle_matrix([0.0, 0.0, 1.0], roll)
    out[:3, :3] = Rz @ V[:3, :3]
    out[:3, 3] = Rz @ V[:3, 3]
    return out


def dome_rig(p: SynthPreset, rng: np.random.Generator, *, target=(0.0, 0.0, 0.9)) -> CameraRig:
    """C cameras on a dome of radius ``p.camera_distance`` around ``target`` (elevations 8-58 degrees on a
    golden-angle spiral, all looking inwards at the target up to +-0.15 m, roll +-2 degrees).

    With many cameras (C > 8) each one's focal length and principal point are perturbed by a few pixels as in a
    calibrated real rig; small rigs keep fx = fy and the principal point at the image centre (exactly
    representable in every dataset layout, LLFF included).
    """
    C = p.num_cameras
    tgt = np.asarray(target, dtype=np.float64)
    Ks, Vs = [], []
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for i in range(C):
        if C <= 8:  # a ring at two alternating heights
            az = 2 * np.pi * i / C
            el = np.deg2rad(15.0 if i % 2 == 0 else 32.0)
        else:
            az = golden * i
            el = np.deg2rad(8.0 + 50.0 * ((i * 0.618034) % 1.0))
        r = p.camera_distance * (1.0 + (0.03 * rng.uniform(-1, 1) if C > 8 else 0.0))
        eye = tgt + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        look = tgt + (rng.uniform(-0.15, 0.15, 3) if C > 8 else 0.0)
        V = look_at_viewmat(eye, look)
        if C > 8:
            V = _rolled(V, np.deg2rad(rng.uniform(-2, 2)))
            f = p.focal * (1.0 + 0.03 * rng.uniform(-1, 1))
            K = _K(
                f,
                f * (1.0 + 0.002 * rng.uniform(-1, 1)),
                p.width / 2 + rng.uniform(-4, 4),
                p.height / 2 + rng.uniform(-3, 3),
            )
        else:
            K = _K(p.focal, p.focal, p.width / 2, p.height / 2)
        Ks.append(K)
        Vs.append(V)
    return CameraRig.from_arrays(
        Ks=np.stack(Ks),
        viewmats=np.stack(Vs),
        width=p.width,
        height=p.height,
        names=[str(i) for i in range(C)],
        where=f"synthetic rig '{p.name}'",
    )


def forward_rig(p: SynthPreset, rng: np.random.Generator, *, target=(0.0, 0.6, 1.1)) -> CameraRig:
    """C forward-facing cameras (N3DV-like): two rows on a shallow arc 1.4 m wide at heights 1.3 and 1.7 m,
    ``p.camera_distance`` in front of ``target`` (along -y), each looking at the target up to +-0.1 m.
    Camera 0 is the one nearest the rig's centre (N3DV's cam00, the held-out view); names are "0".."C-1"; fx = fy and
    the principal point at the image centre, as LLFF poses describe them."""
    C = p.num_cameras
    tgt = np.asarray(target, dtype=np.float64)
    per_row = (C + 1) // 2
    eyes = []
    for i in range(C):
        row, col = divmod(i, per_row)
        u = (col + 0.5) / per_row * 2 - 1  # -1..1 across the row
        x = 0.7 * u
        eyes.append(
            [
                x + rng.uniform(-0.02, 0.02),
                tgt[1] - p.camera_distance + 0.15 * u * u,
                1.3 + 0.4 * row + rng.uniform(-0.02, 0.02),
            ]
        )
    eyes = np.asarray(eyes)
    centre = eyes.mean(0)
    order = np.argsort(np.linalg.norm(eyes - centre, axis=1), kind="stable")
    eyes = np.concatenate([eyes[order[:1]], np.delete(eyes, order[0], axis=0)])
    Vs = [look_at_viewmat(e, tgt + rng.uniform(-0.1, 0.1, 3)) for e in eyes]
    K = _K(p.focal, p.focal, p.width / 2, p.height / 2)
    return CameraRig.from_arrays(
        Ks=np.stack([K] * C),
        viewmats=np.stack(Vs),
        width=p.width,
        height=p.height,
        names=[str(i) for i in range(C)],
        where=f"synthetic rig '{p.name}'",
    )


def make_rig(p: SynthPreset, rng: np.random.Generator) -> CameraRig:
    """The rig of preset ``p``: :func:`dome_rig` for dome scenes, :func:`forward_rig` for room scenes."""
    return dome_rig(p, rng) if p.scene == "dome" else forward_rig(p, rng)
