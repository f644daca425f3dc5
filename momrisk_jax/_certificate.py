r"""Indicator certificates: the polynomials of eq. (Ind2), checked, stored and cached.

For $K = [l, u] \subseteq [-1, 1]$ (scaled coordinates) and a degree $d$ a
certificate holds the Chebyshev coefficients of two polynomials of degree $d$,

$$p_K = \arg\min \int_{-1}^{1} p \quad\text{s.t.}\quad p \ge 1 \text{ on } K,\ p \ge 0 \text{ on } [-1, 1],$$

and $p_{\bar K}$, the same with $K$ replaced by $\bar K = [-1, l] \cup [u, 1]$ (a
piece of zero length is absent). For any probability measure $\mu$ on $[-1, 1]$,
eq. (risk_bound3) of the paper,

$$1 - \int p_{\bar K}\, d\mu \;\le\; \mu(K) \;\le\; \int p_K\, d\mu .$$

Those inequalities only need *feasibility*, not optimality: this module never
trusts a solver. Every certificate it builds, loads or takes from the cache is
re-checked with `exact_minimum` (the minimum of a polynomial from the roots of its
derivative, less a bound on the rounding error), and a polynomial found short is
lifted by a constant (`verify_and_lift`), which keeps it feasible at the price of
$2 \times$ lift in $\int p$.

This module is numpy only. Solving a new certificate needs the `offline` package
(cvxpy and Clarabel: ``pip install 'momrisk-jax[offline]'``), imported only on a
cache miss, so a warm cache runs without it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import operator
import os
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.polynomial import chebyshev as C

from ._errors import MomriskError, show


MAX_DEGREE = 400
"""The highest certificate degree. Beyond it Chebyshev moments of a measure are no
longer resolved in float64 and the LP's cost grows past interactive use."""

FORMULATION_VERSION = "4"
"""Version of the offline solve. Bump it whenever the solve changes, so cached
certificates from the old solve are no longer found."""

FORMULATIONS = ("lp", "sos")

_FORMAT = "momrisk-jax-certificate"
_FORMAT_VERSION = 1
# Every certificate file starts with exactly these bytes (see `_encode`). A file that
# starts with a prefix of them (a truncated certificate, or an empty file) holds no
# data of anyone else's and may be replaced.
_MAGIC = ('{"format": "' + _FORMAT + '"').encode()

_EPS = float(np.finfo(np.float64).eps)


class CertificateCacheWarning(UserWarning):
    """A cache entry was unusable (it is re-solved) or the cache could not be written."""


# --- input validation ---------------------------------------------------------------


def _check_degree(degree: Any, name: str = "degree") -> int:
    if isinstance(degree, bool):
        raise MomriskError(f"{name} must be an integer between 1 and {MAX_DEGREE} (MAX_DEGREE), got {show(degree)}")
    try:
        d = operator.index(degree)
    except TypeError:
        raise MomriskError(
            f"{name} must be an integer between 1 and {MAX_DEGREE} (MAX_DEGREE), got {show(degree)}"
        ) from None
    if not 1 <= d <= MAX_DEGREE:
        raise MomriskError(f"{name} must be between 1 and {MAX_DEGREE} (MAX_DEGREE), got {d}")
    return d


def _check_float(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise MomriskError(f"{name} must be a real number, got {show(value)}")
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise MomriskError(f"{name} must be a real number, got {show(value)}") from None
    if not math.isfinite(x):
        raise MomriskError(f"{name} must be finite, got {x!r}")
    # -0.0 and 0.0 are the same interval end: one cache key, one file.
    return x + 0.0


def _check_interval(lower: Any, upper: Any) -> tuple[float, float]:
    lo = _check_float(lower, "lower")
    hi = _check_float(upper, "upper")
    if lo < -1.0:
        raise MomriskError(f"lower must be >= -1 (K lives in scaled coordinates [-1, 1]), got {lo!r}")
    if hi > 1.0:
        raise MomriskError(f"upper must be <= 1 (K lives in scaled coordinates [-1, 1]), got {hi!r}")
    if lo > hi:
        raise MomriskError(f"empty interval: lower ({lo!r}) > upper ({hi!r}); swap lower and upper")
    return lo, hi


def _check_formulation(formulation: Any) -> str:
    if formulation not in FORMULATIONS:
        raise MomriskError(f"formulation must be one of {', '.join(map(repr, FORMULATIONS))}, got {formulation!r}")
    return formulation


def _check_request(lower: Any, upper: Any, degree: Any, formulation: Any) -> tuple[float, float, int, str]:
    """Validated `(lower, upper, degree, formulation)` of a certificate request."""
    lo, hi = _check_interval(lower, upper)
    return lo, hi, _check_degree(degree), _check_formulation(formulation)


def _check_coefficients(coeffs: Any, name: str) -> np.ndarray:
    try:
        c = np.array(coeffs, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise MomriskError(f"{name} must be a 1-D array of Chebyshev coefficients, got {coeffs!r}") from None
    if c.ndim != 1 or c.size == 0:
        raise MomriskError(f"{name} must be a non-empty 1-D array of Chebyshev coefficients, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise MomriskError(f"{name} must be finite, got a non-finite coefficient")
    return c


def ge1_pieces(lower: float, upper: float, side: str) -> tuple[tuple[float, float], ...]:
    r"""The intervals on which a certificate polynomial must be $\ge 1$.

    **Arguments:**

    - `lower`, `upper`: $K = [l, u]$, already validated.
    - `side`: `"inside"` for $p_K$ (just $K$) or `"outside"` for $p_{\bar K}$ (the
      pieces $[-1, l]$ and $[u, 1]$ of positive length).

    **Returns:** a tuple of `(a, b)` pairs, sorted and disjoint but for shared ends.
    """
    if side == "inside":
        return ((lower, upper),)
    if side == "outside":
        return tuple(piece for piece in ((-1.0, lower), (upper, 1.0)) if piece[1] > piece[0])
    raise ValueError(f"side must be 'inside' or 'outside', got {side!r}")


def integral(coeffs: np.ndarray) -> float:
    r"""$\int_{-1}^{1} p(t)\,dt$ of a Chebyshev series ($\int T_k = 2/(1-k^2)$, $k$ even)."""
    return float(C.chebval(1.0, C.chebint(coeffs, lbnd=-1.0)))


def integral_weights(degree: int) -> np.ndarray:
    r"""The vector $w$ with $\int_{-1}^{1} p = w \cdot c$ for coefficients $c$ of degree `degree`."""
    return C.chebval(1.0, C.chebint(np.eye(degree + 1), lbnd=-1.0, axis=0))


# --- exact minima and lifting -------------------------------------------------------


def _evaluation_margin(c: np.ndarray) -> float:
    r"""A bound on the rounding error of `chebval(t, c)` for $t \in [-1, 1]$.

    Clenshaw's recurrence has a typical forward error of $(d+1)\,\epsilon \sum_k |c_k|$
    where $d$ is the degree, and a worst case over $t \in [-1, 1]$ that is $O(d)$
    larger, near $t = \pm 1$. The margin takes the worst case,
    $4 (d+1)^2 \epsilon \sum_k |c_k|$: certified means certified, and even at
    $d = 400$ it is about $10^{-9}$, invisible in a risk bound. (Actual errors are
    far below it; `tests/test_certificate.py` checks it against extended-precision
    evaluation up to $d = 400$.) A constant is
    evaluated exactly: margin 0, so the closed-form certificates $p = 0$ and
    $p = 1$ verify as they are.
    """
    nonzero = np.flatnonzero(c)
    degree = int(nonzero[-1]) if nonzero.size else 0
    if degree == 0:
        return 0.0
    return 4.0 * (degree + 1) ** 2 * _EPS * float(np.sum(np.abs(c)))


def _critical_points(c: np.ndarray) -> np.ndarray:
    r"""Every root of $p'$ (real parts of complex ones too), raw and Newton-polished.

    Candidates that are not critical points are harmless: they can only lower the
    minimum computed from them. Keeping the real parts of complex roots guards
    against a double root of $p'$ that rounding split off the real line, and
    keeping the raw roots next to the polished ones against a Newton step that
    went astray.
    """
    dc = C.chebder(c)
    if not np.any(dc):
        return np.empty(0)
    roots = np.real(C.chebroots(dc))
    roots = roots[np.isfinite(roots) & (np.abs(roots) <= 2.0)]
    ddc = C.chebder(dc)
    polished = roots.copy()
    for _ in range(2):
        slope = C.chebval(polished, ddc)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = C.chebval(polished, dc) / slope
        polished = np.where(np.isfinite(step) & (slope != 0.0), polished - step, polished)
        polished = np.clip(polished, -1.0, 1.0)
    return np.concatenate([roots, polished])


def _minimum(c: np.ndarray, critical: np.ndarray, a: float, b: float) -> float:
    # The minimum of p on [a, b] is at an end point or a critical point inside.
    t = np.concatenate([[a, b], np.clip(critical, a, b)])
    return float(np.min(C.chebval(t, c))) - _evaluation_margin(c)


def exact_minimum(coeffs: Any, a: float, b: float) -> float:
    r"""A lower bound on $\min_{t \in [a, b]} p(t)$ for $p = \sum_k c_k T_k$.

    The minimum is attained at $a$, $b$ or a root of $p'$ inside: all roots of
    $p'$ (`chebroots` of `chebder`, real parts, clipped into $[a, b]$, polished by
    Newton's method on $p'$) and both ends are evaluated, and a bound on the
    evaluation's rounding error, $4 (d+1)^2 \epsilon \sum_k |c_k|$, is subtracted.
    No grid is involved, so no narrow dip can be missed.

    **Arguments:**

    - `coeffs`: Chebyshev coefficients $c_0, \dots, c_d$.
    - `a`, `b`: the interval, $-1 \le a \le b \le 1$.

    **Returns:** the bound, a float.
    """
    c = _check_coefficients(coeffs, "coeffs")
    a = _check_float(a, "a")
    b = _check_float(b, "b")
    if not -1.0 <= a <= b <= 1.0:
        raise MomriskError(f"need -1 <= a <= b <= 1, got a={a!r}, b={b!r}")
    return _minimum(c, _critical_points(c), a, b)


def _deficit(
    c: np.ndarray,
    critical: np.ndarray,
    ge1: Sequence[tuple[float, float]],
    ge0: tuple[float, float],
) -> float:
    r"""$\max(-\min_{ge0} p,\ \max_I (1 - \min_I p))$: how far $p$ falls short."""
    short = -_minimum(c, critical, *ge0)
    for a, b in ge1:
        short = max(short, 1.0 - _minimum(c, critical, a, b))
    return short


def _check_intervals(intervals: Any, name: str) -> list[tuple[float, float]]:
    out = []
    for piece in intervals:
        try:
            a, b = piece
        except (TypeError, ValueError):
            raise MomriskError(f"{name} must be a sequence of (a, b) pairs, got {piece!r}") from None
        a, b = _check_float(a, name), _check_float(b, name)
        if not -1.0 <= a <= b <= 1.0:
            raise MomriskError(f"{name}: need -1 <= a <= b <= 1, got ({a!r}, {b!r})")
        out.append((a, b))
    return out


def verify_and_lift(
    coeffs: Any,
    ge1_intervals: Sequence[tuple[float, float]],
    ge0_interval: tuple[float, float] = (-1.0, 1.0),
) -> tuple[np.ndarray, float]:
    r"""Make $p$ feasible by adding the smallest constant that `exact_minimum` accepts.

    The lift is
    $\max\bigl(0,\ -\min_{ge0} p,\ \max_I (1 - \min_I p)\bigr)$
    over the $\ge 1$ intervals $I$, added to $c_0$ (shifting $p$ leaves the
    critical points alone). Adding it is repeated while rounding of $c_0 + $ lift
    or the slightly larger rounding margin of the lifted series leaves a deficit,
    so the result passes the same check with tolerance zero.

    **Arguments:**

    - `coeffs`: Chebyshev coefficients of $p$.
    - `ge1_intervals`: intervals $(a, b)$ on which $p \ge 1$ is required.
    - `ge0_interval`: the interval on which $p \ge 0$ is required.

    **Returns:** `(lifted_coeffs, lift)`, a new array and the constant added (a
    float $\ge 0$; exactly 0 when $p$ already passes).
    """
    c = _check_coefficients(coeffs, "coeffs")
    ge1 = _check_intervals(ge1_intervals, "ge1_intervals")
    (ge0,) = _check_intervals([ge0_interval], "ge0_interval")
    return _lift(c, ge1, ge0)


def _lift(
    c: np.ndarray,
    ge1: Sequence[tuple[float, float]],
    ge0: tuple[float, float] = (-1.0, 1.0),
    critical: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """`verify_and_lift` on checked input, reusing the critical points of `c` if known."""
    c = c.copy()
    if critical is None:
        critical = _critical_points(c)
    lift = 0.0
    for _ in range(8):
        short = _deficit(c, critical, ge1, ge0)
        if short <= 0.0:
            return c, lift
        # A hair more than the deficit: c_0 + step rounds, the margin grows with it,
        # and p is only evaluated to about eps * sum |c_k| (smaller steps may not show).
        step = short * (1.0 + 64.0 * c.size * _EPS) + 4.0 * _EPS * float(np.sum(np.abs(c)))
        c[0] += step
        lift += step
    raise MomriskError(f"coeffs: could not lift the polynomial to feasibility (deficit {short:.3e} remains)")


# --- the certificate ----------------------------------------------------------------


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

    def __post_init__(self):
        set_ = lambda name, value: object.__setattr__(self, name, value)
        d = _check_degree(self.degree)
        lo, hi = _check_interval(self.lower, self.upper)
        set_("degree", d)
        set_("lower", lo)
        set_("upper", hi)
        for name in ("inside", "outside"):
            c = _check_coefficients(getattr(self, name), name)
            if c.shape != (d + 1,):
                raise MomriskError(f"{name} must have degree + 1 = {d + 1} coefficients, got shape {c.shape}")
            c.setflags(write=False)
            set_(name, c)
        for name in ("lift_inside", "lift_outside", "objective_inside", "objective_outside", "solve_seconds"):
            set_(name, _check_float(getattr(self, name), name))
        for name in ("lift_inside", "lift_outside", "solve_seconds"):
            if getattr(self, name) < 0.0:
                raise MomriskError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        _check_formulation(self.formulation)
        if not isinstance(self.solver, str):
            raise MomriskError(f"solver must be a string, got {self.solver!r}")
        if not isinstance(self.versions, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in self.versions.items()
        ):
            raise MomriskError(f"versions must be a dict of strings to strings, got {self.versions!r}")
        set_("versions", dict(self.versions))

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
            if isinstance(value, np.ndarray):
                value = [float(x) for x in value]
            elif isinstance(value, dict):
                value = dict(value)
            out[f.name] = value
        return out

    @classmethod
    def from_json(cls, data: Any) -> "Certificate":
        """The certificate from a `to_json` dict; a missing or extra field raises `MomriskError`."""
        if not isinstance(data, dict):
            raise MomriskError(f"a certificate must be a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        missing, extra = names - set(data), set(data) - names
        if missing:
            raise MomriskError(f"certificate is missing field(s) {', '.join(sorted(missing))}")
        if extra:
            raise MomriskError(f"certificate has unknown field(s) {', '.join(sorted(extra))}")
        for name in ("inside", "outside"):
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
        short = _deficit(coeffs, _critical_points(coeffs), ge1, (-1.0, 1.0))
        if short > 0.0:
            what = "p_K" if side == "inside" else "p_Kbar"
            raise MomriskError(
                f"{side}: {what} for K = [{cert.lower!r}, {cert.upper!r}] falls short of its constraints "
                f"by {short:.3e}; it does not certify the bound (re-solve it)"
            )
        exact = integral(coeffs)
        if abs(objective - exact) > 1e-12 * max(1.0, float(np.sum(np.abs(coeffs)))):
            raise MomriskError(f"objective_{side} is {objective!r} but the polynomial integrates to {exact!r}")


# --- files --------------------------------------------------------------------------


def _canonical(payload: dict[str, Any]) -> bytes:
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _encode(cert: Certificate) -> str:
    verify(cert)
    payload = cert.to_json()
    envelope = {
        "format": _FORMAT,
        "format_version": _FORMAT_VERSION,
        "sha256": hashlib.sha256(_canonical(payload)).hexdigest(),
        "payload": payload,
    }
    return json.dumps(envelope, allow_nan=False) + "\n"


def _decode(text: str) -> Certificate:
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
    if set(envelope) != {"format", "format_version", "sha256", "payload"}:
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


def load_certificate(path: str | os.PathLike) -> Certificate:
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
        return _decode(text)
    except MomriskError as e:
        raise MomriskError(f"certificate file '{path}': {e}") from None


# --- the cache ----------------------------------------------------------------------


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

    def path(self, lower: float, upper: float, degree: int, formulation: str = "lp") -> Path:
        """The file that holds (or would hold) the certificate for this key."""
        lo, hi, d, form = _check_request(lower, upper, degree, formulation)
        key = f"{lo.hex()}|{hi.hex()}|{d}|{FORMULATION_VERSION}|{form}"
        digest = hashlib.sha256(key.encode()).hexdigest()[:32]
        return self.directory / f"d{d}-{form}-{digest}.json"

    def get(self, lower: float, upper: float, degree: int, formulation: str = "lp") -> Certificate | None:
        """The cached, re-verified certificate for this key, or `None` on a miss.

        An entry that is unreadable or fails verification, or that holds a
        certificate for another key, warns that it will be re-solved and is a miss.
        """
        lo, hi, d, form = _check_request(lower, upper, degree, formulation)
        path = self.path(lo, hi, d, form)
        if not path.exists():
            return None
        try:
            cert = load_certificate(path)
        except MomriskError as e:
            warnings.warn(f"ignoring cache entry: {e}; it will be re-solved", CertificateCacheWarning, stacklevel=2)
            return None
        found = (cert.lower, cert.upper, cert.degree, cert.formulation, cert.versions.get("formulation"))
        if found != (lo, hi, d, form, FORMULATION_VERSION):
            warnings.warn(
                f"ignoring cache entry '{path}': it holds lower={cert.lower!r}, upper={cert.upper!r}, "
                f"degree={cert.degree}, formulation={cert.formulation!r} (version "
                f"{cert.versions.get('formulation')!r}), not the requested key; it will be re-solved",
                CertificateCacheWarning,
                stacklevel=2,
            )
            return None
        return cert

    def put(self, cert: Certificate) -> None:
        """Store a certificate (verified first); an unwritable cache only warns, once."""
        path = self.path(cert.lower, cert.upper, cert.degree, cert.formulation)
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


def get_certificate(
    lower: float,
    upper: float,
    degree: int,
    *,
    formulation: str = "lp",
    cache: CertificateCache | None | bool = None,
    solve: bool = True,
) -> Certificate:
    r"""The certificate for $K = [l, u]$ and degree $d$: from the cache, else solved.

    **Arguments:**

    - `lower`, `upper`: $K = [l, u]$ with $-1 \le l \le u \le 1$ (scaled coordinates).
    - `degree`: $1 \le d \le$ `MAX_DEGREE`.
    - `formulation`: `"lp"` (default; any degree) or `"sos"` (the paper's SDP; small
      degrees, for cross-checks).
    - `cache`: `None` for the default `CertificateCache()`, a `CertificateCache`, or
      `False` to neither read nor write one.
    - `solve`: on a miss, solve (needs ``pip install 'momrisk-jax[offline]'``); if
      `False`, a miss raises `MomriskError`.

    **Returns:** a verified `Certificate`.
    """
    lo, hi, d, form = _check_request(lower, upper, degree, formulation)
    store = _resolve_cache(cache)
    if store is not None:
        cert = store.get(lo, hi, d, form)
        if cert is not None:
            return cert
    if not solve:
        raise MomriskError(
            f"no cached certificate for lower={lo!r}, upper={hi!r}, degree={d}, formulation={form!r}; "
            "pass solve=True to solve it (needs pip install 'momrisk-jax[offline]')"
        )
    try:
        from offline import fit_certificate
    except ImportError as e:
        missing = e.name or str(e)
        raise MomriskError(
            f"no cached certificate for lower={lo!r}, upper={hi!r}, degree={d}, and solving one needs the "
            f"offline extra ({missing} is missing): pip install 'momrisk-jax[offline]'"
        ) from e
    cert = fit_certificate(lo, hi, d, formulation=form)
    if store is not None:
        store.put(cert)
    return cert
