"""The size of the code and the reach of the tests into it, counted from the source.

The motion update is meant to grow by additions (a stage, a strategy, a knob) rather than by surgery, so its modules
keep small units: no class over 400 lines, no function over 100, at most five over 60. For the rest of the library the
counts are ceilings that may only go down (lower them here when a refactoring does). Tests and benchmarks read the
library through its public names only: no ``obj._private`` attribute of anything but their own ``self``.

Lines are counted from a definition's first line (its decorators excluded) to its last, docstring included.
"""

from __future__ import annotations

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

UPDATE_MODULES = (
    "codgs_warp/motion.py",
    "codgs_warp/update_state.py",
    "codgs_warp/update_strategies.py",
    "codgs_warp/update_stages.py",
    "codgs_warp/config.py",
    "codgs_warp/stages.py",
    "codgs_warp/baselines.py",
)
"""The modules of the motion update and its configuration, held to the limits below."""

CLASS_LINES, FUNCTION_LINES, LONG_FUNCTION_LINES, LONG_FUNCTIONS = 400, 100, 60, 5
"""No class over 400 lines, no function over 100, at most five functions over 60 (in :data:`UPDATE_MODULES`)."""

LIBRARY_CEILINGS = {"functions_over_100": 12, "functions_over_60": 60, "classes_over_400": 4}
"""The whole library's counts (codgs_warp/ and kernels/) when the update met its limits: they may only go down. The
differentiable rasterizer and fitter (issue 23), written beside the refactoring and merged after it, added 3 functions
over 100 lines and 8 over 60 (the kernel factories of kernels/raster_grad.py and kernels/fit_loss.py with their
projection and compositing backward kernels, fitting.fit, keyframes_fit.fit_capture_keyframe, cli/keyframe._keyframe):
the ceilings count them until they are split. Formatting the photometric refinement's files (left unformatted while
that work was in flight) put three of kernels/photo.py's kernels over 60 lines (accumulate_photo_normals,
solve_photo_step, accumulate_photo_costs) while PhotometricRefiner.set_keyframe and refine were split below it: +1."""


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


@pytest.mark.parametrize("module", UPDATE_MODULES)
def test_update_modules_keep_small_units(module):
    sizes = definition_sizes(_read(os.path.join(ROOT, module)))
    big_classes = [(n, k) for kind, n, k in sizes if kind == "class" and k > CLASS_LINES]
    big_functions = [(n, k) for kind, n, k in sizes if kind == "function" and k > FUNCTION_LINES]
    assert not big_classes, f"{module}: classes over {CLASS_LINES} lines: {big_classes}"
    assert not big_functions, f"{module}: functions over {FUNCTION_LINES} lines: {big_functions}"


def test_update_modules_have_at_most_five_long_functions():
    long = [
        (m, n, k)
        for m in UPDATE_MODULES
        for kind, n, k in definition_sizes(_read(os.path.join(ROOT, m)))
        if kind == "function" and k > LONG_FUNCTION_LINES
    ]
    assert len(long) <= LONG_FUNCTIONS, f"functions over {LONG_FUNCTION_LINES} lines: {long}"


def test_library_counts_stay_under_their_ceilings():
    sizes = [s for p in _python_files("codgs_warp") for s in definition_sizes(_read(p))]
    counts = {
        "functions_over_100": sum(1 for kind, _, k in sizes if kind == "function" and k > 100),
        "functions_over_60": sum(1 for kind, _, k in sizes if kind == "function" and k > 60),
        "classes_over_400": sum(1 for kind, _, k in sizes if kind == "class" and k > 400),
    }
    over = {k: (v, LIBRARY_CEILINGS[k]) for k, v in counts.items() if v > LIBRARY_CEILINGS[k]}
    assert not over, f"counts above their ceilings (count, ceiling): {over}"


def test_tests_and_benchmarks_touch_no_private_attribute():
    found = [
        f"{os.path.relpath(p, ROOT)}:{line} {expr}"
        for p in _python_files("tests", "benchmarks")
        for line, expr in private_accesses(_read(p))
    ]
    assert not found, "\n".join(found)
