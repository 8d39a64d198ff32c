"""Plots and the animation of a capture, drawn on the host from logged signals and states.

The time histories are the paper's Figs. 5-10 (nominal case; Figs. 11-16 are the same
plots for its worst case, so every function takes the paper's figure number). Section 4.1
thresholds are drawn as dashed horizontal lines. Body positions for the sketch and the
animation come from C MuJoCo's `mj_kinematics` on the bundle's `mj_model`, one call per
logged Q, so nothing here touches JAX.

Nothing inside the library imports this module; the jobs (`diffcapture nominal`) do.
Matplotlib is used through its object-oriented API only (`Figure`, no pyplot state):
files are rendered by Agg whatever the session's interactive backend is, and nothing is
ever shown on screen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import mujoco
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from diffcapture.mjcf import ModelBundle
from diffcapture.scenario import Scenario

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


def figure_file(paper_figure: int, name: str) -> str:
    """File name of one figure, e.g. fig06_contact_force.png."""
    return f"fig{paper_figure:02d}_{name}.png"


# ---------------------------------------------------------------------------------------
# Body positions from logged Q (C MuJoCo kinematics)


@dataclass(frozen=True)
class SystemPoses:
    """Planar poses of every drawn body at T instants (numpy, world frame, m and rad).

    base_xy (T, 2), base_angle (T,); arm_points (T, n_arms, n_links + 1, 2): the joints
    from the base mount out, then the last link's endpoint; plate_xy (T, n_arms, 2) and
    plate_angle (T, n_arms) the contact plates' centres and orientations; target_xy
    (T, 2), target_angle (T,).
    """

    time: np.ndarray
    base_xy: np.ndarray
    base_angle: np.ndarray
    arm_points: np.ndarray
    plate_xy: np.ndarray
    plate_angle: np.ndarray
    target_xy: np.ndarray
    target_angle: np.ndarray

    def __len__(self) -> int:
        return len(self.time)


def _planar_angle(xmat: np.ndarray) -> np.ndarray:
    """Rotation about z of a body frame from its row-major 3x3 orientation matrix."""
    return np.arctan2(xmat[..., 3], xmat[..., 0])


def system_poses(bundle: ModelBundle, time: np.ndarray, qpos: np.ndarray) -> SystemPoses:
    """Runs `mj_kinematics` for each row of qpos (T, nq) and reads the drawn bodies."""
    m = bundle.mj_model
    lay = bundle.layout
    s = bundle.scenario
    d = mujoco.MjData(m)
    n_arms, n_links = s.arms.n_arms, s.arms.n_links
    link_bodies = np.array([[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY,
                                               f"arm{k + 1}_link{j + 1}")
                             for j in range(n_links)] for k in range(n_arms)])
    qpos = np.asarray(qpos, dtype=np.float64)
    T = qpos.shape[0]
    xpos = np.empty((T, m.nbody, 3))
    xmat = np.empty((T, m.nbody, 9))
    site = np.empty((T, m.nsite, 3))
    for i in range(T):
        d.qpos[:] = qpos[i]
        mujoco.mj_kinematics(m, d)
        xpos[i], xmat[i], site[i] = d.xpos, d.xmat, d.site_xpos
    joints = xpos[:, link_bodies, :2]  # each link body's origin is its joint
    endpoints = site[:, lay.endpoint_sites, :2][:, :, None, :]
    return SystemPoses(
        time=np.asarray(time, dtype=np.float64),
        base_xy=xpos[:, lay.base_body, :2], base_angle=_planar_angle(xmat[:, lay.base_body]),
        arm_points=np.concatenate([joints, endpoints], axis=2),
        plate_xy=xpos[:, lay.plate_bodies, :2],
        plate_angle=_planar_angle(xmat[:, lay.plate_bodies]),
        target_xy=xpos[:, lay.target_body, :2],
        target_angle=_planar_angle(xmat[:, lay.target_body]))


def with_initial_pose(time: np.ndarray, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prepends t = 0, Q = 0 (the initial state of Section 4) to a log that starts later."""
    time, qpos = np.asarray(time), np.asarray(qpos)
    if time.size and time[0] <= 0.0:
        return time, qpos
    return np.concatenate([[0.0], time]), np.concatenate([np.zeros_like(qpos[:1]), qpos])


def _rectangle(centre, angle, half_x, half_y) -> np.ndarray:
    """Corners (4, 2) of a rectangle with half sides (half_x, half_y) along its own axes."""
    c, s = math.cos(angle), math.sin(angle)
    local = np.array([[-half_x, -half_y], [half_x, -half_y], [half_x, half_y],
                      [-half_x, half_y]])
    return np.asarray(centre) + local @ np.array([[c, s], [-s, c]])


class _SystemArtist:
    """The artists that draw one instant of the system on an axes, updatable in place."""

    def __init__(self, ax, scenario: Scenario, *, alpha: float = 1.0):
        self.s = scenario
        self.base = Polygon(np.zeros((4, 2)), closed=True, fc=BASE_COLOUR, ec="0.2",
                            alpha=alpha, lw=1.0)
        self.target = Polygon(np.zeros((4, 2)), closed=True, fc=TARGET_COLOUR, ec="darkred",
                              alpha=0.35 * alpha, lw=1.0)
        ax.add_patch(self.target)
        ax.add_patch(self.base)
        n_arms = scenario.arms.n_arms
        self.arms = [ax.plot([], [], "-o", color=ARM_COLOURS[k % 2], lw=2.0, ms=3.0,
                             alpha=alpha, label=f"arm {k + 1}")[0] for k in range(n_arms)]
        self.springs = [ax.plot([], [], ":", color=ARM_COLOURS[k % 2], lw=1.2,
                                alpha=alpha)[0] for k in range(n_arms)]
        # A plate is 1 cm thick on a picture metres wide: drawn as a thick segment of its
        # height along its face, so it stays visible at any scale.
        self.plates = [ax.plot([], [], "-", color="goldenrod", lw=4.0, solid_capstyle="butt",
                               alpha=alpha)[0] for _ in range(n_arms)]
        # The target's body axis shows its spin.
        self.target_axis = ax.plot([], [], "-", color="darkred", lw=1.0, alpha=alpha)[0]

    def update(self, poses: SystemPoses, i: int) -> list:
        s = self.s
        self.base.set_xy(_rectangle(poses.base_xy[i], poses.base_angle[i],
                                    s.base.size / 2, s.base.size / 2))
        half_t = s.target.target_side / 2
        self.target.set_xy(_rectangle(poses.target_xy[i], poses.target_angle[i], half_t,
                                      half_t))
        a = poses.target_angle[i]
        c = poses.target_xy[i]
        self.target_axis.set_data([c[0], c[0] + 0.4 * half_t * math.cos(a)],
                                  [c[1], c[1] + 0.4 * half_t * math.sin(a)])
        for k, line in enumerate(self.arms):
            pts = poses.arm_points[i, k]
            line.set_data(pts[:, 0], pts[:, 1])
            plate = poses.plate_xy[i, k]
            self.springs[k].set_data([pts[-1, 0], plate[0]], [pts[-1, 1], plate[1]])
            a = poses.plate_angle[i, k]
            h = s.plate.height / 2
            self.plates[k].set_data([plate[0] + h * math.sin(a), plate[0] - h * math.sin(a)],
                                    [plate[1] - h * math.cos(a), plate[1] + h * math.cos(a)])
        return [self.base, self.target, self.target_axis, *self.arms, *self.springs,
                *self.plates]


def _square_corners(xy: np.ndarray, angle: np.ndarray, half: float) -> np.ndarray:
    """Corners (T, 4, 2) of squares of half side `half` at centres xy (T, 2)."""
    local = half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return np.stack([xy[:, None, 0] + c * local[:, 0] - s * local[:, 1],
                     xy[:, None, 1] + s * local[:, 0] + c * local[:, 1]], axis=-1)


def _scene_limits(poses: SystemPoses, s: Scenario, margin: float = 0.3):
    """Axis limits that contain every drawn body at every instant."""
    pts = np.concatenate([
        poses.arm_points.reshape(-1, 2), poses.plate_xy.reshape(-1, 2),
        _square_corners(poses.base_xy, poses.base_angle, s.base.size / 2).reshape(-1, 2),
        _square_corners(poses.target_xy, poses.target_angle,
                        s.target.target_side / 2).reshape(-1, 2)])
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return (lo[0], hi[0]), (lo[1], hi[1])


def sketch_instants(duration: float, count: int = 6) -> np.ndarray:
    """Evenly spaced instants from 0 to the end of the manoeuvre for the Fig. 5 sketch."""
    return np.linspace(0.0, duration, count)


def plot_system_sketch(bundle: ModelBundle, poses: SystemPoses,
                       instants: Sequence[float] | None = None, *, paper_figure: int = 5,
                       case: str = "nominal case") -> Figure:
    """Fig. 5: the system drawn at several instants, one panel each, same scale.

    Each instant is drawn at the logged sample nearest to it.
    """
    s = bundle.scenario
    if instants is None:
        instants = sketch_instants(float(poses.time[-1]))
    idx = sorted({int(np.argmin(np.abs(poses.time - t))) for t in instants})
    n = len(idx)
    cols = min(n, 3)
    rows = -(-n // cols)
    xlim, ylim = _scene_limits(poses, s)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    fig = Figure(figsize=(4.2 * cols, 4.2 * cols * aspect * rows / cols + 1.0), dpi=110,
                 layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    for ax, i in zip(axes.ravel(), idx):
        _SystemArtist(ax, s).update(poses, i)
        # The plates' and target's path so far, faint, to show where the target drifts.
        ax.plot(poses.target_xy[: i + 1, 0], poses.target_xy[: i + 1, 1], "-",
                color=TARGET_COLOUR, lw=0.8, alpha=0.6)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_aspect("equal")
        ax.set_title(f"t = {poses.time[i]:.1f} s")
        ax.grid(True, lw=0.3, alpha=0.5)
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)")
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle(f"Fig. {paper_figure}. Sketch of the system when Impedance+PD Control is "
                 f"applied ({case})")
    return fig


# ---------------------------------------------------------------------------------------
# Time histories (Figs. 6-10)


def _threshold(ax, value: float, label: str, *, both_signs: bool = False) -> None:
    # Under the signal (zorder 1.5 < 2), so a signal that settles on it stays visible.
    ax.axhline(value, color=THRESHOLD_COLOUR, ls="--", lw=1.2, label=label, zorder=1.5)
    if both_signs:
        ax.axhline(-value, color=THRESHOLD_COLOUR, ls="--", lw=1.2, zorder=1.5)


def _marker(ax, t: float | None, label: str, ls=":", color: str = MARKER_COLOUR) -> None:
    if t is not None and np.isfinite(t):
        ax.axvline(t, color=color, ls=ls, lw=1.0, label=label)


def _time_figure(zoom: bool) -> tuple[Figure, list]:
    if zoom:
        fig = Figure(figsize=(7.5, 6.2), dpi=110, layout="constrained")
        axes = list(fig.subplots(2, 1, sharex=True, height_ratios=(3, 2)))
    else:
        fig = Figure(figsize=(7.5, 4.2), dpi=110, layout="constrained")
        axes = [fig.subplots()]
    for ax in axes:
        ax.grid(True, lw=0.3, alpha=0.6)
    axes[-1].set_xlabel("time (s)")
    return fig, axes


def _finish(fig: Figure, axes: list, title: str, ylabel: str, threshold: float,
            duration: float, zoom: bool) -> Figure:
    for ax in axes:
        ax.set_ylabel(ylabel)
        ax.set_xlim(0.0, duration)
    axes[0].set_title(title)
    axes[0].legend(loc="upper right", fontsize=8)
    if zoom:
        axes[1].set_ylim(0.0, 2.0 * threshold)
        axes[1].set_title("detail near the threshold", fontsize=9)
    lo, hi = axes[0].get_ylim()
    axes[0].set_ylim(0.0, max(hi, 1.15 * threshold))  # magnitudes; Fig. 8 resets it
    return fig


def plot_contact_forces(time: np.ndarray, signals: Mapping[str, np.ndarray], scenario: Scenario,
                        *, contact_lost_at: Sequence[float] | None = None,
                        hold_from: float | None = None, paper_figure: int = 6,
                        case: str = "nominal case") -> Figure:
    """Fig. 6: contact force magnitude on each plate (N), requirement 1 threshold."""
    fig, axes = _time_figure(zoom=True)
    n_arms = scenario.arms.n_arms
    thr = scenario.requirements.max_contact_force
    for ax in axes:
        for k in range(n_arms):
            ax.plot(time, signals[f"contact_force_arm{k + 1}"], color=ARM_COLOURS[k % 2],
                    lw=1.0, label=f"arm {k + 1}")
        _threshold(ax, thr, f"requirement 1: {thr:g} N")
        for k, t in enumerate(contact_lost_at if contact_lost_at is not None else []):
            _marker(ax, t, f"arm {k + 1} loses contact ({t:.1f} s)", ls=":",
                    color=ARM_COLOURS[k % 2])
        _marker(ax, hold_from, f"requirements 1 and 4 hold from {hold_from:.1f} s"
                if hold_from is not None and np.isfinite(hold_from) else "", ls="-.")
    return _finish(fig, axes, f"Fig. {paper_figure}. Contact force magnitude on the plates "
                   f"({case})", "contact force (N)", thr, float(time[-1]), zoom=True)


def plot_base_displacement(time: np.ndarray, signals: Mapping[str, np.ndarray],
                           scenario: Scenario, *, paper_figure: int = 7,
                           case: str = "nominal case") -> Figure:
    """Fig. 7: magnitude of the base centre-of-mass displacement (cm), requirement 3."""
    fig, axes = _time_figure(zoom=False)
    thr = 100.0 * scenario.requirements.max_base_displacement
    ax = axes[0]
    ax.plot(time, 100.0 * np.asarray(signals["base_displacement"]), color="tab:green", lw=1.2,
            label="base centre of mass")
    _threshold(ax, thr, f"requirement 3: {thr:g} cm")
    return _finish(fig, axes, f"Fig. {paper_figure}. Base centre-of-mass displacement "
                   f"magnitude ({case})", "displacement (cm)", thr, float(time[-1]),
                   zoom=False)


def plot_base_attitude(time: np.ndarray, base_angle: np.ndarray, scenario: Scenario, *,
                       paper_figure: int = 8, case: str = "nominal case") -> Figure:
    """Fig. 8: the base attitude angle from the inertial x axis (deg, signed), req. 3.

    `base_angle` is the base's rotation coordinate (rad), signed, as the paper plots it.
    """
    fig, axes = _time_figure(zoom=False)
    thr = scenario.requirements.max_base_attitude_deg
    ax = axes[0]
    ax.plot(time, np.degrees(base_angle), color="tab:purple", lw=1.2, label="base attitude")
    _threshold(ax, thr, f"requirement 3: \u00b1{thr:g} deg", both_signs=True)
    ax.axhline(0.0, color="0.3", lw=0.5)
    fig = _finish(fig, axes, f"Fig. {paper_figure}. Base attitude angle from the inertial x "
                  f"axis ({case})", "attitude (deg)", thr, float(time[-1]), zoom=False)
    lo, hi = ax.get_ylim()
    ax.set_ylim(min(lo, -1.15 * thr), max(hi, 1.15 * thr))
    return fig


def plot_target_speed(time: np.ndarray, signals: Mapping[str, np.ndarray], scenario: Scenario,
                      *, hold_from: float | None = None, paper_figure: int = 9,
                      case: str = "nominal case") -> Figure:
    """Fig. 9: the target centre-of-mass speed (cm/s), requirement 4."""
    fig, axes = _time_figure(zoom=True)
    thr = scenario.requirements.max_target_speed_cm_s
    for ax in axes:
        ax.plot(time, 100.0 * np.asarray(signals["target_speed"]), color="tab:brown", lw=1.2,
                label="target speed")
        _threshold(ax, thr, f"requirement 4: {thr:g} cm/s")
        _marker(ax, hold_from, f"requirements 1 and 4 hold from {hold_from:.1f} s"
                if hold_from is not None and np.isfinite(hold_from) else "", ls="-.")
    return _finish(fig, axes, f"Fig. {paper_figure}. Target centre-of-mass speed ({case})",
                   "speed (cm/s)", thr, float(time[-1]), zoom=True)


def plot_target_rate(time: np.ndarray, signals: Mapping[str, np.ndarray], scenario: Scenario,
                     *, hold_from: float | None = None, paper_figure: int = 10,
                     case: str = "nominal case") -> Figure:
    """Fig. 10: the target's angular rate magnitude (deg/s), requirement 4."""
    fig, axes = _time_figure(zoom=True)
    thr = scenario.requirements.max_target_rate_deg_s
    for ax in axes:
        ax.plot(time, np.degrees(np.asarray(signals["target_rate"])), color="tab:cyan",
                lw=1.2, label="target angular rate")
        _threshold(ax, thr, f"requirement 4: {thr:g} deg/s")
        _marker(ax, hold_from, f"requirements 1 and 4 hold from {hold_from:.1f} s"
                if hold_from is not None and np.isfinite(hold_from) else "", ls="-.")
    return _finish(fig, axes, f"Fig. {paper_figure}. Target angular rate ({case})",
                   "angular rate (deg/s)", thr, float(time[-1]), zoom=True)


# ---------------------------------------------------------------------------------------
# Animation


def animation_stride(n_samples: int, max_frames: int = 150) -> int:
    """Every how many logged samples to draw a frame so the GIF has <= max_frames."""
    return max(1, -(-n_samples // max_frames))


def write_capture_animation(bundle: ModelBundle, poses: SystemPoses,
                            signals_time: np.ndarray, signals: Mapping[str, np.ndarray],
                            path: str | Path, *, fps: int = 10, max_frames: int = 150,
                            dpi: int = 80) -> int:
    """Writes a GIF of the capture, every k-th logged pose; returns the number of frames.

    Top: the system, with a caption giving time, contact forces and the target's speed
    and rate (the signal sample nearest in time). Bottom: the target speed over the whole
    manoeuvre with its requirement 4 threshold and a cursor at the frame's instant.

    Frames are blitted: the static parts (axes, ticks, the speed history) are rendered
    once and only the moving artists are drawn per frame, then Pillow writes the GIF with
    one palette for all frames. (Matplotlib's PillowWriter redraws the whole figure per
    frame, about 30x slower here.)
    """
    from PIL import Image  # matplotlib depends on Pillow, so it is always there

    s = bundle.scenario
    stride = animation_stride(len(poses), max_frames)
    frames = list(range(0, len(poses), stride))
    if frames[-1] != len(poses) - 1:
        frames.append(len(poses) - 1)
    xlim, ylim = _scene_limits(poses, s)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    width = 6.4
    scene_h = width * 0.86 * aspect
    strip_h = 1.6
    fig = Figure(figsize=(width, scene_h + strip_h + 1.0), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax, ax_v = fig.subplots(2, 1, height_ratios=(scene_h, strip_h))
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.08, top=0.95, hspace=0.35)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_title("Capture of the tumbling target (Impedance+PD Control)", fontsize=10)
    artist = _SystemArtist(ax, s)
    trail = ax.plot([], [], "-", color=TARGET_COLOUR, lw=0.8, alpha=0.6)[0]
    caption = ax.text(0.01, 0.99, "", transform=ax.transAxes, va="top", ha="left",
                      fontsize=8, family="monospace")
    ax.legend(loc="lower left", fontsize=8)
    sig_time = np.asarray(signals_time)
    speed = 100.0 * np.asarray(signals["target_speed"])
    thr = s.requirements.max_target_speed_cm_s
    ax_v.plot(sig_time, speed, color="tab:brown", lw=1.0)
    ax_v.axhline(thr, color=THRESHOLD_COLOUR, ls="--", lw=1.0)
    ax_v.set_xlim(0.0, float(poses.time[-1]))
    ax_v.set_ylim(0.0, 1.1 * max(float(np.nanmax(speed, initial=0.0)), thr))
    ax_v.set_xlabel("time (s)")
    ax_v.set_ylabel("target speed\n(cm/s)", fontsize=8)
    ax_v.grid(True, lw=0.3, alpha=0.5)
    cursor = ax_v.axvline(0.0, color="0.2", lw=1.0)
    n_arms = s.arms.n_arms

    moving = [*artist.update(poses, 0), trail, caption, cursor]
    for a in moving:
        a.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    images = []
    for i in frames:
        canvas.restore_region(background)
        artist.update(poses, i)
        trail.set_data(poses.target_xy[: i + 1, 0], poses.target_xy[: i + 1, 1])
        cursor.set_xdata([poses.time[i], poses.time[i]])
        text = f"t = {poses.time[i]:5.1f} s"
        if sig_time.size:
            j = int(np.argmin(np.abs(sig_time - poses.time[i])))
            forces = "  ".join(f"F{k + 1} = {signals[f'contact_force_arm{k + 1}'][j]:6.2f} N"
                               for k in range(n_arms))
            text += (f"\n{forces}\n|v_t| = {speed[j]:5.2f} cm/s  "
                     f"|w_t| = {math.degrees(signals['target_rate'][j]):6.3f} deg/s")
        caption.set_text(text)
        for a in moving:
            a.axes.draw_artist(a)
        w, h = canvas.get_width_height()
        images.append(Image.frombuffer("RGBA", (w, h), bytes(canvas.buffer_rgba()),
                                       "raw", "RGBA", 0, 1).convert("RGB"))
    palette = images[-1].quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    gif = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    gif[0].save(str(path), save_all=True, append_images=gif[1:], duration=int(1000 / fps),
                loop=0, optimize=False)
    return len(frames)


def write_figures(out: str | Path, bundle: ModelBundle, time: np.ndarray, qpos: np.ndarray,
                  signals: Mapping[str, np.ndarray], *,
                  contact_lost_at: Sequence[float] | None = None,
                  hold_from: float | None = None, case: str = "nominal case",
                  first_figure: int = 5, animation: bool = True, fps: int = 10) -> list[Path]:
    """Figs. 5-10 as PNG (and the GIF) in `out`; returns the paths written.

    `time` (T,), `qpos` (T, nq) and `signals` (name -> (T,)) are one environment's log.
    `first_figure` is the paper's number of the sketch (5 nominal, 11 worst case).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = bundle.scenario
    t0, q0 = with_initial_pose(time, qpos)
    poses = system_poses(bundle, t0, q0)
    lay = bundle.layout
    base_angle = np.asarray(qpos)[:, lay.base_dofs[2]]
    n = first_figure
    figures = {
        "sketch": plot_system_sketch(bundle, poses, sketch_instants(float(t0[-1])),
                                     paper_figure=n, case=case),
        "contact_force": plot_contact_forces(time, signals, s,
                                             contact_lost_at=contact_lost_at,
                                             hold_from=hold_from, paper_figure=n + 1,
                                             case=case),
        "base_displacement": plot_base_displacement(time, signals, s, paper_figure=n + 2,
                                                    case=case),
        "base_attitude": plot_base_attitude(time, base_angle, s, paper_figure=n + 3,
                                            case=case),
        "target_speed": plot_target_speed(time, signals, s, hold_from=hold_from,
                                          paper_figure=n + 4, case=case),
        "target_rate": plot_target_rate(time, signals, s, hold_from=hold_from,
                                        paper_figure=n + 5, case=case),
    }
    written = []
    for offset, name in enumerate(FIGURE_NAMES):
        fig = figures[name]
        path = out / figure_file(n + offset, name)
        fig.savefig(path)
        written.append(path)
    if animation:
        path = out / ANIMATION_FILE
        write_capture_animation(bundle, poses, time, signals, path, fps=fps)
        written.append(path)
    return written
