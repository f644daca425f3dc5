r"""Chebyshev moments $E[T_k(z)]$ of $z = (P(v) - c)/h$, exactly and stably.

Exactness: every variable $v$ gets a Gauss rule of its own distribution that is
exact for degree $\deg_v(P) \cdot d$, the degree of $T_k(z)$, $k \le d$, in $v$.
The tensor product of these rules then integrates every $T_k(z)$ exactly.

Stability: $T_k$ is evaluated at the nodes by its recurrence, so no monomial moment
of $z$ (whose conversion to the Chebyshev basis cancels terms of size $2^k$) is
ever formed.

Size: the full tensor rule has $\prod_v (\deg_v P \cdot d / 2 + 1)$ nodes. When
$P = c + \sum_g f_g$ splits into parts in disjoint variables, $z$ is a sum of
independent terms, and only the first $d$ moments of each partial sum matter. So
the parts are convolved one at a time and, between convolutions, each measure is
replaced by the signed measure on the $d + 1$ Chebyshev–Lobatto points of its
range with the same moments up to order $d$ (`lobatto_compression`). The result is
the same to rounding error, at a cost of about $(d+1)^2$ nodes per part instead of
a product over all variables.

Online cost (`MomentPlan.expectation`, what the risk bounds use): parts in
variables that never move (no shift, no mixing: the obstacle's parameters) are
convolved once, when the plan is built. The bounds need only $E[p(z)]$ for the two
certificate polynomials $p$, not the moments: with the fixed parts integrated
into $p$, it is a polynomial of total degree $\le d$ in the scaled values of (at
most two groups of) the moving parts, so
$E[p(z)] = \sum_{jk} C_{jk} \mu^A_j \mu^B_k$ with the tensor $C$ computed once
and $\mu^A, \mu^B$ the groups' own Chebyshev moments. A group whose range is
narrow next to $z$'s has rapidly decaying $C_{jk}$ in its index; the expansion is
cut at the order where the dropped $\sum |C_{jk}|$ (a rigorous bound on the
error: every $|\mu_j| \le 1$) is below `_TAIL`, and the group's Gauss rules are
sized for that order. When each group moves with a single shift $s_g$ over a known
range, its moments are polynomials of known degree in $s_g$, so $E[p(z)]$ is a
polynomial in the shifts: it is interpolated once, exactly, on a Lobatto grid
and cut the same way, which leaves two short recurrences and a small tensor
contraction per state; where that series is long (it changes on the scale of the
noise, not of the workspace), it is re-expanded on a grid of cells, each a short
series (`_cells`), and a state reads its cell's. When instead one group moves with several shifts (a
polynomial coupling several state variables, such as Example 2), $E[p(z)]$ is a
polynomial in all of them; its coefficients are found without any expectation on
a grid of shifts: the values of $p(z)$ on a Lobatto grid of the box the variables
range over, turned into coefficients and averaged over the (independent) noise by
one matrix per axis (`MomentPlan._coupled_series`). Otherwise (a Gaussian
belief, whose loadings change with every state) the groups' rules are evaluated
per state; where each group is one part and there is one group (or the orders
are above `_UNROLL`), $E[p(z)]$ is summed at the nodes of one group by Clenshaw's
recurrence, with the other group's moments contracted into $C$, and differentiated
the same way (`_nodal_expectation`); else the groups' moments are contracted with
$C$ (`Expectation.contract`). The bound on
everything cut is reported (`Expectation.truncation`) for the caller to add.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Iterable, Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from numpy.polynomial import chebyshev as np_chebyshev

from . import _cells
from ._chebyshev import chebvander, chebyshev_moments, lobatto_compression
from ._distributions import Distribution
from ._enclosure import enclosure
from ._errors import MomriskError
from ._polynomial import PolynomialFunction

# Above this many tensor nodes a part is integrated in slices along its first
# variable, so memory stays at about CHUNK * (d + 1) floats.
_CHUNK = 1 << 16
# Expansions (see `Expectation`) are cut where the dropped tail is bounded by this.
# Below ~1e-14 the tail of the computed tensor is its own rounding noise, so a
# smaller target buys nothing; the bound is reported and added by the caller.
_TAIL = 1e-13
# Up to this degree the moment and Clenshaw recurrences are unrolled (see
# `_weighted_moments`, `_clenshaw`); compile time grows with it, to ~10 s at degree 400.
_UNROLL = 128
# ... and only for measures up to this many points: on large arrays the unrolled
# sums re-read every T_k once more, and one matrix product (`chebyshev_moments`)
# is several times faster (Example 2, d = 48: 2.0 s against 0.6 s).
_UNROLL_POINTS = 1 << 13
# Above `_UNROLL`, `_weighted_moments` reduces this many orders per pass.
_BLOCK = 16
# Above this many grid shifts the state series (see `Expectation`) is not formed:
# plan time and memory grow with it.
_SERIES_GRID = 1 << 18
# The coupled series (one group moving with several shifts, see `_coupled_series`)
# holds its coefficient tensor twice while it is built, this many floats each at
# most (1 GiB): Example 2 at d = 200 needs 2 x 381^3.
_COUPLED_FLOATS = 1 << 27


def check_x64() -> None:
    """Raise unless `jax_enable_x64` is on: certified bounds are computed in float64 only."""
    if not jax.config.jax_enable_x64:
        raise MomriskError(
            "momrisk-jax computes certified bounds in float64, but jax_enable_x64 is off. "
            "Enable it once at the start of your program: "
            "jax.config.update('jax_enable_x64', True) (or set JAX_ENABLE_X64=1)."
        )


def _weighted_moments(z: Float[Array, " n"], w: Float[Array, " n"], degree: int) -> Float[Array, " degree+1"]:
    r"""$\sum_i w_i T_k(z_i)$, $k = 0..d$: `chebyshev_moments`, faster for the nodes of one state.

    The recurrence's $w T_k$ are the operands of one variadic reduction, which XLA
    compiles to a single loop over the points with every $T_k$ and every partial
    sum in registers: no Vandermonde matrix is stored, no matrix product formed,
    and memory is read once. Separate sums (one per $k$) each made a pass of their
    own over a batch's nodes: a belief's moments at d = 40 under `vmap`, 47 points
    and order 23, ran 2-3x slower. Above `_UNROLL` orders the reduction runs in
    blocks of `_BLOCK` (a `scan`: one pass per block, compile time flat in the
    degree), where the Vandermonde matrix of `chebyshev_moments` took 14x longer
    (182 points, order 181, under `vmap`). Large point sets keep the matrix product.
    """
    if jnp.size(z) > _UNROLL_POINTS:
        return chebyshev_moments(z, w, degree)
    return _recomputed_moments(jnp.asarray(z), jnp.asarray(w), degree)


def _chebyshev_terms(z: Array, degree: int, second_kind: bool = False) -> list[Array]:
    # T_0..T_d (or U_0..U_d) at z, by the three-term recurrence.
    terms = [jnp.ones_like(z), (2.0 if second_kind else 1.0) * z][: degree + 1]
    while len(terms) <= degree:
        terms.append(2.0 * z * terms[-1] - terms[-2])
    return terms


def _sums(terms: Sequence[Array]) -> Array:
    # Every term summed over all its axes, in one variadic reduction.
    zero = (jnp.zeros((), terms[0].dtype),) * len(terms)
    add = lambda a, b: tuple(x + y for x, y in zip(a, b))
    return jnp.stack(jax.lax.reduce(tuple(terms), zero, add, tuple(range(terms[0].ndim))))


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _fused_moments(z: Array, w: Array, degree: int) -> Array:
    shape = jnp.broadcast_shapes(z.shape, w.shape)
    if degree <= _UNROLL:
        return _sums([jnp.broadcast_to(w * t, shape) for t in _chebyshev_terms(z, degree)])

    def block(carry, _):
        t_prev, t = carry
        terms = []
        for _ in range(_BLOCK):
            terms.append(jnp.broadcast_to(w * t_prev, shape))
            t_prev, t = t, 2.0 * z * t - t_prev
        return (t_prev, t), _sums(terms)

    _, out = jax.lax.scan(block, (jnp.ones_like(z), z), length=-(-(degree + 1) // _BLOCK))
    return out.ravel()[: degree + 1]


@_fused_moments.defjvp
def _fused_moments_jvp(degree, primals, tangents):
    # lax.reduce with a general computation has no derivative. The tangent
    # d mu_k = sum dw T_k + sum w dz k U_{k-1} is a plain (transposable) sum per k,
    # as autodiff of the unrolled sums would be; stacking the terms into matrices
    # instead compiled 4x slower (a belief's gradient at d = 128). Above `_UNROLL`:
    # autodiff of the matrix product.
    (z, w), (dz, dw) = primals, tangents
    value = _fused_moments(z, w, degree)
    if degree > _UNROLL:
        return value, jax.jvp(lambda z, w: chebyshev_moments(z, w, degree), (z, w), (dz, dw))[1]
    shape = jnp.broadcast_shapes(z.shape, w.shape)
    dw, wdz = jnp.broadcast_to(dw, shape), jnp.broadcast_to(w * dz, shape)
    U = _chebyshev_terms(z, degree - 1, second_kind=True) if degree else []
    tangent = [jnp.sum(dw * t) for t in _chebyshev_terms(z, degree)]
    tangent = [tangent[0]] + [dt + k * jnp.sum(wdz * u) for k, (dt, u) in enumerate(zip(tangent[1:], U), start=1)]
    return value, jnp.stack(tangent)


# Reverse mode saves nothing of the moments' forward pass but their inputs: the
# backward pass recomputes the T_k and U_k inside the fusion that consumes them. Saved,
# they are 2(d + 1) values per point: at d = 40, 2.2 MB per state of a per-state model's
# 1,681-point convolutions, so `vmap` of its gradient over 64 states ran from main memory
# at 830 us per state where 16 states took 450; recomputed, 64 states take 200-240.
_recomputed_moments = jax.checkpoint(
    _fused_moments, static_argnums=(2,), policy=jax.checkpoint_policies.nothing_saveable
)


def _clenshaw(x: Float[Array, "*n"], coeffs: Float[Array, "*r e+1"], second_kind: bool = False) -> Float[Array, "*r *n"]:
    r"""$\sum_j c_{\cdot j} T_j(x)$ (with `second_kind`, $\sum_j c_{\cdot j} U_j(x)$) at every point of `x`.

    Clenshaw's recurrence $b_j = c_j + 2 x b_{j+1} - b_{j+2}$ is backward stable for
    $|x| \le 1$; the sum is $b_0 - x b_1$ for $T$, and $b_0$ for $U$ (as $U_1 = 2x$).
    It is elementwise in `x`, so XLA fuses it into one loop over the points that
    keeps $b_{j+1}, b_{j+2}$ in registers: no $T_j(x)$ is ever stored. Unrolled up
    to `_UNROLL` terms (compile time); above, a `scan` of 16 steps per iteration,
    each iteration one fused loop (one step per iteration would be one pass over
    memory per term: several times slower for a belief at d = 200).

    **Returns:** shape `coeffs.shape[:-1] + x.shape`.
    """
    x, coeffs = jnp.asarray(x), jnp.asarray(coeffs)
    lead = coeffs.shape[:-1]
    y = 2.0 * x
    expand = lambda c: c.reshape(lead + (1,) * x.ndim)
    step = lambda b, c: (y * b[0] - b[1] + expand(c), b[0])
    b = (jnp.zeros(lead + x.shape, x.dtype),) * 2
    tail = jnp.moveaxis(coeffs[..., :0:-1], -1, 0)  # c_e .. c_1
    if len(tail) <= _UNROLL:
        for c in tail:
            b = step(b, c)
    else:
        b, _ = jax.lax.scan(lambda b, c: (step(b, c), None), b, tail, unroll=16)
    return (y if second_kind else x) * b[0] - b[1] + expand(coeffs[..., 0])


def _partner(tensor: Array, moments: Sequence[Array | None], g: int) -> Array:
    """`tensor` (shape `(r, e_1 + 1, ...)`) contracted with every group's moments but group g's: `(r, e_g + 1)`."""
    out = jnp.moveaxis(tensor, 1 + g, 1)
    for mu in [m for h, m in enumerate(moments) if h != g][::-1]:
        out = out @ mu
    return out


def _series_sum(xs: Sequence[Array], ws: Sequence[Array], tensor: Array) -> Float[Array, " r"]:
    r"""$E_i = \sum_{jk} C_{ijk} \mu^A_j \mu^B_k$ from each group's scaled values $x_g$ at its nodes and weights.

    With the moments of every group but one ($a$, the one whose moments cost most:
    nodes times order) contracted into $C$, this is
    $E_i = \sum_n w^a_n q_i(x^a_n)$ with $q_i = \sum_j P_{ij} T_j$: Clenshaw's
    recurrence at every node of $a$ (`_clenshaw`) and one product with the weights,
    in place of $e_a$ reductions over the nodes (the moments: on CPU, XLA runs each
    as a pass of its own over memory). With one group $P = C$: no moments at all.
    """
    moments = [None] * len(xs)
    a = max(range(len(xs)), key=lambda g: xs[g].size * (tensor.shape[1 + g] - 1))
    for g, (x, w) in enumerate(zip(xs, ws)):
        if g != a:
            moments[g] = _weighted_moments(x, w, tensor.shape[1 + g] - 1)
    return _clenshaw(xs[a], _partner(tensor, moments, a)) @ ws[a]


@jax.custom_jvp
def _nodal_expectation(xs: tuple[Array, ...], ws: tuple[Array, ...], tensor: Array) -> Float[Array, " r"]:
    r"""`_series_sum`, with its derivative in the scaled values written out (`_nodal_jvp`).

    $\partial E_i / \partial x^g_n = w^g_n q_i^{g\prime}(x^g_n)$, with $q^g$ the series
    in $x^g$ with the other groups' moments contracted in ($P$ of `_series_sum`), and
    $q' = \sum_{j \ge 1} j P_{ij} U_{j-1}$: one more recurrence per group. Reverse
    mode then keeps these $r$ numbers per node, where autodiff of the recurrence
    would keep every $b_j$ (or $T_j$) at every node. $E$ is linear in the tensor and
    in the weights, so their tangents are $E$ itself at the tangent.
    """
    return _series_sum(xs, ws, tensor)


def _is_zero(t) -> bool:
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


@functools.partial(_nodal_expectation.defjvp, symbolic_zeros=True)
def _nodal_jvp(primals, tangents):
    xs, ws, tensor = primals
    dxs, dws, dtensor = tangents
    orders = [n - 1 for n in tensor.shape[1:]]
    if len(xs) == 1:
        moments = [None]
        value = _series_sum(xs, ws, tensor)
    else:
        # Each group's slope needs the other's moments, so here every group's are
        # formed, and the value is their contraction (a multiply-and-sum: a product
        # of two batched operands is slow on CPU).
        moments = [_weighted_moments(x, w, k) for x, w, k in zip(xs, ws, orders)]
        value = jnp.sum(_partner(tensor, moments, 0) * moments[0], axis=-1)
    tangent = jnp.zeros_like(value)
    for g, (x, w, dx, k) in enumerate(zip(xs, ws, dxs, orders)):
        if _is_zero(dx) or k == 0:
            continue
        partner = _partner(tensor, moments, g)
        slope = _clenshaw(x, partner[:, 1:] * np.arange(1.0, k + 1.0), second_kind=True)
        # A product, not a multiply-and-sum: XLA on CPU then forms `slope` in one
        # loop and keeps it, where it would otherwise fuse the whole recurrence into
        # the reverse pass's sums over the nodes, which run it several times slower.
        tangent = tangent + slope @ (w * dx)
    # E is linear in the tensor and in each group's weights (rarely differentiated).
    if not _is_zero(dtensor):
        tangent = tangent + _nodal_expectation(xs, ws, dtensor)
    for g, dw in enumerate(dws):
        if not _is_zero(dw):
            tangent = tangent + _nodal_expectation(xs, ws[:g] + (dw,) + ws[g + 1 :], tensor)
    return value, tangent


class Part(eqx.Module):
    r"""One additively separable part $f_g$ of $P$ with the tensor Gauss rule over its inputs.

    The tensor axes are the independent *input* variables `variables` (rule
    `nodes[i]`, `weights[i]`). A variable $u$ of the polynomial is either an input
    itself, $u = \xi_u + s_u$, or, if listed in `mixing`, an affine mix of inputs,
    $u = s_u + \sum_b L_{ub} \xi_b$ over `mixing[u]`, with the shift $s_u$ and
    coefficients $L_{ub}$ supplied at evaluation time (the planned state and
    square-root covariance). `low`, `high` enclose $f_g$ over everything the
    shifts and coefficients may be.

    A pytree: names, exponents and rule sizes are structure; coefficients, nodes,
    weights and the enclosure are array leaves.
    """

    poly: PolynomialFunction
    variables: tuple[str, ...] = eqx.field(static=True)
    nodes: tuple[Float[Array, " n"], ...]
    weights: tuple[Float[Array, " n"], ...]
    low: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    high: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    mixing: tuple[tuple[str, tuple[str, ...]], ...] = eqx.field(static=True, default=())

    @property
    def size(self) -> int:
        return math.prod(n.size for n in self.nodes)

    def _values(self, shifts, loadings, first=None) -> Array:
        # Inputs as broadcastable grids; with `first`, axis 0 is one node (a slice).
        grids, k = {}, len(self.variables)
        for i, (b, x) in enumerate(zip(self.variables, self.nodes)):
            if first is not None:
                if i == 0:
                    grids[b] = first
                    continue
                i, k = i - 1, k - 1
            grids[b] = x.reshape((1,) * i + (-1,) + (1,) * (k - i - 1))
        values, mixing = {}, dict(self.mixing)
        for u in self.poly.variables:
            if u in mixing:
                values[u] = shifts.get(u, 0.0) + sum(c * grids[b] for c, b in zip(loadings[u], mixing[u]))
            else:
                values[u] = grids[u] + shifts.get(u, 0.0)
        shape = tuple(n.size for n in self.nodes[0 if first is None else 1 :])
        return jnp.broadcast_to(self.poly(values), shape).ravel()

    def _tensor_weights(self, start: int = 0) -> Array:
        w = jnp.ones(())
        for wi in self.weights[start:]:
            w = w[..., None] * wi
        return w.ravel()

    def points(self, shifts: Mapping[str, Array], loadings: Mapping[str, Array]) -> tuple[Array, Array]:
        """Values of $f_g$ at all tensor nodes and their weights, flattened."""
        return self._values(shifts, loadings), self._tensor_weights()

    def moments(self, shifts, loadings, center, halfwidth, degree: int) -> Array:
        r"""$\sum_i w_i T_k((f_g(x_i) - c)/h)$, $k \le d$, integrated in slices when large."""
        if self.size <= _CHUNK or len(self.variables) == 1:
            vals, w = self.points(shifts, loadings)
            return _weighted_moments((vals - center) / halfwidth, w, degree)
        w_rest = self._tensor_weights(1)

        def one(args):
            x0, w0 = args
            vals = self._values(shifts, loadings, first=x0)
            return w0 * _weighted_moments((vals - center) / halfwidth, w_rest, degree)

        return jax.lax.map(one, (self.nodes[0], self.weights[0])).sum(axis=0)

    def at_degree(self, distributions: Mapping[str, Distribution], degree: int) -> "Part":
        """The same part with Gauss rules exact for the moments up to `degree`."""
        return _part(self.poly, self.variables, distributions, degree, self.low, self.high, dict(self.mixing))


def _part(poly, inputs, distributions, degree, low, high, mixing) -> Part:
    fn = poly if isinstance(poly, PolynomialFunction) else poly.function
    # Degree of f in input b: each monomial prod u^e_u has degree sum_{u mixes b} e_u in b.
    degs = [
        max((sum(e for u, e in m if b in mixing.get(u, (u,))) for m in fn.monomials), default=0) for b in inputs
    ]
    rules = [rule_for(distributions[b], int(k) * degree, b) for b, k in zip(inputs, degs)]
    mix = tuple((u, tuple(mixing[u])) for u in fn.variables if u in mixing)
    nodes = tuple(jnp.asarray(r[0]) for r in rules)
    weights = tuple(jnp.asarray(r[1]) for r in rules)
    return Part(fn, tuple(inputs), nodes, weights, low, high, mix)


def _lobatto(moments_fn, low, high, degree: int):
    """The signed measure on the d + 1 Lobatto points of [low, high] with the same first d moments.

    `moments_fn(c, h)` returns the Chebyshev moments of the measure in the map (x - c)/h.
    """
    c, h = _center_halfwidth(low, high)
    nodes, inverse = lobatto_compression(degree)
    return c + h * jnp.asarray(nodes), jnp.asarray(inverse) @ moments_fn(c, h)


def _center_halfwidth(low, high):
    c = 0.5 * (high + low)
    # A range that is one point still gets a proper map: its values differ by rounding only.
    return c, jnp.maximum(0.5 * (high - low), 1e-12 * (1.0 + jnp.abs(c)))


def local_scaling(low: Float[Array, ""], high: Float[Array, ""], values: Float[Array, " n"]) -> tuple[Array, Array]:
    """`(c, h)`: the least $[c - h, c + h]$ holding the enclosure `[low, high]` and every value (no gradient from the values)."""
    pts = jax.lax.stop_gradient(values)
    return _center_halfwidth(jnp.minimum(low, jnp.min(pts)), jnp.maximum(high, jnp.max(pts)))


def _convolve(
    parts: Sequence[Part], degree: int, shifts, loadings, acc=None, compress_last: bool = False, own: bool = False
):
    """The measure of `acc` plus the sum of the parts' values, as `(values, weights, low, high)`.

    Convolved one part at a time; a part, and the running sum before the next part
    (and after the last with `compress_last`), is compressed onto d + 1 Lobatto
    points whenever it has more, which keeps the moments up to order d exact.
    With `own`, each part's range is that of its own points at these shifts (no
    gradient: the compressed moments do not depend on it), not the one planned
    for the whole workspace: then every Lobatto point lies within the range of
    the values, which keeps the moments stable in a scaling as narrow as that range.
    """
    d = degree
    for i, p in enumerate(parts):
        if own:
            vals, w = p.points(shifts, loadings)
            low, high = jax.lax.stop_gradient(jnp.min(vals)), jax.lax.stop_gradient(jnp.max(vals))
            if vals.size > d + 1:
                vals, w = _lobatto(lambda c, h, v=vals, u=w: _weighted_moments((v - c) / h, u, d), low, high, d)
        elif p.size > d + 1:
            vals, w = _lobatto(lambda c, h, p=p: p.moments(shifts, loadings, c, h, d), p.low, p.high, d)
            low, high = p.low, p.high
        else:
            vals, w = p.points(shifts, loadings)
            low, high = p.low, p.high
        if acc is None:
            acc = (vals, w, low, high)
        else:
            vals = (acc[0][:, None] + vals[None, :]).ravel()
            w = (acc[1][:, None] * w[None, :]).ravel()
            acc = (vals, w, acc[2] + low, acc[3] + high)
        if (i < len(parts) - 1 or compress_last) and acc[0].size > d + 1:
            vals, w, low, high = acc
            acc = (*_lobatto(lambda c, h: _weighted_moments((vals - c) / h, w, d), low, high, d), low, high)
    return acc


class MomentPlan(eqx.Module):
    r"""How to integrate $T_k(z)$, $k \le d$, for one polynomial: its parts and their rules.

    `moments` is a pure JAX function of the affine scaling and of optional shifts
    of the variables (the planned state). A pytree: the parts' rules and the fixed
    measure are leaves, so plans of one structure trace once.

    `parts` are the parts that move with the shifts or mixing coefficients;
    `fixed` is the measure of the sum of all other parts, `(values, weights)`
    with values in `fixed_range`, convolved (and compressed onto at most $d + 1$
    points) when the plan was built. `moving` names the variables that may be
    shifted (`None`: any). `shift_ranges` and `distributions` are what
    `expectation` needs to re-plan at lower orders; they are empty in the plans
    an `Expectation` keeps for evaluation.
    """

    parts: tuple[Part, ...]
    constant: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    degree: int = eqx.field(static=True)
    fixed: tuple[Float[Array, " n"], Float[Array, " n"]] | None = None
    # numpy, not jnp: a jnp default here would start a JAX backend at import.
    fixed_range: tuple[Float[Array, ""], Float[Array, ""]] = (np.zeros(()), np.zeros(()))
    moving: frozenset[str] | None = eqx.field(static=True, default=None)
    shift_ranges: tuple[tuple[str, float, float], ...] = eqx.field(static=True, default=())
    distributions: tuple[tuple[str, Distribution], ...] = eqx.field(static=True, default=(), repr=False)

    def for_evaluation(self) -> MomentPlan:
        """This plan without what only re-planning (`expectation`) reads: `shift_ranges`, `distributions`.

        Both are static fields: kept, plans of one structure but other laws or ranges
        would trace apart. A model that keeps a plan to evaluate keeps this one.
        """
        return dataclasses.replace(self, shift_ranges=(), distributions=())

    @property
    def low(self) -> Array:
        return self.constant + self.fixed_range[0] + sum(p.low for p in self.parts)

    @property
    def high(self) -> Array:
        return self.constant + self.fixed_range[1] + sum(p.high for p in self.parts)

    def _inputs(self, shifts, loadings) -> tuple[Mapping[str, Array], Mapping[str, Array]]:
        check_x64()
        shifts = {} if shifts is None else shifts
        loadings = {} if loadings is None else loadings
        self._check_moving(shifts, loadings)
        return shifts, loadings

    def _check_moving(self, shifts, loadings) -> None:
        if self.moving is None:
            return
        fixed = sorted((set(shifts) | set(loadings)) - self.moving)
        if fixed:
            raise MomriskError(
                f"shifts for {fixed}: the plan integrated these variables once, when it was built; "
                "list them in plan_moments(..., moving=) to shift them"
            )

    def moments(
        self,
        center: float = 0.0,
        halfwidth: float = 1.0,
        shifts: Mapping[str, Array] | None = None,
        loadings: Mapping[str, Array] | None = None,
    ) -> Float[Array, " degree+1"]:
        r"""$m_k = E[T_k((P - c)/h)]$ for $k = 0..d$.

        **Arguments:**

        - `center`, `halfwidth`: the affine map $z = (P - c)/h$; $z$ must lie in $[-1, 1]$
          on the plan's box.
        - `shifts`: `{name: scalar}` added to a variable (its distribution is then the
          noise around the shift). Shifts must stay inside the box the plan was built for.
        - `loadings`: `{name: vector}`, the mixing coefficients of each mixed variable over
          its inputs (its row of the square-root covariance, the inputs' loadings);
          bounded as planned.

        **Returns:** the Chebyshev moment vector, shape `(d + 1,)`.
        """
        shifts, loadings = self._inputs(shifts, loadings)
        d = self.degree
        if self.fixed is None and not self.parts:
            return chebvander((self.constant - center) / halfwidth, d)
        if self.fixed is None and len(self.parts) == 1:
            return self.parts[0].moments(shifts, loadings, center - self.constant, halfwidth, d)
        acc = None if self.fixed is None else (*self.fixed, *self.fixed_range)
        vals, w, _, _ = _convolve(self.parts, d, shifts, loadings, acc)
        return _weighted_moments((vals + self.constant - center) / halfwidth, w, d)

    def local_measure(
        self, shifts: Mapping[str, Array] | None = None, loadings: Mapping[str, Array] | None = None
    ) -> tuple[Float[Array, " n"], Float[Array, " n"]]:
        r"""`(values, weights)`: a discrete measure with the moments of $P$ up to order $d$ at these shifts.

        $\sum_i w_i f(v_i) = E[f(P)]$ for every polynomial $f$ of degree $\le d$, and
        every $v_i$ lies within the range of $P$'s own quadrature values (no point
        of a Lobatto compression outside it, see `_convolve`): so in any affine
        scaling that maps that range into $[-1, 1]$, $|T_k| \le 1$ at every point and
        the moments are exact and stable however narrow the scaling. At most
        $d + 1$ points (a larger rule is compressed onto the Lobatto points of its
        own range), so further scalings of it cost little.

        **Arguments:** `shifts`, `loadings`: as for `moments`.

        **Returns:** `values`, `weights`, each `(n,)`, $n \le d + 1$.
        """
        shifts, loadings = self._inputs(shifts, loadings)
        d = self.degree
        if self.fixed is None and not self.parts:
            return jnp.full(1, self.constant, dtype=jnp.float64), jnp.ones(1)
        acc = None if self.fixed is None else (*self.fixed, *self.fixed_range)
        vals, w, _, _ = _convolve(self.parts, d, shifts, loadings, acc, own=True)
        if vals.size > d + 1:
            low, high = jax.lax.stop_gradient(jnp.min(vals)), jax.lax.stop_gradient(jnp.max(vals))
            vals, w = _lobatto(lambda c, h: _weighted_moments((vals - c) / h, w, d), low, high, d)
        return vals + self.constant, w

    def local_moments(
        self,
        low: Float[Array, ""],
        high: Float[Array, ""],
        shifts: Mapping[str, Array] | None = None,
        loadings: Mapping[str, Array] | None = None,
    ) -> tuple[Float[Array, " degree+1"], Float[Array, ""], Float[Array, ""]]:
        r"""`(m, c, h)`: $m_k = E[T_k((P - c)/h)]$ with $z$ scaled over a state's own range.

        $[c - h, c + h]$ is the least interval holding `[low, high]` (an enclosure
        of $P$ at these shifts, e.g. `LocalSupport`) and every point of
        `local_measure`, so $|z| \le 1$ wherever $P$ can be, and the moments stay
        exact and stable for any width of $[c - h, c + h]$.

        **Arguments:** `low`, `high`: the enclosure; `shifts`, `loadings`: as for `moments`.

        **Returns:** the moments `(d + 1,)`, and $c$, $h$.
        """
        vals, w = self.local_measure(shifts, loadings)
        c, h = local_scaling(low, high, vals)
        return _weighted_moments((vals - c) / h, w, self.degree), c, h

    def _groups(self) -> list[tuple[Part, ...]]:
        # The bilinear form couples two groups; more moving parts are dealt out
        # alternately (small first) so the groups' rules stay of similar size.
        if len(self.parts) <= 2:
            return [(p,) for p in self.parts]
        return [self.parts[0::2], self.parts[1::2]]

    def expectation(
        self,
        coeffs,
        center: float = 0.0,
        halfwidth: float = 1.0,
        *,
        orders: Sequence[int] | None = None,
        coupled: bool | None = None,
        cells: Sequence[int] | bool | None = None,
    ) -> "Expectation":
        r"""$E[p_i((P - c)/h)]$ for the fixed Chebyshev series $p_i = \sum_k C_{ik} T_k$, $k \le d$.

        Much cheaper online than `coeffs @ moments(...)`: see `Expectation`.

        **Arguments:**

        - `coeffs`: shape `(r, d + 1)` (or `(d + 1,)`), the series' coefficients.
        - `center`, `halfwidth`: the affine map, as for `moments`.
        - `orders`: the expansion's orders, as reported by `Expectation.orders`
          (`None`: the lowest whose dropped tail is below `_TAIL`). Expectations
          built with the same orders, from plans of the same structure, have one
          pytree structure: they trace once and stack. Orders below the automatic
          ones cut more, and the larger tail is bounded and reported all the same.
        - `coupled`: for one moving group in several shifted variables (a
          non-separable polynomial of the state, no mixing), expand $E[p(z)]$ in
          all its shifts at once (`_coupled_series`). `None` (default): where its
          coefficient tensor fits (`_COUPLED_FLOATS`), else the groups' rules;
          `True`: always, raising `MomriskError` where it does not fit; `False`:
          never (the groups' tensor rules, evaluated per state).
        - `cells`: for an expansion in the shifts, re-expand it on a grid of cells,
          this many per axis (equal powers of two), each a short series
          (`_cells.split`); `orders` are then the cells' orders. `None` (default): the
          grid that reads the fewest floats per state, where one pays, unless `orders`
          is given (then none: pass both, as `Expectation.cells` and `.orders` report
          them, for the same structure); `False`: none.

        **Returns:** an `Expectation`, called as `expectation(shifts, loadings)`.
        """
        check_x64()
        coeffs = np.asarray(coeffs, dtype=np.float64)
        squeeze = coeffs.ndim == 1
        coeffs = np.atleast_2d(coeffs)
        d = self.degree
        if coeffs.shape[1] != d + 1:
            raise MomriskError(f"coeffs must have {d + 1} columns (degree {d}), got shape {coeffs.shape}")
        center, halfwidth = float(center), float(halfwidth)
        groups, scalings, values = self._grid_values(coeffs, center, halfwidth)
        names = self._series_names(groups)
        several = None if names is not None or coupled is False else self._coupled_names(groups)
        if coupled and several is None:
            raise MomriskError(
                "coupled=True: needs one moving group whose variables are all shifted state variables "
                "(no mixing), in at least two of them"
            )
        group_orders = None if orders is None or names is not None or several is not None else orders
        tensor, truncation = _truncated_coefficients(values, [d] * len(groups), group_orders)
        if several is not None:
            size = self._coupled_size(several, groups[0], tensor.shape[1] - 1, coeffs.shape[0])
            if size > _COUPLED_FLOATS:
                if coupled:
                    raise MomriskError(
                        f"degree {d}: the coupled expansion of E[p(z)] in {several} needs {size} coefficients "
                        f"(more than {_COUPLED_FLOATS}; order {tensor.shape[1] - 1} in the group); lower the "
                        "degree or pass coupled=None/False for the per-state tensor rule"
                    )
                several = None
                if orders is not None:
                    tensor, truncation = _truncated_coefficients(values, [d] * len(groups), orders)
        if several is not None:
            cA, hA = scalings[0]
            tensor, extra, shifts = self._coupled_series(several, groups[0], tensor, cA, hA, _series_orders(cells, orders))
            return _celled(tensor, truncation + extra, shifts, cells, orders, squeeze)
        distributions = dict(self.distributions)
        plans = tuple(
            MomentPlan(tuple(p.at_degree(distributions, e) for p in g), 0.0, e)
            for g, e in zip(groups, (n - 1 for n in tensor.shape[1:]))
        )
        result = Expectation(plans, tuple(scalings), tensor, truncation)
        series = None if names is None else self._state_series(names, groups, result, _series_orders(cells, orders))
        if series is not None:
            tensor, extra, shifts = series
            return _celled(tensor, truncation + extra, shifts, cells, orders, squeeze)
        return result if not squeeze else eqx.tree_at(lambda e: e.tensor, result, result.tensor[0])

    def _grid_values(self, coeffs: np.ndarray, center: float, halfwidth: float):
        # The series with the fixed parts integrated out, at the tensor grid of the
        # groups' d + 1 Lobatto points: a polynomial of degree <= d in each group's
        # scaled value, so these values determine its Chebyshev coefficients exactly.
        u, om = (np.zeros(1), np.ones(1)) if self.fixed is None else tuple(map(np.asarray, self.fixed))
        u = u + float(self.constant)
        groups = self._groups()
        scalings = [_center_halfwidth(float(sum(p.low for p in g)), float(sum(p.high for p in g))) for g in groups]
        scalings = [(float(c), float(h)) for c, h in scalings]
        nodes = lobatto_compression(self.degree)[0]
        y = np.zeros(())
        for c, h in scalings:
            y = np.add.outer(y, c + h * nodes)
        z = (y[..., None] + u - center) / halfwidth
        values = np.moveaxis(np_chebyshev.chebval(z, coeffs.T) @ om, 0, -1)  # (*grid, r)
        return groups, scalings, values

    def coupled_fits(self, coeffs, center: float = 0.0, halfwidth: float = 1.0) -> bool | None:
        """Whether `expectation(coeffs, center, halfwidth)` can expand in the coupled shifts (within `_COUPLED_FLOATS`).

        `None` where the plan does not couple shifts (`couples_shifts`): then it never does.
        """
        if not self.couples_shifts:
            return None
        coeffs = np.atleast_2d(np.asarray(coeffs, dtype=np.float64))
        groups, _, values = self._grid_values(coeffs, float(center), float(halfwidth))
        tensor, _ = _truncated_coefficients(values, [self.degree] * len(groups))
        size = self._coupled_size(self._coupled_names(groups), groups[0], tensor.shape[1] - 1, coeffs.shape[0])
        return size <= _COUPLED_FLOATS

    def _series_names(self, groups) -> list[str] | None:
        # When every group moves with one shift only (no mixing), its moments up to
        # order e are polynomials of degree deg_v * e in that shift, and so is E[p(z)].
        names = []
        for g in groups:
            moving = {u for p in g for u in p.poly.variables} & {v for v, _, _ in self.shift_ranges}
            if len(moving) != 1 or any(p.mixing for p in g):
                return None
            names.append(moving.pop())
        return names or None

    def _state_series(self, names, groups, nodal: "Expectation", orders):
        # Interpolate E[p(z)] once on a Lobatto grid of shifts and keep its Chebyshev
        # coefficients in the scaled shifts instead of the groups' rules.
        ranges = {v: (lo, hi) for v, lo, hi in self.shift_ranges}
        degrees = [_degree_in(v, g) * plan.degree for v, g, plan in zip(names, groups, nodal.groups)]
        if math.prod(n + 1 for n in degrees) > _SERIES_GRID:
            return None
        scalings = [tuple(map(float, _center_halfwidth(*ranges[v]))) for v in names]
        grids = [c + h * lobatto_compression(n)[0] for (c, h), n in zip(scalings, degrees)]
        # The groups are independent and each moves with its own shift, so
        # E[p(z)] = sum_jk C_jk mu^A_j(s_A) mu^B_k(s_B): its values on the tensor grid are
        # the tensor contracted with each group's moments on its own axis's points, one
        # expectation per point of an axis instead of one per point of the grid (a tile
        # of TiledModel(method="local") at d = 40: 2 x 81 against 81^2).
        with jax.ensure_compile_time_eval():
            values = np.moveaxis(np.asarray(nodal.tensor), 0, -1)  # (*orders + 1, r)
            for g, (c, h), v, grid in zip(nodal.groups, nodal.scalings, names, grids):
                # A point holds the group's quadratures, up to (nodes x (order + 1)) floats
                # on the matrix path: in batches of about 2^24 floats.
                batch = max(1, min(4096, (1 << 24) // max(1, sum(p.size for p in g.parts) * (g.degree + 1))))
                mu = np.asarray(_group_moments_at(g, c, h, v, jnp.asarray(grid), batch))  # (points, order + 1)
                # Contract the leading axis (this group's order); its points' axis goes last.
                values = np.tensordot(values, mu, axes=([0], [1]))
            # Axes now (r, *grid axes in group order): the grid's axes first.
            values = np.moveaxis(values, 0, -1)
        tensor, truncation = _truncated_coefficients(values, degrees, orders)
        return tensor, truncation, Series(tuple(names), tuple(c for c, _ in scalings), tuple(h for _, h in scalings))

    @property
    def couples_shifts(self) -> bool:
        """Whether `expectation` may expand in several shifts at once: one moving group in shifted state variables only."""
        return self._coupled_names(self._groups()) is not None

    def _coupled_names(self, groups) -> list[str] | None:
        # One group whose every variable is a shifted state variable (no mixing), in
        # two or more of them: E[p(z)] is then a polynomial in all those shifts together.
        if len(groups) != 1 or any(p.mixing for p in groups[0]):
            return None
        names = sorted({u for p in groups[0] for u in p.poly.variables})
        if len(names) < 2 or not set(names) <= {v for v, _, _ in self.shift_ranges}:
            return None
        return names

    @staticmethod
    def _coupled_degrees(names, group, order: int) -> list[int]:
        return [_degree_in(v, group) * order for v in names]

    def _coupled_size(self, names, group, order: int, rows: int) -> int:
        return rows * math.prod(n + 1 for n in self._coupled_degrees(names, group, order))

    def _coupled_series(self, names, group, coeffs, center, halfwidth, orders):
        r"""The Chebyshev coefficients of $f(s) = E_w[g(s + w)]$ in all the scaled shifts, exactly.

        `coeffs` (shape `(r, e + 1)`) are the series in the group's scaled value
        $X = (\sum_{p \in \text{group}} f_p - c)/h$ with the fixed parts integrated in,
        so $g(y) = \sum_j C_{ij} T_j(X(y))$ is a polynomial of degree $n_v = \deg_v \cdot e$
        in each variable $y_v$ over the box $Y = $ workspace $+$ noise support. Then

        1. $g$ at the tensor grid of the $n_v + 1$ Chebyshev–Lobatto points of each
           $Y_v$ determines its Chebyshev coefficients $G$ in the scaled $y$ exactly
           (the inverse of a DCT-I per axis, `lobatto_compression`);
        2. the noise acts on each axis alone (independent $w_v$):
           $E_w[T_a((s_v + w_v - c_Y)/h_Y)] = \sum_l M_{al} T_l((s_v - c_S)/h_S)$,
           a polynomial of degree $a$ in $s_v$ whose coefficients $M$ come from the
           noise's Gauss rule (exact for degree $n_v$) at the Lobatto points of the
           workspace;
        3. $F = G \times_1 M_1 \cdots \times_k M_k$ are the coefficients of $f$ in
           the scaled shifts, exact up to rounding.

        Steps 1 and 2 are one matrix per axis, $A_v = V_v^{-1} M_v$, applied to the
        values slab by slab along the first axis (one slab of values in memory at a
        time), so no expectation is ever evaluated on a grid of shifts. The tensor
        is then cut like every other expansion (`_cut_coefficients`).
        """
        e = coeffs.shape[1] - 1
        degrees = self._coupled_degrees(names, group, e)
        ranges = {v: (lo, hi) for v, lo, hi in self.shift_ranges}
        distributions = dict(self.distributions)
        grids, maps, scalings = [], [], []
        for v, n in zip(names, degrees):
            dist = distributions[v]
            cs, hs = map(float, _center_halfwidth(*ranges[v]))
            cy, hy = map(float, _center_halfwidth(ranges[v][0] + float(dist.low), ranges[v][1] + float(dist.high)))
            t, inverse = lobatto_compression(n)
            w, omega = rule_for(dist, n, v)
            # phi[k, a] = E_w[T_a((s_k + w - c_Y)/h_Y)] at the workspace's Lobatto points s_k.
            phi = np.stack([np_chebyshev.chebvander((cs + hs * tk + w - cy) / hy, n).T @ omega for tk in t])
            # Values at Y's points -> coefficients of g (inverse) -> coefficients of E_w (M).
            maps.append(inverse @ (inverse.T @ phi).T)
            grids.append(cy + hy * t)
            scalings.append((cs, hs))
        others = math.prod(g.size for g in grids[1:])
        batch = max(1, min(grids[0].size, (1 << 22) // (coeffs.shape[0] * others)))
        with jax.ensure_compile_time_eval():
            partial = _coupled_slabs(
                tuple(p.poly for p in group), tuple(names), tuple(map(jnp.asarray, grids)),
                tuple(map(jnp.asarray, maps[1:])), jnp.asarray(coeffs), center, halfwidth, batch,
            )
            partial = np.asarray(partial)
        tensor = np.moveaxis(np.tensordot(partial, maps[0], axes=([0], [0])), -1, 1)  # (r, n_1 + 1, ...)
        del partial
        tensor, truncation = _cut_coefficients(tensor, orders)
        return tensor, truncation, Series(tuple(names), tuple(c for c, _ in scalings), tuple(h for _, h in scalings))


@functools.partial(jax.jit, static_argnames=("names", "batch"))
def _coupled_slabs(polys, names, grids, maps, coeffs, center, halfwidth, batch: int) -> Array:
    r"""$\sum_j C_{ij} T_j(X(y))$ on the Lobatto grid, slab by slab along the first axis, times `maps` on the others.

    For each node $y_1$ of the first axis: $X = (\sum_p f_p(y) - c)/h$ on the grid
    of the other axes, the series by Clenshaw's recurrence (stable for $|X| \le 1$),
    and the maps of the other axes applied (the new axes last, in order).
    **Returns:** shape `(n_1 + 1, r, n_2 + 1, ...)`.
    """
    k = len(names)
    shape = tuple(g.size for g in grids[1:])

    def slab(y0):
        values = {names[0]: y0}
        for i in range(1, k):
            values[names[i]] = grids[i].reshape((1,) * (i - 1) + (-1,) + (1,) * (k - 1 - i))
        x = sum(jnp.broadcast_to(p(values), shape) for p in polys)
        vals = _clenshaw((x - center) / halfwidth, coeffs)
        if k == 3:
            return maps[0].T @ vals @ maps[1]
        for a in maps:
            vals = jnp.tensordot(vals, a, axes=([1], [0]))
        return vals

    return jax.lax.map(slab, grids[0], batch_size=batch)


def _degree_in(v: str, parts: Sequence[Part]) -> int:
    """The degree in variable `v` of the sum of the parts' polynomials."""
    return max(max((e for m in p.poly.monomials for u, e in m if u == v), default=0) for p in parts)


def _series_orders(cells, orders):
    # The orders to cut the series at before any cells: the given ones where no cells
    # follow (cells=False, or orders without cells), else its own.
    if cells is not None and cells is not False and (isinstance(cells, bool) or not isinstance(cells, Sequence)):
        raise MomriskError(f"cells must be None, False or the cells per axis (as Expectation.cells), got {cells!r}")
    return orders if cells is False or (cells is None and orders is not None) else None


def _celled(tensor, truncation, series: "Series", cells, orders, squeeze: bool) -> "Expectation":
    # The expansion in the shifts, on cells where asked for (or, by default, where they
    # pay and no orders were given): the same polynomial, a short series per cell.
    if _series_orders(cells, orders) is None and cells is not False:
        split = _cells.split(np.asarray(tensor), cells, orders)
        if split is not None:
            tensor, counts, bound = split
            series = Series(series.names, series.centers, series.halfwidths, counts)
            truncation = truncation + bound
    result = Expectation((), (), tensor, truncation, series)
    if squeeze:
        result = eqx.tree_at(lambda e: e.tensor, result, result.tensor[:, 0] if series.cells else result.tensor[0])
    return result


@functools.partial(jax.jit, static_argnames=("names",))
def moments_at(plan: "MomentPlan", center, halfwidth, states: Array, loadings, names: tuple[str, ...]) -> Array:
    """`plan.moments(center, halfwidth, shifts, loadings)` at each of `states` (shifts of `names`), `(S, d + 1)`.

    Jitted with the plan as an argument: plans of one structure (every tile of a
    `TiledModel`) share one compilation.
    """
    return jax.vmap(lambda st: plan.moments(center, halfwidth, dict(zip(names, st)), loadings))(states)


# One compiled program per structure of the group's plan, not per plan: plans of one
# shape (the tiles of a `TiledModel`, models rebuilt with new parameters) share it.
@functools.partial(jax.jit, static_argnames=("name", "batch"))
def _group_moments_at(group: MomentPlan, center, halfwidth, name: str, points: Array, batch: int) -> Array:
    return jax.lax.map(lambda t: group.moments(center, halfwidth, {name: t}, {}), points, batch_size=batch)


def _truncated_coefficients(
    values: np.ndarray, degrees: Sequence[int], orders: Sequence[int] | None = None
) -> tuple[np.ndarray, float]:
    r"""Chebyshev coefficients from values on a Lobatto grid, cut where the tail is below `_TAIL`.

    `values` has shape `(n_1 + 1, ..., n_G + 1, r)`, on the tensor grid of the
    $n_g + 1$ Chebyshev–Lobatto points of each axis. Each axis is cut at the lowest
    order whose dropped coefficients, over every other index and series, sum to at
    most `_TAIL / G`, or at the given `orders` (padded with zero coefficients where
    an order exceeds $n_g$); the sum of all dropped $|C|$ bounds the error at any
    point of $[-1, 1]^G$, since $|T_j| \le 1$ there.

    **Returns:** `(tensor, dropped)`: shape `(r, e_1 + 1, ..., e_G + 1)`, and the largest
    (over the series) sum of the dropped coefficients' magnitudes.
    """
    tensor = np.moveaxis(values, -1, 0)
    # Values V^T C V at the grid to coefficients C, one axis at a time (`inverse` is
    # V^{-1}; each contraction moves the new axis last, so the order is kept).
    for n in degrees:
        tensor = np.tensordot(tensor, lobatto_compression(n)[1], axes=([1], [0]))
    return _cut_coefficients(tensor, orders)


def _cut_coefficients(tensor: np.ndarray, orders: Sequence[int] | None = None) -> tuple[np.ndarray, float]:
    r"""Cut Chebyshev coefficients `(r, n_1 + 1, ..., n_G + 1)` as `_truncated_coefficients` does.

    **Returns:** `(kept, dropped)`, see `_truncated_coefficients`.
    """
    if orders is not None and (
        len(orders) != tensor.ndim - 1 or not all(isinstance(e, int) and e >= 1 for e in orders)
    ):
        raise MomriskError(f"orders must be {tensor.ndim - 1} integer(s) >= 1 (see Expectation.orders), got {orders!r}")
    kept, dropped = _cells.cut(tensor, _TAIL, orders)
    return kept, float(max(dropped.max(initial=0.0), 0.0))


def _chebyshev_vector(x: Float[Array, ""], degree: int) -> Float[Array, " degree+1"]:
    r"""$[T_0(x), \dots, T_d(x)]$ for a scalar $x \in [-1, 1]$, in about $2 \sqrt d$ steps.

    The column-by-column recurrence is $d$ dependent steps, which XLA runs as $d$
    small kernels; for one state that, not arithmetic, is the cost. Blocks of
    $b \approx \sqrt d$ entries need about $2 \sqrt d$: $T_0..T_b$ by the recurrence,
    then block $r$ ($T_{rb}..T_{rb+b-1}$) from blocks $r - 1$ and $r - 2$ by
    $T_{m+b} = 2 T_b T_m - T_{m-b}$ (with $T_{-j} = T_j$): the same three-term
    recurrence, in the variable $T_b(x) \in [-1, 1]$ with step $b$, so as stable.
    """
    b = max(1, math.isqrt(degree + 1))
    cols = [jnp.ones_like(x), x]
    for _ in range(b - 1):
        cols.append(2.0 * x * cols[-1] - cols[-2])
    if degree <= b:
        return jnp.stack(cols[: degree + 1], axis=-1)
    tb = 2.0 * cols[b]
    prev = jnp.stack(cols[b:0:-1], axis=-1)  # T_{-b+j} = T_{b-j}, j = 0..b-1
    block = jnp.stack(cols[:b], axis=-1)  # T_j, j = 0..b-1
    blocks = [block]
    for _ in range(degree // b):
        prev, block = block, tb[..., None] * block - prev
        blocks.append(block)
    return jnp.concatenate(blocks, axis=-1)[..., : degree + 1]


class Series(eqx.Module):
    """The shifts an `Expectation` expands in: names and cells per axis (structure), centres and half-widths (leaves)."""

    names: tuple[str, ...] = eqx.field(static=True)
    centers: tuple[Float[Array, ""], ...] = eqx.field(converter=lambda t: tuple(map(jnp.asarray, t)))
    halfwidths: tuple[Float[Array, ""], ...] = eqx.field(converter=lambda t: tuple(map(jnp.asarray, t)))
    # None: one series over the whole box; else `tensor` has a leading axis of cells (`_cells`).
    cells: tuple[int, ...] | None = eqx.field(static=True, default=None)


class Expectation(eqx.Module):
    r"""$E[p_i(z)]$ for fixed series $p_i$, as a pure JAX function of the shifts and coefficients.

    With the moving parts in (at most) two groups $A$, $B$ of scaled values
    $X_A, X_B \in [-1, 1]$, $p_i(z)$ integrated over the fixed parts is a polynomial
    in $(X_A, X_B)$ of total degree $\le d$, $\sum_{jk} C_{ijk} T_j(X_A) T_k(X_B)$, so
    $E[p_i(z)] = \sum_{jk} C_{ijk} \mu^A_j \mu^B_k$ with $\mu^A$, $\mu^B$ the groups'
    own Chebyshev moments (independent groups), up to orders $e_A, e_B \le d$ where
    the dropped coefficients are negligible. Each group's moments come from a plan
    (`groups`) whose Gauss rules are exact for its order only.

    With `series`, each group moves with one shift $s_g$ only, and its moments are
    polynomials of degree $\deg_{s_g} \cdot e_g$ in it; so $E[p_i(z)]$ is too, and
    `tensor` holds its Chebyshev coefficients in the scaled shifts
    $(s_g - c_g)/h_g \in [-1, 1]$, cut the same way: the online cost is two short
    recurrences and a small tensor contraction (`groups` is then empty). With
    `series.cells`, that polynomial is re-expanded on a grid of cells (`_cells`):
    `tensor` holds one short series per cell (a leading axis), and a state reads
    its cell's. The same holds for one group moving with several shifts (no mixing): `tensor` then
    has one axis per shift (`MomentPlan._coupled_series`).

    Without `series`, when every group is one part and there is one group or the
    orders are high (`nodal`), the same sum is formed at the nodes instead, without
    the moments of the costliest group (`_nodal_expectation`); the moments path
    (`vectors`, `contract`) serves the rest and callers that contract selected rows.

    `truncation` bounds the error of every cut: the sum of the dropped $|C|$, since
    every $|\mu_j| \le 1$ and every $|T_j| \le 1$ on the ranges. With one group the
    tensor is a matrix, with none a vector (no moving parts). A pytree whose
    structure is the orders (`orders`) and the plans' structure.
    """

    groups: tuple[MomentPlan, ...]
    scalings: tuple[tuple[Float[Array, ""], Float[Array, ""]], ...]
    tensor: Float[Array, "*cells r *orders"] = eqx.field(converter=jnp.asarray)
    truncation: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    series: Series | None = None

    @property
    def orders(self) -> tuple[int, ...]:
        """The highest order kept along each expansion axis (pass to `MomentPlan.expectation`)."""
        axes = len(self.series.names) if self.series is not None else len(self.groups)
        return tuple(n - 1 for n in self.tensor.shape[self.tensor.ndim - axes :])

    @property
    def cells(self) -> tuple[int, ...] | None:
        """The cells per axis of the expansion in the shifts (pass to `MomentPlan.expectation`), or `None`."""
        return None if self.series is None else self.series.cells

    @property
    def _single(self) -> bool:
        # One series (no row axis), as from 1-D coefficients.
        return self.tensor.ndim - (self.cells is not None) == len(self.orders)

    def cell(self, shifts: Mapping[str, Array] | None = None) -> Array | None:
        """The index of the cell holding `shifts` (with `series.cells`), else `None`."""
        if self.cells is None:
            return None
        s = self.series
        t = jnp.stack([(shifts[v] - c) / h for v, c, h in zip(s.names, s.centers, s.halfwidths)])
        return _cells.locate(t, s.cells)[0]

    def vectors(
        self, shifts: Mapping[str, Array] | None = None, loadings: Mapping[str, Array] | None = None
    ) -> list[Array]:
        """The vectors the tensor is contracted with: the shifts' $T_j$ (`series`) or the groups' moments."""
        shifts = {} if shifts is None else shifts
        if self.series is not None:
            s = self.series
            t = [(shifts[v] - c) / h for v, c, h in zip(s.names, s.centers, s.halfwidths)]
            if s.cells is not None:
                t = list(_cells.locate(jnp.stack(t), s.cells)[1])
            return [_chebyshev_vector(x, n) for x, n in zip(t, self.orders)]
        return [g.moments(c, h, shifts, loadings) for g, (c, h) in zip(self.groups, self.scalings)]

    def contract(self, vectors: list[Array], rows: Array | None = None, cell: Array | None = None) -> Array:
        """$E[p_i(z)]$ for the series `rows` (all by default) from `vectors` (and the `cell`, with cells)."""
        out = self.tensor if cell is None else self.tensor[cell]
        out = out if rows is None else out[rows]
        if not vectors:
            return out
        # One einsum, not a chain of products with a multiply-and-sum at the end: XLA
        # then picks the contraction order and batches it as one dot per step, with and
        # without vmap. The moment vector of a diagonal belief's atlas (41 x 41 x 26,
        # value and gradient, 10,000 states in chunks of 1,000) took 19.6 against 8.1
        # µs per state; the bounded kinds' cells 1.4-2.2 against 1.0-1.8.
        axes = "abcdefghijklmnopqrstuvwxyz"[: len(vectors)]
        return jnp.einsum(f"...{axes},{','.join(axes)}->...", out, *vectors)

    def __call__(
        self,
        shifts: Mapping[str, Array] | None = None,
        loadings: Mapping[str, Array] | None = None,
        rows: Sequence[int] | None = None,
    ) -> Float[Array, " r"]:
        """**Arguments:** `shifts`, `loadings` as for `MomentPlan.moments`; `rows`: the
        series to evaluate (static indices; `None`: all). Fewer rows cost less: XLA does
        not drop the rows a caller ignores.

        **Returns:** $E[p_i(z)]$, shape `(r,)` (a scalar for one series), within
        `truncation` (plus rounding) of the exact value.
        """
        picked = None if rows is None else np.asarray(rows, dtype=int)
        if picked is not None and self._single:
            raise MomriskError("rows: this expectation holds a single series (no row axis); pass rows=None")
        if not self.nodal:
            return self.contract(self.vectors(shifts, loadings), picked, self.cell(shifts))
        check_x64()
        shifts = {} if shifts is None else dict(shifts)
        loadings = {} if loadings is None else dict(loadings)
        xs, ws = self.points(shifts, loadings)
        if picked is None or len(self.groups) > 1:
            # With two groups, one row is slower on CPU than all (measured: belief-diag at
            # d = 20, 2.3 against 1.7 µs per state with its gradient): pick after.
            out = _nodal_expectation(tuple(xs), tuple(ws), self.rows)
            out = out if picked is None else out[picked]
        else:
            out = _nodal_expectation(tuple(xs), tuple(ws), self.rows[picked])
        return out[0] if self.tensor.ndim == len(self.groups) else out

    @property
    def nodal(self) -> bool:
        """Whether `__call__` is `_nodal_expectation`: every group one part (a belief), and one group or a high order.

        With two groups the moments and `contract` are as fast for a fixed tensor and
        3x faster for one picked per state (a belief's tiles at d = 40: 4.4 against
        13.7 µs a tile with the gradient), up to `_UNROLL` orders; above, a group's
        moments are differentiated through a matrix product and the nodal sum wins
        (a diagonal belief at d = 200: 136 against 758 µs per state).
        """
        return self.series is None and bool(self.groups) and all(
            len(g.parts) == 1 and g.fixed is None for g in self.groups
        ) and (len(self.groups) == 1 or max(g.degree for g in self.groups) > _UNROLL)

    @property
    def rows(self) -> Array:
        """`tensor` with its row axis (one series: a leading axis of 1)."""
        return self.tensor[None] if self.tensor.ndim == len(self.groups) else self.tensor

    def points(self, shifts, loadings) -> tuple[list[Array], list[Array]]:
        """Each group's scaled value at its part's nodes (as `MomentPlan.moments` scales it) and the weights."""
        xs, ws = [], []
        for g, (c, h) in zip(self.groups, self.scalings):
            vals, w = g.parts[0].points(shifts, loadings)
            xs.append((vals - (c - g.constant)) / h)
            ws.append(w)
        return xs, ws


def rule_for(dist: Distribution, degree: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The smallest Gauss rule of `dist` exact for polynomials of degree `degree`."""
    n = degree // 2 + 1
    if dist.exact_degree(n) < degree:
        raise MomriskError(
            f"variables.{name}: its rule is exact only up to degree {dist.exact_degree(n)}, but the "
            f"moments need degree {degree} in {name}; give more moments (at least {2 * n}: m_0 .. m_{2 * n - 1}) "
            "or lower the degree"
        )
    return dist.gauss_rule(n)


def plan_moments(
    poly,
    variables: Mapping[str, Distribution],
    degree: int,
    box: Mapping[str, tuple[float, float]] | None = None,
    mixing: Mapping[str, tuple[str, ...]] | None = None,
    moving: Mapping[str, tuple[float, float]] | Iterable[str] | None = None,
) -> MomentPlan:
    r"""Build the exact quadrature plan for $E[T_k(z)]$, $k \le d$, with $z$ affine in `poly`.

    **Arguments:**

    - `poly`: the `Polynomial` $P$.
    - `variables`: `{name: Distribution}` for every input variable (independent).
    - `degree`: $d \ge 0$.
    - `box`: `{name: (low, high)}` the polynomial's variables range over (after shifts
      and mixing); defaults to the supports. Enclosures of the parts are taken over it.
    - `mixing`: `{u: (b_1, ..., b_r)}`: the polynomial variable $u$ is
      $s_u + \sum_i L_{u b_i} \xi_{b_i}$ over the inputs $b_i$ (see `Part`).
    - `moving`: the variables that may get shifts (the state); parts in none of
      them and not mixed are integrated here, once. `None`: every variable may. As
      `{name: (low, high)}`, the range of each shift too, which lets
      `MomentPlan.expectation` expand in the shifts themselves.

    **Returns:** a `MomentPlan`.
    """
    mixing = {} if mixing is None else dict(mixing)
    inputs_of = {u: mixing.get(u, (u,)) for u in poly.variables}
    missing = sorted({b for bs in inputs_of.values() for b in bs} - set(variables))
    if missing:
        raise MomriskError(f"polynomial uses undefined variable(s) {missing}; define them under [variables]")
    box = {v: (variables[v].low, variables[v].high) for v in poly.variables} if box is None else box
    constant, fs = poly.separable_parts()
    # Parts that share an input through mixing are one part.
    groups: list[tuple[set, object]] = []
    for f in fs:
        ins = {b for u in f.variables for b in inputs_of[u]}
        for g in [g for g in groups if g[0] & ins]:
            groups.remove(g)
            ins, f = ins | g[0], f + g[1]
        groups.append((ins, f))
    ranges = {v: (float(a), float(b)) for v, (a, b) in moving.items()} if isinstance(moving, Mapping) else {}
    moving = None if moving is None else frozenset(moving)
    parts, fixed = [], []
    for ins, f in groups:
        part = _part(f, tuple(sorted(ins)), variables, degree, *enclosure(f, box), mixing)
        still = moving is not None and not part.mixing and not set(f.variables) & moving
        (fixed if still else parts).append(part)
    # Small parts first: the running convolution then stays at (d + 1) x (part size).
    parts.sort(key=lambda p: p.size)
    fixed.sort(key=lambda p: p.size)
    measure, fixed_range = None, (0.0, 0.0)
    if fixed:
        # Plain numbers even when planned under a trace: nothing here depends on an input.
        with jax.ensure_compile_time_eval():
            vals, w, low, high = _convolve(fixed, degree, {}, {}, compress_last=True)
            measure, fixed_range = (np.asarray(vals), np.asarray(w)), (low, high)
    if measure is not None:
        measure, fixed_range = tuple(map(jnp.asarray, measure)), tuple(map(jnp.asarray, fixed_range))
    else:
        fixed_range = (jnp.zeros(()), jnp.zeros(()))
    return MomentPlan(
        tuple(parts),
        float(constant),
        degree,
        measure,
        fixed_range,
        moving,
        tuple((v, lo, hi) for v, (lo, hi) in ranges.items()),
        tuple(variables.items()),
    )


def z_moments(
    poly,
    variables: Mapping[str, Distribution],
    degree: int,
    *,
    center: float = 0.0,
    halfwidth: float = 1.0,
) -> Float[Array, " degree+1"]:
    r"""Chebyshev moments $E[T_k(z)]$, $k = 0..d$, of $z = (P(v) - c)/h$.

    Exact for the given distributions (up to rounding), never through monomial
    moments of $z$. See the module docstring for the method.

    **Arguments:**

    - `poly`: a `Polynomial`.
    - `variables`: `{name: Distribution}`, independent.
    - `degree`: $d$.
    - `center`, `halfwidth`: the affine map; $z$ must stay in $[-1, 1]$ on the supports.

    **Returns:** shape `(d + 1,)`, float64.
    """
    check_x64()
    return plan_moments(poly, variables, degree).moments(center, halfwidth)
