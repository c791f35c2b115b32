"""The CoDGS P-frame motion update (paper sections 3.3-3.6, Algorithm 1) on Warp kernels.

:class:`MotionUpdater` owns preallocated device buffers and runs, per P-frame, one launcher of
:mod:`codgs_warp.update_stages` per stage (the ``stage_ms`` keys are the registry's ``UPDATE_STAGES``)::

    depth         (codgs_warp.rendering, depth mode, on cameras.resized(depth_factor)): depth of G(t-1) per camera
    lift          lift (or chain_origins + lift_anchored)  MV samples -> 3D correspondences (p_s, p_d, camera), Eq. 2-4
    voxels        build_voxels      per scale: hash voxel floor(p_d / s), float64 moments, Eq. 6 inputs
    kabsch        fit_voxels        per voxel: R, t (Eq. 7; or the ray-projected fit, UpdateConfig.fit),
                                    rho (closed form), validity (Eq. 8-9), significance test,
                                    eta (second pass over the correspondences)
    update        select_and_apply  per Gaussian: rule FF / FR / IR (Eq. 11), g' = R g + t, q' = q(R) q (Eq. 12)

Beyond the paper (config knobs): the significance test (``UpdateConfig.significance``, on by default; None is the
paper) leaves a valid voxel static unless its fit explains significantly more than "no motion"; the observation
floor ``tau_obs="auto"`` follows the rig (:meth:`MotionUpdater.expected_correspondences`); the ray fit
(``fit="ray"``, the default; "kabsch" is the paper) removes the bias of Eq. 4's constant-depth lift.

Precision: correspondences are float64 world points (the lift back-projects in float64), moments are float64
sums (float64 atomics) relative to each voxel's own centre, and the update is applied relative to the voxel centre, so a
scene
1e4 m from the origin loses nothing beyond the float32 storage of the Gaussian means themselves.

Host synchronisation: between the upload of the motion vectors (a host->device copy of this frame's blocks) and
the final read of the small counter array that fills :class:`UpdateStats`, ``step_with_depth`` performs no host
read: every launch has a fixed dimension (the buffer capacities) and reads its element counts from device arrays,
so that part can be captured in a CUDA graph. What blocks capturing the whole step: (1) the MV upload, whose size
changes every frame (a graph would copy from a pinned staging buffer of fixed capacity instead), (2) a capacity
growth when a frame brings more MV samples than any before (reallocation; the first frames settle it), (3) the
stats read-back at the end (one 4(1 + 5 S)-byte copy), and (4) the first step measuring the scene length scale from
the keyframe (one read of the means; call :meth:`MotionUpdater.set_keyframe` ahead to move it out of the loop).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import warp as wp

from ._warp import get_device
from .cameras import CameraRig
from .config import UpdateConfig, scene_length_scale
from .stages import UPDATE_STAGES
from .update_stages import (
    Correspondences,
    MotionVectors,
    RigArrays,
    VoxelGrid,
    accumulate_moments,
    build_voxels,
    chain_origins,
    fit_voxels,
    lift,
    lift_anchored,
    select_and_apply,
    solve_voxels,
    voxel_hash,
    voxel_moments,
)

__all__ = ["MotionUpdater", "UpdateStats", "VoxelField", "kabsch"]

_MAX_CAMERAS = 64

DEPTH, LIFT, VOXELS, FIT, UPDATE, PHOTO = UPDATE_STAGES
"""The ``stage_ms`` keys, from the stage registry (:mod:`codgs_warp.stages`), in pipeline order."""


def _kernels():
    from .kernels import kabsch as k_kabsch
    from .kernels import lift as k_lift
    from .kernels import update as k_update
    from .kernels import voxel_hash as k_hash

    return k_lift, k_hash, k_kabsch, k_update


def _anchor_kernels():
    from .kernels import anchor as k_anchor

    return k_anchor


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


class _StageTimer:
    """Device-synchronised wall-clock times of consecutive stages, ms (:attr:`MotionUpdater.stage_ms`): each
    :meth:`mark` closes the stage that began at the previous mark (or at construction). Disabled, it neither
    synchronises nor records, so an untimed step makes no host wait."""

    def __init__(self, device, enabled: bool):
        self.device, self.enabled = device, bool(enabled)
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def mark(self, name: str) -> None:
        if self.enabled:
            wp.synchronize_device(self.device)
            now = time.perf_counter()
            self.ms[name] = (now - self._t) * 1e3
            self._t = now


@dataclass(frozen=True)
class UpdateStats:
    """What one :meth:`MotionUpdater.step` did.

    Attributes:
        samples: MV samples lifted (blocks x samples per block).
        correspondences: correspondences kept after the background and tau_mot tests.
        occupied_voxels: per scale, voxels holding at least one correspondence.
        valid_voxels: per scale, voxels passing the floor and consensus tests (Eq. 9).
        moving_voxels: per scale, valid voxels that also pass the significance test (= valid when it is off).
        moved_gaussians: per scale, Gaussians moved by a voxel of that scale.
        failed_inserts: per scale, correspondences not accumulated (hash probe limit, voxel capacity, key range).
        scales_m: the voxel sizes, metres, descending.
        floor: the observation floor per scale, correspondences.
        photo: the photometric refinement's :class:`~codgs_warp.photo.PhotoStats` (None where it did not run).
    """

    samples: int
    correspondences: int
    occupied_voxels: tuple[int, ...]
    valid_voxels: tuple[int, ...]
    moving_voxels: tuple[int, ...]
    moved_gaussians: tuple[int, ...]
    failed_inserts: tuple[int, ...]
    scales_m: tuple[float, ...]
    floor: tuple[float, ...]
    photo: Any = None


@dataclass(frozen=True)
class VoxelField:
    """The rigid motion field of one scale, for plots (numpy, one row per occupied voxel).

    Attributes:
        scale: voxel size, metres.
        centers: [V,3] float64 voxel centres, metres, world.
        R: [V,3,3] float64 rotations (identity for invalid, static or fewer-than-3 voxels).
        t: [V,3] float64 world translations (p_d = R p_s + t), metres.
        rho: [V] float64 RMS fit residual, metres (of the transform stored, identity for static voxels).
        eta: [V] float64 inlier ratio in [0, 1].
        count: [V] int32 correspondences.
        n_cams: [V] int32 distinct cameras.
        camera_mask: [V] int64 bitmask of the contributing cameras (bit c = camera c of the rig).
        valid: [V] bool, passes floor and consensus (Eq. 9).
        moving: [V] bool, valid and significantly moving (the transform applied is not the identity).
    """

    scale: float
    centers: np.ndarray
    R: np.ndarray
    t: np.ndarray
    rho: np.ndarray
    eta: np.ndarray
    count: np.ndarray
    n_cams: np.ndarray
    camera_mask: np.ndarray
    valid: np.ndarray
    moving: np.ndarray


class MotionUpdater:
    """Moves Gaussians in place from the codec motion vectors of one P-frame (Algorithm 1).

    Args:
        config: the :class:`~codgs_warp.config.UpdateConfig`.
        cameras: the input rig (at most 64 cameras); MVs come one list entry per camera, rig order.
        device: Warp device (None: CUDA when present, else CPU).
        timing: when True, :attr:`stage_ms` holds device-synchronised stage times of the last step, ms:
            ``depth`` (render), ``lift`` (MV upload + lift), ``voxels`` (hash insert + moments), ``kabsch``
            (fits, validity, eta pass), ``update`` (select + apply). The synchronisations cost a little.
            With ``anchor="keyframe"`` :attr:`lift_parts_ms` splits ``lift`` into ``upload`` (MVs to the device),
            ``chain`` (block vectors painted, origin maps chained), ``samples`` (the anchored lift) and ``votes``
            (per-Gaussian static votes); a diagnosis of the lift's cost, not a stage of its own.
    """

    def __init__(self, config: UpdateConfig, cameras: CameraRig, *, device=None, timing: bool = False):
        if len(cameras) > _MAX_CAMERAS:
            raise ValueError(
                f"MotionUpdater: the rig has {len(cameras)} cameras; the camera set of a voxel is a 64-bit mask, so at "
                f"most {_MAX_CAMERAS} are supported"
            )
        if len(cameras) == 0:
            raise ValueError("MotionUpdater: the rig has no cameras")
        self.config = config
        self.cameras = cameras
        self.device = get_device(device)
        self.timing = bool(timing)
        self.stage_ms: dict[str, float] = {}
        self.lift_parts_ms: dict[str, float] = {}
        self._k = _kernels()
        d = self.device
        K_inv = np.linalg.inv(cameras.Ks)
        c2w = cameras.cam_to_world
        self._K_inv = wp.array(K_inv, dtype=wp.mat33d, device=d)
        self._cam_R = wp.array(np.ascontiguousarray(c2w[:, :3, :3]), dtype=wp.mat33d, device=d)
        self._cam_c = wp.array(np.ascontiguousarray(c2w[:, :3, 3]), dtype=wp.vec3d, device=d)
        self._rig = RigArrays(self._K_inv, self._cam_R, self._cam_c)
        self._rasterizer = None  # the depth renders' (created on the first)
        self._near: float | None = None  # set_near's; None: the Rasterizer's default
        self._depth_rig = cameras.resized(config.depth_factor) if config.depth_factor != 1.0 else cameras
        # the rig is fixed: its K and view matrices go to the device once (a per-frame upload from pageable memory
        # would also wait for the device's earlier work)
        self._depth_arrays = self._depth_rig.warp_arrays(d)
        self.length_scale: float | None = None
        self.reference: np.ndarray | None = None
        self._S = 0
        self._block_cap = 0
        self._corr_cap = 0
        self._num_samples = 0
        self._selected = None
        self._has_run = False
        self._key = None  # keyframe maps of the anchored update (set_keyframe)
        self._photo = None  # the photometric refinement (UpdateConfig.photo_iterations > 0; created by set_keyframe)
        self._photo_warned = False
        self.keyframe_ms = 0.0
        """Milliseconds of the last keyframe's maps (anchored update; device-synchronised only with ``timing``)."""

    # ------------------------------------------------------------------ keyframe-derived parameters
    def set_keyframe(self, gaussians, images=None) -> None:
        """Measure the scene length scale L (robust extent of the means, :func:`~codgs_warp.config.scene_length_scale`)
        and a reference point (median of the means) from a keyframe, and derive voxel sizes, thresholds, grid origins
        and the observation floor. Reads the means back to the host once. Called by the first :meth:`step`.

        With ``anchor="keyframe"`` ``gaussians`` must be the keyframe :class:`~codgs_warp.gaussians.Gaussians`: its
        depth, alpha and owning Gaussian are rendered once for every input camera (on
        ``cameras.resized(depth_factor)``),
        its means and quaternions copied, and the origin maps reset to the identity (kernels/anchor.py).

        ``images``: the decoded I-frame pictures of the train cameras (one uint8 [H,W,3] RGB array per camera, rig
        order), which the photometric refinement (``photo_iterations > 0``) takes its reference samples from; without
        them the refinement does not run in this GOP (warned once)."""
        means = (
            gaussians.means.numpy().reshape(-1, 3).astype(np.float64)
            if hasattr(gaussians, "means")
            else np.asarray(gaussians, np.float64).reshape(-1, 3)
        )
        cfg = self.config
        self.length_scale = scene_length_scale(means)
        self.reference = np.median(means, axis=0) if means.shape[0] else np.zeros(3)
        L = self.length_scale
        self.scales_m = cfg.scales_metres(L)
        self.tau_mot_m = cfg.tau_mot_metres(L)
        self.tau_in_m = cfg.tau_in_metres(L)
        self.floor = self.observation_floor(means) if cfg.tau_obs == "auto" else cfg.fixed_floor(self.scales_m)
        S = len(self.scales_m)
        # every scale's grid is placed by the keyframe's reference point (the coarsest voxel centred on it; finer
        # dyadic scales nest inside), not at multiples of the voxel size from the world origin: moving the whole scene
        # moves the cell borders with it, so the update does not depend on where the world's origin is (the same
        # voxels, the same fits), and positions relative to a voxel stay small numbers far from the origin
        origins = np.stack([self.reference - 0.5 * max(self.scales_m) for _ in self.scales_m])
        d = self.device
        self._grid_origin = wp.array(origins, dtype=wp.vec3d, device=d)
        self._grid_size = wp.array(np.asarray(self.scales_m, np.float64), dtype=wp.float64, device=d)
        self._grid = VoxelGrid(self._grid_origin, self._grid_size)
        self._floor = wp.array(np.asarray(self.floor, np.float64), dtype=wp.float64, device=d)
        if S != self._S:
            self._S = S
            self._corr_cap = 0  # reallocate the per-scale buffers
            self._counters = wp.zeros(1 + 5 * S, dtype=wp.int32, device=d)
        if not hasattr(self, "_frame_params"):
            self._frame_params = wp.ones(
                1, dtype=wp.float64, device=d
            )  # [1] correspondences per independent observation
        photo = cfg.photo_iterations > 0
        if cfg.anchor == "keyframe" or photo:
            if not hasattr(gaussians, "means"):
                raise ValueError(
                    "MotionUpdater.set_keyframe: anchor='keyframe' and the photometric refinement need the keyframe "
                    "Gaussians "
                    "(their depth is rendered), not only means"
                )
            self._set_keyframe_maps(gaussians)
        if photo:
            self._set_photo_keyframe(gaussians, images)

    def _set_photo_keyframe(self, gaussians, images) -> None:
        """The photometric refinement's voxels and reference samples of this GOP (codgs_warp/photo.py)."""
        from .photo import PhotometricRefiner

        if self._photo is None:
            self._photo = PhotometricRefiner(self.config, self.cameras, self.device)
        if images is None or any(im is None for im in images):
            self._photo.ready = False
            if not self._photo_warned:
                warnings.warn(
                    "MotionUpdater: the photometric refinement has no keyframe pictures for this GOP "
                    "(set_keyframe(..., images=...)); "
                    "it does not run until a keyframe comes with them",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._photo_warned = True
            return
        key = self._key
        self._photo.set_keyframe(
            gaussians,
            images,
            key["depth"],
            key["alpha"],
            key["id"],
            reference=self.reference,
            scale_m=self.config.photo_scale_metres(self.length_scale),
            alpha_threshold=self.config.alpha_threshold,
            near=self.near,
        )

    @property
    def photo(self):
        """The :class:`~codgs_warp.photo.PhotometricRefiner` (None when ``photo_iterations`` is 0 or before a
        keyframe)."""
        return self._photo

    def _set_keyframe_maps(self, gaussians) -> None:
        """Keyframe depth / alpha / owning Gaussian per input camera, the keyframe pose of every Gaussian, and the
        origin maps O_0(u) = u (anchored update)."""
        k_anchor = _anchor_kernels()
        d = self.device
        t0 = time.perf_counter()
        buf = self._depth_rasterizer().render(
            gaussians, self._depth_rig, mode="depth+id", camera_arrays=self._depth_arrays
        )
        C, W, H = len(self.cameras), int(self.cameras.width), int(self.cameras.height)
        key = self._key
        if key is None or key["depth"].shape != buf.depth.shape or key["means"].shape[0] != gaussians.count:
            key = {
                "depth": wp.empty_like(buf.depth),
                "alpha": wp.empty_like(buf.alpha),
                "id": wp.empty_like(buf.gaussian_id),
                "means": wp.empty(gaussians.count, dtype=wp.vec3, device=d),
                "quats": wp.empty(gaussians.count, dtype=wp.vec4, device=d),
                "origin": wp.empty((C, H, W), dtype=wp.vec2, device=d),
                "origin_next": wp.empty((C, H, W), dtype=wp.vec2, device=d),
                "pixel_mv": wp.zeros((C, H, W), dtype=wp.vec2, device=d),
                "covered": wp.zeros((C, H, W), dtype=wp.int32, device=d),
            }
        wp.copy(key["depth"], buf.depth)
        wp.copy(key["alpha"], buf.alpha)
        wp.copy(key["id"], buf.gaussian_id)
        if gaussians.count:
            wp.copy(key["means"], gaussians.means)
            wp.copy(key["quats"], gaussians.quats)
        wp.launch(k_anchor.reset_origin_map, dim=(C, H, W), inputs=[], outputs=[key["origin"]], device=d)
        self._key = key
        if getattr(self, "_moving_run", None) is not None:
            self._moving_run.zero_()
        if self.timing:
            wp.synchronize_device(d)
        self.keyframe_ms = (time.perf_counter() - t0) * 1e3

    def expected_correspondences(self, means: np.ndarray, scale_m: float) -> float:
        """Expected correspondences that a surface patch of side ``scale_m`` (metres) receives in one frame.

        E(s) = 1/4 * sum_c (fx_c fy_c s^2 / z_c^2) * rho_samples, where z_c is the median z-depth (metres) of the
        keyframe means that camera c sees (in front of it and inside its image), fx fy s^2 / z^2 the patch's image
        area in pixels when it faces the camera, rho_samples = samples_per_block / nominal_block_px the MV samples
        per pixel (1 for "all"), and 1/4 the mean over patch orientations of the facing fraction (1/2) times the
        mean foreshortening cos(theta) of a facing patch (1/2). Cameras that see no means contribute 0.
        """
        cfg = self.config
        dens = 1.0 if cfg.samples_per_block == "all" else float(cfg.samples_per_block) / float(cfg.nominal_block_px)
        m = np.asarray(means, np.float64).reshape(-1, 3)
        if m.shape[0] > 100_000:
            m = m[:: int(math.ceil(m.shape[0] / 100_000))]
        total = 0.0
        cams = self.cameras
        for c in range(len(cams)):
            V = cams.viewmats[c]
            X = m @ V[:3, :3].T + V[:3, 3]
            z = X[:, 2]
            front = z > 1e-6
            if not front.any():
                continue
            K = cams.Ks[c]
            uv = (X[front] @ K.T)[:, :2] / z[front, None]
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < cams.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cams.height)
            if not inside.any():
                continue
            zc = float(np.median(z[front][inside]))
            total += K[0, 0] * K[1, 1] * scale_m * scale_m / (zc * zc) * dens
        return 0.25 * total

    def observation_floor(self, means: np.ndarray) -> tuple[float, ...]:
        """tau_obs(s) of "auto" mode per scale: max(tau_min, auto_fraction * E(s)), E from
        :meth:`expected_correspondences` (correspondences). Like Eq. 8 it grows as s^2, but its constant follows
        the rig's intrinsics, camera distances and samples per block instead of being calibrated per dataset."""
        cfg = self.config
        return tuple(
            max(float(cfg.tau_min), float(cfg.auto_fraction) * self.expected_correspondences(means, s))
            for s in self.scales_m
        )

    @property
    def grid_origins(self) -> np.ndarray:
        """[S,3] float64 origin of each scale's voxel grid, metres: the keyframe's reference point (the median of its
        means) less half the coarsest voxel, for every scale, so the grids move with the scene."""
        if self.length_scale is None:
            raise RuntimeError("MotionUpdater.grid_origins: no keyframe yet (call set_keyframe or step)")
        return self._grid_origin.numpy().reshape(-1, 3).astype(np.float64)

    @property
    def near(self) -> float:
        """The near plane of the update's depth renders (:meth:`step`, the keyframe maps), metres; read-only, set by
        :meth:`set_near` (``StreamController`` does, from its ``near``)."""
        if self._near is None:
            from .rendering import DEFAULT_NEAR

            return DEFAULT_NEAR
        return self._near

    def set_near(self, near: float) -> None:
        """Set :attr:`near`, metres (positive, finite; ValueError otherwise)."""
        from .rendering import check_near

        self._near = check_near(near, "MotionUpdater")
        if self._rasterizer is not None:
            self._rasterizer.near = self._near

    def _depth_rasterizer(self):
        """The :class:`~codgs_warp.rendering.Rasterizer` of the depth renders, created on first use at :attr:`near`."""
        if self._rasterizer is None:
            from .rendering import Rasterizer

            self._rasterizer = Rasterizer(self.device, near=self.near)
        return self._rasterizer

    # ------------------------------------------------------------------ buffers
    def _ensure_capacity(self, blocks: int, samples: int) -> None:
        d = self.device
        S = self._S
        if blocks > self._block_cap or not hasattr(self, "_mv_dst"):
            self._block_cap = _next_pow2(max(blocks, 256))
            B = self._block_cap
            self._mv_dst = wp.zeros(B, dtype=wp.vec2, device=d)
            self._mv_src = wp.zeros(B, dtype=wp.vec2, device=d)
            self._mv_size = wp.zeros(B, dtype=wp.vec2i, device=d)
            self._mv_cam = wp.zeros(B, dtype=wp.int32, device=d)
            self._mv_offset = wp.zeros(B, dtype=wp.int32, device=d)
            # host staging (pinned on CUDA, so the per-frame copies are asynchronous; on the CPU device the
            # device arrays are written directly)
            pinned = d.is_cuda
            self._mv_dev = MotionVectors(self._mv_dst, self._mv_src, self._mv_size, self._mv_cam, self._mv_offset)
            self._mv_host = tuple(
                wp.empty(B, dtype=a.dtype, device="cpu", pinned=pinned) if d.is_cuda else a for a in self._mv_dev
            )
        if not hasattr(self, "_frame_ints"):
            pinned = d.is_cuda
            self._frame_ints = wp.zeros(2, dtype=wp.int32, device=d)  # (blocks, MV samples) of this frame
            self._num_blocks = self._frame_ints[0:1]
            self._num_corr = self._frame_ints[1:2]
            self._frame_ints_host = (
                wp.zeros(2, dtype=wp.int32, device="cpu", pinned=pinned) if d.is_cuda else self._frame_ints
            )
            self._frame_params_host = (
                wp.zeros(1, dtype=wp.float64, device="cpu", pinned=pinned) if d.is_cuda else self._frame_params
            )
        if samples > self._corr_cap or not hasattr(self, "_corr_ps"):
            P = _next_pow2(max(samples, 1024))
            self._corr_cap = P
            T = _next_pow2(2 * P)  # load <= 0.5 even if every correspondence had its own voxel
            V = min(P, int(self.config.max_voxels))
            self._corr_ps = wp.zeros(P, dtype=wp.vec3d, device=d)
            self._corr_pd = wp.zeros(P, dtype=wp.vec3d, device=d)
            self._corr_cam = wp.zeros(P, dtype=wp.int32, device=d)
            self._corr_valid = wp.zeros(P, dtype=wp.int32, device=d)
            self._corr_static = wp.zeros(P, dtype=wp.int32, device=d)
            anchored = self.config.anchor == "keyframe"
            self._corr_owner = wp.zeros(P if anchored else 1, dtype=wp.vec3d, device=d)
            self._corr_gid = wp.full(P if anchored else 1, -1, dtype=wp.int32, device=d)
            self._corr_home = wp.zeros(P if anchored else 1, dtype=wp.int32, device=d)
            self._corr_pk = wp.zeros(P if anchored else 1, dtype=wp.vec3d, device=d)
            self._corr_slot = wp.zeros((S, P), dtype=wp.int32, device=d)
            self._corr_vid = wp.zeros((S, P), dtype=wp.int32, device=d)
            self._table_keys = wp.full((S, T), -1, dtype=wp.int64, device=d)
            self._table_vid = wp.zeros((S, T), dtype=wp.int32, device=d)
            self._corr = Correspondences(
                self._corr_ps, self._corr_pd, self._corr_cam, self._corr_valid, self._corr_static, self._num_corr
            )
            self._table = voxel_hash(self._table_keys, self._table_vid, self.config.max_probes)
            self._v = self._voxel_buffers(S, V)

    def _voxel_buffers(self, S: int, V: int) -> dict:
        """The per-voxel arrays of every scale, [S, V] each (``ray`` [S, V, 43] with the ray fit, ``weight`` with
        refinement passes; [S, 1] otherwise): moments, fit outputs and counts, as update_stages' ``voxels``, with
        ``moments`` the ``VoxelMoments`` struct over the moment arrays."""
        d = self.device
        v = {
            "center": wp.zeros((S, V), dtype=wp.vec3d, device=d),
            "count": wp.zeros((S, V), dtype=wp.int32, device=d),
            "mask": wp.zeros((S, V), dtype=wp.int64, device=d),
            "sum_a": wp.zeros((S, V), dtype=wp.vec3d, device=d),
            "sum_b": wp.zeros((S, V), dtype=wp.vec3d, device=d),
            "sum_ab": wp.zeros((S, V), dtype=wp.mat33d, device=d),
            "sum_sq": wp.zeros((S, V), dtype=wp.vec2d, device=d),
            "R": wp.zeros((S, V), dtype=wp.mat33d, device=d),
            "t": wp.zeros((S, V), dtype=wp.vec3d, device=d),
            "rho": wp.zeros((S, V), dtype=wp.float64, device=d),
            "valid": wp.zeros((S, V), dtype=wp.int32, device=d),
            "ncams": wp.zeros((S, V), dtype=wp.int32, device=d),
            "inliers": wp.zeros((S, V), dtype=wp.int32, device=d),
            "votes": wp.zeros((S, V), dtype=wp.int32, device=d),
            "weight": wp.zeros((S, V if self.config.refine_passes else 1), dtype=wp.float64, device=d),
            "ray": wp.zeros(
                (S, V if self.config.fit == "ray" else 1, self._k[1].RAY_MOMENTS), dtype=wp.float64, device=d
            ),
        }
        v["moments"] = voxel_moments(v)
        return v

    def _upload_motions(self, motions) -> None:
        C = len(self.cameras)
        if len(motions) != C:
            raise ValueError(f"MotionUpdater: got motion vectors for {len(motions)} cameras, the rig has {C}")
        dst, src, size, cam = [], [], [], []
        for c, m in enumerate(motions):
            md = np.asarray(m.dst, np.float32).reshape(-1, 2)
            ms = np.asarray(m.src, np.float32).reshape(-1, 2)
            mz = np.asarray(m.size, np.int32).reshape(-1, 2)
            if not (md.shape == ms.shape == mz.shape):
                raise ValueError(
                    f"MotionUpdater: camera {c}: dst {md.shape}, src {ms.shape} and size {mz.shape} must all be [M,2]"
                )
            if mz.size and mz.min() <= 0:
                raise ValueError(f"MotionUpdater: camera {c}: block sizes must be positive")
            dst.append(md)
            src.append(ms)
            size.append(mz)
            cam.append(np.full(md.shape[0], c, np.int32))
        dst = np.concatenate(dst) if dst else np.zeros((0, 2), np.float32)
        src = np.concatenate(src)
        size = np.concatenate(size)
        cam = np.concatenate(cam)
        spa = self.config.samples_per_axis
        per_block = (
            (size[:, 0].astype(np.int64) * size[:, 1]) if spa == 0 else np.full(size.shape[0], spa * spa, np.int64)
        )
        offsets = np.zeros(size.shape[0], np.int64)
        if size.shape[0]:
            offsets[1:] = np.cumsum(per_block)[:-1]
        total = int(per_block.sum())
        if total >= 2**31:
            raise ValueError(f"MotionUpdater: {total} MV samples exceed the int32 slot range")
        B = dst.shape[0]
        self._ensure_capacity(B, total)
        self._num_samples = total
        cuda = self.device.is_cuda
        if B:
            for host, dev, val in zip(self._mv_host, self._mv_dev, (dst, src, size, cam, offsets.astype(np.int32))):
                host.numpy().reshape(host.shape[0], -1)[:B] = val.reshape(B, -1)
                if cuda:
                    wp.copy(dev, host, count=B)
        spb = float(total) / B if (spa == 0 and B) else float(max(spa * spa, 1))
        self._frame_ints_host.numpy()[:] = (B, total)
        self._frame_params_host.numpy()[0] = max(spb, 1.0)
        if cuda:
            wp.copy(self._frame_ints, self._frame_ints_host)
            wp.copy(self._frame_params, self._frame_params_host)

    # ------------------------------------------------------------------ the update
    def step(self, gaussians, motions) -> UpdateStats:
        """One P-frame: render depth of ``gaussians`` (G(t-1)) for every camera, then :meth:`step_with_depth`
        (``anchor="previous"``), or chain the origin maps and lift at the keyframe (``anchor="keyframe"``, no render).

        ``motions``: one object per camera (rig order) with ``dst``, ``src`` float32 [M,2] block centres (pixels)
        and ``size`` int32 [M,2] block (w, h) (e.g. ``codgs_warp.codec.FrameMotion``). Moves ``gaussians`` in place.
        """
        if self.config.anchor == "keyframe":
            stats = self._step_anchored(gaussians, motions)
        else:
            timer = _StageTimer(self.device, self.timing)
            buf = self._depth_rasterizer().render(
                gaussians, self._depth_rig, mode="depth", camera_arrays=self._depth_arrays
            )
            timer.mark(DEPTH)
            stats = self.step_with_depth(gaussians, motions, buf.depth, buf.alpha)
            if self.timing:
                self.stage_ms[DEPTH] = timer.ms[DEPTH]
        if self.config.photo_iterations > 0:
            stats = self._refine(gaussians, motions, stats)
        return stats

    def _refine(self, gaussians, motions, stats: UpdateStats) -> UpdateStats:
        """Stage ``photo``: the photometric refinement of the codec-updated ``gaussians`` against frame t's decoded
        train
        pictures (``motions[c].image``), with the occlusion test on a depth render of the codec-updated model
        (``photo_occlusion``) and, anchored, the blocks' coverage (intra blocks are new content)."""
        cfg = self.config
        timer = _StageTimer(self.device, self.timing)
        ph = self._photo
        if ph is None or not ph.ready:
            return stats
        images = [getattr(m, "image", None) for m in motions]
        render = None
        if cfg.photo_occlusion:

            def render(g):
                return (
                    self._depth_rasterizer()
                    .render(g, self._depth_rig, mode="depth", camera_arrays=self._depth_arrays)
                    .depth
                )

        covered = self._key["covered"] if cfg.anchor == "keyframe" and self._key is not None else None
        state = (
            self._hold
            if cfg.static_vote is not None
            and cfg.static_vote_by == "gaussian"
            and getattr(self, "_hold", None) is not None
            else None
        )
        ps = ph.refine(gaussians, images, render_depth=render, covered=covered, gauss_state=state)
        timer.mark(PHOTO)
        if self.timing:
            self.stage_ms[PHOTO] = timer.ms[PHOTO]
        return replace(stats, photo=ps)

    def step_with_depth(self, gaussians, motions, depth, alpha) -> UpdateStats:
        """The update after the depth rendering: lift -> voxels -> Kabsch -> select/apply, in place.

        Args:
            gaussians: G(t-1), moved in place (means, quats; scales, opacity and colour untouched).
            motions: as in :meth:`step`.
            depth: float32 [C, Hd, Wd] z-depth of G(t-1), metres (0 where nothing is hit); Warp array or numpy.
                Any resolution: full-resolution pixel u is read at depth pixel floor(u * (Wd / W, Hd / H)).
            alpha: float32 [C, Hd, Wd] accumulated opacity, same layout.
        """
        cfg = self.config
        if self.length_scale is None:
            self.set_keyframe(gaussians)
        depth = self._as_depth(depth, "depth")
        alpha = self._as_depth(alpha, "alpha")
        if depth.shape != alpha.shape or depth.shape[0] != len(self.cameras):
            raise ValueError(
                f"MotionUpdater: depth {depth.shape} and alpha {alpha.shape} must both be [C={len(self.cameras)}, H, W]"
            )
        timer = _StageTimer(self.device, self.timing)
        self._begin_frame(motions)
        lift(
            self._mv_dev,
            self._num_blocks,
            cfg.samples_per_axis,
            self._rig,
            depth,
            alpha,
            image_size=self._image_size,
            alpha_threshold=cfg.alpha_threshold,
            tau_mot=self.tau_mot_m,
            corr=self._corr,
            counters=self._counters,
            device=self.device,
        )
        timer.mark(LIFT)
        return self._run_from_correspondences(gaussians, timer, index_points=self._index_points())

    def _begin_frame(self, motions) -> None:
        """This frame's MVs to the device (:meth:`_upload_motions`), the counters zeroed and the voxel hash emptied."""
        self._upload_motions(motions)
        self._counters.zero_()
        self._table_keys.fill_(-1)

    @property
    def _image_size(self) -> tuple:
        """(W, H) of the rig's full-resolution images, pixels: what the lifts scale depth-map pixels by."""
        return self.cameras.width, self.cameras.height

    def _step_anchored(self, gaussians, motions) -> UpdateStats:
        """The anchored P-frame (kernels/anchor.py): paint the blocks' vectors, chain the origin maps, lift at the
        keyframe, then voxels -> fit -> select/apply as the paper's update (voxels indexed by p_s, where the model
        is)."""
        cfg = self.config
        d = self.device
        if self._key is None or self.length_scale is None:
            self.set_keyframe(gaussians)
        key = self._key
        if key["means"].shape[0] != gaussians.count:
            raise ValueError(
                f"MotionUpdater: the Gaussians have {gaussians.count} entries, the keyframe had "
                f"{key['means'].shape[0]}; call set_keyframe on a new keyframe"
            )
        timer, parts = _StageTimer(d, self.timing), _StageTimer(d, self.timing)
        self._begin_frame(motions)
        parts.mark("upload")
        if cfg.mv_smoothing and "smooth_mv" not in key:
            key["smooth_mv"] = wp.zeros_like(key["pixel_mv"])
        chain_origins(self._mv_dev, self._num_blocks, key, mv_smoothing=cfg.mv_smoothing, device=d)
        parts.mark("chain")
        lift_anchored(
            self._mv_dev,
            self._num_blocks,
            cfg.samples_per_axis,
            key,
            self._rig,
            gaussians,
            image_size=self._image_size,
            alpha_threshold=cfg.alpha_threshold,
            tau_mot=self.tau_mot_m,
            corr=self._corr,
            owner=self._corr_owner,
            gid=self._corr_gid,
            home=self._corr_home,
            pk=self._corr_pk,
            counters=self._counters,
            device=d,
        )
        parts.mark("samples")
        if cfg.static_vote is not None and cfg.static_vote_by == "gaussian":
            self._vote_gaussians(gaussians)
        parts.mark("votes")
        if self.timing:
            self.lift_parts_ms = parts.ms
        timer.mark(LIFT)
        timer.ms[DEPTH] = 0.0
        return self._run_from_correspondences(gaussians, timer, index_points=self._index_points())

    def _vote_gaussians(self, gaussians) -> None:
        """Per-Gaussian static votes (kernels/attribution.py): Gaussians whose own observations mostly show no image
        motion are held still this frame; those observed moving take no static voxel."""
        from .kernels import attribution as k_attr

        d = self.device
        N = gaussians.count
        if getattr(self, "_gauss_obs", None) is None or self._gauss_obs.shape[0] != N:
            self._gauss_obs = wp.zeros(N, dtype=wp.int32, device=d)
            self._gauss_still = wp.zeros(N, dtype=wp.int32, device=d)
            self._hold = wp.zeros(N, dtype=wp.int32, device=d)
            self._moving_run = wp.zeros(N, dtype=wp.int32, device=d)
            self._gauss_home = wp.zeros(N, dtype=wp.int32, device=d)
        self._gauss_obs.zero_()
        self._gauss_still.zero_()
        self._gauss_home.zero_()
        wp.launch(
            k_attr.count_gaussian_votes,
            dim=self._corr_cap,
            inputs=[self._corr_gid, self._corr_valid, self._corr_static, self._corr_home, self._num_corr],
            outputs=[self._gauss_obs, self._gauss_still, self._gauss_home],
            device=d,
        )
        wp.launch(
            k_attr.classify_gaussians,
            dim=N,
            inputs=[
                self._gauss_obs,
                self._gauss_still,
                self._gauss_home,
                float(self.config.static_vote),
                int(self.config.moving_frames),
            ],
            outputs=[self._moving_run, self._hold],
            device=d,
        )

    def step_from_correspondences(self, gaussians, ps, pd, cameras, *, index_by: str | None = None) -> UpdateStats:
        """The update after the lift, on given correspondences: voxels -> fit -> select/apply, in place.

        For tests, benchmarks and the loss ladder (benchmarks/loss_ladder.py): correspondences that no lift of codec
        vectors produces (exact 3D motion, true 2D motion).

        Args:
            gaussians: G(t-1), moved in place.
            ps, pd: [P,3] float64 p_s (where a surface point was at t-1) and p_d (where it is at t), metres, world.
            cameras: [P] int camera index of each correspondence (rig order; the ray fit reads its view ray, the
                consensus test its camera).
            index_by: "pd" (the paper) or "ps" (the anchored update): the point that picks a correspondence's voxel;
                None: as this updater's ``anchor`` does.
        """
        ps = np.asarray(ps, np.float64).reshape(-1, 3)
        pd = np.asarray(pd, np.float64).reshape(-1, 3)
        cam = np.asarray(cameras).reshape(-1)
        if ps.shape != pd.shape or cam.shape[0] != ps.shape[0]:
            raise ValueError(
                f"MotionUpdater.step_from_correspondences: ps {ps.shape}, pd {pd.shape} and cameras {cam.shape} must "
                "be [P,3], [P,3], [P]"
            )
        if cam.size and (cam.min() < 0 or cam.max() >= len(self.cameras)):
            raise ValueError(
                f"MotionUpdater.step_from_correspondences: camera indices must lie in [0, {len(self.cameras)})"
            )
        if not (np.isfinite(ps).all() and np.isfinite(pd).all()):
            raise ValueError("MotionUpdater.step_from_correspondences: ps and pd must be finite")
        if index_by is None:
            index_by = "ps" if self.config.voxel_key == "owner" else self.config.voxel_key
        if index_by not in ("ps", "pd"):
            raise ValueError(
                f"MotionUpdater.step_from_correspondences: index_by must be 'ps' or 'pd', got {index_by!r}"
            )
        if self.length_scale is None:
            self.set_keyframe(gaussians)
        n = ps.shape[0]
        self._ensure_capacity(1, n)
        self._num_samples = n
        P = self._corr_cap
        self._num_corr.assign(np.array([n], np.int32))
        self._corr_ps.assign(np.pad(ps, ((0, P - n), (0, 0))))
        self._corr_pd.assign(np.pad(pd, ((0, P - n), (0, 0))))
        self._corr_cam.assign(np.pad(cam.astype(np.int32), (0, P - n)))
        self._corr_valid.assign(np.pad(np.ones(n, np.int32), (0, P - n)))
        self._corr_static.zero_()
        return self._run_from_correspondences(gaussians, index_points=self._corr_ps if index_by == "ps" else None)

    def _index_points(self):
        """The correspondence points that pick the voxels (``UpdateConfig.voxel_key``)."""
        return {"pd": self._corr_pd, "ps": self._corr_ps, "owner": self._corr_owner}[self.config.voxel_key]

    def origin_maps(self) -> np.ndarray:
        """float32 [C,H,W,2]: the keyframe pixel of every pixel's content after the last step (NaN where unknown);
        anchored update only (a host read)."""
        if self._key is None:
            raise RuntimeError(
                "MotionUpdater.origin_maps: no keyframe maps (anchor='keyframe' and a keyframe are needed)"
            )
        o = self._key["origin"].numpy().reshape(*self._key["origin"].shape, 2).copy()
        o[o[..., 0] < -0.5e9] = np.nan
        return o

    def _run_from_correspondences(self, gaussians, timer=None, index_points=None) -> UpdateStats:
        """voxels -> fit -> select/apply on the correspondence buffers as the lift left them.

        ``timer``: the step's :class:`_StageTimer` (None: a direct call, which clears the counters and the voxel hash
        itself and leaves :attr:`stage_ms` as it was); ``index_points``: the [P] points that pick the voxels (None:
        p_d).
        """
        cfg, d, base = self.config, self.device, 1
        if timer is None:
            timer = _StageTimer(d, False)
            self._counters.zero_()
            self._table_keys.fill_(-1)
        build_voxels(
            self._corr_pd if index_points is None else index_points,
            self._corr,
            self._grid,
            self._table,
            self._corr_slot,
            self._corr_vid,
            self._v,
            cam_c=self._cam_c,
            use_ray=1 if cfg.fit == "ray" else 0,
            ray_eps=cfg.ray_epsilon,
            counters=self._counters,
            base=base,
            device=d,
        )
        timer.mark(VOXELS)
        fit_voxels(
            cfg,
            self._corr,
            self._corr_vid,
            self._v,
            floor=self._floor,
            frame_params=self._frame_params,
            cam_c=self._cam_c,
            tau_in=self.tau_in_m,
            counters=self._counters,
            base=base,
            device=d,
        )
        timer.mark(FIT)
        self._select_and_apply(gaussians, index_points, base)
        timer.mark(UPDATE)
        self._has_run = True
        stats = self._read_stats()
        if any(stats.failed_inserts):
            warnings.warn(
                f"MotionUpdater: {stats.failed_inserts} correspondences per scale could not be inserted into the voxel "
                "hash "
                f"(probe limit {cfg.max_probes}, voxel capacity {self._v['count'].shape[1]}, or keys beyond +-2^20 "
                "cells); "
                "raise UpdateConfig.max_voxels",
                RuntimeWarning,
                stacklevel=2,
            )
        if self.timing and timer.ms:
            self.stage_ms = timer.ms
        return stats

    def _select_and_apply(self, gaussians, index_points, base: int) -> None:
        """Stage ``update``: :func:`~codgs_warp.update_stages.select_and_apply` with this frame's per-Gaussian votes,
        scores and keyframe pose, then the per-Gaussian attribution (``gaussian_prior``, voxels keyed by the owner)."""
        cfg, d = self.config, self.device
        N = gaussians.count
        if self._selected is None or self._selected.shape[0] != N or self._selected.device != d:
            self._selected = wp.zeros(N, dtype=wp.int32, device=d)
            self._moved = wp.zeros(N, dtype=wp.int32, device=d)
        if not N:
            return
        select_and_apply(
            gaussians,
            self._grid,
            self._table,
            self._v,
            rule=cfg.rule,
            hold=self._hold_args(N),
            scores=self._own_scores(gaussians),
            key_pose=self._key_pose_args(N),
            selected=self._selected,
            moved=self._moved,
            counters=self._counters,
            base=base,
            device=d,
        )
        if cfg.gaussian_prior is not None and index_points is not None and index_points is self._corr_owner:
            self._correct_gaussians(gaussians)

    def _read_stats(self) -> UpdateStats:
        """The :class:`UpdateStats` of the step just run: one read of the counter array (4 (1 + 5 S) bytes)."""
        cnt = self._counters.numpy()
        V = self._v["count"].shape[1]
        per = cnt[1:].reshape(self._S, 5)
        return UpdateStats(
            samples=self._num_samples,
            correspondences=int(cnt[0]),
            occupied_voxels=tuple(int(min(x, V)) for x in per[:, 0]),
            valid_voxels=tuple(int(x) for x in per[:, 1]),
            moving_voxels=tuple(int(x) for x in per[:, 4]),
            moved_gaussians=tuple(int(x) for x in per[:, 2]),
            failed_inserts=tuple(int(x) for x in per[:, 3]),
            scales_m=tuple(self.scales_m),
            floor=tuple(float(f) for f in self.floor),
        )

    def _own_scores(self, gaussians):
        """(gauss_score, gauss_count) of select_and_apply: rule "own" scores each scale by the Gaussian's own
        observations (kernels/attribution.py), else [1, 1] dummies."""
        d = self.device
        if self.config.rule != "own":
            if getattr(self, "_no_score", None) is None:
                self._no_score = (
                    wp.zeros((1, 1), dtype=wp.float64, device=d),
                    wp.zeros((1, 1), dtype=wp.int32, device=d),
                )
            return self._no_score
        from .kernels import attribution as k_attr

        N, S, v = gaussians.count, self._S, self._v
        if getattr(self, "_gauss_score", None) is None or self._gauss_score.shape != (N, S):
            self._gauss_score = wp.zeros((N, S), dtype=wp.float64, device=d)
            self._gauss_count = wp.zeros((N, S), dtype=wp.int32, device=d)
        self._gauss_score.zero_()
        self._gauss_count.zero_()
        wp.launch(
            k_attr.score_gaussian_scales,
            dim=(S, self._corr_cap),
            inputs=[
                self._corr_ps,
                self._corr_pd,
                self._corr_cam,
                self._corr_gid,
                self._num_corr,
                self._corr_vid,
                v["center"],
                v["R"],
                v["t"],
                v["valid"],
                self._cam_c,
                float(self.config.ray_epsilon),
            ],
            outputs=[self._gauss_score, self._gauss_count],
            device=d,
        )
        return self._gauss_score, self._gauss_count

    def _hold_args(self, N):
        """(state, use_state) of select_and_apply: the per-Gaussian votes of this frame, or a dummy."""
        cfg = self.config
        if (
            cfg.static_vote is not None
            and cfg.static_vote_by == "gaussian"
            and getattr(self, "_hold", None) is not None
            and self._hold.shape[0] == N
        ):
            return self._hold, 1
        if getattr(self, "_no_hold", None) is None:
            self._no_hold = wp.zeros(1, dtype=wp.int32, device=self.device)
        return self._no_hold, 0

    def _key_pose_args(self, N):
        """(key_means, key_quats) of select_and_apply: the keyframe pose (state "home"), or dummies."""
        if self._key is not None and self._key["means"].shape[0] == N:
            return self._key["means"], self._key["quats"]
        if getattr(self, "_no_pose", None) is None:
            self._no_pose = (
                wp.zeros(1, dtype=wp.vec3, device=self.device),
                wp.zeros(1, dtype=wp.vec4, device=self.device),
            )
        return self._no_pose

    def _correct_gaussians(self, gaussians) -> None:
        """Per-Gaussian attribution after the voxel motion (kernels/attribution.py): each moved Gaussian follows what
        its
        own anchored observations still show, shrunk to its voxel's motion by ``UpdateConfig.gaussian_prior``."""
        from .kernels import attribution as k_attr

        d = self.device
        N = gaussians.count
        if getattr(self, "_gauss_A", None) is None or self._gauss_A.shape[0] != N:
            self._gauss_A = wp.zeros(N, dtype=wp.mat33d, device=d)
            self._gauss_b = wp.zeros(N, dtype=wp.vec3d, device=d)
            self._gauss_n = wp.zeros(1, dtype=wp.int32, device=d)
        self._gauss_A.zero_()
        self._gauss_b.zero_()
        self._gauss_n.zero_()
        key = self._key
        wp.launch(
            k_attr.accumulate_gaussian_residuals,
            dim=self._corr_cap,
            inputs=[
                self._corr_pk,
                self._corr_pd,
                self._corr_cam,
                self._corr_gid,
                self._corr_valid,
                self._num_corr,
                key["means"],
                key["quats"],
                gaussians.means,
                gaussians.quats,
                self._moved,
                self._cam_c,
                float(self.config.ray_epsilon),
            ],
            outputs=[self._gauss_A, self._gauss_b],
            device=d,
        )
        wp.launch(
            k_attr.apply_gaussian_corrections,
            dim=N,
            inputs=[
                self._gauss_A,
                self._gauss_b,
                self._moved,
                float(self.config.gaussian_prior),
                float(self.tau_mot_m),
            ],
            outputs=[gaussians.means, self._gauss_n],
            device=d,
        )

    def _launch_kabsch(self, base, *, significance, consensus, floor, use_f32=None):
        """The per-voxel solve alone (:func:`~codgs_warp.update_stages.solve_voxels`) on this updater's moments;
        ``use_f32`` None: as ``UpdateConfig.svd`` (benchmarks/motion.py compares the float32 and float64 solves)."""
        cfg = self.config
        solve_voxels(
            self._v,
            self._counters,
            base,
            floor,
            self._frame_params,
            consensus=consensus,
            significance=significance,
            use_f32=bool(use_f32) if use_f32 is not None else cfg.svd == "float32",
            use_ray=cfg.fit == "ray",
            static_vote=cfg.static_vote or 0.0,
            device=self.device,
        )

    def _as_depth(self, a, name):
        if isinstance(a, wp.array):
            if a.ndim != 3 or a.dtype != wp.float32:
                raise ValueError(
                    f"MotionUpdater: {name} must be a float32 [C,H,W] array, got {a.dtype} with {a.ndim} dims"
                )
            return a if a.device == self.device else a.to(self.device)
        arr = np.ascontiguousarray(a, dtype=np.float32)
        if arr.ndim != 3:
            raise ValueError(f"MotionUpdater: {name} must be [C,H,W], got shape {arr.shape}")
        return wp.array(arr, dtype=wp.float32, device=self.device)

    # ------------------------------------------------------------------ inspection (host reads)
    def _require_run(self, what):
        if not self._has_run:
            raise RuntimeError(f"MotionUpdater.{what}: no step has run yet")

    def voxel_field(self, scale_index: int) -> VoxelField:
        """The voxel field of scale ``scale_index`` (0 = coarsest) of the last step (numpy copies)."""
        self._require_run("voxel_field")
        if not 0 <= scale_index < self._S:
            raise IndexError(f"MotionUpdater.voxel_field: scale index {scale_index} out of range [0, {self._S})")
        s = scale_index
        v = self._v
        V = v["count"].shape[1]
        n = min(int(self._counters.numpy()[1 + 5 * s]), V)
        c = v["center"].numpy()[s, :n].astype(np.float64)
        R = v["R"].numpy()[s, :n].reshape(n, 3, 3)
        t_rel = v["t"].numpy()[s, :n].reshape(n, 3)
        t = c + t_rel - np.einsum("nij,nj->ni", R, c)
        count = v["count"].numpy()[s, :n].astype(np.int32)
        valid = v["valid"].numpy()[s, :n]
        return VoxelField(
            scale=float(self.scales_m[s]),
            centers=c,
            R=R,
            t=t,
            rho=v["rho"].numpy()[s, :n].astype(np.float64),
            eta=v["inliers"].numpy()[s, :n] / np.maximum(count, 1),
            count=count,
            n_cams=v["ncams"].numpy()[s, :n].astype(np.int32),
            camera_mask=v["mask"].numpy()[s, :n].astype(np.int64),
            valid=valid != 0,
            moving=valid == 2,
        )

    def correspondences(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept correspondences of the last step: (p_s [P,3], p_d [P,3] float64 metres world, camera [P] int32),
        in slot order (camera, block, sample)."""
        self._require_run("correspondences")
        n = self._num_samples
        valid = self._corr_valid.numpy()[:n] != 0
        ps = self._corr_ps.numpy()[:n].reshape(n, 3)[valid]
        pd = self._corr_pd.numpy()[:n].reshape(n, 3)[valid]
        cam = self._corr_cam.numpy()[:n][valid].astype(np.int32)
        return ps, pd, cam

    def selected_scale(self) -> np.ndarray:
        """int32 [N]: the scale index each Gaussian took in the last step, -1 where none was valid."""
        self._require_run("selected_scale")
        return self._selected.numpy().astype(np.int32)


def kabsch(src, dst, *, svd: str = "float64", device=None) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid fit dst ~ R src + t (Eq. 5-7) through the voxel kernels of the update (one voxel).

    Args:
        src, dst: [N,3] points (exactly that shape: nothing is reshaped, a [3,N] array is refused), finite, any units
            (metres in the library). N = 0 gives (I, 0); N < 3 a translation.
        svd: "float64" or "float32" (float32 SVD + refinement), as ``UpdateConfig.svd``.
        device: Warp device (None: CUDA when present).

    Supported magnitude: every |coordinate| <= 1e30, and an extent of the points about their mean (the largest
    |p - mean(src)|) of 0 or >= 1e-30; beyond either, ValueError. Why: the kernels hold float64 moments of the centred
    points (their squares) and the SVD of the cross-covariance works in products of those, which overflow past about
    1e76 (measured: a rotation 59 degrees off from 1e77, NaN from 1e154) and underflow below about 1e-77 (35 degrees
    off at 1e-100); 1e+-30 leaves a wide margin. Far from the origin the float64 centring keeps about 16 digits: the
    rotation is good to about 1e-16 x (|mean| / extent) rad (measured 4.5e-6 rad at a ratio of 4e11, 1.4e-3 at 4e13),
    and a RuntimeWarning says so past a ratio of 1e12.

    Returns:
        (R [3,3] float64 proper rotation, t [3] float64). The inputs are offset by a float64 reference
        (the mean of ``src``) before the kernels, so coordinates far from the origin lose no precision beyond
        float64's own.

    Raises:
        ValueError: a shape other than [N,3], shapes that differ, non-numeric, non-finite or out-of-range values, an
            unknown ``svd``.
    """
    src, dst = _kabsch_points(src, dst, svd)
    if src.shape[0] == 0:
        return np.eye(3), np.zeros(3)
    ref = src.mean(axis=0)
    R, t_rel = _kabsch_one_voxel(src - ref, dst - ref, use_f32=svd == "float32", device=get_device(device))
    # p_d - ref = R (p_s - ref) + t_rel  =>  t = t_rel + ref - R ref
    return R, t_rel + ref - R @ ref


_KABSCH_MAX_COORD, _KABSCH_MIN_EXTENT, _KABSCH_OFFSET_WARN = 1e30, 1e-30, 1e12
"""The supported magnitudes of :func:`kabsch` (its docstring says why) and the offset ratio past which it warns."""


def _kabsch_points(src, dst, svd) -> tuple[np.ndarray, np.ndarray]:
    """:func:`kabsch`'s checks: ``svd`` a known name, ``src``, ``dst`` real [N,3] of one N, finite and in the supported
    range (ValueError otherwise; a RuntimeWarning far from the origin). Returns both as float64 [N,3]."""
    if not isinstance(svd, str) or svd not in ("float64", "float32"):
        raise ValueError(f"kabsch: 'svd' must be 'float64' or 'float32', got {svd!r}")
    src, dst = _kabsch_array(src, "src"), _kabsch_array(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"kabsch: src {list(src.shape)} and dst {list(dst.shape)} must both be [N,3] with the same N")
    if src.shape[0] == 0:
        return src, dst
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("kabsch: src and dst must be finite")
    big = max(float(np.abs(src).max()), float(np.abs(dst).max()))
    if big > _KABSCH_MAX_COORD:
        raise ValueError(
            f"kabsch: a coordinate of {big:.3g} is beyond the supported magnitude {_KABSCH_MAX_COORD:g} (float64 "
            "moments "
            "and their SVD overflow); express the points in larger units or relative to a nearby origin"
        )
    ref = src.mean(axis=0)
    extent = max(float(np.abs(src - ref).max()), float(np.abs(dst - ref).max()))
    if 0.0 < extent < _KABSCH_MIN_EXTENT:
        raise ValueError(
            f"kabsch: the points span {extent:.3g} about their mean, below the supported {_KABSCH_MIN_EXTENT:g} "
            "(float64 products underflow); express them in smaller units"
        )
    ratio = float(np.abs(ref).max()) / extent if extent > 0.0 else 0.0
    if ratio > _KABSCH_OFFSET_WARN:
        warnings.warn(
            f"kabsch: the points lie {ratio:.2g} times their extent from the origin; float64 keeps about 16 digits, "
            f"so the rotation is good to about {1e-16 * ratio:.1g} rad",
            RuntimeWarning,
            stacklevel=3,
        )
    return src, dst


def _kabsch_array(a, name: str) -> np.ndarray:
    """``a`` as a float64 [N,3] array of real numbers (ValueError naming ``name`` otherwise; a [3,N] one is refused)."""
    try:
        arr = np.asarray(a)
    except Exception as e:  # noqa: BLE001 - ragged or otherwise unconvertible input
        raise ValueError(f"kabsch: '{name}' must be an [N,3] array of points ({e})") from None
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"kabsch: '{name}' must be an [N,3] array of real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = " (a [3,N] array? pass its transpose)" if arr.ndim == 2 and arr.shape[0] == 3 else ""
        raise ValueError(f"kabsch: '{name}' must have shape [N,3], got {list(arr.shape)}{hint}")
    return arr.astype(np.float64)


def _kabsch_one_voxel(a: np.ndarray, b: np.ndarray, *, use_f32: bool, device) -> tuple[np.ndarray, np.ndarray]:
    """(R [3,3], t [3]) float64 of b ~ R a + t for N >= 1 centred points (float64 [N,3]) through the update's own
    stages: every point in one voxel centred on the origin (:func:`~codgs_warp.update_stages.accumulate_moments`),
    then :func:`~codgs_warp.update_stages.solve_voxels` with no floor, one camera and no significance test."""
    n, d = a.shape[0], device
    corr = Correspondences(
        ps=wp.array(a, dtype=wp.vec3d, device=d),
        pd=wp.array(b, dtype=wp.vec3d, device=d),
        cam=wp.zeros(n, dtype=wp.int32, device=d),
        valid=None,
        static=wp.zeros(n, dtype=wp.int32, device=d),
        num=wp.array([n], dtype=wp.int32, device=d),
    )
    one = {
        k: wp.zeros((1, 1), dtype=t, device=d)
        for k, t in (
            ("center", wp.vec3d),
            ("count", wp.int32),
            ("mask", wp.int64),
            ("sum_a", wp.vec3d),
            ("sum_b", wp.vec3d),
            ("sum_ab", wp.mat33d),
            ("sum_sq", wp.vec2d),
            ("votes", wp.int32),
            ("R", wp.mat33d),
            ("t", wp.vec3d),
            ("rho", wp.float64),
            ("valid", wp.int32),
            ("ncams", wp.int32),
            ("inliers", wp.int32),
        )
    }
    one["ray"] = wp.zeros((1, 1, _kernels()[1].RAY_MOMENTS), dtype=wp.float64, device=d)
    one["moments"] = voxel_moments(one)
    counters = wp.array([0, 1, 0, 0, 0, 0], dtype=wp.int32, device=d)  # scale 0: one voxel allocated
    accumulate_moments(
        corr,
        wp.zeros((1, n), dtype=wp.int32, device=d),
        wp.zeros((1, 1), dtype=wp.int32, device=d),
        one,
        cam_c=wp.zeros(1, dtype=wp.vec3d, device=d),
        use_ray=0,
        ray_eps=1.0,
        vid=wp.zeros((1, n), dtype=wp.int32, device=d),
        counters=counters,
        base=1,
        device=d,
    )
    solve_voxels(
        one,
        counters,
        1,
        wp.zeros(1, dtype=wp.float64, device=d),
        wp.ones(1, dtype=wp.float64, device=d),
        consensus=1,
        significance=None,
        use_f32=use_f32,
        use_ray=False,
        static_vote=0.0,
        device=d,
    )
    return one["R"].numpy().reshape(3, 3).astype(np.float64), one["t"].numpy().reshape(3).astype(np.float64)
