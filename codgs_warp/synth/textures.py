"""Procedural solid textures with natural-image statistics, evaluated at the Gaussians' rest positions.

Every texture is a function of a point in the part's local frame (metres), so it moves with its surface.
The building blocks give what a block-matching motion search needs to behave as on real video: detail at
many scales with a 1/f amplitude spectrum (:func:`fbm`), sharp edges (tiles, stripes, blobs) and smooth
shading, never flat colours nor white noise. ``min_wavelength`` (metres) is the finest detail a texture may
carry; the builders set it to about two Gaussian spacings so that a texture never aliases on its Gaussians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Texture", "fbm", "value_noise", "make_texture", "TEXTURE_KINDS", "SMOOTH_KIND"]

TEXTURE_KINDS = ("tiles", "panels", "wood", "stripes", "plaid", "blobs", "marble", "skin", "fabric")
SMOOTH_KIND = "smooth"
"""The kind of the smooth textures (``SynthPreset.textures = "smooth"``): the scene replaces every texture's kind by it,
keeping its palette and scale. Not one of :data:`TEXTURE_KINDS`, whose kinds all have natural-image statistics."""


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice point -> pseudo-random value in [-1, 1] (a 32-bit integer hash, vectorised)."""
    h = (
        (ix.astype(np.int64) * 73856093)
        ^ (iy.astype(np.int64) * 19349663)
        ^ (iz.astype(np.int64) * 83492791)
        ^ (seed * 2654435761)
    )
    h = h & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = (h >> 16) ^ h
    return (h & 0xFFFFFF).astype(np.float64) / float(0x7FFFFF) - 1.0


def value_noise(p: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth 3D value noise at points ``p`` [N,3] (lattice spacing 1) -> [N] in about [-1, 1]."""
    p = np.asarray(p, dtype=np.float64)
    i0 = np.floor(p)
    f = p - i0
    u = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)  # quintic fade: C2-continuous
    i0 = i0.astype(np.int64)
    out = np.zeros(p.shape[0])
    for dx in (0, 1):
        wx = u[:, 0] if dx else 1.0 - u[:, 0]
        for dy in (0, 1):
            wy = u[:, 1] if dy else 1.0 - u[:, 1]
            for dz in (0, 1):
                wz = u[:, 2] if dz else 1.0 - u[:, 2]
                out += wx * wy * wz * _hash3(i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz, seed)
    return out


def fbm(
    p: np.ndarray, *, base_wavelength: float, min_wavelength: float, seed: int = 0, gain: float = 0.5
) -> np.ndarray:
    """Fractional Brownian motion: octaves of value noise from ``base_wavelength`` down to ``min_wavelength``
    (metres), amplitude ``gain`` per octave (0.5 gives the 1/f amplitude spectrum of natural images).

    Args:
        p: [N,3] points, metres.
    Returns:
        [N] values, normalised to unit standard deviation over the octaves' amplitudes (about [-2, 2]).
    """
    p = np.asarray(p, dtype=np.float64)
    out = np.zeros(p.shape[0])
    amp, total, wl, o = 1.0, 0.0, float(base_wavelength), 0
    rot = np.array([[0.8, 0.36, -0.48], [-0.6, 0.48, -0.64], [0.0, 0.8, 0.6]])  # decorrelates octaves
    q = p.copy()
    while True:
        out += amp * value_noise(q / wl + 17.31 * o, seed + 101 * o)
        total += amp * amp
        o += 1
        wl *= 0.5
        amp *= gain
        q = q @ rot.T
        if wl < min_wavelength or o >= 10:
            break
    return out / np.sqrt(total) * 1.7  # value noise has std ~0.35 per octave


def _smoothstep(e0, e1, x):
    """Hermite step of ``x`` from 0 at ``e0`` to 1 at ``e1`` (C1-continuous)."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _mix(pal: np.ndarray, a: int, b: int, t: np.ndarray) -> np.ndarray:
    """[N,3]: palette colour ``a`` blended towards colour ``b`` by ``t`` [N] in [0, 1]."""
    return pal[a][None] * (1.0 - t[:, None]) + pal[b][None] * t[:, None]


def _tiles(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Square tiles with dark grout, per-tile tint, stains."""
    cell = np.floor(p[:, :2] / s)
    frac = p[:, :2] / s - cell
    edge = np.minimum(frac, 1.0 - frac).min(1) * s
    grout = 1.0 - _smoothstep(0.004, 0.004 + mw, edge)
    tint = _hash3(cell[:, 0], cell[:, 1], np.zeros_like(cell[:, 0]), sd)
    col = _mix(pal, 0, 1, 0.5 + 0.5 * tint)
    col = col * (1.0 + 0.18 * detail)[:, None]
    col = col * (1.0 - grout)[:, None] + pal[2][None] * grout[:, None]
    return col


def _panels(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Large panels with seams and a few bright markers (a capture dome's interior)."""
    ang = np.arctan2(p[:, 1], p[:, 0])
    r = np.linalg.norm(p, axis=1)
    elev = np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1, 1))
    u, v = ang * r / s, elev * r / s
    cu, cv = np.floor(u), np.floor(v)
    fu, fv = u - cu, v - cv
    seam = 1.0 - _smoothstep(0.01, 0.01 + mw / s, np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv)))
    tint = _hash3(cu, cv, np.zeros_like(cu), sd)
    col = _mix(pal, 0, 1, 0.5 + 0.5 * tint) * (1.0 + 0.12 * detail)[:, None]
    marker = (np.hypot(fu - 0.5, fv - 0.5) < 0.12) & (_hash3(cu, cv, np.ones_like(cu), sd) > 0.6)
    col[marker] = pal[3 % len(pal)]
    col = col * (1.0 - seam)[:, None] + pal[2][None] * seam[:, None]
    return col


def _wood(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Growth rings around a wavy axis plus grain."""
    r = np.hypot(p[:, 0] + 0.3 * s * detail, p[:, 2] + 0.3 * s * fine)
    ring = 0.5 + 0.5 * np.sin(2 * np.pi * r / (0.2 * s) + 2.0 * detail)
    col = _mix(pal, 0, 1, ring) * (1.0 + 0.1 * fine)[:, None]
    return col


def _stripes(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Sharp-edged stripes bent by noise."""
    ph = (p @ np.array([0.3, 0.5, 0.81])) / s + 0.15 * detail
    band = np.floor(ph).astype(np.int64) % 3
    col = pal[band] * (1.0 + 0.15 * fine)[:, None]
    return col


def _plaid(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Two crossing stripe sets (cloth)."""
    a = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * p[:, 0] / s))
    b = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * (p[:, 2] + p[:, 1]) / s))
    col = _mix(pal, 0, 1, 0.5 * (a + b)) * (1.0 + 0.12 * fine)[:, None]
    thin = np.abs(np.sin(2 * np.pi * p[:, 0] / (0.5 * s))) < 0.12
    col[thin] = pal[2]
    return col


def _blobs(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Spots of distinct colour on a noisy ground."""
    cell = np.floor(p / s)
    frac = p / s - cell
    cx = 0.5 + 0.3 * np.stack([_hash3(cell[:, 0], cell[:, 1], cell[:, 2], sd + i) for i in range(3)], 1)
    d = np.linalg.norm(frac - cx, axis=1)
    rad = 0.22 + 0.1 * _hash3(cell[:, 0], cell[:, 1], cell[:, 2], sd + 9)
    spot = 1.0 - _smoothstep(rad - 0.02, rad + 0.02 + mw / s, d)
    which = 1 + (np.abs(_hash3(cell[:, 0], cell[:, 1], cell[:, 2], sd + 5)) * (len(pal) - 1)).astype(np.int64).clip(
        0, len(pal) - 2
    )
    col = pal[0][None] * (1.0 + 0.2 * detail)[:, None]
    col = col * (1.0 - spot)[:, None] + pal[which] * spot[:, None]
    return col


def _marble(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Veins: |sin| of a noise-warped coordinate."""
    v = np.abs(np.sin((p[:, 0] + p[:, 1] * 0.7) / s * 3.0 + 2.5 * detail))
    col = _mix(pal, 1, 0, _smoothstep(0.0, 0.35, v)) * (1.0 + 0.08 * fine)[:, None]
    return col


def _skin(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Low-contrast smooth variation with darker features."""
    col = _mix(pal, 0, 1, 0.5 + 0.25 * detail)
    dark = fine > 1.3
    col[dark] = pal[2]
    return col


def _fabric(p, pal, s: float, sd: int, mw: float, detail, fine) -> np.ndarray:
    """Woven noise with a fine diagonal twill."""
    tw = 0.5 + 0.5 * np.sin(2 * np.pi * (p[:, 0] + p[:, 2]) / max(4 * mw, 0.1 * s))
    col = _mix(pal, 0, 1, np.clip(0.5 + 0.3 * detail, 0, 1)) * (0.85 + 0.15 * tw)[:, None]
    seam = np.abs(np.sin(np.pi * p[:, 2] / s)) < 0.05
    col[seam] = pal[2]
    return col


_PATTERNS = {
    "tiles": _tiles,
    "panels": _panels,
    "wood": _wood,
    "stripes": _stripes,
    "plaid": _plaid,
    "blobs": _blobs,
    "marble": _marble,
    "skin": _skin,
    "fabric": _fabric,
}
"""The pattern of each kind of :data:`TEXTURE_KINDS`: ``(p [N,3] m, palette [P,3], scale m, seed, finest wavelength m,
detail [N], fine [N]) -> [N,3]`` RGB before the final clip (``detail`` / ``fine``: the texture's two fbm layers)."""


@dataclass(frozen=True)
class Texture:
    """A solid texture: ``kind`` in :data:`TEXTURE_KINDS`, a palette of colours and feature sizes.

    Attributes:
        kind: the pattern (one of :data:`TEXTURE_KINDS`, or :data:`SMOOTH_KIND`).
        palette: [P,3] RGB in [0,1], P >= 3.
        scale: the size of the pattern's main feature (tile, stripe period, blob), metres.
        seed: noise seed.
    """

    kind: str
    palette: tuple
    scale: float
    seed: int

    def __call__(self, p: np.ndarray, normals: np.ndarray | None = None, *, min_wavelength: float) -> np.ndarray:
        """Colours at local points ``p`` [N,3] (metres) -> [N,3] RGB in [0.02, 0.98]."""
        p = np.asarray(p, dtype=np.float64)
        pal = np.asarray(self.palette, dtype=np.float64)
        s, sd = self.scale, self.seed
        mw = max(min_wavelength, 1e-4)
        if self.kind == SMOOTH_KIND:  # low-frequency shading between two tones: no edge, no detail finer than 2 scales
            shade = fbm(p, base_wavelength=8.0 * s, min_wavelength=max(mw, 2.0 * s), seed=sd)
            return np.clip(
                pal[0][None] + (pal[1] - pal[0])[None] * np.clip(0.5 + 0.3 * shade, 0.0, 1.0)[:, None], 0.02, 0.98
            )
        detail = fbm(p, base_wavelength=s * 2.0, min_wavelength=mw, seed=sd)
        fine = fbm(p, base_wavelength=max(s * 0.25, 2 * mw), min_wavelength=mw, seed=sd + 7)
        fn = _PATTERNS.get(self.kind)
        if fn is None:
            raise ValueError(f"Texture: unknown kind '{self.kind}', expected one of {TEXTURE_KINDS}")
        return np.clip(fn(p, pal, s, sd, mw, detail, fine), 0.02, 0.98)


def _palette(rng: np.random.Generator, kind: str) -> tuple:
    """A random but plausible palette for ``kind``: [4,3] RGB (two ground tones, a line tone, an accent)."""
    hue = rng.uniform(0, 1)

    def hsv(h, s, v):
        h = (h % 1.0) * 6.0
        i = int(h)
        f = h - i
        p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
        return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i % 6]

    if kind in ("tiles", "panels"):
        return (hsv(hue, 0.15, 0.62), hsv(hue + 0.05, 0.2, 0.78), hsv(hue, 0.1, 0.2), hsv(hue + 0.5, 0.8, 0.95))
    if kind == "wood":
        return (hsv(0.07, 0.6, 0.55), hsv(0.08, 0.5, 0.75), hsv(0.06, 0.7, 0.3), hsv(0.1, 0.4, 0.9))
    if kind == "skin":
        return (hsv(0.06, 0.45, 0.7), hsv(0.05, 0.35, 0.85), hsv(0.03, 0.5, 0.3), hsv(0.0, 0.5, 0.6))
    return (hsv(hue, 0.6, 0.8), hsv(hue + 0.33, 0.7, 0.45), hsv(hue + 0.6, 0.3, 0.15), hsv(hue + 0.15, 0.8, 0.95))


def make_texture(kind: str, rng: np.random.Generator, *, scale: float) -> Texture:
    """A texture of ``kind`` with a random palette and seed drawn from ``rng``; ``scale`` in metres."""
    if kind not in TEXTURE_KINDS:
        raise ValueError(f"make_texture: unknown kind '{kind}', expected one of {TEXTURE_KINDS}")
    return Texture(kind=kind, palette=_palette(rng, kind), scale=float(scale), seed=int(rng.integers(0, 2**20)))
