"""Procedural dynamic multi-view scenes with exact ground truth.

:func:`make_scene` builds a :class:`SynthScene`: a camera rig, flat Gaussians on the surfaces of a static set
(floor, walls or a capture dome's interior, props) and of dynamic content of every kind the motion update has to
handle, and the ground-truth state of every Gaussian at every frame:

========== ======================================================================================
kind       content
========== ======================================================================================
static     floor, dome / back wall, crates, barrel, bench, table, shelves, a flag pole (never moves)
rigid      a crate sliding on a circle while spinning, a rolling ball, a spinning propeller
articulated a dancing humanoid (15 limbs turning about their joints, Gaussians attached to limb frames); with
           ``preset.arm`` also a two-segment robot arm
deforming  a waving flag (dome) or curtain (room): non-rigid, each Gaussian follows the surface frame
entering   a ball thrown in from outside every camera's frustum, visible from ``preset.enter_frame``
========== ======================================================================================

Gaussian means and quaternions at frame ``t`` are exact: a rigid part moves its Gaussians as
``g' = R g_local + x`` and ``q' = q(R) ⊗ q_local``; the flag's Gaussians follow its analytic surface frame.
Scales, opacities and colours never change. The number of Gaussians N is constant over the sequence.

A preset can also make the textures smooth, scale the whole scene and rig to another unit (``length_scale``) and speed
up chosen parts (``part_speed``); see :class:`~codgs_warp.synth.presets.SynthPreset`. The scene zoo
(:mod:`codgs_warp.zoo`) is built from these options.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .._warp import get_device
from ..cameras import CameraRig
from ..gaussians import Gaussians
from .geometry import quat_from_matrix, quat_mul, rot_z
from .motion import ArmMotion, ClothWave, Figure, FlyInMotion, OrbitMotion, RollMotion, SlideMotion, SpinMotion
from .presets import SynthPreset, get_preset
from .rigs import make_rig
from .surfaces import (
    SurfaceSamples,
    concat_samples,
    sample_box,
    sample_capsule,
    sample_cylinder,
    sample_disk,
    sample_dome,
    sample_rect,
    sample_sphere,
    splats_from_samples,
)
from .textures import SMOOTH_KIND, make_texture

__all__ = ["SynthScene", "Part", "make_scene", "MOTION_KINDS"]

MOTION_KINDS = ("static", "rigid", "articulated", "deforming", "entering")


@dataclass
class Part:
    """A group of Gaussians that moves as one (a rigid body, a limb, the flag, or static).

    Attributes:
        name: a label ("floor", "figure.forearm_l", "flag", ...).
        kind: one of :data:`MOTION_KINDS`.
        start, stop: the part's Gaussians are ``[start, stop)`` in keyframe order.
        pose: frame ``t`` -> (R [3,3], x [3]) local->world, for static / rigid / articulated / entering parts.
        deform: frame ``t`` -> (points [n,3] world, rotations [n,3,3]) for deforming parts.
        uv: [n,2] rest sheet coordinates of a deforming part's Gaussians, metres.
    """

    name: str
    kind: str
    start: int
    stop: int
    pose: Callable | None = None
    deform: Callable | None = None
    uv: np.ndarray | None = None


@dataclass
class SynthScene:
    """A synthetic dynamic scene (see the module docstring).

    Attributes:
        preset: the :class:`SynthPreset` it was built from; seed: its random seed.
        rig: all C cameras (train and test), names "0".."C-1".
        train_indices, test_indices: camera indices into ``rig``.
        local_means: [N,3] float64 Gaussian centres in their part's local frame, metres.
        local_quats: [N,4] float64 wxyz orientations in the part's local frame.
        scales: [N,3] float32 per-axis standard deviations, metres (fixed over time).
        opacities: [N] float32 in (0,1); colors: [N,3] float32 RGB in [0,1] (fixed).
        parts: the :class:`Part` list, covering [0, N) in order.
    """

    preset: SynthPreset
    seed: int
    rig: CameraRig
    train_indices: tuple[int, ...]
    test_indices: tuple[int, ...]
    local_means: np.ndarray
    local_quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    colors: np.ndarray
    parts: list[Part] = field(default_factory=list)

    # ------------------------------------------------------------------ queries
    @property
    def num_gaussians(self) -> int:
        """N."""
        return self.local_means.shape[0]

    @property
    def fps(self) -> float:
        return self.preset.fps

    @property
    def train_rig(self) -> CameraRig:
        return self.rig.subset(self.train_indices)

    @property
    def test_rig(self) -> CameraRig:
        return self.rig.subset(self.test_indices)

    def kind_mask(self, kind: str) -> np.ndarray:
        """bool [N]: the Gaussians of parts of ``kind`` (one of :data:`MOTION_KINDS`)."""
        if kind not in MOTION_KINDS:
            raise ValueError(f"unknown motion kind '{kind}', expected one of {MOTION_KINDS}")
        m = np.zeros(self.num_gaussians, bool)
        for p in self.parts:
            if p.kind == kind:
                m[p.start : p.stop] = True
        return m

    def part_mask(self, name: str) -> np.ndarray:
        """bool [N]: the Gaussians of the parts named ``name`` or ``name.*``."""
        m = np.zeros(self.num_gaussians, bool)
        for p in self.parts:
            if p.name == name or p.name.startswith(name + "."):
                m[p.start : p.stop] = True
        if not m.any():
            raise ValueError(f"no part named '{name}' (parts: {sorted({p.name.split('.')[0] for p in self.parts})})")
        return m

    # ------------------------------------------------------------------ ground truth
    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth at frame ``t`` -> (means [N,3] float32 metres, quats [N,4] float32 unit wxyz), keyframe
        order."""
        means = np.empty((self.num_gaussians, 3))
        quats = np.empty((self.num_gaussians, 4))
        for p in self.parts:
            sl = slice(p.start, p.stop)
            if p.deform is not None:
                pts, R = p.deform(t, p.uv)
                means[sl] = pts
                quats[sl] = quat_mul(quat_from_matrix(R), self.local_quats[sl])
            else:
                R, x = p.pose(t)
                means[sl] = self.local_means[sl] @ R.T + x
                quats[sl] = quat_mul(quat_from_matrix(R), self.local_quats[sl])
        quats /= np.linalg.norm(quats, axis=1, keepdims=True)
        quats *= np.where(quats[:, :1] < 0, -1.0, 1.0)
        return means.astype(np.float32), quats.astype(np.float32)

    def gaussians_at(self, t: float, device=None):
        """The :class:`~codgs_warp.gaussians.Gaussians` of frame ``t`` on ``device`` (None: CUDA if present)."""
        means, quats = self.state(t)
        return Gaussians.from_arrays(
            means=means,
            quats=quats,
            scales=self.scales,
            opacities=self.opacities,
            colors=self.colors,
            device=get_device(device),
        )

    def keyframe(self, device=None):
        """The keyframe Gaussians of frame 0 (the ground truth of frame 0) on ``device``."""
        return self.gaussians_at(0, device)

    def in_frustum(self, points: np.ndarray, *, radius: float = 0.0, cameras=None) -> np.ndarray:
        """bool [C,M]: whether a sphere of ``radius`` (metres) around each point [M,3] overlaps camera c's image
        (in front of the camera, projected disc touching the image rectangle); ``cameras``: indices (default all)."""
        rig = self.rig if cameras is None else self.rig.subset(cameras)
        return _in_frustum(rig, np.asarray(points, dtype=np.float64), radius)


def _in_frustum(rig: CameraRig, pts: np.ndarray, radius: float) -> np.ndarray:
    out = np.zeros((rig.count, pts.shape[0]), bool)
    for c in range(rig.count):
        V, K = rig.viewmats[c], rig.Ks[c]
        pc = pts @ V[:3, :3].T + V[:3, 3]
        z = pc[:, 2]
        front = z > 0.01 - radius
        zs = np.maximum(z, 0.01)
        u = (K[0, 0] * pc[:, 0] + K[0, 1] * pc[:, 1]) / zs + K[0, 2]  # the full K, as the rasterizer projects
        v = (K[1, 0] * pc[:, 0] + K[1, 1] * pc[:, 1]) / zs + K[1, 2]
        r = K[0, 0] * radius / zs
        out[c] = front & (u > -r) & (u < rig.width + r) & (v > -r) & (v < rig.height + r)
    return out


# ---------------------------------------------------------------------------------------------------------
# scene building


class _Builder:
    """Collects surfaces into parts, with one spacing per density class."""

    def __init__(self, rng: np.random.Generator, spacing: float):
        self.rng = rng
        self.s0 = spacing
        self.means, self.quats, self.scales, self.opac, self.cols = [], [], [], [], []
        self.parts: list[Part] = []
        self.n = 0

    def add(
        self,
        name: str,
        kind: str,
        samples: SurfaceSamples,
        texture,
        *,
        pose=None,
        deform=None,
        uv=None,
        tex_points: np.ndarray | None = None,
    ) -> None:
        q, s, o = splats_from_samples(samples, self.rng)
        tp = samples.points if tex_points is None else tex_points
        col = texture(tp, min_wavelength=2.0 * samples.spacing)
        n = len(samples)
        self.means.append(samples.points)
        self.quats.append(q)
        self.scales.append(s)
        self.opac.append(o)
        self.cols.append(col)
        self.parts.append(Part(name, kind, self.n, self.n + n, pose=pose, deform=deform, uv=uv))
        self.n += n


def _static_pose(R=None, x=None):
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    x = np.zeros(3) if x is None else np.asarray(x, dtype=np.float64)
    return lambda t: (R, x)


def _figure_parts(b: _Builder, fig: Figure, spacing: float, prefix: str, textures: dict, *, extra=None) -> None:
    """Add the figure's limbs as articulated parts (FK evaluated once per frame, shared by the limbs)."""
    cache: dict = {}

    def poses(t):
        if cache.get("t") != t:
            cache["t"] = t
            cache["p"] = fig.bone_poses(t)
        return cache["p"]

    for bone in fig.bones:
        rng = b.rng
        if bone.shape == "capsule":
            s = sample_capsule(bone.radius, bone.length, spacing, rng)
        elif bone.shape == "capsule_up":  # the torso: turned upwards (180 deg about x), flattened front to back
            s = sample_capsule(bone.radius, bone.length, spacing, rng)
            S = np.diag([1.0, 0.7, 1.0]) @ np.diag([1.0, -1.0, -1.0])
            nrm = s.frames[:, :, 2] @ np.linalg.inv(S)  # normals transform with the inverse transpose
            s = _fix_frames(
                SurfaceSamples(s.points @ S.T, np.concatenate([s.frames[:, :, :2], nrm[:, :, None]], 2), spacing)
            )
        elif bone.shape == "sphere":
            s = sample_sphere(bone.radius, spacing, rng)
            s = SurfaceSamples(s.points + np.array([0.0, 0.0, bone.length]), s.frames, spacing)
        elif bone.shape == "box":
            s = sample_box((2.2 * bone.radius * 1.2, bone.length, 2 * bone.radius), spacing, rng)
            s = SurfaceSamples(s.points + np.array([0.0, bone.length / 2 - 0.05, -bone.radius]), s.frames, spacing)
        else:
            raise ValueError(f"unknown bone shape '{bone.shape}'")
        name = bone.name

        def pose(t, name=name):
            return poses(t)[name]

        b.add(f"{prefix}.{name}", "articulated", s, textures[bone.texture], pose=pose)
    for name, parent, samples, tex in extra or ():

        def pose(t, parent=parent):
            return poses(t)[parent]

        b.add(f"{prefix}.{name}", "articulated", samples, tex, pose=pose)


def _fix_frames(s: SurfaceSamples) -> SurfaceSamples:
    """Re-derive proper tangent frames after a non-uniform scaling / mirroring of the points: the normal is
    kept from the (mirrored) frame's third column, the tangents rebuilt around it."""
    n = s.frames[:, :, 2]
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    ref = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    t1 = np.cross(ref, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return SurfaceSamples(s.points, np.stack([t1, t2, n], 2), s.spacing, s.uv)


def _area_estimate(kind: str) -> list[tuple[float, float]]:
    """(area m^2, spacing multiplier) of the surface classes of a scene, to size the base spacing for N."""
    figure = 2.3
    if kind == "dome":
        return [
            (2 * np.pi * 6.0**2 * 1.05, 4.0),
            (np.pi * 3.0**2, 1.3),
            (np.pi * (6.0**2 - 3.0**2), 3.0),
            (9.0, 1.0),
            (figure + 2.4, 0.8),
        ]
    return [(9.0 * 3.6, 1.6), (9.0 * 4.2, 1.6), (9.0, 1.0), (figure + 2.8, 0.8)]


_SPLAT_REACH = 3.0 * 0.7 * 1.25
"""How far a splat reaches beyond its centre, in spacings: 3 sigma of the largest tangent scale
(:func:`splats_from_samples`: 0.7 spacing x up to 1.25)."""


def _entering_time(
    rig: CameraRig, land: np.ndarray, incoming: np.ndarray, radius: float, speed_m_per_frame: float, enter_frame: int
) -> float:
    """The landing frame such that the object flying along ``incoming`` is outside every frustum before
    ``enter_frame`` and inside one at ``enter_frame``."""
    d = incoming / np.linalg.norm(incoming)
    dist = np.arange(0.0, 25.0, 0.01)
    seen = _in_frustum(rig, land[None] + dist[:, None] * d[None], radius * 1.02).any(0)
    if not seen.any():
        raise ValueError("the entering object's landing point is seen by no camera")
    d_in = dist[np.flatnonzero(seen).max()]  # beyond d_in no camera sees it
    return enter_frame + (d_in - 0.5 * speed_m_per_frame) / speed_m_per_frame


def _texture_factory(p: SynthPreset, rng: np.random.Generator):
    """``tex(kind, scale)``: a texture drawn from ``rng``; with ``p.textures == "smooth"`` its kind becomes
    :data:`~codgs_warp.synth.textures.SMOOTH_KIND` (the same draws, so the rest of the scene is unchanged)."""
    if p.textures == "photographic":
        return lambda kind, scale: make_texture(kind, rng, scale=scale)
    if p.textures != "smooth":
        raise ValueError(f"preset '{p.name}': textures must be 'photographic' or 'smooth', got {p.textures!r}")
    return lambda kind, scale: replace(make_texture(kind, rng, scale=scale), kind=SMOOTH_KIND)


def _add_arm(b: _Builder, arm: ArmMotion, spacing: float, tex) -> None:
    """The segments of ``arm`` as articulated parts "arm.base" (a cylinder), "arm.upper" (a square link) and "arm.fore"
    (a thinner link ending in a gripper block), FK evaluated once per frame."""
    cache: dict = {}

    def poses(t):
        if cache.get("t") != t:
            cache["t"] = t
            cache["p"] = arm.poses(t)
        return cache["p"]

    rng = b.rng
    fore_len = 0.8 * arm.upper_length
    shapes = {
        "base": sample_cylinder(0.12, arm.base_height, spacing, rng),
        "upper": sample_box((0.09, 0.09, arm.upper_length), spacing, rng).transformed(
            np.eye(3), [0.0, 0.0, arm.upper_length / 2]
        ),
        "fore": concat_samples(
            [
                sample_box((0.07, 0.07, fore_len), spacing, rng).transformed(np.eye(3), [0.0, 0.0, fore_len / 2]),
                sample_box((0.14, 0.1, 0.06), spacing, rng).transformed(np.eye(3), [0.0, 0.0, fore_len + 0.03]),
            ]
        ),
    }
    for (name, samples), kind in zip(shapes.items(), ("stripes", "tiles", "blobs")):

        def pose(t, name=name):
            return poses(t)[name]

        b.add(f"arm.{name}", "articulated", samples, tex(kind, 0.08), pose=pose)


def _rescaled(parts: list[Part], p: SynthPreset) -> list[Part]:
    """``parts`` with ``p.part_speed`` (time scaled per part) and ``p.length_scale`` (positions scaled) applied to their
    motion; the parts themselves are left as they are (no change at all for a preset without either)."""
    speed = dict(p.part_speed)
    s = float(p.length_scale)
    for name in speed:
        if not any(q.name == name or q.name.startswith(name + ".") for q in parts):
            raise ValueError(
                f"preset '{p.name}': part_speed names no part '{name}' (parts: "
                f"{sorted({q.name.split('.')[0] for q in parts})})"
            )
    out = []
    for q in parts:
        f = next((float(v) for k, v in speed.items() if q.name == k or q.name.startswith(k + ".")), 1.0)
        if f == 1.0 and s == 1.0:
            out.append(q)
        elif q.deform is not None:

            def deform(t, uv, fn=q.deform, f=f):
                pts, R = fn(f * t, uv)
                return pts * s, R

            out.append(replace(q, deform=deform))
        else:

            def pose(t, fn=q.pose, f=f):
                R, x = fn(f * t)
                return R, np.asarray(x, dtype=np.float64) * s

            out.append(replace(q, pose=pose))
    return out


def _scaled_rig(rig: CameraRig, s: float) -> CameraRig:
    """``rig`` for the world scaled by ``s``: the same intrinsics and orientations, camera translations times ``s``."""
    V = np.array(rig.viewmats, dtype=np.float64, copy=True)
    V[:, :3, 3] *= s
    return CameraRig.from_arrays(
        Ks=rig.Ks, viewmats=V, width=rig.width, height=rig.height, names=list(rig.names), where="synthetic rig (scaled)"
    )


def _add_static(b: _Builder, name: str, s: SurfaceSamples, R, x, texture) -> None:
    """Add the static part ``name``: the samples ``s`` placed by p -> R p + x (R [3,3], x [3] metres) and coloured by
    ``texture`` at their unplaced points, so that a prop's texture does not depend on where it stands."""
    b.add(name, "static", s.transformed(R, x), texture, tex_points=s.points, pose=_static_pose())


def _figure_textures(tex, shirt: str) -> dict:
    """The figure's textures by limb class (shirt, skin, pants, shoe), drawn in that order; ``shirt``: the shirt's
    texture kind."""
    return {
        "shirt": tex(shirt, 0.08),
        "skin": tex("skin", 0.1),
        "pants": tex("fabric", 0.15),
        "shoe": tex("blobs", 0.05),
    }


def _add_thrown_ball(
    b: _Builder,
    p: SynthPreset,
    rig: CameraRig,
    spacing: float,
    tex,
    texture: tuple[str, float],
    *,
    radius: float,
    land: np.ndarray,
    incoming: np.ndarray,
    speed: float,
    spin_axis: tuple,
    spin: float,
    roll_direction: tuple,
    roll_speed: float,
) -> None:
    """Add the entering part "thrown_ball": a ball of ``radius`` (m) flying in along ``incoming`` at ``speed`` (m/s),
    landing at ``land`` [3] (m) and rolling on, timed so that no camera of ``rig`` sees it before ``p.enter_frame``.
    ``texture``: the (kind, scale) drawn from ``tex`` after the ball's samples (the scene's draw order)."""
    fps = p.fps
    t_land = _entering_time(rig, land, incoming, radius + _SPLAT_REACH * spacing, speed / fps, p.enter_frame)
    s = sample_sphere(radius, spacing, b.rng)
    b.add(
        "thrown_ball",
        "entering",
        s,
        tex(*texture),
        pose=FlyInMotion(
            land=tuple(land),
            incoming=tuple(incoming),
            speed=speed,
            t_land=t_land,
            spin_axis=spin_axis,
            spin=spin,
            roll_direction=roll_direction,
            roll_speed=roll_speed,
            radius=radius,
            fps=fps,
        ).pose,
    )


def _build_dome(p: SynthPreset, rig: CameraRig, rng: np.random.Generator, correction: float = 1.0) -> _Builder:
    """The dome scene's parts (see the module docstring) at the base spacing sized for ``p.num_gaussians`` times
    ``correction`` (:func:`make_scene`'s second pass). Every draw comes from ``rng`` in a fixed order, so one seed
    gives one scene."""
    s0 = correction * float(np.sqrt(sum(a / m**2 for a, m in _area_estimate("dome")) / p.num_gaussians))
    b = _Builder(rng, s0)
    fps = p.fps
    tex = _texture_factory(p, rng)
    pole_xy = _dome_static_set(b, s0, rng, tex)
    sd = 0.8 * s0
    _dome_rigid_parts(b, sd, rng, tex, fps)
    # ---- articulated figure at the centre
    fig = Figure(placement_R=rot_z(0.3), placement_x=np.array([0.0, 0.0, 0.0]), tempo=0.75, fps=fps)
    _figure_parts(b, fig, sd, "figure", _figure_textures(tex, "stripes"))
    # ---- deforming flag on the pole
    L, H = 1.0, 0.65
    cloth = ClothWave(
        placement_R=rot_z(-0.5),
        placement_x=np.array([pole_xy[0] + 0.03, pole_xy[1], 1.3]),
        length=L,
        height=H,
        amplitude=0.12,
        wavelength=0.9,
        freq=1.2,
        fps=fps,
    )
    _add_cloth(b, cloth, sd, tex("plaid", 0.12))
    # ---- entering: a ball thrown in from above, landing near the figure and rolling on
    _add_thrown_ball(
        b,
        p,
        rig,
        sd,
        tex,
        ("blobs", 0.07),
        radius=0.13,
        land=np.array([0.7, -0.6, 0.13]),
        incoming=np.array([0.35, -0.25, 1.0]),
        speed=2.0,  # m/s, 6.7 cm per frame (about 10 px at 640x360)
        spin_axis=(1.0, 0.3, 0.2),
        spin=4.0,
        roll_direction=(-0.8, -0.6, 0.0),
        roll_speed=0.8,
    )
    if p.arm:  # on the floor beside the barrel, clear of the slider's circle and the ball's path
        _add_arm(b, ArmMotion(placement_x=(-0.6, 2.2, 0.0), placement_yaw=-0.4, fps=fps), sd, tex)
    return b


def _dome_static_set(b: _Builder, s0: float, rng: np.random.Generator, tex) -> np.ndarray:
    """Add the dome's static set: the dome (radius 6 m), the floor (a fine disc of 3 m and a coarse ring to 6 m), two
    crates, a bench, a barrel, the flag's pole and the propeller's mast, at base spacing ``s0`` (m). Returns the pole's
    floor position [2] (m), where the flag hangs."""
    b.add("dome", "static", sample_dome(6.0, 4.0 * s0, rng), tex("panels", 0.9), pose=_static_pose())
    floor_tex = tex("tiles", 0.5)
    b.add("floor", "static", sample_disk(3.0, 1.3 * s0, rng), floor_tex, pose=_static_pose())
    outer = sample_disk(6.0, 3.0 * s0, rng)
    keep = np.linalg.norm(outer.points[:, :2], axis=1) > 3.0
    b.add(
        "floor_outer",
        "static",
        SurfaceSamples(outer.points[keep], outer.frames[keep], outer.spacing),
        floor_tex,
        pose=_static_pose(),
    )
    for name, size, xy, yaw, kind in (
        ("crate_a", (0.5, 0.5, 0.5), (2.2, -1.1), 0.3, "wood"),
        ("crate_b", (0.4, 0.6, 0.8), (-1.3, -2.0), -0.5, "stripes"),
        ("bench", (1.2, 0.35, 0.45), (-2.0, 0.6), 1.2, "wood"),
    ):
        s = sample_box(size, s0, rng, bottom=False)
        _add_static(b, name, s, rot_z(yaw), np.array([xy[0], xy[1], size[2] / 2]), tex(kind, 0.3))
    s = sample_cylinder(0.25, 0.7, s0, rng)
    _add_static(b, "barrel", s, np.eye(3), [1.1, 2.1, 0.0], tex("marble", 0.3))
    pole_xy = np.array([-2.0, 1.7])
    s = sample_cylinder(0.03, 2.0, s0, rng)
    _add_static(b, "pole", s, np.eye(3), [pole_xy[0], pole_xy[1], 0.0], tex("stripes", 0.2))
    s = sample_cylinder(0.04, 1.2, s0, rng)
    _add_static(b, "mast", s, np.eye(3), [2.2, 0.9, 0.0], tex("stripes", 0.2))
    return pole_xy


def _dome_rigid_parts(b: _Builder, sd: float, rng: np.random.Generator, tex, fps: float) -> None:
    """Add the dome's rigid parts at the dynamic spacing ``sd`` (m): a crate sliding on a circle while spinning, a
    rolling ball and the propeller on its mast."""
    s = sample_box((0.35, 0.35, 0.35), sd, rng)
    b.add(
        "slider",
        "rigid",
        s,
        tex("stripes", 0.12),
        pose=OrbitMotion(
            center=(0.0, 0.0, 0.175), radius=1.5, speed=0.6, spin=1.2, wobble=0.05, phase=0.4, fps=fps
        ).pose,
    )
    s = sample_sphere(0.15, sd, rng)
    b.add(
        "ball",
        "rigid",
        s,
        tex("blobs", 0.09),
        pose=RollMotion(
            center=(0.0, 0.8, 0.15), direction=(1.0, 0.15, 0.0), amplitude=0.7, period=3.5, radius=0.15, fps=fps
        ).pose,
    )
    blade = concat_samples([sample_box((0.8, 0.08, 0.02), sd, rng), sample_box((0.08, 0.8, 0.02), sd, rng)])
    b.add(
        "propeller",
        "rigid",
        blade,
        tex("plaid", 0.1),
        pose=SpinMotion(center=(2.2, 0.9, 1.22), axis=(0.0, 0.0, 1.0), rate=1.6, fps=fps).pose,
    )


def _add_cloth(b: _Builder, cloth: ClothWave, spacing: float, texture) -> None:
    """Add the deforming part "flag": a rectangle sheet of ``cloth``'s size sampled at ``spacing`` (m), its rest sheet
    coordinates (uv, m) kept for ``cloth.deform``."""
    s = sample_rect(cloth.length, cloth.height, spacing, b.rng)
    uv = s.uv.copy()
    uv[:, 0] = np.clip(uv[:, 0], 0.0, cloth.length)
    local = np.stack([uv[:, 0], np.zeros(len(uv)), uv[:, 1]], 1)
    F0 = cloth.rest_frame()
    frames = np.einsum("ij,njk->nik", F0, s.frames)  # rect frame (x, y, z) -> flag plane (x, z, -y)
    b.add("flag", "deforming", SurfaceSamples(local, frames, spacing), texture, deform=cloth.deform, uv=uv)


_ROOM_WALL_Y = 2.6
"""The room's back wall plane y (m); the shelves and the curtain rod hang from it."""


def _curtain_rod_R() -> np.ndarray:
    """[3,3] rotation of the room's curtain rod and curtain: local z -> world x, local x -> world -z."""
    return np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def _build_room(p: SynthPreset, rig: CameraRig, rng: np.random.Generator, correction: float = 1.0) -> _Builder:
    """The forward-facing room scene's parts (see the module docstring) at the base spacing sized for
    ``p.num_gaussians`` times ``correction`` (:func:`make_scene`'s second pass). Every draw comes from ``rng`` in a
    fixed order, so one seed gives one scene."""
    s0 = correction * float(np.sqrt(sum(a / m**2 for a, m in _area_estimate("room")) / p.num_gaussians))
    b = _Builder(rng, s0)
    fps = p.fps
    tex = _texture_factory(p, rng)
    wall_y = _ROOM_WALL_Y
    _room_wall_floor_table(b, s0, rng, tex)
    _room_shelves_and_rod(b, s0, rng, tex)
    sd = 0.8 * s0
    _room_person(b, sd, rng, tex, fps)
    _room_rigid_parts(b, sd, rng, tex, fps)
    # ---- deforming curtain hanging from the rod (pinned along its top edge: the flag turned on its side)
    cloth = ClothWave(
        placement_R=_curtain_rod_R(),
        placement_x=np.array([1.1, wall_y - 0.35, 2.6]),
        length=1.6,
        height=1.4,
        amplitude=0.12,
        wavelength=1.2,
        freq=0.8,
        fps=fps,
    )
    _add_cloth(b, cloth, sd, tex("plaid", 0.15))
    # ---- entering: a ball thrown in from the left, landing on the table top
    _add_thrown_ball(
        b,
        p,
        rig,
        sd,
        tex,
        ("blobs", 0.06),
        radius=0.09,
        land=np.array([-0.55, 0.1, 0.825 + 0.09]),
        incoming=np.array([-1.0, -0.15, 0.3]),
        speed=1.0,  # m/s, 3.3 cm per frame (about 15 px at 1352x1014, 2.5 m away)
        spin_axis=(0.2, 1.0, 0.3),
        spin=5.0,
        roll_direction=(1.0, -0.1, 0.0),
        roll_speed=0.25,
    )
    if p.arm:  # on the floor right of the table, in front of the curtain
        _add_arm(
            b,
            ArmMotion(placement_x=(1.35, 0.3, 0.0), placement_yaw=0.3, base_height=0.5, upper_length=0.6, fps=fps),
            sd,
            tex,
        )
    return b


def _room_wall_floor_table(b: _Builder, s0: float, rng: np.random.Generator, tex) -> None:
    """Add the room's back wall (normal -y), its floor and the table with three jars and a board on it, at base
    spacing ``s0`` (m)."""
    wall_y = _ROOM_WALL_Y
    s = sample_rect(9.0, 3.6, 1.6 * s0, rng)
    Rw = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # rect (x,y,z) -> (x, z, -y)
    _add_static(b, "wall", s, Rw, [0.0, wall_y, 1.8], tex("tiles", 0.3))
    s = sample_rect(9.0, 4.2, 1.6 * s0, rng)
    _add_static(b, "floor", s, np.eye(3), [0.0, wall_y - 2.1, 0.0], tex("wood", 0.6))
    table_c = np.array([0.0, 0.35, 0.0])
    s = sample_box((1.8, 0.8, 0.05), s0, rng)
    _add_static(b, "table_top", s, np.eye(3), table_c + [0, 0, 0.8], tex("marble", 0.4))
    for i, (dx, dy) in enumerate(((-0.85, -0.35), (0.85, -0.35), (-0.85, 0.35), (0.85, 0.35))):
        s = sample_box((0.05, 0.05, 0.78), s0, rng, bottom=False)
        _add_static(b, f"table_leg_{i}", s, np.eye(3), table_c + [dx, dy, 0.39], tex("wood", 0.2))
    for i, (x, y, rad, h, kind) in enumerate(
        ((-0.7, 0.55, 0.06, 0.22, "stripes"), (-0.5, 0.6, 0.08, 0.15, "blobs"), (0.65, 0.55, 0.05, 0.3, "marble"))
    ):
        s = sample_cylinder(rad, h, s0, rng)
        _add_static(b, f"jar_{i}", s, np.eye(3), [x, y, 0.825], tex(kind, 0.05))
    s = sample_box((0.4, 0.25, 0.02), s0, rng, bottom=False)
    _add_static(b, "board", s, rot_z(0.2), [0.3, 0.15, 0.835], tex("wood", 0.1))


def _room_shelves_and_rod(b: _Builder, s0: float, rng: np.random.Generator, tex) -> None:
    """Add the three shelves on the back wall, a box on each, and the curtain rod, at base spacing ``s0`` (m)."""
    wall_y = _ROOM_WALL_Y
    for i, (x, z, w, h) in enumerate(((-2.4, 1.6, 1.4, 0.04), (-2.4, 2.1, 1.4, 0.04), (-0.9, 2.4, 1.0, 0.04))):
        s = sample_box((w, 0.3, h), s0, rng)
        _add_static(b, f"shelf_{i}", s, np.eye(3), [x, wall_y - 0.15, z], tex("wood", 0.2))
        s = sample_box((0.25, 0.2, 0.3), s0, rng, bottom=False)
        _add_static(b, f"shelf_box_{i}", s, rot_z(0.1 * i), [x - 0.3, wall_y - 0.15, z + 0.17], tex("stripes", 0.06))
    s = sample_cylinder(0.025, 1.7, s0, rng)
    _add_static(b, "curtain_rod", s, _curtain_rod_R(), [1.0, wall_y - 0.35, 2.6], tex("stripes", 0.2))


def _room_rigid_parts(b: _Builder, sd: float, rng: np.random.Generator, tex, fps: float) -> None:
    """Add the room's rigid parts at the dynamic spacing ``sd`` (m): a bowl-like box pushed to and fro on the table
    and a small turntable."""
    s = sample_box((0.22, 0.22, 0.12), sd, rng, bottom=False)
    b.add(
        "bowl",
        "rigid",
        s,
        tex("stripes", 0.05),
        pose=SlideMotion(
            center=(-0.15, 0.25, 0.885), direction=(1.0, 0.2, 0.0), amplitude=0.25, period=2.5, yaw=0.5, fps=fps
        ).pose,
    )
    s = sample_cylinder(0.15, 0.03, sd, rng)
    b.add(
        "turntable",
        "rigid",
        s,
        tex("blobs", 0.05),
        pose=SpinMotion(center=(0.6, 0.2, 0.825), axis=(0.0, 0.0, 1.0), rate=1.5, fps=fps).pose,
    )


def _room_person(b: _Builder, sd: float, rng: np.random.Generator, tex, fps: float) -> None:
    """Add the articulated person behind the table, facing the cameras and holding a pan in the right hand (the pan
    rides on the forearm's frame), at the dynamic spacing ``sd`` (m)."""
    fig = Figure(placement_R=rot_z(np.pi), placement_x=np.array([0.1, 1.15, 0.0]), tempo=0.6, fps=fps)
    ftex = _figure_textures(tex, "plaid")
    pan = concat_samples(
        [
            sample_cylinder(0.12, 0.04, sd, rng),
            sample_box((0.03, 0.25, 0.02), sd, rng).transformed(np.eye(3), [0, -0.22, 0.03]),
        ]
    )
    pan = pan.transformed(np.eye(3), [0.0, 0.25, -0.26])  # held in front of the right hand, frame of forearm_r
    _figure_parts(b, fig, sd, "person", ftex, extra=[("pan", "forearm_r", pan, tex("blobs", 0.05))])


def make_scene(preset="tiny", *, seed: int = 0) -> SynthScene:
    """Build the synthetic scene of ``preset`` (a name in :data:`~codgs_warp.synth.presets.PRESETS` or a
    :class:`SynthPreset`) deterministically from ``seed``."""
    p = get_preset(preset)
    build = _build_dome if p.scene == "dome" else _build_room
    # first pass at the estimated spacing, second at the spacing corrected for the count it gave
    rng = np.random.default_rng(seed)
    rig = make_rig(p, rng)
    b = build(p, rig, rng, 1.0)
    correction = float(np.sqrt(b.n / p.num_gaussians))
    if abs(correction - 1.0) > 0.01:
        rng = np.random.default_rng(seed)
        rig = make_rig(p, rng)
        b = build(p, rig, rng, correction)
    local_means = np.concatenate(b.means)
    local_quats = np.concatenate(b.quats)
    scales = np.concatenate(b.scales)
    parts = _rescaled(b.parts, p)
    if p.length_scale != 1.0:  # the same scene in another unit: every position and size times the factor
        if not (np.isfinite(p.length_scale) and p.length_scale > 0):
            raise ValueError(
                f"preset '{p.name}': length_scale must be a positive finite factor, got {p.length_scale!r}"
            )
        local_means = local_means * p.length_scale
        scales = scales * p.length_scale
        rig = _scaled_rig(rig, p.length_scale)
    test = tuple(int(i) for i in p.test_cameras)
    if any(not 0 <= i < p.num_cameras for i in test):
        raise ValueError(f"preset '{p.name}': test camera indices {test} outside 0..{p.num_cameras - 1}")
    train = tuple(i for i in range(p.num_cameras) if i not in test)
    return SynthScene(
        preset=p,
        seed=int(seed),
        rig=rig,
        train_indices=train,
        test_indices=test,
        local_means=local_means,
        local_quats=local_quats,
        scales=scales.astype(np.float32),
        opacities=np.concatenate(b.opac).astype(np.float32),
        colors=np.concatenate(b.cols).astype(np.float32),
        parts=parts,
    )
