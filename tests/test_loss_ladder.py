"""``benchmarks/loss_ladder.py``: the rungs measure what they say (a few frames of the tiny scene, ~20 s)."""

from __future__ import annotations

import importlib.util
import os

import numpy as np

from codgs_warp.config import UpdateConfig

_HERE = os.path.dirname(os.path.abspath(__file__))


def _load():
    path = os.path.join(_HERE, "..", "benchmarks", "loss_ladder.py")
    spec = importlib.util.spec_from_file_location("loss_ladder", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_codec_rungs_are_the_open_loop_update_and_photo_adds_the_refinement():
    # the codec rungs measure the open-loop update whatever the configuration's refinement: with a configuration that
    # refines (medium-photo) they equal the same configuration with the refinement off, frame for frame (float
    # equality: the same update); the photo rung differs (the refinement ran there). A regression: the codec rungs
    # used to run the refinement too, so photo - codec read 0
    lad = _load()
    cfg = UpdateConfig.preset("medium-photo")
    out = lad.run_ladder(
        "tiny",
        {"refine": cfg, "open": cfg.with_(photo_iterations=0)},
        frames=3,
        device="cpu",
        rungs=("codec", "codec_gop", "photo"),
        progress=False,
    )
    rows = {lab: c["rows"] for lab, c in out["configs"].items()}
    for rung in ("codec", "codec_gop"):
        for a, b in zip(rows["refine"][rung], rows["open"][rung], strict=True):
            assert a["share"] == b["share"] and a["dpsnr"] == b["dpsnr"]
    codec = np.array([r["dpsnr"] for r in rows["refine"]["codec"]])
    photo = np.array([r["dpsnr"] for r in rows["refine"]["photo"]])
    assert codec.shape == photo.shape == (2,)
    assert np.any(photo != codec)
