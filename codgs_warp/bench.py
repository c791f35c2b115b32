"""``python -m codgs_warp.bench``: the entry point of ``codgs-warp bench`` kept for the README's and users' command.

The benchmark itself is :mod:`codgs_warp.benchmark` (the library's runner) and its command line
:mod:`codgs_warp.cli.bench`; this module only forwards its arguments there.
"""

from __future__ import annotations

import sys

from .cli import main as cli_main

__all__ = ["main"]


def main(argv=None) -> int:
    """``codgs-warp bench ARGV`` (default: this process's arguments)."""
    return cli_main(["bench", *(sys.argv[1:] if argv is None else list(argv))])


if __name__ == "__main__":
    sys.exit(main())
