r"""Per-step collision risk of a planned position, three ways, as pure JAX functions.

Each method gives, for the mean position $s_t$, the square-root covariance $L_t$ of
the position error and the obstacles' reference points $c_j(t)$, one number per
obstacle for the chance constraints:

- `momrisk`: the certified upper bound of `momrisk_jax.risk_model` with a per-state
  cover (moment-SOS indicator certificates for a grid of intervals, $z$ scaled over
  each step's own noise box; the noise is $N(0, I)$ truncated at $\pm k$ per
  standardised component, and the Gaussian mass beyond is added), or a tiled one
  (tiles of the whole map). The library localises it itself: where a step's box cannot reach an
  obstacle the bound is exactly the tail mass.
- `cantelli`: the two-moment bound $P(f \ge l) \le \sigma^2 / (\sigma^2 + (l - \mu)^2)$,
  $\mu < l$, with the exact mean and variance of each constraint polynomial $f$
  (Gauss–Hermite times the parameters' Gauss rules), as in risk-contour planners.
- `sampled`: a sigmoid-smoothed sample average of the indicator over fixed draws
  (a scenario approach; not a bound).

The two baselines share one *localisation* (momrisk does not use it). If the
planned position is so far from an obstacle's hull that the $k\sigma$ box $s + L[-k, k]^2$ misses it, the robot can only
hit it when the noise leaves that box, so $P(\text{hit}) \le P(\xi \notin [-k, k]^2)$,
the tail mass. Near the obstacle the method's own number is used, and in between a
smooth weight $w \in [0, 1]$ blends the two: $w\,b + (1 - w)\,\text{tail}$ is a valid
upper bound wherever both $b$ and the tail are, and it is one everywhere $w < 1$. This
is what keeps a sum over 40 steps and three obstacles meaningful: a polynomial
certificate on one scaling of a big workspace never reaches zero far from its
set, and neither does Cantelli.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import momrisk_jax as mr

from .scenario import STATE, Obstacle, Scenario

# (local position (2,), sqrt_cov (2, 2)) -> (lower, upper) for one obstacle.
ObstacleRisk = Callable[[Array, Array], tuple[Array, Array]]


def _smootherstep(t: Array) -> Array:
    # C^2: value and first two derivatives are 0 at t = 0 and match 1 at t = 1.
    t = jnp.clip(t, 0.0, 1.0)
    return t**3 * (t * (6.0 * t - 15.0) + 10.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Localisation:
    r"""Where an obstacle can matter: the $k\sigma$ box of the position meets its hull.

    **Fields:**

    - `hull`: `(2, 2)` box `[lo, hi]` holding the unsafe set (local coordinates).
    - `sigmas`: $k$.
    - `width`: the blending distance beyond the inner box.
    - `tail`: $P(\xi \notin [-k, k]^2)$ for $\xi \sim N(0, I_2)$.
    """

    hull: np.ndarray
    sigmas: float
    width: float
    tail: float

    def weight(self, position: Array, sqrt_cov: Array) -> Array:
        """1 where the $k\\sigma$ box may touch the hull, 0 from `width` beyond, smooth between."""
        radius = self.sigmas * jnp.sum(jnp.abs(sqrt_cov), axis=1)
        gap = jnp.maximum(jnp.maximum(self.hull[0] - radius - position, position - self.hull[1] - radius), 0.0)
        return jnp.prod(1.0 - _smootherstep(gap / self.width))

    def blend(self, position: Array, sqrt_cov: Array, lower: Array, upper: Array) -> tuple[Array, Array]:
        """`(w lower, w upper + (1 - w) tail)`: bounds valid near and far (see the module docstring)."""
        w = self.weight(position, sqrt_cov)
        return w * lower, w * upper + (1.0 - w) * self.tail


@dataclasses.dataclass(frozen=True, eq=False)
class RiskMethod:
    """A way to bound (or estimate) the per-step risk of every obstacle along a trajectory.

    The steps are split into windows, each with its own per-obstacle functions: a
    certificate built for the largest noise of its window only is much tighter
    early on, where the noise is small (it grows like $t^{3/2}$).

    **Fields:**

    - `name`: `"momrisk"`, `"cantelli"` or `"sampled"`.
    - `windows`: `(start, stop)` step ranges, in order, covering `0..T`.
    - `obstacles`: for each window, one `(position, sqrt_cov) -> (lower, upper)` per
        obstacle, in the obstacle's local coordinates.
    - `localisations`: one per obstacle, blended into the functions' values, or
        `None` where the functions localise themselves (momrisk's models).
    - `certified`: whether `upper` is a guaranteed bound.
    """

    name: str
    windows: tuple[tuple[int, int], ...]
    obstacles: tuple[tuple[ObstacleRisk, ...], ...]
    localisations: tuple[Localisation, ...] | None
    certified: bool

    def _step(self, window: int) -> Callable[[Array, Array, Array], tuple[Array, Array]]:
        def step(position, sqrt_cov, references):
            pairs = []
            locs = self.localisations or (None,) * len(self.obstacles[window])
            for f, loc, ref in zip(self.obstacles[window], locs, references):
                local = position - ref
                pair = f(local, sqrt_cov)
                pairs.append(pair if loc is None else loc.blend(local, sqrt_cov, *pair))
            lower, upper = zip(*pairs)
            return jnp.stack(lower), jnp.stack(upper)

        return step

    def bounds_and_jacobian(
        self, positions: Float[Array, "T1 2"], sqrt_covs: Float[Array, "T1 2 2"], references: Float[Array, "T1 n 2"]
    ) -> tuple[Float[Array, "T1 n"], Float[Array, "T1 n"], Float[Array, "T1 n 2"]]:
        """`(lower, upper)` for every step and obstacle, and the derivatives of `upper`.

        Step $t$'s risk depends on $s_t$ only, so the Jacobian is block diagonal
        (`momrisk_jax.per_step_bounds`).

        **Arguments:**

        - `positions`: planned (mean) positions, `(T + 1, 2)`.
        - `sqrt_covs`: $L_t$ of the position error, `(T + 1, 2, 2)`.
        - `references`: the obstacles' reference points, `(T + 1, n_obstacles, 2)`.

        **Returns:** `(lower, upper, d upper / d position)`, of shapes `(T + 1, n)`,
        `(T + 1, n)` and `(T + 1, n, 2)`.
        """
        parts = [
            mr.per_step_bounds(self._step(w), positions[a:b], sqrt_covs[a:b], references[a:b])
            for w, (a, b) in enumerate(self.windows)
        ]
        return tuple(jnp.concatenate(p) for p in zip(*parts))


def windows(steps: int, count: int) -> tuple[tuple[int, int], ...]:
    """Split the steps `0..steps` into `count` consecutive windows of (nearly) equal length."""
    edges = np.linspace(0, steps + 1, count + 1).round().astype(int)
    return tuple((int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]))


def sqrt_cov_bound(sqrt_covs: np.ndarray) -> np.ndarray:
    """$\\bar L_{ij} = \\max_t |L_{t,ij}|$: its zeros tell the model which entries of $L$ are zero."""
    return np.abs(np.asarray(sqrt_covs)).max(axis=0)


def localisations(scenario: Scenario, width: float) -> tuple[Localisation, ...]:
    """One `Localisation` per obstacle of `scenario`."""
    tail = mr.advanced.gaussian_tail_mass([scenario.sigmas] * 2)
    return tuple(Localisation(o.hull, scenario.sigmas, width, tail) for o in scenario.obstacles)


# ---------------------------------------------------------------------------------
# momrisk: certified moment-SOS bounds.
# ---------------------------------------------------------------------------------


def momrisk_models(
    scenario: Scenario,
    window: tuple[int, int],
    *,
    local_support: bool = True,
    width=None,
    method: str = "default",
    model: str = "local",
    grid: int | None = None,
) -> tuple[mr.AbstractRiskModel, ...]:
    """One model per obstacle for the steps of `window`, over the whole map.

    Its state box is the map (`Scenario.extent`) in the obstacle's local coordinates,
    for the reference points of the window's steps, and its square-root-covariance
    bound the largest $|L_t|$ of the window. Off the map the bounds are `(0, 1)` (the
    model's `state_outside_workspace`). The library does the localisation:

    - `model="tiled"`: `cover=mr.Tiles(width, local_support)`. Each tile has its own
      scaling (with `method="fitted"`, certificates composed from a per-state grid's),
      so the bound at a position does not depend on how big the map is; with the local
      support (default) it is exactly 0 (plus the tail mass) wherever the step's own
      noise box cannot reach the obstacle.
    - `model="local"` (the default): `cover=mr.PerState(grid)`, which scales the obstacle polynomial
      over each step's own box $s_t + L_t[-k, k]^2$: tighter still, and blind to the
      larger noise of later steps. `width` and `local_support=False` are a tiled
      cover's: given with it they raise, rather than be ignored.

    `method`: `"default"` (the cover's own: the shipped `mr.Canonical()` with a per-state
    cover at a shipped degree, else `mr.Fitted()`), `"canonical"`, `"fitted"` or `"paper"`.
    """
    if grid is not None and model != "local":
        raise ValueError("momrisk_models: grid is a per-state cover's; pass it with model='local'")
    if model == "local" and (width is not None or not local_support):
        # A per-state cover has no tiles and is exactly 0 wherever a step's box misses the
        # obstacle by construction: say so rather than build something else than asked.
        raise ValueError("momrisk_models: width and local_support=False are a tiled cover's; pass them with model='tiled'")
    a, b = window
    lmax = sqrt_cov_bound(scenario.sqrt_covs()[a:b])
    noise = mr.truncated_normal(0.0, 1.0, -scenario.sigmas, scenario.sigmas)
    models = []
    for j, o in enumerate(scenario.obstacles):
        refs = scenario.references()[a:b, j]
        low, high = scenario.extent[0] - refs.max(axis=0), scenario.extent[1] - refs.min(axis=0)
        problem = o.problem(noise, low, high)
        certificates = {"default": None, "canonical": mr.Canonical(), "fitted": mr.Fitted(), "paper": mr.Paper()}[method]
        if model == "local":
            cover = mr.PerState() if grid is None else mr.PerState(grid=grid)
        else:
            cover = mr.Tiles(width=width, local_support=local_support)
        models.append(mr.risk_model(problem, scenario.degree, cover=cover, certificates=certificates,
                                    sqrt_cov_bound=lmax, gaussian_tail=True))
    return tuple(models)


def momrisk_method(
    scenario: Scenario,
    n_windows: int = 1,
    *,
    local_support: bool = True,
    width=None,
    method: str = "default",
    model: str = "local",
    grid: int | None = None,
) -> RiskMethod:
    """The certified chance constraint: `model.bounds(s - c(t), sqrt_cov=L_t)` per obstacle and window.

    `n_windows`: time windows, each with its own models (the noise grows 7-fold over
    the horizon; a `TiledModel`'s tiles and certificates follow the window's largest
    noise). The rest: see `momrisk_models`.
    """
    if model not in ("tiled", "local"):
        raise ValueError(f"momrisk_method: model must be 'tiled' or 'local', got {model!r}")
    spans = windows(scenario.steps, n_windows)
    kwargs = {"local_support": local_support, "width": width, "method": method, "model": model, "grid": grid}
    models = [momrisk_models(scenario, span, **kwargs) for span in spans]
    pair = lambda m: lambda p, L: (lambda b: (b.lower, b.upper))(m.bounds(p, L))
    return RiskMethod("momrisk", spans, tuple(tuple(pair(m) for m in ms) for ms in models), None, True)


# ---------------------------------------------------------------------------------
# cantelli: two exact moments and the one-sided Chebyshev inequality.
# ---------------------------------------------------------------------------------


def _gaussian_rule(obstacle: Obstacle, poly) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """A tensor rule over $\\xi \\sim N(0, I_2)$ and the parameters, exact for `poly`$^2$."""
    n_state = poly.degree + 1  # x = s + L xi: the degree in each xi is at most the total degree
    xi, w = np.polynomial.hermite_e.hermegauss(n_state)
    axes = {"xi1": (xi, w / w.sum()), "xi2": (xi, w / w.sum())}
    for v, d in obstacle.parameters.items():
        if v in poly.variables:
            axes[v] = d.gauss_rule(poly.degree_in(v) + 1)
    grids = np.meshgrid(*[a[0] for a in axes.values()], indexing="ij")
    weights = np.prod(np.meshgrid(*[a[1] for a in axes.values()], indexing="ij"), axis=0)
    return {v: g.ravel() for v, g in zip(axes, grids)}, weights.ravel()


def cantelli_obstacle(obstacle: Obstacle) -> ObstacleRisk:
    """Cantelli's one-sided bound for one obstacle, `(local position, sqrt_cov) -> (0, upper)` (not localised)."""
    rules = [_gaussian_rule(obstacle, c.polynomial) for c in obstacle.constraints]

    def bounds(position, sqrt_cov):
        upper = jnp.asarray(1.0)
        for c, (nodes, w) in zip(obstacle.constraints, rules):
            xi = jnp.stack([nodes["xi1"], nodes["xi2"]])
            x = position[:, None] + sqrt_cov @ xi
            values = {**{k: jnp.asarray(v) for k, v in nodes.items()}, STATE[0]: x[0], STATE[1]: x[1]}
            f = c.polynomial.evaluate(values)
            mean = w @ f
            var = w @ (f - mean) ** 2
            # One-sided Chebyshev (Cantelli) for whichever side of [l, u] the mean is on;
            # with the mean inside, nothing better than 1 follows from two moments.
            below = jnp.where(mean < c.lower, var / (var + (c.lower - mean) ** 2), 1.0)
            above = jnp.where(mean > c.upper, var / (var + (mean - c.upper) ** 2), 1.0)
            # The intersection is no likelier than any one of its constraints.
            upper = jnp.minimum(upper, jnp.minimum(below, above))
        return jnp.asarray(0.0), upper

    return bounds


def cantelli_method(scenario: Scenario, width: float = 0.3) -> RiskMethod:
    """The two-moment baseline (a valid bound for the untruncated Gaussian, but loose)."""
    return RiskMethod(
        "cantelli",
        ((0, scenario.steps + 1),),
        (tuple(cantelli_obstacle(o) for o in scenario.obstacles),),
        localisations(scenario, width),
        True,
    )


# ---------------------------------------------------------------------------------
# sampled: smoothed scenario approximation.
# ---------------------------------------------------------------------------------


def sampled_obstacle(obstacle: Obstacle, key: Array, n: int, smoothing: float) -> ObstacleRisk:
    """A sigmoid-smoothed average over `n` fixed draws, `(local position, sqrt_cov) -> (estimate, estimate)`."""
    k_noise, k_par = jax.random.split(key)
    xi = jax.random.normal(k_noise, (2, n), jnp.float64)
    params = {
        v: d.sample(jax.random.fold_in(k_par, i), (n,)) for i, (v, d) in enumerate(obstacle.parameters.items())
    }

    def soft_inside(x, p):
        # Each side of each constraint through a sigmoid of (an estimate of) the
        # signed distance to its level set, f / |grad_x f|: the smoothing is then
        # `smoothing` metres for every shape, however its polynomial is scaled.
        out = 1.0
        for c in obstacle.constraints:
            f = lambda y: c.polynomial.evaluate({STATE[0]: y[0], STATE[1]: y[1], **p})
            value, grad = jax.value_and_grad(f)(x)
            scale = smoothing * jnp.sqrt(grad @ grad + 1e-12)
            out = out * jax.nn.sigmoid((value - c.lower) / scale) * jax.nn.sigmoid((c.upper - value) / scale)
        return out

    def bounds(position, sqrt_cov):
        x = position[:, None] + sqrt_cov @ xi
        estimate = jnp.mean(jax.vmap(soft_inside, in_axes=(1, 0))(x, params))
        return estimate, estimate

    return bounds


def sampled_method(
    scenario: Scenario, n: int = 1000, smoothing: float = 0.05, seed: int = 1, width: float = 0.3
) -> RiskMethod:
    """The sampled baseline over `n` fixed draws of the noise and the parameters."""
    keys = jax.random.split(jax.random.key(seed), len(scenario.obstacles))
    return RiskMethod(
        "sampled",
        ((0, scenario.steps + 1),),
        (tuple(sampled_obstacle(o, k, n, smoothing) for o, k in zip(scenario.obstacles, keys)),),
        localisations(scenario, width),
        False,
    )

