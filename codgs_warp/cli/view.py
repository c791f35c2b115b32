"""``codgs-warp view``: watch the live free-viewpoint video in a browser (needs the ``view`` extra: viser)."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import warnings

from ..config import PRESETS
from ..io import open_dataset, user_cache_dir
from .options import add_dataset_argument, add_decoder_arguments, add_layout_argument, check_exists

__all__ = ["register", "view_command", "require_viser"]

DEFAULT_HISTORY_MB = 1024


def require_viser():
    """Import viser, or raise a one-line RuntimeError that says how to install the viewer."""
    try:
        import viser  # optional dependency (the ``view`` extra)
    except ImportError:
        raise RuntimeError(
            'view: the browser viewer needs viser; install it with  pip install -e ".[view]"  (or pip install '
            '"codgs-warp[view]")'
        ) from None
    return viser


def register(subparsers) -> None:
    """Add ``view``: the dataset, the preset and device, the server's address, the playback, the decoders."""
    p = subparsers.add_parser(
        "view",
        help="watch the stream in a browser from any viewpoint (viser page: orbit, timeline, overlays)",
        description="Stream a dataset through the CoDGS update and serve a browser viewer: the novel view is rendered "
        "at the browser camera's pose by our rasterizer and sent as an image; play/pause/step, a frame slider over the "
        "frames already streamed, the rig as frustums, side by side with the static keyframe or a held-out reference, "
        "overlays of the P-frame's motion vectors, correspondences and voxel motion field, and a panel of timings and "
        "PSNR/SSIM. Ctrl-C (or SIGTERM) stops it; closing the browser does not.",
    )
    add_dataset_argument(p)
    p.add_argument(
        "--demo", action="store_true", help="the built-in tiny synthetic scene (synthesised into the cache once)"
    )
    add_layout_argument(p)
    p.add_argument(
        "--preset",
        default="medium",
        choices=list(PRESETS),
        help="update preset (default medium; the page can change it)",
    )
    p.add_argument("--device", default=None, help="Warp device, e.g. cuda:0 or cpu (default: CUDA when present)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to serve on (default 127.0.0.1: this machine only; 0.0.0.0 for every interface)",
    )
    p.add_argument(
        "--port", type=int, default=8080, help="TCP port (default 8080; 0 picks a free one); a taken port is an error"
    )
    p.add_argument("--keyframes", default=None, help="folder of keyframe PLYs %%06d.ply (overrides the dataset's)")
    p.add_argument("--frames", type=int, default=None, help="stream only the first N frames")
    p.add_argument(
        "--history-mb",
        type=float,
        default=DEFAULT_HISTORY_MB,
        help=f"memory for the frames kept for the frame slider, MiB (default {DEFAULT_HISTORY_MB}): 28 bytes per "
        "Gaussian and frame (means, quaternions) plus one full copy of each keyframe held and the frame's "
        "overlays; the oldest frames are dropped first (they are streamed again when revisited)",
    )
    p.add_argument(
        "--max-size",
        type=int,
        default=None,
        help="longest side of a full-resolution render, px (default 1280 on CUDA, 512 on the CPU device)",
    )
    p.add_argument("--speed", type=float, default=1.0, help="playback speed, x the dataset's frame rate (default 1)")
    p.add_argument("--paused", action="store_true", help="start paused on the first frame")
    p.add_argument("--no-loop", action="store_true", help="stop at the last frame instead of starting again")
    p.add_argument(
        "--propagate", action="store_true", help="at an I-frame without keyframe keep propagating instead of stopping"
    )
    p.add_argument(
        "--force", action="store_true", help="stream even when the keyframe fails the alignment check (as run --force)"
    )
    add_decoder_arguments(p)
    p.set_defaults(func=view_command)


def view_command(args) -> int:
    """``codgs-warp view``: check the options, open the dataset, start the player and the server, serve until Ctrl-C
    or SIGTERM, then stop everything in order."""
    require_viser()
    from ..viewer.app import ViewerServer, check_port_free  # deferred: viser is optional; keeps `--help` fast
    from ..viewer.player import StreamPlayer  # deferred: keeps `codgs-warp --help` fast

    check_port_free(args.host, args.port)  # before any work: a second server on a taken port stops here
    # a tab that closes while its frame is in flight: viser warns that the frame went nowhere, which is expected
    warnings.filterwarnings("ignore", message="Queued a .* on a closed connection")
    path = _dataset_path(args)
    _check_args(args)
    ds = open_dataset(path, layout=args.layout)
    player = server = None
    try:
        player = StreamPlayer(
            ds,
            args.preset,
            device=args.device,
            keyframes=args.keyframes,
            frames=args.frames,
            history_mb=args.history_mb,
            speed=args.speed,
            loop=not args.no_loop,
            playing=not args.paused,
            threads=args.threads,
            decode_backend=args.decode_backend,
            on_missing_keyframe="propagate" if args.propagate else "error",
            on_misalignment="warn" if args.force else "error",
        )
        max_size = args.max_size if args.max_size is not None else (1280 if player.device.is_cuda else 512)
        server = ViewerServer(player, host=args.host, port=args.port, max_size=max_size)
        player.start()
        _serve(args, ds, player, server)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (raised as a KeyboardInterrupt subclass by the CLI)
        how = "terminated" if type(e).__name__ == "Terminated" else "interrupted"
        sys.stderr.write(f"codgs-warp: view: {how}, stopping (a render in flight finishes first)\n")
        left = _shutdown(server, player)
        if left:
            sys.stderr.write(f"codgs-warp: warning: view: {', '.join(left)} did not stop in time\n")
        sys.stderr.write(f"codgs-warp: view: {how}, server stopped\n")
        return 0
    finally:
        _shutdown(server, player)


def _dataset_path(args) -> str:
    """The DATASET argument, or the demo scene (synthesised into the cache once) with ``--demo``."""
    if args.demo:
        if args.dataset:
            raise ValueError("view: give a DATASET or --demo, not both")
        from ..synth.cache import DEMO_NAME, demo_dataset  # deferred: keeps `codgs-warp --help` fast

        sys.stderr.write(f"codgs-warp: demo scene in {os.path.join(user_cache_dir(), DEMO_NAME)}\n")
        return demo_dataset(device=args.device)
    if args.dataset:
        return check_exists(args.dataset)
    raise ValueError("view: give a DATASET folder or --demo")


def _check_args(args) -> None:
    """``--frames`` and ``--speed`` positive, the ``--keyframes`` folder there: before the dataset is opened."""
    if args.frames is not None and args.frames <= 0:
        raise ValueError(f"--frames must be positive, got {args.frames}")
    if not args.speed > 0:
        raise ValueError(f"--speed must be positive, got {args.speed}")
    check_exists(args.keyframes, "--keyframes")


def _serve(args, ds, player, server) -> None:
    """Print the viewer's address, then wait (the player and the server work on their own threads) until Ctrl-C or
    SIGTERM raises."""
    where = "this machine only" if args.host in ("127.0.0.1", "localhost", "::1") else f"listening on {args.host}"
    print(
        f"codgs-warp view: {server.url}  ({where}; {ds.num_frames} frames, preset {args.preset}, "
        f"device {player.device}; Ctrl-C stops)",
        flush=True,
    )
    while True:
        time.sleep(0.25)


def _shutdown(server, player) -> list[str]:
    """Stop in order, each waited for: the render threads and the panel, the server, then the stream (its decoders);
    a second Ctrl-C or SIGTERM meanwhile is ignored, so the shutdown is not cut short (that left a render thread
    running into the interpreter's exit, which aborted the process). Returns the threads still alive."""
    left: list[str] = []
    saved = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            saved[sig] = signal.signal(sig, signal.SIG_IGN)
    try:
        if server is not None:
            left += server.stop()
        if player is not None:
            left += player.stop()
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    return left
