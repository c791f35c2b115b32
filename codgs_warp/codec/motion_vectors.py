"""Decode an H.264 file with motion-vector export and turn each frame's vectors into arrays.

FFmpeg exports one record per inter-predicted block (16x16, 16x8, 8x16, 8x8 in H.264; skip and zero-motion
blocks included, intra blocks absent): ``dst_x, dst_y`` the block centre in the current frame t,
``motion_x / motion_scale`` the backward vector in pixels (quarter-pel: motion_scale is 4), ``source`` < 0
for a past reference. With one reference frame (our low-delay encodes) the source block lies in frame t-1:

    src = dst + motion                  (paper, Eq. 1: u_s = u_d + m_b)

i.e. the content of block ``dst`` in frame t came FROM ``src`` in frame t-1. ``src_x`` (an integer) is not
used: it drops the quarter-pel part.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import Iterator, Literal

import av
import numpy as np

from .errors import RE_ENCODE_HINT, CorruptVideoError, NotLowDelayError, ResolutionChangeError, VideoFileError
from .probe import (
    MV_CODECS,
    PICT_TYPES,
    av_message,
    open_input,
    stream_fps,
    stream_frame_count,
    stream_max_ref_frames,
)

_EMPTY_F = np.zeros((0, 2), np.float32)
_EMPTY_I = np.zeros((0, 2), np.int32)


@dataclass(frozen=True, eq=False)
class FrameMotion:
    """The motion vectors of one decoded frame of one camera.

    index: frame number in display order (0 = first frame of the file).
    kind:  "I" (no vectors, M = 0) or "P".
    dst:   float32 [M, 2] continuous pixel coordinates (u, v) of the block centres in frame t
           (pixel (row i, col j) has its centre at (j + 0.5, i + 0.5); a 16x16 block at x = 0..15 has u = 8).
    src:   float32 [M, 2] where that block's content was in frame t-1: src = dst + motion, quarter-pel.
    size:  int32 [M, 2] block (width, height) in pixels.
    image: uint8 [H, W, 3] RGB decoded frame when the reader was asked for images, else None.

    Blocks tile the coded macroblock grid, which is the image rounded up to multiples of 16: where W or H is
    not one (360 = 22.5 x 16), the last row / column of blocks extends past the image and their centres may
    lie on or outside its border; src may also point outside the image (content that entered the view).
    Intra-coded blocks of a P-frame have no vector and are absent.
    """

    index: int
    kind: Literal["I", "P"]
    dst: np.ndarray
    src: np.ndarray
    size: np.ndarray
    image: np.ndarray | None = None

    @property
    def motion(self) -> np.ndarray:
        """float32 [M, 2] backward motion src - dst in pixels."""
        return self.src - self.dst

    @property
    def num_blocks(self) -> int:
        return int(self.dst.shape[0])

    @property
    def area(self) -> int:
        """Pixels covered by the exported blocks."""
        return int(np.prod(self.size, axis=1).sum()) if self.num_blocks else 0


def _pair_offsets(dtype: np.dtype) -> tuple | None:
    """Byte offsets of (source, w|h, dst_x|dst_y, motion_x|motion_y, motion_scale) when the pairs are adjacent."""
    f = dtype.fields
    try:
        o = {n: f[n][1] for n in ("source", "w", "h", "dst_x", "dst_y", "motion_x", "motion_y", "motion_scale")}
        kinds = [f[n][0].str for n in ("source", "w", "dst_x", "motion_x", "motion_scale")]
    except (KeyError, TypeError):
        return None
    if kinds != ["<i4", "|u1", "<i2", "<i4", "<u2"]:
        return None
    if o["h"] != o["w"] + 1 or o["dst_y"] != o["dst_x"] + 2 or o["motion_y"] != o["motion_x"] + 4:
        return None
    return o["source"], o["w"], o["dst_x"], o["motion_x"], o["motion_scale"]


_LAYOUTS: dict = {}


def decoder_options(skip_loop_filter: bool = False) -> dict[str, str]:
    """FFmpeg decoder options of a motion-vector reader: MV export, and optionally no deblocking.

    ``skip_loop_filter`` is the one skip option that saves time with identical vectors (measured with
    ``benchmarks/decode.py --skip both``; ``skip_idct`` and ``flags=+gray`` are not honoured by FFmpeg's H.264
    decoder, and ``skip_frame`` at any level that drops P-frames drops their vectors too).
    """
    opts = {"flags2": "+export_mvs"}
    if skip_loop_filter:
        opts["skip_loop_filter"] = "all"
    return opts


def _no_blocks(index: int, kind: str, image) -> FrameMotion:
    """A FrameMotion with M = 0 (an I-frame, or a P-frame without past-referenced blocks)."""
    return FrameMotion(index, kind, _EMPTY_F, _EMPTY_F, _EMPTY_I, image)


def motion_from_side_data(mvs: np.ndarray, index: int, kind: str = "P", image=None) -> FrameMotion:
    """A FrameMotion from FFmpeg's exported AVMotionVector records (structured array; see module doc).

    Records with ``source > 0`` (a future reference: B-frames only) are dropped.
    """
    n = mvs.shape[0]
    if n == 0:
        return _no_blocks(index, kind, image)
    layout = _LAYOUTS.get(mvs.dtype)
    if layout is None:
        layout = _LAYOUTS[mvs.dtype] = _pair_offsets(mvs.dtype) or ()
    if layout:  # fast path: column pairs read straight from the record bytes (4x fewer NumPy calls)
        o_src, o_wh, o_dst, o_mot, o_scale = layout
        b = np.ascontiguousarray(mvs).view(np.uint8).reshape(n, mvs.dtype.itemsize)
        past = b[:, o_src : o_src + 4].view("<i4")[:, 0] < 0
        if not past.all():
            b = b[past]
            if b.shape[0] == 0:
                return _no_blocks(index, kind, image)
        dst = b[:, o_dst : o_dst + 4].view("<i2").astype(np.float32)
        motion = b[:, o_mot : o_mot + 8].view("<i4").astype(np.float32)
        scale = np.maximum(b[:, o_scale : o_scale + 2].view("<u2"), 1)
        src = dst + motion / scale
        size = b[:, o_wh : o_wh + 2].astype(np.int32)
        return FrameMotion(index, kind, dst, src.astype(np.float32, copy=False), size, image)
    mvs = mvs[mvs["source"] < 0]
    if mvs.shape[0] == 0:
        return _no_blocks(index, kind, image)
    dst = np.empty((mvs.shape[0], 2), np.float32)
    dst[:, 0] = mvs["dst_x"]
    dst[:, 1] = mvs["dst_y"]
    scale = np.maximum(mvs["motion_scale"], 1).astype(np.float32)
    src = dst.copy()
    src[:, 0] += mvs["motion_x"] / scale
    src[:, 1] += mvs["motion_y"] / scale
    size = np.empty((mvs.shape[0], 2), np.int32)
    size[:, 0] = mvs["w"]
    size[:, 1] = mvs["h"]
    return FrameMotion(index, kind, dst, src, size, image)


class MotionVectorReader:
    """Iterate the frames of one video file as :class:`FrameMotion`, in display order.

    path:           the video (H.264 in mp4 / mkv / mov / Annex B; MPEG-4 Part 2 works too).
    with_images:    also decode each frame to uint8 [H, W, 3] RGB (``FrameMotion.image``).
    on_error:       what to do with a frame that does not decode (truncated or corrupt data): "warn" (a
                    warning per skipped frame, then go on) or "raise" (CorruptVideoError after the frames
                    that decoded). A frame that decodes with concealed errors (FFmpeg's corrupt flag) is
                    yielded with a warning, or raises. Frames that the container index lists but the file no longer
                    holds (a cut file) are reported the same way once, at the end.
    decoder_threads: FFmpeg decoder threads for this file (1: none; the multi-view reader parallelises
                    over cameras instead).
    skip_loop_filter: have FFmpeg skip the H.264 deblocking filter (its ``skip_loop_filter=all`` option).
                    The motion vectors are parsed from the bitstream before any reconstruction, so they are
                    the same bit for bit (``tests/test_codec.py`` checks it); the pictures are not (no
                    deblocking, and the error feeds the later P-frames' references). None (default): skip it
                    exactly when ``with_images`` is False, i.e. when nothing looks at the pictures.

    Raises VideoFileError / CorruptVideoError when the file cannot be opened, NotLowDelayError at the first
    B-frame (or other non-I/P frame: MVs to future frames are useless to a streaming update),
    ResolutionChangeError at the first frame whose size differs from the frames before it (whatever
    ``on_error`` says: its motion vectors are in another pixel grid). Warns once when the H.264 stream uses more
    than one reference frame (an MV may then point past t-1).

    Frame indices count the stream's packets in decode order, which is display order in a low-delay stream:
    frame k is the k-th packet's picture, whatever its timestamp says, so a variable-frame-rate file keeps
    consecutive indices and a frame is reported missing only when its packet gave no picture.

    Attributes: ``path``, ``width``, ``height``, ``fps``, ``skip_loop_filter``, ``num_frames`` (from the container, None
    if unknown), ``codec``, ``refs`` (H.264 max_num_ref_frames or None), ``skipped`` (indices of frames that did
    not decode), ``frames_read``. ``width`` and ``height`` are those of the first decoded frame (the header's until
    then; the header of a raw H.264 stream may describe a later part). Use as a context manager or call ``close()``.
    """

    def __init__(
        self,
        path,
        *,
        with_images: bool = False,
        on_error: Literal["warn", "raise"] = "warn",
        decoder_threads: int = 1,
        skip_loop_filter: bool | None = None,
    ):
        if on_error not in ("warn", "raise"):
            raise ValueError(f"on_error must be 'warn' or 'raise', got {on_error!r}")
        self.path = os.fspath(path)
        self.with_images = bool(with_images)
        self.skip_loop_filter = (not self.with_images) if skip_loop_filter is None else bool(skip_loop_filter)
        self.on_error = on_error
        self._container, self._stream = open_input(self.path)
        self.refs = stream_max_ref_frames(self._stream)
        cc = self._stream.codec_context
        self.codec = cc.name
        if self.codec not in MV_CODECS:
            self.close()
            raise NotLowDelayError(
                f"{self.path}: codec {self.codec} has no motion-vector export in FFmpeg; {RE_ENCODE_HINT}"
            )
        if self.refs is not None and self.refs > 1:
            warnings.warn(
                f"{self.path}: H.264 stream uses {self.refs} reference frames; a motion vector may point past "
                f"frame t-1 (FFmpeg does not say which); {RE_ENCODE_HINT}",
                stacklevel=2,
            )
        cc.options = decoder_options(self.skip_loop_filter)
        cc.thread_count = max(int(decoder_threads), 1)
        self.width, self.height = int(cc.width), int(cc.height)
        self.fps = stream_fps(self._stream)
        self.num_frames = stream_frame_count(self._stream)
        self.skipped: list[int] = []
        self.corrupt: list[int] = []
        self.frames_read = 0
        self._gen = self._frames()

    # -- iteration
    def __iter__(self) -> Iterator[FrameMotion]:
        return self

    def __next__(self) -> FrameMotion:
        return next(self._gen)

    def read(self) -> FrameMotion | None:
        """The next frame, or None at the end of the file."""
        return next(self._gen, None)

    @property
    def closed(self) -> bool:
        """Whether the file is released (after :meth:`close` or the end of the stream)."""
        return getattr(self, "_container", None) is None

    def close(self) -> None:
        gen = getattr(self, "_gen", None)
        if gen is not None:
            gen.close()
        self._close_container()

    def _close_container(self) -> None:
        c = getattr(self, "_container", None)
        if c is not None:
            self._container = None
            try:
                c.close()
            except av.error.FFmpegError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self):
        return f"MotionVectorReader({self.path!r}, {self.width}x{self.height}, frames={self.num_frames})"

    # -- internals
    def _skip(self, index: int, why: str, depth: int = 0) -> None:
        """Record frame ``index`` as skipped (``why``: the reason), with a warning pointing at the caller's iteration
        (``depth``: how many helpers below :meth:`_frames` this is called from), or raise with ``on_error="raise"``."""
        self.skipped.append(index)
        msg = f"{self.path}: frame {index} skipped: {why}"
        if self.on_error == "raise":
            raise CorruptVideoError(msg)
        warnings.warn(msg, stacklevel=3 + depth)

    def _frames(self) -> Iterator[FrameMotion]:
        """The decode loop: demux each packet (numbering it in decode order, which is the frame index of a low-delay
        stream), decode it and hand each picture to :meth:`_motion_of`; the bookkeeping travels in one
        :class:`_DecodeState`. The warnings of the helpers point at the caller's iteration, as the loop's own do."""
        container, stream = self._container, self._stream
        st = _DecodeState()
        try:
            packets = container.demux(stream)
            while True:
                try:
                    packet = next(packets)
                except StopIteration:
                    break
                except av.error.FFmpegError as e:
                    raise CorruptVideoError(
                        f"{self.path}: cannot read past frame {st.next_index} ({av_message(e)}); truncated or corrupt"
                    ) from e
                if packet.size > 0:
                    if packet.pts is not None and packet.pts not in st.ordinal:
                        st.ordinal[packet.pts] = st.demuxed
                    st.demuxed += 1
                try:
                    frames = packet.decode()
                except av.error.FFmpegError as e:
                    if packet.size == 0:  # the flush at the end
                        break
                    self._skip_undecodable(packet, e, st)
                    continue
                for frame in frames:
                    fm = self._motion_of(frame, st)
                    if fm is not None:
                        self.frames_read += 1
                        yield fm
            self._check_end(st.next_index)
        finally:
            self._close_container()

    def _skip_undecodable(self, packet, error, st: _DecodeState) -> None:
        """Skip the frame of ``packet``, whose decode raised ``error``, and those the decoder dropped before it."""
        idx = st.ordinal.pop(packet.pts, None) if packet.pts is not None else None
        idx = st.next_index if idx is None or idx < st.next_index else idx
        for k in range(st.next_index, idx):  # frames the decoder dropped before this packet
            self._skip(k, "missing from the decoder output", depth=1)
        self._skip(idx, f"does not decode ({av_message(error)})", depth=1)
        st.next_index = idx + 1

    def _motion_of(self, frame, st: _DecodeState) -> FrameMotion | None:
        """The :class:`FrameMotion` of the decoded picture ``frame``, or None for a picture of no type (skipped).
        Raises for a B-frame or another non-I/P picture and for a size change; a picture decoded with concealed errors
        is warned about (or raises with ``on_error="raise"``)."""
        kind = PICT_TYPES.get(int(frame.pict_type), "?")
        idx = st.ordinal.pop(frame.pts, None) if frame.pts is not None else None
        idx = st.next_index if idx is None or idx < st.next_index else idx
        if kind not in ("I", "P"):
            if kind in ("B", "b"):
                raise NotLowDelayError(
                    f"{self.path}: frame {idx} is a B-frame; CoDGS needs a low-delay stream of I- "
                    f"and P-frames only; {RE_ENCODE_HINT}"
                )
            if kind == "?":
                for k in range(st.next_index, idx + 1):
                    self._skip(k, "decoder gave a frame of no picture type", depth=1)
                st.next_index = idx + 1
                return None
            raise NotLowDelayError(f"{self.path}: frame {idx} has picture type {kind!r}, not I or P; {RE_ENCODE_HINT}")
        for k in range(st.next_index, idx):
            if k not in self.skipped:
                self._skip(k, "missing from the decoder output", depth=1)
        st.next_index = idx + 1
        self._check_size(frame, idx, st)
        if getattr(frame, "is_corrupt", False):
            self.corrupt.append(idx)
            msg = (
                f"{self.path}: frame {idx} decoded with errors (damaged data concealed by FFmpeg); "
                "its motion vectors may be wrong"
            )
            if self.on_error == "raise":
                raise CorruptVideoError(msg)
            warnings.warn(msg, stacklevel=3)
        image = frame.to_ndarray(format="rgb24") if self.with_images else None
        sd = frame.side_data.get("MOTION_VECTORS") if kind == "P" else None
        if sd is None:
            return _no_blocks(idx, kind, image)
        return motion_from_side_data(sd.to_ndarray(), idx, kind, image)

    def _check_size(self, frame, idx: int, st: _DecodeState) -> None:
        """Take the first picture's size as the reader's ``width`` / ``height``; ``ResolutionChangeError`` for a later
        picture of another size (its vectors are in another pixel grid)."""
        size = (int(frame.width), int(frame.height))
        if st.first_size is None:
            st.first_size = size
            self.width, self.height = size
        elif size != st.first_size:
            raise ResolutionChangeError(
                f"{self.path}: frame {idx} is {size[0]}x{size[1]} but the frames before it are "
                f"{st.first_size[0]}x{st.first_size[1]}: the resolution changes inside the stream, and motion "
                "vectors of another pixel grid cannot be used; split the file or re-encode it at one size"
            )

    def _check_end(self, next_index: int) -> None:
        """At the end of the file: report the frames the container index lists but the file does not hold (a cut file;
        warned, or raised with ``on_error="raise"``); ``CorruptVideoError`` when no frame decoded at all."""
        if self.num_frames is not None and next_index < self.num_frames:
            self.skipped.extend(range(next_index, self.num_frames))
            msg = (
                f"{self.path}: its index lists {self.num_frames} frames but the file holds no data for frames "
                f"{next_index}-{self.num_frames - 1} (truncated file?)"
            )
            if self.on_error == "raise":
                raise CorruptVideoError(msg)
            warnings.warn(msg, stacklevel=3)
        if self.frames_read == 0:
            raise CorruptVideoError(f"{self.path}: no frame decodes (truncated or corrupt file)")


@dataclass
class _DecodeState:
    """The bookkeeping of :meth:`MotionVectorReader._frames`: ``ordinal`` packet pts -> its position in decode order
    (= the frame index, low delay), ``demuxed`` packets so far, ``first_size`` (width, height) of the first picture,
    ``next_index`` the frame expected next."""

    ordinal: dict = field(default_factory=dict)
    demuxed: int = 0
    first_size: tuple | None = None
    next_index: int = 0


def read_motion(path, *, with_images: bool = False, on_error: Literal["warn", "raise"] = "warn") -> list[FrameMotion]:
    """All frames of ``path`` as a list of FrameMotion (see MotionVectorReader)."""
    with MotionVectorReader(path, with_images=with_images, on_error=on_error) as r:
        return list(r)


# --- npz storage -------------------------------------------------------------------------------------------


def save_motion_npz(path, motions: list[FrameMotion]) -> None:
    """Store frames' motion vectors in one npz (no images).

    Arrays: ``index`` int32 [F], ``kind`` <U1 [F], ``offsets`` int64 [F+1] (frame f owns rows
    offsets[f]:offsets[f+1]), ``dst``, ``src`` float32 [sum M, 2], ``size`` int32 [sum M, 2].
    """
    counts = [m.num_blocks for m in motions]
    offsets = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)
    cat = lambda name, empty: np.concatenate([getattr(m, name) for m in motions]) if motions else empty  # noqa: E731
    np.savez_compressed(
        os.fspath(path),
        index=np.array([m.index for m in motions], np.int32),
        kind=np.array([m.kind for m in motions], "<U1"),
        offsets=offsets,
        dst=cat("dst", _EMPTY_F).astype(np.float32),
        src=cat("src", _EMPTY_F).astype(np.float32),
        size=cat("size", _EMPTY_I).astype(np.int32),
    )


def load_motion_npz(path) -> list[FrameMotion]:
    """Read what :func:`save_motion_npz` wrote. Raises CorruptVideoError naming the file and key if malformed."""
    p = os.fspath(path)
    try:
        with np.load(p) as z:
            for k in ("index", "kind", "offsets", "dst", "src", "size"):
                if k not in z.files:
                    raise CorruptVideoError(f"{p}: motion npz lacks array {k!r}")
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise VideoFileError(f"{p}: no such motion npz") from None
    except (OSError, ValueError) as e:
        if isinstance(e, CorruptVideoError):
            raise
        raise CorruptVideoError(f"{p}: not a motion npz ({e})") from e
    off = data["offsets"]
    if off.shape != (len(data["index"]) + 1,) or off[-1] != len(data["dst"]):
        raise CorruptVideoError(f"{p}: motion npz 'offsets' does not match 'index' / 'dst'")
    return [
        FrameMotion(int(i), str(k), data["dst"][a:b], data["src"][a:b], data["size"][a:b])
        for i, k, a, b in zip(data["index"], data["kind"], off[:-1], off[1:])
    ]


def motion_stats(motions) -> dict:
    """Statistics of a list of :class:`FrameMotion` (what ``codgs-warp mvs`` prints): frame and I-frame counts, vectors
    per P-frame, motion length in pixels (median, p90, max), the share of zero and sub-pixel motions, block sizes."""
    p = [m for m in motions if m.kind == "P"]
    counts = np.array([m.num_blocks for m in p], np.int64)
    mags = np.concatenate([np.linalg.norm(m.motion, axis=1) for m in p]) if p else np.zeros(0)
    sizes = np.concatenate([m.size for m in p]) if p else np.zeros((0, 2), np.int32)
    hist = {}
    for (w, h), c in zip(*np.unique(sizes, axis=0, return_counts=True)) if len(sizes) else []:
        hist[f"{w}x{h}"] = int(c)
    frac = mags - np.floor(mags) if len(mags) else mags
    return {
        "frames": len(motions),
        "i_frames": [m.index for m in motions if m.kind == "I"],
        "p_frames": len(p),
        "mvs_per_p_frame_mean": float(counts.mean()) if len(counts) else 0.0,
        "mvs_per_p_frame_min": int(counts.min()) if len(counts) else 0,
        "mvs_per_p_frame_max": int(counts.max()) if len(counts) else 0,
        "motion_px_median": float(np.median(mags)) if len(mags) else 0.0,
        "motion_px_p90": float(np.percentile(mags, 90)) if len(mags) else 0.0,
        "motion_px_max": float(mags.max()) if len(mags) else 0.0,
        "zero_motion_fraction": float(np.mean(mags == 0)) if len(mags) else 0.0,
        "subpel_fraction": float(np.mean(frac > 0)) if len(mags) else 0.0,
        "block_sizes": hist,
    }
