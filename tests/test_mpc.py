"""The closed-loop MPC example (examples/mpc): its parts against independent truth, a short
episode that compiles once, and the closed-loop collision statistic against its bound.

Independent truths: the horizon's affine maps against the dynamics stepped in numpy; the
Kalman filter's covariance against the steady state of scipy's discrete Riccati solver;
a step's certified bounds against a seeded numpy Monte Carlo of the dumbbell's set,
written here from its formula; the loop's collision flags against the same formula on
the recorded true positions. The collision statistic uses scipy's exact binomial interval.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.stats

from examples.mpc import experiment, loop
from examples.mpc.planners import FALLBACK, MPPI, NEW, SCP, WARM, Horizon
from examples.mpc.risk import step_risk
from examples.mpc.scenario import Scenario, dumbbell

EPS = float(jnp.finfo(jnp.float64).eps)


def _inside(relative, level, scale=0.8):
    # The dumbbell (u1^2 - 1)^2 + 4 u2^2 <= e, u = r / a, from its definition.
    u1, u2 = relative[..., 0] / scale, relative[..., 1] / scale
    return (u1**2 - 1.0) ** 2 + 4.0 * u2**2 <= level


@pytest.fixture(autouse=True)
def _standard_promotion():
    # conftest.py makes dtype promotion strict, for the library's own casts; qpax (the
    # gradient planner's QP solver, third-party) mixes Python ints and bools inside.
    with jax.numpy_dtype_promotion("standard"):
        yield


@pytest.fixture(scope="module")
def scenario():
    # The default scenario, shortened: the robot reaches the obstacle's path by step 12.
    return Scenario(steps=16)


@pytest.fixture(scope="module")
def certified(scenario):
    return step_risk(scenario, "certified")


def test_horizon_maps_match_the_dynamics_stepped_in_numpy(scenario):
    horizon = Horizon.of(scenario)
    a, b = scenario.dynamics
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=4), rng.normal(size=(scenario.horizon, 2))
    state, positions = x.copy(), []
    for k in range(scenario.horizon):
        state = a @ state + b @ u[k]
        positions.append(state[:2])
    positions = np.array(positions)
    np.testing.assert_allclose(horizon.positions(jnp.asarray(x), jnp.asarray(u)), positions,
                               rtol=0, atol=64 * EPS * np.abs(positions).max())
    # cost(x, u) = u H u / 2 + g u + const: the exact change along any direction w.
    h, g = horizon.quadratic(jnp.asarray(x))
    cost = lambda v: horizon.cost(jnp.asarray(x), jnp.asarray(v).reshape(u.shape))
    v, w = u.ravel(), rng.normal(size=u.size)
    np.testing.assert_allclose(cost(v + w) - cost(v), w @ h @ w / 2 + (h @ v + g) @ w, rtol=1e-10)


def test_kalman_filter_reaches_the_riccati_steady_state(scenario):
    dyn = loop.Dynamics.of(scenario)
    a = np.asarray(dyn.A)
    h = np.hstack([np.eye(2), np.zeros((2, 2))])
    q, r = np.asarray(dyn.obstacle_q), scenario.obstacle_noise**2 * np.eye(2)
    prior = scipy.linalg.solve_discrete_are(a.T, h.T, q, r)  # the a-priori steady state
    posterior = prior - prior @ h.T @ np.linalg.solve(h @ prior @ h.T + r, h @ prior)
    g = loop.Gaussian(jnp.zeros(4), jnp.asarray(scenario.initial_covariances()[1]))
    step = jax.jit(lambda g: dyn.update(dyn.predict(g, dyn.obstacle_q), jnp.zeros(2), scenario.obstacle_noise))
    for _ in range(300):
        g = step(g)
    np.testing.assert_allclose(g.cov, posterior, rtol=1e-8, atol=1e-12)


def test_certified_step_bounds_bracket_a_monte_carlo(scenario, certified):
    rng = np.random.default_rng(20261225)
    low, high = dumbbell().parameters["e"].low, dumbbell().parameters["e"].high
    # Relative positions across the lobes, the waist and the edge, at the horizon's spreads.
    mus = np.array([[0.0, 0.0], [0.8, 0.0], [1.2, 0.3], [0.0, 0.6], [-1.6, -0.4], [2.5, 1.0]])
    stds = np.array([0.1, 0.3, 0.5, 0.2, 0.6, 0.9])
    lower, upper = jax.jit(jax.vmap(certified.bounds))(jnp.asarray(mus), jnp.asarray(stds[:, None, None] * np.eye(2)))
    n = 200_000
    for i, (mu, s) in enumerate(zip(mus, stds)):
        r = mu + s * rng.standard_normal((n, 2))
        p = _inside(r, rng.uniform(low, high, n)).mean()
        se = max(np.sqrt(p * (1 - p) / n), 1.0 / n)
        assert lower[i] - 4 * se <= p <= upper[i] + 4 * se, (mu, s, float(lower[i]), p, float(upper[i]))
    # Eagerly the same as under jit and vmap, up to the order XLA sums the degree-20 moments in.
    eager = certified.bounds(jnp.asarray(mus[1]), jnp.asarray(stds[1] * np.eye(2)))
    np.testing.assert_allclose([eager[0], eager[1]], [lower[1], upper[1]], rtol=1e5 * EPS, atol=1e5 * EPS)


@pytest.mark.parametrize("planner", [SCP(), MPPI()], ids=["SCP", "MPPI"])
def test_short_episode_compiles_once_and_keeps_its_limits(scenario, certified, planner):
    step = experiment.compiled_step(scenario, planner)
    state = loop.initial_state(scenario, jax.random.key(0))
    records = []
    for k in jax.random.split(jax.random.key(1), scenario.steps):
        state, rec = step(certified, state, k)
        records.append(rec)
    # A new estimate of the shape: a new model of the same structure, built the model's
    # own way, is new data for the same compiled step.
    other = step_risk(Scenario(steps=16, obstacle=dumbbell(level=(1.0, 1.6))), "certified")
    for k in jax.random.split(jax.random.key(2), 2):
        state, rec = step(other, state, k)
        records.append(rec)
    assert len(step.traces) == 1
    rec = jax.tree.map(lambda *v: np.stack(v), *records)
    assert set(np.unique(rec.status)) <= {NEW, WARM, FALLBACK}
    taken = rec.status != FALLBACK
    assert np.all(rec.risk[taken] <= scenario.step_risk * (1 + 1e-6))
    # The plan heads for the goal: the robot is further along x than it started.
    assert rec.robot[-1, 0] > rec.robot[0, 0] + 1.0


def _closed_loop_statistic(scenario, risk, n):
    records = experiment.closed_loop(scenario, SCP(), risk, n, chunk=n, progress=False)
    # The loop's collision flags against the formula on the true positions after each step.
    after = records.robot[:, 1:, :2] - records.obstacle[:, 1:, :2]
    np.testing.assert_array_equal(records.collision[:, :-1], _inside(after, records.level[:, :-1]))
    summary = experiment.summarise(scenario, records)
    hits = int(records.collision.any(axis=1).sum())
    low = scipy.stats.binomtest(hits, n).proportion_ci(0.95, method="exact").low
    bound = np.nansum(records.risk, axis=1)
    # A certified planner colliding more often than its bound allows is a bug: the rate's
    # lower 95 % limit stays under the mean episode bound (plus 3 standard errors).
    assert low <= bound.mean() + 3 * bound.std(ddof=1) / np.sqrt(n), (hits, n, bound.mean())
    assert summary["collisions"] == hits
    # Most episodes arrive: the limits do not freeze the planner (some fall back and arrive late).
    assert summary["arrived"] >= 0.75
    return summary


# The whole episode (the robot arrives by about 6 s of its 9): 16 episodes in the default
# tier, 200 in the slow one (the study, `python -m examples.mpc`, runs 1,000).
@pytest.mark.parametrize("n", [16, pytest.param(200, marks=pytest.mark.slow)])
def test_closed_loop_collisions_within_the_certified_bound(n):
    full = Scenario()
    _closed_loop_statistic(full, step_risk(full, "certified"), n)
