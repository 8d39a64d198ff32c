"""How long a newcomer waits: the command line's import and `--help`, and the rollout's
compilation that a sweep's first chunk pays before its first progress update.

Measures, each in a fresh interpreter (median of --repeats):
- `import diffcapture.cli`;
- `diffcapture --help` and every command's `--help`;
and, in this process with no persistent compilation cache, the compile time of the
rollout chunk of a sweep (batch --batch, the CPU default of 64 rollouts a chunk) and of
the nominal job (batch 1, logged): first call minus a second call of the same chunk.
The compile figures are the ones the progress output quotes (`progress.COMPILE_SECONDS`).
Writes a JSON file under benchmarks/results/ naming the device.

    python benchmarks/cli_latency.py                 # the CPU, float32 as the jobs run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

COMMANDS = ("nominal", "grid", "range", "tune", "scenario", "export-mjcf")


def _wall(code: str, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, stdout=subprocess.DEVNULL,
                       env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _help(argv: list[str]) -> str:
    return ("import sys\nfrom diffcapture.cli import main\nsys.argv = ['diffcapture']\n"
            f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n")


def _compile_seconds(batch: int, log: bool) -> dict:
    """First call minus second call of one time chunk of the rollout the job runs."""
    import jax
    import numpy as np

    from diffcapture import (Rollout, Scenario, TargetInitialState, build_model,
                             gains_batch, scenario_gains)

    s = Scenario()
    duration = s.simulation.chunk_steps * s.simulation.dt  # exactly one time chunk
    rollout = Rollout(build_model(s), log=log, duration=duration)
    g = gains_batch([scenario_gains(s)] * batch, s.arms.n_arms)
    ics = TargetInitialState.from_speed_rate([5.0] * batch, [1.0] * batch)
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(g, ics).final_qpos)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(g, ics).final_qpos)
    second = time.perf_counter() - t0
    return {"batch": batch, "logged": log, "chunk_steps": rollout.chunk_steps,
            "first_call_s": first, "second_call_s": second,
            "compile_s": first - second, "dtype": str(np.dtype(rollout.dtype))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=5, help="runs of each timing (default 5)")
    p.add_argument("--batch", type=int, default=64,
                   help="rollouts in the sweep chunk whose compile is timed (default 64)")
    p.add_argument("--no-compile", action="store_true", help="only the import and --help")
    p.add_argument("--out", default=None, help="JSON path (default under benchmarks/results)")
    args = p.parse_args(argv)

    result = {"benchmark": "cli_latency", "date": datetime.now(timezone.utc).isoformat(),
              "host": platform.node(), "processor": platform.processor(),
              "host_cpus": os.cpu_count(), "python": platform.python_version(),
              "repeats": args.repeats}
    result["import_cli_s"] = _wall("import diffcapture.cli", args.repeats)
    result["help_s"] = {"diffcapture": _wall(_help(["--help"]), args.repeats)}
    for c in COMMANDS:
        result["help_s"][c] = _wall(_help([c, "--help"]), args.repeats)
    import jax

    dev = jax.devices()[0]
    result.update(device=dev.device_kind, platform=dev.platform, jax=jax.__version__)
    if not args.no_compile:
        result["compile"] = {"sweep_chunk": _compile_seconds(args.batch, False),
                             "nominal": _compile_seconds(1, True)}
    name = dev.device_kind.replace(" ", "-") if dev.platform != "cpu" else "cpu"
    out = Path(args.out or Path(__file__).parent / "results" /
               f"cli_latency-{name}-{datetime.now().date()}.json")
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
