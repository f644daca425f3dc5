r"""Bulk fits: many certificates at once, the cache's misses solved on any `concurrent.futures` executor.

A model's build asks for tens to thousands of certificates (an atlas's members, a
per-state grid's intervals). `get_certificates` reads every hit from the cache first,
then solves the misses, each in a worker, through `get_certificate` (which verifies
and caches it there): so the answer is the one a serial build gets, bit for bit, and
what a worker solved is in the cache for everyone. The executor is any
`concurrent.futures.Executor`: the default is a process pool over the machine's cores;
at cluster scale, Dask's `distributed.Client(...).get_executor()`.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._cache import CertificateCache, Solver, _resolve_cache, get_certificate
from ._certificate import CONVERGED, Certificate
from ._chebyshev import lobatto_points
from ._errors import MomriskError, SolverError
from ._pack import GRID, canonical_members, find_many_in_packs, pack_intervals, write_pack

# (lower, upper, degree, reference or None): what defines a certificate.
Request = tuple[float, float, int, np.ndarray | None]

# Fewer misses than this are solved in this process: a worker's start (importing JAX)
# costs about as much as a few fits.
_POOL_MIN = 8
# Past this many misses a progress bar is shown (on a terminal).
_PROGRESS_MIN = 32


def _fit(request: Request, directory: str | None, max_bytes: int | None, on_failure: str):
    # In a worker: the same call a serial build makes, so the same certificate, cached there.
    lower, upper, degree, reference = request
    cache = False if directory is None else CertificateCache(directory, max_bytes=max_bytes)
    try:
        return get_certificate(lower, upper, degree, cache=cache, solve=True, reference=reference, on_failure=on_failure)
    except SolverError as e:
        return e


def _default_executor(misses: int) -> concurrent.futures.Executor:
    # "fork" where there is one: "spawn" and "forkserver" re-run the caller's main module in
    # every worker, which a script without an `if __name__ == "__main__"` guard does not
    # survive. A forked worker only runs the solver (numpy, scipy, Clarabel), never XLA,
    # so JAX's threads in this process are no hazard to it.
    workers = max(1, min(os.cpu_count() or 1, misses))
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(method))


def get_certificates(
    requests: Sequence[Request],
    *,
    cache: CertificateCache | None | bool = None,
    solve: bool | Solver = True,
    executor: concurrent.futures.Executor | None | bool = None,
    on_failure: str = "raise",
    label: str = "fitting certificates",
) -> list[Certificate | SolverError]:
    r"""The certificate of each request, from the cache or solved, the misses in parallel.

    **Arguments:**

    - `requests`: `(lower, upper, degree, reference)` tuples, `reference` `None` for the
      paper's certificate or the reference law's Chebyshev moments (see `get_certificate`).
    - `cache`, `solve`: as for `get_certificate`. Workers solve with the default solver
      (`solve=True`); a solver function is called in this process, one miss at a time.
    - `executor`: where the misses are solved: any `concurrent.futures.Executor`
      (`None`: a process pool over this machine's cores, for `_POOL_MIN` misses or more;
      `False`: in this process). The executor is the caller's to shut down; the default
      one is shut down here.
    - `on_failure`: `"raise"` (default): the first fit that fails raises its
      `SolverError`, naming the certificate's key and the solver's status; `"return"`:
      each failure is returned in its request's place.
    - `label`: the progress bar's text.

    **Returns:** one `Certificate` (or, with `on_failure="return"`, `SolverError`) per request.
    """
    if on_failure not in ("raise", "return"):
        raise MomriskError(f"on_failure must be 'raise' or 'return', got {on_failure!r}")
    if executor is not None and executor is not False and not isinstance(executor, concurrent.futures.Executor):
        raise MomriskError(
            f"executor must be a concurrent.futures.Executor (e.g. ProcessPoolExecutor(), or a Dask "
            f"client's get_executor()), None (a process pool) or False (this process), got {type(executor).__name__}"
        )
    store = _resolve_cache(cache)
    out: list = [None] * len(requests)
    misses = []
    # The read-only packs first, each pack's rows verified together (`verify_many`).
    if store is not None and store.read_only:
        found = find_many_in_packs(store.read_only, requests, ledger=store.ledger)
        for i, cert in enumerate(found):
            if cert is not None and cert.status in CONVERGED:
                out[i] = cert
        hits = sum(c is not None for c in out)
        if hits:
            store._state.count(*(["pack_hits"] * hits))
    for i, (lower, upper, degree, reference) in enumerate(requests):
        if out[i] is not None:
            continue
        try:
            out[i] = get_certificate(lower, upper, degree, cache=store if store is not None else False,
                                     solve=False, reference=reference)
        except MomriskError:
            if solve is False:
                raise
            misses.append(i)
    # A daemonic process (a multiprocessing.Pool's worker) may not start a pool of its own.
    serial = executor is False or solve is not True or (
        executor is None and (len(misses) < _POOL_MIN or multiprocessing.current_process().daemon)
    )
    if misses and serial:
        for i in _progress(misses, label):
            lower, upper, degree, reference = requests[i]
            try:
                out[i] = get_certificate(lower, upper, degree, cache=store if store is not None else False,
                                         solve=solve, reference=reference)
            except SolverError as e:
                out[i] = e
    elif misses:
        pool = _default_executor(len(misses)) if executor is None else executor
        directory, max_bytes = (None, None) if store is None else (str(store.directory), store.max_bytes)
        try:
            with warnings.catch_warnings():
                # JAX warns at every fork that its threads do not survive one; the workers use none.
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
                futures = {pool.submit(_fit, requests[i], directory, max_bytes, "raise"): i for i in misses}
            for future in _progress(concurrent.futures.as_completed(futures), label, total=len(futures)):
                out[futures[future]] = future.result()
        finally:
            if executor is None:
                pool.shutdown(cancel_futures=True)
    if on_failure == "raise":
        for r in out:
            if isinstance(r, SolverError):
                raise r
    return out


def _progress(items, label: str, total: int | None = None):
    n = len(items) if total is None else total
    if n < _PROGRESS_MIN or not sys.stderr.isatty():
        return items
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is a dependency; a stripped install still fits, silently
        return items
    return tqdm(items, total=n, desc=label, unit="fit", leave=False)


def build_pack(
    degree: int,
    directory: str | os.PathLike,
    *,
    grid: int = GRID,
    name: str = "canonical",
    executor: concurrent.futures.Executor | None | bool = None,
    solve: bool | Solver = True,
    intervals: Sequence[tuple[int, int]] | None = None,
) -> tuple[Path, list[SolverError]]:
    r"""Solve the canonical certificates of one degree afresh and write them as a pack (`_pack`).

    Every grid interval of `pack_intervals(grid)` (or `intervals`, a slice of them) with
    its members (`canonical_members`: the paper's, and where one-ended the canonical
    laws'), solved with no cache (so the pack is what this solver makes, not what a
    cache held) on `executor`, verified, and written to
    `directory/d{degree}-lp-{name}.npz` (`write_pack`: rows sorted by key, so any
    executor gives the same file contents).

    **Returns:** `(path, failures)`: the pack, and the `SolverError` of each member whose
    fit did not converge (left out of the pack: a model that needs it solves it).
    """
    d = int(degree)
    g = lobatto_points(grid)
    pairs = pack_intervals(grid) if intervals is None else [tuple(map(int, ik)) for ik in intervals]
    requests = [(g[i], g[k], d, ref) for i, k in pairs for ref in canonical_members(i, k, d, grid)]
    got = get_certificates(requests, cache=False, solve=solve, executor=executor, on_failure="return",
                           label=f"pack, degree {d}")
    failures = [c for c in got if isinstance(c, SolverError)]
    path = write_pack([c for c in got if not isinstance(c, SolverError)], Path(directory) / f"d{d}-lp-{name}.npz")
    return path, failures
