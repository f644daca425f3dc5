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
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._chebyshev import chebvander, chebyshev_moments, lobatto_compression
from ._distributions import Distribution
from ._enclosure import enclosure
from ._errors import MomriskError

# Above this many tensor nodes a part is integrated in slices along its first
# variable, so memory stays at about CHUNK * (d + 1) floats.
_CHUNK = 1 << 16


def check_x64() -> None:
    """Raise unless `jax_enable_x64` is on: certified bounds are computed in float64 only."""
    if not jax.config.jax_enable_x64:
        raise MomriskError(
            "momrisk-jax computes certified bounds in float64, but jax_enable_x64 is off. "
            "Enable it once at the start of your program: "
            "jax.config.update('jax_enable_x64', True) (or set JAX_ENABLE_X64=1)."
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Part:
    r"""One additively separable part $f_g$ of $P$ with the tensor Gauss rule over its inputs.

    The tensor axes are the independent *input* variables `variables` (rule
    `nodes[i]`, `weights[i]`). A variable $u$ of the polynomial is either an input
    itself, $u = \xi_u + s_u$, or, if listed in `mixing`, an affine mix of inputs,
    $u = s_u + \sum_b L_{ub} \xi_b$ over `mixing[u]`, with the shift $s_u$ and
    coefficients $L_{ub}$ supplied at evaluation time (the planned state and
    square-root covariance). `low`, `high` enclose $f_g$ over everything the
    shifts and coefficients may be.
    """

    poly: object
    variables: tuple[str, ...]
    nodes: tuple[np.ndarray, ...]
    weights: tuple[np.ndarray, ...]
    low: float
    high: float
    mixing: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)

    @property
    def size(self) -> int:
        return math.prod(n.size for n in self.nodes)

    def _values(self, shifts, coefs, first=None) -> Array:
        # Inputs as broadcastable grids; with `first`, axis 0 is one node (a slice).
        grids, k = {}, len(self.variables)
        for i, (b, x) in enumerate(zip(self.variables, self.nodes)):
            if first is not None:
                if i == 0:
                    grids[b] = first
                    continue
                i, k = i - 1, k - 1
            grids[b] = jnp.asarray(x).reshape((1,) * i + (-1,) + (1,) * (k - i - 1))
        values = {}
        for u in self.poly.variables:
            if u in self.mixing:
                values[u] = shifts.get(u, 0.0) + sum(c * grids[b] for c, b in zip(coefs[u], self.mixing[u]))
            else:
                values[u] = grids[u] + shifts.get(u, 0.0)
        shape = tuple(n.size for n in self.nodes[0 if first is None else 1 :])
        return jnp.broadcast_to(self.poly.evaluate(values), shape).ravel()

    def _tensor_weights(self, start: int = 0) -> np.ndarray:
        w = np.ones(())
        for wi in self.weights[start:]:
            w = np.multiply.outer(w, wi)
        return w.ravel()

    def points(self, shifts: Mapping[str, Array], coefs: Mapping[str, Array]) -> tuple[Array, Array]:
        """Values of $f_g$ at all tensor nodes and their weights, flattened."""
        return self._values(shifts, coefs), jnp.asarray(self._tensor_weights())

    def moments(self, shifts, coefs, center, halfwidth, degree: int) -> Array:
        r"""$\sum_i w_i T_k((f_g(x_i) - c)/h)$, $k \le d$, integrated in slices when large."""
        if self.size <= _CHUNK or len(self.variables) == 1:
            vals, w = self.points(shifts, coefs)
            return chebyshev_moments((vals - center) / halfwidth, w, degree)
        w_rest = jnp.asarray(self._tensor_weights(1))

        def one(args):
            x0, w0 = args
            vals = self._values(shifts, coefs, first=x0)
            return w0 * chebyshev_moments((vals - center) / halfwidth, w_rest, degree)

        return jax.lax.map(one, (jnp.asarray(self.nodes[0]), jnp.asarray(self.weights[0]))).sum(axis=0)


def _lobatto(moments_fn, low: float, high: float, degree: int):
    """The signed measure on the d + 1 Lobatto points of [low, high] with the same first d moments.

    `moments_fn(c, h)` returns the Chebyshev moments of the measure in the map (x - c)/h.
    """
    c = 0.5 * (high + low)
    # A part whose range is one point still gets a proper map: its values differ by rounding only.
    h = max(0.5 * (high - low), 1e-12 * (1.0 + abs(c)))
    nodes, inverse = lobatto_compression(degree)
    return jnp.asarray(c + h * nodes), jnp.asarray(inverse) @ moments_fn(c, h)


@dataclasses.dataclass(frozen=True, eq=False)
class MomentPlan:
    r"""How to integrate $T_k(z)$, $k \le d$, for one polynomial: its parts and their rules.

    Built once (static, numpy); `moments` is a pure JAX function of the affine
    scaling and of optional shifts of the variables (the planned state).
    """

    parts: tuple[Part, ...]
    constant: float
    degree: int

    @property
    def low(self) -> float:
        return self.constant + sum(p.low for p in self.parts)

    @property
    def high(self) -> float:
        return self.constant + sum(p.high for p in self.parts)

    def moments(
        self,
        center: float = 0.0,
        halfwidth: float = 1.0,
        shifts: Mapping[str, Array] | None = None,
        coefs: Mapping[str, Array] | None = None,
    ) -> Float[Array, " degree+1"]:
        r"""$m_k = E[T_k((P - c)/h)]$ for $k = 0..d$.

        **Arguments:**

        - `center`, `halfwidth`: the affine map $z = (P - c)/h$; $z$ must lie in $[-1, 1]$
          on the plan's box.
        - `shifts`: `{name: scalar}` added to a variable (its distribution is then the
          noise around the shift). Shifts must stay inside the box the plan was built for.
        - `coefs`: `{name: vector}`, the mixing coefficients of each mixed variable over
          its inputs (a row of the square-root covariance); bounded as planned.

        **Returns:** the Chebyshev moment vector, shape `(d + 1,)`.
        """
        check_x64()
        shifts = {} if shifts is None else shifts
        coefs = {} if coefs is None else coefs
        d = self.degree
        if not self.parts:
            z = jnp.asarray((self.constant - center) / halfwidth)
            return chebvander(z, d)
        if len(self.parts) == 1:
            p = self.parts[0]
            return p.moments(shifts, coefs, center - self.constant, halfwidth, d)
        acc = None
        for i, p in enumerate(self.parts):
            if p.size > d + 1:
                vals, w = _lobatto(lambda c, h, p=p: p.moments(shifts, coefs, c, h, d), p.low, p.high, d)
            else:
                vals, w = p.points(shifts, coefs)
            if acc is None:
                acc, low, high = (vals, w), p.low, p.high
            else:
                acc = ((acc[0][:, None] + vals[None, :]).ravel(), (acc[1][:, None] * w[None, :]).ravel())
                low, high = low + p.low, high + p.high
            if i < len(self.parts) - 1 and acc[0].size > d + 1:
                vals, w = acc
                acc = _lobatto(lambda c, h: chebyshev_moments((vals - c) / h, w, d), low, high, d)
        return chebyshev_moments((acc[0] + self.constant - center) / halfwidth, acc[1], d)


def rule_for(dist: Distribution, degree: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The smallest Gauss rule of `dist` exact for polynomials of degree `degree`."""
    n = degree // 2 + 1
    if dist.exact_degree(n) < degree:
        raise MomriskError(
            f"variables.{name}: its rule is exact only up to degree {dist.exact_degree(n)}, but the "
            f"moments need degree {degree} in {name}; give more moments (at least {degree + 2}) "
            "or lower the degree"
        )
    return dist.gauss_rule(n)


def plan_moments(
    poly,
    variables: Mapping[str, Distribution],
    degree: int,
    box: Mapping[str, tuple[float, float]] | None = None,
    mixing: Mapping[str, tuple[str, ...]] | None = None,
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
    parts = []
    for ins, f in groups:
        names = tuple(sorted(ins))
        # Degree of f in input b: each monomial prod u^e_u has degree sum_{u mixes b} e_u in b.
        uses = np.array([[b in inputs_of[u] for b in names] for u in f.variables], dtype=np.int64)
        degs = (f.exponents @ uses).max(axis=0)
        rules = [rule_for(variables[b], int(k) * degree, b) for b, k in zip(names, degs)]
        low, high = enclosure(f, box)
        mix = {u: mixing[u] for u in f.variables if u in mixing}
        parts.append(Part(f, names, tuple(r[0] for r in rules), tuple(r[1] for r in rules), low, high, mix))
    # Small parts first: the running convolution then stays at (d + 1) x (part size).
    parts.sort(key=lambda p: p.size)
    return MomentPlan(tuple(parts), float(constant), degree)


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
