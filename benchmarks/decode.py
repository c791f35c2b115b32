"""Benchmark: multi-view H.264 decode with motion-vector export (codgs_warp.codec.MultiViewReader).

Generates its own low-delay streams (one per camera: a static natural-image-like background with textured
patches moving by sub-pixel amounts, so that a capture-like fraction of the blocks move), checks them, then
measures per multi-view frame the wall-clock decode time for each backend, worker count and decoder skip
setting, the number of MVs per camera per frame, and (with --consumer-ms) how much of the decode the read-ahead
hides behind a caller that works for that long on each frame.

Settings (one row each in the JSON's ``results`` and the closing table):

- ``backend``: ``thread`` (one decoder per camera on a thread pool) or ``process`` (spawned workers; the
  vectors come back through shared memory, as read-only views with ``copy=False`` -- what the stream uses --
  or copied out with ``copy=True``);
- ``threads``: worker threads / processes;
- ``skip_loop_filter``: the decoders skip H.264 deblocking (the default when no pictures are wanted). Before
  timing, every camera's vectors are decoded with and without it and must be identical (``streams.skip_check``);
  FFmpeg's other skip options (``skip_idct``, ``flags=+gray``, ``skip_frame``) were tried: the H.264 decoder
  ignores the first two, and ``skip_frame`` drops P-frames (and their vectors) at any level that skips anything in
  a low-delay stream.

    python benchmarks/decode.py --cams 27 --width 640 --height 360 --frames 30 --threads 1,4,8,16 \\
        --backend thread,process --skip both --consumer-ms 10 --json benchmarks/results/decode.json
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
        s = encode_video(
            scene_frames(c, width, height, frames), p, gop=gop, crf=crf, preset=preset, x264_params=x264_params
        )
        paths.append(p)
        sizes.append(s.bytes)
    return paths, sizes


def _read_all(path, skip_loop_filter):
    from codgs_warp.codec import MotionVectorReader

    with MotionVectorReader(path, skip_loop_filter=skip_loop_filter) as r:
        return list(r)


def check_skip(paths):
    """Every camera's vectors with and without the deblocking skip: identical, or the script stops."""
    blocks = 0
    for p in paths:
        a, b = _read_all(p, False), _read_all(p, True)
        if len(a) != len(b):
            raise SystemExit(f"check failed: {p}: {len(a)} frames without skip_loop_filter, {len(b)} with it")
        for x, y in zip(a, b):
            if x.kind != y.kind or not (
                np.array_equal(x.src, y.src) and np.array_equal(x.dst, y.dst) and np.array_equal(x.size, y.size)
            ):
                raise SystemExit(f"check failed: {p}: frame {x.index}: skip_loop_filter changes the motion vectors")
            blocks += x.num_blocks
    return {"cameras": len(paths), "blocks_compared": int(blocks), "identical": True}


def time_single(paths, rounds):
    """One decoder on this thread, camera after camera: ms per camera-frame with and without the deblocking skip,
    the settings taking turns round by round (the decoder's own cost, free of pools and transport)."""
    per = {False: [], True: []}
    for _ in range(rounds):
        for skip in (False, True):
            t0 = time.perf_counter()
            n = sum(len(_read_all(p, skip)) for p in paths)
            per[skip].append((time.perf_counter() - t0) * 1e3 / n)
    out = {}
    for skip, xs in per.items():
        a = np.asarray(xs)
        out["skip_on" if skip else "skip_off"] = {
            "median": float(np.median(a)),
            "min": float(a.min()),
            "rounds": int(a.size),
        }
    out["saving_median"] = 1.0 - out["skip_on"]["median"] / out["skip_off"]["median"]
    out["saving_min"] = 1.0 - out["skip_on"]["min"] / out["skip_off"]["min"]
    return out


def check_streams(paths, frames, gop, backends=("thread",)):
    """Check before timing: I/P pattern, frame count, MVs on every P-frame, multi-view (each backend; the
    process backend with zero-copy views) == single readers."""
    from codgs_warp.codec import MultiViewReader, read_motion

    expected = ["I" if (gop and t % gop == 0) or t == 0 else "P" for t in range(frames)]
    singles = [read_motion(p) for p in paths]
    for p, ms in zip(paths, singles):
        kinds = [m.kind for m in ms]
        if kinds != expected:
            raise SystemExit(f"check failed: {p}: frame kinds {''.join(kinds)}, expected {''.join(expected)}")
        if any(m.num_blocks == 0 for m in ms if m.kind == "P"):
            raise SystemExit(f"check failed: {p}: a P-frame without motion vectors")
    for b in backends:
        with MultiViewReader(paths, threads=2, backend=b, copy=False) as mv:
            n = 0
            for f in mv:
                n += 1
                for c in range(len(paths)):
                    m, ref = f.motions[c], singles[c][f.index]
                    if not (
                        np.array_equal(m.src, ref.src)
                        and np.array_equal(m.dst, ref.dst)
                        and np.array_equal(m.size, ref.size)
                    ):
                        raise SystemExit(
                            f"check failed: {b} multi-view frame {f.index} camera {c} differs from its single reader"
                        )
            if n != frames:
                raise SystemExit(f"check failed: {b} multi-view reader gave {n} frames, expected {frames}")
    p_counts = [m.num_blocks for ms in singles for m in ms if m.kind == "P"]
    all_counts = [m.num_blocks for ms in singles for m in ms]
    moving = [float(np.mean(np.any(m.motion != 0, axis=1))) for ms in singles for m in ms if m.kind == "P"]
    return {
        "mvs_per_camera_per_frame_mean": float(np.mean(all_counts)),
        "mvs_per_camera_per_p_frame_mean": float(np.mean(p_counts)),
        "mvs_per_camera_per_p_frame_min": int(np.min(p_counts)),
        "mvs_per_camera_per_p_frame_max": int(np.max(p_counts)),
        "moving_block_fraction_mean": float(np.mean(moving)),
    }


def time_reader(
    paths, backend, threads, repeats, with_images, consumer_ms, skip_loop_filter=None, copy=False, acc=None
):
    """Time ``repeats`` passes over all frames of one setting; returns its JSON row. ``acc`` (a dict from an earlier
    call of the same setting) collects the samples across calls, so that settings can take turns pass by pass (on a
    shared, noisy machine every setting then sees the same conditions)."""
    from codgs_warp.codec import MultiViewReader

    acc = {} if acc is None else acc
    for k in ("per_frame", "per_p", "open_ms", "waits", "decode_ms", "cpu"):
        acc.setdefault(k, [])
    for _ in range(repeats):
        t0 = time.perf_counter()
        mv = MultiViewReader(
            paths,
            backend=backend,
            threads=threads,
            prefetch=consumer_ms > 0,
            with_images=with_images,
            skip_loop_filter=skip_loop_filter,
            copy=copy,
        )
        acc["open_ms"].append((time.perf_counter() - t0) * 1e3)
        acc["skip"] = mv.skip_loop_filter
        with mv:
            c0, n = time.process_time(), 0
            while True:
                t = time.perf_counter()
                f = mv.read()
                dt = (time.perf_counter() - t) * 1e3
                if f is None:
                    break
                n += 1
                if consumer_ms > 0:
                    acc["waits"].append(f.wait_ms)
                    acc["decode_ms"].append(f.decode_ms)
                    time.sleep(consumer_ms / 1e3)  # the caller's GPU work on frame t (no interpreter lock held)
                else:
                    acc["per_frame"].append(dt)
                    if f.kind == "P":
                        acc["per_p"].append(dt)
            if consumer_ms == 0 and n:
                acc["cpu"].append((time.process_time() - c0) * 1e3 / n)

    def stats(xs):
        if not xs:
            return None
        a = np.asarray(xs)
        return {
            "median": float(np.median(a)),
            "p10": float(np.percentile(a, 10)),
            "p90": float(np.percentile(a, 90)),
            "mean": float(a.mean()),
            "min": float(a.min()),
            "n": int(a.size),
        }

    out = {
        "backend": backend,
        "threads": threads,
        "skip_loop_filter": acc["skip"],
        "copy": bool(copy) if backend == "process" else None,
        "open_ms": stats(acc["open_ms"]),
    }
    if consumer_ms > 0:
        out.update(
            {
                "consumer_ms": consumer_ms,
                "wait_ms": stats(acc["waits"]),
                "decode_ms_overlapped": stats(acc["decode_ms"]),
            }
        )
    else:
        # CPU time of this (the caller's) process per frame: all of the decode with threads, only the transport
        # with processes -- the interpreter time that decode takes from a caller launching GPU work
        out.update(
            {"frame_ms": stats(acc["per_frame"]), "p_frame_ms": stats(acc["per_p"]), "caller_cpu_ms": stats(acc["cpu"])}
        )
    return out


def summarize(results):
    """One row per (backend, workers, skip, copy): decode ms per multi-view frame (median), P-frames, and the
    prefetch wait behind the consumer when measured; plus the skip's saving per backend and worker count."""
    rows = {}
    for r in results:
        key = (r["backend"], r["threads"], r["skip_loop_filter"], r["copy"])
        row = rows.setdefault(
            key,
            {
                "backend": r["backend"],
                "workers": r["threads"],
                "skip_loop_filter": r["skip_loop_filter"],
                "copy": r["copy"],
            },
        )
        if "frame_ms" in r:
            row["frame_ms"] = r["frame_ms"]["median"]
            row["p_frame_ms"] = r["p_frame_ms"]["median"] if r["p_frame_ms"] else None
            row["caller_cpu_ms"] = r["caller_cpu_ms"]["median"] if r.get("caller_cpu_ms") else None
        if "wait_ms" in r and r["wait_ms"]:
            row["prefetch_wait_ms"] = r["wait_ms"]["median"]
            row["consumer_ms"] = r["consumer_ms"]
    out = list(rows.values())
    for row in out:
        if row["skip_loop_filter"]:
            off = rows.get((row["backend"], row["workers"], False, row["copy"]))
            if off and off.get("frame_ms") and row.get("frame_ms"):
                row["skip_saving"] = 1.0 - row["frame_ms"] / off["frame_ms"]
    return out


def print_table(summary, args):
    print(
        f"\ndecode of {args.cams} cameras {args.width}x{args.height}, ms per multi-view frame (median), on "
        f"{os.cpu_count()} CPUs (saving: of the skip; wait: behind a {args.consumer_ms:g} ms caller with prefetch; "
        "caller CPU: ms of this process's CPU per frame):"
    )
    print(
        f"{'backend':8s} {'workers':>7s} {'skip':>5s} {'copy':>5s} {'frame':>8s} {'P-frame':>8s} {'saving':>7s} "
        f"{'wait':>7s} {'caller CPU':>10s}"
    )
    for r in summary:
        sv = f"{100 * r['skip_saving']:6.1f}%" if "skip_saving" in r else ""
        wt = f"{r['prefetch_wait_ms']:7.2f}" if "prefetch_wait_ms" in r else ""
        cp = "" if r["copy"] is None else str(r["copy"]).lower()
        fm = f"{r['frame_ms']:8.2f}" if r.get("frame_ms") is not None else ""
        pm = f"{r['p_frame_ms']:8.2f}" if r.get("p_frame_ms") is not None else ""
        cc = f"{r['caller_cpu_ms']:10.2f}" if r.get("caller_cpu_ms") is not None else ""
        print(
            f"{r['backend']:8s} {r['workers']:7d} {'on' if r['skip_loop_filter'] else 'off':>5s} {cp:>5s} {fm} {pm} "
            f"{sv:>7s} {wt:>7s} {cc}"
        )


def versions():
    import av

    import codgs_warp

    v = {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "av": av.__version__,
        "codgs_warp": codgs_warp.__version__,
        "platform": platform.platform(),
        "machine": platform.machine(),
    }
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
    ap.add_argument(
        "--skip",
        default="both",
        choices=["both", "on", "off"],
        help="decoder deblocking skip (skip_loop_filter): time with it, without it, or both (default)",
    )
    ap.add_argument(
        "--copy",
        default="false",
        choices=["false", "true", "both"],
        help="process backend: zero-copy views of the shared memory (false, as the stream), copies, or both",
    )
    ap.add_argument(
        "--repeats", type=int, default=3, help="timed passes over all frames per setting (settings take turns)"
    )
    ap.add_argument("--with-images", action="store_true", help="also convert every frame to RGB")
    ap.add_argument(
        "--consumer-ms",
        type=float,
        default=0.0,
        help="also time prefetch against a caller that works this long per frame (0: skip)",
    )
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
        paths, sizes = make_streams(
            folder, args.cams, args.width, args.height, args.frames, args.gop, args.crf, args.preset, args.x264_params
        )
        gen_s = time.perf_counter() - t
        check = check_streams(paths, args.frames, args.gop, backends)
        check["skip_check"] = check_skip(paths)
        print(
            f"{args.cams} streams {args.width}x{args.height} x {args.frames} frames in {gen_s:.1f} s, "
            f"{np.mean(sizes) / args.frames:.0f} bytes/frame/camera, {check['mvs_per_camera_per_p_frame_mean']:.0f} "
            f"MVs per camera per P-frame ({100 * check['moving_block_fraction_mean']:.0f}% moving)"
        )
        single = time_single(paths, max(3, 2 * args.repeats))
        print(
            f"  one decoder, ms per camera-frame (median over {single['skip_on']['rounds']} rounds): "
            f"skip off {single['skip_off']['median']:.3f}, on {single['skip_on']['median']:.3f} "
            f"(saves {100 * single['saving_median']:.1f}%; by the fastest rounds {100 * single['saving_min']:.1f}%)"
        )
        # warm up: page cache, imports, one spawn of each backend
        for b in backends:
            time_reader(paths, b, min(2, args.cams), 1, args.with_images, 0.0)
        skips = {"both": [False, True], "on": [True], "off": [False]}[args.skip]
        copies = {"both": [False, True], "true": [True], "false": [False]}[args.copy]
        settings = [
            (b, n, skip, copy, cm)
            for b in backends
            for n in threads
            for skip in skips
            for copy in (copies if b == "process" else [False])
            for cm in ([0.0, args.consumer_ms] if args.consumer_ms > 0 else [0.0])
        ]
        accs = {st: {} for st in settings}
        rows = {}
        for _rep in range(args.repeats):  # settings take turns, one pass each per round
            for st in settings:
                b, n, skip, copy, cm = st
                rows[st] = time_reader(paths, b, n, 1, args.with_images, cm, skip, copy, acc=accs[st])
        results = [rows[st] for st in settings]
        for st in settings:
            b, n, skip, copy, cm = st
            r = rows[st]
            tag = f"{b:7s} {n:3d} skip={'on ' if skip else 'off'}" + (
                f" copy={copy!s:5s}" if b == "process" else " " * 11
            )
            if cm == 0:
                print(
                    f"  {tag}: {r['frame_ms']['median']:7.2f} ms per multi-view frame "
                    f"(p10 {r['frame_ms']['p10']:.2f}, p90 {r['frame_ms']['p90']:.2f}; P-frames "
                    f"{r['p_frame_ms']['median']:.2f}), open {r['open_ms']['median']:.0f} ms"
                )
            else:
                print(
                    f"  {'':{len(tag)}s}  prefetch behind a {cm:g} ms caller: waits "
                    f"{r['wait_ms']['median']:.2f} ms (decode {r['decode_ms_overlapped']['median']:.2f} ms)"
                )
        summary = summarize(results)
        report = {
            "benchmark": "decode",
            "args": vars(args),
            "versions": versions(),
            "cpu_count": os.cpu_count(),
            "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "threads": threads,
            "backends": backends,
            "streams": {
                "generate_s": gen_s,
                "bytes_per_frame_per_camera": float(np.mean(sizes) / args.frames),
                **check,
            },
            "results": results,
            "summary": summary,
            "single_decoder": single,
        }
        if args.json:
            d = os.path.dirname(os.path.abspath(args.json))
            os.makedirs(d, exist_ok=True)
            with open(args.json, "w") as f:
                json.dump(report, f, indent=2)
            print(f"wrote {args.json}")
        print_table(summary, args)
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
