"""``codgs-warp run``: stream a dataset through the CoDGS update, with baselines, metrics, videos and plots.

Writes into ``--out``:

* ``metrics.json`` — :meth:`codgs_warp.stream.StreamResult.to_dict` (frames, device, versions, config, methods);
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

import csv
import io
import json
import math
import os
import sys
import warnings

import numpy as np

__all__ = ["register", "run_command", "demo_dataset", "cache_dir", "write_json", "write_frames_csv", "SideBySideVideo", "caption_strip", "summary_table", "DEFAULT_BASELINES"]

DEFAULT_BASELINES = "static,oracle,flow"
DEMO_FRAMES = 12
DEMO_GOP = 8


# ---------------------------------------------------------------------- files
def _atomic_write_text(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
    os.replace(tmp, path)


def _clean_json(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean_json(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean_json(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return _clean_json(float(v))
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def write_json(obj, path) -> None:
    """Write ``obj`` as indented JSON atomically; NaN/Inf become null."""
    _atomic_write_text(os.fspath(path), json.dumps(_clean_json(obj), indent=1) + "\n")


from .stream import _MF_SERIES as _CSV_METRICS  # the per-frame metric series, one CSV column each


def write_frames_csv(metrics: dict, path) -> None:
    """One row per (frame, method) of a ``metrics.json`` dict: frame, kind, method, metrics, ms per stage, skipped."""
    methods = metrics["methods"]
    stages = []
    for m in methods.values():
        for s in m.get("ms", {}):
            if s not in stages:
                stages.append(s)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["frame", "kind", "method", *_CSV_METRICS, *[f"{s}_ms" for s in stages], "skipped"])
    idx = metrics.get("frame_indices") or list(range(metrics["frames"]))
    kinds = metrics.get("kinds") or [""] * len(idx)
    for i, (t, k) in enumerate(zip(idx, kinds)):
        for name, m in methods.items():
            row = [t, k, name]
            for key in _CSV_METRICS:
                v = m[key][i] if key in m else None
                row.append("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6g}")
            for s in stages:
                v = m.get("ms", {}).get(s)
                row.append("" if v is None else f"{v[i]:.4f}")
            row.append(int(t in m.get("skipped_frames", [])))
            w.writerow(row)
    _atomic_write_text(os.fspath(path), buf.getvalue())


def _caption_line_height(widths, line_height: int | None = None) -> int:
    return int(line_height or min(28, max(12, round(max(widths) / 12))))


def caption_strip(texts, widths, *, line_height: int | None = None, num_lines: int | None = None) -> np.ndarray:
    """uint8 [h, sum(widths), 3] a black strip with ``texts[i]`` written in white over the ``widths[i]`` pixels of
    panel i. The font is sized to the line height (default about a twelfth of the widest panel, 12 to 28 px);
    a caption too wide for its panel wraps at its " | " separators, and every panel gets the lines of the
    longest, so that the text stays legible on small images. ``num_lines`` fixes the number of lines (a longer
    caption's last line takes the rest, in a smaller font), for the frames of one video."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    lh = _caption_line_height(widths, line_height)
    (_, th1), _ = cv2.getTextSize("Ag", font, 1.0, 1)
    scale = 0.62 * lh / th1

    def fits(t, w):
        return cv2.getTextSize(t, font, scale, 1)[0][0] <= 0.94 * w

    panels = []
    for text, w in zip(texts, widths):
        lines: list[str] = []
        for part in str(text).split(" | "):
            if lines and fits(lines[-1] + " | " + part, w):
                lines[-1] += " | " + part
            else:
                lines.append(part)
        if num_lines is not None and len(lines) > max(1, num_lines):
            k = max(1, num_lines)
            lines = lines[: k - 1] + [" | ".join(lines[k - 1:])]
        panels.append(lines)
    n = max(len(p) for p in panels) if num_lines is None else max(1, num_lines)
    strip = np.zeros((n * lh, int(sum(widths)), 3), np.uint8)
    x0 = 0
    for lines, w in zip(panels, widths):
        for k, line in enumerate(lines):
            sc = scale if fits(line, w) else scale * 0.94 * w / max(cv2.getTextSize(line, font, scale, 1)[0][0], 1)
            (_, th), _ = cv2.getTextSize(line, font, sc, 1)
            cv2.putText(strip, line, (x0 + max(2, int(0.03 * w)), k * lh + (lh + th) // 2), font, sc, (255, 255, 255), 1, cv2.LINE_AA)
        x0 += int(w)
    return strip


class SideBySideVideo:
    """An H.264 mp4 of [rendering | reference] frames under a caption strip, written to a temporary file and
    renamed on :meth:`close`."""

    def __init__(self, path, fps: float = 30.0):
        self.path = os.fspath(path)
        self.tmp = self.path + ".partial.mp4"
        self.fps = fps
        self._caption_lines: int | None = None
        self._container = None
        self._stream = None

    def write(self, render: np.ndarray, reference: np.ndarray | None, captions: tuple[str, str] | None = None) -> None:
        """Append one frame: render float [H,W,3] in [0,1] (or uint8), reference uint8 [H,W,3] or None (black);
        ``captions`` (left, right) are written in a strip above the two panels (:func:`caption_strip`; keep their
        line count the same over the frames: the video's size is fixed by its first frame)."""
        import av

        a = render if render.dtype == np.uint8 else (np.clip(render, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        b = np.zeros_like(a) if reference is None else np.asarray(reference, dtype=np.uint8)
        img = np.concatenate([a, b], axis=1)
        if captions is not None:
            strip = caption_strip(captions, (a.shape[1], b.shape[1]), num_lines=self._caption_lines)
            if self._caption_lines is None:  # the first frame sets the strip's line count (the video's size)
                self._caption_lines = strip.shape[0] // _caption_line_height((a.shape[1], b.shape[1]))
            img = np.concatenate([strip, img], axis=0)
        H, W = img.shape[:2]
        img = np.pad(img, ((0, H % 2), (0, W % 2), (0, 0)), mode="edge")
        if self._container is None:
            self._container = av.open(self.tmp, "w", format="mp4")
            rate = max(1, int(round(self.fps or 30)))
            self._stream = self._container.add_stream("libx264", rate=rate)
            self._stream.width, self._stream.height = img.shape[1], img.shape[0]
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": "18", "preset": "veryfast"}
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        for pkt in self._stream.encode(frame):
            self._container.mux(pkt)

    def close(self) -> None:
        if self._container is None:
            return
        for pkt in self._stream.encode():
            self._container.mux(pkt)
        self._container.close()
        self._container = None
        os.replace(self.tmp, self.path)


def summary_table(metrics: dict) -> str:
    """A plain-text table: per method PSNR/SSIM (P-frame mean and last frame), gain over static, motion error, ms."""
    head = ["method", "PSNR P", "SSIM P", "PSNR last", "dPSNR last", "oracle share", "err mm last", "seen", "unseen", "e2e ms", "fps"]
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
                f(s.get("psnr_last"), ".2f"),
                f(s.get("delta_psnr_last_vs_static"), "+.2f") if name != "static" else "",
                f(s.get("oracle_gain_share_last"), ".0%") if name not in ("static", "oracle") else "",
                f(s.get("motion_error_mm_last"), ".1f"),
                f(s.get("motion_error_seen_mm_last"), ".1f"),
                f(s.get("motion_error_unseen_mm_last"), ".1f"),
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
    """The lines printed under the summary table: frames streamed of those asked, kernel warm-up, alignment check."""
    lines = []
    n, req = metrics.get("frames"), metrics.get("frames_requested")
    avail = metrics.get("frames_available")
    line = f"frames: {n} streamed"
    if req is not None and req != n:
        line += f" of {req} requested" + (f" (the stream has {avail})" if avail is not None and avail < req else " (stopped early)")
    lines.append(line + "; PSNR/SSIM on the held-out cameras, ms per P-frame (mean)")
    w = metrics.get("warmup_ms")
    if w is not None:
        lines.append(f"Warp kernels loaded (compiled on a first run) in {w / 1000:.1f} s before the first frame; not in the timings")
    a = metrics.get("alignment")
    if a:
        psnr = a.get("psnr")
        fig = "-" if psnr is None else f"{psnr:.1f} dB"
        if a.get("ok"):
            lines.append(f"alignment check: keyframe vs decoded frame {a.get('frame', 0)} of the train cameras {fig} PSNR (ok, >= {a.get('threshold'):g} dB)")
        else:
            lines.append(f"alignment check FAILED: {fig} PSNR (< {a.get('threshold'):g} dB, or a camera far below the others): the keyframe "
                         "does not match this calibration and videos, so the numbers above do not mean what they say. "
                         + " ".join(a.get("causes") or []))
    return "\n".join(lines)


# ---------------------------------------------------------------------- demo dataset
def cache_dir() -> str:
    """The cache folder of synthetic scenes: ``codgs_warp.io.user_cache_dir()`` ($CODGS_WARP_CACHE, else
    $XDG_CACHE_HOME/codgs_warp, else ~/.cache/codgs_warp)."""
    from .io import user_cache_dir

    return user_cache_dir()


def synthetic_dataset(preset: str, *, frames: int, gop: int | None, seed: int = 0, device=None, root: str | None = None, name: str | None = None, progress: bool = True, **encoder) -> str:
    """Path of the cached synthetic dataset ``<cache>/<name>`` (default ``<preset>-f<frames>-g<gop>-s<seed>``),
    generated once. ``encoder``: ``x264_preset`` / ``x264_params`` / ``crf`` passed to the synthetic writer.

    Generation writes to a temporary sibling folder ``<name>.partial<pid>`` renamed into place, so an interrupted
    run leaves no half dataset behind; the folders of killed runs (their process gone) are removed here.
    """
    import shutil

    from .synth import write_dataset

    root = root or cache_dir()
    name = name or f"{preset}-f{frames}-g{gop or 0}-s{seed}"
    path = os.path.join(root, name)
    x264_preset = encoder.get("x264_preset")
    if _cached_dataset_ok(path, preset=preset, frames=frames, gop=gop, seed=seed, x264_preset=x264_preset):
        return path
    os.makedirs(root, exist_ok=True)
    _remove_stale_partials(root, name)
    tmp = f"{path}.partial{os.getpid()}"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    try:
        write_dataset(tmp, preset=preset, frames=frames, gop=gop, seed=seed, device=device, progress=progress, **encoder)
        if _cached_dataset_ok(path, preset=preset, frames=frames, gop=gop, seed=seed, warn=False, x264_preset=x264_preset):  # another process finished first
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            if os.path.exists(path):
                shutil.rmtree(path)
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists (another user's) or cannot tell: keep its folder
    return True


def _remove_stale_partials(root: str, name: str) -> None:
    """Remove ``<root>/<name>.partial<pid>`` folders left by runs that were killed (no process with that pid)."""
    import shutil

    prefix = f"{name}.partial"
    for entry in os.listdir(root):
        if entry.startswith(prefix) and entry[len(prefix):].isdigit():
            pid = int(entry[len(prefix):])
            if pid != os.getpid() and not _pid_alive(pid):
                shutil.rmtree(os.path.join(root, entry), ignore_errors=True)


def _cached_dataset_ok(path: str, *, preset: str, frames: int, gop, seed: int, warn: bool = True, x264_preset: str | None = None) -> bool:
    """Whether ``path`` holds a complete dataset written with these settings and readable by ``open_dataset``
    (a stale or damaged cache entry is regenerated, with a warning)."""
    djson = os.path.join(path, "dataset.json")
    if not os.path.isfile(djson):
        return False
    from .io import open_dataset
    from .io.base import load_json

    try:
        info = load_json(djson)
        from .synth.dataset import DATASET_FORMAT

        want = {"preset": preset, "frames": frames, "gop": gop, "seed": seed, "format": DATASET_FORMAT}
        if x264_preset is not None:
            want["x264_preset"] = x264_preset
        got = {k: info.get(k) for k in want}
        if got != want:
            raise ValueError(f"written with {got}, wanted {want}")
        open_dataset(path)
        return True
    except (OSError, ValueError) as e:
        if warn:
            warnings.warn(f"{path}: cached dataset not usable ({str(e).splitlines()[0] if str(e) else type(e).__name__}); regenerating it")
        return False


def demo_dataset(device=None) -> str:
    """The demo: the tiny synthetic scene, DEMO_FRAMES frames with an I-frame every DEMO_GOP, cached as ``demo-tiny``."""
    return synthetic_dataset("tiny", frames=DEMO_FRAMES, gop=DEMO_GOP, seed=0, device=device, name="demo-tiny")


# ---------------------------------------------------------------------- the command
def add_decoder_arguments(p) -> None:
    """``--threads`` and ``--decode-backend``: the MultiViewReader options of ``run`` and ``bench``."""
    p.add_argument("--threads", type=int, default=None, help="decoder threads (or processes)")
    p.add_argument("--decode-backend", default="thread", choices=["thread", "process"],
                   help="decoder backend: threads, or spawned processes (faster on many-core hosts)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="stream a dataset: decode, update from codec MVs, render the test views; metrics, baselines, videos",
        description="Stream a multi-view H.264 dataset through the CoDGS update; writes metrics.json, frames.csv, "
        "videos/<cam>.mp4, gop_psnr_ssim.png (and gaussians/%%06d.ply) into --out.",
    )
    p.add_argument("dataset", nargs="?", help="dataset folder (synthetic, PanopticSports, N3DV or COLMAP capture layout)")
    p.add_argument("--layout", default=None, choices=["synthetic", "panoptic", "n3dv", "colmap"], help="force the dataset layout (default: detected)")
    from .config import PRESETS

    p.add_argument("--preset", default="medium", choices=list(PRESETS),
                   help="update preset: light | medium | heavy (ours, default medium), or the paper's own update paper-light | "
                   "paper-medium | paper-heavy (codgs_warp.config.PRESETS)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cuda:0 or cpu (default: CUDA when present)")
    p.add_argument("--frames", type=int, default=None, help="stream only the first N frames")
    p.add_argument("--out", default=None, help="output folder (default: runs/<dataset>-<preset>)")
    p.add_argument("--keyframes", default=None, metavar="PATH",
                   help="keyframe source (overrides the dataset's): a folder of %%06d.ply named by frame, one .ply (frame 0), an INRIA "
                        "3DGS output folder (point_cloud/iteration_<N>/point_cloud.ply, the highest N) or a Dynamic 3D Gaussians params.npz")
    p.add_argument("--test-cameras", default=None, metavar="NAMES",
                   help="held-out cameras, comma-separated names or indices into the cameras sorted by name (COLMAP and N3DV "
                        "layouts; default: the first camera, cam00 for N3DV); the others stream")
    p.add_argument("--gop", type=int, default=None, metavar="N",
                   help="I-frame period of the low-delay re-encode of the input videos (COLMAP, N3DV, PanopticSports; default: "
                        "frame 0 only); every I-frame needs a keyframe")
    p.add_argument("--downsample", type=float, default=None, metavar="F",
                   help="working resolution as a factor of the calibrated image size (COLMAP default 1, N3DV default 0.5)")
    p.add_argument("--min-alignment-psnr", type=float, default=None, metavar="DB",
                   help="threshold of the alignment check of frame 0's keyframe against the decoded frame 0 (default 20 dB)")
    p.add_argument("--no-alignment-check", action="store_true", help="skip the alignment check before streaming")
    p.add_argument("--baselines", default=DEFAULT_BASELINES, help=f"comma list of static, oracle, flow, or 'none' (default {DEFAULT_BASELINES}; oracle only where there is ground truth)")
    p.add_argument("--save-gaussians", action="store_true", help="write the codec Gaussians of every frame as gaussians/%%06d.ply")
    p.add_argument("--propagate", action="store_true", help="at an I-frame without keyframe keep propagating instead of stopping")
    add_decoder_arguments(p)
    p.add_argument("--no-video", action="store_true", help="do not write the side-by-side mp4s")
    p.add_argument("--demo", action="store_true", help="synthesize the tiny scene into the cache (once) and stream it")
    p.set_defaults(func=run_command)


def _parse_baselines(text: str, has_gt: bool, explicit: bool) -> list[str]:
    if text is None or text.strip().lower() in ("", "none"):
        return []
    out = [b.strip() for b in text.split(",") if b.strip()]
    for b in out:
        if b not in ("static", "oracle", "flow"):
            raise ValueError(f"--baselines: unknown baseline {b!r}; choose from static, oracle, flow")
    if "oracle" in out and not has_gt:
        if explicit:
            raise ValueError("--baselines: the oracle baseline needs ground truth (a synthetic dataset)")
        out.remove("oracle")
    return out


def _check_out(out) -> None:
    """``--out`` must name a folder (existing or not), before anything runs: not an empty string, not a file."""
    if out is None:
        return
    if not str(out).strip():
        raise ValueError("--out: the output folder is an empty string; name a folder, or leave --out away for runs/<dataset>-<preset>")
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"{out}: --out names a file, not a folder; the run writes metrics.json, frames.csv and more into a folder")


def _dataset_options(args, layout: str) -> dict:
    """open_dataset options from --test-cameras, --gop, --downsample, refused where the layout has no such choice."""
    opts = {}
    if getattr(args, "test_cameras", None) is not None:
        if layout not in ("colmap", "n3dv"):
            raise ValueError(f"--test-cameras: the {layout} layout fixes its held-out cameras (test_meta.json); the option applies to "
                             "COLMAP and N3DV captures")
        tokens = [t.strip() for t in args.test_cameras.split(",") if t.strip()]
        if not tokens:
            raise ValueError("--test-cameras: give at least one camera name or index")
        opts["test_cameras"] = tokens
    if getattr(args, "gop", None) is not None:
        if args.gop < 1:
            raise ValueError(f"--gop must be a positive integer, got {args.gop}")
        if layout == "synthetic":
            raise ValueError("--gop: a synthetic dataset's streams are already low delay (their GOP is in dataset.json); --gop sets the "
                             "re-encode of COLMAP, N3DV and PanopticSports inputs")
        opts["gop"] = args.gop
    if getattr(args, "downsample", None) is not None:
        if layout not in ("colmap", "n3dv"):
            raise ValueError(f"--downsample: the {layout} layout streams at its calibrated size; the option applies to COLMAP and N3DV captures")
        if not args.downsample > 0:
            raise ValueError(f"--downsample must be positive, got {args.downsample}")
        opts["downsample"] = args.downsample
    return opts


def _remove_if_empty(folder: str) -> None:
    """Remove ``folder`` (created by this run) when no file was written under it."""
    import shutil

    if os.path.isdir(folder) and not any(files for _, _, files in os.walk(folder)):
        shutil.rmtree(folder, ignore_errors=True)


def _captions(fr, c: int, cam: str, method: str = "codec") -> tuple[str, str]:
    from .plots import METHOD_STYLE

    m = fr.methods[method]
    p = m.psnr_per_camera[c] if c < len(m.psnr_per_camera) else m.psnr
    ps = f"{p:.2f} dB" if p is not None and math.isfinite(p) else "- dB"
    label = METHOD_STYLE.get(method, {"label": method})["label"].split(" (")[0]
    return (f"{label} | frame {fr.index} {fr.kind} | PSNR {ps}", f"reference | camera {cam} (held out)")


def run_command(args) -> int:
    from tqdm import tqdm

    from ._warp import get_device
    from .config import UpdateConfig
    from .io import detect_layout, open_dataset
    from .plots import plot_gop, save_figure
    from .stream import StreamController

    device = get_device(args.device)  # an unknown device fails here, before anything is written
    if args.demo:
        if args.dataset:
            raise ValueError("run: give a DATASET or --demo, not both")
        sys.stderr.write(f"codgs-warp: demo scene in {os.path.join(cache_dir(), 'demo-tiny')}\n")
        path = demo_dataset(device=device)
    elif args.dataset:
        path = args.dataset
    else:
        raise ValueError("run: give a DATASET folder or --demo")
    if args.frames is not None and args.frames <= 0:
        raise ValueError(f"--frames must be positive, got {args.frames}")
    _check_out(args.out)
    layout = args.layout or detect_layout(path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path)))
    ds = open_dataset(path, layout=layout, **_dataset_options(args, layout))
    explicit = args.baselines != DEFAULT_BASELINES
    baselines = _parse_baselines(args.baselines, bool(getattr(ds, "has_ground_truth", False)), explicit)
    config = UpdateConfig.preset(args.preset)
    name = os.path.basename(os.path.normpath(os.fspath(ds.root)))
    out = args.out if args.out is not None else os.path.join("runs", f"{name}-{args.preset}")
    ctl = StreamController(
        ds,
        config,
        device=device,
        keyframes=args.keyframes,
        alignment_check=not getattr(args, "no_alignment_check", False),
        min_alignment_psnr=getattr(args, "min_alignment_psnr", None),
        on_missing_keyframe="propagate" if args.propagate else "error",
        baselines=baselines,
        keep_renders=not args.no_video,
        threads=args.threads,
        decode_backend=args.decode_backend,
    )
    total = ds.num_frames if args.frames is None else min(args.frames, ds.num_frames)
    if args.frames is not None and args.frames > ds.num_frames:
        warnings.warn(f"--frames {args.frames}: the stream has only {ds.num_frames} frames; streaming all {ds.num_frames} "
                      "(metrics.json records both: frames_requested and frames)")
    created = not os.path.exists(out)
    if ctl.warmup or ctl.alignment_check:
        sys.stderr.write("codgs-warp: loading the Warp kernels (compiled on a first run, then cached) and checking the keyframe "
                         "against frame 0 of the train cameras\n")
    ctl.prepare()  # warnings (a failed alignment check) come before the progress bar, not inside it
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise OSError(f"{out}: cannot create the output folder (--out): {e.strerror or e}") from None
    videos = {}
    if not args.no_video:
        os.makedirs(os.path.join(out, "videos"), exist_ok=True)
        videos = {c: SideBySideVideo(os.path.join(out, "videos", f"{cam}.mp4"), fps=ds.fps or 30) for c, cam in enumerate(ds.test.names)}
    if args.save_gaussians:
        os.makedirs(os.path.join(out, "gaussians"), exist_ok=True)
    complete = False
    metrics = None
    try:
        with tqdm(total=total, desc="stream", unit="frame", file=sys.stderr, disable=None) as bar:
            for fr in ctl.stream(total):
                codec = fr.methods["codec"]
                for c, v in videos.items():
                    ref = None if fr.reference is None else fr.reference[c]
                    v.write(codec.render[c], ref, captions=_captions(fr, c, ds.test.names[c]))
                if args.save_gaussians:
                    ply = os.path.join(out, "gaussians", f"{fr.index:06d}.ply")
                    ctl.gaussians.save_ply(ply)
                bar.set_postfix_str(f"{fr.kind} psnr {codec.psnr:.2f} e2e {codec.ms.get('end_to_end', 0):.0f}ms", refresh=False)
                bar.update(1)
                codec.render = None  # written; free the memory
                for m in fr.methods.values():
                    m.render = None
                fr.reference = None
        complete = True
    finally:
        for v in videos.values():
            try:
                v.close()
            except Exception as e:  # noqa: BLE001 - never lose the metrics over a video
                warnings.warn(f"{v.path}: could not finish the video ({e})")
        if ctl.result is not None and ctl.result.frames:
            metrics = ctl.result.to_dict()
            metrics["frames_requested"] = args.frames if args.frames is not None else ds.num_frames
            metrics["frames_available"] = ds.num_frames
            metrics["complete"] = bool(complete and len(ctl.result.frames) == total)
            metrics["preset"] = args.preset
            write_json(metrics, os.path.join(out, "metrics.json"))
            write_frames_csv(metrics, os.path.join(out, "frames.csv"))
            fig = plot_gop(metrics, title=f"{name} — {args.preset}" + ("" if metrics["complete"] else f" (stopped after {len(ctl.result.frames)} of {total} frames)"))
            save_figure(fig, os.path.join(out, "gop_psnr_ssim.png"))
        if metrics is None and created:
            _remove_if_empty(out)  # an error before the first frame leaves no empty output folder
    if metrics is None:
        raise ValueError(f"{ds.root}: no frame could be streamed")
    print(summary_table(metrics))
    print(run_notes(metrics))
    print(f"wrote {out}: metrics.json, frames.csv, gop_psnr_ssim.png" + (", videos/" if videos else "") + (", gaussians/" if args.save_gaussians else ""))
    return 0
