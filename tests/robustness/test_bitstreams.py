"""Damaged and unusable bitstreams: MotionVectorReader in-process (every seed), ``codgs-warp run`` on a handful.

The rule (issue 7): a clear error naming the file, or frames skipped with a warning naming the file; never a hang,
a crash, a traceback or non-finite motion vectors.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from robustness_cli import assert_clean_error, assert_ok_or_clean_error, run_stream
from robustness_corpus import (
    FLIP_SEEDS,
    TRUNCATE_SEEDS,
    camera_for_seed,
    decode_images,
    encode_resized,
    encode_with_bframes,
    find_lost_frame_seed,
    flip_bytes,
    truncate_bytes,
)

from codgs_warp.codec import CodecError, MotionVectorReader, NotLowDelayError, VideoFileError


def _read_all(path):
    """(frames, warnings, error) of reading ``path`` with MotionVectorReader (on_error='warn')."""
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        frames, err = [], None
        try:
            with MotionVectorReader(path) as r:
                frames = list(r)
        except CodecError as e:
            err = e
    return frames, [str(x.message) for x in w], err


def _check_reader_outcome(path, frames, msgs, err, total):
    p = str(path)
    if err is not None:
        assert isinstance(err, (ValueError, OSError)), type(err)
        assert str(err).startswith(p), f"error does not name the file: {err}"
        return "error"
    for m in msgs:
        assert p in m, f"warning does not name the file: {m}"
    idx = [f.index for f in frames]
    assert idx == sorted(set(idx)), f"frame indices not increasing: {idx}"
    assert all(0 <= i < total + 64 for i in idx), idx
    for f in frames:
        assert f.kind in ("I", "P")
        assert f.dst.shape == f.src.shape and f.size.shape == f.dst.shape and f.dst.shape[1:] == (2,)
        assert np.isfinite(f.dst).all() and np.isfinite(f.src).all()
        assert (f.size > 0).all()
    if len(frames) < total:
        assert msgs, f"{total - len(frames)} frames missing without a warning"
    return "warned" if msgs else "clean"


@pytest.mark.parametrize("seed", list(FLIP_SEEDS))
def test_flipped_bytes_reader(seed, tiny_dataset, tiny_cameras, tmp_path):
    """Bytes flipped at seeded offsets of one camera's mp4: a named error, or frames skipped / flagged with warnings."""
    cam = camera_for_seed(tiny_cameras, seed)
    data = (tiny_dataset / "videos" / f"{cam}.mp4").read_bytes()
    bad, _ = flip_bytes(data, seed)
    p = tmp_path / f"{cam}.mp4"
    p.write_bytes(bad)
    frames, msgs, err = _read_all(p)
    _check_reader_outcome(p, frames, msgs, err, 12)


@pytest.mark.parametrize("seed", list(TRUNCATE_SEEDS))
def test_truncated_reader(seed, tiny_dataset, tiny_cameras, tmp_path):
    """An mp4 cut at a seeded point: a named error (the index is gone) or the frames before the cut plus a warning."""
    cam = camera_for_seed(tiny_cameras, seed)
    data = (tiny_dataset / "videos" / f"{cam}.mp4").read_bytes()
    bad, n = truncate_bytes(data, seed)
    p = tmp_path / f"{cam}.mp4"
    p.write_bytes(bad)
    frames, msgs, err = _read_all(p)
    _check_reader_outcome(p, frames, msgs, err, 12)
    if n == 0:
        assert isinstance(err, VideoFileError)


def test_flip_outcomes_summary(tiny_dataset, tiny_cameras, tmp_path):
    """The share of each outcome over the flip seeds (the figure in docs/robustness.md), all within the rule."""
    out = {"error": 0, "warned": 0, "clean": 0}
    for seed in FLIP_SEEDS:
        cam = camera_for_seed(tiny_cameras, seed)
        p = tmp_path / f"{seed}.mp4"
        p.write_bytes(flip_bytes((tiny_dataset / "videos" / f"{cam}.mp4").read_bytes(), seed)[0])
        out[_check_reader_outcome(p, *_read_all(p), 12)] += 1
    assert sum(out.values()) == len(FLIP_SEEDS) >= 50
    assert out["warned"] > 0 and out["error"] > 0  # the corpus reaches both branches


def test_unknown_codec_tag(tiny_dataset, tmp_path):
    """A damaged sample description (the avc1 tag) leaves PyAV without a codec context: a named CorruptVideoError
    (it was an AttributeError on None in probe.stream_max_ref_frames; fixed in codec/probe.open_input)."""
    data = bytearray((tiny_dataset / "videos" / "1.mp4").read_bytes())
    i = data.find(b"avc1", data.find(b"stsd"))  # the sample entry, not the ftyp brand
    assert i > 0
    data[i : i + 4] = b"zzz9"
    p = tmp_path / "1.mp4"
    p.write_bytes(bytes(data))
    frames, msgs, err = _read_all(p)
    assert err is not None and str(err).startswith(str(p)), err


def test_undecodable_metadata_text(tiny_dataset, tmp_path):
    """A flipped byte inside a metadata string (the handler name) must not raise UnicodeDecodeError from PyAV
    (fixed in codec/probe.open_input with metadata_errors='replace')."""
    data = bytearray((tiny_dataset / "videos" / "1.mp4").read_bytes())
    i = data.find(b"VideoHandler")
    assert i > 0
    data[i + 3] = 0xFF
    p = tmp_path / "1.mp4"
    p.write_bytes(bytes(data))
    frames, msgs, err = _read_all(p)
    assert err is None and len(frames) == 12, (err, msgs)


@pytest.fixture(scope="module")
def lost_frame(tiny_dataset, tiny_cameras):
    """(camera, seed, skipped frame indices): a flip seed after which one camera loses frames in the middle."""
    cam = tiny_cameras[0]
    found = find_lost_frame_seed((tiny_dataset / "videos" / f"{cam}.mp4").read_bytes(), 12)
    assert found is not None, "no flip seed loses a middle frame of this stream"
    return cam, found[0], found[1]


@pytest.mark.parametrize("seed", [0, 3, 26, 43])
def test_flipped_bytes_cli(seed, dataset_copy, tiny_cameras, tmp_path):
    """A handful of flip seeds through ``codgs-warp run``: completes with a warning per damaged frame, or one
    clean error naming the file; metrics.json of a stopped run says it is incomplete."""
    ds = dataset_copy()
    cam = camera_for_seed(tiny_cameras, seed)
    p = ds / "videos" / f"{cam}.mp4"
    p.write_bytes(flip_bytes(p.read_bytes(), seed)[0])
    out = tmp_path / "out"
    proc = run_stream(ds, out)
    res = assert_ok_or_clean_error(proc, f"{cam}.mp4")
    if res == "ok":
        assert "warning" in proc.stderr  # a damaged stream is never silent
    if (out / "metrics.json").exists():
        m = json.loads((out / "metrics.json").read_text())
        assert m["frames"] >= 1
        if res != "ok":
            assert m["complete"] is False


def test_lost_frame_cli(lost_frame, dataset_copy, tmp_path):
    """One camera loses a middle frame (it does not decode): the frame is dropped from every camera with a
    warning naming the file and the stream goes on to the end (it stopped with 'cameras out of step')."""
    cam, seed, skipped = lost_frame
    ds = dataset_copy()
    p = ds / "videos" / f"{cam}.mp4"
    p.write_bytes(flip_bytes(p.read_bytes(), seed)[0])
    out = tmp_path / "out"
    proc = run_stream(ds, out)
    assert assert_ok_or_clean_error(proc) == "ok", proc.stderr[-3000:]
    assert f"{cam}.mp4: frame {skipped[0]} did not decode" in proc.stderr, proc.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert not set(skipped) & set(m["frame_indices"]) and m["frames"] == 12 - len(skipped)
    assert m["frame_indices"][-1] == 11


def test_truncated_cli(dataset_copy, tiny_cameras, tmp_path):
    """A camera's mp4 cut in half through ``codgs-warp run``: one clean error naming the file."""
    ds = dataset_copy()
    p = ds / "videos" / f"{tiny_cameras[2]}.mp4"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    proc = run_stream(ds, tmp_path / "out")
    assert_ok_or_clean_error(proc, f"{tiny_cameras[2]}.mp4")
    assert (tmp_path / "out" / "metrics.json").exists() or "no frame" in proc.stderr


def test_missing_camera_file_cli(dataset_copy, tiny_cameras, tmp_path):
    ds = dataset_copy()
    (ds / "videos" / f"{tiny_cameras[1]}.mp4").unlink()
    assert_clean_error(run_stream(ds, tmp_path / "out"), f"{tiny_cameras[1]}.mp4", "not found")


def test_empty_camera_file_cli(dataset_copy, tiny_cameras, tmp_path):
    ds = dataset_copy()
    (ds / "videos" / f"{tiny_cameras[3]}.mp4").write_bytes(b"")
    assert_clean_error(run_stream(ds, tmp_path / "out"), f"{tiny_cameras[3]}.mp4", "empty")


def test_empty_camera_file_reader(tmp_path):
    p = tmp_path / "0.mp4"
    p.write_bytes(b"")
    with pytest.raises(VideoFileError, match="empty"):
        MotionVectorReader(p)


@pytest.fixture(scope="module")
def tiny_images(tiny_dataset, tiny_cameras):
    return decode_images(tiny_dataset / "videos" / f"{tiny_cameras[1]}.mp4")


def test_bframes_reader(tiny_images, tmp_path):
    p = tmp_path / "b.mp4"
    encode_with_bframes(tiny_images, p)
    with pytest.raises(NotLowDelayError, match="B-frame"):
        with MotionVectorReader(p) as r:
            list(r)


def test_bframes_cli(dataset_copy, tiny_cameras, tiny_images, tmp_path):
    """A camera re-encoded with B-frames: one clean error naming it and saying B-frame."""
    ds = dataset_copy()
    encode_with_bframes(tiny_images, ds / "videos" / f"{tiny_cameras[1]}.mp4")
    line = assert_clean_error(run_stream(ds, tmp_path / "out"), "B-frame")
    assert f"{tiny_cameras[1]}.mp4" in line or "no frame could be streamed" not in line


def test_resolution_differs_from_calibration_cli(dataset_copy, tiny_cameras, tiny_images, tmp_path):
    ds = dataset_copy()
    encode_resized(tiny_images, ds / "videos" / f"{tiny_cameras[4]}.mp4", width=128, height=80)
    assert_clean_error(run_stream(ds, tmp_path / "out"), f"{tiny_cameras[4]}.mp4", "128x80", "160x96")


def test_not_a_video_cli(dataset_copy, tiny_cameras, tmp_path):
    ds = dataset_copy()
    (ds / "videos" / f"{tiny_cameras[0]}.mp4").write_bytes(b"this is not an mp4 file\n" * 50)
    assert_clean_error(run_stream(ds, tmp_path / "out"), f"{tiny_cameras[0]}.mp4")


def test_multiview_drops_a_frame_one_camera_lost(lost_frame, tiny_dataset, tiny_cameras, tmp_path):
    """MultiViewReader keeps the cameras in step when one camera's frame does not decode: that frame index is
    dropped from all cameras with a warning naming the file (it raised 'cameras out of step' and stopped the
    stream; fixed in codec/multiview.py)."""
    from codgs_warp.codec import MultiViewReader

    paths = []
    for c in tiny_cameras:
        p = tmp_path / f"{c}.mp4"
        data = (tiny_dataset / "videos" / f"{c}.mp4").read_bytes()
        p.write_bytes(flip_bytes(data, lost_frame[1])[0] if c == lost_frame[0] else data)
        paths.append(p)
    skipped = lost_frame[2]
    with pytest.warns(UserWarning, match=rf"{lost_frame[0]}.mp4: frame {skipped[0]} did not decode; dropped"):
        with MultiViewReader(paths, threads=2) as mv:
            frames = list(mv)
    assert [f.index for f in frames] == [i for i in range(12) if i not in skipped]
    for f in frames:
        assert len(f.motions) == len(paths) and {m.index for m in f.motions} == {f.index}
