#!/usr/bin/env bash
# Runs the project's GPU measurements on a one-GPU machine and writes JSON/PNG/logs under $OUT.
# Usage: bash benchmarks/gpu.sh STEP[:SECONDS] [STEP[:SECONDS] ...]
#   STEP in: warm kernel-times bench-probe probe-tests smoke floor determinism photo bench-track bench-guard bench-mv fit fit-gsplat refit refit-dense tests render render-gsplat decode launches motion bench bench-proc bench-n3dv bench-n3dv-proc sweep ladder ladder-n3dv longrun
#   warm: load_kernels on cuda:0 timed, with the modules it had to compile (a cold cache compiles them in parallel)
#   floor: the floor tests (.ci/floors.py --tests: every kernel module compiles, the kernels match their twins) on
#     CUDA with whatever warp-lang is importable; it prints that version first. For the declared floor, put warp-lang
#     1.19.0 first on PYTHONPATH (WARP_VERSION=1.19.0 bash ../shared/gpu/stage-wheels.sh stages it).
#   determinism: longrun.py --check on panoptic-like, light, medium and medium-guard, 30 frames each streamed twice: fails (rc 1,
#     a "longrun: not deterministic" line) when the two streams end in Gaussians that differ in any bit.
#   render-gsplat: render.py with --gsplat (ours and gsplat side by side); gsplat comes from .gpu/c/gsplat-*.whl
#     (GSPLAT=1 ../shared/gpu/stage-wheels.sh; carry .gpu/c) unless it imports already, and compiles its CUDA at the
#     first call (~90 s with MAX_JOBS=16); without it the step still writes our render numbers and says why.
#   fit-gsplat: fit_gsplat.py, our cold fit beside gsplat's trainer (same pictures, init, schedule); gsplat as above
#   refit-dense: refit.py on the zoo's 31-camera dome (27 train), where a cold fit is not limited by a sparse rig
#     (on tiny's 5 train cameras a cold fit is below the streamed model), with 2000-iteration cold fits at the I-frames
#   LONGRUN_FRAMES: frames of the long run (default 300)
#   bench-track: the photometric tracker (medium) beside light and the guard (medium-guard) on panoptic-like
#   kernel-times: benchmarks/kernel_times.py, each kernel's device ms per P-frame beside the stage walls (light, medium,
#     medium-guard and medium-guard with photo_enter=moved on panoptic-like): the host's share of each stage
#   bench-probe: light, medium (the tracker), medium-guard and medium-guard with photo_enter=moved on panoptic-like (the occlusion tests'
#     depth probes; BENCH_PRESETS overrides the list)
#   probe-tests: the depth probe against the whole render bit for bit on cuda:0 (sample_depth, tiles_only, the guard's
#     and the tracker's probes)
#   bench-guard: the photometric stage with photo_enter=moved (voxels the codec left still read nothing) beside "all"
#   The first step on a fresh machine compiles the kernels it uses for CUDA: on one H100 the bench's warm-up (light,
#   medium, medium-guard and the baselines) was still compiling after 390 s. Compile them ahead instead, on any machine
#   with the same warp-lang (no GPU needed): python benchmarks/precompile.py --arch 90 --cache DIR, carry DIR, and run
#   WARP_CACHE_PATH=DIR CODGS_WARP_CUDA_OUTPUT=cubin bash benchmarks/gpu.sh ... (load_kernels then took 1.06 s on an
#   H100: benchmarks/results/gpu/precompiled_kernels_H100_80GB_HBM3.json). A kernel module changed since DIR was
#   written compiles on the card as before.
#   SECONDS: a time limit for that step (default 900); a step past it is stopped, its JSON keeps the rows done so far.
# Each step writes $OUT/<name>.json and a log (all logs bundled in $OUT/logs.tgz after every step); a failing step
# does not stop the others. The card's name is printed first and is in every JSON.
set -u
OUT=${OUT:-out/gpu}
LOGS=$(mktemp -d)/logs
mkdir -p "$OUT" "$LOGS"
export PYTHONUNBUFFERED=1
gsplat_site() {  # installs the carried gsplat wheel into a folder of its own and puts it on PYTHONPATH
  python -c "import gsplat" >/dev/null 2>&1 && return 0
  local whl
  whl=$(ls .gpu/c/gsplat-*.whl 2>/dev/null | head -n 1)
  if [ -z "$whl" ]; then echo "render-gsplat: no gsplat wheel in .gpu/c and none installed (the step runs without it)"; return 0; fi
  local site=${GSPLAT_SITE:-${TMPDIR:-/tmp}/gsplat-site}
  python -m pip install -q --no-deps --no-index --target "$site" "$whl" && export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}" \
    || echo "render-gsplat: pip could not install $whl (the step runs without gsplat)"
}
card=$(python -c "import warp as wp; wp.config.log_level = wp.LOG_WARNING; wp.init(); print(wp.get_device('cuda:0').name.replace(' ', '_'))" 2>/dev/null || echo unknown)
echo "card: $card"
for spec in "$@"; do
  step=${spec%%:*}
  limit=900
  [[ "$spec" == *:* ]] && limit=${spec#*:}
  t0=$(date +%s)
  case "$step" in
    warm)   cmd=(python -c 'import json, sys, time
from codgs_warp._warp import init, kernel_cache_entries, load_kernels
init(); before = kernel_cache_entries(); t = time.perf_counter(); load_kernels("cuda:0"); s = time.perf_counter() - t
new = sorted(kernel_cache_entries() - before)
json.dump({"load_kernels_s": round(s, 2), "compiled_on_card": new}, open(sys.argv[1], "w"), indent=1)
print(f"load_kernels {s:.1f} s, {len(new)} modules compiled on the card")' "$OUT/load_kernels.json") ;;
    smoke)  cmd=(python -m pytest -q tests/test_render.py tests/test_kabsch.py tests/test_motion.py tests/test_synth.py -k cuda -p no:cacheprovider) ;;
    floor)  cmd=(bash -c 'python -c "import warp, numpy; print(\"warp-lang\", warp.config.version, \"numpy\", numpy.__version__)" && python -m pytest -q $(python .ci/floors.py --tests) -k cuda -p no:cacheprovider -o faulthandler_timeout=120') ;;
    determinism) cmd=(bash -c 'rc=0; for c in light medium medium-guard; do python tests/robustness/longrun.py --preset panoptic-like --frames 30 --config "$c" --device cuda:0 --check --determinism-frames 30 --every 10 --quiet --json "$0/determinism_$c.json" || rc=1; done; exit $rc' "$OUT") ;;
    tests)  cmd=(python -m pytest -q tests --ignore=tests/test_notebooks.py -k cuda -p no:cacheprovider -o faulthandler_timeout=120) ;;
    render) cmd=(python benchmarks/render.py --device cuda:0 --json "$OUT/render.json") ;;
    render-gsplat) gsplat_site
            cmd=(env MAX_JOBS="${MAX_JOBS:-16}" TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}" \
                 TORCH_EXTENSIONS_DIR="${TORCH_EXTENSIONS_DIR:-${TMPDIR:-/tmp}/torch_extensions}" \
                 python benchmarks/render.py --device cuda:0 --gsplat --json "$OUT/render_gsplat.json") ;;
    fit-gsplat) gsplat_site
            cmd=(env MAX_JOBS="${MAX_JOBS:-16}" TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}" \
                 TORCH_EXTENSIONS_DIR="${TORCH_EXTENSIONS_DIR:-${TMPDIR:-/tmp}/torch_extensions}" \
                 python benchmarks/fit_gsplat.py --device cuda:0 --json "$OUT/fit_gsplat.json") ;;
    decode) cmd=(python benchmarks/decode.py --cams 27 --width 640 --height 360 --frames 30 --threads 1,4,8,16 --backend thread,process --skip both --copy false --consumer-ms 10 --json "$OUT/decode.json") ;;
    launches) cmd=(python benchmarks/launches.py --device cuda:0 --json "$OUT/launches.json") ;;
    motion) cmd=(python benchmarks/motion.py --device cuda:0 --no-cpu-check --json "$OUT/motion.json") ;;
    fit)    cmd=(python benchmarks/fit.py --device cuda:0 --json "$OUT/fit.json") ;;
    refit)  cmd=(python benchmarks/refit.py --device cuda:0 --json "$OUT/refit.json") ;;
    refit-dense) cmd=(python benchmarks/refit.py --device cuda:0 --preset zoo:dome31 --frames 30 --gop 10 --iterations 0,200,1000 --cold-iterations 2000 --json "$OUT/refit_dome31.json") ;;
    bench-track) cmd=(python -m codgs_warp.bench --scene panoptic-like --presets light,medium,medium-guard --no-flow --decode-backend process --threads 16 --device cuda:0 --json "$OUT/bench_panoptic_track.json") ;;
    bench-guard) cmd=(python -m codgs_warp.bench --scene panoptic-like --presets 'light,medium-guard,medium-guard:photo_enter=moved,medium-photo,medium-photo:photo_enter=moved,medium' --no-flow --decode-backend process --threads 16 --device cuda:0 --json "$OUT/bench_panoptic_guard.json") ;;
    bench-probe) cmd=(python -m codgs_warp.bench --scene panoptic-like --presets "${BENCH_PRESETS:-light,medium,medium-guard,medium-guard:photo_enter=moved}" --no-flow --decode-backend process --threads 16 --device cuda:0 --json "$OUT/bench_panoptic_probe.json") ;;
    probe-tests) cmd=(python -m pytest -q tests/test_track_schedule.py tests/test_render.py tests/test_photo.py -k "cuda and (sample_depth or tiles_only or probe)" -p no:cacheprovider -o faulthandler_timeout=120) ;;
    kernel-times) cmd=(python benchmarks/kernel_times.py --scene panoptic-like --presets 'light,medium,medium-guard,medium-guard:photo_enter=moved' --frames 8 --decode-backend process --threads 16 --device cuda:0 --json "$OUT/kernel_times.json") ;;
    bench-mv) cmd=(python -m codgs_warp.bench --scene panoptic-like --presets 'medium-guard,medium-guard:mv_refine=0,medium-guard:mv_refine=4,medium-guard:photo_iterations=-1' --no-flow --decode-backend process --threads 16 --device cuda:0 --json "$OUT/bench_panoptic_mv.json") ;;
    photo)  cmd=(python benchmarks/photo.py --device cuda:0 --presets 'medium-guard,medium-photo,medium-photo:{"photo_levels":2},medium-photo:{"photo_occlusion":false},medium' --json "$OUT/photo.json") ;;
    bench)  cmd=(python -m codgs_warp.bench --scene panoptic-like --presets light,medium,heavy,paper-medium --device cuda:0 --json "$OUT/bench_panoptic.json") ;;
    bench-proc) cmd=(python -m codgs_warp.bench --scene panoptic-like --presets light,medium,heavy,paper-medium --decode-backend process --threads 16 --device cuda:0 --json "$OUT/bench_panoptic_process.json") ;;
    bench-n3dv) cmd=(python -m codgs_warp.bench --scene n3dv-like --presets light,medium,heavy,paper-medium --device cuda:0 --json "$OUT/bench_n3dv.json") ;;
    bench-n3dv-proc) cmd=(python -m codgs_warp.bench --scene n3dv-like --presets light,medium,heavy,paper-medium --decode-backend process --threads 16 --device cuda:0 --json "$OUT/bench_n3dv_process.json") ;;
    sweep)  cmd=(python -m codgs_warp.bench --scene panoptic-like --presets none --sweep all --no-flow --device cuda:0 --json "$OUT/sweep_panoptic.json") ;;
    ladder) cmd=(python benchmarks/loss_ladder.py --scene panoptic-like --device cuda:0 --json "$OUT/loss_ladder_panoptic-like.json") ;;
    ladder-n3dv) cmd=(python benchmarks/loss_ladder.py --scene n3dv-like --device cuda:0 --json "$OUT/loss_ladder_n3dv-like.json") ;;
    longrun) cmd=(python tests/robustness/longrun.py --preset panoptic-like --frames "${LONGRUN_FRAMES:-300}" --device cuda:0 --check --determinism-frames 30 --quiet --json "$OUT/longrun_panoptic.json") ;;
    *) echo "unknown step $step"; continue ;;
  esac
  timeout -k 10 "$limit" "${cmd[@]}" > "$LOGS/$step.log" 2>&1
  rc=$?
  echo "$step: rc=$rc $(( $(date +%s) - t0 )) s (limit $limit s)"
  tail -n 25 "$LOGS/$step.log"
  tar -C "$(dirname "$LOGS")" -czf "$OUT/logs.tgz" logs  # logs travel as one file (few files come back)
done
