"""Thrusters off, arms controlled, plates hitting the target: the system of base, arms,
plates and target is then free of external forces, so its total linear momentum and its
angular momentum about the origin stay what they were at t = 0.

This checks that the penalty contact applies equal and opposite forces at the same point
on plate and target, that the arm torques and the plates' spring-dampers act as internal
forces, and that nothing else pushes the system. The momentum is computed by C MuJoCo
(mj_subtreeVel of the world body) from the MJX trajectory.

The base actuators must be silent for this: with Eq. 13 even zero base PD gains leave the
bias bracket in the base's ctrl, and that is an external force. The library has no
"thrusters off" switch, so a local step, built from rollout's own stages, zeroes the base
entries of ctrl and otherwise does what rollout.physics_step does.

Tolerance: MOMENTUM_DRIFT_PER_DT * dt of the initial momentum (the target's, 136 N s
and 138 N m s). Semi-implicit Euler with a configuration-dependent mass matrix conserves
momentum only to O(dt), not exactly. Measured over this 1 s run, in which the impact moves
35 N s (a quarter of the target's momentum) into the SMS, the largest drift (linear,
angular) was 5.6e-5, 2.0e-5 at dt = 2 ms; 2.8e-5, 1.0e-5 at 1 ms; 1.4e-5, 5.1e-6 at
0.5 ms: proportional to dt, so it is the integrator's, not a force that fails to cancel
(an unbalanced contact force would leave a fixed fraction of the 35 N s at any dt).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from diffcapture import rollout
from diffcapture.control import control_inputs, controls, make_gains

IMPACT_DURATION = 1.0  # s; contact starts at about 0.04 s
MOMENTUM_DRIFT_PER_DT = 0.05  # 1/s: 1e-4 at dt = 2 ms, about twice the measured drift
MIN_TRANSFER = 0.1  # the impact must move at least this fraction of the target's momentum


def _thrusters_off_run(bundle, gains, n_steps: int):
    """The closed loop with the base actuators' ctrl forced to zero (arm torques only)."""
    dtype = jnp.float64
    template = rollout.make_template(bundle, dtype)
    base_actuators = jnp.asarray(bundle.layout.base_actuators)

    @jax.jit
    def run(gains):
        ic = rollout.TargetInitialState.from_scenario(bundle.scenario, dtype)
        state = rollout.initial_state(bundle, ic, dtype)

        def step(carry, _):
            qpos, qvel = carry
            d = rollout._data_at(bundle, template, state.replace(qpos=qpos, qvel=qvel))
            xfrc, plate_forces, _ = rollout._contact(bundle, d)
            ctrl = controls(gains, control_inputs(bundle, d), bundle)
            ctrl = ctrl.at[base_actuators].set(0.0)
            d = rollout._finish_step(bundle, d, ctrl, xfrc)
            return (d.qpos, d.qvel), (d.qpos, d.qvel, plate_forces, ctrl)

        _, out = jax.lax.scan(step, (state.qpos, state.qvel), None, length=n_steps)
        return out

    return run(gains)


def _momentum(m: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray):
    """Total linear momentum (x, y) and angular momentum about the origin (z) per sample."""
    d = mujoco.MjData(m)
    P, L = [], []
    total = m.body_subtreemass[0]
    for q, v in zip(qpos, qvel):
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        mujoco.mj_subtreeVel(m, d)
        p = total * d.subtree_linvel[0]
        L.append(d.subtree_angmom[0, 2] + np.cross(d.subtree_com[0], p)[2])
        P.append(p[:2])
    return np.array(P), np.array(L)


@pytest.fixture(scope="module")
def impact(scenario, bundle):
    gains = make_gains(scenario, base_pd={k: 0.0 for k in ("kp_T", "kp_R", "kd_T", "kd_R")},
                       dtype=jnp.float64)
    n = int(round(IMPACT_DURATION / scenario.simulation.dt))
    qpos, qvel, plate_forces, ctrl = jax.device_get(_thrusters_off_run(bundle, gains, n))
    q0 = np.zeros(bundle.mj_model.nq)
    ic = rollout.TargetInitialState.from_scenario(scenario)
    v0 = np.zeros(bundle.nv)
    v0[bundle.layout.target_dofs] = [float(ic.vx), float(ic.vy), float(ic.rate)]
    every = 10
    P, L = _momentum(bundle.mj_model, np.vstack([q0, qpos[every - 1::every]]),
                     np.vstack([v0, qvel[every - 1::every]]))
    return dict(P=P, L=L, qvel=qvel, plate_forces=plate_forces, ctrl=ctrl)


def test_impact_happens_with_arms_only(impact, bundle):
    """The scenario is what the conservation test needs: contact, torques, no thrust."""
    lay = bundle.layout
    forces = np.linalg.norm(impact["plate_forces"], axis=-1)
    assert forces.max(axis=0).min() > 1.0  # both plates push on the target (N)
    assert np.all(impact["ctrl"][:, lay.base_actuators] == 0.0)
    assert np.abs(impact["ctrl"][:, lay.joint_actuators.reshape(-1)]).max() > 1.0  # N m
    m_t = bundle.scenario.target.mass
    target_p = m_t * impact["qvel"][:, lay.target_dofs[0]]
    p0 = m_t * bundle.scenario.target_motion.vx_cm_s / 100
    assert abs(target_p[-1] - p0) > MIN_TRANSFER * abs(p0)  # momentum changed hands


def test_linear_and_angular_momentum_conserved(impact, scenario):
    P, L = impact["P"], impact["L"]
    tol = MOMENTUM_DRIFT_PER_DT * scenario.simulation.dt
    p_scale = np.linalg.norm(P[0])
    l_scale = abs(L[0])
    drift_p = np.abs(P - P[0]).max() / p_scale
    drift_l = np.abs(L - L[0]).max() / l_scale
    print(f"relative drift over the impact: linear {drift_p:.2e}, angular {drift_l:.2e}")
    assert drift_p < tol
    assert drift_l < tol
