"""Descents on the searches' batched evaluator: steepest descent with a batched line
search (`line_search_descent`) along either the Tuner's forward-mode gradient
(`tuner_gradient`) or the gradient of the Gaussian-smoothed objective estimated from
forward evaluations alone (`SmoothedGradient`). The gradient and hybrid methods of
`benchmarks/robust_tuning.py` and `experiments/gradient_probe.py` run on these; the
derivative-free searches are in `search`.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import numpy as np

from diffcapture.conditions import TargetInitialState
from diffcapture.search import PopulationEvaluator, SearchTrace, run_to_budget
from diffcapture.search_box import gains_of, space_box
from diffcapture.tune_options import SMOOTHING_RANGE, smoothing_in_range


def tuner_gradient(tuner, evaluate: PopulationEvaluator, ics: TargetInitialState
                   ) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """The Tuner's objective and gradient on flat log gains (S, P) of `evaluate`'s space:
    flat -> (loss (S,), grad (S, P)), the gradient flattened in `space.names` order, for
    `line_search_descent` and for comparing gradients on the host."""
    def gradient(flat):
        m = tuner.evaluate(gains_of(evaluate.space, flat, evaluate.fixed), ics)
        return (np.asarray(m["loss"], float),
                np.asarray(tuner.space.flatten(jax.device_get(m["grads"])), float))

    return gradient


class SmoothedGradient:
    """The gradient of the objective smoothed by a Gaussian of `sigma` (log-gain units) on
    flat log gains, estimated from forward evaluations alone: at each point x of (S, P),
    with `pairs` antithetic draws e_k ~ N(0, I),

        g(x) = sum_k (f(x + sigma e_k) - f(x - sigma e_k)) e_k / (2 sigma K),

    K the pairs whose two losses are finite (a diverged or non-finite one drops its pair;
    with none left the gradient is NaN, which `line_search_descent` treats as unusable).
    x and its 2 `pairs` neighbours go through `evaluate` in one batch; neighbours that leave
    `space_box(space, box)` are clipped to it. Clipping alone would shrink the estimate
    near a face (at a face, to half the slope: only one point of a pair moves in that
    coordinate), so coordinate i is divided by its expected shrinkage

        c_i = Phi(a_i) + Phi(b_i) - 1 = E[e (clip(e, -b_i, a_i) - clip(-e, -b_i, a_i))] / 2,

    a_i and b_i x's distances to the upper and lower face in units of sigma
    (`clip_shrinkage`). Then for an objective that is affine over x's neighbourhood the
    estimate's mean is its gradient wherever x lies in the box; more than 5 sigma from
    both faces c_i is 1 to within 6e-7, so the interior estimate is the plain formula
    above. (Reflecting the points instead would estimate a zero slope across the face x
    sits on, and could never move it inwards.) The draws come from numpy's PCG64 keyed by
    `seed` and advance with each call, so a seed repeats the sequence. After each call
    `neighbours` holds the points it evaluated around x and their losses
    ((S 2 pairs, P), (S 2 pairs,)), so that a descent can count a neighbour that happened
    to be better than x among what its search found.

    Why: the 60 s capture's objective is only piecewise smooth. Its pathwise (autodiff)
    gradient is exact but holds over less than 1e-5 in log-gain units, while the
    objective's useful trend shows at steps of about 0.01-0.05 (docs/robust-tuning.md,
    "Why Adam's steps ... fail"). Smoothing at that scale gives the trend's direction,
    the jumps included, and needs no differentiable objective, so it also works with the
    `cells` aggregate and the clip. `evaluations_per_point` (1 + 2 `pairs`) is what one
    call costs a point; `line_search_descent` reads it for its rollout count."""

    def __init__(self, evaluate: PopulationEvaluator, sigma: float, pairs: int,
                 seed: int = 0, box=None):
        if not smoothing_in_range(sigma, pairs):
            raise ValueError(f"smoothed gradient sigma {sigma!r} / pairs {pairs!r}: allowed "
                             f"{SMOOTHING_RANGE}")
        self.evaluate, self.sigma, self.pairs = evaluate, float(sigma), int(pairs)
        self.lo, self.hi = space_box(evaluate.space, box)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.evaluations_per_point = 1 + 2 * self.pairs
        self.neighbours = (np.empty((0, len(self.lo))), np.empty(0))

    def __call__(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """flat (S, P) -> (loss (S,), estimated gradient (S, P))."""
        x = np.asarray(flat, float)
        S, P = x.shape
        e = self.rng.standard_normal((S, self.pairs, P))
        pts = np.concatenate([x[:, None, :], np.clip(x[:, None, :] + self.sigma * e,
                                                     self.lo, self.hi),
                              np.clip(x[:, None, :] - self.sigma * e, self.lo, self.hi)],
                             axis=1)
        f = np.asarray(self.evaluate(pts.reshape(-1, P))["loss"], float).reshape(S, -1)
        self.neighbours = (pts[:, 1:].reshape(-1, P), f[:, 1:].ravel())
        f0, fp, fm = f[:, 0], f[:, 1:1 + self.pairs], f[:, 1 + self.pairs:]
        ok = np.isfinite(fp) & np.isfinite(fm)
        diff = np.where(ok, fp, 0.0) - np.where(ok, fm, 0.0)  # inf - inf never formed
        used = ok.sum(1)
        shrink = clip_shrinkage(x, self.lo, self.hi, self.sigma)
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.einsum("sk,skp->sp", diff, e) / (2 * self.sigma * used[:, None] * shrink)
        return f0, np.where(used[:, None] > 0, g, np.nan)


def clip_shrinkage(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, sigma: float
                   ) -> np.ndarray:
    """c = Phi(a) + Phi(b) - 1 per coordinate of x (any shape ending in P): the factor by
    which clipping x +- sigma e (e ~ N(0, I)) to [lo, hi] shrinks the mean of the
    antithetic estimate of an affine objective's slope, a = (hi - x) / sigma and
    b = (x - lo) / sigma (a point outside the box counts as on its face). It lies in
    (0, 1]: 1/2 on a face of a box much wider than sigma, 1 far inside.

    Why it is exact: the + point moves sigma clip(e, -b, a) and the - point sigma
    clip(-e, -b, a); by the symmetry of e the mean of e times their difference is
    2 E[e clip(e, -b, a)], and integrating e^2 phi(e) by parts over (-b, a) leaves
    Phi(a) - Phi(-b). Cross terms vanish since the coordinates' draws are independent."""
    a = np.maximum(hi - x, 0.0) / sigma
    b = np.maximum(x - lo, 0.0) / sigma
    erf = np.vectorize(math.erf, otypes=[float])
    return 0.5 * (erf(a / math.sqrt(2)) + erf(b / math.sqrt(2)))


def line_search_descent(evaluate: PopulationEvaluator,
                        gradient: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                        starts: np.ndarray, budget_s: float,
                        steps: tuple[float, ...] = (0.01, 0.03, 0.1), shrink: float = 3.0,
                        trace: SearchTrace | None = None, box=None, **kw) -> SearchTrace:
    """Steepest descent with a batched line search, from flat starts (S, P), until the
    budget. Each step takes the objective and its gradient at the S points
    (`gradient(flat) -> (loss (S,), grad (S, P))`, e.g. the Tuner's forward mode), then
    evaluates x - h * scale * g / |g| for every h of `steps` (log-gain units, clipped to
    `space_box` of `box`) at all S points in one batched forward evaluation. A point moves to its
    best candidate if that is lower than where it is, else its scale shrinks by
    `shrink`.

    Why not a fixed step (Adam): the objective of a 60 s capture is only piecewise
    smooth. At a set CMA-ES found, its exact gradient held over less than 1e-5 along -g,
    and the objective fell only between steps of about 0.01 and 0.05
    (docs/robust-tuning.md, "Why Adam's steps ... fail"). The gradient gives a
    direction; the batch tries several step sizes along it for the cost of one forward
    evaluation. What one gradient call costs a point, in rollouts of every objective
    state, is the gradient's `evaluations_per_point` if it has one (`SmoothedGradient`),
    else 1 (the Tuner's forward mode), for the trace's rollout count. The gradient's
    `neighbours` (points and losses it evaluated besides x, if it has them) go into the
    trace with the candidates: a better neighbour counts as found, but the point still
    moves only along the line. `trace` continues an earlier search's trace (a hybrid's
    first phase); pass its last wall time and rollouts as `offset_s` and
    `offset_rollouts`."""
    if not steps or min(steps) <= 0 or not shrink > 1:
        raise ValueError(f"steps {steps!r} / shrink {shrink!r}: allowed steps > 0 and "
                         "shrink > 1")
    lo, hi = space_box(evaluate.space, box)
    x = np.array(starts, float)
    h = np.asarray(steps, float)
    scale = np.ones(len(x))
    trace = trace or SearchTrace("gradient + line search")
    gradient_evaluations = getattr(gradient, "evaluations_per_point", 1)

    def step(k):
        loss, g = gradient(x)
        loss, g = np.asarray(loss, float), np.asarray(g, float)
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        usable = np.isfinite(norm) & (norm > 0) & np.isfinite(loss)[:, None]
        d = np.where(usable, -g / np.where(usable, norm, 1.0), 0.0)
        cand = np.clip(x[:, None, :] + (h[None, :, None] * scale[:, None, None])
                       * d[:, None, :], lo, hi)
        cl = evaluate(cand.reshape(-1, x.shape[1]))["loss"].reshape(len(x), len(h))
        best = np.argmin(cl, axis=1)
        best_loss = cl[np.arange(len(x)), best]
        better = best_loss < np.where(np.isfinite(loss), loss, np.inf)
        here = x.copy()
        x[better] = cand[better, best[better]]
        scale[~better] /= shrink
        n = len(x) * evaluate.n_ics * (gradient_evaluations + len(h))
        near, near_loss = getattr(gradient, "neighbours", (here[:0], loss[:0]))
        return (n, np.concatenate([loss, cl.ravel(), near_loss]),
                np.concatenate([here, cand.reshape(-1, x.shape[1]), near]))

    return run_to_budget(step, budget_s, trace, **kw)
