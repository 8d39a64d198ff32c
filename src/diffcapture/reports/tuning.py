"""The files of `diffcapture tune`: history.csv, J_vs_iteration.png, summary.json and
best.toml."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.conditions import TargetInitialState
from diffcapture.gains_io import gains_toml_text, tables_from_gains
from diffcapture.plots.tuning import plot_history
from diffcapture.reports.common import GAIN_UNITS, record_files, write_readme, write_text
from diffcapture.requirements import MARGIN_DEFINITIONS
from diffcapture.scenario import Scenario
from diffcapture.scenario_io import scenario_to_dict
from diffcapture.tune import TuneResult


def write_history_csv(result: TuneResult, path: str | Path) -> None:
    """One row per (iteration, start) that was evaluated (`TuneResult.rows`)."""
    rows = result.rows()
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["iteration"])
    writer.writeheader()
    writer.writerows(rows)
    write_text(Path(path), buf.getvalue())


def write_tune_outputs(out: Path, result: TuneResult, scenario: Scenario, *,
                       starts: list[str], n_given: int, ics: TargetInitialState,
                       duration: float, reference: dict | None) -> dict:
    """Writes the tuning run's files into `out` and returns summary.json's content
    (`best` is None, and no best.toml is written, when no start reached a finite
    objective)."""
    options, space = result.options, result.space
    n = result.n_starts
    n_ics = int(ics.vx.shape[0])
    dtype = ics.vx.dtype
    write_history_csv(result, out / "history.csv")
    record_files([out / "J_vs_iteration.png"])
    plot_history(result, out / "J_vs_iteration.png",
                 reference["J"] if reference else None)
    i = result.best_start
    summary = {
        "options": asdict(options), "tuned_parameters": list(space.names),
        "starts": list(starts) + [f"perturbation {j} of the first start"
                                  for j in range(1, n - n_given + 1)],
        "n_target_initial_states": n_ics,
        "target_initial_states": {k: np.asarray(getattr(ics, k)).tolist()
                                  for k in ("vx", "vy", "rate")},
        "duration_s": duration, "device": jax.devices()[0].device_kind,
        "dtype": jnp.dtype(dtype).name,
        "compile_s": result.compile_s,
        "seconds_per_iteration": float(np.median(result.iteration_s)),
        "per_start": [{"best_iteration": int(result.best_iteration[j]),
                       "stopped": result.messages[j],
                       **({} if result.best_iteration[j] < 0 else
                          {"best": result.metrics_at(j, int(result.best_iteration[j]))})}
                      for j in range(n)],
        "grid_best": reference,
        "units": {"gains": GAIN_UNITS, "J": "dimensionless (Eq. 15)",
                  "loss": "J + penalty, dimensionless", "penalty": "dimensionless",
                  "margins": "fractions of each requirement's threshold",
                  "margin_definitions": MARGIN_DEFINITIONS,
                  "target_initial_states": {"vx": "m/s", "vy": "m/s", "rate": "rad/s"},
                  "duration_s": "s", "compile_s": "s", "seconds_per_iteration": "s",
                  "options.learning_rate": "per iteration, in natural-log-gain space"},
        "scenario": scenario_to_dict(scenario),
    }
    write_readme(out, "`diffcapture tune`: gradient tuning of the gains", {
        "history.csv": "one row per (iteration, start): gains, J, penalty, loss, margins",
        "J_vs_iteration.png": "J against iteration for every start (the grid's best as a "
                              "line when given)",
        "summary.json": "options, starts, the best iterate of each start and overall, "
                        "device, compile and iteration times, units, the scenario",
        "best.toml": "the best gains as a gains file (--gains, --start); absent when no "
                     "start reached a finite objective"})
    if i < 0:
        summary["best"] = None
        write_text(out / "summary.json", json.dumps(summary, indent=2, default=str))
        return summary
    best = result.metrics_at(i, int(result.best_iteration[i]))
    first = result.metrics_at(i, 0)
    summary["best"] = best
    summary["best"]["initial_J"] = first["J"]
    summary["best"]["initial_loss"] = first["loss"]
    write_text(out / "summary.json", json.dumps(summary, indent=2, default=str))
    comment = (f"Gains tuned by `diffcapture tune` (start {i}, iteration {best['iteration']}).\n"
               f"J = {best['J']:.6g} (from {first['J']:.6g}), penalty = {best['penalty']:.6g}, "
               f"over {n_ics} target initial state(s), {duration:g} s.\n"
               "Load with --scenario (shared gains) or as a gains file.")
    write_text(out / "best.toml", gains_toml_text(tables_from_gains(result.best_gains()),
                                                  comment))
    return summary
