"""Gradients through the rollout: reverse mode through rollout.simulate (contact, the
Impedance+PD law, MJX dynamics) matches central finite differences, with respect to each
of the ten gains, over a short horizon that includes the first impact.

The scalar is a sum of time integrals from the accumulators (base displacement and
attitude, target speed, base forces and torque, joint torques, contact forces), each
divided by its value for the default gains, plus the final target speed: every gain
moves some part of it within conftest.SHORT_DURATION. Gains are varied in log space
(theta = log g, the same value for both arms), so each component is g dL/dg.

Tolerance: |grad - fd| <= FD_RTOL |fd| + FD_ATOL max|fd|. The Hertz-like contact force
k d^1.5 is continuously differentiable but its curvature is unbounded at first touch, so
central differences converge to the derivative only like FD_STEP^0.5, not FD_STEP^2
(measured: the difference to the reverse-mode value shrinks about 4x per decade of
step, from 2e-4 at a step of 1e-2 to 5e-6 at 1e-6, relative). FD_STEP = 1e-6 keeps that
error near 1e-5 while the rounding error, about 1e-16 / FD_STEP, stays near 1e-10.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SHORT_CHUNK_STEPS, SHORT_DURATION
from diffcapture.control import BASE_PD_FIELDS, IMPEDANCE_FIELDS, BasePDGains, Gains, \
    ImpedanceGains
from diffcapture.conditions import TargetInitialState
from diffcapture.rollout import simulate
from diffcapture.signals import SIGNAL_INDEX

GAIN_NAMES = IMPEDANCE_FIELDS + BASE_PD_FIELDS  # the ten gains
FD_STEP = 1e-6
FD_RTOL = 1e-4
FD_ATOL = 1e-6
CHECKPOINT_RTOL = 1e-10  # checkpointed against plain reverse mode: the same arithmetic

INTEGRALS = ("base_displacement", "base_attitude", "target_speed", "u_T_x", "u_T_y", "u_R",
             "u_J", "contact_force_arm1", "contact_force_arm2")


def gains_from_log(theta: jax.Array, n_arms: int) -> Gains:
    g = jnp.exp(theta)
    imp = {k: jnp.broadcast_to(g[i], (n_arms,)) for i, k in enumerate(IMPEDANCE_FIELDS)}
    pd = {k: g[len(IMPEDANCE_FIELDS) + i] for i, k in enumerate(BASE_PD_FIELDS)}
    return Gains(impedance=ImpedanceGains(**imp), base_pd=BasePDGains(**pd))


def scalar_of(acc, scales):
    idx = jnp.array([SIGNAL_INDEX[n] for n in INTEGRALS])
    speed = acc.final[SIGNAL_INDEX["target_speed"]]
    return jnp.sum(acc.integral[idx] / scales[:-1]) + speed / scales[-1]


def _nominal_theta(scenario):
    values = [getattr(scenario.impedance, k) for k in IMPEDANCE_FIELDS]
    values += [getattr(scenario.base_pd, k) for k in BASE_PD_FIELDS]
    return jnp.log(jnp.asarray(values, jnp.float64))


@pytest.fixture(scope="module")
def problem(scenario, bundle, simulate_short):
    """The loss at theta via the shared forward function, and its scales."""
    n_arms = scenario.arms.n_arms
    ic = TargetInitialState.from_scenario(scenario, jnp.float64)
    theta0 = _nominal_theta(scenario)
    acc, _ = simulate_short(gains_from_log(theta0, n_arms), ic)
    idx = [SIGNAL_INDEX[n] for n in INTEGRALS]
    scales = jnp.asarray(np.append(np.asarray(acc.integral)[idx],
                                   float(acc.final[SIGNAL_INDEX["target_speed"]])))
    assert np.all(np.asarray(acc.first_contact) > 0)  # the impact is inside the horizon
    assert np.all(scales > 0)

    def loss_forward(theta):
        acc, _ = simulate_short(gains_from_log(theta, n_arms), ic)
        return float(scalar_of(acc, scales))

    def loss(theta, checkpoint):
        acc, _ = simulate(bundle, gains_from_log(theta, n_arms), ic, duration=SHORT_DURATION,
                          chunk_steps=SHORT_CHUNK_STEPS, checkpoint=checkpoint)
        return scalar_of(acc, scales)

    return dict(theta0=theta0, loss_forward=loss_forward, loss=loss)


@pytest.fixture(scope="module")
def gradient(problem):
    grad = jax.jit(jax.value_and_grad(functools.partial(problem["loss"], checkpoint=True)))
    value, g = grad(problem["theta0"])
    return float(value), np.asarray(g)


def test_gradient_matches_central_differences(problem, gradient):
    value, g = gradient
    theta0 = np.asarray(problem["theta0"])
    f = problem["loss_forward"]
    assert abs(value - f(theta0)) <= 1e-12 * abs(value)
    fd = np.empty(len(GAIN_NAMES))
    for i in range(len(GAIN_NAMES)):
        e = np.zeros_like(theta0)
        e[i] = FD_STEP
        fd[i] = (f(theta0 + e) - f(theta0 - e)) / (2 * FD_STEP)
    print("gain, d loss / d log gain (reverse mode), central difference")
    for name, a, b in zip(GAIN_NAMES, g, fd):
        print(f"  {name:5s} {a: .10e} {b: .10e}")
    assert np.all(np.isfinite(g))
    assert np.all(np.abs(fd) > 0)  # every gain moves the scalar
    err = np.abs(g - fd)
    assert np.all(err <= FD_RTOL * np.abs(fd) + FD_ATOL * np.abs(fd).max()), err / np.abs(fd)


@pytest.mark.slow  # a second reverse-mode compile (minutes on 2 cores); the FD check above
def test_checkpointed_and_plain_gradients_agree(problem, gradient):  # stays in the default run
    plain = jax.jit(jax.grad(functools.partial(problem["loss"], checkpoint=False)))
    g_plain = np.asarray(plain(problem["theta0"]))
    np.testing.assert_allclose(gradient[1], g_plain, rtol=CHECKPOINT_RTOL,
                               atol=CHECKPOINT_RTOL * np.abs(g_plain).max())
