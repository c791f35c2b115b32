"""The zoo through Ray against the local pool (``--jobs``) with the same number of workers, on this machine's CPUs.

Both run the same units (a zoo scene x a preset, :mod:`codgs_warp.distributed`) on the CPU device: first every
scene's dataset is generated into the cache (so neither run pays for it), then the local pool of ``--workers``
spawned processes, then a local Ray started with ``--workers`` CPUs (or the cluster at ``--ray ADDRESS``). Written:
each run's wall time, the seconds inside the units, the per-unit overhead (driver-seen seconds less the seconds in
the worker: scheduling, process start-up and imports, argument and result transfer; median and max) and whether the
rows (times aside, :func:`codgs_warp.distributed.quality_rows`) are identical, and the same as
:func:`codgs_warp.zoo.run_zoo` in this process gives with ``--reference``.

    python benchmarks/distributed.py --quick --workers 2 --json benchmarks/results/zoo_ray_vs_jobs_cpu.json
    python benchmarks/distributed.py --workers 2 --json out/zoo_ray_vs_jobs_full.json     # the whole zoo
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default=None, help="comma list of zoo scenes (default all)")
    p.add_argument("--presets", default="medium", help="comma list of presets (default medium)")
    p.add_argument("--quick", action="store_true", help="the zoo's --quick frames")
    p.add_argument("--workers", type=int, default=2, help="processes of the pool and CPUs of the local Ray")
    p.add_argument("--ray", default="", metavar="ADDRESS", help="a Ray cluster (default: a local Ray)")
    p.add_argument("--reference", action="store_true", help="also run_zoo in this process, one scene after another")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)

    from codgs_warp.distributed import Unit, quality_rows, run_units, run_zoo_units, zoo_units
    from codgs_warp.outputs import write_json
    from codgs_warp.zoo import run_zoo

    presets = tuple(s.strip() for s in args.presets.split(",") if s.strip())
    scenes = args.scenes
    units = zoo_units(scenes, presets=presets, device="cpu", quick=args.quick)
    names = list(dict.fromkeys(u.kwargs["scene"] for u in units))
    t0 = time.perf_counter()
    kw = {"device": "cpu", "quick": args.quick, "encoder": {}}
    run_units([Unit(f"{n} dataset", "zoo-dataset", {"scene": n, **kw}) for n in names])
    dataset_s = time.perf_counter() - t0
    sys.stderr.write(f"datasets ready ({dataset_s:.0f} s)\n")
    common = {"presets": presets, "device": "cpu", "quick": args.quick}
    local = run_zoo_units(scenes, jobs=args.workers, **common)
    ray = run_zoo_units(scenes, ray=args.ray, jobs=args.workers if not args.ray else None, **common)
    out = {
        "kind": "zoo_ray_vs_jobs",
        "scenes": names,
        "presets": list(presets),
        "quick": args.quick,
        "commit": local["commit"],
        "versions": local["versions"],
        "cpu_count": os.cpu_count(),
        "workers": args.workers,
        "dataset_s": dataset_s,
        "local": local["run"],
        "ray": ray["run"],
        "rows_identical": quality_rows(local["scenes"]) == quality_rows(ray["scenes"]),
        "summary_identical": quality_rows(local["summary"]) == quality_rows(ray["summary"]),
        "units": {"local": local["units"], "ray": ray["units"]},
        "notes": "wall_s: the run's wall time with the datasets already cached; task_s: seconds inside the units, "
        "summed; overhead_s: per unit, driver-seen seconds from submission to result less the seconds inside the "
        "worker (scheduling, process start-up and imports, argument and result transfer). At most one unit per worker "
        "in flight, longest first, in both runs. The machine's cores were shared with other work while this ran: "
        "compare the two runs of one file only.",
    }
    ray_version = None
    try:
        import ray as ray_module

        ray_version = ray_module.__version__
    except ImportError:
        pass
    out["versions"] = dict(out["versions"], ray=ray_version)
    if args.reference:
        ref = run_zoo(scenes, presets=presets, quick=args.quick, progress=False)
        out["reference_wall_s"] = ref["wall_s"]
        out["rows_identical_to_run_zoo"] = quality_rows(ref["scenes"]) == quality_rows(local["scenes"])
    if os.path.dirname(args.json):
        os.makedirs(os.path.dirname(args.json), exist_ok=True)
    write_json(out, args.json)
    print(json.dumps({k: out[k] for k in ("local", "ray", "rows_identical", "summary_identical")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
