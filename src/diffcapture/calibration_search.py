"""A directed search over the calibration's open modelling choices (`calibration.CHOICES`,
inside their stated ranges) for the combination that agrees with the most Table 2
verdicts, or that comes nearest to all three calibration targets at once: CMA-ES on the
choices' unit cube (`cmaes.UnitCMAES`), one generation = one `run_calibration` batch.

Why: a Latin hypercube of a few thousand points shows where agreement is likely, but
it can miss a narrow region where more verdicts agree. This search asks the sharper
question, how close the model family can come at all within the ranges. It is
a diagnostic, not a way to choose defaults: defaults need physical reasons
(docs/calibration.md), and a point found by fitting the table is not one.

The `agreement` loss ranks combinations by the disagreeing verdicts first. Ties are broken
by how far the disagreeing sets are from flipping (`flip_distances`), so that the search
sees progress before a verdict changes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from diffcapture.calibration import (TARGET_AGREEMENT, TARGET_NARRATIVE_ERROR,
                                     CalibrationResult, design_from_unit, run_calibration)
from diffcapture.errors import ScenarioError
from diffcapture.requirements import REQUIREMENTS
from diffcapture.scenario import Scenario

CALIBRATION_OBJECTIVES = ("agreement", "agreement+narrative", "targets")
# "targets" objective: one verdict short of 32 weighs as much as 0.1 of narrative error
# beyond 0.2, and as much as a worst case whose pattern is not the paper's.
NARRATIVE_WEIGHT = 10.0
# A violated requirement's shortfall counts at most this much (its margin is a fraction
# of the threshold): a set far over one threshold is not "further" than 2 from flipping.
SHORTFALL_CAP = 2.0


def flip_distances(margins: dict[str, np.ndarray], passed: np.ndarray,
                   paper_pass, not_judged: tuple[str, ...] = ()) -> np.ndarray:
    """(n,): per combination, the sum over its Table 2 sets that disagree with the paper
    of how far each is from the paper's verdict. `margins` (name -> (n, 35)) and
    `passed` (n, 35). Where the paper passes and ours fails: the shortfalls -margin of
    the violated requirements, each capped at SHORTFALL_CAP, the hold left out (it fails
    whenever 1 or 4 do, with a margin of -1 that says nothing of how near); where the
    paper fails and ours passes: the smallest margin, the step to a violation."""
    paper = np.asarray(paper_pass, bool)[None]
    passed = np.asarray(passed, bool)
    judged = [k for k in REQUIREMENTS if k not in not_judged]
    stack = np.stack([np.asarray(margins[k], float) for k in judged])  # (r, n, 35)
    shortfall = np.stack([np.clip(-np.asarray(margins[k], float), 0.0, SHORTFALL_CAP)
                          for k in judged if k != "hold"]).sum(0)
    surplus = np.clip(np.min(stack, axis=0), 0.0, None)
    d = np.where(paper & ~passed, shortfall, 0.0) + np.where(~paper & passed, surplus, 0.0)
    return np.nansum(d, axis=1)


def search_losses(agreement: np.ndarray, narrative_error: np.ndarray,
                  flip: np.ndarray, n_sets: int, objective: str,
                  worst_case_ok: np.ndarray | None = None) -> np.ndarray:
    """(n,) losses, lower better. "agreement": the disagreeing verdicts, plus the
    squashed flip distance f / (1 + f) < 1 as the tie-breaker. "agreement+narrative":
    the disagreeing fraction plus the narrative error (the equal weighting of
    `calibration_analysis.chosen_point`), with 1 % of that tie-breaker. "targets": how
    far a combination is from meeting all three targets at once, the verdicts short of
    TARGET_AGREEMENT plus NARRATIVE_WEIGHT x the narrative error beyond
    TARGET_NARRATIVE_ERROR plus 1 if the worst case's pattern is not the paper's
    (`worst_case_ok`), with 1 % of the tie-breaker: 0 plus a tie-breaker where all are
    met."""
    if objective not in CALIBRATION_OBJECTIVES:
        raise ScenarioError(f"calibration search objective {objective!r}: allowed "
                            + ", ".join(CALIBRATION_OBJECTIVES))
    wrong = n_sets - np.asarray(agreement, float)
    tie = np.asarray(flip, float) / (1.0 + np.asarray(flip, float))
    err = np.asarray(narrative_error, float)
    if objective == "agreement":
        return wrong + tie
    if objective == "agreement+narrative":
        return wrong / n_sets + err + 0.01 * tie
    if worst_case_ok is None:
        raise ScenarioError("calibration search objective 'targets' needs worst_case_ok")
    short = np.clip(TARGET_AGREEMENT - np.asarray(agreement, float), 0.0, None)
    beyond = NARRATIVE_WEIGHT * np.clip(err - TARGET_NARRATIVE_ERROR, 0.0, None)
    return short + beyond + (~np.asarray(worst_case_ok, bool)) + 0.01 * tie


@dataclass
class Generation:
    """One generation's combinations (leading axis n): their unit points, their
    `calibration.CalibrationResult` (`result`), flip distances and losses; `wall_s` the
    batch's wall time."""

    unit: np.ndarray
    result: CalibrationResult
    flip: np.ndarray
    losses: np.ndarray
    wall_s: float

    def rows(self, generation: int) -> list[dict]:
        """One flat dict per combination, for history files."""
        res, out = self.result, []
        for i in range(len(self.losses)):
            row = {"generation": generation, "candidate": i,
                   **{k: (int(v[i]) if v.dtype.kind == "i" else float(v[i]))
                      for k, v in res.design.items()},
                   "table2_agree": int(res.agreement[i]),
                   "narrative_error": float(res.narrative_error[i]),
                   "contact_lost_arm1_s": float(res.contact_lost[i, 0]),
                   "contact_lost_arm2_s": float(res.contact_lost[i, 1]),
                   "hold_from_s": float(res.hold_from[i]),
                   "worst_case_as_paper": bool(res.worst_case_ok[i]),
                   "diverged": bool(res.diverged[i]),
                   "flip_distance": float(self.flip[i]), "loss": float(self.losses[i]),
                   "verdicts": "".join("P" if p else "F" for p in res.table2_passed[i])}
            row.update({f"u{j}": float(x) for j, x in enumerate(self.unit[i])})
            out.append(row)
        return out


def run_generation(s: Scenario, unit: np.ndarray, objective: str, *,
                   design: dict[str, np.ndarray] | None = None,
                   duration: float | None = None, max_batch: int | None = None,
                   cache_dir=None, not_judged: tuple[str, ...] = ()) -> Generation:
    """Scores the combinations at unit points (n, len(CHOICES)) on Table 2, the nominal
    and the worst case in one batch. `design`: the combinations' exact values, where
    the unit points only locate them (a recheck of a history); default
    `design_from_unit(unit)`."""
    t0 = time.perf_counter()
    design = design_from_unit(unit) if design is None else design
    res = run_calibration(s, design, duration=duration, max_batch=max_batch,
                          cache_dir=cache_dir, not_judged=not_judged)
    ev = res.evaluation
    n, n_sets = res.table2_passed.shape
    m = len(ev.passed) // n
    margins = {k: np.asarray(v).reshape(n, m)[:, :n_sets] for k, v in ev.margins.items()}
    flip = flip_distances(margins, res.table2_passed, res.paper_pass, ev.not_judged)
    losses = search_losses(res.agreement, res.narrative_error, flip, n_sets, objective,
                           res.worst_case_ok)
    losses = np.where(res.diverged, np.inf, losses)
    return Generation(unit=np.asarray(unit, float), result=res, flip=flip, losses=losses,
                      wall_s=time.perf_counter() - t0)
