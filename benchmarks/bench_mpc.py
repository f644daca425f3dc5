"""The closed-loop MPC study (examples/mpc, issue 33) as a benchmark: real-time re-plans and closed-loop collisions.

Run: python benchmarks/bench_mpc.py [--episodes 1000] [--mppi-episodes 200] [--out DIR]

The study of `python -m examples.mpc`: the warm re-plan time of the gradient (SCP) and
sampling (MPPI) planners with the certified risk, Cantelli's bound and a 10,000-sample
Monte Carlo in the same process, and batches of closed-loop episodes, each planner's
collision rate with its exact 95 % interval against the certified episode bound. The
figures and summary.json go to `--out` (a temporary directory, removed, by default).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1]))
from _common import machine  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000, help="closed-loop episodes per SCP method")
    parser.add_argument("--mppi-episodes", type=int, default=200, help="closed-loop episodes of MPPI")
    parser.add_argument("--out", type=Path, default=None, help="keep the figures and summary.json here")
    args = parser.parse_args(argv)
    from examples.mpc.__main__ import main as study

    print(f"machine: {machine()}\n")
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-mpc-"))
    try:
        study(["--out", str(out), "--episodes", str(args.episodes), "--mppi-episodes", str(args.mppi_episodes)])
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
