"""Cells: a Chebyshev series re-expanded on a grid of cells (`_cells.split`), and models that read them.

References: the original series evaluated by numpy (`chebval`, `chebval2d`,
`chebval3d`) at seeded random points, against each cell's short series there,
within the bound `split` reports; a model on cells against the same model
without (one polynomial, two evaluations), against a seeded Monte Carlo (3
standard errors) and its gradient against central differences.
"""

import dataclasses
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr
from momrisk_jax._cells import locate, split

EX1 = Path(__file__).resolve().parents[1] / "examples/problems/example1_state.toml"
EPS = np.finfo(np.float64).eps
D = 16
PATH = np.stack([np.linspace(-0.45, 0.45, 7), np.linspace(-0.75, -0.25, 7)], axis=1)


def _bump(centre, width, order):
    # A function that changes on a scale `width` of [-1, 1]: a long series over the
    # whole interval, a short one over a cell of about that width.
    return C.chebinterpolate(lambda x: np.exp(-(((x - centre) / width) ** 2)) * np.cos(3 * x), order)


def _series(axes, seed):
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(2):
        row = np.zeros(())
        for _ in range(2):
            factors = [_bump(rng.uniform(-0.8, 0.8), rng.uniform(0.15, 0.3), 60) for _ in range(axes)]
            term = factors[0]
            for f in factors[1:]:
                term = np.multiply.outer(term, f)
            row = row + rng.normal() * term
        rows.append(row)
    return np.stack(rows)


def _evaluate(tensor, x):
    return np.array([{1: C.chebval, 2: C.chebval2d, 3: C.chebval3d}[len(x)](*x, t) for t in tensor])


@pytest.mark.parametrize("axes, counts", [(1, (8,)), (2, None), (2, (4, 4)), (3, (2, 2, 2))])
def test_cells_hold_the_series_within_their_bound(axes, counts):
    tensor = _series(axes, seed=axes)
    cells, grid, bound = split(tensor, counts)
    assert counts is None or grid == counts
    assert cells.shape[0] == np.prod(grid) and cells.shape[1] == 2
    # Shorter series, and a bound far below any risk a planner budgets.
    assert np.prod(cells.shape[2:]) * 1.5 <= np.prod(tensor.shape[1:]) and 0 < bound < 1e-9
    rng = np.random.default_rng(7)
    points = np.concatenate([rng.uniform(-1, 1, size=(300, axes)), [[-1.0] * axes, [1.0] * axes, [0.0] * axes]])
    worst = 0.0
    for t in points:
        cell, u = locate(jnp.asarray(t), grid)
        local = _evaluate(cells[int(cell)], np.asarray(u))
        worst = max(worst, np.abs(local - _evaluate(tensor, t)).max())
    assert worst <= bound


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    axes=st.integers(1, 2),
    order=st.integers(8, 70),
    decay=st.floats(0.3, 1.0),
    scale=st.floats(1e-3, 1e3),
    levels=st.integers(1, 3),
    seed=st.integers(0, 2**16),
)
def test_every_cell_is_within_the_bound_of_the_series(axes, order, decay, scale, levels, seed):
    # Random series (coefficients decaying like decay^k, of any size) on forced cells:
    # at random points of every cell the cell's series is within `bound` of numpy's
    # value of the whole series.
    rng = np.random.default_rng(seed)
    shape = (2,) + (order + 1,) * axes
    k = sum(np.indices(shape[1:]))
    tensor = scale * rng.normal(size=shape) * decay**k
    cells, grid, bound = split(tensor, (2**levels,) * axes)
    assert grid == (2**levels,) * axes
    for t in rng.uniform(-1, 1, size=(40, axes)):
        cell, u = locate(jnp.asarray(t), grid)
        error = np.abs(_evaluate(cells[int(cell)], np.asarray(u)) - _evaluate(tensor, t)).max()
        # numpy's own evaluation of the whole series rounds too (a few ulps of its 1-norm).
        assert error <= bound + 8 * order * axes * EPS * np.abs(tensor).sum(), (error, bound)


def test_short_series_are_not_split():
    # Below _CELL_MIN floats per series a gather would cost more than it saves.
    assert split(np.ones((2, 20, 20))) is None


def test_locate_puts_edges_in_the_upper_cell_and_clips_outside():
    t = jnp.array([-1.0, -0.5, 0.2, 1.0, 1.5])
    cells, u = jax.jit(jax.vmap(lambda x: locate(x[None], (4,))))(t)
    np.testing.assert_array_equal(cells, [0, 1, 2, 3, 3])
    np.testing.assert_allclose(u[:, 0], [-1.0, -1.0, -0.2, 1.0, 3.0], atol=4 * EPS)
    np.testing.assert_allclose(jax.grad(lambda x: locate(x[None], (4,))[1][0])(0.3), 4.0)


@pytest.fixture(scope="module")
def problem():
    return mr.load_problem(EX1)


@pytest.fixture(scope="module")
def pair(problem):
    return mr.advanced.RiskModel(problem, D, cells=(8, 8), method="paper"), mr.advanced.RiskModel(problem, D, cells=False, method="paper")


def _bounds(m, s):
    b = m.bounds(s)
    return jnp.stack([b.lower, b.upper])


def test_a_model_on_cells_gives_the_bounds_of_one_without(pair):
    celled, whole = pair
    assert celled.cells == (8, 8) and whole.cells is None
    assert max(celled.orders) < min(whole.orders) and float(celled.expectation.truncation) < 1e-9
    tolerance = float(celled.expectation.truncation + whole.expectation.truncation) + 1e-12
    got = np.asarray(jax.jit(jax.vmap(_bounds, in_axes=(None, 0)))(celled, jnp.asarray(PATH)))
    ref = np.asarray(jax.vmap(lambda s: _bounds(whole, s))(jnp.asarray(PATH)))
    np.testing.assert_allclose(got, ref, atol=tolerance, rtol=0)
    np.testing.assert_allclose(np.asarray(_bounds(celled, jnp.asarray(PATH[2]))), got[2], atol=1e-14, rtol=0)


def test_a_model_on_cells_brackets_monte_carlo(problem, pair):
    celled, _ = pair
    for seed, state in enumerate(PATH[2:5]):
        estimate, se = mr.monte_carlo(problem, 100_000, seed=seed, state=state)
        lower, upper = np.asarray(_bounds(celled, jnp.asarray(state)))
        assert lower - 3 * se - 1e-12 <= estimate <= upper + 3 * se + 1e-12, (lower, estimate, upper, se)


def test_a_model_on_cells_has_the_gradient_of_finite_differences(pair):
    celled, _ = pair
    s = jnp.array([0.013, -0.561])  # inside a cell, off its edges by more than the step
    grad = np.asarray(jax.jit(jax.grad(celled.upper))(s))
    h = np.sqrt(EPS) * 1.0
    for i in range(2):
        e = np.eye(2)[i] * h
        fd = (float(celled.upper(s + e)) - float(celled.upper(s - e))) / (2 * h)
        np.testing.assert_allclose(grad[i], fd, rtol=1e-6, atol=1e-7)


def test_models_on_the_same_cells_share_one_compilation(problem, pair):
    celled, _ = pair
    (c,) = problem.constraints
    other = dataclasses.replace(problem, constraints=(dataclasses.replace(c, lower=-0.12),))
    second = mr.advanced.RiskModel(other, D, orders=celled.orders, cells=celled.cells, method="paper")
    assert jax.tree_util.tree_structure(second) == jax.tree_util.tree_structure(celled)
    f = jax.jit(eqx.debug.assert_max_traces(lambda m, s: m.upper(s), max_traces=1))
    f(celled, jnp.asarray(PATH[3])), f(second, jnp.asarray(PATH[3]))
    stacked = mr.advanced.stack_models([celled, second])
    uppers = jax.vmap(lambda m: m.upper(jnp.asarray(PATH[3])))(stacked)
    np.testing.assert_allclose(uppers, [celled.upper(jnp.asarray(PATH[3])), second.upper(jnp.asarray(PATH[3]))],
                               atol=1e-14, rtol=0)


@pytest.mark.parametrize("cells, match", [(True, "cells must be None, False"), ((3, 3), "powers of two")])
def test_bad_cells_are_named(problem, cells, match):
    with pytest.raises(mr.MomriskError, match=match):
        mr.advanced.RiskModel(problem, D, cells=cells, method="paper")
