r"""The paper's baseline: the multivariate moment-SOS bounds of eq. (Ind) (Lasserre, Henrion).

Where the library maps $z = P(x, q)$ to one variable and solves a univariate
program once, eq. (Ind) looks for a polynomial $p(x, q)$ of total degree $d$ in all
$n$ variables with

$$\min \int_B p \quad \text{s.t.} \quad p \ge 1 \text{ on } K = \{l \le P \le u\} \cap B,
\qquad p \ge 0 \text{ on } B,$$

$B$ the box of the variables' supports. Then $E[p] \ge P(K)$, and the same
program for the complement $\bar K = B \setminus K$ gives $1 - E[\bar p] \le P(K)$.

**Formulation.** Each variable is mapped onto $[-1, 1]$ ($x = c + h t$) and every
polynomial is written in the tensor Chebyshev basis $T_\gamma(t) = \prod_i
T_{\gamma_i}(t_i)$, $|\gamma| \le d$, whose members are bounded by 1 on the box (the
monomial basis's Gram matrices are far worse conditioned). Non-negativity is
Putinar's certificate: with the box generators $b_i = 1 - t_i^2$ and the
constraint generators $g = (P - l)/s$, $(u - P)/s$ (only the sides that cut the box;
$s$ scales them to order one),

$$p = \sigma_0 + \sum_i b_i \sigma_i, \qquad
  p - 1 = \tau_0 + \sum_i b_i \tau_i + \sum_j g_j \tau_{n+j},$$

every $\sigma, \tau = v^T Q v$ a sum of squares with a PSD Gram matrix $Q$ over the
Chebyshev basis $v$ of degree $\lfloor (d - \deg b)/2 \rfloor$; products expand by
$T_a T_b = (T_{a+b} + T_{|a-b|})/2$ in each coordinate, so both identities are
linear equations on the Chebyshev coefficients. $\bar K$ is a union
($\{P \le l\} \cup \{P \ge u\}$ per constraint), and gets one $\tau$ identity per piece.

**Objective.** `"lebesgue"` is eq. (Ind) as printed: the integral over $B$ (we
normalise by the volume, which changes nothing). `"expectation"` minimises $E[p]$
under the variables' distribution instead (the bound itself; the two agree when
every variable is uniform, e.g. Example 2). Either way the *bound* is $E[p]$,
integrated exactly with each variable's Gauss rule.

**Verification.** The solver's answer is never trusted:

- $p \ge 0$ on $B$: the Bernstein enclosure (`momrisk_jax.enclosure`) of $p$
  converted to monomials on $[-1, 1]^n$, minus a bound on the conversion's rounding;
  and, independently, the Putinar identity below. The smaller violation counts.
- $p \ge 1$ on $K$: the identity evaluated with the solver's Gram matrices,
  $p - 1 - \tau_0 - \sum b_i \tau_i - \sum g_j \tau_{n+j} = r$. On $K$ every generator
  is in $[0, G_j]$ and $\tau_j(t) \ge \lambda_{\min}(Q_j) \lVert v(t) \rVert^2 \ge
  \min(0, \lambda_{\min}(Q_j))\, N_j$, so $p - 1 \ge -\lVert r \rVert_1 - \sum_j G_j N_j
  \max(0, -\lambda_{\min}(Q_j))$, minus rounding margins: a rigorous violation. A sampled
  minimum of $p - 1$ over points of $K$ is reported beside it (not used).
- The generators are built for $l - \eta$, $u + \eta$ ($\eta$ about $10^{-12}$ of the size
  of $P$), so that rounding in the change of variables cannot shrink the certified set
  below $K$.

The constant term is lifted by the larger violation, so the stored $p$ is feasible;
the lifts are reported. The only non-rigorous ingredient is the float64 evaluation of
the margins themselves (each a generous multiple of the rounding bound).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
import warnings

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from numpy.polynomial import chebyshev as C

from .._enclosure import _along, enclosure
from .._errors import MomriskError, SolverError
from .._moments import rule_for
from .._polynomial import Polynomial
from .._problem import Problem
from ._fit import check_solver

_EPS = np.finfo(np.float64).eps
OBJECTIVES = ("lebesgue", "expectation")
# faer's supernodal LDL: the KKT system holds a dense block of size m(m+1)/2 per Gram
# matrix, on which it is several times faster than the default QDLDL.
_CLARABEL = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "max_iter": 300, "direct_solve_method": "faer"}
_OPTIONS = {"CLARABEL": _CLARABEL}
# Relative widening of K's generators (see the module docstring).
_WIDEN = 1e-12


@dataclasses.dataclass(frozen=True)
class Indicator:
    """One verified indicator polynomial $p \\ge 1$ on a set, $\\ge 0$ on the box.

    **Fields:** `coeffs` (Chebyshev coefficients on $[-1, 1]^n$, rows of `exponents`,
    lift included), `expectation` ($E[p]$ with its rounding margin added), `lift`
    (added to the constant term), `box_violation` (rigorous, Bernstein and Putinar:
    the smaller), `set_violation` (rigorous, Putinar), `sampled_set_min` (sampled
    $\\min p - 1$ on the set before the lift; informational), `objective` (the
    solver's), `seconds` (build + solve wall time), `cpu_seconds` (the same in process CPU
    time, all threads: on a shared machine the steadier number), `solver_seconds` (the solver's own),
    `largest_gram` (the size of the largest Gram matrix).
    """

    coeffs: np.ndarray
    expectation: float
    lift: float
    box_violation: float
    set_violation: float
    sampled_set_min: float
    objective: float
    seconds: float
    cpu_seconds: float
    solver_seconds: float
    largest_gram: int


@dataclasses.dataclass(frozen=True)
class MultivariateBounds:
    """`lower <= P(unsafe) <= upper` from eq. (Ind) at one degree.

    **Fields:** `degree`, `objective` (`"lebesgue"` or `"expectation"`), `variables`
    (the order of the exponent columns), `box` (each variable's support),
    `exponents` (the Chebyshev multi-indices, $|\\gamma| \\le d$), `inside` ($p_K$,
    `upper = inside.expectation`), `outside` ($p_{\\bar K}$, `lower = 1 -
    outside.expectation`), `lower`, `upper`.
    """

    degree: int
    objective: str
    variables: tuple[str, ...]
    box: tuple[tuple[float, float], ...]
    exponents: np.ndarray
    inside: Indicator
    outside: Indicator

    @property
    def lower(self) -> float:
        return max(0.0, 1.0 - self.outside.expectation)

    @property
    def upper(self) -> float:
        return min(1.0, self.inside.expectation)


# --- Chebyshev tensor algebra on [-1, 1]^n ------------------------------------------


class _Basis:
    """The multi-indices of total degree <= d in n variables, and their positions."""

    def __init__(self, n: int, d: int):
        rows = [e for total in range(d + 1) for e in _compositions(total, n)]
        self.exps = np.array(rows, dtype=np.int64).reshape(-1, n)
        self.n, self.d = n, d
        # Dense lookup (d+1)^n -> row, -1 where the total degree exceeds d.
        self.lookup = np.full((d + 1,) * n, -1, dtype=np.int64)
        self.lookup[tuple(self.exps.T)] = np.arange(len(self.exps))

    def rows(self, exps: np.ndarray) -> np.ndarray:
        return self.lookup[tuple(exps.T)]

    def prefix(self, k: int) -> np.ndarray:
        """The multi-indices of total degree <= k (a prefix of `exps`)."""
        return self.exps[: math.comb(k + self.n, self.n)]


def _compositions(total: int, n: int):
    # Descending lexicographic, so the constant comes first and each degree is a block.
    if n == 1:
        yield (total,)
        return
    for first in range(total, -1, -1):
        for rest in _compositions(total - first, n - 1):
            yield (first, *rest)


def _product_terms(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expansion of $T_a T_b$ for rows of multi-indices: (indices (2^n, m, n), weight 2^-n)."""
    n = a.shape[1]
    s, d = a + b, np.abs(a - b)
    out = np.empty((2**n, *a.shape), dtype=np.int64)
    for k, mask in enumerate(itertools.product((False, True), repeat=n)):
        out[k] = np.where(np.array(mask), d, s)
    return out, 0.5**n


def _gram_map(basis: _Basis, k: int, target: _Basis) -> tuple[sp.csr_matrix, int]:
    """Sparse A with coefficients(v^T Q v) = A vec(Q), v the Chebyshev basis of degree <= k."""
    v = basis.prefix(k)
    m = len(v)
    ia, ib = np.divmod(np.arange(m * m), m)
    idx, w = _product_terms(v[ia], v[ib])
    rows = target.rows(idx.reshape(-1, basis.n))
    cols = np.tile(np.arange(m * m), idx.shape[0])
    a = sp.coo_matrix((np.full(rows.size, w), (rows, cols)), shape=(len(target.exps), m * m)).tocsr()
    return a, m


def _multiply_map(g: dict[tuple[int, ...], float], source: _Basis, target: _Basis) -> sp.csr_matrix:
    """Sparse M with coefficients(g s) = M coefficients(s), for s over `source`."""
    rows, cols, vals = [], [], []
    src = source.exps
    for gexp, gc in g.items():
        idx, w = _product_terms(src, np.broadcast_to(np.array(gexp), src.shape))
        rows.append(target.rows(idx.reshape(-1, source.n)))
        cols.append(np.tile(np.arange(len(src)), idx.shape[0]))
        vals.append(np.full(idx.shape[0] * len(src), gc * w))
    r, c, v = (np.concatenate(x) for x in (rows, cols, vals))
    if (r < 0).any():
        raise AssertionError("a product left the target basis")  # degrees are chosen so it cannot
    return sp.coo_matrix((v, (r, c)), shape=(len(target.exps), len(src))).tocsr()


def _to_chebyshev(poly: Polynomial, names: tuple[str, ...], center, half) -> dict[tuple[int, ...], float]:
    """Chebyshev tensor coefficients of `poly` after the substitution x_i = c_i + h_i t_i."""
    sub = Polynomial.constant(0.0)
    t = {v: Polynomial.constant(float(c)) + float(h) * Polynomial.variable(v) for v, c, h in zip(names, center, half)}
    for row, coeff in poly.to_dict().items():
        term = Polynomial.constant(coeff)
        for v, e in zip(poly.variables, row):
            term = term * t[v] ** int(e)
        sub = sub + term
    dense = np.zeros(tuple(sub.degree_in(v) + 1 for v in names))
    cols = [names.index(v) for v in sub.variables]
    for row, coeff in sub.to_dict().items():
        full = [0] * len(names)
        for j, e in zip(cols, row):
            full[j] = e
        dense[tuple(full)] += coeff
    for axis, size in enumerate(dense.shape):
        dense = _along(dense, _change_basis(size - 1, C.poly2cheb), axis)
    return {tuple(int(i) for i in ix): float(c) for ix, c in np.ndenumerate(dense) if c != 0.0}


def _change_basis(d: int, convert) -> np.ndarray:
    """The matrix of `convert` (poly2cheb or cheb2poly) on coefficient vectors of length d+1."""
    out = np.zeros((d + 1, d + 1))
    for k in range(d + 1):
        col = convert(np.eye(d + 1)[k])
        out[: len(col), k] = col
    return out


def _evaluate(coeffs: np.ndarray, exps: np.ndarray, t: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """$\\sum_\\gamma c_\\gamma T_\\gamma(t)$ at the rows of `t` (points in [-1, 1]^n)."""
    d = int(exps.max()) if exps.size else 0
    out = np.empty(len(t))
    for s in range(0, len(t), chunk):
        part = t[s : s + chunk]
        vals = np.ones((len(part), len(exps)))
        for i in range(exps.shape[1]):
            vals *= C.chebvander(part[:, i], d)[:, exps[:, i]]
        out[s : s + chunk] = vals @ coeffs
    return out


def _cheb_to_monomial(coeffs: np.ndarray, exps: np.ndarray, names: tuple[str, ...]) -> tuple[Polynomial, float]:
    """`p` in monomials of t, and a bound on the conversion's rounding over [-1, 1]^n."""
    d = int(exps.max())
    dense = np.zeros((d + 1,) * exps.shape[1])
    dense[tuple(exps.T)] = coeffs
    absdense = np.abs(dense)
    conv = _change_basis(d, C.cheb2poly)
    for axis in range(dense.ndim):
        dense, absdense = _along(dense, conv, axis), _along(absdense, np.abs(conv), axis)
    # Each pass adds at most (d + 2) eps relative to the absolute sums; |t^J| <= 1 on the box.
    margin = 2.0 * dense.ndim * (d + 2) * _EPS * float(absdense.sum())
    nz = np.argwhere(dense != 0.0)
    return Polynomial(names, nz, dense[tuple(nz.T)]), margin


# --- the SOS program ----------------------------------------------------------------


@dataclasses.dataclass
class _Setup:
    names: tuple[str, ...]
    center: np.ndarray
    half: np.ndarray
    basis: _Basis
    weights: dict[str, np.ndarray]  # objective weights per kind
    box_gens: list[dict]
    # Per side of a constraint that cuts the box: the generator of K and of the complement
    # piece, each (chebyshev coeffs, degree, max over the box); "lower"/"upper"; the constraint.
    sides: list[tuple[tuple, tuple, str, int]]
    problem: Problem


def _check(problem, degree, objective, solver) -> tuple[int, str, str]:
    if not isinstance(problem, Problem):
        raise MomriskError(f"problem must be a momrisk_jax.Problem (e.g. from load_problem), got {type(problem).__name__}")
    if problem.state is not None:
        raise MomriskError(
            "problem: the multivariate baseline takes a problem without a [state] table "
            "(it would have to be re-solved for every state); drop [state]"
        )
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or not 2 <= degree <= 40:
        raise MomriskError(f"degree must be an integer in [2, 40] (the SDP grows like C(d+n, n)^2), got {degree!r}")
    if objective not in OBJECTIVES:
        raise MomriskError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    return int(degree), objective, check_solver(solver)


def _univariate_moments(name: str, dist, center: float, half: float, d: int) -> np.ndarray:
    """$E[T_k(t)]$, $k = 0..d$, for $t = (x - c)/h$, exact by the distribution's Gauss rule."""
    x, w = rule_for(dist, d, name)
    t = np.clip((np.asarray(x) - center) / half, -1.0, 1.0)
    return np.asarray(w) @ C.chebvander(t, d)


def _setup(problem: Problem, d: int) -> _Setup:
    names = tuple(sorted({v for c in problem.constraints for v in c.polynomial.variables}))
    lows = np.array([problem.variables[v].low for v in names], dtype=np.float64)
    highs = np.array([problem.variables[v].high for v in names], dtype=np.float64)
    center, half = 0.5 * (lows + highs), 0.5 * (highs - lows)
    if not (half > 0).all():
        raise MomriskError("variables: the multivariate baseline needs every support to be an interval of positive length")
    basis = _Basis(len(names), d)
    moments = [_univariate_moments(v, problem.variables[v], c, h, d) for v, c, h in zip(names, center, half)]
    ks = np.arange(d + 1)
    lebesgue = np.where(ks % 2 == 0, 1.0 / (1.0 - np.where(ks % 2 == 0, ks, 0).astype(float) ** 2), 0.0)
    weights = {
        "expectation": np.prod([m[basis.exps[:, i]] for i, m in enumerate(moments)], axis=0),
        "lebesgue": np.prod([lebesgue[basis.exps[:, i]] for i in range(len(names))], axis=0),
    }
    box_gens = []
    for i in range(len(names)):
        e = [0] * len(names)
        e2 = list(e)
        e2[i] = 2
        box_gens.append({tuple(e): 0.5, tuple(e2): -0.5})  # 1 - t_i^2 = (T_0 - T_2)/2
    sides = []
    box = {v: (lo, hi) for v, lo, hi in zip(names, lows, highs)}
    for j, c in enumerate(problem.constraints):
        lo, hi = enclosure(c.polynomial, {v: box[v] for v in c.polynomial.variables})
        size = float(np.sum(np.abs(c.polynomial.coeffs))) + abs(c.lower) + abs(c.upper)
        eta = _WIDEN * size
        scale = max(hi - lo, 1e-300)
        cheb = _to_chebyshev(c.polynomial, names, center, half)
        deg = c.polynomial.degree
        zero = (0,) * len(names)

        def affine(sign, offset):  # (sign * P + offset) / scale, in Chebyshev coefficients
            g = {k: sign * v / scale for k, v in cheb.items()}
            g[zero] = g.get(zero, 0.0) + offset / scale
            return g

        # Each side that cuts the box: K's generator (P - l + eta >= 0) and the complement
        # piece's (l + eta - P >= 0), each with its maximum over the box.
        if lo < c.lower:
            inner = (affine(1.0, eta - c.lower), deg, (hi - c.lower + 2 * eta) / scale)
            outer = (affine(-1.0, c.lower + eta), deg, (c.lower - lo + 2 * eta) / scale)
            sides.append((inner, outer, "lower", j))
        if hi > c.upper:
            inner = (affine(-1.0, c.upper + eta), deg, (c.upper - lo + 2 * eta) / scale)
            outer = (affine(1.0, eta - c.upper), deg, (hi - c.upper + 2 * eta) / scale)
            sides.append((inner, outer, "upper", j))
    return _Setup(names, center, half, basis, weights, box_gens, sides, problem)


class _Identity:
    """One Putinar identity `p - b = sum_j g_j v_j^T Q_j v_j` (g_0 = 1), as cvxpy pieces."""

    def __init__(self, setup: _Setup, gens: list[tuple[dict, int, float]], b: float):
        d, basis = setup.basis.d, setup.basis
        self.b = b
        self.terms = []  # (A, M or None, Q, gmax, N)
        for g, deg, gmax in [({(0,) * basis.n: 1.0}, 0, 1.0), *gens]:
            k = (d - deg) // 2
            if k < 0:
                continue
            # g = 1: v^T Q v straight into p's basis; else into degree 2k, then times g.
            inner = basis if deg == 0 else _Basis(basis.n, 2 * k)
            a, m = _gram_map(basis, k, inner)
            mult = None if deg == 0 else _multiply_map(g, inner, basis)
            q = cp.Variable((m, m), PSD=True)
            self.terms.append((a, mult, q, gmax, m))

    def expression(self):
        parts = []
        for a, mult, q, _, _ in self.terms:
            s = a @ cp.vec(q, order="F")
            parts.append(s if mult is None else mult @ s)
        return cp.sum(parts) if len(parts) > 1 else parts[0]

    def violation(self, p: np.ndarray) -> float:
        """Rigorous bound on max(0, b - p) over the set, from the solved Gram matrices."""
        e0 = np.zeros_like(p)
        e0[0] = self.b
        total, absval, neg = p - e0, np.abs(p) + np.abs(e0), 0.0
        rows_max = 1
        for a, mult, q, gmax, m in self.terms:
            qv = 0.5 * (q.value + q.value.T)
            vec = qv.reshape(-1, order="F")
            s, sabs = a @ vec, abs(a) @ np.abs(vec)
            if mult is not None:
                s, sabs = mult @ s, abs(mult) @ sabs
                rows_max = max(rows_max, int(np.diff(mult.indptr).max()))
            rows_max = max(rows_max, int(np.diff(a.indptr).max()))
            total, absval = total - s, absval + sabs
            lam = float(np.linalg.eigvalsh(qv).min())
            lam -= 4.0 * m * _EPS * float(np.linalg.norm(qv))  # eigvalsh's backward error
            neg += gmax * m * max(0.0, -lam)
        residual = float(np.abs(total).sum()) + 4.0 * rows_max * len(self.terms) * _EPS * float(absval.sum())
        return residual + neg


def _solve(setup: _Setup, pieces: list[list[tuple[dict, int, float]]], objective: str, solver: str):
    """min objective(p) s.t. p >= 0 on B and p >= 1 on each piece; returns raw p and stats."""
    start, cpu = time.perf_counter(), time.process_time()
    box = [(g, 2, 1.0) for g in setup.box_gens]
    nonneg = _Identity(setup, box, 0.0)
    ones = [_Identity(setup, box + piece, 1.0) for piece in pieces]
    p = cp.Variable(len(setup.basis.exps))
    e0 = np.zeros(len(setup.basis.exps))
    e0[0] = 1.0
    cons = [p == nonneg.expression()] + [p - e0 == one.expression() for one in ones]
    prob = cp.Problem(cp.Minimize(setup.weights[objective] @ p), cons)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=solver, **_OPTIONS.get(solver, {}))
    except cp.error.SolverError as e:
        raise SolverError(f"the {solver} solve of the multivariate SOS program failed: {e}") from None
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise SolverError(f"the {solver} solve of the multivariate SOS program ended with status {prob.status!r}")
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    solver_seconds = float(prob.solver_stats.solve_time or float("nan"))
    grams = max(m for ident in [nonneg, *ones] for *_, m in ident.terms)
    return np.asarray(p.value, dtype=np.float64), nonneg, ones, float(prob.value), (seconds, cpu, solver_seconds), grams


def _in_piece(setup: _Setup, tests: list[tuple[str, int]], x: dict) -> np.ndarray:
    """Which sample points lie in the piece: `(kind, j)` is l_j <= P_j ("lower"), P_j <= u_j
    ("upper"), or their complements ("below", "above")."""
    keep = np.ones(len(next(iter(x.values()))), dtype=bool)
    for kind, j in tests:
        c = setup.problem.constraints[j]
        val = np.asarray(c.polynomial.evaluate({v: x[v] for v in c.polynomial.variables}))
        keep &= {"lower": val >= c.lower, "upper": val <= c.upper, "below": val <= c.lower, "above": val >= c.upper}[kind]
    return keep


_Piece = tuple[list[tuple[dict, int, float]], list[tuple[str, int]]]  # generators, membership tests


def _indicator(setup: _Setup, set_pieces: list[_Piece], objective: str, solver: str, samples: int, seed: int) -> Indicator:
    """Solve, verify, lift and integrate one indicator polynomial (>= 1 on the union of the pieces)."""
    basis = setup.basis
    n_coef = len(basis.exps)
    if not set_pieces:  # the set is empty: p = 0 is optimal
        return Indicator(np.zeros(n_coef), 0.0, 0.0, 0.0, 0.0, math.inf, 0.0, 0.0, 0.0, 0.0, 0)
    pieces = [gens for gens, _ in set_pieces]
    raw, nonneg, ones, objective_value, times, grams = _solve(setup, pieces, objective, solver)
    # p >= 0 on the box: Bernstein on the monomial form, or the Putinar identity.
    mono, conv_margin = _cheb_to_monomial(raw, basis.exps, setup.names)
    if mono.variables:
        enc_lo, _ = enclosure(mono, {v: (-1.0, 1.0) for v in mono.variables})
    else:
        enc_lo = float(mono.to_dict().get((), 0.0))
    bernstein = max(0.0, conv_margin - enc_lo)
    box_violation = min(bernstein, nonneg.violation(raw))
    set_violation = max(one.violation(raw) for one in ones)
    lift = max(box_violation, set_violation)
    coeffs = raw.copy()
    coeffs[0] += lift
    # A sampled check of p >= 1 on the set (before the lift), for the report only.
    rng = np.random.default_rng(seed)
    t = rng.uniform(-1.0, 1.0, size=(samples, basis.n))
    x = {v: setup.center[i] + setup.half[i] * t[:, i] for i, v in enumerate(setup.names)}
    vals = _evaluate(raw, basis.exps, t)
    sampled = math.inf
    for _, tests in set_pieces:
        keep = _in_piece(setup, tests, x)
        if keep.any():
            sampled = min(sampled, float(vals[keep].min() - 1.0))
    w = setup.weights["expectation"]
    expectation = float(w @ coeffs) + 8.0 * n_coef * _EPS * float(np.abs(w) @ np.abs(coeffs))
    return Indicator(coeffs, expectation, lift, box_violation, set_violation, sampled, objective_value, *times, grams)


def fit_multivariate(
    problem: Problem,
    degree: int,
    *,
    objective: str = "lebesgue",
    solver: str = "CLARABEL",
    samples: int = 20_000,
    seed: int = 0,
) -> MultivariateBounds:
    r"""Bounds on `problem`'s risk from eq. (Ind): two multivariate SOS programs, verified.

    **Arguments:**

    - `problem`: a `Problem` without a `[state]` table; every variable needs a
      support of positive length (its box side). Several constraints are allowed.
    - `degree`: the total degree $d$ of $p$, $2 \le d \le 40$ (in practice the SDP
      runs out of time or memory much earlier: $C(d + n, n)$ coefficients).
    - `objective`: `"lebesgue"` (eq. (Ind): $\int_B p$) or `"expectation"` ($E[p]$).
    - `solver`: a cvxpy solver that takes SDPs.
    - `samples`, `seed`: the sampled check of $p \ge 1$ on the sets (reported only).

    **Returns:** `MultivariateBounds` with `lower`, `upper` and both verified,
    lifted polynomials. Raises `MomriskError` for bad input, `SolverError` if a
    solve fails.
    """
    d, objective, solver = _check(problem, degree, objective, solver)
    setup = _setup(problem, d)
    # K is one piece cut out by all sides (none: K is the box); empty when a range misses [l, u].
    inside = [([inner for inner, _, _, _ in setup.sides], [(kind, j) for _, _, kind, j in setup.sides])]
    if not _nonempty(setup):
        inside = []
    outside = [([outer], [("below" if kind == "lower" else "above", j)]) for _, outer, kind, j in setup.sides]
    p_in = _indicator(setup, inside, objective, solver, samples, seed)
    p_out = _indicator(setup, outside, objective, solver, samples, seed + 1)
    return MultivariateBounds(
        degree=d,
        objective=objective,
        variables=setup.names,
        box=tuple((float(c - h), float(c + h)) for c, h in zip(setup.center, setup.half)),
        exponents=setup.basis.exps,
        inside=p_in,
        outside=p_out,
    )


def _nonempty(setup: _Setup) -> bool:
    """False when some constraint's range over the box misses [l, u] (then K is empty)."""
    box = {v: (c - h, c + h) for v, c, h in zip(setup.names, setup.center, setup.half)}
    for c in setup.problem.constraints:
        lo, hi = enclosure(c.polynomial, {v: box[v] for v in c.polynomial.variables})
        if hi < c.lower or lo > c.upper:
            return False
    return True
