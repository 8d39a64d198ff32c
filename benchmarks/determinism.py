"""Run-to-run reproducibility of a batch on one device: the same gain sets on the same
initial states, rolled out several times in one process, compared bit for bit.

    python benchmarks/determinism.py --out benchmarks/results                 # GPU
    XLA_FLAGS="$XLA_FLAGS --xla_gpu_deterministic_ops=true" \\
        python benchmarks/determinism.py --tag deterministic-ops              # GPU, again
    python benchmarks/determinism.py --sets 2 --duration 2 --tag cpu-scale    # CPU
    python benchmarks/determinism.py --set simulation.dynamics=fused --tag fused

Why: a search seeded the same way should take the same path. A GPU may sum in a
different order from one launch to the next (atomic scatter-adds), and a 60 s capture
with contact amplifies a last-bit difference, so two evaluations of the same batch can
disagree in Eq. 15's J and even in a verdict, and a CMA-ES run, which ranks candidates by
those numbers, then parts from its own repeat after a generation. This script measures it:
--sets random impedance+pd gain sets (a fixed seed) on the 30 Table 3-layout cells,
actuator limits on and the smooth saturation of the tuning objective, --repeats times
through one compiled program. Output, under --out: determinism-<device>-<date>[-<tag>].json
with, for each repeat after the first, the elements whose accumulators differ at all from
the first repeat's, the largest relative difference of J, the verdicts that flip, and the
wall time of each repeat (the first includes compilation); XLA_FLAGS is recorded, so the
same script run with `--xla_gpu_deterministic_ops=true` says what determinism costs.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import time
from pathlib import Path

import numpy as np


def _args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=32, help="random gain sets (>= 1)")
    ap.add_argument("--repeats", type=int, default=3, help="evaluations (>= 2)")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds (default: the scenario's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    metavar="SECTION.KEY=VALUE",
                    help="scenario override, e.g. simulation.dynamics=fused (repeatable)")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args(argv)
    for name, ok, allowed in (("--sets", args.sets >= 1, "an integer >= 1"),
                              ("--repeats", args.repeats >= 2, "an integer >= 2"),
                              ("--duration", args.duration is None or args.duration > 0,
                               "a number of seconds > 0")):
        if not ok:
            ap.exit(2, f"{name}: {getattr(args, name[2:])!r} is out of range: allowed "
                       f"{allowed}\n")
    return args


def compare(first, other) -> dict:
    """How the repeat `other` differs from `first` (each: (accumulator leaves, J,
    passed)): elements with any differing accumulator bit, the largest |dJ| / |J|, and
    the verdicts that differ, with the median and 90th percentile of |dJ| / |J|."""
    leaves0, J0, passed0 = first
    leaves1, J1, passed1 = other
    n = J0.shape[0]
    differ = np.zeros(n, bool)
    for a, b in zip(leaves0, leaves1):
        a, b = np.asarray(a).reshape(n, -1), np.asarray(b).reshape(n, -1)
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        differ |= ~same.all(1)
    finite = np.isfinite(J0) & np.isfinite(J1)
    rel = np.abs(J1 - J0)[finite] / np.maximum(np.abs(J0[finite]), np.finfo(float).tiny)
    q = (lambda p: float(np.quantile(rel, p)) if rel.size else 0.0)
    return {"elements_differing": int(differ.sum()),
            "max_relative_J_difference": float(rel.max()) if rel.size else 0.0,
            "median_relative_J_difference": q(0.5), "p90_relative_J_difference": q(0.9),
            "elements_J_differing_over_1e-3": int((rel > 1e-3).sum()),
            "verdicts_flipped": int((passed0 != passed1).sum())}


def main(argv=None) -> dict:
    args = _args(argv)
    import jax

    from diffcapture import (Scenario, apply_overrides, evaluate, gains_of, make_gains,
                             random_params, run_batch, run_environment, search_space,
                             table3_layout, target_states)

    scenario = apply_overrides(Scenario(), args.overrides)
    scenario = scenario.replace(actuators=dataclasses.replace(scenario.actuators,
                                                              limits=True))
    space = search_space("impedance+pd", scenario.arms.n_arms)
    gains = gains_of(space, random_params(space, args.sets, args.seed),
                     make_gains(scenario))
    d, s, r = table3_layout().states()
    m = len(d)
    gains = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), m, axis=0), gains)
    ics = target_states(np.tile(d, args.sets), np.tile(s, args.sets),
                        np.tile(r, args.sets))
    repeats, wall_s = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        run = run_batch(scenario, gains, ics, duration=args.duration, saturation="smooth")
        ev = evaluate(run.result, scenario)
        wall_s.append(time.perf_counter() - t0)
        leaves = jax.tree_util.tree_leaves(jax.device_get(run.result.accumulators_tree()))
        repeats.append((leaves, np.asarray(ev.J, float), np.asarray(ev.passed)))
    diffs = [compare(repeats[0], other) for other in repeats[1:]]
    dev = jax.devices()[0]
    result = {"benchmark": "run-to-run reproducibility of one batch", **run_environment(),
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "batch": {"gain_sets": args.sets, "space": "impedance+pd",
                        "states": "Table 3 layout (30 cells)", "elements": args.sets * m,
                        "duration_s": args.duration or scenario.simulation.duration,
                        "actuator_limits": "on", "saturation": "smooth",
                        "overrides": list(args.overrides),
                        "dynamics": scenario.simulation.dynamics},
              "wall_s": wall_s, "compile_and_first_s": wall_s[0],
              "repeat_s_after_compile": float(np.mean(wall_s[1:])),
              "versus_first_repeat": diffs,
              "bitwise_reproducible": all(x["elements_differing"] == 0 for x in diffs),
              "args": vars(args)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"determinism-{dev.device_kind.replace(' ', '-')}-{datetime.date.today()}"
    stem += f"-{args.tag}" if args.tag else ""
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: result[k] for k in ("device", "xla_flags", "repeat_s_after_compile",
                                              "versus_first_repeat",
                                              "bitwise_reproducible")}))
    return result


if __name__ == "__main__":
    main()
