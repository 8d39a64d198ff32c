"""The tuning objective and one optimiser step: Eq. 15's J plus smooth requirement
penalties, differentiated through the whole capture by reverse or forward mode.

What is optimised: the six Impedance Control gains of Eq. 4 (m_T, c_T, k_T, m_R, c_R,
k_R; one set for both arms, or one per arm) and optionally the four base PD gains of
Eq. 8, as their logarithms, so that every gain stays positive and a step changes each gain
by a similar relative amount whatever its magnitude (m_T ~ 10, c_R ~ 5000).

The objective of one gain set on one target initial state is

    loss = J + P,   J = Eq. 15 (`cost.cost_eq15`), exact,
    P = w * sum_r max(delta - margin_r, 0)^2 + w_hold * [hold violated] * S_hold,

with margin_r the signed Section 4.1 margins of `requirements.requirement_margins`
(fractions of their thresholds), so P is zero once every requirement passes with a
relative safety margin delta, and grows smoothly with the violation. J's own max() terms
(e_T, e_R) have a useful gradient (that of the signal at its argmax) and are used exactly.
The hold requirement (5) is judged from the last instant a threshold was exceeded, which
is piecewise constant in the gains (its gradient is zero), so while it is violated the
smooth surrogate S_hold, the time mean of the accumulated squared relative excess of the
contact forces, the target speed and the target rate over their thresholds
(`Accumulators.excess`), stands in for it: it falls as the target is slowed sooner and
the contact forces settle below 1 N sooner. Robust mode aggregates the loss over a set of
target initial states: their mean, or their CVaR at level alpha (`cvar`: the mean of the
worst alpha fraction, alpha = 1 being the mean), which tunes for the hardest part of the
capture envelope rather than its average.

Truncated gradients (`differentiated_s`): the first T_d seconds are simulated with the
gains' tangents, the rest with the state and the gains under `jax.lax.stop_gradient`, so
the later chunks carry only the accumulators' (cheap) tangent and, in forward mode, run
once for every direction. The loss is unchanged; its gradient keeps the effect of the gains
on the accumulated signals up to T_d only (benchmarks/robust_tuning.py measures whether it
still points downhill).

Gradients come from `rollout.simulate(..., checkpoint=True)`: a scan over
`jax.checkpoint`-ed chunks, so reverse mode stores one state per chunk and recomputes
inside it. Many starts run as one vmapped batch (multi-start); a start whose loss or
gradient turns non-finite, or whose rollout diverges, stops with a message and keeps its
best finite iterate, while the others go on (updates are masked per start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from diffcapture.conditions import TargetInitialState
from diffcapture.control import (BASE_PD_FIELDS, IMPEDANCE_FIELDS, BasePDGains, Gains,
                                 ImpedanceGains)
from diffcapture.cost import cost_eq15
from diffcapture.mjcf import ModelBundle
from diffcapture.requirements import REQUIREMENTS, requirement_margins
from diffcapture.rollout import chunk_runner, simulate
from diffcapture.scenario import Scenario
from diffcapture.signals import SIGNAL_INDEX
from diffcapture.errors import ScenarioError
from diffcapture.tune_options import FORWARD_PRIMALS, TuneOptions

# Signals whose accumulated excess stands in for the hold requirement (conditions 1, 4).
_HOLD_SIGNALS = np.array([SIGNAL_INDEX["contact_force_arm1"], SIGNAL_INDEX["contact_force_arm2"],
                          SIGNAL_INDEX["target_speed"], SIGNAL_INDEX["target_rate"]])
_HOLD = REQUIREMENTS.index("hold")


@dataclass(frozen=True)
class GainSpace:
    """Which gains are tuned and how they map to the log-space parameters.

    params = {"log_impedance": (..., 6) shared or (..., n_arms, 6) per arm, in the order
    of IMPEDANCE_FIELDS, and "log_base_pd": (..., 4) in the order of BASE_PD_FIELDS when
    the base PD gains are tuned}. Gains that are not tuned come from the start.
    """

    n_arms: int
    per_arm: bool = False
    tune_base_pd: bool = False

    @property
    def names(self) -> tuple[str, ...]:
        """Flat parameter names, in the order of `flatten`."""
        if self.per_arm:
            imp = tuple(f"{f}_arm{k + 1}" for k in range(self.n_arms) for f in IMPEDANCE_FIELDS)
        else:
            imp = IMPEDANCE_FIELDS
        return imp + (BASE_PD_FIELDS if self.tune_base_pd else ())

    def encode(self, gains: Gains) -> dict[str, np.ndarray]:
        """Log-space parameters of gain sets with any leading batch shape (host side).

        Raises ScenarioError naming a tuned gain that is not > 0, or, for a shared set,
        an impedance gain that differs between the arms.
        """
        imp = np.stack([np.asarray(getattr(gains.impedance, f), float)
                        for f in IMPEDANCE_FIELDS], -1)  # (..., n_arms, 6)
        for j, f in enumerate(IMPEDANCE_FIELDS):
            bad = ~(imp[..., j] > 0) | ~np.isfinite(imp[..., j])
            if bad.any():
                raise ScenarioError(
                    f"start gain impedance.{f} = {imp[..., j][bad].flat[0]!r} is out of "
                    "range: allowed a finite number > 0 (gains are tuned in log space)")
        if not self.per_arm:
            if not np.allclose(imp, imp[..., :1, :], rtol=1e-12, atol=0):
                raise ScenarioError("start impedance gains differ between the arms: use "
                                    "per-arm tuning or give one set for both arms")
            imp = imp[..., 0, :]
        params = {"log_impedance": np.log(imp)}
        if self.tune_base_pd:
            pd = np.stack([np.asarray(getattr(gains.base_pd, f), float)
                           for f in BASE_PD_FIELDS], -1)
            for j, f in enumerate(BASE_PD_FIELDS):
                bad = ~(pd[..., j] > 0) | ~np.isfinite(pd[..., j])
                if bad.any():
                    raise ScenarioError(
                        f"start gain base_pd.{f} = {pd[..., j][bad].flat[0]!r} is out of "
                        "range: allowed a finite number > 0 (tuned in log space)")
            params["log_base_pd"] = np.log(pd)
        return params

    def decode(self, params: dict, fixed: Gains) -> Gains:
        """The Gains of one start (pure jnp): tuned fields from params, the rest from
        `fixed`."""
        imp = jnp.exp(params["log_impedance"])
        if self.per_arm:
            fields = {f: imp[:, j] for j, f in enumerate(IMPEDANCE_FIELDS)}
        else:
            fields = {f: jnp.broadcast_to(imp[j], (self.n_arms,))
                      for j, f in enumerate(IMPEDANCE_FIELDS)}
        base_pd = fixed.base_pd
        if self.tune_base_pd:
            pd = jnp.exp(params["log_base_pd"])
            base_pd = BasePDGains(**{f: pd[j] for j, f in enumerate(BASE_PD_FIELDS)})
        return Gains(impedance=ImpedanceGains(**fields), base_pd=base_pd)

    def flatten(self, tree: dict) -> np.ndarray:
        """(..., P) from params or gradients with leading batch shape `batch`."""
        imp = np.asarray(tree["log_impedance"])
        lead = imp.shape[:-2] if self.per_arm else imp.shape[:-1]
        parts = [imp.reshape(lead + (-1,))]
        if self.tune_base_pd:
            parts.append(np.asarray(tree["log_base_pd"]))
        return np.concatenate(parts, -1)

    def unflatten(self, flat) -> dict:
        """params (one start) from a flat (P,) vector in the order of `names`: numpy on
        the host, or a traced jax array inside vmap/jit (slicing only)."""
        n_imp = 6 * (self.n_arms if self.per_arm else 1)
        imp = flat[:n_imp]
        params = {"log_impedance": imp.reshape(self.n_arms, 6) if self.per_arm else imp}
        if self.tune_base_pd:
            params["log_base_pd"] = flat[n_imp:]
        return params


def cvar(values: jax.Array, alpha: float) -> jax.Array:
    """Conditional value at risk of the last axis: the mean of its worst (largest) alpha
    fraction, a fractional last element weighted by what remains (alpha * N need not be
    whole); alpha = 1 gives the mean, alpha -> 0 the maximum. Differentiable (a sort)."""
    if not 0 < alpha <= 1:
        raise ScenarioError(f"cvar alpha = {alpha!r}: allowed 0 < alpha <= 1")
    n = values.shape[-1]
    worst = -jnp.sort(-values, axis=-1)  # descending
    k = alpha * n
    weight = jnp.clip(k - jnp.arange(n, dtype=values.dtype), 0.0, 1.0)
    return jnp.sum(worst * weight, -1) / k


def simulate_truncated(bundle: ModelBundle, gains: Gains, ic: TargetInitialState, *,
                       duration: float, differentiated_s: float,
                       chunk_steps: int | None = None, checkpoint: bool = True):
    """`rollout.simulate` (smooth saturation, the scenario's physics) whose gradient
    follows the gains through the chunks that start before `differentiated_s` only (the
    module docstring). Returns (Accumulators, SimState), equal to simulate's."""
    run_chunk, carry, n_chunks, chunk = chunk_runner(
        bundle, ic, duration=duration, chunk_steps=chunk_steps, checkpoint=checkpoint)
    dt = bundle.scenario.simulation.dt
    n_diff = min(n_chunks, max(1, math.ceil(differentiated_s / (chunk * dt))))
    carry, _ = jax.lax.scan(lambda c, _: (run_chunk(gains, c), None), carry, None,
                            length=n_diff)
    if n_diff < n_chunks:
        frozen = jax.lax.stop_gradient(gains)
        state, acc = carry
        carry = (jax.lax.stop_gradient(state), acc)
        carry, _ = jax.lax.scan(lambda c, _: (run_chunk(frozen, c), None), carry, None,
                                length=n_chunks - n_diff)
    acc, state = carry[1], carry[0]
    return acc, state


def judged_margins(acc, scenario: Scenario, duration: float) -> jax.Array:
    """The requirement margins (..., R) in REQUIREMENTS order that the objective judges:
    a manoeuvre shorter than the hold time cannot judge requirement 5 (the command line
    asks for --allow-short), so its margin is +inf there, neither met nor failed."""
    margins = requirement_margins(acc, scenario, duration)
    if duration < scenario.requirements.hold_time:
        margins["hold"] = jnp.full_like(margins["hold"], jnp.inf)
    return jnp.stack([margins[r] for r in REQUIREMENTS], -1)


def requirement_penalty(margins: jax.Array, excess: jax.Array, duration: float,
                        options: TuneOptions) -> jax.Array:
    """P of the module docstring from the stacked margins (R,) in REQUIREMENTS order and
    the accumulated excess (K,) of one rollout."""
    hinge = jnp.maximum(options.penalty_margin - margins, 0.0)
    penalty = options.penalty_weight * jnp.sum(hinge**2)
    hold_violated = jax.lax.stop_gradient(margins[_HOLD] < options.penalty_margin)
    surrogate = jnp.sum(excess[_HOLD_SIGNALS]) / duration
    return penalty + options.hold_weight * jnp.where(hold_violated, surrogate, 0.0)


def make_objective(bundle: ModelBundle, space: GainSpace, options: TuneOptions, *,
                   alpha: float = 1.0, differentiated_s: float | None = None) -> Callable:
    """objective(params, fixed, ics) -> (loss, aux) for one start over N initial states.

    params: one start's log gains; fixed: that start's Gains (untuned fields); ics: a
    TargetInitialState with a leading axis (N,). loss is the CVaR at level `alpha` (1: the
    mean) over the ICs of J + P, its gradient truncated after `differentiated_s` seconds
    when given (module docstring);
    aux holds the IC means of J, the Eq. 16 terms and P, the worst margin of each
    requirement over the ICs, the fraction of ICs passing every requirement, and whether
    any rollout diverged.
    """
    s = bundle.scenario
    duration = s.simulation.duration if options.duration is None else options.duration

    cvar(jnp.zeros(1), alpha)  # refuses a bad alpha now, by name

    def one_ic(gains: Gains, ic: TargetInitialState):
        if differentiated_s is None:
            acc, state = simulate(bundle, gains, ic, duration=duration,
                                  chunk_steps=options.chunk_steps,
                                  checkpoint=options.checkpoint)
        else:
            acc, state = simulate_truncated(bundle, gains, ic, duration=duration,
                                            differentiated_s=differentiated_s,
                                            chunk_steps=options.chunk_steps,
                                            checkpoint=options.checkpoint)
        J, terms = cost_eq15(acc, s, duration)
        m = judged_margins(acc, s, duration)
        penalty = requirement_penalty(m, acc.excess, duration, options)
        return J, terms, penalty, m, state.diverged

    def objective(params, fixed: Gains, ics: TargetInitialState):
        gains = space.decode(params, fixed)
        J, terms, penalty, m, diverged = jax.vmap(one_ic, in_axes=(None, 0))(gains, ics)
        loss = cvar(J + penalty, alpha)
        aux = {"J": jnp.mean(J), "terms": jnp.mean(terms, 0), "penalty": jnp.mean(penalty),
               "margins": jnp.min(m, 0), "pass_fraction": jnp.mean(jnp.all(m >= 0, -1)),
               "diverged": jnp.any(diverged)}
        return loss, aux

    return objective


def make_optimizer(options: TuneOptions) -> optax.GradientTransformation:
    """Adam after global-norm clipping, with the configured learning-rate schedule."""
    lr, n = options.learning_rate, options.iterations
    if options.schedule == "cosine":
        lr = optax.cosine_decay_schedule(lr, decay_steps=max(n - 1, 1),
                                         alpha=options.final_lr_fraction)
    elif options.schedule == "exponential":
        lr = optax.exponential_decay(lr, transition_steps=max(n - 1, 1),
                                     decay_rate=options.final_lr_fraction)
    return optax.chain(optax.clip_by_global_norm(options.clip_norm), optax.adam(lr))


def _select(mask: jax.Array, new, old):
    """Per-start choice between two PyTrees whose leaves lead with the start axis."""
    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)
    return jax.tree_util.tree_map(pick, new, old)


def forward_value_and_grad(objective: Callable, primal: str = "shared") -> Callable:
    """Like jax.value_and_grad(objective, has_aux=True), by forward mode: a JVP along each
    basis direction of the flattened parameters, vmapped.

    `primal` says where the primal (undifferentiated) computation runs:
    - "shared": once, outside the directions' batch (the primal does not depend on the
      batched tangent); the least arithmetic.
    - "per_direction": once per direction, inside the batch, so every primal operation
      has the shape of its tangent and the compiler can put the two in one kernel. On a
      GPU at small batch, where each kernel is a launch of a few microseconds whatever
      its size, this launches fewer kernels a step (docs/benchmarks.md) for n times the
      primal's arithmetic. The directions' primals are the same computation on the same
      inputs, so the first direction's value and aux are returned.
    """
    if primal not in FORWARD_PRIMALS:
        raise ValueError(f"primal: {primal!r} is not one of {FORWARD_PRIMALS}")

    def value_and_grad(params, *args):
        flat, unravel = jax.flatten_util.ravel_pytree(params)

        def along(x, direction):
            (loss, aux), (dloss, _) = jax.jvp(lambda x: objective(unravel(x), *args),
                                              (x,), (direction,))
            return loss, aux, dloss

        basis = jnp.eye(flat.size, dtype=flat.dtype)
        if primal == "shared":
            loss, aux, dloss = jax.vmap(along, in_axes=(None, 0),
                                        out_axes=(None, None, 0))(flat, basis)
        else:
            loss, aux, dloss = jax.vmap(along)(jnp.broadcast_to(flat, basis.shape), basis)
            loss, aux = jax.tree_util.tree_map(lambda a: a[0], (loss, aux))
        return (loss, aux), unravel(dloss)

    return value_and_grad


def make_step(objective: Callable, optimizer: optax.GradientTransformation,
              gradient: str = "reverse", forward_primal: str = "shared") -> Callable:
    """step(params, opt_state, fixed, ics, active) -> (params, opt_state, metrics).

    Every leaf of params / opt_state / fixed leads with the start axis (S,); ics is shared
    by all starts. metrics describe the params passed in (before the update): loss,
    grad_norm, grads, finite and the objective's aux. A start is updated only when it is
    `active` and its loss and gradient are finite and its rollout did not diverge, so a
    failing start can never disturb the others. `forward_primal` is
    `forward_value_and_grad`'s `primal`, for forward mode. Not jitted: wrap it in jax.jit.
    """
    if gradient == "forward":
        one = forward_value_and_grad(objective, forward_primal)
    else:
        one = jax.value_and_grad(objective, has_aux=True)
    value_and_grad = jax.vmap(one, in_axes=(0, 0, None))

    def step(params, opt_state, fixed, ics, active):
        (loss, aux), grads = value_and_grad(params, fixed, ics)
        grad_norm = jax.vmap(optax.tree.norm)(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & ~aux["diverged"]
        ok = active & finite
        grads_ok = _select(ok, grads, jax.tree_util.tree_map(jnp.zeros_like, grads))
        updates, new_state = jax.vmap(optimizer.update)(grads_ok, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        metrics = {"loss": loss, "grad_norm": grad_norm, "grads": grads, "finite": finite,
                   **aux}
        return (_select(ok, new_params, params), _select(ok, new_state, opt_state), metrics)

    return step
