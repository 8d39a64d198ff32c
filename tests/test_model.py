"""The model: MJX against C MuJoCo on the exported MJCF, and the project's own step
(loop.physics_step: position and velocity stages, contact, actuation, acceleration,
Euler) against mjx.step.

All in float64 over N_STEPS = 300 steps (0.3 s) from random initial velocities on every
coordinate (base, joints, plate slides, target), so the plates' spring-dampers, the
Coriolis terms and the implicit damping of MuJoCo's Euler integrator all act. Agreement
is required to TRAJ_ATOL (m, rad, m/s, rad/s) at every step; the measured difference is
at rounding level (about 1e-15).

The penalty contact law disables MuJoCo's own contacts, so these checks use a target far
from the plates (see conftest.FREE_SPACE_GAP) for the physics_step comparison, where the
penalty force is zero.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from diffcapture import cli
from diffcapture import step as loop
from diffcapture.conditions import TargetInitialState
from diffcapture.control import make_gains
from diffcapture.mjcf import build_model
from diffcapture.scenario import Contact, Scenario

N_STEPS = 300
TRAJ_ATOL = 1e-10


def _random_case(bundle, seed: int, controlled: bool, applied: bool):
    """Initial qvel on every dof, and fixed ctrl / qfrc_applied (or zeros)."""
    rng = np.random.default_rng(seed)
    m = bundle.mj_model
    qvel0 = rng.uniform(-0.3, 0.3, m.nv)
    lay = bundle.layout
    qvel0[lay.target_dofs] = [-0.05, 0.02, math.radians(1.0)]
    qvel0[lay.plate_dofs] = [0.05, -0.08]
    ctrl = rng.uniform(-20.0, 20.0, m.nu) if controlled else np.zeros(m.nu)
    qfrc = rng.uniform(-5.0, 5.0, m.nv) if applied else np.zeros(m.nv)
    return qvel0, ctrl, qfrc


def _c_mujoco_trajectory(m: mujoco.MjModel, qvel0, ctrl, qfrc, n_steps: int):
    d = mujoco.MjData(m)
    d.qvel[:] = qvel0
    d.ctrl[:] = ctrl
    d.qfrc_applied[:] = qfrc
    qpos, qvel = [], []
    for _ in range(n_steps):
        mujoco.mj_step(m, d)
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
    return np.array(qpos), np.array(qvel)


@pytest.fixture(scope="module")
def exported_model(free_space_bundle, tmp_path_factory):
    """The free-space scenario written by `diffcapture export-mjcf` and read back by plain
    MuJoCo from the file."""
    path = tmp_path_factory.mktemp("mjcf") / "free_space.xml"
    gap = free_space_bundle.scenario.target.initial_gap
    assert cli.main(["export-mjcf", str(path), "--set", f"target.initial_gap={gap}"]) == 0
    assert path.read_text() == free_space_bundle.xml
    return mujoco.MjModel.from_xml_path(str(path))


@pytest.fixture(scope="module")
def trajectories(free_space_bundle):
    """One compiled function: mjx.step and loop.physics_step, N_STEPS each, from the
    same initial velocities. Returns f(qvel0, ctrl, qfrc) -> dict of numpy trajectories;
    physics_step holds `ctrl` (no controller update) and never sees qfrc."""
    b = free_space_bundle
    mx = b.mjx_model
    dtype = jnp.float64
    template = loop.make_template(b, dtype)
    gains = make_gains(b.scenario, dtype=dtype)
    ic = TargetInitialState.from_scenario(b.scenario, dtype)

    @jax.jit
    def run(qvel0, ctrl, qfrc):
        d = mjx.make_data(mx).replace(qvel=qvel0, ctrl=ctrl, qfrc_applied=qfrc)

        def mjx_step(d, _):
            d = mjx.step(mx, d)
            return d, (d.qpos, d.qvel)

        _, (q_mjx, v_mjx) = jax.lax.scan(mjx_step, d, None, length=N_STEPS)
        state = loop.initial_state(b, ic, dtype).replace(qvel=qvel0, ctrl=ctrl)

        def own_step(state, _):
            state, sig = loop.physics_step(b, template, gains, state, update_control=False)
            return state, (state.qpos, state.qvel, sig, state.diverged)

        _, (q_own, v_own, sig, diverged) = jax.lax.scan(own_step, state, None,
                                                        length=N_STEPS)
        return dict(q_mjx=q_mjx, v_mjx=v_mjx, q_own=q_own, v_own=v_own, sig=sig,
                    diverged=diverged)

    return lambda *args: jax.device_get(run(*args))


CASES = {  # name: (seed, fixed ctrl, fixed qfrc_applied)
    "uncontrolled": (0, False, False),
    "fixed ctrl": (1, True, False),
    "fixed ctrl and qfrc_applied": (2, True, True),
}


@pytest.mark.parametrize("case", list(CASES))
def test_mjx_matches_c_mujoco(case, exported_model, free_space_bundle, trajectories):
    qvel0, ctrl, qfrc = _random_case(free_space_bundle, *CASES[case])
    out = trajectories(qvel0, ctrl, qfrc)
    q_c, v_c = _c_mujoco_trajectory(exported_model, qvel0, ctrl, qfrc, N_STEPS)
    assert out["q_mjx"].dtype == np.float64
    # The motion is not trivial: every coordinate moves, the plates oscillate.
    assert np.all(np.ptp(q_c, axis=0) > 1e-5)
    np.testing.assert_allclose(out["q_mjx"], q_c, rtol=0, atol=TRAJ_ATOL)
    np.testing.assert_allclose(out["v_mjx"], v_c, rtol=0, atol=TRAJ_ATOL)


@pytest.mark.parametrize("case", ["uncontrolled", "fixed ctrl"])
def test_physics_step_matches_mjx_step(case, free_space_bundle, trajectories):
    """Without contact and with the controller's output held, the project's staged step
    is mjx.step."""
    qvel0, ctrl, qfrc = _random_case(free_space_bundle, *CASES[case])
    out = trajectories(qvel0, ctrl, qfrc)
    lay_n = free_space_bundle.scenario.arms.n_arms
    sig = out["sig"]
    assert np.all(sig[:, :lay_n] == 0.0)  # no penalty contact force anywhere
    assert np.all(sig[:, lay_n:2 * lay_n] > 1.0)  # the target stays metres away
    assert not out["diverged"].any()
    np.testing.assert_allclose(out["q_own"], out["q_mjx"], rtol=0, atol=TRAJ_ATOL)
    np.testing.assert_allclose(out["v_own"], out["v_mjx"], rtol=0, atol=TRAJ_ATOL)


def test_mjx_contact_law_model_loads_in_c_mujoco(tmp_path):
    """The "mjx" law exports explicit plate-target pairs that plain MuJoCo simulates."""
    s = Scenario().replace(contact=Contact(law="mjx"))
    path = tmp_path / "mjx_law.xml"
    assert cli.main(["export-mjcf", str(path), "--set", 'contact.law="mjx"']) == 0
    m = mujoco.MjModel.from_xml_path(str(path))
    b = build_model(s)
    assert m.npair == 2 and m.nv == 14
    target_geom = b.layout.target_geom
    assert sorted(m.pair_geom1.tolist()) == sorted(b.layout.plate_geoms.tolist())
    assert np.all(m.pair_geom2 == target_geom)
    assert m.opt.iterations == s.contact.solver_iterations


def test_mjx_contact_law_impact_is_physical_in_c_mujoco():
    """Plain MuJoCo on the "mjx"-law model (frictionless pairs, condim 1): the impact
    slows the target and nothing is thrown. Fast stand-in for the slow MJX check below.

    Uncontrolled arms, 0.4 s (200 steps at 2 ms), with 5 solver iterations (C MuJoCo's
    Newton solver at a single iteration throws the 0.35 kg plate at tens of m/s; from 5
    on the result no longer changes): the target keeps moving towards the SMS but slower
    than 5 cm/s, and no coordinate exceeds 1 m/s or rad/s (a degenerate friction pyramid
    once threw the target itself to 3.4 m/s).
    """
    b = build_model(Scenario().replace(contact=Contact(law="mjx", solver_iterations=5)))
    m = b.mj_model
    assert m.pair_dim.tolist() == [1, 1]
    d = mujoco.MjData(m)
    d.qvel[b.layout.target_dofs] = [-0.05, 0.0, math.radians(1.0)]
    touched = False
    for _ in range(200):
        mujoco.mj_step(m, d)
        touched |= d.ncon > 0
        assert np.max(np.abs(d.qvel)) < 1.0
    assert touched
    assert -0.05 < d.qvel[b.layout.target_dofs[0]] < -0.01


def _mjx_law_vs_converged_c(n_steps: int):
    """Target velocity after n_steps of the nominal case: MJX with the configured solver
    iterations, and C MuJoCo with 50 (converged) on the same pairs."""
    s = Scenario().replace(contact=Contact(law="mjx"))
    b = build_model(s)
    ref = build_model(s.replace(contact=Contact(law="mjx", solver_iterations=50))).mj_model
    qvel0 = np.zeros(b.nv)
    qvel0[b.layout.target_dofs] = [-0.05, 0.0, math.radians(1.0)]

    @jax.jit
    def run(qvel0):
        d = mjx.make_data(b.mjx_model).replace(qvel=qvel0)
        d = jax.lax.fori_loop(0, n_steps, lambda _, d: mjx.step(b.mjx_model, d), d)
        return d.qvel

    v_mjx = np.asarray(run(qvel0))
    _, v_c = _c_mujoco_trajectory(ref, qvel0, np.zeros(ref.nu), np.zeros(ref.nv), n_steps)
    return b, v_mjx, v_c[-1]


# Target velocity after the first impact against converged C MuJoCo, as a fraction of the
# initial value (5 cm/s, 1 deg/s). Measured at solref 0.02 s, dt = 2 ms, 1 iteration:
# vx -4.51 vs -4.65 cm/s (3 % of 5 cm/s), rate 1.77e-2 vs 1.65e-2 rad/s (7 % of 1 deg/s).
MJX_LAW_RTOL = 0.1


@pytest.mark.slow  # a compile of MJX's collision and solver (a minute on 2 cores)
def test_mjx_contact_law_matches_converged_c_mujoco():
    """MJX's contact with the configured (few) solver iterations against C MuJoCo with 50,
    through the first impact. With solref 0.005 s (and dt = 1 ms) this failed: the target
    left at 1.7 cm/s instead of 4.7 cm/s, and C MuJoCo itself at 1 iteration threw a plate
    to 470 m/s."""
    b, v_mjx, v_c = _mjx_law_vs_converged_c(200)
    assert np.all(np.isfinite(v_mjx))
    td = b.layout.target_dofs
    print("target velocity after 200 steps, MJX:", v_mjx[td], "C MuJoCo (50 it.):", v_c[td])
    scale = np.array([0.05, 0.05, math.radians(1.0)])
    assert np.all(np.abs(v_mjx[td] - v_c[td]) <= MJX_LAW_RTOL * scale)
