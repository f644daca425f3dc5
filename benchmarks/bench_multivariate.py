"""The paper's baseline, eq. (Ind): multivariate SOS bounds beside the paper's Tables II-III and the univariate method.

Run: python benchmarks/bench_multivariate.py [--example1 4,6,8,10] [--example2 6,8] [--objective lebesgue] [--repeat 1]

For Example 1 and Example 2 (`examples/problems/example{1,2}.toml`) and each degree
d this solves `offline.fit_multivariate` (two SDPs, cvxpy + Clarabel: p_K for the
upper bound, p_Kbar for the lower one), verifies and lifts both, and prints a
markdown table with the bounds, the wall time of each solve (t_u, t_l: building
the SDP, solving it; median and range over `--repeat` runs), the lift, the size of
the largest Gram matrix and the sampled minimum of p - 1 on the set (before the
lift, a check of the rigorous lift); beside them the paper's multivariate numbers
(Tables II and III, GloptiPoly + MOSEK on an i7 2.9 GHz), the univariate method of
this library at the paper's degrees (88 and 48; scaling "none" as in the paper,
"auto" with the tight enclosure), and the true risk from tests/test_paper.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))
from _common import Timing, load, machine, table, timing  # noqa: E402

import momrisk_jax as mr  # noqa: E402
from momrisk_jax.offline import fit_multivariate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TRUTH = {"example1": 0.32324, "example2": 0.51919}
# Tables II and III: d -> (p_l, p_u, t_l s, t_u s); "--" where the paper ran out of memory.
PAPER_MULTI = {
    "example1": {10: (0.13, 0.54, 4.5, 2.6), 20: (0.15, 0.50, 70, 76), 30: (0.161, 0.495, 3156, 3689)},
    "example2": {10: (0.189, 0.81, 11, 12), 20: (0.239, 0.78, 6657, 7459), 30: None},
}
# The paper's univariate SOS: (d, p_l, p_u, t_l s, t_u s).
PAPER_UNI = {"example1": (88, 0.169, 0.48, 15, 17), "example2": (48, 0.25, 0.77, 5, 5)}


def multivariate_rows(name: str, degrees: list[int], objective: str, repeat: int) -> list[tuple]:
    problem = mr.load_problem(ROOT / "examples" / "problems" / f"{name}.toml")
    rows = []
    for d in degrees:
        results = []
        t = timing(lambda: results.append(fit_multivariate(problem, d, objective=objective)), repeat=repeat)
        r = results[-1]
        t_u = Timing.of([x.inside.seconds for x in results])
        t_l = Timing.of([x.outside.seconds for x in results])
        cpu = f"{Timing.of([x.inside.cpu_seconds for x in results]).median:.3g} / {Timing.of([x.outside.cpu_seconds for x in results]).median:.3g}"
        paper = PAPER_MULTI[name].get(d, "")
        paper_text = "out of memory" if d in PAPER_MULTI[name] and paper is None else (
            f"[{paper[0]}, {paper[1]}] in {paper[3]} s / {paper[2]} s" if paper else "")
        lift = max(r.inside.lift, r.outside.lift)
        sampled = min(r.inside.sampled_set_min, r.outside.sampled_set_min)
        valid = "yes" if r.lower <= TRUTH[name] <= r.upper else "NO"
        rows.append((name, f"multivariate ({objective})", d, f"[{r.lower:.4f}, {r.upper:.4f}]", valid, paper_text,
                     t_u.format(), t_l.format(), cpu, f"{lift:.1e}", f"{sampled:.1e}", r.inside.largest_gram))
        print("  ", rows[-1], f"(total {t.median:.1f} s)", flush=True)
    return rows


def univariate_rows(name: str) -> list[tuple]:
    """The library's method at the paper's degree: bounds (both scalings), certificate solve time (cold cache)."""
    problem = mr.load_problem(ROOT / "examples" / "problems" / f"{name}.toml")
    d, pl, pu, tl, tu = PAPER_UNI[name]
    rows = []
    for scaling in ("none", "auto"):
        with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as scratch:  # a cold cache, removed after
            cache = mr.CertificateCache(scratch)
            staged = mr.advanced.scale(dataclasses.replace(problem, scaling=scaling))
            built = mr.advanced.plan(staged, mr.advanced.certify(staged, d, cache=cache, method="paper"), d)
        model = mr.advanced.RiskModel(built)
        lo, hi = float(model.lower()), float(model.upper())
        cert = built.certificates[0]
        valid = "yes" if lo <= TRUTH[name] <= hi else "NO"
        rows.append((name, f"univariate (this library, scaling {scaling})", d, f"[{lo:.4f}, {hi:.4f}]", valid,
                     f"[{pl}, {pu}] in {tu} s / {tl} s", f"{cert.solve_seconds:.2f} (both LPs)", "", "",
                     f"{max(cert.lift_inside, cert.lift_outside):.1e}", "", ""))
        print("  ", rows[-1], flush=True)
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--example1", default="4,6,8,10", help="degrees for Example 1")
    parser.add_argument("--example2", default="6,8", help="degrees for Example 2")
    parser.add_argument("--objective", default="lebesgue", choices=("lebesgue", "expectation"))
    parser.add_argument("--repeat", type=int, default=1, help="runs per solve (the median and range are printed)")
    args = parser.parse_args(argv)
    parse = lambda text: [int(d) for d in text.split(",") if d]
    print(f"machine: {machine()}")
    print(f"load average at start: {load()}\n")
    rows = []
    for name in ("example1", "example2"):
        degrees = parse(getattr(args, name))
        if degrees:
            rows += multivariate_rows(name, degrees, args.objective, args.repeat)
            rows += univariate_rows(name)
    print(f"\nload average at end: {load()}\n")
    head = ("problem", "method", "d", "bounds [lower, upper]", "brackets truth", "paper [p_l, p_u] in t_u / t_l",
            "t_u s", "t_l s", "CPU s (u / l)", "lift", "sampled min p - 1 on set", "largest Gram")
    print(table(head, rows))
    print(f"\nTruth (tests/test_paper.py): Example 1 {TRUTH['example1']}, Example 2 {TRUTH['example2']}.")


if __name__ == "__main__":
    main()
