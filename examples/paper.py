"""Demo: the paper's three problems, certified bounds beside a JAX Monte Carlo.

Run: python -m examples.paper

Two models per problem: the paper's (its problem file as written, scaling "none", and its
certificate alone, `method="paper"`) and this library's defaults (scaling "auto": the
rigorous enclosure of P mapped onto [-1, 1]; the atlas, whose member fitted to z's own law
is the sharp certificate of the degree). Both are certified.

Certificates are solved once (cvxpy + Clarabel, a few seconds) and cached; later
runs only compute moments.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import momrisk_jax as mr  # noqa: E402

PROBLEMS = Path(__file__).parent / "problems"


def main() -> None:
    print(f"{'problem':<13} {'d':>3}  {'the paper':>18}  {'defaults':>18}  {'Monte Carlo (1e7)':>19}  time")
    for name in ("illustrative", "example1", "example2"):
        problem = mr.load_problem(PROBLEMS / f"{name}.toml")
        t = time.perf_counter()
        paper = mr.RiskModel(problem, method="paper")
        auto = mr.RiskModel(dataclasses.replace(problem, scaling="auto"))
        lo, hi = paper.lower(), paper.upper()
        alo, ahi = auto.lower(), auto.upper()
        elapsed = time.perf_counter() - t
        est, se = mr.monte_carlo(problem, n_samples=10_000_000, seed=0)
        print(
            f"{name:<13} {problem.degree:>3}  [{float(lo):.4f}, {float(hi):.4f}]  "
            f"[{float(alo):.4f}, {float(ahi):.4f}]  {est:.5f} ± {se:.5f}  {elapsed:.1f} s"
        )


if __name__ == "__main__":
    main()
