"""The Monte-Carlo run's files: summary.json, samples.csv, worst/ (scenario and gains
files that `diffcapture nominal` reproduces) and a README.md describing them."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from diffcapture.dispersions import DispersionSpec, sample_row
from diffcapture.gains_io import gains_toml_text
from diffcapture.montecarlo import MonteCarloResult
from diffcapture.reports.common import csv_text, json_safe, write_text
from diffcapture.requirements import REQUIREMENTS
from diffcapture.scenario_io import scenario_to_toml
from diffcapture.sweep import min_margin

HISTOGRAMS = "histograms.png"
SUCCESS_VS_PARAMETERS = "success_vs_parameters.png"


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "gains"


def samples_rows(result: MonteCarloResult) -> list[dict[str, Any]]:
    """One row per (sample, gain set): the drawn values, then each set's verdicts."""
    rows = []
    for i in range(result.samples.n):
        row: dict[str, Any] = {"sample": i, **sample_row(result.samples, i),
                               "impulse_feasible": bool(result.feasible[i])}
        for name, ev in zip(result.names, result.evaluations):
            tag = "" if len(result.names) == 1 else f"{name}:"
            row[f"{tag}passed"] = bool(ev.passed[i])
            row[f"{tag}diverged"] = bool(ev.diverged[i])
            row.update({f"{tag}{k}": v for k, v in ev.requirement_cells(i).items()})
            row[f"{tag}min_margin"] = float(min_margin(ev)[i])
            row[f"{tag}J"] = float(ev.J[i])
        rows.append(row)
    return rows


def write_worst(out: Path, result: MonteCarloResult, k: int) -> dict[str, list[dict]]:
    """worst/<set>/: gains.toml and the k lowest-minimum-margin samples as scenario files,
    with the numbers each gave here (expected.json)."""
    listing = {}
    for j, (name, ev) in enumerate(zip(result.names, result.evaluations)):
        folder = out / "worst" / safe_name(name)
        folder.mkdir(parents=True, exist_ok=True)
        write_text(folder / "gains.toml", gains_toml_text(
            result.tables[j], f"gain set {name!r} of the Monte-Carlo run"))
        entries = []
        for rank, i in enumerate(result.worst(j, k)):
            i = int(i)
            file = f"rank{rank + 1}_sample{i}.toml"
            header = (f"# Monte-Carlo sample {i} (seed {result.samples.seed}), rank {rank + 1} "
                      f"of gain set {name!r} by minimum margin.\n# Reproduce: diffcapture "
                      f"nominal --scenario {file} --gains gains.toml\n")
            write_text(folder / file, header + scenario_to_toml(result.sample_scenario(i)))
            entries.append({"rank": rank + 1, "sample": i, "file": file,
                            "passed": bool(ev.passed[i]), "J": float(ev.J[i]),
                            "min_margin": float(min_margin(ev)[i]),
                            "margins": {r: float(ev.margins[r][i]) for r in REQUIREMENTS},
                            "values": sample_row(result.samples, i)})
        write_text(folder / "expected.json",
                   json.dumps(json_safe(entries), indent=1) + "\n")
        listing[name] = entries
    return listing


README = """# Monte-Carlo run

{n} samples of the dispersions in `spec.toml` (seed {seed}), {duration:g} s each, every
sample run with every gain set ({sets}) in one batch, on {device}.

- `summary.json`: per gain set the success probability with its 95 % Wilson score
  interval (`success`), how the interval's half-width shrinks with N at the observed p
  (`half_width_vs_N`: about z sqrt(p(1-p)/N), i.e. ~1/sqrt(N); ~1/N at p = 0 or 1), each
  requirement's failure rate with its Wilson interval, the quantiles of J and of each
  margin (finite values; `n_not_finite` counts the rest), and for each pair of gain sets
  the difference in success probability with Newcombe's paired (hybrid score) 95 %
  interval from the same samples (`differences`). `impulse_bound_feasible` counts the
  samples that one-sided contact could capture at all (`diffcapture.envelope`), and per
  gain set `success_if_feasible` is the success rate among them and
  `passed_outside_bound` the passes outside them (0 unless something is wrong). Also
  the seed, the spec, N, the duration and the device.
- `samples.csv`: one row per sample: its drawn values (per-arm biases as `name[arm]`)
  and the seed of its measurement noise (`noise_seed`), whether the impulse bound allows
  it (`impulse_feasible`), then per gain set its verdict,
  each requirement's verdict and margin, the minimum margin and J.
- `spec.toml`: the dispersion spec as run (with the seed used).
- `worst/<gain set>/`: `gains.toml` and the samples with the lowest minimum margin as
  scenario files `rank<r>_sample<i>.toml` (the sample's target, contact, measurement
  biases, noise levels and noise seed, delay, its target motion and the run's
  duration); `diffcapture nominal --scenario rank1_sample<i>.toml --gains gains.toml`
  reproduces it. `expected.json` holds what each gave here.
- `{hist}`: histograms of J and of each requirement's margin.
- `{succ}`: success probability in quantile bins of each dispersed parameter, with
  the bins' Wilson intervals.
"""


def spec_toml(spec: DispersionSpec) -> str:
    lines = [f"seed = {spec.seed}"]
    for name, dist in spec.entries.items():
        lines += ["", f"[{name}]", f'distribution = "{dist.kind}"']
        lines += [f"{k} = {v!r}" for k, v in dist.params.items()]
    return "\n".join(lines) + "\n"


def write_montecarlo_outputs(out: str | Path, result: MonteCarloResult,
                             spec: DispersionSpec, device: dict[str, Any],
                             n_worst: int = 5, timings: dict | None = None) -> dict:
    """Writes every file but the figures; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    summary.update({"spec": spec.to_dict(), "device": device, "timings": timings or {}})
    summary["worst"] = write_worst(out, result, n_worst)
    write_text(out / "summary.json", json.dumps(json_safe(summary), indent=1) + "\n")
    write_text(out / "samples.csv", csv_text(samples_rows(result)))
    write_text(out / "spec.toml", spec_toml(spec))
    write_text(out / "README.md", README.format(
        n=result.samples.n, seed=result.samples.seed, duration=result.duration,
        sets=", ".join(result.names), device=f"{device.get('backend')} "
        f"({device.get('device_kind')})", hist=HISTOGRAMS, succ=SUCCESS_VS_PARAMETERS))
    return summary
