"""Coupled polynomials online: Example 2 as a state model, the coupled series against the tensor rule and Monte Carlo.

Run: python benchmarks/bench_coupled.py [--degrees 48,100,200] [--batches 1,100] [--mc-samples 1000000]

Example 2 of Jasour et al. (a degree-5 polynomial coupling x1, x2, x3; K = [0.84, 1];
scaling none) with x = s + w, s in the workspace [-0.3, 0.3]^3 and w ~ U(-0.1, 0.1)^3
(`examples/problems/example2_state.toml`). Since the polynomial is not separable,
its one moving group has three shifts: the model expands E[p(z)] in all three at
once (`MomentPlan._coupled_series`), which leaves three Chebyshev vectors and one
small tensor contraction per state. For each degree this prints

- `build`: seconds of `plan` (certificates come from the cache, solved before
  timing; `plan` also builds the local support), of which the coupled series
  alone, and the peak of numpy's allocations during it (tracemalloc);
- `orders`, `kept`: the expansion's orders in (s1, s2, s3) and the floats kept (with
  cells, `G×G×G cells of` the cells' orders, `_cells`);
- `value`, `value+grad`: `jit(bounds)` and `jit(value_and_grad(upper))` per state
  for one state, `jit(vmap(...))` for a batch, the model passed as an argument;
- `old rule`: the same bounds through the per-state tensor Gauss rule
  (`coupled=False`, what such a model evaluated before), one state only, up to
  `--old-max-degree`;
- `MC`: a JAX Monte Carlo estimate of the same risk with `--mc-samples` samples per
  state, drawn once and shifted by each state (`jit`, and `lax.map` over a batch);

then, at a few states, the bounds beside a Monte Carlo estimate and its standard
error. Every function is compiled and run once before timing; each entry is the
median of repeated `time.perf_counter` timings divided by the batch size.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import momrisk_jax as mr  # noqa: E402
from momrisk_jax._moments import MomentPlan  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import Timing, load, machine, table, timing  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STATES = np.array([[0.0, 0.0, 0.0], [0.2, -0.1, 0.05], [-0.3, 0.3, -0.2]])


SERIES_SECONDS: list[float] = []
_coupled_series = MomentPlan._coupled_series


def _orders(orders, cells) -> str:
    text = "×".join(str(o) for o in orders)
    return text if cells is None else "×".join(str(c) for c in cells) + " cells of " + text


def _timed_series(self, *args, **kwargs):
    # The coupled series alone (inside `plan`, which also builds the local support).
    t = time.perf_counter()
    out = _coupled_series(self, *args, **kwargs)
    SERIES_SECONDS.append(time.perf_counter() - t)
    return out


MomentPlan._coupled_series = _timed_series


def monte_carlo_fn(problem: mr.Problem, n: int, seed: int = 0):
    """`state -> risk estimate`, with one set of `n` samples shared by every state."""
    key = jax.random.key(seed)
    samples = {v: problem.variables[v].sample(jax.random.fold_in(key, i), (n,)) for i, v in enumerate(problem.variables)}
    (c,) = problem.constraints

    def one(s):
        values = dict(samples)
        for i, v in enumerate(problem.state.variables):
            values[v] = samples[v] + s[i]
        p = c.polynomial.evaluate(values)
        return jnp.mean((p >= c.lower) & (p <= c.upper))

    return one


def time_per_state(fn, args, batch: int, budget: float = 1.0) -> Timing:
    """Seconds per state of `fn(*args)` (median and range), compiled and run once first."""
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    once = time.perf_counter() - t
    repeat = 1 if once > 10.0 else int(min(200, max(3, budget / max(once, 1e-6))))
    return timing(lambda: jax.block_until_ready(fn(*args)), repeat=repeat) / batch


def fmt(t: Timing | None) -> str:
    return "—" if t is None else t.format(1e6)


def main(argv=None) -> None:
    with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as scratch:  # the cache, removed at the end
        _main(argv, scratch)


def _main(argv, scratch: str) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", default="48,100,200")
    parser.add_argument("--batches", default="1,100")
    parser.add_argument("--mc-samples", type=int, default=1_000_000)
    parser.add_argument("--old-max-degree", type=int, default=200, help="the per-state tensor rule up to this degree")
    parser.add_argument("--check-samples", type=int, default=1_000_000, help="Monte Carlo samples of the check table")
    args = parser.parse_args(argv)
    degrees = [int(d) for d in args.degrees.split(",") if d]
    batches = [int(b) for b in args.batches.split(",") if b]
    print(f"machine: {machine()}")
    print(f"load average at start: {load()}")
    print(f"devices: {jax.devices()}\n", flush=True)
    cache = mr.CertificateCache(scratch)
    problem = mr.load_problem(ROOT / "examples/problems/example2_state.toml")
    scaling = mr.advanced.scale(problem)
    rng = np.random.default_rng(0)
    lo, hi = problem.state.low, problem.state.high
    mc_one = jax.jit(monte_carlo_fn(problem, args.mc_samples))
    mc_batch = jax.jit(lambda s: jax.lax.map(monte_carlo_fn(problem, args.mc_samples), s))
    bounds = lambda m, s: m.bounds(s)
    value_grad = lambda m, s: jax.value_and_grad(m.upper)(s)
    value1, grad1 = jax.jit(bounds), jax.jit(value_grad)
    value_n = jax.jit(jax.vmap(bounds, in_axes=(None, 0)))
    grad_n = jax.jit(jax.vmap(value_grad, in_axes=(None, 0)))
    rows, checks = [], []
    for d in degrees:
        t = time.perf_counter()
        atlases = mr.advanced.certify(scaling, d, cache=cache, method="paper")
        t_cert = time.perf_counter() - t
        SERIES_SECONDS.clear()
        tracemalloc.start()
        t = time.perf_counter()
        built = mr.advanced.plan(scaling, atlases, d)
        t_build = time.perf_counter() - t
        t_series = sum(SERIES_SECONDS)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        e = built.expectation
        coupled = e.series is not None and len(e.series.names) == 3
        model = mr.advanced.RiskModel(built)
        print(f"  d={d}: certificates {t_cert:.1f} s, build {t_build:.1f} s, of which the coupled series {t_series:.1f} s (peak {peak / 2**20:.0f} MiB), "
              f"coupled series {coupled}, orders {e.orders}, cells {e.cells}, truncation {float(e.truncation):.2e}", flush=True)
        old = None
        if d <= args.old_max_degree:
            (j,) = scaling.active
            sc, atlas = scaling.scalings[j], built.atlases[j]
            rows_ = np.concatenate([atlas.outside, atlas.inside])
            nodal = built.moments.expectation(rows_, sc.center, sc.halfwidth, coupled=False)
            old = mr.advanced.RiskModel(dataclasses.replace(built, expectation=nodal))
        for n in batches:
            states = jnp.asarray(lo + (hi - lo) * rng.uniform(size=(n, lo.size)))
            if n == 1:
                t_value = time_per_state(value1, (model, states[0]), 1)
                t_grad = time_per_state(grad1, (model, states[0]), 1)
                t_mc = time_per_state(mc_one, (states[0],), 1)
                t_old = None if old is None else time_per_state(value1, (old, states[0]), 1)
                t_old_grad = None if old is None else time_per_state(grad1, (old, states[0]), 1)
            else:
                t_value = time_per_state(value_n, (model, states), n)
                t_grad = time_per_state(grad_n, (model, states), n)
                t_mc = time_per_state(mc_batch, (states,), n)
                t_old = t_old_grad = None
            rows.append((d, n, (e.orders, e.cells), int(e.tensor.size), t_build, t_series, peak, t_value, t_grad, t_old, t_old_grad, t_mc))
            print(f"  d={d} batch={n}: value {fmt(t_value)} us, value+grad {fmt(t_grad)} us, old rule {fmt(t_old)} / "
                  f"{fmt(t_old_grad)} us, MC {fmt(t_mc)} us", flush=True)
        for s in STATES:
            b = model.bounds(jnp.asarray(s))
            p, se = mr.monte_carlo(problem, args.check_samples, seed=1, state=s)
            ok = float(b.lower) - 4 * se <= p <= float(b.upper) + 4 * se
            checks.append((d, s.tolist(), f"[{float(b.lower):.4f}, {float(b.upper):.4f}]", f"{p:.4f} ± {se:.4f}", ok))
        del model, old, built
    print(f"\nload average at end: {load()}; peak resident memory of the process "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB\n")
    print("µs per state, median (min–max) over the repeats; build: seconds of `plan` (certificates cached) "
          "and the peak of numpy's allocations during it:\n")
    head = ["d", "batch", "orders", "kept floats", "build (s)", "of it the series (s)", "build peak (MiB)", "value (µs/state)",
            "value+grad (µs/state)", "old rule value (µs/state)", "old rule value+grad (µs/state)",
            f"MC, {args.mc_samples:.0e} samples (µs/state)"]
    print(table(head, [
        (d, n, _orders(*orders), kept, f"{tb:.1f}", f"{ts:.1f}", f"{pk / 2**20:.0f}", fmt(tv), fmt(tg), fmt(to),
         fmt(tog), fmt(tm))
        for d, n, orders, kept, tb, ts, pk, tv, tg, to, tog, tm in rows
    ]))
    print(f"\nBounds beside Monte Carlo ({args.check_samples:.0e} samples, ± one standard error):\n")
    print(table(["d", "state", "bounds [lower, upper]", "MC", "bracketed (4 s.e.)"], checks))


if __name__ == "__main__":
    main()
