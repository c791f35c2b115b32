"""``codgs-warp synth OUT --preset NAME --frames N [--layout synthetic|colmap|panoptic|n3dv]``: write a synthetic
dataset folder, or export the scene in a layout users bring (:mod:`codgs_warp.synth.export`)."""

from __future__ import annotations

import time

from ..synth.presets import PRESETS

__all__ = ["register", "EXPORT_GOP"]

EXPORT_GOP = 15
"""The I-frame period of the capture-layout exports by default: half a second at 30 fps. The update's drift grows
over a GOP (the tables of docs/RESULTS.md: 1 I-frame + 15 P-frames), and every I-frame needs a keyframe trained on
it."""


def register(subparsers) -> None:
    """Add ``synth``: the output folder, the scene and its capture, the layout written."""
    p = subparsers.add_parser(
        "synth",
        help="write a synthetic dynamic multi-view dataset with ground truth",
        description="Render and encode a procedural dynamic scene (static set, rigid objects, an articulated figure, "
        "a waving flag, an object entering mid-sequence) for every camera of a preset rig: PanopticSports "
        "calibration, one low-delay H.264 mp4 per camera, keyframe PLYs at the I-frames, ground-truth "
        "states per frame and ground-truth images of the test cameras.",
    )
    p.add_argument("out", help="output folder")
    _add_scene_arguments(p)
    _add_layout_arguments(p)
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _add_scene_arguments(p) -> None:
    """What is synthesized and how it is captured: the preset, frames, GOP, seed, device, encoder, images, noise."""
    p.add_argument(
        "--preset",
        default="tiny",
        choices=sorted(PRESETS),
        help="scene and rig: "
        + "; ".join(
            f"{k}: {v.num_cameras} cameras {v.width}x{v.height}, ~{v.num_gaussians} Gaussians"
            for k, v in PRESETS.items()
        ),
    )
    p.add_argument("--frames", type=int, required=True, help="number of frames")
    p.add_argument(
        "--gop",
        type=int,
        default=None,
        help=f"I-frame interval; a keyframe is written for every I-frame (default: {EXPORT_GOP} for --layout colmap, "
        "panoptic and n3dv, a realistic GOP for streaming a capture; only frame 0 for the synthetic layout)",
    )
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--device", default=None, help="Warp device for rendering (default: cuda:0 if present, else cpu)")
    p.add_argument("--crf", type=float, default=20, help="x264 constant rate factor (default 20)")
    p.add_argument("--x264-preset", default="veryfast", help="x264 preset (default veryfast)")
    p.add_argument("--images", action="store_true", help="also write every camera's frames as ims/<cam>/%%06d.jpg")
    p.add_argument(
        "--noise",
        type=float,
        default=1.0,
        help="sensor noise of the captured frames, std in 8-bit levels (default 1; 0: noise-free)",
    )


def _add_layout_arguments(p) -> None:
    """The folder layout written (``--layout``) and the COLMAP export's model format and camera model."""
    p.add_argument(
        "--layout",
        default="synthetic",
        choices=["synthetic", "colmap", "panoptic", "n3dv"],
        help="synthetic (default: the dataset with ground truth) or an export as users have their data: a COLMAP "
        "capture, a PanopticSports folder or an N3DV folder, each with the keyframe of frame 0 as a trainer "
        "leaves it in OUT/model (INRIA output folder, or params.npz for panoptic)",
    )
    p.add_argument(
        "--colmap-format",
        default="bin",
        choices=["bin", "txt"],
        help="--layout colmap: binary or text model (default bin)",
    )
    p.add_argument(
        "--camera-model",
        default="PINHOLE",
        choices=["PINHOLE", "SIMPLE_PINHOLE"],
        help="--layout colmap: COLMAP camera model (default PINHOLE)",
    )


def _run(args) -> int:
    """``codgs-warp synth``: write the synthetic dataset, or the export in a capture layout; print what was written."""
    from ..synth.dataset import write_dataset  # deferred: keeps `codgs-warp --help` fast
    from ..synth.export import export_layout  # deferred: keeps `codgs-warp --help` fast

    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    if args.gop is not None and args.gop < 1:
        raise ValueError(f"--gop must be >= 1, got {args.gop}")
    t0 = time.perf_counter()
    if args.layout != "synthetic":
        gop = EXPORT_GOP if args.gop is None else args.gop
        summary = export_layout(
            args.out,
            layout=args.layout,
            preset=args.preset,
            frames=args.frames,
            gop=gop,
            seed=args.seed,
            device=args.device,
            crf=args.crf,
            x264_preset=args.x264_preset,
            noise=args.noise,
            colmap_format=args.colmap_format,
            camera_model=args.camera_model,
            overwrite=args.overwrite,
            progress=not args.quiet,
        )
        n = len(summary.get("i_frames") or [0])
        what = (
            f"keyframes of its {n} I-frames (one every {gop} frames) in {summary['keyframes']}"
            if n > 1
            else f"keyframe of frame 0 in {summary['keyframes']}"
        )
        print(
            f"{args.out}: {args.frames} frames of '{args.preset}' as a {args.layout} capture in "
            f"{time.perf_counter() - t0:.1f} s; {what}; stream it with:\n  {summary['command']}"
        )
        return 0
    out = write_dataset(
        args.out,
        preset=args.preset,
        frames=args.frames,
        gop=args.gop,
        seed=args.seed,
        device=args.device,
        crf=args.crf,
        x264_preset=args.x264_preset,
        images=args.images,
        noise=args.noise,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(f"{out}: {args.frames} frames of '{args.preset}' in {time.perf_counter() - t0:.1f} s")
    return 0
