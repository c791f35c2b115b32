"""NumPy reference twin of the photometric tracker (kernels/track.py, codgs_warp/track.py): one P-frame in float64.

Plain loops, no attempt at speed; tests/test_track.py compares the Warp tracker against it on fresh inputs. The twin
reads the tracker's keyframe products (its samples sorted by voxel, its voxels' centroids and Gaussians) and
recomputes everything per frame from the pictures: the levels' luminance and gradient, the noise, the codec fit,
the start candidates, the occlusion test, the eigen-truncated Levenberg-Marquardt steps (np.linalg.eigh), the guard
and the moved Gaussians. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math

import numpy as np
from reference_motion import quat_from_rotation_reference, quat_multiply_reference, rotation_from_quat_reference
from reference_photo import (
    HIST_BINS,
    HIST_MAX,
    SIGMA_FLOOR,
    _bilinear,
    _huber,
    _inside,
    _project,
    _rodrigues,
    blur_luminance_reference,
    blur_tent_reference,
    luminance_gradient_reference,
)

NOISE_SUBSAMPLE = 4


def level_pictures_reference(img, blur):
    """uint8 [C,H,W,3] -> [(lum, grad)] per level (float32 as the device stores them): the 3 x 3 binomial blur, then
    the level's tent blur of ``blur[l]`` pixels (0: none), and the Sobel gradient [C,H,W,2]."""
    base = blur_luminance_reference(img).astype(np.float32)
    out = []
    for b in blur:
        lum = base
        if b:
            lum = blur_tent_reference(blur_tent_reference(base.astype(np.float64), b, 0), b, 1).astype(np.float32)
        out.append((lum, luminance_gradient_reference(lum.astype(np.float64)).astype(np.float32)))
    return out


def _residual(X, cam, ref, lum, Ks, V, W, H, near):
    """(r, u) of one sample at world point X (r None where it is outside the image or before the near plane)."""
    u, z, _ = _project(Ks[cam], V[cam], X)
    if u is None or z <= near or not _inside(u, W, H):
        return None, None
    return float(_bilinear(lum.astype(np.float64), cam, u)) - ref, u


def voxel_system_reference(S, v, R, t, c, level, pics, rig, huber, lever, jac, visible=None):
    """(A [6,6], g [6], cost, n, sq) of voxel v's samples at (R, t) about c (``jac`` False: A and g zero)."""
    Ks, V, W, H, near, ok = rig
    lum, grad = pics[level]
    A, g = np.zeros((6, 6)), np.zeros(6)
    cost = n = sq = 0.0
    for p in range(S["start"][v], S["start"][v + 1]):
        cam = S["cam"][p]
        if not ok[cam] or (visible is not None and not visible[p]):
            continue
        X = c + t + R @ (S["point"][p] - c)
        r, u = _residual(X, cam, float(S["ref"][level, p]), lum, Ks, V, W, H, near)
        if r is None:
            continue
        cost += _huber(r, huber)
        n += 1.0
        sq += r * r
        if jac:
            Xc = V[cam][:3, :3] @ X + V[cam][:3, 3]
            z, K = Xc[2], Ks[cam]
            gi = _bilinear(grad.astype(np.float64), cam, u)
            du = np.array([K[0, 0] / z, 0.0, -K[0, 0] * Xc[0] / z**2])
            dv = np.array([0.0, K[1, 1] / z, -K[1, 1] * Xc[1] / z**2])
            jd = V[cam][:3, :3].T @ (gi[0] * du + gi[1] * dv)
            J = np.concatenate([jd, np.cross(X - (c + t), jd) / lever])
            w = 1.0 if abs(r) <= huber else huber / abs(r)
            A += w * np.outer(J, J)
            g += w * J * r
    return A, g, cost, n, sq


def noise_reference(S, vox_still, pics, rig):
    """The noise sigma: 1.4826 x the median |r| at the keyframe pose of every NOISE_SUBSAMPLE-th sample of a still
    voxel (of every sample when fewer than 256 are), on the finest level, from the 512-bin histogram."""
    Ks, V, W, H, near, ok = rig
    lum = pics[-1][0]
    hs, ha = np.zeros(HIST_BINS, int), np.zeros(HIST_BINS, int)
    for p in range(0, len(S["cam"]), NOISE_SUBSAMPLE):
        if not ok[S["cam"][p]]:
            continue
        r, _ = _residual(S["point"][p], S["cam"][p], float(S["ref"][-1, p]), lum, Ks, V, W, H, near)
        if r is None:
            continue
        b = min(int(abs(r) / HIST_MAX * HIST_BINS), HIST_BINS - 1)
        ha[b] += 1
        hs[b] += int(vox_still[S["vid"][p]] != 0)
    h = hs if hs.sum() >= 256 else ha
    if h.sum() == 0:
        return SIGMA_FLOOR
    found = int(np.searchsorted(np.cumsum(h), (h.sum() + 1) // 2))
    return max(1.4826 * (found + 0.5) * HIST_MAX / HIST_BINS, SIGMA_FLOOR)


def codec_fit_reference(vox, key_means, key_quats, means, quats):
    """Per voxel: (R, t, still) of the codec fit (mean displacement, normalised sign-aligned mean quaternion)."""
    Vn = len(vox["center"])
    R, t, still = np.tile(np.eye(3), (Vn, 1, 1)), np.zeros((Vn, 3)), np.ones(Vn, int)
    for v in range(Vn):
        gs = vox["gorder"][vox["gstart"][v] : vox["gstart"][v + 1]]
        q, d = np.zeros(4), np.zeros(3)
        for gi in gs:
            if np.any(means[gi] != key_means[gi]) or quats[gi, 0] != key_quats[gi, 0]:
                still[v] = 0
            d += means[gi].astype(np.float64) - key_means[gi]
            Rg = rotation_from_quat_reference(quats[gi]) @ rotation_from_quat_reference(key_quats[gi]).T
            qg = quat_from_rotation_reference(Rg)
            q += -qg if qg @ q < 0 else qg
        if len(gs) and not still[v]:
            R[v], t[v] = rotation_from_quat_reference(q / np.linalg.norm(q)), d / len(gs)
    return R, t, still


def truncated_step_reference(A, g, damping, weak):
    """-sum u_i (u_i . g) / (l_i + damping mean(l)) over the eigenpairs with l_i > weak max(l)."""
    lam, U = np.linalg.eigh(A)
    if lam.max() <= 0:
        return np.zeros(6)
    mu = damping * lam.sum() / 6.0
    keep = lam > weak * lam.max()
    return -(U[:, keep] * ((U[:, keep].T @ g) / (lam[keep] + mu))).sum(axis=1)


def solve_reference(S, v, R, t, c, level, pics, rig, cfg, sigma, lever, visible):
    """The Levenberg-Marquardt loop of one voxel at one level (kernels/track.py track_solve_update, one iteration a
    launch)."""
    huber = cfg.track.huber * sigma
    A, g, cost, n, _ = voxel_system_reference(S, v, R, t, c, level, pics, rig, huber, lever, True, visible)
    lm, rejected = 1.0e-3, 0
    for _ in range(cfg.track.iterations):
        if n <= 0 or cost <= cfg.track.quiet * 0.5 * sigma**2 * n or rejected >= 2:
            break
        x = truncated_step_reference(A, g, lm, cfg.track.weak)
        ed, ew = x[:3], x[3:] / lever
        if np.linalg.norm(ed) > 0.5 * lever:
            ed = ed * 0.5 * lever / np.linalg.norm(ed)
        if np.linalg.norm(ew) > 0.2:
            ew = ew * 0.2 / np.linalg.norm(ew)
        Rn, tn = _rodrigues(ew) @ R, t + ed
        trial = voxel_system_reference(S, v, Rn, tn, c, level, pics, rig, huber, lever, False, visible)[2]
        if trial < cost:
            R, t = Rn, tn
            A, g, cost, n, _ = voxel_system_reference(S, v, R, t, c, level, pics, rig, huber, lever, True, visible)
            lm, rejected = max(lm * 0.3, 1e-6), 0
        else:
            lm, rejected = lm * 10.0, rejected + 1
    return R, t


def _start(S, vox, v, still, Rc, tc, pics, rig, cfg, huber, lever, sigma):
    """(R, t, choice, entered) of voxel v's start (kernels/track.py track_start; ``track_few="guard"``: a voxel with
    too few samples stays put where that beats the codec fit by the noise margin)."""
    if still[v] and cfg.track.hold:
        return np.eye(3), np.zeros(3), 0, False
    R1, t1 = vox["rot_prev"][v], vox["shift_prev"][v]
    Rv, tv = (R1 @ vox["rot_prev2"][v].T @ R1, 2 * t1 - vox["shift_prev2"][v]) if cfg.track.velocity else (R1, t1)
    cands = [(Rv, tv), (Rc[v], tc[v]), (np.eye(3), np.zeros(3))]
    c = vox["center"][v]
    costs = [voxel_system_reference(S, v, R, t, c, -1, pics, rig, huber, lever, False) for R, t in cands]
    if costs[2][3] < cfg.track.min_samples:
        n, m = costs[2][3], cfg.track.margin * sigma**2 * math.sqrt(costs[2][3])
        if cfg.track.few == "guard" and n > 0 and costs[2][2] < costs[1][2] - m:
            return np.eye(3), np.zeros(3), 0, False
        return Rc[v], tc[v], 1, False
    best = 0 if costs[0][2] < costs[1][2] else 1
    if costs[2][2] < min(costs[0][2], costs[1][2]):
        best = 2
    return cands[best][0], cands[best][1], 2, True


def track_frame_reference(S, vox, key_means, key_quats, means, quats, pics, rig, cfg, lever, depth=None, donor=None):
    """One P-frame of the tracker. ``S``: the tracker's samples (numpy: point, ref [L,P], cam, vid, start); ``vox``:
    its voxels (center, gstart, gorder, rot_prev, shift_prev, rot_prev2, shift_prev2); ``pics``: per level (lum,
    grad); ``rig``: (Ks, viewmats, W, H, near, camera_ok); ``depth``: [C,Hd,Wd] depth render at the start pose (None:
    no occlusion test); ``donor``: [V] the voxel each voxel without samples follows (``track_unseen="follow"``; -1:
    none). Returns dict(rot, shift, choice, sigma, means, quats)."""
    Ks, Vm, W, H, near, ok = rig
    Rc, tc, still = codec_fit_reference(vox, key_means, key_quats, means, quats)
    sigma = noise_reference(S, still, pics, rig)
    huber = cfg.track.huber * sigma
    Vn = len(vox["center"])
    R, t, choice, enter = np.tile(np.eye(3), (Vn, 1, 1)), np.zeros((Vn, 3)), np.zeros(Vn, int), np.zeros(Vn, bool)
    for v in range(Vn):
        R[v], t[v], choice[v], enter[v] = _start(S, vox, v, still, Rc, tc, pics, rig, cfg, huber, lever, sigma)
    visible = None
    if depth is not None:
        visible = np.zeros(len(S["cam"]), bool)
        for p in range(len(S["cam"])):
            v, cam = S["vid"][p], S["cam"][p]
            if not enter[v]:
                continue
            X = vox["center"][v] + t[v] + R[v] @ (S["point"][p] - vox["center"][v])
            u, z, _ = _project(Ks[cam], Vm[cam], X)
            if u is None or z <= near:
                continue
            Hd, Wd = depth.shape[1:]
            dx = int(np.clip(math.floor(u[0] * Wd / W), 0, Wd - 1))
            dy = int(np.clip(math.floor(u[1] * Hd / H), 0, Hd - 1))
            D = float(depth[cam, dy, dx])
            visible[p] = not (D > 0 and z > D * (1 + cfg.track.occlusion_tol))
    for v in np.nonzero(enter)[0]:
        for level in range(len(pics)):
            R[v], t[v] = solve_reference(
                S, v, R[v], t[v], vox["center"][v], level, pics, rig, cfg, sigma, lever, visible
            )
        c = vox["center"][v]
        cf = voxel_system_reference(S, v, R[v], t[v], c, -1, pics, rig, huber, lever, False, visible)[2]
        _, _, ci, n, _ = voxel_system_reference(
            S, v, np.eye(3), np.zeros(3), c, -1, pics, rig, huber, lever, False, visible
        )
        cc = voxel_system_reference(S, v, Rc[v], tc[v], c, -1, pics, rig, huber, lever, False, visible)[2]
        spo = max(1.0, cfg.photo.correlation_px / cfg.track.stride**2)
        m = sigma**2 * (cfg.track.margin * math.sqrt(n) + 3.0 * spo)
        dof = n / spo - 6.0
        mt = max(m, cfg.track.f * 6.0 * cf / max(dof, 1e-9)) if dof >= 1.0 else math.inf
        if n > 0 and cf < ci - mt and (not cfg.track.beat_codec or cf < cc - mt):
            continue
        if n > 0 and ci < cc - m:
            R[v], t[v], choice[v] = np.eye(3), np.zeros(3), 0
        else:
            R[v], t[v], choice[v] = Rc[v], tc[v], 1
    if cfg.track.unseen == "follow" and donor is not None:
        _follow(donor, still, R, t, choice, vox["center"], cfg.track.hold)
    stay = np.zeros(len(key_means), np.int32)
    if cfg.track.attribution:
        for v in np.nonzero(choice == 2)[0]:
            _attribute(S, v, R[v], t[v], vox["center"][v], pics, rig, huber, visible, stay)
    return dict(rot=R, shift=t, choice=choice, sigma=sigma, still=still, stay=stay, codec=(Rc, tc))


def _follow(donor, still, R, t, choice, center, hold):
    """Every voxel without samples (``donor`` >= 0) takes its donor's choice: staying put, the codec fit, or the
    donor's rigid motion about the donor's centre (kernels/track.py track_follow); in place."""
    for v, d in enumerate(donor):
        if d < 0 or (hold and still[v]):
            continue
        if choice[d] == 0:
            R[v], t[v], choice[v] = np.eye(3), np.zeros(3), 0
        elif choice[d] == 2:
            R[v] = R[d]
            t[v] = center[d] + t[d] + R[d] @ (center[v] - center[d]) - center[v]
            choice[v] = 2


def unseen_donors_reference(cells, centers, counts):
    """Brute force of codgs_warp/track.py unseen_donors: per voxel without samples, the nearest (centroid distance,
    then the lower id) voxel with samples whose cell is one of its 26 neighbours; -1 otherwise."""
    V = len(counts)
    out = np.full(V, -1, np.int32)
    for v in range(V):
        if counts[v] > 0:
            continue
        best = (math.inf, -1)
        for u in range(V):
            step = np.abs(np.asarray(cells[u]) - np.asarray(cells[v])).max()
            if counts[u] == 0 or step != 1:
                continue
            best = min(best, (float(np.linalg.norm(np.asarray(centers[u]) - np.asarray(centers[v]))), u))
        out[v] = best[1]
    return out


def _attribute(S, v, R, t, c, pics, rig, huber, visible, stay):
    """Per Gaussian of tracked voxel v: stays put (stay = 1) where its own samples, usable at both poses, cost no
    more at the keyframe pose than at the tracked one."""
    Ks, Vm, W, H, near, ok = rig
    lum = pics[-1][0]
    costs = {}
    for p in range(S["start"][v], S["start"][v + 1]):
        cam = S["cam"][p]
        if not ok[cam] or (visible is not None and not visible[p]):
            continue
        ref = float(S["ref"][-1, p])
        ra, _ = _residual(c + t + R @ (S["point"][p] - c), cam, ref, lum, Ks, Vm, W, H, near)
        rb, _ = _residual(S["point"][p], cam, ref, lum, Ks, Vm, W, H, near)
        if ra is None or rb is None:
            continue
        a = costs.setdefault(int(S["gid"][p]), [0.0, 0.0])
        a[0] += _huber(ra, huber)
        a[1] += _huber(rb, huber)
    for g, (ct, ci) in costs.items():
        if ci <= ct:
            stay[g] = 1


def apply_reference(gauss_vid, rot, shift, center, choice, key_means, key_quats, means, quats, stay, codec=None):
    """The Gaussians moved by their voxel's choice (0, or ``stay``: the keyframe pose; 1: as given; 2: the voxel's
    transform of the keyframe pose, or with ``codec`` = (R_c, t_c) per voxel, R R_c^T of the given pose)."""
    m, q = means.astype(np.float64).copy(), quats.astype(np.float64).copy()
    for gi, v in enumerate(gauss_vid):
        if v < 0 or choice[v] == 1:
            continue
        if choice[v] == 0 or stay[gi]:
            m[gi], q[gi] = key_means[gi], key_quats[gi]
            continue
        R, base, qb = rot[v], key_means[gi], key_quats[gi].astype(np.float64)
        if codec is not None:  # compose: (R_c, t_c) the codec's voxel fit, applied to the codec pose
            Rc, tc = codec
            R, base, qb = rot[v] @ Rc[v].T, means[gi].astype(np.float64) - tc[v], quats[gi].astype(np.float64)
        m[gi] = center[v] + shift[v] + R @ (base - center[v])
        qn = quat_multiply_reference(quat_from_rotation_reference(R), qb)
        q[gi] = qn / np.linalg.norm(qn)
    return m, q


def chunk_table_reference(start, chunk):
    """(chunk_voxel, chunk_begin) of the per-voxel segments ``start`` [V + 1] cut into chunks of ``chunk`` samples,
    by a plain loop (kernels/track.py ``TrackSamples.chunk_voxel`` / ``chunk_begin``)."""
    voxel, begin = [], []
    for v in range(len(start) - 1):
        for b in range(int(start[v]), int(start[v + 1]), chunk):
            voxel.append(v)
            begin.append(b)
    return np.array(voxel, np.int64), np.array(begin, np.int64)


def fixed_sums_reference(acc, lever, poses=None):
    """The float64 values of the fixed-point sums ``acc`` [V, 2 x 30] (kernels/track.py ``TrackVoxels.sums``,
    kernels/fixed_point.py words): [V, 30] of a Jacobian pass (J^T W J upper triangle row by row, unit lever^-2;
    J^T W r, unit lever^-1; cost, samples, squares) or, ``poses`` = 3, [V, 9] of a three-pose pass (unit 1)."""
    acc = np.asarray(acc)
    x = (acc[:, 0::2].astype(np.float64) + acc[:, 1::2].astype(np.float64) / 2.0**32) / 2.0**24
    if poses is not None:
        return x[:, : 3 * poses]
    unit = np.concatenate([np.full(21, lever**-2.0), np.full(6, 1.0 / lever), np.ones(3)])
    return x * unit
