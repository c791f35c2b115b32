"""The loss ladder of the motion update: where the motion that the codec vectors carry is lost.

On a synthetic scene (ground truth known), for each update configuration, every P-frame t is updated from the *true*
state of frame t-1 with correspondences of decreasing quality, and the share of frame t's true motion that the update
applies is measured; the last rung accumulates over the GOP as the stream does:

=================  ===================================================================================================
rung               correspondences fed to voxels -> fit -> select/apply
=================  ===================================================================================================
3d_all             exact 3D motion of every Gaussian (t-1 -> t), seen or not: the voxel model's own ceiling
3d_visible         exact 3D motion of the surface seen at the codec vectors' sample pixels of frame t (the owning
                   Gaussian of the true frame-t render, moved back to t-1 by its true rigid motion)
ray_visible        the same p_s, with p_d only known across the sample's view ray (the ray fit's input)
2d_true_depth      anchor="previous" only: the true 2D motion of those samples lifted by Eq. 2-4 at the true depth of
                   frame t-1 (the paper's lift with perfect vectors: its constant-depth bias)
2d_true_blocks     the codec's own blocks (same partition, intra blocks still absent), each block's vector replaced by
                   the true 2D motion of its centre pixel (the owner of the true frame-t render moved back to t-1 and
                   projected; zero on background), through the configured lift: the loss of the codec's vector values
2d_true_fine       the same with every codec block split into 4x4 cells (of w/4 x h/4 pixels; one sample each, at the
                   codec rung's sample pixels), each with the true motion of its centre: the loss of the codec's block
                   size (a 16x16 block carries one vector over an edge and across a turning part)
codec              the codec vectors through the configured lift from the true state t-1 (its rendered depth, or, with
                   anchor="keyframe", the anchor restarted at t-1's truth: a one-frame chain at its exact depth)
codec_loose        the same with the validity tests relaxed (floor 3, K = 1, no significance test)
codec_sub4         the codec vectors as they are, each block split into 4x4 cells as for 2d_true_fine: the baseline of
                   the split rungs (equal to codec but for the lift's per-block tests)
codec_split        codec_sub4 with each sub-block's vector re-chosen among the vectors of the blocks around it by the
                   SAD of an 8x8 window of the decoded pictures (frame t against frame t-1 at src)
codec_lk           codec_split, then a few Lucas-Kanade steps per sub-block (translation, 12x12 window, decoded luma),
                   kept where they lower the window's SAD and move the vector by at most 2 px: how much of the
                   sub-block motion the decoded pictures themselves recover
codec_gop          the stream itself: the codec vectors applied frame after frame from the keyframe (lag compounds)
photo              codec, then the photometric refinement against frame t's decoded train pictures, its reference
                   samples from frame t-1's pictures at t-1's truth (the configuration's refinement, or 3 iterations
                   of it where the configuration has none): one frame of the closed loop
photo_gop          the closed-loop stream: codec + refinement frame after frame from the keyframe (reference samples
                   from the keyframe's pictures)
photo_alone        the refinement without the codec fit, from t-1's truth and pictures: how far the photometric fit
                   reaches by itself (its basin)
photo_truth        the refinement started at frame t's truth (reference samples from t-1's pictures at t-1's truth):
                   how far from the truth the photometric objective's minimum, as the guard lets it through, lies
                   (share 1: it stays at the truth; its loss is the objective's own bias)
photo_clean        photo_alone on clean pictures: the train views of t-1's and t's true states rendered by our
                   rasterizer (no sensor noise, no compression) instead of the decoded ones: what the decoded
                   pictures' noise and coding cost the refinement, against what the refinement itself leaves
=================  ===================================================================================================

Per rung and frame: ``share`` = 1 - mean |g' - g_t| / mean |g_{t-1} - g_t| over the moving Gaussians (for codec_gop
over the GOP: 1 - its error / the static keyframe's, the displacement recovered); ``share_seen`` the same over the
moving Gaussians some train camera sees at t-1 (the entering object and hidden faces excluded); ``drift_mm`` the mean
error of the static Gaussians; ``dpsnr`` the PSNR of the test views against the frame-t references minus that of the
state the rung started from (t-1's truth; the keyframe for codec_gop).

    python benchmarks/loss_ladder.py --scene tiny --device cpu --json benchmarks/results/loss_ladder_tiny.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import warnings

import numpy as np

DATASET_FRAMES = 16
RUNGS = (
    "3d_all",
    "3d_visible",
    "ray_visible",
    "2d_true_depth",
    "2d_true_blocks",
    "2d_true_fine",
    "codec",
    "codec_loose",
    "codec_sub4",
    "codec_split",
    "codec_lk",
    "codec_gop",
    "photo",
    "photo_gop",
    "photo_alone",
    "photo_truth",
    "photo_clean",
)
PHOTO_RUNGS = ("photo", "photo_gop", "photo_alone", "photo_truth", "photo_clean")
TRUE_2D_RUNGS = ("2d_true_blocks", "2d_true_fine")
SPLIT_RUNGS = ("codec_sub4", "codec_split", "codec_lk")


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    """[N,4] wxyz -> [N,3,3] float64 rotations."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=1,
    ).reshape(-1, 3, 3)


def _samples(motions, spa: int):
    """Sample pixels of the codec blocks of every camera (the lift's sampling): (u [P,2] float64, camera [P])."""
    us, cams = [], []
    for c, m in enumerate(motions):
        dst = np.asarray(m.dst, np.float64).reshape(-1, 2)
        size = np.asarray(m.size, np.float64).reshape(-1, 2)
        if dst.shape[0] == 0:
            continue
        if spa == 0:  # every pixel of every block
            for w, h in {(int(a), int(b)) for a, b in size}:
                sel = (size[:, 0] == w) & (size[:, 1] == h)
                ox, oy = np.meshgrid(np.arange(w) + 0.5 - w / 2, np.arange(h) + 0.5 - h / 2)
                u = dst[sel][:, None, :] + np.stack([ox.ravel(), oy.ravel()], 1)[None]
                us.append(u.reshape(-1, 2))
                cams.append(np.full(u.shape[0] * u.shape[1], c))
            continue
        n = spa
        k = (np.arange(n) + 0.5) / n - 0.5
        ox, oy = np.meshgrid(k, k)
        off = np.stack([ox.ravel(), oy.ravel()], 1)  # [n*n, 2] fractions of the block
        u = dst[:, None, :] + off[None] * size[:, None, :]
        us.append(u.reshape(-1, 2))
        cams.append(np.full(u.shape[0] * u.shape[1], c))
    return (np.concatenate(us), np.concatenate(cams)) if us else (np.zeros((0, 2)), np.zeros(0, int))


def _true_motions(motions, rig, maps, poses, *, fine: bool):
    """The frame's FrameMotion list with each block's vector replaced by the true 2D motion of its centre.

    maps: (gaussian_id [C,H,W], alpha [C,H,W], depth [C,H,W]) of the true frame-t render; poses: (m0, q0, m1, q1),
    the true means/quaternions at t-1 and t. fine: split every block into 4x4 cells first (:func:`_split_grid`).
    A centre without an owner (background, alpha < 0.5, outside the image) gets a zero vector.
    """
    from codgs_warp.codec.motion_vectors import FrameMotion

    I1, A1, D1 = maps
    m0, q0, m1, q1 = poses
    out = []
    for c, m in enumerate(motions):
        dst = np.asarray(m.dst, np.float64).reshape(-1, 2)
        size = np.asarray(m.size, np.int64).reshape(-1, 2)
        if fine and dst.shape[0]:
            dst, size, _ = _split_grid(m)
        cams = np.full(dst.shape[0], c)
        gid, ok = _lookup(I1, cams, dst)
        a, _ = _lookup(A1, cams, dst)
        z, _ = _lookup(D1, cams, dst)
        ok &= (gid >= 0) & (a >= 0.5) & (z > 0)
        src = dst.copy()
        if ok.any():
            g = gid[ok]
            pd = _back_project(rig, cams[ok], dst[ok], z[ok].astype(np.float64))
            R01 = _quat_to_rot(q1[g]) @ np.transpose(_quat_to_rot(q0[g]), (0, 2, 1))
            ps = np.einsum("pji,pj->pi", R01, pd - m1[g]) + m0[g]
            src[ok], _ = _project(rig, cams[ok], ps)
        out.append(
            FrameMotion(m.index, m.kind, dst.astype(np.float32), src.astype(np.float32), size.astype(np.int32), m.image)
        )
    return out


def _split_grid(m, n: int = 4):
    """A camera's blocks split into n x n cells of (w/n, h/n) pixels (H.264 partitions are multiples of 4): the cell
    centres are the sample pixels that ``samples_per_axis = n`` gives the block, so one sample per cell keeps the lift's
    samples. Returns (centres [K,2] float64, sizes [K,2] int64, parent block [K])."""
    dst = np.asarray(m.dst, np.float64).reshape(-1, 2)
    size = np.asarray(m.size, np.int64).reshape(-1, 2)
    cs, ss, ps = [], [], []
    for w, h in {(int(a), int(b)) for a, b in size}:
        sel = np.flatnonzero((size[:, 0] == w) & (size[:, 1] == h))
        k = (np.arange(n) + 0.5) / n - 0.5
        ox, oy = np.meshgrid(k * w, k * h)
        d = dst[sel][:, None, :] + np.stack([ox.ravel(), oy.ravel()], 1)[None]
        cs.append(d.reshape(-1, 2))
        ss.append(np.tile([[w // n, h // n]], (cs[-1].shape[0], 1)))
        ps.append(np.repeat(sel, ox.size))
    if not cs:
        return np.zeros((0, 2)), np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    return np.concatenate(cs), np.concatenate(ss), np.concatenate(ps)


def _bilinear(img, x, y):
    H, W = img.shape
    x = np.clip(x - 0.5, 0, W - 1.001)
    y = np.clip(y - 0.5, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    return (
        img[y0, x0] * (1 - fx) * (1 - fy)
        + img[y0, x0 + 1] * fx * (1 - fy)
        + img[y0 + 1, x0] * (1 - fx) * fy
        + img[y0 + 1, x0 + 1] * fx * fy
    )


def _split_motions(motions, prev, *, reselect: bool, window: int = 8, margin: float = 0.05, offsets=(0, 4, 8)):
    """Each camera's blocks split into 4x4 cells (:func:`_split_grid`); with ``reselect``, each cell takes, among the
    vectors of the blocks around it (centre offsets in ``offsets`` along each axis), the one whose SAD over a
    ``window``-pixel square of the decoded pictures (frame t against frame t-1 at src) is lowest, its own block's
    vector unless another
    beats it by ``margin`` (relative) plus 1/255."""
    from codgs_warp.codec.motion_vectors import FrameMotion

    out = []
    for c, m in enumerate(motions):
        cen, sub, par = _split_grid(m)
        mv = (np.asarray(m.src, np.float64) - np.asarray(m.dst, np.float64)).reshape(-1, 2)
        vec = mv[par] if par.size else np.zeros((0, 2))
        if reselect and cen.shape[0] and m.image is not None and prev[c].image is not None:
            It = m.image.astype(np.float32).mean(axis=2) / 255.0
            Ip = prev[c].image.astype(np.float32).mean(axis=2) / 255.0
            H, W = It.shape
            # per-pixel vector map of the blocks (nan where none)
            vmap = np.full((H, W, 2), np.nan)
            size = np.asarray(m.size, np.int64).reshape(-1, 2)
            dst = np.asarray(m.dst, np.float64).reshape(-1, 2)
            for b in range(dst.shape[0]):
                x0, y0 = int(round(dst[b, 0] - size[b, 0] / 2)), int(round(dst[b, 1] - size[b, 1] / 2))
                vmap[max(y0, 0) : max(y0 + size[b, 1], 0), max(x0, 0) : max(x0 + size[b, 0], 0)] = mv[b]
            k = (np.arange(window) + 0.5) - window / 2
            wx, wy = np.meshgrid(k, k)
            px = cen[:, 0:1] + wx.ravel()[None]
            py = cen[:, 1:2] + wy.ravel()[None]
            inside = (px > 0) & (py > 0) & (px < W) & (py < H)
            cur = _bilinear(It, px, py)

            def cost(v, cur=cur, Ip=Ip, px=px, py=py, inside=inside):
                r = np.abs(cur - _bilinear(Ip, px + v[:, 0:1], py + v[:, 1:2]))
                return np.where(inside, r, 0).sum(1) / np.maximum(inside.sum(1), 1)

            best = vec.copy()
            c_own = cost(vec)
            c_best = c_own * (1 - margin) - 1 / 255.0
            offs = sorted({(a, b) for a in offsets for b in offsets} | {(-a, b) for a in offsets for b in offsets})
            offs = sorted(set(offs) | {(a, -b) for a, b in offs})
            for ox, oy in offs:
                if ox == 0 and oy == 0:
                    continue
                ix = np.floor(cen[:, 0] + ox).astype(np.int64)
                iy = np.floor(cen[:, 1] + oy).astype(np.int64)
                okc = (ix >= 0) & (iy >= 0) & (ix < W) & (iy < H)
                cand = np.full_like(vec, np.nan)
                cand[okc] = vmap[iy[okc], ix[okc]]
                okc &= ~np.isnan(cand[:, 0])
                cc = np.full(vec.shape[0], np.inf)
                if okc.any():
                    cc[okc] = cost(np.nan_to_num(cand))[okc]
                win = cc < c_best
                best[win], c_best[win] = cand[win], cc[win]
            vec = best
        out.append(
            FrameMotion(
                m.index,
                m.kind,
                cen.astype(np.float32),
                (cen + vec).astype(np.float32),
                sub.astype(np.int32),
                m.image,
            )
        )
    return out


def _lk_motions(motions, prev, *, window: int = 12, iters: int = 4, max_step: float = 2.0):
    """``_split_motions(reselect=True)`` refined per sub-block by ``iters`` Gauss-Newton steps of a translation on the
    decoded luma (``window``-pixel square, frame t against frame t-1 at src; steps skipped where the window's 2x2
    gradient matrix is ill-conditioned), kept where the SAD falls and the vector moves by at most ``max_step`` px."""
    from codgs_warp.codec.motion_vectors import FrameMotion

    base = _split_motions(motions, prev, reselect=True)
    out = []
    for b, m, p in zip(base, motions, prev):
        if b.dst.shape[0] == 0 or m.image is None or p.image is None:
            out.append(b)
            continue
        It = m.image.astype(np.float32).mean(axis=2) / 255.0
        Ip = p.image.astype(np.float32).mean(axis=2) / 255.0
        gy, gx = np.gradient(Ip)
        H, W = It.shape
        cen = b.dst.astype(np.float64)
        v0 = (b.src - b.dst).astype(np.float64)
        v = v0.copy()
        k = (np.arange(window) + 0.5) - window / 2
        wx, wy = np.meshgrid(k, k)
        px, py = cen[:, 0:1] + wx.ravel()[None], cen[:, 1:2] + wy.ravel()[None]
        inside = ((px > 0) & (py > 0) & (px < W) & (py < H)).astype(np.float64)
        cur = _bilinear(It, px, py)
        for _ in range(iters):
            sx, sy = px + v[:, 0:1], py + v[:, 1:2]
            r = (_bilinear(Ip, sx, sy) - cur) * inside
            Gx, Gy = _bilinear(gx, sx, sy) * inside, _bilinear(gy, sx, sy) * inside
            a, bb, c = (Gx * Gx).sum(1) + 1e-4, (Gx * Gy).sum(1), (Gy * Gy).sum(1) + 1e-4
            ex, ey = (Gx * r).sum(1), (Gy * r).sum(1)
            det = a * c - bb * bb
            lam_min = 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + bb * bb)
            good = lam_min > 1e-3 * window * window / 64
            v[:, 0] -= np.where(good, (c * ex - bb * ey) / det, 0.0)
            v[:, 1] -= np.where(good, (a * ey - bb * ex) / det, 0.0)

        def sad(vv, cur=cur, Ip=Ip, px=px, py=py, inside=inside):
            return (np.abs(cur - _bilinear(Ip, px + vv[:, 0:1], py + vv[:, 1:2])) * inside).sum(1)

        back = (np.linalg.norm(v - v0, axis=1) > max_step) | (sad(v) > sad(v0))
        v[back] = v0[back]
        out.append(FrameMotion(b.index, b.kind, b.dst, (cen + v).astype(np.float32), b.size, b.image))
    return out


def _back_project(rig, cams, u, depth):
    K_inv = np.linalg.inv(rig.Ks)[cams]
    c2w = rig.cam_to_world[cams]
    ray = np.einsum("pij,pj->pi", K_inv, np.concatenate([u, np.ones((u.shape[0], 1))], 1))
    return np.einsum("pij,pj->pi", c2w[:, :3, :3], ray * depth[:, None]) + c2w[:, :3, 3]


def _project(rig, cams, p):
    V = rig.viewmats[cams]
    x = np.einsum("pij,pj->pi", V[:, :3, :3], p) + V[:, :3, 3]
    uv = np.einsum("pij,pj->pi", rig.Ks[cams], x)
    return uv[:, :2] / uv[:, 2:3], x[:, 2]


def _ray_foot(rig, cams, u, p):
    """Point of the view ray of pixel u nearest to p."""
    c2w = rig.cam_to_world[cams]
    C = c2w[:, :3, 3]
    r = np.einsum(
        "pij,pj->pi",
        c2w[:, :3, :3],
        np.einsum("pij,pj->pi", np.linalg.inv(rig.Ks)[cams], np.concatenate([u, np.ones((u.shape[0], 1))], 1)),
    )
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    return C + r * np.sum((p - C) * r, axis=1, keepdims=True)


def _lookup(img, cams, u, scale=(1.0, 1.0)):
    """Nearest-pixel read of [C,H,W] maps at continuous pixels u (scaled to the map), and an in-image mask."""
    C, H, W = img.shape[:3]
    x = np.floor(u[:, 0] * scale[0]).astype(np.int64)
    y = np.floor(u[:, 1] * scale[1]).astype(np.int64)
    ok = (x >= 0) & (y >= 0) & (x < W) & (y < H)
    out = np.zeros(u.shape[0], img.dtype)
    out[ok] = img[cams[ok], y[ok], x[ok]]
    return out, ok


def run_ladder(scene: str, configs, *, frames: int = 16, device="cpu", rungs=RUNGS, progress: bool = True) -> dict:
    """The ladder of ``configs`` (label -> UpdateConfig) on ``scene`` (the rungs ``rungs``); returns the JSON dict."""
    # Longer than 60 lines: one experiment over shared per-frame state (renders of the true surfaces, the feeds of
    # every rung, the rows); it measures the motion update that is being rewritten and is split together with it.
    import warp as wp

    from codgs_warp import metrics
    from codgs_warp.codec import MultiViewReader
    from codgs_warp.io import open_dataset
    from codgs_warp.motion import MotionUpdater
    from codgs_warp.rendering import Rasterizer, scene_near_plane
    from codgs_warp.results import run_info
    from codgs_warp.synth.cache import synthetic_dataset
    from codgs_warp.update_strategies import stages_read_pictures

    say = (lambda m: sys.stderr.write(f"[ladder {scene}] {m}\n")) if progress else (lambda m: None)
    t_start = time.perf_counter()
    # the benchmark's dataset (1 I + 15 P-frames, as the bench streams it); ``frames`` only limits how many are used
    if scene.startswith("zoo:"):  # a scene of the zoo (codgs_warp.zoo), with its own frames, GOP and seed
        from codgs_warp.zoo import zoo_scene

        try:
            entry = zoo_scene(scene[4:])
        except ValueError as e:
            raise SystemExit(f"loss_ladder: {e}") from None
        ds = open_dataset(
            synthetic_dataset(
                entry.synth, frames=entry.frames, gop=entry.gop, seed=entry.seed, device=device, progress=progress
            )
        )
    else:
        ds = open_dataset(
            synthetic_dataset(scene, frames=DATASET_FRAMES, gop=None, seed=0, device=device, progress=progress)
        )
    frames = min(frames, ds.num_frames)
    key = ds.load_keyframe(0, device=device)
    train, test = ds.train, ds.test
    kinds = ds.ground_truth_kinds()
    static = kinds["static"]
    moving = ~static
    gts = [ds.ground_truth(t) for t in range(frames)]
    with MultiViewReader(
        list(ds.train_videos),
        names=list(train.names),
        with_images=any(r in PHOTO_RUNGS + SPLIT_RUNGS for r in rungs)
        or any(stages_read_pictures(c) for c in configs.values()),
    ) as reader:
        motions = [f.motions for f in reader]
    motions = motions[:frames]
    # the near plane of every render follows the keyframe, as the stream sets it (a millimetre scene lies closer than
    # the default near plane)
    near = min(scene_near_plane(key.means_numpy(), train), scene_near_plane(key.means_numpy(), test))
    raster = Rasterizer(device, near=near)
    refs = [np.asarray(ds.reference_images(t)) for t in range(frames)]

    def state(means, quats):
        g = key.copy()
        g.means.assign(wp.array(np.ascontiguousarray(means, np.float32), dtype=wp.vec3, device=g.device))
        g.quats.assign(wp.array(np.ascontiguousarray(quats, np.float32), dtype=wp.vec4, device=g.device))
        return g

    def psnr(g, t):
        out = raster.render(g, test, mode="rgb", background=ds.background)
        rgb = np.clip(out.rgb.numpy().reshape(test.count, test.height, test.width, 3), 0, 1)
        return float(np.mean(metrics.psnr(rgb, refs[t])))

    def clean(g):
        """The train views of ``g`` rendered by our rasterizer, as uint8 [H,W,3] RGB pictures (no noise, no coding)."""
        out = raster.render(g, train, mode="rgb", background=ds.background)
        rgb = np.clip(out.rgb.numpy().reshape(train.count, train.height, train.width, 3), 0, 1)
        return list(np.round(rgb * 255.0).astype(np.uint8))

    def err(means, t, mask):
        d = np.linalg.norm(np.asarray(means, np.float64)[mask] - gts[t][0][mask].astype(np.float64), axis=1)
        return float(d.mean()) if d.size else math.nan

    static_psnr = [psnr(key, t) for t in range(frames)]
    prev_psnr = [math.nan] + [psnr(state(*gts[t - 1]), t) for t in range(1, frames)]
    out_cfgs = {}
    for label, cfg in configs.items():
        say(f"{label}: per-frame rungs")
        rows = {r: [] for r in RUNGS}
        # every rung but the photo ones is the open-loop update (no photometric stage, whatever the configuration's
        # photo_iterations), so that photo - codec and photo_gop - codec_gop are what the refinement adds; the photo
        # rungs run the configuration's refinement (the guard alone, -1, included), 3 iterations where it has none
        open_cfg = cfg.with_(photo_iterations=0)
        up = {r: MotionUpdater(open_cfg, train, device=device) for r in RUNGS if r not in PHOTO_RUNGS}
        loose = open_cfg.with_(tau_obs="fixed", tau_min=3.0, tau_0=3.0, consensus=1, significance=None)
        up["codec_loose"] = MotionUpdater(loose, train, device=device)
        for r in SPLIT_RUNGS + (
            "2d_true_fine",
        ):  # 4x4 cells per block, one sample each: the codec rung's sample pixels
            up[r] = MotionUpdater(open_cfg.with_(samples_per_block=1, nominal_block_px=16), train, device=device)
        photo_cfg = cfg if cfg.photo.iterations != 0 else cfg.with_(photo_iterations=3)
        for r in PHOTO_RUNGS:
            up[r] = MotionUpdater(photo_cfg, train, device=device)
        pictures = stages_read_pictures(open_cfg)  # the open-loop update reads the decoded pictures (mv_refine)
        for r, u in up.items():
            u.set_near(near)
            u.set_keyframe(key, images=[m.image for m in motions[0]] if r in PHOTO_RUNGS or pictures else None)
        g_photo_gop = key.copy()
        g_gop = key.copy()
        for t in range(1, frames):
            m0, q0 = gts[t - 1]
            m1, q1 = gts[t]
            seen = np.zeros(key.count, bool)
            # true frame-t surface at the sample pixels
            truth_t = state(m1, q1)
            buf = raster.render(truth_t, train, mode="depth+id")
            D1, A1, I1 = buf.depth.numpy(), buf.alpha.numpy(), buf.gaussian_id.numpy()
            buf0 = raster.render(state(m0, q0), train, mode="depth+id")
            D0, _, I0 = buf0.depth.numpy(), buf0.alpha.numpy(), buf0.gaussian_id.numpy()
            ids0 = I0[I0 >= 0]
            seen[np.unique(ids0)] = True
            mseen = moving & seen
            u, cams = _samples(motions[t], cfg.samples_per_axis)
            gid, ok = _lookup(I1, cams, u)
            a, _ = _lookup(A1, cams, u)
            d, _ = _lookup(D1, cams, u)
            ok &= (gid >= 0) & (a >= cfg.lift.alpha_threshold) & (d > 0)
            u_v, c_v, g_v, d_v = u[ok], cams[ok], gid[ok], d[ok]
            pd = _back_project(train, c_v, u_v, d_v)
            R01 = _quat_to_rot(q1[g_v]) @ np.transpose(_quat_to_rot(q0[g_v]), (0, 2, 1))
            ps = np.einsum("pji,pj->pi", R01, pd - m1[g_v]) + m0[g_v]
            feeds = {
                "3d_all": (m0.astype(np.float64), m1.astype(np.float64), np.arange(key.count) % train.count),
                "3d_visible": (ps, pd, c_v),
                "ray_visible": (ps, _ray_foot(train, c_v, u_v, ps), c_v),
            }
            if cfg.lift.anchor == "previous":
                us, _z = _project(train, c_v, ps)
                ds_, okd = _lookup(D0, c_v, us)
                keep = okd & (ds_ > 0)
                feeds["2d_true_depth"] = (
                    _back_project(train, c_v[keep], us[keep], ds_[keep]),
                    _back_project(train, c_v[keep], u_v[keep], ds_[keep]),
                    c_v[keep],
                )
            for rung in rungs:
                if rung in ("codec_gop", "photo_gop"):
                    g = g_gop if rung == "codec_gop" else g_photo_gop
                    start_err, start_psnr = err(key.means_numpy(), t, moving), static_psnr[t]
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        st = up[rung].step(g, motions[t])
                else:
                    if (
                        rung not in feeds
                        and rung not in ("codec", "codec_loose") + PHOTO_RUNGS + TRUE_2D_RUNGS + SPLIT_RUNGS
                    ):
                        continue
                    g = state(m0, q0)
                    start_err, start_psnr = err(m0, t, moving), prev_psnr[t]
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        if rung == "photo":  # one frame of the closed loop from t-1's truth and pictures
                            up[rung].set_keyframe(g, images=[m.image for m in motions[t - 1]])
                            st = up[rung].step(g, motions[t])
                        elif rung in ("photo_alone", "photo_truth"):  # the refinement alone, from t-1's or t's truth
                            up[rung].set_keyframe(g, images=[m.image for m in motions[t - 1]])
                            if rung == "photo_truth":
                                g = state(m1, q1)
                            up[rung].refine_photometric(g, motions[t])
                            st = None
                        elif rung == "photo_clean":  # photo_alone on the true states' clean renders
                            up[rung].set_keyframe(g, images=clean(state(m0, q0)))
                            clean_t = clean(truth_t)
                            up[rung].refine_photometric(
                                g, [dataclasses.replace(m, image=im) for m, im in zip(motions[t], clean_t)]
                            )
                            st = None
                        elif rung in ("codec", "codec_loose") + TRUE_2D_RUNGS + SPLIT_RUNGS:
                            if cfg.lift.anchor == "keyframe":  # a one-frame chain: the anchor restarts at t-1's truth
                                up[rung].set_keyframe(g, images=[m.image for m in motions[t - 1]] if pictures else None)
                            mv = motions[t]
                            if rung in TRUE_2D_RUNGS:
                                maps, poses = (I1, A1, D1), (m0, q0, m1, q1)
                                mv = _true_motions(mv, train, maps, poses, fine=rung == "2d_true_fine")
                            elif rung in SPLIT_RUNGS:
                                if rung == "codec_lk":
                                    mv = _lk_motions(mv, motions[t - 1])
                                else:
                                    mv = _split_motions(mv, motions[t - 1], reselect=rung == "codec_split")
                            st = up[rung].step(g, mv)
                        else:
                            ps_, pd_, c_ = feeds[rung]
                            st = up[rung].step_from_correspondences(g, ps_, pd_, c_)
                mg = g.means_numpy()
                e_mov = err(mg, t, moving)
                seen_start = err(key.means_numpy() if rung in ("codec_gop", "photo_gop") else m0, t, mseen)
                rows[rung].append(
                    {
                        "frame": t,
                        "share": 1.0 - e_mov / start_err if start_err > 1e-12 else None,
                        "share_seen": 1.0 - err(mg, t, mseen) / seen_start if seen_start > 1e-12 else None,
                        "moving_err_mm": 1e3 * e_mov,
                        "drift_mm": 1e3 * err(mg, t, static),
                        "dpsnr": psnr(g, t) - start_psnr,
                        "correspondences": int(st.correspondences) if st is not None else 0,
                        "moving_voxels": list(st.moving_voxels) if st is not None else [],
                    }
                )
            say(f"  frame {t}: " + " ".join(f"{r} {rows[r][-1]['share']:.2f}" for r in rungs if rows[r]))
        summary = {}
        for r in RUNGS:
            if not rows[r]:
                continue
            sh = [x["share"] for x in rows[r] if x["share"] is not None]
            shs = [x["share_seen"] for x in rows[r] if x["share_seen"] is not None]
            summary[r] = {
                "share_mean": float(np.mean(sh)) if sh else None,
                "share_seen_mean": float(np.mean(shs)) if shs else None,
                "share_last": rows[r][-1]["share"],
                "dpsnr_mean": float(np.mean([x["dpsnr"] for x in rows[r]])),
                "dpsnr_last": rows[r][-1]["dpsnr"],
                "drift_mm_last": rows[r][-1]["drift_mm"],
            }
        out_cfgs[label] = {
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
            "rows": rows,
            "summary": summary,
        }
    info = run_info(device)
    return {
        "scene": scene,
        "frames": frames,
        "train_cameras": int(train.count),
        "gaussians": int(key.count),
        **{k: info[k] for k in ("device", "card", "versions", "commit")},
        "rungs": list(RUNGS),
        "configs": out_cfgs,
        "wall_s": time.perf_counter() - t_start,
        "notes": __doc__.split("\n\n")[1],
    }


def main(argv=None) -> int:
    from codgs_warp.config import UpdateConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--scene", default="tiny", help="a bench scene (tiny, panoptic-like, n3dv-like) or zoo:NAME, a scene of the zoo"
    )
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--configs",
        default="paper-medium|medium|heavy",
        help="'|'-separated list of PRESET[:knob=value[;knob=value]] (values as JSON, e.g. scales=[0.05,0.025])",
    )
    p.add_argument("--rungs", default=",".join(RUNGS), help=f"comma list of {', '.join(RUNGS)}")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rungs = [r.strip() for r in args.rungs.split(",") if r.strip()]
    for r in rungs:
        if r not in RUNGS:
            p.error(f"--rungs: unknown rung {r!r}; choose from {', '.join(RUNGS)}")
    try:
        configs = {spec: UpdateConfig.from_spec(spec) for spec in args.configs.split("|")}
    except ValueError as e:
        p.error(f"--configs: {e}")
    out = run_ladder(args.scene, configs, frames=args.frames, device=args.device, rungs=rungs)
    path = args.json or f"loss_ladder_{args.scene.replace(':', '_')}.json"
    with open(path, "w") as f:
        json.dump(out, f, indent=1, default=lambda o: None)
    for label, c in out["configs"].items():
        print(f"\n{args.scene}: {label}")
        print(f"{'rung':16s} {'share':>6s} {'seen':>6s} {'last':>6s} {'dPSNR':>7s} {'last':>7s} {'drift mm':>8s}")
        for r, s in c["summary"].items():
            f = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
            print(
                f"{r:16s} {f(s['share_mean'], '6.2f')} {f(s['share_seen_mean'], '6.2f')} {f(s['share_last'], '6.2f')} "
                f"{f(s['dpsnr_mean'], '+7.2f')} {f(s['dpsnr_last'], '+7.2f')} {f(s['drift_mm_last'], '8.2f')}"
            )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
