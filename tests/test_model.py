"""The state-dependent risk model as a JAX function.

Against independent references: exactness of the fast online path (fixed parts
folded in, expansions cut at their effective order, the state series) against
full tensor rules in numpy; jit, vmap, batch_bounds and three kinds of
derivatives against each other and finite differences; validity flags; and
seeded Monte Carlo brackets for uniform, truncated-Gaussian and untruncated
Gaussian noise, a moving obstacle and a union of two obstacles.
"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr

EPS = np.finfo(np.float64).eps
EX1 = Path(__file__).resolve().parents[1] / "examples/problems/example1_state.toml"
D = 16
MC_SAMPLES = 200_000
# Ten states along a path past (and through) Example 1's obstacle.
PATH = np.stack([np.linspace(-0.45, 0.45, 10), np.linspace(-0.75, -0.25, 10)], axis=1)
# Square-root covariance of the Gaussian belief, and the bound the model is built for.
L0 = np.array([[0.025, 0.0], [0.01, 0.02]])
L_BOUND = np.array([[0.04, 0.02], [0.02, 0.04]])


@pytest.fixture(scope="module")
def problem():
    return mr.load_problem(EX1)


def build(problem, degree, local_support=False, **kwargs):
    """The staged build: `(plan, model)`, the plan for its inspectable parts.

    Without the local support by default: these tests check the certificate's own
    bounds against full tensor rules (tests/test_support.py checks the support).
    """
    scaling = mr.advanced.scale(problem, **kwargs)
    built = mr.advanced.plan(scaling, mr.advanced.certify(scaling, degree, method="paper"), degree, local_support=local_support)
    return built, mr.advanced.RiskModel(built)


def pair(b):
    """`(lower, upper)` of a `Bounds`, stacked (for comparisons and derivatives)."""
    return jnp.stack([b.lower, b.upper])


@pytest.fixture(scope="module")
def built(problem):
    return build(problem, D)


@pytest.fixture(scope="module")
def model(built):
    return built[1]


@pytest.fixture(scope="module")
def gaussian_problem(problem):
    noise = mr.truncated_normal(0.0, 0.02, -0.06, 0.06)
    return dataclasses.replace(problem, variables={**problem.variables, "x1": noise, "x2": noise})


@pytest.fixture(scope="module")
def belief_problem(problem):
    xi = mr.truncated_normal(0.0, 1.0, -3.0, 3.0)
    return dataclasses.replace(problem, variables={**problem.variables, "x1": xi, "x2": xi})


@pytest.fixture(scope="module")
def belief_built(belief_problem):
    return build(belief_problem, 12, sqrt_cov_bound=L_BOUND, gaussian_tail=True)


@pytest.fixture(scope="module")
def belief(belief_built):
    return belief_built[1]


@pytest.fixture(scope="module")
def jitted(model):
    return jax.jit(lambda s: pair(model.bounds(s)))


def _in_range(values, lo=1e-3, hi=1 - 1e-3):
    return all(lo < float(v) < hi for v in values)


# -- exactness of the online path ------------------------------------------------------


def _reference_moments(d, s, c, h, noise=0.05):
    # Full tensor rule straight from scipy, a few nodes more than needed per
    # variable, T_k by numpy: no folding, no compression, no cut, no JAX.
    x1, w1 = scipy.special.roots_legendre(2 * d + 4)
    x2, w2 = scipy.special.roots_legendre(d + 4)
    q, wq = scipy.special.roots_jacobi(d // 2 + 4, 3.0, 3.0)
    x1, x2, q = s[0] + noise * x1, s[1] + noise * x2, 0.5 * (q + 1)
    z = (-x1[:, None, None] ** 4 + 0.5 * (x1[:, None, None] ** 2 - x2[None, :, None] ** 2) + 0.1 * q - c) / h
    w = (w1 / 2)[:, None, None] * (w2 / 2)[None, :, None] * (wq / wq.sum())
    return w.ravel() @ C.chebvander(z.ravel(), d)


def test_bounds_and_moments_match_full_tensor_rule(built):
    plan, model = built
    s, cert = plan.scaling.scalings[0], plan.certificates[0]
    assert plan.expectation.truncation < 1e-12
    for state in [(-0.15, -0.58), (-0.3, -0.7), (0.05, -0.47), (0.45, -0.25), (-0.5, -0.8)]:
        ref = _reference_moments(D, state, s.center, s.halfwidth)
        shifts = dict(zip(("x1", "x2"), jnp.asarray(state)))
        np.testing.assert_allclose(plan.moments.moments(s.center, s.halfwidth, shifts), ref, atol=1e-13)
        b = model.bounds(jnp.asarray(state))
        lower, upper = b.lower, b.upper
        np.testing.assert_allclose(lower, np.clip(1 - cert.outside @ ref, 0, 1), atol=1e-12)
        np.testing.assert_allclose(upper, np.clip(cert.inside @ ref, 0, 1), atol=1e-12)


def _example1_plan(d, moving):
    problem = mr.load_problem(EX1)
    box = {"x1": (-0.55, 0.55), "x2": (-0.85, -0.15), "q": (0.0, 1.0)}
    plan = mr.advanced.plan_moments(problem.constraints[0].polynomial, problem.variables, d, box, moving=moving)
    return plan, 0.5 * (plan.low + plan.high), 0.5 * (plan.high - plan.low)


@pytest.mark.parametrize("d", [20, 40])
def test_expectation_paths_match_moments(d):
    # The state series (shift ranges known), the cut bilinear form in the groups'
    # moments (names only) and the plain moments agree to the reported truncation.
    rng = np.random.default_rng(d)
    coeffs = rng.normal(size=(2, d + 1)) / (1 + np.arange(d + 1))
    series_plan, c, h = _example1_plan(d, {"x1": (-0.5, 0.5), "x2": (-0.8, -0.2)})
    nodal_plan, _, _ = _example1_plan(d, ("x1", "x2"))
    series, nodal = series_plan.expectation(coeffs, c, h, cells=False), nodal_plan.expectation(coeffs, c, h)
    # At d = 40 the series is long enough for cells to pay (by default): the same
    # polynomial as short series on 32 x 32 cells, to a bound of 1e-11 or so.
    celled = series_plan.expectation(coeffs, c, h)
    assert series.series is not None and nodal.series is None
    assert (celled.cells is not None) == (d == 40) and series.cells is None
    # x1's part is narrow next to z's range: its expansion is cut, its rule shrinks.
    x1_group = next(g for g in nodal.groups if g.parts[0].variables == ("x1",))
    assert x1_group.degree < d and x1_group.parts[0].size < 2 * d + 1
    assert series.truncation < 1e-12 and nodal.truncation < 1e-12 and celled.truncation < 1e-10
    for state in rng.uniform([-0.5, -0.8], [0.5, -0.2], size=(4, 2)):
        shifts = dict(zip(("x1", "x2"), jnp.asarray(state)))
        exact = coeffs @ np.asarray(series_plan.moments(c, h, shifts))
        assert np.abs(nodal(shifts) - exact).max() <= nodal.truncation + 1e-13
        assert np.abs(series(shifts) - exact).max() <= series.truncation + 1e-13
        assert np.abs(celled(shifts) - exact).max() <= celled.truncation + 1e-13


def test_belief_bounds_match_full_tensor_rule(belief_built):
    # x = s + L xi with a full L: one part in (xi1, xi2), against a numpy tensor rule.
    plan, belief = belief_built
    state, d = np.array([-0.15, -0.58]), belief.degree
    s, cert = plan.scaling.scalings[0], plan.certificates[0]
    xi, w = mr.truncated_normal(0.0, 1.0, -3.0, 3.0).gauss_rule(2 * d + 4)
    q, wq = scipy.special.roots_jacobi(d // 2 + 4, 3.0, 3.0)
    a, b = xi[:, None, None], xi[None, :, None]
    x1, x2 = state[0] + L0[0, 0] * a + L0[0, 1] * b, state[1] + L0[1, 0] * a + L0[1, 1] * b
    z = (-(x1**4) + 0.5 * (x1**2 - x2**2) + 0.1 * 0.5 * (q + 1) - s.center) / s.halfwidth
    ref = (w[:, None, None] * w[None, :, None] * (wq / wq.sum())).ravel() @ C.chebvander(z.ravel(), d)
    shifts, loadings = dict(zip(("x1", "x2"), state)), {"x1": L0[0], "x2": L0[1]}
    np.testing.assert_allclose(plan.moments.moments(s.center, s.halfwidth, shifts, loadings), ref, atol=1e-13)
    p = 1.0 - plan.describe()["truncated_mass"]
    lower, upper = pair(belief.bounds(state, L0))
    np.testing.assert_allclose(lower, p * np.clip(1 - cert.outside @ ref, 0, 1), atol=1e-12)
    np.testing.assert_allclose(upper, p * np.clip(cert.inside @ ref, 0, 1) + 1 - p, atol=1e-12)


# -- transformations ------------------------------------------------------------------


def test_jit_equals_eager(model, jitted, belief):
    for state in PATH[::3]:
        np.testing.assert_allclose(jitted(state), pair(model.bounds(state)), rtol=0, atol=1e-14)
    f = jax.jit(lambda s, l: pair(belief.bounds(s, l)))
    np.testing.assert_allclose(f(PATH[3], L0), pair(belief.bounds(PATH[3], L0)), rtol=0, atol=1e-14)


def test_upper_and_lower_alone_equal_the_bounds(problem, model, belief):
    # `upper`/`lower` evaluate one series of the expansion: the same numbers and
    # gradients as the fields of `bounds` (series path, with the local support too,
    # and a correlated belief's nodal path).
    supported = build(problem, D, local_support=True)[1]
    cases = [(m, (s,)) for m in (model, supported) for s in PATH[::3]]
    cases += [(belief, (s, L0)) for s in PATH[::3]]
    # Compiled once each (the model is an argument), not once per case.
    both = jax.jit(lambda m, *a: pair(m.bounds(*a)))
    alone = jax.jit(lambda m, *a: jnp.stack([m.lower(*a), m.upper(*a)]))
    sides = ("lower", "upper")
    grad_of_bounds = {k: jax.jit(jax.grad(lambda s, m, *a, k=k: getattr(m.bounds(s, *a), k))) for k in sides}
    grad_alone = {k: jax.jit(jax.grad(lambda s, m, *a, k=k: getattr(m, k)(s, *a))) for k in sides}
    for m, args in cases:
        np.testing.assert_allclose(alone(m, *args), both(m, *args), rtol=0, atol=16 * EPS)
        for side in sides:
            g = grad_of_bounds[side](args[0], m, *args[1:])
            g1 = grad_alone[side](args[0], m, *args[1:])
            np.testing.assert_allclose(g1, g, rtol=1e-12, atol=1e-12)


def test_vmap_and_batch_bounds_equal_loop(problem, model, jitted):
    states = np.random.default_rng(0).uniform(problem.state.low, problem.state.high, size=(1000, 2))
    b = jax.jit(jax.vmap(model.bounds))(states)
    lower, upper = b.lower, b.upper
    assert lower.shape == upper.shape == (1000,)
    loop = np.array([jitted(s) for s in states[:50]])
    np.testing.assert_allclose(np.stack([lower[:50], upper[:50]], axis=1), loop, rtol=0, atol=1e-14)
    np.testing.assert_allclose(pair(model.batch_bounds(states, chunk_size=128)), (lower, upper), rtol=0, atol=1e-14)


def test_vmap_over_states_and_sqrt_covs(belief):
    rng = np.random.default_rng(1)
    states = rng.uniform([-0.5, -0.8], [0.5, -0.2], size=(40, 2))
    ls = L0 * rng.uniform(0.5, 1.5, size=(40, 2, 2))
    batched = pair(jax.jit(jax.vmap(belief.bounds))(states, ls))
    single = jax.jit(lambda s, l: pair(belief.bounds(s, l)))
    np.testing.assert_allclose(batched.T[:8], [single(s, l) for s, l in zip(states[:8], ls[:8])], atol=1e-14)
    np.testing.assert_allclose(pair(belief.batch_bounds(states, ls, chunk_size=16)), batched, rtol=0, atol=1e-14)


# -- derivatives ----------------------------------------------------------------------


def _check_derivatives(f, x, scale):
    """grad, jacfwd and jacrev of f: x -> (lower, upper) agree, and match central differences."""
    fwd, rev = jax.jacfwd(f)(x), jax.jacrev(f)(x)
    grads = [jax.grad(lambda y, i=i: f(y)[i])(x) for i in range(2)]
    step = np.sqrt(EPS) * scale
    fd = np.zeros((2,) + x.shape)
    for idx in np.ndindex(x.shape):
        e = np.zeros(x.shape)
        e[idx] = step
        fd[(slice(None),) + idx] = (np.array(f(x + e)) - np.array(f(x - e))) / (2 * step)
    size = np.abs(fd).max()
    assert size > 1e-3  # a real gradient, not one killed by clipping
    for i in range(2):
        np.testing.assert_allclose(fwd[i], grads[i], rtol=0, atol=1e-12 * size)
        np.testing.assert_allclose(rev[i], grads[i], rtol=0, atol=1e-12 * size)
        np.testing.assert_allclose(grads[i], fd[i], rtol=0, atol=1e-6 * size)


def test_derivatives_in_the_state(model, gaussian_problem):
    gaussian = mr.advanced.RiskModel(gaussian_problem, D, method="paper")
    for m in (model, gaussian):
        f = jax.jit(lambda s, m=m: pair(m.bounds(s)))  # one compilation for both states
        for state in (np.array([-0.15, -0.58]), np.array([-0.08, -0.55])):
            assert _in_range(f(state))
            _check_derivatives(f, state, scale=1.0)


def test_derivatives_in_the_state_and_sqrt_cov(belief):
    state = np.array([-0.1, -0.55])
    f_s = jax.jit(lambda s: pair(belief.bounds(s, L0)))
    f_l = jax.jit(lambda l: pair(belief.bounds(state, l)))
    assert _in_range(f_s(state))
    _check_derivatives(f_s, state, scale=1.0)
    # L has a zero: its finite differences step inside the bound's box of L.
    _check_derivatives(f_l, L0, scale=float(np.abs(L0).max()))


# -- validity ---------------------------------------------------------------------------


def _status(b):
    return (float(b.lower), float(b.upper), mr.RESULTS[b.result])


@pytest.mark.parametrize("transform", ["eager", "jit"])
def test_out_of_range_inputs_are_data(model, belief, transform):
    # The same (0, 1) and the same status eagerly and under jit; finite gradients.
    t = (lambda f: f) if transform == "eager" else jax.jit
    outside = np.array([0.7, -0.5])
    assert _status(t(model.bounds)(outside)) == (0.0, 1.0, mr.RESULTS[mr.RESULTS.state_outside_workspace])
    assert _status(t(model.bounds)(np.array([np.nan, -0.5])))[:2] == (0.0, 1.0)
    g = t(jax.grad(lambda s: model.upper(s) + model.lower(s)))(outside)
    assert np.all(np.isfinite(g))
    b = t(model.bounds)(PATH[0])
    assert b.result == mr.RESULTS.successful and np.isfinite(b.lower) and np.isfinite(b.upper)
    # An L above its bound: flagged, trivial, finite gradients.
    assert _status(t(belief.bounds)(PATH[0], 2 * L_BOUND)) == (0.0, 1.0, mr.RESULTS[mr.RESULTS.sqrt_cov_above_bound])
    g = t(jax.grad(lambda l: belief.upper(PATH[0], l)))(2 * L_BOUND)
    assert np.all(np.isfinite(g))


@pytest.mark.parametrize("transform", ["eager", "jit"])
def test_throw_raises_under_every_transform(model, transform):
    t = (lambda f: f) if transform == "eager" else jax.jit
    with pytest.raises(Exception, match="outside the workspace"):
        jax.block_until_ready(t(lambda s: model.bounds(s, throw=True))(np.array([0.7, -0.5])))
    b = t(lambda s: model.bounds(s, throw=True))(PATH[0])
    assert b.result == mr.RESULTS.successful


def test_static_mistakes_raise_at_trace_time(model, belief):
    with pytest.raises(mr.MomriskError, match=r"shape \(2,\)"):
        jax.jit(model.bounds)(np.zeros(3))
    with pytest.raises(mr.MomriskError, match="takes a state"):
        model.bounds()
    with pytest.raises(mr.MomriskError, match="sqrt_cov"):
        jax.jit(belief.bounds)(PATH[0])


# -- Monte Carlo brackets --------------------------------------------------------------


def _bracket(bounds, estimate, se):
    lower, upper = (float(bounds.lower), float(bounds.upper)) if isinstance(bounds, mr.Bounds) else map(float, bounds)
    assert lower - 3 * se - 1e-12 <= estimate <= upper + 3 * se + 1e-12, (lower, estimate, upper, se)


@pytest.mark.parametrize("noise", ["uniform", "gaussian"])
def test_bounds_bracket_monte_carlo_along_path(noise, problem, model, gaussian_problem):
    p, m = (problem, model) if noise == "uniform" else (gaussian_problem, mr.advanced.RiskModel(gaussian_problem, D, method="paper"))
    f = jax.jit(m.bounds)
    for i, state in enumerate(PATH):
        _bracket(f(state), *mr.monte_carlo(p, MC_SAMPLES, seed=i, state=state))


def test_moving_obstacle_brackets_monte_carlo(problem):
    # q is a state variable too: the obstacle's parameter moves by s_q per step,
    # q = s_q + w_q, w_q ~ Beta(4, 4).
    spec = mr.StateSpec(("x1", "x2", "q"), np.array([-0.5, -0.8, 0.0]), np.array([0.5, -0.2, 1.0]))
    moving = dataclasses.replace(problem, state=spec)
    m = mr.advanced.RiskModel(moving, 12, method="paper")
    f = jax.jit(m.bounds)
    for i, (state, sq) in enumerate(zip(PATH, np.linspace(0.0, 1.0, 10))):
        s = np.append(state, sq)
        _bracket(f(s), *mr.monte_carlo(moving, MC_SAMPLES, seed=i, state=s))


def test_gaussian_belief_brackets_untruncated_gaussian(belief):
    # x = s + L n with n ~ N(0, I), not truncated: the model adds the truncated mass.
    key = jax.random.key(7)
    n = jax.random.normal(jax.random.fold_in(key, 0), (MC_SAMPLES, 2))
    q = jax.random.beta(jax.random.fold_in(key, 1), 4.0, 4.0, (MC_SAMPLES,))
    mass = float(belief.tail_mass)
    np.testing.assert_allclose(mass, 1 - scipy.special.erf(3 / np.sqrt(2)) ** 2, rtol=1e-12)
    for state in PATH[2:7]:
        x = state + n @ L0.T
        p = -x[:, 0] ** 4 + 0.5 * (x[:, 0] ** 2 - x[:, 1] ** 2) + 0.1 * q
        estimate = float(jnp.mean((p >= -0.1) & (p <= 0.2)))
        _bracket(belief.bounds(state, L0), estimate, np.sqrt(estimate * (1 - estimate) / MC_SAMPLES))


def test_union_of_two_obstacles_brackets_monte_carlo(problem, model):
    # A second, disc-shaped obstacle with its own uncertain radius; the rover's noise
    # is shared, so the union's Monte Carlo samples both obstacles at the same x.
    disc = mr.Constraint(mr.parse_polynomial("(x1 - 0.2)^2 + (x2 + 0.55)^2 - 0.01*r"), -0.01, 0.0)
    variables = {"x1": problem.variables["x1"], "x2": problem.variables["x2"], "r": mr.beta(2, 2)}
    other = mr.advanced.RiskModel(dataclasses.replace(problem, variables=variables, constraints=(disc,)), D, method="paper")
    both = jax.jit(lambda s: mr.union_bounds(*zip(pair(model.bounds(s)), pair(other.bounds(s)))))
    key = jax.random.key(3)
    w = jax.random.uniform(jax.random.fold_in(key, 0), (MC_SAMPLES, 2), minval=-0.05, maxval=0.05)
    q = jax.random.beta(jax.random.fold_in(key, 1), 4.0, 4.0, (MC_SAMPLES,))
    r = jax.random.beta(jax.random.fold_in(key, 2), 2.0, 2.0, (MC_SAMPLES,))
    path = np.stack([np.linspace(-0.3, 0.45, 10), np.full(10, -0.55)], axis=1)
    for state in path:
        x1, x2 = state[0] + w[:, 0], state[1] + w[:, 1]
        p1 = -(x1**4) + 0.5 * (x1**2 - x2**2) + 0.1 * q
        p2 = (x1 - 0.2) ** 2 + (x2 + 0.55) ** 2 - 0.01 * r
        hit = ((p1 >= -0.1) & (p1 <= 0.2)) | ((p2 >= -0.01) & (p2 <= 0.0))
        estimate = float(jnp.mean(hit))
        _bracket(both(state), estimate, np.sqrt(estimate * (1 - estimate) / MC_SAMPLES))
