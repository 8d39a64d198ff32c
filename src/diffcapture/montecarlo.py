"""Monte Carlo over dispersions: the probability that a gain set captures the target when
its mass, inertia, centre of mass, tumble, contact and measurements are known only
roughly, with its statistical uncertainty.

Every sample runs with every gain set in ONE batch (`batch.run_batch`, resumable with a
cache folder), so the gain sets meet the same samples (common random numbers) and their
difference in success probability is judged from paired outcomes.

Intervals (95 %):
- a proportion k / n: Wilson's score interval, which stays inside [0, 1] and keeps its
  coverage near 95 % down to k = 0 or k = n, where the normal (Wald) interval collapses;
- the difference of two gain sets' success probabilities on the same samples: Newcombe's
  hybrid score interval for paired proportions (Newcombe 1998, Stat. Med. 17:2635,
  method 10), built from the two Wilson intervals and the phi correlation of the paired
  outcomes; it accounts for the pairing, which is what makes common random numbers pay.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import numpy as np

from diffcapture.batch import BatchRun, Progress, run_batch
from diffcapture.dispersions import Samples
from diffcapture.envelope import batch_feasible
from diffcapture.evaluation import Evaluation, evaluate, without_judging
from diffcapture.gains_io import gains_from_tables
from diffcapture.physics import scenario_with_physics
from diffcapture.requirements import REQUIREMENTS
from diffcapture.scenario import Scenario
from diffcapture.sweep import min_margin

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
QUANTILES = (0.0, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 1.0)
HALF_WIDTH_N = (100, 1000, 10000)


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson's score interval of a proportion k / n:
    (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), p = k / n."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # at k = 0 (k = n) the lower (upper) end is exactly 0 (1); rounding would leave ~1e-17
    lo = 0.0 if k <= 0 else max(0.0, centre - half)
    hi = 1.0 if k >= n else min(1.0, centre + half)
    return (lo, hi)


def paired_difference_interval(a: np.ndarray, b: np.ndarray, z: float = Z95) -> dict:
    """p_a - p_b and Newcombe's method-10 interval for two success vectors on the same
    samples. With n11 both succeed, n10 only a, n01 only b, n00 neither:
    phi = (n11 n00 - n10 n01) / sqrt((n11+n10)(n01+n00)(n11+n01)(n10+n00)) (0 when a
    margin is empty), (l_i, u_i) the Wilson intervals of p_a and p_b, and
    lower = D - sqrt((p_a-l_a)^2 - 2 phi (p_a-l_a)(u_b-p_b) + (u_b-p_b)^2),
    upper = D + sqrt((u_a-p_a)^2 - 2 phi (u_a-p_a)(p_b-l_b) + (p_b-l_b)^2)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    n = int(a.size)
    n11, n10 = int(np.sum(a & b)), int(np.sum(a & ~b))
    n01, n00 = int(np.sum(~a & b)), int(np.sum(~a & ~b))
    pa, pb = (n11 + n10) / n, (n11 + n01) / n
    la, ua = wilson_interval(n11 + n10, n, z)
    lb, ub = wilson_interval(n11 + n01, n, z)
    denom = (n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00)
    phi = (n11 * n00 - n10 * n01) / math.sqrt(denom) if denom > 0 else 0.0
    d = pa - pb
    lower = d - math.sqrt(max(0.0, (pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb)
                              + (ub - pb) ** 2))
    upper = d + math.sqrt(max(0.0, (ua - pa) ** 2 - 2 * phi * (ua - pa) * (pb - lb)
                              + (pb - lb) ** 2))
    return {"difference": d, "low": max(-1.0, lower), "high": min(1.0, upper),
            "both": n11, "only_first": n10, "only_second": n01, "neither": n00, "phi": phi,
            "method": "Newcombe hybrid score (paired, method 10)"}


def proportion(k: int, n: int) -> dict:
    lo, hi = wilson_interval(k, n)
    return {"k": int(k), "n": int(n), "p": k / n if n else float("nan"), "low": lo,
            "high": hi}


def half_width_table(p: float, ns: Sequence[int] = HALF_WIDTH_N) -> list[dict]:
    """The Wilson interval's half-width at the observed p for other sample counts: about
    z sqrt(p (1 - p) / N), i.e. ~1/sqrt(N); at p = 0 or 1 it is z^2 / (N + z^2), ~1/N."""
    out = []
    for n in ns:
        lo, hi = wilson_interval(p * n, n)
        out.append({"N": int(n), "half_width": (hi - lo) / 2,
                    "wald_half_width": Z95 * math.sqrt(p * (1 - p) / n)})
    return out


def quantiles(values: np.ndarray) -> dict:
    """Quantiles of the finite values, with how many were not finite (diverged: J = inf)."""
    v = np.asarray(values, float)
    finite = v[np.isfinite(v)]
    out = {"n_finite": int(finite.size), "n_not_finite": int(v.size - finite.size)}
    if finite.size:
        out.update({f"q{100 * q:g}": float(np.quantile(finite, q)) for q in QUANTILES})
        out["mean"] = float(finite.mean())
    return out


@dataclass
class MonteCarloResult:
    """Per gain set (in the order given), the evaluation of every sample."""

    scenario: Scenario
    samples: Samples
    names: list[str]
    tables: list[dict]
    evaluations: list[Evaluation]
    run: BatchRun
    duration: float

    @functools.cached_property
    def feasible(self) -> np.ndarray:
        """(n,) bool: the samples that one-sided contact could capture at all
        (`envelope.batch_feasible`, each sample's own target and initial state)."""
        return batch_feasible(self.scenario, self.samples.physics, self.samples.ics)

    def summary(self) -> dict[str, Any]:
        """Success probabilities, failure rates, quantiles and differences (JSON-ready).
        `success_if_feasible` is the success rate among the samples inside the impulse
        bound; `passed_outside_bound` counts passes outside it, which the bound (a
        necessary condition) says cannot happen, so anything but 0 flags a fault."""
        sets = {}
        feasible = self.feasible
        for name, ev in zip(self.names, self.evaluations):
            n = len(ev.passed)
            k = int(ev.passed.sum())
            success = proportion(k, n)
            sets[name] = {
                "success": success,
                "success_if_feasible": proportion(int(ev.passed[feasible].sum()),
                                                  int(feasible.sum())),
                "passed_outside_bound": int(ev.passed[~feasible].sum()),
                "half_width_vs_N": half_width_table(success["p"]),
                "failure_rates": {r: proportion(int((~ev.met[r]).sum()), n)
                                  for r in REQUIREMENTS if r not in ev.not_judged},
                "not_judged": list(ev.not_judged),
                "diverged": int(ev.diverged.sum()),
                "J": quantiles(ev.J),
                "margins": {r: quantiles(ev.margins[r]) for r in REQUIREMENTS
                            if r not in ev.not_judged},
                "min_margin": quantiles(np.where(np.isfinite(min_margin(ev)),
                                                 min_margin(ev), np.nan)),
            }
        diffs = []
        for i in range(len(self.names)):
            for j in range(i + 1, len(self.names)):
                d = paired_difference_interval(self.evaluations[i].passed,
                                               self.evaluations[j].passed)
                diffs.append({"first": self.names[i], "second": self.names[j], **d})
        return {"n_samples": self.samples.n, "seed": self.samples.seed,
                "duration_s": self.duration, "dispersed": self.samples.dispersed,
                "impulse_bound_feasible": proportion(int(feasible.sum()), len(feasible)),
                "gain_sets": sets, "differences": diffs}

    def worst(self, set_index: int = 0, k: int = 5) -> np.ndarray:
        """Indices of the k samples with the lowest minimum margin (diverged first)."""
        m = min_margin(self.evaluations[set_index])
        return np.argsort(np.where(np.isnan(m), -np.inf, m), kind="stable")[:k]

    def sample_scenario(self, i: int) -> Scenario:
        """A scenario whose own model and target motion are sample i, over the run's
        duration: `diffcapture nominal --scenario` of it reproduces the sample."""
        return sample_scenario(self.scenario, self.samples, i, self.duration)


def sample_scenario(scenario: Scenario, samples: Samples, i: int,
                    duration: float | None = None) -> Scenario:
    p = jax.tree_util.tree_map(lambda a: np.asarray(a)[i], samples.physics)
    s = scenario_with_physics(scenario, p)
    ic = jax.tree_util.tree_map(lambda a: float(np.asarray(a)[i]), samples.ics)
    s = s.replace(target_motion=dataclasses.replace(
        s.target_motion, vx_cm_s=100 * ic.vx, vy_cm_s=100 * ic.vy,
        rate_deg_s=math.degrees(ic.rate)))
    if duration is not None:
        s = s.replace(simulation=dataclasses.replace(s.simulation, duration=float(duration)))
    return s


def _take(ev: Evaluation, lo: int, hi: int) -> Evaluation:
    def part(v):
        if isinstance(v, dict):
            return {k: x[lo:hi] for k, x in v.items()}
        return v if v is None or isinstance(v, tuple) else v[lo:hi]

    return Evaluation(**{f.name: part(getattr(ev, f.name)) for f in dataclasses.fields(ev)})


def run_montecarlo(scenario: Scenario, samples: Samples,
                   gain_sets: Sequence[tuple[str, Mapping[str, Any]]], *,
                   duration: float | None = None, max_batch: int | None = None,
                   cache_dir: str | Path | None = None, progress: Progress | None = None,
                   devices=None, dtype=None,
                   not_judged: tuple[str, ...] = ()) -> MonteCarloResult:
    """Runs every sample with every gain set (name, gain tables) in one batch, set-major
    (element g * n + i is set g on sample i), and evaluates it. The requirements in
    `not_judged` (the hold, for a run shorter than the hold time that was asked for
    explicitly) count neither for nor against a sample's success."""
    n, g = samples.n, len(gain_sets)
    one = [jax.tree_util.tree_map(np.asarray, gains_from_tables(t, scenario))
           for _, t in gain_sets]
    gains = jax.tree_util.tree_map(lambda *xs: np.concatenate(
        [np.repeat(np.asarray(x, np.float64)[None], n, axis=0) for x in xs]), *one)
    tile = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda a: np.concatenate([np.asarray(a)] * g), tree)
    run = run_batch(scenario, gains, tile(samples.ics), physics=tile(samples.physics),
                    duration=duration, max_batch=max_batch, cache_dir=cache_dir,
                    progress=progress, devices=devices, dtype=dtype)
    ev = evaluate(run.result, scenario)
    if not_judged:
        ev = without_judging(ev, tuple(not_judged))
    return MonteCarloResult(
        scenario=scenario, samples=samples, names=[name for name, _ in gain_sets],
        tables=[dict(t) for _, t in gain_sets],
        evaluations=[_take(ev, j * n, (j + 1) * n) for j in range(g)], run=run,
        duration=run.result.duration)
