"""The zoo rule across several committed zoo JSON files: one candidate against one reference, per scene and overall.

A zoo run streams only the presets it names, so a candidate is often streamed in one run and its reference in another
(the reference's rows are kept from the run that chose it). This script gathers the (scene, seed) rows of both from
the files it is given, in the order given: a (scene, seed, label) found in an earlier file is not taken from a later
one. ``--alias OLD=NEW`` reads a row labelled OLD as NEW (a preset written out as knobs before it was a preset, such
as ``medium-track:track_few=guard;track_unseen=follow`` before ``medium-track`` took those knobs); in a file that has
such a row, a row labelled NEW itself is the preset as it was then, and is not read. It then applies
:func:`codgs_warp.zoo.zoo_rule` (the GOP mean by default, the paired seed noise) and :func:`codgs_warp.zoo.zoo_summary`,
and writes which file and commit each row came from, so a reader can check that the rows compared are of code that
streams the same (the files' commits and the identity recordings of ``benchmarks/identity.py``).

    python benchmarks/zoo_rule.py --candidate medium-track --reference medium \\
        --alias 'medium-track:track_few=guard;track_unseen=follow=medium-track' \\
        --json benchmarks/results/zoo_cpu_quality_tracker_rule.json benchmarks/results/zoo_cpu_quality_*.json

Exit status 0 when the candidate passes, 1 when it does not, 2 when no scene has both.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from codgs_warp.outputs import write_json  # noqa: E402
from codgs_warp.zoo import ZOO_METRICS, zoo_rule, zoo_summary  # noqa: E402

BASELINE_GROUP = "baseline"


def _alias(specs: list[str]) -> dict[str, str]:
    """``OLD=NEW`` pairs: the last ``=`` splits (a knob label holds ``=`` itself)."""
    out = {}
    for s in specs:
        old, sep, new = s.rpartition("=")
        if not sep or not old or not new:
            raise SystemExit(f"zoo_rule: --alias takes OLD=NEW, got {s!r}")
        out[old] = new
    return out


def gather(paths: list[str], methods: set[str], alias: dict[str, str]) -> tuple[list[dict], list[dict]]:
    """The merged scene entries (one per (scene, seed), with the rows of ``methods`` after aliasing, each row's
    ``source`` the index of its file) and the sources (path, commit, presets) in the order given."""
    merged: dict[tuple[str, int], dict] = {}
    sources = []
    for i, path in enumerate(paths):
        try:
            with open(path) as f:
                d = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise SystemExit(f"zoo_rule: cannot read {path}: {e}") from None
        if d.get("kind") not in (None, "zoo") or "scenes" not in d:
            raise SystemExit(f"zoo_rule: {path} is not a zoo JSON (no 'scenes')")
        sources.append({"file": os.path.relpath(path, ROOT), "commit": d.get("commit"), "presets": d.get("presets")})
        for sc in d["scenes"]:
            key = (sc["scene"], int(sc.get("seed", 0)))
            entry = merged.setdefault(key, {"scene": key[0], "seed": key[1], "rows": []})
            have = {r["label"] for r in entry["rows"]}
            rows = sc.get("rows", [])
            renamed = {alias[r["label"]] for r in rows if r["label"] in alias}  # a file's own NEW row is not NEW then
            for r in rows:
                label = alias.get(r["label"], r["label"])
                if r["label"] in renamed and r["label"] not in alias:
                    continue
                if r.get("group") == BASELINE_GROUP or label not in methods or label in have:
                    continue
                entry["rows"].append({**r, "label": label, "source": i})
                have.add(label)
    return [merged[k] for k in sorted(merged)], sources


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", help="zoo JSON files, earlier ones first for a row found in several")
    ap.add_argument("--candidate", required=True)
    ap.add_argument("--reference", required=True)
    ap.add_argument("--alias", action="append", default=[], metavar="OLD=NEW")
    ap.add_argument("--key", default="delta_psnr", choices=sorted(ZOO_METRICS))
    ap.add_argument("--noise", default="paired", choices=("paired", "seeds"))
    ap.add_argument("--json", default=None, help="write the merged verdict here")
    a = ap.parse_args(argv)
    methods = {a.candidate, a.reference}
    alias = _alias(a.alias)
    scenes, sources = gather(a.files, methods, alias)
    rule = zoo_rule(scenes, a.candidate, a.reference, key=a.key, noise=a.noise)
    kept = [sc for sc in scenes if sc["scene"] in rule["per_scene"]]
    rows_from = {
        f"{sc['scene']}#{sc['seed']}": {r["label"]: sources[r["source"]]["file"] for r in sc["rows"]} for sc in kept
    }
    out = {
        "kind": "zoo_rule",
        "candidate": a.candidate,
        "reference": a.reference,
        "key": a.key,
        "alias": alias,
        "sources": sources,
        "rows_from": rows_from,
        "rule": rule,
        "summary": zoo_summary(kept, [a.candidate, a.reference]),
    }
    print(f"{a.candidate} against {a.reference}, {a.key}, {rule['scenes']} scenes with both, {rule['seeds']} seeds")
    for name, v in sorted(rule["per_scene"].items(), key=lambda kv: kv[1]["delta"]):
        print(
            f"  {name:20s} {v['candidate']:+7.2f} {v['reference']:+7.2f}  delta {v['delta']:+6.2f}"
            f"  noise {v['noise']:.2f}  seeds {v['seeds']}"
        )
    if rule["passes"] is None:
        print("no scene has both")
        return 2
    m, w = rule["median"], rule["worst"]
    print(f"median {m['candidate']:+.2f} against {m['reference']:+.2f} (noise {m['noise']:.2f}): {m['passes']}")
    print(
        f"worst {w['candidate']:+.2f} ({w['candidate_scene']}) against {w['reference']:+.2f} ({w['reference_scene']})"
        f" (noise {w['noise']:.2f}): {w['passes']}"
    )
    print("passes" if rule["passes"] else "fails")
    if a.json:
        write_json(out, a.json)
        print(f"wrote {a.json}")
    return 0 if rule["passes"] else 1


if __name__ == "__main__":
    sys.exit(main())
