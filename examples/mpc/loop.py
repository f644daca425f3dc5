r"""The closed loop: filters, the world, one control step, an episode, a batch of episodes.

One control step (`control_step`), at time $t$ with the beliefs of both filters:

1. predict the obstacle's centre $\hat c_k$ and both covariances over the horizon,
   $L_k = \sqrt{\Sigma^{\text{robot}}_k + \Sigma^{\text{obstacle}}_k}$ ($k = 1..N$);
2. re-plan from the last plan shifted by one step (`planners.SCP` or `planners.MPPI`);
3. record the certified bound on the risk of the step about to be taken: the plan's
   $r_1$, valid given everything measured up to $t$;
4. apply $u_0$ to the true robot (with its acceleration noise); move the true obstacle;
   check for a collision with the episode's true shape;
5. measure both positions and update the filters.

An episode is a `lax.scan` of it, a batch a `vmap` of episodes: one compiled program
runs every step of every episode. Since
$P(\text{collision}) \le \sum_t E[P(\text{collision at } t + 1 \mid \text{data to } t)]
\le E[\sum_t r_{1,t}]$, the mean over episodes of $\sum_t r_{1,t}$ bounds the episode's
collision probability: the closed-loop statistic checks against it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from .planners import Horizon
from .risk import StepRisk
from .scenario import Scenario

_H = np.hstack([np.eye(2), np.zeros((2, 2))])


class Gaussian(eqx.Module):
    """A filter's belief `N(mean, cov)` over `(position, velocity)`."""

    mean: Float[Array, " 4"]
    cov: Float[Array, "4 4"]


class Dynamics(eqx.Module):
    """The scenario's linear-Gaussian parts: `(A, B)`, the noises, and the shape's true law."""

    A: Float[Array, "4 4"]
    B: Float[Array, "4 2"]
    robot_q: Float[Array, "4 4"]
    obstacle_q: Float[Array, "4 4"]
    accel_noise: float = eqx.field(static=True)
    obstacle_accel: float = eqx.field(static=True)
    position_noise: float = eqx.field(static=True)
    obstacle_noise: float = eqx.field(static=True)
    level: tuple[float, float] = eqx.field(static=True)

    @staticmethod
    def of(scenario: Scenario) -> Dynamics:
        a, b = (jnp.asarray(m, jnp.float64) for m in scenario.dynamics)
        law = scenario.obstacle.parameters["e"]
        return Dynamics(a, b, scenario.accel_noise**2 * b @ b.T, scenario.obstacle_accel**2 * b @ b.T,
                        scenario.accel_noise, scenario.obstacle_accel, scenario.position_noise,
                        scenario.obstacle_noise, (float(law.low), float(law.high)))

    def predict(self, g: Gaussian, q: Array, u: Array | None = None) -> Gaussian:
        drive = 0.0 if u is None else self.B @ u
        return Gaussian(self.A @ g.mean + drive, self.A @ g.cov @ self.A.T + q)

    @staticmethod
    def update(g: Gaussian, y: Array, noise: float) -> Gaussian:
        h = jnp.asarray(_H)
        s = h @ g.cov @ h.T + noise**2 * jnp.eye(2)
        gain = jnp.linalg.solve(s, h @ g.cov).T
        return Gaussian(g.mean + gain @ (y - h @ g.mean), (jnp.eye(4) - gain @ h) @ g.cov)


class State(eqx.Module):
    """The loop's carry: the truth, both beliefs, the last plan and whether it has collided."""

    robot: Float[Array, " 4"]
    obstacle: Float[Array, " 4"]
    level: Float[Array, ""]
    robot_belief: Gaussian
    obstacle_belief: Gaussian
    plan: Float[Array, "N 2"]
    collided: Array


class Record(eqx.Module):
    """What one control step leaves for the statistics and the pictures."""

    robot: Float[Array, " 4"]
    obstacle: Float[Array, " 4"]
    obstacle_estimate: Float[Array, " 2"]
    obstacle_std: Float[Array, ""]
    horizon: Float[Array, "N 2"]
    risk: Float[Array, ""]
    status: Array
    collision: Array
    level: Float[Array, ""]


def initial_state(scenario: Scenario, key: PRNGKeyArray) -> State:
    """The truth drawn from both filters' priors (so the beliefs are exact), and a still plan."""
    robot_cov, obstacle_cov = (jnp.asarray(c) for c in scenario.initial_covariances())
    robot_mean = jnp.concatenate([jnp.asarray(scenario.start, jnp.float64), jnp.zeros(2)])
    obstacle_mean = jnp.asarray([*scenario.obstacle_start, *scenario.obstacle_velocity], jnp.float64)
    k_r, k_o, k_e = jax.random.split(key, 3)
    robot = robot_mean + jnp.sqrt(jnp.diag(robot_cov)) * jax.random.normal(k_r, (4,))
    obstacle = obstacle_mean + jnp.sqrt(jnp.diag(obstacle_cov)) * jax.random.normal(k_o, (4,))
    law = scenario.obstacle.parameters["e"]
    level = jax.random.uniform(k_e, (), minval=float(law.low), maxval=float(law.high))
    plan = jnp.zeros((scenario.horizon, 2))
    return State(robot, obstacle, level, Gaussian(robot_mean, robot_cov), Gaussian(obstacle_mean, obstacle_cov),
                 plan, jnp.asarray(False))


def _prediction(dyn: Dynamics, state: State, n: int):
    # Both covariances k = 1..N steps ahead; the robot's does not depend on the plan.
    def one(carry, _):
        r, o = carry
        r, o = dyn.predict(r, dyn.robot_q), dyn.predict(o, dyn.obstacle_q)
        return (r, o), (o.mean[:2], r.cov[0, 0] + o.cov[0, 0])

    _, (means, var) = jax.lax.scan(one, (state.robot_belief, state.obstacle_belief), None, length=n)
    # Both filters treat the axes alike: the relative covariance is s^2 I, its root diagonal.
    sqrt_covs = jnp.sqrt(var)[:, None, None] * jnp.eye(2)
    return means, sqrt_covs


def _inside(scenario: Scenario, relative: Array, level: Array) -> Array:
    values = {"x1": relative[0], "x2": relative[1], "e": level}
    inside = []
    for c in scenario.obstacle.constraints:
        p = c.polynomial.evaluate(values)
        inside.append((c.lower <= p) & (p <= c.upper))
    return jnp.all(jnp.stack(inside))


def control_step(scenario: Scenario, planner, risk: StepRisk, state: State, key: PRNGKeyArray) -> tuple[State, Record]:
    """One re-plan, one applied control, one measurement of each (see the module docstring).

    **Arguments:**

    - `scenario`: the `Scenario` (static: it fixes shapes and constants).
    - `planner`: `planners.SCP()` or `planners.MPPI()`.
    - `risk`: a `StepRisk` (traced: a new model of the same structure is new data).
    - `state`: the loop's `State`; `key`: this step's randomness.

    **Returns:** `(next state, Record)`.
    """
    horizon, dyn = Horizon.of(scenario), Dynamics.of(scenario)
    k_plan, k_w, k_a, k_y, k_o = jax.random.split(key, 5)
    means, sqrt_covs = _prediction(dyn, state, scenario.horizon)
    warm = jnp.concatenate([state.plan[1:], state.plan[-1:]])
    plan = planner(risk, horizon, state.robot_belief.mean, means, sqrt_covs, warm, k_plan)
    u = plan.controls[0]
    robot = dyn.A @ state.robot + dyn.B @ (u + dyn.accel_noise * jax.random.normal(k_w, (2,)))
    obstacle = dyn.A @ state.obstacle + dyn.B @ (dyn.obstacle_accel * jax.random.normal(k_a, (2,)))
    collision = _inside(scenario, robot[:2] - obstacle[:2], state.level)
    y_robot = robot[:2] + dyn.position_noise * jax.random.normal(k_y, (2,))
    y_obstacle = obstacle[:2] + dyn.obstacle_noise * jax.random.normal(k_o, (2,))
    robot_belief = dyn.update(dyn.predict(state.robot_belief, dyn.robot_q, u), y_robot, dyn.position_noise)
    obstacle_belief = dyn.update(dyn.predict(state.obstacle_belief, dyn.obstacle_q), y_obstacle, dyn.obstacle_noise)
    record = Record(state.robot, state.obstacle, state.obstacle_belief.mean[:2],
                    jnp.sqrt(state.obstacle_belief.cov[0, 0]), horizon.positions(state.robot_belief.mean,
                                                                                 plan.controls),
                    plan.upper[0], plan.status, collision, state.level)
    new = State(robot, obstacle, state.level, robot_belief, obstacle_belief, plan.controls,
                state.collided | collision)
    return new, record


def episode(scenario: Scenario, planner, risk: StepRisk, key: PRNGKeyArray) -> Record:
    """`scenario.steps` control steps from a fresh draw of the truth; the records stacked."""
    k0, k_steps = jax.random.split(key)
    state = initial_state(scenario, k0)
    keys = jax.random.split(k_steps, scenario.steps)
    step = lambda s, k: control_step(scenario, planner, risk, s, k)
    return jax.lax.scan(step, state, keys)[1]


def episodes(scenario: Scenario, planner, risk: StepRisk, keys: PRNGKeyArray) -> Record:
    """`episode` for every key: records with a leading batch axis."""
    return jax.vmap(lambda k: episode(scenario, planner, risk, k))(keys)
