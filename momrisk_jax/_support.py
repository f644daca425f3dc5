r"""The local support of $z$: a rigorous enclosure of $P$ over one state's own box, in JAX.

At a state $s$ the polynomial only sees $x = s + w$ for $w$ in the noise's support
(or $x = s + L\xi$, $\xi \in \prod_i [-k_i, k_i]$, for a belief) and the parameters in
theirs: a box $B$ far smaller than the workspace. Written in the box variables $y$,
$q(y) = P(s + w(y), \dots) = \sum_J a_J(s, L)\, y^J$, whose coefficients $a_J$ are
polynomials in $s$ and $L$ (found once, symbolically). The Bernstein coefficients of
$q$ on $B$ are a fixed linear map of the $a_J$, and their minimum and maximum enclose
the range of $q$ over $B$. So at every state, for the price of a few small polynomial
evaluations and one matrix-vector product, the model knows an interval
$[\underline P(s), \overline P(s)]$ that holds every value $P$ can take there, with an
outward rounding margin, differentiable almost everywhere (a min and a max).

Where $K = [l, u]$ misses it, the (truncated) risk at $s$ is exactly 0; where $K$
covers it, exactly 1. `RiskModel` blends these into its bounds with a smooth weight
(see `support_weights`), which keeps them valid and continuous.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._enclosure import bernstein_matrix
from ._errors import MomriskError
from ._polynomial import Polynomial, PolynomialFunction
from ._reduce import greatest, least
from ._validation import EPS

# The blend from the certificate's bound to the exact 0 (or 1) takes this fraction of
# the local range's width beyond the point where K stops touching (or starts covering) it.
BLEND = 0.1


_SYMBOL_PREFIXES = ("_shift_", "_loading_")


def _shift_name(v: str) -> str:
    return f"_shift_{v}"


def _loading_name(i: int, j: int) -> str:
    return f"_loading_{i}_{j}"


class LocalSupport(eqx.Module):
    r"""$[\underline P(s), \overline P(s)] \ni P(s + w, q)$ for every $w$, $q$ in their supports.

    **Fields:**

    - `coefficients`: the $a_J(s, L)$, one polynomial per monomial $y^J$ of the box variables.
    - `magnitudes`: the same with $|$coefficients$|$, for the rounding margin.
    - `matrix`: Bernstein coefficients $= $ `matrix @ a`, shape `(N, len(coefficients))`.
    - `state_variables`: static, the names of the state, in order.
    """

    coefficients: tuple[PolynomialFunction, ...]
    magnitudes: tuple[PolynomialFunction, ...]
    matrix: Float[Array, "N J"]
    state_variables: tuple[str, ...] = eqx.field(static=True)
    # Per state variable, the indices of the loadings it mixes (None: additive noise).
    mixing: tuple[tuple[int, ...], ...] | None = eqx.field(static=True)

    def __call__(self, state: Float[Array, " n"], sqrt_cov: Float[Array, "n n"] | None = None) -> tuple[Array, Array]:
        """`(low, high)` enclosing $P$ over the state's box."""
        values = {_shift_name(v): state[i] for i, v in enumerate(self.state_variables)}
        if self.mixing is not None:
            for i, row in enumerate(self.mixing):
                for j in row:
                    values[_loading_name(i, j)] = sqrt_cov[i, j]
        a = jnp.stack([f(values) for f in self.coefficients])
        size = jnp.stack([f({k: jnp.abs(x) for k, x in values.items()}) for f in self.magnitudes])
        b = self.matrix @ a
        # Rounding in the coefficients (each a sum of a few products) and in the
        # product with the matrix: far below this margin, which scales with the sizes.
        margin = jax.lax.stop_gradient(256.0 * EPS * (jnp.abs(self.matrix) @ size).max() + 1e-300)
        return least(b) - margin, greatest(b) + margin


def local_support(
    poly: Polynomial,
    box: Mapping[str, tuple[float, float]],
    state_variables: tuple[str, ...],
    mixing: Mapping[str, tuple[str, ...]] | None = None,
) -> LocalSupport:
    r"""Build the `LocalSupport` of `poly` at a state.

    **Arguments:**

    - `poly`: $P$ in the problem's variables.
    - `box`: the support `(low, high)` of every variable's own distribution (for a
      state variable: of its noise $w$, or of $\xi$ for a belief).
    - `state_variables`: the state, $x_i = s_i + w_i$ (or $s_i + \sum_j L_{ij} \xi_j$).
    - `mixing`: for a belief, `{state variable: inputs}` with the $\xi_j$ it mixes.

    **Returns:** a `LocalSupport`.
    """
    names = set(poly.variables) | {b for bs in (mixing or {}).values() for b in bs}
    # The symbols for s and L are told apart from the box variables by their prefix
    # (`symbolic` below), so no variable of the problem may carry it.
    for taken in sorted(n for n in names if n.startswith(_SYMBOL_PREFIXES)):
        raise MomriskError(f"variables: names starting with {_SYMBOL_PREFIXES} are reserved by momrisk-jax; rename {taken!r}")
    index = {v: i for i, v in enumerate(state_variables)}
    subs = {}
    for v in state_variables:
        if v not in poly.variables:
            continue
        s = Polynomial.variable(_shift_name(v))
        if mixing is None:
            subs[v] = s + Polynomial.variable(v)
        else:
            noise = Polynomial.constant(0.0)
            for b in mixing.get(v, ()):
                noise = noise + Polynomial.variable(_loading_name(index[v], index[b])) * Polynomial.variable(b)
            subs[v] = s + noise
    q = poly.substitute(subs)
    symbolic = lambda name: name.startswith(_SYMBOL_PREFIXES)
    box_vars = [v for v in q.variables if not symbolic(v)]
    degrees = [q.degree_in(v) for v in box_vars]
    # Group q's terms by their exponents in the box variables.
    groups: dict[tuple[int, ...], list[tuple[tuple, float]]] = {}
    for row, c in q.to_dict().items():
        exps = dict(zip(q.variables, row))
        key = tuple(exps.get(v, 0) for v in box_vars)
        rest = tuple((name, e) for name, e in zip(q.variables, row) if e and symbolic(name))
        groups.setdefault(key, []).append((rest, c))
    keys = sorted(groups)
    coefficients, magnitudes = [], []
    for key in keys:
        monomials = tuple(m for m, _ in groups[key])
        cs = np.array([c for _, c in groups[key]])
        coefficients.append(PolynomialFunction(monomials, cs))
        magnitudes.append(PolynomialFunction(monomials, np.abs(cs)))
    matrix = np.ones((1, 1))
    for v, n in zip(box_vars, degrees):
        matrix = np.kron(matrix, bernstein_matrix(n + 1, *map(float, box[v])))
    shape = tuple(n + 1 for n in degrees)
    columns = [np.ravel_multi_index(key, shape) if shape else 0 for key in keys]
    mix = None
    if mixing is not None:
        mix = tuple(tuple(index[b] for b in mixing.get(v, ())) for v in state_variables)
    if math.prod(shape) > 1 << 16:
        raise MomriskError(
            f"the local support of {poly} needs {math.prod(shape)} Bernstein coefficients; "
            "lower the polynomial's degree in the noise"
        )
    return LocalSupport(
        tuple(coefficients), tuple(magnitudes), jnp.asarray(matrix[:, columns]), tuple(state_variables), mix
    )


def _smootherstep(t: Array) -> Array:
    # C^2: 0 with two zero derivatives at t <= 0, 1 likewise at t >= 1.
    t = jnp.clip(t, 0.0, 1.0)
    return t**3 * (t * (6.0 * t - 15.0) + 10.0)


def support_weights(low: Array, high: Array, lower: float, upper: float) -> tuple[Array, Array]:
    r"""`(touch, cover)`: how far $K = [l, u]$ may meet, and surely covers, $[\underline P, \overline P]$.

    `touch` is 1 wherever $K$ meets the local range and falls smoothly to 0 once it
    misses by `BLEND` of the range's width; so `touch * bound` is a valid upper bound
    wherever `bound` is (where `touch < 1`, the risk is 0). `cover` is 0 unless $K$
    covers the range, rising to 1 once it does with `BLEND` to spare; so
    `bound + cover * (1 - bound)` is a valid lower bound (where `cover > 0`, the risk is 1).
    """
    width = jnp.maximum(high - low, 1e-300) * BLEND
    miss = jnp.maximum(lower - high, low - upper)
    inside = jnp.minimum(low - lower, upper - high)
    return 1.0 - _smootherstep(miss / width), _smootherstep(inside / width)
