"""NumPy reference twins of the photometric-refinement kernels (kernels/photo.py).

Plain per-element loops in float64, no attempt at speed; tests/test_photo.py compares the Warp kernels against them
on fresh random inputs. Quaternions are (w, x, y, z); pixels continuous (pixel (i, j) has centre (j + 0.5, i + 0.5)).
"""

from __future__ import annotations

import math

import numpy as np
from reference_motion import quat_from_rotation_reference, quat_multiply_reference, rotation_from_quat_reference

HIST_BINS = 512
HIST_MAX = 0.25
SIGMA_FLOOR = 1.0e-3


def blur_luminance_reference(img):
    """uint8 [C,H,W,3] -> float [C,H,W] Rec. 601 luminance under the clamped 3x3 binomial blur."""
    C, H, W, _ = img.shape
    lum = (0.299 * img[..., 0].astype(np.float64) + 0.587 * img[..., 1] + 0.114 * img[..., 2]) / 255.0
    out = np.zeros((C, H, W))
    w = (1.0, 2.0, 1.0)
    for c in range(C):
        for y in range(H):
            for x in range(W):
                acc = 0.0
                for j in range(3):
                    for i in range(3):
                        acc += w[j] * w[i] * lum[c, min(max(y + j - 1, 0), H - 1), min(max(x + i - 1, 0), W - 1)]
                out[c, y, x] = acc / 16.0
    return out


def luminance_gradient_reference(lum):
    """[C,H,W] -> [C,H,W,2] Sobel / 8 with clamped edges."""
    C, H, W = lum.shape
    g = np.zeros((C, H, W, 2))
    for c in range(C):
        for y in range(H):
            for x in range(W):
                x0, x1, y0, y1 = max(x - 1, 0), min(x + 1, W - 1), max(y - 1, 0), min(y + 1, H - 1)
                gx = (
                    (lum[c, y0, x1] - lum[c, y0, x0])
                    + 2 * (lum[c, y, x1] - lum[c, y, x0])
                    + (lum[c, y1, x1] - lum[c, y1, x0])
                )
                gy = (
                    (lum[c, y1, x0] - lum[c, y0, x0])
                    + 2 * (lum[c, y1, x] - lum[c, y0, x])
                    + (lum[c, y1, x1] - lum[c, y0, x1])
                )
                g[c, y, x] = (gx / 8.0, gy / 8.0)
    return g


def build_samples_reference(lum, depth, alpha, ids, stride, alpha_threshold, Ks, c2w, gauss_vid, edge_tol=None):
    """Per grid slot (c, j, i): (X_0 [3], ref, gid, vid) or gid = vid = -1. Returns arrays over the slots."""
    C, H, W = lum.shape
    Hd, Wd = depth.shape[1:]
    Hs, Ws = (H + stride - 1) // stride, (W + stride - 1) // stride
    P = C * Hs * Ws
    pts, ref, gid, vid = np.zeros((P, 3)), np.zeros(P), np.full(P, -1), np.full(P, -1)
    for c in range(C):
        Kinv = np.linalg.inv(Ks[c])
        for j in range(Hs):
            for i in range(Ws):
                slot = (c * Hs + j) * Ws + i
                px, py = i * stride, j * stride
                u = np.array([px + 0.5, py + 0.5])
                kx, ky = int(math.floor(u[0] * Wd / W)), int(math.floor(u[1] * Hd / H))
                if not (0 <= kx < Wd and 0 <= ky < Hd):
                    continue
                d, a, g = depth[c, ky, kx], alpha[c, ky, kx], ids[c, ky, kx]
                if d <= 0 or a < alpha_threshold or g < 0 or gauss_vid[g] < 0:
                    continue
                if edge_tol:
                    nb = [
                        (min(max(ky + jj, 0), Hd - 1), min(max(kx + ii, 0), Wd - 1))
                        for jj in (-1, 0, 1)
                        for ii in (-1, 0, 1)
                    ]
                    if any(alpha[c, y, x] < alpha_threshold or abs(depth[c, y, x] - d) > edge_tol * d for y, x in nb):
                        continue  # a silhouette pixel
                ray = Kinv @ np.array([u[0], u[1], 1.0])
                pts[slot] = c2w[c][:3, :3] @ (ray * d) + c2w[c][:3, 3]
                ref[slot] = lum[c, py, px]
                gid[slot] = g
                vid[slot] = gauss_vid[g]
    return pts, ref, gid, vid


def _bilinear(img, c, u):
    H, W = img.shape[1:3]
    fx, fy = u[0] - 0.5, u[1] - 0.5
    x0 = max(min(int(math.floor(fx)), W - 2), 0)
    y0 = max(min(int(math.floor(fy)), H - 2), 0)
    ax, ay = fx - x0, fy - y0
    x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
    return (img[c, y0, x0] * (1 - ax) + img[c, y0, x1] * ax) * (1 - ay) + (
        img[c, y1, x0] * (1 - ax) + img[c, y1, x1] * ax
    ) * ay


def _inside(u, W, H):
    return 1.0 <= u[0] <= W - 1.0 and 1.0 <= u[1] <= H - 1.0


def _project(K, V, X):
    Xc = V[:3, :3] @ X + V[:3, 3]
    z = Xc[2]
    if z <= 0:
        return None, z, Xc
    p = K @ Xc
    return np.array([p[0] / z, p[1] / z]), z, Xc


def _huber(r, s):
    a = abs(r)
    return 0.5 * r * r if a <= s else s * (a - 0.5 * s)


def _rodrigues(w):
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def refine_reference(
    samples,
    gauss_vid,
    V,
    key_means,
    key_quats,
    means,
    quats,
    Ks,
    viewmats,
    width,
    height,
    near,
    lum,
    grad,
    *,
    anchor,
    iterations,
    huber_k,
    prior,
    ray_prior,
    margin,
    f_ratio,
    min_samples,
    max_shift,
    attribute,
    samples_per_obs,
    attribute_keyframe=False,
    damping=1e-2,
    quiet=1.5,
    max_angle=0.2,
):
    """The whole stage without occlusion, coverage or exposure tests (exposure (1, 0)): returns (means, quats, sigma,
    choice [V]) after the refinement of ``means`` / ``quats`` (float64 copies)."""
    pts, ref, gid, vid, cam = samples
    N = means.shape[0]
    means = means.astype(np.float64).copy()
    quats = quats.astype(np.float64).copy()

    def carried(p):
        g = gid[p]
        Rg = rotation_from_quat_reference(quats[g]) @ rotation_from_quat_reference(key_quats[g]).T
        return means[g] + Rg @ (pts[p] - key_means[g])

    def usable(u, z):
        return u is not None and z > near and _inside(u, width, height)

    # voxel centres
    csum, cnt = np.zeros((V, 3)), np.zeros(V, int)
    for g in range(N):
        if gauss_vid[g] >= 0:
            csum[gauss_vid[g]] += means[g] - anchor
            cnt[gauss_vid[g]] += 1
    center = np.array([anchor + csum[v] / cnt[v] if cnt[v] else anchor for v in range(V)])
    rot = [np.eye(3) for _ in range(V)]
    shift = np.zeros((V, 3))
    omega = np.zeros((V, 3))
    active = np.ones(V, bool)
    # noise
    hist, hist_all = np.zeros(HIST_BINS, int), np.zeros(HIST_BINS, int)
    for p in range(len(gid)):
        if gid[p] < 0:
            continue
        c = cam[p]
        u, z, _ = _project(Ks[c], viewmats[c], carried(p))
        if not usable(u, z):
            continue
        r = _bilinear(lum, c, u) - ref[p]
        b = min(int(abs(r) / HIST_MAX * HIST_BINS), HIST_BINS - 1)
        hist_all[b] += 1
        if np.array_equal(key_means[gid[p]].astype(np.float32), means[gid[p]].astype(np.float32)):
            hist[b] += 1
    h = hist if hist.sum() >= 256 else hist_all
    sigma = SIGMA_FLOOR
    if h.sum():
        half = (h.sum() + 1) // 2
        b = int(np.searchsorted(np.cumsum(h), half))
        sigma = max(1.4826 * (b + 0.5) * HIST_MAX / HIST_BINS, SIGMA_FLOOR)
    s = huber_k * sigma

    def refined(p, v):
        return center[v] + shift[v] + rot[v] @ (carried(p) - center[v])

    for it in range(iterations):
        Hs = np.zeros((V, 6, 6))
        bs = np.zeros((V, 6))
        rays = np.zeros((V, 3))
        cost = np.zeros(V)
        n = np.zeros(V)
        for p in range(len(gid)):
            if gid[p] < 0 or not active[vid[p]]:
                continue
            v, c = vid[p], cam[p]
            X = refined(p, v)
            u, z, Xc = _project(Ks[c], viewmats[c], X)
            if not usable(u, z):
                continue
            r = _bilinear(lum, c, u) - ref[p]
            gi = _bilinear(grad, c, u)
            K = Ks[c]
            du = np.array([K[0, 0] / z, 0, -K[0, 0] * Xc[0] / z**2])
            dv = np.array([0, K[1, 1] / z, -K[1, 1] * Xc[1] / z**2])
            jd = viewmats[c][:3, :3].T @ (gi[0] * du + gi[1] * dv)
            jw = np.cross(X - (center[v] + shift[v]), jd)
            J = np.concatenate([jd, jw])
            w = 1.0 if abs(r) <= s else s / abs(r)
            Hs[v] += w * np.outer(J, J)
            bs[v] += w * J * r
            cost[v] += _huber(r, s)
            n[v] += 1
            centre = -viewmats[c][:3, :3].T @ viewmats[c][:3, 3]
            rays[v] += (X - centre) / np.linalg.norm(X - centre)
        for v in range(V):
            if not active[v]:
                continue
            if n[v] < min_samples or (it == 0 and cost[v] / n[v] <= quiet * 0.5 * sigma**2):
                active[v] = False
                continue
            A = Hs[v].copy()
            trd, trw = np.trace(A[:3, :3]) / 3, np.trace(A[3:, 3:]) / 3
            g = bs[v].copy()
            for a in range(3):
                pd = prior * trd + 1e-12 * (1 + trd)
                pw = prior * trw + 1e-12 * (1 + trw)
                A[a, a] = A[a, a] * (1 + damping) + pd
                A[a + 3, a + 3] = A[a + 3, a + 3] * (1 + damping) + pw
                g[a] += pd * shift[v][a]
                g[a + 3] += pw * omega[v][a]
            m = rays[v] / n[v]
            A[:3, :3] += ray_prior * trd * np.outer(m, m)
            g[:3] += ray_prior * trd * np.outer(m, m) @ shift[v]
            x = np.linalg.solve(A, -g)
            ed, ew = x[:3], x[3:]
            if np.linalg.norm(ed) > max_shift:
                ed = ed * max_shift / np.linalg.norm(ed)
            if np.linalg.norm(ew) > max_angle:
                ew = ew * max_angle / np.linalg.norm(ew)
            shift[v] += ed
            rot[v] = _rodrigues(ew) @ rot[v]
            omega[v] += ew
    costs = np.zeros((V, 4))
    gcost = np.zeros((N, 4))
    for p in range(len(gid)):
        if gid[p] < 0:
            continue
        v, c = vid[p], cam[p]
        u0, z0, _ = _project(Ks[c], viewmats[c], pts[p])
        u1, z1, _ = _project(Ks[c], viewmats[c], carried(p))
        u2, z2, _ = _project(Ks[c], viewmats[c], refined(p, v))
        if not (usable(u0, z0) and usable(u1, z1) and usable(u2, z2)):
            continue
        for k, u in enumerate((u0, u1, u2)):
            costs[v, k] += _huber(_bilinear(lum, c, u) - ref[p], s)
        costs[v, 3] += 1
        r0, r1, r2 = (_bilinear(lum, c, u) - ref[p] for u in (u0, u1, u2))
        gcost[gid[p]] += (_huber(r1, s), _huber(r2, s), 1.0, _huber(r0, s))
    choice = np.ones(V, int)
    for v in range(V):
        if costs[v, 3] >= min_samples:
            m = margin * sigma**2 * math.sqrt(costs[v, 3])
            dof = costs[v, 3] / samples_per_obs - 6.0
            m2 = max(m, f_ratio * 6.0 * costs[v, 2] / max(dof, 1e-9)) if dof >= 1.0 else math.inf
            if costs[v, 2] < min(costs[v, 0], costs[v, 1]) - m2:
                choice[v] = 2
            elif costs[v, 0] < costs[v, 1] - m:
                choice[v] = 0
    for g in range(N):
        v = gauss_vid[g]
        if v < 0:
            continue
        if choice[v] == 0:
            if not (attribute_keyframe and gcost[g, 2] > 0 and gcost[g, 3] >= gcost[g, 0]):
                means[g], quats[g] = key_means[g], key_quats[g]
        elif choice[v] == 2 and not (attribute and gcost[g, 2] > 0 and gcost[g, 1] > gcost[g, 0]):
            means[g] = center[v] + shift[v] + rot[v] @ (means[g] - center[v])
            q = quat_multiply_reference(quat_from_rotation_reference(rot[v]), quats[g])
            quats[g] = q / np.linalg.norm(q)
    return means, quats, sigma, choice


def blur_tent_reference(src, radius, axis):
    """[C,H,W] -> one separable tent pass (weights radius + 1 - |i|, edges clamped) along x (axis 0) or y (axis 1)."""
    C, H, W = src.shape
    out = np.zeros_like(src, dtype=np.float64)
    for c in range(C):
        for y in range(H):
            for x in range(W):
                acc = wsum = 0.0
                for i in range(-radius, radius + 1):
                    w = radius + 1 - abs(i)
                    acc += w * (
                        src[c, y, min(max(x + i, 0), W - 1)] if axis == 0 else src[c, min(max(y + i, 0), H - 1), x]
                    )
                    wsum += w
                out[c, y, x] = acc / wsum
    return out


def exposure_reference(x, y, cam, C, min_count):
    """Per camera the least-squares (gain, bias) of y ~ gain x + bias over its samples (cam [P]); (1, 0) with fewer than
    ``min_count`` samples or a flat x; the gain clamped to [0.5, 2]."""
    out = np.tile([1.0, 0.0], (C, 1))
    for c in range(C):
        m = cam == c
        if m.sum() < min_count:
            continue
        xs, ys = x[m], y[m]
        vxx = np.mean(xs * xs) - xs.mean() ** 2
        if vxx > 1e-4:
            a = np.clip((np.mean(xs * ys) - xs.mean() * ys.mean()) / vxx, 0.5, 2.0)
            out[c] = (a, ys.mean() - a * xs.mean())
    return out


def mark_moved_reference(gauss_vid, key_means, key_quats, means, quats, V):
    """int [V]: 1 where a Gaussian of the voxel is not bit for bit at its keyframe pose."""
    moved = np.zeros(V, np.int64)
    for g, v in enumerate(gauss_vid):
        if v >= 0 and (np.any(key_means[g] != means[g]) or np.any(key_quats[g] != quats[g])):
            moved[v] = 1
    return moved


def _slots(slot_vid, C, H, W, stride):
    """(c, j, i, p, py, px) of every sample slot of the (C, Hs, Ws) grid."""
    Hs, Ws = (H + stride - 1) // stride, (W + stride - 1) // stride
    for c in range(C):
        for j in range(Hs):
            for i in range(Ws):
                yield c, (c * Hs + j) * Ws + i, j * stride, i * stride


def screen_reference(slot_vid, moved, lum, key_lum, exposure, camera_ok, stride):
    """The entry screen's exposure data and histograms: (x, y, cam) of the still voxels' filled slots (keyframe and
    frame-t luminance at the slot's pixel), and the residual histograms (still voxels', every filled slot's) under
    ``exposure`` [C, 2]."""
    C, H, W = lum.shape
    xs, ys, cs = [], [], []
    hist, hist_all = np.zeros(HIST_BINS, np.int64), np.zeros(HIST_BINS, np.int64)
    for c, p, py, px in _slots(slot_vid, C, H, W, stride):
        v = slot_vid[p]
        if v < 0 or not camera_ok[c]:
            continue
        x, y = float(key_lum[c, py, px]), float(lum[c, py, px])
        b = min(int(abs(y - (exposure[c, 0] * x + exposure[c, 1])) / HIST_MAX * HIST_BINS), HIST_BINS - 1)
        hist_all[b] += 1
        if not moved[v]:
            xs.append(x), ys.append(y), cs.append(c)
            hist[b] += 1
    return np.array(xs), np.array(ys), np.array(cs, np.int64), hist, hist_all


def still_costs_reference(slot_vid, lum, key_lum, exposure, camera_ok, stride, sigma, k, V):
    """float [V, 2]: per voxel, the Huber cost (scale ``k sigma``) of its slots' pixel differences to the keyframe's
    under ``exposure``, and their count."""
    C, H, W = lum.shape
    costs = np.zeros((V, 2))
    for c, p, py, px in _slots(slot_vid, C, H, W, stride):
        if not camera_ok[c] or slot_vid[p] < 0:
            continue
        x, y = float(key_lum[c, py, px]), float(lum[c, py, px])
        costs[slot_vid[p]] += (_huber(y - (exposure[c, 0] * x + exposure[c, 1]), k * sigma), 1.0)
    return costs


def enter_reference(moved, costs, start, sigma, quiet, min_samples):
    """(counts [V], voxels entered, samples entered): a voxel enters where moved or, ``quiet`` > 0 and at least
    ``min_samples`` samples, where its mean still cost exceeds ``quiet sigma^2 / 2``."""
    n = np.diff(np.asarray(start, np.int64))
    noisy = (costs[:, 1] > 0) & (costs[:, 0] > quiet * 0.5 * sigma * sigma * np.maximum(costs[:, 1], 1e-300))
    noisy &= n >= min_samples
    enter = (np.asarray(moved) != 0) | ((quiet > 0) & noisy)
    counts = np.where(enter & (n > 0), n, 0)
    return counts, int((counts > 0).sum()), int(counts.sum())


def gather_reference(counts, start, order):
    """The slots of the entered voxels' samples, voxel by voxel, each voxel's in its sorted order."""
    return np.concatenate([order[start[v] : start[v] + counts[v]] for v in range(len(counts))] + [np.zeros(0, int)])
