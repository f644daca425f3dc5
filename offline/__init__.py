"""Offline solves of the indicator certificates (needs cvxpy and Clarabel: the `offline` extra).

Installed as `momrisk_jax.offline` (the source lives in the repository's `offline/`).
The runtime imports it only on a certificate-cache miss.
"""

if __name__ != "momrisk_jax.offline":
    # Run from the repository's root, `import offline` finds this folder as a package of
    # its own, and its first relative import fails with a message that names neither.
    raise ImportError(
        f"this folder is the package momrisk_jax.offline, imported here as {__name__!r}: "
        "install the repository (pip install -e '.[dev]') and write `from momrisk_jax.offline import ...`"
    )

from ._atlas import atlas_bounds as atlas_bounds, sharp_bounds as sharp_bounds
from ._fit import fit_certificate as fit_certificate
from ._multivariate import fit_multivariate as fit_multivariate
