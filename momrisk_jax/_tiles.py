r"""A state model that does not care how big the workspace is: tiles, each with its own scaling.

`RiskModel` maps $P$ into $[-1, 1]$ once over the whole workspace. At one state $z$
then fills only a sliver of $[-1, 1]$, and the narrower the sliver (the larger the
workspace), the looser the certificate's bound: the paper's $p_K$ is the best
polynomial for $z$ spread over all of $[-1, 1]$.

`TiledModel` covers the workspace with overlapping tiles instead. Their centres
are the nodes $x_k = k\,w$ of a grid anchored at the origin (not at the workspace),
with $w_i$ the half-width of the state's own noise box along axis $i$ by default;
tile $k$ is the box $x_k + [-w, w]$, a `RiskModel` of its own (own enclosure,
scaling, $K$ and certificates). At a state $s$ the hat functions
$\phi_k(s) = \prod_i S(1 - |s_i - x_{k,i}| / w_i)$, with $S$ the $C^2$ smootherstep
($S(t) + S(1 - t) = 1$), are a partition of unity over the $2^n$ tiles around $s$,
each zero outside its tile. So

$$\mathrm{upper}(s) = \sum_k \phi_k(s)\,\mathrm{upper}_k(s) \ge P(\text{hit}),\qquad
\mathrm{lower}(s) = \sum_k \phi_k(s)\,\mathrm{lower}_k(s) \le P(\text{hit}):$$

a convex combination of bounds that are valid at $s$ (every tile with
$\phi_k(s) > 0$ contains $s$). Tiles where $K$ misses (or covers) everything $P$
can be over the tile are exactly 0 (or 1) and hold no certificate. A tile only
sees its neighbourhood, and the grid is fixed in space: the same state gets the
same bounds in a 2 m and in a 10 m workspace.

Online: the $2^n$ tiles' expansions (the non-trivial tiles are stacked into one
`RiskModel` pytree, padded to common orders) and a weighted sum, then the local
support and the Gaussian tail as for `RiskModel`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._cache import CertificateCache, Solver
from ._errors import MomriskError
from ._model import Bounds, RiskModel, _Bounded, _finish, _inputs, certify, plan, stack_models
from ._moments import check_x64
from ._problem import Problem, StateSpec
from ._scaling import scale
from ._support import LocalSupport, _smootherstep
from ._support import local_support as build_support
from ._validation import check_degree

# Past this many tiles the grid is coarsened (by whole factors): scaling each tile
# costs about a millisecond, and each non-trivial one a certificate and a plan.
MAX_TILES = 1 << 16


def tile_width(problem: Problem, *, sqrt_cov_bound: ArrayLike | None = None, gaussian_tail: bool = False) -> np.ndarray:
    r"""The default half-width $w$ of the tiles along each state axis: that of the state's own box.

    For additive noise $w_i$ is half the width of the noise's support; for a belief
    $x = s + L\xi$ it is $\sum_j \bar L_{ij} \max|\xi_j|$. An axis without noise
    gets its workspace's half-width (one tile across it).

    **Returns:** shape `(n_state,)`.
    """
    sc = scale(problem, sqrt_cov_bound=sqrt_cov_bound, gaussian_tail=gaussian_tail)
    lo, hi = sc.workspace
    spread = np.array([sc.box[v][1] - sc.box[v][0] for v in sc.state_variables]) - (hi - lo)
    half = 0.5 * spread
    return np.where(half > 0, half, np.maximum(0.5 * (hi - lo), 1.0))


class TiledModel(_Bounded):
    r"""Certified bounds as `RiskModel`'s, from overlapping tiles of the workspace (see the module docs).

    The same interface as `RiskModel` (`bounds`, `upper`, `lower`, `batch_bounds`),
    and an `equinox.Module` too: the tiles' arrays are leaves, the grid's shape and
    the state's names structure.

    **Fields:**

    - `tiles`: the non-trivial tiles' `RiskModel`s, stacked (leading axis: tile), or `None`.
    - `slots`: per grid node (flattened, C order), the index into `tiles`, or $-1$
      where the tile's risk is known: then `known` holds its `(lower, upper)`.
    - `origin`, `width`: node $k$ (a multi-index from 0) is at `origin + k * width`.
    - `shape`: static, the grid's nodes per axis.
    """

    degree: int = eqx.field(static=True)
    state_variables: tuple[str, ...] = eqx.field(static=True)
    mixing: tuple[tuple[int, ...], ...] | None = eqx.field(static=True)
    shape: tuple[int, ...] = eqx.field(static=True)
    workspace_low: Float[Array, " n"]
    workspace_high: Float[Array, " n"]
    sqrt_cov_bound: Float[Array, "n n"] | None
    tail_mass: Float[Array, ""]
    origin: Float[Array, " n"]
    width: Float[Array, " n"]
    slots: Int[Array, " T"]
    known: Float[Array, "T 2"]
    tiles: RiskModel | None
    supports: tuple[LocalSupport, ...] | None
    intervals: Float[Array, "l 2"] | None

    def __init__(
        self,
        problem: Problem,
        degree: int | None = None,
        *,
        width: ArrayLike | None = None,
        cache: CertificateCache | None | bool = None,
        solve: bool | Solver = True,
        sqrt_cov_bound: ArrayLike | None = None,
        gaussian_tail: bool = False,
        local_support: bool = True,
    ):
        r"""**Arguments:**

        - `problem`: a `Problem` with a `[state]` table.
        - `degree`: the certificates' degree $d$; defaults to `problem.degree`.
        - `width`: the tiles' half-width $w$ (scalar or per state axis); default
          `tile_width(problem, ...)`, the half-width of the state's own box. Smaller
          is tighter and costs more tiles; past `MAX_TILES` it is doubled until they fit.
        - `cache`, `solve`, `sqrt_cov_bound`, `gaussian_tail`, `local_support`: as for
          `RiskModel` (the tiles use the paper's certificates).
        """
        check_x64()
        if not isinstance(problem, Problem):
            raise MomriskError(f"problem must be a Problem, got {type(problem).__name__}")
        if problem.state is None:
            raise MomriskError("TiledModel: the problem has no [state] table; tiles cover a workspace, use RiskModel")
        degree = problem.degree if degree is None else degree
        if degree is None:
            raise MomriskError("degree: not given; set `degree` in the problem file or pass degree=")
        d = check_degree(degree)
        names = tuple(problem.state.variables)
        n = len(names)
        kwargs = {"sqrt_cov_bound": sqrt_cov_bound, "gaussian_tail": gaussian_tail}
        whole = scale(problem, **kwargs)
        lo, hi = whole.workspace
        if width is None:
            w = tile_width(problem, **kwargs)
        else:
            try:
                w = np.broadcast_to(np.asarray(width, dtype=np.float64), (n,)).copy()
            except (TypeError, ValueError):
                raise MomriskError(f"width must be a number or {n} numbers (one per state axis), got {width!r}") from None
            if not np.all(np.isfinite(w) & (w > 0)):
                raise MomriskError(f"width must be finite and > 0 along every state axis, got {w.tolist()}")
        while True:
            first, last = np.floor(lo / w), np.ceil(hi / w)
            last = np.maximum(last, first + 1)  # at least one cell per axis
            shape = tuple(int(k) for k in last - first + 1)
            if math.prod(shape) <= MAX_TILES:
                break
            w = 2.0 * w
        origin = first * w

        models, slots, known = [], [], []
        for index in itertools.product(*(range(k) for k in shape)):
            centre = origin + np.asarray(index) * w
            tile = dataclasses.replace(problem, state=StateSpec(names, centre - w, centre + w))
            sc = scale(tile, **kwargs)
            if sc.zero or not sc.active:
                slots.append(-1)
                known.append((0.0, 0.0) if sc.zero else (1.0, 1.0))
                continue
            atlases = certify(sc, d, cache=cache, solve=solve)
            slots.append(len(models))
            known.append((0.0, 1.0))
            models.append(plan(sc, atlases, d, local_support=False))
        tiles = None
        if models:
            built = [RiskModel(p) for p in models]
            orders = [m.orders for m in built]
            if orders[0] is not None and len(set(orders)) > 1:
                common = tuple(max(o[i] for o in orders) for i in range(len(orders[0])))
                built = [_with_orders(m, p, common) for m, p in zip(built, models)]
            if len({jax.tree_util.tree_structure(m) for m in built}) > 1:
                # E.g. several constraints, of which some tiles can decide one and not another.
                raise MomriskError(
                    "TiledModel: its tiles have different structures (different active constraints); "
                    "use RiskModel for this problem, or split its constraints into models of their own"
                )
            tiles = stack_models(built)

        f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
        self.degree = d
        self.state_variables = names
        lmax = whole.sqrt_cov_bound
        self.mixing = None if lmax is None else tuple(tuple(np.flatnonzero(row > 0).tolist()) for row in lmax)
        self.shape = shape
        self.workspace_low, self.workspace_high = f64(lo), f64(hi)
        self.sqrt_cov_bound = None if lmax is None else f64(lmax)
        self.tail_mass = f64(whole.tail_mass)
        self.origin, self.width = f64(origin), f64(w)
        self.slots = jnp.asarray(slots, dtype=jnp.int32)
        self.known = f64(known)
        self.tiles = tiles
        self.supports = self.intervals = None
        if local_support and whole.active and not whole.zero:
            own = {v: (dist.low, dist.high) for v, dist in problem.variables.items()}
            mixing = whole.mixing if lmax is not None else None
            self.supports = tuple(
                build_support(problem.constraints[j].polynomial, own, names, mixing) for j in whole.active
            )
            self.intervals = f64([[problem.constraints[j].lower, problem.constraints[j].upper] for j in whole.active])

    @property
    def size(self) -> tuple[int, int]:
        """`(tiles, non-trivial tiles)`."""
        return math.prod(self.shape), 0 if self.tiles is None else int(self.tiles.margin_upper.shape[0])

    def bounds(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None, *, throw: bool = False) -> Bounds:
        r"""Certified bounds at a state: `Bounds(lower, upper, result)`, as `RiskModel.bounds`.

        **Arguments:** `state` (shape `(n_state,)`), `sqrt_cov` (for a belief), `throw`.

        **Returns:** a `Bounds`. Differentiable almost everywhere: the tiles' weights
        are $C^2$ in the state.
        """
        check_x64()
        s, L, shifts, loadings, result = _inputs(self, state, sqrt_cov)
        n = len(self.shape)
        t = (s - self.origin) / self.width
        cell = jnp.clip(jnp.floor(jax.lax.stop_gradient(t)), 0.0, np.asarray(self.shape, dtype=np.float64) - 2.0)
        frac = t - cell
        cell = cell.astype(jnp.int32)
        near = jnp.stack([1.0 - _smootherstep(frac), _smootherstep(frac)])  # (2, n)
        corners = np.array(list(itertools.product((0, 1), repeat=n)), dtype=np.int32)  # (2^n, n)
        weights = jnp.prod(near[corners, np.arange(n)], axis=1)
        flat = jnp.ravel_multi_index(tuple((cell + corners).T), self.shape, mode="clip")
        slots = self.slots[flat]
        known = self.known[flat]
        if self.tiles is None:
            pairs = known
        else:
            def one(slot):
                tile = jax.tree_util.tree_map(lambda x: x[jnp.maximum(slot, 0)], self.tiles)
                return jnp.clip(jnp.stack(tile._raw_bounds(shifts, loadings)), 0.0, 1.0)

            pairs = jnp.where((slots >= 0)[:, None], jax.vmap(one)(slots), known)
        lower, upper = weights @ pairs
        return _finish(self, s, L, lower, upper, result, throw)


def _with_orders(model: RiskModel, built, orders: tuple[int, ...]) -> RiskModel:
    # A tile at the common orders: its series padded with zero coefficients (the same
    # polynomial, and its truncation bound still holds), or re-planned when its
    # expansion holds Gauss rules sized for its own orders.
    e = model.expectation
    if e.orders == orders:
        return model
    if e.series is not None:
        pad = [(0, 0)] * (e.tensor.ndim - len(orders)) + [(0, o - k) for o, k in zip(orders, e.orders)]
        return eqx.tree_at(lambda m: m.expectation.tensor, model, jnp.pad(e.tensor, pad))
    return RiskModel(plan(built.scaling, built.atlases, built.degree, orders=orders, local_support=False))
