"""Certificate packs: the canonical family, the file format, the lookup order, and the shipped pack.

Truths: the canonical laws' moments against Gauss-Jacobi quadrature (scipy); the
shipped pack against a fresh solve of a slice of it, bit for bit; a runtime-only
install (cvxpy and Clarabel unimportable) builds the default model of a new problem
from the pack alone, and its bounds bracket a quadrature truth.
"""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import scipy.special

import momrisk_jax as mr
from momrisk_jax._bulk import build_pack
from momrisk_jax._chebyshev import lobatto_points
from momrisk_jax._errors import CertificateCacheWarning, MomriskError
from momrisk_jax._pack import (
    BETA_SHAPES,
    GRID,
    SHIPPED_DEGREES,
    CertificatePack,
    canonical_laws,
    canonical_members,
    certificate_key,
    find_in_packs,
    pack_directories,
    write_pack,
)
from momrisk_jax.advanced import get_certificate

EPS = np.finfo(np.float64).eps
D = 8
# A slice of the grid: intervals ending at -1 and at 1 (with the canonical members) and an inner one.
SLICE = [(0, 5), (40, GRID), (10, 20)]


@pytest.fixture(scope="module")
def small_pack(tmp_path_factory):
    directory = tmp_path_factory.mktemp("pack")
    path, failures = build_pack(D, directory, intervals=SLICE, executor=False)
    assert failures == []
    return path


def test_canonical_laws_are_the_beta_laws_moments():
    d = 40
    laws = canonical_laws(d)
    assert laws.shape == (len(BETA_SHAPES) ** 2, d + 1)
    for n, (a, b) in enumerate((a, b) for a in BETA_SHAPES for b in BETA_SHAPES):
        # z = 2x - 1, x ~ Beta(a, b): weight (1 - z)^(b-1) (1 + z)^(a-1), exact for degree 2d + 1.
        z, w = scipy.special.roots_jacobi(d + 1, b - 1.0, a - 1.0)
        expected = (w / w.sum()) @ np.polynomial.chebyshev.chebvander(z, d)
        np.testing.assert_allclose(laws[n], expected, rtol=0, atol=1e3 * EPS)


def test_lobatto_grid_is_the_same_bits_everywhere():
    # Correctly rounded from 50 digits: against long double where numpy has it, and exact symmetry.
    g = lobatto_points(GRID)
    assert g[0] == -1.0 and g[-1] == 1.0 and np.array_equal(g, -g[::-1]) and g[GRID // 2] == 0.0
    reference = -np.cos(np.pi * np.arange(GRID + 1) / GRID)
    np.testing.assert_allclose(g, reference, rtol=0, atol=2 * EPS)


def test_members_one_ended_intervals_hold_the_family():
    assert len(canonical_members(0, 5, D, GRID)) == 1 + len(BETA_SHAPES) ** 2
    assert len(canonical_members(3, GRID, D, GRID)) == 1 + len(BETA_SHAPES) ** 2
    assert canonical_members(3, 9, D, GRID) == (None,)


def test_pack_round_trip(small_pack):
    pack = CertificatePack(small_pack)
    assert len(pack) == 2 * (1 + len(BETA_SHAPES) ** 2) + 1
    g = lobatto_points(GRID)
    for ref in (None, canonical_laws(D)[7]):
        solved = get_certificate(g[0], g[5], D, cache=False, reference=ref)
        found = find_in_packs([small_pack.parent], g[0], g[5], D, "lp", ref)
        assert np.array_equal(found.inside, solved.inside) and np.array_equal(found.outside, solved.outside)
    assert find_in_packs([small_pack.parent], g[10], g[21], D) is None


def test_pack_is_looked_up_before_the_cache(small_pack, tmp_path):
    g = lobatto_points(GRID)
    cache = mr.CertificateCache(tmp_path / "cache", read_only=[small_pack.parent])
    cert = get_certificate(g[40], g[GRID], D, cache=cache, solve=False)
    assert cache.stats()["pack_hits"] == 1 and cache.stats()["misses"] == 0
    # No entry written: only the ledger of the rows this cache verified.
    assert list(cache.entries()) == []
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == [".stamp-key", "packs"]
    with pytest.raises(MomriskError, match="no cached certificate"):
        get_certificate(g[40], g[GRID], D, cache=mr.CertificateCache(tmp_path / "c2", read_only=()), solve=False)
    assert cert.lower == g[40]


def test_environment_adds_read_only_directories(small_pack, monkeypatch):
    monkeypatch.setenv("MOMRISK_CERTIFICATE_PATH", os.pathsep.join(["/nonexistent", str(small_pack.parent)]))
    dirs = pack_directories()
    assert dirs[0].name == "certificates" and dirs[0].parent.name == "momrisk_jax"  # the package's own first
    assert dirs[1:] == (type(dirs[0])("/nonexistent"), small_pack.parent)


def test_write_pack_never_overwrites(small_pack):
    with pytest.raises(MomriskError, match="exists"):
        write_pack(CertificatePack(small_pack).certificates(), small_pack)


def test_edited_pack_is_ignored_with_a_warning(small_pack, tmp_path):
    with np.load(small_pack) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["inside"] = arrays["inside"].copy()
    arrays["inside"][0, 0] -= 0.5  # no longer >= 1 on K, and the checksum no longer matches
    bad = tmp_path / small_pack.name
    np.savez(bad, **arrays)
    g = lobatto_points(GRID)
    with pytest.warns(CertificateCacheWarning, match="checksum"):
        assert find_in_packs([tmp_path], g[0], g[5], D) is None


def test_a_row_that_fails_verification_is_skipped(small_pack, tmp_path, monkeypatch):
    # A checksum recomputed over an edited row: verification still catches it.
    import json

    import momrisk_jax._pack as pack_module

    with np.load(small_pack) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("meta")))
    arrays["inside"] = arrays["inside"].copy()
    arrays["inside"][:, 0] -= 0.5
    meta["sha256"] = pack_module._digest(arrays, meta["strings"])
    bad = tmp_path / small_pack.name
    np.savez(bad, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    g = lobatto_points(GRID)
    with pytest.warns(CertificateCacheWarning, match="falls short"):
        assert find_in_packs([tmp_path], g[0], g[5], D) is None


def test_key_is_the_caches():
    g = lobatto_points(GRID)
    cache = mr.CertificateCache("/tmp/unused")
    import hashlib

    key = certificate_key(g[0], g[5], D, "lp", canonical_laws(D)[3])
    assert cache.path(g[0], g[5], D, "lp", canonical_laws(D)[3]).name.endswith(hashlib.sha256(key.encode()).hexdigest()[:32] + ".json")


# --- the shipped pack ---------------------------------------------------------------------


def test_shipped_packs_are_there_and_small():
    directory = pack_directories()[0]
    files = sorted(directory.glob("d*-lp-canonical.npz"))
    assert sorted(CertificatePack(f).degree for f in files) == sorted(SHIPPED_DEGREES)
    assert sum(f.stat().st_size for f in files) <= 25 * 1024**2


def test_shipped_pack_rebuilds_bit_for_bit(tmp_path):
    d = min(SHIPPED_DEGREES)
    shipped = CertificatePack(pack_directories()[0] / f"d{d}-lp-canonical.npz")
    path, failures = build_pack(d, tmp_path, intervals=[(0, 3), (17, GRID), (5, 30)], executor=False)
    assert failures == []
    rebuilt = CertificatePack(path)
    fields = ("inside", "outside", "lift_inside", "lift_outside", "objective_inside", "objective_outside", "status")
    for key in rebuilt.keys():
        a, b = rebuilt.get(key), shipped.get(key)
        assert b is not None, key
        for name in fields:
            assert np.array_equal(getattr(a, name), getattr(b, name)), (key, name)
        assert (a.reference is None) == (b.reference is None)
        assert a.reference is None or np.array_equal(a.reference, b.reference)


def test_dask_builds_the_serial_pack(small_pack, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            path, failures = build_pack(D, tmp_path, intervals=SLICE, executor=client.get_executor())
    assert failures == []
    serial, parallel = np.load(small_pack), np.load(path)
    for name in serial.files:
        if name not in ("solve_seconds", "meta"):
            assert np.array_equal(serial[name], parallel[name]), name


RUNTIME_ONLY = textwrap.dedent("""
    import sys
    sys.modules["cvxpy"] = None  # a runtime-only install: the solver cannot be imported
    sys.modules["clarabel"] = None
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import momrisk_jax as mr
    # A problem no test or benchmark has: an ellipse of uncertain size under Beta noise.
    w = mr.beta(2.0, 2.0, -0.08, 0.08)
    problem = mr.Problem(
        variables={"x": w, "y": w, "a": mr.uniform(0.2, 0.3)},
        constraints=(mr.Constraint(mr.parse_polynomial("x^2 + 2*y^2 - a^2"), -1.0, 0.0),),
        state=mr.StateSpec(("x", "y"), -np.ones(2), np.ones(2)),
    )
    cache = mr.CertificateCache(sys.argv[1])
    model = mr.risk_model(problem, %d, cache=cache)
    assert "cvxpy" not in sys.modules or sys.modules["cvxpy"] is None
    s = np.array([0.27, 0.0])
    b = model.bounds(s)
    print(float(b.lower), float(b.upper), cache.stats()["pack_hits"], cache.stats()["misses"], model.describe()["model"])
""")


def test_runtime_only_install_builds_the_default_model_from_the_pack(tmp_path):
    d = min(SHIPPED_DEGREES)
    out = subprocess.run([sys.executable, "-c", RUNTIME_ONLY % d, str(tmp_path / "empty")], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    lower, upper, hits, misses, model = out.stdout.split()[:5]
    assert int(hits) > 0 and int(misses) == 0 and model == "LocalModel"
    # The truth by quadrature: P(x^2 + 2 y^2 <= a^2) at x = 0.27 + w1, y = w2.
    from scipy import integrate, stats

    law = stats.beta(2.0, 2.0, loc=-0.08, scale=0.16)

    def given(a, w1):
        x = 0.27 + w1
        if x * x >= a * a:
            return 0.0
        h = np.sqrt((a * a - x * x) / 2.0)
        return law.cdf(h) - law.cdf(-h)

    truth = integrate.dblquad(lambda w1, a: given(a, w1) * law.pdf(w1) * 10.0, 0.2, 0.3, -0.08, 0.08,
                              epsabs=1e-12, epsrel=1e-9)[0]
    assert float(lower) <= truth <= float(upper)
    assert 0.0 < truth < 1.0


def test_batched_verification_is_the_scalar_check_bit_for_bit():
    # The shipped d = 12 pack's first rows, and copies lowered by amounts around what each
    # can afford: verify_many passes and fails exactly those verify does, and its deficits
    # are the scalar ones to the bit.
    import dataclasses

    from momrisk_jax._certificate import verify, verify_many
    from momrisk_jax._verification import critical_points, deficit, deficits, ge1_pieces

    d = min(SHIPPED_DEGREES)
    pack = CertificatePack(pack_directories()[0] / f"d{d}-lp-canonical.npz")
    rng = np.random.default_rng(0)
    certs = pack.certificates_at(list(range(0, len(pack), 7)))
    lowered = []
    for c in certs[:300]:
        drop = float(rng.choice([0.0, 1e-13, 1e-9, 1e-3]))
        e0 = np.eye(d + 1)[0]
        lowered.append(dataclasses.replace(c, inside=c.inside - drop * e0, objective_inside=c.objective_inside - 2 * drop))
    everything = certs + lowered
    for side in ("inside", "outside"):
        coeffs = np.stack([getattr(c, side) for c in everything])
        pieces = []
        for c in everything:
            ps = list(ge1_pieces(c.lower, c.upper, side))
            pieces.append(ps + [(1.0, -1.0)] * (2 - len(ps)))
        scalar = [deficit(getattr(c, side), critical_points(getattr(c, side)), ge1_pieces(c.lower, c.upper, side), (-1.0, 1.0))
                  for c in everything]
        assert np.array_equal(deficits(coeffs, np.array(pieces)), np.array(scalar))
    batched = verify_many(everything)
    for c, problem in zip(everything, batched):
        try:
            verify(c)
            ok = True
        except MomriskError as e:
            ok = False
            assert problem == str(e)
        assert ok == (problem is None)
    assert 0 < sum(p is not None for p in batched) < len(lowered)


def test_rows_verified_once_per_cache_and_a_forged_ledger_is_ignored(small_pack, tmp_path, monkeypatch):
    import json

    import momrisk_jax._pack as pack_module
    from momrisk_jax._bulk import get_certificates

    checked = []
    real = pack_module.verify_many
    monkeypatch.setattr(pack_module, "verify_many", lambda certs: checked.append(len(certs)) or real(certs))
    g = lobatto_points(GRID)
    requests = [(g[0], g[5], D, ref) for ref in canonical_members(0, 5, D, GRID)]

    def fetch():
        pack_module._OPEN.clear()  # as a new process: no rows verified in memory
        cache = mr.CertificateCache(tmp_path / "cache", read_only=[small_pack.parent])
        got = get_certificates(requests, cache=cache, solve=False)
        assert all(c.lower == g[0] for c in got)
        return cache

    cache = fetch()
    assert checked == [len(requests)]
    fetch()
    assert checked == [len(requests), 0]  # the ledger's stamp: nothing re-checked
    (ledger,) = (cache.directory / "packs").iterdir()
    data = json.loads(ledger.read_text())
    data["rows"] = "ff" * (len(data["rows"]) // 2)  # claims more rows, with the old stamp
    ledger.write_text(json.dumps(data))
    fetch()
    assert checked[-1] == len(requests)
