"""Opening and inspecting video files: container checks, stream facts, H.264 SPS fields, frame types.

All functions raise :class:`~codgs_warp.codec.errors.VideoFileError` for a missing, empty or unreadable
file and :class:`~codgs_warp.codec.errors.CorruptVideoError` when FFmpeg cannot make sense of it, each
with the file's name in the message.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction
from typing import NamedTuple

import av

from .errors import CorruptVideoError, VideoFileError

# Decoders whose motion vectors FFmpeg exports with flags2=+export_mvs (HEVC's decoder exports none).
MV_CODECS = ("h264", "mpeg4", "mpeg2video", "mpeg1video", "h263")

# AVPictureType values (libavutil/avutil.h); int(frame.pict_type) gives one of these in PyAV 18 and 19.
PICT_TYPES = {0: "?", 1: "I", 2: "P", 3: "B", 4: "S", 5: "i", 6: "p", 7: "b"}
"""Letter per FFmpeg picture type: I, P, B; S (S(GMC)-VOP), i / p (SI / SP), b (BI); ? (none)."""


def av_message(e: BaseException) -> str:
    """A short text for an FFmpeg error (its strerror without the errno and file name decoration)."""
    msg = getattr(e, "strerror", None) or str(e)
    return str(msg).strip().rstrip(".")


def check_input_file(path) -> str:
    """Return ``path`` as a string after checking that it names a non-empty regular file."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise VideoFileError(f"{p}: no such video file")
    if os.path.isdir(p):
        raise VideoFileError(f"{p}: is a directory, not a video file")
    try:
        size = os.path.getsize(p)
    except OSError as e:
        raise VideoFileError(f"{p}: cannot read ({e.strerror or e})") from e
    if size == 0:
        raise VideoFileError(f"{p}: empty file (0 bytes)")
    return p


def _av_open(p: str):
    """``av.open`` for reading. PyAV 18 takes ``metadata_errors="replace"`` (a damaged tag string must not stop
    the decode; strict raises UnicodeDecodeError); PyAV 19 dropped that argument."""
    try:
        return av.open(p, mode="r", metadata_errors="replace")
    except TypeError:
        return av.open(p, mode="r")


def open_input(path):
    """Open ``path`` for reading: returns (container, first video stream).

    Raises VideoFileError (missing, empty, unreadable) or CorruptVideoError (FFmpeg cannot parse it,
    or it holds no video stream, as a truncated mp4 whose index is gone).
    """
    p = check_input_file(path)
    try:
        container = _av_open(p)
    except UnicodeDecodeError as e:  # a PyAV that decodes some other string strictly
        raise CorruptVideoError(
            f"{p}: cannot open as a video (undecodable metadata text: {e.reason}); the file is corrupt"
        ) from e
    except av.error.FFmpegError as e:
        if isinstance(e, OSError) and not isinstance(e, (av.error.EOFError, av.error.InvalidDataError)):
            raise VideoFileError(f"{p}: cannot open ({av_message(e)})") from e
        raise CorruptVideoError(
            f"{p}: cannot open as a video ({av_message(e)}); the file is truncated, corrupt or not a video"
        ) from e
    except OSError as e:
        raise VideoFileError(f"{p}: cannot open ({e.strerror or e})") from e
    if not container.streams.video:
        container.close()
        raise CorruptVideoError(f"{p}: holds no video stream (truncated, corrupt or not a video)")
    stream = container.streams.video[0]
    if stream.codec_context is None:  # e.g. a damaged sample description: FFmpeg knows no decoder for it
        container.close()
        raise CorruptVideoError(f"{p}: its video stream has an unknown or damaged codec tag (corrupt file?)")
    return container, stream


def rational_float(x) -> float | None:
    """A PyAV rational (Fraction in av 18, av.AVRational in av 19, where unset is a falsy 0/1) as float, or None."""
    if x is None or not x:
        return None
    try:
        return float(x)
    except TypeError:
        return x.numerator / x.denominator if x.denominator else None


def stream_fps(stream) -> float | None:
    """Frames per second of a PyAV video stream (average rate, else guessed / base rate), None if unknown."""
    for name in ("average_rate", "guessed_rate", "base_rate"):
        rate = rational_float(getattr(stream, name, None))
        if rate:
            return rate
    return None


def stream_frame_count(stream) -> int | None:
    """Frame count that the container index lists for a PyAV stream, None where it records none."""
    return int(stream.frames) if stream.frames and stream.frames > 0 else None


class VideoInfo(NamedTuple):
    """What :func:`probe` tells about a video file without decoding it all."""

    width: int
    """Frame width in pixels."""
    height: int
    """Frame height in pixels."""
    frames: int | None
    """Frame count from the container index; None where the container does not record it."""
    fps: float | None
    """Frames per second; None where unknown."""
    has_b_frames: bool
    """The decoder's reorder delay is non-zero: the stream may hold B-frames (readers check every frame)."""


def probe(path) -> VideoInfo:
    """(width, height, frame count if known, fps, has_b_frames) of the first video stream of ``path``."""
    container, stream = open_input(path)
    try:
        cc = stream.codec_context
        return VideoInfo(
            int(cc.width), int(cc.height), stream_frame_count(stream), stream_fps(stream), bool(cc.has_b_frames)
        )
    finally:
        container.close()


# --- H.264 sequence parameter set -------------------------------------------------------------------------


class _BitReader:
    def __init__(self, data: bytes):
        self.data = data
        self.pos = 0  # in bits

    def u(self, n: int) -> int:
        v = 0
        for _ in range(n):
            byte = self.pos >> 3
            if byte >= len(self.data):
                raise EOFError("SPS ends early")
            v = (v << 1) | ((self.data[byte] >> (7 - (self.pos & 7))) & 1)
            self.pos += 1
        return v

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
            if zeros > 31:
                raise ValueError("bad exp-Golomb code")
        return (1 << zeros) - 1 + self.u(zeros)

    def se(self) -> int:
        k = self.ue()
        return (k + 1) // 2 if k & 1 else -(k // 2)


def _unescape(nal: bytes) -> bytes:
    """Remove emulation-prevention bytes (00 00 03 → 00 00)."""
    out = bytearray()
    zeros = 0
    for b in nal:
        if zeros >= 2 and b == 3:
            zeros = 0
            continue
        out.append(b)
        zeros = zeros + 1 if b == 0 else 0
    return bytes(out)


def parse_sps_max_ref_frames(sps: bytes) -> int:
    """``max_num_ref_frames`` of an H.264 SPS NAL unit (with its one-byte NAL header, escaped)."""
    r = _BitReader(_unescape(sps[1:]))
    profile_idc = r.u(8)
    r.u(8)  # constraint flags
    r.u(8)  # level_idc
    r.ue()  # seq_parameter_set_id
    if profile_idc in (100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135):
        chroma_format_idc = r.ue()
        if chroma_format_idc == 3:
            r.u(1)  # separate_colour_plane_flag
        r.ue()  # bit_depth_luma_minus8
        r.ue()  # bit_depth_chroma_minus8
        r.u(1)  # qpprime_y_zero_transform_bypass_flag
        if r.u(1):  # seq_scaling_matrix_present_flag
            for i in range(8 if chroma_format_idc != 3 else 12):
                if r.u(1):  # seq_scaling_list_present_flag[i]
                    size = 16 if i < 6 else 64
                    last, nxt = 8, 8
                    for _ in range(size):
                        if nxt != 0:
                            nxt = (last + r.se() + 256) % 256
                        last = nxt if nxt != 0 else last
    r.ue()  # log2_max_frame_num_minus4
    poc_type = r.ue()
    if poc_type == 0:
        r.ue()  # log2_max_pic_order_cnt_lsb_minus4
    elif poc_type == 1:
        r.u(1)
        r.se()
        r.se()
        for _ in range(r.ue()):
            r.se()
    return r.ue()  # max_num_ref_frames


def _sps_max_ref_frames(sps: bytes | None) -> int | None:
    """:func:`parse_sps_max_ref_frames` of ``sps``, None when there is none or it does not parse."""
    if sps is None:
        return None
    try:
        return parse_sps_max_ref_frames(sps)
    except (EOFError, ValueError):
        return None


def _sps_from_extradata(extradata: bytes) -> bytes | None:
    if not extradata:
        return None
    if extradata[0] == 1 and len(extradata) > 8:  # avcC (mp4 / mkv)
        n_sps = extradata[5] & 0x1F
        if n_sps == 0:
            return None
        length = int.from_bytes(extradata[6:8], "big")
        return extradata[8 : 8 + length]
    return _sps_from_annexb(extradata)


def _sps_from_annexb(data: bytes) -> bytes | None:
    i = 0
    while True:
        j = data.find(b"\x00\x00\x01", i)
        if j < 0 or j + 3 >= len(data):
            return None
        start = j + 3
        if data[start] & 0x1F == 7:
            end = data.find(b"\x00\x00\x01", start)
            nal = data[start : end if end >= 0 else len(data)]
            return nal.rstrip(b"\x00")
        i = start


def stream_max_ref_frames(stream) -> int | None:
    """``max_num_ref_frames`` from the SPS in an open PyAV H.264 stream's extradata (None if absent)."""
    cc = stream.codec_context
    if cc.name != "h264":
        return None
    return _sps_max_ref_frames(_sps_from_extradata(bytes(cc.extradata or b"")))


def h264_max_ref_frames(path) -> int | None:
    """``max_num_ref_frames`` from the SPS of an H.264 file (1 for our low-delay encodes).

    None when the stream is not H.264 or carries no readable SPS. More than one reference frame means a
    P-frame's motion vector may point past frame t-1, and FFmpeg does not export which reference it used.
    """
    container, stream = open_input(path)
    try:
        if stream.codec_context.name != "h264":
            return None
        refs = stream_max_ref_frames(stream)
        if refs is not None:
            return refs
        sps = None  # no extradata (Annex B elementary stream): the SPS travels in the first packet
        for packet in container.demux(stream):
            sps = _sps_from_annexb(bytes(packet))
            break
        return _sps_max_ref_frames(sps)
    except av.error.FFmpegError as e:
        raise CorruptVideoError(f"{os.fspath(path)}: cannot read the stream header ({av_message(e)})") from e
    finally:
        container.close()


# --- frame types -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamCheck:
    """Result of :func:`check_low_delay`: the frame-type pattern of a stream, decoded frame by frame."""

    path: str
    kinds: str
    """One letter per decoded frame in display order ('I', 'P', 'B', ...; see PICT_TYPES)."""
    refs: int | None
    """``max_num_ref_frames`` of the H.264 SPS (None: not H.264 or not readable)."""
    codec: str
    """FFmpeg decoder name, e.g. 'h264'."""
    width: int
    height: int
    fps: float | None

    @property
    def frames(self) -> int:
        return len(self.kinds)

    @property
    def i_frames(self) -> list[int]:
        """Indices of the I-frames."""
        return [i for i, k in enumerate(self.kinds) if k == "I"]

    @property
    def low_delay(self) -> bool:
        """Every frame is I or P, the first is I, and at most one reference frame is used."""
        return (
            len(self.kinds) > 0
            and self.kinds[0] == "I"
            and set(self.kinds) <= {"I", "P"}
            and (self.refs is None or self.refs <= 1)
        )

    def problem(self) -> str | None:
        """Why the motion-vector reader cannot use the stream as it is (not low delay, or a codec without MV
        export such as HEVC), or None when it can."""
        if self.codec not in MV_CODECS:
            return f"codec {self.codec} has no motion-vector export in FFmpeg"
        if not self.kinds:
            return "no frame decodes"
        bad = sorted(set(self.kinds) - {"I", "P"})
        if bad:
            first = min(self.kinds.index(b) for b in bad)
            return f"has frame types {', '.join(bad)} (first at frame {first}); only I and P are low delay"
        if self.kinds[0] != "I":
            return "does not start with an I-frame"
        if self.refs is not None and self.refs > 1:
            return f"uses {self.refs} reference frames; motion vectors may point past frame t-1"
        return None


def check_low_delay(path) -> StreamCheck:
    """Decode every frame of ``path`` (no images, no motion vectors) and report its frame types.

    Raises CorruptVideoError when a packet fails to decode.
    """
    p = os.fspath(path)
    refs = h264_max_ref_frames(p)
    container, stream = open_input(p)
    kinds = []
    try:
        cc = stream.codec_context
        cc.thread_count = 1
        try:
            for packet in container.demux(stream):
                for frame in packet.decode():
                    kinds.append(PICT_TYPES.get(int(frame.pict_type), "?"))
        except av.error.FFmpegError as e:
            raise CorruptVideoError(f"{p}: frame {len(kinds)} does not decode ({av_message(e)})") from e
        return StreamCheck(p, "".join(kinds), refs, cc.name, int(cc.width), int(cc.height), stream_fps(stream))
    finally:
        container.close()


def fps_fraction(fps) -> Fraction:
    """``fps`` (int, float or Fraction, > 0) as a Fraction with a small denominator (29.97 → 2997/100)."""
    try:
        f = Fraction(fps).limit_denominator(1001)
    except (TypeError, ValueError) as e:
        raise ValueError(f"fps must be a positive number, got {fps!r}") from e
    if f <= 0:
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    return f
