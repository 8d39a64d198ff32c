"""A GPU's kernel counts of the closed-loop step, compiled on a machine without that GPU.

XLA's GPU compiler can compile for a GPU it is only told about (a target description:
compute capability, multiprocessors, memory; `gpu_targets/*.txtpb`), so the kernels a
GPU would launch for the step, for the step under vmap, for one iteration of the
rollout's time loop and (`--forward-gradient`) for one step of the tuner's forward-mode
gradient can be counted on any machine, CPU-only CI included. At batch 1
each kernel is a launch of a few microseconds on a GPU, so the count is what a change
meant to shorten the step's chain should be judged by before a GPU times it; it is a
count, not a time. The counting is benchmarks/profile_step.py's (`hlo_counts`,
`source_summary`) on the compiled text, and the functions compiled are the package's
own (`step_stages`, `Rollout.lower_chunk` and `Tuner.lower_step` with their `sharding`
argument).

Needs JAX's CUDA plugin at the installed JAX's version, without the CUDA libraries
(nothing runs on a GPU):

  pip install "jax-cuda12-plugin==$(python -c 'import jax; print(jax.__version__)')"
  python benchmarks/gpu_kernel_counts.py --target h200 --set simulation.dynamics=fused

Autotuning needs a device, so kernels with matrix products take XLA's default
configurations; the fused step has none. XLA changes its fusion decisions between
versions, so compare counts from one JAX version.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

# Free of JAX, so importing it here leaves JAX unstarted until main() has set its
# environment.
from diffcapture import FORWARD_PRIMALS

HERE = Path(__file__).resolve().parent
TARGETS = HERE / "gpu_targets"
# The flag every GPU result of this folder was measured with (gpu_env.sh).
GPU_XLA_FLAGS = "--xla_gpu_triton_gemm_any=true"
PLUGIN_HINT = ('pip install "jax-cuda12-plugin==$(python -c \'import jax; '
               'print(jax.__version__)\')"')


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--target", default="h200",
                   help="a name in benchmarks/gpu_targets (h100, h200) or the path of a "
                   "GpuTargetConfig text proto")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--stages", default="step,step.vmap_batch1",
                   help="comma-separated step_stages names and step.vmap_batch1 "
                   "(empty for none)")
    p.add_argument("--unroll", default="1", help="comma-separated scan unrolls of the "
                   "rollout chunk at batch 1 to count (empty for none)")
    p.add_argument("--chunk-steps", type=int, default=200, help="rollout chunk length")
    p.add_argument("--forward-gradient", default="", metavar="PRIMAL,...",
                   help="also the tuner's forward-mode gradient step over one chunk at "
                   "batch 1, for each TuneOptions.forward_primal given (shared, "
                   "per_direction; empty for none)")
    p.add_argument("--set", action="append", default=[], dest="overrides",
                   metavar="SECTION.KEY=VALUE",
                   help="scenario override, e.g. simulation.dynamics=fused (repeatable)")
    p.add_argument("--hlo-out", default="", help="folder for each program's optimised HLO")
    p.add_argument("--tag", default="", help="suffix of the result file name")
    p.add_argument("--out", default=str(HERE / "results"),
                   help="directory (file named after target and date) or a .json file")
    args = p.parse_args(argv)
    named = TARGETS / f"{args.target}.txtpb"
    args.target_file = named if named.is_file() else Path(args.target)
    if not args.target_file.is_file():
        p.error(f"--target: {args.target!r} is neither one of "
                f"{sorted(t.stem for t in TARGETS.glob('*.txtpb'))} nor a file")
    if args.chunk_steps < 1:
        p.error(f"--chunk-steps: {args.chunk_steps} is not a positive number of steps")
    try:
        args.unrolls = [int(u) for u in args.unroll.split(",") if u]
    except ValueError:
        p.error(f"--unroll: {args.unroll!r} is not a comma-separated list of integers")
    if any(u < 1 for u in args.unrolls):
        p.error(f"--unroll: {args.unroll!r} has an unroll below 1")
    args.primals = [m for m in args.forward_gradient.split(",") if m]
    for m in args.primals:
        if m not in FORWARD_PRIMALS:
            p.error(f"--forward-gradient: {m!r} is not {' or '.join(FORWARD_PRIMALS)}")
    return args


def plugin_version() -> str | None:
    """The installed CUDA plugin's version, or None without one."""
    for name in ("jax-cuda12-plugin", "jax-cuda13-plugin"):
        try:
            return f"{name} {metadata.version(name)}"
        except metadata.PackageNotFoundError:
            continue
    return None


def main(argv=None):
    args = parse_args(argv)
    plugin = plugin_version()
    if plugin is None:
        sys.exit(f"gpu_kernel_counts: JAX's CUDA plugin is not installed; {PLUGIN_HINT}")
    # Before JAX starts: the host's own work (building the model, the stages' inputs)
    # stays on the CPU, and the plugin, which loads no CUDA library to compile, skips
    # its check for them.
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    flags = os.environ.get("XLA_FLAGS", "")
    if GPU_XLA_FLAGS.split("=")[0] not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {GPU_XLA_FLAGS}".strip()
    sys.path.insert(0, str(HERE))
    import jax
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    else:
        jax.config.update("jax_default_matmul_precision", "highest")
    import jax.numpy as jnp
    from jax.experimental import topologies

    import profile_step
    from diffcapture import (Rollout, Scenario, TargetInitialState, TuneOptions, Tuner,
                             apply_overrides, build_model, make_gains, set_product_forms,
                             placed_abstract, stack_gains, step_stages,
                             write_text_file)

    # A GPU gets smallmath's unrolled products; the host backend here would pick the
    # library forms.
    set_product_forms(True)
    topology = topologies.get_topology_desc(platform="cuda", topology="1x1x1",
                                            target_config=args.target_file.read_text())
    gpu = topology.devices[0]
    on_gpu = jax.sharding.SingleDeviceSharding(gpu)


    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    s = apply_overrides(Scenario(), args.overrides)
    bundle = build_model(s)
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    out_path = Path(args.out)
    if out_path.suffix != ".json":
        kind = gpu.device_kind.replace(" ", "-").replace("/", "-")
        out_path /= (f"gpu_kernel_counts-{kind}-{date[:10]}"
                     + (f"-{args.tag}" if args.tag else "") + ".json")
    hlo_dir = Path(args.hlo_out) if args.hlo_out else None
    for folder in (out_path.parent, hlo_dir):
        if folder:
            folder.mkdir(parents=True, exist_ok=True)
    result = {"target": gpu.device_kind, "compiled_without_the_device": True,
              "target_config": args.target_file.name,
              "host": {"jax": jax.__version__, "jaxlib": metadata.version("jaxlib"),
                       "plugin": plugin, "python": platform.python_version(),
                       "xla_flags": os.environ["XLA_FLAGS"], "date": date},
              "config": {"dtype": args.dtype, "overrides": list(args.overrides),
                         "dynamics": s.simulation.dynamics, "products": "unrolled"},
              "programs": []}

    def compile_and_count(name, lowered, **extra):
        t0 = time.perf_counter()
        text = lowered.compile().as_text()
        if hlo_dir:
            write_text_file(hlo_dir / f"{name}.hlo.txt", text, record=False)
        row = {"program": name, **extra, **profile_step.hlo_counts(text),
               **profile_step.source_summary(text),
               "compile_s": time.perf_counter() - t0}
        result["programs"].append(row)
        write_text_file(out_path, json.dumps(result, indent=2) + "\n", record=False)
        bodies = [b["kernels"] for b in row["loop_bodies"]]
        print(f"  {name:28s} fusions {row['fusions']:4d}  kernels {row['kernels']:4d}"
              + (f"  a loop iteration {bodies}" if bodies else "")
              + f"  (compiled in {row['compile_s']:.1f} s)", flush=True)

    print(f"compiling for {gpu.device_kind} without it ({plugin}, jax {jax.__version__})",
          flush=True)
    wanted = [x for x in args.stages.split(",") if x]
    stages = {name: (f, fargs) for name, f, fargs in step_stages(bundle, dtype)}
    for name in wanted:
        if name == "step.vmap_batch1":
            f, fargs = stages["step"]
            one = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], fargs)
            compile_and_count(name, jax.jit(jax.vmap(f)).lower(*placed_abstract(one, on_gpu)))
        elif name in stages:
            f, fargs = stages[name]
            compile_and_count(name, jax.jit(f).lower(*placed_abstract(fargs, on_gpu)))
        else:
            sys.exit(f"gpu_kernel_counts: --stages: no stage {name!r}; the stages are "
                     f"{sorted(stages) + ['step.vmap_batch1']}")
    gains = jax.tree_util.tree_map(lambda x: x[None], make_gains(s, dtype=dtype))
    ics = TargetInitialState.from_speed_rate([3.0], [0.5], dtype=dtype)
    for unroll in args.unrolls:
        roll = Rollout(bundle, dtype=dtype, chunk_steps=args.chunk_steps,
                       duration=args.chunk_steps * s.simulation.dt, unroll=unroll)
        compile_and_count(f"chunk_unroll{unroll}_batch1",
                          roll.lower_chunk(gains, ics, sharding=on_gpu),
                          unroll=unroll, chunk_steps=args.chunk_steps)
    for primal in args.primals:
        # One tuning iteration's program (the objective's rollout and its JVPs along
        # every tuned gain, then Adam) over one chunk: its loop body is what each step
        # of the 60 s gradient launches.
        options = TuneOptions(iterations=1, duration=args.chunk_steps * s.simulation.dt,
                              chunk_steps=args.chunk_steps, gradient="forward",
                              forward_primal=primal)
        tuner = Tuner(bundle, options, dtype=dtype)
        compile_and_count(f"forward_gradient_{primal}_batch1",
                          tuner.lower_step(stack_gains([make_gains(s, dtype=dtype)]),
                                           TargetInitialState.from_scenario(s, dtype),
                                           sharding=on_gpu),
                          forward_primal=primal, chunk_steps=args.chunk_steps,
                          tuned=list(tuner.space.names))
    print(f"wrote {out_path}")
    return result


if __name__ == "__main__":
    main()
