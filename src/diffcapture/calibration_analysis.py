"""The calibration's analysis: how each outcome depends on each choice (rank
correlation, binned means), the Pareto front of Table 2 agreement against the
nominal-narrative error, and the chosen point. Pure numpy on a CalibrationResult."""

from __future__ import annotations

import math

import numpy as np

from diffcapture.calibration import CHOICE_NAMES, CalibrationResult




def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of x, ties sharing their mean rank."""
    x = np.asarray(x, float)
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    values, inverse = np.unique(x, return_inverse=True)
    sums = np.bincount(inverse, weights=ranks)
    counts = np.bincount(inverse)
    return (sums / counts)[inverse]


def rank_correlation(x, y) -> float:
    """Spearman's rho (Pearson on average ranks); NaN when either is constant."""
    rx, ry = average_ranks(x), average_ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry / den) if den > 0 else math.nan


def outcomes(res: CalibrationResult) -> dict[str, np.ndarray]:
    """The scored quantities sensitivity is computed for, by name."""
    out = {"agreement": res.agreement, "narrative_error": res.narrative_error,
           "error_contact_lost_arm1": res.narrative_errors[:, 0],
           "error_contact_lost_arm2": res.narrative_errors[:, 1],
           "error_hold_from": res.narrative_errors[:, 2],
           "worst_case_ok": res.worst_case_ok.astype(float)}
    for j in range(res.table2_passed.shape[1]):
        out[f"set{j + 1}_passed"] = res.table2_passed[:, j].astype(float)
    return out


def sensitivity(res: CalibrationResult) -> dict[str, dict[str, float]]:
    """Rank correlation of every outcome with every choice: {outcome: {choice: rho}}."""
    return {name: {c: rank_correlation(res.design[c], y) for c in CHOICE_NAMES}
            for name, y in outcomes(res).items()}


def binned_means(x, y, bins: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Centres of `bins` equal-count bins of x and the mean of y in each."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    order = np.argsort(x, kind="mergesort")
    parts = np.array_split(order, min(bins, len(x)))
    return (np.array([x[p].mean() for p in parts]), np.array([y[p].mean() for p in parts]))


def pareto_front(agreement, error) -> np.ndarray:
    """Indices of the points no other point dominates (agreement as high or higher and
    error as low or lower, one of them strictly), by decreasing agreement."""
    a, e = np.asarray(agreement, float), np.asarray(error, float)
    dominated = ((a[None] >= a[:, None]) & (e[None] <= e[:, None])
                 & ((a[None] > a[:, None]) | (e[None] < e[:, None]))).any(1)
    front = np.flatnonzero(~dominated)
    return front[np.lexsort((e[front], -a[front]))]


def chosen_point(res: CalibrationResult) -> int:
    """The front point nearest the paper on both axes ((35 - agreement) / 35 and the
    narrative error, equally weighted), among combinations that reproduce the worst
    case's pattern and did not diverge when any do. A ranking to read, not a default:
    new defaults are chosen for physical reasons (docs/calibration.md)."""
    ok = res.worst_case_ok & ~res.diverged
    pool = np.flatnonzero(ok) if ok.any() else np.flatnonzero(~res.diverged)
    if pool.size == 0:
        pool = np.arange(len(res.agreement))
    front = pool[pareto_front(res.agreement[pool], res.narrative_error[pool])]
    n_sets = res.table2_passed.shape[1]
    dist = np.hypot((n_sets - res.agreement[front]) / n_sets, res.narrative_error[front])
    return int(front[np.argmin(dist)])
