r"""Indicator certificates: the polynomials of eq. (Ind2) and their file format.

For $K = [l, u] \subseteq [-1, 1]$ (scaled coordinates) and a degree $d$ a
certificate holds the Chebyshev coefficients of two polynomials of degree $d$,

$$p_K = \arg\min \int_{-1}^{1} p \quad\text{s.t.}\quad p \ge 1 \text{ on } K,\ p \ge 0 \text{ on } [-1, 1],$$

and $p_{\bar K}$, the same with $K$ replaced by $\bar K = [-1, l] \cup [u, 1]$ (a
piece of zero length is absent). For any probability measure $\mu$ on $[-1, 1]$,
eq. (risk_bound3) of the paper,

$$1 - \int p_{\bar K}\, d\mu \;\le\; \mu(K) \;\le\; \int p_K\, d\mu .$$

Those inequalities only need *feasibility*, not optimality, so no solver is
trusted: every certificate built or loaded is checked by `verify` (exact minima,
`_verification.py`). Files are JSON with a sha256 of the payload, written atomically,
and never written over anything that is not a certificate. A cache entry also carries
a stamp, an HMAC of that sha256 under a secret key of the cache's own, written only
after the check passed: a read whose stamp matches skips the (costly) re-check, and
any other read, a file edited even with its checksum recomputed included, is checked
in full. The cache (`_cache.py`) builds on these files; the solves live in
`momrisk_jax.offline`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import MomriskError
from ._validation import check_degree, finite_number, float_vector
from ._verification import check_interval, critical_points, deficit, deficits, ge1_pieces, integral, integrals

FORMULATION_VERSION = "5"
"""Version of the offline solve. Bump it whenever the solve changes, so cached
certificates from the old solve are no longer found. (5: fitted members solve for
their reference in canonical form, `canonical_reference`, and record a `status`.)"""

STATUSES = ("optimal", "inaccurate", "best_iterate")
"""How a solve ended (`Certificate.status`), every one verified and lifted exactly:

- `"optimal"`: the solver converged (the exchange met its target or gap; the SOS solver
  reported an optimum).
- `"inaccurate"`: every solve succeeded but the exchange ran out of rounds short of its
  gap (or the SOS solver reported `optimal_inaccurate`): a usable fit, less sharp than it
  could be.
- `"best_iterate"`: a solve failed and the best polynomial found before it (at worst
  $p = 1$) was kept: valid, but no fit; the cache never stores one (`get_certificate`).
"""

CONVERGED = ("optimal", "inaccurate")
"""The statuses the cache stores: the solver itself converged."""

# Canonical form of a reference (`canonical_reference`): significant bits kept (34, about
# 10 decimal digits), and the size (relative to m_0) below which a moment is rounding
# noise and counts as 0.
REFERENCE_BITS = 34
_REFERENCE_FLOOR = 1e-13

FORMULATIONS = ("lp", "sos")

_FORMAT = "momrisk-jax-certificate"
_FORMAT_VERSION = 1
# Every certificate file starts with exactly these bytes (see `_encode`). A file that
# starts with a prefix of them (a truncated certificate, or an empty file) holds no
# data of anyone else's and may be replaced.
_MAGIC = ('{"format": "' + _FORMAT + '"').encode()


def check_formulation(formulation: Any) -> str:
    if formulation not in FORMULATIONS:
        raise MomriskError(f"formulation must be one of {', '.join(map(repr, FORMULATIONS))}, got {formulation!r}")
    return formulation


def check_reference(reference: Any, degree: int) -> np.ndarray:
    r"""Validated Chebyshev moments $m_k = E_\mu[T_k]$, $k = 0..d$, of a measure $\mu$ on $[-1, 1]$."""
    m = float_vector(reference, "reference")
    if m.shape != (degree + 1,):
        raise MomriskError(
            f"reference must hold degree + 1 = {degree + 1} moments E[T_k], k = 0..{degree}, got shape {m.shape}"
        )
    # |T_k| <= 1 on [-1, 1]: anything larger is no measure there (a little slack for rounding).
    if not m[0] > 0.0 or np.max(np.abs(m)) > m[0] * (1.0 + 1e-9):
        raise MomriskError(
            "reference must be the Chebyshev moments of a measure on [-1, 1]: need m_0 > 0 and |m_k| <= m_0, "
            f"got m_0 = {m[0]!r}, max |m_k| = {float(np.max(np.abs(m)))!r}"
        )
    return m


def canonical_reference(reference: np.ndarray) -> np.ndarray:
    r"""A reference moment vector in the form that defines a fitted certificate: what it is solved for and keyed by.

    Each moment rounded (to nearest, ties to even) to `REFERENCE_BITS` = 34 significant
    bits, about 10 decimal digits, and those of at most $10^{-13} m_0$ (rounding noise:
    the odd moments of a symmetric law) set to 0, so that the same law computed by
    another XLA or BLAS build (which differs in the last bits) names the same
    certificate. Binary, not decimal, digits: the moments of a law with round
    parameters are often short decimals, exactly on a decimal rounding boundary,
    where the last bit would decide. Exact and idempotent. Validity never depends
    on the reference: it only weighs the objective, and every certificate is
    verified exactly.
    """
    m = np.array(reference, dtype=np.float64)
    m[np.abs(m) <= _REFERENCE_FLOOR * abs(m[0])] = 0.0
    mantissa, exponent = np.frexp(m)
    return np.ldexp(np.round(np.ldexp(mantissa, REFERENCE_BITS)), exponent - REFERENCE_BITS)


def reference_digest(reference: np.ndarray) -> str:
    """A sha256 of a reference moment vector in canonical form (`canonical_reference`), each moment as `float.hex`."""
    return hashlib.sha256(",".join(float(x).hex() for x in canonical_reference(reference)).encode()).hexdigest()


def check_request(lower: Any, upper: Any, degree: Any, formulation: Any) -> tuple[float, float, int, str]:
    """Validated `(lower, upper, degree, formulation)` of a certificate request."""
    lo, hi = check_interval(lower, upper)
    return lo, hi, check_degree(degree), check_formulation(formulation)


@dataclasses.dataclass(frozen=True, eq=False)
class Certificate:
    r"""The two polynomials of eq. (Ind2) for one interval and degree, and their provenance.

    **Fields:**

    - `degree`: $d$.
    - `lower`, `upper`: $K = [l, u] \subseteq [-1, 1]$ in scaled coordinates.
    - `inside`: Chebyshev coefficients of $p_K$ (after the lift), shape `(d+1,)`.
    - `outside`: Chebyshev coefficients of $p_{\bar K}$ (after the lift), shape `(d+1,)`.
    - `lift_inside`, `lift_outside`: the constants `verify_and_lift` added ($\ge 0$).
    - `objective_inside`, `objective_outside`: $\int_{-1}^{1}$ of the lifted polynomials.
    - `formulation`: `"lp"` or `"sos"`.
    - `solver`: the cvxpy solver name.
    - `versions`: versions of what produced it (numpy, cvxpy, clarabel, the formulation).
    - `solve_seconds`: wall time of the solve.
    - `reference`: `None` for the paper's certificate ($\min \int p$), or the
      Chebyshev moments of the reference measure whose $E[p]$ the polynomials
      minimise (an atlas member), in canonical form (`canonical_reference`) when
      `fit_certificate` made it. Absent from the JSON when `None`.
    - `status`: how the solve ended, one of `STATUSES`. Files written before it
      existed (no `status` key) read as `"optimal"`: solves then raised on failure, but
      for fitted members, which kept their best iterate unmarked (formulation 4; the
      cache no longer finds those).

    Arrays are read-only copies. Two certificates compare equal when all their
    fields are equal (see `to_json`).
    """

    degree: int
    lower: float
    upper: float
    inside: np.ndarray
    outside: np.ndarray
    lift_inside: float
    lift_outside: float
    objective_inside: float
    objective_outside: float
    formulation: str
    solver: str
    versions: dict[str, str]
    solve_seconds: float
    reference: np.ndarray | None = None
    status: str = "optimal"

    def __post_init__(self):
        set_ = lambda name, value: object.__setattr__(self, name, value)
        d = check_degree(self.degree)
        lo, hi = check_interval(self.lower, self.upper)
        set_("degree", d)
        set_("lower", lo)
        set_("upper", hi)
        for name in ("inside", "outside"):
            c = float_vector(getattr(self, name), name)
            if c.shape != (d + 1,):
                raise MomriskError(f"{name} must have degree + 1 = {d + 1} coefficients, got shape {c.shape}")
            c.setflags(write=False)
            set_(name, c)
        for name in ("lift_inside", "lift_outside", "objective_inside", "objective_outside", "solve_seconds"):
            set_(name, finite_number(getattr(self, name), name))
        for name in ("lift_inside", "lift_outside", "solve_seconds"):
            if getattr(self, name) < 0.0:
                raise MomriskError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        check_formulation(self.formulation)
        if not isinstance(self.solver, str):
            raise MomriskError(f"solver must be a string, got {self.solver!r}")
        if not isinstance(self.versions, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in self.versions.items()
        ):
            raise MomriskError(f"versions must be a dict of strings to strings, got {self.versions!r}")
        set_("versions", dict(self.versions))
        if self.status not in STATUSES:
            raise MomriskError(f"status must be one of {', '.join(map(repr, STATUSES))}, got {self.status!r}")
        if self.reference is not None:
            ref = check_reference(self.reference, d).copy()
            ref.setflags(write=False)
            set_("reference", ref)

    def __eq__(self, other):
        if not isinstance(other, Certificate):
            return NotImplemented
        return self.to_json() == other.to_json()

    __hash__ = None  # type: ignore[assignment]  # holds arrays, like them unhashable

    def to_json(self) -> dict[str, Any]:
        """All fields as a JSON-serialisable dict (floats round-trip exactly)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "reference" and value is None:  # paper certificates keep their JSON
                continue
            if isinstance(value, np.ndarray):
                value = [float(x) for x in value]
            elif isinstance(value, dict):
                value = dict(value)
            out[f.name] = value
        return out

    @classmethod
    def from_json(cls, data: Any) -> "Certificate":
        """The certificate from a `to_json` dict; a missing or extra field raises `MomriskError`.

        `reference` may be absent (a paper certificate), and `status` (a file from before
        it existed: `"optimal"`, see `Certificate`).
        """
        if not isinstance(data, dict):
            raise MomriskError(f"a certificate must be a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        missing, extra = names - set(data) - {"reference", "status"}, set(data) - names
        if missing:
            raise MomriskError(f"certificate is missing field(s) {', '.join(sorted(missing))}")
        if extra:
            raise MomriskError(f"certificate has unknown field(s) {', '.join(sorted(extra))}")
        for name in ("inside", "outside", "reference"):
            if name not in data:
                continue
            value = data[name]
            if not isinstance(value, list) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
            ):
                raise MomriskError(f"certificate field {name} must be a list of numbers")
        return cls(**data)


def verify(cert: Certificate) -> None:
    r"""Check a certificate exactly; raise `MomriskError` if it does not certify.

    $p_K \ge 1$ on $K$, $p_K \ge 0$ on $[-1, 1]$, $p_{\bar K} \ge 1$ on each piece of
    $\bar K$ and $p_{\bar K} \ge 0$ on $[-1, 1]$, each by `exact_minimum` with no
    tolerance beyond its rounding margin; and the recorded objectives must be the
    integrals of the polynomials.

    **Arguments:**

    - `cert`: the certificate.

    **Returns:** `None`.
    """
    if not isinstance(cert, Certificate):
        raise MomriskError(f"cert must be a Certificate, got {type(cert).__name__}")
    for side, coeffs, objective in (
        ("inside", cert.inside, cert.objective_inside),
        ("outside", cert.outside, cert.objective_outside),
    ):
        ge1 = ge1_pieces(cert.lower, cert.upper, side)
        short = deficit(coeffs, critical_points(coeffs), ge1, (-1.0, 1.0))
        if short > 0.0:
            what = "p_K" if side == "inside" else "p_Kbar"
            raise MomriskError(
                f"{side}: {what} for K = [{cert.lower!r}, {cert.upper!r}] falls short of its constraints "
                f"by {short:.3e}; it does not certify the bound (re-solve it)"
            )
        exact = integral(coeffs)
        if abs(objective - exact) > 1e-12 * max(1.0, float(np.sum(np.abs(coeffs)))):
            raise MomriskError(f"objective_{side} is {objective!r} but the polynomial integrates to {exact!r}")


def verify_many(certs: Sequence[Certificate]) -> list[str | None]:
    """`verify` of many certificates at once (the same exact check, batched): per certificate, `None` or why it fails."""
    certs = list(certs)
    if not certs:
        return []
    lo = np.array([c.lower for c in certs])
    hi = np.array([c.upper for c in certs])
    none = np.array([1.0, -1.0])  # a > b: no piece
    pieces = {
        "inside": np.stack([lo, hi], axis=-1)[:, None, :],
        "outside": np.stack([
            np.where((lo > -1.0)[:, None], np.stack([-np.ones_like(lo), lo], axis=-1), none),
            np.where((hi < 1.0)[:, None], np.stack([hi, np.ones_like(hi)], axis=-1), none),
        ], axis=1),
    }
    out: list[str | None] = [None] * len(certs)
    for side in ("inside", "outside"):
        by_degree: dict[int, list[int]] = {}
        for i, c in enumerate(certs):
            by_degree.setdefault(c.degree, []).append(i)
        for rows in by_degree.values():
            coeffs = np.stack([getattr(certs[i], side) for i in rows])
            short = deficits(coeffs, pieces[side][rows])
            exact = integrals(coeffs)
            for j, i in enumerate(rows):
                if out[i] is not None:
                    continue
                c = certs[i]
                if short[j] > 0.0:
                    what = "p_K" if side == "inside" else "p_Kbar"
                    out[i] = (f"{side}: {what} for K = [{c.lower!r}, {c.upper!r}] falls short of its constraints "
                              f"by {short[j]:.3e}; it does not certify the bound (re-solve it)")
                    continue
                objective = getattr(c, f"objective_{side}")
                if abs(objective - exact[j]) > 1e-12 * max(1.0, float(np.sum(np.abs(coeffs[j])))):
                    out[i] = f"objective_{side} is {objective!r} but the polynomial integrates to {float(exact[j])!r}"
    return out


# --- files --------------------------------------------------------------------------


def _canonical(payload: dict[str, Any]) -> bytes:
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


# Bump when `verify` changes: stamps made by an older check are then no longer trusted.
_VERIFICATION_VERSION = "1"


def _stamp(key: bytes, digest: str) -> str:
    """The `verified` stamp of a payload with this sha256: an HMAC under the cache's own key (`CertificateCache`)."""
    message = f"{_FORMAT_VERSION}|{_VERIFICATION_VERSION}|{digest}".encode()
    return hmac.new(key, message, hashlib.sha256).hexdigest()


def _encode(cert: Certificate, *, verified: bool = False, stamp_key: bytes | None = None) -> str:
    """The file's text. `verify`s first unless the caller just did (`verified`).

    With a `stamp_key` the envelope also holds `verified`, an HMAC of the payload's sha256
    under that key: a later `_decode` with the same key that finds it intact may skip the
    exact re-check, since this very content passed it here.
    """
    if not verified:
        verify(cert)
    payload = cert.to_json()
    digest = hashlib.sha256(_canonical(payload)).hexdigest()
    envelope = {"format": _FORMAT, "format_version": _FORMAT_VERSION, "sha256": digest, "payload": payload}
    if stamp_key is not None:
        envelope["verified"] = _stamp(stamp_key, digest)
    return json.dumps(envelope, allow_nan=False) + "\n"


def _decode(text: str, stamp_key: bytes | None = None) -> Certificate:
    """The certificate in a file's text, checked: format, schema, checksum, and `verify`.

    `verify` (the exact minima) is skipped only when `stamp_key` is given and the file's
    `verified` stamp is that key's HMAC of this payload's sha256 (`_encode`); a file
    without it, or whose stamp does not match (edited, even with a recomputed checksum,
    or stamped under another key), is verified in full.
    """
    try:
        envelope = json.loads(text)
    except json.JSONDecodeError as e:
        raise MomriskError(f"not valid JSON ({e}); the file is truncated or corrupt") from None
    if not isinstance(envelope, dict) or envelope.get("format") != _FORMAT:
        raise MomriskError("not a momrisk-jax certificate file")
    if envelope.get("format_version") != _FORMAT_VERSION:
        raise MomriskError(
            f"certificate format version {envelope.get('format_version')!r}, this momrisk-jax reads {_FORMAT_VERSION}"
        )
    if not {"format", "format_version", "sha256", "payload"} <= set(envelope) <= {
        "format", "format_version", "sha256", "payload", "verified"
    }:
        raise MomriskError("certificate file has unexpected top-level fields")
    payload = envelope["payload"]
    if not isinstance(payload, dict):
        raise MomriskError("certificate payload must be a JSON object")
    try:
        digest = hashlib.sha256(_canonical(payload)).hexdigest()
    except ValueError:
        raise MomriskError("certificate payload holds non-finite numbers") from None
    if digest != envelope["sha256"]:
        raise MomriskError("checksum mismatch: the certificate was edited or corrupted")
    cert = Certificate.from_json(payload)
    stamp = envelope.get("verified")
    if not (stamp_key is not None and isinstance(stamp, str) and hmac.compare_digest(stamp, _stamp(stamp_key, digest))):
        verify(cert)
    return cert


def _is_replaceable(path: Path) -> bool:
    """Whether `path` is a certificate (possibly truncated) or empty: no one else's data."""
    if path.is_dir():
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(len(_MAGIC))
    except OSError:
        return False
    return _MAGIC.startswith(head)


def _fsync_directory(directory: Path) -> None:
    # Makes the rename itself durable; not every platform or filesystem allows it.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_atomically(path: Path, text: str) -> None:
    """Write to a temporary file beside `path`, fsync it, then rename it over `path`.

    Readers (other processes too) see the old file or the new one, never a part;
    concurrent writers of the same content simply replace each other.
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            os.fchmod(f.fileno(), 0o644)
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_directory(path.parent)


def save_certificate(cert: Certificate, path: str | os.PathLike) -> None:
    """Write a certificate to a JSON file, atomically.

    The file holds the payload `cert.to_json()`, its sha256 and a format tag. An
    existing certificate file (even a truncated one) or an empty file at `path` is
    replaced; any other existing file is left alone and `MomriskError` raised, so
    no data of the user's is ever destroyed.

    **Arguments:**

    - `cert`: the certificate; it is verified first.
    - `path`: the file to write.

    **Returns:** `None`.
    """
    path = Path(path)
    if os.path.lexists(path) and not _is_replaceable(path):
        raise MomriskError(
            f"refusing to overwrite '{path}': it exists and is not a momrisk-jax certificate; "
            "choose another path or remove it"
        )
    text = _encode(cert)
    try:
        _write_atomically(path, text)
    except OSError as e:
        raise MomriskError(f"cannot write certificate '{path}': {e.strerror or e}") from None


def load_certificate(path: str | os.PathLike, *, _stamp_key: bytes | None = None) -> Certificate:
    """Read a certificate file and re-verify it exactly.

    Checks the format tag, the schema (fields, shapes, finite values), the sha256
    of the payload and then the polynomials themselves with `verify`, so a file that
    was truncated, corrupted or edited (even with a recomputed checksum) is refused.

    **Arguments:**

    - `path`: the file.

    **Returns:** the `Certificate`. Raises `MomriskError` naming `path` otherwise.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MomriskError(f"certificate file '{path}' not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise MomriskError(f"cannot read certificate file '{path}': {e}") from None
    try:
        return _decode(text, _stamp_key)
    except MomriskError as e:
        raise MomriskError(f"certificate file '{path}': {e}") from None


# --- the cache ----------------------------------------------------------------------
