"""What `diffcapture calibrate` writes: calibration.csv and calibration.md (every
combination), sensitivity.csv (rank correlation of every outcome with every choice),
summary.json, and chosen.toml (the chosen combination as a scenario file)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from diffcapture.calibration import (CHOICES, CHOICE_NAMES, PAPER_CONTACT_LOST_S,
                                     PAPER_HOLD_FROM_S, TARGET_AGREEMENT,
                                     TARGET_NARRATIVE_ERROR, CalibrationResult,
                                     contact_stiffness, design_base_pd, scenario_of)
from diffcapture.calibration_analysis import chosen_point, pareto_front, sensitivity
from diffcapture.reports.common import csv_text, device_info, json_safe, write_text
from diffcapture.scenario import Scenario
from diffcapture.scenario_io import scenario_to_toml


def combination_rows(res: CalibrationResult) -> list[dict[str, Any]]:
    """One row per combination: the choices, the derived gains and stiffness, the
    scores, and the Table 2 verdicts as a string of P (pass) and F (fail)."""
    d = res.design
    pd = design_base_pd(d)
    stiffness = contact_stiffness(d["contact_k10"], d["exponent"])
    front = set(pareto_front(res.agreement, res.narrative_error).tolist())
    rows = []
    for i in range(len(res.agreement)):
        row: dict[str, Any] = {"combination": i}
        row.update({k: float(d[k][i]) if d[k].dtype.kind == "f" else int(d[k][i])
                    for k in CHOICE_NAMES})
        row.update({k: float(v[i]) for k, v in pd.items()})
        row["contact_stiffness"] = float(stiffness[i])
        row["table2_agree"] = int(res.agreement[i])
        row["contact_lost_arm1_s"] = float(res.contact_lost[i, 0])
        row["contact_lost_arm2_s"] = float(res.contact_lost[i, 1])
        row["hold_from_s"] = float(res.hold_from[i])
        for j, name in enumerate(("arm1", "arm2", "hold")):
            row[f"error_{name}"] = float(res.narrative_errors[i, j])
        row["narrative_error"] = float(res.narrative_error[i])
        row["worst_case_ok"] = bool(res.worst_case_ok[i])
        row["worst_case_met"] = "".join("1" if res.worst_met[k][i] else "0"
                                        for k in ("contact_force", "distance", "base_motion",
                                                  "target_motion", "hold"))
        row["diverged"] = bool(res.diverged[i])
        row["pareto"] = i in front
        row["table2_verdicts"] = "".join("P" if p else "F" for p in res.table2_passed[i])
        rows.append(row)
    return rows


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if np.isnan(v) else f"{v:.4g}"
    return str(v)


def markdown(res: CalibrationResult, chosen: int, sens: dict, top: int = 20) -> str:
    rows = combination_rows(res)
    n_sets = res.table2_passed.shape[1]
    lines = [f"# Calibration of the open modelling choices ({len(rows)} combinations, "
             f"{res.duration:g} s)", "",
             f"Paper: contact lost at {PAPER_CONTACT_LOST_S[0]} s (arm 1) and "
             f"{PAPER_CONTACT_LOST_S[1]} s (arm 2); requirements 1 and 4 from "
             f"{PAPER_HOLD_FROM_S} s; worst case: requirement 1 met, 2-5 violated.", "",
             "## Ranges", "", "| choice | range | unit | sampled | why |",
             "| --- | --- | --- | --- | --- |"]
    lines += [f"| {c.name} | {c.low:g} - {c.high:g} | {c.unit} | {c.scale} | {c.reason} |"
              for c in CHOICES]
    cols = ["combination", "table2_agree", "narrative_error", "contact_lost_arm1_s",
            "contact_lost_arm2_s", "hold_from_s", "worst_case_ok"] + list(CHOICE_NAMES)
    front = pareto_front(res.agreement, res.narrative_error)
    lines += ["", f"## Pareto front (Table {n_sets and 2} agreement of {n_sets} against "
              "narrative error)", "", "| " + " | ".join(cols) + " |",
              "|" + " --- |" * len(cols)]
    lines += ["| " + " | ".join(_fmt(rows[i][k]) for k in cols) + " |" for i in front]
    lines += ["", f"## Chosen point: combination {chosen}", "",
              "The front point nearest the paper on both axes among combinations that "
              "reproduce the worst case's pattern (see `calibration.chosen_point`); a "
              "ranking to read, not a default.", ""]
    lines += [f"- {k}: {_fmt(rows[chosen][k])}" for k in cols[1:]]
    lines += ["", "## Sensitivity (Spearman rank correlation with each choice)", "",
              "| outcome | " + " | ".join(CHOICE_NAMES) + " |",
              "|" + " --- |" * (len(CHOICE_NAMES) + 1)]
    for name, by in sens.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(by[c]) for c in CHOICE_NAMES) + " |")
    order = np.lexsort((res.narrative_error, -res.agreement))[:top]
    lines += ["", f"## Best {len(order)} by agreement, then narrative error", "",
              "| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    lines += ["| " + " | ".join(_fmt(rows[i][k]) for k in cols) + " |" for i in order]
    return "\n".join(lines) + "\n"


# What write_calibration_outputs writes (besides the figures).
OUTPUT_FILES = ("calibration.csv", "calibration.md", "sensitivity.csv", "chosen.toml",
                "summary.json")


def write_calibration_outputs(res: CalibrationResult, scenario: Scenario,
                              out_dir: str | Path) -> dict[str, Any]:
    """Writes every output into out_dir; returns the summary (also summary.json)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = combination_rows(res)
    sens = sensitivity(res)
    chosen = chosen_point(res)
    write_text(out / "calibration.csv", csv_text(rows))
    write_text(out / "calibration.md", markdown(res, chosen, sens))
    sens_rows = [{"outcome": k, **v} for k, v in sens.items()]
    write_text(out / "sensitivity.csv", csv_text(sens_rows))
    chosen_scenario = scenario_of(scenario, res, chosen)
    write_text(out / "chosen.toml",
               f"# calibration combination {chosen}: see calibration.md\n"
               + scenario_to_toml(chosen_scenario))
    n_dev = res.run.n_devices if res.run is not None else 1
    summary = {
        "combinations": len(rows), "duration_s": res.duration,
        "table2_sets": int(res.table2_passed.shape[1]),
        "elements": int(res.run.layout.n) if res.run is not None else None,
        "computed_chunks": len(res.run.computed_chunks) if res.run is not None else 0,
        "chunk_wall_s": res.run.chunk_wall_s if res.run is not None else [],
        "device": device_info(n_dev),
        "chosen": rows[chosen],
        "pareto": [rows[i] for i in pareto_front(res.agreement, res.narrative_error)],
        "best_agreement": int(res.agreement.max()),
        "meets_targets": int(np.sum((res.agreement >= TARGET_AGREEMENT)
                                    & (res.narrative_error <= TARGET_NARRATIVE_ERROR)
                                    & res.worst_case_ok)),
        "diverged_combinations": int(res.diverged.sum()),
    }
    write_text(out / "summary.json", json.dumps(json_safe(summary), indent=1))
    return summary
