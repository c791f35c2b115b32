"""The ``codgs-warp`` command: subcommands registered by the modules that implement them."""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import warnings

# (subcommand module, which exposes register(subparsers))
_SUBCOMMANDS = [
    "codgs_warp.synth.cli",  # synth
    "codgs_warp.stream_cli",  # run
    "codgs_warp.bench",  # bench
    "codgs_warp.codec.cli",  # encode, mvs
    "codgs_warp.render_cli",  # render
    "codgs_warp.viewer.cli",  # view
]


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="codgs-warp", description="Codec-driven 3D Gaussian Splatting streaming (CoDGS) on Warp.")
    parser.add_argument("--version", action="version", version=f"codgs-warp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _SUBCOMMANDS:
        importlib.import_module(mod).register(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that a command's clean-up (writing what was computed) runs."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _warning_line(message, category, filename, lineno, file=None, line=None):
    sys.stderr.write(f"codgs-warp: warning: {message}\n")


def main(argv=None) -> int:
    if os.environ.get("CODGS_WARP_VERBOSE", "0") != "1":
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING  # before any module initialises Warp: no banner on the command line
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if os.environ.get("CODGS_WARP_DEBUG") == "1":
        return int(args.func(args) or 0)
    warnings.showwarning = _warning_line
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (called from library code): leave the handler alone
        pass
    try:
        return int(args.func(args) or 0)
    except Terminated:
        sys.stderr.write("codgs-warp: terminated (outputs of the frames done were kept)\n")
        return 143
    except KeyboardInterrupt:
        sys.stderr.write("codgs-warp: interrupted\n")
        return 130
    except (ValueError, OSError, RuntimeError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        sys.stderr.write(f"codgs-warp: error: {msg}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
