"""Errors raised for bad input. Every message names the offending field and the fix."""

from __future__ import annotations


class MomriskError(ValueError):
    """Bad input to momrisk-jax: a problem file, a distribution, an interval, a degree.

    The CLI turns it into one line ``error: <message>`` and exit status 2.
    """


class SolverError(RuntimeError):
    """The offline solver failed to produce a certificate (not a user-input problem)."""
