"""The scene zoo: the synthetic scenes the update's presets and defaults are chosen on (``python -m codgs_warp.bench
--zoo``).

Three scenes cannot say whether a change carries over to scenes outside them. The zoo is a set of small scenes built
by :mod:`codgs_warp.synth` that together span what the update meets: a capture dome and a forward-facing rig, 6 to 31
cameras, photographic and smooth textures, rigid slides and turns, an articulated figure and a robot arm, a waving
cloth, a part moving more than 10 px per frame, an object entering the views, a light dimming on the train cameras,
the same scene in millimetres, metres and kilometres, and GOPs of 16 and 300 frames. Every scene is a frozen
:class:`ZooScene` in :data:`ZOO`. The small tier (256x192 and 8k Gaussians at most) runs whole on a 2-core CPU in
minutes; the large tier (``--zoo-scenes large``: a dome, a forward-facing rig and a dome with one fast part, at 480x270
with 30-34k Gaussians and 10 cameras, over 1 I + 11 P) is the size users stream, about 10 minutes a (scene, seed)
job on a shared 2-core CPU (:attr:`ZooScene.cpu_s`).

Every scene runs once per seed (``--seeds 0,1``; a seed draws other textures, placements, camera perturbations and
sensor noise): one (scene, seed) job per process (:func:`_scene_job`). A last-frame figure moves by tenths of a dB
with rounding alone, so presets are compared on the GOP mean, per scene the mean over the seeds, with the seeds'
spread as the measured noise: :data:`ZOO_RULE`, :func:`zoo_rule`.

:func:`run_zoo` streams each scene (one I-frame, then P-frames; the datasets are generated once and cached like the
bench's, :mod:`codgs_warp.synth.cache`) through the static, oracle and DIS-flow baselines and each preset, with
the bench's own machinery (:class:`codgs_warp.stream.StreamController`, :func:`codgs_warp.benchmark.bench_row`), and
writes per scene and preset the gain over the static keyframe on the held-out cameras (last frame, mean, worst frame,
share of the peak kept), ΔSSIM, the moving parts' error against static's, the static content's drift, ms per stage,
and codec − flow; then the median and the worst scene per preset (:func:`zoo_summary`) and the zoo rule's verdict of
each preset against the reference (``--zoo-reference``, default medium). On the CPU device every result
is deterministic and independent of the number of cores (the encoder runs one thread; kernels and decoders give the
same numbers on any thread count).
"""

from __future__ import annotations

import math
import multiprocessing
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np

from .benchmark import bench_row, method_series
from .config import UpdateConfig
from .io import open_dataset
from .results import json_number, run_info
from .stream import StreamController
from .synth import make_scene
from .synth.cache import synthetic_dataset
from .synth.presets import Exposure, SynthPreset, get_preset

__all__ = [
    "ZooScene",
    "ZOO",
    "ZOO_METRICS",
    "run_zoo",
    "zoo_summary",
    "zoo_rule",
    "zoo_seed_values",
    "zoo_jobs",
    "ZOO_RULE",
    "zoo_compact",
    "zoo_row_config",
    "format_zoo_table",
    "part_image_motion_px",
    "DEFAULT_ZOO_JSON",
]

DEFAULT_ZOO_JSON = os.path.join("runs", "zoo_cpu_quality.json")
"""Where ``bench --zoo`` writes without ``--json``: under ``runs/``, never over the committed results in
``benchmarks/results/`` (a run meant to replace them names that file with ``--json``)."""
"""Where ``--zoo`` writes its JSON unless told otherwise (relative to the working directory: the repository root)."""


@dataclass(frozen=True)
class ZooScene:
    """One scene of the zoo: a synthetic preset and how much of it is streamed."""

    name: str
    """The scene's key in :data:`ZOO` (``--zoo-scenes``)."""
    synth: SynthPreset
    """The synthetic scene and its capture (rig, size, textures, unit, exposure, ...); its ``name`` names the cached
    dataset."""
    note: str
    """One line: what the scene is in the zoo for."""
    covers: tuple[str, ...]
    """The zoo's axes this scene covers (rig, camera count, textures, motions, units, GOP), for the coverage test."""
    frames: int = 16
    """Frames streamed: one I-frame and ``frames - 1`` P-frames (one GOP unless :attr:`gop` is set)."""
    gop: int | None = None
    """I-frame period of the encoded streams, frames; None: one I-frame at frame 0 (the whole stream is one GOP)."""
    quick_frames: int = 6
    """Frames of ``--quick`` (its own, shorter dataset: for tests)."""
    seed: int = 0
    """Scene seed."""
    fast_part: str | None = None
    """A part that must move more than 10 px per frame in some train view (checked by the tests, reported in the
    JSON)."""
    scaled_from: str | None = None
    """The zoo scene this one is a rescaled copy of (the same scene in another unit), or None."""
    tier: str = "small"
    """"small": a scene of at most 256x192 pixels and 8k Gaussians (the whole small zoo runs in minutes on 2 cores);
    "large": one at the size users stream (at least 480x270 and 30k Gaussians). ``--zoo-scenes small`` / ``large``
    selects a tier."""
    cpu_s: float | None = None
    """Measured wall seconds of one (scene, seed) job on a 2-core CPU with the light, medium and heavy presets and the
    baselines, the dataset cached (what :func:`_cost` orders the jobs by and estimates the run's time from); None:
    estimated from its pixels."""


def _dome(
    name: str, cameras: int, *, width: int = 256, height: int = 160, test=(0,), gaussians: int = 8_000, **kw
) -> SynthPreset:
    """A dome preset of the zoo: the tiny preset's field of view (focal 0.7375 x width) at another size."""
    return SynthPreset(
        name=f"zoo-{name}",
        scene="dome",
        num_cameras=cameras,
        width=width,
        height=height,
        focal=round(0.7375 * width, 1),
        test_cameras=tuple(test),
        num_gaussians=gaussians,
        **kw,
    )


def _room(
    name: str, cameras: int, *, width: int = 256, height: int = 192, test=(0,), gaussians: int = 8_000, **kw
) -> SynthPreset:
    """A forward-facing room preset of the zoo: the n3dv-like field of view (focal 0.8136 x width), 2.8 m away."""
    return SynthPreset(
        name=f"zoo-{name}",
        scene="room",
        num_cameras=cameras,
        width=width,
        height=height,
        focal=round(0.8136 * width, 1),
        test_cameras=tuple(test),
        num_gaussians=gaussians,
        camera_distance=2.8,
        **kw,
    )


def _large_dome(name: str, **kw) -> SynthPreset:
    """A dome of the large tier: 10 cameras (2 held out) at 480x270, 30k Gaussians."""
    return _dome(name, 10, width=480, height=270, test=(0, 5), gaussians=30_000, enter_frame=6, **kw)


def _large_zoo() -> list[ZooScene]:
    """The large tier: scenes at the size users stream (480x270, 30k Gaussians and more, 10 cameras), over 1 I + 11 P
    so that each streams in minutes on a 2-core CPU. ``cpu_s``: one (scene, seed) job with light, medium, heavy and
    the baselines, its dataset cached, two jobs at once on a 2-core CPU shared with other work (load about 9), the
    mean of seeds 0 and 1 (``benchmarks/results/zoo_cpu_quality_large.json``); writing a dataset takes about 190 s
    more."""
    large = {"frames": 12, "quick_frames": 4, "tier": "large"}
    return [
        ZooScene(
            "dome10-large",
            _large_dome("dome10-large"),
            "a 10-camera dome at 480x270, 30k Gaussians, 2 held out: the size a user streams",
            ("dome", "cameras:10", "photographic", "rigid", "articulated", "cloth", "entering", "gop:12", "large"),
            cpu_s=790.0,
            **large,
        ),
        ZooScene(
            "room10-large",
            _room("room10-large", 10, width=480, height=270, gaussians=34_000, enter_frame=6, arm=True),
            "a forward-facing 2x5 rig at 480x270, 34k Gaussians: turntable, bowl, person, robot arm, curtain",
            ("forward", "cameras:10", "photographic", "rigid", "articulated", "arm", "cloth", "entering", "large"),
            cpu_s=570.0,
            **large,
        ),
        ZooScene(
            "dome10-fast-large",
            _large_dome("dome10-fast-large", part_speed=(("slider", 10.0),)),
            "dome10-large with the sliding crate 10x faster: about 15 px per frame in the train views",
            ("dome", "cameras:10", "fast", "rigid", "gop:12", "large"),
            fast_part="slider",
            cpu_s=640.0,
            **large,
        ),
    ]


def _zoo() -> dict[str, ZooScene]:
    """:data:`ZOO`: the small tier (the domes, then the forward-facing rigs and the long GOP), then the large tier."""
    entries = _small_domes() + _small_rooms_and_long_gop()
    return {e.name: e for e in entries + _large_zoo()}


def _small_domes() -> list[ZooScene]:
    """The small tier's capture domes: 6 to 31 cameras, smooth and photographic textures, the same scene in mm, m and
    km, a fast part, a dimming light and a robot arm."""
    return [
        ZooScene(
            "dome6-smooth",
            _dome("dome6-smooth", 6, textures="smooth", enter_frame=6),
            "6-camera ring, smooth textures: little image gradient for the codec's search or a photometric fit",
            ("dome", "cameras:6", "smooth", "rigid", "articulated", "cloth", "entering", "gop:16"),
        ),
        ZooScene(
            "dome8",
            _dome("dome8", 8, enter_frame=6),
            "8-camera ring, photographic textures: the base of the mm / km copies",
            ("dome", "cameras:8", "photographic", "rigid", "articulated", "cloth", "entering", "units:m", "gop:16"),
        ),
        ZooScene(
            "dome8-mm",
            _dome("dome8-mm", 8, enter_frame=6, length_scale=1e-3),
            "dome8 scaled by 1e-3: the same scene in millimetres",
            ("dome", "units:mm", "gop:16"),
            scaled_from="dome8",
        ),
        ZooScene(
            "dome8-km",
            _dome("dome8-km", 8, enter_frame=6, length_scale=1e3),
            "dome8 scaled by 1e3: the same scene in kilometres",
            ("dome", "units:km", "gop:16"),
            scaled_from="dome8",
        ),
        ZooScene(
            "dome8-fast",
            _dome("dome8-fast", 8, enter_frame=6, part_speed=(("slider", 15.0),)),
            "dome8 with the sliding crate 15x faster: more than 10 px per frame in the train views",
            ("dome", "fast", "rigid", "gop:16"),
            fast_part="slider",
        ),
        ZooScene(
            "dome8-dim",
            _dome("dome8-dim", 8, enter_frame=6, exposure=Exposure(gain=0.85, bias=0.0, ramp_frames=15)),
            "dome8 with the light of the train cameras dimming by 15 % over the GOP (held-out views unchanged)",
            ("dome", "exposure", "gop:16"),
        ),
        ZooScene(
            "dome12-arm",
            _dome("dome12-arm", 12, test=(0, 6), enter_frame=6, arm=True),
            "12 cameras on a spiral (perturbed intrinsics), a two-segment robot arm beside the figure",
            ("dome", "cameras:12", "photographic", "articulated", "arm", "gop:16"),
        ),
        ZooScene(
            "dome31",
            _dome("dome31", 31, width=224, height=128, test=(0, 10, 15, 30), enter_frame=6),
            "the panoptic-like rig (31 cameras, 4 held out) at 224x128",
            ("dome", "cameras:31", "photographic", "rigid", "articulated", "cloth", "entering", "gop:16"),
        ),
    ]


def _small_rooms_and_long_gop() -> list[ZooScene]:
    """The small tier's forward-facing rigs (photographic with an arm, smooth) and the tiny preset over 300 frames."""
    return [
        ZooScene(
            "room10-arm",
            _room("room10-arm", 10, enter_frame=6, arm=True),
            "forward-facing 2x5 rig, photographic: turntable, sliding bowl, person, robot arm, curtain",
            ("forward", "cameras:10", "photographic", "rigid", "articulated", "arm", "cloth", "entering", "gop:16"),
        ),
        ZooScene(
            "room16-smooth",
            _room("room16-smooth", 16, textures="smooth", enter_frame=6),
            "forward-facing 2x8 rig, smooth textures: depth along the view barely constrained",
            ("forward", "cameras:16", "smooth", "rigid", "articulated", "cloth", "entering", "gop:16"),
        ),
        ZooScene(
            "tiny-300",
            replace(get_preset("tiny"), name="zoo-tiny-300"),
            "the tiny preset (160x96, 6 cameras) over a 300-frame GOP",
            ("dome", "cameras:6", "gop:300"),
            frames=300,
        ),
    ]


ZOO: dict[str, ZooScene] = _zoo()
"""The zoo's scenes by name (see the module docstring; ``python -m codgs_warp.bench --zoo`` runs them all, with seeds
0 and 1)."""

ZOO_METRICS = {
    # key in a row's "zoo" dict: (what it is, the worse direction)
    "delta_psnr_last": ("ΔPSNR over static at the last frame, dB", "min"),
    "delta_psnr": ("ΔPSNR over static, mean over the P-frames, dB", "min"),
    "delta_ssim": ("ΔSSIM over static, mean over the P-frames", "min"),
    "delta_ssim_last": ("ΔSSIM over static at the last frame", "min"),
    "peak_gain": ("largest per-frame ΔPSNR, dB", "min"),
    "peak_kept": ("last-frame gain / largest per-frame gain", "min"),
    "worst_gain": ("smallest per-frame ΔPSNR (below 0: worse than static at that frame), dB", "min"),
    "frames_below_static": ("P-frames with ΔPSNR < -0.05 dB", "max"),
    "moving_error_ratio_last": ("moving Gaussians' error / static keyframe's, last frame", "max"),
    "moving_error_ratio": ("moving Gaussians' error / static keyframe's, mean over the P-frames", "max"),
    "static_drift_mm": ("static Gaussians' error at the last frame, mm at the scene's 1:1 scale", "max"),
    "codec_minus_flow_last": ("ΔPSNR last of the preset − that of the flow baseline, dB", "min"),
    "codec_minus_flow": ("mean ΔPSNR of the preset − that of the flow baseline, dB", "min"),
    "codec_minus_flow_photo_last": (
        "ΔPSNR last of the preset − that of flow+photo (the flow vectors through the refinement), dB",
        "min",
    ),
    "codec_minus_flow_photo": ("mean ΔPSNR of the preset − that of flow+photo, dB", "min"),
}
"""The per-scene figures of each preset (and of the flow baseline) that :func:`zoo_summary` takes the median and the
worst of: {key: (description, "min" or "max": the direction that is worse)}."""


# ---------------------------------------------------------------------------------------------------- ground truth
def part_image_motion_px(scene, part: str, *, frames: int, cameras: Sequence[int] | None = None) -> np.ndarray:
    """[frames-1, C] median image motion (pixels) of the Gaussians of ``part`` from frame t to t+1 in each camera
    (default: the train cameras) of ``scene`` (a :class:`~codgs_warp.synth.SynthScene`), over those in front of the
    camera and inside its image at both frames; NaN where fewer than 10 % of them are."""
    cams = list(scene.train_indices if cameras is None else cameras)
    mask = scene.part_mask(part)
    rig = scene.rig
    out = np.full((frames - 1, len(cams)), np.nan)
    prev = None
    for t in range(frames):
        m = scene.state(t)[0][mask].astype(np.float64)
        uvz = []
        for c in cams:
            pc = m @ rig.viewmats[c][:3, :3].T + rig.viewmats[c][:3, 3]
            z = pc[:, 2]
            uv = pc[:, :2] / np.where(z > 0, z, 1.0)[:, None] @ rig.Ks[c][:2, :2].T + rig.Ks[c][:2, 2]
            ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < rig.width) & (uv[:, 1] >= 0) & (uv[:, 1] < rig.height)
            uvz.append((uv, ok))
        if prev is not None:
            for j, ((uv0, ok0), (uv1, ok1)) in enumerate(zip(prev, uvz)):
                ok = ok0 & ok1
                if ok.sum() >= max(1, 0.1 * ok.size):
                    out[t - 1, j] = float(np.median(np.linalg.norm(uv1[ok] - uv0[ok], axis=1)))
        prev = uvz
    return out


# ---------------------------------------------------------------------------------------------------- metrics
def _zoo_metrics(series: dict[str, Any], static: dict[str, Any], unit: float, row: dict[str, Any]) -> dict[str, Any]:
    """The zoo's figures of one method from its :func:`~codgs_warp.benchmark.method_series` against static's, and its
    bench row (for the static content's error); ``unit``: the scene's length scale."""
    gains = [a - b for a, b in zip(series["psnr_p"], static["psnr_p"])]
    ssims = [a - b for a, b in zip(series["ssim_p"], static["ssim_p"])]
    fin = [g for g in gains if math.isfinite(g)]
    out: dict[str, Any] = {"delta_psnr_per_frame": [json_number(g) for g in gains]}
    out["delta_psnr_last"] = json_number(gains[-1]) if gains else None
    out["delta_psnr"] = json_number(np.mean(fin)) if fin else None
    fs = [s for s in ssims if math.isfinite(s)]
    out["delta_ssim"] = json_number(np.mean(fs)) if fs else None
    out["delta_ssim_last"] = json_number(ssims[-1]) if ssims else None
    peak = max(fin) if fin else None
    out["peak_gain"] = json_number(peak)
    out["peak_frame"] = 1 + int(np.nanargmax(gains)) if fin else None
    out["peak_kept"] = (
        json_number(out["delta_psnr_last"] / peak)
        if fin and peak > 0.05 and out["delta_psnr_last"] is not None
        else None
    )
    out["worst_gain"] = json_number(min(fin)) if fin else None
    out["worst_frame"] = 1 + int(np.nanargmin(gains)) if fin else None
    out["frames_below_static"] = int(sum(g < -0.05 for g in fin))
    pairs = [
        (a, b)
        for a, b in zip(series["moving_err_p"], static["moving_err_p"])
        if a is not None and b is not None and b > 1e-12
    ]
    out["moving_error_ratio"] = json_number(np.mean([a / b for a, b in pairs])) if pairs else None
    last_a, last_b = (
        series["moving_err_p"][-1] if series["moving_err_p"] else None,
        static["moving_err_p"][-1] if static["moving_err_p"] else None,
    )
    out["moving_error_ratio_last"] = (
        json_number(last_a / last_b) if last_a is not None and last_b and last_b > 1e-12 else None
    )
    drift = (row.get("motion_error_kinds_mm_last") or {}).get("static")
    out["static_drift_mm"] = json_number(None if drift is None else drift / unit)
    out["static_drift_mm_raw"] = json_number(drift)
    return out


def _method_row(sc: dict[str, Any], method: str) -> dict[str, Any] | None:
    """The row of ``method`` (a preset's label, or "flow" / "flow+photo") in one scene entry of the zoo JSON."""
    flow = method in ("flow", "flow+photo")
    return next((r for r in sc["rows"] if r["label"] == method or (flow and r.get("method") == method)), None)


def zoo_seed_values(scenes: list[dict[str, Any]], method: str, key: str = "delta_psnr") -> dict[str, dict[int, float]]:
    """{scene: {seed: value}}: the figure ``key`` (of :data:`ZOO_METRICS`) of ``method`` in every (scene, seed) entry
    of a zoo JSON's ``scenes`` where it is finite; an entry without a ``seed`` (a JSON written before the zoo took
    seeds) is seed 0."""
    out: dict[str, dict[int, float]] = {}
    for sc in scenes:
        row = _method_row(sc, method)
        v = None if row is None else row.get("zoo", {}).get(key)
        if v is not None and math.isfinite(v):
            out.setdefault(sc["scene"], {})[int(sc.get("seed", 0))] = float(v)
    return out


def _spread(values) -> float:
    """Largest - smallest (0 for one value): the seed spread."""
    return float(max(values) - min(values))


def zoo_summary(scenes: list[dict[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """{method: {metric: {"median", "worst", "worst_scene", "scenes", "seeds", "seed_spread"}}} for each key of
    :data:`ZOO_METRICS` (a method: a preset's label, or "flow"): per scene the mean over its seeds, then the median and
    the worst scene of those means; ``seeds``: the most seeds a scene has; ``seed_spread``: the median and the largest
    over the scenes of the spread (largest - smallest) over a scene's seeds, and that scene (None with one seed)."""
    out: dict[str, Any] = {}
    for m in methods:
        per: dict[str, Any] = {}
        for key, (_, worse) in ZOO_METRICS.items():
            by = zoo_seed_values(scenes, m, key)
            vals = [(float(np.mean(list(v.values()))), name) for name, v in by.items()]
            if not vals:
                per[key] = {"median": None, "worst": None, "worst_scene": None, "scenes": 0, "seeds": 0}
                continue
            w = (min if worse == "min" else max)(vals, key=lambda p: p[0])
            spreads = [(_spread(v.values()), name) for name, v in by.items() if len(v) > 1]
            top = max(spreads) if spreads else None
            per[key] = {
                "median": float(np.median([v for v, _ in vals])),
                "worst": float(w[0]),
                "worst_scene": w[1],
                "scenes": len(vals),
                "seeds": max(len(v) for v in by.values()),
                "seed_spread": None
                if top is None
                else {"median": float(np.median([v for v, _ in spreads])), "worst": top[0], "worst_scene": top[1]},
            }
        out[m] = per
    return out


ZOO_RULE = """The zoo rule, on the GOP-mean gain (ΔPSNR over static, mean over the P-frames): per scene, the mean over
its seeds. The noise of a scene is measured over its seeds: by default the spread (largest - smallest) of the paired
difference candidate - reference on the same seed (the seeds' own differences, common to both presets, cancel in it);
with ``noise="seeds"`` the larger of the two presets' own spreads (which they do not: a looser tolerance). A candidate
passes against a reference where (1) its median over the scenes is not lower than the reference's by more than the
median noise, and (2) its worst scene is not lower than the reference's worst by more than the larger noise of those
two scenes. Only the scenes and seeds both presets ran count; with one seed the noise is not measured (0)."""


def zoo_rule(
    scenes: list[dict[str, Any]], candidate: str, reference: str, *, key: str = "delta_psnr", noise: str = "paired"
) -> dict[str, Any]:
    """:data:`ZOO_RULE`: whether ``candidate`` passes against ``reference`` on the zoo JSON's ``scenes`` (figure
    ``key``, default the GOP mean; ``noise``: "paired" or "seeds"). Returns {"passes" (None where no scene has both),
    "median", "worst" (each with the candidate's and reference's figure, the tolerance and whether it passes),
    "scenes", "seeds", "noise", "noise_measured" (False where no scene has two seeds of both: the tolerance is then 0),
    "per_scene" (each scene's means, their difference, the seeds, both noises and the one used)}."""
    if noise not in ("paired", "seeds"):
        raise ValueError(f"zoo_rule: noise must be 'paired' or 'seeds', got {noise!r}")
    c, r = zoo_seed_values(scenes, candidate, key), zoo_seed_values(scenes, reference, key)
    per: dict[str, Any] = {}
    for name in c:
        common = sorted(set(c[name]) & set(r.get(name, {})))
        if common:
            cv, rv = [c[name][k] for k in common], [r[name][k] for k in common]
            e = {"candidate": float(np.mean(cv)), "reference": float(np.mean(rv)), "seeds": common}
            e.update(noise_paired=_spread([a - b for a, b in zip(cv, rv)]), noise_seeds=max(_spread(cv), _spread(rv)))
            per[name] = {**e, "delta": e["candidate"] - e["reference"], "noise": e[f"noise_{noise}"]}
    out: dict[str, Any] = {"candidate": candidate, "reference": reference, "key": key, "noise": noise}
    out.update(per_scene=per, scenes=len(per), seeds=max((len(v["seeds"]) for v in per.values()), default=0))
    out["noise_measured"] = out["seeds"] > 1
    if not per:
        return {**out, "passes": None, "median": None, "worst": None}
    med = {w: float(np.median([v[w] for v in per.values()])) for w in ("candidate", "reference", "noise")}
    med["passes"] = med["candidate"] >= med["reference"] - med["noise"]
    wc = min(per, key=lambda n: per[n]["candidate"])
    wr = min(per, key=lambda n: per[n]["reference"])
    worst = {"candidate": per[wc]["candidate"], "reference": per[wr]["reference"]}
    worst.update(candidate_scene=wc, reference_scene=wr, noise=max(per[wc]["noise"], per[wr]["noise"]))
    worst["passes"] = worst["candidate"] >= worst["reference"] - worst["noise"]
    return {**out, "passes": bool(med["passes"] and worst["passes"]), "median": med, "worst": worst}


def zoo_compact(out: dict[str, Any]) -> dict[str, Any]:
    """A zoo JSON as it is written: each method's configuration once, in ``out["configs"]`` by its row label, instead
    of in every (scene, seed) row (the rows of one label hold one configuration; a row whose configuration differs
    from its label's first keeps its own). A shallow copy: ``out`` and its rows are not changed."""
    configs: dict[str, Any] = dict(out.get("configs") or {})
    scenes = []
    for sc in out.get("scenes", []):
        rows = []
        for r in sc.get("rows", []):
            cfg = r.get("config")
            if cfg is not None and configs.setdefault(r["label"], cfg) == cfg:
                r = {k: v for k, v in r.items() if k != "config"}
            rows.append(r)
        scenes.append({**sc, "rows": rows})
    return {**out, "configs": configs, "scenes": scenes}


def zoo_row_config(zoo: dict[str, Any], row: dict[str, Any]) -> dict[str, Any] | None:
    """The configuration a zoo JSON row ran (its own, else its label's in ``zoo["configs"]``; None: not recorded)."""
    return row.get("config") or (zoo.get("configs") or {}).get(row["label"])


# ---------------------------------------------------------------------------------------------------- the runner
def zoo_scene(name: str) -> ZooScene:
    """The zoo's scene ``name`` (its synthetic preset, frames, GOP and seed); ValueError naming the choices for
    another. The benchmarks that take ``zoo:NAME`` (the loss ladder, the refit bench) read their scene here."""
    if name not in ZOO:
        raise ValueError(f"zoo: unknown scene {name!r}; choose from {', '.join(ZOO)}")
    return ZOO[name]


def _selected(scenes) -> list[ZooScene]:
    """The zoo's entries named by ``scenes`` (None: all; names or a comma list, where ``small`` / ``large`` name every
    scene of that :attr:`ZooScene.tier`), in the zoo's order, each once."""
    if scenes is None:
        return list(ZOO.values())
    names = [s.strip() for s in (scenes.split(",") if isinstance(scenes, str) else scenes) if s.strip()]
    tiers = {e.tier for e in ZOO.values()}
    bad = [n for n in names if n not in ZOO and n not in tiers]
    if bad:
        choices = ", ".join([*ZOO, *sorted(tiers)])
        raise ValueError(f"zoo: unknown scene(s) {', '.join(bad)}; choose from {choices}")
    return [e for e in ZOO.values() if e.name in names or e.tier in names]


def _seeds(seeds) -> tuple[int, ...] | None:
    """``run_zoo``'s ``seeds`` (None, an int, a comma list or a sequence of ints) as distinct non-negative ints."""
    if seeds is None:
        return None
    items = seeds.split(",") if isinstance(seeds, str) else ([seeds] if isinstance(seeds, int) else list(seeds))
    try:
        out = tuple(dict.fromkeys(int(str(v).strip()) for v in items if str(v).strip()))
    except ValueError:
        raise ValueError(f"zoo: seeds must be non-negative integers, got {seeds!r}") from None
    if not out or min(out) < 0:
        raise ValueError(f"zoo: seeds must be non-negative integers, got {seeds!r}")
    return out


def zoo_jobs(scenes=None, seeds=None) -> list[tuple[ZooScene, int]]:
    """The (scene, seed) jobs of :func:`run_zoo`'s ``scenes`` and ``seeds``, scene by scene in the zoo's order."""
    seed_list = _seeds(seeds)
    return [(e, s) for e in _selected(scenes) for s in (seed_list or (e.seed,))]


def run_zoo(
    scenes=None,
    *,
    presets: Sequence[str] = ("medium",),
    device="cpu",
    quick: bool = False,
    threads: int | None = None,
    decode_backend: str = "thread",
    jobs: int = 1,
    progress: bool = True,
    on_scene=None,
    crf: float | None = None,
    seeds=None,
    reference: str | None = None,
) -> dict[str, Any]:
    """Stream every scene of the zoo (or those named in ``scenes``: names, ``small`` / ``large``, or a comma list) with
    the baselines and each preset, once per seed; returns the JSON dict (``scenes``: one entry per scene and seed with
    its rows; ``summary``: :func:`zoo_summary`; ``zoo_rule``: :func:`zoo_rule` of every other preset against
    ``reference``).

    Args:
        presets: names of :data:`codgs_warp.config.PRESETS`, or variants of them (``PRESET:knob=value;...``,
            :meth:`~codgs_warp.config.UpdateConfig.from_spec`).
        device: Warp device (default the CPU: quality does not need a GPU, and the CPU's results are deterministic).
        quick: stream :attr:`ZooScene.quick_frames` frames of each scene (a dataset of its own): for tests.
        threads, decode_backend: the decoders' (and the flow's) threads and backend (the results do not depend on them).
        jobs: scenes streamed at once, each in a process of its own (the CPU device runs a kernel on one core, so on an
            idle machine 2 jobs take about half the time). The quality does not depend on it; the ms per stage do
            (compare them between runs with the same ``jobs`` only).
        on_scene: called with the partial result after every scene (e.g. to write the JSON as it grows).
        crf: the x264 constant rate factor of every scene's videos (None: the writer's default, 20); another value
            gives datasets of their own (the cache keys them by it): how the decoded pictures' fidelity bounds a
            refinement against them.
        seeds: the scene seeds (ints or a comma list; each gives other textures, placements, camera perturbations
            and sensor noise, a dataset of its own); None: each scene's own :attr:`ZooScene.seed`. The unit of work
            is one (scene, seed) job.
        reference: the preset the others are judged against by :func:`zoo_rule` (default ``medium`` when run, else
            the first preset).
    """
    seed_list = _seeds(seeds)
    work = zoo_jobs(scenes, seed_list)
    configs, jobs, reference = _checked(presets, jobs=jobs, reference=reference, crf=crf, count=len(work))
    say = (lambda msg: sys.stderr.write(f"[zoo] {msg}\n")) if progress else (lambda msg: None)
    t_start = time.perf_counter()
    out = _zoo_header(
        presets, device=device, quick=quick, threads=threads, decode_backend=decode_backend, jobs=jobs, crf=crf
    )
    out.update(seeds=list(seed_list) if seed_list else None, reference=reference)
    say(f"{len(work)} jobs (scene, seed), about {sum(_cost(e, quick) for e, _ in work) / 60 / jobs:.0f} min")
    finished = _collector(out, configs, presets, reference, t_start, on_scene)
    decode = {"threads": threads, "decode_backend": decode_backend}
    encoder = {} if crf is None else {"crf": float(crf)}
    args = dict(presets=tuple(presets), device=device, quick=quick, decode=decode, progress=progress, encoder=encoder)
    _run_jobs(work, args, jobs=jobs, say=say, finished=finished)
    out["complete"] = True
    out["wall_s"] = time.perf_counter() - t_start
    return out


def _collector(out: dict[str, Any], configs, presets, reference: str, t_start: float, on_scene):
    """:func:`run_zoo`'s ``finished(index, scene entry)``: the entry goes into ``out["scenes"]`` in the zoo's order
    (whatever order the jobs finish in), then the summary, the zoo rule and the wall time are brought up to date and
    ``on_scene(out)`` is called."""
    done: dict[int, dict[str, Any]] = {}

    def finished(i: int, sc: dict[str, Any]) -> None:
        done[i] = sc
        out["scenes"] = [done[k] for k in sorted(done)]  # in the zoo's order, whatever order they finish in
        photo = any(c.photo.iterations > 0 for c in configs.values())
        out["summary"] = zoo_summary(out["scenes"], list(presets) + ["flow"] + (["flow+photo"] if photo else []))
        out["zoo_rule"] = {p: zoo_rule(out["scenes"], p, reference) for p in presets if p != reference}
        out["wall_s"] = time.perf_counter() - t_start
        if on_scene is not None:
            on_scene(out)

    return finished


def _checked(presets, *, jobs, reference, crf, count: int):
    """``run_zoo``'s arguments checked (ValueError naming the bad one): the presets' configs, the processes to run
    (at most ``count``, the jobs), the zoo rule's reference preset."""
    try:
        configs = {p: UpdateConfig.from_spec(p) for p in presets}
    except ValueError as e:
        raise ValueError(f"zoo: {e}") from None
    if isinstance(jobs, bool) or int(jobs) < 1:
        raise ValueError(f"zoo: jobs must be a positive integer, got {jobs!r}")
    if crf is not None and not 0 <= float(crf) <= 51:
        raise ValueError(f"zoo: crf must be within 0..51 (x264), got {crf!r}")
    return configs, min(int(jobs), count), zoo_reference(presets, reference)


def zoo_reference(presets: Sequence[str], reference: str | None = None) -> str:
    """The preset :func:`zoo_rule` judges the others against: ``reference`` (ValueError unless it is one of
    ``presets``), else ``medium`` when it runs, else the first preset."""
    if reference is not None and reference not in presets:
        raise ValueError(f"zoo: the reference {reference!r} is not among the presets {', '.join(presets)}")
    return reference or ("medium" if "medium" in presets else presets[0])


def _run_jobs(work: list[tuple[ZooScene, int]], args: dict[str, Any], *, jobs: int, say, finished) -> None:
    """Run every (scene, seed) job of ``work`` (``args``: :func:`_run_scene`'s), in this process or in ``jobs`` worker
    processes (:func:`_scene_job`, the longest first), calling ``finished(index, scene entry)`` as each ends."""
    if jobs == 1:
        for i, (entry, seed) in enumerate(work):
            say(f"[{i + 1}/{len(work)}] {entry.name} (seed {seed}): {entry.note}")
            finished(i, _run_scene(entry, **{**args, "presets": list(args["presets"])}, say=say, seed=seed))
        return
    # the longest scenes first, so that no process is left with a long one at the end
    order = sorted(range(len(work)), key=lambda i: -_cost(work[i][0], args["quick"]))
    a = args
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {
            pool.submit(
                _scene_job,
                *(work[i][0].name, a["presets"], a["device"], a["quick"], a["decode"], a["progress"], a["encoder"]),
                seed=work[i][1],
            ): i
            for i in order
        }
        for n, fut in enumerate(as_completed(futures)):
            i = futures[fut]
            finished(i, fut.result())
            say(f"[{n + 1}/{len(work)}] {work[i][0].name} (seed {work[i][1]}) done")


def _zoo_header(presets, *, device, quick: bool, threads, decode_backend: str, jobs: int, crf) -> dict[str, Any]:
    """The zoo JSON before its scenes: the run's description, its presets and the metrics' definitions."""
    info = run_info(device)
    out: dict[str, Any] = {
        "kind": "zoo",
        "presets": list(presets),
        "quick": bool(quick),
        **{k: info[k] for k in ("device", "card", "versions", "commit")},
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "decode_backend": decode_backend,
        "jobs": jobs,
        "crf": crf,
        "complete": False,
        "wall_s": None,
        "scenes": [],
        "summary": {},
        "metrics": {k: d for k, (d, _) in ZOO_METRICS.items()},
        "notes": "Per scene: one I-frame then P-frames; the baselines (static, oracle, DIS flow lifted through the "
        "light preset) in one run, each preset in a run of its own, on the CPU device. ΔPSNR / ΔSSIM: on the held-out "
        "cameras against the static keyframe; peak_kept = last-frame gain / largest per-frame gain (null where the "
        "peak is under 0.05 dB); moving_error_ratio = mean error of the moving Gaussians / that of the static "
        "keyframe; static_drift_mm: static Gaussians' error at the last frame, divided by the scene's length_scale "
        "(mm of the scene at 1:1); ms: medians over the P-frames. summary: median and worst over the scenes per "
        "preset (and for the flow baseline).",
    }
    return out


_SECONDS_PER_PIXEL_FRAME = 2.2e-5
"""The small zoo's wall seconds of one job (four presets and the baselines, 2 cores, 2 jobs at once) per camera pixel
and frame: dome8's 118 s over 16 frames of 8 cameras at 256x160."""


def _cost(entry: ZooScene, quick: bool) -> float:
    """A (scene, seed) job's estimated wall seconds: the measured :attr:`ZooScene.cpu_s` of a full run, else frames
    times camera pixels (what the renders and decodes scale with) at :data:`_SECONDS_PER_PIXEL_FRAME`."""
    p = entry.synth
    frames = entry.quick_frames if quick else entry.frames
    if entry.cpu_s is not None:
        return entry.cpu_s * frames / entry.frames
    return _SECONDS_PER_PIXEL_FRAME * frames * p.num_cameras * p.width * p.height


def _scene_job(
    name: str,
    presets: tuple[str, ...],
    device,
    quick: bool,
    decode: dict[str, Any],
    progress: bool,
    encoder: dict[str, Any] | None = None,
    *,
    seed: int | None = None,
) -> dict[str, Any]:
    """:func:`_run_scene` of the zoo scene ``name`` (``seed``: its scene seed, None: the entry's) in a worker process of
    ``run_zoo(jobs > 1)`` (no progress bars: they would interleave; one line per step on stderr)."""

    def say(msg):
        if progress:
            sys.stderr.write(f"[zoo {name}] {msg}\n")

    return _run_scene(
        ZOO[name],
        presets,
        device=device,
        quick=quick,
        decode=decode,
        progress=False,
        say=say,
        encoder=encoder,
        seed=seed,
    )


def _run_scene(
    entry: ZooScene,
    presets: Sequence[str],
    *,
    device,
    quick: bool,
    decode: dict[str, Any],
    progress: bool,
    say,
    encoder: dict[str, Any] | None = None,
    seed: int | None = None,
) -> dict[str, Any]:
    """One scene and seed (None: the entry's :attr:`ZooScene.seed`): its dataset (cached; ``encoder``: the writer's x264
    options, e.g. ``crf``), the baselines' run, one run per preset; the scene's entry of the zoo JSON."""
    t0 = time.perf_counter()
    frames = entry.quick_frames if quick else entry.frames
    seed = entry.seed if seed is None else int(seed)
    path = synthetic_dataset(
        entry.synth, frames=frames, gop=entry.gop, seed=seed, device=device, progress=progress, **(encoder or {})
    )
    dataset_s = time.perf_counter() - t0
    ds = open_dataset(path)
    unit = float(entry.synth.length_scale)
    caught: list[str] = []
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")

        def stream(cfg, **options):
            return StreamController(ds, cfg, device=device, **decode, **options).run(frames)

        light = UpdateConfig.preset("light")
        say(f"{entry.name}: baselines static, oracle, flow (DIS through the light preset)")
        base = stream(light, baselines=("static", "oracle", "flow"))
        static, oracle = method_series(base, "static"), method_series(base, "oracle")
        rows = _baseline_rows(base, light, static, oracle, unit)
        flow = rows[-1]["zoo"]
        r = _flow_photo_row(entry, presets, stream, light, static, oracle, unit, say)
        if r is not None:
            rows.append(r)
        for name in presets:
            say(f"{entry.name}: preset {name}")
            cfg = UpdateConfig.from_spec(name)  # a preset, or a variant of one (PRESET:knob=value;...)
            res = stream(cfg)
            r = bench_row(res, "codec", label=name, group="preset", config=cfg, static=static, oracle=oracle)
            r["zoo"] = _zoo_metrics(method_series(res, "codec"), static, unit, r)
            rows.append(r)
        _against_flow(rows, flow)
        caught = sorted({str(x.message).splitlines()[0] for x in w})
    scene = make_scene(entry.synth, seed=seed)
    sc = _scene_entry(entry, seed, frames, base, ds, scene, unit)
    sc.update(dataset_s=dataset_s, wall_s=time.perf_counter() - t0, warnings=caught, rows=rows)
    if entry.fast_part:
        px = part_image_motion_px(scene, entry.fast_part, frames=frames)
        sc["fast_part"] = {
            "part": entry.fast_part,
            "px_per_frame_max_view_median": json_number(np.nanmedian(np.nanmax(px, axis=1))),
        }
    return sc


def _baseline_rows(base, light, static, oracle, unit: float) -> list[dict[str, Any]]:
    """The rows of the static, oracle and flow baselines (one run ``base`` of the light preset ``light``), each with
    its ``zoo`` figures (``unit``: the scene's length scale)."""
    rows = []
    for method, label, cfg in (
        ("static", "static", None),
        ("oracle", "oracle", None),
        ("flow", "flow (DIS, light)", light),
    ):
        r = bench_row(base, method, label=label, group="baseline", config=cfg, static=static, oracle=oracle)
        r["zoo"] = _zoo_metrics(method_series(base, method), static, unit, r)
        rows.append(r)
    return rows


def _flow_photo_row(entry: ZooScene, presets, stream, light, static, oracle, unit: float, say):
    """The flow+photo baseline's row when a preset runs the photometric refinement (else None): the flow vectors
    through the same closed loop as the photo preset's (the light preset with its refinement), so the codec's advantage
    is also measured at equal design. ``stream(cfg, **options)`` runs the scene."""
    photo = next((c for c in map(UpdateConfig.from_spec, presets) if c.photo.iterations > 0), None)
    if photo is None:
        return None
    fp_cfg = light.with_(photo=photo.photo)
    say(f"{entry.name}: flow+photo (DIS through the light preset and the refinement)")
    fp = stream(fp_cfg, baselines=("flow",), flow_photo=True)
    r = bench_row(
        fp,
        "flow",
        label="flow+photo (DIS, light + refinement)",
        group="baseline",
        config=fp_cfg,
        static=static,
        oracle=oracle,
    )
    r["method"] = "flow+photo"
    r["zoo"] = _zoo_metrics(method_series(fp, "flow"), static, unit, r)
    return r


def _against_flow(rows: list[dict[str, Any]], flow: dict[str, Any]) -> None:
    """The presets against the flow baselines, into each row's ``zoo`` figures: ``codec_minus_flow(_last)`` against
    ``flow`` (the flow row's figures) and ``codec_minus_flow_photo(_last)`` against flow+photo's (null for the
    baselines themselves, and where a figure is missing)."""
    flow_photo = next((r["zoo"] for r in rows if r["method"] == "flow+photo"), None)
    for r in rows:
        z = r["zoo"]
        for key, src in (("codec_minus_flow_last", "delta_psnr_last"), ("codec_minus_flow", "delta_psnr")):
            z[key] = (
                None if r["method"] != "codec" or z.get(src) is None or flow.get(src) is None else z[src] - flow[src]
            )
        for key, src in (
            ("codec_minus_flow_photo_last", "delta_psnr_last"),
            ("codec_minus_flow_photo", "delta_psnr"),
        ):
            z[key] = (
                None
                if flow_photo is None or r["method"] != "codec" or z.get(src) is None or flow_photo.get(src) is None
                else z[src] - flow_photo[src]
            )


def _scene_entry(entry: ZooScene, seed: int, frames: int, base, ds, scene, unit: float) -> dict[str, Any]:
    """The description part of a scene's zoo entry: the scene, its seed and tier, the rig, frames, cameras,
    resolution, Gaussians and length scale (the caller adds the timings, warnings and rows, in that order)."""
    return {
        "scene": entry.name,
        "seed": seed,
        "tier": entry.tier,
        "note": entry.note,
        "covers": list(entry.covers),
        "synth_preset": entry.synth.name,
        "rig": "dome" if entry.synth.scene == "dome" else "forward",
        "frames": frames,
        "p_frames": sum(1 for f in base.frames if f.kind == "P"),
        "gop": entry.gop,
        "train_cameras": int(ds.train.count),
        "test_cameras": int(ds.test.count),
        "resolution": [int(ds.train.width), int(ds.train.height)],
        "gaussians": int(scene.num_gaussians),
        "length_scale": unit,
    }


# ---------------------------------------------------------------------------------------------------- the table
def _f(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


_TABLE = (
    # column head, key of a row's "zoo" dict (None: the update's ms), format, factor
    ("dPSNR last", "delta_psnr_last", "+.2f", 1.0),
    ("mean", "delta_psnr", "+.2f", 1.0),
    ("worst", "worst_gain", "+.2f", 1.0),
    ("peak kept", "peak_kept", ".0f", 100.0),
    ("dSSIM", "delta_ssim", "+.4f", 1.0),
    ("moving/static", "moving_error_ratio_last", ".2f", 1.0),
    ("drift mm", "static_drift_mm", ".2f", 1.0),
    ("codec-flow", "codec_minus_flow_last", "+.2f", 1.0),
)
_UPDATE_STAGES = ("depth", "lift", "voxels", "kabsch", "update", "photo")


def _mean_of(rows, get) -> float | None:
    """The mean of ``get(row)`` over ``rows`` where it is finite (None where it never is)."""
    v = [x for x in map(get, rows) if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def _scene_lines(scenes: list[dict[str, Any]]) -> list[list[str]]:
    """One line per scene and method (flow and the presets): each figure's mean over the scene's seeds, the seeds, the
    spread of the GOP mean over them, the update's ms."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for sc in scenes:
        groups.setdefault(sc["scene"], []).append(sc)
    lines = []
    for name, group in groups.items():
        for r0 in group[0]["rows"]:
            if r0["group"] != "preset" and r0["method"] not in ("flow", "flow+photo"):
                continue
            m = r0["method"] if r0["method"] in ("flow", "flow+photo") else r0["label"]
            rows = [r for r in (_method_row(sc, m) for sc in group) if r is not None]

            cells = [
                _f(None if (v := _mean_of(rows, lambda r, k=k: r["zoo"].get(k))) is None else f * v, spec)
                for _, k, spec, f in _TABLE
            ]
            gop = [r["zoo"]["delta_psnr"] for r in rows if r["zoo"].get("delta_psnr") is not None]
            upd = _mean_of(rows, lambda r: sum(v for k, v in r.get("ms", {}).items() if k in _UPDATE_STAGES))
            spread = _f(_spread(gop), ".2f") if len(gop) > 1 else "-"
            lines.append([name, m, *cells, str(len(rows)), spread, _f(upd, ".1f")])
    return lines


def format_zoo_table(out: dict[str, Any]) -> str:
    """The zoo as text: one line per scene and method (flow and the presets; the means over the seeds, and the seed
    spread of the GOP mean), then the median and the worst per preset, then the zoo rule's verdicts."""
    head = ["scene", "method", *(h for h, _, _, _ in _TABLE), "seeds", "spread", "update ms"]
    lines = _scene_lines(out["scenes"])
    for m, per in out.get("summary", {}).items():
        for stat in ("median", "worst"):
            cells = [_f(None if per[k][stat] is None else f * per[k][stat], spec) for _, k, spec, f in _TABLE]
            sp = (per["delta_psnr"].get("seed_spread") or {}).get(stat)
            lines.append([f"[{stat}]", m, *cells, str(per["delta_psnr"].get("seeds", 1)), _f(sp, ".2f"), ""])
    widths = [max(len(h), *(len(ln[i]) for ln in lines)) if lines else len(h) for i, h in enumerate(head)]
    rows = [
        "  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in enumerate(zip(ln, widths)))
        for ln in [head] + lines
    ]
    rows += [_rule_line(rule) for rule in out.get("zoo_rule", {}).values()]
    return "\n".join(rows)


def _rule_line(rule: dict[str, Any]) -> str:
    """One line of :func:`zoo_rule`'s verdict."""
    head = f"zoo rule (GOP mean), {rule['candidate']} against {rule['reference']}: "
    if rule["passes"] is None:
        return head + "no scene ran both"
    med, worst = rule["median"], rule["worst"]
    noise = (
        f" ({rule.get('noise', 'seeds')} noise)"
        if rule["noise_measured"]
        else " (one seed: noise not measured, tolerance 0)"
    )
    return head + (
        f"{'passes' if rule['passes'] else 'fails'} over {rule['scenes']} scenes x {rule['seeds']} seeds{noise}; "
        f"median {med['candidate']:+.2f} vs {med['reference']:+.2f} (noise {med['noise']:.2f}), "
        f"worst {worst['candidate']:+.2f} ({worst['candidate_scene']}) vs {worst['reference']:+.2f} "
        f"({worst['reference_scene']}, noise {worst['noise']:.2f})"
    )


# ---------------------------------------------------------------------------------------------------- for the runner
# codgs_warp.distributed runs the zoo's per-scene job as units (a scene x a preset) on a local pool or on Ray; these
# public names are the job, its cost and the JSON's header as run_zoo uses them.
scene_job = _scene_job
scene_cost = _cost
zoo_header = _zoo_header
