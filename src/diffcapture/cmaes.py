"""CMA-ES on the unit cube [0, 1]^P (evosax, an optional dependency), told ranks rather
than raw losses, with its whole state as plain arrays so that a long search can be
checkpointed after every generation and resumed where it stopped.

Two searches run on it: `search.CMAES` (gain sets, in a gain space's box) and
`calibration_search` (the calibration's open modelling choices).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.errors import ScenarioError


def fitness_ranks(losses: np.ndarray) -> np.ndarray:
    """0 for the lowest loss, n - 1 for the highest (ties by position, non-finite last),
    computed in float64. Why: the "cells" objective puts a squashed CVaR v / (1 + v)
    behind the count, and for a large CVaR its steps are below float32's spacing (1.2e-7
    just below 2: one failed state with a CVaR of 1.0e6 or of 1.1e6 rounds to the same
    float32), so float32 fitness would tie sets that float64 tells apart; small integers
    are exact in float32."""
    v = np.asarray(losses, np.float64)
    order = np.argsort(np.where(np.isfinite(v), v, np.inf), kind="stable")
    ranks = np.empty(len(v), np.float64)
    ranks[order] = np.arange(len(v))
    return ranks


class UnitCMAES:
    """evosax's CMA-ES over [0, 1]^dims, started at `centre` (default the cube's centre)
    with step `sigma` in cube units; candidates are clipped to the cube. `ask()` gives
    (population, dims) points, `tell(losses)` ranks them (`fitness_ranks`: inf or NaN
    worst). `state_arrays()` and `load_state_arrays()` save and restore the search
    between generations (the distribution and the random key) as numpy arrays.
    `warm_up()` compiles ask and tell (twice: the state's types settle after the first
    tell) on made-up fitness, so that a timed search excludes it."""

    def __init__(self, dims: int, population: int, seed: int = 0, sigma: float = 0.25,
                 centre=None):
        from evosax.algorithms import CMA_ES

        if not (math.isfinite(sigma) and sigma > 0):
            raise ScenarioError(f"CMA-ES sigma = {sigma!r} is out of range: allowed a "
                                "finite number > 0 (box units; 0.25 by default)")
        if population < 2:
            raise ScenarioError(f"CMA-ES population = {population}: allowed >= 2")
        self.centre = (np.full(dims, 0.5) if centre is None
                       else np.clip(np.asarray(centre, float), 0.0, 1.0))
        self.es = CMA_ES(population_size=population, solution=jnp.zeros(dims))
        self.params = self.es.default_params.replace(std_init=jnp.asarray(sigma))
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        self.key, sub = jax.random.split(jax.random.key(self.seed))
        self.state = self.es.init(sub, jnp.asarray(self.centre, jnp.result_type(float)),
                                  self.params)
        self._asked = None

    def ask(self, first=None) -> np.ndarray:
        """The next generation's points in the cube (population, dims); with `first` (a
        point) in place of the first of them (mean injection: a warm-started search
        then scores the point it began from, and `tell` ranks it with the others)."""
        self.key, sub = jax.random.split(self.key)
        z, self._asked = self.es.ask(sub, self.state, self.params)
        self._z = np.clip(np.asarray(z, float), 0.0, 1.0)
        if first is not None:
            self._z[0] = np.clip(np.asarray(first, float), 0.0, 1.0)
        return self._z.copy()

    def tell(self, losses: np.ndarray) -> None:
        """Updates the distribution from the asked points' losses, as their ranks."""
        self.key, sub = jax.random.split(self.key)
        fitness = jnp.asarray(fitness_ranks(losses))
        self.state, _ = self.es.tell(sub, jnp.asarray(self._z, self._asked.mean.dtype),
                                     fitness, self._asked, self.params)

    @property
    def unit_mean(self) -> np.ndarray:
        return np.asarray(self.state.mean, float)

    def warm_up(self) -> None:
        for _ in range(2):
            z = self.ask()
            self.tell(np.linalg.norm(z - z.mean(0), axis=1))
        jax.block_until_ready(self.state.mean)
        self.reset()

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The search between generations (after a tell) as named numpy arrays."""
        leaves = jax.tree_util.tree_leaves(self.state)
        out = {f"state_{i}": np.asarray(x) for i, x in enumerate(leaves)}
        out["key"] = np.asarray(jax.random.key_data(self.key))
        out["shape"] = np.asarray([self.es.population_size, self.centre.size])
        return out

    def load_state_arrays(self, arrays) -> None:
        """Restores what `state_arrays` saved (same dims, population and sigma)."""
        leaves, treedef = jax.tree_util.tree_flatten(self.state)
        shape = [self.es.population_size, self.centre.size]
        if (np.asarray(arrays["shape"]).tolist() != shape
                or len(leaves) != sum(k.startswith("state_") for k in arrays)):
            raise ScenarioError("CMA-ES checkpoint: its state does not match this search "
                                "(another population or dimension)")
        restored = []
        for i, ref in enumerate(leaves):
            x = np.asarray(arrays[f"state_{i}"])
            if x.shape != np.shape(ref):
                raise ScenarioError("CMA-ES checkpoint: its state does not match this "
                                    "search (another population or dimension)")
            restored.append(jnp.asarray(x, jnp.asarray(ref).dtype))
        self.state = jax.tree_util.tree_unflatten(treedef, restored)
        self.key = jax.random.wrap_key_data(jnp.asarray(arrays["key"]))
        self._asked = None
