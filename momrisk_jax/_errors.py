"""Errors raised for bad input. Every message names the offending field and the fix."""

from __future__ import annotations

import math

import numpy as np


class MomriskError(ValueError):
    """Bad input to momrisk-jax: a problem file, a distribution, an interval, a degree.

    The CLI turns it into one line ``error: <message>`` and exit status 2.
    """


class SolverError(RuntimeError):
    """The offline solver failed to produce a certificate (not a user-input problem)."""


def finite_number(value, where: str) -> float:
    """`value` as a finite float, or a `MomriskError` naming `where`.

    bool is an int in Python, but `lower = true` in a problem file is a mistake, not 1.0.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise MomriskError(f"{where} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise MomriskError(f"{where} must be finite, got {value!r}")
    return value
