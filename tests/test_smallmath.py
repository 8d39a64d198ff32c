"""The unrolled products of diffcapture.smallmath against numpy's, to the rounding bound
of a length-k sum (k eps sum |a_j x_j|), with broadcasting as the step uses it."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from diffcapture.smallmath import dot, every, matvec, smallest, total

EPS = np.finfo(np.float64).eps


def _within_sum_bound(got, want, terms_abs, k):
    bound = k * EPS * terms_abs
    assert np.all(np.abs(np.asarray(got) - want) <= bound), np.max(np.abs(got - want) - bound)


@pytest.mark.parametrize("a_shape,x_shape", [((2, 2), (2,)), ((2, 2), (4, 2)),
                                             ((3, 14), (14,)), ((2, 3, 14), (14,)),
                                             ((14, 14), (3, 14)), ((2, 14, 3), (2, 3))])
def test_matvec_is_the_matrix_product(a_shape, x_shape):
    rng = np.random.default_rng(0)
    A, x = rng.normal(size=a_shape), rng.normal(size=x_shape)
    want = np.einsum("...nk,...k->...n", A, x)
    terms = np.einsum("...nk,...k->...n", np.abs(A), np.abs(x))
    got = matvec(jnp.asarray(A), jnp.asarray(x))
    assert got.shape == want.shape
    _within_sum_bound(got, want, terms, a_shape[-1])


def test_dot_total_smallest_every():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 3, 1, 14)), rng.normal(size=(2, 1, 3, 14))
    got = dot(jnp.asarray(a), jnp.asarray(b))
    assert got.shape == (2, 3, 3)
    _within_sum_bound(got, (a * b).sum(-1), (np.abs(a) * np.abs(b)).sum(-1), 14)
    x = rng.normal(size=(8, 2))
    _within_sum_bound(total(jnp.asarray(x)), x.sum(0), np.abs(x).sum(0), 8)
    y = rng.normal(size=(2, 4))
    assert float(smallest(jnp.asarray(y))) == y.min()
    flags = np.ones(20, bool)
    assert bool(every(jnp.asarray(flags)))
    flags[13] = False
    assert not bool(every(jnp.asarray(flags)))


def test_mismatched_lengths_are_refused():
    with pytest.raises(ValueError, match="3 columns, x has 2"):
        matvec(jnp.ones((2, 3)), jnp.ones(2))
    with pytest.raises(ValueError, match="lengths 3 and 2"):
        dot(jnp.ones(3), jnp.ones(2))
