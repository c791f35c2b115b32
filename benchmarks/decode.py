"""Benchmark: multi-view H.264 decode with motion-vector export (codgs_warp.codec.MultiViewReader).

Generates its own low-delay streams (one per camera: a static natural-image-like background with textured
patches moving by sub-pixel amounts, so that a capture-like fraction of the blocks move), checks them, then
measures per multi-view frame the wall-clock decode time for each backend and thread count, the number of
MVs per camera per frame, and (with --consumer-ms) how much of the decode the read-ahead hides behind a
caller that works for that long on each frame.

    python benchmarks/decode.py --cams 27 --width 640 --height 360 --frames 30 --threads 1,4,8,16 \\
        --backend thread,process --json benchmarks/results/decode.json
    python benchmarks/decode.py --quick          # a small run that checks the script itself
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time

import numpy as np


def scene_frames(cam: int, width: int, height: int, frames: int, seed: int = 0) -> np.ndarray:
    """uint8 [frames, height, width, 3]: static background + two textured patches moving sub-pixel per frame.

    Patch k of camera c moves by velocity v_k(c) pixels per frame (about 0.5-2.5 px), like people in a
    capture at 30 fps.
    """
    from codgs_warp.codec.synthetic import colorize, make_texture, shifted_view

    rng = np.random.default_rng(seed * 1000 + cam)
    bg = colorize(make_texture(height, width, seed=seed * 1000 + cam), seed=cam)
    bg8 = (bg * 255 + 0.5).astype(np.uint8)
    patches = []
    for k in range(2):
        ph, pw = int(height * rng.uniform(0.25, 0.4)), int(width * rng.uniform(0.15, 0.25))
        margin = 80
        tex = colorize(make_texture(ph + 2 * margin, pw + 2 * margin, seed=seed * 1000 + cam * 7 + k + 1), seed=k + 5)
        speed = rng.uniform(0.5, 2.5)
        angle = rng.uniform(0, 2 * np.pi)
        v = np.array([np.cos(angle), np.sin(angle)]) * speed
        x0 = rng.uniform(0.1, 0.9 - pw / width) * width
        y0 = rng.uniform(0.1, 0.9 - ph / height) * height
        patches.append((tex, (ph, pw), v, np.array([x0, y0])))
    out = np.empty((frames, height, width, 3), np.uint8)
    for t in range(frames):
        img = bg8.copy()
        for tex, (ph, pw), v, p0 in patches:
            pos = p0 + v * t
            ix, iy = int(np.floor(pos[0])), int(np.floor(pos[1]))
            fx, fy = pos[0] - ix, pos[1] - iy
            # the patch's content and outline move together: sub-pixel part by resampling, integer by placement
            view = shifted_view(tex, (fx, fy), (ph, pw))
            x1, y1 = max(ix, 0), max(iy, 0)
            x2, y2 = min(ix + pw, width), min(iy + ph, height)
            if x2 > x1 and y2 > y1:
                img[y1:y2, x1:x2] = view[y1 - iy : y2 - iy, x1 - ix : x2 - ix]
        out[t] = img
    return out


def make_streams(folder, cams, width, height, frames, gop, crf, preset, x264_params):
    from codgs_warp.codec import encode_video

    paths, sizes = [], []
    for c in range(cams):
        p = os.path.join(folder, f"cam{c:02d}.mp4")
        s = encode_video(scene_frames(c, width, height, frames), p, gop=gop, crf=crf, preset=preset,
                         x264_params=x264_params)
        paths.append(p)
        sizes.append(s.bytes)
    return paths, sizes


def check_streams(paths, frames, gop):
    """Check before timing: I/P pattern, frame count, MVs on every P-frame, multi-view == single readers."""
    from codgs_warp.codec import MultiViewReader, read_motion

    expected = ["I" if (gop and t % gop == 0) or t == 0 else "P" for t in range(frames)]
    singles = [read_motion(p) for p in paths]
    for p, ms in zip(paths, singles):
        kinds = [m.kind for m in ms]
        if kinds != expected:
            raise SystemExit(f"check failed: {p}: frame kinds {''.join(kinds)}, expected {''.join(expected)}")
        if any(m.num_blocks == 0 for m in ms if m.kind == "P"):
            raise SystemExit(f"check failed: {p}: a P-frame without motion vectors")
    with MultiViewReader(paths, threads=2) as mv:
        for f in mv:
            for c in (0, len(paths) - 1):
                if not np.array_equal(f.motions[c].src, singles[c][f.index].src):
                    raise SystemExit(f"check failed: multi-view frame {f.index} camera {c} differs from its single reader")
    p_counts = [m.num_blocks for ms in singles for m in ms if m.kind == "P"]
    all_counts = [m.num_blocks for ms in singles for m in ms]
    moving = [float(np.mean(np.any(m.motion != 0, axis=1))) for ms in singles for m in ms if m.kind == "P"]
    return {"mvs_per_camera_per_frame_mean": float(np.mean(all_counts)),
            "mvs_per_camera_per_p_frame_mean": float(np.mean(p_counts)),
            "mvs_per_camera_per_p_frame_min": int(np.min(p_counts)),
            "mvs_per_camera_per_p_frame_max": int(np.max(p_counts)),
            "moving_block_fraction_mean": float(np.mean(moving))}


def time_reader(paths, backend, threads, repeats, with_images, consumer_ms):
    from codgs_warp.codec import MultiViewReader

    per_frame, per_p, open_ms, waits, decode_ms = [], [], [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        mv = MultiViewReader(paths, backend=backend, threads=threads, prefetch=consumer_ms > 0,
                             with_images=with_images)
        open_ms.append((time.perf_counter() - t0) * 1e3)
        with mv:
            while True:
                t = time.perf_counter()
                f = mv.read()
                dt = (time.perf_counter() - t) * 1e3
                if f is None:
                    break
                if consumer_ms > 0:
                    waits.append(f.wait_ms)
                    decode_ms.append(f.decode_ms)
                    time.sleep(consumer_ms / 1e3)  # the caller's GPU work on frame t (no interpreter lock held)
                else:
                    per_frame.append(dt)
                    if f.kind == "P":
                        per_p.append(dt)

    def stats(xs):
        if not xs:
            return None
        a = np.asarray(xs)
        return {"median": float(np.median(a)), "p10": float(np.percentile(a, 10)), "p90": float(np.percentile(a, 90)),
                "mean": float(a.mean()), "min": float(a.min()), "n": int(a.size)}

    out = {"backend": backend, "threads": threads, "open_ms": stats(open_ms)}
    if consumer_ms > 0:
        out.update({"consumer_ms": consumer_ms, "wait_ms": stats(waits), "decode_ms_overlapped": stats(decode_ms)})
    else:
        out.update({"frame_ms": stats(per_frame), "p_frame_ms": stats(per_p)})
    return out


def versions():
    import av

    import codgs_warp

    v = {"python": sys.version.split()[0], "numpy": np.__version__, "av": av.__version__,
         "codgs_warp": codgs_warp.__version__, "platform": platform.platform(), "machine": platform.machine()}
    try:
        v["ffmpeg_libs"] = {k: ".".join(map(str, x)) for k, x in av.library_versions.items()}
    except Exception:
        pass
    try:
        import warp

        v["warp"] = warp.config.version
    except Exception:
        pass
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cams", type=int, default=27)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--gop", type=int, default=None, help="I-frame every GOP frames (default: first frame only)")
    ap.add_argument("--crf", type=float, default=23)
    ap.add_argument("--preset", default="veryfast")
    ap.add_argument("--x264-params", default=None, help="extra x264 options, e.g. me=umh:subme=7:merange=24")
    ap.add_argument("--threads", default="1,4,8,16", help="comma-separated thread / process counts")
    ap.add_argument("--backend", default="thread,process", help="comma-separated: thread, process")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes over all frames per setting")
    ap.add_argument("--with-images", action="store_true", help="also convert every frame to RGB")
    ap.add_argument("--consumer-ms", type=float, default=0.0,
                    help="also time prefetch against a caller that works this long per frame (0: skip)")
    ap.add_argument("--workdir", default=None, help="where to write the streams (default: a temp folder)")
    ap.add_argument("--keep", action="store_true", help="keep the generated streams")
    ap.add_argument("--json", default=None, help="write results here")
    ap.add_argument("--quick", action="store_true", help="small sizes, to check the script: 4 cams 160x96, 8 frames")
    args = ap.parse_args(argv)
    if args.quick:
        args.cams, args.width, args.height, args.frames, args.repeats = 4, 160, 96, 8, 1
        args.threads = "1,2"
        if args.consumer_ms == 0:
            args.consumer_ms = 2.0
    threads = [int(x) for x in args.threads.split(",") if x]
    backends = [b.strip() for b in args.backend.split(",") if b.strip()]

    folder = args.workdir or tempfile.mkdtemp(prefix="codgs-decode-bench-")
    os.makedirs(folder, exist_ok=True)
    try:
        t = time.perf_counter()
        paths, sizes = make_streams(folder, args.cams, args.width, args.height, args.frames, args.gop, args.crf,
                                    args.preset, args.x264_params)
        gen_s = time.perf_counter() - t
        check = check_streams(paths, args.frames, args.gop)
        print(f"{args.cams} streams {args.width}x{args.height} x {args.frames} frames in {gen_s:.1f} s, "
              f"{np.mean(sizes) / args.frames:.0f} bytes/frame/camera, "
              f"{check['mvs_per_camera_per_p_frame_mean']:.0f} MVs per camera per P-frame "
              f"({100 * check['moving_block_fraction_mean']:.0f}% moving)")
        # warm up: page cache, imports, one spawn of each backend
        for b in backends:
            time_reader(paths, b, min(2, args.cams), 1, args.with_images, 0.0)
        results = []
        for b in backends:
            for n in threads:
                r = time_reader(paths, b, n, args.repeats, args.with_images, 0.0)
                results.append(r)
                print(f"  {b:7s} {n:3d}: {r['frame_ms']['median']:7.2f} ms per multi-view frame "
                      f"(p10 {r['frame_ms']['p10']:.2f}, p90 {r['frame_ms']['p90']:.2f}; P-frames "
                      f"{r['p_frame_ms']['median']:.2f}), open {r['open_ms']['median']:.0f} ms")
                if args.consumer_ms > 0:
                    o = time_reader(paths, b, n, args.repeats, args.with_images, args.consumer_ms)
                    results.append(o)
                    print(f"          prefetch behind a {args.consumer_ms:g} ms caller: waits "
                          f"{o['wait_ms']['median']:.2f} ms (decode {o['decode_ms_overlapped']['median']:.2f} ms)")
        report = {
            "benchmark": "decode",
            "args": vars(args),
            "versions": versions(),
            "cpu_count": os.cpu_count(),
            "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "threads": threads,
            "backends": backends,
            "streams": {"generate_s": gen_s, "bytes_per_frame_per_camera": float(np.mean(sizes) / args.frames),
                        **check},
            "results": results,
        }
        if args.json:
            d = os.path.dirname(os.path.abspath(args.json))
            os.makedirs(d, exist_ok=True)
            with open(args.json, "w") as f:
                json.dump(report, f, indent=2)
            print(f"wrote {args.json}")
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
