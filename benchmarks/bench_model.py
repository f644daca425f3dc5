"""Online cost of the risk model: time per state of the bounds and of their gradient, and peak memory.

Run: python benchmarks/bench_model.py [--degrees 20,40,88,200] [--batches 1,1000,100000]
[--noise uniform,truncnorm,mixed,belief,belief-diag]

For Example 1's obstacle `-0.1 <= -x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q <= 0.2`,
q ~ Beta(4, 4), with the rover at `x = s + w` (`examples/problems/example1_state.toml`)
for four kinds of position noise:

- `uniform`: w_i ~ U[-0.05, 0.05] (the problem file);
- `truncnorm` (alias `gaussian`): w_i ~ N(0, 0.02^2) truncated to [-0.06, 0.06];
- `mixed`: w_1 uniform as above, w_2 truncated normal as above;
- `belief`: a Gaussian belief `x = s + L xi`, xi ~ N(0, I), with the fixed lower
  triangular `L = [[0.02, 0], [0.01, 0.02]]` (correlated axes); the model is built
  for xi truncated to +-5 with `sqrt_cov_bound = 1.25 |L|` and `gaussian_tail=True`
  (the mass beyond is added to the upper bound), and `L` is passed in at every call
  (`m.bounds(s, L)`);
- `belief-diag`: the same with `L = 0.02 I` (independent axes; the zeros of
  `sqrt_cov_bound` keep x1 and x2 in separate parts of the expansion);

this prints a markdown table of the time per state of

- `value`: `jit(m.bounds)` for one state, `jit(vmap(m.bounds))` for up to 1,000, and
  `lax.map` in chunks of 1,000 above (`m.batch_bounds`), the model passed as an
  argument (a pytree, as a planner passes it: its arrays are inputs of the compiled
  program, not constants folded into it);
- `value+grad`: the same for `value_and_grad(m.upper)` with respect to the state (L
  fixed, passed in);
- `MC`: a JAX Monte Carlo estimate of the same risk with 10,000 noise samples drawn
  once and shifted by each state (for `belief`, N(0, I) samples pushed through L,
  untruncated), value only, `jit(lax.map)` in chunks of 256 states;

and `value+grad / MC`, the ratio of their medians. The Monte Carlo is timed in the model's own
process, right after the model and once more after a second timing of value+grad (the ratio is
that of the sums of the two medians each): timed in separate processes minutes apart, the same
Monte Carlo moved by up to 1.7x between kinds of noise on the shared 2 cores, which moved
the ratio as much. A correlated belief couples x1 and
x2 into one two-dimensional part, whose tensor Gauss rule has about 2 d^2 nodes per
state; the batches it would spend more than a few minutes on are not run (`LIMITS`). Every function is compiled (and
run once) before timing; each entry is the median (min–max) of repeated
`time.perf_counter` timings divided by the batch size.

**The default model, where planners call it** (`--online-degree`, 40 by default; `0`
skips it). `mr.risk_model(problem, d)` as a user builds it (the per-state cover with
the shipped certificates; for a belief `sqrt_cov_bound` and `gaussian_tail`), each
noise kind in a fresh process, prints two more tables:

- *plain `vmap` against chunking*: `jit(vmap(value_and_grad(m.upper)))` over the whole
  batch, as a user writes it, next to the best of `jit(lax.map(..., batch_size=c))`
  over the chunk sizes `--chunks`, and the Monte Carlo above; the ratios plain / best
  chunk and plain / MC (the Gaussian beliefs' rows are item 3 of issue 32);
- *a path's bounds and Jacobian in one call*: `mr.per_step_bounds(m.bounds, path)` for
  a 20-step path, jitted, with the model passed as an argument, with the model
  partitioned once (`eqx.partition`; only its arrays passed), and closed over
  (compute only); beside them the floor of any jitted call (an identity on the path)
  and the time to flatten the model's pytree.

Peak memory: each (noise, degree) runs in a fresh process, and each noise kind's
Monte Carlo in another (it does not depend on the degree; the model's process records its
peak before it times the Monte Carlo); a process runs its
batches in increasing size and reports its peak resident set size
(`resource.getrusage(RUSAGE_SELF).ru_maxrss`) after each one. So a row's "peak RSS"
is the high-water mark of the whole process up to and including that batch: the
Python and JAX runtime (printed separately as "runtime" before anything is built),
the model's build (certificate, plan), compilation, the inputs and the evaluation
(or the Monte Carlo's samples and evaluation). It is an upper bound on what that
batch needs, not the batch's own increment. Machine, versions and load are printed
first and by each process: on a shared machine the load changes the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import momrisk_jax as mr  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import Timing, load, machine, timing  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MC_SAMPLES = 10_000
# Monte Carlo holds batch x MC_SAMPLES floats per variable; this many states at a time.
MC_CHUNK = 256
# Batches above this run through `lax.map` in chunks of it (`RiskModel.batch_bounds`),
# since one `vmap` over all of them may not fit in memory.
CHUNK = 1000
NOISES = ("uniform", "truncnorm", "mixed", "belief", "belief-diag")
ALIASES = {"gaussian": "truncnorm"}
# The beliefs' square roots of the covariance (bounds: 1.25 |L|), and the truncation of xi.
BELIEF_L = {"belief": np.array([[0.02, 0.0], [0.01, 0.02]]), "belief-diag": np.diag([0.02, 0.02])}
BELIEF_K = 5.0
# The largest batch run per (noise, degree), where more would take more than a few
# minutes on 2 cores (measured, loaded: value+grad of the correlated belief about 1.5 ms
# per state at d = 88 and 20-30 ms at d = 200, where one vmap of 1,000 states would hold
# about 6 GB; of the diagonal one about 0.4 ms at d = 200).
LIMITS = {("belief", 88): 1_000, ("belief", 200): 1, ("belief-diag", 200): 10_000}


def problems() -> dict[str, mr.Problem]:
    """Example 1 with a state, for each kind of position noise (see the module docstring)."""
    uniform = mr.load_problem(ROOT / "examples/problems/example1_state.toml")
    box = uniform.variables["x1"]
    normal = mr.truncated_normal(0.0, 0.02, -0.06, 0.06)
    xi = mr.truncated_normal(0.0, 1.0, -BELIEF_K, BELIEF_K)
    noise = {"uniform": (box, box), "truncnorm": (normal, normal), "mixed": (box, normal)}
    noise.update({k: (xi, xi) for k in BELIEF_L})
    return {k: dataclasses.replace(uniform, variables={**uniform.variables, "x1": a, "x2": b}) for k, (a, b) in noise.items()}


def belief_options(noise: str) -> dict:
    """What a model of a belief is built with (`sqrt_cov_bound`, `gaussian_tail`); nothing for bounded noise."""
    return {"sqrt_cov_bound": 1.25 * np.abs(BELIEF_L[noise]), "gaussian_tail": True} if noise in BELIEF_L else {}


def build_model(noise: str, degree: int, cache, method: str = "paper") -> mr.advanced.RiskModel:
    """The state model of `noise` at `degree` (a belief model takes `sqrt_cov`)."""
    return mr.advanced.RiskModel(problems()[noise], degree, cache=cache, method=method, **belief_options(noise))


def sqrt_cov(noise: str):
    """The `L` passed with every state (`None` for bounded noise)."""
    return jnp.asarray(BELIEF_L[noise]) if noise in BELIEF_L else None


def monte_carlo_fn(problem: mr.Problem, L=None, seed: int = 0):
    """`states -> risk estimates`, with one set of noise samples shared by every state.

    With `L`, the state variables' noise is `L xi` for xi ~ N(0, I) (untruncated).
    """
    key = jax.random.key(seed)
    names = list(problem.variables)
    samples = {v: problem.variables[v].sample(jax.random.fold_in(key, i), (MC_SAMPLES,)) for i, v in enumerate(names)}
    (c,) = problem.constraints
    state_vars = problem.state.variables
    if L is not None:
        xi = jax.random.normal(jax.random.fold_in(key, len(names)), (MC_SAMPLES, len(state_vars)), jnp.float64)
        noise = xi @ jnp.asarray(L).T
        samples.update({v: noise[:, i] for i, v in enumerate(state_vars)})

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


def peak_rss_mib() -> float:
    """This process's peak resident set size so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def states_for(problem: mr.Problem, n: int, seed: int = 0) -> jax.Array:
    """`n` random states in the workspace (the same for every process with the same seed)."""
    lo, hi = problem.state.low, problem.state.high
    rng = np.random.default_rng(seed + n)
    return jnp.asarray(lo + (hi - lo) * rng.uniform(size=(n, lo.size)))


def model_fns(noise: str):
    """`{(kind, mode): fn(model, states)}` for kind value/grad, mode one/vmap/chunked."""
    L = sqrt_cov(noise)
    # L is an argument as the state is (a planner passes both); only the state is differentiated.
    bounds = lambda m, s, L: m.bounds(s, L)
    value_grad = lambda m, s, L: jax.value_and_grad(m.upper)(s, L)
    fns = {}
    for kind, f in (("value", bounds), ("grad", value_grad)):
        one = jax.jit(f)
        vmapped = jax.jit(jax.vmap(f, in_axes=(None, 0, None)))
        chunked = jax.jit(lambda m, s, L, f=f: jax.lax.map(lambda x: f(m, x, L), s, batch_size=CHUNK))
        fns[kind] = {
            "one": lambda m, s, one=one: one(m, s[0], L),
            "vmap": lambda m, s, g=vmapped: g(m, s, L),
            "chunked": lambda m, s, g=chunked: g(m, s, L),
        }
    return fns


def run_model(noise: str, degree: int, batches: list[int], cache_dir: str, method: str) -> list[dict]:
    """Times value and value+grad of one model over the batches (one process)."""
    runtime = peak_rss_mib()
    t = time.perf_counter()
    model = build_model(noise, degree, mr.CertificateCache(cache_dir), method)
    built = time.perf_counter() - t
    print(f"  {noise} d={degree}: runtime {runtime:.0f} MiB; built in {built:.1f} s, orders {model.orders}, cells {model.cells}, "
          f"load {load()}", file=sys.stderr, flush=True)
    fns, rows = model_fns(noise), []
    problem = problems()[noise]
    mc = jax.jit(monte_carlo_fn(problem, sqrt_cov(noise)))
    for n in sorted(batches):
        if n > LIMITS.get((noise, degree), n):
            continue
        states = states_for(problem, n)
        mode = "one" if n == 1 else "vmap" if n <= CHUNK else "chunked"
        t_value = time_per_state(fns["value"][mode], (model, states), n)
        t_grad = time_per_state(fns["grad"][mode], (model, states), n)
        rss = peak_rss_mib()
        # The Monte Carlo here too, alternating with value+grad: the ratio of one run.
        t_mc = time_per_state(mc, (states,), n)
        again = time_per_state(fns["grad"][mode], (model, states), n), time_per_state(mc, (states,), n)
        ratio = (t_grad.median + again[0].median) / (t_mc.median + again[1].median)
        rows.append({"n": n, "value": dataclasses.astuple(t_value), "grad": dataclasses.astuple(t_grad),
                     "mc": dataclasses.astuple(t_mc), "ratio": ratio, "rss": rss, "runtime": runtime, "load": load()})
        print(f"  {noise} d={degree} batch={n}: value {fmt(t_value)} us, value+grad {fmt(t_grad)} us "
              f"(again {fmt(again[0])}), MC {fmt(t_mc)} us (again {fmt(again[1])}), ratio {ratio:.2f}, "
              f"peak RSS {rss:.0f} MiB, load {load()}", file=sys.stderr, flush=True)
    return rows


def run_mc(noise: str, batches: list[int]) -> list[dict]:
    """Times the Monte Carlo over the batches (one process)."""
    runtime = peak_rss_mib()
    problem = problems()[noise]
    mc = jax.jit(monte_carlo_fn(problem, sqrt_cov(noise)))
    rows = []
    for n in sorted(batches):
        t_mc = time_per_state(mc, (states_for(problem, n),), n)
        rows.append({"n": n, "mc": dataclasses.astuple(t_mc), "rss": peak_rss_mib(), "runtime": runtime, "load": load()})
        print(f"  {noise} MC batch={n}: {fmt(t_mc)} us, peak RSS {rows[-1]['rss']:.0f} MiB, load {load()}",
              file=sys.stderr, flush=True)
    return rows


# The path of the latency table, and the chunk sizes tried against plain vmap.
PATH_STEPS = 20
CHUNKS = "16,64,256,1024"


def run_online(noise: str, degree: int, batches: list[int], chunks: list[int]) -> dict:
    """The default model's plain vmap against chunking and the Monte Carlo, and a path's latency (one process)."""
    # The default: nothing but what a belief needs.
    model = mr.risk_model(problems()[noise], degree, **belief_options(noise))
    L = sqrt_cov(noise)
    problem = problems()[noise]
    value_grad = lambda m, s: jax.value_and_grad(m.upper)(s, L)
    plain = jax.jit(jax.vmap(value_grad, in_axes=(None, 0)))
    chunked = {c: jax.jit(lambda m, s, c=c: jax.lax.map(lambda x: value_grad(m, x), s, batch_size=c)) for c in chunks}
    mc = jax.jit(monte_carlo_fn(problem, L))
    rows = []
    for n in sorted(b for b in batches if b > 1):
        states = states_for(problem, n)
        t_plain = time_per_state(plain, (model, states), n)
        tried = {c: time_per_state(g, (model, states), n) for c, g in chunked.items() if c < n}
        best = min(tried, key=lambda c: tried[c].median) if tried else None
        t_mc = time_per_state(mc, (states,), n)
        rows.append({"n": n, "plain": dataclasses.astuple(t_plain), "chunk": best,
                     "best": dataclasses.astuple(tried[best]) if best else None, "mc": dataclasses.astuple(t_mc)})
        print(f"  {noise} d={degree} batch={n}: plain vmap {fmt(t_plain)} us, chunks "
              + ", ".join(f"{c}: {fmt(v)}" for c, v in tried.items()) + f", MC {fmt(t_mc)} us, load {load()}",
              file=sys.stderr, flush=True)
    # A path: per-step bounds and their Jacobian, three ways of handing the model in.
    path = states_for(problem, PATH_STEPS)
    Ls = () if L is None else (jnp.broadcast_to(L, (PATH_STEPS, *L.shape)),)
    per_step = lambda m, p, *Ls: mr.per_step_bounds(m.bounds, p, *Ls)
    dynamic, static = eqx.partition(model, eqx.is_array)
    ways = {
        "argument": (jax.jit(per_step), (model, path, *Ls)),
        "partitioned": (jax.jit(lambda dyn, p, *Ls: per_step(eqx.combine(dyn, static), p, *Ls)), (dynamic, path, *Ls)),
        "closed": (jax.jit(lambda p, *Ls: per_step(model, p, *Ls)), (path, *Ls)),
        "floor": (jax.jit(lambda p: p), (path,)),
    }
    latency = {k: dataclasses.astuple(time_per_state(f, a, 1)) for k, (f, a) in ways.items()}
    leaves = jax.tree_util.tree_leaves(model)
    latency["flatten"] = dataclasses.astuple(timing(lambda: jax.tree_util.tree_flatten(model), repeat=200))
    print(f"  {noise} d={degree} path of {PATH_STEPS}: " + ", ".join(f"{k} {fmt(Timing(*v))} us" for k, v in latency.items())
          + f" ({len(leaves)} leaves), load {load()}", file=sys.stderr, flush=True)
    return {"rows": rows, "latency": latency, "leaves": len(leaves), "describe": model.describe()["cover"]}


def print_online(online: dict, degree: int) -> None:
    """The default model's two tables (see the module docstring)."""
    print(f"\nThe default model (`mr.risk_model(problem, {degree})`), value+grad of the upper bound, µs per state, "
          "median (min–max);")
    print("plain = `jit(vmap(...))` over the whole batch; best chunk = the fastest `lax.map` chunk size tried; "
          "MC as above:\n")
    print("| noise | cover | d | batch | plain vmap | best chunk (size) | MC, 10k samples | plain / best chunk | plain / MC |")
    print("|---|---|---|---|---|---|---|---|---|")
    for noise, r in online.items():
        for row in r["rows"]:
            plain, t_mc = Timing(*row["plain"]), Timing(*row["mc"])
            if row["best"] is None:
                best, ratio = "(batch too small)", ""
            else:
                b = Timing(*row["best"])
                best, ratio = f"{fmt(b)} ({row['chunk']})", f"{plain.median / b.median:.2f}"
            print(f"| {noise} | {r['describe']} | {degree} | {row['n']} | {fmt(plain)} | {best} | {fmt(t_mc)} | {ratio} | "
                  f"{plain.median / t_mc.median:.2f} |")
    print(f"\nA {PATH_STEPS}-step path, `jit` of `mr.per_step_bounds(m.bounds, path)` (bounds and Jacobian), µs per call, "
          "median (min–max):\n")
    print("| noise | d | model as argument | partitioned once | closed over (compute) | any jitted call (floor) | "
          "flatten the model | leaves |")
    print("|---|---|---|---|---|---|---|---|")
    for noise, r in online.items():
        lat = {k: fmt(Timing(*v)) for k, v in r["latency"].items()}
        print(f"| {noise} | {degree} | {lat['argument']} | {lat['partitioned']} | {lat['closed']} | {lat['floor']} | "
              f"{lat['flatten']} | {r['leaves']} |")


def child(args: list[str]) -> list[dict]:
    """Runs `bench_model.py --child ...` in a fresh process; its JSON rows."""
    proc = subprocess.run([sys.executable, __file__, "--child", *args], stdout=subprocess.PIPE, text=True)
    if proc.returncode:
        raise RuntimeError(f"bench_model.py --child {' '.join(args)} failed (exit status {proc.returncode})")
    return json.loads(proc.stdout)


def fmt(t: Timing) -> str:
    return t.format(1e6)  # µs: median (min–max)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", default="20,40,88,200")
    parser.add_argument("--batches", default="1,1000,100000")
    parser.add_argument("--noise", default=",".join(NOISES))
    parser.add_argument("--method", default="paper", choices=("paper", "atlas"), help="certificates (default paper)")
    parser.add_argument("--online-degree", type=int, default=40,
                        help="degree of the default model's tables (0: not run)")
    parser.add_argument("--online-batches", default="1000,10000", help="batches of the plain-vmap table")
    parser.add_argument("--chunks", default=CHUNKS, help="chunk sizes tried against plain vmap")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)  # internal: one process's share
    args = parser.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    if args.child:
        what, noise, *rest = args.child
        if what == "online":
            out = run_online(noise, int(rest[0]), [int(b) for b in args.online_batches.split(",")],
                             [int(c) for c in args.chunks.split(",")])
        elif what == "mc":
            out = run_mc(noise, batches)
        else:
            out = run_model(noise, int(rest[0]), batches, rest[1], args.method)
        print(json.dumps(out))
        return
    degrees = [int(d) for d in args.degrees.split(",")]
    noises = [ALIASES.get(k, k) for k in args.noise.split(",")]
    unknown = sorted(set(noises) - set(NOISES))
    if unknown:
        parser.error(f"unknown noise {unknown}; there are {list(NOISES)} (and the alias gaussian)")
    print(f"machine: {machine()}")
    print(f"load average at start: {load()}")
    print(f"devices: {jax.devices()}; method: {args.method}\n", flush=True)
    common = ["--batches", args.batches, "--method", args.method, "--online-batches", args.online_batches,
              "--chunks", args.chunks]
    rows = []
    with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as cache_dir:  # the children's cache, removed after
        for noise in noises:
            mc = {r["n"]: r for r in child(["mc", noise, *common])}
            for d in degrees:
                done = {r["n"]: r for r in child(["model", noise, str(d), cache_dir, *common])}
                rows += [(noise, d, n, done.get(n), mc[n]) for n in sorted(batches)]
    online = {noise: child(["online", noise, str(args.online_degree), *common]) for noise in noises} if args.online_degree else {}
    print(f"load average at end: {load()}\n")
    print("µs per state, median (min–max) over the repeats; MC timed in the model's process, ratio = value+grad")
    print("/ MC (medians, two alternations); peak RSS of the process up to that batch (model: one process per")
    print("noise and d, before its MC; MC: one per noise), MiB:\n")
    print("| noise | d | batch | value (µs/state) | value+grad (µs/state) | MC, 10k samples (µs/state) | "
          "value+grad / MC | peak RSS model (MiB) | peak RSS MC (MiB) | load (model) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for noise, d, n, r, m in rows:
        t_mc = Timing(*m["mc"])
        if r is None:
            print(f"| {noise} | {d} | {n} | not run (LIMITS) | not run | {fmt(t_mc)} | | | {m['rss']:.0f} | |")
            continue
        value, grad = Timing(*r["value"]), Timing(*r["grad"])
        print(f"| {noise} | {d} | {n} | {fmt(value)} | {fmt(grad)} | {fmt(Timing(*r['mc']))} | "
              f"{r['ratio']:.2f} | {r['rss']:.0f} | {m['rss']:.0f} | {r['load'].split(',')[0]} |")
    runtimes = sorted({round(r["runtime"]) for *_, r, _ in rows if r is not None})
    print(f"\nruntime alone (Python, JAX, the library imported, nothing built): {runtimes[0]}–{runtimes[-1]} MiB")
    if online:
        print_online(online, args.online_degree)


if __name__ == "__main__":
    main()
