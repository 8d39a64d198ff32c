"""Time and memory of one gradient-tuning iteration at batch 1.

Measures, for one duration, time step and controller period: the compile time of the
forward objective and of its value_and_grad (the tuner's step), the time of one forward
evaluation and of one gradient evaluation (median of --repeats after a warm-up), the
compiled programs' temporary memory (XLA's memory analysis) and, where the device reports
it, the peak device memory. Writes a JSON file under benchmarks/results/ naming the device.

    python benchmarks/tune_speed.py --duration 60 --dt 0.002 --period-steps 2
    python benchmarks/tune_speed.py --duration 0.5 --float32     # a quick CPU check

The issue's target: one gradient iteration of the full 60 s nominal capture in <= 30 s on
one H100.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import jax

from diffcapture import FORWARD_PRIMALS


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    p.add_argument("--dt", type=float, default=None, help="time step (s); default scenario's")
    p.add_argument("--period-steps", type=int, default=None,
                   help="controller.period_steps; default the scenario's")
    p.add_argument("--chunk-steps", type=int, default=None,
                   help="steps per checkpointed chunk; default the scenario's")
    p.add_argument("--tune-base-pd", action="store_true")
    p.add_argument("--no-checkpoint", action="store_true")
    p.add_argument("--gradient", choices=("reverse", "forward"), default="reverse",
                   help="autodiff mode of the tuner's gradient")
    p.add_argument("--forward-primal", choices=FORWARD_PRIMALS, default="shared",
                   help="forward mode: the undifferentiated rollout once or once per tuned "
                   "gain (TuneOptions.forward_primal)")
    p.add_argument("--float32", action="store_true", help="float32 instead of float64")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--set", action="append", default=[], dest="overrides",
                   metavar="SECTION.KEY=VALUE", help="any other scenario override")
    p.add_argument("--out", default=None, help="JSON path (default under benchmarks/results)")
    args = p.parse_args(argv)

    jax.config.update("jax_enable_x64", not args.float32)
    import jax.numpy as jnp
    import numpy as np

    from diffcapture import (GainSpace, Scenario, TargetInitialState, TuneOptions, Tuner,
                             apply_overrides, build_model, make_gains, stack_gains)

    overrides = list(args.overrides)
    if args.dt is not None:
        overrides.append(f"simulation.dt={args.dt}")
    if args.period_steps is not None:
        overrides.append(f"controller.period_steps={args.period_steps}")
    s = apply_overrides(Scenario(), overrides)
    dtype = jnp.float32 if args.float32 else jnp.float64
    options = TuneOptions(iterations=1, duration=args.duration, chunk_steps=args.chunk_steps,
                          tune_base_pd=args.tune_base_pd, checkpoint=not args.no_checkpoint,
                          gradient=args.gradient, forward_primal=args.forward_primal)
    bundle = build_model(s)
    tuner = Tuner(bundle, options, dtype=dtype)
    space: GainSpace = tuner.space
    starts = stack_gains([make_gains(s, dtype=dtype)])
    ics = jax.tree_util.tree_map(lambda x: jnp.atleast_1d(x),
                                 TargetInitialState.from_scenario(s, dtype))
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype),
                                    space.encode(jax.device_get(starts)))
    one = jax.tree_util.tree_map(lambda x: x[0], params)
    fixed = jax.tree_util.tree_map(lambda x: x[0], starts)

    def timed(fn, *a):
        t0 = time.perf_counter()
        out = fn(*a)
        jax.block_until_ready(out)
        return time.perf_counter() - t0, out

    forward = jax.jit(lambda p_, f_, i_: tuner.objective(p_, f_, i_)[0])
    t0 = time.perf_counter()
    forward_c = forward.lower(one, fixed, ics).compile()
    compile_forward = time.perf_counter() - t0
    timed(forward_c, one, fixed, ics)
    t_forward = [timed(forward_c, one, fixed, ics)[0] for _ in range(args.repeats)]

    opt_state = jax.vmap(tuner.optimizer.init)(params)
    active = jnp.zeros(1, bool)
    t0 = time.perf_counter()
    step_c = tuner._step.lower(params, opt_state, starts, ics, active).compile()
    compile_grad = time.perf_counter() - t0
    _, (_, _, metrics) = timed(step_c, params, opt_state, starts, ics, active)
    t_grad = [timed(step_c, params, opt_state, starts, ics, active)[0]
              for _ in range(args.repeats)]

    def temp_bytes(c):
        try:
            return int(c.memory_analysis().temp_size_in_bytes)
        except Exception:  # not every backend reports it
            return None

    dev = jax.devices()[0]
    try:
        peak = dev.memory_stats().get("peak_bytes_in_use")
    except Exception:
        peak = None
    n_steps = int(round(args.duration / s.simulation.dt))
    grad_s = statistics.median(t_grad)
    result = {
        "benchmark": "tune_speed", "date": datetime.now(timezone.utc).isoformat(),
        "device": dev.device_kind, "platform": dev.platform, "host": platform.node(),
        "jax": jax.__version__, "dtype": "float32" if args.float32 else "float64",
        "duration_s": args.duration, "dt": s.simulation.dt,
        "period_steps": s.controller.period_steps,
        "chunk_steps": args.chunk_steps or s.simulation.chunk_steps, "n_steps": n_steps,
        "checkpoint": not args.no_checkpoint, "tuned_parameters": list(space.names),
        "gradient_mode": args.gradient, "forward_primal": args.forward_primal,
        "dynamics": s.simulation.dynamics,
        "compile_forward_s": compile_forward, "compile_grad_s": compile_grad,
        "forward_s": statistics.median(t_forward), "grad_s": grad_s,
        "forward_runs_s": t_forward, "grad_runs_s": t_grad,
        "grad_over_forward": grad_s / statistics.median(t_forward),
        "grad_ms_per_step": 1e3 * grad_s / n_steps,
        "grad_s_extrapolated_60s": grad_s / args.duration * 60.0,
        "forward_temp_bytes": temp_bytes(forward_c), "grad_temp_bytes": temp_bytes(step_c),
        "device_peak_bytes": peak,
        "host_max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "loss": float(np.asarray(metrics["loss"])[0]), "J": float(np.asarray(metrics["J"])[0]),
        "grad_norm": float(np.asarray(metrics["grad_norm"])[0]),
        "command": " ".join(sys.argv),
    }
    if args.out:
        path = Path(args.out)
    else:
        kind = dev.device_kind.replace(" ", "_").replace("/", "_")
        path = (Path(__file__).resolve().parent / "results" /
                f"tune_speed_{kind}_{args.duration:g}s_dt{s.simulation.dt:g}"
                f"_p{s.controller.period_steps}_{result['dtype']}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in (
        "device", "dtype", "duration_s", "dt", "period_steps", "compile_forward_s",
        "compile_grad_s", "forward_s", "grad_s", "grad_ms_per_step",
        "grad_s_extrapolated_60s", "grad_temp_bytes", "device_peak_bytes")}, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
