r"""Offline solves of eq. (Ind2): a semi-infinite LP (default) and the paper's SOS program.

Both formulations minimise $\int_{-1}^{1} p$ (or, given a reference measure $\mu$
by its Chebyshev moments, $E_\mu[p]$: see `_exchange`) over Chebyshev coefficients
$c_0..c_d$ subject to $p \ge 1$ on the $\ge 1$ intervals and $p \ge 0$ on
$[-1, 1]$, and both hand their answer to `verify_and_lift`, which makes it
feasible exactly; the solvers only need to be accurate, never trusted.

**"lp"** treats the constraints as infinitely many linear ones, $p(t) \ge b(t)$
for every $t$, in three stages:

1. *Discretise.* $p(t_j) \ge b(t_j)$ on about $2(d+1)$ Chebyshev points (which
   resolve every degree-$d$ polynomial equally well across $[-1, 1]$; the rows
   $T_k(t_j)$ are bounded by 1 and well conditioned) and the interval ends.
2. *Reduce locally* (Newton). The discrete optimum touches its bounds near a few
   nodes $t_j$ and the LP's multipliers $\lambda_j$ tell which. The exact
   optimum satisfies the KKT system of the semi-infinite LP,
   $$\sum_j \lambda_j T_k(t_j) = \int_{-1}^{1} T_k \;(k \le d), \qquad
     p(t_j) = b_j, \qquad p'(t_j) = 0 \text{ (interior nodes)},$$
   (a positive quadrature rule, exact to degree $d$, on the contact points of
   $p$), which Newton's method solves to rounding error in a few steps, where
   refining the grid alone only gains a factor 4 a round: $p$ dips between two
   grid points by the square of their distance.
3. *Exchange.* The exact minima of the result on each interval (roots of $p'$)
   are checked; violated ones join the grid and the LP is solved again.

With $\lambda \ge 0$ and $p$ feasible the KKT system certifies optimality; the
lift that remains is the rounding margin, about $10^{-13}$.

**"sos"** is the paper's formulation, exact but an SDP (small degrees, for
cross-checks): by Markov–Lukács a polynomial $q$ of degree $\le d$ is $\ge 0$ on
$[a, b]$ iff $q = s_0 + (t-a)(b-t)\, s_1$ ($d$ even) or
$q = (t-a)\, s_0 + (b-t)\, s_1$ ($d$ odd) with sums of squares $s_i$ of degrees
$\le d$ (resp. $d - 2$); each $s_i = v^T Q_i v$ with $v = (T_0, \dots, T_m)$ and a
PSD Gram matrix $Q_i$, and $T_i T_j = (T_{i+j} + T_{|i-j|})/2$ turns the identity
into linear equations on the Chebyshev coefficients.
"""

from __future__ import annotations

import functools
import itertools
import platform
import time
import warnings
from importlib.metadata import PackageNotFoundError, version

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse
from numpy.polynomial import chebyshev as C

from .._certificate import (
    FORMULATION_VERSION,
    STATUSES,
    Certificate,
    canonical_reference,
    check_reference,
    check_request,
)
from .._errors import MomriskError, SolverError
from .._validation import EPS
from .._verification import critical_points, deficit, evaluation_margin, ge1_pieces, integral, integral_weights, lift


# The exchange stops once p misses its bounds by no more than this.
_TARGET = 1e-12
_MAX_ROUNDS = 6
# ... or once the best certificate so far costs no more than this above the LP's bound.
_GAP = 1e-9
# Interior-point tolerances: the LP only has to find the contact points (Newton
# finishes the job), the SDP has to be as accurate as it will go.
_CLARABEL = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "max_iter": 400}

# Node sets Newton's method tries from one LP solution before the exchange goes on.
_TRIES = 12
# Pieces no longer than this count as points for Newton's method.
_SHORT = 1e-9
# Weighted certificates (a reference measure instead of Lebesgue): the exchange alone
# converges, in a few more rounds, to a relative gap of _REL_GAP.
_MORE_ROUNDS = 4
_REL_GAP = 1e-2
# Grid points per coefficient of a weighted LP (the paper's takes 2): a concentrated mu needs them.
_WEIGHTED_GRID = 8
# Caps on p tried in turn when a weighted LP fails (see `_exchange`).
_CAPS = (None, 1e5, 1e3)
# Weights of the uniform law mixed into a reference whose LP still failed (see `_solve_lp`).
_SMOOTHING = (1e-9, 1e-6, 1e-3)


def _penalty(degree: int) -> float:
    r"""$\kappa$ in the weighted objective $m \cdot c + \kappa \sum_k |c_k|$: what a bound is charged per $\sum_k |c_k|$.

    The rounding margin of $c \cdot m$ ($64 (d+1) \epsilon$, `momrisk_jax._model._rounding_margin`)
    plus that of the exact check, which the lift adds ($4 (d+1)^2 \epsilon$, `_evaluation_margin`).
    """
    return EPS * (64.0 * (degree + 1) + 4.0 * (degree + 1) ** 2)

_Interval = tuple[float, float]
# (a, b, bound): p >= bound on [a, b]. The pieces of one problem tile [-1, 1].
_Piece = tuple[float, float, float]


def fit_certificate(
    lower: float,
    upper: float,
    degree: int,
    *,
    formulation: str = "lp",
    solver: str = "CLARABEL",
    reference=None,
) -> Certificate:
    r"""Solve eq. (Ind2) for $K = [l, u]$ and $\bar K$, verify and lift, and record how.

    $K = [-1, 1]$ gives $p_K = 1$, $p_{\bar K} = 0$ and $K$ a point gives
    $p_{\bar K} = 1$ without a solve: those are the exact optima.

    **Arguments:**

    - `lower`, `upper`: $K = [l, u]$, $-1 \le l \le u \le 1$ (scaled coordinates).
    - `degree`: $1 \le d \le$ `MAX_DEGREE`.
    - `formulation`: `"lp"` (semi-infinite LP, any degree) or `"sos"` (the paper's
      SOS program; an SDP, practical to $d \approx 60$).
    - `solver`: a cvxpy solver name (the SOS form needs one for SDPs). With `"CLARABEL"`
      (the default) the LP goes to Clarabel directly (`_clarabel_lp`), anything else through cvxpy.
    - `reference`: `None` for the paper's objective $\int_{-1}^{1} p$, or the
      Chebyshev moments $m_k = E_\mu[T_k]$, $k = 0..d$, of a measure $\mu$ on
      $[-1, 1]$: then both polynomials minimise $E_\mu[p]$ (plus the rounding
      margins of the bound, see `_exchange`), the sharpest certificate for $\mu$
      and those near it. Solved for, and recorded (`Certificate.reference`), in
      canonical form (`canonical_reference`: 34 significant bits, about 10 digits), so that the
      certificate is exactly what its cache key names.

    **Returns:** a verified `Certificate`, with `status` how the solve ended (the
    worse of its two polynomials', see `STATUSES`): `"best_iterate"` when a weighted
    LP failed, as did its retries on the smoothed reference (`_solve_lp`), and its
    best polynomial so far (at worst $p = 1$, valid) was kept, which
    `get_certificate` neither caches nor, by default, returns. Raises `MomriskError`
    for bad input and `SolverError` when the solver fails.
    """
    lo, hi, d, form = check_request(lower, upper, degree, formulation)
    solver = check_solver(solver)
    ref = None if reference is None else canonical_reference(check_reference(reference, d))
    # The solves see a probability measure: the argmin is the same, the tolerances fit.
    weights = None if ref is None else ref / ref[0]
    solve = _solve_lp if form == "lp" else _solve_sos
    start = time.perf_counter()
    polys, status = {}, STATUSES[0]
    for side in ("inside", "outside"):
        ge1 = ge1_pieces(lo, hi, side)
        raw, critical, ended = _closed_form(ge1, d), None, STATUSES[0]
        if raw is None:
            raw, critical, ended = solve(ge1, d, solver, weights)
        status = max(status, ended, key=STATUSES.index)
        polys[side] = lift(raw, ge1, critical=critical)
    seconds = time.perf_counter() - start
    (inside, lift_in), (outside, lift_out) = polys["inside"], polys["outside"]
    return Certificate(
        degree=d,
        lower=lo,
        upper=hi,
        inside=inside,
        outside=outside,
        lift_inside=lift_in,
        lift_outside=lift_out,
        objective_inside=integral(inside),
        objective_outside=integral(outside),
        formulation=form,
        solver=solver,
        versions=_versions(),
        solve_seconds=seconds,
        reference=ref,
        status=status,
    )


# Both are asked once a process: a cold LocalModel fits thousands of certificates, and
# the metadata lookups and cvxpy's probe of every solver took 6 % of its build.
@functools.cache
def _installed_solvers() -> tuple[str, ...]:
    return tuple(cp.installed_solvers())


def check_solver(solver) -> str:
    """The upper-cased name of an installed cvxpy solver; `MomriskError` for anything else."""
    if not isinstance(solver, str) or solver.upper() not in _installed_solvers():
        raise MomriskError(f"solver must be one of the installed cvxpy solvers {list(_installed_solvers())}, got {solver!r}")
    return solver.upper()


@functools.cache
def _package_versions() -> tuple[tuple[str, str], ...]:
    out = {"formulation": FORMULATION_VERSION, "python": platform.python_version()}
    for package in ("numpy", "cvxpy", "clarabel"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            out[package] = "unknown"
    return tuple(out.items())


def _versions() -> dict[str, str]:
    return dict(_package_versions())


def _closed_form(ge1: tuple[_Interval, ...], degree: int) -> np.ndarray | None:
    """The optimum when it is a constant: 0 with nothing to cover, 1 when `ge1` covers [-1, 1]."""
    c = np.zeros(degree + 1)
    if not ge1:
        return c
    reach = -1.0
    for a, b in ge1:
        if a > reach:
            return None
        reach = max(reach, b)
    if reach < 1.0:
        return None
    c[0] = 1.0
    return c


def _run(problem: cp.Problem, solver: str) -> str:
    """Solve with `solver`; `SolverError` unless it returns a (possibly inaccurate) optimum; its `STATUSES` entry."""
    options = _CLARABEL if solver == "CLARABEL" else {}
    try:
        with warnings.catch_warnings():
            # "Solution may be inaccurate": the status is checked here and the
            # answer verified and lifted exactly afterwards.
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=solver, **options)
    except cp.error.SolverError as e:
        raise SolverError(f"the {solver} solve of the certificate failed: {e}") from None
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise SolverError(f"the {solver} solve of the certificate failed with status {problem.status!r}")
    return "optimal" if problem.status == cp.OPTIMAL else "inaccurate"


# --- "lp": discretise, reduce locally, exchange ---------------------------------------


def _tile(ge1: tuple[_Interval, ...]) -> list[_Piece]:
    """[-1, 1] cut into pieces with bound 1 (the `ge1` intervals, points included) or 0."""
    pieces: list[_Piece] = []
    reach = -1.0
    for a, b in ge1:
        if a > reach:
            pieces.append((reach, a, 0.0))
        pieces.append((a, b, 1.0))
        reach = b
    if reach < 1.0:
        pieces.append((reach, 1.0, 0.0))
    return pieces


def _pieces_of(t: np.ndarray, pieces: list[_Piece]) -> np.ndarray:
    """Index of the piece that binds at each point: the highest bound among those holding it."""
    best = np.full(t.shape, -1)
    bound = np.full(t.shape, -np.inf)
    for i, (a, b, v) in enumerate(pieces):
        hit = (t >= a) & (t <= b) & (v > bound)
        best[hit], bound[hit] = i, v
    return best


@functools.lru_cache(maxsize=8)
def _derivative_map(degree: int, order: int) -> np.ndarray:
    """The matrix taking coefficients of p to those of its `order`-th derivative."""
    return C.chebder(np.eye(degree + 1), order, axis=0)


def _vander(t: np.ndarray, degree: int, order: int = 0) -> np.ndarray:
    r"""Rows $(T_k^{(order)}(t_j))_k$, so that `_vander(t, d, r) @ c` is $p^{(r)}(t)$."""
    if order == 0:
        return C.chebvander(t, degree)
    if order > degree:
        return np.zeros((t.size, degree + 1))
    return C.chebvander(t, degree - order) @ _derivative_map(degree, order)


def _solve_lp(
    ge1: tuple[_Interval, ...], degree: int, solver: str, reference: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, str]:
    r"""The "lp" solve; returns the coefficients, their critical points and how it ended (`STATUSES`).

    A weighted solve that fails (`"best_iterate"`) is tried again on the reference
    smoothed, $(1 - \epsilon)\,\mu + \epsilon\,U$ with $U$ uniform on $[-1, 1]$, for
    each $\epsilon$ of `_SMOOTHING`. If one converges, the cheapest polynomial of all
    (by its cost under $\mu$ itself, the lift included) is kept, `"inaccurate"`.
    A $\mu$ near the boundary of the moment cone is what fails (numerically a few atoms,
    as a law of $z$ from discrete variables is): $p$ is free between its atoms, and
    the discretised LP unbounded until the grid holds them all. Mixed with a
    little mass everywhere the LP is bounded; its optimum costs at most
    $\epsilon E_U[p^*] / (1 - \epsilon)$ more under $\mu$ than $\mu$'s own optimum
    $p^*$. On the validity campaign's case 38 (seed 20240611, d = 60, a variable of five
    atoms) the exchange failed after 12.8 s, and what it kept gave
    $E_\mu[p_K] + E_\mu[p_{\bar K}] = 1.078$ (1 is the floor); the smoothed solves
    converge in 0.3 s each, to 1.002.
    """
    found = _exchange(ge1, degree, solver, reference)
    if found[2] != "best_iterate" or reference is None:
        return found
    uniform = integral_weights(degree) / 2.0
    penalty = _penalty(degree)
    tried = [found[:2]]
    for eps in _SMOOTHING:
        c, critical, ended = _exchange(ge1, degree, solver, (1.0 - eps) * reference + eps * uniform)
        if ended != "best_iterate":
            tried.append((c, critical))
    if len(tried) == 1:
        return found
    # A converged smoothed solve bounds what a fit can gain: the cheapest polynomial is
    # at least as sharp, be it one the failed solve had kept (p = 1 where that is optimal).
    return (*min(tried, key=lambda t: _cost(t[0], reference, penalty, _shortfall(t[0], ge1)[0])), "inaccurate")


def _exchange(
    ge1: tuple[_Interval, ...], degree: int, solver: str, reference: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, str]:
    r"""Discretise, reduce locally, exchange (the module's note): `_solve_lp` for one reference.

    With a `reference` (Chebyshev moments of a probability measure $\mu$) the
    objective is $E_\mu[p] = m \cdot c$ plus $\kappa \sum_k |c_k|$, the rounding
    margins a bound $c \cdot m$ is charged (`_penalty`): a concentrated $\mu$ leaves
    $p$ almost free where $\mu$ has no mass, and the penalty both picks the
    cheapest of those near-optimal $p$ and minimises the bound as it is reported.
    The LP is then degenerate (the KKT system has no isolated solution), so
    Newton's method is not tried; a finer grid, seeded with the nodes of a Gauss
    rule of $\mu$ (`_support_points`), and the exchange do the work, to a relative
    gap of `_REL_GAP`. Should an LP still fail, $p$ is capped on the grid
    (`_CAPS`), and if that fails too the best polynomial so far (at worst
    $p = 1$) is returned with status `"best_iterate"`: it is lifted and valid, only
    not sharp. An exchange that runs out of rounds short of its gap ends `"inaccurate"`.
    """
    pieces = _tile(ge1)
    weighted = reference is not None
    weights = integral_weights(degree) if not weighted else reference
    penalty = _penalty(degree) if weighted else 0.0
    n = max((_WEIGHTED_GRID if weighted else 2) * (degree + 1), 64)
    # Chebyshev points, the ends of the pieces, and a few points inside each >= 1
    # interval, which a narrow K would otherwise fall between.
    lobatto = np.cos(np.pi * np.arange(17) / 16)
    grid = np.concatenate(
        [np.cos(np.pi * np.arange(n + 1) / n), [x for a, b, _ in pieces for x in (a, b)]]
        + [0.5 * (a + b) + 0.5 * (b - a) * lobatto for a, b in ge1]
    )
    if weighted:
        grid = np.concatenate([grid, _support_points(reference)])
    # p = 1 is always feasible (cost 2); for a narrow gap between the pieces of a
    # complement and a low degree it is the optimum, which has no isolated contact
    # points for Newton's method to find.
    one = np.zeros(degree + 1)
    one[0] = 1.0
    best, best_cost = (one, np.empty(0)), _cost(one, weights, penalty)
    caps = list(_CAPS)
    for _ in range(_MAX_ROUNDS + (_MORE_ROUNDS if weighted else 0)):
        grid = np.unique(grid)
        owner = _pieces_of(grid, pieces)
        bounds = np.array([pieces[i][2] for i in owner])
        if not weighted:
            c_lp, dual = _lp(grid, bounds, weights, solver)
        else:
            # A grid that misses where mu has its mass lets p dip below 0 there between
            # grid points almost for free: the LP can come out (numerically) unbounded.
            # Then p is capped on the grid, ever lower; failing that, the best so far stays.
            while True:
                try:
                    c_lp, dual = _lp(grid, bounds, weights, solver, penalty, caps[0])
                    break
                except SolverError:
                    caps.pop(0)
                    if not caps:
                        return (*best, "best_iterate")
        polished = None if weighted else _newton_polish(c_lp, dual, grid, owner, pieces, weights)
        tried = [] if polished is None else [(polished, *_shortfall(polished, ge1))]
        # The LP's own solution (whose exact check costs another root finding) only
        # matters when Newton's method did not finish the job.
        if not tried or tried[0][1] > _TARGET:
            tried.append((c_lp, *_shortfall(c_lp, ge1)))
        done = False
        for c, short, critical in tried:
            cost = _cost(c, weights, penalty, short)
            if cost < best_cost:
                best, best_cost = (c, critical), cost
            done = done or short <= _TARGET
            grid = np.concatenate([grid, _violations(c, critical, pieces)])
        # The discretised LP is a relaxation: its optimum bounds the cost from below
        # (of the capped problem, once a cap is on). A weighted objective can be tiny (a risk of 1e-9), so its gap is relative.
        lp_cost = _cost(c_lp, weights, penalty)
        gap = _REL_GAP * max(lp_cost, 0.0) + _TARGET if weighted else _GAP
        if done or best_cost <= lp_cost + gap:
            # Under a cap the gap is that of the capped problem: not the LP's optimum.
            return (*best, "optimal" if caps[0] is None else "inaccurate")
    return (*best, "inaccurate")


def _cost(c: np.ndarray, weights: np.ndarray, penalty: float, short: float = 0.0) -> float:
    r"""What the exchange charges a polynomial: $w \cdot c + \kappa \sum_k |c_k|$, plus the lift its shortfall needs.

    The lift adds a constant, which costs $w_0$ ($\int 1 = 2$, or the mass of $\mu$) per unit.
    """
    return weights @ c + penalty * float(np.sum(np.abs(c))) + weights[0] * max(short, 0.0)


def _support_points(moments: np.ndarray) -> np.ndarray:
    r"""The nodes of a Gauss rule of the measure with these Chebyshev moments (mass 1): where it lives.

    A grid that holds them holds a measure with (up to rounding) the moments $m$:
    the dual of the discretised LP is then feasible and the LP bounded, where a grid
    that misses a concentrated $\mu$ lets $p$ dip below 0 under it for free.
    The recurrence coefficients come from Gautschi's modified Chebyshev algorithm
    (modified moments of the monic $T_k / 2^{k-1}$, well conditioned on $[-1, 1]$);
    a measure near the boundary of the moment cone (concentrated: numerically a few
    atoms) breaks it off early, so the largest rule that checks out is kept: nodes
    in $[-1, 1]$, weights $> 0$, its moments those of $\mu$ to $10^{-10}$.
    """
    d = moments.size - 1
    nu = moments.copy()
    nu[1:] = moments[1:] / 2.0 ** np.arange(d)
    half = (d + 1) // 2
    b = np.full(d + 2, 0.25)
    b[:2] = 0.0, 0.5
    alpha, beta = [nu[1] / nu[0]], [nu[0]]
    sigma_prev, sigma = np.zeros(d + 2), np.concatenate([nu, [0.0]])
    for k in range(1, half):
        l = np.arange(k, 2 * half - k)
        new = np.zeros(d + 2)
        new[l] = sigma[l + 1] - alpha[-1] * sigma[l] - beta[-1] * sigma_prev[l] + b[l] * sigma[l - 1]
        if not (np.isfinite(new[k]) and new[k] > 0.0):
            break
        alpha.append(new[k + 1] / new[k] - sigma[k] / sigma[k - 1])
        beta.append(new[k] / sigma[k - 1])
        sigma_prev, sigma = sigma, new
    for n in range(len(alpha), 0, -1):
        off = np.sqrt(np.array(beta[1:n]))
        x, v = np.linalg.eigh(np.diag(alpha[:n]) + np.diag(off, 1) + np.diag(off, -1))
        w = beta[0] * v[0] ** 2
        if np.all(np.abs(x) <= 1.0) and np.all(w > 0.0):
            if np.max(np.abs(C.chebvander(x, 2 * n - 1).T @ w - moments[: 2 * n])) <= 1e-10:
                return x
    return np.empty(0)


def _lp(
    grid: np.ndarray,
    bounds: np.ndarray,
    weights: np.ndarray,
    solver: str,
    penalty: float = 0.0,
    cap: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The discretised LP (plus `penalty` times sum |c_k|; p <= `cap` on the grid): its solution and multipliers."""
    vander = _vander(grid, weights.size - 1)
    if solver == "CLARABEL":
        return _clarabel_lp(vander, bounds, weights, penalty, cap)
    c = cp.Variable(weights.size)
    values = vander @ c
    constraint = values >= bounds
    cost = weights @ c
    if penalty > 0.0:
        cost = cost + penalty * cp.norm1(c)
    _run(cp.Problem(cp.Minimize(cost), [constraint] + ([] if cap is None else [values <= cap])), solver)
    return np.asarray(c.value, dtype=float), np.maximum(np.asarray(constraint.dual_value, dtype=float), 0.0)


def _clarabel_lp(
    vander: np.ndarray, bounds: np.ndarray, weights: np.ndarray, penalty: float, cap: float | None
) -> tuple[np.ndarray, np.ndarray]:
    r"""`_lp` handed to Clarabel as it stands: $\min q^T x$ s.t. $A x + s = b$, $s \ge 0$.

    The LP is already in that form, so the cvxpy model (whose canonicalisation cost
    about as much as the solve at d = 20) adds nothing. The rows are those cvxpy
    builds, in its order (the interior-point iterates depend on it: with the grid's
    rows first a weighted LP at d = 40 stopped 16 iterations earlier, 0.3 % higher):
    $\pm c \le t$ for the penalty's $\kappa \sum_k t_k$, then $-V c + s = -b$
    (whose multipliers $z \ge 0$ are the $\lambda_j$ of $V^T \lambda = w$), then
    $V c \le$ cap.
    """
    m, n = vander.shape
    blocks, rhs, first = [], [], 0  # first: the grid's first row
    if penalty > 0.0:
        first = 2 * n
        eye, zeros = np.eye(n), np.zeros((m, n))
        q = np.concatenate([weights, np.full(n, penalty)])
        blocks += [np.hstack([eye, -eye]), np.hstack([-eye, -eye]), np.hstack([-vander, zeros])]
        blocks += [np.hstack([vander, zeros])] if cap is not None else []
        rhs.append(np.zeros(2 * n))
    else:
        q = np.asarray(weights, dtype=float)
        blocks += [-vander] + ([vander] if cap is not None else [])
    rhs += [-bounds] + ([np.full(m, cap)] if cap is not None else [])
    a, b = scipy.sparse.csc_matrix(np.vstack(blocks)), np.concatenate(rhs)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    for name, value in _CLARABEL.items():
        setattr(settings, name, value)
    try:
        solution = clarabel.DefaultSolver(
            scipy.sparse.csc_matrix((q.size, q.size)), q, a, b, [clarabel.NonnegativeConeT(b.size)], settings
        ).solve()
    except Exception as e:  # Clarabel raises on data it cannot factor
        raise SolverError(f"the CLARABEL solve of the certificate failed: {e}") from None
    status = str(solution.status)
    if status not in ("Solved", "AlmostSolved"):
        raise SolverError(f"the CLARABEL solve of the certificate failed with status {status!r}")
    x, z = np.asarray(solution.x, dtype=float), np.asarray(solution.z, dtype=float)
    return x[:n], np.maximum(z[first : first + m], 0.0)


def _shortfall(c: np.ndarray, ge1: tuple[_Interval, ...]) -> tuple[float, np.ndarray]:
    """How far `c` misses its constraints, and its critical points.

    The shortfall is the lift `verify_and_lift` would need less its rounding
    margin: what more solving could still remove.
    """
    critical = critical_points(c)
    return deficit(c, critical, ge1, (-1.0, 1.0)) - evaluation_margin(c), critical


def _violations(c: np.ndarray, critical: np.ndarray, pieces: list[_Piece]) -> np.ndarray:
    """Critical points at which `c` is below the bound of their piece: the exchange's new points."""
    out = []
    values = C.chebval(critical, c)
    for a, b, bound in pieces:
        out.append(critical[(critical >= a) & (critical <= b) & (values < bound)])
    return np.concatenate(out)


def _newton_polish(
    c: np.ndarray,
    dual: np.ndarray,
    grid: np.ndarray,
    owner: np.ndarray,
    pieces: list[_Piece],
    weights: np.ndarray,
) -> np.ndarray | None:
    r"""Solve the KKT system from the LP's contact points; `None` if that fails.

    The LP's contact points tend to be too many near the ends of the pieces, where
    its grid is dense: an end node (at $\pm 1$ above all) and an interior node next
    to it where the optimum has one of them or neither. The *index* of a node set
    (1 per end node, 2 per interior node: the conditions it puts on $p$) is $d + 1$
    or $d + 2$ at the optima met in practice, so an excess is trimmed first, trying
    the cheapest removals near the ends. Within a try, a node whose multiplier
    comes out negative, or that Newton's method drives out of its piece, is dropped
    and the system solved again. Whatever fails here only costs another exchange
    round: nothing is accepted without the exact check.
    """
    nodes = _contact_points(c, dual, grid, owner, pieces)
    if nodes is None:
        return None
    for t, bound, piece, lam in _trimmed(nodes, c.size)[:_TRIES]:
        solved = _newton_dropping(c, t, bound, piece, lam, pieces, weights)
        # A node set missing a contact point gives an optimum of a smaller problem,
        # infeasible for this one: screened here (cheaply), checked exactly later.
        if solved is not None and _rough_shortfall(solved, pieces) <= 1e-10:
            return solved
    return None


def _rough_shortfall(c: np.ndarray, pieces: list[_Piece]) -> float:
    """How far p falls below its bounds at its local minima on a fine grid and the ends of the pieces."""
    t = np.concatenate([_local_minima(c), [x for a, b, _ in pieces for x in (a, b)]])
    bounds = np.array([pieces[i][2] for i in _pieces_of(t, pieces)])
    return float(np.max(bounds - C.chebval(t, c)))


def _index(piece: np.ndarray) -> int:
    return int(np.sum(np.where(piece >= 0, 2, 1)))


def _trimmed(nodes, n):
    """Node sets to try: `nodes` if its index is at most `n + 1`, else ways to trim it, cheapest first.

    Optima met in practice have index $d + 1$ or $d + 2$ (`n` or `n + 1`). Removable are the end
    nodes and, for each end node, the interior node nearest to it; at most three
    at a time, ordered by the multiplier mass they take away.
    """
    t, bound, piece, lam = nodes
    if _index(piece) <= n + 1:
        return [nodes]
    ends = np.flatnonzero(piece < 0)
    interior = np.flatnonzero(piece >= 0)
    removable = set(ends.tolist())
    if interior.size:
        removable |= {int(interior[np.argmin(np.abs(t[interior] - t[e]))]) for e in ends}
    options = []
    for size in (1, 2, 3):
        for drop in itertools.combinations(sorted(removable), size):
            if _index(piece) - _index(piece[list(drop)]) in (n, n + 1):
                options.append((float(np.sum(lam[list(drop)])), drop))
    out = []
    for _, drop in sorted(options):
        keep = np.setdiff1d(np.arange(t.size), drop)
        out.append((t[keep], bound[keep], piece[keep], lam[keep]))
    return out + [nodes]


def _newton_dropping(c, t, bound, piece, lam, pieces, weights):
    """`_newton`, dropping a node with a negative multiplier or that leaves its piece, up to 4 times."""
    for _ in range(4):
        c_new, lam_new, t_new, blocked = _newton(c, t, bound, piece, lam, pieces, weights)
        if blocked is not None:
            drop = blocked
        elif c_new is None:
            return None
        elif lam_new.min() >= 0.0:
            return c_new
        else:
            drop = int(np.argmin(lam_new))
            c, t, lam = c_new, t_new, np.maximum(lam_new, 0.0)
        keep = np.arange(t.size) != drop
        t, bound, piece, lam = t[keep], bound[keep], piece[keep], lam[keep]
    return None


def _contact_points(c, dual, grid, owner, pieces):
    r"""Where the LP solution touches its bounds, from its multipliers.

    Candidates are the ends of each piece and the local minima of $p$ inside it.
    Each grid point's multiplier goes to the nearest candidate of its piece (a dip
    of $p$ between two grid points shares out the two points' multipliers); the
    candidates that collect a share of the total mass are the nodes, with that
    mass as $\lambda$ and, inside a piece, its centre of mass as position: the
    discrete rule then keeps the first moment of the LP's, and starts Newton's
    method closer than the minimum of $p$ would. This only proposes a starting
    point, so the local minima come from a fine grid (rigour is `exact_minimum`'s
    job, afterwards).

    **Returns:** `(t, bound, piece, lam)` arrays, or `None` when there are none.
    """
    minima_all = _local_minima(c)
    t, piece, interior = [], [], []
    for i, (a, b, _) in enumerate(pieces):
        # The ends of a very short piece are one node: two would make the system singular.
        ends = [0.5 * (a + b)] if b - a <= _SHORT else [a, b]
        minima = minima_all[(minima_all > a) & (minima_all < b)]
        t += ends + list(minima)
        piece += [i] * (len(ends) + minima.size)
        interior += [False] * len(ends) + [True] * minima.size
    t, piece, interior = np.array(t), np.array(piece), np.array(interior)
    mass, moment = np.zeros(t.size), np.zeros(t.size)
    for i in range(len(pieces)):
        mine = np.flatnonzero(piece == i)
        points = np.flatnonzero(owner == i)
        if points.size:
            nearest = mine[np.argmin(np.abs(grid[points, None] - t[None, mine]), axis=1)]
            np.add.at(mass, nearest, dual[points])
            np.add.at(moment, nearest, dual[points] * grid[points])
    active = mass > 1e-6 * mass.max() if mass.max() > 0.0 else np.zeros(t.size, bool)
    if not active.any():
        return None
    t = np.where(interior, moment / np.where(active, mass, 1.0), t)
    t, piece, lam = t[active], piece[active], mass[active]
    bound = np.array([pieces[i][2] for i in piece])
    # Interior nodes move with Newton's method; ends stay put and are coded -1 - piece.
    return t, bound, np.where(interior[active], piece, -1 - piece), lam


def _local_minima(c: np.ndarray) -> np.ndarray:
    """Interior local minima of p: a grid of 8(d+1) Chebyshev points, then Newton on p'."""
    n = 8 * c.size
    t = np.cos(np.pi * np.arange(n, -1, -1) / n)
    v = C.chebval(t, c)
    i = 1 + np.flatnonzero((v[1:-1] <= v[:-2]) & (v[1:-1] <= v[2:]))
    x, lo, hi = t[i], t[i - 1], t[i + 1]
    dc, ddc = C.chebder(c), C.chebder(c, 2)
    for _ in range(4):
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.clip(x - C.chebval(x, dc) / C.chebval(x, ddc), lo, hi)
        x = np.where(np.isfinite(x), x, t[i])
    return x


def _newton(c, t, bound, piece, lam, pieces, weights, iterations=30):
    r"""Newton's method on the KKT system of the semi-infinite LP; see the module docstring.

    Unknowns: $c$ ($d + 1$), $\lambda$ (one per node), and the positions of the
    interior nodes (`piece >= 0`; end nodes have `piece = -1 - index` and stay).
    Steps are full Newton steps, shortened only to keep interior nodes inside their
    pieces (the residual may grow for a step or two before it converges
    quadratically, so it is not used as a merit function). The rows $p'(t_j) = 0$
    are scaled by $1/d^2$ (Markov's bound on $|p'|$) to compare with the others.

    **Returns:** `(c, lam, t, blocked)`: the solution once the residual stops
    falling below $10^{-9}$ and `blocked = None`; or `c = None` when it fails, with
    `blocked` the node that ran into the end of its piece, if that was why.
    """
    n = c.size
    d = n - 1
    moving = np.flatnonzero(piece >= 0)
    m, k = t.size, moving.size
    lo = np.array([pieces[piece[j]][0] for j in moving])
    hi = np.array([pieces[piece[j]][1] for j in moving])
    c, lam, t = c.copy(), lam.copy(), t.copy()
    history = []
    for _ in range(iterations):
        V = _vander(t, d)
        dV = _vander(t[moving], d, 1)
        r = np.concatenate([V.T @ lam - weights, V @ c - bound, (dV @ c) / n**2])
        history.append(np.max(np.abs(r)))
        # Stop at rounding level: tiny, or no longer falling by much.
        if history[-1] <= 1e-15 * n or (history[-1] <= 1e-9 and len(history) > 1 and history[-1] > 0.5 * history[-2]):
            break
        if not np.isfinite(history[-1]) or history[-1] > 1e3 * max(history[0], 1.0):
            return None, None, None, None
        J = np.zeros((n + m + k, n + m + k))
        J[:n, n : n + m] = V.T
        J[:n, n + m :] = dV.T * lam[moving]
        J[n : n + m, :n] = V
        J[n + moving, n + m + np.arange(k)] = dV @ c
        J[n + m :, :n] = dV / n**2
        J[n + m + np.arange(k), n + m + np.arange(k)] = (_vander(t[moving], d, 2) @ c) / n**2
        try:
            step = np.linalg.solve(J, -r)
        except np.linalg.LinAlgError:
            return None, None, None, None
        if not np.all(np.isfinite(step)):
            return None, None, None, None
        dt = step[n + m :]
        # The largest fraction of the step that keeps every moving node inside its piece.
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(dt > 0, (hi - t[moving]) / dt, np.where(dt < 0, (lo - t[moving]) / dt, np.inf))
        alpha = min(1.0, 0.9 * float(np.min(room, initial=np.inf)))
        if alpha < 1e-3:
            return None, None, None, int(moving[np.argmin(room)])
        # Far from the solution a step may swap nodes; no node moves by more than a
        # third of the distance to its nearest neighbour.
        ordered = np.sort(t)
        gap = np.diff(ordered)
        near = np.minimum(np.concatenate([[np.inf], gap]), np.concatenate([gap, [np.inf]]))
        reach = near[np.searchsorted(ordered, t[moving])] / 3.0
        with np.errstate(divide="ignore", invalid="ignore"):
            alpha = min(alpha, float(np.min(np.where(dt != 0, reach / np.abs(dt), np.inf), initial=np.inf)))
        c = c + alpha * step[:n]
        lam = lam + alpha * step[n : n + m]
        t[moving] += alpha * dt
    if history[-1] > 1e-9:
        return None, None, None, None
    return c, lam, t, None


# --- "sos": the paper's SDP -------------------------------------------------------------


def _solve_sos(
    ge1: tuple[_Interval, ...], degree: int, solver: str, reference: np.ndarray | None = None
) -> tuple[np.ndarray, None, str]:
    c = cp.Variable(degree + 1)
    one = np.zeros(degree + 1)
    one[0] = 1.0
    constraints = _nonnegative(c, -1.0, 1.0, degree)
    for a, b in ge1:
        constraints += _nonnegative(c - one, a, b, degree)
    weights = integral_weights(degree) if reference is None else reference
    status = _run(cp.Problem(cp.Minimize(weights @ c), constraints), solver)
    return np.asarray(c.value, dtype=float), None, status


def _nonnegative(q: cp.Expression, a: float, b: float, degree: int) -> list[cp.Constraint]:
    r"""Constraints that make the degree-`degree` Chebyshev series `q` $\ge 0$ on $[a, b]$ (Markov–Lukács)."""
    if a == b:
        return [_vander(np.array([a]), degree)[0] @ q >= 0.0]
    # (t - a)(b - t) and the two linear factors, as Chebyshev series.
    if degree % 2 == 0:
        multipliers = [np.array([1.0]), -C.chebfromroots([a, b])]
        sizes = [degree // 2 + 1, degree // 2]
    else:
        multipliers = [C.chebfromroots([a]), -C.chebfromroots([b])]
        sizes = [(degree - 1) // 2 + 1] * 2
    expansion = 0
    constraints = []
    for g, size in zip(multipliers, sizes):
        gram = cp.Variable((size, size), PSD=True)
        expansion = expansion + _gram_map(tuple(g), size, degree) @ cp.vec(gram, order="F")
    constraints.append(q == expansion)
    return constraints


@functools.lru_cache(maxsize=32)
def _gram_map(g: tuple[float, ...], size: int, degree: int) -> np.ndarray:
    r"""The matrix taking $\mathrm{vec}(Q)$ (column-major) to the coefficients of $g \cdot v^T Q v$.

    $v = (T_0, \dots, T_{size-1})$; column $i + j\,size$ holds the Chebyshev
    coefficients of $g\, T_i T_j$, padded to degree `degree`.
    """
    out = np.zeros((degree + 1, size * size))
    unit = np.eye(size)
    for j in range(size):
        for i in range(size):
            coeffs = C.chebmul(g, C.chebmul(unit[i], unit[j]))
            out[: coeffs.size, i + j * size] = coeffs
    return out
