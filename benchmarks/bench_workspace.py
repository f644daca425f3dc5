"""Tight at any workspace size: RiskModel (one scaling) vs TiledModel (tiles) vs LocalModel, 2 m and 10 m workspaces.

Run: python benchmarks/bench_workspace.py [--degree 40] [--noise uniform,truncnorm,belief] [--kinds K,...] [--quick]

The disk obstacle of `bench_tightness.py` (x1^2 + x2^2 <= r^2, r ~ U(0.25, 0.35)),
with uniform, truncated-normal or Gaussian-belief position noise, in a 2 m x 2 m
and in a 10 m x 10 m workspace. For states on two rays moving away from the
obstacle (along x1, and at 30 degrees, which crosses the tiles off their grid),
each model's upper bound (RiskModel with the paper's certificate; TiledModel with the paper's certificate per
tile, 2 m only; TiledModel with its default fitted certificates; LocalModel, z scaled
over each state's own range, fitted grid certificates; TiledModel(method="local"),
tiles an eighth of the state's box wide whose certificates are composed from
LocalModel's grid; the same with tiles a quarter wide, not run by default) is compared with
the independent quadrature truth of
`bench_tightness.truth`: the worst upper / truth per risk band, beside the sharp
degree-d bound with z scaled over each state's own box (an LP per state, the best
any certificate on that enclosure can do with these moments). Far from the
obstacle (states where the truth is 0, or below 1e-12 for the belief) the worst
upper bound is shown, minus the Gaussian tail mass for the belief. Also the
build time (certificates solved into a fresh cache) and the online cost: value
and gradient of the upper bound, µs per state in a batch of 10,000 (`lax.map` in
chunks of 1,000, compiled first, median of repeats).
"""

from __future__ import annotations

import dataclasses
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
from _common import load, machine  # noqa: E402
from bench_model import time_per_state  # noqa: E402
from bench_tightness import BANDS, SIGMA, arguments, disk_problem, sharp_at, truth  # noqa: E402

WORKSPACES = {"2 m": 1.0, "10 m": 5.0}
# The models compared; the paper's tiles in the 2 m workspace only (they too are the same in both).
KINDS = (
    ("RiskModel", lambda *a, **k: mr.advanced.RiskModel(*a, method="paper", **k)),
    ("TiledModel (paper)", lambda *a, **k: mr.advanced.TiledModel(*a, method="paper", **k)),
    ("TiledModel", mr.advanced.TiledModel),
    ("LocalModel", mr.advanced.LocalModel),
    ("TiledModel (local)", lambda *a, **k: mr.advanced.TiledModel(*a, method="local", **k)),
    # Tiles twice as wide (a quarter of the state's box; the default until 2026-12-13).
    ("TiledModel (local w/4)", lambda p, *a, **k: mr.advanced.TiledModel(p, *a, method="local", width=tile_quarter(p, **k), **k)),
)
FAR = [np.array([0.9, -0.8]), np.array([-0.7, 0.9]), np.array([4.5, -3.0]), np.array([-4.0, 4.8])]
BATCH, CHUNK = 10_000, 1000


def tile_quarter(problem: mr.Problem, **kwargs) -> np.ndarray:
    kwargs.pop("cache", None)
    return mr.advanced.tile_width(problem, **kwargs) / 4


def within(problem: mr.Problem, half: float) -> mr.Problem:
    return dataclasses.replace(problem, state=mr.StateSpec(("x1", "x2"), -half * np.ones(2), half * np.ones(2)))


def main(argv=None) -> None:
    with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as scratch:  # the cache, removed at the end
        _main(argv, scratch)


def _main(argv, scratch: str) -> None:
    kinds = tuple(k for k, _ in KINDS)
    args = arguments(__doc__, "fewer states, no timing", argv, kinds=kinds, default_kinds=kinds[:-1])
    chosen = args.kinds.split(",")
    d = args.degree
    print(f"machine: {machine()}")
    print(f"load average at start: {load()}\n")
    cache = mr.CertificateCache(scratch)
    bands, far_rows, cost_rows = [], [], []
    for noise in args.noise.split(","):
        problem, kwargs = disk_problem(noise)
        L = np.diag([SIGMA, SIGMA]) if noise == "belief" else None
        reach = 0.35 + (0.1 if noise == "uniform" else (3 * SIGMA if noise == "truncnorm" else 6 * SIGMA))
        xs = np.linspace(0.2, reach + 0.05, 10 if args.quick else 30)
        ray = [x * np.array([1.0, 0.0]) for x in xs] + [x * np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)]) for x in xs]
        truths = np.array([truth(noise, s) for s in ray])
        ups = {}
        for name, half in WORKSPACES.items():
            p = within(problem, half)
            for kind, build in KINDS:
                if kind not in chosen or (kind == "TiledModel (paper)" and name != "2 m"):
                    continue
                t = time.perf_counter()
                model = build(p, d, cache=cache, **kwargs)
                built = time.perf_counter() - t
                f = jax.jit(lambda m, s: m.bounds(s, L))
                both = [f(model, jnp.asarray(s)) for s in ray]
                up, low = (np.array([float(getattr(b, k)) for b in both]) for k in ("upper", "lower"))
                assert np.all(up >= truths - 1e-9) and np.all(low <= truths + 1e-9), (noise, name, kind)
                ups[name, kind] = up
                tail = float(model.tail_mass)
                far = [s for s in FAR if np.all(np.abs(s) <= half)]
                far_up = max(float(f(model, jnp.asarray(s)).upper) - tail for s in far)
                tiles = f"{model.size[0]} ({model.size[1]} non-trivial)" if kind.startswith("TiledModel") else "—"
                far_rows.append((noise, name, kind, tiles, f"{built:.1f}", f"{far_up:.1e}"))
                if not args.quick:
                    rng = np.random.default_rng(0)
                    states = jnp.asarray(rng.uniform(-half, half, size=(BATCH, 2)))
                    vg = jax.value_and_grad(lambda s, m: m.upper(s, L))
                    g = jax.jit(lambda m, s: jax.lax.map(lambda x: vg(x, m), s, batch_size=CHUNK))
                    cost_rows.append((noise, name, kind, time_per_state(g, (model, states), BATCH).format(1e6)))
                print(f"  {noise} {name} {kind}: built in {built:.1f} s", flush=True)
        # The yardstick (not in --quick): the sharp degree-d bound with z scaled over the
        # state's own box, an LP per state in a band.
        banded = (truths >= BANDS[-2][0]) & (truths < BANDS[0][1])
        ups["sharp", "state's own box"] = np.array(
            [sharp_at(problem, s, L, d, **kwargs) if b and not args.quick else np.nan for s, b in zip(ray, banded)]
        )
        for lo, hi in BANDS[:-1]:
            sel = (truths >= lo) & (truths < hi)
            if sel.any():
                worst = [f"{np.max(ups[k][sel] / truths[sel]):.3g}" for k in ups]
                bands.append((noise, f"[{lo:.0e}, {hi:.0e})", int(sel.sum()), *worst))
    keys = [f"{kind}, {name}" for name, kind in ups]
    print(f"\nload average at end: {load()}\n")
    print(f"## Worst upper / truth per risk band (d = {d}; two rays of states)\n")
    print("| noise | true risk | states | " + " | ".join(keys) + " |")
    print("|---|---|---|" + "---|" * len(keys))
    for row in bands:
        print("| " + " | ".join(map(str, row)) + " |")
    print(f"\n## Far from the obstacle, build time (d = {d})\n")
    print("| noise | workspace | model | tiles | build (s) | worst far-field upper (minus tail mass) |")
    print("|---|---|---|---|---|---|")
    for row in far_rows:
        print("| " + " | ".join(row) + " |")
    if cost_rows:
        print(f"\n## Online: value + gradient of the upper bound, µs per state, batch {BATCH:,} (d = {d})\n")
        print("| noise | workspace | model | µs per state, median (min–max) |")
        print("|---|---|---|---|")
        for row in cost_rows:
            print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
