"""Certificate atlas (issue 9): paper / atlas / sharp upper bounds against the truth, by risk band.

Run: python benchmarks/bench_atlas.py [--degree 40] [--intervals 0.5:1,-0.2:0.1,...] [--widths ...]

For each K (scaled coordinates) the atlas `momrisk_jax.get_atlas(K, d)` is built (no
cache; its wall time is printed), then laws of z of four kinds, none of them in
the atlas's reference family, are placed (by root finding on their centre) so
that P(z in K) is each target risk 1e-1 ... 1e-7:

- `tnormal`: a normal of standard deviation w, truncated to [-1, 1];
- `beta`: Beta(3, 3) with standard deviation w (bounded support);
- `skewbeta`: Beta(2, 7) with standard deviation w, its long tail towards K;
- `skewnorm`: scipy's skew-normal (shape 4, tail towards K), scale w, truncated to [-1, 1].

The truth is the law's own cdf (scipy); the moments E[T_k(z)] come from composite
Gauss-Legendre quadrature of its pdf (120 panels x 24 nodes, split at the
support's ends), independent of the library. Each law gets the paper's bound c.m,
the atlas's min_j c_j.m and the sharp bound (`offline.sharp_bounds`), all with the
rounding margin; every lower bound is checked to be <= the truth and every upper
bound >= it. The tables give, per band, the worst (max) and median ratios over
the kinds and widths (atlas/sharp below 1 marks a law whose sharp solve stopped
short of its optimum); a last table gives the worst ratios by kind.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.stats
from numpy.polynomial import chebyshev as C

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _common import machine  # noqa: E402

import momrisk_jax as mr  # noqa: E402
from momrisk_jax.offline import atlas_bounds, sharp_bounds  # noqa: E402

default_references = mr.advanced.default_references

KINDS = ("tnormal", "beta", "skewbeta", "skewnorm")
TARGETS = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7)


def law(kind: str, width: float, center: float, toward: float):
    """A frozen scipy law (before truncation to [-1, 1]) of the given kind, spread and centre.

    `toward` is +1 when K lies to the right of the law, -1 to the left (skewed laws put their tail there).
    """
    if kind == "tnormal":
        return scipy.stats.norm(center, width)
    if kind in ("beta", "skewbeta"):
        a, b = (3.0, 3.0) if kind == "beta" else (2.0, 7.0)
        sd = np.sqrt(a * b / ((a + b) ** 2 * (a + b + 1.0)))
        length = width / sd
        mean = a / (a + b)
        if toward < 0:  # mirror: the long tail points left
            a, b, mean = b, a, 1.0 - mean
        return scipy.stats.beta(a, b, loc=center - mean * length, scale=length)
    if kind == "skewnorm":
        return scipy.stats.skewnorm(4.0 * toward, loc=center, scale=width)
    raise ValueError(kind)


def truncated_mass(dist, a: float, b: float) -> float:
    """P(a <= X <= b) from the cdf or the survival function, whichever keeps relative accuracy."""
    return float(max(dist.cdf(b) - dist.cdf(a), dist.sf(a) - dist.sf(b), 0.0))


def truth_of(dist, K) -> float:
    return truncated_mass(dist, *K) / truncated_mass(dist, -1.0, 1.0)


def moments_of(dist, degree: int, panels: int = 120, nodes: int = 24) -> np.ndarray:
    """E[T_k(z)] for the law truncated to [-1, 1]: composite Gauss-Legendre on its support."""
    lo, hi = dist.support()
    a, b = max(-1.0, lo), min(1.0, hi)
    x, w = np.polynomial.legendre.leggauss(nodes)
    edges = np.linspace(a, b, panels + 1)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * np.diff(edges)
    t = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    f = (half[:, None] * w[None, :]).ravel() * dist.pdf(t)
    return C.chebvander(t, degree).T @ (f / f.sum())


def place(kind, width, K, target):
    """The law of `kind` and `width` beside K (on its roomier side) with P(z in K) = target, or None."""
    room_left, room_right = K[0] + 1.0, 1.0 - K[1]
    toward = 1.0 if room_left >= room_right else -1.0
    end = K[0] if toward > 0 else K[1]
    g = lambda shift: np.log(max(truth_of(law(kind, width, end - toward * shift, toward), K), 1e-300)) - np.log(target)
    far = room_left if toward > 0 else room_right
    lo, hi = -0.5 * width, far - 2.0 * width
    if g(lo) < 0 or g(hi) > 0:
        return None
    shift = scipy.optimize.brentq(g, lo, hi, xtol=1e-12)
    return law(kind, width, end - toward * shift, toward)


def band_table(rows):
    print("| target risk | n | paper/truth max | sharp/truth med | sharp/truth max | atlas/truth med "
          "| atlas/truth max | atlas/sharp min | atlas/sharp med | atlas/sharp max | worst atlas/sharp |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for target in TARGETS:
        mine = [r for r in rows if r["target"] == target]
        if not mine:
            continue
        ratio = lambda key, den: [r[key] / r[den] for r in mine]
        worst = max(mine, key=lambda r: r["atlas"] / r["sharp"])
        med = statistics.median
        print(
            f"| {target:.0e} | {len(mine)} | {max(ratio('paper', 'truth')):.3g} | {med(ratio('sharp', 'truth')):.3g} "
            f"| {max(ratio('sharp', 'truth')):.3g} | {med(ratio('atlas', 'truth')):.3g} "
            f"| {max(ratio('atlas', 'truth')):.3g} | {min(ratio('atlas', 'sharp')):.3g} | {med(ratio('atlas', 'sharp')):.3g} "
            f"| {max(ratio('atlas', 'sharp')):.3g} | {worst['kind']} w={worst['width']} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degree", type=int, default=40)
    parser.add_argument("--intervals", default="0.5:1,-0.2:0.1,0.84:1,-1:-0.6")
    parser.add_argument("--widths", default="0.013,0.022,0.035,0.06,0.09")
    parser.add_argument("--kinds", default=",".join(KINDS))
    args = parser.parse_args()
    d = args.degree
    intervals = [tuple(float(x) for x in k.split(":")) for k in args.intervals.split(",")]
    widths = [float(w) for w in args.widths.split(",")]
    kinds = args.kinds.split(",")
    print(f"machine: {machine()}\n")
    print(f"d = {d}; kinds {kinds}; widths {widths}; targets {list(TARGETS)}\n")
    summary, invalid = [], 0
    for K in intervals:
        refs = default_references(*K, d)
        start = time.perf_counter()
        atlas = mr.advanced.get_atlas(*K, d, refs, cache=False)
        inside, outside = atlas.inside, atlas.outside
        build = time.perf_counter() - start
        rows, sharp_seconds = [], []
        for kind in kinds:
            for w in widths:
                for target in TARGETS:
                    dist = place(kind, w, K, target)
                    if dist is None:
                        continue
                    m, truth = moments_of(dist, d), truth_of(dist, K)
                    _, paper = atlas_bounds(inside[:1], outside[:1], m)
                    lo_a, atlas = atlas_bounds(inside, outside, m)
                    t = time.perf_counter()
                    lo_s, sharp = sharp_bounds(m, *K)
                    sharp_seconds.append(time.perf_counter() - t)
                    ok = lo_a <= truth <= atlas and lo_s <= truth <= sharp and truth <= paper
                    invalid += not ok
                    rows.append(dict(kind=kind, width=w, target=target, truth=truth, paper=paper, atlas=atlas,
                                     sharp=sharp))
        summary += [dict(r, K=K) for r in rows]
        print(f"### K = [{K[0]}, {K[1]}]: atlas of {inside.shape[0]} rows (paper + {len(refs)} references), "
              f"built in {build:.1f} s ({build / inside.shape[0]:.2f} s a row, both polynomials); "
              f"sharp solve median {statistics.median(sharp_seconds):.2f} s\n")
        band_table(rows)
        print()
    print("### All intervals\n")
    band_table(summary)
    print("\n### All intervals, by kind: sharp/truth max | atlas/truth max | atlas/sharp max\n")
    print("| kind | " + " | ".join(f"{t:.0e}" for t in TARGETS) + " |")
    print("|---|" + "---|" * len(TARGETS))
    for kind in kinds:
        cells = []
        for target in TARGETS:
            mine = [r for r in summary if r["kind"] == kind and r["target"] == target]
            worst = lambda key, den: max(r[key] / r[den] for r in mine)
            cells.append(f"{worst('sharp', 'truth'):.3g} / {worst('atlas', 'truth'):.3g} / {worst('atlas', 'sharp'):.2f}"
                         if mine else "")
        print(f"| {kind} | " + " | ".join(cells) + " |")
    band = [r for r in summary if 1e-5 <= r["target"] <= 1e-2]
    print(f"\ntruth in [1e-5, 1e-2]: atlas/truth max {max(r['atlas'] / r['truth'] for r in band):.3g}, "
          f"atlas/sharp max {max(r['atlas'] / r['sharp'] for r in band):.3g}, "
          f"sharp/truth max {max(r['sharp'] / r['truth'] for r in band):.3g} over {len(band)} laws; "
          f"invalid bounds: {invalid}")


if __name__ == "__main__":
    main()
