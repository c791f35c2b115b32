"""The photometric refinement (kernels/photo.py, codgs_warp/photo.py) against its NumPy twin, and its guarantees:
recovery of a known motion, no motion where the pictures do not change (also over a 1000-frame GOP), exposure, and
the isolation of the held-out cameras."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp
from reference_photo import (
    blur_luminance_reference,
    blur_tent_reference,
    build_samples_reference,
    enter_reference,
    exposure_reference,
    gather_reference,
    luminance_gradient_reference,
    mark_moved_reference,
    refine_reference,
    screen_reference,
    still_costs_reference,
)

from codgs_warp.cameras import CameraRig
from codgs_warp.config import UpdateConfig
from codgs_warp.gaussians import Gaussians
from codgs_warp.photo import PhotometricRefiner, photo_voxel_ids
from codgs_warp.rendering import Rasterizer

W, H = 96, 72
SPACING = 0.025
HALF = 0.5


def _look_down(eye, up):
    eye = np.asarray(eye, np.float64)
    f = np.array([0.0, 0.0, -1.0])
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])  # rows: camera x, y, z (OpenCV: y down, z forward)
    V = np.eye(4)
    V[:3, :3] = R
    V[:3, 3] = -R @ eye
    return V


def plane_rig(n=3, height=2.0, radius=0.3, f=100.0):
    V = [
        _look_down(
            (radius * math.cos(a), radius * math.sin(a), height), np.array([math.cos(a + 1), math.sin(a + 1), 0.0])
        )
        for a in np.linspace(0, 2 * np.pi, n, endpoint=False)
    ]
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return CameraRig.from_arrays(Ks=np.repeat(K[None], n, 0), viewmats=np.stack(V), width=W, height=H)


def _square(half, z, phase):
    g = np.arange(-half, half + 1e-9, SPACING)
    x, y = np.meshgrid(g, g)
    x, y = x.ravel(), y.ravel()
    means = np.stack([x, y, np.full(x.size, z)], 1)
    col = np.stack(
        [
            0.5 + 0.4 * np.sin(2 * np.pi * x / 0.23 + phase),
            0.5 + 0.4 * np.sin(2 * np.pi * y / 0.19 + 2 * phase),
            0.5 + 0.3 * np.sin(2 * np.pi * (x + y) / 0.31),
        ],
        1,
    )
    return means, col


def plane_gaussians(device):
    """A static textured floor (1 m square at z = 0) under a textured 0.4 m square at z = BOX_Z (the part that moves:
    the last BOX Gaussians), opaque Gaussians of sinusoidal colours (~0.2 m wavelengths)."""
    fm, fc = _square(HALF, 0.0, 0.4)
    bm, bc = _square(0.2, BOX_Z, 2.1)
    means, col = np.concatenate([fm, bm]), np.concatenate([fc, bc])
    n = means.shape[0]
    return Gaussians.from_arrays(
        means=means,
        quats=np.tile([1.0, 0, 0, 0], (n, 1)),
        scales=np.full((n, 3), 0.6 * SPACING) * [1, 1, 0.2],
        opacities=np.full(n, 0.95),
        colors=col,
        device=device,
    )


BOX_Z = 0.12
BOX = _square(0.2, BOX_Z, 0.0)[0].shape[0]


def moved(g: Gaussians, t=(0.0, 0.0, 0.0)) -> Gaussians:
    """``g`` with its box (the last BOX Gaussians) translated by ``t`` metres."""
    out = g.copy()
    m = g.means_numpy().copy()
    m[-BOX:] += np.asarray(t, np.float32)
    out.means.assign(wp.array(m, dtype=wp.vec3, device=g.device))
    return out


def pictures(rast, g, rig):
    buf = rast.render(g, rig, mode="rgb")
    rgb = buf.rgb.numpy().reshape(len(rig), H, W, 3)
    return [np.clip(np.round(rgb[c] * 255.0), 0, 255).astype(np.uint8) for c in range(len(rig))]


def refiner_for(device, cfg, rig, g, images, rast):
    buf = rast.render(g, rig, mode="depth+id")
    means = g.means_numpy().astype(np.float64)
    ref = np.median(means, axis=0)
    ph = PhotometricRefiner(cfg, rig, wp.get_device(device))
    scale = cfg.photo_scale_metres(1.0)
    ph.set_keyframe(
        g,
        images,
        wp.clone(buf.depth),
        wp.clone(buf.alpha),
        wp.clone(buf.gaussian_id),
        reference=ref,
        scale_m=scale,
        alpha_threshold=cfg.lift.alpha_threshold,
        near=0.05,
    )
    return ph, buf


CFG = UpdateConfig.preset(
    "medium-photo", photo_scale_m=0.2, photo_occlusion=False, photo_exposure=False
)  # the twin has no exposure


def plane_setup(device, cfg=None):
    """(rig, rasterizer, keyframe Gaussians, keyframe pictures, refiner at that keyframe) of the plane scene."""
    cfg = CFG if cfg is None else cfg
    rig = plane_rig()
    rast = Rasterizer(device)
    g = plane_gaussians(device)
    imgs = pictures(rast, g, rig)
    ph, _ = refiner_for(device, cfg, rig, g, imgs, rast)
    return rig, rast, g, imgs, ph


def test_blur_and_gradient_match_their_twins(device, rng):
    from codgs_warp.kernels import photo as k

    img = rng.integers(0, 256, size=(2, 7, 9, 3), dtype=np.uint8)
    a = wp.array(img, dtype=wp.uint8, device=device)
    lum = wp.zeros((2, 7, 9), dtype=wp.float32, device=device)
    grad = wp.zeros((2, 7, 9), dtype=wp.vec2, device=device)
    wp.launch(k.blur_luminance, dim=lum.shape, inputs=[a], outputs=[lum], device=device)
    wp.launch(k.luminance_gradient, dim=lum.shape, inputs=[lum], outputs=[grad], device=device)
    ref = blur_luminance_reference(img)
    np.testing.assert_allclose(lum.numpy(), ref, atol=1e-6)  # float32 sums of nine taps
    np.testing.assert_allclose(
        grad.numpy().reshape(2, 7, 9, 2), luminance_gradient_reference(lum.numpy().astype(np.float64)), atol=1e-6
    )


def test_tent_blur_and_level_references_match_their_twins(device, rng):
    # the coarse levels' blur (one separable pass per axis) and their reference luminance at every sample slot
    from codgs_warp.kernels import photo as k

    src = rng.random((2, 9, 11)).astype(np.float32)
    a = wp.array(src, dtype=wp.float32, device=device)
    for radius, axis in ((1, 0), (3, 1), (4, 0)):
        out = wp.zeros_like(a)
        wp.launch(k.blur_tent, dim=a.shape, inputs=[a, radius, axis], outputs=[out], device=device)
        np.testing.assert_allclose(out.numpy(), blur_tent_reference(src.astype(np.float64), radius, axis), atol=1e-6)
    stride = 2
    Hs, Ws = 5, 6
    gid = np.where(rng.random(2 * Hs * Ws) < 0.6, rng.integers(0, 50, 2 * Hs * Ws), -1).astype(np.int32)
    ref = wp.zeros(gid.size, dtype=wp.float32, device=device)
    wp.launch(
        k.sample_reference_luminance,
        dim=(2, Hs, Ws),
        inputs=[a, stride, wp.array(gid, dtype=wp.int32, device=device)],
        outputs=[ref],
        device=device,
    )
    expect = np.array(
        [src[p // (Hs * Ws), (p // Ws) % Hs * stride, p % Ws * stride] if gid[p] >= 0 else 0.0 for p in range(gid.size)]
    )
    np.testing.assert_array_equal(ref.numpy(), expect.astype(np.float32))


def test_exposure_matches_its_twin(device):
    # per camera, the gain and bias fitted over the static-owned samples: the Warp sums and solve against the NumPy
    # least squares on the same samples (a 12 % brighter frame of the unmoved scene), tolerance 1e-6
    rig, rast, g, imgs, ph = plane_setup(device, CFG.with_(photo_exposure=True))
    bright = [np.clip(im.astype(np.float64) * 1.12, 0, 255).round().astype(np.uint8) for im in imgs]
    ph.refine(g.copy(), bright)
    lum = blur_luminance_reference(np.stack(bright))
    gid, cam, pts, ref = (
        ph.samples.gid.numpy(),
        ph.samples.cam.numpy(),
        ph.samples.point.numpy(),
        ph.samples.ref.numpy().astype(np.float64),
    )
    from reference_photo import _bilinear, _inside, _project

    xs, ys, cs = [], [], []
    for p in np.where(gid >= 0)[0]:
        c = cam[p]
        u, z, _ = _project(rig.Ks[c], rig.viewmats[c], pts[p])
        if u is not None and z > 0.05 and _inside(u, W, H):
            xs.append(ref[p]), ys.append(_bilinear(lum.astype(np.float32).astype(np.float64), c, u)), cs.append(c)
    expect = exposure_reference(np.array(xs), np.array(ys), np.array(cs), len(rig), 64)
    np.testing.assert_allclose(ph.exposure, expect, atol=1e-6)


def test_samples_match_their_twin(device):
    rig = plane_rig()
    rast = Rasterizer(device)
    g = plane_gaussians(device)
    imgs = pictures(rast, g, rig)
    ph, buf = refiner_for(device, CFG, rig, g, imgs, rast)
    lum = blur_luminance_reference(np.stack(imgs))
    vid = ph.gauss_voxel
    c2w = np.stack([np.linalg.inv(v) for v in rig.viewmats])
    pts, ref, gid, v = build_samples_reference(
        lum,
        buf.depth.numpy(),
        buf.alpha.numpy(),
        buf.gaussian_id.numpy(),
        CFG.photo.stride,
        CFG.lift.alpha_threshold,
        rig.Ks,
        c2w,
        vid,
        CFG.photo.edge_tol,
    )
    got_gid = ph.samples.gid.numpy()
    np.testing.assert_array_equal(got_gid, gid)
    ok = gid >= 0
    assert ok.sum() > 1000  # the floor fills most of every view
    assert (gid < 0).sum() > (got_gid < -1).sum()  # some pixels are silhouettes (the box's border)
    np.testing.assert_array_equal(ph.samples.vid.numpy(), v)
    np.testing.assert_allclose(ph.samples.point.numpy()[ok], pts[ok], atol=1e-9)  # float64 back-projection
    np.testing.assert_allclose(ph.samples.ref.numpy()[ok], ref[ok], atol=1e-6)


def test_voxel_ids_are_a_sparse_list_of_occupied_cells():
    m = np.array([[0.1, 0.1, 0.1], [0.12, 0.1, 0.1], [5.0, 0.0, 0.0], [np.nan, 0, 0]])
    vid, V = photo_voxel_ids(m, np.zeros(3), 0.5)
    assert V == 2 and list(vid) == [0, 0, 1, -1]


def _twin(ph, rig, cfg, frame_imgs, key, quats, means, *, iterations, attribute_keyframe=False):
    """``refine_reference`` (the float64 twin) of refiner ``ph``'s stage on ``frame_imgs`` from pose ``means`` (keyframe
    ``key``, quaternions ``quats`` for both): (means, quats, sigma, choice)."""
    samples = tuple(
        ph.samples.ref.numpy().astype(np.float64) if k == "ref" else getattr(ph.samples, k).numpy()
        for k in ("point", "ref", "gid", "vid", "cam")
    )
    lum = blur_luminance_reference(np.stack(frame_imgs))
    grad = luminance_gradient_reference(lum.astype(np.float32).astype(np.float64))
    return refine_reference(
        samples,
        ph.gauss_voxel,
        ph.num_voxels,
        key,
        quats,
        means,
        quats,
        rig.Ks,
        rig.viewmats,
        W,
        H,
        0.05,
        lum.astype(np.float32).astype(np.float64),
        grad.astype(np.float32).astype(np.float64),
        anchor=np.median(key, axis=0),
        iterations=iterations,
        huber_k=cfg.photo.huber,
        prior=cfg.photo.prior,
        ray_prior=cfg.photo.ray_prior,
        margin=cfg.photo.margin,
        f_ratio=cfg.photo.f,
        min_samples=cfg.photo.min_samples,
        max_shift=0.5 * cfg.photo_scale_metres(1.0),
        attribute=cfg.photo.attribution,
        samples_per_obs=cfg.photo.correlation_px / cfg.photo.stride**2,
        attribute_keyframe=attribute_keyframe,
    )


def test_refinement_matches_its_twin(device):
    # one full stage (noise, 3 iterations, guard, move) with the box moved by 1.5 cm: the Warp result against the
    # float64
    # twin; tolerance 2e-5 m on the means (float32 images and means, float64 accumulation)
    rig, rast, g, key_imgs, ph = plane_setup(device)
    frame_imgs = pictures(rast, moved(g, (0.015, -0.01, 0.0)), rig)
    state = g.copy()
    means0 = g.means_numpy().astype(np.float64)
    quats0 = g.quats_numpy().astype(np.float64)
    exp_means, exp_quats, exp_sigma, exp_choice = _twin(
        ph, rig, CFG, frame_imgs, means0, quats0, means0, iterations=CFG.photo.iterations
    )
    stats = ph.refine(state, frame_imgs)
    assert stats.sigma == pytest.approx(exp_sigma, rel=1e-9)
    np.testing.assert_array_equal(ph.voxel_choice(), exp_choice)
    np.testing.assert_allclose(state.means_numpy(), exp_means, atol=2e-5)
    np.testing.assert_allclose(np.abs((state.quats_numpy() * exp_quats).sum(1)), 1.0, atol=1e-5)


def test_guard_alone_matches_its_twin(device):
    # photo_iterations = -1 with the per-Gaussian veto of the keyframe pose: the codec fit moved the box correctly
    # (1.5 cm, as frame t's pictures show it) but also dragged the floor Gaussians near it by 2 cm; voxels of 0.3 m
    # hold floor and box together, and where such a voxel goes back to the keyframe, box Gaussians whose own samples
    # prefer the codec fit decline; the Warp stage against the float64 twin, choices exactly, means to 2e-5 m
    cfg = CFG.with_(photo_iterations=-1, photo_keyframe_attribution=True, photo_scale_m=0.3)
    rig, rast, g, _, ph = plane_setup(device, cfg)
    t = (0.015, -0.01, 0.0)
    frame_imgs = pictures(rast, moved(g, t), rig)
    key = g.means_numpy().astype(np.float64)
    codec = key.copy()
    codec[-BOX:] += t
    near_box = (np.abs(key[:, 0]) < 0.35) & (np.abs(key[:, 1]) < 0.35) & (np.arange(len(key)) < len(key) - BOX)
    codec[near_box] += (0.02, 0.0, 0.0)
    state = g.copy()
    state.means.assign(wp.array(codec.astype(np.float32), dtype=wp.vec3, device=g.device))
    exp_means, _, _, exp_choice = _twin(
        ph,
        rig,
        cfg,
        frame_imgs,
        key,
        g.quats_numpy().astype(np.float64),
        codec.astype(np.float32).astype(np.float64),
        iterations=0,
        attribute_keyframe=True,
    )
    stats = ph.refine(state, frame_imgs)
    np.testing.assert_array_equal(ph.voxel_choice(), exp_choice)
    np.testing.assert_allclose(state.means_numpy(), exp_means, atol=2e-5)
    got = state.means_numpy().astype(np.float64)
    back = np.all(np.abs(got - key) < 1e-6, axis=1)
    assert stats.voxels_keyframe > 0 and stats.voxels_refined == 0
    assert back[near_box].mean() > 0.5  # most dragged floor Gaussians went back
    box_in_returning = ph.voxel_choice()[ph.gauss_voxel[-BOX:]] == 0
    assert box_in_returning.sum() > 0  # a voxel of floor and box went back ...
    assert back[-BOX:].sum() < box_in_returning.sum()  # ... and box Gaussians in it declined


def test_refinement_recovers_a_translation(device):
    # from the keyframe pose (a codec fit that missed the box's motion entirely), three iterations recover most of a
    # 1.5 cm slide (about 0.8 px), with the occlusion tests; the refined choice wins, train-view PSNR rises and the
    # static floor does not move
    rig = plane_rig()
    rast = Rasterizer(device)
    g = plane_gaussians(device)
    ph, _ = refiner_for(device, CFG, rig, g, pictures(rast, g, rig), rast)
    truth = np.array([0.015, -0.01, 0.0])
    state = g.copy()
    depth_rast = Rasterizer(device)
    stats = ph.refine(
        state,
        pictures(rast, moved(g, truth), rig),
        render_depth=lambda m: depth_rast.render(m, rig, mode="depth").depth,
    )
    err0 = np.linalg.norm(truth)
    err = np.linalg.norm(state.means_numpy()[-BOX:] - (g.means_numpy()[-BOX:] + truth), axis=1).mean()
    assert err < 0.3 * err0, (err, err0)
    # the floor beside the box sees it move over some of its samples: the guard's occlusion test against the refined
    # model hides those, so the floor stays where it is
    np.testing.assert_array_equal(state.means_numpy()[:-BOX], g.means_numpy()[:-BOX])
    assert stats.voxels_refined > 0 and stats.psnr_chosen > stats.psnr_static + 1.0, stats


def test_unchanged_pictures_move_nothing(device):
    # the guard: frame t's pictures equal the keyframe's, so every Gaussian stays bit for bit where it is
    rig, rast, g, imgs, ph = plane_setup(device)
    state = g.copy()
    stats = ph.refine(state, imgs)
    np.testing.assert_array_equal(state.means_numpy(), g.means_numpy())
    np.testing.assert_array_equal(state.quats_numpy(), g.quats_numpy())
    assert stats.voxels_refined == 0 and stats.voxels_keyframe == 0


def test_thousand_frame_static_gop_does_not_drift():
    # 1000 P-frames of a static scene whose pictures carry +-2 levels of fresh noise each frame (the decoder's noise
    # on static content): the guard keeps the plane within 0.5 mm of its keyframe pose (0.05 % of its 1 m size)
    device = "cpu"
    rig = plane_rig(n=2)
    rast = Rasterizer(device)
    g = plane_gaussians(device)
    imgs = pictures(rast, g, rig)
    ph, _ = refiner_for(device, CFG, rig, g, imgs, rast)
    state = g.copy()
    noise = np.random.default_rng(7)
    worst = 0.0
    for _ in range(1000):
        frame = [np.clip(im.astype(np.int16) + noise.integers(-2, 3, im.shape), 0, 255).astype(np.uint8) for im in imgs]
        ph.refine(state, frame)
        worst = max(worst, float(np.abs(state.means_numpy() - g.means_numpy()).max()))
    assert np.isfinite(state.means_numpy()).all()
    assert worst <= 5e-4, worst


def test_exposure_change_is_not_read_as_motion(device):
    # a 12 % brighter picture of the unmoved plane: with photo_exposure the gain is estimated from the static-owned
    # samples (within 2 %) and nothing moves beyond 0.1 mm
    cfg = CFG.with_(photo_exposure=True)
    rig, rast, g, imgs, ph = plane_setup(device, cfg)
    bright = [np.clip(im.astype(np.float64) * 1.12, 0, 255).round().astype(np.uint8) for im in imgs]
    state = g.copy()
    ph.refine(state, bright)
    gain = ph.exposure[:, 0]
    np.testing.assert_allclose(gain, 1.12, atol=0.02)
    assert np.abs(state.means_numpy() - g.means_numpy()).max() < 1e-4


def test_missing_or_wrong_pictures_raise_clear_errors(device):
    rig, rast, g, imgs, ph = plane_setup(device)
    with pytest.raises(ValueError, match="no camera has a decoded picture"):
        ph.refine(g.copy(), [None, None, None])
    stats = ph.refine(g.copy(), [imgs[0], None, imgs[2]])  # a camera whose stream ended sits out
    assert 0 < stats.samples
    with pytest.raises(ValueError, match="shape"):
        ph.refine(g.copy(), [im[:10] for im in imgs])
    with pytest.raises(ValueError, match="3 cameras"):
        ph.refine(g.copy(), imgs[:2])


@pytest.mark.parametrize(
    "bad",
    [
        dict(photo_iterations=-2),
        dict(photo_stride=0),
        dict(photo_scale=0.0),
        dict(photo_margin=-1.0),
        dict(photo_huber=0.0),
        dict(photo_iterations=True),
        dict(photo_enter="some"),
    ],
)
def test_photo_config_is_validated(bad):
    with pytest.raises(ValueError, match="photo_"):
        UpdateConfig(**bad)


@pytest.fixture(scope="module")
def tiny4(tmp_path_factory):
    from codgs_warp.synth import write_dataset

    root = tmp_path_factory.mktemp("tiny4") / "scene"
    write_dataset(str(root), preset="tiny", frames=4, gop=None, seed=0, device="cpu")
    return str(root)


def _stream_state(path, cfg, *, scramble_test=False):
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    ds = open_dataset(path)
    if scramble_test:  # the held-out cameras' pictures replaced by noise: the update must not see them
        noise = np.random.default_rng(3)
        real = ds.reference_images
        ds.reference_images = lambda t: noise.integers(0, 256, size=np.asarray(real(t)).shape, dtype=np.uint8)
    ctl = StreamController(ds, cfg, device="cpu", baselines=("static",))
    res = ctl.run()
    return ctl.gaussians.means_numpy(), ctl.gaussians.quats_numpy(), res


@pytest.mark.parametrize("preset, ran", [("medium-photo", "samples"), ("medium", "voxels")])
def test_held_out_pictures_never_move_a_gaussian(tiny4, preset, ran):
    # test-camera isolation: the refinement (medium-photo) and the tracker (medium) read the train cameras'
    # decoded pictures only; replacing the held-out pictures changes the metrics but leaves every Gaussian bit for bit
    # where it was
    cfg = UpdateConfig.preset(preset)
    m0, q0, r0 = _stream_state(tiny4, cfg)
    m1, q1, r1 = _stream_state(tiny4, cfg, scramble_test=True)
    np.testing.assert_array_equal(m0, m1)
    np.testing.assert_array_equal(q0, q1)
    assert r0.frames[-1].methods["codec"].psnr != r1.frames[-1].methods["codec"].psnr
    photo = [f.methods["codec"].stats["photo"] for f in r0.frames[1:]]
    assert all(p is not None and p[ran] > 0 for p in photo)  # the stage ran on every P-frame


def test_refinement_off_is_the_open_loop_update(tiny4):
    # photo_iterations = 0 is the open-loop update bit for bit (the refinement is an addition), and no pictures are
    # decoded for it; medium-photo's open-loop part is medium-guard without the vector re-choice (mv_refine = 0) and
    # without its guard (photo_iterations = -1)
    m0, q0, _ = _stream_state(tiny4, UpdateConfig.preset("medium-guard", mv_refine=0, photo_iterations=0))
    m1, q1, r1 = _stream_state(tiny4, UpdateConfig.preset("medium-photo", photo_iterations=0))
    np.testing.assert_array_equal(m0, m1)
    np.testing.assert_array_equal(q0, q1)
    assert all(f.methods["codec"].stats is None or f.methods["codec"].stats.get("photo") is None for f in r1.frames)


def test_guard_alone_keeps_the_codec_fit_or_the_keyframe_pose(tiny4):
    # photo_iterations = -1, the guard alone: no Gauss-Newton step, so every Gaussian ends the P-frame exactly (bit for
    # bit) at the codec fit's pose or back at its keyframe pose, never anywhere else, and no voxel counts as refined
    from codgs_warp.codec import MultiViewReader
    from codgs_warp.io import open_dataset
    from codgs_warp.motion import MotionUpdater

    ds = open_dataset(tiny4)
    with MultiViewReader(list(ds.train_videos), names=list(ds.train.names), with_images=True) as reader:
        frames = [f.motions for f, _ in zip(reader, range(3))]
    key = ds.load_keyframe(0, device="cpu")
    poses = {}
    for it in (0, -1):
        up = MotionUpdater(UpdateConfig.preset("medium-guard", photo_iterations=it), ds.train, device="cpu")
        g = key.copy()
        up.set_keyframe(g, images=[m.image for m in frames[0]])
        st = up.step(g, frames[1])
        poses[it] = (g.means_numpy(), g.quats_numpy(), st.photo)
    (mc, qc, none), (mg, qg, photo) = poses[0], poses[-1]
    mk, qk = key.means_numpy(), key.quats_numpy()
    assert none is None and photo is not None and photo.samples > 0
    assert photo.voxels_refined == 0
    at_codec = np.all(mg == mc, axis=1) & np.all(qg == qc, axis=1)
    at_key = np.all(mg == mk, axis=1) & np.all(qg == qk, axis=1)
    assert np.all(at_codec | at_key)
    assert not np.array_equal(mc, mk)  # the codec fit moved something, so the test tells the two poses apart


@pytest.mark.parametrize("preset", ["medium-guard", "medium-photo", "medium"])
def test_each_frames_pictures_go_to_the_device_once(tiny4, monkeypatch, preset):
    # the front uploads every frame's decoded train pictures once (MotionUpdater.frame_input) and the vector
    # refinement (mv_refine), the guard (medium-guard), the refinement (medium-photo) and the tracker (medium) all
    # read that one copy: one upload per streamed frame, keyframes included, and none by a stage of its own
    from codgs_warp.update_state import PictureBuffers, upload_pictures

    uploads, where = [], []
    counted = PictureBuffers.upload

    def upload(self, images, caller):
        uploads.append(id(self))
        return counted(self, images, caller)

    def direct(images, device_img, host_img, caller):
        where.append(caller)
        return upload_pictures(images, device_img, host_img, caller)

    monkeypatch.setattr(PictureBuffers, "upload", upload)
    monkeypatch.setattr("codgs_warp.update_state.upload_pictures", direct)
    _, _, res = _stream_state(tiny4, UpdateConfig.preset(preset))
    assert len(uploads) == len(res.frames) and len(set(uploads)) == 1
    assert where == ["MotionUpdater"] * len(res.frames)


@pytest.mark.parametrize("preset", ["medium-photo", "medium"])
def test_a_keyframe_reads_its_means_back_once(tiny4, monkeypatch, preset):
    # the front reads a keyframe's means back once (MotionUpdater.set_keyframe) and hands them to the strategy and to
    # the refinement or the tracker in its FrameInput: inside set_keyframe nothing reads them a second time
    import codgs_warp.motion as motion
    from codgs_warp.gaussians import Gaussians

    reads, inside = [], []
    front_read, means_numpy, set_keyframe = (
        motion.keyframe_means,
        Gaussians.means_numpy,
        motion.MotionUpdater.set_keyframe,
    )

    def counted_front(g):
        reads.append("front")
        return front_read(g)

    def counted_stage(self):
        if inside:
            reads.append("stage")
        return means_numpy(self)

    def keyframe(self, *args, **kwargs):
        inside.append(True)
        try:
            return set_keyframe(self, *args, **kwargs)
        finally:
            inside.pop()

    monkeypatch.setattr(motion, "keyframe_means", counted_front)
    monkeypatch.setattr(Gaussians, "means_numpy", counted_stage)
    monkeypatch.setattr(motion.MotionUpdater, "set_keyframe", keyframe)
    _, _, res = _stream_state(tiny4, UpdateConfig.preset(preset))
    assert reads and set(reads) == {"front"}


def test_flow_photo_puts_the_flow_baseline_through_the_closed_loop(tiny4):
    # flow_photo: the flow baseline's vectors go through the same refinement (its stats carry the refinement's);
    # without it the flow baseline stays open loop
    from codgs_warp.io import open_dataset
    from codgs_warp.stream import StreamController

    for flow_photo in (False, True):
        ctl = StreamController(
            open_dataset(tiny4),
            UpdateConfig.preset("medium-photo"),
            device="cpu",
            baselines=("static", "flow"),
            flow_photo=flow_photo,
        )
        res = ctl.run()
        photo = [f.methods["flow"].stats.get("photo") for f in res.frames[1:]]
        assert all((p is not None) == flow_photo for p in photo), flow_photo


def test_refinement_alone_keeps_the_truth(device):
    # MotionUpdater.refine_photometric, the loss ladder's photo_truth rung: started at frame t's true pose, the guard
    # keeps it (the current pose is the codec candidate, and no candidate beats the truth by the noise margin), bit for
    # bit
    from types import SimpleNamespace

    from codgs_warp.motion import MotionUpdater

    rig = plane_rig()
    rast = Rasterizer(device)
    g = plane_gaussians(device)
    cfg = CFG.with_(photo_occlusion=True)
    up = MotionUpdater(cfg, rig, device=device)
    up.set_keyframe(g, images=pictures(rast, g, rig))
    truth = moved(g, (0.015, -0.01, 0.0))
    state = truth.copy()
    stats = up.refine_photometric(state, [SimpleNamespace(image=im) for im in pictures(rast, truth, rig)])
    np.testing.assert_array_equal(state.means_numpy(), truth.means_numpy())
    np.testing.assert_array_equal(state.quats_numpy(), truth.quats_numpy())
    assert stats is not None and stats.voxels_refined == 0 and stats.psnr_codec > stats.psnr_static + 1.0, stats
    with pytest.raises(ValueError, match="photo_iterations = 0"):
        MotionUpdater(cfg.with_(photo_iterations=0), rig, device=device).refine_photometric(state, [])


def _permute_samples(ph, perm):
    """Every level's reference samples of refiner ``ph`` put in the order ``perm`` (each array once: levels share
    the sample points, references, owners and cameras)."""
    seen = set()
    for level in ph.levels:
        for name in ("point", "ref", "gid", "vid", "cam"):
            a = getattr(level.samples, name)
            if id(a) not in seen:
                seen.add(id(a))
                a.assign(a.numpy()[perm])


@pytest.mark.parametrize("iterations", [3, -1])
def test_stage_does_not_depend_on_the_order_of_its_samples(device, rng, iterations):
    # the box moved by 1.5 cm and the codec fit left at the keyframe pose; the stage (3 Gauss-Newton steps, or the
    # guard alone) with its samples in their order and in a random permutation, so that every sum of the exposure, the
    # normal equations, the costs and the per-Gaussian costs comes in another order (on CUDA the schedule does that
    # from run to run): the same choices and the same Gaussians bit for bit (the sums are fixed point,
    # kernels/fixed_point.py); the voxel centres' sums get the Gaussians in another order too
    cfg = CFG.with_(photo_iterations=iterations, photo_exposure=True, photo_levels=2)
    results = []
    for permute in (False, True):
        rig, rast, g, _, ph = plane_setup(device, cfg)
        frame_imgs = pictures(rast, moved(g, (0.015, -0.01, 0.0)), rig)
        if permute:
            _permute_samples(ph, rng.permutation(ph.levels[-1].samples.gid.shape[0]))
        state = g.copy()
        stats = ph.refine(state, frame_imgs)
        results.append((state.means_numpy(), state.quats_numpy(), ph.voxel_choice(), stats))
    (m0, q0, c0, s0), (m1, q1, c1, s1) = results
    if iterations > 0:
        assert s0.voxels_refined > 0  # the steps ran and moved the box
    np.testing.assert_array_equal(c1, c0)
    np.testing.assert_array_equal(m1, m0)
    np.testing.assert_array_equal(q1, q0)
    assert (s1.psnr_static, s1.psnr_codec, s1.psnr_chosen) == (s0.psnr_static, s0.psnr_codec, s0.psnr_chosen)


# ---------------------------------------------------------------------------------------------------------------------
# photo_enter="moved": the voxels the codec moved or whose pictures changed enter; the rest read no sample


def _entry_inputs(device, rng, C=2, H=9, W=11, stride=2, V=7, N=40):
    """Random inputs of the entry kernels: slot voxels (some empty), Gaussians (some moved), pictures (some pixels
    changed), exposure, one camera without a picture."""
    Hs, Ws = (H + stride - 1) // stride, (W + stride - 1) // stride
    slot_vid = rng.integers(-1, V, size=C * Hs * Ws).astype(np.int32)
    gvid = rng.integers(-1, V, size=N).astype(np.int32)
    km = rng.normal(size=(N, 3)).astype(np.float32)
    kq = rng.normal(size=(N, 4)).astype(np.float32)
    m, q = km.copy(), kq.copy()
    m[(gvid == 2) & (rng.random(N) < 0.5)] += np.float32(1e-3)  # the codec moved voxels 2 and 3
    q[gvid == 3, 2] += np.float32(1e-3)
    key_lum = rng.random((C, H, W)).astype(np.float32)
    exposure = np.stack([1.0 + 0.1 * rng.random(C), 0.02 * rng.random(C)], 1)
    lum = (exposure[:, :1, None] * key_lum + exposure[:, 1:, None] + rng.normal(0.0, 0.01, size=(C, H, W))).astype(
        np.float32
    )
    # the pictures changed at the slots of voxels 0 and 1 (half of them)
    slot_px = np.zeros((C, H, W), bool)
    slot_px[:, ::stride, ::stride] = np.isin(slot_vid.reshape(C, Hs, Ws), (0, 1))
    lum[slot_px & (rng.random((C, H, W)) < 0.5)] += np.float32(0.3)
    camera_ok = np.ones(C, np.int32)
    camera_ok[-1] = 0 if C > 2 else 1
    return dict(
        slot_vid=slot_vid,
        gvid=gvid,
        km=km,
        kq=kq,
        m=m,
        q=q,
        key_lum=key_lum,
        lum=lum,
        exposure=exposure,
        camera_ok=camera_ok,
        stride=stride,
        V=V,
        grid=(C, Hs, Ws),
    )


def test_entry_kernels_match_their_twins(device, rng):
    # the entry of photo_enter="moved" (kernels/photo.py: mark_moved_voxels, screen_exposure, screen_residuals,
    # screen_costs, enter_photo_voxels, gather_entered_samples) against the NumPy twins on random inputs: the moved
    # voxels, the histograms and the entry exactly, the exposure and cost sums to 1e-9 / 1e-12, the gathered samples
    # bit for bit in the voxel-sorted order
    from codgs_warp.kernels import photo as k
    from codgs_warp.photo import fixed_sums
    from codgs_warp.update_state import sort_samples_by_voxel

    x = _entry_inputs(device, rng, C=3)
    d, V, grid, s = device, x["V"], x["grid"], x["stride"]
    arr = lambda a, t: wp.array(a, dtype=t, device=d)  # noqa: E731
    slot_vid, moved = arr(x["slot_vid"], wp.int32), wp.zeros(V, dtype=wp.int32, device=d)
    wp.launch(
        k.mark_moved_voxels,
        dim=len(x["gvid"]),
        inputs=[
            arr(x["gvid"], wp.int32),
            arr(x["km"], wp.vec3),
            arr(x["kq"], wp.vec4),
            arr(x["m"], wp.vec3),
            arr(x["q"], wp.vec4),
        ],
        outputs=[moved],
        device=d,
    )
    exp_moved = mark_moved_reference(x["gvid"], x["km"], x["kq"], x["m"], x["q"], V)
    np.testing.assert_array_equal(moved.numpy(), exp_moved)
    lum, key_lum, ok = arr(x["lum"], wp.float32), arr(x["key_lum"], wp.float32), arr(x["camera_ok"], wp.int32)
    sums = wp.zeros((grid[0], 10), dtype=wp.int64, device=d)
    wp.launch(k.screen_exposure, dim=grid, inputs=[slot_vid, moved, lum, key_lum, ok, s, sums], device=d)
    exposure = arr(x["exposure"], wp.vec2d)
    hist, hist_all = (wp.zeros(k.HIST_BINS, dtype=wp.int32, device=d) for _ in range(2))
    wp.launch(
        k.screen_residuals, dim=grid, inputs=[slot_vid, moved, lum, key_lum, exposure, ok, s, hist, hist_all], device=d
    )
    xs, ys, cs, eh, eh_all = screen_reference(
        x["slot_vid"], exp_moved, x["lum"], x["key_lum"], x["exposure"], x["camera_ok"], s
    )
    got = fixed_sums(sums.numpy())
    for c in range(grid[0]):
        m = cs == c
        exp = [m.sum(), xs[m].sum(), ys[m].sum(), (xs[m] ** 2).sum(), (xs[m] * ys[m]).sum()]
        np.testing.assert_allclose(got[c], exp, atol=1e-9)
    np.testing.assert_array_equal(hist.numpy(), eh)
    np.testing.assert_array_equal(hist_all.numpy(), eh_all)
    sigma, kk = 0.02, 5.0
    sig = arr(np.array([sigma]), wp.float64)
    costs = wp.zeros((V, 4), dtype=wp.int64, device=d)
    wp.launch(
        k.screen_costs,
        dim=grid,
        inputs=[slot_vid, lum, key_lum, exposure, ok, s, sig, wp.float64(kk)],
        outputs=[costs],
        device=d,
    )
    exp_costs = still_costs_reference(
        x["slot_vid"], x["lum"], x["key_lum"], x["exposure"], x["camera_ok"], s, sigma, kk, V
    )
    np.testing.assert_allclose(fixed_sums(costs.numpy()), exp_costs, rtol=1e-12, atol=1e-12)
    gid = np.where(x["slot_vid"] >= 0, rng.integers(0, 40, size=len(x["slot_vid"])), -1).astype(np.int32)
    order, start = sort_samples_by_voxel(gid, x["slot_vid"], V)
    for quiet in (0.0, k.QUIET_FACTOR):  # the guard alone (the moved voxels only), the Gauss-Newton steps
        counts, ends, totals = (wp.zeros(n, dtype=wp.int32, device=d) for n in (V, V, 2))
        wp.launch(
            k.enter_photo_voxels,
            dim=V,
            inputs=[moved, costs, arr(start, wp.int32), sig, wp.float64(quiet), 8],
            outputs=[counts, totals],
            device=d,
        )
        exp_counts, exp_v, exp_n = enter_reference(exp_moved, exp_costs, start, sigma, quiet, 8)
        np.testing.assert_array_equal(counts.numpy(), exp_counts)
        assert tuple(totals.numpy()) == (exp_v, exp_n) and 0 < exp_n < len(order)
    src = k.PhotoSamples()
    P = len(gid)
    src.point, src.ref = arr(rng.normal(size=(P, 3)), wp.vec3d), arr(rng.random(P).astype(np.float32), wp.float32)
    src.gid, src.vid, src.cam = arr(gid, wp.int32), slot_vid, arr(rng.integers(0, 3, P).astype(np.int32), wp.int32)
    dst = k.PhotoSamples()
    dst.point, dst.ref = wp.zeros(exp_n, dtype=wp.vec3d, device=d), wp.zeros(exp_n, dtype=wp.float32, device=d)
    dst.gid, dst.vid, dst.cam = (wp.zeros(exp_n, dtype=wp.int32, device=d) for _ in range(3))
    wp.utils.array_scan(counts, ends, inclusive=True)
    wp.launch(
        k.gather_entered_samples,
        dim=exp_n,
        inputs=[ends, counts, arr(start, wp.int32), arr(order.astype(np.int32), wp.int32), src],
        outputs=[dst],
        device=d,
    )
    slots = gather_reference(exp_counts, start, order)
    for name in ("point", "ref", "gid", "vid", "cam"):
        np.testing.assert_array_equal(getattr(dst, name).numpy(), getattr(src, name).numpy()[slots])


def _noisy(imgs, seed):
    """``imgs`` with +-1 grey level of noise (a decoder's at the noise floor)."""
    r = np.random.default_rng(seed)
    return [np.clip(im.astype(np.int16) + r.integers(-1, 2, size=im.shape), 0, 255).astype(np.uint8) for im in imgs]


@pytest.mark.parametrize("iterations", [-1, 3])
def test_moved_entry_reads_a_still_voxel_at_the_noise_not_at_all(device, iterations):
    # photo_enter="moved", the hand-built edge case: frame t's pictures are the keyframe's at the noise (+-1 grey
    # level); the codec fit moved one floor Gaussian by 1 mm and left the rest at their keyframe pose. Exactly that
    # Gaussian's voxel enters, with its own samples (the still voxels at the noise read none), and the still
    # Gaussians stay bit for bit
    cfg = CFG.with_(photo_iterations=iterations, photo_enter="moved", photo_exposure=True)
    rig, rast, g, imgs, ph = plane_setup(device, cfg)
    vid = ph.samples.vid.numpy()
    v = int(np.bincount(vid[vid >= 0]).argmax())  # a voxel with samples
    gi = int(np.nonzero(ph.gauss_voxel == v)[0][0])
    state = g.copy()
    m = state.means_numpy()
    m[gi] += np.float32(1e-3)
    state.means.assign(wp.array(m, dtype=wp.vec3, device=g.device))
    ph.refine(state, _noisy(imgs, 1))
    own = int((vid == v).sum())
    assert ph.entered == (1, own) and 0 < own < int((vid >= 0).sum())
    still = np.arange(g.count) != gi
    np.testing.assert_array_equal(state.means_numpy()[still], g.means_numpy()[still])


def test_moved_entry_a_still_scene_reads_no_sample(device):
    # photo_enter="moved" on a still scene: five P-frames of the keyframe's pictures at the noise, the codec fit at the
    # keyframe pose: every frame enters no voxel and reads no sample, and nothing moves (refinement and guard alike)
    for iterations in (-1, 3):
        cfg = CFG.with_(photo_iterations=iterations, photo_enter="moved", photo_exposure=True)
        rig, rast, g, imgs, ph = plane_setup(device, cfg)
        state = g.copy()
        for t in range(5):
            stats = ph.refine(state, _noisy(imgs, t))
            assert ph.entered == (0, 0), (t, stats)
        np.testing.assert_array_equal(state.means_numpy(), g.means_numpy())
        np.testing.assert_array_equal(state.quats_numpy(), g.quats_numpy())


def test_moved_entry_refines_what_every_voxel_refines(device):
    # the box slid 1.5 cm in frame t's pictures and the codec fit missed it: with photo_enter="moved" the voxels whose
    # pictures changed enter (fewer samples than the keyframe's), and the refinement makes the same choices as with
    # every voxel entering; the static floor stays where it is
    results = {}
    for enter in ("all", "moved"):
        rig, rast, g, _, ph = plane_setup(device, CFG.with_(photo_enter=enter))
        state = g.copy()
        stats = ph.refine(state, pictures(rast, moved(g, (0.015, -0.01, 0.0)), rig))
        results[enter] = (state.means_numpy(), ph.voxel_choice(), stats, ph.entered[1])
    (ma, ca, sa, na), (mm, cm, sm, nm) = results["all"], results["moved"]
    assert 0 < nm < na and sm.voxels_refined == sa.voxels_refined > 0
    np.testing.assert_array_equal(cm[ca == 2], 2)
    np.testing.assert_array_equal(mm[:-BOX], ma[:-BOX])
    np.testing.assert_allclose(mm[-BOX:], ma[-BOX:], atol=2e-3)


def test_the_guard_probes_the_depth_where_its_test_reads_it(device):
    # the guard alone with the occlusion test: the depth composited only at the pixels the test reads (a DepthProbe,
    # Rasterizer.sample_depth at those pixels' centres) gives the same Gaussians, choices and statistics bit for bit
    # (exact) as the whole render of every train camera, with every voxel entering and with photo_enter="moved"; the
    # codec fit moved the box 60 % of its true 1.5 cm slide, so the box's voxels enter and are tested
    from codgs_warp.photo import DepthProbe

    truth = np.array([0.015, -0.01, 0.0])
    for enter in ("all", "moved"):
        cfg = CFG.with_(photo_iterations=-1, photo_occlusion=True, photo_enter=enter)
        got = []
        for use_probe in (False, True):
            rig, rast, g, _, ph = plane_setup(device, cfg)
            depth_rast = Rasterizer(device)
            state = moved(g, 0.6 * truth)
            probe = DepthProbe(
                lambda m, p, c, r=depth_rast, rig=rig: r.sample_depth(m, rig, p, c).depth, rig.width, rig.height
            )
            stats = ph.refine(
                state,
                pictures(rast, moved(g, truth), rig),
                render_depth=lambda m, r=depth_rast, rig=rig: r.render(m, rig, mode="depth").depth,
                probe=probe if use_probe else None,
            )
            got.append((state.means_numpy(), state.quats_numpy(), ph.voxel_choice(), stats))
            probed = ph.occlusion.points is not None
            assert probed == use_probe
            if use_probe:  # fewer points than the pixels of the rig
                assert 0 < ph.entered[1] < len(rig) * rig.width * rig.height
        (m0, q0, c0, s0), (m1, q1, c1, s1) = got
        np.testing.assert_array_equal(m1, m0)
        np.testing.assert_array_equal(q1, q0)
        np.testing.assert_array_equal(c1, c0)
        assert s1 == s0, (enter, s0, s1)
        assert s0.samples > 0
