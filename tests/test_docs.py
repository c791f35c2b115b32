"""docs/EXTENDING.md walks through the real files: every file path it names exists, and every class, function or
table it tells a reader to extend is importable under the name it uses."""

from __future__ import annotations

import importlib
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GUIDE = os.path.join(ROOT, "docs", "EXTENDING.md")

NAMES = [
    ("codgs_warp.update_state", ["SampleBuffers", "VoxelBuffers", "GaussianBuffers", "KeyframeMaps"]),
    ("codgs_warp.update_stages", ["vote_gaussians", "score_gaussians", "correct_gaussians", "keyframe_arg"]),
    ("codgs_warp.update_strategies", ["VoxelUpdate", "PaperUpdate", "AnchoredUpdate", "PhotometricStage"]),
    ("codgs_warp.update_strategies", ["strategy_for", "REFINEMENT_STAGES", "refinement_stages"]),
    ("codgs_warp.stages", ["STAGE_REGISTRY", "Stage", "StageTimer"]),
    ("codgs_warp.config", ["UpdateConfig", "AnchoredConfig", "PRESETS"]),
    ("codgs_warp.baselines", ["Baseline", "register_baseline", "BASELINE_REGISTRY", "FlowBaseline"]),
    ("codgs_warp.io", ["Layout", "LAYOUTS", "open_dataset", "detect_layout"]),
    ("codgs_warp.io.base", ["Dataset"]),
    ("codgs_warp.benchmark", ["SWEEP_KNOBS", "sweep_configs"]),
    ("codgs_warp.viz", ["METHOD_STYLE"]),
    ("codgs_warp.kernels.lift", ["MotionVectorsArg", "RigArg", "CorrespondencesArg"]),
    ("codgs_warp.kernels.anchor", ["KeyframeArg"]),
    ("codgs_warp.kernels.update", ["VoxelGridArg", "VoxelFitArg", "GaussianVotesArg"]),
    ("codgs_warp.kernels.attribution", ["count_gaussian_votes", "classify_gaussians"]),
    ("tests.reference_motion", ["gaussian_votes_reference"]),
]
"""(module, names) the guide tells a reader to extend or copy."""


def _guide() -> str:
    with open(GUIDE, encoding="utf-8") as f:
        return f.read()


def test_every_path_the_guide_names_exists():
    paths = set(re.findall(r"`((?:codgs_warp|kernels|tests|benchmarks|docs)/[\w/.]+\.(?:py|md))`", _guide()))
    assert len(paths) >= 20  # the guide names its files; a regex that found none would pass vacuously
    missing = sorted(p for p in paths if not os.path.isfile(os.path.join(ROOT, p)))
    assert not missing, f"docs/EXTENDING.md names files that do not exist: {missing}"


@pytest.mark.parametrize("module, names", NAMES)
def test_the_names_the_guide_uses_exist(module, names):
    mod = importlib.import_module(module)
    assert all(hasattr(mod, n) for n in names), [n for n in names if not hasattr(mod, n)]
    text = _guide()
    assert all(n in text for n in names)  # the list above is what the guide says, not more


def test_the_guide_covers_the_six_paths():
    heads = re.findall(r"^## (.+)$", _guide(), flags=re.M)
    for topic in ("kernel", "stage", "strategy", "baseline", "layout", "sweep knob"):
        assert any(topic in h for h in heads), f"no section on {topic}: {heads}"
