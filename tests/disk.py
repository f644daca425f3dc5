"""The disk obstacle shared by the tiled and local model tests, and its independent truths.

`bench_tightness` (which does not use the library for its truths) gives the problem
and the risk by 1-D quadratures (uniform noise) or the noncentral chi-square CDF
(Gaussian belief).
"""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import scipy.integrate
import scipy.stats

import momrisk_jax as mr

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_tightness import R, SIGMA, disk_problem, truth  # noqa: E402, F401

EPS = np.finfo(np.float64).eps
# Quadrature truths are good to about 1e-9; the bounds are compared with this slack.
TOL = 1e-8
L0 = np.diag([SIGMA, SIGMA])
# States across the disk's edge (r in [0.25, 0.35]): inside, on it, outside, far away.
STATES = np.array([[0.0, 0.05], [0.2, 0.1], [0.3, 0.05], [0.33, -0.12], [0.42, 0.0], [0.45, 0.2], [0.7, -0.6]])


def within(problem, half):
    """The problem with its workspace the square [-half, half]^2."""
    return dataclasses.replace(problem, state=mr.StateSpec(("x1", "x2"), -half * np.ones(2), half * np.ones(2)))


def pair(b):
    return np.array([float(b.lower), float(b.upper)])


def belief_truth(s, sigma):
    """P(|s + sigma xi| <= r), xi ~ N(0, I) in 2-D, r ~ U(R): the noncentral chi-square CDF averaged over r."""
    d2 = float(np.asarray(s) @ np.asarray(s))
    f = lambda r: scipy.stats.ncx2.cdf(r * r / sigma**2, 2, d2 / sigma**2)
    return scipy.integrate.quad(f, *R, epsabs=0, epsrel=1e-10)[0] / (R[1] - R[0])
