"""Run every benchmark script: `python -m benchmarks [--quick | --smoke] [--only NAME,...]`.

Each script in this folder (every `*.py` not starting with `_`) runs in its own
process, one after the other (they time themselves; running them side by side on
a shared machine would spoil the timings), with the sizes of the chosen mode:

- full (default): each script's own defaults, the sizes quoted in the README (long:
  Example 2 at d = 200 alone takes minutes);
- `--quick`: the smallest sizes that still show each table's point (a few minutes on
  2 cores);
- `--smoke`: the tiniest sizes, one repeat where there is a choice (for the tests).

Everything is printed as it comes: a header with the date, machine and versions,
then each script's output (its own machine line and markdown tables) under a
heading. The exit status is the number of scripts that failed.
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import load, machine  # noqa: E402

# Arguments per script and mode; a script not listed runs with its defaults in full
# mode and is skipped (and says so) in the others.
MODES: dict[str, dict[str, list[str]]] = {
    "paper_table": {
        "quick": ["--extra-degrees", "", "--mc-samples", "1000000"],
        "smoke": ["--problems", "illustrative", "--degrees", "20", "--mc-samples", "10000"],
    },
    "bench_certificates": {
        "quick": ["--degrees", "20,88,200", "--sos-degrees", "10,20,40"],
        "smoke": ["--degrees", "20", "--sos-degrees", "10"],
    },
    "bench_model": {
        "quick": ["--degrees", "20,40", "--batches", "1,1000"],
        "smoke": ["--degrees", "20", "--batches", "1", "--noise", "uniform", "--method", "paper"],
    },
    "bench_tightness": {
        "quick": ["--degree", "20", "--quick"],
    },
    "bench_workspace": {
        "quick": ["--degree", "20", "--quick", "--noise", "uniform,belief"],
        "smoke": ["--degree", "6", "--quick", "--noise", "belief", "--kinds", "RiskModel,TiledModel,LocalModel"],
    },
    "bench_coupled": {
        "quick": ["--degrees", "48", "--batches", "1,100"],
        "smoke": ["--degrees", "6", "--batches", "1", "--mc-samples", "10000", "--check-samples", "10000", "--old-max-degree", "0"],
    },
    "bench_multivariate": {
        "quick": ["--example1", "4,6,8", "--example2", "6"],
        "smoke": ["--example1", "4", "--example2", ""],
    },
}


def scripts() -> list[str]:
    """The benchmark scripts, known ones first in a fixed order."""
    found = sorted(p.stem for p in HERE.glob("*.py") if not p.name.startswith("_"))
    return [s for s in MODES if s in found] + [s for s in found if s not in MODES]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_const", const="quick", dest="mode", help="the smallest sizes (minutes)")
    mode.add_argument("--smoke", action="store_const", const="smoke", dest="mode", help="the tiniest sizes (tests)")
    parser.add_argument("--only", default="", help="comma-separated script names (default: all)")
    args = parser.parse_args(argv)
    selected = [s for s in args.only.split(",") if s] or scripts()
    unknown = sorted(set(selected) - set(scripts()))
    if unknown:
        parser.error(f"no benchmark script named {unknown}; there are {scripts()}")
    name = args.mode or "full"
    print(f"# Benchmarks ({name} sizes), {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC\n")
    print(f"machine: {machine()}")
    print(f"load average at start: {load()}\n", flush=True)
    failed = []
    for script in selected:
        extra = MODES.get(script, {}).get(args.mode, []) if args.mode else []
        if args.mode and args.mode not in MODES.get(script, {}):
            print(f"## {script}\n\nskipped: no {args.mode} sizes listed in benchmarks/__main__.py\n", flush=True)
            continue
        print(f"## {script}\n\n`python benchmarks/{script}.py {' '.join(repr(a) if not a or ' ' in a else a for a in extra)}`\n", flush=True)
        start = time.perf_counter()
        rc = subprocess.call([sys.executable, str(HERE / f"{script}.py"), *extra], cwd=HERE.parent)
        print(f"\n({script}: {time.perf_counter() - start:.1f} s, exit status {rc})\n", flush=True)
        if rc:
            failed.append(script)
    print(f"load average at end: {load()}")
    if failed:
        print(f"failed: {', '.join(failed)}")
    return len(failed)


if __name__ == "__main__":
    sys.exit(main())
