"""The bad-input corpus: seeded, reproducible damage to the files of a dataset.

Every function takes the pristine bytes / dict / path and a seed (or explicit parameters) and returns or writes
the damaged version; nothing here reads the clock or the global random state. The tests in this folder build
each case from one tiny synthetic dataset (``conftest.tiny_dataset``) and run it through the public entry
points. ``python tests/robustness/robustness_corpus.py OUT`` writes the whole corpus into ``OUT`` for a look
by hand (a copy of the dataset per case).
"""

from __future__ import annotations

import json
import os
import shutil
import sys

import numpy as np

# ------------------------------------------------------------------------------------------- bitstreams
FLIP_SEEDS = range(60)
"""Seeds of the byte-flip cases (at least 50, as issue 7 asks)."""
TRUNCATE_SEEDS = range(20)


def flip_bytes(data: bytes, seed: int, *, max_flips: int = 8) -> tuple[bytes, list[int]]:
    """XOR 1..max_flips bytes at seeded random offsets with a non-zero value -> (damaged bytes, offsets)."""
    rng = np.random.default_rng(seed)
    b = bytearray(data)
    k = int(rng.integers(1, max_flips + 1))
    offsets = sorted(int(o) for o in rng.integers(0, len(b), k))
    for o in offsets:
        b[o] ^= int(rng.integers(1, 256))
    return bytes(b), offsets


def truncate_bytes(data: bytes, seed: int) -> tuple[bytes, int]:
    """Cut ``data`` at a seeded random point in [0, len) -> (damaged bytes, new length)."""
    n = int(np.random.default_rng(10_000 + seed).integers(0, len(data)))
    return data[:n], n


def find_lost_frame_seed(data: bytes, frames: int, seeds=range(2000)) -> tuple[int, list[int]] | None:
    """The first flip seed after which ``data`` (one camera's mp4) still opens and decodes but loses frames in the
    middle (the reader skips them with a warning; the last frame survives) -> (seed, skipped indices), or None.

    The outcome of a given seed depends on the encoder's bytes, which change with the x264 build and settings, so
    the tests search for the case instead of pinning a seed."""
    import tempfile
    import warnings

    from codgs_warp.codec import CodecError, MotionVectorReader

    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "probe.mp4")
        for seed in seeds:
            with open(p, "wb") as f:
                f.write(flip_bytes(data, seed)[0])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    with MotionVectorReader(p) as r:
                        got = [fm.index for fm in r]
                        skipped = list(r.skipped)
                except CodecError:
                    continue
            if (
                skipped
                and got
                and got[0] == 0
                and got[-1] == frames - 1
                and 0 < min(skipped)
                and len(got) + len(skipped) == frames
            ):
                return seed, skipped
    return None


def camera_for_seed(cameras: list[str], seed: int) -> str:
    """The camera whose stream a seed damages (cycles through them)."""
    return cameras[seed % len(cameras)]


def decode_images(path) -> list[np.ndarray]:
    """The frames of a video as uint8 [H,W,3] (to re-encode them with other settings)."""
    from codgs_warp.codec import MotionVectorReader

    with MotionVectorReader(path, with_images=True) as r:
        return [f.image for f in r]


def encode_with_bframes(frames, path, *, fps: int = 30, bframes: int = 2) -> None:
    """Encode with libx264 B-frames (what a stock encoder does; not low delay)."""
    import av

    H, W = frames[0].shape[:2]
    with av.open(os.fspath(path), "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.options = {"x264-params": f"bframes={bframes}:b-adapt=0:keyint=60:scenecut=0", "preset": "veryfast"}
        for img in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def encode_resized(frames, path, *, width: int, height: int, fps: int = 30) -> None:
    """Low-delay re-encode at another resolution (nearest-neighbour resize)."""
    from codgs_warp.codec import encode_video

    H, W = frames[0].shape[:2]
    iy = (np.arange(height) * H // height).astype(int)
    ix = (np.arange(width) * W // width).astype(int)
    encode_video([f[iy][:, ix] for f in frames], path, fps=fps, gop=8)


def encode_resolution_change(first, second, path, *, fps: int = 30, gop: int = 8) -> None:
    """One mp4 whose first ``len(first)`` frames are of one size and the rest (``second``) of another: two
    low-delay Annex B encodes concatenated, then remuxed into mp4 (its header describes the first part)."""
    import tempfile
    from fractions import Fraction

    import av

    from codgs_warp.codec import encode_video

    with tempfile.TemporaryDirectory() as d:
        a, b = os.path.join(d, "a.h264"), os.path.join(d, "b.h264")
        encode_video(first, a, fps=fps, gop=gop)
        encode_video(second, b, fps=fps, gop=gop)
        raw = os.path.join(d, "ab.h264")
        with open(raw, "wb") as f:
            f.write(open(a, "rb").read() + open(b, "rb").read())
        with av.open(raw) as src, av.open(os.fspath(path), "w", format="mp4") as dst:
            s = src.streams.video[0]
            o = (
                dst.add_stream_from_template(s)
                if hasattr(dst, "add_stream_from_template")
                else dst.add_stream(template=s)
            )
            for i, pkt in enumerate(p for p in src.demux(s) if p.size > 0):
                pkt.pts = pkt.dts = i
                pkt.time_base = Fraction(1, fps)
                pkt.stream = o
                dst.mux(pkt)


def encode_variable_rate(frames, path, pts_ms) -> None:
    """A low-delay mp4 whose frames carry the timestamps ``pts_ms`` (milliseconds): a variable frame rate."""
    from fractions import Fraction

    import av

    from codgs_warp.codec.encode import low_delay_params

    H, W = frames[0].shape[:2]
    with av.open(os.fspath(path), "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = Fraction(1, 1000)
        s.time_base = Fraction(1, 1000)
        s.options = {"preset": "veryfast", "crf": "20", "x264-params": low_delay_params(None)}
        for img, t in zip(frames, pts_ms):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            vf.pts, vf.time_base = int(t), Fraction(1, 1000)
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


# ------------------------------------------------------------------------------------------- units and offsets
def transform_dataset(root, scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> None:
    """Move a synthetic dataset in place to world coordinates ``x' = scale x + offset`` (metres): the camera poses
    (w2c of both meta files), the keyframe PLYs (means; log-scales + log(scale)) and the ground truth. Intrinsics
    and images stay: every view is the same picture, so every metric should be too."""
    import glob

    from codgs_warp.gaussians import Gaussians

    off = np.asarray(offset, np.float64)
    for name in ("train_meta.json", "test_meta.json"):
        p = os.path.join(root, name)
        md = _load(p)
        w2c = np.asarray(md["w2c"], np.float64)
        R = w2c[..., :3, :3]
        w2c[..., :3, 3] = scale * w2c[..., :3, 3] - np.einsum("...ij,j->...i", R, off)
        _dump(p, {**md, "w2c": w2c.tolist()})
    for p in sorted(glob.glob(os.path.join(root, "keyframes", "*.ply"))):
        g = Gaussians.load_ply(p, device="cpu")
        g.means.assign((g.means_numpy().astype(np.float64) * scale + off).astype(np.float32))
        g.log_scales.assign(g.log_scales.numpy() + np.float32(np.log(scale)))
        g.save_ply(p)
    for p in sorted(glob.glob(os.path.join(root, "gt", "[0-9]*.npz"))):
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["means"] = (arrays["means"].astype(np.float64) * scale + off).astype(np.float32)
        np.savez(p, **arrays)


def keep_train_cameras(root, indices) -> list[str]:
    """Reduce the synthetic dataset at ``root`` in place to the train cameras at ``indices`` (meta file and
    dataset.json; the other streams stay on disk, unused). Returns the kept camera names."""
    p = os.path.join(root, "train_meta.json")
    md = _load(p)
    idx = [int(i) for i in indices]
    _dump(p, {**md, **{key: [[row[i] for i in idx] for row in md[key]] for key in ("k", "w2c", "fn", "cam_id")}})
    dj = os.path.join(root, "dataset.json")
    info = _load(dj)
    names = [str(info["train_cameras"][i]) for i in idx]
    _dump(dj, {**info, "train_cameras": names})
    return names


def duplicate_train_camera(root, src: int, dst: int) -> None:
    """Make train camera ``dst`` a copy of camera ``src`` (same K, pose and stream): two cameras, one view."""
    p = os.path.join(root, "train_meta.json")
    md = _load(p)
    for key in ("k", "w2c"):
        for row in md[key]:
            row[dst] = row[src]
    _dump(p, md)
    names = [str(n) for n in _load(os.path.join(root, "dataset.json"))["train_cameras"]]
    shutil.copyfile(
        os.path.join(root, "videos", f"{names[src]}.mp4"), os.path.join(root, "videos", f"{names[dst]}.mp4")
    )


def edit_keyframes(root, fn) -> None:
    """Apply ``fn(Gaussians) -> None`` (in place) to every keyframe PLY of the dataset at ``root``."""
    import glob

    from codgs_warp.gaussians import Gaussians

    for p in sorted(glob.glob(os.path.join(root, "keyframes", "*.ply"))):
        g = Gaussians.load_ply(p, device="cpu")
        fn(g)
        g.save_ply(p)


# ------------------------------------------------------------------------------------------- PLYs
def read_ply_columns(path) -> dict[str, np.ndarray]:
    from codgs_warp.ply import read_ply_vertices

    return read_ply_vertices(os.fspath(path))


def write_ply_columns(path, cols: dict[str, np.ndarray]) -> None:
    from codgs_warp.ply import write_ply_vertices

    write_ply_vertices(os.fspath(path), cols)


def _set(cols, name, index, value):
    cols = {k: v.copy() for k, v in cols.items()}
    cols[name][index] = value
    return cols


PLY_CASES = {
    # name: (function cols -> cols, expected: "error" | "loads", a word the error must contain)
    "nan_mean": (lambda c: _set(c, "x", 7, np.nan), "error", "'x'"),
    "inf_mean": (lambda c: _set(c, "y", 3, np.inf), "error", "'y'"),
    "nan_opacity": (lambda c: _set(c, "opacity", 0, np.nan), "error", "'opacity'"),
    "nan_sh": (lambda c: _set(c, "f_dc_1", 11, np.nan), "error", "'f_dc_1'"),
    "inf_rot": (lambda c: _set(c, "rot_2", 5, -np.inf), "error", "'rot_2'"),
    "zero_scale": (lambda c: _set(c, "scale_0", 4, -np.inf), "error", "'scale_0'"),  # log(0)
    "inf_scale": (lambda c: _set(c, "scale_1", 4, np.inf), "error", "'scale_1'"),
    "tiny_scale": (lambda c: _set(c, "scale_2", 9, -100.0), "loads", None),  # exp(-100): a flat, vanishing splat
    "huge_scale": (lambda c: _set(c, "scale_0", 9, 60.0), "loads", None),  # exp(60) m: overflows float32 squares
    "zero_quat": (
        lambda c: {
            **c,
            **{
                f"rot_{i}": np.where(np.arange(len(c["x"])) == 2, 0.0, c[f"rot_{i}"]).astype(np.float32)
                for i in range(4)
            },
        },
        "error",
        "quaternion 2",
    ),
    "missing_opacity": (lambda c: {k: v for k, v in c.items() if k != "opacity"}, "error", "'opacity'"),
    "missing_rot_3": (lambda c: {k: v for k, v in c.items() if k != "rot_3"}, "error", "'rot_3'"),
    "extra_property": (lambda c: {**c, "foo": np.arange(len(c["x"]), dtype=np.float32)}, "loads", None),
    "bad_f_rest_count": (lambda c: {**c, "f_rest_0": c["x"] * 0, "f_rest_1": c["x"] * 0}, "error", "f_rest"),
    "zero_vertices": (lambda c: {k: v[:0] for k, v in c.items()}, "error", "zero vertices"),
}


def truncated_ply(src, dst, *, keep_fraction: float = 0.5) -> None:
    """A PLY cut inside its vertex data."""
    data = open(src, "rb").read()
    open(dst, "wb").write(data[: int(len(data) * keep_fraction)])


# ------------------------------------------------------------------------------------------- metadata
def _load(path):
    with open(path) as f:
        return json.load(f)


def _dump(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f)


def meta_missing_key(md: dict, key: str) -> dict:
    return {k: v for k, v in md.items() if k != key}


def meta_w2c_3x4(md: dict) -> dict:
    return {**md, "w2c": [[m[:3] for m in frame] for frame in md["w2c"]]}


def meta_singular_k(md: dict, camera: int = 1) -> dict:
    k = json.loads(json.dumps(md["k"]))
    for frame in k:
        frame[camera] = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    return {**md, "k": k}


def meta_drop_camera(md: dict, camera: int = -1) -> dict:
    """Remove one camera from every per-frame list (k, w2c, fn, cam_id): a rig of C-1 cameras."""
    out = dict(md)
    for key in ("k", "w2c", "fn", "cam_id"):
        out[key] = [row[:camera] + row[camera + 1 :] if camera != -1 else row[:-1] for row in md[key]]
    return out


def meta_ragged_k(md: dict) -> dict:
    """Frame 1 lists one camera fewer in 'k' than frame 0 (per-key camera counts that disagree)."""
    k = json.loads(json.dumps(md["k"]))
    k[1] = k[1][:-1]
    return {**md, "k": k}


def _per_camera(md: dict, key: str, camera: int, fn) -> dict:
    """Apply ``fn`` to camera ``camera``'s matrix of ``key`` in every frame."""
    a = json.loads(json.dumps(md[key]))
    for frame in a:
        frame[camera] = fn(frame[camera])
    return {**md, key: a}


META_CASES = {
    # name: (file, function dict -> dict, words the error must contain)
    "train_missing_k": ("train_meta.json", lambda m: meta_missing_key(m, "k"), ["train_meta.json", "'k'"]),
    "train_missing_w": ("train_meta.json", lambda m: meta_missing_key(m, "w"), ["train_meta.json", "'w'"]),
    "test_missing_w2c": ("test_meta.json", lambda m: meta_missing_key(m, "w2c"), ["test_meta.json", "'w2c'"]),
    "train_w2c_3x4": ("train_meta.json", meta_w2c_3x4, ["train_meta.json", "'w2c'", "shape"]),
    "train_singular_k": ("train_meta.json", meta_singular_k, ["train_meta.json", "'k'", "invertible"]),
    "train_ragged_k": ("train_meta.json", meta_ragged_k, ["train_meta.json", "'k'"]),
    "train_camera_dropped": ("train_meta.json", meta_drop_camera, ["train"]),
    "train_nan_w2c": (
        "train_meta.json",
        lambda m: _per_camera(
            m, "w2c", 0, lambda M: [[float("nan")] + r[1:] if i == 0 else r for i, r in enumerate(M)]
        ),
        ["train_meta.json", "non-finite"],
    ),
    "train_scaled_w2c": (
        "train_meta.json",
        lambda m: _per_camera(m, "w2c", 2, lambda M: [[2 * v for v in r[:3]] + r[3:] for r in M[:3]] + M[3:]),
        ["train_meta.json", "camera 2", "rotation"],
    ),
    "train_nan_k": (
        "train_meta.json",
        lambda m: _per_camera(m, "k", 1, lambda M: [M[0][:2] + [float("nan")]] + M[1:]),
        ["train_meta.json", "'k'"],
    ),
    "train_w_string": ("train_meta.json", lambda m: {**m, "w": str(m["w"])}, ["train_meta.json", "'w'"]),
    "train_h_differs_from_videos": ("train_meta.json", lambda m: {**m, "h": m["h"] + 4}, ["mp4", "160x96", "160x100"]),
    "dataset_missing_frames": ("dataset.json", lambda m: meta_missing_key(m, "frames"), ["dataset.json", "'frames'"]),
    "dataset_frames_disagree": ("dataset.json", lambda m: {**m, "frames": m["frames"] + 5}, ["frames"]),
    "dataset_fps_zero": ("dataset.json", lambda m: {**m, "fps": 0}, ["dataset.json", "'fps'"]),
}


def damage_meta(root, case: str) -> None:
    """Apply META_CASES[case] to the dataset folder ``root`` in place."""
    name, fn, _ = META_CASES[case]
    p = os.path.join(root, name)
    _dump(p, fn(_load(p)))


# ------------------------------------------------------------------------------------------- motion vectors
class FakeMotion:
    """A FrameMotion-like object (dst, src, size) for MotionUpdater.step."""

    def __init__(self, dst, src, size, index=1, kind="P"):
        self.index, self.kind = index, kind
        self.dst = np.asarray(dst, np.float32).reshape(-1, 2)
        self.src = np.asarray(src, np.float32).reshape(-1, 2)
        self.size = np.asarray(size, np.int32).reshape(-1, 2)


def grid_blocks(width: int, height: int, block: int = 16) -> np.ndarray:
    """float32 [M,2] centres of the macroblock grid that covers a W x H image."""
    xs = np.arange(block / 2, width + block / 2, block, dtype=np.float32)
    ys = np.arange(block / 2, height + block / 2, block, dtype=np.float32)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel()], 1)


def far_outside_motions(cameras: int, width: int, height: int, seed: int, *, reach: float = 1e5) -> list[FakeMotion]:
    """Every block's vector points up to ``reach`` pixels away (both signs), some dst outside the image too."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(cameras):
        dst = grid_blocks(width, height)
        src = dst + rng.uniform(-reach, reach, dst.shape).astype(np.float32)
        dst = dst.copy()
        dst[::7] += np.float32(3 * max(width, height))  # some destinations off the image as well
        out.append(FakeMotion(dst, src, np.full(dst.shape, 16)))
    return out


def no_motions(cameras: int) -> list[FakeMotion]:
    """A P-frame of intra blocks only: no vector in any camera."""
    return [FakeMotion(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2))) for _ in range(cameras)]


def shifted_motions(cameras: int, width: int, height: int, shift=(2.0, 0.0)) -> list[FakeMotion]:
    """A plausible frame: every block moved by ``shift`` pixels."""
    out = []
    for _ in range(cameras):
        dst = grid_blocks(width, height)
        out.append(FakeMotion(dst, dst + np.asarray(shift, np.float32), np.full(dst.shape, 16)))
    return out


def nan_motions(cameras: int, width: int, height: int) -> list[FakeMotion]:
    """Vectors with NaN / Inf coordinates mixed into plausible ones (what a broken MV source could send)."""
    out = shifted_motions(cameras, width, height)
    for m in out:
        m.src[::5] = np.nan
        m.dst[1::9] = np.inf
    return out


# ------------------------------------------------------------------------------------------- a look by hand
def write_corpus(tiny_root, out) -> list[str]:
    """Write every file-level case into ``out/<case>/`` (copies of ``tiny_root``); returns the case names."""
    names = []
    cams = sorted(os.path.splitext(f)[0] for f in os.listdir(os.path.join(tiny_root, "videos")))

    def fresh(name):
        d = os.path.join(out, name)
        if os.path.exists(d):
            shutil.rmtree(d)
        shutil.copytree(tiny_root, d, ignore=shutil.ignore_patterns(".codgs_cache"))
        names.append(name)
        return d

    for seed in FLIP_SEEDS:
        d = fresh(f"flip-{seed:03d}")
        p = os.path.join(d, "videos", camera_for_seed(cams, seed) + ".mp4")
        data = open(p, "rb").read()
        open(p, "wb").write(flip_bytes(data, seed)[0])
    for seed in TRUNCATE_SEEDS:
        d = fresh(f"truncate-{seed:03d}")
        p = os.path.join(d, "videos", camera_for_seed(cams, seed) + ".mp4")
        data = open(p, "rb").read()
        open(p, "wb").write(truncate_bytes(data, seed)[0])
    for case in META_CASES:
        damage_meta(fresh(f"meta-{case}"), case)
    for case, (fn, _, _) in PLY_CASES.items():
        d = fresh(f"ply-{case}")
        p = os.path.join(d, "keyframes", "000000.ply")
        write_ply_columns(p, fn(read_ply_columns(p)))
    return names


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: robustness_corpus.py TINY_DATASET OUT")
    print("\n".join(write_corpus(sys.argv[1], sys.argv[2])))
