"""A first run that explains itself: kernels loaded before the clock, --frames beyond the stream, a missing GPU,
captioned videos, the GOP plot, --version and the README's table of every console column and metrics.json field."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
import warp as wp

from codgs_warp.cli import main

FRAMES = 4
GOP = 2
README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")
OUTPUTS = os.path.join(os.path.dirname(README), "docs", "OUTPUTS.md")
"""What a run prints and writes: the table of every console column and metrics.json field (the README links it)."""


def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from codgs_warp.synth import write_dataset

    root = tmp_path_factory.mktemp("first") / "scene"
    write_dataset(str(root), preset="tiny", frames=FRAMES, gop=GOP, seed=0, device="cpu", progress=False)
    return root


@pytest.fixture(scope="module")
def full_run(tiny, tmp_path_factory):
    """One CLI run with every baseline, videos and --frames beyond the stream."""
    import contextlib
    import io
    import warnings

    out = tmp_path_factory.mktemp("first") / "run"
    err, so = io.StringIO(), io.StringIO()
    with warnings.catch_warnings():
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(so):
            rc = main(["run", str(tiny), "--device", "cpu", "--frames", "50", "--out", str(out)])
    return rc, out, so.getvalue(), err.getvalue()


def test_frames_beyond_the_stream_warn_and_both_counts_are_kept(full_run):
    rc, out, stdout, err = full_run
    assert rc == 0, err
    assert "codgs-warp: warning: --frames 50: the stream has only 4 frames; streaming all 4" in err
    m = json.loads((out / "metrics.json").read_text())
    assert (
        m["frames"] == FRAMES
        and m["frames_requested"] == 50
        and m["frames_available"] == FRAMES
        and m["complete"] is True
    )
    assert f"frames: {FRAMES} streamed of 50 requested (the stream has {FRAMES})" in stdout


def test_kernels_are_loaded_before_the_clock(full_run, tiny):
    """pins: the warm-up's time is recorded apart and printed, and the warm-up itself loads every kernel module on
    the device (unloaded first here), so that no stage's time of the first frames includes compilation."""
    import importlib
    import pkgutil

    from codgs_warp import kernels
    from codgs_warp.stream import StreamController

    rc, out, stdout, err = full_run
    m = json.loads((out / "metrics.json").read_text())
    assert isinstance(m["warmup_ms"], float) and m["warmup_ms"] >= 0
    warm = r"Warp kernels (compiled \(\d+ modules? not yet in the cache\) and loaded|loaded from the cache) in"
    assert re.search(warm, stdout)
    assert "not in the timings" in stdout and "(compiled on a first run)" not in stdout
    dev = wp.get_device("cpu")
    mods = []
    for info in pkgutil.iter_modules(kernels.__path__):
        mod = wp.get_module(importlib.import_module(f"{kernels.__name__}.{info.name}").__name__)
        if getattr(mod, "kernels", None):  # a module of functions only has nothing to load
            mod.unload()
            mods.append((info.name, mod))
    assert mods and not any(any(k[0] == dev.context for k in mod.execs) for _, mod in mods)
    ctl = StreamController(str(tiny), "light", device="cpu", evaluate=False)
    assert ctl.warm_up() >= 0
    for name, mod in mods:
        assert any(k[0] == dev.context for k in mod.execs), f"{name} not loaded on {dev} by the warm-up"


def test_side_by_side_videos_are_captioned(full_run):
    """pins: every frame has a caption strip above the [render | reference] panels with text in both halves, and
    the strip changes from frame to frame (frame number, PSNR)."""
    import av

    rc, out, stdout, err = full_run
    with av.open(str(out / "videos" / "0.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == FRAMES
    H, W = 4 * 96, 4 * 160  # the 160x96 renders upscaled 4x (to at least 360 px tall), issue 24
    strip_h = frames[0].shape[0] - H
    assert 12 <= strip_h <= 3 * 28 and frames[0].shape[1] == 2 * W
    for f in frames:
        strip = f[:strip_h].astype(int).max(-1)
        assert (strip[:, :W] > 128).sum() > 40 and (strip[:, W:] > 128).sum() > 40  # text in both panels
    assert np.abs(frames[0][:strip_h, :W].astype(int) - frames[1][:strip_h, :W].astype(int)).max() > 100  # frame 0 -> 1


def test_captions_name_method_frame_and_psnr():
    from codgs_warp.cli.run import video_captions
    from codgs_warp.outputs import caption_strip
    from codgs_warp.results import FrameResult, MethodFrame

    fr = FrameResult(index=7, kind="P", methods={"codec": MethodFrame(psnr=27.0, psnr_per_camera=[27.25, 26.75])})
    assert video_captions(fr, 1, "cam03") == (
        "codec MVs | frame 7 P | PSNR 26.75 dB",
        "reference | camera cam03 (held out)",
    )
    s = caption_strip(["codec MVs | frame 7 P | PSNR 26.75 dB", "reference"], (640, 640))
    # one line
    assert s.shape == (28, 1280, 3) and s.dtype == np.uint8 and s[:, :640].max() > 200 and s[:, 640:].max() > 200
    s = caption_strip(["codec MVs | frame 7 P | PSNR 26.75 dB", "reference"], (160, 160))
    assert s.shape[0] in (26, 39) and s.shape[1] == 320  # wrapped at the separators on a 160 px panel, legible
    for k in range(s.shape[0] // 13):
        assert s[13 * k : 13 * (k + 1), :160].max() > 200
    fixed = caption_strip(["codec MVs | frame 12345 P | PSNR 126.75 dB", "reference"], (160, 160), num_lines=2)
    assert fixed.shape == (26, 320, 3) and fixed[13:, :160].max() > 100  # a longer caption keeps the video's strip


def test_device_without_a_gpu_names_the_devices_and_leaves_no_folder(tiny, tmp_path, capsys):
    if wp.is_cuda_available():
        pytest.skip("a CUDA device is present")
    out = tmp_path / "run"
    rc, _, err = _cli(["run", tiny, "--device", "cuda:0", "--out", out], capsys)
    assert rc == 2 and "device 'cuda:0': no CUDA device was found" in err and "devices here: cpu" in err
    assert not out.exists()
    rc, _, err = _cli(["run", tiny, "--device", "tpu", "--out", out], capsys)
    assert rc == 2 and "device 'tpu': no such device; devices here: cpu" in err and not out.exists()
    rc, _, err = _cli(
        ["run", "--demo", "--device", "cuda:0", "--out", out], capsys
    )  # refused before the demo is synthesised
    assert rc == 2 and "no CUDA device was found" in err and "demo scene" not in err and not out.exists()


def test_version(capsys):
    from codgs_warp import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"codgs-warp {__version__}"


def test_options_a_layout_does_not_have_are_refused(tiny, tmp_path, capsys):
    for argv, msg in (
        (["--test-cameras", "0"], "--test-cameras: the synthetic layout fixes its held-out cameras"),
        (["--gop", "3"], "--gop: a synthetic dataset's streams are already low delay"),
        (["--downsample", "0.5"], "--downsample: the synthetic layout streams at its calibrated size"),
    ):
        rc, _, err = _cli(["run", tiny, "--device", "cpu", "--out", tmp_path / "o", *argv], capsys)
        assert rc == 2 and msg in err, err
        assert not (tmp_path / "o").exists()


def _gop_metrics():
    kinds = ["I", "P", "P", "P", "I", "P", "P", "P"]
    codec = [40.0, 30.0, 29.0, 28.0, 40.0, 30.5, 29.5, 28.5]
    static = [40.0, 29.0, 27.5, 26.0, 40.0, 29.0, 27.0, 25.5]
    oracle = [40.0, 60.0, 62.0, 64.0, 40.0, 60.0, 61.0, 62.0]
    ss = [0.99, 0.9, 0.89, 0.88, 0.99, 0.9, 0.89, 0.88]
    return {
        "kinds": kinds,
        "frame_indices": list(range(8)),
        "methods": {
            "codec": {"psnr": codec, "ssim": ss},
            "static": {"psnr": static, "ssim": ss},
            "oracle": {"psnr": oracle, "ssim": ss},
        },
    }


def test_gop_plot_keeps_i_frames_from_squashing_the_p_frames():
    """pins: the PSNR axis spans the P-frames (25.5..30.5 dB) not the I-frames' 40 dB; the I-frames are marked on the
    top edge with their value; the dotted keyframe lines are in the legend once; the oracle, off the axis, is
    annotated with its mean over the P-frames only (61.5 dB, the I-frames' 40 left out)."""
    from codgs_warp.viz import plot_gop

    fig = plot_gop(_gop_metrics())
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    assert 24.5 < lo < 25.5 and 30.5 < hi < 31.5
    labels = ax.get_legend_handles_labels()[1]
    assert (
        labels.count("I-frame (keyframe)") == 1
        and "codec MVs (CoDGS)" in labels
        and not any("oracle" in lab for lab in labels)
    )
    texts = [t.get_text() for t in ax.texts]
    assert any(t == "I 40" for t in texts)
    assert any("oracle (true motion): 61.5 on the P-frames" in t for t in texts), texts
    # the codec curve is broken at the I-frames: the P-frames of each GOP join, the I-frame points stand apart
    line = [ln for ln in ax.get_lines() if ln.get_label() == "codec MVs (CoDGS)"][0]
    y = np.asarray(line.get_ydata(), dtype=float)
    assert np.isnan(y[[0, 4]]).all() and np.isfinite(y[[1, 2, 3, 5, 6, 7]]).all()
    # the gain panel: around zero and the P-frames' gains
    d = fig.axes[1]
    assert d.get_ylim()[0] < 0 < 1.0 < 3.0 < d.get_ylim()[1] < 4.0


def _readme_fields_table():
    text = open(OUTPUTS, encoding="utf-8").read()
    m = re.search(r"\n\| where \| field \| meaning \|\n(.*?)\n\n", text, re.S)
    assert m, "docs/OUTPUTS.md: the table of console columns and metrics.json fields not found"
    return m.group(1)


def test_readme_explains_every_console_column_and_metrics_field(full_run):
    """pins: every column of the console summary and every field of a real metrics.json (top level, per method,
    summary, ms stages, alignment) has a row in the README's table."""
    from codgs_warp.cli.run import summary_table

    rc, out, stdout, err = full_run
    table = _readme_fields_table()
    documented = set(re.findall(r"`([^`]+)`", table))
    m = json.loads((out / "metrics.json").read_text())
    head = summary_table(m).splitlines()[0]
    columns = re.split(r"\s{2,}", head.strip())
    missing = [c for c in columns if c not in documented]
    assert not missing, f"console columns without a README row: {missing}"
    keys = (
        set(m)
        | {k for mm in m["methods"].values() for k in mm}
        | {k for mm in m["methods"].values() for k in mm.get("summary", {})}
    )
    keys |= (
        {k for mm in m["methods"].values() for k in mm["ms"]} | set(m.get("alignment", {})) | set(m.get("versions", {}))
    )
    keys |= {k for mm in m["methods"].values() for k in mm.get("motion_error_kinds_mm", {})}
    keys -= set(m.get("config", {}))  # the update's configuration fields are documented with UpdateConfig
    missing = sorted(k for k in keys if k not in documented)
    assert not missing, f"metrics.json fields without a README row: {missing}"


def test_library_stream_beyond_its_end_warns_and_keeps_both_counts(tiny):
    from codgs_warp.stream import StreamController

    ctl = StreamController(str(tiny), "light", device="cpu", evaluate=False, alignment_check=False)
    with pytest.warns(UserWarning, match=f"9 frames requested but the stream has {FRAMES}; streaming {FRAMES}"):
        d = ctl.run(9).to_dict()
    assert d["frames"] == FRAMES and d["frames_requested"] == 9 and d["frames_available"] == FRAMES
    assert "alignment" not in d and d["warmup_ms"] is not None
