"""What a user gets by default: `risk_model(problem, d)` with no options, against independent truths.

Run: python benchmarks/bench_default.py [--degree 40] [--cases disk-uniform,...] [--quick] [--no-build | --builds-only] [--no-pack-cases K1,K2]

Cases of every class the default must serve (issue 29, item 2), none of them a test's:

- a disk of uncertain radius (x1^2 + x2^2 <= r^2, r ~ U(0.25, 0.35)) with uniform,
  truncated-normal and Beta noise, and with a Gaussian belief x = s + L xi whose L is
  diagonal or correlated, evaluated at L = 0.7 of its bound (not one of the fractions
  the fitted certificates were sampled at);
- the paper's Example 1 quartic (uniform noise);
- the trajectory example's star and dumbbell (a diagonal Gaussian belief).

Each on a small map and on a 10 m map. For each case, states along a ray away from
the obstacle where the truth is near 1e-2, 1e-3, 1e-4 and 1e-5, and one far state.
Truths never go through the library: quadrature for the disks (bounded noise: nested
quadrature of the noise's pdf and CDF; belief: the noncentral chi-square CDF for a
diagonal L, a quadrature over xi_1 of the normal CDF of the chord in xi_2 for a
correlated one), seeded Monte Carlo with its standard error for the others. Beside
the default: `cover=Global(), certificates=Paper()` (the paper's model) and the sharp
degree-d bound with z scaled over the state's own box (an LP per state: what no
certificate on that enclosure beats). Build: cold (an empty cache, the shipped pack),
warm (again), and with no pack (the default then fits the problem's own laws), seconds
and peak memory, each in a fresh process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.integrate  # noqa: E402
import scipy.special  # noqa: E402
import scipy.stats  # noqa: E402

import momrisk_jax as mr  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1]))
from _common import machine  # noqa: E402
from bench_tightness import disk_quadrature, sharp_at, uniform_disk_truth  # noqa: E402

R = (0.25, 0.35)
SIGMA = 0.04
K_TAIL = 5.0
TARGETS = (1e-2, 1e-3, 1e-4, 1e-5)
# L's bound for the correlated belief, and the fraction of it the bounds are evaluated at.
L_CORRELATED = np.array([[0.04, 0.0], [0.025, 0.035]])
FRACTION = 0.7


@dataclasses.dataclass
class Case:
    name: str
    problem: mr.Problem
    kwargs: dict
    sqrt_cov: np.ndarray | None
    truth: object  # state -> (risk, standard error)
    direction: np.ndarray
    ray: tuple[float, float]
    half_small: float


# --- truths --------------------------------------------------------------------------------


def _noise_law(noise: str):
    if noise == "truncnorm":
        lo, hi = -3 * SIGMA, 3 * SIGMA
        mass = scipy.special.ndtr(3.0) - scipy.special.ndtr(-3.0)
        pdf = lambda w: np.exp(-0.5 * (w / SIGMA) ** 2) / (SIGMA * np.sqrt(2 * np.pi) * mass)
        cdf = lambda w: (scipy.special.ndtr(w / SIGMA) - scipy.special.ndtr(-3.0)) / mass
        return lo, hi, pdf, cdf
    # Beta(2, 3) on [-0.1, 0.1]: skewed, its density vanishing linearly and quadratically at the ends.
    a, b, lo, hi = 2.0, 3.0, -0.1, 0.1
    # In closed form: scipy.stats' frozen laws cost ~100 µs a call, the nested quadratures make ~1e5.
    norm = 1.0 / (scipy.special.beta(a, b) * (hi - lo))
    pdf = lambda w: norm * ((w - lo) / (hi - lo)) ** (a - 1) * ((hi - w) / (hi - lo)) ** (b - 1)
    cdf = lambda w: scipy.special.betainc(a, b, (w - lo) / (hi - lo))
    return lo, hi, pdf, cdf


def disk_truth_bounded(noise: str):
    if noise == "uniform":  # the disk's area in the square, in closed form
        return lambda s: (uniform_disk_truth(s, -0.1, 0.1), 0.0)
    law = _noise_law(noise)
    return lambda s: (disk_quadrature(s, *law), 0.0)


def disk_truth_belief(L: np.ndarray):
    """P(|s + L xi| <= r), xi ~ N(0, I) untruncated, r ~ U(R): over xi_1, the chord of the disk in xi_2."""
    a, b = L[:, 0], L[:, 1]

    def truth(s):
        def given_r(r):
            def inner(x1):
                # |s + a x1 + b x2|^2 <= r^2, a quadratic in x2.
                c = s + a * x1
                A, B, C = b @ b, 2 * b @ c, c @ c - r * r
                disc = B * B - 4 * A * C
                if disc <= 0:
                    return 0.0
                q = math.sqrt(disc)
                lo, hi = (-B - q) / (2 * A), (-B + q) / (2 * A)
                return math.exp(-0.5 * x1 * x1) / math.sqrt(2 * math.pi) * (scipy.special.ndtr(hi) - scipy.special.ndtr(lo))

            return scipy.integrate.quad(inner, -12, 12, epsabs=0, epsrel=1e-10, limit=400, points=[0.0])[0]

        return scipy.integrate.quad(given_r, *R, epsabs=0, epsrel=1e-9, limit=100)[0] / (R[1] - R[0]), 0.0

    return truth


def monte_carlo_truth(problem: mr.Problem, sqrt_cov, samples: int, seed: int):
    """Seeded Monte Carlo of the untruncated law (a belief's xi ~ N(0, 1)), in numpy; `(risk, stderr)`."""
    rng = np.random.default_rng(seed)
    names = problem.state.variables
    draws = {}
    for v, dist in problem.variables.items():
        if v in names and sqrt_cov is not None:
            draws[v] = rng.standard_normal(samples)
        else:
            draws[v] = np.asarray(_sample(dist, rng, samples))
    (con,) = problem.constraints
    f = jax.jit(lambda values: con.polynomial.evaluate(values))

    def truth(s):
        values = dict(draws)
        if sqrt_cov is None:
            for i, v in enumerate(names):
                values[v] = s[i] + draws[v]
        else:
            xi = np.stack([draws[v] for v in names])
            x = np.asarray(s)[:, None] + sqrt_cov @ xi
            for i, v in enumerate(names):
                values[v] = x[i]
        p = np.asarray(f({k: jnp.asarray(v) for k, v in values.items()}))
        hit = (p >= con.lower) & (p <= con.upper)
        m = hit.mean()
        return float(m), float(math.sqrt(max(m * (1 - m), 1.0 / samples) / samples))

    return truth


def _sample(dist, rng, n):
    kind = type(dist).__name__
    if kind == "Uniform":
        return rng.uniform(dist.low, dist.high, n)
    if kind == "Beta":
        return dist.low + (dist.high - dist.low) * rng.beta(dist.a, dist.b, n)
    if kind == "TruncatedNormal":
        a, b = (dist.low - dist.mean) / dist.std, (dist.high - dist.mean) / dist.std
        return scipy.stats.truncnorm.rvs(a, b, loc=dist.mean, scale=dist.std, size=n, random_state=rng)
    raise NotImplementedError(kind)


# --- cases -----------------------------------------------------------------------------------


def disk(noise: str, half: float) -> mr.Problem:
    if noise == "uniform":
        w = mr.uniform(-0.1, 0.1)
    elif noise == "truncnorm":
        w = mr.truncated_normal(0.0, SIGMA, -3 * SIGMA, 3 * SIGMA)
    elif noise == "beta":
        w = mr.beta(2.0, 3.0, -0.1, 0.1)
    else:
        w = mr.truncated_normal(0.0, 1.0, -K_TAIL, K_TAIL)
    return mr.Problem(
        variables={"x1": w, "x2": w, "r": mr.uniform(*R)},
        constraints=(mr.Constraint(mr.parse_polynomial("x1^2 + x2^2 - r^2"), -1.0, 0.0),),
        state=mr.StateSpec(("x1", "x2"), -half * np.ones(2), half * np.ones(2)),
    )


def within(problem: mr.Problem, half: float) -> mr.Problem:
    names = problem.state.variables
    return dataclasses.replace(problem, state=mr.StateSpec(names, -half * np.ones(2), half * np.ones(2)))


def cases(samples: int) -> dict[str, Case]:
    from examples.trajopt.scenario import dumbbell_obstacle, star_obstacle

    ang = np.array([math.cos(0.5), math.sin(0.5)])  # off the axes
    out = {}
    for noise in ("uniform", "truncnorm", "beta"):
        out[f"disk-{noise}"] = Case(f"disk, {noise} noise", disk(noise, 1.0), {}, None,
                                    disk_truth_bounded(noise), ang, (0.30, 0.52), 1.0)
    diag = np.diag([SIGMA, SIGMA])
    belief = {"gaussian_tail": True}
    out["disk-belief-diag"] = Case(
        "disk, diagonal belief", disk("belief", 1.0), {**belief, "sqrt_cov_bound": diag}, FRACTION * diag,
        disk_truth_belief(FRACTION * diag), ang, (0.30, 0.60), 1.0,
    )
    out["disk-belief-corr"] = Case(
        "disk, correlated belief", disk("belief", 1.0), {**belief, "sqrt_cov_bound": L_CORRELATED},
        FRACTION * L_CORRELATED, disk_truth_belief(FRACTION * L_CORRELATED), ang, (0.30, 0.65), 1.0,
    )
    ex1 = mr.load_problem(Path(__file__).parents[1] / "examples/problems/example1_state.toml")
    ex1 = within(dataclasses.replace(ex1, degree=None), 1.2)
    out["example1"] = Case("Example 1's quartic, uniform noise", ex1, {}, None,
                           monte_carlo_truth(ex1, None, samples, 1), np.array([0.0, 1.0]), (0.60, 0.70), 1.2)
    std = mr.truncated_normal(0.0, 1.0, -K_TAIL, K_TAIL)
    Lb = np.diag([0.05, 0.05])
    for name, obstacle, ray in (("star", star_obstacle((0.0, 0.0)), (0.95, 1.45)),
                                ("dumbbell", dumbbell_obstacle((0.0, 0.0), (0.0, 0.5)), None)):
        hull = np.abs(obstacle.hull).max()
        p = obstacle.problem(std, -(hull + 1.0) * np.ones(2), (hull + 1.0) * np.ones(2))
        r = ray or (0.8 * hull, hull + 0.5)
        out[name] = Case(f"{name} (trajopt), diagonal belief", p, {**belief, "sqrt_cov_bound": Lb}, FRACTION * Lb,
                         monte_carlo_truth(p, FRACTION * Lb, samples, 2), np.array([1.0, 0.0]), r, hull + 1.0)
    return out


# --- the study -----------------------------------------------------------------------------


def pick_states(case: Case, scan: int) -> list[tuple[str, np.ndarray]]:
    """States on the ray whose truth is nearest each target (log-interpolated on a scan), and one far."""
    ts = np.linspace(*case.ray, scan)
    risks = np.array([case.truth(t * case.direction)[0] for t in ts])
    picked = []
    for target in TARGETS:
        ok = np.flatnonzero(risks > 0)
        if not len(ok):
            break
        k = ok[np.argmin(np.abs(np.log(risks[ok]) - math.log(target)))]
        t = ts[k]
        # Where the risk falls past the target between two scan points (a bounded law's
        # edge drops it from 1e-3 to 0 within one step), bisect on the truth.
        after = np.flatnonzero((ts > t) & (risks < target))
        if risks[k] > 3 * target and len(after):
            lo, hi = t, ts[after[0]]
            for _ in range(20):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if case.truth(mid * case.direction)[0] > target else (lo, mid)
            t = lo
        picked.append((f"{target:.0e}", t * case.direction))
    picked.append(("far", (case.ray[1] + 0.3) * case.direction))
    return picked


def study(case: Case, degree: int, maps: dict[str, float], scan: int) -> list[dict]:
    rows = []
    states = pick_states(case, scan)
    truths = {label: case.truth(s) for label, s in states}
    for map_name, scale_ in maps.items():
        half = case.half_small * scale_
        problem = within(case.problem, half)
        default = mr.risk_model(problem, degree, **case.kwargs)
        paper = mr.risk_model(problem, degree, cover=mr.Global(), certificates=mr.Paper(), **case.kwargs)
        L = None if case.sqrt_cov is None else jnp.asarray(case.sqrt_cov)
        up = jax.jit(lambda m, s: m.upper(s, L) if L is not None else m.upper(s))
        tail = float(mr.advanced.gaussian_tail_mass([K_TAIL, K_TAIL])) if case.sqrt_cov is not None else 0.0
        for label, s in states:
            t, se = truths[label]
            # (bench_tightness's LP takes L's diagonal: the yardstick only where L is diagonal.)
            diagonal = case.sqrt_cov is None or np.count_nonzero(case.sqrt_cov - np.diag(np.diag(case.sqrt_cov))) == 0
            sharp = sharp_at(case.problem, s, case.sqrt_cov, degree, **case.kwargs) if diagonal else math.nan
            rows.append({
                "case": case.name, "map": map_name, "target": label, "state": [round(float(x), 5) for x in s],
                "truth": t, "stderr": se, "default": float(up(default, jnp.asarray(s))),
                "paper": float(up(paper, jnp.asarray(s))), "sharp": float(sharp), "tail": tail,
                "model": default.describe()["model"],
            })
    return rows


def build_times(name: str, degree: int, no_pack: bool = True) -> dict:
    """Builds of the default model, each in a fresh process: from an empty cache with the
    shipped pack ("cold"), again ("warm"), and (`no_pack`) from an empty cache with no
    pack, where the default falls back to fitting the problem's own laws ("no pack")."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as cache:
        for when in ("cold", "warm"):
            out[when] = _build_in_process(name, degree, cache, pack=True)
    if no_pack:
        with tempfile.TemporaryDirectory(prefix="momrisk-bench-") as cache:
            out["no pack"] = _build_in_process(name, degree, cache, pack=False)
    return out


def _build_in_process(name: str, degree: int, cache: str, pack: bool) -> dict:
    cmd = [sys.executable, __file__, "--build-one", name, "--degree", str(degree), "--cache", cache]
    res = subprocess.run(cmd + ([] if pack else ["--no-pack"]), capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _peak_gb() -> float:
    # This process's own high-water mark (VmHWM: reset by exec), not ru_maxrss, which a
    # child started by fork + exec inherits from its parent (here: the benchmark, GBs).
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1e6
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def build_one(name: str, degree: int, cache: str, pack: bool = True) -> None:
    case = cases(1000)[name]
    store = mr.CertificateCache(cache) if pack else mr.CertificateCache(cache, read_only=())
    t = time.perf_counter()
    model = mr.risk_model(case.problem, degree, cache=store, **case.kwargs)
    seconds = time.perf_counter() - t
    print(json.dumps({"seconds": seconds, "peak_gb": _peak_gb(),
                      "certificates": type(model.strategy[1]).__name__, "stats": store.stats()}))


def ratio(row: dict, key: str) -> str:
    if math.isnan(row[key]):
        return "n/a"
    if row["target"] == "far":
        return f"{row[key] - row['tail']:.1e}"
    return f"{row[key] / row['truth']:.3g}" if row["truth"] > 0 else "inf"


def table(rows: list[dict]) -> str:
    head = "| case | map | target | truth | default | default / truth | paper / truth | sharp / truth |\n|---|---|---|---|---|---|---|---|"
    lines = [head]
    for r in rows:
        truth = f"{r['truth']:.3g}" + (f" ± {r['stderr']:.1g}" if r["stderr"] else "")
        lines.append(f"| {r['case']} | {r['map']} | {r['target']} | {truth} | {r['default']:.3g} | "
                     f"**{ratio(r, 'default')}** | {ratio(r, 'paper')} | {ratio(r, 'sharp')} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degree", type=int, default=40)
    parser.add_argument("--cases", default=None, help="comma-separated case keys (default: all)")
    parser.add_argument("--quick", action="store_true", help="fewer samples and scan points, the small map only")
    parser.add_argument("--maps", default="small,10 m", help="which maps (default both: small,10 m)")
    parser.add_argument("--no-build", action="store_true", help="skip the cold/warm build timings")
    parser.add_argument("--builds-only", action="store_true", help="only the cold/warm build timings")
    parser.add_argument("--no-pack-cases", default="disk-uniform,disk-belief-diag",
                        help="the cases also built with no shipped pack (default: two disks; '' for none)")
    parser.add_argument("--build-one", help=argparse.SUPPRESS)
    parser.add_argument("--cache", help=argparse.SUPPRESS)
    parser.add_argument("--no-pack", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.build_one:
        build_one(args.build_one, args.degree, args.cache, pack=not args.no_pack)
        return {}
    samples, scan = (200_000, 12) if args.quick else (4_000_000, 40)
    maps = {m: (1.0 if m == "small" else None) for m in (["small"] if args.quick else args.maps.split(","))}
    all_cases = cases(samples)
    chosen = args.cases.split(",") if args.cases else list(all_cases)
    print(f"machine: {machine()}\ndegree: {args.degree}\n")
    rows, builds = [], {}
    for key in chosen:
        case = all_cases[key]
        sizes = {m: (1.0 if s == 1.0 else 5.0 / case.half_small) for m, s in maps.items()}
        t = time.perf_counter()
        if not args.builds_only:
            mine = study(case, args.degree, sizes, scan)
            rows += mine
            # Each case's rows as they come (the whole table again at the end).
            print(table(mine).split("\n", 2)[2], flush=True)
        print(f"{key}: {time.perf_counter() - t:.0f} s", flush=True)
        if not args.no_build:
            builds[key] = build_times(key, args.degree, no_pack=key in args.no_pack_cases.split(","))
    if rows:
        print("\n" + table(rows))
    if builds:
        print("\nBuilds of the default model at d = %d, each in a fresh process: cold (an empty cache, the "
              "shipped pack), warm (again), and with no pack (an empty cache, `read_only=()`: the default "
              "then fits the problem's own laws)." % args.degree)
        print("\n| case | certificates | cold s | cold peak GB | warm s | warm peak GB | no pack: certificates | no pack s | no pack peak GB |\n|---|---|---|---|---|---|---|---|---|")
        for key, b in builds.items():
            n = b.get("no pack")
            tail = f"{n['certificates']} | {n['seconds']:.1f} | {n['peak_gb']:.2f}" if n else "- | - | -"
            print(f"| {key} | {b['cold']['certificates']} | {b['cold']['seconds']:.1f} | {b['cold']['peak_gb']:.2f} | "
                  f"{b['warm']['seconds']:.1f} | {b['warm']['peak_gb']:.2f} | {tail} |")
    return {"rows": rows, "builds": builds}


if __name__ == "__main__":
    main()
