"""The size of the code and the reach of the tests into it, counted from the source.

The library is meant to grow by additions (a stage, a strategy, a knob) rather than by surgery, so it keeps small
units: no class over 400 lines and no function over 100 anywhere (but two named kernel factories), at most five
functions over 60 in the motion update's modules, and a ceiling on the whole library's functions over 60 that may
only go down. Nothing reads an ``obj._private`` attribute of anything but its own ``self``: not the library, not the
tests, not the benchmarks.

Lines are counted from a definition's first line (its decorators excluded) to its last, docstring included.
"""

from __future__ import annotations

import ast
import os
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

UPDATE_MODULES = (
    "codgs_warp/motion.py",
    "codgs_warp/update_state.py",
    "codgs_warp/update_strategies.py",
    "codgs_warp/update_stages.py",
    "codgs_warp/photo.py",
    "codgs_warp/track.py",
    "codgs_warp/config.py",
    "codgs_warp/stages.py",
    "codgs_warp/baselines.py",
)
"""The modules of the motion update, its photometric stages and its configuration: at most five functions over 60
lines among them."""

CLASS_LINES, FUNCTION_LINES, LONG_FUNCTION_LINES, LONG_FUNCTIONS = 400, 100, 60, 5
"""No class over 400 lines and no function over 100 anywhere in the library (but :data:`LONG_FACTORIES`); at most
five functions over 60 in :data:`UPDATE_MODULES`."""

LONG_FACTORIES = {
    ("codgs_warp/kernels/raster_grad.py", "_build"),
    ("codgs_warp/kernels/fit_loss.py", "_build"),
}
"""Functions allowed over 100 lines: kernel factories, which must define each scalar type's kernels and their
``@wp.func`` steps in one closure of their own (the differentiable rasterizer, the fitting loss)."""

LIBRARY_CEILINGS = {"functions_over_60": 4}
"""The whole library's count of functions over 60 lines (codgs_warp/, its kernels included), which may only go down
(lower it here when a refactoring does). Issue 33 brought it from 59 to 4: the two kernel factories of
:data:`LONG_FACTORIES` and the tile compositor of kernels/raster.py with its factory (every lane must reach every
tile operation, so its loop stays in one kernel body)."""


def _python_files(*folders: str) -> list[str]:
    out = []
    for folder in folders:
        for here, _, names in os.walk(os.path.join(ROOT, folder)):
            out += [os.path.join(here, n) for n in names if n.endswith(".py")]
    return sorted(out)


def definition_sizes(source: str) -> list[tuple[str, str, int]]:
    """(kind "class" | "function", name, lines) of every class and function (methods and nested ones too)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ClassDef):
            out.append(("class", node.name, node.end_lineno - node.lineno + 1))
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            out.append(("function", node.name, node.end_lineno - node.lineno + 1))
    return out


def private_accesses(source: str) -> list[tuple[int, str]]:
    """(line, expression) of every attribute access ``x._name`` (not a dunder) where ``x`` is not ``self`` / ``cls``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                continue
            out.append((node.lineno, ast.unparse(node)))
    return out


def _read(path: str) -> str:
    with open(path, encoding="utf-8") as f:
        return f.read()


def test_the_counters_see_what_they_count():
    # pins the counting itself: a 101-line function, a nested one, a class; private reads of another object are seen,
    # the object's own (self, cls) and dunders are not
    body = "".join(f"        x{i} = {i}\n" for i in range(100))
    src = f"class A:\n    def f(self):\n{body}        return self._y\n"
    sizes = definition_sizes(src)
    assert ("class", "A", 103) in sizes and ("function", "f", 102) in sizes
    assert private_accesses("a._b\nself._c\ncls._d\na.__e\nx.y._z\n") == [(1, "a._b"), (5, "x.y._z")]


def _library() -> list[str]:
    return _python_files("codgs_warp")


def test_no_class_over_400_lines_and_no_function_over_100_in_the_library():
    big, factories = [], set()
    for p in _library():
        rel = os.path.relpath(p, ROOT)
        for kind, n, k in definition_sizes(_read(p)):
            if kind == "class" and k > CLASS_LINES:
                big.append(f"{rel}: class {n} {k} lines")
            elif kind == "function" and k > FUNCTION_LINES:
                if (rel, n) in LONG_FACTORIES:
                    factories.add((rel, n))
                else:
                    big.append(f"{rel}: function {n} {k} lines")
    assert not big, "\n".join(big)
    assert factories <= LONG_FACTORIES  # the allowed ones are named, not a count that hides a new one


def test_update_modules_have_at_most_five_long_functions():
    long = [
        (m, n, k)
        for m in UPDATE_MODULES
        for kind, n, k in definition_sizes(_read(os.path.join(ROOT, m)))
        if kind == "function" and k > LONG_FUNCTION_LINES
    ]
    assert len(long) <= LONG_FUNCTIONS, f"functions over {LONG_FUNCTION_LINES} lines: {long}"


def test_library_long_functions_stay_under_their_ceiling():
    long = [
        f"{os.path.relpath(p, ROOT)}: {n} {k}"
        for p in _library()
        for kind, n, k in definition_sizes(_read(p))
        if kind == "function" and k > LONG_FUNCTION_LINES
    ]
    ceiling = LIBRARY_CEILINGS["functions_over_60"]
    assert len(long) <= ceiling, f"{len(long)} functions over {LONG_FUNCTION_LINES} lines (ceiling {ceiling}):\n" + (
        "\n".join(long)
    )


def test_the_library_reads_no_private_attribute_of_another_object():
    """A class's private fields are its own: a launcher or another class takes declared groups and public names
    (issue 33 took 73 such reads out of the update's launchers and the tracker)."""
    found = [
        f"{os.path.relpath(p, ROOT)}:{line} {expr}" for p in _library() for line, expr in private_accesses(_read(p))
    ]
    assert not found, "\n".join(found)


def test_tests_and_benchmarks_touch_no_private_attribute():
    found = [
        f"{os.path.relpath(p, ROOT)}:{line} {expr}"
        for p in _python_files("tests", "benchmarks")
        for line, expr in private_accesses(_read(p))
    ]
    assert not found, "\n".join(found)


TRACKED_LIMIT_BYTES = 10 * 1024 * 1024
"""The tracked tree's ceiling: data is generated, videos are not committed, result JSON is written compactly."""


def test_the_tracked_tree_stays_under_ten_mib():
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    paths = [p for p in out.decode().split("\0") if p]
    total = sum(os.path.getsize(os.path.join(ROOT, p)) for p in paths if os.path.isfile(os.path.join(ROOT, p)))
    big = sorted(
        paths, key=lambda p: -os.path.getsize(os.path.join(ROOT, p)) if os.path.isfile(os.path.join(ROOT, p)) else 0
    )[:5]
    assert total <= TRACKED_LIMIT_BYTES, f"the tracked tree is {total / 2**20:.2f} MiB (> 10 MiB); largest: {big}"
