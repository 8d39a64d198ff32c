"""Grid searches over gain sets (Table 2, user grids) and applicability maps over the
target's initial state (Table 3's layout and finer maps), as library functions that
return results and write nothing: `batch.run_batch` runs them, `reports` writes them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from diffcapture.batch import BatchRun, Progress, run_batch
from diffcapture.conditions import ApplicabilityLayout, repeated_nominal, target_states
from diffcapture.errors import EmptyRangeError
from diffcapture.evaluation import Evaluation, evaluate
from diffcapture.gains_io import gains_batch
from diffcapture.grids import GainGrid
from diffcapture.requirements import REQUIREMENTS
from diffcapture.scenario import Scenario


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
    """The smallest margin of the judged requirements per element (NaN where diverged)."""
    judged = [k for k in REQUIREMENTS if k not in evaluation.not_judged]
    m = np.min(np.stack([evaluation.margins[k] for k in judged]), axis=0)
    return np.where(evaluation.diverged, np.nan, m)


def run_grid(grid: GainGrid, scenario: Scenario, *, duration: float | None = None,
             max_batch: int | None = None, cache_dir: str | Path | None = None,
             progress: Progress | None = None, devices=None,
             part: tuple[int, int] | None = None) -> GridResult:
    """Every gain set of the grid on the scenario's nominal target motion, one batch."""
    t0 = time.perf_counter()
    rows = [grid.row(i) for i in range(len(grid))]
    gains = gains_batch(rows, scenario.arms.n_arms)
    ics = repeated_nominal(scenario, len(grid))
    run = run_batch(scenario, gains, ics, duration=duration, max_batch=max_batch,
                    cache_dir=cache_dir, progress=progress, devices=devices,
                    part=part)
    ev = evaluate(run.result, scenario)
    return GridResult(grid=grid, evaluation=ev, run=run, wall_s=time.perf_counter() - t0)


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
    ics = target_states(np.tile(d, k), np.tile(s, k), np.tile(r, k))
    run = run_batch(scenario, gains, ics, duration=duration, max_batch=max_batch,
                    cache_dir=cache_dir, progress=progress, devices=devices,
                    part=part)
    return ApplicabilityResult(labels=tuple(l for l, _ in gain_sets),
                               gain_sets=tuple(dict(g) for _, g in gain_sets), layout=layout,
                               evaluation=evaluate(run.result, scenario), run=run,
                               wall_s=time.perf_counter() - t0)
