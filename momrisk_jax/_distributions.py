r"""Distributions with bounded support and their Gauss rules.

Each distribution knows its support $[\mathrm{low}, \mathrm{high}]$ and gives an
$n$-point rule $\sum_i w_i g(x_i) = E[g(x)]$ that is exact for every polynomial $g$
of degree $\le 2n - 1$ (`exact_degree(n)` says how far a rule of that size goes),
with positive weights summing to one and nodes inside the support. Rules come from
`scipy.special` where scipy has them (Legendre, Jacobi); the truncated normal is
discretised on a high-order Legendre rule over the part of [low, high] that holds
its mass, wherever that lies, and reduced to Gauss form by the Lanczos
(discretised Stieltjes) procedure; `moments` goes through the Hankel matrix of the
given moments (Golub–Welsch).
"""

from __future__ import annotations

import abc
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.special
from jaxtyping import ArrayLike

from ._errors import MomriskError, show
from ._validation import finite_number


def _interval(low, high) -> tuple[float, float]:
    low, high = finite_number(low, "low"), finite_number(high, "high")
    if not low < high:
        raise MomriskError(
            f"low must be < high (got low={low!r}, high={high!r}); "
            "for a point mass use discrete(values=[v])"
        )
    return low, high


def lanczos_rule(nodes, weights, n: int) -> tuple[np.ndarray, np.ndarray]:
    r"""The $n$-point Gauss rule of a discrete measure $\sum_j w_j \delta_{x_j}$.

    Lanczos with full reorthogonalisation on $\mathrm{diag}(x)$ started from
    $\sqrt{w}$ gives the Jacobi matrix of the measure; its eigenvalues and the
    squared first components of its eigenvectors are the Gauss nodes and weights
    (Golub–Welsch). This is the stable route; the moments $\sum_j w_j x_j^k$ are
    never formed. Needs at least $n$ distinct support points.

    **Arguments:**

    - `nodes`, `weights`: the measure, weights $\ge 0$ summing to one.
    - `n`: rule size.

    **Returns:** `(nodes, weights)` of the Gauss rule, each of shape `(n,)`.
    """
    x = np.asarray(nodes, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    # Centre and scale first so the recurrence runs on [-1, 1].
    c, h = 0.5 * (x.max() + x.min()), 0.5 * (x.max() - x.min())
    t = (x - c) / h
    q = np.sqrt(w / w.sum())
    basis = np.empty((n, x.size))
    alpha, beta = np.empty(n), np.empty(max(n - 1, 0))
    basis[0] = q
    for j in range(n):
        v = t * basis[j]
        alpha[j] = basis[j] @ v
        for _ in range(2):  # twice is enough (Kahan–Parlett)
            v -= basis[: j + 1].T @ (basis[: j + 1] @ v)
        if j + 1 < n:
            beta[j] = np.linalg.norm(v)
            if beta[j] <= 1e-13:
                raise MomriskError(
                    f"the measure has fewer than {n} distinct points; a {n}-point Gauss rule does not exist"
                )
            basis[j + 1] = v / beta[j]
    theta, vecs = scipy.linalg.eigh_tridiagonal(alpha, beta)
    return c + h * theta, vecs[0] ** 2


def _scaled_moments(m: np.ndarray, low: float, high: float) -> tuple[float, np.ndarray]:
    """`(R, moments of t = x / R)` with R = max(|low|, |high|), so t lies in [-1, 1].

    Only a scaling, no shift: shifting raw moments (a binomial transform) cancels
    terms of size 2^k and would destroy them before the Hankel matrix is formed.
    """
    r = max(abs(low), abs(high))
    return r, m / r ** np.arange(m.size)


def _hankel(mt: np.ndarray, n: int, offset: int = 0) -> np.ndarray:
    return mt[offset + np.add.outer(np.arange(n + 1), np.arange(n + 1))]


class Distribution(abc.ABC):
    """A probability distribution with bounded support `[low, high]`."""

    low: float
    high: float

    @abc.abstractmethod
    def gauss_rule(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """`(nodes, weights)` of a rule with at most `n` points, exact up to `exact_degree(n)`."""

    def exact_degree(self, n: int) -> int:
        """The polynomial degree up to which `gauss_rule(n)` is exact."""
        return 2 * n - 1

    @abc.abstractmethod
    def sample(self, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        """Independent samples of the distribution (for Monte Carlo)."""


@dataclasses.dataclass(frozen=True)
class Uniform(Distribution):
    low: float
    high: float

    def gauss_rule(self, n):
        x, w = scipy.special.roots_legendre(n)
        c, h = 0.5 * (self.high + self.low), 0.5 * (self.high - self.low)
        return c + h * x, w / w.sum()

    def sample(self, key, shape):
        return jax.random.uniform(key, shape, jnp.float64, self.low, self.high)


@dataclasses.dataclass(frozen=True)
class Beta(Distribution):
    a: float
    b: float
    low: float = 0.0
    high: float = 1.0

    def gauss_rule(self, n):
        # Beta(a, b) on [0, 1] is the Jacobi weight (1 - t)^(b-1) (1 + t)^(a-1) on [-1, 1].
        x, w = scipy.special.roots_jacobi(n, self.b - 1.0, self.a - 1.0)
        c, h = 0.5 * (self.high + self.low), 0.5 * (self.high - self.low)
        return c + h * x, w / w.sum()

    def sample(self, key, shape):
        u = jax.random.beta(key, self.a, self.b, shape, jnp.float64)
        return self.low + (self.high - self.low) * u


@dataclasses.dataclass(frozen=True)
class TruncatedNormal(Distribution):
    mean: float
    std: float
    low: float
    high: float

    def _standard_ends(self) -> tuple[float, float]:
        return (self.low - self.mean) / self.std, (self.high - self.mean) / self.std

    def gauss_rule(self, n):
        # The conditional density on [a, b] (standardised) relative to its largest value,
        # at the point m0 of [a, b] nearest the mean, is exp(-(t^2 - m0^2) / 2): below
        # e^-45 (3e-20) beyond |t| = sqrt(m0^2 + 90), so cut there, wherever [a, b]
        # lies (a cut at mean +- 9 std would drop all of a far-tail support). The factor
        # is formed relative to the peak, so it never underflows, and is integrated to
        # rounding error by a Legendre rule of 2n + 64 points (it changes by at most
        # e^-45 across the cut interval); then reduce to Gauss form.
        a, b = self._standard_ends()
        m0 = min(max(0.0, a), b)
        reach = 90.0 / (abs(m0) + math.sqrt(m0 * m0 + 90.0))  # sqrt(m0^2 + 90) - |m0|, no cancellation
        if m0 >= 0.0:
            lo, hi = max(a, -(m0 + reach)), min(b, m0 + reach)
        else:
            lo, hi = max(a, m0 - reach), min(b, -(m0 - reach))
        m = 2 * n + 64
        t, w = scipy.special.roots_legendre(m)
        t = 0.5 * (lo + hi) + 0.5 * (hi - lo) * t
        w = w * np.exp(-0.5 * (t - m0) * (t + m0))
        x = self.mean + self.std * t
        if n >= m:
            return x, w / w.sum()
        x, w = lanczos_rule(x, w / w.sum(), n)
        # Rounding in the reduction must not put a node outside the support.
        return np.clip(x, self.low, self.high), w

    def sample(self, key, shape):
        a, b = self._standard_ends()
        if a < 0.0 < b:
            # The mean inside: neither CDF difference cancels.
            t = jax.random.truncated_normal(key, a, b, shape, jnp.float64)
        else:
            t = _tail_normal(key, a, b, shape) if a >= 0.0 else -_tail_normal(key, -b, -a, shape)
        return jnp.clip(self.mean + self.std * t, self.low, self.high)


def _log_survival_difference(a: float, b: float) -> float:
    """log(Phi(-a) - Phi(-b)) for 0 <= a < b, in log space: finite however far out."""
    la, lb = scipy.special.log_ndtr(-a), scipy.special.log_ndtr(-b)
    return float(la + np.log1p(-np.exp(lb - la)))


def _tail_normal(key, a: float, b: float, shape) -> jax.Array:
    r"""Standard normal samples conditioned on $[a, b]$, $0 \le a < b \le \infty$.

    Inverse-CDF in log space: the target $\log \Phi(-x) = \log(\Phi(-a) - u(\Phi(-a) - \Phi(-b)))$
    is formed with `log_ndtr` and `log1p`, and solved by Newton's method on the concave,
    decreasing $\log \Phi(-x)$ (from the right of the root it converges monotonically).
    `1 - Phi(x)` never appears, so nothing underflows or collapses onto an end.
    """
    la = float(scipy.special.log_ndtr(-a))
    frac = -math.expm1(float(scipy.special.log_ndtr(-b)) - la)  # (Phi(-a) - Phi(-b)) / Phi(-a)
    u = jax.random.uniform(key, shape, jnp.float64, minval=0.0, maxval=1.0)
    target = la + jnp.log1p(-u * frac)
    # Start right of the root: log Phi(-x) <= -x^2/2 for x >= 0, so sqrt(-2 target) is.
    x = jnp.clip(jnp.sqrt(-2.0 * target), a, b)

    def newton(_, x):
        f = jax.scipy.special.log_ndtr(-x) - target
        # d/dx log Phi(-x) = -phi(x) / Phi(-x), formed in log space.
        slope = -jnp.exp(-0.5 * x * x - 0.5 * math.log(2.0 * math.pi) - jax.scipy.special.log_ndtr(-x))
        return jnp.clip(x - f / slope, a, b)

    return jax.lax.fori_loop(0, 30, newton, x)


@dataclasses.dataclass(frozen=True, eq=False)
class Discrete(Distribution):
    values: np.ndarray
    weights: np.ndarray
    low: float = dataclasses.field(init=False)
    high: float = dataclasses.field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "low", float(self.values.min()))
        object.__setattr__(self, "high", float(self.values.max()))

    def gauss_rule(self, n):
        if self.values.size <= n:
            return self.values, self.weights
        try:
            return lanczos_rule(self.values, self.weights, n)
        except MomriskError:
            # Atoms of tiny weight (1e-40) stop Lanczos early, though the measure has more
            # than n points: the atoms themselves are exact for every degree, only larger.
            return self.values, self.weights

    def exact_degree(self, n):
        # The measure itself is returned when it has at most n atoms: exact for all degrees.
        return 10**9 if self.values.size <= n else 2 * n - 1

    def sample(self, key, shape):
        idx = jax.random.choice(key, self.values.size, shape, p=jnp.asarray(self.weights))
        return jnp.asarray(self.values)[idx]


@dataclasses.dataclass(frozen=True, eq=False)
class Moments(Distribution):
    """A distribution known only through its raw moments $m_0 = 1, m_1, \\dots, m_k$."""

    moments: np.ndarray
    low: float
    high: float

    @property
    def max_nodes(self) -> int:
        # A k-node Gauss rule needs m_0 .. m_{2k-1} only (it is exact to degree 2k - 1).
        return self.moments.size // 2

    def _jacobi(self, n):
        # Golub–Welsch: the Jacobi matrix from the Cholesky factor R of the Hankel
        # matrix. Only R's first n rows are needed, which use m_0 .. m_{2n-1}: factor
        # the n x n Hankel matrix and solve for the last column, never touching m_{2n}.
        r, mt = _scaled_moments(self.moments, self.low, self.high)
        h = mt[np.add.outer(np.arange(n), np.arange(n + 1))]
        top = np.linalg.cholesky(h[:, :n]).T
        chol = np.column_stack([top, scipy.linalg.solve_triangular(top, h[:, n], trans="T")])
        d = np.diag(chol)
        alpha = np.empty(n)
        alpha[0] = chol[0, 1] / d[0]
        alpha[1:] = chol[1:n, 2 : n + 1].diagonal() / d[1:n] - chol[0 : n - 1, 1:n].diagonal() / d[0 : n - 1]
        return r, alpha, d[1:n] / d[0 : n - 1]

    def gauss_rule(self, n):
        n = min(n, self.max_nodes)
        r, alpha, beta = self._jacobi(n)
        theta, vecs = scipy.linalg.eigh_tridiagonal(alpha, beta)
        return r * theta, vecs[0] ** 2

    def exact_degree(self, n):
        return 2 * min(n, self.max_nodes) - 1

    def sample(self, key, shape):
        raise MomriskError(
            "a 'moments' distribution has no samples: Monte Carlo needs a full distribution "
            "(uniform, beta, truncated_normal or discrete)"
        )


def uniform(low, high) -> Uniform:
    """The uniform distribution on `[low, high]`."""
    return Uniform(*_interval(low, high))


def beta(a, b, low=0.0, high=1.0) -> Beta:
    """The Beta(a, b) distribution mapped affinely onto `[low, high]`."""
    a, b = finite_number(a, "a"), finite_number(b, "b")
    for name, v in (("a", a), ("b", b)):
        if v <= 0:
            raise MomriskError(f"{name} must be > 0 (a Beta shape parameter), got {v!r}")
    return Beta(a, b, *_interval(low, high))


def truncated_normal(mean, std, low, high) -> TruncatedNormal:
    """The normal distribution N(mean, std^2) conditioned on `[low, high]`."""
    mean, std = finite_number(mean, "mean"), finite_number(std, "std")
    if std <= 0:
        raise MomriskError(f"std must be > 0, got {std!r}")
    low, high = _interval(low, high)
    a, b = (low - mean) / std, (high - mean) / std
    # The mass in log space, on the side of the mean where it does not cancel: a support
    # 40 std out holds e^-800 of the mass, which is still a well-posed conditional law.
    log_mass = _log_survival_difference(a, b) if a >= 0 else (
        _log_survival_difference(-b, -a) if b <= 0 else 0.0)
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(log_mass)):
        raise MomriskError(
            f"[low, high] = [{low}, {high}] is {max(abs(a), abs(b)):.3g} std from the mean of N({mean}, {std}^2), "
            "too far for float64; move mean closer or widen std"
        )
    return TruncatedNormal(mean, std, low, high)


def discrete(values, weights=None) -> Discrete:
    """The distribution taking `values[i]` with probability proportional to `weights[i]`."""
    try:
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise MomriskError(f"values must be a list of numbers, got {show(values)}") from None
    if v.ndim != 1 or v.size == 0:
        raise MomriskError("values must be a non-empty list of numbers")
    if not np.all(np.isfinite(v)):
        raise MomriskError("values must be finite")
    if weights is None:
        w = np.full(v.size, 1.0 / v.size)
    else:
        try:
            w = np.asarray(weights, dtype=np.float64)
        except (TypeError, ValueError):
            raise MomriskError(f"weights must be a list of numbers, got {show(weights)}") from None
        if w.shape != v.shape:
            raise MomriskError(f"weights must have one entry per value ({v.size}), got {w.size}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
            raise MomriskError("weights must be finite, >= 0, and sum to a positive number")
        w = w / w.sum()
    keep = w > 0
    v, w = v[keep], w[keep]
    # Merge repeated values: a Gauss rule needs distinct atoms.
    uniq, inv = np.unique(v, return_inverse=True)
    return Discrete(uniq, np.bincount(inv, weights=w))


def from_moments(moments, low, high) -> Moments:
    """A distribution on `[low, high]` given by its raw moments `[m_0 = 1, m_1, ..., m_k]`.

    The moments must be those of some probability distribution on `[low, high]`:
    the Hankel matrix $(m_{i+j})$ and the localising matrix of
    $(\\mathrm{high} - x)(x - \\mathrm{low})$ must be positive semidefinite.
    """
    try:
        m = np.asarray(moments, dtype=np.float64)
    except (TypeError, ValueError):
        raise MomriskError(f"moments must be a list of numbers, got {show(moments)}") from None
    if m.ndim != 1 or m.size < 3:
        raise MomriskError("moments must list at least m_0, m_1, m_2")
    if not np.all(np.isfinite(m)):
        raise MomriskError("moments must be finite")
    if abs(m[0] - 1.0) > 1e-12:
        raise MomriskError(f"moments[0] must be 1 (total probability), got {show(m[0])}")
    low, high = _interval(low, high)
    dist = Moments(m, low, high)
    r, mt = _scaled_moments(m, low, high)
    k = m.size - 1
    lo, hi = low / r, high / r
    hankel = _hankel(mt, k // 2)
    # Localising matrix of (hi - t)(t - lo) >= 0.
    nl = (k - 2) // 2
    loc = (hi + lo) * _hankel(mt, nl, 1) - hi * lo * _hankel(mt, nl) - _hankel(mt, nl, 2)
    tol = 1e-12 * max(1.0, np.abs(mt).max())
    if np.linalg.eigvalsh(hankel).min() < -tol or (nl >= 0 and np.linalg.eigvalsh(loc).min() < -tol):
        raise MomriskError(
            f"moments are not the moments of any probability distribution on [{low}, {high}] "
            "(their Hankel or localising matrix is not positive semidefinite)"
        )
    try:
        x, w = dist.gauss_rule(dist.max_nodes)
    except np.linalg.LinAlgError:
        x = None
    # Raw moments are ill-conditioned (a Hankel matrix of order n has condition number
    # growing exponentially in n): accept the rule only if it reproduces what was given.
    j = np.arange(2 * dist.max_nodes)
    ok = x is not None and np.all(np.abs((w[:, None] * (x[:, None] / r) ** j).sum(0) - mt[j]) <= 1e-9)
    ok = ok and np.all((x >= low - 1e-9 * r) & (x <= high + 1e-9 * r))
    if not ok:
        raise MomriskError(
            f"moments: a Gauss rule reproducing these {m.size} moments cannot be built in float64 "
            "(the Hankel matrix is singular or too ill-conditioned: a distribution with few atoms, "
            "or too many raw moments); give fewer moments, or discrete(values, weights) for atoms"
        )
    return dist


def gaussian_tail_mass(k: ArrayLike) -> float:
    r"""$P(\xi \notin \prod_i [-k_i, k_i])$ for $\xi \sim N(0, I)$, one $k_i$ per dimension.

    Computed as $-\mathrm{expm1}(\sum_i \log(1 - \mathrm{erfc}(k_i / \sqrt 2)))$, so a tail
    of $10^{-20}$ is not lost to the cancellation in $1 - \prod_i \mathrm{erf}(k_i/\sqrt 2)$.

    **Arguments:**

    - `k`: the half-widths of the box in standard deviations, shape `(n,)` (or a scalar
      for one dimension); each $\ge 0$.

    **Returns:** the tail mass, a float in $[0, 1]$.
    """
    k = np.atleast_1d(np.asarray(k, dtype=np.float64))
    if k.ndim != 1 or not np.all(np.isfinite(k)) or np.any(k < 0):
        raise MomriskError("gaussian_tail_mass: k must be finite and >= 0, a scalar or a 1-D array")
    return float(-np.expm1(np.sum(np.log1p(-scipy.special.erfc(k / np.sqrt(2.0))))))


# The name of the release before (`momrisk_jax.moments` read as if it computed moments).
moments = from_moments
