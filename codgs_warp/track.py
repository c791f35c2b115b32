"""The photometric tracker: each voxel's rigid motion since the keyframe, tracked on the decoded train pictures with a
state that carries across frames (kernels/track.py; ``UpdateConfig.track_*``).

Why: the photometric refinement (codgs_warp/photo.py) corrects the codec fit and is held to it, and the codec's
estimates are biased low. The tracker starts each voxel from the cheapest of its own previous transform at constant
velocity, the codec fit and staying put; solves damped, eigen-truncated Gauss-Newton steps on the samples the current
model's depth shows visible; keeps the result where it beats staying put by the pictures' noise; and moves every
Gaussian of the voxel (those no train view sees too) by the voxel's transform from the keyframe pose.

Per GOP (:meth:`PhotoTracker.set_keyframe`): the voxels of the keyframe means at ``track_scale`` (one host pass, as the
refinement's), reference samples on a ``track_stride`` grid of the train cameras' decoded I-frame pictures, sorted by
voxel so that one thread per voxel reduces its own samples in a fixed order (no float atomics: runs are repeatable on
CUDA too), and the luminance of each sample at every level's blur.

Per P-frame (:meth:`PhotoTracker.track`): the kernel sequence of the launchers below (``track_*``). Test cameras are
never read: the tracker sees only the train rig and the pictures it is handed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from .cameras import CameraRig
from .config import TrackKnobs
from .photo import PhotoStats, keyframe_pictures_ready, photo_voxel_ids

__all__ = ["PhotoTracker", "TrackPictures", "TrackStats", "TrackingStage", "SAMPLE_BYTES"]

SAMPLE_BYTES = 44
"""Bytes of one sample a cost pass reads: point (24), the level's reference (4), camera, voxel, visibility (4 each)
and its bilinear luminance read (4 bytes x 1, the 2 x 2 cell mostly cached)."""


def _k():
    from .kernels import track

    return track


def _kp():
    from .kernels import photo

    return photo


@dataclass(frozen=True)
class TrackStats(PhotoStats):
    """What one frame of tracking did (train views only): :class:`~codgs_warp.photo.PhotoStats` (``voxels_keyframe``:
    voxels that stay put, ``voxels_codec``: took the codec fit (too few samples), ``voxels_refined``: tracked;
    ``psnr_codec`` / ``psnr_refined``: at the start pose / the tracked pose of the tracked voxels), plus the counts
    the device cost follows.

    Attributes:
        voxels: voxels of the GOP.
        voxels_held: voxels the codec left still, held at the keyframe pose at no cost.
        voxels_entered: voxels the solver ran on.
        start_velocity / start_codec / start_still: the entered voxels' start candidate.
        samples_entered: samples of the entered voxels (those the solver reads).
        steps_accepted: Gauss-Newton steps accepted, over all voxels.
        sample_passes: samples read, summed over every cost pass of every voxel.
        bytes_read: ``sample_passes`` x :data:`SAMPLE_BYTES`.
    """

    voxels: int = 0
    voxels_held: int = 0
    voxels_entered: int = 0
    start_velocity: int = 0
    start_codec: int = 0
    start_still: int = 0
    samples_entered: int = 0
    steps_accepted: int = 0
    sample_passes: int = 0
    bytes_read: int = 0


def _psnr(sq: float, n: float) -> float:
    if n <= 0:
        return math.nan
    return math.inf if sq <= 0 else -10.0 * math.log10(sq / n)


def _alloc_voxels(V: int, centers: np.ndarray, gstart: np.ndarray, gorder: np.ndarray, device):
    """The ``TrackVoxels`` of V voxels at the identity."""
    k = _k()
    vox = k.TrackVoxels()
    vox.center = wp.array(centers, dtype=wp.vec3d, device=device)
    vox.gstart = wp.array(gstart.astype(np.int32), dtype=wp.int32, device=device)
    vox.gorder = wp.array(gorder.astype(np.int32), dtype=wp.int32, device=device)
    eye = np.tile(np.eye(3), (V, 1, 1))
    for name in ("rot", "rot_prev", "rot_prev2", "rot_codec"):
        setattr(vox, name, wp.array(eye, dtype=wp.mat33d, device=device))
    for name in ("shift", "shift_prev", "shift_prev2", "shift_codec"):
        setattr(vox, name, wp.zeros(V, dtype=wp.vec3d, device=device))
    for name in ("still", "enter", "choice"):
        setattr(vox, name, wp.zeros(V, dtype=wp.int32, device=device))
    vox.stats = wp.zeros((V, k.TRACK_STATS), dtype=wp.float64, device=device)
    return vox


def sort_samples_by_voxel(gid: np.ndarray, vid: np.ndarray, V: int) -> tuple[np.ndarray, np.ndarray]:
    """(order, start): the slots of the filled samples (``gid`` >= 0) sorted by voxel ``vid``, then by owner
    ``gid`` (each Gaussian's samples a contiguous run), ties in slot order (the order, and so every per-voxel sum, is
    fixed by the keyframe), and the [V + 1] segment starts."""
    gid, vid = np.asarray(gid), np.asarray(vid)
    slots = np.nonzero(gid >= 0)[0]
    order = slots[np.lexsort((slots, gid[slots], vid[slots]))]
    start = np.searchsorted(np.asarray(vid)[order], np.arange(V + 1)).astype(np.int32)
    return order, start


class TrackPictures:
    """The train rig as the photometric kernels read it (float64 ``PhotoRig``, the back-projection) and frame t's
    decoded train pictures on the device (uint8 [C,H,W,3], with the mask of the cameras that have one)."""

    def __init__(self, cameras: CameraRig, device):
        kp = _kp()
        self.device = device
        V = np.asarray(cameras.viewmats, np.float64)
        self._rig_arrays = (
            wp.array(np.asarray(cameras.Ks, np.float64), dtype=wp.mat33d, device=device),
            wp.array(np.ascontiguousarray(V[:, :3, :3]), dtype=wp.mat33d, device=device),
            wp.array(np.ascontiguousarray(V[:, :3, 3]), dtype=wp.vec3d, device=device),
        )
        self.rig = kp.PhotoRig()
        self.rig.K, self.rig.view_R, self.rig.view_t = self._rig_arrays
        self.rig.width, self.rig.height = int(cameras.width), int(cameras.height)
        self.rig.near = wp.float64(0.01)
        c2w = cameras.cam_to_world
        self.backprojection = (
            wp.array(np.linalg.inv(np.asarray(cameras.Ks, np.float64)), dtype=wp.mat33d, device=device),
            wp.array(np.ascontiguousarray(c2w[:, :3, :3]), dtype=wp.mat33d, device=device),
            wp.array(np.ascontiguousarray(c2w[:, :3, 3]), dtype=wp.vec3d, device=device),
        )
        """(K^-1, camera->world rotation, camera centre) [C] of the train rig (float64)."""
        C, H, W = len(cameras), int(cameras.height), int(cameras.width)
        self.images = wp.zeros((C, H, W, 3), dtype=wp.uint8, device=device)
        """uint8 [C,H,W,3]: the last uploaded pictures."""
        pinned = device.is_cuda
        self._host = wp.zeros((C, H, W, 3), dtype=wp.uint8, device="cpu", pinned=True) if pinned else None
        self.camera_ok = wp.ones(C, dtype=wp.int32, device=device)
        """int32 [C]: 1 where the last upload had camera c's picture."""
        self._tmp = wp.zeros((C, H, W), dtype=wp.float32, device=device)

    def upload(self, images, pictures=None) -> None:
        """Frame t's decoded train ``images`` (uint8 [H,W,3] RGB per camera, None: a camera that sits out) to the
        device, copied from ``pictures`` (a ``DecodedLuminance``) where it holds them already. ValueError where no
        camera has a picture or a picture's shape is not the rig's."""
        from .update_state import upload_pictures

        if len(images) == self.images.shape[0] and all(im is None for im in images):
            raise ValueError(
                "photometric tracker: no camera has a decoded picture (open the reader with images: "
                "MultiViewReader(with_images=True))"
            )
        shared = pictures.uploaded(images) if pictures is not None else None
        if shared is not None and shared[0].shape == self.images.shape:
            wp.copy(self.images, shared[0])
            self.camera_ok.assign(np.asarray(shared[1], dtype=np.int32))
            return
        self.camera_ok.assign(upload_pictures(images, self.images, self._host, "photometric tracker"))

    def blurred(self, lum, radius: int, out=None):
        """``lum`` [C,H,W] under a separable tent blur of ``radius`` pixels (into ``out``, or a new array)."""
        kp = _kp()
        out = wp.zeros(lum.shape, dtype=wp.float32, device=self.device) if out is None else out
        wp.launch(kp.blur_tent, dim=lum.shape, inputs=[lum, int(radius), 0], outputs=[self._tmp], device=self.device)
        wp.launch(kp.blur_tent, dim=lum.shape, inputs=[self._tmp, int(radius), 1], outputs=[out], device=self.device)
        return out


class PhotoTracker:
    """Per-voxel photometric tracking of the Gaussians against the decoded train pictures.

    Args:
        config: the :class:`~codgs_warp.config.UpdateConfig` (its ``track_*`` fields).
        cameras: the train rig (the pictures come in its order).
        device: Warp device.
    """

    def __init__(self, config, cameras: CameraRig, device):
        self.config, self.cameras, self.device = config, cameras, device
        self.pictures = TrackPictures(cameras, device)
        """Frame t's decoded train pictures on the device and the rig as the kernels read it."""
        self.rig = self.pictures.rig
        C, H, W = len(cameras), int(cameras.height), int(cameras.width)
        L = int(config.track_levels)
        self.blur = [2 ** (L - 1 - lev) if lev < L - 1 else 0 for lev in range(L)]
        """Each level's tent-blur radius, pixels, coarse to fine (0: the finest, the pictures' own 3 x 3 blur)."""
        self._lum = [wp.zeros((C, H, W), dtype=wp.float32, device=device) for _ in range(L)]
        self._grad = [wp.zeros((C, H, W), dtype=wp.vec2, device=device) for _ in range(L)]
        kp = _kp()
        self._hist = wp.zeros(kp.HIST_BINS, dtype=wp.int32, device=device)
        self._hist_all = wp.zeros(kp.HIST_BINS, dtype=wp.int32, device=device)
        self._sigma = wp.zeros(1, dtype=wp.float64, device=device)
        self.ready = False
        """True once a keyframe with its pictures set the reference samples (:meth:`set_keyframe`)."""
        self.warned = False
        self.last: TrackStats | None = None

    # ------------------------------------------------------------------ per GOP
    def set_keyframe(
        self, gaussians, images, key_depth, key_alpha, key_id, *, reference, scale_m, alpha_threshold, near
    ) -> None:
        """The GOP's voxels (cells of ``scale_m`` metres centred on ``reference`` [3]) and reference samples from the
        keyframe ``gaussians``, its decoded train ``images`` (uint8 [H,W,3] RGB per train camera) and its depth /
        alpha / owner maps ([C,Hd,Wd] device arrays); the tracker's state starts at the identity."""
        kp = _kp()
        d = self.device
        ph = self.pictures
        means = gaussians.means_numpy().astype(np.float64)
        size = float(scale_m)
        vid_g, V = photo_voxel_ids(means, np.asarray(reference, np.float64) - 0.5 * size, size)
        self.scale_m, self.num_voxels = size, V
        self.gauss_vid = wp.array(vid_g, dtype=wp.int32, device=d)
        self._key_means, self._key_quats = wp.clone(gaussians.means), wp.clone(gaussians.quats)
        self.stay = wp.zeros(max(gaussians.count, 1), dtype=wp.int32, device=d)
        self._codec_means, self._codec_quats = wp.clone(gaussians.means), wp.clone(gaussians.quats)
        """int32 [N]: 1 where a Gaussian stayed put this frame by its own samples (``track_attribution``)."""
        ph.rig.near = wp.float64(float(near))
        ph.upload(images)
        key_lum = wp.zeros(self._lum[0].shape, dtype=wp.float32, device=d)
        wp.launch(kp.blur_luminance, dim=key_lum.shape, inputs=[ph.images], outputs=[key_lum], device=d)
        s = int(self.config.track_stride)
        C, H, W = key_lum.shape
        Hs, Ws = (H + s - 1) // s, (W + s - 1) // s
        P = C * Hs * Ws
        point, ref = wp.zeros(P, dtype=wp.vec3d, device=d), wp.zeros(P, dtype=wp.float32, device=d)
        gid, vid, cam = (wp.full(P, -1, dtype=wp.int32, device=d) for _ in range(3))
        Hd, Wd = key_depth.shape[1], key_depth.shape[2]
        edge = float(self.config.track_edge_tol or 0.0)
        wp.launch(
            kp.build_photo_samples,
            dim=(C, Hs, Ws),
            inputs=[key_lum, key_depth, key_alpha, key_id, wp.vec2d(Wd / W, Hd / H), s, float(alpha_threshold)]
            + [*ph.backprojection, self.gauss_vid, edge],
            outputs=[point, ref, gid, vid, cam],
            device=d,
        )
        refs = [ref.numpy() if b == 0 else self._level_reference(key_lum, b, gid, (C, Hs, Ws)) for b in self.blur]
        self._set_samples(point.numpy(), np.stack(refs), gid.numpy(), vid.numpy(), cam.numpy(), means, vid_g, V)
        self.ready = True

    def _level_reference(self, key_lum, radius: int, gid, grid) -> np.ndarray:
        """The keyframe luminance of every sample slot at a coarse level's tent blur of ``radius`` pixels."""
        kp = _kp()
        blurred = self.pictures.blurred(key_lum, radius)
        out = wp.zeros(int(gid.shape[0]), dtype=wp.float32, device=self.device)
        wp.launch(
            kp.sample_reference_luminance,
            dim=grid,
            inputs=[blurred, int(self.config.track_stride), gid],
            outputs=[out],
            device=self.device,
        )
        return out.numpy()

    def _set_samples(self, point, refs, gid, vid, cam, means, vid_g, V) -> None:
        """The device samples sorted by voxel, and the voxels (centroids, Gaussians by voxel) at the identity."""
        k = _k()
        d = self.device
        order, start = sort_samples_by_voxel(gid, vid, V)
        sm = k.TrackSamples()
        sm.point = wp.array(point[order], dtype=wp.vec3d, device=d)
        sm.ref = wp.array(np.ascontiguousarray(refs[:, order]), dtype=wp.float32, device=d)
        sm.gid = wp.array(gid[order], dtype=wp.int32, device=d)
        sm.vid = wp.array(vid[order], dtype=wp.int32, device=d)
        sm.cam = wp.array(cam[order], dtype=wp.int32, device=d)
        sm.visible = wp.ones(len(order), dtype=wp.int32, device=d)
        sm.start = wp.array(start, dtype=wp.int32, device=d)
        self.samples, self.num_samples = sm, int(len(order))
        ok = vid_g >= 0
        gorder = np.nonzero(ok)[0][np.argsort(vid_g[ok], kind="stable")]
        gstart = np.searchsorted(vid_g[gorder], np.arange(V + 1))
        cnt = np.maximum(np.diff(gstart), 1)[:, None]
        centers = np.stack([np.bincount(vid_g[ok], means[ok, a], V) for a in range(3)], 1) / cnt
        self.voxels = _alloc_voxels(max(V, 1), centers if V else np.zeros((1, 3)), gstart, gorder, d)

    @property
    def samples_per_observation(self) -> float:
        """Reference samples that count as one independent observation: ``photo_correlation_px / track_stride^2``, at
        least 1 (neighbouring samples share the pictures' blur)."""
        return max(1.0, float(self.config.photo_correlation_px) / float(self.config.track_stride) ** 2)

    # ------------------------------------------------------------------ per P-frame
    def frame_struct(self, level: int, use_visible: bool):
        """The ``TrackFrame`` of ``level`` (0 coarsest; -1 the finest) of this frame's pictures."""
        k = _k()
        level = level % len(self.blur)
        f = k.TrackFrame()
        f.lum, f.grad, f.camera_ok = self._lum[level], self._grad[level], self.pictures.camera_ok
        f.level = level
        f.huber = wp.float64(self._huber)
        f.use_visible = 1 if use_visible else 0
        return f

    def track(self, gaussians, images, *, render_depth=None, pictures=None) -> TrackStats | None:
        """Track ``gaussians`` (the codec update's pose in, the tracked pose out, in place) on frame t's decoded train
        ``images``. ``render_depth``: ``Gaussians -> [C,Hd,Wd]`` depth (metres) of the train cameras for the occlusion
        test (None: none). ``pictures``: a ``DecodedLuminance`` that may hold ``images`` on the device already.
        Returns the :class:`TrackStats` (one small host read), or None before a keyframe with pictures."""
        if not self.ready:
            return None
        if gaussians.count != self._key_means.shape[0]:
            raise ValueError(
                f"photometric tracker: the Gaussians have {gaussians.count} entries, the keyframe had "
                f"{self._key_means.shape[0]}"
            )
        self.pictures.upload(images, pictures)
        track_prepare(self, gaussians, device=self.device)
        track_start_pose(self, gaussians, render_depth, device=self.device)
        for level in range(len(self.blur)):
            track_solve(self, level, device=self.device)
        track_guard(self, device=self.device)
        self.last = track_finish(self, gaussians, device=self.device)
        return self.last


def track_prepare(tracker: PhotoTracker, gaussians, *, device) -> None:
    """Stage ``photo`` (tracker), first: every level's luminance of frame t and its gradient, the codec fit as a
    voxel transform (kernels/track.py ``track_codec_fit``), and the pictures' noise from the residual of the still
    voxels' samples at the keyframe pose; the Huber scale is ``track_huber`` x that noise (one host read)."""
    k, kp = _k(), _kp()
    t = tracker
    ph = t.pictures
    shape = t._lum[0].shape
    for lev, radius in enumerate(t.blur):
        wp.launch(kp.blur_luminance, dim=shape, inputs=[ph.images], outputs=[t._lum[lev]], device=device)
        if radius:
            ph.blurred(t._lum[lev], radius, out=t._lum[lev])
        wp.launch(kp.luminance_gradient, dim=shape, inputs=[t._lum[lev]], outputs=[t._grad[lev]], device=device)
    if gaussians.count:
        wp.launch(
            k.track_codec_fit,
            dim=t.num_voxels,
            inputs=[t.voxels, t._key_means, t._key_quats, gaussians.means, gaussians.quats],
            device=device,
        )
    wp.copy(t._codec_means, gaussians.means)
    wp.copy(t._codec_quats, gaussians.quats)
    t.stay.zero_()
    t._hist.zero_()
    t._hist_all.zero_()
    t._huber = 1.0
    n = (t.num_samples + k.NOISE_SUBSAMPLE - 1) // k.NOISE_SUBSAMPLE
    wp.launch(
        k.track_noise_histogram,
        dim=n,
        inputs=[t.samples, t.rig, t.frame_struct(-1, False), t.voxels, t._hist, t._hist_all],
        device=device,
    )
    wp.launch(kp.noise_from_histogram, dim=1, inputs=[t._hist, t._hist_all, 256], outputs=[t._sigma], device=device)
    t.sigma = float(t._sigma.numpy()[0])
    t._huber = float(t.config.track_huber) * t.sigma


def track_start_pose(tracker: PhotoTracker, gaussians, render_depth, *, device) -> None:
    """Stage ``photo`` (tracker): each voxel's start candidate (``track_start``), the model moved there and, with
    ``render_depth``, its depth render and each sample's occlusion test (``track_visibility``)."""
    k = _k()
    t = tracker
    cfg = t.config
    t.voxels.stats.zero_()
    wp.launch(
        k.track_start,
        dim=t.num_voxels,
        inputs=[t.samples, t.rig, t.frame_struct(-1, False), t.voxels, int(cfg.track_hold), int(cfg.track_velocity)]
        + [int(cfg.track_min_samples), wp.float64(t.scale_m)],
        device=device,
    )
    t._use_visible = render_depth is not None
    if render_depth is None:
        return
    wp.launch(
        k.track_apply,
        dim=gaussians.count,
        inputs=[t.gauss_vid, t.voxels, t._key_means, t._key_quats, t.stay, t._codec_means, t._codec_quats]
        + [gaussians.means, gaussians.quats, int(t.config.track_compose)],
        device=device,
    )
    depth = render_depth(gaussians)
    if t.num_samples:
        wp.launch(
            k.track_visibility,
            dim=t.num_samples,
            inputs=[t.samples, t.rig, t.voxels, depth, wp.float64(float(cfg.track_occlusion_tol))],
            device=device,
        )


def track_solve(tracker: PhotoTracker, level: int, *, device) -> None:
    """Stage ``photo`` (tracker), per level coarse to fine: ``track_iterations`` damped, eigen-truncated Gauss-Newton
    steps per entered voxel (kernels/track.py ``track_solve``)."""
    k = _k()
    t = tracker
    cfg = t.config
    wp.launch(
        k.track_solve,
        dim=t.num_voxels,
        inputs=[t.samples, t.rig, t.frame_struct(level, t._use_visible), t.voxels, int(cfg.track_iterations)]
        + [wp.float64(1.0e-3), wp.float64(float(cfg.track_weak)), wp.float64(float(cfg.track_quiet))]
        + [wp.float64(0.5 * t.sigma**2), wp.float64(t.scale_m), wp.float64(0.2)],
        device=device,
    )


def track_guard(tracker: PhotoTracker, *, device) -> None:
    """Stage ``photo`` (tracker): per entered voxel, the tracked pose or staying put by the noise margin
    (``track_margin``, kernels/track.py ``track_guard``) on the finest level; with ``track_attribution``, per
    Gaussian of a tracked voxel, staying put where its own samples say so (``track_attribute``)."""
    k = _k()
    t = tracker
    wp.launch(
        k.track_guard,
        dim=t.num_voxels,
        inputs=[t.samples, t.rig, t.frame_struct(-1, t._use_visible), t.voxels, t._sigma]
        + [wp.float64(float(t.config.track_margin)), wp.float64(t.samples_per_observation)]
        + [wp.float64(float(t.config.track_f)), wp.float64(t.scale_m)],
        device=device,
    )
    if t.config.track_attribution:
        wp.launch(
            k.track_attribute,
            dim=t.num_voxels,
            inputs=[t.samples, t.rig, t.frame_struct(-1, t._use_visible), t.voxels, t.stay],
            device=device,
        )


def track_finish(tracker: PhotoTracker, gaussians, *, device) -> TrackStats:
    """Stage ``photo`` (tracker), last: the Gaussians moved by their voxels' choice, the per-frame guard (where the
    kept poses are worse than staying put on the train views' samples, every Gaussian goes back to its keyframe pose
    and the state restarts at the identity), and the state shifted (``track_commit``). Returns the frame's
    :class:`TrackStats` (one host read of the per-voxel statistics, summed in a fixed order)."""
    k = _k()
    t = tracker
    wp.launch(
        k.track_apply,
        dim=gaussians.count,
        inputs=[t.gauss_vid, t.voxels, t._key_means, t._key_quats, t.stay, t._codec_means, t._codec_quats]
        + [gaussians.means, gaussians.quats, int(t.config.track_compose)],
        device=device,
    )
    V = t.num_voxels
    st = t.voxels.stats.numpy()[:V]
    choice = t.voxels.choice.numpy()[:V]
    still = t.voxels.still.numpy()[:V]
    enter = t.voxels.enter.numpy()[:V].astype(bool)
    n, sq_static, sq_kept = float(st[:, 0].sum()), float(st[:, 2].sum()), float(st[:, 3].sum())
    fell_back = bool(n > 0 and sq_kept > sq_static)
    if fell_back:
        wp.copy(gaussians.means, t._key_means)
        wp.copy(gaussians.quats, t._key_quats)
    wp.launch(k.track_commit, dim=max(V, 1), inputs=[t.voxels, int(fell_back)], device=device)
    seg = np.diff(t.samples.start.numpy())[:V]
    passes = int((st[:, 7] * seg).sum())
    tracked = choice == 2
    start = st[:, 4]
    return TrackStats(
        sigma=t.sigma,
        samples=int(n),
        voxels_keyframe=int((choice == 0).sum()),
        voxels_codec=int((choice == 1).sum()),
        voxels_refined=int(tracked.sum()),
        psnr_static=_psnr(sq_static, n),
        psnr_codec=math.nan,
        psnr_refined=_psnr(float(st[tracked, 3].sum()), float(st[tracked, 0].sum())),
        psnr_chosen=_psnr(sq_kept, n),
        fell_back=fell_back,
        voxels=V,
        voxels_held=int((still != 0).sum()) if t.config.track_hold else 0,
        voxels_entered=int(enter.sum()),
        start_velocity=int((enter & (start == 0)).sum()),
        start_codec=int((enter & (start == 1)).sum()),
        start_still=int((enter & (start == 2)).sum()),
        samples_entered=int(seg[enter].sum()),
        steps_accepted=int(st[:, 5].sum()),
        sample_passes=passes,
        bytes_read=passes * SAMPLE_BYTES,
    )


class TrackingStage:
    """The photometric tracker (:class:`PhotoTracker`, kernels/track.py) as a refinement stage any strategy runs
    after its fit (``update_strategies.REFINEMENT_STAGES``): its reference samples from each keyframe's decoded train
    pictures, then per P-frame the codec-updated Gaussians tracked on frame t's pictures (``UpdateConfig.track_*``)."""

    FIELDS = tuple(f.name for f in fields(TrackKnobs))
    """The configuration fields the stage reads."""
    needs_keyframe_maps = True
    reads_pictures = True

    @staticmethod
    def enabled(config) -> bool:
        """Whether ``config`` turns the tracker on (``track_iterations`` > 0)."""
        return config.track_iterations > 0

    def __init__(self, config, cameras: CameraRig, device):
        self.config, self.cameras, self.device = config, cameras, device
        self.tracker = None  # created by the first keyframe
        self.warned = False

    def start_gop(self, gaussians, images, strategy) -> None:
        """The tracker's voxels and reference samples of this GOP from ``images`` at the strategy's keyframe maps;
        without pictures it stays off for the GOP (warned once)."""
        if self.tracker is None:
            self.tracker = PhotoTracker(self.config, self.cameras, self.device)
        if not keyframe_pictures_ready(self.tracker, images, "photometric tracker"):
            return
        key, sc = strategy.key, strategy.scales
        self.tracker.set_keyframe(
            gaussians,
            images,
            key.depth,
            key.alpha,
            key.id,
            reference=sc.reference,
            scale_m=self.config.track_scale * sc.length_scale,
            alpha_threshold=self.config.alpha_threshold,
            near=strategy.depth.near,
        )

    def run(self, gaussians, motions, stats, strategy, *, coverage: bool = True):
        """Stage ``photo``: the tracker on the codec-updated ``gaussians`` with frame t's decoded train pictures
        (``motions[c].image``) and the occlusion test on depth renders of the strategy's rig. Returns ``stats`` with
        its ``photo`` field set (unchanged where the tracker is not ready)."""
        from dataclasses import replace

        from .stages import UPDATE_STAGES, StageTimer

        PHOTO = UPDATE_STAGES[-1]

        timer = StageTimer(self.device, strategy.timing)
        tr = self.tracker
        if tr is None or not tr.ready:
            return stats
        images = [getattr(m, "image", None) for m in motions]

        def render(g):
            return strategy.depth.render(g).depth

        shared = strategy.pictures if coverage else None
        ts = tr.track(gaussians, images, render_depth=render if self.config.track_occlusion else None, pictures=shared)
        timer.mark(PHOTO)
        if strategy.timing:
            strategy.stage_ms[PHOTO] = timer.ms[PHOTO]
        return replace(stats, photo=ts)
