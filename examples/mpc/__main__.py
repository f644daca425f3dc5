"""`python -m examples.mpc --out DIR`: the closed-loop study (figures, GIF, summary.json).

Real-time figures: one episode per planner and risk method through the jitted control
step, timed per call after the first. Closed-loop statistics: batches of episodes for
the gradient planner with each risk method, and for the sampling planner with the
certified one. `--quick` runs 100 and 20 episodes instead of 1,000 and 200.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import sys
import time

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only, on any machine (a script: the notebook keeps its own backend)

from . import experiment, plots  # noqa: E402
from .planners import MPPI, SCP
from .risk import step_risk
from .scenario import Scenario


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m examples.mpc", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, required=True, help="directory for the figures and summary.json")
    parser.add_argument("--quick", action="store_true", help="100 gradient-planner and 20 sampling-planner episodes")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per gradient-planner method (1000)")
    parser.add_argument("--mppi-episodes", type=int, default=None, help="episodes of the sampling planner (200)")
    args = parser.parse_args(argv)
    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)  # a script of ours, not the library: it may set it
    n = args.episodes or (100 if args.quick else 1000)
    n_mppi = args.mppi_episodes or (20 if args.quick else 200)
    args.out.mkdir(parents=True, exist_ok=True)
    scenario = Scenario()
    t_start = time.perf_counter()
    risks = {"certified": step_risk(scenario, "certified"), "cantelli": step_risk(scenario, "cantelli"),
             "sampled": step_risk(scenario, "sampled", samples=1000)}
    monte_carlo = step_risk(scenario, "sampled", samples=10_000)

    realtime = {}

    def timed(key, scenario, planner, risk):
        realtime[key] = r = experiment.realtime(scenario, planner, risk)
        print(f"{key:28s} median {r['median_ms']:7.1f} ms, p95 {r['p95_ms']:7.1f} ms", flush=True)

    for planner in (SCP(), MPPI()):
        for name, risk in (*((k, risks[k]) for k in ("certified", "cantelli")), ("monte carlo 10k", monte_carlo)):
            timed(f"{type(planner).__name__} / {name}", scenario, planner, risk)
    # The size for the sampling planner, 1,000 rollouts of 20 steps, and the
    # gradient planner at the same horizon (the closed loop runs N = 15: at 20 the far
    # steps' spread alone puts some plans over the limit, see the docs).
    longer = Scenario(horizon=20)
    long_risk = step_risk(longer, "certified")
    for planner in (SCP(), MPPI()):
        timed(f"{type(planner).__name__} / certified, N = 20", longer, planner, long_risk)

    closed = {}
    records = {}
    for name, risk in risks.items():
        records[name] = experiment.closed_loop(scenario, SCP(), risk, n)
        closed[f"SCP / {name}"] = experiment.summarise(scenario, records[name])
    mppi = experiment.closed_loop(scenario, MPPI(), risks["certified"], n_mppi, chunk=min(n_mppi, 20))
    closed["MPPI / certified"] = experiment.summarise(scenario, mppi)
    for key, s in closed.items():
        lo, hi = s["collision_rate_95ci"]
        print(f"{key:20s} collisions {s['collisions']}/{s['episodes']} (95% CI {lo:.4f}-{hi:.4f}), "
              f"episode bound {s['episode_bound']:.4f}, failed re-plans {s['replans_failed']}", flush=True)

    # What the figures and statistics come from, per method: replotting needs no rerun.
    np.savez_compressed(args.out / "records.npz", **{
        f"{k.replace(' / ', '_')}_{field}": getattr(r, field)
        for k, r in (*((f"SCP / {m}", records[m]) for m in records), ("MPPI / certified", mppi))
        for field in ("risk", "collision", "status")})
    first = jax.tree.map(lambda v: v[0], records["certified"])
    level = float(first.level[0])
    plots.episode_figure(scenario, first, level, args.out / "episode.png")
    plots.episode_gif(scenario, first, level, args.out / "episode.gif")
    plots.risk_figure(scenario, {k: records[k] for k in ("certified", "cantelli", "sampled")},
                      args.out / "risk.png")
    summary = {
        "command": " ".join(["python -m examples.mpc", *(argv if argv is not None else sys.argv[1:])]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cores": os.cpu_count(),
                    "device": str(jax.devices()[0]), "python": platform.python_version(), "jax": jax.__version__},
        "scenario": {"dt": scenario.dt, "horizon": scenario.horizon, "steps": scenario.steps,
                     "step_risk": scenario.step_risk, "horizon_risk": scenario.horizon_risk,
                     "degree": scenario.degree, "sigmas": scenario.sigmas, "rollouts": MPPI().rollouts},
        "realtime": realtime,
        "closed_loop": closed,
        "wall_s": time.perf_counter() - t_start,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    (args.out / "results.md").write_text("# Closed-loop MPC: the study\n\n" + experiment.tables(summary))
    print(experiment.tables(summary))
    print(f"wrote {args.out}/summary.json, results.md, records.npz, episode.png, episode.gif, risk.png "
          f"in {summary['wall_s']:.0f} s")
    return summary


if __name__ == "__main__":
    main()
