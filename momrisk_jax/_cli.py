"""The `momrisk` command line: certified bounds, Monte Carlo estimates, offline certificates.

```
momrisk bounds FILE [--degree D] [--state S1,S2,...] [--json]
momrisk mc FILE [--samples N] [--seed S] [--state S1,S2,...] [--json]
momrisk fit --lower L --upper U --degree D --out FILE [--formulation lp|sos] [--force]
momrisk cache info [--dir DIR] [--json]
momrisk cache prune [--dir DIR] [--max-bytes N | --older-than DAYS | --all] [--dry-run]
```

Exit status: 0 on success; 2 for bad input (`MomriskError`, usage errors); 1 when
the solver fails or on an internal error. Every failure is one line
`error: <message>` on stderr; warnings are lines `warning: <message>`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
import traceback
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax

from ._errors import MomriskError, SolverError

PROG = "momrisk"


class _UsageError(Exception):
    pass


class _ArgumentParser(argparse.ArgumentParser):
    # argparse would print the usage and exit; we want one `error:` line like
    # every other failure, so report through main() instead.
    def error(self, message):
        raise _UsageError(f"{message} (see '{self.prog} --help')")


def _one_line(text: str) -> str:
    return " ".join(text.split("\n")).strip()


# --- argument types: argparse turns their errors into `argument --x: ...` ---------


def _degree(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def _samples(text: str) -> int:
    # Accept 1e6 as well as 1000000: sample counts are naturally written that way.
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not (math.isfinite(value) and value >= 1 and value.is_integer()):
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1 such as 1000000 or 1e6, got {text!r}")
    return int(value)


def _seed(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


# Options whose value may be a negative number that argparse would take for an
# option (it only recognises plain ones such as -0.5, not -1e-3 or -0.1,0.2).
_NUMERIC_OPTIONS = ("--state", "--lower", "--upper")
_NEGATIVE = re.compile(r"-[0-9.]")


def _attach_negative_values(argv: list[str]) -> list[str]:
    out = []
    i = 0
    while i < len(argv):
        if argv[i] in _NUMERIC_OPTIONS and i + 1 < len(argv) and _NEGATIVE.match(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _state(problem, text: str | None):
    """The `--state` value checked against the problem's `[state]` table."""
    if text is None:
        return problem.validate_state(None, name="--state")
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise MomriskError(f"--state must be comma-separated numbers such as 0.1,-0.5, got {text!r}") from None
    return problem.validate_state(values, name="--state")


# --- the commands: each returns what to print on stdout --------------------------


def _plain(value):
    # numpy and JAX scalars/arrays (e.g. np.int64 in a summary) as plain JSON values.
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _unbounded_as_null(value):
    # A one-sided constraint's missing end is -inf or inf, which JSON cannot hold: null.
    if isinstance(value, dict):
        return {k: _unbounded_as_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_unbounded_as_null(v) for v in value]
    return None if isinstance(value, float) and math.isinf(value) else value


def _print_json(result: dict) -> str:
    # allow_nan=False: the output must be valid JSON for whatever reads it.
    return json.dumps(_unbounded_as_null(result), indent=2, allow_nan=False, default=_plain)


def _table(rows: list[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


def _state_row(problem, state) -> list[tuple[str, str]]:
    if state is None:
        return []
    return [("state", ", ".join(f"{v} = {s:g}" for v, s in zip(problem.state.variables, state)))]


def _run_bounds(args) -> str:
    from ._problem import load_problem

    problem = load_problem(args.file)
    state = _state(problem, args.state)
    from ._model import RiskModel, certify, plan  # after the cheap checks: it pulls in the solver side
    from ._scaling import scale
    from ._validation import check_degree

    if args.degree is None and problem.degree is None:
        raise MomriskError("degree: not given; set `degree` in the problem file or pass degree=/--degree")
    degree = check_degree(problem.degree if args.degree is None else args.degree)
    certificates = _certificates(args)
    if certificates == "sharp":
        # The yardstick: the global scaling's plan and an LP for its own moments.
        scaling = scale(problem)
        built = plan(scaling, certify(scaling, degree, method="fitted"), degree)
        # The state was checked above, so the bounds are for it: throw=True only guards that.
        bounds = RiskModel(built).bounds(state, throw=True)
        lower, upper = _sharp(built, state, float(bounds.lower), float(bounds.upper))
        info = built.describe()
    else:
        from ._build import Canonical, Fitted, Paper, risk_model

        family = {"default": None, "canonical": Canonical(), "fitted": Fitted(), "paper": Paper()}[certificates]
        model = risk_model(problem, degree, certificates=family)
        bounds = model.bounds(state, throw=True)
        lower, upper = float(bounds.lower), float(bounds.upper)
        info = model.describe()
        certificates = type(model.strategy[1]).__name__.lower()
        info["scaling"] = problem.scaling
        info["constraints"] = [{"index": j, "polynomial": str(c.polynomial), "interval": [c.lower, c.upper]}
                               for j, c in enumerate(problem.constraints)]
    result = {"problem": args.file, **info, "certificates": certificates, "lower": lower, "upper": upper}
    if state is not None:
        result["state_value"] = state.tolist()
    if args.json:
        return _print_json(result)
    return _table(
        [("problem", args.file), ("degree", str(result["degree"])), ("certificates", certificates)]
        + _state_row(problem, state)
        + [("lower", f"{result['lower']:.6f}"), ("upper", f"{result['upper']:.6f}")]
    )


def _certificates(args) -> str:
    """`--certificates`, or the deprecated `--method` (with a warning on stderr)."""
    if args.method is None:
        return args.certificates or "default"
    if args.certificates is not None and args.certificates != {"atlas": "fitted"}.get(args.method, args.method):
        raise MomriskError("--method is the old name of --certificates; give one of them")
    print("warning: --method is now --certificates (atlas is now fitted)", file=sys.stderr)
    return {"atlas": "fitted"}.get(args.method, args.method)


def _sharp(built, state, lower: float, upper: float) -> tuple[float, float]:
    """The sharp degree-d bounds for the problem's own moment vector (an LP, solved here), within the model's."""
    import numpy as np

    from .offline import sharp_bounds

    scaling = built.scaling
    if built.moments is None:
        if scaling.active:
            raise MomriskError("--certificates sharp: defined for a problem with one non-trivial constraint; use fitted")
        return lower, upper  # the risk is known exactly
    (j,) = scaling.active
    s = scaling.scalings[j]
    shifts = {} if state is None else dict(zip(scaling.state_variables, state))
    m = np.asarray(built.moments.moments(s.center, s.halfwidth, shifts))
    sharp_lower, sharp_upper = sharp_bounds(m / m[0], *s.interval)
    # Both are valid: the tighter of each side (the solve's tolerance can leave either ahead).
    return max(lower, sharp_lower), min(upper, sharp_upper)


def _run_mc(args) -> str:
    from ._montecarlo import monte_carlo
    from ._problem import load_problem

    problem = load_problem(args.file)
    state = _state(problem, args.state)
    estimate, stderr = monte_carlo(problem, n_samples=args.samples, seed=args.seed, state=state)
    result = {"problem": args.file, "estimate": estimate, "stderr": stderr, "samples": args.samples, "seed": args.seed}
    if state is not None:
        result["state_value"] = state.tolist()
    if args.json:
        return _print_json(result)
    return _table(
        [("problem", args.file)]
        + _state_row(problem, state)
        + [
            ("estimate", f"{estimate:.6f} +- {stderr:.6f} (one standard error)"),
            ("samples", str(args.samples)),
            ("seed", str(args.seed)),
        ]
    )


def _run_fit(args) -> str:
    from ._cache import get_certificate
    from ._certificate import save_certificate

    # Checked before solving, which may take a while.
    if os.path.lexists(args.out) and not args.force:
        raise MomriskError(f"--out: '{args.out}' already exists; pass --force to overwrite it")
    try:
        certificate = get_certificate(args.lower, args.upper, args.degree, formulation=args.formulation)
    except MomriskError as e:
        # The library names its parameters ("lower must be >= -1"); here they are options.
        message = str(e)
        if message.split(" ", 1)[0] in ("lower", "upper", "degree", "formulation"):
            message = "--" + message
        raise MomriskError(message) from None
    save_certificate(certificate, args.out)
    return f"wrote {args.out}: degree {args.degree} certificate for K = [{args.lower}, {args.upper}] ({args.formulation})"


def _byte_count(text: str) -> int:
    from ._cache import parse_size

    try:
        return parse_size(text, "the value")
    except MomriskError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _days(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a number of days >= 0 such as 30 or 0.5, got {text!r}")
    return value


def _cache_at(args):
    """The cache `--dir` names (default: the one the library uses), refusing a path that is not a directory."""
    from ._cache import CertificateCache

    cache = CertificateCache(args.dir)
    if os.path.lexists(cache.directory) and not cache.directory.is_dir():
        raise MomriskError(f"--dir: '{cache.directory}' is not a directory")
    return cache


def _size(n: int) -> str:
    """A byte count for people: 512 B, 3.5 KiB, 2.0 GiB."""
    if n < 1024:
        return f"{n} B"
    power = min(3, int(math.log(n, 1024)))
    return f"{n / 1024**power:.1f} {('KiB', 'MiB', 'GiB')[power - 1]}"


def _run_cache_info(args) -> str:
    cache = _cache_at(args)
    entries = list(cache.entries())
    degrees: dict[int, int] = {}
    flat = 0
    for path, _ in entries:
        match = re.match(r"d([0-9]+)-", path.name)
        if match:
            degrees[int(match.group(1))] = degrees.get(int(match.group(1)), 0) + 1
        flat += path.parent == cache.directory
    stats = cache.stored_stats()
    result = {
        "directory": str(cache.directory),
        "exists": cache.directory.is_dir(),
        "entries": len(entries),
        "bytes": sum(st.st_size for _, st in entries),
        "max_bytes": cache.max_bytes,
        "degrees": {str(d): degrees[d] for d in sorted(degrees)},
        "flat_entries": flat,
        "stats": stats,
    }
    if stats is not None:
        looked_up = stats["hits"] + stats["misses"]
        result["hit_rate"] = stats["hits"] / looked_up if looked_up else None
    if args.json:
        return _print_json(result)
    rows = [
        ("directory", str(cache.directory) + ("" if result["exists"] else " (not created yet)")),
        ("entries", f"{len(entries)}" + (f" ({flat} in the old flat layout)" if flat else "")),
        ("bytes", f"{result['bytes']} ({_size(result['bytes'])})"),
        ("max bytes", f"{cache.max_bytes} ({_size(cache.max_bytes)})"),
    ]
    rows += [(f"degree {d}", str(n)) for d, n in sorted(degrees.items())]
    if stats is None:
        rows.append(("hit rate", "no stats.json yet"))
    else:
        rate = "n/a" if result["hit_rate"] is None else f"{100 * result['hit_rate']:.1f}%"
        rows.append(("hit rate", f"{rate} ({stats['hits']} hits, {stats['misses']} misses; all processes)"))
        rows += [(name, str(stats[name])) for name in ("reverified", "rejected", "writes", "evicted")]
    return _table(rows)


def _run_cache_prune(args) -> str:
    cache = _cache_at(args)
    older_than = None if args.older_than is None else args.older_than * 86400.0
    removed, kept = cache.prune(
        max_bytes=args.max_bytes, older_than=older_than, everything=args.all, dry_run=args.dry_run
    )
    verb = "would remove" if args.dry_run else "removed"
    lines = [f"{verb} {path} ({size} B)" for path, size in removed] if args.dry_run else []
    freed = sum(size for _, size in removed)
    left = sum(size for _, size in kept)
    lines.append(
        f"{verb} {len(removed)} entries ({_size(freed)}) from {cache.directory}; "
        f"{len(kept)} entries ({_size(left)}) {'would be ' if args.dry_run else ''}left"
    )
    return "\n".join(lines)


def _degree_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(_degree(t) for t in text.split(",") if t.strip())
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(f"expected degrees separated by commas (e.g. 20,30,40), got {text!r}") from None


def _run_certificates_build(args) -> str:
    from ._bulk import build_pack

    executor = None
    if args.dask:
        try:
            from dask.distributed import Client
        except ImportError:
            raise MomriskError("--dask needs the dask extra: pip install 'momrisk-jax[dask]'") from None
        client = Client(args.dask)
        executor = client.get_executor()
    elif args.workers is not None:
        import concurrent.futures
        import multiprocessing

        executor = concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("fork"))
    lines = []
    try:
        for d in args.degrees:
            target = Path(args.out) / f"d{d}-lp-{args.name}.npz"
            if target.exists():
                raise MomriskError(f"--out: {target} exists; remove it first or pass another --out (nothing is overwritten)")
            start = time.perf_counter()
            path, failures = build_pack(d, args.out, grid=args.grid, name=args.name, executor=executor)
            lines.append(f"degree {d}: {path} ({_size(path.stat().st_size)}), {len(failures)} member(s) did not "
                         f"converge and were left out, {time.perf_counter() - start:.0f} s")
    finally:
        if executor is not None:
            executor.shutdown()
    return "\n".join(lines)


def _run_certificates_list(args) -> str:
    from ._pack import CertificatePack, pack_directories

    rows = []
    for directory in pack_directories():
        for path in sorted(directory.glob("d*-*.npz")):
            pack = CertificatePack(path)
            if args.verify:
                pack.certificates()  # every row, verified exactly (raises on the first that fails)
            rows.append((str(path), f"degree {pack.degree}, {len(pack)} certificates, {_size(path.stat().st_size)}"
                         + (", all verified" if args.verify else "")))
    return _table(rows) if rows else "no certificate packs found"


def _command_group(commands, name: str, actions: Sequence[str], help: str, description: str):
    """A command with sub-commands (`momrisk cache info`): its parser's sub-parsers."""
    parser = commands.add_parser(name, help=help, description=description)
    return parser.add_subparsers(dest=f"{name}_command", metavar="{" + ",".join(actions) + "}", required=True)


def _parser() -> argparse.ArgumentParser:
    parser = _ArgumentParser(
        prog=PROG,
        description="Certified bounds on the probability of collision (moment-SOS risk bounds).",
    )
    commands = parser.add_subparsers(dest="command", metavar="{bounds,mc,fit,cache,certificates}", required=True)

    bounds = commands.add_parser("bounds", help="certified lower and upper bounds on the risk")
    bounds.add_argument("file", help="problem file (.toml)")
    bounds.add_argument("--degree", type=_degree, help="certificate degree (overrides the file's)")
    bounds.add_argument("--state", metavar="S1,S2,...", help="the state, one number per [state] variable")
    bounds.add_argument("--json", action="store_true", help="print one JSON object")
    bounds.add_argument(
        "--certificates",
        choices=("default", "canonical", "fitted", "paper", "sharp"),
        default=None,
        help="default (risk_model's: the shipped canonical certificates for a state and one constraint, else "
        "fitted), canonical, fitted (the paper's certificate and ones fitted to the laws z takes, never looser), "
        "the paper's alone, or sharp (an LP for this problem's own moments, the yardstick)",
    )
    # The flag of the release before ("atlas" was "fitted"'s name), kept for one release.
    bounds.add_argument("--method", choices=("atlas", "fitted", "paper", "sharp"), default=None, help=argparse.SUPPRESS)
    bounds.set_defaults(run=_run_bounds)

    mc = commands.add_parser("mc", help="Monte Carlo estimate of the risk (not certified)")
    mc.add_argument("file", help="problem file (.toml)")
    mc.add_argument("--samples", type=_samples, default=1_000_000, help="number of samples (default 1e6)")
    mc.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    mc.add_argument("--state", metavar="S1,S2,...", help="the state, one number per [state] variable")
    mc.add_argument("--json", action="store_true", help="print one JSON object")
    mc.set_defaults(run=_run_mc)

    fit = commands.add_parser("fit", help="solve and save an indicator certificate for K = [L, U] in [-1, 1]")
    fit.add_argument("--lower", type=_finite, required=True, help="L")
    fit.add_argument("--upper", type=_finite, required=True, help="U")
    fit.add_argument("--degree", type=_degree, required=True, help="polynomial degree")
    fit.add_argument("--out", required=True, help="where to write the certificate")
    fit.add_argument("--formulation", choices=("lp", "sos"), default="lp", help="offline formulation (default lp)")
    fit.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    fit.set_defaults(run=_run_fit)

    actions = _command_group(
        commands, "cache", ("info", "prune"), "look at or prune the certificate cache",
        "The certificate cache: $MOMRISK_CACHE_DIR, else $XDG_CACHE_HOME/momrisk-jax/certificates, "
        "else ~/.cache/momrisk-jax/certificates; its size limit is $MOMRISK_CACHE_MAX_BYTES (default 2 GiB).",
    )
    dir_help = "the cache directory (default: the one the library uses)"
    info = actions.add_parser(
        "info",
        help="location, entries, bytes, entries per degree, hit rates",
        description="The cache's location, number of entries, total bytes and entries per degree, and the "
        "hit rates kept in its stats.json: the counts of every process that used it, each adding its own "
        "at most every 256 operations and at exit (a killed process loses its last ones); "
        "CertificateCache.stats() gives one process's own.",
    )
    info.add_argument("--dir", help=dir_help)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(run=_run_cache_info)
    prune = actions.add_parser(
        "prune",
        help="remove entries: least recently used to a size, older than some days, or all",
        description="Remove cache entries (never other files: not the stamp key, stats.json or anything of "
        "yours). An entry's age is the time since it was last written or read (its mtime).",
    )
    prune.add_argument("--dir", help=dir_help)
    which = prune.add_mutually_exclusive_group()
    which.add_argument(
        "--max-bytes",
        type=_byte_count,
        metavar="N",
        help="remove the least recently used entries until at most N bytes are left (500M, 2G: binary "
        "suffixes); the default, with none of these three options, is the cache's limit",
    )
    which.add_argument("--older-than", type=_days, metavar="DAYS", help="remove the entries unused for more than DAYS days")
    which.add_argument("--all", action="store_true", help="remove every entry")
    prune.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    prune.set_defaults(run=_run_cache_prune)

    acts = _command_group(
        commands, "certificates", ("build", "list"),
        "build or list certificate packs (certificates solved once, shipped read-only)",
        "Certificate packs: the canonical certificates of one degree in one file, looked up before "
        "the cache (the package's own first, then $MOMRISK_CERTIFICATE_PATH, a list of directories).",
    )
    build = acts.add_parser(
        "build",
        help="solve the canonical certificates of some degrees afresh and write a pack per degree",
        description="Solves every grid interval's canonical members with no cache (the paper's certificate, "
        "and on intervals with an end at -1 or 1 one per law of the canonical Beta family) and writes "
        "OUT/d{degree}-lp-{name}.npz, rows sorted by key: any executor gives the same contents.",
    )
    build.add_argument("--degrees", type=_degree_list, required=True, metavar="D1,D2,...", help="e.g. 20,30,40")
    build.add_argument("--out", required=True, help="directory to write the packs to (existing packs are not replaced)")
    build.add_argument("--grid", type=int, default=64, help="intervals of the Lobatto grid (default 64, PerState's)")
    build.add_argument("--name", default="canonical", help="the packs' name (default canonical)")
    where = build.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="processes of a local pool (default: one per core)")
    where.add_argument("--dask", metavar="ADDRESS", help="a Dask scheduler to fit on (pip install 'momrisk-jax[dask]')")
    build.set_defaults(run=_run_certificates_build)
    listing = acts.add_parser("list", help="the packs found, in lookup order")
    listing.add_argument("--verify", action="store_true", help="verify every certificate of every pack exactly")
    listing.set_defaults(run=_run_certificates_list)
    return parser


def _error(message: str) -> None:
    print(f"error: {_one_line(message)}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `momrisk` command line.

    **Arguments:**

    - `argv`: the arguments after the program name; `sys.argv[1:]` by default.

    **Returns:** the exit status.
    """
    # A program, not a library import: bounds are certified in float64 only.
    jax.config.update("jax_enable_x64", True)
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parser().parse_args(_attach_negative_values(argv))
    except _UsageError as e:
        _error(str(e))
        return 2
    except SystemExit as e:  # --help
        return e.code if isinstance(e.code, int) else 0

    with warnings.catch_warnings(record=True) as caught:
        # Ours are UserWarnings (e.g. an unused variable): show each one. Other
        # categories keep their default filters (library deprecations stay quiet).
        warnings.simplefilter("always", UserWarning)
        try:
            output = args.run(args)
        except MomriskError as e:
            _error(str(e))
            return 2
        except SolverError as e:
            _error(str(e))
            return 1
        except Exception as e:
            if os.environ.get("MOMRISK_DEBUG") == "1":
                traceback.print_exc()
            _error(f"internal error: {type(e).__name__}: {e} (set MOMRISK_DEBUG=1 for a traceback)")
            return 1
    seen = set()
    for w in caught:
        message = _one_line(str(w.message))
        if message not in seen:
            seen.add(message)
            print(f"warning: {message}", file=sys.stderr)
    print(output)
    return 0
