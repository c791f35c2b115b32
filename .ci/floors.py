"""The declared dependency floors, read from pyproject.toml: the one place CI's floor environment takes them from.

    python .ci/floors.py            # pip requirements pinning every floor: warp-lang==1.19 numpy==1.26 ...
    python .ci/floors.py --tests    # the test files the floor environment runs (the kernels and the codec)

Every runtime dependency ([project].dependencies) must declare a lower bound (``>=X`` or ``==X``); the floor of each
is that version, pinned with ``==`` (``==1.19`` is 1.19.0 for pip). From the ``test`` extra only what the floor tests
need is taken (pytest, at its floor too). A dependency without a floor is an error: CI could not install it.
"""

from __future__ import annotations

import os
import re
import sys
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the extras' packages the floor tests import (the rest of the test extra is not installed there)
FLOOR_TEST_TOOLS = ("pytest",)
# the floor tests: the floors are the ones installed and every kernel module compiles (test_floor), the int64 atomics of
# the fixed-point sums (test_determinism), the kernels match their NumPy twins on the CPU device (the rest), and the
# decoder's motion-vector export works with av's floor
FLOOR_TESTS = (
    "tests/test_floor.py",
    "tests/test_determinism.py",
    "tests/test_kabsch.py",
    "tests/test_motion.py",
    "tests/test_anchor.py",
    "tests/test_mv_refine.py",
    "tests/test_render.py",
    "tests/test_raster_grad.py",
    "tests/test_fit.py",
    "tests/test_photo.py",
    "tests/test_track.py",
    "tests/test_codec.py",
)
_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(\[[^\]]*\])?\s*([^;]*)")


def floor_of(requirement: str) -> tuple[str, str]:
    """(name, lowest version) of a PEP 508 requirement string; ValueError when it declares no lower bound."""
    m = _REQ.match(requirement)
    if not m:
        raise ValueError(f"cannot read the requirement {requirement!r}")
    name, spec = m.group(1), m.group(3)
    for part in spec.split(","):
        part = part.strip()
        for op in ("==", ">="):
            if part.startswith(op) and "*" not in part:
                return name, part[len(op) :].strip()
    raise ValueError(f"{requirement!r} declares no floor (>= or ==): CI cannot install its minimum")


def floors(pyproject: str | None = None) -> dict[str, str]:
    """{name: floor} of the runtime dependencies and of FLOOR_TEST_TOOLS from the test extra, in pyproject order."""
    with open(pyproject or os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    out = dict(floor_of(r) for r in project["dependencies"])
    for r in project.get("optional-dependencies", {}).get("test", []):
        name, version = floor_of(r)
        if name in FLOOR_TEST_TOOLS:
            out[name] = version
    return out


def main(argv: list[str]) -> int:
    if argv == ["--tests"]:
        print(" ".join(FLOOR_TESTS))
    elif not argv:
        print(" ".join(f"{name}=={version}" for name, version in floors().items()))
    else:
        print(__doc__, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
