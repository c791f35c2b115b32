"""Exceptions of the codec package.

Every class subclasses ``ValueError`` or ``OSError`` (through :class:`CodecError`, which subclasses
neither, as a common base to catch them all), so that the ``codgs-warp`` command prints the message as
one line. Messages name the file and the problem.
"""

from __future__ import annotations


class CodecError(Exception):
    """Base of every error raised by ``codgs_warp.codec``."""


class VideoFileError(CodecError, OSError):
    """A video file is missing, empty, not a video, or cannot be written."""


class CorruptVideoError(CodecError, ValueError):
    """A video file opened but its contents could not be decoded (truncated or corrupt data)."""


class NotLowDelayError(CodecError, ValueError):
    """A stream is not low delay: it has B-frames (or other frame types than I and P)."""


class EncodeError(CodecError, ValueError):
    """Bad input to the encoder, or the written stream failed its low-delay check."""


class ResolutionChangeError(CodecError, ValueError):
    """A stream's frames change size part way (its motion vectors would be read in the wrong pixel grid)."""


class CameraMismatchError(CodecError, ValueError):
    """The cameras of a multi-view set disagree on frame count or on the I/P pattern."""


RE_ENCODE_HINT = "re-encode it as low delay with `codgs-warp encode SRC OUT` (x264-params bframes=0:ref=1:scenecut=0)"
