"""Offline solves of the indicator certificates (needs cvxpy and Clarabel: the `offline` extra).

The runtime package `momrisk_jax` imports this only on a certificate-cache miss.
"""

from ._fit import fit_certificate as fit_certificate
from ._multivariate import fit_multivariate as fit_multivariate
