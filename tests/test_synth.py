"""Synthetic scenes: presets, motion kinds and their ground truth, textures, and the dataset writer."""

from __future__ import annotations

import functools
import json
import os

import cv2
import numpy as np
import pytest
import warp as wp

from codgs_warp.cli import main
from codgs_warp.codec import MotionVectorReader, check_low_delay
from codgs_warp.gaussians import Gaussians
from codgs_warp.rendering import render
from codgs_warp.synth import MOTION_KINDS, PRESETS, write_dataset
from codgs_warp.synth import make_scene as _make_scene
from codgs_warp.synth.geometry import look_at_viewmat, matrix_from_quat, quat_from_matrix, quat_mul
from codgs_warp.synth.textures import TEXTURE_KINDS, make_texture
from codgs_warp.synth.truth import true_block_motion

_DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
make_scene = functools.lru_cache(maxsize=8)(_make_scene)  # scenes are deterministic: build each once per session


@pytest.fixture(scope="module")
def tiny():
    return make_scene("tiny", seed=0)


def _kabsch(a: np.ndarray, b: np.ndarray):
    """Least-squares rigid (R, t) with b ~ R a + t, and the RMS residual."""
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = cb - R @ ca
    res = np.sqrt(((a @ R.T + t - b) ** 2).sum(1).mean())
    return R, t, res


def _quat_conj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


# ---------------------------------------------------------------------------------------------------------
# presets and rigs


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_builds_to_spec(name):
    p = PRESETS[name]
    s = make_scene(name)
    assert s.rig.count == p.num_cameras
    assert (s.rig.width, s.rig.height) == (p.width, p.height)
    assert s.rig.width % 2 == 0 and s.rig.height % 2 == 0  # H.264 4:2:0
    assert s.test_indices == p.test_cameras
    assert sorted(s.train_indices + s.test_indices) == list(range(p.num_cameras))
    assert abs(s.num_gaussians - p.num_gaussians) < 0.03 * p.num_gaussians
    for kind in MOTION_KINDS:
        assert s.kind_mask(kind).any(), kind
    # every camera looks at the scene: the dynamic content projects into every image
    dyn = ~s.kind_mask("static") & ~s.kind_mask("entering")
    means, _ = s.state(0)
    seen = s.in_frustum(means[dyn])
    assert seen.mean(1).min() > 0.5
    # flat Gaussians: a thin normal axis
    assert np.all(s.scales[:, 2] <= 0.1 * s.scales[:, :2].min(1) + 1e-9)


def test_panoptic_like_matches_the_paper_setup():
    s = make_scene("panoptic-like")
    assert s.test_indices == (0, 10, 15, 30) and s.rig.count == 31 and s.fps == 30
    # Gaussians of 1-3 cm (2 sigma across) on the capture volume's surfaces (the far dome is coarser)
    near = ~s.part_mask("dome") & ~s.part_mask("floor_outer")
    diam = 2 * np.median(s.scales[near, :2], axis=1)
    assert 0.01 <= np.median(diam) <= 0.03
    # a dome: every camera sees the centre, cameras all around it
    c = s.rig.centers
    az = np.sort(np.arctan2(c[:, 1], c[:, 0]))
    assert np.diff(np.concatenate([az, az[:1] + 2 * np.pi])).max() < np.deg2rad(60)


def test_rig_conventions(tiny):
    # OpenCV axes: the look-at target projects to the image centre, +z is forward
    V = look_at_viewmat([0.0, -3.0, 1.0], [0.0, 0.0, 1.0])
    assert np.allclose(V[:3, :3] @ np.array([0.0, 1.0, 0.0]), [0, 0, 1])  # world +y is forward
    assert np.allclose(V[:3, :3] @ np.array([0.0, 0.0, 1.0]), [0, -1, 0])  # world up is image up (-y)
    assert np.allclose(V[:3, :3] @ np.array([1.0, 0.0, 0.0]), [1, 0, 0])  # world +x is image right
    for c in range(tiny.rig.count):
        K, Vc = tiny.rig.Ks[c], tiny.rig.viewmats[c]
        p = Vc[:3, :3] @ np.array([0.0, 0.0, 0.9]) + Vc[:3, 3]
        uv = (K @ (p / p[2]))[:2]
        assert p[2] > 0 and np.allclose(uv, [tiny.rig.width / 2, tiny.rig.height / 2], atol=1e-6)


def test_quaternion_helpers(rng):
    R = np.stack([matrix_from_quat(q / np.linalg.norm(q)) for q in rng.normal(size=(64, 4))])
    assert np.abs(matrix_from_quat(quat_from_matrix(R)) - R).max() < 1e-12
    a, b = quat_from_matrix(R[:32]), quat_from_matrix(R[32:])
    assert np.abs(matrix_from_quat(quat_mul(a, b)) - R[:32] @ R[32:]).max() < 1e-12  # b applied first


# ---------------------------------------------------------------------------------------------------------
# ground truth and motion kinds


def test_state_is_deterministic_and_unit(tiny):
    m0, q0 = tiny.state(0)
    again = _make_scene("tiny", seed=0)
    m1, q1 = again.state(0)
    assert np.array_equal(m0, m1) and np.array_equal(q0, q1)
    assert m0.dtype == np.float32 and m0.shape == (tiny.num_gaussians, 3) and q0.shape == (tiny.num_gaussians, 4)
    for t in (0, 3, 7.5):
        _, q = tiny.state(t)
        assert np.abs(np.linalg.norm(q.astype(np.float64), axis=1) - 1).max() < 1e-6
    other = make_scene("tiny", seed=1)
    assert not np.array_equal(
        other.colors[: min(other.num_gaussians, tiny.num_gaussians)],
        tiny.colors[: min(other.num_gaussians, tiny.num_gaussians)],
    )


def test_gaussians_at_holds_the_state(tiny, device):
    g = tiny.gaussians_at(4, device)
    m, q = tiny.state(4)
    assert g.count == tiny.num_gaussians and str(g.device) == device
    assert np.array_equal(g.means_numpy(), m)
    assert np.abs(g.quats_numpy() - q).max() < 1e-6
    assert np.allclose(g.scales_numpy(), tiny.scales, rtol=1e-5)
    assert np.allclose(g.colors_numpy(), tiny.colors, atol=1e-5)


def test_static_set_does_not_move(tiny):
    st = tiny.kind_mask("static")
    m0, q0 = tiny.state(0)
    for t in (1, 5, 20):
        m, q = tiny.state(t)
        assert np.array_equal(m[st], m0[st]) and np.array_equal(q[st], q0[st])
        assert np.abs(m[~st] - m0[~st]).max() > 1e-3  # and the rest does move


@pytest.mark.parametrize("t", [1, 6])
def test_rigid_parts_move_rigidly_with_composed_quats(tiny, t):
    m0, q0 = (a.astype(np.float64) for a in tiny.state(0))
    m1, q1 = (a.astype(np.float64) for a in tiny.state(t))
    for part in tiny.parts:
        if part.kind not in ("rigid", "articulated", "entering"):
            continue
        sl = slice(part.start, part.stop)
        R, _, res = _kabsch(m0[sl], m1[sl])
        assert res < 2e-5, part.name  # the means move as one rigid body
        # quats compose the same rotation: q(t) = q(R) (x) q(0)
        qr = quat_from_matrix(R)
        pred = quat_mul(qr, q0[sl])
        assert np.abs(np.abs((pred * q1[sl]).sum(1)) - 1).max() < 1e-5, part.name


def test_moving_parts_move_at_capture_speeds(tiny):
    """A few cm per frame at 30 fps (limbs up to ~5 cm, the thrown ball ~8 cm)."""
    for t in range(0, 30, 3):
        a, _ = tiny.state(t)
        b, _ = tiny.state(t + 1)
        d = np.linalg.norm(b - a, axis=1)
        assert d.max() < 0.12
        for kind in ("rigid", "articulated", "deforming"):
            assert np.median(d[tiny.kind_mask(kind)]) < 0.06, kind
    d = np.linalg.norm(tiny.state(12)[0] - tiny.state(11)[0], axis=1)
    assert np.median(d[tiny.kind_mask("articulated")]) > 2e-3


def test_articulated_limbs_turn_about_their_joints(tiny):
    """The elbow, found from the limbs' own rigid motions, is where upper arm and forearm meet."""
    fig = next(p for p in tiny.parts if p.name == "figure.forearm_l")
    upper = next(p for p in tiny.parts if p.name == "figure.upper_arm_l")
    m0 = tiny.state(0)[0].astype(np.float64)
    elbow0 = fig.pose(0)[1]  # the forearm frame's origin is the elbow joint
    for t in (4, 9):
        m = tiny.state(t)[0].astype(np.float64)
        Ru, tu, _ = _kabsch(m0[upper.start : upper.stop], m[upper.start : upper.stop])
        Rf, tf, _ = _kabsch(m0[fig.start : fig.stop], m[fig.start : fig.stop])
        assert np.linalg.norm((Ru @ elbow0 + tu) - (Rf @ elbow0 + tf)) < 1e-4  # both limbs carry the joint
        rel = np.degrees(np.arccos(np.clip((np.trace(Ru.T @ Rf) - 1) / 2, -1, 1)))
        assert rel > 1.0  # and the elbow bends: the limbs turn differently


def test_deforming_flag_is_not_rigid_and_gaussians_follow_its_surface(tiny):
    flag = tiny.part_mask("flag")
    m0 = tiny.state(0)[0].astype(np.float64)[flag]
    for t in (5, 10):
        m, q = (a.astype(np.float64) for a in tiny.state(t))
        _, _, res = _kabsch(m0, m[flag])
        assert res > 5e-3  # a rigid fit leaves centimetres: it deforms
        # each Gaussian's normal axis (local z) is perpendicular to the sheet through its neighbours
        pts, n = m[flag], matrix_from_quat(q[flag])[:, :, 2]
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        np.fill_diagonal(d, np.inf)
        nn = np.argsort(d, axis=1)[:, :4]
        dirs = pts[nn] - pts[:, None]
        dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
        assert np.median(np.abs((dirs * n[:, None]).sum(2))) < 0.1


def test_entering_object_comes_from_outside_every_frustum(tiny):
    ent = tiny.kind_mask("entering")
    e = tiny.preset.enter_frame
    r = float(tiny.scales[ent].max()) * 3
    for t in range(e):
        assert not tiny.in_frustum(tiny.state(t)[0][ent], radius=r).any(), t
    assert tiny.in_frustum(tiny.state(e)[0][ent], radius=r).any()  # its splats reach into an image at enter_frame
    assert tiny.in_frustum(tiny.state(e + 10)[0][ent]).any()  # and later its centres are in view
    assert tiny.num_gaussians == tiny.state(e)[0].shape[0]  # N stays constant


def test_surface_gaussians_lie_flat_on_the_floor(tiny):
    floor = tiny.part_mask("floor")
    n = matrix_from_quat(tiny.state(0)[1][floor])[:, :, 2]
    assert np.abs(np.abs(n[:, 2]) - 1).max() < 1e-5
    assert np.abs(tiny.state(0)[0][floor, 2]).max() < 1e-6


# ---------------------------------------------------------------------------------------------------------
# textures


def _spectral_slope(img: np.ndarray) -> float:
    n = img.shape[0]
    F = np.abs(np.fft.fftshift(np.fft.fft2(img - img.mean()))) ** 2
    y, x = np.indices(F.shape)
    r = np.hypot(x - n / 2, y - n / 2).astype(int)
    pw = np.bincount(r.ravel(), F.ravel()) / np.maximum(np.bincount(r.ravel()), 1)
    f = np.arange(len(pw))
    sel = (f >= 4) & (f <= n // 4)
    return float(np.polyfit(np.log(f[sel]), np.log(pw[sel]), 1)[0])


@pytest.mark.parametrize("kind", TEXTURE_KINDS)
def test_textures_have_natural_image_statistics(kind):
    """Power falling with frequency as in natural images (slope about -2; white noise is 0), real contrast."""
    n, h = 128, 0.004
    u, v = np.meshgrid(np.arange(n) * h, np.arange(n) * h)
    P = np.stack([u.ravel(), v.ravel(), np.full(n * n, 0.37)], 1)
    tex = make_texture(kind, np.random.default_rng(3), scale=0.15)
    col = tex(P, min_wavelength=2 * h)
    assert col.shape == (n * n, 3) and col.min() >= 0.0 and col.max() <= 1.0
    g = col.mean(1).reshape(n, n)
    assert g.std() > 0.03  # not a flat colour
    assert -4.6 < _spectral_slope(g) < -1.2  # detail at many scales, not white noise
    assert _spectral_slope(np.random.default_rng(0).random((n, n))) > -0.3  # (the measure tells white noise apart)


# ---------------------------------------------------------------------------------------------------------
# the dataset writer


@pytest.fixture(scope="module", params=_DEVICES)
def written(request, tmp_path_factory):
    """(folder, device) of a tiny dataset of 5 frames, I-frames every 3, rendered on each device."""
    out = tmp_path_factory.mktemp("synth") / "tiny"
    write_dataset(out, preset="tiny", frames=5, gop=3, device=request.param, progress=False)
    return str(out), request.param


def test_write_dataset_layout(written, tiny):
    written, dev = written
    info = json.load(open(os.path.join(written, "dataset.json")))
    assert info["layout"] == "synthetic" and info["preset"] == "tiny" and info["frames"] == 5 and info["gop"] == 3
    assert info["i_frames"] == [0, 3] and info["fps"] == 30 and info["device"] == dev
    md = json.load(open(os.path.join(written, "train_meta.json")))
    assert set(md) >= {"w", "h", "k", "w2c", "fn", "cam_id"}
    assert len(md["k"]) == 5 and len(md["k"][0]) == len(tiny.train_indices)
    assert np.asarray(md["w2c"]).shape == (5, len(tiny.train_indices), 4, 4)
    assert md["cam_id"][0] == [int(tiny.rig.names[i]) for i in tiny.train_indices]
    assert md["fn"][2][0] == f"{tiny.rig.names[tiny.train_indices[0]]}/000002.jpg"
    for n in tiny.rig.names:
        assert os.path.isfile(os.path.join(written, "videos", f"{n}.mp4"))
    assert sorted(os.listdir(os.path.join(written, "keyframes"))) == ["000000.ply", "000003.ply"]
    for t in range(5):
        z = np.load(os.path.join(written, "gt", f"{t:06d}.npz"))
        m, q = tiny.state(t)
        assert np.array_equal(z["means"], m) and np.array_equal(z["quats"], q)
        assert z["visible"].dtype == bool and 0.2 < z["visible"].mean() < 1.0
        for c in tiny.test_indices:
            assert os.path.isfile(os.path.join(written, "gt_images", tiny.rig.names[c], f"{t:06d}.png"))
    labels = np.load(os.path.join(written, "gt", "labels.npz"))
    assert np.array_equal(labels["kind"] == MOTION_KINDS.index("static"), tiny.kind_mask("static"))


def test_written_streams_are_low_delay_with_i_frames_at_the_gop(written, tiny):
    written, _ = written
    for n in tiny.rig.names[:2]:
        chk = check_low_delay(os.path.join(written, "videos", f"{n}.mp4"))
        assert chk.problem() is None and chk.kinds == "IPPIP"


def test_keyframes_are_the_ground_truth(written, tiny):
    written, _ = written
    for t in (0, 3):
        g = Gaussians.load_ply(os.path.join(written, "keyframes", f"{t:06d}.ply"), device="cpu")
        m, q = tiny.state(t)
        assert np.array_equal(g.means_numpy(), m) and np.abs(g.quats_numpy() - q).max() < 1e-6


@pytest.mark.parametrize("t", [0, 1, 4])
def test_ground_truth_at_t_renders_to_the_encoded_frame_t(written, tiny, t):
    """Decode frame t of a camera's stream and compare with a fresh render of the ground truth of frame t."""
    written, dev = written
    cams = [tiny.test_indices[0], tiny.train_indices[2]]
    for c in cams:
        with MotionVectorReader(os.path.join(written, "videos", f"{tiny.rig.names[c]}.mp4"), with_images=True) as r:
            frames = {fm.index: fm for fm in r}
        fm = frames[t]
        assert fm.kind == ("I" if t in (0, 3) else "P")
        ref = np.clip(render(tiny.gaussians_at(t, dev), tiny.rig.subset([c]), mode="rgb").rgb[0], 0, 1)
        mse = np.mean((fm.image.astype(np.float64) / 255 - ref) ** 2)
        assert 10 * np.log10(1 / mse) >= 30.0
        # and not some other frame's state: the frame next to it renders worse where things move
        other = np.clip(render(tiny.gaussians_at(t + 6, dev), tiny.rig.subset([c]), mode="rgb").rgb[0], 0, 1)
        assert np.mean((fm.image.astype(np.float64) / 255 - other) ** 2) > 1.5 * mse


def test_synth_cli(tmp_path):
    out = str(tmp_path / "cli")
    assert main(["synth", out, "--preset", "tiny", "--frames", "2", "--quiet", "--device", "cpu"]) == 0
    info = json.load(open(os.path.join(out, "dataset.json")))
    assert info["frames"] == 2 and info["gop"] is None and info["i_frames"] == [0]
    assert main(["synth", out, "--preset", "tiny", "--frames", "2", "--quiet", "--device", "cpu"]) == 2  # exists
    assert (
        main(
            [
                "synth",
                out,
                "--preset",
                "tiny",
                "--frames",
                "1",
                "--gop",
                "1",
                "--quiet",
                "--device",
                "cpu",
                "--overwrite",
            ]
        )
        == 0
    )
    assert sorted(os.listdir(os.path.join(out, "gt"))) == ["000000.npz", "labels.npz"]  # nothing stale survives
    assert json.load(open(os.path.join(out, "dataset.json")))["frames"] == 1
    assert main(["synth", str(tmp_path / "x"), "--preset", "tiny", "--frames", "0"]) == 2


def test_write_dataset_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        write_dataset(tmp_path, preset="tiny", frames=1, device="cpu", progress=False)
    with pytest.raises(ValueError, match="unknown synthetic preset"):
        make_scene("huge")


def test_codec_motion_vectors_follow_the_true_image_motion(written, tiny):
    """The codec's motion search on the synthetic textures finds the true image motion of the moving content
    (the textures behave as real video does), and zero on the static set."""
    written, dev = written
    moving, static, mags = [], [], []
    for c in tiny.train_indices:
        with MotionVectorReader(os.path.join(written, "videos", f"{tiny.rig.names[c]}.mp4")) as r:
            for fm in r:
                if fm.kind != "P":
                    continue
                out = render(tiny.gaussians_at(fm.index, dev), tiny.rig.subset([c]), mode="rgb+depth")
                true, n = true_block_motion(tiny, fm.index, c, fm.dst, fm.size, depth=out.depth[0], alpha=out.alpha[0])
                ok = np.isfinite(true[:, 0])
                err = np.linalg.norm((fm.src - fm.dst)[ok] - true[ok], axis=1)
                mag = np.linalg.norm(true[ok], axis=1)
                moving.append(err[mag > 0.5])
                mags.append(mag[mag > 0.5])
                static.append(err[mag < 1e-6])
    moving, static = np.concatenate(moving), np.concatenate(static)
    assert moving.size > 20 and static.size > 200
    assert np.median(np.concatenate(mags)) > 0.5
    assert np.median(moving) < 0.6  # quarter-pel MVs within about half a pixel of the truth
    assert np.median(static) < 0.05 and np.mean(static < 0.3) > 0.85


def test_sensor_noise_is_on_the_captured_frames_only(tmp_path):
    """noise > 0 perturbs the captured frames (ims/, videos) but not the ground-truth images."""
    diffs = {}
    for noise in (0.0, 4.0):
        out = write_dataset(
            tmp_path / f"n{noise:g}", preset="tiny", frames=1, device="cpu", images=True, noise=noise, progress=False
        )
        cap = cv2_read(os.path.join(out, "ims", "0", "000000.jpg"))
        ref = cv2_read(os.path.join(out, "gt_images", "0", "000000.png"))
        diffs[noise] = np.std(cap.astype(float) - ref.astype(float))
        assert json.load(open(os.path.join(out, "dataset.json")))["noise"] == noise
    assert diffs[4.0] ** 2 - diffs[0.0] ** 2 > 8.0  # the noise adds its variance (16 levels^2, less what JPEG smooths)
    with pytest.raises(ValueError, match="noise"):
        write_dataset(tmp_path / "bad", preset="tiny", frames=1, device="cpu", noise=-1.0, progress=False)
    # a wrong type is a TypeError, a wrong value a ValueError
    with pytest.raises(TypeError, match="'frames' must be a positive integer"):
        write_dataset(tmp_path / "bad", preset="tiny", frames=1.5, device="cpu", progress=False)
    with pytest.raises(TypeError, match="'gop' must be a positive integer or None"):
        write_dataset(tmp_path / "bad", preset="tiny", frames=2, gop="3", device="cpu", progress=False)
    with pytest.raises(ValueError, match="'frames' must be a positive integer"):
        write_dataset(tmp_path / "bad", preset="tiny", frames=0, device="cpu", progress=False)


def cv2_read(path):
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    assert img is not None, path
    return img
