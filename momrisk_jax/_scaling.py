r"""Stage 1 of a model: the box the variables range over, and each constraint's affine map into [-1, 1].

For constraints $l_j \le P_j(x, q) \le u_j$, each $P_j$ is mapped affinely onto
$z_j \in [-1, 1]$ by a rigorous enclosure of its range over the box of all values
the variables can take (supports, widened by the workspace for state variables),
and $K_j$ with it. A constraint whose $K_j$ misses the enclosure makes the risk
exactly 0; one whose $K_j$ covers it holds everywhere and drops out.

State-dependent risk: state variables are $x_i = s_i + w_i$ with the file's
distribution for the noise $w_i$, or, with a belief (`sqrt_cov_bound`),
$x = s + L \xi$ with $\xi_i$ the state variables' distributions and $L$ a
square-root covariance passed at evaluation time, $|L_{ij}| \le \bar L_{ij}$.
The scaling is fixed once over the workspace (widened by the noise), so one
certificate serves every state.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from jaxtyping import ArrayLike

from ._distributions import TruncatedNormal, gaussian_tail_mass
from ._enclosure import enclosure, proven_extremes
from ._errors import MomriskError
from ._problem import Problem


@dataclasses.dataclass(frozen=True)
class Scaling:
    r"""The affine map $z = (P - \mathrm{center}) / \mathrm{halfwidth}$ of one constraint.

    **Fields:**

    - `enclosure`: `(low, high)`, a rigorous enclosure of $P$ over the box.
    - `center`, `halfwidth`: the map.
    - `interval`: $K$ in $z$ coordinates, clipped to $[-1, 1]$.
    - `trivial`: `0.0` or `1.0` when $K$ misses or covers the enclosure (the
      constraint's risk is known), else `None`.
    """

    enclosure: tuple[float, float]
    center: float
    halfwidth: float
    interval: tuple[float, float]
    trivial: float | None


def scale_constraint(index: int, poly, lower: float, upper: float, box, mode: str) -> Scaling:
    """Enclose `poly` over `box` and map it, and `[lower, upper]`, into [-1, 1].

    An unbounded end of `[lower, upper]` (a one-sided set) is clipped to the enclosure.
    """
    where = f"constraints[{index}]"
    lo, hi = enclosure(poly, box)
    if mode == "none":
        if lo < -1.0 or hi > 1.0:
            raise MomriskError(
                f"{where}.polynomial: its range over the support box is enclosed by [{lo:.6g}, {hi:.6g}], "
                "which leaves [-1, 1]; use scaling = \"auto\" or rescale the polynomial"
            )
        for field, v in (("lower", lower), ("upper", upper)):
            if not (-1.0 <= v <= 1.0 or math.isinf(v)):
                raise MomriskError(f"{where}.{field} = {v} is outside [-1, 1], required with scaling = \"none\"")
        return Scaling((lo, hi), 0.0, 1.0, (max(lower, -1.0), min(upper, 1.0)), None)
    if mode != "auto":
        raise MomriskError(f"scaling must be \"auto\" or \"none\", got {mode!r}")
    if upper < lo or lower > hi:
        return Scaling((lo, hi), 0.5 * (lo + hi), 0.5 * (hi - lo), (0.0, 0.0), 0.0)
    # An end of K at an attained extreme of P (atoms at the end of a support) would
    # leave a sliver [-1, z(lower)) of the complement inside the enclosure's rounding
    # margin; it holds no mass, but the complement's certificate must be >= 1 on it and
    # so ~1 on the atoms next to it. Where the extreme is proven, the end maps to -1 (1).
    near = 1e-6 * (hi - lo)
    pmin, pmax = proven_extremes(poly, box) if (lo < lower <= lo + near or hi - near <= upper < hi) else (lo, hi)
    if lower <= pmin and upper >= pmax:
        return Scaling((lo, hi), 0.5 * (lo + hi), 0.5 * (hi - lo), (-1.0, 1.0), 1.0)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    k = (
        -1.0 if lower <= pmin else max(-1.0, (lower - c) / h),
        1.0 if upper >= pmax else min(1.0, (upper - c) / h),
    )
    return Scaling((lo, hi), c, h, k, None)


@dataclasses.dataclass(frozen=True, eq=False)
class ProblemScaling:
    r"""What `scale` found: the box, each constraint's `Scaling`, and how the state moves.

    **Fields:**

    - `problem`: the `Problem`.
    - `box`: `{variable: (low, high)}`, every value each variable can take.
    - `scalings`: one `Scaling` per constraint.
    - `state_variables`: the names of the state, in order.
    - `workspace`: `(low, high)` arrays of the state, or `None`.
    - `sqrt_cov_bound`: $\bar L$, shape `(n, n)`, or `None` (additive noise).
    - `mixing`: `{state variable: inputs}` for a belief: the $\xi_b$ with $\bar L_{ib} > 0$.
    - `tail_mass`: $1 - P(B)$, the Gaussian mass outside the truncation box $B$ of a
      Gaussian belief (else 0).
    """

    problem: Problem
    box: dict[str, tuple[float, float]]
    scalings: tuple[Scaling, ...]
    state_variables: tuple[str, ...]
    workspace: tuple[np.ndarray, np.ndarray] | None
    sqrt_cov_bound: np.ndarray | None
    mixing: dict[str, tuple[str, ...]]
    tail_mass: float

    @property
    def active(self) -> tuple[int, ...]:
        """The constraints that need a certificate (not known to hold or to fail)."""
        return tuple(j for j, s in enumerate(self.scalings) if s.trivial is None)

    @property
    def zero(self) -> bool:
        """Whether some constraint can never hold: the risk is exactly 0."""
        return any(s.trivial == 0.0 for s in self.scalings)


def scale(problem: Problem, *, sqrt_cov_bound: ArrayLike | None = None, gaussian_tail: bool = False) -> ProblemScaling:
    r"""Stage 1: the box of every variable and each constraint's map into $[-1, 1]$.

    **Arguments:**

    - `problem`: a `Problem`.
    - `sqrt_cov_bound`: turns the state noise into $x = s + L\xi$: a bound
      $\bar L$ (scalar or `(n, n)`) on $|L_{ij}|$; zeros fix the sparsity of $L$.
    - `gaussian_tail`: the $\xi_i$ are `truncated_normal(0, 1, -k, k)` stand-ins
      for standard normals; the truncated mass is recorded (`tail_mass`) so the
      bounds hold for the untruncated Gaussian.

    **Returns:** a `ProblemScaling`.
    """
    state = problem.state
    names: tuple[str, ...] = () if state is None else tuple(state.variables)
    workspace = None if state is None else (np.asarray(state.low, float), np.asarray(state.high, float))
    n = len(names)
    lmax, mixing = None, {}
    if sqrt_cov_bound is not None:
        if not n:
            raise MomriskError("sqrt_cov_bound: needs a state ([state] table) whose noise it mixes")
        try:
            lmax = np.broadcast_to(np.asarray(sqrt_cov_bound, dtype=np.float64), (n, n)).copy()
        except (TypeError, ValueError):
            raise MomriskError(f"sqrt_cov_bound must be a scalar or an ({n}, {n}) array of numbers") from None
        if not np.all(np.isfinite(lmax)) or np.any(lmax < 0):
            raise MomriskError("sqrt_cov_bound must be finite and >= 0, a scalar or an (n_state, n_state) array")
        mixing = {v: tuple(names[j] for j in range(n) if lmax[i, j] > 0) for i, v in enumerate(names)}
    tail = 0.0
    if gaussian_tail:
        for v in names:
            d = problem.variables[v]
            if not (isinstance(d, TruncatedNormal) and d.mean == 0.0 and d.std == 1.0 and d.low == -d.high):
                raise MomriskError(
                    f"gaussian_tail: variables.{v} must be truncated_normal(mean=0, std=1, low=-k, high=k)"
                )
        tail = gaussian_tail_mass([problem.variables[v].high for v in names]) if names else 0.0
    box = {v: (d.low, d.high) for v, d in problem.variables.items()}
    for i, v in enumerate(names):
        d = problem.variables[v]
        if lmax is None:
            spread = (d.low, d.high)
        else:
            r = sum(
                lmax[i, j] * max(abs(problem.variables[u].low), abs(problem.variables[u].high))
                for j, u in enumerate(names)
            )
            spread = (-r, r)
        box[v] = (workspace[0][i] + spread[0], workspace[1][i] + spread[1])
    scalings = tuple(
        scale_constraint(j, c.polynomial, c.lower, c.upper, box, problem.scaling)
        for j, c in enumerate(problem.constraints)
    )
    return ProblemScaling(problem, box, scalings, names, workspace, lmax, mixing, tail)


def _noise_half_widths(sc: ProblemScaling) -> np.ndarray:
    # The half-widths of a state's own box: each state variable's box is the workspace
    # widened by the noise's spread (an axis without noise: the workspace's, or 1).
    lo, hi = sc.workspace
    spread = np.array([sc.box[v][1] - sc.box[v][0] for v in sc.state_variables]) - (hi - lo)
    half = 0.5 * spread
    return np.where(half > 0, half, np.maximum(0.5 * (hi - lo), 1.0))


# --- the preamble every model's build shares --------------------------------------------

# Representative states per state dimension (a grid over a box) where a build samples
# the laws of z (an atlas's references, a tile's fitted law), and the fractions of
# `sqrt_cov_bound` a belief's laws are taken at.
SAMPLE_GRID = {1: 9, 2: 5, 3: 3}
BELIEF_FRACTIONS = (0.25, 0.5, 1.0)
# Below this a sample state's paper bound no longer raises the weight of its law in a fit.
WEIGHT_FLOOR = 1e-8


def prepare(
    problem: Problem,
    degree,
    *,
    who: str,
    sqrt_cov_bound: ArrayLike | None = None,
    gaussian_tail: bool = False,
    method: str | None = None,
    methods: tuple[str, ...] = (),
    needs_state: bool = False,
) -> tuple[int, "ProblemScaling"]:
    """Stage 1 for a model: check the x64 flag, the problem, the degree and the method, then `scale`.

    **Arguments:** the model's own (`who` names it in the errors; `needs_state`: the
    model covers a workspace).

    **Returns:** `(degree, scaling)`.
    """
    from ._moments import check_x64
    from ._validation import check_degree

    check_x64()
    if not isinstance(problem, Problem):
        raise MomriskError(f"{who}: problem must be a Problem, got {type(problem).__name__}")
    if needs_state and problem.state is None:
        raise MomriskError(f"{who}: the problem has no [state] table; it covers a workspace. Use cover=Global()")
    degree = problem.degree if degree is None else degree
    if degree is None:
        raise MomriskError("degree: not given; set `degree` in the problem file or pass degree=/--degree")
    d = check_degree(degree)
    if methods and method not in methods:
        raise MomriskError(f"{who}: method must be one of {', '.join(map(repr, methods))}, got {method!r}")
    return d, scale(problem, sqrt_cov_bound=sqrt_cov_bound, gaussian_tail=gaussian_tail)
