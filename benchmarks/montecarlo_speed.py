"""Wall time of a Monte-Carlo run: N samples of the package's dispersion spec, the 60 s
capture each (issue: Monte-Carlo dispersions; target 10 000 samples in under 60 s on one
H100 or H200 after compilation).

    python benchmarks/montecarlo_speed.py                     # 10 000 x 60 s, the GPU run
    python benchmarks/montecarlo_speed.py -n 8 --duration 0.2 --label cpu-scale   # CPU

One chunk of the run's own shape is run first (compilation and one chunk of work); the
timed run is the whole batch after it, from the same compiled program. Writes
montecarlo_speed-<device>-<date>[-<label>].json naming the device.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import jax


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=10000, help="samples (default 10000)")
    ap.add_argument("--duration", type=float, default=None, help="simulated s (default 60)")
    ap.add_argument("--max-batch", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None, help="override the spec's seed")
    ap.add_argument("--label", default="", help="suffix of the file name, e.g. cpu-scale")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args(argv)
    from diffcapture import (ChunkLayout, Scenario, default_gain_tables, default_max_batch,
                             default_spec_path, draw_samples, load_spec, run_environment,
                             run_montecarlo)

    scenario = Scenario()
    spec = load_spec(default_spec_path(), scenario)
    if args.seed is not None:
        spec = spec.with_seed(args.seed)
    samples = draw_samples(spec, scenario, args.n)
    gains = [("scenario", default_gain_tables(scenario))]
    layout = ChunkLayout.plan(args.n, args.max_batch or default_max_batch(),
                              jax.local_device_count())
    warm = draw_samples(spec, scenario, layout.size)
    t0 = time.perf_counter()
    run_montecarlo(scenario, warm, gains, duration=args.duration, max_batch=args.max_batch)
    t1 = time.perf_counter()
    result = run_montecarlo(scenario, samples, gains, duration=args.duration,
                            max_batch=args.max_batch)
    t2 = time.perf_counter()
    summary = result.summary()["gain_sets"]["scenario"]
    steps = result.duration / scenario.simulation.dt
    dev = jax.devices()[0]
    out = {"benchmark": "Monte-Carlo speed: N dispersed samples of the capture",
           **run_environment(),
           "dt_s": scenario.simulation.dt, "duration_s": result.duration,
           "n_samples": args.n, "seed": spec.seed, "chunks": layout.n_chunks,
           "chunk_size": layout.size,
           "first_chunk_incl_compile_s": t1 - t0, "run_s": t2 - t1,
           "samples_per_s": args.n / (t2 - t1),
           "env_steps_per_s": args.n * steps / (t2 - t1),
           "success": summary["success"], "diverged": summary["diverged"],
           "scale": args.label or "full"}
    print(json.dumps(out), flush=True)
    path = Path(args.out)
    path.mkdir(parents=True, exist_ok=True)
    tag = f"-{args.label}" if args.label else ""
    name = path / (f"montecarlo_speed-{dev.device_kind.replace(' ', '-')}-"
                   f"{datetime.date.today()}{tag}.json")
    name.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {name}")
    return name


if __name__ == "__main__":
    main()
