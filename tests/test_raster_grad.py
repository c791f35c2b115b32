"""The rasterizer's backward pass (kernels/raster_grad.py via codgs_warp.differentiable) against central finite
differences of its own forward in float64 on the CPU device, and against its NumPy twin
(tests/reference_raster_grad.py).

The loss is ``L = sum wr * rgb + sum wa * alpha + sum wd * depth`` with fixed random per-pixel weights, so that every
output and every pixel counts.  Finite differences: central, step ``h`` (1e-6 of the parameter's unit) and, to tell a
smooth function from a threshold crossed inside the step (alpha = 1/255, the 1e-4 transmittance stop, a colour clamp),
also at ``h / 4``: a component whose two differences disagree (by more than 1e-6 of the kind's largest gradient)
straddles a discontinuity, where no derivative exists; it is left out, and at most 5 % of a kind's components may be.

Tolerance (the issue's target): per parameter kind, ``|g - fd| / |fd| <= 1e-4`` in the Euclidean norm over the kind's
components, and every component within 1e-4 of the kind's largest |fd|.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from reference_raster_grad import render_backward_reference

from codgs_warp.cameras import CameraRig
from codgs_warp.differentiable import DifferentiableRasterizer
from codgs_warp.gaussians import Gaussians

W, H = 48, 32
KINDS = ("means", "quats", "log_scales", "opacity_logits", "sh")
FD_TOL = 1e-4


def _look_at(eye, target, up=(0.0, -1.0, 0.0)):
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    V = np.eye(4)
    V[:3, :3] = np.stack([x, np.cross(z, x), z])
    V[:3, 3] = -V[:3, :3] @ eye
    return V


def _rig(C, rng, f=40.0, skew=0.0):
    eyes = [np.array([0.0, 0.0, -3.5])] + [
        3.5 * np.array([np.sin(a), 0.15, -np.cos(a)]) for a in rng.uniform(-0.5, 0.5, C - 1)
    ]
    K = np.array([[f, skew, W / 2], [0.0, f * 1.1, H / 2], [0.0, 0.0, 1.0]])
    return CameraRig.from_arrays(
        Ks=np.stack([K] * C), viewmats=np.stack([_look_at(e, (0, 0, 0)) for e in eyes]), width=W, height=H
    )


def _random_params(rng, n, sh_degree=3, spread=1.0):
    return {
        "means": rng.uniform([-1.0, -0.7, -0.6], [1.0, 0.7, 0.6], (n, 3)) * spread,
        "quats": rng.normal(size=(n, 4)),
        "log_scales": rng.uniform(np.log(0.04), np.log(0.3), (n, 3)),
        "opacity_logits": rng.uniform(-2.0, 3.0, n),
        "sh": rng.normal(0.0, 0.4, (n, (sh_degree + 1) ** 2, 3)),
    }


def _gaussians(p, device="cpu", dtype=np.float64):
    v3, v4, sc = (wp.vec3d, wp.vec4d, wp.float64) if dtype == np.float64 else (wp.vec3, wp.vec4, wp.float32)
    return Gaussians(
        means=wp.array(p["means"].astype(dtype), dtype=v3, device=device),
        quats=wp.array(p["quats"].astype(dtype), dtype=v4, device=device),
        log_scales=wp.array(p["log_scales"].astype(dtype), dtype=v3, device=device),
        opacity_logits=wp.array(p["opacity_logits"].astype(dtype), dtype=sc, device=device),
        sh=wp.array(p["sh"].astype(dtype), dtype=v3, device=device),
    )


class _Loss:
    """The weighted-sum loss of the module docstring on one rig, in float64 on the CPU device."""

    def __init__(self, rig, rng, near=0.01, background=(0.1, 0.2, 0.3), depth_weight=0.05):
        self.rig, self.near, self.bg = rig, near, background
        P = len(rig) * H * W
        self.wr = rng.normal(size=(P, 3))
        self.wa = rng.normal(size=P)
        self.wd = depth_weight * rng.normal(size=P)
        self.dr = DifferentiableRasterizer("cpu", precision="float64", near=near)

    def value(self, p) -> float:
        img = self.dr.forward(_gaussians(p), self.rig, background=self.bg)
        return float(
            np.sum(self.wr * img.rgb.numpy())
            + np.sum(self.wa * img.alpha.numpy())
            + np.sum(self.wd * img.depth.numpy())
        )

    def grads(self, p) -> dict[str, np.ndarray]:
        self.dr.forward(_gaussians(p), self.rig, background=self.bg)
        gr = self.dr.backward(
            wp.array(self.wr, dtype=wp.vec3d), wp.array(self.wa, dtype=wp.float64), wp.array(self.wd, dtype=wp.float64)
        )
        return gr.numpy()


def _finite_differences(loss: _Loss, p, kind, h=1e-6):
    """Central differences of every component of ``p[kind]`` at steps h and h/4: (fd [same shape], kink mask)."""
    base = p[kind]
    fd = np.zeros(base.size)
    fd_small = np.zeros(base.size)
    for e in range(base.size):
        for step, out in ((h, fd), (h / 4, fd_small)):
            q = dict(p)
            plus, minus = base.copy().reshape(-1), base.copy().reshape(-1)
            plus[e] += step
            minus[e] -= step
            q[kind] = plus.reshape(base.shape)
            lp = loss.value(q)
            q[kind] = minus.reshape(base.shape)
            out[e] = (lp - loss.value(q)) / (2 * step)
    scale = max(np.abs(fd).max(), 1e-12)
    kink = np.abs(fd - fd_small) > 1e-6 * scale
    return fd.reshape(base.shape), kink.reshape(base.shape)


def _check_kind(g, fd, kink, kind, tol=FD_TOL):
    smooth = ~kink
    assert kink.mean() <= 0.05, f"{kind}: {kink.sum()} of {kink.size} components straddle a discontinuity"
    a, b = g[smooth], fd[smooth]
    nb = np.linalg.norm(b)
    assert nb > 0, f"{kind}: the loss does not depend on it (the scene tests nothing)"
    rel = np.linalg.norm(a - b) / nb
    worst = np.abs(a - b).max() / np.abs(b).max()
    assert rel <= tol and worst <= tol, (
        f"{kind}: relative error {rel:.2e} (norm), {worst:.2e} (worst component), tolerance {tol:g}"
    )


def _check_all(loss, p, kinds=KINDS):
    g = loss.grads(p)
    for kind in kinds:
        fd, kink = _finite_differences(loss, p, kind)
        _check_kind(g[kind], fd, kink, kind)
    return g


# ---------------------------------------------------------------------------------------------- random scenes
@pytest.mark.parametrize("sh_degree", [0, 3])
def test_gradients_match_finite_differences_random_scene(rng, sh_degree):
    """Random scene of 8 overlapping Gaussians seen by 2 cameras (one with skew in K), every parameter kind."""
    rig = _rig(2, rng, skew=3.0 if sh_degree else 0.0)
    p = _random_params(rng, 8, sh_degree)
    _check_all(_Loss(rig, rng), p)


def test_gradients_match_finite_differences_off_axis_clamp(rng):
    """Gaussians far off the image edge, where the EWA Jacobian's tangent is clamped (1.3 tan(fov/2)): the clamped
    component carries no gradient, the other does; both as finite differences say."""
    rig = _rig(1, rng)
    p = _random_params(rng, 4, 1)
    p["means"] = np.array(
        [[2.9, 0.0, 0.1], [-2.8, 0.3, 0.2], [0.3, 2.0, -0.3], [0.0, 0.0, 0.4]]
    )  # x/z beyond 0.78, y/z beyond 0.57
    p["log_scales"][:3] = np.log(0.9)  # large enough to reach into the image
    _check_all(_Loss(rig, rng), p)


# ---------------------------------------------------------------------------------------------- edge cases
def test_gradient_near_plane(rng):
    """A Gaussian whose centre lies just beyond the near plane while its extent crosses it (finite differences agree),
    and one whose centre lies before the near plane (culled: exactly zero gradient, and no change of the loss)."""
    rig = _rig(1, rng)
    near = 2.5  # camera 0 sits at z = -3.5 looking down +z: world z = -1.0 is at depth 2.5
    p = _random_params(rng, 3, 1)
    p["means"] = np.array(
        [[0.05, 0.02, -0.95], [0.1, 0.0, -1.2], [0.0, 0.1, 0.3]]
    )  # depths 2.55 (crossing), 2.3 (culled), 3.8
    p["log_scales"][0] = np.log([0.15, 0.12, 0.3])
    loss = _Loss(rig, rng, near=near)
    g = _check_all(loss, p)
    for kind in KINDS:
        assert np.all(g[kind][1] == 0.0), f"{kind}: the culled Gaussian has a gradient"
    q = dict(p)
    q["means"] = p["means"].copy()
    q["means"][1, 0] += 0.05
    assert loss.value(q) == loss.value(p)


def test_gradient_gaussian_covering_whole_tiles(rng):
    """One large Gaussian (1 m, close to the camera) covering every pixel of several tiles, in front of small ones."""
    rig = _rig(1, rng)
    p = _random_params(rng, 4, 1)
    p["means"][0] = [0.0, 0.0, -2.0]
    p["log_scales"][0] = np.log([1.0, 0.8, 0.5])
    p["opacity_logits"][0] = 0.0  # o = 0.5: the ones behind still show
    _check_all(_Loss(rig, rng), p)


def test_gradient_below_alpha_threshold_and_clamped(rng):
    """A Gaussian of opacity below 1/255 (never binned: zero gradient, exactly) beside one whose peak alpha is clamped
    at 0.99 (its opacity carries no gradient where clamped; the rest of its footprint does)."""
    rig = _rig(1, rng)
    p = _random_params(rng, 3, 1)
    p["means"] = np.array([[0.0, 0.0, 0.0], [0.5, 0.2, 0.0], [-0.4, -0.2, 0.1]])
    p["opacity_logits"] = np.array(
        [np.log(0.003 / 0.997), 9.0, 0.5]
    )  # 0.3 % (< 1/255), 0.9999 (clamped at the centre), 62 %
    loss = _Loss(rig, rng)
    g = _check_all(loss, p)
    for kind in KINDS:
        assert np.all(g[kind][0] == 0.0), f"{kind}: the sub-threshold Gaussian has a gradient"


def test_gradient_saturated_transmittance(rng):
    """Five nearly opaque Gaussians stacked along the view axis: compositing stops when T would fall below 1e-4, so the
    ones behind get exactly zero gradient where the front ones saturate, and the front ones match finite differences."""
    rig = _rig(1, rng)
    n = 5
    p = _random_params(rng, n, 0)
    p["means"] = np.stack([np.zeros(n), np.zeros(n), np.linspace(-0.8, 0.8, n)], 1)
    p["log_scales"] = np.tile(
        np.log([1.5, 1.2, 0.3]), (n, 1)
    )  # anisotropic (the rotation matters), over the whole image
    p["quats"] = np.array([1.0, 0.0, 0.0, 0.0]) + 0.1 * rng.normal(size=(n, 4))  # the thin axis along the view
    p["opacity_logits"] = np.full(n, 4.0)  # o = 0.982 each: T < 1e-4 after three
    loss = _Loss(rig, rng)
    img = loss.dr.forward(_gaussians(p), rig)
    assert img.transmittance.numpy().min() < 1e-3  # the stop is reached in the middle of the image
    _check_all(loss, p)
    # where the stop was reached (two splats of T = 0.018 each leave 3.2e-4; a third would pass below 1e-4), the
    # pixels read only the two front Gaussians: a loss on those pixels alone gives the others exactly zero gradient
    start = loss.dr.raster.buffers.tile_start.numpy()
    ii, jj = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    read = img.last.numpy() - start[(ii // 16) * ((W + 15) // 16) + jj // 16].reshape(
        -1
    )  # list entries each pixel read
    saturated = (img.transmittance.numpy() < 1e-3) & (read == 2)
    assert saturated.sum() >= 20
    loss.wr[~saturated] = 0.0
    loss.wa[~saturated] = 0.0
    loss.wd[~saturated] = 0.0
    g = loss.grads(p)
    assert np.abs(g["opacity_logits"][:2]).min() > 0
    for kind in KINDS:
        assert np.all(g[kind][2:] == 0.0), f"{kind}: a Gaussian behind the stop has a gradient"


# ---------------------------------------------------------------------------------------------- the NumPy twin
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_backward_matches_numpy_twin(rng, precision, device):
    """Fresh random scene (10 Gaussians, degree-2 SH, 2 cameras): the kernels' gradients against the twin's, on every
    device. Tolerance: float64 1e-7 relative (norm, per kind); float32 2e-3 (float32 rounding over ~1500 pixels)."""
    rig = _rig(2, rng)
    p = _random_params(rng, 10, 2)
    C = len(rig)
    wr, wa, wd = rng.normal(size=(C, H, W, 3)), rng.normal(size=(C, H, W)), 0.05 * rng.normal(size=(C, H, W))
    bg = (0.2, 0.1, 0.0)
    ref = render_backward_reference(
        p["means"],
        p["quats"],
        p["log_scales"],
        p["opacity_logits"],
        p["sh"],
        rig.Ks,
        rig.viewmats,
        W,
        H,
        wr,
        wa,
        wd,
        near=0.01,
        background=bg,
    )
    dt = np.float64 if precision == "float64" else np.float32
    dr = DifferentiableRasterizer(device, precision=precision)
    v3, sc = (wp.vec3d, wp.float64) if dt == np.float64 else (wp.vec3, wp.float32)
    dr.forward(_gaussians(p, device=device, dtype=dt), rig, background=bg)
    g = dr.backward(
        wp.array(wr.reshape(-1, 3).astype(dt), dtype=v3, device=device),
        wp.array(wa.reshape(-1).astype(dt), dtype=sc, device=device),
        wp.array(wd.reshape(-1).astype(dt), dtype=sc, device=device),
    ).numpy()
    tol = 1e-7 if precision == "float64" else 2e-3
    for kind in KINDS:
        rel = np.linalg.norm(g[kind] - ref[kind]) / np.linalg.norm(ref[kind])
        assert rel <= tol, (kind, rel)


def test_twin_matches_finite_differences(rng):
    """The twin itself against finite differences of the forward (one scene, the means and SH): the two sides of the
    kernel-twin comparison are each right, not only equal.  Tolerance as the module's."""
    rig = _rig(1, rng)
    p = _random_params(rng, 5, 1)
    loss = _Loss(rig, rng, background=(0.0, 0.0, 0.0))
    ref = render_backward_reference(
        p["means"],
        p["quats"],
        p["log_scales"],
        p["opacity_logits"],
        p["sh"],
        rig.Ks,
        rig.viewmats,
        W,
        H,
        loss.wr.reshape(1, H, W, 3),
        loss.wa.reshape(1, H, W),
        loss.wd.reshape(1, H, W),
        near=0.01,
    )
    for kind in ("means", "sh", "quats"):
        fd, kink = _finite_differences(loss, p, kind)
        _check_kind(ref[kind], fd, kink, kind)


def test_backward_before_forward_and_wrong_shapes():
    dr = DifferentiableRasterizer("cpu", precision="float64")
    with pytest.raises(RuntimeError, match="forward first"):
        dr.backward(wp.zeros(4, dtype=wp.vec3d))
    rng = np.random.default_rng(0)
    rig = _rig(1, rng)
    dr.forward(_gaussians(_random_params(rng, 2, 0)), rig)
    with pytest.raises(ValueError, match="grad_rgb"):
        dr.backward(wp.zeros(4, dtype=wp.vec3d))
    with pytest.raises(TypeError, match="means"):
        dr.forward(_gaussians(_random_params(rng, 2, 0), dtype=np.float32), rig)
