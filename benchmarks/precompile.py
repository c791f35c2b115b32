"""Compile every Warp kernel module of codgs_warp for a CUDA architecture ahead of time, on a machine without a GPU.

A fresh GPU machine compiles each kernel module (NVRTC, then the driver's PTX JIT) before its first launch: on one
H100 the bench's warm-up on panoptic-like was still compiling after 390 s. Warp's compiler runs without a GPU, so
this writes cubins for ``--arch`` into a Warp kernel cache folder; carried to the GPU machine, a run that points Warp
at it and asks for cubins loads them instead of compiling::

    python benchmarks/precompile.py --arch 90 --cache CACHE_DIR --json CACHE_DIR/precompile.json
    # on the GPU machine (same warp-lang version):
    WARP_CACHE_PATH=CACHE_DIR CODGS_WARP_CUDA_OUTPUT=cubin python -m codgs_warp.bench ... --device cuda:0

The modules are the ones ``codgs_warp._warp.load_kernels`` loads before every timed run, as they stand once imported.
Kernels built on demand by a factory (the differentiable rasterizer's and the fitting loss's, per scalar type) change
their module when first built, so a run that fits keyframes still compiles those on the card.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys
import time

import warp as wp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", type=int, default=90, help="CUDA compute capability x10 (90: H100 and H200)")
    ap.add_argument("--cache", required=True, help="Warp kernel cache folder to write (WARP_CACHE_PATH on the GPU)")
    ap.add_argument("--json", help="write the modules, their seconds and the cache's bytes here")
    args = ap.parse_args(argv)

    wp.config.kernel_cache_dir = args.cache  # Warp keeps its files in a sub-folder named after its version
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    from codgs_warp import kernels  # after wp.init: the cache folder is set

    rows = []
    t_all = time.perf_counter()
    for info in pkgutil.iter_modules(kernels.__path__):
        mod = importlib.import_module(f"{kernels.__name__}.{info.name}")
        if not wp.get_module(mod.__name__).kernels:
            continue  # functions and structs only: nothing to load
        t0 = time.perf_counter()
        paths = wp.compile_aot_module(mod, arch=args.arch, use_ptx=False)
        rows.append(
            {
                "module": mod.__name__,
                "s": round(time.perf_counter() - t0, 2),
                "files": [os.path.basename(p) for p in paths],
            }
        )
        print(f"{mod.__name__}: {rows[-1]['s']} s", flush=True)
    root = wp.config.kernel_cache_dir
    total = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)
    out = {
        "warp": wp.config.version,
        "arch": args.arch,
        "modules": rows,
        "seconds": round(time.perf_counter() - t_all, 1),
        "cache_bytes": total,
    }
    print(f"{len(rows)} modules for sm_{args.arch} in {out['seconds']} s, {total / 2**20:.1f} MiB")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
