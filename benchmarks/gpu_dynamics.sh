#!/usr/bin/env bash
# MJX's stages against the fused planar dynamics (simulation.dynamics) on one GPU, in one
# go: the step's kernels (in the compiled program and in a profiler trace) and latency at
# batch 1, throughput at batch 65 536, the forward-mode gradient at batch 1 and the
# Table 2 grid. It took 596 s on one H200 (2026-12-20), most of it compiling;
# DYNAMICS=fused (or mjx) runs one half.
# Usage: [DYNAMICS="fused mjx"] bash benchmarks/gpu_dynamics.sh OUT_DIR
set -u
source "$(dirname "$0")/gpu_env.sh"
for dyn in ${DYNAMICS:-fused mjx}; do
  python3 benchmarks/profile_step.py --stages step --steps 1000 --repeats 3 --trace \
    --set simulation.dynamics=$dyn --tag dynamics-$dyn --out "$out" 2>&1 | tail -3
done
for dyn in ${DYNAMICS:-fused mjx}; do
  python3 benchmarks/throughput.py --batches 1,65536 --steps 1000 --repeats 3 \
    --gradient-batches 1 --gradient-modes forward --gradient-steps 1000 \
    --set simulation.dynamics=$dyn --tag dynamics-$dyn --out "$out" 2>&1 | tail -4
  python3 benchmarks/sweep_speed.py --map 10 10 --set simulation.dynamics=$dyn \
    --tag dynamics-$dyn --out "$out" 2>&1 | tail -3
done
