"""Gradient tuning of the nominal capture from the paper's default gains.

Starts from the scenario's Impedance gains (the Table 2 row m_T = 10, c_T = 500, k_T = 0.5,
1:50:0.05) and tunes the six Impedance gains (shared by both arms) with Adam on Eq. 15's J
plus the Section 4.1 penalties, by reverse-mode autodiff through the whole nominal
capture. Writes history.csv, best.toml, summary.json and J_vs_iteration.png to --out; the
grid's best J (runs/grid/best.toml, when `diffcapture grid` has been run) is the line on
the plot.

    python experiments/tune_nominal.py                       # 60 s, 40 iterations (GPU)
    python experiments/tune_nominal.py --duration 2 --iterations 5   # a CPU smoke run
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from diffcapture import (Scenario, TargetInitialState, TuneOptions, Tuner,  # noqa: E402
                         build_model, gains_toml_text, load_gains, make_gains, plot_history,
                         stack_gains, tables_from_gains, write_history_csv)

GRID_BEST = Path("runs") / "grid" / "best.toml"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/tune_nominal")
    p.add_argument("--duration", type=float, default=None, help="s (default 60)")
    p.add_argument("--chunk-steps", type=int, default=None,
                   help="steps per checkpointed chunk (default: the scenario's)")
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument("--tune-base-pd", action="store_true")
    args = p.parse_args(argv)

    scenario = Scenario()
    options = TuneOptions(iterations=args.iterations, learning_rate=args.lr,
                          duration=args.duration, chunk_steps=args.chunk_steps,
                          tune_base_pd=args.tune_base_pd)
    tuner = Tuner(build_model(scenario), options)
    starts = stack_gains([make_gains(scenario)])
    ic = TargetInitialState.from_scenario(scenario)
    result = tuner.run(starts, ic, progress=lambda k, m: print(
        f"iteration {k:3d}: J = {m['J'][0]:.5g}, penalty = {m['penalty'][0]:.5g}, "
        f"|grad| = {m['grad_norm'][0]:.3g}", flush=True))
    reference = None
    if GRID_BEST.exists():
        reference = float(tuner.evaluate(stack_gains([load_gains(GRID_BEST, scenario)]),
                                         ic)["J"][0])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_history_csv(result, out / "history.csv")
    plot_history(result, out / "J_vs_iteration.png", reference)
    k = int(result.best_iteration[0])
    best = result.metrics_at(0, k)
    (out / "best.toml").write_text(gains_toml_text(
        tables_from_gains(result.best_gains()),
        f"experiments/tune_nominal.py: J {best['J']:.6g} at iteration {k}"))
    summary = {"initial": result.metrics_at(0, 0), "best": best, "grid_best_J": reference,
               "stopped": result.messages[0], "compile_s": result.compile_s,
               "seconds_per_iteration": float(np.median(result.iteration_s)),
               "device": jax.devices()[0].device_kind}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"J {summary['initial']['J']:.5g} -> {best['J']:.5g} (iteration {k}); "
          f"grid's best J: {reference}; wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
