"""Dataset loaders: fixtures written by the tests in the synthetic, PanopticSports and N3DV layouts from the
synthetic generator's own rig, read back and compared; malformed metadata raises ValueError naming file and key."""

from __future__ import annotations

import json
import os
import shutil

import av
import cv2
import numpy as np
import pytest

from codgs_warp.codec import check_low_delay, encode_video, probe
from codgs_warp.codec.encode import iter_video_frames
from codgs_warp.codec.synthetic import translating_frames
from codgs_warp.io import open_dataset, user_cache_dir
from codgs_warp.io.base import cache_tag
from codgs_warp.io.n3dv import llff_to_opencv, opencv_to_llff, read_poses_bounds, write_poses_bounds
from codgs_warp.io.panoptic import read_meta, write_meta
from codgs_warp.rendering import render
from codgs_warp.synth import make_scene, write_dataset

T = 3  # frames in the fixtures


@pytest.fixture(scope="module")
def scene():
    return make_scene("tiny", seed=0)


@pytest.fixture(scope="module")
def frames(scene):
    """uint8 [T,C,H,W,3] renders of the scene's first frames, for every camera."""
    out = []
    for t in range(T):
        rgb = render(scene.gaussians_at(t, "cpu"), scene.rig, mode="rgb").rgb
        out.append((np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8))
    return np.stack(out)


def _same_rig(a, b):
    assert a.names == b.names and (a.width, a.height) == (b.width, b.height)
    assert np.abs(a.Ks - b.Ks).max() < 1e-6
    assert np.abs(a.viewmats - b.viewmats).max() < 1e-6


# ---------------------------------------------------------------------------------------------------------
# synthetic


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    out = tmp_path_factory.mktemp("io") / "synthetic"
    write_dataset(out, preset="tiny", frames=T, gop=2, device="cpu", progress=False)
    return str(out)


def test_synthetic_layout_reads_back(synthetic, scene):
    ds = open_dataset(synthetic)
    assert ds.layout == "synthetic" and ds.has_ground_truth
    _same_rig(ds.train, scene.train_rig)
    _same_rig(ds.test, scene.test_rig)
    assert ds.num_frames == T and ds.fps == 30.0 and ds.keyframe_indices == [0, 2]
    assert len(ds.train_videos) == ds.train.count and all(os.path.isfile(p) for p in ds.train_videos)
    assert len(ds.test_videos) == ds.test.count
    g = ds.load_keyframe(2, device="cpu")
    m, q = ds.ground_truth(2)
    assert np.array_equal(g.means_numpy(), m) and np.array_equal(m, scene.state(2)[0])
    assert ds.load_keyframe(1) is None
    ref = ds.reference_images(1)
    assert ref.dtype == np.uint8 and ref.shape == (ds.test.count, ds.test.height, ds.test.width, 3)
    vis = ds.ground_truth_visible()
    assert vis.dtype == bool and vis.shape == (scene.num_gaussians,) and vis.any() and not vis.all()
    kinds = ds.ground_truth_kinds()
    assert np.array_equal(kinds["articulated"], scene.kind_mask("articulated"))
    with pytest.raises(ValueError, match="frame 7"):
        ds.ground_truth(7)


def test_visible_gaussians_are_those_the_train_cameras_see(synthetic, scene):
    """'visible' marks Gaussians some train camera sees: none outside every train frustum, most of the open floor,
    the top of a crate but not its bottom face on the floor."""
    ds = open_dataset(synthetic)
    vis = ds.ground_truth_visible()
    m, _ = scene.state(0)
    inside = scene.in_frustum(m, cameras=scene.train_indices).any(0)
    assert not vis[~inside].any()  # never visible outside every train frustum
    floor = scene.part_mask("floor")
    assert vis[floor & inside].mean() > 0.7  # the open floor is mostly seen
    slider = np.flatnonzero(scene.part_mask("slider"))  # a crate sliding on the floor: its bottom face is hidden
    local_z = scene.local_means[slider, 2]
    bottom = slider[(local_z < -0.17) & (np.abs(scene.local_means[slider, :2]).max(1) < 0.1)]
    assert bottom.size and not vis[bottom].any()  # (its rim touches the floor: depth cannot tell those apart)
    assert vis[slider[local_z > 0.17]].mean() > 0.7  # and its top face seen


def _copy(src, tmp_path, name="copy"):
    dst = tmp_path / name
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".codgs_cache"))
    return dst


def test_synthetic_malformed(synthetic, tmp_path):
    d = _copy(synthetic, tmp_path)
    info = json.loads((d / "dataset.json").read_text())
    del info["frames"]
    (d / "dataset.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"dataset\.json: missing key 'frames'"):
        open_dataset(d)
    d = _copy(synthetic, tmp_path, "small_video")
    name = open_dataset(d).train.names[1]
    encode_video((np.full((48, 80, 3), 100, np.uint8) for _ in range(T)), d / "videos" / f"{name}.mp4")
    with pytest.raises(ValueError, match=rf"{name}\.mp4: video is 80x48 but .*train_meta\.json keys 'w', 'h'"):
        open_dataset(d)


# ---------------------------------------------------------------------------------------------------------
# PanopticSports (Dynamic 3D Gaussians layout)


def _write_panoptic(root, scene, frames, *, params=True):
    os.makedirs(root, exist_ok=True)
    names = scene.rig.names
    for fname, idx in (("train_meta.json", scene.train_indices), ("test_meta.json", scene.test_indices)):
        write_meta(os.path.join(root, fname), scene.rig.subset(idx), frames=T)
    for c, n in enumerate(names):
        os.makedirs(os.path.join(root, "ims", n), exist_ok=True)
        for t in range(T):
            cv2.imwrite(
                os.path.join(root, "ims", n, f"{t:06d}.jpg"), frames[t, c][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95]
            )
    if params:
        rng = np.random.default_rng(5)
        states = [scene.state(t) for t in range(T)]
        N = scene.num_gaussians
        np.savez(
            os.path.join(root, "params.npz"),
            means3D=np.stack([s[0] for s in states]),
            unnorm_rotations=np.stack([s[1] * rng.uniform(0.5, 2.0, (N, 1)).astype(np.float32) for s in states]),
            log_scales=np.log(scene.scales),
            logit_opacities=np.log(scene.opacities / (1 - scene.opacities))[:, None],
            rgb_colors=scene.colors,
            seg_colors=np.zeros((N, 3), np.float32),
        )


@pytest.fixture(scope="module")
def panoptic(tmp_path_factory, scene, frames):
    root = str(tmp_path_factory.mktemp("io") / "panoptic")
    _write_panoptic(root, scene, frames)
    return root


def test_panoptic_layout_reads_back(panoptic, scene, frames):
    ds = open_dataset(panoptic, progress=False)
    assert ds.layout == "panoptic" and not ds.has_ground_truth
    _same_rig(ds.train, scene.train_rig)
    _same_rig(ds.test, scene.test_rig)
    assert ds.num_frames == T and ds.keyframe_indices == list(range(T))
    g = ds.load_keyframe(1, device="cpu")
    m, q = scene.state(1)
    assert np.array_equal(g.means_numpy(), m)
    assert np.abs(g.quats_numpy() - q).max() < 1e-6  # unnormalised rotations are normalised
    assert np.allclose(g.scales_numpy(), scene.scales, rtol=1e-5)
    assert np.abs(g.colors_numpy() - scene.colors).max() < 1e-5
    ref = ds.reference_images(2)
    assert ref.shape == (1, 96, 160, 3) and np.abs(ref.astype(int) - frames[2, scene.test_indices[0]]).mean() < 3
    # each train camera encoded once to a low-delay stream, cached in the user cache, not in the dataset folder
    vids = ds.train_videos
    assert len(vids) == ds.train.count
    assert all(os.path.dirname(v).startswith(os.path.join(user_cache_dir(), "datasets")) for v in vids)
    assert not os.path.exists(os.path.join(panoptic, ".codgs_cache"))
    chk = check_low_delay(vids[0])
    assert chk.problem() is None and chk.frames == T and (chk.width, chk.height) == (160, 96)
    stamp = [os.path.getmtime(v) for v in vids]
    again = open_dataset(panoptic, progress=False).train_videos
    assert again == vids and [os.path.getmtime(v) for v in again] == stamp  # the cache is reused
    os.utime(os.path.join(panoptic, "ims", ds.train.names[0], "000001.jpg"), (1e9, 1e9))
    _ = open_dataset(panoptic, progress=False).train_videos  # the property re-encodes what changed
    assert os.path.getmtime(vids[0]) != stamp[0] and os.path.getmtime(vids[1]) == stamp[1]  # a changed input re-encodes


def test_panoptic_cache_dir_option(panoptic, tmp_path):
    ds = open_dataset(panoptic, cache_dir=tmp_path / "cache", progress=False)
    vids = ds.train_videos
    assert all(v.startswith(str(tmp_path / "cache")) and os.path.isfile(v) for v in vids)


def test_panoptic_without_params_has_no_keyframes(tmp_path, scene, frames):
    root = str(tmp_path / "p")
    _write_panoptic(root, scene, frames, params=False)
    ds = open_dataset(root, progress=False)
    assert ds.keyframe_indices == [] and ds.load_keyframe(0) is None


def _edit_meta(root, meta_name, **changes):
    p = os.path.join(root, meta_name)
    md = json.load(open(p))
    for k, f in changes.items():
        if f is None:
            del md[k]
        else:
            md[k] = f(md[k])
    json.dump(md, open(p, "w"))


@pytest.mark.parametrize(
    "change, pattern",
    [
        (dict(k=None), r"train_meta\.json: missing key 'k'"),
        (dict(fn=None), r"train_meta\.json: missing key 'fn'"),
        (
            dict(k=lambda k: [[[r[:2] for r in K] for K in f] for f in k]),
            r"train_meta\.json: key 'k' has shape \[3, 5, 3, 2\]",
        ),
        (dict(w2c=lambda v: [f[:-1] for f in v]), r"train_meta\.json: key 'w2c' has 4 cameras but 'k' has 5"),
        (dict(cam_id=lambda v: v[:-1]), r"train_meta\.json: key 'cam_id' has 2 frames but 'k' has 3"),
        (
            dict(k=lambda k: [[[[0, 0, 0], [0, 0, 0], [0, 0, 1]]] + f[1:] for f in k]),
            r"train_meta\.json: key 'k' camera 0 .*not an invertible",
        ),
        (
            dict(
                w2c=lambda v: (
                    v[:2]
                    + [[(np.array(V) + np.diag([0.0, 0.0, 0.0, 0.0]) + np.eye(4, k=3) * 0.5).tolist() for V in v[2]]]
                )
            ),
            r"train_meta\.json: key 'w2c' changes between frame 0 and frame 2",
        ),
        (dict(w=lambda w: 0), r"train_meta\.json: key 'w' must be a positive integer"),
    ],
)
def test_panoptic_malformed_meta(tmp_path, scene, frames, change, pattern):
    root = str(tmp_path / "p")
    _write_panoptic(root, scene, frames, params=False)
    _edit_meta(root, "train_meta.json", **change)
    with pytest.raises(ValueError, match=pattern):
        open_dataset(root, progress=False)


def test_panoptic_malformed_params_and_images(tmp_path, scene, frames):
    root = str(tmp_path / "p")
    _write_panoptic(root, scene, frames)
    z = dict(np.load(os.path.join(root, "params.npz")))
    del z["log_scales"]
    np.savez(os.path.join(root, "params.npz"), **z)
    with pytest.raises(ValueError, match=r"params\.npz: missing key 'log_scales'"):
        open_dataset(root, progress=False)
    z["log_scales"] = np.zeros((5, 3), np.float32)
    np.savez(os.path.join(root, "params.npz"), **z)
    with pytest.raises(ValueError, match=r"params\.npz: key 'log_scales' has shape \[5, 3\]"):
        open_dataset(root, progress=False)
    os.unlink(os.path.join(root, "params.npz"))
    # an image whose size differs from the calibration
    test_cam = scene.rig.names[scene.test_indices[0]]
    cv2.imwrite(os.path.join(root, "ims", test_cam, "000001.jpg"), np.zeros((48, 80, 3), np.uint8))
    ds = open_dataset(root, progress=False)
    with pytest.raises(ValueError, match=r"000001\.jpg: image is 80x48 but .*test_meta\.json says w=160, h=96"):
        ds.reference_images(1)
    # test and train meta disagreeing on frames
    _edit_meta(
        root, "test_meta.json", fn=lambda f: f[:2], k=lambda k: k[:2], w2c=lambda v: v[:2], cam_id=lambda c: c[:2]
    )
    with pytest.raises(ValueError, match=r"test_meta\.json: key 'fn' has 2 frames but train_meta\.json has 3"):
        open_dataset(root, progress=False)


def test_panoptic_meta_round_trip_shapes(tmp_path, scene):
    p = str(tmp_path / "m.json")
    write_meta(p, scene.rig, frames=4)
    md = json.load(open(p))
    assert np.asarray(md["k"]).shape == (4, 6, 3, 3) and np.asarray(md["w2c"]).shape == (4, 6, 4, 4)
    assert md["fn"][3][5] == "5/000003.jpg" and md["cam_id"][0] == [0, 1, 2, 3, 4, 5]
    rig, fn, n = read_meta(p)
    assert n == 4 and fn[3][5] == "5/000003.jpg"
    _same_rig(rig, scene.rig)


# ---------------------------------------------------------------------------------------------------------
# N3DV (LLFF poses + camXX.mp4)


def test_llff_axes_conversion():
    # an OpenCV camera whose axes are the world's (right = x, down = y, forward = z) has the LLFF columns
    # [down, right, back] = [y, x, -z]
    R_llff = opencv_to_llff(np.eye(3))
    assert np.array_equal(R_llff, np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
    assert np.linalg.det(R_llff) == 1.0
    R = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    assert np.abs(llff_to_opencv(opencv_to_llff(R)) - R).max() < 1e-15


def _write_bframes_video(path, frames, fps=30):
    """An mp4 with B-frames and several references (x264's defaults), as N3DV's originals are."""
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        s.options = {"preset": "medium", "crf": "18", "x264-params": "bframes=3:ref=3:b-adapt=0"}
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            for pk in s.encode(vf):
                c.mux(pk)
        for pk in s.encode(None):
            c.mux(pk)


N3DV_FRAMES = 8


@pytest.fixture(scope="module")
def n3dv(tmp_path_factory, scene):
    root = tmp_path_factory.mktemp("io") / "n3dv"
    root.mkdir(exist_ok=True)
    write_poses_bounds(root / "poses_bounds.npy", scene.rig, np.tile([0.5, 12.0], (scene.rig.count, 1)))
    for c in range(scene.rig.count):
        fr = list(translating_frames(96, 160, N3DV_FRAMES, (1.5 + 0.25 * c, 0.5), seed=c))
        if c == 1:
            _write_bframes_video(root / f"cam{c:02d}.mp4", fr)
        else:
            encode_video(fr, root / f"cam{c:02d}.mp4")
    return str(root)


def test_n3dv_layout_reads_back(n3dv, scene):
    assert check_low_delay(os.path.join(n3dv, "cam01.mp4")).problem() is not None  # the fixture has B-frames
    ds = open_dataset(n3dv, downsample=1.0, progress=False)
    assert ds.layout == "n3dv" and not ds.has_ground_truth
    want_train = scene.rig.subset(range(1, 6))
    want_test = scene.rig.subset([0])
    _same_rig(
        ds.test, type(want_test)(Ks=want_test.Ks, viewmats=want_test.viewmats, width=160, height=96, names=("cam00",))
    )
    _same_rig(
        ds.train,
        type(want_train)(
            Ks=want_train.Ks,
            viewmats=want_train.viewmats,
            width=160,
            height=96,
            names=tuple(f"cam{i:02d}" for i in range(1, 6)),
        ),
    )
    assert ds.num_frames == N3DV_FRAMES and ds.fps == 30.0
    vids = ds.train_videos
    # low-delay inputs at full size are used as they are; the B-frame camera is re-encoded into the cache
    assert vids[1] == os.path.join(n3dv, "cam02.mp4")
    assert vids[0] != os.path.join(n3dv, "cam01.mp4") and vids[0].startswith(user_cache_dir())
    chk = check_low_delay(vids[0])
    assert chk.problem() is None and chk.frames == N3DV_FRAMES
    orig = list(iter_video_frames(os.path.join(n3dv, "cam00.mp4")))
    assert np.array_equal(ds.reference_images(3)[0], orig[3])
    assert np.array_equal(ds.reference_images(1)[0], orig[1])  # a backwards request restarts the decoder
    assert ds.keyframe_indices == [] and ds.load_keyframe(0) is None


def test_n3dv_downsampled(n3dv, scene):
    ds = open_dataset(n3dv, progress=False)  # default factor 0.5
    assert (ds.train.width, ds.train.height) == (80, 48)
    half = scene.rig.resized(0.5)
    assert np.abs(ds.test.Ks[0] - half.Ks[0]).max() < 1e-6
    assert np.abs(ds.train.viewmats - scene.rig.viewmats[1:]).max() < 1e-6
    info = probe(ds.train_videos[2])
    assert (info.width, info.height) == (80, 48)
    assert ds.reference_images(0).shape == (1, 48, 80, 3)


def test_n3dv_malformed(n3dv, tmp_path):
    d = tmp_path / "bad"
    shutil.copytree(n3dv, d, ignore=shutil.ignore_patterns(".codgs_cache"))
    rows = np.load(d / "poses_bounds.npy")
    np.save(d / "poses_bounds.npy", rows[:, :15])
    with pytest.raises(ValueError, match=r"poses_bounds\.npy: array has shape \[6, 15\], expected \[C,17\]"):
        open_dataset(d)
    np.save(d / "poses_bounds.npy", rows[:5])
    with pytest.raises(ValueError, match=r"poses_bounds\.npy: 5 pose rows but 6 camXX\.mp4 videos"):
        open_dataset(d)
    bad = rows.copy()
    bad[:, 4] = 200.0  # hwf H (the pose matrix's [0, 4]) of every camera
    np.save(d / "poses_bounds.npy", bad)
    with pytest.raises(
        ValueError, match=r"cam00\.mp4: video is 160x96 but .*poses_bounds\.npy row 0 field 'hwf' says 160x200"
    ):
        open_dataset(d)
    bad = rows.copy()
    bad[3, :3] *= 2.0  # not a rotation
    np.save(d / "poses_bounds.npy", bad)
    with pytest.raises(ValueError, match=r"poses_bounds\.npy: row 3 field 'pose'"):
        open_dataset(d)
    bad = rows.copy()
    bad[1, 15:] = [5.0, 1.0]
    np.save(d / "poses_bounds.npy", bad)
    with pytest.raises(ValueError, match=r"poses_bounds\.npy: row 1 field 'bounds'"):
        open_dataset(d)


def test_n3dv_a_video_that_does_not_open_leaves_its_camera_out(n3dv, tmp_path):
    """A camXX.mp4 cut to a few bytes: the camera and its pose row leave the rig with a warning naming the file; the
    other five keep their poses and intrinsics (exact)."""
    d = tmp_path / "cut"
    shutil.copytree(n3dv, d, ignore=shutil.ignore_patterns(".codgs_cache"))
    whole = open_dataset(n3dv, downsample=1.0, progress=False)
    with open(d / "cam03.mp4", "r+b") as f:
        f.truncate(64)
    with pytest.warns(UserWarning, match=r"cam03\.mp4"):
        ds = open_dataset(d, downsample=1.0, progress=False)
    assert list(ds.train.names) + list(ds.test.names) == [
        n for n in whole.train.names + whole.test.names if n != "cam03"
    ]
    keep = [i for i, n in enumerate(whole.train.names) if n != "cam03"]
    np.testing.assert_array_equal(ds.train.viewmats, whole.train.viewmats[keep])
    np.testing.assert_array_equal(ds.train.Ks, whole.train.Ks[keep])


def test_poses_bounds_round_trip(tmp_path, scene):
    write_poses_bounds(tmp_path / "pb.npy", scene.rig, [0.5, 10.0])
    V, hwf, bounds, _ = read_poses_bounds(tmp_path / "pb.npy")
    assert np.abs(V - scene.rig.viewmats).max() < 1e-9
    assert np.allclose(hwf, [[96, 160, scene.rig.Ks[0, 0, 0]]] * 6) and np.allclose(bounds, [[0.5, 10.0]] * 6)
    pan = make_scene("panoptic-like").rig  # off-centre principal points cannot be written as LLFF
    with pytest.raises(ValueError, match="LLFF needs fx = fy"):
        write_poses_bounds(tmp_path / "x.npy", pan, [0.5, 10.0])


def test_open_dataset_refuses_an_unknown_folder(tmp_path):
    with pytest.raises(ValueError, match="no dataset found"):
        open_dataset(tmp_path)
    with pytest.raises(OSError, match="not a dataset folder"):
        open_dataset(tmp_path / "missing")


def test_synthetic_with_images_is_a_panoptic_dataset(tmp_path, scene):
    """With images=True the synthetic folder is also a complete PanopticSports set (fn names real files)."""
    out = write_dataset(tmp_path / "s", preset="tiny", frames=2, device="cpu", images=True, progress=False)
    as_synth = open_dataset(out)
    as_pan = open_dataset(out, layout="panoptic", progress=False)
    _same_rig(as_pan.train, as_synth.train)
    _same_rig(as_pan.test, as_synth.test)
    assert np.abs(as_pan.reference_images(1).astype(int) - as_synth.reference_images(1)).mean() < 3  # JPEG vs PNG
    assert len(as_pan.train_videos) == as_pan.train.count


def test_cache_tag_names_the_settings():
    # pins the cache folder names of existing caches (panoptic / n3dv re-encodes): a change would re-encode them
    s = dict(gop=None, crf=20.0, preset="veryfast", x264_params=None)
    assert cache_tag("panoptic", s) == "panoptic-g0-crf20-veryfast"
    assert cache_tag("n3dv-x0.5", dict(s, gop=30, crf=18.5)) == "n3dv-x0.5-g30-crf18.5-veryfast"
    tagged = cache_tag("panoptic", dict(s, x264_params={"me": "umh"}))
    assert tagged.startswith("panoptic-g0-crf20-veryfast-") and len(tagged) == len("panoptic-g0-crf20-veryfast-") + 8
