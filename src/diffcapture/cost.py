"""Eqs. 15-16: the cost function J that ranks gain sets.

    J = sum_i P_i term_i,  P_i = P_i1 * P_i2,

terms (Eq. 16): e_T = max |base COM displacement|, e_R = max |base attitude error|,
u_T = mean |u_Tx| + mean |u_Ty| (body-frame base forces), u_R = mean |u_Rz|, u_J = sum
over every joint of both arms of mean |u_J|, e_Tt = mean target speed, e_Rt = mean
|target rate|; means over the whole manoeuvre. P_i2 are the paper's relevance weights
(1, 10, 1, 1, 10, 1, 1). The paper does not give the non-dimensionalisation P_i1; here
P_i1 = 1 / reference_scale_i (CostWeights), so each weighted term is the ratio of the term
to its scale times its relevance.

Pure jnp on `Accumulators`: differentiable, usable under jit and vmap.
"""

from __future__ import annotations

import jax.numpy as jnp

from diffcapture.signals import SIGNAL_INDEX, Accumulators
from diffcapture.scenario import Scenario

COST_TERMS = ("e_T", "e_R", "u_T", "u_R", "u_J", "e_Tt", "e_Rt")


def cost_terms(acc: Accumulators, duration: float) -> jnp.ndarray:
    """The seven terms of Eq. 16 (..., 7), SI units (m, rad, N, N m, N m, m/s, rad/s)."""
    i = SIGNAL_INDEX
    mean = acc.integral / duration
    return jnp.stack([
        acc.peak[..., i["base_displacement"]],
        acc.peak[..., i["base_attitude"]],
        mean[..., i["u_T_x"]] + mean[..., i["u_T_y"]],
        mean[..., i["u_R"]],
        mean[..., i["u_J"]],
        mean[..., i["target_speed"]],
        mean[..., i["target_rate"]],
    ], axis=-1)


def cost_weights(scenario: Scenario) -> jnp.ndarray:
    """P_i = P_i1 P_i2 with P_i1 = 1 / reference_scale_i (Eq. 15)."""
    c = scenario.cost
    return jnp.asarray(c.relevance) / jnp.asarray(c.reference_scales)


def cost_eq15(acc: Accumulators, scenario: Scenario, duration: float):
    """(J, terms): Eq. 15's J (...,) and the raw Eq. 16 terms (..., 7)."""
    terms = cost_terms(acc, duration)
    weights = cost_weights(scenario).astype(terms.dtype)
    return jnp.sum(weights * terms, axis=-1), terms
