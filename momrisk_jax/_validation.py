"""Input validation: one home for the checks every module shares, and their limits.

Each check returns the value in its canonical form or raises `MomriskError` with a
message that names the field (`where`) and says what it must be.
"""

from __future__ import annotations

import math
import operator
from typing import Any

import numpy as np

from ._errors import MomriskError, show

MAX_DEGREE = 400
"""The highest degree anywhere: certificates, polynomials, moments. Beyond it
Chebyshev moments of a measure are no longer resolved in float64 and the
certificate LP's cost grows past interactive use."""

EPS = float(np.finfo(np.float64).eps)
"""float64 machine epsilon, the unit of every rounding margin."""


def check_degree(degree: Any, where: str = "degree") -> int:
    """`degree` as an int in `[1, MAX_DEGREE]`."""
    if isinstance(degree, bool):
        raise MomriskError(f"{where} must be an integer between 1 and {MAX_DEGREE} (MAX_DEGREE), got {degree!r}")
    try:
        d = operator.index(degree)
    except TypeError:
        raise MomriskError(
            f"{where} must be an integer between 1 and {MAX_DEGREE} (MAX_DEGREE), got {show(degree)}"
        ) from None
    if not 1 <= d <= MAX_DEGREE:
        raise MomriskError(f"{where} must be between 1 and {MAX_DEGREE} (MAX_DEGREE), got {d}")
    return d


def finite_number(value: Any, where: str) -> float:
    """`value` as a finite float (`-0.0` becomes `0.0`), or a `MomriskError` naming `where`.

    Python and numpy numbers and 0-d arrays are accepted; strings are not, and
    neither is bool (an int in Python, but `lower = true` in a problem file is a
    mistake, not 1.0).
    """
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise MomriskError(f"{where} must be a number, got {show(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise MomriskError(f"{where} must be finite, got {value}") from None
    if not math.isfinite(x):
        raise MomriskError(f"{where} must be finite, got {x!r}")
    # -0.0 and 0.0 are the same interval end: one cache key, one file.
    return x + 0.0


def float_vector(value: Any, where: str) -> np.ndarray:
    """`value` as a non-empty, finite, 1-D float64 array (a new copy)."""
    try:
        c = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise MomriskError(f"{where} must be a 1-D array of numbers, got {show(value)}") from None
    if c.ndim != 1 or c.size == 0:
        raise MomriskError(f"{where} must be a non-empty 1-D array of numbers, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise MomriskError(f"{where} must be finite, got a non-finite entry")
    return c
