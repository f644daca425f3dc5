"""Shared benchmark helpers: machine description and median timings."""

from __future__ import annotations

import os
import platform
import statistics
import time
from importlib.metadata import version


def machine() -> str:
    """One line naming the machine and the versions that matter for the numbers."""
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or "unknown CPU"
    pkgs = ", ".join(f"{p} {version(p)}" for p in ("jax", "jaxlib", "numpy", "scipy", "cvxpy", "clarabel"))
    return f"{platform.platform()}; {cpu}; {os.cpu_count()} cores; Python {platform.python_version()}; {pkgs}"


def median_time(fn, repeat: int = 7, number: int = 1) -> float:
    """Median over `repeat` runs of the time per call of `fn()` (called `number` times a run).

    Call `fn` once before timing so compilation is excluded; `fn` must block until done.
    """
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t) / number)
    return statistics.median(times)
