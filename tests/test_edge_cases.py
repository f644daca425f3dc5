"""Edge cases of the risk model, each with its defined behaviour.

Truths are closed forms (or `tests.campaign.truth`, which never goes through the
library); tolerances are float64 rounding unless a comment says otherwise.
"""

import math
import os
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momrisk_jax as mr
from momrisk_jax import Constraint, MomriskError, Polynomial, Problem, StateSpec
from momrisk_jax.advanced import MAX_DEGREE, RiskModel
from momrisk_jax import _distributions as D

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EPS = np.finfo(np.float64).eps
# A bound may miss a truth by its own rounding: moments are sums of O(d) terms of
# size <= sum |c_k| (certificate coefficients), so allow 1e-9 where noted.
TOL = 1e-9

x, y = Polynomial.variable("x"), Polynomial.variable("y")


def problem(variables, constraints, state=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # unused variables are fine here
        return Problem(variables=variables, constraints=tuple(Constraint(*c) for c in constraints), state=state)


def values(bounds):
    """`[lower, upper]` of a `Bounds` as Python floats."""
    return [float(bounds.lower), float(bounds.upper)]


def brackets(bounds, truth, tol=TOL):
    lower, upper = values(bounds)
    assert 0.0 <= lower <= upper <= 1.0
    assert lower - tol <= truth <= upper + tol, (lower, truth, upper)


# --- K covering or missing the enclosure: the risk is known exactly -----------------


_RANGE = mr.advanced.enclosure(x**2, {"x": (-1.0, 1.0)})  # [0, 1] widened by a rounding margin


@pytest.mark.parametrize(
    "lower,upper,expected",
    [(-1.0, 5.0, 1.0), (*_RANGE, 1.0), (2.0, 3.0, 0.0), (-3.0, -1e-3, 0.0), (_RANGE[1] * (1 + EPS), 2.0, 0.0)],
    ids=["covers", "equals-the-enclosure", "misses-above", "misses-below", "just-above-the-enclosure"],
)
def test_interval_covering_or_missing_the_enclosure_gives_exact_bounds(lower, upper, expected):
    # x^2 for x ~ U(-1, 1) ranges over [0, 1].
    p = problem({"x": D.uniform(-1, 1)}, [(x**2, lower, upper)])
    scaling = mr.advanced.scale(p)
    lo, hi = values(RiskModel(mr.advanced.plan(scaling, mr.advanced.certify(scaling, 10, method="paper"), 10)).bounds())
    assert lo == hi == expected
    assert mr.advanced.plan(scaling, mr.advanced.certify(scaling, 10, method="paper"), 10).describe()["constraints"][0]["trivial_risk"] == expected


def test_a_missed_constraint_makes_the_intersection_zero_and_a_covering_one_drops_out():
    U = D.uniform(-1, 1)
    single = RiskModel(problem({"x": U}, [(x**2, 0.1, 0.5)]), 10, method="paper").bounds()
    missed = RiskModel(problem({"x": U, "y": U}, [(x**2, 0.1, 0.5), (y, 2.0, 3.0)]), 10, method="paper").bounds()
    covered = RiskModel(problem({"x": U, "y": U}, [(x**2, 0.1, 0.5), (y, -2.0, 3.0)]), 10, method="paper").bounds()
    assert values(missed) == [0.0, 0.0]
    assert values(covered) == values(single)
    brackets(single, math.sqrt(0.5) - math.sqrt(0.1))


def test_covering_interval_at_every_state():
    state = StateSpec(("x",), np.array([-1.0]), np.array([1.0]))
    model = RiskModel(problem({"x": D.uniform(-0.1, 0.1)}, [(x, -1.2, 1.2)], state), 10, method="paper")
    for s in (-1.0, 0.0, 1.0):
        assert values(model.bounds(np.array([s]))) == [1.0, 1.0]


# --- K narrower than 1e-6 -----------------------------------------------------------


@pytest.mark.parametrize("half_width", [1e-8, 1e-12, 0.0], ids=["2e-8", "2e-12", "zero"])
def test_narrow_interval_around_a_discrete_atom_brackets_its_mass(half_width):
    # The atom 0.3 carries 0.4; K = [0.3 - w, 0.3 + w] (w = 0: the single point 0.3).
    dist = D.discrete([0.3, 0.7], [0.4, 0.6])
    model = RiskModel(problem({"x": dist}, [(x, 0.3 - half_width, 0.3 + half_width)]), 20, method="paper")
    brackets(model.bounds(), 0.4)


def test_narrow_interval_with_a_continuous_distribution_brackets_its_tiny_mass():
    model = RiskModel(problem({"x": D.uniform(-1, 1)}, [(x, 0.1, 0.1 + 1e-7)]), 20, method="paper")
    brackets(model.bounds(), 0.5e-7, tol=1e-15)


def test_narrow_interval_missing_every_atom_brackets_zero():
    dist = D.discrete([0.3, 0.7], [0.4, 0.6])
    model_bounds = RiskModel(problem({"x": dist}, [(x, 0.5, 0.5 + 1e-7)]), 20, method="paper").bounds()
    brackets(model_bounds, 0.0)
    assert float(model_bounds.lower) == 0.0


# --- point masses ---------------------------------------------------------------------


def test_one_point_discrete_distribution_alone_is_an_exact_risk():
    model = RiskModel(problem({"x": D.discrete([0.5])}, [(x**2, 0.0, 0.3)]), 10, method="paper")
    assert values(model.bounds()) == [1.0, 1.0]
    model = RiskModel(problem({"x": D.discrete([0.5])}, [(x**2, 0.3, 1.0)]), 10, method="paper")
    assert values(model.bounds()) == [0.0, 0.0]


def test_one_point_discrete_distribution_next_to_a_continuous_one():
    # x = 0.5 always: 0.5 y + 0.5 in [0, 0.5] iff y in [-1, 0]: probability 1/2.
    model = RiskModel(problem({"x": D.discrete([0.5]), "y": D.uniform(-1, 1)}, [(x * y + x, 0.0, 0.5)]), 10, method="paper")
    brackets(model.bounds(), 0.5)


@pytest.mark.parametrize(
    "make",
    [
        lambda: D.uniform(1.0, 1.0),
        lambda: D.beta(2.0, 2.0, 1.0, 1.0),
        lambda: D.truncated_normal(0.0, 1.0, 1.0, 1.0),
        lambda: D.moments([1.0, 1.0, 1.0], 1.0, 1.0),
    ],
    ids=["uniform", "beta", "truncated_normal", "moments"],
)
def test_continuous_family_on_a_single_point_points_to_discrete(make):
    with pytest.raises(MomriskError, match=r"for a point mass use discrete\(values=\[v\]\)"):
        make()


def test_single_point_support_in_a_problem_file_names_the_field():
    text = textwrap.dedent(
        """
        [[constraints]]
        polynomial = "x"
        lower = 0
        upper = 1
        [variables.x]
        distribution = "uniform"
        low = 0.5
        high = 0.5
        """
    )
    with pytest.raises(MomriskError, match=r"variables\.x.*discrete\(values=\[v\]\)"):
        mr.advanced.parse_problem(text)


# --- degrees ---------------------------------------------------------------------------


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_lowest_degrees_give_valid_bounds(degree):
    model = RiskModel(problem({"x": D.uniform(-1, 1)}, [(x**2, 0.1, 0.5)]), degree, method="paper")
    brackets(model.bounds(), math.sqrt(0.5) - math.sqrt(0.1))


@pytest.mark.parametrize("degree", [0, -1, 2.5, True])
def test_degree_below_one_or_not_an_integer_is_an_error(degree):
    with pytest.raises(MomriskError, match="degree"):
        RiskModel(problem({"x": D.uniform(-1, 1)}, [(x**2, 0.1, 0.5)]), degree, method="paper")


@pytest.mark.parametrize("degree", [MAX_DEGREE + 1, 10**9])
def test_degree_beyond_max_degree_names_the_limit(degree):
    with pytest.raises(MomriskError, match=rf"\b{MAX_DEGREE}\b.*MAX_DEGREE"):
        RiskModel(problem({"x": D.uniform(-1, 1)}, [(x**2, 0.1, 0.5)]), degree, method="paper")


def test_degree_beyond_max_degree_is_an_error_even_when_no_certificate_is_needed():
    with pytest.raises(MomriskError, match="MAX_DEGREE"):
        RiskModel(problem({"x": D.uniform(-1, 1)}, [(x**2, -1.0, 5.0)]), MAX_DEGREE + 1, method="paper")


# --- states at the workspace corners ---------------------------------------------------


def _corner_model():
    # x = s + w, w ~ U(-0.1, 0.1), s in [-1, 1]; unsafe: x^2 in [0.8, 1].
    state = StateSpec(("x",), np.array([-1.0]), np.array([1.0]))
    return RiskModel(problem({"x": D.uniform(-0.1, 0.1)}, [(x**2, 0.8, 1.0)], state), 20, method="paper")


def test_states_at_the_workspace_corners_give_valid_bounds_and_finite_gradients():
    model = _corner_model()
    # At s = +-1: x^2 in [0.8, 1] iff |x| in [sqrt(0.8), 1], i.e. w in [sqrt(0.8) - 1, 0].
    truth = (1.0 - math.sqrt(0.8)) / 0.2
    for s in (-1.0, 1.0):
        brackets(model.bounds(np.array([s])), truth)
        for f in (model.lower, model.upper):
            g = jax.grad(f)(jnp.array([s]))
            assert np.all(np.isfinite(np.asarray(g)))
        assert jax.jit(model.bounds)(jnp.array([s])).result == mr.RESULTS.successful


def test_two_dimensional_workspace_corners_against_quadrature():
    from tests.campaign import TruthDist, truth

    state = StateSpec(("x", "y"), np.array([-0.5, 0.0]), np.array([0.5, 0.4]))
    p = x * x + x * y + y
    model = RiskModel(problem({"x": D.uniform(-0.1, 0.1), "y": D.beta(2.0, 3.0, -0.2, 0.2)}, [(p, 0.1, 0.3)], state), 20, method="paper")
    for s in [(-0.5, 0.0), (-0.5, 0.4), (0.5, 0.0), (0.5, 0.4)]:
        # q(w) = p(s + w) as a polynomial in the noise w, by hand.
        a, b = s
        q = {(0, 0): a * a + a * b + b, (1, 0): 2 * a + b, (0, 1): a + 1.0, (2, 0): 1.0, (1, 1): 1.0}
        t = truth([(q, 0.1, 0.3, 0.0)], [TruthDist("uniform", -0.1, 0.1), TruthDist("beta", -0.2, 0.2, a=2.0, b=3.0)], 0)
        brackets(model.bounds(np.array(s)), t["strict"], tol=t["tol"])
        g = jax.grad(model.upper)(jnp.array(s))
        assert np.all(np.isfinite(np.asarray(g)))


def test_gradient_at_a_workspace_corner_is_the_derivative_from_inside():
    model = _corner_model()
    s, h = 1.0, 1e-6
    g = float(jax.grad(model.upper)(jnp.array([s]))[0])
    # One-sided difference from inside the workspace, and its O(h) error bound via a
    # second difference.
    f0, f1, f2 = (float(model.upper(np.array([s - k * h]))) for k in (0, 1, 2))
    fd = (f0 - f1) / h
    assert abs(g - fd) <= 10 * abs(f0 - 2 * f1 + f2) / h + 1e-6 * abs(fd)


def test_state_outside_the_workspace_is_flagged_the_same_eagerly_and_under_jit():
    model = _corner_model()
    for bounds in (model.bounds, jax.jit(model.bounds)):
        for s in (1.5, jnp.nan):
            b = bounds(jnp.array([s]))
            assert values(b) == [0.0, 1.0] and b.result == mr.RESULTS.state_outside_workspace


# --- float32 ---------------------------------------------------------------------------


def test_float32_state_is_upcast_exactly_when_x64_is_on():
    """Documented behaviour: with x64 on, a float32 state is converted exactly to
    float64, so the bounds are those of the float32 *value* (0.1f = 0.100000001490116...),
    not of the decimal 0.1, and they are float64."""
    model = _corner_model()
    s32 = np.array([0.9], dtype=np.float32)
    b32 = model.bounds(s32)
    b64 = model.bounds(s32.astype(np.float64))
    assert b32.lower.dtype == b32.upper.dtype == jnp.float64
    assert values(b32) == values(b64)
    b32j = model.bounds(jnp.asarray(s32))  # a jax float32 array: the same
    assert values(b32j) == values(b64)


_X64_OFF = """
import numpy as np, jax
import momrisk_jax as mr
x = mr.Polynomial.variable("x")
state = mr.StateSpec(("x",), np.array([-1.0]), np.array([1.0]))
problem = mr.Problem(
    variables={"x": mr.uniform(np.float32(-0.1), np.float32(0.1))},
    constraints=(mr.Constraint(x**2, np.float32(0.1), np.float32(0.5)),),
    state=state,
)
def report(name, f):
    try:
        out = f()
    except mr.MomriskError as e:
        print(name, "MomriskError", "jax_enable_x64" in str(e))
    except Exception as e:
        print(name, "OTHER", type(e).__name__, e)
    else:
        print(name, "NOERROR", out)
s32 = np.array([0.2], dtype=np.float32)
report("build", lambda: mr.advanced.RiskModel(problem, 10, method="paper"))
jax.config.update("jax_enable_x64", True)
model = mr.advanced.RiskModel(problem, 10, method="paper")
jax.config.update("jax_enable_x64", False)
report("bounds", lambda: model.bounds(s32))
report("upper", lambda: model.upper(s32))
report("batch_bounds", lambda: model.batch_bounds(s32[None]))
report("moments", lambda: mr.advanced.plan_moments(x, {"x": mr.uniform(-1, 1)}, 4).moments())
report("z_moments", lambda: mr.advanced.z_moments(x, {"x": mr.uniform(-1, 1)}, 4))
"""


def test_float32_input_with_x64_off_is_a_clear_error_never_a_float32_bound():
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    env["JAX_PLATFORMS"] = "cpu"
    run = subprocess.run(
        [sys.executable, "-c", _X64_OFF], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    lines = dict(line.split(" ", 1) for line in run.stdout.strip().splitlines())
    assert set(lines) == {"build", "bounds", "upper", "batch_bounds", "moments", "z_moments"}
    for name, outcome in lines.items():
        assert outcome == "MomriskError True", f"{name}: {outcome}"


# --- rounding at the last bit -----------------------------------------------------------


@pytest.mark.parametrize("degree", [10, 40])
def test_zero_width_interval_of_a_continuous_variable_has_lower_bound_zero(degree):
    # P(x = 0.3) = 0 exactly for x ~ U(0, 1).
    lower = RiskModel(problem({"x": D.uniform(0, 1)}, [(x, 0.3, 0.3)]), degree, method="paper").lower()
    assert float(lower) <= 0.0


def test_interval_holding_every_atom_has_risk_exactly_one():
    # K = [min, max] of the atoms holds all of the mass. The enclosure's margin keeps K
    # from covering it, but the extremes are attained at the end atoms and proven, so
    # the constraint is known to hold everywhere (it used to need a certificate, whose
    # lower bound lost the end atoms to the margin's sliver: issue 11).
    atoms = [-0.789009440859541, -0.6009691120635734, -0.2697796635103429, 0.34398975591271874, 0.8842262210129956]
    weights = [0.1294957593808738, 0.31539265297457925, 0.09469582551078502, 0.40490675593208997, 0.05550900620167199]
    p = problem({"x": D.discrete(atoms, weights)}, [(x, atoms[0], atoms[-1])])
    assert mr.advanced.scale(p).scalings[0].trivial == 1.0
    assert values(RiskModel(p, 20, method="paper").bounds()) == [1.0, 1.0]


# --- memory ---------------------------------------------------------------------------------


def test_state_dependent_model_of_degree_100_builds_in_bounded_memory():
    from tests.campaign import TruthDist, substitute, truth

    state = StateSpec(("x1",), np.array([0.0]), np.array([1.0]))
    p1, p2 = Polynomial.variable("x1"), Polynomial.variable("x2")
    model = RiskModel(
        problem({"x1": D.uniform(-0.1, 0.1), "x2": D.uniform(0.0, 1.0)}, [(p1**4 + p1 * p2**4, 0.1, 0.5)], state), 100
    , method="paper")
    # The truth at s = 0.5: q(w, x2) = (0.5 + w)^4 + (0.5 + w) x2^4.
    terms = [(1.0, {"x1": 4}), (1.0, {"x1": 1, "x2": 4})]
    q = substitute(terms, ["x1", "x2"], {"x1": (0.5, {"x1": 1.0}), "x2": (0.0, {"x2": 1.0})}, ["x1", "x2"])
    t = truth([(q, 0.1, 0.5, 0.0)], [TruthDist("uniform", -0.1, 0.1), TruthDist("uniform", 0.0, 1.0)], 0)
    brackets(model.bounds(np.array([0.5])), t["strict"], tol=t["tol"])
