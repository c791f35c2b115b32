"""Benchmark of the CoDGS motion update (codgs_warp.motion.MotionUpdater) at panoptic-like scale.

    python benchmarks/motion.py --device cuda:0 --json benchmarks/results/motion_<card>.json
    python benchmarks/motion.py --quick          # small, on the CPU: checks the script itself
    python benchmarks/motion.py --presets light,medium --pictures   # with the train pictures (medium reads them)

Scene (Y up): 200k surface Gaussians on a floor disc (r 2.5 m), four person-sized cylinders (r 0.2 m, 1.7 m)
and three boxes; 27 cameras 640x360 on a ring 5 m out, 2 m up, looking at (0, 0.9, 0). Frame t moves the four
cylinders rigidly (1.5-3 cm and 1.5-3 deg about their axes per frame); floor and boxes stay.
Motion vectors: 16x16 blocks (40 x 23 = 920 per camera); for each block the surface point seen at its centre
in frame t (depth of G(t) rendered by the project's rasterizer) is moved back to frame t-1 and projected, then
quantised to quarter-pel with 0.25 px noise; background blocks carry zero motion (as x264's skip blocks).

Validation before timing (per preset, on the timed device): no failed hash inserts; the same frame on the CPU
device gives the same update (means within 1e-5 m for >= 99.9 % of the Gaussians); cylinders move towards
their true position (median error below the static error) and static Gaussians stay (>= 80 % bit-exact: the
coarse voxels at the cylinders' feet carry some floor along; >= 95 % of those 1.5 m away from any cylinder);
float32-refined and float64 Kabsch fields agree to 1e-8 (Kabsch presets). Each preset runs with its own fit: the
paper's presets (paper-*) Kabsch on the depth of G(t-1), this project's (light/medium/heavy) the keyframe-anchored
ray fit, whose frame here is the first P-frame after its keyframe (the keyframe is set, untimed, before every run,
so the origin maps start from the identity). The CUDA-vs-CPU check runs for the depth-lifted presets (the anchored
update's agreement is the CUDA test suite's, tests/test_anchor.py); the moving parts' median error is printed next
to their median displacement.
Timing: median, p10 and p90 of >= 20 device-synchronised runs after warm-up of the stages ``depth``, ``lift``,
``voxels`` (hash insert + moment accumulation), ``kabsch`` (fits, validity, eta pass) and ``update``
(select + apply), the whole ``step`` without stage syncs, and the voxel solve alone with the float64 and the
float32-refined SVD.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import time

import numpy as np
import warp as wp

import codgs_warp
from codgs_warp.cameras import CameraRig
from codgs_warp.config import UpdateConfig
from codgs_warp.gaussians import Gaussians
from codgs_warp.motion import MotionUpdater
from codgs_warp.synth.geometry import look_at_viewmat

CYLINDERS = [(-1.0, -0.5), (0.6, -0.8), (0.2, 0.9), (-0.9, 1.0)]


# ----------------------------------------------------------------------------------------------- scene
def make_scene(n: int, seed: int = 0, device=None):
    """(Gaussians, part [N] int: -1 static, k = cylinder k)."""
    rng = np.random.default_rng(seed)
    areas = [np.pi * 2.5**2] + [2 * np.pi * 0.2 * 1.7] * 4 + [1.25, 1.85, 1.05]
    counts = np.floor(n * np.asarray(areas) / sum(areas)).astype(int)
    counts[0] += n - counts.sum()
    pts, nrm, part = [], [], []
    k = counts[0]
    r, a = 2.5 * np.sqrt(rng.uniform(0, 1, k)), rng.uniform(0, 2 * np.pi, k)
    pts.append(np.c_[r * np.cos(a), np.zeros(k), r * np.sin(a)])
    nrm.append(np.tile([0.0, 1.0, 0.0], (k, 1)))
    part.append(np.full(k, -1))
    for i, (cx, cz) in enumerate(CYLINDERS):
        k = counts[1 + i]
        a = rng.uniform(0, 2 * np.pi, k)
        nn = np.c_[np.cos(a), np.zeros(k), np.sin(a)]
        pts.append(np.c_[cx + 0.2 * nn[:, 0], rng.uniform(0, 1.7, k), cz + 0.2 * nn[:, 2]])
        nrm.append(nn)
        part.append(np.full(k, i))
    for j, (cx, cz, h) in enumerate([(1.3, 0.3, 0.5), (-0.3, 0.1, 0.8), (1.0, 1.4, 0.4)]):
        k = counts[5 + j]
        face = rng.integers(0, 5, k)
        u, v = rng.uniform(-0.25, 0.25, k), rng.uniform(0, h, k)
        p, nn = np.zeros((k, 3)), np.zeros((k, 3))
        for f, (ax, sgn) in enumerate([(0, 1), (0, -1), (2, 1), (2, -1)]):
            m = face == f
            nn[m, ax], p[m, ax], p[m, 2 - ax], p[m, 1] = sgn, 0.25 * sgn, u[m], v[m]
        m = face == 4
        nn[m, 1] = 1
        p[m] = np.c_[u[m], np.full(m.sum(), h), rng.uniform(-0.25, 0.25, m.sum())]
        pts.append(p + [cx, 0.0, cz])
        nrm.append(nn)
        part.append(np.full(k, -1))
    means, normals, part = np.concatenate(pts), np.concatenate(nrm), np.concatenate(part)
    # orientation: local z along the normal
    t1 = np.cross(normals, [0.3, 0.5, 0.8])
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    Rm = np.stack([t1, t2, normals], axis=2)
    quats = _quats_from_matrices(Rm)
    scales = np.c_[rng.uniform(0.01, 0.03, n), rng.uniform(0.01, 0.03, n), np.full(n, 0.002)]
    colors = 0.5 + 0.35 * np.sin(means @ np.array([[3.1, 1.3, 0.2], [0.7, 2.9, 1.1], [1.9, 0.3, 3.7]]))
    g = Gaussians.from_arrays(
        means=means, quats=quats, scales=scales, opacities=rng.uniform(0.6, 1.0, n), colors=colors, device=device
    )
    return g, part


def _quats_from_matrices(R):
    """[N,3,3] rotations -> [N,4] wxyz (Shepperd: the branch of the largest of w, x, y, z)."""
    tr = np.trace(R, axis1=1, axis2=2)
    cand = np.stack([1 + tr, 1 + 2 * R[:, 0, 0] - tr, 1 + 2 * R[:, 1, 1] - tr, 1 + 2 * R[:, 2, 2] - tr], 1)
    k = np.argmax(cand, 1)
    q = np.zeros((len(R), 4))
    s = np.sqrt(np.maximum(cand[np.arange(len(R)), k], 1e-12)) * 2
    a = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)  # 4 w (x, y, z)
    b = np.stack([R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]], 1)  # 4 (xy, xz, yz)
    for br in range(4):
        m = k == br
        sm = s[m]
        if br == 0:
            q[m] = np.c_[sm / 4, a[m] / sm[:, None]]
        elif br == 1:
            q[m] = np.c_[a[m, 0] / sm, sm / 4, b[m, 0] / sm, b[m, 1] / sm]
        elif br == 2:
            q[m] = np.c_[a[m, 1] / sm, b[m, 0] / sm, sm / 4, b[m, 2] / sm]
        else:
            q[m] = np.c_[a[m, 2] / sm, b[m, 1] / sm, b[m, 2] / sm, sm / 4]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def make_rig(C: int, W: int, H: int) -> CameraRig:
    V = []
    target = np.array([0.0, 0.9, 0.0])
    for a in np.linspace(0, 2 * np.pi, C, endpoint=False):
        eye = np.array([5.0 * math.cos(a), 2.0, 5.0 * math.sin(a)])
        V.append(look_at_viewmat(eye, target, up=(0.0, -1.0, 0.0)))  # image x = forward x (-Y), as before
    f = 0.8 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return CameraRig.from_arrays(Ks=np.repeat(K[None], C, 0), viewmats=np.stack(V), width=W, height=H)


def part_motions(seed=1):
    """Per cylinder: (R, t) about its own axis, frame t-1 -> t."""
    rng = np.random.default_rng(seed)
    out = []
    for cx, cz in CYLINDERS:
        ang = math.radians(rng.uniform(1.5, 3.0)) * rng.choice([-1, 1])
        c, s = math.cos(ang), math.sin(ang)
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        d = rng.normal(size=3) * [1, 0.2, 1]
        d *= rng.uniform(0.015, 0.03) / np.linalg.norm(d)
        axis = np.array([cx, 0.0, cz])
        out.append((R, axis - R @ axis + d))
    return out


def moved_gaussians(g0: Gaussians, part, motions, device):
    m = g0.means_numpy().astype(np.float64)
    m1 = m.copy()
    for k, (R, t) in enumerate(motions):
        sel = part == k
        m1[sel] = m[sel] @ R.T + t
    g1 = g0.copy()
    g1.means.assign(m1.astype(np.float32))
    return g1, m1


def synth_motion_vectors(rig, depth_t, part_motions_, rng, block=16, noise=0.25):
    """Per camera: 16x16 blocks; MV from G(t)'s depth at the block centre moved back by its part's motion."""
    W, H = rig.width, rig.height
    xs, ys = np.arange(block / 2, W, block), np.arange(block / 2, H + block / 2 - 1, block)
    gx, gy = np.meshgrid(xs, ys)
    dst = np.c_[gx.ravel(), gy.ravel()]
    out = []
    for c in range(len(rig)):
        ix = np.clip(dst[:, 0].astype(int), 0, W - 1)
        iy = np.clip(dst[:, 1].astype(int), 0, H - 1)
        d = depth_t[c, iy, ix].astype(np.float64)
        c2w = np.linalg.inv(rig.viewmats[c])
        rays = (np.linalg.inv(rig.Ks[c]) @ np.c_[dst, np.ones(len(dst))].T).T
        X = (c2w[:3, :3] @ (rays * d[:, None]).T).T + c2w[:3, 3]
        X0 = X.copy()
        for k, (R, t) in enumerate(part_motions_):
            cx, cz = CYLINDERS[k]
            moved_axis = R @ np.array([cx, 0, cz]) + t
            on = (
                (d > 0)
                & (np.hypot(X[:, 0] - moved_axis[0], X[:, 2] - moved_axis[2]) < 0.26)
                & (X[:, 1] > -0.05)
                & (X[:, 1] < 1.8)
            )
            X0[on] = (X[on] - t) @ R
        V = rig.viewmats[c]
        Xc = X0 @ V[:3, :3].T + V[:3, 3]
        uv = Xc @ rig.Ks[c].T
        src = np.where(d[:, None] > 0, uv[:, :2] / np.maximum(uv[:, 2:3], 1e-9), dst)
        src = src + rng.normal(0, noise, src.shape) * (d[:, None] > 0)
        src = dst + np.round((src - dst) * 4) / 4  # quarter-pel
        out.append(
            type(
                "FrameMotion",
                (),
                dict(
                    dst=dst.astype(np.float32), src=src.astype(np.float32), size=np.full((len(dst), 2), block, np.int32)
                ),
            )()
        )
    return out


# ----------------------------------------------------------------------------------------------- measurement
def _plain(v):
    """A step statistic as JSON: tuples as lists, the photometric stage's record as a dict."""
    if isinstance(v, tuple):
        return list(v)
    if dataclasses.is_dataclass(v):
        return {k: _plain(x) for k, x in dataclasses.asdict(v).items()}
    return v


def _stats(values):
    a = np.asarray(values, np.float64)
    return {
        "median": float(np.median(a)),
        "p10": float(np.percentile(a, 10)),
        "p90": float(np.percentile(a, 90)),
        "n": int(a.size),
    }


def validate(cfg, rig, g0, part, m_true, motions, device, check_cpu: bool) -> dict:
    anchored = cfg.lift.anchor == "keyframe"
    up = MotionUpdater(cfg, rig, device=device)
    g = g0.copy()
    st = up.step(g, motions)
    if any(st.failed_inserts):
        raise SystemExit(f"validation: failed inserts {st.failed_inserts}")
    if st.correspondences == 0 or sum(st.valid_voxels) == 0:
        raise SystemExit(f"validation: nothing to fit ({st})")
    m0 = g0.means_numpy().astype(np.float64)
    m1 = g.means_numpy().astype(np.float64)
    mov = part >= 0
    err_static = np.linalg.norm(m_true[mov] - m0[mov], axis=1)
    err_after = np.linalg.norm(m_true[mov] - m1[mov], axis=1)
    unchanged_static = float(np.mean(np.all(m1[~mov] == m0[~mov], axis=1)))
    dist = np.min([np.hypot(m0[:, 0] - cx, m0[:, 2] - cz) for cx, cz in CYLINDERS], axis=0)
    far = ~mov & (dist > 1.5)  # static and beyond any voxel that could also hold a cylinder
    unchanged_far = float(np.mean(np.all(m1[far] == m0[far], axis=1)))
    out = {
        "stats": {k: (list(v) if isinstance(v, tuple) else v) for k, v in st.__dict__.items()},
        "moving_median_error_m": float(np.median(err_after)),
        "moving_median_displacement_m": float(np.median(err_static)),
        "static_unchanged_fraction": unchanged_static,
        "static_far_unchanged_fraction": unchanged_far,
        "static_far_mean_drift_m": float(np.linalg.norm(m1[far] - m0[far], axis=1).mean()),
    }
    if not (np.median(err_after) < np.median(err_static)):
        raise SystemExit(f"validation: moving parts not moved towards the truth ({out})")
    # near the cylinders' feet coarse voxels move some floor
    if cfg.rigid.significance is not None and (unchanged_static < 0.8 or unchanged_far < 0.95):
        raise SystemExit(f"validation: static content moved ({out})")
    if anchored:
        return out
    # float32-refined vs float64 Kabsch on the same moments
    S = len(up.scales_m)
    R64 = [up.voxel_field(s).R for s in range(S)]
    up.solve_voxels_again(svd="float32")
    R32 = [up.voxel_field(s).R for s in range(S)]
    diff = max(float(np.abs(R64[s] - R32[s]).max()) if len(R64[s]) else 0.0 for s in range(S))
    out["kabsch_f32_vs_f64_max_abs_R"] = diff
    if diff > 1e-8:
        raise SystemExit(f"validation: float32-refined Kabsch differs from float64 by {diff}")
    if check_cpu and wp.get_device(device).is_cuda:
        upc = MotionUpdater(cfg, rig, device="cpu")
        gc = g0.to("cpu")
        depth = up.render_depth(g0)
        upc.step_with_depth(gc, motions, depth.depth.numpy(), depth.alpha.numpy())
        close = np.all(np.abs(gc.means_numpy() - m1) < 1e-5, axis=1).mean()
        out["cpu_agreement_fraction"] = float(close)
        if close < 0.999:
            raise SystemExit(f"validation: CUDA and CPU updates differ for {100 * (1 - close):.2f} % of the Gaussians")
    return out


def rendered_pictures(gaussians, rig, device) -> list:
    """uint8 [H, W, 3] RGB pictures of ``gaussians`` for every camera of ``rig`` (what a decoder hands over)."""
    from codgs_warp.rendering import Rasterizer

    rgb = Rasterizer(device).render(gaussians, rig, mode="rgb").rgb.numpy()
    return list(np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8))


def time_preset(name, cfg, rig, g0, motions, device, runs, warmup, key_images=None) -> dict:
    dev = wp.get_device(device)
    anchored = cfg.lift.anchor == "keyframe"
    up = MotionUpdater(cfg, rig, device=device, timing="parts")
    g = g0.copy()
    stages = {}
    for i in range(warmup + runs):
        g.assign(g0)
        if anchored:
            # untimed: the origin maps back to the identity, the keyframe's depth and owners rendered
            up.set_keyframe(g, images=key_images)
        wp.synchronize_device(dev)
        up.step(g, motions)
        if i >= warmup:
            for k, v in up.stage_ms.items():
                stages.setdefault(k, []).append(v)
            for k, v in up.lift_parts_ms.items():
                stages.setdefault("lift." + k, []).append(v)
    up_total = MotionUpdater(cfg, rig, device=device, timing=False)
    total, total_nodepth = [], []
    depth = up_total.depth_rig
    from codgs_warp.rendering import Rasterizer

    if not anchored:  # the depth that step_with_depth is timed on (the anchored step renders none)
        buf = Rasterizer(device).render(g0, depth, mode="depth")
        d_arr, a_arr = wp.clone(buf.depth), wp.clone(buf.alpha)
    for i in range(warmup + runs):
        g.assign(g0)
        if anchored:
            up_total.set_keyframe(g, images=key_images)
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        st = up_total.step(g, motions)
        wp.synchronize_device(dev)
        t1 = time.perf_counter()
        if i >= warmup:
            total.append((t1 - t0) * 1e3)
        if anchored:  # the anchored step renders no depth: step is the update without depth
            continue
        g.assign(g0)
        wp.synchronize_device(dev)
        t2 = time.perf_counter()
        st = up_total.step_with_depth(g, motions, d_arr, a_arr)
        wp.synchronize_device(dev)
        t3 = time.perf_counter()
        if i >= warmup:
            total_nodepth.append((t3 - t2) * 1e3)
    solve = {}
    for use_f32, label in ((0, "float64"), (1, "float32_refined")) if cfg.rigid.fit == "kabsch" else ((0, "float64"),):
        ts = []
        for i in range(warmup + runs):
            wp.synchronize_device(dev)
            t0 = time.perf_counter()
            up_total.solve_voxels_again(svd="float32" if use_f32 else "float64")
            wp.synchronize_device(dev)
            if i >= warmup:
                ts.append((time.perf_counter() - t0) * 1e3)
        solve[label] = _stats(ts)
    return {
        "preset": name,
        "scales_m": list(st.scales_m),
        "floor": list(st.floor),
        "counts": {k: _plain(v) for k, v in st.__dict__.items()},
        "stage_ms": {k: _stats(v) for k, v in stages.items()},
        "step_ms": _stats(total),
        "step_with_depth_ms": _stats(total_nodepth) if total_nodepth else _stats(total),
        "voxel_solve_ms": solve,
    }


def versions(device) -> dict:
    d = wp.get_device(device)
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "warp": wp.__version__,
        "codgs_warp": codgs_warp.__version__,
        "device": d.name if d.is_cuda else f"cpu ({platform.processor() or platform.machine()})",
        "device_alias": str(d),
        "platform": platform.platform(),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    p.add_argument("--json", default=None, help="write the results to this JSON file")
    p.add_argument("--quick", action="store_true", help="small sizes on the CPU (checks the script)")
    p.add_argument("--runs", type=int, default=None, help="timed runs per measurement (>= 20 unless --quick)")
    p.add_argument("--presets", default="light,medium,heavy,paper-light,paper-medium,paper-heavy")
    p.add_argument("--samples", default=None, help="MV samples per block: 1, 4, 16 or all (default: each preset's own)")
    p.add_argument("--no-cpu-check", action="store_true", help="skip the CUDA-vs-CPU agreement check")
    p.add_argument(
        "--pictures",
        action="store_true",
        help="hand the train pictures over (frames t-1 and t rendered in RGB, uint8, as the decoder gives them): the "
        "presets that read pictures (medium's vector re-choice and guard) run their picture stages",
    )
    a = p.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if a.quick:
        device = a.device or "cpu"
        C, W, H, N, runs, warmup = (
            8,
            640,
            360,
            20_000,
            a.runs or 3,
            1,
        )  # full resolution: the finer presets need blocks smaller than a cylinder
    else:
        device = a.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
        C, W, H, N, runs, warmup = 27, 640, 360, 200_000, max(a.runs or 20, 20), 3
    over = {} if a.samples is None else {"samples_per_block": a.samples if a.samples == "all" else int(a.samples)}
    g0, part = make_scene(N, device=device)
    rig = make_rig(C, W, H)
    pm = part_motions()
    g1, m_true = moved_gaussians(g0, part, pm, device)
    from codgs_warp.rendering import Rasterizer

    dt = Rasterizer(device).render(g1, rig, mode="depth").depth.numpy()
    motions = synth_motion_vectors(rig, dt, pm, np.random.default_rng(2))
    key_images = None
    if a.pictures:
        key_images = rendered_pictures(g0, rig, device)
        for m, image in zip(motions, rendered_pictures(g1, rig, device)):
            m.image = image
    result = {
        "versions": versions(device),
        "scene": {
            "cameras": C,
            "width": W,
            "height": H,
            "gaussians": N,
            "blocks_per_camera": float(np.mean([len(m.dst) for m in motions])),
            "pictures": bool(a.pictures),
        },
        "presets": [],
    }
    for name in a.presets.split(","):
        cfg = UpdateConfig.from_spec(name).with_(**over) if over else UpdateConfig.from_spec(name)
        fit = cfg.rigid.fit
        val = validate(
            cfg, rig, g0, part, m_true, motions, device, check_cpu=not a.no_cpu_check and cfg.lift.anchor != "keyframe"
        )
        res = time_preset(name, cfg, rig, g0, motions, device, runs, warmup, key_images)
        res["fit"] = fit
        res["anchor"] = cfg.lift.anchor
        res["samples_per_block"] = cfg.lift.samples_per_block
        res["validation"] = val
        result["presets"].append(res)
        sm = res["stage_ms"]
        print(
            f"{fit:6s} {name:12s} err "
            f"{val['moving_median_error_m'] * 1e3:.1f}/{val['moving_median_displacement_m'] * 1e3:.1f} mm corr "
            f"{res['counts']['correspondences']:7d} voxels {res['counts']['occupied_voxels']} valid "
            f"{res['counts']['valid_voxels']} | "
            + " ".join(f"{k} {v['median']:.3f}" for k, v in sm.items())
            + f" | step {res['step_ms']['median']:.3f} (no depth {res['step_with_depth_ms']['median']:.3f}) ms"
            + f" | solve f64 {res['voxel_solve_ms']['float64']['median']:.3f} ms"
        )
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
