"""Chebyshev pieces against numpy.polynomial, eagerly and under jit / vmap / grad."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr

EPS = np.finfo(np.float64).eps


@pytest.mark.parametrize("degree", [0, 1, 2, 57])
def test_chebvander_matches_numpy(degree):
    z = np.linspace(-1, 1, 101)
    ref = C.chebvander(z, degree)
    np.testing.assert_allclose(mr.advanced.chebvander(z, degree), ref, atol=10 * degree * EPS + EPS)
    np.testing.assert_allclose(jax.jit(mr.advanced.chebvander, static_argnums=1)(z, degree), ref, atol=10 * degree * EPS + EPS)
    np.testing.assert_allclose(jax.vmap(lambda t: mr.advanced.chebvander(t, degree))(z), ref, atol=10 * degree * EPS + EPS)


def test_chebyshev_moments_and_gradient():
    rng = np.random.default_rng(0)
    z, w = rng.uniform(-1, 1, 50), rng.uniform(0, 1, 50)
    d = 30
    ref = w @ C.chebvander(z, d)
    np.testing.assert_allclose(mr.advanced.chebyshev_moments(z, w, d), ref, atol=1e-13)
    f = jax.jit(lambda z: mr.advanced.chebyshev_moments(z, w, d)[d])
    # d/dz T_d(z) = d U_{d-1}(z): compare with numpy's derivative of the series.
    g = jax.grad(f)(jnp.asarray(z))
    np.testing.assert_allclose(g, w * C.chebval(z, C.chebder(np.eye(d + 1)[d])), rtol=1e-11, atol=1e-11)
    # Finite at the end points, where d/dz cos(d arccos z) is not.
    assert np.all(np.isfinite(jax.grad(lambda t: mr.advanced.chebvander(t, 5)[5])(1.0)))
