r"""The risk of one planned step, three ways, as one pytree the compiled planners take as an argument.

A step's risk is that of the relative position $r \sim N(\mu, L L^T)$ against the
obstacle's set. `StepRisk.bounds(mu, L)` gives `(lower, upper)` for one step:

- `certified`: `momrisk_jax.risk_model(problem, degree, cover=PerState(), ...)`, the
  certified moment-SOS bound. It is built once per scenario: the belief enters as the
  state `mu` and the square root `L`, so a new estimate is new data for the same
  compiled program, never a rebuild.
- `cantelli`: Cantelli's two-moment bound (`examples.trajopt.risk.cantelli_obstacle`).
- `sampled`: a smoothed average over fixed draws (`sampled_obstacle`): an estimate, not a bound.

The two baselines are localised as in the trajectory example (`Localisation`); the
certified model localises itself. For many states at once (`StepRisk.upper_many`, the
sampling planner's rollouts) only the states whose $k\sigma$ box can reach the
obstacle's hull are evaluated, up to a fixed count; the others' bound is the Gaussian
tail mass, exactly what holds when the box misses every unsafe point.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import momrisk_jax as mr

from ..trajopt.risk import Localisation, cantelli_obstacle, sampled_obstacle
from .scenario import Scenario

METHODS = ("certified", "cantelli", "sampled")


def _model_pair(model, position, sqrt_cov):
    b = model.bounds(position, sqrt_cov)
    return b.lower, b.upper


class StepRisk(eqx.Module):
    """One way to bound (or estimate) the risk of a step, and where it can be non-trivial.

    **Fields:**

    - `name`: one of `METHODS`; `certified`: whether `upper` is a guaranteed bound.
    - `model`: the certified risk model (a pytree, traced), or `None`.
    - `fn`: `(model, mu, L) -> (lower, upper)` for one step (static).
    - `hull`: `(2, 2)` box `[lo, hi]` holding the obstacle's set for every shape.
    - `sigmas`, `tail`: $k$ and the Gaussian mass outside the $k\\sigma$ box.
    """

    name: str = eqx.field(static=True)
    certified: bool = eqx.field(static=True)
    model: mr.AbstractRiskModel | None
    fn: Callable = eqx.field(static=True)
    hull: Float[Array, "2 2"]
    sigmas: float = eqx.field(static=True)
    tail: float = eqx.field(static=True)

    def bounds(self, mu: Float[Array, " 2"], sqrt_cov: Float[Array, "2 2"]) -> tuple[Array, Array]:
        """`(lower, upper)` for one step with relative position $N(\\mu, L L^T)$."""
        return self.fn(self.model, mu, sqrt_cov)

    def uppers(self, mu: Float[Array, "M 2"], sqrt_cov: Float[Array, "M 2 2"]) -> Float[Array, " M"]:
        """The upper bound of each of `M` steps."""
        return jax.vmap(lambda m, s: self.bounds(m, s)[1])(mu, sqrt_cov)

    def gap(self, mu: Float[Array, "*b 2"], sqrt_cov: Float[Array, "*b 2 2"]) -> Float[Array, " *b"]:
        """How far the $k\\sigma$ box $\\mu + L[-k, k]^2$ misses the hull (> 0: it misses)."""
        radius = self.sigmas * jnp.sum(jnp.abs(sqrt_cov), axis=-1)
        return jnp.max(jnp.maximum(self.hull[0] - radius - mu, mu - self.hull[1] - radius), axis=-1)

    def upper_many(self, mu: Float[Array, "M 2"], sqrt_cov: Float[Array, "M 2 2"], count: int) -> Float[Array, " M"]:
        """Upper bounds for `M` states, evaluating the method on the `count` nearest only.

        A state whose box misses the hull gets the tail mass; one that may reach it but
        is not among the `count` nearest gets 1 (trivially valid, and over any limit).
        """
        gap = self.gap(mu, sqrt_cov)
        count = min(count, mu.shape[0])
        _, near = jax.lax.top_k(-gap, count)
        upper = self.uppers(mu[near], sqrt_cov[near])
        rest = jnp.where(gap > 0.0, self.tail, 1.0)
        return rest.at[near].set(upper)


def step_risk(scenario: Scenario, name: str = "certified", *, samples: int = 1000, seed: int = 0) -> StepRisk:
    """The `StepRisk` of method `name` for `scenario`'s obstacle.

    **Arguments:**

    - `scenario`: the `Scenario`.
    - `name`: `"certified"`, `"cantelli"` or `"sampled"`.
    - `samples`, `seed`: the sampled method's fixed draws.

    **Returns:** a `StepRisk`.
    """
    if name not in METHODS:
        raise ValueError(f"step_risk: name must be one of {METHODS}, got {name!r}")
    o, k = scenario.obstacle, scenario.sigmas
    tail = float(mr.advanced.gaussian_tail_mass([k, k]))
    hull = jnp.asarray(o.hull, jnp.float64)
    if name == "certified":
        reach = scenario.max_relative_std()
        # The relative position ranges over the map and beyond: a per-state model scales
        # each state's own box, so the size of this box costs nothing in tightness.
        problem = o.problem(scenario.noise(), [-30.0, -30.0], [30.0, 30.0])
        model = mr.risk_model(problem, scenario.degree, cover=mr.PerState(),
                              sqrt_cov_bound=np.diag([1.05 * reach] * 2), gaussian_tail=True)
        return StepRisk(name, True, model, _model_pair, hull, k, tail)
    loc = Localisation(o.hull, k, 0.3, tail)
    inner = cantelli_obstacle(o) if name == "cantelli" else sampled_obstacle(o, jax.random.key(seed), samples, 0.05)
    fn = lambda _, mu, sqrt_cov: loc.blend(mu, sqrt_cov, *inner(mu, sqrt_cov))
    return StepRisk(name, name == "cantelli", None, fn, hull, k, tail)
