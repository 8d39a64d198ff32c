"""Searches over gain sets that widen the capture envelope, on one objective and one
batched evaluator: random search, CMA-ES (evosax, an optional dependency), and the
shared pieces (the evaluator, the trace, the budget loop) that the descents of
`descent` (gradient steps with a batched line search) and `tune.Tuner`'s Adam also run
on, each to the same wall-time budget.

The objective of a gain set is the tuner's (Eq. 15's J plus the Section 4.1 penalties,
actuator limits on, smooth saturation unless the clip is asked for) aggregated over a set
of target initial states by `objective.cvar` (alpha = 1: the mean). A search works in a
`GainSpace`'s flat log-gain coordinates, inside the box of `search_box.space_box`
(log-uniform over Table 2's family ranges by default, the rotational gains 10x the
translational ones, as in Table 2), from the box's centre or a warm start
(`search_box.start_params`). Every forward evaluation of a population x initial states
goes through `batch.run_batch` as one batch, so each generation of CMA-ES or each draw of
random search is one batched rollout.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.actuation import SATURATIONS
from diffcapture.batch import run_batch
from diffcapture.cmaes import UnitCMAES
from diffcapture.conditions import TargetInitialState, target_states
from diffcapture.control import Gains, make_gains
from diffcapture.cost import cost_eq15
from diffcapture.evaluation import evaluate
from diffcapture.objective import GainSpace, cvar, judged_margins, requirement_penalty
from diffcapture.scenario import Scenario
from diffcapture.search_box import gains_of, random_params, space_box
from diffcapture.tune_options import TuneOptions

# How a gain set's per-state scores become its objective (PopulationEvaluator).
AGGREGATES = ("cvar", "cells")


def cells_objective(cvar_value: np.ndarray, failed: np.ndarray) -> np.ndarray:
    """The "cells" objective: the number of initial states that fail some requirement,
    plus the CVaR squashed into [0, 1) by v / (1 + v) as the tie-breaker. A set that
    passes more states always scores lower; among sets that pass as many, the lower
    CVaR wins (the squash is increasing). Non-finite CVaR: inf. Searches that rank (CMA-ES)
    or take the minimum (random search) see the pass count first."""
    v = np.asarray(cvar_value, float)
    with np.errstate(invalid="ignore", over="ignore"):
        squashed = np.where(np.isfinite(v) & (v >= 0), v / (1.0 + v), np.nan)
    return np.where(np.isfinite(squashed), np.asarray(failed, float) + squashed, np.inf)


def objective_states(spec: str, scenario: Scenario) -> TargetInitialState:
    """The target initial states a robust objective averages over, by name:
    "table3" (the 30 cells of the Table 3 layout), "table3-feasible" (those the impulse
    bound of `diffcapture.envelope` allows at this scenario's pose: the others' penalties
    cannot be lowered by any gains, and in a mean or a CVaR they would outweigh the cells
    that can), "samples:N" (N states drawn over the layout's ranges, seed 1) or
    "cell:V0,W0" (one head-on state, V0 cm/s and W0 deg/s: can any gains pass this cell
    on its own?)."""
    from diffcapture.conditions import ic_samples, table3_layout
    from diffcapture.envelope import layout_feasible

    allowed = ("allowed \"table3-feasible\", \"table3\", \"samples:N\" with N >= 1 or "
               "\"cell:V0,W0\" with V0 > 0 (cm/s) and W0 finite (deg/s)")
    if spec in ("table3", "table3-feasible"):
        states = target_states(*table3_layout().states())
        if spec == "table3-feasible":
            keep = layout_feasible(scenario, table3_layout()).ravel()
            states = jax.tree_util.tree_map(lambda x: x[keep], states)
        return states
    if spec.startswith("cell:"):
        try:
            speed, rate = (float(v) for v in spec[len("cell:"):].split(","))
        except ValueError:
            speed, rate = math.nan, math.nan
        if not (speed > 0 and math.isfinite(speed) and math.isfinite(rate)):
            raise ValueError(f"ics: {spec!r} is out of range: {allowed}")
        return target_states(np.array([180.0]), np.array([speed]), np.array([rate]))
    n = spec[len("samples:"):] if spec.startswith("samples:") else ""
    if not (n.isdigit() and int(n) >= 1):
        raise ValueError(f"ics: {spec!r} is out of range: {allowed}")
    return ic_samples(int(n), seed=1, dtype=np.float64)


class PopulationEvaluator:
    """The robust objective of many gain sets, forward only: each set on every target
    initial state, all in one `run_batch` (smooth saturation, the tuner's), scored on the
    host as `objective.make_objective` scores them.

    `aggregate`: "cvar" (the default) is the CVaR at `alpha` over the states of J plus the
    requirement penalties, the tuner's objective; "cells" (`cells_objective`) puts the
    number of states passed first, for searches that widen the envelope and need no
    gradient.

    `saturation`: "smooth" (the default, the tuner's, so that a hybrid's two phases see
    one objective) or "clip", the physical saturation that the Table 3 and Monte-Carlo
    verdicts use. The two differ only where an actuator demands more than SMOOTH_KNEE
    of its limit, which is where tuned sets sit; a search that needs no gradient can
    rank on the clip and so on exactly what it will be judged by."""

    def __init__(self, scenario: Scenario, space: GainSpace, options: TuneOptions,
                 ics: TargetInitialState, *, alpha: float = 1.0, max_batch: int | None = None,
                 fixed: Gains | None = None, aggregate: str = "cvar",
                 saturation: str = "smooth"):
        if aggregate not in AGGREGATES:
            raise ValueError(f"aggregate: {aggregate!r} is not one of {', '.join(AGGREGATES)}")
        if saturation not in SATURATIONS:
            raise ValueError(f"saturation: {saturation!r} is not one of "
                             f"{', '.join(SATURATIONS)}")
        self.aggregate, self.saturation = aggregate, saturation
        self.scenario, self.space, self.options, self.alpha = scenario, space, options, alpha
        self.duration = float(scenario.simulation.duration if options.duration is None
                              else options.duration)
        self.ics = jax.tree_util.tree_map(lambda x: np.atleast_1d(np.asarray(x, float)), ics)
        self.n_ics = int(self.ics.vx.shape[0])
        self.max_batch = max_batch
        self.fixed = fixed if fixed is not None else make_gains(scenario)
        self.rollouts = 0

    def __call__(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """loss (n,): the objective (`aggregate`); cvar (n,): CVaR of J + P over the ICs;
        per_ic (n, N); pass_fraction (n,)."""
        n, N = len(flat), self.n_ics
        gains = gains_of(self.space, flat, self.fixed)
        gains = jax.tree_util.tree_map(lambda x: np.repeat(x, N, axis=0), gains)
        ics = jax.tree_util.tree_map(lambda x: np.tile(x, n), self.ics)
        run = run_batch(self.scenario, gains, ics, duration=self.duration,
                        max_batch=self.max_batch, saturation=self.saturation)
        self.rollouts += n * N
        loss, passed = self.score(run.result)
        loss = np.where(np.isfinite(loss), loss, np.inf).reshape(n, N)
        agg = np.asarray(cvar(jnp.asarray(loss), self.alpha))
        agg = np.where(np.isnan(agg), np.inf, agg)
        passed = passed.reshape(n, N)
        objective = agg if self.aggregate == "cvar" else cells_objective(
            agg, N - passed.sum(1))
        return {"loss": objective, "cvar": agg, "per_ic": loss,
                "pass_fraction": passed.mean(1)}

    def score(self, result) -> tuple[np.ndarray, np.ndarray]:
        """(J + P, passes every requirement) of every rollout of a result."""
        acc = result.accumulators_tree()
        J, _ = cost_eq15(acc, self.scenario, self.duration)
        # The tuner's margins: a run shorter than the hold time does not judge the hold.
        m = judged_margins(acc, self.scenario, self.duration)
        penalty = jax.vmap(lambda mi, ei: requirement_penalty(
            mi, ei, self.duration, self.options))(m, jnp.asarray(acc.excess))
        bad = np.asarray(result.diverged, bool)
        loss = np.where(bad, np.inf, np.asarray(J + penalty, float))
        return loss, np.asarray(jnp.all(m >= 0, -1)) & ~bad


@dataclass
class SearchTrace:
    """Best objective so far after each step of a search: wall_s (cumulative, after
    compilation), rollouts (cumulative), best; and the best flat parameters."""

    method: str
    wall_s: list[float] = field(default_factory=list)
    rollouts: list[int] = field(default_factory=list)
    best: list[float] = field(default_factory=list)
    best_params: np.ndarray | None = None
    compile_s: float = 0.0
    keep_top: int = 0
    top: list[tuple[float, np.ndarray]] = field(default_factory=list)

    def record(self, wall_s: float, rollouts: int, losses: np.ndarray, params: np.ndarray):
        """Adds one step's losses (n,) of params (n, P)."""
        if self.keep_top:
            self.top = sorted(self.top + [(float(v), np.array(p)) for v, p in
                                          zip(losses, params)], key=lambda t: t[0])
            self.top = self.top[:self.keep_top]
        i = int(np.argmin(losses))
        if not self.best or losses[i] < self.best[-1]:
            self.best_params = np.array(params[i])
        self.best.append(float(min(losses[i], self.best[-1] if self.best else math.inf)))
        self.wall_s.append(float(wall_s))
        self.rollouts.append(int(rollouts))


def run_to_budget(step: Callable[[int], tuple[int, np.ndarray, np.ndarray]],
                  budget_s: float, trace: SearchTrace, *,
                  clock: Callable[[], float] = time.perf_counter,
                  offset_s: float = 0.0, offset_rollouts: int = 0,
                  max_steps: int | None = None) -> SearchTrace:
    """Calls step(k) -> (rollouts, losses, params) until the budget: no step starts that
    the last step's time says would end past `budget_s` (the first always runs), and no
    more than `max_steps` steps if given."""
    elapsed, rollouts, last, k = offset_s, offset_rollouts, 0.0, 0
    while k == 0 or (elapsed + last <= budget_s and (max_steps is None or k < max_steps)):
        t0 = clock()
        n, losses, params = step(k)
        last = clock() - t0
        elapsed += last
        rollouts += n
        trace.record(elapsed, rollouts, losses, params)
        k += 1
    return trace


def random_search(evaluate: PopulationEvaluator, budget_s: float, population: int,
                  seed: int = 0, keep_top: int = 0, box=None, start=None,
                  **kw) -> SearchTrace:
    """Draws of `population` log-uniform sets in `box` (a `gain_box`), one batch each,
    until the budget; with `start` (flat (P,), `start_params`) the first draw's first set
    is it, so the search is never worse than where a warm-started method begins. The
    trace keeps the `keep_top` best sets (a hybrid's starts)."""
    trace = SearchTrace("random search", keep_top=keep_top)

    def step(k):
        params = random_params(evaluate.space, population, seed + k, box)
        if k == 0 and start is not None:
            params[0] = start
        return population * evaluate.n_ics, evaluate(params)["loss"], params

    return run_to_budget(step, budget_s, trace, **kw)


class CMAES(UnitCMAES):
    """CMA-ES (`cmaes.UnitCMAES`) in a space's box (`box`, a `gain_box`) scaled to
    [0, 1]^P, started at its centre, or at `start` (flat log gains (P,), `start_params`:
    a warm start from a set one has), with step `sigma` in those box units; candidates
    are clipped to the box before evaluation. `ask(with_start=True)` puts the start
    itself in place of the first candidate (mean injection), so that a warm-started
    search evaluates the set it began from. Needs the optional `evosax` package."""

    def __init__(self, space: GainSpace, population: int, seed: int = 0,
                 sigma: float = 0.25, box=None, start=None):
        self.lo, self.hi = space_box(space, box)
        self.start = None if start is None else np.asarray(start, float)
        centre = (None if start is None else
                  (np.asarray(start, float) - self.lo) / (self.hi - self.lo))
        super().__init__(self.lo.size, population, seed, sigma, centre)

    def ask(self, with_start: bool = False) -> np.ndarray:
        """The next generation's candidates as flat log gains (n, P); with `with_start`
        (and a start given) the first is the start, which `tell` then ranks with the
        others at its box position."""
        inject = with_start and self.start is not None
        z = super().ask(first=self.centre if inject else None)
        flat = self.lo + z * (self.hi - self.lo)
        if inject:
            flat[0] = self.start
        return flat

    @property
    def mean(self) -> np.ndarray:
        return self.lo + self.unit_mean * (self.hi - self.lo)


def cma_es(evaluate: PopulationEvaluator, budget_s: float, population: int,
           seed: int = 0, sigma: float = 0.25, keep_top: int = 0, box=None, start=None,
           **kw) -> SearchTrace:
    """CMA-ES (`CMAES` in `box`, from its centre or from `start`, compiled before the
    clock starts), one generation = one batched evaluation, until the budget; the trace
    keeps the `keep_top` best candidates (a hybrid's starts). A warm start is the first
    generation's first candidate, so the search is never worse than where it began."""
    opt = CMAES(evaluate.space, population, seed, sigma, box=box, start=start)
    t0 = time.perf_counter()
    opt.warm_up()
    trace = SearchTrace("CMA-ES", compile_s=time.perf_counter() - t0, keep_top=keep_top)

    def step(k):
        flat = opt.ask(with_start=k == 0)
        losses = evaluate(flat)["loss"]
        opt.tell(losses)
        return population * evaluate.n_ics, losses, flat

    return run_to_budget(step, budget_s, trace, **kw)


def table3_pass_counts(scenario: Scenario, gains: Gains, layout, *,
                      duration: float | None = None, max_batch: int | None = None
                      ) -> np.ndarray:
    """(n,) cells of the layout that pass every requirement, for each set of a Gains
    batch (per-arm sets allowed), with the actuators' physical clip: the batch of
    `sweep.run_applicability` (set-major, layout order), in one `run_batch`."""
    d, s, r = layout.states()
    n, m = int(np.asarray(gains.base_pd.kp_T).shape[0]), len(d)
    rep = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), m, axis=0), gains)
    ics = target_states(np.tile(d, n), np.tile(s, n), np.tile(r, n))
    run = run_batch(scenario, rep, ics, duration=duration, max_batch=max_batch)
    passed = evaluate(run.result, scenario).passed
    return np.asarray(passed).reshape(n, m).sum(1)


def cma_generation(evaluate: PopulationEvaluator, population: int, seed: int = 0,
                   sigma: float = 0.25) -> dict:
    """One ask-evaluate-tell generation (for tests and probes): the candidates (n, P),
    their losses and the updated mean, as flat log gains."""
    opt = CMAES(evaluate.space, population, seed, sigma)
    flat = opt.ask()
    losses = evaluate(flat)["loss"]
    opt.tell(losses)
    return {"params": flat, "loss": losses, "mean": opt.mean}
