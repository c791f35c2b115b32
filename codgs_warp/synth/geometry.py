"""Rotation and quaternion helpers for the synthetic scenes (NumPy, float64).

Quaternions are (w, x, y, z), unit, Hamilton product; ``quat_mul(a, b)`` applies ``b`` first, so the rigid
update of a Gaussian's orientation is ``quat_mul(quat_from_matrix(R), q0)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "axis_angle_matrix",
    "look_at_viewmat",
    "matrix_from_quat",
    "quat_from_matrix",
    "quat_mul",
    "rot_x",
    "rot_y",
    "rot_z",
]


def rot_x(a: float) -> np.ndarray:
    """[3,3] rotation by ``a`` radians about +x."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """[3,3] rotation by ``a`` radians about +y."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """[3,3] rotation by ``a`` radians about +z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """[3,3] rotation by ``angle`` radians about ``axis`` [3] (any length > 0), Rodrigues' formula."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions ``a`` [...,4] and ``b`` [...,4] (broadcast) -> [...,4]."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [...,3,3] -> unit wxyz quaternions [...,4] with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    n = M.shape[0]
    q = np.empty((n, 4))
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    diag = np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]], 1)
    case = np.where(tr > diag.max(1), 3, diag.argmax(1))
    # case 3: w largest
    m = case == 3
    s = np.sqrt(np.maximum(tr[m] + 1.0, 1e-300)) * 2.0
    q[m, 0] = 0.25 * s
    q[m, 1] = (M[m, 2, 1] - M[m, 1, 2]) / s
    q[m, 2] = (M[m, 0, 2] - M[m, 2, 0]) / s
    q[m, 3] = (M[m, 1, 0] - M[m, 0, 1]) / s
    for i, (j, k) in ((0, (1, 2)), (1, (2, 0)), (2, (0, 1))):
        m = case == i
        s = np.sqrt(np.maximum(1.0 + M[m, i, i] - M[m, j, j] - M[m, k, k], 1e-300)) * 2.0
        q[m, 0] = (M[m, k, j] - M[m, j, k]) / s
        q[m, 1 + i] = 0.25 * s
        q[m, 1 + j] = (M[m, j, i] + M[m, i, j]) / s
        q[m, 1 + k] = (M[m, k, i] + M[m, i, k]) / s
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(shape + (4,))


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Unit wxyz quaternions [...,4] -> rotation matrices [...,3,3]."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def look_at_viewmat(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """[4,4] world->camera transform (OpenCV axes: x right, y down, z forward) of a camera at ``eye`` [3]
    looking at ``target`` [3], with ``up`` [3] the world direction that appears upwards in the image."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))  # right = forward x up
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at_viewmat: the viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    V = np.eye(4)
    V[:3, :3] = R
    V[:3, 3] = -R @ eye
    return V
