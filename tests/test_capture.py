"""Your own capture: the COLMAP layout, keyframes as users have them, re-encoding of camera videos and the
alignment check, on fixtures exported by ``codgs-warp synth --layout colmap|panoptic|n3dv`` (tiny preset, CPU).

The COLMAP fixture's videos are re-encoded here with B-frames and three references (x264's defaults, as cameras
and N3DV's files are), so the layout must re-encode them once to low delay before streaming.
"""

from __future__ import annotations

import json
import os
import re
import shutil

import av
import cv2
import numpy as np
import pytest
import warp as wp

from codgs_warp.alignment import check_alignment, first_frames
from codgs_warp.cli import main
from codgs_warp.codec import check_low_delay, encode_video
from codgs_warp.codec.encode import iter_video_frames
from codgs_warp.codec.synthetic import translating_frames
from codgs_warp.gaussians import Gaussians
from codgs_warp.io import detect_layout, open_dataset, user_cache_dir
from codgs_warp.io.colmap import ColmapCamera, ColmapImage, read_model, rotmat_to_qvec, write_model
from codgs_warp.io.keyframes import open_keyframes, write_inria_output
from codgs_warp.io.videos import stream_problem
from codgs_warp.metrics import psnr
from codgs_warp.stream import StreamController
from codgs_warp.synth import make_scene
from codgs_warp.synth.export import _write_params
from codgs_warp.synth.geometry import axis_angle_matrix

FRAMES = 5


def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _bframes(path, frames, fps=30, size=None):
    """Re-encode ``frames`` to ``path`` with B-frames and 3 references (x264 defaults), as cameras write them."""
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        h, w = frames[0].shape[:2] if size is None else (size[1], size[0])
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = {"preset": "medium", "crf": "16", "x264-params": "bframes=3:ref=3:b-adapt=0"}
        for i, f in enumerate(frames):
            if size is not None:
                f = cv2.resize(f, size, interpolation=cv2.INTER_CUBIC)
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = i
            for pk in s.encode(vf):
                c.mux(pk)
        for pk in s.encode(None):
            c.mux(pk)


def _frames(path):
    return list(iter_video_frames(str(path)))


def _listing(root):
    return sorted(
        (
            os.path.relpath(os.path.join(d, f), root),
            os.path.getsize(os.path.join(d, f)),
            os.stat(os.path.join(d, f)).st_mtime_ns,
        )
        for d, _, fs in os.walk(root)
        for f in fs
    )


@pytest.fixture(scope="module")
def export_colmap(tmp_path_factory):
    """``synth --layout colmap`` (binary model, PINHOLE), 5 frames, low-delay videos with one I-frame."""
    out = tmp_path_factory.mktemp("export") / "colmap"
    assert main(["synth", str(out), "--layout", "colmap", "--frames", str(FRAMES), "--device", "cpu", "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def bframe_capture(export_colmap, tmp_path_factory):
    """The COLMAP export with every video re-encoded with B-frames (a camera's own file)."""
    cap = tmp_path_factory.mktemp("capture") / "bframes"
    shutil.copytree(export_colmap, cap)
    for v in sorted((cap / "videos").iterdir()):
        _bframes(v, _frames(v))
    assert "B" in check_low_delay(str(cap / "videos" / "cam01.mp4")).kinds
    return cap


@pytest.fixture(scope="module", params=["bin", "txt"])
def bframe_capture_form(request, bframe_capture, tmp_path_factory):
    """The B-frame capture with its model in binary form, or converted to the text form (the .bin files removed)."""
    if request.param == "bin":
        return bframe_capture
    cap = tmp_path_factory.mktemp("capture") / "bframes_txt"
    shutil.copytree(bframe_capture, cap)
    model = read_model(cap)
    for f in ("cameras", "images", "points3D"):
        os.remove(cap / "sparse" / "0" / f"{f}.bin")
    write_model(cap / "sparse" / "0", model, text=True)
    return cap


# ---------------------------------------------------------------------------------------------------------
# the "done when": a COLMAP capture with B-frame videos and an INRIA output folder streams


def test_colmap_capture_with_bframes_streams_and_reports_the_held_out_camera(bframe_capture_form, tmp_path, capsys):
    bframe_capture = bframe_capture_form
    assert os.path.isfile(
        bframe_capture / "sparse" / "0" / ("cameras.txt" if "txt" in bframe_capture.name else "cameras.bin")
    )
    before = _listing(bframe_capture)
    out = tmp_path / "run"
    rc, stdout, err = _cli(
        [
            "run",
            bframe_capture,
            "--keyframes",
            bframe_capture / "model",
            "--test-cameras",
            "cam00",
            "--device",
            "cpu",
            "--baselines",
            "static",
            "--out",
            out,
        ],
        capsys,
    )
    assert rc == 0, err
    # the one-line notice: what was done, why, where it is kept (the user cache, not the capture folder)
    notice = [line for line in err.splitlines() if "re-encoded once to low-delay H.264" in line]
    assert len(notice) == 1 and "5 of 5 train videos" in notice[0] and "has B-frames" in notice[0]
    assert f"kept in {os.path.join(user_cache_dir(), 'datasets')}" in notice[0]
    assert _listing(bframe_capture) == before  # nothing written into the capture: a read-only folder works
    m = json.loads((out / "metrics.json").read_text())
    assert m["layout"] == "colmap" and m["frames"] == FRAMES and m["test_cameras"] == 1 and m["train_cameras"] == 5
    assert (
        m["alignment"]["ok"]
        and m["alignment"]["psnr"] > 28
        and m["alignment"]["cameras"] == ["cam01", "cam02", "cam03", "cam04", "cam05"]
    )
    assert "INRIA output" in m["keyframe_source"] and "iteration_30000" in m["keyframe_source"]
    psnr = m["methods"]["codec"]["psnr"]
    assert all(p is not None and p > 25 for p in psnr)  # against cam00's decoded original frames
    assert all(s is not None and 0.5 < s <= 1 for s in m["methods"]["codec"]["ssim"])
    assert (
        "alignment check: keyframe vs decoded frame 0" in stdout
        and "(ok: threshold " in stdout
        and "best wrong camera" in stdout
    )
    # the streams that ran are low delay and live in the cache; a second open reuses them (no re-encode)
    ds = open_dataset(bframe_capture, test_cameras=["cam00"], progress=False)
    vids = ds.train_videos
    assert all(v.startswith(user_cache_dir()) for v in vids)
    chk = check_low_delay(vids[0])
    assert chk.problem() is None and chk.kinds == "I" + "P" * (FRAMES - 1)
    stamps = [os.stat(v).st_mtime_ns for v in vids]
    assert open_dataset(bframe_capture, test_cameras=["cam00"], progress=False).train_videos == vids
    assert [os.stat(v).st_mtime_ns for v in vids] == stamps


def test_binary_and_text_models_give_the_same_rig(export_colmap, tmp_path, capsys):
    """pins: the text form of the same model (SIMPLE_PINHOLE cameras, from synth --colmap-format txt) reads to the
    rig of the binary PINHOLE export: names, K and viewmats within 1e-9; low-delay videos are used as they are."""
    txt = tmp_path / "txt"
    rc, _, err = _cli(
        [
            "synth",
            txt,
            "--layout",
            "colmap",
            "--colmap-format",
            "txt",
            "--camera-model",
            "SIMPLE_PINHOLE",
            "--frames",
            2,
            "--device",
            "cpu",
            "--quiet",
        ],
        capsys,
    )
    assert rc == 0, err
    assert sorted(os.listdir(txt / "sparse" / "0")) == ["cameras.txt", "images.txt", "points3D.txt"]
    assert "SIMPLE_PINHOLE" in (txt / "sparse" / "0" / "cameras.txt").read_text()
    a = open_dataset(export_colmap, progress=False)
    b = open_dataset(txt, progress=False)
    assert detect_layout(str(txt)) == "colmap" and a.layout == b.layout == "colmap"
    for ra, rb in ((a.train, b.train), (a.test, b.test)):
        assert ra.names == rb.names and (ra.width, ra.height) == (rb.width, rb.height) == (160, 96)
        np.testing.assert_allclose(ra.Ks, rb.Ks, atol=1e-9)
        np.testing.assert_allclose(ra.viewmats, rb.viewmats, atol=1e-9)
    assert a.test.names == ("cam00",)  # the default held-out camera: the first by name
    # the export's streams are low delay already: used as they are, nothing re-encoded
    assert a.train_videos == [str(export_colmap / "videos" / f"{n}.mp4") for n in a.train.names]
    assert a.notes == []
    # the export's rig is the synthetic scene's
    rig = make_scene("tiny").rig
    np.testing.assert_allclose(a.train.viewmats, rig.viewmats[1:], atol=1e-9)
    np.testing.assert_allclose(a.train.Ks, rig.Ks[1:], atol=1e-9)


def test_test_cameras_by_name_or_index(export_colmap):
    ds = open_dataset(export_colmap, test_cameras=["2", "cam04"], progress=False)
    assert ds.test.names == ("cam02", "cam04") and ds.train.names == ("cam00", "cam01", "cam03", "cam05")
    with pytest.raises(
        ValueError,
        match=r"test camera\(s\) \['cam9'\] are neither a camera name nor an index 0..5 \(cameras: cam00, cam01",
    ):
        open_dataset(export_colmap, test_cameras=["cam9"])
    with pytest.raises(ValueError, match="every camera .6. is a test camera"):
        open_dataset(export_colmap, test_cameras=[str(i) for i in range(6)])


def test_videos_and_images_that_do_not_pair_up(export_colmap, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(export_colmap, cap)
    os.rename(cap / "videos" / "cam05.mp4", cap / "videos" / "extra.mp4")
    with pytest.warns(UserWarning) as rec:
        ds = open_dataset(cap, progress=False)
    msgs = [str(w.message) for w in rec]
    assert any("1 COLMAP image(s) have no video" in m and "cam05.png" in m for m in msgs)
    assert any("1 video(s) are not in the COLMAP model and are left out: extra" in m for m in msgs)
    assert ds.train.names == ("cam01", "cam02", "cam03", "cam04")
    # images of several frames of one camera in a folder per camera: the first by name calibrates it
    m = read_model(cap / "sparse" / "0")
    ims = {}
    for k, im in m.images.items():
        stem = os.path.splitext(im.name)[0]
        ims[k] = ColmapImage(k, im.qvec, im.tvec, im.camera_id, f"{stem}/000000.png", im.xys, im.point3d_ids)
        ims[100 + k] = ColmapImage(100 + k, im.qvec, im.tvec + 0.5, im.camera_id, f"{stem}/000001.png")
    m.images = ims
    write_model(cap / "sparse" / "0", m)
    with pytest.warns(UserWarning) as rec:
        ds2 = open_dataset(cap, progress=False)
    msgs = [str(w.message) for w in rec]
    assert any(
        re.search(
            r"5 video\(s\) match several COLMAP images \(cam00/000000.png and cam00/000001.png -> cam00.mp4; .*\); "
            r"each camera is "
            r"calibrated by its first image by name",
            m,
        )
        for m in msgs
    ), msgs
    np.testing.assert_allclose(ds2.train.viewmats, ds.train.viewmats)
    shutil.rmtree(cap / "videos")
    os.makedirs(cap / "videos")
    (cap / "videos" / "notes.txt").write_text("no videos")
    with pytest.raises(OSError, match="videos: holds no video"):
        open_dataset(cap, layout="colmap")


def _distort_frame(img, K, dist):
    """The image a lens with OpenCV distortion ``dist`` sees of the pinhole image ``img`` (same K; COLMAP's
    half-integer pixel centres): the forward model, for fixtures."""
    H, W = img.shape[:2]
    Kc = K.copy()
    Kc[0, 2] -= 0.5
    Kc[1, 2] -= 0.5
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([jj, ii], -1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, Kc, dist, P=Kc).reshape(H, W, 2).astype(np.float32)
    return cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("model, extra", [("SIMPLE_RADIAL", (-0.06,)), ("OPENCV", (-0.05, 0.01, 0.001, -0.001))])
def test_distorted_cameras_are_undistorted_once(export_colmap, tmp_path, model, extra):
    """pins: cameras with SIMPLE_RADIAL / OPENCV distortion and videos as such a lens films them stream undistorted
    (a notice says so); one camera's video at twice the size is resized to the calibration; the alignment check
    passes on the undistorted streams; the re-encoded frame 0 matches the pinhole original (PSNR > 26 dB inside)."""
    cap = tmp_path / "cap"
    shutil.copytree(export_colmap, cap)
    m = read_model(cap / "sparse" / "0")
    originals = {}
    for cid, c in list(m.cameras.items()):
        fx, fy, cx, cy = c.params
        params = (
            (fx, cx, cy, *extra) if model == "SIMPLE_RADIAL" else (fx, fy, cx, cy, *extra)
        )  # the tiny rig has fx = fy
        m.cameras[cid] = ColmapCamera(cid, model, c.width, c.height, params)
    write_model(cap / "sparse" / "0", m)
    for im in m.images.values():
        name = os.path.splitext(im.name)[0]
        cam = m.cameras[im.camera_id]
        v = cap / "videos" / f"{name}.mp4"
        frames = _frames(v)
        originals[name] = frames[0]
        dist = np.r_[cam.opencv_distortion()]
        _bframes(v, [_distort_frame(f, cam.K, dist) for f in frames], size=(320, 192) if name == "cam02" else None)
    notes = []
    ds = open_dataset(cap, progress=False, notify=notes.append)
    assert any(
        "are undistorted once to the pinhole camera of the same fx, fy, cx, cy" in n and model in n for n in notes
    )
    vids = ds.train_videos
    assert any("re-encoded once" in n and "undistorted" in n and "resized 320x192 -> 160x96" in n for n in notes)
    g = Gaussians.load_ply(str(cap / "model" / "point_cloud" / "iteration_30000" / "point_cloud.ply"), device="cpu")
    rep = check_alignment(g, ds.train, first_frames(vids))
    assert rep.ok and rep.psnr > 25, rep.message()
    for c, name in enumerate(ds.train.names):
        got = first_frames([vids[c]])[0]
        assert psnr(got[8:-8, 8:-8], originals[name][8:-8, 8:-8]) > 26, name
    ref = ds.reference_images(0)[0]  # the test camera's original, undistorted the same way
    assert psnr(ref[8:-8, 8:-8], originals["cam00"][8:-8, 8:-8]) > 26


def test_models_that_cannot_be_undistorted_are_refused(export_colmap, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(export_colmap, cap)
    m = read_model(cap / "sparse" / "0")
    c = m.cameras[3]
    m.cameras[3] = ColmapCamera(3, "OPENCV_FISHEYE", c.width, c.height, (*c.params, 0.1, 0.0, 0.0, 0.0))
    write_model(cap / "sparse" / "0", m)
    with pytest.raises(
        ValueError,
        match=r"camera 3: COLMAP model OPENCV_FISHEYE is not supported: .*image_undistorter.* \(image cam02.png\)",
    ):
        open_dataset(cap)
    m.cameras[3] = ColmapCamera(3, "PINHOLE", 200, 100, c.params)
    write_model(cap / "sparse" / "0", m)
    with pytest.raises(ValueError, match=r"different image sizes \[\(160, 96\), \(200, 100\)\]"):
        open_dataset(cap)
    m.cameras = {k: ColmapCamera(k, "PINHOLE", 200, 96, v.params) for k, v in m.cameras.items()}
    write_model(cap / "sparse" / "0", m)
    with pytest.raises(
        ValueError,
        match=r"cam00.mp4: video is 160x96 but COLMAP camera 1 \(image cam00.png\) is 200x96: "
        r"not the same aspect ratio",
    ):
        open_dataset(cap)


def test_gop_option_sets_the_i_frames_of_the_re_encode(bframe_capture, tmp_path, capsys):
    """pins: --gop 3 re-encodes with I-frames at 0 and 3; a keyframe only for frame 0 then stops the stream at
    frame 3 with a message naming --propagate and --gop; --propagate streams through it."""
    ds = open_dataset(bframe_capture, gop=3, progress=False)
    assert check_low_delay(ds.train_videos[0]).i_frames == [0, 3]
    out = tmp_path / "run"
    rc, _, err = _cli(
        [
            "run",
            bframe_capture,
            "--keyframes",
            bframe_capture / "model",
            "--gop",
            3,
            "--device",
            "cpu",
            "--baselines",
            "none",
            "--no-video",
            "--out",
            out,
        ],
        capsys,
    )
    assert rc == 2 and "frame 3 is an I-frame but has no keyframe" in err and "--propagate" in err and "--gop" in err
    assert json.loads((out / "metrics.json").read_text())["frames"] == 3  # frames 0-2 kept
    rc, _, err = _cli(
        [
            "run",
            bframe_capture,
            "--keyframes",
            bframe_capture / "model",
            "--gop",
            3,
            "--propagate",
            "--device",
            "cpu",
            "--baselines",
            "none",
            "--no-video",
            "--out",
            out,
            "--overwrite",  # the folder holds the run stopped above
        ],
        capsys,
    )
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["kinds"] == ["I", "P", "P", "I", "P"] and m["keyframes_used"] == [0]


# ---------------------------------------------------------------------------------------------------------
# keyframes as users have them


def test_keyframe_sources(export_colmap, tmp_path):
    model = export_colmap / "model"
    ply = model / "point_cloud" / "iteration_30000" / "point_cloud.ply"
    g = Gaussians.load_ply(str(ply), device="cpu")
    # INRIA output folder: the highest iteration wins, cameras.json read
    inria = tmp_path / "inria"
    shutil.copytree(model, inria)
    (inria / "point_cloud" / "iteration_7000").mkdir()
    half = g.copy()
    half.means.assign(half.means.numpy() * 0.5)
    half.save_ply(str(inria / "point_cloud" / "iteration_7000" / "point_cloud.ply"))
    (inria / "point_cloud" / "iteration_100000").mkdir()  # an iteration folder without a PLY does not count
    src = open_keyframes(inria)
    assert (
        src.kind == "inria"
        and src.path.endswith(os.path.join("iteration_30000", "point_cloud.ply"))
        and src.indices == [0]
    )
    assert sorted(src.cameras) == ["cam01", "cam02", "cam03", "cam04", "cam05"]
    np.testing.assert_array_equal(src.load(0, "cpu").means_numpy(), g.means_numpy())
    assert src.load(1, "cpu") is None
    assert open_keyframes(inria / "point_cloud").kind == "inria"
    # a single PLY: frame 0
    one = open_keyframes(ply)
    assert one.kind == "ply" and one.indices == [0] and one.load(0, "cpu").count == g.count
    # a folder of %06d.ply
    folder = tmp_path / "kf"
    folder.mkdir()
    shutil.copy(ply, folder / "000000.ply")
    shutil.copy(ply, folder / "000004.ply")
    f = open_keyframes(folder)
    assert f.kind == "ply-folder" and f.indices == [0, 4] and "frames 0, 4" in f.describe()
    # params.npz, given as the file or as its folder
    _write_params(str(tmp_path / "params.npz"), g)
    p = open_keyframes(tmp_path / "params.npz")
    assert p.kind == "params" and p.indices == [0]
    np.testing.assert_allclose(p.load(0, "cpu").means_numpy(), g.means_numpy())
    np.testing.assert_allclose(p.load(0, "cpu").colors_numpy(), g.colors_numpy(), atol=1e-6)
    assert open_keyframes(tmp_path).kind == "params"
    # errors list every form
    with pytest.raises(OSError, match="nowhere: keyframe source not found; give a folder of %06d.ply"):
        open_keyframes(tmp_path / "nowhere")
    stray = tmp_path / "stray"
    stray.mkdir()
    shutil.copy(ply, stray / "scene.ply")
    with pytest.raises(
        ValueError,
        match=r"holds no keyframe \(it has scene.ply: name the file itself .*\); give .*INRIA 3DGS output folder",
    ):
        open_keyframes(stray)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not a keyframe file"):
        open_keyframes(tmp_path / "notes.txt")


def test_panoptic_export_streams_with_params_beside_the_data(tmp_path, capsys):
    """pins: ``synth --layout panoptic`` writes the data folder and the Dynamic 3D Gaussians params.npz apart; without
    --keyframes the run stops naming every keyframe form (params.npz included) and leaves no output folder."""
    out = tmp_path / "pano"
    rc, stdout, err = _cli(["synth", out, "--layout", "panoptic", "--frames", 3, "--device", "cpu", "--quiet"], capsys)
    assert rc == 0, err
    assert "codgs-warp run" in stdout and "params.npz" in stdout
    assert sorted(os.listdir(out)) == ["export.json", "ims", "model", "test_meta.json", "train_meta.json"]
    run = tmp_path / "run"
    rc, _, err = _cli(["run", out, "--device", "cpu", "--no-video", "--out", run], capsys)
    assert (
        rc == 2
        and "no keyframe for frame 0" in err
        and "params.npz" in err
        and "INRIA 3DGS output folder" in err
        and "--keyframes PATH" in err
    )
    assert not run.exists()  # no empty output folder left behind
    rc, stdout, err = _cli(
        ["run", out, "--keyframes", out / "model" / "params.npz", "--device", "cpu", "--no-video", "--out", run], capsys
    )
    assert rc == 0, err
    m = json.loads((run / "metrics.json").read_text())
    assert m["layout"] == "panoptic" and m["alignment"]["ok"] and "Dynamic 3D Gaussians" in m["keyframe_source"]
    assert all(p > 25 for p in m["methods"]["codec"]["psnr"])
    with pytest.raises(SystemExit):
        _cli(["run", out, "--test-cameras"], capsys)  # argparse: the option needs a value
    rc, _, err = _cli(
        ["run", out, "--test-cameras", "0", "--keyframes", out / "model", "--device", "cpu", "--out", tmp_path / "r2"],
        capsys,
    )
    assert rc == 2 and "--test-cameras: the panoptic layout fixes its held-out cameras" in err


def test_n3dv_export_streams_with_an_inria_keyframe(tmp_path, capsys):
    out = tmp_path / "n3dv"
    rc, stdout, err = _cli(["synth", out, "--layout", "n3dv", "--frames", 3, "--device", "cpu", "--quiet"], capsys)
    assert rc == 0, err
    cmd = json.loads((out / "export.json").read_text())["command"]
    assert cmd.endswith("--test-cameras cam00 --downsample 1")
    run = tmp_path / "run"
    rc, stdout, err = _cli(
        [
            "run",
            out,
            "--keyframes",
            out / "model",
            "--test-cameras",
            "0",
            "--downsample",
            1,
            "--device",
            "cpu",
            "--baselines",
            "static",
            "--no-video",
            "--out",
            run,
        ],
        capsys,
    )
    assert rc == 0, err
    m = json.loads((run / "metrics.json").read_text())
    assert m["layout"] == "n3dv" and m["resolution"] == [160, 96] and m["alignment"]["ok"]
    assert all(p > 25 for p in m["methods"]["codec"]["psnr"])


# ---------------------------------------------------------------------------------------------------------
# the alignment check


def _moved(g, R=None, t=(0.0, 0.0, 0.0)):
    """``g`` moved rigidly about its median: means and rotations (a keyframe in another frame)."""
    out = g.copy()
    m = g.means_numpy().astype(np.float64)
    c = np.median(m, 0)
    R = np.eye(3) if R is None else R
    out.means.assign(wp.array(((m - c) @ R.T + c + t).astype(np.float32), dtype=wp.vec3, device=g.device))
    qr = rotmat_to_qvec(R)
    q = g.quats_numpy().astype(np.float64)
    w1, x1, y1, z1 = qr
    w2, x2, y2, z2 = q.T
    qn = np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )
    out.quats.assign(wp.array(qn.astype(np.float32), dtype=wp.vec4, device=g.device))
    return out


@pytest.mark.parametrize("how", ["translated", "rotated"])
def test_a_keyframe_in_the_wrong_frame_is_caught(export_colmap, tmp_path, capsys, how):
    """pins: a keyframe translated by 0.5 m (4% of the 12 m scene) or rotated by 15 degrees about its centre (a
    keyframe of another coordinate frame) fails the alignment check: an error with the figures and the likely causes
    (exit 2, nothing written); with --force a warning, ``alignment.ok`` false in metrics.json, and a FAILED line under
    the console summary."""
    ply = export_colmap / "model" / "point_cloud" / "iteration_30000" / "point_cloud.ply"
    g = Gaussians.load_ply(str(ply), device="cpu")
    bad = (
        _moved(g, t=(0.5, 0.0, 0.0))
        if how == "translated"
        else _moved(g, R=axis_angle_matrix([0.0, 0.0, 1.0], np.deg2rad(15.0)))
    )
    ds = open_dataset(export_colmap, progress=False)
    kdir = write_inria_output(tmp_path / "model", bad, ds.train)
    with pytest.raises(
        ValueError,
        match=r"alignment check failed: .* \((\d+\.\d) dB PSNR, mean over 5 cameras; 5 fail: .*structure"
        r".* Likely causes: \(1\) keyframe trained in another coordinate frame.*\(2\) wrong image scale",
    ):
        StreamController(ds, "light", device="cpu", keyframes=kdir, evaluate=False).run(2)
    ctl = StreamController(ds, "light", device="cpu", keyframes=kdir, evaluate=False, on_misalignment="warn")
    with pytest.warns(
        UserWarning,
        match=r"alignment check failed: .* Likely causes: \(1\) keyframe trained in another coordinate frame",
    ):
        res = ctl.run(2)
    a = res.to_dict()["alignment"]
    assert a["ok"] is False and a["psnr"] < 20 and len(a["psnr_per_camera"]) == 5
    out = tmp_path / "run"
    rc, stdout, err = _cli(
        [
            "run",
            export_colmap,
            "--keyframes",
            kdir,
            "--device",
            "cpu",
            "--frames",
            2,
            "--baselines",
            "none",
            "--no-video",
            "--out",
            out,
        ],
        capsys,
    )
    assert (
        rc == 2
        and "codgs-warp: error:" in err
        and "alignment check failed" in err
        and "--force" in err
        and not out.exists()
    )
    rc, stdout, err = _cli(
        [
            "run",
            export_colmap,
            "--keyframes",
            kdir,
            "--device",
            "cpu",
            "--frames",
            2,
            "--baselines",
            "none",
            "--no-video",
            "--out",
            out,
            "--force",
        ],
        capsys,
    )
    assert rc == 0 and "codgs-warp: warning:" in err and "alignment check failed" in err
    assert "alignment check FAILED" in stdout and "do not mean what they say" in stdout
    assert json.loads((out / "metrics.json").read_text())["alignment"]["ok"] is False


def test_alignment_diagnoses_swapped_videos_and_a_foreign_calibration(export_colmap, tmp_path):
    """pins: two videos exchanged -> 'wrong camera order' naming both; an INRIA cameras.json that puts the cameras
    elsewhere -> named as a cause; the same keyframe and videos pass (PSNR > 28 dB)."""
    ds = open_dataset(export_colmap, progress=False)
    src = open_keyframes(export_colmap / "model")
    g = src.load(0, "cpu")
    imgs = first_frames(ds.train_videos)
    good = check_alignment(g, ds.train, imgs, training_cameras=src.cameras)
    assert good.ok and good.psnr > 28 and good.causes == []
    swapped = imgs.copy()
    swapped[[1, 3]] = swapped[[3, 1]]
    rep = check_alignment(g, ds.train, swapped, training_cameras=src.cameras)
    assert not rep.ok
    assert (
        rep.causes[0].startswith("wrong camera order: cam02's render matches the video of cam04")
        and "cam04's render matches the video of cam02" in rep.causes[0]
    )
    far = {n: dict(c, center=c["center"] + [3.0, 0.0, 0.0]) for n, c in src.cameras.items()}
    rep = check_alignment(_moved(g, t=(3.0, 0.0, 0.0)), ds.train, imgs, training_cameras=far)
    assert not rep.ok and any(
        "cameras.json places the cameras up to 3 units from the calibration's" in c for c in rep.causes
    )
    with pytest.raises(ValueError, match="alignment check: 4 frames"):
        check_alignment(g, ds.train, imgs[:4])
    assert isinstance(g, Gaussians)


# ---------------------------------------------------------------------------------------------------------
# which camera videos stream as they are


def _encode(path, frames, codec="libx264", options=None, fps=30):
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        s.options = options or {}
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = i
            for pk in s.encode(vf):
                c.mux(pk)
        for pk in s.encode(None):
            c.mux(pk)


def test_stream_problem_names_why_a_video_is_re_encoded(tmp_path):
    """pins: each reason a camera file cannot stream as it is (B-frames, several references, scene-cut I-frames,
    HEVC, another frame count) and the low-delay file that can; the frame-type check is cached by size and time."""
    fr = list(translating_frames(96, 160, 6, (1.5, 0.5), seed=0))
    encode_video(fr, tmp_path / "ok.mp4")
    encode_video(fr, tmp_path / "gop2.mp4", gop=2)
    checks = tmp_path / "checks"
    assert stream_problem(str(tmp_path / "ok.mp4"), frames=6, gop=None, check_cache=str(checks)) is None
    assert len(os.listdir(checks)) == 1  # the frame types, kept for the next run
    assert stream_problem(str(tmp_path / "ok.mp4"), frames=6, gop=None, check_cache=str(checks)) is None
    assert stream_problem(str(tmp_path / "ok.mp4"), frames=5, gop=None) == "has 6 frames, the capture streams 5"
    assert stream_problem(str(tmp_path / "gop2.mp4"), frames=6, gop=2) is None
    assert (
        stream_problem(str(tmp_path / "gop2.mp4"), frames=6, gop=None)
        == "has I-frames at [2, 4] (scene cuts or another GOP), expected only frame 0"
    )
    assert stream_problem(str(tmp_path / "ok.mp4"), frames=6, gop=3) == "has I-frames at [0], expected every 3"
    _bframes(tmp_path / "b.mp4", fr)
    assert stream_problem(str(tmp_path / "b.mp4"), frames=6, gop=None) == "has B-frames"
    _encode(tmp_path / "refs.mp4", fr, options={"x264-params": "bframes=0:ref=3:scenecut=0:keyint=100"})
    assert stream_problem(str(tmp_path / "refs.mp4"), frames=6, gop=None) == "uses 3 reference frames"
    if "libx265" in av.codecs_available:
        _encode(tmp_path / "hevc.mp4", fr, codec="libx265", options={"x265-params": "log-level=none"})
        assert (
            stream_problem(str(tmp_path / "hevc.mp4"), frames=6, gop=None) == "codec hevc has no motion-vector export"
        )
