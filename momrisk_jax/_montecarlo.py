"""Monte Carlo estimates of the risk: the uncertified reference the bounds are checked against.

Sampling runs in JAX, one jitted chunk at a time, so 10^8 samples need no more
memory than one chunk. The random stream is fixed by `seed` and `chunk`: chunk
`i` uses `fold_in(key(seed), i)` and variable `v` within it
`fold_in(chunk_key, index of v in problem.variables)`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import MomriskError
from ._problem import Problem


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise MomriskError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def monte_carlo(
    problem: Problem,
    n_samples: int = 1_000_000,
    seed: int = 0,
    state=None,
    chunk: int = 1_000_000,
) -> tuple[float, float]:
    r"""Estimate $P(l_j \le P_j(x, q) \le u_j\ \forall j)$ by sampling.

    Constraints are checked in the problem's own coordinates (no scaling), with
    $x_i = s_i + w_i$ for the state variables.

    **Arguments:**

    - `problem`: the problem; every variable a constraint uses must have a
        samplable distribution (not `moments`).
    - `n_samples`: how many joint samples.
    - `seed`: the random seed; the same `seed` and `chunk` give the same estimate.
    - `state`: the state `s`, one value per `[state]` variable; `None` without one.
    - `chunk`: samples per jitted step (memory is proportional to it).

    **Returns:** `(estimate, standard_error)`, the standard error being
    $\sqrt{p(1 - p)/n}$.
    """
    n_samples = _positive_int(n_samples, "n_samples")
    chunk = _positive_int(chunk, "chunk")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise MomriskError(f"seed must be an integer, got {seed!r}")
    s = problem.validate_state(state)
    shifts = {} if s is None else dict(zip(problem.state.variables, s.tolist()))
    used = set().union(*(c.polynomial.variables for c in problem.constraints))
    # Unused variables cannot change the indicator, so they are not sampled; the
    # index in the fold_in is still the position among all variables, so adding an
    # unused variable does not change the other streams.
    sampled = [(j, name, dist) for j, (name, dist) in enumerate(problem.variables.items()) if name in used]
    size = min(chunk, n_samples)

    @jax.jit
    def hits(key, n_valid):
        values = {}
        for j, name, dist in sampled:
            try:
                w = dist.sample(jax.random.fold_in(key, j), (size,))
            except MomriskError as e:
                raise MomriskError(f"variables.{name}: {e}") from None
            values[name] = w + shifts[name] if name in shifts else w
        inside = jnp.ones((size,), dtype=bool)
        for c in problem.constraints:
            p = c.polynomial.evaluate(values)
            inside = inside & (p >= c.lower) & (p <= c.upper)
        # The last chunk is drawn at full size (one compilation) and masked.
        return jnp.sum(inside & (jnp.arange(size) < n_valid))

    base = jax.random.key(seed)
    count = 0
    for i, start in enumerate(range(0, n_samples, size)):
        count += int(hits(jax.random.fold_in(base, i), min(size, n_samples - start)))
    p = count / n_samples
    return p, math.sqrt(p * (1.0 - p) / n_samples)
