r"""Per-step risk along a trajectory, with its block-diagonal Jacobian.

A chance-constrained planner bounds the risk of each step $t$ at its own planned
state $s_t$ (and square-root covariance $L_t$): $r_t = f(s_t, L_t, \dots)$. The
Jacobian of $(r_0, \dots, r_T)$ in $(s_0, \dots, s_T)$ is then block diagonal, and
differentiating one step, `vmap`ped over the steps, gets every block for the cost of
about one step per output (reverse mode) or per coordinate (forward mode), where
`jax.jacfwd` through the whole plan would take one evaluation per decision variable.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._model import Bounds


def per_step_bounds(
    fn: Callable[..., Bounds | tuple[Array, Array]],
    states: Float[Array, "T n"],
    *args: Array,
) -> tuple[Float[Array, "T *r"], Float[Array, "T *r"], Float[Array, "T *r n"]]:
    r"""Bounds at every step of a trajectory and the derivative of each upper bound in its step's state.

    **Arguments:**

    - `fn`: `fn(state, *args_t)` for one step, returning a `Bounds` (e.g.
      `model.bounds`) or a pair `(lower, upper)` of arrays of any one shape `r`
      (several obstacles at once, say).
    - `states`: the planned states, shape `(T, n)`.
    - `*args`: per-step arguments with a leading axis of `T` (square-root
      covariances `(T, n, n)`, obstacle positions, ...).

    **Returns:** `(lower, upper, jacobian)` of shapes `(T, *r)`, `(T, *r)` and
    `(T, *r, n)`, with `jacobian[t] = d upper_t / d states[t]` (the diagonal blocks;
    every other block is zero). Taken in reverse mode where the $r$ values per step are
    at most $2n$, else forward.
    """

    def one(state, *rest):
        def f(s):
            out = fn(s, *rest)
            lower, upper = (out.lower, out.upper) if isinstance(out, Bounds) else out
            return upper, (lower, upper)

        # Reverse mode unless the step has many more bounds than coordinates. With a
        # per-state model at d = 40 a forward tangent costs several values, a backward
        # pass about one: 20 steps of one obstacle took 3.4-5 ms reverse against 11-14 ms
        # forward (n = 2), of three obstacles 15-19 ms against 63-69. Each of the r
        # backward passes runs through all r bounds, so reverse grows as r^2, forward
        # as n r. has_aux hands back the values from the same forward pass.
        r = math.prod(jax.eval_shape(f, state)[0].shape)
        jacobian = jax.jacrev if r <= 2 * math.prod(jnp.shape(state)) else jax.jacfwd
        jac, (lower, upper) = jacobian(f, has_aux=True)(state)
        return lower, upper, jac

    return jax.vmap(one)(states, *args)
