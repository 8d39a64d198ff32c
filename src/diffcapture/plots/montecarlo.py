"""Monte-Carlo figures: histograms of J and of each requirement's margin, and the success
probability against each dispersed parameter (binned, with Wilson intervals)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from diffcapture.montecarlo import MonteCarloResult, wilson_interval
from diffcapture.requirements import REQUIREMENTS

N_BINS = 8


def _finite(v):
    v = np.asarray(v, float)
    return v[np.isfinite(v)]


def plot_histograms(result: MonteCarloResult, path: str | Path) -> None:
    """One panel for J and one per requirement margin, every gain set overlaid."""
    names = ["J"] + list(REQUIREMENTS)
    fig = Figure(figsize=(11, 6.5))
    axes = fig.subplots(2, (len(names) + 1) // 2).ravel()
    for ax, name in zip(axes, names):
        for label, ev in zip(result.names, result.evaluations):
            v = _finite(ev.J if name == "J" else ev.margins[name])
            if v.size:
                # a margin every sample shares (e.g. 1: no force left) gets one visible bar
                span = (v.min() - 0.5, v.max() + 0.5) if np.ptp(v) == 0 else None
                ax.hist(v, bins=30, range=span, alpha=0.55, label=label)
        if name != "J":
            ax.axvline(0.0, color="tab:red", ls="--", lw=1.0)
        ax.set_title("J (Eq. 15)" if name == "J" else f"margin: {name}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{result.samples.n} Monte-Carlo samples, {result.duration:g} s "
                 "(margin < 0: requirement failed; not-finite values left out)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_success_vs_parameters(result: MonteCarloResult, path: str | Path) -> None:
    """Success probability in quantile bins of each dispersed parameter (per-arm values:
    arm 1), error bars the bins' 95 % Wilson intervals."""
    params = result.samples.dispersed
    if not params:
        return
    cols = min(4, len(params))
    rows = -(-len(params) // cols)
    fig = Figure(figsize=(3.2 * cols, 2.6 * rows))
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, name in zip(axes, params):
        x = np.asarray(result.samples.values[name], float)
        x = x[:, 0] if x.ndim == 2 else x
        edges = np.unique(np.quantile(x, np.linspace(0, 1, N_BINS + 1)))
        if edges.size < 2:
            edges = np.array([x.min(), x.max() + 1e-12])
        which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
        for label, ev in zip(result.names, result.evaluations):
            centres, p, lo, hi = [], [], [], []
            for b in range(edges.size - 1):
                sel = which == b
                if not sel.any():
                    continue
                k, n = int(ev.passed[sel].sum()), int(sel.sum())
                low, high = wilson_interval(k, n)
                centres.append(x[sel].mean())
                p.append(k / n)
                lo.append(k / n - low)
                hi.append(high - k / n)
            ax.errorbar(centres, p, yerr=[lo, hi], marker="o", ms=3, capsize=2, lw=1,
                        label=label)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel(name + (" (arm 1)" if result.samples.values[name].ndim == 2 else ""),
                      fontsize=8)
        ax.set_ylabel("P(success)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[len(params):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
