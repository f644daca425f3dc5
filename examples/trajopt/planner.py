r"""Chance-constrained trajectory optimisation with SLSQP fed by JAX derivatives.

Decision variables are the controls $u_0, \dots, u_{T-1}$ (the dynamics are linear,
so the mean positions are an affine function of them, `Scenario.position_map`, and
the covariances do not depend on them at all). The problem is

$$\min_u \; \sum_t \lVert s_{t+1} - s_t \rVert + \sum_t \Delta t\, \lVert u_t \rVert^2
\quad\text{s.t.}\quad x_T = (\text{goal}, 0),\; |u_{t,i}| \le \bar u,\;
\sum_j r_{tj} \le \Delta_t \;\forall t,\; \sum_{t,j} r_{tj} \le \Delta,$$

with $r_{tj}$ the risk method's per-step, per-obstacle value (Boole's inequality
over obstacles within a step, and over steps and obstacles in total).
"""

from __future__ import annotations

import copy
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.optimize

from .risk import RiskMethod
from .scenario import Scenario

# Within this much of its budget a chance constraint counts as active.
ACTIVE_TOL = 1e-3
# Retries after a failed SLSQP run: C scaled by these, first steps 1/CAUTION^2 of a
# Newton step (see `Planner.optimise`).
_CAUTION = (4.0, 16.0)
# Trust-region rounds (see `Planner.optimise`): at most this many; stop when a round
# inside its region gains less than this fraction of the cost, or the radius (in
# standard deviations) falls below the last.
_ROUNDS = 40
_TRUST_FTOL = 1e-6
_MIN_RADIUS = 1e-3
# Keeps the path length differentiable where the robot stands still.
_LENGTH_EPS = 1e-6


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """An optimised (or warm-start) trajectory and how the solver fared.

    **Fields:**

    - `method`: the risk method's name (or `"warm start"`).
    - `controls`: `(T, 2)`; `positions`: `(T + 1, 2)` mean positions.
    - `cost`: path length plus control effort.
    - `risk`: `(T + 1, n_obstacles)` the method's values at the solution (what the
        chance constraints sum: for a certified method its upper bounds).
    - `lower`: the same for the method's lower bounds (0 where it has none).
    - `active`: the active chance constraints, as `"step t"` or `"total"`.
    - `success`, `message`, `iterations`: SLSQP's report.
    - `wall_s`: time spent solving (after `Planner.compile`, the warm solve; on a
        planner not compiled before, its compilation too).
    """

    method: str
    controls: np.ndarray
    positions: np.ndarray
    cost: float
    risk: np.ndarray
    lower: np.ndarray
    active: tuple[str, ...]
    success: bool
    message: str
    iterations: int
    wall_s: float


class Planner:
    """The jitted cost and chance constraints of one scenario under one risk method.

    Compiled once, on first use; `evaluate` and `optimise` then share the compilation.

    **Arguments:**

    - `scenario`: the problem.
    - `method`: which risk values the chance constraints use.
    """

    def __init__(self, scenario: Scenario, method: RiskMethod):
        self.scenario, self.method = scenario, method
        m, offset = scenario.position_map()
        self._map, self._offset = jnp.asarray(m), jnp.asarray(offset)
        self._sqrt_covs = jnp.asarray(scenario.sqrt_covs())
        self._references = jnp.asarray(scenario.references())
        self._terminal = scenario.terminal_map()
        self._target = np.concatenate([scenario.goal, np.zeros(2)])
        self._positions = jax.jit(self._position_fn)
        self._cost = jax.jit(jax.value_and_grad(self._cost_fn))
        self._hessian = jax.jit(jax.hessian(self._cost_fn))
        self._risk = jax.jit(self._risk_fn)
        self._last = (None, None)

    def _position_fn(self, u):
        return self._map @ u + self._offset

    def _cost_fn(self, u):
        steps = jnp.diff(self._position_fn(u), axis=0)
        length = jnp.sum(jnp.sqrt(jnp.sum(steps**2, axis=1) + _LENGTH_EPS**2))
        return length + self.scenario.dt * jnp.sum(u**2)

    def _risk_fn(self, u):
        lower, upper, d_upper = self.method.bounds_and_jacobian(self._position_fn(u), self._sqrt_covs, self._references)
        # Chain rule through the (constant) control-to-position map: row t is
        # d(sum_j r_tj)/ds_t @ ds_t/du.
        return upper, jnp.einsum("ti,tik->tk", d_upper.sum(axis=1), self._map), lower

    def _risk_at(self, u: np.ndarray):
        # SLSQP asks for a constraint's value and its Jacobian in separate calls at
        # the same point: evaluate once.
        key = u.tobytes()
        if self._last[0] != key:
            self._last = (key, tuple(np.asarray(v) for v in self._risk(jnp.asarray(u))))
        return self._last[1]

    def _constraints(self) -> list[dict]:
        # In log space: a collision probability falls off roughly exponentially with
        # the distance to an obstacle, so log r is close to linear in the plan, which
        # keeps SLSQP's linearised steps honest (in linear units a step from a point
        # with r ~ 1e-6 can land deep inside an obstacle, where the bound is flat at 1
        # and nothing leads back out). All values are > 0: the tail mass at least.
        sc = self.scenario
        g_map, g = self._terminal

        def per_step(u):
            r, jac, _ = self._risk_at(u)
            total = r.sum(axis=1)
            return np.log(sc.step_delta) - np.log(total), -jac / total[:, None]

        def overall(u):
            r, jac, _ = self._risk_at(u)
            total = r.sum()
            return np.atleast_1d(np.log(sc.delta) - np.log(total)), -jac.sum(axis=0, keepdims=True) / total

        return [
            {"type": "eq", "fun": lambda u: g_map @ u + g - self._target, "jac": lambda u: g_map},
            {"type": "ineq", "fun": lambda u: per_step(u)[0], "jac": lambda u: per_step(u)[1]},
            {"type": "ineq", "fun": lambda u: overall(u)[0], "jac": lambda u: overall(u)[1]},
        ]

    def _plan(self, u, name, success, message, iterations, wall) -> Plan:
        risk, _, lower = self._risk_at(u)
        return Plan(
            name,
            u.reshape(-1, 2),
            np.asarray(self._positions(u)),
            float(self._cost(u)[0]),
            risk,
            lower,
            active_constraints(self.scenario, risk),
            success,
            message,
            iterations,
            wall,
        )

    def with_budget(self, delta: float, step_delta: float) -> "Planner":
        """This planner for other risk budgets, sharing its compiled functions.

        The budgets are only the chance constraints' right-hand sides (numpy, outside
        the jitted functions), so a sweep over them compiles once.

        **Arguments:**

        - `delta`, `step_delta`: the new `Scenario.delta` and `Scenario.step_delta`.

        **Returns:** a `Planner`.
        """
        other = copy.copy(self)
        other.scenario = dataclasses.replace(self.scenario, delta=delta, step_delta=step_delta)
        other._last = (None, None)
        return other

    def compile(self, controls: np.ndarray) -> float:
        """Trace and compile the cost and the chance constraints (once per planner), at `controls`.

        **Returns:** the seconds it took, so that a solve after it is timed warm.
        """
        start = time.perf_counter()
        u = jnp.asarray(np.asarray(controls, float).ravel())
        jax.block_until_ready((self._cost(u), self._hessian(u), self._risk(u), self._positions(u)))
        return time.perf_counter() - start

    def evaluate(self, controls: np.ndarray, name: str | None = None) -> Plan:
        """A `Plan` for given controls, without optimising: cost, risk values, active constraints."""
        return self._plan(np.asarray(controls, float).ravel(), name or self.method.name, True, "not optimised", 0, 0.0)

    def optimise(self, initial: np.ndarray, maxiter: int = 200, trust: float | None = None) -> Plan:
        r"""Solve the chance-constrained problem with SLSQP from `initial` controls.

        SLSQP starts its quasi-Newton Hessian at the identity, and has no trust
        region. So it works in $z = C u$, with $C^T C$ the cost's Hessian at the
        start: there the identity is about right, and the first steps have the size
        of the cost's own curvature.

        A localised bound is flat at its tail mass wherever a step's noise box misses
        the obstacle, and rises through a thin shell: the linearised constraints see
        nothing of a shell until a step is in it, and a step the cost's size can
        jump across it into the obstacle. Two remedies:

        - `trust=None`: if SLSQP fails, or ends infeasible, it is run again from the
          same start with $C$ scaled by each of `_CAUTION` in turn (the identity then
          overestimates the curvature, and the first steps are short).
        - `trust=rho`: a trust region in the positions (`_trust_region`). Each round
          is one SLSQP solve with every mean position within `rho` of its noise
          box's half-width per standard deviation ($\rho \sum_j |L_{t,ij}|$) of the
          round's start. It cannot step more than that into a shell it did not
          see. A result that is feasible and cheaper (or, from an infeasible start,
          less infeasible) is accepted, and the region doubled if it was binding;
          anything else is rejected, and the region quartered.

        **Arguments:**

        - `initial`: warm-start controls, `(T, 2)` (with `trust`, rounds from an
          infeasible start are accepted while they reduce the violation).
        - `maxiter`: SLSQP's iteration limit (per round with `trust`).
        - `trust`: the initial trust radius in standard deviations, or `None`.

        **Returns:** a `Plan`; `success` is SLSQP's own verdict on the last run (with
        `trust`: whether the last round converged inside its region), and the final
        point is kept even when it is `False`, so that it can still be verified and
        reported.
        """
        start = time.perf_counter()
        u0 = np.asarray(initial, float).ravel()
        hessian = np.asarray(self._hessian(jnp.asarray(u0)))
        chol = np.linalg.cholesky(hessian).T
        c_inv = scipy.linalg.solve_triangular(chol, np.eye(u0.size))
        if trust is not None:
            u, success, message, iterations = self._trust_region(chol, c_inv, u0, maxiter, trust)
        else:
            iterations = 0
            for caution in (1.0, *_CAUTION):
                result = self._slsqp(caution * chol, c_inv / caution, u0, maxiter)
                iterations += int(result.nit)
                u = c_inv @ result.x / caution
                if result.success and self._feasible(u):
                    break
            success, message = bool(result.success), str(result.message)
        wall = time.perf_counter() - start
        return self._plan(u, self.method.name, success, message, iterations, wall)

    def _trust_region(self, c, c_inv, u, maxiter, radius):
        # Rounds of SLSQP, each within a box around the round's start positions. A
        # round's result is accepted if it is better in (violation, cost), in that order.
        sigma = np.abs(np.asarray(self._sqrt_covs)).sum(axis=2)  # (T + 1, 2)
        merit = lambda v: (self._violation(v), float(self._cost(jnp.asarray(v))[0]))
        best = merit(u)
        iterations, message, success = 0, "no round", False
        for _ in range(_ROUNDS):
            result = self._slsqp(c, c_inv, u, maxiter, trust=(u, radius * sigma))
            iterations += int(result.nit)
            v = c_inv @ result.x
            found = merit(v)
            moved = np.abs(np.asarray(self._positions(v) - self._positions(u))) / (radius * sigma)
            binding = moved.max() > 0.9
            if found < best:
                gain = best[1] - found[1]
                u, best = v, found
                success, message = bool(result.success) and not binding and found[0] == 0.0, str(result.message)
                if binding:
                    radius *= 2.0
                elif found[0] == 0.0 and (result.success or gain < _TRUST_FTOL * found[1]):
                    break
            elif result.success and not binding and best[0] == 0.0:
                # SLSQP converged inside the region, to no better point than this
                # feasible one: a local optimum (the endgame's rounds return it again).
                success, message = True, f"converged ({result.message})"
                break
            else:
                radius /= 4.0
                success, message = False, f"round rejected ({result.message}), radius now {radius:.3g} sigma"
                if radius < _MIN_RADIUS:
                    break
        return u, success, message, iterations

    def _violation(self, u: np.ndarray, tol: float = 1e-6) -> float:
        # How far u is from feasible (0: feasible): the chance constraints in their log
        # space, plus the terminal condition's residual and the control limits' excess.
        r = self._risk_at(u)[0]
        excess = np.concatenate([np.log(r.sum(axis=1) / self.scenario.step_delta), [np.log(r.sum() / self.scenario.delta)]])
        g_map, g = self._terminal
        terminal = np.abs(g_map @ u + g - self._target).max()
        limits = np.abs(u).max() - self.scenario.max_accel
        return float(max(excess.max() - tol, 0.0) + max(terminal - tol, 0.0) + max(limits - tol, 0.0))

    def _feasible(self, u: np.ndarray) -> bool:
        return self._violation(u) == 0.0

    def _slsqp(self, c, c_inv, u0, maxiter, trust=None):
        def in_z(constraint):
            fun, jac = constraint["fun"], constraint["jac"]
            return {"type": constraint["type"], "fun": lambda z: fun(c_inv @ z), "jac": lambda z: jac(c_inv @ z) @ c_inv}

        def cost(z):
            value, grad = self._cost(jnp.asarray(c_inv @ z))
            return float(value), np.asarray(grad) @ c_inv

        bound = self.scenario.max_accel
        linear = [  # |u_i| <= bound, now a general linear constraint
            (np.vstack([-c_inv, c_inv]), np.full(2 * u0.size, bound))
        ]
        if trust is not None:  # |s_t(u) - s_t(centre)| <= radius_t, per coordinate
            centre, radius = trust
            m = np.asarray(self._map).reshape(-1, u0.size)
            at = m @ centre
            linear.append((np.vstack([-m @ c_inv, m @ c_inv]), np.concatenate([radius.ravel() + at, radius.ravel() - at])))
        a = np.vstack([row for row, _ in linear])
        b = np.concatenate([rhs for _, rhs in linear])
        limits = {"type": "ineq", "fun": lambda z: b + a @ z, "jac": lambda z: a}
        return scipy.optimize.minimize(
            cost,
            c @ u0,
            jac=True,
            method="SLSQP",
            constraints=[in_z(k) for k in self._constraints()] + [limits],
            options={"maxiter": maxiter, "ftol": 1e-9},
        )


def active_constraints(scenario: Scenario, risk: np.ndarray, tol: float = ACTIVE_TOL) -> tuple[str, ...]:
    """The chance constraints within `tol` of their budget: `"step t"` and/or `"total"`."""
    per_step = risk.sum(axis=1)
    active = [f"step {t}" for t in np.flatnonzero(scenario.step_delta - per_step <= tol)]
    if scenario.delta - per_step.sum() <= tol:
        active.append("total")
    return tuple(active)


def warm_start(scenario: Scenario) -> np.ndarray:
    """Risk-unaware controls that follow the polyline start -> `via` -> goal.

    A linear least-squares fit (`scipy.optimize.lsq_linear`, with the control limits
    as bounds) of the positions to the polyline, traversed rest to rest (arclength
    a raised cosine in time), with the final state weighted heavily so the robot
    arrives at rest; SLSQP then makes the terminal condition exact.

    **Returns:** controls of shape `(T, 2)`.
    """
    points = np.vstack([scenario.start, scenario.via, scenario.goal])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    tau = scenario.times / scenario.times[-1]
    s = arc[-1] * 0.5 * (1.0 - np.cos(np.pi * tau))
    reference = np.stack([np.interp(s, arc, points[:, i]) for i in range(2)], axis=1)
    m, offset = scenario.position_map()
    g_map, g = scenario.terminal_map()
    weight = 100.0
    a = np.vstack([m.reshape(-1, m.shape[-1]), weight * g_map])
    b = np.concatenate([(reference - offset).ravel(), weight * (np.concatenate([scenario.goal, [0, 0]]) - g)])
    fit = scipy.optimize.lsq_linear(a, b, bounds=(-scenario.max_accel, scenario.max_accel))
    return fit.x.reshape(scenario.steps, 2)
