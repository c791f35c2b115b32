"""``codgs-warp render``: render a built-in procedural scene (or a PLY) for a small camera rig to PNG files.

The demo scene (world frame y up, metres): a checkerboard floor (y = 0), a striped back wall (z = 2) and a
sphere of radius 0.5 m at (0, 0.6, 0) with view-dependent (degree-1 SH) colour, all made of flat surface
Gaussians; cameras on an arc 4 m from the scene centre looking at it.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .._warp import get_device
from ..cameras import CameraRig
from ..gaussians import Gaussians, rgb_to_sh
from ..rendering import render
from ..synth.geometry import look_at_viewmat

__all__ = ["demo_scene", "demo_rig", "register"]


def _quat_z_to(normals: np.ndarray) -> np.ndarray:
    """wxyz quaternions [N,4] rotating local +z onto the unit ``normals`` [N,3]."""
    z = np.array([0.0, 0.0, 1.0])
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    axis = np.cross(z, n)
    w = 1.0 + n @ z
    q = np.concatenate([w[:, None], axis], axis=1)
    flip = w < 1e-8  # n = -z: rotate by pi about x
    q[flip] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def demo_scene(num_gaussians: int = 6000, *, seed: int = 0, device=None) -> Gaussians:
    """The built-in scene of about ``num_gaussians`` flat Gaussians (floor 45%, wall 30%, sphere 25%)."""
    if num_gaussians < 30:
        raise ValueError(f"demo_scene: 'num_gaussians' must be at least 30, got {num_gaussians}")
    rng = np.random.default_rng(seed)
    n_floor, n_wall = int(0.45 * num_gaussians), int(0.30 * num_gaussians)
    n_sphere = num_gaussians - n_floor - n_wall
    parts = [  # (means, normals, tangent sigma, rgb, sh1); the floor draws from rng first, then the wall
        _plane(
            rng,
            n_floor,
            np.array([-2.0, 0.0, -2.0]),
            np.array([4.0, 0.0, 0.0]),
            np.array([0.0, 0.0, 4.0]),
            np.array([0.0, 1.0, 0.0]),
            _checker,
        ),
        _plane(
            rng,
            n_wall,
            np.array([-2.0, 0.0, 2.0]),
            np.array([4.0, 0.0, 0.0]),
            np.array([0.0, 2.0, 0.0]),
            np.array([0.0, 0.0, -1.0]),
            _stripes,
        ),
        _sphere(n_sphere),
    ]
    means = np.concatenate([p[0] for p in parts])
    normals = np.concatenate([p[1] for p in parts])
    tangent = np.concatenate([np.full(len(p[0]), p[2]) for p in parts])
    rgb = np.concatenate([p[3] for p in parts])
    n = len(means)
    sh = np.zeros((n, 4, 3), np.float32)
    sh[:, 0, :] = rgb_to_sh(np.clip(rgb, 0, 1))
    sh[len(means) - n_sphere :, 1:, :] = parts[-1][4]
    scales = np.stack([tangent, tangent, np.full(n, 1e-3)], 1)
    return Gaussians.from_arrays(
        means=means, quats=_quat_z_to(normals), scales=scales, opacities=np.full(n, 0.95), sh=sh, device=device
    )


def _plane(rng, n: int, origin, du, dv, normal, color_fn) -> tuple:
    """One flat part of the demo scene: ``n`` Gaussians on a jittered grid over the parallelogram ``origin + a du +
    b dv`` (a, b in [0, 1], metres), facing ``normal``, coloured by ``color_fn(a, b)`` -> [n,3] RGB; returns (means
    [n,3], normals [n,3], tangent sigma m, rgb [n,3], None: no SH sheen)."""
    side = int(np.ceil(np.sqrt(n * np.linalg.norm(du) / np.linalg.norm(dv))))
    other = int(np.ceil(n / side))
    a, b = np.meshgrid((np.arange(side) + 0.5) / side, (np.arange(other) + 0.5) / other, indexing="ij")
    a = (a.ravel() + rng.uniform(-0.3, 0.3, a.size) / side)[:n]
    b = (b.ravel() + rng.uniform(-0.3, 0.3, b.size) / other)[:n]
    means = origin + a[:, None] * du + b[:, None] * dv
    spacing = np.linalg.norm(du) / side
    return (means, np.broadcast_to(normal, means.shape), 0.6 * spacing, color_fn(a, b), None)


def _checker(a, b) -> np.ndarray:
    """The floor's colours: a 16 x 16 checkerboard over (a, b) in [0, 1], [n,3] RGB."""
    c = ((np.floor(a * 16) + np.floor(b * 16)) % 2)[:, None]
    return c * np.array([0.85, 0.85, 0.8]) + (1 - c) * np.array([0.15, 0.2, 0.3])


def _stripes(a, b) -> np.ndarray:
    """The wall's colours: six vertical stripes along a, darker towards b = 0, [n,3] RGB."""
    t = 0.5 + 0.5 * np.sin(a * 2 * np.pi * 6)[:, None]
    return t * np.array([0.9, 0.4, 0.1]) + (1 - t) * np.array([0.2, 0.5, 0.8]) * (0.6 + 0.4 * b[:, None])


def _sphere(n: int) -> tuple:
    """The demo sphere (radius 0.5 m at (0, 0.6, 0)): ``n`` Fibonacci points coloured by latitude, with a degree-1
    SH sheen that follows the view direction; returns (means, normals, tangent sigma, rgb, sh1 [n,3,3])."""
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    nrm = np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], 1)
    centre, radius = np.array([0.0, 0.6, 0.0]), 0.5
    lat = (nrm[:, 1:2] + 1) / 2
    rgb = lat * np.array([0.95, 0.8, 0.2]) + (1 - lat) * np.array([0.7, 0.1, 0.4])
    sh1 = np.zeros((n, 3, 3))
    sh1[:, 0, :] = -0.3 * nrm[:, 1:2]  # y term, brighter seen from above
    sh1[:, 2, :] = -0.3 * nrm[:, 0:1]  # x term
    spacing = radius * np.sqrt(4 * np.pi / n)
    return (centre + radius * nrm, nrm, 0.6 * spacing, rgb, sh1)


def demo_rig(num_cameras: int = 4, *, width: int = 320, height: int = 180, fov_deg: float = 60.0) -> CameraRig:
    """``num_cameras`` cameras on an arc (radius 4 m, 1.2 m high) facing the demo scene."""
    if num_cameras < 1:
        raise ValueError(f"demo_rig: 'num_cameras' must be >= 1, got {num_cameras}")
    if width < 1 or height < 1:
        raise ValueError(f"demo_rig: image size {width}x{height} is not positive")
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    angles = np.linspace(-0.6, 0.6, num_cameras) if num_cameras > 1 else np.zeros(1)
    Vs = [look_at_viewmat((4 * np.sin(a), 1.2, -4 * np.cos(a)), (0.0, 0.5, 0.5), up=(0.0, 1.0, 0.0)) for a in angles]
    return CameraRig.from_arrays(Ks=np.stack([K] * num_cameras), viewmats=np.stack(Vs), width=width, height=height)


def _depth_to_color(depth: np.ndarray) -> np.ndarray:
    """[H,W] metres -> uint8 [H,W,3] RGB (turbo, near = warm; black where nothing is hit)."""
    import matplotlib  # deferred: keeps `codgs-warp --help` free of matplotlib

    hit = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if hit.any():
        lo, hi = np.percentile(depth[hit], [1, 99])
        t = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
        rgb = matplotlib.colormaps["turbo"](1 - t)[..., :3]
        out[hit] = (rgb[hit] * 255 + 0.5).astype(np.uint8)
    return out


def _write_png(path: str, rgb_u8: np.ndarray) -> None:
    """Write ``rgb_u8`` (uint8 [H,W,3] RGB) to ``path`` as a PNG; OSError when it cannot be written."""
    import cv2  # deferred: keeps `codgs-warp --help` free of cv2

    if not cv2.imwrite(path, np.ascontiguousarray(rgb_u8[..., ::-1])):
        raise OSError(f"{path}: could not write the PNG")


def register(subparsers) -> None:
    """Add ``render``: the scene, the rig's size, the mode and background, the device."""
    p = subparsers.add_parser(
        "render",
        help="render the built-in demo scene (or a PLY) to PNG files for a small camera rig",
        description="Render the built-in procedural scene (floor, wall, sphere of flat Gaussians) or an INRIA "
        "3DGS PLY with the tile-binned Warp rasterizer, for cameras on an arc, and write one PNG per camera "
        "and output (rgb, depth).",
    )
    p.add_argument("--out", default="render_out", help="output folder (default: render_out)")
    p.add_argument("--ply", default=None, help="render this INRIA 3DGS PLY instead of the demo scene")
    p.add_argument("--cameras", type=int, default=4, help="number of cameras (default 4)")
    p.add_argument("--width", type=int, default=320, help="image width, px (default 320)")
    p.add_argument("--height", type=int, default=180, help="image height, px (default 180)")
    p.add_argument("--gaussians", type=int, default=6000, help="Gaussians in the demo scene (default 6000)")
    p.add_argument("--mode", default="rgb+depth", choices=["rgb+depth", "rgb", "depth"])
    p.add_argument("--background", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("R", "G", "B"))
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: CUDA if present)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-ply", default=None, help="also write the demo scene as an INRIA PLY here")
    p.set_defaults(func=_run)


def _run(args) -> int:
    """``codgs-warp render``: the scene (demo or PLY) rendered for the demo rig, one PNG per camera and output."""
    device = get_device(args.device)
    if args.ply:
        g = Gaussians.load_ply(args.ply, device=device)
    else:
        g = demo_scene(args.gaussians, seed=args.seed, device=device)
        if args.save_ply:
            g.save_ply(args.save_ply)
    rig = demo_rig(args.cameras, width=args.width, height=args.height)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    out = render(g, rig, mode=args.mode, device=device, background=tuple(args.background))
    rgb, depth = out.rgb, out.depth
    ms = (time.perf_counter() - t0) * 1e3
    written = []
    for c, name in enumerate(rig.names):
        if rgb is not None:
            path = os.path.join(args.out, f"{name}_rgb.png")
            _write_png(path, (np.clip(rgb[c], 0, 1) * 255 + 0.5).astype(np.uint8))
            written.append(path)
        if depth is not None:
            path = os.path.join(args.out, f"{name}_depth.png")
            _write_png(path, _depth_to_color(depth[c]))
            written.append(path)
    print(
        f"rendered {g.count} Gaussians for {len(rig)} cameras at {rig.width}x{rig.height} on {device} "
        f"in {ms:.1f} ms (first call includes kernel compilation); wrote {len(written)} PNGs to {args.out}"
    )
    return 0
