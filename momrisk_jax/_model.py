r"""The risk model: built in stages, evaluated as a pytree.

problem $\to$ `scale` (enclosures, maps into $[-1, 1]$) $\to$ `certify`
(certificates, from the cache or solved offline) $\to$ `plan` (Gauss rules and
the online expansion) $\to$ `RiskModel` (an `equinox.Module`). Each stage
returns an object that can be inspected and reused; the last holds only arrays
and static structure, so a model passes into `jax.jit` as an argument, a new
model of the same structure does not compile again, and models of one structure
stack (`jax.tree_util.tree_map(jnp.stack, ...)`) and `vmap`.

With indicator certificates $p_{K_j} \ge \mathbb 1_{K_j}$ and
$\bar p_{K_j} \ge \mathbb 1_{[-1,1] \setminus K_j}$ (both $\ge 0$ on $[-1,1]$):

- $\ell = 1$: $1 - \bar c \cdot m \le P(z \in K) \le c \cdot m$, $m_k = E[T_k(z)]$.
- $\ell > 1$: $P(\cap_j \{z_j \in K_j\}) \le E[\prod_j p_{K_j}(z_j)]$ (the tensor
  Chebyshev moments of $Z$ against the product of coefficients), also $\le$ each
  single-constraint upper bound; and $\ge 1 - \sum_j E[\bar p_{K_j}(z_j)]$
  (a union bound over the complements).

Gaussian beliefs (`gaussian_tail=True`, $\xi_i \sim N(0, 1)$ truncated to
$[-k_i, k_i]$): with $B = \{\xi \in \prod_i [-k_i, k_i]\}$ and the truncated law
being the law of $\xi$ given $B$,
$P(B)\,\mathrm{lower} \le P(\text{hit}) \le P(B)\,\mathrm{upper} + (1 - P(B))$
for the untruncated Gaussian.

Validity is data: `RiskModel.bounds` returns `Bounds(lower, upper, result)`,
the same eagerly and under every transform. Inputs outside what the model was
built for (a state outside the workspace, an $L$ above its bound) give the
trivial bounds $(0, 1)$ and say so in `result`; `throw=True` raises instead,
through `equinox.error_if`, under `jit` too.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpy.polynomial.chebyshev as np_chebyshev
from jaxtyping import Array, ArrayLike, Float

from ._atlas import Atlas, default_references, get_atlas, moment_mean_std
from ._batching import per_state
from ._cache import CertificateCache, Solver
from ._certificate import Certificate
from ._cells import evaluation_error
from ._chebyshev import chebvander, lobatto_compression
from ._errors import MomriskError, degrade
from ._moments import Expectation, MomentPlan, Part, check_x64, moments_at, plan_moments, rule_for
from ._problem import Problem, load_problem
from ._reduce import greatest, least
from ._scaling import BELIEF_FRACTIONS, SAMPLE_GRID, ProblemScaling, prepare
from ._support import LocalSupport, support_weights
from ._support import local_support as build_support
from ._validation import EPS, check_degree


# --- stage 2: certificates ------------------------------------------------------------


# "fitted" is the library's one word for certificates fitted to laws of z; "atlas" its older name here.
METHODS = ("paper", "fitted", "atlas")


def certify(
    scaling: ProblemScaling,
    degree: int,
    *,
    method: str = "atlas",
    references: np.ndarray | None = None,
    cache: CertificateCache | None | bool = None,
    solve: bool | Solver = True,
    executor=None,
) -> tuple[Atlas | None, ...]:
    r"""Stage 2: verified certificates for each constraint that needs them (`None` for the others).

    **Arguments:**

    - `scaling`: the result of `scale`.
    - `degree`: the certificates' degree $d$.
    - `method`: `"atlas"` (default): the paper's certificate and one per reference
      law of $z$, the bound the least of them (`Atlas`): at risks of 1e-2 ... 1e-6
      10-100x tighter than the paper's alone, never looser, but slower to fit (a
      first use fits tens of certificates, then they are cached) and online a few
      times the paper's cost (see `plan` for how the members are evaluated);
      `"paper"`: the paper's certificate alone (cheapest, and the paper's
      bounds). Several constraints use the paper's.
    - `references`: the atlas's reference moments, `(M, d + 1)`; by default the
      laws that matter for this model (`model_references`).
    - `cache`, `solve`: as for `get_certificate`; `executor`: where misses are solved
      (`get_certificates`).

    **Returns:** one `Atlas` (of one member for `"paper"`) per constraint.
    """
    d = check_degree(degree)
    if method not in METHODS:
        raise MomriskError(f"method must be one of {', '.join(map(repr, METHODS))}, got {method!r}")
    if method == "paper" or len(scaling.active) != 1:  # (RiskModel notes the second)
        references = np.zeros((0, d + 1))
    elif references is None:
        references = model_references(scaling, d)
    return tuple(
        None if s.trivial is not None else get_atlas(*s.interval, d, references, cache=cache, solve=solve,
                                                     executor=executor)
        for s in scaling.scalings
    )


def bound_loadings(scaling: ProblemScaling, fraction: float = 1.0) -> dict[str, np.ndarray]:
    """`{v: row}`: each mixed state variable's loadings at `fraction` of `sqrt_cov_bound` (a belief)."""
    names = scaling.state_variables
    index = {v: i for i, v in enumerate(names)}
    return {v: fraction * scaling.sqrt_cov_bound[i, [index[b] for b in scaling.mixing[v]]] for i, v in enumerate(names)}


def model_references(scaling: ProblemScaling, degree: int) -> np.ndarray:
    r"""The reference laws of an atlas for the one active constraint of this model.

    - No state: $z$ has one law, and its own Chebyshev moments are the reference: the
      atlas's member is then the sharp certificate for this problem.
    - A state: the default family (`default_references`) of laws near the ends of
      $K$, kept where its spread is that of $z$ somewhere in the workspace (within
      a factor 2 of the least and greatest standard deviation of $z$ over a grid of
      states, and of $L$'s for a belief), so no member is fitted that no state
      would select.
    - None where the polynomial couples several shifts and the moment vector's
      expansion in all of them does not fit (`MomentPlan.coupled_fits`): `plan`
      would evaluate the paper's member alone there, so the atlas is just that one
      (Example 2 at d = 48: 1.2 s to build fresh, not 24 s for members never read).

    **Returns:** `(M, d + 1)` moment vectors.
    """
    (j,) = scaling.active
    problem, s = scaling.problem, scaling.scalings[j]
    poly = problem.constraints[j].polynomial
    if not scaling.state_variables:
        m = np.asarray(plan_moments(poly, problem.variables, degree, scaling.box).moments(s.center, s.halfwidth))
        return m[None, :]
    names = scaling.state_variables
    lo, hi = scaling.workspace
    moving = {v: (lo[i], hi[i]) for i, v in enumerate(names)}
    # Mean and spread need T_1 and T_2 only: a plan of degree 2.
    spread = plan_moments(poly, problem.variables, 2, scaling.box, scaling.mixing, moving)
    # Whether the shifts couple is structure, the same at every degree; only then the size check at d.
    if spread.couples_shifts:
        full = plan_moments(poly, problem.variables, degree, scaling.box, scaling.mixing, moving)
        if full.coupled_fits(np.eye(degree + 1), s.center, s.halfwidth) is False:
            return np.zeros((0, degree + 1))
    axes = [np.linspace(a, b, SAMPLE_GRID.get(len(names), 2)) for a, b in zip(lo, hi)]
    states = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(names))
    loadings = [{}] if scaling.sqrt_cov_bound is None else [bound_loadings(scaling, f) for f in BELIEF_FRACTIONS]
    moments = np.concatenate(
        [np.asarray(moments_at(spread, s.center, s.halfwidth, states, ld, names)) for ld in loadings]
    )
    _, stds = moment_mean_std(moments)
    stds = stds[stds > 0]
    refs = default_references(*s.interval, degree)
    if not stds.size or not refs.size:
        return refs
    _, ref_stds = moment_mean_std(refs)
    keep = (ref_stds >= 0.5 * stds.min()) & (ref_stds <= 2.0 * stds.max())
    return refs[keep]


# --- stage 3: the plan ----------------------------------------------------------------


def _rounding_margin(size: float | np.ndarray, degree: int) -> float | np.ndarray:
    r"""An outward margin for rounding in $\sum_k c_k m_k$, so a bound is never an ulp inside.

    Each moment carries an error of a few $(k + 1)\,\varepsilon$ (the recurrence
    and the quadrature sums, with $|T_k| \le 1$ and weights summing to one) and the
    dot product adds $(d + 1)\,\varepsilon \sum_k |c_k|$; 64 covers both with room.
    `size` is $\sum_k |c_k|$, or for a product of certificates the product of theirs
    (a bound on the product's sup norm); the caller multiplies by the number of factors.
    """
    return 64.0 * (degree + 1) * EPS * size


@dataclasses.dataclass(frozen=True, eq=False)
class ModelPlan:
    r"""Stage 3: everything the online bounds need, with the stages before it.

    **Fields:**

    - `scaling`: the `ProblemScaling` (stage 1).
    - `atlases`: one `Atlas` per constraint (stage 2); `certificates` their first (paper's) members.
    - `degree`: $d$.
    - `moments`: for exactly one active constraint, the `MomentPlan` of its full
      moment vector (`moments.moments(center, halfwidth, shifts, loadings)`), else `None`.
    - `expectation`: for one active constraint, the `Expectation` the bounds
      evaluate, else `None`: each member's $E[\bar p(z)]$, then each one's $E[p(z)]$
      (`rows` of each per side, per cell with cells), or with `coefficients` the moment
      vector $E[T_k(z)]$, $k \le d$.
    - `coefficients`: `(2 M, d + 1)`, every member's $\bar p$ then every one's $p$,
      where `expectation` is the moment vector; else `None`.
    - `row_margins`: what each of `expectation`'s member values needs added to be
      certified (cut and rounding): `(2 rows,)`, or `(cells, 2 rows)` where each cell
      holds members of its own.
    - `rows`: the members evaluated per side at a state.
    - `joint`: for several, the parts of each constraint on one tensor rule, else `None`.
    - `margin_lower`, `margin_upper`: the outward rounding margins of the final sums.
    - `supports`: for a state model, the `LocalSupport` of each active constraint
      (the range of its polynomial over one state's own box), else `None`.
    """

    scaling: ProblemScaling
    atlases: tuple[Atlas | None, ...]
    degree: int
    moments: MomentPlan | None
    expectation: Expectation | None
    joint: tuple[Part, ...] | None
    margin_lower: float
    margin_upper: float
    supports: tuple[LocalSupport, ...] | None = None
    coefficients: np.ndarray | None = None
    row_margins: np.ndarray | None = None
    rows: int = 1
    # Each degradation the plan chose (also warned, `MomriskWarning`).
    notes: tuple[str, ...] = ()

    @property
    def certificates(self) -> tuple[Certificate | None, ...]:
        """The paper's certificate of each constraint."""
        return tuple(None if a is None else a.paper for a in self.atlases)

    def describe(self) -> dict:
        """A JSON-serialisable summary: degree, scalings, certificate lifts."""
        problem = self.scaling.problem
        out = {"degree": self.degree, "scaling": problem.scaling, "constraints": []}
        for j, (c, s, cert) in enumerate(zip(problem.constraints, self.scaling.scalings, self.certificates)):
            out["constraints"].append(
                {
                    "index": j,
                    "polynomial": str(c.polynomial),
                    "interval": [c.lower, c.upper],
                    "enclosure": list(s.enclosure),
                    "center": s.center,
                    "halfwidth": s.halfwidth,
                    "scaled_interval": list(s.interval),
                    "trivial_risk": s.trivial,
                    "lift_inside": None if cert is None else cert.lift_inside,
                    "lift_outside": None if cert is None else cert.lift_outside,
                    "atlas_size": None if cert is None else len(self.atlases[j]),
                }
            )
        out["truncated_mass"] = self.scaling.tail_mass
        if self.scaling.state_variables:
            out["state"] = {
                "variables": list(self.scaling.state_variables),
                "low": self.scaling.workspace[0].tolist(),
                "high": self.scaling.workspace[1].tolist(),
            }
        if self.expectation is not None:
            out["orders"] = list(self.expectation.orders)
            cells = self.expectation.cells
            out["cells"] = None if cells is None else list(cells)
            out["truncation"] = float(self.expectation.truncation)
            # Of each atlas's members, how many a state evaluates per side (per cell with cells).
            out["members_evaluated"] = self.rows
        out["notes"] = list(self.notes)
        return out


def plan(
    scaling: ProblemScaling,
    atlases: Sequence[Atlas | None],
    degree: int,
    *,
    orders: Sequence[int] | None = None,
    cells: Sequence[int] | bool | None = None,
    local_support: bool = True,
    selection: int = 4,
) -> ModelPlan:
    r"""Stage 3: the Gauss rules and the online expansion of the bounds.

    **Arguments:**

    - `scaling`, `atlases`: stages 1 and 2.
    - `degree`: $d$, the certificates' degree.
    - `orders`: the orders of the online expansion (one active constraint); `None`
      for the lowest whose dropped tail is below $10^{-13}$. Pass another model's
      `ModelPlan.expectation.orders` (or `RiskModel.orders`) to give a model the same
      structure, so that both trace once and stack: the cut's bound is added either way.
    - `cells`: for a state model whose expansion is a series in the state, split it
      into this many cells per axis, each a short series (`RiskModel.cells`; see
      `MomentPlan.expectation`). `None`: the split that reads the fewest floats per
      state, where one pays (at d = 88, 32 x 32 cells of orders about 10 x 8 for one
      series of 101 x 94), unless `orders` is given; `False`: none. With both, the
      orders are the cells'.
    - `local_support`: for a state model, also enclose each polynomial over the
      state's own box (`LocalSupport`), so the bounds are exactly 0 (or 1) where
      $K$ misses (or covers) everything $P$ can be at that state. `False` leaves the
      certificate's bounds alone (for comparisons).
    - `selection`: with an atlas of more members than `selection + 1`, how many
      (besides the paper's) each cell of the expansion keeps: those with the least
      bounds over the cell (`_cell_members`). Without cells every member is
      evaluated from the moment vector. Every member is valid, so any choice is.

    **Returns:** a `ModelPlan`.
    """
    d = check_degree(degree)
    problem = scaling.problem
    active = scaling.active
    for j in active:
        a = atlases[j]
        if not isinstance(a, Atlas) or a.paper.degree != d:
            raise MomriskError(f"atlases[{j}]: need a degree-{d} Atlas for constraint {j}; use certify(scaling, degree)")
        s = scaling.scalings[j]
        if (a.paper.lower, a.paper.upper) != s.interval:
            raise MomriskError(
                f"atlases[{j}] is for K = [{a.paper.lower}, {a.paper.upper}], but constraint {j} scales to "
                f"[{s.interval[0]}, {s.interval[1]}]; use certify(scaling, degree)"
            )
    atlases = tuple(atlases)
    if scaling.zero or not active:
        return ModelPlan(scaling, atlases, d, None, None, None, 0.0, 0.0)
    certs = [atlases[j].paper for j in active]
    size = lambda c: float(np.abs(c).sum())
    margin_upper = len(certs) * _rounding_margin(math.prod(size(c.inside) for c in certs), d)
    margin_lower = sum(_rounding_margin(size(c.outside), d) for c in certs)
    supports = state_supports(scaling) if scaling.state_variables and local_support else None
    if len(active) == 1:
        (j,) = active
        c, s, atlas = problem.constraints[j], scaling.scalings[j], atlases[j]
        # The state moves its variables over the workspace; everything else is fixed.
        moving = {v: (scaling.workspace[0][i], scaling.workspace[1][i]) for i, v in enumerate(scaling.state_variables)}
        moments = plan_moments(c.polynomial, problem.variables, d, scaling.box, scaling.mixing, moving)
        expectation, coefficients, row_margins, rows = _member_expectation(
            moments, atlas, s.center, s.halfwidth, orders, cells, selection
        )
        notes = ()
        if rows == 1 and len(atlas) > 1:
            notes = (degrade(
                f"the expansion of the moment vector in the coupled shifts does not fit in memory at degree {d}; "
                f"each state reads the paper's certificate alone, not the {len(atlas)} fitted members "
                "(a lower degree keeps them)"
            ),)
        return ModelPlan(
            scaling, atlases, d, moments, expectation, None, margin_lower, margin_upper, supports,
            coefficients, row_margins, rows, notes,
        )
    if orders is not None or cells:
        raise MomriskError("orders, cells: only a model with one non-trivial constraint has an expansion to order")
    joint = _joint_rule(scaling, d)
    return ModelPlan(scaling, atlases, d, None, None, joint, margin_lower, margin_upper, supports)


def _member_expectation(moments: MomentPlan, atlas: Atlas, center, halfwidth, orders, cells, selection: int):
    r"""How the bounds evaluate the atlas's members: `(expectation, coefficients, row_margins, rows)`.

    - At most `selection + 1` members (the paper's alone, a tile's two): each is a row
      of the expansion, $E[\bar p_j(z)]$ then $E[p_j(z)]$, cut and bounded as usual.
    - More, where the moment vector's expansion is on cells: each cell keeps its own
      `selection + 1` members (`_cell_members`); a state reads one short series each.
    - More, without cells (a belief, whose $L$ changes per call; a coupled series):
      the expansion is of the moment vector $m_k = E[T_k(z)]$ and every member is
      $c_j \cdot m$, so all of them cost one small matrix product.
    - The paper's alone where the expansion in several coupled shifts of the moment
      vector (or of a small atlas's rows) does not fit but the paper's members' does
      (`MomentPlan.coupled_fits`): the per-state tensor rule instead costs some $10^5$
      times more.

    A member's value from the moment vector is off by at most $\sum_k |c_{jk}|$ times
    the vector's cut (each $m_k$ is within it), which goes into its row margin with
    the rounding.
    """
    d = moments.degree
    members = np.concatenate([np.asarray(atlas.outside), np.asarray(atlas.inside)])  # (2M, d + 1)
    sizes = np.abs(members).sum(axis=1)
    keep = 1 + max(0, int(selection))

    def direct(picked: np.ndarray):
        # The picked members (outside ones, then the same members' inside ones), each a row.
        e = moments.expectation(members[picked], center, halfwidth, orders=orders, cells=cells)
        return e, None, _rounding_margin(sizes[picked], d), len(picked) // 2

    if len(atlas) <= keep and moments.coupled_fits(members, center, halfwidth) is not False:
        return direct(np.arange(len(members)))
    if moments.coupled_fits(np.eye(d + 1), center, halfwidth) is False:
        # The moment vector's expansion in the coupled shifts does not fit where two
        # members' does: it has d + 1 rows, which decay more slowly in z (Example 2 at
        # d = 48: 49 rows of order 31, 1.9e8 coefficients, against 2 of order 29). The
        # per-state tensor rule it would fall back to costs 420 ms per state there
        # (and 115 GB under a vmap of 1,000), so the paper's member alone keeps the
        # series (`model_references` fits no other then; given references can, and
        # a few members' rows may not fit either).
        return direct(np.array([0, len(atlas)]))
    vector = moments.expectation(np.eye(d + 1), center, halfwidth, orders=orders, cells=cells)
    grid = vector.cells
    if cells is None and orders is None and grid is not None and len(grid) <= 2 and grid[0] < _ATLAS_CELLS:
        # The split that reads the fewest floats of the moment vector leaves cells so
        # wide that a few members cannot cover them (the disk at d = 40: 8 x 8 cells,
        # up to 1.3x the least over all members; 32 x 32: 1.02x). Finer cells, shorter series.
        vector = moments.expectation(np.eye(d + 1), center, halfwidth, cells=(_ATLAS_CELLS,) * len(grid))
    margins = sizes * float(vector.truncation) + _rounding_margin(sizes, d)
    if vector.cells is None:
        return vector, members, margins, len(atlas)
    tensor, row_margins = _cell_members(np.asarray(vector.tensor), members, margins, keep, d)
    e = eqx.tree_at(lambda e: (e.tensor, e.truncation), vector, (jnp.asarray(tensor), jnp.zeros(())))
    return e, None, row_margins, keep


# `_cell_members` evaluates the members at its points this many floats at a time.
_PICK_FLOATS = 1 << 24
# An atlas on cells (one or two state axes) gets at least this many per axis.
_ATLAS_CELLS = 32


def _cell_members(vectors: np.ndarray, members: np.ndarray, margins: np.ndarray, keep: int, degree: int):
    r"""Each cell's `keep` members per side, as series of their own: `(tensor, row_margins)`.

    **Arguments:**

    - `vectors`: the moment vector's series on cells, `(cells, d + 1, *orders + 1)`.
    - `members`: `(2M, d + 1)`, the $\bar p_j$ then the $p_j$ (member 0 the paper's).
    - `margins`: each member's margin from the moment vector (its cut and rounding).
    - `keep`: members per side and cell, the paper's among them.

    A member's series on a cell is $\sum_k c_{jk}$ times the cell's series of $m_k$.
    Each side starts from the paper's member and adds, greedily, the one that most
    lowers $\sum_t \log \min(\text{chosen})$ over a grid of points $t$ of the
    cell (values clipped into $[10^{-12}, 1]$, where a bound says something): a choice,
    so no part of any bound. The margins add the rounding of forming and of
    evaluating each cell's series.

    **Returns:** the series `(cells, 2 keep, *orders + 1)` (the $\bar p$ rows, then the
    $p$ rows) and their margins `(cells, 2 keep)`.
    """
    count, axes = vectors.shape[0], vectors.ndim - 2
    m = len(members) // 2
    # Dense enough for a cell's steep stretch: near an obstacle the risk falls from 1e-1
    # to 1e-6 within a tenth of a cell (9 x 9 points missed the best member there, 1.3x).
    points = lobatto_compression({1: 256, 2: 32, 3: 10}.get(axes, 4))[0]
    vanders = [np_chebyshev.chebvander(points, n - 1) for n in vectors.shape[2:]]
    chosen = np.empty((count, 2 * keep), dtype=int)
    step = max(1, _PICK_FLOATS // (m * len(points) ** axes))
    for start in range(0, count, step):
        block = slice(start, start + step)
        values = vectors[block]
        for vander in vanders:
            values = np.tensordot(values, vander, axes=([2], [1]))
        values = values.reshape(len(values), degree + 1, -1)  # (cells, d + 1, points)
        for first in (0, m):
            side = slice(first, first + m)
            # A matrix product per cell (BLAS), not an einsum: this is most of a plan's time.
            v = members[side] @ values + margins[side][None, :, None]  # (cells, M, points)
            logs = np.log(np.clip(v, 1e-12, 1.0))
            rows = np.arange(len(logs))
            best, picks = logs[:, 0], [np.zeros(len(logs), dtype=int)]
            for _ in range(keep - 1):
                gain = np.maximum(best[:, None, :] - logs, 0.0).sum(axis=2)  # (cells, M)
                j = gain.argmax(axis=1)
                picks.append(j)
                best = np.minimum(best, logs[rows, j])
            column = 0 if first == 0 else keep
            chosen[block, column : column + keep] = np.stack(picks, axis=1) + first
    coefficients = members[chosen]  # (cells, 2 keep, d + 1)
    tensor = np.einsum("crk,ck...->cr...", coefficients, vectors)
    # Forming each coefficient rounds by at most (d + 1) eps sum_k |c_k| |series_k|;
    # evaluating the series online by `_cells`' bound on the recurrence and the sum.
    flat = np.abs(vectors).reshape(count, degree + 1, -1)
    forming = (degree + 1) * EPS * np.einsum("crk,ck->cr", np.abs(coefficients), flat.sum(axis=2))
    evaluating = evaluation_error(tensor.reshape(-1, *tensor.shape[2:])).reshape(count, -1)
    return tensor, margins[chosen] + 2.0 * (forming + evaluating)


def state_supports(scaling: ProblemScaling) -> tuple[LocalSupport, ...]:
    """The `LocalSupport` of each active constraint's polynomial over one state's own box."""
    problem = scaling.problem
    own = {v: (dist.low, dist.high) for v, dist in problem.variables.items()}
    mixing = scaling.mixing if scaling.sqrt_cov_bound is not None else None
    return tuple(
        build_support(problem.constraints[j].polynomial, own, scaling.state_variables, mixing) for j in scaling.active
    )


def support_intervals(scaling: ProblemScaling) -> Array:
    """`[[l_j, u_j], ...]` of the active constraints, in the order of `state_supports`."""
    cs = [scaling.problem.constraints[j] for j in scaling.active]
    return jnp.asarray([[c.lower, c.upper] for c in cs], dtype=jnp.float64)


def _joint_rule(scaling: ProblemScaling, degree: int) -> tuple[Part, ...]:
    # One tensor rule over every input of the coupled constraints, exact for the
    # product of the certificates: degree sum_j deg_b(P_j) * d in input b.
    problem = scaling.problem
    polys = [problem.constraints[j].polynomial for j in scaling.active]
    inputs_of = lambda u: scaling.mixing.get(u, (u,))
    names = sorted({b for p in polys for u in p.variables for b in inputs_of(u)})
    degs = [
        sum(max((sum(e for u, e in zip(p.variables, row) if b in inputs_of(u)) for row in p.exponents), default=0)
            for p in polys)
        for b in names
    ]
    rules = [rule_for(problem.variables[b], k * degree, b) for b, k in zip(names, degs)]
    size = math.prod(r[0].size for r in rules)
    if size > 20_000_000:
        raise MomriskError(
            f"degree {degree} with {len(polys)} coupled constraints needs a tensor rule of {size} nodes; "
            "lower the degree"
        )
    nodes = tuple(jnp.asarray(r[0]) for r in rules)
    weights = tuple(jnp.asarray(r[1]) for r in rules)
    parts = []
    for p, j in zip(polys, scaling.active):
        mix = tuple((u, scaling.mixing[u]) for u in p.variables if u in scaling.mixing)
        parts.append(Part(p.function, tuple(names), nodes, weights, *scaling.scalings[j].enclosure, mix))
    return tuple(parts)


# --- stage 4: the model ---------------------------------------------------------------


class RESULTS(eqx.Enumeration):
    """What `RiskModel.bounds` found about its inputs."""

    successful = ""
    state_outside_workspace = (
        "the state is outside the workspace the model was built for (the bounds are the trivial (0, 1)); "
        "widen the [state] box low/high"
    )
    sqrt_cov_above_bound = (
        "some |sqrt_cov[i, j]| exceeds sqrt_cov_bound[i, j] (the bounds are the trivial (0, 1)); "
        "build the model with a larger sqrt_cov_bound"
    )


class Bounds(eqx.Module):
    r"""Certified bounds: `lower` $\le P(\text{unsafe}) \le$ `upper`, both in $[0, 1]$, and `result`.

    `result` is a `RESULTS` item: `RESULTS.successful`, or why the inputs were out
    of range (then the bounds are the trivial, always valid $(0, 1)$). Under `vmap`
    each field gains the batch axes.
    """

    lower: Float[Array, "*batch"]
    upper: Float[Array, "*batch"]
    result: RESULTS

    def __iter__(self):
        # `lower, upper = model.bounds(s)`: the two numbers a caller wants; `result` by name.
        return iter((self.lower, self.upper))


class _Joint(eqx.Module):
    # Several constraints on one tensor rule: the parts, their maps and certificates.
    parts: tuple[Part, ...]
    centers: Float[Array, " l"]
    halfwidths: Float[Array, " l"]
    inside: Float[Array, "l d+1"]
    outside: Float[Array, "l d+1"]


class _method:
    r"""A model's public method, bound as a `_BoundMethod`: compared and hashed as the model is, by identity.

    equinox binds a Module's methods as `BoundMethod` pytrees, whose `==` compares each
    array of the model, eagerly (`equinox.tree_equal`). `jax.jit(model.bounds)` looks its
    function up by equality when it traces, so its first call compiled an equality per
    array shape: 1.4 s of the 3.8 s first call of the README's example at d = 20
    (2026-12-25), and 11 ms a retrace after. A model passed into `jit` as an argument
    is unaffected (it is flattened, never compared).
    """

    def __init__(self, f):
        self.f = f
        functools.update_wrapper(self, f)

    def __get__(self, model, owner=None):
        return self.f if model is None else _BoundMethod(self.f, model)


class _BoundMethod:
    """`f` bound to a model, as a Python bound method is: equal for the same `f` and the same model object."""

    def __init__(self, f, model):
        self.__func__, self.__self__ = f, model
        # Named and documented as the method (`help`, `inspect.signature` without `self`).
        self.__name__, self.__qualname__, self.__doc__ = f.__name__, f.__qualname__, f.__doc__

    @property
    def __signature__(self):
        signature = inspect.signature(self.__func__)
        return signature.replace(parameters=list(signature.parameters.values())[1:])

    def __call__(self, *args, **kwargs):
        return self.__func__(self.__self__, *args, **kwargs)

    def __eq__(self, other):
        return type(other) is _BoundMethod and other.__func__ is self.__func__ and other.__self__ is self.__self__

    def __hash__(self):
        return hash((self.__func__, id(self.__self__)))

    def __repr__(self):
        return f"<bound method {self.__qualname__} of {type(self.__self__).__name__}>"


class AbstractRiskModel(eqx.Module):
    r"""What every model is: certified bounds at a state, under `jit`, `vmap` and `grad`.

    `RiskModel` (one scaling), `TiledModel` (tiles) and `LocalModel` (per state) are
    built by `risk_model` and all offer `bounds`, `upper`, `lower`, `batch_bounds` and
    `describe`. A model is an `equinox.Module`: pass it into a jitted function as an
    argument, and a model of the same structure runs the same compiled program.

    **Fields (static):**

    - `strategy`: `(cover, certificates)` as `risk_model` resolved them, or `None` for
      a model built through a class directly.
    - `notes`: each degradation the build chose (a fallback, a coarsened grid, a
      doubled width), each also warned with `MomriskWarning`.
    """

    strategy: tuple | None = eqx.field(static=True, default=None, kw_only=True)
    reason: str | None = eqx.field(static=True, default=None, kw_only=True)
    notes: tuple[str, ...] = eqx.field(static=True, default=(), kw_only=True)

    # `batch_bounds`' default slice: an expansion's few floats per state vectorise best
    # over large slices; see `LocalModel` for a model whose states need slices small
    # enough for their quadrature to stay in cache.
    default_chunk = 4096

    @_method
    def bounds(self, state=None, sqrt_cov=None, *, throw: bool = False) -> Bounds:
        return self._bounds(state, sqrt_cov, throw, None)

    def describe(self) -> dict:
        """A JSON-serialisable summary: the model, its strategy and why, and every degradation (`notes`)."""
        cover, certificates = (None, None) if self.strategy is None else self.strategy
        return {
            "model": type(self).__name__,
            "degree": self.degree,
            "state_variables": list(self.state_variables),
            "cover": None if cover is None else repr(cover),
            "certificates": None if certificates is None else repr(certificates),
            "reason": self.reason,
            "notes": list(self.notes),
        }

    def _bounds(self, state, sqrt_cov, throw: bool, side: str | None) -> Bounds:
        # `side`: "upper" or "lower" computes that bound only (the other is the trivial
        # 1 or 0): a chance constraint's `upper` then contracts one series, not two.
        raise NotImplementedError

    # `jax.jit(model.bounds)` hashes the bound method, and with it the model: by
    # identity, as for any closure (its arrays are then constants of that program).
    # Passing the model as an argument instead shares one compilation between models.
    def __hash__(self) -> int:
        return id(self)

    def __eq__(self, other) -> bool:
        return self is other

    @_method
    def upper(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None) -> Float[Array, ""]:
        """The certified upper bound alone (what a chance constraint needs); 1 out of range.

        The same number as `bounds(state, sqrt_cov).upper`, at about half the cost where
        the bounds come from an expansion (only its upper series is evaluated). Under
        `jax.vmap` over more than `default_chunk` states it runs in chunks of that many,
        and so does its gradient: plain `vmap` costs what chunking
        would. Differentiable in `state` and `sqrt_cov`, not in the model's own arrays.
        """
        return _one_bound(self, state, sqrt_cov, "upper")

    @_method
    def lower(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None) -> Float[Array, ""]:
        """The certified lower bound alone; 0 out of range (as `bounds(...).lower`, see `upper`)."""
        return _one_bound(self, state, sqrt_cov, "lower")

    @_method
    def batch_bounds(
        self, states: ArrayLike, sqrt_covs: ArrayLike | None = None, *, chunk_size: int | None = None
    ) -> Bounds:
        """`bounds` over a batch of states (and L's), `chunk_size` at a time.

        `jax.vmap` over the whole batch at once holds every state's quadrature in
        memory together; this maps over chunks (`jax.lax.map(..., batch_size=)`) so a
        batch of any length runs in bounded memory. Same numbers as `vmap`.

        **Arguments:**

        - `states`: shape `(batch, n_state)`.
        - `sqrt_covs`: shape `(batch, n_state, n_state)` for a mixed-noise model.
        - `chunk_size`: states evaluated together; default `default_chunk` (4,096 for
          `RiskModel` and `TiledModel`, 64 for `LocalModel`).

        **Returns:** a `Bounds` whose fields have shape `(batch,)`.
        """
        states = jnp.asarray(states, dtype=jnp.float64)
        chunk_size = self.default_chunk if chunk_size is None else chunk_size
        if sqrt_covs is None:
            return jax.lax.map(lambda s: self.bounds(s), states, batch_size=chunk_size)
        return jax.lax.map(lambda a: self.bounds(*a), (states, jnp.asarray(sqrt_covs)), batch_size=chunk_size)


class RiskModel(AbstractRiskModel):
    r"""Certified bounds on $P(l_j \le P_j(x, q) \le u_j \ \forall j)$ as JAX functions of the state.

    An `equinox.Module`: arrays are leaves and the structure (degree, state names,
    which constraints are active, the expansion's orders and cells) is static. So a model can
    be passed into a jitted function as an argument, and models of one structure
    share one compilation and can be stacked and `vmap`ped over.

    Build it from a problem (`RiskModel(problem, degree, ...)`, which runs the stages
    `scale`, `certify`, `plan`) or from a `ModelPlan` (`RiskModel(plan)`).
    """

    degree: int = eqx.field(static=True)
    state_variables: tuple[str, ...] = eqx.field(static=True)
    # The sparsity of L: for each state variable, the inputs it mixes (None: additive noise).
    mixing: tuple[tuple[int, ...], ...] | None = eqx.field(static=True)
    constant: float | None = eqx.field(static=True)
    workspace_low: Float[Array, " n"] | None
    workspace_high: Float[Array, " n"] | None
    sqrt_cov_bound: Float[Array, "n n"] | None
    tail_mass: Float[Array, ""]
    margin_lower: Float[Array, ""]
    margin_upper: Float[Array, ""]
    expectation: Expectation | None
    # One active constraint: the members evaluated per side (`ModelPlan.rows`), their
    # margins, and where `expectation` is the moment vector, every member's coefficients.
    members: int = eqx.field(static=True)
    row_margins: Float[Array, "*cells 2*rows"] | None
    coefficients: Float[Array, "2*M d+1"] | None
    joint: _Joint | None
    # The local support of each active constraint and its interval [l_j, u_j] (state models).
    supports: tuple[LocalSupport, ...] | None
    intervals: Float[Array, "l 2"] | None

    def __init__(
        self,
        problem: Problem | ModelPlan,
        degree: int | None = None,
        *,
        cache: CertificateCache | None | bool = None,
        solve: bool | Solver = True,
        sqrt_cov_bound: ArrayLike | None = None,
        gaussian_tail: bool = False,
        orders: Sequence[int] | None = None,
        cells: Sequence[int] | bool | None = None,
        local_support: bool = True,
        method: str | None = None,
        selection: int = 4,
        executor=None,
    ):
        r"""**Arguments:**

        - `problem`: a `Problem` (see `load_problem` for the file format), or a
          `ModelPlan` from `plan` (then no other argument).
        - `degree`: the certificates' degree $d$; defaults to `problem.degree`.
        - `cache`, `solve`: where certificates come from (see `get_certificate`).
        - `sqrt_cov_bound`: turns the state noise into $x = s + L\xi$: a bound
          $\bar L$ (scalar or `(n, n)`) on $|L_{ij}|$; zeros fix the sparsity of $L$.
        - `gaussian_tail`: the $\xi_i$ are `truncated_normal(0, 1, -k, k)` stand-ins
          for standard normals; add the truncated mass to the upper bound.
        - `orders`, `cells`: the online expansion's orders and cells (see `plan`);
          `orders=like.orders, cells=like.cells` of another model gives this one the
          same structure.
        - `local_support`: see `plan` (default on).
        - `method`: `"atlas"` (`None`, the default) or `"paper"`, see `certify`.
        - `selection`: with an atlas whose expansion is on cells, how many members
          (besides the paper's) each cell keeps: those with the least bounds over
          the cell (see `plan`). Without cells every member is evaluated. Every
          member is valid, so any choice is.
        - `executor`: where the certificates the cache misses are solved
          (`get_certificates`; default a process pool over the machine's cores).
        """
        check_x64()
        if isinstance(problem, ModelPlan):
            if (degree is not None or sqrt_cov_bound is not None or gaussian_tail or orders is not None
                    or cells is not None or not local_support or method is not None or selection != 4):
                raise MomriskError(
                    "RiskModel(plan): the plan fixes degree, sqrt_cov_bound, gaussian_tail, orders, cells, "
                    "local_support, method and selection"
                )
            p = problem
        else:
            if not isinstance(problem, Problem):
                raise MomriskError(f"problem must be a Problem or a ModelPlan, got {type(problem).__name__}")
            method = "atlas" if method is None else method
            # The degree is checked here too: a problem whose constraints are all trivial asks for no certificate.
            degree, s = prepare(problem, degree, who="RiskModel", sqrt_cov_bound=sqrt_cov_bound,
                                gaussian_tail=gaussian_tail, method=method, methods=METHODS)
            notes = ()
            if method in ("atlas", "fitted") and len(s.active) > 1:
                notes = (degrade(
                    f"{len(s.active)} constraints need certificates: fitted members are fitted for one constraint's "
                    "law of z, so each constraint uses the paper's certificate (one model per constraint and "
                    "union_bounds keep them)"
                ),)
            atlases = certify(s, degree, method=method, cache=cache, solve=solve, executor=executor)
            p = plan(s, atlases, degree, orders=orders, cells=cells, local_support=local_support, selection=selection)
            p = dataclasses.replace(p, notes=notes + p.notes)
        sc = p.scaling
        f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
        self.notes = p.notes
        self.degree = p.degree
        self.state_variables = sc.state_variables
        lmax = sc.sqrt_cov_bound
        self.mixing = mixing_of(lmax)
        self.constant = 0.0 if sc.zero else (1.0 if not sc.active else None)
        self.workspace_low = None if sc.workspace is None else f64(sc.workspace[0])
        self.workspace_high = None if sc.workspace is None else f64(sc.workspace[1])
        self.sqrt_cov_bound = None if lmax is None else f64(lmax)
        self.tail_mass = f64(sc.tail_mass)
        self.margin_lower = f64(p.margin_lower)
        self.margin_upper = f64(p.margin_upper)
        self.expectation = p.expectation
        self.members = p.rows
        self.row_margins = None if p.row_margins is None else f64(p.row_margins)
        self.coefficients = None if p.coefficients is None else f64(p.coefficients)
        self.supports = p.supports
        self.intervals = None if p.supports is None else support_intervals(sc)
        if p.joint is None:
            self.joint = None
        else:
            scalings = [sc.scalings[j] for j in sc.active]
            certs = [p.certificates[j] for j in sc.active]
            self.joint = _Joint(
                p.joint,
                f64([s.center for s in scalings]),
                f64([s.halfwidth for s in scalings]),
                f64(np.stack([c.inside for c in certs])),
                f64(np.stack([c.outside for c in certs])),
            )

    @classmethod
    def from_toml(cls, path, degree: int | None = None, **kwargs) -> "RiskModel":
        """Load a problem file (see the README for the format) and build its model."""
        return cls(load_problem(path), degree, **kwargs)

    @property
    def orders(self) -> tuple[int, ...] | None:
        """The online expansion's orders (pass as `orders=` to build a model of the same structure)."""
        return None if self.expectation is None else self.expectation.orders

    @property
    def cells(self) -> tuple[int, ...] | None:
        """The cells per axis the expansion is split into (pass as `cells=` with `orders=`), or `None`."""
        return None if self.expectation is None else self.expectation.cells

    # -- the pure functions -------------------------------------------------------
    def _raw_bounds(self, shifts, loadings, side: str | None = None) -> tuple[Array, Array]:
        if self.constant is not None:
            v = jnp.asarray(self.constant, dtype=jnp.float64)
            return v, v
        if self.expectation is not None:
            e, k = self.expectation, self.members
            # Rows: each member's outside series, then each one's inside; `side` skips the other half.
            rows = {None: np.arange(2 * k), "lower": np.arange(k), "upper": np.arange(k, 2 * k)}[side]
            cell = e.cell(shifts)
            if self.coefficients is None:
                values = e(shifts, loadings, rows=rows) + e.truncation
            else:
                # The moment vector, then every member at once (margins hold its cut).
                values = self.coefficients[rows] @ e.contract(e.vectors(shifts, loadings), None, cell)
            margins = self.row_margins if cell is None or self.row_margins.ndim == 1 else self.row_margins[cell]
            values = values + margins[rows]
            # Every member is a valid certificate: the least of their bounds is one.
            lower = jnp.zeros(()) if side == "upper" else 1.0 - least(values[:k])
            upper = jnp.ones(()) if side == "lower" else least(values[-k:])
            return lower, upper
        j = self.joint
        vanders, w = [], None
        for i, part in enumerate(j.parts):
            vals, w = part.points(shifts, loadings)
            vanders.append(chebvander((vals - j.centers[i]) / j.halfwidths[i], self.degree))
        # E[prod_j p_j(z_j)] = sum_n w_n prod_j (V_j c_j)_n is the tensor-moment
        # contraction sum_{i_1..i_l} c_{1,i_1} ... c_{l,i_l} E[T_{i_1}(z_1) ... T_{i_l}(z_l)].
        inside = jnp.stack([v @ j.inside[i] for i, v in enumerate(vanders)])
        outside = sum(w @ (v @ j.outside[i]) for i, v in enumerate(vanders))
        upper = jnp.minimum(w @ jnp.prod(inside, axis=0), least(inside @ w))
        return 1.0 - outside - self.margin_lower, upper + self.margin_upper

    @_method
    def bounds(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None, *, throw: bool = False) -> Bounds:
        r"""Certified bounds at a state: `Bounds(lower, upper, result)`.

        **Arguments:**

        - `state`: the planned state `s`, shape `(n_state,)`, for a problem with a
          `[state]` table; `None` otherwise.
        - `sqrt_cov`: the square-root covariance `L`, shape `(n_state, n_state)`, for a
          model built with `sqrt_cov_bound`.
        - `throw`: raise (through `equinox.error_if`, so under `jit` too) when the
          inputs are out of range, instead of returning `(0, 1)` with the reason in
          `result`.

        **Returns:** a `Bounds`; `lower` and `upper` are float64 scalars in $[0, 1]$.
        Both are differentiable almost everywhere in `state` and `sqrt_cov`; at the
        workspace boundary the derivative is the one-sided one from inside.
        """
        return self._bounds(state, sqrt_cov, throw, None)

    def _bounds(self, state, sqrt_cov, throw: bool, side: str | None) -> Bounds:
        check_x64()
        s, L, shifts, loadings, result = _inputs(self, state, sqrt_cov)
        lower, upper = self._raw_bounds(shifts, loadings, side)
        return _finish(self, s, L, lower, upper, result, throw)


def mixing_of(sqrt_cov_bound: np.ndarray | None) -> tuple[tuple[int, ...], ...] | None:
    """The sparsity of L from its bound: for each state variable, the inputs it mixes (None: additive noise)."""
    if sqrt_cov_bound is None:
        return None
    return tuple(tuple(np.flatnonzero(row > 0).tolist()) for row in sqrt_cov_bound)


def loadings_of(names, mixing, L) -> dict[str, Array]:
    """`{state variable: its row of L over the inputs it mixes}`, what `MomentPlan.moments` takes."""
    return {} if mixing is None else {v: L[i, np.asarray(mixing[i], dtype=int)] for i, v in enumerate(names)}


def _inputs(self, state, sqrt_cov):
    # `self`: a RiskModel or TiledModel (state_variables, workspace_*, sqrt_cov_bound, mixing).
    """Shifts and mixing coefficients, clipped into range, and the `RESULTS` of the check.

    Wrong shapes and missing arguments are static: they raise here, at trace time.
    Values are data: out of range, they are clipped (so all numbers stay finite)
    and reported.
    """
    names = list(self.state_variables)
    if sqrt_cov is not None and self.sqrt_cov_bound is None:
        raise MomriskError("sqrt_cov: build the model with sqrt_cov_bound= to use a square-root covariance")
    result = RESULTS.successful
    if not names:
        if state is not None:
            raise MomriskError("state: this model has no [state] table, so it takes no state; pass None")
        return None, None, {}, {}, result
    if state is None:
        raise MomriskError(f"state: this model takes a state; pass an array of shape ({len(names)},) for {names}")
    s = jnp.asarray(state)
    if s.shape != (len(names),):
        raise MomriskError(f"state must have shape ({len(names)},) for {names}, got {s.shape}")
    s = s.astype(jnp.float64)
    lo, hi = self.workspace_low, self.workspace_high
    inside = jnp.all((s >= lo) & (s <= hi))
    s = _clip(s, lo, hi)
    shifts = dict(zip(names, s))
    loadings, L = {}, None
    if self.sqrt_cov_bound is not None:
        n = len(names)
        if sqrt_cov is None:
            raise MomriskError(f"sqrt_cov: this model mixes the state noise; pass an ({n}, {n}) L")
        L = jnp.asarray(sqrt_cov)
        if L.shape != (n, n):
            raise MomriskError(f"sqrt_cov must have shape ({n}, {n}), got {L.shape}")
        L = L.astype(jnp.float64)
        b = self.sqrt_cov_bound
        below = jnp.all(jnp.abs(L) <= b)
        L = _clip(L, -b, b)
        loadings = loadings_of(names, self.mixing, L)
        result = RESULTS.where(below, result, RESULTS.sqrt_cov_above_bound)
    result = RESULTS.where(inside, result, RESULTS.state_outside_workspace)
    return s, L, shifts, loadings, result



def _one_bound(model: AbstractRiskModel, state, sqrt_cov, side: str) -> Array:
    """`model._bounds(...)`'s `side` alone, as `upper` and `lower` return it: chunked under `vmap` (`per_state`)."""
    s, L, _, _, _ = _inputs(model, state, sqrt_cov)  # the static checks raise here, at trace time
    if s is None:
        return getattr(model._bounds(state, sqrt_cov, False, side), side)
    dynamic, static = eqx.partition(model, eqx.is_array)
    xs = (jnp.asarray(state).astype(jnp.float64),) + (() if L is None else (jnp.asarray(sqrt_cov).astype(jnp.float64),))
    return per_state(functools.partial(_side, static, side), model.default_chunk)(dynamic, *xs)


def _side(static, side: str, dynamic, state, *sqrt_cov) -> Array:
    model = eqx.combine(dynamic, static)
    return getattr(model._bounds(state, sqrt_cov[0] if sqrt_cov else None, False, side), side)


def _finish(self, s, L, lower, upper, result, throw: bool, enclosures=None) -> Bounds:
    # The common end of `bounds` (a RiskModel, TiledModel or LocalModel): clip, the
    # local support, the Gaussian tail and the validity of the inputs. `enclosures`:
    # the supports' `(low, high)` at this state where the caller has them already.
    lower, upper = jnp.clip(lower, 0.0, 1.0), jnp.clip(upper, 0.0, 1.0)
    if self.supports is not None:
        # Where K misses the range P can take at this state the (truncated) risk is
        # 0, where it covers it 1: blended in smoothly, both bounds stay valid.
        if enclosures is None:
            enclosures = [support(s, L) for support in self.supports]
        touch, cover = 1.0, 1.0
        for (low, high), (lo, hi) in zip(enclosures, self.intervals):
            t, c = support_weights(low, high, lo, hi)
            touch, cover = touch * t, cover * c
        lower, upper = lower + cover * (1.0 - lower), touch * upper
    tail = self.tail_mass
    lower = (1.0 - tail) * lower
    upper = (1.0 - tail) * upper + tail
    ok = result == RESULTS.successful
    lower, upper = jnp.where(ok, lower, 0.0), jnp.where(ok, upper, 1.0)
    if throw:
        lower, upper = result.error_if((lower, upper), ~ok)
    return Bounds(lower, upper, result)


def _clip(x: Array, lo, hi) -> Array:
    # The value of clip, the derivative of the identity: at the workspace boundary the
    # bound's gradient is the one-sided derivative from inside, not jnp.clip's half of it.
    return x + jax.lax.stop_gradient(jnp.clip(x, lo, hi) - x)


def union_bounds(lowers: ArrayLike, uppers: ArrayLike, axis: int = 0) -> tuple[Array, Array]:
    r"""Bounds on the probability of a union (e.g. of hitting any of several obstacles).

    $\max_i \mathrm{lower}_i \le P(\cup_i A_i) \le \min(1, \sum_i \mathrm{upper}_i)$ (Boole).

    **Arguments:**

    - `lowers`, `uppers`: the events' bounds stacked along `axis`.

    **Returns:** `(lower, upper)` of the union.
    """
    return greatest(jnp.asarray(lowers), axis=axis), jnp.minimum(1.0, jnp.sum(jnp.asarray(uppers), axis=axis))


def stack_models(models: Sequence[RiskModel]) -> RiskModel:
    """Stack models of one structure along a new leading axis, for `jax.vmap` over them.

    The same as `jax.tree_util.tree_map(lambda *x: jnp.stack(x), *models)`, with a
    clear error where the structures differ (build the others with
    `orders=models[0].orders, cells=models[0].cells`).

    **Arguments:**

    - `models`: one or more `RiskModel`s of the same structure.

    **Returns:** a `RiskModel` whose array leaves have a leading axis of `len(models)`;
    `jax.vmap(lambda m, s: m.bounds(s))(stacked, states)` gives each model's bounds.
    """
    models = list(models)
    if not models:
        raise MomriskError("stack_models: give at least one model")
    shapes = [[jnp.shape(x) for x in jax.tree_util.tree_leaves(m)] for m in models]
    for i, (m, sh) in enumerate(zip(models[1:], shapes[1:]), start=1):
        if jax.tree_util.tree_structure(m) != jax.tree_util.tree_structure(models[0]) or sh != shapes[0]:
            raise MomriskError(
                f"stack_models: models[{i}] has another structure than models[0] (degree, state, active "
                f"constraints or expansion orders {m.orders} vs {models[0].orders}, cells {m.cells} vs "
                f"{models[0].cells}); build them with orders=models[0].orders, cells=models[0].cells"
            )
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *models)
