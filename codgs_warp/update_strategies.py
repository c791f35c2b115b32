"""The update strategies: one class per algorithm of the P-frame update, each with its declared device state
(:mod:`codgs_warp.update_state`) and a ``step(gaussians, frame) -> UpdateStats`` (``frame`` the front's
:class:`~codgs_warp.update_state.FrameInput`) that runs the stage launchers of
:mod:`codgs_warp.update_stages` in order.

    PaperUpdate      the paper's update (Algorithm 1, ``anchor="previous"``): depth of G(t-1) rendered, the MV
                     samples lifted at it, voxels -> fit -> select / apply
    AnchoredUpdate   the keyframe-anchored update (``anchor="keyframe"``): the origin maps chained from the keyframe,
                     the samples lifted at the keyframe's depth, per-Gaussian votes, voxels -> fit -> select / apply
                     (with the "own" rule's scores and the per-Gaussian corrections)

Both strategies share :class:`VoxelUpdate`: what a keyframe fixes (scales, floor, grids), the motion-vector upload,
the voxel stages and the statistics. Each reads only its own fields of the configuration, listed in
:data:`PaperUpdate.FIELDS` / :data:`AnchoredUpdate.FIELDS` (besides the shared :data:`VoxelUpdate.FIELDS`);
:class:`~codgs_warp.motion.MotionUpdater` is the front that picks one.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import fields as dataclass_fields

import numpy as np
import warp as wp

from .cameras import CameraRig
from .config import AnchoredConfig, UpdateConfig, flat_names, scene_length_scale
from .kernels import anchor as k_anchor
from .photo import PhotometricRefiner
from .rendering import DEFAULT_NEAR, Rasterizer, check_near
from .stages import UPDATE_STAGES, StageTimer
from .track import PhotoTracker
from .update_stages import (
    build_voxels,
    chain_origins,
    correct_gaussians,
    fit_voxels,
    lift,
    lift_anchored,
    score_gaussians,
    select_and_apply,
    solve_voxels,
    vote_gaussians,
)
from .update_state import (
    BlockBuffers,
    DecodedLuminance,
    DeviceRig,
    FrameInput,
    GaussianBuffers,
    KeyframeMaps,
    KeyframeScales,
    RigArrays,
    SampleBuffers,
    StepCounters,
    UpdateStats,
)

__all__ = [
    "DepthRenders",
    "keyframe_means",
    "VoxelUpdate",
    "PaperUpdate",
    "AnchoredUpdate",
    "REFINEMENT_STAGES",
    "refinement_stages",
    "stages_read_pictures",
    "strategy_for",
]

DEPTH, LIFT, VOXELS, FIT, UPDATE, PHOTO = UPDATE_STAGES
"""The ``stage_ms`` keys, from the stage registry (:mod:`codgs_warp.stages`), in pipeline order."""

COUNTER_BASE = 1
"""Where the per-scale counters start in ``StepCounters.counters`` ([0] counts the kept correspondences)."""


class DepthRenders:
    """The update's own depth renders: the rig resized by ``depth_factor``, its camera arrays uploaded once (the rig
    is fixed: a per-frame upload from pageable memory would also wait for the device's earlier work) and a
    :class:`~codgs_warp.rendering.Rasterizer` created on first use at :attr:`near` (metres)."""

    def __init__(self, cameras: CameraRig, depth_factor: float, device):
        self.device = device
        self.rig = cameras.resized(depth_factor) if depth_factor != 1.0 else cameras
        self.arrays = self.rig.warp_arrays(device)
        self.rasterizer = None
        self.near_m: float | None = None  # set_near's; None: the Rasterizer's default

    @property
    def near(self) -> float:
        """The near plane of the renders, metres (``rendering.DEFAULT_NEAR`` until :meth:`set_near`)."""
        if self.near_m is None:
            return DEFAULT_NEAR
        return self.near_m

    def set_near(self, near: float) -> None:
        """Set :attr:`near`, metres (positive, finite; ValueError otherwise)."""
        self.near_m = check_near(near, "MotionUpdater")
        if self.rasterizer is not None:
            self.rasterizer.near = self.near_m

    def get_rasterizer(self):
        """The rasterizer of the renders (created on first use)."""
        if self.rasterizer is None:
            self.rasterizer = Rasterizer(self.device, near=self.near)
        return self.rasterizer

    def render(self, gaussians, mode: str = "depth"):
        """``RenderBuffers`` of ``gaussians`` on the depth rig (``mode`` "depth" or "depth+id")."""
        return self.get_rasterizer().render(gaussians, self.rig, mode=mode, camera_arrays=self.arrays)


def expected_correspondences(config: UpdateConfig, cameras: CameraRig, means: np.ndarray, scale_m: float) -> float:
    """Expected correspondences that a surface patch of side ``scale_m`` (metres) receives in one frame.

    E(s) = 1/4 * sum_c (fx_c fy_c s^2 / z_c^2) * rho_samples, where z_c is the median z-depth (metres) of the keyframe
    means that camera c sees (in front of it and inside its image), fx fy s^2 / z^2 the patch's image area in pixels
    when it faces the camera, rho_samples = samples_per_block / nominal_block_px the MV samples per pixel (1 for
    "all"), and 1/4 the mean over patch orientations of the facing fraction (1/2) times the mean foreshortening
    cos(theta) of a facing patch (1/2). Cameras that see no means contribute 0.
    """
    cfg = config
    dens = (
        1.0
        if cfg.lift.samples_per_block == "all"
        else float(cfg.lift.samples_per_block) / float(cfg.voxels.nominal_block_px)
    )
    m = np.asarray(means, np.float64).reshape(-1, 3)
    if m.shape[0] > 100_000:
        m = m[:: int(math.ceil(m.shape[0] / 100_000))]
    total = 0.0
    for c in range(len(cameras)):
        V = cameras.viewmats[c]
        X = m @ V[:3, :3].T + V[:3, 3]
        z = X[:, 2]
        front = z > 1e-6
        if not front.any():
            continue
        K = cameras.Ks[c]
        uv = (X[front] @ K.T)[:, :2] / z[front, None]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cameras.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cameras.height)
        if not inside.any():
            continue
        zc = float(np.median(z[front][inside]))
        total += K[0, 0] * K[1, 1] * scale_m * scale_m / (zc * zc) * dens
    return 0.25 * total


def keyframe_means(gaussians) -> np.ndarray:
    """float64 [N,3] means of a :class:`~codgs_warp.gaussians.Gaussians` or of an array of points (a host read)."""
    if hasattr(gaussians, "means"):
        return gaussians.means.numpy().reshape(-1, 3).astype(np.float64)
    return np.asarray(gaussians, np.float64).reshape(-1, 3)


class VoxelUpdate:
    """What both strategies share: the rig on the device, what a keyframe fixes (:class:`KeyframeScales`), the
    buffers of blocks, samples, voxels and Gaussians, the voxel stages (voxels -> fit -> select / apply) and the
    statistics. A strategy adds its lift (:meth:`step`).

    State (declared in :mod:`codgs_warp.update_state`): ``scales`` (None before a keyframe), ``counters``,
    ``blocks``, ``samples`` (with ``samples.voxels``), ``gauss``, ``key`` (the keyframe maps, None where neither the
    anchored lift nor the photometric stage needs them). ``stage_ms`` holds the last timed step's stage times.
    """

    FIELDS = flat_names("lift", "voxels", "rigid", "select")
    """The flat knobs both strategies read: those of the groups lift (``anchor`` picks the strategy), voxels, rigid
    and select (the ``photo_*`` / ``track_*`` knobs are the stages')."""

    anchored = False
    """Whether the lift is anchored at the keyframe (``anchor="keyframe"``)."""

    def __init__(
        self,
        config: UpdateConfig,
        cameras: CameraRig,
        device,
        *,
        timing: bool | str,
        keyframe_maps: bool,
        rig: DeviceRig | None = None,
    ):
        self.config, self.cameras, self.device, self.timing = config, cameras, device, bool(timing)
        self.time_parts = timing == "parts"
        """Whether a strategy also times the parts of its lift (``timing="parts"``; its syncs fall inside the lift)."""
        d = device
        self.device_rig = rig if rig is not None else DeviceRig(cameras, d)
        """The train rig on the device (the front's, uploaded once per run; None: uploaded here)."""
        self.rig: RigArrays = self.device_rig.lift
        self.rig_arg = self.rig.arg_value()
        self.depth = DepthRenders(cameras, config.lift.depth_factor, d)
        self.scales: KeyframeScales | None = None
        self.counters = StepCounters(d)
        self.blocks = BlockBuffers(d, self.counters.num_blocks)
        self.samples = SampleBuffers(
            d,
            anchored=config.lift.anchor == "keyframe",
            max_voxels=config.voxels.max_voxels,
            max_probes=config.voxels.max_probes,
            ray=config.rigid.fit == "ray",
            refine=bool(config.rigid.refine_passes),
        )
        gaussian_votes = config.select.static_vote is not None and config.anchored.static_vote_by == "gaussian"
        self.gauss = GaussianBuffers(
            d,
            votes=gaussian_votes,
            scores=config.select.rule == "own",
            corrections=config.anchored.gaussian_prior is not None,
        )
        self.key = (
            KeyframeMaps(d, smoothing=bool(config.anchored.mv_smoothing), refine=bool(config.anchored.mv_refine))
            if keyframe_maps
            else None
        )
        self.num_samples = 0
        self.has_run = False
        self.stage_ms: dict[str, float] = {}
        self.keyframe_ms = 0.0
        self.pictures: DecodedLuminance | None = None
        """The luminance of the decoded train pictures of frames t and t-1 (a strategy that reads them; None: none)."""

    # ------------------------------------------------------------------ keyframe
    @staticmethod
    def reads_pictures(config: UpdateConfig) -> bool:
        """Whether this strategy reads the decoded train pictures under ``config`` (the paper's update does not)."""
        return False

    def set_keyframe_pictures(self, frame: FrameInput) -> None:
        """The keyframe ``frame``'s decoded train pictures, for a strategy that reads pictures (this one does not)."""

    def needs_keyframe(self) -> bool:
        """Whether no keyframe has been set yet (the front then sets one from the Gaussians of the first step)."""
        return self.scales is None

    def require_keyframe(self) -> None:
        """RuntimeError where :meth:`needs_keyframe` (a step needs what the keyframe fixes)."""
        if self.needs_keyframe():
            raise RuntimeError("MotionUpdater: no keyframe yet (call set_keyframe before the first step)")

    def set_keyframe(self, gaussians, means: np.ndarray) -> None:
        """What keyframe ``gaussians`` (its means ``means`` float64 [N,3] read back once) fixes: L, the reference
        point, voxel sizes, thresholds, grid origins and floor; the keyframe maps where this update keeps them."""
        cfg = self.config
        L = scene_length_scale(means)
        reference = np.median(means, axis=0) if means.shape[0] else np.zeros(3)
        scales_m = cfg.scales_metres(L)
        floor = (
            tuple(
                max(
                    float(cfg.voxels.tau_min),
                    float(cfg.voxels.auto_fraction) * expected_correspondences(cfg, self.cameras, means, s),
                )
                for s in scales_m
            )
            if cfg.voxels.tau_obs == "auto"
            else cfg.fixed_floor(scales_m)
        )
        S_before = None if self.scales is None else self.scales.num_scales
        self.scales = KeyframeScales(
            length_scale=L,
            reference=reference,
            scales_m=scales_m,
            tau_mot_m=cfg.tau_mot_metres(L),
            tau_in_m=cfg.tau_in_metres(L),
            floor=floor,
            device=self.device,
        )
        if self.scales.num_scales != S_before:
            self.samples.invalidate()  # the per-scale buffers are reallocated by the next frame
            self.counters.allocate(self.scales.num_scales)
        if self.key is not None:
            if not hasattr(gaussians, "means"):
                raise ValueError(
                    "MotionUpdater.set_keyframe: anchor='keyframe' and the photometric refinement need the keyframe "
                    "Gaussians (their depth is rendered), not only means"
                )
            self.set_keyframe_maps(gaussians)

    def set_keyframe_maps(self, gaussians) -> None:
        """Keyframe depth / alpha / owning Gaussian per input camera (kernels/anchor.py), the keyframe pose of every
        Gaussian, and the origin maps O_0(u) = u; the per-Gaussian moving-frame runs start again."""
        d, key = self.device, self.key
        t0 = time.perf_counter()
        buf = self.depth.render(gaussians, mode="depth+id")
        C, W, H = len(self.cameras), int(self.cameras.width), int(self.cameras.height)
        if not key.matches(buf.depth.shape, gaussians.count):
            key.allocate(C, H, W, buf, gaussians.count)
        wp.copy(key.depth, buf.depth)
        wp.copy(key.alpha, buf.alpha)
        wp.copy(key.id, buf.gaussian_id)
        if gaussians.count:
            wp.copy(key.means, gaussians.means)
            wp.copy(key.quats, gaussians.quats)
        wp.launch(k_anchor.reset_origin_map, dim=(C, H, W), inputs=[], outputs=[key.origin], device=d)
        self.gauss.reset_keyframe()
        if self.timing:
            wp.synchronize_device(d)
        self.keyframe_ms = (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ frame input
    def begin_frame(self, motions) -> None:
        """This frame's MVs to the device (written per camera into the blocks' host staging, one copy:
        :meth:`~codgs_warp.update_state.BlockBuffers.write`), the counters zeroed and the voxel hash emptied."""
        cfg = self.config
        B, total = self.blocks.write(motions, len(self.cameras), cfg.samples_per_axis)
        self.ensure_capacity(B, total)
        self.num_samples = total
        spa = cfg.samples_per_axis
        spb = float(total) / B if (spa == 0 and B) else float(max(spa * spa, 1))
        self.counters.upload(B, total, max(spb, 1.0))
        self.clear()

    def clear(self) -> None:
        """Counters zeroed, voxel hash emptied: the state before the voxel stages of a step."""
        self.counters.counters.zero_()
        self.samples.table_keys.fill_(-1)

    def ensure_capacity(self, blocks: int, samples: int) -> None:
        """Grow the block and sample buffers (and the voxels with them) to this frame's sizes."""
        self.blocks.grow(blocks)
        self.samples.grow(samples, self.scales.num_scales, self.counters.num_samples)

    def load_correspondences(self, ps: np.ndarray, pd: np.ndarray, cam: np.ndarray) -> None:
        """Given correspondences (float64 [P,3] metres, int [P] cameras) written where the lift writes its own, all
        kept, none static."""
        n = ps.shape[0]
        self.ensure_capacity(1, n)
        self.num_samples = n
        sb = self.samples
        P = sb.capacity
        self.counters.num_samples.assign(np.array([n], np.int32))
        sb.ps.assign(np.pad(ps, ((0, P - n), (0, 0))))
        sb.pd.assign(np.pad(pd, ((0, P - n), (0, 0))))
        sb.cam.assign(np.pad(cam.astype(np.int32), (0, P - n)))
        sb.valid.assign(np.pad(np.ones(n, np.int32), (0, P - n)))
        sb.static.zero_()

    # ------------------------------------------------------------------ the paper's lift (both strategies can run it)
    def step_with_depth(self, gaussians, frame: FrameInput, depth, alpha) -> UpdateStats:
        """The paper's lift of ``frame``'s blocks on a given depth of G(t-1) (float32 [C, Hd, Wd] Warp arrays on the
        device), then voxels -> fit -> select / apply, in place."""
        cfg = self.config
        self.require_keyframe()
        timer = StageTimer(self.device, self.timing)
        self.begin_frame(frame.motions)
        lift(
            self.blocks.arg,
            cfg.samples_per_axis,
            self.rig_arg,
            depth,
            alpha,
            image_size=self.image_size,
            alpha_threshold=cfg.lift.alpha_threshold,
            tau_mot=self.scales.tau_mot_m,
            corr=self.samples.corr_arg,
            counters=self.counters.counters,
            device=self.device,
        )
        timer.mark(LIFT)
        return self.run_voxels(gaussians, timer, index_by=cfg.voxel_key)

    @property
    def image_size(self) -> tuple:
        """(W, H) of the rig's full-resolution images, pixels: what the lifts scale depth-map pixels by."""
        return self.cameras.width, self.cameras.height

    # ------------------------------------------------------------------ voxels -> fit -> select / apply
    def run_voxels(self, gaussians, timer: StageTimer | None = None, index_by: str | None = None) -> UpdateStats:
        """voxels -> fit -> select / apply on the correspondence buffers as the lift left them.

        ``timer``: the step's :class:`~codgs_warp.stages.StageTimer` (None: a direct call, which clears the counters
        and the voxel hash itself and leaves :attr:`stage_ms` as it was); ``index_by``: the points that pick the
        voxels, "pd", "ps" or "owner" (:meth:`~codgs_warp.update_state.SampleBuffers.points`; None: p_d).
        """
        cfg, d, sb = self.config, self.device, self.samples
        counters = self.counters.counters
        if timer is None:
            timer = StageTimer(d, False)
            self.clear()
        build_voxels(
            sb.points(index_by or "pd"),
            sb.corr,
            self.scales.grid,
            sb.table,
            sb.slot,
            sb.vid,
            sb.voxels,
            cam_c=self.rig.cam_c,
            use_ray=1 if cfg.rigid.fit == "ray" else 0,
            ray_eps=cfg.rigid.ray_epsilon,
            counters=counters,
            base=COUNTER_BASE,
            device=d,
        )
        timer.mark(VOXELS)
        self.fit()
        timer.mark(FIT)
        self.select_and_apply(gaussians, index_by)
        timer.mark(UPDATE)
        self.has_run = True
        stats = self.read_stats()
        if any(stats.failed_inserts):
            warnings.warn(
                f"MotionUpdater: {stats.failed_inserts} correspondences per scale could not be inserted into the voxel "
                f"hash (probe limit {cfg.voxels.max_probes}, voxel capacity {sb.voxels.capacity}, or keys beyond "
                "+-2^20 cells); raise UpdateConfig.max_voxels",
                RuntimeWarning,
                stacklevel=2,
            )
        if self.timing and timer.ms:
            self.stage_ms = timer.ms
        return stats

    def fit(self) -> None:
        """Stage ``kabsch``: :func:`~codgs_warp.update_stages.fit_voxels` on this frame's voxels with the
        configuration's fit knobs, the keyframe's floor and inlier radius and this frame's sample scale."""
        cfg, d, sb = self.config, self.device, self.samples
        counters = self.counters.counters
        fit_voxels(
            sb.corr,
            sb.vid,
            sb.voxels,
            floor=self.scales.floor_array,
            frame_params=self.counters.params,
            cam_c=self.rig.cam_c,
            tau_in=self.scales.tau_in_m,
            consensus=cfg.voxels.consensus,
            significance=cfg.rigid.significance,
            use_f32=cfg.rigid.svd == "float32",
            use_ray=cfg.rigid.fit == "ray",
            static_vote=cfg.select.static_vote or 0.0,
            refine_passes=cfg.rigid.refine_passes,
            robust_k=cfg.rigid.robust_k,
            ray_eps=cfg.rigid.ray_epsilon,
            counters=counters,
            base=COUNTER_BASE,
            unit=self.scales.grid.size,
            device=d,
        )

    def select_and_apply(self, gaussians, index_by: str | None) -> None:
        """Stage ``update``: :func:`~codgs_warp.update_stages.select_and_apply` with this frame's per-Gaussian votes,
        scores and keyframe pose (``index_by``: the points that picked the voxels, as :meth:`run_voxels`, which a
        strategy's own corrections may look at)."""
        cfg, d, sb, gb = self.config, self.device, self.samples, self.gauss
        N = gaussians.count
        gb.grow(N, self.scales.num_scales)
        if not N:
            return
        hold = gb.hold_state(N)
        if cfg.select.rule == "own":
            scores = score_gaussians(
                sb.corr,
                sb.gid,
                sb.vid,
                sb.voxels,
                gb,
                cam_c=self.rig.cam_c,
                ray_eps=cfg.rigid.ray_epsilon,
                unit=self.scales.tau_mot_m,
                device=d,
            )
        else:
            scores = gb.no_score
        key_pose = (self.key.means, self.key.quats) if self.key_matches(N) else gb.no_pose
        select_and_apply(
            gaussians,
            self.scales.grid_arg,
            sb.table,
            sb.voxels.fit,
            rule=cfg.select.rule,
            hold=hold,
            scores=scores,
            key_pose=key_pose,
            selected=gb.selected,
            moved=gb.moved,
            counters=self.counters.counters,
            base=COUNTER_BASE,
            device=d,
        )

    def key_matches(self, count: int) -> bool:
        """Whether keyframe maps are held for ``count`` Gaussians (their keyframe pose is then the "home" pose)."""
        return self.key is not None and self.key.depth is not None and self.key.means.shape[0] == count

    def solve_again(self, *, svd: str) -> None:
        """The per-voxel solve alone (:func:`~codgs_warp.update_stages.solve_voxels`) once more on the last step's
        moments, with ``svd`` "float32" or "float64" (a diagnosis: the two solves compared on the same voxels)."""
        cfg = self.config
        solve_voxels(
            self.samples.voxels,
            self.counters.counters,
            COUNTER_BASE,
            self.scales.floor_array,
            self.counters.params,
            consensus=cfg.voxels.consensus,
            significance=cfg.rigid.significance,
            use_f32=svd == "float32",
            use_ray=cfg.rigid.fit == "ray",
            static_vote=cfg.select.static_vote or 0.0,
            unit=self.scales.grid.size,
            device=self.device,
        )

    def read_stats(self) -> UpdateStats:
        """The :class:`~codgs_warp.motion.UpdateStats` of the step just run: one read of the counters (4 (1 + 5 S)
        bytes)."""
        cnt = self.counters.counters.numpy()
        V = self.samples.voxels.capacity
        per = cnt[1:].reshape(self.scales.num_scales, 5)
        return UpdateStats(
            samples=self.num_samples,
            correspondences=int(cnt[0]),
            occupied_voxels=tuple(int(min(x, V)) for x in per[:, 0]),
            valid_voxels=tuple(int(x) for x in per[:, 1]),
            moving_voxels=tuple(int(x) for x in per[:, 4]),
            moved_gaussians=tuple(int(x) for x in per[:, 2]),
            failed_inserts=tuple(int(x) for x in per[:, 3]),
            scales_m=tuple(self.scales.scales_m),
            floor=tuple(float(f) for f in self.scales.floor),
        )

    def occupied(self, scale_index: int) -> int:
        """Voxels of scale ``scale_index`` that the last step filled (a host read of one counter)."""
        return min(int(self.counters.counters.numpy()[COUNTER_BASE + 5 * scale_index]), self.samples.voxels.capacity)


class PaperUpdate(VoxelUpdate):
    """The paper's update (Algorithm 1, ``anchor="previous"``): per P-frame the depth of G(t-1) rendered for every
    input camera, the MV samples lifted at it (Eq. 2-4), then the shared voxel stages (voxels keyed by p_d)."""

    FIELDS = ()
    """The configuration fields only this strategy reads (besides :data:`VoxelUpdate.FIELDS`): none, the paper's
    presets choose among the shared ones (Kabsch, the fixed floor, voxels keyed by p_d, no significance test)."""

    def __init__(
        self,
        config: UpdateConfig,
        cameras: CameraRig,
        device,
        *,
        timing: bool | str,
        keyframe_maps: bool = False,
        rig=None,
    ):
        super().__init__(config, cameras, device, timing=timing, keyframe_maps=keyframe_maps, rig=rig)

    def step(self, gaussians, frame: FrameInput) -> UpdateStats:
        """One P-frame: the depth of ``gaussians`` (G(t-1)) rendered, then :meth:`step_with_depth`; moves
        ``gaussians`` in place."""
        self.require_keyframe()
        timer = StageTimer(self.device, self.timing)
        buf = self.depth.render(gaussians)
        timer.mark(DEPTH)
        stats = self.step_with_depth(gaussians, frame, buf.depth, buf.alpha)
        if self.timing:
            self.stage_ms[DEPTH] = timer.ms[DEPTH]
        return stats


class AnchoredUpdate(VoxelUpdate):
    """The keyframe-anchored update (``anchor="keyframe"``, kernels/anchor.py): the blocks' vectors painted and the
    origin maps chained from the keyframe, each sample lifted at the keyframe's depth and carried by its owning
    Gaussian to the current state, per-Gaussian votes, then the shared voxel stages (voxels keyed by the owner or
    p_s, where the model is) with the "own" rule's scores and the per-Gaussian corrections. No depth is rendered per
    P-frame. ``lift_parts_ms`` splits the lift's time into upload, chain, samples and votes (``timing="parts"``)."""

    FIELDS = tuple(f.name for f in dataclass_fields(AnchoredConfig))
    """The configuration fields only this strategy reads (besides :data:`VoxelUpdate.FIELDS`): those of its own
    frozen :class:`~codgs_warp.config.AnchoredConfig`, :attr:`own`."""

    anchored = True

    def __init__(
        self,
        config: UpdateConfig,
        cameras: CameraRig,
        device,
        *,
        timing: bool | str,
        keyframe_maps: bool = True,
        rig=None,
    ):
        super().__init__(config, cameras, device, timing=timing, keyframe_maps=True, rig=rig)  # the lift reads the maps
        self.own = AnchoredConfig.of(config)
        self.lift_parts_ms: dict[str, float] = {}
        self.pictures = DecodedLuminance(device) if self.own.mv_refine else None
        self._warned_pictures = False

    @staticmethod
    def reads_pictures(config: UpdateConfig) -> bool:
        """Whether the motion-vector refinement is on (``mv_refine`` != 0): it reads frames t and t-1's pictures."""
        return config.anchored.mv_refine != 0

    def set_keyframe_pictures(self, frame: FrameInput) -> None:
        """The keyframe ``frame``'s decoded train pictures (on the device, or none) become frame t-1 of the first
        P-frame's vector refinement; without them that frame is not refined."""
        if self.pictures is None:
            return
        if not frame.has_pictures:
            self.pictures.restart()
            return
        self.pictures.load(frame.pictures)
        self.pictures.advance()

    def needs_keyframe(self) -> bool:
        """Whether no keyframe (or no keyframe maps) has been set yet: the anchored lift reads the maps."""
        return self.key.depth is None or self.scales is None

    def _frame_pictures(self, frame: FrameInput):
        """Frame t's pictures loaded for the vector refinement: the ``DecodedLuminance`` when frames t and t-1 both
        have some (None otherwise; warned once when a frame comes without any)."""
        if self.pictures is None:
            return None
        if not frame.has_pictures and not self._warned_pictures:
            warnings.warn(
                "MotionUpdater: mv_refine is on but a P-frame came without decoded pictures, so its vectors are not "
                "refined (on the command line: a preset without the re-choice, --preset light; from Python: open the "
                "reader with images, MultiViewReader(with_images=True), or UpdateConfig.with_(mv_refine=0))",
                RuntimeWarning,
                stacklevel=4,
            )
            self._warned_pictures = True
        self.pictures.load(frame.pictures, frame.has_pictures)
        return self.pictures if self.pictures.ready else None

    def step(self, gaussians, frame: FrameInput) -> UpdateStats:
        """One P-frame of the anchored update (``frame``'s blocks and pictures), in place (the keyframe must have been
        set for these Gaussians)."""
        self.require_keyframe()
        cfg, d, key, sb = self.config, self.device, self.key, self.samples
        if key.means.shape[0] != gaussians.count:
            raise ValueError(
                f"MotionUpdater: the Gaussians have {gaussians.count} entries, the keyframe had {key.means.shape[0]}; "
                "call set_keyframe on a new keyframe"
            )
        timer, parts = StageTimer(d, self.timing), StageTimer(d, self.time_parts)
        self.begin_frame(frame.motions)
        parts.mark("upload")
        chain_origins(
            self.blocks.motions,
            self.counters.num_blocks,
            key,
            mv_smoothing=self.own.mv_smoothing,
            device=d,
            pictures=self._frame_pictures(frame),
            refine=(self.own.mv_refine, self.own.mv_refine_window),
        )
        if self.pictures is not None:
            self.pictures.advance()
        parts.mark("chain")
        lift_anchored(
            self.blocks.arg,
            cfg.samples_per_axis,
            key.arg,
            self.rig_arg,
            gaussians,
            alpha_threshold=cfg.lift.alpha_threshold,
            tau_mot=self.scales.tau_mot_m,
            corr=sb.corr_arg,
            links=sb.links_arg,
            counters=self.counters.counters,
            device=d,
        )
        parts.mark("samples")
        if self.gauss.votes:
            self.gauss.grow(gaussians.count, self.scales.num_scales)
            vote_gaussians(
                sb.corr,
                sb.gid,
                sb.home,
                self.gauss,
                static_vote=cfg.select.static_vote,
                moving_frames=self.own.moving_frames,
                count=gaussians.count,
                device=d,
            )
            self.gauss.vote_count = gaussians.count
        parts.mark("votes")
        if self.time_parts:
            self.lift_parts_ms = parts.ms
        timer.mark(LIFT)
        timer.ms[DEPTH] = 0.0
        return self.run_voxels(gaussians, timer, index_by=cfg.voxel_key)

    def select_and_apply(self, gaussians, index_by: str | None) -> None:
        """Stage ``update``: the shared selection and rigid update, then each moved Gaussian corrected towards its own
        observations (``gaussian_prior``; voxels keyed by the owner, kernels/attribution.py)."""
        super().select_and_apply(gaussians, index_by)
        if not gaussians.count:
            return
        cfg, d, sb, gb = self.config, self.device, self.samples, self.gauss
        if self.own.gaussian_prior is not None and index_by == "owner":
            correct_gaussians(
                sb.corr,
                sb.gid,
                sb.pk,
                self.key,
                gaussians,
                gb,
                cam_c=self.rig.cam_c,
                ray_eps=cfg.rigid.ray_epsilon,
                prior=self.own.gaussian_prior,
                tau_mot=self.scales.tau_mot_m,
                device=d,
            )


def strategy_for(config: UpdateConfig) -> type[VoxelUpdate]:
    """The strategy class of ``config``: :class:`AnchoredUpdate` for ``anchor="keyframe"``, else
    :class:`PaperUpdate`."""
    return AnchoredUpdate if config.lift.anchor == "keyframe" else PaperUpdate


REFINEMENT_STAGES: tuple[type, ...] = (PhotometricRefiner, PhotoTracker)
"""The stages any strategy runs after its fit, in this order. Each class has ``FIELDS``, ``needs_keyframe_maps``,
``reads_pictures``, ``enabled(config)``, a constructor ``(config, cameras, device, *, rig, pictures)`` and per
instance ``start_gop(gaussians, frame, strategy)`` and ``run(gaussians, frame, stats, strategy) -> stats`` (``frame``
the front's :class:`~codgs_warp.update_state.FrameInput`); a new refinement is a class here (docs/EXTENDING.md)."""


def refinement_stages(config: UpdateConfig, cameras: CameraRig, device, *, rig=None, pictures=None) -> list:
    """The refinement stages ``config`` turns on (:data:`REFINEMENT_STAGES`), constructed in order, on the front's
    rig and picture buffers (``rig``, ``pictures``; None: each its own)."""
    return [
        cls(config, cameras, device, rig=rig, pictures=pictures) for cls in REFINEMENT_STAGES if cls.enabled(config)
    ]


def stages_read_pictures(config: UpdateConfig) -> bool:
    """Whether a refinement stage that ``config`` turns on, or its strategy (the anchored update's vector refinement),
    reads the decoded train pictures (the stream then decodes them, and hands a keyframe's to
    ``MotionUpdater.set_keyframe``)."""
    stages = any(cls.reads_pictures and cls.enabled(config) for cls in REFINEMENT_STAGES)
    return stages or strategy_for(config).reads_pictures(config)
