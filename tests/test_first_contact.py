"""What a newcomer meets on the command line (issue 34): runs that never replace an earlier run without a word,
warnings that apply and name a command-line option, the cameras named on the console and in ``metrics.json``, the
keyframe path (the follow-up command, one frame decoded, the refits reported), and the smaller edges (a mistyped
preset, ``bench --help``, the zoo's default JSON, the GOP plot's legend). The README's own checks are in
tests/test_docs.py."""

from __future__ import annotations

import os
import re
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from codgs_warp.cli import main
from codgs_warp.cli.run import camera_notes, free_out, refit_notes, run_notes


# ---------------------------------------------------------------------------------------------- no silent overwrite
def test_an_earlier_run_is_kept_and_the_new_one_goes_to_a_numbered_sibling(tmp_path):
    out = tmp_path / "cap-medium"
    assert free_out(str(out), False) == (str(out), None)  # nothing there yet
    out.mkdir()
    assert free_out(str(out), False) == (str(out), None)  # an empty folder (or one without a run) is used as it is
    (out / "metrics.json").write_text("{}")
    new, note = free_out(str(out), False)
    assert new == f"{out}-2" and "kept" in note and f"{out}-2" in note and "--overwrite" in note
    os.makedirs(f"{out}-2")
    assert free_out(str(out), False)[0] == f"{out}-3"  # the first sibling that does not exist
    assert free_out(str(out), True) == (str(out), None)  # --overwrite: the folder as given


def test_run_has_an_overwrite_option(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "--overwrite" in capsys.readouterr().out


# ------------------------------------------------------------------------------------ warnings that apply
def test_the_flow_baseline_does_not_ask_for_the_vector_rechoice():
    # the flow's vectors are per pixel and its updater gets no pictures: medium's mv_refine (which warned on every
    # default run) is off there, the codec's configuration otherwise kept
    from codgs_warp.baselines import FlowBaseline
    from codgs_warp.config import UpdateConfig
    from tests.test_motion import make_down_rig

    cfg = UpdateConfig.preset("medium")
    assert cfg.anchored.mv_refine != 0
    st = SimpleNamespace(config=cfg, flow_photo=False, train=make_down_rig(3), device="cpu")
    b = FlowBaseline(st)
    b.build()
    assert b.updater.config.anchored.mv_refine == 0 and b.updater.config.voxels.scales_m == cfg.voxels.scales_m


# ----------------------------------------------------------------------------------------- cameras
@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """``synth --layout colmap`` of the tiny preset, 3 frames: cam00..cam05, 1774 SfM points."""
    out = tmp_path_factory.mktemp("first") / "capture"
    assert main(["synth", str(out), "--layout", "colmap", "--frames", "3", "--device", "cpu", "--quiet"]) == 0
    return out


@pytest.fixture
def without_cam00(capture, tmp_path):
    """The capture with camera cam00's video removed (its COLMAP image stays)."""
    cap = tmp_path / "cap"
    shutil.copytree(capture, cap)
    (cap / "videos" / "cam00.mp4").unlink()
    return cap


def test_a_held_out_camera_without_its_video_is_said_to_miss_its_video(without_cam00):
    from codgs_warp.io import open_dataset

    with pytest.warns(UserWarning, match="no video"):
        with pytest.raises(ValueError, match="video is missing") as e:
            open_dataset(str(without_cam00), test_cameras=["cam00"], progress=False)
    assert "neither a camera name" not in str(e.value) and "--test-cameras" in str(e.value)


def test_a_camera_left_out_is_named_with_the_reason(without_cam00):
    from codgs_warp.io import open_dataset

    with pytest.warns(UserWarning, match="no video.*add their videos named as the images") as rec:
        ds = open_dataset(str(without_cam00), progress=False)
    # a warning names what the user can do about it
    assert all("add their videos" in str(w.message) for w in rec if "no video" in str(w.message))
    assert list(ds.test.names) == ["cam01"]  # the default: the first camera with a video
    assert list(ds.left_out) == ["cam00"] and "video is missing" in ds.left_out["cam00"]


def test_the_console_names_held_out_train_and_left_out_cameras():
    m = {
        "layout": "colmap",
        "cameras": {
            "held_out": ["cam01"],
            "train": ["cam02", "cam03"],
            "left_out": {"cam00": "its video is missing (no videos/cam00.mp4)"},
            "held_out_by": "default",
        },
    }
    lines = camera_notes(m)
    assert lines[0].startswith("cameras: held out cam01 (by default the first camera with a video")
    assert "--test-cameras" in lines[0] and "train cam02, cam03 (2)" in lines[0]
    assert lines[1] == "left out: camera cam00, its video is missing (no videos/cam00.mp4)"
    assert "cameras: held out cam01" in run_notes({**m, "frames": 3, "methods": {}})


def test_metrics_name_the_cameras(capture, tmp_path):
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    ds = open_dataset(str(capture), progress=False)
    ctl = StreamController(
        ds, "medium", device="cpu", keyframes=str(capture / "model"), baselines=[], alignment_check=False, warmup=False
    )
    list(ctl.stream(1))
    cams = ctl.result.to_dict()["cameras"]
    assert cams["held_out"] == ["cam00"] and cams["train"] == [f"cam0{i}" for i in range(1, 6)]
    assert cams["left_out"] == {}


# ------------------------------------------------------------------------------------------- keyframe
def test_keyframe_help_shows_the_file_pattern_as_written(capsys):
    with pytest.raises(SystemExit):
        main(["keyframe", "--help"])
    text = capsys.readouterr().out
    assert "%%06d" not in text and "DIR/%06d.ply" in text


def test_keyframe_decodes_one_frame_of_the_originals_without_re_encoding(capture, tmp_path):
    # the COLMAP capture's own videos up to the frame asked for, undistorted / resized as the streams would be; the
    # cache of low-delay re-encodes stays empty
    from codgs_warp.io.capture import ColmapDataset
    from codgs_warp.keyframes_fit import train_pictures

    cache = tmp_path / "cache"
    ds = ColmapDataset(str(capture), gop=2, cache_dir=str(cache), progress=False)  # gop 2: the streams need it
    pics = train_pictures(ds, 1)
    assert pics.shape == (5, ds.train.height, ds.train.width, 3) and pics.dtype == np.uint8
    assert not cache.exists() or not any(files for _, _, files in os.walk(cache))
    assert pics.std() > 5  # real pictures, not black frames


def _fake_ds(names=("cam00",), frames=30):
    return SimpleNamespace(test=SimpleNamespace(count=len(names), names=list(names)), num_frames=frames)


def test_keyframe_prints_the_whole_run_command(tmp_path):
    from codgs_warp.cli.keyframe import follow_up

    kf = tmp_path / "kf"
    kf.mkdir()
    (kf / "000000.ply").write_bytes(b"")
    lines = follow_up("cap", str(kf), _fake_ds(), "colmap")
    assert lines[0].endswith(f"codgs-warp run cap --keyframes {kf} --test-cameras cam00")
    assert "--gop G" in lines[1] and "--refit-keyframes" in lines[1]
    (kf / "000015.ply").write_bytes(b"")
    lines = follow_up("cap", str(kf), _fake_ds(), "colmap")
    assert lines[0].endswith(f"codgs-warp run cap --keyframes {kf} --test-cameras cam00 --gop 15")
    assert len(lines) == 1  # frames 0 and 15 of a 30-frame stream: every I-frame has its keyframe
    assert "--test-cameras" not in follow_up("cap", str(kf), _fake_ds(), "synthetic")[0]  # the layout fixes them


def test_refits_are_reported_on_the_console():
    m = {
        "refits": [
            {
                "frame": 15,
                "iterations": 200,
                "ms": 3100.0,
                "gaussians_before": 5000,
                "gaussians_after": 5400,
                "train_psnr_before": 30.5,
                "train_psnr_after": 32.0,
            }
        ]
    }
    (line,) = refit_notes(m)
    assert line == (
        "refit at I-frame 15: 200 iterations, 3.1 s, train PSNR 30.50 -> 32.00 dB (+1.50), 5000 -> 5400 Gaussians"
    )
    assert line in run_notes({**m, "frames": 30, "methods": {}})


def test_the_warm_up_line_says_whether_kernels_were_compiled():
    warm = run_notes(
        {"frames": 3, "methods": {}, "warmup_ms": 400.0, "warmup_compiled_modules": 0, "kernel_cache": "K"}
    )
    assert "loaded from the cache in 0.4 s" in warm and "compiled" not in warm and "(Warp's kernel cache: K)" in warm
    cold = run_notes({"frames": 3, "methods": {}, "warmup_ms": 6.6e4, "warmup_compiled_modules": 12})
    assert "compiled (12 modules not yet in the cache) and loaded in 66.0 s" in cold


# ------------------------------------------------------------------------------------------- smaller edges
def test_a_mistyped_preset_gets_a_short_did_you_mean(capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "--demo", "--preset", "meduim"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "did you mean medium?" in err and "usage:" not in err and len(err.strip().splitlines()) <= 2


def test_bench_help_is_grouped_and_wraps_the_knob_names(capsys):
    from codgs_warp.cli.bench import HELP_GROUPS

    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    text = capsys.readouterr().out
    for group in HELP_GROUPS:
        assert f"\n{group}:\n" in text
    assert max(len(line) for line in text.splitlines() if "photo_iterations" in line or "anchor" in line) <= 110


def test_the_zoo_does_not_write_over_the_committed_results_by_default():
    from codgs_warp.zoo import DEFAULT_ZOO_JSON

    assert not os.path.normpath(DEFAULT_ZOO_JSON).startswith(os.path.join("benchmarks", "results"))
    assert os.path.normpath(DEFAULT_ZOO_JSON).startswith("runs" + os.sep)


def test_the_gop_plot_legend_names_the_oracle_drawn_on_the_ssim_panel():
    # the oracle is far above the PSNR axis (left out there) but drawn on the SSIM panel: it has its legend entry
    from codgs_warp.viz import METHOD_STYLE, plot_gop

    T = 8
    kinds = ["I"] + ["P"] * (T - 1)
    m = {
        "kinds": kinds,
        "methods": {
            "static": {"psnr": list(np.linspace(30, 26, T)), "ssim": list(np.linspace(0.95, 0.90, T))},
            "codec": {"psnr": list(np.linspace(30, 28, T)), "ssim": list(np.linspace(0.95, 0.93, T))},
            "oracle": {"psnr": [58.9] * T, "ssim": [0.97] * T},
        },
    }
    fig = plot_gop(m)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert METHOD_STYLE["oracle"]["label"] in labels
    assert len(labels) == len(set(labels))
    assert not re.search(r"oracle", " ".join(line.get_label() for line in ax.get_lines()))  # off the PSNR axis
