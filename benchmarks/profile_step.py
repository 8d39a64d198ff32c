"""Where one closed-loop step goes: fusions and kernels of the compiled step and of each
of its stages, and the time of each stage alone.

For the one-step function (`physics_step` on one environment, controller updating) and
for every stage of `step_stages` (MJX's position sub-stages, fwd_velocity, contact, the
controller's parts, actuation, solve_m, Euler) it reports, from the optimised HLO of
`jax.jit(f).lower(...).compile()` on this backend:
  fusions      `fusion` instructions outside fused computations (one kernel each on a GPU)
  custom_calls library calls (LAPACK on the CPU; cuBLAS / cuSOLVER on a GPU)
  kernels      every instruction outside fused computations that does work (fusions,
               custom calls, dots, copies, ...: not parameters, constants, tuples,
               bitcasts or control flow)
and, for the step, each fusion's source modules (from the stack frames XLA keeps in the
metadata: `fusion_sources`, `fusions_by_modules`), which says which code the kernels
that remain come from; and the time of each stage alone in a `lax.scan` of --steps
steps at batch 1 (median of --repeats runs; each step's inputs depend on the previous
step's outputs, so nothing is hoisted out of the loop; the `null` stage is that harness
alone). The chunked rollout
(`Rollout`, the step with its accumulators) is timed too. With --trace, a profiler trace
of --trace-steps rollout steps is written under --out and the device events in it are
counted per step (GPU kernels, where the trace names them).

  python benchmarks/profile_step.py --steps 200 --repeats 5
"""

from __future__ import annotations

import argparse
import collections
import datetime
import gzip
import json
import os
import platform
import re
import statistics
import time
from pathlib import Path

# Instructions that launch nothing: bookkeeping and control flow.
_FREE_OPS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while",
             "call", "conditional", "after-all", "opt-barrier", "partition-id",
             "replica-id", "add-dependency"}
# "  %name = <shape> opcode(operands), attributes": the shape may be a tuple with
# /*index=5*/ comments and layouts in braces.
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*(?:\(.*?\)|[^\s(]+)\s+"
                    r"([a-z][\w\-]*)\(")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=200, help="scan length of each timing")
    p.add_argument("--repeats", type=int, default=5, help="timed runs (median reported)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--stages", default="", help="comma-separated subset (default all)")
    p.add_argument("--unroll", default="1", help="comma-separated scan unroll factors of "
                   "the rollout timing")
    p.add_argument("--trace", action="store_true", help="profiler trace of the rollout")
    p.add_argument("--trace-steps", type=int, default=100)
    p.add_argument("--set", action="append", default=[], dest="overrides",
                   metavar="SECTION.KEY=VALUE",
                   help="scenario override, e.g. simulation.dynamics=fused (repeatable)")
    p.add_argument("--hlo-out", default="", help="folder for the optimised HLO of the "
                   "step and of each rollout chunk; also counts each chunk's kernels "
                   "(one more compilation per unroll)")
    p.add_argument("--products", choices=("backend", "unrolled", "library"),
                   default="backend", help="the small products and reductions as "
                   "diffcapture.smallmath writes them: the backend's choice (library "
                   "forms on a CPU, unrolled elsewhere), or one form forced, e.g. "
                   "unrolled to count on a CPU the fusions of the step a GPU compiles")
    p.add_argument("--tag", default="", help="suffix of the result file name")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"),
                   help="directory (file named after device and date) or a .json file")
    return p.parse_args(argv)


def _computations(text: str) -> tuple[dict[str, list[str]], str]:
    """{name: instruction lines} of an HLO module's text, and the entry's name."""
    comps, entry, name = {}, None, None
    for line in text.splitlines():
        head = re.match(r"^(ENTRY\s+)?%?([\w.\-]+)\s+\(.*\{\s*$", line)
        if head and not line.startswith(" "):
            name = head.group(2)
            comps[name] = []
            if head.group(1):
                entry = name
        elif line.startswith("}"):
            name = None
        elif name is not None:
            comps[name].append(line)
    return comps, entry


def _launched_instructions(comps: dict[str, list[str]], entry: str):
    """(opcode, line) of every instruction of the computations that run as a sequence
    of kernels: the entry and what while, conditional and call reach from it (not fused
    computations nor reducers, whose work is inside one kernel)."""
    seen, todo = set(), [entry]
    while todo:
        name = todo.pop()
        if name in seen or name not in comps:
            continue
        seen.add(name)
        for line in comps[name]:
            match = _INSTR.match(line)
            if not match:
                continue
            op = match.group(1)
            yield op, line
            refs = re.findall(r"(?:body|condition|true_computation|false_computation)="
                              r"%?([\w.\-]+)", line)
            branches = re.search(r"branch_computations=\{([^}]*)\}", line)
            if branches:
                refs += [b.strip().lstrip("%") for b in branches.group(1).split(",")]
            if op == "call":
                refs += re.findall(r"to_apply=%?([\w.\-]+)", line)
            todo.extend(refs)


def _work(ops: collections.Counter) -> dict:
    """The opcodes that launch work, most frequent first."""
    return dict(sorted(((k, v) for k, v in ops.items() if k not in _FREE_OPS),
                       key=lambda kv: -kv[1]))


def hlo_counts(text: str) -> dict:
    """Fusions, custom calls and work-doing instructions of the computations that run
    as a sequence of kernels (`_launched_instructions`), and for each while loop those
    of its body (what one iteration launches: a rollout chunk's kernels a step, the
    copies of loop-carried values included)."""
    comps, entry = _computations(text)
    ops = collections.Counter()
    loops = []
    for op, line in _launched_instructions(comps, entry):
        ops[op] += 1
        body = re.search(r"body=%?([\w.\-]+)", line) if op == "while" else None
        if body:
            body_ops = _work(collections.Counter(
                o for o, _ in _launched_instructions(comps, body.group(1))))
            loops.append({"body": body.group(1), "kernels": sum(body_ops.values()),
                          "kernel_ops": body_ops})
    work = _work(ops)
    return {"fusions": ops.get("fusion", 0), "custom_calls": ops.get("custom-call", 0),
            "while_loops": ops.get("while", 0), "kernels": sum(work.values()),
            "kernel_ops": work, "loop_bodies": loops}


def _numbered_table(lines: list[str], title: str) -> dict[int, str]:
    """{id: rest of line} of one of the tables (FileNames, FunctionNames, FileLocations,
    StackFrames) that XLA prints after the computations."""
    table, inside = {}, False
    for line in lines:
        if line.strip() == title:
            inside = True
        elif inside:
            row = re.match(r"^\s*(\d+)\s+(.*)$", line)
            if not row:
                break
            table[int(row.group(1))] = row.group(2)
    return table


def fusion_sources(text: str) -> list[dict]:
    """Which source modules each kernel-launching fusion of the compiled module draws
    on: for every `fusion` that `hlo_counts` counts, the innermost source file of each
    instruction inside its fused computation, by the stack frames XLA keeps in the
    metadata, with the fusion's kind and root opcode. A fusion that draws on several
    modules (contact.py and control.py, say) merged work across them; one that draws on
    one module is a piece of that module the compiler kept apart."""
    lines = text.splitlines()
    files = {k: v.strip('"').rsplit("/", 1)[-1] for k, v in
             _numbered_table(lines, "FileNames").items()}
    locations = {k: int(re.search(r"file_name_id=(\d+)", v).group(1)) for k, v in
                 _numbered_table(lines, "FileLocations").items()}
    frames = {k: int(re.search(r"file_location_id=(\d+)", v).group(1)) for k, v in
              _numbered_table(lines, "StackFrames").items()}

    def module_of(line: str):
        frame = re.search(r"stack_frame_id=(\d+)", line)
        if not frame:
            return None
        return files.get(locations.get(frames.get(int(frame.group(1)), -1), -1))

    comps, entry = _computations(text)
    out = []
    for op, line in _launched_instructions(comps, entry):
        called = re.search(r"calls=%?([\w.\-]+)", line)
        if op != "fusion" or not called:
            continue
        body = comps.get(called.group(1), [])
        modules = collections.Counter(m for m in map(module_of, body) if m)
        kind = re.search(r"kind=(\w+)", line)
        root = next((_INSTR.match(x) for x in body if x.lstrip().startswith("ROOT")), None)
        out.append({"fusion": line.split("=")[0].strip().removeprefix("ROOT ").lstrip("%"),
                    "kind": kind.group(1) if kind else None,
                    "root": root.group(1) if root else None,
                    "modules": dict(modules.most_common())})
    return out


def source_summary(text: str) -> dict:
    """`fusion_sources` of a compiled module, and the number of its fusions per set of
    source modules and per (fusion kind, root opcode): a reduction or a scatter roots
    a kernel of its own on a GPU, so the roots say why the kernels did not merge."""
    sources = fusion_sources(text)
    by = collections.Counter("+".join(sorted(x["modules"])) or "(no source)"
                             for x in sources)
    roots = collections.Counter(f"{x['kind']}:{x['root']}" for x in sources)
    return {"fusion_sources": sources, "fusions_by_modules": dict(by.most_common()),
            "fusions_by_root": dict(roots.most_common())}


def compiled_counts(jax, f, args, sources: bool = False,
                    hlo_file: Path | None = None) -> dict:
    """`hlo_counts` of f compiled for these args, its compile time and, with
    `sources`, each fusion's source modules and the number of fusions per set of them;
    the optimised HLO is written to `hlo_file` when one is given."""
    t0 = time.perf_counter()
    compiled = jax.jit(f).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    text = compiled.as_text()
    if hlo_file is not None:
        _write_hlo(hlo_file, text)
    out = hlo_counts(text)
    if sources:
        out.update(source_summary(text))
    out["compile_s"] = compile_s
    return out


def scan_timer(jax, jnp, f, args, steps: int):
    """A jitted function running f `steps` times in a scan, each step's float inputs
    nudged by a scalar of the previous step's outputs (so XLA cannot hoist f)."""
    def floats(tree):
        return [x for x in jax.tree_util.tree_leaves(tree)
                if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)]

    def body(carry, _):
        x, s = carry
        x = jax.tree_util.tree_map(
            lambda a: a + (s * 1e-30).astype(a.dtype)
            if hasattr(a, "dtype") and jnp.issubdtype(a.dtype, jnp.floating) else a, x)
        y = f(*x)
        s = sum(jnp.sum(jnp.where(jnp.isfinite(v), v, 0.0)).astype(jnp.float32)
                for v in floats(y))
        return (x, s), None

    @jax.jit
    def run(x):
        (x, s), _ = jax.lax.scan(body, (x, jnp.zeros((), jnp.float32)), None, length=steps)
        return s

    return run


def median_time(jax, fn, arg, repeats: int) -> tuple[float, list[float]]:
    jax.block_until_ready(fn(arg))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), runs


def count_trace_events(trace_dir: Path, steps: int) -> dict:
    """Events per step in the perfetto trace of a profiler run, by process and thread
    (the device's kernels sit on its stream threads); counts only, no interpretation
    beyond marking processes whose name mentions a GPU."""
    files = sorted(trace_dir.rglob("*.trace.json.gz")) + sorted(
        trace_dir.rglob("perfetto_trace.json.gz"))
    if not files:
        return {"error": f"no trace json under {trace_dir.name}"}
    with gzip.open(files[-1], "rt") as fh:
        data = json.load(fh)
    events = data["traceEvents"] if isinstance(data, dict) else data
    pname, tname = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            pname[e["pid"]] = e["args"]["name"]
        if e.get("ph") == "M" and e.get("name") == "thread_name":
            tname[(e["pid"], e["tid"])] = e["args"]["name"]
    counts, names = collections.Counter(), collections.defaultdict(collections.Counter)
    busy = collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            key = (pname.get(e["pid"], str(e["pid"])),
                   tname.get((e["pid"], e.get("tid")), str(e.get("tid"))))
            counts[key] += 1
            names[key][e.get("name", "")] += 1
            busy[key] += float(e.get("dur", 0.0))
    # Per thread and step: busy_us_per_step, the summed durations (us) of its events (on
    # a GPU stream the time kernels ran; against the step's wall time, the gaps), and for
    # the three busiest the event names (kernels, copies, host-side thunks): which
    # launches a step is made of.
    rows = [{"process": p, "thread": t, "events": n, "per_step": n / steps,
             "busy_us_per_step": busy[(p, t)] / steps,
             **({"names_per_step": {k: v / steps for k, v in
                                    names[(p, t)].most_common(80)}} if i < 3 else {})}
            for i, ((p, t), n) in enumerate(counts.most_common())]
    gpu = [r for r in rows if "gpu" in r["process"].lower()]
    return {"file": files[-1].name, "steps": steps, "threads": rows[:40],
            "gpu_events_per_step": sum(r["per_step"] for r in gpu) if gpu else None}


def _write_hlo(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def main(argv=None):
    args = parse_args(argv)
    import jax
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    else:
        jax.config.update("jax_default_matmul_precision", "highest")
    import jax.numpy as jnp
    import mujoco
    from importlib import metadata

    from diffcapture import (Rollout, Scenario, TargetInitialState, apply_overrides,
                             build_model, make_gains, step_stages)
    from diffcapture import set_product_forms, write_text_file

    unrolled = set_product_forms({"backend": None, "unrolled": True,
                                  "library": False}[args.products])

    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    s = apply_overrides(Scenario(), args.overrides)
    bundle = build_model(s)
    dev = jax.devices()[0]
    host = {"device_kind": dev.device_kind, "platform": dev.platform,
            "jax": jax.__version__, "jaxlib": metadata.version("jaxlib"),
            "mujoco": mujoco.__version__, "mujoco_mjx": metadata.version("mujoco-mjx"),
            "python": platform.python_version(), "host_cpu_count": os.cpu_count(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(
                timespec="seconds")}
    print(f"device {host['device_kind']} ({host['platform']}), {args.dtype}", flush=True)
    wanted = [x for x in args.stages.split(",") if x]
    out_path = Path(args.out)
    kind = host["device_kind"].replace(" ", "-").replace("/", "-")
    if out_path.suffix != ".json":
        name = f"profile_step-{kind}-{host['date'][:10]}" + (f"-{args.tag}" if args.tag
                                                           else "")
        out_path = out_path / f"{name}.json"
    stages, rollouts = [], []

    def save(trace=None):
        """Rewrites the result file with the rows so far (a run stopped part-way keeps
        what it finished)."""
        step_row = next((r for r in stages if r["stage"] == "step"), None)
        result = {"host": host,
                  "config": {"dtype": args.dtype, "scenario": "default (paper controller, "
                             "penalty contact)", "batch": 1, "steps": args.steps,
                             "repeats": args.repeats, "overrides": list(args.overrides),
                             "products": "unrolled" if unrolled else "library",
                             "dynamics": s.simulation.dynamics},
                  "step": step_row and {k: step_row[k] for k in (
                      "fusions", "kernels", "custom_calls", "while_loops", "us_per_step")},
                  "stages": stages, "rollout": rollouts, "trace": trace}
        out_path.parent.mkdir(parents=True, exist_ok=True)
        write_text_file(out_path, json.dumps(result, indent=2) + "\n", record=False)

    for name, f, fargs in step_stages(bundle, dtype):
        if wanted and name not in wanted and name not in ("null", "null.data", "step"):
            continue
        counts = compiled_counts(jax, f, fargs, sources=name == "step")
        timer = scan_timer(jax, jnp, f, fargs, args.steps)
        t, runs = median_time(jax, timer, fargs, args.repeats)
        # The harness's cost depends on the kind of input: MJX data or arrays.
        harness = "null.data" if any(type(a).__name__ == "Data" for a in fargs) else "null"
        row = {"stage": name, "harness": harness, **counts, "scan_steps": args.steps,
               "us_per_step": t / args.steps * 1e6,
               "runs_us_per_step": [r / args.steps * 1e6 for r in runs]}
        stages.append(row)
        save()
        print(f"  {name:28s} fusions {row['fusions']:4d}  kernels {row['kernels']:4d}  "
              f"custom calls {row['custom_calls']:3d}  {row['us_per_step']:9.1f} us",
              flush=True)
        if "fusions_by_modules" in row:
            print(f"    its fusions by source modules: {row['fusions_by_modules']}",
                  flush=True)
    # The step as a rollout runs it: under vmap (here a batch of one), which batches
    # every operation (the dots become batched dots, the factorisations batched ones).
    f, fargs = next((f, a) for n, f, a in step_stages(bundle, dtype) if n == "step")
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], fargs)
    hlo_dir = Path(args.hlo_out) if args.hlo_out else None
    counts = compiled_counts(jax, jax.vmap(f), one,
                             hlo_file=hlo_dir and hlo_dir / "step-vmap-batch1.hlo.txt")
    t, runs = median_time(jax, scan_timer(jax, jnp, jax.vmap(f), one, args.steps), one,
                          args.repeats)
    stages.append({"stage": "step.vmap_batch1", "harness": "null", **counts,
                   "scan_steps": args.steps, "us_per_step": t / args.steps * 1e6,
                   "runs_us_per_step": [r / args.steps * 1e6 for r in runs]})
    print(f"  {'step.vmap_batch1':28s} fusions {counts['fusions']:4d}  kernels "
          f"{counts['kernels']:4d}  custom calls {counts['custom_calls']:3d}  "
          f"{t / args.steps * 1e6:9.1f} us", flush=True)
    null = {r["stage"]: r["us_per_step"] for r in stages if r["stage"].startswith("null")}
    for r in stages:
        r["us_per_step_less_harness"] = r["us_per_step"] - null.get(r["harness"], 0.0)
    save()

    # The step as the rollout runs it (scan of the chunk, accumulators), batch 1.
    gains = jax.tree_util.tree_map(lambda x: x[None], make_gains(s, dtype=dtype))
    ics = TargetInitialState.from_speed_rate([3.0], [0.5], dtype=dtype)
    for unroll in [int(u) for u in args.unroll.split(",") if u]:
        roll = Rollout(bundle, dtype=dtype, chunk_steps=args.steps,
                       duration=args.steps * s.simulation.dt, unroll=unroll)
        t0 = time.perf_counter()
        roll(gains, ics)
        first = time.perf_counter() - t0
        runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            roll(gains, ics)
            runs.append(time.perf_counter() - t0)
        row = {"unroll": unroll, "batch": 1, "steps": args.steps, "first_call_s": first,
               "us_per_step": statistics.median(runs) / args.steps * 1e6,
               "runs_us_per_step": [r / args.steps * 1e6 for r in runs]}
        print(f"  rollout unroll {unroll}: {row['us_per_step']:.1f} us a step "
              f"(first call {first:.1f} s)", flush=True)
        if hlo_dir:
            text = roll.lower_chunk(gains, ics).compile().as_text()
            _write_hlo(hlo_dir / f"chunk-unroll{unroll}.hlo.txt", text)
            row["chunk"] = {**hlo_counts(text), **source_summary(text)}
            bodies = [b["kernel_ops"] for b in row["chunk"]["loop_bodies"]]
            print(f"    chunk: fusions {row['chunk']['fusions']}, kernels "
                  f"{row['chunk']['kernels']}, a scan iteration {bodies}; by root "
                  f"{row['chunk']['fusions_by_root']}", flush=True)
        rollouts.append(row)
        save()

    trace = None
    if args.trace:
        trace_dir = out_path.parent / f"{out_path.stem}-trace"
        roll = Rollout(bundle, dtype=dtype, chunk_steps=args.trace_steps,
                       duration=args.trace_steps * s.simulation.dt)
        roll(gains, ics)
        try:
            with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
                roll(gains, ics)
            trace = count_trace_events(trace_dir, args.trace_steps)
        except Exception as exc:  # a profiler backend that is missing or fails
            trace = {"error": f"{type(exc).__name__}: {exc}"}
        busy = [r["busy_us_per_step"] for r in trace.get("threads", [])[:1]]
        print(f"  trace: {trace.get('gpu_events_per_step')} GPU events a step, busiest "
              f"thread {busy} us busy a step "
              f"{trace.get('error', '')}", flush=True)

    save(trace)
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
