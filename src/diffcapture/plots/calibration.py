"""Calibration figures: Table 2 agreement against the nominal-narrative error (with its
Pareto front and the chosen point), the sensitivity of every outcome to every choice (a
rank-correlation heatmap), and binned means of both scores over each choice."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the non-interactive backend)
import numpy as np  # noqa: E402

from diffcapture.calibration import CHOICE_NAMES, CalibrationResult  # noqa: E402
from diffcapture.calibration_analysis import (binned_means, chosen_point,  # noqa: E402
                                              pareto_front, sensitivity)
from diffcapture.calibration import TARGET_AGREEMENT, TARGET_NARRATIVE_ERROR  # noqa: E402


def plot_pareto(res: CalibrationResult, path: Path) -> Path:
    front = pareto_front(res.agreement, res.narrative_error)
    chosen = chosen_point(res)
    fig, ax = plt.subplots(figsize=(6.4, 4.4), constrained_layout=True)
    ok = res.worst_case_ok
    jitter = np.random.default_rng(0).uniform(-0.2, 0.2, len(res.agreement))
    ax.scatter(res.narrative_error[~ok], res.agreement[~ok] + jitter[~ok], s=6, c="0.6",
               label="worst case not as in the paper")
    ax.scatter(res.narrative_error[ok], res.agreement[ok] + jitter[ok], s=8, c="#2c7fb8",
               label="worst case as in the paper")
    ax.plot(res.narrative_error[front], res.agreement[front], "-o", c="#d95f0e", ms=4,
            label="Pareto front")
    ax.plot(res.narrative_error[chosen], res.agreement[chosen], "*", c="k", ms=14,
            label=f"chosen ({chosen})")
    ax.axvline(TARGET_NARRATIVE_ERROR, ls=":", c="k", lw=0.8)
    ax.axhline(TARGET_AGREEMENT, ls=":", c="k", lw=0.8)
    ax.set_xlabel("nominal-narrative error (largest relative error)")
    ax.set_ylabel(f"Table 2 agreement (of {res.table2_passed.shape[1]})")
    ax.legend(fontsize=7, loc="lower left")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_sensitivity(res: CalibrationResult, path: Path) -> Path:
    sens = sensitivity(res)
    names = list(sens)
    m = np.array([[sens[o][c] for c in CHOICE_NAMES] for o in names])
    fig, ax = plt.subplots(figsize=(7.5, 0.22 * len(names) + 2.0), constrained_layout=True)
    # grey: an outcome that did not vary (no correlation defined)
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.8")
    im = ax.imshow(np.ma.masked_invalid(m), cmap=cmap, vmin=-1, vmax=1, aspect="auto")
    ax.set_xticks(range(len(CHOICE_NAMES)), CHOICE_NAMES, rotation=60, ha="right",
                  fontsize=7)
    ax.set_yticks(range(len(names)), names, fontsize=6)
    fig.colorbar(im, ax=ax, label="Spearman rank correlation")
    ax.set_title("Sensitivity of each outcome to each choice", fontsize=9)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_binned(res: CalibrationResult, path: Path, bins: int = 5) -> Path:
    k = len(CHOICE_NAMES)
    cols = 4
    rows = -(-k // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.3 * rows),
                             constrained_layout=True, squeeze=False)
    for ax, name in zip(axes.ravel(), CHOICE_NAMES):
        x, agree = binned_means(res.design[name], res.agreement, bins)
        _, err = binned_means(res.design[name], res.narrative_error, bins)
        ax.plot(x, agree, "-o", c="#2c7fb8", ms=3)
        ax.set_ylabel("mean agreement", color="#2c7fb8", fontsize=7)
        twin = ax.twinx()
        twin.plot(x, err, "-s", c="#d95f0e", ms=3)
        twin.set_ylabel("mean narrative error", color="#d95f0e", fontsize=7)
        ax.set_xlabel(name, fontsize=8)
        ax.tick_params(labelsize=6)
        twin.tick_params(labelsize=6)
    for ax in axes.ravel()[k:]:
        ax.set_visible(False)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


FIGURES = ("pareto.png", "sensitivity.png", "binned_means.png")


def plot_calibration(res: CalibrationResult, out: str | Path) -> list[Path]:
    """FIGURES in out."""
    pareto, sens, binned = (Path(out) / name for name in FIGURES)
    return [plot_pareto(res, pareto), plot_sensitivity(res, sens), plot_binned(res, binned)]


def plot_calibration_search(generation, agreement, narrative_error, path: str | Path,
                            n_sets: int = 35) -> Path:
    """A calibration search's progress: every candidate's Table 2 agreement and
    narrative error against its generation, and the best so far of each."""
    generation = np.asarray(generation)
    agreement = np.asarray(agreement, float)
    err = np.asarray(narrative_error, float)
    gens = np.unique(generation)
    best_agree = np.maximum.accumulate([agreement[generation == g].max() for g in gens])
    best_err = np.minimum.accumulate([err[generation == g].min() for g in gens])
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True,
                                   constrained_layout=True)
    jitter = np.random.default_rng(0).uniform(-0.25, 0.25, len(agreement))
    ax1.scatter(generation + jitter, agreement, s=5, c="0.6", label="candidates")
    ax1.step(gens, best_agree, where="post", c="#d95f0e", label="best so far")
    ax1.axhline(TARGET_AGREEMENT, ls=":", c="k", lw=0.8,
                label=f"target {TARGET_AGREEMENT}")
    ax1.set_ylabel(f"Table 2 agreement (of {n_sets})")
    ax1.legend(fontsize=7, loc="lower right")
    ax2.scatter(generation + jitter, err, s=5, c="0.6")
    ax2.step(gens, best_err, where="post", c="#2c7fb8", label="best so far")
    ax2.axhline(TARGET_NARRATIVE_ERROR, ls=":", c="k", lw=0.8,
                label=f"target {TARGET_NARRATIVE_ERROR:g}")
    ax2.set_ylabel("nominal-narrative error")
    ax2.set_xlabel("generation")
    ax2.legend(fontsize=7, loc="upper right")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)
