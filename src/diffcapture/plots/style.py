"""One matplotlib style for every figure the package draws: colours, file names, the
threshold and event lines, and the layout of a time-history figure.

Matplotlib is used through its object-oriented API only (`Figure`, no pyplot state):
files are rendered by Agg whatever the session's interactive backend is, and nothing is
ever shown on screen.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

# Colours: one per arm, the base, the target, and the threshold lines.
ARM_COLOURS = ("tab:blue", "tab:orange")
BASE_COLOUR = "0.55"
TARGET_COLOUR = "tab:red"
THRESHOLD_COLOUR = "tab:red"
MARKER_COLOUR = "0.35"

# The figures in the paper's order (Figs. 5-10 nominal, 11-16 worst case).
FIGURE_NAMES = ("sketch", "contact_force", "base_displacement", "base_attitude",
                "target_speed", "target_rate")
ANIMATION_FILE = "capture.gif"
# Figures beyond the paper's: file stem -> what it shows.
EXTRA_FIGURES = {
    "actuators": "base forces and torque and every joint torque against time (from the "
                 "logged ctrl)",
    "plate_springs": "each plate spring's compression and elastic force against time (from "
                     "the logged plate slides)",
}


def figure_file(paper_figure: int, name: str) -> str:
    """File name of one figure, e.g. fig06_contact_force.png."""
    return f"fig{paper_figure:02d}_{name}.png"


def legend_outside(ax, *, right_axis: bool = False) -> None:
    """The legend beside the axes, on the right, where it can never cover the data (with
    a secondary right axis, below the axes instead)."""
    if right_axis:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=4, fontsize=8,
                  frameon=False)
    else:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def threshold_line(ax, value: float, label: str, *, both_signs: bool = False) -> None:
    # Under the signal (zorder 1.5 < 2), so a signal that settles on it stays visible.
    ax.axhline(value, color=THRESHOLD_COLOUR, ls="--", lw=1.2, label=label, zorder=1.5)
    if both_signs:
        ax.axhline(-value, color=THRESHOLD_COLOUR, ls="--", lw=1.2, zorder=1.5)


def event_line(ax, t: float | None, label: str, ls=":", color: str = MARKER_COLOUR) -> None:
    if t is not None and np.isfinite(t):
        ax.axvline(t, color=color, ls=ls, lw=1.0, label=label)


def time_figure(zoom: bool) -> tuple[Figure, list]:
    if zoom:
        fig = Figure(figsize=(9.5, 6.2), dpi=110, layout="constrained")
        axes = list(fig.subplots(2, 1, sharex=True, height_ratios=(3, 2)))
    else:
        fig = Figure(figsize=(9.5, 4.2), dpi=110, layout="constrained")
        axes = [fig.subplots()]
    for ax in axes:
        ax.grid(True, lw=0.3, alpha=0.6)
    axes[-1].set_xlabel("time (s)")
    return fig, axes


def finish_time_figure(fig: Figure, axes: list, title: str, ylabel: str, threshold: float,
            duration: float, zoom: bool) -> Figure:
    for ax in axes:
        ax.set_ylabel(ylabel)
        ax.set_xlim(0.0, duration)
    axes[0].set_title(title)
    legend_outside(axes[0])
    if zoom:
        axes[1].set_ylim(0.0, 2.0 * threshold)
        axes[1].set_title("detail near the threshold", fontsize=9)
    lo, hi = axes[0].get_ylim()
    axes[0].set_ylim(0.0, max(hi, 1.15 * threshold))  # magnitudes; Fig. 8 resets it
    return fig
