"""Grid searches over gain sets (Table 2, user grids) and applicability maps over the
target's initial state (Table 3's layout and finer maps), run as batched rollouts.

A sweep is one flat batch of (gain set, target initial state) pairs. The batch is cut
into equal chunks of at most `max_batch` elements (the last one padded), each chunk is
sharded over every local device along its batch axis (`jax.make_mesh`, `NamedSharding`)
and its results are written atomically to `DIR/chunks/<key>/` as soon as it finishes.
The key hashes everything the numbers depend on (scenario, duration, dtype, the batch's
inputs, the chunk layout), so a sweep started again with the same arguments loads the
finished chunks and computes only the rest, and gives the same results as an
uninterrupted run. Each element is independent (the rollout freezes and flags an element
that diverges), so one bad gain set changes nothing else in its chunk.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import itertools
import json
import math
import os
import sys
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.control import (BASE_PD_FIELDS, IMPEDANCE_FIELDS, BasePDGains, Gains,
                                 ImpedanceGains)
from diffcapture.evaluation import Evaluation, evaluate
from diffcapture.gains_file import read_gain_tables
from diffcapture.mjcf import build_model
from diffcapture.requirements import REQUIREMENTS
from diffcapture.rollout import Rollout, RolloutResult, TargetInitialState
from diffcapture.scenario import Scenario, ScenarioError, scenario_from_dict, scenario_to_dict

GAIN_COLUMNS = IMPEDANCE_FIELDS + BASE_PD_FIELDS
# Table 2's own descriptive columns, accepted in any grid CSV so that table2.csv is one.
PAPER_COLUMNS = ("set", "ratio", "paper_symbol", "paper_pass", "interpreted")

# Table 3's layout: target centre-of-mass initial speed (rows) and initial rate (columns).
TABLE3_SPEEDS_CM_S = (2.5, 5.0, 7.5, 10.0, 12.5)
TABLE3_RATES_DEG_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
HEAD_ON_DEG = 180.0  # velocity direction straight at the SMS (the nominal case's -x)

# Where `grid` writes by default and where `range` and `nominal` look for its best set.
DEFAULT_GRID_DIR = Path("runs") / "grid"
DEFAULT_RANGE_DIR = Path("runs") / "range"

# Elements per chunk when the user gives no --max-batch: a CPU gains nothing from wide
# batches beyond its cores' vector units, a GPU needs thousands to fill (mjx-facts.md).
DEFAULT_MAX_BATCH = {"cpu": 64, "gpu": 8192}

_CHUNK_FORMAT = 1  # bump when the chunk file contents change


# ---------------------------------------------------------------------------------------
# Errors


class GridError(ScenarioError):
    """A gain grid that cannot be run; the message names the column or key."""


class UnknownColumnError(GridError):
    """A grid column or TOML key that is not a gain, ratio or Table 2 column."""


class NegativeGainError(GridError):
    """A gain below zero (Eq. 4 and Eq. 8 gains are non-negative; masses positive)."""


class InvalidGainError(GridError):
    """A gain that is not a finite number, or a virtual mass of zero."""


class EmptyRangeError(GridError):
    """A range or value list in a grid TOML that gives no value, or a grid of no rows."""


# ---------------------------------------------------------------------------------------
# Gain grids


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


def _check_gain(name: str, value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise InvalidGainError(f"{where}: {name} = {value!r} is not a number") from None
    value = float(value)
    if not math.isfinite(value):
        raise InvalidGainError(f"{where}: {name} = {value!r} is not finite")
    if value < 0:
        raise NegativeGainError(f"{where}: {name} = {value!r} is negative: allowed >= 0"
                                + (" (> 0 for a virtual mass)" if name.startswith("m_") else ""))
    if name in ("m_T", "m_R") and value == 0:
        raise InvalidGainError(f"{where}: {name} = 0: a virtual mass must be > 0 (Eq. 6 "
                               "divides by it)")
    return value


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
            cols[k].append(_check_gain(k, v, where))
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
    reader = csv.DictReader(lines)
    header = [h.strip() for h in reader.fieldnames or []]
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
    for n, raw in enumerate(reader, start=1):
        raw = {(k or "").strip(): (v or "").strip() for k, v in raw.items()}
        rows.append({k: raw[k] for k in GAIN_COLUMNS if k in raw and raw[k] != ""})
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
            cells += [grid.paper_symbol[i], _fmt(grid.paper_pass[i]),
                      _fmt(grid.interpreted[i])]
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
        lo, hi = (_check_gain(f"{kind} end", v, where) for v in args[:2])
        count = args[2]
        if isinstance(count, bool) or not isinstance(count, int):
            raise GridError(f"{where}.{kind}: count {count!r} is not an integer")
        if count < 1:
            raise EmptyRangeError(f"{where}.{kind}: count {count} gives no values")
        if kind == "logspace":
            if lo <= 0 or hi <= 0:
                raise InvalidGainError(f"{where}.logspace: ends must be > 0, got {lo}, {hi}")
            return [float(v) for v in np.geomspace(lo, hi, count)]
        return [float(v) for v in np.linspace(lo, hi, count)]
    values = spec if isinstance(spec, list) else [spec]
    if not values:
        raise EmptyRangeError(f"{where}: empty list of values")
    return [_check_gain("value", v, where) for v in values]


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
    except OSError as err:
        raise GridError(f"{path}: cannot read: {err.strerror}") from None
    if path.suffix.lower() == ".csv":
        return grid_from_csv_text(text, scenario, source=str(path))
    if path.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise GridError(f"{path}: not valid TOML: {err}") from None
        return grid_from_toml_data(data, scenario, source=str(path))
    raise GridError(f"{path}: a grid is a .csv or .toml file")


# ---------------------------------------------------------------------------------------
# Gains files ([impedance] and [base_pd] tables, the same sections as a scenario TOML)


def gains_toml_text(gains: Mapping[str, float], comment: str = "") -> str:
    """A gains file: `[impedance]` m_T..k_R and `[base_pd]` kp_T..kd_R."""
    lines = [f"# {l}" for l in comment.splitlines()] if comment else []
    lines.append("[impedance]")
    lines += [f"{k} = {float(gains[k])!r}" for k in IMPEDANCE_FIELDS]
    lines += ["", "[base_pd]"]
    lines += [f"{k} = {float(gains[k])!r}" for k in BASE_PD_FIELDS]
    return "\n".join(lines) + "\n"


def load_gains_file(path: str | Path, scenario: Scenario) -> Scenario:
    """The scenario with its [impedance] and [base_pd] values replaced by a gains file's
    (read by gains_file.read_gain_tables). A grid row holds one set for both arms, so
    per-arm values are refused here."""
    tables = read_gain_tables(path, scenario)
    for key, v in tables["impedance"].items():
        if isinstance(v, list):
            raise InvalidGainError(f"{path}: impedance.{key} = {v!r} is out of range: "
                                   "allowed one number for both arms in a grid or map")
    return scenario_from_dict(tables, scenario)


def scenario_gains(scenario: Scenario) -> dict[str, float]:
    """The scenario's own gain set as one flat row."""
    row = {k: float(getattr(scenario.impedance, k)) for k in IMPEDANCE_FIELDS}
    row.update({k: float(getattr(scenario.base_pd, k)) for k in BASE_PD_FIELDS})
    return row


def gains_batch(rows: Sequence[Mapping[str, float]], n_arms: int) -> Gains:
    """A numpy-valued batch of Gains from flat rows (one value for both arms)."""
    col = {k: np.asarray([r[k] for r in rows], np.float64) for k in GAIN_COLUMNS}
    return Gains(
        impedance=ImpedanceGains(**{k: np.repeat(col[k][:, None], n_arms, axis=1)
                                    for k in IMPEDANCE_FIELDS}),
        base_pd=BasePDGains(**{k: col[k] for k in BASE_PD_FIELDS}))


# ---------------------------------------------------------------------------------------
# Applicability layouts (the target's initial state)


@dataclass(frozen=True)
class ApplicabilityLayout:
    """Target initial states on a speed x rate (x direction) lattice.

    Elements are ordered direction, then speed, then rate (rate fastest), so a
    (n_directions, n_speeds, n_rates) reshape gives the map.
    """

    speeds_cm_s: tuple[float, ...] = TABLE3_SPEEDS_CM_S
    rates_deg_s: tuple[float, ...] = TABLE3_RATES_DEG_S
    directions_deg: tuple[float, ...] = (HEAD_ON_DEG,)

    @property
    def shape(self) -> tuple[int, int, int]:
        return len(self.directions_deg), len(self.speeds_cm_s), len(self.rates_deg_s)

    def __len__(self) -> int:
        return math.prod(self.shape)

    def states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(direction_deg, speed_cm_s, rate_deg_s), each flat (len(self),)."""
        d, s, r = np.meshgrid(self.directions_deg, self.speeds_cm_s, self.rates_deg_s,
                              indexing="ij")
        return d.ravel(), s.ravel(), r.ravel()


def table3_layout() -> ApplicabilityLayout:
    """Table 3: 5 speeds x 6 rates, head-on."""
    return ApplicabilityLayout()


def fine_layout(n_speeds: int, n_rates: int, n_directions: int = 1,
                direction_span_deg: float = 45.0) -> ApplicabilityLayout:
    """A finer map over Table 3's ranges; directions spread evenly over head-on +- span."""
    for name, n in (("speeds", n_speeds), ("rates", n_rates), ("directions", n_directions)):
        if n < 1:
            raise EmptyRangeError(f"a map needs at least one of each axis: {name} = {n}")
    speeds = np.linspace(TABLE3_SPEEDS_CM_S[0], TABLE3_SPEEDS_CM_S[-1], n_speeds)
    rates = np.linspace(TABLE3_RATES_DEG_S[0], TABLE3_RATES_DEG_S[-1], n_rates)
    if n_directions == 1:
        dirs = np.array([HEAD_ON_DEG])
    else:
        dirs = np.linspace(HEAD_ON_DEG - direction_span_deg, HEAD_ON_DEG + direction_span_deg,
                           n_directions)
    as_t = lambda a: tuple(float(v) for v in a)  # noqa: E731
    return ApplicabilityLayout(as_t(speeds), as_t(rates), as_t(dirs))


def initial_states(direction_deg, speed_cm_s, rate_deg_s) -> TargetInitialState:
    """Numpy-valued TargetInitialState (SI) from the layout's units."""
    ang = np.deg2rad(np.asarray(direction_deg, np.float64))
    speed = np.asarray(speed_cm_s, np.float64) / 100.0
    return TargetInitialState(vx=speed * np.cos(ang), vy=speed * np.sin(ang),
                              rate=np.deg2rad(np.asarray(rate_deg_s, np.float64)))


# ---------------------------------------------------------------------------------------
# Batched, chunked, resumable, sharded execution


@dataclass(frozen=True)
class ChunkLayout:
    """How a batch of `n` elements is cut: `n_chunks` chunks of `size` (last padded)."""

    n: int
    size: int
    n_chunks: int

    @staticmethod
    def plan(n: int, max_batch: int, n_devices: int = 1) -> "ChunkLayout":
        """As few chunks as `max_batch` allows, balanced, each a multiple of n_devices."""
        if n < 1:
            raise EmptyRangeError("a sweep needs at least one element")
        if max_batch < 1:
            raise GridError(f"max_batch = {max_batch}: allowed >= 1")
        n_chunks = -(-n // max_batch)
        size = -(-n // n_chunks)
        size = -(-size // n_devices) * n_devices
        return ChunkLayout(n=n, size=size, n_chunks=-(-n // size))

    def bounds(self, c: int) -> tuple[int, int]:
        return c * self.size, min((c + 1) * self.size, self.n)


def default_max_batch() -> int:
    return DEFAULT_MAX_BATCH.get(jax.default_backend(), DEFAULT_MAX_BATCH["gpu"])


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A one-axis mesh ("batch") over the given or every local device."""
    devices = list(devices) if devices is not None else jax.local_devices()
    return jax.make_mesh((len(devices),), ("batch",), devices=devices,
                         axis_types=(jax.sharding.AxisType.Auto,))


@functools.lru_cache(maxsize=4)
def _rollout(scenario: Scenario, duration: float, dtype_name: str,
             devices: tuple) -> Rollout:
    """One compiled rollout per (scenario, duration, dtype, devices), shared by sweeps,
    its batch sharded over the devices."""
    return Rollout(build_model(scenario), duration=duration, dtype=jnp.dtype(dtype_name),
                   mesh=batch_mesh(devices))


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.ascontiguousarray(np.asarray(leaf, np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def sweep_key(scenario: Scenario, duration: float, dtype_name: str, gains: Gains,
              ics: TargetInitialState, layout: ChunkLayout) -> str:
    """Hash of everything a sweep's numbers depend on (not of the devices it runs on)."""
    payload = json.dumps({
        "format": _CHUNK_FORMAT,
        "scenario": scenario_to_dict(scenario),
        "duration": duration,
        "dtype": dtype_name,
        "gains": _digest(gains),
        "ics": _digest(ics),
        "layout": [layout.n, layout.size, layout.n_chunks],
    }, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


_RESULT_ARRAYS = ("diverged", "diverged_at", "final_qpos", "final_qvel")


def _save_chunk(path: Path, result: RolloutResult, keep: int) -> None:
    """Atomic: written beside its final name, then renamed over it."""
    arrays = {f"acc_{k}": v[:keep] for k, v in result.accumulators.items()}
    arrays.update({k: getattr(result, k)[:keep] for k in _RESULT_ARRAYS})
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _load_chunk(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _slice_pad(tree, lo: int, hi: int, size: int):
    """Elements lo:hi, padded to `size` by repeating the last one (pads are dropped)."""
    def f(a):
        a = np.asarray(a)[lo:hi]
        if hi - lo < size:
            a = np.concatenate([a, np.repeat(a[-1:], size - (hi - lo), axis=0)])
        return a
    return jax.tree_util.tree_map(f, tree)


@dataclass
class BatchRun:
    """What `run_batch` returns: the merged RolloutResult and how it was obtained."""

    result: RolloutResult
    key: str
    layout: ChunkLayout
    n_devices: int
    computed_chunks: list[int] = field(default_factory=list)
    chunk_wall_s: list[float] = field(default_factory=list)


Progress = Callable[[float, int], None]


class IncompleteSweep(RuntimeError):
    """Raised by a `part` of a sweep once its own chunks are saved but others are not."""

    def __init__(self, missing: list[int], n_chunks: int):
        self.missing = missing
        super().__init__(f"{len(missing)} of {n_chunks} chunks are not finished yet (other "
                         "parts); run again once every part is done to merge")


def run_batch(scenario: Scenario, gains: Gains, ics: TargetInitialState, *,
              duration: float | None = None, max_batch: int | None = None,
              cache_dir: str | Path | None = None, progress: Progress | None = None,
              devices: Sequence[jax.Device] | None = None, dtype=None,
              part: tuple[int, int] | None = None) -> BatchRun:
    """Rolls out every (gains[i], ics[i]) pair (numpy-valued, leading batch axis).

    The batch runs in `ChunkLayout.plan(n, max_batch, n_devices)` chunks, each sharded
    over `devices` (default: every local device). With `cache_dir`, each finished chunk is
    saved atomically under cache_dir/<key>/ and reused by a later call with the same
    arguments. `progress(chunks_done, n_chunks)` is called on the host with fractional
    values while a chunk runs and with the whole number once it is saved.

    `part = (i, n)` computes only the chunks c with c % n == i (one of n hosts or jobs
    sharing `cache_dir`), and raises IncompleteSweep if, after that, chunks of other
    parts are still missing.
    """
    duration = float(scenario.simulation.duration if duration is None else duration)
    dtype_name = jnp.dtype(dtype or jnp.result_type(float)).name
    devices = tuple(devices) if devices is not None else tuple(jax.local_devices())
    n_dev = len(devices)
    n = int(np.asarray(ics.vx).shape[0])
    layout = ChunkLayout.plan(n, max_batch or default_max_batch(), n_dev)
    key = sweep_key(scenario, duration, dtype_name, gains, ics, layout)
    chunk_dir = None
    if cache_dir is not None:
        chunk_dir = Path(cache_dir) / key
        chunk_dir.mkdir(parents=True, exist_ok=True)
        manifest = chunk_dir / "manifest.json"
        if not manifest.exists():
            tmp = manifest.with_suffix(".tmp")
            tmp.write_text(json.dumps({"key": key, "n": n, "chunk_size": layout.size,
                                       "n_chunks": layout.n_chunks, "duration": duration,
                                       "dtype": dtype_name}, indent=1))
            os.replace(tmp, manifest)
    if part is not None:
        i, m = part
        if cache_dir is None or not (m >= 1 and 0 <= i < m):
            raise GridError(f"part {i}/{m}: needs a cache folder and 0 <= i < n")
    rollout = None
    missing: list[int] = []
    pieces: list[dict[str, np.ndarray]] = []
    run = BatchRun(result=None, key=key, layout=layout, n_devices=n_dev)  # type: ignore
    for c in range(layout.n_chunks):
        lo, hi = layout.bounds(c)
        path = chunk_dir / f"chunk_{c:05d}.npz" if chunk_dir is not None else None
        if path is not None and path.exists():
            pieces.append(_load_chunk(path))
        elif part is not None and c % part[1] != part[0]:
            missing.append(c)
            continue
        else:
            if rollout is None:
                rollout = _rollout(scenario, duration, dtype_name, devices)
            t0 = time.perf_counter()
            g = _slice_pad(gains, lo, hi, layout.size)
            x = _slice_pad(ics, lo, hi, layout.size)
            inner = None
            if progress is not None:
                inner = lambda done, total, c=c: progress(c + 0.999 * done / total,  # noqa
                                                          layout.n_chunks)
            res = rollout(g, x, progress=inner)
            keep = hi - lo
            piece = {f"acc_{k}": v[:keep] for k, v in res.accumulators.items()}
            piece.update({k: getattr(res, k)[:keep] for k in _RESULT_ARRAYS})
            if path is not None:
                _save_chunk(path, res, keep)
            pieces.append(piece)
            run.computed_chunks.append(c)
            run.chunk_wall_s.append(time.perf_counter() - t0)
        if progress is not None:
            progress(float(c + 1), layout.n_chunks)
    if part is not None:
        missing = [c for c in missing
                   if not (chunk_dir / f"chunk_{c:05d}.npz").exists()]  # done meanwhile
        if missing:
            raise IncompleteSweep(missing, layout.n_chunks)
        full = run_batch(scenario, gains, ics, duration=duration, max_batch=max_batch,
                         cache_dir=cache_dir, devices=devices, dtype=dtype)
        full.computed_chunks, full.chunk_wall_s = run.computed_chunks, run.chunk_wall_s
        return full
    merged = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
    run.result = RolloutResult(
        accumulators={k[4:]: v for k, v in merged.items() if k.startswith("acc_")},
        **{k: merged[k] for k in _RESULT_ARRAYS}, duration=duration)
    return run


class ProgressBar:
    """A one-line progress bar with ETA over chunks, on stderr.

    The ETA is extrapolated from the chunks computed in this run only: a chunk loaded
    from an earlier run arrives as a whole number with no fractional update before it.
    """

    def __init__(self, label: str, stream=None, width: int = 30):
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self._t0 = time.perf_counter()
        self._loaded = 0.0
        self._prev_whole = 0.0
        self._saw_fraction = False
        self._tty = getattr(self.stream, "isatty", lambda: False)()

    def __call__(self, done: float, total: int) -> None:
        whole = float(done).is_integer()
        if whole:
            if not self._saw_fraction:
                self._loaded += done - self._prev_whole
            self._prev_whole, self._saw_fraction = done, False
        else:
            self._saw_fraction = True
            if not self._tty:
                return
        elapsed = time.perf_counter() - self._t0
        computed = done - self._loaded
        remaining = total - done
        eta = "0:00:00" if remaining <= 0 else (
            "?" if computed <= 0 else _hms(elapsed / computed * remaining))
        fill = int(round(done / total * self.width)) if total else self.width
        line = (f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] "
                f"{done:.1f}/{total} chunks  elapsed {_hms(elapsed)}  ETA {eta}")
        end = "\n" if remaining <= 0 or not self._tty else ""
        self.stream.write(("\r" if self._tty else "") + line + end)
        self.stream.flush()


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def estimate_seconds(scenario: Scenario, n_elements: int, duration: float | None = None,
                     max_batch: int | None = None, devices=None, dtype=None) -> float:
    """Wall time that `run_batch` of `n_elements` rollouts will take here (compilation
    not counted), from one timed time-chunk of the very function the sweep will run, so
    the probe's compilation is not wasted."""
    duration = float(scenario.simulation.duration if duration is None else duration)
    dtype_name = jnp.dtype(dtype or jnp.result_type(float)).name
    devices = tuple(devices) if devices is not None else tuple(jax.local_devices())
    layout = ChunkLayout.plan(n_elements, max_batch or default_max_batch(), len(devices))
    rollout = _rollout(scenario, duration, dtype_name, devices)
    g = gains_batch([scenario_gains(scenario)] * layout.size, scenario.arms.n_arms)
    x = initial_states(np.full(layout.size, HEAD_ON_DEG), np.full(layout.size, 5.0),
                       np.full(layout.size, 1.0))
    per_step = rollout.seconds_per_step(g, x)
    return per_step * rollout.total_steps * layout.n_chunks


# ---------------------------------------------------------------------------------------
# The grid search


@dataclass
class GridResult:
    grid: GainGrid
    evaluation: Evaluation
    run: BatchRun
    wall_s: float

    @property
    def best(self) -> int | None:
        """Index of the passing set with the smallest J (None if none passes)."""
        ok = np.flatnonzero(self.evaluation.passed & ~self.evaluation.diverged)
        if ok.size == 0:
            return None
        return int(ok[np.argmin(self.evaluation.J[ok])])

    def agreement(self) -> dict[str, int] | None:
        """Count of sets whose verdict matches the paper's (all / printed symbols only)."""
        if self.grid.paper_pass is None:
            return None
        paper = np.asarray(self.grid.paper_pass)
        interp = np.asarray(self.grid.interpreted)
        same = paper == self.evaluation.passed
        return {"agree": int(same.sum()), "of": len(same),
                "agree_printed": int(same[~interp].sum()), "of_printed": int((~interp).sum())}


def min_margin(evaluation: Evaluation) -> np.ndarray:
    """The smallest requirement margin per element (-inf where diverged)."""
    m = np.min(np.stack([evaluation.margins[k] for k in REQUIREMENTS]), axis=0)
    return np.where(evaluation.diverged, -np.inf, m)


def run_grid(grid: GainGrid, scenario: Scenario, *, duration: float | None = None,
             max_batch: int | None = None, cache_dir: str | Path | None = None,
             progress: Progress | None = None, devices=None,
             part: tuple[int, int] | None = None) -> GridResult:
    """Every gain set of the grid on the scenario's nominal target motion, one batch."""
    t0 = time.perf_counter()
    rows = [grid.row(i) for i in range(len(grid))]
    gains = gains_batch(rows, scenario.arms.n_arms)
    tm = scenario.target_motion
    speed = math.hypot(tm.vx_cm_s, tm.vy_cm_s)
    direction = math.degrees(math.atan2(tm.vy_cm_s, tm.vx_cm_s))
    n = len(grid)
    ics = initial_states(np.full(n, direction), np.full(n, speed), np.full(n, tm.rate_deg_s))
    run = run_batch(scenario, gains, ics, duration=duration, max_batch=max_batch,
                    cache_dir=cache_dir, progress=progress, devices=devices,
                    part=part)
    ev = evaluate(run.result, scenario)
    return GridResult(grid=grid, evaluation=ev, run=run, wall_s=time.perf_counter() - t0)


def _fmt(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.10g}"
    return str(v)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, "utf-8")
    os.replace(tmp, path)


def _csv_text(rows: list[dict[str, Any]]) -> str:
    header = list(rows[0])
    lines = [",".join(header)]
    for r in rows:
        lines.append(",".join(_csv_cell(_fmt(r[h])) for h in header))
    return "\n".join(lines) + "\n"


def _csv_cell(s: str) -> str:
    return f'"{s}"' if ("," in s or '"' in s) else s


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


def _failed(ev: Evaluation, i: int) -> str:
    if ev.diverged[i]:
        return "diverged"
    return ",".join(str(_REQ_NUMBER[k]) for k in REQUIREMENTS if not ev.met[k][i])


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
                  "inf" if not np.isfinite(ev.J[i]) else f"{ev.J[i]:.4g}"]
        lines.append("| " + " | ".join(cells) + " |")
    out = [f"# Gain grid ({g.source}, {len(g)} sets)", ""]
    if scenario_note:
        out += [scenario_note, ""]
    out += lines + [""]
    out.append("failed: numbers of the Section 4.1 requirements not met (1 contact force, "
               "2 distance, 3 base motion, 4 target motion, 5 hold). Bold: the best set "
               "(smallest Eq. 15 J among those that pass).")
    agree = res.agreement()
    if agree is not None:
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


def _device_info(n_devices: int) -> dict[str, Any]:
    devs = jax.local_devices()
    return {"backend": jax.default_backend(), "device_kind": devs[0].device_kind,
            "local_devices": len(devs), "devices_used": n_devices}


def write_grid_outputs(res: GridResult, scenario: Scenario, out_dir: str | Path) -> dict:
    """grid.csv, grid.md, best.toml (if any set passes) and summary.json in out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_text(out / "grid.csv", _csv_text(grid_rows(res)))
    _write_text(out / "grid.md", grid_markdown(res))
    best = res.best
    best_path = out / "best.toml"
    if best is not None:
        row = res.grid.row(best)
        _write_text(best_path, gains_toml_text(
            row, f"Best gain set of `diffcapture grid` ({res.grid.source}, set {best + 1}): "
                 f"smallest Eq. 15 J = {res.evaluation.J[best]:.6g} among the "
                 f"{int(res.evaluation.passed.sum())} sets that met every requirement."))
    elif best_path.exists():
        best_path.unlink()  # a stale best from another grid would mislead `range`
    ev = res.evaluation
    steps = int(round(res.run.result.duration / scenario.simulation.dt))
    computed = len(res.run.computed_chunks)
    summary = {
        "source": res.grid.source,
        "n_sets": len(res.grid),
        "duration_s": res.run.result.duration,
        "n_passed": int(ev.passed.sum()),
        "n_diverged": int(ev.diverged.sum()),
        "best": None if best is None else {"set": best + 1, "J": float(ev.J[best]),
                                           "gains": res.grid.row(best)},
        "agreement": res.agreement(),
        "key": res.run.key,
        "chunks": {"n": res.run.layout.n_chunks, "size": res.run.layout.size,
                   "computed": computed, "wall_s": res.run.chunk_wall_s},
        "wall_s": res.wall_s,
        "env_steps": len(res.grid) * steps,
        "device": _device_info(res.run.n_devices),
        "scenario": scenario_to_dict(scenario),
    }
    _write_text(out / "summary.json", json.dumps(summary, indent=1, default=_json_default))
    return summary


def _json_default(v):
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return str(v)


# ---------------------------------------------------------------------------------------
# Applicability maps


@dataclass
class ApplicabilityResult:
    """Verdicts of `gain_sets` x `layout` (element index = gain set, then layout order)."""

    labels: tuple[str, ...]
    gain_sets: tuple[dict[str, float], ...]
    layout: ApplicabilityLayout
    evaluation: Evaluation
    run: BatchRun
    wall_s: float

    def cube(self, values: np.ndarray) -> np.ndarray:
        """Per-element values as (n_gain_sets, n_directions, n_speeds, n_rates)."""
        return np.asarray(values).reshape((len(self.labels),) + self.layout.shape)


def run_applicability(gain_sets: Sequence[tuple[str, Mapping[str, float]]],
                      scenario: Scenario, layout: ApplicabilityLayout, *,
                      duration: float | None = None, max_batch: int | None = None,
                      cache_dir: str | Path | None = None, progress: Progress | None = None,
                      devices=None, part: tuple[int, int] | None = None
                      ) -> ApplicabilityResult:
    """Every (gain set, target initial state) of the layout, one batch (Section 4.3.2)."""
    if not gain_sets:
        raise EmptyRangeError("no gain set to map")
    t0 = time.perf_counter()
    d, s, r = layout.states()
    m = len(d)
    rows = [dict(g) for _, g in gain_sets for _ in range(m)]
    gains = gains_batch(rows, scenario.arms.n_arms)
    k = len(gain_sets)
    ics = initial_states(np.tile(d, k), np.tile(s, k), np.tile(r, k))
    run = run_batch(scenario, gains, ics, duration=duration, max_batch=max_batch,
                    cache_dir=cache_dir, progress=progress, devices=devices,
                    part=part)
    return ApplicabilityResult(labels=tuple(l for l, _ in gain_sets),
                               gain_sets=tuple(dict(g) for _, g in gain_sets), layout=layout,
                               evaluation=evaluate(run.result, scenario), run=run,
                               wall_s=time.perf_counter() - t0)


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


def table3_markdown(res: ApplicabilityResult) -> str:
    """Table 3's layout per gain set and direction: rows V0, columns omega0, ✓ / ✗ with the
    numbers of the failed requirements."""
    lay = res.layout
    passed = res.cube(res.evaluation.passed)
    idx = np.arange(len(res.evaluation.passed)).reshape(passed.shape)
    out = ["# Applicability range (Table 3 layout)", ""]
    for g, label in enumerate(res.labels):
        gains = res.gain_sets[g]
        out.append(f"## Gains: {label}")
        out.append("")
        out.append(", ".join(f"{k} = {gains[k]:g}" for k in GAIN_COLUMNS))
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
                    cells.append("✓" if passed[g, di, si, ri]
                                 else f"✗ {_failed(res.evaluation, i)}".rstrip())
                out.append(f"| {speed:g} | " + " | ".join(cells) + " |")
            n_ok = int(passed[g, di].sum())
            out += ["", f"{n_ok} of {passed[g, di].size} initial states pass.", ""]
    out.append("✗ n,m: the numbers of the Section 4.1 requirements not met (1 contact "
               "force, 2 distance, 3 base motion, 4 target motion, 5 hold).")
    return "\n".join(out) + "\n"


def write_applicability_outputs(res: ApplicabilityResult, scenario: Scenario,
                                out_dir: str | Path, stem: str = "table3") -> dict:
    """<stem>.csv (one row per gain set and initial state), <stem>.md, summary json."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_text(out / f"{stem}.csv", _csv_text(applicability_rows(res)))
    _write_text(out / f"{stem}.md", table3_markdown(res))
    steps = int(round(res.run.result.duration / scenario.simulation.dt))
    passed = res.cube(res.evaluation.passed)
    summary = {
        "layout": {"speeds_cm_s": res.layout.speeds_cm_s, "rates_deg_s": res.layout.rates_deg_s,
                   "directions_deg": res.layout.directions_deg},
        "gain_sets": dict(zip(res.labels, res.gain_sets)),
        "n_passed": {l: int(passed[g].sum()) for g, l in enumerate(res.labels)},
        "n_states": len(res.layout),
        "n_diverged": int(res.evaluation.diverged.sum()),
        "duration_s": res.run.result.duration,
        "key": res.run.key,
        "chunks": {"n": res.run.layout.n_chunks, "size": res.run.layout.size,
                   "computed": len(res.run.computed_chunks), "wall_s": res.run.chunk_wall_s},
        "wall_s": res.wall_s,
        "env_steps": len(res.evaluation.passed) * steps,
        "device": _device_info(res.run.n_devices),
    }
    _write_text(out / f"{stem}_summary.json",
                json.dumps(summary, indent=1, default=_json_default))
    return summary
