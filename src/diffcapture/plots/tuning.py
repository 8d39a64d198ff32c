"""The tuning history: J and the objective against iteration for every start."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the non-interactive backend)
import numpy as np  # noqa: E402

from diffcapture.tune import TuneResult  # noqa: E402


def plot_history(result: TuneResult, path: str | Path, reference_J: float | None = None,
                 reference_label: str = "grid's best set") -> None:
    """Top: J (exact Eq. 15) against iteration for every start, with the reference J as a
    horizontal line when known. Bottom: the objective J + penalty (log scale)."""
    h = result.history
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True)
    it = np.arange(h["J"].shape[0])
    # Stopped starts hold NaN and a start that blew up can reach inf or ~1e300, which
    # matplotlib's log ticks cannot handle: such values are left off the plot.
    plottable = lambda v, lo: np.where(np.isfinite(v) & (v > lo) & (np.abs(v) < 1e30), v,  # noqa
                                       np.nan)
    loss = plottable(h["loss"], 0.0)
    J = plottable(h["J"], -np.inf)
    for i in range(result.n_starts):
        label = f"start {i}" if i < 8 else None
        line, = ax.plot(it, J[:, i], lw=1.5, marker=".", label=label)
        ax2.plot(it, loss[:, i], lw=1.2, color=line.get_color())
    if reference_J is not None and np.isfinite(reference_J):
        ax.axhline(reference_J, color="k", ls="--", lw=1, label=f"J of the {reference_label}")
    ax.set_ylabel("J (Eq. 15, dimensionless)")
    ax.set_title("Gradient tuning of the Impedance+PD gains (Eq. 15)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if np.isfinite(loss).any():
        ax2.set_yscale("log")
    ax2.set_xlabel("iteration (gradient evaluations)")
    ax2.set_ylabel("objective J + requirement penalty")
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
