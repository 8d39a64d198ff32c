"""The files of `diffcapture grid` and `diffcapture range`: grid.csv, grid.md, best.toml
and summary.json; the Table 3 layout as Markdown and CSV, and its summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from diffcapture.conditions import HEAD_ON_DEG
from diffcapture.control import IMPEDANCE_FIELDS
from diffcapture.envelope import layout_feasible
from diffcapture.evaluation import Evaluation
from diffcapture.outputs import remove_written
from diffcapture.gains_io import GAIN_COLUMNS, format_gain, gains_toml_text, tables_from_row
from diffcapture.reports.common import (GAIN_UNITS, csv_text, device_info, json_default,
                                        write_readme, write_text)
from diffcapture.requirements import MARGIN_DEFINITIONS, REQUIREMENTS
from diffcapture.scenario import Scenario
from diffcapture.scenario_io import scenario_to_dict
from diffcapture.sweep import ApplicabilityResult, GridResult, min_margin


# Units of the CSV columns and summaries of `grid` and `range`.
ROW_UNITS = {**GAIN_UNITS, "direction_deg": "deg", "speed_cm_s": "cm/s",
             "rate_deg_s": "deg/s", "J": "dimensionless (Eq. 15)",
             "e_T": "m", "e_R": "rad", "u_T": "N", "u_R": "N m", "u_J": "N m",
             "e_Tt": "m/s", "e_Rt": "rad/s", "hold_from_s": "s",
             "target_vx_end_cm_s": "cm/s (inertial x, the plates' normal at t = 0)",
             "target_vy_end_cm_s": "cm/s (inertial y, along the plates' faces at t = 0)",
             "target_rate_end_deg_s": "deg/s",
             "contact_lost_arm*_s": "s", "*_margin": "fraction of the requirement's threshold (hold: of hold_time); "
                         "> 0 met, < 0 violated; NaN, with *_met 'not judged', for a "
                         "requirement the run does not judge (summary.json's not_judged)",
             "min_margin": "the smallest *_margin of the row",
             "duration_s": "s", "wall_s": "s"}


def _units() -> dict:
    return {"columns": ROW_UNITS, "margin_definitions": MARGIN_DEFINITIONS}


def grid_rows(res: GridResult) -> list[dict[str, Any]]:
    """One flat row per gain set: gains, each requirement, verdict, Eq. 16 terms, J."""
    out = []
    margins = min_margin(res.evaluation)
    for i, ev_row in enumerate(res.evaluation.rows()):
        row: dict[str, Any] = {"set": i + 1, **res.grid.row(i), "ratio": res.grid.ratio[i]}
        row.update(ev_row)
        row["min_margin"] = float(margins[i])
        if res.grid.paper_pass is not None:
            row["paper_symbol"] = res.grid.paper_symbol[i]
            row["paper_pass"] = res.grid.paper_pass[i]
            row["paper_interpreted"] = res.grid.interpreted[i]
            row["agrees_with_paper"] = bool(res.grid.paper_pass[i] == res.evaluation.passed[i])
        out.append(row)
    return out


_REQ_NUMBER = {name: i + 1 for i, name in enumerate(REQUIREMENTS)}

# Table 2's verdicts are for the paper's 60 s captures (Section 4).
PAPER_DURATION_S = 60.0


def agreement_caveat(res: GridResult) -> str | None:
    """Why the agreement count with Table 2 means nothing for this run (None: it does)."""
    d = res.run.result.duration
    if abs(d - PAPER_DURATION_S) < 1e-9:
        return None
    return (f"not comparable: Table 2's verdicts are for {PAPER_DURATION_S:g} s captures and "
            f"this run is {d:g} s (requirement 5 needs 1 and 4 held for hold_time before "
            f"the end, so a shorter run judges a different requirement)")


def _failed(ev: Evaluation, i: int) -> str:
    if ev.diverged[i]:
        return "diverged"
    return ",".join(str(_REQ_NUMBER[k]) for k in REQUIREMENTS
                    if k not in ev.not_judged and not ev.met[k][i])


# Why a requirement can be left unjudged (cli.common.not_judged).
_NOT_JUDGED_BECAUSE = {
    "hold": "the run is shorter than requirements.hold_time",
    "actuators": "actuators.limits or requirements.judge_actuators is off",
}


def _not_judged_note(ev: Evaluation) -> list[str]:
    if not ev.not_judged:
        return []
    names = "; ".join(f"{_REQ_NUMBER[k]} {k} ({_NOT_JUDGED_BECAUSE.get(k, 'asked for')})"
                      for k in ev.not_judged)
    return ["", f"Not judged: {names}; a pass here means every other requirement is met."]


def grid_markdown(res: GridResult, scenario_note: str = "") -> str:
    """Table 2's layout with our verdict beside the paper's and the agreement count."""
    g, ev = res.grid, res.evaluation
    paper = g.paper_pass is not None
    head = ["m_T", "c_T", "k_T", "m_R", "c_R", "k_R", "m:c:k"]
    head += ["paper", "ours", "failed", "J"] if paper else ["ours", "failed", "J"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    best = res.best
    for i in range(len(g)):
        cells = [f"{g.columns[k][i]:g}" for k in IMPEDANCE_FIELDS] + [g.ratio[i]]
        if paper:
            mark = "✓" if g.paper_pass[i] else "✗"
            cells.append(mark + ("*" if g.interpreted[i] else ""))
        ours = "✓" if ev.passed[i] else "✗"
        cells += [f"**{ours}**" if i == best else ours, _failed(ev, i) or "-",
                  f"{ev.J[i]:.4g}"]
        lines.append("| " + " | ".join(cells) + " |")
    out = [f"# Gain grid ({g.source}, {len(g)} sets)", ""]
    if scenario_note:
        out += [scenario_note, ""]
    out += lines + [""]
    out.append("failed: numbers of the Section 4.1 requirements not met (1 contact force, "
               "2 distance, 3 base motion, 4 target motion, 5 hold, 6 actuators). Bold: the "
               "best set (smallest Eq. 15 J among those that pass). A diverged set has "
               "J = nan.")
    out += _not_judged_note(ev)
    agree = res.agreement()
    caveat = agreement_caveat(res)
    if agree is not None and caveat:
        out += ["", f"Agreement with the paper: {caveat}."]
    elif agree is not None:
        out.append("")
        out.append("paper: Table 2's Result; * marks a cell whose symbol was lost or garbled "
                   "in the paper's extraction and is read as a pass.")
        out.append("")
        out.append(f"Agreement with the paper: {agree['agree']} of {agree['of']} sets "
                   f"({agree['agree_printed']} of the {agree['of_printed']} with a printed "
                   "symbol).")
    n_div = int(ev.diverged.sum())
    out.append("")
    out.append(f"Passed: {int(ev.passed.sum())} of {len(g)}; diverged: {n_div}.")
    return "\n".join(out) + "\n"


def write_grid_outputs(res: GridResult, scenario: Scenario, out_dir: str | Path) -> dict:
    """grid.csv, grid.md, best.toml (if any set passes) and summary.json in out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "grid.csv", csv_text(grid_rows(res)))
    write_text(out / "grid.md", grid_markdown(res))
    best = res.best
    best_path = out / "best.toml"
    if best is not None:
        row = res.grid.row(best)
        write_text(best_path, gains_toml_text(
            tables_from_row(row), f"Best gain set of `diffcapture grid` ({res.grid.source}, set {best + 1}): "
                 f"smallest Eq. 15 J = {res.evaluation.J[best]:.6g} among the "
                 f"{int(res.evaluation.passed.sum())} sets that met every requirement."))
    elif best_path.exists() and not remove_written(best_path):
        # a stale best of ours would mislead `range`; a file the tool did not write stays
        print(f"note: {best_path} was not written by this tool and is left as it is")
    ev = res.evaluation
    steps = int(round(res.run.result.duration / scenario.simulation.dt))
    computed = len(res.run.computed_chunks)
    summary = {
        "source": res.grid.source,
        "n_sets": len(res.grid),
        "duration_s": res.run.result.duration,
        "n_passed": int(ev.passed.sum()),
        "n_diverged": int(ev.diverged.sum()),
        "not_judged": list(ev.not_judged),
        "best": None if best is None else {"set": best + 1, "J": float(ev.J[best]),
                                           "gains": res.grid.row(best)},
        "agreement": res.agreement(),
        "agreement_caveat": agreement_caveat(res),
        "key": res.run.key,
        "chunks": {"n": res.run.layout.n_chunks, "size": res.run.layout.size,
                   "computed": computed, "wall_s": res.run.chunk_wall_s},
        "wall_s": res.wall_s,
        "env_steps": len(res.grid) * steps,
        "device": device_info(res.run.n_devices),
        "units": _units(),
        "scenario": scenario_to_dict(scenario),
    }
    write_text(out / "summary.json", json.dumps(summary, indent=1, default=json_default))
    files = {"grid.csv": "one row per gain set: gains, each requirement's margin and "
                         "verdict, the Eq. 16 terms and J (units in summary.json)",
             "grid.md": "the grid in Table 2's layout with our verdict beside the paper's",
             "best.toml": "the passing set with the smallest J, as a gains file (--gains); "
                          "absent when no set passes",
             "summary.json": "counts, the best set, agreement with Table 2, chunks, wall "
                             "time, device, units, the scenario",
             "chunks/": "finished chunks of the batch, reused when the command is run again"}
    write_readme(out, "`diffcapture grid`: a gain grid on the nominal case", files)
    return summary


def applicability_rows(res: ApplicabilityResult) -> list[dict[str, Any]]:
    d, s, r = res.layout.states()
    m = len(d)
    margins = min_margin(res.evaluation)
    out = []
    for i, ev_row in enumerate(res.evaluation.rows()):
        g = i // m
        j = i % m
        row: dict[str, Any] = {"gains": res.labels[g], "direction_deg": float(d[j]),
                               "speed_cm_s": float(s[j]), "rate_deg_s": float(r[j])}
        row.update(ev_row)
        row["min_margin"] = float(margins[i])
        out.append(row)
    return out


def table3_markdown(res: ApplicabilityResult, feasible: np.ndarray | None = None) -> str:
    """Table 3's layout per gain set and direction: rows V0, columns omega0, ✓ / ✗ with the
    numbers of the failed requirements; with `feasible` ((directions, speeds, rates) bool,
    `envelope.layout_feasible`), cells that the impulse bound rules out for any gains are
    marked † and counted."""
    lay = res.layout
    passed = res.cube(res.evaluation.passed)
    idx = np.arange(len(res.evaluation.passed)).reshape(passed.shape)
    out = ["# Applicability range (Table 3 layout)", ""]
    for g, label in enumerate(res.labels):
        gains = res.gain_sets[g]
        out.append(f"## Gains: {label}")
        out.append("")
        out.append(", ".join(f"{k} = {format_gain(gains[k])}" for k in GAIN_COLUMNS))
        out.append("")
        for di, direction in enumerate(lay.directions_deg):
            if len(lay.directions_deg) > 1 or direction != HEAD_ON_DEG:
                out += [f"Velocity direction {direction:g} deg (180 = head-on).", ""]
            out.append("| V0 (cm/s) \\ ω0 (deg/s) | "
                       + " | ".join(f"{v:g}" for v in lay.rates_deg_s) + " |")
            out.append("|---|" + "---|" * len(lay.rates_deg_s))
            for si, speed in enumerate(lay.speeds_cm_s):
                cells = []
                for ri in range(len(lay.rates_deg_s)):
                    i = idx[g, di, si, ri]
                    cell = ("✓" if passed[g, di, si, ri]
                            else f"✗ {_failed(res.evaluation, i)}".rstrip())
                    if feasible is not None and not feasible[di, si, ri]:
                        cell += " †"
                    cells.append(cell)
                out.append(f"| {speed:g} | " + " | ".join(cells) + " |")
            n_ok = int(passed[g, di].sum())
            line = f"{n_ok} of {passed[g, di].size} initial states pass"
            if feasible is not None:
                line += (f"; the impulse bound allows {int(feasible[di].sum())} of them "
                         f"(†: ruled out for any gains)")
            out += ["", line + ".", ""]
    out.append("✗ n,m: the numbers of the Section 4.1 requirements not met (1 contact "
               "force, 2 distance, 3 base motion, 4 target motion, 5 hold, 6 actuators).")
    if feasible is not None:
        out.append("†: one-sided plate contact cannot take out this spin while leaving the "
                   "target's speed within its limit, whatever the gains "
                   "(`diffcapture.envelope`: I (|w0| - w_max) > (L + mu d) m (V0 + v_max)).")
    out += _not_judged_note(res.evaluation)
    return "\n".join(out) + "\n"


def write_applicability_outputs(res: ApplicabilityResult, scenario: Scenario,
                                out_dir: str | Path, stem: str = "table3") -> dict:
    """<stem>.csv (one row per gain set and initial state), <stem>.md, summary json."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / f"{stem}.csv", csv_text(applicability_rows(res)))
    feasible = layout_feasible(scenario, res.layout)
    write_text(out / f"{stem}.md", table3_markdown(res, feasible))
    steps = int(round(res.run.result.duration / scenario.simulation.dt))
    passed = res.cube(res.evaluation.passed)
    summary = {
        "layout": {"speeds_cm_s": res.layout.speeds_cm_s, "rates_deg_s": res.layout.rates_deg_s,
                   "directions_deg": res.layout.directions_deg},
        "gain_sets": dict(zip(res.labels, res.gain_sets)),
        "n_passed": {l: int(passed[g].sum()) for g, l in enumerate(res.labels)},
        "n_states": len(res.layout),
        # States that one-sided contact could capture at all (envelope.ImpulseBound).
        "n_feasible": int(feasible.sum()),
        "n_diverged": int(res.evaluation.diverged.sum()),
        "not_judged": list(res.evaluation.not_judged),
        "duration_s": res.run.result.duration,
        "key": res.run.key,
        "chunks": {"n": res.run.layout.n_chunks, "size": res.run.layout.size,
                   "computed": len(res.run.computed_chunks), "wall_s": res.run.chunk_wall_s},
        "wall_s": res.wall_s,
        "env_steps": len(res.evaluation.passed) * steps,
        "device": device_info(res.run.n_devices),
        "units": _units(),
    }
    write_text(out / f"{stem}_summary.json",
                json.dumps(summary, indent=1, default=json_default))
    _range_readme(out)
    return summary


def _range_readme(out: Path) -> None:
    """README.md of a `range` folder, naming the files that are there."""
    known = {
        "table3.csv": "one row per gain set and target initial state (direction, speed, "
                      "rate): margins, verdicts, Eq. 16 terms, J",
        "table3.md": "Table 3's layout: pass or the failed requirements' numbers",
        "table3_summary.json": "layout, gain sets, cells passed, wall time, device, units",
        "map.csv": "the --fine map, as table3.csv", "map.md": "the --fine map as tables",
        "map_summary.json": "the --fine map's summary, as table3_summary.json",
        "chunks/": "finished chunks of the batches, reused when the command is run again"}
    files = {k: v for k, v in known.items() if (out / k.rstrip("/")).exists()}
    if "map.csv" in files:
        files["map_*.png"] = "heatmaps of the --fine map (written after the map)"
    write_readme(out, "`diffcapture range`: applicability over the target's initial state",
                 files)
