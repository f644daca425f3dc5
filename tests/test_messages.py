"""Error messages a new user reads: plain numbers (no numpy/JAX reprs) and hints for common slips."""

import jax.numpy as jnp
import numpy as np
import pytest

import momrisk_jax as mr
from momrisk_jax._problem import Constraint, Problem, StateSpec

f64, i64 = np.float64, np.int64
UNIT = {"x": mr.uniform(0.0, 1.0)}
ONE = (Constraint("x", 0.1, 0.5),)
BELIEF = Problem({"x": mr.truncated_normal(0, 1, -3, 3)}, ONE, state=StateSpec(["x"], [0.0], [1.0]))


@pytest.mark.parametrize(
    "call,plain",
    [
        (lambda: mr.from_moments(np.array([2.0, 0.5, 0.3]), 0, 1), "got 2.0"),
        (lambda: mr.from_moments([1.0, f64(0.5), "a"], 0, 1), "got [1.0, 0.5, 'a']"),
        (lambda: Problem(UNIT, ONE, degree=i64(-1)), "got -1"),
        (lambda: mr.advanced.RiskModel(Problem(UNIT, ONE), f64(2.5)), "got 2.5"),
        (lambda: mr.monte_carlo(Problem(UNIT, ONE), i64(0)), "got 0"),
        (lambda: mr.monte_carlo(Problem(UNIT, ONE), 10, seed=f64(1)), "got 1.0"),
        (lambda: mr.Polynomial.constant(f64("nan")), "got nan"),
        (lambda: mr.parse_polynomial("x") ** f64(2.5), "got 2.5"),
        (lambda: mr.parse_polynomial("x") / f64(0), "got 0.0"),
        (lambda: mr.parse_polynomial("x") + f64("inf"), "got inf"),
        (lambda: mr.advanced.chebvander(jnp.zeros(2), i64(-1)), "got -1"),
    ],
)
def test_errors_show_plain_numbers(call, plain):
    with pytest.raises(mr.MomriskError) as e:
        call()
    message = str(e.value)
    assert plain in message
    for noise in ("np.", "array(", "Array(", "dtype"):
        assert noise not in message


@pytest.mark.parametrize("text", ["x1^2 + x2^2 <= 1", "x >= 0", "x = 1", "x != 0"])
def test_an_inequality_in_the_polynomial_points_to_lower_upper(text):
    with pytest.raises(mr.MomriskError, match="put the bound in lower/upper"):
        mr.parse_polynomial(text)


@pytest.mark.parametrize("text,name", [("sin(x)", "sin"), ("2*exp(x + 1)", "exp"), ("x + sqrt(y)", "sqrt")])
def test_a_function_call_says_only_polynomials_are_accepted(text, name):
    with pytest.raises(mr.MomriskError, match=rf"{name}\(\.\.\.\) reads as a function call.*only polynomials"):
        mr.parse_polynomial(text)


def test_an_l_above_its_bound_says_which_bound_to_raise():
    # Validity is data: the status names the fix, and throw=True raises it (under jit too).
    model = mr.advanced.RiskModel(BELIEF, 10, sqrt_cov_bound=0.1, method="paper")
    b = model.bounds(jnp.array([0.5]), jnp.array([[0.2]]))
    assert mr.RESULTS[b.result].startswith("some |sqrt_cov[i, j]| exceeds sqrt_cov_bound")
    with pytest.raises(Exception, match="larger sqrt_cov_bound") as e:
        model.bounds(jnp.array([0.5]), jnp.array([[0.2]]), throw=True)
    for noise in ("np.", "array(", "dtype"):
        assert noise not in str(e.value).split("\n")[0]


def test_the_package_namespace_does_not_leak_importlib():
    assert not hasattr(mr, "version") and not hasattr(mr, "PackageNotFoundError")
    assert isinstance(mr.__version__, str)
