"""Count what one frame of the stream asks of the device from Python, stage by stage.

Every call from Python into Warp costs host time whatever the device does (about 15 us per kernel launch on the GPU
machine, DESIGN.md), and a host read of device memory forbids capturing the frame into a CUDA graph. This script
wraps Warp's entry points, plays a small synthetic dataset through :class:`codgs_warp.StreamController` on the
given device, and counts per frame:

- ``launch``: ``wp.launch`` / ``wp.launch_tiled`` (one kernel each), by kernel;
- ``library``: ``wp.utils`` calls (``array_scan``, ``radix_sort_pairs``, ``runlength_encode``, ``array_sum``): one
  Python call each, several CUDA kernels inside (CUB's passes);
- ``copy``: ``wp.copy`` and ``array.assign`` (device <-> device or host <-> device);
- ``memset``: ``array.zero_`` / ``array.fill_``;
- ``alloc``: ``wp.zeros`` / ``wp.empty`` / ``wp.full`` / ``wp.clone`` / ``*_like`` and ``wp.array`` built from data
  (an allocation inside a frame also forbids graph replay);
- ``host_read``: ``array.numpy()`` of an array on a CUDA device (a device->host copy that waits for the GPU; on
  the CPU device ``numpy()`` is a view and is not counted);
- ``sync``: ``wp.synchronize*``.

Calls are attributed to a phase (the stream's update step, the depth render inside it, the test-view render, the
rest of the stream's frame) and to a stage: the kernel's module (``kernels/raster`` -> render, ``lift``,
``voxel_hash`` -> voxels, ``kabsch`` -> fit, ``update`` -> select/apply, ``anchor``) or, for the other calls, the
library function that made them. Only the outermost call is counted (a ``wp.copy`` that launches a kernel counts
once, as a copy). The counts depend on the code path, not on the scene size: the tiny scene gives the same counts
as the panoptic-like one with the same preset (the rig's cameras are rendered in one batch).

    python benchmarks/launches.py --device cpu --json benchmarks/results/launches_cpu.json
    python benchmarks/launches.py --device cuda:0 --json out/launches.json     # host reads are seen on CUDA only
"""

from __future__ import annotations

import argparse
import collections
import inspect
import json
import os
import platform
import sys
import tempfile
import threading

import numpy as np
import warp as wp

LAUNCH_US = 15.0
"""Host cost of one call from Python on the GPU machine, microseconds (DESIGN.md's measurement for wp.launch)."""

_STAGE_OF_MODULE = {
    "raster": "render",
    "sh": "render",
    "lift": "lift",
    "voxel_hash": "voxels",
    "kabsch": "fit",
    "update": "select/apply",
    "anchor": "anchor",
}


class Counter:
    """Wraps Warp's entry points (public names and the modules that define them) and counts the outermost calls."""

    def __init__(self):
        self.events: list[tuple] = []  # (phase, category, stage, name)
        self.phase: list[str] = []
        self.nesting = threading.local()  # per thread: calls inside a counted call
        self._undo: list = []
        self.enabled = False

    # -- wrapping
    def _patch(self, owner, name, category, describe=None):
        orig = getattr(owner, name)
        targets = [(owner, name)]
        mod = sys.modules.get(getattr(orig, "__module__", "") or "")
        if mod is not None and getattr(mod, name, None) is orig and mod is not owner:
            targets.append((mod, name))
        counter = self

        def wrapper(*args, **kwargs):
            d = getattr(counter.nesting, "n", 0)
            if counter.enabled and d == 0:
                ev = describe(*args, **kwargs) if describe else (category, _caller_stage(), name)
                if ev is not None:
                    counter.events.append((" > ".join(counter.phase) or "stream", *ev))
            counter.nesting.n = d + 1
            try:
                return orig(*args, **kwargs)
            finally:
                counter.nesting.n = d

        wrapper.__wrapped__ = orig
        for o, n in targets:
            self._undo.append((o, n, getattr(o, n)))
            setattr(o, n, wrapper)

    def _phase(self, owner, name, label):
        orig = getattr(owner, name)
        counter = self

        def wrapper(*args, **kwargs):
            counter.phase.append(label)
            try:
                return orig(*args, **kwargs)
            finally:
                counter.phase.pop()

        self._undo.append((owner, name, orig))
        setattr(owner, name, wrapper)

    def install(self):
        from codgs_warp.motion import MotionUpdater
        from codgs_warp.rendering import Rasterizer
        from codgs_warp.stream import StreamController

        def launch_event(kernel, *a, **k):
            mod = getattr(getattr(kernel, "module", None), "name", "") or ""
            short = mod.rsplit(".", 1)[-1]
            return ("launch", _STAGE_OF_MODULE.get(short, short or "?"), getattr(kernel, "key", str(kernel)))

        for n in ("launch", "launch_tiled"):
            self._patch(wp, n, "launch", launch_event)
        self._patch(wp, "copy", "copy")
        for n in ("zeros", "empty", "full", "clone", "zeros_like", "empty_like", "full_like"):
            self._patch(wp, n, "alloc")
        for n in ("synchronize", "synchronize_device", "synchronize_stream"):
            if hasattr(wp, n):
                self._patch(wp, n, "sync")
        for n in ("array_scan", "radix_sort_pairs", "runlength_encode", "array_sum", "segmented_sort_pairs"):
            if hasattr(wp.utils, n):
                self._patch(wp.utils, n, "library", lambda *a, _n=n, **k: ("library", _caller_stage(), _n))
        arr = wp.array
        self._patch(arr, "zero_", "memset")
        self._patch(arr, "fill_", "memset")
        self._patch(arr, "assign", "copy")

        def numpy_event(self_arr, *a, **k):
            dev = getattr(self_arr, "device", None)
            if dev is None or not dev.is_cuda:
                return None  # a view on the CPU device
            return ("host_read", _caller_stage(), "numpy")

        self._patch(arr, "numpy", "host_read", numpy_event)
        orig_init = arr.__init__
        counter = self

        def init(self_arr, data=None, *a, **k):
            d = getattr(counter.nesting, "n", 0)
            if counter.enabled and d == 0 and data is not None:
                counter.events.append(
                    (" > ".join(counter.phase) or "stream", "alloc", _caller_stage(), "wp.array(data)")
                )
            counter.nesting.n = d + 1
            try:
                return orig_init(self_arr, data, *a, **k)
            finally:
                counter.nesting.n = d

        self._undo.append((arr, "__init__", orig_init))
        arr.__init__ = init
        self._phase(StreamController, "update_method", "update step")
        self._phase(StreamController, "_render", "test views")
        self._phase(MotionUpdater, "step", "updater")
        self._phase(Rasterizer, "render", "render")
        if hasattr(Rasterizer, "sample_depth"):
            self._phase(Rasterizer, "sample_depth", "sample_depth")

    def uninstall(self):
        for o, n, orig in reversed(self._undo):
            setattr(o, n, orig)
        self._undo = []

    def take(self):
        ev, self.events = self.events, []
        return ev


def _caller_stage() -> str:
    """The innermost function of codgs_warp (not of Warp, not this script) on the stack: 'module.function'."""
    f = inspect.currentframe().f_back.f_back
    while f is not None:
        mod = f.f_globals.get("__name__", "")
        if mod.startswith("codgs_warp"):
            return f"{mod.rsplit('.', 1)[-1]}.{f.f_code.co_name}"
        f = f.f_back
    return "?"


def summarize(events) -> dict:
    """Counts of one frame: by category, by phase and category, by phase/stage/category, and the kernels."""
    by_cat = collections.Counter(e[1] for e in events)
    by_phase = collections.defaultdict(collections.Counter)
    by_stage = collections.defaultdict(collections.Counter)
    kernels = collections.Counter()
    for phase, cat, stage, name in events:
        by_phase[phase][cat] += 1
        by_stage[f"{phase} | {stage}"][cat] += 1
        if cat == "launch":
            kernels[f"{stage}:{name}"] += 1
    calls = sum(by_cat[c] for c in ("launch", "library", "copy", "memset", "alloc", "sync", "host_read"))
    return {
        "total_calls": calls,
        "by_category": dict(by_cat),
        "by_phase": {k: dict(v) for k, v in by_phase.items()},
        "by_stage": {k: dict(v) for k, v in sorted(by_stage.items())},
        "kernels": dict(kernels),
        "host_cost_ms_at_15us": calls * LAUNCH_US / 1e3,
    }


def make_dataset(root: str, frames: int, device: str) -> str:
    from codgs_warp.synth import write_dataset

    if not os.path.isfile(os.path.join(root, "meta.json")) and not os.path.isdir(os.path.join(root, "videos")):
        write_dataset(root, preset="tiny", frames=frames, gop=None, seed=0, device=device, progress=False)
    return root


def count_stream(
    dataset, preset: str, device: str, frames: int, counter: Counter, decode_backend: str = "thread"
) -> dict:
    from codgs_warp.config import UpdateConfig
    from codgs_warp.stream import StreamController

    # a preset or a variant of one, PRESET:knob=value;...
    cfg = UpdateConfig.from_spec(preset)
    sc = StreamController(dataset, cfg, device=device, evaluate=False, baselines=(), decode_backend=decode_backend)
    per_frame = []
    counter.enabled = True
    try:
        counter.take()
        for fr in sc.stream(frames):
            per_frame.append((fr.index, fr.kind, counter.take()))
    finally:
        counter.enabled = False
    p = [summarize(ev) for _, k, ev in per_frame if k == "P"]
    if not p:
        raise SystemExit("no P-frame was streamed")
    totals = [s["total_calls"] for s in p]
    # the first P-frame allocates the update's buffers; the last one is the steady state of the stream
    out = {
        "preset": preset,
        "p_frames": len(p),
        "total_calls_per_p_frame": {"min": min(totals), "max": max(totals)},
        "steady_p_frame": p[-1],
        "first_p_frame": p[0],
        "i_frame": summarize(per_frame[0][2]),
    }
    cfg = sc.config
    out["config"] = {"fit": cfg.rigid.fit, "samples_per_axis": cfg.samples_per_axis}
    for k, v in list(out["config"].items()):
        if isinstance(v, tuple):
            out["config"][k] = list(v)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--presets", default="light,medium,heavy")
    ap.add_argument("--frames", type=int, default=5, help="frames streamed per preset (1 I-frame, then P-frames)")
    ap.add_argument("--dataset", default=None, help="a dataset folder (default: a tiny synthetic one in a temp folder)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    tmp = None
    if args.dataset is None:
        tmp = tempfile.mkdtemp(prefix="codgs-launches-")
        ds = make_dataset(os.path.join(tmp, "tiny"), args.frames, args.device)
    else:
        ds = args.dataset
    counter = Counter()
    counter.install()
    results = []
    try:
        for preset in [p for p in args.presets.split(",") if p]:
            r = count_stream(ds, preset, args.device, args.frames, counter)
            results.append(r)
    finally:
        counter.uninstall()
        if tmp is not None:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    dev = wp.get_device(args.device)
    doc = {
        "benchmark": "launches",
        "command": " ".join(sys.argv),
        "device": str(dev),
        "card": dev.name,
        "versions": {"python": platform.python_version(), "warp": wp.config.version, "numpy": np.__version__},
        "launch_us": LAUNCH_US,
        "results": results,
    }
    for r in results:
        s = r["steady_p_frame"]
        print(
            f"\n{r['preset']} ({r['config']}): {s['total_calls']} calls per P-frame, steady state (min/max over "
            f"{r['p_frames']} P-frames: {r['total_calls_per_p_frame']['min']}/{r['total_calls_per_p_frame']['max']}), "
            f"{s['host_cost_ms_at_15us']:.2f} ms at {LAUNCH_US:g} us each; by category {s['by_category']}"
        )
        for phase, cats in s["by_phase"].items():
            print(f"  {phase:45s} {sum(cats.values()):4d}  {cats}")
        print(
            f"  first P-frame: {r['first_p_frame']['total_calls']} calls {r['first_p_frame']['by_category']} (buffers "
            "allocated)"
        )
    print("\nby stage (steady P-frame of the last preset):")
    for k, cats in results[-1]["steady_p_frame"]["by_stage"].items():
        print(f"  {k:70s} {cats}")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
