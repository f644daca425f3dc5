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

Online, for additive noise (every tile's bound a Chebyshev series in the state):
over each cell of the grid (between $2^n$ neighbouring nodes) the weights are
polynomials of degree 5 per axis, so the whole blend is one polynomial in the
state there, of the tiles' orders + 5. It is interpolated exactly, once, on a
Lobatto grid of the cell and cut like every expansion (the dropped tail and a
rounding margin are added), so a state costs one cell's series: the gather of one
small tensor instead of $2^n$ tiles'. For a belief (the loadings change per call)
the $2^n$ tiles' expansions are evaluated at the state and blended (the non-trivial
tiles are stacked into one `RiskModel` pytree, padded to common orders). Then the
local support and the Gaussian tail as for `RiskModel`.

The tiles' bounds are blended as they are, not clipped into $[0, 1]$ first (which
would make the blend no polynomial): still a convex combination of valid bounds.

Certificates (`method="fitted"`, the default): besides the paper's, each tile has
one fitted to the laws of $z$ at the states it covers (`_tile_reference`), the
sharp certificate for their mixture, with each state weighted by its blend weight
relative to the paper's bound there, so states of risk $10^{-5}$ count as much as
states of risk $10^{-1}$. The bound is the least of the two blends (both valid),
computed cell by cell as above: twice the series, no selection.

Certificates from a grid (`method="local"`): the tile's scaling is then only as much
wider than a state's own box as the tile is (tiles an eighth of the box wide by
default), and its certificate is one of `LocalModel`'s grid certificates composed
with the affine squeeze that maps the tile's $K$ onto the grid point
(`_grid_candidates`): the least on the tile's laws, verified and lifted on the tile's
$K$. No certificate is solved per tile, so the fine grid of tiles costs plans only,
and online one series per cell, as with the paper's.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpy.polynomial.chebyshev as C
from jaxtyping import Array, ArrayLike, Float, Int

from ._atlas import Atlas
from ._cache import CertificateCache, Solver
from ._certificate import Certificate, verify
from ._errors import MomriskError, degrade
from ._local import LocalModel, _grid_intervals, _squeezed
from ._model import (
    Bounds,
    RiskModel,
    AbstractRiskModel,
    _method,
    _finish,
    _inputs,
    bound_loadings,
    certify,
    mixing_of,
    plan,
    stack_models,
    state_supports,
    support_intervals,
)
from ._chebyshev import lobatto_compression
from ._moments import _chebyshev_vector, _truncated_coefficients, check_x64, moments_at, plan_moments
from ._problem import Problem, StateSpec
from ._reduce import greatest, least
from ._scaling import BELIEF_FRACTIONS, SAMPLE_GRID, WEIGHT_FLOOR, ProblemScaling, _noise_half_widths, prepare, scale
from ._support import LocalSupport, _smootherstep
from ._validation import EPS
from ._verification import ge1_pieces, integral, lift

# Past this many tiles the grid is coarsened (by whole factors): each non-trivial tile
# costs a certificate and a plan (~0.1 s at d = 40), the others a share of the scaling
# of a block the enclosure decides (`_decide_tiles`) and a few slots of memory.
MAX_TILES = 1 << 20
# A floor on the blend weight of the tile's edge states in that law: at weight 0 the
# fitted certificate may grow large there, and the cells' series of its blend then need
# 2-3x the orders (at d = 40, 78 x 80 against 35 x 35) with a 1e3x larger rounding bound.
_EDGE = 0.03
# `method="local"`: tiles this fraction of the state's own box wide by default. Within
# 0.002 of uniform noise's support edge (risk 1e-5, d = 40) the laws of z change so fast
# across a tile that one certificate serves it badly: with tiles a quarter wide the best
# candidate there is 26x the truth (the tile's sharp bound 6.7x), an eighth wide 6.3x.
# A 2 m disk map then holds about 4,600 non-trivial tiles (1,260 at a quarter).
LOCAL_WIDTH = 0.125
METHODS = ("fitted", "paper", "local")


def tile_width(problem: Problem, *, sqrt_cov_bound: ArrayLike | None = None, gaussian_tail: bool = False) -> np.ndarray:
    r"""The default half-width $w$ of the tiles along each state axis: that of the state's own box.

    For additive noise $w_i$ is half the width of the noise's support; for a belief
    $x = s + L\xi$ it is $\sum_j \bar L_{ij} \max|\xi_j|$. An axis without noise
    gets its workspace's half-width (one tile across it).

    **Returns:** shape `(n_state,)`.
    """
    return _noise_half_widths(scale(problem, sqrt_cov_bound=sqrt_cov_bound, gaussian_tail=gaussian_tail))


class TiledModel(AbstractRiskModel):
    r"""Certified bounds as `RiskModel`'s, from overlapping tiles of the workspace (see the module docs).

    The same interface as `RiskModel` (`bounds`, `upper`, `lower`, `batch_bounds`),
    and an `equinox.Module` too: the tiles' arrays are leaves, the grid's shape and
    the state's names structure.

    **Fields:**

    - `tiles`: the non-trivial tiles' `RiskModel`s, stacked (leading axis: tile), or `None`.
    - `slots`: per grid node (flattened, C order), the index into `tiles`, or $-1$
      where the tile's risk is known: then `known` holds its `(lower, upper)`.
    - `cells`: for additive noise, the blend over each cell (between nodes $k$ and
      $k + 1$ along every axis) as Chebyshev coefficients `(lower, upper)` in the
      cell's coordinates $2 t - 1 \in [-1, 1]$, stacked; `cell_slots` (per cell,
      flattened) indexes them, or is $-1$ where the cell's value is `cell_known`;
      `cell_truncation` bounds each series' cut and rounding. `tiles` is then `None`.
    - `origin`, `width`: node $k$ (a multi-index from 0) is at `origin + k * width`.
    - `shape`: static, the grid's nodes per axis; `nontrivial`: static, the number of
      tiles that hold a certificate.
    """

    degree: int = eqx.field(static=True)
    state_variables: tuple[str, ...] = eqx.field(static=True)
    mixing: tuple[tuple[int, ...], ...] | None = eqx.field(static=True)
    shape: tuple[int, ...] = eqx.field(static=True)
    nontrivial: int = eqx.field(static=True)
    workspace_low: Float[Array, " n"]
    workspace_high: Float[Array, " n"]
    sqrt_cov_bound: Float[Array, "n n"] | None
    tail_mass: Float[Array, ""]
    origin: Float[Array, " n"]
    width: Float[Array, " n"]
    slots: Int[Array, " T"]
    known: Float[Array, "T 2"]
    tiles: RiskModel | None
    cells: Float[Array, "C 2 *orders"] | None
    cell_slots: Int[Array, " cells"] | None
    cell_known: Float[Array, "cells 2"] | None
    cell_truncation: Float[Array, " C"] | None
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
        method: str = "fitted",
        cells: bool = True,
        executor=None,
    ):
        r"""**Arguments:**

        - `problem`: a `Problem` with a `[state]` table.
        - `degree`: the certificates' degree $d$; defaults to `problem.degree`.
        - `width`: the tiles' half-width $w$ (scalar or per state axis); default
          `tile_width(problem, ...)`, the half-width of the state's own box (for
          `method="local"` an eighth of it, `LOCAL_WIDTH`). Smaller is tighter and
          costs more tiles; past `MAX_TILES` it is doubled until they fit.
        - `cache`, `solve`, `sqrt_cov_bound`, `gaussian_tail`, `local_support`: as for
          `RiskModel`.
        - `method`: `"fitted"` (default): each tile's bound is the least of the paper's
          certificate's and of one fitted to the laws of $z$ over the tile (see the
          module docs; one more certificate per tile to solve, then cached);
          `"paper"`: the paper's certificate alone; `"local"`: no solve per tile: a
          `LocalModel` of the problem is built first (its grid of interval
          certificates, paper's and fitted, solved once and cached), and each tile
          takes the one of them, composed with `LocalModel`'s squeeze onto its own
          $K$, that is least on the tile's laws of $z$ (`_grid_atlases`), verified
          and lifted. With tiles an eighth of the state's box wide, nearly as tight
          as `LocalModel` at low risk and as cheap online as `"paper"`.
        - `cells`: for additive noise, expand the blend over each grid cell as one
          polynomial (see the module docs; the default). `False` blends the $2^n$
          tiles at every state instead: the same bounds to rounding, several times
          slower.
        - `executor`: where the certificates the cache misses are solved (`get_certificates`).
        """
        d, whole = prepare(problem, degree, who="TiledModel", sqrt_cov_bound=sqrt_cov_bound,
                           gaussian_tail=gaussian_tail, method=method, methods=METHODS, needs_state=True)
        names = tuple(problem.state.variables)
        n = len(names)
        kwargs = {"sqrt_cov_bound": sqrt_cov_bound, "gaussian_tail": gaussian_tail}
        lo, hi = whole.workspace
        if width is None:
            w = _noise_half_widths(whole) * (LOCAL_WIDTH if method == "local" else 1.0)
        else:
            try:
                w = np.broadcast_to(np.asarray(width, dtype=np.float64), (n,)).copy()
            except (TypeError, ValueError):
                raise MomriskError(f"width must be a number or {n} numbers (one per state axis), got {width!r}") from None
            if not np.all(np.isfinite(w) & (w > 0)):
                raise MomriskError(f"width must be finite and > 0 along every state axis, got {w.tolist()}")
        asked, notes = w.copy(), []
        while True:
            first, last = np.floor(lo / w), np.ceil(hi / w)
            last = np.maximum(last, first + 1)  # at least one cell per axis
            shape = tuple(int(k) for k in last - first + 1)
            if math.prod(shape) <= MAX_TILES:
                break
            w = 2.0 * w
        if not np.array_equal(w, asked):
            notes.append(degrade(
                f"TiledModel: tiles of half-width {asked.tolist()} would be more than MAX_TILES = {MAX_TILES} over "
                f"this workspace; their width is doubled to {w.tolist()} (looser at low risk). A smaller "
                "workspace keeps them"
            ))
        origin = first * w

        # method="local": no solve per tile; each tile composes its certificates from
        # those of a LocalModel's grid of intervals (solved and fitted once, cached).
        source = LocalModel(problem, d, cache=cache, solve=solve, executor=executor, **kwargs) if method == "local" else None
        models, slots, known = [], [], []
        decided, undecided = _decide_tiles(problem, kwargs, origin, w, shape)
        for flat in range(math.prod(shape)):
            if flat not in undecided:
                slots.append(-1)
                known.append(decided[flat])  # every tile is in one of the two
                continue
            sc = undecided[flat]
            if source is not None:
                atlases = _grid_atlases(source, sc, d)
            else:
                atlases = certify(sc, d, method="paper", cache=cache, solve=solve)
            if method == "fitted" and len(sc.active) == 1:
                reference = _tile_reference(sc, d, atlases[sc.active[0]].paper.inside)
                atlases = certify(sc, d, method="atlas", references=reference[None], cache=cache, solve=solve)
            slots.append(len(models))
            known.append((0.0, 1.0))
            # One series per tile, no cells: the blend over a grid cell is interpolated from it.
            # A tile's notes are the model's (its tiles must share one static structure to stack).
            tile = plan(sc, atlases, d, cells=False, local_support=False)
            notes.extend(n for n in tile.notes if n not in notes)
            models.append(dataclasses.replace(tile, notes=()))
        tiles = None
        if models:
            built = [RiskModel(p) for p in models]
            orders = [m.orders for m in built]
            if orders[0] is not None and len(set(orders)) > 1:
                common = tuple(max(o[i] for o in orders) for i in range(len(orders[0])))
                built = [_with_orders(m, p, common) for m, p in zip(built, models)]
            try:
                tiles = stack_models(built)
            except MomriskError as err:
                # E.g. several constraints, of which some tiles can decide one and not another.
                raise MomriskError(
                    "TiledModel: its tiles have different structures (different active constraints); "
                    "use RiskModel for this problem, or split its constraints into models of their own"
                ) from err

        f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
        self.notes = (() if source is None else source.notes) + tuple(notes)
        self.degree = d
        self.state_variables = names
        lmax = whole.sqrt_cov_bound
        self.mixing = mixing_of(lmax)
        self.shape = shape
        self.workspace_low, self.workspace_high = f64(lo), f64(hi)
        self.sqrt_cov_bound = None if lmax is None else f64(lmax)
        self.tail_mass = f64(whole.tail_mass)
        self.origin, self.width = f64(origin), f64(w)
        self.slots = jnp.asarray(slots, dtype=jnp.int32)
        self.known = f64(known)
        self.nontrivial = len(models)
        self.tiles, self.cells, self.cell_slots, self.cell_known, self.cell_truncation = tiles, None, None, None, None
        e = None if tiles is None else tiles.expectation
        if cells and e is not None and e.series is not None:
            self.tiles = None
            self.cells, self.cell_slots, self.cell_known, self.cell_truncation = map(
                jnp.asarray, _cell_series(tiles, np.asarray(slots), np.asarray(known), shape, names, origin, w)
            )
        self.supports = self.intervals = None
        if local_support and whole.active and not whole.zero:
            self.supports, self.intervals = state_supports(whole), support_intervals(whole)

    @property
    def size(self) -> tuple[int, int]:
        """`(tiles, non-trivial tiles)`."""
        return math.prod(self.shape), self.nontrivial

    @_method
    def bounds(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None, *, throw: bool = False) -> Bounds:
        r"""Certified bounds at a state: `Bounds(lower, upper, result)`, as `RiskModel.bounds`.

        **Arguments:** `state` (shape `(n_state,)`), `sqrt_cov` (for a belief), `throw`.

        **Returns:** a `Bounds`. Differentiable almost everywhere: the tiles' weights
        are $C^2$ in the state.
        """
        return self._bounds(state, sqrt_cov, throw, None)

    def _bounds(self, state, sqrt_cov, throw: bool, side: str | None) -> Bounds:
        check_x64()
        s, L, shifts, loadings, result = _inputs(self, state, sqrt_cov)
        n = len(self.shape)
        t = (s - self.origin) / self.width
        cell = jnp.clip(jnp.floor(jax.lax.stop_gradient(t)), 0.0, np.asarray(self.shape, dtype=np.float64) - 2.0)
        frac = t - cell
        cell = cell.astype(jnp.int32)
        if self.cells is not None:
            flat = jnp.ravel_multi_index(tuple(cell), tuple(k - 1 for k in self.shape), mode="clip")
            slot = self.cell_slots[flat]
            # The members' blends (lower ones, then upper ones): each valid, so the best is.
            m, cut = self.cells.shape[1] // 2, self.cell_truncation[jnp.maximum(slot, 0)]
            rows = {None: slice(None), "lower": slice(0, m), "upper": slice(m, None)}[side]
            out = self.cells[jnp.maximum(slot, 0), rows]
            for i in reversed(range(n)):
                out = out @ _chebyshev_vector(2.0 * frac[i] - 1.0, out.shape[-1] - 1)
            lower = jnp.zeros(()) if side == "upper" else greatest(out[:m]) - cut
            upper = jnp.ones(()) if side == "lower" else least(out[-m:]) + cut
            pair = jnp.stack([lower, upper])
            lower, upper = jnp.where(slot >= 0, pair, self.cell_known[flat])
            return _finish(self, s, L, lower, upper, result, throw)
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
                return jnp.stack(tile._raw_bounds(shifts, loadings, side))

            pairs = jnp.where((slots >= 0)[:, None], jax.vmap(one)(slots), known)
        lower, upper = weights @ pairs
        return _finish(self, s, L, lower, upper, result, throw)


def _decide_tiles(problem: Problem, kwargs: dict, origin: np.ndarray, w: np.ndarray, shape: tuple[int, ...]):
    r"""The tiles whose risk the enclosure decides, found block by block; the others' scalings.

    A block of tiles (indices `start .. stop - 1` per axis) is scaled as one box, the
    union of its tiles' boxes $x_k + [-w, w]$. Where $K$ misses (covers) every value $P$
    can take over it, it does over each tile inside, whose risk is then exactly 0 (1):
    an enclosure of the block holds the range over each tile. Else the block is halved
    along every axis longer than one tile, down to single tiles, whose scaling is the
    one the tile would get alone. So a map costs a scaling per tile near the obstacles
    and a few per level elsewhere, not one per tile (a 10 m map of 162,409 tiles:
    about 2 minutes one by one).

    **Returns:** `(decided, undecided)`: `{flat index: (lower, upper)}` for the tiles
    of decided blocks (`(0, 0)`, or `(1, 1)` where $K$ covers everything; flat in C
    order), and `{flat index: ProblemScaling}` for the single tiles left.
    """
    names = tuple(problem.state.variables)
    decided, undecided = {}, {}
    stack = [(np.zeros(len(shape), dtype=int), np.asarray(shape))]
    while stack:
        start, stop = stack.pop()
        # The corner tiles' boxes computed as for one tile (`x_k -+ w`), so a single tile's is bitwise its own.
        box = dataclasses.replace(problem, state=StateSpec(names, origin + start * w - w, origin + (stop - 1) * w + w))
        sc = scale(box, **kwargs)
        if sc.zero or not sc.active:
            value = (0.0, 0.0) if sc.zero else (1.0, 1.0)
            axes = [range(a, b) for a, b in zip(start, stop)]
            for index in itertools.product(*axes):
                decided[int(np.ravel_multi_index(index, shape))] = value
        elif np.all(stop - start == 1):
            undecided[int(np.ravel_multi_index(tuple(start), shape))] = sc
        else:
            mid = (start + stop) // 2
            halves = [((a, b),) if b - a == 1 else ((a, m), (m, b)) for a, m, b in zip(start, mid, stop)]
            for part in itertools.product(*halves):
                stack.append((np.array([p[0] for p in part]), np.array([p[1] for p in part])))
    return decided, undecided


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
    return RiskModel(plan(built.scaling, built.atlases, built.degree, orders=orders, cells=False, local_support=False))


def _cell_series(tiles: RiskModel, slots, known, shape, names, origin, width):
    r"""The blend over every grid cell as one Chebyshev series in the cell's coordinates.

    In cell $c$ (nodes $c + \{0, 1\}^n$) with $t = c + (u + 1)/2$, $u \in [-1, 1]^n$,
    the blend is $\sum_b \prod_i S_{b_i}(t_i - c_i)\,B_{c+b}(s)$: each tile's bound
    $B$ a Chebyshev series in the state (its orders $e_a$ per axis), each weight a
    polynomial of degree 5 per axis. So the blend is a polynomial of degree $e_i + 5$
    in $u_i$: its values on that Lobatto grid determine its coefficients exactly,
    which are then cut as every expansion (`_truncated_coefficients`).

    With several members per tile (`method="fitted"`), each member's blend gets its
    own series: rows `(lower_1 .. lower_M, upper_1 .. upper_M)`.

    **Returns:** `(cells, cell_slots, cell_known, truncation)`: the series
    `(C, 2M, *orders)` of the cells that hold one, padded to common orders; per cell
    (flattened, C order) its index there or $-1$; per cell the constant
    `(lower, upper)` where all its corners are the same known tile; per series the
    bound on its cut and rounding.
    """
    e = tiles.expectation
    series = e.series
    n = len(shape)
    axes = [names.index(v) for v in series.names]
    degrees = [5] * n
    for a, i in enumerate(axes):
        degrees[i] += e.orders[a]
    fracs = [0.5 * (lobatto_compression(g)[0] + 1.0) for g in degrees]
    smooth = [np.asarray(_smootherstep(f)) for f in fracs]
    # A tile's rows: each member's outside, then each member's inside; its bounds
    # 1 - outside - cut - margin and inside + cut + margin, member by member.
    members = tiles.members
    tensor = np.asarray(e.tensor)
    cut = np.asarray(e.truncation)[:, None]
    margins = np.asarray(tiles.row_margins)  # (T, 2M)
    offsets = np.concatenate([1.0 - cut - margins[:, :members], cut + margins[:, members:]], axis=1)  # (T, 2M)
    sign = np.repeat([-1.0, 1.0], members)
    centers = [np.asarray(c) for c in series.centers]
    halfwidths = [np.asarray(h) for h in series.halfwidths]
    corners = list(itertools.product((0, 1), repeat=n))
    grid = (2 * members, *(g + 1 for g in degrees))
    # The largest 1-norm of a value's row in each axis's values-to-coefficients map.
    spread = math.prod(float(np.abs(lobatto_compression(g)[1]).sum(axis=1).max()) for g in degrees)
    # The cells whose corners are all the same known tile are constant: found at once
    # (a 10 m map has 160,000 cells, of which a thousand or so hold a series).
    cell_shape = tuple(k - 1 for k in shape)
    grid_slots, grid_known = np.reshape(slots, shape), np.reshape(known, (*shape, 2))
    at = lambda a, b: a[tuple(slice(c, c + k) for c, k in zip(b, cell_shape))]
    first_known = at(grid_known, corners[0])
    constant = np.ones(cell_shape, dtype=bool)
    for b in corners:
        constant &= (at(grid_slots, b) < 0) & np.all(at(grid_known, b) == first_known, axis=-1)
    cell_slots = np.full(math.prod(cell_shape), -1, dtype=np.int32)
    cell_known = first_known.reshape(-1, 2).copy()
    kept, cuts = [], []
    for flat in np.flatnonzero(~constant.ravel()):
        cell = np.unravel_index(flat, cell_shape)
        nodes = [int(np.ravel_multi_index(tuple(np.add(cell, b)), shape)) for b in corners]
        values = np.zeros(grid)
        for b, k in zip(corners, nodes):
            weight = np.ones(())
            for i in range(n):
                weight = np.multiply.outer(weight, smooth[i] if b[i] else 1.0 - smooth[i])
            if slots[k] < 0:
                values += weight * np.repeat(known[k], members).reshape((-1,) + (1,) * n)
                continue
            j = slots[k]
            v = tensor[j]
            for a, i in enumerate(axes):
                x = origin[i] + (cell[i] + fracs[i]) * width[i]
                vander = np.polynomial.chebyshev.chebvander((x - centers[a][j]) / halfwidths[a][j], e.orders[a])
                v = np.tensordot(v, vander, axes=([1], [1]))
            # Axes now (row, *series axes in `axes` order): to state order, size 1 where a tile is constant.
            v = np.moveaxis(v, list(range(1, len(axes) + 1)), [1 + i for i in axes]) if axes else v
            v = v.reshape((-1,) + tuple(grid[1 + i] if i in axes else 1 for i in range(n)))
            v = sign.reshape((-1,) + (1,) * n) * v + offsets[j].reshape((-1,) + (1,) * n)
            values += weight * v
        coefficients, dropped = _truncated_coefficients(np.moveaxis(values, 0, -1), degrees)
        # Rounding: each value is off by at most `error` (the tiles' sums, generously);
        # the values-to-coefficients maps take a sum of errors to at most `spread` times
        # it, and their own sums add a few ulps of the values each.
        size = max(
            (float(np.abs(tensor[slots[k]]).sum() + np.abs(offsets[slots[k]]).max()) for k in nodes if slots[k] >= 0),
            default=1.0,
        )
        error = (2 * sum(o + 1 for o in e.orders) + 8 * 2**n) * EPS * size
        rounding = math.prod(grid[1:]) * (spread * error + 4 * n * EPS * float(np.abs(values).max()) * spread)
        cell_slots[flat] = len(kept)
        cell_known[flat] = 0.0
        kept.append(coefficients)
        cuts.append(dropped + rounding)
    if not kept:
        kept, cuts = [np.zeros((2 * members,) + (1,) * n)], [0.0]
    orders = [max(c.shape[1 + i] for c in kept) for i in range(n)]
    cells = np.stack([np.pad(c, [(0, 0)] + [(0, o - k) for o, k in zip(orders, c.shape[1:])]) for c in kept])
    return cells, cell_slots, np.asarray(cell_known, dtype=np.float64), np.asarray(cuts)


def _tile_reference(sc: ProblemScaling, degree: int, inside: np.ndarray) -> np.ndarray:
    r"""The law of $z$ a tile's fitted certificate is sharp for: a mixture of its states' laws.

    Over a grid of sample states $s$ of the tile $x_k + [-w, w]$ (for a belief, with
    $L$ at `BELIEF_FRACTIONS` of its bound), the law of $z$ at $s$ gets the weight
    $\max(\phi_k(s), 0.03) / \max(U(s), 10^{-8})$: its blend weight (kept off 0 at
    the tile's edge) over the paper's bound $U$ there. Minimising $E[p]$ under the mixture then minimises
    $\sum_s \max(\phi_k(s), 0.03)\,U_p(s) / U(s)$, the tile's bounds relative to the
    paper's, so low-risk states are not drowned out by high-risk ones.

    **Arguments:** `sc`, `degree`: the tile's scaling and $d$; `inside`: the paper's
    $p_K$ (its Chebyshev coefficients, `(d + 1,)`).

    **Returns:** the mixture's Chebyshev moments, shape `(d + 1,)`.
    """
    laws, weights = _tile_laws(sc, degree)
    return _mixture(laws, weights, laws @ inside)


def _mixture(laws: np.ndarray, weights: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """The laws' mixture, each weighted by its blend weight over the bound there (floored at `WEIGHT_FLOOR`)."""
    weights = weights / np.maximum(bound, WEIGHT_FLOOR)
    return weights @ laws / weights.sum()


def _tile_laws(sc: ProblemScaling, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """The laws of $z$ at a tile's sample states, `(S, d + 1)`, and their blend weights (kept off 0), `(S,)`."""
    (j,) = sc.active
    s = sc.scalings[j]
    names = sc.state_variables
    n = len(names)
    lo, hi = sc.workspace
    node, w = 0.5 * (lo + hi), 0.5 * (hi - lo)
    # Moving by name only: shift ranges would be static fields, one compilation per tile.
    plan_ = plan_moments(sc.problem.constraints[j].polynomial, sc.problem.variables, degree, sc.box, sc.mixing, names)
    axis = np.linspace(-1.0, 1.0, SAMPLE_GRID.get(n, 2))
    grid = np.stack(np.meshgrid(*([axis] * n), indexing="ij"), axis=-1).reshape(-1, n)
    weights = np.maximum(np.prod(np.asarray(_smootherstep(1.0 - np.abs(grid))), axis=1), _EDGE)
    fractions = (None,) if sc.sqrt_cov_bound is None else BELIEF_FRACTIONS
    states = node + w * grid
    loadings = [{} if f is None else bound_loadings(sc, f) for f in fractions]
    laws = np.concatenate([np.asarray(moments_at(plan_, s.center, s.halfwidth, states, ld, names)) for ld in loadings])
    return laws, np.tile(weights, len(fractions))


_grid_intervals_jit = jax.jit(_grid_intervals)


def _grid_candidates(source: LocalModel, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    r"""The certificates of `source`'s grid that hold for $K = [a, b] \subseteq [-1, 1]$: `(inside, outside)`.

    For the upper bound the grid intervals $J \supseteq K$ that `LocalModel` would
    use (`_grid_intervals`), each member of each; for the lower bound those
    $J \subseteq K$. Each as it is, and where $J$ has an end at $\pm 1$ also composed
    with `LocalModel`'s squeeze $\psi$ (an affine contraction of $[-1, 1]$ that maps
    $K$'s end exactly onto the grid point, see `_squeezed`): $p_J \circ \psi \ge 1$ on
    $K$ (for the complement, on $[-1, 1] \setminus K$) and $\ge 0$ on $[-1, 1]$. The
    composition is interpolated at the $d + 1$ Lobatto points, so its coefficients
    carry rounding: the chosen one is verified and lifted (`_grid_atlases`).

    **Returns:** two arrays of shape `(N, d + 1)`, distinct rows, the constant 1
    (trivially valid) among them.
    """
    g, d = source.grid, source.degree
    upper, inner = _grid_intervals_jit(jnp.asarray(a), jnp.asarray(b), g)
    # p(psi(x)) at the Lobatto points x, back to coefficients: exact for degree d.
    nodes, inverse = lobatto_compression(d)
    out = []
    for (rows, cols, _), table, squeeze_inner in ((upper, source.inside, False), (inner, source.outside, True)):
        found = [np.eye(d + 1)[:1]]  # the trivial certificate, 1 (bound 1, or 0 below)
        pairs = sorted({(i, j) for i, j in zip(np.asarray(rows).tolist(), np.asarray(cols).tolist()) if i < j})
        if pairs:
            i, j = (jnp.asarray(v) for v in zip(*pairs))
            # LocalModel's own maps: psi where the interval ends at +-1, the identity elsewhere.
            psis = np.asarray(_squeezed(jnp.asarray(nodes), a, b, i, j, g, inner=squeeze_inner))
            for (i, j), psi in zip(pairs, psis):
                members = np.asarray(table[i, j])
                found.append(members)
                # A contraction of [-1, 1] (a 0 / 0 at an end, were there one, fails this too).
                if not np.array_equal(psi, nodes) and np.all(np.abs(psi) <= 1.0):
                    found.append(members @ (inverse.T @ C.chebvander(psi, d)).T)
        out.append(np.unique(np.concatenate(found), axis=0))
    return out[0], out[1]


def _grid_atlases(source: LocalModel, sc: ProblemScaling, d: int) -> tuple[Atlas | None, ...]:
    r"""A tile's certificates (`method="local"`): the best of `_grid_candidates` for its laws, verified.

    The candidates are scored on the tile's laws of $z$ at its sample states
    (`_tile_laws`): for the upper bound the one whose worst ratio $E[p]/U$ over the
    tile's inner sample states is least ($U$ the least candidate bound at each), for
    the lower bound the least $E[\bar p]$ on the mixture of the laws weighted by
    $1/U$ (so low-risk states count as much as high-risk ones). Both are lifted to
    feasibility on this tile's $K$ exactly (`lift`: the composition's rounding) and
    checked again (`verify`).

    **Returns:** one `Atlas` (of one certificate) per constraint, `None` where trivial.
    """
    (j,) = sc.active
    a, b = sc.scalings[j].interval
    inside, outside = _grid_candidates(source, a, b)
    laws, weights = _tile_laws(sc, d)
    values = laws @ inside.T
    least_bound = np.min(values, axis=1)
    # Upper: minimax, the candidate whose worst ratio to the best candidate over the
    # tile's inner sample states is least (at the noise's support edge the mixture's
    # choice was 1.6x looser: 41.6 against 26.5x the truth, uniform, d = 40).
    ratios = np.where((weights > _EDGE)[:, None], values / np.maximum(least_bound, WEIGHT_FLOOR)[:, None], 0.0)
    # Lower: the least on the mixture of the laws, each weighted by one over its least bound.
    mixture = _mixture(laws, weights, least_bound)
    picks = {"inside": int(np.argmin(ratios.max(axis=0))), "outside": int(np.argmin(outside @ mixture))}
    polys, lifts = [], []
    for side, rows in (("inside", inside), ("outside", outside)):
        p, lifted = lift(rows[picks[side]], ge1_pieces(a, b, side))
        polys.append(p)
        lifts.append(lifted)
    cert = Certificate(
        d, a, b, polys[0], polys[1], lifts[0], lifts[1], integral(polys[0]), integral(polys[1]),
        "lp", "grid", {"source": f"LocalModel grid of {source.grid.shape[0] - 1}"}, 0.0,
    )
    verify(cert)
    return tuple(Atlas((cert,)) if k == j else None for k in range(len(sc.scalings)))
