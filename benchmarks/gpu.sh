#!/usr/bin/env bash
# Runs the project's GPU measurements on a one-GPU machine and writes JSON/PNG/logs under $OUT.
# Usage: bash benchmarks/gpu.sh STEP[:SECONDS] [STEP[:SECONDS] ...]
#   STEP in: smoke tests render decode motion bench bench-proc bench-n3dv sweep longrun
#   LONGRUN_FRAMES: frames of the long run (default 300)
#   SECONDS: a time limit for that step (default 900); a step past it is stopped, its JSON keeps the rows done so far.
# Each step writes $OUT/<name>.json and a log (all logs bundled in $OUT/logs.tgz after every step); a failing step
# does not stop the others. The card's name is printed first and is in every JSON.
set -u
OUT=${OUT:-out/gpu}
LOGS=$(mktemp -d)/logs
mkdir -p "$OUT" "$LOGS"
export PYTHONUNBUFFERED=1
card=$(python -c "import warp as wp; wp.config.log_level = wp.LOG_WARNING; wp.init(); print(wp.get_device('cuda:0').name.replace(' ', '_'))" 2>/dev/null || echo unknown)
echo "card: $card"
for spec in "$@"; do
  step=${spec%%:*}
  limit=900
  [[ "$spec" == *:* ]] && limit=${spec#*:}
  t0=$(date +%s)
  case "$step" in
    smoke)  cmd=(python -m pytest -q tests/test_render.py tests/test_kabsch.py tests/test_motion.py tests/test_synth.py -k cuda -p no:cacheprovider) ;;
    tests)  cmd=(python -m pytest -q tests --ignore=tests/test_notebooks.py -k cuda -p no:cacheprovider -o faulthandler_timeout=120) ;;
    render) cmd=(python benchmarks/render.py --device cuda:0 --json "$OUT/render.json") ;;
    decode) cmd=(python benchmarks/decode.py --cams 27 --width 640 --height 360 --frames 30 --threads 1,4,8,16 --backend thread,process --consumer-ms 10 --json "$OUT/decode.json") ;;
    motion) cmd=(python benchmarks/motion.py --device cuda:0 --no-cpu-check --json "$OUT/motion.json") ;;
    bench)  cmd=(python -m codgs_warp.bench --scene panoptic-like --presets light,medium,heavy --device cuda:0 --json "$OUT/bench_panoptic.json") ;;
    bench-proc) cmd=(python -m codgs_warp.bench --scene panoptic-like --presets light,medium --no-flow --decode-backend process --threads 16 --device cuda:0 --json "$OUT/bench_panoptic_process.json") ;;
    bench-n3dv) cmd=(python -m codgs_warp.bench --scene n3dv-like --presets light,medium,heavy --device cuda:0 --json "$OUT/bench_n3dv.json") ;;
    sweep)  cmd=(python -m codgs_warp.bench --scene panoptic-like --presets none --sweep all --no-flow --device cuda:0 --json "$OUT/sweep_panoptic.json") ;;
    longrun) cmd=(python tests/robustness/longrun.py --preset panoptic-like --frames "${LONGRUN_FRAMES:-300}" --device cuda:0 --check --determinism-frames 30 --quiet --json "$OUT/longrun_panoptic.json") ;;
    *) echo "unknown step $step"; continue ;;
  esac
  timeout -k 10 "$limit" "${cmd[@]}" > "$LOGS/$step.log" 2>&1
  rc=$?
  echo "$step: rc=$rc $(( $(date +%s) - t0 )) s (limit $limit s)"
  tail -n 25 "$LOGS/$step.log"
  tar -C "$(dirname "$LOGS")" -czf "$OUT/logs.tgz" logs  # logs travel as one file (few files come back)
done
