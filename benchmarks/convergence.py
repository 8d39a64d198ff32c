"""Time-step convergence study: the nominal capture at dt, dt/2 (and dt/4), compared on
every Section 4.1 quantity.

    python benchmarks/convergence.py --dt 0.001 --levels 2 --out benchmarks/results

A time step is accepted when every quantity at dt agrees with the one at dt/2 within the
tolerance (2 % by default, relative to the dt/2 value; quantities that are zero or
undefined at both steps are skipped and listed). Writes JSON naming the device.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import time
from pathlib import Path

import jax


def quantities(result, ev) -> dict[str, float]:
    """The Section 4.1 quantities of one nominal rollout, as plain floats."""
    q = {}
    for arm in (1, 2):
        q[f"peak_contact_force_arm{arm}_N"] = result.signal("peak", f"contact_force_arm{arm}")[0]
        q[f"final_contact_force_arm{arm}_N"] = result.signal("final", f"contact_force_arm{arm}")[0]
        q[f"max_gap_arm{arm}_m"] = result.signal("peak", f"gap_arm{arm}")[0]
        q[f"contact_lost_arm{arm}_s"] = ev.contact_lost_at[0, arm - 1]
    q["max_base_displacement_m"] = result.signal("peak", "base_displacement")[0]
    q["max_base_attitude_rad"] = result.signal("peak", "base_attitude")[0]
    q["final_target_speed_m_s"] = result.signal("final", "target_speed")[0]
    q["final_target_rate_rad_s"] = result.signal("final", "target_rate")[0]
    q["hold_from_s"] = ev.hold_from[0]
    return {k: float(v) for k, v in q.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dt", type=float, default=1e-3, help="coarsest time step (s)")
    ap.add_argument("--levels", type=int, default=2, help="number of halvings of dt")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--tolerance", type=float, default=0.02)
    ap.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    metavar="SECTION.KEY=VALUE", help="scenario override (repeatable)")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", not args.float32)
    from diffcapture import (Rollout, Scenario, TargetInitialState, build_model, evaluate,
                             make_gains, parse_override, scenario_from_dict, stack_gains)

    base = Scenario()
    for text in args.overrides:
        base = scenario_from_dict(parse_override(text), base)

    runs = []
    for level in range(args.levels + 1):
        dt = args.dt / 2**level
        s = scenario_from_dict({"simulation": {"dt": dt}}, base)
        bundle = build_model(s)
        gains = stack_gains([make_gains(s)])
        ic = jax.tree_util.tree_map(lambda x: x[None], TargetInitialState.from_scenario(s))
        t0 = time.perf_counter()
        result = Rollout(bundle, duration=args.duration)(gains, ic)
        wall = time.perf_counter() - t0
        runs.append({"dt": dt, "wall_s": wall, "quantities": quantities(result, evaluate(result, s))})
        print(f"dt = {dt:g} s: {wall:.1f} s", flush=True)

    comparisons = []
    for coarse, fine in zip(runs[:-1], runs[1:]):
        rel, skipped = {}, []
        for k, v in coarse["quantities"].items():
            w = fine["quantities"][k]
            if not (math.isfinite(v) and math.isfinite(w)) or max(abs(v), abs(w)) == 0:
                skipped.append(k)
                continue
            rel[k] = abs(v - w) / abs(w)
        comparisons.append({"dt": coarse["dt"], "dt_half": fine["dt"], "relative_difference": rel,
                            "skipped": skipped, "worst": max(rel, key=rel.get),
                            "accepted": all(r <= args.tolerance for r in rel.values())})
        print(json.dumps(comparisons[-1], indent=1))
    dev = jax.devices()[0]
    out = {"benchmark": "time-step convergence, nominal capture", "date": datetime.date.today().isoformat(),
           "device": dev.device_kind, "platform": dev.platform, "host_cpus": os.cpu_count(), "processor": platform.processor(),
           "x64": not args.float32, "overrides": args.overrides, "duration_s": args.duration, "tolerance": args.tolerance,
           "runs": runs, "comparisons": comparisons}
    path = Path(args.out)
    path.mkdir(parents=True, exist_ok=True)
    name = path / f"convergence-{dev.platform}-{datetime.date.today().isoformat()}.json"
    name.write_text(json.dumps(out, indent=1))
    print(f"wrote {name}")


if __name__ == "__main__":
    main()
