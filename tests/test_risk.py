"""The risk model on static problems: l = 2, both scalings, trivial intervals, transformations."""

import dataclasses
import math

import jax
import numpy as np
import pytest

import momrisk_jax as mr

U = mr.uniform(-1.0, 1.0)


def _problem(constraints, scaling="auto", **variables):
    cons = tuple(mr.Constraint(mr.parse_polynomial(p), lo, hi) for p, lo, hi in constraints)
    return mr.Problem(variables=variables or {"x": U, "y": U}, constraints=cons, scaling=scaling)


@pytest.mark.parametrize("d", [8, 16])
def test_two_linear_constraints_closed_form(d):
    # {0 <= x + y <= 1} ∩ {|x - y| <= 0.5} is a rectangle of area 1/2 inside [-1, 1]^2: P = 1/8.
    p = _problem([("x + y", 0.0, 1.0), ("x - y", -0.5, 0.5)])
    bounds = mr.advanced.RiskModel(p, d, method="paper").bounds()
    lower, upper = bounds.lower, bounds.upper
    assert lower <= 0.125 <= upper
    singles = [mr.advanced.RiskModel(dataclasses.replace(p, constraints=(c,)), d, method="paper").upper() for c in p.constraints]
    assert upper <= min(singles) + 1e-12  # the product bound never loses to a single constraint


def test_two_nonlinear_constraints_half_disc():
    # {x^2 + y^2 <= 1/2} ∩ {x >= 0}: half a disc of radius sqrt(1/2): P = pi/16.
    p = _problem([("x^2 + y^2", 0.0, 0.5), ("x", 0.0, 1.0)])
    model = mr.advanced.RiskModel(p, 16, method="paper")
    bounds = model.bounds()
    lower, upper = bounds.lower, bounds.upper
    assert lower <= math.pi / 16 <= upper
    assert upper - lower < 0.5
    jitted = jax.jit(model.bounds)()
    np.testing.assert_allclose((jitted.lower, jitted.upper), (lower, upper), atol=1e-14)


def test_scalings_agree_on_validity_and_auto_is_tighter():
    # z = 0.3 x y with x, y ~ U[-1, 1]: P(0 <= z <= 0.1) = P(0 <= xy <= 1/3), closed form
    # 1/2 * P(|xy| <= 1/3) = 1/2 * (1/3)(1 + ln 3).
    truth = 0.5 * (1 / 3) * (1 + math.log(3))
    widths = {}
    for scaling in ("none", "auto"):
        bounds = mr.advanced.RiskModel(_problem([("0.3*x*y", 0.0, 0.1)], scaling), 20, method="paper").bounds()
        lower, upper = bounds.lower, bounds.upper
        assert lower <= truth <= upper
        widths[scaling] = float(upper - lower)
    assert widths["auto"] < widths["none"]


def test_trivial_intervals():
    values = lambda m: (float(m.lower()), float(m.upper()))
    assert values(mr.advanced.RiskModel(_problem([("x*y", -2.0, 2.0)]), 10, method="paper")) == (1.0, 1.0)
    assert values(mr.advanced.RiskModel(_problem([("x*y", 1.5, 2.0)]), 10, method="paper")) == (0.0, 0.0)
    # One impossible constraint makes the intersection impossible.
    p = _problem([("x + y", 0.0, 1.0), ("x", 3.0, 4.0)])
    assert values(mr.advanced.RiskModel(p, 10, method="paper")) == (0.0, 0.0)


def test_scaling_none_errors_name_the_field():
    with pytest.raises(mr.MomriskError, match=r"constraints\[0\].polynomial.*leaves \[-1, 1\]"):
        mr.advanced.RiskModel(_problem([("2*x", 0.0, 1.0)], "none"), 10, method="paper")
    with pytest.raises(mr.MomriskError, match=r"constraints\[0\].upper"):
        mr.advanced.RiskModel(_problem([("0.5*x", 0.0, 1.5)], "none"), 10, method="paper")


@pytest.mark.parametrize("degree", [0, -3, 2.5, True])
def test_bad_degree(degree):
    with pytest.raises(mr.MomriskError, match="degree"):
        mr.advanced.RiskModel(_problem([("x", 0.0, 0.5)]), degree, method="paper")


def test_missing_degree():
    with pytest.raises(mr.MomriskError, match="degree: not given"):
        mr.advanced.RiskModel(_problem([("x", 0.0, 0.5)]), method="paper")


def test_x64_off_is_a_clear_error():
    problem = _problem([("x", 0.0, 0.5)])
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(mr.MomriskError, match="jax_enable_x64"):
            mr.advanced.RiskModel(problem, 4, method="paper")
    finally:
        jax.config.update("jax_enable_x64", True)


def test_describe_is_json_serialisable():
    import json

    scaling = mr.advanced.scale(_problem([("x + y", 0.0, 1.0)]))
    info = json.loads(json.dumps(mr.advanced.plan(scaling, mr.advanced.certify(scaling, 8, method="paper"), 8).describe()))
    assert info["degree"] == 8 and info["constraints"][0]["enclosure"][0] <= -2.0
