"""TiledModel: bounds from overlapping tiles of the workspace, the same at any workspace size.

References: the disk obstacle's risk by 1-D quadratures of CDF differences (uniform
noise) and the noncentral chi-square CDF (Gaussian belief), from
`benchmarks/bench_tightness.py`, which does not use the library; central finite
differences for the gradient.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import momrisk_jax as mr

from tests.disk import EPS, L0, SIGMA, STATES, TOL, disk_problem, pair, truth, within  # noqa: F401

D = 12


@pytest.fixture(scope="module")
def uniform():
    problem, _ = disk_problem("uniform")
    return problem


@pytest.fixture(scope="module")
def tiled(uniform):
    return mr.advanced.TiledModel(within(uniform, 1.0), D)


@pytest.fixture(scope="module")
def tiled_large(uniform):
    return mr.advanced.TiledModel(within(uniform, 2.0), D)


@pytest.fixture(scope="module")
def belief():
    problem, kwargs = disk_problem("belief")
    return mr.advanced.TiledModel(within(problem, 1.0), D, **kwargs)


@pytest.fixture(scope="module")
def bounds_fn():
    # One compilation per model structure: the model is an argument.
    return jax.jit(lambda m, s: m.bounds(s)), jax.jit(lambda m, s, l: m.bounds(s, l))



def test_default_width_is_the_noise_half_width(tiled, belief):
    # Uniform noise on [-0.1, 0.1]; the belief's xi truncated to +-5 with L = 0.04 I.
    np.testing.assert_allclose(np.asarray(tiled.width), [0.1, 0.1], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(belief.width), [5 * SIGMA, 5 * SIGMA], rtol=1e-12)
    total, active = tiled.size
    assert total == 21 * 21 and 0 < active < total


@pytest.mark.parametrize("kind", ["uniform", "belief"])
def test_bounds_bracket_the_quadrature_truth(kind, tiled, belief, bounds_fn):
    model = tiled if kind == "uniform" else belief
    f = (lambda s: bounds_fn[0](model, s)) if kind == "uniform" else (lambda s: bounds_fn[1](model, s, L0))
    rng = np.random.default_rng(7)
    states = np.concatenate([STATES, rng.uniform(-0.5, 0.5, size=(5, 2))])
    for s in states:
        t = truth(kind, s)
        b = f(jnp.asarray(s))
        assert int(b.result._value) == int(mr.RESULTS.successful._value)
        lo, up = pair(b)
        assert lo - TOL <= t <= up + TOL, (s, lo, t, up)


def test_the_workspace_size_does_not_change_the_bounds(uniform, tiled, tiled_large, bounds_fn):
    # The grid is anchored at the origin: a state sees the same tiles in both workspaces
    # (each cell's series is cut from a grid sized by the tiles' common orders, which
    # may differ: so equal to the bound on the cut and its rounding).
    f = bounds_fn[0]
    cut = 2 * max(float(np.max(m.cell_truncation)) for m in (tiled, tiled_large))
    for s in STATES:
        np.testing.assert_allclose(pair(f(tiled_large, s)), pair(f(tiled, s)), rtol=0, atol=cut + 1e-13)
    # ... where one scaling for the whole workspace loosens as the workspace grows.
    s = jnp.asarray([0.42, 0.0])
    plain = [float(mr.advanced.RiskModel(within(uniform, h), D, method="paper").upper(s)) for h in (1.0, 2.0)]
    assert float(f(tiled, s).upper) < plain[0] < plain[1]


def test_far_from_the_obstacle_the_bound_is_exact(tiled, belief, bounds_fn):
    s = jnp.asarray([0.8, -0.7])
    assert pair(bounds_fn[0](tiled, s)).tolist() == [0.0, 0.0]
    # A Gaussian belief: the tail mass beyond +-5 sigma, and nothing else.
    lo, up = pair(bounds_fn[1](belief, s, L0))
    assert lo == 0.0 and up == pytest.approx(float(belief.tail_mass), rel=1e-12)


def test_jit_vmap_and_batches_agree_with_eager(tiled, bounds_fn):
    states = jnp.asarray(STATES)
    eager = np.array([pair(tiled.bounds(s)) for s in states])
    jitted = np.array([pair(bounds_fn[0](tiled, s)) for s in states])
    mapped = jax.jit(jax.vmap(lambda m, s: m.bounds(s), in_axes=(None, 0)))(tiled, states)
    batched = tiled.batch_bounds(states, chunk_size=3)
    np.testing.assert_allclose(jitted, eager, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.stack([mapped.lower, mapped.upper], 1), eager, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.stack([batched.lower, batched.upper], 1), eager, rtol=0, atol=1e-14)


@pytest.mark.parametrize("s", [[0.42, 0.03], [0.29, 0.16], [0.35, -0.05]])
def test_gradient_matches_central_differences(tiled, s):
    # States between tile centres, where the blend's weights move too.
    s = np.asarray(s)
    grad = np.asarray(jax.jit(jax.grad(lambda x: tiled.upper(x)))(jnp.asarray(s)))
    f = jax.jit(lambda x: tiled.upper(x))
    h = np.sqrt(EPS) * 1.0
    fd = [(float(f(s + h * e)) - float(f(s - h * e))) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)


def test_out_of_range_inputs_are_data(tiled, belief):
    outside = jnp.asarray([1.5, 0.0])
    for b in (tiled.bounds(outside), jax.jit(lambda m, s: m.bounds(s))(tiled, outside)):
        assert pair(b).tolist() == [0.0, 1.0]
        assert int(b.result._value) == int(mr.RESULTS.state_outside_workspace._value)
    b = belief.bounds(jnp.zeros(2), 2 * L0)
    assert pair(b).tolist() == [0.0, 1.0]
    assert int(b.result._value) == int(mr.RESULTS.sqrt_cov_above_bound._value)
    with pytest.raises(Exception, match="outside the workspace"):
        jax.jit(lambda s: tiled.bounds(s, throw=True))(outside)


def test_bad_arguments_are_named(uniform):
    with pytest.raises(mr.MomriskError, match="width must be finite and > 0"):
        mr.advanced.TiledModel(within(uniform, 1.0), D, width=[0.1, -1.0])
    with pytest.raises(mr.MomriskError, match="width must be a number or 2 numbers"):
        mr.advanced.TiledModel(within(uniform, 1.0), D, width=[0.1, 0.2, 0.3])
    with pytest.raises(mr.MomriskError, match=r"no \[state\] table"):
        mr.advanced.TiledModel(dataclasses.replace(uniform, state=None), D)
    with pytest.raises(mr.MomriskError, match="state must have shape"):
        mr.advanced.TiledModel(within(uniform, 1.0), 4, width=0.5).bounds(jnp.zeros(3))


@pytest.mark.parametrize("method", ["paper", "fitted"])
def test_the_cell_series_is_the_blend_of_the_tiles(uniform, tiled, belief, method):
    # Additive noise: one polynomial per grid cell and member (`cells`), against the
    # 2^n tiles blended at each state (`cells=False`). With the paper's certificate
    # alone: the same function, to the cut and rounding. With a fitted member too, the
    # cells take the least of the members' blends, the tiles blend each tile's least,
    # which is never larger (and is no polynomial).
    assert tiled.cells is not None and tiled.tiles is None
    assert belief.cells is None and belief.tiles is not None
    p = within(uniform, 1.0)
    cells = tiled if method == "fitted" else mr.advanced.TiledModel(p, D, method=method)
    blended = mr.advanced.TiledModel(p, D, method=method, cells=False)
    rng = np.random.default_rng(11)
    states = jnp.asarray(np.concatenate([STATES, rng.uniform(-0.6, 0.6, size=(64, 2))]))
    both = jax.jit(jax.vmap(lambda m, s: jax.value_and_grad(m.upper)(s) + (m.lower(s),), in_axes=(None, 0)))
    (up, grad, lo), (up0, grad0, lo0) = both(cells, states), both(blended, states)
    cut = float(np.max(cells.cell_truncation))
    assert cut < 1e-8
    if method == "paper":
        np.testing.assert_allclose(up, up0, rtol=0, atol=2 * cut + 1e-12)
        np.testing.assert_allclose(lo, lo0, rtol=0, atol=2 * cut + 1e-12)
        np.testing.assert_allclose(grad, grad0, rtol=0, atol=1e-7 * (1 + np.abs(grad0).max()))
    else:
        assert np.all(up >= up0 - 2 * cut - 1e-12) and np.all(lo <= lo0 + 2 * cut + 1e-12)


def test_upper_and_lower_alone_equal_the_bounds(tiled, belief, bounds_fn):
    # One half of the cells' rows (or of each tile's) for `upper`/`lower` alone: equal up
    # to the rounding of a product with fewer rows (cell coefficients sum to ~100).
    for m, extra in ((tiled, ()), (belief, (L0,))):
        for s in STATES[:5]:
            both = pair(bounds_fn[len(extra)](m, jnp.asarray(s), *extra))
            alone = np.array([float(m.lower(jnp.asarray(s), *extra)), float(m.upper(jnp.asarray(s), *extra))])
            np.testing.assert_allclose(alone, both, rtol=0, atol=1e4 * EPS)


def test_the_cell_series_are_continuous_across_cell_edges(tiled, bounds_fn):
    # Two states a hair either side of a cell edge (x1 = 0.3, a tile node) use two cells'
    # series: equal up to their bounds on cut and rounding, which each side adds.
    f = bounds_fn[0]
    cut = 2 * float(np.max(tiled.cell_truncation))
    for y in (0.05, -0.12, 0.17):
        a, b = (pair(f(tiled, jnp.asarray([0.3 + dx, y]))) for dx in (-1e-12, 1e-12))
        np.testing.assert_allclose(a, b, rtol=0, atol=cut + 1e-12)


def test_fitted_certificates_are_tighter_at_low_risk_and_never_looser(uniform, tiled, bounds_fn):
    # `tiled` is method="fitted" (the default): the least of the paper's blend and the
    # fitted one's, so never above the paper's model (up to the two models' cut bounds),
    # and much tighter where the risk is small.
    paper = mr.advanced.TiledModel(within(uniform, 1.0), D, method="paper")
    f = bounds_fn[0]
    cut = float(np.max(tiled.cell_truncation)) + float(np.max(paper.cell_truncation))
    rng = np.random.default_rng(5)
    for s in np.concatenate([STATES, rng.uniform(-0.6, 0.6, size=(16, 2))]):
        assert float(f(tiled, s).upper) <= float(f(paper, s).upper) + cut
    for s in ([0.44, 0.0], [0.445, 0.0]):
        t = truth("uniform", np.asarray(s))
        assert 1e-6 < t < 1e-2
        fitted, plain = float(f(tiled, jnp.asarray(s)).upper), float(f(paper, jnp.asarray(s)).upper)
        assert t <= fitted <= plain / 2, (s, t, fitted, plain)
    with pytest.raises(mr.MomriskError, match="method must be one of 'fitted', 'paper'"):
        mr.advanced.TiledModel(within(uniform, 1.0), D, method="atlas")


@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x=st.floats(0.15, 0.5), angle=st.floats(0.0, 2 * np.pi))
def test_the_fitted_cells_bracket_the_truth_anywhere_near_the_obstacle(tiled, bounds_fn, x, angle):
    # The promise lower <= truth <= upper at any state where the risk is not trivially 0 or 1.
    s = x * np.array([np.cos(angle), np.sin(angle)])
    t = truth("uniform", s)
    lo, up = pair(bounds_fn[0](tiled, jnp.asarray(s)))
    assert lo - TOL <= t <= up + TOL, (s, lo, t, up)


# --- method="local": eighth-width tiles, certificates composed from LocalModel's grid -----


@pytest.fixture(scope="module")
def strip(uniform):
    # Beside the obstacle, where the risk falls from 0.2 to 0: an eighth-width grid of
    # tiles over it stays small (the whole 2 m map holds ~4,600 non-trivial ones).
    return dataclasses.replace(uniform, state=mr.StateSpec(("x1", "x2"), np.array([0.3, -0.06]), np.array([0.5, 0.06])))


@pytest.fixture(scope="module")
def local_tiles(strip):
    return mr.advanced.TiledModel(strip, D, method="local")


@pytest.fixture(scope="module")
def grid_source(strip):
    # The LocalModel whose grid the local tiles compose from (its certificates now cached).
    return mr.advanced.LocalModel(strip, D)


# True risks 1.1e-3, 2.0e-4, 2.0e-5 and 3.5e-6 (uniform noise ends at 0.45).
LOW_RISK = np.array([[0.44, 0.0], [0.445, 0.0], [0.448, 0.0], [0.449, 0.01]])


def test_local_tiles_are_an_eighth_of_the_box_and_bracket_the_truth(local_tiles, bounds_fn):
    np.testing.assert_allclose(np.asarray(local_tiles.width), [0.0125, 0.0125], rtol=1e-12)
    assert local_tiles.cells is not None and local_tiles.size[1] > 0
    rng = np.random.default_rng(3)
    states = np.concatenate([LOW_RISK, rng.uniform([0.3, -0.06], [0.5, 0.06], size=(12, 2))])
    for s in states:
        t = truth("uniform", s)
        lo, up = pair(bounds_fn[0](local_tiles, jnp.asarray(s)))
        assert lo - TOL <= t <= up + TOL, (s, lo, t, up)


def test_local_tiles_are_nearly_as_tight_as_local_model_and_beat_the_fitted_tiles(strip, local_tiles, grid_source, bounds_fn):
    # Measured at D = 12: 0.17-0.26x the fitted tiles' upper bound at these states and
    # 1.03-1.10x LocalModel's (whose scaling is each state's own box, not a tile's; with
    # tiles a quarter wide, 1.2-1.4x).
    fitted, local = mr.advanced.TiledModel(strip, D), grid_source
    f = bounds_fn[0]
    for s in LOW_RISK:
        t = truth("uniform", s)
        assert 1e-6 < t < 1e-2
        up = float(f(local_tiles, jnp.asarray(s)).upper)
        assert t <= up <= 0.5 * float(f(fitted, jnp.asarray(s)).upper), s
        assert up <= 1.25 * float(f(local, jnp.asarray(s)).upper), s


@pytest.mark.parametrize("s", [[0.43, 0.03], [0.4375, 0.0125], [0.446, -0.02]])
def test_local_tiles_gradient_matches_central_differences(local_tiles, s):
    # Between tile nodes and on one (0.4375 = 35 tile widths is a node: 0.0125 * 35).
    s = np.asarray(s)
    f = jax.jit(lambda x: local_tiles.upper(x))
    grad = np.asarray(jax.jit(jax.grad(lambda x: local_tiles.upper(x)))(jnp.asarray(s)))
    h = np.sqrt(EPS) * 1.0
    fd = [(float(f(s + h * e)) - float(f(s - h * e))) / (2 * h) for e in np.eye(2)]
    # Across a cell edge the two cells' cut series differ by up to their cut bounds
    # (~1e-12), which a difference over 2h turns into an error of cut / h.
    t = (s - np.asarray(local_tiles.origin)) / np.asarray(local_tiles.width)
    edge = np.any(np.abs(t - np.round(t)) * np.asarray(local_tiles.width) < h)
    cut = float(np.max(local_tiles.cell_truncation)) if edge else 0.0
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 + cut / h)
    batched = local_tiles.batch_bounds(jnp.asarray([s, s + 0.001]), chunk_size=1)
    mapped = jax.vmap(lambda x: local_tiles.bounds(x))(jnp.asarray([s, s + 0.001]))
    # On a node the cell is chosen by rounding, which may differ between the two programs.
    np.testing.assert_allclose(batched.upper, mapped.upper, rtol=0, atol=1e-14 + cut)


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(b=st.floats(-0.999, 0.999), width=st.floats(0.0, 1.5), one_sided=st.booleans())
def test_composed_grid_certificates_hold_on_their_interval(grid_source, b, width, one_sided):
    # Every candidate a tile may pick, before its lift: p >= 1 on K and >= 0 on [-1, 1]
    # (for the complement, >= 1 off K), checked on a dense grid up to the composition's rounding.
    from momrisk_jax._tiles import _grid_candidates

    a = -1.0 if one_sided else max(-1.0, b - width)
    inside, outside = _grid_candidates(grid_source, a, b)
    x = np.sort(np.concatenate([np.linspace(-1.0, 1.0, 20001), [a, b]]))
    on_k = (x >= a) & (x <= b)
    for p in inside:
        v = np.polynomial.chebyshev.chebval(x, p)
        assert v.min() >= -1e-9 and v[on_k].min() >= 1 - 1e-9
    for p in outside:
        v = np.polynomial.chebyshev.chebval(x, p)
        assert v.min() >= -1e-9 and (on_k.all() or v[~on_k].min() >= 1 - 1e-9)

