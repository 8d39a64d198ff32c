"""Gain-set files: the `[impedance]` / `[base_pd]` TOML that every job reads and writes.

One reader for all jobs: `diffcapture grid` writes best.toml, `diffcapture tune` writes
best.toml, `nominal`, `range` and `tune --start` read them back. A file holds
`[impedance]` m_T, c_T, k_T, m_R, c_R, k_R (each a number for both arms, or one per arm)
and optionally `[base_pd]` kp_T, kp_R, kd_T, kd_R; keys it leaves out keep the scenario's
values; unknown tables, unknown keys and out-of-range values are refused by name.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

from diffcapture.control import BASE_PD_FIELDS, IMPEDANCE_FIELDS, Gains, make_gains
from diffcapture.scenario import Scenario, ScenarioError, read_toml_file

# Allowed range of each gain: the virtual masses divide Eq. 6, so they must be > 0; every
# damping, stiffness and PD gain may be 0 (that term switched off) but not negative.
_POSITIVE_GAINS = ("m_T", "m_R")


# ---------------------------------------------------------------------------------------
# Gains: TOML file and command-line overrides


def _check_gain(name: str, value: Any, n_arms: int, per_arm: bool) -> float | list[float]:
    """One gain value, validated: a finite number in range, or one per arm."""
    key = name.rsplit(".", 1)[-1]
    allowed = "a finite number > 0" if key in _POSITIVE_GAINS else "a finite number >= 0"
    if per_arm:
        allowed += f" (or a list of {n_arms}, one per arm)"
    values = value if isinstance(value, list) and per_arm else [value]
    if isinstance(value, list) and len(value) != n_arms:
        raise ScenarioError(f"{name} = {value!r} is out of range: allowed {allowed}")
    checked = []
    for v in values:
        ok = (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
              and (v > 0 if key in _POSITIVE_GAINS else v >= 0))
        if not ok:
            raise ScenarioError(f"{name} = {value!r} is out of range: allowed {allowed}")
        checked.append(float(v))
    return checked if isinstance(value, list) else checked[0]


def default_gain_tables(scenario: Scenario) -> dict[str, dict[str, Any]]:
    """The scenario's own gain set as {"impedance": {...}, "base_pd": {...}}."""
    return {"impedance": {f: float(getattr(scenario.impedance, f)) for f in IMPEDANCE_FIELDS},
            "base_pd": {f: float(getattr(scenario.base_pd, f)) for f in BASE_PD_FIELDS}}


def merge_gain_tables(tables: Mapping[str, Mapping[str, Any]], update: Mapping[str, Any],
                      scenario: Scenario, where: str) -> dict[str, dict[str, Any]]:
    """`tables` with the values of `update` ({"impedance": {...}, "base_pd": {...}})
    validated and merged in; unknown tables or keys are refused by name."""
    fields = {"impedance": IMPEDANCE_FIELDS, "base_pd": BASE_PD_FIELDS}
    unknown = sorted(set(update) - set(fields))
    if unknown:
        raise ScenarioError(f"{where}: unknown table [{unknown[0]}]: a gains file has "
                            "[impedance] and optionally [base_pd]")
    out = {k: dict(v) for k, v in tables.items()}
    n_arms = scenario.arms.n_arms
    for table, values in update.items():
        if not isinstance(values, Mapping):
            raise ScenarioError(f"{where}: [{table}] must be a table")
        bad = sorted(set(values) - set(fields[table]))
        if bad:
            raise ScenarioError(f"{where}: unknown key {table}.{bad[0]}: allowed keys are "
                                f"{', '.join(fields[table])}")
        for key, v in values.items():
            out[table][key] = _check_gain(f"{table}.{key}", v, n_arms,
                                          per_arm=(table == "impedance"))
    return out


def read_gain_tables(path: str | Path, scenario: Scenario) -> dict[str, dict[str, Any]]:
    """The gain tables of a TOML file (`[impedance]` m_T, c_T, k_T, m_R, c_R, k_R, each a
    number or one per arm; optional `[base_pd]` kp_T, kp_R, kd_T, kd_R), validated and
    completed with the scenario's values for keys the file leaves out."""
    data = read_toml_file(path)
    if "impedance" not in data:
        raise ScenarioError(f"{path}: a gains file needs an [impedance] table")
    return merge_gain_tables(default_gain_tables(scenario), data, scenario, str(path))


def load_gains(path: str | Path, scenario: Scenario) -> Gains:
    """Gains from a TOML file (see `read_gain_tables`); refuses negative, zero virtual
    masses and non-finite values with a ScenarioError naming the field."""
    tables = read_gain_tables(path, scenario)
    return make_gains(scenario, impedance=tables["impedance"], base_pd=tables["base_pd"])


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
                            f"{', '.join(IMPEDANCE_FIELDS + BASE_PD_FIELDS)}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        raise ScenarioError(f"--gain {text!r}: {raw!r} is not a number or a list of "
                            "numbers") from None
    return {table: {key: value}}


def gains_toml_text(tables: Mapping[str, Mapping[str, Any]], comment: str = "") -> str:
    """A gains file that `load_gains` (and `--gains`) reads back."""
    lines = [f"# {line}" for line in comment.splitlines()]
    for table in ("impedance", "base_pd"):
        lines += ["", f"[{table}]"] if lines else [f"[{table}]"]
        for key, v in tables[table].items():
            text = ("[" + ", ".join(repr(float(x)) for x in v) + "]"
                    if isinstance(v, list) else repr(float(v)))
            lines.append(f"{key} = {text}")
    return "\n".join(lines) + "\n"
