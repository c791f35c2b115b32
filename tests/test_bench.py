"""The plots of a run and a benchmark, the JSON/CSV writers, and the ``--quick`` benchmark end to end."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from codgs_warp import viz
from codgs_warp.cli.run import summary_table
from codgs_warp.outputs import write_frames_csv, write_json


def _metrics_dict(T=6):
    kinds = ["I"] + ["P"] * (T - 1)
    base = 30.0 - np.arange(T) * 0.5
    methods = {}
    for name, gain in (("codec", 0.2), ("static", 0.0), ("oracle", 0.4)):
        methods[name] = {
            "psnr": list(base + gain * np.arange(T)),
            "ssim": list(0.9 - 0.01 * np.arange(T) + 0.002 * gain * np.arange(T)),
            "motion_error_mm": [0.0] + [1.0] * (T - 1),
            "ms": {"decode": [1.0] * T, "render": [2.0] * T, "end_to_end": [3.0] * T},
            "skipped_frames": [2] if name == "codec" else [],
            "summary": {
                "psnr_mean_p": 29.0,
                "psnr_last": float(base[-1]),
                "delta_psnr_last_vs_static": gain * (T - 1),
                "oracle_gain_share_last": gain / 0.4,
                "psnr_end_gop": float(base[-1]),
                "delta_psnr_end_gop_vs_static": gain * (T - 1),
                "oracle_gain_share_end_gop": gain / 0.4,
            },
        }
    methods["codec"]["psnr"][3] = None  # a frame without reference shows as a gap, not a crash
    return {"frames": T, "kinds": kinds, "frame_indices": list(range(T)), "methods": methods, "dataset": "unit"}


def test_plot_gop_axes_and_deltas():
    m = _metrics_dict()
    fig = viz.plot_gop(m)
    axes = fig.get_axes()
    assert len(axes) == 4  # PSNR, dPSNR, SSIM, dSSIM
    # the delta-PSNR axis: codec over static is gain * frame index (the None gap excluded)
    dpsnr = axes[1]
    line = [ln for ln in dpsnr.get_lines() if ln.get_label().startswith("codec")][0]
    y = np.asarray(line.get_ydata(), dtype=float)
    assert y[5] == pytest.approx(1.0) and math.isnan(y[3])
    fig2 = viz.plot_gop({"methods": {"codec": m["methods"]["codec"]}})
    assert len(fig2.get_axes()) == 2  # no static: raw values only
    with pytest.raises(ValueError, match="no method"):
        viz.plot_gop({"methods": {}})


def test_pareto_front_and_plot(tmp_path):
    ms = [10.0, 12.0, 11.0, 20.0, float("nan")]
    q = [20.0, 22.0, 19.0, 22.5, 30.0]
    # 11 ms / 19 dB is dominated by 10 ms / 20 dB; NaN never on the front
    assert viz.pareto_front(ms, q) == [0, 1, 3]
    rows = [
        {"label": f"r{i}", "end_to_end_ms": a, "psnr": b, "group": "preset"}
        for i, (a, b) in enumerate(zip(ms[:4], q[:4]))
    ]
    fig = viz.plot_pareto({"rows": rows, "scene": "unit"})
    path = tmp_path / "p.png"
    viz.save_figure(fig, path)
    assert path.stat().st_size > 1000 and path.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="no row"):
        viz.plot_pareto([{"label": "x"}])


def test_json_and_csv_writers(tmp_path):
    m = _metrics_dict(4)
    m["methods"]["codec"]["psnr"][1] = float("inf")
    write_json(m, tmp_path / "m.json")
    back = json.loads((tmp_path / "m.json").read_text())  # strict JSON: inf/nan written as null
    assert back["methods"]["codec"]["psnr"][1] is None
    write_frames_csv(back, tmp_path / "f.csv")
    rows = list(csv.DictReader(open(tmp_path / "f.csv")))
    assert len(rows) == 4 * 3
    r = [r for r in rows if r["method"] == "codec" and r["frame"] == "2"][0]
    assert r["kind"] == "P" and r["skipped"] == "1" and float(r["end_to_end_ms"]) == 3.0
    assert [r["psnr"] for r in rows if r["method"] == "codec" and r["frame"] == "1"] == [""]
    table = summary_table(back)
    assert "codec" in table and "+0.60" in table and "50%" in table


def test_presets_list_keeps_list_values_whole():
    # --presets is a comma list of specs, and a knob's list value has commas of its own: only commas outside brackets
    # separate specs; blanks are dropped
    from codgs_warp.cli.bench import split_presets
    from codgs_warp.config import UpdateConfig

    specs = split_presets("medium, medium:scales=[0.05,0.025];photo_stride=1 ,,light")
    assert specs == ["medium", "medium:scales=[0.05,0.025];photo_stride=1", "light"]
    assert UpdateConfig.from_spec(specs[1]).voxels.scales == (0.05, 0.025)
    assert split_presets("none") == ["none"] and split_presets("") == []


def test_sweep_configs_vary_one_knob_each():
    from codgs_warp.benchmark import _ANCHORED_ONLY, SWEEP_KNOBS, sweep_configs
    from codgs_warp.config import UpdateConfig

    base = UpdateConfig.preset("medium")
    out = sweep_configs(base)
    knobs = {g.split(":", 1)[1] for g, _, _ in out}
    assert knobs == set(SWEEP_KNOBS)
    fields = list(base.flat())
    leave_anchor = {"anchor", "rule", "refine_passes", *_ANCHORED_ONLY}
    for group, label, cfg in out:
        knob = group.split(":", 1)[1]
        changed = {f for f in fields if cfg.flat()[f] != base.flat()[f]}
        assert knob in changed, label  # the swept knob differs (the base is not repeated)
        if knob in ("anchor", "fit"):  # leaving the anchored update resets what needs it
            assert changed <= leave_anchor | {knob} and cfg.lift.anchor == "previous", (label, changed)
        elif knob == "robust_k":
            assert changed <= {"robust_k", "refine_passes"}, (label, changed)
        elif knob == "index_by":
            assert changed <= {"index_by", "rule"}, (label, changed)
        elif knob.startswith("photo_") and base.photo.iterations == 0:  # a refinement knob turns the refinement on
            assert changed <= {knob, "photo_iterations"} and cfg.photo.iterations != 0, (label, changed)
        elif knob.startswith("track_") and base.track.iterations == 0:  # a tracker knob turns the tracker on
            assert changed <= {knob, "track_iterations", "photo_iterations"} and cfg.track.iterations > 0, label
        elif knob == "mv_refine_window" and base.anchored.mv_refine == 0:  # the window turns the vector refinement on
            assert changed == {knob, "mv_refine"} and cfg.anchored.mv_refine > 0, (label, changed)
        else:
            assert changed == {knob}, (label, changed)


def test_every_knob_is_swept_or_said_why_not():
    # a new knob of UpdateConfig enters the sweep (its values in SWEEP_VALUES) or NOT_SWEPT with its reason; the
    # sweep's names are the flat knob names, and --sweep's help lists them all
    from codgs_warp.benchmark import NOT_SWEPT, SWEEP_KNOBS, SWEEP_VALUES
    from codgs_warp.cli.bench import sweep_knobs_help
    from codgs_warp.config import FLAT

    assert tuple(SWEEP_VALUES) == SWEEP_KNOBS
    assert not set(SWEEP_KNOBS) & set(NOT_SWEPT)
    assert set(SWEEP_KNOBS) | set(NOT_SWEPT) == set(FLAT), sorted(set(FLAT) ^ (set(SWEEP_KNOBS) | set(NOT_SWEPT)))
    listed = " ".join(sweep_knobs_help().split())
    assert all(k in listed for k in SWEEP_KNOBS)


def test_quick_bench_smoke(tmp_path, monkeypatch, capsys):
    """`python -m codgs_warp.bench --quick`: the tiny scene on the CPU, real pipeline, JSON + PNG + table."""
    monkeypatch.setenv("CODGS_WARP_CACHE", str(tmp_path / "cache"))
    from codgs_warp.bench import main

    path = tmp_path / "bench" / "quick.json"
    rc = main(["--quick", "--json", str(path)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    b = json.loads(path.read_text())
    assert b["scene"] == "tiny" and b["device"] == "cpu" and b["p_frames"] == b["frames"] - 1
    assert {"versions", "card", "commit"} <= set(b) and b["versions"]["warp"]
    rows = {r["label"]: r for r in b["rows"]}
    assert {"static", "oracle", "light", "medium"} <= set(rows) and any(k.startswith("flow") for k in rows)
    assert rows["static"]["delta_psnr"] == pytest.approx(0.0) and rows["oracle"]["oracle_share"] == pytest.approx(1.0)
    assert rows["oracle"]["motion_error_mm"] == pytest.approx(0.0, abs=1e-3)
    assert rows["oracle"]["displacement_recovered"] == pytest.approx(1.0) and rows["static"][
        "displacement_recovered"
    ] == pytest.approx(0.0)
    # the frozen keyframe: no drift
    assert rows["static"]["motion_error_kinds_mm"]["static"] == pytest.approx(0.0, abs=1e-6)
    for name in ("light", "medium"):
        r = rows[name]
        assert set(r["ms"]) >= {"decode", "depth", "lift", "voxels", "kabsch", "update", "render", "end_to_end"}
        assert r["end_to_end_ms"] > 0 and r["throughput_fps"] > 0
        assert math.isfinite(r["psnr"]) and 0 < r["ssim"] <= 1 and r["delta_psnr"] is not None and "oracle_share" in r
        assert r["config"]["scales"]
    flow = [r for k, r in rows.items() if k.startswith("flow")][0]
    assert flow["ms"]["flow"] > 0
    assert path.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    assert "PSNR" in out.out and "light" in out.out


def test_bench_refuses_unknown_names(capsys):
    from codgs_warp.bench import main

    for argv, what in (
        (["--quick", "--sweep", "colour"], "unknown sweep knob"),
        (["--quick", "--presets", "ultra"], "unknown preset"),
        (["--scene", "moon"], "unknown scene"),
    ):
        assert main(argv) == 2
        assert what in capsys.readouterr().err


def test_plot_gop_keeps_a_far_oracle_off_the_axes():
    m = _metrics_dict()
    m["methods"]["oracle"]["psnr"] = [58.9] * 6  # a pixel-exact oracle, 30 dB above the rest
    fig = viz.plot_gop(m)
    psnr_ax, dpsnr_ax = fig.get_axes()[0], fig.get_axes()[1]
    for ax in (psnr_ax, dpsnr_ax):
        assert not [ln for ln in ax.get_lines() if ln.get_label().startswith("oracle")]
        assert any("off the axis" in t.get_text() for t in ax.texts)
    # SSIM of the oracle is close to the others here: drawn
    assert [ln for ln in fig.get_axes()[2].get_lines() if ln.get_label().startswith("oracle")]
