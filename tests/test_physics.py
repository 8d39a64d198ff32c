"""Physics as a batch axis (physics.py): a batch whose elements differ in their physical
parameters equals rollouts of models built one at a time from the matching scenarios,
new values of the same shapes reuse the compiled program, and the rollout's gradient with
respect to a physical parameter matches finite differences.

Float64 throughout (conftest). Horizon 0.12 s: the plates touch the target at about
0.04 s, so the impact, the contact law and the spring-dampers all act within it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_close
from diffcapture.conditions import TargetInitialState
from diffcapture.control import make_gains, stack_gains
from diffcapture.cost import cost_eq15
from diffcapture.mjcf import build_model
from diffcapture.physics import (default_physics, replace_physics,
                                 scenario_with_physics, stack_physics)
from diffcapture.rollout import Rollout, simulate
from diffcapture.scenario import Scenario

DURATION = 0.12  # s
CHUNK = 30  # steps per chunk: 60 steps in two chunks
# The batched element and the model built from its scenario do the same arithmetic from
# differently rounded inputs (a link's quaternion from cos/sin of a traced angle instead
# of MuJoCo's compiled one; the target's x from jnp instead of numpy; d^e with a traced
# exponent instead of a constant one): relative differences of a few eps = 2.2e-16 at
# t = 0, carried through 60 steps of contact dynamics. 1e-10 (the figure) leaves a
# factor of ~1e5 for that growth.
BATCH_VS_SCENARIO_RTOL = 1e-10
# Before contact (and for an element that never touches) the commands are rounding noise
# of sums of terms of order 1-100 in SI units: eps * 100 = 2e-14, summed over 60 steps.
# Values below 1e-12 (N, N m, m, s, ...) are compared at that absolute floor.
NOISE_FLOOR = 1e-12


def _varied(s: Scenario):
    """Three elements: the scenario's own physics and two with every field changed."""
    base = default_physics(s)
    one = replace_physics(
        base, target_mass=np.float64(2400.0), target_inertia=np.float64(7000.0),
        target_com=np.array([0.05, -0.08]), spring_stiffness=np.float64(2.5e4),
        spring_damping=np.float64(260.0),
        joint_angles=base.joint_angles + np.array([[0.05, -0.03, 0.02], [-0.04, 0.02, -0.01]]),
        mount_points=base.mount_points + np.array([[0.0, 0.03], [0.0, -0.02]]),
        hold_steps=np.int32(2), delay_steps=np.int32(1),
        contact_stiffness=np.float64(8e5), contact_exponent=np.float64(1.4),
        contact_damping=np.float64(1.5e3), contact_damping_depth=np.float64(2e-4),
        contact_friction=np.float64(0.2),
        actuator_limits=np.array([30.0, 30.0, 20.0] + [15.0] * 6),
        actuator_lag=np.array([0.004] * 3 + [0.002] * 6))
    two = replace_physics(
        base, target_mass=np.float64(3000.0), target_com=np.array([-0.1, 0.02]),
        joint_angles=base.joint_angles + np.array([[-0.02, 0.04, 0.0], [0.03, -0.01, 0.02]]),
        delay_steps=np.int32(3), contact_friction=np.float64(0.05),
        actuator_limits=np.array([50.0, 50.0, 40.0] + [25.0] * 6))
    return [base, one, two]


@pytest.fixture(scope="module")
def setup():
    s = Scenario()
    bundle = build_model(s)
    gains = stack_gains([make_gains(s)] * 3)
    ics = TargetInitialState.from_speed_rate([5.0, 7.5, 3.0], [1.0, 2.0, 0.5],
                                             [180.0, 175.0, 190.0])
    rollout = Rollout(bundle, duration=DURATION, chunk_steps=CHUNK)
    items = _varied(s)
    batch = rollout(gains, ics, physics=stack_physics(items))
    return s, bundle, gains, ics, rollout, items, batch


def _close(a, b, what):
    assert_close(a, b, what, BATCH_VS_SCENARIO_RTOL, NOISE_FLOOR)


def _same_rollout(batch, i, ref, j, what):
    for k, v in ref.accumulators.items():
        _close(batch.accumulators[k][i], v[j], f"{what} {k}")
    _close(batch.final_qpos[i], ref.final_qpos[j], f"{what} qpos")
    _close(batch.final_qvel[i], ref.final_qvel[j], f"{what} qvel")


@pytest.mark.parametrize("i", [1, 2])
def test_varied_element_equals_its_scenario_built_alone(setup, i):
    s, _, gains, ics, _, items, batch = setup
    ref_bundle = build_model(scenario_with_physics(s, items[i]))
    pick = lambda tree: jax.tree_util.tree_map(lambda x: x[i:i + 1], tree)  # noqa: E731
    ref = Rollout(ref_bundle, duration=DURATION, chunk_steps=CHUNK)(pick(gains), pick(ics))
    _same_rollout(batch, i, ref, 0, f"element {i}")
    # The elements really differ: the changed physics moved the result.
    assert not np.allclose(batch.accumulators["integral"][0], batch.accumulators["integral"][i])


def test_default_element_equals_the_scenario_path(setup):
    """The scenario's own physics as an element of the batch gives the numbers of the
    default path (physics=None), which reads the same values as constants."""
    _, _, gains, ics, rollout, _, batch = setup
    plain = rollout(gains, ics)
    _same_rollout(batch, 0, plain, 0, "element 0")


def test_new_values_reuse_the_compiled_program(setup):
    _, _, gains, ics, rollout, items, _ = setup
    n = rollout._chunk._cache_size()
    # New values everywhere, and delays rearranged under the same largest delay (which
    # sets the command buffer's length, a shape).
    moved = [replace_physics(p, target_mass=np.float64(p.target_mass) * 1.1,
                             contact_friction=np.float64(0.3), hold_steps=np.int32(1),
                             delay_steps=np.int32(d))
             for p, d in zip(items, (3, 0, 2))]
    rollout(gains, ics, physics=stack_physics(moved))
    assert rollout._chunk._cache_size() == n
    # a new largest delay within the same block of the command buffer: no new program
    moved = [replace_physics(p, delay_steps=np.int32(d)) for p, d in zip(items, (5, 0, 1))]
    rollout(gains, ics, physics=stack_physics(moved))
    assert rollout._chunk._cache_size() == n


def test_the_command_buffer_grows_in_blocks():
    from diffcapture.physics import DELAY_BUFFER_BLOCK, delay_buffer_length

    assert delay_buffer_length(0) == 0
    assert delay_buffer_length(1) == delay_buffer_length(DELAY_BUFFER_BLOCK) == DELAY_BUFFER_BLOCK
    assert delay_buffer_length(DELAY_BUFFER_BLOCK + 1) == 2 * DELAY_BUFFER_BLOCK


# Central differences of a smooth float64 function: truncation O(h^2 f''') and rounding
# O(eps f / h). With h a relative 1e-4 of the parameter both are below 1e-6 relative
# here; 1e-5 leaves a margin of ten.
FD_RELATIVE_STEP = 1e-4
FD_RTOL = 1e-5


PARAMETERS = ("target_mass", "contact_stiffness", "spring_damping")


def test_gradient_with_respect_to_physical_parameters(setup):
    """Forward mode (one JVP per parameter, vmapped: one compile) against central
    differences of the same compiled function."""
    s, bundle, _, _, _, _, _ = setup
    gains = make_gains(s)
    ic = TargetInitialState.from_scenario(s)
    base = jax.tree_util.tree_map(jnp.asarray, default_physics(s))
    x0 = jnp.asarray([float(base.target_mass), float(base.contact.stiffness),
                      float(base.spring_damping)])

    def J(x):
        physics = replace_physics(base, target_mass=x[0], contact_stiffness=x[1],
                                  spring_damping=x[2])
        acc, _ = simulate(bundle, gains, ic, duration=DURATION, chunk_steps=CHUNK,
                          physics=physics)
        return cost_eq15(acc, s, DURATION)[0]

    f = jax.jit(J)
    jvp = jax.jit(jax.vmap(lambda t: jax.jvp(J, (x0,), (t,))[1]))
    grad = np.asarray(jvp(jnp.eye(3)))
    for k, name in enumerate(PARAMETERS):
        h = FD_RELATIVE_STEP * float(x0[k])
        e = jnp.zeros(3).at[k].set(h)
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * h)
        assert math.isfinite(grad[k]) and grad[k] != 0.0, name
        np.testing.assert_allclose(grad[k], fd, rtol=FD_RTOL, err_msg=name)
