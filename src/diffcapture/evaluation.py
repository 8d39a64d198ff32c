"""A rollout's verdicts: Section 4.1 requirements and the Eq. 15 cost, per batch element.

`evaluate` is the host-side summary that every job writes out; the pure functions it uses
live in `requirements` and `cost`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import numpy as np

from diffcapture.cost import COST_TERMS, cost_eq15
from diffcapture.requirements import (REQUIREMENTS, contact_lost_at, hold_from,
                                      requirement_margins, requirements_met)
from diffcapture.rollout import RolloutResult
from diffcapture.scenario import Scenario


@dataclass
class Evaluation:
    """Per-element verdicts (numpy, leading batch axis).

    A diverged element meets no requirement, and its margins, Eq. 16 terms, J, hold and
    contact-loss times are NaN (the rollout froze its state; those numbers describe
    nothing), so it is never "best"; `diverged_at` says when it diverged (s, NaN for an
    element that did not). A requirement in `not_judged` (the hold of a run shorter than
    the hold time, see `without_judging`) counts neither for nor against `passed`.
    """

    met: dict[str, np.ndarray]
    margins: dict[str, np.ndarray]
    passed: np.ndarray
    hold_from: np.ndarray
    contact_lost_at: np.ndarray
    diverged: np.ndarray
    terms: np.ndarray
    J: np.ndarray
    diverged_at: np.ndarray | None = None
    not_judged: tuple[str, ...] = ()
    # (n, 3): the target's velocity at the end, inertial vx, vy (m/s) and rate (rad/s);
    # NaN for a diverged element. The plates push along x, so vy is the drift along
    # their faces that frictionless contact cannot take out (requirement 4 judges the
    # speed, this says which way it points).
    target_end: np.ndarray | None = None

    def requirement_cells(self, i: int) -> dict:
        """Element i's `<requirement>_met` and `<requirement>_margin` for a table: "not
        judged" and NaN for a requirement in `not_judged`."""
        cells = {}
        for name in REQUIREMENTS:
            judged = name not in self.not_judged
            cells[f"{name}_met"] = bool(self.met[name][i]) if judged else "not judged"
            cells[f"{name}_margin"] = float(self.margins[name][i]) if judged else np.nan
        return cells

    def rows(self) -> list[dict]:
        """One flat dict per element: each requirement's pass and margin, the verdict,
        hold time, contact-loss times, each Eq. 16 term and J, and the target's final
        velocity components."""
        out = []
        for i in range(len(self.passed)):
            row = self.requirement_cells(i)
            row["passed"] = bool(self.passed[i])
            row["diverged"] = bool(self.diverged[i])
            row["diverged_at"] = (float(self.diverged_at[i]) if self.diverged_at is not None
                                  and self.diverged[i] else np.nan)
            row["hold_from_s"] = float(self.hold_from[i])
            for k in range(self.contact_lost_at.shape[1]):
                row[f"contact_lost_arm{k + 1}_s"] = float(self.contact_lost_at[i, k])
            for j, term in enumerate(COST_TERMS):
                row[term] = float(self.terms[i, j])
            row["J"] = float(self.J[i])
            if self.target_end is not None:
                vx, vy, rate = self.target_end[i]
                row.update({"target_vx_end_cm_s": 100 * float(vx),
                            "target_vy_end_cm_s": 100 * float(vy),
                            "target_rate_end_deg_s": float(np.degrees(rate))})
            out.append(row)
        return out


def evaluate(result: RolloutResult, scenario: Scenario) -> Evaluation:
    """Scores every element of a rollout against Section 4.1 and Eq. 15."""
    acc = result.accumulators_tree()
    dt = scenario.simulation.dt
    duration = result.duration
    margins = jax.device_get(requirement_margins(acc, scenario, duration))
    diverged = np.asarray(result.diverged, bool)
    margins = {k: np.where(diverged, np.nan, np.asarray(v, float)) for k, v in margins.items()}
    met = {k: np.asarray(v) & ~diverged for k, v in requirements_met(margins).items()}
    passed = np.logical_and.reduce([met[k] for k in REQUIREMENTS])
    J, terms = jax.device_get(cost_eq15(acc, scenario, duration))
    J = np.where(diverged, np.nan, np.asarray(J, float))
    terms = np.where(diverged[:, None], np.nan, np.asarray(terms, float))
    hold = np.asarray(hold_from(acc, dt), float)
    holds_at_end = met["contact_force"] & met["target_motion"]
    hold = np.where(holds_at_end, hold, np.nan)
    lost = np.asarray(contact_lost_at(acc, duration, dt), float)
    lost = np.where(diverged[:, None], np.nan, lost)
    at = np.where(diverged, np.asarray(result.diverged_at, float), np.nan)
    # The target's three velocity coordinates are the last of qvel (mjcf's order).
    end = np.where(diverged[:, None], np.nan, np.asarray(result.final_qvel, float)[:, -3:])
    return Evaluation(met=met, margins=margins, passed=passed, hold_from=hold,
                      contact_lost_at=lost, diverged=diverged, terms=terms, J=J,
                      diverged_at=at, target_end=end)


def without_judging(ev: Evaluation, names: tuple[str, ...]) -> Evaluation:
    """`ev` with the requirements `names` reported as not judged: `passed` then needs
    only the others (for a run too short to judge the hold, asked for explicitly)."""
    judged = [k for k in REQUIREMENTS if k not in names]
    passed = (np.logical_and.reduce([ev.met[k] for k in judged]) if judged
              else ~ev.diverged)
    return dataclasses.replace(ev, passed=passed & ~ev.diverged,
                               not_judged=tuple(dict.fromkeys(ev.not_judged + names)))
