"""Long-run stability of the codec update: one long GOP streamed through :class:`codgs_warp.stream.StreamController`.

    python tests/robustness/longrun.py --preset tiny --frames 1000 --device cpu --json longrun-tiny.json
    python tests/robustness/longrun.py --preset panoptic-like --frames 300 --device cuda:0 --json longrun-panoptic.json

The synthetic scene ``--preset`` is written once with a single I-frame (``gop=None``: one GOP of ``--frames``
frames) into ``--workdir`` (default: a temporary folder, removed afterwards), or ``--dataset`` is streamed as it
is. Every ``--every`` frames (and at the last) the codec Gaussians are read back and checked:

* ``quat_norm_dev``: max |‖q‖ - 1| over the Gaussians (must stay below 1e-5);
* ``nonfinite``: Gaussians with a NaN/Inf mean or quaternion (must be 0);
* ``static_mm``: mean distance (mm) of the static Gaussians (ground-truth label "static") from where they are in
  the ground truth, i.e. their accumulated drift; ``static_drift_mm_per_100`` is the least-squares slope of it
  per 100 frames; ``motion_error_mm``: mean distance over all Gaussians from the ground truth;
* with ``--determinism-frames N`` (``--check``: 30 unless given, at most ``--frames``): the first N frames streamed
  once more from the keyframe by a second controller, and the Gaussians it ends with compared bit for bit with the
  main run's at frame N - 1 (``summary.determinism``: ``bit_identical``, ``differing_gaussians``,
  ``max_abs_means_m``, ``max_abs_quats``);
* ``rss_mb``: resident set size of the process; ``warp_mb``: bytes held by live owning Warp arrays (all devices;
  a leak of device buffers shows here), and on CUDA ``device_used_mb`` (total - free memory of the device).
  ``rss_growth_mb_per_100`` / ``warp_growth_mb_per_100`` are slopes over the second half of the run (after the
  buffers have settled).

With ``--check``, exits 1 when a limit is broken (quaternions, NaN/Inf, a Warp allocation that grows, two streams of
the same frames that end in Gaussians differing in any bit), one ``longrun: ...`` line each on stderr. The JSON holds
the series, the summary, the versions and the device.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import warnings

import numpy as np

QUAT_TOL = 1e-5


def rss_mb() -> float:
    """Current resident set size of this process, MiB (Linux /proc; else the peak from getrusage)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def warp_live_mb() -> float:
    """MiB held by live Warp arrays that own their memory (any device)."""
    import warp as wp

    total = 0
    for o in gc.get_objects():
        try:
            if isinstance(o, wp.array) and getattr(o, "deleter", None) is not None:
                total += int(o.capacity or 0)
        except Exception:  # noqa: BLE001 - a half-built object: skip it
            pass
    return total / 2**20


def device_used_mb(device) -> float | None:
    try:
        if device.is_cuda:
            return (device.total_memory - device.free_memory) / 2**20
    except Exception:  # noqa: BLE001
        pass
    return None


def slope_per_100(x, y) -> float | None:
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.size < 2 or np.ptp(x) == 0:
        return None
    return float(np.polyfit(x, y, 1)[0] * 100.0)


def run(args) -> dict:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from codgs_warp._warp import get_device
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    device = get_device(args.device)
    tmp = None
    t_synth = 0.0
    if args.dataset:
        path = args.dataset
    else:
        from codgs_warp.synth import write_dataset

        base = args.workdir or tempfile.mkdtemp(prefix="codgs-longrun-")
        tmp = None if args.workdir else base
        path = os.path.join(base, f"{args.preset}-f{args.frames}-s{args.seed}")
        if not os.path.isfile(os.path.join(path, "dataset.json")):
            t0 = time.perf_counter()
            write_dataset(
                path,
                preset=args.preset,
                frames=args.frames,
                gop=None,
                seed=args.seed,
                device=device,
                progress=not args.quiet,
                overwrite=True,
            )
            t_synth = time.perf_counter() - t0
    try:
        ds = open_dataset(path)
        frames = min(args.frames, ds.num_frames)
        kinds = ds.ground_truth_kinds() if ds.has_ground_truth else {}
        static = kinds.get("static")
        ctl = StreamController(ds, args.config, device=device, baselines=(), evaluate=False, keep_renders=False)
        series = {
            k: []
            for k in (
                "frame",
                "quat_norm_dev",
                "nonfinite",
                "static_mm",
                "motion_error_mm",
                "rss_mb",
                "warp_mb",
                "device_used_mb",
            )
        }
        skipped, kinds_seen, step_ms = [], [], []
        caught = []
        n_det = min(args.determinism_frames, frames)
        first = None  # (means, quats) of the main run at frame n_det - 1, float32 as streamed
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            for fr in ctl.stream(frames):
                kinds_seen.append(fr.kind)
                mf = fr.methods["codec"]
                if mf.skipped:
                    skipped.append(fr.index)
                if fr.kind == "P":
                    step_ms.append(sum(mf.ms.get(s, 0.0) for s in ("depth", "lift", "voxels", "kabsch", "update")))
                if n_det and fr.index == n_det - 1:
                    first = (ctl.gaussians.means_numpy().copy(), ctl.gaussians.quats_numpy().copy())
                last = fr.index == frames - 1
                if fr.index % args.every and not last:
                    continue
                g = ctl.gaussians
                means, quats = g.means_numpy().astype(np.float64), g.quats_numpy().astype(np.float64)
                bad = ~(np.isfinite(means).all(1) & np.isfinite(quats).all(1))
                dev = np.abs(np.linalg.norm(quats[~bad], axis=1) - 1.0)
                series["frame"].append(fr.index)
                series["quat_norm_dev"].append(float(dev.max()) if dev.size else 0.0)
                series["nonfinite"].append(int(bad.sum()))
                if ds.has_ground_truth:
                    gt, _ = ds.ground_truth(fr.index)
                    d = np.linalg.norm(means - gt, axis=1) * 1e3
                    d = np.where(bad, np.nan, d)
                    series["motion_error_mm"].append(float(np.nanmean(d)))
                    series["static_mm"].append(
                        float(np.nanmean(d[static])) if static is not None and static.any() else None
                    )
                else:
                    series["motion_error_mm"].append(None)
                    series["static_mm"].append(None)
                gc.collect()
                series["rss_mb"].append(rss_mb())
                series["warp_mb"].append(warp_live_mb())
                series["device_used_mb"].append(device_used_mb(device))
            caught = [str(x.message).splitlines()[0] for x in w]
        wall = time.perf_counter() - t0
        determinism = None
        if n_det and first is not None:
            c2 = StreamController(ds, args.config, device=device, baselines=(), evaluate=False, keep_renders=False)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for _fr in c2.stream(n_det):
                    pass
            determinism = compare_gaussians(first, (c2.gaussians.means_numpy(), c2.gaussians.quats_numpy()))
            determinism["frames"] = n_det
    finally:
        if tmp is not None and not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)

    f = np.asarray(series["frame"])
    half = f >= f.max() / 2 if f.size else f
    st = [v for v in series["static_mm"] if v is not None]
    summary = {
        "frames_streamed": len(kinds_seen),
        "p_frames": int(sum(k == "P" for k in kinds_seen)),
        "i_frames": int(sum(k == "I" for k in kinds_seen)),
        "skipped_frames": skipped,
        "max_quat_norm_dev": max(series["quat_norm_dev"]) if series["quat_norm_dev"] else None,
        "nonfinite_max": max(series["nonfinite"]) if series["nonfinite"] else None,
        "static_mm_final": st[-1] if st else None,
        "static_mm_max": max(st) if st else None,
        "static_drift_mm_per_100": slope_per_100(f[: len(st)], st) if st else None,
        "motion_error_mm_final": series["motion_error_mm"][-1] if series["motion_error_mm"] else None,
        "rss_mb_first": series["rss_mb"][0] if series["rss_mb"] else None,
        "rss_mb_last": series["rss_mb"][-1] if series["rss_mb"] else None,
        "rss_growth_mb_per_100": slope_per_100(f[half], np.asarray(series["rss_mb"])[half]) if f.size else None,
        "warp_mb_first": series["warp_mb"][0] if series["warp_mb"] else None,
        "warp_mb_last": series["warp_mb"][-1] if series["warp_mb"] else None,
        "warp_growth_mb_per_100": slope_per_100(f[half], np.asarray(series["warp_mb"])[half]) if f.size else None,
        "step_ms_median": float(np.median(step_ms)) if step_ms else None,
        "wall_s": wall,
        "synth_s": t_synth,
        "determinism": determinism,
        "warnings": len(caught),
        "first_warnings": caught[:5],
    }
    import warp as wp

    import codgs_warp

    return {
        "preset": args.preset,
        "config": args.config,
        "frames": frames,
        "every": args.every,
        "seed": args.seed,
        "device": str(device),
        "device_name": getattr(device, "name", str(device)),
        "versions": {
            "python": platform.python_version(),
            "warp": wp.config.version,
            "numpy": np.__version__,
            "codgs_warp": getattr(codgs_warp, "__version__", None),
        },
        "summary": summary,
        "series": series,
    }


def compare_gaussians(a: tuple, b: tuple) -> dict:
    """Bit-for-bit comparison of two (means [N,3], quats [N,4]) float32 states: ``bit_identical``, the Gaussians that
    differ in any bit of either (``differing_gaussians``; a NaN equals a NaN of the same bits), the largest
    differences."""
    (ma, qa), (mb, qb) = a, b
    if ma.shape != mb.shape or qa.shape != qb.shape:
        return {"bit_identical": False, "differing_gaussians": None, "max_abs_means_m": None, "max_abs_quats": None}
    bits = lambda x: np.ascontiguousarray(x).view(np.uint8).reshape(x.shape[0], -1)  # noqa: E731
    differ = np.any(bits(ma) != bits(mb), axis=1) | np.any(bits(qa) != bits(qb), axis=1)
    dm = np.abs(ma.astype(np.float64) - mb)
    dq = np.abs(qa.astype(np.float64) - qb)
    return {
        "bit_identical": not bool(differ.any()),
        "differing_gaussians": int(differ.sum()),
        "max_abs_means_m": float(np.nanmax(dm, initial=0.0)),
        "max_abs_quats": float(np.nanmax(dq, initial=0.0)),
    }


def check(result: dict) -> list[str]:
    """The broken limits of a run (empty when it is stable)."""
    s = result["summary"]
    out = []
    det = s.get("determinism")
    if det is not None and not det["bit_identical"]:
        out.append(
            f"not deterministic: the first {det['frames']} frames streamed twice end in different Gaussians "
            f"({det['differing_gaussians']} differ; max |mean a - b| {det['max_abs_means_m']} m, max |quat a - b| "
            f"{det['max_abs_quats']})"
        )
    if s["max_quat_norm_dev"] is None or s["max_quat_norm_dev"] > QUAT_TOL:
        out.append(f"quaternion norm off by {s['max_quat_norm_dev']} (limit {QUAT_TOL})")
    if s["nonfinite_max"]:
        out.append(f"{s['nonfinite_max']} Gaussians with NaN/Inf")
    if s["frames_streamed"] != result["frames"]:
        out.append(f"streamed {s['frames_streamed']} of {result['frames']} frames")
    g = s["warp_growth_mb_per_100"]
    if g is not None and g > 1.0:
        out.append(f"Warp allocations grow by {g:.2f} MiB per 100 frames")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", default="tiny", help="synthetic scene preset (tiny, panoptic-like, n3dv-like)")
    p.add_argument("--frames", type=int, default=1000, help="frames of the single GOP")
    p.add_argument("--device", default=None, help="Warp device (cpu, cuda:0; default: CUDA when present)")
    p.add_argument("--config", default="light", help="update preset (light, medium, heavy)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=10, help="check the Gaussians every N frames")
    p.add_argument("--dataset", default=None, help="stream this dataset instead of synthesizing one")
    p.add_argument("--workdir", default=None, help="write (and keep) the synthetic dataset here")
    p.add_argument("--keep", action="store_true", help="keep the temporary dataset")
    p.add_argument(
        "--determinism-frames",
        type=int,
        default=None,
        help="stream the first N frames once more and compare the Gaussians bit for bit (default: 30 with --check, "
        "else 0)",
    )
    p.add_argument("--json", default=None, help="write the result here")
    p.add_argument("--check", action="store_true", help="exit 1 when a stability limit is broken")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.frames < 2 or args.every < 1:
        p.error("--frames must be >= 2 and --every >= 1")
    if args.determinism_frames is None:
        args.determinism_frames = 30 if args.check else 0
    if args.determinism_frames < 0:
        p.error("--determinism-frames must be >= 0")
    result = run(args)
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(result, f, indent=1)
        os.replace(tmp, args.json)
    s = result["summary"]
    print(
        f"{result['preset']} {result['frames']} frames on {result['device']}: max |q|-1 {s['max_quat_norm_dev']:.2e}, "
        f"NaN/Inf {s['nonfinite_max']}, static drift {s['static_mm_final']} mm at the end "
        f"({s['static_drift_mm_per_100']} mm/100 frames), RSS {s['rss_mb_first']:.0f} -> {s['rss_mb_last']:.0f} MiB, "
        f"Warp {s['warp_mb_first']:.1f} -> {s['warp_mb_last']:.1f} MiB, step {s['step_ms_median']} ms, wall "
        f"{s['wall_s']:.0f} s"
    )
    det = s["determinism"]
    if det is not None:
        print(
            f"determinism: the first {det['frames']} frames streamed twice: "
            + ("bit-identical" if det["bit_identical"] else f"{det['differing_gaussians']} Gaussians differ")
        )
    problems = check(result)
    for m in problems:
        print(f"longrun: {m}", file=sys.stderr)
    return 1 if (args.check and problems) else 0


if __name__ == "__main__":
    sys.exit(main())
