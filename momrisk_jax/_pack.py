r"""Certificate packs: certificates solved once, shipped read-only, looked up before the writable cache.

**The canonical family.** A per-state model (`LocalModel`) scales $z$ over each state's
own range, so whatever the problem, its certificates are for the intervals
$J = [g_i, g_k]$ of one fixed grid $g$ of $[-1, 1]$ (`GRID` + 1 Chebyshev–Lobatto
points). `Canonical` certificates make the rest problem-independent too: each interval
with an end at $\pm 1$ (where $K(s)$ ends at low risk, and where the squeeze applies)
holds the paper's certificate and one fitted to each law of a fixed family,
$z = 2x - 1$ with $x \sim \mathrm{Beta}(\alpha, \beta)$, $\alpha, \beta \in$
`BETA_SHAPES`: mass concentrated anywhere in $[-1, 1]$, at any of six widths, and
tails from flat to steep at both ends. The bound is the least over the members, so
one law near the state's own is enough; every member is verified, so every choice
is valid. The other intervals (both ends inside $(-1, 1)$: a two-sided $K$) hold the
paper's certificate. Their moments are exact rationals (`canonical_laws`, integer
shapes): the same bits on every machine, so the same keys.

**Packs.** A pack file (`d{d}-lp-{name}.npz`) holds verified certificates of one
degree with the cache's keys (`certificate_key`). `CertificateCache` looks a request up
in its read-only directories (`pack_directories`: the package's own first, then
`$MOMRISK_CERTIFICATE_PATH`) before its own files. A row is verified in full the first
time this process reads it (`verify_many`: `verify`'s exact minima, batched; nothing shipped is
trusted unchecked); a file whose checksum does not match is ignored with a warning.
`write_pack` makes one (`momrisk certificates build`, from `build_pack` in `_bulk`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import threading
import warnings
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np

from ._certificate import (
    FORMULATION_VERSION,
    Certificate,
    check_reference,
    check_request,
    reference_digest,
    verify_many,
)
from ._errors import CertificateCacheWarning, MomriskError

# Intervals of the grid the pack is solved for (`PerState(grid=...)`'s default).
GRID = 64
# The Beta shapes of the canonical laws (each pair: 36 laws).
BETA_SHAPES = (1, 2, 4, 8, 16, 32)
# The degrees the package ships a pack for.
SHIPPED_DEGREES = (12, 16, 20, 30, 40)

_FORMAT = "momrisk-jax-pack"
_FORMAT_VERSION = 1
# The arrays of a pack file, in the order the checksum reads them. The distinct
# references and strings are stored once (`tables`), each row holds their indices, and
# the keys are computed on load: a row is its two polynomials and a few numbers.
_FIELDS = ("lower", "upper", "inside", "outside", "lift_inside", "lift_outside", "objective_inside",
           "objective_outside", "solve_seconds", "reference_index", "string_index", "references")
_ENV = "MOMRISK_CERTIFICATE_PATH"


def certificate_key(lower: float, upper: float, degree: int, formulation: str = "lp", reference=None) -> str:
    """The text that names a certificate: exact interval ends, degree, formulation version, and the reference's digest."""
    lo, hi, d, form = check_request(lower, upper, degree, formulation)
    return _key_text(lo, hi, d, form, None if reference is None else reference_digest(check_reference(reference, d)))


def _key_text(lower: float, upper: float, degree: int, formulation: str, digest: str | None) -> str:
    # The key's one format, for validated parts (a request's) or checksummed ones (a pack's rows).
    key = f"{lower.hex()}|{upper.hex()}|{degree}|{FORMULATION_VERSION}|{formulation}"
    return key if digest is None else f"{key}|reference={digest}"


# --- the canonical family --------------------------------------------------------------


def _shifted_chebyshev(degree: int) -> list[list[int]]:
    # Integer coefficients (in x^j) of T_k(2x - 1), k = 0..degree: T_{k+1} = 2 (2x - 1) T_k - T_{k-1}.
    rows = [[1], [-1, 2]]
    while len(rows) <= degree:
        t, prev = rows[-1], rows[-2]
        nxt = [0] * (len(t) + 1)
        for j, c in enumerate(t):
            nxt[j] -= 2 * c
            nxt[j + 1] += 4 * c
        for j, c in enumerate(prev):
            nxt[j] -= c
        rows.append(nxt)
    return rows[: degree + 1]


@functools.lru_cache(maxsize=None)
def _canonical_laws(degree: int) -> np.ndarray:
    rows = _shifted_chebyshev(degree)
    out = []
    for a in BETA_SHAPES:
        for b in BETA_SHAPES:
            # E[x^j] = prod_{i<j} (a + i) / (a + b + i), exactly.
            power = [Fraction(1)]
            for i in range(degree):
                power.append(power[-1] * Fraction(a + i, a + b + i))
            out.append([float(sum((c * power[j] for j, c in enumerate(row)), Fraction(0))) for row in rows])
    laws = np.array(out, dtype=np.float64)
    laws.setflags(write=False)
    return laws


def canonical_laws(degree: int) -> np.ndarray:
    r"""The Chebyshev moments $E[T_k(z)]$, $k = 0..d$, of the canonical family's laws, `(len(BETA_SHAPES)**2, d + 1)`.

    $z = 2x - 1$, $x \sim \mathrm{Beta}(\alpha, \beta)$ for each pair of `BETA_SHAPES`
    ($\alpha$ major). Exact: $E[x^j] = \prod_{i < j} (\alpha + i)/(\alpha + \beta + i)$
    and $T_k(2x - 1)$ have rational coefficients, summed as fractions and rounded once.
    """
    return _canonical_laws(int(degree))


def one_ended(i: int, k: int, grid: int) -> bool:
    """Whether the grid interval `[g_i, g_k]` has an end at -1 or 1 (and so holds the canonical laws' members)."""
    return i == 0 or k == grid


def canonical_members(i: int, k: int, degree: int, grid: int) -> tuple[np.ndarray | None, ...]:
    """The references of grid interval `(i, k)`'s members: `None` (the paper's) and, where one-ended, the canonical laws."""
    return (None, *canonical_laws(degree)) if one_ended(i, k, grid) else (None,)


def pack_intervals(grid: int = GRID) -> list[tuple[int, int]]:
    """Every grid interval a per-state model can ask for, `i < k`, but `[-1, 1]` itself (its bounds are 1 and 1)."""
    return [(i, k) for i in range(grid + 1) for k in range(i + 1, grid + 1) if (i, k) != (0, grid)]


# --- pack files ------------------------------------------------------------------------


def _digest(arrays: dict, strings: Sequence[str]) -> str:
    h = hashlib.sha256(json.dumps(list(strings)).encode())
    for name in _FIELDS:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_pack(certificates: Sequence[Certificate], path: str | os.PathLike) -> Path:
    """Write verified certificates of one degree to a pack file, atomically; an existing file is not replaced.

    **Arguments:**

    - `certificates`: `Certificate`s of one degree and formulation (each is `verify`d here).
    - `path`: the file; its name must be `d{degree}-{formulation}-{name}.npz`, which the lookup reads.

    **Returns:** the path.
    """
    path = Path(path)
    certs = list(certificates)
    if not certs:
        raise MomriskError("write_pack: no certificates")
    d, form = certs[0].degree, certs[0].formulation
    if any(c.degree != d or c.formulation != form for c in certs):
        raise MomriskError("write_pack: a pack holds certificates of one degree and formulation")
    if not (path.name.startswith(f"d{d}-{form}-") and path.suffix == ".npz"):
        raise MomriskError(f"write_pack: the file must be named d{d}-{form}-<name>.npz, got {path.name!r}")
    if path.exists():
        raise MomriskError(f"write_pack: {path} exists; remove it first or write elsewhere (nothing is overwritten)")
    for c, problem in zip(certs, verify_many(certs)):
        if problem is not None:
            raise MomriskError(f"write_pack: {problem}")
    keys = [certificate_key(c.lower, c.upper, d, form, c.reference) for c in certs]
    if len(set(keys)) != len(keys):
        raise MomriskError("write_pack: two certificates with the same key")
    order = np.argsort(keys)  # sorted rows: the same pack from any order of fits
    certs = [certs[i] for i in order]
    references, strings = {}, {}
    ref_index, string_index = [], []
    for c in certs:
        if c.reference is None:
            ref_index.append(-1)
        else:
            ref_index.append(references.setdefault(c.reference.tobytes(), (len(references), c.reference))[0])
        text = json.dumps({"status": c.status, "solver": c.solver, "versions": c.versions}, sort_keys=True)
        string_index.append(strings.setdefault(text, len(strings)))
    column = lambda name: np.array([getattr(c, name) for c in certs], dtype=np.float64)
    arrays = {
        **{name: column(name) for name in ("lower", "upper", "lift_inside", "lift_outside", "objective_inside",
                                           "objective_outside", "solve_seconds")},
        "inside": np.stack([c.inside for c in certs]),
        "outside": np.stack([c.outside for c in certs]),
        "reference_index": np.array(ref_index, dtype=np.int32),
        "string_index": np.array(string_index, dtype=np.int32),
        "references": np.stack([r for _, r in references.values()]) if references else np.zeros((0, d + 1)),
    }
    meta = {"format": _FORMAT, "format_version": _FORMAT_VERSION, "degree": d, "formulation": form,
            "formulation_version": FORMULATION_VERSION, "rows": len(certs), "strings": list(strings),
            "sha256": _digest(arrays, list(strings))}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    try:
        os.link(tmp, path)  # never replaces a file another process wrote meanwhile
    finally:
        os.unlink(tmp)
    return path


class CertificatePack:
    """One pack file, read: `get(key)` gives its verified certificate, or `None`.

    Rows are decoded and verified on first use (once a process); the file's checksum
    is checked when it is opened.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        with np.load(self.path, allow_pickle=False) as f:
            arrays = {name: f[name] for name in ("meta", *_FIELDS)}
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("format") != _FORMAT or meta.get("format_version") != _FORMAT_VERSION:
            raise MomriskError(f"{self.path}: not a momrisk-jax pack of format version {_FORMAT_VERSION}")
        if meta.get("formulation_version") != FORMULATION_VERSION:
            raise MomriskError(f"{self.path}: certificates of formulation version {meta.get('formulation_version')!r}, "
                               f"this momrisk-jax uses {FORMULATION_VERSION}; rebuild it (momrisk certificates build)")
        if meta.get("sha256") != _digest(arrays, meta.get("strings", [])):
            raise MomriskError(f"{self.path}: checksum mismatch: the pack was edited or corrupted")
        self.meta = meta
        self.degree = int(meta["degree"])
        self._arrays = arrays
        self._strings = [json.loads(t) for t in meta["strings"]]
        refs = arrays["references"]
        digests = [reference_digest(r) for r in refs]
        form, d = meta["formulation"], self.degree
        self._rows = {}
        for i, (lo, hi, r) in enumerate(zip(arrays["lower"].tolist(), arrays["upper"].tolist(),
                                            arrays["reference_index"].tolist())):
            self._rows[_key_text(lo, hi, d, form, None if r < 0 else digests[r])] = i
        self._verified: dict[int, Certificate] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._rows)

    def keys(self) -> Iterable[str]:
        return self._rows.keys()

    def certificate(self, row: int) -> Certificate:
        """Row `row` as a `Certificate`, verified (`MomriskError` if it fails)."""
        cert = self.certificates_at([row])[0]
        if isinstance(cert, MomriskError):
            raise cert
        return cert

    def certificates_at(self, rows: Sequence[int], trusted: frozenset[int] = frozenset()) -> list[Certificate | MomriskError]:
        """Rows as `Certificate`s, the unverified ones verified together (`verify_many`); a failing row's `MomriskError` in its place.

        `trusted`: rows this machine verified before, as a stamp under its cache's key
        attests (`_cache._PackLedger`): not checked again.
        """
        with self._lock:
            out = [self._verified.get(r) for r in rows]
        todo = [i for i, c in enumerate(out) if c is None]
        fresh = [self._decode(rows[i]) for i in todo]
        check = [j for j, i in enumerate(todo) if rows[i] not in trusted]
        problems = dict(zip(check, verify_many([fresh[j] for j in check])))
        for j, (i, cert) in enumerate(zip(todo, fresh)):
            problem = problems.get(j)
            out[i] = MomriskError(f"{self.path}: {problem}") if problem is not None else cert
        with self._lock:
            for i in todo:
                if not isinstance(out[i], MomriskError):
                    self._verified[rows[i]] = out[i]
        return out

    def _decode(self, row: int) -> Certificate:
        a = self._arrays
        r = int(a["reference_index"][row])
        strings = self._strings[int(a["string_index"][row])]
        cert = Certificate(
            degree=self.degree, lower=float(a["lower"][row]), upper=float(a["upper"][row]),
            inside=a["inside"][row], outside=a["outside"][row],
            lift_inside=float(a["lift_inside"][row]), lift_outside=float(a["lift_outside"][row]),
            objective_inside=float(a["objective_inside"][row]), objective_outside=float(a["objective_outside"][row]),
            formulation=self.meta["formulation"], solver=strings["solver"], versions=strings["versions"],
            solve_seconds=float(a["solve_seconds"][row]), reference=None if r < 0 else a["references"][r],
            status=strings["status"],
        )
        return cert

    @property
    def digest(self) -> str:
        """The sha256 of the pack's contents (checked when it was opened)."""
        return self.meta["sha256"]

    def row(self, key: str) -> int | None:
        return self._rows.get(key)

    def get(self, key: str) -> Certificate | None:
        row = self._rows.get(key)
        return None if row is None else self.certificate(row)

    def certificates(self) -> list[Certificate]:
        """Every row, verified, in the file's order (`MomriskError` on the first that fails)."""
        out = self.certificates_at(range(len(self)))
        for c in out:
            if isinstance(c, MomriskError):
                raise c
        return out


def pack_directories() -> tuple[Path, ...]:
    """The read-only directories searched for packs: the package's own (`momrisk_jax/certificates`), then `$MOMRISK_CERTIFICATE_PATH`."""
    extra = [Path(p) for p in os.environ.get(_ENV, "").split(os.pathsep) if p]
    return (Path(__file__).parent / "certificates", *extra)


_OPEN: dict[tuple, CertificatePack | None] = {}
_OPEN_LOCK = threading.Lock()


def _packs_in(directory: Path, degree: int, formulation: str) -> list[CertificatePack]:
    out = []
    for path in sorted(directory.glob(f"d{degree}-{formulation}-*.npz")):
        try:
            st = path.stat()
        except OSError:
            continue
        tag = (str(path), st.st_mtime_ns, st.st_size)
        with _OPEN_LOCK:
            known = tag in _OPEN
            pack = _OPEN.get(tag)
        if not known:
            try:
                pack = CertificatePack(path)
            except (MomriskError, OSError, ValueError, KeyError) as e:
                warnings.warn(f"ignoring certificate pack {path}: {e}", CertificateCacheWarning, stacklevel=3)
                pack = None
            with _OPEN_LOCK:
                _OPEN[tag] = pack
        if pack is not None:
            out.append(pack)
    return out


def shipped(directories: Sequence[Path], degree: int, formulation: str = "lp") -> bool:
    """Whether any pack in `directories` holds certificates of this degree (and formulation)."""
    return any(_packs_in(Path(d), int(degree), formulation) for d in directories)


def find_in_packs(
    directories: Sequence[Path], lower: float, upper: float, degree: int, formulation: str = "lp", reference=None
) -> Certificate | None:
    """The first pack certificate for this key in `directories` (in order), verified; `None` if none holds it.

    A row that fails verification warns and is skipped (the next pack, then the cache, then a solve).
    """
    return find_many_in_packs(directories, [(lower, upper, degree, reference)], formulation)[0]


def find_many_in_packs(
    directories: Sequence[Path], requests: Sequence[tuple], formulation: str = "lp", ledger=None
) -> list[Certificate | None]:
    """`find_in_packs` for many `(lower, upper, degree, reference)` requests, each pack's rows verified together.

    `ledger`: where this machine records the rows it verified (`trusted(pack)`,
    `record(pack, rows)`; a cache's `_PackLedger`), so that a later process skips them.
    """
    out: list[Certificate | None] = [None] * len(requests)
    keys, by_degree = [], {}
    # A build asks for the same few references on every interval (the canonical family):
    # each one's digest once; otherwise the key is `certificate_key`'s.
    digests: dict[tuple[int, bytes], str] = {}
    for i, (lo, hi, d, ref) in enumerate(requests):
        lo, hi, d, form = check_request(lo, hi, d, formulation)
        digest = None
        if ref is not None:
            raw = check_reference(ref, d)
            memo = (d, raw.tobytes())
            if memo not in digests:
                digests[memo] = reference_digest(raw)
            digest = digests[memo]
        keys.append(_key_text(lo, hi, d, form, digest))
        by_degree.setdefault(d, []).append(i)
    for d, wanted in by_degree.items():
        for directory in directories:
            for pack in _packs_in(Path(directory), d, formulation):
                todo = [(i, pack.row(keys[i])) for i in wanted if out[i] is None]
                todo = [(i, r) for i, r in todo if r is not None]
                if not todo:
                    continue
                trusted = frozenset() if ledger is None else ledger.trusted(pack)
                good = []
                for (i, r), cert in zip(todo, pack.certificates_at([r for _, r in todo], trusted)):
                    if isinstance(cert, MomriskError):
                        warnings.warn(f"ignoring a row of certificate pack: {cert}", CertificateCacheWarning, stacklevel=3)
                    else:
                        out[i] = cert
                        good.append(r)
                if ledger is not None and not trusted.issuperset(good):
                    ledger.record(pack, good)
    return out
