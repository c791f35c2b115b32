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

``--lift-host`` measures instead the host side of the anchored lift's input at panoptic-like size (27 cameras
640x360, ~1,000 blocks each, 27 decoded pictures), part by part, per P-frame (:func:`lift_host_parts`): the calls
into Warp (as above), the bytes those copies move, the host bytes NumPy allocates (``tracemalloc``: the
concatenations, casts, scans and staging copies), and the median host time of each part on this machine's CPU.
Where the buffers have a host staging (``staged=True``: what a CUDA device gets), the CPU device runs the CUDA path's
copies, so their count and bytes are those of the card:

    python benchmarks/launches.py --lift-host --json benchmarks/results/lift_host_cpu.json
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
import time
import tracemalloc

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
        self.bytes: collections.Counter = collections.Counter()  # (stage, "src->dst" devices) -> bytes copied

    def _copied(self, name, dest, src, dest_offset=0, src_offset=0, count=0, stream=None):
        """A copy's event, its bytes added to :attr:`bytes` (``count`` elements, else the destination's size)."""
        stage = _caller_stage()
        n = int(count) if count else int(getattr(dest, "size", 0))
        dtype = getattr(dest, "dtype", None)
        size = wp.types.type_size_in_bytes(dtype) if dtype is not None else 0
        where = f"{getattr(src, 'device', 'numpy')}->{getattr(dest, 'device', '?')}"
        self.bytes[(stage, where)] += n * size
        return ("copy", stage, name)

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
        self._patch(wp, "copy", "copy", lambda *a, **k: self._copied("copy", *a, **k))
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
        self._patch(arr, "assign", "copy", lambda dst, src: self._copied("assign", dst, src))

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


def panoptic_lift_inputs(cameras: int = 27, width: int = 640, height: int = 360, blocks: int = 1000, seed: int = 0):
    """A P-frame's decoder output at panoptic-like size: one ``FrameMotion`` per camera with ~``blocks`` blocks
    (float32 dst / src, int32 16x16 sizes, views of one buffer per camera as the process backend hands them) and a
    uint8 [H, W, 3] picture."""
    from codgs_warp.codec.motion_vectors import FrameMotion

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(cameras):
        m = int(rng.integers(int(0.9 * blocks), int(1.1 * blocks) + 1))
        slot = np.empty(3 * 8 * m, np.uint8)
        dst, src, size = (slot[8 * m * k : 8 * m * (k + 1)].view(dt).reshape(m, 2) for k, dt in enumerate("ffi"))
        dst[:] = rng.random((m, 2), dtype=np.float32) * (width, height)
        src[:] = dst + rng.normal(0, 2, (m, 2)).astype(np.float32)
        size[:] = 16
        image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        out.append(FrameMotion(1, "P", dst, src, size, image))
    return out


def _part(fn, counter: Counter, runs: int) -> dict:
    """One host part: its Warp calls and copied bytes (one run), the bytes NumPy allocates in it and its median
    time over ``runs`` runs (after one warm-up), ms."""
    fn()
    counter.bytes.clear()
    counter.take()
    counter.enabled = True
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        counter.enabled = False
    events = counter.take()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return {
        "ms_median": float(np.median(times)),
        "ms_p10_p90": [float(np.percentile(times, 10)), float(np.percentile(times, 90))],
        "ms_min": float(np.min(times)),
        "warp_calls": dict(collections.Counter(e[1] for e in events)),
        "warp_calls_by_stage": {k: dict(v) for k, v in summarize(events)["by_stage"].items()},
        "copied_bytes": {f"{st} | {where}": b for (st, where), b in sorted(counter.bytes.items())},
        "host_bytes_allocated_peak": int(peak),
    }


def _upload_blocks(strategy, motions):
    """The host side of ``begin_frame`` without its device memsets: the blocks to their buffers and the frame sizes
    to the counters, through whichever API the library has (``BlockBuffers.write``; before it, ``motion_columns``
    concatenated the cameras' arrays and ``BlockBuffers.upload`` copied them column by column)."""
    cfg, C = strategy.config, len(strategy.cameras)
    if hasattr(strategy.blocks, "write"):
        B, total = strategy.blocks.write(motions, C, cfg.samples_per_axis)
    else:
        import codgs_warp.update_strategies as strategies  # the library before BlockBuffers.write

        columns, total = strategies.motion_columns(motions, C, cfg.samples_per_axis)
        B = columns[0].shape[0]
        strategy.ensure_capacity(B, total)
        strategy.blocks.upload(columns)
    strategy.counters.upload(B, total, float(max(cfg.samples_per_axis**2, 1)))


def lift_host_parts(preset: str, runs: int, counter: Counter) -> dict:
    """The host side of the anchored lift's input at panoptic-like size (:func:`panoptic_lift_inputs`), per part of a
    P-frame on the CPU device, each alone:

    - ``blocks``: the blocks to their buffers and the frame sizes to the counters (:func:`_upload_blocks`);
    - ``pictures``: the front's upload of the 27 pictures (``PictureBuffers.upload``) through a host staging as on
      CUDA (one copy per picture into it, one copy to the device, the camera mask; on the CPU device that copy is a
      second pass over the bytes, where CUDA queues an asynchronous DMA), and ``pictures_staging_numpy`` the copies
      into the staging alone, in NumPy;
    - ``luminance``: the vector refinement's ``DecodedLuminance.load`` (its calls; its time is the kernel's on the
      CPU device, device work, not host work);
    - ``decode_handover``: what ``MultiViewReader(copy=True)`` adds per frame with 16 process workers (each worker's
      slot, vectors and pictures, copied into a new array; ``copy=False`` hands views over).

    The blocks take the CUDA path's staging where the library has the option (``staged``); before it the CPU device
    wrote the device arrays directly, and the CUDA path's copies (5 columns + 2 frame sizes) were not run here."""
    # deferred, as count_stream's: the library loads after wp.init, and the scene is the motion benchmark's
    import codgs_warp.update_state as us
    from codgs_warp.config import UpdateConfig
    from codgs_warp.motion import MotionUpdater

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from motion import make_rig, make_scene

    cfg = UpdateConfig.preset(preset)
    rig = make_rig(27, 640, 360)
    motions = panoptic_lift_inputs()
    staged = "staged" in inspect.signature(us.BlockBuffers.__init__).parameters
    patched = []
    if staged:  # the CUDA path's host staging on the CPU device
        for cls in (us.BlockBuffers, us.StepCounters):
            init = cls.__init__
            patched.append((cls, init))
            cls.__init__ = lambda self, *a, _init=init, **k: _init(self, *a, **{**k, "staged": True})
    try:
        up = MotionUpdater(cfg, rig, device="cpu")
    finally:
        for cls, init in patched:
            cls.__init__ = init
    g, _ = make_scene(2000, device="cpu")
    up.set_keyframe(g)
    strategy = up.strategy
    parts = {"blocks": _part(lambda: _upload_blocks(strategy, motions), counter, runs)}
    if up.pictures is not None:
        pictures = up.pictures
        pictures.img_host = wp.zeros(pictures.img.shape, dtype=wp.uint8, device="cpu")
        images = [m.image for m in motions]
        parts["pictures"] = _part(lambda: pictures.upload(images, "lift_host"), counter, runs)
        lum = getattr(strategy, "pictures", None)
        if lum is not None:
            parts["luminance"] = _part(lambda: lum.load(pictures), counter, 3)
        staging = pictures.img_host.numpy()

        def into_staging():
            for c, im in enumerate(images):
                staging[c] = im

        parts["pictures_staging_numpy"] = _part(into_staging, counter, runs)
        per_worker = -(-sum(m.num_blocks * 24 + m.image.nbytes for m in motions) // 16)
        slots = [np.full(per_worker, w, np.uint8) for w in range(16)]  # one block per worker, as the decoders'

        def handover():
            for slot in slots:
                data = np.empty(per_worker, np.uint8)
                data[:] = slot

        parts["decode_handover"] = _part(handover, counter, runs)
    return {
        "preset": preset,
        "cameras": len(motions),
        "blocks": sum(m.num_blocks for m in motions),
        "picture_bytes": sum(m.image.nbytes for m in motions),
        "blocks_staged": staged,
        "parts": parts,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--presets", default="light,medium,heavy")
    ap.add_argument("--frames", type=int, default=5, help="frames streamed per preset (1 I-frame, then P-frames)")
    ap.add_argument("--dataset", default=None, help="a dataset folder (default: a tiny synthetic one in a temp folder)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--lift-host", action="store_true", help="the anchored lift's host side at panoptic-like size")
    ap.add_argument("--runs", type=int, default=50, help="timed runs per part (--lift-host)")
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if args.lift_host:
        return lift_host_main(args)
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


def lift_host_main(args) -> int:
    """``--lift-host``: :func:`lift_host_parts` for light and medium (``--presets`` when given), printed and written."""
    presets = [p for p in args.presets.split(",") if p] if args.presets != "light,medium,heavy" else ["light", "medium"]
    counter = Counter()
    counter.install()
    try:
        results = [lift_host_parts(p, args.runs, counter) for p in presets]
    finally:
        counter.uninstall()
    doc = {
        "benchmark": "lift_host",
        "command": " ".join(sys.argv),
        "device": "cpu",
        "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared)",
        "load_average_1_5_15min": list(os.getloadavg()),
        "versions": {"python": platform.python_version(), "warp": wp.config.version, "numpy": np.__version__},
        "results": results,
    }
    for r in results:
        print(f"\n{r['preset']}: {r['cameras']} cameras, {r['blocks']} blocks, blocks staged: {r['blocks_staged']}")
        for name, part in r["parts"].items():
            print(
                f"  {name:22s} {part['ms_median']:7.3f} ms (min {part['ms_min']:.3f})  calls {part['warp_calls']}  "
                f"copied "
                f"{sum(part['copied_bytes'].values()):,} B  host alloc {part['host_bytes_allocated_peak']:,} B"
            )
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
