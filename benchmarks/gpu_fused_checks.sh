#!/usr/bin/env bash
# The fused planar dynamics' two open GPU measurements, in one go: one forward-mode
# gradient of the full 60 s capture (issue 18's 8 s target; gpu_dynamics.sh estimates it
# from 1 000 steps), and the run-to-run reproducibility of a 960-rollout batch
# (determinism.py; MJX's stages do not repeat bit for bit on a GPU). About 4 minutes on
# one H200. Usage: bash benchmarks/gpu_fused_checks.sh OUT_DIR
set -u
source "$(dirname "$0")/gpu_env.sh"
python3 benchmarks/tune_speed.py --duration 60 --float32 --repeats 1 --gradient forward \
  --set simulation.dynamics=fused --out "$out/tune_speed-60s-forward-dynamics-fused.json" \
  2>&1 | tail -4
python3 benchmarks/determinism.py --set simulation.dynamics=fused --tag dynamics-fused \
  --out "$out" 2>&1 | tail -2
