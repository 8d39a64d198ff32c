"""Multi-start gradient tuning: several Table 2 sets tuned at once as one vmapped batch.

Each start is a Table 2 gain set (by default one of each m_T group and damping ratio:
sets 1, 8, 15, 22, 29 and 35); every start follows its own Adam trajectory, a start whose
gradient turns non-finite stops alone, and the best iterate over all starts is returned.
Writes history.csv (one row per iteration and start), best.toml, summary.json and a plot
of J against iteration for every start.

    python experiments/tune_multistart.py                       # 60 s (GPU)
    python experiments/tune_multistart.py --duration 2 --iterations 3 --sets 1,15
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from diffcapture import (Scenario, TargetInitialState, TuneOptions, Tuner,  # noqa: E402
                         build_model, gains_toml_text, plot_history, stack_gains,
                         table2_gains, tables_from_gains, write_history_csv)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/tune_multistart")
    p.add_argument("--sets", default="1,8,15,22,29,35", help="Table 2 set numbers")
    p.add_argument("--duration", type=float, default=None, help="s (default 60)")
    p.add_argument("--chunk-steps", type=int, default=None,
                   help="steps per checkpointed chunk (default: the scenario's)")
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--lr", type=float, default=0.05)
    args = p.parse_args(argv)

    scenario = Scenario()
    sets = [int(x) for x in args.sets.split(",")]
    starts = stack_gains([table2_gains(k, scenario) for k in sets])
    options = TuneOptions(iterations=args.iterations, learning_rate=args.lr,
                          duration=args.duration,
                          chunk_steps=args.chunk_steps)
    tuner = Tuner(build_model(scenario), options)
    result = tuner.run(starts, TargetInitialState.from_scenario(scenario),
                       progress=lambda k, m: print(
                           f"iteration {k:3d}: J per start " + " ".join(
                               f"{j:.4g}" for j in m["J"]), flush=True))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_history_csv(result, out / "history.csv")
    plot_history(result, out / "J_vs_iteration.png")
    i = result.best_start
    per_start = []
    for j, k in enumerate(sets):
        b = int(result.best_iteration[j])
        per_start.append({"table2_set": k, "initial_J": float(result.history["J"][0, j]),
                          "best_J": None if b < 0 else float(result.history["J"][b, j]),
                          "best_loss": None if b < 0 else float(result.history["loss"][b, j]),
                          "best_iteration": b, "stopped": result.messages[j]})
        print(f"set {k:2d}: J {per_start[-1]['initial_J']:.5g} -> {per_start[-1]['best_J']}")
    best = result.metrics_at(i, int(result.best_iteration[i]))
    (out / "best.toml").write_text(gains_toml_text(
        tables_from_gains(result.best_gains()),
        f"experiments/tune_multistart.py: from Table 2 set {sets[i]}, J {best['J']:.6g}"))
    (out / "summary.json").write_text(json.dumps(
        {"per_start": per_start, "best_start_table2_set": sets[i], "best": best,
         "compile_s": result.compile_s,
         "seconds_per_iteration": float(np.median(result.iteration_s)),
         "device": jax.devices()[0].device_kind}, indent=2))
    print(f"best: from set {sets[i]}, J = {best['J']:.5g}; wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
