r"""A Chebyshev series over a box, re-expanded on a grid of cells: the same polynomial, shorter series.

A state model's $E[p(z)]$ is one polynomial in the scaled shifts $t \in [-1, 1]^a$
(`Expectation`). Over the whole workspace it needs high orders (about 100 x 90 at
$d = 88$, 205 x 172 at $d = 200$), because it changes on the scale of the noise,
not of the workspace; over a cell an eighth as wide the same polynomial is a
series of orders about 35. So the series is split, once, into $G_i$ cells per
axis, each with its own Chebyshev coefficients in the cell's coordinates
$u \in [-1, 1]^a$, and a state reads only its cell's: a gather and a short series.

Offline (`split`): the cells are found by halving, level by level. Each cell's
series is restricted exactly to its $2^a$ halves: a polynomial of the parent's
orders is determined by its values on the tensor Lobatto grid of those orders, so
interpolating it there is exact up to rounding. The halves are then cut like every
expansion, where their dropped coefficients sum to at most `_CELL_TAIL`, which
sits above the rounding floor of re-expanded coefficients. A level stops the
descent when it saves too little (`_CELL_GAIN`) or would hold too much.

Rigour: with $f$ the parent's polynomial, $\tilde v$ its computed values on a
half's grid ($|\tilde v - f| \le \delta$), $\tilde C$ the computed coefficients and
$\rho \ge \max |\tilde v - V \tilde C|$ their residual on the grid (with the
rounding of that check), the interpolant of $\tilde v - f$ and of the residual are
bounded by the Lebesgue constant $\Lambda$ of the grid, so on the half
$|f - \sum_{\text{kept}} \tilde C_j T_j| \le \Lambda (\delta + \rho) + \sum_{\text{dropped}} |\tilde C_j|$.
Each level adds its bound; the caller adds the sum to its truncation.

Online (`locate`): the cell of a point and its coordinates in it, in JAX.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import numpy.polynomial.chebyshev as C
from jaxtyping import Array, Float, Int

from ._chebyshev import lobatto_compression
from ._errors import MomriskError
from ._validation import EPS

# A level of halving may drop coefficients summing to this (per series). Re-expanding
# a degree-200 series leaves a rounding floor of about 3e-12 over its ~5e4
# coefficients, which a smaller target could not cut; five levels add at most 5e-11,
# 5e-5 of a bound at risk 1e-6.
_CELL_TAIL = 1e-12
# Halve only while the floats a state reads per series drop by at least this factor.
_CELL_GAIN = 1.5
# At most this many levels (32 cells per axis) and this many floats in all (64 MiB).
_CELL_LEVELS = 5
_CELL_FLOATS = 1 << 23
# Below this many floats per series a state reads, cells are not worth a gather.
_CELL_MIN = 2048


def _lebesgue(n: int) -> float:
    # The Lebesgue constant of the n + 1 Chebyshev-Lobatto points is at most
    # (2/pi) log(n) + 1 (Ehlich & Zeller); 1.5 leaves a margin.
    return 2.0 / math.pi * math.log(n + 1) + 1.5


def _along(tensor: np.ndarray, matrix: np.ndarray, axis: int) -> np.ndarray:
    # sum_k tensor[..., k (at axis), ...] matrix[i, k]: the new index i at `axis`.
    return np.moveaxis(np.tensordot(tensor, matrix, axes=([axis], [1])), -1, axis)


def cut(tensor: np.ndarray, tail: float, orders: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    r"""Chebyshev series `(series, n_1 + 1, ..., n_a + 1)` cut at common orders.

    Each axis is cut at the lowest order whose dropped coefficients, over every other
    index, sum to at most `tail / a` for every series, or at the given `orders`
    (padded with zero coefficients where an order exceeds $n_i$). The sum of a
    series' dropped $|C|$ bounds its change anywhere in $[-1, 1]^a$ ($|T_j| \le 1$).

    **Returns:** `(kept, dropped)`: shape `(series, e_1 + 1, ..., e_a + 1)`, and each
    series' sum of dropped magnitudes.
    """
    axes = tensor.ndim - 1
    mags = np.abs(tensor)  # one copy, for the cut and for its tail
    if orders is None:
        orders = []
        for a in range(axes):
            along = mags.sum(axis=tuple(b + 1 for b in range(axes) if b != a))  # (series, n + 1)
            tails = np.cumsum(along[:, ::-1], axis=1)[:, ::-1]
            ok = np.append(tails.max(axis=0)[1:], 0.0) <= tail / axes
            orders.append(max(1, int(np.argmax(ok))))
    region = (slice(None), *(slice(0, e + 1) for e in orders))
    kept = tensor[region]
    # The dropped magnitudes summed themselves (not a difference of two large sums,
    # whose rounding can exceed the tail).
    mags[region] = 0.0
    dropped = mags.sum(axis=tuple(range(1, tensor.ndim)))
    kept = np.pad(kept, [(0, 0)] + [(0, e + 1 - k) for e, k in zip(orders, kept.shape[1:])])
    return kept, dropped


def evaluation_error(tensor: np.ndarray) -> np.ndarray:
    # A bound on the rounding of evaluating each series (series, *n + 1) at a point of
    # [-1, 1]^a by the recurrence (T_k off by at most 2 (k + 1)^2 eps) and a sum of
    # prod(n + 1) products.
    shape = tensor.shape[1:]
    weight = np.zeros(shape)
    for a, n in enumerate(shape):
        k = np.arange(n).reshape([-1 if b == a else 1 for b in range(len(shape))])
        weight = weight + 2.0 * (k + 1.0) ** 2
    weight = weight + 2.0 * sum(shape)
    return 1.01 * EPS * (np.abs(tensor) * weight).reshape(len(tensor), -1).sum(axis=1)


def _halve(cells: np.ndarray, counts: tuple[int, ...], tail: float) -> tuple[np.ndarray, float]:
    r"""Each cell's series `(cells, rows, *n + 1)` on its $2^a$ halves, cut: `(halves, bound)`.

    The halves are numbered as cells of the grid with `2 * counts` cells per axis
    (flat in C order); `bound` is the largest error on any half (see the module).
    """
    rows, shape = cells.shape[1], cells.shape[2:]
    a = len(shape)
    degrees = [n - 1 for n in shape]
    rules = [lobatto_compression(n) for n in degrees]
    back = [C.chebvander(nodes, n) for (nodes, _), n in zip(rules, degrees)]  # (points, coefficients)
    lebesgue = math.prod(_lebesgue(n) for n in degrees)
    delta = evaluation_error(cells.reshape(-1, *shape)).reshape(cells.shape[:2]).max(axis=1)  # per cell
    out = np.empty((len(cells), 2**a, rows, *shape))
    halves_bound = np.zeros((len(cells), 2**a))
    for h, b in enumerate(itertools.product((0, 1), repeat=a)):
        values = cells
        for i in range(a):
            # The half b_i of [-1, 1]: [-1, 0] or [0, 1], at its own Lobatto nodes.
            x = 0.5 * (rules[i][0] + (2 * b[i] - 1))
            values = _along(values, C.chebvander(x, degrees[i]), 2 + i)
        coefficients = values
        for i in range(a):
            coefficients = _along(coefficients, rules[i][1].T, 2 + i)
        check = coefficients
        for i in range(a):
            check = _along(check, back[i], 2 + i)
        flat = coefficients.reshape(-1, *shape)
        residual = np.abs(values - check).reshape(len(cells), rows, -1).max(axis=2)
        rho = residual + evaluation_error(flat).reshape(len(cells), rows)
        out[:, h] = coefficients
        halves_bound[:, h] = lebesgue * (delta[:, None] + rho).max(axis=1)
    # Halves to the finer grid's C order: cell (k_1..k_a), half (b_1..b_a) -> (2k_i + b_i).
    out = out.reshape(*counts, *(2,) * a, rows, *shape)
    out = out.transpose(*itertools.chain.from_iterable((i, a + i) for i in range(a)), *range(2 * a, out.ndim))
    out = out.reshape(-1, rows, *shape)
    kept, dropped = cut(out.reshape(-1, *shape), tail)
    dropped = dropped.reshape(-1, rows).max(axis=1)
    # halves_bound is in (cell, half) order; its max is all the caller needs.
    return kept.reshape(-1, rows, *kept.shape[1:]), float(halves_bound.max() + dropped.max())


def split(
    tensor: np.ndarray, counts: Sequence[int] | None = None, orders: Sequence[int] | None = None
) -> tuple[np.ndarray, tuple[int, ...], float] | None:
    r"""The series `tensor` (`(rows, *n + 1)`, on $[-1, 1]^a$) re-expanded on a grid of cells.

    **Arguments:**

    - `tensor`: Chebyshev coefficients, one series per row.
    - `counts`: the cells per axis, powers of two, equal along every axis (`None`:
      the level of halving that reads the fewest floats per state, if it saves at
      least a factor `_CELL_GAIN` at each step, within `_CELL_FLOATS`).
    - `orders`: cut the cells' series at these orders (padded where longer than
      computed); `None`: where the dropped tail is below `_CELL_TAIL`.

    **Returns:** `(cells, counts, bound)`: the series `(prod(counts), rows, *orders + 1)`
    (flat over the cells in C order), the counts, and a bound on the difference to
    `tensor`'s polynomial anywhere in any cell; or `None` where `counts` is `None`
    and no cells pay.
    """
    a = tensor.ndim - 1
    rows = tensor.shape[0]
    if counts is not None:
        counts = tuple(int(c) for c in counts)
        levels = int(round(math.log2(counts[0]))) if counts[0] >= 1 else -1
        if len(counts) != a or len(set(counts)) != 1 or levels < 0 or 2**levels != counts[0]:
            raise MomriskError(f"cells must be {a} equal powers of two (cells per axis, as Expectation.cells), got {counts}")
    cells, grid, bound = tensor[None], (1,) * a, 0.0
    best = (cells, grid, bound)
    cost = lambda t: math.prod(t.shape[2:])
    if counts is None and cost(cells) < _CELL_MIN:
        return None
    for _ in range(levels if counts is not None else _CELL_LEVELS):
        if counts is None and cells.size * 2**a > _CELL_FLOATS:
            break
        halves, extra = _halve(cells, grid, _CELL_TAIL)
        grid, bound = tuple(2 * g for g in grid), bound + extra
        if counts is None:
            if cost(halves) * _CELL_GAIN > cost(cells) or halves.size > _CELL_FLOATS:
                break
            best = (halves, grid, bound)
        cells = halves
    if counts is None:
        cells, grid, bound = best
        if grid == (1,) * a:
            return None
    if orders is not None:
        flat, dropped = cut(cells.reshape(-1, *cells.shape[2:]), 0.0, orders)
        cells, bound = flat.reshape(-1, rows, *flat.shape[1:]), bound + float(dropped.max(initial=0.0))
    return cells, grid, bound


def locate(t: Float[Array, " a"], counts: tuple[int, ...]) -> tuple[Int[Array, ""], Float[Array, " a"]]:
    r"""The cell of the scaled point `t` (in $[-1, 1]^a$) and its coordinates $u \in [-1, 1]^a$ there.

    Cell $k$ along an axis with $G$ cells covers $t \in [-1 + 2k/G, -1 + 2(k + 1)/G]$;
    points on an edge go to the upper cell, points outside to the nearest. The cell
    is a choice (no derivative); $u$ is affine in `t`.
    """
    g = np.asarray(counts, dtype=np.float64)
    y = (t + 1.0) * (0.5 * g)
    k = jnp.clip(jnp.floor(jax.lax.stop_gradient(y)), 0.0, g - 1.0)
    u = 2.0 * (y - k) - 1.0
    return jnp.ravel_multi_index(tuple(k.astype(jnp.int32)), counts, mode="clip"), u
