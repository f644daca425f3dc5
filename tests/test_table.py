"""`least_member`: the least member's bound at picked table entries, against numpy, on every path it takes.

References: the numpy minimum over (moment vector, member) of dot product plus
margin, per picked entry; its derivative against central differences (step
sqrt(eps) * scale) and against the derivative of the same minimum written with
`least` and a plain gather. Batches below and above the size where a CPU batch
switches from gathering to a loop over the states (`_GATHERED`), a batched table,
and vmap of vmap.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from momrisk_jax._reduce import least
from momrisk_jax._table import _GATHERED, least_member

EPS = np.finfo(np.float64).eps
GRID, J, E, K, R = (5, 4), 6, 7, 3, 2


def tables(seed: int):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(*GRID, J, E)), rng.uniform(0.0, 0.1, size=(*GRID, J))


def inputs(seed: int, batch: int):
    rng = np.random.default_rng(seed)
    index = rng.integers(0, np.prod(GRID), size=(batch, K))
    return index, rng.normal(size=(batch, K, R, E))


def numpy_least(table, margins, index, moments):
    flat, marg = table.reshape(-1, J, E), margins.reshape(-1, J)
    values = np.einsum("kje,kre->krj", flat[index], moments) + marg[index][:, None, :]
    return values.reshape(len(index), -1).min(axis=1)


def gathered_least(table, margins, index, moments):
    # The same minimum with a plain gather and `least` (its derivative is the reference's).
    flat, marg = jnp.asarray(table).reshape(-1, J, E), jnp.asarray(margins).reshape(-1, J)
    values = jnp.einsum("kje,kre->krj", flat[index], moments) + marg[index][:, None, :]
    return least(values.reshape(index.shape[0], -1))


@pytest.mark.parametrize("batch", [1, _GATHERED, 3 * _GATHERED + 5])
def test_the_least_member_is_the_numpy_minimum_eagerly_under_jit_and_vmap(batch):
    table, margins = tables(0)
    index, moments = inputs(1, batch)
    want = np.stack([numpy_least(table, margins, i, m) for i, m in zip(index, moments)])
    tol = 64 * EPS * np.max(np.abs(want))
    eager = np.stack([least_member(table, margins, jnp.asarray(i), jnp.asarray(m)) for i, m in zip(index, moments)])
    np.testing.assert_allclose(eager, want, rtol=0, atol=tol)
    f = jax.vmap(lambda i, m: least_member(table, margins, i, m))
    np.testing.assert_allclose(f(index, moments), want, rtol=0, atol=tol)
    np.testing.assert_allclose(jax.jit(f)(index, moments), want, rtol=0, atol=tol)
    # The table as a traced argument (a model passed into jit), not batched.
    g = jax.jit(jax.vmap(lambda t, g, i, m: least_member(t, g, i, m), in_axes=(None, None, 0, 0)))
    np.testing.assert_allclose(g(table, margins, index, moments), want, rtol=0, atol=tol)


def test_a_batched_table_and_vmap_of_vmap():
    (t0, g0), (t1, g1) = tables(2), tables(3)
    index, moments = inputs(4, 2 * (_GATHERED + 1))
    stacked = jax.vmap(lambda t, g, i, m: least_member(t, g, i, m))(
        jnp.stack([t0, t1]), jnp.stack([g0, g1]), index[:2], moments[:2]
    )
    np.testing.assert_allclose(stacked[1], numpy_least(t1, g1, index[1], moments[1]), rtol=0, atol=1e-13)
    nested = jax.jit(jax.vmap(jax.vmap(lambda i, m: least_member(t0, g0, i, m))))
    out = nested(index.reshape(2, -1, K), moments.reshape(2, -1, K, R, E)).reshape(-1, K)
    want = np.stack([numpy_least(t0, g0, i, m) for i, m in zip(index, moments)])
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-13)


@pytest.mark.parametrize("batch", [_GATHERED, 2 * _GATHERED + 1])
def test_its_derivative_in_either_mode_against_differences_and_a_plain_minimum(batch):
    table, margins = tables(5)
    index, moments = inputs(6, batch)
    weights = np.random.default_rng(7).normal(size=K)
    loss = lambda f: (lambda m, i: jnp.sin(f(table, margins, i, m)) @ weights)
    reverse = jax.jit(jax.vmap(jax.grad(loss(least_member))))(moments, index)
    forward = jax.jit(jax.vmap(jax.jacfwd(loss(least_member))))(moments, index)
    plain = jax.vmap(jax.grad(loss(gathered_least)))(moments, index)
    np.testing.assert_allclose(reverse, plain, rtol=0, atol=1e-12)
    np.testing.assert_allclose(forward, plain, rtol=0, atol=1e-12)
    # Central differences at a few coordinates of the first state (the minimum is
    # smooth there: its argmin is the same a step either way for these draws).
    m0, i0 = moments[0], index[0]
    h = np.sqrt(EPS) * np.max(np.abs(m0))
    f = lambda m: float(loss(least_member)(jnp.asarray(m), jnp.asarray(i0)))
    for c in [(0, 0, 0), (1, 1, 3), (2, 0, 6)]:
        step = np.zeros_like(m0)
        step[c] = h
        fd = (f(m0 + step) - f(m0 - step)) / (2 * h)
        assert abs(fd - reverse[0][c]) <= 1e-6 * max(1.0, abs(fd))
    # The second derivative: the least member is piecewise linear in the moments.
    hess = jax.hessian(loss(least_member))(jnp.asarray(m0), jnp.asarray(i0))
    want = jax.hessian(loss(gathered_least))(jnp.asarray(m0), jnp.asarray(i0))
    np.testing.assert_allclose(hess, want, rtol=0, atol=1e-12)


def test_a_tie_splits_the_derivative_as_least_does():
    table, margins = tables(8)
    index, moments = inputs(9, 1)
    i = jnp.asarray(index[0])
    # At the first entry: member 2 a copy of member 1, and these two the least (the
    # others' margins large, the second moment vector 0), so they tie.
    e = index[0, 0]
    flat = table.reshape(-1, J, E).copy()
    flat[e, 2] = flat[e, 1]
    marg = margins.reshape(-1, J).copy()
    marg[e] = 100.0
    marg[e, 1:3] = 0.0
    moments = moments[0].copy()
    moments[0, 0] = -5.0 * flat[e, 1] / np.linalg.norm(flat[e, 1]) ** 2
    moments[0, 1] = 0.0
    t, g = flat.reshape(table.shape), marg.reshape(margins.shape)
    got = jax.grad(lambda m: least_member(t, g, i, m)[0])(jnp.asarray(moments))
    want = jax.grad(lambda m: gathered_least(t, g, i, m)[0])(jnp.asarray(moments))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    np.testing.assert_allclose(got[0], [flat[e, 1], np.zeros(E)], rtol=0, atol=1e-14)
