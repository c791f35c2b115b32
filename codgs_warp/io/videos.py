"""Camera videos as they come: why a stream cannot be used as it is, the per-frame transform to the calibrated
pinhole camera (undistortion, resizing), and sequential reads of transformed frames.

The motion-vector update needs low-delay H.264 (codgs_warp.codec): only I- and P-frames, one reference frame,
I-frames exactly where the GOP puts them, frames of the calibrated size and pinhole geometry. Camera files
rarely are: B-frames, several references, scene-cut I-frames, HEVC (no motion-vector export), lens distortion or
another resolution. :func:`stream_problem` names the first such reason; the layouts re-encode those streams once.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..codec import check_low_delay, h264_max_ref_frames, probe
from ..codec.encode import iter_video_frames
from ..codec.errors import CodecError
from ..codec.probe import MV_CODECS, open_input
from .colmap import undistort_maps

__all__ = [
    "FrameTransform",
    "stream_problem",
    "SequentialFrames",
    "VIDEO_SUFFIXES",
    "decodable_frames",
    "iter_decodable_frames",
]

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".m4v", ".avi")

_MAPS: dict = {}  # undistortion maps by FrameTransform.key(), computed once per camera


@dataclass(frozen=True)
class FrameTransform:
    """From a decoded frame (``src_size`` = (W, H)) to the calibrated pinhole frame (``dst_size``).

    Attributes:
        src_size, dst_size: (width, height) in pixels.
        K_src: [3,3] intrinsics of the distorted camera at ``src_size`` (None without distortion).
        distortion: OpenCV coefficients (None: no undistortion, only a resize).
        K_dst: [3,3] the pinhole intrinsics at ``dst_size`` (with distortion: the same fx, fy, cx, cy scaled).
    """

    src_size: tuple[int, int]
    dst_size: tuple[int, int]
    K_src: np.ndarray | None = None
    distortion: np.ndarray | None = None
    K_dst: np.ndarray | None = None

    @property
    def identity(self) -> bool:
        return self.distortion is None and tuple(self.src_size) == tuple(self.dst_size)

    def describe(self) -> str:
        parts = []
        if self.distortion is not None:
            parts.append("undistorted")
        if tuple(self.src_size) != tuple(self.dst_size):
            parts.append(f"resized {self.src_size[0]}x{self.src_size[1]} -> {self.dst_size[0]}x{self.dst_size[1]}")
        return ", ".join(parts)

    def key(self) -> dict:
        """What identifies the transform in a cache entry."""
        return {
            "src": list(self.src_size),
            "dst": list(self.dst_size),
            "K_src": None if self.K_src is None else np.round(self.K_src, 9).tolist(),
            "dist": None if self.distortion is None else np.round(self.distortion, 12).tolist(),
            "K_dst": None if self.K_dst is None else np.round(self.K_dst, 9).tolist(),
        }

    def maps(self):
        """cv2.remap maps (x, y float32 [H_dst, W_dst]): :func:`codgs_warp.io.colmap.undistort_maps` from ``K_src`` to
        ``K_dst``."""
        return undistort_maps(self.K_src, self.distortion, *self.dst_size, K_new=self.K_dst)

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """uint8 [H_src,W_src,3] -> uint8 [H_dst,W_dst,3]."""
        if frame.shape[1] != self.src_size[0] or frame.shape[0] != self.src_size[1]:
            raise ValueError(
                f"frame of {frame.shape[1]}x{frame.shape[0]}, expected {self.src_size[0]}x{self.src_size[1]}"
            )
        if self.distortion is None:
            if tuple(self.src_size) == tuple(self.dst_size):
                return frame
            w, h = self.dst_size
            return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA if w < frame.shape[1] else cv2.INTER_CUBIC)
        k = json.dumps(self.key())
        m = _MAPS.get(k)
        if m is None:
            m = _MAPS[k] = self.maps()
            if len(_MAPS) > 64:
                _MAPS.pop(next(iter(_MAPS)))
        return cv2.remap(
            frame, m[0], m[1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )


def _fingerprint(path: str) -> list:
    st = os.stat(path)
    return [os.path.abspath(path), st.st_size, int(st.st_mtime_ns)]


def _atomic_json(path: str, obj) -> None:
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".part", dir=os.path.dirname(path))
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def stream_problem(
    path: str, *, frames: int | None, gop: int | None, check_cache: str | None = None, found: dict | None = None
) -> str | None:
    """Why the video ``path`` cannot be streamed as it is (None when it can): not low delay (B-frames, several
    references, no leading I-frame), a codec without motion-vector export, I-frames elsewhere than at the
    multiples of ``gop`` (``gop=None``: frame 0 only; scene-cut I-frames count) or another frame count than
    ``frames`` (the streams of a capture must end together: a longer one is trimmed by the re-encode).

    The header checks (codec, B-frames flag, reference count) are cheap; the frame types need a decode of every
    frame, whose result is kept in ``check_cache`` (a folder) keyed by the file's size and time, so a capture is
    decoded once for it. ``found`` (a dict), when given, receives ``"frames"``: how many frames decode (where the
    frame types were read).
    """
    problem = _header_problem(path)
    if problem is not None:
        return problem
    kinds, problem = _frame_kinds(path, check_cache)
    if problem is not None:
        return problem
    n = len(kinds)
    if found is not None:
        found["frames"] = n
    if frames is not None and n != frames:  # every camera's stream must end at the same frame (the reader checks)
        return f"has {n} frames, the capture streams {frames}"
    return _i_frame_problem(kinds, gop)


def _header_problem(path: str) -> str | None:
    """What the headers of the video ``path`` say against streaming it as it is: a codec without motion-vector
    export, B-frames, several reference frames (None: nothing)."""
    container, stream = open_input(path)
    try:
        codec = stream.codec_context.name
    finally:
        container.close()
    if codec not in MV_CODECS:
        return f"codec {codec} has no motion-vector export"
    if probe(path).has_b_frames:
        return "has B-frames"
    refs = h264_max_ref_frames(path) if codec == "h264" else None
    if refs is not None and refs > 1:
        return f"uses {refs} reference frames"
    return None


def _frame_kinds(path: str, check_cache: str | None) -> tuple[list[str] | None, str | None]:
    """(the frame types of the video ``path``, "I" / "P" per frame, or None; why it is not low delay, or None): read
    from ``check_cache`` (a folder) when an entry of the file's size and time is there, else decoded and kept there."""
    entry = None
    if check_cache:
        os.makedirs(check_cache, exist_ok=True)
        entry = os.path.join(check_cache, hashlib.sha1(os.path.abspath(path).encode()).hexdigest()[:16] + ".json")
        try:
            with open(entry) as f:
                cached = json.load(f)
            if cached.get("source") == _fingerprint(path):
                kinds = cached["kinds"]
            else:
                kinds = None
        except (OSError, ValueError, KeyError):
            kinds = None
    else:
        kinds = None
    problem = None
    if kinds is None:
        chk = check_low_delay(path)
        problem = chk.problem()
        kinds = chk.kinds if problem is None else None
        if entry is not None and kinds is not None:
            _atomic_json(entry, {"source": _fingerprint(path), "kinds": kinds})
    return kinds, problem


def _i_frame_problem(kinds: list[str], gop: int | None) -> str | None:
    """Where the I-frames of ``kinds`` are against the multiples of ``gop`` (None: frame 0 only), or None when they
    are exactly there."""
    used = kinds
    i_frames = [i for i, k in enumerate(used) if k == "I"]
    expected = list(range(0, len(used), gop)) if gop else [0]
    if i_frames != expected:
        extra = [i for i in i_frames if i not in expected]
        if extra:
            expected = "every " + str(gop) if gop else "only frame 0"
            return f"has I-frames at {extra[:6]} (scene cuts or another GOP), expected {expected}"
        return f"has I-frames at {i_frames[:6]}, expected every {gop}"
    return None


def iter_decodable_frames(path):
    """uint8 [H,W,3] RGB frames of ``path`` up to the first that does not decode (a cut or damaged file ends there,
    without raising)."""
    it = iter_video_frames(path)
    try:
        while True:
            try:
                img = next(it)
            except (StopIteration, CodecError):
                return
            yield img
    finally:
        it.close()


def decodable_frames(path) -> int:
    """How many frames of ``path`` decode before the first that does not (all of them for an intact file)."""
    try:
        return check_low_delay(path).frames
    except CodecError:
        return sum(1 for _ in iter_decodable_frames(path))


class SequentialFrames:
    """Frame ``t`` of several videos, transformed, decoded in order (a request for an earlier frame restarts).

    Args:
        paths: one video per camera; transforms: one :class:`FrameTransform` per camera (or None: as decoded).
        num_frames: frames that may be requested (0..num_frames-1).

    A video that ends early (cut or damaged: it stops decoding) gives black frames from there on, and :attr:`ended`
    maps its camera index to the first frame it lacks (:meth:`missing` lists those cameras for a frame).
    """

    def __init__(self, paths: Sequence[str], transforms: Sequence[FrameTransform | None], num_frames: int):
        self.paths = list(paths)
        self.transforms = list(transforms)
        self.num_frames = int(num_frames)
        self._state = None  # [next frame, iterators, last frames]
        self.ended: dict[int, int] = {}

    def _frames(self, c: int):
        tf = self.transforms[c]
        for t, img in enumerate(iter_decodable_frames(self.paths[c])):
            if t >= self.num_frames:
                break
            yield img if tf is None else tf(img)

    def get(self, t: int) -> np.ndarray:
        """uint8 [C,H,W,3] frame ``t`` of every video."""
        t = int(t)
        if self._state is None or self._state[0] > t + 1:
            self.close()
            self._state = [0, [self._frames(c) for c in range(len(self.paths))], None]
        st = self._state
        while st[0] <= t:
            frames = []
            for c, it in enumerate(st[1]):
                f = next(it, None)
                if f is None:
                    self.ended.setdefault(c, st[0])
                    f = self._blank(c, frames, st[2])
                frames.append(f)
            st[2] = frames
            st[0] += 1
        return np.stack(st[2])

    def _blank(self, c: int, frames, last) -> np.ndarray:
        """A black frame of camera ``c``'s size (its video has ended)."""
        tf = self.transforms[c]
        if tf is not None:
            w, h = tf.dst_size
            return np.zeros((h, w, 3), np.uint8)
        like = next((f for f in frames if f is not None), None)
        if like is None and last is not None:
            like = last[c]
        if like is None:
            raise ValueError(f"{self.paths[c]}: ends before frame 0")
        return np.zeros_like(like)

    def missing(self, t: int) -> list[int]:
        """The cameras whose video ended at or before frame ``t`` (their frame ``t`` is black)."""
        return sorted(c for c, e in self.ended.items() if e <= int(t))

    def close(self) -> None:
        if self._state is not None:
            for it in self._state[1]:
                it.close()
            self._state = None
