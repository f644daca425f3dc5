r"""Certificate atlases: several verified certificates for one $K$, each sharp for a reference law of $z$.

The paper's certificate minimises $\int_{-1}^{1} p$: the best choice for a $z$ spread
evenly over $[-1, 1]$, a poor one for a $z$ concentrated away from $K$, where that
$p$ decays slowly. Any $p \ge \mathbb 1_K$, $p \ge 0$ certifies
$P(z \in K) \le E[p(z)] = c \cdot m$, so an *atlas* keeps several: row 0 the paper's,
row $j$ the certificate minimising $E_{\mu_j}[p]$ for a reference law $\mu_j$ (solved
offline, verified and lifted like every certificate, cached under a key that
includes $\mu_j$'s moments). $\min_j c_j \cdot m$ is valid for every $m$ because
every row is, never looser than the paper's row, and close to the sharp bound
(the best of all degree-$d$ certificates for this $m$) when some $\mu_j$ resembles
the law of $z$. The same holds for the complement's certificates and the lower bound.

The default references (`default_references`) are laws of $z$ near each end of $K$,
normals and Beta(2, 2) laws of standard deviations 0.005 to 0.3, placed where their
risk is $10^{-1}$ to $10^{-8}$.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.special
from numpy.polynomial import chebyshev as C

from ._cache import CertificateCache, Solver
from ._certificate import Certificate
from ._errors import MomriskError
from ._validation import check_degree
from ._verification import check_interval


@dataclasses.dataclass(frozen=True, eq=False)
class Atlas:
    r"""The certificates of one $K$ and degree: the paper's first, then one per reference law.

    **Fields:**

    - `certificates`: verified `Certificate`s; `certificates[0].reference is None`
      (the paper's), the others carry their reference moments.
    """

    certificates: tuple[Certificate, ...]

    def __post_init__(self):
        first = self.certificates[0]
        if first.reference is not None:
            raise MomriskError("Atlas: certificates[0] must be the paper's certificate (no reference)")
        for c in self.certificates[1:]:
            if (c.lower, c.upper, c.degree) != (first.lower, first.upper, first.degree) or c.reference is None:
                raise MomriskError("Atlas: every member must be for the same K and degree, with a reference")

    @property
    def paper(self) -> Certificate:
        return self.certificates[0]

    @property
    def inside(self) -> np.ndarray:
        """`(M + 1, d + 1)`: the coefficients of every member's $p_K$."""
        return np.stack([c.inside for c in self.certificates])

    @property
    def outside(self) -> np.ndarray:
        """`(M + 1, d + 1)`: the coefficients of every member's $p_{\bar K}$."""
        return np.stack([c.outside for c in self.certificates])

    @property
    def references(self) -> np.ndarray:
        """`(M, d + 1)`: the reference laws' Chebyshev moments (rows 1..M)."""
        d = self.paper.degree
        return np.stack([c.reference for c in self.certificates[1:]]) if len(self) > 1 else np.zeros((0, d + 1))

    def __len__(self) -> int:
        return len(self.certificates)


def moment_mean_std(moments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Mean and standard deviation of laws on $[-1, 1]$ from their Chebyshev moments ($z^2 = (1 + T_2)/2$)."""
    m = np.atleast_2d(moments)
    mean = m[:, 1] / m[:, 0]
    var = np.maximum(0.5 * (1.0 + m[:, 2] / m[:, 0]) - mean**2, 0.0)
    return mean, np.sqrt(var)


@functools.lru_cache(maxsize=8)
def _legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    return scipy.special.roots_legendre(n)


def truncated_normal_moments(center: float, width: float, degree: int) -> np.ndarray:
    r"""Chebyshev moments $E[T_k(z)]$, $k = 0..d$, of $N(\text{center}, \text{width}^2)$ truncated to $[-1, 1]$.

    Gauss–Legendre quadrature on the part of $[-1, 1]$ within 40 widths of the
    centre (beyond, the density is below $10^{-340}$: zero in float64), with enough
    nodes that the result is exact to rounding.
    """
    d = check_degree(degree)
    if not (np.isfinite(center) and -1.0 <= center <= 1.0):
        raise MomriskError(f"center must be in [-1, 1], got {center!r}")
    if not (np.isfinite(width) and width > 0.0):
        raise MomriskError(f"width must be finite and > 0, got {width!r}")
    a, b = max(-1.0, center - 40.0 * width), min(1.0, center + 40.0 * width)
    x, w = _legendre(2 * d + 400)
    x, w = 0.5 * (a + b) + 0.5 * (b - a) * x, 0.5 * (b - a) * w
    f = w * np.exp(-0.5 * ((x - center) / width) ** 2)
    return C.chebvander(x, d).T @ (f / f.sum())


def beta_moments(a: float, b: float, low: float, high: float, degree: int) -> np.ndarray:
    r"""Chebyshev moments of $z = \text{low} + (\text{high} - \text{low})\,B$, $B \sim \mathrm{Beta}(a, b)$ (Gauss–Jacobi, exact)."""
    d = check_degree(degree)
    if not (np.isfinite(a) and np.isfinite(b) and a > 0.0 and b > 0.0):
        raise MomriskError(f"a and b must be finite and > 0, got a={a!r}, b={b!r}")
    lo, hi = check_interval(low, high)
    if not lo < hi:
        raise MomriskError(f"need low < high, got low={lo!r}, high={hi!r}")
    # Weight (1 - x)^(b-1) (1 + x)^(a-1) on [-1, 1] is Beta(a, b) in (1 + x) / 2.
    x, w = scipy.special.roots_jacobi(d // 2 + 2, b - 1.0, a - 1.0)
    z = lo + (hi - lo) * 0.5 * (1.0 + x)
    return C.chebvander(np.clip(z, -1.0, 1.0), d).T @ (w / w.sum())


# The default reference family: for each end of K, truncated normals and Beta(2, 2)
# laws of these standard deviations, centred at these multiples of their standard
# deviation beyond the end (away from K; 1.28 ... 5.6 put a normal's risk at 1e-1
# ... 1e-8, -1 and 0 serve the lower bound).
WIDTHS = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.3)
BETA_WIDTHS = (0.01, 0.02, 0.04, 0.08, 0.16)
OFFSETS = (-1.0, 0.0, 1.28, 2.33, 3.09, 3.72, 4.26, 4.75, 5.6)
_BETA_SHAPE = 2.0


def default_references(
    lower: float, upper: float, degree: int, *, widths=WIDTHS, beta_widths=BETA_WIDTHS, offsets=OFFSETS
) -> np.ndarray:
    r"""Moment vectors of the default reference family for $K = [l, u]$: laws of $z$ near each end of $K$.

    For each end $e$ of $K$ inside $(-1, 1)$, each offset $k$ and each width $w$: the
    normal of standard deviation $w$ centred at $e \pm k w$ (away from $K$), truncated
    to $[-1, 1]$; and for each width in `beta_widths` the Beta(2, 2) law of standard
    deviation $w$ and the same centre (its support clipped into $[-1, 1]$; skipped
    when less than a quarter of it is left). Duplicates (after clipping) are dropped.

    **Returns:** shape `(M, d + 1)`.
    """
    lo, hi = check_interval(lower, upper)
    d = check_degree(degree)
    a = _BETA_SHAPE
    half = 0.5 / np.sqrt(a * a / ((2.0 * a) ** 2 * (2.0 * a + 1.0)))  # half the support of Beta(a, a) per sd
    ends = [(lo, -1.0)] * (lo > -1.0) + [(hi, 1.0)] * (hi < 1.0)
    normals, betas = [], []
    for end, direction in ends:
        for k in offsets:
            for w in widths:
                center = float(np.clip(end + direction * k * w, -1.0, 1.0))
                if (center, w) not in normals:
                    normals.append((center, w))
            for w in beta_widths:
                center = end + direction * k * w
                support = (max(center - half * w, -1.0), min(center + half * w, 1.0))
                if support[1] - support[0] >= 0.5 * half * w and support not in betas:
                    betas.append(support)
    rows = [truncated_normal_moments(c, w, d) for c, w in normals]
    rows += [beta_moments(a, a, *support, d) for support in betas]
    return np.stack(rows) if rows else np.zeros((0, d + 1))


def get_atlas(
    lower: float,
    upper: float,
    degree: int,
    references: np.ndarray | None = None,
    *,
    cache: CertificateCache | None | bool = None,
    solve: bool | Solver = True,
    executor=None,
) -> Atlas:
    r"""The atlas for $K = [l, u]$ and degree $d$, each member from the cache or solved.

    **Arguments:**

    - `lower`, `upper`, `degree`: as for `get_certificate`.
    - `references`: `(M, d + 1)` Chebyshev moments of the reference laws;
      `None` for `default_references`, an empty array for the paper's certificate alone.
    - `cache`, `solve`: as for `get_certificate`; `executor`: where the misses are
      solved (`get_certificates`). A member that fails to fit raises `SolverError`.

    **Returns:** an `Atlas` of `M + 1` members.
    """
    lo, hi = check_interval(lower, upper)
    d = check_degree(degree)
    refs = default_references(lo, hi, d) if references is None else np.asarray(references, dtype=np.float64)
    if refs.ndim != 2 or refs.shape[1] != d + 1:
        raise MomriskError(f"references must have shape (M, degree + 1) = (M, {d + 1}), got {refs.shape}")
    from ._bulk import get_certificates

    members = get_certificates([(lo, hi, d, None)] + [(lo, hi, d, r) for r in refs], cache=cache, solve=solve,
                               executor=executor, label=f"atlas, degree {d}")
    return Atlas(tuple(members))
