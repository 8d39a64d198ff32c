"""Gradient tuning of the Impedance+PD gains: the loop that runs `objective.make_step`
over many starts at once, its host-side record, and where starts come from.

Many starts run as one vmapped batch (multi-start); a start whose loss or gradient turns
non-finite, or whose rollout diverges, stops with a message and keeps its best finite
iterate, while the others go on (updates are masked per start). The objective itself is
explained in `objective`.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.conditions import TargetInitialState, as_batch, nominal_state
from diffcapture.control import Gains, make_gains, stack_gains
from diffcapture.cost import COST_TERMS
from diffcapture.errors import ScenarioError
from diffcapture.gains_io import load_gains
from diffcapture.grids import table2_gains
from diffcapture.mjcf import ModelBundle
from diffcapture.objective import GainSpace, make_objective, make_optimizer, make_step
from diffcapture.pytree import placed_abstract
from diffcapture.requirements import REQUIREMENTS
from diffcapture.scenario import Scenario, require
from diffcapture.tune_options import TuneOptions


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
        params = self.space.unflatten(np.asarray(flat))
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


class Tuner:
    """A compiled tuning step for one scenario, search space and batch shape.

    `Tuner(bundle, options).run(starts, ics)` tunes S starts (a Gains batch with leading
    axis S) on N target initial states; another run with the same S and N reuses the
    compiled step. `evaluate(gains_batch, ics)` scores gain sets with the same compiled
    step (no update), e.g. the grid's best set as a reference line.
    """

    def __init__(self, bundle: ModelBundle, options: TuneOptions = TuneOptions(), *,
                 dtype=None, alpha: float = 1.0, differentiated_s: float | None = None):
        self.bundle = bundle
        self.options = options
        if options.gradient == "reverse" and bundle.scenario.simulation.dynamics == "fused":
            warnings.warn("reverse-mode gradients through simulation.dynamics = 'fused' "
                          "compile for minutes and run about 14 times slower a step than "
                          "through 'mjx' (docs/benchmarks.md); use the default dynamics "
                          "or gradient = 'forward'", stacklevel=2)
        self.dtype = dtype or jnp.result_type(float)
        self.space = GainSpace(bundle.scenario.arms.n_arms, options.per_arm,
                               options.tune_base_pd)
        # alpha: CVaR level over the ICs (1: their mean); differentiated_s: truncated
        # gradients (`objective.make_objective`).
        self.objective = make_objective(bundle, self.space, options, alpha=alpha,
                                        differentiated_s=differentiated_s)
        self.optimizer = make_optimizer(options)
        self._step = jax.jit(make_step(self.objective, self.optimizer, options.gradient,
                                       options.forward_primal))
        self._compiled = {}
        self.compile_s = 0.0

    def _prepare(self, starts: Gains, ics: TargetInitialState):
        starts = jax.tree_util.tree_map(lambda x: jnp.asarray(x, self.dtype), starts)
        if starts.impedance.m_T.ndim != 2:
            raise ScenarioError("starts must be a Gains batch with a leading start axis "
                                "(use control.stack_gains)")
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, self.dtype),
                                        self.space.encode(jax.device_get(starts)))
        ics = as_batch(ics, self.dtype)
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

    def lower_step(self, starts: Gains, ics: TargetInitialState,
                   sharding: jax.sharding.Sharding | None = None) -> jax.stages.Lowered:
        """One tuning iteration of these starts and initial states, lowered (no update is
        active). With `sharding`, every argument becomes an abstract value placed there,
        as in `Rollout.lower_chunk`: the program a GPU that is only described would run.
        Nothing runs."""
        starts, params, ics, opt_state = self._prepare(starts, ics)
        args = (params, opt_state, starts, ics, jnp.zeros(starts.impedance.m_T.shape[0], bool))
        if sharding is not None:
            args = placed_abstract(args, sharding)
        return self._step.lower(*args)

    def evaluate(self, gains: Gains, ics: TargetInitialState) -> dict[str, np.ndarray]:
        """The objective's metrics (loss, J, terms, penalty, margins, grads, ...) of each
        gain set in a batch, without any update."""
        starts, params, ics, opt_state = self._prepare(gains, ics)
        active = jnp.zeros(starts.impedance.m_T.shape[0], bool)
        step = self._get_compiled(params, opt_state, starts, ics, active)
        _, _, metrics = step(params, opt_state, starts, ics, active)
        return jax.device_get(metrics)

    def run(self, starts: Gains, ics: TargetInitialState,
            progress: Callable[[int, dict], None] | None = None, *,
            budget_s: float | None = None, clock: Callable[[], float] = time.perf_counter
            ) -> TuneResult:
        """Tunes every start for `options.iterations` gradient evaluations, or fewer
        with a wall-time budget: no iteration starts that the last one's time says would
        end past `budget_s` seconds of iterations (compilation not counted).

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
            if budget_s is not None and iteration_s and (
                    sum(iteration_s) + iteration_s[-1] > budget_s):
                break
            t0 = clock()
            params, opt_state, m = step(params, opt_state, starts, ics, jnp.asarray(live))
            m = jax.device_get(m)
            iteration_s.append(clock() - t0)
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
        ics = nominal_state(bundle.scenario)
    return tuner.run(starts, ics, progress)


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
    return load_gains(text, scenario)


def perturbed_starts(start: Gains, n: int, space: GainSpace, *, spread: float = 0.5,
                     seed: int = 0) -> Gains:
    """n starts: `start` itself, then n - 1 log-normal perturbations of its tuned gains
    (each log gain + spread * N(0, 1)), a multi-start around one known set."""
    require(isinstance(n, int) and n >= 1, "starts", "an integer >= 1", n)
    require(math.isfinite(spread) and spread >= 0, "spread", "a finite number >= 0", spread)
    base = space.encode(start)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        params = {k: v + (spread * rng.standard_normal(v.shape) if i else 0.0)
                  for k, v in base.items()}
        out.append(space.decode(params, start))
    return stack_gains(out)
