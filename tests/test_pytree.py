"""The transform contract: a model is a pytree that crosses jit, traces once per structure, stacks and vmaps.

References: each stacked or re-used model against its own single evaluation, and
against a seeded Monte Carlo of its own problem (3 standard errors); the per-step
Jacobian against central differences and against jacfwd of the whole trajectory.
"""

import dataclasses
import inspect
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momrisk_jax as mr

EX1 = Path(__file__).resolve().parents[1] / "examples/problems/example1_state.toml"
D = 12
STATES = np.array([[-0.15, -0.58], [0.05, -0.47], [0.3, -0.7]])
EPS = np.finfo(np.float64).eps


def variant(problem, lower, noise, a):
    """Example 1 with another interval end, noise half-width and Beta(a, 4) for q: numbers only."""
    (c,) = problem.constraints
    w = mr.uniform(-noise, noise)
    variables = {**problem.variables, "x1": w, "x2": w, "q": mr.beta(a, 4.0)}
    return dataclasses.replace(problem, constraints=(dataclasses.replace(c, lower=lower),), variables=variables)


@pytest.fixture(scope="module")
def problems():
    base = mr.load_problem(EX1)
    return [variant(base, -0.1, 0.05, 4.0), variant(base, -0.12, 0.04, 3.0), variant(base, -0.08, 0.05, 5.0)]


@pytest.fixture(scope="module")
def models(problems):
    first = mr.advanced.RiskModel(problems[0], D, method="paper")
    return [first] + [mr.advanced.RiskModel(p, D, orders=first.orders, method="paper") for p in problems[1:]]


def _pair(b):
    return np.array([float(b.lower), float(b.upper)])


def _brackets_monte_carlo(problem, state, bounds, seed):
    estimate, se = mr.monte_carlo(problem, 100_000, seed=seed, state=state)
    lower, upper = _pair(bounds)
    assert lower - 3 * se - 1e-12 <= estimate <= upper + 3 * se + 1e-12, (lower, estimate, upper, se)


def test_models_of_one_structure_share_one_compilation(problems, models):
    # Numbers differ (interval end, noise width, q's law); the structure does not.
    assert len({jax.tree_util.tree_structure(m) for m in models}) == 1
    f = jax.jit(eqx.debug.assert_max_traces(lambda m, s: m.bounds(s), max_traces=1))
    for i, (p, m) in enumerate(zip(problems, models)):
        for j, s in enumerate(STATES):
            b = f(m, s)
            np.testing.assert_allclose(_pair(b), _pair(m.bounds(s)), rtol=0, atol=1e-14)
            _brackets_monte_carlo(p, s, b, seed=10 * i + j)
    # Different numbers give different bounds: the arrays are inputs, not constants.
    assert len({tuple(_pair(f(m, STATES[0]))) for m in models}) == len(models)


def test_vmap_over_stacked_models_gives_each_models_bounds(models):
    stacked = mr.advanced.stack_models(models)
    assert stacked.tail_mass.shape == (len(models),)
    out = jax.jit(jax.vmap(lambda m, s: m.bounds(s), in_axes=(0, None)))(stacked, STATES[1])
    assert out.lower.shape == (len(models),)
    for k, m in enumerate(models):
        np.testing.assert_allclose([out.lower[k], out.upper[k]], _pair(m.bounds(STATES[1])), rtol=0, atol=1e-14)
    # The same by tree_map(jnp.stack), as the ecosystem does it.
    again = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *models)
    both = jax.vmap(lambda m, s: m.bounds(s), in_axes=(0, None))(again, STATES[1])
    np.testing.assert_allclose(both.upper, out.upper, rtol=0, atol=0)


def test_models_of_another_structure_say_how_to_stack(problems, models):
    other = mr.advanced.RiskModel(problems[1], D, orders=(5, 5), method="paper")
    with pytest.raises(mr.MomriskError, match="orders=models\\[0\\].orders"):
        mr.advanced.stack_models([models[0], other])
    with pytest.raises(mr.MomriskError, match="at least one"):
        mr.advanced.stack_models([])


def test_a_bound_method_jits_too(models):
    m = models[0]
    np.testing.assert_allclose(_pair(jax.jit(m.bounds)(STATES[0])), _pair(m.bounds(STATES[0])), rtol=0, atol=1e-14)


def test_a_bound_method_is_compared_by_the_models_identity(models):
    # `jax.jit(model.bounds)` looks its function up by equality. An equinox bound method
    # compares every array of the model, eagerly (a JAX boolean, an equality compiled per
    # shape on first use); the models' methods compare as the model does, by identity.
    a, b = models[0], models[1]
    for name in ("bounds", "upper", "lower", "batch_bounds"):
        assert (getattr(a, name) == getattr(a, name)) is True, name
        assert (getattr(a, name) == getattr(b, name)) is False, name
        assert hash(getattr(a, name)) == hash(getattr(a, name)), name
    assert a.bounds.__name__ == "bounds" and a.bounds.__doc__ == type(a).bounds.__doc__
    assert list(inspect.signature(a.bounds).parameters) == ["state", "sqrt_cov", "throw"]
    # Every model class binds them so, those that override `bounds` (RiskModel, TiledModel) included.
    for cls in (mr.advanced.RiskModel, mr.advanced.TiledModel, mr.advanced.LocalModel):
        for name in ("bounds", "upper", "lower", "batch_bounds"):
            defined = next(vars(k)[name] for k in cls.__mro__ if name in vars(k))
            assert type(defined).__name__ == "_method", (cls.__name__, name)


def test_forced_orders_keep_the_bounds_certified(problems, models):
    # Cutting the expansion lower than the automatic orders adds the dropped tail.
    low = mr.advanced.RiskModel(problems[0], D, orders=(4, 4), method="paper")
    assert low.orders == (4, 4) and float(low.expectation.truncation) > float(models[0].expectation.truncation)
    for j, s in enumerate(STATES):
        b = low.bounds(s)
        assert float(b.lower) <= float(models[0].lower(s)) + 1e-14
        assert float(b.upper) >= float(models[0].upper(s)) - 1e-14
        _brackets_monte_carlo(problems[0], s, b, seed=100 + j)


def test_per_step_bounds_and_block_diagonal_jacobian(models):
    m = models[0]
    path = jnp.stack([jnp.linspace(-0.3, 0.3, 5), jnp.linspace(-0.7, -0.4, 5)], axis=1)
    lower, upper, jac = jax.jit(lambda p: mr.per_step_bounds(m.bounds, p))(path)
    assert lower.shape == upper.shape == (5,) and jac.shape == (5, 2)
    # The whole Jacobian of upper(path) is block diagonal with these blocks.
    full = jax.jacfwd(lambda p: jax.vmap(m.upper)(p))(path)
    for t in range(5):
        np.testing.assert_allclose(full[t, t], jac[t], rtol=0, atol=1e-12)
        others = np.delete(np.asarray(full[t]), t, axis=0)
        assert np.all(others == 0.0)
    # ... and against central differences, step sqrt(eps) * scale.
    h = np.sqrt(EPS) * 1.0
    for t in range(5):
        for i in range(2):
            e = np.zeros(2)
            e[i] = h
            fd = (float(m.upper(path[t] + e)) - float(m.upper(path[t] - e))) / (2 * h)
            assert abs(fd - float(jac[t, i])) <= 1e-6 * max(1.0, abs(fd))
    np.testing.assert_allclose(upper, jax.vmap(m.upper)(path), rtol=0, atol=1e-14)


def test_per_state_models_of_one_structure_share_one_compilation(problems):
    # The closed loop's case (examples/mpc): a new estimate of the laws, a new model of
    # the default per-state kind, the same compiled program; each against its own truth.
    models = [mr.risk_model(p, 20, cover=mr.PerState()) for p in problems]
    assert len({jax.tree_util.tree_structure(m) for m in models}) == 1
    f = jax.jit(eqx.debug.assert_max_traces(lambda m, s: m.bounds(s), max_traces=1))
    for i, (p, m) in enumerate(zip(problems, models)):
        _brackets_monte_carlo(p, STATES[1], f(m, STATES[1]), seed=100 + i)
    assert len({tuple(_pair(f(m, STATES[1]))) for m in models}) == len(models)
