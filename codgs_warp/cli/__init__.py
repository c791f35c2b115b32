"""The ``codgs-warp`` command line: one module per subcommand, on top of the library.

Each module of this package exposes ``register(subparsers)``, which adds its parser with
``set_defaults(func=callable(args) -> int)``. The package imports the library; nothing in the library imports it
(``tests/test_layering.py`` walks the imports). :func:`main` turns library errors (``ValueError``, ``OSError``,
``RuntimeError``) into one line ``codgs-warp: error: <message>`` and exit status 2, Ctrl-C into 130 and SIGTERM into
143 (after the command's own clean-up has written what it computed).
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import signal
import sys
import warnings

import warp as wp

from .. import __version__

__all__ = ["main", "build_parser", "SUBCOMMANDS", "Terminated", "Parser"]

SUBCOMMANDS = ("synth", "run", "keyframe", "bench", "batch", "encode", "mvs", "render", "view")
"""The subcommands, in the order of the help; each is the module ``codgs_warp.cli.<name>``."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose answer to a value outside an option's choices is two lines, without the usage:
    ``codgs-warp run: error: argument --preset: invalid choice: 'meduim'; did you mean medium?`` and where the
    choices are listed (``--help``); every other error keeps argparse's usage and message."""

    def error(self, message: str):
        m = re.match(
            r"argument (?P<opt>\S+): invalid choice: '(?P<got>[^']*)' \(choose from (?P<choices>.*)\)$", message
        )
        if m is None:
            super().error(message)
        choices = [c.strip().strip("'") for c in m.group("choices").split(",")]
        close = difflib.get_close_matches(m.group("got"), choices, n=1, cutoff=0.5)
        hint = f"; did you mean {close[0]}?" if close else f"; choose from {', '.join(choices)}"
        self.exit(
            2,
            f"{self.prog}: error: argument {m.group('opt')}: invalid choice: {m.group('got')!r}{hint}\n"
            f"({self.prog} --help lists the choices)\n",
        )


def build_parser() -> argparse.ArgumentParser:
    """The ``codgs-warp`` parser: ``--version`` and one subparser per module of :data:`SUBCOMMANDS`, in help order."""
    parser = Parser(prog="codgs-warp", description="Codec-driven 3D Gaussian Splatting streaming (CoDGS) on Warp.")
    parser.add_argument("--version", action="version", version=f"codgs-warp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that a command's clean-up (writing what was computed) runs."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _warning_line(message, category, filename, lineno, file=None, line=None):
    sys.stderr.write(f"codgs-warp: warning: {message}\n")


def main(argv=None) -> int:
    if os.environ.get("CODGS_WARP_VERBOSE", "0") != "1":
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
