"""``codgs-warp view``: the browser camera conversion against a NumPy reference, the frame history, the player and
the overlays without a browser, then the real server in a real headless Chromium (Debian's ``chromium``).

Tolerances: camera matrices 1e-12 (float64 algebra); renders at a converted camera match the rig camera's to 1e-6
(the same float32 kernels on matrices equal to ~1e-15); screenshots are JPEG-compressed and upscaled by the
browser, so they are compared by fractions of changed pixels and PSNR, never exactly.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from codgs_warp import viz
from codgs_warp.cameras import Camera, CameraRig
from codgs_warp.motion import VoxelField
from codgs_warp.viewer.camera import fit_size, matrix_to_quat, quat_to_matrix, vertical_fov, viewer_camera, viewer_pose
from codgs_warp.viewer.compose import correspondence_segments, fit_cover, side_by_side, voxel_overlay
from codgs_warp.viewer.history import FrameHistory, HistoryFrame

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


# ------------------------------------------------------------------------------------------- NumPy reference
def _ref_rotation(wxyz) -> np.ndarray:
    """Rodrigues' formula from the quaternion's axis and angle: an independent route to the rotation matrix."""
    q = np.asarray(wxyz, np.float64) / np.linalg.norm(wxyz)
    w, v = q[0], q[1:]
    s = np.linalg.norm(v)
    if s < 1e-15:
        return np.eye(3)
    axis, angle = v / s, 2.0 * math.atan2(s, w)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def _ref_project(point, wxyz, position, fov, W, H) -> np.ndarray:
    """Pixel (u, v) of a world point seen by a viewer camera, written from the camera's axes (OpenCV: x right,
    y down, z forward): u = W/2 + f x/z with f from the vertical field of view."""
    R = _ref_rotation(wxyz)  # columns: camera axes in world coordinates
    p = R.T @ (np.asarray(point, np.float64) - np.asarray(position, np.float64))
    f = (H / 2) / math.tan(fov / 2)
    return np.array([W / 2 + f * p[0] / p[2], H / 2 + f * p[1] / p[2]])


def _project(cam: Camera, point) -> np.ndarray:
    p = cam.viewmat @ np.append(np.asarray(point, np.float64), 1.0)
    uv = cam.K @ p[:3]
    return uv[:2] / uv[2]


def test_viewer_camera_matches_the_numpy_reference(rng):
    for _ in range(50):
        q = rng.normal(size=4)
        pos = rng.normal(size=3) * 3
        fov = rng.uniform(0.2, 2.5)
        W, H = int(rng.integers(16, 2000)), int(rng.integers(16, 2000))
        cam = viewer_camera(q, pos, fov, W, H)
        np.testing.assert_allclose(quat_to_matrix(q), _ref_rotation(q), atol=1e-12)
        np.testing.assert_allclose(cam.viewmat[:3, :3] @ cam.viewmat[:3, :3].T, np.eye(3), atol=1e-12)
        R = _ref_rotation(q)
        for _ in range(5):
            pt = pos + R @ np.array([*rng.normal(size=2), rng.uniform(0.5, 5)])  # in front of the camera
            np.testing.assert_allclose(_project(cam, pt), _ref_project(pt, q, pos, fov, W, H), rtol=1e-9, atol=1e-7)


def test_viewer_camera_hand_built_cases():
    # identity orientation: the camera looks down +z with +y down, so a point above the axis lands above the centre
    cam = viewer_camera([1, 0, 0, 0], [0, 0, 0], math.radians(90), 200, 100)
    np.testing.assert_allclose(cam.K, [[50, 0, 100], [0, 50, 50], [0, 0, 1]], atol=1e-12)  # f = (H/2)/tan(45 deg)
    np.testing.assert_allclose(_project(cam, [0, 0, 5]), [100, 50], atol=1e-12)  # on axis: the image centre
    np.testing.assert_allclose(_project(cam, [0, -5, 5]), [100, 0], atol=1e-9)  # 45 deg up: the top edge (fov/2)
    np.testing.assert_allclose(_project(cam, [1, 0, 5]), [110, 50], atol=1e-9)  # right is +u
    # a quarter turn about world z: the camera's x axis points along world +y
    q = [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]
    cam = viewer_camera(q, [1, 2, 3], 1.0, 64, 64)
    np.testing.assert_allclose(np.linalg.inv(cam.viewmat)[:3, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.inv(cam.viewmat)[:3, 3], [1, 2, 3], atol=1e-12)
    with pytest.raises(ValueError, match="field of view"):
        viewer_camera([1, 0, 0, 0], [0, 0, 0], 0.0, 10, 10)
    with pytest.raises(ValueError, match="no direction"):
        viewer_camera([0, 0, 0, 0], [0, 0, 0], 1.0, 10, 10)
    with pytest.raises(ValueError, match="not positive"):
        viewer_camera([1, 0, 0, 0], [0, 0, 0], 1.0, 0, 10)


def test_matrix_to_quat_inverts_quat_to_matrix_including_half_turns(rng):
    qs = [rng.normal(size=4) for _ in range(200)]
    # half turns (trace -1: the w = 0 branch) and the identity pin the branch choice of Shepperd's method
    qs += [
        np.array(v, float)
        for v in ([0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0], [1, 0, 0, 0], [1e-9, 1, 0, 0])
    ]
    for q in qs:
        R = quat_to_matrix(q)
        q2 = matrix_to_quat(R)
        assert abs(np.linalg.norm(q2) - 1) < 1e-12 and q2[0] >= 0
        np.testing.assert_allclose(quat_to_matrix(q2), R, atol=1e-12)


def test_viser_agrees_on_its_own_camera_convention(rng):
    """viser's own SO3 (what its client camera's wxyz means) gives the same rotation as ours."""
    tf = pytest.importorskip("viser.transforms")
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(tf.SO3(q).as_matrix(), quat_to_matrix(q), atol=1e-12)
        np.testing.assert_allclose(
            np.abs(tf.SO3.from_matrix(quat_to_matrix(q)).wxyz), np.abs(matrix_to_quat(quat_to_matrix(q))), atol=1e-9
        )


def test_fit_size():
    assert fit_size(1920, 1080, 1280) == (1280, 720)
    assert fit_size(640, 480, 1280) == (640, 480)  # never upscaled
    assert fit_size(300, 3000, 100) == (10, 100)
    assert fit_size(0, 0, 64) == (1, 1)


@pytest.fixture(scope="module")
def tiny_scene():
    from codgs_warp.synth import make_scene

    return make_scene("tiny")


def test_viewer_at_a_rig_camera_reproduces_that_cameras_render(tiny_scene, device):
    """A viewer camera placed at a training camera's pose (viewer_pose -> viewer_camera, what the browser sends back
    after 'look through') renders exactly what the rig camera renders."""
    from codgs_warp import Rasterizer

    rig = tiny_scene.train_rig
    g = tiny_scene.keyframe(device)
    r = Rasterizer(device)
    for i in range(rig.count):
        cam = rig[i]
        assert abs(cam.K[0, 0] - cam.K[1, 1]) < 1e-9 and abs(cam.K[0, 2] - rig.width / 2) < 1e-9  # square, centred
        wxyz, pos, fov, aspect = viewer_pose(cam)
        assert abs(aspect - rig.width / rig.height) < 1e-12
        assert abs(fov - vertical_fov(cam.K, rig.height)) < 1e-12
        vc = viewer_camera(wxyz, pos, fov, rig.width, rig.height)
        np.testing.assert_allclose(vc.K, cam.K, atol=1e-9)
        np.testing.assert_allclose(vc.viewmat, cam.viewmat, atol=1e-9)
        want = r.render(g, rig.subset([i]), mode="rgb").rgb.numpy().copy()
        got = r.render(
            g, CameraRig.from_arrays(Ks=vc.K, viewmats=vc.viewmat, width=vc.width, height=vc.height), mode="rgb"
        ).rgb.numpy()
        assert want.std() > 0.05  # the scene is in view
        np.testing.assert_allclose(got, want, atol=1e-6)


# ------------------------------------------------------------------------------------------- history
def _frame(i: int, n: int = 100, key=(1, 0), base_nbytes: int = 0) -> HistoryFrame:
    return HistoryFrame(
        index=i,
        kind="P",
        keyframe=key,
        preset="medium",
        means=np.zeros((n, 3), np.float32),
        quats=np.zeros((n, 4), np.float32),
        base=object(),
        base_nbytes=base_nbytes,
    )


def test_history_keeps_frames_within_the_limit_oldest_out():
    per = _frame(0).nbytes
    assert per == 100 * 28  # means + quats: 28 bytes per Gaussian
    h = FrameHistory(limit_bytes=3 * per + 1000)
    for i in range(3):
        h.add(_frame(i, base_nbytes=1000))
    assert h.indices() == [0, 1, 2] and h.nbytes == 3 * per + 1000  # the keyframe counted once for its GOP
    h.add(_frame(3, base_nbytes=1000))
    assert h.indices() == [1, 2, 3] and h.evicted == 1
    h.add(_frame(4, key=(1, 4), base_nbytes=1000))  # a new keyframe: its copy counts too
    assert h.indices() == [3, 4] and h.nbytes == 2 * per + 2000 and h.keyframes == 2
    h.add(_frame(5, key=(1, 4), base_nbytes=1000))
    assert h.indices() == [4, 5] and h.keyframes == 1  # frame 3 left, and with it the first keyframe
    assert h.nearest(100) == 5 and h.nearest(0) == 4 and h.get(3) is None
    h.drop_from(5)
    assert h.indices() == [4] and h.nbytes == per + 1000
    h.add(_frame(4, key=(2, 4), base_nbytes=500))  # replaced by a restart's frame
    assert h.indices() == [4] and h.nbytes == per + 500 and h.keyframes == 1


def test_history_keeps_the_newest_frame_whatever_the_limit():
    h = FrameHistory(limit_bytes=10)
    h.add(_frame(0))
    h.add(_frame(1))
    assert h.indices() == [1]
    h.add(_frame(2), keep=(1,))  # the frame on display is not dropped for the one streamed ahead
    assert h.indices() == [1, 2]
    h.add(_frame(3), keep=(2, None))
    assert h.indices() == [2, 3]
    with pytest.raises(ValueError):
        FrameHistory(0)


# ------------------------------------------------------------------------------------------- overlays
def _field(rng, V: int = 30, scale: float = 0.1) -> VoxelField:
    R = np.tile(np.eye(3), (V, 1, 1))
    valid = rng.uniform(size=V) > 0.3
    return VoxelField(
        scale=scale,
        centers=rng.normal(size=(V, 3)),
        R=R,
        t=rng.normal(size=(V, 3)) * 1e-3,
        rho=rng.uniform(0, 1e-3, V),
        eta=rng.uniform(size=V),
        count=rng.integers(1, 50, V).astype(np.int32),
        n_cams=np.full(V, 2, np.int32),
        camera_mask=np.full(V, 3, np.int64),
        valid=valid,
        moving=valid,
    )


def test_voxel_overlay_uses_the_figures_colours_and_displacements(rng):
    f = _field(rng)
    ov = voxel_overlay(f, exaggerate=10.0)
    rgb, (lo, hi), label = viz.voxel_colours(f, "motion")
    assert "mm" in label
    valid = f.valid
    assert ov["valid"] == valid.sum() and len(ov["points"]) == valid.sum()
    np.testing.assert_array_equal(ov["colors"], (rgb[valid] * 255 + 0.5).astype(np.uint8))
    d = viz.voxel_displacements(f)[valid]
    np.testing.assert_allclose(ov["segments"][:, 1] - ov["segments"][:, 0], 10.0 * d, atol=1e-6)
    mm = np.linalg.norm(d, axis=1) * 1e3
    assert abs(lo - mm.min()) < 1e-9 and abs(hi - mm.max()) < 1e-9  # colour scale over the valid voxels
    # the invalid voxels are grey, and only drawn when asked for
    rgb_all = viz.voxel_colours(f, "motion")[0]
    np.testing.assert_allclose(rgb_all[~valid], 0.62)
    assert len(voxel_overlay(f, show_invalid=True)["points"]) == len(valid)


def test_voxel_colours_are_those_of_plot_voxel_field(rng):
    """plot_voxel_field now takes its values from viz.voxel_values: the colours of its valid arrows are
    viz.voxel_colours'."""
    f = _field(rng)
    fig = viz.plot_voxel_field(f, color_by="rho", view="top")
    quiver = [c for ax in fig.axes for c in ax.collections if type(c).__name__ == "Quiver"][0]
    order = np.argsort(f.centers[f.valid][:, 2])  # the top view draws low voxels first
    want = viz.voxel_colours(f, "rho")[0][f.valid][order]
    np.testing.assert_allclose(quiver.get_facecolors()[:, :3], want, atol=1e-9)


def test_correspondence_segments_colour_by_camera(rng):
    P = 500
    ps = rng.normal(size=(P, 3))
    pd = ps + rng.normal(size=(P, 3)) * 1e-3
    cam = rng.integers(0, 5, P)
    pts, col = correspondence_segments(ps, pd, cam, 5, exaggerate=20.0, max_segments=None)
    np.testing.assert_allclose(pts[:, 0], ps, atol=1e-6)
    np.testing.assert_allclose(pts[:, 1] - pts[:, 0], 20.0 * (pd - ps), atol=1e-5)
    pal = (viz.camera_colours(5) * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(col[:, 0], pal[cam])
    assert len(correspondence_segments(ps, pd, cam, 5, max_segments=100)[0]) == 100


def test_fit_cover_and_side_by_side():
    img = np.zeros((50, 100, 3), np.uint8)
    img[:, :50] = 200
    out = fit_cover(img, 60, 100)  # scaled to 100 rows -> 200 columns, centre 60 kept
    assert out.shape == (100, 60, 3) and out[:, :25].mean() > 150 and out[:, 35:].mean() < 50
    out = fit_cover(img, 300, 50, background=(9, 9, 9))  # narrower than the box: padded
    assert out.shape == (50, 300, 3) and (out[:, :100] == 9).all() and (out[:, 100:150] == 200).all()
    s = side_by_side(np.zeros((4, 5, 3), np.uint8), np.zeros((4, 6, 3), np.uint8))
    assert s.shape == (4, 11, 3) and (s[:, 4:6] == 255).all()
    with pytest.raises(ValueError):
        side_by_side(np.zeros((4, 5, 3), np.uint8), np.zeros((3, 5, 3), np.uint8))


# ------------------------------------------------------------------------------------------- the player
@pytest.fixture(scope="module")
def demo_cache(tmp_path_factory):
    """The demo dataset (tiny scene, 12 frames, GOP 8) in a private cache folder, as `view --demo` makes it."""
    from codgs_warp.synth.cache import DEMO_FRAMES, DEMO_GOP, synthetic_dataset

    root = tmp_path_factory.mktemp("viewer-cache")
    path = synthetic_dataset(
        "tiny", frames=DEMO_FRAMES, gop=DEMO_GOP, seed=0, device="cpu", root=str(root), name="demo-tiny", progress=False
    )
    return str(root), path


def test_player_streams_steps_seeks_loops_and_restarts_with_another_preset(demo_cache):
    # Longer than 60 lines: one player session, step by step (stream, step, seek, loop, restart); each check needs
    # the state the previous steps left, which a split into tests would rebuild from the start each time.
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController
    from codgs_warp.viewer.compose import ViewRenderer
    from codgs_warp.viewer.player import StreamPlayer

    ds = open_dataset(demo_cache[1])
    p = StreamPlayer(ds, "medium", device="cpu", playing=False, speed=4.0)
    seen = []
    p.add_listener(lambda: seen.append(None if p.current is None else p.current.index))
    p.start()
    try:
        assert p.wait_for(lambda: p.current is not None, 120)
        assert p.current.index == 0 and p.current.kind == "I"
        time.sleep(0.5)
        assert p.status()["produced"] == 0  # paused: the stream does not run ahead
        p.step(+1)
        assert p.wait_for(lambda: p.current.index == 1, 60)
        f1 = p.current
        assert f1.kind == "P" and f1.motions is not None and len(f1.motions) == ds.train.count
        assert f1.correspondences[0].shape[1] == 3 and f1.voxel_fields and f1.voxel_fields[0].scale > 0
        assert {"decode", "depth", "lift", "voxels", "kabsch", "update", "render", "end_to_end"} <= set(f1.ms)
        assert math.isfinite(f1.metrics["psnr"]) and math.isfinite(f1.metrics["motion_error_mm"])
        # the frames match a plain StreamController run (the viewer shows the library's stream, nothing else)
        ctl = StreamController(ds, "medium", device="cpu")
        for _fr in ctl.stream(2):
            pass
        np.testing.assert_array_equal(f1.means, ctl.gaussians.means_numpy())
        np.testing.assert_array_equal(f1.quats, ctl.gaussians.quats_numpy())
        # the renderer draws the held frame's Gaussians: its render at a train camera is that camera's render
        r = ViewRenderer("cpu", ds.background)
        img, depth = r.render(f1, ds.train[0], depth=True)
        from codgs_warp import render as render_fn

        want = render_fn(ctl.gaussians, ds.train.subset([0]), mode="rgb", background=ds.background).rgb[0]
        assert np.abs(img.astype(float) - np.clip(want, 0, 1) * 255).max() <= 0.5 + 1e-3
        assert depth.shape == img.shape[:2] and (depth > 0).all()
        p.step(+1)
        p.step(+1)  # paused, steps add up even before the first one has streamed its frame
        assert p.wait_for(lambda: p.current.index == 3, 60)
        static, _ = r.render(f1, ds.train[0], static=True)  # the keyframe as loaded
        key = render_fn(
            ds.load_keyframe(0, device="cpu"), ds.train.subset([0]), mode="rgb", background=ds.background
        ).rgb[0]
        assert np.abs(static.astype(float) - np.clip(key, 0, 1) * 255).max() <= 0.5 + 1e-3
        # play to the end: every frame streamed once and held
        p.play()
        assert p.wait_for(lambda: p.status()["produced"] == ds.num_frames - 1, 120)
        assert p.wait_for(lambda: len(p.history) == ds.num_frames, 10)
        # with loop on, playback goes around from memory: frame 0 shows again without a new run
        runs = p.status()["run"]
        assert p.wait_for(lambda: p.current.index == 0, 30)
        assert p.status()["run"] == runs
        p.seek(5)
        assert p.wait_for(lambda: p.current.index == 5 and not p.playing, 10)
        p.step(-1)
        assert p.wait_for(lambda: p.current.index == 4, 10)
        # another preset: restart from the last I-frame at or before the playhead (8 for frame 9), playhead kept
        p.seek(9)
        assert p.wait_for(lambda: p.current.index == 9, 10)
        old9 = p.current
        assert p.last_keyframe(9) == 8 and p.last_keyframe(7) == 0
        p.set_preset("heavy")
        assert p.wait_for(lambda: p.current is not old9 and p.current.index == 9, 120)
        assert p.current.preset == "heavy" and p.current.run > old9.run
        assert p.history.get(8).preset == "heavy" and p.history.get(7).preset == "medium"
        assert p.history.get(10) is None  # paused: nothing streamed past the playhead
        assert len(p.current.voxel_fields) == 3  # heavy has three scales
        assert seen and seen[0] == 0
    finally:
        alive = p.stop()
    assert not alive  # stop() names the threads still alive after it waited: none


def test_player_memory_limit_drops_old_frames_and_streams_them_again(demo_cache):
    from codgs_warp.io import open_dataset
    from codgs_warp.viewer.player import StreamPlayer

    ds = open_dataset(demo_cache[1])
    g = ds.load_keyframe(0, device="cpu")
    per_frame = g.count * 28
    # room for the keyframe copy and a few frames (overlays included), far from all twelve
    limit_mb = (g.count * (12 + 16 + 12 + 4 + 12 * g.sh_coeffs) + 6 * per_frame + 400_000) / 2**20
    p = StreamPlayer(ds, "light", device="cpu", playing=True, speed=4.0, loop=False, history_mb=limit_mb)
    p.start()
    try:
        # no loop: playback stops on the last frame (one frame period after showing it)
        assert p.wait_for(lambda: p.current is not None and p.current.index == ds.num_frames - 1 and not p.playing, 180)
        st = p.status()
        assert st["produced"] == ds.num_frames - 1
        assert st["evicted"] > 0 and st["history_bytes"] <= p.history.limit_bytes and 0 not in p.history
        p.seek(0)  # the nearest held frame
        first = p.history.indices()[0]
        assert p.wait_for(lambda: p.current.index == first, 10)
        p.step(-1)  # frames before it are gone: it stays
        time.sleep(0.3)
        assert p.current.index == first
        p.seek(ds.num_frames - 1)
        assert p.wait_for(lambda: p.current.index == ds.num_frames - 1, 10)
        p.play()  # at the end without loop, play starts again at frame 0, which must be streamed again
        assert p.wait_for(lambda: p.current.index == 0, 120)
        assert p.status()["run"] > 1
    finally:
        p.stop()


def test_player_reports_a_stream_error_and_keeps_what_it_has(demo_cache, tmp_path):
    """A keyframe that is missing at an I-frame stops the producer with a one-line error; frames before stay."""
    import shutil

    from codgs_warp.io import open_dataset
    from codgs_warp.viewer.player import StreamPlayer

    ds = open_dataset(demo_cache[1])
    kdir = tmp_path / "keys"
    kdir.mkdir()
    shutil.copy(os.path.join(demo_cache[1], "keyframes", "000000.ply"), kdir / "000000.ply")  # no 000008.ply
    p = StreamPlayer(ds, "light", device="cpu", keyframes=str(kdir), speed=4.0, loop=False)
    p.start()
    try:
        assert p.wait_for(lambda: p.error is not None, 120)
        assert "000008" in p.error or "frame 8" in p.error
        assert p.history.indices() == list(range(8))
    finally:
        p.stop()


def test_view_without_viser_says_how_to_install_it(monkeypatch, capsys):
    from codgs_warp import cli

    monkeypatch.setitem(sys.modules, "viser", None)  # import viser -> ImportError
    rc = cli.main(["view", "--demo"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and 'pip install -e ".[view]"' in err


# ------------------------------------------------------------------------------------------- the real server
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _chromium():
    from browser import find_chromium

    exe = find_chromium()
    if exe is None:
        msg = "Debian's chromium is not installed (apt-get install chromium); .ci/run installs it"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return exe


class ViewServer:
    """`python -m codgs_warp view --demo` in a subprocess, on a free port."""

    def __init__(self, cache_root: str, *extra: str):
        pytest.importorskip("viser")
        self.port = _free_port()
        env = dict(os.environ, CODGS_WARP_CACHE=cache_root, PYTHONUNBUFFERED="1", CUDA_VISIBLE_DEVICES="")
        self.cmd = [
            sys.executable,
            "-m",
            "codgs_warp",
            "view",
            "--demo",
            "--device",
            "cpu",
            "--port",
            str(self.port),
            *extra,
        ]
        # Ctrl-C must reach it even when this run's shell ignores SIGINT for background jobs
        self.proc = subprocess.Popen(
            self.cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=ROOT,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        self.env = env
        line = ""
        end = time.monotonic() + 120
        while time.monotonic() < end:
            line = self.proc.stdout.readline()
            if not line:
                break
            m = re.search(r"(http://127\.0\.0\.1:\d+)", line)
            if m:
                self.url = m.group(1)
                return
        self.proc.kill()
        raise AssertionError(f"the viewer did not start: {line!r} {self.proc.stderr.read()}")

    def stop(self, sig=signal.SIGTERM) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return self.proc.returncode, err


def _control(label: str) -> str:
    """JavaScript for the input element of the viser control labelled ``label``."""
    return (
        "document.getElementById(([...document.querySelectorAll('label')].find(l => l.textContent.trim() === "
        f"{json.dumps(label)})"
        " || {}).htmlFor)"
    )


def _panel_text(b) -> str:
    return b.evaluate("document.body.innerText")


def _frame_shown(b) -> int | None:
    m = re.search(r"frame (\d+) of 0", _panel_text(b))
    return int(m.group(1)) if m else None


def _scene(shot: np.ndarray) -> np.ndarray:
    """The canvas left of the panel and below the notification corner: where the render shows unobstructed."""
    H, W = shot.shape[:2]
    return shot[H // 4 : H - 40, 60 : int(W * 0.55)].astype(np.float64)


def _colourful(region: np.ndarray) -> float:
    """Share of pixels that are neither the page's white nor the scene's black background (drawn splats)."""
    mx, mn = region.max(2), region.min(2)
    return float(((mx > 40) & (mn < 235)).mean())


def _settled(b, *, timeout: float = 60.0, pause: float = 1.0) -> np.ndarray:
    """A screenshot once two in a row agree (the full-resolution render at rest has arrived)."""
    end = time.monotonic() + timeout
    prev = b.screenshot()
    while True:
        time.sleep(pause)
        cur = b.screenshot()
        if np.abs(_scene(cur) - _scene(prev)).mean() < 0.05:
            return cur
        if time.monotonic() > end:
            raise AssertionError("the view did not settle")
        prev = cur


@pytest.fixture(scope="module")
def server(demo_cache):
    s = ViewServer(demo_cache[0], "--paused", "--max-size", "384")
    yield s
    if s.proc.poll() is None:
        s.proc.kill()
        s.proc.communicate()


@pytest.fixture(scope="module")
def page(server):
    from browser import Browser

    with Browser(_chromium(), width=960, height=640) as b:
        b.goto(server.url)
        b.wait_for("document.querySelector('canvas') !== null", 60)
        b.wait_for("document.body.innerText.includes('frame 0 of 0')", 90)
        yield b


def test_browser_page_draws_the_scene(page):
    shot = _settled(page)
    assert _colourful(_scene(shot)) > 0.2  # splats, not the page's empty canvas
    assert "PSNR" in _panel_text(page) and "preset medium" in _panel_text(page)


def test_browser_look_through_a_train_camera_shows_that_cameras_render(page, demo_cache):
    """Look through train camera 3 with the page's own dropdown: the canvas shows our render of that camera (the
    browser's round trip of the pose and fov through viser's camera convention), not another camera's."""
    from codgs_warp import render as render_fn
    from codgs_warp.io import open_dataset

    page.click(*page.element_centre(_control("Frustums")))  # frustum lines would cover the comparison
    page.choose(_control("Look through"), "train 3")
    shot = _settled(page)
    ds = open_dataset(demo_cache[1])
    g = ds.load_keyframe(0, device="cpu")  # paused at frame 0: the keyframe
    H, W = shot.shape[:2]

    def canvas_view(i):
        """Our render of train camera i as the canvas shows it: same vertical fov, centred, canvas aspect."""
        cam = ds.train[i]
        wxyz, pos, fov, _ = viewer_pose(cam)
        vc = viewer_camera(wxyz, pos, fov, W // 2, H // 2)
        rgb = render_fn(
            g,
            CameraRig.from_arrays(Ks=vc.K, viewmats=vc.viewmat, width=vc.width, height=vc.height),
            mode="rgb",
            background=ds.background,
        ).rgb[0]
        import cv2

        return cv2.resize((np.clip(rgb, 0, 1) * 255).astype(np.uint8), (W, H), interpolation=cv2.INTER_LINEAR)

    def psnr(a, b):
        return 10 * math.log10(255.0**2 / max(np.mean((_scene(a) - _scene(b)) ** 2), 1e-9))

    target = list(ds.train.names).index("3")
    mine = psnr(shot, canvas_view(target))
    others = [psnr(shot, canvas_view(i)) for i in range(ds.train.count) if i != target]
    assert mine > 30.0 and mine > max(others) + 10.0, (mine, others)  # measured 43 dB against 17 dB
    page.click(*page.element_centre(_control("Frustums")))


def test_browser_orbit_with_the_mouse_changes_the_view(page):
    before = _settled(page)
    W, H = page.width, page.height
    page.drag(W * 0.3, H * 0.55, W * 0.3 + 120, H * 0.55 + 30)
    after = _settled(page)
    diff = np.abs(_scene(after) - _scene(before)).max(2)
    assert (diff > 40).mean() > 0.1


def test_browser_step_play_and_pause_advance_the_frame(page):
    before = _settled(page)
    f0 = _frame_shown(page)
    page.click_button("Step forward")
    page.wait_for(f"document.body.innerText.includes('frame {f0 + 1} of 0')", 60)
    page.click_button("Step forward")
    page.wait_for(f"document.body.innerText.includes('frame {f0 + 2} of 0')", 60)
    after = _settled(page)
    diff = np.abs(_scene(after) - _scene(before)).max(2)
    assert (diff > 25).mean() > 0.002, "the image did not change after two frames"
    page.click_button("Play")
    f = _frame_shown(page)
    end = time.monotonic() + 60
    while _frame_shown(page) == f and time.monotonic() < end:
        time.sleep(0.3)
    assert _frame_shown(page) != f, "playing did not advance the frame"
    page.click_button("Pause")
    page.wait_for("document.body.innerText.includes('paused')", 20)


def test_browser_overlays_draw_on_a_p_frame(page):
    while _frame_shown(page) in (0, 8):  # I-frames have no motion
        page.click_button("Step forward")
        time.sleep(1.5)
    before = _settled(page)
    page.click(*page.element_centre(_control("Voxel motion field")))
    page.wait_for("document.body.innerText.includes('valid of')", 30)
    with_voxels = _settled(page)
    assert (np.abs(_scene(with_voxels) - _scene(before)).max(2) > 40).mean() > 0.0005
    page.click(*page.element_centre(_control("Motion vectors")))
    page.wait_for(
        "[...document.querySelectorAll('img')].some(i => i.naturalWidth > 100 && i.offsetParent !== null)", 60
    )
    for lab in ("Voxel motion field", "Motion vectors"):
        page.click(*page.element_centre(_control(lab)))


def test_browser_side_by_side_with_the_static_keyframe(page):
    page.choose(_control("Show"), "stream | keyframe")
    shot = _settled(page)
    H, W = shot.shape[:2]
    rows = slice(H // 4, H - 40)
    divider = shot[rows, W // 2 - 1 : W // 2 + 1].min(axis=(1, 2))  # the white line between the halves
    assert (divider > 200).mean() > 0.9
    assert (
        _colourful(shot[rows, 60 : W // 2 - 10].astype(float)) > 0.2
        and _colourful(shot[rows, W // 2 + 10 : W // 2 + 120].astype(float)) > 0.2
    )
    page.choose(_control("Show"), "stream")
    back = _settled(page)
    assert (back[rows, W // 2 - 1 : W // 2 + 1].min(axis=(1, 2)) > 200).mean() < 0.5


def test_browser_second_tab_sees_the_same_stream_and_closing_it_stops_nothing(page, server):
    from browser import Browser

    f = _frame_shown(page)
    with Browser(_chromium(), width=800, height=600) as b2:
        b2.goto(server.url)
        b2.wait_for(f"document.body.innerText.includes('frame {f} of 0')", 90)
        shot = _settled(b2)
        assert _colourful(_scene(shot)) > 0.2
    # that tab is gone: the server and the first tab go on
    time.sleep(1.0)
    assert server.proc.poll() is None
    page.click_button("Step forward")
    page.wait_for(f"document.body.innerText.includes('frame {f + 1} of 0')", 60)


def test_browser_preset_change_restarts_from_the_last_i_frame(page):
    f = _frame_shown(page)
    page.choose(_control("Preset"), "light")
    page.wait_for("document.body.innerText.includes('preset light')", 120)
    assert _frame_shown(page) == f  # the playhead stays on its frame, now computed with the new preset


def test_second_server_on_the_same_port_refuses_and_sigterm_stops_cleanly(server, demo_cache):
    env = dict(os.environ, CODGS_WARP_CACHE=demo_cache[0], CUDA_VISIBLE_DEVICES="")
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "codgs_warp", "view", "--demo", "--device", "cpu", "--port", str(server.port)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
    )
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("codgs-warp: error")]
    assert len(lines) == 1 and "already in use" in lines[0] and str(server.port) in lines[0], r.stderr
    assert "Traceback" not in r.stderr and time.monotonic() - t0 < 60
    assert server.proc.poll() is None  # the first server is untouched
    rc, err = server.stop()
    assert rc == 0 and "terminated" in err and "Traceback" not in err, err
    with socket.socket() as s:  # the port is free again
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", server.port))


def test_ctrl_c_stops_the_viewer_cleanly(demo_cache):
    s = ViewServer(demo_cache[0], "--paused")
    rc, err = s.stop(signal.SIGINT)
    assert rc == 0 and "interrupted, server stopped" in err and "Traceback" not in err, err
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", s.port))


@pytest.mark.slow
def test_ctrl_c_with_a_browser_connected_stops_cleanly_20_times(demo_cache):
    """Issue 24 point 7: Ctrl-C printed ``terminate called without an active exception`` (SIGABRT) about one time in
    four: the shutdown waited 2 s for a render thread and the process exited while a full-resolution render (seconds
    on the CPU) was still running. Here a tab at 1600x1200 with --max-size 2048 keeps such renders in flight; every
    one of 20 starts and stops must exit 0, say it stopped, and never abort (5 of 6 aborted before the fix)."""
    from browser import Browser

    with Browser(_chromium(), width=1600, height=1200) as b:
        for i in range(20):
            s = ViewServer(demo_cache[0], "--max-size", "2048", *(("--paused",) if i % 2 else ()))
            b.goto(s.url)
            b.wait_for("document.querySelector('canvas') !== null", 60)
            time.sleep(1.0 + (i % 4))
            rc, err = s.stop(signal.SIGINT)
            assert rc == 0 and "interrupted, server stopped" in err, (i, rc, err[-2000:])
            assert "terminate called" not in err and "Traceback" not in err and "did not stop" not in err, (
                i,
                err[-2000:],
            )
            b.goto("about:blank")
