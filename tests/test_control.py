"""The control law of Section 3: what the code computes is Eq. 6, its J'Q' term is the
true derivative of the Jacobian, and how closely the closed loop follows Eq. 5.

Tolerances:
- EQ6_RTOL: Eq. 6's identity with the exact pseudo-inverse, relative to the largest term
  (rounding in float64 with condition numbers of M_i J_ll up to about 1e3).
- DAMPED_RTOL: the same identity with the default damped pseudo-inverse, whose docstring
  (Controller.pinv_damping) promises the regular solution unchanged to 1e-10.
- JDOT_RTOL: J'_ll Q' against JVPs through MJX kinematics, relative to its size.
- SOLVE_FACTOR: the closed-form 3 x 3 solve against LU, in units of cond(G) * eps (both
  backward stable for n = 3: forward error a small multiple of cond * eps each).
- REACTION_AWARE_FACTOR: the reaction-aware law's free-space residual of Eq. 5 must be at
  least this many times smaller than the paper's law's, on each of x, y and the angle.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from diffcapture import step as loop
from diffcapture.conditions import TargetInitialState
from diffcapture.control import ImpedanceGains, control_inputs, endpoint_jacobians, \
    impedance_qacc, impedance_qaccs, last_link_endpoint, make_gains, solve_sym3
from diffcapture.mjcf import build_model

EQ6_RTOL = 1e-10
DAMPED_RTOL = 1e-10
JDOT_RTOL = 1e-10
REACTION_AWARE_FACTOR = 50.0
SOLVE_FACTOR = 20.0  # forward error of a 3 x 3 solve, in units of cond * eps
N_STATES = 8  # random states for the identities

# Free-space closed loop: 1 s from rest but for a small velocity on every arm joint.
CLOSED_LOOP_DURATION = 1.0  # s
ARM_JOINT_RATE = 0.02  # rad/s initial velocity of each arm joint (alternating sign)


def _diag3(t, r):
    return jnp.stack([t, t, r], axis=-1)


@pytest.fixture(scope="module")
def inputs_at(free_space_bundle):
    """jit(vmap): (qpos, qvel) batches -> ControlInputs, from MJX's position and velocity
    stages, as the controller sees them."""
    b = free_space_bundle
    template = loop.make_template(b, jnp.float64)

    def one(qpos, qvel):
        d = mjx.fwd_velocity(b.mjx_model, mjx.fwd_position(
            b.mjx_model, template.replace(qpos=qpos, qvel=qvel)))
        return control_inputs(b, d)

    return jax.jit(jax.vmap(one))


def _random_states(bundle, n: int, seed: int):
    rng = np.random.default_rng(seed)
    m = bundle.mj_model
    qpos = rng.uniform(-0.15, 0.15, (n, m.nq))
    qpos[:, bundle.layout.plate_dofs] = rng.uniform(-2e-3, 2e-3, (n, 2))  # spring loaded
    qvel = rng.uniform(-0.2, 0.2, (n, m.nv))
    return qpos, qvel


def _random_impedance(n: int, n_arms: int, seed: int) -> ImpedanceGains:
    rng = np.random.default_rng(seed)

    def draw(lo, hi):  # log-uniform, one value per (state, arm)
        return jnp.asarray(np.exp(rng.uniform(np.log(lo), np.log(hi), (n, n_arms))))

    return ImpedanceGains(m_T=draw(1.0, 300.0), c_T=draw(10.0, 1e4), k_T=draw(0.05, 50.0),
                          m_R=draw(10.0, 3e3), c_R=draw(100.0, 1e5), k_R=draw(0.5, 500.0))


def _eq6_terms(g: ImpedanceGains, u, qacc, arm: int):
    """The four terms of Eq. 6 rearranged: M_i (J Q'' + J'Q'), D_i e', K_i e, A_el."""
    Mi = _diag3(g.m_T[:, arm], g.m_R[:, arm])
    Di = _diag3(g.c_T[:, arm], g.c_R[:, arm])
    Ki = _diag3(g.k_T[:, arm], g.k_R[:, arm])
    xdd = jnp.einsum("bij,bj->bi", u.J_ll[:, arm], qacc) + u.Jdot_qdot[:, arm]
    return jnp.stack([Mi * xdd, Di * u.edot_ll[:, arm], Ki * u.e_ll[:, arm],
                      u.A_el[:, arm]], axis=1)  # (B, 4, 3)


@pytest.mark.parametrize("pinv_damping,rtol", [(0.0, EQ6_RTOL), (None, DAMPED_RTOL)],
                         ids=["exact pinv", "default damping"])
def test_eq6_identity(free_space_scenario, free_space_bundle, inputs_at, pinv_damping, rtol):
    """Q''_des = impedance_qacc satisfies M_i (J_ll Q''_des + J'_ll Q') + D_i e' + K_i e
    = -A_el for random states and gains, to rounding."""
    ctl = free_space_scenario.controller
    if pinv_damping is not None:
        ctl = dataclasses.replace(ctl, pinv_damping=pinv_damping)
    damping = ctl.pinv_damping
    qpos, qvel = _random_states(free_space_bundle, N_STATES, seed=3)
    u = inputs_at(qpos, qvel)
    n_arms = free_space_scenario.arms.n_arms
    g = _random_impedance(N_STATES, n_arms, seed=4)
    assert float(jnp.linalg.norm(u.A_el[..., :2], axis=-1).min()) > 1.0  # springs loaded (N)
    # impedance_qaccs (all arms at once, closed-form Gram solve) is what the law runs.
    all_arms = jax.vmap(lambda gi, ui: impedance_qaccs(gi, ui, damping))(g, u)
    for arm in range(n_arms):
        qacc = jax.vmap(lambda gi, ui: impedance_qacc(gi, ui, arm, damping),
                        in_axes=(0, 0))(g, u)
        for q in (qacc, all_arms[:, arm]):
            terms = np.asarray(_eq6_terms(g, u, q, arm))
            residual = terms.sum(axis=1)
            scale = np.abs(terms).max(axis=1)
            assert np.all(np.abs(residual) <= rtol * scale), np.abs(residual / scale).max()


def test_closed_form_3x3_solve():
    """solve_sym3 against LU with pivoting on random SPD matrices of condition numbers up
    to 1e6: both are backward stable to a small multiple of eps, so the solutions agree to
    SOLVE_FACTOR * cond * eps (relative, float64)."""
    rng = np.random.default_rng(11)
    for cond in (1.0, 1e2, 1e4, 1e6):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        G = q @ np.diag([1.0, cond ** 0.5, cond]) @ q.T * rng.uniform(0.1, 1e4)
        b = rng.normal(size=3)
        x = np.asarray(solve_sym3(jnp.asarray(G), jnp.asarray(b)))
        ref = np.linalg.solve(G, b)
        err = np.abs(x - ref).max() / np.abs(ref).max()
        assert err <= SOLVE_FACTOR * cond * np.finfo(float).eps, (cond, err)


def test_jdot_qdot_is_the_jacobian_derivative(free_space_bundle, inputs_at):
    """J'_ll Q' (MJX's jac_dot) equals d/dt (J(Q) Q') along Q' at Q'' = 0, computed as a
    JVP of Q -> J(Q) Q' through MJX kinematics, and as the second derivative of the
    endpoint pose along Q' (a JVP of a JVP of the forward kinematics alone)."""
    b = free_space_bundle
    m = b.mjx_model
    template = loop.make_template(b, jnp.float64)

    def kin(qpos):
        d = mjx.com_pos(m, mjx.kinematics(m, template.replace(qpos=qpos)))
        return d

    def velocity(qpos, qvel):  # J(Q) Q'
        J, _ = endpoint_jacobians(b, mjx.com_vel(m, kin(qpos).replace(qvel=qvel)))
        return J @ qvel

    def pose(qpos):
        return last_link_endpoint(b, kin(qpos))

    @jax.jit
    @jax.vmap
    def references(qpos, qvel):
        by_jacobian = jax.jvp(lambda q: velocity(q, qvel), (qpos,), (qvel,))[1]
        by_pose = jax.jvp(lambda q: jax.jvp(pose, (q,), (qvel,))[1], (qpos,), (qvel,))[1]
        return by_jacobian, by_pose

    qpos, qvel = _random_states(b, N_STATES, seed=5)
    jdq = np.asarray(inputs_at(qpos, qvel).Jdot_qdot)
    by_jacobian, by_pose = map(np.asarray, references(qpos, qvel))
    scale = np.abs(jdq).max()
    assert scale > 1e-3  # the velocity-product term is not trivially zero here
    np.testing.assert_allclose(jdq, by_jacobian, rtol=0, atol=JDOT_RTOL * scale)
    np.testing.assert_allclose(jdq, by_pose, rtol=0, atol=JDOT_RTOL * scale)


# --------------------------------------------------------------------------------------
# The closed loop in free space: how closely the endpoint follows Eq. 5.


def _closed_loop(bundle):
    """A jitted free-space run: every step's (qpos, qvel) from the initial state with the
    arm joints turning at ARM_JOINT_RATE, the controller acting every step."""
    dtype = jnp.float64
    template = loop.make_template(bundle, dtype)
    lay = bundle.layout

    @jax.jit
    def run(gains):
        ic = TargetInitialState(vx=jnp.zeros((), dtype), vy=jnp.zeros((), dtype),
                                        rate=jnp.zeros((), dtype))
        state = loop.initial_state(bundle, ic, dtype)
        signs = jnp.where(jnp.arange(lay.arm_dofs.size) % 2 == 0, 1.0, -1.0)
        qvel = state.qvel.at[lay.arm_dofs.reshape(-1)].set(ARM_JOINT_RATE * signs)
        state = state.replace(qvel=qvel)

        def step(state, _):
            new, _ = loop.physics_step(bundle, template, gains, state, update_control=True)
            return new, (state.qpos, state.qvel, new.diverged)

        n_steps = int(round(CLOSED_LOOP_DURATION / bundle.scenario.simulation.dt))
        _, (qpos, qvel, diverged) = jax.lax.scan(step, state, None, length=n_steps)
        return qpos, qvel, diverged

    return run


def eq5_residual(bundle, inputs_at, gains, qpos, qvel):
    """Largest |M_i X''_ll + D_i e' + K_i e + A_el| over the run as a fraction of the
    largest of its four terms, per arm and per component (x, y, angle): (n_arms, 3).
    X''_ll is the forward difference of the endpoint velocity J_ll Q' between steps."""
    dt = bundle.scenario.simulation.dt
    u = inputs_at(qpos, qvel)
    xd = np.asarray(u.edot_ll)  # (T, n_arms, 3)
    xdd = (xd[1:] - xd[:-1]) / dt
    g = gains.impedance
    Mi = np.stack([g.m_T, g.m_T, g.m_R], -1)
    Di = np.stack([g.c_T, g.c_T, g.c_R], -1)
    Ki = np.stack([g.k_T, g.k_T, g.k_R], -1)
    terms = np.stack([Mi * xdd, Di * xd[:-1], Ki * np.asarray(u.e_ll)[:-1],
                      np.asarray(u.A_el)[:-1]])  # (4, T-1, n_arms, 3)
    residual = np.abs(terms.sum(0)).max(0)
    return residual / np.abs(terms).max(axis=(0, 1))


@pytest.fixture(scope="module")
def free_space_residuals(free_space_scenario, free_space_bundle, inputs_at):
    gains = make_gains(free_space_scenario, dtype=jnp.float64)
    out = {}
    for variant in ("paper", "reaction_aware"):
        s = free_space_scenario.replace(controller=dataclasses.replace(
            free_space_scenario.controller, variant=variant))
        b = free_space_bundle if variant == "paper" else build_model(s)
        qpos, qvel, diverged = jax.device_get(_closed_loop(b)(gains))
        assert not diverged.any()
        out[variant] = eq5_residual(free_space_bundle, inputs_at, gains, qpos, qvel)
    return out


def test_closed_loop_residual_of_eq5(free_space_residuals):
    """The paper's law leaves a residual of Eq. 5 (its minimum-norm Q''_des puts part of
    the endpoint motion on the base coordinates, which no arm torque realises); solving
    the arm torques through the full dynamics removes it, at least REACTION_AWARE_FACTOR
    times on each of x, y and the angle of both arms."""
    paper = free_space_residuals["paper"]
    aware = free_space_residuals["reaction_aware"]
    print("Eq. 5 residual, fraction of the largest term (rows: arms; x, y, angle)")
    print("paper:\n", np.array2string(paper, precision=5))
    print("reaction_aware:\n", np.array2string(aware, precision=6))
    assert np.all(paper > 1e-3)  # the paper's law measurably misses Eq. 5
    assert np.all(aware * REACTION_AWARE_FACTOR <= paper), paper / aware
