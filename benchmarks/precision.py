"""Is float32 accurate enough? The nominal rollout's Section 4.1 quantities in float32
against float64.

Each precision runs in its own process (float64 needs jax_enable_x64 before any array
exists), on the default scenario from the nominal target state, for `--duration` s.
Compared: peak contact force per arm, first and last contact time per arm (the last is
when contact is lost), the last time each plate's force exceeded the 1 N threshold,
maximum base displacement and attitude, final target speed and rate; each with its
absolute and relative difference to the float64 reference.

  python benchmarks/precision.py --duration 60
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import io
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

PRECISIONS = ("float64", "float32-highest", "float32-default")


def quantities(duration: float, precision: str, chunk_steps: int, dt: float | None) -> dict:
    """One rollout at `precision`; returns the Section 4.1 quantities (SI and degrees)."""
    import jax
    if precision == "float64":
        jax.config.update("jax_enable_x64", True)
    else:
        jax.config.update("jax_default_matmul_precision", precision.split("-")[1])
    import jax.numpy as jnp
    with contextlib.redirect_stdout(io.StringIO()):
        from diffcapture import (SIGNAL_INDEX, Rollout, Scenario, TargetInitialState,
                                 build_model, make_gains, scenario_to_dict)

    dtype = jnp.float64 if precision == "float64" else jnp.float32
    s = Scenario()
    if dt:
        s = s.replace(simulation=dataclasses.replace(s.simulation, dt=dt))
    bundle = build_model(s)
    rollout = Rollout(bundle, dtype=dtype, duration=duration, chunk_steps=chunk_steps)
    gains = jax.tree_util.tree_map(lambda x: x[None], make_gains(s, dtype=dtype))
    ic = jax.tree_util.tree_map(lambda x: jnp.atleast_1d(x),
                                TargetInitialState.from_scenario(s, dtype=dtype))
    t0 = time.perf_counter()
    r = rollout(gains, ic)
    wall = time.perf_counter() - t0
    a = r.accumulators
    i = SIGNAL_INDEX
    q = {
        "peak_contact_force_arm1_N": a["peak"][0, i["contact_force_arm1"]],
        "peak_contact_force_arm2_N": a["peak"][0, i["contact_force_arm2"]],
        "first_contact_arm1_s": a["first_contact"][0, 0],
        "first_contact_arm2_s": a["first_contact"][0, 1],
        "contact_lost_arm1_s": a["last_contact"][0, 0],
        "contact_lost_arm2_s": a["last_contact"][0, 1],
        "force_above_1N_last_arm1_s": a["last_exceed"][0, i["contact_force_arm1"]],
        "force_above_1N_last_arm2_s": a["last_exceed"][0, i["contact_force_arm2"]],
        "max_base_displacement_m": a["peak"][0, i["base_displacement"]],
        "max_base_attitude_deg": math.degrees(a["peak"][0, i["base_attitude"]]),
        "final_target_speed_cm_s": 100 * a["final"][0, i["target_speed"]],
        "final_target_rate_deg_s": math.degrees(a["final"][0, i["target_rate"]]),
    }
    dev = jax.devices()[0]
    return {"precision": precision, "device_kind": dev.device_kind,
            "platform": dev.platform, "dt": s.simulation.dt,
            "wall_s_including_compile": wall,
            "diverged": bool(r.diverged[0]), "scenario": scenario_to_dict(s),
            "quantities": {k: float(v) for k, v in q.items()}}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=60.0, help="simulated s")
    p.add_argument("--chunk-steps", type=int, default=2000)
    p.add_argument("--dt", type=float, default=None, help="time step (s); default the "
                   "scenario's")
    p.add_argument("--precisions", default="float64,float32-highest",
                   help="comma-separated, the first is the reference; from "
                        + ", ".join(PRECISIONS))
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"),
                   help="directory (file named after device and date) or a .json file")
    p.add_argument("--worker", choices=PRECISIONS, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print("RESULT " + json.dumps(quantities(args.duration, args.worker, args.chunk_steps,
                                                     args.dt)))
        return

    runs = []
    for prec in args.precisions.split(","):
        if prec not in PRECISIONS:
            raise SystemExit(f"unknown precision {prec!r}: one of {', '.join(PRECISIONS)}")
        print(f"{prec}: {args.duration:g} s nominal rollout ...", flush=True)
        proc = subprocess.run([sys.executable, __file__, "--worker", prec, "--duration",
                               str(args.duration), "--chunk-steps", str(args.chunk_steps)]
                              + (["--dt", str(args.dt)] if args.dt else []),
                              capture_output=True, text=True, env=os.environ.copy())
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not lines:
            raise SystemExit(f"{prec} failed:\n{proc.stdout}\n{proc.stderr}")
        runs.append(json.loads(lines[-1][len("RESULT "):]))
        print(f"  {runs[-1]['wall_s_including_compile']:.1f} s", flush=True)

    ref = runs[0]["quantities"]
    comparison = {}
    for run in runs[1:]:
        rows = {}
        for k, v_ref in ref.items():
            v = run["quantities"][k]
            diff = v - v_ref
            rows[k] = {"reference": v_ref, "value": v, "abs_diff": diff,
                       "rel_diff": abs(diff) / abs(v_ref) if v_ref else None}
        comparison[run["precision"]] = rows

    result = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(
                  timespec="seconds"),
              "device_kind": runs[0]["device_kind"], "platform": runs[0]["platform"],
              "duration_s": args.duration, "dt": runs[0]["dt"],
              "reference": runs[0]["precision"],
              "runs": runs, "comparison": comparison}
    out = Path(args.out)
    if out.suffix != ".json":
        kind = result["device_kind"].replace(" ", "-").replace("/", "-")
        out = out / f"precision-{kind}-{result['date'][:10]}-dt{result['dt'] * 1e3:g}ms.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    for prec, rows in comparison.items():
        print(f"\n{prec} against {runs[0]['precision']}:")
        for k, r in rows.items():
            rel = "n/a" if r["rel_diff"] is None else f"{r['rel_diff']:.2e}"
            print(f"  {k:28s} {r['reference']:14.6g} {r['value']:14.6g}  rel {rel}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
