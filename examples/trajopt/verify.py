r"""Monte Carlo verification of a planned trajectory: its real collision probability.

The real model, not the certified one: the position error follows the *untruncated*
linear-Gaussian dynamics ($e_0 \sim N(0, \Sigma_0)$, $e_{t+1} = A e_t + B w_t$,
$w_t \sim N(0, W)$), so it is correlated along the trajectory, and each obstacle's
parameters are drawn once per sample and kept for the whole run. A sample collides
if at some step it is inside some obstacle.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from .scenario import STATE, Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class MonteCarlo:
    """A Monte Carlo estimate of the risk of one trajectory.

    **Fields:**

    - `risk`, `stderr`: $P(\\text{collision at any step})$ and its standard error.
    - `upper95`: the one-sided 95 % Clopper–Pearson upper confidence limit of `risk`
        (informative where no sample collides, and the standard error is 0).
    - `step_risk`, `step_stderr`: `(T + 1,)`, the same for each step on its own.
    - `samples`: the number of samples.
    """

    risk: float
    stderr: float
    upper95: float
    step_risk: np.ndarray
    step_stderr: np.ndarray
    samples: int


def _stderr(p, n):
    return np.sqrt(p * (1.0 - p) / n)


@functools.lru_cache(maxsize=4)
def _hit_counter(scenario: Scenario, chunk: int):
    """The jitted count of collisions for one chunk of runs (compiled once per scenario)."""
    a, b = (jnp.asarray(m) for m in scenario.dynamics)
    init_chol = jnp.asarray(np.linalg.cholesky(scenario.initial_cov))
    noise_chol = jnp.asarray(np.linalg.cholesky(scenario.accel_cov))
    references = jnp.asarray(scenario.references())
    obstacles = scenario.obstacles

    @jax.jit
    def hits(key, means):
        k_init, k_noise, k_par = jax.random.split(key, 3)
        e0 = jax.random.normal(k_init, (chunk, 4), jnp.float64) @ init_chol.T
        w = jax.random.normal(k_noise, (scenario.steps, chunk, 2), jnp.float64) @ noise_chol.T
        params = [
            {
                v: d.sample(jax.random.fold_in(k_par, 100 * j + i), (chunk,))
                for i, (v, d) in enumerate(o.parameters.items())
            }
            for j, o in enumerate(obstacles)
        ]

        def inside(e, mean, refs):
            x = mean + e[:, :2]
            hit = jnp.zeros(chunk, bool)
            for o, p, ref in zip(obstacles, params, refs):
                local = x - ref
                values = {STATE[0]: local[:, 0], STATE[1]: local[:, 1], **p}
                here = jnp.ones(chunk, bool)
                for c in o.constraints:
                    f = c.polynomial.evaluate(values)
                    here = here & (f >= c.lower) & (f <= c.upper)
                hit = hit | here
            return hit

        def advance(e, w_t):
            nxt = e @ a.T + w_t @ b.T
            return nxt, nxt

        _, rest = jax.lax.scan(advance, e0, w)
        errors = jnp.concatenate([e0[None], rest])
        per_step = jax.vmap(inside)(errors, means, references)  # (T + 1, chunk)
        return per_step.sum(axis=1), jnp.any(per_step, axis=0).sum()

    return hits


def monte_carlo(
    scenario: Scenario, positions: np.ndarray, samples: int = 100_000, seed: int = 0, chunk: int = 25_000
) -> MonteCarlo:
    """Estimate the collision probability of the mean trajectory `positions`.

    **Arguments:**

    - `scenario`: the scenario (dynamics, noise, obstacles).
    - `positions`: `(T + 1, 2)` planned mean positions.
    - `samples`: number of sampled runs (rounded up to whole chunks).
    - `seed`: the random seed; chunk `i` uses `fold_in(key(seed), i)`, so plans
        verified with the same seed see the same noise (common random numbers).
    - `chunk`: runs simulated together (memory is proportional to it).

    **Returns:** a `MonteCarlo`.
    """
    hits = _hit_counter(scenario, chunk)
    means = jnp.asarray(positions)
    base = jax.random.key(seed)
    step_hits, any_hits = np.zeros(scenario.steps + 1), 0
    n_chunks = math.ceil(samples / chunk)
    for i in range(n_chunks):
        s, h = hits(jax.random.fold_in(base, i), means)
        step_hits += np.asarray(s)
        any_hits += int(h)
    n = n_chunks * chunk
    risk, step_risk = any_hits / n, step_hits / n
    upper95 = 1.0 if any_hits == n else float(scipy.stats.beta.ppf(0.95, any_hits + 1, n - any_hits))
    return MonteCarlo(risk, float(_stderr(risk, n)), upper95, step_risk, _stderr(step_risk, n), n)
