"""The package's layers, read from its source: the command line (``codgs_warp.cli``) sits on top and the library
never imports it; the browser viewer is application code the library never imports; no private name
(``_something``) is imported from another module of the package; no two modules import each other, directly or
round a longer circle.

The walk reads every ``import`` statement of every module, those inside functions included (the package imports
lazily), and resolves relative imports against the module's own package.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PACKAGE = os.path.join(ROOT, "codgs_warp")

ENTRY_SHIMS = {"codgs_warp.__main__", "codgs_warp.bench"}
"""Entry points that only forward to the command line (``python -m codgs_warp``, ``python -m codgs_warp.bench``, the
README's commands): they import it and nothing imports them."""


def _modules() -> dict[str, str]:
    """Module name -> file of every module under codgs_warp/ (the kernels among them, in codgs_warp/kernels/)."""
    out = {}
    for folder, _, files in os.walk(PACKAGE):
        for name in files:
            if not name.endswith(".py"):
                continue
            rel = os.path.relpath(os.path.join(folder, name), ROOT)[:-3].split(os.sep)
            if rel[-1] == "__init__":
                rel = rel[:-1]
            out[".".join(rel)] = os.path.join(folder, name)
    return out


def _imports(module: str, path: str) -> list[tuple[int, str, list[str]]]:
    """(line, absolute module imported, names imported from it) for every import statement of the file."""
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), path)
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((node.lineno, target, [a.name for a in node.names]))
    return out


def _in(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


MODULES = _modules()


def test_the_walk_sees_the_whole_package():
    for name in (
        "codgs_warp",
        "codgs_warp.stream",
        "codgs_warp.cli",
        "codgs_warp.cli.run",
        "codgs_warp.viewer.app",
        "codgs_warp.synth.cache",
    ):
        assert name in MODULES
    # a lazy import inside a function is seen too
    assert any(t == "codgs_warp.stream" for _, t, _ in _imports("codgs_warp.cli.run", MODULES["codgs_warp.cli.run"]))


@pytest.mark.parametrize("layer", ["codgs_warp.cli", "codgs_warp.viewer"])
def test_the_library_never_imports_the_layers_on_top(layer):
    """Nothing below the command line imports it; nothing but the command line (and the viewer itself) imports the
    viewer."""
    above = {"codgs_warp.cli": ("codgs_warp.cli",), "codgs_warp.viewer": ("codgs_warp.cli", "codgs_warp.viewer")}[layer]
    bad = []
    for module, path in MODULES.items():
        if module in ENTRY_SHIMS or any(_in(module, a) for a in above):
            continue
        for line, target, names in _imports(module, path):
            hits = [target] if _in(target, layer) else [f"{target}.{n}" for n in names if _in(f"{target}.{n}", layer)]
            bad += [f"{os.path.relpath(path, ROOT)}:{line} imports {h}" for h in hits]
    assert not bad, "\n".join(bad)


def _module_of(name: str) -> str | None:
    """The package module that an imported name lives in (``codgs_warp.io.base.Dataset`` -> ``codgs_warp.io.base``)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _type_checking_lines(path: str) -> set[int]:
    """Lines of the imports under ``if TYPE_CHECKING:``: names for annotations only, never imported at run time."""
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), path)
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            out |= {n.lineno for b in node.body for n in ast.walk(b) if isinstance(n, (ast.Import, ast.ImportFrom))}
    return out


def import_graph(modules: dict[str, str]) -> dict[str, set[str]]:
    """Module -> the package modules it imports at run time (every statement, those inside functions too; not those
    under ``if TYPE_CHECKING:``). The package root is left out as a target: its public names are a lazy map of strings
    (``codgs_warp._PUBLIC``), not imports."""
    graph = {}
    for module, path in modules.items():
        edges = set()
        annotations_only = _type_checking_lines(path)
        for line, target, names in _imports(module, path):
            if line in annotations_only:
                continue
            for t in [f"{target}.{n}" for n in names] or [target]:
                m = _module_of(t) if t.startswith("codgs_warp") else None
                if m and m not in (module, "codgs_warp"):
                    edges.add(m)
        graph[module] = edges
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative): each is an import circle."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_circle_finder_sees_a_circle():
    assert import_circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert import_circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    """No module imports one that imports it back, directly or round a longer circle (imports inside functions
    count: a circle hidden in a function is still a circle)."""
    circles = import_circles(import_graph(MODULES))
    assert not circles, "import circles: " + "; ".join(" <-> ".join(c) for c in circles)


BELOW = {"codgs_warp.io": ("codgs_warp.synth",)}
"""Packages that must not import the named ones above them: the dataset readers (io) sit below the synthetic scenes
(synth), which write datasets through io's layout writers (synth.export, synth.dataset) and cache them
(synth.cache)."""


@pytest.mark.parametrize("lower", sorted(BELOW))
def test_lower_packages_never_import_upwards(lower):
    """io never imports synth, not even inside a function: the arrow runs from synth to io only."""
    bad = []
    for module, path in MODULES.items():
        if not _in(module, lower):
            continue
        for line, target, names in _imports(module, path):
            for upper in BELOW[lower]:
                hits = (
                    [target] if _in(target, upper) else [f"{target}.{n}" for n in names if _in(f"{target}.{n}", upper)]
                )
                bad += [f"{os.path.relpath(path, ROOT)}:{line} imports {h}" for h in hits]
    assert not bad, "\n".join(bad)


def test_the_upward_check_would_see_an_io_to_synth_import(tmp_path):
    """The walk resolves a relative ``from ..synth import x`` inside a function of an io module to codgs_warp.synth
    (what the check above looks for)."""
    f = tmp_path / "mod.py"
    f.write_text("def f():\n    from ..synth.dataset import write_dataset\n    from .. import synth\n")
    targets = [(t, n) for _, t, n in _imports("codgs_warp.io.mod", str(f))]
    assert ("codgs_warp.synth.dataset", ["write_dataset"]) in targets and ("codgs_warp", ["synth"]) in targets
    assert any(_in(f"{t}.{n}", "codgs_warp.synth") for t, ns in targets for n in ns)


def test_no_private_name_crosses_modules():
    """``from codgs_warp.x import _y`` outside x: a name another module needs is public, or its user lives beside it."""
    bad = []
    for module, path in MODULES.items():
        for line, target, names in _imports(module, path):
            if not _in(target, "codgs_warp") or target == module:
                continue
            bad += [
                f"{os.path.relpath(path, ROOT)}:{line} imports {target}.{n}"
                for n in names
                if n.startswith("_") and not n.startswith("__")
            ]
    assert not bad, "\n".join(bad)


def test_entry_shims_only_forward():
    """The shims import nothing of the package but the command line (and the version, for --version)."""
    for module in ENTRY_SHIMS:
        for line, target, _ in _imports(module, MODULES[module]):
            assert not _in(target, "codgs_warp") or _in(target, "codgs_warp.cli"), f"{module}:{line} imports {target}"


def test_building_the_command_line_loads_no_viewer_module():
    """The library's modules load none of the command line or the viewer; building the parser loads no viewer
    module and not viser (the view subcommand imports them when it runs)."""
    code = (
        "import sys, codgs_warp, codgs_warp.stream, codgs_warp.viz, codgs_warp.rendering, codgs_warp.motion, "
        "codgs_warp.benchmark, codgs_warp.io, codgs_warp.synth.cache, codgs_warp.codec, codgs_warp.outputs;lib = [m "
        "for m in sys.modules if m.startswith(('codgs_warp.viewer', 'codgs_warp.cli'))];import codgs_warp.cli; "
        "codgs_warp.cli.build_parser();ui = [m for m in sys.modules if m.startswith('codgs_warp.viewer') or m == "
        "'viser'];print(lib, ui); sys.exit(1 if lib or ui else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_every_package_is_installed():
    """pyproject.toml lists the packages explicitly: every folder of codgs_warp/ with an __init__.py is among them (a
    package missing there is absent from an installed copy, and its imports fail only there)."""
    import tomllib

    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        listed = set(tomllib.load(f)["tool"]["setuptools"]["packages"])
    found = {m for m, p in MODULES.items() if p.endswith("__init__.py")}
    assert found <= listed, f"not in pyproject.toml [tool.setuptools] packages: {sorted(found - listed)}"
