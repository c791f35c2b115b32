"""Choosing the fitter presets on more than one scene (issue 23): the cold fit (``fast``) and the warm refit (``refit``)
at a few values of one knob each, per scene, with the held-out PSNR per scene and its median and worst over the scenes.

    python benchmarks/fit_presets.py --device cpu --scenes tiny,dome8 --json benchmarks/results/fit_presets_cpu.json

Each scene (a synthetic preset name, or a scene of the zoo, :data:`codgs_warp.zoo.ZOO`) is written into a temporary
folder with ``--gop + 1`` frames and I-frames at 0 and ``--gop``; then, for every value of the knob:

* ``cold``: the ``fast`` preset fitted from a random cloud for ``--cold-iterations`` to the train pictures of frame 0
  (:func:`~codgs_warp.keyframes_fit.fit_capture_keyframe`); held-out PSNR against frame 0's references, beside the true
  keyframe's.
* ``refit``: the stream (``medium`` update, the dataset's keyframe at frame 0) up to frame ``gop - 1``; that streamed
  model refitted with the ``refit`` preset for ``--refit-iterations`` to the train pictures of frame ``gop``, as
  ``run --refit-keyframes`` does (:class:`~codgs_warp.refit.RefitKeyframes`: count bounded to 1.2x, the model's SH
  degree); held-out PSNR of frame ``gop`` before and after, beside the true keyframe's.

A knob is a :class:`~codgs_warp.fitting.FitConfig` field or ``lr_scale`` (every learning rate times the value; 1 is the
preset). The preset's own value is always among the values. Per section and value: the PSNR per scene, the median and
the worst over the scenes, and per scene the difference to the preset's value; ``decision``: the value of the best
median, and ``change`` true only when it beats the preset's median and loses no more than 0.2 dB on any scene. The JSON
is rewritten after every fit (a run cut short keeps what it measured).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from dataclasses import fields, replace

import numpy as np
import warp as wp

from codgs_warp.fitting import FIT_PRESETS, FitConfig, KeyframeFitter
from codgs_warp.io import open_dataset
from codgs_warp.keyframes_fit import decode_train_frame, fit_capture_keyframe, held_out_psnr
from codgs_warp.results import run_info
from codgs_warp.stream import StreamController
from codgs_warp.synth.dataset import write_dataset

LR_FIELDS = ("lr_means", "lr_means_final", "lr_log_scales", "lr_quats", "lr_opacity", "lr_sh")
"""The learning rates that ``lr_scale`` multiplies."""
MAX_LOSS_DB = 0.2
"""A preset changes only where no scene loses more than this (dB) against the preset's value."""


def with_knob(cfg: FitConfig, knob: str, value: float) -> FitConfig:
    """``cfg`` with ``knob`` set to ``value`` (``lr_scale``: every rate of :data:`LR_FIELDS` times ``value``)."""
    if knob == "lr_scale":
        return replace(cfg, **{f: getattr(cfg, f) * float(value) for f in LR_FIELDS})
    names = {f.name: f for f in fields(FitConfig)}
    if knob not in names:
        raise SystemExit(f"unknown knob {knob!r}: 'lr_scale' or a FitConfig field ({', '.join(names)})")
    return replace(cfg, **{knob: type(getattr(cfg, knob))(value)})


def preset_value(cfg: FitConfig, knob: str) -> float:
    """The preset's own value of ``knob`` (1 for ``lr_scale``)."""
    return 1.0 if knob == "lr_scale" else float(getattr(cfg, knob))


def _scene_dataset(scene: str, folder: str, gop: int, device) -> str:
    """Write scene ``scene`` (a synthetic preset or a zoo scene's name) with gop + 1 frames into ``folder``."""
    from codgs_warp.synth import PRESETS

    if scene in PRESETS:
        preset = scene
    else:
        from codgs_warp.zoo import ZOO

        if scene not in ZOO:
            raise SystemExit(f"unknown scene {scene!r}: a synthetic preset ({', '.join(PRESETS)}) or a zoo scene")
        preset = ZOO[scene].synth
    return write_dataset(folder, preset=preset, frames=gop + 1, gop=gop, device=device, progress=False)


def cold_fit(ds, cfg: FitConfig, iterations: int, device) -> dict:
    """A cold fit of frame 0 from a random cloud; held-out PSNR (dB, mean over the held-out cameras)."""
    rep = fit_capture_keyframe(ds, 0, iterations=iterations, config=cfg, device=device, init="random")
    return {
        "test_psnr": float(np.mean(rep.test_psnr)),
        "true_keyframe_test_psnr": float(np.mean(rep.true_test_psnr)) if rep.true_test_psnr else None,
        "train_psnr": rep.train_psnr,
        "gaussians": int(rep.gaussians.count),
        "seconds": rep.seconds,
    }


def streamed_model(ds, gop: int, device):
    """The codec method's model after frame ``gop - 1`` of the stream (``medium`` update, true keyframe at 0)."""
    ctl = StreamController(ds, "medium", device=device, baselines=("static",), alignment_check=False)
    for _ in ctl.stream(gop):
        pass
    return ctl.gaussians.copy()


def warm_refit(ds, start, cfg: FitConfig, iterations: int, gop: int, device) -> dict:
    """``start`` refitted to frame ``gop``'s train pictures as :class:`~codgs_warp.refit.RefitKeyframes` does."""
    W, H = ds.train.width, ds.train.height
    images = decode_train_frame(ds.train_videos, ds.train.names, gop, W, H)
    refs = ds.reference_images(gop)
    cfg = replace(cfg, max_gaussians=int(1.2 * start.count), sh_degree=start.sh_degree)
    fitter = KeyframeFitter(ds.train, images, config=cfg, device=device, background=ds.background, seed=gop)
    res = fitter.fit(start, iterations=iterations)
    true = ds.load_keyframe(gop, device=device)
    return {
        "test_psnr": float(np.mean(held_out_psnr(res.gaussians, ds.test, refs, background=ds.background))),
        "start_test_psnr": float(np.mean(held_out_psnr(start, ds.test, refs, background=ds.background))),
        "true_keyframe_test_psnr": float(np.mean(held_out_psnr(true, ds.test, refs, background=ds.background))),
        "train_psnr_before": res.history[0]["psnr"] if res.history else None,
        "train_psnr": res.train_psnr,
        "gaussians": int(res.gaussians.count),
        "seconds": res.seconds,
    }


def summarise(runs: dict, values: list[float], current: float) -> dict:
    """Per value: median and worst held-out PSNR over the scenes and each scene's difference to ``current``; the
    decision (the best median's value; ``change`` only where it beats ``current`` and no scene loses more than
    :data:`MAX_LOSS_DB`). ``runs``: scene -> str(value) -> the run's dict."""
    scenes = [s for s in runs if all(str(v) in runs[s] for v in values)]
    if not scenes:
        return {}
    per = {}
    for v in values:
        ps = [runs[s][str(v)]["test_psnr"] for s in scenes]
        delta = {s: runs[s][str(v)]["test_psnr"] - runs[s][str(current)]["test_psnr"] for s in scenes}
        per[str(v)] = {"median": float(np.median(ps)), "worst": float(np.min(ps)), "delta_vs_preset": delta}
    best = max(values, key=lambda v: per[str(v)]["median"])
    b = per[str(best)]
    change = (
        best != current
        and b["median"] > per[str(current)]["median"]
        and min(b["delta_vs_preset"].values()) >= (-MAX_LOSS_DB)
    )
    return {"scenes": scenes, "per_value": per, "decision": {"best_median": best, "preset": current, "change": change}}


def write_json(out: dict, path: str | None) -> None:
    """Summarise every section (:func:`summarise`) and write ``out`` to ``path`` (when given)."""
    for name in ("cold", "refit"):
        if name in out:
            sec = out[name]
            cur = preset_value(FIT_PRESETS[sec["preset"]], sec["knob"])
            sec["summary"] = summarise(sec["runs"], sec["values"], cur)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(out, f, indent=1)


def run_scene(out: dict, scene: str, gop: int, device, path: str | None) -> None:
    """Every section's fits on ``scene`` (one per value of the knob), each recorded in ``out`` and written out."""
    with tempfile.TemporaryDirectory() as tmp:
        ds = open_dataset(_scene_dataset(scene, os.path.join(tmp, "ds"), gop, device))
        start = streamed_model(ds, gop, device) if "refit" in out else None
        for name in ("cold", "refit"):
            if name not in out:
                continue
            sec = out[name]
            for v in sec["values"]:
                cfg = with_knob(FIT_PRESETS[sec["preset"]], sec["knob"], v)
                if name == "cold":
                    r = cold_fit(ds, cfg, sec["iterations"], device)
                else:
                    r = warm_refit(ds, start, cfg, sec["iterations"], gop, device)
                sec["runs"].setdefault(scene, {})[str(v)] = r
                print(
                    f"{scene} {name} {sec['knob']}={v:g}: held-out {r['test_psnr']:.2f} dB (true keyframe "
                    f"{r['true_keyframe_test_psnr']:.2f}), {r['seconds']:.0f} s",
                    flush=True,
                )
                write_json(out, path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--scenes", default="tiny,dome8", help="comma list: synthetic presets or zoo scenes")
    ap.add_argument("--gop", type=int, default=10, help="frame of the refit's I-frame (default 10)")
    ap.add_argument("--cold-knob", default="lr_scale")
    ap.add_argument("--cold-values", default="0.5,1,2", help="comma list")
    ap.add_argument("--cold-iterations", type=int, default=300)
    ap.add_argument("--refit-knob", default="lr_scale")
    ap.add_argument("--refit-values", default="0.5,1,2", help="comma list")
    ap.add_argument("--refit-iterations", type=int, default=200)
    ap.add_argument("--skip", default="", help="comma list of sections to skip: cold, refit")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    sections = {
        "cold": ("fast", args.cold_knob, args.cold_values, args.cold_iterations),
        "refit": ("refit", args.refit_knob, args.refit_values, args.refit_iterations),
    }
    out = {"benchmark": "fit_presets", "info": run_info(device), "gop": args.gop}
    for name, (preset, knob, vals, its) in sections.items():
        if name in skip:
            continue
        cur = preset_value(FIT_PRESETS[preset], knob)
        values = sorted({float(v) for v in vals.split(",")} | {cur})
        out[name] = {"preset": preset, "knob": knob, "values": values, "iterations": its, "runs": {}}

    for scene in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        run_scene(out, scene, args.gop, device, args.json)
    write_json(out, args.json)
    for name in ("cold", "refit"):
        if name in out and out[name].get("summary"):
            s = out[name]["summary"]
            print(
                f"{name}: "
                + ", ".join(f"{k}: median {p['median']:.2f} worst {p['worst']:.2f}" for k, p in s["per_value"].items())
            )
            print(f"{name}: decision {s['decision']}")
    if args.json:
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
