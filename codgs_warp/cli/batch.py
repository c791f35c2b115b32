"""``codgs-warp batch CAPTURE... --preset P``: stream many captures with one preset, each into its own output folder,
on a local pool (``--jobs N``) or as Ray tasks (``--ray [ADDRESS]``); a summary table at the end
(:func:`codgs_warp.distributed.run_batch`)."""

from __future__ import annotations

import os

from ..baselines import check_baselines
from ..config import UpdateConfig
from .options import add_decoder_arguments, add_ray_argument, check_exists, check_out_parent

__all__ = ["register", "batch_command"]


def register(subparsers) -> None:
    """Add ``batch``: the captures, the preset, the output folder, the baselines, the device, the pool or Ray."""
    p = subparsers.add_parser(
        "batch",
        help="stream many captures with one preset, each into its own folder (local processes or Ray)",
        description="Stream every CAPTURE with --preset, each into <--out>/<capture>-<preset>/ (metrics.json, "
        "frames.csv, gop_psnr_ssim.png, as `run --no-video` writes them), one line per finished capture and a summary "
        "table at the end; <--out>/batch.json gathers the rows and names the captures that failed. A rerun skips the "
        "captures already streamed at this commit.",
    )
    p.add_argument("captures", nargs="+", metavar="CAPTURE", help="dataset folders (any layout `run` reads)")
    p.add_argument(
        "--preset", default="medium", help="update preset, or a variant of one (PRESET:knob=value;...; default medium)"
    )
    p.add_argument("--out", default="runs/batch", help="folder of the captures' output folders (default runs/batch)")
    p.add_argument("--frames", type=int, default=None, help="stream only the first N frames of each capture")
    p.add_argument(
        "--baselines",
        default="static",
        help="comma list of baselines run beside the update, or 'none' (default static; the oracle only where there "
        "is ground truth)",
    )
    p.add_argument("--device", default=None, help="Warp device, e.g. cuda:0 or cpu (default: CUDA when present)")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="captures streamed at once (default 1)")
    add_ray_argument(p, "the captures")
    add_decoder_arguments(p)
    p.set_defaults(func=batch_command)


def batch_command(args) -> int:
    """Check the arguments (every capture must exist), run the batch, print the table; exit 1 when a capture failed."""
    from ..distributed import format_batch_table, run_batch  # deferred: keeps `codgs-warp --help` fast

    for c in args.captures:
        check_exists(c, "CAPTURE")
    try:
        UpdateConfig.from_spec(args.preset)
    except ValueError as e:
        raise ValueError(f"--preset: {e}") from None
    if args.frames is not None and args.frames <= 0:
        raise ValueError(f"--frames must be positive, got {args.frames}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be a positive integer, got {args.jobs}")
    text = (args.baselines or "").strip().lower()
    baselines = [] if text in ("", "none") else list(check_baselines(args.baselines.split(","), where="--baselines"))
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"{args.out}: --out names a file, not a folder")
    if args.out != "runs/batch":  # a parent typed by the user must exist; the default's is created
        check_out_parent(args.out)
    out = run_batch(
        args.captures,
        preset=args.preset,
        out_root=args.out,
        device=args.device,
        frames=args.frames,
        baselines=baselines,
        threads=args.threads,
        decode_backend=args.decode_backend,
        ray=args.ray,
        jobs=args.jobs if args.ray is None or args.jobs > 1 else None,
    )
    print(format_batch_table(out))
    print(f"wrote {out['json']}")
    return 1 if out["missing"] else 0
