"""``codgs-warp mvs VIDEO``: decode a video with motion-vector export and print (or save) the vectors' statistics."""

from __future__ import annotations

import json
import sys

import numpy as np

from .options import short_list

__all__ = ["register"]


def register(subparsers) -> None:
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


def _mvs(args) -> int:
    """Print per-frame lines (``--per-frame``) and the statistics; save the vectors (``--npz``) and the statistics
    (``--json``)."""
    from ..codec import MotionVectorReader, motion_stats, save_motion_npz  # deferred: keeps `--help` fast (PyAV)

    motions = []
    with MotionVectorReader(args.video) as r:
        head = f"{r.path}: {r.width}x{r.height}, codec {r.codec}, fps {r.fps}, reference frames {r.refs}"
        print(head)
        for m in r:
            motions.append(m)
            if args.per_frame:
                if m.num_blocks:
                    mag = np.linalg.norm(m.motion, axis=1)
                    print(
                        f"  frame {m.index:5d} {m.kind}  {m.num_blocks:6d} MVs  |m| median {np.median(mag):6.2f} "
                        f"max {mag.max():6.2f} px  mean ({m.motion[:, 0].mean():+.2f}, {m.motion[:, 1].mean():+.2f})"
                    )
                else:
                    print(f"  frame {m.index:5d} {m.kind}  {0:6d} MVs")
        skipped = list(r.skipped)
    st = motion_stats(motions)
    st["video"] = args.video
    st["skipped"] = skipped
    print(f"  {st['frames']} frames, I-frames at {short_list(st['i_frames'])}, {st['p_frames']} P-frames")
    print(
        f"  MVs per P-frame: mean {st['mvs_per_p_frame_mean']:.1f} (min {st['mvs_per_p_frame_min']}, "
        f"max {st['mvs_per_p_frame_max']})"
    )
    print(
        f"  |motion| px: median {st['motion_px_median']:.2f}, p90 {st['motion_px_p90']:.2f}, max "
        f"{st['motion_px_max']:.2f}; zero {100 * st['zero_motion_fraction']:.0f}%, "
        f"sub-pel {100 * st['subpel_fraction']:.0f}%"
    )
    print("  block sizes: " + ", ".join(f"{k} {v}" for k, v in st["block_sizes"].items()))
    if skipped:
        print(f"  skipped frames: {short_list(skipped)}", file=sys.stderr)
    if args.npz:
        save_motion_npz(args.npz, motions)
        print(f"  saved {sum(m.num_blocks for m in motions)} vectors to {args.npz}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(st, f, indent=2)
    return 0
