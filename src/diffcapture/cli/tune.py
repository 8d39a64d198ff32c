"""`diffcapture tune`: gradient descent (optax) on Eq. 15 plus requirement penalties,
from one or many starts, on the nominal target state or a robust set of them."""

from __future__ import annotations

import time

from diffcapture.cli.common import (GRID_BEST, add_safety_arguments, add_scenario_arguments,
                                    check_number, duration_words, floats,
                                    implicit_grid_best, out_folder, run_duration,
                                    scenario_from_args)

TUNE_FILES = ("history.csv", "best.toml", "summary.json", "J_vs_iteration.png")
from diffcapture.errors import ScenarioError
from diffcapture.scenario import require
from diffcapture.tune_options import (FORWARD_PRIMALS, GRADIENT_MODES, SCHEDULES,
                                      TuneOptions)

# The measured figure the "compiling" line quotes (docs/results/tune-nominal-cpu/
# summary.json, compile_s): forward mode, 60 s capture, float32.
TUNE_COMPILE_NOTE = ("measured 36 s on a 2-core CPU for the 60 s capture in forward mode; "
                     "a warm compilation cache is faster")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune", help="tune the gains by gradient descent on Eq. 15 (+ requirement penalties)",
        description="Tunes the Impedance (and optionally base PD) gains with Adam on the "
                    "exact Eq. 15 cost plus smooth Section 4.1 penalties, by exact "
                    "autodiff through the rollout: reverse mode through checkpointed "
                    "chunks (default) or forward mode (--gradient forward). Gains are "
                    "searched in log space. Writes history.csv, best.toml, summary.json, "
                    "J_vs_iteration.png and README.md into --out. Runs in float32, or "
                    "float64 when JAX_ENABLE_X64=1 is set in the environment.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    p.add_argument("--start", action="append", default=[], metavar="FILE|table2:ROW|default",
                   help="a start: a gains TOML file (a tune or grid best.toml), a Table 2 "
                        "set number, or the scenario's gains (repeatable; default: the "
                        "grid's runs/grid/best.toml if it exists and the scenario keeps "
                        "the built-in gains, else default)")
    p.add_argument("--starts", type=int, default=None, metavar="N",
                   help="number of starts: the given ones, filled up with log-normal "
                        "perturbations of the first (default: as many as --start)")
    p.add_argument("--spread", type=float, default=0.5, metavar="STD",
                   help="standard deviation of the natural-log gain perturbations of extra "
                        "starts, dimensionless (default 0.5: a factor of about 1.6)")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the extra starts and of --robust-samples (default 0)")
    p.add_argument("--iterations", type=int, default=TuneOptions.iterations, metavar="N",
                   help="gradient evaluations per start; the best evaluated iterate is kept "
                        f"(default {TuneOptions.iterations})")
    p.add_argument("--lr", type=float, default=TuneOptions.learning_rate,
                   help="Adam learning rate in natural-log-gain space, per iteration "
                        f"(default {TuneOptions.learning_rate:g}: about 5 %% a step)")
    p.add_argument("--schedule", choices=SCHEDULES, default=TuneOptions.schedule,
                   help="learning-rate schedule over the iterations: constant, cosine or "
                        "exponential decay to --final-lr-fraction of --lr "
                        f"(default {TuneOptions.schedule})")
    p.add_argument("--final-lr-fraction", type=float, default=TuneOptions.final_lr_fraction,
                   metavar="F",
                   help="the decaying schedules' last rate as a fraction of --lr, in (0, 1] "
                        f"(default {TuneOptions.final_lr_fraction:g})")
    p.add_argument("--clip", type=float, default=TuneOptions.clip_norm, metavar="NORM",
                   help="global-norm clip of the log-space gradient before Adam "
                        f"(default {TuneOptions.clip_norm:g})")
    p.add_argument("--per-arm", action="store_true",
                   help="one impedance set per arm (default: one set shared by both arms)")
    p.add_argument("--tune-base-pd", action="store_true",
                   help="also tune the base PD gains kp_T, kp_R, kd_T, kd_R of Eq. 8 "
                        "(default: they stay at the start's values)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's, 60 s)")
    p.add_argument("--chunk-steps", type=int, default=None, metavar="N",
                   help="physics steps per checkpointed chunk; reverse mode keeps one state "
                        "per chunk (default: simulation.chunk_steps, 2000)")
    p.add_argument("--penalty-weight", type=float, default=TuneOptions.penalty_weight,
                   metavar="W",
                   help="w of the requirement penalty w * sum max(delta - margin, 0)^2 added "
                        f"to J, dimensionless like J (default {TuneOptions.penalty_weight:g})")
    p.add_argument("--penalty-margin", type=float, default=TuneOptions.penalty_margin,
                   metavar="DELTA",
                   help="delta of the penalty, a fraction of each threshold: a requirement is "
                        "penalised until its margin reaches delta "
                        f"(default {TuneOptions.penalty_margin:g})")
    p.add_argument("--hold-weight", type=float, default=TuneOptions.hold_weight,
                   metavar="W",
                   help="w_hold of the smooth stand-in for the hold requirement (5) while it "
                        f"is violated, dimensionless (default {TuneOptions.hold_weight:g})")
    p.add_argument("--robust", action="store_true",
                   help="average the objective over a set of target initial conditions "
                        "(default: the scenario's nominal target motion only)")
    p.add_argument("--robust-speeds", default="2.5,7.5,12.5", metavar="CM_S,...",
                   help="target initial speeds of --robust, cm/s (default 2.5,7.5,12.5: "
                        "Table 3's range)")
    p.add_argument("--robust-rates", default="0.5,1.5,3", metavar="DEG_S,...",
                   help="target initial spin rates of --robust, deg/s (default 0.5,1.5,3: "
                        "Table 3's range)")
    p.add_argument("--robust-directions", default="180", metavar="DEG,...",
                   help="directions of the target's initial velocity, deg from the base x "
                        "axis (default 180: head-on)")
    p.add_argument("--robust-samples", type=int, default=None, metavar="N",
                   help="instead of the grid, N random initial conditions over the ranges "
                        "of the speeds, rates and directions given (default: the grid)")
    p.add_argument("--gradient", choices=GRADIENT_MODES, default=TuneOptions.gradient,
                   help="reverse-mode (checkpointed) or forward-mode autodiff; exact "
                        "either way, forward is faster on a GPU for these few gains "
                        f"(default {TuneOptions.gradient})")
    p.add_argument("--forward-primal", choices=FORWARD_PRIMALS,
                   default=TuneOptions.forward_primal,
                   help="forward mode only: the undifferentiated rollout once (shared) or "
                        "once per tuned gain beside its tangent (per_direction: fewer "
                        "kernels a step on a GPU at small batch, more arithmetic) "
                        f"(default {TuneOptions.forward_primal})")
    p.add_argument("--grid-best", metavar="FILE", default=None,
                   help="the grid's best.toml (default runs/grid/best.toml if it exists): "
                        "its J under the same objective is drawn as a line on the plot and "
                        "reported in summary.json")
    add_scenario_arguments(p)
    add_safety_arguments(p)
    p.set_defaults(func=run)


def _robust_ics(args, dtype):
    from diffcapture.conditions import ic_grid, ic_samples

    speeds, rates, dirs = (floats(args.robust_speeds), floats(args.robust_rates),
                           floats(args.robust_directions))
    if args.robust_samples is not None:
        if not (speeds and rates and dirs):
            raise ScenarioError("the set of target initial conditions is empty: give at "
                                "least one speed, one rate and one direction")
        return ic_samples(args.robust_samples, (min(speeds), max(speeds)),
                          (min(rates), max(rates)), (min(dirs), max(dirs)), seed=args.seed,
                          dtype=dtype)
    return ic_grid(speeds, rates, dirs, dtype=dtype)


def run(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffcapture.conditions import as_batch, nominal_state
    from diffcapture.control import stack_gains
    from diffcapture.gains_io import load_gains
    from diffcapture.mjcf import build_model
    from diffcapture.objective import GainSpace
    from diffcapture.requirements import REQUIREMENTS
    from diffcapture.reports.tuning import write_tune_outputs
    from diffcapture.tune import Tuner, parse_start, perturbed_starts

    scenario = scenario_from_args(args, dynamics_hint=args.gradient == "forward")
    check_number("--iterations", args.iterations, lo=1, hi=1_000_000, integer=True)
    if args.starts is not None:
        check_number("--starts", args.starts, lo=1, hi=100_000, integer=True)
    if args.robust_samples is not None:
        check_number("--robust-samples", args.robust_samples, lo=1, hi=1_000_000,
                     integer=True)
    check_number("--spread", args.spread, lo=0, hi=10)
    check_number("--seed", args.seed, lo=0, integer=True)
    if args.robust:
        for name in ("--robust-speeds", "--robust-rates", "--robust-directions"):
            for v in floats(getattr(args, name[2:].replace("-", "_"))):
                check_number(name, v, lo=-1e6, hi=1e6)
    if args.chunk_steps is not None:
        check_number("--chunk-steps", args.chunk_steps, lo=1, hi=10**6, integer=True)
    run_duration(args, scenario)
    options = TuneOptions(
        iterations=args.iterations, learning_rate=args.lr, schedule=args.schedule,
        final_lr_fraction=args.final_lr_fraction, clip_norm=args.clip, per_arm=args.per_arm,
        tune_base_pd=args.tune_base_pd, penalty_weight=args.penalty_weight,
        penalty_margin=args.penalty_margin, hold_weight=args.hold_weight,
        duration=args.duration, chunk_steps=args.chunk_steps, gradient=args.gradient,
        forward_primal=args.forward_primal)
    space = GainSpace(scenario.arms.n_arms, options.per_arm, options.tune_base_pd)
    if args.start:
        texts = args.start
    else:
        start_file = implicit_grid_best(scenario, "tune", flag="--start")
        texts = [str(start_file)] if start_file else ["default"]
    grid_best = args.grid_best or (str(GRID_BEST) if GRID_BEST.exists() else None)
    given = [parse_start(t, scenario) for t in texts]
    if grid_best:  # refused now, not after the tuning
        load_gains(grid_best, scenario)
    n = args.starts if args.starts is not None else len(given)
    require(n >= len(given), "--starts", f">= the number of --start values ({len(given)})", n)
    extra = perturbed_starts(given[0], n - len(given) + 1, space, spread=args.spread,
                             seed=args.seed) if n > len(given) else None
    starts = stack_gains(given)
    if extra is not None:
        starts = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[1:]]), starts, extra)
    dtype = jnp.result_type(float)
    ics = (_robust_ics(args, dtype) if args.robust
           else as_batch(nominal_state(scenario, dtype), dtype))
    space.encode(jax.device_get(starts))  # refuses bad starts before any compile

    out = out_folder(args, TUNE_FILES)
    bundle = build_model(scenario)
    tuner = Tuner(bundle, options)
    n_ics = int(ics.vx.shape[0])
    duration = scenario.simulation.duration if options.duration is None else options.duration
    print(f"tuning {len(space.names)} log gains ({', '.join(space.names)}) from "
          f"{n} start(s) on {n_ics} target initial state(s), {duration:g} s each; "
          f"compiling the gradient ({TUNE_COMPILE_NOTE}) ...", flush=True)
    clock = {"t0": time.perf_counter(), "first": None}

    def progress(k, m):
        live = np.isfinite(m["loss"])
        best = np.min(np.where(live, m["J"], np.inf))
        now = time.perf_counter()
        if clock["first"] is None:
            clock["first"] = (k, now)  # compilation ends with the first iteration
        k0, t1 = clock["first"]
        left = options.iterations - 1 - k
        eta = ("?" if k == k0 and left > 0 else
               duration_words(left * (now - t1) / max(k - k0, 1)))
        print(f"  iteration {k:4d}  best J {best:.6g}  loss {np.nanmin(m['loss']):.6g}  "
              f"pass fraction {np.max(m['pass_fraction']):.2f}  elapsed "
              f"{duration_words(now - clock['t0'])}  ETA {eta}", flush=True)

    result = tuner.run(starts, ics, progress)
    out.mkdir(parents=True, exist_ok=True)
    for msg in result.messages:
        if msg:
            print(msg)
    reference = None
    if grid_best:
        ref_gains = stack_gains([load_gains(grid_best, scenario)] * n)
        m = tuner.evaluate(ref_gains, ics)
        reference = {"file": grid_best, "J": float(m["J"][0]),
                     "loss": float(m["loss"][0]), "penalty": float(m["penalty"][0]),
                     "margins": dict(zip(REQUIREMENTS, map(float, m["margins"][0])))}

    summary = write_tune_outputs(out, result, scenario, starts=texts, n_given=len(given),
                                 ics=ics, duration=duration, reference=reference)
    best = summary["best"]
    if best is None:
        print("no start reached a finite objective; see summary.json")
        return 1
    print(f"best: start {best['start']}, iteration {best['iteration']}: J = {best['J']:.6g} "
          f"(from {best['initial_J']:.6g}), penalty {best['penalty']:.6g}"
          + (f"; grid's best J = {reference['J']:.6g}" if reference else ""))
    print(f"wrote {out}/history.csv, best.toml, summary.json, J_vs_iteration.png")
    return 0
