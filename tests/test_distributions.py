"""Gauss rules of every distribution against independent integrals (scipy.integrate.quad)."""

import jax
import numpy as np
import pytest
import scipy.integrate
import scipy.stats

import momrisk_jax._distributions as D
from momrisk_jax._errors import MomriskError

EPS = np.finfo(np.float64).eps

CASES = [
    (D.uniform(-0.5, 0.5), scipy.stats.uniform(-0.5, 1.0)),
    (D.beta(4.0, 4.0), scipy.stats.beta(4.0, 4.0)),
    (D.beta(3 - 2**0.5, 3 + 2**0.5, -1.0, 2.0), scipy.stats.beta(3 - 2**0.5, 3 + 2**0.5, loc=-1.0, scale=3.0)),
    (D.beta(0.5, 0.7), scipy.stats.beta(0.5, 0.7)),
    (D.truncated_normal(0.1, 0.3, -1.0, 2.0), scipy.stats.truncnorm(-1.1 / 0.3, 1.9 / 0.3, loc=0.1, scale=0.3)),
    (D.truncated_normal(0.0, 1.0, -3.0, 3.0), scipy.stats.truncnorm(-3.0, 3.0)),
    (D.truncated_normal(0.0, 0.01, -1.0, 1.0), scipy.stats.truncnorm(-100.0, 100.0, scale=0.01)),
]


def _reference_moment(ref, lo, hi, k):
    # Legendre-type polynomial in the standardised variable: bounded by 1 on the support,
    # so absolute errors are comparable across k.
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    f = lambda x: np.polynomial.chebyshev.chebval((x - c) / h, np.eye(k + 1)[k]) * ref.pdf(x)
    pts = [ref.mean()] if lo < ref.mean() < hi else None
    return scipy.integrate.quad(f, lo, hi, points=pts, epsabs=1e-14, epsrel=1e-13, limit=2000)[0]


@pytest.mark.parametrize("dist,ref", CASES, ids=lambda c: type(c).__name__)
@pytest.mark.parametrize("n", [1, 7, 40])
def test_gauss_rule_is_exact(dist, ref, n):
    x, w = dist.gauss_rule(n)
    assert x.shape == w.shape == (n,)
    assert np.all(w > 0) and abs(w.sum() - 1) < 10 * EPS
    assert np.all((x >= dist.low) & (x <= dist.high))
    c, h = 0.5 * (dist.low + dist.high), 0.5 * (dist.high - dist.low)
    for k in sorted({0, 1, n, 2 * n - 1}):
        got = w @ np.polynomial.chebyshev.chebval((x - c) / h, np.eye(k + 1)[k])
        assert abs(got - _reference_moment(ref, dist.low, dist.high, k)) < 1e-11


def test_discrete_rule_merges_and_compresses():
    d = D.discrete([0.0, 1.0, 1.0, 3.0], [1.0, 1.0, 2.0, 0.0])
    np.testing.assert_array_equal(d.values, [0.0, 1.0])
    np.testing.assert_allclose(d.weights, [0.25, 0.75])
    big = D.discrete(np.linspace(0, 1, 50), np.arange(1.0, 51.0))
    x, w = big.gauss_rule(5)
    for k in range(10):
        assert abs(w @ x**k - big.weights @ big.values**k) < 1e-13
    assert big.exact_degree(50) >= 10**6 and big.exact_degree(5) == 9


def test_moments_distribution_reproduces_the_measure():
    # Raw moments of U[-0.5, 0.5] up to order 20 (closed form): its rule is Gauss–Legendre.
    k = np.arange(21)
    m = (0.5 ** (k + 1) - (-0.5) ** (k + 1)) / (k + 1)
    d = D.moments(m, -0.5, 0.5)
    x, w = d.gauss_rule(100)  # capped at what the moments determine
    xl, wl = D.uniform(-0.5, 0.5).gauss_rule(10)
    np.testing.assert_allclose(np.sort(x), np.sort(xl), atol=1e-10)
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-12)
    assert d.exact_degree(100) == 19


@pytest.mark.parametrize(
    "make,field",
    [
        (lambda: D.uniform(1.0, 1.0), "low must be < high"),
        (lambda: D.uniform(0.0, float("nan")), "high must be finite"),
        (lambda: D.uniform(True, 2.0), "low must be a number"),
        (lambda: D.beta(0.0, 1.0), "a must be > 0"),
        (lambda: D.beta(1.0, -2.0), "b must be > 0"),
        (lambda: D.truncated_normal(0.0, 0.0, -1.0, 1.0), "std must be > 0"),
        (lambda: D.truncated_normal(0.0, 1e-200, 1.0, 2.0), "too far for float64"),
        (lambda: D.discrete([], None), "values must be a non-empty"),
        (lambda: D.discrete([1.0, 2.0], [0.0, 0.0]), "sum to a positive"),
        (lambda: D.discrete([1.0, 2.0], [1.0]), "one entry per value"),
        (lambda: D.discrete([1.0, 2.0], [1.0, -1.0]), ">= 0"),
        (lambda: D.moments([1.0, 0.5, 0.1], -1.0, 1.0), "not the moments"),  # variance < 0
        (lambda: D.moments([1.0, 0.9, 0.9, 0.9, 0.9], -0.5, 0.5), "not the moments"),  # mass outside support
        (lambda: D.moments([2.0, 0.0, 1.0], -1.0, 1.0), "moments[0] must be 1"),
    ],
)
def test_invalid_parameters_name_the_field(make, field):
    with pytest.raises(MomriskError, match=field.replace("[", r"\[").replace("]", r"\]")):
        make()


@pytest.mark.parametrize("dist,ref", CASES[:5], ids=lambda c: type(c).__name__)
def test_samples_match_distribution(dist, ref):
    n = 200_000
    x = np.asarray(jax.jit(lambda k: dist.sample(k, (n,)))(jax.random.PRNGKey(0)))
    assert np.all((x >= dist.low) & (x <= dist.high))
    se = ref.std() / np.sqrt(n)
    assert abs(x.mean() - ref.mean()) < 5 * se
    # Kolmogorov–Smirnov against the exact CDF (seeded, so deterministic).
    assert scipy.stats.kstest(x[:20_000], ref.cdf).pvalue > 1e-4
