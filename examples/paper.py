"""Demo: the paper's three problems, certified bounds beside a JAX Monte Carlo.

Run: python -m examples.paper

Two models per problem: the paper's (its problem file as written, scaling "none", and its
certificate alone, `certificates=mr.Paper()`) and this library's defaults (scaling "auto":
the rigorous enclosure of P mapped onto [-1, 1]; `risk_model`'s default certificates,
`mr.Fitted()`, whose member fitted to z's own law is the sharp certificate of the degree).
Both are certified.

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


def rows(n_samples: int = 10_000_000, seed: int = 0) -> list[dict]:
    """For each problem: its degree, both models' bounds, a Monte Carlo estimate and its error, the models' time."""
    out = []
    for name in ("illustrative", "example1", "example2"):
        problem = mr.load_problem(PROBLEMS / f"{name}.toml")
        t = time.perf_counter()
        paper = mr.risk_model(problem, certificates=mr.Paper())
        defaults = mr.risk_model(dataclasses.replace(problem, scaling="auto"))
        bounds = {k: (float(m.lower()), float(m.upper())) for k, m in (("paper", paper), ("defaults", defaults))}
        elapsed = time.perf_counter() - t
        est, se = mr.monte_carlo(problem, n_samples=n_samples, seed=seed)
        out.append({"problem": name, "degree": problem.degree, **bounds, "mc": est, "mc_se": se, "seconds": elapsed})
    return out


def main() -> None:
    print(f"{'problem':<13} {'d':>3}  {'the paper':>18}  {'defaults':>18}  {'Monte Carlo (1e7)':>19}  time")
    for r in rows():
        (lo, hi), (alo, ahi) = r["paper"], r["defaults"]
        print(
            f"{r['problem']:<13} {r['degree']:>3}  [{lo:.4f}, {hi:.4f}]  [{alo:.4f}, {ahi:.4f}]  "
            f"{r['mc']:.5f} ± {r['mc_se']:.5f}  {r['seconds']:.1f} s"
        )


if __name__ == "__main__":
    main()
