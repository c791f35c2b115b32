"""The photometric refinement's cost per P-frame (codgs_warp/photo.py, kernels/photo.py), stage by stage.

A synthetic scene (panoptic-like by default: 31 cameras, 27 train at 640x360, 200k Gaussians) gives the keyframe, its
rendered train pictures (the decoded I-frame's stand-in) and the pictures of frame 1 (the ground truth moved one frame);
the refiner then refines the keyframe pose against frame 1 (the worst case: the codec fit missed everything). Timed with
device synchronisation around each part: ``upload`` (pictures to the device), ``prepare`` (blur, gradient, noise),
``depth`` (the occlusion tests' depth renders: the codec-updated and the tentatively refined model, per level),
``refine`` (normal equations and solves), ``guard`` (costs, choice, move); ``total`` is one call of
``PhotometricRefiner.refine``. Medians over ``--runs`` after ``--warmup`` calls; the result is checked first (the
refinement raises the train views' luminance PSNR over the keyframe pose's).

Floors (the stage moves, per iteration, the samples' 48 bytes and 2 bilinear reads of 16 bytes, and atomically adds 29
float64 terms per sample into its voxel): printed beside the times as bytes at ``--bandwidth-gbs``.

    python benchmarks/photo.py --device cuda:0 --json benchmarks/results/photo_<card>.json
    python benchmarks/photo.py --device cpu --quick           # the tiny scene, a smoke run
    python benchmarks/photo.py --scene tiny --stream 16 --presets 'medium,medium:{"photo_enter":"moved"}'

A preset with the tracker on (``track_iterations`` > 0, e.g. medium-track) gets the tracker's row instead
(:func:`_track_row`): its time per P-frame and the counts its device cost follows (voxels and samples entered, the
samples read over every cost pass and their bytes).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _depth_probe_class():
    """``codgs_warp.photo.DepthProbe``, or None in a checkout before the occlusion test's probe (its counts, for a
    before / after)."""
    try:
        from codgs_warp.photo import DepthProbe
    except ImportError:
        return None
    return DepthProbe


def _timed(fn, device):
    import warp as wp

    wp.synchronize_device(device)
    t0 = time.perf_counter()
    out = fn()
    wp.synchronize_device(device)
    return out, (time.perf_counter() - t0) * 1e3


def run(scene_name: str, device: str, runs: int, warmup: int, presets, codec: str = "keyframe") -> dict:
    import warp as wp

    from codgs_warp.config import UpdateConfig, scene_length_scale
    from codgs_warp.photo import PhotometricRefiner
    from codgs_warp.rendering import Rasterizer
    from codgs_warp.results import run_info
    from codgs_warp.synth import make_scene

    sc = make_scene(scene_name, seed=0)
    rig = sc.train_rig
    g0 = sc.keyframe(device)
    g1 = sc.gaussians_at(1, device)
    start = g0.copy()  # the codec fit the stage starts from: the keyframe pose (it missed everything), or half way
    if codec == "half":  # every moving Gaussian half way to frame 1, the static ones exactly at the keyframe
        m0, m1 = g0.means_numpy(), g1.means_numpy()
        start.means.assign(wp.array(m0 + 0.5 * (m1 - m0), dtype=wp.vec3, device=device))
    rast = Rasterizer(device)
    C, H, W = len(rig), rig.height, rig.width

    def pictures(g):
        buf = rast.render(g, rig, mode="rgb")
        rgb = buf.rgb.numpy().reshape(C, H, W, 3)
        return [np.clip(np.round(rgb[c] * 255.0), 0, 255).astype(np.uint8) for c in range(C)]

    key_pics, pics = pictures(g0), pictures(g1)
    buf = rast.render(g0, rig, mode="depth+id")
    maps = (wp.clone(buf.depth), wp.clone(buf.alpha), wp.clone(buf.gaussian_id))
    means = g0.means_numpy().astype(np.float64)
    L = scene_length_scale(means)
    depth_rast = Rasterizer(device)
    rows = []
    for name in presets:
        cfg = (
            UpdateConfig.preset(name)
            if ":" not in name
            else UpdateConfig.preset(name.split(":")[0], **json.loads(name.split(":", 1)[1]))
        )
        if cfg.track.iterations > 0:
            row = _track_row(name, cfg, rig, g0, g1, key_pics, pics, maps, L, depth_rast, device, runs, warmup, codec)
            rows.append(row)
            continue
        if cfg.photo.iterations == 0:
            cfg = cfg.with_(photo_iterations=3)
        ph = PhotometricRefiner(cfg, rig, wp.get_device(device))
        ph.set_keyframe(
            g0,
            key_pics,
            *maps,
            reference=np.median(means, axis=0),
            scale_m=cfg.photo_scale_metres(L),
            alpha_threshold=cfg.lift.alpha_threshold,
            near=0.05 * L,
        )
        render = (lambda g: depth_rast.render(g, rig, mode="depth").depth) if cfg.photo.occlusion else None
        occlusion, DepthProbe = {"render_depth": render}, _depth_probe_class()
        if render is not None and DepthProbe is not None:  # as the stream does: the guard's depth where it reads it
            sample = lambda g, pts, cams: depth_rast.sample_depth(g, rig, pts, cams, tiles_only=True).depth  # noqa: E731
            occlusion["probe"] = DepthProbe(sample, rig.width, rig.height)
        state = start.copy()
        stats = ph.refine(state, pics, **occlusion)
        if stats.samples and not stats.psnr_chosen >= stats.psnr_static:
            raise SystemExit(
                f"photo bench: the refinement lowered the train views' PSNR ({stats.psnr_static:.2f} -> "
                f"{stats.psnr_chosen:.2f} dB)"
            )
        totals, depth_ms = [], []
        for i in range(warmup + runs):
            state = start.copy()
            _, ms = _timed(lambda ph=ph, state=state, occ=occlusion: ph.refine(state, pics, **occ), device)
            if i >= warmup:
                totals.append(ms)
        if render is not None:
            for _ in range(max(runs, 1)):
                _, ms = _timed(lambda render=render: render(g0), device)
                depth_ms.append(ms)
        # the guard alone (photo_iterations -1) runs the finest level only, with one depth render (the codec-updated
        # model's) and a cost pass of two candidates per sample; each Gauss-Newton level adds the tentative render
        its = max(0, int(cfg.photo.iterations))
        levels = int(cfg.photo.levels) if its else 1
        P = ph.num_samples
        counts = _entry_counts(ph, cfg, g0.count, (C, H, W))
        bytes_frame = counts["bytes_per_frame"]
        rows.append(
            {
                "preset": name,
                "samples": int(P),
                "voxels": int(ph.num_voxels),
                "levels": levels,
                "iterations": int(cfg.photo.iterations),
                "occlusion": bool(cfg.photo.occlusion),
                "total_ms": float(np.median(totals)),
                "total_ms_p10_p90": [float(np.percentile(totals, 10)), float(np.percentile(totals, 90))],
                "depth_render_ms": float(np.median(depth_ms)) if depth_ms else 0.0,
                "depth_renders": ((2 if its else 1) * levels)
                if render is not None and counts["samples_entered"]
                else 0,
                "enter": cfg.photo.enter,
                **counts,
                "psnr_static": stats.psnr_static,
                "psnr_chosen": stats.psnr_chosen,
                "voxels_refined": stats.voxels_refined,
            }
        )
        print(
            f"{name}: {rows[-1]['total_ms']:.2f} ms per P-frame ({P} samples, {ph.num_voxels} voxels, {levels} "
            f"level(s), "
            f"{rows[-1]['depth_renders']} depth renders of {rows[-1]['depth_render_ms']:.2f} ms); train luminance PSNR "
            f"{stats.psnr_static:.2f} -> {stats.psnr_chosen:.2f} dB; {bytes_frame / 1e6:.1f} MB moved; enter "
            f"{cfg.photo.enter}: {counts['voxels_entered']} voxels and {counts['samples_entered']} samples entered, "
            f"{counts['sample_reads']} sample reads"
        )
    info = run_info(device)
    return {
        "scene": scene_name,
        "train_cameras": C,
        "resolution": [W, H],
        "gaussians": int(g0.count),
        **{k: info[k] for k in ("device", "card", "versions", "commit")},
        "runs": runs,
        "warmup": warmup,
        "codec": codec,
        "rows": rows,
        "notes": __doc__.split("\n\n")[1],
    }


def _entry_counts(ph, cfg, N: int, shape) -> dict:
    """What the refiner ``ph``'s last frame read (``PhotometricRefiner.entered``: voxels and samples entered, summed
    over its levels) and the bytes it moved: per entered sample and pass its 48 bytes and 16 per bilinear read (2 per
    Gauss-Newton pass, 2 or 3 in the guard's cost pass), 29 float64 moments per voxel and iteration; the noise (and
    exposure) passes over every slot (``photo_enter="all"``: the sample and one read each) or over the pictures at
    the slots (``"moved"``: 16 bytes a slot, with Gauss-Newton steps the cost screen's 12 a slot per level, 60 bytes a
    Gaussian for the moved marks, 84 a gathered sample); the pictures' blur (7 bytes a pixel: RGB in, luminance out)
    and, with Gauss-Newton steps, gradients and the levels' blurs (15 bytes a pixel per level and the frame's)."""
    C, H, W = shape
    its = max(0, int(cfg.photo.iterations))
    levels = int(cfg.photo.levels) if its else 1
    voxels, samples = ph.entered
    P = ph.num_samples
    prepare_passes = 2 if cfg.photo.exposure else 1
    sample_bytes = samples * ((48 + 2 * 16) * its + 48 + (3 if its else 2) * 16) + voxels * 29 * 8 * its
    if cfg.photo.enter == "moved":
        reads = samples * (its + 1)
        screens = P * 16 * prepare_passes + (P * 12 if its else 0) * levels  # the cost screen with steps only
        prepare = screens + N * 60 * levels + samples * 84
    else:
        reads = samples * (its + 1) + P * prepare_passes
        prepare = P * (48 + 16) * prepare_passes
    return {
        "voxels_entered": int(voxels),
        "samples_entered": int(samples),
        "sample_reads": int(reads),
        "bytes_per_frame": int(sample_bytes + prepare + C * H * W * ((3 + 4 + 8) * (1 + levels) if its else 3 + 4)),
    }


def _track_row(name, cfg, rig, g0, g1, key_pics, pics, maps, L, depth_rast, device, runs, warmup, codec_fit) -> dict:
    """The tracker's row (``track_iterations`` > 0): one P-frame tracked from a codec stand-in that moved every
    Gaussian half way to frame 1 (static ones stay exactly: the tracker holds them at no cost; ``codec_fit`` "still":
    none moved, so every voxel is held), timed as one call of
    ``PhotoTracker.track``, with the counts its device cost follows (samples and voxels entered, samples read over
    every cost pass, bytes)."""
    import warp as wp

    from codgs_warp.track import PhotoTracker

    DepthProbe = _depth_probe_class()

    m0, m1 = g0.means_numpy(), g1.means_numpy()
    codec = g0.copy()
    if codec_fit != "still":  # "still": the codec moved nothing (every voxel is held, none can enter)
        codec.means.assign(wp.array(m0 + 0.5 * (m1 - m0), dtype=wp.vec3, device=device))
    tr = PhotoTracker(cfg, rig, wp.get_device(device))

    def start() -> None:  # the tracker's GOP from the keyframe, its state at the identity: the next call is frame 1
        tr.set_keyframe(
            g0,
            key_pics,
            *maps,
            reference=np.median(m0.astype(np.float64), axis=0),
            scale_m=cfg.track.scale * L,
            alpha_threshold=cfg.lift.alpha_threshold,
            near=0.05 * L,
        )

    start()
    render = (lambda g: depth_rast.render(g, rig, mode="depth").depth) if cfg.track.occlusion else None
    occlusion = {"render_depth": render}
    if render is not None and DepthProbe is not None:  # as the stream does: the depth at the pixels the test reads
        sample = lambda g, pts, cams: depth_rast.sample_depth(g, rig, pts, cams, tiles_only=True).depth  # noqa: E731
        occlusion = {"render_depth": DepthProbe(sample, rig.width, rig.height)}
    totals, stats = [], None
    for i in range(warmup + runs):
        start()  # every call is frame 1
        state = codec.copy()
        stats, ms = _timed(lambda state=state: tr.track(state, pics, **occlusion), device)
        if i >= warmup:
            totals.append(ms)
    counts = _track_counts(tr, codec, pics, occlusion, start)
    row = {
        "preset": name,
        "samples": int(tr.num_samples),
        "voxels": int(tr.num_voxels),
        "levels": int(cfg.track.levels),
        "iterations": int(cfg.track.iterations),
        "occlusion": bool(cfg.track.occlusion),
        "total_ms": float(np.median(totals)),
        "total_ms_p10_p90": [float(np.percentile(totals, 10)), float(np.percentile(totals, 90))],
        "depth_renders": 1 if callable(occlusion["render_depth"]) else 0,
        "depth_probes": 1 if occlusion["render_depth"] is not None and not callable(occlusion["render_depth"]) else 0,
        "psnr_static": stats.psnr_static,
        "psnr_chosen": stats.psnr_chosen,
        "voxels_refined": stats.voxels_refined,
        **{k: getattr(stats, k) for k in ("voxels_held", "voxels_entered", "samples_entered", "sample_passes")},
        "bytes_per_frame": int(stats.bytes_read),
        "counts": counts,
    }
    print(
        f"{name} (tracker): {row['total_ms']:.2f} ms per P-frame; {stats.voxels_entered} of {tr.num_voxels} voxels "
        f"entered ({stats.voxels_held} held), {stats.samples_entered} of {tr.num_samples} samples, "
        f"{stats.sample_passes} sample reads, {stats.bytes_read / 1e6:.2f} MB; train luminance PSNR "
        f"{stats.psnr_static:.2f} -> {stats.psnr_chosen:.2f} dB"
    )
    return row


TRACK_CHAIN_RULES = {
    # samples one thread of the kernel evaluates in sequence (pose evaluations of a sample count one each):
    # "stats": a thread per voxel looping over its segment once per cost pass it counts in stats[:, 7] (the tracker
    # before its per-chunk sums; the kernels of that name since read their voxel's sums and loop over no sample);
    # "attr": a thread per tracked voxel, two costs per sample; an int: a fixed count; ("chunk", k): a thread per
    # chunk of at most TRACK_CHUNK contiguous samples, k pose evaluations each
    "track_start": "stats",
    "track_solve": "stats",
    "track_guard": "stats",
    "track_attribute": "attr",
    "track_visibility": 1,
    "track_noise_histogram": 1,
    "track_chunk_costs": ("chunk", 3),
    "track_chunk_systems": ("chunk", 1),
    "track_chunk_attribute": ("chunk", 2),
    "track_chunk_visibility": ("chunk", 1),
    "track_chunk_depth_points": ("chunk", 1),
    "track_chunk_visibility_at": ("chunk", 1),
}
"""Kernels of kernels/track.py that loop over samples and how long one thread's loop is (the others: none)."""


def _track_step() -> str:
    """The tracker's step (a function of codgs_warp/track.py, or the depth render inside it) that made a call: the
    innermost frame of the stack in codgs_warp/track.py, ``render`` where a rasterizer frame lies inside it."""
    f = inspect.currentframe().f_back.f_back
    rendering = False
    while f is not None:
        mod = f.f_globals.get("__name__", "")
        if mod == "codgs_warp.rendering" or mod.startswith("codgs_warp.kernels.raster"):
            rendering = True
        if mod == "codgs_warp.track":
            return "render" if rendering else f.f_code.co_name
        f = f.f_back
    return "?"


def _track_counts(tr, codec, pics, occlusion, start) -> dict:
    """What the device sees of one tracked P-frame (frame 1 again): the ``wp.launch`` calls of ``PhotoTracker.track``
    by kernel, and per launch the longest serial chain of samples of one thread (:data:`TRACK_CHAIN_RULES`)."""
    import warp as wp

    from codgs_warp.kernels import track as k_track

    start()
    state = codec.copy()
    launches, chains = {}, []
    real = wp.launch
    seg = np.diff(tr.samples.start.numpy()).astype(np.int64)
    chunk = int(getattr(k_track, "TRACK_CHUNK", 0))

    threads, steps = {}, []

    def counted(kernel, *args, **kwargs):
        name = kernel.key
        launches[name] = launches.get(name, 0) + 1
        dim = kwargs.get("dim", args[0] if args else 1)
        n = int(np.prod(dim if isinstance(dim, (tuple, list)) else [dim]))
        threads[name] = threads.get(name, 0) + n
        steps.append((_track_step(), name, n))
        rule = TRACK_CHAIN_RULES.get(name) if kernel.module.name.startswith(k_track.__name__) else None
        if rule == "stats" and "samples" not in [a.label for a in kernel.adj.args]:
            rule = None  # a per-voxel kernel that reads its voxel's sums (the tracker since its per-chunk passes)
        before = tr.voxels.stats.numpy()[: len(seg), 7].copy() if rule == "stats" else None
        out = real(kernel, *args, **kwargs)
        if rule == "stats":
            passes = tr.voxels.stats.numpy()[: len(seg), 7] - before
            chains.append((name, int((passes * seg).max(initial=0))))
        elif rule == "attr":
            chains.append((name, int(2 * seg[tr.voxels.choice.numpy()[: len(seg)] == 2].max(initial=0))))
        elif isinstance(rule, tuple):
            chains.append((name, rule[1] * min(chunk, int(seg.max(initial=0)))))
        elif rule is not None:
            chains.append((name, int(rule)))
        return out

    reads, calls, real_tiled = [], [], wp.launch_tiled

    def tiled(kernel, *args, **kwargs):  # a block of block_dim threads per point of dim
        dim = kwargs.get("dim", args[0] if args else 1)
        n = int(np.prod(dim if isinstance(dim, (tuple, list)) else [dim])) * int(kwargs.get("block_dim", 256))
        launches[kernel.key] = launches.get(kernel.key, 0) + 1
        threads[kernel.key] = threads.get(kernel.key, 0) + n
        steps.append((_track_step(), kernel.key, n))
        return real_tiled(kernel, *args, **kwargs)

    def wrapped(owner, name, log):
        orig = getattr(owner, name)

        def call(*args, **kwargs):
            log.append((_track_step(), name))
            return orig(*args, **kwargs)

        return owner, name, orig, call

    patches = [(wp, "launch", real, counted), (wp, "launch_tiled", real_tiled, tiled)]
    patches += [wrapped(wp.array, "numpy", reads)]  # a host read of device memory: a sync on CUDA (a view on the CPU)
    patches += [wrapped(wp.utils, n, calls) for n in ("array_scan", "radix_sort_pairs", "array_sum")]
    patches += [wrapped(wp, "copy", calls), wrapped(wp.array, "zero_", calls)]
    for owner, name, _, new in patches:
        setattr(owner, name, new)
    try:
        tr.track(state, pics, **occlusion)
    finally:
        for owner, name, orig, _ in patches:
            setattr(owner, name, orig)
    mine = {k: n for k, n in launches.items() if k.startswith("track_")}
    longest, per_frame = max((c for _, c in chains), default=0), int(sum(c for _, c in chains))
    print(
        f"  {sum(launches.values())} launches per P-frame ({sum(mine.values())} of the tracker's kernels); longest "
        f"serial chain per thread: {longest} sample evaluations in one launch, {per_frame} over the frame's launches"
    )
    by_step = {}
    for step, _, n in steps:
        row = by_step.setdefault(step, {"launches": 0, "threads": 0})
        row["launches"] += 1
        row["threads"] += n
    print(f"  threads launched {sum(threads.values())}; host reads {len(reads)}; by step {by_step}")
    return {
        "launches": int(sum(launches.values())),
        "tracker_launches": int(sum(mine.values())),
        "by_kernel": launches,
        "threads_by_kernel": threads,
        "threads": int(sum(threads.values())),
        "by_step": by_step,
        "launch_list": steps,
        "host_reads": len(reads),
        "host_reads_by_step": {k: [r[0] for r in reads].count(k) for k in dict.fromkeys(r[0] for r in reads)},
        "other_calls": {f"{st}:{n}": calls.count((st, n)) for st, n in dict.fromkeys(calls)},
        "longest_chain": longest,
        "chain_per_frame": per_frame,
        "chains": chains,
        "chunk": chunk,
        "chunks": int(getattr(tr.key, "num_chunks", 0)),
        "chunks_entered": int(((seg[tr.voxels.enter.numpy()[: len(seg)] != 0] + chunk - 1) // chunk).sum())
        if chunk
        else 0,
        "max_voxel_samples": int(seg.max(initial=0)),
        "max_entered_voxel_samples": int(seg[tr.voxels.enter.numpy()[: len(seg)] != 0].max(initial=0)),
    }


def stream_counts(scene_name: str, presets, frames: int) -> dict:
    """Per P-frame, through a stream of the codec's own vectors (``--stream``: the synthetic ``scene_name`` dataset,
    ``frames`` frames, one GOP, CPU): the voxels and sample slots the photometric stage of each preset entered
    (``PhotometricRefiner.entered``) and its choices, with ``photo_enter`` as the preset says."""
    import tempfile

    import warp as wp

    from codgs_warp.codec import MultiViewReader
    from codgs_warp.config import UpdateConfig
    from codgs_warp.io import open_dataset
    from codgs_warp.motion import MotionUpdater
    from codgs_warp.synth import write_dataset

    root = os.path.join(tempfile.mkdtemp(), "scene")
    write_dataset(root, preset=scene_name, frames=frames, gop=None, seed=0, device="cpu")
    ds = open_dataset(root)
    with MultiViewReader(list(ds.train_videos), names=list(ds.train.names), with_images=True) as reader:
        motions = [f.motions for f, _ in zip(reader, range(frames))]
    rows = []
    for name in presets:
        base, _, over = name.partition(":")
        cfg = UpdateConfig.preset(base, **(json.loads(over) if over else {}))
        up = MotionUpdater(cfg, ds.train, device=wp.get_device("cpu"))
        g = ds.load_keyframe(0, device="cpu")
        up.set_keyframe(g, images=[m.image for m in motions[0]])
        ph, per_frame = up.photo_stage, []
        for t in range(1, len(motions)):
            st = up.step(g, motions[t])
            per_frame.append([*ph.entered, st.photo.voxels_keyframe, st.photo.voxels_refined])
        r = np.array(per_frame, np.float64)
        rows.append(
            {
                "preset": name,
                "voxels": int(ph.num_voxels),
                "slots": int(ph.num_samples),
                "per_frame_voxels_samples_keyframe_refined": per_frame,
                "mean_voxels_entered": float(r[:, 0].mean()),
                "mean_samples_entered": float(r[:, 1].mean()),
            }
        )
        print(
            f"{name}: {r[:, 0].mean():.1f} of {ph.num_voxels} voxels and {r[:, 1].mean():.0f} of {ph.num_samples} "
            f"slots entered per P-frame; voxels back to the keyframe {int(r[:, 2].sum())}, refined {int(r[:, 3].sum())}"
        )
    return {"scene": scene_name, "frames": frames, "rows": rows, "notes": stream_counts.__doc__}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="panoptic-like")
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--presets", default="medium-photo", help="comma list of presets (PRESET:{json overrides} allowed)")
    p.add_argument("--quick", action="store_true", help="the tiny scene, 2 runs (a smoke test)")
    p.add_argument(
        "--codec",
        default="keyframe",
        choices=("keyframe", "half", "still"),
        help="the codec fit the stage starts from: the keyframe pose, or the moving Gaussians half way to frame 1 (the "
        "tracker's rows: half way unless 'still', every Gaussian at its keyframe pose, so no voxel can enter)",
    )
    p.add_argument("--stream", type=int, default=0, help="frames of a stream of the codec's vectors (CPU): the counts")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.quick:
        a.scene, a.runs, a.warmup = "tiny", 2, 1
    presets = [s for s in a.presets.split(",") if s]
    out = (
        stream_counts(a.scene, presets, a.stream)
        if a.stream
        else run(a.scene, a.device, a.runs, a.warmup, presets, a.codec)
    )
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
