"""The coupled state series: Example 2 (a non-separable polynomial in three shifted variables).

The new path (`MomentPlan._coupled_series`, an exact expansion of E[p(z)] in all
three shifts) is checked against the independent per-state tensor Gauss rule
(`coupled=False`), against Monte Carlo, eagerly and under jit, and its gradient
against central differences.
"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momrisk_jax as mr
from momrisk_jax import _moments
from momrisk_jax._atlas import default_references
from momrisk_jax._moments import plan_moments

ROOT = Path(__file__).resolve().parents[1]
D = 10
STATES = np.array([[0.0, 0.0, 0.0], [0.21, -0.13, 0.05], [-0.3, 0.3, -0.17], [0.3, -0.3, 0.3], [-0.08, 0.27, -0.29]])


@pytest.fixture(scope="module")
def problem():
    return mr.load_problem(ROOT / "examples/problems/example2_state.toml")


@pytest.fixture(scope="module")
def plans(problem):
    scaling = mr.advanced.scale(problem)
    built = mr.advanced.plan(scaling, mr.advanced.certify(scaling, D, method="paper"), D, local_support=False)
    (j,) = scaling.active
    s, atlas = scaling.scalings[j], built.atlases[j]
    rows = np.concatenate([atlas.outside, atlas.inside])
    nodal = built.moments.expectation(rows, s.center, s.halfwidth, coupled=False)
    return built, dataclasses.replace(built, expectation=nodal)


@pytest.fixture(scope="module")
def models(plans):
    return tuple(mr.advanced.RiskModel(p) for p in plans)


def test_the_state_model_takes_the_coupled_series(plans):
    coupled, nodal = (p.expectation for p in plans)
    assert coupled.series is not None and coupled.series.names == ("x1", "x2", "x3")
    assert coupled.groups == () and len(coupled.orders) == 3
    assert nodal.series is None and len(nodal.groups) == 1
    # Split into 8^3 cells of short series (they pay at D = 10 already), to a bound
    # of about 1e-11 on top of the series' own cut.
    assert coupled.cells == (8, 8, 8) and max(coupled.orders) <= 10
    assert 0.0 <= float(coupled.truncation) <= 1e-10


def test_agrees_with_the_per_state_tensor_rule(plans):
    coupled, nodal = (p.expectation for p in plans)
    slack = float(coupled.truncation) + float(nodal.truncation) + 1e-13
    for s in STATES:
        shifts = dict(zip(("x1", "x2", "x3"), jnp.asarray(s)))
        np.testing.assert_allclose(coupled(shifts), nodal(shifts), rtol=0, atol=slack)


def test_bounds_bracket_monte_carlo(problem, models):
    model, _ = models
    n = 200_000
    for s in STATES[:3]:
        b = model.bounds(jnp.asarray(s))
        p, se = mr.monte_carlo(problem, n, seed=3, state=s)
        assert float(b.lower) - 4 * se <= p <= float(b.upper) + 4 * se, (s, b, p, se)


def test_jit_equals_eager_and_the_old_model(models):
    model, old = models
    jitted = jax.jit(lambda m, s: m.bounds(s))
    slack = float(model.expectation.truncation) + float(old.expectation.truncation) + 5e-13
    for s in STATES:
        eager, fast, ref = model.bounds(jnp.asarray(s)), jitted(model, jnp.asarray(s)), old.bounds(jnp.asarray(s))
        np.testing.assert_allclose([fast.lower, fast.upper], [eager.lower, eager.upper], rtol=0, atol=1e-14)
        np.testing.assert_allclose([eager.lower, eager.upper], [ref.lower, ref.upper], rtol=0, atol=slack)


def test_gradient_matches_central_differences(models):
    model, _ = models
    grad = jax.jit(jax.grad(lambda s: model.upper(s)))
    step = float(np.sqrt(np.finfo(float).eps)) * 0.3  # sqrt(eps) times the workspace's half-width
    for s in STATES[[1, 4]]:
        g = np.asarray(grad(jnp.asarray(s)))
        for i in range(3):
            e = np.zeros(3)
            e[i] = step
            fd = (float(model.upper(jnp.asarray(s + e))) - float(model.upper(jnp.asarray(s - e)))) / (2 * step)
            assert abs(g[i] - fd) <= 1e-6 * max(1.0, abs(fd)), (s, i, g[i], fd)


def test_coupled_true_refuses_what_does_not_fit(problem, plans, monkeypatch):
    built, _ = plans
    scaling = built.scaling
    s = scaling.scalings[0]
    rows = np.concatenate([built.atlases[0].outside, built.atlases[0].inside])
    monkeypatch.setattr(_moments, "_COUPLED_FLOATS", 1000)
    with pytest.raises(mr.MomriskError, match=f"degree {D}: the coupled expansion"):
        built.moments.expectation(rows, s.center, s.halfwidth, coupled=True)
    # The default falls back to the per-state rule, with the orders asked for.
    fallback = built.moments.expectation(rows, s.center, s.halfwidth)
    assert fallback.series is None and len(fallback.groups) == 1


def test_coupled_true_refuses_a_separable_problem(problem):
    scaling = mr.advanced.scale(problem)
    moving = {v: (0.0, 0.1) for v in ("x1", "x2")}
    poly = mr.parse_polynomial("x1^2 + x2^2")  # separable: each group has one shift
    plan = plan_moments(poly, problem.variables, 4, scaling.box, None, moving)
    with pytest.raises(mr.MomriskError, match="coupled=True"):
        plan.expectation(np.eye(5)[:2], 0.0, 1.0, coupled=True)


def test_two_coupled_shifts_with_skewed_noise_agree_with_the_tensor_rule():
    # Two shifts (the general slab path), Beta noise off centre, a workspace off
    # centre, three arbitrary series: the coupled series against the per-state rule.
    poly = mr.parse_polynomial("x*y + 0.7*x^2*y^3 - 0.3*y + 0.2*x^3")
    variables = {"x": mr.beta(2.0, 3.0, -0.05, 0.1), "y": mr.uniform(-0.1, 0.05)}
    moving = {"x": (0.1, 0.4), "y": (-0.5, -0.2)}
    box = {"x": (0.05, 0.5), "y": (-0.6, -0.15)}
    d = 6
    plan = plan_moments(poly, variables, d, box, None, moving)
    rng = np.random.default_rng(5)
    coeffs = rng.normal(size=(3, d + 1)) / np.arange(1, d + 2)
    lo, hi = float(plan.low), float(plan.high)
    center, halfwidth = 0.5 * (lo + hi), 0.5 * (hi - lo)
    coupled = plan.expectation(coeffs, center, halfwidth, coupled=True)
    nodal = plan.expectation(coeffs, center, halfwidth, coupled=False)
    assert coupled.series.names == ("x", "y") and nodal.series is None
    slack = float(coupled.truncation) + float(nodal.truncation) + 1e-13
    for s in rng.uniform([0.1, -0.5], [0.4, -0.2], size=(6, 2)):
        shifts = {"x": jnp.asarray(s[0]), "y": jnp.asarray(s[1])}
        np.testing.assert_allclose(coupled(shifts), nodal(shifts), rtol=0, atol=slack)


def test_orders_fix_the_structure_and_models_stack(problem, models):
    model, _ = models
    lower = dataclasses.replace(problem.constraints[0], lower=0.86)
    other = mr.advanced.RiskModel(dataclasses.replace(problem, constraints=(lower,)), D, orders=model.orders, cells=model.cells, local_support=False, method="paper")
    assert other.orders == model.orders and other.cells == model.cells
    both = mr.advanced.stack_models([model, other])
    s = jnp.asarray(STATES[1])
    uppers = jax.vmap(lambda m: m.upper(s))(both)
    np.testing.assert_allclose(uppers, [model.upper(s), other.upper(s)], rtol=0, atol=1e-14)
    # Fewer orders cut more: the larger tail is bounded and added all the same.
    short = mr.advanced.RiskModel(problem, D, orders=tuple(max(1, o - 6) for o in model.orders), cells=False, local_support=False, method="paper")
    assert float(short.expectation.truncation) > float(model.expectation.truncation)
    assert float(short.upper(s)) >= float(model.upper(s)) - float(short.expectation.truncation) - 1e-13


def test_the_default_atlas_brackets_monte_carlo_and_is_never_looser(problem, models):
    # At D = 10 the moment vector's coupled series fits: every cell keeps its own members.
    paper, _ = models
    atlas = mr.advanced.RiskModel(problem, D, local_support=False)
    assert atlas.cells is not None and atlas.members > 1
    n = 200_000
    for s in STATES[:3]:
        b, ref = atlas.bounds(jnp.asarray(s)), paper.bounds(jnp.asarray(s))
        p, se = mr.monte_carlo(problem, n, seed=4, state=s)
        assert float(b.lower) - 4 * se <= p <= float(b.upper) + 4 * se, (s, b, p, se)
        assert float(b.upper) <= float(ref.upper) + 1e-12 and float(b.lower) >= float(ref.lower) - 1e-12


def test_the_default_keeps_the_coupled_series_where_only_the_papers_members_fit(problem, models, monkeypatch):
    # Where the moment vector's coupled expansion does not fit but the paper's members'
    # does (Example 2 at d = 48), the atlas falls back to the paper's member, not to the
    # per-state tensor rule (~1e5 times slower there).
    paper, _ = models
    sizes = []  # (rows, coefficients) of every coupled expansion asked for
    size = _moments.MomentPlan._coupled_size

    def recorded(self, names, group, order, rows):
        sizes.append((rows, size(self, names, group, order, rows)))
        return sizes[-1][1]

    monkeypatch.setattr(_moments.MomentPlan, "_coupled_size", recorded)
    mr.advanced.RiskModel(problem, D, local_support=False, method="paper")
    (needed,) = {n for rows, n in sizes if rows == 2}
    monkeypatch.setattr(_moments, "_COUPLED_FLOATS", needed)
    model = mr.advanced.RiskModel(problem, D, local_support=False)
    assert any(rows == D + 1 and n > needed for rows, n in sizes)  # the moment vector did not fit
    assert model.expectation.series is not None and model.members == 1
    scaling = mr.advanced.scale(problem)
    (j,) = scaling.active
    default = mr.advanced.plan(scaling, mr.advanced.certify(scaling, D), D, local_support=False).describe()
    # The default fits no member that no state would read (Example 2 at d = 48: 1.2 s, not 24 s) ...
    assert default["constraints"][j]["atlas_size"] == 1 and default["members_evaluated"] == 1
    # ... and with references given, their members are fitted but the plan still reads the paper's alone.
    refs = default_references(*scaling.scalings[j].interval, D)[:3]
    given = mr.advanced.plan(scaling, mr.advanced.certify(scaling, D, references=refs), D, local_support=False).describe()
    assert given["constraints"][j]["atlas_size"] > 1 and given["members_evaluated"] == 1
    assert (model.orders, model.cells) == (paper.orders, paper.cells)
    for s in STATES:
        b, ref = model.bounds(jnp.asarray(s)), paper.bounds(jnp.asarray(s))
        np.testing.assert_allclose([b.lower, b.upper], [ref.lower, ref.upper], rtol=0, atol=1e-14)
