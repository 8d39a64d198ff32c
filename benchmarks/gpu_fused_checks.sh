#!/usr/bin/env bash
# The fused planar dynamics' run-to-run reproducibility on one GPU: a 960-rollout batch
# evaluated three times through one compiled program (determinism.py; MJX's stages do
# not repeat bit for bit on a GPU). The fused path's latency numbers, the 60 s
# forward-mode gradient among them, are in gpu_latency.sh.
# Usage: bash benchmarks/gpu_fused_checks.sh OUT_DIR
set -u
source "$(dirname "$0")/gpu_env.sh"
python3 benchmarks/determinism.py --set simulation.dynamics=fused --tag dynamics-fused \
  --out "$out" 2>&1 | tail -2
