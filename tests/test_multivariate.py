"""The multivariate baseline of eq. (Ind): bounds bracket independent truths, lifted polynomials are feasible."""

import math

import numpy as np
import pytest
import scipy.special
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr
from momrisk_jax.offline import fit_multivariate
from tests.test_paper import true_risk_example1

DISK = """
[[constraints]]
polynomial = "x^2 + y^2"
lower = 0
upper = 0.5
[variables.x]
distribution = "uniform"
low = -1
high = 1
[variables.y]
distribution = "uniform"
low = -1
high = 1
"""


def cheb_eval(bounds, part, t):
    """p at points t in [-1, 1]^n, written out with numpy's chebval (not the module's evaluator)."""
    p = bounds.inside if part == "inside" else bounds.outside
    out = np.zeros(len(t))
    for e, c in zip(bounds.exponents, p.coeffs):
        term = np.full(len(t), c)
        for i, k in enumerate(e):
            term *= C.chebval(t[:, i], np.eye(k + 1)[k])
        out += term
    return out


@pytest.fixture(scope="module")
def example1():
    return mr.load_problem("examples/problems/example1.toml")


@pytest.fixture(scope="module")
def example1_d6(example1):
    return fit_multivariate(example1, 6)


def test_disk_brackets_its_area():
    # P(x^2 + y^2 <= 1/2) for x, y ~ U[-1, 1] is the disk's area over the square's: pi/8.
    truth = math.pi / 8
    for d in (2, 4, 6):
        b = fit_multivariate(mr.advanced.parse_problem(DISK), d)
        assert b.lower <= truth <= b.upper
    assert b.upper - b.lower < 0.8  # d = 6 is informative


def test_example1_brackets_the_quadrature_truth(example1, example1_d6):
    truth = true_risk_example1()
    for b in (fit_multivariate(example1, 4), example1_d6, fit_multivariate(example1, 6, objective="expectation")):
        assert b.lower <= truth <= b.upper
    assert example1_d6.upper - example1_d6.lower < 0.6


def test_lifted_polynomials_are_feasible(example1, example1_d6):
    b = example1_d6
    rng = np.random.default_rng(123)
    t = rng.uniform(-1.0, 1.0, size=(100_000, 3))
    t = np.vstack([t, np.array(np.meshgrid(*[np.linspace(-1, 1, 21)] * 3)).reshape(3, -1).T])
    lo, hi = np.array(b.box).T
    x = dict(zip(b.variables, (0.5 * (lo + hi) + 0.5 * (hi - lo) * t).T))
    c = example1.constraints[0]
    z = np.asarray(c.polynomial.evaluate(x))
    inside, outside = cheb_eval(b, "inside", t), cheb_eval(b, "outside", t)
    assert inside.min() >= 0.0 and outside.min() >= 0.0
    k = (z >= c.lower) & (z <= c.upper)
    assert inside[k].min() >= 1.0 and outside[~k].min() >= 1.0
    for p in (b.inside, b.outside):
        # The rigorous violations are small and the lift covers them (and the sampled one).
        assert 0.0 <= p.box_violation <= p.lift < 1e-6 and p.set_violation <= p.lift
        assert p.sampled_set_min + p.lift >= 0.0


def test_expectation_is_exact(example1, example1_d6):
    # E[p] by an independent tensor Gauss rule: Legendre for x1, x2, Jacobi for q ~ Beta(4, 4).
    b = example1_d6
    g, w = scipy.special.roots_legendre(8)
    gq, wq = scipy.special.roots_jacobi(8, 3, 3)  # weight (1-s)^3 (1+s)^3 on [-1, 1]: Beta(4, 4) mapped
    lo, hi = np.array(b.box).T
    nodes = {"x1": g, "x2": g, "q": gq}  # already in the scaled coordinates: every box side is [lo, hi] -> [-1, 1]
    weights = {"x1": w / w.sum(), "x2": w / w.sum(), "q": wq / wq.sum()}
    grid = np.array(np.meshgrid(*[nodes[v] for v in b.variables], indexing="ij")).reshape(3, -1).T
    wgrid = np.prod(np.array(np.meshgrid(*[weights[v] for v in b.variables], indexing="ij")).reshape(3, -1), axis=0)
    for part, p in (("inside", b.inside), ("outside", b.outside)):
        assert abs(wgrid @ cheb_eval(b, part, grid) - p.expectation) < 1e-10


def test_bad_input(example1):
    with pytest.raises(mr.MomriskError, match="degree"):
        fit_multivariate(example1, 1)
    with pytest.raises(mr.MomriskError, match="objective"):
        fit_multivariate(example1, 4, objective="volume")
    with pytest.raises(mr.MomriskError, match="state"):
        fit_multivariate(mr.load_problem("examples/problems/example1_state.toml"), 4)
