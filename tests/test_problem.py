"""Problem files and `Problem` validation; Monte Carlo estimates of the problems."""

import math
import pathlib
import textwrap
import warnings

import numpy as np
import pytest
import scipy.integrate
import scipy.stats

from momrisk_jax._distributions import beta, discrete, moments, truncated_normal, uniform
from momrisk_jax._errors import MomriskError
from momrisk_jax._montecarlo import monte_carlo
from momrisk_jax._polynomial import parse_polynomial
from momrisk_jax._problem import Constraint, Problem, StateSpec, load_problem, parse_problem

EXAMPLES = pathlib.Path(__file__).resolve().parent.parent / "examples" / "problems"

BASE = """
[[constraints]]
polynomial = "x1^2 + q"
lower = 0.1
upper = 0.5

[variables.x1]
distribution = "uniform"
low = -0.5
high = 0.5

[variables.q]
distribution = "beta"
a = 2
b = 3
"""


VARIABLES_ONLY = "[variables.x1]" + BASE.split("[variables.x1]")[1]


def parse(text: str) -> Problem:
    return parse_problem(textwrap.dedent(text), source="test.toml")


def error_of(text: str) -> str:
    with pytest.raises(MomriskError) as info:
        parse(text)
    return str(info.value)


# --- the example files ---------------------------------------------------------------


def test_examples_load():
    ill = load_problem(EXAMPLES / "illustrative.toml")
    assert (ill.degree, ill.scaling, list(ill.variables)) == (66, "none", ["x", "q"])
    assert ill.constraints[0] == Constraint(parse_polynomial("0.5*x - 0.5*q"), -0.4, 0.0)
    q = ill.variables["q"]
    assert (q.a, q.b, q.low, q.high) == pytest.approx((3 - math.sqrt(2), 3 + math.sqrt(2), 0, 1), abs=1e-15)

    ex1 = load_problem(EXAMPLES / "example1.toml")
    assert (ex1.degree, ex1.scaling) == (88, "none")
    assert ex1.constraints[0] == Constraint(parse_polynomial("-x1^4 + 0.5*x1^2 - 0.5*x2^2 + 0.1*q"), -0.1, 0.2)
    assert (ex1.variables["x2"].low, ex1.variables["x2"].high) == (-0.8, -0.5)

    ex2 = load_problem(EXAMPLES / "example2.toml")
    p = ex2.constraints[0].polynomial
    assert (ex2.degree, p.degree, len(p.coeffs), ex2.constraints[0].lower, ex2.constraints[0].upper) == (48, 5, 57, 0.84, 1.0)
    terms = {tuple(sorted(zip(p.variables, row))): c for row, c in zip(p.exponents.tolist(), p.coeffs)}
    assert terms[(("q", 0), ("x1", 0), ("x2", 0), ("x3", 0))] == 0.9487722614
    assert terms[(("q", 1), ("x1", 0), ("x2", 0), ("x3", 0))] == -1.0
    assert terms[(("q", 0), ("x1", 1), ("x2", 1), ("x3", 1))] == -1.8302
    assert terms[(("q", 0), ("x1", 0), ("x2", 0), ("x3", 5))] == -0.3173

    st = load_problem(EXAMPLES / "example1_state.toml")
    assert st.scaling == "auto" and st.state.variables == ("x1", "x2")
    np.testing.assert_array_equal(st.state.low, [-0.5, -0.8])
    np.testing.assert_array_equal(st.state.high, [0.5, -0.2])
    assert (st.variables["x1"].low, st.variables["x1"].high) == (-0.05, 0.05)


def test_every_distribution_loads():
    p = parse(
        """
        degree = 8
        scaling = "none"
        [[constraints]]
        polynomial = "(a + b + c + d + e) / 5"
        lower = 0
        upper = 1
        [variables.a]
        distribution = "uniform"
        low = 0
        high = 1
        [variables.b]
        distribution = "beta"
        a = 2
        b = 2.5
        [variables.c]
        distribution = "truncated_normal"
        mean = 0
        std = 0.2
        low = -1
        high = 1
        [variables.d]
        distribution = "discrete"
        values = [0, 0.5, 1]
        weights = [1, 2, 1]
        [variables.e]
        distribution = "moments"
        moments = [1, 0.5, 0.3333333333333333, 0.25, 0.2]
        low = 0
        high = 1
        """
    )
    assert type(p.variables["b"]).__name__ == "Beta" and p.variables["b"].high == 1.0
    np.testing.assert_allclose(p.variables["d"].weights, [0.25, 0.5, 0.25])
    assert p.scaling == "none" and p.degree == 8 and p.state is None


# --- every field error names the field ------------------------------------------------


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("degree = 4\nscaling = = 3\n", ["test.toml: invalid TOML", "line 2"]),
        ("degre = 4\n" + BASE, ["unknown field 'degre' at the top level", "did you mean 'degree'?"]),
        (BASE.replace("lower = 0.1", "lowr = 0.1"), ["unknown field 'lowr' in constraints[0]", "did you mean 'lower'?"]),
        (BASE.replace("high = 0.5", "hihg = 0.5"), ["unknown field 'hihg' in [variables.x1]; did you mean 'high'?"]),
        (BASE.replace("b = 3", "b = 3\nmean = 2"), ["unknown field 'mean' in [variables.q]"]),
        (BASE.replace("high = 0.5\n", ""), ["variables.x1: missing field 'high'"]),
        (BASE.replace("upper = 0.5\n", "").replace("lower = 0.1\n", ""), ["constraints[0]: give lower, upper or both"]),
        (BASE.replace('distribution = "uniform"\n', ""), ["variables.x1: missing field 'distribution'"]),
        (BASE.replace('"uniform"', '"unifrom"'), ["variables.x1.distribution: unknown distribution 'unifrom'", "did you mean 'uniform'?"]),
        (BASE.replace('"uniform"', "3"), ["variables.x1.distribution: unknown distribution 3"]),
        (BASE.replace("lower = 0.1", "lower = true"), ["constraints[0].lower must be a finite number or -inf", "got True"]),
        (BASE.replace("upper = 0.5", 'upper = "0.5"'), ["constraints[0].upper must be a finite number or inf", "got '0.5'"]),
        (BASE.replace("low = -0.5", 'low = "a"'), ["variables.x1.low must be a number"]),
        (BASE.replace("low = -0.5", "low = false"), ["variables.x1.low must be a number, got False"]),
        (BASE.replace("low = -0.5", "low = nan"), ["variables.x1.low must be finite"]),
        (BASE.replace("upper = 0.5", "upper = -inf"), ["constraints[0].upper must be a finite number or inf", "got -inf"]),
        (BASE.replace("upper = 0.5", "upper = nan"), ["constraints[0].upper must be a finite number or inf", "got nan"]),
        (BASE.replace("low = -0.5", "low = 0.7"), ["variables.x1.low must be < high"]),
        (BASE.replace("a = 2", "a = 0"), ["variables.q.a must be > 0"]),
        (BASE.replace("lower = 0.1", "lower = 0.6"), ["constraints[0]: empty interval, lower must be <= upper"]),
        ("degree = true\n" + BASE, ["degree must be an integer >= 1, got True"]),
        ("degree = 2.5\n" + BASE, ["degree must be an integer >= 1, got 2.5"]),
        ("degree = 0\n" + BASE, ["degree must be an integer >= 1, got 0"]),
        ('scaling = "Auto"\n' + BASE, ["scaling must be \"auto\" or \"none\", got 'Auto'", "did you mean 'auto'?"]),
        ("scaling = 1\n" + BASE, ["scaling must be \"auto\" or \"none\", got 1"]),
        (VARIABLES_ONLY, ["constraints: no constraints; add at least one [[constraints]] table"]),
        ("constraints = []\n" + VARIABLES_ONLY, ["no constraints"]),
        ("[constraints]\npolynomial = 'x'\nlower = 0\nupper = 1\n", ["constraints must be an array of tables"]),
        ("constraints = [1]\n", ["constraints[0] must be a table"]),
        (BASE.replace("x1^2 + q", "x1^2 + q + x3"), ["constraints[0].polynomial uses 'x3', which is not defined", "[variables.x3]"]),
        (BASE.replace("x1^2 + q", "x1^2 + q)"), ["constraints[0].polynomial: unexpected ')' at column 9"]),
        (BASE.replace('"x1^2 + q"', "3"), ["constraints[0].polynomial must be a polynomial or a string"]),
        (BASE.replace('"x1^2 + q"', '"2 + 3"'), ["constraints[0].polynomial is constant"]),
        (BASE.replace("[variables.x1]", '[variables."x 1"]'), ["variables: 'x 1' is not a valid variable name"]),
        ("variables = 3\n" + BASE.split("[variables.x1]")[0], ["variables must be a table"]),
        (BASE + "[state]\nvariables = ['x1']\nlow = [0]\n", ["state: missing field 'high'"]),
        (BASE + "[state]\nvariables = ['x1']\nlow = [0]\nhigh = [1]\nextra = 1\n", ["unknown field 'extra' in [state]"]),
        (BASE + "[state]\nvariables = ['x9']\nlow = [0]\nhigh = [1]\n", ["state.variables[0]: 'x9' is not a defined variable"]),
        (BASE + "[state]\nvariables = ['x1', 'x1']\nlow = [0, 0]\nhigh = [1, 1]\n", ["state.variables lists 'x1' twice"]),
        (BASE + "[state]\nvariables = []\nlow = []\nhigh = []\n", ["state.variables must not be empty"]),
        (BASE + "[state]\nvariables = 'x1'\nlow = [0]\nhigh = [1]\n", ["state.variables must be a list"]),
        (BASE + "[state]\nvariables = ['x1']\nlow = [0, 1]\nhigh = [1]\n", ["state.low must have one entry per state variable (1: x1), got 2"]),
        (BASE + "[state]\nvariables = ['x1']\nlow = [2]\nhigh = [1]\n", ["state: empty workspace for x1, state.low[0] = 2.0 must be <= state.high[0] = 1.0"]),
        (BASE + "[state]\nvariables = ['x1']\nlow = [nan]\nhigh = [1]\n", ["state.low[0] must be finite"]),
        (BASE + "[state]\nvariables = ['x1']\nlow = 0\nhigh = [1]\n", ["state.low must be a list of numbers"]),
        (BASE + "[variables.t]\ndistribution = 'truncated_normal'\nmean = 0\nstd = -1\nlow = 0\nhigh = 1\n", ["variables.t.std must be > 0"]),
        (BASE + "[variables.d]\ndistribution = 'discrete'\nvalues = [1, 'a']\n", ["variables.d.values[1] must be a number"]),
        (BASE + "[variables.m]\ndistribution = 'moments'\nmoments = [2, 0, 1]\nlow = -1\nhigh = 1\n", ["variables.m.moments[0] must be 1"]),
    ],
)
def test_field_errors(text, fragments):
    message = error_of(text)
    assert message.startswith("test.toml: ") or message.startswith("test.toml: invalid TOML")
    for fragment in fragments:
        assert fragment in message


def test_unused_variable_warns():
    with pytest.warns(UserWarning, match="variable 'y' is defined but no constraint polynomial uses it"):
        parse(BASE + "[variables.y]\ndistribution = 'uniform'\nlow = 0\nhigh = 1\n")


def test_no_warning_when_all_used():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parse(BASE)


def test_load_problem_file_errors(tmp_path):
    with pytest.raises(MomriskError, match="problem file 'nowhere.toml' not found"):
        load_problem("nowhere.toml")
    with pytest.raises(MomriskError, match="is a directory"):
        load_problem(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe")
    with pytest.raises(MomriskError, match="not UTF-8"):
        load_problem(bad)
    good = tmp_path / "good.toml"
    good.write_text(BASE.replace("lower = 0.1", "lower = 0.9"))
    with pytest.raises(MomriskError, match=f"^{good}: constraints\\[0\\]: empty interval"):
        load_problem(good)


# --- Problem built in Python is validated the same way ---------------------------------


def make(**overrides) -> Problem:
    fields = dict(
        variables={"x": uniform(-1, 1), "q": beta(2, 2)},
        constraints=(Constraint(parse_polynomial("x + q"), 0.0, 0.5),),
    )
    fields.update(overrides)
    return Problem(**fields)


@pytest.mark.parametrize(
    "overrides, fragment",
    [
        (dict(constraints=()), "no constraints"),
        (dict(constraints=(Constraint(parse_polynomial("x + q"), 0.5, 0.0),)), "constraints[0]: empty interval, lower must be <= upper"),
        (dict(constraints=(Constraint("x", True, 1.0),)), "constraints[0].lower must be a finite number or -inf (unbounded; or leave lower out), got True"),
        (dict(constraints=(Constraint("x + q", 0, math.nan),)), "constraints[0].upper must be a finite number or inf (unbounded; or leave upper out), got nan"),
        (dict(constraints=(Constraint("x + q", 0, 1), Constraint("x + z", 0, 1))), "constraints[1].polynomial uses 'z', which is not defined"),
        (dict(constraints=(Constraint("x +", 0, 1),)), "constraints[0].polynomial: unexpected end of input at column 4"),
        (dict(constraints=("x + q",)), "constraints[0] must be a Constraint"),
        (dict(degree=0), "degree must be an integer >= 1, got 0"),
        (dict(degree=3.0), "degree must be an integer >= 1, got 3.0"),
        (dict(degree=False), "degree must be an integer >= 1, got False"),
        (dict(scaling="non"), "did you mean 'none'?"),
        (dict(variables={"x": uniform(-1, 1), "q": 0.5}), "variables.q must be a distribution"),
        (dict(variables=[("x", uniform(-1, 1))]), "variables must be a mapping"),
        (dict(variables={"x": uniform(0, 1), "q": beta(2, 2), "bad name": uniform(0, 1)}), "'bad name' is not a valid variable name"),
        (dict(state=StateSpec(("x", "w"), [0, 0], [1, 1])), "state.variables[1]: 'w' is not a defined variable"),
        (dict(state=StateSpec(("x",), [0, 0], [1])), "state.low must have one entry per state variable"),
        (dict(state=StateSpec(("x",), [1], [0])), "state: empty workspace for x"),
        (dict(state=(("x",), [0], [1])), "state must be a StateSpec"),
    ],
)
def test_python_problem_validates(overrides, fragment):
    with pytest.raises(MomriskError) as info:
        make(**overrides)
    assert fragment in str(info.value)


def test_python_problem_normalises():
    p = make(
        constraints=[Constraint("x + q", 0, 1)],
        degree=np.int64(12),
        state=StateSpec(["x"], [-0.5], (0.5,)),
    )
    (c,) = p.constraints
    assert c == Constraint(parse_polynomial("x + q"), 0.0, 1.0) and isinstance(c.lower, float)
    assert p.degree == 12 and type(p.degree) is int
    assert p.state.variables == ("x",) and p.state.low.dtype == np.float64
    assert p.state == StateSpec(("x",), np.array([-0.5]), np.array([0.5]))
    with pytest.warns(UserWarning, match="variable 'q'"):
        make(constraints=(Constraint("x", 0, 1),))


def test_validate_state():
    p = make(state=StateSpec(("x", "q"), [-0.5, 0.0], [0.5, 0.2]))
    np.testing.assert_array_equal(p.validate_state([0.1, 0.2]), [0.1, 0.2])
    for state, fragment in [
        (None, "state: this problem has a [state] table; give one value for each of x, q"),
        ([0.1], "state must have 2 values (one for each of x, q), got shape (1,)"),
        (["a", "b"], "state must be a list of numbers"),
        ([0.1, math.inf], "state[1] (q) must be finite"),
        ([0.6, 0.0], "state[0] (x) = 0.6 is outside the workspace [-0.5, 0.5]"),
    ]:
        with pytest.raises(MomriskError) as info:
            p.validate_state(state)
        assert fragment in str(info.value)
    with pytest.raises(MomriskError, match="--state: this problem has no \\[state\\] table"):
        make().validate_state([0.0], name="--state")
    assert make().validate_state(None) is None


# --- Monte Carlo against an independent truth -------------------------------------------


def illustrative_truth() -> float:
    # P(-0.4 <= (x - q)/2 <= 0) = E_q[P(q - 0.8 <= x <= q)] for x ~ U[-0.5, 0.5].
    a, b = 3 - math.sqrt(2), 3 + math.sqrt(2)
    hit = lambda q: max(0.0, min(q, 0.5) - max(q - 0.8, -0.5))
    value, _ = scipy.integrate.quad(lambda q: scipy.stats.beta.pdf(q, a, b) * hit(q), 0, 1, points=[0.3, 0.5])
    return value


def test_monte_carlo_matches_quadrature():
    truth = illustrative_truth()
    assert truth == pytest.approx(0.70094, abs=1e-5)  # the paper's value
    problem = load_problem(EXAMPLES / "illustrative.toml")
    estimate, stderr = monte_carlo(problem, n_samples=200_000, seed=3, chunk=65_536)
    assert stderr == pytest.approx(math.sqrt(estimate * (1 - estimate) / 200_000))
    assert abs(estimate - truth) < 4 * stderr


def test_monte_carlo_is_deterministic_and_seeded():
    # P(x + y <= 0.5) for independent U[0, 1]: 1/8.
    problem = Problem(variables={"x": uniform(0, 1), "y": uniform(0, 1)}, constraints=(Constraint("x + y", 0, 0.5),))
    first = monte_carlo(problem, n_samples=30_000, seed=5, chunk=10_000)
    assert monte_carlo(problem, n_samples=30_000, seed=5, chunk=10_000) == first
    assert monte_carlo(problem, n_samples=30_000, seed=6, chunk=10_000) != first
    assert abs(first[0] - 0.125) < 4 * first[1]
    # A partial last chunk is masked, not over-counted.
    estimate, stderr = monte_carlo(problem, n_samples=25_001, seed=5, chunk=10_000)
    assert abs(estimate - 0.125) < 4 * stderr


def test_monte_carlo_state_and_errors():
    problem = load_problem(EXAMPLES / "example1_state.toml")
    # At s = (0, -0.5) with small noise the polynomial is about -0.125 + 0.1 q, inside
    # [-0.1, 0.2] when q > 0.25: probability about 0.93 for q ~ Beta(4, 4).
    estimate, _ = monte_carlo(problem, n_samples=20_000, seed=0, state=[0.0, -0.5])
    assert 0.6 < estimate < 1.0
    with pytest.raises(MomriskError, match="state: this problem has a \\[state\\] table"):
        monte_carlo(problem, n_samples=10)
    with pytest.raises(MomriskError, match="outside the workspace"):
        monte_carlo(problem, n_samples=10, state=[0.0, 0.0])
    with pytest.raises(MomriskError, match="n_samples must be an integer >= 1"):
        monte_carlo(problem, n_samples=0, state=[0.0, -0.5])
    with pytest.raises(MomriskError, match="seed must be an integer"):
        monte_carlo(problem, seed=1.5, state=[0.0, -0.5])
    only_moments = Problem(
        variables={"m": moments([1.0, 0.0, 1 / 3], -1, 1)},
        constraints=(Constraint("m", 0, 1),),
    )
    with pytest.raises(MomriskError, match="variables.m: a 'moments' distribution has no samples"):
        monte_carlo(only_moments, n_samples=10)
    discrete_problem = Problem(variables={"d": discrete([0.0, 1.0], [3, 1])}, constraints=(Constraint("d", 0.5, 2),))
    estimate, stderr = monte_carlo(discrete_problem, n_samples=40_000, seed=1)
    assert abs(estimate - 0.25) < 4 * stderr
    tn = Problem(variables={"t": truncated_normal(0, 1, -1, 1)}, constraints=(Constraint("t", 0, 1),))
    estimate, stderr = monte_carlo(tn, n_samples=40_000, seed=1)
    assert abs(estimate - 0.5) < 4 * stderr
