r"""Two receding-horizon planners, each one pure JAX function of the belief: compiled once per scenario.

Both plan the controls $u_0..u_{N-1}$ of the horizon. The predicted positions are
affine in them, $\hat p_k = \Phi_k \hat x + \Gamma_k u$ (`Horizon`), and the chance
constraints are

$$r_k(u) \le \varepsilon \;\; (k = 1..N), \qquad \textstyle\sum_k r_k(u) \le \Delta,$$

$r_k$ the step risk of the relative position $N(\hat p_k - \hat c_k, L_k L_k^T)$.
The cost is $\sum_k w_p \lVert \hat p_k - g \rVert^2 + w_v \lVert \hat v_N \rVert^2 + \rho \lVert u \rVert^2$.

- `SCP` (gradient-based): sequential convex programming, warm-started from the last
  plan. Each round linearises $\log r_k$ (smoother than $r_k$ over the decades a tail
  spans) and $\sum_k r_k$ with the exact Jacobians (`momrisk_jax.per_step_bounds`:
  forward mode per step, vmapped over the horizon), and solves the QP in a shrinking
  trust region with `qpax`, a JAX interior-point solver, with an $\ell_1$ slack on the
  risk rows so the QP is always feasible.
- `MPPI` (sampling-based): perturbs the last plan, bounds the risk of every rollout
  (`StepRisk.upper_many`, vmapped), gives rollouts over a limit no weight, and averages.

Each returns a `Plan`: the controls, and which candidate it is. A plan is applied only
if its own risks, evaluated again, meet the limits; else the warm start, if it does;
else (a failure, counted: `Plan.status`) the one of the plan, the warm start and
braking hard that breaks the limits least.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import qpax
from jaxtyping import Array, Float, Int

import momrisk_jax as mr

from .risk import StepRisk
from .scenario import Scenario

# Plan.status values.
NEW, WARM, FALLBACK = 0, 1, 2


class Horizon(eqx.Module):
    r"""The horizon's affine maps, cost and limits, from the scenario.

    `positions(x, u)` $= \Phi x + \Gamma u$ for the `N` steps after now; `Phi_v`,
    `Gamma_v` the same for the last step's velocity.
    """

    Phi: Float[Array, "N 2 4"]
    Gamma: Float[Array, "N 2 2N"]
    Phi_v: Float[Array, "2 4"]
    Gamma_v: Float[Array, "2 2N"]
    goal: Float[Array, " 2"]
    max_accel: float = eqx.field(static=True)
    step_risk: float = eqx.field(static=True)
    horizon_risk: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    w_position: float = eqx.field(static=True, default=1.0)
    w_velocity: float = eqx.field(static=True, default=4.0)
    w_control: float = eqx.field(static=True, default=0.05)

    @staticmethod
    def of(scenario: Scenario) -> Horizon:
        a, b = scenario.dynamics
        n = scenario.horizon
        phi, gamma = np.zeros((n, 4, 4)), np.zeros((n, 4, 2 * n))
        state, gain = np.eye(4), np.zeros((4, 2 * n))
        for k in range(n):
            state, gain = a @ state, a @ gain
            gain[:, 2 * k : 2 * k + 2] += b
            phi[k], gamma[k] = state, gain
        f = lambda v: jnp.asarray(v, jnp.float64)
        return Horizon(f(phi[:, :2]), f(gamma[:, :2]), f(phi[-1, 2:]), f(gamma[-1, 2:]), f(scenario.goal),
                       scenario.max_accel, scenario.step_risk, scenario.horizon_risk, scenario.dt)

    def positions(self, x: Float[Array, " 4"], u: Float[Array, "N 2"]) -> Float[Array, "N 2"]:
        return self.Phi @ x + self.Gamma @ u.ravel()

    def cost(self, x: Float[Array, " 4"], u: Float[Array, "N 2"]) -> Array:
        p = self.positions(x, u)
        v = self.Phi_v @ x + self.Gamma_v @ u.ravel()
        return self.w_position * jnp.sum((p - self.goal) ** 2) + self.w_velocity * v @ v + self.w_control * jnp.sum(u**2)

    def quadratic(self, x: Float[Array, " 4"]) -> tuple[Float[Array, "2N 2N"], Float[Array, " 2N"]]:
        """`(H, g)` with `cost(x, u) = u H u / 2 + g u + const`."""
        gam = self.Gamma.reshape(-1, self.Gamma.shape[-1])
        offset = (self.Phi @ x - self.goal).ravel()
        h = 2.0 * (self.w_position * gam.T @ gam + self.w_velocity * self.Gamma_v.T @ self.Gamma_v
                   + self.w_control * jnp.eye(gam.shape[1]))
        g = 2.0 * (self.w_position * gam.T @ offset + self.w_velocity * self.Gamma_v.T @ (self.Phi_v @ x))
        return h, g

    def brake(self, x: Float[Array, " 4"]) -> Float[Array, "N 2"]:
        """Decelerate as hard as allowed, then hold still: the fallback when no plan meets the limits."""
        n = self.Gamma.shape[0]

        def one(v, _):
            u = jnp.clip(-v / self.dt, -self.max_accel, self.max_accel)
            return v + self.dt * u, u

        return jax.lax.scan(one, x[2:], None, length=n)[1]

    def violation(self, upper: Float[Array, " *b N"]) -> Float[Array, " *b"]:
        """How far a plan's step risks break the limits, as a fraction of them (<= 1: they hold)."""
        return jnp.maximum(jnp.max(upper, axis=-1) / self.step_risk, jnp.sum(upper, axis=-1) / self.horizon_risk)

    def meets_limits(self, upper: Float[Array, " *b N"]) -> Array:
        # A hair of slack: a QP solved to 1e-6 lands on the limit, not inside it.
        return self.violation(upper) <= 1.0 + 1e-6


class Plan(eqx.Module):
    """A re-plan's outcome.

    **Fields:**

    - `controls`: `(N, 2)`; `upper`: the step risks' upper bounds along it, `(N,)`.
    - `status`: `NEW` (the planner's own plan met the limits), `WARM` (the last plan,
      shifted, did; for `MPPI` the best rollout that met them), or `FALLBACK` (neither:
      a failure; the least violating of the plan, the warm start and braking hard is applied).
    """

    controls: Float[Array, "N 2"]
    upper: Float[Array, " N"]
    status: Int[Array, ""]


def _step_uppers(risk: StepRisk, horizon: Horizon, x, u, means, sqrt_covs):
    return risk.uppers(horizon.positions(x, u) - means, sqrt_covs)


def _choose(risk, horizon, x, means, sqrt_covs, new, new_upper, warm, warm_upper) -> Plan:
    brake = horizon.brake(x)
    candidates = jnp.stack([new, warm, brake])
    # Braking was never planned against the limits: its risks are evaluated like any plan's.
    uppers = jnp.stack([new_upper, warm_upper, _step_uppers(risk, horizon, x, brake, means, sqrt_covs)])
    violation = horizon.violation(uppers)
    ok = horizon.meets_limits(uppers)
    pick = jnp.where(ok[0], 0, jnp.where(ok[1], 1, jnp.argmin(violation)))
    status = jnp.where(ok[0], NEW, jnp.where(ok[1], WARM, FALLBACK))
    return Plan(candidates[pick], uppers[pick], status)


class SCP(eqx.Module):
    """Sequential convex programming with exact Jacobians and `qpax` QPs.

    **Fields:** `rounds` of linearisation, `trust` the first trust region's half-width in
    control units (halved each round), `penalty` the slack's cost per unit of log-risk,
    `backoff` the fraction of each limit the QPs keep in reserve.
    """

    rounds: int = eqx.field(static=True, default=3)
    trust: float = eqx.field(static=True, default=1.0)
    penalty: float = eqx.field(static=True, default=1e3)
    backoff: float = eqx.field(static=True, default=0.05)

    def __call__(self, risk: StepRisk, horizon: Horizon, x, means, sqrt_covs, warm, key) -> Plan:
        del key
        n2 = warm.size
        h, g = horizon.quadratic(x)
        big_h = jnp.zeros((n2 + 1, n2 + 1)).at[:n2, :n2].set(h).at[n2, n2].set(1e-6)
        big_g = jnp.concatenate([g, jnp.array([self.penalty])])
        gam = horizon.Gamma
        # The linearised rows aim a little inside the limits: a plan on a linearised
        # limit lands just over the true one as often as under it.
        log_eps = jnp.log((1.0 - self.backoff) * horizon.step_risk)
        delta = (1.0 - self.backoff) * horizon.horizon_risk
        eye = jnp.eye(n2)

        def one_round(u, radius):
            rel = horizon.positions(x, u) - means
            _, upper, jac = mr.per_step_bounds(risk.bounds, rel, sqrt_covs)
            grads = jnp.einsum("kj,kjn->kn", jac, gam)  # d upper_k / d u
            upper = jnp.maximum(upper, 1e-300)
            log_rows = grads / upper[:, None]
            flat = u.ravel()
            # Rows of G z <= h for z = (u, s): per-step log risk (slack s), the total
            # (slack s * delta), |u| <= max, |u - u_now| <= radius, s >= 0.
            g_rows = jnp.concatenate([
                jnp.hstack([log_rows, -jnp.ones((log_rows.shape[0], 1))]),
                jnp.hstack([jnp.sum(grads, 0)[None], -jnp.full((1, 1), delta)]),
                jnp.hstack([eye, jnp.zeros((n2, 1))]), jnp.hstack([-eye, jnp.zeros((n2, 1))]),
                jnp.hstack([eye, jnp.zeros((n2, 1))]), jnp.hstack([-eye, jnp.zeros((n2, 1))]),
                jnp.zeros((1, n2 + 1)).at[0, n2].set(-1.0),
            ])
            h_rows = jnp.concatenate([
                log_eps - jnp.log(upper) + log_rows @ flat,
                jnp.array([delta - jnp.sum(upper) + jnp.sum(grads, 0) @ flat]),
                jnp.full(n2, horizon.max_accel), jnp.full(n2, horizon.max_accel),
                radius + flat, radius - flat,
                jnp.zeros(1),
            ])
            z = qpax.solve_qp(big_h, big_g, jnp.zeros((0, n2 + 1)), jnp.zeros(0), g_rows, h_rows)[0]
            step = jnp.clip(z[:n2], -horizon.max_accel, horizon.max_accel).reshape(u.shape)
            # A QP that did not converge returns no usable step: stay put this round.
            return jnp.where(jnp.all(jnp.isfinite(step)), step, u), upper

        radii = self.trust * 0.5 ** jnp.arange(self.rounds, dtype=jnp.float64)
        u, uppers = jax.lax.scan(one_round, warm, radii)
        new_upper = _step_uppers(risk, horizon, x, u, means, sqrt_covs)
        # The first round's bounds are the warm start's: no second evaluation for it.
        return _choose(risk, horizon, x, means, sqrt_covs, u, new_upper, warm, uppers[0])


class MPPI(eqx.Module):
    """Model-predictive path integral control with certified rejection.

    **Fields:** `rollouts` sampled control sequences (the last plan and the braking
    sequence among them), `noise` their standard deviation per control, `temperature`
    $\\lambda$ of the weights $\\propto e^{-J/\\lambda}$, `evaluated` how many of the
    rollouts' states near the obstacle get a risk bound per re-plan (`upper_many`).
    """

    rollouts: int = eqx.field(static=True, default=1000)
    noise: float = eqx.field(static=True, default=0.5)
    temperature: float = eqx.field(static=True, default=1.0)
    evaluated: int = eqx.field(static=True, default=1024)

    def __call__(self, risk: StepRisk, horizon: Horizon, x, means, sqrt_covs, warm, key) -> Plan:
        n = warm.shape[0]
        eps = self.noise * jax.random.normal(key, (self.rollouts - 2, *warm.shape))
        samples = jnp.concatenate([warm[None], horizon.brake(x)[None],
                                   jnp.clip(warm + eps, -horizon.max_accel, horizon.max_accel)])
        rel = jax.vmap(horizon.positions, in_axes=(None, 0))(x, samples) - means
        covs = jnp.broadcast_to(sqrt_covs, (self.rollouts, *sqrt_covs.shape))
        upper = risk.upper_many(rel.reshape(-1, 2), covs.reshape(-1, 2, 2), self.evaluated).reshape(-1, n)
        feasible = horizon.meets_limits(upper)
        cost = jax.vmap(horizon.cost, in_axes=(None, 0))(x, samples)
        cost = jnp.where(feasible, cost, jnp.inf)
        weights = jax.nn.softmax(-(cost - jnp.min(cost)) / self.temperature)
        weights = jnp.where(feasible, weights, 0.0)
        mean = jnp.einsum("r,rnk->nk", weights / jnp.maximum(jnp.sum(weights), 1e-300), samples)
        mean_upper = _step_uppers(risk, horizon, x, mean, means, sqrt_covs)
        # The weighted mean need not meet the limits where the rollouts that do are far
        # apart; the best rollout that does is then the plan, as status WARM.
        # No rollout meets them: the least violating one is the fallback's candidate.
        best = jnp.where(jnp.any(feasible), jnp.argmin(cost), jnp.argmin(horizon.violation(upper)))
        return _choose(risk, horizon, x, means, sqrt_covs, mean, mean_upper, samples[best], upper[best])
