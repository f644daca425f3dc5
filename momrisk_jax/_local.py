r"""A state-adaptive scaling: $z$ scaled over each state's own range of $P$, with certificates for a grid of intervals.

At a state $s$ the polynomial only takes values in the enclosure
$[\underline P(s), \overline P(s)]$ of `LocalSupport` (the state's own box: $s$ plus the
noise's support, or $s + L[-k, k]^n$ for a belief). `LocalModel` scales $z$ over that
interval, $z = (P - c(s))/h(s)$, instead of over the range $P$ takes on the whole
workspace. So the law of $z$ at $s$ fills $[-1, 1]$ whatever the size of the
workspace, and $K$ becomes $K(s) = [a(s), b(s)]$, $a = (l - c)/h$, $b = (u - c)/h$.

**Validity.** A certificate $p$ ($p \ge 1$ on $J$, $p \ge 0$ on $[-1, 1]$) of any
interval $J \supseteq K(s) \cap [-1, 1]$ gives $P(z \in K(s)) \le E[p(z)]$; the
complement certificate $\bar p$ of any $J \subseteq K(s)$ gives
$P(z \in K(s)) \ge 1 - E[\bar p(z)]$. The model keeps certificates for the intervals
$J_{ij} = [g_i, g_j]$ of a fixed grid $g$ of $[-1, 1]$ (Chebyshev–Lobatto points: dense
near $\pm 1$, where $K(s)$ ends when the risk is small). For the upper bound each end
of $K(s)$ is rounded outward to the grid, for the lower bound inward, and the bound
is that of the nearest grid point, handed over to the next one with $C^2$ weights in
the last quarter of each grid step (`_pick_up`): every term is valid, so the bound is, and it is continuous in
$s$. Where the upper bound's interval has one end at $\pm 1$ (so it holds all of
$[-1, 1]$ on that side of $K(s)$, the usual case at low risk), its certificate is
also applied to $z' = \psi(z)$, an affine contraction of $[-1, 1]$ into itself that
fixes the opposite end ($1$ for $[-1, g_j]$) and maps $K(s)$'s end exactly onto the
grid point (`_squeezed`):
rounding out puts the law's mass between the two into the bound, which in the far
tail can be several times the risk, while the squeeze costs a fraction of a grid
step over the distance to the fixed end. As $[-1, b]$ and $[a, 1]$ hold
$K(s) \cap [-1, 1]$ too, the upper bound is also taken over their grid intervals,
squeezed, and is the least of the three blends: where the enclosure reaches past one
end of $K$ but the law does not (a loose enclosure), that end costs nothing. The
lower bound's inner intervals with an end at $\pm 1$ are squeezed too, by a
contraction that fixes that end and maps $K(s)$'s other end exactly onto the grid
point, so that $\psi(z) \in J$ exactly when $z \in K(s)$ (the complement
certificates were fitted to the laws as they are).

A grid interval no sample state reached takes the certificates of the nearest
solved interval that holds it (upper bound) or that it holds (lower bound), or else
the trivial ones (upper 1, lower 0): valid too (`_fill`).

**Fitted certificates** (`method="fitted"`, the default). Each grid interval has the
paper's certificate and, per group of sample states (a grid over the workspace; for a
belief at each of `BELIEF_FRACTIONS` of $\bar L$), two fitted ones
(`get_certificate(reference=...)`): one to the mixture of the laws of $z$ at the
states whose bounds use it, each law weighted by one over the paper's bound there (so
states at risk $10^{-5}$ count as much as states at $10^{-1}$), and one to the law at
the state where that bound is least, the farthest into the tail (a mixture fit is
pulled towards the body: at the worst uniform state of `bench_workspace`, 55x the
truth against 21x). The bound is the least (for the lower bound, the greatest) of them.

**Moments.** $E[T_k(z)]$ in the local scaling are computed at the Gauss nodes,
compressed onto at most $d + 1$ points of their own range (`MomentPlan.local_measure`):
exact, and stable however narrow $[c - h, c + h]$ is, and cheap to take in the
squeezed scalings too.
Where $K$ misses (or covers) the enclosure the bounds are exactly 0 (or 1), as for
`RiskModel`'s local support.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._bulk import get_certificates
from ._cache import CertificateCache, Solver
from ._errors import MomriskError, SolverError, degrade
from ._model import (
    Bounds,
    AbstractRiskModel,
    _finish,
    _inputs,
    _rounding_margin,
    loadings_of,
    mixing_of,
    state_supports,
    support_intervals,
)
from ._chebyshev import lobatto_points
from ._pack import GRID, canonical_laws, canonical_members
from ._moments import MomentPlan, _weighted_moments, check_x64, local_scaling, plan_moments
from ._problem import Problem
from ._reduce import least
from ._table import least_member
from ._scaling import BELIEF_FRACTIONS, WEIGHT_FLOOR, _noise_half_widths, prepare
from ._support import BLEND, LocalSupport, _smootherstep

METHODS = ("canonical", "fitted", "paper")
# Sample states for the fitted laws: spaced this fraction of the state's own box's
# half-width along each axis, at most this many (coarsened by whole factors). In the far
# tail K(s)'s end crosses a grid interval within a few such steps, so at 0.25 an interval
# saw one or two laws, and a state between them got 36x its truth (uniform noise, risk
# 1e-5, d = 40) where at 0.1 it gets 6.4x (the sharp bound: 5x), for about the same build.
_SPACING = 0.1
# The sample grid is anchored at the origin (the multiples of the spacing), not at the
# workspace, so a state near an obstacle sees the same samples, laws and certificates
# in a 2 m and a 10 m map; it is coarsened only past this many states in all. Only
# the enclosure is evaluated at each (about 1.5 us); moments only at those that
# reach K (at most `_MAX_NODES` quadrature points).
_MAX_SAMPLES = 1 << 22
_REACH_SLICE = 1 << 15
# ... and at most this many quadrature points (`_nodes_per_state`) over those that need
# certificates, or the spacing doubles: a polynomial coupling three state variables has a
# tensor rule of 41 x 41 x 61 nodes at d = 40; sampled as densely as the disk, its build
# was still running after 15 minutes in 5+ GB.
# (The trajectory example's star and dumbbell at d = 30: 115,000 nodes x 11,000 samples.)
_MAX_NODES = 1 << 32
# The fraction of a grid step over which an end's weight passes to the next grid
# point (`_pick_up`): smaller is tighter on average, and steeper in between.
_HANDOVER = 0.25
# Grid steps around each interval the samples reach whose certificates are solved too.
_NEIGHBOURS = 3


def _pick_up(x: Array, g: Array) -> tuple[Array, Array, Array]:
    r"""Grid points $\ge x$: `(tight, loose, w)`, the least such index, the next one, and the weight of the least.

    $w = S(u / \tau)$ with $u = (g_j - x) / (g_j - g_{j-1})$, $\tau$ = `_HANDOVER`:
    all weight is on the least point $g_j \ge x$ except within $\tau$ of a grid step
    below it, where it passes to $g_{j+1}$, the only choice valid once $x$ passes
    $g_j$. So a blend of valid choices, $C^2$ in $x$, that pays for one grid step of
    rounding, not two, over most of each step. Below $g_0$ the same with the spacing
    of $g_0, g_1$.
    """
    n = g.shape[0] - 1
    j = jnp.clip(jnp.searchsorted(g, jax.lax.stop_gradient(x), side="left"), 0, n)
    step = jnp.where(j > 0, g[j] - g[jnp.maximum(j - 1, 0)], g[1] - g[0])
    return j, jnp.minimum(j + 1, n), _smootherstep((g[j] - x) / (_HANDOVER * step))


def _pick_down(x: Array, g: Array) -> tuple[Array, Array, Array]:
    """Grid points $\\le x$: `_pick_up` mirrored."""
    n = g.shape[0] - 1
    j, loose, w = _pick_up(-x, -g[::-1])
    return n - j, n - loose, w


def _combinations(left, right) -> tuple[Array, Array, Array]:
    # The 4 grid intervals (left end x right end) and their product weights.
    (ti, li, wi), (tj, lj, wj) = left, right
    rows = jnp.stack([ti, ti, li, li])
    cols = jnp.stack([tj, lj, tj, lj])
    weights = jnp.stack([wi * wj, wi * (1.0 - wj), (1.0 - wi) * wj, (1.0 - wi) * (1.0 - wj)])
    return rows, cols, weights


def _grid_intervals(a: Array, b: Array, g: Array):
    r"""`(upper, inner)`: the grid intervals, and weights, around and inside $K(s) = [a, b]$.

    `upper` holds three families (`FAMILIES`), each a valid bound on its own: the
    4 intervals around $K(s)$, and the 2 around $[-1, b]$ and the 2 around $[a, 1]$
    (supersets of $K(s) \cap [-1, 1]$ that end at $\pm 1$, so the squeeze applies:
    tighter where the enclosure reaches past one end of $K$ but the law of $z$
    does not, as for the moving dumbbell of `examples/trajopt`). `inner`: the 4
    intervals inside $K(s)$, for the lower bound.
    """
    (ti, li, wi), (tj, lj, wj) = _pick_down(jnp.clip(a, -1.0, 1.0), g), _pick_up(jnp.clip(b, -1.0, 1.0), g)
    rows, cols, weights = _combinations((ti, li, wi), (tj, lj, wj))
    n, zero = g.shape[0] - 1, jnp.zeros_like(tj)
    upper = (
        jnp.concatenate([rows, jnp.stack([zero, zero, ti, li])]),
        jnp.concatenate([cols, jnp.stack([tj, lj, zero + n, zero + n])]),
        jnp.concatenate([weights, jnp.stack([wj, 1.0 - wj, wi, 1.0 - wi])]),
    )
    return upper, _combinations(_pick_up(a, g), _pick_down(b, g))


# The upper bound's families of grid intervals (slices of `_grid_intervals`'s `upper`).
FAMILIES = ((0, 4), (4, 6), (6, 8))


def _least_family(weights: Array, values: Array) -> Array:
    """The least of the families' blended bounds, `sum(weights * values)` over each family's slice."""
    return least(jnp.stack([jnp.sum(weights[..., i:j] * values[..., i:j], axis=-1) for i, j in FAMILIES], axis=-1))


def _reaches(a, b, edge: float = 1.0 + 2.0 * BLEND):
    # K(s) = [a, b] meets [-1, 1] (or misses it by less than the blend to 0 takes, see
    # `support_weights`) and does not cover it: a state whose bounds need certificates.
    return (a < edge) & (b > -edge) & ~((a <= -1.0) & (b >= 1.0))


@functools.partial(jax.checkpoint, policy=jax.checkpoint_policies.nothing_saveable)
def _local_law(moments: MomentPlan, enclosure, interval, shifts, loadings):
    # The local scaling at one state: the measure of z (values, weights), and K(s) = [a, b].
    # Recomputed in reverse mode rather than saved: its convolutions are (d + 1)^2 points
    # per part, which under `vmap` of a gradient put a batch's residuals in main memory.
    vals, w = moments.local_measure(shifts, loadings)
    c, h = local_scaling(*enclosure, vals)
    return (vals - c) / h, w, (interval[0] - c) / h, (interval[1] - c) / h


def _squeezed(z: Array, a: Array, b: Array, rows: Array, cols: Array, g: Array, inner: bool = False) -> Array:
    r"""The values of $z' = \psi(z)$ for each grid interval $J = [g_i, g_j]$ of a bound, `(k, n)`.

    Rounding an end of $K(s) \cap [-1, 1] = [a, b]$ to the grid (outward for the upper
    bound, inward for the lower) puts the law's mass between them into the bound, and
    in the far tail that mass can be several times the risk itself. Where $J$'s other
    end is the grid's own ($g_i = -1$, so $K(s)$ reaches past $-1$ too), an affine
    contraction $\psi$ of $[-1, 1]$ into itself that maps $b$ onto $g_j$ exactly
    removes the rounding:

    - upper bound ($J \supseteq K(s)$, $g_j \ge b$): $\psi$ fixes $1$,
      $\psi(z) = 1 - \rho (1 - z)$, $\rho = (1 - g_j)/(1 - b) \le 1$, so
      $\psi(K(s) \cap [-1, 1]) \subseteq J$ and $P(z \in K) \le E[p_J(\psi(z))]$;
    - lower bound (`inner`, $J \subseteq K(s)$, $g_j \le b$): $\psi$ fixes $-1$,
      $\psi(z) = -1 + \rho (1 + z)$, $\rho = (1 + g_j)/(1 + b) \le 1$, so
      $\{z \in [-1, 1] : \psi(z) \in J\} = K(s) \cap [-1, 1]$ exactly and
      $P(z \in K) \ge 1 - E[\bar p_J(\psi(z))]$.

    Either way $\psi([-1, 1]) \subseteq [-1, 1]$, where the certificates are
    non-negative, for the price of squeezing the law by $\rho$ (a fraction of a grid
    step over $1 \mp b$). Mirrored where $g_j = 1$. Other intervals: $\psi$ = identity.
    """
    n = g.shape[0] - 1
    a, b = jnp.clip(a, -1.0, 1.0), jnp.clip(b, -1.0, 1.0)
    # An empty or one-point interval (i >= j: lower 0, upper 1 whatever z is) stays as it is.
    top = (rows == 0) & (cols < n) & (rows < cols)
    bottom = (cols == n) & (rows > 0) & (rows < cols)

    def contract(fixed: float, end: Array, target: Array, where: Array) -> Array:
        # psi(fixed) = fixed, psi(end) = target; a safe denominator where not applied
        # (the branch not taken must not put 0 / 0 into the gradient).
        rho = (target - fixed) / jnp.where(where, end - fixed, 1.0)
        return fixed + rho[:, None] * (z - fixed)

    sign = -1.0 if inner else 1.0
    return jnp.where(
        top[:, None],
        contract(sign, b, g[cols], top),
        jnp.where(bottom[:, None], contract(-sign, a, g[rows], bottom), z),
    )


def _upper_squeezed(m, moments_of, z, a, b, rows, cols, g):
    r"""The moments of $\psi(z)$ (`_squeezed`) on each upper grid interval: four moment computations, not eight.

    $\psi$ is not the identity only on an interval with an end at the grid's own
    ($g_0 = -1$ or $g_n = 1$). Among the upper bound's families (`FAMILIES`) those
    are the second and third families' $[-1, g_j]$ and $[g_i, 1]$, and any of the
    first family's four intervals with such an end, which is then one of them (the
    first family's ends are the second's and third's). So the second and third
    families' moments are computed, and the first family takes theirs where its
    interval is one of them and $m$ (the identity) elsewhere: the same numbers (value+grad
    of the default model at d = 40, 10,000 states: about 8 % faster, plain `vmap`).
    """
    (f1, f1_end), (f2, _), (_, f3_end) = FAMILIES
    ends = moments_of(_squeezed(z, a, b, rows[f2:f3_end], cols[f2:f3_end], g))
    same = (rows[f1:f1_end, None] == rows[None, f2:f3_end]) & (cols[f1:f1_end, None] == cols[None, f2:f3_end])
    first = jnp.where(jnp.any(same, axis=1)[:, None], ends[jnp.argmax(same, axis=1)], m)
    return jnp.concatenate([first, ends])


def _laws(moments, enclosure, interval, shifts, loadings, g):
    r"""At one state: the moments (identity scaling), those of each upper and inner grid interval's $\psi$, $a$, $b$, the grid intervals."""
    z, w, a, b = _local_law(moments, enclosure, interval, shifts, loadings)
    upper, inner = _grid_intervals(a, b, g)
    d = moments.degree
    m = _weighted_moments(z, w, d)
    # Two products, not one: a caller of one bound only drops the other's moments.
    moments_of = jax.vmap(lambda x: _weighted_moments(x, w, d))
    squeezed = _upper_squeezed(m, moments_of, z, a, b, *upper[:2], g)
    squeezed_inner = moments_of(_squeezed(z, a, b, *inner[:2], g, inner=True))
    return m, squeezed, squeezed_inner, a, b, upper, inner


@functools.partial(jax.jit, static_argnames=("mixing", "names", "batch"))
def _sample_laws(moments, support, interval, mixing, names, states, L, g, batch):
    def one(s):
        return _laws(moments, support(s, L), interval, dict(zip(names, s)), loadings_of(names, mixing, L), g)

    # In slices: a belief's rule over several variables is large, times thousands of states.
    return jax.lax.map(one, states, batch_size=batch)


# States per slice of `_sample_laws`: 64, fewer where one state's rule has more than
# this many points over the slice (its moments may form a points x (d + 1) matrix).
_SLICE_NODES = 1 << 23


@jax.jit
def _sample_intervals(support, interval, states, L, g):
    # As `_sample_laws`' a, b and grid intervals, from the enclosure alone (see `LocalModel._samples`).
    def one(s):
        low, high = support(s, L)
        c, h = local_scaling(low, high, jnp.stack([low, high]))
        a, b = (interval[0] - c) / h, (interval[1] - c) / h
        return a, b, *_grid_intervals(a, b, g)

    return jax.vmap(one)(states)


@jax.jit
def _sample_supports(support, states, L):
    return jax.vmap(lambda s: support(s, L))(states)


def _sample_axis(low: float, high: float, step: float) -> np.ndarray:
    """The multiples of `step` in `[low, high]`, and its ends (far from any obstacle, they cost a check only)."""
    inner = step * np.arange(math.ceil(low / step), math.floor(high / step) + 1)
    return np.unique(np.concatenate([[low], inner, [high]]))


def _nodes_per_state(moments: MomentPlan) -> int:
    """The points whose moments `MomentPlan.local_measure` takes at one state (its cost, up to the degree)."""
    d1 = moments.degree + 1
    acc = 1 if moments.fixed is None else moments.fixed[0].size
    total = 0
    for p in moments.parts:
        total += acc * p.size
        acc = min(acc * p.size, d1)
    return max(total, 1)


def _fill(inside: np.ndarray, outside: np.ndarray, solved: set, g: np.ndarray) -> None:
    r"""Give each grid interval no sample reached the certificates of its nearest solved neighbour that stays valid.

    For the upper bound any solved interval holding $[g_i, g_j]$ will do (the
    shortest is taken; none: $[-1, 1]$, upper 1), for the lower bound any solved
    one inside it (the longest; none: lower 0). In place.
    """
    n = len(g) - 1
    length = lambda ik: g[ik[1]] - g[ik[0]]
    sup = {}
    for i in range(n + 1):
        for k in range(n, i, -1):
            if (i, k) in solved or (i, k) == (0, n):
                sup[i, k] = (i, k)
                continue
            options = [sup[c] for c in ((i - 1, k), (i, k + 1)) if c in sup]
            sup[i, k] = min(options, key=length) if options else (0, n)
            inside[i, k] = inside[sup[i, k]]
    sub = {}
    for i in range(n, -1, -1):
        for k in range(i + 1, n + 1):
            if (i, k) in solved or (i, k) == (0, n):
                sub[i, k] = (i, k)
                continue
            options = [sub[c] for c in ((i + 1, k), (i, k - 1)) if sub.get(c) is not None]
            sub[i, k] = max(options, key=length) if options else None
            if sub[i, k] is not None:
                outside[i, k] = outside[sub[i, k]]


def _least_members(table, margins, rows, cols, m, squeezed):
    # Every member's bound on each grid interval `(rows, cols)`, on the law as it is and
    # squeezed: the least per interval.
    moments = jnp.stack([jnp.broadcast_to(m, squeezed.shape), squeezed], axis=1)
    return least_member(table, margins, rows * table.shape[1] + cols, moments)


class LocalModel(AbstractRiskModel):
    r"""Certified bounds with $z$ scaled over each state's own range of $P$ (see the module docs).

    The bounds at a state do not depend on the size of the workspace (only on the
    state's own box), and they are exactly 0 where $K$ cannot be reached. Same
    interface as `RiskModel`: `bounds`, `upper`, `lower`, `batch_bounds`, under
    `jit`, `vmap` and `grad` (differentiable almost everywhere: the enclosure is a
    min and a max of Bernstein coefficients, the certificates' choice a least over two).
    """

    # A state's moments are a few convolutions of (d + 1)^2 points: in slices of 64 they
    # stay in cache (d = 40, disk: 179 us per state, against 457 at 1,024 and 719 at 8,192).
    default_chunk = 64

    degree: int = eqx.field(static=True)
    state_variables: tuple[str, ...] = eqx.field(static=True)
    mixing: tuple[tuple[int, ...], ...] | None = eqx.field(static=True)
    constant: float | None = eqx.field(static=True)
    workspace_low: Float[Array, " n"]
    workspace_high: Float[Array, " n"]
    sqrt_cov_bound: Float[Array, "n n"] | None
    tail_mass: Float[Array, ""]
    moments: MomentPlan | None
    grid: Float[Array, " G+1"] | None
    inside: Float[Array, "G+1 G+1 M d+1"] | None
    outside: Float[Array, "G+1 G+1 M d+1"] | None
    margin_inside: Float[Array, "G+1 G+1 M"] | None
    margin_outside: Float[Array, "G+1 G+1 M"] | None
    supports: tuple[LocalSupport, ...] | None
    intervals: Float[Array, "1 2"] | None

    def __init__(
        self,
        problem: Problem,
        degree: int | None = None,
        *,
        grid: int = GRID,
        method: str = "canonical",
        cache: CertificateCache | None | bool = None,
        solve: bool | Solver = True,
        sqrt_cov_bound: ArrayLike | None = None,
        gaussian_tail: bool = False,
        on_failure: str = "raise",
        executor=None,
    ):
        r"""**Arguments:**

        - `problem`: a `Problem` with a `[state]` table and one constraint that the
          workspace does not decide (for several, one model each and `union_bounds`,
          or `RiskModel`).
        - `degree`: the certificates' degree $d$; defaults to `problem.degree`.
        - `grid`: $G$, the intervals of the grid of $[-1, 1]$ the certificates are
          solved for; finer is tighter (by at most one grid step at each end of
          $K(s)$) and solves more certificates, once, then cached.
        - `method`: `"canonical"` (default: the paper's and the canonical family's
          certificates, `_pack`: problem-independent, shipped for `SHIPPED_DEGREES`),
          `"fitted"` (the paper's and ones fitted to this problem's sample laws) or
          `"paper"`, see the module docs.
        - `cache`, `solve`, `sqrt_cov_bound`, `gaussian_tail`: as for `RiskModel`.
        - `on_failure`: a grid interval's certificate that fails to solve raises
          `SolverError` (`"raise"`, the default, as everywhere), or (`"warn"`) its bounds
          use the nearest solved interval holding it (upper) or inside it (lower):
          valid, less tight, warned and recorded in `notes`.
        - `executor`: where the cache's misses are solved (see `get_certificates`):
          a process pool over the machine's cores by default.
        """
        d, sc = prepare(problem, degree, who="LocalModel", sqrt_cov_bound=sqrt_cov_bound,
                        gaussian_tail=gaussian_tail, method=method, methods=METHODS, needs_state=True)
        if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid < 2:
            raise MomriskError(f"grid must be an integer >= 2 (intervals of [-1, 1]), got {grid!r}")
        if len(sc.active) > 1:
            raise MomriskError(
                f"LocalModel: {len(sc.active)} constraints need certificates here; it takes one. Build one "
                "LocalModel per constraint (their least upper bound is one for all), or use RiskModel"
            )
        f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
        names = sc.state_variables
        lmax = sc.sqrt_cov_bound
        self.degree = d
        self.state_variables = names
        self.mixing = mixing_of(lmax)
        self.constant = 0.0 if sc.zero else (1.0 if not sc.active else None)
        self.workspace_low, self.workspace_high = f64(sc.workspace[0]), f64(sc.workspace[1])
        self.sqrt_cov_bound = None if lmax is None else f64(lmax)
        self.tail_mass = f64(sc.tail_mass)
        self.moments = self.grid = None
        self.inside = self.outside = self.margin_inside = self.margin_outside = None
        self.supports = self.intervals = None
        if self.constant is not None:
            return
        (j,) = sc.active
        con = problem.constraints[j]
        # Moving by name only: shift ranges would be static fields.
        self.moments = plan_moments(con.polynomial, problem.variables, d, sc.box, sc.mixing, names)
        self.supports = state_supports(sc)
        self.intervals = support_intervals(sc)
        g = lobatto_points(grid)
        self.grid = f64(g)

        if on_failure not in ("raise", "warn"):
            raise MomriskError(f"LocalModel: on_failure must be 'raise' or 'warn', got {on_failure!r}")
        notes = []
        groups, pairs = self._samples(sc, laws=method == "fitted", notes=notes)
        # Kept for evaluation only: a new estimate of the same structure (another law of
        # the same family) then shares the compiled bounds.
        self.moments = self.moments.for_evaluation()
        e0 = np.eye(d + 1)[0]
        # The paper's, then (fitted) per group of sample laws (a fraction of L's bound)
        # one for their mixture, and after all those one for the group's faintest law;
        # (canonical) one per law of the canonical family.
        members = {"fitted": 1 + 2 * len(groups), "canonical": 1 + len(canonical_laws(d)), "paper": 1}[method]
        inside = np.tile(e0, (grid + 1, grid + 1, members, 1))
        outside = np.tile(e0, (grid + 1, grid + 1, members, 1))
        # [-1, 1] itself: K covers everything z can be, upper = lower = 1.
        outside[0, grid] = 0.0
        solved = sorted({(i, k) for i, k in pairs if i < k and (i, k) != (0, grid)})
        failed = []

        def certificates(requests):
            # A solve that fails costs that interval (or member) its tightness only: the
            # interval falls back to a solved one holding it (upper) or inside it (lower),
            # a fitted slot keeps the paper's certificate (`_fill`). All misses at once,
            # on the executor.
            got = get_certificates([(g[i], g[k], d, ref) for (i, k), ref in requests], cache=cache, solve=solve,
                                   executor=executor, on_failure=on_failure if on_failure == "raise" else "return",
                                   label=f"LocalModel, degree {d}")
            for ((ik, ref), cert) in zip(requests, got):
                if isinstance(cert, SolverError):
                    failed.append((ik, ref is not None, cert))
            return [None if isinstance(cert, SolverError) else cert for cert in got]

        if method == "canonical":
            # Problem-independent members (`canonical_members`): from a shipped pack at its
            # degrees, else solved once for every problem; all in one batch.
            fits = [(slot, ik, ref) for ik in solved for slot, ref in enumerate(canonical_members(*ik, d, grid))]
            paper = {}
            for (slot, ik, _), cert in zip(fits, certificates([(ik, ref) for _, ik, ref in fits])):
                if cert is not None:
                    inside[ik][slot] = cert.inside
                    outside[ik][slot] = cert.outside
                    if slot == 0:
                        paper[ik] = cert
            if solved and not paper:
                raise failed[0][2]
        else:
            paper = {ik: cert for ik, cert in zip(solved, certificates([(ik, None) for ik in solved])) if cert is not None}
            if solved and not paper:
                raise failed[0][2]
            for ik, cert in paper.items():
                inside[ik][:] = cert.inside
                outside[ik][:] = cert.outside
            fits = []  # (slot, interval, reference): every group's, solved together
            for member, (m, squeezed, (ui, uj, uw), (li, lj, lw)) in enumerate(groups if members > 1 else (), start=1):
                # The paper's bounds at the samples weigh their laws (relative fit).
                paper_at = lambda laws: np.einsum("skd,skd->sk", inside[ui, uj, 0], laws)
                upper = np.asarray(_least_family(uw, np.minimum(paper_at(m[:, None, :]), paper_at(squeezed))))
                weight = 1.0 / np.maximum(upper, WEIGHT_FLOOR)
                mixture, faintest = {}, {}
                # Each interval is fitted to the laws it is applied to: squeezed (upper), as they are (lower).
                for rows, cols, ws, laws in ((ui, uj, uw, squeezed), (li, lj, lw, np.repeat(m[:, None], 4, axis=1))):
                    for c in range(rows.shape[1]):
                        for s in np.flatnonzero(ws[:, c] > 0):
                            ik = (int(rows[s, c]), int(cols[s, c]))
                            if ik in paper:
                                acc = mixture.setdefault(ik, [np.zeros(d + 1), 0.0])
                                acc[0] += weight[s] * laws[s, c]
                                acc[1] += weight[s]
                                if weight[s] > faintest.get(ik, (0.0, None))[0]:
                                    faintest[ik] = (weight[s], laws[s, c])
                fits += [(member, ik, total / wsum) for ik, (total, wsum) in mixture.items()]
                fits += [(len(groups) + member, ik, law / law[0]) for ik, (_, law) in faintest.items()]
            for (slot, ik, _), cert in zip(fits, certificates([(ik, ref) for _, ik, ref in fits])):
                if cert is not None:
                    inside[ik][slot] = cert.inside
                    outside[ik][slot] = cert.outside
        _fill(inside, outside, set(paper), g)
        if failed:
            fits = sum(fit for _, fit, _ in failed)
            where = ", ".join(f"[{g[i]:.6g}, {g[k]:.6g}]" for (i, k), _, _ in failed[:3])
            notes.append(degrade(
                f"LocalModel: {len(failed) - fits} of {len(solved)} grid intervals' certificates and {fits} fitted "
                f"members failed to solve at degree {d} (e.g. {where}: {failed[0][2]}); those bounds use the "
                "nearest solved intervals instead (still valid, less tight). A lower degree or a coarser grid "
                "avoids the narrowest intervals"
            ))
        margin = lambda c: _rounding_margin(np.abs(c).sum(axis=-1), d)
        self.notes = tuple(notes)
        self.inside, self.outside = f64(inside), f64(outside)
        self.margin_inside = f64(margin(inside))
        self.margin_outside = f64(margin(outside))

    @property
    def support(self) -> LocalSupport:
        """The enclosure of $P$ over a state's own box (the one constraint's `LocalSupport`)."""
        return self.supports[0]

    @property
    def interval(self) -> Float[Array, " 2"]:
        """$[l, u]$ of the one constraint, in $P$'s own units."""
        return self.intervals[0]

    def _samples(self, sc, laws: bool = True, notes: list | None = None):
        """The laws of z at the sample states (identity and, per upper grid interval, squeezed) and the grid intervals their bounds use, in numpy.

        Without `laws` (the paper's certificates only: nothing to fit) the grid
        intervals come from the enclosure alone, which holds every value of $P$ and so
        gives the same scaling as the law's: no moments, whatever the rule's size.
        """
        names = self.state_variables
        n = len(names)
        lo, hi = sc.workspace
        half = _noise_half_widths(sc)
        step = _SPACING * np.where(half > 0, half, 0.5 * (hi - lo))
        fractions = (None,) if sc.sqrt_cov_bound is None else BELIEF_FRACTIONS
        nodes = _nodes_per_state(self.moments)
        while True:
            axes = [_sample_axis(l, h, w) for l, h, w in zip(lo, hi, step)]
            if math.prod(map(len, axes)) * len(fractions) <= _MAX_SAMPLES:
                states = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
                nears = []
                for f in fractions:
                    L = None if f is None else jnp.asarray(f * np.asarray(sc.sqrt_cov_bound))
                    # The states that need certificates (`_reaches`), found from the
                    # enclosure alone (cheap), before any moments.
                    nears.append((L, states[self._reaching(states, L)]))
                # (Two samples per axis is as coarse as it gets.)
                work = sum(len(near) for _, near in nears) * nodes if laws else 0
                if work <= _MAX_NODES or max(map(len, axes)) <= 2:
                    break
            step = 2.0 * step
        base = _SPACING * np.where(half > 0, half, 0.5 * (hi - lo))
        if notes is not None and not np.array_equal(step, base):
            notes.append(degrade(
                f"LocalModel: sample states every {(step / np.where(half > 0, half, 1.0)).max():.3g} of the noise "
                f"box's half-width, not {_SPACING} (more than {_MAX_SAMPLES} states or {_MAX_NODES} quadrature "
                "points otherwise): the fitted certificates see fewer laws (looser between samples). A smaller "
                "workspace keeps the spacing"
            ))
        out, pairs = [], set()
        for L, near in nears:
            if not len(near):
                continue
            # Padded to a power of two: few sizes, few compilations.
            size = 1 << int(math.ceil(math.log2(len(near))))
            padded = jnp.asarray(np.concatenate([near, np.repeat(near[:1], size - len(near), axis=0)]))
            if laws:
                m, squeezed, _, a, b, upper, inner = jax.tree_util.tree_map(
                    lambda x: np.asarray(x)[: len(near)],
                    _sample_laws(self.moments, self.support, self.interval, self.mixing, names, padded, L,
                                 self.grid, max(1, min(64, _SLICE_NODES // nodes))),
                )
            else:
                a, b, upper, inner = jax.tree_util.tree_map(
                    lambda x: np.asarray(x)[: len(near)], _sample_intervals(self.support, self.interval, padded, L, self.grid)
                )
            keep = _reaches(a, b)
            if laws:
                out.append((m[keep], squeezed[keep], *(tuple(x[keep] for x in part) for part in (upper, inner))))
            for rows, cols, ws in (upper, inner):
                for c in range(rows.shape[1]):
                    use = keep & (ws[:, c] > 0)
                    pairs |= set(zip(rows[use, c].tolist(), cols[use, c].tolist()))
        # States between the samples move K(s)'s ends continuously: the reached
        # intervals' neighbours, and the way out where K leaves the range (an end at
        # -1 or 1 while the other crosses the whole grid), are solved too.
        grid = len(self.grid) - 1
        r = _NEIGHBOURS
        near = {(i + di, k + dk) for i, k in pairs for di in range(-r, r + 1) for dk in range(-r, r + 1)}
        near |= {(i, k2) for i, k in near if i <= r for k2 in range(i + 1, k)}
        near |= {(i2, k) for i, k in near if k >= grid - r for i2 in range(i + 1, k)}
        pairs = {(i, k) for i, k in near if 0 <= i < k <= grid}
        return out, pairs

    def _reaching(self, states: np.ndarray, L) -> np.ndarray:
        # In slices of one size: one compilation, and memory flat however many states.
        out = []
        for k in range(0, len(states), _REACH_SLICE):
            part = states[k : k + _REACH_SLICE]
            padded = np.concatenate([part, np.repeat(part[:1], _REACH_SLICE - len(part), axis=0)])
            lo_, hi_ = (np.asarray(x)[: len(part)] for x in _sample_supports(self.support, jnp.asarray(padded), L))
            c, h = 0.5 * (lo_ + hi_), np.maximum(0.5 * (hi_ - lo_), 1e-300)
            out.append(_reaches((float(self.interval[0]) - c) / h, (float(self.interval[1]) - c) / h))
        return np.concatenate(out)

    def _bounds(self, state, sqrt_cov, throw: bool, side: str | None) -> Bounds:
        check_x64()
        s, L, shifts, loadings, result = _inputs(self, state, sqrt_cov)
        if self.constant is not None:
            v = jnp.asarray(self.constant, dtype=jnp.float64)
            return _finish(self, s, L, v, v, result, throw)
        enclosure = self.support(s, L)
        m, squeezed, squeezed_inner, a, b, (ui, uj, uw), (li, lj, lw) = _laws(
            self.moments, enclosure, self.interval, shifts, loadings, self.grid
        )
        # Every member of every grid interval around (inside) K(s) is valid, on the law as
        # it is and squeezed onto the interval: the least, blended; for the upper bound
        # the least of its three families' blends.
        if side == "lower":
            upper = jnp.ones(())
        else:
            upper = _least_family(uw, _least_members(self.inside, self.margin_inside, ui, uj, m, squeezed))
        if side == "upper":
            lower = jnp.zeros(())
        else:
            lower = lw @ (1.0 - _least_members(self.outside, self.margin_outside, li, lj, m, squeezed_inner))
        return _finish(self, s, L, lower, upper, result, throw, enclosures=(enclosure,))
