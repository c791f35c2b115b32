"""The stream controller and ``codgs-warp run`` on the real pipeline (tiny synthetic scene, CPU device).

The tiny scene is synthesised once per test session (6 frames, an I-frame every 3: frames 0 and 3) and shared.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from codgs_warp import metrics
from codgs_warp.gaussians import Gaussians

FRAMES = 6
GOP = 3


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from codgs_warp.synth import write_dataset

    root = tmp_path_factory.mktemp("tiny") / "scene"
    write_dataset(str(root), preset="tiny", frames=FRAMES, gop=GOP, seed=0, device="cpu")
    return str(root)


@pytest.fixture(scope="module")
def two_gop_run(tiny):
    """One real run over both GOPs with the static and oracle baselines, renders kept."""
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    ds = open_dataset(tiny)
    ctl = StreamController(ds, "light", device="cpu", baselines=("static", "oracle"), keep_renders=True)
    states = []
    for _fr in ctl.stream():
        states.append(ctl.gaussians.means_numpy().copy())
    return ds, ctl, ctl.result, states


def test_gop_structure_and_reset(two_gop_run):
    ds, ctl, res, states = two_gop_run
    assert [f.kind for f in res.frames] == ["I", "P", "P", "I", "P", "P"]
    assert [f.keyframe for f in res.frames] == [True, False, False, True, False, False]
    # the state at every I-frame is exactly that frame's keyframe: the update of frames 1-2 is discarded at 3
    for t in (0, 3):
        kf = ds.load_keyframe(t, device="cpu")
        np.testing.assert_array_equal(states[t], kf.means_numpy())
        f = res.frames[t]
        assert f.methods["codec"].psnr == f.methods["static"].psnr
        assert f.methods["codec"].motion_error_mm == f.methods["static"].motion_error_mm
    # the static baseline keeps the keyframe of its GOP
    np.testing.assert_array_equal(res.frames[2].methods["static"].render, res.frames[1].methods["static"].render)
    # the codec method moved something on a P-frame (the scene moves)
    assert np.abs(states[2] - states[0]).max() > 1e-5  # metres


def test_stream_without_stage_timing_moves_the_same_gaussians(two_gop_run):
    """``stage_timing=False`` drops the per-stage synchronisations only: the same Gaussians bit for bit (exact), and
    the update's time is one figure, ``update``."""
    from codgs_warp.stream import StreamController

    ds, _, res, states = two_gop_run
    ctl = StreamController(ds, "light", device="cpu", evaluate=False, stage_timing=False)
    for t, fr in enumerate(ctl.stream()):
        np.testing.assert_array_equal(ctl.gaussians.means_numpy(), states[t])
        if fr.kind == "P":
            ms = fr.methods["codec"].ms
            assert "update" in ms and "lift" not in ms and ms["update"] >= 0.0
            assert ms["loop"] > 0.0


def test_metrics_recomputed_from_renders(two_gop_run):
    ds, ctl, res, _ = two_gop_run
    for f in res.frames:
        ref = ds.reference_images(f.index)
        np.testing.assert_array_equal(f.reference, ref)
        for _name, mf in f.methods.items():
            assert mf.render.shape == ref.shape
            assert mf.psnr == pytest.approx(float(np.mean(metrics.psnr(mf.render, ref))))
            assert mf.ssim == pytest.approx(float(np.mean(metrics.ssim(mf.render, ref))))
    # the oracle holds the true state: zero motion error; the static keyframe drifts away from it
    assert all(f.methods["oracle"].motion_error_mm < 1e-3 for f in res.frames)
    assert res.frames[2].methods["static"].motion_error_mm > res.frames[2].methods["oracle"].motion_error_mm
    # seen / unseen split covers every Gaussian
    vis = ds.ground_truth_visible()
    assert 0 < vis.sum() <= vis.size
    f = res.frames[2].methods["static"]
    assert np.isfinite(f.motion_error_seen_mm)


def test_timings_recorded(two_gop_run):
    _, _, res, _ = two_gop_run
    for f in res.frames:
        ms = f.methods["codec"].ms
        need = ["decode", "render", "end_to_end"] + (
            ["depth", "lift", "voxels", "kabsch", "update"] if f.kind == "P" else ["keyframe"]
        )
        for s in need:
            assert s in ms and ms[s] >= 0.0, (f.index, s)
        parts = sum(v for k, v in ms.items() if k not in ("end_to_end", "loop", "decode_wait"))
        assert ms["end_to_end"] == pytest.approx(parts)
    d = res.to_dict()
    json.dumps(d)  # serialisable
    assert d["frames"] == FRAMES and set(d["methods"]) == {"codec", "static", "oracle"}
    for m in d["methods"].values():
        assert len(m["psnr"]) == FRAMES and len(m["ssim"]) == FRAMES and len(m["motion_error_mm"]) == FRAMES
        for s in ("decode", "depth", "lift", "voxels", "kabsch", "update", "render", "end_to_end"):
            assert len(m["ms"][s]) == FRAMES  # the structure: every stage, 0 where it did not run


def test_missing_keyframe_error_and_propagate(tiny, tmp_path):
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    ds = open_dataset(tiny)
    kdir = tmp_path / "kf"
    kdir.mkdir()
    ds.load_keyframe(0, device="cpu").save_ply(str(kdir / "000000.ply"))  # no keyframe for the I-frame at 3
    with pytest.raises(ValueError, match="frame 3 is an I-frame but has no keyframe"):
        StreamController(ds, "light", device="cpu", keyframes=kdir, evaluate=False).run(5)
    ctl = StreamController(ds, "light", device="cpu", keyframes=kdir, on_missing_keyframe="propagate", evaluate=False)
    with pytest.warns(UserWarning, match="no keyframe for I-frame 3"):
        res = ctl.run(5)
    assert [f.keyframe for f in res.frames] == [True, False, False, False, False]


def test_nan_update_is_rolled_back(tiny, monkeypatch):
    """The stream's guard, with the real updater made to leave a NaN at frame 2 (no real input does): the frame is
    skipped with a warning, marked in the result, and the codec state after it is the state of frame 1; the next
    frame updates from there."""
    import warp as wp

    from codgs_warp.io import open_dataset
    from codgs_warp.motion import MotionUpdater
    from codgs_warp.stream import StreamController

    real_step = MotionUpdater.step
    calls = []

    def step(self, g, motions):
        stats = real_step(self, g, motions)
        calls.append(1)
        if len(calls) == 2:  # the second P-frame: frame 2
            m = g.means.numpy()
            m[0, 0] = np.nan
            g.means.assign(wp.array(m, dtype=wp.vec3, device=g.device))
        return stats

    monkeypatch.setattr(MotionUpdater, "step", step)
    ctl = StreamController(open_dataset(tiny), "light", device="cpu", evaluate=False, alignment_check=False)
    means = {}
    with pytest.warns(UserWarning, match="frame 2: the codec update produced NaN/Inf in 1 Gaussians"):
        for fr in ctl.stream(3 + 1):
            means[fr.index] = ctl.gaussians.means_numpy().copy()
    assert [f.methods["codec"].skipped for f in ctl.result.frames] == [False, False, True, False]
    np.testing.assert_array_equal(means[2], means[1])
    assert np.isfinite(means[3]).all()
    assert ctl.result.to_dict()["methods"]["codec"]["skipped_frames"] == [2]


def test_the_controller_reads_its_parts(two_gop_run):
    """The frame loop's public attributes of the baselines and the run's record are those of its two parts: the
    Evaluator (baselines, methods, evaluate) and the RunInfo (cameras, near plane, alignment), whose description is
    the result's ``info``; writing one writes the part."""
    from codgs_warp.evaluation import Evaluator
    from codgs_warp.run_info import RunInfo

    ds, ctl, res, _ = two_gop_run
    assert isinstance(ctl.evaluator, Evaluator) and isinstance(ctl.record, RunInfo)
    assert ctl.baselines == ctl.evaluator.baselines == ("static", "oracle")
    assert ctl.methods == ctl.evaluator.methods == res.methods == ("codec", "static", "oracle")
    assert ctl.train is ds.train and ctl.test is ds.test and ctl.train is ctl.record.train
    assert ctl.near_m == ctl.record.near_m == res.info["near_m"] > 0
    assert ctl.alignment is ctl.record.alignment and ctl.alignment.ok
    assert ctl.record.info is res.info and res.info["alignment"] == ctl.alignment.to_dict()
    before = ctl.evaluate
    try:
        ctl.evaluate = False
        assert ctl.evaluator.evaluate is False
    finally:
        ctl.evaluate = before


def test_double_buffer_commits_only_what_is_committed(tiny):
    """DoubleBufferedGaussians: the scratch starts from the current means/quats and shares the arrays the update never
    moves; an uncommitted scratch changes nothing; a commit swaps the two states."""
    import warp as wp

    from codgs_warp.io import open_dataset
    from codgs_warp.stream import DoubleBufferedGaussians

    g = open_dataset(tiny).load_keyframe(0, device="cpu")
    before = g.means_numpy().copy()
    buf = DoubleBufferedGaussians(g)
    s = buf.prepare()
    assert s is not g and s.log_scales is g.log_scales and s.opacity_logits is g.opacity_logits and s.sh is g.sh
    s.means.assign(wp.array(np.full_like(before, np.nan), dtype=wp.vec3, device="cpu"))
    assert buf.current is g  # not committed: the bad state is simply not used
    np.testing.assert_array_equal(g.means_numpy(), before)
    s = buf.prepare()
    np.testing.assert_array_equal(s.means_numpy(), before)  # the next frame starts again from the current state
    s.means.assign(wp.array(before + 1.0, dtype=wp.vec3, device="cpu"))
    assert buf.commit() is s and buf.current is s
    np.testing.assert_array_equal(buf.current.means_numpy(), before + 1.0)
    # the old state is now the scratch, refreshed
    np.testing.assert_array_equal(buf.prepare().means_numpy(), before + 1.0)


def _run_cli(argv, capsys):
    from codgs_warp.cli import main

    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_writes_every_file(tiny, tmp_path, capsys):
    import av

    out = tmp_path / "run"
    rc, stdout, err = _run_cli(
        [
            "run",
            tiny,
            "--device",
            "cpu",
            "--frames",
            "4",
            "--out",
            str(out),
            "--baselines",
            "static,oracle,flow",
            "--save-gaussians",
        ],
        capsys,
    )
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 4 and m["complete"] is True and isinstance(m["device"], str)
    assert {"versions", "config", "methods"} <= set(m)
    assert set(m["methods"]) == {"codec", "static", "oracle", "flow"}
    for _name, mm in m["methods"].items():
        assert len(mm["psnr"]) == 4 and len(mm["ssim"]) == 4 and len(mm["motion_error_mm"]) == 4
        assert set(mm["ms"]) >= {"decode", "render", "end_to_end"}
    assert set(m["methods"]["codec"]["ms"]) >= {
        "decode",
        "depth",
        "lift",
        "voxels",
        "kabsch",
        "update",
        "render",
        "end_to_end",
    }
    assert m["methods"]["flow"]["ms"]["flow"][1] > 0.0  # the flow time is counted
    rows = (out / "frames.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4 * 4
    assert (out / "gop_psnr_ssim.png").read_bytes()[:4] == b"\x89PNG"
    from codgs_warp.io import open_dataset

    ds = open_dataset(tiny)
    for cam in ds.test.names:
        with av.open(str(out / "videos" / f"{cam}.mp4")) as c:
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        assert len(frames) == 4 and frames[0].shape[1] >= 2 * ds.test.width
    for t in range(4):
        g = Gaussians.load_ply(str(out / "gaussians" / f"{t:06d}.ply"))
        assert g.count == ds.load_keyframe(0).count
    assert "codec" in stdout and "static" in stdout
    assert not list(out.rglob("*.tmp*")) and not list(out.rglob("*.partial*"))


def test_camera_count_mismatch_refused(tiny, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(tiny, bad)
    from codgs_warp.io import open_dataset

    ds = open_dataset(str(bad))
    victim = ds.train_videos[-1]
    os.remove(victim)
    from codgs_warp.stream import StreamController

    with pytest.raises((ValueError, OSError)) as e:
        StreamController(open_dataset(str(bad)), "light", device="cpu")
    assert os.path.basename(victim) in str(e.value) or "camera" in str(e.value)
    rc, _, err = _run_cli(["run", str(bad), "--device", "cpu", "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and err.startswith("codgs-warp: error:") and "Traceback" not in err


def test_controller_refuses_fewer_streams_than_cameras(tiny):
    """The controller's own check, for a dataset whose stream list lost a camera (the loader's files are intact)."""
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    ds = open_dataset(tiny)
    full = list(ds.train_videos)

    class OneStreamShort(type(ds)):
        @property
        def train_videos(self):
            return full[:-1]

    ds.__class__ = OneStreamShort
    with pytest.raises(
        ValueError, match=f"{len(full) - 1} train-camera streams but the calibration has {len(full)} train cameras"
    ):
        StreamController(ds, "light", device="cpu")


def test_demo_synthesises_once_and_streams(tmp_path, monkeypatch, capsys):
    """`codgs-warp run --demo`: the tiny scene synthesised into the cache folder (once), then streamed."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("CODGS_WARP_CACHE", str(cache))
    out = tmp_path / "demo"
    rc, stdout, err = _run_cli(
        ["run", "--demo", "--device", "cpu", "--frames", "3", "--baselines", "static", "--no-video", "--out", str(out)],
        capsys,
    )
    assert rc == 0, err
    assert (cache / "demo-tiny" / "dataset.json").is_file()
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 3 and set(m["methods"]) == {"codec", "static"}
    stamp = (cache / "demo-tiny" / "dataset.json").stat().st_mtime_ns
    rc, _, err = _run_cli(
        ["run", "--demo", "--device", "cpu", "--frames", "2", "--baselines", "none", "--no-video", "--out", str(out)],
        capsys,
    )
    assert rc == 0, err
    assert (cache / "demo-tiny" / "dataset.json").stat().st_mtime_ns == stamp  # reused, not regenerated
    assert not [p for p in cache.iterdir() if "partial" in p.name]


@pytest.mark.parametrize(
    "preset, baselines, want",
    [("medium", (), (True, False)), ("light", ("flow",), (True, True)), ("light", (), (False, False))],
)
def test_the_reader_copies_frames_only_where_pictures_are_kept(tiny, monkeypatch, preset, baselines, want):
    """The stream's reader hands the decoders' shared memory over as views (``copy=False``) unless a frame's pictures
    are kept past the next frame (the flow baseline keeps the previous frame's): the update's stages copy the pictures
    once, into their upload staging, within the frame. (with_images, copy) per run."""
    import codgs_warp.stream as stream
    from codgs_warp.io import open_dataset

    seen = []
    real = stream.MultiViewReader

    def reader(*a, **kw):
        seen.append((kw["with_images"], kw["copy"]))
        return real(*a, **kw)

    monkeypatch.setattr(stream, "MultiViewReader", reader)
    ctl = stream.StreamController(open_dataset(tiny), preset, device="cpu", baselines=baselines, evaluate=False)
    for _ in ctl.stream(1):
        pass
    assert seen == [want]


def test_cli_process_decode_matches_threads(tiny, tmp_path, capsys):
    """`--decode-backend process` (spawned decoders) streams the same frames as the thread backend: the codec
    method's PSNR per frame agrees exactly (same motion vectors, same update)."""
    runs = {}
    for backend in ("thread", "process"):
        out = tmp_path / backend
        rc, _, err = _run_cli(
            [
                "run",
                tiny,
                "--device",
                "cpu",
                "--frames",
                "3",
                "--baselines",
                "none",
                "--no-video",
                "--decode-backend",
                backend,
                "--threads",
                "2",
                "--out",
                str(out),
            ],
            capsys,
        )
        assert rc == 0, err
        runs[backend] = json.loads((out / "metrics.json").read_text())
    assert runs["thread"]["methods"]["codec"]["psnr"] == runs["process"]["methods"]["codec"]["psnr"]


def test_synthetic_cache_removes_partials_of_killed_runs(tmp_path, monkeypatch):
    """A generation killed without cleanup leaves ``<name>.partial<pid>``; the next call removes it when that
    process is gone, and keeps the folder of a live process (a concurrent generation)."""
    import subprocess
    import sys

    from codgs_warp.synth.cache import synthetic_dataset

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()  # a pid that is no longer running
    stale = tmp_path / f"tiny-f2-g0-s0.partial{proc.pid}"
    live = tmp_path / f"tiny-f2-g0-s0.partial{os.getppid()}"
    other = tmp_path / f"other.partial{proc.pid}"
    for d in (stale, live, other):
        (d / "videos").mkdir(parents=True)
    path = synthetic_dataset("tiny", frames=2, gop=None, seed=0, device="cpu", root=str(tmp_path), progress=False)
    assert os.path.isfile(os.path.join(path, "dataset.json"))
    assert not stale.exists() and live.exists() and other.exists()


def test_cli_bad_arguments(tmp_path, capsys):
    rc, _, err = _run_cli(["run", str(tmp_path / "nowhere"), "--device", "cpu"], capsys)
    assert rc == 2 and err.startswith("codgs-warp: error:")
    rc, _, err = _run_cli(["run", "--device", "cpu"], capsys)
    assert rc == 2 and "--demo" in err


def test_flow_estimator_recovers_a_known_shift(rng):
    """The flow baseline's samples follow the codec convention: src (frame t-1) = dst (frame t) + motion."""
    import cv2

    from codgs_warp.baselines import FlowEstimator, flow_motions

    tex = cv2.GaussianBlur(rng.random((140, 200)).astype(np.float32), (0, 0), 2.0)
    tex = (255 * (tex - tex.min()) / (tex.max() - tex.min())).astype(np.uint8)
    prev = np.repeat(tex[20:116, 20:180, None], 3, axis=2)
    cur = np.repeat(tex[20 - 1 : 116 - 1, 20 - 2 : 180 - 2, None], 3, axis=2)  # content moved by (+2, +1) px
    fe = FlowEstimator(2, preset="medium", threads=2)
    try:
        out = fe([cur, cur], [prev, prev], 7)
    finally:
        fe.close()
    assert len(out) == 2 and out[0].kind == "P" and out[0].index == 7
    fm = out[0]
    assert fm.dst.shape == fm.src.shape == (24 * 40, 2) and (fm.size == 4).all()
    np.testing.assert_array_equal(fm.dst[0], [2.0, 2.0])  # centre of the block at pixels 0..3
    inner = (fm.dst[:, 0] > 16) & (fm.dst[:, 0] < 144) & (fm.dst[:, 1] > 16) & (fm.dst[:, 1] < 80)
    motion = np.median(fm.src[inner] - fm.dst[inner], axis=0)
    np.testing.assert_allclose(motion, [-2.0, -1.0], atol=0.25)
    np.testing.assert_allclose(flow_motions([cur], [prev], 7)[0].src, out[1].src, atol=1e-5)  # threads change nothing


def test_cli_keeps_what_was_computed_when_the_stream_stops(tiny, tmp_path, capsys):
    """An error mid-stream (no keyframe for the I-frame at 3) still leaves metrics, CSV, plot and videos of frames
    0-2."""
    import av

    from codgs_warp.io import open_dataset

    ds = open_dataset(tiny)
    kdir = tmp_path / "kf"
    kdir.mkdir()
    ds.load_keyframe(0, device="cpu").save_ply(str(kdir / "000000.ply"))
    out = tmp_path / "run"
    rc, _, err = _run_cli(
        ["run", tiny, "--device", "cpu", "--keyframes", str(kdir), "--baselines", "static", "--out", str(out)], capsys
    )
    assert rc == 2 and "frame 3 is an I-frame but has no keyframe" in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 3 and m["complete"] is False and m["frames_requested"] == FRAMES
    assert len((out / "frames.csv").read_text().strip().splitlines()) == 1 + 3 * 2
    assert (out / "gop_psnr_ssim.png").is_file()
    with av.open(str(out / "videos" / f"{ds.test.names[0]}.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 3


def test_cli_on_a_panoptic_layout_without_ground_truth(tmp_path, capsys):
    """The PanopticSports layout (images, no ground truth): keyframes from --keyframes, metrics against the images of
    the test cameras, no oracle and no motion error."""
    from codgs_warp.synth import write_dataset

    root = tmp_path / "pano"
    write_dataset(str(root), preset="tiny", frames=3, gop=None, seed=1, device="cpu", images=True, progress=False)
    out = tmp_path / "run"
    rc, stdout, err = _run_cli(
        [
            "run",
            str(root),
            "--layout",
            "panoptic",
            "--keyframes",
            str(root / "keyframes"),
            "--device",
            "cpu",
            "--no-video",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["layout"] == "panoptic" and m["has_ground_truth"] is False
    assert set(m["methods"]) == {"codec", "static", "flow"}  # the default oracle needs ground truth: left out
    assert "motion_error_mm" not in m["methods"]["codec"]
    assert all(v is not None and v > 20 for v in m["methods"]["codec"]["psnr"])  # against the test cameras' JPEGs
    rc, _, err = _run_cli(
        [
            "run",
            str(root),
            "--layout",
            "panoptic",
            "--keyframes",
            str(root / "keyframes"),
            "--baselines",
            "oracle",
            "--device",
            "cpu",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert rc == 2 and "ground truth" in err


def test_stream_needs_a_first_keyframe(tiny, tmp_path):
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    ds = open_dataset(tiny)
    empty = tmp_path / "nokf"
    empty.mkdir()
    with pytest.raises(
        ValueError, match="nokf: holds no keyframe; give a folder of %06d.ply .*INRIA 3DGS output folder .*params.npz"
    ):
        StreamController(ds, "light", device="cpu", keyframes=empty)
    later = tmp_path / "later"
    later.mkdir()
    ds.load_keyframe(3, device="cpu").save_ply(str(later / "000003.ply"))  # a keyframe, but not for frame 0
    ctl = StreamController(ds, "light", device="cpu", keyframes=later, on_missing_keyframe="propagate", evaluate=False)
    with pytest.raises(
        ValueError,
        match=r"PLY folder .*later \(frames 3\): no keyframe for frame 0, the first frame of the stream; .*"
        r"--keyframes PATH .*single \.ply \(frame 0\).*INRIA 3DGS output folder.*params\.npz",
    ):
        ctl.run(2)


@pytest.mark.parametrize(
    "text", ["{not json", "[1, 2]", json.dumps({"preset": "tiny", "frames": 3, "gop": None, "seed": 1})]
)
def test_damaged_or_stale_cache_entry_is_not_reused(tmp_path, text):
    # pins: invalid JSON, a non-object top level and other settings each make the cache entry unusable (regenerated)
    from codgs_warp.synth.cache import cached_dataset_ok

    (tmp_path / "dataset.json").write_text(text)
    with pytest.warns(UserWarning, match="cached dataset not usable"):
        assert not cached_dataset_ok(str(tmp_path), preset="tiny", frames=3, gop=None, seed=0)
    assert not cached_dataset_ok(str(tmp_path), preset="tiny", frames=3, gop=None, seed=0, warn=False)


def test_stream_can_start_at_a_later_keyframe(two_gop_run):
    """stream(start=3) (the viewer's restart from an I-frame): frames 0..2 are only decoded, the stream begins with
    keyframe 3 and reproduces the full run's second GOP exactly; .motions / .updater describe the frame yielded."""
    from codgs_warp.stream import StreamController

    ds, _, _, states = two_gop_run
    ctl = StreamController(ds, "light", device="cpu")
    got = []
    for fr in ctl.stream(start=GOP):
        got.append((fr.index, fr.kind, fr.keyframe, ctl.gaussians.means_numpy().copy()))
        assert len(ctl.motions) == ds.train.count and ctl.motions[0].index == fr.index
        assert ctl.updater is not None
    assert [g[:3] for g in got] == [(3, "I", True), (4, "P", False), (5, "P", False)]
    for t, _, _, means in got:
        np.testing.assert_array_equal(means, states[t])  # bit-identical to the run from frame 0
    with pytest.raises(ValueError, match="no keyframe for frame 1"):
        next(StreamController(ds, "light", device="cpu").stream(start=1))
    with pytest.raises(ValueError, match="cannot start the stream at frame 6"):
        next(StreamController(ds, "light", device="cpu").stream(start=FRAMES))
