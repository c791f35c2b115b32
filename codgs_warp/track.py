"""The photometric tracker: each voxel's rigid motion since the keyframe, tracked on the decoded train pictures with a
state that carries across frames (kernels/track.py; ``UpdateConfig.track_*``).

Why: the photometric refinement (codgs_warp/photo.py) corrects the codec fit and is held to it, and the codec's
estimates are biased low. The tracker starts each voxel from the cheapest of its own previous transform at constant
velocity, the codec fit and staying put; solves damped, eigen-truncated Gauss-Newton steps on the samples the current
model's depth shows visible; keeps the result where it beats staying put by the pictures' noise; and moves every
Gaussian of the voxel (those no train view sees too) by the voxel's transform from the keyframe pose.

:class:`PhotoTracker` is the stage (``update_strategies.REFINEMENT_STAGES``) and its solver; its state is declared in
:mod:`codgs_warp.update_state` (:class:`~codgs_warp.update_state.TrackBuffers` per frame,
:class:`~codgs_warp.update_state.TrackKeyframe` per GOP) and the launchers below (``track_*``) take those groups and
scalars only.

Per GOP (:meth:`PhotoTracker.set_keyframe`): the voxels of the keyframe means at ``track_scale`` (one host pass, as the
refinement's), reference samples on a ``track_stride`` grid of the train cameras' decoded I-frame pictures, sorted by
voxel and cut into chunks of contiguous samples (``TRACK_CHUNK``): every pass gives a chunk a thread, which sums its
samples in order and adds them to its voxel's sums in fixed point (no float atomics: runs are repeatable on CUDA too),
and the luminance of each sample at every level's blur.

Per P-frame (:meth:`PhotoTracker.track`): the kernel sequence of the launchers below (``track_*``). Once the codec fit
is known, :func:`track_schedule` lists on the device the chunks of the voxels that can enter (those the codec moved;
kernels/track_schedule.py), and every chunk pass of the frame launches over that list rather than over the GOP's
whole table; the occlusion test reads the model's depth at the pixels it tests only (:class:`DepthProbe`), and a
frame where no voxel can enter runs no step, render or guard. Test cameras are never read: the tracker sees only the
train rig and the pictures it is handed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from .cameras import CameraRig
from .config import flat_names
from .kernels import photo as k_photo
from .kernels import track as k_track
from .kernels import track_schedule as k_schedule
from .photo import DepthProbe, PhotoStats, depth_probe, frame_pictures, keyframe_pictures_ready, reference_samples
from .stages import UPDATE_STAGES, StageTimer
from .update_stages import NOISE_MIN_SAMPLES, blur_tent
from .update_state import (
    DeviceRig,
    FrameInput,
    PictureBuffers,
    TrackBuffers,
    TrackKeyframe,
    photo_voxel_ids,
    sort_samples_by_voxel,
)

__all__ = ["PhotoTracker", "TrackStats", "SAMPLE_BYTES", "sort_samples_by_voxel"]

SAMPLE_BYTES = 44
"""Bytes of one sample a cost pass reads: point (24), the level's reference (4), camera, voxel, visibility (4 each)
and its bilinear luminance read (4 bytes x 1, the 2 x 2 cell mostly cached)."""

PHOTO = UPDATE_STAGES[-1]
"""The ``stage_ms`` key of the refinement stages (the registry's last update stage)."""

SOLVE_DAMPING = 1.0e-3
"""The initial Levenberg-Marquardt damping of ``track_solve`` (kernels/track.py ``track_solve_update``), a fraction of
the mean eigenvalue."""

SOLVE_MAX_ANGLE = 0.2
"""The largest rotation of one ``track_solve`` step, radians (the translation's: half a voxel)."""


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
        sample_passes: samples read, summed over every cost pass of every voxel (a three-pose pass counts three).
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


class PhotoTracker:
    """Per-voxel photometric tracking of the Gaussians against the decoded train pictures, and the refinement stage
    any strategy runs after its fit (``update_strategies.REFINEMENT_STAGES``): its reference samples from each
    keyframe's decoded train pictures (:meth:`start_gop`), then per P-frame the codec-updated Gaussians tracked on
    frame t's pictures (:meth:`run`, ``UpdateConfig.track_*``).

    State: :attr:`buffers` (:class:`~codgs_warp.update_state.TrackBuffers`, per frame), :attr:`key`
    (:class:`~codgs_warp.update_state.TrackKeyframe`, per GOP; None before a keyframe), :attr:`rig` (the ``PhotoRig``
    at the keyframe's near plane).

    Args:
        config: the :class:`~codgs_warp.config.UpdateConfig` (its ``track_*`` fields).
        cameras: the train rig (the pictures come in its order).
        device: Warp device.
        rig: the rig on the device (:class:`~codgs_warp.update_state.DeviceRig`; None: uploaded here).
        pictures: the :class:`~codgs_warp.update_state.PictureBuffers` that :meth:`track` uploads host pictures to
            (None: its own; the front shares its one, which its :class:`~codgs_warp.update_state.FrameInput` fills).
    """

    FIELDS = flat_names("track")
    """The configuration fields the stage reads."""
    needs_keyframe_maps = True
    reads_pictures = True

    @staticmethod
    def enabled(config) -> bool:
        """Whether ``config`` turns the tracker on (``track_iterations`` > 0)."""
        return config.track.iterations > 0

    def __init__(self, config, cameras: CameraRig, device, *, rig: DeviceRig | None = None, pictures=None):
        self.config, self.cameras, self.device = config, cameras, device
        C, H, W = len(cameras), cameras.height, cameras.width
        self.device_rig = rig if rig is not None else DeviceRig(cameras, device)
        self.pictures = pictures if pictures is not None else PictureBuffers(C, H, W, device)
        self.buffers = TrackBuffers(C, H, W, int(config.track.levels), device)
        self.rig = None
        """The ``PhotoRig`` of the train rig at the keyframe's near plane (:meth:`set_keyframe`)."""
        self.key: TrackKeyframe | None = None
        self.ready = False
        """True once a keyframe with its pictures set the reference samples (:meth:`set_keyframe`)."""
        self.warned = False
        """Whether a keyframe without pictures was warned about (once per run)."""
        self.last: TrackStats | None = None

    # ------------------------------------------------------------------ the stage
    def start_gop(self, gaussians, frame: FrameInput, strategy) -> None:
        """The tracker's voxels and reference samples of this GOP from the keyframe ``frame``'s pictures at the
        strategy's keyframe maps; without pictures it stays off for the GOP (warned once)."""
        if not keyframe_pictures_ready(self, frame, "photometric tracker"):
            return
        key, sc = strategy.key, strategy.scales
        self.set_keyframe(
            gaussians,
            None,
            key.depth,
            key.alpha,
            key.id,
            reference=sc.reference,
            scale_m=self.config.track.scale * sc.length_scale,
            alpha_threshold=self.config.lift.alpha_threshold,
            near=frame.near,
            frame=frame,
        )

    def run(self, gaussians, frame: FrameInput, stats, strategy):
        """Stage ``photo``: the tracker on the codec-updated ``gaussians`` with ``frame``'s decoded train pictures and
        the occlusion test on depth renders of the strategy's rig. Returns ``stats`` with its ``photo`` field set
        (unchanged where the tracker is not ready)."""
        timer = StageTimer(self.device, strategy.timing)
        if not self.ready:
            return stats

        probe = depth_probe(strategy.depth) if self.config.track.occlusion else None
        ts = self.track(gaussians, frame.images, render_depth=probe, frame=frame)
        timer.mark(PHOTO)
        if strategy.timing:
            strategy.stage_ms[PHOTO] = timer.ms[PHOTO]
        return replace(stats, photo=ts)

    # ------------------------------------------------------------------ per GOP
    def set_keyframe(
        self, gaussians, images, key_depth, key_alpha, key_id, *, reference, scale_m, alpha_threshold, near, frame=None
    ) -> None:
        """The GOP's voxels (cells of ``scale_m`` metres centred on ``reference`` [3]) and reference samples from the
        keyframe ``gaussians``, its decoded train ``images`` (uint8 [H,W,3] RGB per train camera; or the pictures and
        the means read back of the keyframe ``frame``, a :class:`~codgs_warp.update_state.FrameInput`) and its depth /
        alpha / owner maps ([C,Hd,Wd] device arrays); the tracker's state starts at the identity. ``near``: the near
        plane of the photometric projection, metres."""
        d, b = self.device, self.buffers
        if frame is not None and frame.means is not None:
            means = frame.means
        else:
            means = gaussians.means_numpy().astype(np.float64)
        size = float(scale_m)
        vid_g, V = photo_voxel_ids(means, np.asarray(reference, np.float64) - 0.5 * size, size)
        self.key = key = TrackKeyframe(gaussians, vid_g, V, size, d)
        self.rig = self.device_rig.photo_value(near)
        pictures = frame_pictures(self.pictures, images, frame, "photometric tracker")
        key_lum = wp.zeros(b.shape, dtype=wp.float32, device=d)
        wp.launch(k_photo.blur_luminance, dim=key_lum.shape, inputs=[pictures.img], outputs=[key_lum], device=d)
        point, ref, gid, vid, cam, grid = reference_samples(
            key_lum,
            key_depth,
            key_alpha,
            key_id,
            stride=int(self.config.track.stride),
            alpha_threshold=alpha_threshold,
            rig=self.device_rig,
            gauss_vid=key.gauss_vid,
            edge_tol=float(self.config.track.edge_tol or 0.0),
            device=d,
        )
        refs = [ref.numpy() if r == 0 else self._level_reference(key_lum, r, gid, grid) for r in b.blur]
        key.set_samples(point.numpy(), np.stack(refs), gid.numpy(), vid.numpy(), cam.numpy(), means, vid_g)
        if self.config.track.unseen == "follow":
            self._set_donors(means, vid_g, np.asarray(reference, np.float64) - 0.5 * size, size)
        self.ready = True

    def _set_donors(self, means: np.ndarray, vid_g: np.ndarray, origin: np.ndarray, size: float) -> None:
        """``key.donor`` (``track_unseen="follow"``): per voxel without samples, its nearest neighbour with samples
        (:func:`unseen_donors` on the cells of the keyframe ``means`` [N, 3], metres, on the grid at ``origin`` [3] of
        cell ``size``, metres)."""
        key = self.key
        V = key.num_voxels
        ok = vid_g >= 0
        cells = np.zeros((max(V, 1), 3), np.int64)
        cells[vid_g[ok]] = np.floor((np.asarray(means, np.float64)[ok] - origin) / size).astype(np.int64)
        counts = np.diff(key.samples.start.numpy())[:V]
        centers = key.voxels.center.numpy()[:V]
        donor = unseen_donors(cells[:V], centers, counts) if V else np.full(1, -1, np.int32)
        key.donor = wp.array(donor, dtype=wp.int32, device=self.device)

    def _level_reference(self, key_lum, radius: int, gid, grid) -> np.ndarray:
        """The keyframe luminance of every sample slot at a coarse level's tent blur of ``radius`` pixels."""
        d, b = self.device, self.buffers
        blurred = wp.zeros(key_lum.shape, dtype=wp.float32, device=d)
        blur_tent(key_lum, radius, b.blur_tmp, blurred, device=d)
        out = wp.zeros(int(gid.shape[0]), dtype=wp.float32, device=d)
        wp.launch(
            k_photo.sample_reference_luminance,
            dim=grid,
            inputs=[blurred, int(self.config.track.stride), gid],
            outputs=[out],
            device=d,
        )
        return out.numpy()

    @property
    def blur(self) -> list[int]:
        """Each level's tent-blur radius, pixels, coarse to fine (0: the finest, the pictures' own 3 x 3 blur)."""
        return self.buffers.blur

    @property
    def samples_per_observation(self) -> float:
        """Reference samples that count as one independent observation: ``photo_correlation_px / track_stride^2``, at
        least 1 (neighbouring samples share the pictures' blur)."""
        return max(1.0, float(self.config.photo.correlation_px) / float(self.config.track.stride) ** 2)

    @property
    def num_voxels(self) -> int:
        """V, the voxels of the GOP (0 before a keyframe)."""
        return self.key.num_voxels if self.key is not None else 0

    @property
    def num_samples(self) -> int:
        """P, the reference samples of the GOP (0 before a keyframe)."""
        return self.key.num_samples if self.key is not None else 0

    @property
    def voxels(self):
        """The GOP's ``TrackVoxels`` (None before a keyframe)."""
        return self.key.voxels if self.key is not None else None

    @property
    def samples(self):
        """The GOP's ``TrackSamples``, sorted by voxel (None before a keyframe)."""
        return self.key.samples if self.key is not None else None

    @property
    def stay(self):
        """int32 [N]: 1 where a Gaussian stayed put this frame by its own samples (``track_attribution``)."""
        return self.key.stay if self.key is not None else None

    @property
    def gauss_vid(self):
        """int32 [N]: the voxel of every Gaussian's keyframe mean (-1: none; None before a keyframe)."""
        return self.key.gauss_vid if self.key is not None else None

    # ------------------------------------------------------------------ per P-frame
    def track(self, gaussians, images, *, render_depth=None, frame: FrameInput | None = None) -> TrackStats | None:
        """Track ``gaussians`` (the codec update's pose in, the tracked pose out, in place) on frame t's decoded train
        ``images``. ``render_depth``: ``Gaussians -> [C,Hd,Wd]`` depth (metres) of the train cameras for the occlusion
        test, or a :class:`DepthProbe` (the same test on the depth at the pixels it reads; None: no test). ``frame``:
        the front's :class:`~codgs_warp.update_state.FrameInput`, whose pictures are on the device already (``images``
        is then not read).
        Returns the :class:`TrackStats` (one small host read), or None before a keyframe with pictures."""
        if not self.ready:
            return None
        if gaussians.count != self.key.means.shape[0]:
            raise ValueError(
                f"photometric tracker: the Gaussians have {gaussians.count} entries, the keyframe had "
                f"{self.key.means.shape[0]}"
            )
        pictures = frame_pictures(self.pictures, images, frame, "photometric tracker")
        cfg, d, b, key, rig = self.config, self.device, self.buffers, self.key, self.rig
        b.camera_ok = pictures.camera_ok
        b.huber = 1.0  # the noise pass measures the residuals without a Huber scale
        track_prepare(b, key, rig, pictures.img, gaussians, device=d)
        listed = track_schedule(b, key, pictures.img, hold=bool(cfg.track.hold), device=d)
        b.huber = float(cfg.track.huber) * b.sigma_value
        b.use_visible = render_depth is not None
        track_start_pose(
            b,
            key,
            rig,
            gaussians,
            render_depth,
            hold=bool(cfg.track.hold),
            velocity=bool(cfg.track.velocity),
            min_samples=int(cfg.track.min_samples),
            few=cfg.track.few == "guard",
            margin=float(cfg.track.margin),
            compose=bool(cfg.track.compose),
            occlusion_tol=float(cfg.track.occlusion_tol),
            device=d,
        )
        for level in range(len(b.blur) if listed else 0):  # no voxel can enter: no step, no guard (no voxel has one)
            track_solve(
                b,
                key,
                rig,
                level,
                iterations=int(cfg.track.iterations),
                weak=float(cfg.track.weak),
                quiet=float(cfg.track.quiet),
                device=d,
            )
        self._decide()
        self.last = track_finish(
            b, key, gaussians, compose=bool(self.config.track.compose), hold=bool(self.config.track.hold), device=d
        )
        return self.last

    def _decide(self) -> None:
        """Each voxel's choice after the solve: the guard's for the entered voxels (``track_guard``, with the
        attribution per Gaussian) and, with ``track_unseen="follow"``, that of the voxels without samples
        (``track_follow``)."""
        cfg = self.config.track
        track_guard(
            self.buffers,
            self.key,
            self.rig,
            margin=float(cfg.margin),
            samples_per_obs=self.samples_per_observation,
            f_ratio=float(cfg.f),
            beat_codec=bool(cfg.beat_codec),
            attribution=bool(cfg.attribution),
            device=self.device,
        )
        if cfg.unseen == "follow":
            track_follow(self.key, hold=bool(cfg.hold), device=self.device)


def track_luminance(buffers: TrackBuffers, img, level: int, *, device) -> None:
    """Level ``level``'s luminance of frame t (``img``, uint8 [C, H, W, 3] RGB) into ``buffers.lum[level]``: the
    pictures' 3 x 3 blur, then the level's tent blur."""
    b = buffers
    wp.launch(k_photo.blur_luminance, dim=b.lum[level].shape, inputs=[img], outputs=[b.lum[level]], device=device)
    if b.blur[level]:
        blur_tent(b.lum[level], b.blur[level], b.blur_tmp, b.lum[level], device=device)


def track_level_pictures(buffers: TrackBuffers, img, *, device) -> None:
    """Stage ``photo`` (tracker), once a voxel can enter: the coarser levels' luminance of frame t and every level's
    gradient (``track_prepare`` made the finest level's luminance, which the noise reads). Only the passes over
    entering voxels read them, so a frame where no voxel can enter skips this."""
    b = buffers
    for lev in range(len(b.blur)):
        if lev != len(b.blur) - 1:
            track_luminance(b, img, lev, device=device)
        wp.launch(
            k_photo.luminance_gradient, dim=b.lum[lev].shape, inputs=[b.lum[lev]], outputs=[b.grad[lev]], device=device
        )


def track_prepare(buffers: TrackBuffers, key: TrackKeyframe, rig, img, gaussians, *, device) -> None:
    """Stage ``photo`` (tracker), first: the finest level's luminance of frame t (``img``, uint8 [C, H, W, 3] RGB;
    the other levels and the gradients: :func:`track_level_pictures`), the codec fit as a voxel transform
    (kernels/track.py ``track_codec_fit``, the codec pose kept in ``key``), and the pictures' noise ``buffers.sigma``
    from the residual of the still voxels' samples at the keyframe pose, at the Huber scale ``buffers.huber``."""
    b = buffers
    track_luminance(b, img, len(b.blur) - 1, device=device)
    if gaussians.count:
        wp.launch(
            k_track.track_codec_fit,
            dim=key.num_voxels,
            inputs=[key.voxels, key.means, key.quats, gaussians.means, gaussians.quats],
            device=device,
        )
    wp.copy(key.codec_means, gaussians.means)
    wp.copy(key.codec_quats, gaussians.quats)
    key.stay.zero_()
    b.hist.zero_()
    b.hist_all.zero_()
    n = (key.num_samples + k_track.NOISE_SUBSAMPLE - 1) // k_track.NOISE_SUBSAMPLE
    wp.launch(
        k_track.track_noise_histogram,
        dim=n,
        inputs=[key.samples, rig, b.frame_value(-1, False), key.voxels, b.hist, b.hist_all],
        device=device,
    )
    wp.launch(
        k_photo.noise_from_histogram,
        dim=1,
        inputs=[b.hist, b.hist_all, NOISE_MIN_SAMPLES],
        outputs=[b.sigma],
        device=device,
    )


def track_schedule(buffers: TrackBuffers, key: TrackKeyframe, img, *, hold: bool, device) -> int:
    """Stage ``photo`` (tracker), after :func:`track_prepare`: this frame's list of the chunks of the voxels that can
    enter (not held where ``hold``), built on the device (:class:`~codgs_warp.update_state.TrackSchedule`,
    kernels/track_schedule.py), which every chunk pass of the frame launches over (:func:`listed_chunks`) rather
    than the GOP's whole table; then the host reads of the noise level (``buffers.sigma_value``) and of the list's
    length (the first read drains the queue, the second copies 4 bytes), and, where a voxel can enter, the pictures
    only its passes read (:func:`track_level_pictures`). Returns the list's length (0: no voxel can enter, and no
    step, occlusion render or guard runs this frame)."""
    key.schedule.build(key.voxels, hold)
    buffers.sigma_value = float(buffers.sigma.numpy()[0])
    listed = key.schedule.read_count()
    if listed:
        track_level_pictures(buffers, img, device=device)
    return listed


def listed_chunks(key: TrackKeyframe):
    """(samples, count): the ``TrackSamples`` whose chunk table is this frame's list, and its length (host), the
    ``dim`` of a chunk pass. A voxel not listed is held, and no pass has work on it (the kernels' own tests pick the
    entered, active or tracked voxels among the listed)."""
    return key.schedule.samples, key.schedule.count


def track_probe_visibility(key: TrackKeyframe, rig, gaussians, probe: DepthProbe, *, occlusion_tol: float, device):
    """The occlusion test of the listed chunks' samples on the model's depth at the pixels it reads: per sample slot
    the depth-map pixel centre (kernels/track_schedule.py ``track_chunk_depth_points``), the depth there
    (``probe.sample``: TRACK_CHUNK points per listed chunk, where a render composites every pixel of every train
    camera) and the test (``track_chunk_visibility_at``). The same bits as the test on a whole render."""
    sched, (listed, count) = key.schedule, listed_chunks(key)
    n = count * k_track.TRACK_CHUNK
    points, cams = sched.points[:n], sched.camera_index[:n]
    size = [int(probe.width), int(probe.height)]
    wp.launch(
        k_schedule.track_chunk_depth_points,
        dim=count,
        inputs=[listed, rig, key.voxels, *size, points, cams],
        device=device,
    )
    depth = probe.sample(gaussians, points, cams)
    wp.launch(
        k_schedule.track_chunk_visibility_at,
        dim=count,
        inputs=[listed, rig, key.voxels, *size, depth, wp.float64(occlusion_tol)],
        device=device,
    )


def track_move(key: TrackKeyframe, gaussians, *, compose: bool, device) -> None:
    """Every Gaussian moved by its voxel's current transform from the keyframe pose, or held at the codec pose where it
    stays put (kernels/track.py ``track_apply``; ``compose``: the transform composed with the codec pose)."""
    wp.launch(
        k_track.track_apply,
        dim=gaussians.count,
        inputs=[key.gauss_vid, key.voxels, key.means, key.quats, key.stay, key.codec_means, key.codec_quats]
        + [gaussians.means, gaussians.quats, int(compose)],
        device=device,
    )


def track_start_pose(
    buffers: TrackBuffers,
    key: TrackKeyframe,
    rig,
    gaussians,
    render_depth,
    *,
    hold: bool,
    velocity: bool,
    min_samples: int,
    few: bool,
    margin: float,
    compose: bool,
    occlusion_tol: float,
    device,
) -> None:
    """Stage ``photo`` (tracker): each voxel's start candidate (``track_start``: ``hold`` still voxels, ``velocity``
    the constant-velocity candidate, ``min_samples`` to enter; ``few``: one with fewer stays put where that beats the
    codec fit by the noise margin ``margin``), the model moved there and, with ``render_depth`` (a render
    ``Gaussians -> [C, Hd, Wd]`` depth, or a :class:`DepthProbe`), its depth and each entering sample's occlusion test
    at relative tolerance ``occlusion_tol`` (kernels/track_schedule.py ``track_chunk_visibility``, or
    :func:`track_probe_visibility`)."""
    key.voxels.stats.zero_()
    listed, count = listed_chunks(key)
    if count:
        wp.launch(
            k_track.track_chunk_costs,
            dim=count,
            inputs=[listed, rig, buffers.frame_value(-1, False), key.voxels, k_track.START_POSES, int(hold)]
            + [int(velocity)],
            device=device,
        )
    wp.launch(
        k_track.track_start,
        dim=key.num_voxels,
        inputs=[key.voxels, int(hold), int(velocity), int(min_samples), int(few), buffers.sigma, wp.float64(margin)],
        device=device,
    )
    if render_depth is None or not count:  # no voxel can enter: no pass reads the occlusion test (nor the move)
        return
    track_move(key, gaussians, compose=compose, device=device)
    if isinstance(render_depth, DepthProbe):
        track_probe_visibility(key, rig, gaussians, render_depth, occlusion_tol=occlusion_tol, device=device)
        return
    depth = render_depth(gaussians)
    wp.launch(
        k_schedule.track_chunk_visibility,
        dim=count,
        inputs=[listed, rig, key.voxels, depth, wp.float64(occlusion_tol)],
        device=device,
    )


def track_solve(
    buffers: TrackBuffers, key: TrackKeyframe, rig, level: int, *, iterations: int, weak: float, quiet: float, device
) -> None:
    """Stage ``photo`` (tracker), per level coarse to fine: ``iterations`` damped, eigen-truncated Gauss-Newton steps
    per entered voxel (kernels/track.py ``track_solve_update``; ``weak``, ``quiet`` as there): a pass of
    ``track_chunk_systems`` at the current pose, then per iteration the voxels' step and a pass at its trial pose,
    and the last accept / reject; 2 (``iterations`` + 1) launches, a voxel that stopped skips the rest."""
    b = buffers
    frame = b.frame_value(level, b.use_visible)
    lever = wp.float64(key.scale_m)
    consts = [wp.float64(SOLVE_DAMPING), wp.float64(weak), wp.float64(quiet), wp.float64(0.5 * b.sigma_value**2)]
    listed, count = listed_chunks(key)
    for it in range(int(iterations) + 1):
        if count:
            wp.launch(
                k_track.track_chunk_systems,
                dim=count,
                inputs=[listed, rig, frame, key.voxels, lever, int(it == 0)],
                device=device,
            )
        wp.launch(
            k_track.track_solve_update,
            dim=key.num_voxels,
            inputs=[key.voxels, int(it == 0), int(it == iterations)] + consts + [lever, wp.float64(SOLVE_MAX_ANGLE)],
            device=device,
        )


def track_guard(
    buffers: TrackBuffers,
    key: TrackKeyframe,
    rig,
    *,
    margin: float,
    samples_per_obs: float,
    f_ratio: float,
    attribution: bool,
    device,
    beat_codec: bool = False,
) -> None:
    """Stage ``photo`` (tracker): per entered voxel, the tracked pose or staying put by the noise ``margin``
    (kernels/track.py ``track_guard``, the F test at ``f_ratio`` with ``samples_per_obs`` samples per observation) on
    the finest level (``beat_codec``: it must beat the codec fit by the margin too); with ``attribution``, per
    Gaussian of a tracked voxel, staying put where its own samples say so (``track_chunk_attribute``,
    ``track_attribute_decide``)."""
    b = buffers
    frame = b.frame_value(-1, b.use_visible)
    listed, count = listed_chunks(key)
    if not count:  # no voxel could enter: none has a pose to guard, none is tracked
        return
    wp.launch(
        k_track.track_chunk_costs,
        dim=count,
        inputs=[listed, rig, frame, key.voxels, k_track.GUARD_POSES, 0, 0],
        device=device,
    )
    wp.launch(
        k_track.track_guard,
        dim=key.num_voxels,
        inputs=[key.voxels, b.sigma, wp.float64(margin), wp.float64(samples_per_obs), wp.float64(f_ratio)]
        + [int(beat_codec)],
        device=device,
    )
    if attribution:
        wp.launch(
            k_track.track_chunk_attribute,
            dim=count,
            inputs=[listed, rig, frame, key.voxels, key.gauss_sums],
            device=device,
        )
        wp.launch(
            k_track.track_attribute_decide,
            dim=int(key.gauss_vid.shape[0]),
            inputs=[key.gauss_vid, key.voxels, key.gauss_sums, key.stay],
            device=device,
        )


def unseen_donors(cells: np.ndarray, centers: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per voxel without samples (``counts`` [V] == 0), the voxel it follows (``track_unseen="follow"``): the nearest
    by centroid (``centers`` [V, 3], metres) among the voxels with samples in its 26-neighbourhood of integer
    ``cells`` [V, 3] (ties: the lower id); -1 where there is none and for voxels with samples. int32 [V]. Host, once
    per GOP."""
    cells, centers, counts = np.asarray(cells, np.int64), np.asarray(centers, np.float64), np.asarray(counts)
    V = len(counts)
    donor = np.full(V, -1, np.int32)
    need = np.nonzero(counts == 0)[0]
    have = np.nonzero(counts > 0)[0]
    if not len(need) or not len(have):
        return donor
    lo = cells.min(0) - 1
    span = cells.max(0) - lo + 2
    key = ((cells[:, 0] - lo[0]) * span[1] + cells[:, 1] - lo[1]) * span[2] + cells[:, 2] - lo[2]
    order = have[np.argsort(key[have], kind="stable")]
    sorted_keys = key[order]
    best = np.full(len(need), np.inf)
    for off in np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3):
        if not off.any():
            continue
        k = key[need] + (off[0] * span[1] + off[1]) * span[2] + off[2]
        i = np.minimum(np.searchsorted(sorted_keys, k), len(order) - 1)
        hit = sorted_keys[i] == k
        cand = order[i]
        dist = np.where(hit, np.linalg.norm(centers[cand] - centers[need], axis=1), np.inf)
        better = (dist < best) | ((dist == best) & hit & (cand < donor[need]))
        donor[need] = np.where(better, cand, donor[need])
        best = np.minimum(best, dist)
    return donor


def track_follow(key: TrackKeyframe, *, hold: bool, device) -> None:
    """Stage ``photo`` (tracker), after the guard (``track_unseen="follow"``): every voxel without samples takes the
    choice of its donor (kernels/track.py ``track_follow``; ``hold``: still voxels stay held)."""
    if key.donor is None or not key.num_voxels:
        return
    wp.launch(k_track.track_follow, dim=key.num_voxels, inputs=[key.voxels, key.donor, int(hold)], device=device)


def track_finish(buffers: TrackBuffers, key: TrackKeyframe, gaussians, *, compose: bool, hold: bool, device):
    """Stage ``photo`` (tracker), last: the Gaussians moved by their voxels' choice, the per-frame guard (where the
    kept poses are worse than staying put on the train views' samples, every Gaussian goes back to its keyframe pose
    and the state restarts at the identity), and the state shifted (``track_commit``). Returns the frame's
    :class:`TrackStats` (one host read of the per-voxel statistics, summed in a fixed order; ``hold``: whether still
    voxels were held)."""
    track_move(key, gaussians, compose=compose, device=device)
    V = key.num_voxels
    st = key.voxels.stats.numpy()[:V]
    n, sq_static, sq_kept = float(st[:, 0].sum()), float(st[:, 2].sum()), float(st[:, 3].sum())
    fell_back = bool(n > 0 and sq_kept > sq_static)
    if fell_back:
        wp.copy(gaussians.means, key.means)
        wp.copy(gaussians.quats, key.quats)
    choice = key.voxels.choice.numpy()[:V]
    still = key.voxels.still.numpy()[:V]
    enter = key.voxels.enter.numpy()[:V].astype(bool)
    wp.launch(k_track.track_commit, dim=max(V, 1), inputs=[key.voxels, int(fell_back)], device=device)
    seg = np.diff(key.samples.start.numpy())[:V]
    return _track_stats(buffers.sigma_value, st, choice, still if hold else None, enter, seg, fell_back)


def _track_stats(sigma, st, choice, still, enter, seg, fell_back: bool) -> TrackStats:
    """The :class:`TrackStats` of a frame from the per-voxel statistics ``st`` [V, TRACK_STATS], choices, still flags
    (None: the hold is off), entered flags and sample segment lengths [V]."""
    n, sq_static, sq_kept = float(st[:, 0].sum()), float(st[:, 2].sum()), float(st[:, 3].sum())
    passes = int((st[:, 7] * seg).sum())
    tracked = choice == 2
    start = st[:, 4]
    return TrackStats(
        sigma=sigma,
        samples=int(n),
        voxels_keyframe=int((choice == 0).sum()),
        voxels_codec=int((choice == 1).sum()),
        voxels_refined=int(tracked.sum()),
        psnr_static=_psnr(sq_static, n),
        psnr_codec=math.nan,
        psnr_refined=_psnr(float(st[tracked, 3].sum()), float(st[tracked, 0].sum())),
        psnr_chosen=_psnr(sq_kept, n),
        fell_back=fell_back,
        voxels=len(choice),
        voxels_held=int((still != 0).sum()) if still is not None else 0,
        voxels_entered=int(enter.sum()),
        start_velocity=int((enter & (start == 0)).sum()),
        start_codec=int((enter & (start == 1)).sum()),
        start_still=int((enter & (start == 2)).sum()),
        samples_entered=int(seg[enter].sum()),
        steps_accepted=int(st[:, 5].sum()),
        sample_passes=passes,
        bytes_read=passes * SAMPLE_BYTES,
    )
