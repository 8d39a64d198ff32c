"""The baseline a user would otherwise write: C MuJoCo stepping, the paper's controller in
numpy, the penalty contact in numpy, one environment per process.

Per step, as `diffcapture.rollout.physics_step` does it:
  mj_step1 (position and velocity stages at the current state), then the penalty contact
  forces (into `xfrc_applied`) and the Impedance+PD controls (Eqs. 6, 9, 11-13, into
  `ctrl`) from that state, then mj_step2 (actuation, acceleration, Euler).
The controller reads H from mj_fullM, J_ll from mj_jac at the endpoint site and J'_ll Q'
from mj_jacDot (MuJoCo's analytic Jacobian derivative, as MJX's `jac_dot` in the JAX
controller), and does the same small damped solves.

Run alone (`python benchmarks/numpy_baseline.py --steps 20000 --procs 0`) it prints
steps/s on one core and over all cores; `benchmarks/throughput.py --baseline-steps N`
writes the same numbers into its JSON result.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from diffcapture import Layout, Scenario, build_model


@dataclass
class NumpyModel:
    """The C MuJoCo model of a scenario and the layout the controller reads."""

    scenario: Scenario
    model: mujoco.MjModel
    layout: Layout


def build_numpy_model(s: Scenario) -> NumpyModel:
    """The C MuJoCo model and layout of `diffcapture.build_model(s)`: the very model the
    JAX rollout runs. Its MJX copy lands on JAX's CPU backend (see `_worker`), so worker
    processes never touch an accelerator."""
    bundle = build_model(s)
    return NumpyModel(scenario=s, model=bundle.mj_model, layout=bundle.layout)


# ---------------------------------------------------------------------------------------
# Penalty contact (numpy port of diffcapture.contact.penalty_contact)

_SIGNS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])


def _corners(center, rot, half):
    return center + (_SIGNS * half) @ rot.T


def _point_contacts(params, pts, p_twist, box, b_twist):
    """Forces (n, 2) on points `pts` of one body from rectangle `box` of another, and
    their signed distances (n,); same law and tie-breaking as the JAX version.

    Plain Python floats: for four 2-vectors they are several times faster than numpy."""
    (cx, cy), rot, (hx, hy) = box
    r00, r01, r10, r11 = rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1]
    forces = np.zeros((len(pts), 2))
    signed = np.empty(len(pts))
    for i, (px, py) in enumerate(pts.tolist()):
        dx, dy = px - cx, py - cy
        lx, ly = r00 * dx + r10 * dy, r01 * dx + r11 * dy  # rot.T @ (p - c)
        fx, fy = hx - abs(lx), hy - abs(ly)
        if not (fx > 0 and fy > 0):
            signed[i] = math.sqrt(max(-fx, 0.0) ** 2 + max(-fy, 0.0) ** 2)
            continue
        if fx < fy:
            depth, sgn = fx, (1.0 if lx >= 0 else -1.0)
            nx, ny = r00 * sgn, r10 * sgn
        else:
            depth, sgn = fy, (1.0 if ly >= 0 else -1.0)
            nx, ny = r01 * sgn, r11 * sgn
        signed[i] = -depth
        (pvx, pvy), pw, (pcx, pcy) = p_twist
        (bvx, bvy), bw, (bcx, bcy) = b_twist
        vx = (pvx - pw * (py - pcy)) - (bvx - bw * (py - bcy))
        vy = (pvy + pw * (px - pcx)) - (bvy + bw * (px - bcx))
        x = min(depth / params.damping_depth, 1.0)
        f_n = (params.stiffness * depth**params.exponent
               + params.damping * x * x * (3 - 2 * x) * -(vx * nx + vy * ny))
        f_n = max(f_n, 0.0)
        f_t = -params.friction * f_n * math.tanh((-vx * ny + vy * nx) / params.friction_velocity)
        forces[i] = (f_n * nx - f_t * ny, f_n * ny + f_t * nx)
    return forces, signed


class Workspace:
    """Preallocated buffers for one environment's controller and contact."""

    def __init__(self, nm: NumpyModel):
        m = nm.model
        self.nv = m.nv
        self.jac = np.zeros((6, m.nv))  # rows: translation x y z, rotation x y z
        self.jac_dot = np.zeros((6, m.nv))
        self.jacp, self.jacr = self.jac[:3], self.jac[3:]
        self.jacp_dot, self.jacr_dot = self.jac_dot[:3], self.jac_dot[3:]
        self.H = np.zeros((m.nv, m.nv))


def _twist(m, d, body, ws):
    com = d.xipos[body]
    mujoco.mj_jac(m, d, ws.jacp, ws.jacr, com, body)
    v = ws.jacp[:2] @ d.qvel
    return (float(v[0]), float(v[1])), float(ws.jacr[2] @ d.qvel), (float(com[0]), float(com[1]))


def penalty_contact_numpy(nm: NumpyModel, d: mujoco.MjData, ws: Workspace):
    """Returns (xfrc_applied (nbody, 6), plate_forces (n_arms, 2), gaps (n_arms,))."""
    s, lay, m = nm.scenario, nm.layout, nm.model
    params = s.contact
    tb = lay.target_body
    # Each box's geometry about its frame's origin, its wrench about its centre of mass
    # (the target's may be offset: target.com_offset), as diffcapture.contact does.
    t_center, t_rot = d.xpos[tb, :2].copy(), d.xmat[tb].reshape(3, 3)[:2, :2].copy()
    t_half = np.full(2, s.target.target_side / 2)
    t_twist = _twist(m, d, tb, ws)
    p_half = np.array([s.plate.plate_thickness / 2, s.plate.height / 2])
    xfrc = np.zeros((m.nbody, 6))
    forces, gaps = [], []
    target_pts = _corners(t_center, t_rot, t_half)
    for k in range(s.arms.n_arms):
        body = int(lay.plate_bodies[k])
        p_center = d.xpos[body, :2].copy()
        p_rot = d.xmat[body].reshape(3, 3)[:2, :2].copy()
        p_twist = _twist(m, d, body, ws)
        plate_pts = _corners(p_center, p_rot, p_half)
        f1, sd1 = _point_contacts(params, plate_pts, p_twist, (t_center, t_rot, t_half),
                                  t_twist)
        f2, sd2 = _point_contacts(params, target_pts, t_twist, (p_center, p_rot, p_half),
                                  p_twist)
        pts = np.concatenate([plate_pts, target_pts])
        f_plate = np.concatenate([f1, -f2])
        f_total = f_plate.sum(0)
        r_p, r_t = pts - np.array(p_twist[2]), pts - np.array(t_twist[2])
        tau_plate = np.sum(r_p[:, 0] * f_plate[:, 1] - r_p[:, 1] * f_plate[:, 0])
        tau_target = -np.sum(r_t[:, 0] * f_plate[:, 1] - r_t[:, 1] * f_plate[:, 0])
        xfrc[body, :2] += f_total
        xfrc[body, 5] += tau_plate
        xfrc[tb, :2] -= f_total
        xfrc[tb, 5] += tau_target
        forces.append(f_total)
        gaps.append(min(sd1.min(), sd2.min()))
    return xfrc, np.array(forces), np.array(gaps)


# ---------------------------------------------------------------------------------------
# The paper's controller (numpy port of diffcapture.control.paper_controls)


_PLANAR_ROWS = np.array([0, 1, 5])  # x, y of the point's velocity, z of the angular one


def _damped_pinv_apply(A, rhs, damping):
    """A^+ rhs with A^+ = A^T (A A^T + lambda^2 I)^-1, as control.damped_pinv."""
    gram = A @ A.T + damping**2 * np.eye(A.shape[0])
    return A.T @ np.linalg.solve(gram, rhs)


def paper_controls_numpy(nm: NumpyModel, d: mujoco.MjData, gains: dict, ws: Workspace):
    """Eqs. 6, 9, 11-13 (Eq. 13 with the bias bracket's sign derived from Eq. 10, as in
    the JAX controller). `gains` holds the Gains fields as floats / (n_arms,) arrays.
    Needs d after the position and velocity stages (mj_step1 or mj_forward)."""
    s, lay, m = nm.scenario, nm.layout, nm.model
    mujoco.mj_fullM(m, d, ws.H)
    H = ws.H
    qvel = d.qvel
    bias = d.qfrc_bias - d.qfrc_passive
    damping = s.controller.pinv_damping
    # Eq. 9: base acceleration, Eq. 13: base actions, body frame (B_3^+ = B_3^T).
    bd = lay.base_dofs
    kp = np.array([gains["kp_T"], gains["kp_T"], gains["kp_R"]])
    kd = np.array([gains["kd_T"], gains["kd_T"], gains["kd_R"]])
    qacc = np.zeros(m.nv)
    qacc[bd] = -(kp * d.qpos[bd] + kd * qvel[bd])
    g = H @ qacc + bias
    th = d.qpos[bd[2]]
    c, sn = math.cos(th), math.sin(th)
    out = [c * g[bd[0]] + sn * g[bd[1]], -sn * g[bd[0]] + c * g[bd[1]], g[bd[2]]]
    for k in range(s.arms.n_arms):
        site, body = int(lay.endpoint_sites[k]), int(lay.last_link_bodies[k])
        point = d.site_xpos[site]
        mujoco.mj_jac(m, d, ws.jacp, ws.jacr, point, body)
        mujoco.mj_jacDot(m, d, ws.jacp_dot, ws.jacr_dot, point, body)
        J = ws.jac[_PLANAR_ROWS]
        Jdq = ws.jac_dot[_PLANAR_ROWS] @ qvel
        angle = (d.qpos[bd[2]] + d.qpos[lay.arm_dofs[k]].sum()
                 + lay.deployed_last_link_angle[k])
        e = np.array([point[0] - lay.endpoint_initial_xy[k, 0],
                      point[1] - lay.endpoint_initial_xy[k, 1],
                      angle - lay.deployed_last_link_angle[k]])
        xmat = d.xmat[body]
        push = d.qfrc_passive[lay.plate_dofs[k]]
        A_el = np.array([push * xmat[0], push * xmat[3], 0.0])
        Mi = np.array([gains["m_T"][k], gains["m_T"][k], gains["m_R"][k]])
        Di = np.array([gains["c_T"][k], gains["c_T"][k], gains["c_R"][k]])
        Ki = np.array([gains["k_T"][k], gains["k_T"][k], gains["k_R"][k]])
        rhs = Mi * Jdq + Di * (J @ qvel) + Ki * e + A_el
        qacc_k = -_damped_pinv_apply(Mi[:, None] * J, rhs, damping)  # Eq. 6
        out.extend((H @ qacc_k + bias)[lay.arm_dofs[k]])  # Eqs. 11-12
    return np.array(out)


def scenario_gains(s: Scenario) -> dict:
    """The scenario's default gains as the numpy controller takes them."""
    n = s.arms.n_arms
    g = {f: np.full(n, float(getattr(s.impedance, f)))
         for f in ("m_T", "c_T", "k_T", "m_R", "c_R", "k_R")}
    g.update({f: float(getattr(s.base_pd, f)) for f in ("kp_T", "kp_R", "kd_T", "kd_R")})
    return g


# ---------------------------------------------------------------------------------------
# The loop


def run_loop(nm: NumpyModel, n_steps: int, gains: dict | None = None,
             target_velocity=None) -> dict:
    """Steps one environment from the initial state for n_steps; returns timing and the
    peaks a user would track (contact force per arm, base displacement)."""
    s, lay, m = nm.scenario, nm.layout, nm.model
    gains = gains or scenario_gains(s)
    d = mujoco.MjData(m)
    tm = s.target_motion
    v = target_velocity or (tm.vx_cm_s / 100, tm.vy_cm_s / 100, math.radians(tm.rate_deg_s))
    d.qvel[lay.target_dofs] = v
    ws = Workspace(nm)
    period = s.controller.period_steps
    ctrl = np.zeros(m.nu)
    peak_force = np.zeros(s.arms.n_arms)
    peak_base = 0.0
    t0 = time.perf_counter()
    for i in range(n_steps):
        mujoco.mj_step1(m, d)
        xfrc, plate_forces, _ = penalty_contact_numpy(nm, d, ws)
        if i % period == 0:
            ctrl = paper_controls_numpy(nm, d, gains, ws)
        d.xfrc_applied[:] = xfrc
        d.ctrl[:] = ctrl
        peak_force = np.maximum(peak_force, np.sqrt((plate_forces**2).sum(1)))
        peak_base = max(peak_base, math.hypot(d.qpos[lay.base_dofs[0]],
                                              d.qpos[lay.base_dofs[1]]))
        mujoco.mj_step2(m, d)
    wall = time.perf_counter() - t0
    return {"steps": n_steps, "wall_s": wall, "steps_per_s": n_steps / wall,
            "peak_contact_force": peak_force.tolist(), "peak_base_displacement": peak_base,
            "final_qpos": d.qpos.tolist()}


def _scenario(period_steps: int, dt: float | None) -> Scenario:
    s = Scenario()
    s = s.replace(controller=dataclasses.replace(s.controller, period_steps=period_steps))
    if dt:
        s = s.replace(simulation=dataclasses.replace(s.simulation, dt=dt))
    return s


def _worker(args):
    """One process's loop. JAX is already imported here (by diffcapture), so its platform
    is set through its config, before `build_model` starts any backend."""
    import jax

    n_steps, period_steps, dt = args
    jax.config.update("jax_platforms", "cpu")
    return run_loop(build_numpy_model(_scenario(period_steps, dt)), n_steps)


def measure_baseline(n_steps: int, procs: int = 0, period_steps: int = 1,
                     dt: float | None = None) -> dict:
    """Steps/s on one core and over `procs` processes (0: every CPU), one env each.

    Worker processes are spawned (not forked), so a parent holding an accelerator
    context is safe."""
    n_cpu = os.cpu_count() or 1
    procs = procs or n_cpu
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        single = pool.map(_worker, [(n_steps, period_steps, dt)])[0]
    t0 = time.perf_counter()
    with ctx.Pool(procs) as pool:
        # The pool's start-up (spawn, imports) is excluded: each worker times its own loop,
        # and the aggregate rate is the sum of the per-process rates.
        many = pool.map(_worker, [(n_steps, period_steps, dt)] * procs)
    outer = time.perf_counter() - t0
    rates = [r["steps_per_s"] for r in many]
    return {
        "workload": "default scenario, paper controller, penalty contact, from the nominal "
                    "initial state",
        "controller_period_steps": period_steps,
        "dt": _scenario(period_steps, dt).simulation.dt,
        "steps_per_process": n_steps,
        "single_process_steps_per_s": single["steps_per_s"],
        "all_cores": {"processes": procs, "cpu_count": n_cpu,
                      "aggregate_steps_per_s": float(sum(rates)),
                      "per_process_steps_per_s": rates,
                      "wall_s_including_spawn": outer},
        "single_process_peak_contact_force": single["peak_contact_force"],
        "single_process_peak_base_displacement": single["peak_base_displacement"],
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=20000, help="steps per process")
    p.add_argument("--procs", type=int, default=0, help="processes for the all-cores run "
                   "(0: one per CPU)")
    p.add_argument("--out", help="write the result as JSON here")
    args = p.parse_args(argv)
    res = measure_baseline(args.steps, args.procs)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
