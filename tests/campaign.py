r"""Validity campaign: certified bounds against independently computed truths.

Run it as ``python -m tests.campaign`` (``--help`` for the options). It draws
random problems from a seeded generator (case ``i`` of seed ``S`` uses
``numpy.random.default_rng([S, i])``, so ``--only i`` reproduces one case):

- polynomials of total degree 1-4 in 1-3 variables with random coefficients,
  built as `Polynomial` objects from exponent/coefficient arrays;
- every distribution kind: uniform, beta, truncated_normal, discrete (1-8
  atoms, a single point included) and moments (the exact raw moments of a
  Beta, which is then the truth's distribution);
- random intervals: narrow, wide, random, touching either end of the
  polynomial's rigorous enclosure, and a few covering or missing it;
- one or two constraints, ``scaling = "auto"``, degrees drawn from
  {10, 20, 40, 60, 100};
- a quarter of the cases (picked by their own generator, so the other cases
  draw what they always drew) from the classes of issue 11: truncated normals
  whose support starts 2.5-9 std (``far_tail``) or 9-40 std (``beyond_9_sigma``)
  out on either side; ``moments`` variables with 2k moments at degree 2k - 1 or
  2k - 2 (``moments_boundary``: the k-node rule's exactness boundary); discrete
  variables with K's ends at values the polynomial takes on atoms, often its
  extremes (``atoms_on_ends``); and ordinary cases with one end of each
  interval dropped (``one_sided``);
- state-dependent models ``x = s + w`` at random states and at workspace
  corners, and square-root-covariance beliefs ``x = s + L xi`` (with
  ``gaussian_tail`` the truth uses the *untruncated* standard normal xi).

The truth never goes through the library: the state and the mixing are
substituted into the polynomial here (``q(w) = P(s + L w)``), and then

- one continuous variable (after summing over the atoms of the discrete ones):
  exact. The real roots of ``q - l`` and ``q - u`` cut the support into pieces
  on which the constraints hold or fail throughout; their probabilities come
  from the CDF (``scipy.special``/``scipy.stats``; the truncated normal's is
  ``scipy.stats.truncnorm``, in log space, right however far out). Error ~1e-12.
- two continuous variables: the exact 1-D probability of the inner variable,
  integrated over the quantile ``u in (0, 1)`` of the outer one with
  ``scipy.integrate.quad_vec`` (absolute error estimate kept, at least 1e-9);
- three continuous variables: seeded Monte Carlo, 400,000 samples drawn by
  inverse-CDF sampling in numpy; the accepted range is the Wilson score
  interval at 5 standard errors.

Every 1-D and 2-D truth is also cross-checked against a small Monte Carlo run
(100,000 samples, 5 standard errors) to catch bugs in the truth itself.

Boundaries: the constraint ``l <= q <= u`` is closed, and which side of the
boundary a point falls on depends on rounding. The truth is therefore an
interval ``[T_strict, T_loose]``, the probabilities of ``l + delta <= q <= u - delta``
and ``l - delta <= q <= u + delta`` with ``delta = 1e-9 * size(q)`` (``size``
the sum of ``|coefficient| * max|x|^e`` over the box). A case is **invalid** when
``lower > T_loose + tol`` or ``upper < T_strict - tol``, or when a bound is not
finite, outside [0, 1], or ``lower > upper``.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import itertools
import json
import math
import os
import sys
import time
import warnings

import numpy as np
import scipy.integrate
import scipy.special
import scipy.stats

DEGREES = (10, 20, 40, 60, 100)
# Largest tensor rule the generator lets a case ask for (keeps one case ~1 s).
MAX_NODES = 1_500_000
MC_SAMPLES = 400_000
CHECK_SAMPLES = 100_000
Z = 5.0  # standard errors


# ---------------------------------------------------------------------------------
# Truth distributions, independent of momrisk_jax (scipy only).
# ---------------------------------------------------------------------------------


@dataclasses.dataclass
class TruthDist:
    kind: str  # uniform | beta | truncnorm | normal | discrete
    low: float
    high: float
    a: float = 0.0
    b: float = 0.0
    mean: float = 0.0
    std: float = 1.0
    values: np.ndarray | None = None
    weights: np.ndarray | None = None

    @property
    def discrete(self) -> bool:
        return self.kind == "discrete"

    @functools.cached_property
    def _tn(self):
        # Made once: a frozen scipy law costs ~30 µs to make (its docstring is formatted).
        return scipy.stats.truncnorm((self.low - self.mean) / self.std, (self.high - self.mean) / self.std,
                                     loc=self.mean, scale=self.std)

    def _tn_cdf(self, x: np.ndarray) -> np.ndarray:
        # In log space wherever the support lies in a tail (40 std out and more), where a
        # difference of CDFs underflows: agrees with scipy's truncnorm to 1e-12, at a tenth of
        # its cost a call (the nested quadratures make 1e5 calls).
        a, b = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
        z = (np.clip(x, self.low, self.high) - self.mean) / self.std
        with np.errstate(all="ignore"):
            if a > 0.0:  # right tail: survival functions
                la, lb, lz = scipy.special.log_ndtr(-a), scipy.special.log_ndtr(-b), scipy.special.log_ndtr(-z)
                out = np.expm1(lz - la) / np.expm1(lb - la)
            elif b < 0.0:  # left tail
                la, lb, lz = scipy.special.log_ndtr(a), scipy.special.log_ndtr(b), scipy.special.log_ndtr(z)
                out = np.exp(lz - lb) * np.expm1(la - lz) / np.expm1(la - lb)
            else:
                pa = scipy.special.ndtr(a)
                out = (scipy.special.ndtr(z) - pa) / (scipy.special.ndtr(b) - pa)
        return np.clip(out, 0.0, 1.0)

    def cdf(self, x):
        x = np.asarray(x, dtype=np.float64)
        if self.kind == "uniform":
            return np.clip((x - self.low) / (self.high - self.low), 0.0, 1.0)
        if self.kind == "beta":
            t = np.clip((x - self.low) / (self.high - self.low), 0.0, 1.0)
            return scipy.special.betainc(self.a, self.b, t)
        if self.kind == "truncnorm":
            return self._tn_cdf(x)
        if self.kind == "normal":
            return scipy.special.ndtr((x - self.mean) / self.std)
        raise AssertionError(self.kind)

    def ppf(self, u):
        u = np.asarray(u, dtype=np.float64)
        if self.kind == "uniform":
            return self.low + (self.high - self.low) * u
        if self.kind == "beta":
            return self.low + (self.high - self.low) * scipy.special.betaincinv(self.a, self.b, u)
        if self.kind == "truncnorm":
            return np.clip(self._tn.ppf(u), self.low, self.high)
        if self.kind == "normal":
            return self.mean + self.std * scipy.special.ndtri(u)
        raise AssertionError(self.kind)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.discrete:
            return rng.choice(self.values, size=n, p=self.weights)
        if self.kind == "beta":
            return self.low + (self.high - self.low) * rng.beta(self.a, self.b, n)
        # Inverse-CDF sampling from the open interval (0, 1), so ppf never sees 0 or 1.
        return self.ppf((rng.integers(0, 2**53, n) + 0.5) / 2**53)

    def box(self) -> tuple[float, float]:
        """Where almost all of the mass is (the support, or +-9 std for the normal)."""
        if self.kind == "normal":
            return self.mean - 9 * self.std, self.mean + 9 * self.std
        return self.low, self.high


# ---------------------------------------------------------------------------------
# Dense little polynomials for the truth: {exponent tuple over `names`: coefficient}.
# ---------------------------------------------------------------------------------


def _pmul(p: dict, q: dict) -> dict:
    out: dict = {}
    for ea, ca in p.items():
        for eb, cb in q.items():
            e = tuple(x + y for x, y in zip(ea, eb))
            out[e] = out.get(e, 0.0) + ca * cb
    return out


def _padd(p: dict, q: dict) -> dict:
    out = dict(p)
    for e, c in q.items():
        out[e] = out.get(e, 0.0) + c
    return out


def substitute(terms, names_in, affine, names_out) -> dict:
    """`P(x)` with `x_v = c_v + sum_b a_vb y_b`: `affine[v] = (c_v, {b: a_vb})`."""
    zero = (0,) * len(names_out)
    lin = {}
    for v in names_in:
        c, coefs = affine[v]
        poly = {zero: c} if c != 0.0 else {}
        for b, a in coefs.items():
            e = [0] * len(names_out)
            e[names_out.index(b)] = 1
            poly = _padd(poly, {tuple(e): a})
        lin[v] = poly
    out: dict = {}
    for coef, exps in terms:
        term = {zero: coef}
        for v, e in exps.items():
            for _ in range(e):
                term = _pmul(term, lin[v])
        out = _padd(out, term)
    return {e: c for e, c in out.items() if c != 0.0}


def evaluate(poly: dict, points) -> np.ndarray:
    powers: dict = {}
    total = 0.0
    for e, c in poly.items():
        term = c
        for i, k in enumerate(e):
            if k:
                if (i, k) not in powers:
                    powers[i, k] = points[i] ** k
                term = term * powers[i, k]
        total = total + term
    return total


def restrict(poly: dict, free: int, fixed: dict[int, float]) -> np.ndarray:
    """Ascending coefficients of `poly` in variable `free`, the others fixed."""
    degree = max((e[free] for e in poly), default=0)
    out = np.zeros(degree + 1)
    for e, c in poly.items():
        term = c
        for i, k in enumerate(e):
            if i != free and k:
                term *= fixed[i] ** k
        out[e[free]] += term
    return out


def size(poly: dict, boxes: list[tuple[float, float]]) -> float:
    m = [max(abs(a), abs(b)) for a, b in boxes]
    return float(sum(abs(c) * math.prod(m[i] ** k for i, k in enumerate(e)) for e, c in poly.items()))


def _horner(c: np.ndarray, x):
    out = np.full(np.shape(x), c[-1], dtype=np.float64)
    for a in c[-2::-1]:
        out = out * x + a
    return out


def _cuts(c: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Real parts of the (nearly) real roots of `c - level` for each level.

    Nearly-real roots are kept too: a spurious cut point costs nothing (each piece is
    tested at its midpoint), a missed one would. Roots come from the eigenvalues of
    the companion matrices, polished by two Newton steps on the polynomial itself.
    """
    nz = np.flatnonzero(c != 0.0)
    levels = np.asarray(levels, dtype=np.float64)
    levels = levels[np.isfinite(levels)][:, None]  # an unbounded end (one-sided set) cuts nowhere
    if nz.size == 0 or nz[-1] == 0 or levels.size == 0:
        return np.empty(0)
    n = int(nz[-1])
    c = c[: n + 1]
    if n == 1:
        r = ((levels - c[0]) / c[1]).astype(complex)
    else:
        comp = np.zeros((levels.shape[0], n, n))
        comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
        comp[:, :, -1] = -c[:n] / c[n]
        comp[:, 0, -1] = -(c[0] - levels[:, 0]) / c[n]
        r = np.linalg.eigvals(comp)
    keep = np.abs(r.imag) <= 1e-6 * np.maximum(1.0, np.abs(r))
    x = np.where(keep, r.real, np.nan)
    dc = c[1:] * np.arange(1, n + 1)
    with np.errstate(all="ignore"):
        for _ in range(2):
            f = _horner(c, x) - levels
            g = _horner(dc, x)
            y = x - f / g
            better = np.abs(_horner(c, y) - levels) < np.abs(f)
            x = np.where(better, y, x)
    x = x[np.isfinite(x)]
    return x


def _holds(cons, x, slack_sign: float) -> np.ndarray:
    ok = np.ones(np.shape(x), dtype=bool)
    for c, lo, hi, delta in cons:
        v = _horner(c, x)
        ok &= (v >= lo - slack_sign * delta) & (v <= hi + slack_sign * delta)
    return ok


def prob_1d(cons, dist: TruthDist) -> np.ndarray:
    """`[P_strict, P_loose]` for constraints `(coeffs, l, u, delta)` in one variable."""
    if dist.discrete:
        return np.array([dist.weights @ _holds(cons, dist.values, s) for s in (-1.0, 1.0)])
    cuts = [_cuts(c, [lo - delta, lo + delta, hi - delta, hi + delta]) for c, lo, hi, delta in cons]
    a, b = dist.low, dist.high
    cuts = np.concatenate(cuts) if cuts else np.empty(0)
    cuts = cuts[(cuts > a) & (cuts < b)]
    pts = np.unique(np.concatenate([[a, b], cuts]))
    left, right = pts[:-1], pts[1:]
    with np.errstate(invalid="ignore"):
        mid = np.where(
            np.isinf(left), right - 1.0, np.where(np.isinf(right), left + 1.0, 0.5 * (left + right))
        )
    if np.isinf(left[0]) and np.isinf(right[0]):
        mid[0] = 0.0
    mass = np.diff(dist.cdf(pts))
    return np.array([mass @ _holds(cons, mid, s) for s in (-1.0, 1.0)])


def _conditioned(polys, free, fixed):
    return [(restrict(p, free, fixed), lo, hi, d) for p, lo, hi, d in polys]


def truth(polys, dists: list[TruthDist], seed: int) -> dict:
    """The truth interval for constraints `(poly dict, l, u, delta)` over independent `dists`."""
    n = len(dists)
    cont = [i for i in range(n) if not dists[i].discrete]
    disc = [i for i in range(n) if dists[i].discrete]
    atoms = list(itertools.product(*[range(dists[i].values.size) for i in disc]))
    if len(cont) <= 1 or (len(cont) == 2 and len(atoms) <= 8):
        total, err = np.zeros(2), 0.0
        for combo in atoms:
            fixed = {i: dists[i].values[k] for i, k in zip(disc, combo)}
            w = math.prod(dists[i].weights[k] for i, k in zip(disc, combo))
            if not cont:
                ok = [all(lo - s * d <= evaluate(p, [fixed[j] for j in range(n)]) <= hi + s * d for p, lo, hi, d in polys)
                      for s in (-1.0, 1.0)]
                total += w * np.array(ok, dtype=float)
            elif len(cont) == 1:
                total += w * prob_1d(_conditioned(polys, cont[0], fixed), dists[cont[0]])
            else:
                val, e = _integrate_2d(polys, dists, cont, fixed)
                total += w * val
                err += w * e
        method = "exact" if len(cont) <= 1 else "quadrature"
        tol = 1e-9 if method == "exact" else max(1e-9, 10.0 * err)
        return {"method": method, "strict": float(total[0]), "loose": float(total[1]), "tol": tol}
    est = monte_carlo(polys, dists, MC_SAMPLES, seed)
    return {"method": "monte_carlo", **est}


def _depends(poly: dict, i: int) -> bool:
    return any(e[i] for e, c in poly.items() if c != 0.0)


def _tangencies(p, outer, inner, fixed, level, xa, xb) -> np.ndarray:
    """Outer values where `p - level` has a multiple root in the inner variable (candidates)."""
    deg_y = max(e[inner] for e in p)
    if deg_y < 2 or not math.isfinite(level):
        return np.empty(0)

    def resultant(t):
        out = []
        for x in 0.5 * (xa + xb) + 0.5 * (xb - xa) * np.atleast_1d(t):
            f = restrict(p, inner, {**fixed, outer: x})
            f[0] -= level
            g = f[1:] * np.arange(1, f.size)
            m, k = f.size - 1, g.size - 1
            syl = np.zeros((m + k, m + k))
            for i in range(k):
                syl[i, i : i + m + 1] = f[::-1]
            for i in range(m):
                syl[k + i, i : i + k + 1] = g[::-1]
            out.append(np.linalg.det(syl))
        return np.array(out)

    coef = np.polynomial.chebyshev.chebinterpolate(resultant, 48)
    if not np.any(coef):
        return np.empty(0)
    r = np.polynomial.chebyshev.chebroots(np.trim_zeros(coef, "b"))
    r = r.real[np.abs(r.imag) <= 1e-3]
    r = r[np.abs(r) <= 1.0]
    return 0.5 * (xa + xb) + 0.5 * (xb - xa) * r


def _integrate_2d(polys, dists, cont, fixed):
    """Exact in the inner variable, adaptive quadrature over the outer one's quantile."""
    # A constraint in the outer variable alone would make the integrand vanish outside
    # windows quad could step over: prefer the inner variable to carry such constraints,
    # and give quad the (exact) window ends of the rest.
    def outer_only(outer, inner):
        return [p for p in polys if _depends(p[0], outer) and not _depends(p[0], inner)]

    outer, inner = min((cont, cont[::-1]), key=lambda oi: len(outer_only(*oi)))
    od = dists[outer]
    cuts = []
    for p, lo, hi, delta in outer_only(outer, inner):
        cuts.append(_cuts(restrict(p, outer, fixed), [lo - delta, lo + delta, hi - delta, hi + delta]))
    # Where the inner set {y : constraints hold} appears, vanishes or changes shape:
    # a constraint's level is reached at an end of the inner support (exact roots in
    # the outer variable), or tangentially inside (roots of the resultant in y of
    # p - level and dp/dy, interpolated in the outer variable).
    ya, yb = dists[inner].box()
    xa, xb = od.box()
    for p, lo, hi, delta in polys:
        if not _depends(p, inner):
            continue
        levels = [lo - delta, lo + delta, hi - delta, hi + delta]
        for y in (ya, yb):
            cuts.append(_cuts(restrict(p, outer, {**fixed, inner: y}), levels))
        for level in levels:
            cuts.append(_tangencies(p, outer, inner, fixed, level, xa, xb))
    cuts = np.concatenate(cuts) if cuts else np.empty(0)
    a, b = od.low, od.high
    us = od.cdf(cuts[(cuts > a) & (cuts < b)]) if cuts.size else np.empty(0)
    points = np.unique(np.concatenate([np.linspace(0.0, 1.0, 9)[1:-1], us[(us > 0) & (us < 1)]]))
    points = points[(points > 0.0) & (points < 1.0)]

    def f(u):
        # Keep off the ends, where the normal's quantile is infinite (measure zero).
        x = float(od.ppf(min(max(u, 1e-300), 1.0 - 2.0**-53)))
        return prob_1d(_conditioned(polys, inner, {**fixed, outer: x}), dists[inner])

    return scipy.integrate.quad_vec(f, 0.0, 1.0, epsabs=1e-9, epsrel=0.0, limit=4000, points=points)


def _wilson(k: int, n: int, z: float = Z) -> tuple[float, float]:
    if k == 0:
        return 0.0, min(1.0, z * z / (n + z * z))
    if k == n:
        return max(0.0, n / (n + z * z)), 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def monte_carlo(polys, dists, samples: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    x = [d.sample(rng, samples) for d in dists]
    ok = {}
    for s in (-1.0, 1.0):
        hit = np.ones(samples, dtype=bool)
        for p, lo, hi, d in polys:
            v = evaluate(p, x)
            hit &= (v >= lo - s * d) & (v <= hi + s * d)
        ok[s] = int(hit.sum())
    lo_strict, _ = _wilson(ok[-1.0], samples)
    _, hi_loose = _wilson(ok[1.0], samples)
    # strict/loose with the MC error folded in; tol is only for rounding.
    return {"strict": lo_strict, "loose": hi_loose, "tol": 1e-12, "estimate": ok[1.0] / samples, "samples": samples}


# ---------------------------------------------------------------------------------
# Random problems.
# ---------------------------------------------------------------------------------


@dataclasses.dataclass
class Case:
    seed: int
    index: int
    names: list[str]  # the polynomial's variables
    kinds: dict[str, str]
    library: dict  # name -> (constructor name, kwargs) for momrisk_jax._distributions
    truth_dists: dict[str, TruthDist]  # of the noise / xi (the library's variables)
    constraints: list  # (terms [(coef, {var: e})], lower, upper)
    degree: int
    state_vars: list[str]
    workspace: tuple[np.ndarray, np.ndarray] | None
    states: list[np.ndarray]
    sqrt_cov_bound: np.ndarray | None = None
    sqrt_covs: list[np.ndarray] | None = None
    gaussian_tail: bool = False
    interval_kinds: list[str] = dataclasses.field(default_factory=list)
    special: str | None = None  # the issue-11 class (SPECIAL_CLASSES), None for an ordinary case

    def describe(self) -> str:
        cons = "; ".join(f"{_fmt(t)} in [{lo:.6g}, {hi:.6g}]" for t, lo, hi in self.constraints)
        extra = f", state {self.state_vars}" if self.state_vars else ""
        if self.sqrt_cov_bound is not None:
            extra += f", sqrt_cov{' +gaussian_tail' if self.gaussian_tail else ''}"
        tag = f" <{self.special}>" if self.special else ""
        return f"[{self.seed}:{self.index}]{tag} d={self.degree} {self.library} {cons}{extra}"


def _fmt(terms) -> str:
    return " + ".join(f"{c:.4g}*" + "*".join(f"{v}^{e}" for v, e in sorted(m.items())) for c, m in terms)


def _draw_distribution(rng, kind, allow_tail=False):
    low = float(rng.uniform(-2.0, 1.0))
    high = low + float(np.exp(rng.uniform(np.log(0.1), np.log(3.0))))
    if kind == "uniform":
        return ("uniform", dict(low=low, high=high)), TruthDist("uniform", low, high)
    if kind in ("beta", "moments"):
        a, b = (float(np.exp(rng.uniform(np.log(0.5), np.log(6.0)))) for _ in range(2))
        t = TruthDist("beta", low, high, a=a, b=b)
        if kind == "beta":
            return ("beta", dict(a=a, b=b, low=low, high=high)), t
        # Raw moments of Beta(a, b) on [low, high]; low = 0 keeps them exact to rounding.
        t.low, t.high = 0.0, high - low
        k = np.arange(13)
        m01 = np.concatenate([[1.0], np.cumprod((a + k[:-1]) / (a + b + k[:-1]))])
        m = m01 * t.high ** k
        return ("moments", dict(moments=m.tolist(), low=0.0, high=t.high)), t
    if kind == "truncated_normal":
        std = float((high - low) * np.exp(rng.uniform(np.log(0.05), np.log(2.0))))
        mean = float(rng.uniform(low - std, high + std))
        return ("truncated_normal", dict(mean=mean, std=std, low=low, high=high)), TruthDist(
            "truncnorm", low, high, mean=mean, std=std
        )
    if kind == "discrete":
        k = int(rng.choice([1, 2, 3, 5, 8]))
        values = np.sort(rng.uniform(low, high, k))
        weights = rng.dirichlet(np.ones(k))
        return ("discrete", dict(values=values.tolist(), weights=weights.tolist())), TruthDist(
            "discrete", float(values[0]), float(values[-1]), values=values, weights=weights
        )
    raise AssertionError(kind)


def _draw_terms(rng, names, degree, linear_in=()):
    """Random terms of total degree <= `degree` (one of exactly `degree`), using every name."""
    monos = [
        e for e in itertools.product(range(degree + 1), repeat=len(names))
        if 0 < sum(e) <= degree and all(e[i] <= 1 for i, v in enumerate(names) if v in linear_in)
    ]
    top = [e for e in monos if sum(e) == max(sum(m) for m in monos)]
    chosen = {top[rng.integers(len(top))]}
    for e in monos:
        if rng.random() < 0.4:
            chosen.add(e)
    for i in range(len(names)):  # make sure every variable occurs
        if not any(e[i] for e in chosen):
            e = [0] * len(names)
            e[i] = 1
            chosen.add(tuple(e))
    terms = []
    scale = float(np.exp(rng.uniform(np.log(0.1), np.log(10.0))))
    for e in sorted(chosen):
        terms.append((float(scale * rng.normal()), {v: k for v, k in zip(names, e) if k}))
    if rng.random() < 0.5:
        terms.append((float(scale * rng.normal()), {}))
    return terms


def _tensor_size(cons, names, degree, linear):
    # Nodes of the tensor rule the library needs (joint over all constraints).
    size = 1
    for v in names:
        k = sum(max((m.get(v, 0) for _, m in t), default=0) for t, *_ in cons)
        size *= k * degree // 2 + 1
    return size


def draw_case(seed: int, index: int, degrees=DEGREES, special: bool = True) -> Case:
    cls = special_class(seed, index) if special else None
    if cls is not None:
        return _draw_special(seed, index, cls, degrees)
    rng = np.random.default_rng([seed, index])
    n = int(rng.integers(1, 4))
    names = [f"x{i + 1}" for i in range(n)]
    kinds = {}
    for v in names:
        kinds[v] = str(rng.choice(["uniform", "beta", "truncated_normal", "discrete", "moments"],
                                  p=[0.25, 0.25, 0.25, 0.18, 0.07]))
    library, truth_dists = {}, {}
    for v in names:
        library[v], truth_dists[v] = _draw_distribution(rng, kinds[v])
    # A `moments` variable carries 13 moments: its rule is exact up to degree 11, and
    # the input is well-conditioned only that far (see the report), so it occurs
    # linearly and the degree is 10.
    linear = tuple(v for v in names if kinds[v] == "moments")
    degree = 10 if linear else int(rng.choice(degrees))
    pdeg = int(rng.integers(1, 5))
    n_cons = 1 if rng.random() < 0.6 else 2

    # State: plain x = s + w, or a belief x = s + L xi (optionally Gaussian).
    state_vars, workspace, states = [], None, []
    sqrt_cov_bound = sqrt_covs = None
    gaussian_tail = False
    mode = rng.choice(["static", "state", "belief"], p=[0.6, 0.28, 0.12])
    if mode != "static":
        cand = [v for v in names if kinds[v] != "moments"] if mode == "belief" else names
        if cand:
            k = int(rng.integers(1, len(cand) + 1))
            state_vars = sorted(rng.choice(cand, size=k, replace=False).tolist())
    if state_vars:
        lo = rng.uniform(-1.0, 0.5, len(state_vars))
        hi = lo + np.where(rng.random(len(state_vars)) < 0.1, 0.0, rng.uniform(0.0, 1.5, len(state_vars)))
        workspace = (lo, hi)
        if mode == "belief":
            gaussian_tail = bool(rng.random() < 0.5)
            for v in state_vars:
                if gaussian_tail or rng.random() < 0.5:
                    kk = float(rng.choice([2.0, 3.0, 4.0]))
                    library[v] = ("truncated_normal", dict(mean=0.0, std=1.0, low=-kk, high=kk))
                    truth_dists[v] = TruthDist("truncnorm", -kk, kk, mean=0.0, std=1.0)
                    kinds[v] = "truncated_normal"
            m = len(state_vars)
            sqrt_cov_bound = np.abs(rng.uniform(0.02, 0.3, (m, m))) * (
                (rng.random((m, m)) < 0.6) | np.eye(m, dtype=bool)
            )
            sqrt_covs = [rng.uniform(-1.0, 1.0, (m, m)) * sqrt_cov_bound for _ in range(2)]
            if gaussian_tail:
                for v in state_vars:
                    truth_dists[v] = TruthDist("normal", -math.inf, math.inf, mean=0.0, std=1.0)
        for _ in range(2):
            if rng.random() < 0.3:  # a corner of the workspace
                states.append(np.where(rng.random(len(state_vars)) < 0.5, lo, hi))
            else:
                states.append(rng.uniform(lo, hi))
    if sqrt_covs is not None:
        states = states[: len(sqrt_covs)]

    constraints = []
    for j in range(n_cons):
        # A moments variable's 13 moments cover degree 10 in it: only one constraint may use it.
        pool = names if j == 0 else [v for v in names if v not in linear]
        if not pool:
            break
        sub = pool if j == 0 else sorted(rng.choice(pool, size=int(rng.integers(1, len(pool) + 1)), replace=False).tolist())
        constraints.append([_draw_terms(rng, sub, pdeg, linear), None, None])
    # Keep the case affordable: lower the degree until the tensor rule fits.
    while degree > 10 and _tensor_size(constraints, names, degree, linear) > MAX_NODES:
        degree = max(d for d in degrees if d < degree) if any(d < degree for d in degrees) else 10

    # Intervals: placed by the range of the polynomial over everything it can see.
    case = Case(seed, index, names, kinds, library, truth_dists, constraints, degree, state_vars,
                workspace, states, sqrt_cov_bound, sqrt_covs, gaussian_tail)
    _place_intervals(case, rng, lambda terms: _sample_values(case, terms, rng))
    return case


def _place_intervals(case: Case, rng, values_of) -> None:
    """Give each constraint `[terms, None, None]` of `case` an interval near its mass.

    `values_of(terms)` draws values of the polynomial where the mass is.
    """
    boxes = _library_box(case)
    for c in case.constraints:
        lo_e, hi_e = _enclosure_of(c[0], boxes)
        cz, hz = 0.5 * (lo_e + hi_e), 0.5 * (hi_e - lo_e)
        # Where the mass is, in the scaled coordinate z = (P - c) / h.
        zs = np.clip((values_of(c[0]) - cz) / hz, -1.0, 1.0)
        kind = str(rng.choice(["narrow", "wide", "random", "touch_low", "touch_high", "trivial"],
                              p=[0.2, 0.22, 0.24, 0.15, 0.15, 0.04]))
        if kind == "trivial":  # covers or misses the enclosure: no certificate
            lo, hi = (lo_e - hz, hi_e + hz) if rng.random() < 0.5 else (hi_e + 0.1 * hz, hi_e + hz)
        else:
            if case.degree in POOLED:
                zl, zu = _pooled(case.seed, case.degree, kind, float(rng.choice(zs)), rng)
            else:
                zl, zu = _random_interval(kind, float(rng.choice(zs)), rng)
            lo, hi = _unscale(zl, lo_e, hi_e, rng), _unscale(zu, lo_e, hi_e, rng)
        c[1], c[2] = float(lo), float(hi)
        case.interval_kinds.append(kind)
    case.constraints = [tuple(c) for c in case.constraints]


# ---------------------------------------------------------------------------------
# Classes aimed at issue 11: far tails, moments at the exactness boundary, atoms on
# the ends of K, one-sided sets. A separate generator picks them, so every other
# case index draws exactly the problem it drew before.
# ---------------------------------------------------------------------------------

SPECIAL_CLASSES = ("far_tail", "beyond_9_sigma", "moments_boundary", "atoms_on_ends", "one_sided")
SPECIAL_SHARE = 0.25


def special_class(seed: int, index: int) -> str | None:
    """The issue-11 class of case `index`, or None for an ordinary case."""
    rng = np.random.default_rng([seed, index, 11])
    return str(rng.choice(SPECIAL_CLASSES)) if rng.random() < SPECIAL_SHARE else None


def _tail_normal(rng, beyond: float, within: float):
    """A truncated normal whose support starts `beyond`..`within` std out, on a random side."""
    a = float(rng.uniform(beyond, within))
    width = float(np.exp(rng.uniform(np.log(0.3 / a), np.log(4.0))))  # in std; the mass is ~1/a wide
    mean, std = float(rng.uniform(-1.0, 1.0)), float(np.exp(rng.uniform(np.log(0.1), np.log(2.0))))
    side = 1.0 if rng.random() < 0.5 else -1.0
    low, high = sorted((mean + side * a * std, mean + side * (a + width) * std))
    return ("truncated_normal", dict(mean=mean, std=std, low=low, high=high)), TruthDist(
        "truncnorm", low, high, mean=mean, std=std)


def _draw_special(seed: int, index: int, cls: str, degrees) -> Case:
    rng = np.random.default_rng([seed, index, 12])
    if cls == "one_sided":
        # An ordinary case with one end of each interval dropped (unbounded).
        case = draw_case(seed, index, degrees, special=False)
        ends = []
        for terms, lo, hi in case.constraints:
            ends.append((terms, -math.inf, hi) if rng.random() < 0.5 else (terms, lo, math.inf))
        case.constraints = ends
        case.interval_kinds = [k + "/one_sided" for k in case.interval_kinds]
        case.special = cls
        return case
    cheap = [d for d in degrees if d <= 40] or [min(degrees)]
    degree = int(rng.choice(cheap))
    names = ["x1"] if rng.random() < 0.6 else ["x1", "x2"]
    library, truth_dists, kinds = {}, {}, {}
    linear = ()
    if cls in ("far_tail", "beyond_9_sigma"):
        library["x1"], truth_dists["x1"] = _tail_normal(rng, *((2.5, 9.0) if cls == "far_tail" else (9.0, 40.0)))
        pdeg = int(rng.integers(1, 4))
    elif cls == "moments_boundary":
        # 2k moments make a k-node rule, exact to degree 2k - 1: use degree 2k - 1 or 2k - 2.
        count = int(rng.choice([6, 8, 10, 12]))
        degree = count - int(rng.choice([1, 2]))
        a, b = (float(np.exp(rng.uniform(np.log(0.5), np.log(6.0)))) for _ in range(2))
        high = float(np.exp(rng.uniform(np.log(0.1), np.log(3.0))))
        k = np.arange(count)
        m = np.concatenate([[1.0], np.cumprod((a + k[:-1]) / (a + b + k[:-1]))]) * high**k
        library["x1"] = ("moments", dict(moments=m.tolist(), low=0.0, high=high))
        truth_dists["x1"] = TruthDist("beta", 0.0, high, a=a, b=b)
        linear, pdeg = ("x1",), 1
    else:  # atoms_on_ends
        library["x1"], truth_dists["x1"] = _draw_distribution(rng, "discrete")
        pdeg = int(rng.integers(1, 4))
    kinds["x1"] = library["x1"][0]
    if len(names) == 2:
        other = "discrete" if cls == "atoms_on_ends" else str(rng.choice(["uniform", "beta", "discrete"]))
        library["x2"], truth_dists["x2"] = _draw_distribution(rng, other)
        kinds["x2"] = other
    constraints = [[_draw_terms(rng, names, pdeg, linear), None, None]]
    case = Case(seed, index, names, kinds, library, truth_dists, constraints, degree, [], None, [], special=cls)
    dists = [truth_dists[v] for v in names]

    def values_of(terms):
        # Where the mass is: far-tail mass sits in a sliver of the support box.
        poly = substitute(terms, names, {v: (0.0, {v: 1.0}) for v in names}, names)
        return np.asarray(evaluate(poly, [d.sample(rng, 2000) for d in dists]) + np.zeros(2000))

    if cls != "atoms_on_ends":
        _place_intervals(case, rng, values_of)
        return case
    # K's ends at values the polynomial takes on atoms: often its extremes (all atoms in K).
    poly = substitute(constraints[0][0], names, {v: (0.0, {v: 1.0}) for v in names}, names)
    grid = np.meshgrid(*[d.values for d in dists], indexing="ij")
    vals = np.unique(np.asarray(evaluate(poly, [g.ravel() for g in grid]) + np.zeros(grid[0].size)))
    i = 0 if rng.random() < 0.6 else int(rng.integers(vals.size))
    j = vals.size - 1 if rng.random() < 0.6 else int(rng.integers(i, vals.size))
    case.constraints = [(constraints[0][0], float(vals[i]), float(vals[j]))]
    case.interval_kinds = ["atom_ends"]
    return case


# Degrees whose certificate solves are slow (seconds each) draw their scaled
# intervals from a fixed random pool per campaign seed, so the cache serves most
# cases; the intervals in the problem's own coordinates stay random.
POOLED = (60, 100)
POOL_SIZE = 8  # per interval kind and degree


def _random_interval(kind: str, z: float, rng) -> tuple[float, float]:
    """A scaled interval [zl, zu] in [-1, 1] of the given kind, near the point z."""
    if kind == "narrow":
        w = 10 ** rng.uniform(-4.0, -1.5)
        zl = min(max(z - w * rng.uniform(), -1.0), 1.0 - w)
        return zl, zl + w
    if kind == "wide":
        w = rng.uniform(0.6, 1.8)
        zl = min(max(z - w * rng.uniform(), -1.0), 1.0 - w)
        return zl, zl + w
    if kind == "random":
        zl, zu = np.sort(rng.uniform(-1.0, 1.0, 2))
        return float(zl), float(zu)
    if kind == "touch_low":  # at the enclosure's lower end (or beyond it: clipped to -1)
        return -1.0, float(rng.uniform(-1.0, 1.0))
    if kind == "touch_high":
        return float(rng.uniform(-1.0, 1.0)), 1.0
    raise AssertionError(kind)


def _pooled(seed: int, degree: int, kind: str, z: float, rng) -> tuple[float, float]:
    pool_rng = np.random.default_rng([seed, degree, ["narrow", "wide", "random", "touch_low", "touch_high"].index(kind)])
    pool = [_random_interval(kind, float(pool_rng.uniform(-1.0, 1.0)), pool_rng) for _ in range(POOL_SIZE)]
    # The pooled interval nearest to the mass point z (any one for 'random').
    if kind == "random":
        return pool[int(rng.integers(POOL_SIZE))]
    dist = [0.0 if a <= z <= b else min(abs(z - a), abs(z - b)) for a, b in pool]
    return pool[int(np.argmin(dist))]


def _unscale(z: float, lo_e: float, hi_e: float, rng) -> float:
    """A bound in the problem's coordinates that the library maps back to exactly z.

    The library's map is z = (x - c) / h, clipped to [-1, 1], with c and h from the
    enclosure; an end at -1 or 1 is put beyond the enclosure by a random amount.
    """
    c, h = 0.5 * (lo_e + hi_e), 0.5 * (hi_e - lo_e)
    # Exactly at the enclosure's end where that maps to exactly -1 (or 1).
    if z <= -1.0:
        gap = float(rng.choice([0.0, 1e-9, 0.3]))
        return lo_e - h * (gap if gap or (lo_e - c) / h == -1.0 else 1e-9)
    if z >= 1.0:
        gap = float(rng.choice([0.0, 1e-9, 0.3]))
        return hi_e + h * (gap if gap or (hi_e - c) / h == 1.0 else 1e-9)
    x = c + h * z
    for _ in range(64):
        r = (x - c) / h
        if r == z:
            break
        x = float(np.nextafter(x, math.inf if r < z else -math.inf))
    return x


def _library_box(case: Case) -> dict:
    """The box the library encloses each polynomial over (supports, widened by the workspace)."""
    box = {}
    for v in case.names:
        kind, kw = case.library[v]
        if kind == "discrete":
            box[v] = (min(kw["values"]), max(kw["values"]))
        elif kind == "moments":
            box[v] = (kw["low"], kw["high"])
        else:
            box[v] = (kw["low"], kw["high"])
    support = dict(box)
    for i, v in enumerate(case.state_vars):
        lo, hi = case.workspace[0][i], case.workspace[1][i]
        if case.sqrt_cov_bound is None:
            box[v] = (lo + support[v][0], hi + support[v][1])
        else:
            r = sum(case.sqrt_cov_bound[i, j] * max(abs(support[u][0]), abs(support[u][1]))
                    for j, u in enumerate(case.state_vars))
            box[v] = (lo - r, hi + r)
    return box


def _enclosure_of(terms, boxes):
    # Only used to place intervals at the enclosure's ends; the truth never uses it.
    from momrisk_jax._enclosure import enclosure

    return enclosure(library_polynomial(terms), boxes)


def _sample_values(case: Case, terms, rng, n=4000):
    boxes = _library_box(case)
    x = {v: rng.uniform(*boxes[v], n) for v in case.names}
    return np.asarray(sum(c * math.prod(x[v] ** e for v, e in m.items()) for c, m in terms) + np.zeros(n))


def library_polynomial(terms):
    from momrisk_jax._polynomial import Polynomial

    names = sorted({v for _, m in terms for v in m})
    exps = np.array([[m.get(v, 0) for v in names] for _, m in terms], dtype=np.int64).reshape(len(terms), len(names))
    return Polynomial(names, exps, np.array([c for c, _ in terms]))


def build_model(case: Case, cache=None):
    from momrisk_jax import _distributions as D
    from momrisk_jax._problem import Constraint, Problem, StateSpec
    import momrisk_jax as mr

    variables = {v: getattr(D, kind)(**kw) for v, (kind, kw) in case.library.items()}
    constraints = tuple(Constraint(library_polynomial(t), lo, hi) for t, lo, hi in case.constraints)
    state = None
    if case.state_vars:
        state = StateSpec(tuple(case.state_vars), case.workspace[0], case.workspace[1])
    problem = Problem(variables=variables, constraints=constraints, scaling="auto", state=state)
    # The certificates and the cover (`--certificates`, `--model`): the spawned workers
    # read them from the environment. By default the library's own default, as a user gets it.
    family = {"default": None, "canonical": mr.Canonical(), "paper": mr.Paper(), "fitted": mr.Fitted()}[
        os.environ.get("MOMRISK_CAMPAIGN_METHOD", "default")]
    cover = {"default": None, "risk": mr.Global(), "local": mr.PerState()}[campaign_model()]
    kwargs = dict(cache=cache, sqrt_cov_bound=case.sqrt_cov_bound, gaussian_tail=case.gaussian_tail)
    return mr.risk_model(problem, case.degree, cover=cover, certificates=family, **kwargs)


def campaign_model() -> str:
    """`"default"` (`risk_model`'s own choice), `"risk"` (`Global`) or `"local"` (`PerState`), from `--model`."""
    return os.environ.get("MOMRISK_CAMPAIGN_MODEL", "default")


def applies(case: Case) -> bool:
    """Whether the campaign's model takes this case: LocalModel needs a state and one constraint."""
    return campaign_model() != "local" or (bool(case.state_vars) and len(case.constraints) == 1)


def case_truths(case: Case, evaluation: int) -> tuple[dict, dict | None]:
    """The truth for one evaluation (state) of the case, and the MC cross-check of it."""
    names = case.names
    affine = {}
    base = list(names)
    if case.state_vars:
        s = case.states[evaluation]
        for v in names:
            affine[v] = (0.0, {v: 1.0})
        for i, v in enumerate(case.state_vars):
            if case.sqrt_cov_bound is None:
                affine[v] = (float(s[i]), {v: 1.0})
            else:
                L = case.sqrt_covs[evaluation]
                affine[v] = (float(s[i]), {u: float(L[i, j]) for j, u in enumerate(case.state_vars) if L[i, j] != 0.0})
    else:
        affine = {v: (0.0, {v: 1.0}) for v in names}
    dists = [case.truth_dists[v] for v in base]
    boxes = [d.box() for d in dists]
    polys = []
    for terms, lo, hi in case.constraints:
        p = substitute(terms, names, affine, base)
        polys.append((p, lo, hi, 1e-9 * size(p, boxes)))
    seed = int(np.random.default_rng([case.seed, case.index, evaluation, 7]).integers(2**31))
    t = truth(polys, dists, seed)
    check = None
    if t["method"] != "monte_carlo":
        check = monte_carlo(polys, dists, CHECK_SAMPLES, seed + 1)
    return t, check


@dataclasses.dataclass
class Result:
    case: Case
    evaluation: int
    lower: float | None = None
    upper: float | None = None
    valid_flag: bool | None = None
    truth: dict | None = None
    check: dict | None = None
    error: str | None = None  # "Type: message"
    invalid: str | None = None
    truth_disagrees: bool = False
    truth_error: str | None = None  # the campaign's own truth failed (counted apart)
    skipped: bool = False  # the model does not take this case (`applies`)
    build_warnings: tuple[str, ...] = ()  # "Category: message" of each warning the build raised
    cells: bool = False  # the model's expansion in the state is split into cells (`momrisk_jax._cells`)


def check_bounds(lower: float, upper: float, t: dict) -> str | None:
    """Why (lower, upper) is not a valid bracket of the truth interval, or None."""
    if not (math.isfinite(lower) and math.isfinite(upper)):
        return f"non-finite bounds ({lower}, {upper})"
    if not (0.0 <= lower <= upper <= 1.0):
        return f"bounds ({lower!r}, {upper!r}) not ordered inside [0, 1]"
    if lower > t["loose"] + t["tol"]:
        return f"lower {lower!r} > truth {t['loose']!r} + tol {t['tol']:.1e} ({t['method']})"
    if upper < t["strict"] - t["tol"]:
        return f"upper {upper!r} < truth {t['strict']!r} - tol {t['tol']:.1e} ({t['method']})"
    return None


def run_case(case: Case, cache=None, jit: bool = True, timing=None) -> list[Result]:
    """Build the case's model, evaluate it at each state, compare with the truth."""
    import jax

    timing = collections.defaultdict(float) if timing is None else timing
    evaluations = range(max(1, len(case.states)))
    results = [Result(case, e) for e in evaluations]
    if not applies(case):
        for r in results:
            r.skipped = True
        return results
    t0 = time.perf_counter()
    try:
        # Recorded, not shown: a build may warn (e.g. a certificate solve that fell back
        # to its neighbours), and the summary counts what it said.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model = build_model(case, cache)
    except Exception as e:  # noqa: BLE001 - counted by type
        for r in results:
            r.error = f"{type(e).__name__}: {e}"
        timing["build"] += time.perf_counter() - t0
        return results
    timing["build"] += time.perf_counter() - t0
    said = tuple(f"{w.category.__name__}: {w.message}" for w in caught)
    results[0].build_warnings = said
    for r in results:
        r.cells = getattr(model, "cells", None) is not None
    # jit: one compilation per model is cheaper than eager dispatch, and it is how
    # the bounds are used online.
    from momrisk_jax import RESULTS

    bounds = jax.jit(model.bounds) if jit else model.bounds
    for r in results:
        t0 = time.perf_counter()
        try:
            if case.state_vars:
                L = None if case.sqrt_covs is None else case.sqrt_covs[r.evaluation]
                b = bounds(case.states[r.evaluation], L)
            else:
                b = bounds()
            r.lower, r.upper = float(b.lower), float(b.upper)
            r.valid_flag = bool(b.result == RESULTS.successful)
        except Exception as e:  # noqa: BLE001
            r.error = f"{type(e).__name__}: {e}"
            continue
        finally:
            timing["bounds"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            r.truth, r.check = case_truths(case, r.evaluation)
        except Exception as e:  # noqa: BLE001 - a bug of the campaign, not of the library
            r.truth_error = f"{type(e).__name__}: {e}"
            continue
        finally:
            timing["truth"] += time.perf_counter() - t0
        t, c = r.truth, r.check
        if c is not None and (c["strict"] > t["loose"] + t["tol"] or c["loose"] < t["strict"] - t["tol"]):
            # The truth and its cross-check disagree: judge against what both allow.
            r.truth_disagrees = True
            t = dict(t, strict=min(t["strict"], c["strict"]), loose=max(t["loose"], c["loose"]))
        r.invalid = check_bounds(r.lower, r.upper, t)
    return results


def _job(seed_index):
    import jax

    jax.config.update("jax_enable_x64", True)
    t0 = time.perf_counter()
    case = draw_case(*seed_index)
    timing = collections.defaultdict(float)
    results = run_case(case, timing=timing)
    return case, results, time.perf_counter() - t0, dict(timing)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.campaign", description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=1000, help="number of random problems (default 1000)")
    parser.add_argument("--seed", type=int, default=20240611, help="campaign seed")
    parser.add_argument("--only", type=int, nargs="*", help="run only these case indices")
    parser.add_argument("--json", help="write every result to this file")
    parser.add_argument("--cache-dir", help="certificate cache to use (default: a fresh temporary one)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("-v", "--verbose", action="store_true", help="print every case")
    parser.add_argument("--certificates", "--method", dest="certificates",
                        choices=("default", "canonical", "fitted", "paper", "atlas"), default="default",
                        help="certificates (default: the library's default for the cover, canonical with the per-state "
                        "cover and fitted otherwise; atlas: fitted's old name)")
    parser.add_argument("--model", choices=("default", "risk", "local"), default="default",
                        help="the cover: risk_model's default choice (default), Global, or PerState (cases with "
                        "a state and one constraint only)")
    args = parser.parse_args(argv)
    os.environ["MOMRISK_CAMPAIGN_METHOD"] = {"atlas": "fitted"}.get(args.certificates, args.certificates)
    os.environ["MOMRISK_CAMPAIGN_MODEL"] = args.model

    import tempfile

    import jax

    jax.config.update("jax_enable_x64", True)
    # A private certificate cache unless told otherwise: the figures then include
    # every solve, and the user's cache is left alone. Workers inherit it.
    os.environ["MOMRISK_CACHE_DIR"] = args.cache_dir or tempfile.mkdtemp(prefix="momrisk-campaign-")
    start = time.perf_counter()
    indices = args.only if args.only else range(args.cases)
    results: list[Result] = []
    if args.jobs > 1:
        import multiprocessing

        # spawn, not fork: JAX is multithreaded. Certificates go through the shared disk cache.
        pool = multiprocessing.get_context("spawn").Pool(args.jobs)
        stream = pool.imap(_job, [(args.seed, i) for i in indices])
    else:
        pool, stream = None, map(_job, [(args.seed, i) for i in indices])
    timing = collections.Counter()
    for i, (case, rs, elapsed, t) in zip(indices, stream):
        timing.update(t)
        results.extend(rs)
        for r in rs:
            if r.invalid or r.error or r.truth_disagrees or r.truth_error or args.verbose:
                tag = ("INVALID" if r.invalid else "ERROR" if r.error else "TRUTH?" if r.truth_disagrees
                       else "TRUTH-ERROR" if r.truth_error else "ok")
                print(f"{tag} {case.describe()} eval {r.evaluation}: ({r.lower}, {r.upper}) "
                      f"truth {r.truth} check {r.check} {r.invalid or r.error or r.truth_error or ''} "
                      f"[{elapsed:.2f}s]", flush=True)
        if (i + 1) % 100 == 0:
            print(f"... {i + 1} problems, {len(results)} evaluations, {time.perf_counter() - start:.0f} s", flush=True)
    if pool is not None:
        pool.close()
        pool.join()
    wall = time.perf_counter() - start
    summary = summarise(results, wall)
    summary["cpu_s"] = dict(timing)
    print(format_summary(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"summary": summary, "results": [
                    {"case": r.case.describe(), "evaluation": r.evaluation, "lower": r.lower, "upper": r.upper,
                     "truth": r.truth, "error": r.error, "invalid": r.invalid,
                     "build_warnings": list(r.build_warnings), "cells": r.cells} for r in results]},
                f, indent=1, default=float,
            )
    return 1 if summary["invalid"] else 0


def summarise(results: list[Result], wall: float) -> dict:
    skipped = sum(r.skipped for r in results)
    results = [r for r in results if not r.skipped]
    done = [r for r in results if r.error is None and r.truth_error is None]
    widths = [r.upper - r.lower for r in done]
    errors = collections.Counter(r.error.split(":", 1)[0] for r in results if r.error)
    messages = collections.Counter(r.error[:90] for r in results if r.error)
    methods = collections.Counter(r.truth["method"] for r in done)
    kinds = collections.Counter(k for r in results if r.evaluation == 0 for k in r.case.kinds.values())
    return {
        "problems": len({(r.case.seed, r.case.index) for r in results}),
        "evaluations": len(results),
        "skipped_evaluations": skipped,
        "bounded": len(done),
        "invalid": sum(r.invalid is not None for r in results),
        "errors": dict(errors),
        "error_messages": dict(messages.most_common(10)),
        "truth_cross_check_failures": sum(r.truth_disagrees for r in results),
        "truth_errors": sum(r.truth_error is not None for r in results),
        "median_width": float(np.median(widths)) if widths else None,
        "width_quartiles": [float(q) for q in np.percentile(widths, [25, 75])] if widths else None,
        "truth_methods": dict(methods),
        "distribution_kinds": dict(kinds),
        "degrees": dict(collections.Counter(r.case.degree for r in results if r.evaluation == 0)),
        "classes": {
            str(c): {"problems": sum(r.evaluation == 0 and r.case.special == c for r in results),
                     "evaluations": sum(r.case.special == c for r in results),
                     "invalid": sum(r.invalid is not None and r.case.special == c for r in results),
                     "errors": sum(r.error is not None and r.case.special == c for r in results),
                     "median_width": float(np.median([r.upper - r.lower for r in done if r.case.special == c] or [np.nan]))}
            for c in (None, *SPECIAL_CLASSES)
        },
        "state_evaluations": sum(bool(r.case.state_vars) for r in results),
        "belief_evaluations": sum(r.case.sqrt_cov_bound is not None for r in results),
        "two_constraint_evaluations": sum(len(r.case.constraints) == 2 for r in results),
        "cells_evaluations": sum(r.cells for r in results),
        "flagged_out_of_range": sum(r.valid_flag is False for r in done),
        "build_warnings": dict(collections.Counter(w[:90] for r in results for w in r.build_warnings).most_common(10)),
        "wall_s": wall,
    }


def format_summary(s: dict) -> str:
    lines = [
        f"problems            {s['problems']}  (evaluations {s['evaluations']}, bounded {s['bounded']}"
        + (f"; {s['skipped_evaluations']} skipped: not for this model)" if s.get("skipped_evaluations") else ")"),
        f"invalid bounds      {s['invalid']}",
        f"errors              {sum(s['errors'].values())}  {s['errors']}",
    ]
    for m, k in s["error_messages"].items():
        lines.append(f"    {k:4d} x {m}")
    lines += [
        f"truth cross-checks  {s['truth_cross_check_failures']} disagreements (1-D/2-D truth vs 100k MC), "
        f"{s['truth_errors']} truth failures",
        f"median width        {s['median_width']}  (quartiles {s['width_quartiles']})",
        f"truth methods       {s['truth_methods']}",
        f"distributions       {s['distribution_kinds']}",
        f"degrees             {s['degrees']}",
        "classes             " + "; ".join(
            f"{c}: {v['problems']} problems, {v['evaluations']} evaluations, {v['invalid']} invalid, "
            f"{v['errors']} errors, median width {v['median_width']:.3g}"
            for c, v in s["classes"].items()),
        f"state / belief / l=2 / on cells evaluations  {s['state_evaluations']} / {s['belief_evaluations']} / "
        f"{s['two_constraint_evaluations']} / {s.get('cells_evaluations', 0)}",
        f"build warnings      {sum(s.get('build_warnings', {}).values())}",
    ]
    for m, k in s.get("build_warnings", {}).items():
        lines.append(f"    {k:4d} x {m}")
    lines += [
        f"wall time           {s['wall_s']:.1f} s"
        + ("  (worker time: " + ", ".join(f"{k} {v:.0f} s" for k, v in s["cpu_s"].items()) + ")"
           if s.get("cpu_s") else ""),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
