"""The README's measured numbers come from the committed JSON (benchmarks/readme_tables.py), never typed by hand."""

from __future__ import annotations

import importlib.util
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _module():
    spec = importlib.util.spec_from_file_location("readme_tables", os.path.join(ROOT, "benchmarks", "readme_tables.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_tables_match_the_results_json():
    # every generated block of README.md is what its committed JSON gives, and every block's JSON exists
    mod = _module()
    with open(mod.README) as f:
        text = f.read()
    blocks = [m.group("name") for m in mod.BLOCK.finditer(text)]
    assert blocks, "README.md has no generated blocks"
    new, missing = mod.render(text)
    assert not missing, f"README blocks without their JSON under benchmarks/results: {missing}"
    stale = [m.group("name") for m in mod.BLOCK.finditer(text) if m.group(0) not in new]
    assert new == text, f"README.md is out of date in {stale}; run python benchmarks/readme_tables.py"
    assert mod.main(["--check"]) == 0


def test_every_block_is_a_table_of_numbers():
    # a generated block holds a Markdown table with at least one row of figures (not an empty placeholder)
    mod = _module()
    with open(mod.README) as f:
        text = f.read()
    for m in mod.BLOCK.finditer(text):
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
