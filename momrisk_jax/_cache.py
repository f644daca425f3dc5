"""The certificate cache: a directory of verified certificate files keyed by request.

The cache does not solve anything itself: `get_certificate` takes the solver as
a function (by default `momrisk_jax.offline.fit_certificate`, imported only on a
miss, so a warm cache runs without cvxpy).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ._certificate import (
    CONVERGED,
    FORMULATION_VERSION,
    Certificate,
    _encode,
    _write_atomically,
    canonical_reference,
    check_reference,
    check_request,
    load_certificate,
    reference_digest,
    verify,
)
from ._errors import MomriskError, SolverError


class CertificateCacheWarning(UserWarning):
    """A cache entry was unusable (it is re-solved) or the cache could not be written."""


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
    name is `d{d}-{formulation}-` and the first 32 hex digits of its sha256. The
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
    """

    def __init__(self, directory: str | os.PathLike | None = None):
        """**Arguments:**

        - `directory`: where the files live. Default: `$MOMRISK_CACHE_DIR`, else
          `$XDG_CACHE_HOME/momrisk-jax/certificates`, else
          `~/.cache/momrisk-jax/certificates`.
        """
        self.directory = Path(directory) if directory is not None else _default_cache_directory()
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
        return f"CertificateCache({str(self.directory)!r})"

    def path(self, lower: float, upper: float, degree: int, formulation: str = "lp", reference=None) -> Path:
        """The file that holds (or would hold) the certificate for this key (`reference`: see `get_certificate`)."""
        lo, hi, d, form = check_request(lower, upper, degree, formulation)
        key = f"{lo.hex()}|{hi.hex()}|{d}|{FORMULATION_VERSION}|{form}"
        if reference is not None:
            key += f"|reference={reference_digest(check_reference(reference, d))}"
        digest = hashlib.sha256(key.encode()).hexdigest()[:32]
        return self.directory / f"d{d}-{form}-{digest}.json"

    def get(
        self, lower: float, upper: float, degree: int, formulation: str = "lp", reference=None
    ) -> Certificate | None:
        """The cached, re-verified certificate for this key, or `None` on a miss.

        An entry that is unreadable or fails verification, that holds a certificate
        for another key, or one whose solve did not converge, warns that it will be
        re-solved and is a miss.
        """
        lo, hi, d, form = check_request(lower, upper, degree, formulation)
        ref = None if reference is None else canonical_reference(check_reference(reference, d))
        path = self.path(lo, hi, d, form, ref)
        if not path.exists():
            return None
        try:
            cert = load_certificate(path, _stamp_key=self._stamp_key())
        except MomriskError as e:
            warnings.warn(f"ignoring cache entry: {e}; it will be re-solved", CertificateCacheWarning, stacklevel=2)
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
            return None
        if cert.status not in CONVERGED:
            warnings.warn(
                f"ignoring cache entry '{path}': its solve did not converge (status {cert.status!r}); it will be re-solved",
                CertificateCacheWarning,
                stacklevel=2,
            )
            return None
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
            text = _encode(cert, verified=True, stamp_key=self._stamp_key(create=True))
            # Unlike `save_certificate`, this replaces whatever is there: a name made
            # of the key's hash in the cache's own directory is the cache's file, and
            # a damaged entry must be repaired, not warned about forever.
            _write_atomically(path, text)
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


_KEY_NAME = ".stamp-key"
_KEY_BYTES = 32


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
