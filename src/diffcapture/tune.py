"""Gradient tuning of the Impedance+PD gains: minimise Eq. 15's J by reverse-mode autodiff
through the whole capture.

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
the contact forces settle below 1 N sooner. Robust mode averages the loss over a set of
target initial states.

Gradients come from `rollout.simulate(..., checkpoint=True)`: a scan over
`jax.checkpoint`-ed chunks, so reverse mode stores one state per chunk and recomputes
inside it. Many starts run as one vmapped batch (multi-start); a start whose loss or
gradient turns non-finite, or whose rollout diverges, stops with a message and keeps its
best finite iterate, while the others go on (updates are masked per start).
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from diffcapture.gains_file import load_gains
from diffcapture.control import (BASE_PD_FIELDS, IMPEDANCE_FIELDS, BasePDGains, Gains,
                                 ImpedanceGains, make_gains, stack_gains)
from diffcapture.cost import COST_TERMS, cost_eq15
from diffcapture.mjcf import ModelBundle
from diffcapture.requirements import REQUIREMENTS, requirement_margins
from diffcapture.rollout import SIGNAL_INDEX, TargetInitialState, simulate
from diffcapture.scenario import Scenario, ScenarioError

TABLE2_PATH = Path(__file__).parent / "data" / "table2.csv"
SCHEDULES = ("constant", "cosine", "exponential")

# Signals whose accumulated excess stands in for the hold requirement (conditions 1, 4).
_HOLD_SIGNALS = np.array([SIGNAL_INDEX["contact_force_arm1"], SIGNAL_INDEX["contact_force_arm2"],
                          SIGNAL_INDEX["target_speed"], SIGNAL_INDEX["target_rate"]])
_HOLD = REQUIREMENTS.index("hold")


def _require(ok: bool, name: str, allowed: str, value) -> None:
    if not ok:
        raise ScenarioError(f"{name} = {value!r} is out of range: allowed {allowed}")


@dataclass(frozen=True)
class TuneOptions:
    """How the gains are tuned.

    - `iterations`: gradient evaluations per start (each is one forward and one backward
      rollout); the best evaluated iterate of each start is kept.
    - `learning_rate`: Adam's step in log-gain space; 0.05 changes a gain by about 5 %
      a step, small enough to stay in the basin the start lies in.
    - `schedule`: "constant", "cosine" (decays to `final_lr_fraction` of the rate over the
      iterations) or "exponential" (the same end point, geometric).
    - `clip_norm`: global-norm clipping of the log-space gradient before Adam, so that one
      huge gradient (an impact that just appears or vanishes) cannot swamp Adam's moment
      estimates.
    - `per_arm`: one impedance set per arm instead of one shared by both.
    - `tune_base_pd`: also tune K_pT, K_pR, K_dT, K_dR (Eq. 8).
    - `penalty_weight` w, `penalty_margin` delta, `hold_weight` w_hold: the requirement
      penalty of the module docstring. w = 100 makes a 10 % violation cost as much as one
      unit of J's largest weighted terms.
    - `duration`: simulated seconds (None: the scenario's 60 s); `chunk_steps`: steps per
      checkpointed chunk (None: the scenario's); `checkpoint`: checkpoint the chunks.
    - `gradient`: "reverse" (reverse-mode autodiff through the checkpointed rollout) or
      "forward" (forward mode, one tangent per tuned gain pushed through the same
      rollout at once). Both are exact and agree to rounding. Forward mode keeps no tape
      at all and, with 6-10 gains on a GPU that is latency-bound at batch 1, costs a
      small multiple of one forward rollout; reverse mode's cost does not grow with the
      number of gains.
    """

    iterations: int = 40
    learning_rate: float = 0.05
    schedule: str = "constant"
    final_lr_fraction: float = 0.1
    clip_norm: float = 1.0
    per_arm: bool = False
    tune_base_pd: bool = False
    penalty_weight: float = 100.0
    penalty_margin: float = 0.05
    hold_weight: float = 1.0
    duration: float | None = None
    chunk_steps: int | None = None
    checkpoint: bool = True
    gradient: str = "reverse"

    def __post_init__(self):
        _require(isinstance(self.iterations, int) and self.iterations >= 1, "iterations",
                 "an integer >= 1", self.iterations)
        _require(math.isfinite(self.learning_rate) and self.learning_rate > 0,
                 "learning_rate", "a finite number > 0", self.learning_rate)
        _require(self.schedule in SCHEDULES, "schedule", " or ".join(SCHEDULES), self.schedule)
        _require(0 < self.final_lr_fraction <= 1, "final_lr_fraction", "(0, 1]",
                 self.final_lr_fraction)
        _require(math.isfinite(self.clip_norm) and self.clip_norm > 0, "clip_norm",
                 "a finite number > 0", self.clip_norm)
        for name in ("penalty_weight", "penalty_margin", "hold_weight"):
            v = getattr(self, name)
            _require(math.isfinite(v) and v >= 0, name, "a finite number >= 0", v)
        if self.duration is not None:
            _require(math.isfinite(self.duration) and self.duration > 0, "duration",
                     "a finite number of seconds > 0", self.duration)
        if self.chunk_steps is not None:
            _require(isinstance(self.chunk_steps, int) and self.chunk_steps >= 1,
                     "chunk_steps", "an integer >= 1", self.chunk_steps)
        _require(self.gradient in GRADIENT_MODES, "gradient", " or ".join(GRADIENT_MODES),
                 self.gradient)


# ---------------------------------------------------------------------------------------
# The search space: log gains <-> Gains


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


# ---------------------------------------------------------------------------------------
# Objective


def requirement_penalty(margins: jax.Array, excess: jax.Array, duration: float,
                        options: TuneOptions) -> jax.Array:
    """P of the module docstring from the stacked margins (R,) in REQUIREMENTS order and
    the accumulated excess (K,) of one rollout."""
    hinge = jnp.maximum(options.penalty_margin - margins, 0.0)
    penalty = options.penalty_weight * jnp.sum(hinge**2)
    hold_violated = jax.lax.stop_gradient(margins[_HOLD] < options.penalty_margin)
    surrogate = jnp.sum(excess[_HOLD_SIGNALS]) / duration
    return penalty + options.hold_weight * jnp.where(hold_violated, surrogate, 0.0)


def make_objective(bundle: ModelBundle, space: GainSpace, options: TuneOptions) -> Callable:
    """objective(params, fixed, ics) -> (loss, aux) for one start over N initial states.

    params: one start's log gains; fixed: that start's Gains (untuned fields); ics: a
    TargetInitialState with a leading axis (N,). loss is the mean over the ICs of J + P;
    aux holds the IC means of J, the Eq. 16 terms and P, the worst margin of each
    requirement over the ICs, the fraction of ICs passing every requirement, and whether
    any rollout diverged.
    """
    s = bundle.scenario
    duration = s.simulation.duration if options.duration is None else options.duration

    def one_ic(gains: Gains, ic: TargetInitialState):
        acc, state = simulate(bundle, gains, ic, duration=duration,
                              chunk_steps=options.chunk_steps, checkpoint=options.checkpoint)
        J, terms = cost_eq15(acc, s, duration)
        margins = requirement_margins(acc, s, duration)
        m = jnp.stack([margins[r] for r in REQUIREMENTS])
        penalty = requirement_penalty(m, acc.excess, duration, options)
        return J, terms, penalty, m, state.diverged

    def objective(params, fixed: Gains, ics: TargetInitialState):
        gains = space.decode(params, fixed)
        J, terms, penalty, m, diverged = jax.vmap(one_ic, in_axes=(None, 0))(gains, ics)
        loss = jnp.mean(J + penalty)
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


GRADIENT_MODES = ("reverse", "forward")


def forward_value_and_grad(objective: Callable) -> Callable:
    """Like jax.value_and_grad(objective, has_aux=True), by forward mode: a JVP along each
    basis direction of the flattened parameters, vmapped. The primal does not depend on
    the batched tangent, so it is computed once; only the tangents carry the batch axis.
    """
    def value_and_grad(params, *args):
        flat, unravel = jax.flatten_util.ravel_pytree(params)

        def along(direction):
            (loss, aux), (dloss, _) = jax.jvp(lambda x: objective(unravel(x), *args),
                                              (flat,), (direction,))
            return loss, aux, dloss

        basis = jnp.eye(flat.size, dtype=flat.dtype)
        loss, aux, dloss = jax.vmap(along, out_axes=(None, None, 0))(basis)
        return (loss, aux), unravel(dloss)

    return value_and_grad


def make_step(objective: Callable, optimizer: optax.GradientTransformation,
              gradient: str = "reverse") -> Callable:
    """step(params, opt_state, fixed, ics, active) -> (params, opt_state, metrics).

    Every leaf of params / opt_state / fixed leads with the start axis (S,); ics is shared
    by all starts. metrics describe the params passed in (before the update): loss,
    grad_norm, grads, finite and the objective's aux. A start is updated only when it is
    `active` and its loss and gradient are finite and its rollout did not diverge, so a
    failing start can never disturb the others. Not jitted: wrap it in jax.jit.
    """
    if gradient == "forward":
        one = forward_value_and_grad(objective)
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


# ---------------------------------------------------------------------------------------
# The tuning loop


@dataclass
class TuneResult:
    """Host-side record of a tuning run (numpy; K iterations, S starts, P parameters).

    history: loss, J, penalty, grad_norm, pass_fraction, finite, diverged (K, S); terms
    (K, S, 7); margins (K, S, R); params and grads (K, S, P) in log space (names in
    `space.names`), gains (K, S, P) the same parameters as gains. Iterations after a start
    stopped hold NaN. best_iteration (S,): each start's best finite iterate by loss (-1
    if none); messages: why each start stopped (None if it ran to the end).
    """

    space: GainSpace
    options: TuneOptions
    history: dict[str, np.ndarray]
    best_iteration: np.ndarray
    messages: list[str | None]
    starts: Gains
    compile_s: float
    iteration_s: list[float] = field(default_factory=list)

    @property
    def n_starts(self) -> int:
        return len(self.messages)

    @property
    def best_start(self) -> int:
        """The start whose best iterate has the lowest loss (-1 if no finite iterate)."""
        losses = [self.history["loss"][k, i] if k >= 0 else np.inf
                  for i, k in enumerate(self.best_iteration)]
        return int(np.argmin(losses)) if np.isfinite(np.min(losses)) else -1

    def metrics_at(self, start: int, iteration: int) -> dict:
        """Every recorded quantity of one start at one iteration."""
        h = self.history
        return {"iteration": iteration, "start": start,
                "loss": float(h["loss"][iteration, start]), "J": float(h["J"][iteration, start]),
                "penalty": float(h["penalty"][iteration, start]),
                "grad_norm": float(h["grad_norm"][iteration, start]),
                "pass_fraction": float(h["pass_fraction"][iteration, start]),
                "terms": dict(zip(COST_TERMS, map(float, h["terms"][iteration, start]))),
                "margins": dict(zip(REQUIREMENTS, map(float, h["margins"][iteration, start]))),
                "gains": dict(zip(self.space.names, map(float, h["gains"][iteration, start])))}

    def gains_at(self, start: int, iteration: int) -> Gains:
        """The full Gains (tuned and fixed fields) of one start at one iteration."""
        flat = self.history["params"][iteration, start]
        params = _unflatten(self.space, flat)
        fixed = jax.tree_util.tree_map(lambda x: np.asarray(x)[start], self.starts)
        return jax.device_get(self.space.decode(params, fixed))

    def best_gains(self) -> Gains:
        i = self.best_start
        if i < 0:
            raise RuntimeError("no start reached a finite objective: " + "; ".join(
                m for m in self.messages if m))
        return self.gains_at(i, int(self.best_iteration[i]))

    def rows(self) -> list[dict]:
        """history.csv rows: one per (iteration, start) that was evaluated."""
        h, out = self.history, []
        for k in range(h["loss"].shape[0]):
            for i in range(self.n_starts):
                if np.isnan(h["params"][k, i, 0]):
                    continue
                row = {"iteration": k, "start": i, "loss": h["loss"][k, i], "J": h["J"][k, i]}
                row.update({t: h["terms"][k, i, j] for j, t in enumerate(COST_TERMS)})
                row["penalty"] = h["penalty"][k, i]
                row.update({f"margin_{r}": h["margins"][k, i, j]
                            for j, r in enumerate(REQUIREMENTS)})
                row["pass_fraction"] = h["pass_fraction"][k, i]
                row["grad_norm"] = h["grad_norm"][k, i]
                row.update({n: h["gains"][k, i, j] for j, n in enumerate(self.space.names)})
                row.update({f"dloss_dlog_{n}": h["grads"][k, i, j]
                            for j, n in enumerate(self.space.names)})
                row["finite"] = bool(h["finite"][k, i])
                row["diverged"] = bool(h["diverged"][k, i])
                out.append(row)
        return out


def _unflatten(space: GainSpace, flat: np.ndarray) -> dict:
    n_imp = 6 * (space.n_arms if space.per_arm else 1)
    imp = np.asarray(flat[:n_imp])
    params = {"log_impedance": imp.reshape(space.n_arms, 6) if space.per_arm else imp}
    if space.tune_base_pd:
        params["log_base_pd"] = np.asarray(flat[n_imp:])
    return params


def _as_batch(ics: TargetInitialState, dtype) -> TargetInitialState:
    ics = jax.tree_util.tree_map(lambda x: jnp.atleast_1d(jnp.asarray(x, dtype)), ics)
    if ics.vx.shape[0] == 0:
        raise ScenarioError("the set of target initial conditions is empty: allowed at "
                            "least one (speed, rate, direction)")
    return ics


class Tuner:
    """A compiled tuning step for one scenario, search space and batch shape.

    `Tuner(bundle, options).run(starts, ics)` tunes S starts (a Gains batch with leading
    axis S) on N target initial states; another run with the same S and N reuses the
    compiled step. `evaluate(gains_batch, ics)` scores gain sets with the same compiled
    step (no update), e.g. the grid's best set as a reference line.
    """

    def __init__(self, bundle: ModelBundle, options: TuneOptions = TuneOptions(), *,
                 dtype=None):
        self.bundle = bundle
        self.options = options
        self.dtype = dtype or jnp.result_type(float)
        self.space = GainSpace(bundle.scenario.arms.n_arms, options.per_arm,
                               options.tune_base_pd)
        self.objective = make_objective(bundle, self.space, options)
        self.optimizer = make_optimizer(options)
        self._step = jax.jit(make_step(self.objective, self.optimizer, options.gradient))
        self._compiled = {}
        self.compile_s = 0.0

    def _prepare(self, starts: Gains, ics: TargetInitialState):
        starts = jax.tree_util.tree_map(lambda x: jnp.asarray(x, self.dtype), starts)
        if starts.impedance.m_T.ndim != 2:
            raise ScenarioError("starts must be a Gains batch with a leading start axis "
                                "(use control.stack_gains)")
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, self.dtype),
                                        self.space.encode(jax.device_get(starts)))
        ics = _as_batch(ics, self.dtype)
        opt_state = jax.vmap(self.optimizer.init)(params)
        return starts, params, ics, opt_state

    def _get_compiled(self, params, opt_state, starts, ics, active):
        key = (jax.tree_util.tree_structure(params),
               tuple(x.shape for x in jax.tree_util.tree_leaves(params)), ics.vx.shape)
        if key not in self._compiled:
            t0 = time.perf_counter()
            self._compiled[key] = self._step.lower(params, opt_state, starts, ics,
                                                   active).compile()
            self.compile_s += time.perf_counter() - t0
        return self._compiled[key]

    def evaluate(self, gains: Gains, ics: TargetInitialState) -> dict[str, np.ndarray]:
        """The objective's metrics (loss, J, terms, penalty, margins, grads, ...) of each
        gain set in a batch, without any update."""
        starts, params, ics, opt_state = self._prepare(gains, ics)
        active = jnp.zeros(starts.impedance.m_T.shape[0], bool)
        step = self._get_compiled(params, opt_state, starts, ics, active)
        _, _, metrics = step(params, opt_state, starts, ics, active)
        return jax.device_get(metrics)

    def run(self, starts: Gains, ics: TargetInitialState,
            progress: Callable[[int, dict], None] | None = None) -> TuneResult:
        """Tunes every start for `options.iterations` gradient evaluations.

        progress(iteration, metrics) is called on the host after each evaluation.
        """
        starts, params, ics, opt_state = self._prepare(starts, ics)
        n_starts = starts.impedance.m_T.shape[0]
        active = jnp.ones(n_starts, bool)
        step = self._get_compiled(params, opt_state, starts, ics, active)
        K, P, R = self.options.iterations, len(self.space.names), len(REQUIREMENTS)
        nan = np.nan
        h = {name: np.full((K, n_starts), nan) for name in
             ("loss", "J", "penalty", "grad_norm", "pass_fraction")}
        h["finite"] = np.zeros((K, n_starts), bool)
        h["diverged"] = np.zeros((K, n_starts), bool)
        h["terms"] = np.full((K, n_starts, len(COST_TERMS)), nan)
        h["margins"] = np.full((K, n_starts, R), nan)
        for name in ("params", "grads", "gains"):
            h[name] = np.full((K, n_starts, P), nan)
        messages: list[str | None] = [None] * n_starts
        live = np.ones(n_starts, bool)
        iteration_s = []
        for k in range(K):
            flat = self.space.flatten(jax.device_get(params))
            t0 = time.perf_counter()
            params, opt_state, m = step(params, opt_state, starts, ics, jnp.asarray(live))
            m = jax.device_get(m)
            iteration_s.append(time.perf_counter() - t0)
            grads = self.space.flatten(m["grads"])
            for i in np.flatnonzero(live):
                h["params"][k, i] = flat[i]
                h["gains"][k, i] = np.exp(flat[i])
                h["grads"][k, i] = grads[i]
                for name in ("loss", "J", "penalty", "grad_norm", "pass_fraction", "finite",
                             "diverged"):
                    h[name][k, i] = m[name][i]
                h["terms"][k, i] = m["terms"][i]
                h["margins"][k, i] = m["margins"][i]
                if not m["finite"][i]:
                    live[i] = False
                    what = ("the rollout diverged" if m["diverged"][i] else
                            f"non-finite {'loss' if not np.isfinite(m['loss'][i]) else 'gradient'}"
                            f" (loss = {m['loss'][i]:.6g}, gradient norm = "
                            f"{m['grad_norm'][i]:.6g})")
                    messages[i] = (f"start {i} stopped at iteration {k}: {what}; keeping "
                                   "its best finite iterate")
            if progress is not None:
                progress(k, m)
            if not live.any():
                break
        best = np.full(n_starts, -1)
        for i in range(n_starts):
            losses = np.where(h["finite"][:, i], h["loss"][:, i], np.inf)
            if np.isfinite(losses.min()):
                best[i] = int(np.argmin(losses))
        return TuneResult(space=self.space, options=self.options, history=h,
                          best_iteration=best, messages=messages,
                          starts=jax.device_get(starts), compile_s=self.compile_s,
                          iteration_s=iteration_s)


def tune_gains(bundle: ModelBundle, starts: Gains, ics: TargetInitialState | None = None, *,
         options: TuneOptions = TuneOptions(),
         progress: Callable[[int, dict], None] | None = None) -> TuneResult:
    """Tunes a batch of starts (leading axis S) on the scenario's nominal target initial
    state, or on the set `ics` (leading axis N; robust mode when N > 1)."""
    tuner = Tuner(bundle, options)
    if ics is None:
        ics = TargetInitialState.from_scenario(bundle.scenario)
    return tuner.run(starts, ics, progress)


# ---------------------------------------------------------------------------------------
# Starts and target initial-condition sets


def table2_gains(row: int, scenario: Scenario, path: Path = TABLE2_PATH) -> Gains:
    """The impedance gains of Table 2's set number `row` (1-35), base PD from the
    scenario."""
    if not path.exists():
        raise ScenarioError(f"Table 2 data {path} is not available")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    sets = {int(r["set"]): r for r in rows}
    _require(row in sets, "table2 row", f"a set number in {min(sets)}..{max(sets)}", row)
    r = sets[row]
    return make_gains(scenario, impedance={f: float(r[f]) for f in IMPEDANCE_FIELDS})


def load_gains_toml(path: str | Path, scenario: Scenario) -> Gains:
    """Gains from a gains file (gains_file.load_gains: `[impedance]` m_T .. k_R, a number
    for both arms or one per arm, optional `[base_pd]`), validated by name."""
    return load_gains(path, scenario)


def parse_start(text: str, scenario: Scenario) -> Gains:
    """A start from the command line: "default" (the scenario's gains), "table2:ROW", or a
    gains TOML file (a tune or grid best.toml)."""
    if text == "default":
        return make_gains(scenario)
    if text.startswith("table2:"):
        try:
            row = int(text.split(":", 1)[1])
        except ValueError:
            raise ScenarioError(f"--start {text!r}: expected table2:ROW with ROW a set "
                                "number 1-35") from None
        return table2_gains(row, scenario)
    return load_gains_toml(text, scenario)


def perturbed_starts(start: Gains, n: int, space: GainSpace, *, spread: float = 0.5,
                     seed: int = 0) -> Gains:
    """n starts: `start` itself, then n - 1 log-normal perturbations of its tuned gains
    (each log gain + spread * N(0, 1)), a multi-start around one known set."""
    _require(isinstance(n, int) and n >= 1, "starts", "an integer >= 1", n)
    _require(math.isfinite(spread) and spread >= 0, "spread", "a finite number >= 0", spread)
    base = space.encode(start)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        params = {k: v + (spread * rng.standard_normal(v.shape) if i else 0.0)
                  for k, v in base.items()}
        out.append(space.decode(params, start))
    return stack_gains(out)


def ic_grid(speeds_cm_s, rates_deg_s, directions_deg=(180.0,), dtype=None) -> TargetInitialState:
    """Every combination of target speed (cm/s), rate (deg/s) and velocity direction (deg,
    180 = towards the SMS), as one batch (the Table 3 axes)."""
    speeds, rates, dirs = (np.asarray(v, float).ravel()
                           for v in (speeds_cm_s, rates_deg_s, directions_deg))
    if speeds.size * rates.size * dirs.size == 0:
        raise ScenarioError("the set of target initial conditions is empty: give at least "
                            "one speed, one rate and one direction")
    S, W, D = np.meshgrid(speeds, rates, dirs, indexing="ij")
    return TargetInitialState.from_speed_rate(S.ravel(), W.ravel(), D.ravel(), dtype=dtype)


def ic_samples(n: int, speed_range_cm_s=(2.5, 12.5), rate_range_deg_s=(0.5, 3.0),
               direction_range_deg=(180.0, 180.0), *, seed: int = 0,
               dtype=None) -> TargetInitialState:
    """n target initial states drawn uniformly over the given ranges."""
    if not (isinstance(n, int) and n >= 1):
        raise ScenarioError(f"the set of target initial conditions is empty (n = {n!r}): "
                            "allowed at least one sample")
    rng = np.random.default_rng(seed)
    draw = [rng.uniform(lo, hi, n) for lo, hi in
            (speed_range_cm_s, rate_range_deg_s, direction_range_deg)]
    return TargetInitialState.from_speed_rate(*draw, dtype=dtype)


# ---------------------------------------------------------------------------------------
# Output


def gains_to_toml(gains: Gains, comment: str = "") -> str:
    """TOML text of one gain set ([impedance], [base_pd]); an impedance gain equal on both
    arms is written as one number, so the file is also a scenario file."""
    lines = [f"# {c}" for c in comment.splitlines()] + ["", "[impedance]"]
    for f in IMPEDANCE_FIELDS:
        v = np.asarray(getattr(gains.impedance, f), float).ravel()
        text = (repr(float(v[0])) if np.allclose(v, v[0], rtol=1e-12, atol=0)
                else "[" + ", ".join(repr(float(x)) for x in v) + "]")
        lines.append(f"{f} = {text}")
    lines += ["", "[base_pd]"]
    lines += [f"{f} = {float(np.asarray(getattr(gains.base_pd, f)))!r}" for f in BASE_PD_FIELDS]
    return "\n".join(lines) + "\n"


def write_history_csv(result: TuneResult, path: str | Path) -> None:
    rows = result.rows()
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["iteration"])
        writer.writeheader()
        writer.writerows(rows)


def plot_history(result: TuneResult, path: str | Path, reference_J: float | None = None,
                 reference_label: str = "grid's best set") -> None:
    """Top: J (exact Eq. 15) against iteration for every start, with the reference J as a
    horizontal line when known. Bottom: the objective J + penalty (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.history
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True)
    it = np.arange(h["J"].shape[0])
    # Stopped starts hold NaN and a start that blew up can reach inf or ~1e300, which
    # matplotlib's log ticks cannot handle: such values are left off the plot.
    plottable = lambda v, lo: np.where(np.isfinite(v) & (v > lo) & (np.abs(v) < 1e30), v,  # noqa
                                       np.nan)
    loss = plottable(h["loss"], 0.0)
    J = plottable(h["J"], -np.inf)
    for i in range(result.n_starts):
        label = f"start {i}" if i < 8 else None
        line, = ax.plot(it, J[:, i], lw=1.5, marker=".", label=label)
        ax2.plot(it, loss[:, i], lw=1.2, color=line.get_color())
    if reference_J is not None and np.isfinite(reference_J):
        ax.axhline(reference_J, color="k", ls="--", lw=1, label=f"J of the {reference_label}")
    ax.set_ylabel("J (Eq. 15, dimensionless)")
    ax.set_title("Gradient tuning of the Impedance+PD gains (Eq. 15)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if np.isfinite(loss).any():
        ax2.set_yscale("log")
    ax2.set_xlabel("iteration (gradient evaluations)")
    ax2.set_ylabel("objective J + requirement penalty")
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ScenarioError(f"{text!r}: expected comma-separated numbers") from None


# ---------------------------------------------------------------------------------------
# CLI


def register(subparsers) -> None:
    from diffcapture.cli import add_scenario_arguments

    p = subparsers.add_parser(
        "tune", help="tune the gains by gradient descent on Eq. 15 (+ requirement penalties)",
        description="Tunes the Impedance (and optionally base PD) gains with Adam on the "
                    "exact Eq. 15 cost plus smooth Section 4.1 penalties, by reverse-mode "
                    "autodiff through the checkpointed rollout. Runs in float32, or float64 "
                    "when JAX_ENABLE_X64=1 is set in the environment.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--start", action="append", default=[], metavar="FILE|table2:ROW|default",
                   help="a start: a gains TOML file (a tune or grid best.toml), a Table 2 "
                        "set number, or the scenario's gains (repeatable; default: the "
                        "grid's runs/grid/best.toml if it exists, else default)")
    p.add_argument("--starts", type=int, default=None, metavar="N",
                   help="number of starts: the given ones, filled up with log-normal "
                        "perturbations of the first (default: as many as --start)")
    p.add_argument("--spread", type=float, default=0.5,
                   help="std of the log-gain perturbations of extra starts (default 0.5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=TuneOptions.iterations)
    p.add_argument("--lr", type=float, default=TuneOptions.learning_rate,
                   help="Adam learning rate in log-gain space (default 0.05)")
    p.add_argument("--schedule", choices=SCHEDULES, default="constant")
    p.add_argument("--final-lr-fraction", type=float, default=TuneOptions.final_lr_fraction)
    p.add_argument("--clip", type=float, default=TuneOptions.clip_norm,
                   help="global gradient-norm clip (default 1)")
    p.add_argument("--per-arm", action="store_true", help="one impedance set per arm")
    p.add_argument("--tune-base-pd", action="store_true", help="also tune the base PD gains")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's, 60 s)")
    p.add_argument("--chunk-steps", type=int, default=None,
                   help="steps per checkpointed chunk (default: the scenario's)")
    p.add_argument("--penalty-weight", type=float, default=TuneOptions.penalty_weight)
    p.add_argument("--penalty-margin", type=float, default=TuneOptions.penalty_margin)
    p.add_argument("--hold-weight", type=float, default=TuneOptions.hold_weight)
    p.add_argument("--robust", action="store_true",
                   help="average the objective over a set of target initial conditions")
    p.add_argument("--robust-speeds", default="2.5,7.5,12.5", metavar="CM_S,...")
    p.add_argument("--robust-rates", default="0.5,1.5,3", metavar="DEG_S,...")
    p.add_argument("--robust-directions", default="180", metavar="DEG,...")
    p.add_argument("--robust-samples", type=int, default=None, metavar="N",
                   help="instead of the grid, N random initial conditions over the ranges "
                        "of the speeds, rates and directions given")
    p.add_argument("--gradient", choices=GRADIENT_MODES, default=TuneOptions.gradient,
                   help="reverse-mode (checkpointed) or forward-mode autodiff; exact "
                        "either way, forward is faster on a GPU for these few gains")
    p.add_argument("--grid-best", metavar="FILE", default=None,
                   help="the grid's best.toml (default runs/grid/best.toml if it exists): "
                        "its J under the same objective is drawn as a line on the plot and "
                        "reported in summary.json")
    add_scenario_arguments(p)
    p.set_defaults(func=run)


def _robust_ics(args, dtype):
    speeds, rates, dirs = (_floats(args.robust_speeds), _floats(args.robust_rates),
                           _floats(args.robust_directions))
    if args.robust_samples is not None:
        if not (speeds and rates and dirs):
            raise ScenarioError("the set of target initial conditions is empty: give at "
                                "least one speed, one rate and one direction")
        return ic_samples(args.robust_samples, (min(speeds), max(speeds)),
                          (min(rates), max(rates)), (min(dirs), max(dirs)), seed=args.seed,
                          dtype=dtype)
    return ic_grid(speeds, rates, dirs, dtype=dtype)


def run(args) -> int:
    from diffcapture.cli import scenario_from_args
    from diffcapture.mjcf import build_model
    from diffcapture.scenario import scenario_to_dict

    scenario = scenario_from_args(args)
    options = TuneOptions(
        iterations=args.iterations, learning_rate=args.lr, schedule=args.schedule,
        final_lr_fraction=args.final_lr_fraction, clip_norm=args.clip, per_arm=args.per_arm,
        tune_base_pd=args.tune_base_pd, penalty_weight=args.penalty_weight,
        penalty_margin=args.penalty_margin, hold_weight=args.hold_weight,
        duration=args.duration, chunk_steps=args.chunk_steps, gradient=args.gradient)
    space = GainSpace(scenario.arms.n_arms, options.per_arm, options.tune_base_pd)
    from diffcapture.sweep import DEFAULT_GRID_DIR

    grid_best_path = DEFAULT_GRID_DIR / "best.toml"
    texts = args.start or ([str(grid_best_path)] if grid_best_path.exists() else ["default"])
    grid_best = args.grid_best or (str(grid_best_path) if grid_best_path.exists() else None)
    given = [parse_start(t, scenario) for t in texts]
    n = args.starts if args.starts is not None else len(given)
    _require(n >= len(given), "--starts", f">= the number of --start values ({len(given)})", n)
    extra = perturbed_starts(given[0], n - len(given) + 1, space, spread=args.spread,
                             seed=args.seed) if n > len(given) else None
    starts = stack_gains(given)
    if extra is not None:
        starts = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[1:]]), starts, extra)
    dtype = jnp.result_type(float)
    ics = (_robust_ics(args, dtype) if args.robust
           else _as_batch(TargetInitialState.from_scenario(scenario, dtype), dtype))
    space.encode(jax.device_get(starts))  # refuses bad starts before any compile

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bundle = build_model(scenario)
    tuner = Tuner(bundle, options)
    n_ics = int(ics.vx.shape[0])
    duration = scenario.simulation.duration if options.duration is None else options.duration
    print(f"tuning {len(space.names)} log gains ({', '.join(space.names)}) from "
          f"{n} start(s) on {n_ics} target initial state(s), {duration:g} s each; "
          "compiling the gradient...", flush=True)

    def progress(k, m):
        live = np.isfinite(m["loss"])
        best = np.min(np.where(live, m["J"], np.inf))
        print(f"  iteration {k:4d}  best J {best:.6g}  loss {np.nanmin(m['loss']):.6g}  "
              f"pass fraction {np.max(m['pass_fraction']):.2f}", flush=True)

    result = tuner.run(starts, ics, progress)
    for msg in result.messages:
        if msg:
            print(msg)
    reference = None
    if grid_best:
        ref_gains = stack_gains([load_gains_toml(grid_best, scenario)] * n)
        m = tuner.evaluate(ref_gains, ics)
        reference = {"file": grid_best, "J": float(m["J"][0]),
                     "loss": float(m["loss"][0]), "penalty": float(m["penalty"][0]),
                     "margins": dict(zip(REQUIREMENTS, map(float, m["margins"][0])))}

    write_history_csv(result, out / "history.csv")
    plot_history(result, out / "J_vs_iteration.png",
                 reference["J"] if reference else None)
    i = result.best_start
    summary = {
        "options": asdict(options), "tuned_parameters": list(space.names),
        "starts": texts + [f"perturbation {j} of the first start"
                           for j in range(1, n - len(given) + 1)],
        "n_target_initial_states": n_ics,
        "target_initial_states": {k: np.asarray(getattr(ics, k)).tolist()
                                  for k in ("vx", "vy", "rate")},
        "duration_s": duration, "device": jax.devices()[0].device_kind,
        "dtype": jnp.dtype(dtype).name,
        "compile_s": result.compile_s,
        "seconds_per_iteration": float(np.median(result.iteration_s)),
        "per_start": [{"best_iteration": int(result.best_iteration[j]),
                       "stopped": result.messages[j],
                       **({} if result.best_iteration[j] < 0 else
                          {"best": result.metrics_at(j, int(result.best_iteration[j]))})}
                      for j in range(n)],
        "grid_best": reference, "scenario": scenario_to_dict(scenario),
    }
    if i < 0:
        summary["best"] = None
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        print("no start reached a finite objective; see summary.json")
        return 1
    best = result.metrics_at(i, int(result.best_iteration[i]))
    first = result.metrics_at(i, 0)
    summary["best"] = best
    summary["best"]["initial_J"] = first["J"]
    summary["best"]["initial_loss"] = first["loss"]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    comment = (f"Gains tuned by `diffcapture tune` (start {i}, iteration {best['iteration']}).\n"
               f"J = {best['J']:.6g} (from {first['J']:.6g}), penalty = {best['penalty']:.6g}, "
               f"over {n_ics} target initial state(s), {duration:g} s.\n"
               "Load with --scenario (shared gains) or as a gains file.")
    (out / "best.toml").write_text(gains_to_toml(result.best_gains(), comment))
    print(f"best: start {i}, iteration {best['iteration']}: J = {best['J']:.6g} "
          f"(from {first['J']:.6g}), penalty {best['penalty']:.6g}"
          + (f"; grid's best J = {reference['J']:.6g}" if reference else ""))
    print(f"wrote {out}/history.csv, best.toml, summary.json, J_vs_iteration.png")
    return 0
