"""Runs that used to finish with exit 0 and a wrong number, and no word to the user (issue 16).

Each test reproduces one case on the tiny synthetic scene (CPU device) and pins its outcome now: the right number,
a warning that names the reason, or a clear error naming the file and the frame. docs/robustness.md lists them.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import pytest
from robustness_corpus import decode_images, encode_resolution_change, encode_variable_rate, transform_dataset

from codgs_warp.cameras import CameraRig
from codgs_warp.gaussians import Gaussians
from codgs_warp.io import open_dataset
from codgs_warp.rendering import DEFAULT_NEAR, Rasterizer, scene_near_plane
from codgs_warp.stream import StreamController


def _psnr_series(result, method):
    return np.array([f.methods[method].psnr for f in result.frames], np.float64)


@pytest.fixture(scope="module")
def metre_run(tiny_dataset):
    """The tiny stream as written (metres), 4 frames, medium preset, with the static baseline."""
    ctl = StreamController(tiny_dataset, "medium", device="cpu", baselines=("static",))
    return ctl, ctl.run(4)


# ------------------------------------------------------------------------------------------- 1. near plane
def test_millimetre_scene_streams_like_the_metre_one(dataset_copy, metre_run):
    # the scene and cameras in millimetres (x 1e-3, cameras ~5 mm from the scene): the images are the same pictures,
    # so PSNR of the codec update and of the static keyframe must be the metre run's (tolerance 0.05 dB). With the
    # fixed 1 cm near plane every Gaussian was culled: 10.7 dB for both, exit 0, no warning.
    ctl_m, res_m = metre_run
    root = dataset_copy("mm")
    transform_dataset(root, scale=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the near-plane warning must not fire: the plane follows
        ctl = StreamController(root, "medium", device="cpu", baselines=("static",))
        res = ctl.run(4)
    for method in ("codec", "static"):
        np.testing.assert_allclose(_psnr_series(res, method), _psnr_series(res_m, method), atol=0.05, err_msg=method)
    assert math.isclose(ctl.near_m, 1e-3 * ctl_m.near_m, rel_tol=1e-4)
    assert res.to_dict()["near_m"] == pytest.approx(ctl.near_m)


@pytest.mark.parametrize("scale", [1e-4, 1e5])
def test_stream_is_unchanged_at_the_ends_of_the_scale_range(dataset_copy, metre_run, scale):
    # the ends of the range docs/robustness.md states for a whole stream (update and renderer): the tiny scene in
    # units 1e-4 and 1e5 times the metre streams to the metre run's PSNR (codec and static, 0.05 dB)
    _, res_m = metre_run
    root = dataset_copy(f"s{scale:g}")
    transform_dataset(root, scale=scale)
    res = StreamController(root, "medium", device="cpu", baselines=("static",)).run(4)
    for method in ("codec", "static"):
        np.testing.assert_allclose(_psnr_series(res, method), _psnr_series(res_m, method), atol=0.05, err_msg=method)


def _moved(g, rig, scale=1.0, offset=(0.0, 0.0, 0.0)):
    """The keyframe ``g`` and the rig in world coordinates ``scale x + offset``: the same pictures."""
    off = np.asarray(offset, np.float64)
    m = (g.means_numpy().astype(np.float64) * scale + off).astype(np.float32)
    g2 = Gaussians.from_native(
        means=m,
        quats=g.quats_numpy(),
        log_scales=g.log_scales.numpy() + np.float32(math.log(scale)),
        opacity_logits=g.opacity_logits.numpy(),
        sh=g.sh_numpy(),
        device=g.device,
    )
    V = rig.viewmats.copy()
    V[:, :3, 3] = scale * V[:, :3, 3] - np.einsum("cij,j->ci", V[:, :3, :3], off)
    return g2, CameraRig.from_arrays(Ks=rig.Ks, viewmats=V, width=rig.width, height=rig.height)


@pytest.mark.parametrize("scale", [1e-12, 1e12])
def test_renderer_scale_limits(tiny_dataset, scale):
    # the renderer's stated scale range (docs/robustness.md): the keyframe and test cameras in units 1e-12 and 1e12
    # times the metre, near plane from scene_near_plane, render the metre picture (alpha to 1e-4, colour to 60 dB);
    # float32 squares of the log-scales' exponentials limit it near 1e+-19
    from codgs_warp.metrics import psnr

    ds = open_dataset(tiny_dataset)
    g, rig = ds.load_keyframe(0, device="cpu"), ds.test
    ras = Rasterizer("cpu")
    ref = ras.render(g, rig, near=scene_near_plane(g, rig))
    ref_a, ref_rgb = ref.alpha.numpy().copy(), ref.rgb.numpy().copy()
    g2, rig2 = _moved(g, rig, scale=scale)
    out = ras.render(g2, rig2, near=scene_near_plane(g2, rig2))
    assert np.abs(out.alpha.numpy() - ref_a).max() < 1e-4
    assert np.all(psnr(np.clip(out.rgb.numpy(), 0, 1), np.clip(ref_rgb, 0, 1)) > 60)


@pytest.mark.parametrize("offset, floor_db", [(1e4, 50.0), (1e5, 40.0)])
def test_renderer_offset_limits(tiny_dataset, offset, floor_db):
    # the scene and cameras moved 1e4 / 1e5 m from the origin (along (1, -0.5, 0.3)): the render stays within
    # floor_db of the one at the origin (measured 58.0 and 44.5 dB); the float32 means and view matrices are the
    # limit (their spacing is 1 mm at 1e4 m, 8 mm at 1e5 m), and at 1e6 m it falls to ~32 dB
    from codgs_warp.metrics import psnr

    ds = open_dataset(tiny_dataset)
    g, rig = ds.load_keyframe(0, device="cpu"), ds.test
    ras = Rasterizer("cpu")
    ref = ras.render(g, rig).rgb.numpy().copy()
    g2, rig2 = _moved(g, rig, offset=offset * np.array([1.0, -0.5, 0.3]))
    out = ras.render(g2, rig2).rgb.numpy()
    assert np.all(psnr(np.clip(out, 0, 1), np.clip(ref, 0, 1)) > floor_db)


@pytest.fixture(scope="module")
def metre_gop(tiny_dataset):
    """Per-frame gain of the codec update over the static keyframe (dB) on the first GOP (8 frames) of the tiny
    stream as written, per preset (computed once each)."""
    cache = {}

    def gain(preset):
        if preset not in cache:
            res = StreamController(tiny_dataset, preset, device="cpu", baselines=("static",)).run(8)
            cache[preset] = _psnr_series(res, "codec") - _psnr_series(res, "static")
        return cache[preset]

    return gain


@pytest.mark.parametrize(
    "preset, offset, frame_db, mean_db",
    [
        ("medium-guard", 0.137, 0.05, 0.01),
        ("medium-guard", 1e4, 0.25, 0.15),
        ("medium-guard", 1e5, 2.0, 0.5),
        ("medium", 0.137, 0.05, 0.01),
        ("medium", 1e4, 0.5, 0.15),
        ("medium", 1e5, 2.0, 0.5),
    ],
)
def test_update_far_from_the_origin(dataset_copy, metre_gop, preset, offset, frame_db, mean_db):
    # issue 16 item 7: the scene and cameras moved along (1, -0.5, 0.3) by a fraction of a voxel (0.137 m), 1e4 m and
    # 1e5 m; tolerances on the codec update's gain over static, per P-frame and over the GOP's mean, against the origin
    # run, for the guard (medium-guard) and the tracker (medium). The voxel grids are placed by the keyframe's own
    # reference point, so a shift moves the cell borders with the scene: at 0.137 m the gain is the origin run's
    # (measured 0.000 dB for the guard, 0.001 dB per frame for the tracker). Far away the float32 means and depth
    # renders (1 mm apart at 1e4 m, 8 mm at 1e5 m, against motions of a few mm per frame) are the limit, as for the
    # renderer. The guard: measured within 0.14 dB per frame and 0.10 dB on the mean at 1e4 m; at 1e5 m 1.4 dB at frame
    # 1 and 0.26 dB on the mean. The tracker, whose reference samples are lifted from the float32 depth render, locks
    # differently at frame 1 at 1e4 m (measured 0.39 dB there, at most 0.07 dB on every later frame, 0.09 dB on the
    # mean; at 1e5 m 1.13 dB per frame and 0.13 dB on the mean). Neither ever falls below the static keyframe. Before
    # the grids followed the keyframe, they sat on multiples of the voxel size from the world origin and the update lost
    # 0.6 dB within 4 frames at 1e4 m
    root = dataset_copy(f"off{offset:g}")
    transform_dataset(root, offset=offset * np.array([1.0, -0.5, 0.3]))
    res = StreamController(root, preset, device="cpu", baselines=("static",)).run(8)
    gain = _psnr_series(res, "codec") - _psnr_series(res, "static")
    origin = metre_gop(preset)
    assert np.all(np.isfinite(gain)) and np.all(gain[1:] > 0.0)
    assert np.abs(gain[1:] - origin[1:]).max() <= frame_db
    assert abs(gain[1:].mean() - origin[1:].mean()) <= mean_db


def test_near_plane_is_settable_and_reaches_the_update(tiny_dataset):
    # pins "settable": a fixed near plane is used by the test render and by the update's depth render
    ctl = StreamController(tiny_dataset, "light", device="cpu", near=0.25, evaluate=False)
    next(ctl.stream(1))
    assert ctl.near_m == 0.25 and ctl.rasterizer.near == 0.25 and ctl.updater.near == 0.25
    with pytest.raises(ValueError, match="near"):
        StreamController(tiny_dataset, "light", device="cpu", near=-1.0)


def test_render_that_loses_the_scene_to_the_near_plane_warns(tiny_dataset):
    # the keyframe and test cameras in millimetres: with the default 1 cm plane all pairs are culled, and the render
    # says so (once per rasterizer and near value); scene_near_plane gives the metre render's alpha back (1e-4: float32
    # rounding of the scaled inputs)
    ds = open_dataset(tiny_dataset)
    g = ds.load_keyframe(0, device="cpu")
    rig = ds.test
    s = 1e-3
    g_mm = Gaussians.from_native(
        means=g.means_numpy() * np.float32(s),
        quats=g.quats_numpy(),
        log_scales=g.log_scales.numpy() + np.float32(math.log(s)),
        opacity_logits=g.opacity_logits.numpy(),
        sh=g.sh_numpy(),
        device="cpu",
    )
    V = rig.viewmats.copy()
    V[:, :3, 3] *= s
    rig_mm = CameraRig.from_arrays(Ks=rig.Ks, viewmats=V, width=rig.width, height=rig.height)
    ras = Rasterizer("cpu")
    assert ras.near == DEFAULT_NEAR
    with pytest.warns(RuntimeWarning, match=r"near plane \(0.01 m\)"):
        lost = ras.render(g_mm, rig_mm).alpha.numpy().copy()
    assert lost.mean() < 0.2 and ras.near_culled() > 0.5 * g.count * len(rig)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ras.render(g_mm, rig_mm)  # warned once already
        ref = ras.render(g, rig).alpha.numpy().copy()
        ras.near = scene_near_plane(g_mm, rig_mm)
        got = ras.render(g_mm, rig_mm).alpha.numpy()
    assert ras.near == pytest.approx(s * scene_near_plane(g, rig), rel=1e-4)
    assert np.abs(got - ref).max() < 1e-4 and ref.mean() > 0.9


# ------------------------------------------------------------------------------------------- 2. skew in K
def test_skewed_K_projects_with_the_full_K(device):
    # a small Gaussian at (0.3, -0.2, 3) m seen by a camera at the origin with K[0,1] = 30: its image must sit at
    # K p / z = (72.0, 25.3) px, where the lift's K^-1 puts it; the rasterizer ignored the skew and drew it at u = 74.0
    # (issue 16's K: 91.5 against 89.8). Tolerance 0.05 px on the alpha-weighted centroid (a 1 mm Gaussian: the
    # footprint is the 0.3 px^2 low-pass).
    W, H = 128, 64
    K = np.array([[100.0, 30.0, 64.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]])
    rig = CameraRig.from_arrays(Ks=K, viewmats=np.eye(4), width=W, height=H)
    p = np.array([0.3, -0.2, 3.0])
    g = Gaussians.from_arrays(
        means=[p], quats=[(1, 0, 0, 0)], scales=[(1e-3,) * 3], opacities=[0.9], colors=[(1, 1, 1)], device=device
    )
    a = Rasterizer(device).render(g, rig, mode="depth").alpha.numpy()[0].astype(np.float64)
    ii, jj = np.mgrid[0:H, 0:W]
    centroid = np.array([(a * (jj + 0.5)).sum(), (a * (ii + 0.5)).sum()]) / a.sum()
    expect = (K @ p / p[2])[:2]
    np.testing.assert_allclose(centroid, expect, atol=0.05)
    # and the lift's inverse: the rendered depth at that pixel back-projects with K^-1 onto the Gaussian (1 mm)
    i, j = np.unravel_index(np.argmax(a), a.shape)
    depth = Rasterizer(device).render(g, rig, mode="depth").depth.numpy()[0, i, j]
    ray = np.linalg.inv(K) @ np.array([expect[0], expect[1], 1.0])
    np.testing.assert_allclose(ray * depth, p, atol=1e-3)


# ------------------------------------------------------------------------------------------- 3. resolution change
def _two_sizes(tiny_dataset, cam, tmp_path, n_first=6):
    """Camera ``cam``'s stream: its first ``n_first`` frames at 160x96, the rest at 128x80."""
    frames = decode_images(tiny_dataset / "videos" / f"{cam}.mp4")
    small = [np.ascontiguousarray(f[8:88, 16:144]) for f in frames[n_first:]]
    out = tmp_path / f"{cam}.mp4"
    encode_resolution_change(frames[:n_first], small, out, gop=6)
    return out, len(frames)


def test_resolution_change_inside_a_stream_stops_at_that_frame(tiny_dataset, tiny_cameras, tmp_path):
    # the reader yielded 160x96 frames, then 128x80 ones, reported 128x80 and warned of nothing; now it stops at the
    # first frame of the other size with an error naming the file, the frame and both sizes
    from codgs_warp.codec import MotionVectorReader, ResolutionChangeError

    path, _ = _two_sizes(tiny_dataset, tiny_cameras[0], tmp_path)
    got = []
    with pytest.raises(ResolutionChangeError) as e, MotionVectorReader(path) as r:
        for fm in r:
            got.append(fm.index)
    msg = str(e.value)
    assert msg.startswith(str(path)) and "frame 6 is 128x80" in msg and "160x96" in msg, msg
    assert got == list(range(6)) and (r.width, r.height) == (160, 96)


def test_resolution_change_through_the_cli_keeps_the_frames_before(dataset_copy, tiny_cameras, tmp_path):
    import json

    from robustness_cli import assert_clean_error, run_stream

    root = dataset_copy()
    cam = tiny_cameras[1]
    path, _ = _two_sizes(root, cam, tmp_path)
    os.replace(path, root / "videos" / f"{cam}.mp4")
    out = tmp_path / "out"
    proc = run_stream(root, out, "--propagate")
    assert_clean_error(proc, f"{cam}.mp4", "frame 6 is 128x80")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 6 and metrics["complete"] is False


# ------------------------------------------------------------------------------------------- 8. variable frame rate
def test_variable_frame_rate_file_reports_every_frame(tiny_dataset, tiny_cameras, tmp_path):
    # timestamps 33 ms apart except one gap of 100 ms: every frame decodes, so none may be reported missing and the
    # indices are 0..11 (the index used to follow the timestamp: "frame 4 skipped: missing", and an index 12)
    from codgs_warp.codec import MotionVectorReader

    frames = decode_images(tiny_dataset / "videos" / f"{tiny_cameras[0]}.mp4")
    pts = [0, 33, 67, 100, 200, 233, 267, 300, 333, 367, 400, 433]
    path = tmp_path / "vfr.mp4"
    encode_variable_rate(frames, path, pts)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with MotionVectorReader(path) as r:
            got = [(fm.index, fm.kind) for fm in r]
    assert [i for i, _ in got] == list(range(12)) and r.skipped == []
    assert got[0][1] == "I" and all(k == "P" for _, k in got[1:])


# ------------------------------------------------------------------------------------------- 4. kabsch input
def _rotation(rng, angle):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def _angle(Ra, Rb):
    return math.acos(min(1.0, max(-1.0, (np.trace(Ra.T @ Rb) - 1) / 2)))


def test_kabsch_refuses_shapes_other_than_n_by_3(rng):
    # [3,N] arrays were reshaped to [-1,3] and gave a rotation 37.7 degrees off; [2,50,3] was flattened; float16 as
    # the SVD precision was accepted: each is now a ValueError naming the argument
    from codgs_warp.motion import kabsch

    src = rng.normal(size=(50, 3))
    dst = src @ _rotation(rng, 0.4).T
    with pytest.raises(ValueError, match=r"'src' must have shape \[N,3\], got \[3, 50\].*transpose"):
        kabsch(src.T, dst.T, device="cpu")
    with pytest.raises(ValueError, match=r"'dst' must have shape \[N,3\], got \[2, 25, 3\]"):
        kabsch(src, dst.reshape(2, 25, 3), device="cpu")
    with pytest.raises(ValueError, match=r"'src' must have shape \[N,3\], got \[150\]"):
        kabsch(src.ravel(), dst, device="cpu")
    with pytest.raises(ValueError, match="'svd' must be 'float64' or 'float32', got 'float16'"):
        kabsch(src, dst, svd="float16", device="cpu")
    with pytest.raises(ValueError, match="real numbers"):
        kabsch(src.astype(complex), dst, device="cpu")
    R, t = kabsch(np.zeros((0, 3)), np.zeros((0, 3)), device="cpu")  # N = 0 stays (I, 0)
    assert np.array_equal(R, np.eye(3)) and np.array_equal(t, np.zeros(3))


@pytest.mark.parametrize("svd", ["float64", "float32"])
def test_kabsch_magnitude_limits(rng, svd):
    # the stated range holds at both ends (rotation to 1e-6 rad, translation to 1e-9 of the scale) and is refused past
    # them: coordinates of 1e78 gave a rotation 60 degrees off and 1e154 NaN; an extent of 1e-100 35 degrees off
    from codgs_warp.motion import kabsch

    src = rng.uniform(-1, 1, (40, 3))
    R0 = _rotation(rng, 0.3)
    t0 = np.array([0.1, -0.2, 0.3])
    for s in (1e-30, 1e30 / 1.8):  # extent ~1e-30, |coordinate| just under 1e30
        R, t = kabsch(src * s, (src @ R0.T + t0) * s, svd=svd, device="cpu")
        assert _angle(R, R0) < 1e-6 and np.abs(t / s - t0).max() < 1e-9, s
    for s in (1e78, 1e154, 1e31):
        with pytest.raises(ValueError, match="beyond the supported magnitude 1e\\+30"):
            kabsch(src * s, (src @ R0.T + t0) * s, svd=svd, device="cpu")
    for s in (1e-31, 1e-100):
        with pytest.raises(ValueError, match="below the supported 1e-30"):
            kabsch(src * s, (src @ R0.T + t0) * s, svd=svd, device="cpu")
    # coinciding points (extent 0) are a translation, not an error
    R, t = kabsch(np.ones((5, 3)), np.ones((5, 3)) * 2, svd=svd, device="cpu")
    assert _angle(R, np.eye(3)) < 1e-12 and np.abs(t - 1).max() < 1e-12
    # far from the origin: fine to 1e-5 rad at 1e10 times the extent, a warning past 1e12 times
    R, _ = kabsch(src + 1e10, src @ R0.T + t0 + 1e10, svd=svd, device="cpu")
    assert _angle(R, R0) < 1e-5
    with pytest.warns(RuntimeWarning, match="times their extent from the origin"):
        kabsch(src + 1e14, src @ R0.T + t0 + 1e14, svd=svd, device="cpu")


# ------------------------------------------------------------------------------------------- 5. encode cache
_SETTINGS = {"fps": 30, "gop": None, "crf": 20, "preset": "veryfast", "x264_params": None}


def _small_frames(n=3):
    return [np.full((32, 32, 3), 40 * i, np.uint8) for i in range(n)]


def test_two_writers_of_one_encode_cache_do_not_collide(tmp_path, monkeypatch):
    # two runs fill one fresh cache at once; the second writer's fingerprint JSON is written and renamed while the
    # first one is delayed after json.dump: with one fixed '<cam>.json.tmp' the delayed rename found no file
    # (FileNotFoundError). Each writer now has a temporary of its own; both finish and the cache is complete.
    import json
    import threading
    import time

    import codgs_warp.io.base as base

    real_dump = json.dump
    both_dumped = threading.Barrier(2, timeout=60)

    def dump(obj, f, *a, **k):
        real_dump(obj, f, *a, **k)
        f.flush()
        both_dumped.wait()
        if threading.current_thread().name == "delayed":
            time.sleep(0.3)

    monkeypatch.setattr(base.json, "dump", dump)
    errors = []

    def run():
        try:
            base.encode_cached([("cam0", [], _small_frames)], str(tmp_path / "cache"), _SETTINGS, progress=False)
        except Exception as e:  # noqa: BLE001 - the failure is the finding
            errors.append(e)

    threads = [threading.Thread(target=run, name=n) for n in ("prompt", "delayed")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert errors == []
    assert sorted(os.listdir(tmp_path / "cache")) == ["cam0.json", "cam0.mp4"]
    monkeypatch.setattr(base.json, "dump", real_dump)
    with open(tmp_path / "cache" / "cam0.json") as f:
        assert json.load(f)["frames"] == 3


def test_kill_during_an_encode_leaves_no_part_file_for_good(tmp_path):
    # a process killed (SIGKILL) while it encodes into the cache leaves its '.part.mp4'; the next encode into that
    # cache removes it (its writer is gone) and writes the stream; nothing but the finished files remains
    import signal
    import subprocess
    import sys
    import time

    from codgs_warp.io.base import encode_cached

    cache = tmp_path / "cache"
    script = (
        "import time, numpy as np\nfrom codgs_warp.io.base import encode_cached\ndef frames():\n    for i in "
        "range(100000):\n        time.sleep(0.01)\n        yield np.full((32, 32, 3), i % 250, "
        f"np.uint8)\nencode_cached([('cam0', [], frames)], {str(cache)!r}, {_SETTINGS!r}, progress=False)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        parts = []
        while time.monotonic() < deadline and not parts:
            time.sleep(0.2)
            parts = [f for f in (os.listdir(cache) if cache.is_dir() else []) if ".part." in f]
            assert proc.poll() is None, "the writer ended before it was killed"
        assert parts, "no .part file appeared"
        time.sleep(0.5)  # frames reach the muxer
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    assert any(".part." in f for f in os.listdir(cache))  # what the kill left
    paths = encode_cached([("cam0", [], _small_frames)], str(cache), _SETTINGS, progress=False)
    assert sorted(os.listdir(cache)) == ["cam0.json", "cam0.mp4"] and os.path.isfile(paths[0])


# ------------------------------------------------------------------------------------------- 8. cache errors
def test_an_unwritable_encode_cache_says_it_is_the_encode_cache(tmp_path):
    # a cache folder that cannot be created (a file where its parent should be) gave a bare "[Errno 20] Not a
    # directory"; the message now names the folder and says it is the encode cache and how to move it
    from codgs_warp.io.base import encode_cached

    (tmp_path / "blocker").write_text("a file, not a folder")
    folder = tmp_path / "blocker" / "cache"
    with pytest.raises(OSError) as e:
        encode_cached([("cam0", [], _small_frames)], str(folder), _SETTINGS, progress=False)
    msg = str(e.value)
    assert msg.startswith(str(folder)) and "encode cache" in msg and "CODGS_WARP_CACHE" in msg, msg


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_encode_cache_says_it_is_the_encode_cache(tmp_path):
    from codgs_warp.io.base import encode_cached

    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(OSError, match="cannot write the encode cache") as e:
            encode_cached([("cam0", [], _small_frames)], str(folder), _SETTINGS, progress=False)
        assert str(e.value).startswith(str(folder))
    finally:
        folder.chmod(0o755)


def test_cli_names_the_encode_cache_it_cannot_write(tmp_path, monkeypatch):
    # a PanopticSports-layout folder whose streams must be encoded, with neither the dataset's '.codgs_cache' nor the
    # user cache writable: one error line naming the cache folder as the encode cache
    from robustness_cli import assert_clean_error, run_stream

    from codgs_warp.synth import write_dataset

    root = write_dataset(tmp_path / "pan", preset="tiny", frames=2, device="cpu", images=True, progress=False)
    (tmp_path / "pan" / ".codgs_cache").write_text("in the way")
    (tmp_path / "blocker").write_text("a file")
    monkeypatch.setenv("CODGS_WARP_CACHE", str(tmp_path / "blocker" / "cache"))
    proc = run_stream(root, tmp_path / "out", "--layout", "panoptic")
    assert_clean_error(proc, str(tmp_path / "blocker" / "cache"), "cannot write the encode cache")


# ------------------------------------------------------------------------------------------- 6. nothing can move
def _stream_warnings(root, frames=3, baselines=("static",)):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # on_misalignment="warn": these keyframes fail the alignment check on purpose; what is tested comes after it
        res = StreamController(root, "medium", device="cpu", baselines=baselines, on_misalignment="warn").run(frames)
    return res, [str(w.message) for w in caught]


def test_one_train_camera_warns_that_nothing_can_move(dataset_copy):
    # one train camera can never meet the K = 2 consensus: the codec update equals the static keyframe exactly
    # (delta PSNR 0), and the run said nothing. It now warns once, at the start, with the reason.
    from robustness_corpus import keep_train_cameras

    root = dataset_copy()
    keep_train_cameras(root, [0])
    res, msgs = _stream_warnings(root)
    hits = [m for m in msgs if "1 train camera" in m and "never move" in m]
    assert len(hits) == 1 and hits[0].startswith(str(root)), msgs
    np.testing.assert_array_equal(_psnr_series(res, "codec"), _psnr_series(res, "static"))  # the finding itself


def test_identical_train_cameras_are_named(dataset_copy):
    # a rig of two cameras that are one view (same K, pose and stream): one physical view passes the consensus
    from robustness_corpus import duplicate_train_camera, keep_train_cameras

    root = dataset_copy()
    names = keep_train_cameras(root, [0, 1])
    duplicate_train_camera(root, 0, 1)
    _, msgs = _stream_warnings(root, frames=2)
    hits = [m for m in msgs if "are one view" in m]
    assert len(hits) == 1 and f"{names[0]}, {names[1]}" in hits[0] and "1 distinct view" in hits[0], msgs


@pytest.mark.parametrize("case", ["behind", "transparent"])
def test_keyframe_nobody_can_see_warns(dataset_copy, case):
    # every Gaussian 1 km above the dome (behind every camera), or all with opacity ~2e-9: 10 dB, exit 0, no word;
    # now one warning per reason at the start (train cameras: nothing to lift; test cameras: background only)
    import warp as wp
    from robustness_corpus import edit_keyframes

    def move(g):
        g.means.assign(wp.array(g.means_numpy() + np.float32([0.0, 0.0, 1000.0]), dtype=wp.vec3, device="cpu"))

    def fade(g):
        g.opacity_logits.fill_(-20.0)

    root = dataset_copy()
    edit_keyframes(root, move if case == "behind" else fade)
    res, msgs = _stream_warnings(root, frames=2)
    if case == "behind":
        for who in ("train", "test"):
            hits = [m for m in msgs if f"inside the image of any {who} camera" in m]
            assert len(hits) == 1, (who, msgs)
    else:
        assert len([m for m in msgs if "transparent" in m]) == 1, msgs
    assert np.nanmax(_psnr_series(res, "codec")) < 15  # the numbers are as bad as before: the run now says why


def test_a_sound_configuration_warns_of_nothing(tiny_dataset):
    # the checks stay quiet on the tiny scene as written (no false alarm)
    from codgs_warp.checks import configuration_warnings
    from codgs_warp.config import UpdateConfig

    ds = open_dataset(tiny_dataset)
    assert (
        configuration_warnings(ds.train, ds.test, UpdateConfig.preset("medium"), ds.load_keyframe(0, device="cpu"))
        == []
    )


# ------------------------------------------------------------------------------------------- 8. smaller ones
def test_keyframe_of_another_size_prints_no_oracle_row(tiny_dataset, tmp_path):
    # --keyframes whose PLYs hold half the Gaussians: the run said "no oracle" yet reported an oracle whose numbers
    # were the static keyframe's; the oracle is now left out of the run (metrics.json and the summary table)
    from codgs_warp.cli.run import summary_table

    kd = tmp_path / "keyframes"
    kd.mkdir()
    for t in (0, 8):
        g = Gaussians.load_ply(tiny_dataset / "keyframes" / f"{t:06d}.ply", device="cpu")
        n = g.count // 2
        Gaussians.from_native(
            means=g.means_numpy()[:n],
            quats=g.quats_numpy()[:n],
            log_scales=g.log_scales.numpy()[:n],
            opacity_logits=g.opacity_logits.numpy()[:n],
            sh=g.sh_numpy()[:n],
            device="cpu",
        ).save_ply(kd / f"{t:06d}.ply")
    with pytest.warns(UserWarning, match="no oracle"):
        res = StreamController(
            tiny_dataset, "light", device="cpu", keyframes=kd, baselines=("static", "oracle"), on_misalignment="warn"
        ).run(3)  # half the Gaussians fail the alignment check; the oracle is tested
    d = res.to_dict()
    assert list(d["methods"]) == ["codec", "static"] and d["baselines"] == ["static"]
    assert not any(row.startswith("oracle") for row in summary_table(d).splitlines())


def test_nan_in_one_ground_truth_frame_is_skipped_with_a_warning(dataset_copy):
    # NaN means in gt/000002.npz: frame 2's motion error was dropped from the means without a word (and the oracle was
    # drawn from NaN positions); now a warning names the file and the frame, and frame 2 has neither value
    root = dataset_copy()
    p = root / "gt" / "000002.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["means"][5:9] = np.nan
    np.savez(p, **arrays)
    with pytest.warns(UserWarning, match=r"000002\.npz: the ground truth of frame 2 has NaN/Inf in 4 of"):
        res = StreamController(root, "light", device="cpu", baselines=("static", "oracle")).run(4)
    d = res.to_dict()
    assert d["methods"]["codec"]["motion_error_mm"][2] is None and d["methods"]["oracle"]["psnr"][2] is None
    assert all(d["methods"]["codec"]["motion_error_mm"][i] is not None for i in (0, 1, 3))
    assert d["methods"]["oracle"]["psnr"][3] > 50  # the next frame has its oracle again


@pytest.mark.parametrize("case", ["file", "empty", "under_a_file"])
def test_out_must_name_a_folder(tiny_dataset, tmp_path, case):
    # --out naming a file gave a bare "[Errno 17] File exists"; --out '' silently wrote to runs/<dataset>-<preset>
    from robustness_cli import assert_clean_error, run_cli

    (tmp_path / "a_file").write_text("not a folder")
    out = {"file": tmp_path / "a_file", "empty": "", "under_a_file": tmp_path / "a_file" / "run"}[case]
    proc = run_cli(
        "run",
        tiny_dataset,
        "--device",
        "cpu",
        "--out",
        out,
        "--no-video",
        "--baselines",
        "none",
        "--frames",
        "2",
        cwd=tmp_path,
    )
    line = assert_clean_error(proc, "--out")
    assert "Errno" not in line
    if case == "empty":
        assert "empty" in line and not (tmp_path / "runs").exists()
    else:
        assert str(tmp_path / "a_file") in line and (tmp_path / "a_file").read_text() == "not a folder"
