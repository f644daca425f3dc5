"""The trajectory-optimisation example (examples/trajopt), end to end on its quick instance."""

import json

import jax
import numpy as np
import pytest

from examples.trajopt.experiment import METHODS, Config, run
from examples.trajopt.scenario import STATE, make_scenario, substitute
from momrisk_jax._polynomial import Polynomial, parse_polynomial


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("trajopt")
    return run(Config.quick(), out, verbose=False), out


def test_writes_summary_and_figures(quick):
    summary, out = quick
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    for name in ("scenario.png", "risk_per_step.png"):
        assert (out / name).stat().st_size > 10_000
    for method in METHODS:
        row = summary["methods"][method]
        for field in ("cost", "mc_risk", "mc_stderr", "delta", "wall_s", "holds", "active_constraints", "solver_success"):
            assert field in row, (method, field)


def test_momrisk_plan_meets_the_budget(quick):
    summary, _ = quick
    row = summary["methods"]["momrisk"]
    assert row["solver_success"], row["solver_message"]
    # The Monte Carlo estimate of the real (untruncated) collision probability.
    assert row["mc_risk"] <= summary["delta"], f"MC risk {row['mc_risk']} +- {row['mc_stderr']}"
    assert row["active_constraints"], "the optimum should sit on some chance constraint"


def test_momrisk_bound_covers_monte_carlo_at_every_step(quick):
    summary, _ = quick
    per_step = summary["momrisk_per_step"]
    upper, lower = np.array(per_step["upper"]), np.array(per_step["lower"])
    mc, stderr = np.array(per_step["mc"]), np.array(per_step["mc_stderr"])
    assert np.all(upper >= mc - 3.0 * stderr)
    assert np.all(lower <= mc + 3.0 * stderr)
    assert per_step["upper_at_least_mc_minus_3_stderr"]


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


def test_substitute_composes():
    p = parse_polynomial("-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q")
    x1, x2 = Polynomial.variable("x1"), Polynomial.variable("x2")
    moved = substitute(p, {"x1": (x2 - 1.0) * 0.5, "x2": x1 + 2.0 * x2})
    a, b, q = 0.3, -0.7, 0.4
    expected = p.evaluate({"x1": (b - 1.0) * 0.5, "x2": a + 2.0 * b, "q": q})
    assert float(moved.evaluate({"x1": a, "x2": b, "q": q})) == pytest.approx(float(expected), rel=1e-12)
