"""The certificate cache and certificate files: hits, damage, permissions, concurrency."""

import hashlib
import json
import multiprocessing
import os
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import momrisk_jax.offline as offline
from momrisk_jax import CertificateCache
from momrisk_jax.advanced import Certificate, CertificateCacheWarning, get_certificate, load_certificate, save_certificate, verify_certificate as verify
from momrisk_jax._certificate import FORMULATION_VERSION
from momrisk_jax._errors import MomriskError

# The repository: the runtime is imported from it in subprocesses.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


K = (-0.1, 0.2)


@pytest.fixture
def solves(monkeypatch):
    """Counts calls of the offline solver (still solving for real)."""
    calls = []
    real = offline.fit_certificate

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(offline, "fit_certificate", counting)
    return calls


# --- hits and misses ----------------------------------------------------------------


def test_hit_avoids_the_solve(tmp_path, solves):
    cache = CertificateCache(tmp_path / "c")
    first = get_certificate(*K, 8, cache=cache)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = get_certificate(*K, 8, cache=cache)
    assert len(solves) == 1 and second == first
    assert cache.path(*K, 8).exists()
    # Another degree, interval or formulation is another key.
    get_certificate(*K, 9, cache=cache)
    get_certificate(-0.1, 0.25, 8, cache=cache)
    get_certificate(*K, 8, cache=cache, formulation="sos")
    assert len(solves) == 4 and len(list(cache.directory.glob("??/*.json"))) == 4


def test_no_cache_always_solves(tmp_path, solves, monkeypatch):
    monkeypatch.setenv("MOMRISK_CACHE_DIR", str(tmp_path / "default"))
    get_certificate(*K, 6, cache=False)
    get_certificate(*K, 6, cache=False)
    assert len(solves) == 2 and not (tmp_path / "default").exists()


def test_solve_false_only_reads(tmp_path, solves):
    cache = CertificateCache(tmp_path)
    with pytest.raises(MomriskError, match="no cached certificate.*solve=True"):
        get_certificate(*K, 7, cache=cache, solve=False)
    get_certificate(*K, 7, cache=cache)
    assert get_certificate(*K, 7, cache=cache, solve=False).degree == 7
    assert len(solves) == 1


def test_bad_cache_argument():
    with pytest.raises(MomriskError, match="cache"):
        get_certificate(*K, 4, cache="~/somewhere")


def test_default_directory(monkeypatch, tmp_path):
    monkeypatch.setenv("MOMRISK_CACHE_DIR", str(tmp_path / "explicit"))
    assert CertificateCache().directory == tmp_path / "explicit"
    monkeypatch.delenv("MOMRISK_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert CertificateCache().directory == tmp_path / "xdg" / "momrisk-jax" / "certificates"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert CertificateCache().directory == tmp_path / "home" / ".cache" / "momrisk-jax" / "certificates"


def test_key_uses_exact_bits(tmp_path):
    cache = CertificateCache(tmp_path)
    assert cache.path(0.1, 0.2, 8) != cache.path(np.nextafter(0.1, 1.0), 0.2, 8)
    assert cache.path(-0.0, 0.2, 8) == cache.path(0.0, 0.2, 8)
    assert cache.path(0.1, 0.2, 8, "lp") != cache.path(0.1, 0.2, 8, "sos")
    assert cache.path(0.1, 0.2, 8) != cache.path(0.1, 0.2, 9)


def test_missing_offline_extra(tmp_path, monkeypatch):
    # Simulate an install without cvxpy: the runtime still serves cached certificates.
    cache = CertificateCache(tmp_path)
    cached = get_certificate(*K, 5, cache=cache)
    for name in [m for m in sys.modules if m == "momrisk_jax.offline" or m.startswith("momrisk_jax.offline.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "cvxpy", None)
    assert get_certificate(*K, 5, cache=cache) == cached
    with pytest.raises(MomriskError, match=r"pip install 'momrisk-jax\[offline\]'"):
        get_certificate(*K, 6, cache=cache)


def test_runtime_does_not_import_cvxpy(tmp_path):
    code = (
        "import sys, momrisk_jax, momrisk_jax as m; "
        "c = m.get_certificate(-0.1, 0.2, 5, cache=m.CertificateCache(sys.argv[1]), solve=False); "
        "assert 'cvxpy' not in sys.modules and 'offline' not in sys.modules, sorted(sys.modules); print(c.degree)"
    )
    get_certificate(*K, 5, cache=CertificateCache(tmp_path))  # warm the cache here
    env = {**os.environ, "PYTHONPATH": ROOT}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "5"


def test_offline_imported_from_the_repository_root_names_the_right_import():
    # From the root, `import offline` finds the folder as a package of its own.
    out = subprocess.run([sys.executable, "-c", "import offline"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode != 0
    assert "from momrisk_jax.offline import" in out.stderr and "attempted relative import" not in out.stderr


# --- damaged entries ----------------------------------------------------------------


def _rewrite_payload(path, edit, fix_checksum):
    envelope = json.loads(path.read_text())
    edit(envelope["payload"])
    if fix_checksum:
        canonical = json.dumps(envelope["payload"], sort_keys=True, separators=(",", ":")).encode()
        envelope["sha256"] = hashlib.sha256(canonical).hexdigest()
    path.write_text(json.dumps(envelope))


def _truncate(path):
    path.write_bytes(path.read_bytes()[:200])


def _empty(path):
    path.write_bytes(b"")


def _garbage(path):
    path.write_bytes(b"\xff\xfe not json at all")


def _raise_coefficient(path):  # still a valid certificate, but not the one that was stored
    _rewrite_payload(path, lambda p: p["inside"].__setitem__(0, p["inside"][0] + 0.01), fix_checksum=False)


def _wrong_checksum(path):
    envelope = json.loads(path.read_text())
    envelope["sha256"] = "0" * 64
    path.write_text(json.dumps(envelope))


def _invalid_with_checksum(path):  # a forged checksum does not help an infeasible polynomial
    _rewrite_payload(path, lambda p: p["inside"].__setitem__(0, p["inside"][0] - 0.05), fix_checksum=True)


def _other_version(path):
    _rewrite_payload(path, lambda p: p["versions"].__setitem__("formulation", "0"), fix_checksum=True)


def _bad_shape(path):
    _rewrite_payload(path, lambda p: p["outside"].append(0.0), fix_checksum=True)


DAMAGE = [_truncate, _empty, _garbage, _raise_coefficient, _wrong_checksum, _invalid_with_checksum, _other_version, _bad_shape]


@pytest.mark.parametrize("damage", DAMAGE, ids=lambda f: f.__name__.strip("_"))
def test_damaged_entry_is_warned_and_resolved(tmp_path, solves, damage):
    cache = CertificateCache(tmp_path)
    good = get_certificate(*K, 8, cache=cache)
    path = cache.path(*K, 8)
    damage(path)
    with pytest.warns(CertificateCacheWarning, match="re-solved"):
        again = get_certificate(*K, 8, cache=cache)
    assert len(solves) == 2
    verify(again)
    assert np.allclose(again.inside, good.inside, atol=1e-9)
    # The entry was repaired: the next read is a silent hit.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_certificate(*K, 8, cache=cache) == again
    assert len(solves) == 2


def test_entry_for_another_key_is_warned_and_resolved(tmp_path, solves):
    cache = CertificateCache(tmp_path)
    other = get_certificate(*K, 9, cache=cache)
    cache.path(*K, 8).parent.mkdir(exist_ok=True)
    save_certificate(other, cache.path(*K, 8))  # a valid degree-9 certificate under the degree-8 key
    with pytest.warns(CertificateCacheWarning, match="degree=9.*re-solved"):
        cert = get_certificate(*K, 8, cache=cache)
    assert cert.degree == 8 and len(solves) == 2


def test_load_names_the_path(tmp_path):
    missing = tmp_path / "nope.json"
    with pytest.raises(MomriskError, match="nope.json.*not found"):
        load_certificate(missing)
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(MomriskError, match="bad.json.*truncated or corrupt"):
        load_certificate(bad)
    other = tmp_path / "other.json"
    other.write_text('{"format": "something else"}')
    with pytest.raises(MomriskError, match="other.json.*not a momrisk-jax certificate"):
        load_certificate(other)


# --- files: atomic, never destroying data -------------------------------------------


def test_save_and_load_round_trip(tmp_path):
    cert = get_certificate(*K, 8, cache=False)
    path = tmp_path / "cert.json"
    save_certificate(cert, path)
    assert load_certificate(path) == cert
    assert [p.name for p in tmp_path.iterdir()] == ["cert.json"]  # no temporary left behind
    # Replacing a certificate (or a truncated one, or an empty file) is fine.
    save_certificate(cert, path)
    path.write_bytes(path.read_bytes()[:10])
    save_certificate(cert, path)
    path.write_bytes(b"")
    save_certificate(cert, path)
    assert load_certificate(path) == cert


def test_save_never_overwrites_other_files(tmp_path):
    cert = get_certificate(*K, 8, cache=False)
    precious = tmp_path / "notes.txt"
    precious.write_text("precious")
    with pytest.raises(MomriskError, match="refusing to overwrite.*notes.txt"):
        save_certificate(cert, precious)
    assert precious.read_text() == "precious"
    json_file = tmp_path / "data.json"
    json_file.write_text('{"format": "momrisk-jax-certificatX"}')  # close, but not ours
    with pytest.raises(MomriskError, match="refusing"):
        save_certificate(cert, json_file)
    (tmp_path / "dir").mkdir()
    with pytest.raises(MomriskError, match="refusing"):
        save_certificate(cert, tmp_path / "dir")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.json", "dir", "notes.txt"]


def test_save_refuses_an_invalid_certificate(tmp_path):
    data = get_certificate(*K, 8, cache=False).to_json()
    data["outside"][0] -= 0.5
    with pytest.raises(MomriskError, match="outside"):
        save_certificate(Certificate.from_json(data), tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


def test_save_into_missing_directory(tmp_path):
    cert = get_certificate(*K, 8, cache=False)
    with pytest.raises(MomriskError, match="cannot write certificate"):
        save_certificate(cert, tmp_path / "no" / "such" / "dir" / "c.json")


def test_put_repairs_whatever_holds_its_entry(tmp_path):
    cache = CertificateCache(tmp_path)
    path = cache.path(*K, 8)
    path.parent.mkdir()
    path.write_text("not a certificate")  # the cache's own file name: the cache's file
    with pytest.warns(CertificateCacheWarning, match="re-solved"):
        cert = get_certificate(*K, 8, cache=cache)
    assert load_certificate(path) == cert


# --- permissions --------------------------------------------------------------------


def test_read_only_directory_works(tmp_path, solves):
    directory = tmp_path / "ro"
    directory.mkdir()
    directory.chmod(0o500)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cert = get_certificate(*K, 8, cache=CertificateCache(directory))
        verify(cert)
        # Root may write anyway; anyone else gets (at most) the unwritable-cache warning.
        assert all(issubclass(w.category, CertificateCacheWarning) for w in caught)
    finally:
        directory.chmod(0o700)


def test_uncreatable_directory_warns_once(tmp_path, solves):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cache = CertificateCache(blocker / "cache")
    with pytest.warns(CertificateCacheWarning, match="carrying on without caching") as caught:
        first = get_certificate(*K, 8, cache=cache)
        second = get_certificate(*K, 9, cache=CertificateCache(blocker / "cache"))
    assert len([w for w in caught if "without caching" in str(w.message)]) == 1
    verify(first), verify(second)
    assert len(solves) == 2 and blocker.read_text() == "not a directory"


# --- several processes at once ------------------------------------------------------


def _fit_into(args):
    directory, lower, upper, degree = args
    cert = get_certificate(lower, upper, degree, cache=CertificateCache(directory))
    return cert.to_json()


def _hammer(args):
    """Write one certificate over and over while reading it back: reads must never fail."""
    directory, payload, rounds = args
    cert = Certificate.from_json(payload)
    cache = CertificateCache(directory)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(rounds):
            cache.put(cert)
            got = cache.get(cert.lower, cert.upper, cert.degree)
            if got != cert:
                return False
    return True


def test_processes_fit_into_one_cache(tmp_path):
    jobs = [(str(tmp_path), *K, 8), (str(tmp_path), *K, 8), (str(tmp_path), 0.3, 0.6, 9), (str(tmp_path), -0.5, 0.1, 10)]
    with multiprocessing.get_context("spawn").Pool(4) as pool:
        results = pool.map_async(_fit_into, jobs).get(timeout=300)
    certs = [Certificate.from_json(r) for r in results]
    for cert, job in zip(certs, jobs):
        verify(cert)
        assert (cert.lower, cert.upper, cert.degree) == job[1:]
    assert np.allclose(certs[0].inside, certs[1].inside, atol=1e-9)
    cache = CertificateCache(tmp_path)
    assert sorted(tmp_path.glob("??/*.json")) == sorted({cache.path(*job[1:]) for job in jobs})
    assert not list(tmp_path.glob(".*.tmp")) and not list(tmp_path.glob("??/.*.tmp"))  # no temporary left behind, the stamp key's included
    for job in jobs:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert cache.get(*job[1:]) is not None


def test_concurrent_writers_and_readers_never_see_a_partial_file(tmp_path):
    payload = get_certificate(*K, 40, cache=False).to_json()
    with multiprocessing.get_context("spawn").Pool(4) as pool:
        ok = pool.map_async(_hammer, [(str(tmp_path), payload, 25)] * 4).get(timeout=300)
    assert all(ok)
    assert list(tmp_path.glob("??/*.json")) == [CertificateCache(tmp_path).path(*K, 40)]
    assert {p.name for p in tmp_path.glob("*.json")} <= {"stats.json"}  # the counters, no flat entry
    assert FORMULATION_VERSION == Certificate.from_json(payload).versions["formulation"]


# --- the managed cache: shards, the size limit, counters ----------------------------


def _files(directory):
    """Every file under `directory` (relative path -> size), as os.walk sees it."""
    return {
        os.path.relpath(os.path.join(where, name), directory): os.path.getsize(os.path.join(where, name))
        for where, _, names in os.walk(directory)
        for name in names
    }


def fake_entry(directory, degree, key, size, mtime, flat=False):
    """A file named like an entry, `size` bytes, last used at `mtime` (what the size limit and `prune` look at)."""
    digest = hashlib.sha256(key.encode()).hexdigest()[:32]
    where = directory if flat else directory / digest[:2]
    where.mkdir(parents=True, exist_ok=True)
    path = where / f"d{degree}-lp-{digest}.json"
    path.write_bytes(b"x" * size)
    os.utime(path, (mtime, mtime))
    return path


def test_new_entries_land_in_their_shards(tmp_path):
    cache = CertificateCache(tmp_path)
    for d in (4, 5, 6):
        get_certificate(*K, d, cache=cache)
    entries = set(_files(tmp_path)) - {".stamp-key", "stats.json"}
    assert entries == {str(cache.path(*K, d).relative_to(tmp_path)) for d in (4, 5, 6)}
    for entry in entries:
        shard, name = entry.split(os.sep)
        digest = name.rsplit("-", 1)[1].removesuffix(".json")
        assert len(digest) == 32 and shard == digest[:2]
    assert (tmp_path / ".stamp-key").is_file()  # the key stays at the top


def test_old_flat_entry_is_still_found_and_moved_into_its_shard(tmp_path, solves):
    cert = get_certificate(*K, 6, cache=CertificateCache(tmp_path))
    sharded = CertificateCache(tmp_path).path(*K, 6)
    flat = tmp_path / sharded.name
    os.replace(sharded, flat)  # where the layout before shards kept it
    os.rmdir(sharded.parent)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_certificate(*K, 6, cache=CertificateCache(tmp_path), solve=False) == cert
    assert len(solves) == 1 and sharded.is_file() and not flat.exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_certificate(*K, 6, cache=CertificateCache(tmp_path), solve=False) == cert


def test_size_limit_evicts_the_least_recently_used_entries_only(tmp_path):
    now = time.time()
    old = now - 10**6  # older than every entry: kept all the same, being no entries
    keep = {
        "notes.txt": b"mine",
        "keep.json": b"{}",  # a JSON file at the top not named like an old entry
        os.path.join("zz", "d8-lp-0123.json"): b"x" * 5000,  # not a shard: two hex digits only
        os.path.join("0A", "d8-lp-0123.json"): b"x" * 5000,  # nor upper case
        os.path.join("ab", ".d8-lp-0123.json.tmp"): b"x" * 5000,  # someone's temporary
        os.path.join("ab", "readme.txt"): b"x" * 5000,
    }
    for name, content in keep.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_bytes(content)
        os.utime(tmp_path / name, (old, old))
    legacy = fake_entry(tmp_path, 8, "legacy", 1000, now - 5000, flat=True)  # the oldest entry
    entries = [fake_entry(tmp_path, 8, f"entry {i}", 1000, now - 1000 + i) for i in range(20)]
    # A hit touches its entry: the oldest of these is then the most recently used.
    cert = get_certificate(*K, 6, cache=CertificateCache(tmp_path))
    hit = CertificateCache(tmp_path).path(*K, 6)
    os.utime(hit, (now - 2000, now - 2000))
    assert CertificateCache(tmp_path).get(*K, 6) == cert and os.stat(hit).st_mtime > now - 10
    size = os.path.getsize(hit)

    cache = CertificateCache(tmp_path, max_bytes=15_000)
    new = get_certificate(-0.1, 0.3, 6, cache=cache)  # a write that takes it over the limit
    added = os.path.getsize(cache.path(*K[:1], 0.3, 6))
    # Independently: the entries oldest first are legacy, entries[0..19], the hit, the new one;
    # remove from the front until at most 90% of the limit is left.
    order = [legacy, *entries, hit, cache.path(-0.1, 0.3, 6)]
    sizes = [1000] * 21 + [size, added]
    k, total = 0, sum(sizes)
    while total > 13_500:
        total -= sizes[k]
        k += 1
    survivors = {str(p.relative_to(tmp_path)) for p in order[k:]}
    assert set(_files(tmp_path)) == set(keep) | {".stamp-key"} | survivors
    assert all((tmp_path / name).read_bytes() == content for name, content in keep.items())
    assert sum(_files(tmp_path)[p] for p in survivors) <= 13_500 and 1 <= k <= 21  # the hit and the new one stay
    assert cache.stats()["evicted"] == k and cache.get(-0.1, 0.3, 6) == new


def test_the_size_is_rescanned_only_every_so_many_writes(tmp_path, monkeypatch):
    import momrisk_jax._cache as cache_module

    scans = []
    real = CertificateCache.entries
    monkeypatch.setattr(CertificateCache, "entries", lambda self: scans.append(1) or real(self))
    monkeypatch.setattr(cache_module, "_SCAN_EVERY", 3)
    cert = get_certificate(*K, 5, cache=False)
    cache = CertificateCache(tmp_path)
    for _ in range(10):
        cache.put(cert, verified=True)
    assert len(scans) == 4  # the first write (no estimate yet), then every third
    # Past the limit, every write scans (and evicts).
    small = CertificateCache(tmp_path / "small", max_bytes=1)
    for _ in range(3):
        small.put(cert, verified=True)
    assert len(scans) == 7 and not list((tmp_path / "small").glob("??/*.json"))


def test_size_limit_from_the_argument_or_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("MOMRISK_CACHE_MAX_BYTES", raising=False)
    assert CertificateCache(tmp_path).max_bytes == 2 * 1024**3
    assert CertificateCache(tmp_path, max_bytes=1000).max_bytes == 1000
    for text, value in [("12345", 12345), ("500M", 500 * 2**20), ("2G", 2 * 2**30), ("2GiB", 2 * 2**30), ("1e6", 10**6)]:
        monkeypatch.setenv("MOMRISK_CACHE_MAX_BYTES", text)
        assert CertificateCache(tmp_path).max_bytes == value
    assert CertificateCache(tmp_path, max_bytes=7).max_bytes == 7  # the argument wins
    for bad in ("0", "-5", "lots", "1.5", "2X"):
        monkeypatch.setenv("MOMRISK_CACHE_MAX_BYTES", bad)
        with pytest.raises(MomriskError, match="MOMRISK_CACHE_MAX_BYTES"):
            CertificateCache(tmp_path)
    monkeypatch.delenv("MOMRISK_CACHE_MAX_BYTES")
    for bad in (0, -1, 1.5, True, "2G"):
        with pytest.raises(MomriskError, match="max_bytes"):
            CertificateCache(tmp_path, max_bytes=bad)


def test_counters_of_this_process_and_of_every_process(tmp_path, solves):
    import momrisk_jax._cache as cache_module

    cache = CertificateCache(tmp_path)
    get_certificate(*K, 6, cache=cache)  # a miss, solved and written
    get_certificate(*K, 6, cache=cache)  # a stamped hit
    (tmp_path / ".stamp-key").unlink()
    get_certificate(*K, 6, cache=CertificateCache(tmp_path))  # no key: a hit verified in full
    _truncate(cache.path(*K, 6))
    with pytest.warns(CertificateCacheWarning, match="re-solved"):
        get_certificate(*K, 6, cache=CertificateCache(tmp_path))  # rejected: a miss, solved again
    expected = {"pack_hits": 0, "hits": 2, "misses": 2, "reverified": 1, "rejected": 1, "writes": 2, "evicted": 0}
    assert cache.stats() == expected and CertificateCache(tmp_path).stats() == expected
    assert cache.stored_stats() is None and len(solves) == 2
    cache_module._state_of(tmp_path).flush()
    cache_module._state_of(tmp_path).flush()  # nothing new: nothing added
    assert json.loads((tmp_path / "stats.json").read_text()) == expected
    # Another process adds its own counts when it exits.
    code = "import sys, momrisk_jax as m; m.advanced.get_certificate(-0.1, 0.2, 6, cache=m.CertificateCache(sys.argv[1]), solve=False)"
    env = {**os.environ, "PYTHONPATH": ROOT}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert cache.stored_stats() == {**expected, "hits": 3}  # a stamped hit (under the key the repair made)
    assert cache.stats() == expected  # this process's own


def _write_many(args):
    directory, payloads, max_bytes = args
    cache = CertificateCache(directory, max_bytes=max_bytes)
    for _ in range(5):
        for payload in payloads:
            cache.put(Certificate.from_json(payload))
            cache.get(payload["lower"], payload["upper"], payload["degree"])
    return True


def test_processes_writing_into_a_bounded_cache_leave_only_valid_entries(tmp_path):
    payloads = [get_certificate(-0.1, 0.2 + 0.05 * i, 4, cache=False).to_json() for i in range(6)]
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        assert all(pool.map_async(_write_many, [(str(tmp_path), payloads, 2500)] * 2).get(timeout=300))
    files = _files(tmp_path)
    entries = [p for p in files if p not in (".stamp-key", "stats.json")]
    assert entries and all(p.endswith(".json") and os.sep in p for p in entries)  # no temporary, nothing flat
    cache = CertificateCache(tmp_path)
    for p in entries:
        cert = load_certificate(tmp_path / p)  # verified in full
        assert cache.path(cert.lower, cert.upper, cert.degree) == tmp_path / p
