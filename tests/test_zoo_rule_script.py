"""benchmarks/zoo_rule.py: the zoo rule over rows gathered from several zoo JSON files (first file first, aliases,
the file each row came from), against codgs_warp.zoo.zoo_rule on the same rows, and its committed verdicts."""

from __future__ import annotations

import importlib.util
import json
import os

import pytest

from codgs_warp.zoo import zoo_rule

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")


def _module():
    spec = importlib.util.spec_from_file_location("zoo_rule_script", os.path.join(ROOT, "benchmarks", "zoo_rule.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(label, gain, group="preset"):
    return {"label": label, "group": group, "zoo": {"delta_psnr": gain, "delta_psnr_last": gain - 0.5}}


def _zoo(path, commit, scenes):
    """A zoo JSON of ``scenes``: {(scene, seed): [rows]}."""
    d = {"kind": "zoo", "commit": commit, "presets": [], "scenes": []}
    for (name, seed), rows in scenes.items():
        d["scenes"].append({"scene": name, "seed": seed, "rows": [_row("static", 0.0, "baseline"), *rows]})
    path.write_text(json.dumps(d))
    return str(path)


def test_rows_are_gathered_first_file_first_with_aliases(tmp_path):
    # the candidate comes from one file under an old knob label, the reference from another; a row the first file
    # holds is not taken again from the second; in a file with an aliased row, its own row of the new name (the
    # preset as it was then) is not read; baselines are never read
    mod = _module()
    old = "cand:knob=1"
    a = _zoo(
        tmp_path / "a.json",
        "aaa",
        {("s1", 0): [_row("cand", -9.0), _row(old, 2.0)], ("s1", 1): [_row(old, 2.2)], ("s2", 0): [_row(old, 1.0)]},
    )
    b = _zoo(
        tmp_path / "b.json",
        "bbb",
        {
            ("s1", 0): [_row("ref", 1.5), _row("cand", 7.0)],
            ("s1", 1): [_row("ref", 1.6)],
            ("s2", 0): [_row("ref", 1.2)],
            ("s3", 0): [_row("ref", 0.3)],
        },
    )
    out = tmp_path / "rule.json"
    rc = mod.main([a, b, "--candidate", "cand", "--reference", "ref", "--alias", f"{old}=cand", "--json", str(out)])
    d = json.loads(out.read_text())
    per = d["rule"]["per_scene"]
    assert set(per) == {"s1", "s2"}  # s3 has no candidate row
    assert per["s1"]["candidate"] == pytest.approx(2.1) and per["s1"]["reference"] == pytest.approx(1.55)
    assert per["s2"]["candidate"] == pytest.approx(1.0) and per["s2"]["reference"] == pytest.approx(1.2)
    src = d["rows_from"]["s1#0"]
    assert src["cand"].endswith("a.json") and src["ref"].endswith("b.json")
    assert [s["commit"] for s in d["sources"]] == ["aaa", "bbb"]
    scenes, _ = mod.gather([a, b], {"cand", "ref"}, {old: "cand"})
    assert d["rule"] == json.loads(json.dumps(zoo_rule(scenes, "cand", "ref")))
    assert rc == (0 if d["rule"]["passes"] else 1)
    assert all(r["label"] in ("cand", "ref") for sc in scenes for r in sc["rows"])


def test_bad_input_is_named(tmp_path):
    mod = _module()
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SystemExit, match="bad.json"):
        mod.main([str(bad), "--candidate", "a", "--reference", "b"])
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"kind": "bench", "rows": []}))
    with pytest.raises(SystemExit, match="not a zoo JSON"):
        mod.main([str(other), "--candidate", "a", "--reference", "b"])
    with pytest.raises(SystemExit, match="OLD=NEW"):
        mod.main([str(other), "--candidate", "a", "--reference", "b", "--alias", "nothing"])


@pytest.mark.parametrize("name", ["zoo_rule_medium_track_vs_medium.json", "zoo_rule_track_stride1_vs_medium.json"])
def test_the_committed_verdicts_are_what_their_sources_give(name):
    # the committed rule JSON is what the script gives from the committed zoo JSON it names (same alias, same key)
    mod = _module()
    with open(os.path.join(RESULTS, name)) as f:
        d = json.load(f)
    paths = [os.path.join(ROOT, s["file"]) for s in d["sources"]]
    scenes, _ = mod.gather(paths, {d["candidate"], d["reference"]}, d["alias"])
    again = json.loads(json.dumps(zoo_rule(scenes, d["candidate"], d["reference"], key=d["key"])))
    assert again == d["rule"]
    assert d["rule"]["passes"] and d["rule"]["scenes"] == 14 and d["rule"]["seeds"] == 2
