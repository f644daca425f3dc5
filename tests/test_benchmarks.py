"""`python -m benchmarks --smoke` runs every benchmark script, and its numbers are right.

No timing is asserted (speed is benchmarked, not tested). What each table reports is
checked against something the benchmark did not compute: the true risks by quadrature
(tests/test_paper.py), the paper's printed bounds, and the properties a certified bound
must have (it brackets the truth and Monte Carlo; a certificate dominates its indicator).
"""

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.test_paper import true_risk_example1, true_risk_illustrative

ROOT = Path(__file__).resolve().parents[1]

# One header row per script's markdown table.
TABLES = {
    "paper_table": "| problem | d | bounds (scaling none) |",
    "bench_certificates": "| d | LP time (s) |",
    "bench_model": "| noise | d | batch |",
    "bench_multivariate": "| problem | method | d | bounds [lower, upper] |",
    "bench_workspace": "| noise | workspace | model | tiles |",
    "bench_coupled": "| d | batch | orders | kept floats |",
}
NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def test_the_disk_truth_for_uniform_noise_is_the_area_in_the_square():
    # `bench_tightness`'s closed-form truth, which the disk tests and benchmarks compare
    # the bounds with, against two independent computations: the area at fixed r as an
    # integral of the disk's chords (adaptive quadrature), and the whole probability by
    # a seeded Monte Carlo, within 5 standard errors.
    import scipy.integrate
    from benchmarks.bench_tightness import R, _disk_box_area, uniform_disk_truth

    rng = np.random.default_rng(20261225)
    for _ in range(200):
        r, (cx, cy) = rng.uniform(*R), rng.uniform(-0.45, 0.45, 2)
        x1, x2, y1, y2 = cx - 0.1, cx + 0.1, cy - 0.1, cy + 0.1
        chord = lambda t: max(0.0, min(math.sqrt(max(r * r - t * t, 0.0)), y2) - max(-math.sqrt(max(r * r - t * t, 0.0)), y1))
        a, b = max(x1, -r), min(x2, r)
        ends = [sign * math.sqrt(r * r - y * y) for y in (y1, y2) if abs(y) < r for sign in (-1.0, 1.0)]
        area = 0.0 if a >= b else scipy.integrate.quad(
            chord, a, b, points=[p for p in ends if a < p < b] or None, epsabs=1e-15, epsrel=1e-12, limit=200)[0]
        assert abs(_disk_box_area(r, x1, x2, y1, y2) - area) <= 1e-13, (r, cx, cy)
    n = 2_000_000
    w, radius = rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(*R, n)
    for s in ([0.2, 0.1], [0.33, -0.12], [0.42, 0.0], [-0.2, -0.3]):
        hit = np.mean(np.sum((np.asarray(s) + w) ** 2, axis=1) <= radius**2)
        se = math.sqrt(hit * (1.0 - hit) / n)
        assert abs(uniform_disk_truth(np.asarray(s), -0.1, 0.1) - hit) <= 5.0 * se + 1e-12, s


@pytest.fixture(scope="module")
def smoke():
    run = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--smoke"], cwd=ROOT, capture_output=True, text=True, timeout=900
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return run.stdout


SCRIPTS = sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))


def section(out: str, script: str) -> str:
    """What the runner printed under `## script`, up to the next script's heading (a
    script's own output may have `## ` headings too)."""
    assert f"\n## {script}\n" in out, script
    body = out.split(f"\n## {script}\n", 1)[1]
    ends = [body.find(f"\n## {other}\n") for other in SCRIPTS if other != script]
    return body[: min([e for e in ends if e >= 0], default=len(body))]


def rows(text: str, first: str) -> list[list[str]]:
    """The cells of the markdown rows of `text` whose first cell is `first`."""
    out = []
    for line in text.splitlines():
        if line.startswith("|") and line.endswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if cells[0] == first:
                out.append(cells)
    return out


def interval(cell: str) -> tuple[float, float]:
    lo, hi = re.fullmatch(rf"\[({NUMBER}), ({NUMBER})\]", cell).groups()
    return float(lo), float(hi)


def estimate(cell: str) -> tuple[float, float]:
    mean, se = re.fullmatch(rf"({NUMBER}) ± ({NUMBER})", cell).groups()
    return float(mean), float(se)


def test_smoke_run_prints_every_table(smoke):
    out = smoke
    assert "cores; Python" in out and "jax " in out and "clarabel " in out  # machine and versions
    for script, header in TABLES.items():
        body = section(out, script)
        assert header in body, script
        assert f"({script}: " in body and "exit status 0)" in body
    assert "–" in out  # timings are printed as median (min–max)


def test_paper_table_brackets_the_quadrature_truth_and_reproduces_the_paper(smoke):
    (row,) = rows(section(smoke, "paper_table"), "illustrative")
    assert row[1] == "20"
    truth = true_risk_illustrative()
    none, auto = interval(row[2]), interval(row[3])
    for lo, hi in (none, auto):
        assert 0.0 <= lo <= truth <= hi <= 1.0, (lo, truth, hi)
    # The paper's Table I at d = 20, [0.401, 0.92], with the paper's scaling: reproduced
    # or beaten within the precision it printed plus 0.015 (as tests/test_paper.py), and
    # the tight enclosure is no looser.
    assert interval(row[4]) == (0.401, 0.92)
    assert none[0] >= 0.401 - 0.015 and none[1] <= 0.92 + 0.015, none
    assert auto[0] >= none[0] - 1e-3 and auto[1] <= none[1] + 1e-3, (auto, none)
    # Its Monte Carlo column estimates the same probability.
    mc, se = estimate(row[-1])
    assert se > 0 and abs(mc - truth) <= 4.0 * se + 1e-4, (mc, se, truth)


def test_certificates_dominate_their_indicators(smoke):
    # K = [-0.1, 0.2]: p_K >= 1 on K and p_Kbar >= 1 on [-1, 1] off K, both >= 0 on
    # [-1, 1], so their integrals over [-1, 1] are at least |K| = 0.3 and |Kbar| = 1.7.
    body = section(smoke, "bench_certificates")
    lp_table = body.split('"lp" (default formulation)', 1)[1].split('"sos"', 1)[0]
    sos_table = body.split('"sos" (the paper', 1)[1].split("\n\n", 2)[1]
    (lp,) = rows(lp_table, "20")
    (sos,) = rows(sos_table, "10")
    lift_in, lift_out, int_in, int_out = (float(c) for c in lp[2:6])
    assert lift_in >= 0.0 and lift_out >= 0.0, lp
    assert int_in >= 0.3 - 1e-9 and int_out >= 1.7 - 1e-9, lp
    # ... and not much more at d = 20 (the paper's d = 20 bounds are 0.4-0.9 wide).
    assert int_in + int_out <= 2.0 + 1.0, lp
    # The paper's SDP and the LP solve one convex problem: the same objectives.
    assert float(sos[5]) <= 1e-4, sos


def test_multivariate_and_univariate_bounds_bracket_the_quadrature_truth(smoke):
    body = section(smoke, "bench_multivariate")
    found = rows(body, "example1")
    methods = {r[1] for r in found}
    assert "multivariate (lebesgue)" in methods and any(m.startswith("univariate") for m in methods), methods
    truth = true_risk_example1()
    for r in found:
        lo, hi = interval(r[3])
        # (At low degree a multivariate lower bound may be below 0: it is still a bound.)
        assert lo <= truth <= hi, (r[1], r[2], lo, truth, hi)
        assert r[4] == "yes", r
        if r[1] == "univariate (this library, scaling none)":
            # The paper's univariate bounds at d = 88, [0.169, 0.48], reproduced or beaten.
            assert r[2] == "88" and lo >= 0.169 - 0.01 and hi <= 0.48 + 0.01, r


def test_coupled_bounds_bracket_their_monte_carlo(smoke):
    body = section(smoke, "bench_coupled").split("Bounds beside Monte Carlo", 1)[1]
    checks = rows(body, "6")
    assert len(checks) == 3, body
    for r in checks:
        lo, hi = interval(r[2])
        mc, se = estimate(r[3])
        assert lo <= hi and se >= 0.0
        # Recomputed here, not the benchmark's own verdict (its last column).
        assert lo - 4.0 * se - 1e-4 <= mc <= hi + 4.0 * se + 1e-4, r


def test_workspace_upper_bounds_are_at_least_the_truth(smoke):
    body = section(smoke, "bench_workspace").split("Worst upper / truth", 1)[1].split("## Far from", 1)[0]
    ratios = [c for r in rows(body, "belief") for c in r[3:]]
    values = [float(c) for c in ratios if c != "nan"]
    assert values, body
    # upper / truth at the worst state of each band: a certified bound is >= the truth.
    assert all(v >= 1.0 - 1e-6 and math.isfinite(v) for v in values), ratios


def median(cell: str) -> float:
    """The median of a `median (min–max)` timing cell."""
    return float(re.match(rf"({NUMBER}) \(", cell).group(1))


def test_model_prints_the_default_models_vmap_and_latency_tables(smoke):
    body = section(smoke, "bench_model").split("The default model", 1)[1]
    (vmapped,) = rows(body, "uniform")[:1]
    # noise | cover | d | batch | plain | best chunk (size) | MC | plain / best | plain / MC
    assert vmapped[1] == "PerState()" and vmapped[2:4] == ["12", "8"], vmapped
    plain, best, mc = median(vmapped[4]), median(vmapped[5]), median(vmapped[6])
    assert vmapped[5].endswith("(4)"), vmapped  # the one chunk size the smoke run tries
    # The ratios are those of the medians printed beside them: each cell is rounded to 3
    # significant digits (a relative error of at most 0.5 % each, 1 % in their ratio), the
    # ratio itself to 2 decimals (0.005), so the two errors add (pytest.approx would take
    # the larger of them: a ratio of 0.887 printed 0.89 beside cells whose ratio is 0.880).
    for printed, ratio in ((vmapped[7], plain / best), (vmapped[8], plain / mc)):
        assert abs(float(printed) - ratio) <= 0.0101 * ratio + 0.0051, (printed, ratio, vmapped)
    (latency,) = rows(body.split("-step path", 1)[1], "uniform")
    # noise | d | argument | partitioned | closed | floor | flatten | leaves
    argument, partitioned, closed, floor = (median(c) for c in latency[2:6])
    # A path's bounds and Jacobian cost more than an identity jitted on the same path.
    assert min(argument, partitioned, closed) > floor > 0.0, latency
    assert int(latency[7]) > 0
