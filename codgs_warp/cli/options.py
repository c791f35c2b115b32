"""Options and formatting shared by several subcommands."""

from __future__ import annotations

import difflib
import os

from ..io import LAYOUTS

__all__ = [
    "add_decoder_arguments",
    "add_ray_argument",
    "short_list",
    "check_exists",
    "check_out_parent",
    "nearest_sibling",
]


def add_decoder_arguments(p) -> None:
    """``--threads`` and ``--decode-backend``: the MultiViewReader options of ``run``, ``bench`` and ``view``."""
    p.add_argument("--threads", type=int, default=None, help="decoder threads (or processes)")
    p.add_argument(
        "--decode-backend",
        default="thread",
        choices=["thread", "process"],
        help="decoder backend: threads, or spawned processes (faster on many-core hosts)",
    )


def add_ray_argument(p, where: str) -> None:
    """``--ray [ADDRESS]``: run the units as Ray tasks (codgs_warp.distributed), on a local Ray or the cluster at
    ADDRESS."""
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help=f'{where}: run the units as Ray tasks (pip install "codgs-warp[ray]"): with no ADDRESS a local Ray '
        "(--jobs CPUs, default all), with HOST:PORT the cluster of `ray start --head` there; one CPU per task, one GPU "
        "with --device cuda",
    )


def add_dataset_argument(p) -> None:
    """The positional DATASET folder (optional: ``--demo`` may stand for it), its help naming the layouts of
    ``io.LAYOUTS``."""
    titles = [layout.title for layout in LAYOUTS.values()]
    names = ", ".join(titles[:-1]) + " or " + titles[-1]
    p.add_argument("dataset", nargs="?", help=f"dataset folder ({names} capture layout)")


def add_layout_argument(p) -> None:
    """``--layout``: one of ``io.LAYOUTS`` (default: detected, ``io.detect_layout``)."""
    p.add_argument("--layout", default=None, choices=list(LAYOUTS), help="force the dataset layout (default: detected)")


def short_list(xs, n: int = 8) -> str:
    """``xs`` as a list, cut after ``n`` items with the total count (for frame lists in one line)."""
    xs = list(xs)
    return str(xs) if len(xs) <= n else "[" + ", ".join(map(str, xs[:n])) + f", ... ({len(xs)} total)]"


def nearest_sibling(path: str) -> str | None:
    """The existing entry beside ``path`` (in its parent folder) whose name is closest to ``path``'s, written as the
    user wrote the path (their parent, the sibling's name, a trailing slash when it is a folder); None when the
    parent does not exist or nothing there is close."""
    p = os.fspath(path)
    parent, name = os.path.split(p.rstrip("/" + os.sep) or p)
    try:
        entries = [e for e in os.listdir(parent or ".") if not e.startswith(".")]
    except OSError:
        return None
    close = difflib.get_close_matches(name, entries, n=1, cutoff=0.6)
    if not close:
        return None
    out = os.path.join(parent, close[0]) if parent else close[0]
    if os.path.isdir(out):
        out += "/"
    return out


def _missing(path: str, what: str | None) -> str:
    """``PATH: no such file or directory`` (with the option it came from, and the nearest sibling as a hint)."""
    p = os.fspath(path)
    hint = nearest_sibling(p)
    msg = f"{p}: no such file or directory"
    if what:
        msg += f" ({what})"
    if hint is not None:
        msg += f"; did you mean {hint}?"
    else:
        parent = os.path.dirname(os.path.abspath(p))
        while parent and not os.path.isdir(parent):
            parent = os.path.dirname(parent)
        if parent and os.path.abspath(p) != parent and not os.path.isdir(os.path.dirname(os.path.abspath(p))):
            msg += f"; the nearest existing folder is {parent}"
    return msg


def check_exists(path, what: str | None = None) -> str:
    """``path`` unchanged when it exists, else ``FileNotFoundError`` with one line naming the path as typed:
    ``PATH: no such file or directory (WHAT); did you mean SIBLING?``."""
    if path is None:
        return path
    if not os.path.exists(os.fspath(path)):
        raise FileNotFoundError(_missing(path, what))
    return path


def check_out_parent(out) -> None:
    """``--out``: the folder may be new, but its parent must exist (a mistyped parent is not silently created)."""
    if out is None:
        return
    o = os.fspath(out).rstrip("/" + os.sep) or os.fspath(out)
    parent = os.path.dirname(o)
    if parent and not os.path.isdir(parent):
        raise FileNotFoundError(
            _missing(parent, f"the parent folder of --out {os.fspath(out)}; the run creates only the last folder")
        )
