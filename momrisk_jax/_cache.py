"""The certificate cache: a directory of verified certificate files keyed by request.

The cache does not solve anything itself: `get_certificate` takes the solver as
a function (by default `momrisk_jax.offline.fit_certificate`, imported only on a
miss, so a warm cache runs without cvxpy).
"""

from __future__ import annotations

import atexit
import hashlib
import hmac
import json
import math
import os
import re
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

try:
    import fcntl
except ImportError:  # not POSIX: no stats.json (the counters stay per process)
    fcntl = None

from ._certificate import (
    CONVERGED,
    FORMULATION_VERSION,
    Certificate,
    _decode,
    _encode,
    _stamp,
    _write_atomically,
    canonical_reference,
    check_reference,
    check_request,
    reference_digest,
    verify,
)
from ._errors import CertificateCacheWarning, MomriskError, SolverError
from ._pack import certificate_key, find_many_in_packs, pack_directories


def _default_cache_directory() -> Path:
    if os.environ.get("MOMRISK_CACHE_DIR"):
        return Path(os.environ["MOMRISK_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "momrisk-jax" / "certificates"


# Directories already warned about being unwritable, so each is reported once a process.
_UNWRITABLE: set[str] = set()


class CertificateCache:
    r"""A directory of certificate files keyed by interval, degree and formulation.

    The key is the text `"{l.hex()}|{u.hex()}|{d}|{FORMULATION_VERSION}|{formulation}"`,
    and for a fitted member `"|reference={reference_digest(m)}"` after it; the file
    name is `d{d}-{formulation}-` and the first 32 hex digits of its sha256, in the
    shard directory named by the first two of them (`<dir>/3f/d8-lp-3f....json`: 256
    shards, so no directory holds thousands of files). An entry of the old flat layout
    (`<dir>/d8-lp-3f....json`) is still found, and moved into its shard when read. The
    interval ends are exact (`float.hex`: the same float64 on any machine is the
    same key; they cannot be rounded, since a certificate for a wider or a narrower
    $K$ is no certificate for $K$ on one side or the other). The reference enters in
    canonical form (`canonical_reference`: 34 significant bits, about 10 digits, noise below
    $10^{-13} m_0$ as 0), which is also what the member is solved for and records,
    so moments that differ only in their last bits (another XLA or BLAS build) hit.

    Entries are written atomically, each with a stamp (`_certificate._stamp`: an HMAC
    of its content under a random key kept in the directory, `.stamp-key`, made on the
    first write) put on after it was verified. A read whose stamp matches skips the
    exact re-check; any other read re-verifies in full, and an entry that fails
    (truncated, edited, for another key, or not converged) is reported with a
    `CertificateCacheWarning` and treated as a miss. A cache that cannot be written is
    reported once and otherwise ignored.

    The entries are kept under `max_bytes`: a read touches its entry's mtime, and a
    write that takes the directory over the limit removes the least recently used
    entries (oldest mtime first) down to 90% of it. The size is a running estimate
    (this process's writes), re-scanned every 256 writes or once it passes the
    limit, so several processes may overshoot it by a few hundred entries each. Only
    entries are ever removed (`entries`): never the stamp key, `stats.json`, or any
    other file. `stats()` counts this process's hits, misses, re-verified reads and
    rejected entries; `stats.json` adds up those of every process (`stored_stats`).
    """

    def __init__(
        self,
        directory: str | os.PathLike | None = None,
        *,
        max_bytes: int | None = None,
        read_only: Sequence[str | os.PathLike] | None = None,
    ):
        """**Arguments:**

        - `directory`: where the files live. Default: `$MOMRISK_CACHE_DIR`, else
          `$XDG_CACHE_HOME/momrisk-jax/certificates`, else
          `~/.cache/momrisk-jax/certificates`.
        - `max_bytes`: the size limit of the entries. Default: `$MOMRISK_CACHE_MAX_BYTES`
          (bytes, or with a binary suffix: `500M`, `2G`), else 2 GiB.
        - `read_only`: directories of certificate packs (`_pack`), searched in order
          before `directory` and never written. Default `pack_directories()`: the
          package's shipped pack, then `$MOMRISK_CERTIFICATE_PATH`; `()` for none.
        """
        self.directory = Path(directory) if directory is not None else _default_cache_directory()
        self.max_bytes = _default_max_bytes() if max_bytes is None else _check_max_bytes(max_bytes, "max_bytes")
        self.read_only = pack_directories() if read_only is None else tuple(Path(p) for p in read_only)
        self.ledger = _PackLedger(self)
        self._key: bytes | None = None

    def _stamp_key(self, create: bool = False) -> bytes | None:
        """The directory's stamp key (32 random bytes), made if `create`; `None` if there is none to use."""
        if self._key is not None:
            return self._key
        path = self.directory / _KEY_NAME
        if create and not path.exists():
            try:
                fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=f"{_KEY_NAME}.", suffix=".tmp")
                try:
                    with os.fdopen(fd, "wb") as f:
                        f.write(os.urandom(_KEY_BYTES))
                        f.flush()
                        os.fsync(f.fileno())
                    os.link(tmp, path)  # never replaces a key another process made first
                except FileExistsError:
                    pass
                finally:
                    os.unlink(tmp)
            except OSError:
                return None
        try:
            key = path.read_bytes()
        except OSError:
            return None
        if len(key) != _KEY_BYTES:  # damaged: no stamp is trusted, every read verifies
            return None
        self._key = key
        return key

    def __repr__(self) -> str:
        return f"CertificateCache({str(self.directory)!r}, max_bytes={self.max_bytes}, read_only={[str(p) for p in self.read_only]!r})"

    @property
    def _state(self) -> "_DirectoryState":
        """This directory's bookkeeping in this process (shared by every `CertificateCache` of it)."""
        cached = self.__dict__.get("_directory_state")
        if cached is None or cached[0] is not self.directory:
            cached = self.__dict__["_directory_state"] = (self.directory, _state_of(self.directory))
        return cached[1]

    def stats(self) -> dict[str, int]:
        """This process's counts for this directory (every `CertificateCache` of it together).

        `pack_hits` (certificates served from a read-only pack), `hits` (entries served), `misses` (no usable entry), `reverified` (hits whose
        stamp did not match, so verified in full), `rejected` (entries refused: damaged,
        for another key, not converged; each also a miss), `writes`, `evicted` (entries
        this process removed to keep the size limit).
        """
        state = self._state
        with state.lock:
            return dict(state.totals)

    def stored_stats(self) -> dict[str, int] | None:
        """The counts of every process that used this directory, as kept in its `stats.json`
        (this process's flushed at most every `_STATS_EVERY` operations and at exit), or
        `None` when there is none."""
        return _read_stats(self.directory / _STATS_NAME)

    def entries(self) -> Iterator[tuple[Path, os.stat_result]]:
        """Every entry file with its `stat`: `*.json` in the shard directories (two hex
        digits), and entries of the old flat layout (`d{d}-*.json` at the top). Nothing
        else (the stamp key, `stats.json`, temporaries, files of the user's) is an entry."""
        try:
            top = list(os.scandir(self.directory))
        except OSError:
            return
        for item in top:
            try:
                if _SHARD.fullmatch(item.name) and item.is_dir(follow_symlinks=False):
                    for inner in os.scandir(item.path):
                        if _is_entry_name(inner.name, sharded=True) and inner.is_file(follow_symlinks=False):
                            yield Path(inner.path), inner.stat(follow_symlinks=False)
                elif _is_entry_name(item.name, sharded=False) and item.is_file(follow_symlinks=False):
                    yield Path(item.path), item.stat(follow_symlinks=False)
            except OSError:  # removed meanwhile (another process pruning): not there
                continue

    def prune(
        self,
        *,
        max_bytes: int | None = None,
        older_than: float | None = None,
        everything: bool = False,
        dry_run: bool = False,
    ) -> tuple[list[tuple[Path, int]], list[tuple[Path, int]]]:
        """Remove entries: all of them (`everything`), those last used (written or read)
        more than `older_than` seconds ago, or the least recently used down to
        `max_bytes` (by default this cache's `max_bytes`). Only entries (`entries`) are
        ever removed. With `dry_run` nothing is.

        **Returns:** `(removed, kept)`, each a list of `(path, bytes)`, oldest first.
        """
        found = sorted(self.entries(), key=lambda e: (e[1].st_mtime, str(e[0])))
        if everything:
            cut = len(found)
        elif older_than is not None:
            now = time.time()
            cut = sum(1 for _, st in found if now - st.st_mtime > older_than)
        else:
            limit = self.max_bytes if max_bytes is None else _check_max_bytes(max_bytes, "max_bytes")
            total = sum(st.st_size for _, st in found)
            cut = 0
            while cut < len(found) and total > limit:
                total -= found[cut][1].st_size
                cut += 1
        removed = [(p, st.st_size) for p, st in found[:cut]]
        kept = [(p, st.st_size) for p, st in found[cut:]]
        if not dry_run:
            gone = 0
            for p, _ in removed:
                try:
                    p.unlink()
                    gone += 1
                except FileNotFoundError:
                    pass  # another process removed it first
                except OSError as e:
                    raise MomriskError(f"cannot remove cache entry '{p}': {e.strerror or e}") from None
            state = self._state
            with state.lock:
                state.add("evicted", gone)
                state.estimate = sum(size for _, size in kept)
                state.writes_since_scan = 0
        return removed, kept

    def _account_write(self, size: int) -> None:
        """Count a write of `size` bytes; re-scan now and then (or past the limit) and evict the least recently used to 90%."""
        state = self._state
        with state.lock:
            state.add("writes")
            if state.estimate is not None:
                state.estimate += size
            state.writes_since_scan += 1
            due = (
                state.estimate is None
                or state.estimate > self.max_bytes
                or state.writes_since_scan >= _SCAN_EVERY
            )
        if not due:
            return
        found = list(self.entries())
        total = sum(st.st_size for _, st in found)
        evicted = 0
        if total > self.max_bytes:
            target = int(self.max_bytes * _EVICT_TO)
            for p, st in sorted(found, key=lambda e: e[1].st_mtime):
                if total <= target:
                    break
                try:
                    p.unlink()
                    evicted += 1
                except FileNotFoundError:
                    pass  # another process evicted it first
                except OSError:
                    continue
                total -= st.st_size
        with state.lock:
            state.add("evicted", evicted)
            state.estimate = total
            state.writes_since_scan = 0

    def path(self, lower: float, upper: float, degree: int, formulation: str = "lp", reference=None) -> Path:
        """The file that holds (or would hold) the certificate for this key (`reference`: see `get_certificate`)."""
        lo, hi, d, form = check_request(lower, upper, degree, formulation)
        digest = hashlib.sha256(certificate_key(lo, hi, d, form, reference).encode()).hexdigest()[:32]
        return self.directory / digest[:2] / f"d{d}-{form}-{digest}.json"

    def _flat_path(self, sharded: Path) -> Path:
        """Where the entry at `sharded` lived in the old flat layout (no shard directory)."""
        return self.directory / sharded.name

    def _find(self, path: Path) -> Path | None:
        """The entry file for the sharded `path`: it, else the old flat layout's, moved into
        its shard (atomically; left where it is if that fails); `None` if neither exists."""
        if path.exists():
            return path
        flat = self._flat_path(path)
        if not flat.is_file():
            return None
        try:
            path.parent.mkdir(exist_ok=True)
            os.replace(flat, path)  # same file system: atomic; a reader sees one or the other
            return path
        except FileNotFoundError:  # moved or evicted by another process meanwhile
            return path if path.exists() else None
        except OSError:  # e.g. read-only: read it where it is
            return flat

    def get(
        self, lower: float, upper: float, degree: int, formulation: str = "lp", reference=None
    ) -> Certificate | None:
        """The certificate for this key from a read-only pack, else the cached one (re-verified), or `None` on a miss.

        An entry that is unreadable or fails verification, that holds a certificate
        for another key, or one whose solve did not converge, warns that it will be
        re-solved and is a miss.
        """
        lo, hi, d, form = check_request(lower, upper, degree, formulation)
        ref = None if reference is None else canonical_reference(check_reference(reference, d))
        state = self._state
        if self.read_only:
            (cert,) = find_many_in_packs(self.read_only, [(lo, hi, d, ref)], form, ledger=self.ledger)
            if cert is not None and cert.status in CONVERGED:
                state.count("pack_hits")
                return cert
        path = self._find(self.path(lo, hi, d, form, ref))
        if path is None:
            state.count("misses")
            return None
        key = self._stamp_key()
        try:
            text = path.read_text(encoding="utf-8")
            stamped = key is not None and _stamp_matches(text, key)
            cert = _decode_at(path, text, key)
        except FileNotFoundError:  # evicted by another process between finding and reading it
            state.count("misses")
            return None
        except (MomriskError, OSError, UnicodeDecodeError) as e:
            state.count("misses", "rejected")
            reason = e if isinstance(e, MomriskError) else f"cannot read certificate file '{path}': {e}"
            warnings.warn(f"ignoring cache entry: {reason}; it will be re-solved", CertificateCacheWarning, stacklevel=2)
            return None
        found = (cert.lower, cert.upper, cert.degree, cert.formulation, cert.versions.get("formulation"))
        same_reference = _same_reference(cert, ref)
        if found != (lo, hi, d, form, FORMULATION_VERSION) or not same_reference:
            warnings.warn(
                f"ignoring cache entry '{path}': it holds lower={cert.lower!r}, upper={cert.upper!r}, "
                f"degree={cert.degree}, formulation={cert.formulation!r} (version "
                f"{cert.versions.get('formulation')!r}){'' if same_reference else ', another reference'}, "
                "not the requested key; it will be re-solved",
                CertificateCacheWarning,
                stacklevel=2,
            )
            state.count("misses", "rejected")
            return None
        if cert.status not in CONVERGED:
            warnings.warn(
                f"ignoring cache entry '{path}': its solve did not converge (status {cert.status!r}); it will be re-solved",
                CertificateCacheWarning,
                stacklevel=2,
            )
            state.count("misses", "rejected")
            return None
        try:
            os.utime(path)  # the mtime is its last use: eviction removes the least recently used
        except OSError:
            pass
        if stamped:
            state.count("hits")
        else:
            state.count("hits", "reverified")
        return cert

    def put(self, cert: Certificate, *, verified: bool = False) -> None:
        """Store a certificate (verified first, unless the caller just did: `verified`); an unwritable cache only warns, once.

        A certificate whose solve did not converge (`status` not in `CONVERGED`) is
        refused with `MomriskError`: the cache holds fits, not fallbacks.
        """
        if cert.status not in CONVERGED:
            raise MomriskError(
                f"refusing to cache a certificate whose solve did not converge (status {cert.status!r}): "
                f"{_describe(cert.lower, cert.upper, cert.degree, cert.formulation, cert.reference)}"
            )
        path = self.path(cert.lower, cert.upper, cert.degree, cert.formulation, cert.reference)
        if not verified:
            verify(cert)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            path.parent.mkdir(exist_ok=True)
            text = _encode(cert, verified=True, stamp_key=self._stamp_key(create=True))
            # Unlike `save_certificate`, this replaces whatever is there: a name made
            # of the key's hash in the cache's own directory is the cache's file, and
            # a damaged entry must be repaired, not warned about forever.
            _write_atomically(path, text)
            self._account_write(len(text.encode()))
        except OSError as e:
            where = str(self.directory)
            if where not in _UNWRITABLE:
                _UNWRITABLE.add(where)
                warnings.warn(
                    f"cannot write the certificate cache '{where}' ({e}); carrying on without caching "
                    "(set MOMRISK_CACHE_DIR to a writable directory)",
                    CertificateCacheWarning,
                    stacklevel=2,
                )


class _PackLedger:
    """Which rows of each pack this cache's machine has verified: `<dir>/packs/<sha256>.json`.

    The file holds a bitmap of the rows and an HMAC of (the pack's sha256, the bitmap)
    under the cache's stamp key, so it attests only what this cache itself checked; a
    file that does not match is ignored (every row is verified again). Like a cache
    entry's stamp, it saves the exact re-check on later reads, never the first one.
    """

    def __init__(self, cache: "CertificateCache"):
        self.cache = cache

    def _path(self, pack) -> Path:
        return self.cache.directory / "packs" / f"{pack.digest}.json"

    def _mac(self, key: bytes, pack, bitmap: str) -> str:
        return _stamp(key, hashlib.sha256(f"pack|{pack.digest}|{len(pack)}|{bitmap}".encode()).hexdigest())

    def trusted(self, pack) -> frozenset[int]:
        key = self.cache._stamp_key()
        if key is None:
            return frozenset()
        try:
            data = json.loads(self._path(pack).read_text(encoding="utf-8"))
            bitmap, mac = data["rows"], data["stamp"]
            if not (isinstance(bitmap, str) and isinstance(mac, str) and hmac.compare_digest(mac, self._mac(key, pack, bitmap))):
                return frozenset()
            bits = np.unpackbits(np.frombuffer(bytes.fromhex(bitmap), dtype=np.uint8))[: len(pack)]
        except (OSError, ValueError, KeyError, TypeError):
            return frozenset()
        return frozenset(np.flatnonzero(bits).tolist())

    def record(self, pack, rows) -> None:
        try:
            self.cache.directory.mkdir(parents=True, exist_ok=True)
        except OSError:
            return
        key = self.cache._stamp_key(create=True)
        if key is None:
            return
        bits = np.zeros(len(pack), dtype=bool)
        bits[sorted(self.trusted(pack) | set(rows))] = True
        bitmap = np.packbits(bits).tobytes().hex()
        try:
            self._path(pack).parent.mkdir(parents=True, exist_ok=True)
            _write_atomically(self._path(pack), json.dumps({"rows": bitmap, "stamp": self._mac(key, pack, bitmap)}) + "\n")
        except OSError:
            pass  # an unwritable cache: verified again next time


_KEY_NAME = ".stamp-key"
_KEY_BYTES = 32
_STATS_NAME = "stats.json"
_DEFAULT_MAX_BYTES = 2 * 1024**3
# A write re-scans the directory's size at most every _SCAN_EVERY writes (or once its
# running estimate passes the limit); eviction then goes down to _EVICT_TO of the limit.
_SCAN_EVERY = 256
_EVICT_TO = 0.9
# This process's counts are added to stats.json at most every _STATS_EVERY operations, and at exit.
_STATS_EVERY = 256
_COUNTERS = ("pack_hits", "hits", "misses", "reverified", "rejected", "writes", "evicted")
_SHARD = re.compile(r"[0-9a-f]{2}")
_FLAT_ENTRY = re.compile(r"d[0-9]+-.+\.json")
_SIZE = re.compile(r"([0-9]+(?:\.[0-9]*)?(?:e[0-9]+)?)\s*(?:([kmgt])(?:i?b)?)?", re.IGNORECASE)
# The top-level fields an entry's text ends and starts with (`_encode`), read for the counters.
_SHA256 = re.compile(r'"sha256": "([0-9a-f]{64})"')
_VERIFIED = re.compile(r'"verified": "([0-9a-f]{64})"\}\s*$')


def _is_entry_name(name: str, *, sharded: bool) -> bool:
    if name.startswith(".") or not name.endswith(".json"):
        return False
    return sharded or _FLAT_ENTRY.fullmatch(name) is not None


def parse_size(text: str, name: str) -> int:
    """A byte count such as `2147483648`, `2e9`, `500M`, `2G` or `2GiB` (the suffixes binary: 1024)."""
    match = _SIZE.fullmatch(str(text).strip())
    value = math.nan
    if match:
        value = float(match.group(1)) * 1024 ** (" kmgt".index(match.group(2).lower()) if match.group(2) else 0)
    if not (math.isfinite(value) and value >= 1 and value.is_integer()):
        raise MomriskError(f"{name} must be a whole number of bytes >= 1 such as 2147483648, 500M or 2G, got {text!r}")
    return int(value)


def _check_max_bytes(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise MomriskError(f"{name} must be an integer number of bytes >= 1, got {value!r}")
    return int(value)


def _default_max_bytes() -> int:
    text = os.environ.get("MOMRISK_CACHE_MAX_BYTES", "").strip()
    return parse_size(text, "MOMRISK_CACHE_MAX_BYTES") if text else _DEFAULT_MAX_BYTES


def _stamp_matches(text: str, key: bytes) -> bool:
    """Whether an entry's text carries this key's stamp of its recorded sha256 (`_decode` then skips `verify`; for the counters)."""
    digest, stamp = _SHA256.search(text[:200]), _VERIFIED.search(text[-200:])
    return bool(digest and stamp) and stamp.group(1) == _stamp(key, digest.group(1))


def _decode_at(path: Path, text: str, key: bytes) -> Certificate:
    """`load_certificate` of text already read."""
    try:
        return _decode(text, key)
    except MomriskError as e:
        raise MomriskError(f"certificate file '{path}': {e}") from None


@dataclass
class _DirectoryState:
    """One process's bookkeeping for one cache directory: counters and the running size estimate."""

    directory: Path
    lock: threading.Lock = field(default_factory=threading.Lock)
    totals: dict[str, int] = field(default_factory=lambda: dict.fromkeys(_COUNTERS, 0))
    pending: dict[str, int] = field(default_factory=lambda: dict.fromkeys(_COUNTERS, 0))
    operations: int = 0
    estimate: int | None = None  # bytes of the entries, as of the last scan plus this process's writes since
    writes_since_scan: int = 0

    def add(self, name: str, n: int = 1) -> None:
        """Count (the lock held)."""
        self.totals[name] += n
        self.pending[name] += n
        self.operations += n

    def count(self, *names: str) -> None:
        with self.lock:
            for name in names:
                self.add(name)
            due = self.operations >= _STATS_EVERY
        if due:
            self.flush()

    def flush(self) -> None:
        """Add the counts not yet stored to `stats.json` (under a lock file); never raises."""
        with self.lock:
            delta, self.pending = self.pending, dict.fromkeys(_COUNTERS, 0)
            self.operations = 0
        if fcntl is None or not any(delta.values()) or not self.directory.is_dir():
            return
        # Rewritten in place under an exclusive lock (readers take a shared one), with no
        # temporary file that a process killed at exit could leave behind; a file left
        # damaged that way reads as no counts, and counting starts again.
        try:
            fd = os.open(self.directory / _STATS_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            return
        try:
            with os.fdopen(fd, "r+", encoding="utf-8") as f:
                fcntl.flock(f, fcntl.LOCK_EX)
                stored = _parse_stats(f.read()) or dict.fromkeys(_COUNTERS, 0)
                f.seek(0)
                f.truncate()
                f.write(json.dumps({k: stored[k] + delta[k] for k in _COUNTERS}, sort_keys=True) + "\n")
        except (OSError, ValueError):
            pass


def _read_stats(path: Path) -> dict[str, int] | None:
    """The counters in a `stats.json`; `None` if there is none or it is unreadable."""
    if fcntl is None:
        return None
    try:
        with open(path, encoding="utf-8") as f:
            fcntl.flock(f, fcntl.LOCK_SH)
            return _parse_stats(f.read())
    except (OSError, ValueError):
        return None


def _parse_stats(text: str) -> dict[str, int] | None:
    try:
        data = json.loads(text)
    except ValueError:
        return None
    if not isinstance(data, dict):
        return None
    return {k: v if isinstance(v, int) and not isinstance(v, bool) and v >= 0 else 0 for k in _COUNTERS for v in [data.get(k, 0)]}


_STATES: dict[str, _DirectoryState] = {}
_STATES_LOCK = threading.Lock()


def _state_of(directory: Path) -> _DirectoryState:
    where = os.path.abspath(directory)
    with _STATES_LOCK:
        state = _STATES.get(where)
        if state is None:
            state = _STATES[where] = _DirectoryState(Path(where))
        return state


def _flush_all() -> None:
    for state in list(_STATES.values()):
        state.flush()


def _forget_after_fork() -> None:
    # A forked child starts its own counts: the parent's unstored ones are the parent's to store.
    global _STATES_LOCK
    _STATES_LOCK = threading.Lock()
    for state in _STATES.values():
        state.lock = threading.Lock()
        state.totals = dict.fromkeys(_COUNTERS, 0)
        state.pending = dict.fromkeys(_COUNTERS, 0)
        state.operations = 0


atexit.register(_flush_all)
os.register_at_fork(after_in_child=_forget_after_fork)


def _same_reference(cert: Certificate, ref: np.ndarray | None) -> bool:
    """Whether `cert` is the member for the canonical reference `ref` (`None`: the paper's)."""
    if cert.reference is None or ref is None:
        return cert.reference is None and ref is None
    return np.array_equal(canonical_reference(cert.reference), ref)


def _describe(lower: float, upper: float, degree: int, formulation: str, reference) -> str:
    """The key of a certificate, for messages: interval, degree, formulation and reference digest."""
    ref = "the paper's objective" if reference is None else f"reference sha256 {reference_digest(reference)}"
    return f"lower={lower!r}, upper={upper!r}, degree={degree}, formulation={formulation!r}, {ref}"


def _resolve_cache(cache: Any) -> CertificateCache | None:
    if cache is None:
        return CertificateCache()
    if cache is False:
        return None
    if isinstance(cache, CertificateCache):
        return cache
    raise MomriskError(f"cache must be None (the default cache), False (no cache) or a CertificateCache, got {cache!r}")


def default_solver(
    lower: float, upper: float, degree: int, formulation: str, reference: np.ndarray | None = None
) -> Certificate:
    """`momrisk_jax.offline.fit_certificate`, imported here so only a cache miss needs cvxpy."""
    try:
        from .offline import fit_certificate
    except ImportError as e:
        missing = e.name or str(e)
        raise MomriskError(
            f"no cached certificate for lower={lower!r}, upper={upper!r}, degree={degree}, and solving one needs "
            f"the offline extra ({missing} is missing): pip install 'momrisk-jax[offline]'"
        ) from e
    if reference is None:
        return fit_certificate(lower, upper, degree, formulation=formulation)
    return fit_certificate(lower, upper, degree, formulation=formulation, reference=reference)


Solver = Callable[..., Certificate]


def get_certificate(
    lower: float,
    upper: float,
    degree: int,
    *,
    formulation: str = "lp",
    cache: CertificateCache | None | bool = None,
    solve: bool | Solver = True,
    reference=None,
    on_failure: str = "raise",
) -> Certificate:
    r"""The certificate for $K = [l, u]$ and degree $d$: from the cache, else solved.

    **Arguments:**

    - `lower`, `upper`: $K = [l, u]$ with $-1 \le l \le u \le 1$ (scaled coordinates).
    - `degree`: $1 \le d \le$ `MAX_DEGREE`.
    - `formulation`: `"lp"` (default; any degree) or `"sos"` (the paper's SDP; small
      degrees, for cross-checks).
    - `cache`: `None` for the default `CertificateCache()`, a `CertificateCache`, or
      `False` to neither read nor write one.
    - `solve`: what to do on a miss. `True`: solve with `default_solver` (needs
      ``pip install 'momrisk-jax[offline]'``); a function
      `(lower, upper, degree, formulation, reference) -> Certificate`: solve with it;
      `False`: raise `MomriskError`. A solved certificate is verified (once) before it is cached.
    - `reference`: `None` for the paper's certificate, or the Chebyshev moments
      $E_\mu[T_k]$, $k = 0..d$, of a reference measure: the certificate minimising
      $E_\mu[p]$ for their canonical form (`canonical_reference`; an atlas member),
      cached under a key that includes its digest (see `CertificateCache`).
    - `on_failure`: what to do when the solve did not converge (its `status` is not in
      `CONVERGED`, e.g. `"best_iterate"`: an LP failed and the best polynomial so far,
      at worst $p = 1$, was kept). `"raise"` (default): `SolverError` naming the key
      (interval, degree, reference digest) and the status. `"warn"`: a
      `CertificateCacheWarning`, and that still valid (verified) fallback is returned;
      either way it is never cached.

    **Returns:** a verified `Certificate`.
    """
    if on_failure not in ("raise", "warn"):
        raise MomriskError(f"on_failure must be 'raise' or 'warn', got {on_failure!r}")
    lo, hi, d, form = check_request(lower, upper, degree, formulation)
    ref = None if reference is None else canonical_reference(check_reference(reference, d))
    store = _resolve_cache(cache)
    if store is not None:
        cert = store.get(lo, hi, d, form, ref)
        if cert is not None:
            return cert
    if solve is False:
        raise MomriskError(
            f"no cached certificate for lower={lo!r}, upper={hi!r}, degree={d}, formulation={form!r}"
            f"{'' if ref is None else ', this reference'}; "
            "pass solve=True to solve it (needs pip install 'momrisk-jax[offline]')"
        )
    solver = default_solver if solve is True else solve
    if not callable(solver):
        raise MomriskError(f"solve must be True, False or a function (lower, upper, degree, formulation), got {solve!r}")
    cert = solver(lo, hi, d, form) if ref is None else solver(lo, hi, d, form, ref)
    if not isinstance(cert, Certificate):
        raise MomriskError(f"solve: the solver returned {type(cert).__name__}, not a Certificate")
    # Whatever solved it (a solver patched in included), the answer is checked here, once:
    # the entry's stamp then records this check.
    verify(cert)
    if (cert.lower, cert.upper, cert.degree) != (lo, hi, d) or not _same_reference(cert, ref):
        raise MomriskError(
            f"solve: the solver returned a certificate for lower={cert.lower!r}, upper={cert.upper!r}, "
            f"degree={cert.degree}, not the one requested"
        )
    if cert.status not in CONVERGED:
        message = (
            f"the {cert.solver} fit of the certificate for {_describe(lo, hi, d, form, ref)} did not converge "
            f"(status {cert.status!r}); not cached"
        )
        if on_failure == "raise":
            raise SolverError(message + "; pass on_failure='warn' to use its valid but unfitted fallback")
        warnings.warn(message + "; using its valid but unfitted fallback", CertificateCacheWarning, stacklevel=2)
        return cert
    if store is not None:
        store.put(cert, verified=True)
    return cert
