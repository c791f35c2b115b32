"""``run --refit-keyframes N`` (codgs_warp.refit.RefitKeyframes): warm refits of the streamed model at the I-frames
after the first, on a 4-frame synthetic tiny dataset with I-frames at 0 and 2 (CPU)."""

from __future__ import annotations

import json
import shutil
import warnings

import av
import numpy as np
import pytest

from codgs_warp.cli import main
from codgs_warp.io import open_dataset
from codgs_warp.refit import RefitKeyframes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("refit") / "syn"
    assert main(["synth", str(out), "--frames", "4", "--gop", "2", "--device", "cpu", "--quiet"]) == 0
    return out


def _run(ds, out, n):
    return main(
        [
            "run",
            str(ds),
            "--refit-keyframes",
            str(n),
            "--device",
            "cpu",
            "--no-video",
            "--baselines",
            "static",
            "--out",
            str(out),
            "--no-alignment-check",
        ]
    )


def test_refit_at_the_second_i_frame(dataset, tmp_path, capsys):
    """N = 6: frame 0 from the dataset's keyframe, frame 2 refitted from the streamed model (its own keyframe is not
    read):
    metrics.json records the refit (ms, counts bounded by 1.2x, train PSNR rising) and the source; the run completes."""
    out = tmp_path / "r"
    assert _run(dataset, out, 6) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["frames"] == 4
    assert "warm refits of 6 iterations" in m["keyframe_source"]
    (r,) = m["refits"]
    assert r["frame"] == 2 and r["iterations"] == 6 and r["ms"] > 0
    assert r["gaussians_after"] <= int(1.2 * r["gaussians_before"])
    assert r["train_psnr_after"] > r["train_psnr_before"]
    assert all(np.isfinite(v) for v in m["methods"]["codec"]["psnr"])


def test_refit_zero_installs_the_streamed_model(dataset):
    """N = 0: the keyframe of frame 2 is the streamed model itself (a copy), not the dataset's keyframe of frame 2."""
    ds = open_dataset(dataset)
    src = RefitKeyframes(ds, 0)

    class _Controller:  # the one attribute the source reads: the codec method's current Gaussians
        gaussians = ds.load_keyframe(0, device="cpu")

    assert (
        src.load(0, device="cpu").count == ds.load_keyframe(0, device="cpu").count
    )  # no controller yet: the dataset's keyframe
    src.attach(_Controller())
    g = src.load(2, device="cpu")
    assert g is not _Controller.gaussians
    assert np.array_equal(g.means_numpy(), _Controller.gaussians.means_numpy())
    assert src.refits == [
        {
            "frame": 2,
            "iterations": 0,
            "ms": src.refits[0]["ms"],
            "gaussians_before": g.count,
            "gaussians_after": g.count,
        }
    ]
    with pytest.raises(ValueError, match="must be >= 0"):
        RefitKeyframes(ds, -1)


def _cut_before_packet(path, k: int) -> None:
    """Cut the mp4 ``path`` at the byte where packet ``k`` starts: frames 0..k-1 remain (a cut file)."""
    with av.open(str(path)) as c:
        pos = [p.pos for p in c.demux(c.streams.video[0]) if p.size]
    path.write_bytes(path.read_bytes()[: pos[k]])


def test_refit_skips_a_train_camera_without_a_picture(dataset, tmp_path, capsys):
    """A train camera's video cut after frame 1 (no picture at the I-frame 2): the refit fits the other cameras, warns
    naming the camera and the frame, and records it (``skipped_cameras``); the run completes (it used to fail)."""
    ds_path = tmp_path / "cut"
    shutil.copytree(dataset, ds_path)
    ds = open_dataset(ds_path)
    name = ds.train.names[2]
    _cut_before_packet(ds_path / "videos" / f"{name}.mp4", 2)
    out = tmp_path / "r"
    assert _run(ds_path, out, 3) == 0
    err = capsys.readouterr().err
    assert f"the warm refit at I-frame 2 skips train camera(s) {name}: frame 2 does not decode" in err, err[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["frames"] == 4
    (r,) = m["refits"]
    assert r["frame"] == 2 and r["skipped_cameras"] == [name]
    assert np.isfinite(r["train_psnr_after"]) and r["train_psnr_after"] > r["train_psnr_before"]


def test_refit_without_any_picture_names_the_frame(dataset, tmp_path):
    """Every train camera's video cut after frame 1: the refit at I-frame 2 has nothing to fit and says so, naming the
    frame (a clear ValueError, not a fit to black pictures). The stream itself ends there; the source is asked here."""
    ds_path = tmp_path / "cut_all"
    shutil.copytree(dataset, ds_path)
    ds = open_dataset(ds_path)
    for name in ds.train.names:
        _cut_before_packet(ds_path / "videos" / f"{name}.mp4", 2)
    src = RefitKeyframes(ds, 3)

    class _Controller:  # the one attribute the source reads: the codec method's current Gaussians
        gaussians = ds.load_keyframe(0, device="cpu")

    src.attach(_Controller())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the dataset's own notices of the cut files
        with pytest.raises(ValueError, match="frame 2 decodes in none of the train cameras' videos"):
            src.load(2, device="cpu")
    src.close()
