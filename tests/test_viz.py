"""codgs_warp.viz: every figure builds headless from the objects the pipeline produces, and draws what it is given
(arrow positions and lengths, grey invalid voxels, per-scale counts), without recomputing anything."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.collections import PathCollection
from matplotlib.figure import Figure
from matplotlib.quiver import Quiver

from codgs_warp import viz
from codgs_warp.cameras import CameraRig
from codgs_warp.codec import FrameMotion
from codgs_warp.motion import VoxelField


def _ring_rig(C: int = 5, radius: float = 3.0, W: int = 160, H: int = 96) -> CameraRig:
    """C cameras on a ring at z = 1 m looking at the origin (z up)."""
    Ks = np.tile(np.array([[120.0, 0, W / 2], [0, 120.0, H / 2], [0, 0, 1.0]]), (C, 1, 1))
    V = []
    for k in range(C):
        a = 2 * np.pi * k / C
        c = np.array([radius * np.cos(a), radius * np.sin(a), 1.0])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        M = np.eye(4)
        M[:3, :3] = np.stack([x, y, z])
        M[:3, 3] = -M[:3, :3] @ c
        V.append(M)
    return CameraRig.from_arrays(Ks=Ks, viewmats=np.array(V), width=W, height=H)


def _field(rng, V: int = 40, scale: float = 0.25) -> VoxelField:
    """A VoxelField of V voxels on the grid of ``scale`` with small random rotations about z and translations."""
    centres = (np.floor(rng.normal(size=(V, 3)) / scale) + 0.5) * scale
    angles = rng.normal(size=V) * 0.05
    R = np.stack([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in angles])
    t = rng.normal(size=(V, 3)) * 0.01
    valid = rng.uniform(size=V) > 0.3
    n_cams = rng.integers(1, 5, V).astype(np.int32)
    return VoxelField(
        scale=scale,
        centers=centres,
        R=R,
        t=t,
        rho=rng.uniform(0, 2e-3, V),
        eta=rng.uniform(0, 1, V),
        count=rng.integers(1, 200, V).astype(np.int32),
        n_cams=n_cams,
        camera_mask=((1 << n_cams.astype(np.int64)) - 1),
        valid=valid,
        moving=valid & (rng.uniform(size=V) > 0.5),
    )


def _quivers(fig: Figure) -> list[Quiver]:
    return [c for ax in fig.axes for c in ax.collections if isinstance(c, Quiver)]


def test_voxel_displacements_of_known_transforms(rng):
    # a rotation about the voxel's own centre leaves the centre in place; a pure translation moves it by t
    f = _field(rng, V=6)
    c, R = f.centers, f.R
    f = dataclasses.replace(f, t=c - np.einsum("vij,vj->vi", R, c))  # R c + t = c
    np.testing.assert_allclose(viz.voxel_displacements(f), 0.0, atol=1e-12)
    f = dataclasses.replace(f, R=np.tile(np.eye(3), (6, 1, 1)), t=rng.normal(size=(6, 3)))
    np.testing.assert_allclose(viz.voxel_displacements(f), f.t, atol=1e-12)


def test_plot_rig_draws_every_camera(tmp_path, rng):
    rig = _ring_rig(5)
    fig = viz.plot_rig(rig, points=rng.normal(size=(300, 3)) * 0.3, highlight=[2])
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    centres = [c for c in ax.collections if isinstance(c, PathCollection)][0]
    assert len(centres.get_offsets()) == 5
    assert len(ax.texts) == 5 and ax.texts[0].get_text().strip() == rig.names[0]
    fig = viz.plot_rig(rig, test=_ring_rig(2, radius=4.0))
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["train (5)", "test (2)"]
    fig.savefig(tmp_path / "rig.png")
    assert (tmp_path / "rig.png").stat().st_size > 1000


def test_plot_motion_vectors_arrows_go_from_src_to_dst(rng):
    M, H, W = 60, 48, 80
    dst = rng.uniform(0, [W, H], (M, 2)).astype(np.float32)
    src = (dst + rng.normal(size=(M, 2))).astype(np.float32)
    src[:10] = dst[:10]  # ten still blocks: dots, no arrows
    fm = FrameMotion(
        index=3,
        kind="P",
        dst=dst,
        src=src,
        size=np.full((M, 2), 16, np.int32),
        image=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
    )
    fig = viz.plot_motion_vectors(fm, min_magnitude=1e-6, max_arrows=None)
    (q,) = _quivers(fig)
    assert q.N == M - 10
    order = np.lexsort(q.XY.T)
    ref = np.lexsort(src[10:].T.astype(np.float64))
    np.testing.assert_allclose(q.XY[order], src[10:][ref], atol=1e-5)
    np.testing.assert_allclose(np.stack([q.U, q.V], 1)[order], (dst - src)[10:][ref], atol=1e-5)
    assert fig.axes[0].images[0].get_extent() == [0, W, H, 0]  # pixel centres at half-integers
    # the image may come separately (decoded elsewhere), or not at all
    fm = dataclasses.replace(fm, image=None)
    assert isinstance(viz.plot_motion_vectors(fm), Figure)
    assert viz.plot_motion_vectors(fm, image=np.zeros((H, W, 3), np.uint8)).axes[0].images


def test_plot_motion_vectors_of_an_i_frame_is_empty_but_valid():
    fm = FrameMotion(
        index=0,
        kind="I",
        dst=np.zeros((0, 2), np.float32),
        src=np.zeros((0, 2), np.float32),
        size=np.zeros((0, 2), np.int32),
        image=np.zeros((16, 16, 3), np.uint8),
    )
    fig = viz.plot_motion_vectors(fm)
    assert not _quivers(fig)


@pytest.mark.parametrize("view", ["3d", "top"])
def test_plot_correspondences(view, rng):
    rig = _ring_rig(4)
    p_s = rng.normal(size=(200, 3))
    p_d = p_s + [0.01, 0.0, 0.0]
    cam = rng.integers(0, 4, 200)
    fig = viz.plot_correspondences(p_s, p_d, cam, rig=rig, view=view, arrow_scale=5)
    leg = fig.axes[0].get_legend()
    assert [t.get_text() for t in leg.get_texts()] == [f"{rig.names[k]} ({(cam == k).sum()})" for k in range(4)]
    with pytest.raises(ValueError, match="disagree"):
        viz.plot_correspondences(p_s, p_d[:-1], cam)


def test_plot_voxel_field_top_view_draws_valid_arrows_and_grey_invalid(rng):
    f = _field(rng)
    fig = viz.plot_voxel_field(f, color_by="rho", view="top", arrow_scale=10.0)
    (q,) = _quivers(fig)
    valid = f.valid
    assert q.N == valid.sum()
    d = viz.voxel_displacements(f)[valid]
    np.testing.assert_allclose(np.sort(q.U), np.sort(10.0 * d[:, 0]), rtol=1e-6, atol=1e-9)
    grey = [
        c for c in fig.axes[0].collections if isinstance(c, PathCollection) and len(c.get_offsets()) == (~valid).sum()
    ]
    assert grey and np.allclose(grey[0].get_facecolor()[0][:3], viz.INVALID_GREY)
    assert "x10" in fig.axes[0].get_title()
    # moving voxels are circles, valid static ones squares
    sizes = sorted(len(c.get_offsets()) for c in fig.axes[0].collections if isinstance(c, PathCollection))
    assert sizes == sorted([int((~valid).sum()), int(f.moving.sum()), int((valid & ~f.moving).sum())])
    cbar = [a for a in fig.axes if a.get_ylabel().startswith("fit residual")]
    assert cbar  # rho is shown in mm with a colour bar


@pytest.mark.parametrize("color_by", ["rho", "eta", "count", "n_cams", "motion"])
def test_plot_voxel_field_one_panel_per_scale_3d(color_by, rng):
    fields = [_field(rng, 30, 0.5), _field(rng, 50, 0.25)]
    fig = viz.plot_voxel_field(fields, color_by=color_by, view="3d")
    panels = [a for a in fig.axes if a.name == "3d"]
    assert len(panels) == 2
    assert panels[0].get_title().startswith("s = 0.5 m") and panels[1].get_title().startswith("s = 0.25 m")
    # 'auto' arrows: the longest valid arrow is one voxel edge long
    f = fields[1]
    k = float(panels[1].get_title().split(" x")[-1])
    dmax = np.linalg.norm(viz.voxel_displacements(f)[f.valid], axis=1).max()
    assert k * dmax == pytest.approx(0.25, rel=1e-2)


def test_plot_voxel_field_with_no_valid_voxel_and_bad_options(rng):
    f = _field(rng, 10)
    f = dataclasses.replace(f, valid=np.zeros(10, bool), moving=np.zeros(10, bool))
    assert isinstance(viz.plot_voxel_field(f, view="top"), Figure)
    with pytest.raises(ValueError, match="color_by"):
        viz.plot_voxel_field(f, color_by="colour")
    with pytest.raises(ValueError, match="view"):
        viz.plot_voxel_field(f, view="side")


def test_plot_scale_selection_counts(rng):
    N = 500
    means = rng.normal(size=(N, 3))
    sel = {r: rng.integers(-1, 3, N) for r in ("ff", "fr", "ir")}
    fig = viz.plot_scale_selection(means, sel, [1.0, 0.5, 0.25])
    titles = [a.get_title() for a in fig.axes[:3]]
    assert titles == [f"{r.upper()}: {(s >= 0).sum()}/{N} with a valid scale" for r, s in sel.items()]
    bars = fig.axes[3].patches
    heights = np.array([b.get_height() for b in bars]).reshape(3, 4)
    for k, s in enumerate(sel.values()):
        np.testing.assert_array_equal(heights[k], [(s == q).sum() for q in range(-1, 3)])
    with pytest.raises(ValueError, match="outside"):
        viz.plot_scale_selection(means, {"ff": np.full(N, 3)}, [1.0, 0.5, 0.25])


def test_plot_gaussian_motion_and_images(rng):
    before = rng.normal(size=(400, 3))
    after = before.copy()
    after[:100] += [0.02, 0.0, 0.0]
    truth = before + [0.02, 0.0, 0.0]
    fig = viz.plot_gaussian_motion(before, after, truth=truth)
    q_true, q = _quivers(fig)
    assert q.N == 100 and q_true.N == 400
    assert "100/400" in fig.axes[0].get_title()
    assert "recovered 25 %" in fig.axes[2].get_title()  # 100 of 400 moved by the full 2 cm
    imgs = [
        rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
        rng.uniform(size=(24, 32, 3)),
        rng.uniform(size=(24, 32)),
    ]
    fig = viz.plot_images(imgs, ["u8", "f", "depth"])
    assert len([a for a in fig.axes if a.images]) == 3


def test_plot_kabsch_precision(rng):
    errs = {
        "planar": {"float32": rng.uniform(size=8) * 1e-3, "float64": np.zeros(8)},
        "far": {"float32": rng.uniform(size=8), "float64": rng.uniform(size=8) * 1e-12},
    }
    fig = viz.plot_kabsch_precision(errs)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    assert [t.get_text() for t in ax.get_xticklabels()] == ["planar", "far"]


def test_gop_and_pareto_from_json_files(tmp_path):
    metrics = {
        "frames": 4,
        "device": "cpu",
        "methods": {
            "codec": {"psnr": [30.0, 29.0, 28.5, 28.0], "ssim": [0.9, 0.89, 0.88, 0.87]},
            "static": {"psnr": [30.0, 28.0, 27.0, 26.0], "ssim": [0.9, 0.87, 0.85, 0.84]},
        },
    }
    p = tmp_path / "metrics.json"
    p.write_text(json.dumps(metrics))
    fig = viz.plot_gop(p, path=tmp_path / "gop.png")
    assert len(fig.axes) == 4 and (tmp_path / "gop.png").exists()
    rows = [
        {"label": "light", "group": "preset", "end_to_end_ms": 3.0, "psnr": 30.0},
        {"label": "heavy", "group": "preset", "end_to_end_ms": 5.0, "psnr": 31.0},
    ]
    fig = viz.plot_pareto({"rows": rows}, path=tmp_path / "pareto.png")
    assert (tmp_path / "pareto.png").exists() and fig.axes[0].get_xlabel().startswith("end-to-end")


def test_plot_stage_times_stacks_every_stage():
    metrics = {
        "device": "cpu",
        "kinds": ["I", "P", "P"],
        "methods": {
            "codec": {
                "ms": {
                    "decode": [1.0, 1.0, 1.5],
                    "depth": [0.0, 2.0, 2.5],
                    "lift": [0.0, 0.5, 0.5],
                    "render": [1.0, 1.0, 1.0],
                    "end_to_end": [2.0, 4.5, 5.5],
                }
            }
        },
    }
    fig = viz.plot_stage_times(metrics)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["decode", "depth", "lift", "render"]
    tops = np.array([[p.get_y() + p.get_height() for p in c] for c in ax.containers])
    np.testing.assert_allclose(tops[-1], [2.0, 4.5, 5.5])
    assert "5.0 ms per P-frame" in ax.get_title()
    with pytest.raises(ValueError, match="no method"):
        viz.plot_stage_times(metrics, method="flow")


# ----------------------------------------------------------------------------------------------- real pipeline objects
@pytest.fixture(scope="module")
def plane_step():
    """One real MotionUpdater step (CPU device) on a textured 2 m plane of Gaussians at z = 0 translating by 2 cm
    along x, seen by 5 ring cameras; the MVs are the exact backward block vectors of that motion."""
    from codgs_warp.config import UpdateConfig
    from codgs_warp.gaussians import Gaussians
    from codgs_warp.motion import MotionUpdater

    rig = _ring_rig(5, radius=3.0, W=96, H=64)
    shift = np.array([0.02, 0.0, 0.0])
    g = np.linspace(-0.95, 0.95, 28)
    x, y = np.meshgrid(g, g)
    means = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    N = len(means)
    gauss = Gaussians.from_arrays(
        means=means,
        quats=np.tile([1.0, 0, 0, 0], (N, 1)),
        scales=np.tile([0.05, 0.05, 0.005], (N, 1)),
        opacities=np.full(N, 0.99),
        colors=np.full((N, 3), 0.5),
        device="cpu",
    )
    motions = []
    gx, gy = np.meshgrid(np.arange(4, rig.width, 8) + 0.0, np.arange(4, rig.height, 8) + 0.0)
    dst = np.c_[gx.ravel(), gy.ravel()]
    for c in range(len(rig)):
        c2w = np.linalg.inv(rig.viewmats[c])
        rays = (c2w[:3, :3] @ (np.linalg.inv(rig.Ks[c]) @ np.c_[dst, np.ones(len(dst))].T)).T
        lam = -c2w[2, 3] / rays[:, 2]
        X = c2w[:3, 3] + lam[:, None] * rays  # where dst sees the plane z = 0 at frame t
        hit = (lam > 0) & (np.abs(X[:, 0] - shift[0]) < 0.95) & (np.abs(X[:, 1]) < 0.95)
        X0 = X[hit] - shift
        Xc = X0 @ rig.viewmats[c][:3, :3].T + rig.viewmats[c][:3, 3]
        uv = Xc @ rig.Ks[c].T
        src = uv[:, :2] / uv[:, 2:3]
        m = int(hit.sum())
        motions.append(
            FrameMotion(
                index=1,
                kind="P",
                dst=dst[hit].astype(np.float32),
                src=src.astype(np.float32),
                size=np.full((m, 2), 8, np.int32),
            )
        )
    cfg = UpdateConfig(scales_m=(0.5, 0.25), tau_obs="fixed", tau_min=3, tau_0=6, significance=None)
    before = gauss.means_numpy().copy()
    up = MotionUpdater(cfg, rig, device="cpu")
    stats = up.step(gauss, motions)
    return SimpleNamespace(
        rig=rig, up=up, stats=stats, motions=motions, before=before, after=gauss.means_numpy(), shift=shift, cfg=cfg
    )


def test_real_voxel_field_and_correspondences(plane_step):
    s = plane_step
    assert s.stats.correspondences > 0 and s.stats.valid_voxels[0] > 0
    fields = [s.up.voxel_field(i) for i in range(2)]
    fig = viz.plot_voxel_field(fields, color_by="count", view="top", arrow_scale=1.0)
    quivers = _quivers(fig)
    assert [q.N for q in quivers] == [int(f.valid.sum()) for f in fields if f.valid.any()]
    # the arrows are the fitted displacements of the valid voxel centres; they point along the shift (+x). Their
    # length is below the true 2 cm: Eq. 4 lifts both endpoints at the source depth, so only the part of the motion
    # across each camera's viewing rays is recovered (here about two thirds)
    q = quivers[0]
    np.testing.assert_allclose(
        np.sort(q.U), np.sort(viz.voxel_displacements(fields[0])[fields[0].valid][:, 0]), atol=1e-9
    )
    assert 0.3 * s.shift[0] < np.median(q.U) < 1.2 * s.shift[0]
    assert abs(np.median(q.V)) < 0.2 * s.shift[0]
    assert isinstance(viz.plot_voxel_field(fields[0], color_by="rho", view="3d"), Figure)
    p_s, p_d, cam = s.up.correspondences()
    fig = viz.plot_correspondences(p_s, p_d, cam, rig=s.rig, view="top", arrow_scale=10)
    assert fig.axes[0].get_title().startswith(f"{len(p_s)} correspondences from {len(np.unique(cam))} cameras")


def test_real_motion_vectors_selection_and_moved_gaussians(plane_step):
    s = plane_step
    fig = viz.plot_motion_vectors(s.motions[0], min_magnitude=0.0, max_arrows=None)
    (q,) = _quivers(fig)
    assert q.N == int((np.linalg.norm(s.motions[0].dst - s.motions[0].src, axis=1) > 0).sum())
    sel = s.up.selected_scale()
    fig = viz.plot_scale_selection(s.before, {"fr": sel}, s.stats.scales_m)
    assert fig.axes[0].get_title() == f"FR: {(sel >= 0).sum()}/{len(sel)} with a valid scale"
    fig = viz.plot_gaussian_motion(s.before, s.after, truth=s.before + s.shift)
    assert _quivers(fig)[1].N == int((np.linalg.norm(s.after - s.before, axis=1) > 1e-4).sum())


def test_bounds_zoom_onto_a_region(rng):
    pts = rng.uniform(-5, 5, (1000, 3))
    box = viz.bounds_of(pts[:10], margin=0.0)
    np.testing.assert_allclose(box, [pts[:10].min(0), pts[:10].max(0)])
    assert viz.bounds_of(np.zeros((0, 3))) is None
    f = _field(rng, 60)
    inside = np.all((f.centers >= -1) & (f.centers <= 1), axis=1)
    fig = viz.plot_voxel_field(f, view="top", bounds=[[-1, -1, -1], [1, 1, 1]], arrow_scale=1.0)
    qs = _quivers(fig)
    assert (qs[0].N if qs else 0) == int((inside & f.valid).sum())
    sel = {"fr": rng.integers(-1, 2, 1000)}
    fig = viz.plot_scale_selection(pts, sel, [1.0, 0.5], bounds=box)
    drawn = [c for c in fig.axes[0].collections if isinstance(c, PathCollection)][0]
    assert len(drawn.get_offsets()) == int(np.all((pts >= box[0]) & (pts <= box[1]), axis=1).sum())


def test_figure_png_palette_is_smaller_and_valid(rng):
    import io

    from PIL import Image

    fig = viz.plot_correspondences(
        rng.normal(size=(500, 3)), rng.normal(size=(500, 3)), rng.integers(0, 3, 500), view="top"
    )
    full = viz.figure_png(fig, colors=None)
    small = viz.figure_png(fig)
    assert small[:8] == b"\x89PNG\r\n\x1a\n" and len(small) < len(full)
    a, b = Image.open(io.BytesIO(full)), Image.open(io.BytesIO(small))
    assert a.size == b.size and b.mode == "P"
    assert viz.enable_notebook_png() is False  # not inside IPython here


def test_plot_motion_error_panels_and_lines():
    metrics = {
        "frame_indices": [0, 1, 2],
        "kinds": ["I", "P", "P"],
        "methods": {
            "codec": {
                "motion_error_mm": [0.0, 1.0, 2.0],
                "motion_error_seen_mm": [0.0, 0.5, 1.0],
                "motion_error_unseen_mm": [0.0, 2.0, 4.0],
            },
            "static": {
                "motion_error_mm": [0.0, 2.0, 4.0],
                "motion_error_seen_mm": [0.0, 2.0, 4.0],
                "motion_error_unseen_mm": [0.0, 2.0, None],
            },
            "flow": {"psnr": [30.0, 29.0, 28.0]},
        },
    }  # no motion error: left out
    fig = viz.plot_motion_error(metrics)
    assert [a.get_title() for a in fig.axes] == ["all Gaussians", "seen by a train camera", "seen by none"]
    lines = [l for l in fig.axes[2].get_lines() if l.get_linestyle() == "-"]
    assert len(lines) == 2
    np.testing.assert_array_equal(lines[1].get_ydata(), [0.0, 2.0, np.nan])
    with pytest.raises(ValueError, match="no method"):
        viz.plot_motion_error({"methods": {"codec": {"psnr": [1.0]}}})
