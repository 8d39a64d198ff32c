"""Thrusters off, arms controlled, plates hitting the target: the system of base, arms,
plates and target is then free of external forces, so its total linear momentum and its
angular momentum about the origin stay what they were at t = 0.

This checks that the penalty contact applies equal and opposite forces at the same point
on plate and target, that the arm torques and the plates' spring-dampers act as internal
forces, and that nothing else pushes the system. The momentum is computed by C MuJoCo
(mj_subtreeVel of the world body) from the MJX trajectory.

The base actuators must be silent for this: with Eq. 13 even zero base PD gains leave the
bias bracket in the base's ctrl, and that is an external force. The scenario's
`controller.base_thrusters = false` (a free-floating base) does that, and the run goes
through loop.physics_step, the step every rollout takes.

Tolerance: MOMENTUM_DRIFT_PER_DT * dt of the initial momentum (the target's, 136 N s
and 138 N m s). Semi-implicit Euler with a configuration-dependent mass matrix conserves
momentum only to O(dt), not exactly. Measured over this 1 s run, in which the impact moves
35 N s (a quarter of the target's momentum) into the SMS, the largest drift (linear,
angular) was 5.6e-5, 2.0e-5 at dt = 2 ms; 2.8e-5, 1.0e-5 at 1 ms; 1.4e-5, 5.1e-6 at
0.5 ms: proportional to dt, so it is the integrator's, not a force that fails to cancel
(an unbalanced contact force would leave a fixed fraction of the 35 N s at any dt).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from diffcapture import build_model
from diffcapture import step as loop
from diffcapture.conditions import TargetInitialState
from diffcapture.control import make_gains

IMPACT_DURATION = 1.0  # s; contact starts at about 0.04 s
MOMENTUM_DRIFT_PER_DT = 0.05  # 1/s: 1e-4 at dt = 2 ms, about twice the measured drift
MIN_TRANSFER = 0.1  # the impact must move at least this fraction of the target's momentum


def _closed_loop_run(bundle, gains, n_steps: int):
    """n_steps of loop.physics_step from the scenario's initial state, keeping every
    step's qpos, qvel, plate force magnitudes and ctrl."""
    dtype = jnp.float64
    template = loop.make_template(bundle, dtype)
    n_arms = bundle.scenario.arms.n_arms

    @jax.jit
    def run(gains):
        ic = TargetInitialState.from_scenario(bundle.scenario, dtype)

        def step(state, _):
            state, sig = loop.physics_step(bundle, template, gains, state, True)
            return state, (state.qpos, state.qvel, sig[:n_arms], state.ctrl)

        _, out = jax.lax.scan(step, loop.initial_state(bundle, ic, dtype), None,
                              length=n_steps)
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


# A target whose centre of mass sits away from its box's centre (target.com_offset, of
# the size the Monte-Carlo dispersion draws): the contact's torque on it must then be
# taken about the centre of mass, where the wrench is applied, or the angular momentum
# drifts by about the offset times the impulse (2.2e-2 of it over this 1 s run when it
# was taken about the box's centre, against 1.8e-5 now). The contact code is the same for both dynamics, and the fused
# dynamics equals MJX's with an offset (test_planar.py), so the cheaper compile serves.
COM_OFFSET = (0.05, 0.1)  # m, target frame


@pytest.fixture(scope="module", params=["mjx", "fused", "fused, offset centre of mass"])
def free_floating(scenario, request):
    """The default scenario with the base thrusters off, with MJX's dynamics, with the
    fused planar one (simulation.dynamics), and with the fused one and a target whose
    centre of mass is offset."""
    dynamics, _, offset = request.param.partition(", ")
    target = (dataclasses.replace(scenario.target, com_offset=COM_OFFSET) if offset
              else scenario.target)
    return dataclasses.replace(
        scenario, target=target,
        controller=dataclasses.replace(scenario.controller, base_thrusters=False),
        simulation=dataclasses.replace(scenario.simulation, dynamics=dynamics))


@pytest.fixture(scope="module")
def impact(free_floating):
    scenario = free_floating
    bundle = build_model(scenario)
    gains = make_gains(scenario, dtype=jnp.float64)
    n = int(round(IMPACT_DURATION / scenario.simulation.dt))
    qpos, qvel, plate_forces, ctrl = jax.device_get(_closed_loop_run(bundle, gains, n))
    q0 = np.zeros(bundle.mj_model.nq)
    ic = TargetInitialState.from_scenario(scenario)
    v0 = np.zeros(bundle.nv)
    v0[bundle.layout.target_dofs] = [float(ic.vx), float(ic.vy), float(ic.rate)]
    every = 10
    P, L = _momentum(bundle.mj_model, np.vstack([q0, qpos[every - 1::every]]),
                     np.vstack([v0, qvel[every - 1::every]]))
    return dict(P=P, L=L, qvel=qvel, plate_forces=plate_forces, ctrl=ctrl, bundle=bundle)


def test_base_thrusters_switch_silences_only_the_base(bundle, free_floating):
    """controller.base_thrusters = false zeroes the base's ctrl and leaves the arms' law
    as it is; with the thrusters on the base's ctrl is not zero in a moving state, so the
    switch is what the conservation test rests on."""
    off = build_model(free_floating)
    gains = make_gains(free_floating, dtype=jnp.float64)
    ic = TargetInitialState.from_scenario(free_floating, jnp.float64)
    state = loop.initial_state(bundle, ic, jnp.float64)
    # Away from rest, so that the PD terms and Eq. 13's bias bracket are not zero.
    rng = np.random.default_rng(0)
    base_dofs = bundle.layout.base_dofs
    state = state.replace(qpos=state.qpos.at[base_dofs].add(0.02),
                          qvel=state.qvel + 0.05 * jnp.asarray(rng.standard_normal(bundle.nv)))
    template = loop.make_template(bundle, jnp.float64)
    on_state, _ = loop.physics_step(bundle, template, gains, state, True)
    off_state, _ = loop.physics_step(off, template, gains, state, True)
    base, joints = bundle.layout.base_actuators, bundle.layout.joint_actuators.reshape(-1)
    assert np.abs(np.asarray(on_state.ctrl)[base]).max() > 1e-3  # N, N m
    assert np.all(np.asarray(off_state.ctrl)[base] == 0.0)
    np.testing.assert_allclose(np.asarray(off_state.ctrl)[joints],
                               np.asarray(on_state.ctrl)[joints], rtol=1e-12, atol=1e-12)


def test_impact_happens_with_arms_only(impact):
    """The scenario is what the conservation test needs: contact, torques, no thrust."""
    bundle = impact["bundle"]
    lay = bundle.layout
    forces = impact["plate_forces"]  # (steps, arms) magnitudes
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
