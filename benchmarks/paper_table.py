"""The paper's three problems: bounds and solve times at the paper's degrees and at 100, 150, 200.

Run: python benchmarks/paper_table.py [--degrees 20,30,...] [--mc-samples N]

Prints a markdown table (quoted in the README) with, per problem and degree:
the bounds with the paper's scaling ("none") and with the tight enclosure ("auto"),
the paper's numbers where it has them, the offline solve time of the two
certificates (cold cache), the online time of one bound (median, after
compilation), and a JAX Monte Carlo estimate measured in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import momrisk_jax as mr  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, timing  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER = {
    "illustrative": {20: (0.401, 0.92), 30: (0.485, 0.879), 40: (0.511, 0.859), 50: (0.562, 0.822), 60: (0.586, 0.804), 66: (0.591, 0.798)},
    "example1": {88: (0.169, 0.48)},
    "example2": {48: (0.25, 0.77)},
}
TRUTH = {"illustrative": 0.70094, "example1": 0.32324, "example2": 0.51919}


def main(argv=None) -> None:
    with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as scratch:  # the cache, removed at the end
        _main(argv, scratch)


def _main(argv, scratch: str) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", default="", help="only these degrees (default: the paper's, then --extra-degrees)")
    parser.add_argument("--extra-degrees", default="100,150,200")
    parser.add_argument("--mc-samples", type=int, default=10_000_000)
    parser.add_argument("--problems", default="illustrative,example1,example2")
    args = parser.parse_args(argv)
    extra = [int(d) for d in args.extra_degrees.split(",") if d]
    print(f"machine: {machine()}\n")
    cache = mr.CertificateCache(scratch)  # cold: solve times are real
    rows = []
    for name in args.problems.split(","):
        problem = mr.load_problem(ROOT / "examples" / "problems" / f"{name}.toml")
        auto = dataclasses.replace(problem, scaling="auto")
        t = time.perf_counter()
        mc, se = mr.monte_carlo(problem, n_samples=args.mc_samples, seed=0)
        mc_s = time.perf_counter() - t
        print(f"{name}: Monte Carlo {mc:.5f} ± {se:.5f} ({args.mc_samples:,} samples, {mc_s:.1f} s); paper's truth {TRUTH[name]}")
        poly = problem.constraints[0].polynomial
        keys = jax.random.split(jax.random.PRNGKey(1), len(problem.variables))
        draws = {v: dist.sample(k, (1_000_000,)) for (v, dist), k in zip(problem.variables.items(), keys)}
        z = np.asarray(poly.evaluate(draws))
        box = {v: (dist.low, dist.high) for v, dist in problem.variables.items()}
        t = time.perf_counter()
        enc = mr.advanced.enclosure(poly, box)
        print(f"   enclosure [{enc[0]:.6f}, {enc[1]:.6f}] ({time.perf_counter() - t:.2f} s) vs sampled range "
              f"[{z.min():.6f}, {z.max():.6f}] of 1e6 draws")
        only = [int(d) for d in args.degrees.split(",") if d]
        for d in only or sorted(set(PAPER[name]) | set(extra)):
            t = time.perf_counter()
            scaling = mr.advanced.scale(problem)
            built = mr.advanced.plan(scaling, mr.advanced.certify(scaling, d, cache=cache, method="paper"), d)
            model = mr.advanced.RiskModel(built)
            build = time.perf_counter() - t
            cert = built.certificates[0]
            lo, hi = float(model.lower()), float(model.upper())
            # Online cost: the moments and the two dot products. The centre is an
            # argument so XLA cannot fold the whole computation into a constant.
            sc = scaling.scalings[0]
            plan = mr.advanced.plan_moments(problem.constraints[0].polynomial, problem.variables, d)

            def online_fn(c):
                m = plan.moments(c, sc.halfwidth)
                return 1.0 - cert.outside @ m, cert.inside @ m

            online_fn = jax.jit(online_fn)
            jax.block_until_ready(online_fn(sc.center))
            online = timing(lambda: jax.block_until_ready(online_fn(sc.center)), repeat=1)
            if online.median < 1.0:  # repeat only where it is cheap (Example 2 at d = 200 takes minutes)
                online = timing(lambda: jax.block_until_ready(online_fn(sc.center)), repeat=5)
            auto_model = mr.advanced.RiskModel(auto, d, cache=cache, method="paper")
            alo, ahi = float(auto_model.lower()), float(auto_model.upper())
            paper = PAPER[name].get(d)
            rows.append(
                (name, d, f"[{lo:.3f}, {hi:.3f}]", f"[{alo:.3f}, {ahi:.3f}]",
                 "" if paper is None else f"[{paper[0]}, {paper[1]}]",
                 f"{cert.solve_seconds:.2f}", f"{max(cert.lift_inside, cert.lift_outside):.1e}",
                 f"{build:.2f}", online.format(1e3), f"{mc:.4f} ± {se:.4f}")
            )
            print("  ", rows[-1], flush=True)
    print()
    head = ("problem", "d", "bounds (scaling none)", "bounds (auto)", "paper", "solve s (2 LPs)",
            "max lift", "build s", "online ms (moments + bounds; median (min–max) of 5)", "Monte Carlo")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for r in rows:
        print("| " + " | ".join(str(x) for x in r) + " |")


if __name__ == "__main__":
    main()
