"""Fixtures of the robustness suite: one tiny synthetic dataset written once per session, copied per case (the
subprocess helpers and the checks of the rule are in robustness_cli.py)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

TINY_FRAMES = 12
TINY_GOP = 8


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """The tiny synthetic scene, 12 frames, I-frames at 0 and 8, seed 0 (written once; never modify it)."""
    from codgs_warp.synth import write_dataset

    root = tmp_path_factory.mktemp("robustness") / "tiny"
    write_dataset(root, preset="tiny", frames=TINY_FRAMES, gop=TINY_GOP, seed=0, device="cpu", progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_cameras(tiny_dataset) -> list[str]:
    """Names of the train cameras of the tiny dataset (rig order)."""
    from codgs_warp.io import open_dataset

    return list(open_dataset(tiny_dataset).train.names)


@pytest.fixture
def dataset_copy(tmp_path, tiny_dataset):
    """A function () -> Path: a fresh copy of the tiny dataset to damage."""

    def make(name: str = "ds") -> Path:
        dst = tmp_path / name
        shutil.copytree(tiny_dataset, dst, ignore=shutil.ignore_patterns(".codgs_cache"))
        return dst

    return make
