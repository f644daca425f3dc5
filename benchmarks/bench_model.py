"""Online cost of the risk model: time per state of the bounds and of their gradient.

Run: python benchmarks/bench_model.py [--degrees 20,40,88] [--batches 1,100,10000] [--noise uniform,gaussian]

For Example 1's obstacle `-0.1 <= -x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q <= 0.2`,
q ~ Beta(4, 4), with the rover at x = s + w for uniform noise w ~ U[-0.05, 0.05]^2
(`examples/problems/example1_state.toml`) and for truncated-Gaussian noise
w_i ~ N(0, 0.02^2) truncated to [-0.06, 0.06], this prints a markdown table of the
time per state of

- `value`: `jit(vmap(lambda m, s: m.bounds(s)))` with the model passed as an
  argument (one state: `jit` alone; more than 1,000: `m.batch_bounds` in chunks
  of 1,000);
- `value+grad`: the same for `value_and_grad(m.upper)` (likewise `lax.map` in
  chunks of 1,000 for more than 1,000 states);
- `MC`: a JAX Monte Carlo estimate of the same risk with 10,000 noise samples
  drawn once and shifted by each state (value only), `jit(vmap(...))` in chunks;

for batches of 1, 100 and 10,000 random states in the workspace. Every function is
compiled (and run once) before timing; each entry is the median of repeated
`time.perf_counter` timings divided by the batch size. Machine, versions and load
are printed first: on a shared machine the load changes the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import momrisk_jax as mr  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import Timing, machine, timing  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MC_SAMPLES = 10_000
# Monte Carlo holds batch x MC_SAMPLES floats per variable; this many states at a time.
MC_CHUNK = 256
# Batches above this run through `lax.map` in chunks of it (`RiskModel.batch_bounds`),
# since one `vmap` over all of them may not fit in memory.
CHUNK = 1000


def problems() -> dict[str, mr.Problem]:
    """Example 1 with a state, for uniform and for truncated-Gaussian position noise."""
    uniform = mr.load_problem(ROOT / "examples/problems/example1_state.toml")
    noise = mr.truncated_normal(0.0, 0.02, -0.06, 0.06)
    gaussian = dataclasses.replace(uniform, variables={**uniform.variables, "x1": noise, "x2": noise})
    return {"uniform": uniform, "gaussian": gaussian}


def monte_carlo_fn(problem: mr.Problem, seed: int = 0):
    """`states -> risk estimates`, with one set of noise samples shared by every state."""
    key = jax.random.key(seed)
    names = list(problem.variables)
    samples = {v: problem.variables[v].sample(jax.random.fold_in(key, i), (MC_SAMPLES,)) for i, v in enumerate(names)}
    (c,) = problem.constraints
    state_vars = problem.state.variables

    def one(s):
        values = dict(samples)
        for i, v in enumerate(state_vars):
            values[v] = samples[v] + s[i]
        p = c.polynomial.evaluate(values)
        return jnp.mean((p >= c.lower) & (p <= c.upper))

    return lambda states: jax.lax.map(one, states, batch_size=MC_CHUNK)


def time_per_state(fn, args, batch: int) -> Timing:
    """Seconds per state of `fn(*args)` (median and range), compiled and run once first."""
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    once = time.perf_counter() - t
    # About a second of timing per entry, between 3 and 200 runs (1 when one takes > 10 s).
    repeat = 1 if once > 10.0 else int(min(200, max(3, 1.0 / max(once, 1e-6))))
    return timing(lambda: jax.block_until_ready(fn(*args)), repeat=repeat) / batch


def fmt(t: Timing) -> str:
    return t.format(1e6)  # µs: median (min–max)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", default="20,40,88")
    parser.add_argument("--batches", default="1,100,10000")
    parser.add_argument("--noise", default="uniform,gaussian")
    parser.add_argument("--method", default="paper", choices=("paper", "atlas"), help="certificates (default paper)")
    args = parser.parse_args(argv)
    degrees = [int(d) for d in args.degrees.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    print(f"machine: {machine()}")
    print(f"load average at start: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"devices: {jax.devices()}; method: {args.method}\n")
    cache = mr.CertificateCache(tempfile.mkdtemp(prefix="momrisk-bench-"))
    rng = np.random.default_rng(0)
    rows = []
    for noise in args.noise.split(","):
        problem = problems()[noise]
        lo, hi = problem.state.low, problem.state.high
        mc = jax.jit(monte_carlo_fn(problem))
        for d in degrees:
            model = mr.RiskModel(problem, d, cache=cache, method=args.method)
            # The model is an argument (a pytree), as a planner passes it: its arrays
            # are inputs of the compiled program, not constants folded into it.
            bounds = lambda m, s: m.bounds(s)
            value_grad = lambda m, s: jax.value_and_grad(m.upper)(s)
            value1, grad1 = jax.jit(bounds), jax.jit(value_grad)
            value = jax.jit(jax.vmap(bounds, in_axes=(None, 0)))
            grad = jax.jit(jax.vmap(value_grad, in_axes=(None, 0)))
            value_chunked = jax.jit(lambda m, s: m.batch_bounds(s, chunk_size=CHUNK))
            grad_chunked = jax.jit(lambda m, s: jax.lax.map(lambda x: value_grad(m, x), s, batch_size=CHUNK))
            for n in batches:
                states = jnp.asarray(lo + (hi - lo) * rng.uniform(size=(n, lo.size)))
                if n == 1:
                    t_value = time_per_state(value1, (model, states[0]), 1)
                    t_grad = time_per_state(grad1, (model, states[0]), 1)
                elif n <= CHUNK:
                    t_value, t_grad = time_per_state(value, (model, states), n), time_per_state(grad, (model, states), n)
                else:
                    t_value = time_per_state(value_chunked, (model, states), n)
                    t_grad = time_per_state(grad_chunked, (model, states), n)
                t_mc = time_per_state(mc, (states,), n)
                rows.append((noise, d, n, t_value, t_grad, t_mc))
                print(f"  {noise} d={d} batch={n}: value {fmt(t_value)} us, value+grad {fmt(t_grad)} us, MC {fmt(t_mc)} us", flush=True)
    print(f"\nload average at end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}\n")
    print("µs per state, median (min–max) over the repeats:\n")
    print("| noise | d | batch | value (µs/state) | value+grad (µs/state) | MC, 10k samples (µs/state) |")
    print("|---|---|---|---|---|---|")
    for noise, d, n, t_value, t_grad, t_mc in rows:
        print(f"| {noise} | {d} | {n} | {fmt(t_value)} | {fmt(t_grad)} | {fmt(t_mc)} |")


if __name__ == "__main__":
    main()
