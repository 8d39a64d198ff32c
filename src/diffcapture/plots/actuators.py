"""What the actuators and the plate springs do during a capture: the base's two
body-frame forces and its torque, every arm joint's torque (from the logged ctrl), and
each plate spring's compression (from the logged plate slides), with the spring's
elastic force on a second axis."""

from __future__ import annotations

from typing import Mapping

import numpy as np
from matplotlib.figure import Figure

from diffcapture.mjcf import ModelBundle
from diffcapture.plots.style import ARM_COLOURS, THRESHOLD_COLOUR, legend_outside

_LINK_STYLES = ("-", "--", ":", "-.")


def _limit_lines(ax, names, limits: Mapping[str, float] | None, colour=THRESHOLD_COLOUR):
    """+-limit of each named actuator that has one (none has yet: the model's actuators
    are unbounded; the hook draws them once `limits` is given)."""
    drawn = set()
    for name in names:
        v = (limits or {}).get(name)
        if v is None or v in drawn:
            continue
        drawn.add(v)
        for sign in (1, -1):
            ax.axhline(sign * v, color=colour, ls="--", lw=1.0, zorder=1.5,
                       label=f"limit \u00b1{v:g}" if sign > 0 else None)


def plot_actuators(bundle: ModelBundle, time: np.ndarray, ctrl: np.ndarray, *,
                   limits: Mapping[str, float] | None = None,
                   case: str = "nominal case") -> Figure:
    """Base forces (N, body frame), base torque (N m) and joint torques (N m) against time.

    ctrl (T, nu) is the logged command held over the step before each sample (row 0, at
    t = 0, is the zero command held before the controller's first update). `limits`
    maps actuator names to a magnitude limit drawn as dashed lines.
    """
    lay = bundle.layout
    n_arms, n_links = lay.joint_actuators.shape
    names = [bundle.mj_model.actuator(a).name for a in range(bundle.mj_model.nu)]
    ctrl = np.asarray(ctrl)
    fig = Figure(figsize=(8.5, 2.4 * (2 + n_arms) + 0.6), dpi=110, layout="constrained")
    axes = fig.subplots(2 + n_arms, 1, sharex=True)
    fx, fy, tz = lay.base_actuators
    ax = axes[0]
    ax.plot(time, ctrl[:, fx], color="tab:green", lw=1.0, label="base force x (body)")
    ax.plot(time, ctrl[:, fy], color="tab:olive", lw=1.0, label="base force y (body)")
    _limit_lines(ax, [names[fx], names[fy]], limits)
    ax.set_ylabel("force (N)")
    ax.set_title("Base thrusters: forces along the base's body axes", fontsize=9)
    ax = axes[1]
    ax.plot(time, ctrl[:, tz], color="tab:purple", lw=1.0, label="base torque z")
    _limit_lines(ax, [names[tz]], limits)
    ax.set_ylabel("torque (N m)")
    ax.set_title("Base torque about z", fontsize=9)
    for k in range(n_arms):
        ax = axes[2 + k]
        for j in range(n_links):
            a = lay.joint_actuators[k, j]
            ax.plot(time, ctrl[:, a], color=ARM_COLOURS[k % 2],
                    ls=_LINK_STYLES[j % len(_LINK_STYLES)], lw=1.0, label=f"joint {j + 1}")
        _limit_lines(ax, [names[a] for a in lay.joint_actuators[k]], limits)
        ax.set_ylabel("torque (N m)")
        ax.set_title(f"Arm {k + 1}: joint torques", fontsize=9)
    for ax in axes:
        ax.grid(True, lw=0.3, alpha=0.6)
        ax.axhline(0.0, color="0.3", lw=0.5)
        ax.set_xlim(0.0, float(time[-1]))
        legend_outside(ax)
    axes[-1].set_xlabel("time (s)")
    note = "" if limits else " (actuator limits off)"
    fig.suptitle(f"Actuator commands ({case}){note}")
    return fig


def plot_plate_springs(bundle: ModelBundle, time: np.ndarray, qpos: np.ndarray, *,
                       case: str = "nominal case") -> Figure:
    """Each plate spring's compression (mm) from the plate slides' logged coordinate, and
    the spring's elastic force k x (N) on the right axis (the spring's own share of the
    plate force; the damper's c x' adds to it only while the plate moves)."""
    s = bundle.scenario
    lay = bundle.layout
    compression = -np.asarray(qpos)[:, lay.plate_dofs]  # the slide is + away from the link
    fig = Figure(figsize=(8.5, 4.2), dpi=110, layout="constrained")
    ax = fig.subplots()
    for k in range(compression.shape[1]):
        ax.plot(time, 1000.0 * compression[:, k], color=ARM_COLOURS[k % 2], lw=1.0,
                label=f"arm {k + 1}")
    ax.axhline(0.0, color="0.3", lw=0.5)
    ax.grid(True, lw=0.3, alpha=0.6)
    ax.set_xlim(0.0, float(time[-1]))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("spring compression (mm)")
    k_spring = s.spring.stiffness
    right = ax.secondary_yaxis("right", functions=(lambda mm: mm * k_spring / 1000.0,
                                                   lambda n: n * 1000.0 / k_spring))
    right.set_ylabel(f"elastic force k x (N), k = {k_spring:g} N/m")
    ax.set_title(f"Plate springs: compression from the rest length "
                 f"{1000 * s.spring.rest_length:g} mm ({case})")
    legend_outside(ax, right_axis=True)
    return fig
