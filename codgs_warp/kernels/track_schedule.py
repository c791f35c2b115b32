"""What the photometric tracker's passes launch over, per frame (codgs_warp/track.py ``track_schedule``): the chunks
of the voxels that can enter, listed on the device, so that a pass's threads follow what entered rather than the
keyframe's size.

Why: the tracker's passes over its samples give a thread to each chunk of :data:`~codgs_warp.kernels.track.TRACK_CHUNK`
contiguous samples of one voxel (kernels/track.py ``track_chunk_*``). Launched over every chunk of the GOP (96,218 on
panoptic-like), all but the entering voxels' (6,390) return at once; and the occlusion test ran a thread per sample
of the GOP. Only a voxel the codec moved can enter (``track_hold``: a still voxel is held at no cost), and that is
known once the codec fit is (``TrackVoxels.still``), so the list is built then:

* :func:`track_list_counts`: per voxel, its chunks where it can enter this frame (not held), else 0;
* an exclusive integer scan of the counts (``wp.utils.array_scan``: integers, so the same on every device and run);
* :func:`track_list_fill`: per listed voxel, its chunks written at its offset (voxels ascending, a voxel's chunks in
  order: the GOP's chunk table restricted to the listed voxels), and the list's length.

The chunk passes then run unchanged on a ``TrackSamples`` whose ``chunk_voxel`` / ``chunk_begin`` are the list's
(a chunk's thread reads only its own entry), so their sums are the same fixed-point integers, and the same bits,
as over the whole table. :func:`track_chunk_visibility` is the occlusion test per listed chunk.
"""

from __future__ import annotations

import warp as wp

from .photo import PhotoRig
from .track import (
    TRACK_CHUNK,
    TrackSamples,
    TrackVoxels,
    chunk_range,
    occlusion_probe,
    probe_visible,
    sample_visibility,
)


@wp.kernel
def track_list_counts(
    samples: TrackSamples,  # start [V + 1]: the voxels' sample segments
    vox: TrackVoxels,  # still: set this frame (track_codec_fit)
    hold: int,  # 1: a still voxel is held (it cannot enter, it is not listed)
    counts: wp.array(dtype=wp.int32),  # [V] out: chunks of voxel v in this frame's list (0: not listed)
):
    """Per voxel: ceil(n_v / TRACK_CHUNK) chunks where it can enter this frame (not held), else 0."""
    v = wp.tid()
    n = samples.start[v + 1] - samples.start[v]
    counts[v] = 0
    if vox.still[v] != 0 and hold != 0:
        return
    counts[v] = (n + TRACK_CHUNK - 1) // TRACK_CHUNK


@wp.kernel
def track_list_fill(
    samples: TrackSamples,  # start [V + 1]
    counts: wp.array(dtype=wp.int32),  # [V] track_list_counts'
    offsets: wp.array(dtype=wp.int32),  # [V] their exclusive scan
    chunk_voxel: wp.array(dtype=wp.int32),  # [>= the list's length] out: the voxel of listed chunk k
    chunk_begin: wp.array(dtype=wp.int32),  # [>= the list's length] out: its first sample
    total: wp.array(dtype=wp.int32),  # [1] out: the list's length
):
    """Per voxel: its listed chunks at its offset, in order (chunk j of voxel v begins at start[v] + j TRACK_CHUNK);
    the last voxel writes the list's length."""
    v = wp.tid()
    o = offsets[v]
    b = samples.start[v]
    for j in range(counts[v]):
        chunk_voxel[o + j] = v
        chunk_begin[o + j] = b + j * TRACK_CHUNK
    if v == offsets.shape[0] - 1:
        total[0] = o + counts[v]


@wp.kernel
def track_chunk_visibility(
    samples: TrackSamples,  # chunk_voxel / chunk_begin: the listed chunks
    rig: PhotoRig,
    vox: TrackVoxels,
    depth: wp.array3d(dtype=wp.float32),  # [C, Hd, Wd] z-depth of the model at the start pose, metres (0: none)
    occlusion_tol: wp.float64,  # relative
):
    """Per listed chunk: each of its samples' occlusion test (kernels/track.py ``sample_visibility``; 0 where its
    voxel does not enter). Samples of voxels not listed keep an older value, which no pass reads: every pass that
    reads ``visible`` runs on entered voxels only."""
    e = chunk_range(samples, wp.tid())
    for p in range(e[0], e[1]):
        samples.visible[p] = sample_visibility(samples, rig, vox, depth, occlusion_tol, p)


@wp.kernel
def track_chunk_depth_points(
    samples: TrackSamples,  # chunk_voxel / chunk_begin: the listed chunks
    rig: PhotoRig,
    vox: TrackVoxels,
    Wd: int,  # width of the depth rig, pixels
    Hd: int,  # its height
    points: wp.array(dtype=wp.vec2),  # [TRACK_CHUNK x listed chunks] out: the pixel centre each sample's test reads
    camera_index: wp.array(dtype=wp.int32),  # [TRACK_CHUNK x listed chunks] out: its camera (-1: no test)
):
    """Per listed chunk k: slot ``k TRACK_CHUNK + i`` holds the centre (dx + 0.5, dy + 0.5) of the depth-map pixel
    that its i-th sample's occlusion test reads (kernels/track.py ``occlusion_probe``) and its camera, or camera -1
    (a slot past the chunk's end, a voxel that does not enter, a point behind the near plane)."""
    k = wp.tid()
    e = chunk_range(samples, k)
    for i in range(TRACK_CHUNK):
        slot = k * TRACK_CHUNK + i
        camera_index[slot] = -1
        p = e[0] + i
        if p < e[1]:
            probe = occlusion_probe(samples, rig, vox, p, Wd, Hd)
            if probe[2] != wp.float64(0.0):
                points[slot] = wp.vec2(float(int(probe[0])) + 0.5, float(int(probe[1])) + 0.5)
                camera_index[slot] = samples.cam[p]


@wp.kernel
def track_chunk_visibility_at(
    samples: TrackSamples,  # chunk_voxel / chunk_begin: the listed chunks
    rig: PhotoRig,
    vox: TrackVoxels,
    Wd: int,  # width of the depth rig, pixels
    Hd: int,  # its height
    depth: wp.array(dtype=wp.float32),  # [TRACK_CHUNK x listed chunks] the model's depth at track_chunk_depth_points'
    occlusion_tol: wp.float64,  # relative
):
    """Per listed chunk: each of its samples' occlusion test against the depth sampled at its slot (the same test as
    :func:`track_chunk_visibility` on a whole render: ``Rasterizer.sample_depth`` at a pixel centre is that pixel's
    depth bit for bit)."""
    k = wp.tid()
    e = chunk_range(samples, k)
    for p in range(e[0], e[1]):
        probe = occlusion_probe(samples, rig, vox, p, Wd, Hd)
        samples.visible[p] = probe_visible(probe, wp.float64(depth[k * TRACK_CHUNK + p - e[0]]), occlusion_tol)
