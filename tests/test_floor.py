"""The declared dependency floors are the ones CI installs, and every kernel module compiles.

CI's floor environment (``.ci/run``) installs what ``.ci/floors.py`` reads from pyproject.toml (one source: no pin is
written twice) and runs ``.ci/floors.py --tests``, this file first. There ``CODGS_WARP_FLOOR=1`` is set, and the
installed versions must then be the declared floors exactly (a floor pip cannot resolve to itself fails here).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
import pkgutil
import re
import tomllib

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _floors_module():
    spec = importlib.util.spec_from_file_location("ci_floors", os.path.join(ROOT, ".ci", "floors.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _release(version: str) -> tuple[int, ...]:
    """The release numbers of a version string, trailing zeros dropped ('1.19.0' and '1.19' are one release)."""
    parts = [int(p) for p in re.match(r"^\d+(?:\.\d+)*", version).group(0).split(".")]
    while len(parts) > 1 and parts[-1] == 0:
        parts.pop()
    return tuple(parts)


def _kernel_modules() -> list[str]:
    import codgs_warp.kernels as kernels

    return sorted(m.name for m in pkgutil.iter_modules(kernels.__path__))


def test_every_runtime_dependency_declares_a_floor_and_ci_reads_them_from_pyproject():
    fl = _floors_module()
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    names = [re.match(r"[A-Za-z0-9._-]+", r).group(0) for r in project["dependencies"]]
    floors = fl.floors()
    assert list(floors)[: len(names)] == names  # one floor per runtime dependency, none forgotten
    assert set(floors) - set(names) == set(fl.FLOOR_TEST_TOOLS)
    # the hand-built cases of the requirement reader: each operator, an extra, a marker, and no floor at all
    assert fl.floor_of("warp-lang>=1.19,<2") == ("warp-lang", "1.19")
    assert fl.floor_of("viser==1.1.1") == ("viser", "1.1.1")
    assert fl.floor_of("pkg[extra] >= 2.0 ; python_version >= '3.11'") == ("pkg", "2.0")
    for bad in ("numpy", "numpy<2", "numpy==1.*"):
        with pytest.raises(ValueError, match="floor"):
            fl.floor_of(bad)
    # CI pins nothing itself: it installs the output of .ci/floors.py and runs its test list
    with open(os.path.join(ROOT, ".ci", "run"), encoding="utf-8") as f:
        ci = f.read()
    assert ".ci/floors.py)" in ci and ".ci/floors.py --tests)" in ci
    for name in floors:
        assert not re.search(rf"[\"' ]{re.escape(name)}\s*==", ci), f".ci/run pins {name} itself"
    for path in fl.FLOOR_TESTS:
        assert os.path.isfile(os.path.join(ROOT, path)), path
    assert fl.FLOOR_TESTS[0] == "tests/test_floor.py"


def test_installed_versions_meet_the_floors():
    """Everywhere the installed versions are at or above the floors; in CI's floor environment they are the floors."""
    at_floor = os.environ.get("CODGS_WARP_FLOOR") == "1"
    for name, floor in _floors_module().floors().items():
        installed = importlib.metadata.version(name)
        if at_floor:
            assert _release(installed) == _release(floor), f"{name} {installed} installed, floor {floor}"
        else:
            assert _release(installed) >= _release(floor), f"{name} {installed} is below its floor {floor}"


@pytest.mark.parametrize("module", _kernel_modules())
def test_every_kernel_module_compiles(device, module):
    """Every kernel, function and struct of kernels/<module>.py builds on the device (at the floor: warp-lang's)."""
    import warp as wp

    wp.load_module(importlib.import_module(f"codgs_warp.kernels.{module}"), device=device)
