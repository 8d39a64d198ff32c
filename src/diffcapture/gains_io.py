"""Gain sets in files and rows: the one reader, the one writer and (through
`scenario.check_gain`) the one validator of the `[impedance]` / `[base_pd]` gains TOML.

`diffcapture grid` and `diffcapture tune` write best.toml with `gains_toml_text`;
`nominal --gains`, `range --gains` and `tune --start` read it back with
`read_gain_tables`. A file holds `[impedance]` m_T, c_T, k_T, m_R, c_R, k_R (each a
number for both arms, or one per arm) and optionally `[base_pd]` kp_T, kp_R, kd_T, kd_R;
keys it leaves out keep the scenario's values; unknown tables, unknown keys and
out-of-range values are refused with the file's name, the field and its allowed range.

Three views of one gain set, converted here: the tables {"impedance": {...}, "base_pd":
{...}} of a file, a flat row {m_T: ..., kd_R: ...} (one value for both arms, as a grid
holds it; a map's row may hold a list, one value per arm), and the `control.Gains`
PyTree the rollout takes.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from diffcapture.control import (BASE_PD_FIELDS, IMPEDANCE_FIELDS, BasePDGains, Gains,
                                 ImpedanceGains, make_gains)
from diffcapture.errors import InvalidGainError, ScenarioError
from diffcapture.scenario import Scenario, check_gain
from diffcapture.scenario_io import read_toml_file

GAIN_COLUMNS = IMPEDANCE_FIELDS + BASE_PD_FIELDS
_TABLE_FIELDS = {"impedance": IMPEDANCE_FIELDS, "base_pd": BASE_PD_FIELDS}


def default_gain_tables(scenario: Scenario) -> dict[str, dict[str, Any]]:
    """The scenario's own gain set as {"impedance": {...}, "base_pd": {...}}."""
    return {"impedance": {f: float(getattr(scenario.impedance, f)) for f in IMPEDANCE_FIELDS},
            "base_pd": {f: float(getattr(scenario.base_pd, f)) for f in BASE_PD_FIELDS}}


def merge_gain_tables(tables: Mapping[str, Mapping[str, Any]], update: Mapping[str, Any],
                      scenario: Scenario, where: str) -> dict[str, dict[str, Any]]:
    """`tables` with the values of `update` ({"impedance": {...}, "base_pd": {...}})
    validated and merged in; unknown tables or keys are refused by name."""
    unknown = sorted(set(update) - set(_TABLE_FIELDS))
    if unknown:
        raise ScenarioError(f"{where}: unknown table [{unknown[0]}]: a gains file has "
                            "[impedance] and optionally [base_pd]")
    out = {k: dict(v) for k, v in tables.items()}
    n_arms = scenario.arms.n_arms
    for table, values in update.items():
        if not isinstance(values, Mapping):
            raise ScenarioError(f"{where}: [{table}] must be a table")
        bad = sorted(set(values) - set(_TABLE_FIELDS[table]))
        if bad:
            raise ScenarioError(f"{where}: unknown key {table}.{bad[0]}: allowed keys are "
                                f"{', '.join(_TABLE_FIELDS[table])}")
        for key, v in values.items():
            out[table][key] = check_gain(f"{table}.{key}", v, where,
                                         n_arms if table == "impedance" else None)
    return out


def read_gain_tables(path: str | Path, scenario: Scenario) -> dict[str, dict[str, Any]]:
    """The gain tables of a gains TOML file, validated and completed with the scenario's
    values for keys the file leaves out."""
    data = read_toml_file(path)
    if "impedance" not in data:
        raise ScenarioError(f"{path}: a gains file needs an [impedance] table")
    return merge_gain_tables(default_gain_tables(scenario), data, scenario, str(path))


def gains_from_tables(tables: Mapping[str, Mapping[str, Any]], scenario: Scenario,
                      dtype=None) -> Gains:
    """The Gains PyTree of validated tables."""
    return make_gains(scenario, impedance=tables["impedance"], base_pd=tables["base_pd"],
                      dtype=dtype)


def load_gains(path: str | Path, scenario: Scenario) -> Gains:
    """Gains from a gains TOML file (see `read_gain_tables`)."""
    return gains_from_tables(read_gain_tables(path, scenario), scenario)


def tables_from_gains(gains: Gains) -> dict[str, dict[str, Any]]:
    """The tables of one (unbatched) gain set; an impedance gain equal on every arm is
    one number, so the file written from it is a scenario file too."""
    imp = {}
    for f in IMPEDANCE_FIELDS:
        v = np.asarray(getattr(gains.impedance, f), float).ravel()
        imp[f] = (float(v[0]) if np.allclose(v, v[0], rtol=1e-12, atol=0)
                  else [float(x) for x in v])
    pd = {f: float(np.asarray(getattr(gains.base_pd, f))) for f in BASE_PD_FIELDS}
    return {"impedance": imp, "base_pd": pd}


def tables_from_row(row: Mapping[str, float]) -> dict[str, dict[str, float]]:
    """The tables of a flat row (one value for both arms)."""
    return {table: {f: float(row[f]) for f in fields} for table, fields in _TABLE_FIELDS.items()}


def gains_toml_text(tables: Mapping[str, Mapping[str, Any]], comment: str = "") -> str:
    """A gains file that `read_gain_tables` (and `--gains`, `--start`) reads back."""
    lines = [f"# {line}" for line in comment.splitlines()]
    for table in ("impedance", "base_pd"):
        lines += ["", f"[{table}]"] if lines else [f"[{table}]"]
        for key, v in tables[table].items():
            text = ("[" + ", ".join(repr(float(x)) for x in v) + "]"
                    if isinstance(v, list) else repr(float(v)))
            lines.append(f"{key} = {text}")
    return "\n".join(lines) + "\n"


def parse_gain_override(text: str) -> dict[str, dict[str, Any]]:
    """`name=value` or `table.name=value` (value in TOML syntax, e.g. `c_T=[500, 600]`)."""
    if "=" not in text:
        raise ScenarioError(f"--gain {text!r}: expected name=value, e.g. m_T=20")
    name, raw = (part.strip() for part in text.split("=", 1))
    table, _, key = name.rpartition(".")
    if not table:
        table = ("impedance" if key in IMPEDANCE_FIELDS else
                 "base_pd" if key in BASE_PD_FIELDS else "")
    if not table:
        raise ScenarioError(f"--gain {text!r}: unknown gain {key!r}: allowed "
                            f"{', '.join(GAIN_COLUMNS)}")
    bad = ScenarioError(f"--gain {text!r}: {raw!r} is not a number or a list of numbers "
                        "on one line")
    if any(ch in text for ch in "\n\r\x00"):
        raise bad
    try:
        parsed = tomllib.loads(f"v = {raw}")
    except ValueError:  # TOMLDecodeError, or a number Python cannot hold
        raise bad from None
    if set(parsed) != {"v"}:
        raise bad
    value = parsed["v"]
    return {table: {key: value}}


def scenario_gains(scenario: Scenario) -> dict[str, float]:
    """The scenario's own gain set as one flat row."""
    row = {k: float(getattr(scenario.impedance, k)) for k in IMPEDANCE_FIELDS}
    row.update({k: float(getattr(scenario.base_pd, k)) for k in BASE_PD_FIELDS})
    return row


def load_gains_row(path: str | Path, scenario: Scenario, *,
                   per_arm: bool = False) -> dict[str, Any]:
    """A gains file as one flat row, completed from the scenario. A grid row holds one
    set for both arms, so per-arm values (lists) are refused unless `per_arm` (a map's
    rows, `range --gains`, may differ between the arms)."""
    tables = read_gain_tables(path, scenario)
    for key, v in tables["impedance"].items():
        if isinstance(v, list) and not per_arm:
            raise InvalidGainError(f"{path}: impedance.{key} = {v!r} is out of range: "
                                   "allowed one number for both arms in a grid")
    return {**tables["impedance"], **tables["base_pd"]}


def format_gain(value: Any) -> str:
    """A row's gain value for a table: a number, or one number per arm in brackets."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(f"{float(v):g}" for v in value) + "]"
    return f"{float(value):g}"


def gains_batch(rows: Sequence[Mapping[str, Any]], n_arms: int) -> Gains:
    """A numpy-valued batch of Gains from flat rows: an impedance gain is one value for
    every arm or a list of `n_arms` values (per-arm rows, `load_gains_row(per_arm=True)`)."""
    def per_arm(value, key):
        v = np.asarray(value, np.float64)
        if v.ndim == 1 and v.size != n_arms:
            raise InvalidGainError(f"impedance.{key} = {list(value)!r} is out of range: "
                                   f"allowed one number or {n_arms} (one per arm)")
        return np.broadcast_to(v, (n_arms,))

    imp = {k: np.stack([per_arm(r[k], k) for r in rows]) for k in IMPEDANCE_FIELDS}
    return Gains(
        impedance=ImpedanceGains(**imp),
        base_pd=BasePDGains(**{k: np.asarray([r[k] for r in rows], np.float64)
                               for k in BASE_PD_FIELDS}))


def scenario_with_gains(path: str | Path, scenario: Scenario) -> Scenario:
    """The scenario with its [impedance] and [base_pd] sections taken from a gains file
    (one value for both arms), for jobs that vary the scenario around a gain set."""
    row = load_gains_row(path, scenario)
    return scenario.replace(
        impedance=type(scenario.impedance)(**{f: row[f] for f in IMPEDANCE_FIELDS}),
        base_pd=type(scenario.base_pd)(**{f: row[f] for f in BASE_PD_FIELDS}))
