r"""The planning scenario: a planar double integrator among three uncertain, nonconvex obstacles.

Every obstacle is a set of polynomial constraints over *local* state variables
`x1, x2`, the robot's position relative to the obstacle's reference point
$c(t) = c_0 + v t$, so a static and a moving obstacle are handled alike: the state
passed to the risk model at step $t$ is $s_t - c(t)$. The obstacle's own
uncertainty (shape, size, offset) is in its other variables.

Each obstacle also carries a `hull`: a box in local coordinates that holds its
unsafe set for *every* value of its parameters (derived in each constructor's
docstring, checked by sampling in the tests). It is what lets the risk be
localised (see `risk.py`).

The robot's position error is linear-Gaussian: an open-loop double integrator with
acceleration noise, so $\Sigma_t$ follows from the discrete Lyapunov recursion and
does not depend on the plan.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from momrisk_jax import Constraint, Polynomial, Problem, StateSpec, beta, parse_polynomial, uniform
from momrisk_jax.advanced import Distribution

STATE = ("x1", "x2")

# The paper's Example 1 obstacle, verbatim: -0.1 <= P <= 0.2 with q ~ Beta(4, 4) on [0, 1].
EXAMPLE1 = "-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q"


def _frame(angle: float, scale: float) -> tuple[Polynomial, Polynomial]:
    """Shape coordinates $u = R(\\theta)^T x / a$ as polynomials in the local state `x1, x2`."""
    x1, x2 = Polynomial.variable("x1"), Polynomial.variable("x2")
    # Exact zeros at multiples of pi/2: cos(pi/2) = 6e-17 would otherwise couple x1
    # and x2 (and a moving obstacle's offset) in every monomial, and the moment plan
    # then needs one tensor rule over all of them (41^3 nodes for the dumbbell at
    # d = 20, instead of a 41 x 41 rule and a 21-point one).
    c, s = (0.0 if abs(v) < 1e-12 else v for v in (math.cos(angle), math.sin(angle)))
    return (c * x1 + s * x2) * (1.0 / scale), (-s * x1 + c * x2) * (1.0 / scale)


def _box_of_rotated(half: np.ndarray, angle: float, scale: float) -> np.ndarray:
    """Axis-aligned box `[[lo1, lo2], [hi1, hi2]]` around $R(\\theta) a [-h, h]$."""
    rot = np.abs(np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]))
    r = scale * rot @ half
    return np.stack([-r, r])


@dataclasses.dataclass(frozen=True, eq=False)
class Obstacle:
    """An uncertain obstacle: unsafe set, hull and (possibly moving) reference point.

    **Fields:**

    - `name`: for plots and tables.
    - `constraints`: the unsafe set is where all of them hold, as polynomials in the
        local `x1, x2` and the obstacle's parameters.
    - `parameters`: the obstacle's own uncertain variables and their distributions.
    - `hull`: `(2, 2)` box `[lo, hi]` in local coordinates holding the unsafe set for
        every parameter value.
    - `start`, `velocity`: the reference point $c(t) = $ `start + t * velocity`.
    """

    name: str
    constraints: tuple[Constraint, ...]
    parameters: Mapping[str, Distribution]
    hull: np.ndarray
    start: np.ndarray
    velocity: np.ndarray

    def reference(self, times: np.ndarray) -> np.ndarray:
        """Reference points at `times` (seconds), shape `(len(times), 2)`."""
        return self.start + np.asarray(times)[:, None] * self.velocity

    def problem(self, noise: Distribution, low, high) -> Problem:
        """The obstacle as a risk problem with state `x1, x2` in the workspace box `[low, high]`.

        **Arguments:**

        - `noise`: the distribution of each state variable's noise (its standardised
            noise, for a model with a square-root covariance).
        - `low`, `high`: the workspace box of the local state.

        **Returns:** a `Problem`.
        """
        return Problem(
            variables={"x1": noise, "x2": noise, **self.parameters},
            constraints=self.constraints,
            state=StateSpec(STATE, np.asarray(low, float), np.asarray(high, float)),
        )


def example1_obstacle(centre, scale: float = 1.5, angle: float = math.pi / 2) -> Obstacle:
    r"""The paper's Example 1 set, $-0.1 \le -u_1^4 + \frac12(u_1^2 - u_2^2) + 0.1 q \le 0.2$.

    A dog-bone: it is narrowest across $u_1 = 0$. Placed by $u = R^T (x - c) / a$;
    `angle = pi/2` stands it upright, so it blocks a path along the $x$ axis.

    Hull: unsafe needs $P \ge -0.1$. As $-\frac12 u_2^2 \le 0$ and $0.1 q \le 0.1$, that
    gives $u_1^4 - \frac12 u_1^2 \le 0.2$, i.e. $u_1^2 \le (0.5 + \sqrt{1.05})/2$; and
    as $-u_1^4 + \frac12 u_1^2 \le 1/16$, $\frac12 u_2^2 \le 0.2 + 1/16$.
    """
    u1, u2 = _frame(angle, scale)
    poly = parse_polynomial(EXAMPLE1).substitute({"x1": u1, "x2": u2})
    half = np.array([math.sqrt((0.5 + math.sqrt(1.05)) / 2.0), math.sqrt(2.0 * (0.2 + 1.0 / 16.0))])
    return Obstacle(
        "Example 1 (q ~ Beta(4,4))",
        (Constraint(poly, -0.1, 0.2),),
        {"q": beta(4.0, 4.0)},
        _box_of_rotated(half, angle, scale),
        np.asarray(centre, float),
        np.zeros(2),
    )


def star_obstacle(centre, radius=(0.75, 1.0), dent: float = 1.0) -> Obstacle:
    r"""A four-pointed star of uncertain size, $u_1^4 + u_2^4 - \kappa u_1^2 u_2^2 \le r^4$, $r \sim U$.

    In polar form $\rho(\theta)^4 (1 - \beta \sin^2 2\theta) = r^4$ with
    $\beta = (2 + \kappa)/4$; any $\kappa > 0$ dents the sides (the boundary's
    curvature at $\theta = 0$ has the sign of $1 - 2\beta$), so the set is nonconvex.
    The tips are on the diagonals. That is also where the quartic form grows
    slowest, so the box it is scaled over has its corners there: the tighter the
    range of the polynomial over the box, the tighter the certificate.

    Hull: at the largest $u_1$ on $\{Q \le r^4\}$, $\partial Q / \partial u_2 = 0$, so
    $u_2 = 0$ ($u_1 = r$) or $u_2^2 = \kappa u_1^2 / 2$ ($u_1 = r (1 - \kappa^2/4)^{-1/4}$);
    for $0 < \kappa < 2$ the second is larger. The same for $u_2$.
    """
    x1, x2 = Polynomial.variable("x1"), Polynomial.variable("x2")
    r = Polynomial.variable("r")
    poly = x1**4 + x2**4 - dent * x1**2 * x2**2 - r**4
    half = radius[1] * (1.0 - dent**2 / 4.0) ** -0.25
    # One-sided: for dent <= 2 the quartic form is >= 0, so P >= -r_max^4 > lower always.
    lower = -(radius[1] ** 4) - 1.0
    return Obstacle(
        f"star (r ~ U{tuple(radius)})",
        (Constraint(poly, lower, 0.0),),
        {"r": uniform(*radius)},
        np.array([[-half, -half], [half, half]]),
        np.asarray(centre, float),
        np.zeros(2),
    )


def dumbbell_obstacle(
    start, velocity, scale: float = 0.8, level: float = 1.2, offset: float = 0.4, angle: float = 0.0
) -> Obstacle:
    r"""A moving dumbbell $(u_1^2 - 1)^2 + 4 u_2^2 \le e$ whose position along its track is uncertain.

    For $1 < e$ the two lobes (around $u_1 = \pm 1$) join through a waist of
    half-width $\sqrt{(e - 1)/4}$, so the set is connected and nonconvex. Its centre
    is $c(t) + o\,\hat v$ with $o \sim U(-\text{offset}, \text{offset})$ (when it set
    off is not known exactly), $\hat v$ the unit direction of motion.

    Hull: $|u_1| \le \sqrt{1 + \sqrt e}$, $|u_2| \le \sqrt{e}/2$, widened by the
    offset's support along $\hat v$.
    """
    velocity = np.asarray(velocity, float)
    direction = velocity / np.linalg.norm(velocity)
    o = Polynomial.variable("o")
    x1, x2 = Polynomial.variable("x1"), Polynomial.variable("x2")
    shifted = {"x1": x1 - float(direction[0]) * o, "x2": x2 - float(direction[1]) * o}
    u1, u2 = (u.substitute(shifted) for u in _frame(angle, scale))
    poly = (u1**2 - 1.0) ** 2 + 4.0 * u2**2
    half = np.array([math.sqrt(1.0 + math.sqrt(level)), math.sqrt(level) / 2.0])
    hull = _box_of_rotated(half, angle, scale) + np.stack([-1.0, 1.0])[:, None] * offset * np.abs(direction)
    return Obstacle(
        f"moving dumbbell (offset ~ U(+-{offset}))",
        # P >= 0 always, so the lower side is no constraint: P <= e is the set.
        (Constraint(poly, -1.0, level),),
        {"o": uniform(-offset, offset)},
        hull,
        np.asarray(start, float),
        velocity,
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    r"""Start, goal, dynamics, noise, obstacles and risk budget of one planning problem.

    The robot state is $(p_1, p_2, v_1, v_2)$ with
    $x_{t+1} = A x_t + B (u_t + w_t)$, $w_t \sim N(0, W)$: the plan fixes the mean
    and the error evolves open loop, so $\Sigma_{t+1} = A \Sigma_t A^T + B W B^T$.

    **Fields:**

    - `obstacles`: the uncertain obstacles.
    - `steps`, `dt`: $T$ and the step length (s); positions are $t = 0..T$.
    - `start`, `goal`: positions; the robot starts and must end at rest.
    - `max_accel`: $|u_{t,i}| \le$ `max_accel`.
    - `accel_cov`: $W$, the per-step acceleration noise covariance.
    - `initial_cov`: $\Sigma_0$, `(4, 4)`.
    - `delta`: the total risk budget $\Delta$ (Boole over steps and obstacles).
    - `step_delta`: $\Delta_t$, the budget of each step (summed over obstacles).
    - `sigmas`: $k$: each standardised noise component is truncated at $\pm k$ for the
        certificates, and the Gaussian mass beyond is added to the bound.
    - `degree`: the certificates' degree.
    - `via`: waypoints of the risk-unaware warm start (start and goal excluded).
    - `extent`: `(2, 2)` box `[lo, hi]` of the map (positions), the state box of the
        certified models.
    """

    obstacles: tuple[Obstacle, ...]
    steps: int
    dt: float
    start: np.ndarray
    goal: np.ndarray
    max_accel: float
    accel_cov: np.ndarray
    initial_cov: np.ndarray
    delta: float
    step_delta: float
    sigmas: float
    degree: int
    via: np.ndarray
    extent: np.ndarray

    @property
    def times(self) -> np.ndarray:
        return self.dt * np.arange(self.steps + 1)

    @property
    def dynamics(self) -> tuple[np.ndarray, np.ndarray]:
        """`(A, B)` of the double integrator."""
        eye, zero = np.eye(2), np.zeros((2, 2))
        a = np.block([[eye, self.dt * eye], [zero, eye]])
        b = np.vstack([0.5 * self.dt**2 * eye, self.dt * eye])
        return a, b

    def position_map(self) -> tuple[np.ndarray, np.ndarray]:
        """The affine map from controls to mean positions.

        **Returns:** `(M, m)` with positions `= (M @ u.ravel()).reshape(T + 1, 2) + m`
        for controls `u` of shape `(T, 2)`; `M` has shape `(T + 1, 2, 2 T)`.
        """
        a, b = self.dynamics
        n = self.steps
        x0 = np.concatenate([self.start, np.zeros(2)])
        m = np.zeros((n + 1, 2, 2 * n))
        offset = np.zeros((n + 1, 2))
        x, gain = x0, np.zeros((4, 2 * n))
        for t in range(n + 1):
            offset[t], m[t] = x[:2], gain[:2]
            if t < n:
                x = a @ x
                gain = a @ gain
                gain[:, 2 * t : 2 * t + 2] += b
        return m, offset

    def positions(self, controls: np.ndarray) -> np.ndarray:
        """Mean positions `(T + 1, 2)` under controls `(T, 2)`."""
        m, offset = self.position_map()
        return m @ np.asarray(controls).ravel() + offset

    def terminal_map(self) -> tuple[np.ndarray, np.ndarray]:
        """`(G, g)` with the final state `x_T = G @ u.ravel() + g` (to pin it to the goal, at rest)."""
        a, b = self.dynamics
        n = self.steps
        g = np.linalg.matrix_power(a, n) @ np.concatenate([self.start, np.zeros(2)])
        gain = np.hstack([np.linalg.matrix_power(a, n - 1 - t) @ b for t in range(n)])
        return gain, g

    def position_covariances(self) -> np.ndarray:
        """$\\Sigma_t$ of the position error, shape `(T + 1, 2, 2)`."""
        a, b = self.dynamics
        cov, out = self.initial_cov, []
        for _ in range(self.steps + 1):
            out.append(cov[:2, :2])
            cov = a @ cov @ a.T + b @ self.accel_cov @ b.T
        return np.array(out)

    def sqrt_covs(self) -> np.ndarray:
        """$L_t$ with $L_t L_t^T = \\Sigma_t$ (Cholesky), shape `(T + 1, 2, 2)`."""
        return np.linalg.cholesky(self.position_covariances())

    def references(self) -> np.ndarray:
        """Obstacle reference points at every step, shape `(T + 1, n_obstacles, 2)`."""
        return np.stack([o.reference(self.times) for o in self.obstacles], axis=1)


# The obstacles of the example, by name, in the order they stand along the way.
OBSTACLES = ("example1", "star", "dumbbell")


def make_scenario(
    steps: int = 40,
    degree: int = 20,
    *,
    delta: float = 0.05,
    sigmas: float = 5.0,
    obstacles: tuple[str, ...] | None = None,
) -> Scenario:
    """The scenario of the example: 10 s from (0, 0) to (10, 0), three obstacles across the way.

    The noise is specified in continuous time (acceleration white noise of
    intensity `q_c`), so the position uncertainty along the path does not depend on
    `steps`: only the resolution of the plan does.

    **Arguments:**

    - `steps`: $T$.
    - `degree`: the certificates' degree.
    - `delta`: the total risk budget.
    - `sigmas`: truncation $k$ of each standardised noise component.
    - `obstacles`: which of `OBSTACLES` to place (`None`: all three), in that order
        whatever the order given; each stands where it stands in the full scenario.

    **Returns:** a `Scenario`.
    """
    horizon = 10.0
    dt = horizon / steps
    # Gusts stronger along p1 than p2, and axis-aligned: L_t then stays diagonal, the
    # zeros of its bound tell the risk model so, and a polynomial separable in x1 and
    # x2 keeps separate quadratures for them. (Tilted gusts work as well, with a full
    # L_t, at about ten times the cost for the moving obstacle.)
    q_c = np.diag([0.009, 0.004]) ** 2
    chosen = OBSTACLES if obstacles is None else tuple(obstacles)
    unknown = set(chosen) - set(OBSTACLES)
    if unknown or not chosen:
        raise ValueError(f"make_scenario: obstacles must be a non-empty subset of {OBSTACLES}, got {chosen!r}")
    build = {
        "example1": lambda: example1_obstacle((2.6, 0.0)),
        "star": lambda: star_obstacle((5.6, -0.3)),
        "dumbbell": lambda: dumbbell_obstacle((7.8, 3.9), (0.0, -0.7), angle=math.pi / 2),
    }
    obstacles = tuple(build[name]() for name in OBSTACLES if name in chosen)
    return Scenario(
        obstacles=obstacles,
        steps=steps,
        dt=dt,
        start=np.array([0.0, 0.0]),
        goal=np.array([10.0, 0.0]),
        max_accel=1.5,
        accel_cov=q_c / dt,
        initial_cov=np.diag([0.03, 0.03, 0.01, 0.01]) ** 2,
        delta=delta,
        # A single step may take at most 40 % of the budget: risk must be spread
        # over the approach rather than spent at one point.
        step_delta=0.4 * delta,
        sigmas=sigmas,
        degree=degree,
        via=np.array([[1.3, 1.8], [3.9, 2.0], [6.0, 1.5]]),
        extent=np.array([[-1.0, -3.0], [11.0, 4.0]]),
    )
