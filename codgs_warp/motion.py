"""The CoDGS P-frame motion update (paper sections 3.3-3.6, Algorithm 1) on Warp kernels.

:class:`MotionUpdater` is the front: it picks the update strategy of its configuration
(:mod:`codgs_warp.update_strategies`: :class:`~codgs_warp.update_strategies.PaperUpdate` for ``anchor="previous"``,
:class:`~codgs_warp.update_strategies.AnchoredUpdate` for ``anchor="keyframe"``), adds the photometric stage when
``photo_iterations`` is not 0, and reads back what tests, plots and the viewer inspect. A strategy owns preallocated
device buffers (:mod:`codgs_warp.update_state`) and runs, per P-frame, one launcher of :mod:`codgs_warp.update_stages`
per stage (the ``stage_ms`` keys are the registry's ``UPDATE_STAGES``)::

    depth         (codgs_warp.rendering, depth mode, on cameras.resized(depth_factor)): depth of G(t-1) per camera
    lift          lift (or chain_origins + lift_anchored + vote_gaussians)  MV samples -> correspondences, Eq. 2-4
    voxels        build_voxels      per scale: hash voxel floor(p_d / s), float64 moments, Eq. 6 inputs
    kabsch        fit_voxels        per voxel: R, t (Eq. 7; or the ray-projected fit, UpdateConfig.fit),
                                    rho (closed form), validity (Eq. 8-9), significance test,
                                    eta (second pass over the correspondences)
    update        select_and_apply  per Gaussian: rule FF / FR / IR (Eq. 11), g' = R g + t, q' = q(R) q (Eq. 12)
    photo         refine_photometric, guard_photometric (codgs_warp.photo): the loop closed on the decoded pictures

Beyond the paper (config knobs): the significance test (``UpdateConfig.significance``, on by default; None is the
paper) leaves a valid voxel static unless its fit explains significantly more than "no motion"; the observation
floor ``tau_obs="auto"`` follows the rig (:meth:`MotionUpdater.expected_correspondences`); the ray fit
(``fit="ray"``, the default; "kabsch" is the paper) removes the bias of Eq. 4's constant-depth lift.

Precision: correspondences are float64 world points (the lift back-projects in float64), moments are float64
sums (float64 atomics) relative to each voxel's own centre, and the update is applied relative to the voxel centre,
so a scene 1e4 m from the origin loses nothing beyond the float32 storage of the Gaussian means themselves.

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

import warnings

import numpy as np
import warp as wp

from ._warp import get_device
from .cameras import CameraRig
from .config import UpdateConfig
from .photo import PhotometricRefiner
from .update_stages import accumulate_moments, solve_voxels
from .update_state import (
    Correspondences,
    DeviceRig,
    FrameInput,
    PictureBuffers,
    UpdateStats,
    VoxelBuffers,
    VoxelField,
)
from .update_strategies import (
    VoxelUpdate,
    expected_correspondences,
    keyframe_means,
    refinement_stages,
    stages_read_pictures,
    strategy_for,
)

__all__ = ["MotionUpdater", "UpdateStats", "VoxelField", "kabsch"]

_MAX_CAMERAS = 64


class MotionUpdater:
    """Moves Gaussians in place from the codec motion vectors of one P-frame (Algorithm 1, or the anchored update).

    The front of the update: :attr:`strategy` is the :class:`~codgs_warp.update_strategies.PaperUpdate` or
    :class:`~codgs_warp.update_strategies.AnchoredUpdate` of ``config.anchor`` (which owns the device state), and
    :attr:`stages` the refinement stages the configuration turns on (``update_strategies.REFINEMENT_STAGES``: the
    photometric refinement when ``config.photo_iterations`` is not 0), run after the strategy's step. The front
    uploads the train rig once (:attr:`rig`) and, per frame, builds the one
    :class:`~codgs_warp.update_state.FrameInput` that the strategy and every stage read (:meth:`frame_input`: the
    decoded pictures go to the device once, into :attr:`pictures`).

    Args:
        config: the :class:`~codgs_warp.config.UpdateConfig`.
        cameras: the input rig (at most 64 cameras); MVs come one list entry per camera, rig order.
        device: Warp device (None: CUDA when present, else CPU).
        timing: when True, :attr:`stage_ms` holds device-synchronised stage times of the last step, ms:
            ``depth`` (render), ``lift`` (MV upload + lift), ``voxels`` (hash insert + moments), ``kabsch``
            (fits, validity, eta pass), ``update`` (select + apply). The synchronisations cost a little.
            ``"parts"``: the same, and with ``anchor="keyframe"`` :attr:`lift_parts_ms` splits ``lift`` into
            ``upload`` (MVs to the device), ``chain`` (block vectors painted, origin maps chained), ``samples`` (the
            anchored lift) and ``votes`` (per-Gaussian static votes); a diagnosis of the lift's cost, not a stage of
            its own, whose four synchronisations inside the lift drain the queue (so True leaves them out).
    """

    def __init__(self, config: UpdateConfig, cameras: CameraRig, *, device=None, timing: bool | str = False):
        if len(cameras) > _MAX_CAMERAS:
            raise ValueError(
                f"MotionUpdater: the rig has {len(cameras)} cameras; the camera set of a voxel is a 64-bit mask, so "
                f"at most {_MAX_CAMERAS} are supported"
            )
        if len(cameras) == 0:
            raise ValueError("MotionUpdater: the rig has no cameras")
        self.config = config
        self.cameras = cameras
        self.device = get_device(device)
        if timing not in (False, True, "parts"):
            raise ValueError(f"MotionUpdater: timing must be False, True or 'parts', got {timing!r}")
        self.timing = bool(timing)
        self.rig = DeviceRig(cameras, self.device)
        """The train rig on the device, uploaded once per run: the strategy's lifts and every stage read it."""
        C, H, W = len(cameras), cameras.height, cameras.width
        self.pictures = PictureBuffers(C, H, W, self.device) if stages_read_pictures(config) else None
        """Each frame's decoded train pictures on the device, uploaded once per frame by :meth:`frame_input` (None
        where neither the strategy nor a stage reads pictures)."""
        self.stages = refinement_stages(config, cameras, self.device, rig=self.rig, pictures=self.pictures)
        maps = any(stage.needs_keyframe_maps for stage in self.stages)
        self.strategy: VoxelUpdate = strategy_for(config)(
            config, cameras, self.device, timing=timing, keyframe_maps=maps, rig=self.rig
        )

    def frame_input(self, motions=None, images=None, *, coverage: bool = True, means=None) -> FrameInput:
        """The :class:`~codgs_warp.update_state.FrameInput` of one frame: its blocks ``motions`` (None for a
        keyframe), its decoded train pictures (``images``; None: those the blocks carry, ``motions[c].image``)
        uploaded to :attr:`pictures` once here where something reads them, and the near plane of the update."""
        if images is None and motions is not None:
            images = [getattr(m, "image", None) for m in motions]
        pictures = self.pictures if images is not None else None
        if pictures is not None and motions is not None and len(images) != len(self.cameras):
            pictures = None  # the strategy's check of the blocks says what is wrong
        if pictures is not None and any(im is not None for im in images):
            pictures.upload(images, "MotionUpdater")
        return FrameInput(motions, images, pictures, self.strategy.depth.near, coverage, means)

    def _keyframe_first(self, gaussians) -> None:
        """A first step that comes before any keyframe sets one from its Gaussians (without pictures)."""
        if self.strategy.needs_keyframe():
            self.set_keyframe(gaussians)

    # ------------------------------------------------------------------ keyframe
    def set_keyframe(self, gaussians, images=None) -> None:
        """Measure the scene length scale L (robust extent of the means, :func:`~codgs_warp.config.scene_length_scale`)
        and a reference point (median of the means) from a keyframe, and derive voxel sizes, thresholds, grid origins
        and the observation floor. Reads the means back to the host once. Called by the first :meth:`step`.

        With ``anchor="keyframe"`` ``gaussians`` must be the keyframe :class:`~codgs_warp.gaussians.Gaussians`: its
        depth, alpha and owning Gaussian are rendered once for every input camera (on
        ``cameras.resized(depth_factor)``), its means and quaternions copied, and the origin maps reset to the
        identity (kernels/anchor.py).

        ``images``: the decoded I-frame pictures of the train cameras (one uint8 [H,W,3] RGB array per camera, rig
        order), which the photometric refinement (``photo_iterations`` not 0) takes its reference samples from; without
        them the refinement does not run in this GOP (warned once). The motion-vector refinement (``mv_refine``)
        compares the first P-frame's pictures with them."""
        means = keyframe_means(gaussians)
        self.strategy.set_keyframe(gaussians, means)
        frame = self.frame_input(images=images, means=means)
        self.strategy.set_keyframe_pictures(frame)
        for stage in self.stages:
            stage.start_gop(gaussians, frame, self.strategy)

    # ------------------------------------------------------------------ the update
    def step(self, gaussians, motions) -> UpdateStats:
        """One P-frame, in place: the strategy's step (``anchor="previous"``: render the depth of ``gaussians``,
        G(t-1), for every camera, then :meth:`step_with_depth`; ``anchor="keyframe"``: chain the origin maps and lift
        at the keyframe, no render), then the photometric stage when it is on.

        ``motions``: one object per camera (rig order) with ``dst``, ``src`` float32 [M,2] block centres (pixels)
        and ``size`` int32 [M,2] block (w, h) (e.g. ``codgs_warp.codec.FrameMotion``).
        """
        self._keyframe_first(gaussians)
        frame = self.frame_input(motions)
        stats = self.strategy.step(gaussians, frame)
        for stage in self.stages:
            stats = stage.run(gaussians, frame, stats, self.strategy)
        return stats

    def refine_photometric(self, gaussians, motions):
        """The photometric refinement alone (stage ``photo``, ``photo_iterations`` not 0), from whatever pose
        ``gaussians`` are in, moved in place: what :meth:`step` runs after the codec fit. The loss ladder starts it at
        frame t's truth (how far the photometric objective's minimum lies from the truth) and at t-1's (its reach
        without the codec). ``motions`` as in :meth:`step`, with frame t's decoded train pictures (``image``, uploaded
        once here; no coverage: no codec fit ran). None before a keyframe with pictures; else its
        :class:`~codgs_warp.photo.PhotoStats`."""
        if self.photo_stage is None:
            raise ValueError(
                "MotionUpdater.refine_photometric: the configuration has no refinement (photo_iterations = 0)"
            )
        empty = UpdateStats(0, 0, (), (), (), (), (), (), ())
        frame = self.frame_input(motions, coverage=False)
        return self.photo_stage.run(gaussians, frame, empty, self.strategy).photo

    def step_with_depth(self, gaussians, motions, depth, alpha) -> UpdateStats:
        """The update after the depth rendering: lift -> voxels -> Kabsch -> select/apply, in place.

        Args:
            gaussians: G(t-1), moved in place (means, quats; scales, opacity and colour untouched).
            motions: as in :meth:`step`.
            depth: float32 [C, Hd, Wd] z-depth of G(t-1), metres (0 where nothing is hit); Warp array or numpy.
                Any resolution: full-resolution pixel u is read at depth pixel floor(u * (Wd / W, Hd / H)).
            alpha: float32 [C, Hd, Wd] accumulated opacity, same layout.
        """
        if self.strategy.scales is None:
            self.set_keyframe(gaussians)
        depth = self._as_depth(depth, "depth")
        alpha = self._as_depth(alpha, "alpha")
        if depth.shape != alpha.shape or depth.shape[0] != len(self.cameras):
            raise ValueError(
                f"MotionUpdater: depth {depth.shape} and alpha {alpha.shape} must both be [C={len(self.cameras)}, H, W]"
            )
        frame = FrameInput(motions, None, None, self.strategy.depth.near)  # the lift alone reads no pictures
        return self.strategy.step_with_depth(gaussians, frame, depth, alpha)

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
        where = "MotionUpdater.step_from_correspondences"
        ps = np.asarray(ps, np.float64).reshape(-1, 3)
        pd = np.asarray(pd, np.float64).reshape(-1, 3)
        cam = np.asarray(cameras).reshape(-1)
        if ps.shape != pd.shape or cam.shape[0] != ps.shape[0]:
            raise ValueError(f"{where}: ps {ps.shape}, pd {pd.shape} and cameras {cam.shape} must be [P,3], [P,3], [P]")
        if cam.size and (cam.min() < 0 or cam.max() >= len(self.cameras)):
            raise ValueError(f"{where}: camera indices must lie in [0, {len(self.cameras)})")
        if not (np.isfinite(ps).all() and np.isfinite(pd).all()):
            raise ValueError(f"{where}: ps and pd must be finite")
        if index_by is None:
            index_by = "ps" if self.config.voxel_key == "owner" else self.config.voxel_key
        if index_by not in ("ps", "pd"):
            raise ValueError(f"{where}: index_by must be 'ps' or 'pd', got {index_by!r}")
        if self.strategy.scales is None:
            self.set_keyframe(gaussians)
        st = self.strategy
        st.load_correspondences(ps, pd, cam)
        return st.run_voxels(gaussians, index_by="ps" if index_by == "ps" else None)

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

    # ------------------------------------------------------------------ what a keyframe fixed
    def _scale(self, name: str):
        sc = self.strategy.scales
        return None if sc is None else getattr(sc, name)

    @property
    def length_scale(self) -> float | None:
        """L, metres, of the last keyframe (None before one)."""
        return self._scale("length_scale")

    @property
    def reference(self) -> np.ndarray | None:
        """float64 [3] the last keyframe's median mean, metres (None before one)."""
        return self._scale("reference")

    @property
    def scales_m(self) -> tuple[float, ...] | None:
        """The voxel sizes, metres, descending (None before a keyframe)."""
        return self._scale("scales_m")

    @property
    def tau_mot_m(self) -> float | None:
        """The largest accepted |p_d - p_s|, metres (None before a keyframe)."""
        return self._scale("tau_mot_m")

    @property
    def tau_in_m(self) -> float | None:
        """The inlier radius of the eta test, metres (None before a keyframe)."""
        return self._scale("tau_in_m")

    @property
    def floor(self) -> tuple[float, ...] | None:
        """The observation floor per scale, correspondences (None before a keyframe)."""
        return self._scale("floor")

    @property
    def grid_origins(self) -> np.ndarray:
        """[S,3] float64 origin of each scale's voxel grid, metres: the keyframe's reference point (the median of its
        means) less half the coarsest voxel, for every scale, so the grids move with the scene."""
        if self.strategy.scales is None:
            raise RuntimeError("MotionUpdater.grid_origins: no keyframe yet (call set_keyframe or step)")
        return self.strategy.scales.grid.origin.numpy().reshape(-1, 3).astype(np.float64)

    def expected_correspondences(self, means: np.ndarray, scale_m: float) -> float:
        """Expected correspondences a surface patch of side ``scale_m`` (metres) receives in one frame
        (:func:`codgs_warp.update_strategies.expected_correspondences`, what ``tau_obs="auto"`` scales with)."""
        return expected_correspondences(self.config, self.cameras, means, scale_m)

    def observation_floor(self, means: np.ndarray) -> tuple[float, ...]:
        """tau_obs(s) of "auto" mode per scale: max(tau_min, auto_fraction * E(s)), E from
        :meth:`expected_correspondences` (correspondences). Like Eq. 8 it grows as s^2, but its constant follows
        the rig's intrinsics, camera distances and samples per block instead of being calibrated per dataset."""
        cfg = self.config
        return tuple(
            max(float(cfg.voxels.tau_min), float(cfg.voxels.auto_fraction) * self.expected_correspondences(means, s))
            for s in self.scales_m
        )

    # ------------------------------------------------------------------ depth renders, timings
    @property
    def near(self) -> float:
        """The near plane of the update's depth renders (:meth:`step`, the keyframe maps), metres; read-only, set by
        :meth:`set_near` (``StreamController`` does, from its ``near``)."""
        return self.strategy.depth.near

    def set_near(self, near: float) -> None:
        """Set :attr:`near`, metres (positive, finite; ValueError otherwise)."""
        self.strategy.depth.set_near(near)

    @property
    def depth_rig(self) -> CameraRig:
        """The rig of the update's depth renders (the input rig resized by ``depth_factor``)."""
        return self.strategy.depth.rig

    def depth_rasterizer(self):
        """The :class:`~codgs_warp.rendering.Rasterizer` of the update's depth renders (created on first use)."""
        return self.strategy.depth.get_rasterizer()

    def render_depth(self, gaussians):
        """``RenderBuffers`` (depth, alpha [C, Hd, Wd]) of ``gaussians`` on :attr:`depth_rig`, as a paper step renders
        G(t-1); the buffers are the rasterizer's, overwritten by its next render."""
        return self.strategy.depth.render(gaussians)

    @property
    def stage_ms(self) -> dict[str, float]:
        """The last timed step's stage times, ms (empty without ``timing``)."""
        return self.strategy.stage_ms

    @property
    def lift_parts_ms(self) -> dict[str, float]:
        """The anchored lift's time split into upload, chain, samples and votes, ms (empty otherwise)."""
        return getattr(self.strategy, "lift_parts_ms", {})

    @property
    def keyframe_ms(self) -> float:
        """Milliseconds of the last keyframe's maps (device-synchronised only with ``timing``)."""
        return self.strategy.keyframe_ms

    @property
    def photo(self) -> PhotometricRefiner | None:
        """The :class:`~codgs_warp.photo.PhotometricRefiner` among :attr:`stages` (None when ``photo_iterations`` is
        0); its ``ready`` says whether a keyframe with pictures started it."""
        return self.photo_stage

    @property
    def photo_stage(self) -> PhotometricRefiner | None:
        """The photometric refinement stage (:class:`~codgs_warp.photo.PhotometricRefiner`) among :attr:`stages`
        (None when it is off)."""
        return next((s for s in self.stages if isinstance(s, PhotometricRefiner)), None)

    # ------------------------------------------------------------------ inspection (host reads)
    def _require_run(self, what):
        if not self.strategy.has_run:
            raise RuntimeError(f"MotionUpdater.{what}: no step has run yet")

    def voxel_field(self, scale_index: int) -> VoxelField:
        """The voxel field of scale ``scale_index`` (0 = coarsest) of the last step (numpy copies)."""
        self._require_run("voxel_field")
        S = self.strategy.scales.num_scales
        if not 0 <= scale_index < S:
            raise IndexError(f"MotionUpdater.voxel_field: scale index {scale_index} out of range [0, {S})")
        s = scale_index
        v = self.strategy.samples.voxels
        n = self.strategy.occupied(s)
        c = v.center.numpy()[s, :n].astype(np.float64)
        R = v.R.numpy()[s, :n].reshape(n, 3, 3)
        t_rel = v.t.numpy()[s, :n].reshape(n, 3)
        t = c + t_rel - np.einsum("nij,nj->ni", R, c)
        count = v.count.numpy()[s, :n].astype(np.int32)
        valid = v.valid.numpy()[s, :n]
        return VoxelField(
            scale=float(self.scales_m[s]),
            centers=c,
            R=R,
            t=t,
            rho=v.rho.numpy()[s, :n].astype(np.float64),
            eta=v.inliers.numpy()[s, :n] / np.maximum(count, 1),
            count=count,
            n_cams=v.ncams.numpy()[s, :n].astype(np.int32),
            camera_mask=v.mask.numpy()[s, :n].astype(np.int64),
            valid=valid != 0,
            moving=valid == 2,
        )

    def correspondences(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept correspondences of the last step: (p_s [P,3], p_d [P,3] float64 metres world, camera [P] int32),
        in slot order (camera, block, sample)."""
        self._require_run("correspondences")
        n = self.strategy.num_samples
        sb = self.strategy.samples
        valid = sb.valid.numpy()[:n] != 0
        ps = sb.ps.numpy()[:n].reshape(n, 3)[valid]
        pd = sb.pd.numpy()[:n].reshape(n, 3)[valid]
        cam = sb.cam.numpy()[:n][valid].astype(np.int32)
        return ps, pd, cam

    def selected_scale(self) -> np.ndarray:
        """int32 [N]: the scale index each Gaussian took in the last step, -1 where none was valid."""
        self._require_run("selected_scale")
        return self.strategy.gauss.selected.numpy().astype(np.int32)

    def gaussian_states(self) -> np.ndarray | None:
        """int32 [N]: each Gaussian's vote state of the last anchored step (0 unseen, 1 still, 2 moving, 3 home;
        kernels/attribution.py), or None where no per-Gaussian votes were taken (``static_vote_by="voxel"``, the
        paper's update, no step yet)."""
        gb = self.strategy.gauss
        return gb.hold.numpy().astype(np.int32) if gb.votes and gb.vote_count is not None else None

    def origin_maps(self) -> np.ndarray:
        """float32 [C,H,W,2]: the keyframe pixel of every pixel's content after the last step (NaN where unknown);
        anchored update only (a host read)."""
        key = self.strategy.key
        if key is None or key.depth is None:
            raise RuntimeError(
                "MotionUpdater.origin_maps: no keyframe maps (anchor='keyframe' and a keyframe are needed)"
            )
        o = key.origin.numpy().reshape(*key.origin.shape, 2).copy()
        o[o[..., 0] < -0.5e9] = np.nan
        return o

    def solve_voxels_again(self, *, svd: str) -> None:
        """Re-run the per-voxel solve on the last step's moments with ``svd`` "float32" or "float64" (the voxel
        fields then hold that solve): a diagnosis that compares the two solves on the same voxels
        (benchmarks/motion.py)."""
        self._require_run("solve_voxels_again")
        self.strategy.solve_again(svd=svd)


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
            "moments and their SVD overflow); express the points in larger units or relative to a nearby origin"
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


def _fixed_unit(a: np.ndarray, b: np.ndarray) -> float:
    """The unit of the one voxel's fixed-point sums: the points' extent (a power of two, so it scales them exactly)."""
    m = max(float(np.abs(a).max(initial=0.0)), float(np.abs(b).max(initial=0.0)))
    return float(2.0 ** np.ceil(np.log2(m))) if m > 0 and np.isfinite(m) else 1.0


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
    one = VoxelBuffers(d, ray=True, refine=False)
    unit = wp.array([_fixed_unit(a, b)], dtype=wp.float64, device=d)
    one.allocate(1, 1)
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
        unit=unit,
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
        unit=unit,
        device=d,
    )
    return one.R.numpy().reshape(3, 3).astype(np.float64), one.t.numpy().reshape(3).astype(np.float64)
