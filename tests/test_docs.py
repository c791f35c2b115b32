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
    ("codgs_warp.update_state", ["PhotoBuffers", "PhotoKeyframe", "TrackBuffers", "FrameInput", "PictureBuffers"]),
    ("codgs_warp.update_state", ["DeviceRig"]),
    ("codgs_warp.update_stages", ["vote_gaussians", "score_gaussians", "correct_gaussians", "guard_photometric"]),
    ("codgs_warp.update_stages", ["ON", "OFF"]),
    ("codgs_warp.update_strategies", ["VoxelUpdate", "PaperUpdate", "AnchoredUpdate"]),
    ("codgs_warp.photo", ["PhotometricRefiner"]),
    ("codgs_warp.track", ["PhotoTracker"]),
    ("codgs_warp.update_strategies", ["strategy_for", "REFINEMENT_STAGES", "refinement_stages"]),
    ("codgs_warp.stages", ["STAGE_REGISTRY", "Stage", "StageTimer"]),
    (
        "codgs_warp.config",
        ["UpdateConfig", "AnchoredConfig", "PhotoConfig", "TrackConfig", "PRESETS", "FLAT", "GROUPS"],
    ),
    ("codgs_warp.config", ["flat_names", "LiftConfig", "VoxelConfig", "RigidConfig", "SelectConfig"]),
    ("codgs_warp.baselines", ["Baseline", "register_baseline", "BASELINE_REGISTRY", "FlowBaseline"]),
    ("codgs_warp.io", ["Layout", "LAYOUTS", "open_dataset", "detect_layout"]),
    ("codgs_warp.io.base", ["Dataset"]),
    ("codgs_warp.benchmark", ["SWEEP_KNOBS", "SWEEP_VALUES", "NOT_SWEPT"]),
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


# ---------------------------------------------------------------------------------------------- the README (issue 34)
README = os.path.join(ROOT, "README.md")
QUICK_START = ("pip install -e . && codgs-warp run --demo", 'pip install -e ".[test]" && python -m pytest -q tests')
"""The two commands the README opens with: the main job on the built-in scene, and the tests."""


def _readme() -> str:
    with open(README, encoding="utf-8") as f:
        return f.read()


def _bash_blocks(text: str) -> list[list[str]]:
    return [b.strip().splitlines() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_the_readme_opens_with_exactly_the_two_commands():
    text = _readme()
    first = re.search(r"```bash\n(.*?)```", text, flags=re.S)
    assert first and tuple(first.group(1).strip().splitlines()) == QUICK_START
    assert not re.search(r"^## ", text[: first.start()], flags=re.M)  # nothing but the title and a line before it
    # the prose after it speaks of these two commands, and says what a first run costs and where the kernels go
    prose = text[first.end() : text.index("\n## ")]
    assert "The first command" in prose and "The second command" in prose and "third" not in prose.lower()
    assert "compil" in prose and "~/.cache/warp" in prose and "WARP_CACHE_PATH" in prose
    assert re.search(r"\d+ min \d+ s", prose) and re.search(r"took\s+\d+(–\d+)? s", prose)  # a first run, a later one


def test_ci_runs_the_readme_test_command():
    with open(os.path.join(ROOT, ".ci", "run"), encoding="utf-8") as f:
        ci = f.read()
    install, tests = QUICK_START[1].split(" && ")
    # the README's test command is one of CI's lines as it is (the floor environment's tests follow it)
    assert tests in [ln.strip() for ln in ci.splitlines()]
    assert install.replace("pip install", "python -m pip install -q") in ci


def test_the_readme_is_short_and_narrow():
    lines = _readme().splitlines()
    assert len(lines) < 300, f"README.md has {len(lines)} lines"
    wide = [(i + 1, len(ln)) for i, ln in enumerate(lines) if len(ln) > 200]
    assert not wide, f"README lines over 200 characters (line, length): {wide}"


def test_the_readme_sections_come_in_the_users_order():
    heads = re.findall(r"^## (.+)$", _readme(), flags=re.M)
    order = ["What it is", "Your own capture", "What a run writes", "The viewer", "Results"]
    assert [h for h in heads if h in order] == order, heads
    assert heads.index("What it is") == 0
    what = _readme().split("## What it is", 1)[1].split("\n## ", 1)[0]
    assert len(re.findall(r"!\[[^]]*\]\(([^)]+)\)", what)) == 1  # one picture
    assert all(os.path.isfile(os.path.join(ROOT, p)) for p in re.findall(r"!\[[^]]*\]\(([^)]+)\)", _readme()))


def test_every_command_the_readme_prints_can_be_pasted():
    # no placeholder (DATASET, N, CAPTURE ...) and no line continuation in a command block: pasted, each line runs
    for block in _bash_blocks(_readme()):
        for line in block:
            assert not line.rstrip().endswith("\\"), line
            words = re.findall(r"(?<![\w./-])[A-Z][A-Z_]+(?![\w./-])", line.split("#")[0])
            assert not words, f"README command with a placeholder {words}: {line}"


def test_the_readme_keeps_results_and_reference_in_docs():
    text = _readme()
    assert "docs/RESULTS.md" in text and "docs/API.md" in text and "docs/UPDATE.md" in text
    assert "## What is in it" not in text and "The update in one paragraph" not in text
    for name, marker in (
        ("API.md", "| stage | public names | kernels |"),
        ("UPDATE.md", "# The update in one paragraph"),
    ):
        with open(os.path.join(ROOT, "docs", name), encoding="utf-8") as f:
            assert marker in f.read(), name
    with open(os.path.join(ROOT, "docs", "RESULTS.md"), encoding="utf-8") as f:
        results = f.read()
    for phrase in ("the issue", "issue's", "not yet run", "has not run", "measured before", "previous heavy", "now "):
        assert phrase not in results, f"docs/RESULTS.md: a history note or in-house reference: {phrase!r}"


def test_the_readme_says_what_makes_a_usable_keyframe():
    text = _readme()
    part = text.split("**What makes a usable keyframe.**", 1)[1].split("\n### ", 1)[0]
    assert "iterations" in part and "held-out" in part and "cameras" in part
    assert len(re.findall(r"\d+\.\d+ dB|\| \d+\.\d+ \|", part)) >= 3  # measured figures, not adjectives
