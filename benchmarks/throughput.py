"""Throughput of the controlled rollout: env-steps per second against batch size.

The workload is the project's `Rollout` on the default scenario (paper controller,
penalty contact): `--steps` steps from varied target initial states, one compiled chunk.
For each batch size it reports the first call (compile + run) and the median of the
following calls (run only), env-steps/s, the single-environment step latency (batch 1),
and the device's peak memory so far. Optionally:

  --gradient-batches   the gradient of a scalar of `simulate` with respect to the gains
                       (all 16 gain values of one environment), by reverse mode
                       (jax.grad through checkpointed chunks) and/or forward mode (one
                       JVP per gain value, as `tune --gradient forward`): --gradient-modes
  --variants           where the time goes: `physics` (mjx.step alone, zero ctrl, no
                       contact), `contact` (physics + penalty contact, controller off,
                       no accumulators), each at the same batches as --variant-batches
  --baseline-steps     the numpy controller + C MuJoCo loop (benchmarks/numpy_baseline.py)
                       on one core and over all cores of this host

One process measures one dtype (float64 needs jax_enable_x64 before any array exists).
`--out DIR` writes throughput-<device>-<date>[-<tag>].json there; `--out FILE --append`
adds this run's measurements to an existing result.

  python benchmarks/throughput.py --batches 1,8,64 --steps 500
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import io
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", default="1,8,64", help="comma-separated batch sizes")
    p.add_argument("--steps", type=int, default=1000, help="steps per measured call")
    p.add_argument("--repeats", type=int, default=3, help="timed calls after the first")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--matmul-precision", choices=("default", "high", "highest"),
                   default="highest",
                   help="jax_default_matmul_precision for float32 (TF32 on Hopper at "
                        "'default')")
    p.add_argument("--dt", type=float, default=None,
                   help="time step (s); default the scenario's (the cost of a step hardly "
                        "depends on it)")
    p.add_argument("--period-steps", type=int, default=None,
                   help="controller.period_steps: the controller runs every N steps "
                        "(default the scenario's, after any --set)")
    p.add_argument("--gradient-batches", default="",
                   help="batch sizes for the gradient measurement (empty: none)")
    p.add_argument("--gradient-steps", type=int, default=200)
    p.add_argument("--gradient-modes", default="reverse",
                   help="comma-separated: reverse, forward")
    p.add_argument("--gradient-chunk", type=int, default=100,
                   help="steps per jax.checkpoint-ed chunk in the gradient")
    p.add_argument("--variants", default="", help="comma-separated: physics, contact")
    p.add_argument("--variant-batches", default="1,64")
    p.add_argument("--baseline-steps", type=int, default=0,
                   help="steps per process of the numpy + C MuJoCo baseline (0: skip)")
    p.add_argument("--baseline-procs", type=int, default=0, help="0: one per CPU")
    p.add_argument("--set", action="append", default=[], dest="overrides",
                   metavar="SECTION.KEY=VALUE",
                   help="scenario override, e.g. simulation.dynamics=fused (repeatable)")
    p.add_argument("--tag", default="", help="suffix of the result file name")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"),
                   help="directory (file named after device and date) or a .json file")
    p.add_argument("--append", action="store_true",
                   help="merge into the --out file if it exists")
    return p.parse_args(argv)


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def host_description(jax, mujoco) -> dict:
    dev = jax.devices()[0]
    from importlib import metadata
    return {
        "device_kind": dev.device_kind, "platform": dev.platform,
        "device_count": jax.device_count(),
        "jax": jax.__version__, "jaxlib": metadata.version("jaxlib"),
        "mujoco": mujoco.__version__, "mujoco_mjx": metadata.version("mujoco-mjx"),
        "python": platform.python_version(), "host_cpu_count": os.cpu_count(),
        "host_machine": platform.machine(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def peak_memory_bytes(jax):
    """Peak bytes in use on device 0 since the process started, where the backend says."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # some backends raise instead of returning None
        return None
    return None if not stats else stats.get("peak_bytes_in_use")


def timed_calls(fn, repeats: int):
    """(first call s, median of the next `repeats` calls s); fn blocks until done."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return first, statistics.median(runs), runs


def resolve_scenario(args):
    """The default scenario with the --set overrides, then --period-steps when given (so
    `--set controller.period_steps=N` is honoured unless --period-steps says otherwise)."""
    from diffcapture import Scenario, apply_overrides
    s = apply_overrides(Scenario(), args.overrides)
    if args.period_steps is not None:
        s = s.replace(controller=dataclasses.replace(s.controller,
                                                     period_steps=args.period_steps))
    return s


def main(argv=None):
    args = parse_args(argv)
    # The scenario needs no JAX, so the controller period is settled before the baseline.
    scenario = resolve_scenario(args)
    period_steps = scenario.controller.period_steps
    # The baseline first: its workers are spawned before this process holds a device.
    baseline = None
    if args.baseline_steps:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import numpy_baseline
        print(f"baseline: numpy controller + C MuJoCo, {args.baseline_steps} steps a process",
              flush=True)
        baseline = numpy_baseline.measure_baseline(args.baseline_steps, args.baseline_procs,
                                                   period_steps, args.dt)
        print(f"  one core {baseline['single_process_steps_per_s']:.0f} steps/s, "
              f"{baseline['all_cores']['processes']} processes "
              f"{baseline['all_cores']['aggregate_steps_per_s']:.0f} steps/s", flush=True)

    import jax
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    elif args.matmul_precision != "default":
        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    from diffcapture import (Rollout, TargetInitialState, build_model,
                             forward_value_and_grad, initial_state, make_gains,
                             make_template, physics_step, scenario_to_dict, simulate)
    from diffcapture import write_text_file

    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    s = scenario
    if args.dt:
        s = s.replace(simulation=dataclasses.replace(s.simulation, dt=args.dt))
    bundle = build_model(s)
    dt = s.simulation.dt
    host = host_description(jax, mujoco)
    config = {"dtype": args.dtype,
              "matmul_precision": args.matmul_precision if args.dtype == "float32" else "n/a",
              "controller_period_steps": period_steps, "dt": dt, "steps": args.steps,
              "repeats": args.repeats, "scenario": "default (paper controller, penalty "
              "contact, dt = %g s)" % dt, "overrides": list(args.overrides),
              "dynamics": s.simulation.dynamics}
    print(f"device {host['device_kind']} ({host['platform']}), {args.dtype}, matmul "
          f"{config['matmul_precision']}, period {period_steps}", flush=True)

    # The result file is rewritten after every row, so a run stopped part-way (a time
    # limit, a lost machine) keeps the rows it finished.
    forward, gradient, variants = [], [], []
    run_record = {"config": config, "scenario_values": scenario_to_dict(s),
                  "forward": forward, "gradient": gradient, "variants": variants}
    out_path = Path(args.out)
    if out_path.suffix != ".json":
        kind = host["device_kind"].replace(" ", "-").replace("/", "-")
        name = f"throughput-{kind}-{host['date'][:10]}" + (f"-{args.tag}" if args.tag else "")
        out_path = out_path / f"{name}.json"
    result = {"host": host, "runs": [], "baseline": None}
    if args.append and out_path.exists():
        result = json.loads(out_path.read_text())
    result["runs"].append(run_record)
    if baseline is not None:
        result["baseline"] = baseline

    def save():
        out_path.parent.mkdir(parents=True, exist_ok=True)
        write_text_file(out_path, json.dumps(result, indent=2) + "\n", record=False)

    save()
    rng = np.random.default_rng(0)

    def batch_inputs(batch):
        gains = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape),
                                       make_gains(s, dtype=dtype))
        # Varied initial states (Table 3's range) so that no two environments coincide.
        ics = TargetInitialState.from_speed_rate(rng.uniform(1.0, 6.0, batch),
                                                 rng.uniform(0.0, 1.0, batch), dtype=dtype)
        return gains, ics

    for batch in _ints(args.batches):
        rollout = Rollout(bundle, dtype=dtype, chunk_steps=args.steps,
                          duration=args.steps * dt)
        gains, ics = batch_inputs(batch)
        out = {}

        def call():
            out["r"] = rollout(gains, ics)

        first, run, runs = timed_calls(call, args.repeats)
        r = out["r"]
        row = {"batch": batch, "first_call_s": first, "run_s": run, "runs_s": runs,
               "compile_s_estimate": first - run,
               "env_steps_per_s": batch * args.steps / run,
               "step_latency_ms": run / args.steps * 1e3,
               "diverged": int(r.diverged.sum()),
               "finite": bool(np.isfinite(r.final_qpos).all()),
               "peak_device_memory_bytes": peak_memory_bytes(jax)}
        forward.append(row)
        save()
        print(f"  forward batch {batch:6d}: {row['env_steps_per_s']:12.0f} env-steps/s, "
              f"{row['step_latency_ms']:.3f} ms a step, first call {first:.1f} s, "
              f"diverged {row['diverged']}", flush=True)

    modes = [m for m in args.gradient_modes.split(",") if m]
    for mode in modes:
        if mode not in ("reverse", "forward"):
            raise SystemExit(f"--gradient-modes: {mode!r} is not reverse or forward")
    for mode, batch in [(m, b) for m in modes for b in _ints(args.gradient_batches)]:
        gains, ics = batch_inputs(batch)
        g_steps = args.gradient_steps

        def loss(g, ic):
            acc, _ = simulate(bundle, g, ic, duration=g_steps * dt,
                              chunk_steps=args.gradient_chunk, dtype=dtype)
            # A smooth scalar of the kind Eq. 15 builds: time integrals and violations.
            return acc.integral.sum() + acc.excess.sum()

        if mode == "reverse":
            one = jax.value_and_grad(loss)
        else:
            with_aux = forward_value_and_grad(lambda g, ic: (loss(g, ic), ()))

            def one(g, ic):
                (value, _), grad = with_aux(g, ic)
                return value, grad
        grad_fn = jax.jit(jax.vmap(one))
        out = {}

        def call():
            out["g"] = jax.block_until_ready(grad_fn(gains, ics))

        first, run, runs = timed_calls(call, args.repeats)
        grads_finite = all(bool(np.isfinite(np.asarray(x)).all())
                           for x in jax.tree_util.tree_leaves(out["g"]))
        # Forward mode costs one JVP per differentiated value, so the row says how many.
        n_params = sum(int(np.size(x)) // batch for x in jax.tree_util.tree_leaves(gains))
        row = {"mode": mode, "batch": batch, "steps": g_steps, "parameters": n_params,
               "chunk_steps": args.gradient_chunk,
               "first_call_s": first, "run_s": run, "runs_s": runs,
               "compile_s_estimate": first - run,
               "env_steps_per_s": batch * g_steps / run,
               "step_latency_ms": run / g_steps * 1e3, "finite": grads_finite,
               "peak_device_memory_bytes": peak_memory_bytes(jax)}
        gradient.append(row)
        save()
        print(f"  gradient {mode} batch {batch:5d}: {row['env_steps_per_s']:12.0f} "
              f"env-steps/s, {row['step_latency_ms']:.3f} ms a step, first call "
              f"{first:.1f} s, finite {grads_finite}", flush=True)

    template = make_template(bundle, dtype)
    m = bundle.mjx_model
    for name in [v for v in args.variants.split(",") if v]:
        if name == "physics":
            def body(state, _):
                d = template.replace(qpos=state.qpos, qvel=state.qvel)
                d = mjx.step(m, d)
                return state.replace(qpos=d.qpos, qvel=d.qvel), None
        elif name == "contact":
            def body(state, _):
                new, _ = physics_step(bundle, template, None, state, update_control=False)
                return new, None
        else:
            raise SystemExit(f"unknown variant {name!r}: physics, contact")

        def run_steps(ic, body=body):
            state = initial_state(bundle, ic, dtype)
            state, _ = jax.lax.scan(body, state, None, length=args.steps)
            return state.qpos

        fn = jax.jit(jax.vmap(run_steps))
        for batch in _ints(args.variant_batches):
            _, ics = batch_inputs(batch)
            first, run, runs = timed_calls(lambda: jax.block_until_ready(fn(ics)),
                                           args.repeats)
            row = {"variant": name, "batch": batch, "first_call_s": first, "run_s": run,
                   "runs_s": runs, "env_steps_per_s": batch * args.steps / run,
                   "step_latency_ms": run / args.steps * 1e3}
            variants.append(row)
            save()
            print(f"  variant {name:8s} batch {batch:6d}: {row['env_steps_per_s']:12.0f} "
                  f"env-steps/s, {row['step_latency_ms']:.3f} ms a step", flush=True)

    save()
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
