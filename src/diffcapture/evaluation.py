"""A rollout's verdicts: Section 4.1 requirements and the Eq. 15 cost, per batch element.

`evaluate` is the host-side summary that every job writes out; the pure functions it uses
live in `requirements` and `cost`.
"""

from __future__ import annotations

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

    A diverged element meets no requirement and has J = inf, so it is never "best".
    """

    met: dict[str, np.ndarray]
    margins: dict[str, np.ndarray]
    passed: np.ndarray
    hold_from: np.ndarray
    contact_lost_at: np.ndarray
    diverged: np.ndarray
    terms: np.ndarray
    J: np.ndarray

    def rows(self) -> list[dict]:
        """One flat dict per element: each requirement's pass and margin, the verdict,
        hold time, contact-loss times, each Eq. 16 term and J."""
        out = []
        for i in range(len(self.passed)):
            row = {}
            for name in REQUIREMENTS:
                row[f"{name}_met"] = bool(self.met[name][i])
                row[f"{name}_margin"] = float(self.margins[name][i])
            row["passed"] = bool(self.passed[i])
            row["diverged"] = bool(self.diverged[i])
            row["hold_from_s"] = float(self.hold_from[i])
            for k in range(self.contact_lost_at.shape[1]):
                row[f"contact_lost_arm{k + 1}_s"] = float(self.contact_lost_at[i, k])
            for j, term in enumerate(COST_TERMS):
                row[term] = float(self.terms[i, j])
            row["J"] = float(self.J[i])
            out.append(row)
        return out


def evaluate(result: RolloutResult, scenario: Scenario) -> Evaluation:
    """Scores every element of a rollout against Section 4.1 and Eq. 15."""
    acc = result.accumulators_tree()
    dt = scenario.simulation.dt
    duration = result.duration
    margins = jax.device_get(requirement_margins(acc, scenario, duration))
    margins = {k: np.asarray(v, float) for k, v in margins.items()}
    diverged = np.asarray(result.diverged, bool)
    met = {k: np.asarray(v) & ~diverged for k, v in requirements_met(margins).items()}
    passed = np.logical_and.reduce([met[k] for k in REQUIREMENTS])
    J, terms = jax.device_get(cost_eq15(acc, scenario, duration))
    J = np.where(diverged, np.inf, np.asarray(J, float))
    hold = np.asarray(hold_from(acc, dt), float)
    holds_at_end = met["contact_force"] & met["target_motion"]
    hold = np.where(holds_at_end, hold, np.nan)
    lost = np.asarray(contact_lost_at(acc, duration, dt), float)
    return Evaluation(met=met, margins=margins, passed=passed, hold_from=hold,
                      contact_lost_at=lost, diverged=diverged, terms=np.asarray(terms, float),
                      J=J)
