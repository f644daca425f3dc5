r"""`per_state`: chunked under vmap, differentiated from its gradient; against closed forms and differences.

References: $f(a, x, y) = a_0 \sum \sin(x) + a_1 (x \cdot y)^2$ and its derivatives in
closed form, batches below and above the chunk, the data batched or not; a model's
`upper` under `vmap` over more states than its chunk against central differences
(step sqrt(eps) * scale).
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momrisk_jax as mr
from momrisk_jax._batching import per_state

EPS = np.finfo(np.float64).eps
CHUNK = 8


def f(data, x, y):
    a = data["a"]
    return a[0] * jnp.sum(jnp.sin(x)) + a[1] * jnp.dot(x, y) ** 2


def grad_closed(a, x, y):
    dot = x @ y
    return a[0] * np.cos(x) + 2 * a[1] * dot * y, 2 * a[1] * dot * x


def hess_xx_closed(a, x, y):
    return -a[0] * np.diag(np.sin(x)) + 2 * a[1] * np.outer(y, y)


g = per_state(f, CHUNK)
A = {"a": np.array([0.7, -0.3])}


def draws(batch, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(batch, 3)), rng.normal(size=(batch, 3))


@pytest.mark.parametrize("batch", [CHUNK, 3 * CHUNK + 1])
def test_values_and_derivatives_in_every_mode_match_the_closed_form(batch):
    x, y = draws(batch)
    want = np.array([float(f(A, a, b)) for a, b in zip(x, y)])
    tol = 64 * EPS
    np.testing.assert_allclose(jax.vmap(g, in_axes=(None, 0, 0))(A, x, y), want, rtol=tol, atol=tol)
    np.testing.assert_allclose(jax.jit(jax.vmap(g, in_axes=(None, 0, 0)))(A, x, y), want, rtol=tol, atol=tol)
    gx, gy = zip(*(grad_closed(A["a"], a, b) for a, b in zip(x, y)))
    for transform in (jax.grad, jax.jacfwd, jax.jacrev):
        dx, dy = jax.jit(jax.vmap(transform(g, argnums=(1, 2)), in_axes=(None, 0, 0)))(A, x, y)
        np.testing.assert_allclose(dx, np.stack(gx), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(dy, np.stack(gy), rtol=1e-12, atol=1e-12)
    hess = jax.jit(jax.vmap(jax.hessian(g, argnums=1), in_axes=(None, 0, 0)))(A, x, y)
    np.testing.assert_allclose(hess, np.stack([hess_xx_closed(A["a"], a, b) for a, b in zip(x, y)]), atol=1e-12)
    # Eagerly, one state, and grad of a sum over the vmapped batch (reverse mode through the rule).
    np.testing.assert_allclose(jax.grad(g, argnums=1)(A, x[0], y[0]), gx[0], rtol=1e-12, atol=1e-12)
    total = jax.grad(lambda x: jnp.sum(jax.vmap(g, in_axes=(None, 0, 0))(A, x, y)))(x)
    np.testing.assert_allclose(total, np.stack(gx), rtol=1e-12, atol=1e-12)


def test_batched_data_and_vmap_of_vmap():
    x, y = draws(2 * CHUNK + 2, seed=1)
    datas = {"a": np.array([[0.7, -0.3], [1.1, 0.4]])}
    out = jax.vmap(lambda d, x, y: jax.vmap(g, in_axes=(None, 0, 0))(d, x, y))(
        datas, x.reshape(2, -1, 3), y.reshape(2, -1, 3)
    )
    want = [[float(f({"a": datas["a"][i]}, a, b)) for a, b in zip(x.reshape(2, -1, 3)[i], y.reshape(2, -1, 3)[i])]
            for i in range(2)]
    np.testing.assert_allclose(out, want, rtol=64 * EPS, atol=64 * EPS)


def test_a_tangent_for_the_data_raises():
    x, y = draws(1, seed=2)
    with pytest.raises(mr.MomriskError, match="not in the model's own arrays"):
        jax.grad(lambda a: g({"a": a}, x[0], y[0]))(A["a"])


def test_a_models_upper_over_more_states_than_its_chunk_against_differences():
    problem = mr.load_problem(Path(__file__).resolve().parents[1] / "examples/problems/example1_state.toml")
    model = mr.risk_model(problem, 12)
    n = model.default_chunk + 6
    rng = np.random.default_rng(3)
    lo, hi = problem.state.low, problem.state.high
    states = lo + (hi - lo) * rng.uniform(0.1, 0.9, size=(n, lo.size))
    value, grad = jax.jit(jax.vmap(jax.value_and_grad(model.upper)))(states)
    one = jax.jit(model.upper)
    np.testing.assert_allclose(value[:: n // 5], [float(one(s)) for s in states[:: n // 5]], rtol=0, atol=1e-12)
    h = np.sqrt(EPS) * np.maximum(1.0, np.abs(states))
    for i in range(0, n, n // 5):
        for k in range(lo.size):
            step = np.zeros(lo.size)
            step[k] = h[i, k]
            fd = (float(one(states[i] + step)) - float(one(states[i] - step))) / (2 * h[i, k])
            assert abs(fd - grad[i, k]) <= 1e-5 * max(1.0, abs(fd)), (i, k, fd, grad[i, k])
