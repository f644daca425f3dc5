"""The trajectory-optimisation example (examples/trajopt), end to end.

Two instances: the tiny one (`Config.tiny()`: two static obstacles, 12 steps, degree 12)
in the default tier, and the quick one (`--quick`: all three obstacles, 20 steps,
degree 20, grids of 32; about 8 minutes into a cold certificate cache on 2 cores) in
the slow tier (`pytest -m slow`). Both are checked alike.

The plan's risk is checked by a Monte Carlo written here in numpy and scipy, with its
own seed: the error dynamics simulated step by step, the obstacles' parameters drawn
by scipy, the polynomials evaluated from their coefficients. None of the example's
or the library's samplers or evaluators is involved, and none of the verdicts the
example computed itself (its `holds`, its `upper_at_least_mc_minus_3_stderr`) is
taken on trust.
"""

import json

import jax
import numpy as np
import pytest
import scipy.stats

import momrisk_jax as mr
from examples.trajopt.experiment import METHODS, Config, run
from examples.trajopt.scenario import STATE, make_scenario

MC_SAMPLES = 40_000

CONFIGS = {"tiny": Config.tiny, "quick": Config.quick}


# The quick instance as `--quick` runs it (its LocalModels on grids of 32 intervals: into
# the tests' fresh cache the default 64's certificates were the largest part of the suite,
# this fixture 1,002 s, against 485 s at 32; 2026-12-22, 2 cores): slow tier only.
@pytest.fixture(scope="module", params=["tiny", pytest.param("quick", marks=pytest.mark.slow)])
def instance(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"trajopt-{request.param}")
    return request.param, run(CONFIGS[request.param](), out, verbose=False), out


@pytest.fixture(scope="module")
def checked(instance):
    """The instance and the independent Monte Carlo of its momrisk plan."""
    name, summary, _ = instance
    config = summary["config"]
    obstacles = None if config["obstacles"] is None else tuple(config["obstacles"])
    scenario = make_scenario(
        steps=config["steps"], degree=config["degree"], delta=config["delta"], obstacles=obstacles
    )
    assert [o.name for o in scenario.obstacles] == summary["obstacles"]
    positions = np.array(summary["methods"]["momrisk"]["positions"])
    return name, summary, independent_monte_carlo(scenario, positions, MC_SAMPLES, seed=2024)


def _scipy_law(dist):
    kind = type(dist).__name__
    if kind == "Uniform":
        return scipy.stats.uniform(dist.low, dist.high - dist.low)
    if kind == "Beta":
        return scipy.stats.beta(dist.a, dist.b, loc=dist.low, scale=dist.high - dist.low)
    raise NotImplementedError(kind)


def _evaluate(poly, values):
    # From the coefficients, in numpy: sum_k c_k prod_v v^e_kv.
    out = 0.0
    for row, c in poly.to_dict().items():
        term = c
        for v, e in zip(poly.variables, row):
            term = term * values[v] ** e
        out = out + term
    return out


def independent_monte_carlo(scenario, positions, samples, seed):
    """Per-step and total collision frequencies of the mean path `positions`, with standard errors."""
    rng = np.random.default_rng(seed)
    dt = scenario.dt
    a = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    b = np.vstack([0.5 * dt**2 * np.eye(2), dt * np.eye(2)])
    e = rng.multivariate_normal(np.zeros(4), scenario.initial_cov, size=samples)
    params = [{v: _scipy_law(d).rvs(size=samples, random_state=rng) for v, d in o.parameters.items()} for o in scenario.obstacles]
    references = np.stack([o.reference(scenario.times) for o in scenario.obstacles], axis=1)
    hits = np.zeros((scenario.steps + 1, samples), bool)
    for t in range(scenario.steps + 1):
        x = positions[t] + e[:, :2]
        for o, p, ref in zip(scenario.obstacles, params, references[t]):
            values = {STATE[0]: x[:, 0] - ref[0], STATE[1]: x[:, 1] - ref[1], **p}
            inside = np.ones(samples, bool)
            for c in o.constraints:
                f = _evaluate(c.polynomial, values)
                inside &= (f >= c.lower) & (f <= c.upper)
            hits[t] |= inside
        w = rng.multivariate_normal(np.zeros(2), scenario.accel_cov, size=samples)
        e = e @ a.T + w @ b.T
    step, total = hits.mean(axis=1), hits.any(axis=0).mean()
    se = lambda p: np.sqrt(p * (1 - p) / samples)
    return step, se(step), total, se(total)


def test_momrisk_plan_is_certified_against_an_independent_monte_carlo(checked):
    _, summary, (step, step_se, total, total_se) = checked
    upper = np.array(summary["momrisk_per_step"]["upper"])
    lower = np.array(summary["momrisk_per_step"]["lower"])
    assert upper.shape == step.shape == (summary["config"]["steps"] + 1,)
    # The certified per-step bounds bracket what is seen, up to 3 standard errors.
    assert np.all(upper >= step - 3.0 * step_se - 1e-12), (upper, step, step_se)
    assert np.all(lower <= step + 3.0 * step_se + 1e-12), (lower, step, step_se)
    # Boole over the steps: the plan's summed bounds are within the budget, and the
    # total risk seen is below them.
    assert upper.sum() <= summary["delta"] + 1e-9
    assert total <= upper.sum() + 3.0 * total_se
    # The plan's real collision risk is within the budget (up to its standard error).
    assert total <= summary["delta"] + total_se, (total, total_se)


def test_momrisk_plan_sits_on_its_chance_constraints(checked):
    # Not a plan that ignores the obstacles: some chance constraint is active, and the
    # independent Monte Carlo sees collisions where the plan spends its budget.
    _, summary, (step, _, total, _) = checked
    row = summary["methods"]["momrisk"]
    assert row["solver_success"], row["solver_message"]
    assert row["active_constraints"], "the optimum should sit on some chance constraint"
    assert total > 0.0, "no collision in the independent Monte Carlo: the plan never comes near an obstacle"
    upper = np.array(summary["momrisk_per_step"]["upper"])
    assert step[np.argmax(upper)] > 0.0


def test_example_monte_carlo_agrees_with_the_independent_one(checked):
    # The example's own verification (examples/trajopt/verify.py, in JAX) estimates the
    # same probability from other draws: the two agree within their standard errors.
    _, summary, (step, step_se, total, total_se) = checked
    row = summary["methods"]["momrisk"]
    assert abs(row["mc_risk"] - total) <= 4.0 * np.hypot(row["mc_stderr"], total_se) + 1e-12, (row["mc_risk"], total)
    mc, mc_se = np.array(row["mc_step_risk"]), np.array(row["mc_step_stderr"])
    assert np.all(np.abs(mc - step) <= 4.0 * np.hypot(mc_se, step_se) + 1e-12), (mc, step)


def test_momrisk_plan_is_cheaper_than_cantelli(instance):
    # Both are certified; tighter bounds must buy a cheaper plan, not just a valid one
    # (quick instance, 2026-12-12: 12.38 against 13.24; tiny, 2026-12-23: 12.35 against 12.95).
    _, summary, _ = instance
    costs = {name: row["cost"] for name, row in summary["methods"].items()}
    assert summary["methods"]["cantelli"]["solver_success"], summary["methods"]["cantelli"]["solver_message"]
    assert costs["momrisk"] < costs["cantelli"] - 0.1, costs


def test_writes_summary_and_figures(instance):
    _, summary, out = instance
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    for name in ("scenario.png", "risk_per_step.png"):
        assert (out / name).stat().st_size > 10_000
    for method in METHODS:
        row = summary["methods"][method]
        for field in ("cost", "mc_risk", "mc_stderr", "delta", "wall_s", "holds", "active_constraints", "solver_success"):
            assert field in row, (method, field)


def test_hulls_hold_every_unsafe_point():
    # The localisation is only sound if each hull contains the unsafe set for every
    # parameter value: sample points around it and parameters, and look.
    scenario = make_scenario(steps=4)
    key = jax.random.key(0)
    for j, o in enumerate(scenario.obstacles):
        lo, hi = o.hull
        k_x, k_p = jax.random.split(jax.random.fold_in(key, j))
        x = np.asarray(jax.random.uniform(k_x, (200_000, 2), minval=1.5 * lo, maxval=1.5 * hi))
        values = {STATE[0]: x[:, 0], STATE[1]: x[:, 1]}
        for i, (v, d) in enumerate(o.parameters.items()):
            values[v] = d.sample(jax.random.fold_in(k_p, i), (x.shape[0],))
        unsafe = np.ones(x.shape[0], bool)
        for c in o.constraints:
            f = np.asarray(c.polynomial.evaluate(values))
            unsafe &= (f >= c.lower) & (f <= c.upper)
        assert unsafe.any(), o.name
        assert np.all((x[unsafe] >= lo) & (x[unsafe] <= hi)), o.name


def test_substitute_composes_exactly():
    p = mr.parse_polynomial("-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q")
    x1, x2 = mr.Polynomial.variable("x1"), mr.Polynomial.variable("x2")
    moved = p.substitute({"x1": (x2 - 1.0) * 0.5, "x2": x1 + 2.0 * x2})
    a, b, q = 0.3, -0.7, 0.4
    # By hand: u1 = (b - 1) / 2, u2 = a + 2 b.
    u1, u2 = (b - 1.0) * 0.5, a + 2.0 * b
    expected = -(u1**4) + 0.5 * (u1**2 - u2**2) + 0.1 * q
    assert float(moved.evaluate({"x1": a, "x2": b, "q": q})) == pytest.approx(expected, rel=1e-14)
    assert p.substitute({"x1": 2.0}).variables == ("q", "x2")
    assert p.substitute({}) == p


def test_with_budget_shares_compilation_and_matches_a_fresh_planner():
    # A budget sweep reuses one compiled planner; its plans must be those of a planner
    # built for that budget from scratch, and respect the new budget.
    from examples.trajopt.planner import Planner, warm_start
    from examples.trajopt.risk import cantelli_method

    base = make_scenario(steps=8)
    planner = Planner(base, cantelli_method(base))
    tight = make_scenario(steps=8, delta=0.01)
    swept = planner.with_budget(tight.delta, tight.step_delta)
    assert swept._risk is planner._risk and planner.scenario.delta == base.delta
    initial = warm_start(base)
    plan = swept.optimise(initial)
    fresh = Planner(tight, cantelli_method(tight)).optimise(initial)
    assert plan.success and fresh.success
    np.testing.assert_allclose(plan.controls, fresh.controls, atol=1e-9)
    assert plan.risk.sum() <= tight.delta * (1 + 1e-6)
    assert np.all(plan.risk.sum(axis=1) <= tight.step_delta * (1 + 1e-6))
