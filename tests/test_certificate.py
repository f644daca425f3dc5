"""Certificates against independent truth: two formulations, dense checks, closed forms, measures."""

import functools
import math
import types

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize
import scipy.stats
from numpy.polynomial import chebyshev as C

from momrisk_jax.advanced import MAX_DEGREE, Certificate, exact_minimum, get_certificate, verify_and_lift, verify_certificate as verify
from momrisk_jax._errors import MomriskError
from momrisk_jax.offline import fit_certificate


INTERVALS = [(-0.1, 0.2), (-0.4, 0.0), (0.84, 1.0), (-1.0, -0.3), (0.3, 0.3)]


@functools.lru_cache(maxsize=None)
def fit(lower, upper, degree, formulation="lp"):
    return fit_certificate(lower, upper, degree, formulation=formulation)


def clenshaw_longdouble(c, t):
    """p(t) in extended precision, by a recurrence written here (not numpy's chebval)."""
    c = np.asarray(c, dtype=np.longdouble)
    t = np.asarray(t, dtype=np.longdouble)
    b1 = np.zeros_like(t)
    b2 = np.zeros_like(t)
    for ck in c[:0:-1]:
        b1, b2 = 2 * t * b1 - b2 + ck, b1
    return t * b1 - b2 + c[0]


def dense_minimum(c, a, b, points=200_001):
    """min of p on [a, b]: a dense grid, then a bounded scalar search around the best points."""
    t = np.linspace(a, b, points)
    values = clenshaw_longdouble(c, t)
    best = float(values.min())
    if b > a:
        h = (b - a) / (points - 1)
        for i in np.argsort(values)[:5]:
            lo, hi = max(a, t[i] - h), min(b, t[i] + h)
            res = scipy.optimize.minimize_scalar(
                lambda x: float(clenshaw_longdouble(c, x)), bounds=(lo, hi), method="bounded", options={"xatol": 1e-14}
            )
            best = min(best, float(res.fun))
    return best


# --- (a) two independent formulations of the same convex problem --------------------


@pytest.mark.parametrize("degree", [10, 20, 30])
@pytest.mark.parametrize("interval", INTERVALS)
def test_lp_and_sos_optima_agree(interval, degree):
    lp, sos = fit(*interval, degree), fit(*interval, degree, "sos")
    for side in ("inside", "outside"):
        a, b = getattr(lp, f"objective_{side}"), getattr(sos, f"objective_{side}")
        assert a == pytest.approx(b, abs=1e-6)
    assert lp.formulation == "lp" and sos.formulation == "sos"


@pytest.mark.parametrize(
    "interval", [(-1.0, -1.0), (1.0, 1.0), (0.999, 1.0), (-1e-6, 1e-6), (0.5, 0.5 + 1e-12), (-0.999999, 0.999999)]
)
def test_edge_intervals(interval):
    lp, sos = fit(*interval, 11), fit(*interval, 11, "sos")
    for cert in (lp, sos):
        verify(cert)
    assert lp.objective_inside == pytest.approx(sos.objective_inside, abs=1e-6)
    assert lp.objective_outside == pytest.approx(sos.objective_outside, abs=1e-6)
    assert lp.lift_inside <= 1e-10 and lp.lift_outside <= 1e-10


def test_point_at_an_end_by_hand():
    # p(-1) >= 1, p >= 0: the optimum is 1 / (Christoffel function at -1), the Gauss-Radau
    # weight at -1 for the Lebesgue measure, 2 / (m + 1)^2 with d = 2m.
    for m in (1, 3, 5):
        assert fit(-1.0, -1.0, 2 * m).objective_inside == pytest.approx(2.0 / (m + 1) ** 2, abs=1e-9)


def test_lp_lift_is_rounding_level():
    cert = fit(-0.1, 0.2, 66)
    assert 0.0 <= cert.lift_inside <= 1e-10 and 0.0 <= cert.lift_outside <= 1e-10


# --- (b) dense, independent feasibility check ---------------------------------------


@pytest.mark.parametrize("degree", [7, 30, 66])
@pytest.mark.parametrize("interval", [(-0.1, 0.2), (0.84, 1.0), (-1.0, -0.3), (0.3, 0.3)])
def test_dense_check_finds_no_violation(interval, degree):
    lo, hi = interval
    cert = fit(lo, hi, degree)
    assert dense_minimum(cert.inside, -1.0, 1.0) >= 0.0
    assert dense_minimum(cert.inside, lo, hi) >= 1.0
    assert dense_minimum(cert.outside, -1.0, 1.0) >= 0.0
    for a, b in ((-1.0, lo), (hi, 1.0)):
        if b > a:
            assert dense_minimum(cert.outside, a, b) >= 1.0


@pytest.mark.parametrize("interval", [(-0.1, 0.2), (0.84, 1.0)])
def test_sos_certificate_is_feasible_too(interval):
    cert = fit(*interval, 20, "sos")
    assert dense_minimum(cert.inside, *interval) >= 1.0
    assert dense_minimum(cert.inside, -1.0, 1.0) >= 0.0
    verify(cert)


# --- (c) closed forms ---------------------------------------------------------------


@pytest.mark.parametrize("formulation", ["lp", "sos"])
def test_whole_interval_is_exact(formulation):
    cert = fit_certificate(-1.0, 1.0, 9, formulation=formulation)
    assert np.array_equal(cert.inside, np.eye(10)[0])
    assert np.array_equal(cert.outside, np.zeros(10))
    assert cert.lift_inside == cert.lift_outside == 0.0
    assert (cert.objective_inside, cert.objective_outside) == (2.0, 0.0)


def test_point_complement_is_one():
    cert = fit(0.3, 0.3, 10)
    assert np.array_equal(cert.outside, np.eye(11)[0]) and cert.lift_outside == 0.0


@pytest.mark.parametrize("formulation", ["lp", "sos"])
@pytest.mark.parametrize("lower", [0.25, 0.5, 0.9])
def test_degree_one_by_hand(lower, formulation):
    # p = a + b t >= 1 on [l, 1], >= 0 on [-1, 1]: with l > 0 the optimum is the line
    # through (-1, 0) and (l, 1) (unique), so int p_K = 2 / (1 + l); p_Kbar >= 1 on [-1, l] with
    # l > 0 forces p_Kbar = 1.
    cert = fit_certificate(lower, 1.0, 1, formulation=formulation)
    assert cert.objective_inside == pytest.approx(2.0 / (1.0 + lower), abs=1e-7)
    assert np.allclose(cert.inside, [1.0 / (1.0 + lower)] * 2, atol=1e-7)
    assert cert.objective_outside == pytest.approx(2.0, abs=1e-7)
    # and the mirror image: K = [-1, -l], Kbar = [-l, 1]
    mirror = fit_certificate(-1.0, -lower, 1, formulation=formulation)
    assert mirror.objective_inside == pytest.approx(2.0 / (1.0 + lower), abs=1e-7)


@pytest.mark.parametrize("half_width", [0.1, 0.3, 0.5])
def test_degree_two_symmetric_by_hand(half_width):
    # K = [-a, a], a^2 < 1/3: the optimum is the even concave quadratic through
    # (+-1, 0) and (+-a, 1), p = (1 - t^2) / (1 - a^2), with integral 4 / (3 (1 - a^2)).
    a = half_width
    cert = fit_certificate(-a, a, 2)
    assert cert.objective_inside == pytest.approx(4.0 / (3.0 * (1.0 - a * a)), abs=1e-9)
    expected = np.array([1.0, 0.0, -1.0]) / (2.0 * (1.0 - a * a))
    assert np.allclose(cert.inside, expected, atol=1e-8)


def test_optimum_decreases_with_degree():
    values = [fit(-0.1, 0.2, d).objective_inside for d in (10, 20, 30, 66)]
    assert all(b <= a + 1e-9 for a, b in zip(values, values[1:]))


# --- (d) the risk bounds for measures integrated independently ----------------------


MEASURES = {
    "uniform": scipy.stats.uniform(loc=-1.0, scale=2.0),
    "beta": scipy.stats.beta(3 - math.sqrt(2), 3 + math.sqrt(2), loc=-1.0, scale=2.0),
}


@pytest.mark.parametrize("name", sorted(MEASURES))
@pytest.mark.parametrize("interval", [(-0.1, 0.2), (-0.4, 0.0), (0.84, 1.0)])
def test_bounds_bracket_the_probability(name, interval):
    measure = MEASURES[name]
    lo, hi = interval
    cert = fit(lo, hi, 30)
    expect = lambda c: scipy.integrate.quad(
        lambda t: C.chebval(t, c) * measure.pdf(t), -1.0, 1.0, limit=400, points=[lo, hi], epsabs=1e-12
    )[0]
    probability = measure.cdf(hi) - measure.cdf(lo)
    lower_bound, upper_bound = 1.0 - expect(cert.outside), expect(cert.inside)
    assert lower_bound <= probability <= upper_bound
    # And they are informative, not trivially [0, 1].
    assert upper_bound - lower_bound < 0.5


# --- (e) lifting and exact minima ---------------------------------------------------


def test_lift_is_the_exact_violation():
    t2 = np.array([0.0, 0.0, 1.0])
    lifted, lift = verify_and_lift(t2, [])
    assert lift == pytest.approx(1.0, abs=1e-13) and lift >= 1.0
    assert lifted[0] == pytest.approx(1.0, abs=1e-13) and lifted[2] == 1.0
    # With p >= 1 also required on [-1, 1], T_2 (min -1) falls short by 2.
    _, lift = verify_and_lift(t2, [(-1.0, 1.0)])
    assert lift == pytest.approx(2.0, abs=1e-13)
    # The violation of a narrow dip that a coarse grid would miss.
    dip = C.chebsub(C.chebfromroots([0.3001, 0.3001]), [1e-6])  # (t - 0.3001)^2 - 1e-6
    _, lift = verify_and_lift(dip, [])
    assert lift == pytest.approx(1e-6, rel=1e-6)


def test_feasible_polynomial_is_not_lifted():
    lifted, lift = verify_and_lift([2.0, 0.5, 0.25], [(-0.5, 0.5)])
    assert lift == 0.0 and np.array_equal(lifted, [2.0, 0.5, 0.25])


def test_lifted_polynomial_verifies():
    rng = np.random.default_rng(3)
    for _ in range(20):
        c = rng.normal(size=25) / np.arange(1, 26)
        lifted, lift = verify_and_lift(c, [(-0.2, 0.1)])
        assert lift >= 0.0
        assert exact_minimum(lifted, -1.0, 1.0) >= 0.0
        assert exact_minimum(lifted, -0.2, 0.1) >= 1.0


@pytest.mark.parametrize("degree", [1, 2, 5, 30, 120])
def test_exact_minimum_against_dense_grid(degree):
    rng = np.random.default_rng(degree)
    for _ in range(5):
        c = rng.normal(size=degree + 1) / np.arange(1, degree + 2)
        a, b = np.sort(rng.uniform(-1, 1, 2))
        exact = exact_minimum(c, a, b)
        dense = dense_minimum(c, a, b)
        assert exact <= dense  # a lower bound ...
        assert dense - exact <= 1e-9  # ... and a tight one


def test_exact_minimum_margin_covers_rounding():
    rng = np.random.default_rng(0)
    t = np.linspace(-1.0, 1.0, 4001)
    for degree in (50, 400):
        c = rng.normal(size=degree + 1)
        from momrisk_jax._verification import evaluation_margin as _evaluation_margin

        error = np.max(np.abs(C.chebval(t, c) - clenshaw_longdouble(c, t).astype(float)))
        assert error <= _evaluation_margin(c)


def test_exact_minimum_bad_interval():
    with pytest.raises(MomriskError, match="a <= b"):
        exact_minimum([1.0, 2.0], 0.5, 0.1)


# --- certificates as objects --------------------------------------------------------


def test_json_round_trip_is_exact():
    cert = fit(-0.1, 0.2, 12)
    again = Certificate.from_json(cert.to_json())
    assert again == cert and again is not cert
    assert set(cert.to_json()) == {
        "degree", "lower", "upper", "inside", "outside", "lift_inside", "lift_outside",
        "objective_inside", "objective_outside", "formulation", "solver", "versions", "solve_seconds", "status",
    }  # fmt: skip
    assert {"numpy", "cvxpy", "clarabel", "formulation"} <= set(cert.versions)
    assert cert.solve_seconds >= 0.0


def test_arrays_are_read_only():
    cert = fit(-0.1, 0.2, 12)
    with pytest.raises(ValueError):
        cert.inside[0] = 5.0


def test_verify_catches_a_violation_and_a_wrong_objective():
    good = fit(-0.1, 0.2, 12).to_json()
    bad = dict(good, inside=[x - (0.01 if i == 0 else 0.0) for i, x in enumerate(good["inside"])])
    with pytest.raises(MomriskError, match="inside.*falls short"):
        verify(Certificate.from_json(bad))
    wrong = dict(good, objective_outside=good["objective_outside"] - 0.01)
    with pytest.raises(MomriskError, match="objective_outside"):
        verify(Certificate.from_json(wrong))


@pytest.mark.parametrize(
    "change, field",
    [
        ({"inside": [1.0, 2.0]}, "inside"),
        ({"degree": 2.5}, "degree"),
        ({"lift_inside": -1.0}, "lift_inside"),
        ({"formulation": "qp"}, "formulation"),
        ({"versions": {"numpy": 2}}, "versions"),
        ({"objective_inside": float("nan")}, "objective_inside"),
    ],
)
def test_from_json_schema(change, field):
    data = dict(fit(-0.1, 0.2, 12).to_json(), **change)
    with pytest.raises(MomriskError, match=field):
        Certificate.from_json(data)
    with pytest.raises(MomriskError, match="missing field"):
        Certificate.from_json({k: v for k, v in data.items() if k != "solver"})


# --- (g) bad input ------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, field",
    [
        ((0.3, 0.1, 10), "empty interval"),
        ((0.3, 0.1, 10), "lower"),
        ((-1.5, 0.1, 10), "lower"),
        ((-0.5, 1.01, 10), "upper"),
        ((-0.5, 0.5, 0), "degree"),
        ((-0.5, 0.5, MAX_DEGREE + 1), "degree"),
        ((-0.5, 0.5, MAX_DEGREE + 1), str(MAX_DEGREE)),
        ((-0.5, 0.5, 2.5), "degree"),
        ((-0.5, 0.5, 3.0), "degree"),
        ((-0.5, 0.5, True), "degree"),
        ((float("nan"), 0.5, 3), "lower"),
        (("x", 0.5, 3), "lower"),
    ],
)
def test_bad_input_names_the_field(args, field):
    with pytest.raises(MomriskError, match=field):
        fit_certificate(*args)
    with pytest.raises(MomriskError, match=field):
        get_certificate(*args, cache=False)


def test_bad_formulation_and_solver():
    with pytest.raises(MomriskError, match="formulation"):
        fit_certificate(-0.5, 0.5, 4, formulation="sdp")
    with pytest.raises(MomriskError, match="solver"):
        fit_certificate(-0.5, 0.5, 4, solver="NOT-A-SOLVER")


def test_numpy_integer_degree_is_fine():
    assert fit_certificate(-0.5, 0.5, np.int64(4)).degree == 4


# --- solver failures ----------------------------------------------------------------


def test_solver_failure_is_a_solver_error(monkeypatch):
    import clarabel
    import cvxpy as cp

    from momrisk_jax._errors import SolverError

    # The LP goes to Clarabel directly; the SOS form (and any other solver) through cvxpy.
    class Infeasible:
        def __init__(self, *args):
            pass

        def solve(self):
            return types.SimpleNamespace(status="PrimalInfeasible", x=None, z=None)

    class Crashing(Infeasible):
        def __init__(self, *args):
            raise RuntimeError("factorisation failed")

    with monkeypatch.context() as m:
        m.setattr(clarabel, "DefaultSolver", Infeasible)
        with pytest.raises(SolverError, match="PrimalInfeasible"):
            fit_certificate(-0.1, 0.2, 6)
        m.setattr(clarabel, "DefaultSolver", Crashing)
        with pytest.raises(SolverError, match="factorisation failed"):
            fit_certificate(-0.1, 0.2, 6)

    def infeasible(self, *args, **kwargs):
        self._status = "infeasible"

    monkeypatch.setattr(cp.Problem, "solve", infeasible)
    monkeypatch.setattr(cp.Problem, "status", property(lambda self: self._status))
    with pytest.raises(SolverError, match="infeasible"):
        fit_certificate(-0.1, 0.2, 6, formulation="sos")

    def crash(self, *args, **kwargs):
        raise cp.error.SolverError("numerical trouble")

    monkeypatch.setattr(cp.Problem, "solve", crash)
    with pytest.raises(SolverError, match="numerical trouble"):
        fit_certificate(-0.1, 0.2, 6, formulation="sos")


def test_the_lp_through_cvxpy_agrees_with_clarabel_directly():
    # CLARABEL takes the LP directly, any other solver through cvxpy: HiGHS (simplex)
    # must give a valid certificate of the same optimum, which Newton's method finds
    # exactly from either's contact points.
    direct, through = fit_certificate(-0.1, 0.2, 8), fit_certificate(-0.1, 0.2, 8, solver="HIGHS")
    assert through.solver == "HIGHS"
    t = np.linspace(-1.0, 1.0, 200_001)
    inside = (t >= -0.1) & (t <= 0.2)
    assert C.chebval(t, through.inside).min() >= 0.0 and C.chebval(t[inside], through.inside).min() >= 1.0
    assert C.chebval(t, through.outside).min() >= 0.0 and C.chebval(t[~inside], through.outside).min() >= 1.0
    assert through.objective_inside == pytest.approx(direct.objective_inside, rel=1e-9)
    assert through.objective_outside == pytest.approx(direct.objective_outside, rel=1e-9)
