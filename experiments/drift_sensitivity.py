"""Which gain moves the sideways drift, and what it costs: each tuned gain of a set stepped
by +-h in log space, one Table 3-layout cell, one batch.

    python experiments/drift_sensitivity.py <set.toml> --speed 10 --rate 2 \\
        --out docs/results/drift-sensitivity-14-cells-10cms-2degs-cpu/drift_sensitivity.json

The sets that pass most Table 3 cells fail the rest on a drift along the plates' faces
(docs/robust-tuning.md, "... a sideways drift"). This asks, at one such
cell, how the target's final sideways velocity and the margins of requirements 4 (target
motion) and 6 (actuators) answer to each gain: the set itself and the set with gain j
multiplied by exp(+-h), for every gain of the per-arm+pd space (16 gains, so 33 rollouts
in one `run_batch`), actuator limits on, the physical clip, over the scenario's 60 s. The
central difference (v(+h) - v(-h)) / 2h estimates the slope per unit of log gain; the
capture's events (contact loss, the hold's start) make it only piecewise smooth, so read
it as the effect of a step of h, which is also reported on its own side by side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np


def stepped_sets(flat: np.ndarray, step: float) -> np.ndarray:
    """(1 + 2P, P) flat log gains: the set, then gain j up by `step` (row 1 + 2j) and down
    (row 2 + 2j)."""
    flat = np.asarray(flat, float)
    cand = np.repeat(flat[None], 1 + 2 * flat.size, axis=0)
    for j in range(flat.size):
        cand[1 + 2 * j, j] += step
        cand[2 + 2 * j, j] -= step
    return cand


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gains", help="a gains file (per-arm values allowed)")
    ap.add_argument("--speed", type=float, required=True, help="the cell's speed, cm/s")
    ap.add_argument("--rate", type=float, required=True, help="the cell's spin, deg/s")
    ap.add_argument("--direction", type=float, default=180.0,
                    help="the velocity's direction, deg (180: head-on, Table 3's)")
    ap.add_argument("--step", type=float, default=0.1, help="h, in log-gain units")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds (default: the scenario's)")
    ap.add_argument("--out", default="drift_sensitivity.json")
    args = ap.parse_args(argv)
    for name, ok, allowed in (("--step", 0 < args.step <= 1, "0 < h <= 1"),
                              ("--speed", args.speed > 0, "a speed > 0 in cm/s"),
                              ("--rate", np.isfinite(args.rate), "a finite rate in deg/s"),
                              ("gains", Path(args.gains).is_file(), "an existing file")):
        if not ok:
            ap.exit(2, f"{name}: {getattr(args, name.lstrip('-'))!r} is out of range: "
                       f"allowed {allowed}\n")

    from diffcapture import (Scenario, evaluate, flat_params, gains_of, load_gains,
                             run_batch, run_environment, search_space, target_states)

    scenario = Scenario()
    scenario = scenario.replace(actuators=dataclasses.replace(scenario.actuators, limits=True))
    space = search_space("per-arm+pd", scenario.arms.n_arms)
    gains = load_gains(args.gains, scenario)
    flat = flat_params(space, gains)  # no box: any set, outside a search's box too
    cand = stepped_sets(flat, args.step)
    batch = gains_of(space, cand, gains)
    m = len(cand)
    ics = target_states(np.full(m, args.direction), np.full(m, args.speed),
                        np.full(m, args.rate))
    t0 = time.perf_counter()
    run = run_batch(scenario, batch, ics, duration=args.duration)
    ev = evaluate(run.result, scenario)
    wall = time.perf_counter() - t0
    vy = 100 * np.asarray(ev.target_end, float)[:, 1]  # cm/s
    motion = np.asarray(ev.margins["target_motion"], float)
    act = np.asarray(ev.margins["actuators"], float)
    passed = np.asarray(ev.passed, bool)

    def at(i):
        return {"vy_end_cm_s": float(vy[i]), "target_motion_margin": float(motion[i]),
                "actuators_margin": float(act[i]), "passed": bool(passed[i])}

    rows = []
    for j, name in enumerate(space.names):
        up, down = 1 + 2 * j, 2 + 2 * j
        rows.append({"gain": name, "value": float(np.exp(flat[j])),
                     "up": at(up), "down": at(down),
                     "dvy_dlog_cm_s": float((vy[up] - vy[down]) / (2 * args.step)),
                     "dactuators_dlog": float((act[up] - act[down]) / (2 * args.step))})
    rows.sort(key=lambda r: -abs(r["dvy_dlog_cm_s"]) if np.isfinite(r["dvy_dlog_cm_s"])
              else 0.0)
    result = {"experiment": "sideways drift against each gain", **run_environment(),
              "gains_file": args.gains, "cell": {"direction_deg": args.direction,
                                                 "speed_cm_s": args.speed,
                                                 "rate_deg_s": args.rate},
              "duration_s": args.duration or scenario.simulation.duration,
              "actuator_limits": "on, clip", "log_step": args.step,
              "rollouts": m, "wall_s": wall, "set": at(0),
              "limit_cm_s": scenario.requirements.max_target_speed_cm_s,
              "gains_by_effect_on_drift": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"the set: vy {vy[0]:.3f} cm/s, actuators margin {act[0]:.3f}, "
          f"passed {bool(passed[0])} ({m} rollouts, {wall:.0f} s)")
    for r in rows:
        print(f"  {r['gain']:>10} {r['value']:>10.4g}: dvy/dlog {r['dvy_dlog_cm_s']:+.3f} "
              f"cm/s; +h vy {r['up']['vy_end_cm_s']:.3f} act {r['up']['actuators_margin']:+.3f}"
              f" | -h vy {r['down']['vy_end_cm_s']:.3f} act "
              f"{r['down']['actuators_margin']:+.3f}")
    return result


if __name__ == "__main__":
    main()
