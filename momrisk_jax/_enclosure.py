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
from collections.abc import Mapping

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


def _corner_min(b: np.ndarray) -> float:
    # Corner Bernstein coefficients are the polynomial's values at the box corners.
    return float(b[np.ix_(*[[0, -1]] * b.ndim)].min())


def _minimum(dense: np.ndarray, lo: np.ndarray, hi: np.ndarray, atol: float, max_boxes: int) -> float:
    """A rigorous lower bound within about `atol` of $\\min P$ over the box (before rounding margin)."""
    b = _bernstein(dense, lo, hi)
    best = _corner_min(b)  # an attained value: an upper bound on the minimum
    heap = [(b.min(), 0, lo, hi)]
    # Boxes dropped because they cannot beat `best` by more than atol still bound the
    # minimum from below: the answer is the least lower bound over all leaves.
    dropped = np.inf
    count = 1
    while heap:
        lower, _, blo, bhi = heap[0]
        if best - lower <= atol or count >= max_boxes:
            return min(lower, dropped)
        heapq.heappop(heap)
        axis = int(np.argmax(bhi - blo))
        mid = 0.5 * (blo[axis] + bhi[axis])
        for a, c in ((blo[axis], mid), (mid, bhi[axis])):
            clo, chi = blo.copy(), bhi.copy()
            clo[axis], chi[axis] = a, c
            cb = _bernstein(dense, clo, chi)
            best = min(best, _corner_min(cb))
            if cb.min() < best - atol:
                heapq.heappush(heap, (cb.min(), count, clo, chi))
            else:
                dropped = min(dropped, cb.min())
            count += 1
    return dropped


def enclosure(
    poly, box: Mapping[str, tuple[float, float]], *, rtol: float = 1e-10, max_boxes: int = 2000
) -> tuple[float, float]:
    r"""A rigorous interval $[a, b] \supseteq \{P(x) : x \in \mathrm{box}\}$, tight to about `rtol`.

    **Arguments:**

    - `poly`: a `Polynomial`.
    - `box`: `{name: (low, high)}` for every variable of `poly`.
    - `rtol`: target gap, relative to $\sum |a_J| \max|x|^J$ (the size of $P$ on the box).
    - `max_boxes`: subdivision budget per part; past it the bound is still rigorous, only looser.

    **Returns:** `(a, b)`.
    """
    missing = [v for v in poly.variables if v not in box]
    if missing:
        raise MomriskError(f"no support known for variable(s) {missing}")
    const, parts = poly.separable_parts()
    lo_total = hi_total = float(const)
    margin = 0.0
    for part in parts:
        lo = np.array([box[v][0] for v in part.variables], dtype=np.float64)
        hi = np.array([box[v][1] for v in part.variables], dtype=np.float64)
        dense = _dense(part)
        absmax = np.maximum(np.abs(lo), np.abs(hi))
        size = float(np.sum(np.abs(part.coeffs) * np.prod(absmax ** part.exponents, axis=1)))
        atol = rtol * size
        lo_total += _minimum(dense, lo, hi, atol, max_boxes)
        hi_total -= _minimum(-dense, lo, hi, atol, max_boxes)
        # Each Bernstein coefficient is a sum of at most prod(n_i + 1)^2 terms of size <= size.
        margin += 8.0 * dense.size * EPS * size
    margin += 4.0 * EPS * (abs(lo_total) + abs(hi_total))
    return lo_total - margin, hi_total + margin
