"""The measured numbers of the README and docs/RESULTS.md come from the committed JSON (benchmarks/readme_tables.py),
never typed by hand."""

from __future__ import annotations

import importlib.util
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _module():
    spec = importlib.util.spec_from_file_location("readme_tables", os.path.join(ROOT, "benchmarks", "readme_tables.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _text(path: str) -> str:
    with open(path, encoding="utf-8") as f:
        return f.read()


@pytest.mark.parametrize("name", ["README.md", "docs/RESULTS.md"])
def test_generated_tables_match_the_results_json(name):
    # every generated block of the file is what its committed JSON gives, and every block's JSON exists
    mod = _module()
    path = os.path.join(ROOT, name)
    assert path in mod.FILES
    text = _text(path)
    blocks = [m.group("name") for m in mod.BLOCK.finditer(text)]
    assert blocks, f"{name} has no generated blocks"
    new, missing = mod.render(text, name)
    assert not missing, f"{name}: blocks without their JSON under benchmarks/results: {missing}"
    stale = [m.group("name") for m in mod.BLOCK.finditer(text) if m.group(0) not in new]
    assert new == text, f"{name} is out of date in {stale}; run python benchmarks/readme_tables.py"


def test_the_check_passes():
    assert _module().main(["--check"]) == 0


def test_the_readme_has_one_table_and_the_results_all_others():
    # the README shows the default preset's table (and what makes a usable keyframe); every other generated table lives
    # in docs/RESULTS.md
    mod = _module()
    readme = [m.group("name") for m in mod.BLOCK.finditer(_text(mod.README))]
    results = [m.group("name") for m in mod.BLOCK.finditer(_text(mod.RESULTS_DOC))]
    assert readme == ["keyframe-example", "default"]
    assert len(results) >= 20 and "default" not in results


@pytest.mark.parametrize("name", ["README.md", "docs/RESULTS.md"])
def test_every_block_is_a_table_of_numbers(name):
    # a generated block holds a Markdown table with at least one row of figures (not an empty placeholder)
    mod = _module()
    for m in mod.BLOCK.finditer(_text(os.path.join(ROOT, name))):
        lines = [ln for ln in m.group("body").splitlines() if ln.startswith("|")]
        assert len(lines) >= 3, f"block {m.group('name')} has no rows"
        assert any(re.search(r"\d", ln) for ln in lines[2:]), f"block {m.group('name')} has no figures"


def test_unknown_block_is_refused():
    mod = _module()
    try:
        mod.render("<!-- BEGIN generated: nosuch -->\n<!-- END generated: nosuch -->\n")
    except ValueError as e:
        assert "nosuch" in str(e)
    else:
        raise AssertionError("an unknown block name must raise")
