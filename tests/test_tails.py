"""Far tails and exactness boundaries (issue 11) against truths computed without the library.

Truncated normals whose support lies many standard deviations from the mean, on
either side: Gauss rules against adaptive quadrature of the density taken relative
to its value at the support's end (scipy's truncnorm moments are themselves
inaccurate that far out), samples against scipy's log-space truncnorm CDF, and the
certified bounds and Monte Carlo against closed-form probabilities from
`scipy.special.log_ndtr`. Moments-only variables at the degree their rule is exact to.
"""

import math

import jax
import numpy as np
import pytest
import scipy.integrate
import scipy.special
import scipy.stats

import momrisk_jax as mr
import momrisk_jax._distributions as D

TAILS = [(0.0, 1.0, 8.9, 12.0), (0.0, 1.0, -12.0, -8.9), (2.0, 0.5, 17.0, 17.5), (0.0, 1.0, -45.0, -38.0),
         (0.0, 1.0, 38.0, 1e6), (0.0, 1.0, 0.0, 5.0), (1.0, 2.0, -1.0, 50.0)]


def _pair(bounds):
    return bounds.lower, bounds.upper


def _reference_moments(a, b, k_max):
    """E[T_k(u)], k <= k_max, for t ~ N(0, 1) given [a, b], by adaptive quadrature.

    u is t measured from the end e nearest the mean in units of the tail's scale
    1/|e|, over 20: the mass lies at |u| < 1, where |T_k| <= 1. The density is taken
    relative to its value at e, so nothing underflows.
    """
    e = min(max(0.0, a), b)
    scale = 1.0 / max(abs(e), 1.0)
    bot, top = max(a, e - 60.0 * scale), min(b, e + 60.0 * scale)
    dens = lambda t: math.exp(-0.5 * (t - e) * (t + e))
    pts = [p for p in (e - 3 * scale, e - scale, e + scale, e + 3 * scale) if bot < p < top]
    quad = lambda f: scipy.integrate.quad(f, bot, top, points=pts, epsabs=0.0, epsrel=1e-13, limit=400)[0]
    sign = -1.0 if e < 0 else 1.0  # u grows into the support
    to_u = lambda t: sign * (t - e) / scale / 20.0 - (1.0 if e != 0.0 else 0.0)
    z = quad(dens)
    ref = [quad(lambda t: np.polynomial.chebyshev.chebval(to_u(t), np.eye(k + 1)[k]) * dens(t)) / z
           for k in range(k_max + 1)]
    return to_u, ref


@pytest.mark.parametrize("mean,std,low,high", TAILS)
def test_truncated_normal_rule_is_exact_wherever_the_support_lies(mean, std, low, high):
    a, b = (low - mean) / std, (high - mean) / std
    to_u, ref = _reference_moments(a, b, 15)
    x, w = D.truncated_normal(mean, std, low, high).gauss_rule(8)
    assert np.all((x >= low) & (x <= high)) and np.all(w > 0)
    u = to_u((x - mean) / std)
    for k in range(16):
        assert abs(w @ np.polynomial.chebyshev.chebval(u, np.eye(k + 1)[k]) - ref[k]) < 1e-11, k


@pytest.mark.parametrize("mean,std,low,high", TAILS[:5])
def test_truncated_normal_samples_follow_the_tail_law(mean, std, low, high):
    ref = scipy.stats.truncnorm((low - mean) / std, (high - mean) / std, loc=mean, scale=std)
    x = np.asarray(D.truncated_normal(mean, std, low, high).sample(jax.random.key(1), (20000,)))
    assert np.all((x >= low) & (x <= high))
    # The sampler collapsing onto an end (the old failure) fails this at any seed.
    assert scipy.stats.kstest(x, ref.cdf).pvalue > 1e-4


def _log_mass(lo, hi):
    """log P(lo <= t <= hi), t standard normal, lo < hi on one side of 0, in log space."""
    if lo >= 0:
        lo, hi = -hi, -lo
    return scipy.special.log_ndtr(hi) + np.log1p(-np.exp(scipy.special.log_ndtr(lo) - scipy.special.log_ndtr(hi)))


def _tail_probability(a, b, c):
    """P(t <= c | a <= t <= b), t standard normal, [a, b] on one side of 0."""
    return float(np.exp(_log_mass(a, c) - _log_mass(a, b)))


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_far_tail_bounds_and_monte_carlo_bracket_the_closed_form(side):
    # The file (and its mirror image): truth 0.404. It was [0, 0.211] at d = 40,
    # [1, 0] beyond 9 std, and Monte Carlo gave 1 +- 0.
    truth = _tail_probability(-12.0, -8.9, -9.0)
    assert abs(truth - 0.404) < 1e-3
    x = D.truncated_normal(0.0, 1.0, *sorted((-12.0 * side, -8.9 * side)))
    problem = mr.Problem({"x": x}, (mr.Constraint("x", *sorted((-12.0 * side, -9.0 * side))),))
    for d in (20, 40):
        lower, upper = (float(b) for b in _pair(mr.advanced.RiskModel(problem, d).bounds()))
        assert lower <= truth <= upper
    assert lower > 0.2 and upper < 0.6
    p, se = mr.monte_carlo(problem, 200_000, seed=3)
    assert abs(p - truth) < 5 * math.sqrt(truth * (1 - truth) / 200_000)


def test_support_beyond_forty_std_is_accepted_and_bounded():
    # 40 std out the mass is e^-800: a difference of CDFs is 0 - 0; in log space it is well posed.
    x = D.truncated_normal(1.0, 0.5, 21.0, 21.2)  # 40 to 40.4 std above the mean
    truth = _tail_probability(40.0, 40.4, 40.04)  # x <= 21.02
    assert 0.7 < truth < 0.9
    problem = mr.Problem({"x": x}, (mr.Constraint("x", 21.0, 21.02),))
    lower, upper = (float(b) for b in _pair(mr.advanced.RiskModel(problem, 40).bounds()))
    assert lower <= truth <= upper and upper - lower < 0.5


def _beta_moments(a, b, k):
    j = np.arange(k)
    return np.concatenate([[1.0], np.cumprod((a + j[:-1]) / (a + b + j[:-1]))])


@pytest.mark.parametrize("count,degree,ok", [(12, 10, True), (12, 11, True), (11, 10, False), (13, 12, False)])
def test_moments_exactness_boundary(count, degree, ok):
    # m_0 .. m_{2k-1} determine the k-node Gauss rule, exact to degree 2k - 1: 12 moments
    # serve degree 10 and 11, 11 moments only degree 9. Truth: Beta(2, 3)'s CDF.
    m = _beta_moments(2.0, 3.0, count)
    problem = mr.Problem({"y": D.moments(m, 0.0, 1.0)}, (mr.Constraint("y", 0.2, 0.5),))
    if not ok:
        need = 2 * (degree // 2 + 1)
        with pytest.raises(mr.MomriskError, match=rf"variables\.y: .*at least {need}: m_0 \.\. m_{need - 1}"):
            mr.advanced.RiskModel(problem, degree)
        return
    x, w = problem.variables["y"].gauss_rule(99)
    ref = scipy.stats.beta(2.0, 3.0)
    for k in range(count):  # every given moment is reproduced
        assert abs(w @ x**k - ref.moment(k)) < 1e-13
    truth = ref.cdf(0.5) - ref.cdf(0.2)
    lower, upper = (float(b) for b in _pair(mr.advanced.RiskModel(problem, degree).bounds()))
    assert lower <= truth <= upper


@pytest.mark.parametrize(
    "dist,lower,upper,truth",
    [
        (D.uniform(-1.0, 3.0), 2.999, 3.0, 0.001 / 4.0),
        (D.beta(0.05, 2.0), 0.0, 1e-12, scipy.special.betainc(0.05, 2.0, 1e-12)),
        (D.beta(3.0, 0.1), 1.0 - 1e-9, 1.0, scipy.special.betaincc(3.0, 0.1, 1.0 - 1e-9)),
        (D.truncated_normal(0.0, 1.0, -1.0, 40.0), 3.0, 40.0, float(np.exp(_log_mass(3.0, 40.0)) / scipy.special.ndtr(1.0))),
        (D.truncated_normal(0.0, 1.0, 30.0, 31.0), 30.0, 30.05, _tail_probability(30.0, 31.0, 30.05)),
        (D.truncated_normal(0.0, 1.0, -31.0, -30.0), -30.05, -30.0, _tail_probability(30.0, 31.0, 30.05)),
        (D.discrete([0.0, 1.0, 2.0], [0.001, 0.499, 0.5]), -0.5, 0.5, 0.001),
    ],
    ids=["uniform", "beta-left", "beta-right", "tn-central", "tn-upper-tail", "tn-lower-tail", "discrete"],
)
def test_monte_carlo_is_right_in_the_tails_of_every_kind(dist, lower, upper, truth):
    problem = mr.Problem({"x": dist}, (mr.Constraint("x", lower, upper),))
    n = 400_000
    p, se = mr.monte_carlo(problem, n, seed=11, chunk=200_000)
    assert abs(p - truth) <= 5 * math.sqrt(truth * (1 - truth) / n) + 1.0 / n


def test_far_tail_coordinate_of_a_disk():
    # (x + 9.5)^2 + y^2 <= 1/4 with x ~ N(0, 1) on [-12, -8.9] and y ~ U(-1, 1), written
    # one-sided: P = E[sqrt(1/4 - (x + 9.5)^2)] over x in [-10, -9], by quadrature of
    # scipy's (log-space) truncnorm density.
    ref = scipy.stats.truncnorm(-12.0, -8.9)
    truth = scipy.integrate.quad(lambda x: math.sqrt(max(0.25 - (x + 9.5) ** 2, 0.0)) * ref.pdf(x), -10.0, -9.0,
                                 epsabs=1e-13, limit=200)[0]
    assert 0.1 < truth < 0.12
    problem = mr.Problem(
        {"x": D.truncated_normal(0.0, 1.0, -12.0, -8.9), "y": D.uniform(-1.0, 1.0)},
        (mr.Constraint("(x + 9.5)^2 + y^2", upper=0.25),),
    )
    lower, upper = (float(b) for b in _pair(mr.advanced.RiskModel(problem, 30).bounds()))
    assert lower <= truth <= upper and upper - lower < 0.3
