"""NumPy reference twins of the motion-update kernels (kernels/lift.py, voxel_hash.py, kabsch.py, update.py).

Written as the plain per-element loops of the paper's equations, in float64, with no attempt at speed; the tests
compare the Warp kernels against them on fresh random inputs. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math

import numpy as np

KEY_BIAS = 1 << 20


# ----------------------------------------------------------------------------------------------- lift (Eq. 2-4)
def block_sample_offsets(w: int, h: int, samples_per_axis: int) -> list[tuple[float, float]]:
    """Offsets (pixels) of a block's samples from its centre: n x n cell centres, or every pixel (n = 0)."""
    nx, ny = (w, h) if samples_per_axis == 0 else (samples_per_axis, samples_per_axis)
    out = []
    for j in range(nx * ny):
        kx, ky = j % nx, j // nx
        out.append(((kx + 0.5) * w / nx - 0.5 * w, (ky + 0.5) * h / ny - 0.5 * h))
    return out


def lift_reference(
    dst, src, size, cam, samples_per_axis, Ks, c2w, depth, alpha, alpha_threshold, tau_mot, width, height
):
    """Per block, per sample: (p_s, p_d, camera, kept) in slot order (block, sample).

    dst/src float [B,2] pixels, size int [B,2], cam int [B], Ks [C,3,3], c2w [C,4,4], depth/alpha [C,Hd,Wd],
    tau_mot metres; full-resolution image ``width`` x ``height``. Returns ps [P,3], pd [P,3], cam [P], kept [P] bool.
    """
    Hd, Wd = depth.shape[1], depth.shape[2]
    sx, sy = Wd / width, Hd / height
    ps_all, pd_all, cam_all, kept_all = [], [], [], []
    for b in range(len(dst)):
        c = int(cam[b])
        Kinv = np.linalg.inv(Ks[c])
        Rc, tc = c2w[c][:3, :3], c2w[c][:3, 3]
        mv = np.asarray(src[b], np.float64) - np.asarray(dst[b], np.float64)
        for ox, oy in block_sample_offsets(int(size[b][0]), int(size[b][1]), samples_per_axis):
            ud = np.array([float(dst[b][0]) + ox, float(dst[b][1]) + oy])
            us = ud + mv
            ps = pd = np.zeros(3)
            ok = False
            ix, iy = math.floor(us[0] * sx), math.floor(us[1] * sy)
            if 0 <= ix < Wd and 0 <= iy < Hd:
                d = float(depth[c, iy, ix])
                if d > 0 and alpha[c, iy, ix] >= alpha_threshold:
                    ps = Rc @ (d * (Kinv @ np.array([us[0], us[1], 1.0]))) + tc  # Eq. 2 at the source pixel
                    pd = Rc @ (d * (Kinv @ np.array([ud[0], ud[1], 1.0]))) + tc  # same depth at the destination (Eq. 4)
                    ok = np.linalg.norm(pd - ps) <= tau_mot
            ps_all.append(ps)
            pd_all.append(pd)
            cam_all.append(c)
            kept_all.append(ok)
    n = len(ps_all)
    return (
        np.asarray(ps_all, np.float64).reshape(n, 3),
        np.asarray(pd_all, np.float64).reshape(n, 3),
        np.asarray(cam_all, np.int32),
        np.asarray(kept_all, bool),
    )


# ----------------------------------------------------------------------------------------------- voxels (Eq. 6 inputs)
def voxel_cell_reference(p, origin, s):
    """Cell index (tuple of ints) of point p relative to the grid origin (a multiple of s)."""
    return tuple(int(math.floor((float(p[k]) - float(origin[k])) / s)) for k in range(3))


def accumulate_reference(ps, pd, cam, kept, origin, s):
    """Voxels of one scale: dict cell -> {count, cams (set), center, sum_a, sum_b, sum_ab, sum_aa, sum_bb, members}.

    Moments are relative to the voxel centre; ``members`` lists the correspondence indices."""
    vox = {}
    for i in range(len(ps)):
        if not kept[i]:
            continue
        cell = voxel_cell_reference(pd[i], origin, s)
        if cell not in vox:
            center = np.asarray(origin, np.float64) + (np.asarray(cell, np.float64) + 0.5) * s
            vox[cell] = dict(
                count=0,
                cams=set(),
                center=center,
                sum_a=np.zeros(3),
                sum_b=np.zeros(3),
                sum_ab=np.zeros((3, 3)),
                sum_aa=0.0,
                sum_bb=0.0,
                members=[],
            )
        v = vox[cell]
        a = ps[i] - v["center"]
        b = pd[i] - v["center"]
        v["count"] += 1
        v["cams"].add(int(cam[i]))
        v["sum_a"] += a
        v["sum_b"] += b
        v["sum_ab"] += np.outer(a, b)
        v["sum_aa"] += a @ a
        v["sum_bb"] += b @ b
        v["members"].append(i)
    return vox


# ----------------------------------------------------------------------------------------------- Kabsch (Eq. 5-10)
def kabsch_reference(src, dst):
    """Textbook Kabsch with float64 ``np.linalg.svd``: R = V diag(1, 1, det(V U^T)) U^T, t = mean_d - R mean_s.
    Fewer than three points: translation only."""
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if len(src) == 0:
        return np.eye(3), np.zeros(3)
    ms, md = src.mean(0), dst.mean(0)
    if len(src) < 3:
        return np.eye(3), md - ms
    H = (src - ms).T @ (dst - md)
    U, _, Vt = np.linalg.svd(H)
    V = Vt.T
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(V @ U.T)) or 1.0])
    R = V @ D @ U.T
    return R, md - R @ ms


def chi2_threshold_reference(p_false, dof):
    """Wilson-Hilferty chi-square upper quantile (same approximation as codgs_warp.config)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(1.0 - p_false)
    return dof * (1.0 - 2.0 / (9.0 * dof) + z * math.sqrt(2.0 / (9.0 * dof))) ** 3


def solve_voxel_reference(v, ps, pd, floor, consensus, significance, samples_per_obs, tau_in):
    """One voxel: R, t_rel (relative to the centre), rho, eta, valid (0/1/2), n_cams, from its member points.

    Eq. 7 by :func:`kabsch_reference` on the centre-relative points; rho and eta directly from the residuals
    (Eq. 10); validity Eq. 9; significance: the voxel is static (identity, valid = 1) unless
    sum|a-b|^2 - sum r^2 > chi2(p, dof) * sum r^2 / max(3n - dof, 1) * samples_per_obs."""
    idx = v["members"]
    a = ps[idx] - v["center"]
    b = pd[idx] - v["center"]
    n = len(idx)
    R, t = kabsch_reference(a, b)
    r2 = np.sum((a @ R.T + t - b) ** 2, axis=1)
    rho = math.sqrt(r2.mean())
    valid = 0
    if n >= floor and len(v["cams"]) >= consensus:
        valid = 2
        if significance is not None:
            dof = 6 if n >= 3 else 3
            ss0 = float(np.sum((a - b) ** 2))
            ss1 = float(r2.sum())
            sigma2 = ss1 / max(3 * n - dof, 1)
            if not (ss0 - ss1 > chi2_threshold_reference(significance, dof) * sigma2 * samples_per_obs and ss0 > 0):
                valid = 1
                R, t = np.eye(3), np.zeros(3)
                r2 = np.sum((a - b) ** 2, axis=1)
                rho = math.sqrt(r2.mean())
    eta = float(np.mean(np.sqrt(r2) < tau_in))
    return dict(R=R, t=t, rho=rho, eta=eta, valid=valid, n_cams=len(v["cams"]), count=n)


def _skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rodrigues(w):
    th = np.linalg.norm(w)
    K = _skew(w)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + K * (np.sin(th) / th) + K @ K * ((1 - np.cos(th)) / th**2)


def solve_voxel_ray_reference(
    v, ps, pd, cam, cam_centers, eps, floor, consensus, significance, samples_per_obs, tau_in
):
    """The ray fit of one voxel (kernels/kabsch.py): minimise sum |P_i (R a_i + t - b_i)|^2, P_i = I - (1-eps) r r^T,
    linearised at R = I (x = (omega, t), J_i = [-[a_i]x, I]), solved with np.linalg.solve; R = exp([omega]x).
    rho, eta and the significance test on the ray-projected residuals (2 dof per correspondence)."""
    idx = v["members"]
    n = len(idx)
    A = np.zeros((6, 6))
    y = np.zeros(6)
    c0 = 0.0
    Ps, As, Bs = [], [], []
    for i in idx:
        a = ps[i] - v["center"]
        b = pd[i] - v["center"]
        r = pd[i] - cam_centers[cam[i]]
        r = r / np.linalg.norm(r)
        P = np.eye(3) - (1 - eps) * np.outer(r, r)
        J = np.c_[-_skew(a), np.eye(3)]
        A += J.T @ P @ J
        y += J.T @ P @ (b - a)
        c0 += (b - a) @ P @ (b - a)
        Ps.append(P)
        As.append(a)
        Bs.append(b)
    if n >= 3:
        reg = np.diag(np.r_[np.full(3, 1e-12 * np.trace(A[:3, :3])), np.full(3, 1e-12 * np.trace(A[3:, 3:]))])
        x = np.linalg.solve(A + reg, y)
        R, t = rodrigues(x[:3]), x[3:]
    else:
        x = np.r_[np.zeros(3), np.linalg.solve(A[3:, 3:], y[3:])]
        R, t = np.eye(3), x[3:]
    res = [P @ (R @ a + t - b) for P, a, b in zip(Ps, As, Bs)]
    ss1_lin = max(c0 - 2 * x @ y + x @ A @ x, 0.0)  # what the kernel's closed form gives (linearised residual)
    rho = math.sqrt(ss1_lin / n)
    valid = 0
    if n >= floor and len(v["cams"]) >= consensus:
        valid = 2
        if significance is not None:
            dof = 6 if n >= 3 else 3
            sigma2 = ss1_lin / max(2 * n - dof, 1)
            if not (c0 - ss1_lin > chi2_threshold_reference(significance, dof) * sigma2 * samples_per_obs and c0 > 0):
                valid = 1
                R, t = np.eye(3), np.zeros(3)
                res = [P @ (a - b) for P, a, b in zip(Ps, As, Bs)]
                rho = math.sqrt(c0 / n)
    eta = float(np.mean([np.linalg.norm(r) < tau_in for r in res]))
    return dict(R=R, t=t, rho=rho, eta=eta, valid=valid, n_cams=len(v["cams"]), count=n)


# ----------------------------------------------------------------------------------------------- update (Eq. 11-12)
def quat_from_rotation_reference(R):
    """(w, x, y, z), w >= 0, of a rotation matrix: the eigenvector of Horn's symmetric 4x4 matrix."""
    R = np.asarray(R, np.float64)
    K = (
        np.array(
            [
                [R[0, 0] + R[1, 1] + R[2, 2], R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]],
                [R[2, 1] - R[1, 2], R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]],
                [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], R[1, 1] - R[0, 0] - R[2, 2], R[1, 2] + R[2, 1]],
                [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], R[2, 2] - R[0, 0] - R[1, 1]],
            ]
        )
        / 3.0
    )
    w, vecs = np.linalg.eigh(K)
    q = vecs[:, np.argmax(w)]
    return q * (1.0 if q[0] >= 0 else -1.0)


def quat_multiply_reference(a, b):
    """Hamilton product a (x) b, (w, x, y, z)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def rotation_from_quat_reference(q):
    """Rotation matrix of a (w, x, y, z) quaternion."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def select_and_apply_reference(means, quats, scales, origins, fields, rule):
    """Per Gaussian: valid scales, rule (ties to the finer scale), g' = c + t + R (g - c), q' = q(R) q.

    ``fields[s]``: dict cell -> solved voxel (with ``center``). Returns (means', quats', selected)."""
    N = len(means)
    out_m = np.asarray(means, np.float64).copy()
    out_q = np.asarray(quats, np.float64).copy()
    sel = np.full(N, -1, np.int32)
    for i in range(N):
        g = np.asarray(means[i], np.float64)
        best, best_score = -1, 0.0
        for s in range(len(scales)):
            v = fields[s].get(voxel_cell_reference(g, origins[s], scales[s]))
            if v is None or v["valid"] == 0:
                continue
            score = {"ff": 0.0, "fr": -v["rho"], "ir": v["eta"]}[rule]
            if best < 0 or score >= best_score:
                best, best_score = s, score
        sel[i] = best
        if best >= 0:
            v = fields[best].get(voxel_cell_reference(g, origins[best], scales[best]))
            if v["valid"] == 2:
                c = v["center"]
                out_m[i] = c + v["t"] + v["R"] @ (g - c)
                q = quat_multiply_reference(quat_from_rotation_reference(v["R"]), out_q[i])
                out_q[i] = q / np.linalg.norm(q)
    return out_m, out_q, sel


# ----------------------------------------------------------------------------------------------- anchored lift
# (kernels/anchor.py)
UNKNOWN = -1.0e9
CONSISTENT_PX = 0.5


def fill_block_motion_reference(dst, src, size, cam, C, H, W):
    """Per-pixel vector (src - dst) of the block covering each pixel, and the covered mask ([C,H,W,2], [C,H,W] bool).
    A block spans the pixels x0 .. x0 + w - 1 with x0 = floor(dst_x - w/2 + 0.5) (likewise y); later blocks win."""
    mv = np.zeros((C, H, W, 2))
    cov = np.zeros((C, H, W), bool)
    for b in range(len(dst)):
        w, h = int(size[b][0]), int(size[b][1])
        x0 = math.floor(float(dst[b][0]) - 0.5 * w + 0.5)
        y0 = math.floor(float(dst[b][1]) - 0.5 * h + 0.5)
        for yy in range(y0, y0 + h):
            for xx in range(x0, x0 + w):
                if 0 <= yy < H and 0 <= xx < W:
                    mv[cam[b], yy, xx] = np.asarray(src[b], np.float64) - np.asarray(dst[b], np.float64)
                    cov[cam[b], yy, xx] = True
    return mv, cov


def sample_origin_reference(origin, c, s):
    """The origin map of camera c at continuous pixel s: bilinear between the four surrounding pixel centres when all
    are known and keep their unit spacing within CONSISTENT_PX, else the nearest pixel's origin + (s - its centre)."""
    H, W = origin.shape[1], origin.shape[2]
    if not (0.0 <= s[0] < W and 0.0 <= s[1] < H):
        return None
    fx, fy = s[0] - 0.5, s[1] - 0.5
    x0, y0 = math.floor(fx), math.floor(fy)
    ax, ay = fx - x0, fy - y0
    if x0 >= 0 and y0 >= 0 and x0 + 1 < W and y0 + 1 < H:
        o = [origin[c, y0, x0], origin[c, y0, x0 + 1], origin[c, y0 + 1, x0], origin[c, y0 + 1, x0 + 1]]
        if all(v[0] > UNKNOWN * 0.5 for v in o):
            e = max(
                np.linalg.norm(o[1] - o[0] - [1, 0]),
                np.linalg.norm(o[2] - o[0] - [0, 1]),
                np.linalg.norm(o[3] - o[0] - [1, 1]),
            )
            if e <= CONSISTENT_PX:
                return (o[0] * (1 - ax) + o[1] * ax) * (1 - ay) + (o[2] * (1 - ax) + o[3] * ax) * ay
    nx, ny = math.floor(s[0]), math.floor(s[1])
    v = origin[c, ny, nx]
    if v[0] <= UNKNOWN * 0.5:
        return None
    return v + (np.asarray(s, np.float64) - [nx + 0.5, ny + 0.5])


def chain_origin_reference(origin_prev, pixel_mv, covered):
    """O_t(u) = O_{t-1}(u + mv(u)) per pixel (UNKNOWN where uncovered or lost): [C,H,W,2] float64."""
    C, H, W = covered.shape
    out = np.full((C, H, W, 2), UNKNOWN)
    for c in range(C):
        for y in range(H):
            for x in range(W):
                if covered[c, y, x]:
                    o = sample_origin_reference(origin_prev, c, np.array([x + 0.5, y + 0.5]) + pixel_mv[c, y, x])
                    if o is not None:
                        out[c, y, x] = o
    return out


def lift_anchored_reference(
    dst,
    src,
    size,
    cam,
    samples_per_axis,
    origin,
    key_depth,
    key_alpha,
    key_id,
    alpha_threshold,
    Ks,
    c2w,
    key_means,
    key_quats,
    means,
    quats,
    tau_mot,
    width,
    height,
):
    """Per block, per sample (slot order): (p_s, p_d, camera, kept, still, owner mean, home) of the anchored lift
    (kernels/anchor.py)."""
    Hd, Wd = key_depth.shape[1], key_depth.shape[2]
    sx, sy = Wd / width, Hd / height
    H, W = origin.shape[1], origin.shape[2]
    out = []
    for b in range(len(dst)):
        c = int(cam[b])
        Kinv = np.linalg.inv(Ks[c])
        Rc, C = c2w[c][:3, :3], c2w[c][:3, 3]
        still = bool(np.all(np.asarray(src[b]) == np.asarray(dst[b])))  # the block's vector of frame t is zero
        for ox, oy in block_sample_offsets(int(size[b][0]), int(size[b][1]), samples_per_axis):
            ud = np.array([float(dst[b][0]) + ox, float(dst[b][1]) + oy])
            ps = pd = owner = np.zeros(3)
            ok = home = False
            ix, iy = math.floor(ud[0]), math.floor(ud[1])
            if 0 <= ix < W and 0 <= iy < H and origin[c, iy, ix][0] > UNKNOWN * 0.5:
                o = np.asarray(origin[c, iy, ix], np.float64) + ud - [ix + 0.5, iy + 0.5]
                home = bool(np.all(np.abs(o - ud) < 1e-3))
                kx, ky = math.floor(o[0] * sx), math.floor(o[1] * sy)
                if 0 <= kx < Wd and 0 <= ky < Hd:
                    d, a, g = float(key_depth[c, ky, kx]), float(key_alpha[c, ky, kx]), int(key_id[c, ky, kx])
                    if d > 0 and a >= alpha_threshold and g >= 0:
                        pk = Rc @ (d * (Kinv @ np.array([o[0], o[1], 1.0]))) + C
                        Rg = rotation_from_quat_reference(quats[g]) @ rotation_from_quat_reference(key_quats[g]).T
                        ps = np.asarray(means[g], np.float64) + Rg @ (pk - np.asarray(key_means[g], np.float64))
                        r = Rc @ (Kinv @ np.array([ud[0], ud[1], 1.0]))
                        r /= np.linalg.norm(r)
                        pd = C + r * np.dot(ps - C, r)
                        ok = np.linalg.norm(pd - ps) <= tau_mot
                        owner = np.asarray(means[g], np.float64)
            out.append((ps, pd, c, ok, still, owner, home))
    return out


def refine_ray_reference(fit, v, ps, pd, cam, cam_centers, eps, robust_k):
    """One Gauss-Newton / IRLS pass of the ray fit of voxel ``v`` around ``fit`` (R, t): weighted normal equations at
    a' = R a + t, Huber weights min(1, k rho / |P (a' - b)|) (k = 0: none); returns the composed (R, t, rho)."""
    A = np.zeros((6, 6))
    y = np.zeros(6)
    c0 = wsum = 0.0
    for i in v["members"]:
        a = fit["R"] @ (ps[i] - v["center"]) + fit["t"]
        b = pd[i] - v["center"]
        r = pd[i] - cam_centers[cam[i]]
        r = r / np.linalg.norm(r)
        P = np.eye(3) - (1 - eps) * np.outer(r, r)
        w = 1.0
        if robust_k > 0:
            res = np.linalg.norm(P @ (b - a))
            lim = robust_k * fit["rho"]
            if res > lim:
                w = lim / res
        J = np.c_[-_skew(a), np.eye(3)]
        A += w * J.T @ P @ J
        y += w * J.T @ P @ (b - a)
        c0 += w * (b - a) @ P @ (b - a)
        wsum += w
    reg = np.diag(np.r_[np.full(3, 1e-12 * np.trace(A[:3, :3])), np.full(3, 1e-12 * np.trace(A[3:, 3:]))])
    x = np.linalg.solve(A + reg, y)
    dR = rodrigues(x[:3])
    ss = max(c0 - 2 * x @ y + x @ A @ x, 0.0)
    return dR @ fit["R"], dR @ fit["t"] + x[3:], math.sqrt(ss / wsum)


# ----------------------------------------------------------------------------------------------- per-Gaussian
# attribution (kernels/attribution.py)
def smooth_block_motion_reference(mv, covered, radius, agree_px):
    """Tent-weighted mean of the 3x3 taps at +-radius whose vector is within agree_px of the pixel's own: [C,H,W,2]."""
    C, H, W = covered.shape
    out = mv.copy()
    for c in range(C):
        for y in range(H):
            for x in range(W):
                if not covered[c, y, x]:
                    continue
                m0 = mv[c, y, x]
                acc, ws = np.zeros(2), 0.0
                for dy in (-radius, 0, radius):
                    for dx in (-radius, 0, radius):
                        xx, yy = x + dx, y + dy
                        if (
                            0 <= xx < W
                            and 0 <= yy < H
                            and covered[c, yy, xx]
                            and np.linalg.norm(mv[c, yy, xx] - m0) <= agree_px
                        ):
                            w = (1 - abs(dx) / (2 * radius)) * (1 - abs(dy) / (2 * radius))
                            acc += w * mv[c, yy, xx]
                            ws += w
                if ws > 0:
                    out[c, y, x] = acc / ws
    return out


def gaussian_votes_reference(gid, kept, still, home, N, fraction):
    """Per Gaussian: observations owned, of them still, home, and the state 0 unseen / 1 still / 2 moving / 3 home
    (moving_frames = 1)."""
    obs = np.zeros(N, int)
    st = np.zeros(N, int)
    hm = np.zeros(N, int)
    for g, k, s, h in zip(gid, kept, still, home):
        if k and g >= 0:
            obs[g] += 1
            st[g] += int(s)
            hm[g] += int(h)
    state = np.where(obs == 0, 0, np.where(hm >= fraction * obs, 3, np.where(st >= fraction * obs, 1, 2)))
    return obs, st, hm, state


def gaussian_corrections_reference(
    pk, pd, cam, gid, kept, key_means, key_quats, means, quats, moved, cam_centers, eps, prior, max_step
):
    """delta_g = (sum P_i + prior I)^-1 sum P_i (p_d - p_s'), p_s' the keyframe point carried by the moved owner;
    clamped."""
    N = len(means)
    A = np.zeros((N, 3, 3))
    b = np.zeros((N, 3))
    for i in range(len(pk)):
        g = gid[i]
        if not kept[i] or g < 0 or not moved[g]:
            continue
        Rg = rotation_from_quat_reference(quats[g]) @ rotation_from_quat_reference(key_quats[g]).T
        ps = np.asarray(means[g], np.float64) + Rg @ (pk[i] - np.asarray(key_means[g], np.float64))
        r = pd[i] - cam_centers[cam[i]]
        r = r / np.linalg.norm(r)
        P = np.eye(3) - (1 - eps) * np.outer(r, r)
        A[g] += P
        b[g] += P @ (pd[i] - ps)
    out = np.asarray(means, np.float64).copy()
    for g in range(N):
        if moved[g] and np.trace(A[g]) > 0:
            d = np.linalg.solve(A[g] + prior * np.eye(3), b[g])
            n = np.linalg.norm(d)
            if n > max_step:
                d *= max_step / n
            out[g] += d
    return out
