"""Offline solves of the indicator certificates (needs cvxpy and Clarabel: the `offline` extra).

Installed as `momrisk_jax.offline` (the source lives in the repository's `offline/`).
The runtime imports it only on a certificate-cache miss.
"""

from ._atlas import atlas_bounds as atlas_bounds, sharp_bounds as sharp_bounds
from ._fit import fit_certificate as fit_certificate
from ._multivariate import fit_multivariate as fit_multivariate
