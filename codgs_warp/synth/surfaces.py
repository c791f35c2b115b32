"""Surface samplers: stratified points on primitive surfaces with their tangent frames.

Every sampler returns a :class:`SurfaceSamples` in the primitive's own frame: points on the surface at about
``spacing`` metres from their neighbours (jittered grids, so that there is neither a regular lattice nor
clumping) and an orthonormal frame per point whose columns are (tangent 1, tangent 2, outward normal).
:func:`splats_from_samples` turns samples into flat Gaussians: two large axes in the tangent plane, a thin
normal axis, and a random spin about the normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import quat_from_matrix

__all__ = [
    "SurfaceSamples",
    "sample_box",
    "sample_capsule",
    "sample_cylinder",
    "sample_disk",
    "sample_rect",
    "sample_sphere",
    "sample_dome",
    "concat_samples",
    "splats_from_samples",
]


@dataclass
class SurfaceSamples:
    """Points on a surface.

    Attributes:
        points: [n,3] metres, in the primitive's frame.
        frames: [n,3,3] rotation matrices, columns (t1, t2, normal), normal pointing out of the surface.
        spacing: the nominal distance between neighbouring points, metres.
        uv: [n,2] surface parameters (metres along the surface) where the primitive has them (rect), else None.
    """

    points: np.ndarray
    frames: np.ndarray
    spacing: float
    uv: np.ndarray | None = None

    def __len__(self) -> int:
        return self.points.shape[0]

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "SurfaceSamples":
        """The samples moved by the rigid transform x -> R x + t."""
        R = np.asarray(R, dtype=np.float64)
        return SurfaceSamples(
            self.points @ R.T + np.asarray(t, dtype=np.float64),
            np.einsum("ij,njk->nik", R, self.frames),
            self.spacing,
            self.uv,
        )


def _frames_from_normals(normals: np.ndarray) -> np.ndarray:
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    ref = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    t1 = np.cross(ref, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return np.stack([t1, t2, n], axis=2)


def _jittered_grid(a: float, b: float, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """[n,2] points covering [0,a]x[0,b] on a grid of about ``spacing`` with +-0.35 spacing of jitter."""
    nu = max(1, int(round(a / spacing)))
    nv = max(1, int(round(b / spacing)))
    du, dv = a / nu, b / nv
    u, v = np.meshgrid((np.arange(nu) + 0.5) * du, (np.arange(nv) + 0.5) * dv, indexing="ij")
    uv = np.stack([u.ravel(), v.ravel()], 1)
    uv += rng.uniform(-0.35, 0.35, uv.shape) * np.array([du, dv])
    return uv


def sample_rect(size_u: float, size_v: float, spacing: float, rng: np.random.Generator) -> SurfaceSamples:
    """A rectangle in the local x-y plane, centred at the origin, normal +z; ``uv`` in [0,size]."""
    uv = _jittered_grid(size_u, size_v, spacing, rng)
    pts = np.zeros((uv.shape[0], 3))
    pts[:, 0] = uv[:, 0] - size_u / 2
    pts[:, 1] = uv[:, 1] - size_v / 2
    frames = np.broadcast_to(np.eye(3), (uv.shape[0], 3, 3)).copy()
    return SurfaceSamples(pts, frames, spacing, uv)


def sample_disk(radius: float, spacing: float, rng: np.random.Generator) -> SurfaceSamples:
    """A disk of ``radius`` in the local x-y plane, normal +z."""
    s = sample_rect(2 * radius, 2 * radius, spacing, rng)
    keep = np.linalg.norm(s.points[:, :2], axis=1) <= radius
    return SurfaceSamples(s.points[keep], s.frames[keep], spacing, s.uv[keep])


def sample_sphere(radius: float, spacing: float, rng: np.random.Generator) -> SurfaceSamples:
    """A sphere at the origin (Fibonacci lattice, randomly rotated), normals outward."""
    n = max(8, int(round(4 * np.pi * radius**2 / spacing**2)))
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i + rng.uniform(0, 2 * np.pi)
    d = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return SurfaceSamples(d * radius, _frames_from_normals(d), spacing)


def sample_dome(radius: float, spacing: float, rng: np.random.Generator, *, min_elev: float = -0.05) -> SurfaceSamples:
    """The upper part of a sphere (elevation >= ``min_elev`` radians) with normals pointing inwards,
    as the inside of a capture dome seen from within."""
    s = sample_sphere(radius, spacing, rng)
    keep = s.points[:, 2] >= radius * np.sin(min_elev)
    pts = s.points[keep]
    return SurfaceSamples(pts, _frames_from_normals(-pts), spacing)


def sample_cylinder(
    radius: float, height: float, spacing: float, rng: np.random.Generator, *, caps: bool = True
) -> SurfaceSamples:
    """A cylinder about local +z from z=0 to z=height (with flat caps when ``caps``), normals outward."""
    circ = 2 * np.pi * radius
    uv = _jittered_grid(circ, height, spacing, rng)
    ang = uv[:, 0] / radius
    nrm = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    pts = np.stack([radius * np.cos(ang), radius * np.sin(ang), uv[:, 1]], 1)
    parts = [SurfaceSamples(pts, _frames_from_normals(nrm), spacing)]
    if caps:
        for z, sign in ((0.0, -1.0), (height, 1.0)):
            d = sample_disk(radius, spacing, rng)
            p = d.points.copy()
            p[:, 2] = z
            parts.append(SurfaceSamples(p, _frames_from_normals(np.tile([0.0, 0.0, sign], (len(p), 1))), spacing))
    return concat_samples(parts)


def sample_capsule(radius: float, length: float, spacing: float, rng: np.random.Generator) -> SurfaceSamples:
    """A capsule along local -z from the origin (a limb hanging from its joint): cylinder of ``length`` between
    two hemispheres of ``radius``; the surface spans z in [-length - radius, radius]."""
    cyl = sample_cylinder(radius, length, spacing, rng, caps=False)
    cyl = SurfaceSamples(cyl.points - np.array([0.0, 0.0, length]), cyl.frames, spacing)
    sph = sample_sphere(radius, spacing, rng)
    top = sph.points[:, 2] >= 0
    bottom = ~top
    p_top = sph.points[top]
    p_bot = sph.points[bottom] - np.array([0.0, 0.0, length])
    return concat_samples(
        [cyl, SurfaceSamples(p_top, sph.frames[top], spacing), SurfaceSamples(p_bot, sph.frames[bottom], spacing)]
    )


def sample_box(size, spacing: float, rng: np.random.Generator, *, bottom: bool = True) -> SurfaceSamples:
    """An axis-aligned box of ``size`` (sx, sy, sz) centred at the origin, normals outward (no bottom face when
    ``bottom`` is False: a box resting on the floor)."""
    sx, sy, sz = (float(v) for v in size)
    parts = []
    faces = [  # (normal axis, sign, extent along face u, along face v)
        (0, 1, sy, sz),
        (0, -1, sy, sz),
        (1, 1, sx, sz),
        (1, -1, sx, sz),
        (2, 1, sx, sy),
        (2, -1, sx, sy),
    ]
    half = np.array([sx, sy, sz]) / 2
    for axis, sign, a, b in faces:
        if axis == 2 and sign < 0 and not bottom:
            continue
        r = sample_rect(a, b, spacing, rng)
        others = [i for i in range(3) if i != axis]
        p = np.zeros_like(r.points)
        p[:, others[0]] = r.points[:, 0]
        p[:, others[1]] = r.points[:, 1]
        p[:, axis] = sign * half[axis]
        nrm = np.zeros_like(p)
        nrm[:, axis] = sign
        parts.append(SurfaceSamples(p, _frames_from_normals(nrm), spacing))
    return concat_samples(parts)


def concat_samples(parts: list[SurfaceSamples]) -> SurfaceSamples:
    """The union of several samples (spacing of the first; uv dropped unless all have it)."""
    uv = np.concatenate([p.uv for p in parts]) if all(p.uv is not None for p in parts) else None
    return SurfaceSamples(
        np.concatenate([p.points for p in parts]), np.concatenate([p.frames for p in parts]), parts[0].spacing, uv
    )


def splats_from_samples(
    s: SurfaceSamples,
    rng: np.random.Generator,
    *,
    tangent_factor: float = 0.7,
    thickness: float = 0.08,
    opacity: tuple[float, float] = (0.9, 0.99),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat Gaussians on the samples.

    Returns:
        quats [n,4] wxyz: the frame spun by a random angle about its normal (the Gaussian's local z is the normal);
        scales [n,3] metres: tangent axes ``tangent_factor * spacing`` (x0.8-1.25 each, so that the surface is
        covered without holes), normal axis ``thickness`` times the smaller tangent axis;
        opacities [n] in ``opacity``.
    """
    n = len(s)
    spin = rng.uniform(0, 2 * np.pi, n)
    c, si = np.cos(spin), np.sin(spin)
    Rz = np.zeros((n, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -si, si, c, 1.0
    quats = quat_from_matrix(np.einsum("nij,njk->nik", s.frames, Rz))
    st = tangent_factor * s.spacing * rng.uniform(0.8, 1.25, (n, 2))
    scales = np.concatenate([st, thickness * st.min(1, keepdims=True)], 1)
    opac = rng.uniform(opacity[0], opacity[1], n)
    return quats, scales, opac
