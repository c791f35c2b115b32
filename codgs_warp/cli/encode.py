"""``codgs-warp encode``: an images folder or a video as a low-delay H.264 stream (what the update reads)."""

from __future__ import annotations

import itertools
import os

from .options import short_list

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "encode",
        help="encode an images folder or a video as a low-delay H.264 mp4 (I/P only, one reference)",
        description="Encode SRC (a folder of images, sorted by name, or a video file) as a low-delay H.264 "
        "stream: no B-frames, one reference frame, no scene-cut I-frames, I-frames every --gop frames.",
    )
    p.add_argument("src", help="folder of images (png/jpg/...) or a video file")
    p.add_argument("out", help="output video (.mp4, .mkv, .mov or .h264)")
    p.add_argument("--fps", type=float, default=None, help="frames per second (default: the source video's, else 30)")
    p.add_argument("--gop", type=int, default=None, help="I-frame every GOP frames (default: only the first frame)")
    p.add_argument("--crf", type=float, default=23, help="x264 constant rate factor, 0-51 (default 23)")
    p.add_argument("--preset", default="veryfast", help="x264 preset (default veryfast)")
    p.add_argument("--me", default=None, help="motion search method: dia, hex, umh, esa, tesa")
    p.add_argument("--subme", type=int, default=None, help="sub-pixel motion refinement 0-11 (0: full-pel only)")
    p.add_argument("--merange", type=int, default=None, help="motion search range in pixels")
    p.add_argument("--x264-params", default=None, help="further libx264 options, 'a=b:c=d'")
    p.add_argument("--pad-odd", action="store_true", help="pad odd frame sizes by one pixel at the right/bottom")
    p.add_argument("--max-frames", type=int, default=None, help="encode at most this many frames")
    p.add_argument("--scale", type=float, default=None, help="resize by this factor (e.g. 0.5; rounded to even sizes)")
    p.set_defaults(func=_encode)


def _encode(args) -> int:
    """``codgs-warp encode``: the source's frames (at most ``--max-frames``, resized by ``--scale``) encoded with x264
    into a low-delay H.264 video."""
    # deferred: keeps `codgs-warp --help` fast (the codec module imports PyAV)
    from ..codec import EncodeError, encode_video, iter_source_frames, probe, resize_frames, scaled_size

    fps = args.fps
    if fps is None:
        fps = 30.0
        if not os.path.isdir(args.src):
            fps = probe(args.src).fps or 30.0
    params = {}
    if args.x264_params:
        for item in filter(None, args.x264_params.split(":")):
            k, _, v = item.partition("=")
            params[k] = v or "1"
    for key in ("me", "subme", "merange"):
        if getattr(args, key) is not None:
            params[key] = getattr(args, key)
    frames = iter_source_frames(args.src)
    if args.max_frames is not None:
        frames = itertools.islice(frames, args.max_frames)
    if args.scale is not None and args.scale != 1:
        first = next(frames, None)
        if first is None:
            raise EncodeError(f"{args.src}: no frames")
        size = scaled_size(first.shape[1], first.shape[0], args.scale)
        frames = resize_frames(itertools.chain([first], frames), size)
    try:
        from tqdm import tqdm  # deferred: keeps `codgs-warp --help` fast

        frames = tqdm(frames, desc=f"encode {os.path.basename(args.out)}", unit="frame", disable=None, leave=False)
    except ImportError:
        pass
    s = encode_video(
        frames,
        args.out,
        fps=fps,
        gop=args.gop,
        crf=args.crf,
        preset=args.preset,
        x264_params=params or None,
        pad_odd=args.pad_odd,
    )
    print(
        f"{s.path}: {s.frames} frames {s.width}x{s.height} @ {s.fps:g} fps, I-frames at "
        f"{short_list(s.i_frames)}, {s.bytes} bytes ({s.bytes_per_frame:.0f} per frame)"
    )
    return 0
