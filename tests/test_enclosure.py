"""Rigorous enclosures: they contain every value, and they are tight."""

import numpy as np
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

import momrisk_jax as mr
from momrisk_jax._polynomial import Polynomial


def _extremes(poly, box, starts=30, seed=0):
    # Independent estimate of the true range: multi-start L-BFGS-B on the box.
    names = list(poly.variables)
    bounds = [box[v] for v in names]
    f = lambda x: float(poly.evaluate(dict(zip(names, x))))
    rng = np.random.default_rng(seed)
    # Corners first: extremes of polynomials on boxes often sit there, where local
    # searches started inside may never arrive.
    corners = np.array(np.meshgrid(*bounds, indexing="ij")).reshape(len(names), -1).T
    vals = [f(c) for c in corners]
    lo, hi = min(vals), max(vals)
    for x0 in rng.uniform([b[0] for b in bounds], [b[1] for b in bounds], (starts, len(names))):
        lo = min(lo, scipy.optimize.minimize(f, x0, bounds=bounds, method="L-BFGS-B").fun)
        hi = max(hi, -scipy.optimize.minimize(lambda x: -f(x), x0, bounds=bounds, method="L-BFGS-B").fun)
    return lo, hi


def test_example1_enclosure_is_the_true_range():
    poly = mr.parse_polynomial("-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q")
    lo, hi = mr.advanced.enclosure(poly, {"x1": (-0.5, 0.5), "x2": (-0.8, -0.5), "q": (0.0, 1.0)})
    # True range by hand: -x1^4 + x1^2/2 in [0, 1/16], -x2^2/2 in [-0.32, -0.125], q/10 in [0, 0.1].
    assert lo <= -0.32 and hi >= 0.0375
    assert -0.32 - lo < 1e-12 and hi - 0.0375 < 1e-12


def test_example2_enclosure_is_tight():
    p = mr.load_problem("examples/problems/example2.toml")
    poly = p.constraints[0].polynomial
    box = {v: (d.low, d.high) for v, d in p.variables.items()}
    lo, hi = mr.advanced.enclosure(poly, box)
    elo, ehi = _extremes(poly, box, starts=10)
    assert lo <= elo and hi >= ehi
    assert elo - lo < 1e-4 and hi - ehi < 1e-4


coef = st.floats(-2, 2, allow_nan=False).filter(lambda c: abs(c) > 1e-3)


@st.composite
def poly_and_box(draw):
    names = ["a", "b", "c"][: draw(st.integers(1, 3))]
    terms = draw(st.lists(st.tuples(*[st.integers(0, 4) for _ in names], coef), min_size=1, max_size=6))
    exps = np.array([t[:-1] for t in terms], dtype=np.int64)
    poly = Polynomial(names, exps, np.array([t[-1] for t in terms]))
    box = {}
    for v in names:
        lo = draw(st.floats(-2, 1.5))
        box[v] = (lo, lo + draw(st.floats(0.01, 2)))
    return poly, box


@settings(max_examples=40, deadline=None, derandomize=True)
@given(poly_and_box())
def test_enclosure_contains_samples_and_is_tight(pb):
    poly, box = pb
    if not poly.variables:
        return
    lo, hi = mr.advanced.enclosure(poly, box)
    rng = np.random.default_rng(0)
    pts = {v: rng.uniform(*box[v], 20_000) for v in poly.variables}
    vals = np.asarray(poly.evaluate(pts))
    assert vals.min() >= lo and vals.max() <= hi
    elo, ehi = _extremes(poly, box, starts=4)
    scale = 1.0 + np.abs(poly.coeffs).sum() * 4.0**poly.degree
    if not (elo - lo <= 1e-6 * scale and hi - ehi <= 1e-6 * scale):
        # A minimum along a whole face converges slowly under bisection (a^2 b c on
        # a in [-1, 0.5], b in [0, 1], c in [0, 2]: -6.9e-4 for a true 0 with the default
        # 2,000 boxes, -6e-5 with 20,000): past `max_boxes` the bound is documented as
        # rigorous, only looser. It must still tighten with the budget.
        lo, hi = mr.advanced.enclosure(poly, box, max_boxes=20_000)
        assert vals.min() >= lo and vals.max() <= hi
    assert elo - lo <= 1e-6 * scale and hi - ehi <= 1e-6 * scale


def test_proven_extremes_are_exact_where_attained_at_float_points():
    from momrisk_jax._enclosure import proven_extremes

    # Closed-form ranges: corners, a dyadic vertex, sums of disjoint parts, float ends
    # that are not dyadic (0.1, 0.3: exact float arithmetic decides).
    cases = [
        ("x", {"x": (0.0, 1.0)}, (0.0, 1.0)),
        ("x", {"x": (0.1, 0.3)}, (0.1, 0.3)),
        ("(x - 0.5)^2", {"x": (0.0, 1.0)}, (0.0, 0.25)),
        ("x^2 + y^2", {"x": (-1.0, 1.0), "y": (-1.0, 1.0)}, (0.0, 2.0)),
        ("x^3 - x", {"x": (-1.5, 1.5)}, (-1.875, 1.875)),
        ("2*x - 3*y + 1", {"x": (0.0, 0.5), "y": (-1.0, 1.0)}, (-2.0, 5.0)),
    ]
    for text, box, (lo, hi) in cases:
        p = mr.parse_polynomial(text)
        assert proven_extremes(p, box) == (lo, hi), text
        a, b = mr.advanced.enclosure(p, box)
        assert a < lo and b > hi  # the plain enclosure keeps its rounding margin


def test_proven_extremes_stay_rigorous_at_an_irrational_minimum():
    from momrisk_jax._enclosure import proven_extremes

    # x^3 - x on [0, 1]: minimum -2/(3 sqrt 3) at 1/sqrt 3, no float point attains it.
    a, b = proven_extremes(mr.parse_polynomial("x^3 - x"), {"x": (0.0, 1.0)})
    assert a <= -2.0 / (3.0 * 3.0**0.5) and a > -2.0 / (3.0 * 3.0**0.5) - 1e-9 and b == 0.0
