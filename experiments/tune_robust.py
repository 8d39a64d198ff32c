"""Robust gradient tuning: the objective averaged over a set of target initial states, and
the applicability map of the result against the grid's best set.

The tuned gains minimise the mean over the initial states (speed x rate, head-on by
default: Table 3's corners and centre) of J + the Section 4.1 penalties, which rewards
gains that pass over more of the range rather than only at the nominal case. The result
and the grid's best set (runs/grid/best.toml if it exists, else the scenario's gains) are
then both mapped over Table 3's layout, and the number of passing cells is compared.

    python experiments/tune_robust.py                                # 60 s (GPU)
    python experiments/tune_robust.py --duration 2 --iterations 2 --speeds 5,10 --rates 1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from diffcapture import (BASE_PD_FIELDS, IMPEDANCE_FIELDS, Scenario, TuneOptions,  # noqa: E402
                         Tuner, build_model, gains_toml_text, ic_grid, load_gains, make_gains,
                         plot_history, run_applicability, stack_gains, table3_layout,
                         tables_from_gains, write_applicability_outputs, write_history_csv)

GRID_BEST = Path("runs") / "grid" / "best.toml"


def flat_row(gains) -> dict[str, float]:
    """One gain set as a flat row (both arms share the impedance set)."""
    row = {f: float(np.asarray(getattr(gains.impedance, f)).ravel()[0]) for f in IMPEDANCE_FIELDS}
    row.update({f: float(np.asarray(getattr(gains.base_pd, f))) for f in BASE_PD_FIELDS})
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/tune_robust")
    p.add_argument("--speeds", default="2.5,7.5,12.5", help="cm/s")
    p.add_argument("--rates", default="0.5,1.5,3", help="deg/s")
    p.add_argument("--directions", default="180", help="deg (180: head-on)")
    p.add_argument("--duration", type=float, default=None, help="s (default 60)")
    p.add_argument("--chunk-steps", type=int, default=None,
                   help="steps per checkpointed chunk (default: the scenario's)")
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument("--no-map", action="store_true", help="skip the applicability maps")
    args = p.parse_args(argv)

    scenario = Scenario()
    grid_best = (load_gains(GRID_BEST, scenario) if GRID_BEST.exists()
                 else make_gains(scenario))
    label = "grid best" if GRID_BEST.exists() else "scenario default"
    ics = ic_grid(*[[float(x) for x in a.split(",")]
                    for a in (args.speeds, args.rates, args.directions)])
    options = TuneOptions(iterations=args.iterations, learning_rate=args.lr,
                          duration=args.duration,
                          chunk_steps=args.chunk_steps)
    tuner = Tuner(build_model(scenario), options)
    starts = stack_gains([grid_best])
    result = tuner.run(starts, ics, progress=lambda k, m: print(
        f"iteration {k:3d}: mean J = {m['J'][0]:.5g}, mean penalty = {m['penalty'][0]:.5g}, "
        f"passing {m['pass_fraction'][0]:.0%} of the states", flush=True))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_history_csv(result, out / "history.csv")
    plot_history(result, out / "J_vs_iteration.png", float(result.history["J"][0, 0]),
                 reference_label=f"{label} set (the start), mean over the states")
    k = int(result.best_iteration[0])
    best = result.metrics_at(0, k)
    tuned = result.best_gains()
    (out / "best.toml").write_text(gains_toml_text(
        tables_from_gains(tuned), f"experiments/tune_robust.py: mean J {best['J']:.6g} over "
                                  f"{ics.vx.shape[0]} target initial states"))
    summary = {"start": label, "initial": result.metrics_at(0, 0), "best": best,
               "stopped": result.messages[0], "compile_s": result.compile_s,
               "seconds_per_iteration": float(np.median(result.iteration_s)),
               "device": jax.devices()[0].device_kind}
    if not args.no_map:
        res = run_applicability([(label, flat_row(grid_best)), ("robust tuned", flat_row(tuned))],
                                scenario, table3_layout(), duration=args.duration)
        maps = write_applicability_outputs(res, scenario, out, stem="table3_comparison")
        summary["table3_passing_cells"] = maps.get("n_passed")
        print(Path(out / "table3_comparison.md").read_text())
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    print(f"mean J {summary['initial']['J']:.5g} -> {best['J']:.5g}; wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
