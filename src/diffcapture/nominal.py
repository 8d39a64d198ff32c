"""`diffcapture nominal`: the nominal capture of Section 4 with one gain set, and its
outputs (Figs. 5-10, an animation, summary.json, trajectory.npz, a table on stdout).

The gain set is the scenario's `[impedance]` / `[base_pd]` defaults (the Table 2 row
1:50:0.05 until the grid picks a best set), a gains TOML file (`--gains`, the format the
grid and tune jobs write as best.toml) and `--gain name=value` overrides, in that order.

The rollout runs on the CPU unless `--platform default` is given, in JAX's default float
type: float32, or float64 when JAX_ENABLE_X64=1 is set in the environment (the dtype is
recorded in summary.json). float32 is enough here: on the 60 s nominal case both give
the same verdicts, margins within 3e-4 and J within 1e-4 (relative); only the instant
the last sub-millinewton contact force vanishes moves (35.97 s vs 35.81 s).

Signals are logged every `simulation.log_every` steps; the requirement verdicts in
summary.json come from the accumulators updated at every step inside the scan, and
`verdicts_from_trajectory` recomputes them from the logged samples alone (see its
docstring for how far the two can differ).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np

from diffcapture.control import make_gains, stack_gains
from diffcapture.cost import COST_TERMS
from diffcapture.evaluation import Evaluation, evaluate
from diffcapture.mjcf import ModelBundle, build_model
from diffcapture.requirements import REQUIREMENTS
from diffcapture import figures
from diffcapture.gains_file import (default_gain_tables, gains_toml_text, load_gains,  # noqa: F401
                                    merge_gain_tables, parse_gain_override, read_gain_tables)
from diffcapture.rollout import (SIGNAL_INDEX, SIGNALS, Rollout, RolloutResult,
                                 TargetInitialState, signal_thresholds)
from diffcapture.scenario import Scenario, ScenarioError, scenario_to_dict

DEFAULT_OUT = "runs/nominal"
# Written by `diffcapture grid`; the nominal job uses it when no --gains is given.
GRID_BEST = Path("runs") / "grid" / "best.toml"
SUMMARY_FILE = "summary.json"
TRAJECTORY_FILE = "trajectory.npz"
GAINS_FILE = "gains.toml"

# ---------------------------------------------------------------------------------------
# Running the nominal case (gain files: gains_file.py, re-exported here for the job's API)


def run_nominal(scenario: Scenario, tables: Mapping[str, Mapping[str, Any]], *,
                device: jax.Device | None = None, progress=None):
    """Builds the model, runs one logged rollout of the scenario's target motion with the
    gain set, evaluates it. Returns (bundle, result, evaluation, timings)."""
    device = device or jax.devices("cpu")[0]
    timings = {}
    t0 = time.perf_counter()
    with jax.default_device(device):
        bundle = build_model(scenario)
        gains = make_gains(scenario, impedance=tables["impedance"], base_pd=tables["base_pd"])
        rollout = Rollout(bundle, log=True)
        ic = jax.tree_util.tree_map(lambda x: x[None], TargetInitialState.from_scenario(
            scenario, dtype=rollout.dtype))
        timings["build_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        result = rollout(stack_gains([gains]), ic, progress=progress)
        timings["simulate_s"] = time.perf_counter() - t1
    timings["steps"] = rollout.total_steps
    timings["chunk_steps"] = rollout.chunk_steps
    timings["dtype"] = str(np.dtype(rollout.dtype))
    return bundle, result, evaluate(result, scenario), timings


# ---------------------------------------------------------------------------------------
# The requirement table


def requirement_rows(result: RolloutResult, ev: Evaluation, scenario: Scenario,
                     i: int = 0) -> list[dict[str, Any]]:
    """One row per Section 4.1 requirement: what was measured, the threshold, the signed
    margin (fraction of the threshold) and the verdict, for batch element i."""
    r = scenario.requirements
    acc = result.accumulators
    n = scenario.arms.n_arms
    final_force = [float(acc["final"][i, SIGNAL_INDEX[f"contact_force_arm{k + 1}"]])
                   for k in range(n)]
    max_gap = [float(acc["peak"][i, SIGNAL_INDEX[f"gap_arm{k + 1}"]]) for k in range(n)]
    disp = float(acc["peak"][i, SIGNAL_INDEX["base_displacement"]])
    att = math.degrees(float(acc["peak"][i, SIGNAL_INDEX["base_attitude"]]))
    speed = 100 * float(acc["final"][i, SIGNAL_INDEX["target_speed"]])
    rate = math.degrees(float(acc["final"][i, SIGNAL_INDEX["target_rate"]]))
    hold = float(ev.hold_from[i])
    held = result.duration - hold if math.isfinite(hold) else 0.0
    values = {
        "contact_force": ("final force " + ", ".join(f"{f:.3g}" for f in final_force) + " N",
                          f"<= {r.max_contact_force:g} N",
                          {"final_contact_force_N": final_force}),
        "distance": ("largest gap " + ", ".join(f"{1000 * g:.3g}" for g in max_gap) + " mm",
                     f"<= {1000 * r.distance_tolerance:g} mm", {"largest_gap_m": max_gap}),
        "base_motion": (f"peak {100 * disp:.3g} cm, {att:.3g} deg",
                        f"<= {100 * r.max_base_displacement:g} cm, "
                        f"{r.max_base_attitude_deg:g} deg",
                        {"peak_base_displacement_m": disp, "peak_base_attitude_deg": att}),
        "target_motion": (f"final {speed:.3g} cm/s, {rate:.3g} deg/s",
                          f"<= {r.max_target_speed_cm_s:g} cm/s, "
                          f"{r.max_target_rate_deg_s:g} deg/s",
                          {"final_target_speed_cm_s": speed, "final_target_rate_deg_s": rate}),
        "hold": ((f"1 and 4 held {held:.3g} s (from {hold:.3g} s)" if math.isfinite(hold)
                  else "1 and 4 not met at the end"), f">= {r.hold_time:g} s",
                 {"held_s": held}),
    }
    rows = []
    for name in REQUIREMENTS:
        text, threshold, measured = values[name]
        rows.append({"requirement": name, "value": text, "threshold": threshold,
                     "margin": float(ev.margins[name][i]), "met": bool(ev.met[name][i]),
                     "measured": measured})
    return rows


def format_table(rows: list[dict[str, Any]], ev: Evaluation, i: int = 0) -> str:
    """The short table printed on stdout: requirements, then the Eq. 16 terms and J."""
    w = [max(len(r["requirement"]) for r in rows), max(len(r["value"]) for r in rows),
         max(len(r["threshold"]) for r in rows)]
    head = (f"{'requirement':<{w[0]}}  {'value':<{w[1]}}  {'threshold':<{w[2]}}  "
            f"{'margin':>7}  met")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['requirement']:<{w[0]}}  {r['value']:<{w[1]}}  "
                     f"{r['threshold']:<{w[2]}}  {r['margin']:+7.3f}  "
                     f"{'yes' if r['met'] else 'NO'}")
    verdict = "all requirements met" if ev.passed[i] else "requirements NOT all met"
    if ev.diverged[i]:
        verdict += " (the rollout diverged)"
    lines.append(verdict)
    lost = ", ".join(f"arm {k + 1} {t:.1f} s" if math.isfinite(t) else f"arm {k + 1} never"
                     for k, t in enumerate(ev.contact_lost_at[i]))
    lines.append(f"contact lost for good: {lost}")
    lines.append("Eq. 16 terms: " + ", ".join(
        f"{t} = {ev.terms[i, j]:.4g}" for j, t in enumerate(COST_TERMS)))
    lines.append(f"Eq. 15 cost J = {ev.J[i]:.5g}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# Outputs


def _json_safe(x: Any) -> Any:
    """NaN and inf become null (JSON has neither); numpy scalars and arrays become lists."""
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    return x


def summary_dict(result: RolloutResult, ev: Evaluation, scenario: Scenario,
                 tables: Mapping[str, Any], rows: list[dict[str, Any]], device: jax.Device,
                 timings: Mapping[str, Any], i: int = 0) -> dict[str, Any]:
    """Everything summary.json records about one nominal run."""
    return _json_safe({
        "passed": ev.passed[i],
        "diverged": ev.diverged[i],
        "diverged_at_s": float(result.diverged_at[i]) if ev.diverged[i] else None,
        "requirements": {r["requirement"]: {"met": r["met"], "margin": r["margin"],
                                            "value": r["value"], "threshold": r["threshold"],
                                            **r["measured"]} for r in rows},
        "hold_from_s": ev.hold_from[i],
        "contact_lost_at_s": ev.contact_lost_at[i],
        "cost": {"terms": {t: ev.terms[i, j] for j, t in enumerate(COST_TERMS)},
                 "J": ev.J[i]},
        "gains": tables,
        "duration_s": result.duration,
        "dtype": timings["dtype"],
        "device": {"platform": device.platform, "device_kind": device.device_kind},
        "wall_time_s": {k: timings[k] for k in ("build_s", "simulate_s", "outputs_s", "total_s")
                        if k in timings},
        "steps": timings["steps"],
        "scenario": scenario_to_dict(scenario),
    })


def write_trajectory(path: str | Path, result: RolloutResult, scenario: Scenario,
                     i: int = 0) -> None:
    """trajectory.npz: the log of batch element i.

    time (T,) the instants of qpos (T, nq) and ctrl (T, nu); each SIGNAL by name (T,),
    sampled at signal_time = time - dt (a signal is evaluated at the state before the
    step that the logged qpos ends); dt, log_every, duration; and the rollout's
    divergence flag (a diverged state is frozen, so its signals stay finite).
    """
    log = result.log
    dt = scenario.simulation.dt
    arrays = {"time": log["time"][i], "signal_time": log["time"][i] - dt,
              "qpos": log["qpos"][i], "ctrl": log["ctrl"][i],
              "dt": np.asarray(dt), "log_every": np.asarray(scenario.simulation.log_every),
              "duration": np.asarray(result.duration),
              "diverged": np.asarray(bool(result.diverged[i]))}
    for k, name in enumerate(SIGNALS):
        arrays[name] = log["signals"][i, :, k]
    np.savez_compressed(path, **arrays)


def _initial_signals(scenario: Scenario) -> dict[str, float]:
    """Signals at t = 0 that the scenario fixes: Q = 0, plates `initial_gap` from the
    target (no contact force), the target's initial velocity. The log starts one sample
    later; the control effort at t = 0 is not known without the controller."""
    tm = scenario.target_motion
    out = {"base_displacement": 0.0, "base_attitude": 0.0,
           "target_speed": math.hypot(tm.vx_cm_s, tm.vy_cm_s) / 100,
           "target_rate": abs(math.radians(tm.rate_deg_s))}
    for k in range(scenario.arms.n_arms):
        out[f"contact_force_arm{k + 1}"] = 0.0
        out[f"gap_arm{k + 1}"] = scenario.target.initial_gap
    return out


def accumulators_from_samples(signals: np.ndarray, signal_time: np.ndarray, sample_dt: float,
                              scenario: Scenario, initial: Mapping[str, float] | None = None
                              ) -> dict[str, np.ndarray]:
    """The accumulators of `rollout.Accumulators`, estimated from sampled signals (T, K).

    Peaks are the largest sample (and the value at t = 0 where given), integrals a
    rectangle sum over samples `sample_dt` apart, last_exceed the last sample above its
    threshold, final the last sample, contact times from samples with a non-zero force.
    Returned with a batch axis of 1, as `RolloutResult.accumulators`.
    """
    # Thresholds compared in the signals' own dtype, as inside the scan; sums in float64.
    raw = np.asarray(signals)
    thr = np.asarray(signal_thresholds(scenario)).astype(raw.dtype)
    over = raw > thr
    signals = raw.astype(np.float64)
    thr = thr.astype(np.float64)
    peak = signals.max(axis=0)
    for name, v in (initial or {}).items():
        k = SIGNAL_INDEX[name]
        peak[k] = max(peak[k], v)
    last_exceed = np.where(over.any(axis=0),
                           signal_time[np.where(over, np.arange(len(signal_time))[:, None],
                                                -1).max(axis=0)], -1.0)
    finite = np.isfinite(thr)
    safe = np.where(finite, thr, 1.0)
    excess = np.where(finite, np.maximum(signals - safe, 0.0) / safe, 0.0) ** 2
    n = scenario.arms.n_arms
    touching = signals[:, :n] > 0
    first = np.where(touching.any(0), signal_time[np.argmax(touching, axis=0)], -1.0)
    last = np.where(touching.any(0),
                    signal_time[len(signal_time) - 1 - np.argmax(touching[::-1], axis=0)], -1.0)
    acc = {"peak": peak, "integral": signals.sum(0) * sample_dt, "last_exceed": last_exceed,
           "excess": excess.sum(0) * sample_dt, "final": signals[-1],
           "first_contact": first, "last_contact": last}
    return {k: np.asarray(v, np.float64)[None] for k, v in acc.items()}


def verdicts_from_trajectory(npz_path: str | Path, scenario: Scenario) -> Evaluation:
    """Recomputes the Section 4.1 verdicts (and Eq. 16 terms) from trajectory.npz alone.

    The accumulators are rebuilt from the logged samples (`accumulators_from_samples`)
    and scored by the same `evaluation.evaluate` as the rollout, so the only difference
    from summary.json is sampling:
    - contact_force and target_motion use the final values, which are the last logged
      sample when the duration is a whole number of log intervals: the same numbers;
    - distance and base_motion use peaks: a sampled peak is at most the true one, and
      short of it by at most the signal's change over one log interval (log_every * dt);
    - hold (and hold_from, contact-loss times) use instants known to one log interval:
      the sampled hold_from is earlier by less than log_every * dt, so the hold margin
      is larger by less than log_every * dt / hold_time;
    - the Eq. 16 means are rectangle sums over samples (a few per cent in a short run).
    A verdict can therefore differ only where its margin is within those bounds of 0.
    """
    z = np.load(npz_path)
    signals = np.stack([z[name] for name in SIGNALS], axis=-1)
    sample_dt = float(z["log_every"]) * float(z["dt"])
    acc = accumulators_from_samples(signals, z["signal_time"], sample_dt, scenario,
                                    _initial_signals(scenario))
    qpos = z["qpos"]
    result = RolloutResult(accumulators=acc, diverged=np.asarray([bool(z["diverged"])]),
                           diverged_at=np.asarray([-1.0]), final_qpos=qpos[-1:],
                           final_qvel=np.full_like(qpos[-1:], np.nan),
                           duration=float(z["duration"]))
    return evaluate(result, scenario)


def write_outputs(out: str | Path, bundle: ModelBundle, result: RolloutResult,
                  ev: Evaluation, tables: Mapping[str, Any], device: jax.Device,
                  timings: dict[str, Any], *, animation: bool = True) -> dict[str, Any]:
    """Writes figures, animation, trajectory.npz, gains.toml and summary.json into out."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = bundle.scenario
    t0 = time.perf_counter()
    log = result.log
    signals = {name: log["signals"][0, :, k] for k, name in enumerate(SIGNALS)}
    figures.write_figures(out, bundle, log["time"][0], log["qpos"][0], signals,
                          contact_lost_at=ev.contact_lost_at[0], hold_from=ev.hold_from[0],
                          animation=animation)
    write_trajectory(out / TRAJECTORY_FILE, result, s)
    (out / GAINS_FILE).write_text(gains_toml_text(
        tables, "Gain set of this `diffcapture nominal` run (read it back with --gains)."))
    timings["outputs_s"] = time.perf_counter() - t0
    timings["total_s"] = timings["build_s"] + timings["simulate_s"] + timings["outputs_s"]
    rows = requirement_rows(result, ev, s)
    summary = summary_dict(result, ev, s, tables, rows, device, timings)
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


# ---------------------------------------------------------------------------------------
# Command line


def _progress_printer(duration: float, steps_total: int):
    t0 = time.perf_counter()
    tty = sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        wall = time.perf_counter() - t0
        line = (f"nominal: {duration * done / total:6.1f} / {duration:g} s simulated, "
                f"{wall:6.1f} s wall")
        end = "\r" if tty and done < total else "\n"
        print(line, end=end, file=sys.stderr, flush=True)

    return progress


def register(subparsers) -> None:
    from diffcapture.cli import add_scenario_arguments

    p = subparsers.add_parser(
        "nominal", help="run the nominal capture (Section 4) and write Figs. 5-10, an "
                        "animation, summary.json and trajectory.npz",
        description="Runs the nominal capture of Section 4 with one gain set and writes "
                    "Figs. 5-10 (PNG), capture.gif, summary.json, trajectory.npz and "
                    "gains.toml. Runs on the CPU in JAX's default float type (float32; "
                    "set JAX_ENABLE_X64=1 for float64).")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                   help=f"output folder (default {DEFAULT_OUT})")
    add_scenario_arguments(p)
    p.add_argument("--gains", metavar="FILE",
                   help="gains TOML file: [impedance] m_T c_T k_T m_R c_R k_R (a number or "
                        "one per arm), optional [base_pd] kp_T kp_R kd_T kd_R (e.g. a grid "
                        "or tune best.toml); default runs/grid/best.toml when `diffcapture grid` has "
                        "written it, else the scenario's [impedance]/[base_pd]")
    p.add_argument("--gain", metavar="NAME=VALUE", action="append", default=[],
                   dest="gain_overrides",
                   help="override one gain, e.g. m_T=20 or c_T=[500,600] (repeatable)")
    p.add_argument("--duration", type=float, metavar="SECONDS",
                   help="simulated time (default simulation.duration, 60 s)")
    p.add_argument("--contact", choices=("penalty", "mjx"),
                   help="contact law (default contact.law)")
    p.add_argument("--platform", choices=("cpu", "default"), default="cpu",
                   help="where to run: cpu (default) or JAX's default device (a GPU if any)")
    p.set_defaults(func=run)


def run(args) -> int:
    from diffcapture.cli import scenario_from_args

    t_start = time.perf_counter()
    s = scenario_from_args(args)
    if args.duration is not None:
        if not (math.isfinite(args.duration) and args.duration > 0):
            raise ScenarioError(f"--duration = {args.duration!r} is out of range: allowed > 0")
        s = s.replace(simulation=replace(s.simulation, duration=float(args.duration)))
    if args.contact is not None:
        s = s.replace(contact=replace(s.contact, law=args.contact))
    gains_path = args.gains
    if gains_path is None and GRID_BEST.exists():
        gains_path = str(GRID_BEST)
        print(f"nominal: gains from {gains_path} (the grid's best set)", file=sys.stderr)
    tables = (read_gain_tables(gains_path, s) if gains_path else default_gain_tables(s))
    for text in args.gain_overrides:
        tables = merge_gain_tables(tables, parse_gain_override(text), s, f"--gain {text}")
    device = jax.devices("cpu")[0] if args.platform == "cpu" else jax.devices()[0]
    print(f"nominal: {s.simulation.duration:g} s on {device.platform} "
          f"({device.device_kind}), compiling...", file=sys.stderr, flush=True)
    bundle, result, ev, timings = run_nominal(
        s, tables, device=device, progress=_progress_printer(s.simulation.duration, s.n_steps))
    summary = write_outputs(args.out, bundle, result, ev, tables, device, timings)
    print(format_table(requirement_rows(result, ev, s), ev))
    print(f"wall time {time.perf_counter() - t_start:.1f} s (simulation "
          f"{timings['simulate_s']:.1f} s incl. compile, outputs {timings['outputs_s']:.1f} s), "
          f"{summary['dtype']} on {device.platform}; wrote {args.out}/")
    return 0
