"""The tables of measured numbers in the README and docs/RESULTS.md, generated from the committed JSON in
benchmarks/results/.

Every measured number in those files comes from here: a block ::

    <!-- BEGIN generated: NAME -->
    ...
    <!-- END generated: NAME -->

is replaced by the table that :data:`TABLES` names NAME for. ``python benchmarks/readme_tables.py`` rewrites every file
of :data:`FILES` (the README's one table of the default preset, docs/RESULTS.md's all the others); ``--check`` exits 1
(and names the file and the blocks) when a file differs from what the JSON gives or a block's JSON is missing, which
the tests run (tests/test_readme_tables.py).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")
README = os.path.join(ROOT, "README.md")
RESULTS_DOC = os.path.join(ROOT, "docs", "RESULTS.md")
FILES = (README, RESULTS_DOC)
"""The files whose generated blocks this script keeps: the README (the default preset's table) and docs/RESULTS.md."""


def _load(name: str) -> dict:
    with open(os.path.join(RESULTS, name)) as f:
        return json.load(f)


def _f(v, spec: str, dash: str = "—") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return dash
    return format(v, spec)


def _pct(v) -> str:
    return _f(None if v is None else 100.0 * v, ".0f") + ("" if v is None else " %")


def _table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------------- tables
def quality_table(name: str) -> str:
    """Quality rows of a bench JSON (``python -m codgs_warp.bench``): one row per method / configuration."""
    d = _load(name)
    head = [
        "method",
        "PSNR mean / last",
        "ΔPSNR mean / last vs static",
        "SSIM last",
        "displacement recovered (visible at the keyframe)",
        "static drift",
        "motion error",
    ]
    rows = []
    for r in d["rows"]:
        if r.get("group") not in ("baseline", "preset", "paper"):
            continue
        kinds = r.get("motion_error_kinds_mm_last") or {}
        rows.append(
            [
                r["label"],
                f"{_f(r.get('psnr'), '.2f')} / {_f(r.get('psnr_last'), '.2f')}",
                "—"
                if r["label"] == "static"
                else f"{_f(r.get('delta_psnr'), '+.2f')} / {_f(r.get('delta_psnr_last'), '+.2f')}",
                _f(r.get("ssim_last"), ".4f"),
                f"{_pct(r.get('displacement_recovered_last'))} ({_pct(r.get('displacement_recovered_visible_last'))})",
                _f(kinds.get("static"), ".2f") + " mm",
                _f(r.get("motion_error_mm_last"), ".1f") + " mm",
            ]
        )
    return _table(head, rows)


def sweep_table(name: str) -> str:
    """The knob sweep of a bench JSON (``--sweep``): every knob varied one at a time around the medium preset."""
    d = _load(name)
    head = ["configuration", "update ms", "ΔPSNR mean / last", "SSIM last", "displacement recovered", "static drift"]
    rows = []
    records = list(d["rows"])
    ref = f"bench_{d['scene']}_cpu_quality.json"
    anchored_era = any(r.get("group") == "sweep:static_vote_by" for r in records)  # swept around today's medium
    if (
        anchored_era
        and not any(r.get("label") == "medium" for r in records)
        and os.path.isfile(os.path.join(RESULTS, ref))
    ):
        # the sweep's centre: the medium row of the scene's quality bench (the same configuration and dataset)
        records = [
            dict(r, label=f"medium (the centre; {ref})") for r in _load(ref)["rows"] if r.get("label") == "medium"
        ] + records
    for r in records:
        if not (r.get("group", "").startswith("sweep") or r.get("label", "").startswith("medium")):
            continue
        ms = r.get("ms", {})
        upd = sum(ms.get(s, 0.0) for s in ("depth", "lift", "voxels", "kabsch", "update"))
        rows.append(
            [
                r["label"],
                _f(upd, ".2f") if d.get("device", "cpu") != "cpu" else "(CPU)",
                f"{_f(r.get('delta_psnr'), '+.2f')} / {_f(r.get('delta_psnr_last'), '+.2f')}",
                _f(r.get("ssim_last"), ".4f"),
                _pct(r.get("displacement_recovered_last")),
                _f((r.get("motion_error_kinds_mm_last") or {}).get("static"), ".2f") + " mm",
            ]
        )
    return _table(head, rows)


def ladder_table(name: str) -> str:
    """The loss ladder (benchmarks/loss_ladder.py): per configuration, the share of each frame's true motion applied
    from the true state of frame t-1, rung by rung, and the GOP rung."""
    d = _load(name)
    labels = list(d["configs"])
    head = ["rung"] + [f"{lab}: share (seen) / ΔPSNR" for lab in labels]
    rows = []
    for rung in d["rungs"]:
        cells = []
        for lab in labels:
            s = d["configs"][lab]["summary"].get(rung)
            cells.append(
                "—"
                if s is None
                else f"{_pct(s['share_mean'])} ({_pct(s['share_seen_mean'])}) / {_f(s['dpsnr_mean'], '+.2f')} dB"
            )
        rows.append([rung] + cells)
    return _table(head, rows)


def zoo_ladder_table(name: str) -> str:
    """The loss ladder of each zoo scene measured (every JSON of ``name``'s prefix, up to ``zoo_``:
    ``loss_ladder_zoo_<scene>.json``, or ``loss_ladder_vectors_zoo_<scene>.json`` for the vector rungs,
    ``loss_ladder_clean_zoo_<scene>.json`` for the refinement on clean pictures; one
    configuration each): per scene and rung, the share of each frame's true motion applied (mean over the P-frames)
    and the ΔPSNR of that frame."""
    prefix = name[: name.index("zoo_") + 4]
    files = sorted(f for f in os.listdir(RESULTS) if f.startswith(prefix) and f.endswith(".json"))
    ladders = [_load(f) for f in files]
    order = max((d["rungs"] for d in ladders), key=len)  # the ladder's rungs in its own order (the newest has all)
    rungs = [r for r in order if any(r in c["summary"] for d in ladders for c in d["configs"].values())]
    head = ["scene (configuration)"] + rungs
    rows = []
    for d in ladders:
        for lab, c in d["configs"].items():
            cells = []
            for r in rungs:
                s = c["summary"].get(r)
                cells.append("—" if s is None else f"{_pct(s['share_mean'])} / {_f(s['dpsnr_mean'], '+.2f')}")
            cfg = c.get("config", {})
            knobs = (
                f", photo_prior {cfg['photo_prior']:g}, photo_ray_prior {cfg['photo_ray_prior']:g}"
                if "photo_prior" in cfg and cfg.get("photo_iterations", 1) > 0
                else ""
            )
            if "mv_refine" in cfg:  # the vector re-choice (medium's since it was measured on the zoo)
                knobs += f", mv_refine {cfg['mv_refine']}"
            rows.append([f"{d['scene'].removeprefix('zoo:')} ({lab}{knobs})"] + cells)
    return _table(head, rows)


def _ms(v) -> str:
    return _f(v, ".2f")


def gpu_bench_table(name: str) -> str:
    """Stage times and quality of a GPU bench JSON (``python -m codgs_warp.bench --device cuda:0``): medians over the
    P-frames, ms; ``e2e`` decode + update + render one after the other, ``loop`` the frame period with decode of t+1
    overlapped."""
    d = _load(name)
    head = [
        "method",
        "decode",
        "depth",
        "lift",
        "voxels",
        "fit",
        "select/apply",
        "render",
        "e2e",
        "loop (fps)",
        "PSNR mean / last",
        "ΔPSNR mean / last",
    ]
    rows = []
    for r in d["rows"]:
        ms = r.get("ms", {})
        extra = f" + {_f(ms['flow'], '.0f')} flow" if ms.get("flow") else ""
        loop = ms.get("loop")
        rows.append(
            [
                r["label"],
                _ms(ms.get("decode")) + extra,
                _ms(ms.get("depth")),
                _ms(ms.get("lift")),
                _ms(ms.get("voxels")),
                _ms(ms.get("kabsch")),
                _ms(ms.get("update")),
                _ms(ms.get("render")),
                _ms(ms.get("end_to_end")),
                "—" if loop is None else f"{_ms(loop)} ({_f(1e3 / loop, '.0f')})",
                f"{_f(r.get('psnr'), '.2f')} / {_f(r.get('psnr_last'), '.2f')}",
                "—"
                if r["label"] == "static"
                else f"{_f(r.get('delta_psnr'), '+.2f')} / {_f(r.get('delta_psnr_last'), '+.2f')}",
            ]
        )
    return _table(head, rows)


def motion_table(name: str) -> str:
    """The update's stages alone (benchmarks/motion.py): medians of device-synchronised runs, ms."""
    d = _load(name)
    stages = ["depth", "lift", "voxels", "kabsch", "update"]
    head = (
        ["preset", "fit / lift", "samples per block"]
        + ["depth", "lift", "voxels", "fit", "select/apply"]
        + ["step without depth", "step", "moving parts: error / displacement"]
    )
    rows = []
    for r in d["presets"]:
        sm = r["stage_ms"]
        v = r.get("validation", {})
        anch = r.get("anchor", "previous")
        rows.append(
            [
                r["preset"],
                f"{r['fit']} / {'keyframe' if anch == 'keyframe' else 'depth of G(t-1)'}",
                str(r.get("samples_per_block", d["scene"].get("samples_per_block", "—"))),
            ]
            + [_ms(sm[s]["median"]) if s in sm else "—" for s in stages]
            + [
                _ms(r["step_with_depth_ms"]["median"]),
                _ms(r["step_ms"]["median"]),
                f"{_f(1e3 * v.get('moving_median_error_m', float('nan')), '.1f')} / "
                f"{_f(1e3 * v.get('moving_median_displacement_m', float('nan')), '.1f')} mm",
            ]
        )
    return _table(head, rows)


def render_table(name: str) -> str:
    """The rasterizer alone (benchmarks/render.py): median ms of device-synchronised calls, and gsplat's where
    measured."""
    d = _load(name)
    head = [
        "case",
        "Gaussians",
        "cameras",
        "size",
        "mode",
        "one pass for all cameras",
        "ms",
        "as a CUDA graph",
        "gsplat ms (measured in the same process; † the design brief's H100 figure)",
        "ours ÷ gsplat",
    ]
    rows = []
    for r in d["results"]:
        g = r.get("gsplat") if isinstance(r.get("gsplat"), dict) else {}
        gs, ratio = g.get("best_ms"), g.get("ratio")
        if gs is None and r.get("gsplat_h100_ms") is not None:
            gs_cell = _ms(r["gsplat_h100_ms"]) + " †"
        else:
            gs_cell = _ms(gs)
        rows.append(
            [
                r["name"],
                f"{r['gaussians']:,}",
                str(r["cameras"]),
                f"{r['width']}×{r['height']}",
                r["mode"],
                "yes" if r.get("batched", True) else "no (one call per camera)",
                _ms(r["ms"]["median"]),
                _ms((r.get("graph") or {}).get("ms", {}).get("median")),
                gs_cell,
                _f(ratio, ".2f"),
            ]
        )
    return _table(head, rows)


def decode_table(name: str) -> str:
    """Decode with motion-vector export (benchmarks/decode.py): ms per multi-view frame by backend and workers."""
    d = _load(name)
    head = ["backend", "workers", "decode alone, ms per frame", "decode overlapped with a consumer, ms per frame"]
    cells = {}
    for r in d["results"]:
        key = (r["backend"], r["threads"])
        c = cells.setdefault(key, ["—", "—"])
        if "p_frame_ms" in r:
            c[0] = _ms(r["p_frame_ms"]["median"])
        if "decode_ms_overlapped" in r:
            c[1] = _ms(r["decode_ms_overlapped"]["median"])
    return _table(head, [[b, str(t)] + c for (b, t), c in cells.items()])


def targets_table(_name: str) -> str:
    """The quality targets per scene (CPU quality JSON of each scene), default preset medium at the last P-frame."""
    head = [
        "scene",
        "ΔPSNR last (mean) vs static",
        "displacement recovered, last",
        "static drift, last",
        "codec − flow, mean / last",
        "paper-medium ΔPSNR last (mean)",
    ]
    rows = []
    for scene in ("tiny", "panoptic-like", "n3dv-like"):
        fname = f"bench_{scene}_cpu_quality.json"
        note = ""
        if not os.path.isfile(os.path.join(RESULTS, fname)):
            fname = f"bench_{scene}_H100_80GB_HBM3.json"  # the GPU run where no CPU run of the scene is committed
            note = " (H100 run)"
            if not os.path.isfile(os.path.join(RESULTS, fname)):
                continue
        by = {r["label"]: r for r in _load(fname)["rows"]}
        m, f, pm = (
            by.get("medium"),
            next((r for k, r in by.items() if k.startswith("flow")), None),
            by.get("paper-medium"),
        )
        if m is None:
            continue
        dflow = (
            "—"
            if f is None
            else f"{_f(m['delta_psnr'] - f['delta_psnr'], '+.2f')} / "
            f"{_f(m['delta_psnr_last'] - f['delta_psnr_last'], '+.2f')} dB"
        )
        rows.append(
            [
                scene + note,
                f"{_f(m.get('delta_psnr_last'), '+.2f')} ({_f(m.get('delta_psnr'), '+.2f')}) dB",
                _pct(m.get("displacement_recovered_last")),
                _f((m.get("motion_error_kinds_mm_last") or {}).get("static"), ".2f") + " mm",
                dflow,
                "—"
                if pm is None
                else f"{_f(pm.get('delta_psnr_last'), '+.2f')} ({_f(pm.get('delta_psnr'), '+.2f')}) dB",
            ]
        )
    return _table(head, rows)


def _config():
    """``codgs_warp.config`` of this checkout."""
    sys.path.insert(0, ROOT)
    try:
        from codgs_warp import config
    finally:
        sys.path.pop(0)
    return config


def _config_knobs(run: dict, today: dict) -> list[str]:
    """The knobs where the configuration a JSON row ran (``run``; a knob it lacks had the field's default) differs from
    ``today``'s, as ``knob=value`` of the run, sorted."""
    defaults = _config().UpdateConfig().flat()
    out = []
    for k in sorted(today):
        mine = run.get(k, defaults.get(k))
        if isinstance(mine, list) and isinstance(today[k], list):
            same = mine == today[k]
        else:
            same = mine == today[k] or (isinstance(mine, (list, tuple)) and list(mine) == list(today[k] or []))
        if not same:
            out.append(f"{k}={mine}")
    return out


def _config_difference(run: dict, today: dict) -> str:
    """:func:`_config_knobs` comma-separated, the first four and a count of the rest ("" when none)."""
    out = _config_knobs(run, today)
    return ", ".join(out[:4]) + (f" and {len(out) - 4} more knobs" if len(out) > 4 else "")


def _preset_configs() -> dict[str, dict]:
    """Every preset of this checkout as the flat configuration dict a JSON row records (``results.config_dict``)."""
    cfg = _config()
    sys.path.insert(0, ROOT)
    try:
        from codgs_warp.results import config_dict
    finally:
        sys.path.pop(0)
    return {p: config_dict(c) for p, c in cfg.PRESETS.items()}


def _ran_as(run: dict, today: dict) -> str:
    """How a JSON row's configuration (``run``) stands to ``today``'s preset: "" where it is the same, "run as P" where
    it is today's preset P (the default having changed since), else "run with" the knobs that differ."""
    knobs = _config_knobs(run, today)
    if not knobs:
        return ""
    same = [p for p, c in _preset_configs().items() if not _config_knobs(run, c)]
    if same:
        return f"run as {same[0]}"
    return "run with " + ", ".join(knobs[:2]) + (f" and {len(knobs) - 2} more" if len(knobs) > 2 else "")


def default_table(_name: str) -> str:
    """The README's table: the default preset on each synthetic scene, quality at the last P-frame (and the GOP mean)
    against the static keyframe, from the CPU quality JSON (the GPU one where no CPU run is committed), and its GPU
    times per P-frame from the H100 bench JSON."""
    cfg = _config()
    preset = cfg.DEFAULT_PRESET
    today = _preset_configs()[preset]
    head = [
        "scene",
        "cameras (train / test), size",
        f"{preset}: ΔPSNR last (mean) vs static",
        "SSIM last",
        "displacement recovered, last",
        "GPU ms per P-frame: update / end to end (H100)",
    ]
    rows = []
    for scene in ("tiny", "panoptic-like", "n3dv-like"):
        gpu_name = f"bench_{scene}_H100_80GB_HBM3.json"
        gpu = _load(gpu_name) if os.path.isfile(os.path.join(RESULTS, gpu_name)) else None
        cpu_name = f"bench_{scene}_cpu_quality.json"
        q = _load(cpu_name) if os.path.isfile(os.path.join(RESULTS, cpu_name)) else gpu
        if q is None:
            continue
        m = next((r for r in q["rows"] if r["label"] == preset), None)
        if m is None:
            continue
        ms = "—"
        g = next((r for r in gpu["rows"] if r["label"] == preset), None) if gpu is not None else None
        if g is not None:
            st = g.get("ms", {})
            upd = sum(st.get(k) or 0.0 for k in ("depth", "lift", "voxels", "kabsch", "update", "photo"))
            ms = f"{_ms(upd)} / {_ms(st.get('end_to_end'))}"
            diff = _ran_as(g.get("config") or {}, today)
            if diff:  # the GPU run's configuration, where it is not today's preset
                ms += f" ({diff})"
        res = q.get("resolution") or [None, None]
        diff = _ran_as(m.get("config") or {}, today)
        rows.append(
            [
                scene + ("" if q is not gpu else " (H100 run)") + (f" ({diff})" if diff else ""),
                f"{q.get('train_cameras')} / {q.get('test_cameras')}, {res[0]}×{res[1]}",
                f"{_f(m.get('delta_psnr_last'), '+.2f')} ({_f(m.get('delta_psnr'), '+.2f')}) dB",
                _f(m.get("ssim_last"), ".4f"),
                _pct(m.get("displacement_recovered_last")),
                ms,
            ]
        )
    return _table(head, rows)


def keyframe_example_table(name: str) -> str:
    """What makes a usable keyframe (benchmarks/keyframe_example.py): per keyframe of the worked example's frame 0,
    fitted for some iterations or the true one, its held-out PSNR and what streaming with it gains over static."""
    d = _load(name)
    head = [
        "keyframe of frame 0",
        "train cameras",
        "fit: s (CPU), Gaussians",
        "train PSNR",
        "held-out PSNR of the keyframe",
        "stream: held-out PSNR, mean over the P-frames",
        "gain over static: mean / last frame",
    ]
    rows = []
    for r in sorted(d["rows"], key=lambda r: (r.get("iterations") is None, r.get("iterations") or 0)):
        fit = "—" if r.get("fit_s") is None else f"{_f(r['fit_s'], '.0f')}, {r.get('gaussians'):,}"
        rows.append(
            [
                r["keyframe"],
                _f(r.get("train_cameras"), "d"),
                fit,
                _f(r.get("train_psnr"), ".1f", "—") + ("" if r.get("train_psnr") is None else " dB"),
                _f(r.get("keyframe_held_out_psnr"), ".1f") + " dB",
                _f(r.get("stream_psnr_mean_p"), ".1f") + " dB",
                f"{_f(r.get('delta_psnr_mean_p_vs_static'), '+.2f')} / "
                f"{_f(r.get('delta_psnr_last_vs_static'), '+.2f')} dB",
            ]
        )
    return _table(head, rows)


def _zoo_rows(d: dict):
    """(scene entry, row) of every flow and preset row of a zoo JSON, scene by scene."""
    for sc in d["scenes"]:
        for r in sc["rows"]:
            if r.get("group") == "preset" or r.get("method") in ("flow", "flow+photo"):
                yield sc, r


def zoo_scenes_table(name: str) -> str:
    """The scenes of a zoo JSON (``python -m codgs_warp.bench --zoo``): rig, cameras, size, Gaussians, frames, what
    for."""
    d = _load(name)
    head = [
        "scene",
        "rig",
        "train / test cameras",
        "size",
        "Gaussians",
        "frames",
        "unit",
        f"run, s ({d.get('card', 'CPU')}, {d.get('cpu_count')} cores)",
        "what it is for",
    ]
    rows = []
    for sc in d["scenes"]:
        unit = {1e-3: "mm", 1.0: "m", 1e3: "km"}.get(sc.get("length_scale", 1.0), f"×{sc.get('length_scale')}")
        note = sc["note"]
        if sc.get("fast_part"):
            note += f" (measured: {_f(sc['fast_part']['px_per_frame_max_view_median'], '.1f')} px per frame)"
        rows.append(
            [
                sc["scene"],
                sc["rig"],
                f"{sc['train_cameras']} / {sc['test_cameras']}",
                f"{sc['resolution'][0]}×{sc['resolution'][1]}",
                f"{sc['gaussians']:,}",
                str(sc["frames"]),
                unit,
                _f(sc.get("wall_s"), ".0f"),
                note,
            ]
        )
    jobs = d.get("jobs", 1)
    rows.append(
        [
            f"all {len(d['scenes'])}",
            "",
            "",
            "",
            "",
            "",
            "",
            _f(d.get("wall_s"), ".0f"),
            f"the whole run: {', '.join(d['presets'])} and the baselines, {jobs} scene{'s' if jobs > 1 else ''} at a "
            "time, datasets cached",
        ]
    )
    return _table(head, rows)


def zoo_table(name: str) -> str:
    """Per zoo scene, the flow baseline and each preset against the static keyframe on the held-out cameras."""
    d = _load(name)
    head = [
        "scene",
        "method",
        "ΔPSNR last (mean)",
        "worst frame",
        "peak kept",
        "ΔSSIM mean",
        "moving error ÷ static",
        "static drift",
        "codec − flow, last (mean)",
        f"update ms ({d.get('card', 'CPU')})",
    ]
    rows = []
    for sc, r in _zoo_rows(d):
        z = r["zoo"]
        is_flow = r.get("method") in ("flow", "flow+photo")
        ms = r.get("ms", {})
        upd = sum(ms.get(s, 0.0) for s in ("depth", "lift", "voxels", "kabsch", "update", "photo"))
        rows.append(
            [
                sc["scene"],
                r["label"] if r.get("method") == "flow+photo" else ("flow (DIS, light)" if is_flow else r["label"]),
                f"{_f(z['delta_psnr_last'], '+.2f')} ({_f(z['delta_psnr'], '+.2f')}) dB",
                _f(z["worst_gain"], "+.2f"),
                _pct(z["peak_kept"]),
                _f(z["delta_ssim"], "+.4f"),
                _f(z["moving_error_ratio_last"], ".2f"),
                _f(z["static_drift_mm"], ".2f") + " mm",
                "—"
                if is_flow
                else f"{_f(z.get('codec_minus_flow_last'), '+.2f')} ({_f(z.get('codec_minus_flow'), '+.2f')}) dB",
                _f(upd, ".0f") + (f" + {_f(ms['flow'], '.0f')} flow" if ms.get("flow") else ""),
            ]
        )
    return _table(head, rows)


def zoo_summary_table(name: str) -> str:
    """Median and worst scene of a zoo JSON per preset (and for the flow baseline)."""
    d = _load(name)
    keys = [
        ("delta_psnr_last", "ΔPSNR last", "+.2f"),
        ("delta_psnr", "ΔPSNR mean", "+.2f"),
        ("worst_gain", "worst frame", "+.2f"),
        ("peak_kept", "peak kept", "%"),
        ("moving_error_ratio_last", "moving error ÷ static", ".2f"),
        ("static_drift_mm", "static drift, mm", ".2f"),
        ("codec_minus_flow_last", "codec − flow, last", "+.2f"),
        ("codec_minus_flow_photo_last", "codec − flow+photo, last", "+.2f"),
    ]
    head = ["method", "scenes"] + [f"{label}: median / worst" for _, label, _ in keys]
    rows = []
    for m, per in d["summary"].items():
        cells = []
        for key, _, spec in keys:
            s = per.get(key) or {}
            if s.get("median") is None:
                cells.append("—")
                continue
            fmt = _pct if spec == "%" else (lambda v, spec=spec: _f(v, spec))
            cells.append(f"{fmt(s['median'])} / {fmt(s['worst'])} ({s['worst_scene']})")
        label = {"flow": "flow (DIS, light)", "flow+photo": "flow+photo (DIS, light + refinement)"}.get(m, m)
        rows.append([label, str((per.get("delta_psnr_last") or {}).get("scenes", 0))] + cells)
    return _table(head, rows)


def zoo_rule_table(name: str) -> str:
    """The zoo rule of a ``benchmarks/zoo_rule.py`` JSON: per scene the candidate's and the reference's figure (means
    over the seeds), their difference and the paired seed noise, sorted by the difference; then the median and the
    worst scene with the verdict."""
    d = _load(name)
    rule = d["rule"]
    c, r = d["candidate"], d["reference"]
    head = ["scene", c, r, "difference", "noise (paired)", "seeds"]
    rows = [
        [n, _f(v["candidate"], "+.2f"), _f(v["reference"], "+.2f"), _f(v["delta"], "+.2f"), _f(v["noise"], ".2f")]
        + [",".join(str(k) for k in v["seeds"])]
        for n, v in sorted(rule["per_scene"].items(), key=lambda kv: kv[1]["delta"])
    ]
    m, w = rule["median"], rule["worst"]
    rows.append(["**median**", _f(m["candidate"], "+.2f"), _f(m["reference"], "+.2f")])
    rows[-1] += [
        _f(m["candidate"] - m["reference"], "+.2f"),
        _f(m["noise"], ".2f"),
        "passes" if m["passes"] else "fails",
    ]
    rows.append(
        [
            "**worst**",
            f"{_f(w['candidate'], '+.2f')} ({w['candidate_scene']})",
            f"{_f(w['reference'], '+.2f')} ({w['reference_scene']})",
            _f(w["candidate"] - w["reference"], "+.2f"),
            _f(w["noise"], ".2f"),
            "passes" if w["passes"] else "fails",
        ]
    )
    return _table(head, rows)


def zoo_noise_table(name: str) -> str:
    """The zoo's own noise, per method of a zoo JSON: the spread (largest - smallest) of the ΔPSNR over the copies of
    one scene in other units (``dome8``, ``dome8-mm``, ``dome8-km``: the same pictures, so every difference between
    them is floating-point rounding that the update's discrete choices amplify), at the last frame and over the GOP."""
    d = _load(name)
    groups: dict = {}
    for sc in d["scenes"]:
        groups.setdefault(sc["scene"].removesuffix("-mm").removesuffix("-km"), []).append(sc)
    copies = [g for g in groups.values() if len(g) > 1]
    head = ["method"] + [f"{g[0]['scene']} ×{len(g)}: spread last / mean" for g in copies]
    rows = []
    labels = [r["label"] for r in copies[0][0]["rows"] if r.get("delta_psnr_last") is not None] if copies else []
    for label in labels:
        cells = []
        for g in copies:
            vals = [(r["delta_psnr_last"], r["delta_psnr"]) for sc in g for r in sc["rows"] if r["label"] == label]
            last, mean = [v[0] for v in vals], [v[1] for v in vals]
            spread = f"{max(last) - min(last):.2f} / {max(mean) - min(mean):.2f} dB"
            cells.append(spread if len(vals) == len(g) else "—")
        rows.append([label] + cells)
    return _table(head, rows)


TABLES = {
    # NAME: (function, JSON file under benchmarks/results)
}
"""README block name -> (table function, results file)."""


def _register():
    for scene in ("panoptic-like", "n3dv-like", "tiny"):
        for kind, fn, fname in (
            ("quality", quality_table, f"bench_{scene}_cpu_quality.json"),
            ("sweep", sweep_table, f"sweep_{scene}_cpu_quality.json"),
            ("ladder", ladder_table, f"loss_ladder_{scene}.json"),
        ):
            TABLES[f"{kind}:{scene}"] = (fn, fname)
        for card in ("H100_80GB_HBM3", "H200"):
            TABLES[f"gpu:{scene}:{card}"] = (gpu_bench_table, f"bench_{scene}_{card}.json")
            TABLES[f"quality-gpu:{scene}:{card}"] = (quality_table, f"bench_{scene}_{card}.json")
            TABLES[f"gpu-process:{scene}:{card}"] = (gpu_bench_table, f"bench_{scene}_process_{card}.json")
    for card in ("H100_80GB_HBM3", "H200"):
        TABLES[f"motion:{card}"] = (motion_table, f"motion_{card}.json")
        TABLES[f"render:{card}"] = (render_table, f"render_{card}.json")
    TABLES["decode:H100_host_16cpu"] = (decode_table, "decode_H100_host_16cpu.json")
    TABLES["targets"] = (targets_table, "bench_tiny_cpu_quality.json")
    TABLES["default"] = (default_table, "bench_tiny_cpu_quality.json")
    TABLES["keyframe-example"] = (keyframe_example_table, "keyframe_example_cpu.json")
    TABLES["ladder-zoo"] = (zoo_ladder_table, "loss_ladder_zoo_dome8.json")
    TABLES["ladder-vectors"] = (zoo_ladder_table, "loss_ladder_vectors_zoo_dome8.json")
    TABLES["ladder-clean"] = (zoo_ladder_table, "loss_ladder_clean_zoo_dome8.json")
    TABLES["sweep:tiny-mv-refine"] = (sweep_table, "sweep_tiny_cpu_quality_mv_refine.json")
    for kind, fn in (("zoo", zoo_table), ("zoo-summary", zoo_summary_table), ("zoo-scenes", zoo_scenes_table)):
        TABLES[kind] = (fn, "zoo_cpu_quality.json")
    TABLES["zoo-summary-crf14"] = (zoo_summary_table, "zoo_cpu_quality_crf14.json")
    TABLES["zoo-summary-heavy"] = (zoo_summary_table, "zoo_cpu_quality_variant_heavy.json")
    TABLES["zoo-summary-track"] = (zoo_summary_table, "zoo_cpu_quality_variant_track.json")
    TABLES["zoo-summary-track-few"] = (zoo_summary_table, "zoo_cpu_quality_variant_track_few_unseen.json")
    TABLES["zoo-summary-track-few-domes"] = (zoo_summary_table, "zoo_cpu_quality_variant_track_few_unseen_domes.json")
    TABLES["zoo-summary-large"] = (zoo_summary_table, "zoo_cpu_quality_large.json")
    TABLES["zoo-noise"] = (zoo_noise_table, "zoo_cpu_quality.json")
    TABLES["zoo-rule-tracker"] = (zoo_rule_table, "zoo_rule_medium_track_vs_medium.json")
    TABLES["zoo-rule-heavy"] = (zoo_rule_table, "zoo_rule_track_stride1_vs_medium.json")
    TABLES["zoo-rule-tracker-last"] = (zoo_rule_table, "zoo_rule_medium_track_vs_medium_last.json")
    TABLES["zoo-summary-track-large"] = (zoo_summary_table, "zoo_cpu_quality_large_medium_track.json")
    TABLES["zoo-summary-track-long-dense"] = (zoo_summary_table, "zoo_cpu_quality_variant_track_long_dense.json")
    TABLES["zoo-noise-heavy"] = (zoo_noise_table, "zoo_cpu_quality_variant_heavy.json")


_register()
BLOCK = re.compile(
    r"(<!-- BEGIN generated: (?P<name>[^ ]+) -->\n)(?P<body>.*?)(<!-- END generated: (?P=name) -->)", re.S
)


def render(text: str, where: str = "README.md") -> tuple[str, list[str]]:
    """``text`` (of the file ``where``) with every generated block rebuilt; and the names of blocks whose JSON is
    missing."""
    missing = []

    def sub(m):
        name = m.group("name")
        if name not in TABLES:
            raise ValueError(f"{where}: unknown generated block {name!r}; known: {', '.join(sorted(TABLES))}")
        fn, fname = TABLES[name]
        if not os.path.isfile(os.path.join(RESULTS, fname)):
            missing.append(name)
            return m.group(0)
        return m.group(1) + fn(fname) + "\n" + m.group(4)

    return BLOCK.sub(sub, text), missing


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--check", action="store_true", help="exit 1 when a file's tables differ from the JSON (nothing written)"
    )
    args = p.parse_args(argv)
    status = 0
    for path in FILES:
        rel = os.path.relpath(path, ROOT)
        with open(path, encoding="utf-8") as f:
            text = f.read()
        new, missing = render(text, rel)
        for name in missing:
            print(f"readme_tables: {TABLES[name][1]} is missing: block {name} of {rel} left as it is", file=sys.stderr)
        if args.check:
            if missing:
                print(f"readme_tables: {rel} has blocks without their JSON: " + ", ".join(missing), file=sys.stderr)
                status = 1
            elif new != text:
                changed = [m.group("name") for m in BLOCK.finditer(text) if m.group(0) not in new]
                print(
                    f"readme_tables: {rel} is out of date in {', '.join(changed) or 'some block'}; run python "
                    "benchmarks/readme_tables.py",
                    file=sys.stderr,
                )
                status = 1
            continue
        if new != text:
            with open(path, "w", encoding="utf-8") as f:
                f.write(new)
            print(f"readme_tables: {rel} updated")
    return status


if __name__ == "__main__":
    sys.exit(main())
