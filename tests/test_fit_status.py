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
