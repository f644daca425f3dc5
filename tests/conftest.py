"""Test configuration: float64 everywhere, a private certificate cache per session."""

import os
import tempfile
import uuid

import jax
from hypothesis import HealthCheck, settings

# Bounds are only certified in float64; the library refuses to run without it.
jax.config.update("jax_enable_x64", True)
# No silent promotion between dtypes: a float32 (or int) array mixed into float64
# arithmetic is an error here, so the library's own casts are explicit.
jax.config.update("jax_numpy_dtype_promotion", "strict")

# Hypothesis: in CI (`CI` set, as .ci/run's runner sets it) the examples are derived from
# each test's name, so a run is repeatable and a failure reproduces from the log alone;
# no example database (a fresh clone has none to replay). On a developer's machine the
# examples are random and failures are replayed from the local database. Neither has a
# per-example deadline: the first example of a test pays for JAX's compilation. A test's
# own @settings override these fields only where it names them (it is built from the
# profile loaded here, before the test modules are imported).
settings.register_profile(
    "ci", derandomize=True, database=None, deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", deadline=None)
_IN_CI = os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if _IN_CI else "dev"))

# Never read or write the user's real certificate cache from the tests. Certificates
# solved during one session are shared by all tests of that session, and by all of
# its pytest-xdist workers (one directory per run id; entries are written atomically,
# so two workers solving the same key at once both write a valid file).
# The path only: the cache makes the directory at its first write, so a process that
# solves nothing (pytest-xdist's controller) leaves nothing behind.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"{os.getpid()}-{uuid.uuid4().hex[:12]}"
_CACHE = os.path.join(tempfile.gettempdir(), f"momrisk-test-cache-{_RUN}")
os.environ["MOMRISK_CACHE_DIR"] = _CACHE

# XLA's compilations are shared the same way: one persistent compilation cache per run,
# empty at its start (so a run on a fresh clone compiles everything once, cold), used by
# both workers and by the processes the tests start (notebook kernels, the benchmarks'
# and the examples' subprocesses inherit the environment). Many tests build the same
# programs (a model's bounds at the same degree and shapes, traced afresh by each test's
# own jit); test_moments.py alone took 76 s without it and 54 s with it, cold. Every
# compilation is kept, however short (the thresholds default to 1 s and to a size).
_XLA_CACHE = _CACHE + "-xla"
os.environ["JAX_COMPILATION_CACHE_DIR"] = _XLA_CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
jax.config.update("jax_compilation_cache_dir", _XLA_CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


# Under pytest-xdist each file runs on one worker (`--dist loadfile`), in the order
# collected (`--no-loadscope-reorder`): the longest files go first, so that none of them
# starts near the end while the other worker idles. Worker time per file in the default
# tier, 2026-12-24 on 2 workers: the notebooks (at small sizes) about 165 s; test_local,
# test_campaign, test_model and test_tiles 100-120 s each; the benchmarks' smoke run about
# 80; the rest 70 s or less.
_LONGEST_FIRST = ("test_notebooks.py", "test_local.py", "test_campaign.py", "test_model.py", "test_tiles.py", "test_benchmarks.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_unconfigure(config):
    # The session's certificate cache goes with the session. Only the controller removes
    # it (under pytest-xdist it unconfigures after every worker has exited).
    if not hasattr(config, "workerinput"):
        import shutil

        shutil.rmtree(_CACHE, ignore_errors=True)
        shutil.rmtree(_XLA_CACHE, ignore_errors=True)
