"""Monte Carlo estimates of the risk: the uncertified reference the bounds are checked against.

Sampling runs in JAX, one jitted chunk at a time, so 10^8 samples need no more
memory than one chunk. The random stream is fixed by `seed` and `chunk`: chunk
`i` uses `fold_in(key(seed), i)` and variable `v` within it
`fold_in(chunk_key, index of v in problem.variables)`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import MomriskError, show
from ._problem import Problem


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise MomriskError(f"{name} must be an integer >= 1, got {show(value)}")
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
        raise MomriskError(f"seed must be an integer, got {show(seed)}")
    s = problem.validate_state(state)
    used = set().union(*(c.polynomial.variables for c in problem.constraints))
    # Unused variables cannot change the indicator, so they are not sampled; the
    # index in the fold_in is still the position among all variables, so adding an
    # unused variable does not change the other streams.
    sampled = tuple((j, name, dist) for j, (name, dist) in enumerate(problem.variables.items()) if name in used)
    constraints = tuple((c.polynomial, c.lower, c.upper) for c in problem.constraints)
    state_variables = () if s is None else problem.state.variables
    size = min(chunk, n_samples)
    hits = _chunk_hits(sampled, constraints, state_variables, size)
    shifts = jnp.asarray(np.zeros(0) if s is None else s)
    base = jax.random.key(seed)
    count = 0
    for i, start in enumerate(range(0, n_samples, size)):
        count += int(hits(jax.random.fold_in(base, i), min(size, n_samples - start), shifts))
    p = count / n_samples
    return p, math.sqrt(p * (1.0 - p) / n_samples)


# Compiling the samplers (Beta's rejection loop especially) costs far more than a
# chunk of samples, so the jitted step is kept per problem content and chunk size:
# repeated estimates (other seeds, other states) reuse it. Every key part is
# hashable: distributions are frozen dataclasses (or hash by identity), and
# polynomials hash structurally.
@functools.lru_cache(maxsize=32)
def _chunk_hits(sampled, constraints, state_variables, size):
    @jax.jit
    def hits(key, n_valid, shifts):
        values = {}
        for j, name, dist in sampled:
            try:
                values[name] = dist.sample(jax.random.fold_in(key, j), (size,))
            except MomriskError as e:
                raise MomriskError(f"variables.{name}: {e}") from None
        for name, shift in zip(state_variables, shifts):
            if name in values:  # a state variable no constraint uses is not sampled
                values[name] = values[name] + shift
        inside = jnp.ones((size,), dtype=bool)
        for poly, lower, upper in constraints:
            p = poly.evaluate(values)
            inside = inside & (p >= lower) & (p <= upper)
        # The last chunk is drawn at full size (one compilation) and masked.
        return jnp.sum(inside & (jnp.arange(size) < n_valid))

    return hits
