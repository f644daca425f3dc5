"""Shared benchmark helpers: machine description, timings (median, min, max), markdown tables."""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from importlib.metadata import PackageNotFoundError, version

PACKAGES = ("jax", "jaxlib", "numpy", "scipy", "cvxpy", "clarabel")


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        return next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown CPU"


def versions() -> str:
    """`name version` of each package that matters for the numbers."""
    out = []
    for p in PACKAGES:
        try:
            out.append(f"{p} {version(p)}")
        except PackageNotFoundError:
            out.append(f"{p} (not installed)")
    return ", ".join(out)


def machine() -> str:
    """One line naming the machine and the versions that matter for the numbers."""
    return f"{platform.platform()}; {cpu_model()}; {os.cpu_count()} cores; Python {platform.python_version()}; {versions()}"


def load() -> str:
    """The load average (1, 5, 15 min): on a shared machine it changes the numbers."""
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds per call over repeated runs: the median and the range."""

    median: float
    low: float
    high: float
    repeat: int

    @classmethod
    def of(cls, seconds) -> Timing:
        """The timing of a list of measured seconds."""
        seconds = list(seconds)
        return cls(statistics.median(seconds), min(seconds), max(seconds), len(seconds))

    def __truediv__(self, k: float) -> Timing:
        return Timing(self.median / k, self.low / k, self.high / k, self.repeat)

    def format(self, scale: float = 1.0, digits: int = 3) -> str:
        """`median (min–max)` in units of `1/scale` seconds (`scale=1e6`: µs); one run: the value."""
        f = lambda s: f"{s * scale:.{digits}g}" if s * scale < 10 ** digits else f"{s * scale:.0f}"
        if self.repeat == 1:
            return f(self.median)
        return f"{f(self.median)} ({f(self.low)}–{f(self.high)})"


def timing(fn, repeat: int = 7, number: int = 1) -> Timing:
    """Time per call of `fn()` over `repeat` runs (each calling it `number` times).

    Call `fn` once before timing so compilation is excluded; `fn` must block until done.
    """
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t) / number)
    return Timing.of(times)


def median_time(fn, repeat: int = 7, number: int = 1) -> float:
    """The median of `timing(fn, repeat, number)`."""
    return timing(fn, repeat, number).median


def table(head, rows) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(str(h) for h in head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)
