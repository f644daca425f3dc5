r"""Rigorous enclosures of a polynomial's range over a box (Assumption 3 of the paper).

The range of $P$ over the support box decides the affine map of $z = P$ into
$[-1, 1]$, so its tightness decides the width of the bounds. Two facts make it
tight:

1. For $P = c + \sum_g f_g$ with parts $f_g$ in disjoint sets of variables, the
   range over a box is *exactly* $c + \sum_g \mathrm{range}(f_g)$.
2. For each part, the Bernstein coefficients of $f_g$ on a box enclose its range
   there, the corner coefficients are attained values, and the gap closes
   quadratically under subdivision. Branch and bound on the box with the lowest
   Bernstein minimum gives a rigorous lower bound within `rtol` of the true minimum.

Rounding in the Bernstein transform is covered by an explicit outward margin.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from fractions import Fraction

import numpy as np
import scipy.special

from ._errors import MomriskError
from ._validation import EPS




def _dense(poly) -> np.ndarray:
    """The coefficient tensor `A[j_1, ..., j_k]` of $\\sum_J A_J x^J$."""
    shape = tuple(poly.exponents.max(axis=0) + 1) if poly.exponents.size else ()
    dense = np.zeros(shape)
    np.add.at(dense, tuple(poly.exponents.T), poly.coeffs)
    return dense


def _along(tensor: np.ndarray, matrix: np.ndarray, axis: int) -> np.ndarray:
    return np.moveaxis(np.tensordot(matrix, tensor, axes=([1], [axis])), 0, axis)


def bernstein_matrix(n1: int, lo: float, hi: float) -> np.ndarray:
    r"""The map from the monomial coefficients of a degree-$(n_1 - 1)$ polynomial on $[lo, hi]$ to its Bernstein ones.

    Substitute $x = lo + (hi - lo) t$, then
    $b_i = \sum_{j \le i} \binom{i}{j} / \binom{n}{j} \, a'_j$ for the coefficients $a'$ in $t$.
    """
    j = np.arange(n1)
    binom = scipy.special.comb(j[None, :], j[:, None])  # C(j, k) at [k, j]
    width = hi - lo
    with np.errstate(invalid="ignore"):
        power = np.where(j[None, :] >= j[:, None], lo ** np.clip(j[None, :] - j[:, None], 0, None), 0.0)
    shift = binom * power * width ** j[:, None]
    to_bernstein = np.where(
        j[:, None] >= j[None, :], scipy.special.comb(j[:, None], j[None, :]) / scipy.special.comb(n1 - 1, j[None, :]), 0.0
    )
    return to_bernstein @ shift


def _bernstein(dense: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    r"""Bernstein coefficients of the polynomial on the box $\prod_i [lo_i, hi_i]$ (`bernstein_matrix` per axis)."""
    out = dense
    for axis, n1 in enumerate(dense.shape):
        out = _along(out, bernstein_matrix(n1, lo[axis], hi[axis]), axis)
    return out


def _corner_min(b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, np.ndarray]:
    # Corner Bernstein coefficients are the polynomial's values at the box corners.
    corners = b[np.ix_(*[[0, -1]] * b.ndim)]
    index = np.unravel_index(int(np.argmin(corners)), corners.shape)
    return float(corners[index]), np.where(np.array(index, dtype=bool), hi, lo)


def _minimum(
    dense: np.ndarray, lo: np.ndarray, hi: np.ndarray, atol: float, max_boxes: int
) -> tuple[float, float, np.ndarray]:
    """`(bound, best, point)`: a rigorous lower bound within about `atol` of $\\min P$ over
    the box (before rounding margin), and the least value found at a box corner, `point`."""
    b = _bernstein(dense, lo, hi)
    best, point = _corner_min(b, lo, hi)  # an attained value: an upper bound on the minimum
    heap = [(b.min(), 0, lo, hi)]
    # Boxes dropped because they cannot beat `best` by more than atol still bound the
    # minimum from below: the answer is the least lower bound over all leaves.
    dropped = np.inf
    count = 1
    while heap:
        lower, _, blo, bhi = heap[0]
        if best - lower <= atol or count >= max_boxes:
            return min(lower, dropped), best, point
        heapq.heappop(heap)
        axis = int(np.argmax(bhi - blo))
        mid = 0.5 * (blo[axis] + bhi[axis])
        for a, c in ((blo[axis], mid), (mid, bhi[axis])):
            clo, chi = blo.copy(), bhi.copy()
            clo[axis], chi[axis] = a, c
            cb = _bernstein(dense, clo, chi)
            corner, where = _corner_min(cb, clo, chi)
            if corner < best:
                best, point = corner, where
            if cb.min() < best - atol:
                heapq.heappush(heap, (cb.min(), count, clo, chi))
            else:
                dropped = min(dropped, cb.min())
            count += 1
    return dropped, best, point


# --- exact arithmetic: extremes attained at float points, proven ------------------------
# Rational arithmetic is exact but slow: only small parts, and a few boxes each.
_EXACT_MAX_COEFFICIENTS = 1024
_EXACT_MAX_BOXES = 16


def _bernstein_exact(dense: np.ndarray, lo, hi) -> np.ndarray:
    """`_bernstein` in rational arithmetic (`dense` an object array of `Fraction`s)."""
    out = dense
    for axis, n1 in enumerate(dense.shape):
        a, w = lo[axis], hi[axis] - lo[axis]
        matrix = np.empty((n1, n1), dtype=object)
        for i in range(n1):  # Bernstein index
            for j in range(n1):  # monomial degree: x^j = sum_k C(j, k) a^(j-k) w^k t^k
                matrix[i, j] = sum(
                    (Fraction(math.comb(i, k), math.comb(n1 - 1, k)) * math.comb(j, k) * a ** (j - k) * w**k
                     for k in range(min(i, j) + 1)),
                    Fraction(0),
                )
        out = _along(out, matrix, axis)
    return out


def _value_exact(dense: np.ndarray, point) -> Fraction:
    total = Fraction(0)
    for index in zip(*np.nonzero(dense)):
        total += dense[index] * math.prod(point[i] ** int(e) for i, e in enumerate(index))
    return total


def _round(value: Fraction, direction: float) -> float:
    """The float nearest `value` on the side `direction` (-inf: <= value, inf: >= value)."""
    f = float(value)
    if (direction < 0 and Fraction(f) > value) or (direction > 0 and Fraction(f) < value):
        f = float(np.nextafter(f, direction))
    return f


def _proven_minimum(dense: np.ndarray, lo: np.ndarray, hi: np.ndarray, point: np.ndarray) -> Fraction | None:
    """$\\min P$ over the box, exactly, if it is attained at the float point `point`; else None.

    $P(\\text{point})$ is computed exactly; it is the minimum if the exact Bernstein
    coefficients of $P$ on every box of a subdivision are at least it (the Bernstein
    coefficients enclose the range). The subdivision halves the widest side, like the
    float search, so a minimum at a corner of one of its boxes is found.
    """
    if dense.size > _EXACT_MAX_COEFFICIENTS:
        return None
    exact = np.vectorize(Fraction, otypes=[object])(dense)
    target = _value_exact(exact, [Fraction(x) for x in point])
    boxes = [(lo, hi)]
    count = 1
    while boxes:
        blo, bhi = boxes.pop()
        b = _bernstein_exact(exact, [Fraction(x) for x in blo], [Fraction(x) for x in bhi])
        if min(b.flat) >= target:
            continue
        count += 2
        if count > _EXACT_MAX_BOXES:
            return None
        axis = int(np.argmax(bhi - blo))
        mid = 0.5 * (blo[axis] + bhi[axis])
        if not blo[axis] < mid < bhi[axis]:
            return None
        for a, c in ((blo[axis], mid), (mid, bhi[axis])):
            clo, chi = blo.copy(), bhi.copy()
            clo[axis], chi[axis] = a, c
            boxes.append((clo, chi))
    return target


def _enclose(poly, box, rtol: float, max_boxes: int, proven: bool) -> tuple[float, float]:
    missing = [v for v in poly.variables if v not in box]
    if missing:
        raise MomriskError(f"no support known for variable(s) {missing}")
    const, parts = poly.separable_parts()
    # The parts' bounds are summed exactly and rounded outward once.
    lo_total = hi_total = Fraction(float(const))
    for part in parts:
        lo = np.array([box[v][0] for v in part.variables], dtype=np.float64)
        hi = np.array([box[v][1] for v in part.variables], dtype=np.float64)
        dense = _dense(part)
        absmax = np.maximum(np.abs(lo), np.abs(hi))
        size = float(np.sum(np.abs(part.coeffs) * np.prod(absmax ** part.exponents, axis=1)))
        atol = rtol * size
        # Each Bernstein coefficient is a sum of at most prod(n_i + 1)^2 terms of size <= size.
        margin = Fraction(8.0 * dense.size * EPS * size)
        for sign in (1.0, -1.0):
            bound, best, point = _minimum(sign * dense, lo, hi, atol, max_boxes)
            end = None
            # Only a search that closed its gap to rounding level can have found an
            # attained minimum worth proving.
            if proven and best - bound <= 64.0 * dense.size * EPS * size:
                end = _proven_minimum(sign * dense, lo, hi, point)
            end = Fraction(bound) - margin if end is None else end
            if sign > 0:
                lo_total += end
            else:
                hi_total -= end
    if not proven:
        # Room for rounding when P and the scaled z = (P - c) / h are evaluated at nodes.
        pad = Fraction(4.0 * EPS * (abs(float(lo_total)) + abs(float(hi_total))))
        lo_total, hi_total = lo_total - pad, hi_total + pad
    return _round(lo_total, -math.inf), _round(hi_total, math.inf)


def enclosure(
    poly, box: Mapping[str, tuple[float, float]], *, rtol: float = 1e-10, max_boxes: int = 2000
) -> tuple[float, float]:
    r"""A rigorous interval $[a, b] \supseteq \{P(x) : x \in \mathrm{box}\}$, tight to about `rtol`.

    The ends lie outside the range by a rounding margin.

    **Arguments:**

    - `poly`: a `Polynomial`.
    - `box`: `{name: (low, high)}` for every variable of `poly`.
    - `rtol`: target gap, relative to $\sum |a_J| \max|x|^J$ (the size of $P$ on the box).
    - `max_boxes`: subdivision budget per part; past it the bound is still rigorous, only looser.

    **Returns:** `(a, b)`.
    """
    return _enclose(poly, box, rtol, max_boxes, proven=False)


def proven_extremes(
    poly, box: Mapping[str, tuple[float, float]], *, rtol: float = 1e-10, max_boxes: int = 2000
) -> tuple[float, float]:
    r"""Rigorous $a \le \min P$ and $b \ge \max P$ over the box, with no margin where provable.

    An extreme attained at a float point (a corner of the box, or of a box of the
    bisection: an atom at an end of a support, a vertex of a parabola at a dyadic
    point) is proven in rational arithmetic and returned rounded outward to the
    nearest float, so usually exactly. Otherwise the end is `enclosure`'s.
    A constraint end at or beyond these cuts off no probability: the scaling maps it
    to $\pm 1$ instead of leaving a sliver of the complement that holds no mass.

    **Arguments:** as for `enclosure`.

    **Returns:** `(a, b)`, inside `enclosure`'s interval.
    """
    return _enclose(poly, box, rtol, max_boxes, proven=True)
