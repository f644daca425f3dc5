"""Atoms at the ends of K (issue 11): no sliver of the complement next to them.

Truths are sums of the atoms' weights (and, with a continuous variable, its CDF).
"""


import pytest

import momrisk_jax as mr
from momrisk_jax._problem import Constraint, Problem


def _pair(bounds):
    return bounds.lower, bounds.upper


def _bounds(variables, constraints, degree):
    return [float(b) for b in _pair(mr.advanced.RiskModel(Problem(variables, tuple(constraints)), degree).bounds())]


@pytest.mark.parametrize("degree", [10, 40])
@pytest.mark.parametrize(
    "text,values,lower,upper",
    [("x", [0.0, 0.5, 1.0], 0.0, 1.0), ("x", [0.1, 0.2, 0.3], 0.1, 0.3), ("x^2", [-1.0, 0.0, 1.0], 0.0, 1.0)],
)
def test_atoms_all_in_k_give_exactly_one(text, values, lower, upper, degree):
    # Every atom lies in K, two of them on its ends (the polynomial's extremes): truth 1.
    # It was ~1/3 at every degree, the end atoms lost to the rounding-margin sliver.
    assert _bounds({"x": mr.discrete(values)}, [Constraint(text, lower, upper)], degree) == [1.0, 1.0]


def test_atom_at_an_end_of_k_lower_bound_approaches_the_truth():
    # x in {0, 0.5, 1} (equal weights), K = [0, 0.75]: truth 2/3, the atom at 0 on K's end.
    lowers = []
    for degree in (10, 20, 40, 80):
        lower, upper = _bounds({"x": mr.discrete([0.0, 0.5, 1.0])}, [Constraint("x", 0.0, 0.75)], degree)
        assert lower <= 2 / 3 <= upper
        lowers.append(lower)
    # Not monotone in d (the certificates' values at the atoms wobble), but all near 2/3;
    # they were 0.23-0.33 with the end atom lost to the sliver.
    assert min(lowers) > 0.55 and max(lowers) > 0.66


def test_atom_on_a_shared_end_with_a_continuous_part():
    # x + y, x in {0, 1}, y ~ U(0, 1), K = [0, 0.5]: the atom x = 0 meets the range's
    # minimum 0 at y = 0. Truth: P(x = 0) P(y <= 0.5) = 0.25.
    variables = {"x": mr.discrete([0.0, 1.0]), "y": mr.uniform(0.0, 1.0)}
    lower, upper = _bounds(variables, [Constraint("x + y", 0.0, 0.5)], 40)
    assert lower <= 0.25 <= upper and upper - lower < 0.15


def test_atoms_of_tiny_weight_are_not_refused():
    # Five atoms, three of weight 1e-40: Lanczos breaks down after two steps, but the
    # measure is well posed. Truth: P(x <= 0.5) = 1/2 (up to 1e-40).
    d = mr.discrete([0.0, 1.0, 2.0, 3.0, 4.0], [1.0, 1e-40, 1e-40, 1e-40, 1.0])
    x, w = d.gauss_rule(3)
    assert sum(wi * xi**6 for xi, wi in zip(x, w)) == pytest.approx(0.5 * 4.0**6, rel=1e-14)
    lower, upper = _bounds({"x": d}, [Constraint("x", upper=0.5)], 4)  # a 3-point rule: Lanczos
    assert lower <= 0.5 <= upper
