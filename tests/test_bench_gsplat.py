"""``benchmarks/render.py --gsplat``: everything of the side-by-side comparison except gsplat's own CUDA call.

gsplat (PyTorch, CUDA) is a benchmark dependency that this machine lacks. The comparison code takes gsplat's
``rasterization``, the NumPy <-> tensor conversions and the synchronisation as arguments; here a NumPy stand-in
takes gsplat's place. It accepts only gsplat 1.5's argument names, checks every argument's shape, dtype and
meaning as gsplat's documentation states them (linear scales, activated opacities, wxyz quaternions, world->camera
[C,4,4] matrices, SH [N,K,3] with (d+1)^2 <= K), rebuilds the Gaussians from them and renders them with our
rasterizer in gsplat's output layout (colors [C,H,W,X] with the expected depth last, alphas [C,H,W,1]). A wrong
conversion (log scales passed as scales, logits as opacities, a transposed view matrix, a depth channel in the
wrong place) therefore changes the stand-in's images and fails the agreement check.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os

import numpy as np
import pytest

from codgs_warp.cameras import CameraRig
from codgs_warp.gaussians import Gaussians
from codgs_warp.rendering import Rasterizer

_HERE = os.path.dirname(os.path.abspath(__file__))


def _load_render_bench():
    spec = importlib.util.spec_from_file_location("render_bench", os.path.join(_HERE, "..", "benchmarks", "render.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


rb = _load_render_bench()

# gsplat 1.5.3's rasterization(): every parameter name (from its signature)
GSPLAT_PARAMS = {
    "means",
    "quats",
    "scales",
    "opacities",
    "colors",
    "viewmats",
    "Ks",
    "width",
    "height",
    "near_plane",
    "far_plane",
    "radius_clip",
    "eps2d",
    "sh_degree",
    "packed",
    "tile_size",
    "backgrounds",
    "render_mode",
    "sparse_grad",
    "absgrad",
    "rasterize_mode",
    "channel_chunk",
    "distributed",
    "camera_model",
    "segmented",
    "covars",
    "with_ut",
    "with_eval3d",
    "radial_coeffs",
    "tangential_coeffs",
    "thin_prism_coeffs",
    "ftheta_coeffs",
    "rolling_shutter",
    "viewmats_rs",
}


class FakeGsplat:
    """gsplat.rasterization's contract, computed by our rasterizer on the CPU device (NumPy in, NumPy out)."""

    def __init__(self):
        self.calls = []
        self.ras = Rasterizer("cpu")

    def __call__(self, **kw):
        unknown = set(kw) - GSPLAT_PARAMS
        assert not unknown, f"not gsplat arguments: {unknown}"
        self.calls.append({k: v for k, v in kw.items() if not isinstance(v, np.ndarray)})
        means, quats, scales, opac = kw["means"], kw["quats"], kw["scales"], kw["opacities"]
        viewmats, Ks, colors = kw["viewmats"], kw["Ks"], kw["colors"]
        N, C = means.shape[0], viewmats.shape[0]
        for a in (means, quats, scales, opac, viewmats, Ks, colors):
            assert a.dtype == np.float32 and a.flags.c_contiguous
        assert means.shape == (N, 3) and quats.shape == (N, 4) and scales.shape == (N, 3) and opac.shape == (N,)
        assert viewmats.shape == (C, 4, 4) and Ks.shape == (C, 3, 3)
        assert np.allclose(viewmats[:, 3], [0, 0, 0, 1]) and np.allclose(Ks[:, 2], [0, 0, 1])
        assert (scales > 0).all() and ((opac > 0) & (opac < 1)).all()
        assert isinstance(kw["width"], int) and isinstance(kw["height"], int)
        assert kw["render_mode"] in ("RGB", "D", "ED", "RGB+D", "RGB+ED")
        assert kw["rasterize_mode"] == "classic" and kw["tile_size"] == 16 and kw["eps2d"] == 0.3
        sh_degree = kw["sh_degree"]
        if sh_degree is None:
            assert colors.ndim == 2 and colors.shape[0] == N
            sh = np.zeros((N, 1, 3), np.float32)
            assert kw["render_mode"] in ("D", "ED"), "post-activation colours are not what this benchmark passes"
        else:
            assert (
                colors.ndim == 3
                and colors.shape[0] == N
                and colors.shape[2] == 3
                and (sh_degree + 1) ** 2 <= colors.shape[1]
            )
            sh = colors
        g = Gaussians.from_arrays(means=means, quats=quats, scales=scales, opacities=opac, sh=sh, device="cpu")
        rig = CameraRig.from_arrays(Ks=Ks, viewmats=viewmats, width=kw["width"], height=kw["height"])
        self.ras.near = kw["near_plane"]
        mode = {"RGB": "rgb", "ED": "depth", "RGB+ED": "rgb+depth"}[kw["render_mode"]]
        out = rb.our_images(self.ras, g, rig, mode)
        chans = []
        if out["rgb"] is not None:
            chans.append(out["rgb"])
        if out["depth"] is not None:
            # gsplat's ED: the accumulated depth over the alpha clamped at 1e-10 (0 where nothing is hit, as ours)
            chans.append((out["depth"] * out["alpha"] / np.maximum(out["alpha"], 1e-10))[..., None])
        return np.concatenate(chans, -1), out["alpha"][..., None], {}


def _side(fake):
    return rb.GsplatSide(fake, lambda a: a, lambda a: a, lambda: None, version="stand-in")


@pytest.fixture(scope="module")
def scene():
    g = rb.capture_scene(3000, wall=False, seed=5, device="cpu")
    rig = rb.dome_rig(3, 96, 64)
    return g, rig


def test_gsplat_arrays_are_gsplats_conventions(scene):
    g, rig = scene
    for mode in ("depth", "rgb", "rgb+depth"):
        a = rb.gsplat_arrays(g, rig, mode)
        np.testing.assert_allclose(a["scales"], np.exp(g.log_scales.numpy()), rtol=1e-6)  # linear, not log
        np.testing.assert_allclose(a["opacities"], 1 / (1 + np.exp(-g.opacity_logits.numpy())), rtol=1e-6)  # activated
        np.testing.assert_allclose(np.linalg.norm(a["quats"], axis=1), 1.0, rtol=1e-6)
        np.testing.assert_allclose(a["viewmats"], rig.viewmats.astype(np.float32))
        assert a["colors"].shape == ((g.count, 1) if mode == "depth" else (g.count, 16, 3))
    kw = rb.gsplat_kwargs(a, rig, "rgb+depth", near=0.02, packed=False, sh_degree=3)
    assert (
        set(kw) <= GSPLAT_PARAMS and kw["render_mode"] == "RGB+ED" and kw["near_plane"] == 0.02 and kw["sh_degree"] == 3
    )
    assert rb.gsplat_kwargs(a, rig, "depth", near=0.01, packed=True, sh_degree=3)["sh_degree"] is None
    with pytest.raises(ValueError, match="depth\\+id"):
        rb.gsplat_arrays(g, rig, "depth+id")


@pytest.mark.parametrize("mode", ["depth", "rgb+depth", "rgb"])
def test_gsplat_side_agrees_with_a_faithful_stand_in(scene, mode):
    """The whole comparison path with the stand-in: it must agree (the same renderer behind gsplat's interface),
    time both packings and report the ratio."""
    g, rig = scene
    fake = FakeGsplat()
    ras = Rasterizer("cpu")
    ours = rb.our_images(ras, g, rig, mode)
    res = _side(fake).run(g, rig, mode, near=ras.near, ours=ours, ours_ms=2.0, runs=2, warmup=1, graph_ms=1.0)
    assert res["agree"], res
    assert {c["packed"] for c in fake.calls} == {True, False}
    assert set(res["ms"]) == {"packed", "unpacked"} and res["best"] in res["ms"]
    assert math.isclose(res["ratio"], 2.0 / res["best_ms"]) and math.isclose(res["ratio_graph"], 1.0 / res["best_ms"])
    ag = res["agreement_packed_true"]
    assert ag["alpha_mean_abs"] < 1e-6
    if mode != "rgb":
        assert ag["depth_pixels_compared"] > 100 and ag["depth_median_abs_m"] < 1e-6
    json.dumps(res, allow_nan=False)  # goes into the JSON as is (an infinite PSNR is written as "inf")
    # the per-camera loop: one call per camera, each with one camera's matrices
    fake.calls.clear()
    res = _side(fake).run(g, rig, mode, near=ras.near, ours=ours, ours_ms=2.0, runs=2, warmup=1, loop=True)
    assert "agree" not in res and len(fake.calls) == 2 * (2 + 1) * len(rig)


def test_gsplat_conversion_mistakes_fail_the_check(scene):
    """A stand-in fed what a careless conversion would pass renders something else, and the check says so."""
    g, rig = scene
    ras = Rasterizer("cpu")
    ours = rb.our_images(ras, g, rig, "rgb+depth")

    class LogScales(FakeGsplat):  # log scales passed for scales (would be negative: clamp to keep the stand-in going)
        def __call__(self, **kw):
            kw["scales"] = np.ascontiguousarray(np.maximum(np.log(kw["scales"]) + 5.0, 1e-4), np.float32)
            return super().__call__(**kw)

    class Transposed(FakeGsplat):  # camera->world rotation instead of world->camera
        def __call__(self, **kw):
            v = kw["viewmats"].copy()
            v[:, :3, :3] = np.transpose(v[:, :3, :3], (0, 2, 1))
            kw["viewmats"] = v
            return super().__call__(**kw)

    for bad in (LogScales, Transposed):
        res = _side(bad()).run(g, rig, "rgb+depth", near=ras.near, ours=ours, ours_ms=1.0, runs=1, warmup=0)
        assert not res["agree"], bad.__name__


def test_compare_limits():
    rng = np.random.default_rng(0)
    C, H, W = 2, 32, 48
    rgb = rng.uniform(0, 1, (C, H, W, 3)).astype(np.float32)
    alpha = rng.uniform(0.6, 1, (C, H, W)).astype(np.float32)
    depth = rng.uniform(4, 6, (C, H, W)).astype(np.float32)
    ours = {"rgb": rgb, "alpha": alpha, "depth": depth}
    same = rb.compare_to_gsplat(ours, {k: v.copy() for k, v in ours.items()})
    assert same["agree"] and same["rgb_psnr_db"] == "inf"
    # 1 % RMS colour noise is 40 dB: agrees; 3 % is 30.5 dB: does not
    for sigma, ok in ((0.01, True), (0.03, False)):
        r = rb.compare_to_gsplat(ours, dict(ours, rgb=rgb + rng.normal(0, sigma, rgb.shape).astype(np.float32)))
        assert r["agree"] is ok, (sigma, r)
    # a depth offset of 2 mm everywhere: median over the 1 mm limit
    assert not rb.compare_to_gsplat(ours, dict(ours, depth=depth + 0.002))["agree"]
    # 0.5 % of pixels 10 cm off (silhouettes): agrees; 2 %: does not
    for frac, ok in ((0.005, True), (0.02, False)):
        d = depth.copy()
        d.reshape(-1)[rng.choice(d.size, int(frac * d.size), replace=False)] += 0.1
        assert rb.compare_to_gsplat(ours, dict(ours, depth=d))["agree"] is ok, frac
    # alpha: a few pixels off (tile borders) agree; a shift of the whole image does not
    a = alpha.copy()
    a.reshape(-1)[:3] -= 0.2
    assert rb.compare_to_gsplat(ours, dict(ours, alpha=a))["agree"]
    assert not rb.compare_to_gsplat(ours, dict(ours, alpha=alpha - 0.01))["agree"]
    # depth conversion: gsplat's channel layout to ours (0 where nothing is hit)
    cols = np.concatenate([rgb, depth[..., None]], -1)
    al = alpha.copy()
    al[0, 0, 0] = 0.0
    im = rb.gsplat_images(cols, al[..., None], "rgb+depth")
    assert im["depth"][0, 0, 0] == 0.0 and np.array_equal(im["rgb"], rgb) and im["depth"][1, 3, 4] == depth[1, 3, 4]
    assert rb.gsplat_images(depth[..., None], alpha[..., None], "depth")["rgb"] is None


def test_gsplat_unavailable_says_why():
    why = rb.gsplat_unavailable("cpu")
    assert isinstance(why, str) and "cpu" in why


def test_main_with_gsplat_writes_ratios_and_stops_after_an_error(tmp_path, monkeypatch, capsys):
    """render.py --gsplat end to end (main, printing, JSON) with the stand-in in gsplat's place; then a gsplat whose
    call fails: the error is recorded once and the remaining configurations run without it."""
    monkeypatch.setattr(rb, "gsplat_unavailable", lambda device: None)
    monkeypatch.setattr(rb, "torch_side", lambda: _side(FakeGsplat()))
    out = tmp_path / "render.json"
    assert (
        rb.main(["--device", "cpu", "--quick", "--gsplat", "--only", "panoptic_rgb4", "--no-graph", "--json", str(out)])
        == 0
    )
    doc = json.loads(out.read_text())
    assert doc["complete"] and doc["gsplat"]["ran"] and doc["gsplat"]["agree"] == {"panoptic_rgb4": True}
    r = doc["results"][0]["gsplat"]
    assert math.isclose(doc["gsplat"]["ratios"]["panoptic_rgb4"], doc["results"][0]["ms"]["median"] / r["best_ms"])
    assert "images agree" in capsys.readouterr().out

    class Broken(FakeGsplat):
        def __call__(self, **kw):
            raise RuntimeError("Error building extension 'gsplat_cuda'")

    monkeypatch.setattr(rb, "torch_side", lambda: _side(Broken()))
    assert (
        rb.main(
            [
                "--device",
                "cpu",
                "--quick",
                "--gsplat",
                "--only",
                "panoptic_rgb4,panoptic_rgbdepth27",
                "--no-graph",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    first, second = doc["results"]
    assert "gsplat_cuda" in first["gsplat"]["error"] and "gsplat" not in second
    assert not doc["gsplat"]["ran"] and "gsplat_cuda" in doc["gsplat"]["skipped"]
