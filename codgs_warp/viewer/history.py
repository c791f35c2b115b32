"""The frames the viewer has streamed, kept for the frame slider up to a memory limit.

Within a GOP only the means and quaternions of the Gaussians change (the update is rigid per Gaussian), so a
frame keeps a host copy of those two (28 bytes per Gaussian) and shares its keyframe's full Gaussians (one device
copy per keyframe, which is also the "static keyframe" of the side-by-side view). A frame also keeps what the
viewer's panels and overlays show: its stage timings and metrics, and for a P-frame the decoded motion vectors,
the lifted correspondences and the voxel fields of every scale.

When the frames and keyframes held exceed the limit, the frames inserted first are dropped (never the one just
added); a keyframe counts for as long as a held frame refers to it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["HistoryFrame", "FrameHistory", "gaussians_nbytes"]


def gaussians_nbytes(g) -> int:
    """Bytes of a :class:`~codgs_warp.gaussians.Gaussians` (all five arrays)."""
    return int(
        sum(
            a.capacity if hasattr(a, "capacity") else a.size * a.dtype.itemsize
            for a in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)
        )
    )


def _nbytes(obj) -> int:
    if obj is None:
        return 0
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(o) for o in obj)
    if isinstance(obj, dict):
        return sum(_nbytes(o) for o in obj.values())
    if hasattr(obj, "__dataclass_fields__"):
        return sum(_nbytes(getattr(obj, k)) for k in obj.__dataclass_fields__)
    return 0


@dataclass(eq=False)
class HistoryFrame:
    """One streamed frame as the viewer keeps it.

    Attributes:
        index: frame number in the dataset.
        kind: "I" or "P".
        keyframe: key of the keyframe this frame's Gaussians derive from (``(run, I-frame index)``).
        preset: update preset the frame was computed with.
        means: float32 [N,3] centres, metres, world.
        quats: float32 [N,4] unit wxyz.
        ms: stage name -> milliseconds (``MethodFrame.ms`` of the codec method).
        metrics: ``psnr``, ``ssim`` (means over the held-out cameras), ``psnr_per_camera``, ``ssim_per_camera`` and,
            on synthetic data, ``motion_error_mm``: floats (nan where there is no reference).
        stats: the update's statistics of this frame (``MethodFrame.stats``), None on I-frames.
        skipped: the update produced NaN/Inf and was rolled back.
        motions: P-frames: one ``FrameMotion`` per train camera (rig order), its vectors copies of the reader's and
            no picture; None otherwise.
        correspondences: P-frames: (p_s [P,3], p_d [P,3] float32 metres, camera [P] int32); None otherwise.
        voxel_fields: P-frames: the ``VoxelField`` of every scale (coarsest first); None otherwise.
        run: which stream (restart) produced the frame.
        base: the keyframe's full :class:`~codgs_warp.gaussians.Gaussians` (device), shared by the frames of its GOP:
            scales, opacities and colours, and the keyframe's own means/quats (the static view).
        base_nbytes: bytes of ``base`` (counted once per keyframe by :class:`FrameHistory`).
    """

    index: int
    kind: str
    keyframe: tuple
    preset: str
    means: np.ndarray
    quats: np.ndarray
    ms: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    stats: dict | None = None
    skipped: bool = False
    motions: list | None = None
    correspondences: tuple | None = None
    voxel_fields: list | None = None
    run: int = 0
    base: Any = None
    base_nbytes: int = 0

    @property
    def nbytes(self) -> int:
        """Host bytes this frame holds (Gaussian means/quats and overlays)."""
        return (
            _nbytes(self.means)
            + _nbytes(self.quats)
            + _nbytes(self.motions)
            + _nbytes(self.correspondences)
            + _nbytes(self.voxel_fields)
        )


class FrameHistory:
    """Frames by index plus the keyframes they share, within ``limit_bytes`` (thread-safe).

    Args:
        limit_bytes: memory for the frames and keyframes held; the newest frame (and those :meth:`add` is asked to
            keep) and their keyframes stay whatever the limit.
    """

    def __init__(self, limit_bytes: float):
        if not limit_bytes > 0:
            raise ValueError(f"history limit must be positive, got {limit_bytes} bytes")
        self.limit_bytes = int(limit_bytes)
        self._frames: dict[int, tuple[HistoryFrame, int]] = {}  # index -> (frame, bytes); insertion order = age
        self._bases: dict[tuple, list[int]] = {}  # keyframe key -> [held frames referring to it, bytes]
        self._bytes = 0
        self._lock = threading.RLock()
        self.evicted = 0
        """Frames dropped for the limit so far."""

    def add(self, frame: HistoryFrame, *, keep=()) -> None:
        """Insert (or replace) ``frame``, then drop the oldest frames until the limit holds, never ``frame`` itself nor
        the frames whose indices are in ``keep`` (the one on display, the one the playhead heads for)."""
        n = frame.nbytes
        keep = {int(i) for i in keep if i is not None} | {frame.index}
        with self._lock:
            self._remove(frame.index)
            self._frames[frame.index] = (frame, n)
            self._bytes += n
            ref = self._bases.setdefault(frame.keyframe, [0, int(frame.base_nbytes)])
            if ref[0] == 0:
                self._bytes += ref[1]
            ref[0] += 1
            while self._bytes > self.limit_bytes:
                victim = next((i for i in self._frames if i not in keep), None)
                if victim is None:
                    break
                self._remove(victim)
                self.evicted += 1

    def _remove(self, index: int) -> None:
        old = self._frames.pop(index, None)
        if old is None:
            return
        frame, n = old
        self._bytes -= n
        ref = self._bases[frame.keyframe]
        ref[0] -= 1
        if ref[0] == 0:
            self._bytes -= ref[1]
            del self._bases[frame.keyframe]

    def get(self, index: int) -> HistoryFrame | None:
        with self._lock:
            f = self._frames.get(int(index))
            return None if f is None else f[0]

    def __contains__(self, index: int) -> bool:
        with self._lock:
            return int(index) in self._frames

    def __len__(self) -> int:
        with self._lock:
            return len(self._frames)

    def indices(self) -> list[int]:
        """Sorted frame indices held."""
        with self._lock:
            return sorted(self._frames)

    def nearest(self, index: int) -> int | None:
        """The held index closest to ``index`` (the earlier one on a tie), None when empty."""
        idx = self.indices()
        if not idx:
            return None
        return min(idx, key=lambda i: (abs(i - int(index)), i))

    def drop_from(self, index: int) -> None:
        """Forget every frame at ``index`` and later (a restart with other settings recomputes them)."""
        with self._lock:
            for i in [i for i in self._frames if i >= int(index)]:
                self._remove(i)

    @property
    def keyframes(self) -> int:
        """Keyframes referred to by held frames."""
        with self._lock:
            return len(self._bases)

    @property
    def nbytes(self) -> int:
        """Bytes held: frames plus the keyframes they refer to."""
        with self._lock:
            return self._bytes
