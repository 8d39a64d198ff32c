"""The time histories of a capture, the paper's Figs. 6-10 (Figs. 12-16 for its worst
case, so every function takes the paper's figure number), drawn from logged signals with
the Section 4.1 thresholds as dashed lines."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from diffcapture.plots.style import (ARM_COLOURS, event_line, finish_time_figure,
                                     threshold_line, time_figure)
from diffcapture.scenario import Scenario


def plot_contact_forces(time: np.ndarray, signals: Mapping[str, np.ndarray], scenario: Scenario,
                        *, contact_lost_at: Sequence[float] | None = None,
                        hold_from: float | None = None, paper_figure: int = 6,
                        case: str = "nominal case") -> Figure:
    """Fig. 6: contact force magnitude on each plate (N), requirement 1 threshold."""
    fig, axes = time_figure(zoom=True)
    n_arms = scenario.arms.n_arms
    thr = scenario.requirements.max_contact_force
    for ax in axes:
        for k in range(n_arms):
            ax.plot(time, signals[f"contact_force_arm{k + 1}"], color=ARM_COLOURS[k % 2],
                    lw=1.0, label=f"arm {k + 1}")
        threshold_line(ax, thr, f"requirement 1: {thr:g} N")
        for k, t in enumerate(contact_lost_at if contact_lost_at is not None else []):
            event_line(ax, t, f"arm {k + 1} loses contact ({t:.1f} s)", ls=":",
                    color=ARM_COLOURS[k % 2])
        event_line(ax, hold_from, f"requirements 1 and 4 hold from {hold_from:.1f} s"
                if hold_from is not None and np.isfinite(hold_from) else "", ls="-.")
    return finish_time_figure(fig, axes, f"Fig. {paper_figure}. Contact force magnitude on the plates "
                   f"({case})", "contact force (N)", thr, float(time[-1]), zoom=True)


def plot_base_displacement(time: np.ndarray, signals: Mapping[str, np.ndarray],
                           scenario: Scenario, *, paper_figure: int = 7,
                           case: str = "nominal case") -> Figure:
    """Fig. 7: magnitude of the base centre-of-mass displacement (cm), requirement 3."""
    fig, axes = time_figure(zoom=False)
    thr = 100.0 * scenario.requirements.max_base_displacement
    ax = axes[0]
    ax.plot(time, 100.0 * np.asarray(signals["base_displacement"]), color="tab:green", lw=1.2,
            label="base centre of mass")
    threshold_line(ax, thr, f"requirement 3: {thr:g} cm")
    return finish_time_figure(fig, axes, f"Fig. {paper_figure}. Base centre-of-mass displacement "
                   f"magnitude ({case})", "displacement (cm)", thr, float(time[-1]),
                   zoom=False)


def plot_base_attitude(time: np.ndarray, base_angle: np.ndarray, scenario: Scenario, *,
                       paper_figure: int = 8, case: str = "nominal case") -> Figure:
    """Fig. 8: the base attitude angle from the inertial x axis (deg, signed), req. 3.

    `base_angle` is the base's rotation coordinate (rad), signed, as the paper plots it.
    """
    fig, axes = time_figure(zoom=False)
    thr = scenario.requirements.max_base_attitude_deg
    ax = axes[0]
    ax.plot(time, np.degrees(base_angle), color="tab:purple", lw=1.2, label="base attitude")
    threshold_line(ax, thr, f"requirement 3: \u00b1{thr:g} deg", both_signs=True)
    ax.axhline(0.0, color="0.3", lw=0.5)
    fig = finish_time_figure(fig, axes, f"Fig. {paper_figure}. Base attitude angle from the inertial x "
                  f"axis ({case})", "attitude (deg)", thr, float(time[-1]), zoom=False)
    lo, hi = ax.get_ylim()
    ax.set_ylim(min(lo, -1.15 * thr), max(hi, 1.15 * thr))
    return fig


def plot_target_speed(time: np.ndarray, signals: Mapping[str, np.ndarray], scenario: Scenario,
                      *, hold_from: float | None = None, paper_figure: int = 9,
                      case: str = "nominal case") -> Figure:
    """Fig. 9: the target centre-of-mass speed (cm/s), requirement 4."""
    fig, axes = time_figure(zoom=True)
    thr = scenario.requirements.max_target_speed_cm_s
    for ax in axes:
        ax.plot(time, 100.0 * np.asarray(signals["target_speed"]), color="tab:brown", lw=1.2,
                label="target speed")
        threshold_line(ax, thr, f"requirement 4: {thr:g} cm/s")
        event_line(ax, hold_from, f"requirements 1 and 4 hold from {hold_from:.1f} s"
                if hold_from is not None and np.isfinite(hold_from) else "", ls="-.")
    return finish_time_figure(fig, axes, f"Fig. {paper_figure}. Target centre-of-mass speed ({case})",
                   "speed (cm/s)", thr, float(time[-1]), zoom=True)


def plot_target_rate(time: np.ndarray, signals: Mapping[str, np.ndarray], scenario: Scenario,
                     *, hold_from: float | None = None, paper_figure: int = 10,
                     case: str = "nominal case") -> Figure:
    """Fig. 10: the target's angular rate magnitude (deg/s), requirement 4."""
    fig, axes = time_figure(zoom=True)
    thr = scenario.requirements.max_target_rate_deg_s
    for ax in axes:
        ax.plot(time, np.degrees(np.asarray(signals["target_rate"])), color="tab:cyan",
                lw=1.2, label="target angular rate")
        threshold_line(ax, thr, f"requirement 4: {thr:g} deg/s")
        event_line(ax, hold_from, f"requirements 1 and 4 hold from {hold_from:.1f} s"
                if hold_from is not None and np.isfinite(hold_from) else "", ls="-.")
    return finish_time_figure(fig, axes, f"Fig. {paper_figure}. Target angular rate ({case})",
                   "angular rate (deg/s)", thr, float(time[-1]), zoom=True)
