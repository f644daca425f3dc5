"""Offline cost of the indicator certificates: LP (default) and SOS solve times, lifts; fitted members.

Run: python benchmarks/bench_certificates.py [--degrees 20,40,...] [--sos-degrees 10,...,60] [--lower L --upper U]
     [--fitted-degrees 20,40,88] [--fitted-cases 12] [--fitted-repeat 3]  (the fitted table: by default only without --degrees)

For K = [lower, upper] (default Example 1's [-0.1, 0.2]) this prints two markdown
tables of the wall time of `offline.fit_certificate` (both polynomials, p_K and
p_Kbar, with verification and lift; no cache), each the times: median (min–max) of 3 runs: the
"lp" formulation per degree with the lifts `verify_and_lift` needed and the
objectives int p_K, int p_Kbar; and the paper's "sos" formulation at small
degrees, with its lifts and the largest difference of the two formulations'
objectives (two independent solves of one convex problem).
Then, per degree of `--fitted-degrees`, over a fixed set of intervals and reference laws
(`reference_set`: [a, 1] and [a, b] with a, b on a Chebyshev-Lobatto grid, truncated
normals and Beta(2, 2) laws of standard deviations 0.005-0.3 near an end of K): the
median and p90 solve seconds of the paper's LP (`reference=None`) and of the fitted
member (`reference=m`), each case the median of `--fitted-repeat` runs (a warm-up solve
first, `time.perf_counter`); the "before" columns are the figures measured on the same
set at commit 70873c1 (2026-12-23, same 2-core machine, loaded), when the solve was
the same LP (the algorithm is unchanged: the Clarabel time of a degenerate LP, see
the note printed), then the cost of reading a stored member back: the exact
re-verification every load paid before, against a cache read whose verified stamp
matches (`CertificateCache`), both live.
Machine, versions and load are printed first: on a shared machine the load changes
the numbers.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine, timing  # noqa: E402

from momrisk_jax._atlas import beta_moments, truncated_normal_moments  # noqa: E402
from momrisk_jax._cache import CertificateCache  # noqa: E402
from momrisk_jax._certificate import FORMULATION_VERSION, load_certificate  # noqa: E402
from momrisk_jax._chebyshev import lobatto_points  # noqa: E402
from momrisk_jax.offline import fit_certificate  # noqa: E402

# Measured at commit 70873c1 on this reference set (24 cases; d = 88: 24 cases, paper 8),
# one run each, `python benchmarks/bench_certificates.py`'s predecessor script, load ~2-6:
# (paper median, fitted median, fitted p90) seconds.
BEFORE = {20: (0.029, 0.168, 0.283), 40: (0.134, 0.619, 1.184), 88: (1.005, 9.846, 26.534)}
SDS = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.3)
OFFSETS = (-1.0, 0.0, 1.28, 2.33, 3.09, 4.26)


def reference_set(degree: int, cases: int = 24, seed: int = 0) -> list[tuple[float, float, np.ndarray]]:
    """`(lower, upper, moments)`: K = [a, 1] or [a, b] on a 16-interval Lobatto grid, a normal or Beta(2, 2) near a."""
    rng = np.random.default_rng(seed)
    grid = lobatto_points(16)
    out = []
    for i in range(cases):
        ia = int(rng.integers(1, 15))
        lo, hi = (grid[ia], 1.0) if i % 2 == 0 else (grid[ia], grid[int(rng.integers(ia + 1, 16))])
        sd = SDS[i % len(SDS)]
        centre = float(np.clip(lo - rng.choice(OFFSETS) * sd, -1.0, 1.0))
        if (i // 2) % 2 == 0:
            m = truncated_normal_moments(centre, sd, degree)
        else:  # Beta(2, 2) has sd = width / sqrt(20)
            half = 0.5 * sd * np.sqrt(20.0)
            m = beta_moments(2.0, 2.0, max(centre - half, -1.0), min(centre + half, 1.0), degree)
        out.append((float(lo), float(hi), np.asarray(m)))
    return out


DEGREES = "20,40,66,88,100,150,200,300,400"


def _median_seconds(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def fitted_table(degrees, cases: int, repeat: int) -> None:
    """Paper and fitted solve times over `reference_set`, and the load cost of a stored member."""
    print("\nFitted members (`reference=m`) against the paper's LP, over `reference_set` "
          f"({cases} cases, each the median of {repeat} runs, 1 above d = 60, after a warm-up solve; seconds).")
    print("Before: measured at 70873c1 on the same set (24 cases). A fitted LP is degenerate: Clarabel")
    print("stops AlmostSolved after 30-150 iterations of a dense KKT system, 4-10 exchange rounds a side.\n")
    print("| certificate | d | before median | before p90 | after median | after p90 | after max | after / paper (median) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    loads = []
    for d in degrees:
        refs = reference_set(d, cases)
        repeat_d = repeat if d <= 60 else 1
        fit_certificate(refs[0][0], refs[0][1], d, reference=refs[0][2])  # warm-up (imports, caches)
        paper = np.array([_median_seconds(lambda: fit_certificate(lo, hi, d), repeat_d) for lo, hi, _ in refs])
        fitted = np.array(
            [_median_seconds(lambda: fit_certificate(lo, hi, d, reference=m), repeat_d) for lo, hi, m in refs]
        )
        b_paper, b_fitted, b_p90 = BEFORE.get(d, (float("nan"),) * 3)
        print(f"| paper | {d} | {b_paper:.3f} | | {np.median(paper):.3f} | {np.quantile(paper, 0.9):.3f} | {paper.max():.3f} | 1 |")
        print(
            f"| fitted | {d} | {b_fitted:.3f} | {b_p90:.3f} | {np.median(fitted):.3f} | {np.quantile(fitted, 0.9):.3f} | "
            f"{fitted.max():.3f} | {np.median(fitted) / np.median(paper):.1f} |",
            flush=True,
        )
        loads.append((d, *_load_seconds(d, refs[: min(cases, 4)], repeat=max(repeat, 5))))
    print("\nReading a stored fitted member back (median per read, ms): the full exact re-verification")
    print("(every load before; still any load without a matching stamp) against a stamped cache read.\n")
    print("| d | full re-verification | stamped cache read |")
    print("|---:|---:|---:|")
    for d, full, stamped in loads:
        print(f"| {d} | {1e3 * full:.2f} | {1e3 * stamped:.2f} |")


def _load_seconds(degree: int, refs, repeat: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as where:
        cache = CertificateCache(where)
        for lo, hi, m in refs:
            cache.put(fit_certificate(lo, hi, degree, reference=m))
        paths = [cache.path(lo, hi, degree, reference=m) for lo, hi, m in refs]
        full = statistics.median(_median_seconds(lambda: load_certificate(p), repeat) for p in paths)
        fresh = CertificateCache(where)
        stamped = statistics.median(
            _median_seconds(lambda: fresh.get(lo, hi, degree, reference=m), repeat) for lo, hi, m in refs
        )
    return full, stamped


def timed_fit(lower: float, upper: float, degree: int, formulation: str, repeat: int = 3):
    """The certificate of the last run and the wall time (median, range) of `repeat` runs."""
    certs = []
    t = timing(lambda: certs.append(fit_certificate(lower, upper, degree, formulation=formulation)), repeat=repeat)
    return certs[-1], t


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", default=DEGREES, help="degrees of the LP table")
    parser.add_argument("--sos-degrees", default="10,20,30,40,50,60", help="degrees of the SOS-vs-LP table")
    parser.add_argument("--lower", type=float, default=-0.1)
    parser.add_argument("--upper", type=float, default=0.2)
    parser.add_argument(
        "--fitted-degrees",
        default=None,
        help="degrees of the fitted-member table ('' for none; default 20,40,88, none when --degrees is given)",
    )
    parser.add_argument("--fitted-cases", type=int, default=12, help="cases of `reference_set` per degree")
    parser.add_argument("--fitted-repeat", type=int, default=3, help="runs per case (median; 1 above d = 60)")
    args = parser.parse_args(argv)
    if args.fitted_degrees is None:  # the quick and smoke modes pass --degrees: minutes saved
        args.fitted_degrees = "20,40,88" if args.degrees == DEGREES else ""
    parse = lambda text: [int(d) for d in text.split(",") if d]

    print(machine())
    print(f"formulation version {FORMULATION_VERSION}; K = [{args.lower}, {args.upper}]; times: median (min–max) of 3 runs")
    print(f"load average at start: {', '.join(f'{x:.2f}' for x in os.getloadavg())}\n")
    print('"lp" (default formulation):\n')
    print("| d | LP time (s) | lift p_K | lift p_Kbar | int p_K | int p_Kbar |")
    print("|---:|---:|---:|---:|---:|---:|")
    for d in parse(args.degrees):
        lp, seconds = timed_fit(args.lower, args.upper, d, "lp")
        print(
            f"| {d} | {seconds.format(digits=2)} | {lp.lift_inside:.1e} | {lp.lift_outside:.1e} | "
            f"{lp.objective_inside:.10f} | {lp.objective_outside:.10f} |",
            flush=True,
        )
    print('\n"sos" (the paper\'s SDP) against "lp":\n')
    print("| d | SOS time (s) | LP time (s) | lift p_K | lift p_Kbar | max abs LP - SOS objective |")
    print("|---:|---:|---:|---:|---:|---:|")
    for d in parse(args.sos_degrees):
        sos, sos_seconds = timed_fit(args.lower, args.upper, d, "sos")
        lp, lp_seconds = timed_fit(args.lower, args.upper, d, "lp")
        diff = max(abs(lp.objective_inside - sos.objective_inside), abs(lp.objective_outside - sos.objective_outside))
        print(
            f"| {d} | {sos_seconds.format(digits=2)} | {lp_seconds.format(digits=2)} | {sos.lift_inside:.1e} | {sos.lift_outside:.1e} | {diff:.1e} |",
            flush=True,
        )
    if parse(args.fitted_degrees):
        fitted_table(parse(args.fitted_degrees), args.fitted_cases, args.fitted_repeat)
    print(f"\nload average at end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
