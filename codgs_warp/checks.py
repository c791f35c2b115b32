"""Checks of a stream's configuration that can tell, before the first frame, that the update will never move anything.

A run with one of these problems finishes with exit 0 and numbers that look like results (the codec update equal to
the static keyframe, or a black test view); :func:`configuration_warnings` names the reason so that the stream can
warn once at its start (``StreamController.stream`` does).
"""

from __future__ import annotations

import numpy as np

from .cameras import CameraRig

__all__ = ["configuration_warnings", "distinct_views"]

ALPHA_MIN = 1.0 / 255.0
"""Opacity below which a Gaussian never contributes to a pixel (the rasterizer skips alpha < 1/255)."""


def distinct_views(rig: CameraRig, *, rel_tol: float = 1e-6) -> list[list[int]]:
    """Groups of cameras of ``rig`` that are one physical view: the same centre, orientation and intrinsics.

    Args:
        rig: the cameras.
        rel_tol: centres closer than ``rel_tol`` times the rig's size (the largest distance between centres, at least
            1 m), rotations within ``rel_tol`` rad and intrinsics within ``rel_tol`` relative count as the same.

    Returns:
        one list of camera indices per distinct view, in rig order (a rig without duplicates gives C singletons).
    """
    C = len(rig)
    centres = rig.centers
    span = max(1.0, float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1)))) if C > 1 else 1.0
    R = rig.viewmats[:, :3, :3]
    groups: list[list[int]] = []
    for c in range(C):
        for grp in groups:
            a = grp[0]
            same_centre = np.linalg.norm(centres[c] - centres[a]) <= rel_tol * span
            cos = (np.trace(R[c] @ R[a].T) - 1.0) / 2.0
            same_axes = np.arccos(np.clip(cos, -1.0, 1.0)) <= rel_tol
            same_K = np.abs(rig.Ks[c] - rig.Ks[a]).max() <= rel_tol * max(1.0, np.abs(rig.Ks[a]).max())
            if same_centre and same_axes and same_K:
                grp.append(c)
                break
        else:
            groups.append([c])
    return groups


def _in_view(means: np.ndarray, rig: CameraRig, near: float) -> np.ndarray:
    """bool [N]: the centre is in front of some camera of ``rig`` (z >= near) and projects inside its image."""
    seen = np.zeros(means.shape[0], bool)
    for c in range(len(rig)):
        V = rig.viewmats[c]
        X = means @ V[:3, :3].T + V[:3, 3]
        z = X[:, 2]
        front = z >= near
        uv = np.full((means.shape[0], 2), -1.0)
        uv[front] = (X[front] @ rig.Ks[c].T)[:, :2] / z[front, None]
        seen |= front & (uv[:, 0] >= 0) & (uv[:, 0] < rig.width) & (uv[:, 1] >= 0) & (uv[:, 1] < rig.height)
    return seen


def configuration_warnings(
    train: CameraRig, test: CameraRig | None, config, keyframe, *, near: float = 0.01
) -> list[str]:
    """Reasons why the stream of ``keyframe`` seen by ``train`` (and rendered for ``test``) cannot move anything, or
    cannot be seen: one sentence each, empty when none applies.

    Args:
        train: the input cameras (whose motion vectors move the Gaussians).
        test: the held-out cameras that are rendered (None: not checked).
        config: the :class:`~codgs_warp.config.UpdateConfig` (its ``voxels.consensus`` K; 1 for another object).
        keyframe: the first keyframe, a :class:`~codgs_warp.gaussians.Gaussians` (one host read of its means and
            opacities) or anything with ``means_numpy()`` and ``opacities_numpy()``.
        near: the near plane of the renders, metres.

    Checks: fewer train cameras than the consensus K (no voxel can ever be valid); train cameras that are one view
    (the consensus then counts one physical view more than once; fewer distinct views than K is the first case
    again); a keyframe with no Gaussian, or none whose opacity reaches 1/255; no Gaussian centre in front of and
    inside the image of any train camera (nothing to lift) or of any test camera (the test views show background).
    """
    K = int(config.voxels.consensus) if hasattr(config, "voxels") else 1
    return _consensus_warnings(train, K) + _keyframe_warnings(train, test, keyframe, near)


def _consensus_warnings(train: CameraRig, K: int) -> list[str]:
    """The rig against the consensus K: fewer train cameras than K (no voxel can ever be valid), or train cameras
    that are one physical view (counted more than once by the consensus)."""
    out: list[str] = []
    C = len(train)
    if C < K:
        out.append(
            f"the rig has {C} train camera{'s' if C != 1 else ''} but a voxel moves only when {K} cameras agree "
            f"(UpdateConfig.consensus = {K}): the update can never move anything and every P-frame stays the keyframe"
        )
    else:
        groups = [g for g in distinct_views(train) if len(g) > 1]
        if groups:
            names = "; ".join(", ".join(train.names[i] for i in g) for g in groups)
            n_views = len(distinct_views(train))
            if n_views < K:
                out.append(
                    f"train cameras {names} are one view (same pose and intrinsics): {n_views} distinct view"
                    f"{'s' if n_views != 1 else ''} for a consensus of {K} cameras; their motion vectors agree by "
                    "construction, so that consensus means nothing (and without the copies nothing could move)"
                )
            else:
                out.append(
                    f"train cameras {names} are one view (same pose and intrinsics): their motion vectors agree by "
                    f"construction, so one physical view can pass the consensus of {K} cameras"
                )
    return out


def _keyframe_warnings(train: CameraRig, test: CameraRig | None, keyframe, near: float) -> list[str]:
    """The keyframe against the cameras: no Gaussian, none opaque enough to render, or no visible centre in front of
    and inside the image of any train (nothing to lift) or test camera (the test views show background)."""
    out: list[str] = []
    means = np.asarray(keyframe.means_numpy(), np.float64).reshape(-1, 3)
    opac = np.asarray(keyframe.opacities_numpy(), np.float64).reshape(-1)
    N = means.shape[0]
    if N == 0:
        out.append("the keyframe has no Gaussians: nothing renders and nothing moves")
        return out
    visible = opac >= ALPHA_MIN
    if not visible.any():
        out.append(
            f"all {N} Gaussians of the keyframe are transparent (opacity below 1/255, the largest "
            f"{opac.max():.2g}): nothing renders, no depth, nothing moves"
        )
        return out
    finite = np.isfinite(means).all(axis=1)
    m = np.where(finite[:, None], means, 0.0)
    for rig, what, consequence in (
        (train, "train", "no depth to lift the motion vectors with: nothing moves"),
        (test, "test", "the test views show only the background"),
    ):
        if rig is None or len(rig) == 0:
            continue
        seen = _in_view(m, rig, near) & finite & visible
        if not seen.any():
            out.append(
                f"no visible Gaussian of the keyframe ({int(visible.sum())} of {N}) has its centre in front of and "
                f"inside the image of any {what} camera (near plane {near:g} m): {consequence}"
            )
    return out
