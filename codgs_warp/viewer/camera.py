"""The browser camera and ours: conversion between viser's camera state and :class:`~codgs_warp.cameras.Camera`.

viser reports each client's camera as a camera->world pose, a unit quaternion ``wxyz`` (the rotation R_wc whose
columns are the camera axes in world coordinates) and a ``position`` (the camera centre), in OpenCV axes (x right,
y down, z forward: the same axes as :mod:`codgs_warp.cameras`), a vertical field of view ``fov`` in radians and
the canvas size in pixels. Our cameras are pinhole ``K`` (pixels, pixel centres at half-integers) and a
world->camera ``viewmat``, so

* ``viewmat = [[R_wc^T, -R_wc^T c], [0, 0, 0, 1]]``,
* ``fy = (H / 2) / tan(fov / 2)``, ``fx = fy`` (square pixels), principal point at the canvas centre (W/2, H/2).

Only NumPy here: the viewer and its tests use it without a browser.
"""

from __future__ import annotations

import math

import numpy as np

from ..cameras import Camera

__all__ = ["quat_to_matrix", "matrix_to_quat", "viewer_camera", "viewer_pose", "fit_size", "vertical_fov"]


def quat_to_matrix(wxyz) -> np.ndarray:
    """[3,3] float64 rotation of the quaternion ``wxyz`` (normalised here; any sign)."""
    q = np.asarray(wxyz, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not (n > 1e-12 and math.isfinite(n)):
        raise ValueError(f"camera quaternion {q.tolist()} has no direction")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R) -> np.ndarray:
    """[4] float64 unit quaternion wxyz (w >= 0) of a rotation matrix [3,3] (Shepperd's method: the largest of the
    four squared components first, so that no branch divides by a small number)."""
    M = np.asarray(R, dtype=np.float64).reshape(3, 3)
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    cands = np.array([tr, M[0, 0], M[1, 1], M[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + M[0, 0] - M[1, 1] - M[2, 2], 0.0))
        q = [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 + M[1, 1] - M[0, 0] - M[2, 2], 0.0))
        q = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + M[2, 2] - M[0, 0] - M[1, 1], 0.0))
        q = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def viewer_camera(wxyz, position, fov: float, width: int, height: int, *, name: str = "viewer") -> Camera:
    """The :class:`Camera` of a browser view.

    Args:
        wxyz: [4] camera->world rotation of the viewer (OpenCV axes), as viser's ``client.camera.wxyz``.
        position: [3] camera centre, metres, world.
        fov: vertical field of view, radians, in (0, pi).
        width, height: image size in pixels (the render's, not necessarily the canvas').

    Returns:
        A Camera with ``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]``, ``f = (H/2) / tan(fov/2)``, and the
        world->camera ``viewmat``.
    """
    W, H = int(width), int(height)
    if W <= 0 or H <= 0:
        raise ValueError(f"viewer camera: image size {W}x{H} is not positive")
    fov = float(fov)
    if not (0.0 < fov < math.pi):
        raise ValueError(f"viewer camera: vertical field of view {fov} rad is outside (0, pi)")
    c = np.asarray(position, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(c)):
        raise ValueError(f"viewer camera: position {c.tolist()} is not finite")
    R_wc = quat_to_matrix(wxyz)
    V = np.eye(4)
    V[:3, :3] = R_wc.T
    V[:3, 3] = -R_wc.T @ c
    f = 0.5 * H / math.tan(0.5 * fov)
    K = np.array([[f, 0.0, 0.5 * W], [0.0, f, 0.5 * H], [0.0, 0.0, 1.0]])
    return Camera(K=K, viewmat=V, width=W, height=H, name=name)


def vertical_fov(K, height: int) -> float:
    """Vertical field of view (radians) of intrinsics ``K`` [3,3] for an image ``height`` pixels tall (from fy and a
    centred principal point)."""
    return 2.0 * math.atan(0.5 * float(height) / float(np.asarray(K)[1, 1]))


def viewer_pose(camera: Camera) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Where to put a browser camera to look through ``camera``: ``(wxyz [4], position [3] m, fov rad, aspect W/H)``.

    Exact inverse of :func:`viewer_camera` for a camera with square pixels and a centred principal point; for other
    intrinsics the pose is exact and the field of view is the vertical one of fy.
    """
    V = np.asarray(camera.viewmat, dtype=np.float64)
    R_cw = V[:3, :3]
    c = -R_cw.T @ V[:3, 3]
    return matrix_to_quat(R_cw.T), c, vertical_fov(camera.K, camera.height), float(camera.width) / float(camera.height)


def fit_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(w, h) of a ``width`` x ``height`` canvas scaled down (never up) so that its longer side is at most
    ``max_side`` pixels, keeping the aspect ratio; at least 1 x 1."""
    W, H = max(int(width), 1), max(int(height), 1)
    s = min(1.0, float(max_side) / max(W, H))
    return max(1, int(round(W * s))), max(1, int(round(H * s)))
