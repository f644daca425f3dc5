"""Offline cost of the indicator certificates: LP (default) and SOS solve times, lifts.

Run: python benchmarks/bench_certificates.py [--degrees 20,40,...] [--sos-degrees 10,...,60] [--lower L --upper U]

For K = [lower, upper] (default Example 1's [-0.1, 0.2]) this prints two markdown
tables of the wall time of `offline.fit_certificate` (both polynomials, p_K and
p_Kbar, with verification and lift; no cache), each the times: median (min–max) of 3 runs: the
"lp" formulation per degree with the lifts `verify_and_lift` needed and the
objectives int p_K, int p_Kbar; and the paper's "sos" formulation at small
degrees, with its lifts and the largest difference of the two formulations'
objectives (two independent solves of one convex problem).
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
from _common import machine, timing  # noqa: E402

from momrisk_jax._certificate import FORMULATION_VERSION  # noqa: E402
from momrisk_jax.offline import fit_certificate  # noqa: E402


def timed_fit(lower: float, upper: float, degree: int, formulation: str, repeat: int = 3):
    """The certificate of the last run and the wall time (median, range) of `repeat` runs."""
    certs = []
    t = timing(lambda: certs.append(fit_certificate(lower, upper, degree, formulation=formulation)), repeat=repeat)
    return certs[-1], t


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", default="20,40,66,88,100,150,200,300,400", help="degrees of the LP table")
    parser.add_argument("--sos-degrees", default="10,20,30,40,50,60", help="degrees of the SOS-vs-LP table")
    parser.add_argument("--lower", type=float, default=-0.1)
    parser.add_argument("--upper", type=float, default=0.2)
    args = parser.parse_args(argv)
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
    print(f"\nload average at end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
