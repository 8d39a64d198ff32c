"""The numpy + C MuJoCo baseline of benchmarks/ computes what the JAX code computes.

The throughput benchmark compares MJX against a numpy controller stepped by C MuJoCo; the
comparison is fair only if both evaluate the same control law and contact law. For random
states (some with the plates pressed into the target) the numpy ctrl and xfrc_applied
must equal the JAX ones to rounding (float64).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from diffcapture import contact as contact_law
from diffcapture.control import control_inputs, controls, make_gains

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import numpy_baseline as nb  # noqa: E402

N_STATES = 4
RTOL = 1e-9  # relative to the largest |ctrl| or |xfrc| of each state


def _random_states(bundle, rng):
    """Small random poses and velocities; the target pushed 1-4 mm towards the plates so
    that corners penetrate and the contact law is exercised."""
    lay, m = bundle.layout, bundle.mj_model
    qpos = rng.normal(0.0, 0.01, (N_STATES, m.nq))
    qvel = rng.normal(0.0, 0.05, (N_STATES, m.nv))
    qpos[:, lay.plate_dofs] = rng.normal(0.0, 0.002, (N_STATES, len(lay.plate_dofs)))
    qpos[:, lay.target_dofs[0]] = -rng.uniform(0.003, 0.006, N_STATES)
    qpos[:, lay.target_dofs[2]] = rng.normal(0.0, 0.001, N_STATES)
    return qpos, qvel


@pytest.fixture(scope="module")
def jax_ctrl_and_xfrc(bundle):
    gains = make_gains(bundle.scenario)
    template = mjx.make_data(bundle.mjx_model)

    def one(qpos, qvel):
        d = template.replace(qpos=qpos, qvel=qvel)
        d = mjx.fwd_velocity(bundle.mjx_model, mjx.fwd_position(bundle.mjx_model, d))
        xfrc, plate_forces, _ = contact_law.penalty_contact(bundle, d)
        return controls(gains, control_inputs(bundle, d), bundle), xfrc, plate_forces

    return jax.jit(jax.vmap(one))


def test_numpy_baseline_matches_jax_controller_and_contact(bundle, jax_ctrl_and_xfrc):
    qpos, qvel = _random_states(bundle, np.random.default_rng(7))
    ctrl_j, xfrc_j, forces_j = map(np.asarray, jax_ctrl_and_xfrc(jnp.asarray(qpos),
                                                                 jnp.asarray(qvel)))
    nm = nb.NumpyModel(scenario=bundle.scenario, model=bundle.mj_model, layout=bundle.layout)
    ws = nb.Workspace(nm)
    gains = nb.scenario_gains(bundle.scenario)
    d = mujoco.MjData(bundle.mj_model)
    in_contact = 0
    for i in range(N_STATES):
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_step1(bundle.mj_model, d)
        xfrc, forces, _ = nb.penalty_contact_numpy(nm, d, ws)
        ctrl = nb.paper_controls_numpy(nm, d, gains, ws)
        np.testing.assert_allclose(ctrl, ctrl_j[i], rtol=0,
                                   atol=RTOL * np.abs(ctrl_j[i]).max())
        np.testing.assert_allclose(xfrc, xfrc_j[i], rtol=0,
                                   atol=RTOL * max(np.abs(xfrc_j[i]).max(), 1.0))
        in_contact += int(np.abs(forces).max() > 1.0)
    # The check covers the contact law only if some states are in contact.
    assert in_contact >= 2, in_contact
