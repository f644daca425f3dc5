"""Fitted members: solve status and the cache's policy, canonical keys, verified stamps (issues 29, 30)."""

import hashlib
import json
import shutil
import warnings

import numpy as np
import pytest
from numpy.polynomial import chebyshev as C

import momrisk_jax._certificate as certificate_module
import momrisk_jax.offline as offline
from momrisk_jax import CertificateCache, MomriskError
from momrisk_jax.advanced import Certificate, CertificateCacheWarning, get_certificate
from momrisk_jax._atlas import truncated_normal_moments
from momrisk_jax._certificate import load_certificate
from momrisk_jax._errors import SolverError
from momrisk_jax.offline import fit_certificate

D = 12
K = (0.5, 1.0)


def dense_valid(cert):
    """p_K >= 1 on K, p_Kbar >= 1 off K, both >= 0: numpy on a dense grid, with a rounding allowance."""
    t = np.linspace(-1.0, 1.0, 200_001)
    inside = (t >= cert.lower) & (t <= cert.upper)
    p, q = C.chebval(t, cert.inside), C.chebval(t, cert.outside)
    return p.min() >= -1e-12 and p[inside].min() >= 1.0 - 1e-12 and q.min() >= -1e-12 and q[~inside].min() >= 1.0 - 1e-12


@pytest.fixture
def solves(monkeypatch):
    calls = []
    real = offline.fit_certificate
    monkeypatch.setattr(offline, "fit_certificate", lambda *a, **k: calls.append(a) or real(*a, **k))
    return calls


@pytest.fixture
def failing_lp(monkeypatch):
    """Every weighted LP fails (the paper's, without a penalty, still solves)."""
    import momrisk_jax.offline._fit as fit_module

    real = fit_module._clarabel_lp

    def lp(vander, bounds, weights, penalty, cap):
        if penalty > 0.0:
            raise SolverError("the CLARABEL solve of the certificate failed with status 'NumericalError' (simulated)")
        return real(vander, bounds, weights, penalty, cap)

    monkeypatch.setattr(fit_module, "_clarabel_lp", lp)


# --- status -------------------------------------------------------------------------


def test_converged_fits_say_so():
    m = truncated_normal_moments(0.3, 0.05, D)
    assert fit_certificate(*K, D).status == "optimal"
    assert fit_certificate(*K, D, reference=m).status in ("optimal", "inaccurate")
    assert fit_certificate(-1.0, 1.0, D).status == "optimal"  # closed form


def test_a_failed_fit_is_valid_marked_and_never_cached(tmp_path, failing_lp):
    m = truncated_normal_moments(0.3, 0.05, D)
    cert = fit_certificate(*K, D, reference=m)
    assert cert.status == "best_iterate" and dense_valid(cert)
    # The fallback is p = 1 on the side whose LP failed: E[p] = 1, no fit at all.
    assert cert.inside @ cert.reference == pytest.approx(1.0, abs=1e-12)
    cache = CertificateCache(tmp_path)
    with pytest.raises(SolverError) as info:
        get_certificate(*K, D, reference=m, cache=cache)
    message = str(info.value)
    digest = certificate_module.reference_digest(m)
    assert "lower=0.5, upper=1.0, degree=12" in message and digest in message and "'best_iterate'" in message
    assert not list(tmp_path.glob("??/*.json"))
    with pytest.warns(CertificateCacheWarning, match="did not converge.*best_iterate.*not cached"):
        fallback = get_certificate(*K, D, reference=m, cache=cache, on_failure="warn")
    assert fallback.status == "best_iterate" and dense_valid(fallback)
    assert not list(tmp_path.glob("??/*.json"))
    with pytest.raises(MomriskError, match="did not converge"):
        cache.put(fallback)
    with pytest.raises(MomriskError, match="on_failure"):
        get_certificate(*K, D, reference=m, cache=cache, on_failure="ignore")


def test_a_failed_weighted_lp_is_solved_again_on_the_smoothed_reference(tmp_path, monkeypatch):
    # The LP fails for the reference itself (as it does for a law of z near the boundary
    # of the moment cone) and solves for any other: the fit is the smoothed one's, marked
    # "inaccurate", valid, cached, and as sharp under the reference as the unbroken fit.
    import momrisk_jax.offline._fit as fit_module

    m = truncated_normal_moments(0.3, 0.05, D)
    unbroken = fit_certificate(*K, D, reference=m)
    real = fit_module._clarabel_lp
    ref = certificate_module.canonical_reference(m)
    raw = ref / ref[0]  # the weights the solve sees

    def lp(vander, bounds, weights, penalty, cap):
        if penalty > 0.0 and np.array_equal(weights, raw):
            raise SolverError("the CLARABEL solve of the certificate failed with status 'NumericalError' (simulated)")
        return real(vander, bounds, weights, penalty, cap)

    monkeypatch.setattr(fit_module, "_clarabel_lp", lp)
    cert = fit_certificate(*K, D, reference=m)
    assert cert.status == "inaccurate" and dense_valid(cert)
    for got, want in ((cert.inside, unbroken.inside), (cert.outside, unbroken.outside)):
        # Within the exchange's relative gap (1e-2) of the unbroken fit, and far below p = 1.
        assert raw @ got <= 1.02 * (raw @ want) + 1e-9
    cache = CertificateCache(tmp_path)
    cached = get_certificate(*K, D, reference=m, cache=cache)
    assert cached.status == "inaccurate" and np.array_equal(cached.inside, cert.inside)
    assert len(list(tmp_path.glob("??/*.json"))) == 1 and CertificateCache(tmp_path).get(*K, D, reference=m) == cached


# The Chebyshev moments of the law of z (d = 60) whose weighted LP for K = [-1, 0.634...]
# failed in the validity campaign (seed 20240611, case 38: a discrete variable of five atoms).
CASE_38 = {
    "upper": 0.6343932841636455,
    "moments": [
        1.0, 0.42817678925348446, 0.27483554632635787, 0.20014814448950347, 0.009192463321596733,
        0.009548835011628398, 0.49595469556516036, 0.7819209760637023, 0.46752675011521205,
        0.6622299217269756, 0.2284155638917582, 0.01761153202096466, -0.05250597476697294,
        0.33656526054255664, 0.5162484141765162, 0.5726333383354358, 0.7768568926258013, 0.40484278794610873,
        0.15347813682456035, -0.11280627397354692, 0.281846487079747, 0.19764485048654024,
        0.5225359609466977, 0.8786463658325374, 0.5342905455036089, 0.24705543513118755, 0.13944388878007885,
        0.14173825334000867, -0.14039024007797707, 0.6058236509561539, 0.7040513791143894,
        0.5388825198751874, 0.5704756031627767, 0.33963104771100916, -0.04370973221375607,
        -0.0899007430052734, 0.46637653597281314, 0.3439677953720093, 0.7032458101166412, 0.7052642613416538,
        0.4634950537001714, 0.07300258980103536, -0.002852267287835275, 0.20442125090630725,
        0.17211253917776048, 0.6429212802904658, 0.7110145131591707, 0.67907921213191, 0.16179725565598346,
        0.2035429359821137, 0.06897219385427888, -0.0542117565528315, 0.532192935992498, 0.701803878240753,
        0.6316873329342343, 0.4169473044166807, 0.5073132332181558, -0.16290881016175263,
        -0.02231639091951365, 0.41425015148706734, 0.402101066079922,
    ],
}


@pytest.mark.slow
def test_the_campaigns_failed_fit_converges_and_is_sharp():
    # p_K + p_Kbar >= 1 on [-1, 1], so E[p_K] + E[p_Kbar] >= 1 for any law: an exact floor
    # that the fit must come within 1 % of. Before the smoothing (12.8 s) the fit failed,
    # and what it kept summed to 1.078.
    m = np.array(CASE_38["moments"])
    cert = fit_certificate(-1.0, CASE_38["upper"], 60, reference=m)
    assert cert.status in ("optimal", "inaccurate") and dense_valid(cert)
    total = m @ cert.inside + m @ cert.outside
    assert 1.0 - 1e-12 <= total <= 1.01, total


def test_a_non_converged_entry_on_disk_is_a_miss(tmp_path, solves):
    m = truncated_normal_moments(0.3, 0.05, D)
    cache = CertificateCache(tmp_path)
    good = get_certificate(*K, D, reference=m, cache=cache)
    path = cache.path(*K, D, reference=m)
    envelope = json.loads(path.read_text())
    envelope["payload"]["status"] = "best_iterate"
    canonical = json.dumps(envelope["payload"], sort_keys=True, separators=(",", ":")).encode()
    envelope["sha256"] = hashlib.sha256(canonical).hexdigest()
    path.write_text(json.dumps(envelope))
    with pytest.warns(CertificateCacheWarning, match="did not converge"):
        again = get_certificate(*K, D, reference=m, cache=cache)
    assert again.status == good.status and len(solves) == 2


def test_files_without_a_status_read_as_optimal(tmp_path):
    cert = fit_certificate(*K, D)
    payload = cert.to_json()
    assert payload["status"] == "optimal"
    del payload["status"]
    old = Certificate.from_json(payload)
    assert old.status == "optimal" and old == cert
    with pytest.raises(MomriskError, match="status"):
        Certificate.from_json({**cert.to_json(), "status": "converged-ish"})


# --- canonical keys -----------------------------------------------------------------


def test_reference_last_bits_do_not_change_the_key_or_the_certificate(tmp_path, solves):
    m = truncated_normal_moments(0.3, 0.05, D)
    rng = np.random.default_rng(0)
    nudged = m * (1.0 + 1e-14 * rng.choice([-1.0, 1.0], m.size))
    nudged[1::2] += 1e-18  # noise where a moment is (almost) zero
    assert not np.array_equal(nudged, m)
    cache = CertificateCache(tmp_path)
    assert cache.path(*K, D, reference=m) == cache.path(*K, D, reference=nudged)
    first = get_certificate(*K, D, reference=m, cache=cache)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_certificate(*K, D, reference=nudged, cache=cache) == first
    assert len(solves) == 1
    # Solved directly, the nudged moments give the very same certificate: it is solved
    # for the canonical form, which is what it records.
    direct = fit_certificate(*K, D, reference=nudged)
    assert np.array_equal(direct.inside, first.inside) and np.array_equal(direct.outside, first.outside)
    assert np.array_equal(direct.reference, first.reference)
    # The canonical form is the reference to 34 significant bits, about 10 digits (and nothing else).
    assert np.all(np.abs(first.reference - m) <= 2.0**-34 * np.abs(m) + 1e-13)
    # A reference that differs in its 8th digit is another member.
    other = m * (1.0 + 1e-7)
    assert cache.path(*K, D, reference=other) != cache.path(*K, D, reference=m)


def test_interval_ends_stay_exact(tmp_path):
    # A certificate for a wider or narrower K is none for K on one side: the ends are float.hex.
    cache = CertificateCache(tmp_path)
    assert cache.path(0.5, 1.0, D) != cache.path(np.nextafter(0.5, 1.0), 1.0, D)


# --- verified stamps ------------------------------------------------------------------


def test_a_stamped_entry_is_read_without_the_exact_recheck(tmp_path, monkeypatch):
    m = truncated_normal_moments(0.3, 0.05, D)
    cache = CertificateCache(tmp_path / "a")
    cert = get_certificate(*K, D, reference=m, cache=cache)
    checks = []
    real = certificate_module.verify
    monkeypatch.setattr(certificate_module, "verify", lambda c: checks.append(c) or real(c))
    fresh = CertificateCache(tmp_path / "a")  # another process: reads the key from disk
    assert fresh.get(*K, D, reference=m) == cert and not checks
    # Plain files (`save_certificate`/`load_certificate`) carry no stamp: always checked.
    assert load_certificate(cache.path(*K, D, reference=m)) == cert and len(checks) == 1
    # The same file in a cache with another key: its stamp does not match, checked in full.
    other = CertificateCache(tmp_path / "b")
    other.put(fit_certificate(-0.1, 0.2, 4))  # makes b's key
    (tmp_path / "b").joinpath(cache.path(*K, D, reference=m).name).write_bytes(
        cache.path(*K, D, reference=m).read_bytes()
    )
    assert other.get(*K, D, reference=m) == cert and len(checks) == 2


def test_an_edited_stamped_entry_is_checked_in_full(tmp_path, monkeypatch):
    cache = CertificateCache(tmp_path)
    get_certificate(*K, D, cache=cache)
    path = cache.path(*K, D)
    envelope = json.loads(path.read_text())
    assert len(envelope["verified"]) == 64
    # An infeasible polynomial with its checksum recomputed, its stamp kept.
    envelope["payload"]["inside"][0] -= 0.05
    canonical = json.dumps(envelope["payload"], sort_keys=True, separators=(",", ":")).encode()
    envelope["sha256"] = hashlib.sha256(canonical).hexdigest()
    path.write_text(json.dumps(envelope))
    with pytest.warns(CertificateCacheWarning, match="falls short.*re-solved"):
        assert CertificateCache(tmp_path).get(*K, D) is None
    # A forged stamp does not help either.
    envelope["verified"] = "0" * 64
    path.write_text(json.dumps(envelope))
    with pytest.warns(CertificateCacheWarning, match="falls short.*re-solved"):
        assert CertificateCache(tmp_path).get(*K, D) is None


def test_a_damaged_stamp_key_means_every_read_is_checked(tmp_path, monkeypatch):
    cache = CertificateCache(tmp_path)
    cert = get_certificate(*K, D, cache=cache)
    (tmp_path / ".stamp-key").write_bytes(b"short")
    checks = []
    real = certificate_module.verify
    monkeypatch.setattr(certificate_module, "verify", lambda c: checks.append(c) or real(c))
    assert CertificateCache(tmp_path).get(*K, D) == cert and len(checks) == 1
    shutil.rmtree(tmp_path)


# --- the fitted objective against an independent lower bound ---------------------------


@pytest.mark.parametrize("lower,upper,center,width", [(0.5, 1.0, 0.3, 0.05), (-0.2, 0.4, -0.5, 0.2)])
def test_fitted_objective_is_near_the_lp_bound(lower, upper, center, width):
    # The LP on a fine grid (scipy's HiGHS simplex, nothing of the library's solve) is a
    # relaxation of the semi-infinite LP: its optimum bounds any certificate's E[p] from
    # below. The fit stays within 10 % of it: Clarabel stops (AlmostSolved) short of the
    # optimum, whose coefficients are huge (sum |c_k| ~ 1e6 at d = 12; the second case
    # is 9 % above the bound, 0.1708 against 0.1570 on 4,001 points).
    import scipy.optimize

    m = truncated_normal_moments(center, width, D)
    cert = fit_certificate(lower, upper, D, reference=m)
    assert cert.status == "optimal" and dense_valid(cert)
    t = np.cos(np.pi * np.arange(1001) / 1000)
    V = C.chebvander(t, D)
    ref = cert.reference
    for coeffs, covered in ((cert.inside, (t >= lower) & (t <= upper)), (cert.outside, (t <= lower) | (t >= upper))):
        lp = scipy.optimize.linprog(ref, A_ub=-V, b_ub=-covered.astype(float), bounds=(None, None), method="highs-ds")
        assert lp.status == 0, lp.message
        got = float(ref @ coeffs)
        assert lp.fun - 1e-7 <= got <= 1.1 * lp.fun + 1e-7, (got, lp.fun)
