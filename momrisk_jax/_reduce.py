"""Least and greatest entries with a derivative that is never 0 / 0.

`jnp.min` differentiates by finding the entries equal to the result and averaging
their tangents, `sum(t * (x == min)) / count`. Under `jit` of `vmap` of `jacfwd`, XLA
may compute `x` once for the reduction and once more for the comparison, in other
fusions with other rounding; then no entry equals the result, the count is 0 and the
derivative is NaN (seen in a planner's Jacobians of the local support). Here the
entry `argmin` picks always counts, and so does every entry within rounding of it:
at a tie (a symmetric polynomial's mirrored Bernstein coefficients) the derivative is
still the average of the tied entries', as `jnp.min`'s is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._validation import EPS


@jax.custom_jvp
def _least(x: Array) -> Array:
    return jnp.min(x, axis=-1)


def least_weights(x: Array) -> tuple[Array, Array]:
    r"""`(least, weights)` over the last axis: the least entry and the weights its derivative averages with.

    The weights are $1/n$ on the $n$ entries tied with the least (within rounding,
    and always the one `argmin` picks), 0 elsewhere: $d\,\min x = \sum_i w_i\, dx_i$.
    """
    i = jnp.argmin(x, axis=-1)
    m = jnp.take_along_axis(x, i[..., None], axis=-1)[..., 0]
    near = 16.0 * EPS * jnp.max(jnp.abs(x), axis=-1)
    ties = (x <= (m + near)[..., None]) | (jnp.arange(x.shape[-1]) == i[..., None])
    ties = ties.astype(x.dtype)
    return m, ties / jnp.sum(ties, axis=-1, keepdims=True)


@_least.defjvp
def _least_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    m, w = least_weights(x)
    # `where`, not `w * t`: a tangent that is not finite off the ties stays out.
    return m, jnp.sum(jnp.where(w > 0, w * t, 0.0), axis=-1)


def least(x: Array, axis: int = -1) -> Array:
    """`x.min(axis)`, differentiated as the average of its (near-)tied entries', the picked one always among them."""
    return _least(jnp.moveaxis(jnp.asarray(x), axis, -1))


def greatest(x: Array, axis: int = -1) -> Array:
    """`x.max(axis)`, likewise."""
    return -least(-jnp.asarray(x), axis)
