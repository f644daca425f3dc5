"""Bulk fits on any executor give the serial build's certificates, bit for bit.

The truth here is the serial build itself, solved one at a time in this process with
no executor (`executor=False`), in a cache of its own; each certificate is also
checked independently: p >= 1 on K and >= 0 on [-1, 1] on a dense grid in numpy.
"""

import concurrent.futures

import numpy as np
import pytest
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr
from momrisk_jax._atlas import truncated_normal_moments
from momrisk_jax._bulk import get_certificates

D = 10
REQUESTS = [
    (0.2, 1.0, D, None),
    (-1.0, -0.3, D, None),
    (0.5, 0.9, D, None),
    (0.2, 1.0, D, truncated_normal_moments(0.3, 0.2, D)),
    (-1.0, -0.3, D, truncated_normal_moments(-0.1, 0.15, D)),
    (0.5, 0.9, D, truncated_normal_moments(0.6, 0.1, D)),
]


def valid(cert) -> bool:
    t = np.linspace(-1.0, 1.0, 20001)
    inside, outside = C.chebval(t, cert.inside), C.chebval(t, cert.outside)
    k = (t >= cert.lower) & (t <= cert.upper)
    tol = 1e-9
    return bool(np.all(inside >= -tol) and np.all(inside[k] >= 1 - tol) and np.all(outside >= -tol)
                and np.all(outside[~k] >= 1 - tol))


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    cache = mr.CertificateCache(tmp_path_factory.mktemp("serial"))
    return get_certificates(REQUESTS, cache=cache, executor=False)


def test_serial_certificates_are_valid(serial):
    assert all(valid(c) for c in serial)


@pytest.mark.parametrize("make", [
    lambda: concurrent.futures.ThreadPoolExecutor(2),
    lambda: None,  # the default process pool (fork where there is one)
])
def test_an_executor_gives_the_serial_certificates(serial, tmp_path, make, monkeypatch):
    import momrisk_jax._bulk as bulk

    monkeypatch.setattr(bulk, "_POOL_MIN", 1)  # so six misses use the pool
    executor = make()
    cache = mr.CertificateCache(tmp_path)
    try:
        got = get_certificates(REQUESTS, cache=cache, executor=executor)
    finally:
        if executor is not None:
            executor.shutdown()
    for a, b in zip(serial, got):
        np.testing.assert_array_equal(a.inside, b.inside)
        np.testing.assert_array_equal(a.outside, b.outside)
    # The workers cached what they solved: a second call solves nothing.
    again = get_certificates(REQUESTS, cache=cache, solve=False)
    assert all(np.array_equal(a.inside, b.inside) for a, b in zip(got, again))


def test_dask_local_cluster_gives_the_serial_certificates(serial, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            got = get_certificates(REQUESTS, cache=mr.CertificateCache(tmp_path), executor=client.get_executor())
    for a, b in zip(serial, got):
        np.testing.assert_array_equal(a.inside, b.inside)
        np.testing.assert_array_equal(a.outside, b.outside)


def test_a_model_built_on_an_executor_equals_the_serial_one(tmp_path):
    import jax
    import jax.numpy as jnp

    from tests.test_build import line_problem

    # A coarse grid: degree 8 ships no pack, so each of its intervals is fitted (on the
    # default 64-interval grid that was 36 s of solves for what 8 intervals show as well).
    cover = mr.PerState(grid=8)
    a = mr.risk_model(line_problem(), 8, cover=cover, cache=mr.CertificateCache(tmp_path / "a"), executor=False)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        b = mr.risk_model(line_problem(), 8, cover=cover, cache=mr.CertificateCache(tmp_path / "b"), executor=pool)
    s = jnp.linspace(-0.9, 0.9, 19)[:, None]
    np.testing.assert_array_equal(jax.vmap(a.upper)(s), jax.vmap(b.upper)(s))
    np.testing.assert_array_equal(jax.vmap(a.lower)(s), jax.vmap(b.lower)(s))


def test_bad_executor_names_the_argument():
    with pytest.raises(mr.MomriskError, match="executor must be a concurrent.futures.Executor"):
        get_certificates(REQUESTS[:1], cache=False, executor="dask")
