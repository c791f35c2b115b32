"""``codgs-warp run``: stream a dataset through the CoDGS update, with baselines, metrics, videos and plots.

Writes into ``--out``:

* ``metrics.json`` — :meth:`codgs_warp.results.StreamResult.to_dict` (frames, device, versions, config, methods);
* ``frames.csv`` — one row per frame and method: PSNR, SSIM, motion errors, ms per stage;
* ``videos/<test camera>.mp4`` — the codec method's rendering beside the reference, per test camera, captioned
  with the method, the frame (index and I/P) and its PSNR;
* ``gop_psnr_ssim.png`` — PSNR / SSIM over the frames for every method and the gain over static (paper fig. 3);
* with ``--save-gaussians``: ``gaussians/%06d.ply``, the codec Gaussians of every frame (keyframe order).

Every file is written atomically (temporary name, then renamed); if the stream stops early, what was computed
up to then is still written (``metrics.json`` then says ``"complete": false``); an error before the first frame
leaves no output folder behind. Before the first frame the Warp kernels are loaded (not timed) and the alignment
check runs (:mod:`codgs_warp.alignment`); its result is printed under the summary and kept in ``metrics.json``.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import textwrap
import warnings

from .._warp import get_device, kernel_cache_dir
from ..baselines import BASELINE_REGISTRY, CEILING, FLOOR, check_baselines
from ..config import DEFAULT_PRESET, PRESETS, UpdateConfig
from ..io import LAYOUTS, detect_layout, open_dataset, user_cache_dir
from .options import (
    add_dataset_argument,
    add_decoder_arguments,
    add_layout_argument,
    check_exists,
    check_out_parent,
    short_list,
)

__all__ = [
    "register",
    "run_command",
    "summary_table",
    "run_notes",
    "video_captions",
    "DEFAULT_BASELINES",
    "SUMMARY_COLUMNS",
    "columns_help",
    "HELP_GROUPS",
    "camera_notes",
    "refit_notes",
    "free_out",
]

DEFAULT_BASELINES = "static,oracle,flow"
"""The ``--baselines`` default (the oracle is dropped where there is no ground truth)."""


SUMMARY_COLUMNS = {
    "method": "codec (the CoDGS update from the train cameras' motion vectors) or a baseline: static (the keyframe "
    "frozen for the GOP), oracle (true motion; synthetic only), flow (DIS optical flow through the same update)",
    "PSNR P": "mean over the P-frames of the held-out cameras' PSNR, dB",
    "SSIM P": "mean over the P-frames of the held-out cameras' SSIM",
    "PSNR end": "PSNR at the last frame of each GOP (where drift is largest), averaged over the GOPs",
    "dPSNR P": "gain over the static keyframe, mean over each GOP's P-frames, averaged over the GOPs (dB)",
    "dPSNR end": "gain over the static keyframe at the last frame of each GOP, averaged over the GOPs (dB)",
    "oracle end": "share of the oracle's end-of-GOP gain over static that the method achieves (synthetic only)",
    "err mm end": "motion error at the last frame of each GOP, averaged over the GOPs (synthetic only): mean distance "
    "of the Gaussians to their true positions, mm",
    "seen": "the same for the Gaussians some train camera sees at the keyframe",
    "unseen": "the same for the others",
    "e2e ms": "mean end-to-end time of a P-frame: decode + update + render one after the other",
    "fps": "1000 / e2e ms",
}
"""The console summary's columns and what each means (``run --help`` and docs/OUTPUTS.md list them)."""


def columns_help() -> str:
    """The definitions of :data:`SUMMARY_COLUMNS` as an indented block (the epilog of ``run --help``)."""
    w = max(len(k) for k in SUMMARY_COLUMNS)
    lines = ["The console summary, one row per method (a GOP runs from an I-frame to the frame before the next):"]
    for k, v in SUMMARY_COLUMNS.items():
        body = textwrap.wrap(v, 100 - w - 4)
        lines.append(f"  {k.ljust(w)}  {body[0]}")
        lines += [f"  {' ' * w}  {b}" for b in body[1:]]
    return "\n".join(lines)


def summary_table(metrics: dict) -> str:
    """A plain-text table, one row per method: PSNR / SSIM over the P-frames, PSNR at each GOP's end and the gains
    over static (mean and end of GOP, averaged over the GOPs), the oracle's share, motion error, ms
    (:data:`SUMMARY_COLUMNS`)."""
    head = list(SUMMARY_COLUMNS)
    rows = []

    def f(v, fmt):
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)

    for name, m in metrics["methods"].items():
        s = m.get("summary", {})
        rows.append(
            [
                name,
                f(s.get("psnr_mean_p"), ".2f"),
                f(s.get("ssim_mean_p"), ".4f"),
                f(s.get("psnr_end_gop"), ".2f"),
                f(s.get("delta_psnr_mean_gop_vs_static"), "+.2f") if name != FLOOR else "",
                f(s.get("delta_psnr_end_gop_vs_static"), "+.2f") if name != FLOOR else "",
                f(s.get("oracle_gain_share_end_gop"), ".0%") if name not in (FLOOR, CEILING) else "",
                f(s.get("motion_error_mm_end_gop"), ".1f"),
                f(s.get("motion_error_seen_mm_end_gop"), ".1f"),
                f(s.get("motion_error_unseen_mm_end_gop"), ".1f"),
                f(s.get("end_to_end_ms_mean_p"), ".1f"),
                f(m.get("fps_serial"), ".1f"),
            ]
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    lines = [line(head)] + [line(r) for r in rows]
    return "\n".join(lines)


def run_notes(metrics: dict) -> str:
    """The lines printed under the summary table: frames streamed of those asked, GOPs, cameras that dropped out,
    the cameras, refits, kernel warm-up, alignment check."""
    lines = [_frames_note(metrics)]
    codec = (metrics.get("methods") or {}).get("codec", {}).get("summary", {})
    if codec.get("gops"):
        starts = codec.get("gop_starts") or []
        lines.append(
            f"GOPs: {codec['gops']} (starting at frame{'s' if len(starts) > 1 else ''} {short_list(starts)[1:-1]}); "
            "'P' columns: mean over the P-frames; 'end' columns: at the last frame of each GOP, averaged over the GOPs"
        )
    lines += _ended_camera_notes(metrics)
    lines += camera_notes(metrics)
    lines += refit_notes(metrics)
    w = metrics.get("warmup_ms")
    if w is not None:
        lines.append(_warmup_note(metrics, w))
    a = metrics.get("alignment")
    if a:
        lines.append(_alignment_note(a))
    return "\n".join(lines)


def _frames_note(metrics: dict) -> str:
    """The first line of :func:`run_notes`: frames streamed, of how many requested and why fewer."""
    n, req = metrics.get("frames"), metrics.get("frames_requested")
    avail = metrics.get("frames_available")
    line = f"frames: {n} streamed"
    if req is not None and req != n:
        line += f" of {req} requested" + (
            f" (the stream has {avail})" if avail is not None and avail < req else " (stopped early)"
        )
    return line + "; PSNR/SSIM on the held-out cameras, ms per P-frame (mean)"


def _ended_camera_notes(metrics: dict) -> list[str]:
    """One line per train camera that dropped out of the update and per held-out camera whose video ended early."""
    lines = []
    for name, t in (metrics.get("dropped_cameras") or {}).items():
        lines.append(
            f"train camera {name}: its video does not decode from frame {t} on (cut or damaged); it dropped out of the "
            "update there"
            if t
            else f"train camera {name}: no frame of its video decodes (cut or damaged); it was left out of the update"
        )
    for name, t in (metrics.get("ended_test_cameras") or {}).items():
        lines.append(
            f"held-out camera {name}: its video does not decode from frame {t} on (cut or damaged); "
            + (f"its metrics end at frame {t - 1}" if t else "it has no metrics")
        )
    return lines


def _warmup_note(metrics: dict, w: float) -> str:
    """The kernel warm-up line: ``w`` ms before the first frame, compiled or loaded from Warp's kernel cache."""
    n, where = metrics.get("warmup_compiled_modules"), metrics.get("kernel_cache")
    at = f" (Warp's kernel cache: {where})" if where else ""
    if n:
        how = f"compiled ({n} module{'s' if n != 1 else ''} not yet in the cache) and loaded"
    else:
        how = "loaded from the cache"
    return f"Warp kernels {how} in {w / 1000:.1f} s before the first frame{at}; not in the timings"


def _alignment_note(a: dict) -> str:
    """The alignment check's line from ``metrics["alignment"]``: PSNR against its threshold, the gradient
    correlation, the cameras that alone fail (passed) or the failing ones and the likely causes (failed)."""
    psnr = a.get("psnr")
    fig = "-" if psnr is None else f"{psnr:.1f} dB"
    thr = a.get("threshold")
    thr = "-" if thr is None else f"{thr:.1f} dB"
    st, wr = a.get("structure_per_camera") or [], a.get("structure_wrong_per_camera") or []
    struct = ""
    if st and wr:
        struct = (
            f", gradient correlation {sum(st) / len(st):.2f} with the own frames against {sum(wr) / len(wr):.2f} "
            "with the best wrong camera's"
        )
    if a.get("ok"):
        odd = list(a.get("failed") or {})
        odd = (
            (
                f"; {', '.join(odd)} alone do{'es' if len(odd) == 1 else ''} not match (a damaged frame 0 or "
                "another camera's video)"
            )
            if odd
            else ""
        )
        return (
            f"alignment check: keyframe vs decoded frame {a.get('frame', 0)} of the train cameras {fig} PSNR "
            f"(ok: threshold {thr} from the frames' mean colour and noise floor{struct}{odd})"
        )
    failed = ", ".join(f"{n} ({' and '.join(w)})" for n, w in list((a.get("failed") or {}).items())[:6])
    return (
        f"alignment check FAILED (streamed anyway, --force): {fig} PSNR (threshold {thr}{struct}; failing: "
        f"{failed}): "
        "the keyframe does not match this calibration and videos, so the numbers above do not mean what they "
        "say. " + " ".join(a.get("causes") or [])
    )


def _names(xs, n: int = 8) -> str:
    xs = list(xs)
    return ", ".join(xs) if len(xs) <= n else ", ".join(xs[:n]) + f", ... ({len(xs)} in all)"


def camera_notes(metrics: dict) -> list[str]:
    """The lines naming the cameras: held out (and who chose them), train, left out (and why)."""
    cams = metrics.get("cameras")
    if not cams:
        return []
    by = cams.get("held_out_by")
    first = "cam00" if metrics.get("layout") == "n3dv" else "the first camera with a video, by name"
    why = {
        "--test-cameras": "--test-cameras",
        "default": f"by default {first}; --test-cameras chooses others",
        "dataset": "fixed by the dataset",
    }.get(by)
    held = cams.get("held_out") or []
    line = f"cameras: held out {_names(held) or '-'}" + (f" ({why})" if why else "")
    line += f"; train {_names(cams.get('train') or [])} ({len(cams.get('train') or [])})"
    out = [line]
    for name, reason in (cams.get("left_out") or {}).items():
        out.append(f"left out: camera {name}, {reason}")
    return out


def refit_notes(metrics: dict) -> list[str]:
    """One line per warm refit of ``--refit-keyframes``: the frame, iterations, time and the train PSNR it gained."""
    out = []
    for r in metrics.get("refits") or []:
        a, b = r.get("train_psnr_before"), r.get("train_psnr_after")
        gain = f"train PSNR {a:.2f} -> {b:.2f} dB ({b - a:+.2f})" if a is not None and b is not None else "train PSNR -"
        ms = r.get("ms")
        took = f", {ms / 1000:.1f} s" if ms is not None else ""
        skipped = r.get("skipped_cameras") or []
        sk = f"; without {', '.join(map(str, skipped))} (no picture)" if skipped else ""
        out.append(
            f"refit at I-frame {r.get('frame')}: {r.get('iterations')} iterations{took}, {gain}, "
            f"{r.get('gaussians_before')} -> {r.get('gaussians_after')} Gaussians{sk}"
        )
    return out


def free_out(out: str, overwrite: bool) -> tuple[str, str | None]:
    """(the folder this run writes, the note saying so): ``out`` itself when it holds no run (no ``metrics.json``) or
    with ``overwrite``; else the first numbered sibling ``out-2``, ``out-3``, ... that does not exist yet, so that an
    earlier run is never replaced without a word."""
    if overwrite or not os.path.isfile(os.path.join(out, "metrics.json")):
        return out, None
    base = os.fspath(out).rstrip("/" + os.sep) or os.fspath(out)
    k = 2
    while os.path.exists(f"{base}-{k}"):
        k += 1
    new = f"{base}-{k}"
    return new, f"{out} holds an earlier run (metrics.json), kept; this run writes to {new} (--overwrite replaces it)"


HELP_GROUPS = ("input", "keyframes", "update", "baselines and evaluation", "output", "device and performance")
"""The argument groups of ``run --help``, in order."""


def register(subparsers) -> None:
    """Add ``run`` to ``subparsers``: its parser, then one argument group per entry of :data:`HELP_GROUPS`, in that
    order."""
    p = subparsers.add_parser(
        "run",
        help="stream a dataset: decode, update from codec MVs, render the test views; metrics, baselines, videos",
        description="Stream a multi-view H.264 dataset through the CoDGS update; writes metrics.json, frames.csv, "
        "videos/<cam>.mp4, gop_psnr_ssim.png (and gaussians/%06d.ply) into --out.",
        epilog=columns_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_input_arguments(p)
    _add_keyframe_arguments(p)
    _add_update_arguments(p)
    _add_evaluation_arguments(p)
    _add_output_arguments(p)
    _add_device_arguments(p)
    p.set_defaults(func=run_command)


def _add_input_arguments(p) -> None:
    """The "input" group: DATASET or ``--demo``, the layout, the frames, the re-encode (``--gop``, ``--downsample``)."""
    g = p.add_argument_group(
        "input", "what to stream\nexample: codgs-warp run capture/ --test-cameras cam00 --gop 30 --frames 90"
    )
    add_dataset_argument(g)
    g.add_argument("--demo", action="store_true", help="synthesize the tiny scene into the cache (once) and stream it")
    add_layout_argument(g)
    g.add_argument("--frames", type=int, default=None, help="stream only the first N frames")
    g.add_argument(
        "--gop",
        type=int,
        default=None,
        metavar="N",
        help="I-frame period of the low-delay re-encode of the input videos (COLMAP, N3DV, PanopticSports; default: "
        "frame 0 only); every I-frame needs a keyframe",
    )
    g.add_argument(
        "--downsample",
        type=float,
        default=None,
        metavar="F",
        help="working resolution as a factor of the calibrated image size (COLMAP default 1, N3DV default 0.5)",
    )


def _add_keyframe_arguments(p) -> None:
    """The "keyframes" group: the keyframe source, what happens without one, the refit and the alignment check."""
    g = p.add_argument_group(
        "keyframes",
        "the 3DGS installed at every I-frame, and the check that it matches the videos\nexample: --keyframes "
        "gaussian-splatting/output/capture (the trainer's output folder)",
    )
    g.add_argument(
        "--keyframes",
        default=None,
        metavar="PATH",
        help="keyframe source (overrides the dataset's): a folder of %%06d.ply named by frame, one .ply (frame 0), an "
        "INRIA 3DGS output folder (point_cloud/iteration_<N>/point_cloud.ply, the highest N) or a Dynamic 3D "
        "Gaussians params.npz",
    )
    g.add_argument(
        "--propagate", action="store_true", help="at an I-frame without keyframe keep propagating instead of stopping"
    )
    g.add_argument(
        "--refit-keyframes",
        type=int,
        default=None,
        metavar="N",
        help="at every I-frame after the first, warm-start from the streamed model and refit it for N "
        "iterations to the "
        "decoded I-frame pictures of the train cameras instead of reading a trained keyframe (codgs_warp.refit)",
    )
    g.add_argument(
        "--min-alignment-psnr",
        type=float,
        default=None,
        metavar="DB",
        help="a fixed PSNR threshold for the alignment check of frame 0's keyframe against the decoded frame 0 "
        "(default: derived per camera, a quarter of the way from the frame's mean colour to its noise floor)",
    )
    g.add_argument(
        "--force",
        action="store_true",
        help="stream even when the alignment check fails (a warning, and the summary says the numbers mean nothing); "
        "without it a failed check stops the run with exit 2",
    )
    g.add_argument("--no-alignment-check", action="store_true", help="skip the alignment check before streaming")


def _add_update_arguments(p) -> None:
    """The "update" group: the preset of the motion update."""
    g = p.add_argument_group("update", "how the Gaussians are moved between keyframes\nexample: --preset heavy")
    g.add_argument(
        "--preset",
        default=DEFAULT_PRESET,
        choices=list(PRESETS),
        help="update preset: light | medium | heavy (ours, default medium), medium-photo (medium with the loop closed "
        "on the decoded train pictures), or the paper's own update paper-light | paper-medium | paper-heavy "
        "(codgs_warp.config.PRESETS)",
    )


def _add_evaluation_arguments(p) -> None:
    """The "baselines and evaluation" group: the baselines and the held-out cameras."""
    g = p.add_argument_group(
        "baselines and evaluation",
        "what the update is compared with, and on which cameras\n"
        "example: --baselines static --test-cameras cam00,cam05",
    )
    truth = [b for b, cls in BASELINE_REGISTRY.items() if cls.needs_ground_truth]
    g.add_argument(
        "--baselines",
        default=DEFAULT_BASELINES,
        help=f"comma list of {', '.join(BASELINE_REGISTRY)}, or 'none' (default {DEFAULT_BASELINES}; "
        f"{', '.join(truth)} only where there is ground truth)",
    )
    g.add_argument(
        "--test-cameras",
        default=None,
        metavar="NAMES",
        help="held-out cameras, comma-separated names or indices into the cameras sorted by name (COLMAP and N3DV "
        "layouts; default: the first camera, cam00 for N3DV); the others stream",
    )


def _add_output_arguments(p) -> None:
    """The "output" group: the folder and what is written into it."""
    g = p.add_argument_group("output", "what is written\nexample: --out runs/mine --no-video")
    g.add_argument(
        "--out", default=None, help="output folder (default: runs/<dataset>-<preset>; its parent must exist)"
    )
    g.add_argument(
        "--overwrite",
        action="store_true",
        help="write into --out even when it holds an earlier run (default: that run is kept and this one goes to a "
        "numbered sibling, OUT-2, OUT-3, ...)",
    )
    g.add_argument("--no-video", action="store_true", help="do not write the side-by-side mp4s")
    g.add_argument(
        "--save-gaussians", action="store_true", help="write the codec Gaussians of every frame as gaussians/%%06d.ply"
    )


def _add_device_arguments(p) -> None:
    """The "device and performance" group: the Warp device and the decoders."""
    g = p.add_argument_group(
        "device and performance",
        "where it runs and how decoding is spread\nexample: --device cuda:0 --decode-backend process --threads 8",
    )
    g.add_argument("--device", default=None, help="Warp device, e.g. cuda:0 or cpu (default: CUDA when present)")
    add_decoder_arguments(g)


def _parse_baselines(text: str, has_gt: bool, explicit: bool) -> list[str]:
    """``--baselines`` as a list ('none' or empty: none); the oracle is refused without ground truth when asked for
    explicitly, and dropped from the default."""
    if text is None or text.strip().lower() in ("", "none"):
        return []
    out = list(check_baselines(text.split(","), where="--baselines"))
    for b in [b for b in out if BASELINE_REGISTRY[b].needs_ground_truth and not has_gt]:
        if explicit:
            raise ValueError(f"--baselines: the {b} baseline needs ground truth (a synthetic dataset)")
        out.remove(b)
    return out


def _check_out(out) -> None:
    """``--out`` must name a folder (existing or not), before anything runs: not an empty string, not a file."""
    if out is None:
        return
    if not str(out).strip():
        raise ValueError(
            "--out: the output folder is an empty string; name a folder, or leave --out away for "
            "runs/<dataset>-<preset>"
        )
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(
            f"{out}: --out names a file, not a folder; the run writes metrics.json, frames.csv and more into a folder"
        )
    check_out_parent(out)


def _dataset_options(args, layout: str) -> dict:
    """open_dataset options from --test-cameras, --gop, --downsample, refused where the layout has no such choice
    (what each layout takes is in its :class:`~codgs_warp.io.Layout` entry of ``io.LAYOUTS``)."""
    spec = LAYOUTS[layout]

    def takers(field: str) -> str:
        titles = [lay.title for lay in LAYOUTS.values() if getattr(lay, field)]
        return ", ".join(titles[:-1]) + " and " + titles[-1] if len(titles) > 1 else "".join(titles)

    opts = {}
    if getattr(args, "test_cameras", None) is not None:
        if not spec.test_cameras:
            raise ValueError(
                f"--test-cameras: the {layout} layout fixes its held-out cameras (test_meta.json); the option applies "
                f"to {takers('test_cameras')} captures"
            )
        tokens = [t.strip() for t in args.test_cameras.split(",") if t.strip()]
        if not tokens:
            raise ValueError("--test-cameras: give at least one camera name or index")
        opts["test_cameras"] = tokens
    if getattr(args, "gop", None) is not None:
        if args.gop < 1:
            raise ValueError(f"--gop must be a positive integer, got {args.gop}")
        if not spec.reencodes:
            raise ValueError(
                f"--gop: a {spec.title} dataset's streams are already low delay (they stream as they are); --gop sets "
                f"the re-encode of {takers('reencodes')} inputs"
            )
        opts["gop"] = args.gop
    if getattr(args, "downsample", None) is not None:
        if not spec.resamples:
            raise ValueError(
                f"--downsample: the {layout} layout streams at its calibrated size; the option applies to "
                f"{takers('resamples')} captures"
            )
        if not args.downsample > 0:
            raise ValueError(f"--downsample must be positive, got {args.downsample}")
        opts["downsample"] = args.downsample
    return opts


def _remove_if_empty(folder: str) -> None:
    """Remove ``folder`` (created by this run) when no file was written under it."""
    if os.path.isdir(folder) and not any(files for _, _, files in os.walk(folder)):
        shutil.rmtree(folder, ignore_errors=True)


def video_captions(fr, c: int, cam: str, method: str = "codec") -> tuple[str, str]:
    """The (left, right) captions of test camera ``c``'s video frame: the method, the frame and its PSNR; the
    reference."""
    from ..viz import METHOD_STYLE  # deferred: keeps `codgs-warp --help` free of matplotlib

    m = fr.methods[method]
    p = m.psnr_per_camera[c] if c < len(m.psnr_per_camera) else m.psnr
    ps = f"{p:.2f} dB" if p is not None and math.isfinite(p) else "- dB"
    label = METHOD_STYLE.get(method, {"label": method})["label"].split(" (")[0]
    return (f"{label} | frame {fr.index} {fr.kind} | PSNR {ps}", f"reference | camera {cam} (held out)")


def run_command(args) -> int:
    """``codgs-warp run``: open the dataset (or the demo), stream it, write the outputs, print the summary."""
    device = get_device(args.device)  # an unknown device fails here, before anything is written
    path = _dataset_path(args, device)
    if args.frames is not None and args.frames <= 0:
        raise ValueError(f"--frames must be positive, got {args.frames}")
    _check_out(args.out)
    check_exists(args.keyframes, "--keyframes")
    ds, ctl, name, out = _controller(args, path, device)
    total = ds.num_frames if args.frames is None else min(args.frames, ds.num_frames)
    if args.frames is not None and args.frames > ds.num_frames:
        warnings.warn(
            f"--frames {args.frames}: the stream has only {ds.num_frames} frames; streaming all {ds.num_frames} "
            "(metrics.json records both: frames_requested and frames)"
        )
    out, moved = free_out(out, getattr(args, "overwrite", False))
    if moved:
        sys.stderr.write(f"codgs-warp: {moved}\n")
    created = not os.path.exists(out)
    if ctl.warmup or ctl.alignment_check:
        sys.stderr.write(
            f"codgs-warp: loading the Warp kernels (those not yet in Warp's kernel cache, {kernel_cache_dir()}, are "
            "compiled first: a minute or more on a first run) and checking the keyframe against frame 0 of the train "
            "cameras\n"
        )
    ctl.prepare()  # warnings (a failed alignment check) come before the progress bar, not inside it
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise OSError(f"{out}: cannot create the output folder (--out): {e.strerror or e}") from None
    videos = _open_videos(args, ds, out)
    complete = False
    metrics = None
    try:
        _stream_to(ctl, total, videos, args, ds, out)
        complete = True
    finally:
        _close_videos(videos)
        if ctl.result is not None and ctl.result.frames:
            metrics = _write_results(ctl.result, args, ds, out, name, total, complete)
        if metrics is None and created:
            _remove_if_empty(out)  # an error before the first frame leaves no empty output folder
    if metrics is None:
        raise ValueError(f"{ds.root}: no frame could be streamed")
    print(summary_table(metrics))
    print(run_notes(metrics))
    print(f"wrote {out}: metrics.json, frames.csv, gop_psnr_ssim.png" + (", gaussians/" if args.save_gaussians else ""))
    for v in videos.values():  # the last lines name the videos: what to open first
        how = ""
        if v.size is not None:
            up = f", each upscaled {v.scale}x without smoothing" if (v.scale or 1) > 1 else ""
            how = f" ({v.size[0]}x{v.size[1]}: the codec's render beside the reference{up})"
        print(f"video: {v.path}{how}")
    return 0


def _dataset_path(args, device) -> str:
    """The DATASET argument, or the demo scene (generated into the cache once) with ``--demo``."""
    if args.demo:
        from ..synth.cache import DEMO_NAME, demo_dataset  # deferred: keeps `codgs-warp --help` fast

        if args.dataset:
            raise ValueError("run: give a DATASET or --demo, not both")
        sys.stderr.write(f"codgs-warp: demo scene in {os.path.join(user_cache_dir(), DEMO_NAME)}\n")
        return demo_dataset(device=device)
    if args.dataset:
        return check_exists(args.dataset)
    raise ValueError("run: give a DATASET folder or --demo")


def _controller(args, path: str, device):
    """(dataset, StreamController, dataset name, output folder) from the command's options."""
    from ..stream import StreamController  # deferred: keeps `codgs-warp --help` fast

    layout = args.layout or detect_layout(path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path)))
    ds = open_dataset(path, layout=layout, **_dataset_options(args, layout))
    explicit = args.baselines != DEFAULT_BASELINES
    baselines = _parse_baselines(args.baselines, bool(getattr(ds, "has_ground_truth", False)), explicit)
    config = UpdateConfig.preset(args.preset)
    name = os.path.basename(os.path.normpath(os.fspath(ds.root)))
    out = args.out if args.out is not None else os.path.join("runs", f"{name}-{args.preset}")
    keyframes = args.keyframes
    if getattr(args, "refit_keyframes", None) is not None:
        from ..refit import RefitKeyframes  # deferred: keeps `codgs-warp --help` fast

        keyframes = RefitKeyframes(ds, args.refit_keyframes, base=args.keyframes)
    ctl = StreamController(
        ds,
        config,
        device=device,
        keyframes=keyframes,
        alignment_check=not getattr(args, "no_alignment_check", False),
        min_alignment_psnr=getattr(args, "min_alignment_psnr", None),
        on_misalignment="warn" if getattr(args, "force", False) else "error",
        on_missing_keyframe="propagate" if args.propagate else "error",
        baselines=baselines,
        keep_renders=not args.no_video,
        threads=args.threads,
        decode_backend=args.decode_backend,
    )
    if hasattr(keyframes, "attach"):
        keyframes.attach(ctl)
    return ds, ctl, name, out


def _open_videos(args, ds, out: str) -> dict:
    """One side-by-side video per test camera (none with ``--no-video``); the ``gaussians/`` folder when asked for."""
    from ..outputs import SideBySideVideo  # deferred: keeps `codgs-warp --help` fast

    videos = {}
    if not args.no_video:
        os.makedirs(os.path.join(out, "videos"), exist_ok=True)
        videos = {
            c: SideBySideVideo(os.path.join(out, "videos", f"{cam}.mp4"), fps=ds.fps or 30)
            for c, cam in enumerate(ds.test.names)
        }
    if args.save_gaussians:
        os.makedirs(os.path.join(out, "gaussians"), exist_ok=True)
    return videos


def _close_videos(videos: dict) -> None:
    """Finish every video; a video that cannot be finished is warned about, never at the cost of the metrics."""
    for v in videos.values():
        try:
            v.close()
        except Exception as e:  # noqa: BLE001 - never lose the metrics over a video
            warnings.warn(f"{v.path}: could not finish the video ({e})")


def _stream_to(ctl, total: int, videos: dict, args, ds, out: str) -> None:
    """Stream ``total`` frames under a progress bar, writing each frame's video frames (and PLY) as it comes."""
    from tqdm import tqdm  # deferred: keeps `codgs-warp --help` fast

    with tqdm(total=total, desc="stream", unit="frame", file=sys.stderr, disable=None) as bar:
        for fr in ctl.stream(total):
            codec = fr.methods["codec"]
            for c, v in videos.items():
                ref = None if fr.reference is None else fr.reference[c]
                v.write(codec.render[c], ref, captions=video_captions(fr, c, ds.test.names[c]))
            if args.save_gaussians:
                ctl.gaussians.save_ply(os.path.join(out, "gaussians", f"{fr.index:06d}.ply"))
            bar.set_postfix_str(
                f"{fr.kind} psnr {codec.psnr:.2f} e2e {codec.ms.get('end_to_end', 0):.0f}ms", refresh=False
            )
            bar.update(1)
            for m in fr.methods.values():
                m.render = None  # written; free the memory
            fr.reference = None


def _write_results(result, args, ds, out: str, name: str, total: int, complete: bool) -> dict:
    """Write ``metrics.json``, ``frames.csv`` and the GOP plot of the frames streamed; returns the metrics dict."""
    from ..outputs import write_frames_csv, write_json  # deferred: keeps `codgs-warp --help` fast
    from ..viz import plot_gop, save_figure  # deferred: keeps `codgs-warp --help` free of matplotlib

    metrics = result.to_dict()
    metrics["frames_requested"] = args.frames if args.frames is not None else ds.num_frames
    metrics["frames_available"] = ds.num_frames
    metrics["complete"] = bool(complete and len(result.frames) == total)
    metrics["preset"] = args.preset
    if "cameras" in metrics:
        spec = LAYOUTS.get(getattr(ds, "layout", None))
        chooses = spec is not None and spec.test_cameras
        metrics["cameras"]["held_out_by"] = (
            "--test-cameras" if args.test_cameras is not None else ("default" if chooses else "dataset")
        )
    write_json(metrics, os.path.join(out, "metrics.json"))
    write_frames_csv(metrics, os.path.join(out, "frames.csv"))
    stopped = "" if metrics["complete"] else f" (stopped after {len(result.frames)} of {total} frames)"
    save_figure(plot_gop(metrics, title=f"{name} — {args.preset}{stopped}"), os.path.join(out, "gop_psnr_ssim.png"))
    return metrics
