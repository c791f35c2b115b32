"""The 3D Gaussian scene model and its INRIA 3DGS PLY format.

A :class:`Gaussians` holds, on one Warp device:

==============  ==========================  =====================================================
name            Warp array                  meaning
==============  ==========================  =====================================================
means           ``wp.vec3``   [N]           centres, metres, world frame
quats           ``wp.vec4``   [N]           unit quaternions, (w, x, y, z) order
log_scales      ``wp.vec3``   [N]           natural log of the per-axis standard deviation (m)
opacity_logits  ``float32``   [N]           logit of the opacity in (0, 1)
sh              ``wp.vec3``   [N, K]        spherical-harmonics coefficients, K = (d+1)^2, d<=3
==============  ==========================  =====================================================

The PLY-native forms (log scale, opacity logit) are what is stored, so that a PLY read and written back is
bit-exact.  Colour at view direction ``v`` is ``max(0, sum_k SH_k(v) sh_k + 0.5)`` (INRIA convention);
RGB input is stored as a degree-0 SH: ``sh_0 = (rgb - 0.5) / C0``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import warp as wp

from .ply import read_ply_vertices, write_ply_vertices

__all__ = ["Gaussians", "SH_C0", "rgb_to_sh", "sh_to_rgb"]

SH_C0 = 0.28209479177387814
"""Degree-0 real spherical-harmonic basis constant, 1 / (2 sqrt(pi))."""


def rgb_to_sh(rgb: np.ndarray) -> np.ndarray:
    """RGB in [0,1] ``[..., 3]`` -> degree-0 SH coefficient ``[..., 3]`` (INRIA convention)."""
    return ((np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0).astype(np.float32)


def sh_to_rgb(sh0: np.ndarray) -> np.ndarray:
    """Degree-0 SH coefficient ``[..., 3]`` -> view-independent RGB, clamped at 0."""
    return np.maximum(np.asarray(sh0, dtype=np.float64) * SH_C0 + 0.5, 0.0).astype(np.float32)


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), 1e-7, 1.0 - 1e-7)
    return np.log(p / (1.0 - p)).astype(np.float32)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))).astype(np.float32)


def normalize_quats(quats: np.ndarray, *, what: str = "quats") -> np.ndarray:
    """Normalise wxyz quaternions ``[N,4]`` in float64; a zero-norm quaternion raises ``ValueError``.

    Quaternions already unit to float32 rounding (|norm - 1| < 2e-7) are returned untouched, so that
    normalising is idempotent and a PLY round trip stays bit-exact.
    """
    q = np.asarray(quats, dtype=np.float32).reshape(-1, 4)
    n = np.linalg.norm(q.astype(np.float64), axis=1)
    bad = ~(n > 1e-12)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{what}: quaternion {i} has zero (or non-finite) norm")
    out = q.copy()
    fix = np.abs(n - 1.0) >= 2e-7
    out[fix] = (q[fix].astype(np.float64) / n[fix, None]).astype(np.float32)
    return out


def _check_finite(name: str, arr: np.ndarray, where: str) -> None:
    if not np.all(np.isfinite(arr)):
        idx = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"{where}: property '{name}' has a non-finite value (NaN or Inf) at index {tuple(int(i) for i in idx)}"
        )


@dataclass(eq=False)
class Gaussians:
    """A set of N anisotropic 3D Gaussians on one Warp device (see the module docstring for the fields)."""

    means: wp.array  # wp.vec3 [N] metres, world
    quats: wp.array  # wp.vec4 [N] unit wxyz
    log_scales: wp.array  # wp.vec3 [N] log metres
    opacity_logits: wp.array  # float32 [N]
    sh: wp.array  # wp.vec3 [N, K]

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_arrays(
        cls,
        *,
        means,
        quats,
        scales,
        opacities,
        colors=None,
        sh=None,
        device=None,
    ) -> "Gaussians":
        """Build from numpy-like arrays.

        Args:
            means: [N,3] centres, metres, world.
            quats: [N,4] wxyz rotations (normalised here; a zero quaternion is refused).
            scales: [N,3] per-axis standard deviations, metres, >= 0 (0 gives a flat Gaussian).
            opacities: [N] in [0,1].
            colors: [N,3] RGB in [0,1] (stored as degree-0 SH); exclusive with ``sh``.
            sh: [N,K,3] SH coefficients, K in {1,4,9,16}.
            device: Warp device; None = Warp's default.
        """
        means, scales, opac = _checked_arrays(means, quats, scales, opacities)
        sh_arr = _checked_sh(colors, sh, means.shape[0])
        with np.errstate(divide="ignore"):
            log_scales = np.log(scales).astype(np.float32)
        log_scales = np.maximum(log_scales, np.float32(-30.0))  # zero scale -> exp(-30) m, numerically flat
        return cls.from_native(
            means=means,
            quats=normalize_quats(quats, what="Gaussians.from_arrays: 'quats'"),
            log_scales=log_scales,
            opacity_logits=_logit(opac),
            sh=sh_arr,
            device=device,
        )

    @classmethod
    def from_native(cls, *, means, quats, log_scales, opacity_logits, sh, device=None) -> "Gaussians":
        """Build from the stored forms (no conversion, no normalisation); shapes as in the module docstring."""
        device = wp.get_device(device)
        means = np.ascontiguousarray(means, dtype=np.float32).reshape(-1, 3)
        n = means.shape[0]
        sh = np.ascontiguousarray(sh, dtype=np.float32)
        k = sh.shape[1] if sh.ndim == 3 else (sh.size // (3 * n) if n else 1)
        sh = sh.reshape(n, k, 3)
        return cls(
            means=wp.array(means, dtype=wp.vec3, device=device),
            quats=wp.array(np.ascontiguousarray(quats, dtype=np.float32).reshape(n, 4), dtype=wp.vec4, device=device),
            log_scales=wp.array(
                np.ascontiguousarray(log_scales, dtype=np.float32).reshape(n, 3), dtype=wp.vec3, device=device
            ),
            opacity_logits=wp.array(
                np.ascontiguousarray(opacity_logits, dtype=np.float32).reshape(n), dtype=wp.float32, device=device
            ),
            sh=wp.array(sh, dtype=wp.vec3, device=device),
        )

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def count(self) -> int:
        """Number of Gaussians N."""
        return self.means.shape[0]

    @property
    def device(self):
        return self.means.device

    @property
    def sh_coeffs(self) -> int:
        """K, the number of SH coefficients per colour channel."""
        return self.sh.shape[1]

    @property
    def sh_degree(self) -> int:
        """Spherical-harmonics degree d, K = (d+1)^2."""
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    def means_numpy(self) -> np.ndarray:
        """[N,3] float32 centres, metres."""
        return self.means.numpy().reshape(-1, 3)

    def quats_numpy(self) -> np.ndarray:
        """[N,4] float32 wxyz."""
        return self.quats.numpy().reshape(-1, 4)

    def scales_numpy(self) -> np.ndarray:
        """[N,3] float32 linear scales, metres."""
        return np.exp(self.log_scales.numpy().reshape(-1, 3).astype(np.float64)).astype(np.float32)

    def opacities_numpy(self) -> np.ndarray:
        """[N] float32 opacities in (0,1)."""
        return _sigmoid(self.opacity_logits.numpy())

    def sh_numpy(self) -> np.ndarray:
        """[N,K,3] float32 SH coefficients."""
        return self.sh.numpy().reshape(self.count, self.sh.shape[1], 3)

    def colors_numpy(self) -> np.ndarray:
        """[N,3] view-independent (degree-0) RGB, clamped at 0."""
        return sh_to_rgb(self.sh_numpy()[:, 0, :])

    # ------------------------------------------------------------------ copies
    def copy(self) -> "Gaussians":
        """A deep copy on the same device."""
        return Gaussians(
            *(wp.clone(a) for a in (self.means, self.quats, self.log_scales, self.opacity_logits, self.sh))
        )

    def to(self, device) -> "Gaussians":
        """A copy on ``device``."""
        device = wp.get_device(device)
        return Gaussians(
            *(
                a.to(device) if a.device != device else wp.clone(a)
                for a in (self.means, self.quats, self.log_scales, self.opacity_logits, self.sh)
            )
        )

    def assign(self, other: "Gaussians") -> None:
        """Copy ``other``'s means and quats into this set (same N and device); used to reset within a GOP."""
        if other.count != self.count:
            raise ValueError(f"Gaussians.assign: count {other.count} != {self.count}")
        wp.copy(self.means, other.means)
        wp.copy(self.quats, other.quats)

    def check_finite(self, where: str = "Gaussians") -> None:
        """Raise ``ValueError`` if a mean or quaternion holds NaN/Inf (a guard for the streaming loop)."""
        for name, arr in (("means", self.means_numpy()), ("quats", self.quats_numpy())):
            _check_finite(name, arr, where)

    # ------------------------------------------------------------------ PLY I/O
    @classmethod
    def load_ply(cls, path, *, device=None) -> "Gaussians":
        """Read an INRIA 3DGS PLY (binary little-endian or ASCII).

        Raises ``ValueError`` naming the file and the property for a missing property, an SH count that is
        not 3*((d+1)^2-1), a NaN/Inf value, a zero-norm quaternion or zero vertices.
        """
        path = os.fspath(path)
        props = read_ply_vertices(path)
        n = next(iter(props.values())).shape[0] if props else 0
        if n == 0:
            raise ValueError(f"{path}: the PLY has zero vertices")
        required = [
            "x",
            "y",
            "z",
            "f_dc_0",
            "f_dc_1",
            "f_dc_2",
            "opacity",
            "scale_0",
            "scale_1",
            "scale_2",
            "rot_0",
            "rot_1",
            "rot_2",
            "rot_3",
        ]
        for name in required:
            if name not in props:
                raise ValueError(f"{path}: missing vertex property '{name}' (INRIA 3DGS format)")
        rest = sorted(
            (k for k in props if k.startswith("f_rest_")), key=lambda k: int(k[7:]) if k[7:].isdigit() else -1
        )
        for i, k in enumerate(rest):
            if k != f"f_rest_{i}":
                raise ValueError(f"{path}: property '{k}' breaks the f_rest_0..f_rest_M sequence")
        if len(rest) not in (0, 9, 24, 45):
            raise ValueError(
                f"{path}: property 'f_rest_*' count {len(rest)} is not 3*((d+1)^2-1) for d<=3 (0, 9, 24 or 45)"
            )
        for name in required + rest:
            _check_finite(name, props[name], path)
        means = np.stack([props["x"], props["y"], props["z"]], 1)
        k_rest = len(rest) // 3
        sh = np.zeros((n, 1 + k_rest, 3), np.float32)
        sh[:, 0, :] = np.stack([props[f"f_dc_{c}"] for c in range(3)], 1)
        for c in range(3):  # f_rest is channel-major: all R coefficients, then G, then B
            for j in range(k_rest):
                sh[:, 1 + j, c] = props[f"f_rest_{c * k_rest + j}"]
        quats = np.stack([props[f"rot_{i}"] for i in range(4)], 1)
        quats = normalize_quats(quats, what=f"{path}: property 'rot_0..3'")
        log_scales = np.stack([props[f"scale_{i}"] for i in range(3)], 1)
        return cls.from_native(
            means=means, quats=quats, log_scales=log_scales, opacity_logits=props["opacity"], sh=sh, device=device
        )

    def save_ply(self, path) -> None:
        """Write an INRIA 3DGS binary PLY (atomically: a temporary file renamed into place)."""
        n = self.count
        sh = self.sh_numpy()
        k_rest = sh.shape[1] - 1
        means = self.means_numpy()
        cols: dict[str, np.ndarray] = {"x": means[:, 0], "y": means[:, 1], "z": means[:, 2]}
        zeros = np.zeros(n, np.float32)
        cols.update(nx=zeros, ny=zeros, nz=zeros)
        for c in range(3):
            cols[f"f_dc_{c}"] = sh[:, 0, c]
        for c in range(3):
            for j in range(k_rest):
                cols[f"f_rest_{c * k_rest + j}"] = sh[:, 1 + j, c]
        cols["opacity"] = self.opacity_logits.numpy().reshape(n)
        ls = self.log_scales.numpy().reshape(n, 3)
        for i in range(3):
            cols[f"scale_{i}"] = ls[:, i]
        q = self.quats_numpy()
        for i in range(4):
            cols[f"rot_{i}"] = q[:, i]
        write_ply_vertices(os.fspath(path), cols)


def _checked_arrays(means, quats, scales, opacities) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(means [N,3] float32, scales [N,3] float64, opacities [N] float64) of :meth:`Gaussians.from_arrays` once their
    sizes, finiteness and ranges are checked (and the quaternions' sizes and finiteness). Raises ``ValueError``."""
    means = np.asarray(means, dtype=np.float32).reshape(-1, 3)
    n = means.shape[0]
    scales = np.asarray(scales, dtype=np.float64).reshape(-1, 3)
    opac = np.asarray(opacities, dtype=np.float64).reshape(-1)
    for name, arr, shape in (
        ("quats", np.asarray(quats), (n, 4)),
        ("scales", scales, (n, 3)),
        ("opacities", opac, (n,)),
    ):
        if arr.reshape(-1).size != int(np.prod(shape)):
            raise ValueError(f"Gaussians.from_arrays: '{name}' has {arr.size} values, expected shape {shape}")
    for name, arr in (
        ("means", means),
        ("quats", np.asarray(quats, dtype=np.float64)),
        ("scales", scales),
        ("opacities", opac),
    ):
        _check_finite(name, arr, "Gaussians.from_arrays")
    if (scales < 0).any():
        raise ValueError("Gaussians.from_arrays: 'scales' must be >= 0")
    if ((opac < 0) | (opac > 1)).any():
        raise ValueError("Gaussians.from_arrays: 'opacities' must lie in [0, 1]")
    return means, scales, opac


def _checked_sh(colors, sh, n: int) -> np.ndarray:
    """The SH coefficients [n,K,3] of :meth:`Gaussians.from_arrays`: ``colors`` [n,3] RGB as degree 0, or ``sh`` as
    given (K in 1, 4, 9, 16), exactly one of them. Raises ``ValueError``."""
    if (colors is None) == (sh is None):
        raise ValueError("Gaussians.from_arrays: give exactly one of 'colors' [N,3] or 'sh' [N,K,3]")
    if colors is not None:
        colors = np.asarray(colors, dtype=np.float64)
        if colors.shape != (n, 3):
            raise ValueError(f"Gaussians.from_arrays: 'colors' has shape {colors.shape}, expected {(n, 3)}")
        _check_finite("colors", colors, "Gaussians.from_arrays")
        sh_arr = rgb_to_sh(colors).reshape(n, 1, 3)
    else:
        sh_arr = np.asarray(sh, dtype=np.float32)
        if sh_arr.ndim != 3 or sh_arr.shape[0] != n or sh_arr.shape[2] != 3 or sh_arr.shape[1] not in (1, 4, 9, 16):
            raise ValueError(
                f"Gaussians.from_arrays: 'sh' has shape {sh_arr.shape}, expected [N,K,3] with K in 1,4,9,16"
            )
        _check_finite("sh", sh_arr, "Gaussians.from_arrays")
    return sh_arr
