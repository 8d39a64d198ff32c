"""The files of `diffcapture nominal`: figures, trajectory.npz (`reports.trajectory`),
gains.toml, summary.json, verdict.txt (the table also printed on stdout) and README.md."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Mapping

import jax

from diffcapture.cost import COST_TERMS
from diffcapture.evaluation import Evaluation
from diffcapture.gains_io import gains_toml_text
from diffcapture.mjcf import ModelBundle
from diffcapture.nominal import requirement_rows
from diffcapture.plots.capture import write_figures
from diffcapture.plots.style import ANIMATION_FILE, EXTRA_FIGURES, FIGURE_NAMES, figure_file
from diffcapture.reports.common import (GAIN_UNITS, json_safe, record_files, write_readme,
                                        write_text)
from diffcapture.reports.trajectory import (log_from_t0, verdicts_from_trajectory,  # noqa: F401
                                            write_trajectory)
from diffcapture.requirements import MARGIN_DEFINITIONS
from diffcapture.rollout import RolloutResult
from diffcapture.scenario import Scenario
from diffcapture.scenario_io import scenario_to_dict

SUMMARY_FILE = "summary.json"
TRAJECTORY_FILE = "trajectory.npz"
GAINS_FILE = "gains.toml"
VERDICT_FILE = "verdict.txt"


def format_table(rows: list[dict[str, Any]], ev: Evaluation, i: int = 0) -> str:
    """The short table printed on stdout: requirements, then the Eq. 16 terms and J."""
    w = [max(len(r["requirement"]) for r in rows), max(len(r["value"]) for r in rows),
         max(len(r["threshold"]) for r in rows)]
    head = (f"{'requirement':<{w[0]}}  {'value':<{w[1]}}  {'threshold':<{w[2]}}  "
            f"{'margin':>7}  met")
    lines = [head, "-" * len(head)]
    for r in rows:  # an unjudged requirement's margin means nothing: a dash
        margin = f"{r['margin']:+7.3f}" if r["met"] is not None else f"{'-':>7}"
        lines.append(f"{r['requirement']:<{w[0]}}  {r['value']:<{w[1]}}  "
                     f"{r['threshold']:<{w[2]}}  {margin}  "
                     f"{'not judged' if r['met'] is None else 'yes' if r['met'] else 'NO'}")
    verdict = "all requirements met" if ev.passed[i] else "requirements NOT all met"
    if ev.diverged[i]:
        verdict += " (the rollout diverged)"
    lines.append(verdict)
    lost = ", ".join(f"arm {k + 1} {t:.1f} s" if math.isfinite(t)
                     else f"arm {k + 1} not lost (never touched, or touching at the end)"
                     for k, t in enumerate(ev.contact_lost_at[i]))
    lines.append(f"contact lost for good: {lost}")
    lines.append("Eq. 16 terms: " + ", ".join(
        f"{t} = {ev.terms[i, j]:.4g}" for j, t in enumerate(COST_TERMS)))
    lines.append(f"Eq. 15 cost J = {ev.J[i]:.5g}")
    return "\n".join(lines)


# Eq. 16's terms: unit and definition (cost.cost_terms).
COST_TERM_DOCS = {
    "e_T": ("m", "peak base centre-of-mass displacement"),
    "e_R": ("rad", "peak base attitude error"),
    "u_T": ("N", "mean |u_Tx| + mean |u_Ty|, the body-frame base forces"),
    "u_R": ("N m", "mean |u_Rz|, the base torque"),
    "u_J": ("N m", "sum over every joint of both arms of mean |joint torque|"),
    "e_Tt": ("m/s", "mean target speed"),
    "e_Rt": ("rad/s", "mean |target rate|"),
}


def cost_dict(ev: Evaluation, scenario: Scenario, i: int = 0) -> dict[str, Any]:
    """Eq. 15's J with every term and coefficient by name, with units."""
    c = scenario.cost
    coefficients = {}
    for j, t in enumerate(COST_TERMS):
        unit, definition = COST_TERM_DOCS[t]
        p1 = 1.0 / c.reference_scales[j]
        coefficients[t] = {
            "definition": definition, "unit": unit, "value": ev.terms[i, j],
            "reference_scale": c.reference_scales[j], "reference_scale_unit": unit,
            "P_i1": p1, "P_i1_unit": f"1/({unit})", "P_i2": c.relevance[j],
            "P_i": p1 * c.relevance[j], "weighted": p1 * c.relevance[j] * ev.terms[i, j]}
    return {"J": ev.J[i],
            "J_definition": "Eq. 15: J = sum_i P_i term_i, P_i = P_i1 P_i2, P_i1 = 1 / "
                            "reference_scale_i (cost.reference_scales), P_i2 the paper's "
                            "relevance weights (cost.relevance); dimensionless",
            "terms": {t: ev.terms[i, j] for j, t in enumerate(COST_TERMS)},
            "term_units": {t: COST_TERM_DOCS[t][0] for t in COST_TERMS},
            "coefficients": coefficients}


def summary_dict(result: RolloutResult, ev: Evaluation, scenario: Scenario,
                 tables: Mapping[str, Any], rows: list[dict[str, Any]], device: jax.Device,
                 timings: Mapping[str, Any], i: int = 0) -> dict[str, Any]:
    """Everything summary.json records about one nominal run."""
    arms = [f"arm{k + 1}" for k in range(scenario.arms.n_arms)]
    return json_safe({
        "passed": ev.passed[i],
        "diverged": ev.diverged[i],
        "diverged_at_s": float(result.diverged_at[i]) if ev.diverged[i] else None,
        "requirements": {r["requirement"]: {
            "met": r["met"], "margin": r["margin"],
            "margin_definition": MARGIN_DEFINITIONS[r["requirement"]],
            "value": r["value"], "threshold": r["threshold"], "measured": r["measured"]}
            for r in rows},
        "hold_from_s": ev.hold_from[i],
        "contact_lost_at_s": dict(zip(arms, ev.contact_lost_at[i])),
        "cost": cost_dict(ev, scenario, i),
        "gains": tables,
        "duration_s": result.duration,
        "dtype": timings["dtype"],
        "device": {"platform": device.platform, "device_kind": device.device_kind},
        "wall_time_s": {k: timings[k] for k in ("build_s", "simulate_s", "outputs_s", "total_s")
                        if k in timings},
        "steps": timings["steps"],
        "units": {
            "margin": "fraction of the requirement's threshold (hold: of hold_time); > 0 "
                      "met with that room, < 0 violated by that fraction",
            "measured": "in each field's name: _N newtons, _m metres, _deg degrees, "
                        "_cm_s cm/s, _deg_s deg/s, _s seconds",
            "hold_from_s": "s", "contact_lost_at_s": "s (null: never touched, or still "
                                                     "touching at the end)",
            "gains": GAIN_UNITS, "scenario": "as `diffcapture scenario` documents each key",
        },
        "scenario": scenario_to_dict(scenario),
    })


def _readme_files(out: Path) -> dict[str, str]:
    files = {}
    for n, name in enumerate(FIGURE_NAMES, start=5):
        files[figure_file(n, name)] = f"the paper's Fig. {n} equivalent ({name.replace('_', ' ')})"
    for name, text in EXTRA_FIGURES.items():
        files[f"{name}.png"] = text
    files[ANIMATION_FILE] = ("animation of the capture from t = 0, with time, contact "
                             "forces and the target's speed and rate")
    files[SUMMARY_FILE] = ("verdicts of the Section 4.1 requirements (margin and its "
                           "definition, measured values per arm), Eq. 15 cost with named "
                           "terms and coefficients, gains, device, wall times, scenario")
    files[TRAJECTORY_FILE] = ("the logged samples from t = 0 every log_every steps "
                              "(numpy.load): qpos, qvel, ctrl (delivered) and command "
                              "(asked for) at `time`, with column names and units; every "
                              "signal by name with its unit at `signal_time`, one step "
                              "earlier (a signal is taken from the state a step starts "
                              "from); initial and final qvel exact")
    files[GAINS_FILE] = "the gain set of this run (read it back with --gains)"
    files[VERDICT_FILE] = ("the verdict table the job printed: each requirement's value, "
                           "threshold, margin and verdict, when contact was lost, the Eq. 16 "
                           "terms and J")
    return files


def output_names(animation: bool = True, first_figure: int = 5) -> list[str]:
    """The files `write_outputs` writes into its folder."""
    names = [figure_file(first_figure + k, n) for k, n in enumerate(FIGURE_NAMES)]
    names += [ANIMATION_FILE] if animation else []
    names += [f"{name}.png" for name in EXTRA_FIGURES]
    return names + [TRAJECTORY_FILE, GAINS_FILE, SUMMARY_FILE, VERDICT_FILE, "README.md"]


def write_outputs(out: str | Path, bundle: ModelBundle, result: RolloutResult,
                  ev: Evaluation, tables: Mapping[str, Any], device: jax.Device,
                  timings: dict[str, Any], *, animation: bool = True) -> dict[str, Any]:
    """Writes figures, animation, trajectory.npz, gains.toml, summary.json, verdict.txt
    and README.md into out."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record_files(out / name for name in output_names(animation))
    s = bundle.scenario
    t0 = time.perf_counter()
    log = log_from_t0(result, bundle)
    write_figures(out, bundle, log["time"], log["qpos"], log["signals"], ctrl=log["ctrl"],
                  qvel=log["qvel"],
                  contact_lost_at=ev.contact_lost_at[0], hold_from=ev.hold_from[0],
                  animation=animation)
    write_trajectory(out / TRAJECTORY_FILE, result, bundle)
    write_text(out / GAINS_FILE, gains_toml_text(
        tables, "Gain set of this `diffcapture nominal` run (read it back with --gains)."))
    timings["outputs_s"] = time.perf_counter() - t0
    timings["total_s"] = timings["build_s"] + timings["simulate_s"] + timings["outputs_s"]
    rows = requirement_rows(result, ev, s)
    summary = summary_dict(result, ev, s, tables, rows, device, timings)
    write_text(out / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
    write_text(out / VERDICT_FILE, format_table(rows, ev) + "\n")
    files = _readme_files(out)
    if not animation:
        files.pop(ANIMATION_FILE)
    write_readme(out, "`diffcapture nominal`: the nominal capture of Section 4", files)
    return summary
