r"""Chebyshev algebra on $[-1, 1]$: the pieces the online step needs in JAX.

Everything that only runs offline or at model construction (products, roots,
derivatives) is `numpy.polynomial.chebyshev`; this module adds what numpy has not
got in a jit-able form.
"""

from __future__ import annotations

import decimal
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import MomriskError, show


def chebyshev_moments(
    z: Float[Array, " n"], w: Float[Array, " n"], degree: int
) -> Float[Array, " degree+1"]:
    r"""Chebyshev moments $m_k = \sum_i w_i T_k(z_i)$, $k = 0..d$, of a discrete measure.

    $T_k$ comes from the three-term recurrence $T_{k+1} = 2 z T_k - T_{k-1}$, which
    is backward stable for $|z| \le 1$ (every $|T_k| \le 1$); it never forms the
    monomial moments $\sum_i w_i z_i^k$, whose map to the Chebyshev basis has
    coefficients of size $2^k$.

    **Arguments:**

    - `z`: nodes in $[-1, 1]$.
    - `w`: weights (signed weights are fine: only linearity is used).
    - `degree`: the highest order $d \ge 0$ (static).

    **Returns:** the vector $(m_0, \dots, m_d)$.
    """
    return jnp.asarray(w) @ chebvander(z, degree)


@functools.lru_cache(maxsize=None)
@functools.lru_cache(maxsize=None)
def _lobatto_points(n: int) -> tuple[float, ...]:
    with decimal.localcontext() as ctx:
        ctx.prec = 50
        pi = _decimal_pi()
        half = [float(-_decimal_cos(pi * i / n)) for i in range((n + 1) // 2)]
    # Mirrored, the middle point (n even) exactly 0.
    return tuple(half + ([0.0] if n % 2 == 0 else []) + [-x for x in reversed(half)])


def _decimal_pi() -> decimal.Decimal:
    # The decimal module's recipe: pi to the context's precision.
    decimal.getcontext().prec += 2
    three = decimal.Decimal(3)
    lasts, t, s, n, na, d, da = 0, three, 3, 1, 0, 0, 24
    while s != lasts:
        lasts = s
        n, na = n + na, na + 8
        d, da = d + da, da + 32
        t = (t * n) / d
        s += t
    decimal.getcontext().prec -= 2
    return +s


def _decimal_cos(x: decimal.Decimal) -> decimal.Decimal:
    # Taylor series (|x| <= pi: converges in a few dozen terms at 50 digits).
    decimal.getcontext().prec += 2
    i, lasts, s, fact, num, sign = 0, 0, 1, 1, 1, 1
    while s != lasts:
        lasts = s
        i += 2
        fact *= i * (i - 1)
        num *= x * x
        sign *= -1
        s += num / fact * sign
    decimal.getcontext().prec -= 2
    return +s


def lobatto_points(n: int) -> np.ndarray:
    r"""The $n + 1$ Chebyshev–Lobatto points of $[-1, 1]$ in increasing order, $-\cos(\pi i / n)$.

    Each computed to 50 digits and rounded once to float64, so the same bits on every
    machine (a libm's `cos` may differ in the last one): the grid's intervals are
    certificate keys, shipped in packs (`_pack`). The ends are exactly $\pm 1$ and the
    points exactly antisymmetric.
    """
    return np.array(_lobatto_points(int(n)), dtype=np.float64)


def lobatto_compression(degree: int) -> tuple[np.ndarray, np.ndarray]:
    r"""Nodes and moment-to-weight map of the Chebyshev–Lobatto rule with $d+1$ points.

    For the nodes $t_i = \cos(\pi i / d)$, $i = 0..d$, the matrix
    $V_{ki} = T_k(t_i)$ is a DCT-I (condition number $O(\sqrt d)$), so any measure
    on $[-1, 1]$ has a signed measure on these $d+1$ points with the *same*
    Chebyshev moments up to order $d$: weights $V^{-1} m$. This is how a sum of
    independent parts is reduced to $d+1$ points between convolutions without
    losing exactness.

    **Arguments:**

    - `degree`: $d \ge 1$.

    **Returns:** `(nodes, inverse)` with `nodes` of shape `(d+1,)` and `inverse` of
    shape `(d+1, d+1)`, mapping moments $(m_0..m_d)$ to weights.
    """
    nodes = np.cos(np.pi * np.arange(degree + 1) / degree)
    vander = np.polynomial.chebyshev.chebvander(nodes, degree).T
    return nodes, np.linalg.inv(vander)


def chebvander(z: Float[Array, "*batch"], degree: int) -> Float[Array, "*batch degree+1"]:
    r"""$[T_0(z), \dots, T_d(z)]$ along a new last axis, by the three-term recurrence.

    The recurrence $T_{k+1} = 2 z T_k - T_{k-1}$ is backward stable for $|z| \le 1$
    (every $|T_k| \le 1$); unlike $\cos(k \arccos z)$ it has finite derivatives at
    $z = \pm 1$, and unlike monomials it never meets coefficients of size $2^k$.

    **Arguments:**

    - `z`: points in $[-1, 1]$, any shape.
    - `degree`: $d \ge 0$ (static).

    **Returns:** an array of shape `z.shape + (d + 1,)`.
    """
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 0:
        raise MomriskError(f"degree must be an integer >= 0 (static), got {show(degree)}")
    z = jnp.asarray(z)
    one = jnp.ones_like(z)
    if degree == 0:
        return one[..., None]

    def step(carry, _):
        t_prev, t = carry
        t_next = 2.0 * z * t - t_prev
        return (t, t_next), t_next

    _, rest = jax.lax.scan(step, (one, z), None, length=degree - 1)
    return jnp.moveaxis(jnp.concatenate([one[None], z[None], rest]), 0, -1)
