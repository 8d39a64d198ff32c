#!/usr/bin/env bash
# Issue 18's latency numbers for the fused planar dynamics on one GPU, each command under
# its own time limit so that one slow compilation cannot take the others with it, the
# targets first: throughput at batch 1 and 65 536 with the numpy + C MuJoCo baseline,
# the Table 2 grid and 10 x 10 map, one forward-mode gradient of the full 60 s capture;
# then the step's kernels (compiled program, optimised HLO under OUT_DIR/hlo, profiler
# trace with each event's name and busy time), batch 1 with the time loop captured in
# the CUDA graph, and the rollout with two steps a scan iteration (its compilation may be
# slow). About 10 minutes; each command's output goes to OUT_DIR/log.txt.
# Usage: bash benchmarks/gpu_latency.sh OUT_DIR
set -u
source "$(dirname "$0")/gpu_env.sh"
fused="--set simulation.dynamics=fused"
run 100 "" python3 benchmarks/throughput.py --batches 1,65536 --steps 1000 --repeats 3 \
  --gradient-batches 1 --gradient-modes forward --gradient-steps 1000 --baseline-steps 1000 \
  $fused --tag dynamics-fused-latency --out "$out"
run 90 "" python3 benchmarks/sweep_speed.py --map 10 10 $fused --tag dynamics-fused-latency \
  --out "$out"
# Its first call compiled for more than 80 s on one H200 (2026-12-20).
run 150 "" python3 benchmarks/tune_speed.py --duration 60 --float32 --repeats 1 \
  --gradient forward $fused --out "$out/tune_speed-60s-forward-dynamics-fused.json"
run 150 "" python3 benchmarks/profile_step.py --stages step --steps 1000 --repeats 3 --trace \
  $fused --hlo-out "$out/hlo" --tag dynamics-fused-latency --out "$out"
gzip -rq "$out/hlo" 2>/dev/null
# The whole time loop as one CUDA graph (while loops captured too), batch 1 only.
run 60 "$while_graph_flag" python3 benchmarks/throughput.py --batches 1 --steps 1000 \
  --repeats 3 $fused --tag dynamics-fused-while-graph --out "$out"
run 120 "" python3 benchmarks/profile_step.py --stages step --steps 1000 --repeats 3 \
  --unroll 2 $fused --hlo-out "$out/hlo-unroll2" --tag dynamics-fused-unroll2 --out "$out"
gzip -rq "$out/hlo-unroll2" 2>/dev/null
