"""Actuators (actuation.py): saturation, lag and delay against hand-computed cases, the
smooth saturation's gradient against finite differences, and requirement 6 in a short
rollout whose limits bind."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffcapture import actuation
from diffcapture.conditions import TargetInitialState
from diffcapture.control import make_gains, stack_gains
from diffcapture.evaluation import evaluate
from diffcapture.mjcf import build_model
from diffcapture.rollout import Rollout
from diffcapture.scenario import Actuators, Scenario
from diffcapture.signals import load_slice

EXACT = 4 * np.finfo(np.float64).eps  # a handful of float64 operations


def test_hard_saturation_clips_at_each_limit():
    u = jnp.array([-150.0, 50.0, 120.0, 3.0])
    limits = np.array([100.0, 100.0, 100.0, np.inf])
    np.testing.assert_array_equal(actuation.hard_saturation(u, limits),
                                  [-100.0, 50.0, 100.0, 3.0])


def test_smooth_saturation_is_the_identity_below_the_knee_and_bounded_above():
    limit = 100.0
    knee = actuation.SMOOTH_KNEE * limit
    u = jnp.array([0.0, -50.0, knee, 95.0, 200.0, -1e6])
    out = np.asarray(actuation.smooth_saturation(u, np.full(6, limit)))
    np.testing.assert_array_equal(out[:3], [0.0, -50.0, knee])
    # Hand value: knee + (L - knee) tanh((|u| - knee) / (L - knee)).
    np.testing.assert_allclose(out[3], knee + 10.0 * math.tanh(5.0 / 10.0), rtol=EXACT)
    assert knee < out[4] <= limit and -limit <= out[5] < -knee


# Central differences of tanh on a scale of 10 (the knee's width) with h = 1e-5: the
# truncation error h^2 f''' / 6 is below 1e-12 (1e-7 relative is ample) and the rounding
# error eps * |f| / h is about 2e-9 for |f| ~ 100, allowed ten times over as an absolute
# floor (it dominates where the slope has fallen to 1e-3, deep in the saturation).
FD_STEP, FD_RTOL = 1e-5, 1e-7
FD_ATOL = 10 * np.finfo(np.float64).eps * 100.0 / FD_STEP


@pytest.mark.parametrize("u0", [50.0, 92.0, 99.0, 130.0, -97.0])
def test_smooth_saturation_gradient_matches_finite_differences(u0):
    limits = np.array([100.0])

    def f(x):
        return actuation.smooth_saturation(x[None], limits)[0]

    grad = float(jax.grad(f)(jnp.asarray(u0)))
    fd = (float(f(jnp.asarray(u0 + FD_STEP))) - float(f(jnp.asarray(u0 - FD_STEP)))) \
        / (2 * FD_STEP)
    assert 0.0 < grad <= 1.0
    np.testing.assert_allclose(grad, fd, rtol=FD_RTOL, atol=FD_ATOL)


def test_first_order_lag_matches_the_exact_step_response():
    """tau y' = u - y from y = 0 under a unit step: after n steps of dt, the exact
    zero-order-hold discretisation gives y = 1 - exp(-n dt / tau)."""
    tau, dt, n = 0.01, 0.002, 7
    y = jnp.zeros(1)
    for _ in range(n):
        y = actuation.lagged(y, jnp.ones(1), np.array([tau]), dt)
    np.testing.assert_allclose(float(y[0]), 1 - math.exp(-n * dt / tau), rtol=1e-14)
    same = actuation.lagged(jnp.array([5.0]), jnp.array([2.0]), np.array([0.0]), dt)
    assert float(same[0]) == 2.0  # no lag: the target itself, exactly


def test_delay_hands_out_the_command_of_d_steps_ago():
    pending = jnp.zeros((3, 1))
    out = []
    for k in range(6):
        demand, pending = actuation.delayed(jnp.array([float(k + 1)]), pending, 2)
        out.append(float(demand[0]))
    assert out == [0.0, 0.0, 1.0, 2.0, 3.0, 4.0]


@pytest.fixture(scope="module")
def tight_rollout():
    """0.2 s of the nominal capture with limits far below its impact demands."""
    s = Scenario()
    s = s.replace(actuators=Actuators(limits=True, base_force_limit=5.0,
                                      base_torque_limit=5.0, joint_torque_limit=5.0))
    bundle = build_model(s)
    gains = stack_gains([make_gains(s)])
    ic = jax.tree_util.tree_map(lambda x: x[None], TargetInitialState.from_scenario(s))
    result = Rollout(bundle, duration=0.2, chunk_steps=50, log=True)(gains, ic)
    return s, result


def test_binding_limits_fail_requirement_6_and_are_recorded(tight_rollout):
    s, result = tight_rollout
    ev = evaluate(result, s)
    loads = result.accumulators["peak"][0, load_slice(s)]
    assert loads.max() > 1.0
    np.testing.assert_allclose(ev.margins["actuators"][0], 1.0 - loads.max(), rtol=EXACT)
    assert not ev.met["actuators"][0] and not ev.passed[0]
    saturated = result.accumulators["time_over"][0, load_slice(s)]
    assert saturated.max() > 0
    # What the actuators delivered never left the limits, though more was demanded.
    delivered = np.abs(result.log["ctrl"][0])
    assert delivered.max() <= 5.0 + 1e-12


def test_requirement_6_can_be_switched_off(tight_rollout):
    s, result = tight_rollout
    s_off = s.replace(requirements=s.requirements.__class__(judge_actuators=False))
    ev = evaluate(result, s_off)
    assert ev.met["actuators"][0] and np.isposinf(ev.margins["actuators"][0])
