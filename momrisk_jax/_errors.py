"""Errors raised for bad input. Every message names the offending field and the fix."""

from __future__ import annotations


class MomriskError(ValueError):
    """Bad input to momrisk-jax: a problem file, a distribution, an interval, a degree.

    The CLI turns it into one line ``error: <message>`` and exit status 2.
    """


class SolverError(RuntimeError):
    """The offline solver failed to produce a certificate (not a user-input problem)."""


def show(value) -> str:
    """`repr(value)` with numpy and JAX scalars and arrays written as plain numbers and lists.

    An error message is read by a person: `np.float64(2.0)` or `Array(2., dtype=float64)`
    in it is noise, and `2.0` is what they typed.
    """

    def plain(v):
        if isinstance(v, (list, tuple)):
            return type(v)(plain(x) for x in v)
        if hasattr(v, "dtype") and hasattr(v, "tolist"):
            try:
                return v.tolist()
            except Exception:  # noqa: BLE001 - a tracer has no value to show
                return v
        return v

    return repr(plain(value))


class CertificateCacheWarning(UserWarning):
    """A cache entry or pack row was unusable (it is re-solved) or the cache could not be written."""


class MomriskWarning(UserWarning):
    """A build chose something less than what was asked (a fallback, a coarsened grid, a wider tile).

    The bounds stay valid; they are looser than they would be otherwise. Each one is
    also recorded in the model's `notes` and shown by its `describe()`.
    """


def degrade(message: str, stacklevel: int = 3) -> str:
    """Warn that a build chose less than what was asked (`MomriskWarning`); return the note it records."""
    import warnings

    warnings.warn(message, MomriskWarning, stacklevel=stacklevel)
    return message
