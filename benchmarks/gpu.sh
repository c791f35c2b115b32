#!/usr/bin/env bash
# Runs the project's GPU measurements on a one-GPU machine and writes JSON/PNG/logs under $OUT.
# Usage: bash benchmarks/gpu.sh STEP [STEP ...]   with STEP in: smoke render decode motion bench
# Each step writes $OUT/<step>.json and a log (bundled in $OUT/logs.tgz); a failing step does not stop the others.
set -u
OUT=${OUT:-out/gpu}
LOGS=$(mktemp -d)/logs
mkdir -p "$OUT" "$LOGS"
export PYTHONUNBUFFERED=1
card=$(python -c "import warp as wp; wp.config.quiet=True; wp.init(); print(wp.get_device('cuda:0').name.replace(' ', '_'))" 2>/dev/null || echo unknown)
echo "card: $card"
for step in "$@"; do
  t0=$(date +%s)
  case "$step" in
    smoke)  python -m pytest -q tests/test_render.py tests/test_kabsch.py tests/test_motion.py tests/test_synth.py -k "cuda" -p no:cacheprovider ;;
    render) python benchmarks/render.py --device cuda:0 --json "$OUT/render.json" ;;
    decode) python benchmarks/decode.py --cams 27 --width 640 --height 360 --frames 30 --threads 1,4,8,16 --backend thread,process --consumer-ms 10 --json "$OUT/decode.json" ;;
    motion) python benchmarks/motion.py --device cuda:0 --no-cpu-check --json "$OUT/motion.json" ;;
    bench)  python -m codgs_warp.bench --scene panoptic-like --presets light,medium,heavy --device cuda:0 --json "$OUT/bench_panoptic.json" ;;
    bench-n3dv) python -m codgs_warp.bench --scene n3dv-like --presets light,medium,heavy --device cuda:0 --json "$OUT/bench_n3dv.json" ;;
    sweep)  python -m codgs_warp.bench --scene panoptic-like --presets none --sweep all --no-flow --device cuda:0 --json "$OUT/sweep_panoptic.json" ;;
    *) echo "unknown step $step"; continue ;;
  esac > "$LOGS/$step.log" 2>&1
  echo "$step: rc=$? $(( $(date +%s) - t0 )) s"
  tail -n 25 "$LOGS/$step.log"
  tar -C "$(dirname "$LOGS")" -czf "$OUT/logs.tgz" logs  # logs travel as one file (few files come back)
done
