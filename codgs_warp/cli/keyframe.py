"""``codgs-warp keyframe CAPTURE --frame F --out DIR``: fit the keyframe of frame F from the capture's own videos.

Decodes frame F of every train camera, fits 3D Gaussians to the pictures (Adam on L1 + 0.2 D-SSIM, densification,
:mod:`codgs_warp.fitting`), and writes into ``DIR``:

* ``%06d.ply`` (frame F): an INRIA 3DGS PLY; ``run CAPTURE --keyframes DIR`` reads the folder as keyframes by frame,
  and other 3DGS viewers and tools read the file;
* ``fit_%06d.json``: the measures (train and held-out PSNR, the capture's own keyframe's where it has one), the
  settings and the loss curve.

It prints the train PSNR and the held-out PSNR (per test camera, and that of the capture's keyframe of the frame where
there is one to compare with).
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import sys

from .._warp import get_device
from ..fitting import FIT_PRESETS
from ..io import detect_layout, open_dataset
from .options import check_exists, check_out_parent

__all__ = ["register"]


def register(subparsers) -> None:
    """Add ``keyframe``: the capture, the frame and the output folder, the fit's settings, the device."""
    p = subparsers.add_parser(
        "keyframe",
        help="fit the 3DGS keyframe of a frame from the capture's own videos (no external trainer)",
        description="Decode frame F of every train camera of CAPTURE (any layout: COLMAP capture, "
        "PanopticSports, N3DV, "
        "synthetic), fit 3D Gaussians to the pictures, write DIR/%06d.ply (an INRIA PLY that run --keyframes DIR "
        "reads; frame 0 as DIR/000000.ply) and DIR/fit_%06d.json, print the train and held-out PSNR and the run "
        "command that streams with the folder.",
    )
    p.add_argument("capture", help="dataset folder")
    p.add_argument("--frame", type=int, default=0, help="the frame to fit (default 0, the first I-frame)")
    p.add_argument("--out", required=True, help="output folder (created; its parent must exist)")
    p.add_argument(
        "--iterations", type=int, default=None, help="Adam steps, each over every train camera (default: the preset's)"
    )
    p.add_argument(
        "--preset",
        default="fast",
        choices=sorted(FIT_PRESETS),
        help="fit settings: fast (2000 iterations, degree-1 SH; default), 3dgs (the paper's 30k), refit (lower rates)",
    )
    p.add_argument(
        "--test-cameras",
        default=None,
        metavar="NAMES",
        help="held-out cameras, comma-separated names or indices (COLMAP and N3DV layouts; default: the layout's)",
    )
    p.add_argument(
        "--init",
        default="auto",
        choices=["auto", "points", "random"],
        help="initial Gaussians: the COLMAP points3D where the capture has them, else a random cloud in the cameras' "
        "common frustum (auto, default); points (refuse a capture without); random",
    )
    p.add_argument(
        "--random-points",
        type=int,
        default=None,
        metavar="N",
        help="size of the random initial cloud (default: the preset's)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the initialisation and the splits (default 0)")
    p.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    p.add_argument(
        "--layout", default=None, choices=["synthetic", "panoptic", "n3dv", "colmap"], help="force the dataset layout"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_keyframe)


def _keyframe(args) -> int:
    """``codgs-warp keyframe``: check the options, open the capture, fit the frame, write the PLY and its JSON, print
    the PSNRs and the ``run`` command that streams with the folder."""
    from ..keyframes_fit import fit_capture_keyframe  # deferred: keeps `codgs-warp --help` fast

    device = get_device(args.device)
    out = _check_args(args)
    layout = args.layout or detect_layout(args.capture)
    ds = open_dataset(args.capture, layout=layout, **_dataset_options(args, layout))
    ds.check_frame(args.frame)  # before any decoding: "frame F outside 0..T-1", naming the capture
    report = fit_capture_keyframe(
        ds,
        args.frame,
        iterations=args.iterations,
        config=args.preset,
        device=device,
        seed=args.seed,
        init=args.init,
        random_points=args.random_points,
        progress=not args.quiet,
        notify=lambda m: print(m, file=sys.stderr),
    )
    ply = _write_outputs(args, out, report, ds, layout, device)
    _print_report(args, ply, report, ds)
    for line in follow_up(args.capture, out, ds, layout):
        print(line)
    return 0


def _check_args(args) -> str:
    """The output folder of ``--out`` after the checks that need no decoding: CAPTURE exists, ``--iterations`` and
    ``--frame`` are in range, ``--out`` is no file and its parent exists."""
    check_exists(args.capture, "CAPTURE")
    if args.iterations is not None and args.iterations < 1:
        raise ValueError(f"--iterations must be >= 1, got {args.iterations}")
    if args.frame < 0:
        raise ValueError(f"--frame must be >= 0, got {args.frame}")
    out = os.fspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"{out}: --out names a file, not a folder")
    check_out_parent(out)
    return out


def _dataset_options(args, layout: str) -> dict:
    """open_dataset options: ``--test-cameras`` (COLMAP and N3DV only) and the decoders' progress bar."""
    opts = {}
    if args.test_cameras is not None:
        if layout not in ("colmap", "n3dv"):
            raise ValueError(
                f"--test-cameras: the {layout} layout fixes its held-out cameras (test_meta.json); the option "
                f"applies to COLMAP "
                "and N3DV captures"
            )
        tokens = [t.strip() for t in args.test_cameras.split(",") if t.strip()]
        if not tokens:
            raise ValueError("--test-cameras: give at least one camera name or index")
        opts["test_cameras"] = tokens
    if layout in ("colmap", "panoptic", "n3dv"):
        opts["progress"] = not args.quiet
    return opts


def _write_outputs(args, out: str, report, ds, layout: str, device) -> str:
    """Write ``%06d.ply`` and ``fit_%06d.json`` (atomically) into ``out``; returns the PLY's path."""
    os.makedirs(out, exist_ok=True)
    ply = os.path.join(out, f"{args.frame:06d}.ply")
    report.gaussians.save_ply(ply)
    info = report.to_dict()
    info.update(
        capture=os.fspath(args.capture),
        layout=layout,
        preset=args.preset,
        seed=args.seed,
        device=str(device),
        train_cameras=list(ds.train.names),
        test_cameras=list(ds.test.names),
        ply=ply,
    )
    tmp = os.path.join(out, f".fit_{args.frame:06d}.json.{os.getpid()}.part")
    with open(tmp, "w") as f:
        json.dump(info, f, indent=1)
    os.replace(tmp, os.path.join(out, f"fit_{args.frame:06d}.json"))
    return ply


def _print_report(args, ply: str, report, ds) -> None:
    """Print what was fitted, the train PSNR and the held-out PSNR (and the capture's own keyframe's)."""
    print(
        f"{ply}: {report.gaussians.count} Gaussians fitted to frame {args.frame} of {ds.train.count} train cameras in "
        f"{report.fit.iterations} iterations ({report.fit.seconds:.1f} s, {report.init})"
    )
    print(f"train PSNR {report.train_psnr:.2f} dB")
    if report.test_psnr:
        per = ", ".join(f"{n} {v:.2f}" for n, v in zip(ds.test.names, report.test_psnr))
        line = f"held-out PSNR {sum(report.test_psnr) / len(report.test_psnr):.2f} dB ({per})"
        if report.true_test_psnr:
            line += f"; the capture's own keyframe: {sum(report.true_test_psnr) / len(report.true_test_psnr):.2f} dB"
        print(line)
    else:
        print("held-out PSNR: - (the capture has no held-out camera with reference pictures)")


def keyframe_frames(folder: str) -> list[int]:
    """The frames of the ``%06d.ply`` keyframes in ``folder``, sorted."""
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    return sorted(int(n[:6]) for n in names if re.fullmatch(r"\d{6}\.ply", n))


def follow_up(capture: str, out: str, ds, layout: str) -> list[str]:
    """The lines that say how to stream with the keyframes in ``out``: the whole ``run`` command (with ``--gop`` from
    the frames fitted so far and the held-out cameras), or what to fit first."""
    frames = keyframe_frames(out)
    cmd = f"codgs-warp run {shlex.quote(os.fspath(capture))} --keyframes {shlex.quote(out)}"
    if layout in ("colmap", "n3dv") and ds.test.count:
        cmd += f" --test-cameras {','.join(ds.test.names)}"
    later = [t for t in frames if t > 0]
    if 0 not in frames:
        return [
            f"{out} has no keyframe of frame 0, where every stream starts: fit it too (codgs-warp keyframe "
            f"{shlex.quote(os.fspath(capture))} --frame 0 --out {shlex.quote(out)}), then stream with the folder"
        ]
    if not later:
        return [
            f"stream with it (one I-frame, frame 0): {cmd}",
            f"with an I-frame every G frames: fit frames G, 2G, ... into {out} as well and add --gop G, or stream "
            f"now with --gop G --refit-keyframes 200 (each later I-frame refits the streamed model)",
        ]
    gop = 0
    for t in later:
        gop = math.gcd(gop, t)
    need = [t for t in range(gop, max(later) + 1, gop) if t not in frames]
    lines = [f"stream with them (an I-frame every {gop} frames): {cmd} --gop {gop}"]
    if need:
        lines.append(
            f"frames {', '.join(map(str, need[:6]))}{' ...' if len(need) > 6 else ''} have no keyframe in {out} yet: "
            "fit them, or add --refit-keyframes 200 to refit the streamed model there"
        )
    elif ds.num_frames > max(later) + gop:
        lines.append(
            f"the stream has {ds.num_frames} frames: I-frames from {max(later) + gop} on need keyframes too (fit them, "
            "or add --refit-keyframes 200)"
        )
    return lines
