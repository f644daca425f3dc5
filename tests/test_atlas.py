"""Weighted certificates, the sharp bound and the certificate atlas (issue 9), against independent truth."""

import functools
import json
import warnings

import numpy as np
import pytest
import scipy.integrate
import scipy.stats
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr
from momrisk_jax import CertificateCache, MomriskError
from momrisk_jax.advanced import Certificate, CertificateCacheWarning, default_references, exact_minimum, get_certificate
from momrisk_jax.advanced import verify_certificate as verify
from momrisk_jax._atlas import beta_moments, truncated_normal_moments
from momrisk_jax._verification import integral_weights
from momrisk_jax.offline import atlas_bounds, fit_certificate, sharp_bounds


def fit_atlas(lower, upper, degree, references, cache=None):
    atlas = mr.advanced.get_atlas(lower, upper, degree, references, cache=cache)
    return atlas.inside, atlas.outside
from tests.test_certificate import dense_minimum


D = 12
K = (0.5, 1.0)


def scipy_moments(dist, degree, a=-1.0, b=1.0):
    """E[T_k(z)] of a scipy law truncated to [a, b], by adaptive quadrature (scipy.integrate.quad)."""
    lo, hi = max(a, dist.support()[0]), min(b, dist.support()[1])
    mass = dist.cdf(hi) - dist.cdf(lo)
    m = [
        scipy.integrate.quad(lambda t: C.chebval(t, np.eye(degree + 1)[k]) * dist.pdf(t), lo, hi,
                             points=[float(np.clip(dist.mean(), lo, hi))], limit=200, epsabs=1e-14, epsrel=1e-12)[0]
        for k in range(degree + 1)
    ]
    return np.array(m) / mass


def scipy_truth(dist, K, a=-1.0, b=1.0):
    """P(z in K) for the law truncated to [a, b], from its cdf."""
    return (dist.cdf(K[1]) - dist.cdf(K[0])) / (dist.cdf(b) - dist.cdf(a))


@functools.lru_cache(maxsize=None)
def small_atlas(lower, upper):
    """An atlas at degree 12 from a handful of references (truncated normals and a beta law)."""
    refs = [truncated_normal_moments(c, w, D) for c, w in ((0.3, 0.05), (0.2, 0.1), (0.0, 0.2), (0.4, 0.03))]
    refs.append(beta_moments(2.0, 2.0, -0.2, 0.3, D))
    return fit_atlas(lower, upper, D, np.stack(refs), cache=False)


# --- the reference moments ------------------------------------------------------------


@pytest.mark.parametrize("center,width", [(0.3, 0.05), (-0.9, 0.2), (0.0, 0.6)])
def test_truncated_normal_moments_against_quad(center, width):
    got = truncated_normal_moments(center, width, 10)
    assert np.allclose(got, scipy_moments(scipy.stats.norm(center, width), 10), atol=1e-12)


def test_beta_moments_against_quad():
    got = beta_moments(2.0, 5.0, -0.4, 0.6, 10)
    assert np.allclose(got, scipy_moments(scipy.stats.beta(2.0, 5.0, loc=-0.4, scale=1.0), 10), atol=1e-12)


def test_default_references_are_probability_moments():
    refs = default_references(*K, D)
    assert refs.shape[1] == D + 1 and refs.shape[0] > 50
    assert np.allclose(refs[:, 0], 1.0) and np.all(np.abs(refs) <= 1.0 + 1e-12)
    # Two ends inside (-1, 1): references on both sides; none for K = [-1, 1].
    assert default_references(-0.2, 0.1, D).shape[0] > refs.shape[0]
    assert default_references(-1.0, 1.0, D).shape == (0, D + 1)


# --- every atlas member is a certificate ---------------------------------------------


@pytest.mark.parametrize("interval", [(0.5, 1.0), (-0.2, 0.1)])
def test_every_atlas_member_is_valid(interval):
    lo, hi = interval
    inside, outside = small_atlas(*interval)
    assert inside.shape == outside.shape == (6, D + 1)
    # Row 0 is the paper's certificate.
    paper = get_certificate(lo, hi, D, cache=False)
    assert np.array_equal(inside[0], paper.inside) and np.array_equal(outside[0], paper.outside)
    for p, q in zip(inside, outside):
        # Independent of the library's exact check: a dense grid in extended precision, refined.
        assert dense_minimum(p, -1.0, 1.0) >= 0.0 and dense_minimum(p, lo, hi) >= 1.0
        assert dense_minimum(q, -1.0, 1.0) >= 0.0
        for a, b in ((-1.0, lo), (hi, 1.0)):
            if b > a:
                assert dense_minimum(q, a, b) >= 1.0
        # numpy's chebval on a dense grid, and the library's exact minimum, agree.
        t = np.linspace(-1.0, 1.0, 100_001)
        assert C.chebval(t, p).min() >= 0.0 and C.chebval(t[(t >= lo) & (t <= hi)], p).min() >= 1.0
        assert exact_minimum(p, -1.0, 1.0) >= 0.0 and exact_minimum(p, lo, hi) >= 1.0


def test_weighted_certificate_records_its_reference_and_verifies():
    m = truncated_normal_moments(0.3, 0.05, D)
    cert = fit_certificate(*K, D, reference=m)
    verify(cert)
    # It is solved for, and records, the reference in canonical form: 34 significant bits.
    assert np.all(np.abs(cert.reference - m) <= 2.0**-34 * np.abs(m) + 1e-13)
    again = Certificate.from_json(json.loads(json.dumps(cert.to_json())))
    assert again == cert and np.array_equal(again.reference, cert.reference)
    # The paper's certificate keeps its old JSON: no reference field.
    assert "reference" not in get_certificate(*K, D, cache=False).to_json()


@pytest.mark.parametrize("center,width", [(0.2, 0.1), (-0.3, 0.3)])
def test_weighted_lp_and_sos_agree(center, width):
    # Two independent formulations of one convex problem: the LP (grid, exchange, lift)
    # within its relative gap of 1e-2 above the SDP's optimum (Markov-Lukacs).
    m = truncated_normal_moments(center, width, 10)
    lp = fit_certificate(*K, 10, reference=m)
    sos = fit_certificate(*K, 10, reference=m, formulation="sos")
    for side in ("inside", "outside"):
        a, b = getattr(lp, side) @ m, getattr(sos, side) @ m
        assert b - 1e-6 <= a <= b * 1.02 + 1e-6


# --- Lebesgue weights: the paper's certificate ---------------------------------------


@pytest.mark.parametrize("interval", [(-0.1, 0.2), (0.5, 1.0), (0.84, 1.0)])
@pytest.mark.parametrize("degree", [8, 20])
def test_lebesgue_reference_reproduces_the_paper_integral(interval, degree):
    # The uniform law on [-1, 1]: E[p] = int p / 2. Weighted solve (LP + exchange) against the
    # paper's (Newton-polished) one: both near the optimum, the paper's at most a hair lower.
    uniform = integral_weights(degree) / 2.0
    paper = get_certificate(*interval, degree, cache=False)
    weighted = fit_certificate(*interval, degree, reference=uniform)
    for side in ("inside", "outside"):
        a, b = getattr(paper, f"objective_{side}"), getattr(weighted, f"objective_{side}")
        assert a - 1e-8 <= b <= a * (1.0 + 2e-2) + 1e-8


# --- lower <= truth <= upper, and sharp <= atlas <= paper ------------------------------


LAWS = st.one_of(
    st.builds(lambda c, w: ("normal", c, w), st.floats(-0.9, 0.45), st.floats(0.02, 0.3)),
    st.builds(lambda c, w: ("beta", c, w), st.floats(-0.8, 0.45), st.floats(0.05, 0.4)),
)


def law_of(spec):
    kind, c, w = spec
    if kind == "normal":
        return scipy.stats.norm(c, w)
    return scipy.stats.beta(2.5, 4.0, loc=c - w / 2, scale=w)


# What the sharp LP resolves in absolute terms. Far in the tail Clarabel stalls
# (optimal_inaccurate) short of an optimum with large coefficients, so the resolution,
# not the relative gap, binds. Measured at N(0.125, 0.055), truth 3.5e-12: sharp 5.2e-6
# (sum |c_k| ~ 200), an atlas member 4.0e-6, a simplex solve on 2,000 points 9.3e-7
# (sum |c_k| ~ 7,700, lifted).
SHARP_RESOLUTION = 1e-5


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(LAWS)
@example(("normal", 0.125, 0.0546875))
def test_sharp_and_atlas_bracket_the_truth(spec):
    dist = law_of(spec)
    m, truth = scipy_moments(dist, D), scipy_truth(dist, K)
    inside, outside = small_atlas(*K)
    paper_lo, paper_hi = atlas_bounds(inside[:1], outside[:1], m)
    atlas_lo, atlas_hi = atlas_bounds(inside, outside, m)
    sharp_lo, sharp_hi = sharp_bounds(m, *K)
    for lo, hi in ((paper_lo, paper_hi), (atlas_lo, atlas_hi), (sharp_lo, sharp_hi)):
        assert lo <= truth <= hi
    # The atlas holds the paper's certificate (up to the last bit: a matrix product and a
    # single row round differently); no certificate beats the sharp one by more than the
    # LP's relative gap of 1e-2 or its resolution.
    assert atlas_hi <= paper_hi * (1.0 + 1e-12) and atlas_lo >= paper_lo - 1e-12
    assert sharp_hi <= atlas_hi * 1.02 + SHARP_RESOLUTION
    assert sharp_lo >= atlas_lo - 0.02 * (1.0 - atlas_lo) - SHARP_RESOLUTION


def test_sharp_is_far_tighter_than_the_paper_away_from_K():
    # A narrow law well away from K: the case the atlas exists for (truth ~ 3e-5).
    dist = scipy.stats.norm(0.3, 0.05)
    m, truth = scipy_moments(dist, 20), scipy_truth(dist, K)
    _, sharp = sharp_bounds(m, *K)
    _, paper = atlas_bounds(get_certificate(*K, 20, cache=False).inside, get_certificate(*K, 20, cache=False).outside, m)
    assert truth <= sharp <= paper / 10.0


# --- caching ------------------------------------------------------------------------


def test_atlas_members_are_cached_by_reference(tmp_path, monkeypatch):
    import momrisk_jax.offline as offline

    calls = []
    real = offline.fit_certificate
    monkeypatch.setattr(offline, "fit_certificate", lambda *a, **k: calls.append(k.get("reference")) or real(*a, **k))
    cache = CertificateCache(tmp_path)
    r1, r2 = truncated_normal_moments(0.3, 0.05, D), truncated_normal_moments(0.2, 0.05, D)
    first = get_certificate(*K, D, cache=cache, reference=r1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_certificate(*K, D, cache=cache, reference=r1) == first
    get_certificate(*K, D, cache=cache, reference=r2)
    get_certificate(*K, D, cache=cache)
    assert len(calls) == 3 and len(list(tmp_path.glob("??/*.json"))) == 3
    paths = {cache.path(*K, D), cache.path(*K, D, reference=r1), cache.path(*K, D, reference=r2)}
    assert len(paths) == 3
    # An entry holding another reference's certificate is a miss, with a warning.
    cache.path(*K, D, reference=r2).write_bytes(cache.path(*K, D, reference=r1).read_bytes())
    with pytest.warns(CertificateCacheWarning, match="another reference"):
        assert cache.get(*K, D, reference=r2) is None


# --- bad input ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "reference",
    [np.ones(D), np.full(D + 1, np.nan), -truncated_normal_moments(0.3, 0.05, D), np.r_[1.0, 2.0, np.zeros(D - 1)],
     "moments"],
)
def test_bad_reference_names_the_field(reference):
    with pytest.raises(MomriskError, match="reference"):
        fit_certificate(*K, D, reference=reference)
    with pytest.raises(MomriskError, match="reference"):
        get_certificate(*K, D, cache=False, reference=reference)


def test_bad_sharp_and_atlas_input():
    m = truncated_normal_moments(0.3, 0.05, D)
    with pytest.raises(MomriskError, match=r"moments\[0\]"):
        sharp_bounds(2.0 * m, *K)
    with pytest.raises(MomriskError, match="moments"):
        sharp_bounds(m[:1], *K)
    with pytest.raises(MomriskError, match="references"):
        fit_atlas(*K, D, np.ones((2, D)), cache=False)
    with pytest.raises(MomriskError, match="moments"):
        atlas_bounds(np.ones((2, D + 1)), np.ones((2, D + 1)), m[:-1])
    with pytest.raises(MomriskError, match="width"):
        truncated_normal_moments(0.0, 0.0, D)
