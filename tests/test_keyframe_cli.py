"""``codgs-warp keyframe``: a keyframe fitted from a capture's own videos (COLMAP export and synthetic layout of the
tiny preset, CPU), the PLY it writes read back as ``run --keyframes`` reads it, and bad input with clear errors. The
fits are a few iterations: these tests pin the command, not the quality (tests/test_fit.py fits a scene to
convergence)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from test_own_capture import _cut_before_packet

from codgs_warp.cli import main
from codgs_warp.gaussians import Gaussians
from codgs_warp.io.keyframes import open_keyframes
from codgs_warp.keyframes_fit import decode_train_frame

FRAMES = 3


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """``synth --layout colmap`` of the tiny preset: 3 frames; cam00 held out, cam01..cam05 train; 1774 SfM points."""
    out = tmp_path_factory.mktemp("kf") / "capture"
    assert main(["synth", str(out), "--layout", "colmap", "--frames", str(FRAMES), "--device", "cpu", "--quiet"]) == 0
    return out


def _keyframe(cap, out, *extra):
    return main(["keyframe", str(cap), "--out", str(out), "--iterations", "4", "--device", "cpu", "--quiet", *extra])


def test_keyframe_from_colmap_points_writes_a_ply_run_reads(capture, tmp_path, capsys):
    """Frame 1 from the COLMAP points: DIR/000001.ply and fit_000001.json; the console names the initialisation and
    prints train and held-out PSNR; the folder opens as run --keyframes opens it (a PLY folder with frame 1), and the
    PLY read back holds the fitted model bit for bit (written again, the same bytes)."""
    out = tmp_path / "kf"
    assert _keyframe(capture, out, "--frame", "1") == 0
    io = capsys.readouterr()
    assert "points3D.bin, 1774 points" in io.err
    assert "train PSNR" in io.out and "held-out PSNR" in io.out and "(cam00 " in io.out
    info = json.loads((out / "fit_000001.json").read_text())
    assert (
        info["frame"] == 1
        and info["iterations"] == 4
        and info["test_cameras"] == ["cam00"]
        and len(info["train_cameras"]) == 5
    )
    assert np.isfinite(info["train_psnr"]) and np.isfinite(info["test_psnr_mean"])
    src = open_keyframes(out)
    assert src.kind == "ply-folder" and src.indices == [1]
    g = src.load(1, device="cpu")
    assert g.count == info["gaussians"] and g.sh_degree == 1
    g.save_ply(tmp_path / "again.ply")
    assert (tmp_path / "again.ply").read_bytes() == (out / "000001.ply").read_bytes()
    assert np.allclose(np.linalg.norm(g.quats_numpy(), axis=1), 1.0, atol=1e-6)


def test_keyframe_from_synthetic_layout_compares_with_the_true_keyframe(tmp_path, capsys):
    """The synthetic layout has no SfM points (a random cloud) and a keyframe of its own: the console prints its
    held-out PSNR beside the fit's."""
    ds = tmp_path / "syn"
    assert main(["synth", str(ds), "--frames", "2", "--device", "cpu", "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "kf"
    assert _keyframe(ds, out, "--random-points", "300") == 0
    io = capsys.readouterr()
    assert "random cloud" in io.err and "(300 points)" in io.err
    assert "the capture's own keyframe:" in io.out
    info = json.loads((out / "fit_000000.json").read_text())
    assert (
        info["true_keyframe_test_psnr_mean"] > info["test_psnr_mean"]
    )  # 4 iterations are far from the trained keyframe


def test_frame_past_the_end(capture, tmp_path, capsys):
    """--frame 3 of a 3-frame capture: exit 2 naming the capture and the frames it has; nothing written."""
    out = tmp_path / "kf"
    assert _keyframe(capture, out, "--frame", "3") == 2
    err = capsys.readouterr().err
    assert "frame 3 outside 0..2" in err and str(capture) in err
    assert not out.exists()


def test_video_that_ends_before_the_frame_and_one_that_never_decodes(capture, tmp_path):
    """The decoder's errors name the file and the camera: a video cut after frame 0 has no frame 1 (and says how many it
    has); a video of which nothing decodes says so."""
    cut = tmp_path / "cut.mp4"
    shutil.copy(capture / "videos" / "cam02.mp4", cut)
    _cut_before_packet(cut, 1)
    ok = str(capture / "videos" / "cam01.mp4")
    with pytest.raises(
        ValueError, match=r"cut\.mp4: camera cam02's video has 1 decodable frame \(0\.\.0\), so frame 1 does not exist"
    ):
        decode_train_frame([ok, str(cut)], ["cam01", "cam02"], 1, 160, 96)
    dead = tmp_path / "dead.mp4"
    dead.write_bytes((capture / "videos" / "cam02.mp4").read_bytes()[:1000])
    with pytest.raises(ValueError, match=r"dead\.mp4: no frame of camera cam02's video decodes"):
        decode_train_frame([str(dead)], ["cam02"], 0, 160, 96)
    with pytest.raises(ValueError, match=r"cam01\.mp4: camera cam01's pictures are 160x96, the calibration says 80x48"):
        decode_train_frame([ok], ["cam01"], 0, 80, 48)


def test_capture_without_points(capture, tmp_path, capsys):
    """points3D removed: --init points refuses naming the capture; --init auto starts from the random cloud and says
    so."""
    cap = tmp_path / "cap"
    shutil.copytree(capture, cap)
    (cap / "sparse" / "0" / "points3D.bin").unlink()
    assert _keyframe(cap, tmp_path / "a", "--init", "points") == 2
    err = capsys.readouterr().err
    assert f"{cap}: the capture has no sparse points" in err and "--init random" in err
    assert _keyframe(cap, tmp_path / "b", "--random-points", "200", "--iterations", "2") == 0
    assert "random cloud in the cameras' common frustum (200 points)" in capsys.readouterr().err


def test_bad_options(capture, tmp_path, capsys):
    assert _keyframe(capture, tmp_path / "missing" / "kf") == 2
    assert "the parent folder of --out" in capsys.readouterr().err
    assert main(["keyframe", str(capture), "--out", str(tmp_path / "kf"), "--iterations", "0", "--device", "cpu"]) == 2
    assert "--iterations must be >= 1" in capsys.readouterr().err
    assert _keyframe(capture, tmp_path / "kf", "--test-cameras", "cam09") == 2
    assert "cam09" in capsys.readouterr().err


def test_keyframe_ply_loads_into_gaussians(capture, tmp_path):
    """The written PLY is the INRIA layout other tools read: x y z, normals, f_dc, f_rest (degree 1: 9), opacity,
    scale, rot."""
    out = tmp_path / "kf"
    assert _keyframe(capture, out, "--iterations", "1") == 0
    head = (out / "000000.ply").read_bytes().split(b"end_header")[0].decode()
    props = [ln.split()[-1] for ln in head.splitlines() if ln.startswith("property")]
    assert props[:6] == ["x", "y", "z", "nx", "ny", "nz"] and props[6:9] == ["f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[9:18] == [f"f_rest_{i}" for i in range(9)] and props[18:] == [
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    assert Gaussians.load_ply(out / "000000.ply", device="cpu").count > 0
