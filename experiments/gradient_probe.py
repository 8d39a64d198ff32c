"""Does the gradient point downhill at a tuned set, and over what step? A line probe of
the robust objective along its own negative gradient.

    python experiments/gradient_probe.py \\
        benchmarks/results/robust_tuning-<device>-<date>-<tag>.json --method hybrid \\
        --float64 --out runs/gradient_probe.json

Takes one method's best set from a `benchmarks/robust_tuning.py` JSON (its space, flat
log gains and objective states), computes the objective (the CVaR of Eq. 15's J plus the
penalties, actuator limits on, smooth saturation) and its forward-mode gradient there
with the `Tuner`, then evaluates the objective at steps h along -g/|g| (flat log-gain
units: h = 0.1 changes the gains by about 10 %) with the batched forward evaluator.
Written: the gradient, the directional derivative -|g|, and for each h the objective and
the finite-difference slope (L(h) - L(0)) / h. Where the slopes at small h agree with -|g|
and the objective falls, a gradient step of that size pays; where the objective rises at
every h the benchmark's Adam steps cannot improve on the set, whatever the budget.
--descend N then takes N steps of `diffcapture.line_search_descent` from the set (the
step sizes of --descend-steps tried along the gradient in one batch) and writes their
trace; with --smoothed SIGMA:PAIRS the descent follows `diffcapture.SmoothedGradient`
(the gradient of the objective smoothed by a Gaussian of SIGMA, from PAIRS antithetic
pairs of forward evaluations) instead of the forward-mode one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np


def _args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", help="a benchmarks/robust_tuning.py JSON")
    ap.add_argument("--method", default="hybrid", help="whose best set (its 'method')")
    ap.add_argument("--space", default=None, help="its 'space' (default: the first entry "
                                                  "of --method)")
    ap.add_argument("--steps", default="0.0001,0.001,0.01,0.03,0.1,0.3")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds (default: the run's objective duration)")
    ap.add_argument("--gradient-from", default=None,
                    help="an earlier probe's JSON of the same set: reuse its gradient "
                         "(and skip computing it) to probe more steps")
    ap.add_argument("--descend", type=int, default=0,
                    help="then N steps of `line_search_descent` from the set")
    ap.add_argument("--descend-steps", default="0.01,0.03,0.1",
                    help="the line search's step sizes (log-gain units)")
    ap.add_argument("--smoothed", default=None, metavar="SIGMA:PAIRS",
                    help="the descent along the Gaussian-smoothed gradient (sigma in "
                         "log-gain units, antithetic pairs) instead of the autodiff one")
    ap.add_argument("--seed", type=int, default=0, help="the smoothed gradient's draws")
    ap.add_argument("--float64", action="store_true")
    ap.add_argument("--out", default="runs/gradient_probe.json")
    args = ap.parse_args(argv)

    def step_sizes(flag: str, text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(x) for x in text.split(",") if x)
        except ValueError:
            values = ()
        if not values or min(values) <= 0:
            ap.exit(2, f"{flag}: {text!r} is out of range: allowed comma-separated "
                       "numbers > 0\n")
        return values

    args.step_values = step_sizes("--steps", args.steps)
    args.descend_values = step_sizes("--descend-steps", args.descend_steps)
    if args.descend < 0:
        ap.exit(2, f"--descend: {args.descend!r} is out of range: allowed an integer >= 0\n")
    from diffcapture import parse_smoothing  # free of JAX
    try:
        args.smoothing = parse_smoothing(args.smoothed)
    except ValueError as e:
        ap.exit(2, f"{e}\n")
    return args


def main(argv=None) -> dict:
    args = _args(argv)
    if args.float64:
        os.environ["JAX_ENABLE_X64"] = "1"
    from diffcapture import (PopulationEvaluator, Scenario, SEARCH_SPACES, SmoothedGradient,
                             TuneOptions, Tuner, build_model, line_search_descent,
                             objective_states, run_environment, search_space,
                             tuner_gradient)

    run = json.loads(Path(args.result).read_text())
    entries = [e for e in run["methods"] if e["method"] == args.method
               and (args.space is None or e["space"] == args.space)]
    if not entries:
        raise SystemExit(f"--method/--space: no entry {args.method!r}"
                         f"{'' if args.space is None else ' in ' + repr(args.space)} in "
                         f"{args.result}")
    entry = entries[0]
    scenario = Scenario()
    scenario = scenario.replace(actuators=dataclasses.replace(scenario.actuators,
                                                              limits=True))
    per_arm, pd = SEARCH_SPACES[entry["space"]]
    space = search_space(entry["space"], scenario.arms.n_arms)
    duration = args.duration or run["objective"]["duration_s"]
    alpha = run["args"]["alpha"]
    ics = objective_states(run["objective"]["ics"], scenario)
    options = TuneOptions(duration=duration, gradient="forward", per_arm=per_arm,
                          tune_base_pd=pd, chunk_steps=run["args"].get("chunk_steps"))
    x0 = np.asarray(entry["best_params"], float)
    ev = PopulationEvaluator(scenario, space, options, ics, alpha=alpha)

    gradient = tuner_gradient(Tuner(build_model(scenario), options, alpha=alpha), ev, ics)

    t0 = time.perf_counter()
    if args.gradient_from:
        earlier = json.loads(Path(args.gradient_from).read_text())
        if earlier["source"] != {"file": Path(args.result).name, "space": entry["space"],
                                 "method": entry["method"],
                                 "best_objective_there": entry["best_objective"]}:
            raise SystemExit(f"--gradient-from: {args.gradient_from} probed another set")
        g, loss0_tuner = np.asarray(earlier["gradient"]), earlier["loss_at_set"]["tuner"]
    else:
        losses, grads = gradient(x0[None])
        g, loss0_tuner = grads[0], float(losses[0])
    grad_s = time.perf_counter() - t0
    norm = float(np.linalg.norm(g))
    direction = -g / norm
    h = np.asarray(args.step_values)
    t0 = time.perf_counter()
    res = ev(np.vstack([x0, x0 + h[:, None] * direction]))
    probe_s = time.perf_counter() - t0
    loss = res["loss"]
    out = {"experiment": "line probe along the negative gradient", **run_environment(),
           "source": {"file": Path(args.result).name, "space": entry["space"],
                      "method": entry["method"],
                      "best_objective_there": entry["best_objective"]},
           "duration_s": duration, "alpha": alpha, "n_ics": ev.n_ics,
           "names": list(space.names), "gradient": g.tolist(), "gradient_norm": norm,
           "directional_derivative": -norm,
           "loss_at_set": {"tuner": loss0_tuner, "evaluator": float(loss[0])},
           "steps": h.tolist(), "loss_at_steps": loss[1:].tolist(),
           "fd_slopes": ((loss[1:] - loss[0]) / h).tolist(),
           "states_passed_at_steps": (res["pass_fraction"][1:] * ev.n_ics).round().tolist(),
           "states_passed_at_set": float(round(res["pass_fraction"][0] * ev.n_ics)),
           "gradient_from": (Path(args.gradient_from).name if args.gradient_from
                             else None),
           "wall_s": {"gradient_with_compile": grad_s, "probe_with_compile": probe_s}}
    if args.descend:
        t0 = time.perf_counter()
        along = (gradient if args.smoothing is None else
                 SmoothedGradient(ev, *args.smoothing, seed=args.seed))
        tr = line_search_descent(ev, along, x0[None], float("inf"),
                                 steps=args.descend_values, max_steps=args.descend)
        out["descent"] = {"steps": list(args.descend_values),
                          "gradient": ("forward-mode autodiff" if args.smoothing is None
                                       else {"smoothed_sigma": args.smoothing[0],
                                             "pairs": args.smoothing[1],
                                             "seed": args.seed}),
                          "best": tr.best,
                          "wall_s": tr.wall_s, "rollouts": tr.rollouts,
                          "best_params": tr.best_params.tolist(),
                          "wall_s_with_compile": time.perf_counter() - t0}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ("gradient_norm", "loss_at_set", "steps",
                                          "loss_at_steps", "fd_slopes") + (
                                              ("descent",) if args.descend else ())}))
    return out


if __name__ == "__main__":
    main()
