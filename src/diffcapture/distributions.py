"""One distribution of a Monte-Carlo dispersion spec: its kind, its numbers, and its
random draws (host side, numpy float64; `dispersions` validates a spec and draws every
parameter's values with these).

The truncated normal is drawn by its inverse CDF, from the side of the mean where the
tail is thinner, and in logarithms where the window lies so far out (beyond ~37
standard deviations) that the normal CDF underflows, so that its draws stay at the
window's end nearer the mean however far out the window is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np
from scipy import special

DISTRIBUTIONS = {
    "fixed": ("value",),
    "normal": ("mean", "std"),
    "uniform": ("low", "high"),
    "log_uniform": ("low", "high"),
    "truncated_normal": ("mean", "std", "low", "high"),
}


@dataclass(frozen=True)
class Distribution:
    """One parameter's distribution: `kind` in DISTRIBUTIONS and its numbers."""

    kind: str
    params: Mapping[str, float]

    def describe(self) -> str:
        return self.kind + "(" + ", ".join(f"{k}={v:g}" for k, v in self.params.items()) + ")"


def draw(dist: Distribution, rng: np.random.Generator, shape) -> np.ndarray:
    """Values of one distribution, float64 (integers for an integer uniform)."""
    p = dist.params
    if dist.kind == "fixed":
        return np.full(shape, p["value"])
    if dist.kind == "normal":
        return rng.normal(p["mean"], p["std"], shape)
    if dist.kind == "uniform":
        return rng.uniform(p["low"], p["high"], shape)
    if dist.kind == "log_uniform":
        return np.exp(rng.uniform(math.log(p["low"]), math.log(p["high"]), shape))
    # truncated normal by inverse CDF on the side of the mean where the tail is thinner
    # (the mirror image for a window above the mean), which keeps ndtri away from 1.
    mu, sd = p["mean"], p["std"]
    a, b = (p["low"] - mu) / sd, (p["high"] - mu) / sd
    sign = 1.0
    if a > 0:
        a, b, sign = -b, -a, -1.0
    if special.ndtr(b) >= np.finfo(np.float64).tiny:
        u = rng.uniform(special.ndtr(a), special.ndtr(b), shape)
        z = np.clip(special.ndtri(u), a, b)
    else:
        # The whole window lies more than ~37 standard deviations out, where ndtr
        # underflows: the same inverse CDF in logarithms, u = Phi(b) (1 - v (1 - Phi(a) /
        # Phi(b))) with v uniform on [0, 1).
        log_a, log_b = special.log_ndtr(a), special.log_ndtr(b)
        v = rng.uniform(0.0, 1.0, shape)
        z = np.clip(special.ndtri_exp(log_b + np.log1p(v * np.expm1(log_a - log_b))), a, b)
    return mu + sign * sd * z


def draw_integer(dist: Distribution, rng: np.random.Generator, n: int) -> np.ndarray:
    """n int32 values of a fixed or uniform distribution over whole numbers (low..high,
    both included)."""
    if dist.kind == "fixed":
        return np.full(n, int(dist.params["value"]), np.int32)
    return rng.integers(int(dist.params["low"]), int(dist.params["high"]), n,
                        endpoint=True).astype(np.int32)
