"""Wall time of the full Table 2 grid and of a fine applicability map (issue: grid).

    python benchmarks/sweep_speed.py --map 100 100 --out benchmarks/results

Each sweep runs twice in one process: the first call compiles (its extra time is
reported as compile time), the second is the timed run. Writes JSON naming the device.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import jax
import numpy as np


def timed_twice(fn):
    t0 = time.perf_counter()
    first = fn()
    t1 = time.perf_counter()
    second = fn()
    t2 = time.perf_counter()
    return first, second, t1 - t0, t2 - t1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", nargs=2, type=int, default=[100, 100], metavar=("SPEEDS", "RATES"))
    ap.add_argument("--duration", type=float, default=None, help="simulated s (default 60)")
    ap.add_argument("--max-batch", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    metavar="SECTION.KEY=VALUE",
                    help="scenario override, e.g. simulation.dynamics=fused (repeatable)")
    ap.add_argument("--tag", default="", help="suffix of the result file name")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    from diffcapture import (Scenario, apply_overrides, fine_layout, run_applicability,
                             run_environment, run_grid, scenario_gains, table2_grid)
    from diffcapture import write_text_file

    scenario = apply_overrides(Scenario(), args.overrides)
    dev = jax.devices()[0]
    path = Path(args.out)
    tag = f"-{args.tag}" if args.tag else ""
    name = path / (f"sweep_speed-{dev.device_kind.replace(' ', '-')}-{datetime.date.today()}"
                   f"{tag}.json")

    def save(res: dict) -> Path:
        out = {"benchmark": "sweep speed: Table 2 grid and applicability map",
               **run_environment(),
               "dt_s": scenario.simulation.dt, "overrides": list(args.overrides),
               "dynamics": scenario.simulation.dynamics,
               "duration_s": args.duration or scenario.simulation.duration, **res}
        path.mkdir(parents=True, exist_ok=True)
        write_text_file(name, json.dumps(out, indent=1), record=False)
        return name

    grid = table2_grid(scenario)
    res = {}
    first, second, t_first, t_second = timed_twice(
        lambda: run_grid(grid, scenario, duration=args.duration, max_batch=args.max_batch))
    steps = second.run.result.duration / scenario.simulation.dt
    res["table2"] = {"sets": len(grid), "run_s": t_second, "first_call_s": t_first,
                     "compile_s_estimate": t_first - t_second,
                     "env_steps_per_s": len(grid) * steps / t_second,
                     "passed": int(second.evaluation.passed.sum()),
                     "agreement": second.agreement(),
                     "identical_repeat": bool(np.array_equal(first.evaluation.J, second.evaluation.J))}
    print(json.dumps(res["table2"]), flush=True)
    save(res)  # the grid's row survives a run stopped during the map
    layout = fine_layout(*args.map)
    best = scenario_gains(scenario)
    first, second, t_first, t_second = timed_twice(
        lambda: run_applicability([("default", best)], scenario, layout,
                                  duration=args.duration, max_batch=args.max_batch))
    n = len(layout)
    res["map"] = {"shape": list(layout.shape), "elements": n, "run_s": t_second,
                  "first_call_s": t_first, "compile_s_estimate": t_first - t_second,
                  "env_steps_per_s": n * steps / t_second,
                  "chunks": second.run.layout.n_chunks, "chunk_size": second.run.layout.size,
                  "pass_fraction": float(second.evaluation.passed.mean()),
                  "diverged": int(second.evaluation.diverged.sum())}
    print(json.dumps(res["map"]), flush=True)
    print(f"wrote {save(res)}")


if __name__ == "__main__":
    main()
