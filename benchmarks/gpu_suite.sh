#!/usr/bin/env bash
# The GPU measurements behind README's tables, in one go (about 8 minutes on one H100).
# Usage: bash benchmarks/gpu_suite.sh OUT_DIR
set -u
source "$(dirname "$0")/gpu_env.sh"
python3 benchmarks/throughput.py --batches 1,32768 --steps 1000 --baseline-steps 0 \
  --tag jacobians --out "$out" 2>&1 | tail -3
python3 benchmarks/sweep_speed.py --map 100 100 --out "$out" 2>&1 | tail -3
for mode in forward reverse; do
  python3 benchmarks/tune_speed.py --duration 60 --float32 --repeats 1 --gradient $mode \
    --out "$out/tune_speed-60s-$mode.json" 2>&1 | tail -4
done
