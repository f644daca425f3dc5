"""The certificate cache: a directory of verified certificate files keyed by request.

The cache does not solve anything itself: `get_certificate` takes the solver as
a function (by default `momrisk_jax.offline.fit_certificate`, imported only on a
miss, so a warm cache runs without cvxpy).
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ._certificate import (
    FORMULATION_VERSION,
    Certificate,
    _encode,
    _write_atomically,
    check_reference,
    check_request,
    load_certificate,
    reference_digest,
    verify,
)
from ._errors import MomriskError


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

    The key is $(l, u, d, $ `FORMULATION_VERSION`, formulation$)$; the file name
    carries a sha256 of the exact bits of $l$ and $u$ (`float.hex`), so intervals
    that differ in the last bit do not share a file. Entries are written atomically;
    a read re-verifies the certificate, and an entry that fails (truncated, edited,
    for another key) is reported with a `CertificateCacheWarning` and treated as a
    miss. A cache that cannot be written is reported once and otherwise ignored.
    """

    def __init__(self, directory: str | os.PathLike | None = None):
        """**Arguments:**

        - `directory`: where the files live. Default: `$MOMRISK_CACHE_DIR`, else
          `$XDG_CACHE_HOME/momrisk-jax/certificates`, else
          `~/.cache/momrisk-jax/certificates`.
        """
        self.directory = Path(directory) if directory is not None else _default_cache_directory()

    def __repr__(self) -> str:
        return f"CertificateCache({str(self.directory)!r})"

    def path(self, lower: float, upper: float, degree: int, formulation: str = "lp", reference=None) -> Path:
        """The file that holds (or would hold) the certificate for this key (`reference`: see `get_certificate`)."""
        lo, hi, d, form = check_request(lower, upper, degree, formulation)
        key = f"{lo.hex()}|{hi.hex()}|{d}|{FORMULATION_VERSION}|{form}"
        if reference is not None:  # paper certificates keep their keys
            key += f"|reference={reference_digest(check_reference(reference, d))}"
        digest = hashlib.sha256(key.encode()).hexdigest()[:32]
        return self.directory / f"d{d}-{form}-{digest}.json"

    def get(
        self, lower: float, upper: float, degree: int, formulation: str = "lp", reference=None
    ) -> Certificate | None:
        """The cached, re-verified certificate for this key, or `None` on a miss.

        An entry that is unreadable or fails verification, or that holds a
        certificate for another key, warns that it will be re-solved and is a miss.
        """
        lo, hi, d, form = check_request(lower, upper, degree, formulation)
        ref = None if reference is None else check_reference(reference, d)
        path = self.path(lo, hi, d, form, ref)
        if not path.exists():
            return None
        try:
            cert = load_certificate(path)
        except MomriskError as e:
            warnings.warn(f"ignoring cache entry: {e}; it will be re-solved", CertificateCacheWarning, stacklevel=2)
            return None
        found = (cert.lower, cert.upper, cert.degree, cert.formulation, cert.versions.get("formulation"))
        same_reference = (cert.reference is None and ref is None) or (
            cert.reference is not None and ref is not None and np.array_equal(cert.reference, ref)
        )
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
        return cert

    def put(self, cert: Certificate) -> None:
        """Store a certificate (verified first); an unwritable cache only warns, once."""
        path = self.path(cert.lower, cert.upper, cert.degree, cert.formulation, cert.reference)
        text = _encode(cert)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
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
      `False`: raise `MomriskError`. A solved certificate is verified before it is cached.
    - `reference`: `None` for the paper's certificate, or the Chebyshev moments
      $E_\mu[T_k]$, $k = 0..d$, of a reference measure: the certificate minimising
      $E_\mu[p]$ (an atlas member), cached under a key that includes their sha256.

    **Returns:** a verified `Certificate`.
    """
    lo, hi, d, form = check_request(lower, upper, degree, formulation)
    ref = None if reference is None else check_reference(reference, d)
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
    verify(cert)
    same_reference = (ref is None) == (cert.reference is None) and (ref is None or np.array_equal(cert.reference, ref))
    if (cert.lower, cert.upper, cert.degree) != (lo, hi, d) or not same_reference:
        raise MomriskError(
            f"solve: the solver returned a certificate for lower={cert.lower!r}, upper={cert.upper!r}, "
            f"degree={cert.degree}, not the one requested"
        )
    if store is not None:
        store.put(cert)
    return cert
