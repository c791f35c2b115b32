"""Benchmark of the tile-binned rasterizer on capture-like scenes (see benchmarks/README.md).

    python benchmarks/render.py --device cuda:0 --json benchmarks/results/render_<card>.json
    python benchmarks/render.py --device cpu --quick            # small sizes, to check the script works

Configurations (the issue's sizes; --quick shrinks them):
  panoptic_depth27      200k Gaussians, 27 cameras 640x360, depth only (the motion update's input depth)
  panoptic_depth27_loop the same, one render call per camera (what batching saves)
  panoptic_rgbdepth27   the same, colour + depth
  panoptic_rgb4         200k Gaussians, 4 cameras 640x360, colour
  n3dv_depth19          150k Gaussians, 19 cameras 1352x1014, depth only
  panoptic_samples27    the panoptic scene, depth at 2x2 points per 16x16 block only (Rasterizer.sample_depth)

With ``--gsplat`` each configuration is also rendered and timed by gsplat (``gsplat.rasterization``, PyTorch CUDA
tensors; a benchmark dependency only) on the same Gaussians and cameras in the same process, checked to agree with
ours (see :data:`AGREEMENT`), and the ratio ours / gsplat goes into the JSON (``gsplat``); where torch, CUDA or
gsplat are absent it says why and goes on without it.

Scenes look like captures: Gaussians on surfaces (floor, people-sized cylinders, boxes; a back wall for
N3DV), 1-3 cm tangential scale, 2 mm thick, opacity 0.5-1, SH degree 3; cameras 5 m from the scene centre.
Every configuration is validated before it is timed: the batched render must equal one render per camera,
an independent float64 numpy projection + per-pixel compositing must agree on sampled pixels, and coverage and
depth statistics must be plausible.  Timings: median (p10, p90) of >= 20 synchronised renders after warm-up,
per-stage device times (CUDA events), and the same render replayed from a CUDA graph.
"""

from __future__ import annotations

import argparse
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
from codgs_warp.gaussians import Gaussians, rgb_to_sh
from codgs_warp.rendering import Rasterizer
from codgs_warp.synth.geometry import look_at_viewmat, quat_from_matrix

GSPLAT_H100_MS = {  # gsplat 1.5.3 on an H100, same kind of scene (from the design brief)
    "panoptic_depth27": 4.07,
    "panoptic_depth27_loop": 11.85,
    "panoptic_rgbdepth27": 4.72,
    "panoptic_rgb4": 0.99,
    "n3dv_depth19": None,  # gsplat was measured with 16 cameras at this size: 4.54 ms
}


# ---------------------------------------------------------------------------------------------- gsplat side by side
GSPLAT_MODES = {"depth": "ED", "rgb+depth": "RGB+ED", "rgb": "RGB"}
"""Our render mode -> gsplat's ``render_mode`` (expected depth sum(w z)/sum(w), as ours)."""

AGREEMENT = {
    "rgb_psnr_min_db": 35.0,
    "alpha_mean_abs_max": 2e-3,
    "alpha_p999_abs_max": 0.05,
    "depth_median_abs_max_m": 1e-3,
    "depth_within_1cm_min": 0.99,
}
"""What "the images agree" means, ours against gsplat's, per configuration (all cameras together).

The two rasterizers compute the same model (EWA projection with the 0.3 px^2 low-pass and the 1.3 tan(fov/2)
clamp, SH colour + 0.5 clamped at 0, 16 px tiles, front-to-back compositing, alpha >= 1/255, stop at T < 1e-4,
expected depth normalised by the weights) and differ in three conventions: gsplat caps a splat's alpha at 0.999
where ours caps it at 0.99 (on the CPU device, 40k Gaussians of these scenes at 0.99 vs 0.999: 117-127 dB,
|alpha| differences <= 2.3e-4: opacities above 0.99 at a splat's centre are rare); gsplat bins a splat to an
axis-aligned box of 3.33 sigma per axis (opacity-aware) where ours bins to the tiles of a 3-sigma circle, so pixels
between the two bounds see a splat in one and not the other (alpha there <= o exp(-4.5) ~ 0.011: a few pixels at
tile borders); and float32 arithmetic in another order. None of these moves a whole image: PSNR >= 35 dB on
colour (an RMS error under 1.8 % of the range), the mean |alpha| difference under 2e-3 with 99.9 % of pixels within
0.05, and on pixels both call covered (alpha > 0.5) the median depth difference under 1 mm with 99 % within 1 cm
(silhouette pixels, where the depth jumps between surfaces, take the rest). A failed check is reported (``agree``:
false, and every number) and the timing is kept: it is a finding about the comparison, not a broken render."""


def gsplat_arrays(g: Gaussians, rig: CameraRig, mode: str) -> dict:
    """The inputs of ``gsplat.rasterization`` as NumPy arrays (float32, C-contiguous), for our Gaussians and rig.

    means [N,3] metres; quats [N,4] wxyz (normalised here as our kernels do; gsplat normalises too); scales [N,3]
    linear metres (ours store their logs); opacities [N] in (0,1) (ours store logits); viewmats [C,4,4]
    world->camera, OpenCV axes (gsplat's convention as ours); Ks [C,3,3] pixels. colors: the SH coefficients
    [N,K,3] with sh_degree = sqrt(K) - 1 in the rgb modes; in "depth" mode gsplat renders the depth in place of
    the colours, so a [N,1] stand-in (never read into the image) keeps it from evaluating SH, as ours does not.
    """
    if mode not in GSPLAT_MODES:
        raise ValueError(f"gsplat comparison: mode {mode!r} has no gsplat render_mode")
    q = g.quats_numpy().astype(np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    out = {
        "means": g.means_numpy(),
        "quats": q,
        "scales": g.scales_numpy(),
        "opacities": g.opacities_numpy(),
        "viewmats": rig.viewmats,
        "Ks": rig.Ks,
    }
    if mode == "depth":
        out["colors"] = np.ones((g.count, 1), np.float32)
    else:
        out["colors"] = g.sh_numpy()
    return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}


def gsplat_kwargs(
    tensors: dict, rig: CameraRig, mode: str, *, near: float, packed: bool, sh_degree: int | None
) -> dict:
    """Keyword arguments of ``gsplat.rasterization`` (gsplat 1.5) for ``tensors`` (the arrays of
    :func:`gsplat_arrays`, as tensors): our conventions spelled in gsplat's options."""
    return dict(
        means=tensors["means"],
        quats=tensors["quats"],
        scales=tensors["scales"],
        opacities=tensors["opacities"],
        colors=tensors["colors"],
        viewmats=tensors["viewmats"],
        Ks=tensors["Ks"],
        width=int(rig.width),
        height=int(rig.height),
        near_plane=float(near),
        eps2d=0.3,  # our LOWPASS
        sh_degree=sh_degree if mode != "depth" else None,
        packed=bool(packed),
        tile_size=16,
        backgrounds=None,  # black, as our default background
        render_mode=GSPLAT_MODES[mode],
        rasterize_mode="classic",
    )


def gsplat_images(colors: np.ndarray, alphas: np.ndarray, mode: str) -> dict:
    """gsplat's outputs (NumPy: colors [C,H,W,X], alphas [C,H,W,1]) as ours: rgb [C,H,W,3] | None,
    depth [C,H,W] | None (0 where nothing is hit, as ours), alpha [C,H,W]."""
    colors = np.asarray(colors, dtype=np.float32)
    alpha = np.asarray(alphas, dtype=np.float32)[..., 0]
    rgb = depth = None
    if mode in ("rgb", "rgb+depth"):
        rgb = colors[..., :3]
    if mode in ("depth", "rgb+depth"):
        depth = np.where(alpha > 0, colors[..., -1], 0.0).astype(np.float32)
    return {"rgb": rgb, "depth": depth, "alpha": alpha}


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR of two images in [0, 1] (clipped), dB; inf when equal."""
    mse = float(np.mean((np.clip(a, 0, 1).astype(np.float64) - np.clip(b, 0, 1)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)


def compare_to_gsplat(ours: dict, theirs: dict, limits: dict = AGREEMENT) -> dict:
    """Agreement of two renders (dicts of rgb / depth / alpha NumPy arrays, [C,H,W,(3)]) against :data:`AGREEMENT`."""
    rep: dict = {"limits": dict(limits)}
    ok = True
    da = np.abs(ours["alpha"].astype(np.float64) - theirs["alpha"])
    rep["alpha_mean_abs"] = float(da.mean())
    rep["alpha_p999_abs"] = float(np.percentile(da, 99.9))
    ok &= (
        rep["alpha_mean_abs"] <= limits["alpha_mean_abs_max"] and rep["alpha_p999_abs"] <= limits["alpha_p999_abs_max"]
    )
    if ours.get("rgb") is not None and theirs.get("rgb") is not None:
        per_cam = [psnr_db(a, b) for a, b in zip(ours["rgb"], theirs["rgb"])]
        rep["rgb_psnr_db"] = psnr_db(ours["rgb"], theirs["rgb"])
        rep["rgb_psnr_db_min_camera"] = float(min(per_cam))
        ok &= rep["rgb_psnr_db"] >= limits["rgb_psnr_min_db"]
    if ours.get("depth") is not None and theirs.get("depth") is not None:
        both = (ours["alpha"] > 0.5) & (theirs["alpha"] > 0.5)
        rep["depth_pixels_compared"] = int(both.sum())
        if both.any():
            dd = np.abs(ours["depth"][both].astype(np.float64) - theirs["depth"][both])
            rep["depth_median_abs_m"] = float(np.median(dd))
            rep["depth_within_1cm"] = float(np.mean(dd < 0.01))
            ok &= (
                rep["depth_median_abs_m"] <= limits["depth_median_abs_max_m"]
                and rep["depth_within_1cm"] >= limits["depth_within_1cm_min"]
            )
        else:
            ok = False
    for k, v in list(rep.items()):
        if isinstance(v, float) and not math.isfinite(v):
            rep[k] = None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    rep["agree"] = bool(ok)
    return rep


def gsplat_unavailable(device) -> str | None:
    """Why gsplat cannot run beside our render on ``device`` (a sentence), or None when our render is on CUDA and
    torch with CUDA and gsplat import."""
    if not wp.get_device(device).is_cuda:
        return f"our render runs on {device}, gsplat on CUDA only: no side-by-side comparison"
    try:
        import torch
    except Exception as e:  # noqa: BLE001 - any import failure means: no comparison
        return f"PyTorch does not import ({type(e).__name__}: {e})"
    if not torch.cuda.is_available():
        return "PyTorch sees no CUDA device (gsplat's rasterizer is CUDA only)"
    try:
        import gsplat  # noqa: F401
        from gsplat import rasterization  # noqa: F401
    except Exception as e:  # noqa: BLE001
        return f"gsplat does not import ({type(e).__name__}: {e})"
    return None


class GsplatSide:
    """Renders and times one configuration with gsplat.

    ``rasterization``, ``to_device`` (NumPy -> tensor), ``to_numpy`` (tensor -> NumPy) and ``synchronize`` are
    passed in: :func:`torch_side` gives the real ones; the tests pass NumPy stand-ins, so that everything but the
    gsplat call itself runs on a machine without a GPU.
    """

    def __init__(self, rasterization, to_device, to_numpy, synchronize, *, version: str | None = None):
        self.rasterization = rasterization
        self.to_device = to_device
        self.to_numpy = to_numpy
        self.synchronize = synchronize
        self.version = version

    def prepare(self, g: Gaussians, rig: CameraRig, mode: str) -> dict:
        return {k: self.to_device(v) for k, v in gsplat_arrays(g, rig, mode).items()}

    def call(self, tensors, rig, mode, *, near, packed, sh_degree, cams=None):
        """One gsplat render of all cameras (or the camera indices ``cams``, for the per-camera loop)."""
        if cams is not None:
            tensors = dict(tensors, viewmats=tensors["viewmats"][cams], Ks=tensors["Ks"][cams])
        return self.rasterization(**gsplat_kwargs(tensors, rig, mode, near=near, packed=packed, sh_degree=sh_degree))

    def run(
        self,
        g: Gaussians,
        rig: CameraRig,
        mode: str,
        *,
        near: float,
        ours: dict,
        ours_ms: float,
        runs: int,
        warmup: int,
        loop: bool = False,
        graph_ms: float | None = None,
    ) -> dict:
        """Check gsplat's render against ``ours`` (rgb / depth / alpha NumPy), then time it packed and unpacked.

        Returns the JSON entry: agreement, ``ms`` per packing, the faster one, ``ratio`` = ours / gsplat (and
        ``ratio_graph`` for our CUDA-graph replay when given)."""
        t = self.prepare(g, rig, mode)
        sh_degree = g.sh_degree if mode != "depth" else None
        C = len(rig)
        res: dict = {
            "version": self.version,
            "render_mode": GSPLAT_MODES[mode],
            "call": "loop over cameras" if loop else "batched",
        }
        timings = {}
        for packed in (True, False):
            if loop:

                def fn(packed=packed):
                    for c in range(C):
                        self.call(t, rig, mode, near=near, packed=packed, sh_degree=sh_degree, cams=slice(c, c + 1))
            else:

                def fn(packed=packed):
                    self.call(t, rig, mode, near=near, packed=packed, sh_degree=sh_degree)

            if not loop:
                colors, alphas, _ = self.call(t, rig, mode, near=near, packed=packed, sh_degree=sh_degree)
                self.synchronize()
                res[f"agreement_packed_{str(packed).lower()}"] = compare_to_gsplat(
                    ours, gsplat_images(self.to_numpy(colors), self.to_numpy(alphas), mode)
                )
                del colors, alphas
            timings["packed" if packed else "unpacked"] = _time_host(fn, self.synchronize, runs, warmup)
        res["ms"] = timings
        best = min(timings, key=lambda k: timings[k]["median"])
        res["best"] = best
        res["best_ms"] = timings[best]["median"]
        res["ratio"] = ours_ms / res["best_ms"]
        if graph_ms is not None:
            res["ratio_graph"] = graph_ms / res["best_ms"]
        if not loop:
            res["agree"] = all(v["agree"] for k, v in res.items() if k.startswith("agreement_"))
        return res


def torch_side() -> GsplatSide:
    """The real gsplat side (PyTorch CUDA tensors); call only when :func:`gsplat_unavailable` returned None."""
    import gsplat
    import torch

    dev = torch.device("cuda:0")
    return GsplatSide(
        gsplat.rasterization,
        lambda a: torch.from_numpy(a).to(dev),
        lambda x: x.detach().float().cpu().numpy(),
        torch.cuda.synchronize,
        version=getattr(gsplat, "__version__", None),
    )


def _time_host(fn, synchronize, runs, warmup):
    """Median (p10, p90, min) wall time of ``fn`` synchronised with ``synchronize``, as :func:`_time` for ours."""
    for _ in range(warmup):
        fn()
    synchronize()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        synchronize()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts = np.array(ts)
    return {
        "median": float(np.median(ts)),
        "p10": float(np.percentile(ts, 10)),
        "p90": float(np.percentile(ts, 90)),
        "min": float(ts.min()),
        "runs": int(runs),
    }


def our_images(ras: Rasterizer, g: Gaussians, rig: CameraRig, mode: str) -> dict:
    """Our render as NumPy (rgb [C,H,W,3] | None, depth [C,H,W] | None, alpha [C,H,W])."""
    out = ras.render(g, rig, mode=mode)
    C, H, W = len(rig), rig.height, rig.width
    return {
        "rgb": None if out.rgb is None else out.rgb.numpy().reshape(C, H, W, 3),
        "depth": None if out.depth is None else out.depth.numpy().reshape(C, H, W),
        "alpha": out.alpha.numpy().reshape(C, H, W),
    }


# ---------------------------------------------------------------------------------------------- scenes
def _frame(normals):
    """Two unit tangents [N,3] for unit normals [N,3]."""
    a = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(normals, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(normals, t1)


def capture_scene(n: int, *, wall: bool, seed: int = 0, device=None) -> Gaussians:
    """``n`` surface Gaussians: floor disc (r 2.5 m), 4 cylinders (r 0.2 m, 1.7 m tall), 3 boxes, optional 9 x 4 m
    wall."""
    rng = np.random.default_rng(seed)
    surfaces = []  # (area, sampler(k) -> (points, normals))

    def floor(k):
        r = 2.5 * np.sqrt(rng.uniform(0, 1, k))
        a = rng.uniform(0, 2 * np.pi, k)
        return np.stack([r * np.cos(a), np.zeros(k), r * np.sin(a)], 1), np.tile([0.0, 1.0, 0.0], (k, 1))

    surfaces.append((np.pi * 2.5**2, floor))
    for cx, cz in [(-1.0, -0.5), (0.6, -0.8), (0.2, 0.9), (-0.9, 1.0)]:

        def cyl(k, cx=cx, cz=cz):
            a = rng.uniform(0, 2 * np.pi, k)
            y = rng.uniform(0, 1.7, k)
            nrm = np.stack([np.cos(a), np.zeros(k), np.sin(a)], 1)
            return np.stack([cx + 0.2 * nrm[:, 0], y, cz + 0.2 * nrm[:, 2]], 1), nrm

        surfaces.append((2 * np.pi * 0.2 * 1.7, cyl))
    for cx, cz, h in [(1.3, 0.3, 0.5), (-0.3, 0.1, 0.8), (1.0, 1.4, 0.4)]:

        def box(k, cx=cx, cz=cz, h=h):
            face = rng.integers(0, 5, k)  # 4 sides + top
            u, v = rng.uniform(-0.25, 0.25, k), rng.uniform(0, h, k)
            nrm = np.zeros((k, 3))
            p = np.zeros((k, 3))
            for f, (ax, sgn) in enumerate([(0, 1), (0, -1), (2, 1), (2, -1)]):
                m = face == f
                nrm[m, ax] = sgn
                p[m, ax] = 0.25 * sgn
                p[m, 2 - ax] = u[m]
                p[m, 1] = v[m]
            m = face == 4
            nrm[m, 1] = 1
            p[m] = np.stack([u[m], np.full(m.sum(), h), rng.uniform(-0.25, 0.25, m.sum())], 1)
            return p + [cx, 0.0, cz], nrm

        surfaces.append((4 * 0.5 * h + 0.25, box))
    if wall:

        def back(k):
            return np.stack([rng.uniform(-4.5, 4.5, k), rng.uniform(0, 4.0, k), np.full(k, 2.5)], 1), np.tile(
                [0.0, 0.0, -1.0], (k, 1)
            )

        surfaces.append((36.0, back))
    areas = np.array([s[0] for s in surfaces])
    counts = np.floor(n * areas / areas.sum()).astype(int)
    counts[0] += n - counts.sum()
    pts, nrms = zip(*(s[1](int(k)) for s, k in zip(surfaces, counts)))
    means, normals = np.concatenate(pts), np.concatenate(nrms)
    t1, t2 = _frame(normals)
    ang = rng.uniform(0, 2 * np.pi, n)[:, None]
    t1, t2 = np.cos(ang) * t1 + np.sin(ang) * t2, -np.sin(ang) * t1 + np.cos(ang) * t2
    quats = quat_from_matrix(np.stack([t1, t2, normals], axis=2))  # rotations with columns (t1, t2, n)
    scales = np.stack([rng.uniform(0.01, 0.03, n), rng.uniform(0.01, 0.03, n), np.full(n, 0.002)], 1)
    base = 0.5 + 0.35 * np.sin(means @ np.array([[3.1, 1.3, 0.2], [0.7, 2.9, 1.1], [1.9, 0.3, 3.7]]))
    sh = np.zeros((n, 16, 3), np.float32)
    sh[:, 0] = rgb_to_sh(base)
    sh[:, 1:] = rng.normal(0, 0.05, (n, 15, 3))
    return Gaussians.from_arrays(
        means=means, quats=quats, scales=scales, opacities=rng.uniform(0.5, 1.0, n), sh=sh, device=device
    )


def dome_rig(C, W, H, *, radius=5.0, focal=0.8) -> CameraRig:
    """C cameras around the scene (PanopticSports-like), ``radius`` m from (0, 0.9, 0), f = focal * W."""
    K = np.array([[focal * W, 0, W / 2], [0, focal * W, H / 2], [0, 0, 1.0]])
    Vs = []
    for c in range(C):
        a = 2 * np.pi * c / C
        el = np.radians(10 + 25 * ((c * 7) % 5) / 4)
        eye = np.array([0.0, 0.9, 0.0]) + radius * np.array(
            [np.cos(el) * np.cos(a), np.sin(el), np.cos(el) * np.sin(a)]
        )
        Vs.append(look_at_viewmat(eye, (0.0, 0.9, 0.0), up=(0.0, 1.0, 0.0)))
    return CameraRig.from_arrays(Ks=np.stack([K] * C), viewmats=np.stack(Vs), width=W, height=H)


def forward_rig(C, W, H, *, radius=5.0, focal=0.6) -> CameraRig:
    """C forward-facing cameras (N3DV-like) on a +-25 deg arc, ``radius`` m from (0, 0.9, 0), f = focal * W."""
    K = np.array([[focal * W, 0, W / 2], [0, focal * W, H / 2], [0, 0, 1.0]])
    Vs = []
    for c in range(C):
        a = np.radians(-25 + 50 * c / max(C - 1, 1))
        el = np.radians(5 + 6 * ((c * 3) % 4) / 3)
        eye = np.array([0.0, 0.9, 0.0]) + radius * np.array(
            [np.sin(a) * np.cos(el), np.sin(el), -np.cos(a) * np.cos(el)]
        )
        Vs.append(look_at_viewmat(eye, (0.0, 0.9, 0.0), up=(0.0, 1.0, 0.0)))
    return CameraRig.from_arrays(Ks=np.stack([K] * C), viewmats=np.stack(Vs), width=W, height=H)


# ---------------------------------------------------------------------------------------------- validation
def _numpy_project(g: Gaussians, K, V, W, H, near=0.01):
    """Independent float64 projection of all Gaussians into one camera (vectorised over Gaussians)."""
    means, q = g.means_numpy().astype(np.float64), g.quats_numpy().astype(np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    Rq = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )
    M = Rq * np.exp(g.log_scales.numpy().astype(np.float64))[:, None, :]
    R, t = V[:3, :3], V[:3, 3]
    p = means @ R.T + t
    zc = p[:, 2]
    ok = zc >= near
    zs = np.where(ok, zc, 1.0)
    cov = R @ (M @ M.transpose(0, 2, 1)) @ R.T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tx = np.clip(p[:, 0] / zs, -0.65 * W / fx, 0.65 * W / fx)
    ty = np.clip(p[:, 1] / zs, -0.65 * H / fy, 0.65 * H / fy)
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = fx / zs, -fx * tx / zs
    J[:, 1, 1], J[:, 1, 2] = fy / zs, -fy * ty / zs
    c2 = J @ cov @ J.transpose(0, 2, 1) + 0.3 * np.eye(2)
    a, b, c = c2[:, 0, 0], c2[:, 0, 1], c2[:, 1, 1]
    det = a * c - b * b
    ok &= det > 0
    det = np.where(ok, det, 1.0)
    u, v = fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy
    r = np.ceil(3 * np.sqrt(0.5 * (a + c) + np.sqrt(np.maximum(0.25 * (a + c) ** 2 - det, 0))))
    tw, th = -(-W // 16), -(-H // 16)
    x0, x1 = np.clip(np.floor((u - r) / 16), 0, tw), np.clip(np.floor((u + r) / 16) + 1, 0, tw)
    y0, y1 = np.clip(np.floor((v - r) / 16), 0, th), np.clip(np.floor((v + r) / 16) + 1, 0, th)
    ok &= (x1 > x0) & (y1 > y0)
    opac = 1 / (1 + np.exp(-g.opacity_logits.numpy().astype(np.float64)))
    return dict(ok=ok, u=u, v=v, A=c / det, B=-b / det, C=a / det, o=opac, z=zc, x0=x0, x1=x1, y0=y0, y1=y1)


def _numpy_pixel(P, i, j):
    """Front-to-back compositing of pixel (i, j) from the projection ``P``: (depth, alpha)."""
    tx, ty = j // 16, i // 16
    sel = np.flatnonzero(P["ok"] & (P["x0"] <= tx) & (tx < P["x1"]) & (P["y0"] <= ty) & (ty < P["y1"]))
    sel = sel[np.argsort(P["z"][sel], kind="stable")]
    T, wz, ws = 1.0, 0.0, 0.0
    for k in sel:
        dx, dy = P["u"][k] - (j + 0.5), P["v"][k] - (i + 0.5)
        s = 0.5 * (P["A"][k] * dx * dx + P["C"][k] * dy * dy) + P["B"][k] * dx * dy
        if s < 0:
            continue
        al = min(0.99, P["o"][k] * math.exp(-s))
        if al < 1 / 255:
            continue
        if T * (1 - al) < 1e-4:
            break
        w = al * T
        wz += w * P["z"][k]
        ws += w
        T *= 1 - al
    return (wz / ws if ws > 0 else 0.0), 1 - T


def validate(ras: Rasterizer, g: Gaussians, rig: CameraRig, mode: str, rng) -> dict:
    """Check one configuration before timing it; raises RuntimeError on a failure."""
    out = ras.render(g, rig, mode=mode)
    alpha = out.alpha.numpy()
    depth = None if out.depth is None else out.depth.numpy()
    rgb = None if out.rgb is None else out.rgb.numpy()
    report = {}
    for name, arr in (("alpha", alpha), ("depth", depth), ("rgb", rgb)):
        if arr is not None and not np.all(np.isfinite(arr)):
            raise RuntimeError(f"validation: non-finite values in {name}")
    cover = float((alpha > 0.5).mean())
    report["coverage_alpha_gt_0.5"] = cover
    if not 0.02 < cover <= 1.0:
        raise RuntimeError(f"validation: implausible coverage {cover:.3f}")
    if depth is not None:
        hit = depth[alpha > 0.5]
        med = float(np.median(hit))
        report["median_depth_m"] = med
        if not 2.0 < med < 9.0:
            raise RuntimeError(f"validation: median depth {med:.2f} m is not near the 5 m camera distance")
    if rgb is not None:
        report["mean_rgb"] = float(rgb.mean())
        if not 0.05 < report["mean_rgb"] < 1.0:
            raise RuntimeError(f"validation: implausible mean colour {report['mean_rgb']:.3f}")
    # batched == one camera at a time (first, middle, last camera)
    one = Rasterizer(ras.device)
    worst = 0.0
    for c in sorted({0, len(rig) // 2, len(rig) - 1}):
        o = one.render(g, rig.subset([c]), mode=mode)
        worst = max(worst, float(np.abs(o.alpha.numpy()[0] - alpha[c]).max()))
        if depth is not None:
            worst = max(worst, float(np.abs(o.depth.numpy()[0] - depth[c]).max()))
    report["batched_vs_single_max_abs"] = worst
    if worst > 1e-5:
        raise RuntimeError(f"validation: batched render differs from per-camera renders by {worst}")
    # independent float64 projection + per-pixel compositing on sampled pixels of two cameras
    da, dd = [], []
    for c in sorted({0, len(rig) - 1}):
        P = _numpy_project(g, rig.Ks[c], rig.viewmats[c], rig.width, rig.height)
        hits = np.argwhere(alpha[c] > 0.05)
        pix = np.concatenate(
            [
                hits[rng.choice(len(hits), min(24, len(hits)), replace=False)] if len(hits) else np.zeros((0, 2), int),
                np.stack([rng.integers(0, rig.height, 8), rng.integers(0, rig.width, 8)], 1),
            ]
        )
        for i, j in pix:
            dz, a = _numpy_pixel(P, int(i), int(j))
            da.append(abs(a - alpha[c, i, j]))
            if depth is not None and a > 0.05:
                dd.append(abs(dz - depth[c, i, j]))
    da, dd = np.array(da), np.array(dd)
    report["numpy_pixels"] = int(len(da))
    report["numpy_alpha_abs_p50_max"] = [float(np.median(da)), float(da.max())]
    if dd.size:
        report["numpy_depth_abs_p50_max_m"] = [float(np.median(dd)), float(dd.max())]
    if (
        np.median(da) > 1e-4
        or np.mean(da < 0.02) < 0.95
        or (dd.size and (np.median(dd) > 1e-3 or np.mean(dd < 0.05) < 0.95))
    ):
        raise RuntimeError(f"validation: disagreement with the numpy reference: {report}")
    return report


# ---------------------------------------------------------------------------------------------- timing
def _time(fn, device, runs, warmup):
    for _ in range(warmup):
        fn()
    wp.synchronize_device(device)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        ts.append((time.perf_counter() - t0) * 1e3)
    ts = np.array(ts)
    return {
        "median": float(np.median(ts)),
        "p10": float(np.percentile(ts, 10)),
        "p90": float(np.percentile(ts, 90)),
        "min": float(ts.min()),
        "runs": int(runs),
    }


def run_config(
    name, g, rig, mode, device, runs, warmup, rng, *, loop=False, graph=True, gsplat: GsplatSide | None = None
):
    C, W, H, N = len(rig), rig.width, rig.height, g.count
    ras = Rasterizer(device)
    res = {"name": name, "gaussians": N, "cameras": C, "width": W, "height": H, "mode": mode, "batched": not loop}
    res["validation"] = validate(ras, g, rig, mode, rng)
    res["intersections"] = ras.intersection_count()
    res["capacity"] = ras.capacity
    cam_arrays = rig.warp_arrays(device)
    if loop:
        singles = [rig.subset([c]) for c in range(C)]
        arrays = [s.warp_arrays(device) for s in singles]

        def fn():
            for s, a in zip(singles, arrays):
                ras.render(g, s, mode=mode, camera_arrays=a)
    else:

        def fn():
            ras.render(g, rig, mode=mode, camera_arrays=cam_arrays)

    res["ms"] = _time(fn, device, runs, warmup)
    res["gaussian_pixels_per_s"] = N * C * W * H / (res["ms"]["median"] * 1e-3)
    res["gsplat_h100_ms"] = GSPLAT_H100_MS.get(name)
    if not loop:
        # per-stage device times
        ras.timing = True
        stages: dict[str, list] = {}
        for _ in range(max(runs, 20)):
            fn()
            for k, v in ras.stage_ms.items():
                stages.setdefault(k, []).append(v)
        ras.timing = False
        res["stage_ms_median"] = {k: float(np.median(v)) for k, v in stages.items()}
        if graph:
            res["graph"] = _graph(g, rig, mode, device, cam_arrays, ras, runs, warmup)
    if gsplat is not None:
        try:
            gms = res.get("graph", {}).get("ms", {}).get("median")
            res["gsplat"] = gsplat.run(
                g,
                rig,
                mode,
                near=ras.near,
                ours=our_images(ras, g, rig, mode),
                ours_ms=res["ms"]["median"],
                runs=runs,
                warmup=warmup,
                loop=loop,
                graph_ms=gms,
            )
        except Exception as e:  # noqa: BLE001 - the comparison must not cost the run its own numbers
            res["gsplat"] = {"error": f"{type(e).__name__}: {e}"}
    return res


def run_samples(name, g, rig, device, runs, warmup):
    """Depth at 2x2 points per 16x16 block of every camera (where the MV lift reads it) via sample_depth."""
    C, W, H, N = len(rig), rig.width, rig.height, g.count
    bx, by = np.meshgrid(np.arange(W // 16), np.arange(H // 16), indexing="xy")
    offs = np.array([(4.5, 4.5), (12.5, 4.5), (4.5, 12.5), (12.5, 12.5)])
    pts = (np.stack([bx.ravel() * 16, by.ravel() * 16], 1)[:, None, :] + offs[None]).reshape(-1, 2)
    P1 = len(pts)
    pts_all = np.tile(pts, (C, 1)).astype(np.float32)
    cams = np.repeat(np.arange(C), P1).astype(np.int32)
    ras = Rasterizer(device)
    full = ras.render(g, rig, mode="depth")
    ref_d, ref_a = full.depth.numpy(), full.alpha.numpy()
    wpts = wp.array(pts_all, dtype=wp.vec2, device=device)
    wcam = wp.array(cams, dtype=wp.int32, device=device)
    out = ras.sample_depth(g, rig, wpts, wcam)
    ii, jj = (pts_all[:, 1] - 0.5).astype(int), (pts_all[:, 0] - 0.5).astype(int)
    err = max(
        float(np.abs(out.depth.numpy() - ref_d[cams, ii, jj]).max()),
        float(np.abs(out.alpha.numpy() - ref_a[cams, ii, jj]).max()),
    )
    if err > 1e-5:
        raise RuntimeError(f"validation: sample_depth differs from the depth render at pixel centres by {err}")
    res = {
        "name": name,
        "gaussians": N,
        "cameras": C,
        "width": W,
        "height": H,
        "mode": "sample_depth",
        "points": int(len(cams)),
        "validation": {"sample_vs_render_max_abs": err},
        "intersections": ras.intersection_count(),
        "capacity": ras.capacity,
    }
    cam_arrays = rig.warp_arrays(device)
    res["ms"] = _time(lambda: ras.sample_depth(g, rig, wpts, wcam, camera_arrays=cam_arrays), device, runs, warmup)
    res["gaussian_pixels_per_s"] = N * len(cams) / (res["ms"]["median"] * 1e-3)
    ras.timing = True
    stages: dict[str, list] = {}
    for _ in range(max(runs, 20)):
        ras.sample_depth(g, rig, wpts, wcam, camera_arrays=cam_arrays)
        for k, v in ras.stage_ms.items():
            stages.setdefault(k, []).append(v)
    res["stage_ms_median"] = {k: float(np.median(v)) for k, v in stages.items()}
    return res


def _graph(g, rig, mode, device, cam_arrays, eager: Rasterizer, runs, warmup):
    """The same render captured once (no overflow readback) and replayed; checked against the eager render."""
    try:
        gr = Rasterizer(device, check_overflow=False)
        gr.reserve(int(eager.intersection_count() * 1.1) + 1024)
        gr.render(g, rig, mode=mode, camera_arrays=cam_arrays)  # allocate buffers and load modules
        with wp.ScopedCapture(device=device) as cap:
            captured = gr.render(g, rig, mode=mode, camera_arrays=cam_arrays)
        wp.capture_launch(cap.graph)
        wp.synchronize_device(device)
        if gr.overflowed():
            return {"error": "capacity overflow in the captured render"}
        ref = eager.render(g, rig, mode=mode, camera_arrays=cam_arrays).alpha.numpy()
        got = captured.alpha.numpy()
        if not np.array_equal(ref, got):
            return {"error": f"graph replay differs from the eager render by {float(np.abs(ref - got).max())}"}
        out = _time(lambda: wp.capture_launch(cap.graph), device, runs, warmup)
        return {"ms": out}
    except Exception as e:  # graph capture is a bonus measurement: record why it failed
        return {"error": f"{type(e).__name__}: {e}"}


def versions(device) -> dict:
    d = wp.get_device(device)
    info = {
        "python": platform.python_version(),
        "warp": wp.__version__,
        "numpy": np.__version__,
        "codgs_warp": codgs_warp.__version__,
        "platform": platform.platform(),
    }
    dev = {"name": d.name, "alias": d.alias, "is_cuda": d.is_cuda}
    if d.is_cuda:
        dev.update(
            arch=d.arch, sm_count=getattr(d, "sm_count", None), total_memory_gib=round(d.total_memory / 2**30, 1)
        )
        dev["mempool"] = d.is_mempool_enabled
        for key, fn in (("cuda_driver", wp.get_cuda_driver_version), ("cuda_toolkit", wp.get_cuda_toolkit_version)):
            v = fn()
            info[key] = ".".join(map(str, v)) if v else None
    else:
        dev["cpu"] = platform.processor() or platform.machine()
        dev["cpu_count"] = os.cpu_count()
    return {"versions": info, "device": dev}


def write_doc(args, device, results, gsplat_note, *, final: bool) -> dict:
    """The JSON document of the configurations done so far (``complete``: all of them), written to ``--json``."""
    doc = {
        "benchmark": "render",
        "command": " ".join(sys.argv),
        "quick": bool(args.quick),
        "complete": bool(final),
        "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **versions(device),
        "results": results,
    }
    if args.gsplat:
        ran = [r for r in results if "gsplat" in r and "error" not in r["gsplat"]]
        doc["gsplat"] = {
            "ran": bool(ran),
            "version": next((r["gsplat"]["version"] for r in ran), None),
            "skipped": gsplat_note,
            "agreement_limits": AGREEMENT,
            "ratios": {r["name"]: r["gsplat"]["ratio"] for r in ran},
            "agree": {r["name"]: r["gsplat"]["agree"] for r in ran if "agree" in r["gsplat"]},
        }
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        tmp = args.json + ".part"
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=2)
        os.replace(tmp, args.json)
    return doc


def main(argv=None) -> int:
    # Longer than 60 lines: the script's options, then each configuration measured and written in turn; a flat
    # sequence, read top to bottom like the README's description of it.
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--quick", action="store_true", help="small sizes (CPU check of the script)")
    ap.add_argument("--runs", type=int, default=None, help="timed runs per configuration (>= 20; default 30, quick 20)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--only", default=None, help="comma-separated configuration names")
    ap.add_argument("--no-graph", action="store_true", help="skip the CUDA-graph replay measurement")
    ap.add_argument(
        "--gsplat",
        action="store_true",
        help="also render and time gsplat (torch + CUDA + gsplat) on the same "
        "scenes and cameras, check the images agree and report ours / gsplat; skipped with a message where absent",
    )
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    runs = args.runs or (20 if args.quick else 30)
    if runs < 20:
        ap.error("--runs must be >= 20")
    if args.quick:
        pan = dict(n=6000, W=160, H=90, C=5, C4=2)
        n3 = dict(n=5000, W=169, H=127, C=3)
    else:
        pan = dict(n=200_000, W=640, H=360, C=27, C4=4)
        n3 = dict(n=150_000, W=1352, H=1014, C=19)
    rng = np.random.default_rng(0)
    g_pan = capture_scene(pan["n"], wall=False, seed=1, device=device)
    g_n3 = capture_scene(n3["n"], wall=True, seed=2, device=device)
    rig_pan = dome_rig(pan["C"], pan["W"], pan["H"])
    rig_n3 = forward_rig(n3["C"], n3["W"], n3["H"])
    configs = [
        ("panoptic_depth27", g_pan, rig_pan, "depth", False),
        ("panoptic_depth27_loop", g_pan, rig_pan, "depth", True),
        ("panoptic_rgbdepth27", g_pan, rig_pan, "rgb+depth", False),
        (
            "panoptic_rgb4",
            g_pan,
            rig_pan.subset(range(0, pan["C"], max(1, pan["C"] // pan["C4"]))[: pan["C4"]]),
            "rgb",
            False,
        ),
        ("n3dv_depth19", g_n3, rig_n3, "depth", False),
        ("panoptic_samples27", g_pan, rig_pan, "samples", False),
    ]
    only = set(args.only.split(",")) if args.only else None
    gs, gsplat_note = None, None
    if args.gsplat:
        gsplat_note = gsplat_unavailable(device)
        if gsplat_note is None:
            gs = torch_side()
            print(f"gsplat {gs.version}: side by side with ours (its CUDA compiles at the first call)")
        else:
            print(f"--gsplat: skipped: {gsplat_note}")
    results = []
    for name, g, rig, mode, loop in configs:
        if only and name not in only:
            continue
        if mode == "samples":
            r = run_samples(name, g, rig, device, runs, args.warmup)
        else:
            r = run_config(
                name, g, rig, mode, device, runs, args.warmup, rng, loop=loop, graph=not args.no_graph, gsplat=gs
            )
        results.append(r)
        gr = r.get("graph", {})
        gtxt = f", graph {gr['ms']['median']:.3f} ms" if "ms" in gr else (f", graph: {gr['error']}" if gr else "")
        st = " ".join(f"{k} {v:.3f}" for k, v in r.get("stage_ms_median", {}).items())
        print(
            f"{name:22s} N={r['gaussians']} C={r['cameras']} {r['width']}x{r['height']} {mode:9s} "
            f"{r['ms']['median']:.3f} ms (p10 {r['ms']['p10']:.3f}, p90 {r['ms']['p90']:.3f}) "
            f"{r['gaussian_pixels_per_s']:.3g} G*px/s, {r['intersections']} isects{gtxt}"
        )
        if st:
            print(f"{'':22s} stages ms: {st}")
        gsr = r.get("gsplat")
        if gsr:
            if "error" in gsr:
                print(f"{'':22s} gsplat: error: {gsr['error']}; no gsplat for the remaining configurations")
                gs, gsplat_note = (
                    None,
                    f"failed at {name}: {gsr['error']}",
                )  # e.g. its CUDA did not compile: do not retry
            else:
                agree = (
                    ""
                    if "agree" not in gsr
                    else ("images agree" if gsr["agree"] else "IMAGES DISAGREE (see agreement_* in the JSON)")
                )
                print(
                    f"{'':22s} gsplat {gsr['best_ms']:.3f} ms ({gsr['best']}); ours / gsplat = {gsr['ratio']:.2f}"
                    + (f", graph / gsplat = {gsr['ratio_graph']:.2f}" if "ratio_graph" in gsr else "")
                    + (f"; {agree}" if agree else "")
                )
        write_doc(args, device, results, gsplat_note, final=False)  # a run stopped by a time limit keeps the rows done
    write_doc(args, device, results, gsplat_note, final=True)
    if args.json:
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
