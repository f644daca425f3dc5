r"""A per-state scalar under `vmap`: run in chunks, and differentiated from its per-state gradient.

Plain `jax.vmap` of a model's bound, or of its gradient, runs every stage over the
whole batch at once. A per-state model's stages are large (quadratures of a few
thousand points a state), so over thousands of states they spill from cache to main
memory, where `lax.map` over chunks of a few dozen states runs in cache: at d = 40,
10,000 states, value+grad of the upper bound took 210 us a state under plain `vmap`
and 151 in chunks of 16 (2 cores, 2026-12-25).

`per_state(f, chunk)` is `f` with two rules. Under `vmap` over more than `chunk`
states it maps over chunks (`custom_vmap`). Its derivative is the per-state gradient,
computed in the same chunks, applied to the tangent (`custom_jvp`, with a tangent
linear in the inputs' tangents, so reverse mode transposes it): `vmap` of `grad` then
costs what the chunked map of `grad` costs. Forward mode and forward-over-reverse
(`jax.hessian`) work; reverse-over-reverse raises (a `custom_vmap` has no transpose).
Batches of at most `chunk` states, and batches over the data itself (stacked
models), map plainly.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, PyTree

from ._errors import MomriskError


def _batched(fn: Callable, chunk: int) -> Callable:
    """`fn(data, *xs)`, whose `vmap` maps chunks of `chunk` states where the batch is larger and `data` is not batched."""

    def call(data, *xs):
        # The custom_vmap sees arrays only: a pytree with None in it (a partitioned
        # model's) breaks the tree checks of its forward-mode rule.
        leaves, tree = jax.tree_util.tree_flatten(data)
        n = len(leaves)
        unflat = lambda flat: fn(jax.tree_util.tree_unflatten(tree, flat[:n]), *flat[n:])

        @custom_vmap
        def op(*flat):
            return unflat(flat)

        @op.def_vmap
        def rule(axis_size, in_batched, *flat):
            if not any(in_batched):
                # (Forward mode over this rule asks for the part batched in both the
                # primals and the tangents, which may be none of it.)
                out = unflat(flat)
                return out, jax.tree_util.tree_map(lambda _: False, out)
            if axis_size <= chunk or any(in_batched[:n]):
                out = jax.vmap(lambda *a: unflat(a), in_axes=[0 if b else None for b in in_batched], axis_size=axis_size)(*flat)
            else:
                xs = tuple(x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))) for x, b in zip(flat[n:], in_batched[n:]))
                out = jax.lax.map(lambda a: unflat((*flat[:n], *a)), xs, batch_size=chunk)
            return out, jax.tree_util.tree_map(lambda _: True, out)

        return op(*leaves, *xs)

    return call


def per_state(f: Callable[..., Array], chunk: int) -> Callable[..., Array]:
    r"""`f(data, *xs)`, a scalar per state, chunked under `vmap` and differentiated from its gradient in `xs`.

    **Arguments:**

    - `f`: `f(data, *xs) -> scalar`; `data` a pytree of arrays (a model's), `xs` the
      per-state inputs (the state, a square-root covariance).
    - `chunk`: the states evaluated together under `vmap` (a model's `default_chunk`).

    **Returns:** `g` with `g(data, *xs) == f(data, *xs)` and
    $dg = \sum_i \nabla_{x_i} f \cdot dx_i$. `data` is not differentiated: a tangent
    for it raises.
    """
    value = _batched(f, chunk)
    gradient = _batched(lambda data, *xs: jax.value_and_grad(f, argnums=tuple(range(1, 1 + len(xs))))(data, *xs), chunk)

    @jax.custom_jvp
    def g(data: PyTree, *xs: Array) -> Array:
        return value(data, *xs)

    @functools.partial(g.defjvp, symbolic_zeros=True)
    def _(primals, tangents):
        data, *xs = primals
        if not all(isinstance(t, SymbolicZero) for t in jax.tree_util.tree_leaves(tangents[0])):
            raise MomriskError(
                "a model's bounds are differentiable in the state and sqrt_cov, not in the model's own arrays; "
                "differentiate with respect to the state (and L) only"
            )
        v, grads = gradient(data, *xs)
        terms = [jnp.vdot(d, t) for d, t in zip(grads, tangents[1:]) if not isinstance(t, SymbolicZero)]
        return v, sum(terms) if terms else jnp.zeros_like(v)

    return g
