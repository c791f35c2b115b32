"""The declared device state of the motion update, its ground floor: one class per group of buffers, each field with
its dtype, shape and unit, allocated by one ``allocate`` (or its constructor) and resized by one ``grow`` (as warp's
``Model`` / ``State``), and the ``@wp.struct`` views the kernels read as methods of the group that owns the arrays (as
warp.fem's ``cell_arg_value``). It imports the kernels and nothing of the update above it.

The groups, by what indexes them::

    KeyframeScales   per scale S    what a keyframe fixes: length scale L, voxel sizes, floor, grid origins
    StepCounters     per scale S    the int32 counters every stage adds to, and this frame's block / sample counts
    BlockBuffers     per block B    this frame's codec blocks on the device, in one buffer (and its host staging,
                                    written per camera: one copy per frame)
    SampleBuffers    per sample P   the lift's correspondences, their voxel slots and the voxel hash table
    VoxelBuffers     per voxel      [S, V] moments and fit of every occupied voxel of every scale
    GaussianBuffers  per Gaussian N the scale each Gaussian took, the per-Gaussian votes, scores and corrections
    KeyframeMaps     per pixel      the anchored update's keyframe depth / owner maps and origin maps, and the
                                    keyframe pose of every Gaussian
    DecodedLuminance per pixel      the luminance of frames t and t-1 for the motion-vector refinement
    DeviceRig        per camera C   the train rig on the device, uploaded once per run by the front
    PictureBuffers   per pixel      a frame's decoded pictures on the device, uploaded once per frame by the front
    FrameInput       per frame      one frame's input: blocks, pictures (host and device), near plane, keyframe means
    PhotoBuffers     per pixel      the photometric refinement's per-frame luminance, exposure, noise and totals
    PhotoLevel       per voxel      one level of the refinement: its voxels, samples and pictures
    PhotoKeyframe    per GOP        the refinement's keyframe pose, anchor, per-Gaussian costs, levels and samples
    TrackBuffers     per pixel      the tracker's per-frame luminance of every level, noise and Huber scale
    TrackKeyframe    per GOP        the tracker's keyframe and codec pose, samples sorted by voxel, voxel state

and the records ``UpdateStats`` (what one step did) and ``VoxelField`` (a scale's motion field, for plots), with the
host-side named tuples ``MotionVectors``, ``RigArrays``, ``Correspondences``, ``VoxelGrid``.

The update strategies (:mod:`codgs_warp.update_strategies`) and the refinement stages (:mod:`codgs_warp.photo`,
:mod:`codgs_warp.track`) own their groups and hand them to the stage launchers (:mod:`codgs_warp.update_stages`);
nothing here launches a kernel but the clearing of a buffer and the luminance of the vector refinement's pictures,
and no buffer is created on first use: a group that a configuration does not use holds [1] placeholders, which the
kernels are told not to read.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import warp as wp

from .kernels import anchor as k_anchor
from .kernels import lift as k_lift
from .kernels import photo as k_photo
from .kernels import track as k_track
from .kernels import track_schedule as k_schedule
from .kernels import update as k_update
from .kernels import voxel_hash as k_hash
from .kernels.mv_refine import picture_luminance

__all__ = [
    "UpdateStats",
    "VoxelField",
    "MotionVectors",
    "RigArrays",
    "Correspondences",
    "VoxelGrid",
    "KeyframeScales",
    "StepCounters",
    "BlockBuffers",
    "BLOCK_WORDS",
    "camera_blocks",
    "typed_views",
    "host_twin",
    "SampleBuffers",
    "VoxelBuffers",
    "GaussianBuffers",
    "KeyframeMaps",
    "DecodedLuminance",
    "PictureBuffers",
    "FrameInput",
    "upload_pictures",
    "DeviceRig",
    "PhotoBuffers",
    "PhotoLevel",
    "PhotoKeyframe",
    "photo_voxel_ids",
    "TrackBuffers",
    "TrackKeyframe",
    "sort_samples_by_voxel",
    "next_pow2",
]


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


class MotionVectors(NamedTuple):
    """This frame's codec blocks on the device, [B] each (B = the block capacity; ``num_blocks[0]`` in use)."""

    dst: wp.array  # vec2, block centre in frame t, pixels
    src: wp.array  # vec2, block centre in frame t-1, pixels
    size: wp.array  # vec2i, block (w, h), pixels
    cam: wp.array  # int32, camera index (rig order)
    offset: wp.array  # int32, first correspondence slot of the block

    def arg_value(self, num_blocks):
        """The ``@wp.struct`` ``MotionVectorsArg`` (kernels/lift.py) over these arrays and the int32 [1] block count
        ``num_blocks`` (the same arrays, not copies). Build it once per allocation."""
        a = k_lift.MotionVectorsArg()
        a.dst, a.src, a.size, a.cam, a.offset = self
        a.num_blocks = num_blocks
        return a


class RigArrays(NamedTuple):
    """The input rig on the device, [C] each: what back-projects a pixel (full resolution)."""

    K_inv: wp.array  # mat33d inverse intrinsics
    cam_R: wp.array  # mat33d camera->world rotation
    cam_c: wp.array  # vec3d camera centre, metres, world

    def arg_value(self):
        """The ``@wp.struct`` ``RigArg`` (kernels/lift.py) over these arrays (built once: the rig is fixed)."""
        a = k_lift.RigArg()
        a.K_inv, a.cam_R, a.cam_c = self
        return a


class Correspondences(NamedTuple):
    """The lift's output, [P] each (P = the correspondence capacity; ``num[0]`` slots in use)."""

    ps: wp.array  # vec3d p_s, metres, world
    pd: wp.array  # vec3d p_d, metres, world
    cam: wp.array  # int32 camera index
    valid: wp.array  # int32 1 = kept
    static: wp.array  # int32 1 = the block's vector is exactly zero (static vote)
    num: wp.array  # int32 [1] slots in use this frame

    def arg_value(self):
        """The ``@wp.struct`` ``CorrespondencesArg`` (kernels/lift.py) over what a lift writes (p_s, p_d, camera,
        kept, static). Build it once per allocation."""
        a = k_lift.CorrespondencesArg()
        a.ps, a.pd, a.cam, a.valid, a.is_static = self[:5]
        return a


class VoxelGrid(NamedTuple):
    """Where the voxels of every scale lie, [S] each."""

    origin: wp.array  # vec3d grid origin, metres, world
    size: wp.array  # float64 voxel size s, metres, descending

    def arg_value(self):
        """The ``@wp.struct`` ``VoxelGridArg`` (kernels/update.py) over the grid (built once per keyframe)."""
        a = k_update.VoxelGridArg()
        a.origin, a.size = self
        return a


def next_pow2(n: int) -> int:
    """The smallest power of two >= ``n`` (1 for n <= 1): buffer capacities grow by doubling."""
    return 1 << max(0, int(n - 1).bit_length())


class KeyframeScales:
    """What one keyframe fixes for the GOP (host values and their device copies).

    Attributes:
        length_scale: L, metres (:func:`~codgs_warp.config.scene_length_scale` of the keyframe means).
        reference: float64 [3] the keyframe's median mean, metres, world (the grids are placed by it).
        scales_m: voxel sizes, metres, descending ([S]).
        tau_mot_m, tau_in_m: the motion gate and the inlier radius, metres.
        floor: the observation floor per scale, correspondences ([S]).
        grid: :class:`~codgs_warp.update_state.VoxelGrid` (origin vec3d [S] metres, size float64 [S] metres).
        grid_arg: the same as the ``VoxelGridArg`` ``@wp.struct`` (kernels/update.py).
        floor_array: float64 [S] ``floor`` on the device.
    """

    def __init__(self, *, length_scale, reference, scales_m, tau_mot_m, tau_in_m, floor, device):
        self.length_scale = float(length_scale)
        self.reference = reference
        self.scales_m = scales_m
        self.tau_mot_m = tau_mot_m
        self.tau_in_m = tau_in_m
        self.floor = floor
        # every scale's grid is placed by the keyframe's reference point (the coarsest voxel centred on it; finer
        # dyadic scales nest inside), not at multiples of the voxel size from the world origin: moving the whole
        # scene moves the cell borders with it, so the update does not depend on where the world's origin is (the
        # same voxels, the same fits), and positions relative to a voxel stay small numbers far from the origin
        origins = np.stack([reference - 0.5 * max(scales_m) for _ in scales_m])
        self.grid = VoxelGrid(
            wp.array(origins, dtype=wp.vec3d, device=device),
            wp.array(np.asarray(scales_m, np.float64), dtype=wp.float64, device=device),
        )
        self.grid_arg = self.grid.arg_value()
        self.floor_array = wp.array(np.asarray(floor, np.float64), dtype=wp.float64, device=device)

    @property
    def num_scales(self) -> int:
        """S, the number of voxel scales."""
        return len(self.scales_m)


def typed_views(base, layout) -> tuple:
    """Warp arrays of the dtypes and lengths ``layout`` ((dtype, length), ...) laid end to end in ``base`` (an array
    of 4-byte words on one device, large enough), without copies: one copy of ``base`` moves them all. The views do
    not own their memory; the caller keeps ``base``."""
    out, offset = [], 0
    for dtype, length in layout:
        out.append(wp.array(ptr=base.ptr + offset, dtype=dtype, shape=(int(length),), device=base.device))
        offset += int(length) * wp.types.type_size_in_bytes(dtype)
    if offset > base.size * 4:
        raise ValueError(f"typed_views: {offset} bytes do not fit a base of {base.size * 4}")
    return tuple(out)


def host_twin(base, staged: bool):
    """The host staging of device array ``base``: a pinned host array of its shape and dtype where ``staged`` (a
    CUDA device: the copy to the device is then asynchronous; on the CPU device a plain host array, which runs the
    CUDA path's copies), else ``base`` itself (the CPU device writes the device array directly; ValueError on a
    CUDA device, whose arrays the host cannot write)."""
    if not staged:
        if base.device.is_cuda:
            raise ValueError(f"host_twin: an array on {base.device} needs a host staging (staged=True)")
        return base
    return wp.zeros(base.shape, dtype=base.dtype, device="cpu", pinned=base.device.is_cuda)


class StepCounters:
    """The counters of one step and this frame's sizes.

    Attributes:
        counters: int32 [1 + 5 S]: [0] correspondences kept, then per scale s at 1 + 5 s + k: occupied voxels (k = 0),
            valid (1), Gaussians moved (2), failed inserts (3), moving voxels (4) (kernels/voxel_hash.py).
        frame: int32 [2] (blocks, MV samples) of this frame; ``num_blocks`` and ``num_samples`` are its [1] views.
        params: float64 [1] MV samples per independent observation (the significance test's scale; 1 until a frame
            of codec blocks sets it).
        sizes: int32 [4] the words ``frame`` and ``params`` lie in (one copy uploads both).
        sizes_host: its host staging (:func:`host_twin`; ``staged`` None: staged on a CUDA device).
    """

    def __init__(self, device, staged: bool | None = None):
        self.device = device
        self.counters = None
        self.sizes = wp.zeros(4, dtype=wp.int32, device=device)
        self.frame, self.params = typed_views(self.sizes, ((wp.int32, 2), (wp.float64, 1)))
        self.params.fill_(1.0)
        self.num_blocks = self.frame[0:1]
        self.num_samples = self.frame[1:2]
        self.staged = device.is_cuda if staged is None else bool(staged)
        self.sizes_host = host_twin(self.sizes, self.staged)
        self.frame_host, self.params_host = (
            typed_views(self.sizes_host, ((wp.int32, 2), (wp.float64, 1))) if self.staged else (self.frame, self.params)
        )

    def allocate(self, num_scales: int) -> None:
        """The counters of ``num_scales`` scales (zeros)."""
        self.counters = wp.zeros(1 + 5 * num_scales, dtype=wp.int32, device=self.device)

    def upload(self, blocks: int, samples: int, samples_per_obs: float) -> None:
        """This frame's sizes to the device (one copy, asynchronous on CUDA)."""
        self.frame_host.numpy()[:] = (blocks, samples)
        self.params_host.numpy()[0] = samples_per_obs
        if self.staged:
            wp.copy(self.sizes, self.sizes_host)


BLOCK_WORDS = 8
"""4-byte words per block in :class:`BlockBuffers`: dst (2), src (2), size (2), camera (1), first slot (1)."""


def camera_blocks(motions, cameras: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The blocks of one frame per camera as (dst float32 [M,2], src float32 [M,2], size int32 [M,2]) views (a copy
    only where a camera's arrays have another dtype); ValueError, naming the camera, for a camera count other than
    ``cameras`` or shapes other than [M,2] (:meth:`BlockBuffers.write` checks the sizes, in one pass)."""
    if len(motions) != cameras:
        raise ValueError(f"MotionUpdater: got motion vectors for {len(motions)} cameras, the rig has {cameras}")
    out = []
    for c, m in enumerate(motions):
        md = np.asarray(m.dst, np.float32).reshape(-1, 2)
        ms = np.asarray(m.src, np.float32).reshape(-1, 2)
        mz = np.asarray(m.size, np.int32).reshape(-1, 2)
        if not (md.shape == ms.shape == mz.shape):
            raise ValueError(
                f"MotionUpdater: camera {c}: dst {md.shape}, src {ms.shape} and size {mz.shape} must all be [M,2]"
            )
        out.append((md, ms, mz))
    return out


class BlockBuffers:
    """This frame's codec blocks on the device, [B] each (B = :attr:`capacity`, a power of two >= 256; the frame's
    count in ``StepCounters.num_blocks``), laid end to end in one buffer so that one copy uploads them.

    Attributes:
        dst: vec2 [B] block centre in frame t, pixels.
        src: vec2 [B] block centre in frame t-1, pixels.
        size: vec2i [B] block (w, h), pixels.
        cam: int32 [B] camera index (rig order).
        offset: int32 [B] the block's first correspondence slot.
        data: int32 [BLOCK_WORDS B] the words the five lie in (views, in this order).
        motions: the five as a :class:`~codgs_warp.update_state.MotionVectors`.
        arg: the five and the frame's block count as the ``MotionVectorsArg`` ``@wp.struct`` (kernels/lift.py).
        host: NumPy views of the five in the host staging of ``data`` (:func:`host_twin`: pinned on CUDA, so the
            per-frame copy is asynchronous; on the CPU device the device arrays themselves, written directly):
            dst, src float32 [B, 2], size int32 [B, 2], cam, offset int32 [B].
        ramp: int32 [B] 0 .. B-1 (the first slots of blocks with a fixed sample count are its multiples).
    """

    def __init__(self, device, num_blocks, staged: bool | None = None):
        self.device, self.num_blocks = device, num_blocks
        self.staged = device.is_cuda if staged is None else bool(staged)
        self.capacity = 0
        self.motions: MotionVectors | None = None
        self.host: tuple | None = None

    def allocate(self, capacity: int) -> None:
        """Buffers for ``capacity`` blocks (zeros)."""
        d, B = self.device, int(capacity)
        self.capacity = B
        layout = ((wp.vec2, B), (wp.vec2, B), (wp.vec2i, B), (wp.int32, B), (wp.int32, B))
        self.data = wp.zeros(BLOCK_WORDS * B, dtype=wp.int32, device=d)
        self.dst, self.src, self.size, self.cam, self.offset = typed_views(self.data, layout)
        self.motions = MotionVectors(self.dst, self.src, self.size, self.cam, self.offset)
        self.arg = self.motions.arg_value(self.num_blocks)
        self.data_host = host_twin(self.data, self.staged)
        words = self.data_host.numpy()
        self.host = (
            words[: 2 * B].view(np.float32).reshape(B, 2),
            words[2 * B : 4 * B].view(np.float32).reshape(B, 2),
            words[4 * B : 6 * B].reshape(B, 2),
            words[6 * B : 7 * B],
            words[7 * B :],
        )
        self.ramp = np.arange(B, dtype=np.int32)

    def grow(self, blocks: int) -> None:
        """Reallocate (to the next power of two, at least 256) when a frame brings more than :attr:`capacity`."""
        if blocks > self.capacity or self.motions is None:
            self.allocate(next_pow2(max(blocks, 256)))

    def write(self, motions, cameras: int, samples_per_axis: int) -> tuple[int, int]:
        """This frame's blocks (one object per camera with ``dst``, ``src``, ``size`` [M,2], rig order) written per
        camera straight into the host staging (no concatenation), with each block's camera and first correspondence
        slot (``samples_per_axis`` squared samples per block; 0: one per pixel of the block), then one copy to the
        device on CUDA. Returns (blocks, MV samples); ValueError as :func:`camera_blocks`, or for more samples than
        the int32 slots hold."""
        per_camera = camera_blocks(motions, cameras)
        B = sum(md.shape[0] for md, _, _ in per_camera)
        spa = int(samples_per_axis)
        if spa:
            total = B * spa * spa
        else:
            total = sum(int(mz[:, 0].astype(np.int64) @ mz[:, 1]) for _, _, mz in per_camera)
        if total >= 2**31:
            raise ValueError(f"MotionUpdater: {total} MV samples exceed the int32 slot range")
        self.grow(B)
        dst, src, size, cam, offset = self.host
        start, first = 0, 0
        for c, (md, ms, mz) in enumerate(per_camera):
            end = start + md.shape[0]
            dst[start:end], src[start:end], size[start:end], cam[start:end] = md, ms, mz, c
            if not spa and end > start:
                per_block = mz[:, 0].astype(np.int64) * mz[:, 1]
                offset[start] = first
                offset[start + 1 : end] = first + np.cumsum(per_block[:-1])
                first += int(per_block.sum())
            start = end
        if B and size[:B].min() <= 0:
            c = int(cam[np.flatnonzero(size[:B].min(axis=1) <= 0)[0]])
            raise ValueError(f"MotionUpdater: camera {c}: block sizes must be positive")
        if spa and B:
            np.multiply(self.ramp[:B], spa * spa, out=offset[:B])
        if self.staged and B:
            wp.copy(self.data, self.data_host)
        return B, total


class VoxelBuffers:
    """The per-voxel arrays of every scale, [S, V] each (V the voxel capacity): the moments the correspondences add
    up to and the fit of every occupied voxel.

    Attributes:
        center: vec3d voxel centre, metres, world.
        count: int32 correspondences.
        mask: int64 camera bitmask (bit c = camera c of the rig).
        votes: int32 static votes (correspondences without image motion).
        fixed: int64 [S * V, 2 (17 + 43 with the ray fit)] the sums of a = p_s - centre and b = p_d - centre (metres),
            of a b^T, |a|^2, |b|^2 (m^2) and the ray-fit normal equations, two-word fixed point in units of the voxel
            size (kernels/fixed_point.py: order-independent, so the same on every run and device).
        ray: float64 [S, V, 43] the normal equations of a refinement pass (``refine_passes`` > 0; [S, 1, 43] otherwise).
        weight: float64 Huber weights of the refinement passes (``refine_passes`` > 0; [S, 1] otherwise).
        refine_fixed: int64 [S * V, 88] a refinement pass's ray sums and weight as they accumulate, fixed point
            (``refine_passes`` > 0; [1, 88] otherwise).
        R: mat33d rotation (identity for invalid, static or fewer-than-3 voxels).
        t: vec3d translation relative to the centre, metres (p_d - c = R (p_s - c) + t).
        rho: float64 RMS fit residual, metres.
        valid: int32 0 invalid, 1 valid and static, 2 valid and moving.
        ncams: int32 distinct cameras.
        inliers: int32 correspondences within tau_in of the fit (eta = inliers / count).
        moments: the ``VoxelMoments`` ``@wp.struct`` over the moment arrays (built once per allocation).
        fit: the ``VoxelFitArg`` ``@wp.struct`` over the fit arrays (kernels/update.py reads it).
    """

    MOMENT_FIELDS = ("count", "mask", "votes", "fixed")
    """The arrays the ``VoxelMoments`` struct holds (kernels/voxel_hash.py)."""

    def __init__(self, device, *, ray: bool, refine: bool):
        self.device, self.ray_fit, self.refine = device, bool(ray), bool(refine)
        self.shape = (0, 0)

    def allocate(self, num_scales: int, capacity: int) -> None:
        """Zeroed arrays for ``num_scales`` x ``capacity`` voxels."""
        d, S, V = self.device, int(num_scales), int(capacity)
        self.shape = (S, V)
        self.center = wp.zeros((S, V), dtype=wp.vec3d, device=d)
        self.count = wp.zeros((S, V), dtype=wp.int32, device=d)
        self.mask = wp.zeros((S, V), dtype=wp.int64, device=d)
        self.R = wp.zeros((S, V), dtype=wp.mat33d, device=d)
        self.t = wp.zeros((S, V), dtype=wp.vec3d, device=d)
        self.rho = wp.zeros((S, V), dtype=wp.float64, device=d)
        self.valid = wp.zeros((S, V), dtype=wp.int32, device=d)
        self.ncams = wp.zeros((S, V), dtype=wp.int32, device=d)
        self.inliers = wp.zeros((S, V), dtype=wp.int32, device=d)
        self.votes = wp.zeros((S, V), dtype=wp.int32, device=d)
        self.weight = wp.zeros((S, V if self.refine else 1), dtype=wp.float64, device=d)
        self.refine_fixed = wp.zeros(
            (S * V if self.refine else 1, 2 * (k_hash.RAY_MOMENTS + 1)), dtype=wp.int64, device=d
        )
        self.ray = wp.zeros((S, V if self.refine else 1, k_hash.RAY_MOMENTS), dtype=wp.float64, device=d)
        sums = k_hash.PLAIN_MOMENTS + (k_hash.RAY_MOMENTS if self.ray_fit else 0)
        self.fixed = wp.zeros((S * V, 2 * sums), dtype=wp.int64, device=d)
        self.moments = self.moments_value()
        self.fit = self.fit_value()

    def moments_value(self):
        """The ``@wp.struct`` ``VoxelMoments`` (kernels/voxel_hash.py) over the moment arrays (count, mask, votes and
        the fixed-point sums; the same arrays, not copies): what the hash insert clears, the moment pass accumulates
        and the fit reads. Built once per allocation (a struct is a host object each launch copies)."""
        m = k_hash.VoxelMoments()
        for name in self.MOMENT_FIELDS:
            setattr(m, name, getattr(self, name))
        return m

    def fit_value(self):
        """The ``@wp.struct`` ``VoxelFitArg`` (kernels/update.py) over the fit arrays (centre, R, t, rho, valid,
        count, inliers). Built once per allocation."""
        a = k_update.VoxelFitArg()
        for name in ("center", "R", "t", "rho", "valid", "count", "inliers"):
            setattr(a, name, getattr(self, name))
        return a

    @property
    def capacity(self) -> int:
        """V, the voxels each scale can hold."""
        return self.shape[1]


class SampleBuffers:
    """The correspondences of one frame, [P] each (P = :attr:`capacity`, a power of two >= 1024; the frame's count in
    ``StepCounters.num_samples``), the voxel each falls in per scale, and the voxel hash table.

    Attributes:
        ps, pd: vec3d p_s (where the surface point was) and p_d (where it is), metres, world.
        cam: int32 camera index.
        valid: int32 1 = kept (the background and tau_mot tests).
        static: int32 1 = the block's vector is exactly zero (static vote).
        owner: vec3d current mean of the owning Gaussian, metres (anchored; [1] otherwise).
        gid: int32 owning Gaussian, -1 none (anchored; [1] otherwise).
        home: int32 1 = no image motion since the keyframe (anchored; [1] otherwise).
        pk: vec3d keyframe surface point, metres (anchored; [1] otherwise).
        slot, vid: int32 [S, P] the hash slot and the voxel id of each correspondence per scale (-1: none).
        table_keys: int64 [S, T] packed cell keys (-1 free), T = next power of two >= 2 P (load <= 0.5).
        table_vid: int32 [S, T] compact voxel id of each slot.
        corr: the first five and the sample count as a :class:`~codgs_warp.update_state.Correspondences`.
        corr_arg: the first five as the ``CorrespondencesArg`` ``@wp.struct``, what a lift writes (kernels/lift.py).
        links_arg: owner, gid, home, pk as the ``AnchorLinksArg`` ``@wp.struct`` (kernels/anchor.py).
        table: the ``VoxelHash`` ``@wp.struct`` over the table (kernels/voxel_hash.py).
        voxels: the :class:`VoxelBuffers` of this capacity, V = min(P, ``max_voxels``).
    """

    def __init__(self, device, *, anchored: bool, max_voxels: int, max_probes: int, ray: bool, refine: bool):
        self.device, self.anchored = device, bool(anchored)
        self.max_voxels, self.max_probes = int(max_voxels), int(max_probes)
        self.ray, self.refine = bool(ray), bool(refine)
        self.capacity = 0
        self.corr: Correspondences | None = None
        self.voxels: VoxelBuffers | None = None

    def allocate(self, capacity: int, num_scales: int, num_samples) -> None:
        """Zeroed buffers for ``capacity`` correspondences and ``num_scales`` scales; ``num_samples`` is the int32 [1]
        count the lift fills them to (``StepCounters.num_samples``)."""
        d, P, S = self.device, int(capacity), int(num_scales)
        self.capacity = P
        T = next_pow2(2 * P)  # load <= 0.5 even if every correspondence had its own voxel
        A = P if self.anchored else 1
        self.ps = wp.zeros(P, dtype=wp.vec3d, device=d)
        self.pd = wp.zeros(P, dtype=wp.vec3d, device=d)
        self.cam = wp.zeros(P, dtype=wp.int32, device=d)
        self.valid = wp.zeros(P, dtype=wp.int32, device=d)
        self.static = wp.zeros(P, dtype=wp.int32, device=d)
        self.owner = wp.zeros(A, dtype=wp.vec3d, device=d)
        self.gid = wp.full(A, -1, dtype=wp.int32, device=d)
        self.home = wp.zeros(A, dtype=wp.int32, device=d)
        self.pk = wp.zeros(A, dtype=wp.vec3d, device=d)
        self.slot = wp.zeros((S, P), dtype=wp.int32, device=d)
        self.vid = wp.zeros((S, P), dtype=wp.int32, device=d)
        self.table_keys = wp.full((S, T), -1, dtype=wp.int64, device=d)
        self.table_vid = wp.zeros((S, T), dtype=wp.int32, device=d)
        self.corr = Correspondences(self.ps, self.pd, self.cam, self.valid, self.static, num_samples)
        self.corr_arg = self.corr.arg_value()
        self.links_arg = self.links_value()
        self.table = self.table_value()
        self.voxels = VoxelBuffers(d, ray=self.ray, refine=self.refine)
        self.voxels.allocate(S, min(P, self.max_voxels))

    def links_value(self):
        """The ``@wp.struct`` ``AnchorLinksArg`` (kernels/anchor.py) over the anchored lift's per-sample outputs
        (owner, gid, home, pk). Built once per allocation."""
        a = k_anchor.AnchorLinksArg()
        a.owner, a.gid, a.home, a.pk = self.owner, self.gid, self.home, self.pk
        return a

    def table_value(self):
        """The ``@wp.struct`` ``VoxelHash`` (kernels/voxel_hash.py) over ``table_keys`` / ``table_vid`` with the
        probing limit ``max_probes``: what the insert fills and the update looks voxels up in. Built once per
        allocation."""
        table = k_hash.VoxelHash()
        table.keys, table.vid, table.max_probes = self.table_keys, self.table_vid, int(self.max_probes)
        return table

    def grow(self, samples: int, num_scales: int, num_samples) -> None:
        """Reallocate (to the next power of two, at least 1024) when a frame brings more than :attr:`capacity`
        correspondences (a capacity of 0, after a change of scales, reallocates at the next frame with samples)."""
        if samples > self.capacity or self.corr is None:
            self.allocate(next_pow2(max(samples, 1024)), num_scales, num_samples)

    def invalidate(self) -> None:
        """Force a reallocation by the next :meth:`grow` that brings samples (the number of scales changed)."""
        self.capacity = 0

    def points(self, key: str):
        """The [P] vec3d points that pick the voxels: ``"pd"`` (the paper), ``"ps"`` or ``"owner"`` (anchored)."""
        return {"pd": self.pd, "ps": self.ps, "owner": self.owner}[key]


class GaussianBuffers:
    """Per-Gaussian state of the update, [N] each (N = :attr:`count`): which scale moved each Gaussian and, for the
    anchored update, the per-Gaussian votes, scale scores and corrections (kernels/attribution.py).

    Attributes:
        selected: int32 scale index taken in the last step, -1 none.
        moved: int32 1 where a moving voxel moved the Gaussian.
        obs, still, home: int32 this frame's observations, those showing no motion, those at their keyframe pixel
            (votes; zeroed per frame).
        hold: int32 the vote state: 0 unseen, 1 still, 2 moving, 3 home (kernels/update.py).
        moving_run: int32 consecutive frames observed moving (hysteresis of ``moving_frames``; zeroed per keyframe).
        score: float64 [N, S] own-observation residual per scale (rule "own"), m^2.
        score_fixed: int64 [N, 2 S] the same as it accumulates, fixed point (kernels/fixed_point.py).
        score_count: int32 [N, S] observations scored.
        corr_fixed: int64 [N, 24] the normal equations of each Gaussian's correction (``gaussian_prior``), fixed point.
        corr_n: int32 [1] Gaussians corrected.
        no_hold, no_score, no_pose: the [1] placeholders a kernel gets for a group it is told not to read.
        vote_count: the N of the last votes computed (None: none yet): the votes are used only for that many.

    ``votes``, ``scores`` and ``corrections`` say which groups the configuration uses; the others hold nothing.
    """

    def __init__(self, device, *, votes: bool, scores: bool, corrections: bool):
        d = self.device = device
        self.votes, self.scores, self.corrections = bool(votes), bool(scores), bool(corrections)
        self.count, self.num_scales = -1, -1
        self.selected = None
        self.vote_count: int | None = None
        self.no_hold = wp.zeros(1, dtype=wp.int32, device=d)
        self.no_score = (wp.zeros((1, 1), dtype=wp.float64, device=d), wp.zeros((1, 1), dtype=wp.int32, device=d))
        self.no_pose = (wp.zeros(1, dtype=wp.vec3, device=d), wp.zeros(1, dtype=wp.vec4, device=d))

    def allocate(self, count: int, num_scales: int) -> None:
        """Zeroed arrays of the groups in use for ``count`` Gaussians and ``num_scales`` scales."""
        d, N, S = self.device, int(count), int(num_scales)
        self.count, self.num_scales = N, S
        self.selected = wp.zeros(N, dtype=wp.int32, device=d)
        self.moved = wp.zeros(N, dtype=wp.int32, device=d)
        if self.votes:
            self.obs = wp.zeros(N, dtype=wp.int32, device=d)
            self.still = wp.zeros(N, dtype=wp.int32, device=d)
            self.hold = wp.zeros(N, dtype=wp.int32, device=d)
            self.moving_run = wp.zeros(N, dtype=wp.int32, device=d)
            self.home = wp.zeros(N, dtype=wp.int32, device=d)
            self.vote_count = None
        if self.scores:
            self.score = wp.zeros((N, S), dtype=wp.float64, device=d)
            self.score_count = wp.zeros((N, S), dtype=wp.int32, device=d)
            self.score_fixed = wp.zeros((N, 2 * S), dtype=wp.int64, device=d)
        if self.corrections:
            self.corr_fixed = wp.zeros((N, 24), dtype=wp.int64, device=d)
            self.corr_n = wp.zeros(1, dtype=wp.int32, device=d)

    def grow(self, count: int, num_scales: int) -> None:
        """Reallocate when the number of Gaussians or of scales changed (a new keyframe)."""
        if count != self.count or num_scales != self.num_scales:
            self.allocate(count, num_scales)

    def hold_state(self, count: int):
        """(state int32 [N], use it 0 / 1) for the update kernel: the votes of this frame, or the placeholder."""
        if self.votes and self.vote_count == count:
            return self.hold, 1
        return self.no_hold, 0

    def reset_keyframe(self) -> None:
        """A new keyframe: the moving-frame runs start again."""
        if self.votes and self.count >= 0:
            self.moving_run.zero_()


class KeyframeMaps:
    """The anchored update's maps of one keyframe (kernels/anchor.py): per input camera its depth, opacity and owning
    Gaussian at the depth render's resolution [C, Hd, Wd], the origin maps and the painted block vectors at full
    resolution [C, H, W], and the keyframe pose of every Gaussian [N].

    Attributes:
        depth: float32 z-depth, metres (0: nothing hit).
        alpha: float32 accumulated opacity.
        id: int32 Gaussian of the largest weight (-1: none).
        means: vec3 [N] keyframe means, metres; quats: vec4 [N] keyframe quaternions (wxyz).
        origin: vec2 O_t, the keyframe pixel of each pixel's content (UNKNOWN where lost).
        origin_next: vec2 the chain's output, swapped with ``origin`` every frame.
        pixel_mv: vec2 this frame's block vectors painted over their pixels, pixels.
        covered: int32 1 where a block of this frame covers the pixel (0: intra / new content).
        smooth_mv: vec2 the smoothed field (``mv_smoothing`` > 0; None otherwise).
        refined_mv: vec2 the field refined on the decoded pictures (``mv_refine`` != 0; None otherwise).
        arg: the ``KeyframeArg`` ``@wp.struct`` the anchored lift reads (kernels/anchor.py; its origin follows
            :meth:`swap_origins`).
    """

    def __init__(self, device, *, smoothing: bool, refine: bool = False):
        self.device, self.smoothing, self.refine = device, bool(smoothing), bool(refine)
        self.depth = None

    def matches(self, depth_shape, count: int) -> bool:
        """Whether the maps were allocated for renders of ``depth_shape`` and ``count`` Gaussians."""
        return self.depth is not None and self.depth.shape == depth_shape and self.means.shape[0] == count

    def allocate(self, cameras: int, height: int, width: int, render, count: int) -> None:
        """Maps for ``cameras`` x ``height`` x ``width`` pixels, renders shaped as ``render`` (a ``RenderBuffers`` of
        mode "depth+id") and ``count`` Gaussians."""
        d, C, H, W = self.device, int(cameras), int(height), int(width)
        self.depth = wp.empty_like(render.depth)
        self.alpha = wp.empty_like(render.alpha)
        self.id = wp.empty_like(render.gaussian_id)
        self.means = wp.empty(count, dtype=wp.vec3, device=d)
        self.quats = wp.empty(count, dtype=wp.vec4, device=d)
        self.origin = wp.empty((C, H, W), dtype=wp.vec2, device=d)
        self.origin_next = wp.empty((C, H, W), dtype=wp.vec2, device=d)
        self.pixel_mv = wp.zeros((C, H, W), dtype=wp.vec2, device=d)
        self.covered = wp.zeros((C, H, W), dtype=wp.int32, device=d)
        self.smooth_mv = wp.zeros_like(self.pixel_mv) if self.smoothing else None
        self.refined_mv = wp.zeros_like(self.pixel_mv) if self.refine else None
        self.arg = self.arg_value((W, H))

    def arg_value(self, image_size: tuple[int, int]):
        """The ``@wp.struct`` ``KeyframeArg`` (kernels/anchor.py) over these maps (origin, depth, alpha, owner id,
        keyframe pose) with the scale from full-resolution pixels ``image_size`` (W, H) to the depth maps'. Built once
        per allocation; its origin field follows :meth:`swap_origins`."""
        W, H = image_size
        a = k_anchor.KeyframeArg()
        a.origin, a.depth, a.alpha, a.gid = self.origin, self.depth, self.alpha, self.id
        a.depth_scale = wp.vec2d(self.depth.shape[2] / W, self.depth.shape[1] / H)
        a.means, a.quats = self.means, self.quats
        return a

    def swap_origins(self) -> None:
        """O_t becomes the input of the next frame's chain."""
        self.origin, self.origin_next = self.origin_next, self.origin
        self.arg.origin = self.origin


def upload_pictures(images, device_img, host_img, where: str) -> np.ndarray:
    """Frame t's decoded pictures (uint8 [H, W, 3] RGB per camera, rig order, e.g. views of the process decoder's
    shared memory; None for a camera whose stream ended or broke) into ``device_img`` (a uint8 [C, H, W, 3] Warp
    array): each copied once into ``host_img`` (its host staging, a uint8 Warp array of the same shape, pinned on a
    CUDA device: then one copy to the device for all of them) or, with ``host_img`` None (the CPU device), straight
    into ``device_img``. Missing cameras are zero; where no camera has a picture nothing is written. Returns the
    int32 [C] mask of the cameras with a picture; raises ValueError (``where`` names the caller) for a count or a
    shape other than the rig's, before anything is written. Shared by the photometric refinement and the
    motion-vector refinement."""
    C, H, W = device_img.shape[:3]
    if len(images) != C:
        raise ValueError(f"{where}: got {len(images)} pictures, the train rig has {C} cameras")
    ok = np.ones(C, np.int32)
    for c, im in enumerate(images):
        if im is None:  # its samples sit out this frame
            ok[c] = 0
        elif np.shape(im) != (H, W, 3):
            raise ValueError(f"{where}: camera {c}'s picture has shape {np.shape(im)}, the rig's is {(H, W, 3)}")
    if not ok.any():
        return ok
    dst = (host_img if host_img is not None else device_img).numpy()
    for c, im in enumerate(images):
        dst[c] = 0 if im is None else im
    if host_img is not None:
        wp.copy(device_img, host_img)
    return ok


class PictureBuffers:
    """Frame t's decoded train pictures on the device, uploaded once per frame (:meth:`upload`) for every stage that
    reads them (the vector refinement, the photometric refinement, the tracker). Every reader takes their Rec. 601
    luminance on the device (kernels/photo.py ``rgb_luminance``), so the RGB bytes are what crosses the bus.

    Attributes:
        img: uint8 [C, H, W, 3] the pictures, RGB (zero for a camera without one).
        img_host: uint8 [C, H, W, 3] their host staging (:func:`host_twin`: pinned on CUDA; None where not
            ``staged``, the CPU device, which writes ``img`` directly).
        camera_ok: int32 [C] 1 where camera c had a picture at the last upload (0: its samples sit out); copied to
            the device only when it changes (every camera has its picture in most frames).
        ok: bool [C] the same on the host.
        uploads: how many uploads ran (what a test counts: one per frame).
    """

    def __init__(self, cameras: int, height: int, width: int, device, staged: bool | None = None):
        C, H, W, d = int(cameras), int(height), int(width), device
        self.img = wp.zeros((C, H, W, 3), dtype=wp.uint8, device=d)
        staged = d.is_cuda if staged is None else bool(staged)
        twin = host_twin(self.img, staged)  # ValueError for a CUDA device without a staging
        self.img_host = twin if staged else None
        self.camera_ok = wp.ones(C, dtype=wp.int32, device=d)
        self.camera_ok_host = np.ones(C, np.int32)  # what camera_ok holds
        self.ok = np.zeros(C, bool)
        self.uploads = 0

    def upload(self, images, where: str) -> np.ndarray:
        """``images`` (uint8 [H, W, 3] RGB per camera, rig order; None for a camera without one) to :attr:`img` and
        :attr:`camera_ok` (:func:`upload_pictures`; ``where`` names the caller in its errors). Returns :attr:`ok`."""
        ok = upload_pictures(images, self.img, self.img_host, where)
        if not np.array_equal(ok, self.camera_ok_host):
            self.camera_ok.assign(ok)
            self.camera_ok_host = ok
        self.ok = ok.astype(bool)
        self.uploads += 1
        return self.ok


@dataclass
class FrameInput:
    """One frame's input to the motion update, built once per frame by the front (:class:`~codgs_warp.motion.
    MotionUpdater`) and handed to its strategy and to every refinement stage.

    Attributes:
        motions: the codec blocks, one object per camera (rig order) with ``dst``, ``src`` float32 [M, 2] block
            centres (pixels) and ``size`` int32 [M, 2] (e.g. ``codec.FrameMotion``); None for a keyframe.
        images: the decoded pictures on the host, uint8 [H, W, 3] RGB per camera (None where a camera has none; None:
            no pictures came).
        pictures: the :class:`PictureBuffers` holding ``images`` on the device, uploaded once for this frame (None
            where nothing reads pictures).
        near: the near plane of the update's renders and of the photometric projection, metres.
        coverage: whether a codec fit runs on this frame (the anchored blocks' coverage is this frame's; False where a
            refinement runs alone).
        means: float64 [N, 3] the keyframe means read back once (keyframes only; None otherwise).
    """

    motions: Any
    images: Any
    pictures: PictureBuffers | None
    near: float
    coverage: bool = True
    means: np.ndarray | None = None

    @property
    def has_pictures(self) -> bool:
        """Whether some camera has a picture of this frame on the device."""
        return self.pictures is not None and self.images is not None and any(im is not None for im in self.images)

    @property
    def all_pictures(self) -> bool:
        """Whether every camera has a picture of this frame (what a keyframe's reference samples need)."""
        return self.images is not None and all(im is not None for im in self.images)


class DecodedLuminance:
    """The luminance of the decoded train pictures of frames t (``cur``) and t-1 (``prev``), float32 [C, H, W] in
    [0, 1] each, for the motion-vector refinement (kernels/mv_refine.py), and per camera whether both pictures are
    there (``camera_ok``, int32 [C]: a camera whose stream ended or broke sits the frame out).

    :meth:`load` reads frame t's pictures (the front's :class:`PictureBuffers`) into ``cur``; :meth:`advance` makes
    them frame t+1's ``prev``; :meth:`restart` forgets ``prev`` (a keyframe without pictures)."""

    def __init__(self, device):
        self.device = device
        self.cur = self.prev = self.camera_ok = None
        self._ok_cur = self._ok_prev = self._ok_device = None

    @property
    def ready(self) -> bool:
        """Whether frame t and frame t-1 both have a picture for some camera."""
        return self._ok_cur is not None and self._ok_prev is not None and bool((self._ok_cur & self._ok_prev).any())

    def restart(self) -> None:
        """No frame t-1 pictures (the next :meth:`load` cannot be refined against anything)."""
        self._ok_prev = None

    def load(self, pictures: PictureBuffers, has_pictures: bool = True) -> None:
        """Frame t's pictures (``pictures.img`` uint8 [C, H, W, 3], uploaded by the front; ``has_pictures`` False:
        none came, every camera sits out) into ``cur``, and ``camera_ok`` for the pair."""
        C, H, W = pictures.img.shape[:3]
        d = wp.get_device(self.device)
        if self.cur is None or self.cur.shape != (C, H, W):
            self.cur = wp.zeros((C, H, W), dtype=wp.float32, device=d)
            self.prev = wp.zeros((C, H, W), dtype=wp.float32, device=d)
            self.camera_ok = wp.zeros(C, dtype=wp.int32, device=d)
            self._ok_prev = None
            self._ok_device = np.zeros(C, np.int32)  # what camera_ok holds: copied only when it changes
        ok = pictures.ok.copy() if has_pictures else np.zeros(C, bool)
        self._ok_cur = ok
        if ok.any():
            wp.launch(picture_luminance, dim=(C, H, W), inputs=[pictures.img], outputs=[self.cur], device=d)
        both = (ok & self._ok_prev if self._ok_prev is not None else np.zeros(C, bool)).astype(np.int32)
        if not np.array_equal(both, self._ok_device):
            self.camera_ok.assign(both)
            self._ok_device = both

    def advance(self) -> None:
        """Frame t's pictures become the next frame's t-1."""
        if self.cur is None:
            return
        self.cur, self.prev = self.prev, self.cur
        self._ok_prev, self._ok_cur = self._ok_cur, None


class DeviceRig:
    """The train rig on the device, [C] float64 arrays uploaded once per run: what back-projects a pixel (the lifts,
    the photometric reference samples) and what projects a point (the photometric kernels).

    Attributes:
        lift: the :class:`RigArrays` (K^-1 mat33d, camera->world rotation mat33d, camera centre vec3d, metres).
        K: mat33d [C] intrinsics, pixels.
        view_R: mat33d [C] world->camera rotation; view_t: vec3d [C] world->camera translation, metres.
        width, height: W, H of the full-resolution pictures, pixels.
    """

    def __init__(self, cameras, device):
        c2w, V = cameras.cam_to_world, np.asarray(cameras.viewmats, np.float64)
        self.lift = RigArrays(
            wp.array(np.linalg.inv(np.asarray(cameras.Ks, np.float64)), dtype=wp.mat33d, device=device),
            wp.array(np.ascontiguousarray(c2w[:, :3, :3]), dtype=wp.mat33d, device=device),
            wp.array(np.ascontiguousarray(c2w[:, :3, 3]), dtype=wp.vec3d, device=device),
        )
        self.K = wp.array(np.asarray(cameras.Ks, np.float64), dtype=wp.mat33d, device=device)
        self.view_R = wp.array(np.ascontiguousarray(V[:, :3, :3]), dtype=wp.mat33d, device=device)
        self.view_t = wp.array(np.ascontiguousarray(V[:, :3, 3]), dtype=wp.vec3d, device=device)
        self.width, self.height = int(cameras.width), int(cameras.height)

    def photo_value(self, near: float):
        """The ``@wp.struct`` ``PhotoRig`` (kernels/photo.py) over the projection arrays, with the near plane ``near``
        (metres) below which a sample is not seen."""
        r = k_photo.PhotoRig()
        r.K, r.view_R, r.view_t = self.K, self.view_R, self.view_t
        r.width, r.height = self.width, self.height
        r.near = wp.float64(float(near))
        return r


class PhotoBuffers:
    """The photometric refinement's per-frame device state (kernels/photo.py), per train camera: C cameras of H x W
    full-resolution pixels, allocated once by the refiner.

    Attributes:
        lum: float32 [C, H, W] frame t's luminance under the 3 x 3 binomial blur, in [0, 1].
        key_lum: float32 [C, H, W] the keyframe's, the same blur.
        grad: vec2 [C, H, W] the gradient of ``lum``, luminance per pixel.
        blur_tmp: float32 [C, H, W] the first pass of a separable tent blur.
        exposure: vec2d [C] (gain, offset) per camera: keyframe luminance -> frame t ((1, 0) without the exposure fit).
        exposure_sums: int64 [C, 10] the exposure fit's normal equations, fixed point (kernels/fixed_point.py).
        sigma: float64 [1] the pictures' noise, luminance.
        hist, hist_all: int32 [HIST_BINS] residual histograms of the still samples and of all samples.
        totals: int64 [1, 10] the level's cost sums, fixed point: squared residuals at the keyframe / codec / refined
            poses, samples, and at the chosen pose (luminance^2, samples).
        choices: int32 [3] voxels per choice (keyframe pose, codec fit, refined).
        no_depth: float32 [1, 1, 1], no_cover: int32 [1, 1, 1], no_state: int32 [1]: the placeholders a kernel gets
            for an input it is told not to read.
    """

    def __init__(self, cameras: int, height: int, width: int, device):
        C, H, W, d = int(cameras), int(height), int(width), device
        self.lum = wp.zeros((C, H, W), dtype=wp.float32, device=d)
        self.key_lum = wp.zeros((C, H, W), dtype=wp.float32, device=d)
        self.grad = wp.zeros((C, H, W), dtype=wp.vec2, device=d)
        self.blur_tmp = wp.zeros((C, H, W), dtype=wp.float32, device=d)
        self.exposure = wp.array(np.tile([1.0, 0.0], (C, 1)), dtype=wp.vec2d, device=d)
        self.exposure_sums = wp.zeros((C, 10), dtype=wp.int64, device=d)
        self.sigma = wp.zeros(1, dtype=wp.float64, device=d)
        self.hist = wp.zeros(k_photo.HIST_BINS, dtype=wp.int32, device=d)
        self.hist_all = wp.zeros(k_photo.HIST_BINS, dtype=wp.int32, device=d)
        self.totals = wp.zeros((1, 10), dtype=wp.int64, device=d)
        self.choices = wp.zeros(3, dtype=wp.int32, device=d)
        self.no_depth = wp.zeros((1, 1, 1), dtype=wp.float32, device=d)
        self.no_cover = wp.zeros((1, 1, 1), dtype=wp.int32, device=d)
        self.no_state = wp.zeros(1, dtype=wp.int32, device=d)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of the pictures."""
        return tuple(self.lum.shape)

    def frame_value(self, occlusion_tol: float, camera_ok, covered=None):
        """The ``@wp.struct`` ``PhotoFrame`` (kernels/photo.py) of this frame's pictures (``lum``, ``grad``,
        ``exposure``; ``camera_ok`` int32 [C] the cameras with a picture) without depth (the refiner points it at its
        occlusion renders), with the relative depth tolerance ``occlusion_tol`` and ``covered`` (int32 [C, H, W] codec
        block coverage; None: no test)."""
        f = k_photo.PhotoFrame()
        f.lum, f.grad, f.exposure = self.lum, self.grad, self.exposure
        f.depth = f.depth_refined = self.no_depth
        f.use_depth = 0
        f.occlusion_tol = wp.float64(float(occlusion_tol))
        f.covered = covered if covered is not None else self.no_cover
        f.use_covered = 1 if covered is not None else 0
        f.camera_ok = camera_ok
        return f


@dataclass
class PhotoLevel:
    """One scale of the photometric refinement: the voxels of the GOP at ``scale_m`` and their device state.

    Attributes:
        scale_m: voxel size, metres.
        gauss_vid: int32 [N] voxel of each Gaussian's keyframe mean (-1: none), device.
        num_voxels: V, occupied voxels.
        blur_px: radius of the tent blur this level adds to the pictures, pixels (0 at the finest level; coarser
            levels blur in proportion to their voxels, which widens the basin of their steps).
        samples: the ``PhotoSamples`` struct with this level's voxel of every sample ([P] each).
        voxels: the ``PhotoVoxels`` struct ([V] state; the normal equations [V, 2 x 32] and the costs [V, 2 x 7] as
            fixed-point sums; :meth:`allocate`).
        centre_sum: int64 [V, 6] scratch of the voxel centres (fixed-point sums of the means, kernels/fixed_point.py).
        lum, grad: float32 / vec2 [C, H, W] this level's blurred luminance of frame t and its gradient (the finest
            level shares the :class:`PhotoBuffers`' own).
        active, active_count: the ``PhotoSamples`` the frame's sample passes read and how many (``samples`` and P by
            default; with ``photo_enter="moved"`` the entered voxels' samples gathered into ``entry.compact``).
        entry: the :class:`PhotoEntry` of ``photo_enter="moved"`` (None: every voxel enters).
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
    active: object = None
    active_count: int = 0
    entry: PhotoEntry | None = None

    def allocate(self, buffers: PhotoBuffers, device) -> None:
        """The level's ``PhotoVoxels`` (at least one voxel) and centre sums, and its pictures: its own [C, H, W]
        luminance and gradient where it blurs, the ``buffers``' where it does not."""
        V, d = max(self.num_voxels, 1), device
        vox = k_photo.PhotoVoxels()
        vox.center = wp.zeros(V, dtype=wp.vec3d, device=d)
        vox.count = wp.zeros(V, dtype=wp.int32, device=d)
        vox.rot = wp.zeros(V, dtype=wp.mat33d, device=d)
        vox.shift = wp.zeros(V, dtype=wp.vec3d, device=d)
        vox.omega = wp.zeros(V, dtype=wp.vec3d, device=d)
        vox.active = wp.zeros(V, dtype=wp.int32, device=d)
        vox.moments = wp.zeros((V, 2 * k_photo.PHOTO_MOMENTS), dtype=wp.int64, device=d)
        vox.costs = wp.zeros((V, 2 * 7), dtype=wp.int64, device=d)
        vox.choice = wp.ones(V, dtype=wp.int32, device=d)
        vox.size = wp.float64(self.scale_m)
        self.voxels, self.centre_sum = vox, wp.zeros((V, 6), dtype=wp.int64, device=d)
        if self.blur_px:
            self.lum = wp.zeros(buffers.shape, dtype=wp.float32, device=d)
            self.grad = wp.zeros(buffers.shape, dtype=wp.vec2, device=d)
        else:
            self.lum, self.grad = buffers.lum, buffers.grad


class PhotoEntry:
    """A level's state of the entry test (``photo_enter="moved"``, kernels/photo.py ``enter_photo_voxels``): its
    samples sorted by voxel once per GOP, and per frame which voxels enter and their samples gathered.

    Attributes:
        order: int32 [P'] the filled sample slots sorted by voxel; start: int32 [V + 1] each voxel's run in it.
        moved: int32 [V] 1 where the codec moved the voxel this frame; costs: int64 [V, 4] its slots' Huber cost at
            their start and their count, fixed point; counts / ends: int32 [V] the entered voxels' samples and their
            inclusive scan.
        totals: int32 [2] voxels and samples entered this frame.
        compact: the ``PhotoSamples`` of the entered voxels ([P'] capacity, the first ``totals[1]`` filled).
    """

    def __init__(self, samples, num_voxels: int, device):
        V, d = max(int(num_voxels), 1), device
        gid, vid = samples.gid.numpy(), samples.vid.numpy()
        order, start = sort_samples_by_voxel(gid, vid, V)
        self.order = wp.array(order.astype(np.int32), dtype=wp.int32, device=d)
        self.start = wp.array(start, dtype=wp.int32, device=d)
        self.moved, self.counts, self.ends = (wp.zeros(V, dtype=wp.int32, device=d) for _ in range(3))
        self.costs = wp.zeros((V, 4), dtype=wp.int64, device=d)
        self.totals = wp.zeros(2, dtype=wp.int32, device=d)
        n = max(len(order), 1)
        c = k_photo.PhotoSamples()
        c.point, c.ref = wp.zeros(n, dtype=wp.vec3d, device=d), wp.zeros(n, dtype=wp.float32, device=d)
        c.gid, c.vid, c.cam = (wp.zeros(n, dtype=wp.int32, device=d) for _ in range(3))
        self.compact = c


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


class PhotoKeyframe:
    """What a keyframe fixes for the photometric refinement's GOP.

    Attributes:
        means: vec3 [N] keyframe means, metres; quats: vec4 [N] keyframe quaternions (wxyz).
        anchor: vec3d the keyframe's reference point, metres (the voxel centres are summed relative to it).
        gauss_costs: int64 [N, 8] each Gaussian's own cost sums, fixed point (the per-Gaussian vetoes; [1, 8] without).
        levels: the :class:`PhotoLevel` list, coarse to fine.
        samples: the finest level's ``PhotoSamples``; num_samples: P, sample slots (C x ceil(H / s) x ceil(W / s)).
        slot_grid: (C, Hs, Ws) the slots' grid; stride: s, pixels between slots (the entry screen's pixels).
    """

    def __init__(self, gaussians, reference, *, per_gaussian: bool, device):
        self.means, self.quats = wp.clone(gaussians.means), wp.clone(gaussians.quats)
        self.anchor = wp.vec3d(*[float(x) for x in np.asarray(reference, np.float64)])
        self.gauss_costs = wp.zeros((gaussians.count if per_gaussian else 1, 8), dtype=wp.int64, device=device)
        self.device = device
        self.levels: list[PhotoLevel] = []
        self.samples = None
        self.num_samples = 0
        self.slot_grid: tuple[int, int, int] = (0, 0, 0)
        self.stride = 1

    def build_levels(self, means: np.ndarray, reference, scale_m: float, count: int, buffers: PhotoBuffers) -> None:
        """:attr:`levels`, coarse to fine: ``count`` levels of the keyframe ``means`` (float64 [N, 3], metres) in
        cells of twice the size per level above the finest ``scale_m`` (metres), each level's cells centred on
        ``reference`` [3] (as the codec's voxel grids), with their device state and, blurred levels, their pictures
        (:meth:`PhotoLevel.allocate` on ``buffers``)."""
        d, L = self.device, int(count)
        self.levels = []
        for lev in range(L):
            size = float(scale_m) * 2.0 ** (L - 1 - lev)
            vid, V = photo_voxel_ids(means, np.asarray(reference, np.float64) - 0.5 * size, size)
            blur = 0 if lev == L - 1 else 2 ** (L - 1 - lev)
            level = PhotoLevel(
                scale_m=size, gauss_vid=wp.array(vid, dtype=wp.int32, device=d), num_voxels=V, blur_px=blur
            )
            level.allocate(buffers, d)
            self.levels.append(level)

    def pose_value(self, gaussians):
        """The ``@wp.struct`` ``PhotoPose`` (kernels/photo.py): the keyframe pose and ``gaussians``' current one."""
        p = k_photo.PhotoPose()
        p.key_means, p.key_quats, p.means, p.quats = self.means, self.quats, gaussians.means, gaussians.quats
        return p


class TrackBuffers:
    """The photometric tracker's per-frame state (kernels/track.py), per train camera: C cameras of H x W
    full-resolution pixels and L levels of blur, allocated once by the tracker.

    Attributes:
        camera_ok: int32 [C] 1 where camera c has frame t's picture (0: its samples sit out; the pictures' own).
        blur_tmp: float32 [C, H, W] the first pass of a separable tent blur.
        blur: int [L] each level's tent-blur radius, pixels, coarse to fine (0: the finest, the pictures' own 3 x 3
            blur).
        lum: L x float32 [C, H, W] frame t's luminance at each level's blur, in [0, 1]; grad: L x vec2 [C, H, W]
            their gradients, luminance per pixel.
        hist, hist_all: int32 [HIST_BINS] residual histograms of the still voxels' samples and of all samples.
        sigma: float64 [1] the pictures' noise, luminance; sigma_value: its host copy (one read per frame).
        huber: the Huber scale of the cost passes, luminance (``track_huber`` x sigma; 1 for the noise pass).
        use_visible: whether this frame's cost passes read the samples' visibility (an occlusion render ran).
    """

    def __init__(self, cameras: int, height: int, width: int, levels: int, device):
        C, H, W, L, d = int(cameras), int(height), int(width), int(levels), device
        self.camera_ok = None
        self.blur_tmp = wp.zeros((C, H, W), dtype=wp.float32, device=d)
        self.blur = [2 ** (L - 1 - lev) if lev < L - 1 else 0 for lev in range(L)]
        self.lum = [wp.zeros((C, H, W), dtype=wp.float32, device=d) for _ in range(L)]
        self.grad = [wp.zeros((C, H, W), dtype=wp.vec2, device=d) for _ in range(L)]
        self.hist = wp.zeros(k_photo.HIST_BINS, dtype=wp.int32, device=d)
        self.hist_all = wp.zeros(k_photo.HIST_BINS, dtype=wp.int32, device=d)
        self.sigma = wp.zeros(1, dtype=wp.float64, device=d)
        self.sigma_value = 0.0
        self.huber = 1.0
        self.use_visible = False

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of the pictures."""
        return tuple(self.lum[0].shape)

    def frame_value(self, level: int, use_visible: bool):
        """The ``@wp.struct`` ``TrackFrame`` (kernels/track.py) of ``level`` (0 coarsest; -1 the finest) of this
        frame's pictures, at the current :attr:`huber` scale; ``use_visible``: the cost passes read the samples'
        visibility."""
        level = level % len(self.blur)
        f = k_track.TrackFrame()
        f.lum, f.grad, f.camera_ok = self.lum[level], self.grad[level], self.camera_ok
        f.level = level
        f.huber = wp.float64(self.huber)
        f.use_visible = 1 if use_visible else 0
        return f


def sort_samples_by_voxel(gid: np.ndarray, vid: np.ndarray, V: int) -> tuple[np.ndarray, np.ndarray]:
    """(order, start): the slots of the filled samples (``gid`` >= 0) sorted by voxel ``vid``, then by owner
    ``gid`` (each Gaussian's samples a contiguous run), ties in slot order (the order, and so every per-voxel sum, is
    fixed by the keyframe), and the [V + 1] segment starts."""
    gid, vid = np.asarray(gid), np.asarray(vid)
    slots = np.nonzero(gid >= 0)[0]
    order = slots[np.lexsort((slots, gid[slots], vid[slots]))]
    start = np.searchsorted(np.asarray(vid)[order], np.arange(V + 1)).astype(np.int32)
    return order, start


class TrackKeyframe:
    """What a keyframe fixes for the tracker's GOP (kernels/track.py), and the voxels' state it carries across frames.

    Attributes:
        scale_m: voxel size, metres; num_voxels: V, occupied voxels.
        gauss_vid: int32 [N] voxel of each Gaussian's keyframe mean (-1: none).
        means, quats: vec3 / vec4 [N] the keyframe pose (metres, wxyz).
        codec_means, codec_quats: vec3 / vec4 [N] this frame's codec pose (copied in per frame).
        stay: int32 [max(N, 1)] 1 where a Gaussian stayed put this frame by its own samples (``track_attribution``).
        samples: the ``TrackSamples`` sorted by voxel ([P] each, ``ref`` [L, P], ``start`` [V + 1], ``chunk_voxel`` /
            ``chunk_begin`` [max(K, 1)]); num_samples: P; num_chunks: K, the chunks of at most ``TRACK_CHUNK``
            contiguous samples of one voxel that the passes give a thread each (:meth:`chunk_table`).
        voxels: the ``TrackVoxels`` ([max(V, 1)] each; ``stats`` [V, TRACK_STATS], ``sums`` [V, 2 TRACK_SUMS]).
        schedule: the :class:`TrackSchedule` of :attr:`samples` (this frame's chunks that the passes launch over).
        gauss_sums: int64 [max(N, 1), 6] the attribution's per-Gaussian fixed-point sums (zero between frames).
        donor: int32 [max(V, 1)] per voxel without samples, the nearest neighbour with samples whose choice it takes
            (``track_unseen="follow"``; -1: none, or it has samples); None where the knob is off.
    """

    def __init__(self, gaussians, vid: np.ndarray, num_voxels: int, scale_m: float, device):
        self.device = device
        self.scale_m, self.num_voxels = float(scale_m), int(num_voxels)
        self.gauss_vid = wp.array(vid, dtype=wp.int32, device=device)
        self.means, self.quats = wp.clone(gaussians.means), wp.clone(gaussians.quats)
        self.stay = wp.zeros(max(gaussians.count, 1), dtype=wp.int32, device=device)
        self.codec_means, self.codec_quats = wp.clone(gaussians.means), wp.clone(gaussians.quats)
        self.gauss_sums = wp.zeros((max(gaussians.count, 1), 6), dtype=wp.int64, device=device)
        self.samples = self.voxels = self.schedule = None
        self.num_samples = self.num_chunks = 0
        self.donor = None

    @staticmethod
    def chunk_table(start: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray]:
        """(chunk_voxel, chunk_begin) int32 [K]: voxel v's segment ``start[v]`` .. ``start[v + 1]`` - 1 cut into
        ceil(n_v / ``chunk``) chunks of ``chunk`` contiguous samples (its last one shorter), voxels ascending, chunks
        of a voxel in order; a voxel without samples has none."""
        start = np.asarray(start, np.int64)
        n = np.diff(start)
        per = (n + chunk - 1) // chunk
        voxel = np.repeat(np.arange(len(n)), per)
        first = np.cumsum(per) - per  # each voxel's first chunk
        begin = start[voxel] + (np.arange(len(voxel)) - first[voxel]) * chunk
        return voxel.astype(np.int32), begin.astype(np.int32)

    def set_samples(self, point, refs, gid, vid, cam, means, vid_g) -> None:
        """The device samples (host ``point`` [P, 3], ``refs`` [L, P], ``gid``, ``vid``, ``cam`` [P]) sorted by voxel,
        and the voxels at the identity: their centroids of the keyframe ``means`` [N, 3] (metres) and their Gaussians
        by voxel (``vid_g`` [N])."""
        d, V = self.device, self.num_voxels
        order, start = sort_samples_by_voxel(gid, vid, V)
        sm = k_track.TrackSamples()
        sm.point = wp.array(point[order], dtype=wp.vec3d, device=d)
        sm.ref = wp.array(np.ascontiguousarray(refs[:, order]), dtype=wp.float32, device=d)
        sm.gid = wp.array(gid[order], dtype=wp.int32, device=d)
        sm.vid = wp.array(vid[order], dtype=wp.int32, device=d)
        sm.cam = wp.array(cam[order], dtype=wp.int32, device=d)
        sm.visible = wp.ones(len(order), dtype=wp.int32, device=d)
        sm.start = wp.array(start, dtype=wp.int32, device=d)
        chunk_voxel, chunk_begin = self.chunk_table(start, k_track.TRACK_CHUNK)
        self.num_chunks = len(chunk_voxel)
        sm.chunk_voxel = wp.array(chunk_voxel if len(chunk_voxel) else [0], dtype=wp.int32, device=d)
        sm.chunk_begin = wp.array(chunk_begin if len(chunk_begin) else [0], dtype=wp.int32, device=d)
        self.samples, self.num_samples = sm, int(len(order))
        self.schedule = TrackSchedule(sm, V, self.num_chunks, d)
        ok = vid_g >= 0
        gorder = np.nonzero(ok)[0][np.argsort(vid_g[ok], kind="stable")]
        gstart = np.searchsorted(vid_g[gorder], np.arange(V + 1))
        cnt = np.maximum(np.diff(gstart), 1)[:, None]
        centers = np.stack([np.bincount(vid_g[ok], means[ok, a], V) for a in range(3)], 1) / cnt
        self.voxels = self.voxels_value(max(V, 1), centers if V else np.zeros((1, 3)), gstart, gorder)

    def voxels_value(self, V: int, centers: np.ndarray, gstart: np.ndarray, gorder: np.ndarray):
        """The ``TrackVoxels`` of ``V`` voxels at the identity (``centers`` [V, 3] metres; ``gstart`` [V + 1] and
        ``gorder`` [N'] the Gaussians by voxel)."""
        d = self.device
        vox = k_track.TrackVoxels()
        vox.center = wp.array(centers, dtype=wp.vec3d, device=d)
        vox.gstart = wp.array(gstart.astype(np.int32), dtype=wp.int32, device=d)
        vox.gorder = wp.array(gorder.astype(np.int32), dtype=wp.int32, device=d)
        eye = np.tile(np.eye(3), (V, 1, 1))
        for name in ("rot", "rot_prev", "rot_prev2", "rot_codec"):
            setattr(vox, name, wp.array(eye, dtype=wp.mat33d, device=d))
        for name in ("shift", "shift_prev", "shift_prev2", "shift_codec"):
            setattr(vox, name, wp.zeros(V, dtype=wp.vec3d, device=d))
        for name in ("still", "enter", "choice"):
            setattr(vox, name, wp.zeros(V, dtype=wp.int32, device=d))
        vox.stats = wp.zeros((V, k_track.TRACK_STATS), dtype=wp.float64, device=d)
        vox.sums = wp.zeros((V, 2 * k_track.TRACK_SUMS), dtype=wp.int64, device=d)
        vox.system = wp.zeros(V, dtype=k_track.mat77d, device=d)
        vox.trial_rot = wp.array(eye, dtype=wp.mat33d, device=d)
        vox.trial_shift = wp.zeros(V, dtype=wp.vec3d, device=d)
        vox.active = wp.zeros(V, dtype=wp.int32, device=d)
        vox.rejected = wp.zeros(V, dtype=wp.int32, device=d)
        vox.damping = wp.zeros(V, dtype=wp.float64, device=d)
        return vox


class TrackSchedule:
    """This frame's chunks of the tracker's samples that its passes launch over (kernels/track_schedule.py): those of
    the voxels that can enter (not held), listed on the device once the codec fit is known, in the GOP table's order.

    Attributes:
        samples: the ``TrackSamples`` of the GOP with ``chunk_voxel`` / ``chunk_begin`` this frame's list (int32
            [max(K, 1)], the first :attr:`count` entries filled); every other field is the GOP's own array.
        counts, offsets: int32 [V] listed chunks per voxel and their exclusive scan.
        total: int32 [1] the list's length on the device; count: its host copy (one read per frame, after the noise
            level's, which has drained the queue already).
        points, camera_index: vec2 / int32 [TRACK_CHUNK max(K, 1)] the depth-map pixel centre (pixels) and camera
            (-1: none) of the occlusion test of sample i of listed chunk k, at slot k TRACK_CHUNK + i.
    """

    def __init__(self, samples, num_voxels: int, num_chunks: int, device):
        d, V, cap = device, int(num_voxels), max(int(num_chunks), 1)
        self.device, self.num_voxels = d, V
        sm = k_track.TrackSamples()
        for name in ("point", "ref", "gid", "vid", "cam", "visible", "start"):
            setattr(sm, name, getattr(samples, name))
        sm.chunk_voxel = wp.zeros(cap, dtype=wp.int32, device=d)
        sm.chunk_begin = wp.zeros(cap, dtype=wp.int32, device=d)
        self.samples = sm
        self.counts = wp.zeros(max(V, 1), dtype=wp.int32, device=d)
        self.offsets = wp.zeros(max(V, 1), dtype=wp.int32, device=d)
        self.total = wp.zeros(1, dtype=wp.int32, device=d)
        self.count = 0
        self.points = wp.zeros(cap * k_track.TRACK_CHUNK, dtype=wp.vec2, device=d)
        self.camera_index = wp.zeros(cap * k_track.TRACK_CHUNK, dtype=wp.int32, device=d)

    def build(self, voxels, hold: bool) -> None:
        """List the chunks of the voxels of ``voxels`` (``TrackVoxels``, ``still`` set this frame) that are not held
        (``hold``: still voxels are), on the device (no host read; :meth:`read_count` reads the length)."""
        d, V, sm = self.device, self.num_voxels, self.samples
        if V == 0:
            self.total.zero_()
            return
        counts, offsets = self.counts, self.offsets
        wp.launch(k_schedule.track_list_counts, dim=V, inputs=[sm, voxels, int(hold), counts], device=d)
        wp.utils.array_scan(counts, offsets, inclusive=False)
        wp.launch(
            k_schedule.track_list_fill,
            dim=V,
            inputs=[sm, counts, offsets, sm.chunk_voxel, sm.chunk_begin, self.total],
            device=d,
        )

    def read_count(self) -> int:
        """:attr:`count` read back from :attr:`total` (a host read)."""
        self.count = int(self.total.numpy()[0])
        return self.count
