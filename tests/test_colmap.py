"""The COLMAP model reader and writer (``codgs_warp.io.colmap``): a model written by COLMAP's own writer
(pycolmap, committed in tests/data/colmap_reference), round trips of both forms, the camera models' intrinsics and
distortion against COLMAP's documented formulas, and malformed files."""

from __future__ import annotations

import importlib.util
import os
import struct

import numpy as np
import pytest

from codgs_warp.io.colmap import (
    CAMERA_MODELS,
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    ColmapPoints,
    find_model,
    qvec_to_rotmat,
    read_model,
    rotmat_to_qvec,
    undistort_maps,
    write_model,
)

DATA = os.path.join(os.path.dirname(__file__), "data")


def _reference_script():
    spec = importlib.util.spec_from_file_location(
        "make_colmap_reference", os.path.join(DATA, "make_colmap_reference.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("form", ["bin", "txt"])
def test_reads_a_model_written_by_colmap(form):
    """pins: the binary and the text files of COLMAP's writer (pycolmap 4.2.1, with its rigs/frames files beside),
    every camera model the issue names plus FULL_OPENCV; values exact to 1e-12."""
    ref = _reference_script()
    m = read_model(os.path.join(DATA, "colmap_reference", form))
    assert m.format == "." + form
    assert sorted(m.cameras) == sorted(ref.CAMERAS)
    for cid, (model, w, h, params) in ref.CAMERAS.items():
        c = m.cameras[cid]
        assert (c.model, c.width, c.height) == (model, w, h)
        np.testing.assert_allclose(c.params, params, rtol=0, atol=1e-12)
    for iid, (q, t, cid, name) in ref.images().items():
        im = m.images[iid]
        assert im.name == name and im.camera_id == cid
        np.testing.assert_allclose(im.qvec * np.sign(im.qvec[0]), q, atol=1e-12)
        np.testing.assert_allclose(im.tvec, t, atol=1e-12)
        np.testing.assert_allclose(im.xys, [[10.0 + iid, 20.0]])
    assert m.images[1].point3d_ids.tolist() == [1] and m.images[3].point3d_ids.tolist() == [-1]
    assert len(m.points) == 1
    np.testing.assert_allclose(m.points.xyz[0], [0.1, 0.2, 3.0])
    assert m.points.rgb[0].tolist() == [10, 20, 30]
    assert sorted(map(tuple, m.points.tracks[0].tolist())) == [(1, 0), (2, 0)]


def _random_model(
    rng, models=("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "OPENCV", "RADIAL", "FULL_OPENCV", "OPENCV_FISHEYE")
):
    cams, ims = {}, {}
    for k, model in enumerate(models, start=1):
        n = len(CAMERA_MODELS[model][1])
        cams[k] = ColmapCamera(k, model, 320 + k, 200 + 2 * k, tuple(rng.normal(size=n).tolist()))
        q = rng.normal(size=4)
        m = int(rng.integers(0, 6))
        ims[10 + k] = ColmapImage(
            10 + k,
            q / np.linalg.norm(q),
            rng.normal(size=3),
            k,
            f"folder/cam {k}.jpg" if k == 2 else f"cam{k:02d}.png",
            rng.uniform(0, 300, (m, 2)),
            rng.integers(-1, 5, m),
        )
    P = 4
    pts = ColmapPoints(
        np.arange(1, P + 1),
        rng.normal(size=(P, 3)),
        rng.integers(0, 256, (P, 3)).astype(np.uint8),
        rng.uniform(0, 2, P),
        [rng.integers(0, 20, (int(rng.integers(0, 4)), 2)).astype(np.int32) for _ in range(P)],
    )
    return ColmapModel(cams, ims, pts)


@pytest.mark.parametrize("text", [False, True])
def test_write_read_round_trip(tmp_path, rng, text):
    """pins: every field of random models survives a write and a read in both forms (floats exactly: repr in
    the text form); an image without 2D points (empty second line) and a name with a space and a folder."""
    m = _random_model(rng)
    d = write_model(tmp_path / "sparse" / "0", m, text=text)
    assert find_model(tmp_path) == d
    back = read_model(tmp_path)
    assert back.format == (".txt" if text else ".bin")
    assert back.cameras == m.cameras
    assert sorted(back.images) == sorted(m.images)
    for k, im in m.images.items():
        b = back.images[k]
        assert (b.name, b.camera_id) == (im.name, im.camera_id)
        np.testing.assert_array_equal(b.qvec, im.qvec)
        np.testing.assert_array_equal(b.tvec, im.tvec)
        np.testing.assert_array_equal(b.xys, im.xys)
        np.testing.assert_array_equal(b.point3d_ids, im.point3d_ids)
    np.testing.assert_array_equal(back.points.xyz, m.points.xyz)
    np.testing.assert_array_equal(back.points.rgb, m.points.rgb)
    for a, b in zip(back.points.tracks, m.points.tracks):
        np.testing.assert_array_equal(a, b.reshape(-1, 2))
    assert not [f for f in os.listdir(d) if f.endswith(".part")]


def test_binary_model_preferred_and_points_optional(tmp_path, rng):
    m = _random_model(rng, models=("PINHOLE",))
    write_model(tmp_path, m, text=True)
    write_model(tmp_path, m, text=False)
    assert read_model(tmp_path).format == ".bin"  # as COLMAP: the binary form when both are there
    os.remove(tmp_path / "points3D.bin")
    assert len(read_model(tmp_path).points) == 0  # points3D is not needed to stream


def test_pose_convention(rng):
    """pins: qvec/tvec are world->camera (x_cam = R x_world + t) and the quaternion is (w, x, y, z)."""
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    q = rotmat_to_qvec(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(qvec_to_rotmat(q), R, atol=1e-12)
    # a 90 degree turn about z: (w, x, y, z) = (cos 45, 0, 0, sin 45) maps the x axis to the y axis
    np.testing.assert_allclose(
        qvec_to_rotmat([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]) @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )
    # the four branches of Shepperd's method (trace, then each diagonal entry largest)
    for axis in range(3):
        v = np.zeros(3)
        v[axis] = 1
        Rp = qvec_to_rotmat(np.r_[np.cos(1.5), np.sin(1.5) * v])
        np.testing.assert_allclose(qvec_to_rotmat(rotmat_to_qvec(Rp)), Rp, atol=1e-12)
    im = ColmapImage(1, q, np.array([0.1, -0.2, 0.3]), 1, "a.png")
    X = rng.normal(size=3)
    np.testing.assert_allclose((im.viewmat @ np.r_[X, 1])[:3], R @ X + [0.1, -0.2, 0.3], atol=1e-12)


@pytest.mark.parametrize(
    "model, params, K, dist",
    [
        ("SIMPLE_PINHOLE", (100.0, 80.0, 48.0), [[100, 0, 80], [0, 100, 48]], None),
        ("PINHOLE", (100.0, 102.0, 81.0, 47.0), [[100, 0, 81], [0, 102, 47]], None),
        ("SIMPLE_RADIAL", (100.0, 80.0, 48.0, -0.1), [[100, 0, 80], [0, 100, 48]], [-0.1, 0, 0, 0]),
        ("SIMPLE_RADIAL", (100.0, 80.0, 48.0, 0.0), [[100, 0, 80], [0, 100, 48]], None),  # no distortion: pinhole as is
        (
            "OPENCV",
            (100.0, 101.0, 80.0, 48.0, -0.1, 0.02, 0.001, -0.002),
            [[100, 0, 80], [0, 101, 48]],
            [-0.1, 0.02, 0.001, -0.002],
        ),
    ],
)
def test_intrinsics_and_distortion(model, params, K, dist):
    c = ColmapCamera(1, model, 160, 96, params)
    np.testing.assert_array_equal(c.K[:2], K)
    np.testing.assert_array_equal(c.K[2], [0, 0, 1])
    d = c.opencv_distortion()
    assert (d is None) if dist is None else np.array_equal(d, dist)


@pytest.mark.parametrize(
    "model", ["OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "FOV", "THIN_PRISM_FISHEYE", "EQUIRECTANGULAR"]
)
def test_models_without_pinhole_distortion_are_refused_with_the_reason(model):
    c = ColmapCamera(3, model, 160, 96, tuple([100.0] * len(CAMERA_MODELS[model][1])))
    with pytest.raises(
        ValueError, match=f"camera 3: COLMAP model {model} is not supported: .*not a pinhole.*image_undistorter"
    ):
        c.opencv_distortion()


def _colmap_opencv_distort(x, y, k1, k2, p1, p2):
    """COLMAP's OPENCV model (src/colmap/sensor/models.h, documented): normalised (x, y) -> distorted."""
    r2 = x * x + y * y
    radial = k1 * r2 + k2 * r2 * r2
    dx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return x + dx, y + dy


@pytest.mark.parametrize(
    "model, params",
    [
        ("SIMPLE_RADIAL", (110.0, 80.0, 48.0, -0.12)),
        ("OPENCV", (110.0, 113.0, 79.3, 48.6, -0.1, 0.03, 0.002, -0.003)),
    ],
)
def test_undistort_maps_follow_colmaps_projection(model, params):
    """pins: output pixel (i, j) of the pinhole camera (centre at (j+0.5, i+0.5)) reads the distorted image where
    COLMAP's model puts that ray, in OpenCV's integer-centred pixel indices (tolerance 1e-3 px)."""
    c = ColmapCamera(1, model, 160, 96, params)
    K, d = c.K, c.opencv_distortion()
    mx, my = undistort_maps(K, d, c.width, c.height)
    assert mx.shape == (96, 160) and mx.dtype == np.float32
    ii, jj = np.mgrid[0:96, 0:160]
    x = (jj + 0.5 - K[0, 2]) / K[0, 0]
    y = (ii + 0.5 - K[1, 2]) / K[1, 1]
    xd, yd = _colmap_opencv_distort(x, y, *np.r_[d, np.zeros(4)][:4])
    ud = K[0, 0] * xd + K[0, 2]  # COLMAP pixel coordinates (centres at half-integers)
    vd = K[1, 1] * yd + K[1, 2]
    np.testing.assert_allclose(mx, ud - 0.5, atol=1e-3)
    np.testing.assert_allclose(my, vd - 0.5, atol=1e-3)


def _cameras_bin(records) -> bytes:
    out = struct.pack("<Q", len(records))
    for cid, mid, w, h, params in records:
        out += struct.pack("<iiQQ", cid, mid, w, h) + np.asarray(params, "<f8").tobytes()
    return out


def test_malformed_models_name_the_file_and_record(tmp_path, rng):
    good = _random_model(rng, models=("PINHOLE", "OPENCV"))
    d = tmp_path / "m"
    write_model(d, good)
    cams = (d / "cameras.bin").read_bytes()
    (d / "cameras.bin").write_bytes(cams[:-5])
    with pytest.raises(
        ValueError, match=r"cameras.bin: truncated at byte \d+ while reading the parameters of camera 2"
    ):
        read_model(d)
    (d / "cameras.bin").write_bytes(cams + b"\x00")
    with pytest.raises(ValueError, match="1 bytes after the last record"):
        read_model(d)
    (d / "cameras.bin").write_bytes(_cameras_bin([(1, 99, 160, 96, [])]))
    with pytest.raises(ValueError, match="camera 1: unknown camera model id 99"):
        read_model(d)
    (d / "cameras.bin").write_bytes(_cameras_bin([(1, 1, 160, 96, [100, 100, 80, 48])]))
    with pytest.raises(
        ValueError,
        match=r"images.bin: image 12 \(folder/cam 2.jpg\) refers to camera 2, which .*cameras.bin does not define",
    ):
        read_model(d)
    os.remove(d / "images.bin")
    with pytest.raises(OSError, match="images.bin: not found"):
        read_model(d)

    t = tmp_path / "t"
    write_model(t, good, text=True)
    text = (t / "cameras.txt").read_text()
    (t / "cameras.txt").write_text(
        text.replace("OPENCV 322 204", "OPENCV 322 204 1.0 2.0 3.0 4.0", 1).replace("PINHOLE", "PINHOL", 1)
    )
    with pytest.raises(ValueError, match=r"cameras.txt: line 4: unknown camera model 'PINHOL'"):
        read_model(t)
    (t / "cameras.txt").write_text(text.replace("OPENCV 322 204", "OPENCV 322 204 1.0", 1))
    with pytest.raises(ValueError, match=r"cameras.txt: line 5: model OPENCV takes 8 parameters .*got 9"):
        read_model(t)
    (t / "cameras.txt").write_text(text)
    lines = (t / "images.txt").read_text().splitlines()
    pose = lines[4].split()
    pose[1] = "2.0"  # QW: no longer a unit quaternion
    lines[4] = " ".join(pose)
    (t / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"images.txt: line 5 \(image cam01.png\): quaternion .* is not unit"):
        read_model(t)
    with pytest.raises(OSError, match="no COLMAP model"):
        read_model(tmp_path / "nothing")
