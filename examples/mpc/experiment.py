"""The study: real-time figures of each planner and risk method, and closed-loop statistics.

`realtime` runs one episode through the jitted control step in a Python loop (as a
robot would call it) and times each call after the first; `closed_loop` runs a batch of
episodes as one compiled program and summarises them (`summarise`).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats
from tqdm.auto import tqdm

from . import loop
from .planners import FALLBACK, WARM
from .risk import StepRisk
from .scenario import Scenario

# Within this distance of the goal (m) the robot has arrived.
ARRIVED = 0.25


def compiled_step(scenario: Scenario, planner):
    """`jit(control_step)` for one scenario and planner; `.traces` counts its compilations."""
    traces = []

    def step(risk, state, key):
        traces.append(1)
        return loop.control_step(scenario, planner, risk, state, key)

    jitted = jax.jit(step)
    jitted.traces = traces
    return jitted


def realtime(scenario: Scenario, planner, risk: StepRisk, seed: int = 0) -> dict:
    """Median and 95th percentile of the warm re-plan (one control step), over one episode.

    **Returns:** `{"median_ms", "p95_ms", "first_call_s", "steps", "traces"}`; `traces`
    is the number of compilations over the episode (1: no re-compilation after the first step).
    """
    step = compiled_step(scenario, planner)
    state = loop.initial_state(scenario, jax.random.key(seed))
    keys = jax.random.split(jax.random.key(seed + 1), scenario.steps)
    t0 = time.perf_counter()
    state, rec = step(risk, state, keys[0])
    jax.block_until_ready(rec)
    first = time.perf_counter() - t0
    times = []
    for k in keys[1:]:
        t0 = time.perf_counter()
        state, rec = step(risk, state, k)
        jax.block_until_ready(rec)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "first_call_s": first, "steps": len(times), "traces": len(step.traces)}


def closed_loop(scenario: Scenario, planner, risk: StepRisk, n: int, *, seed: int = 0, chunk: int = 100,
                progress: bool = True) -> loop.Record:
    """`n` episodes, `chunk` at a time through one compiled program; the records, batch axis first."""
    run = jax.jit(lambda r, keys: loop.episodes(scenario, planner, r, keys))
    keys = jax.random.split(jax.random.key(seed), n)
    parts = []
    for a in tqdm(range(0, n, chunk), desc=f"{type(planner).__name__}/{risk.name}", disable=not progress,
                  unit="chunk"):
        part = keys[a : a + chunk]
        # The last chunk padded to the same size: one compilation for all of them.
        padded = jnp.concatenate([part, keys[: chunk - len(part)]]) if len(part) < chunk else part
        out = run(risk, padded)
        parts.append(jax.tree.map(lambda v: np.asarray(v)[: len(part)], out))
    return jax.tree.map(lambda *v: np.concatenate(v), *parts)


def summarise(scenario: Scenario, records: loop.Record) -> dict:
    """Collision rate (exact 95 % interval) against the certified episode bound, cost and failures.

    `episode_bound` is the mean over episodes of $\\sum_t r_{1,t}$, the upper bounds of the
    steps taken, with its standard error: it bounds the probability of a collision in
    an episode (`loop`'s docstring), so a rate above it, beyond its interval, is a bug.
    """
    n = records.collision.shape[0]
    collided = records.collision.any(axis=1)
    hits = int(collided.sum())
    ci = scipy.stats.binomtest(hits, n).proportion_ci(0.95, method="exact")
    step_sum = np.nansum(records.risk, axis=1)
    positions = records.robot[..., :2]
    dist = np.linalg.norm(positions - np.asarray(scenario.goal), axis=-1)
    arrived = dist < ARRIVED
    first = np.where(arrived.any(axis=1), arrived.argmax(axis=1), -1)
    legs = np.linalg.norm(np.diff(positions, axis=1), axis=-1)
    lengths = np.array([legs[i, : f].sum() if f > 0 else np.nan for i, f in enumerate(first)])
    return {
        "episodes": n,
        "collisions": hits,
        "collision_rate": hits / n,
        "collision_rate_95ci": [float(ci.low), float(ci.high)],
        "episode_bound": float(step_sum.mean()),
        "episode_bound_se": float(step_sum.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
        "step_risk_limit": scenario.step_risk,
        "max_step_bound": float(np.nanmax(records.risk)),
        "arrived": float(arrived.any(axis=1).mean()),
        "time_to_goal_s": float(np.nanmean(np.where(first >= 0, first * scenario.dt, np.nan))),
        "path_length_m": float(np.nanmean(lengths)),
        "replans": int(records.status.size),
        "replans_warm": int((records.status == WARM).sum()),
        "replans_failed": int((records.status == FALLBACK).sum()),
        "episodes_failed": int((records.status == FALLBACK).any(axis=1).sum()),
        # Failed re-plans whose applied step itself broke the per-step limit (a fallback
        # can still meet the limits: braking hard often does).
        "steps_over_limit": int((records.risk > scenario.step_risk * (1 + 1e-6)).sum()),
    }


def tables(summary: dict) -> str:
    """The study's `summary.json` as markdown: the machine, the real-time table and the closed-loop table."""
    m, sc = summary["machine"], summary["scenario"]
    out = [
        f"Written by `{summary['command']}` on {summary['date']}; {m['processor'] or m['platform']}, "
        f"{m.get('cores', '?')} cores, "
        f"{m['device']}, Python {m['python']}, jax {m['jax']}; {summary['wall_s']:.0f} s in all.",
        "",
        f"Horizon N = {sc['horizon']} steps of {sc['dt']} s, episodes of {sc['steps']} steps; limits: "
        f"{sc['step_risk']} per step, {sc['horizon_risk']} over the horizon; certified degree {sc['degree']}, "
        f"{sc['sigmas']}σ truncation (its tail mass is in every bound); MPPI: {sc['rollouts']} rollouts.",
        "",
        "**Warm re-plan** (one jitted control step, called once per step from Python, after the first call):",
        "",
        "| planner / risk | median (ms) | 95th percentile (ms) | first call (s) | traces |",
        "| --- | --- | --- | --- | --- |",
    ]
    for key, r in summary["realtime"].items():
        out.append(f"| {key} | {r['median_ms']:.1f} | {r['p95_ms']:.1f} | {r['first_call_s']:.1f} | {r['traces']} |")
    out += [
        "",
        "**Closed loop** (independent obstacle paths, sizes, measurement and robot noise per episode; the "
        "episode bound is the mean of the certified bounds of the steps taken, summed over the episode, "
        "which bounds the probability that an episode collides; for `sampled` it is an estimate):",
        "",
        "| planner / risk | episodes | collisions | rate, 95 % interval | episode bound ± SE | largest step bound "
        "| arrived | time to goal (s) | path (m) | failed re-plans (episodes) | steps taken over the limit "
        "| re-plans holding the last plan |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, s in summary["closed_loop"].items():
        lo, hi = s["collision_rate_95ci"]
        out.append(
            f"| {key} | {s['episodes']} | {s['collisions']} | {s['collision_rate']:.4f} [{lo:.4f}, {hi:.4f}] "
            f"| {s['episode_bound']:.4f} ± {s['episode_bound_se']:.4f} | {s['max_step_bound']:.2e} "
            f"| {s['arrived']:.1%} | {s['time_to_goal_s']:.2f} | {s['path_length_m']:.2f} "
            f"| {s['replans_failed']} ({s['episodes_failed']}) | {s['steps_over_limit']} "
            f"| {s['replans_warm']} of {s['replans']} |"
        )
    return "\n".join(out) + "\n"
