"""Score chosen candidates of a calibration search again, on this machine and in this
process's precision: for instance a GPU search's float32 results rechecked in float64 on
a CPU, or with MJX's stages instead of the fused dynamics. Each candidate's choices are
read from the search's history and run through `run_calibration` (Table 2, the nominal
and the worst case in one batch).

    JAX_ENABLE_X64=1 python experiments/calibration_recheck.py \
        --history docs/results/calibration-search-targets-H200/history.csv \
        --pick best --pick narrative --out runs/recheck-float64

`--pick best` (the lowest loss), `narrative` (the smallest narrative error) or
`GENERATION:CANDIDATE`, repeatable. Writes recheck.json (each candidate's scores in the
history beside the scores here, with the device and the precision) and prints a line
per candidate.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture import (CHOICES, Scenario, ScenarioError, apply_overrides,
                         run_generation, unit_from_design, write_text_file)

SCORES = ("table2_agree", "narrative_error", "contact_lost_arm1_s", "contact_lost_arm2_s",
          "hold_from_s", "worst_case_as_paper", "verdicts")


def read_history(path: Path) -> list[dict]:
    """Rows of a search's history.csv or history.jsonl, numbers as numbers."""
    if path.suffix == ".jsonl":
        return [json.loads(line) for line in path.read_text().splitlines() if line]
    rows = []
    with path.open() as f:
        for row in csv.DictReader(f):
            out = {}
            for k, v in row.items():
                if v in ("true", "false"):
                    out[k] = v == "true"
                elif k == "verdicts":
                    out[k] = v
                else:
                    try:
                        out[k] = int(v)
                    except ValueError:
                        out[k] = float(v)
            rows.append(out)
    return rows


def pick_rows(rows: list[dict], picks: list[str]) -> list[dict]:
    out = []
    for p in picks:
        if p == "best":
            out.append(min(rows, key=lambda r: r["loss"]))
        elif p == "narrative":
            out.append(min(rows, key=lambda r: r["narrative_error"]))
        else:
            try:
                g, c = (int(x) for x in p.split(":"))
            except ValueError:
                raise ScenarioError(f"--pick {p!r}: allowed best, narrative or "
                                    "GENERATION:CANDIDATE") from None
            match = [r for r in rows if r["generation"] == g and r["candidate"] == c]
            if not match:
                raise ScenarioError(f"--pick {p}: no such candidate in the history")
            out.append(match[0])
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--history", required=True, help="a search's history.csv or .jsonl")
    ap.add_argument("--pick", action="append", default=[],
                    help="best, narrative or GENERATION:CANDIDATE (repeatable)")
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    metavar="SECTION.KEY=VALUE")
    ap.add_argument("--out", default="runs/calibration-recheck")
    args = ap.parse_args(argv)
    rows = pick_rows(read_history(Path(args.history)), args.pick or ["best"])
    scenario = apply_overrides(Scenario(), args.overrides)
    design = {c.name: np.asarray([r[c.name] for r in rows]) for c in CHOICES}
    gen = run_generation(scenario, unit_from_design(design), "agreement", design=design)
    dev = jax.devices()[0]
    out = []
    for r, row in zip(rows, gen.rows(0)):
        here = {k: row[k] for k in SCORES}
        out.append({"generation": r["generation"], "candidate": r["candidate"],
                    "in_history": {k: r[k] for k in SCORES}, "here": here})
        print(f"generation {r['generation']}, candidate {r['candidate']}: agreement "
              f"{r['table2_agree']} -> {here['table2_agree']}, narrative error "
              f"{r['narrative_error']:.3f} -> {here['narrative_error']:.3f}, worst case "
              f"as the paper {r['worst_case_as_paper']} -> {here['worst_case_as_paper']}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    summary = {"device": dev.device_kind, "platform": dev.platform,
               "dtype": jnp.dtype(jnp.result_type(float)).name,
               "history": Path(args.history).as_posix(), "overrides": args.overrides,
               "candidates": out}
    write_text_file(Path(args.out) / "recheck.json", json.dumps(summary, indent=1),
                    record=False)


if __name__ == "__main__":
    try:
        main()
    except ScenarioError as e:
        print(f"calibration_recheck: {e}", file=sys.stderr)
        sys.exit(2)
