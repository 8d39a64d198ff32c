"""Gain grids: the paper's Table 2 (package data) and grids a user writes, as a CSV of
gain sets or a TOML Cartesian product. A grid is data; `sweep.run_grid` runs it."""

from __future__ import annotations

import csv
import hashlib
import itertools
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from diffcapture.control import BASE_PD_FIELDS, IMPEDANCE_FIELDS, Gains, make_gains
from diffcapture.errors import (EmptyRangeError, GridError, InvalidGainError,
                                UnknownColumnError)
from diffcapture.gains_io import GAIN_COLUMNS
from diffcapture.scenario import Scenario, check_gain

# Most gain sets in one grid (a file or a Cartesian product): 100 times Table 2's
# product of every axis the paper varies; a larger grid is almost surely a typo in a
# count, and its rows alone would take gigabytes.
MAX_GRID_SETS = 100_000

# Table 2's own descriptive columns, accepted in any grid CSV so that table2.csv is one.
PAPER_COLUMNS = ("set", "ratio", "paper_symbol", "paper_pass", "interpreted")


@dataclass(frozen=True)
class GainGrid:
    """N gain sets, one row each: every column of GAIN_COLUMNS as an (N,) float array.

    `paper_symbol`, `paper_pass` and `interpreted` are Table 2's Result column (None for
    a grid that carries no paper verdict); `ratio` the m:c:k label of each row; `source`
    says where the grid came from.
    """

    columns: dict[str, np.ndarray]
    ratio: tuple[str, ...]
    paper_symbol: tuple[str, ...] | None = None
    paper_pass: tuple[bool, ...] | None = None
    interpreted: tuple[bool, ...] | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.ratio)

    def row(self, i: int) -> dict[str, float]:
        return {k: float(self.columns[k][i]) for k in GAIN_COLUMNS}

    def fingerprint(self) -> str:
        h = hashlib.sha256()
        for k in GAIN_COLUMNS:
            h.update(k.encode())
            h.update(np.ascontiguousarray(self.columns[k], np.float64).tobytes())
        return h.hexdigest()


def ratio_label(m: float, c: float, k: float) -> str:
    """The m:c:k label of Table 2 (e.g. 1:50:0.05)."""
    return f"1:{c / m:.6g}:{k / m:.6g}"


def _grid_from_rows(rows: list[dict[str, float]], scenario: Scenario, source: str,
                    paper: list[tuple[str, bool, bool]] | None = None) -> GainGrid:
    if not rows:
        raise EmptyRangeError(f"{source}: the grid has no gain sets")
    defaults = {f: float(getattr(scenario.base_pd, f)) for f in BASE_PD_FIELDS}
    cols = {k: [] for k in GAIN_COLUMNS}
    for i, row in enumerate(rows):
        where = f"{source} set {i + 1}"
        for k in GAIN_COLUMNS:
            v = row.get(k, defaults.get(k))
            if v is None:
                raise GridError(f"{where}: missing column {k}")
            cols[k].append(check_gain(k, v, where))
    columns = {k: np.asarray(v, np.float64) for k, v in cols.items()}
    ratio = tuple(ratio_label(m, c, k) for m, c, k in
                  zip(columns["m_T"], columns["c_T"], columns["k_T"]))
    if paper is None:
        return GainGrid(columns=columns, ratio=ratio, source=source)
    return GainGrid(columns=columns, ratio=ratio, paper_symbol=tuple(p[0] for p in paper),
                    paper_pass=tuple(p[1] for p in paper),
                    interpreted=tuple(p[2] for p in paper), source=source)


def _parse_bool(text: str, where: str) -> bool:
    t = text.strip().lower()
    if t in ("true", "1", "yes"):
        return True
    if t in ("false", "0", "no"):
        return False
    raise GridError(f"{where}: {text!r} is not true or false")


def grid_from_csv_text(text: str, scenario: Scenario, source: str = "grid CSV") -> GainGrid:
    """A grid from CSV text: columns m_T, c_T, k_T, m_R, c_R, k_R (required), kp_T, kp_R,
    kd_T, kd_R (optional: the scenario's base PD gains where absent) and Table 2's own
    columns (optional). Lines starting with '#' are comments."""
    lines = [l for l in text.splitlines() if l.strip() and not l.lstrip().startswith("#")]
    if not lines:
        raise EmptyRangeError(f"{source}: no header and no gain sets")
    try:
        table = list(csv.reader(lines))
    except csv.Error as err:
        raise GridError(f"{source}: not a valid CSV file: {err}") from None
    header = [h.strip() for h in table[0]]
    seen = set()
    for h in header:
        if h in seen:
            raise GridError(f"{source}: column {h!r} appears twice in the header")
        seen.add(h)
    unknown = [h for h in header if h not in GAIN_COLUMNS and h not in PAPER_COLUMNS]
    if unknown:
        raise UnknownColumnError(
            f"{source}: unknown column {unknown[0]!r}: allowed columns are "
            f"{', '.join(GAIN_COLUMNS + PAPER_COLUMNS)}")
    missing = [k for k in IMPEDANCE_FIELDS if k not in header]
    if missing:
        raise GridError(f"{source}: missing column {missing[0]!r} (the impedance gains "
                        f"{', '.join(IMPEDANCE_FIELDS)} are required)")
    has_paper = "paper_pass" in header
    rows, paper = [], []
    if len(table) - 1 > MAX_GRID_SETS:
        raise GridError(f"{source}: {len(table) - 1} gain sets: allowed at most "
                        f"{MAX_GRID_SETS} in one grid")
    for n, cells in enumerate(table[1:], start=1):
        if len(cells) != len(header):
            raise GridError(f"{source} set {n}: {len(cells)} cells: allowed exactly "
                            f"{len(header)}, one per header column")
        raw = {k: v.strip() for k, v in zip(header, cells)}
        rows.append({k: _number(raw[k], k, f"{source} set {n}") for k in GAIN_COLUMNS
                     if k in raw and raw[k] != ""})
        if has_paper:
            where = f"{source} set {n}"
            paper.append((raw.get("paper_symbol", ""), _parse_bool(raw["paper_pass"], where),
                          _parse_bool(raw.get("interpreted", "false"), where)))
    return _grid_from_rows(rows, scenario, source, paper if has_paper else None)


def grid_csv_text(grid: GainGrid) -> str:
    """The grid as CSV that `grid_from_csv_text` reads back (Table 2's columns kept)."""
    header = ["set", *GAIN_COLUMNS, "ratio"]
    if grid.paper_pass is not None:
        header += ["paper_symbol", "paper_pass", "interpreted"]
    lines = [",".join(header)]
    for i in range(len(grid)):
        cells = [str(i + 1)] + [repr(float(grid.columns[k][i])) for k in GAIN_COLUMNS]
        cells.append(grid.ratio[i])
        if grid.paper_pass is not None:
            cells += [grid.paper_symbol[i], _bool_text(grid.paper_pass[i]),
                      _bool_text(grid.interpreted[i])]
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def table2_text() -> str:
    """The shipped Table 2 CSV (package data)."""
    return resources.files("diffcapture").joinpath("data", "table2.csv").read_text("utf-8")


def table2_grid(scenario: Scenario | None = None) -> GainGrid:
    """The paper's Table 2: 35 gain sets with the paper's Result (Section 4.2.1)."""
    return grid_from_csv_text(table2_text(), scenario or Scenario(), source="Table 2")


def _axis_values(spec: Any, where: str) -> list[float]:
    """A list, a scalar, or {values = [...]}, {linspace = [lo, hi, n]},
    {logspace = [lo, hi, n]} (lo and hi are the end values, not their logarithms)."""
    if isinstance(spec, Mapping):
        if len(spec) != 1:
            raise UnknownColumnError(f"{where}: give exactly one of values, linspace, "
                                     f"logspace, got {', '.join(spec) or 'nothing'}")
        (kind, args), = spec.items()
        if kind == "values":
            return _axis_values(args, where)
        if kind not in ("linspace", "logspace"):
            raise UnknownColumnError(f"{where}: unknown range kind {kind!r}: allowed "
                                     "values, linspace, logspace")
        if not (isinstance(args, list) and len(args) == 3):
            raise GridError(f"{where}.{kind} = {args!r}: expected [first, last, count]")
        lo, hi = (check_gain(f"{kind} end", v, where) for v in args[:2])
        count = args[2]
        if isinstance(count, bool) or not isinstance(count, int):
            raise GridError(f"{where}.{kind}: count {count!r} is not an integer")
        if count < 1:
            raise EmptyRangeError(f"{where}.{kind}: count {count} gives no values")
        if count > MAX_GRID_SETS:
            raise GridError(f"{where}.{kind}: count {count} is out of range: allowed at "
                            f"most {MAX_GRID_SETS}")
        if kind == "logspace":
            if lo <= 0 or hi <= 0:
                raise InvalidGainError(f"{where}.logspace: ends must be > 0, got {lo}, {hi}")
            return [float(v) for v in np.geomspace(lo, hi, count)]
        return [float(v) for v in np.linspace(lo, hi, count)]
    values = spec if isinstance(spec, list) else [spec]
    if not values:
        raise EmptyRangeError(f"{where}: empty list of values")
    return [check_gain("value", v, where) for v in values]


# Axes of a TOML grid in product order (the last varies fastest), as in Table 2.
_TOML_GRID_KEYS = ("m_T", "c_T", "c_ratio", "k_T", "k_ratio", "m_R", "c_R", "k_R",
                   "rotational_factor")


def grid_from_toml_data(data: Mapping[str, Any], scenario: Scenario,
                        source: str = "grid TOML") -> GainGrid:
    """A Cartesian-product grid.

    [grid]: m_T; c_T or c_ratio (c_T = c_ratio m_T); k_T or k_ratio (k_T = k_ratio m_T);
    m_R, c_R, k_R each given or derived as rotational_factor times m_T, c_T, k_T
    (rotational_factor defaults to 10, Table 2's choice). [base_pd]: kp_T, kp_R, kd_T,
    kd_R (the scenario's values where absent). Each is a value, a list, or a range table.
    """
    unknown = sorted(set(data) - {"grid", "base_pd"})
    if unknown:
        raise UnknownColumnError(f"{source}: unknown table [{unknown[0]}]: allowed [grid], "
                                 "[base_pd]")
    g = data.get("grid")
    if not isinstance(g, Mapping):
        raise GridError(f"{source}: missing table [grid]")
    pd = data.get("base_pd", {})
    if not isinstance(pd, Mapping):
        raise GridError(f"{source}: [base_pd] must be a table")
    for table, allowed, name in ((g, _TOML_GRID_KEYS, "grid"), (pd, BASE_PD_FIELDS, "base_pd")):
        bad = sorted(set(table) - set(allowed))
        if bad:
            raise UnknownColumnError(f"{source}: unknown key {name}.{bad[0]}: allowed keys "
                                     f"are {', '.join(allowed)}")
    for a, b in (("c_T", "c_ratio"), ("k_T", "k_ratio")):
        if a in g and b in g:
            raise GridError(f"{source}: give grid.{a} or grid.{b}, not both")
    if "m_T" not in g:
        raise GridError(f"{source}: missing key grid.m_T")
    for a, b in (("c_T", "c_ratio"), ("k_T", "k_ratio")):
        if a not in g and b not in g:
            raise GridError(f"{source}: missing key grid.{a} or grid.{b}")
    axes = {k: _axis_values(g[k], f"{source}: grid.{k}") for k in _TOML_GRID_KEYS if k in g}
    axes.setdefault("rotational_factor", [10.0])
    axes.update({k: _axis_values(pd[k], f"{source}: base_pd.{k}")
                 for k in BASE_PD_FIELDS if k in pd})
    names = list(axes)
    size = math.prod(len(axes[n]) for n in names)
    if size > MAX_GRID_SETS:
        raise GridError(f"{source}: the product of the axes has {size} gain sets: allowed "
                        f"at most {MAX_GRID_SETS}")
    rows = []
    for combo in itertools.product(*(axes[n] for n in names)):
        v = dict(zip(names, combo))
        row = {"m_T": v["m_T"]}
        row["c_T"] = v["c_T"] if "c_T" in v else v["c_ratio"] * v["m_T"]
        row["k_T"] = v["k_T"] if "k_T" in v else v["k_ratio"] * v["m_T"]
        f = v["rotational_factor"]
        for t, r in (("m_T", "m_R"), ("c_T", "c_R"), ("k_T", "k_R")):
            row[r] = v[r] if r in v else f * row[t]
        row.update({k: v[k] for k in BASE_PD_FIELDS if k in v})
        rows.append(row)
    return _grid_from_rows(rows, scenario, source)


def load_grid(path: str | Path, scenario: Scenario) -> GainGrid:
    """A grid from a .csv (one gain set a row) or .toml (Cartesian product) file."""
    path = Path(path)
    try:
        text = path.read_text("utf-8")
    except UnicodeDecodeError as err:
        raise GridError(f"{path}: not a UTF-8 text file (byte {err.start}): a grid is a "
                        ".csv or .toml text file") from None
    except OSError as err:
        raise GridError(f"{path}: cannot read: {err.strerror or err}") from None
    if "\x00" in text:
        raise GridError(f"{path}: holds NUL bytes: a grid is a .csv or .toml text file")
    if path.suffix.lower() == ".csv":
        return grid_from_csv_text(text, scenario, source=str(path))
    if path.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(text)
        except ValueError as err:  # TOMLDecodeError, or a number Python cannot hold
            raise GridError(f"{path}: not valid TOML: {err}") from None
        return grid_from_toml_data(data, scenario, source=str(path))
    raise GridError(f"{path}: a grid is a .csv or .toml file")


def _number(text: str, column: str, where: str) -> float:
    """A CSV cell as a number, refused by name when it is not one."""
    try:
        return float(text)
    except ValueError:
        raise InvalidGainError(f"{where}: {column} = {text!r} is out of range: allowed a "
                               "number") from None


def _bool_text(v: bool) -> str:
    return "true" if v else "false"


def table2_gains(row: int, scenario: Scenario) -> Gains:
    """The impedance gains of Table 2's set number `row` (1-35), base PD from the
    scenario."""
    grid = table2_grid(scenario)
    if isinstance(row, bool) or not isinstance(row, int) or not 1 <= row <= len(grid):
        raise GridError(f"table2 row = {row!r} is out of range: allowed a set number in "
                        f"1..{len(grid)}")
    values = grid.row(row - 1)
    return make_gains(scenario, impedance={f: values[f] for f in IMPEDANCE_FIELDS})
