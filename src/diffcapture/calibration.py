"""Calibration of the paper's open modelling choices: a seeded design of physically
plausible combinations (arm pose, plate friction, the Adams IMPACT contact law's
parameters, the co-simulation exchange's hold and delay, the base PD loop's bandwidth
and damping ratio), each run on Table 2's 35 gain sets, the nominal case and the worst
analysed case (12.5 cm/s, 3 deg/s) in one `batch.run_batch` call, and scored against
the paper: Table 2 agreement, the nominal narrative of Section 4.3.1 (contact lost at
29.7 s and 19.2 s, requirements 1 and 4 from t = 20 s) and the worst case's pattern of
Section 4.3.2 (requirement 1 met, 2-5 violated).

Library only: it returns arrays and writes nothing (reports.calibration writes them).
The ranges and their reasons are in `CHOICES` and docs/calibration.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from diffcapture.batch import BatchRun, Progress, run_batch
from diffcapture.conditions import nominal_direction_speed, target_states
from diffcapture.errors import ScenarioError
from diffcapture.evaluation import Evaluation, evaluate, without_judging
from diffcapture.gains_io import gains_batch, scenario_gains
from diffcapture.grids import table2_grid
from diffcapture.physics import (Physics, default_physics, scenario_with_physics,
                                 stack_physics)
from diffcapture.scenario import Scenario

# The paper's nominal narrative (Section 4.3.1, Fig. 6 and the text after Fig. 8).
PAPER_CONTACT_LOST_S = (29.7, 19.2)  # arm 1, arm 2
PAPER_HOLD_FROM_S = 20.0
# The worst analysed case (Section 4.3.2) and the pattern the paper reports for it.
WORST_CASE = (12.5, 3.0)  # cm/s, deg/s
WORST_CASE_PATTERN = {"contact_force": True, "distance": False, "base_motion": False,
                      "target_motion": False, "hold": False}
# The calibration's targets: Table 2 agreement and the nominal narrative's largest
# relative error (with the worst case's pattern, WORST_CASE_PATTERN).
TARGET_AGREEMENT, TARGET_NARRATIVE_ERROR = 32, 0.2
# A narrative quantity that is missing (contact never lost, requirements 1 and 4 not
# holding at the end) counts as this relative error: as far off as a time of zero.
MISSING_ERROR = 1.0
# Reference load at which the contact's local stiffness is sampled (N): of the order of
# the nominal impact's peaks (tens of newtons) and well above requirement 1's 1 N.
CONTACT_REFERENCE_LOAD = 10.0


@dataclass(frozen=True)
class Choice:
    """One open modelling choice: its range and how it is sampled ("lin", "log" or
    "int", inclusive bounds), its unit and the reason for the range (docs/calibration)."""

    name: str
    low: float
    high: float
    scale: str
    unit: str
    reason: str


CHOICES = (
    Choice("lever_arm", 0.6, 1.9, "lin", "m", "plates' distance from the x axis: the "
           "target's 4.17 m face less the plate, down to below the I w0 / (m (v0 + "
           "0.5 cm/s)) = 0.92 m the spin needs"),
    Choice("mount_y", 0.25, 0.5, "lin", "m", "mounting points on the base's 1 m +x face"),
    Choice("elbow_deg", 20.0, 70.0, "lin", "deg", "elbow bend (link 2 relative to link 1)"),
    Choice("friction", 0.0, 0.3, "lin", "", "0: Adams' default; 0.3: dry metal in vacuum"),
    Choice("contact_k10", 5.0e3, 5.0e4, "log", "N/m", "local contact stiffness at 10 N: "
           "compliant panel to the step's stability limit for the 0.35 kg plate"),
    Choice("exponent", 1.0, 2.2, "lin", "", "1 linear, 1.5 Hertz, 2.2 the Adams default"),
    Choice("damping", 10.0, 1000.0, "log", "N s/m", "0.05-5 x the plate's critical 205 N s/m"),
    Choice("damping_depth", 1.0e-5, 1.0e-3, "log", "m", "around the Adams default 0.1 mm"),
    Choice("hold_steps", 1, 5, "int", "steps", "exchange interval 2-10 ms"),
    Choice("delay_steps", 0, 5, "int", "steps", "exchange delay 0-10 ms"),
    Choice("base_w_T", 0.3, 3.0, "log", "rad/s", "translational base loop bandwidth"),
    Choice("base_w_R", 0.3, 3.0, "log", "rad/s", "rotational base loop bandwidth"),
    Choice("base_zeta", 0.5, 1.5, "lin", "", "base loops' damping ratio"),
)
CHOICE_NAMES = tuple(c.name for c in CHOICES)


def latin_hypercube(n: int, dims: int, seed: int) -> np.ndarray:
    """(n, dims) points in [0, 1): one point in each of the n strata of every axis, the
    strata's order and the position inside each stratum drawn from the seed."""
    if n < 1:
        raise ScenarioError(f"calibration design: n = {n}: allowed >= 1")
    rng = np.random.default_rng(seed)
    u = (np.argsort(rng.random((dims, n)), axis=1).T + rng.random((n, dims))) / n
    return u


def sample_design(n: int, seed: int = 0, choices=CHOICES) -> dict[str, np.ndarray]:
    """n combinations of the choices (a Latin hypercube), by name, in their units."""
    return design_from_unit(latin_hypercube(n, len(choices), seed), choices)


def design_from_unit(u: np.ndarray, choices=CHOICES) -> dict[str, np.ndarray]:
    """The combinations at points u (n, len(choices)) of the unit cube, by name, in
    their units: linear or logarithmic between each choice's bounds, or for an integer
    choice one of its values per equal slice of [0, 1]."""
    u = np.atleast_2d(np.asarray(u, float))
    if u.shape[1] != len(choices):
        raise ScenarioError(f"calibration design: points have {u.shape[1]} coordinates, "
                            f"allowed {len(choices)} (one per choice)")
    out = {}
    for j, c in enumerate(choices):
        if c.scale == "lin":
            out[c.name] = c.low + u[:, j] * (c.high - c.low)
        elif c.scale == "log":
            out[c.name] = np.exp(math.log(c.low) + u[:, j] * math.log(c.high / c.low))
        elif c.scale == "int":
            k = np.floor(c.low + u[:, j] * (c.high - c.low + 1))
            out[c.name] = np.minimum(k, c.high).astype(np.int64)
        else:
            raise ScenarioError(f"choice {c.name}: scale {c.scale!r}: allowed lin, log, int")
    return out


def unit_from_design(design: dict[str, np.ndarray], choices=CHOICES) -> np.ndarray:
    """The inverse of `design_from_unit` (n, len(choices)), clipped to the cube (an
    integer value maps to the middle of its slice)."""
    cols = []
    for c in choices:
        v = np.asarray(design[c.name], float)
        if c.scale == "lin":
            cols.append((v - c.low) / (c.high - c.low))
        elif c.scale == "log":
            cols.append(np.log(v / c.low) / math.log(c.high / c.low))
        else:
            cols.append((v - c.low + 0.5) / (c.high - c.low + 1))
    return np.clip(np.stack(cols, -1), 0.0, 1.0)


def arm_pose(s: Scenario, lever_arm, mount_y, elbow_deg) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles (n, 2, n_links) rad and mounting points (n, 2, 2) of a symmetric
    pose whose plates sit `lever_arm` from the x axis (the lever arm of a normal contact
    force about the target's centre of mass), arms mounted at (x of the scenario's
    mounts, +-mount_y), link 2 bent `elbow_deg` from link 1, and the last link along +x,
    normal to the target's face (Fig. 3's end-effector pushes along it).

    Link 1's absolute angle phi solves L1 sin(phi) + L2 sin(phi - elbow) = lever_arm -
    mount_y, i.e. R sin(phi - psi) = r with R = |(L1 + L2 cos e, L2 sin e)|."""
    if s.arms.n_arms != 2 or s.arms.n_links != 3:
        raise ScenarioError("calibration arm pose: needs 2 arms of 3 links (Table 1)")
    l1, l2 = s.arms.links[0].length, s.arms.links[1].length
    lever_arm, mount_y = np.asarray(lever_arm, float), np.asarray(mount_y, float)
    e = np.deg2rad(np.asarray(elbow_deg, float))
    a, b = l1 + l2 * np.cos(e), l2 * np.sin(e)
    radius, psi = np.hypot(a, b), np.arctan2(b, a)
    reach = lever_arm - mount_y
    if np.any(np.abs(reach) > radius):
        raise ScenarioError("calibration arm pose: lever_arm - mount_y beyond the arm's "
                            "reach for that elbow bend")
    phi1 = psi + np.arcsin(reach / radius)
    phi2 = phi1 - e
    upper = np.stack([phi1, phi2 - phi1, -phi2], -1)
    angles = np.stack([upper, -upper], 1)
    mx = np.asarray([m[0] for m in s.arms.mount_points], float)
    mounts = np.stack([np.broadcast_to(mx[0], mount_y.shape), mount_y,
                       np.broadcast_to(mx[1], mount_y.shape), -mount_y], -1)
    return angles, mounts.reshape(-1, 2, 2)


def contact_stiffness(k10, exponent, load: float = CONTACT_REFERENCE_LOAD):
    """The IMPACT law's k (N/m^e) whose local stiffness d(k d^e)/dd at `load` is k10:
    the penetration there is e load / k10, and k = load / penetration^e."""
    exponent = np.asarray(exponent, float)
    depth = exponent * load / np.asarray(k10, float)
    return load / depth**exponent


def base_pd_from_bandwidth(w, zeta) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 8's gains of an acceleration-level loop e'' + K_d e' + K_p e = 0 with natural
    frequency w (rad/s) and damping ratio zeta: K_p = w^2, K_d = 2 zeta w."""
    w, zeta = np.asarray(w, float), np.asarray(zeta, float)
    return w**2, 2 * zeta * w


def scenario_design(s: Scenario) -> dict[str, np.ndarray]:
    """The scenario's own values of the choices, as a one-combination design (the
    inverse of design_physics and design_base_pd for a symmetric pose whose last link
    lies along +x, and equal damping ratios of the two base loops)."""
    a = np.deg2rad(np.asarray(s.arms.joint_angles_deg[0], float))
    phi = np.cumsum(a)
    lengths = np.asarray([link.length for link in s.arms.links])
    mount_y = float(s.arms.mount_points[0][1])
    c, pd = s.contact, s.base_pd
    depth10 = (CONTACT_REFERENCE_LOAD / c.stiffness) ** (1 / c.exponent)
    w_T, w_R = math.sqrt(pd.kp_T), math.sqrt(pd.kp_R)
    values = {"lever_arm": mount_y + float(np.sum(lengths * np.sin(phi))),
              "mount_y": mount_y, "elbow_deg": -math.degrees(a[1]),
              "friction": c.friction,
              "contact_k10": c.exponent * CONTACT_REFERENCE_LOAD / depth10,
              "exponent": c.exponent, "damping": c.damping, "damping_depth": c.damping_depth,
              "hold_steps": s.controller.period_steps, "delay_steps": s.controller.delay_steps,
              "base_w_T": w_T, "base_w_R": w_R, "base_zeta": pd.kd_T / (2 * w_T)}
    return {k: np.asarray([v]) for k, v in values.items()}


def design_physics(s: Scenario, design: dict[str, np.ndarray]) -> Physics:
    """One Physics per combination (numpy, leading axis n); unsampled fields keep the
    scenario's values."""
    n = len(design[CHOICE_NAMES[0]])
    angles, mounts = arm_pose(s, design["lever_arm"], design["mount_y"], design["elbow_deg"])
    stiffness = contact_stiffness(design["contact_k10"], design["exponent"])
    ref = default_physics(s)
    items = []
    for i in range(n):
        contact = ref.contact.replace(
            stiffness=np.float64(stiffness[i]), exponent=np.float64(design["exponent"][i]),
            damping=np.float64(design["damping"][i]),
            damping_depth=np.float64(design["damping_depth"][i]),
            friction=np.float64(design["friction"][i]))
        items.append(ref.replace(
            contact=contact, joint_angles=angles[i], mount_points=mounts[i],
            hold_steps=np.int32(design["hold_steps"][i]),
            delay_steps=np.int32(design["delay_steps"][i])))
    return stack_physics(items)


def design_base_pd(design: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """kp_T, kd_T, kp_R, kd_R (n,) of each combination."""
    kp_T, kd_T = base_pd_from_bandwidth(design["base_w_T"], design["base_zeta"])
    kp_R, kd_R = base_pd_from_bandwidth(design["base_w_R"], design["base_zeta"])
    return {"kp_T": kp_T, "kd_T": kd_T, "kp_R": kp_R, "kd_R": kd_R}


# ---------------------------------------------------------------------------------------
# The batch: combinations x (Table 2's 35 sets, the nominal case, the worst case)


def element_rows(s: Scenario, table2: bool = True
                 ) -> tuple[list[dict[str, float]], np.ndarray, np.ndarray, np.ndarray,
                            int, int]:
    """The gain rows and target initial states (direction deg, speed cm/s, rate deg/s)
    of one combination's elements, and the indices of its nominal and worst-case
    elements. The nominal case is the scenario's gains on its nominal motion; when those
    gains are a Table 2 row, that row is the nominal element (no duplicate). Without
    `table2`, only the nominal and worst cases (a cheap screen of the narrative)."""
    grid = table2_grid(s)
    rows = [grid.row(i) for i in range(len(grid))] if table2 else []
    nominal = scenario_gains(s)
    direction, speed = nominal_direction_speed(s)
    rate = s.target_motion.rate_deg_s
    keys = ("m_T", "c_T", "k_T", "m_R", "c_R", "k_R")
    same = [i for i, r in enumerate(rows) if all(r[k] == nominal[k] for k in keys)]
    if same:
        i_nominal = same[0]
    else:
        rows.append(dict(nominal))
        i_nominal = len(rows) - 1
    rows.append(dict(nominal))
    i_worst = len(rows) - 1
    n = len(rows)
    d = np.full(n, direction)
    v = np.full(n, speed)
    w = np.full(n, rate)
    v[i_worst], w[i_worst] = WORST_CASE
    return rows, d, v, w, i_nominal, i_worst


@dataclass
class CalibrationResult:
    """Per combination (leading axis n): the design, the Table 2 verdicts (n, 35), the
    agreement count, the narrative quantities and errors, the worst case's verdicts."""

    design: dict[str, np.ndarray]
    table2_passed: np.ndarray
    paper_pass: np.ndarray
    agreement: np.ndarray
    contact_lost: np.ndarray  # (n, 2) s, NaN: not lost
    hold_from: np.ndarray  # (n,) s, NaN: 1 and 4 not holding at the end
    narrative_errors: np.ndarray  # (n, 3) relative: arm 1, arm 2, hold
    narrative_error: np.ndarray  # (n,) the largest of the three
    worst_met: dict[str, np.ndarray]
    worst_case_ok: np.ndarray
    diverged: np.ndarray  # (n,) any element of the combination diverged
    run: BatchRun | None
    duration: float
    # The n x m elements' verdicts and margins the scores came from (None if not kept).
    evaluation: Evaluation | None = None


def agreement_count(passed: np.ndarray, paper_pass) -> np.ndarray:
    """How many verdicts of each row of `passed` (n, m) equal the paper's (m,)."""
    return np.sum(np.asarray(passed, bool) == np.asarray(paper_pass, bool)[None], axis=1)


def narrative_errors(contact_lost: np.ndarray, hold_from: np.ndarray) -> np.ndarray:
    """(n, 3) relative errors |ours - paper| / paper of contact loss (arm 1, arm 2) and of
    the time requirements 1 and 4 hold from; MISSING_ERROR where ours is NaN."""
    ours = np.concatenate([np.asarray(contact_lost, float).reshape(-1, 2),
                           np.asarray(hold_from, float).reshape(-1, 1)], 1)
    paper = np.asarray(PAPER_CONTACT_LOST_S + (PAPER_HOLD_FROM_S,))
    err = np.abs(ours - paper) / paper
    return np.where(np.isnan(err), MISSING_ERROR, err)


def worst_case_matches(met: dict[str, np.ndarray]) -> np.ndarray:
    """True where every requirement of WORST_CASE_PATTERN has the paper's verdict."""
    return np.logical_and.reduce([np.asarray(met[k], bool) == v
                                  for k, v in WORST_CASE_PATTERN.items()])


def score(ev: Evaluation, n: int, paper_pass, i_nominal: int, i_worst: int,
          design: dict[str, np.ndarray], run: BatchRun | None,
          duration: float) -> CalibrationResult:
    """The per-combination scores from the evaluation of the n x m element batch."""
    m = len(ev.passed) // n
    passed = ev.passed.reshape(n, m)
    n_table = len(paper_pass)
    lost = ev.contact_lost_at.reshape(n, m, -1)[:, i_nominal]
    hold = ev.hold_from.reshape(n, m)[:, i_nominal]
    errs = narrative_errors(lost, hold)
    worst = {k: v.reshape(n, m)[:, i_worst] for k, v in ev.met.items()}
    return CalibrationResult(
        design=design, table2_passed=passed[:, :n_table],
        paper_pass=np.asarray(paper_pass, bool),
        agreement=agreement_count(passed[:, :n_table], paper_pass), contact_lost=lost,
        hold_from=hold, narrative_errors=errs, narrative_error=errs.max(1),
        worst_met=worst, worst_case_ok=worst_case_matches(worst),
        diverged=ev.diverged.reshape(n, m).any(1), run=run, duration=duration,
        evaluation=ev)


def run_calibration(s: Scenario, design: dict[str, np.ndarray], *,
                    duration: float | None = None, max_batch: int | None = None,
                    cache_dir: str | Path | None = None, progress: Progress | None = None,
                    devices=None, part: tuple[int, int] | None = None,
                    table2: bool = True,
                    not_judged: tuple[str, ...] = ()) -> CalibrationResult:
    """Every combination of the design on its elements (element_rows), one batch. The
    requirements in `not_judged` (the hold, for a run shorter than the hold time that
    was asked for explicitly) count neither for nor against a verdict."""
    n = len(design[CHOICE_NAMES[0]])
    rows, d, v, w, i_nominal, i_worst = element_rows(s, table2)
    m = len(rows)
    pd = design_base_pd(design)
    all_rows = [{**row, **{k: float(pd[k][c]) for k in pd}} for c in range(n) for row in rows]
    gains = gains_batch(all_rows, s.arms.n_arms)
    ics = target_states(np.tile(d, n), np.tile(v, n), np.tile(w, n))
    per_combination = design_physics(s, design)
    physics = repeat_physics(per_combination, m)
    # Each combination's hold and delay are in its physics; the step then holds the
    # command itself, which needs the scenario's own period to be one step.
    s = s.replace(controller=dataclasses.replace(s.controller, period_steps=1,
                                                 delay_steps=0))
    run = run_batch(s, gains, ics, physics=physics, duration=duration, max_batch=max_batch,
                    cache_dir=cache_dir, progress=progress, devices=devices, part=part)
    ev = evaluate(run.result, s)
    if not_judged:
        ev = without_judging(ev, tuple(not_judged))
    paper = table2_grid(s).paper_pass if table2 else ()
    return score(ev, n, paper, i_nominal, i_worst, design, run, run.result.duration)


def repeat_physics(physics: Physics, m: int) -> Physics:
    """Each element of a Physics batch repeated m times in a row (numpy)."""
    return jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), m, axis=0), physics)


def scenario_of(s: Scenario, res: CalibrationResult, i: int) -> Scenario:
    """The scenario of combination i (its physics and base PD as the scenario's own)."""
    return scenario_of_design(s, {k: v[i:i + 1] for k, v in res.design.items()})


def scenario_of_design(s: Scenario, one: dict[str, np.ndarray]) -> Scenario:
    """The scenario of a one-combination design (each choice an array of length 1)."""
    p = physics_element(design_physics(s, one), 0)
    pd = {k: float(v[0]) for k, v in design_base_pd(one).items()}
    out = scenario_with_physics(s, p)
    return out.replace(base_pd=dataclasses.replace(out.base_pd, **pd))


def physics_element(physics: Physics, i: int) -> Physics:
    """Element i of a Physics batch (numpy)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], physics)
