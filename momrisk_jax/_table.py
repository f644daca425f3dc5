r"""A certificate table read at per-state entries: the least member's bound, in one operation.

`LocalModel` keeps a table of certificates, a block of members (rows of Chebyshev
coefficients) and their margins for every grid interval, and bounds the risk at a
state by the least member of a few entries that the state picks. Written as
`table[index]`, a dot product and a minimum, this is right but slow on a CPU under
`vmap`: XLA gathers every picked block element by element into a batch-sized array
before it contracts it. At d = 40 that is 8 blocks of 37 x 41 a state, 97 kB
written out and read back, 44 us of the 115 us of an upper bound.

`least_member` is the same arithmetic as one operation. Batched on a CPU, it loops
over the states and reads each block where it lies; nothing batch-sized is written.
Its derivative needs only the least member's coefficients (tie-averaged, as
`least`'s), which it returns from the same loop when differentiated: a tangent of
$k \times r \times e$ numbers, where the gathered blocks were $k \times j \times e$
per moment vector. A batch of at most `_GATHERED` states (a planner's path, a
`lax.map` chunk), a batched table and any backend but the CPU take the plain gather:
a small batch's blocks stay in cache, and a GPU gathers well.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap
from jaxtyping import Array, Float, Int

from ._reduce import least_weights


def _least(blocks, margins, moments, coefficients: bool):
    # blocks (k, j, e), margins (k, j), moments (k, r, e): the least over (r, j) per k.
    # A matrix-vector product per moment vector: one three-index einsum over r ran
    # 1.3-1.7x slower (XLA's CPU dot with k a batch axis and r a free one).
    r = moments.shape[1]
    values = jnp.stack([jnp.einsum("kje,ke->kj", blocks, moments[:, i]) for i in range(r)], axis=1)
    values = values + margins[:, None, :]
    k, _, j = values.shape
    m, w = least_weights(values.reshape(k, r * j))
    if not coefficients:
        return m
    w = w.reshape(k, r, j)
    return m, jnp.stack([jnp.einsum("kj,kje->ke", w[:, i], blocks) for i in range(r)], axis=1)


def _least_at(table, margins, index, moments, coefficients: bool):
    return _least(table[index], margins[index], moments, coefficients)


def _looped(table, margins, index, moments, coefficients: bool):
    # One state at a time, each block read in place (a dynamic slice, not a gather).
    def one(_, args):
        i, x = args
        pick = lambda t: jnp.stack([jax.lax.dynamic_index_in_dim(t, i[n], keepdims=False) for n in range(i.shape[0])])
        return None, _least(pick(table), pick(margins), x, coefficients)

    return jax.lax.scan(one, None, (index, moments))[1]


# Up to this many states a batch gathers: at d = 40, 16 and 64 states a batch of the
# looped form (value and coefficients) took 29 us a state against 24 gathered; 10,000
# states took 25 looped against 86-100 gathered (2 cores, 2026-12-25).
_GATHERED = 64


def _custom(coefficients: bool):
    @custom_vmap
    def op(table, margins, index, moments):
        return _least_at(table, margins, index, moments, coefficients)

    @op.def_vmap
    def rule(axis_size, in_batched, table, margins, index, moments):
        table_batched, margins_batched, index_batched, moments_batched = in_batched
        index = index if index_batched else jnp.broadcast_to(index, (axis_size, *index.shape))
        moments = moments if moments_batched else jnp.broadcast_to(moments, (axis_size, *moments.shape))
        out_batched = (True, True) if coefficients else True
        if table_batched or margins_batched:
            axes = (0 if table_batched else None, 0 if margins_batched else None, 0, 0)
            f = lambda t, g, i, x: _least_at(t, g, i, x, coefficients)
            return jax.vmap(f, in_axes=axes)(table, margins, index, moments), out_batched
        gathered = jax.vmap(lambda i, x: _least_at(table, margins, i, x, coefficients))
        looped = lambda i, x: _looped(table, margins, i, x, coefficients)
        if axis_size <= _GATHERED:
            return gathered(index, moments), out_batched
        return jax.lax.platform_dependent(index, moments, cpu=looped, default=gathered), out_batched

    return op


_value, _value_and_coefficients = _custom(False), _custom(True)


def _flat(table: Array, axes: int) -> Array:
    table = jnp.asarray(table)
    return jnp.reshape(table, (-1, *table.shape[table.ndim - axes :]))


@jax.custom_jvp
def least_member(
    table: Float[Array, "*grid j e"],
    margins: Float[Array, "*grid j"],
    index: Int[Array, " k"],
    moments: Float[Array, "k r e"],
) -> Float[Array, " k"]:
    r"""$b_k = \min_{r, j} \big( \sum_e T_{i_k j e}\, m_{k r e} + \mu_{i_k j} \big)$: the least member's bound at each picked entry.

    Entry $i_k$ of the table holds members $j$, each a Chebyshev series $T_{i_k j}$
    with a margin $\mu_{i_k j}$; each of the entry's $r$ moment vectors $m_{kr}$ (the
    law of $z$, and the law squeezed onto the entry's interval) gives every member
    a valid bound, and the least of them is one.

    **Arguments:**

    - `table`: the members' coefficients, shape `(*grid, j, e)`.
    - `margins`: their margins, shape `(*grid, j)`.
    - `index`: the picked entries, shape `(k,)`, counted over the flattened `grid`
      axes (row-major).
    - `moments`: `r` moment vectors per picked entry, shape `(k, r, e)`.

    **Returns:** the bounds, shape `(k,)`. Differentiable in `moments` in either mode,
    with `least`'s derivative at ties; the table and margins are data (no tangent).
    """
    return _value(_flat(table, 2), _flat(margins, 1), index, moments)


@least_member.defjvp
def _least_member_jvp(primals, tangents):
    table, margins, index, moments = primals
    # The least member's coefficients are piecewise constant in the moments: computed
    # with no tangent, so nothing differentiates the loop (it has no reverse mode).
    frozen = jax.lax.stop_gradient
    flat = [frozen(_flat(table, 2)), frozen(_flat(margins, 1))]
    value, coefficients = _value_and_coefficients(*flat, index, frozen(moments))
    dot = lambda m: jnp.einsum("kre,kre->k", coefficients, m)
    # The value again, plus exactly 0: a transform around this rule (a second
    # derivative) sees the value's own derivative, the coefficients, through it.
    return value + dot(moments - frozen(moments)), dot(tangents[3])
