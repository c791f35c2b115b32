"""Tests of codgs_warp.codec: low-delay encoding, motion-vector export, multi-view reading, bad files.

The videos are small (128x96, 8-16 frames) and written by the tests into tmp_path.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import warnings

import av
import cv2
import numpy as np
import numpy.lib.recfunctions as rfn
import pytest

import codgs_warp.codec.multiview as mvmod
from codgs_warp.cli import main
from codgs_warp.codec import (
    CameraMismatchError,
    CodecError,
    CorruptVideoError,
    EncodeError,
    FrameMotion,
    MotionVectorReader,
    MultiViewReader,
    NotLowDelayError,
    VideoFileError,
    check_low_delay,
    encode_video,
    h264_max_ref_frames,
    load_motion_npz,
    motion_from_side_data,
    probe,
    read_motion,
    reencode_low_delay,
    save_motion_npz,
    scaled_size,
)
from codgs_warp.codec.synthetic import make_texture, translating_frames

H, W = 96, 128


def _frames(n=12, velocity=(1.3, -0.6), seed=0):
    return translating_frames(H, W, n, velocity, seed=seed)


def _run_with_timeout(fn, timeout=30.0):
    """Run fn() in a thread; fail the test if it has not returned after ``timeout`` seconds (a hang)."""
    box = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed back to the test
            box["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), f"{fn} did not return within {timeout} s (hang)"
    if "error" in box:
        raise box["error"]
    return box["value"]


def _plain_pyav_encode(frames, path, options=None):
    """An mp4 written with PyAV's libx264 defaults (B-frames, several references): not low delay."""
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx264", rate=30)
        st.width, st.height, st.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        if options:
            st.options = options
        for f in frames:
            for p in st.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(p)
        for p in st.encode():
            out.mux(p)


# --- encoder ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gop", [None, 5])
def test_encoder_writes_p_only_with_i_frames_where_asked(tmp_path, gop):
    path = tmp_path / "cam.mp4"
    n = 16
    s = encode_video(_frames(n), path, gop=gop)
    expected_i = [0] if gop is None else [0, 5, 10, 15]
    assert (s.frames, s.width, s.height, s.gop) == (n, W, H, gop)
    assert s.i_frames == expected_i
    assert s.bytes == os.path.getsize(path) > 0
    check = check_low_delay(path)
    assert check.kinds == "".join("I" if i in expected_i else "P" for i in range(n))
    assert check.low_delay and check.problem() is None and check.refs == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean stream reads without a single warning
        kinds = [m.kind for m in read_motion(path)]
    assert kinds == list(check.kinds)
    info = probe(path)
    assert (info.width, info.height, info.frames, info.fps, info.has_b_frames) == (W, H, n, 30.0, False)
    # only the final file is left behind, no temporary
    assert sorted(os.listdir(tmp_path)) == ["cam.mp4"]


def test_encoder_motion_search_knobs_and_refusals(tmp_path):
    frames = _frames(6)
    s = encode_video(
        frames,
        tmp_path / "a.mp4",
        x264_params={"me": "umh", "subme": 9, "merange": 24},
        crf=18,
        preset="faster",
        fps=25,
    )
    assert "me=umh" in s.x264_params and "subme=9" in s.x264_params and "merange=24" in s.x264_params
    assert "bframes=0" in s.x264_params and "ref=1" in s.x264_params and "scenecut=0" in s.x264_params
    assert probe(tmp_path / "a.mp4").fps == 25.0
    # the string form is accepted too; subme=0 means full-pel motion only
    encode_video(frames, tmp_path / "fullpel.mp4", x264_params="subme=0:me=dia")
    mvs = [m for m in read_motion(tmp_path / "fullpel.mp4") if m.kind == "P"]
    assert all(np.all(m.motion == np.round(m.motion)) for m in mvs)

    with pytest.raises(EncodeError, match="bframes=2"):
        encode_video(frames, tmp_path / "b.mp4", x264_params={"bframes": 2})
    with pytest.raises(EncodeError, match="ref=3"):
        encode_video(frames, tmp_path / "b.mp4", x264_params="ref=3")
    with pytest.raises(EncodeError, match="me=nope"):
        encode_video(frames, tmp_path / "b.mp4", x264_params={"me": "nope"})
    with pytest.raises(EncodeError, match="subme=40"):
        encode_video(frames, tmp_path / "b.mp4", x264_params={"subme": 40})
    with pytest.raises(EncodeError, match="gop"):
        encode_video(frames, tmp_path / "b.mp4", gop=0)
    with pytest.raises(EncodeError, match="preset"):
        encode_video(frames, tmp_path / "b.mp4", preset="warp-speed")
    with pytest.raises(EncodeError, match="dtype float32"):
        encode_video(frames.astype(np.float32) / 255, tmp_path / "b.mp4")
    with pytest.raises(EncodeError, match=r"frame 0 has shape \(96, 128\)"):
        encode_video(frames[..., 0], tmp_path / "b.mp4")
    with pytest.raises(EncodeError, match="frame 2 has shape"):
        encode_video([frames[0], frames[1], frames[2, :64]], tmp_path / "b.mp4")
    with pytest.raises(EncodeError, match="no frames"):
        encode_video([], tmp_path / "b.mp4")
    with pytest.raises(EncodeError, match="suffix"):
        encode_video(frames, tmp_path / "b.avi")
    with pytest.raises(VideoFileError, match="does not exist"):
        encode_video(frames, tmp_path / "no" / "such" / "b.mp4")
    # a failed encode leaves neither the output nor a temporary file behind
    assert sorted(os.listdir(tmp_path)) == ["a.mp4", "fullpel.mp4"]


_ENCODE_ONE = """
import hashlib, sys
import numpy as np
from codgs_warp.codec import encode_video
rng = np.random.default_rng(0)
base = (rng.random((360, 640, 3)) * 255).astype(np.uint8)
frames = [np.roll(base, (i, 2 * i), axis=(0, 1)) for i in range(8)]
encode_video(frames, sys.argv[1], gop=None, crf=20)
print(hashlib.sha1(open(sys.argv[1], "rb").read()).hexdigest())
"""


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs 2+ CPU cores and sched_setaffinity",
)
def test_encoder_bitstream_does_not_depend_on_the_core_count(tmp_path):
    # pins the default threads=1: x264's automatic thread count follows the cores it may use, and its motion search
    # (so every MV) changes with the thread count; at 640x360 one core and two cores gave different files before.
    script = tmp_path / "enc.py"
    script.write_text(_ENCODE_ONE)
    cores = sorted(os.sched_getaffinity(0))

    def run(cpus, name):
        def pin():
            os.sched_setaffinity(0, cpus)

        r = subprocess.run(
            [sys.executable, str(script), str(tmp_path / name)],
            capture_output=True,
            text=True,
            preexec_fn=pin,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        return r.stdout.strip()

    assert run(cores[:1], "one.mp4") == run(cores, "all.mp4")


def test_encoder_odd_sizes_refused_or_padded(tmp_path):
    frames = translating_frames(H + 1, W - 1, 4, (1.0, 0.0))
    with pytest.raises(EncodeError, match=r"127x97 is odd.*pad_odd"):
        encode_video(frames, tmp_path / "odd.mp4")
    s = encode_video(frames, tmp_path / "odd.mp4", pad_odd=True)
    assert (s.width, s.height) == (W, H + 2)
    ms = read_motion(tmp_path / "odd.mp4", with_images=True)
    img = ms[0].image
    assert img.shape == (H + 2, W, 3)
    # the original pixels keep their coordinates; the padded column repeats the last one (up to coding noise)
    assert np.abs(img[: H + 1, : W - 1].astype(int) - frames[0].astype(int)).mean() < 6
    assert np.abs(img[:, -1].astype(int) - img[:, -2].astype(int)).mean() < 6


def test_encoder_replaces_an_existing_file_only_on_success(tmp_path):
    path = tmp_path / "cam.mp4"
    encode_video(_frames(5), path)
    before = path.read_bytes()
    with pytest.raises(EncodeError):
        encode_video([_frames(2)[0], np.zeros((10, 10, 3), np.uint8)], path)
    assert path.read_bytes() == before


def test_containers_other_than_mp4(tmp_path):
    frames = _frames(6)
    for name in ("cam.mkv", "cam.h264"):
        encode_video(frames, tmp_path / name, gop=3)
        ms = read_motion(tmp_path / name)
        assert [m.kind for m in ms] == list("IPPIPP")
        assert [m.index for m in ms] == list(range(6))


# --- motion vectors -----------------------------------------------------------------------------------------


def _block_std(img_gray, dst, size):
    out = np.empty(len(dst))
    for k, ((u, v), (w, h)) in enumerate(zip(dst, size)):
        x0, y0 = int(u - w / 2), int(v - h / 2)
        out[k] = img_gray[y0 : y0 + h, x0 : x0 + w].std()
    return out


@pytest.mark.parametrize("velocity", [(1.3, -0.6), (-0.8, 1.55)])
def test_mvs_match_a_known_subpixel_translation(tmp_path, velocity):
    """Content moving by +v per frame: each block at dst in frame t came from dst - v in frame t-1."""
    n = 8
    frames = _frames(n, velocity, seed=3)
    encode_video(frames, tmp_path / "plane.mp4", crf=18)
    ms = read_motion(tmp_path / "plane.mp4")
    assert [m.kind for m in ms] == ["I"] + ["P"] * (n - 1)
    assert ms[0].num_blocks == 0
    motions = []
    for m in ms[1:]:
        assert m.dst.dtype == np.float32 and m.src.dtype == np.float32 and m.size.dtype == np.int32
        assert m.dst.shape == m.src.shape == m.size.shape == (m.num_blocks, 2)
        # block centres: a w x h block starting at a multiple of 4 (H.264 partitions) has dst = x0 + w/2
        corner = m.dst - m.size / 2
        assert np.all(corner % 4 == 0) and np.all(corner >= 0)
        assert np.all(corner + m.size <= [W, H])
        assert set(map(tuple, m.size)) <= {(16, 16), (16, 8), (8, 16), (8, 8)}
        # quarter-pel: motion is a multiple of 1/4 pixel (src = dst + motion_x / motion_scale)
        assert np.all((m.motion * 4) == np.round(m.motion * 4))
        gray = frames[m.index].astype(np.float32).mean(axis=2)
        textured = _block_std(gray, m.dst, m.size) > 8.0
        inside = np.all((m.src - m.size / 2 >= 0) & (m.src + m.size / 2 <= np.array([W, H])), axis=1)
        keep = textured & inside
        assert keep.sum() >= 0.4 * m.num_blocks
        motions.append(m.motion[keep])
    motion = np.concatenate(motions)
    # the sign: backward vectors point against the motion of the content (src = dst - velocity)
    assert np.all(np.sign(np.median(motion, axis=0)) == -np.sign(velocity))
    err = np.abs(motion + np.asarray(velocity, np.float32))
    assert np.median(err) <= 0.125 + 1e-6
    assert np.mean(np.all(err <= 0.25 + 1e-6, axis=1)) >= 0.9


def test_src_points_to_where_the_content_was_in_the_previous_decoded_frame(tmp_path):
    """Motion compensation with (dst, src) predicts decoded frame t from decoded frame t-1 (paper, Eq. 1)."""
    frames = _frames(5, (2.25, 0.75), seed=5)
    encode_video(frames, tmp_path / "plane.mp4", crf=16)
    ms = read_motion(tmp_path / "plane.mp4", with_images=True)
    for prev, cur in zip(ms[:-1], ms[1:]):
        a = prev.image.astype(np.float32).mean(axis=2)
        b = cur.image.astype(np.float32).mean(axis=2)
        err_mc, err_flipped = [], []
        for (u, v), (w, h), mot in zip(cur.dst, cur.size, cur.motion):
            x0, y0 = int(u - w / 2), int(v - h / 2)
            block = b[y0 : y0 + h, x0 : x0 + w]
            for sign, acc in ((1.0, err_mc), (-1.0, err_flipped)):
                M = np.float32([[1, 0, x0 + sign * mot[0]], [0, 1, y0 + sign * mot[1]]])
                pred = cv2.warpAffine(
                    a,
                    M,
                    (int(w), int(h)),
                    flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                    borderMode=cv2.BORDER_REPLICATE,
                )
                acc.append(np.abs(pred - block).mean())
        assert np.median(err_mc) < 0.5 * np.median(err_flipped)
        assert np.median(err_mc) < 4.0


def _ffmpeg_mv_records(rng, n):
    """Random AVMotionVector records in FFmpeg's memory layout (the dtype PyAV's to_ndarray gives)."""
    dtype = np.dtype(
        {
            "names": [
                "source",
                "w",
                "h",
                "src_x",
                "src_y",
                "dst_x",
                "dst_y",
                "flags",
                "motion_x",
                "motion_y",
                "motion_scale",
            ],
            "formats": ["<i4", "u1", "u1", "<i2", "<i2", "<i2", "<i2", "<u8", "<i4", "<i4", "<u2"],
            "offsets": [0, 4, 5, 6, 8, 10, 12, 16, 24, 28, 32],
            "itemsize": 40,
            "aligned": True,
        }
    )
    a = np.zeros(n, dtype)
    a["source"] = rng.choice([-1, -1, -1, 1], n)  # +1: a future reference (B-frames), to be dropped
    a["w"], a["h"] = rng.choice([8, 16], n), rng.choice([8, 16], n)
    a["dst_x"], a["dst_y"] = rng.integers(0, 640, n), rng.integers(0, 360, n)
    a["motion_x"], a["motion_y"] = rng.integers(-200, 200, n), rng.integers(-200, 200, n)
    a["motion_scale"] = rng.choice([2, 4, 8], n)
    return a


def test_motion_from_side_data_matches_a_per_record_loop(rng):
    a = _ffmpeg_mv_records(rng, 500)
    fast = motion_from_side_data(a, 7)  # FFmpeg layout: the byte-view path
    reordered = rfn.repack_fields(a[["motion_x", "source", "dst_y", "w", "dst_x", "h", "motion_y", "motion_scale"]])
    slow = motion_from_side_data(reordered, 7)  # any other layout: the field-by-field path
    rows = [r for r in a if r["source"] < 0]
    ref_dst = np.array([[r["dst_x"], r["dst_y"]] for r in rows], np.float32)
    ref_src = np.array(
        [
            [r["dst_x"] + r["motion_x"] / r["motion_scale"], r["dst_y"] + r["motion_y"] / r["motion_scale"]]
            for r in rows
        ],
        np.float32,
    )
    ref_size = np.array([[r["w"], r["h"]] for r in rows], np.int32)
    for m in (fast, slow):
        assert m.index == 7 and m.kind == "P" and m.num_blocks == len(rows)
        assert m.dst.dtype == m.src.dtype == np.float32 and m.size.dtype == np.int32
        np.testing.assert_array_equal(m.dst, ref_dst)
        np.testing.assert_allclose(m.src, ref_src, rtol=0, atol=1e-4)
        np.testing.assert_array_equal(m.size, ref_size)
    # edge cases: no records at all; only future-reference records
    assert motion_from_side_data(a[:0], 0).num_blocks == 0
    only_future = a[a["source"] > 0]
    assert motion_from_side_data(only_future, 0).dst.shape == (0, 2)


def test_static_content_gives_zero_motion(tmp_path):
    tex = (make_texture(H, W, seed=1) * 255).astype(np.uint8)
    frames = np.repeat(np.repeat(tex[None, ..., None], 3, axis=3), 6, axis=0)
    encode_video(frames, tmp_path / "static.mp4")
    for m in read_motion(tmp_path / "static.mp4")[1:]:
        assert m.kind == "P" and m.num_blocks > 0
        # zero motion almost everywhere; x264 may pick a quarter-pel vector where it lowers the residual of
        # the first P-frames (coding noise of the I-frame), never more
        assert np.mean(np.all(m.motion == 0, axis=1)) >= 0.9
        assert np.abs(m.motion).max() <= 0.25
        assert m.area == W * H  # skip blocks are exported too: the whole frame is covered


def test_blocks_tile_the_macroblock_grid_past_an_odd_multiple_of_16(tmp_path):
    # 120x88 is 7.5 x 5.5 macroblocks: the coded grid is 128x96 and its last row/column passes the border
    frames = translating_frames(88, 120, 4, (1.0, 0.5))
    encode_video(frames, tmp_path / "grid.mp4")
    for m in read_motion(tmp_path / "grid.mp4")[1:]:
        corner = m.dst - m.size / 2
        assert np.all(corner >= 0) and np.all(corner + m.size <= [128, 96])
        assert (corner + m.size).max(axis=0).tolist() == [128, 96]
        assert m.area >= 0.9 * 128 * 96  # translated texture: (almost) every block inter-coded


def test_reader_images_iteration_and_npz_round_trip(tmp_path):
    frames = _frames(6)
    encode_video(frames, tmp_path / "cam.mp4", crf=12)
    with MotionVectorReader(tmp_path / "cam.mp4", with_images=True) as r:
        assert (r.width, r.height, r.num_frames, r.codec, r.refs) == (W, H, 6, "h264", 1)
        first = r.read()
        rest = list(r)
        assert r.read() is None
    ms = [first] + rest
    assert [m.index for m in ms] == list(range(6))
    for m, f in zip(ms, frames):
        assert m.image.dtype == np.uint8 and m.image.shape == (H, W, 3)
        assert np.abs(m.image.astype(int) - f.astype(int)).mean() < 4  # decoded ~ encoded at crf 12
    assert all(m.image is None for m in read_motion(tmp_path / "cam.mp4"))

    save_motion_npz(tmp_path / "mv.npz", ms)
    back = load_motion_npz(tmp_path / "mv.npz")
    assert [(b.index, b.kind) for b in back] == [(m.index, m.kind) for m in ms]
    for a, b in zip(ms, back):
        np.testing.assert_array_equal(a.dst, b.dst)
        np.testing.assert_array_equal(a.src, b.src)
        np.testing.assert_array_equal(a.size, b.size)
    np.savez(tmp_path / "bad.npz", index=np.zeros(2))
    with pytest.raises(CorruptVideoError, match="bad.npz.*'kind'"):
        load_motion_npz(tmp_path / "bad.npz")


def test_b_frame_stream_is_refused_with_a_re_encode_hint(tmp_path):
    path = tmp_path / "bframes.mp4"
    _plain_pyav_encode(_frames(12), path)  # libx264 defaults: B-frames, 3+ references
    check = check_low_delay(path)
    assert "B" in check.kinds and not check.low_delay and "B" in check.problem()
    assert h264_max_ref_frames(path) > 1
    assert probe(path).has_b_frames
    with pytest.warns(UserWarning, match="reference frames"):
        reader = MotionVectorReader(path)
    with pytest.raises(NotLowDelayError, match=r"bframes\.mp4: frame \d+ is a B-frame.*codgs-warp encode"):
        list(reader)
    with pytest.warns(UserWarning, match="reference frames"):
        with MultiViewReader([path, path], names=["a", "b"]) as mv:
            with pytest.raises(NotLowDelayError, match="B-frame"):
                list(mv)
    # re-encoding it fixes it (here also halving the size, as the N3DV loader does)
    size = scaled_size(W, H, 0.5)
    s = reencode_low_delay(path, tmp_path / "fixed.mp4", size=size, gop=6)
    assert (s.frames, s.width, s.height, s.i_frames) == (12, 64, 48, [0, 6])
    assert check_low_delay(tmp_path / "fixed.mp4").low_delay
    assert scaled_size(1352, 1014, 0.5) == (676, 508) and scaled_size(2704, 2028, 0.5) == (1352, 1014)


def test_multi_reference_stream_warns(tmp_path):
    path = tmp_path / "ref3.mp4"
    _plain_pyav_encode(_frames(6), path, {"x264-params": "bframes=0:ref=3"})
    assert h264_max_ref_frames(path) == 3
    with pytest.warns(UserWarning, match="3 reference frames.*codgs-warp encode"):
        ms = read_motion(path)
    assert all(m.kind in "IP" for m in ms)


def _encode_with(codec, frames, path, options):
    with av.open(str(path), "w") as out:
        st = out.add_stream(codec, rate=30)
        st.width, st.height, st.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        st.options = options
        for f in frames:
            for p in st.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(p)
        for p in st.encode():
            out.mux(p)


def test_other_codecs_mpeg4_read_hevc_refused(tmp_path):
    frames = _frames(6, (1.5, -0.5))
    _encode_with("mpeg4", frames, tmp_path / "part2.mp4", {"bf": "0"})  # MPEG-4 Part 2: half-pel MVs
    ms = read_motion(tmp_path / "part2.mp4")
    assert [m.kind for m in ms] == list("IPPPPP")
    assert np.allclose(np.median(np.concatenate([m.motion for m in ms[1:]]), axis=0), (-1.5, 0.5), atol=0.25)
    try:
        av.codec.Codec("libx265", "w")
    except Exception:
        pytest.skip("this FFmpeg has no libx265 encoder")
    _encode_with("libx265", frames, tmp_path / "hevc.mp4", {"x265-params": "log-level=none:bframes=0"})
    assert "no motion-vector export" in check_low_delay(tmp_path / "hevc.mp4").problem()
    with pytest.raises(NotLowDelayError, match="hevc.mp4: codec hevc has no motion-vector export.*codgs-warp encode"):
        MotionVectorReader(tmp_path / "hevc.mp4")


# --- bad files ----------------------------------------------------------------------------------------------


def test_missing_empty_and_non_video_files(tmp_path):
    with pytest.raises(VideoFileError, match="nothere.mp4: no such video file"):
        MotionVectorReader(tmp_path / "nothere.mp4")
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(VideoFileError, match="empty.mp4: empty file"):
        probe(tmp_path / "empty.mp4")
    with pytest.raises(VideoFileError, match="is a directory"):
        MotionVectorReader(tmp_path)
    (tmp_path / "text.mp4").write_bytes(b"this is not a video\n" * 50)
    with pytest.raises(CorruptVideoError, match="text.mp4"):
        MotionVectorReader(tmp_path / "text.mp4")
    with pytest.raises(VideoFileError, match="nothere"):
        MultiViewReader([tmp_path / "nothere.mp4"])
    # every one of them is a ValueError or OSError, which the CLI prints as one line
    assert issubclass(VideoFileError, OSError) and issubclass(CorruptVideoError, ValueError)
    assert issubclass(NotLowDelayError, ValueError) and issubclass(CameraMismatchError, ValueError)


def _read_all(path, on_error="warn"):
    """(frames, warnings, error) of reading path to the end."""
    out, err = [], None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            with MotionVectorReader(path, on_error=on_error) as r:
                for m in r:
                    out.append(m)
        except CodecError as e:
            err = e
    return out, [str(w.message) for w in caught], err


@pytest.mark.parametrize("cut", [0.03, 0.2, 0.5, 0.8, 0.97])
def test_truncated_file_yields_a_prefix_then_reports(tmp_path, cut):
    good = tmp_path / "good.mp4"
    n = 12
    encode_video(_frames(n), good, gop=4)
    data = good.read_bytes()
    bad = tmp_path / "cut.mp4"
    bad.write_bytes(data[: int(len(data) * cut)])
    frames, msgs, err = _run_with_timeout(lambda: _read_all(bad))
    assert err is not None or msgs, "a truncated file must give an error or warnings"
    assert all("cut.mp4" in m for m in msgs)
    if err is not None:
        assert "cut.mp4" in str(err) and len(str(err).splitlines()) == 1
    # what was yielded is a clean prefix 0..k-1 of the stream, with the right kinds
    assert [m.index for m in frames] == list(range(len(frames)))
    assert [m.kind for m in frames] == ["I" if i % 4 == 0 else "P" for i in range(len(frames))]
    assert len(frames) < n
    if frames:
        # on_error="raise": the same prefix, then CorruptVideoError
        frames2, _, err2 = _run_with_timeout(lambda: _read_all(bad, on_error="raise"))
        assert isinstance(err2, CorruptVideoError) and "cut.mp4" in str(err2)
        assert [m.index for m in frames2] == [m.index for m in frames]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_corrupt_bytes_never_hang_or_raise_raw_errors(tmp_path, seed):
    good = tmp_path / "good.mp4"
    encode_video(_frames(10), good)
    data = bytearray(good.read_bytes())
    rng = np.random.default_rng(seed)
    start = data.find(b"mdat") + 8  # damage the coded frames, not only the index
    for i in rng.integers(start, len(data), 12):
        data[i] ^= int(rng.integers(1, 256))
    bad = tmp_path / "corrupt.mp4"
    bad.write_bytes(bytes(data))
    frames, msgs, err = _run_with_timeout(lambda: _read_all(bad))  # only CodecError may escape
    assert msgs or err is not None, "damage in the coded frames must be reported"
    assert len(frames) <= 10
    assert all(m.kind in ("I", "P") for m in frames)
    assert all("corrupt.mp4" in m for m in msgs)
    if err is not None:
        assert "corrupt.mp4" in str(err)
    # damaging the container index makes it unreadable: a clear error when opening
    data2 = bytearray(good.read_bytes())
    moov = data2.find(b"moov")
    data2[moov : moov + 200] = bytes(200)
    bad2 = tmp_path / "noindex.mp4"
    bad2.write_bytes(bytes(data2))
    frames, msgs, err = _run_with_timeout(lambda: _read_all(bad2))
    assert err is not None and "noindex.mp4" in str(err)


# --- multi-view ---------------------------------------------------------------------------------------------


def _cameras(tmp_path, n_cams=3, n=10, gop=5):
    paths = []
    for c in range(n_cams):
        p = tmp_path / f"cam{c:02d}.mp4"
        encode_video(translating_frames(H, W, n, (0.5 + 0.5 * c, -0.25 * c), seed=c), p, gop=gop)
        paths.append(p)
    return paths


def _assert_same(mv_frames, singles):
    assert len(mv_frames) == len(singles[0])
    for t, f in enumerate(mv_frames):
        assert f.index == t and f.kind == ("I" if t % 5 == 0 else "P")
        assert f.decode_ms >= 0 and f.wait_ms >= 0
        for c, m in enumerate(f.motions):
            ref = singles[c][t]
            assert isinstance(m, FrameMotion) and m.index == t and m.kind == ref.kind
            np.testing.assert_array_equal(m.src, ref.src)
            np.testing.assert_array_equal(m.dst, ref.dst)
            np.testing.assert_array_equal(m.size, ref.size)


@pytest.mark.parametrize("prefetch", [True, False])
def test_multiview_matches_single_readers(tmp_path, prefetch):
    paths = _cameras(tmp_path)
    singles = [read_motion(p) for p in paths]
    with MultiViewReader(paths, threads=2, prefetch=prefetch, with_images=True) as mv:
        assert mv.names == ["cam00", "cam01", "cam02"] and mv.num_frames == 10
        frames = list(mv)
    _assert_same(frames, singles)
    assert all(m.image.shape == (H, W, 3) for f in frames for m in f.motions)


def test_multiview_prefetch_reads_one_frame_ahead(tmp_path):
    paths = _cameras(tmp_path, n_cams=2, n=4)
    for prefetch, ahead in ((True, 1), (False, 0)):
        with MultiViewReader(paths, threads=2, prefetch=prefetch) as mv:
            for t in range(4):
                f = next(mv)
                assert f.index == t
                mv.wait_read_ahead()  # let the read-ahead in flight finish, then count
                read = [r.frames_read for r in mv.backend.readers]
                assert read == [min(t + 1 + ahead, 4)] * 2
            assert mv.read() is None
    # leaving early with a read-ahead in flight: close() waits for it and releases every decoder
    mv = MultiViewReader(paths, threads=2, prefetch=True)
    readers = list(mv.backend.readers)
    assert next(mv).index == 0
    _run_with_timeout(mv.close, timeout=20)
    assert all(r.closed for r in readers)
    assert mv.read() is None


def test_multiview_process_backend_matches(tmp_path):
    paths = _cameras(tmp_path)
    singles = [read_motion(p) for p in paths]
    with MultiViewReader(paths, threads=2, backend="process") as mv:
        assert mv.num_frames == 10 and mv.sizes == [(W, H)] * 3
        frames = list(mv)
    _assert_same(frames, singles)
    # a worker's warnings and errors reach the caller: a B-frame camera warns (several references) when its
    # worker opens it, then raises NotLowDelayError from the worker
    bframes = tmp_path / "bframes.mp4"
    _plain_pyav_encode(_frames(10), bframes)
    with pytest.warns(UserWarning, match="bframes.mp4: H.264 stream uses .* reference frames"):
        with MultiViewReader([paths[1], bframes], threads=2, backend="process") as mv:
            with pytest.raises(NotLowDelayError, match="bframes.mp4.*B-frame"):
                list(mv)
    # leaving early with a read-ahead in flight stops the worker processes
    mv = MultiViewReader(paths, threads=2, backend="process", prefetch=True)
    procs = list(mv.backend.procs)
    assert next(mv).index == 0
    _run_with_timeout(mv.close, timeout=30)
    assert not any(p.is_alive() for p in procs)


def test_multiview_reports_disagreeing_cameras_by_name(tmp_path):
    paths = _cameras(tmp_path, n_cams=2, n=10, gop=5)
    short = tmp_path / "short.mp4"
    encode_video(translating_frames(H, W, 8, (1, 0)), short, gop=5)
    with pytest.raises(CameraMismatchError, match=r"frame count: 10 frames: left, right; 8 frames: short"):
        MultiViewReader(paths + [short], names=["left", "right", "short"])
    other_gop = tmp_path / "gop4.mp4"
    encode_video(translating_frames(H, W, 10, (1, 0)), other_gop, gop=4)
    with MultiViewReader(paths + [other_gop], names=["left", "right", "odd"]) as mv:
        got = []
        with pytest.raises(CameraMismatchError, match=r"I/P pattern at frame 4: P-frame: left, right; I-frame: odd"):
            for f in mv:
                got.append(f.index)
        assert got == [0, 1, 2, 3]
    # a camera whose file is cut short: its index still lists 10 frames, it ends early
    cut = tmp_path / "cut.mp4"
    data = paths[0].read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.75)])
    with pytest.warns(UserWarning, match="cut.mp4"):
        with MultiViewReader([paths[1], cut], names=["right", "cut"]) as mv:
            with pytest.raises(CameraMismatchError, match=r"cut"):
                list(mv)
    with pytest.raises(ValueError, match="2 names for 3 paths"):
        MultiViewReader(paths + [short], names=["a", "b"])
    with pytest.raises(ValueError, match="backend"):
        MultiViewReader(paths, backend="fork")


# --- command line -------------------------------------------------------------------------------------------


def test_cli_encode_and_mvs(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i, f in enumerate(_frames(8)):
        cv2.imwrite(str(imgs / f"{i}.png"), f[:, :, ::-1])
    out = tmp_path / "cam.mp4"
    assert main(["encode", str(imgs), str(out), "--gop", "4", "--me", "umh", "--subme", "8"]) == 0
    assert "I-frames at [0, 4]" in capsys.readouterr().out
    assert check_low_delay(out).kinds == "IPPPIPPP"
    assert (
        main(["mvs", str(out), "--npz", str(tmp_path / "mv.npz"), "--json", str(tmp_path / "mv.json"), "--per-frame"])
        == 0
    )
    text = capsys.readouterr().out
    assert "8 frames" in text and "MVs per P-frame" in text
    assert len(load_motion_npz(tmp_path / "mv.npz")) == 8
    st = json.loads((tmp_path / "mv.json").read_text())
    assert st["i_frames"] == [0, 4] and st["p_frames"] == 6 and st["mvs_per_p_frame_mean"] > 0
    # video → low-delay video, resized
    assert main(["encode", str(out), str(tmp_path / "again.mkv"), "--scale", "0.5"]) == 0
    capsys.readouterr()
    assert probe(tmp_path / "again.mkv")[:2] == (64, 48)
    # errors: one line, exit status 2
    assert main(["mvs", str(tmp_path / "missing.mp4")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("codgs-warp: error: ") and "missing.mp4" in err and len(err.strip().splitlines()) == 1
    bframes = tmp_path / "b.mp4"
    _plain_pyav_encode(_frames(8), bframes)
    assert main(["mvs", str(bframes)]) == 2
    assert "codgs-warp encode" in capsys.readouterr().err


# --- process backend: shared memory -------------------------------------------------------------------------


@pytest.mark.parametrize("prefetch", [True, False])
def test_multiview_process_zero_copy_views(tmp_path, prefetch):
    """copy=False hands out read-only views of the workers' shared slots: each frame equals its single reader's
    while it is the current frame (the worker meanwhile decodes the next one into the other slot)."""
    paths = _cameras(tmp_path)
    singles = [read_motion(p) for p in paths]
    seen = 0
    with MultiViewReader(paths, threads=2, backend="process", copy=False, prefetch=prefetch) as mv:
        for f in mv:
            _assert_same_frame(f, singles, f.index)
            for m in f.motions:
                if m.num_blocks:
                    assert not m.dst.flags.writeable  # a write would go into the worker's slot
            seen += 1
    assert seen == 10


def _assert_same_frame(f, singles, t):
    for c, m in enumerate(f.motions):
        ref = singles[c][t]
        assert m.index == t and m.kind == ref.kind
        np.testing.assert_array_equal(m.src, ref.src)
        np.testing.assert_array_equal(m.dst, ref.dst)
        np.testing.assert_array_equal(m.size, ref.size)
        assert m.src.dtype == np.float32 and m.size.dtype == np.int32 and m.src.shape == (ref.num_blocks, 2)


def test_multiview_process_shared_memory_grows_and_leaves_no_name(tmp_path, monkeypatch):
    """A slot too small for a frame makes the worker create a larger block (named in that batch's header); the
    frames stay identical, images included; no shared-memory name is left once the reader is open."""
    paths = _cameras(tmp_path, n_cams=3, n=6)
    singles = [read_motion(p, with_images=True) for p in paths]
    monkeypatch.setattr(mvmod, "_SLOT_BYTES", 4096)  # far less than one 128x96 RGB frame plus its vectors
    with MultiViewReader(paths, threads=2, backend="process", with_images=True) as mv:
        names = [b.name for b in mv.backend.blocks]
        first = list(mv.backend.slot_bytes)
        frames = list(mv)  # copy=True: kept frames stay valid
        grown = list(mv.backend.slot_bytes)
    assert first == [4096, 4096] and all(g > 4096 for g in grown)
    for t, f in enumerate(frames):
        _assert_same_frame(f, singles, t)
        for c, m in enumerate(f.motions):
            np.testing.assert_array_equal(m.image, singles[c][t].image)
    if os.path.isdir("/dev/shm"):
        left = set(os.listdir("/dev/shm"))
        assert not any(n.lstrip("/") in left for n in names)


def test_multiview_process_protect_copies_queued_views(tmp_path):
    """A frame still queued (some camera lost a frame) when the batch that rewrites its slot is submitted is
    copied out first; a frame of the other slot is left as a view."""
    paths = _cameras(tmp_path, n_cams=2, n=4)
    with MultiViewReader(paths, threads=2, backend="process", copy=False, prefetch=False) as mv:
        assert next(mv).kind == "I"  # batch 0 -> slot 0
        f1 = next(mv)  # batch 1 -> slot 1 (a P-frame: it has vectors)
        m1 = f1.motions[0]
        assert f1.kind == "P" and m1.num_blocks > 0
        q = [[m1]]
        mv.backend.protect(q)  # the next batch (2) writes slot 0: nothing to copy
        assert q[0][0] is m1
        f2 = next(mv)  # batch 2 -> slot 0; the next batch writes slot 1
        m2 = f2.motions[1]
        q = [[m1], [m2]]
        mv.backend.protect(q)
        assert q[0][0] is not m1 and q[1][0] is m2
        np.testing.assert_array_equal(q[0][0].src, m1.src)
        assert not np.may_share_memory(q[0][0].src, m1.src)


def test_skip_loop_filter_keeps_motion_vectors(tmp_path):
    """The decoders skip deblocking unless images are wanted; the vectors are the same bit for bit, the pictures
    are not (the filter's work is skipped, so they differ somewhere)."""
    p = tmp_path / "cam.mp4"
    encode_video(translating_frames(96, 160, 12, (1.25, -0.5), seed=3), p, gop=6, crf=30)
    assert MotionVectorReader(p).skip_loop_filter and not MotionVectorReader(p, with_images=True).skip_loop_filter
    with MotionVectorReader(p, with_images=True, skip_loop_filter=False) as r:
        ref = list(r)
    with MotionVectorReader(p, with_images=True, skip_loop_filter=True) as r:
        fast = list(r)
    assert len(ref) == len(fast) == 12 and sum(m.num_blocks for m in ref) > 0
    for a, b in zip(ref, fast):
        assert a.kind == b.kind
        np.testing.assert_array_equal(a.src, b.src)
        np.testing.assert_array_equal(a.dst, b.dst)
        np.testing.assert_array_equal(a.size, b.size)
    assert any(not np.array_equal(a.image, b.image) for a, b in zip(ref, fast))
    for backend in ("thread", "process"):
        with MultiViewReader([p], backend=backend) as mv:
            assert mv.skip_loop_filter
            got = list(mv)
        for a, f in zip(ref, got):
            np.testing.assert_array_equal(f.motions[0].src, a.src)
