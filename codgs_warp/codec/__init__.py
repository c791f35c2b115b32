"""H.264 for CoDGS: low-delay encoding and motion-vector extraction (paper, Sec. 3.1-3.2).

from codgs_warp.codec import encode_video, MotionVectorReader, MultiViewReader
encode_video(frames, "cam00.mp4", gop=30)           # I P P ... P I P ...: no B-frames, one reference
for fm in MotionVectorReader("cam00.mp4"):          # FrameMotion(index, kind, dst, src, size, image)
    ...
with MultiViewReader(paths, prefetch=True) as mv:   # MultiViewFrame(index, kind, motions, decode_ms)
    for frame in mv: ...
"""

from .encode import (
    EncodeSummary,
    encode_video,
    iter_source_frames,
    list_images,
    low_delay_params,
    reencode_low_delay,
    resize_frames,
    scaled_size,
)
from .errors import (
    CameraMismatchError,
    CodecError,
    CorruptVideoError,
    EncodeError,
    NotLowDelayError,
    ResolutionChangeError,
    VideoFileError,
)
from .motion_vectors import (
    FrameMotion,
    MotionVectorReader,
    load_motion_npz,
    motion_from_side_data,
    motion_stats,
    read_motion,
    save_motion_npz,
)
from .multiview import MultiViewFrame, MultiViewReader
from .probe import StreamCheck, VideoInfo, check_low_delay, h264_max_ref_frames, probe

__all__ = [
    "CameraMismatchError",
    "CodecError",
    "CorruptVideoError",
    "EncodeError",
    "EncodeSummary",
    "FrameMotion",
    "MotionVectorReader",
    "MultiViewFrame",
    "MultiViewReader",
    "NotLowDelayError",
    "ResolutionChangeError",
    "StreamCheck",
    "VideoFileError",
    "VideoInfo",
    "check_low_delay",
    "encode_video",
    "h264_max_ref_frames",
    "iter_source_frames",
    "list_images",
    "load_motion_npz",
    "low_delay_params",
    "motion_from_side_data",
    "motion_stats",
    "probe",
    "read_motion",
    "reencode_low_delay",
    "resize_frames",
    "scaled_size",
    "save_motion_npz",
]
