r"""The closed-loop scenario: a double integrator crosses the path of a moving, uncertain dumbbell.

Everything is linear-Gaussian except the obstacle's shape, so every belief is exact:

- **Robot.** $x = (p, v) \in \mathbb R^4$, $x_{t+1} = A x_t + B (u_t + w_t)$,
  $w_t \sim N(0, \sigma_w^2 I)$; it measures its position, $y_t = p_t + N(0, \sigma_y^2 I)$,
  and a Kalman filter keeps the belief $N(\hat x_t, P_t)$.
- **Obstacle.** Its centre $c$ moves at a nearly constant velocity,
  $(c, \dot c)_{t+1} = A (c, \dot c)_t + B a_t$, $a_t \sim N(0, \sigma_a^2 I)$, and is
  measured with noise $\sigma_o$; a second Kalman filter estimates it. The true initial
  state is drawn from the filter's prior, so the filter's belief is the true conditional law.
- **Shape.** A dumbbell $(u_1^2 - 1)^2 + 4 u_2^2 \le e$, $u = (p - c)/a$, with its level
  $e \sim U(e_0, e_1)$ unknown (each episode draws one and keeps it): the lobes and the
  waist between them grow with $e$, and the set is nonconvex for every $e > 1$.

The risk of the planned step $k$ is then that of the relative position
$r = p - c \sim N(\hat p_k - \hat c_k, \Sigma^{\text{robot}}_k + \Sigma^{\text{obstacle}}_k)$
against the dumbbell's set. Both filters treat the two axes alike and independently, so
that covariance is $s_k^2 I$: its square root $L_k = s_k I$ is diagonal, and the risk
model is told so by the zeros of its `sqrt_cov_bound`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from momrisk_jax import Constraint, Polynomial, truncated_normal, uniform

from ..trajopt.scenario import STATE, Obstacle


def dumbbell(scale: float = 0.8, level: tuple[float, float] = (1.1, 1.5)) -> Obstacle:
    r"""The obstacle, at the origin: $(u_1^2 - 1)^2 + 4 u_2^2 \le e$, $u = x / a$, $e \sim U$(`level`).

    The polynomial is a sum of one term in each of $x_1$, $x_2$, $e$, so the risk model's
    moments need one short quadrature per variable, not a tensor rule over all three.

    Hull: $(u_1^2 - 1)^2 \le e$ gives $u_1^2 \le 1 + \sqrt e$, and $4 u_2^2 \le e$; at the
    largest level, times $a$.
    """
    x1, x2, e = (Polynomial.variable(v) for v in (*STATE, "e"))
    u1, u2 = x1 * (1.0 / scale), x2 * (1.0 / scale)
    poly = (u1**2 - 1.0) ** 2 + 4.0 * u2**2 - e
    top = level[1]
    half = scale * np.array([math.sqrt(1.0 + math.sqrt(top)), math.sqrt(top) / 2.0])
    return Obstacle(
        f"dumbbell (level ~ U{tuple(level)})",
        # P >= -e >= -level[1] always: only the upper side is a constraint.
        (Constraint(poly, -top - 1.0, 0.0),),
        {"e": uniform(*level)},
        np.stack([-half, half]),
        np.zeros(2),
        np.zeros(2),
    )


def _double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    eye, zero = np.eye(2), np.zeros((2, 2))
    return np.block([[eye, dt * eye], [zero, eye]]), np.vstack([0.5 * dt**2 * eye, dt * eye])


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    r"""One closed-loop planning problem.

    **Fields:**

    - `dt`, `horizon`, `steps`: step length (s), the planner's horizon $N$ and the
      episode's length.
    - `start`, `goal`: positions; the robot starts at rest.
    - `max_accel`: $|u_{t,i}| \le$ `max_accel`.
    - `accel_noise`, `position_noise`: the robot's $\sigma_w$ and $\sigma_y$.
    - `initial_std`: the robot's initial belief, standard deviations of `(p, v)`.
    - `obstacle`: its shape (`dumbbell`); `obstacle_start`, `obstacle_velocity` the prior
      mean of its centre and velocity, `obstacle_std` their prior standard deviations,
      `obstacle_accel`, `obstacle_noise` its $\sigma_a$ and $\sigma_o$.
    - `step_risk`, `horizon_risk`: the chance constraints, per planned step and summed
      over the horizon (Boole).
    - `sigmas`: $k$: the certified model's noise is $N(0, 1)$ truncated at $\pm k$ per
      standardised component, and the Gaussian mass beyond is added to the bound.
    - `degree`: the certificates' degree (20, 30 and 40 are shipped: no solve).
    """

    dt: float = 0.25
    horizon: int = 15
    steps: int = 36
    start: tuple[float, float] = (0.0, 0.0)
    goal: tuple[float, float] = (10.0, 0.0)
    max_accel: float = 1.5
    accel_noise: float = 0.05
    position_noise: float = 0.03
    initial_std: tuple[float, float] = (0.03, 0.02)
    obstacle: Obstacle = dataclasses.field(default_factory=dumbbell)
    obstacle_start: tuple[float, float] = (5.0, -2.0)
    obstacle_velocity: tuple[float, float] = (0.0, 0.5)
    obstacle_std: tuple[float, float] = (0.3, 0.15)
    obstacle_accel: float = 0.15
    obstacle_noise: float = 0.1
    step_risk: float = 0.01
    horizon_risk: float = 0.02
    sigmas: float = 4.0
    degree: int = 20

    @property
    def dynamics(self) -> tuple[np.ndarray, np.ndarray]:
        """`(A, B)` of the double integrator (the robot's and the obstacle's centre's)."""
        return _double_integrator(self.dt)

    def noise(self):
        """The standardised noise of each relative-position component, as the certified model sees it."""
        return truncated_normal(0.0, 1.0, -self.sigmas, self.sigmas)

    def initial_covariances(self) -> tuple[np.ndarray, np.ndarray]:
        """The two filters' prior covariances `(robot, obstacle)`, each `(4, 4)`."""
        robot = np.diag(np.repeat(np.square(self.initial_std), 2))
        obstacle = np.diag(np.repeat(np.square(self.obstacle_std), 2))
        return robot, obstacle

    def max_relative_std(self) -> float:
        r"""The largest $s_k$ any re-plan can see: the filters' covariances do not depend on the data.

        Both filters run from their priors with a measurement every step, so their
        covariances are the same in every episode; the largest horizon-$N$ prediction
        over the episode bounds every $L_k = s_k I$ (the model's `sqrt_cov_bound`).
        """
        a, b = self.dynamics
        (robot, obstacle) = self.initial_covariances()
        h = np.hstack([np.eye(2), np.zeros((2, 2))])
        worst = 0.0
        for _ in range(self.steps + 1):
            pr, po = robot, obstacle
            for _ in range(self.horizon):
                pr = a @ pr @ a.T + self.accel_noise**2 * b @ b.T
                po = a @ po @ a.T + self.obstacle_accel**2 * b @ b.T
                worst = max(worst, math.sqrt((pr + po)[0, 0]))
            robot = _kalman_covariance(a @ robot @ a.T + self.accel_noise**2 * b @ b.T, h, self.position_noise)
            obstacle = _kalman_covariance(a @ obstacle @ a.T + self.obstacle_accel**2 * b @ b.T, h, self.obstacle_noise)
        return worst


def _kalman_covariance(prior: np.ndarray, h: np.ndarray, noise: float) -> np.ndarray:
    gain = prior @ h.T @ np.linalg.inv(h @ prior @ h.T + noise**2 * np.eye(len(h)))
    return (np.eye(len(prior)) - gain @ h) @ prior
