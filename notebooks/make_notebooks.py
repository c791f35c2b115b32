"""Write the example notebooks from the cell sources below and execute them, saving their outputs.

    python notebooks/make_notebooks.py                 # all notebooks, executed in place (outputs saved)
    python notebooks/make_notebooks.py 02 04           # only those whose name starts with 02 or 04
    python notebooks/make_notebooks.py --no-execute    # write the cells only

The notebooks are generated, never hand-edited: change a cell here and regenerate. They import everything from
the package (no kernels are defined in them) and run on the Warp device named by ``CODGS_WARP_DEVICE`` (CUDA when
present otherwise); the tests execute them on the CPU. The tiny synthetic scene they use is written once into the
cache folder (``CODGS_WARP_CACHE``, else ``~/.cache/codgs_warp``), the same one ``codgs-warp run --demo`` streams.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import nbformat
from nbclient import NotebookClient

HERE = os.path.dirname(os.path.abspath(__file__))

# Shared first code cell: device, inline PNG figures at a modest resolution (small committed notebooks).
SETUP = """\
import os
import numpy as np
import warp as wp
import codgs_warp as cw
from codgs_warp import viz

viz.enable_notebook_png(dpi=80)  # figures show as compact PNGs (small notebooks)
DEVICE = os.environ.get("CODGS_WARP_DEVICE") or None  # None: CUDA when present, else the CPU
wp.config.log_level = wp.LOG_WARNING  # no start-up banner, no per-module load lines
wp.init()
print(f"codgs_warp {cw.__version__} on {wp.get_device(DEVICE) if DEVICE else wp.get_preferred_device()}")"""

# The cached tiny dataset: synthesized once (about half a minute on 2 CPU cores), then reused.
DATASET = """\
from codgs_warp.io import open_dataset
from codgs_warp.synth.cache import demo_dataset

path = demo_dataset(device=DEVICE)  # the tiny synthetic scene of `codgs-warp run --demo`, cached
ds = open_dataset(path)
print(f"{ds.layout} dataset: {ds.train.count} train + {ds.test.count} test cameras at "
      f"{ds.train.width}x{ds.train.height}, {ds.num_frames} frames, keyframes at {ds.keyframe_indices}")"""


def md(text: str):
    return nbformat.v4.new_markdown_cell(text.strip("\n"))


def code(text: str):
    return nbformat.v4.new_code_cell(text.strip("\n"))


# ================================================================================================ 01 quickstart
NB01 = [
    md("""
# 01 — Quickstart: stream a tiny dynamic scene from its H.264 motion vectors

CoDGS keeps a 3D Gaussian Splatting scene in step with a multi-view video **without any training**: at every
P-frame it reads the motion vectors the H.264 decoder already produces, lifts them to 3D with the depth rendered
from the current Gaussians, fits a rigid motion per voxel (Kabsch, or the ray-projected fit that removes the bias of
the constant-depth lift) at several voxel scales and moves every
Gaussian with the best-fitting voxel of the scales that are valid for it. At an I-frame the Gaussians are replaced
by that frame's keyframe.

This notebook synthesizes the tiny scene (textured moving objects seen by a ring of cameras, with ground truth),
streams it with the `light` preset next to the static-keyframe and oracle baselines, and plots what came out.
"""),
    code(SETUP),
    md(
        "## The dataset\nA cached synthetic scene: one low-delay H.264 stream per train camera, keyframe PLYs, ground-truth trajectories and renders of the held-out test cameras."
    ),
    code(DATASET),
    code("""
keyframe = ds.load_keyframe(0, device=DEVICE)
print(f"keyframe 0: {keyframe.count} Gaussians")
viz.plot_rig(ds.train, test=ds.test, points=keyframe.means_numpy(), max_points=2000,
             title=f"{ds.train.count} train and {ds.test.count} held-out cameras around {keyframe.count} Gaussians")
"""),
    md(
        "## Stream it\n`StreamController` decodes the train streams, updates the Gaussians at each P-frame and renders the test cameras; the baselines run on the same frames: `static` freezes the keyframe for the whole GOP, `oracle` moves the Gaussians to their true positions (the upper bound of any motion update), `flow` replaces the codec MVs by dense optical flow (OpenCV DIS) on the decoded frames, lifted through the same voxel pipeline."
    ),
    code("""
from codgs_warp.stream import StreamController

ctl = StreamController(ds, cw.UpdateConfig.preset("light"), device=DEVICE, baselines=("static", "oracle", "flow"), keep_renders=True)
result = ctl.run()
metrics = result.to_dict()  # the metrics.json of `codgs-warp run`
for name in result.methods:
    s = metrics["methods"][name]["summary"]
    print(f"{name:>7}: PSNR last {s['psnr_last']:.2f} dB, mean over P-frames {s['psnr_mean_p']:.2f} dB, "
          f"SSIM last {s['ssim_last']:.4f}, motion error last {s['motion_error_mm_last']:.2f} mm")
s = metrics["methods"]["codec"]["summary"]
share = s["oracle_gain_share_last"]
print(f"codec vs static at the last frame: {s['delta_psnr_last_vs_static']:+.2f} dB, "
      + (f"{100 * share:.1f} % of the oracle's gain" if share is not None else "no oracle gain to share"))
"""),
    md(
        "## PSNR and SSIM over the GOP\nThe figure `codgs-warp run` writes as `gop_psnr_ssim.png` (the layout of the paper's figure 3): held-out views, every method, and the gain over the static keyframe. Dotted lines mark I-frames, where every method is reset to the keyframe."
    ),
    code('viz.plot_gop(metrics, title="tiny scene, light preset: held-out camera")'),
    md(
        "## Motion error\nOn a synthetic scene the true positions are known: the mean distance of the Gaussians from them, over all Gaussians, over those some train camera sees (which correspondences can reach) and over the rest (far faces, which move only with a voxel coarse enough to span their object)."
    ),
    code("viz.plot_motion_error(metrics)"),
    md(
        "## Where the time goes\nPer-stage milliseconds of the codec path in this run (on this device; the CPU device is for correctness, not speed)."
    ),
    code("viz.plot_stage_times(metrics)"),
    md(
        "## The last frame\nA test camera's view at the end of the stream: reference (ground-truth render), the codec-MV update, the optical-flow baseline and the static keyframe."
    ),
    code("""
from codgs_warp.metrics import psnr

last = result.frames[-1]
cam = 0
ref = last.reference[cam]
shown = ("codec", "flow", "static")
imgs = [ref] + [last.methods[m].render[cam] for m in shown]
titles = [f"reference, frame {last.index} (camera {ds.test.names[cam]})"] + [
    f"{m}: {psnr(last.methods[m].render[cam], ref):.2f} dB" for m in shown]
viz.plot_images(imgs, titles, ncols=2)
"""),
]

# ================================================================================================ 02 voxel field
NB02 = [
    md("""
# 02 — A P-frame dissected: motion vectors → origins → 3D correspondences → voxel motion field → selection → moved Gaussians

We take the keyframe G(0) of the tiny scene, stream frames 1 to 6 through the `medium` preset's update, and follow the
update of frame 6 through its stages. By frame 6 the moving parts have moved several centimetres, so the voxel field
moves visibly. Every figure shows an intermediate result the `MotionUpdater` kept from that step; nothing is
recomputed for the plots.
"""),
    code(SETUP),
    code(DATASET),
    md(
        "## The motion vectors of frame 6\nThe decoder exports, per camera, one vector per inter block: the block's centre `dst` in frame t and its source `src` in frame t−1 (quarter-pel). Arrows go from where the content was to where it is."
    ),
    code("""
from codgs_warp.codec import MultiViewReader

FRAME = 6
with MultiViewReader(ds.train_videos) as reader:
    frames = [f for f, _ in zip(reader, range(FRAME + 1))]
motions = frames[FRAME].motions
print(f"frame {FRAME} ({frames[FRAME].kind}): {sum(len(m.dst) for m in motions)} blocks over {len(motions)} cameras")
busiest = int(np.argmax([np.count_nonzero(np.linalg.norm(m.dst - m.src, axis=1) > 0.25) for m in motions]))
viz.plot_motion_vectors(motions[busiest], min_magnitude=0.25, arrow_scale=6,
                        title=f"camera {ds.train.names[busiest]}: blocks moving more than 0.25 px (arrows x6)")
"""),
    md(
        "*Reading it:* each arrow is one H.264 block of this camera, from where its content was in frame 5 to where it is in frame 6, drawn six times longer; clusters of parallel arrows are a moving object, scattered short ones codec noise."
    ),
    md(
        "## The update, frame by frame\nThe `medium` preset lifts the vectors at the keyframe (`anchor=\"keyframe\"`, beyond the paper): every pixel is traced back to the keyframe image through the GOP's vectors (its *origin*), lifted at the keyframe's own depth, carried to where the model has it by the Gaussian that owns that keyframe pixel, and fitted against its view ray at frame t; a voxel rigid fit per scale, per-Gaussian votes and selection, and a per-Gaussian correction follow (`codgs_warp.config.PRESETS`)."
    ),
    code("""
config = cw.UpdateConfig.preset("medium")
g0 = ds.load_keyframe(0, device=DEVICE)


def stream_to(config, last=FRAME):
    \"\"\"The update of frames 1..last from the keyframe: (updater, Gaussians, stats of the last step).\"\"\"
    g = g0.copy()
    up = cw.MotionUpdater(config, ds.train, device=DEVICE)
    up.set_keyframe(g)
    for f in frames[1:last + 1]:
        stats = up.step(g, f.motions)
    return up, g, stats


updater, g, stats = stream_to(config)
print(f"anchor={config.lift.anchor!r}, fit={config.rigid.fit!r}, rule={config.select.rule!r}, scales={config.voxels.scales}")
print(f"{stats.samples} MV samples -> {stats.correspondences} correspondences")
for k, s in enumerate(stats.scales_m):
    print(f"scale {k} ({s:.3f} m, floor {stats.floor[k]:.1f}): {stats.occupied_voxels[k]} occupied voxels, "
          f"{stats.valid_voxels[k]} valid, {stats.moving_voxels[k]} moving, {stats.moved_gaussians[k]} Gaussians moved")

# the plots below zoom onto the part of the scene that truly moves between frames 0 and 6 (ground truth)
gt_means, _ = ds.ground_truth(FRAME)
truly_moving = np.linalg.norm(gt_means - g0.means_numpy(), axis=1) > 1e-3
zoom = viz.bounds_of(g0.means_numpy()[truly_moving], margin=0.15)
print(f"{truly_moving.sum()} of {g0.count} Gaussians truly move by frame {FRAME}; zoom box {np.round(zoom, 2).tolist()} m")
"""),
    md(
        "## Origins: how far each pixel's content has travelled since the keyframe\nThe origin map of one camera after frame 6, as the distance of every pixel's origin from the pixel itself (grey: unknown, an intra block or a source outside the image)."
    ),
    code("""
origins = updater.origin_maps()[busiest]
jj, ii = np.meshgrid(np.arange(origins.shape[1]) + 0.5, np.arange(origins.shape[0]) + 0.5)
travel = np.linalg.norm(origins - np.stack([jj, ii], -1), axis=-1)
from matplotlib.figure import Figure

fig = Figure(figsize=(6, 3.6))
ax = fig.add_subplot()
im = ax.imshow(np.ma.masked_invalid(travel), cmap="magma")
ax.set_title(f"camera {ds.train.names[busiest]}: distance to the keyframe origin, px (frame {FRAME})")
fig.colorbar(im, ax=ax)
fig
"""),
    md(
        "*Reading it:* bright pixels have content that travelled far since the keyframe (the moving parts), dark ones stayed put, grey ones lost their chain (an intra block, or content from outside the image) and give no sample."
    ),
    md(
        "## Lifted correspondences\nEach sample's keyframe surface point where the model has it now (p_s) and the nearest point of its view ray at frame 6 (p_d), coloured by camera: the motion of the frame plus whatever lag the model has."
    ),
    code("""
p_s, p_d, cam = updater.correspondences()
moving = np.linalg.norm(p_d - p_s, axis=1) > 1e-3
print(f"{len(p_s)} correspondences, {moving.sum()} moving more than 1 mm")
viz.plot_correspondences(p_s[moving], p_d[moving], cam[moving], rig=ds.train, view="top", arrow_scale=10, bounds=zoom,
                         title="moving correspondences (> 1 mm) in the zoom box, top view, drawn x10")
"""),
    md(
        "*Reading it:* seen from above, each segment runs from a keyframe surface point to its view ray at frame 6, in its camera's colour; where segments of several colours agree in direction the voxels below will fit a confident motion."
    ),
    md(
        "## The voxel motion field of each scale\nVoxel centres with the displacement their rigid fit gives them since the keyframe (the anchored update fits keyframe → frame 6), coloured by the length of that displacement; grey voxels failed the observation floor or the multi-view consensus (Eq. 9) and are not used, squares are valid voxels held static (their fit is within its noise, or the static vote kept them). All panels share one arrow factor and one colour scale; the arrow factor makes 90 % of the moving voxels' arrows at most 6 % of the view wide (`viz.visible_arrow_scale`), so that centimetre motions show in a view metres wide."
    ),
    code("""
fields = [updater.voxel_field(i) for i in range(len(config.voxels.scales))]
for f in fields:
    print(f"s = {f.scale:.3f} m: {len(f.valid)} occupied voxels, {int(np.sum(f.valid))} valid, {int(np.sum(f.moving))} moving")
k_arrow = viz.visible_arrow_scale(fields, bounds=zoom)
top = max(float(np.percentile(viz.voxel_values(f, "motion")[np.asarray(f.moving, bool)], 98)) for f in fields if np.any(f.moving))
viz.plot_voxel_field(fields, color_by="motion", view="top", arrow_scale=k_arrow, bounds=zoom, value_range=(0.0, top))
"""),
    md(
        "*Reading it:* bright, long arrows are the voxels the update moves most (the moving parts); dark circles and squares are voxels that stay put; a coarse scale moves whole objects, the fine ones their parts."
    ),
    md(
        "## True motion beside the recovered one\nOn a synthetic scene the true positions are known: for every voxel of the finest scale, the mean true displacement of the keyframe Gaussians in its cell from frame 0 to frame 6 (left; grey: cells whose Gaussians do not move), beside what the update's fit gives that voxel (right), with the same colours and the same arrow factor (the median arrow of both panels 6 % of the view wide). The colour scale ends at the 90th percentile of the true motion: the ball thrown into the scene moves far more than the rest, and saturates."
    ),
    code("""
fine = fields[-1]
truth = viz.true_voxel_field(fine, g0.means_numpy(), gt_means)
truth.valid = truth.moving  # draw the cells that truly move; the still ones as grey dots
k_arrow = viz.visible_arrow_scale([truth, fine], share=0.5, bounds=zoom)  # the median arrow of both panels 6 % of the view
top = float(np.percentile(viz.voxel_values(truth, "motion")[truth.moving], 90))
viz.plot_voxel_field([truth, fine], color_by="motion", view="top", arrow_scale=k_arrow, bounds=zoom, value_range=(0.0, top),
                     panel_titles=["true motion (ground truth)", "recovered (the voxel fit)"])
"""),
    md(
        "*Reading it:* where the right panel's arrows match the left's in length and direction the codec vectors carried the motion; a voxel short of its true arrow lags behind (the part of the motion the update misses), one with an arrow where the left has none drifts."
    ),
    md(
        "## Which scale each Gaussian chose: FF, FR, IR and own\nThe same frames updated once per selection rule (Eq. 11): finest-first, lowest fit residual, highest inlier ratio, and (beyond the paper) the scale whose motion best explains the Gaussian's own observations. Grey Gaussians had no valid voxel (or were held still) at frame 6."
    ),
    code("""
scales = [f.scale for f in fields]
selections = {rule: stream_to(config.with_(rule=rule))[0].selected_scale() for rule in ("ff", "fr", "ir", "own")}
viz.plot_scale_selection(g0.means_numpy(), selections, scales, bounds=zoom)
"""),
    md(
        "*Reading it:* each dot is a Gaussian seen from above, coloured by the scale it took its motion from (grey: none); the bars count them, so a rule that picks coarse scales moves whole objects and one that picks fine scales follows their parts."
    ),
    md(
        "## The moved Gaussians\nLeft: how the update moved the Gaussians since the keyframe (coloured arrows) and how they truly moved (black). Right: for the Gaussians that truly moved, their distance to the true positions at frame 6 without (the static keyframe) and with the update."
    ),
    code("""
viz.plot_gaussian_motion(g0.means_numpy(), g.means_numpy(), truth=gt_means, arrow_scale=5, bounds=zoom)
"""),
    md(
        "*Reading it:* on the left a coloured arrow that covers its black one is a Gaussian moved to the right place; on the right the distance to the truth with the update should sit left of (below) the static keyframe's."
    ),
    md(
        "## Variants of the update over these frames\nAfter frames 1–6: how much of the true motion of the moving Gaussians each variant recovers (the projection of the update onto the true displacement, summed over them, over the true displacement's squared length), their mean error, and how far it drags the Gaussians that do not move (static drift). From the paper's update (`paper-medium`: the lift at the depth of G(t−1), Kabsch, no significance test) to ours."
    ),
    code("""
b0 = g0.means_numpy()
true_d = gt_means - b0
static_gt = ~truly_moving
variants = {
    "paper-medium (the paper)": cw.UpdateConfig.preset("paper-medium"),
    "lift at G(t-1), ray fit": cw.UpdateConfig.preset("paper-medium", fit="ray", significance=1e-3, tau_obs="auto", scales=config.voxels.scales),
    "anchored, voxels only": config.with_(gaussian_prior=None, static_vote_by="voxel", rule="fr"),
    "medium (ours)": config,
}
print(f"{'variant':>28} | {'recovered':>9} | {'error of moving (mm)':>20} | {'static drift (mm)':>17}")
for name, cfg in variants.items():
    gv = stream_to(cfg)[1]
    d = gv.means_numpy() - b0
    share = np.sum(d[truly_moving] * true_d[truly_moving]) / np.sum(true_d[truly_moving] ** 2)
    err = np.linalg.norm(gv.means_numpy()[truly_moving] - gt_means[truly_moving], axis=1).mean() * 1e3
    drift = np.linalg.norm(gv.means_numpy()[static_gt] - gt_means[static_gt], axis=1).mean() * 1e3
    print(f"{name:>28} | {100 * share:8.1f}% | {err:20.2f} | {drift:17.3f}")
"""),
    md(
        "## Rendered view before and after\nA held-out test camera at frame 6: the reference, G(0) unchanged, and G(6) after the updates."
    ),
    code("""
from codgs_warp.metrics import psnr
from codgs_warp.rendering import render

ref = ds.reference_images(FRAME)
before = render(g0, ds.test, mode="rgb", background=ds.background).rgb
after = render(g, ds.test, mode="rgb", background=ds.background).rgb
cam = 0
viz.plot_images([ref[cam], before[cam], after[cam]],
                [f"reference, frame {FRAME}", f"G(0), static: {psnr(before[cam], ref[cam]):.2f} dB",
                 f"G({FRAME}), updated: {psnr(after[cam], ref[cam]):.2f} dB"])
"""),
    md(
        "*Reading it:* compare the moving parts: in the middle they sit where they were at the keyframe, on the right they should have followed the reference on the left; the titles give each view's PSNR against it."
    ),
]

# ================================================================================================ 03 speed/accuracy
NB03 = [
    md("""
# 03 — Speed against accuracy

The update has knobs that trade milliseconds for quality: the number of voxel scales (the presets `light`,
`medium`, `heavy` have 1, 2 and 3), MV samples per block, the depth resolution, the consensus K, the selection rule
and the observation floor. `python -m codgs_warp.bench --sweep` measures them. Here we run the bench on the tiny scene (its quick mode, with all
three presets) on this device and, where a GPU measurement is committed under `benchmarks/results/`, plot that too:
timings on the CPU device show the shape of the trade, not the real-time speed.
"""),
    code(SETUP),
    code("""
import glob, json
from codgs_warp.benchmark import QUICK_FRAMES, SWEEP_KNOBS, run_bench, format_table

# the bench on the tiny scene at its quick-mode length: all three presets, and every update knob of the sweep
# varied one at a time around the medium preset (the encoder variants, which re-encode the videos, are left out)
bench = run_bench("tiny", presets=("light", "medium", "heavy"), sweep=list(SWEEP_KNOBS), frames=QUICK_FRAMES,
                  device=DEVICE, flow=False, timing_pass=False, progress=False)
print(f"{bench['frames']} frames of the tiny scene ({bench['train_cameras']} train / {bench['test_cameras']} test cameras, "
      f"{bench['gaussians']} Gaussians) on {bench['card']}")
print(format_table(bench["rows"]))
"""),
    md(
        "## The Pareto plot of the tiny-scene sweep\nEnd-to-end milliseconds per P-frame against PSNR on the held-out cameras (means over the P-frames), one colour per group of rows (the presets, each swept knob); the black line joins the rows no other row beats on both; the static keyframe is the dashed reference level. On the CPU device the milliseconds are those of a machine shared with other work: read the order of magnitude, not the last digit."
    ),
    code("viz.plot_pareto(bench)"),
    md(
        "## Committed GPU measurements\nThe results of `python -m codgs_warp.bench` committed under `benchmarks/results/` (the GPU machine's runs at PanopticSports- and N3DV-like scale), where a source checkout has them."
    ),
    code("""
repo = os.path.dirname(os.path.dirname(os.path.abspath(cw.__file__)))  # a source checkout (editable install)
found = 0
for p in sorted(glob.glob(os.path.join(repo, "benchmarks", "results", "*.json"))):
    with open(p) as f:
        b = json.load(f)
    rows = b.get("rows") if isinstance(b, dict) else None
    if not (isinstance(rows, list) and any(isinstance(r, dict) and "psnr" in r and "end_to_end_ms" in r for r in rows)):
        continue  # another benchmark's result (rasterizer, decoder)
    found += 1
    print(f"{os.path.relpath(p, repo)}: {b.get('scene')} on {b.get('card', b.get('device'))}, {len(rows)} rows")
    print(format_table(rows))
    display(viz.plot_pareto(b, title=f"{b.get('scene', '')} on {b.get('card', b.get('device', '?'))}"))
if not found:
    print("no result of python -m codgs_warp.bench is committed under benchmarks/results/ yet")
"""),
]

# ================================================================================================ 04 stability
NB04 = [
    md("""
# 04 — Numerical stability of the per-voxel Kabsch fit

Every voxel's rigid motion comes from the SVD of a 3×3 cross-covariance (paper, Eq. 6–7). That is benign for a
well-spread cloud of points, but voxels in a real scene are often **planar** (a patch of surface), nearly
**collinear** (an edge), **far from the origin** (scene coordinates in the thousands of metres cancel in the
centred moments) or hardly moving (**tiny motion**: static content at codec-noise level). Here we feed such point
sets with a known rigid motion through `codgs_warp.kabsch` — the same Warp kernels the updater uses — in float32 and
float64, and compare the recovered motion with the truth.
"""),
    code(SETUP),
    md("""
## The test cases
Each trial draws 64 points in a 10 cm voxel, moves them by a random rotation of up to 0.2 rad and a translation of
about 1 cm, and fits (R, t) from the exact correspondences; nothing is noisy, so every error below is numerical.
Errors: the rotation angle between the fitted and the true rotation, `2 asin(‖R − R_true‖_F / 2√2)` (exact to
rounding, unlike `acos` of the trace), and the RMS residual `‖R p_s + t − p_d‖` over the points. For collinear points
the rotation about the line is not determined by the data: only the residual is meaningful there.
"""),
    code("""
def random_rotation(rng, max_angle):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = rng.uniform(0.0, max_angle)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


def make_case(case, rng, n=64, half=0.05):
    \"\"\"(src [n,3], dst [n,3], R_true [3,3], t_true [3]) float64, metres.\"\"\"
    centre = rng.uniform(-1.0, 1.0, 3)
    a = rng.uniform(-half, half, (n, 3))
    if case == "planar":          # a surface patch: 10 cm x 10 cm, 1 um thick
        a[:, 2] *= 1e-5
        a = a @ random_rotation(rng, np.pi).T
    elif case == "collinear":     # an edge: 10 cm long, 1 um across
        a[:, 1:] *= 1e-5
        a = a @ random_rotation(rng, np.pi).T
    elif case == "far (1e4 m)":   # a voxel 10 km from the world origin
        centre = centre + np.array([1e4, -6e3, 3e3])
    R = random_rotation(rng, 1e-6 if case == "tiny motion" else 0.2)
    t = rng.normal(size=3) * (1e-6 if case == "tiny motion" else 0.01)
    src = centre + a
    dst = src @ R.T + t
    return src, dst, R, t


def rotation_angle(R, R_true):
    return 2.0 * np.arcsin(min(1.0, np.linalg.norm(R - R_true) / (2.0 * np.sqrt(2.0))))


CASES = ["well spread", "planar", "collinear", "far (1e4 m)", "tiny motion"]
TRIALS = 100
"""),
    md("""
## Fit every case in float32 and float64
`cw.kabsch` runs the voxel kernels of the update on one voxel; `svd` selects the float64 `wp.svd3` or the float32
`wp.svd3` followed by two float64 Newton polar steps (the `UpdateConfig.svd` switch of the updater). A bare float32
`wp.svd3` has tail errors (DESIGN.md measured up to 2° on near-planar voxels); the refinement is what the float32
path is checked for here.
"""),
    code("""
import inspect
print("kabsch" + str(inspect.signature(cw.kabsch)))

rng = np.random.default_rng(0)
PATHS = ("float32", "float64")
rot_err = {c: {p: [] for p in PATHS} for c in CASES}
res_err = {c: {p: [] for p in PATHS} for c in CASES}
proper = {p: [] for p in PATHS}
for case in CASES:
    for _ in range(TRIALS):
        src, dst, R_true, t_true = make_case(case, rng)
        for p in PATHS:
            R, t = cw.kabsch(src, dst, svd=p, device=DEVICE)
            rot_err[case][p].append(rotation_angle(R, R_true))
            res_err[case][p].append(np.sqrt(np.mean(np.sum((src @ R.T + t - dst) ** 2, axis=1))))
            proper[p].append((np.linalg.det(R), np.abs(R.T @ R - np.eye(3)).max()))
for p in PATHS:
    d = np.array(proper[p])
    print(f"{p}: det(R) in [{d[:, 0].min():.9f}, {d[:, 0].max():.9f}], max |R^T R - I| = {d[:, 1].max():.2e}")
print(f"\\n{'case':>14} | {'rotation error, max (rad)':^29} | {'RMS residual, max (m)':^29}")
print(f"{'':>14} | {'float32':>13} {'float64':>13}  | {'float32':>13} {'float64':>13}")
for c in CASES:
    r, e = rot_err[c], res_err[c]
    print(f"{c:>14} | {max(r['float32']):13.2e} {max(r['float64']):13.2e}  | {max(e['float32']):13.2e} {max(e['float64']):13.2e}")
"""),
    code("""
well_posed = {c: rot_err[c] for c in CASES if c != "collinear"}
viz.plot_kabsch_precision(well_posed, quantity="rotation error (rad)",
                          title=f"rotation error over {TRIALS} trials per case (collinear: undetermined, left out)")
"""),
    code("""
viz.plot_kabsch_precision(res_err, quantity="RMS residual (m)",
                          title=f"RMS residual of the fitted motion over {TRIALS} trials per case")
"""),
    md("""
## Far from the origin
The same well-spread voxel moved ever further from the world origin. `cw.kabsch`, like the updater (which keeps its
moments relative to each voxel's centre), subtracts a float64 reference point near the data before the kernels: its
error grows only with the float64 rounding of the input coordinates themselves (about 1e-16 of the offset, over a
10 cm lever arm). For contrast, the textbook fit done naively in float32 world coordinates (NumPy, `np.linalg.svd`):
the points are rounded to float32's 6e-8 relative precision before anything is fitted, and at 1e5 m that rounding
(several mm) is as large as the motion.
"""),
    code("""
def naive_float32_kabsch(src, dst):
    \"\"\"Textbook Kabsch (Eq. 6-7) in float32 world coordinates, NumPy: the precision trap the kernels avoid.\"\"\"
    a, b = src.astype(np.float32), dst.astype(np.float32)
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)
    U, S, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))]).astype(np.float32)
    R = Vt.T @ D @ U.T
    return R.astype(np.float64), (cb - R @ ca).astype(np.float64)


offsets = [1e0, 1e2, 1e3, 1e4, 1e5]
far = {}
for off in offsets:
    errs = {p: [] for p in PATHS + ("naive float32 (world)",)}
    for _ in range(TRIALS):
        src, dst, R_true, t_true = make_case("well spread", rng)
        shift = np.array([off, -0.6 * off, 0.3 * off])
        for p in PATHS:
            R, t = cw.kabsch(src + shift, dst + shift, svd=p, device=DEVICE)
            errs[p].append(rotation_angle(R, R_true))
        R, t = naive_float32_kabsch(src + shift, dst + shift)
        errs["naive float32 (world)"].append(rotation_angle(R, R_true))
    far[f"{off:g} m"] = errs
viz.plot_kabsch_precision(far, quantity="rotation error (rad)", title="rotation error against the distance from the origin")
"""),
]

NOTEBOOKS = {
    "01_quickstart": NB01,
    "02_voxel_motion_field": NB02,
    "03_speed_vs_accuracy": NB03,
    "04_numerical_stability": NB04,
}


def build(name: str) -> nbformat.NotebookNode:
    """The notebook ``name`` with its cells (no outputs)."""
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.from_dict(dict(c)) for c in NOTEBOOKS[name]]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def execute(nb: nbformat.NotebookNode, *, cwd: str, timeout: int = 600) -> nbformat.NotebookNode:
    """Run every cell of ``nb`` in a fresh kernel started in ``cwd``; raises on the first failing cell."""
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": cwd}})
    client.execute()
    return nb


def _strip_volatile(nb: nbformat.NotebookNode) -> None:
    """Drop execution timestamps so that regenerating an unchanged notebook changes little."""
    for c in nb.cells:
        c.metadata.pop("execution", None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="notebook name prefixes (default: all)")
    ap.add_argument("--no-execute", action="store_true", help="write the cells without running them")
    ap.add_argument("--timeout", type=int, default=600, help="seconds per cell")
    args = ap.parse_args(argv)
    names = [n for n in NOTEBOOKS if not args.names or any(n.startswith(p) for p in args.names)]
    if not names:
        ap.error(f"no notebook matches {args.names}; have {list(NOTEBOOKS)}")
    for name in names:
        nb = build(name)
        t0 = time.perf_counter()
        if not args.no_execute:
            execute(nb, cwd=HERE, timeout=args.timeout)
            _strip_volatile(nb)
        path = os.path.join(HERE, f"{name}.ipynb")
        nbformat.write(nb, path)
        size = os.path.getsize(path) / 1024
        how = "written" if args.no_execute else f"executed in {time.perf_counter() - t0:.1f} s"
        print(f"{name}.ipynb {how}, {size:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
