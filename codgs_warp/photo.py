"""The photometric refinement stage: the motion update's loop closed on the decoded train pictures.

:class:`PhotometricRefiner` is the stage (``update_strategies.REFINEMENT_STAGES``: any update strategy runs it after
its own fit; :class:`~codgs_warp.motion.MotionUpdater` does when ``UpdateConfig.photo_iterations`` is not 0, -1: the
guard alone) and its solver. Its state is declared in :mod:`codgs_warp.update_state`
(:class:`~codgs_warp.update_state.PhotoBuffers` per frame, :class:`~codgs_warp.update_state.PhotoKeyframe` and its
:class:`~codgs_warp.update_state.PhotoLevel` list per GOP), its kernel sequences are the launchers of
:mod:`codgs_warp.update_stages` (``prepare_photometric``, ``refine_photometric``, ``tentative_photometric``,
``guard_photometric``), and it reads the front's :class:`~codgs_warp.update_state.FrameInput` (the pictures on the
device once per frame, the near plane, the keyframe means read back once).

Per GOP (:meth:`PhotometricRefiner.set_keyframe`): the voxel of every Gaussian's keyframe mean at scale
``photo_scale`` (a sparse list of the occupied cells, one host pass over the keyframe means, which the keyframe has read
already), and the reference samples on a ``photo_stride`` grid of every train camera's decoded I-frame picture.

Per P-frame (:meth:`PhotometricRefiner.refine`), on the Gaussians as the codec fit left them: the pictures' noise,
optionally the cameras' exposure, ``photo_iterations`` damped Gauss-Newton steps per voxel, the three-way guard
(keyframe pose, codec fit, refined) and the move. Test cameras are never read: the refiner sees only the train rig and
the pictures it is handed.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from .cameras import CameraRig
from .config import UpdateConfig, flat_names
from .gaussians import Gaussians
from .kernels import photo as k_photo
from .kernels.fixed_point import HI_BITS, LO_BITS
from .stages import UPDATE_STAGES, StageTimer
from .update_stages import (
    blur_tent,
    codec_depth_points,
    enter_photometric,
    gather_photometric,
    guard_photometric,
    level_pictures,
    prepare_photometric,
    refine_photometric,
    tentative_photometric,
)
from .update_state import (
    DeviceRig,
    FrameInput,
    PhotoBuffers,
    PhotoEntry,
    PhotoKeyframe,
    PhotoLevel,
    PictureBuffers,
    photo_voxel_ids,
)

__all__ = ["DepthProbe", "PhotometricRefiner", "PhotoLevel", "PhotoStats", "depth_probe", "photo_voxel_ids"]

PHOTO = UPDATE_STAGES[-1]
"""The ``stage_ms`` key of the refinement stages (the registry's last update stage)."""


@dataclass(frozen=True)
class DepthProbe:
    """The model's depth at chosen pixels rather than a whole render of every train camera: ``sample(gaussians,
    points, cams)`` gives the expected depth (float32 [P] device array, metres, 0: none) at ``points`` (wp.vec2 [P],
    continuous pixels of the ``width`` x ``height`` depth rig) of cameras ``cams`` (wp.int32 [P], -1: none), as
    ``Rasterizer.sample_depth`` does: at a pixel centre the render's own value, bit for bit."""

    sample: Callable
    width: int
    height: int


def depth_probe(depths) -> DepthProbe:
    """The :class:`DepthProbe` of the strategy's depth renders ``depths`` (``update_strategies.DepthRenders``): its
    rasterizer's ``sample_depth`` on the depth rig, binning the splats only into the tiles that hold a point
    (``tiles_only``, which keeps the render's bits there)."""

    def sample(g, points, cams):
        rast = depths.get_rasterizer()
        return rast.sample_depth(g, depths.rig, points, cams, camera_arrays=depths.arrays, tiles_only=True).depth

    return DepthProbe(sample, int(depths.rig.width), int(depths.rig.height))


def occlusion_functions(depths) -> tuple[Callable, DepthProbe]:
    """(render, probe) of the strategy's depth renders ``depths``: a whole depth render of the depth rig
    (``Gaussians -> [C,Hd,Wd]``) and its :func:`depth_probe`."""

    def render(g):
        return depths.render(g).depth

    return render, depth_probe(depths)


class OcclusionDepth:
    """The occlusion test's depth map of the current model, float32 [C, Hd, Wd] metres, kept apart from the renderer's
    buffer it reuses. With Gauss-Newton steps the tentative poses read pixels no one knows before the steps, so the
    map is rendered whole (:meth:`render`); the guard alone tests each sample at its codec pose only, so there the
    depth is composited at the pixels the test reads (:meth:`probe`: a :class:`DepthProbe` at those pixels' centres,
    written into the map, whose other pixels the test does not read): the same bits at a fraction of the pixels."""

    def __init__(self, device):
        self.device = device
        self.depth = None
        self.points = self.cams = self.pixels = None

    def _map(self, shape) -> wp.array:
        """The map, (re)allocated for ``shape`` [C, Hd, Wd]."""
        if self.depth is None or tuple(self.depth.shape) != tuple(shape):
            self.depth = wp.zeros(shape, dtype=wp.float32, device=self.device)
        return self.depth

    def render(self, gaussians, render_depth) -> wp.array:
        """The whole map: ``render_depth(gaussians)`` ([C,Hd,Wd]) copied into :attr:`depth`."""
        depth = render_depth(gaussians)
        wp.copy(self._map(depth.shape), depth)
        return self.depth

    def probe(self, gaussians, probe: DepthProbe, level, key, rig, frame) -> wp.array:
        """The map at the pixels that the codec poses of ``level``'s samples read (``key``: the GOP's
        :class:`PhotoKeyframe`; ``rig``: the ``PhotoRig``; ``frame``: the ``PhotoFrame``)."""
        C, P = rig.K.shape[0], int(level.active_count)
        if self.points is None or self.points.shape[0] < P:
            cap = max(P, 1024)
            self.points = wp.zeros(cap, dtype=wp.vec2, device=self.device)
            self.cams = wp.zeros(cap, dtype=wp.int32, device=self.device)
            self.pixels = wp.zeros(cap, dtype=wp.int32, device=self.device)
        out = self._map((C, probe.height, probe.width))
        points, cams, pixels = self.points[:P], self.cams[:P], self.pixels[:P]
        codec_depth_points(level, key, rig, gaussians, frame, (points, cams, pixels), out, probe, device=self.device)
        return out


@dataclass(frozen=True)
class PhotoStats:
    """What one refinement did (train views only).

    Attributes:
        sigma: the measured noise of the decoded pictures, luminance in [0, 1].
        samples: reference samples usable at all three candidate poses.
        voxels_keyframe / voxels_codec / voxels_refined: voxels whose choice was the keyframe pose, the codec fit, the
            refined correction.
        psnr_static / psnr_codec / psnr_refined / psnr_chosen: luminance PSNR (dB, peak 1) of the finest level's
            samples at the keyframe pose (the static keyframe), the pose that level started from (the codec fit, or
            with several levels the coarser levels' choice), its refined pose, and the pose each voxel kept.
        fell_back: the chosen state was worse than the static keyframe on those samples, so every Gaussian went back
            to its keyframe pose this frame (the per-frame guard; the per-voxel guard makes it rare).
        With ``photo_enter="moved"`` the PSNR figures are over the samples of the voxels that entered only
        (:attr:`PhotometricRefiner.entered`).
    """

    sigma: float
    samples: int
    voxels_keyframe: int
    voxels_codec: int
    voxels_refined: int
    psnr_static: float
    psnr_codec: float
    psnr_refined: float
    psnr_chosen: float
    fell_back: bool = False


def _psnr(sq: float, n: float) -> float:
    if n <= 0:
        return math.nan
    mse = sq / n
    return math.inf if mse <= 0 else -10.0 * math.log10(mse)


def _photo_stats(tot: np.ndarray, sigma: float, choices: np.ndarray, fell_back: bool) -> PhotoStats:
    """The :class:`PhotoStats` of a frame from the finest level's totals ``tot`` [5] (squared residual sums at the
    keyframe / codec / refined poses, samples, at the chosen pose), the noise ``sigma`` and the voxels per choice."""
    n = float(tot[3])
    return PhotoStats(
        sigma=sigma,
        samples=int(n),
        voxels_keyframe=int(choices[0]),
        voxels_codec=int(choices[1]),
        voxels_refined=int(choices[2]),
        psnr_static=_psnr(tot[0], n),
        psnr_codec=_psnr(tot[1], n),
        psnr_refined=_psnr(tot[2], n),
        psnr_chosen=_psnr(tot[4], n),
        fell_back=fell_back,
    )


def fixed_sums(acc: np.ndarray) -> np.ndarray:
    """The float64 values [..., K] of fixed-point sums ``acc`` int64 [..., 2 K] of unit 1 (kernels/fixed_point.py: the
    host's read-back of what ``fixed_value`` reads on the device, the same float64 operations)."""
    a = np.asarray(acc, np.int64)
    return (a[..., 0::2].astype(np.float64) + a[..., 1::2].astype(np.float64) / 2.0**LO_BITS) / 2.0**HI_BITS


def keyframe_pictures_ready(stage, frame: FrameInput, what: str) -> bool:
    """Whether a keyframe ``frame`` came with every train camera's decoded picture for a photometric ``stage`` (the
    refiner or the tracker: its ``ready`` goes False without them, its ``warned`` says whether it warned already):
    without them the stage does not run this GOP, and says so once (``what``: the stage's name in the warning)."""
    if frame.all_pictures:
        return True
    stage.ready = False
    if not stage.warned:
        warnings.warn(
            f"MotionUpdater: the {what} has no keyframe pictures for this GOP (set_keyframe(..., images=...)); it "
            "does not run until a keyframe comes with them",
            RuntimeWarning,
            stacklevel=4,
        )
        stage.warned = True
    return False


def frame_pictures(own: PictureBuffers, images, frame: FrameInput | None, what: str) -> PictureBuffers:
    """Frame t's pictures on the device for a photometric stage (``what``: its name in the errors): ``frame``'s
    (uploaded once by the front), or host ``images`` (uint8 [H,W,3] per camera, None where one has none) uploaded to
    the stage's ``own`` buffers. ValueError where no camera has a picture, or (the upload) for a count or a shape
    other than the rig's."""
    C = own.img.shape[0]
    if frame is not None:
        if not frame.has_pictures:
            raise ValueError(
                f"{what}: no camera has a decoded picture (open the reader with images: "
                "MultiViewReader(with_images=True))"
            )
        return frame.pictures
    if len(images) == C and all(im is None for im in images):
        raise ValueError(
            f"{what}: no camera has a decoded picture (open the reader with images: MultiViewReader(with_images=True))"
        )
    own.upload(images, what)
    return own


def reference_samples(
    key_lum, key_depth, key_alpha, key_id, *, stride: int, alpha_threshold: float, rig, gauss_vid, edge_tol, device
):
    """The reference samples of a GOP (kernels/photo.py ``build_photo_samples``), shared by the refinement and the
    tracker: one slot per pixel of a ``stride`` grid of every train camera, filled where the keyframe render is opaque
    (``key_alpha`` >= ``alpha_threshold``), owned (``key_id``) and no silhouette (``edge_tol``), back-projected at the
    keyframe depth through ``rig`` (a :class:`~codgs_warp.update_state.DeviceRig`). ``key_lum``: float32 [C, H, W]
    the keyframe's blurred luminance; ``key_depth`` / ``key_alpha`` / ``key_id``: [C, Hd, Wd]; ``gauss_vid``: int32
    [N] the owners' voxels. Returns (point vec3d [P] metres, ref float32 [P], gid, vid, cam int32 [P] (-1: empty
    slot), the grid (C, Hs, Ws)), P = C Hs Ws, allocated here (once per GOP)."""
    C, H, W = key_lum.shape
    s, d = int(stride), device
    Hs, Ws = (H + s - 1) // s, (W + s - 1) // s
    P = C * Hs * Ws
    point, ref = wp.zeros(P, dtype=wp.vec3d, device=d), wp.zeros(P, dtype=wp.float32, device=d)
    gid, vid, cam = (wp.full(P, -1, dtype=wp.int32, device=d) for _ in range(3))
    Hd, Wd = key_depth.shape[1], key_depth.shape[2]
    wp.launch(
        k_photo.build_photo_samples,
        dim=(C, Hs, Ws),
        inputs=[key_lum, key_depth, key_alpha, key_id, wp.vec2d(Wd / W, Hd / H), s, float(alpha_threshold)]
        + [*rig.lift, gauss_vid, float(edge_tol)],
        outputs=[point, ref, gid, vid, cam],
        device=d,
    )
    return point, ref, gid, vid, cam, (C, Hs, Ws)


class PhotometricRefiner:
    """Per-voxel photometric refinement of the Gaussians' motion against the decoded train pictures, and the
    refinement stage any strategy runs after its fit (``update_strategies.REFINEMENT_STAGES``): its reference samples
    from each keyframe's decoded train pictures (:meth:`start_gop`), then per P-frame the codec-updated Gaussians
    refined against frame t's pictures (:meth:`run`).

    State (declared in :mod:`codgs_warp.update_state`): :attr:`buffers` (:class:`PhotoBuffers`, per frame),
    :attr:`key` (:class:`PhotoKeyframe`, per GOP; None before a keyframe), :attr:`rig` (the ``PhotoRig`` at the
    keyframe's near plane). The launchers are those of :mod:`codgs_warp.update_stages` (``*_photometric``).

    Args:
        config: the :class:`~codgs_warp.config.UpdateConfig` (its ``photo_*`` fields).
        cameras: the train rig (the pictures come in its order).
        device: Warp device.
        rig: the rig on the device (:class:`~codgs_warp.update_state.DeviceRig`; None: uploaded here).
        pictures: the :class:`~codgs_warp.update_state.PictureBuffers` that :meth:`refine` uploads host pictures to
            (None: its own; the front shares its one, which its :class:`~codgs_warp.update_state.FrameInput` fills).
    """

    FIELDS = flat_names("photo")
    """The configuration fields the stage reads (the ``photo_*`` knobs; any strategy's fields besides)."""
    needs_keyframe_maps = True
    """It reads the keyframe's depth, opacity and owner maps (the strategy keeps them, anchored or not)."""
    reads_pictures = True
    """It reads the decoded train pictures of every frame, keyframes included (the stream decodes them to RGB)."""

    @staticmethod
    def enabled(config: UpdateConfig) -> bool:
        """Whether ``config`` turns the stage on (``photo_iterations`` not 0; -1: the guard alone)."""
        return config.photo.iterations != 0

    def __init__(self, config, cameras: CameraRig, device, *, rig: DeviceRig | None = None, pictures=None):
        self.config = config
        self.cameras = cameras
        self.device = device
        C, H, W = len(cameras), cameras.height, cameras.width
        self.device_rig = rig if rig is not None else DeviceRig(cameras, device)
        self.pictures = pictures if pictures is not None else PictureBuffers(C, H, W, device)
        self.buffers = PhotoBuffers(C, H, W, device)
        self.rig = None
        """The ``PhotoRig`` of the train rig at the keyframe's near plane (:meth:`set_keyframe`)."""
        self.key: PhotoKeyframe | None = None
        self._tentative = None  # the tentatively refined model (occlusion test of the guard)
        self.occlusion = OcclusionDepth(device)  # the occlusion test's depth map (rendered, or probed where read)
        self.ready = False
        """True once a keyframe with its pictures set the reference samples (:meth:`set_keyframe`)."""
        self.warned = False
        """Whether a keyframe without pictures was warned about (once per run)."""
        self.last: PhotoStats | None = None
        self.entered = (0, 0)
        """(voxels, sample slots) the last frame's sample passes read, summed over the levels that ran
        (``photo_enter="all"``: every voxel and slot of each level; ``"moved"``: those of the voxels the codec moved or
        whose pictures changed beyond the noise)."""

    # ------------------------------------------------------------------ the stage
    def start_gop(self, gaussians, frame: FrameInput, strategy) -> None:
        """The refinement's voxels and reference samples of this GOP from the keyframe ``frame``'s pictures at the
        strategy's keyframe maps; without pictures it stays off for the GOP (warned once)."""
        if not keyframe_pictures_ready(self, frame, "photometric refinement"):
            return
        key, sc = strategy.key, strategy.scales
        self.set_keyframe(
            gaussians,
            None,
            key.depth,
            key.alpha,
            key.id,
            reference=sc.reference,
            scale_m=self.config.photo_scale_metres(sc.length_scale),
            alpha_threshold=self.config.lift.alpha_threshold,
            near=frame.near,
            frame=frame,
        )

    def run(self, gaussians, frame: FrameInput, stats, strategy):
        """Stage ``photo``: the refinement of the codec-updated ``gaussians`` against ``frame``'s decoded train
        pictures, with the occlusion test on a depth render of the codec-updated model (``photo_occlusion``) and,
        anchored, the blocks' coverage (intra blocks are new content; none where no codec fit ran this frame,
        ``frame.coverage`` False). Returns ``stats`` with its ``photo`` field set (unchanged where the refinement is
        not ready)."""
        cfg = self.config
        timer = StageTimer(self.device, strategy.timing)
        if not self.ready:
            return stats
        render, probe = occlusion_functions(strategy.depth) if cfg.photo.occlusion else (None, None)

        coverage = frame.coverage and strategy.anchored and strategy.key.depth is not None
        covered = strategy.key.covered if coverage else None
        gb = strategy.gauss
        state = gb.hold if gb.votes and gb.vote_count is not None else None
        ps = self.refine(
            gaussians, frame.images, render_depth=render, covered=covered, gauss_state=state, frame=frame, probe=probe
        )
        timer.mark(PHOTO)
        if strategy.timing:
            strategy.stage_ms[PHOTO] = timer.ms[PHOTO]
        return replace(stats, photo=ps)

    # ------------------------------------------------------------------ per GOP
    def set_keyframe(
        self,
        gaussians,
        images,
        key_depth,
        key_alpha,
        key_id,
        *,
        reference: np.ndarray,
        scale_m: float,
        alpha_threshold: float,
        near: float,
        frame: FrameInput | None = None,
    ) -> None:
        """The GOP's voxels and reference samples from the keyframe ``gaussians``, its decoded train ``images`` (one
        uint8 [H,W,3] RGB picture per train camera; or the pictures and the means read back of the keyframe
        ``frame``, already on the device) and its depth / alpha / owner maps ([C,Hd,Wd] device arrays).
        ``scale_m``: the finest level's voxel size, metres; ``UpdateConfig.photo_levels`` levels of twice the size
        each sit above it (refined coarse to fine). ``near``: the near plane of the photometric projection, metres."""
        d, b = self.device, self.buffers
        cfg = self.config
        per_gaussian = cfg.photo.attribution or cfg.photo.keyframe_attribution
        self.key = key = PhotoKeyframe(gaussians, reference, per_gaussian=per_gaussian, device=d)
        if frame is not None and frame.means is not None:
            means = frame.means
        else:
            means = gaussians.means_numpy().astype(np.float64)
        key.build_levels(means, reference, scale_m, int(cfg.photo.levels), b)
        self.rig = self.device_rig.photo_value(near)
        pictures = frame_pictures(self.pictures, images, frame, "photometric refinement")
        wp.launch(k_photo.blur_luminance, dim=b.key_lum.shape, inputs=[pictures.img], outputs=[b.key_lum], device=d)
        point, ref, gid, vid0, cam, grid = reference_samples(
            b.key_lum,
            key_depth,
            key_alpha,
            key_id,
            stride=int(cfg.photo.stride),
            alpha_threshold=alpha_threshold,
            rig=self.device_rig,
            gauss_vid=key.levels[0].gauss_vid,
            edge_tol=float(cfg.photo.edge_tol or 0.0),
            device=d,
        )
        key.num_samples = int(point.shape[0])
        key.slot_grid, key.stride = grid, int(cfg.photo.stride)
        self._level_samples(point, ref, gid, vid0, cam, grid)
        key.samples = key.levels[-1].samples
        self.ready = True

    def _level_samples(self, point, ref, gid, vid0, cam, grid: tuple[int, int, int]) -> None:
        """Each level's ``PhotoSamples``: the finest-grid samples (``point``, ``ref``, ``gid``, ``vid0``, ``cam`` [P])
        with the reference at the level's blur and each sample in its owner's voxel of that level; ``grid`` = (C, Hs,
        Ws)."""
        d, b = self.device, self.buffers
        s = int(self.config.photo.stride)
        P = int(point.shape[0])
        gid_host = gid.numpy()
        for lev, level in enumerate(self.levels):
            samples = k_photo.PhotoSamples()
            samples.point, samples.ref, samples.gid, samples.cam = point, ref, gid, cam
            if level.blur_px:  # the reference at this level's blur
                blurred = wp.zeros(b.shape, dtype=wp.float32, device=d)
                blur_tent(b.key_lum, level.blur_px, b.blur_tmp, blurred, device=d)
                samples.ref = wp.zeros(P, dtype=wp.float32, device=d)
                wp.launch(
                    k_photo.sample_reference_luminance,
                    dim=grid,
                    inputs=[blurred, s, gid],
                    outputs=[samples.ref],
                    device=d,
                )
            if lev == 0:
                samples.vid = vid0
            else:  # the same samples, each in its owner's voxel of this level (one host pass per GOP)
                gv = level.gauss_vid.numpy()
                samples.vid = wp.array(
                    np.where(gid_host >= 0, gv[np.maximum(gid_host, 0)], -1).astype(np.int32), dtype=wp.int32, device=d
                )
            level.samples = samples
            level.active, level.active_count = samples, P
            if self.config.photo.enter == "moved":  # the samples by voxel, which a voxel that enters reads
                level.entry = PhotoEntry(samples, level.num_voxels, d)

    @property
    def levels(self) -> list[PhotoLevel]:
        """The refinement's scales, coarse to fine (empty before a keyframe)."""
        return self.key.levels if self.key is not None else []

    @property
    def samples(self):
        """The finest level's ``PhotoSamples`` (None before a keyframe)."""
        return self.key.samples if self.key is not None else None

    @property
    def num_samples(self) -> int:
        """P, the reference sample slots of the GOP (0 before a keyframe)."""
        return self.key.num_samples if self.key is not None else 0

    @property
    def samples_per_observation(self) -> float:
        """Reference samples that count as one independent observation: ``photo_correlation_px / photo_stride^2``, at
        least 1 (neighbouring samples share the blur)."""
        return max(1.0, float(self.config.photo.correlation_px) / float(self.config.photo.stride) ** 2)

    @property
    def num_voxels(self) -> int:
        """Occupied voxels of the finest level (0 before a keyframe)."""
        return self.levels[-1].num_voxels if self.levels else 0

    @property
    def scale_m(self) -> float:
        """The finest level's voxel size, metres."""
        return self.levels[-1].scale_m

    # ------------------------------------------------------------------ per P-frame
    def refine(
        self,
        gaussians,
        images,
        *,
        render_depth=None,
        covered=None,
        gauss_state=None,
        frame: FrameInput | None = None,
        probe: DepthProbe | None = None,
    ) -> PhotoStats | None:
        """Refine ``gaussians`` (moved in place) against frame t's decoded train ``images``. ``render_depth``: a
        function ``Gaussians -> [C,Hd,Wd] depth`` (device array, metres) of the train cameras for the occlusion tests
        (None: no test); it renders the codec-updated model before the iterations and the tentatively refined one
        before the guard. ``covered``: [C,H,W] codec block coverage (None: no intra-block test). ``gauss_state``: the
        codec update's per-Gaussian state [N] (kernels/attribution.py), whose still Gaussians are held (None: none).
        ``frame``: the front's :class:`~codgs_warp.update_state.FrameInput`, whose pictures are on the device already
        (``images`` is then not read). ``probe``: the same model's depth at chosen pixels (a :class:`DepthProbe` on
        ``render_depth``'s rig); with it the guard alone composites the depth only where its test reads it (the same
        result). Returns the :class:`PhotoStats` (one small host read), or None before a keyframe with pictures."""
        if not self.ready:
            return None
        if gaussians.count != self.key.means.shape[0]:
            raise ValueError(
                f"photometric refinement: the Gaussians have {gaussians.count} entries, the keyframe had "
                f"{self.key.means.shape[0]}"
            )
        pictures = frame_pictures(self.pictures, images, frame, "photometric refinement")
        cfg = self.config
        photo_frame = self.buffers.frame_value(cfg.photo.occlusion_tol, pictures.camera_ok, covered)
        iterations = max(0, int(cfg.photo.iterations))
        prepare_photometric(
            self.buffers,
            self.key,
            self.rig,
            pictures.img,
            gaussians,
            photo_frame,
            exposure=bool(cfg.photo.exposure),
            min_samples=int(cfg.photo.min_samples),
            gradient=iterations > 0,
            screen=cfg.photo.enter == "moved",
            device=self.device,
        )
        choices, entered = np.zeros(3, np.int64), np.zeros(2, np.int64)
        # coarse to fine: each level refines the pose the one above it chose; the guard alone (-1) has nothing to
        # refine coarse, so it runs on the finest level only, whose refined candidate is the codec fit itself
        run = self.levels if iterations else self.levels[-1:]
        for i, level in enumerate(run):
            entered += self._enter(level, gaussians, photo_frame, mark=i > 0 or level is not self.levels[-1])
            if level.active_count == 0:  # nothing entered: the level reads nothing and moves nothing
                self._skip_level(level)
                continue
            depth = (render_depth, probe if iterations == 0 else None)
            self._refine_level(level, gaussians, photo_frame, iterations, depth, gauss_state)
            choices += self.buffers.choices.numpy()
        self.entered = (int(entered[0]), int(entered[1]))
        self.last = self._frame_guard(gaussians, choices)
        return self.last

    def _enter(self, level, gaussians, frame, *, mark: bool) -> np.ndarray:
        """The voxels of ``level`` that enter this frame and their samples, (voxels, samples): with ``photo_enter
        ="moved"`` those the codec moved (``mark``: marked here; the finest level's first are the screen's) or, with
        Gauss-Newton steps, whose pictures' cost at the start is above the quiet test's, gathered (one small host
        read); else every voxel and slot."""
        if level.entry is None:
            return np.array([level.num_voxels, level.active_count], np.int64)
        cfg = self.config.photo
        quiet = k_photo.QUIET_FACTOR if cfg.iterations > 0 else 0.0  # the guard alone: the moved voxels only
        enter_photometric(
            self.buffers,
            self.key,
            level,
            gaussians,
            frame,
            huber_k=cfg.huber,
            quiet=quiet,
            min_samples=cfg.min_samples,
            mark=mark,
            device=self.device,
        )
        voxels, samples = (int(x) for x in level.entry.totals.numpy())
        gather_photometric(level, samples, device=self.device)
        return np.array([voxels, samples], np.int64)

    def _skip_level(self, level) -> None:
        """A level no voxel of which entered: every voxel keeps the codec fit, and the level's sums are empty."""
        level.voxels.choice.fill_(1)
        self.buffers.totals.zero_()
        self.buffers.choices.zero_()

    def _refine_level(self, level, gaussians, frame, iterations: int, depth, gauss_state) -> None:
        """One level of :meth:`refine`: its pictures, the occlusion depth of the current model (``depth``: (the
        render function or None, the :class:`DepthProbe` to use instead or None)), ``iterations`` Gauss-Newton steps
        per voxel, the refined model's occlusion render and the guard, which moves ``gaussians``."""
        cfg, d, b = self.config, self.device, self.buffers
        render_depth, probe = depth
        level_pictures(b, level, frame, device=d)
        if probe is not None and render_depth is not None:
            frame.depth, frame.use_depth = self.occlusion.probe(gaussians, probe, level, self.key, self.rig, frame), 1
        elif render_depth is not None:
            frame.depth, frame.use_depth = self.occlusion.render(gaussians, render_depth), 1
        refine_photometric(
            b,
            self.key,
            self.rig,
            level,
            gaussians,
            frame,
            iterations=iterations,
            huber_k=float(cfg.photo.huber),
            prior=float(cfg.photo.prior),
            ray_prior=float(cfg.photo.ray_prior),
            min_samples=int(cfg.photo.min_samples),
            device=d,
        )
        frame.depth_refined = frame.depth
        if render_depth is not None and iterations:
            frame.depth_refined = self._tentative_depth(level, gaussians, render_depth)
        guard_photometric(
            b,
            self.key,
            self.rig,
            level,
            gaussians,
            frame,
            huber_k=float(cfg.photo.huber),
            margin=float(cfg.photo.margin),
            f_ratio=float(cfg.photo.f),
            samples_per_obs=self.samples_per_observation,
            min_samples=int(cfg.photo.min_samples),
            attribute=bool(cfg.photo.attribution),
            attribute_keyframe=bool(cfg.photo.keyframe_attribution),
            gauss_state=gauss_state if cfg.photo.hold else None,
            refined=iterations > 0,
            device=d,
        )

    def _tentative_depth(self, level, gaussians, render_depth):
        """The depth [C,Hd,Wd] of the model with every voxel's refined correction of ``level`` applied (a scratch copy
        of the means and quaternions; scales, opacities and colours shared): the guard's occlusion test of that pose."""
        if self._tentative is None or self._tentative.count != gaussians.count:
            self._tentative = Gaussians(
                wp.empty_like(gaussians.means),
                wp.empty_like(gaussians.quats),
                gaussians.log_scales,
                gaussians.opacity_logits,
                gaussians.sh,
            )
        t = self._tentative
        t.log_scales, t.opacity_logits, t.sh = gaussians.log_scales, gaussians.opacity_logits, gaussians.sh
        tentative_photometric(self.buffers, self.key, level, gaussians, t.means, t.quats, device=self.device)
        return render_depth(t)

    def _frame_guard(self, gaussians, choices: np.ndarray) -> PhotoStats:
        """The per-frame guard on the finest level's totals (its samples at the pictures' own blur): where the chosen
        state is worse than the static keyframe on the train views, every Gaussian goes back to its keyframe pose.
        Returns the frame's :class:`PhotoStats` (``choices``: voxels per choice, summed over the levels)."""
        tot = fixed_sums(self.buffers.totals.numpy())[0]
        fell_back = bool(tot[3] > 0 and tot[4] > tot[0])
        if fell_back:
            wp.copy(gaussians.means, self.key.means)
            wp.copy(gaussians.quats, self.key.quats)
        return _photo_stats(tot, float(self.buffers.sigma.numpy()[0]), choices, fell_back)

    @property
    def exposure(self) -> np.ndarray:
        """float64 [C, 2]: the last frame's (gain, offset) per train camera of the exposure fit (1, 0 without it)."""
        return self.buffers.exposure.numpy().copy()

    @property
    def gauss_voxel(self) -> np.ndarray:
        """int32 [N]: the finest level's voxel of every Gaussian (its keyframe mean's cell; -1: none)."""
        if not self.levels:
            raise RuntimeError("PhotometricRefiner.gauss_voxel: no keyframe yet")
        return self.levels[-1].gauss_vid.numpy().copy()

    @property
    def voxels(self):
        """The finest level's ``PhotoVoxels``."""
        return self.levels[-1].voxels

    def voxel_choice(self) -> np.ndarray:
        """int32 [V]: the last frame's choice per voxel of the finest level (0 keyframe pose, 1 codec fit, 2
        refined)."""
        return self.voxels.choice.numpy()[: self.num_voxels].copy()
