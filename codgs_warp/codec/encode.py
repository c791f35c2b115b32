"""Low-delay H.264 encoding (libx264 through PyAV) with a check of what was written.

Low delay here means what CoDGS assumes (paper, Sec. 3.1-3.2): only I- and P-frames, every P-frame
predicted from frame t-1 alone (one reference frame), no scene-cut I-frames, and I-frames exactly at the
multiples of the GOP length. The options go through ``x264-params``: libx264 ignores a plain
``bframes=0`` PyAV option (DESIGN.md, codec facts).
"""

from __future__ import annotations

import itertools
import os
import re
import tempfile
from dataclasses import dataclass
from typing import Iterable, Iterator

import av
import cv2
import numpy as np

from ..ply import current_umask
from .errors import CorruptVideoError, EncodeError, VideoFileError
from .probe import StreamCheck, av_message, check_low_delay, fps_fraction, open_input, probe

# Keys that make a stream low delay; encode_video sets them and refuses conflicting user values.
_RESERVED = ("bframes", "ref", "scenecut", "keyint", "min-keyint", "open-gop", "b-pyramid", "intra-refresh")
_ME_METHODS = ("dia", "hex", "umh", "esa", "tesa")
PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow", "placebo")
_CONTAINERS = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "matroska", ".h264": "h264", ".264": "h264"}


@dataclass(frozen=True)
class EncodeSummary:
    """What :func:`encode_video` wrote (after its decode check passed)."""

    path: str
    frames: int
    """Number of frames in the stream."""
    width: int
    """Encoded width in pixels (the input width, plus one padded column where ``pad_odd`` applied)."""
    height: int
    """Encoded height in pixels."""
    i_frames: list[int]
    """Indices of the I-frames: [0, gop, 2 gop, ...] or [0]."""
    bytes: int
    """File size in bytes."""
    fps: float
    gop: int | None
    x264_params: str
    """The ``x264-params`` string passed to libx264."""

    @property
    def bytes_per_frame(self) -> float:
        return self.bytes / max(self.frames, 1)


def _parse_params(x264_params) -> dict[str, str]:
    if x264_params is None:
        return {}
    if isinstance(x264_params, str):
        out = {}
        for item in filter(None, x264_params.split(":")):
            key, sep, value = item.partition("=")
            out[key.strip()] = value.strip() if sep else "1"
        return out
    if isinstance(x264_params, dict):
        return {str(k).strip(): str(v).strip() for k, v in x264_params.items()}
    raise EncodeError(f"x264_params must be a dict or an 'a=b:c=d' string, got {type(x264_params).__name__}")


def low_delay_params(gop: int | None, x264_params=None) -> str:
    """The ``x264-params`` string of a low-delay stream with I-frames every ``gop`` frames (None: first only).

    ``x264_params`` (dict or ``"a=b:c=d"`` string) adds libx264 options, notably the sender-side motion
    search: ``me`` (dia | hex | umh | esa | tesa), ``subme`` (0-11, sub-pixel refinement; 0 = full-pel
    only), ``merange`` (search range in pixels, >= 4). Values that would break low delay are refused.
    """
    if gop is not None:
        if isinstance(gop, bool) or not isinstance(gop, (int, np.integer)) or gop < 1:
            raise EncodeError(f"gop must be a positive integer or None, got {gop!r}")
        gop = int(gop)
    user = _parse_params(x264_params)
    keyint = "infinite" if gop is None else str(gop)
    fixed = {
        "bframes": "0",
        "ref": "1",
        "scenecut": "0",
        "keyint": keyint,
        "min-keyint": keyint if gop else "1",
        "open-gop": "0",
        "b-pyramid": "none",
        "intra-refresh": "0",
    }
    for key in _RESERVED:
        if key in user and user[key] != fixed[key]:
            raise EncodeError(
                f"x264 option {key}={user[key]} breaks the low-delay stream (set by encode_video: {key}={fixed[key]})"
            )
    if "me" in user and user["me"] not in _ME_METHODS:
        raise EncodeError(f"x264 option me={user['me']}: not one of {', '.join(_ME_METHODS)}")
    for key, lo, hi in (("subme", 0, 11), ("merange", 4, 1024)):
        if key in user:
            try:
                v = int(user[key])
            except ValueError:
                raise EncodeError(f"x264 option {key}={user[key]}: not an integer") from None
            if not lo <= v <= hi:
                raise EncodeError(f"x264 option {key}={v}: outside [{lo}, {hi}]")
    for key, value in user.items():
        if not re.fullmatch(r"[a-z0-9][a-z0-9-]*", key) or not re.fullmatch(r"[A-Za-z0-9.,+/_-]*", value):
            raise EncodeError(f"x264 option {key}={value}: not a valid option name / value")
    merged = {**fixed, **{k: v for k, v in user.items() if k not in fixed}}
    if gop is None:
        merged.pop("min-keyint")  # x264 derives it; with keyint=infinite and scenecut=0 only frame 0 is I
    return ":".join(f"{k}={v}" for k, v in merged.items())


# --- temporary files: unique per writer, and removed once their writer is gone --------------------------------------

_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[A-Za-z0-9_]+\.(?:part\.[A-Za-z0-9]+|tmp)$")


def temporary_file(path, suffix: str = ".tmp") -> str:
    """Create an empty, uniquely named temporary file beside ``path`` and return its name:
    ``.<name>.<pid>.<random><suffix>`` in the same folder (so that :func:`os.replace` onto ``path`` is atomic and
    two writers of one ``path`` never share a temporary). The pid lets :func:`remove_stale_temporaries` tell the
    temporaries of a killed writer from those of a live one. ``suffix`` starts with ``.part.`` or is ``.tmp``. The file
    has the permissions :func:`open` would give it (umask), not mkstemp's 0600."""
    out = os.fspath(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{os.path.basename(out)}.{os.getpid()}.", suffix=suffix, dir=os.path.dirname(os.path.abspath(out))
    )
    os.close(fd)
    # mkstemp makes 0600; the renamed file gets the permissions open() would give
    os.chmod(tmp, 0o666 & ~current_umask())
    return tmp


def process_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (True where it cannot be told, e.g. another user's): the temporaries and
    partial folders of a writer are removed only once it is gone."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists (another user's) or cannot tell: keep its files
    return True


def remove_stale_temporaries(folder, name: str | None = None) -> list[str]:
    """Remove the temporaries of :func:`temporary_file` in ``folder`` whose writer process is gone (a ``kill -9``
    during an encode leaves its ``.part.mp4``); those of live processes (this one included) are kept. ``name``: only
    the temporaries of that output file name. Returns the paths removed."""
    folder = os.fspath(folder)
    try:
        entries = os.listdir(folder)
    except OSError:
        return []
    removed = []
    for entry in entries:
        m = _TEMP_RE.match(entry)
        if m is None or (name is not None and m.group("name") != name):
            continue
        pid = int(m.group("pid"))
        if pid == os.getpid() or process_alive(pid):
            continue
        p = os.path.join(folder, entry)
        try:
            os.unlink(p)
            removed.append(p)
        except OSError:
            pass
    return removed


def _check_frame(frame, i: int, path: str, shape) -> np.ndarray:
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        raise EncodeError(f"{path}: frame {i} has dtype {a.dtype}; expected uint8 [H,W,3] RGB")
    if a.ndim != 3 or a.shape[2] != 3:
        raise EncodeError(f"{path}: frame {i} has shape {a.shape}; expected uint8 [H,W,3] RGB")
    if shape is not None and a.shape != shape:
        raise EncodeError(f"{path}: frame {i} has shape {a.shape}, frame 0 had {shape}; all frames must match")
    return np.ascontiguousarray(a)


def _pad_even(a: np.ndarray) -> np.ndarray:
    h, w = a.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return a
    return np.pad(a, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def _encode_settings(
    out_path: str, *, gop, crf, preset: str, x264_params, threads
) -> tuple[dict[str, str], str, str, str]:
    """:func:`encode_video`'s settings checked before anything is written: (x264 params, container suffix, PyAV
    format, output folder); EncodeError for a bad setting, VideoFileError for a folder that does not exist."""
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise EncodeError(f"{out_path}: threads must be a positive integer, got {threads!r}")
    user = _parse_params(x264_params)
    user.setdefault("threads", str(int(threads)))
    params = low_delay_params(gop, user)
    if preset not in PRESETS:
        raise EncodeError(f"{out_path}: unknown x264 preset {preset!r} (one of {', '.join(PRESETS)})")
    if not 0 <= float(crf) <= 51:
        raise EncodeError(f"{out_path}: crf {crf} outside [0, 51]")
    suffix = os.path.splitext(out_path)[1].lower()
    fmt = _CONTAINERS.get(suffix)
    if fmt is None:
        raise EncodeError(f"{out_path}: unknown container suffix {suffix!r} (use one of {', '.join(_CONTAINERS)})")
    folder = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(folder):
        raise VideoFileError(f"{out_path}: folder {folder} does not exist")
    return params, suffix, fmt, folder


def encode_video(
    frames: Iterable[np.ndarray],
    path,
    *,
    fps=30,
    gop: int | None = None,
    crf: float = 23,
    preset: str = "veryfast",
    x264_params=None,
    pad_odd: bool = False,
    threads: int = 1,
) -> EncodeSummary:
    """Encode RGB frames as a low-delay H.264 stream and check it by decoding.

    frames:      iterable of uint8 [H, W, 3] RGB images, all the same size. yuv420p needs even H and W:
                 odd sizes are refused unless ``pad_odd`` (then one edge-replicated column / row is added at
                 the right / bottom, so pixel coordinates of the original image are unchanged).
    path:        output file; the container follows the suffix (.mp4, .mov, .mkv, .h264). Written to a
                 temporary file in the same folder (``.<name>.<pid>.<random>.part<suffix>``, unique per call) and
                 renamed on success; the temporaries of earlier writers of ``path`` that were killed are removed
                 first. mp4 / mov get ``faststart`` (index first), so a truncated file still decodes up to the cut.
    fps:         frames per second (int, float or Fraction).
    gop:         I-frame every ``gop`` frames (frames 0, gop, 2 gop, ...); None: only frame 0 is an I-frame.
    crf:         x264 constant rate factor (0-51, lower = better quality).
    preset:      x264 preset (ultrafast ... placebo); it sets the default motion search.
    x264_params: extra libx264 options, dict or "a=b:c=d" string, e.g. {"me": "umh", "subme": 7,
                 "merange": 24} for the sender-side motion search. Options that would break low delay
                 (bframes, ref, scenecut, keyint, ...) are refused.
    threads:     libx264 worker threads (>= 1; a ``threads`` key in ``x264_params`` takes precedence). x264's
                 motion search depends on its thread count, and its default follows the machine's core count, so
                 the default of 1 makes the bitstream (and every motion vector) the same on every machine; encode
                 several cameras in parallel instead.

    Returns an :class:`EncodeSummary`. Raises EncodeError on bad input or when the written stream has a
    frame that is not I or P, or I-frames elsewhere than asked; VideoFileError when it cannot write.
    """
    out_path = os.fspath(path)
    params, suffix, fmt, folder = _encode_settings(
        out_path, gop=gop, crf=crf, preset=preset, x264_params=x264_params, threads=threads
    )
    rate = fps_fraction(fps)
    remove_stale_temporaries(folder, os.path.basename(out_path))
    try:
        tmp = temporary_file(out_path, ".part" + suffix)
    except OSError as e:
        raise VideoFileError(f"{out_path}: cannot write in {folder} ({e.strerror or e})") from e
    try:
        n, width, height = _write(frames, tmp, out_path, fmt, rate, crf, preset, params, pad_odd)
        check = _check_written(tmp, out_path, n, gop, params)
        os.replace(tmp, out_path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return EncodeSummary(
        out_path, n, width, height, check.i_frames, os.path.getsize(out_path), float(rate), gop, params
    )


def _check_written(tmp: str, out_path: str, n: int, gop: int | None, params) -> StreamCheck:
    """The decode check of the stream just written to ``tmp`` (for ``out_path``); ``EncodeError`` when it is not low
    delay, does not decode all ``n`` frames, or has its I-frames elsewhere than at the multiples of ``gop``."""
    check = check_low_delay(tmp)
    expected = list(range(0, n, gop)) if gop else [0]
    problem = check.problem()
    if check.frames != n:
        problem = f"{check.frames} frames decode, {n} were encoded"
    elif problem is None and check.i_frames != expected:
        problem = f"I-frames at {check.i_frames[:12]}, expected {expected[:12]}"
    if problem:
        raise EncodeError(f"{out_path}: the encoded stream is not low delay: {problem} (x264-params {params})")
    return check


def _write(frames, tmp, out_path, fmt, rate, crf, preset, params, pad_odd):
    options = {"movflags": "+faststart"} if fmt in ("mp4", "mov") else {}
    try:
        container = av.open(tmp, mode="w", format=fmt, options=options)
    except (av.error.FFmpegError, OSError) as e:
        raise VideoFileError(f"{out_path}: cannot write ({av_message(e)})") from e
    n, shape, width, height = 0, None, 0, 0
    ok = False
    try:
        stream = None
        for i, frame in enumerate(frames):
            a = _check_frame(frame, i, out_path, shape)
            if shape is None:
                shape = a.shape
                h, w = shape[:2]
                if (h % 2 or w % 2) and not pad_odd:
                    raise EncodeError(
                        f"{out_path}: frame size {w}x{h} is odd; yuv420p H.264 needs even width and height "
                        "(crop the frames, or pass pad_odd=True / --pad-odd to pad one pixel at the right/bottom)"
                    )
                if h < 16 or w < 16:
                    raise EncodeError(f"{out_path}: frame size {w}x{h} is smaller than one 16x16 macroblock")
                height, width = h + h % 2, w + w % 2
                stream = container.add_stream("libx264", rate=rate)
                stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
                stream.codec_context.time_base = 1 / rate
                stream.options = {"preset": preset, "crf": f"{float(crf):g}", "x264-params": params}
            vf = av.VideoFrame.from_ndarray(_pad_even(a), format="rgb24")
            vf.pts = i
            for packet in stream.encode(vf):
                container.mux(packet)
            n += 1
        if stream is None:
            raise EncodeError(f"{out_path}: no frames to encode")
        for packet in stream.encode(None):
            container.mux(packet)
        ok = True
    except av.error.FFmpegError as e:
        raise EncodeError(f"{out_path}: libx264 / muxer failed at frame {n} ({av_message(e)})") from e
    finally:
        try:
            container.close()
        except av.error.FFmpegError as e:
            if ok:
                raise VideoFileError(f"{out_path}: cannot finish writing ({av_message(e)})") from e
    return n, width, height


# --- frame sources for the command line and the dataset loaders ------------------------------------------

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def list_images(folder) -> list[str]:
    """Image files of ``folder`` sorted by name (numbers compared as numbers: 2.png before 10.png)."""
    d = os.fspath(folder)
    if not os.path.isdir(d):
        raise VideoFileError(f"{d}: not a folder")
    names = [f for f in os.listdir(d) if f.lower().endswith(IMAGE_SUFFIXES) and not f.startswith(".")]
    if not names:
        raise VideoFileError(f"{d}: holds no images ({', '.join(IMAGE_SUFFIXES)})")

    def key(name):
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]

    return [os.path.join(d, f) for f in sorted(names, key=key)]


def iter_images(paths) -> Iterator[np.ndarray]:
    """Read image files as uint8 [H, W, 3] RGB, one at a time."""
    for p in paths:
        img = cv2.imread(os.fspath(p), cv2.IMREAD_COLOR)
        if img is None:
            raise VideoFileError(f"{p}: cannot read as an image")
        yield np.ascontiguousarray(img[:, :, ::-1])


def iter_video_frames(path) -> Iterator[np.ndarray]:
    """Decode a video file as uint8 [H, W, 3] RGB frames in display order."""
    container, stream = open_input(path)
    try:
        try:
            for frame in container.decode(stream):
                yield frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as e:
            raise CorruptVideoError(f"{os.fspath(path)}: decoding failed ({av_message(e)})") from e
    finally:
        container.close()


def iter_source_frames(source) -> Iterator[np.ndarray]:
    """Frames of ``source``: a folder of images (sorted by name) or a video file."""
    s = os.fspath(source)
    if os.path.isdir(s):
        return iter_images(list_images(s))
    return iter_video_frames(s)


def resize_frames(frames: Iterable[np.ndarray], size) -> Iterator[np.ndarray]:
    """Resize uint8 [H, W, 3] frames to ``size`` = (width, height) (area averaging when shrinking)."""
    w, h = int(size[0]), int(size[1])
    for f in frames:
        if f.shape[1] == w and f.shape[0] == h:
            yield f
        else:
            interp = cv2.INTER_AREA if w < f.shape[1] else cv2.INTER_CUBIC
            yield cv2.resize(f, (w, h), interpolation=interp)


def scaled_size(width: int, height: int, scale: float) -> tuple[int, int]:
    """(width, height) times ``scale``, rounded to the nearest even numbers (yuv420p), at least 16."""
    if not scale > 0:
        raise EncodeError(f"scale must be > 0, got {scale}")
    return (max(16, 2 * int(round(width * scale / 2))), max(16, 2 * int(round(height * scale / 2))))


def reencode_low_delay(
    src,
    dst,
    *,
    size=None,
    fps=None,
    gop: int | None = None,
    crf: float = 23,
    preset: str = "veryfast",
    x264_params=None,
    max_frames: int | None = None,
) -> EncodeSummary:
    """Decode the video ``src`` and encode it as low-delay H.264 at ``dst`` (see :func:`encode_video`).

    size: (width, height) to resize to (None: keep; odd sizes are padded by one pixel). fps: None keeps the
    source's (30 if unknown). Use it for camera videos with B-frames or several reference frames, which the
    motion-vector reader refuses or warns about (``check_low_delay(src).low_delay`` tells).
    """
    info = probe(src)
    frames = iter_video_frames(src)
    if max_frames is not None:
        frames = itertools.islice(frames, max_frames)
    if size is not None:
        frames = resize_frames(frames, size)
    return encode_video(
        frames, dst, fps=fps or info.fps or 30, gop=gop, crf=crf, preset=preset, x264_params=x264_params, pad_odd=True
    )
