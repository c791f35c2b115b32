"""``codgs-warp encode`` (images folder or video → low-delay mp4) and ``codgs-warp mvs`` (MV statistics)."""

from __future__ import annotations

import json
import os
import sys

import numpy as np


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
    p.add_argument("--scale", type=float, default=None,
                   help="resize by this factor (e.g. 0.5; rounded to even sizes)")
    p.set_defaults(func=_encode)

    q = subparsers.add_parser(
        "mvs",
        help="print motion-vector statistics of a video (optionally save the vectors to npz)",
        description="Decode VIDEO with motion-vector export and print per-frame and overall statistics.",
    )
    q.add_argument("video")
    q.add_argument("--npz", default=None, help="save all frames' vectors here (see codec.save_motion_npz)")
    q.add_argument("--json", default=None, help="write the statistics as JSON here")
    q.add_argument("--per-frame", action="store_true", help="print one line per frame")
    q.set_defaults(func=_mvs)


def _encode(args) -> int:
    import itertools

    from .encode import encode_video, iter_source_frames, resize_frames, scaled_size
    from .errors import EncodeError
    from .probe import probe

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
        from tqdm import tqdm

        frames = tqdm(frames, desc=f"encode {os.path.basename(args.out)}", unit="frame", disable=None, leave=False)
    except ImportError:
        pass
    s = encode_video(frames, args.out, fps=fps, gop=args.gop, crf=args.crf, preset=args.preset,
                     x264_params=params or None, pad_odd=args.pad_odd)
    print(f"{s.path}: {s.frames} frames {s.width}x{s.height} @ {s.fps:g} fps, I-frames at "
          f"{_short(s.i_frames)}, {s.bytes} bytes ({s.bytes_per_frame:.0f} per frame)")
    return 0


def _short(xs, n=8) -> str:
    xs = list(xs)
    return str(xs) if len(xs) <= n else "[" + ", ".join(map(str, xs[:n])) + f", ... ({len(xs)} total)]"


def motion_stats(motions) -> dict:
    """Summary statistics of a list of FrameMotion (what ``codgs-warp mvs`` prints)."""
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


def _mvs(args) -> int:
    from .motion_vectors import MotionVectorReader, save_motion_npz

    motions = []
    with MotionVectorReader(args.video) as r:
        head = f"{r.path}: {r.width}x{r.height}, codec {r.codec}, fps {r.fps}, reference frames {r.refs}"
        print(head)
        for m in r:
            motions.append(m)
            if args.per_frame:
                if m.num_blocks:
                    mag = np.linalg.norm(m.motion, axis=1)
                    print(f"  frame {m.index:5d} {m.kind}  {m.num_blocks:6d} MVs  |m| median {np.median(mag):6.2f} "
                          f"max {mag.max():6.2f} px  mean ({m.motion[:, 0].mean():+.2f}, {m.motion[:, 1].mean():+.2f})")
                else:
                    print(f"  frame {m.index:5d} {m.kind}  {0:6d} MVs")
        skipped = list(r.skipped)
    st = motion_stats(motions)
    st["video"] = args.video
    st["skipped"] = skipped
    print(f"  {st['frames']} frames, I-frames at {_short(st['i_frames'])}, {st['p_frames']} P-frames")
    print(f"  MVs per P-frame: mean {st['mvs_per_p_frame_mean']:.1f} (min {st['mvs_per_p_frame_min']}, "
          f"max {st['mvs_per_p_frame_max']})")
    print(f"  |motion| px: median {st['motion_px_median']:.2f}, p90 {st['motion_px_p90']:.2f}, max "
          f"{st['motion_px_max']:.2f}; zero {100 * st['zero_motion_fraction']:.0f}%, "
          f"sub-pel {100 * st['subpel_fraction']:.0f}%")
    print("  block sizes: " + ", ".join(f"{k} {v}" for k, v in st["block_sizes"].items()))
    if skipped:
        print(f"  skipped frames: {_short(skipped)}", file=sys.stderr)
    if args.npz:
        save_motion_npz(args.npz, motions)
        print(f"  saved {sum(m.num_blocks for m in motions)} vectors to {args.npz}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(st, f, indent=2)
    return 0
