"""Options and formatting shared by several subcommands."""

from __future__ import annotations

__all__ = ["add_decoder_arguments", "short_list"]


def add_decoder_arguments(p) -> None:
    """``--threads`` and ``--decode-backend``: the MultiViewReader options of ``run``, ``bench`` and ``view``."""
    p.add_argument("--threads", type=int, default=None, help="decoder threads (or processes)")
    p.add_argument("--decode-backend", default="thread", choices=["thread", "process"],
                   help="decoder backend: threads, or spawned processes (faster on many-core hosts)")


def short_list(xs, n: int = 8) -> str:
    """``xs`` as a list, cut after ``n`` items with the total count (for frame lists in one line)."""
    xs = list(xs)
    return str(xs) if len(xs) <= n else "[" + ", ".join(map(str, xs[:n])) + f", ... ({len(xs)} total)]"
