"""``run --refit-keyframes N`` (codgs_warp.refit.RefitKeyframes): warm refits of the streamed model at the I-frames
after the first, on a 4-frame synthetic tiny dataset with I-frames at 0 and 2 (CPU)."""

from __future__ import annotations

import json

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
