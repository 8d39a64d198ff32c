"""Time-step convergence study: the nominal capture at dt, dt/2 (and dt/4), compared on
every Section 4.1 quantity.

    python benchmarks/convergence.py --dt 0.001 --levels 2 --out benchmarks/results

A time step is accepted when every quantity at dt agrees with the one at dt/2 within the
tolerance (2 % by default, relative to the dt/2 value; quantities that are zero or
undefined at both steps are skipped and listed). Writes JSON naming the device.

With `--periods 1,2,5` it studies the controller's period instead, at the one step
--dt: the nominal capture with `controller.period_steps` at each value (a zero-order
hold of that many steps), each compared with the first value's run in the same way.

    python benchmarks/convergence.py --dt 0.002 --periods 1,2,5 --out benchmarks/results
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


def compare(coarse: dict, fine: dict, tolerance: float) -> dict:
    """Each quantity's |coarse - fine| / |fine|; quantities undefined (NaN, inf) in
    either run or zero in both are skipped and listed, and the comparison is accepted
    when every compared one is within `tolerance`."""
    rel, skipped = {}, []
    for k, v in coarse.items():
        w = fine[k]
        if not (math.isfinite(v) and math.isfinite(w)) or max(abs(v), abs(w)) == 0:
            skipped.append(k)
            continue
        rel[k] = abs(v - w) / abs(w)
    return {"relative_difference": rel, "skipped": skipped,
            "worst": max(rel, key=rel.get) if rel else None,
            "accepted": all(r <= tolerance for r in rel.values())}


def _periods(text: str | None) -> list[int]:
    if text is None:
        return []
    try:
        periods = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise SystemExit(f"--periods: {text!r} is not a comma-separated list of "
                         "whole numbers") from None
    if len(periods) < 2 or min(periods) < 1:
        raise SystemExit(f"--periods: {text!r}: give at least two periods, each a whole "
                         "number of steps >= 1")
    return periods


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dt", type=float, default=1e-3, help="coarsest time step (s)")
    ap.add_argument("--levels", type=int, default=2, help="number of halvings of dt")
    ap.add_argument("--periods", default=None, metavar="P1,P2,...",
                    help="controller periods in steps at the one step --dt, each compared "
                         "with the first (e.g. 1,2,5); replaces the halvings of dt")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--tolerance", type=float, default=0.02)
    ap.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    metavar="SECTION.KEY=VALUE", help="scenario override (repeatable)")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args(argv)
    periods = _periods(args.periods)
    jax.config.update("jax_enable_x64", not args.float32)
    from diffcapture import (Rollout, Scenario, TargetInitialState, apply_overrides,
                             build_model, evaluate, make_gains, scenario_from_dict,
                             stack_gains)

    base = apply_overrides(Scenario(), args.overrides)

    # One run per time step (dt, dt/2, ...) or per controller period at dt.
    settings = ([{"simulation": {"dt": args.dt}, "controller": {"period_steps": p}}
                 for p in periods] if periods else
                [{"simulation": {"dt": args.dt / 2**level}} for level in range(args.levels + 1)])
    runs = []
    for setting in settings:
        s = scenario_from_dict(setting, base)
        bundle = build_model(s)
        gains = stack_gains([make_gains(s)])
        ic = jax.tree_util.tree_map(lambda x: x[None], TargetInitialState.from_scenario(s))
        t0 = time.perf_counter()
        result = Rollout(bundle, duration=args.duration)(gains, ic)
        wall = time.perf_counter() - t0
        runs.append({"dt": s.simulation.dt, "period_steps": s.controller.period_steps,
                     "wall_s": wall, "quantities": quantities(result, evaluate(result, s))})
        print(f"dt = {s.simulation.dt:g} s, controller period {s.controller.period_steps} "
              f"steps: {wall:.1f} s", flush=True)

    if periods:  # every period against the first
        pairs = [(run, runs[0]) for run in runs[1:]]
    else:  # every step against its half
        pairs = list(zip(runs[:-1], runs[1:]))
    comparisons = []
    for coarse, fine in pairs:
        label = ({"period_steps": coarse["period_steps"],
                  "reference_period_steps": fine["period_steps"]} if periods else
                 {"dt": coarse["dt"], "dt_half": fine["dt"]})
        comparisons.append({**label, **compare(coarse["quantities"], fine["quantities"],
                                               args.tolerance)})
        print(json.dumps(comparisons[-1], indent=1))
    dev = jax.devices()[0]
    study = "controller-period" if periods else "time-step"
    out = {"benchmark": f"{study} convergence, nominal capture", "date": datetime.date.today().isoformat(),
           "device": dev.device_kind, "platform": dev.platform, "host_cpus": os.cpu_count(), "processor": platform.processor(),
           "x64": not args.float32, "overrides": args.overrides, "duration_s": args.duration, "tolerance": args.tolerance,
           "runs": runs, "comparisons": comparisons}
    path = Path(args.out)
    path.mkdir(parents=True, exist_ok=True)
    kind = "convergence-periods" if periods else "convergence"
    name = path / f"{kind}-{dev.platform}-{datetime.date.today().isoformat()}.json"
    name.write_text(json.dumps(out, indent=1))
    print(f"wrote {name}")
    return out


if __name__ == "__main__":
    main()
