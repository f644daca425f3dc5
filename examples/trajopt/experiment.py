"""The whole experiment: plan with each risk method, verify by Monte Carlo, tabulate, plot."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

from momrisk_jax import union_bounds

from . import plots
from .planner import Planner, warm_start
from .risk import RiskMethod, cantelli_method, momrisk_method, sampled_method
from .scenario import Scenario, make_scenario
from .verify import monte_carlo

METHODS = ("momrisk", "cantelli", "sampled")


@dataclasses.dataclass(frozen=True)
class Config:
    """Size of one run.

    **Fields:**

    - `steps`: time steps $T$ (the horizon is 10 s either way).
    - `degree`: the certificates' degree.
    - `windows`: time windows with their own certificates (momrisk).
    - `mc_samples`: Monte Carlo runs per verified trajectory.
    - `sampled_draws`: draws of the sampled baseline.
    - `maxiter`: SLSQP's iteration limit.
    - `seed`: the Monte Carlo seed.
    - `method`: momrisk's certificates, `"default"` (the library's: the shipped canonical
        ones for the per-state cover at a shipped degree), `"canonical"`, `"fitted"` or `"paper"`.
    - `local_support`: the momrisk `TiledModel`s' local support (default on).
    - `model`: momrisk's models, `"local"` (`LocalModel`, default) or `"tiled"` (`TiledModel`).
    - `grid`: the `LocalModel`s' grid of intervals (`None`: the library's default, 64).
        Coarser solves fewer certificates and rounds `K(s)` out by a wider step.
    - `momrisk_start`: momrisk's SLSQP start, `"cantelli"` (default: Cantelli's plan,
        a feasible point) or `"warm"` (the risk-unaware warm start, as the baselines).
    - `trust`: momrisk's initial trust radius in standard deviations (default 1;
        `Planner.optimise`), or `None` for plain SLSQP with its retries (which walks
        through the local support's thin shells into the obstacles: see the README).
    - `delta`: the total risk budget Δ (the per-step budget is 0.4 Δ).
    - `obstacles`: which of the scenario's obstacles to place (`None`: all three;
        `scenario.OBSTACLES` names them).
    """

    steps: int = 40
    degree: int = 20
    windows: int = 1
    mc_samples: int = 100_000
    sampled_draws: int = 1000
    maxiter: int = 200
    seed: int = 0
    method: str = "default"
    local_support: bool = True
    model: str = "local"
    grid: int | None = None
    momrisk_start: str = "cantelli"
    trust: float | None = 1.0
    delta: float = 0.05
    obstacles: tuple[str, ...] | None = None

    @classmethod
    def full(cls) -> "Config":
        # Degree 30: the bounds near the moving dumbbell are ~100x the truth at degree 20,
        # and the plan's Monte Carlo risk was 0.036 Delta there (0.10 Delta at 30, measured
        # before LocalModel's squeeze; 0.15 Delta after).
        return cls(degree=30)

    @classmethod
    def quick(cls) -> "Config":
        # 20 steps at degree 20 (shipped: no solve).
        return cls(steps=20, degree=20)

    @classmethod
    def tiny(cls) -> "Config":
        # The smallest instance that still plans around something: the test suite's
        # default tier (tests/test_trajopt.py). Two static obstacles (the moving
        # dumbbell's offset couples the time into every step's moments), 12 steps,
        # degree 12 (shipped: no solve), fewer Monte Carlo runs and sampled draws.
        return cls(
            steps=12, degree=12, mc_samples=20_000, sampled_draws=300, maxiter=100, obstacles=("example1", "star")
        )


def _method(name: str, scenario: Scenario, config: Config) -> RiskMethod:
    if name == "momrisk":
        return momrisk_method(
            scenario,
            n_windows=config.windows,
            local_support=config.local_support,
            method=config.method,
            model=config.model,
            grid=config.grid,
        )
    if name == "cantelli":
        return cantelli_method(scenario)
    return sampled_method(scenario, n=config.sampled_draws)


def _per_step(plan, mc) -> dict:
    """The per-step momrisk bounds of a plan (union over obstacles, Boole) next to Monte Carlo."""
    lower, upper = (np.asarray(v) for v in union_bounds(plan.lower, plan.risk, axis=1))
    return {
        "lower": lower.tolist(),
        "upper": upper.tolist(),
        "mc": mc.step_risk.tolist(),
        "mc_stderr": mc.step_stderr.tolist(),
        # The certificate, step by step: the bound must not fall below what Monte
        # Carlo sees, up to 3 standard errors (and the lower bound not above it).
        "upper_at_least_mc_minus_3_stderr": bool(np.all(upper >= mc.step_risk - 3.0 * mc.step_stderr)),
        "lower_at_most_mc_plus_3_stderr": bool(np.all(lower <= mc.step_risk + 3.0 * mc.step_stderr)),
    }


def run(config: Config, out_dir: str | os.PathLike, *, verbose: bool = True) -> dict:
    """Plan with every method, verify each plan, and write `summary.json` and the figures.

    **Arguments:**

    - `config`: the size of the run.
    - `out_dir`: where `summary.json`, `scenario.png` and `risk_per_step.png` go
        (created if missing).
    - `verbose`: print progress and the table.

    **Returns:** the summary (the contents of `summary.json`).
    """
    os.makedirs(out_dir, exist_ok=True)
    started = time.perf_counter()
    scenario = make_scenario(steps=config.steps, degree=config.degree, delta=config.delta, obstacles=config.obstacles)
    initial = warm_start(scenario)
    plans, planners, compiled = {}, {}, {}
    # momrisk last when it starts from Cantelli's plan; the table keeps METHODS' order.
    order = sorted(METHODS, key=lambda n: n == "momrisk") if config.momrisk_start == "cantelli" else METHODS
    for name in order:
        t0 = time.perf_counter()
        planners[name] = Planner(scenario, _method(name, scenario, config))
        start = plans["cantelli"][0].controls if name == "momrisk" and config.momrisk_start == "cantelli" else initial
        trust = config.trust if name == "momrisk" else None
        compiled[name] = planners[name].compile(start)
        plan = planners[name].optimise(start, maxiter=config.maxiter, trust=trust)
        plans[name] = (plan, time.perf_counter() - t0)
        if verbose:
            print(f"[{name}] {plan.message} after {plan.iterations} iterations ({plan.wall_s:.1f} s warm, "
                  f"{plans[name][1]:.1f} s with the build and compilation)", flush=True)
    # The risk-unaware warm start, measured by the certified bounds (reference only).
    warm = planners["momrisk"].evaluate(initial, "warm start")

    def verified(plan):
        return monte_carlo(scenario, plan.positions, config.mc_samples, config.seed)

    plans = {name: plans[name] for name in METHODS}
    rows, checks = {}, {}
    for name, (plan, wall) in plans.items():
        mc = checks[name] = verified(plan)
        rows[name] = {
            "cost": plan.cost,
            "mc_risk": mc.risk,
            "mc_stderr": mc.stderr,
            "mc_upper95": mc.upper95,
            "delta": scenario.delta,
            "holds": bool(mc.risk <= scenario.delta),
            "risk_budget_used": float(plan.risk.sum()),
            "certified": planners[name].method.certified,
            "active_constraints": list(plan.active),
            "solver_success": plan.success,
            "solver_message": plan.message,
            "iterations": plan.iterations,
            "wall_s": wall,
            "compile_s": compiled[name],
            "solve_s": plan.wall_s,
            "positions": plan.positions.tolist(),
            "mc_step_risk": mc.step_risk.tolist(),
            "mc_step_stderr": mc.step_stderr.tolist(),
        }
    warm_mc = verified(warm)
    summary = {
        "methods": rows,
        "warm_start": {
            "cost": warm.cost,
            "mc_risk": warm_mc.risk,
            "mc_stderr": warm_mc.stderr,
            "mc_upper95": warm_mc.upper95,
            "momrisk_budget_used": float(warm.risk.sum()),
            "positions": warm.positions.tolist(),
            "per_step": _per_step(warm, warm_mc),
        },
        "delta": scenario.delta,
        "step_delta": scenario.step_delta,
        "times": scenario.times.tolist(),
        "momrisk_per_step": _per_step(plans["momrisk"][0], checks["momrisk"]),
        "obstacles": [o.name for o in scenario.obstacles],
        "config": dataclasses.asdict(config),
        "mc_samples": checks["momrisk"].samples,
    }
    paths = {"warm start": warm.positions, **{n: p.positions for n, (p, _) in plans.items()}}
    plots.scenario_figure(scenario, paths, os.path.join(out_dir, "scenario.png"))
    plots.risk_figure(
        scenario,
        {"momrisk plan": summary["momrisk_per_step"], "risk-unaware warm start": summary["warm_start"]["per_step"]},
        os.path.join(out_dir, "risk_per_step.png"),
        mc_samples=summary["mc_samples"],
    )
    summary["total_wall_s"] = time.perf_counter() - started
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if verbose:
        print(table(summary))
    return summary


def table(summary: dict) -> str:
    """The results as a fixed-width text table."""
    head = (
        f"{'method':<11} {'cost':>7} {'MC risk':>9} {'stderr':>8} {'95% up':>8} {'<= delta':>8} "
        f"{'bound sum':>9} {'active':>14} {'SLSQP':>6} {'solve s':>7} {'wall s':>7}"
    )
    lines = [head, "-" * len(head)]
    for name, r in summary["methods"].items():
        active = ",".join(a.replace("step ", "t") for a in r["active_constraints"]) or "-"
        lines.append(
            f"{name:<11} {r['cost']:7.3f} {r['mc_risk']:9.2e} {r['mc_stderr']:8.1e} {r['mc_upper95']:8.1e} "
            f"{str(r['holds']):>8} {r['risk_budget_used']:9.4f} {active[:14]:>14} "
            f"{'ok' if r['solver_success'] else 'FAIL':>6} {r['solve_s']:7.2f} {r['wall_s']:7.1f}"
        )
    w = summary["warm_start"]
    lines.append(
        f"{'warm start':<11} {w['cost']:7.3f} {w['mc_risk']:9.2e} {w['mc_stderr']:8.1e} {w['mc_upper95']:8.1e} "
        f"{str(w['mc_risk'] <= summary['delta']):>8} {w['momrisk_budget_used']:9.4f} {'(momrisk)':>14}"
    )
    cert = all(
        s["upper_at_least_mc_minus_3_stderr"] for s in (summary["momrisk_per_step"], w["per_step"])
    )
    lines.append(
        f"delta = {summary['delta']}, per-step budget = {summary['step_delta']:g}, "
        f"{summary['mc_samples']} Monte Carlo runs per plan; momrisk per-step upper >= MC - 3 stderr "
        f"(plan and warm start): {cert}; total {summary['total_wall_s']:.1f} s"
    )
    lines.append("solve s: SLSQP's warm solve, once compiled; wall s: with the model's build and the compilation")
    failed = [n for n, r in summary["methods"].items() if not r["solver_success"]]
    if failed:
        lines.append("SLSQP reported failure for: " + ", ".join(failed) + " (their final iterates are verified above)")
    return "\n".join(lines)
