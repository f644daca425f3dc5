r"""Per-step risk along a trajectory, with its block-diagonal Jacobian.

A chance-constrained planner bounds the risk of each step $t$ at its own planned
state $s_t$ (and square-root covariance $L_t$): $r_t = f(s_t, L_t, \dots)$. The
Jacobian of $(r_0, \dots, r_T)$ in $(s_0, \dots, s_T)$ is then block diagonal, and
forward mode over the $n$ coordinates of one step, `vmap`ped over the steps, gets
every block for about $n$ evaluations per step, where `jax.jacfwd` through the
whole plan would take one per decision variable.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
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
    every other block is zero).
    """

    def one(state, *rest):
        def f(s):
            out = fn(s, *rest)
            lower, upper = (out.lower, out.upper) if isinstance(out, Bounds) else out
            return upper, (lower, upper)

        # has_aux hands back the values from the same forward pass.
        jac, (lower, upper) = jax.jacfwd(f, has_aux=True)(state)
        return lower, upper, jac

    return jax.vmap(one)(states, *args)
