"""`python -m benchmarks --smoke` runs every benchmark script and prints its tables (no timings asserted)."""

import subprocess
import sys
from pathlib import Path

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


def test_smoke_run_prints_every_table():
    run = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--smoke"], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    out = run.stdout
    assert "cores; Python" in out and "jax " in out and "clarabel " in out  # machine and versions
    for script, header in TABLES.items():
        assert f"## {script}" in out
        section = out.split(f"## {script}", 1)[1]
        assert header in section, script
        assert f"({script}: " in section and "exit status 0)" in section
    assert "–" in out  # timings are printed as median (min–max)
