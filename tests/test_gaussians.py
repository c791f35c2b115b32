"""Scene model and INRIA PLY I/O: round trips, conventions and every malformed-file case."""

from __future__ import annotations

import numpy as np
import pytest

from codgs_warp.cameras import CameraRig
from codgs_warp.gaussians import SH_C0, Gaussians, normalize_quats
from codgs_warp.ply import read_ply_vertices, write_ply_vertices


def _random(rng, n=50, sh=None, device="cpu"):
    q = rng.normal(size=(n, 4))
    kw = dict(
        means=rng.normal(size=(n, 3)),
        quats=q,
        scales=rng.uniform(0.01, 0.1, (n, 3)),
        opacities=rng.uniform(0.05, 0.95, n),
        device=device,
    )
    if sh is None:
        return Gaussians.from_arrays(colors=rng.uniform(0, 1, (n, 3)), **kw)
    return Gaussians.from_arrays(sh=rng.normal(size=(n, sh, 3)) * 0.3, **kw)


def test_from_arrays_conventions(device, rng):
    n = 20
    q = rng.normal(size=(n, 4)) * 5.0  # unnormalised on purpose: stored unit
    rgb = rng.uniform(0, 1, (n, 3))
    g = Gaussians.from_arrays(
        means=rng.normal(size=(n, 3)),
        quats=q,
        scales=np.full((n, 3), 0.02),
        opacities=np.full(n, 0.5),
        colors=rgb,
        device=device,
    )
    assert g.count == n and g.sh_degree == 0
    np.testing.assert_allclose(np.linalg.norm(g.quats_numpy(), axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(g.quats_numpy(), q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(g.scales_numpy(), 0.02, rtol=1e-6)
    np.testing.assert_allclose(g.opacities_numpy(), 0.5, atol=1e-6)
    np.testing.assert_allclose(g.colors_numpy(), rgb, atol=1e-6)  # colour = SH0 * C0 + 0.5
    np.testing.assert_allclose(g.sh_numpy()[:, 0] * SH_C0 + 0.5, rgb, atol=1e-6)


@pytest.mark.parametrize("k", [1, 4, 9, 16])
def test_ply_round_trip_is_bit_exact(tmp_path, rng, k):
    g = _random(rng, n=37, sh=k)
    p = tmp_path / "a.ply"
    g.save_ply(p)
    h = Gaussians.load_ply(p)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(g, name).numpy(), getattr(h, name).numpy(), err_msg=name)
    # and a second generation writes identical bytes
    h.save_ply(tmp_path / "b.ply")
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_ply_f_rest_is_channel_major(tmp_path, rng):
    # pins the INRIA layout: f_rest_0..14 are the 15 higher-order R coefficients, then G, then B (degree 3)
    g = _random(rng, n=3, sh=16)
    g.save_ply(tmp_path / "g.ply")
    props = read_ply_vertices(str(tmp_path / "g.ply"))
    sh = g.sh_numpy()
    for c in range(3):
        for j in range(15):
            np.testing.assert_array_equal(props[f"f_rest_{c * 15 + j}"], sh[:, 1 + j, c])
    assert "nx" in props and "opacity" in props


def test_ply_inria_activations(tmp_path):
    # hand-written file in the INRIA convention: sigmoid opacity, exp scale, colour = f_dc * C0 + 0.5
    cols = {
        k: np.zeros(2, np.float32)
        for k in [
            "x",
            "y",
            "z",
            "nx",
            "ny",
            "nz",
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
    }
    cols["opacity"][:] = [0.0, 2.0]
    cols["scale_0"][:] = [np.log(0.5), 0.0]
    cols["rot_0"][:] = [2.0, 1.0]  # unnormalised w
    cols["f_dc_0"][:] = [1.0, -10.0]
    write_ply_vertices(str(tmp_path / "i.ply"), cols)
    g = Gaussians.load_ply(tmp_path / "i.ply")
    np.testing.assert_allclose(g.opacities_numpy(), [0.5, 1 / (1 + np.exp(-2.0))], rtol=1e-6)
    np.testing.assert_allclose(g.scales_numpy()[:, 0], [0.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(g.quats_numpy()[:, 0], [1.0, 1.0])
    np.testing.assert_allclose(g.colors_numpy()[:, 0], [SH_C0 + 0.5, 0.0], rtol=1e-6)  # clamped at 0


def _good_cols(n=4):
    names = [
        "x",
        "y",
        "z",
        "nx",
        "ny",
        "nz",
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
    cols = {k: np.zeros(n, np.float32) for k in names}
    cols["rot_0"][:] = 1.0
    return cols


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda c: c.pop("scale_1"), "scale_1"),
        (lambda c: c.pop("rot_3"), "rot_3"),
        (lambda c: c.update({f"f_rest_{i}": np.zeros(4, np.float32) for i in range(5)}), "f_rest"),
        (lambda c: c["x"].__setitem__(2, np.nan), "'x'"),
        (lambda c: c["opacity"].__setitem__(0, np.inf), "'opacity'"),
        (lambda c: [c[f"rot_{i}"].__setitem__(1, 0.0) for i in range(4)], "zero"),
    ],
)
def test_ply_malformed_raises_naming_file_and_property(tmp_path, mutate, match):
    cols = _good_cols()
    mutate(cols)
    p = tmp_path / "bad.ply"
    write_ply_vertices(str(p), cols)
    with pytest.raises(ValueError, match=match) as e:
        Gaussians.load_ply(p)
    assert "bad.ply" in str(e.value)


def test_ply_zero_vertices_and_garbage(tmp_path):
    write_ply_vertices(str(tmp_path / "empty.ply"), {k: np.zeros(0, np.float32) for k in _good_cols()})
    with pytest.raises(ValueError, match="zero vertices"):
        Gaussians.load_ply(tmp_path / "empty.ply")
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01garbage")
    with pytest.raises(ValueError, match="junk.ply"):
        Gaussians.load_ply(tmp_path / "junk.ply")
    good = tmp_path / "good.ply"
    write_ply_vertices(str(good), _good_cols(100))
    (tmp_path / "trunc.ply").write_bytes(good.read_bytes()[:-10])
    with pytest.raises(ValueError, match="truncated"):
        Gaussians.load_ply(tmp_path / "trunc.ply")
    with pytest.raises(ValueError, match="missing.ply"):
        Gaussians.load_ply(tmp_path / "missing.ply")


def test_ply_ascii_and_big_endian(tmp_path):
    cols = _good_cols(3)
    cols["x"][:] = [1.5, -2.0, 3.25]
    names = list(cols)
    hdr = (
        "ply\nformat ascii 1.0\ncomment hand written\nelement vertex 3\n"
        + "".join(f"property float {k}\n" for k in names)
        + "end_header\n"
    )
    rows = "".join(" ".join(str(float(cols[k][i])) for k in names) + "\n" for i in range(3))
    (tmp_path / "a.ply").write_text(hdr + rows)
    np.testing.assert_array_equal(Gaussians.load_ply(tmp_path / "a.ply").means_numpy()[:, 0], cols["x"])
    arr = np.empty(3, dtype=[(k, ">f4") for k in names])
    for k in names:
        arr[k] = cols[k]
    (tmp_path / "b.ply").write_bytes(hdr.replace("ascii", "binary_big_endian").encode() + arr.tobytes())
    np.testing.assert_array_equal(Gaussians.load_ply(tmp_path / "b.ply").means_numpy()[:, 0], cols["x"])


def test_from_arrays_refuses_bad_values():
    base = dict(
        means=np.zeros((2, 3)),
        quats=[[1, 0, 0, 0]] * 2,
        scales=np.ones((2, 3)),
        opacities=[0.5, 0.5],
        colors=np.zeros((2, 3)),
    )
    for key, val, match in [
        ("quats", [[0, 0, 0, 0], [1, 0, 0, 0]], "zero"),
        ("scales", -np.ones((2, 3)), ">= 0"),
        ("opacities", [0.5, 1.5], r"\[0, 1\]"),
        ("means", [[np.nan, 0, 0], [0, 0, 0]], "non-finite"),
        ("colors", np.zeros((3, 3)), "colors"),
    ]:
        with pytest.raises(ValueError, match=match):
            Gaussians.from_arrays(**{**base, key: val})
    with pytest.raises(ValueError, match="exactly one"):
        Gaussians.from_arrays(**{**base, "sh": np.zeros((2, 1, 3))})


def test_zero_scale_and_empty_scene():
    g = Gaussians.from_arrays(
        means=np.zeros((1, 3)), quats=[[1, 0, 0, 0]], scales=[[0.1, 0.1, 0.0]], opacities=[0.5], colors=[[1, 0, 0]]
    )
    assert np.isfinite(g.log_scales.numpy()).all()  # zero scale stored as a finite, numerically flat log-scale
    e = Gaussians.from_arrays(
        means=np.zeros((0, 3)),
        quats=np.zeros((0, 4)),
        scales=np.zeros((0, 3)),
        opacities=np.zeros(0),
        colors=np.zeros((0, 3)),
    )
    assert len(e) == 0


def test_normalize_quats_idempotent(rng):
    q = normalize_quats(rng.normal(size=(1000, 4)))
    np.testing.assert_array_equal(normalize_quats(q), q)


def test_copy_and_to(device, rng):
    g = _random(rng, device=device)
    h = g.copy()
    h.means.fill_(0.0)
    assert np.abs(g.means_numpy()).sum() > 0
    c = g.to("cpu")
    np.testing.assert_array_equal(c.means_numpy(), g.means_numpy())


# ---------------------------------------------------------------------------------------------- cameras


def _rig_arrays(c=3):
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    V = np.eye(4)
    return np.stack([K] * c), np.stack([V] * c)


def test_rig_basics():
    Ks, Vs = _rig_arrays(3)
    Vs[1, :3, 3] = [1.0, 2.0, 3.0]
    rig = CameraRig.from_arrays(Ks=Ks, viewmats=Vs, width=64, height=48)
    assert rig.count == 3 and rig.names == ("cam00", "cam01", "cam02")
    np.testing.assert_allclose(rig.centers[1], [-1.0, -2.0, -3.0])
    small = rig.resized(0.5)
    assert (small.width, small.height) == (32, 24)
    np.testing.assert_allclose(small.Ks[0], [[50, 0, 16], [0, 50, 12], [0, 0, 1]])
    assert rig.subset([2, 0]).names == ("cam02", "cam00")


def test_rig_refuses_mixed_sizes_and_bad_matrices():
    Ks, Vs = _rig_arrays(2)
    with pytest.raises(ValueError, match="share one image size"):
        CameraRig.from_arrays(Ks=Ks, viewmats=Vs, width=[64, 80], height=[48, 48])
    bad = Ks.copy()
    bad[1, 0, 0] = 0.0
    with pytest.raises(ValueError, match="not invertible"):
        CameraRig.from_arrays(Ks=bad, viewmats=Vs, width=64, height=48)
    badv = Vs.copy()
    badv[0, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="rotation"):
        CameraRig.from_arrays(Ks=Ks, viewmats=badv, width=64, height=48)
    with pytest.raises(ValueError, match="viewmats"):
        CameraRig.from_arrays(Ks=Ks, viewmats=Vs[:, :3], width=64, height=48)
    with pytest.raises(ValueError, match="2 intrinsics but 1"):
        CameraRig.from_arrays(Ks=Ks, viewmats=Vs[:1], width=64, height=48)


def test_codgs_warp_render_is_callable_after_the_submodules_are_imported():
    # pins the public call codgs_warp.render(...): the rasterizer's module is codgs_warp.rendering, and no submodule
    # named "render" shadows the function once every module is imported
    import codgs_warp as cw
    import codgs_warp.motion  # noqa: F401
    import codgs_warp.rendering  # noqa: F401

    g = Gaussians.from_arrays(
        means=[[0.0, 0.0, 2.0]],
        quats=[[1, 0, 0, 0]],
        scales=[[0.1, 0.1, 0.1]],
        opacities=[0.9],
        colors=[[1, 0, 0]],
        device="cpu",
    )
    Ks, Vs = _rig_arrays(1)
    out = cw.render(g, CameraRig.from_arrays(Ks=Ks, viewmats=Vs, width=64, height=48), mode="rgb+depth", device="cpu")
    assert out.rgb.shape == (1, 48, 64, 3) and out.alpha.max() > 0.5
    assert abs(float(out.depth[0, 24, 32]) - 2.0) < 1e-3
