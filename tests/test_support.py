"""The local support of z: enclosures of P over one state's box, and the exact 0 and 1 they give.

References: dense grids of P over the box (numpy), seeded Monte Carlo of the risk,
the Gaussian tail mass in closed form (scipy), central finite differences.
"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special

import momrisk_jax as mr

EX1 = Path(__file__).resolve().parents[1] / "examples/problems/example1_state.toml"
D = 16
EPS = np.finfo(np.float64).eps
L0 = np.array([[0.025, 0.0], [0.01, 0.02]])


def example1(x1, x2, q):
    return -(x1**4) + 0.5 * (x1**2 - x2**2) + 0.1 * q


@pytest.fixture(scope="module")
def problem():
    return mr.load_problem(EX1)


@pytest.fixture(scope="module")
def model(problem):
    return mr.advanced.RiskModel(problem, D, method="paper")


@pytest.fixture(scope="module")
def belief(problem):
    xi = mr.truncated_normal(0.0, 1.0, -3.0, 3.0)
    p = dataclasses.replace(problem, variables={**problem.variables, "x1": xi, "x2": xi})
    return mr.advanced.RiskModel(p, D, sqrt_cov_bound=np.array([[0.04, 0.0], [0.02, 0.04]]), gaussian_tail=True, method="paper")


def _grid(n=41):
    t = np.linspace(-1.0, 1.0, n)
    return np.meshgrid(t, t, np.linspace(0.0, 1.0, 11), indexing="ij")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_support_encloses_p_over_the_box_and_is_tight(model, seed):
    rng = np.random.default_rng(seed)
    support = model.supports[0]
    f = jax.jit(lambda s: support(s))
    a, b, q = _grid()
    for s in rng.uniform([-0.5, -0.8], [0.5, -0.2], size=(5, 2)):
        values = example1(s[0] + 0.05 * a, s[1] + 0.05 * b, q)
        lo, hi = map(float, f(jnp.asarray(s)))
        assert lo <= values.min() and values.max() <= hi
        # Bernstein on a box this small is nearly exact.
        assert hi - lo <= 1.05 * (values.max() - values.min()) + 1e-12


def test_support_of_a_belief_encloses_p_for_its_sqrt_cov(belief):
    support = belief.supports[0]
    f = jax.jit(lambda s, L: support(s, L))
    a, b, q = _grid()
    xi1, xi2 = 3.0 * a, 3.0 * b
    for s in ([0.1, -0.55], [-0.4, -0.3]):
        x1, x2 = s[0] + L0[0, 0] * xi1 + L0[0, 1] * xi2, s[1] + L0[1, 0] * xi1 + L0[1, 1] * xi2
        values = example1(x1, x2, q)
        lo, hi = map(float, f(jnp.asarray(s), jnp.asarray(L0)))
        assert lo <= values.min() and values.max() <= hi


def test_far_from_the_obstacle_the_bound_is_exactly_zero(problem, model):
    # Example 1's set needs P >= -0.1; at s = (0, -0.8) P <= 0.5 (0.0025 - 0.5625) + 0.1 < -0.18.
    s = np.array([0.0, -0.8])
    a, b, q = _grid()
    assert example1(0.05 * a, s[1] + 0.05 * b, q).max() < -0.1  # the truth is exactly 0
    bounds = model.bounds(s)
    assert float(bounds.upper) == 0.0 and float(bounds.lower) == 0.0
    assert mr.monte_carlo(problem, 100_000, seed=3, state=s)[0] == 0.0
    np.testing.assert_array_equal(jax.grad(model.upper)(jnp.asarray(s)), [0.0, 0.0])


def test_where_k_covers_the_support_the_lower_bound_is_one(problem, model):
    s = np.array([0.45, -0.25])
    a, b, q = _grid()
    values = example1(s[0] + 0.05 * a, s[1] + 0.05 * b, q)
    assert -0.1 <= values.min() and values.max() <= 0.2  # the truth is exactly 1
    assert float(model.lower(s)) == 1.0 and float(model.upper(s)) == 1.0


def test_far_from_the_obstacle_a_gaussian_belief_bounds_by_its_tail_mass(belief):
    tail = 1.0 - scipy.special.erf(3.0 / np.sqrt(2.0)) ** 2
    bounds = belief.bounds(np.array([0.0, -0.8]), L0)
    np.testing.assert_allclose(float(bounds.upper), tail, rtol=1e-12)
    assert float(bounds.lower) == 0.0


def _bracket(bounds, estimate, se):
    lower, upper = float(bounds.lower), float(bounds.upper)
    assert lower - 3 * se - 1e-12 <= estimate <= upper + 3 * se + 1e-12, (lower, estimate, upper, se)


def test_bounds_bracket_monte_carlo_through_the_blend(problem, model):
    # A path from far away (risk 0) to the obstacle's edge, through the blend zone.
    f = jax.jit(model.bounds)
    for i, s in enumerate(np.stack([np.linspace(0.0, 0.0, 9), np.linspace(-0.8, -0.62, 9)], axis=1)):
        _bracket(f(s), *mr.monte_carlo(problem, 100_000, seed=20 + i, state=s))


def test_gradient_in_the_blend_matches_central_differences(model):
    upper = jax.jit(model.upper)
    for s in (np.array([0.0, -0.74]), np.array([0.0, -0.7])):
        g = np.asarray(jax.grad(model.upper)(jnp.asarray(s)))
        h = np.sqrt(EPS)
        for i in range(2):
            e = np.zeros(2)
            e[i] = h
            fd = (float(upper(s + e)) - float(upper(s - e))) / (2 * h)
            assert abs(fd - g[i]) <= 1e-6 * max(1.0, abs(fd)), (s, i, fd, g[i])


def test_without_local_support_the_certificate_floor_remains(problem):
    plain = mr.advanced.RiskModel(problem, D, local_support=False, method="paper")
    assert plain.supports is None
    assert float(plain.upper(np.array([0.0, -0.8]))) > 0.0


def test_reserved_symbol_names_are_refused():
    # The support's symbols for s and L are told apart by prefix: a user variable with it
    # would be mistaken for one, so it is refused with the name.
    poly = mr.parse_polynomial("x^2 + _loading_0_0")
    box = {"x": (-0.1, 0.1), "_loading_0_0": (0.0, 1.0)}
    with pytest.raises(mr.MomriskError, match="_loading_0_0"):
        mr.advanced.local_support(poly, box, ("x",))


def test_least_and_greatest_differentiate_as_the_average_of_ties():
    # Exact ties share the derivative (as jnp.min's), and it is never 0/0.
    from momrisk_jax._reduce import greatest, least

    x = jnp.asarray([[3.0, 1.0, 1.0, 2.0], [0.5, 4.0, -2.0, 4.0]])
    np.testing.assert_array_equal(np.asarray(least(x)), [1.0, -2.0])
    np.testing.assert_array_equal(np.asarray(greatest(x)), [3.0, 4.0])
    np.testing.assert_array_equal(np.asarray(greatest(x, axis=0)), [3.0, 4.0, 1.0, 4.0])
    jac = np.asarray(jax.jit(jax.vmap(jax.jacfwd(least)))(x))
    np.testing.assert_array_equal(jac, [[0.0, 0.5, 0.5, 0.0], [0.0, 0.0, 1.0, 0.0]])
    jac = np.asarray(jax.jit(jax.vmap(jax.jacfwd(greatest)))(x))
    np.testing.assert_array_equal(jac, [[1.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.5]])
    np.testing.assert_array_equal(np.asarray(jax.grad(lambda v: least(v[0]))(x))[0], [0.0, 0.5, 0.5, 0.0])


def test_support_jacobian_is_finite_under_jit_vmap_jacfwd(belief):
    # What a planner compiles: the per-step Jacobian of the enclosure, batched.
    rng = np.random.default_rng(3)
    states = jnp.asarray(rng.uniform([-0.5, -0.8], [0.5, -0.2], size=(256, 2)))
    covs = jnp.asarray(np.broadcast_to(0.9 * np.array([[0.04, 0.0], [0.02, 0.04]]), (256, 2, 2)))
    support = belief.supports[0]
    jac = jax.jit(jax.vmap(jax.jacfwd(lambda s, l: jnp.stack(support(s, l)))))(states, covs)
    assert np.all(np.isfinite(np.asarray(jac)))
    # ... and it is the derivative of the enclosure's ends (central differences, one state).
    s0, l0, h = np.asarray(states[0]), np.asarray(covs[0]), np.sqrt(EPS) * 0.5
    f = jax.jit(lambda s: jnp.stack(support(s, jnp.asarray(l0))))
    fd = np.stack([(np.asarray(f(s0 + h * e)) - np.asarray(f(s0 - h * e))) / (2 * h) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(np.asarray(jac[0]), fd, rtol=1e-5, atol=1e-7)
