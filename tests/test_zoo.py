"""The scene zoo (codgs_warp.zoo): every entry builds, its ground truth is what the entry claims, and ``bench --zoo``
writes its JSON."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from codgs_warp.synth import make_scene
from codgs_warp.zoo import ZOO, ZOO_METRICS, part_image_motion_px

AXES = {
    "dome",
    "forward",
    "cameras:6",
    "cameras:31",
    "photographic",
    "smooth",
    "rigid",
    "articulated",
    "arm",
    "cloth",
    "fast",
    "entering",
    "exposure",
    "units:mm",
    "units:m",
    "units:km",
    "gop:16",
    "gop:300",
    "large",
}
"""What the zoo spans together (issue 20, item 7)."""


@pytest.fixture(scope="module")
def scenes():
    return {name: make_scene(e.synth, seed=e.seed) for name, e in ZOO.items()}


def test_the_zoo_spans_every_axis_and_stays_small(scenes):
    assert len(ZOO) >= 8
    covered = {c for e in ZOO.values() for c in e.covers}
    assert AXES <= covered, f"not covered: {sorted(AXES - covered)}"
    counts = sorted(s.rig.count for s in scenes.values())
    assert counts[0] == 6 and counts[-1] == 31
    assert {e.tier for e in ZOO.values()} == {"small", "large"}
    assert {e.synth.scene for e in ZOO.values()} == {"dome", "room"}
    assert {e.synth.textures for e in ZOO.values()} == {"photographic", "smooth"}
    assert {e.frames for e in ZOO.values()} >= {16, 300}
    for name, s in scenes.items():
        e = ZOO[name]
        assert e.name == name and e.synth.name.startswith(
            "zoo-"
        )  # the zoo's datasets never replace the bench's in the cache
        assert s.test_indices and s.train_indices
        if e.tier == "large":  # test_large_scenes_look_like_real_use
            continue
        assert s.num_gaussians <= 8_200, name
        assert s.rig.width * s.rig.height <= 256 * 192, name
        if e.frames > 100:
            assert (s.rig.width, s.rig.height, s.rig.count) == (160, 96, 6)
        for kind in ("static", "rigid", "articulated"):
            assert s.kind_mask(kind).any(), (name, kind)


def test_large_scenes_look_like_real_use(scenes):
    # issue 31, item 7: at least a dome, a forward-facing rig and a rig with one fast part at the size users stream
    # (>= 480x270, >= 30k Gaussians, about 10 cameras), each of them short enough to stream on a 2-core CPU
    large = {n: e for n, e in ZOO.items() if e.tier == "large"}
    assert len(large) >= 3
    assert {e.synth.scene for e in large.values()} == {"dome", "room"}
    assert any(e.fast_part for e in large.values())
    for name, e in large.items():
        s = scenes[name]
        assert s.rig.width >= 480 and s.rig.height >= 270, name
        assert abs(s.num_gaussians - e.synth.num_gaussians) <= 0.03 * e.synth.num_gaussians, name
        assert s.num_gaussians >= 0.97 * 30_000, name  # the build lands within 3 % of the target count
        assert 8 <= s.rig.count <= 12 and len(s.train_indices) >= 8, name
        assert 12 <= e.frames <= 16 and e.quick_frames < e.frames, name
        assert e.cpu_s is not None and e.cpu_s > 0, name  # measured: what the jobs are ordered by
        for kind in ("static", "rigid", "articulated"):
            assert s.kind_mask(kind).any(), (name, kind)
        if e.fast_part:
            px = np.nanmax(part_image_motion_px(s, e.fast_part, frames=e.frames), axis=1)
            assert np.all(px > 10.0), (name, px)  # every frame step, in the fastest train view
    slow = part_image_motion_px(scenes["dome10-large"], "slider", frames=12)
    assert np.nanmax(slow) < 3.0  # the base scene's crate is an ordinary one


def test_entering_object_is_outside_every_view_until_it_enters(scenes):
    for name in ("dome8", "room10-arm", "dome10-large", "room10-large"):
        s, e = scenes[name], ZOO[name]
        ball = s.part_mask("thrown_ball")
        # the ball's splats, to 3 sigma
        reach = np.linalg.norm(s.local_means[ball], axis=1).max() + 3.0 * s.scales[ball].max()
        centre = [s.state(t)[0][ball].mean(0, keepdims=True) for t in range(e.frames)]
        seen = [bool(s.in_frustum(c, radius=reach).any()) for c in centre]
        first = seen.index(True)
        assert 0 < first == e.synth.enter_frame < e.frames - 4, (name, first)


def test_fast_part_moves_more_than_10_px_per_frame(scenes):
    e = ZOO["dome8-fast"]
    px = part_image_motion_px(scenes["dome8-fast"], e.fast_part, frames=e.frames)
    per_frame = np.nanmax(px, axis=1)  # the fastest train view of each frame step
    assert np.all(per_frame > 10.0), per_frame
    slow = part_image_motion_px(scenes["dome8"], e.fast_part, frames=e.frames)
    assert np.nanmax(slow) < 3.0  # the same part in the base scene is an ordinary one
    # the speed-up is in time only: frame 0 is the base scene's, frame t the base scene's frame 15 t for that part
    m = scenes["dome8"].part_mask("slider")
    assert np.array_equal(scenes["dome8-fast"].state(0)[0], scenes["dome8"].state(0)[0])
    np.testing.assert_allclose(scenes["dome8-fast"].state(2)[0][m], scenes["dome8"].state(30)[0][m], atol=1e-5)


def test_mm_and_km_entries_are_the_same_scene_scaled(scenes):
    base = scenes["dome8"]
    for name, s in (("dome8-mm", 1e-3), ("dome8-km", 1e3)):
        sc = scenes[name]
        assert ZOO[name].scaled_from == "dome8" and sc.preset.length_scale == s
        assert sc.num_gaussians == base.num_gaussians
        np.testing.assert_array_equal(sc.colors, base.colors)
        np.testing.assert_array_equal(sc.opacities, base.opacities)
        np.testing.assert_allclose(sc.scales, base.scales * s, rtol=1e-6)
        np.testing.assert_array_equal(sc.rig.Ks, base.rig.Ks)
        np.testing.assert_array_equal(sc.rig.viewmats[:, :3, :3], base.rig.viewmats[:, :3, :3])
        np.testing.assert_allclose(sc.rig.viewmats[:, :3, 3], base.rig.viewmats[:, :3, 3] * s, rtol=1e-12)
        for t in (0, 7, 15):
            (m0, q0), (m1, q1) = base.state(t), sc.state(t)
            np.testing.assert_allclose(m1, m0 * np.float32(s), rtol=1e-5, atol=1e-6 * s)
            np.testing.assert_array_equal(q1, q0)


def test_mm_and_km_entries_render_the_same_pictures(scenes):
    from codgs_warp.rendering import DEFAULT_NEAR, Rasterizer

    cams = [0, 3]
    out = {}
    for name in ("dome8", "dome8-mm", "dome8-km"):
        s = scenes[name]
        raster = Rasterizer("cpu", near=DEFAULT_NEAR * s.preset.length_scale)
        buf = raster.render(s.gaussians_at(9, "cpu"), s.rig.subset(cams), mode="rgb")
        out[name] = buf.rgb.numpy()
    for name in ("dome8-mm", "dome8-km"):
        assert np.abs(out[name] - out["dome8"]).mean() < 2e-4, name


def test_smooth_textures_keep_the_geometry():
    from codgs_warp.zoo import _dome

    photo = make_scene(_dome("t", 6, gaussians=2_000))
    smooth = make_scene(_dome("t", 6, gaussians=2_000, textures="smooth"))
    np.testing.assert_array_equal(smooth.local_means, photo.local_means)
    np.testing.assert_array_equal(smooth.rig.viewmats, photo.rig.viewmats)

    def grad(s):  # colour difference between nearest neighbours on the floor: edges and detail
        m = s.part_mask("floor")
        p, c = s.local_means[m][:400], s.colors[m][:400]
        d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p)) * 1e9
        return float(np.abs(c - c[d.argmin(1)]).mean())

    assert grad(smooth) < 0.3 * grad(photo)


def test_exposure_dims_the_train_pictures_only(tmp_path):
    import cv2

    from codgs_warp.synth import write_dataset
    from codgs_warp.synth.presets import Exposure

    p = replace(
        ZOO["dome8-dim"].synth,
        name="zoo-test-dim",
        width=64,
        height=40,
        focal=47.2,
        num_gaussians=1_500,
        exposure=Exposure(gain=0.8, bias=0.0, ramp_frames=2),
    )
    out = write_dataset(
        tmp_path / "dim", preset=p, frames=3, gop=None, device="cpu", images=True, noise=0.0, progress=False
    )
    s = make_scene(p)

    def mean(cam, t):
        return cv2.imread(os.path.join(out, "ims", str(cam), f"{t:06d}.jpg")).astype(np.float64).mean()

    for c in s.train_indices[:3]:
        assert abs(mean(c, 2) / mean(c, 0) - 0.8) < 0.03  # mostly static content: the picture is 20 % darker
        assert abs(mean(c, 1) / mean(c, 0) - 0.9) < 0.03  # half way along the ramp
    for c in s.test_indices:  # the held-out views keep the light of frame 0
        ref = [
            cv2.imread(os.path.join(out, "gt_images", str(c), f"{t:06d}.png")).astype(np.float64).mean() for t in (0, 2)
        ]
        assert abs(ref[1] / ref[0] - 1.0) < 0.03
    with open(os.path.join(out, "dataset.json")) as f:
        assert json.load(f)["synth_preset"]["exposure"]["gain"] == 0.8


def test_bench_zoo_quick_writes_the_json(tmp_path):
    from codgs_warp.cli import main
    from codgs_warp.zoo import zoo_rule

    path = str(tmp_path / "zoo.json")
    argv = [
        "bench",
        "--zoo",
        "--quick",
        "--zoo-scenes",
        "tiny-300",
        "--presets",
        "light,medium",
    ]  # the default seeds: 0, 1
    assert main([*argv, "--json", path]) == 0
    with open(path) as f:
        d = json.load(f)
    assert d["complete"] and d["quick"] and d["presets"] == ["light", "medium"] and d["device"] == "cpu"
    assert d["seeds"] == [0, 1] and d["reference"] == "medium"
    assert [(sc["scene"], sc["seed"]) for sc in d["scenes"]] == [("tiny-300", 0), ("tiny-300", 1)]
    for sc in d["scenes"]:
        assert sc["frames"] == ZOO["tiny-300"].quick_frames and sc["p_frames"] == sc["frames"] - 1
    sc = d["scenes"][0]
    by = {r["label"]: r for r in sc["rows"]}
    assert {"static", "oracle", "flow (DIS, light)", "light", "medium"} <= set(by)
    for label in ("medium", "flow (DIS, light)"):
        z = by[label]["zoo"]
        for key in ZOO_METRICS:
            assert key in z, (label, key)
        assert len(z["delta_psnr_per_frame"]) == sc["p_frames"]
        assert z["delta_psnr_last"] == pytest.approx(by[label]["delta_psnr_last"])
        assert z["worst_gain"] <= z["delta_psnr"] <= z["peak_gain"]
        assert z["static_drift_mm"] is not None and z["moving_error_ratio_last"] is not None
    m = by["medium"]["zoo"]
    assert m["codec_minus_flow_last"] == pytest.approx(
        m["delta_psnr_last"] - by["flow (DIS, light)"]["zoo"]["delta_psnr_last"]
    )
    assert by["medium"]["ms"].get("lift") is not None  # ms per stage
    # the seeds are other scenes (other pictures: other figures), the summary their mean and spread
    gains = [next(r for r in s["rows"] if r["label"] == "medium")["zoo"]["delta_psnr"] for s in d["scenes"]]
    assert gains[0] != gains[1]
    s = d["summary"]["medium"]["delta_psnr"]
    assert s["median"] == s["worst"] == pytest.approx(np.mean(gains)) and s["worst_scene"] == "tiny-300"
    assert s["seeds"] == 2 and s["seed_spread"]["worst"] == pytest.approx(abs(gains[0] - gains[1]))
    assert "flow" in d["summary"]
    assert d["zoo_rule"]["light"] == json.loads(json.dumps(zoo_rule(d["scenes"], "light", "medium")))
    assert d["zoo_rule"]["light"]["noise_measured"] and d["zoo_rule"]["light"]["passes"] in (True, False)


def test_unknown_zoo_scene_is_refused():
    from codgs_warp.zoo import ZOO, run_zoo, zoo_scene

    assert zoo_scene("dome31") is ZOO["dome31"]  # the benchmarks' zoo:NAME
    with pytest.raises(ValueError, match="nosuch.*dome8"):
        zoo_scene("nosuch")

    with pytest.raises(ValueError, match="nosuch"):
        run_zoo("nosuch", progress=False)
    with pytest.raises(ValueError, match="preset"):
        run_zoo("dome8", presets=("nosuch",), progress=False)
    with pytest.raises(ValueError, match="jobs"):
        run_zoo("dome8", jobs=0, progress=False)
    with pytest.raises(ValueError, match="crf"):
        run_zoo("dome8", crf=60, progress=False)


def test_zoo_crf_streams_datasets_of_their_own():
    # --zoo-crf: every scene's videos at another x264 CRF, in a cached dataset of its own (the default one untouched)
    # that records the CRF it was written with (at CRF 40 the keyframe fails the stream's alignment check: the
    # decoded frame 0 is too coarse to vouch for it)
    from codgs_warp.io import user_cache_dir
    from codgs_warp.zoo import run_zoo

    d = run_zoo("tiny-300", presets=("medium",), quick=True, crf=30, progress=False)
    assert d["crf"] == 30 and d["complete"]
    e = ZOO["tiny-300"]
    name = f"{e.synth.name}-f{e.quick_frames}-g{e.gop or 0}-s{e.seed}-crf30"
    with open(os.path.join(user_cache_dir(), name, "dataset.json")) as f:
        assert json.load(f)["crf"] == 30


def _entry(scene, seed, gains, *, with_seed=True):
    """A (scene, seed) entry of a zoo JSON with one row per preset: {label: GOP-mean ΔPSNR}."""
    rows = [
        {"label": label, "method": "codec", "group": "preset", "zoo": {"delta_psnr": g, "delta_psnr_last": g - 1.0}}
        for label, g in gains.items()
    ]
    return {"scene": scene, "rows": rows, **({"seed": seed} if with_seed else {})}


def test_zoo_rule_tolerates_the_seed_noise_and_no_more():
    from codgs_warp.zoo import zoo_rule, zoo_summary

    # three scenes x two seeds; the reference's seed spread is 0.2 dB on every scene
    ref = {"a": (3.0, 3.2), "b": (2.0, 2.2), "c": (1.0, 1.2)}

    def zoo(cand):
        return [_entry(s, k, {"ref": ref[s][k], "cand": cand[s][k]}) for s in ref for k in (0, 1)]

    def shifted(d0, d1):  # the candidate d0 dB off the reference on seed 0, d1 on seed 1, on every scene
        return zoo({s: (v[0] + d0, v[1] + d1) for s, v in ref.items()})

    same = zoo({s: (v[1], v[0]) for s, v in ref.items()})  # the same figures, seeds swapped
    for noise in ("paired", "seeds"):
        rule = zoo_rule(same, "cand", "ref", noise=noise)
        assert rule["passes"] and rule["noise_measured"] and rule["scenes"] == 3 and rule["seeds"] == 2
        assert rule["median"]["candidate"] == pytest.approx(2.1) and rule["worst"]["candidate_scene"] == "c"
    a = zoo_rule(same, "cand", "ref")["per_scene"]["a"]
    assert a["delta"] == pytest.approx(0.0) and a["noise_seeds"] == pytest.approx(0.2)
    assert a["noise_paired"] == a["noise"] == pytest.approx(0.4)  # the paired differences: +0.2 and -0.2
    # 0.15 dB lower on every seed: within the presets' own spreads (0.2), beyond the paired noise (0)
    assert zoo_rule(shifted(-0.15, -0.15), "cand", "ref", noise="seeds")["passes"]
    assert zoo_rule(shifted(-0.15, -0.15), "cand", "ref")["passes"] is False
    # 0.1 dB lower on average, seeds 0.3 dB apart: within the paired noise; 0.3 dB lower: beyond both
    assert zoo_rule(shifted(0.05, -0.25), "cand", "ref")["passes"]
    for noise in ("paired", "seeds"):
        low = zoo_rule(shifted(-0.3, -0.3), "cand", "ref", noise=noise)
        assert low["passes"] is False and not low["median"]["passes"] and not low["worst"]["passes"]
    # a better median cannot buy a worse worst scene
    t = zoo_rule(zoo({"a": (5.0, 5.2), "b": (4.0, 4.2), "c": (0.5, 0.7)}), "cand", "ref", noise="seeds")
    assert t["median"]["passes"] and not t["worst"]["passes"] and t["passes"] is False
    # the summary takes the mean over the seeds per scene and reports their spread
    s = zoo_summary(same, ["ref"])["ref"]["delta_psnr"]
    assert s["median"] == pytest.approx(2.1) and s["worst"] == pytest.approx(1.1) and s["worst_scene"] == "c"
    assert s["scenes"] == 3 and s["seeds"] == 2 and s["seed_spread"]["median"] == pytest.approx(0.2)
    # a noisy scene widens its own tolerance only
    n = zoo_rule(zoo({"a": (2.0, 3.4), "b": (2.0, 2.2), "c": (1.0, 1.2)}), "cand", "ref", noise="seeds")
    assert n["per_scene"]["a"]["noise"] == pytest.approx(1.4) and n["median"]["noise"] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="noise"):
        zoo_rule(same, "cand", "ref", noise="none")


def test_zoo_rule_reads_a_json_written_before_the_seeds():
    from codgs_warp.zoo import format_zoo_table, zoo_rule, zoo_seed_values, zoo_summary

    old = [_entry("a", None, {"ref": 2.0, "cand": 1.9}, with_seed=False), _entry("b", None, {"ref": 1.0, "cand": 1.2})]
    old[1].pop("seed")
    assert zoo_seed_values(old, "ref") == {"a": {0: 2.0}, "b": {0: 1.0}}  # no seed: seed 0
    rule = zoo_rule(old, "cand", "ref")
    assert rule["seeds"] == 1 and not rule["noise_measured"]  # one seed: no tolerance at all
    assert rule["median"]["noise"] == 0 and rule["median"]["candidate"] == pytest.approx(1.55)
    assert rule["passes"]  # median 1.55 >= 1.5, worst 1.2 (b) >= 1.0 (b)
    lower = [_entry("a", 0, {"ref": 2.0, "cand": 1.9}), _entry("b", 0, {"ref": 1.0, "cand": 0.99})]
    assert zoo_rule(lower, "cand", "ref")["passes"] is False  # 0.01 dB lower at the worst scene, and no noise measured
    summary = zoo_summary(old, ["ref", "cand"])
    assert summary["ref"]["delta_psnr"]["seed_spread"] is None and summary["ref"]["delta_psnr"]["seeds"] == 1
    text = format_zoo_table({"scenes": old, "summary": summary, "zoo_rule": {"cand": rule}})
    assert "cand against ref" in text and "noise not measured" in text
    # only the scenes (and seeds) that both ran count
    part = old + [_entry("c", 0, {"ref": 5.0})]
    assert zoo_rule(part, "cand", "ref")["scenes"] == 2
    assert zoo_rule(part, "nosuch", "ref")["passes"] is None


def test_seeds_and_tiers_select_the_jobs():
    from codgs_warp.zoo import run_zoo, zoo_jobs

    assert [(e.name, s) for e, s in zoo_jobs("dome8,tiny-300", "1,0")] == [
        ("dome8", 1),
        ("dome8", 0),
        ("tiny-300", 1),
        ("tiny-300", 0),
    ]
    assert [e.name for e, _ in zoo_jobs("large", None)] == [n for n, e in ZOO.items() if e.tier == "large"]
    assert len(zoo_jobs(None, (0, 1))) == 2 * len(ZOO)
    for bad in ("-1", "x", ""):
        with pytest.raises(ValueError, match="seeds"):
            zoo_jobs("dome8", bad)
    with pytest.raises(ValueError, match="reference"):
        run_zoo("dome8", presets=("light",), reference="medium", progress=False)
    # a seed is another scene: other textures and placements, the same capture geometry's design
    e = ZOO["dome8"]
    s0, s1 = make_scene(e.synth, seed=0), make_scene(e.synth, seed=1)
    assert s0.rig.count == s1.rig.count and abs(s0.num_gaussians - s1.num_gaussians) < 0.05 * s0.num_gaussians
    assert not np.array_equal(s0.colors[:100], s1.colors[:100])


def test_the_committed_zoo_json_reads_as_seed_0():
    # a zoo JSON written before the seeds (one entry per scene, no "seed") gives back its own summary
    from codgs_warp.zoo import zoo_rule, zoo_summary

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.join(root, "benchmarks", "results", "zoo_cpu_quality_crf14.json")  # a run of 2026-12, kept
    with open(path) as f:
        d = json.load(f)
    summary = zoo_summary(d["scenes"], d["presets"])
    for p in d["presets"]:
        for key in ("delta_psnr", "delta_psnr_last", "static_drift_mm"):
            old, new = d["summary"][p][key], summary[p][key]
            assert new["median"] == pytest.approx(old["median"]) and new["worst_scene"] == old["worst_scene"]
            assert new["seeds"] == 1 and new["seed_spread"] is None
    rule = zoo_rule(d["scenes"], d["presets"][1], d["presets"][0])
    assert rule["scenes"] == len(d["scenes"]) and rule["seeds"] == 1 and not rule["noise_measured"]


def test_zoo_compact_keeps_every_rows_configuration():
    # a zoo JSON is written with each label's configuration once (zoo_compact): zoo_row_config gives every row the
    # configuration it had, a row whose configuration differs from its label's first keeps its own, baselines
    # without one stay without, and the input is left as it was (exact)
    import copy

    from codgs_warp.zoo import zoo_compact, zoo_row_config

    a, b = {"lift_samples_per_block": 16}, {"lift_samples_per_block": 4}
    out = {
        "kind": "zoo",
        "scenes": [
            {"scene": "s", "seed": 0, "rows": [{"label": "static"}, {"label": "m", "config": a}]},
            {"scene": "s", "seed": 1, "rows": [{"label": "m", "config": dict(a)}, {"label": "l", "config": b}]},
            {"scene": "t", "seed": 0, "rows": [{"label": "m", "config": b}]},
        ],
    }
    before = copy.deepcopy(out)
    small = zoo_compact(out)
    assert out == before
    assert small["configs"] == {"m": a, "l": b}
    rows = [(r, o) for sc, so in zip(small["scenes"], out["scenes"]) for r, o in zip(sc["rows"], so["rows"])]
    assert [("config" in r) for r, _ in rows] == [False, False, False, False, True]
    assert all(zoo_row_config(small, r) == o.get("config") for r, o in rows)
    assert zoo_compact(small) == small  # once compact, compact again changes nothing
