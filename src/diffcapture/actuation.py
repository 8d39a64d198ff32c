"""From the controller's command to what the actuators deliver: the exchange delay, the
saturation at each actuator's limit and a first-order lag (scenario.Actuators,
Controller.delay_steps, physics.Physics).

    command --(delay: a buffer of the last commands)--> demand
    demand  --(saturation at +-limit)-->               saturated
    saturated --(first-order lag, time constant tau)--> delivered (what MJX applies)

Two saturations: `clip` (the physical one, for sweeps and verdicts) and `smooth`, the
identity up to SMOOTH_KNEE of the limit and a tanh blend to the limit above it, which is
continuously differentiable, so gradients through a saturated actuator stay informative
(a hard clip's gradient is 0 there). Every function is pure jnp on one environment's
arrays; steps that a scenario does not use (no delay, no limit, no lag) are left out of
the traced program entirely, so the default step costs what it did without actuators.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SATURATIONS = ("clip", "smooth")
# Below this fraction of its limit the smooth saturation is exactly the identity.
SMOOTH_KNEE = 0.9


def hard_saturation(u: jax.Array, limits) -> jax.Array:
    """u clipped to [-limit, limit] (an inf limit leaves u unchanged)."""
    return jnp.clip(u, -limits, limits)


def smooth_saturation(u: jax.Array, limits) -> jax.Array:
    """Identity for |u| <= a = SMOOTH_KNEE * limit; above it
    sign(u) (a + (limit - a) tanh((|u| - a) / (limit - a))), which meets the identity
    with slope 1 at |u| = a and tends to the limit. Inf limits leave u unchanged."""
    limits = jnp.asarray(limits, u.dtype)
    finite = jnp.isfinite(limits)
    lim = jnp.where(finite, limits, 1.0)
    knee = SMOOTH_KNEE * lim
    width = lim - knee
    mag = jnp.abs(u)
    over = jnp.where(mag > knee, mag - knee, 0.0)
    soft = jnp.sign(u) * (knee + width * jnp.tanh(over / width))
    return jnp.where(finite & (mag > knee), soft, u)


def saturate(u: jax.Array, limits, kind: str) -> jax.Array:
    if kind == "smooth":
        return smooth_saturation(u, limits)
    return hard_saturation(u, limits)


def lag_factor(lag, dt: float, dtype):
    """alpha = 1 - exp(-dt / tau) of the exact zero-order-hold discretisation of
    tau y' = u - y; 1 (no lag) where tau = 0."""
    lag = jnp.asarray(lag, dtype)
    positive = lag > 0
    return jnp.where(positive, -jnp.expm1(-dt / jnp.where(positive, lag, 1.0)), 1.0)


def lagged(previous: jax.Array, target: jax.Array, lag, dt: float) -> jax.Array:
    """One step of the first-order lag from `previous` towards `target` (exactly target
    where there is no lag)."""
    alpha = lag_factor(lag, dt, target.dtype)
    return jnp.where(jnp.asarray(lag) > 0, previous + alpha * (target - previous), target)


def delayed(command: jax.Array, pending: jax.Array, delay):
    """(demand, new pending): with pending (D, nu) the last D commands, newest first,
    the demand is the command of `delay` steps ago (this step's when delay = 0)."""
    if pending.shape[0] == 0:
        return command, pending
    older = jnp.concatenate([command[None], pending])  # index j: j steps ago
    demand = jnp.take(older, jnp.asarray(delay), axis=0)
    return demand, older[:-1]


def static_flags(limits, lag, delay_buffer: int) -> dict[str, bool]:
    """Which stages a plant of Python constants needs (traced plants need them all)."""
    if isinstance(limits, jax.Array) or isinstance(lag, jax.Array):
        return {"limits": True, "lag": True, "delay": delay_buffer > 0}
    return {"limits": bool(np.any(np.isfinite(limits))), "lag": bool(np.any(lag > 0)),
            "delay": delay_buffer > 0}


def actuator_loads(demand: jax.Array, limits) -> jax.Array:
    """|demand| / limit per actuator (0 where unlimited): above 1, it is saturated."""
    limits = jnp.asarray(limits, demand.dtype)
    finite = jnp.isfinite(limits)
    return jnp.where(finite, jnp.abs(demand) / jnp.where(finite, limits, 1.0), 0.0)
