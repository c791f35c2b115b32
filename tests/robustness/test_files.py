"""Damaged PLYs (Gaussians.load_ply, and the keyframe of ``codgs-warp run``) and metadata (open_dataset, and
``codgs-warp run``): a clear error naming the file and the property / key, or a load whose Gaussians stay finite
through a render and a motion update. Outputs already written by an earlier run are never lost."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from robustness_cli import assert_clean_error, assert_finite_gaussians, run_stream
from robustness_corpus import (
    META_CASES,
    PLY_CASES,
    damage_meta,
    read_ply_columns,
    shifted_motions,
    truncated_ply,
    write_ply_columns,
)

from codgs_warp.gaussians import Gaussians
from codgs_warp.io import open_dataset


@pytest.fixture(scope="module")
def keyframe_columns(tiny_dataset):
    return read_ply_columns(tiny_dataset / "keyframes" / "000000.ply")


@pytest.mark.parametrize("case", list(PLY_CASES))
def test_ply_case(case, keyframe_columns, tiny_dataset, tmp_path):
    fn, expected, word = PLY_CASES[case]
    p = tmp_path / f"{case}.ply"
    write_ply_columns(p, fn(keyframe_columns))
    if expected == "error":
        with pytest.raises(ValueError) as e:
            Gaussians.load_ply(p, device="cpu")
        msg = str(e.value)
        assert msg.startswith(str(p)) and word in msg and "\n" not in msg, msg
        return
    g = Gaussians.load_ply(p, device="cpu")
    assert_finite_gaussians(g, case)
    # what loads must render and update without NaN (a huge or vanishing scale is the risk)
    from codgs_warp.config import UpdateConfig
    from codgs_warp.motion import MotionUpdater
    from codgs_warp.rendering import render

    ds = open_dataset(tiny_dataset)
    out = render(g, ds.train, mode="rgb+depth")
    assert np.isfinite(out.rgb).all() and np.isfinite(out.depth).all() and np.isfinite(out.alpha).all(), case
    upd = MotionUpdater(UpdateConfig.preset("light"), ds.train, device="cpu")
    upd.step(g, shifted_motions(ds.train.count, ds.train.width, ds.train.height))
    assert_finite_gaussians(g, case)


def test_ply_truncated(tiny_dataset, tmp_path):
    p = tmp_path / "cut.ply"
    truncated_ply(tiny_dataset / "keyframes" / "000000.ply", p)
    with pytest.raises(ValueError, match="truncated") as e:
        Gaussians.load_ply(p)
    assert str(e.value).startswith(str(p))


@pytest.mark.parametrize("case", ["list_in_vertex", "inflated_count", "negative_count", "ascii_claim", "no_end_header"])
def test_ply_header_damage(case, tiny_dataset, tmp_path):
    """A damaged header: a ValueError naming the file (a list property in the vertex element raised TypeError
    from NumPy, which the CLI does not catch: fixed in ply.read_ply_vertices)."""
    import re

    data = (tiny_dataset / "keyframes" / "000000.ply").read_bytes()
    i = data.index(b"end_header\n") + len(b"end_header\n")
    hdr, body = data[:i].decode(), data[i:]
    hdr = {
        "list_in_vertex": lambda h: h.replace("property float x\n", "property list uchar int x\n"),
        "inflated_count": lambda h: re.sub(r"element vertex \d+", "element vertex 999999999999", h),
        "negative_count": lambda h: re.sub(r"element vertex \d+", "element vertex -5", h),
        "ascii_claim": lambda h: h.replace("binary_little_endian", "ascii"),
        "no_end_header": lambda h: h.replace("end_header\n", ""),
    }[case](hdr)
    p = tmp_path / "h.ply"
    p.write_bytes(hdr.encode() + (b"" if case == "no_end_header" else body))
    with pytest.raises(ValueError) as e:
        Gaussians.load_ply(p)
    assert str(e.value).startswith(str(p)), e.value


def test_ply_with_a_face_element_after_the_vertices(tiny_dataset, tmp_path):
    data = (tiny_dataset / "keyframes" / "000000.ply").read_bytes()
    i = data.index(b"end_header\n")
    p = tmp_path / "mesh.ply"
    p.write_bytes(
        data[:i]
        + b"element face 1\nproperty list uchar int vertex_indices\n"
        + data[i:]
        + bytes([3])
        + (1).to_bytes(4, "little") * 3
    )
    assert Gaussians.load_ply(p).count == Gaussians.load_ply(tiny_dataset / "keyframes" / "000000.ply").count


def test_ply_not_a_ply_and_missing(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(ValueError, match="not a PLY"):
        Gaussians.load_ply(p)
    with pytest.raises(ValueError, match="cannot open"):
        Gaussians.load_ply(tmp_path / "absent.ply")


def test_from_arrays_negative_scale():
    """A negative linear scale cannot be stored (log form); from_arrays refuses it by name."""
    with pytest.raises(ValueError, match="scales"):
        Gaussians.from_arrays(
            means=np.zeros((2, 3)),
            quats=[[1, 0, 0, 0]] * 2,
            scales=[[0.1, -0.1, 0.1]] * 2,
            opacities=[0.5, 0.5],
            colors=np.zeros((2, 3)),
        )


def test_saved_ply_is_world_readable(tmp_path):
    """save_ply writes through mkstemp: the file must get the usual umask permissions, not 0600
    (fixed in ply.write_ply_vertices), or a keyframe written by one user is unreadable to the next."""
    g = Gaussians.from_arrays(
        means=np.zeros((2, 3)),
        quats=[[1, 0, 0, 0]] * 2,
        scales=np.full((2, 3), 0.1),
        opacities=[0.5, 0.5],
        colors=np.zeros((2, 3)),
    )
    p = tmp_path / "g.ply"
    old = os.umask(0o022)
    try:
        g.save_ply(p)
    finally:
        os.umask(old)
    assert (p.stat().st_mode & 0o777) == 0o644


@pytest.mark.parametrize("case", ["nan_mean", "zero_vertices", "missing_opacity"])
def test_ply_keyframe_cli(case, dataset_copy, keyframe_columns, tmp_path):
    """A damaged keyframe PLY through ``codgs-warp run``: one clean error naming the PLY and the property."""
    ds = dataset_copy()
    fn, _, word = PLY_CASES[case]
    write_ply_columns(ds / "keyframes" / "000000.ply", fn(keyframe_columns))
    assert_clean_error(run_stream(ds, tmp_path / "out"), "000000.ply", word)


@pytest.mark.parametrize("case", list(META_CASES))
def test_metadata_open_dataset(case, dataset_copy):
    ds = dataset_copy()
    damage_meta(ds, case)
    with pytest.raises((ValueError, OSError)) as e:
        open_dataset(ds)
    msg = str(e.value)
    assert "\n" not in msg, msg
    for w in META_CASES[case][2]:
        assert w in msg, (w, msg)


@pytest.mark.parametrize("case", ["train_missing_k", "train_w2c_3x4", "train_singular_k", "train_camera_dropped"])
def test_metadata_cli(case, dataset_copy, tmp_path):
    ds = dataset_copy()
    damage_meta(ds, case)
    assert_clean_error(run_stream(ds, tmp_path / "out"), *META_CASES[case][2])


def test_metadata_missing_and_invalid_json(dataset_copy):
    ds = dataset_copy()
    (ds / "test_meta.json").unlink()
    with pytest.raises(OSError, match="test_meta.json"):
        open_dataset(ds)
    (ds / "test_meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="test_meta.json"):
        open_dataset(ds)


def test_failed_run_keeps_earlier_outputs(dataset_copy, tiny_dataset, tmp_path):
    """A good run writes metrics.json, frames.csv, the plot and the PLYs; a second run into the same --out
    (``--overwrite``: without it a new run goes to a numbered sibling) that fails (damaged metadata: at open; a missing
    keyframe: mid-stream) leaves every earlier file intact or replaces it with a complete one — nothing truncated."""
    out = tmp_path / "out"
    proc = run_stream(tiny_dataset, out, "--save-gaussians")
    assert proc.returncode == 0, proc.stderr[-3000:]
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    plys = sorted((out / "gaussians").iterdir())
    assert {"metrics.json", "frames.csv", "gop_psnr_ssim.png"} <= set(before) and len(plys) == 12

    bad = dataset_copy("bad")
    damage_meta(bad, "train_singular_k")
    assert_clean_error(run_stream(bad, out, "--save-gaussians", "--overwrite"), "train_meta.json")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before

    stop = dataset_copy("stop")
    (stop / "keyframes" / "000008.ply").unlink()  # the I-frame at 8 has no keyframe: the stream stops there
    proc = run_stream(stop, out, "--save-gaussians", "--overwrite")
    assert_clean_error(proc, "frame 8", "keyframe")
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["frames"] == 8
    for p in sorted((out / "gaussians").iterdir()):
        assert_finite_gaussians(Gaussians.load_ply(p, device="cpu"), p.name)  # each PLY complete and loadable
    assert not [p for p in out.rglob("*") if ".tmp" in p.name or "partial" in p.name]


def test_reference_image_missing_mid_stream(dataset_copy, tmp_path):
    """A held-out view's ground-truth PNG of frame 5 is gone: the run stops there with one error line naming the
    PNG, and metrics.json keeps frames 0-4 ("complete": false)."""
    ds = dataset_copy()
    test_cam = json.loads((ds / "test_meta.json").read_text())["cam_id"][0][0]
    (ds / "gt_images" / str(test_cam) / "000005.png").unlink()
    out = tmp_path / "out"
    assert_clean_error(run_stream(ds, out), "000005.png")
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["frame_indices"] == [0, 1, 2, 3, 4]


def test_damaged_keyframe_mid_stream_cli(dataset_copy, keyframe_columns, tmp_path):
    """--keyframes DIR whose I-frame 8 PLY holds a NaN: the run stops at frame 8 with one error line naming that
    PLY and the property; frames 0-7 are kept. A --keyframes folder that does not exist is refused up front."""
    ds = dataset_copy()
    kf = tmp_path / "kf"
    kf.mkdir()
    (kf / "000000.ply").write_bytes((ds / "keyframes" / "000000.ply").read_bytes())
    write_ply_columns(kf / "000008.ply", PLY_CASES["nan_mean"][0](keyframe_columns))
    out = tmp_path / "out"
    assert_clean_error(run_stream(ds, out, "--keyframes", kf), "000008.ply", "'x'")
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["frame_indices"] == list(range(8))
    assert_clean_error(
        run_stream(ds, tmp_path / "out2", "--keyframes", tmp_path / "absent"), "absent", "no such file or directory"
    )
