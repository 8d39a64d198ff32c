"""The files of `diffcapture nominal`: trajectory.npz, gains.toml and summary.json, the
table printed on stdout, and the check that recomputes the verdicts from the trajectory
alone."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np

from diffcapture.cost import COST_TERMS
from diffcapture.evaluation import Evaluation, evaluate
from diffcapture.gains_io import gains_toml_text
from diffcapture.mjcf import ModelBundle
from diffcapture.nominal import requirement_rows
from diffcapture.plots.capture import write_figures
from diffcapture.plots.style import ANIMATION_FILE, FIGURE_NAMES, figure_file
from diffcapture.reports.common import json_safe, record_files, write_text
from diffcapture.rollout import RolloutResult
from diffcapture.scenario import Scenario
from diffcapture.scenario_io import scenario_to_dict
from diffcapture.signals import SIGNALS, accumulators_from_samples, initial_signals

SUMMARY_FILE = "summary.json"
TRAJECTORY_FILE = "trajectory.npz"
GAINS_FILE = "gains.toml"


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
                     f"{'not judged' if r['met'] is None else 'yes' if r['met'] else 'NO'}")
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


def summary_dict(result: RolloutResult, ev: Evaluation, scenario: Scenario,
                 tables: Mapping[str, Any], rows: list[dict[str, Any]], device: jax.Device,
                 timings: Mapping[str, Any], i: int = 0) -> dict[str, Any]:
    """Everything summary.json records about one nominal run."""
    return json_safe({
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
                                    initial_signals(scenario))
    qpos = z["qpos"]
    result = RolloutResult(accumulators=acc, diverged=np.asarray([bool(z["diverged"])]),
                           diverged_at=np.asarray([-1.0]), final_qpos=qpos[-1:],
                           final_qvel=np.full_like(qpos[-1:], np.nan),
                           duration=float(z["duration"]))
    return evaluate(result, scenario)


def output_names(animation: bool = True, first_figure: int = 5) -> list[str]:
    """The files `write_outputs` writes into its folder."""
    names = [figure_file(first_figure + k, n) for k, n in enumerate(FIGURE_NAMES)]
    names += [ANIMATION_FILE] if animation else []
    return names + [TRAJECTORY_FILE, GAINS_FILE, SUMMARY_FILE]


def write_outputs(out: str | Path, bundle: ModelBundle, result: RolloutResult,
                  ev: Evaluation, tables: Mapping[str, Any], device: jax.Device,
                  timings: dict[str, Any], *, animation: bool = True) -> dict[str, Any]:
    """Writes figures, animation, trajectory.npz, gains.toml and summary.json into out."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record_files(out / name for name in output_names(animation))
    s = bundle.scenario
    t0 = time.perf_counter()
    log = result.log
    signals = {name: log["signals"][0, :, k] for k, name in enumerate(SIGNALS)}
    write_figures(out, bundle, log["time"][0], log["qpos"][0], signals,
                  contact_lost_at=ev.contact_lost_at[0], hold_from=ev.hold_from[0],
                  animation=animation)
    write_trajectory(out / TRAJECTORY_FILE, result, s)
    write_text(out / GAINS_FILE, gains_toml_text(
        tables, "Gain set of this `diffcapture nominal` run (read it back with --gains)."))
    timings["outputs_s"] = time.perf_counter() - t0
    timings["total_s"] = timings["build_s"] + timings["simulate_s"] + timings["outputs_s"]
    rows = requirement_rows(result, ev, s)
    summary = summary_dict(result, ev, s, tables, rows, device, timings)
    write_text(out / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
    return summary
