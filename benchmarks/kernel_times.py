"""Where a P-frame's time goes on a CUDA device: each kernel's and copy's device time beside the stage's wall time.

The bench (``python -m codgs_warp.bench``) times each stage of the update with a device synchronisation at its end,
so a stage's milliseconds are its device work plus the host work that queued it. This script streams a bench scene
through :class:`codgs_warp.StreamController` with Warp's activity timing on (``wp.timing_begin`` with
``TIMING_ALL``: CUDA events around every kernel launch, memcpy, memset and graph), and reports per P-frame:

- ``device_ms``: the sum of the device activities of the frame, and per activity kind;
- ``kernels``: each kernel's device ms per P-frame and its launches per P-frame, largest first;
- ``stage_ms``: the stage wall times the stream measured for the same frames (medians over the P-frames);
- ``host_ms``: the frame's update and render stages' wall time minus the device time inside them: what the host
  spent queueing, converting and waiting (``lift`` minus its kernels is the lift's host work).

The activity timing adds its own event records (about a microsecond per launch), so totals are slightly above an
untimed run; the shares are what to read. CUDA only: on the CPU device the launches run on the host and
``benchmarks/launches.py`` counts them instead.

    python benchmarks/kernel_times.py --scene panoptic-like --presets light,medium --device cuda:0 \\
        --decode-backend process --threads 16 --json out/kernel_times.json
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import statistics
import sys
import time
import warnings

import numpy as np
import warp as wp

from codgs_warp.config import UpdateConfig
from codgs_warp.io import open_dataset
from codgs_warp.stages import P_FRAME_STAGES
from codgs_warp.stream import StreamController
from codgs_warp.synth.cache import synthetic_dataset

_KINDS = {
    "kernel": "TIMING_KERNEL",
    "memcpy": "TIMING_MEMCPY",
    "memset": "TIMING_MEMSET",
    "graph": "TIMING_GRAPH",
}


def _kind(flag: int) -> str:
    """The activity kind's name of a :class:`warp.TimingResult` filter flag."""
    for name, attr in _KINDS.items():
        if flag & getattr(wp, attr, 0):
            return name
    return "other"


def profile_preset(ds, spec: str, device, frames: int, decode: dict) -> dict:
    """Stream ``frames`` frames of ``ds`` with the preset (or variant) ``spec``, twice: a warm pass, then a pass with
    the device's activities timed per frame. Returns the per-P-frame summary (module docstring)."""
    cfg = UpdateConfig.from_spec(spec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        StreamController(ds, cfg, device=device, evaluate=False, **decode).run(min(frames, 4))
    ctl = StreamController(ds, cfg, device=device, evaluate=False, **decode)
    per_kernel_ms: dict[str, float] = collections.defaultdict(float)
    per_kernel_n: dict[str, int] = collections.defaultdict(int)
    per_kind: dict[str, float] = collections.defaultdict(float)
    frame_device, stage_ms, p = [], collections.defaultdict(list), 0
    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL, synchronize=True)
    for fr in ctl.stream(frames):
        res = wp.timing_end(synchronize=True)
        if fr.kind == "P":
            p += 1
            total = 0.0
            for r in res:
                per_kernel_ms[r.name] += r.elapsed
                per_kernel_n[r.name] += 1
                per_kind[_kind(r.filter)] += r.elapsed
                total += r.elapsed
            frame_device.append(total)
            mf = fr.methods["codec"]
            for k, v in mf.ms.items():
                stage_ms[k].append(v)
        wp.timing_begin(cuda_filter=wp.TIMING_ALL, synchronize=True)
    wp.timing_end(synchronize=True)
    if not p:
        raise SystemExit(f"kernel_times: {spec} streamed no P-frame")
    stages = {k: statistics.median(v) for k, v in stage_ms.items()}
    timed = sum(stages.get(s, 0.0) for s in P_FRAME_STAGES if s != "decode")
    kernels = sorted(per_kernel_ms, key=per_kernel_ms.get, reverse=True)
    return {
        "preset": spec,
        "p_frames": p,
        "device_ms": statistics.median(frame_device),
        "device_ms_by_kind": {k: v / p for k, v in sorted(per_kind.items())},
        "stage_ms": stages,
        "stages_wall_ms": timed,
        "host_ms": timed - statistics.median(frame_device),
        "kernels": [{"name": k, "ms": per_kernel_ms[k] / p, "calls": per_kernel_n[k] / p} for k in kernels],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="panoptic-like")
    ap.add_argument("--presets", default="light,medium", help="comma list of presets or PRESET:knob=value;... variants")
    ap.add_argument("--frames", type=int, default=8, help="frames streamed per preset (1 I-frame, then P-frames)")
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--threads", type=int, default=None, help="decoder threads (or processes)")
    ap.add_argument("--decode-backend", default="thread", choices=("thread", "process"))
    ap.add_argument("--top", type=int, default=12, help="kernels printed per preset")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    if not device.is_cuda:
        print("kernel_times: activity timing needs a CUDA device; on the CPU only the stage walls are reported")
    path = synthetic_dataset(args.scene, frames=args.frames, gop=None, seed=0, device=device, progress=False)
    ds = open_dataset(path)
    decode = {"decode_backend": args.decode_backend}
    if args.threads:
        decode["threads"] = args.threads
    t0 = time.perf_counter()
    results = []
    for spec in [s for s in args.presets.split(",") if s]:
        try:
            r = profile_preset(ds, spec, device, min(args.frames, ds.num_frames), decode)
        except Exception as e:  # one preset's failure must not lose the others' rows
            print(f"kernel_times: {spec} failed: {type(e).__name__}: {e}")
            results.append({"preset": spec, "error": f"{type(e).__name__}: {e}"})
            continue
        results.append(r)
        print(
            f"\n{spec}: device {r['device_ms']:.2f} ms per P-frame {r['device_ms_by_kind']}; stages' wall "
            f"{r['stages_wall_ms']:.2f} ms, host {r['host_ms']:.2f} ms; stages {r['stage_ms']}"
        )
        for k in r["kernels"][: args.top]:
            print(f"  {k['ms']:8.3f} ms  {k['calls']:6.1f} x  {k['name']}")
    doc = {
        "benchmark": "kernel_times",
        "command": " ".join(sys.argv),
        "scene": args.scene,
        "device": str(device),
        "card": device.name,
        "versions": {"python": platform.python_version(), "warp": wp.config.version, "numpy": np.__version__},
        "decode": decode,
        "wall_s": time.perf_counter() - t0,
        "results": results,
    }
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
