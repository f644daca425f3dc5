"""Tightness where planners live: upper bound / truth in risk bands, paper vs atlas vs sharp.

Run: python benchmarks/bench_tightness.py [--degree 40] [--quick]

A disk obstacle of uncertain radius, ``x1^2 + x2^2 - r^2 <= 0`` with r ~ U(0.25, 0.35),
and the robot at ``x = s + w`` for states s moving away from it, in a 2 m x 2 m
workspace, for three kinds of position noise:

- ``uniform``: w_i ~ U(-0.1, 0.1);
- ``truncnorm``: w_i ~ N(0, 0.04^2) truncated to +-0.12;
- ``belief``: a Gaussian belief x = s + L xi, L = 0.04 I, xi_i ~ N(0, 1), the model
  built for xi truncated to +-5 (gaussian_tail=True adds the mass beyond).

Truths are independent of the library: for uniform noise the disk's area in the
noise's square, in closed form, averaged over r by quadrature; for truncated normal
noise, given r and w1 the hit set in w2 is an interval, so the risk is a 1-D scipy
quadrature of CDF differences over w1 and then over r; for the untruncated Gaussian belief it is
the noncentral chi-square CDF averaged over r. For each state: the truth, the upper
bound of the paper's certificate (the default), of the atlas (method="atlas"), and
the sharp degree-d bound for that state's own moment vector (an LP solved here,
verified; the best any degree-d certificate can do, before the local support).
Ratios upper / truth are summarised per risk band; below 1e-6 the bounds themselves
are shown. Also: the atlas's build time and size.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy.integrate  # noqa: E402
import scipy.special  # noqa: E402
import scipy.stats  # noqa: E402

import momrisk_jax as mr  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine  # noqa: E402

R = (0.25, 0.35)
BANDS = [(1e-2, 1e-1), (1e-3, 1e-2), (1e-4, 1e-3), (1e-5, 1e-4), (1e-6, 1e-5), (0.0, 1e-6)]
SIGMA, K_TAIL = 0.04, 5.0


def disk_problem(noise: str) -> tuple[mr.Problem, dict]:
    poly = mr.parse_polynomial("x1^2 + x2^2 - r^2")
    if noise == "uniform":
        w = mr.uniform(-0.1, 0.1)
    elif noise == "truncnorm":
        w = mr.truncated_normal(0.0, SIGMA, -3 * SIGMA, 3 * SIGMA)
    else:
        w = mr.truncated_normal(0.0, 1.0, -K_TAIL, K_TAIL)
    state = mr.StateSpec(("x1", "x2"), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    problem = mr.Problem(
        variables={"x1": w, "x2": w, "r": mr.uniform(*R)},
        constraints=(mr.Constraint(poly, -1.0, 0.0),),
        state=state,
    )
    kwargs = {"sqrt_cov_bound": np.diag([SIGMA, SIGMA]), "gaussian_tail": True} if noise == "belief" else {}
    return problem, kwargs


def truth(noise: str, s: np.ndarray) -> float:
    """P(|s + w| <= r): the disk's area (uniform noise), nested quadrature (truncated normal), or the noncentral chi-square CDF (belief)."""
    d2 = float(s @ s)
    if noise == "belief":
        f = lambda r: scipy.stats.ncx2.cdf(r * r / SIGMA**2, 2, d2 / SIGMA**2)
        return scipy.integrate.quad(f, *R, epsabs=0, epsrel=1e-10, limit=200)[0] / (R[1] - R[0])
    if noise == "uniform":
        return uniform_disk_truth(s, -0.1, 0.1)
    # The laws' pdf and CDF in closed form: scipy.stats' frozen laws cost ~100 µs a call,
    # and the nested quadratures make ~1e5 calls per state.
    lo, hi = -3 * SIGMA, 3 * SIGMA
    mass = scipy.special.ndtr(3.0) - scipy.special.ndtr(-3.0)
    pdf = lambda w: np.exp(-0.5 * (w / SIGMA) ** 2) / (SIGMA * np.sqrt(2 * np.pi) * mass) if lo <= w <= hi else 0.0
    cdf = lambda w: min(max((scipy.special.ndtr(w / SIGMA) - scipy.special.ndtr(-3.0)) / mass, 0.0), 1.0)
    return disk_quadrature(s, lo, hi, pdf, cdf)


def uniform_disk_truth(s: np.ndarray, lo: float, hi: float) -> float:
    r"""P(|s + w| <= r), w uniform on the square [lo, hi]^2, r ~ U(R): the disk's area in the square, averaged over r.

    The area of the disk $X^2 + Y^2 \le r^2$ in the box is in closed form (`_disk_box_area`)
    and smooth in r but where the circle passes a corner of the box or touches an edge's line,
    which are given to the one quadrature over r as break points. Good to about 1e-14
    (absolutely; the area's rounding is about 1e-17):
    the nested quadrature `disk_quadrature` it replaced (about 1 s a state) was off by up to 6e-9.
    """
    x1, x2, y1, y2 = s[0] + lo, s[0] + hi, s[1] + lo, s[1] + hi
    kinks = [math.hypot(a, b) for a in (x1, x2) for b in (y1, y2)] + [abs(v) for v in (x1, x2, y1, y2)]
    points = sorted(p for p in kinks if R[0] < p < R[1]) or None
    area = scipy.integrate.quad(
        # epsabs: the inclusion-exclusion's rounding, about 1e-17, where the disk barely meets the square.
        lambda r: _disk_box_area(r, x1, x2, y1, y2), *R, epsabs=1e-16, epsrel=1e-12, limit=200, points=points
    )[0]
    return area / ((hi - lo) ** 2 * (R[1] - R[0]))


def _disk_box_area(r: float, x1: float, x2: float, y1: float, y2: float) -> float:
    """Area of the disk of radius r about 0 in the box [x1, x2] x [y1, y2]: inclusion-exclusion of quadrants."""
    return max(_quadrant(x2, y2, r) - _quadrant(x1, y2, r) - _quadrant(x2, y1, r) + _quadrant(x1, y1, r), 0.0)


def _quadrant(x: float, y: float, r: float) -> float:
    r"""Area of $\{X^2 + Y^2 \le r^2,\ X \le x,\ Y \le y\}$.

    Over $X = t$ the disk's chord is $|Y| \le h(t) = \sqrt{r^2 - t^2}$, of which $Y \le y$ keeps
    $y + h$ where $|t| < c = \sqrt{r^2 - y^2}$ and all ($y > 0$) or nothing ($y < 0$) elsewhere;
    $\int h = H$ in closed form.
    """
    if y <= -r or x <= -r:
        return 0.0
    H = lambda t: 0.5 * (t * math.sqrt(max(r * r - t * t, 0.0)) + r * r * math.asin(max(-1.0, min(1.0, t / r))))
    x = min(x, r)
    if y >= r:
        return 2.0 * (H(x) - H(-r))
    c = math.sqrt(r * r - y * y)
    area = 0.0
    if x > -c:
        u = min(x, c)
        area += y * (u + c) + H(u) - H(-c)
    if y > 0.0:
        area += 2.0 * (H(min(x, -c)) - H(-r))
        if x > c:
            area += 2.0 * (H(x) - H(c))
    return area


def disk_quadrature(s: np.ndarray, lo: float, hi: float, pdf, cdf) -> float:
    """P(|s + w| <= r), w1, w2 i.i.d. with `pdf` and `cdf` on `[lo, hi]`, r ~ U(R): nested quadrature."""
    clip = lambda w: min(max(w, lo), hi)

    def given_r(r):
        def inner(w1):
            x1 = s[0] + w1
            if abs(x1) >= r:
                return 0.0
            h = np.sqrt(r * r - x1 * x1)
            return pdf(w1) * max(cdf(clip(h - s[1])) - cdf(clip(-h - s[1])), 0.0)

        # The hit interval in w1 is where |s1 + w1| < r.
        a, b = max(lo, -r - s[0]), min(hi, r - s[0])
        if a >= b:
            return 0.0
        return scipy.integrate.quad(inner, a, b, epsabs=0, epsrel=1e-10, limit=200)[0]

    return scipy.integrate.quad(given_r, *R, epsabs=0, epsrel=1e-9, limit=100)[0] / (R[1] - R[0])


def sharp_upper(built: mr.advanced.ModelPlan, s: np.ndarray, sqrt_cov) -> float:
    """min E[p(z)] over all degree-d certificates for this state's moments (an LP), with the tail mass."""
    return _sharp(built.scaling, built.moments, s, sqrt_cov)


def sharp_at(problem: mr.Problem, s: np.ndarray, sqrt_cov, degree: int, **kwargs) -> float:
    """The same LP with z scaled over this state's own box (the noise around s), not the workspace.

    The yardstick for any localisation: no degree-d certificate on the enclosure of z
    at this state does better for its moments.
    """
    names = problem.state.variables
    s = np.asarray(s, dtype=np.float64)
    here = dataclasses.replace(problem, state=mr.StateSpec(names, s - 1e-9, s + 1e-9))
    sc = mr.advanced.scale(here, **kwargs)
    if sc.zero or not sc.active:
        return sc.tail_mass if sc.zero else 1.0
    (j,) = sc.active
    moments = mr.advanced.plan_moments(here.constraints[j].polynomial, here.variables, degree, sc.box, sc.mixing, names)
    return _sharp(sc, moments, s, sqrt_cov)


def _sharp(sc: mr.advanced.ProblemScaling, moments: mr.advanced.MomentPlan, s: np.ndarray, sqrt_cov) -> float:
    from momrisk_jax.offline import sharp_bounds

    (j,) = sc.active
    scal = sc.scalings[j]
    shifts = dict(zip(sc.state_variables, s))
    loadings = {} if sqrt_cov is None else {v: sqrt_cov[i, [i]] for i, v in enumerate(sc.state_variables)}
    m = np.asarray(moments.moments(scal.center, scal.halfwidth, shifts, loadings))
    _, up = sharp_bounds(m / m[0], *scal.interval)
    return (1 - sc.tail_mass) * up + sc.tail_mass


def arguments(doc: str, quick: str, argv=None, kinds: tuple[str, ...] = (), default_kinds=None) -> argparse.Namespace:
    """The disk benchmarks' command line: `--degree`, `--noise`, `--quick` (doing what `quick` says), `--kinds`."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--degree", type=int, default=40)
    parser.add_argument("--noise", default="uniform,truncnorm,belief")
    parser.add_argument("--quick", action="store_true", help=quick)
    if kinds:
        default = ",".join(kinds if default_kinds is None else default_kinds)
        parser.add_argument("--kinds", default=default, help=f"models to run, of {','.join(kinds)} (default {default})")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as scratch:  # the cache, removed at the end
        _main(argv, scratch)


def _main(argv, scratch: str) -> None:
    args = arguments(__doc__, "fewer states, no sharp LPs", argv)
    d = args.degree
    print(f"machine: {machine()}\n")
    cache = mr.CertificateCache(scratch)
    summary = []
    for noise in args.noise.split(","):
        problem, kwargs = disk_problem(noise)
        t = time.perf_counter()
        paper = mr.advanced.RiskModel(problem, d, cache=cache, method="paper", **kwargs)
        t_paper = time.perf_counter() - t
        t = time.perf_counter()
        scaling = mr.advanced.scale(problem, **kwargs)
        built = mr.advanced.plan(scaling, mr.advanced.certify(scaling, d, cache=cache, method="atlas"), d)
        atlas = mr.advanced.RiskModel(built)
        t_atlas = time.perf_counter() - t
        L = np.diag([SIGMA, SIGMA]) if noise == "belief" else None
        f = jax.jit(lambda m, s: m.bounds(s, L))
        reach = 0.35 + (0.1 if noise == "uniform" else (3 * SIGMA if noise == "truncnorm" else 6 * SIGMA))
        xs = np.linspace(0.2, reach + 0.05, 12 if args.quick else 36)
        rows = []
        for x in xs:
            s = np.array([x, 0.0])
            true = truth(noise, s)
            up_p, up_a = float(f(paper, s).upper), float(f(atlas, s).upper)
            up_s = np.nan if args.quick else sharp_upper(built, s, L)
            assert up_p >= true - 1e-12 and up_a >= true - 1e-12, (noise, x, true, up_p, up_a)
            rows.append((x, true, up_p, up_a, up_s))
        print(f"## {noise} noise, d = {d}: atlas of {len(built.atlases[scaling.active[0]])} members "
              f"(build {t_atlas:.1f} s; paper model {t_paper:.1f} s)\n")
        print("| s1 (m) | truth | paper | atlas | sharp | atlas/truth | atlas/sharp |")
        print("|---|---|---|---|---|---|---|")
        for x, true, up_p, up_a, up_s in rows:
            ratio = up_a / true if true > 0 else np.inf
            print(f"| {x:.3f} | {true:.2e} | {up_p:.2e} | {up_a:.2e} | {up_s:.2e} | {ratio:.3g} | {up_a / up_s:.3g} |")
        print()
        for lo, hi in BANDS:
            band = [r for r in rows if lo <= r[1] < hi]
            if not band:
                continue
            if lo > 0:
                ratio = lambda k: max(r[k] / r[1] for r in band)
                summary.append((noise, f"[{lo:.0e}, {hi:.0e})", len(band), f"{ratio(2):.3g}", f"{ratio(3):.3g}",
                                f"{ratio(4):.3g}" if not args.quick else "—"))
            else:
                worst = lambda k: max(r[k] for r in band)
                summary.append((noise, f"< {hi:.0e}", len(band), f"max {worst(2):.2e}", f"max {worst(3):.2e}",
                                f"max {worst(4):.2e}" if not args.quick else "—"))
    print(f"## Worst upper / truth per risk band (d = {d})\n")
    print("| noise | true risk | states | paper | atlas | sharp |")
    print("|---|---|---|---|---|---|")
    for row in summary:
        print("| " + " | ".join(map(str, row)) + " |")


if __name__ == "__main__":
    main()
