#!/usr/bin/env bash
# The time loop's cost on one GPU, for issue 18's batch-1 target: the fused rollout's
# step at batch 1 (numpy + C MuJoCo baseline in the first file) with the scan plain and
# with four controller periods an iteration (simulation.scan_unroll); with the faster of
# the two (an unrolled loop only where it saves more than 10 %), the Table 2 grid with
# the 10 x 10 map and the forward-mode gradient of the full 60 s capture (its primal
# shared, then once per tangent); then eight periods an
# iteration, XLA's while loops captured in the CUDA graph as well, and two periods an
# iteration; with the fastest of all five, the step profile (HLO, trace). An unrolled
# iteration compiles for about as many times longer as it runs periods (2.8 times for
# four on the 2-core CPU), so the grid and the gradient get limits that fit an unroll of
# four.
# Each command runs under its own limit and under what is left of WALL_S (default 560),
# so a slow compilation cannot take the others with it.
# The controller every two and every four steps (controller.period_steps, both accepted
# by the convergence study of docs/benchmarks.md) is timed among the loop variants
# (every two steps with four periods an iteration, so that it is compared with unroll4,
# the loop form expected to win) and, if time is left at the end, the grid and the
# gradient every two steps; a period changes the control law, so it is compared, never
# chosen for the other commands.
# With BASE_SRC set to another copy of the package's src folder (for instance
# `git archive COMMIT src | tar -x -C DIR`, then BASE_SRC=DIR/src), the plain variant is
# also timed with that code right after this one's, as "base", so one call compares two
# commits on one machine; the later commands use this code.
# Output: OUT_DIR/log.txt (each command's output, then each variant's batch-1 step time)
# and the benchmarks' JSON files.
# BASELINE_STEPS (default 1000) sets the baseline's steps a process; 0 skips it, for a
# short call.
# Usage: [WALL_S=560] [BASE_SRC=DIR/src] [BASELINE_STEPS=N] bash benchmarks/gpu_loop.sh OUT_DIR
set -u
here=$(dirname "$0")
source "$here/gpu_env.sh"
wall=${WALL_S:-560}  # seconds since the script started, for `run` (gpu_env.sh)
fused="--set simulation.dynamics=fused"
tp="python3 $here/throughput.py --batches 1 --steps 1000 --repeats 3 $fused"
# fastest VARIANT...: logs each variant's batch-1 step (and base's, period2's and
# period4's where measured) and prints the fastest of VARIANT... (plain if none finished,
# or if none beats plain by more than 10 %).
fastest() {
  python3 - "$out" "$@" 2>> "$log" <<'PY'
import glob, json, sys
out, variants = sys.argv[1], sys.argv[2:]
compared = ["base", "period2", "period4"]  # another commit or control law: never chosen
us = {}
for v in compared + variants:
    for f in glob.glob(f"{out}/throughput-*-loop-{v}.json"):
        try:  # a run cut short may leave a file without its batch-1 row
            rows = json.load(open(f))["runs"][0]["forward"]
            us[v] = next(r for r in rows if r["batch"] == 1)["step_latency_ms"] * 1e3
        except (OSError, ValueError, LookupError, StopIteration):
            pass
with open(f"{out}/log.txt", "a") as log:
    for v in variants + [v for v in compared if v in us]:
        print(f"batch-1 step, {v}: " + (f"{us[v]:.2f} us" if v in us else "no result"),
              file=log)
chosen = {v: us[v] for v in variants if v in us}
best = min(chosen, key=chosen.get) if chosen else "plain"
# Another loop form compiles for longer (an unroll of four: 2.7 times the grid's compile
# time on an H200, and forward-mode gradients past 240 s), so it is chosen only where it
# beats the plain loop by more than a tenth.
if "plain" in chosen and chosen[best] > 0.9 * chosen["plain"]:
    best = "plain"
print(best)
PY
}
# choose VARIANT: sets $best, and $extra_flags and $extra_set for the commands after it.
choose() {
  best=${1:-plain}
  echo "fastest: $best" >> "$log"
  extra_flags=""; extra_set=""
  case $best in
    unroll2) extra_set="--set simulation.scan_unroll=2";;
    unroll4) extra_set="--set simulation.scan_unroll=4";;
    unroll8) extra_set="--set simulation.scan_unroll=8";;
    graph) extra_flags=$while_graph_flag;;
  esac
}
# The variant expected to gain most (four periods an iteration: about 12 of the 16 us a
# batch-1 iteration costs, docs/benchmarks.md) comes first, then the grid and the
# gradient with the faster loop, so a call cut short still answers the targets; the
# controller every two steps, eight periods an iteration, the other variants and the
# profile follow.
run 100 "" $tp --baseline-steps "${BASELINE_STEPS:-1000}" --tag loop-plain --out "$out"
run 120 "" $tp --set simulation.scan_unroll=4 --tag loop-unroll4 --out "$out"
choose "$(fastest plain unroll4)"
run 120 "$extra_flags" python3 $here/sweep_speed.py --map 10 10 $fused $extra_set \
  --tag fused-loop-$best --out "$out"
run 240 "$extra_flags" python3 $here/tune_speed.py --duration 60 --float32 --repeats 1 \
  --gradient forward $fused $extra_set --out "$out/tune_speed-60s-forward-fused-loop-$best.json"
# The same gradient with the undifferentiated rollout beside each tangent
# (TuneOptions.forward_primal): 51 kernels a loop iteration against 80 on an H200 target.
run 240 "$extra_flags" python3 $here/tune_speed.py --duration 60 --float32 --repeats 1 \
  --gradient forward --forward-primal per_direction $fused $extra_set \
  --out "$out/tune_speed-60s-forward-per-direction-fused-loop-$best.json"
run 120 "" $tp --period-steps 2 --set simulation.scan_unroll=4 --tag loop-period2 --out "$out"
run 150 "" $tp --set simulation.scan_unroll=8 --tag loop-unroll8 --out "$out"
if [[ -n ${BASE_SRC:-} ]]; then
  PYTHONPATH="$BASE_SRC${PYTHONPATH:+:$PYTHONPATH}" run 100 "" $tp --tag loop-base --out "$out"
fi
run 60 "$while_graph_flag" $tp --tag loop-graph --out "$out"
run 100 "" $tp --period-steps 4 --tag loop-period4 --out "$out"
run 150 "" $tp --set simulation.scan_unroll=2 --tag loop-unroll2 --out "$out"
choose "$(fastest plain unroll4 unroll8 graph unroll2)"
run 120 "$extra_flags" python3 $here/profile_step.py --stages step --steps 1000 --repeats 3 \
  --trace $fused $extra_set --hlo-out "$out/hlo" --tag fused-loop-$best --out "$out"
gzip -rq "$out/hlo" 2>/dev/null
# The controller every two steps, with the loop's fastest form, while time is left.
p2="--set controller.period_steps=2"
run 120 "$extra_flags" python3 $here/sweep_speed.py --map 10 10 $fused $extra_set $p2 \
  --tag fused-period2-loop-$best --out "$out"
run 240 "$extra_flags" python3 $here/tune_speed.py --duration 60 --float32 --repeats 1 \
  --gradient forward $fused $extra_set $p2 \
  --out "$out/tune_speed-60s-forward-fused-period2-loop-$best.json"
echo "## done at ${SECONDS} s" >> "$log"
