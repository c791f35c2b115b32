"""What a new user with their own capture trips on (issue 24): damaged videos in a COLMAP capture, mistyped paths,
the alignment check's verdict on wrong keyframes, the worked example's keyframes per GOP, the console's columns and
``run --help``. Fixtures are ``codgs-warp synth --layout colmap`` exports of the tiny preset (CPU)."""

from __future__ import annotations

import ast
import importlib.util
import json
import re
import shlex
import shutil
import sys
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import av
import numpy as np
import pytest

from codgs_warp.alignment import check_alignment, first_frames
from codgs_warp.benchmark import format_table
from codgs_warp.cli import main
from codgs_warp.cli.bench import BENCH_COLUMNS
from codgs_warp.cli.run import HELP_GROUPS, SUMMARY_COLUMNS
from codgs_warp.cli.synth import EXPORT_GOP
from codgs_warp.codec.encode import iter_video_frames
from codgs_warp.gaussians import Gaussians
from codgs_warp.io import open_dataset
from codgs_warp.io.keyframes import open_keyframes, write_inria_output

FRAMES = 12


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """``synth --layout colmap``: 12 frames, one I-frame; cameras cam00 (held out) .. cam05."""
    out = tmp_path_factory.mktemp("own") / "capture"
    assert main(["synth", str(out), "--layout", "colmap", "--frames", str(FRAMES), "--device", "cpu", "--quiet"]) == 0
    return out


@pytest.fixture
def capture_copy(capture, tmp_path):
    def make(name="cap"):
        dst = tmp_path / name
        shutil.copytree(capture, dst)
        return dst

    return make


def _cut_before_packet(path, k: int) -> None:
    """Cut ``path`` (an mp4 with its index in front) at the byte where packet ``k`` starts: frames 0..k-1 remain."""
    with av.open(str(path)) as c:
        pos = [p.pos for p in c.demux(c.streams.video[0]) if p.size]
    data = path.read_bytes()
    path.write_bytes(data[: pos[k]])


def _run(cap, out, *extra):
    return main(
        [
            "run",
            str(cap),
            "--keyframes",
            str(cap / "model"),
            "--test-cameras",
            "cam00",
            "--device",
            "cpu",
            "--out",
            str(out),
            "--no-video",
            "--baselines",
            "static",
            *extra,
        ]
    )


# ---------------------------------------------------------------------------------------------- 1. damaged videos
def test_cut_train_video_drops_the_camera_and_the_run_goes_on(capture_copy, tmp_path, capsys):
    """A train camera's video cut after frame 5 (point 1): the run exits 0, warns naming the camera and the frame,
    streams all 12 frames, and the summary says the camera dropped out there (it exited 2 in the COLMAP layout)."""
    cap = capture_copy()
    _cut_before_packet(cap / "videos" / "cam02.mp4", 6)
    out = tmp_path / "out"
    assert _run(cap, out) == 0
    io = capsys.readouterr()
    assert "cam02.mp4: frame 6 does not decode" in io.err and "camera cam02" in io.err, io.err[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == FRAMES and m["complete"] is True
    assert m["dropped_cameras"] == {"cam02": 6}
    assert "train camera cam02: its video does not decode from frame 6 on" in io.out
    assert all(v is not None for v in m["methods"]["codec"]["psnr"])


def test_unreadable_train_video_leaves_the_camera_out(capture_copy, tmp_path, capsys):
    """A train camera's video cut before its first frame ends (nothing decodes): the camera is left out with a
    warning, the other cameras stream."""
    cap = capture_copy()
    p = cap / "videos" / "cam03.mp4"
    p.write_bytes(p.read_bytes()[:1000])
    out = tmp_path / "out"
    assert _run(cap, out) == 0
    io = capsys.readouterr()
    assert "cam03" in io.err and "warning" in io.err
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == FRAMES and m["train_cameras"] == 4


def test_unopenable_train_video_leaves_the_camera_out(capture_copy, tmp_path, capsys):
    """A camera file with its index at the end (as cameras write them), cut in half: it cannot be opened at all; the
    camera is left out with a warning naming the file (it stopped the run with exit 2)."""
    cap = capture_copy()
    p = cap / "videos" / "cam04.mp4"
    frames = list(iter_video_frames(p))
    with av.open(str(p), "w") as c:  # the mp4 muxer's default: index (moov) after the data
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        for f in frames:
            for pk in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                c.mux(pk)
        for pk in s.encode():
            c.mux(pk)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    assert _run(cap, out) == 0
    io = capsys.readouterr()
    assert "cam04.mp4" in io.err and "camera cam04 is left out" in io.err, io.err[-2000:]
    assert json.loads((out / "metrics.json").read_text())["train_cameras"] == 4


def test_cut_test_video_ends_its_metrics_there(capture_copy, tmp_path, capsys):
    """The held-out camera's video cut after frame 7: the run goes on to the end, that camera's metrics stop at
    frame 7 (null after, never NaN), and the summary says so."""
    cap = capture_copy()
    _cut_before_packet(cap / "videos" / "cam00.mp4", 8)
    out = tmp_path / "out"
    assert _run(cap, out) == 0
    io = capsys.readouterr()
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == FRAMES
    assert m["ended_test_cameras"] == {"cam00": 8}
    psnr = m["methods"]["codec"]["psnr"]
    assert all(v is not None for v in psnr[:8]) and all(v is None for v in psnr[8:])
    assert "held-out camera cam00" in io.out and "metrics end at frame 7" in io.out


# ---------------------------------------------------------------------------------------------- 2. mistyped paths
def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    lines = [x for x in err if x.startswith("codgs-warp: error:")]
    assert len(lines) == 1, err
    return lines[0]


def test_mistyped_dataset_names_the_path_typed(capture, monkeypatch, capsys):
    """``run captur/`` blamed the folder it was started from ("no dataset found" for the cwd) (point 2)."""
    monkeypatch.chdir(capture.parent)
    assert main(["run", "captur/", "--device", "cpu"]) == 2
    assert _error_line(capsys) == "codgs-warp: error: captur/: no such file or directory; did you mean capture/?"


def test_mistyped_keyframes_and_out_parent(capture, monkeypatch, capsys, tmp_path):
    monkeypatch.chdir(capture.parent)
    assert main(["run", "capture", "--keyframes", "capture/modle", "--device", "cpu"]) == 2
    line = _error_line(capsys)
    assert (
        line.startswith("codgs-warp: error: capture/modle: no such file or directory (--keyframes)")
        and "capture/model/" in line
    )
    (capture.parent / "runs").mkdir(exist_ok=True)
    assert main(["run", "capture", "--keyframes", "capture/model", "--out", "rnus/mine", "--device", "cpu"]) == 2
    line = _error_line(capsys)
    assert line.startswith("codgs-warp: error: rnus: no such file or directory") and "did you mean runs/?" in line
    assert not (capture.parent / "rnus").exists()


def test_mistyped_view_dataset(capture, monkeypatch, capsys):
    pytest.importorskip("viser")
    monkeypatch.chdir(capture.parent)
    assert main(["view", "captur", "--device", "cpu", "--port", "0"]) == 2
    assert _error_line(capsys) == "codgs-warp: error: captur: no such file or directory; did you mean capture/?"


# ---------------------------------------------------------------------------------------------- 3. the alignment check
def _wrong_keyframe(cap, tmp_path, how: str):
    """The capture's keyframe with its colour channels swapped (in place, other colours) or shifted by 2 m along x."""
    g = Gaussians.load_ply(str(cap / "model" / "point_cloud" / "iteration_30000" / "point_cloud.ply"), device="cpu")
    means, sh = g.means_numpy().copy(), g.sh_numpy().copy()
    if how == "recoloured":
        sh[:, 0, :] = sh[:, 0, ::-1].copy()
    else:
        means += np.array([2.0, 0.0, 0.0], np.float32)
    bad = Gaussians.from_native(
        means=means,
        quats=g.quats_numpy(),
        log_scales=g.log_scales.numpy(),
        opacity_logits=g.opacity_logits.numpy(),
        sh=sh,
        device="cpu",
    )
    return write_inria_output(
        tmp_path / f"model-{how}", bad, open_dataset(cap, test_cameras=["cam00"], progress=False).train
    )


@pytest.mark.parametrize("how", ["recoloured", "shifted"])
def test_a_wrong_keyframe_stops_the_run_unless_forced(capture, tmp_path, capsys, how):
    """A keyframe in place with other colours (it passed at 21.5 dB) and one shifted by 2 m (it failed at 18 dB but
    the run exited 0): exit 2 with the figures, the thresholds derived from the frames and the likely causes; with
    --force the run streams and the summary says it failed (point 3)."""
    kf = _wrong_keyframe(capture, tmp_path, how)
    out = tmp_path / "out"
    argv = [
        "run",
        str(capture),
        "--keyframes",
        str(kf),
        "--test-cameras",
        "cam00",
        "--device",
        "cpu",
        "--frames",
        "2",
        "--baselines",
        "none",
        "--no-video",
        "--out",
        str(out),
    ]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert (
        "alignment check failed" in line
        and "Thresholds from the data" in line
        and "noise floor" in line
        and "--force" in line
    )
    assert ("wrong colours on the right structure" in line) == (how == "recoloured")
    assert ("structure" in line.split("Thresholds")[0]) == (how == "shifted")
    assert not out.exists()
    assert main(argv + ["--force"]) == 0
    io = capsys.readouterr()
    assert "alignment check FAILED (streamed anyway, --force)" in io.out
    a = json.loads((out / "metrics.json").read_text())["alignment"]
    assert a["ok"] is False and len(a["noise_sigma_per_camera"]) == 5 and a["threshold"] > a["flat_psnr_per_camera"][0]


def test_the_right_keyframe_passes_with_a_margin(capture):
    """The capture's own keyframe passes both tests, with the own-frame structure well above the best wrong camera's."""
    ds = open_dataset(capture, test_cameras=["cam00"], progress=False)
    rep = check_alignment(open_keyframes(capture / "model").load(0, "cpu"), ds.train, first_frames(ds.train_videos))
    assert rep.ok, rep.message()
    assert min(rep.structure_per_camera) > max(rep.structure_needed_per_camera)
    assert all(p > t + 3 for p, t in zip(rep.psnr_per_camera, rep.threshold_per_camera))
    assert all(0.3 < s < 3 for s in rep.noise_sigma_per_camera)  # the synthetic frames' sensor noise is 1 level


# ---------------------------------------------------------------------------------------------- 5. per-GOP columns
@pytest.fixture(scope="module")
def three_gops(tmp_path_factory):
    """A synthetic dataset of 12 frames with an I-frame (and its keyframe) every 4: three GOPs."""
    out = tmp_path_factory.mktemp("gops") / "ds"
    assert main(["synth", str(out), "--frames", "12", "--gop", "4", "--device", "cpu", "--quiet"]) == 0
    return out


def test_the_summary_reports_per_gop(three_gops, tmp_path, capsys):
    """With several GOPs the 'last' columns were one GOP's end among many (point 5): the summary now has the PSNR at
    each GOP's end and the gains over static (mean and end of GOP), each averaged over the GOPs."""
    out = tmp_path / "out"
    assert (
        main(["run", str(three_gops), "--device", "cpu", "--baselines", "static", "--no-video", "--out", str(out)]) == 0
    )
    stdout = capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    s = m["methods"]["codec"]["summary"]
    assert s["gops"] == 3 and s["gop_starts"] == [0, 4, 8]
    psnr, st = np.array(m["methods"]["codec"]["psnr"]), np.array(m["methods"]["static"]["psnr"])
    assert s["psnr_end_gop"] == pytest.approx(psnr[[3, 7, 11]].mean())
    assert s["delta_psnr_end_gop_vs_static"] == pytest.approx((psnr - st)[[3, 7, 11]].mean())
    gains = [(psnr - st)[a + 1 : a + 4].mean() for a in (0, 4, 8)]
    assert s["delta_psnr_mean_gop_vs_static"] == pytest.approx(np.mean(gains))
    head = stdout.splitlines()[0]
    assert [c for c in SUMMARY_COLUMNS if c in head] == list(SUMMARY_COLUMNS) and "last" not in head
    assert "GOPs: 3 (starting at frames 0, 4, 8)" in stdout and "averaged over the GOPs" in stdout


def test_every_console_column_is_defined_in_help_and_readme(capsys):
    """Every column of the run summary and of the bench table is defined in its --help and in docs/OUTPUTS.md (what a
    run prints and writes, which the README links)."""
    readme = (Path(__file__).resolve().parents[1] / "docs" / "OUTPUTS.md").read_text()
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    run_help = capsys.readouterr().out
    for col, text in SUMMARY_COLUMNS.items():
        assert f"  {col}  " in run_help and text.split()[0] in run_help
        assert f"`{col}`" in readme, col
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    bench_help = capsys.readouterr().out
    defined = {c for k in BENCH_COLUMNS for c in k.split(", ")}
    for col in re.split(r"\s{2,}", format_table([]).strip()):
        assert col in defined, col
        assert f"`{col}`" in readme, col
    for k in BENCH_COLUMNS:
        assert f"  {k}\n" in bench_help


# ---------------------------------------------------------------------------------------------- 6. grouped --help
def test_run_help_is_grouped_with_an_example_each(capsys):
    """``run --help`` was a flat list of 20 options (point 6): argument groups in order, each with one example, and
    no option left outside them."""
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    heads = [
        ln[:-1]
        for ln in text.splitlines()
        if ln.endswith(":") and not ln.startswith(" ") and ln[:-1] in (*HELP_GROUPS, "options")
    ]
    assert heads == ["options", *HELP_GROUPS]
    blocks = re.split(r"\n(?=\S[^\n]*:\n)", text)
    for b in blocks:
        name = b.split(":\n", 1)[0]
        if name in HELP_GROUPS:
            assert "\n  example: " in b, name
            assert re.search(r"\n  (--[a-z]|dataset)", b), name
        if name == "options":
            assert re.findall(r"\n  (-\S+)", b) == ["-h,"]


# ---------------------------------------------------------------------------------------------- 4. the worked example
def test_the_worked_example_has_a_keyframe_per_gop(tmp_path, capsys):
    """``synth --layout colmap --frames 20`` wrote one keyframe and a command streaming every frame from it (point 4):
    it now writes the keyframe of every I-frame (a GOP of 15 by default) and prints the command that uses them, which
    streams with both keyframes installed."""
    out = tmp_path / "example"
    assert main(["synth", str(out), "--layout", "colmap", "--frames", "20", "--device", "cpu", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert EXPORT_GOP == 15
    assert sorted(p.name for p in (out / "gop_keyframes").iterdir()) == ["000000.ply", "000015.ply"]
    cmd = json.loads((out / "export.json").read_text())["command"]
    assert cmd in printed and f"--keyframes {out / 'gop_keyframes'}" in cmd and "--gop 15" in cmd
    argv = shlex.split(cmd)[1:]
    run = tmp_path / "run"
    assert main(argv + ["--device", "cpu", "--baselines", "static", "--no-video", "--out", str(run)]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["keyframes_used"] == [0, 15] and m["frames"] == 20 and m["methods"]["codec"]["summary"]["gops"] == 2
    assert "re-encoded" not in capsys.readouterr().err  # the export's streams already have their I-frames every 15


# ---------------------------------------------------------------------------------------------- 8. the demo's video
def test_side_by_side_video_is_watchable_and_named_last(three_gops, tmp_path, capsys):
    """The demo's video was 320x122 (two 160x96 renders and a caption) (point 8): the panels are upscaled 4x by
    pixel replication (no smoothing: every 4x4 block is one colour, up to the codec), captioned, and the last line
    of the run names the file."""
    out = tmp_path / "out"
    assert (
        main(["run", str(three_gops), "--device", "cpu", "--baselines", "static", "--frames", "3", "--out", str(out)])
        == 0
    )
    last = capsys.readouterr().out.strip().splitlines()[-1]
    path = out / "videos" / "0.mp4"
    assert last.startswith(f"video: {path} (1280x") and "upscaled 4x without smoothing" in last
    with av.open(str(path)) as c:
        f = next(c.decode(video=0)).to_ndarray(format="rgb24").astype(int)
    assert f.shape[1] == 1280 and f.shape[0] >= 384 + 12
    body = f[-384:, :640]
    blocks = body.reshape(96, 4, 160, 4, 3)
    spread = (blocks.max((1, 3)) - blocks.min((1, 3))).mean()
    assert spread < 6, spread  # nearest-neighbour blocks (a smooth upscale would spread across every block edge)
    assert (f[: f.shape[0] - 384].max(-1) > 128).sum() > 100  # the caption strip has text


# ---------------------------------------------------------------------------------------------- 10. notebook
# dependencies
def test_the_notebooks_extra_brings_what_they_import():
    """``pip install -e .[notebooks]`` (point 10): an extra that holds a Jupyter front end, its kernel and what
    regenerates the notebooks; every module the notebooks' cells and their generator import is in the standard
    library, the package, its dependencies or that extra; both READMEs give the command where they mention them."""
    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    extra = project["optional-dependencies"]["notebooks"]

    def dists(reqs):
        return {re.split(r"[<>=!~\[ ;]", r, maxsplit=1)[0].lower() for r in reqs}

    have = dists(project["dependencies"]) | dists(extra)
    assert {"jupyterlab", "ipykernel", "nbformat", "nbclient"} <= dists(extra)
    dist_of = {
        "numpy": "numpy",
        "matplotlib": "matplotlib",
        "warp": "warp-lang",
        "cv2": "opencv-contrib-python-headless",
        "av": "av",
        "tqdm": "tqdm",
        "nbformat": "nbformat",
        "nbclient": "nbclient",
        "IPython": "ipykernel",
        "ipykernel": "ipykernel",
        "skimage": "scikit-image",
        "viser": "viser",
        "PIL": "pillow",
    }
    gen_path = root / "notebooks" / "make_notebooks.py"
    spec = importlib.util.spec_from_file_location("make_notebooks_deps", gen_path)
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    sources = [gen_path.read_text()]
    for name in gen.NOTEBOOKS:
        sources += [
            "\n".join(ln for ln in c.source.splitlines() if not ln.lstrip().startswith(("%", "!")))
            for c in gen.build(name).cells
            if c.cell_type == "code"
        ]
    mods = set()
    for src in sources:
        for n in ast.walk(ast.parse(src)):
            if isinstance(n, ast.Import):
                mods |= {a.name.split(".")[0] for a in n.names}
            elif isinstance(n, ast.ImportFrom) and n.module and not n.level:
                mods.add(n.module.split(".")[0])
    third = sorted(m for m in mods - set(sys.stdlib_module_names) if m != "codgs_warp")
    assert third, mods
    for m in third:
        assert dist_of.get(m, m).lower() in have, (
            f"the notebooks import {m}, which neither the dependencies nor the notebooks extra bring"
        )
    for readme in (root / "README.md", root / "notebooks" / "README.md"):
        assert 'pip install -e ".[notebooks]"' in readme.read_text(), readme


# ---------------------------------------------------------------------------------------------- 7. the viewer
def test_viewer_renders_full_resolution_once_the_camera_rests_while_playing():
    """On the CPU the view stayed at the low-resolution preview for as long as the stream played (point 7): the
    preview is now for a moving camera only; a camera at rest gets the full-resolution frame, playing or not."""
    pytest.importorskip("viser")
    from codgs_warp.viewer import app as viewer_app  # optional: the viewer needs viser (skipped above without it)
    from codgs_warp.viewer.camera import fit_size  # optional: viser, as above

    shown = []
    player = SimpleNamespace(current=object(), playing=True, background=(0.0, 0.0, 0.0))
    server = SimpleNamespace(
        player=player,
        max_size=512,
        moving_ms=80.0,
        show_mode="stream",
        depth_composite=False,
        reference_index=0,
        version=0,
    )
    camera = SimpleNamespace(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, -3.0), fov=0.9, image_width=800, image_height=600
    )
    scene = SimpleNamespace(set_background_image=lambda img, **kw: shown.append(img.shape[:2]))
    client = SimpleNamespace(camera=camera, scene=scene, flush=lambda: None, client_id=0)

    class Renderer:
        last_ms = 200.0  # a slow device: the preview would be small

        def render(self, frame, cam, depth=False, static=False):
            return np.zeros((cam.height, cam.width, 3), np.uint8), None

    view = object.__new__(viewer_app.ClientView)
    view.app, view.client, view.renderer = server, client, Renderer()
    view.ms_per_px, view.last_key, view.renders = 200.0 / (512 * 384), None, 0
    full_w, full_h = fit_size(800, 600, 512)
    view.moved_at = time.monotonic()  # the camera moves: the preview
    view.render_once()
    assert shown[-1][0] < full_h
    view.moved_at = time.monotonic() - 10 * viewer_app.REST_S  # at rest, the stream playing: full resolution
    view.render_once()
    assert shown[-1] == (full_h, full_w)


# ---------------------------------------------------------------------------------------------- 9. notebook 02's voxel
# field
def _notebook_generator():
    path = Path(__file__).resolve().parents[1] / "notebooks" / "make_notebooks.py"
    spec = importlib.util.spec_from_file_location("make_notebooks_02", path)
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    return gen


def test_notebook_02_voxel_field_by_motion_beside_the_truth_with_reading_guides():
    """Notebook 02's voxel field was coloured by fit residual with arrows too small to see (point 9): it is coloured
    by motion, with arrows scaled to be visible, the true field beside the recovered one, and every figure has a
    one-line reading guide under it."""
    cells = _notebook_generator().build("02_voxel_motion_field").cells
    voxel = [c.source for c in cells if c.cell_type == "code" and "plot_voxel_field" in c.source]
    assert voxel and all('color_by="motion"' in s and "visible_arrow_scale" in s for s in voxel)
    assert any("true_voxel_field" in s for s in voxel)
    for i, c in enumerate(cells):
        draws = c.cell_type == "code" and ("viz.plot_" in c.source or c.source.rstrip().endswith("\nfig"))
        if draws:
            nxt = cells[i + 1] if i + 1 < len(cells) else None
            assert nxt is not None and nxt.cell_type == "markdown" and nxt.source.startswith("*Reading it:*"), c.source[
                :80
            ]
            assert len(nxt.source.splitlines()) == 1


def test_true_voxel_field_and_visible_arrows():
    """``viz.true_voxel_field``: the mean true displacement of the Gaussians in each voxel's cell;
    ``visible_arrow_scale``:
    one outlier does not shrink the other arrows (the 90 % quantile is drawn 6 % of the view wide)."""
    from codgs_warp import viz  # deferred: viz brings matplotlib, which only this test of the module draws with

    c = np.array([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05], [0.25, 0.05, 0.05]])
    field = SimpleNamespace(
        centers=c, scale=0.1, R=np.broadcast_to(np.eye(3), (3, 3, 3)), t=np.zeros((3, 3)), valid=np.ones(3, bool)
    )
    a = np.array([[0.05, 0.05, 0.05], [0.06, 0.04, 0.05], [0.15, 0.05, 0.05], [0.9, 0.9, 0.9]])
    b = a + np.array([[0.01, 0, 0], [0.03, 0, 0], [0, 0.02, 0], [1, 1, 1]])
    truth = viz.true_voxel_field(field, a, b)
    np.testing.assert_allclose(truth.t, [[0.02, 0, 0], [0, 0.02, 0], [0, 0, 0]], atol=1e-12)
    assert truth.count.tolist() == [2, 1, 0] and truth.moving.tolist() == [True, True, False]
    rng = np.random.default_rng(0)
    n = 50
    cs = rng.uniform(0, 5, (n, 3))
    t = np.tile([0.02, 0.0, 0.0], (n, 1))
    t[0] = [2.0, 0.0, 0.0]  # one outlier, 100x the others
    f = SimpleNamespace(
        centers=cs,
        scale=0.1,
        R=np.broadcast_to(np.eye(3), (n, 3, 3)),
        t=t,
        valid=np.ones(n, bool),
        moving=np.ones(n, bool),
    )
    k = viz.visible_arrow_scale(f, bounds=[[0, 0, 0], [5, 5, 5]])
    assert k * 0.02 == pytest.approx(0.06 * 5)  # a typical arrow is 6 % of the view, not 1 % of an edge
    fig = viz.plot_voxel_field(
        [f, f],
        color_by="motion",
        view="top",
        arrow_scale=k,
        value_range=(0, 30),
        panel_titles=["true motion", "recovered"],
    )
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles[0].startswith("true motion (") and titles[1].startswith("recovered (")


@pytest.fixture(scope="module")
def n3dv_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("own") / "n3dv"
    assert main(["synth", str(out), "--layout", "n3dv", "--frames", str(FRAMES), "--device", "cpu", "--quiet"]) == 0
    return out


def test_cut_videos_in_the_n3dv_layout(n3dv_capture, tmp_path, capsys):
    """Point 1 in the N3DV layout too: a train camera's video cut after frame 4 drops out there, the held-out
    camera's cut after frame 6 ends its metrics there; the run streams every frame and exits 0."""
    cap = tmp_path / "n3dv"
    shutil.copytree(n3dv_capture, cap)
    _cut_before_packet(cap / "cam03.mp4", 5)
    _cut_before_packet(cap / "cam00.mp4", 7)
    out = tmp_path / "out"
    assert (
        main(
            [
                "run",
                str(cap),
                "--keyframes",
                str(cap / "model"),
                "--test-cameras",
                "cam00",
                "--downsample",
                "1",
                "--device",
                "cpu",
                "--out",
                str(out),
                "--no-video",
                "--baselines",
                "static",
            ]
        )
        == 0
    )
    io = capsys.readouterr()
    assert "cam03.mp4: frame 5 does not decode" in io.err
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == FRAMES and m["dropped_cameras"] == {"cam03": 5} and m["ended_test_cameras"] == {"cam00": 7}
    psnr = m["methods"]["codec"]["psnr"]
    assert all(v is not None for v in psnr[:7]) and all(v is None for v in psnr[7:])


def test_one_camera_alone_failing_is_named_not_a_wrong_keyframe(capture):
    """A damaged frame 0 of one camera (or a foreign video) is that camera's problem: the check passes, names it and
    says why; swapping two cameras' videos still fails the check (a systematic error)."""
    ds = open_dataset(capture, test_cameras=["cam00"], progress=False)
    g = open_keyframes(capture / "model").load(0, "cpu")
    imgs = first_frames(ds.train_videos)
    damaged = imgs.copy()
    damaged[2, 20:70] = 255 - damaged[2, 20:70]  # half of cam03's frame 0 garbled
    rep = check_alignment(g, ds.train, damaged)
    assert rep.ok and list(rep.failed) == ["cam03"] and "cam03 alone does not match" in rep.causes[0]
    swapped = imgs.copy()
    swapped[[0, 3]] = swapped[[3, 0]]
    rep = check_alignment(g, ds.train, swapped)
    assert not rep.ok and rep.causes[0].startswith("wrong camera order")
