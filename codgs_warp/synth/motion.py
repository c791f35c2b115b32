"""Motion models of the synthetic scenes; time ``t`` is in frames (float allowed), ``fps`` converts to seconds.

A rigid model's ``pose(t) -> (R [3,3], x [3])`` maps the part's local frame to the world (a point moves as
``R p + x``, a Gaussian's orientation as ``q(R) ⊗ q_local``). The articulated :class:`Figure` gives one pose per
bone by forward kinematics over its joint tree. :class:`ClothWave` is non-rigid: ``deform(t, local)`` gives
every point's position and the rotation of its tangent frame. Speeds are those of capture at 30 fps: a few
centimetres per frame for limbs and objects, so a few pixels of image motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import axis_angle_matrix, rot_x, rot_y, rot_z

__all__ = [
    "StaticPose",
    "OrbitMotion",
    "RollMotion",
    "SpinMotion",
    "SlideMotion",
    "FlyInMotion",
    "Figure",
    "Bone",
    "ClothWave",
    "ArmMotion",
]


@dataclass(frozen=True)
class StaticPose:
    """A fixed placement ``R`` [3,3], ``x`` [3] metres (the static set)."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    x: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def pose(self, t: float):
        return self.R, self.x


@dataclass(frozen=True)
class OrbitMotion:
    """An object sliding on a horizontal circle while spinning about its own vertical axis and wobbling.

    Attributes:
        center: [3] circle centre, metres (its z is the object's height).
        radius: circle radius, metres.
        speed: speed along the circle, m/s.
        spin: spin rate about the object's z, rad/s.
        wobble: tilt amplitude about the object's x, radians (at 1.3 Hz).
        phase: starting angle on the circle, radians.
        fps: frames per second.
    """

    center: tuple
    radius: float
    speed: float
    spin: float
    wobble: float = 0.0
    phase: float = 0.0
    fps: float = 30.0

    def pose(self, t: float):
        s = t / self.fps
        a = self.phase + self.speed * s / self.radius
        x = np.asarray(self.center, dtype=np.float64) + self.radius * np.array([np.cos(a), np.sin(a), 0.0])
        R = rot_z(self.spin * s + self.phase) @ rot_x(self.wobble * np.sin(2 * np.pi * 1.3 * s))
        return R, x


@dataclass(frozen=True)
class RollMotion:
    """A ball of ``radius`` rolling without slipping back and forth on the floor along ``direction``.

    Attributes:
        center: [3] middle of the path (z = radius for a ball on the floor), metres.
        direction: [3] horizontal path direction.
        amplitude: half the path length, metres; period: seconds per back-and-forth.
        radius: ball radius, metres.
    """

    center: tuple
    direction: tuple
    amplitude: float
    period: float
    radius: float
    fps: float = 30.0

    def pose(self, t: float):
        s = t / self.fps
        d = np.asarray(self.direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        dist = self.amplitude * np.sin(2 * np.pi * s / self.period)
        axis = np.cross([0.0, 0.0, 1.0], d)
        return axis_angle_matrix(axis, dist / self.radius), np.asarray(self.center, dtype=np.float64) + dist * d


@dataclass(frozen=True)
class SpinMotion:
    """Pure rotation at ``rate`` rad/s about ``axis`` through ``center`` [3] (a propeller, a turntable)."""

    center: tuple
    axis: tuple
    rate: float
    fps: float = 30.0

    def pose(self, t: float):
        return axis_angle_matrix(self.axis, self.rate * t / self.fps), np.asarray(self.center, dtype=np.float64)


@dataclass(frozen=True)
class SlideMotion:
    """Back-and-forth translation along ``direction`` (amplitude metres, period seconds) with a yaw oscillation
    of ``yaw`` radians in phase quadrature (an object pushed around on a table)."""

    center: tuple
    direction: tuple
    amplitude: float
    period: float
    yaw: float
    fps: float = 30.0

    def pose(self, t: float):
        s = t / self.fps
        d = np.asarray(self.direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        w = 2 * np.pi * s / self.period
        return rot_z(self.yaw * np.cos(w)), np.asarray(self.center, dtype=np.float64) + self.amplitude * np.sin(w) * d


@dataclass(frozen=True)
class FlyInMotion:
    """An object flying in along a straight line, landing at frame ``t_land`` and rolling on afterwards.

    Before landing the object is at ``land + incoming * speed * (t_land - t) / fps`` (so it comes from far along
    ``incoming``, outside every camera's frustum at frame 0 when the builder picks ``t_land``), spinning about
    ``spin_axis``; after landing it rolls along ``roll_direction`` at ``roll_speed``.

    Attributes:
        land: [3] landing position, metres; incoming: [3] direction towards where it comes from.
        speed: flight speed, m/s; t_land: landing frame.
        spin_axis: [3]; spin: rad/s during the flight.
        roll_direction: [3] horizontal; roll_speed: m/s; radius: rolling radius, metres.
    """

    land: tuple
    incoming: tuple
    speed: float
    t_land: float
    spin_axis: tuple
    spin: float
    roll_direction: tuple
    roll_speed: float
    radius: float
    fps: float = 30.0

    def pose(self, t: float):
        d_in = np.asarray(self.incoming, dtype=np.float64)
        d_in = d_in / np.linalg.norm(d_in)
        land = np.asarray(self.land, dtype=np.float64)
        ds = (t - self.t_land) / self.fps  # seconds since landing (negative while flying)
        if ds <= 0:
            return axis_angle_matrix(self.spin_axis, self.spin * ds), land - d_in * self.speed * ds
        d = np.asarray(self.roll_direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        dist = self.roll_speed * ds
        R = axis_angle_matrix(np.cross([0.0, 0.0, 1.0], d), dist / self.radius)
        return R, land + dist * d


@dataclass(frozen=True)
class Bone:
    """One limb of a :class:`Figure`.

    Attributes:
        name: unique name; parent: the parent bone's name ("" for the root).
        offset: [3] joint position in the parent's frame, metres (the root's: its position in the figure frame).
        shape: "capsule" (hanging along -z from the joint), "capsule_up" (along +z), "sphere" (centred at
            ``(0, 0, length)`` above the joint) or "box" (centred at ``(0, length/2, -radius)``: a foot).
        radius, length: the shape's size, metres.
        texture: the texture key the builder uses for this bone.
    """

    name: str
    parent: str
    offset: tuple
    shape: str
    radius: float
    length: float
    texture: str


def _humanoid_bones() -> list[Bone]:
    """A 1.75 m figure (z up, facing +y) whose root is the pelvis at 0.95 m."""
    b = [
        Bone("pelvis", "", (0.0, 0.0, 0.95), "capsule_up", 0.15, 0.38, "shirt"),
        Bone("head", "pelvis", (0.0, 0.0, 0.6), "sphere", 0.11, 0.14, "skin"),
    ]
    for side, sx in (("l", -1.0), ("r", 1.0)):
        b += [
            Bone(f"upper_arm_{side}", "pelvis", (sx * 0.22, 0.0, 0.5), "capsule", 0.05, 0.24, "shirt"),
            Bone(f"forearm_{side}", f"upper_arm_{side}", (0.0, 0.0, -0.29), "capsule", 0.042, 0.22, "skin"),
            Bone(f"thigh_{side}", "pelvis", (sx * 0.09, 0.0, -0.03), "capsule", 0.07, 0.36, "pants"),
            Bone(f"shin_{side}", f"thigh_{side}", (0.0, 0.0, -0.43), "capsule", 0.055, 0.34, "pants"),
            Bone(f"foot_{side}", f"shin_{side}", (0.0, 0.0, -0.4), "box", 0.04, 0.22, "shoe"),
        ]
    return b


@dataclass(frozen=True)
class Figure:
    """An articulated humanoid: limbs turn about their joints; Gaussians are attached to the limb frames.

    The motion is a dance in place at ``tempo`` Hz: arms swing and lift (shoulders about x and y), elbows and
    knees flex, hips swing, the torso twists and the whole figure sways and turns slowly about the vertical.
    At tempo 0.75 Hz the hands move up to about 5 cm per frame at 30 fps.

    Attributes:
        placement_R: [3,3] and placement_x: [3] place the figure frame (z up, facing +y) in the world.
        tempo: dance frequency, Hz; phase: radians; fps: frames per second.
        bones: the joint tree (parents before children).
    """

    placement_R: np.ndarray
    placement_x: np.ndarray
    tempo: float = 0.6
    phase: float = 0.0
    fps: float = 30.0
    bones: tuple = field(default_factory=lambda: tuple(_humanoid_bones()))

    def joint_rotations(self, t: float) -> dict[str, np.ndarray]:
        """Each bone's rotation relative to its parent at frame ``t`` -> {name: [3,3]}."""
        s = t / self.fps
        w = 2 * np.pi * self.tempo * s + self.phase
        rots = {
            "pelvis": rot_z(0.25 * np.sin(0.35 * w)) @ rot_x(0.06 * np.sin(w)),
            "head": rot_x(0.15 * np.sin(w + 0.5)) @ rot_z(0.2 * np.sin(0.5 * w)),
        }
        for side, sx, ph in (("l", -1.0, 0.0), ("r", 1.0, np.pi)):
            rots[f"upper_arm_{side}"] = rot_x(0.6 * np.sin(w + ph)) @ rot_y(sx * (0.35 + 0.25 * np.sin(w + ph + 1.0)))
            rots[f"forearm_{side}"] = rot_x(0.7 + 0.45 * np.sin(w + ph + 0.8))
            rots[f"thigh_{side}"] = rot_x(0.3 * np.sin(w + ph + np.pi))
            rots[f"shin_{side}"] = rot_x(-(0.25 + 0.25 * np.sin(w + ph + np.pi / 2)))
            rots[f"foot_{side}"] = rot_x(0.15 * np.sin(w + ph))
        return rots

    def bone_poses(self, t: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Forward kinematics: each bone frame in the world at frame ``t`` -> {name: (R [3,3], x [3])}."""
        s = t / self.fps
        rots = self.joint_rotations(t)
        sway = np.array(
            [
                0.04 * np.sin(2 * np.pi * self.tempo * 0.5 * s),
                0.03 * np.sin(2 * np.pi * self.tempo * 0.25 * s + 1.0),
                0.015 * np.sin(2 * np.pi * self.tempo * 2 * s),
            ]
        )
        root_R = np.asarray(self.placement_R, dtype=np.float64)
        root_x = np.asarray(self.placement_x, dtype=np.float64) + root_R @ sway
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for b in self.bones:
            if not b.parent:
                out[b.name] = (root_R @ rots[b.name], root_x + root_R @ np.asarray(b.offset))
            else:
                PR, Px = out[b.parent]
                out[b.name] = (PR @ rots[b.name], Px + PR @ np.asarray(b.offset))
        return out


@dataclass(frozen=True)
class ArmMotion:
    """A two-segment robot arm: a base turning about the vertical, an upper link pitching at the shoulder (on top of
    the base) and a forearm pitching at the elbow (at the end of the upper link), each joint oscillating.

    Segment frames (z along the link, from its joint): "base" at ``placement_x`` turned by the yaw, "upper" at the
    shoulder, ``base_height`` above it, "fore" at the elbow, ``upper_length`` along the upper link. At the defaults
    the hand moves about 3 cm per frame at 30 fps.

    Attributes:
        placement_x: [3] foot of the base, metres; placement_yaw: the base's heading at rest, radians.
        base_height, upper_length: metres.
        yaw, shoulder, elbow: joint amplitudes, radians (the shoulder and elbow oscillate about 0.5 and 0.9 rad).
        freq: joint frequency, Hz; fps: frames per second.
    """

    placement_x: tuple
    placement_yaw: float = 0.0
    base_height: float = 0.35
    upper_length: float = 0.55
    yaw: float = 0.6
    shoulder: float = 0.35
    elbow: float = 0.5
    freq: float = 0.45
    fps: float = 30.0

    def poses(self, t: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Each segment's frame in the world at frame ``t`` -> {"base" | "upper" | "fore": (R [3,3], x [3])}."""
        w = 2 * np.pi * self.freq * t / self.fps
        R0 = rot_z(self.placement_yaw + self.yaw * np.sin(w))
        x0 = np.asarray(self.placement_x, dtype=np.float64)
        R1 = R0 @ rot_x(0.5 + self.shoulder * np.sin(1.3 * w + 0.5))
        x1 = x0 + R0 @ np.array([0.0, 0.0, self.base_height])
        R2 = R1 @ rot_x(0.9 + self.elbow * np.sin(1.7 * w + 1.0))
        x2 = x1 + R1 @ np.array([0.0, 0.0, self.upper_length])
        return {"base": (R0, x0), "upper": (R1, x1), "fore": (R2, x2)}


@dataclass(frozen=True)
class ClothWave:
    """A flag pinned along its edge u = 0 and waving: a travelling wave whose amplitude grows along u.

    In the flag's local frame the rest sheet spans u in [0, length] along x and v in [0, height] along z
    (y = 0); the deformed point is ``(u, w(u, v, t), v)`` with
    ``w = amplitude (u/length)^1.5 sin(k u - 2 pi freq s + kv v)``, ``k = 2 pi / wavelength``. The local frame of
    the surface follows the deformation exactly: tangent t1 along d/du, normal along d/du x d/dv.

    Attributes:
        placement_R: [3,3], placement_x: [3] place the flag frame in the world (metres).
        length, height, amplitude, wavelength: metres; freq: Hz; kv: phase gradient along v, rad/m.
    """

    placement_R: np.ndarray
    placement_x: np.ndarray
    length: float
    height: float
    amplitude: float = 0.08
    wavelength: float = 0.9
    freq: float = 0.8
    kv: float = 2.0
    fps: float = 30.0

    def rest_frame(self) -> np.ndarray:
        """[3,3] the flat sheet's tangent frame in the flag frame: columns (x, z, -y)."""
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

    def deform(self, t: float, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions [n,3] (world, metres) and frame rotations [n,3,3] (deformed frame times the rest frame's
        transpose, in the world) of the sheet points with rest coordinates ``uv`` [n,2] metres at frame ``t``."""
        s = t / self.fps
        u, v = uv[:, 0], uv[:, 1]
        k = 2 * np.pi / self.wavelength
        a = u / self.length
        ph = k * u - 2 * np.pi * self.freq * s + self.kv * v
        env = np.power(np.maximum(a, 0.0), 1.5)
        w = self.amplitude * env * np.sin(ph)
        w_u = self.amplitude * (1.5 * np.sqrt(np.maximum(a, 0.0)) / self.length * np.sin(ph) + env * k * np.cos(ph))
        w_v = self.amplitude * env * self.kv * np.cos(ph)
        local = np.stack([u, w, v], 1)
        Tu = np.stack([np.ones_like(u), w_u, np.zeros_like(u)], 1)
        Tv = np.stack([np.zeros_like(u), w_v, np.ones_like(u)], 1)
        t1 = Tu / np.linalg.norm(Tu, axis=1, keepdims=True)
        n = np.cross(Tu, Tv)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        t2 = np.cross(n, t1)
        F = np.stack([t1, t2, n], 2)
        PR = np.asarray(self.placement_R, dtype=np.float64)
        R = np.einsum("ij,njk,lk->nil", PR, F, self.rest_frame())
        return local @ PR.T + np.asarray(self.placement_x, dtype=np.float64), R
