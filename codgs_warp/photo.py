"""The photometric refinement stage: the motion update's loop closed on the decoded train pictures.

:class:`PhotometricRefiner` owns the stage's device state and runs it (kernels/photo.py; the kernel sequence is
:func:`codgs_warp.update_stages.refine_photometric`). Any update strategy can run it after its own fit:
:class:`~codgs_warp.motion.MotionUpdater` does when ``UpdateConfig.photo_iterations`` is not 0 (-1: the guard alone).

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
from dataclasses import dataclass

import numpy as np
import warp as wp

from .cameras import CameraRig

__all__ = ["PhotometricRefiner", "PhotoLevel", "PhotoStats", "photo_voxel_ids"]


def _k():
    from .kernels import photo

    return photo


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
    from .kernels.fixed_point import HI_BITS, LO_BITS

    a = np.asarray(acc, np.int64)
    return (a[..., 0::2].astype(np.float64) + a[..., 1::2].astype(np.float64) / 2.0**LO_BITS) / 2.0**HI_BITS


def keyframe_pictures_ready(stage, worker, images, what: str) -> bool:
    """Whether a keyframe came with every train camera's decoded picture (``images``: one per camera, None where it
    has none) for a photometric ``stage`` (its ``warned`` flag) and its ``worker`` (the refiner or tracker, whose
    ``ready`` goes False without them): without them the stage does not run this GOP, and says so once (``what``:
    the stage's name in the warning)."""
    if images is not None and all(im is not None for im in images):
        return True
    worker.ready = False
    if not stage.warned:
        warnings.warn(
            f"MotionUpdater: the {what} has no keyframe pictures for this GOP (set_keyframe(..., images=...)); it "
            "does not run until a keyframe comes with them",
            RuntimeWarning,
            stacklevel=4,
        )
        stage.warned = True
    return False


def photo_voxel_ids(means: np.ndarray, origin: np.ndarray, size: float) -> tuple[np.ndarray, int]:
    """Voxel id of every point of ``means`` [N,3] (metres) on the grid of cell ``size`` (metres) anchored at ``origin``
    [3]: (int32 [N] ids in 0..V-1 numbered in the lexicographic order of the cells, V occupied cells). Non-finite
    points get -1."""
    m = np.asarray(means, np.float64).reshape(-1, 3)
    ok = np.isfinite(m).all(axis=1)
    vid = np.full(m.shape[0], -1, np.int32)
    if not ok.any():
        return vid, 0
    cells = np.floor((m[ok] - np.asarray(origin, np.float64)) / float(size)).astype(np.int64)
    _, inv = np.unique(cells, axis=0, return_inverse=True)
    vid[ok] = inv.reshape(-1).astype(np.int32)
    return vid, int(inv.max()) + 1


@dataclass
class PhotoLevel:
    """One scale of the refinement: the voxels of the GOP at ``scale_m`` and their device state.

    Attributes:
        scale_m: voxel size, metres.
        gauss_vid: int32 [N] voxel of each Gaussian's keyframe mean (-1: none), device.
        num_voxels: V, occupied voxels.
        samples: the ``PhotoSamples`` struct with this level's voxel of every sample.
        voxels: the ``PhotoVoxels`` struct ([V] state; the normal equations [V, 2 x 32] and the costs [V, 2 x 7] as
            fixed-point sums).
        centre_sum: int64 [V, 6] scratch of the voxel centres (fixed-point sums of the means, kernels/fixed_point.py).
        blur_px: radius of the tent blur this level adds to the pictures (0 at the finest level; coarser levels blur in
            proportion to their voxels, which widens the basin of their steps).
        lum, grad: [C,H,W] this level's blurred luminance of frame t and its gradient (the finest level uses the
            refiner's own).
    """

    scale_m: float
    gauss_vid: wp.array
    num_voxels: int
    blur_px: int = 0
    samples: object = None
    voxels: object = None
    centre_sum: wp.array | None = None
    lum: wp.array | None = None
    grad: wp.array | None = None


class PhotometricRefiner:
    """Per-voxel photometric refinement of the Gaussians' motion against the decoded train pictures.

    Args:
        config: the :class:`~codgs_warp.config.UpdateConfig` (its ``photo_*`` fields).
        cameras: the train rig (the pictures come in its order).
        device: Warp device.
    """

    def __init__(self, config, cameras: CameraRig, device):
        self.config = config
        self.cameras = cameras
        self.device = device
        k = _k()
        d = device
        V = np.asarray(cameras.viewmats, np.float64)
        self._rig_arrays = (
            wp.array(np.asarray(cameras.Ks, np.float64), dtype=wp.mat33d, device=d),
            wp.array(np.ascontiguousarray(V[:, :3, :3]), dtype=wp.mat33d, device=d),
            wp.array(np.ascontiguousarray(V[:, :3, 3]), dtype=wp.vec3d, device=d),
        )
        self.rig = k.PhotoRig()
        self.rig.K, self.rig.view_R, self.rig.view_t = self._rig_arrays
        self.rig.width, self.rig.height = int(cameras.width), int(cameras.height)
        self.rig.near = wp.float64(0.01)
        c2w = cameras.cam_to_world  # the back-projection of the reference samples (set_keyframe)
        self._backproject = (
            wp.array(np.linalg.inv(np.asarray(cameras.Ks, np.float64)), dtype=wp.mat33d, device=d),
            wp.array(np.ascontiguousarray(c2w[:, :3, :3]), dtype=wp.mat33d, device=d),
            wp.array(np.ascontiguousarray(c2w[:, :3, 3]), dtype=wp.vec3d, device=d),
        )
        C, H, W = len(cameras), int(cameras.height), int(cameras.width)
        self._img = wp.zeros((C, H, W, 3), dtype=wp.uint8, device=d)
        self._img_host = wp.zeros((C, H, W, 3), dtype=wp.uint8, device="cpu", pinned=True) if d.is_cuda else None
        self._lum = wp.zeros((C, H, W), dtype=wp.float32, device=d)
        self._key_lum = wp.zeros((C, H, W), dtype=wp.float32, device=d)
        self._grad = wp.zeros((C, H, W), dtype=wp.vec2, device=d)
        self._exposure = wp.array(np.tile([1.0, 0.0], (C, 1)), dtype=wp.vec2d, device=d)
        self._exposure_sums = wp.zeros((C, 10), dtype=wp.int64, device=d)
        self._sigma = wp.zeros(1, dtype=wp.float64, device=d)
        self._hist = wp.zeros(k.HIST_BINS, dtype=wp.int32, device=d)
        self._hist_all = wp.zeros(k.HIST_BINS, dtype=wp.int32, device=d)
        self._totals = wp.zeros((1, 10), dtype=wp.int64, device=d)
        self._choices = wp.zeros(3, dtype=wp.int32, device=d)
        self._no_depth = wp.zeros((1, 1, 1), dtype=wp.float32, device=d)
        self._no_cover = wp.zeros((1, 1, 1), dtype=wp.int32, device=d)
        self._no_state = wp.zeros(1, dtype=wp.int32, device=d)
        self._camera_ok = wp.ones(C, dtype=wp.int32, device=d)
        self.levels: list[PhotoLevel] = []
        """The refinement's scales, coarse to fine (:meth:`set_keyframe`)."""
        self._tentative = None  # the tentatively refined model (occlusion test of the guard)
        self._depth = None  # the current model's depth of the occlusion test (a copy: the renderer reuses its buffer)
        self.ready = False
        """True once a keyframe with its pictures set the reference samples (:meth:`set_keyframe`)."""
        self.last: PhotoStats | None = None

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
    ) -> None:
        """The GOP's voxels and reference samples from the keyframe ``gaussians``, its decoded train ``images`` (one
        uint8 [H,W,3] RGB picture per train camera) and its depth / alpha / owner maps ([C,Hd,Wd] device arrays).
        ``scale_m``: the finest level's voxel size, metres; ``UpdateConfig.photo_levels`` levels of twice the size
        each sit above it (refined coarse to fine)."""
        k = _k()
        d = self.device
        cfg = self.config
        C, H, W = self._lum.shape
        self._build_levels(gaussians, reference, scale_m)
        self._anchor = wp.vec3d(*[float(x) for x in np.asarray(reference, np.float64)])
        self._key_means = wp.clone(gaussians.means)
        self._key_quats = wp.clone(gaussians.quats)
        per_gaussian = cfg.photo.attribution or cfg.photo.keyframe_attribution
        self._gauss_costs = wp.zeros((gaussians.count if per_gaussian else 1, 8), dtype=wp.int64, device=d)
        self.rig.near = wp.float64(float(near))
        self._upload(images)
        wp.launch(k.blur_luminance, dim=self._key_lum.shape, inputs=[self._img], outputs=[self._key_lum], device=d)
        s = int(cfg.photo.stride)
        Hs, Ws = (H + s - 1) // s, (W + s - 1) // s
        P = C * Hs * Ws
        point, ref = wp.zeros(P, dtype=wp.vec3d, device=d), wp.zeros(P, dtype=wp.float32, device=d)
        gid, vid0 = wp.full(P, -1, dtype=wp.int32, device=d), wp.full(P, -1, dtype=wp.int32, device=d)
        cam = wp.zeros(P, dtype=wp.int32, device=d)
        self.num_samples = P
        Hd, Wd = key_depth.shape[1], key_depth.shape[2]
        wp.launch(
            k.build_photo_samples,
            dim=(C, Hs, Ws),
            inputs=[
                self._key_lum,
                key_depth,
                key_alpha,
                key_id,
                wp.vec2d(Wd / W, Hd / H),
                s,
                float(alpha_threshold),
                *self._backproject,
                self.levels[0].gauss_vid,
                float(cfg.photo.edge_tol or 0.0),
            ],
            outputs=[point, ref, gid, vid0, cam],
            device=d,
        )
        self._level_samples(point, ref, gid, vid0, cam, (C, Hs, Ws))
        self.samples = self.levels[-1].samples
        self.ready = True

    def _build_levels(self, gaussians, reference: np.ndarray, scale_m: float) -> None:
        """:attr:`levels`, coarse to fine: each level's voxels of the keyframe means (cells of twice the size per level
        above the finest ``scale_m``, centred on ``reference``), their device state and, blurred levels, their
        pictures."""
        d = self.device
        means = gaussians.means_numpy().astype(np.float64)
        L = int(self.config.photo.levels)
        self.levels = []
        C, H, W = self._lum.shape
        for lev in range(L):
            size = float(scale_m) * 2.0 ** (L - 1 - lev)
            # each level's cells are centred on the keyframe's reference point (as the codec's voxel grids)
            vid, V = photo_voxel_ids(means, np.asarray(reference, np.float64) - 0.5 * size, size)
            blur = 0 if lev == L - 1 else 2 ** (L - 1 - lev)
            level = PhotoLevel(
                scale_m=size, gauss_vid=wp.array(vid, dtype=wp.int32, device=d), num_voxels=V, blur_px=blur
            )
            level.voxels, level.centre_sum = self._alloc_voxels(max(V, 1), size)
            if blur:
                level.lum = wp.zeros((C, H, W), dtype=wp.float32, device=d)
                level.grad = wp.zeros((C, H, W), dtype=wp.vec2, device=d)
            else:
                level.lum, level.grad = self._lum, self._grad
            self.levels.append(level)

    def _level_samples(self, point, ref, gid, vid0, cam, grid: tuple[int, int, int]) -> None:
        """Each level's ``PhotoSamples``: the finest-grid samples (``point``, ``ref``, ``gid``, ``vid0``, ``cam`` [P])
        with the reference at the level's blur and each sample in its owner's voxel of that level; ``grid`` = (C, Hs,
        Ws)."""
        k = _k()
        d = self.device
        s = int(self.config.photo.stride)
        P = int(point.shape[0])
        gid_host = gid.numpy()
        for lev, level in enumerate(self.levels):
            samples = k.PhotoSamples()
            samples.point, samples.ref, samples.gid, samples.cam = point, ref, gid, cam
            if level.blur_px:  # the reference at this level's blur
                blurred = self._blurred(self._key_lum, level.blur_px)
                samples.ref = wp.zeros(P, dtype=wp.float32, device=d)
                wp.launch(
                    k.sample_reference_luminance,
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

    def _blurred(self, lum, radius: int, out=None):
        """``lum`` [C,H,W] under a separable tent blur of ``radius`` pixels (into ``out``, or a new array)."""
        k = _k()
        d = self.device
        if getattr(self, "_blur_tmp", None) is None or self._blur_tmp.shape != lum.shape:
            self._blur_tmp = wp.zeros(lum.shape, dtype=wp.float32, device=d)
        out = wp.zeros(lum.shape, dtype=wp.float32, device=d) if out is None else out
        wp.launch(k.blur_tent, dim=lum.shape, inputs=[lum, int(radius), 0], outputs=[self._blur_tmp], device=d)
        wp.launch(k.blur_tent, dim=lum.shape, inputs=[self._blur_tmp, int(radius), 1], outputs=[out], device=d)
        return out

    def prepare_level(self, level, frame) -> None:
        """Point ``frame`` (a ``PhotoFrame``) at ``level``'s pictures, blurring frame t's luminance for it first."""
        k = _k()
        if level.blur_px:
            self._blurred(self._lum, level.blur_px, out=level.lum)
            wp.launch(
                k.luminance_gradient, dim=level.lum.shape, inputs=[level.lum], outputs=[level.grad], device=self.device
            )
        frame.lum, frame.grad = level.lum, level.grad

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

    def _alloc_voxels(self, V: int, size: float):
        k = _k()
        d = self.device
        vox = k.PhotoVoxels()
        vox.center = wp.zeros(V, dtype=wp.vec3d, device=d)
        vox.count = wp.zeros(V, dtype=wp.int32, device=d)
        vox.rot = wp.zeros(V, dtype=wp.mat33d, device=d)
        vox.shift = wp.zeros(V, dtype=wp.vec3d, device=d)
        vox.omega = wp.zeros(V, dtype=wp.vec3d, device=d)
        vox.active = wp.zeros(V, dtype=wp.int32, device=d)
        vox.moments = wp.zeros((V, 2 * k.PHOTO_MOMENTS), dtype=wp.int64, device=d)
        vox.costs = wp.zeros((V, 2 * 7), dtype=wp.int64, device=d)
        vox.choice = wp.ones(V, dtype=wp.int32, device=d)
        vox.size = wp.float64(size)
        return vox, wp.zeros((V, 6), dtype=wp.int64, device=d)

    def _upload(self, images, pictures=None) -> None:
        """Frame t's ``images`` to the device, copied from ``pictures`` (a ``DecodedLuminance``) where it has them."""
        from .update_state import upload_pictures

        if len(images) == self._lum.shape[0] and all(im is None for im in images):
            raise ValueError(
                "photometric refinement: no camera has a decoded picture (open the reader with images: "
                "MultiViewReader(with_images=True))"
            )
        shared = pictures.uploaded(images) if pictures is not None else None
        if shared is not None and shared[0].shape == self._img.shape:
            wp.copy(self._img, shared[0])
            return self._camera_ok.assign(np.asarray(shared[1], dtype=np.int32))
        self._camera_ok.assign(upload_pictures(images, self._img, self._img_host, "photometric refinement"))

    # ------------------------------------------------------------------ per P-frame
    def frame_struct(self, covered=None):
        """The ``PhotoFrame`` of this frame's pictures (blurred and differentiated by the stage itself), without depth
        (:meth:`refine` points it at the occlusion renders)."""
        k = _k()
        cfg = self.config
        f = k.PhotoFrame()
        f.lum, f.grad, f.exposure = self._lum, self._grad, self._exposure
        f.depth = f.depth_refined = self._no_depth
        f.use_depth = 0
        f.occlusion_tol = wp.float64(float(cfg.photo.occlusion_tol))
        f.covered = covered if covered is not None else self._no_cover
        f.use_covered = 1 if covered is not None else 0
        f.camera_ok = self._camera_ok
        return f

    def pose_struct(self, gaussians):
        """The ``PhotoPose``: the keyframe pose and ``gaussians``' current one."""
        k = _k()
        p = k.PhotoPose()
        p.key_means, p.key_quats, p.means, p.quats = self._key_means, self._key_quats, gaussians.means, gaussians.quats
        return p

    def refine(
        self, gaussians, images, *, render_depth=None, covered=None, gauss_state=None, pictures=None
    ) -> PhotoStats | None:
        """Refine ``gaussians`` (moved in place) against frame t's decoded train ``images``. ``render_depth``: a
        function ``Gaussians -> [C,Hd,Wd] depth`` (device array, metres) of the train cameras for the occlusion tests
        (None: no test); it renders the codec-updated model before the iterations and the tentatively refined one
        before the guard. ``covered``: [C,H,W] codec block coverage (None: no intra-block test). ``gauss_state``: the
        codec update's per-Gaussian state [N] (kernels/attribution.py), whose still Gaussians are held (None: none).
        ``pictures``: a ``DecodedLuminance`` that may hold ``images`` on the device already (not uploaded again).
        Returns the :class:`PhotoStats` (one small host read), or None before a keyframe with pictures."""
        from .update_stages import guard_photometric, prepare_photometric, refine_photometric

        if not self.ready:
            return None
        if gaussians.count != self._key_means.shape[0]:
            raise ValueError(
                f"photometric refinement: the Gaussians have {gaussians.count} entries, the keyframe had "
                f"{self._key_means.shape[0]}"
            )
        self._upload(images, pictures)
        cfg = self.config
        d = self.device
        frame = self.frame_struct(covered)
        iterations = max(0, int(cfg.photo.iterations))
        prepare_photometric(
            self,
            gaussians,
            frame,
            exposure=bool(cfg.photo.exposure),
            min_samples=int(cfg.photo.min_samples),
            gradient=iterations > 0,
            device=d,
        )
        choices = np.zeros(3, np.int64)
        # coarse to fine: each level refines the pose the one above it chose; the guard alone (-1) has nothing to
        # refine coarse, so it runs on the finest level only, whose refined candidate is the codec fit itself
        for level in self.levels if iterations else self.levels[-1:]:
            self.prepare_level(level, frame)
            if render_depth is not None:
                frame.depth, frame.use_depth = self._current_depth(gaussians, render_depth), 1
            refine_photometric(
                self,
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
                self,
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
            choices += self._choices.numpy()
        self.last = self._frame_guard(gaussians, choices)
        return self.last

    def _current_depth(self, gaussians, render_depth):
        """The current model's depth [C,Hd,Wd] for the occlusion test, kept apart from the renderer's buffer it
        reuses."""
        depth = render_depth(gaussians)
        if self._depth is None or self._depth.shape != depth.shape:
            self._depth = wp.empty_like(depth)
        wp.copy(self._depth, depth)
        return self._depth

    def _tentative_depth(self, level, gaussians, render_depth):
        """The depth [C,Hd,Wd] of the model with every voxel's refined correction of ``level`` applied (a scratch copy
        of the means and quaternions; scales, opacities and colours shared): the guard's occlusion test of that pose."""
        from .update_stages import tentative_photometric

        if self._tentative is None or self._tentative.count != gaussians.count:
            from .gaussians import Gaussians

            self._tentative = Gaussians(
                wp.empty_like(gaussians.means),
                wp.empty_like(gaussians.quats),
                gaussians.log_scales,
                gaussians.opacity_logits,
                gaussians.sh,
            )
        t = self._tentative
        t.log_scales, t.opacity_logits, t.sh = gaussians.log_scales, gaussians.opacity_logits, gaussians.sh
        tentative_photometric(self, level, gaussians, t.means, t.quats, device=self.device)
        return render_depth(t)

    def _frame_guard(self, gaussians, choices: np.ndarray) -> PhotoStats:
        """The per-frame guard on the finest level's totals (its samples at the pictures' own blur): where the chosen
        state is worse than the static keyframe on the train views, every Gaussian goes back to its keyframe pose.
        Returns the frame's :class:`PhotoStats` (``choices``: voxels per choice, summed over the levels)."""
        tot = fixed_sums(self._totals.numpy())[0]
        fell_back = bool(tot[3] > 0 and tot[4] > tot[0])
        if fell_back:
            wp.copy(gaussians.means, self._key_means)
            wp.copy(gaussians.quats, self._key_quats)
        return _photo_stats(tot, float(self._sigma.numpy()[0]), choices, fell_back)

    @property
    def exposure(self) -> np.ndarray:
        """float64 [C, 2]: the last frame's (gain, offset) per train camera of the exposure fit (1, 0 without it)."""
        return self._exposure.numpy().copy()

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
