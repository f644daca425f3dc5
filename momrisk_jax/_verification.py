r"""Exact minima of Chebyshev series on intervals, and the lift that makes a certificate feasible.

A certificate is only as good as the check after its solve. For $p = \sum_k c_k T_k$
the minimum on $[a, b]$ is attained at $a$, $b$ or a root of $p'$ inside, so the
check evaluates $p$ at both ends and at *all* roots of $p'$ (from the Chebyshev
companion matrix), never on a grid, and subtracts a worst-case bound on the
rounding of the evaluation. A polynomial found short of its constraints is lifted
by the smallest constant that passes the same check (`verify_and_lift`).

numpy only; the offline solves and the certificate files both build on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.polynomial import chebyshev as C

from ._errors import MomriskError
from ._validation import EPS, finite_number, float_vector


def check_interval(lower: Any, upper: Any) -> tuple[float, float]:
    lo = finite_number(lower, "lower")
    hi = finite_number(upper, "upper")
    if lo < -1.0:
        raise MomriskError(f"lower must be >= -1 (K lives in scaled coordinates [-1, 1]), got {lo!r}")
    if hi > 1.0:
        raise MomriskError(f"upper must be <= 1 (K lives in scaled coordinates [-1, 1]), got {hi!r}")
    if lo > hi:
        raise MomriskError(f"empty interval: lower ({lo!r}) > upper ({hi!r}); swap lower and upper")
    return lo, hi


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


def evaluation_margin(c: np.ndarray) -> float:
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
    return 4.0 * (degree + 1) ** 2 * EPS * float(np.sum(np.abs(c)))


def critical_points(c: np.ndarray) -> np.ndarray:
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


def minimum_on(c: np.ndarray, critical: np.ndarray, a: float, b: float) -> float:
    # The minimum of p on [a, b] is at an end point or a critical point inside.
    t = np.concatenate([[a, b], np.clip(critical, a, b)])
    return float(np.min(C.chebval(t, c))) - evaluation_margin(c)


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
    c = float_vector(coeffs, "coeffs")
    a = finite_number(a, "a")
    b = finite_number(b, "b")
    if not -1.0 <= a <= b <= 1.0:
        raise MomriskError(f"need -1 <= a <= b <= 1, got a={a!r}, b={b!r}")
    return minimum_on(c, critical_points(c), a, b)


def deficit(
    c: np.ndarray,
    critical: np.ndarray,
    ge1: Sequence[tuple[float, float]],
    ge0: tuple[float, float],
) -> float:
    r"""$\max(-\min_{ge0} p,\ \max_I (1 - \min_I p))$: how far $p$ falls short."""
    short = -minimum_on(c, critical, *ge0)
    for a, b in ge1:
        short = max(short, 1.0 - minimum_on(c, critical, a, b))
    return short


def _check_intervals(intervals: Any, name: str) -> list[tuple[float, float]]:
    out = []
    for piece in intervals:
        try:
            a, b = piece
        except (TypeError, ValueError):
            raise MomriskError(f"{name} must be a sequence of (a, b) pairs, got {piece!r}") from None
        a, b = finite_number(a, name), finite_number(b, name)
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
    c = float_vector(coeffs, "coeffs")
    ge1 = _check_intervals(ge1_intervals, "ge1_intervals")
    (ge0,) = _check_intervals([ge0_interval], "ge0_interval")
    return lift(c, ge1, ge0)


def lift(
    c: np.ndarray,
    ge1: Sequence[tuple[float, float]],
    ge0: tuple[float, float] = (-1.0, 1.0),
    critical: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """`verify_and_lift` on checked input, reusing the critical points of `c` if known."""
    c = c.copy()
    if critical is None:
        critical = critical_points(c)
    total = 0.0
    for _ in range(8):
        short = deficit(c, critical, ge1, ge0)
        if short <= 0.0:
            return c, total
        # A hair more than the deficit: c_0 + step rounds, the margin grows with it,
        # and p is only evaluated to about eps * sum |c_k| (smaller steps may not show).
        step = short * (1.0 + 64.0 * c.size * EPS) + 4.0 * EPS * float(np.sum(np.abs(c)))
        c[0] += step
        total += step
    raise MomriskError(f"coeffs: could not lift the polynomial to feasibility (deficit {short:.3e} remains)")


# --- the same check, many polynomials at once ------------------------------------------


def _clenshaw(c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`chebval` row by row, `c` `(N, n)`, `t` `(N, m)`: the same operations in the same order, so the same bits."""
    if c.shape[1] == 1:
        return np.broadcast_to(c[:, :1], t.shape).copy()
    if c.shape[1] == 2:
        return c[:, :1] + c[:, 1:2] * t
    x2 = 2 * t
    c0, c1 = c[:, -2:-1], c[:, -1:]
    for i in range(3, c.shape[1] + 1):
        tmp = c0
        c0 = c[:, -i : c.shape[1] - i + 1] - c1
        c1 = tmp + c1 * x2
    return c0 + c1 * t


def _critical_points_many(c: np.ndarray) -> np.ndarray:
    """`critical_points` of each row of `c` `(N, n)`, whose last coefficient is nonzero; padded with -1 (harmless)."""
    n = c.shape[1]
    if n <= 1:
        return np.full((len(c), 0), -1.0)
    dc = C.chebder(c, axis=1)
    if n == 2:  # p' constant, nonzero: no critical point
        return np.full((len(c), 0), -1.0)
    if n == 3:  # chebroots of a line: -c0 / c1
        roots = (-dc[:, 0] / dc[:, 1])[:, None]
    else:
        m = n - 2
        # `chebcompanion`, rotated as `chebroots` takes it, for every row at once.
        mat = np.zeros((len(c), m, m))
        scl = np.array([1.0] + [np.sqrt(0.5)] * (m - 1))
        idx = np.arange(m - 1)
        mat[:, idx, idx + 1] = np.r_[np.sqrt(0.5), np.full(m - 2, 0.5)] if m > 1 else []
        mat[:, idx + 1, idx] = mat[:, idx, idx + 1]
        mat[:, :, -1] -= (dc[:, :-1] / dc[:, -1:]) * (scl / scl[-1]) * 0.5
        roots = np.sort(np.linalg.eigvals(mat[:, ::-1, ::-1]), axis=1)
    roots = np.real(roots)
    roots = np.where(np.isfinite(roots) & (np.abs(roots) <= 2.0), roots, -1.0)
    ddc = C.chebder(dc, axis=1)
    polished = roots.copy()
    for _ in range(2):
        slope = _clenshaw(ddc, polished)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = _clenshaw(dc, polished) / slope
        polished = np.where(np.isfinite(step) & (slope != 0.0), polished - step, polished)
        polished = np.clip(polished, -1.0, 1.0)
    return np.concatenate([roots, polished], axis=1)


def deficits(coeffs: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    r"""`deficit` of many polynomials at once: how far each falls short of $\ge 0$ on $[-1, 1]$ and $\ge 1$ on its pieces.

    **Arguments:**

    - `coeffs`: Chebyshev coefficients, `(N, d + 1)`.
    - `pieces`: each row's intervals where it must be $\ge 1$, `(N, k, 2)`; a piece
      with $a > b$ is no piece ($a = b$ is one point).

    **Returns:** `(N,)`, each $\max(-\min_{[-1, 1]} p,\ \max_I (1 - \min_I p))$, as
    `exact_minimum` bounds them: the ends and every root of $p'$, less the rounding
    margin $4 (d + 1)^2 \epsilon \sum |c_k|$. Rows are grouped by their actual degree
    (trailing zeros dropped, as `chebroots` does).
    """
    c = np.asarray(coeffs, dtype=np.float64)
    pieces = np.asarray(pieces, dtype=np.float64)
    nonzero = c != 0.0
    length = np.where(nonzero.any(axis=1), c.shape[1] - np.argmax(nonzero[:, ::-1], axis=1), 1)
    out = np.empty(len(c))
    for n in np.unique(length):
        rows = np.flatnonzero(length == n)
        cr = c[rows, :n]
        crit = _critical_points_many(cr)
        margin = 0.0 if n == 1 else 4.0 * n**2 * EPS * np.sum(np.abs(c[rows]), axis=1)

        def minimum(a, b):
            t = np.concatenate([a[:, None], b[:, None], np.clip(crit, a[:, None], b[:, None])], axis=1)
            return np.min(_clenshaw(cr, t), axis=1) - margin

        short = -minimum(np.full(len(rows), -1.0), np.full(len(rows), 1.0))
        for k in range(pieces.shape[1]):
            a, b = pieces[rows, k, 0], pieces[rows, k, 1]
            real = b >= a
            if real.any():
                short = np.where(real, np.maximum(short, 1.0 - minimum(a, np.where(real, b, a))), short)
        out[rows] = short
    return out


def integrals(coeffs: np.ndarray) -> np.ndarray:
    r"""`integral` of each row of `coeffs` `(N, d + 1)`."""
    c = np.asarray(coeffs, dtype=np.float64)
    ci = C.chebint(c, lbnd=-1.0, axis=1)
    return _clenshaw(ci, np.ones((len(c), 1)))[:, 0]
