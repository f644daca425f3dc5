"""Polynomial: parsing, canonical form, evaluation, algebra, splitting, robustness."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from momrisk_jax._errors import MomriskError
from momrisk_jax._polynomial import MAX_DEGREE, MAX_NESTING, MAX_TERMS, Polynomial, parse_polynomial

x1, x2, q = (Polynomial.variable(n) for n in ("x1", "x2", "q"))


# --- parsing against hand-built polynomials ---------------------------------------


def test_parse_matches_operators_and_arrays():
    p = parse_polynomial("-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q")
    assert p == -(x1**4) + 0.5 * (x1**2 - x2**2) + 0.1 * q
    built = Polynomial(["x1", "x2", "q"], [[4, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 1]], [-1.0, 0.5, -0.5, 0.1])
    assert p == built
    assert p.variables == ("q", "x1", "x2")
    assert p.to_dict() == {(1, 0, 0): 0.1, (0, 2, 0): 0.5, (0, 0, 2): -0.5, (0, 4, 0): -1.0}
    assert p.degree == 4 and p.degree_in("x1") == 4 and p.degree_in("x2") == 2 and p.degree_in("absent") == 0


@pytest.mark.parametrize(
    "text, expected",
    [
        ("2*x1*x2", {((1, 1)): 2.0}),
        ("x1**2", {(2,): 1.0}),
        ("-x1^2", {(2,): -1.0}),  # '^' binds tighter than unary minus
        ("-2^2", {(): -4.0}),
        ("2*-x1", {(1,): -2.0}),
        ("- - + -x1", {(1,): -1.0}),
        ("x1/4", {(1,): 0.25}),
        ("3/10*x1", {(1,): 0.3}),  # true division: the float nearest 0.3
        ("(x1 + 1)^2", {(0,): 1.0, (1,): 2.0, (2,): 1.0}),
        ("x1 - x1 + 3", {(): 3.0}),
        ("1e-3*x1 + 2.5E+2 + .5", {(0,): 250.5, (1,): 0.001}),
        ("x1^0", {(): 1.0}),
        ("((x1^2))^3", {(6,): 1.0}),
        ("x1\n  + 1\t", {(0,): 1.0, (1,): 1.0}),
        ("0", {}),
    ],
)
def test_parse_forms(text, expected):
    assert parse_polynomial(text).to_dict() == expected


def test_canonical_form():
    p = Polynomial(["y", "x", "unused"], [[1, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 1], [0, 0, 0]], [1.0, 2.0, 0.0, 0.0, 5.0])
    assert p.variables == ("y",)
    assert p.to_dict() == {(0,): 5.0, (1,): 3.0}
    assert p.exponents.dtype == np.int64 and p.coeffs.dtype == np.float64
    r = parse_polynomial("x*y + x^2 + 1 + y^3 + x + y")
    rows = [tuple(row) for row in r.exponents.tolist()]
    assert len(set(rows)) == len(rows)
    # Sorted: total degree first.
    assert [sum(row) for row in rows] == sorted(sum(row) for row in rows)
    with pytest.raises(ValueError):
        r.exponents[0, 0] = 7  # read-only


def test_zero_polynomial():
    z = parse_polynomial("x - x")
    assert z.variables == () and z.degree == 0 and z.exponents.shape == (0, 0) and str(z) == "0"
    assert float(z.evaluate({})) == 0.0


# --- evaluation ------------------------------------------------------------------


def test_evaluate_matches_numpy():
    rng = np.random.default_rng(0)
    a, b, c = rng.uniform(-1, 1, (3, 50))
    p = parse_polynomial("-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q - 3*x1*x2^3*q^2 + 7")
    expected = -(a**4) + 0.5 * (a**2 - b**2) + 0.1 * c - 3 * a * b**3 * c**2 + 7
    np.testing.assert_allclose(p.evaluate({"x1": a, "x2": b, "q": c}), expected, rtol=1e-13, atol=1e-13)


def test_evaluate_broadcasts_and_ignores_extra_values():
    p = parse_polynomial("x*y + 1")
    out = p.evaluate({"x": np.arange(3.0)[:, None], "y": np.arange(4.0), "unused": "anything"})
    assert out.shape == (3, 4)
    np.testing.assert_allclose(out, np.arange(3.0)[:, None] * np.arange(4.0) + 1)
    assert p.evaluate({"x": 2, "y": 3}).dtype == jnp.float64  # integer inputs promote


def test_evaluate_missing_variable():
    with pytest.raises(MomriskError, match="no value for variable 'y'"):
        parse_polynomial("x + y").evaluate({"x": 1.0})


def test_evaluate_differentiable_at_zero_and_jittable():
    p = parse_polynomial("x^3 + x + x^2*y")
    grad = jax.grad(lambda x, y: p.evaluate({"x": x, "y": y}), argnums=(0, 1))(0.0, 0.0)
    assert [float(g) for g in grad] == [1.0, 0.0]
    f = jax.jit(lambda x: p.evaluate({"x": x, "y": 2.0}))
    assert float(f(1.5)) == pytest.approx(1.5**3 + 1.5 + 2 * 1.5**2)


# --- algebra ---------------------------------------------------------------------


def test_operators_with_scalars():
    assert 1 - x1 == parse_polynomial("1 - x1")
    assert x1 - 1 == parse_polynomial("x1 - 1")
    assert 2 + x1 == x1 + 2 == parse_polynomial("x1 + 2")
    assert np.float64(2.0) * x1 == x1 * 2 == parse_polynomial("2*x1")
    assert (x1 + x2) / 2 == parse_polynomial("0.5*x1 + 0.5*x2")
    assert +x1 == x1 and -(-x1) == x1
    with pytest.raises(TypeError):
        x1 + "1"
    with pytest.raises(TypeError):
        x1 / x2
    assert x1 != "x1" and x1 != 1


@pytest.mark.parametrize(
    "thunk, fragment",
    [
        (lambda: x1 ** -1, "non-negative integer"),
        (lambda: x1**1.5, "non-negative integer"),
        (lambda: x1 / 0, "nonzero"),
        (lambda: x1 + math.inf, "finite"),
        (lambda: Polynomial.constant(1e300) * 1e300, "overflowed"),
        (lambda: Polynomial.constant(math.nan), "finite"),
        (lambda: Polynomial.variable("x y"), "not a valid variable name"),
        (lambda: Polynomial.variable("nan"), "non-finite"),
        (lambda: Polynomial(["x"], [[-1]], [1.0]), "non-negative integers"),
        (lambda: Polynomial(["x"], [[1, 2]], [1.0]), "shape"),
        (lambda: Polynomial(["x", "x"], [[1, 2]], [1.0]), "unique"),
    ],
)
def test_algebra_errors(thunk, fragment):
    with pytest.raises(MomriskError, match=fragment):
        thunk()


def test_hash_matches_equality():
    assert hash(parse_polynomial("x + 2*y")) == hash(parse_polynomial("2*y + x"))
    assert len({parse_polynomial("x + y"), parse_polynomial("y + x")}) == 1


# --- property tests --------------------------------------------------------------

NAMES = ("a", "b", "x1", "x_2", "q")
monomials = st.dictionaries(st.sampled_from(NAMES), st.integers(1, 3), max_size=3)


def polynomials(coefficients):
    return st.lists(st.tuples(monomials, coefficients), max_size=6).map(_build)


def _build(terms):
    p = Polynomial.constant(0.0)
    for mono, c in terms:
        m = Polynomial.constant(c)
        for name, e in mono.items():
            m = m * Polynomial.variable(name) ** e
        p = p + m
    return p


floats = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False) | st.floats(
    -1e-300, 1e-300, allow_nan=False, allow_subnormal=True
)
# Small integers: every sum and product is exact, so identities hold with ==.
ints = st.integers(-9, 9).map(float)


@settings(max_examples=150, deadline=None)
@given(polynomials(floats))
def test_str_round_trips(p):
    assert parse_polynomial(str(p)) == p
    assert repr(p) == f"parse_polynomial({str(p)!r})"


@settings(max_examples=60, deadline=None)
@given(polynomials(ints), polynomials(ints), polynomials(ints))
def test_ring_identities(p, r, s):
    assert p * (r + s) == p * r + p * s
    assert p + r == r + p and p * r == r * p
    assert (p + r) - r == p
    assert p**3 == p * p * p and p**0 == Polynomial.constant(1.0)
    assert 2 * p == p + p and (p / 2) * 2 == p
    assert p - p == Polynomial.constant(0)


@settings(max_examples=40, deadline=None)
@given(polynomials(ints), polynomials(ints), st.integers(0, 2**32 - 1))
def test_product_evaluates_to_product_of_values(p, r, seed):
    values = dict(zip(NAMES, np.random.default_rng(seed).uniform(-1.5, 1.5, (len(NAMES), 7))))
    np.testing.assert_allclose(
        (p * r).evaluate(values), p.evaluate(values) * r.evaluate(values), rtol=1e-10, atol=1e-9
    )


@settings(max_examples=80, deadline=None)
@given(polynomials(ints))
def test_separable_parts_reconstruct(p):
    c, parts = p.separable_parts()
    assert sum(parts, Polynomial.constant(c)) == p
    seen = set()
    for f in parts:
        assert f.variables and not seen & set(f.variables)
        assert f.exponents.sum(axis=1).min() > 0  # no constant term
        seen |= set(f.variables)


def test_separable_parts_are_the_connected_components():
    c, parts = parse_polynomial("1 + x*y + y^2 + z + q*z + w").separable_parts()
    assert c == 1.0
    assert [f.variables for f in parts] == [("q", "z"), ("w",), ("x", "y")]
    assert parse_polynomial("3").separable_parts() == (3.0, ())
    _, (whole,) = parse_polynomial("a*b + b*c + c*d").separable_parts()
    assert whole.variables == ("a", "b", "c", "d")


# --- malformed input: always MomriskError with the column ---------------------------


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("x1 + )", "unexpected ')' at column 6"),
        ("(x1 + 1))", "unexpected ')' at column 9"),
        ("(x1 + 1", "unclosed '(' at column 1"),
        ("2x1", "missing operator before 'x1' at column 2"),
        ("x1 x2", "implicit multiplication"),
        ("x1(x2)", "x1(...) reads as a function call at column 1; only polynomials are accepted"),
        ("x1^-1", "exponent must be a non-negative integer at column 4"),
        ("x1^1.5", "exponent must be a non-negative integer at column 4"),
        ("x1^q", "exponent must be a non-negative integer"),
        ("x1^", "exponent must be a non-negative integer at column 4"),
        ("x1^2^2", "repeated '^' is ambiguous at column 5"),
        ("x1/x2", "division by a non-constant at column 3"),
        ("x1/(2 - 2)", "division by zero at column 3"),
        ("x1 + ", "unexpected end of input at column 6"),
        ("* x1", "unexpected '*' at column 1"),
        ("", "empty input"),
        ("  \n ", "empty input"),
        ("x1 + é", "unexpected character 'é' at column 6"),
        ("x1 + 2²", "unexpected character '²' at column 7"),
        ("x1 ; x2", "unexpected character ';' at column 4"),
        ("x1 = 2", "unexpected character '=' at column 4"),
        ("nan*x1", "'nan' is not allowed at column 1"),
        ("x1 + inf", "'inf' is not allowed at column 6"),
        ("1e400*x1", "number '1e400' overflows float64 at column 1"),
        ("1e200*1e200*x1", "overflows float64 (inf) in the '*' at column 6"),
        ("10^400", "overflows float64"),
        ("x1^401", f"exponent 401 exceeds the limit {MAX_DEGREE}"),
        ("x1^99999999999999999999999999", "exceeds the limit"),
        ("(x1^200)*(x2^201)", "degree 401 exceeds the limit"),
        ("(x1 + x2)^300 * x1^101", "exceeds the limit"),
    ],
)
def test_malformed_inputs(text, fragment):
    with pytest.raises(MomriskError) as info:
        parse_polynomial(text)
    assert str(info.value).startswith("polynomial: ")
    assert fragment in str(info.value)


def test_not_a_string():
    with pytest.raises(MomriskError, match="expected a string, got int"):
        parse_polynomial(3)


# --- resource limits: fast, clear errors, never RecursionError/MemoryError/hang -----


# Hang guards, not timings (an unchecked expansion runs for hours; speed is benchmarked,
# not tested): generous, for a slow or shared CI machine (the 2,000 powers below took
# 3.2 s on a 2-core AMD EPYC with another test run beside them).
HANG = 300


@pytest.mark.timeout(HANG)
def test_ten_thousand_terms_parse_quickly():
    rng = np.random.default_rng(1)
    terms = [
        f"{float(c)!r}*a^{i % 5}*b^{(i // 5) % 5}*c^{(i // 25) % 5}*d^{(i // 125) % 5}*e^{(i // 625) % 16}"
        for i, c in enumerate(rng.uniform(-1, 1, 10_000))
    ]
    p = parse_polynomial(" + ".join(terms))
    assert len(p.coeffs) == 10_000
    flat = " - ".join(f"{i}.5*v{i}" for i in range(10_000))  # 10,000 variables too
    assert parse_polynomial(flat).degree == 1


@pytest.mark.timeout(HANG)
def test_deep_nesting():
    ok = "(" * MAX_NESTING + "x" + ")" * MAX_NESTING
    assert parse_polynomial(ok) == Polynomial.variable("x")
    deep = "(" * 100_000 + "x" + ")" * 100_000
    with pytest.raises(MomriskError, match=f"nested deeper than {MAX_NESTING} at column {MAX_NESTING + 1}"):
        parse_polynomial(deep)
    # Unary minus needs no stack either.
    assert parse_polynomial("-" * 200_001 + "x") == -Polynomial.variable("x")


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("(a + b + c + d + e)^60", "expansion too large"),
        ("(a + b + c)^20 + " * 2000 + "1", "expansion too large"),
        ("(" + " + ".join(f"v{i}" for i in range(2000)) + ")^2", "expansion too large"),
        ("x*" * 500 + "x", "exceeds the limit"),
        (" + ".join(f"v{i}" for i in range(MAX_TERMS + 1)), f"more than {MAX_TERMS} terms"),
        ("x" * 1_000_001, "input longer than 1000000 characters"),
    ],
)
@pytest.mark.timeout(HANG)
def test_size_limits(text, fragment):
    with pytest.raises(MomriskError, match=fragment):
        parse_polynomial(text)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="xy1 +-*/^()0.5e\n²é", max_size=40))
def test_any_text_parses_or_raises_momrisk_error(text):
    try:
        p = parse_polynomial(text)
    except MomriskError as e:
        assert str(e).startswith("polynomial: ")
    else:
        assert parse_polynomial(str(p)) == p


POINT = {"x": 0.7, "y": -1.3}
# An expression tree as (text, value, magnitude, precedence): the text is rendered
# with only the parentheses the precedence rules require, the value computed by
# Python's arithmetic on the tree, the magnitude (the same with |.| everywhere)
# bounds the rounding error. Precedence: 1 sum, 2 product, 3 negation, 4 power, 5 atom.
leaves = st.sampled_from(["x", "y", "2", "0.5", "3e-1", "1.25"]).map(
    lambda t: (t, POINT[t] if t in POINT else float(t), abs(POINT[t] if t in POINT else float(t)), 5)
)


def _wrap(node, at_least):
    return node[0] if node[3] >= at_least else f"({node[0]})"


def _binary(t):
    (a, op, b) = t
    if op in "+-":
        text = f"{_wrap(a, 1)} {op} {_wrap(b, 2)}"
        value = a[1] + b[1] if op == "+" else a[1] - b[1]
        return text, value, a[2] + b[2], 1
    return f"{_wrap(a, 2)} * {_wrap(b, 3)}", a[1] * b[1], a[2] * b[2], 2


def _combine(children):
    return (
        st.tuples(children, st.sampled_from("+-*"), children).map(_binary)
        | children.map(lambda c: (f"-{_wrap(c, 3)}", -c[1], c[2], 3))
        | children.map(lambda c: (f"{_wrap(c, 2)} / 4", c[1] / 4, c[2] / 4, 2))
        | st.tuples(children, st.integers(0, 3)).map(
            lambda t: (f"{_wrap(t[0], 5)}^{t[1]}", t[0][1] ** t[1], t[0][2] ** t[1], 4)
        )
    )


@settings(max_examples=300, deadline=None)
@given(st.recursive(leaves, _combine, max_leaves=8))
def test_parse_follows_precedence_and_arithmetic(tree):
    # An independent evaluator of the same text: Python's arithmetic on its tree.
    text, expected, magnitude, _ = tree
    value = float(parse_polynomial(text).evaluate(POINT))
    assert abs(value - expected) <= 1e-12 * (1.0 + magnitude), text
