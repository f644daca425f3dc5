r"""The risk model: certificates fixed offline, bounds as pure JAX functions of the state.

For constraints $l_j \le P_j(x, q) \le u_j$, $j = 1..\ell$, each $P_j$ is mapped
affinely onto $z_j \in [-1, 1]$ by a rigorous enclosure of its range over the
box of all values the variables can take (supports, widened by the workspace
for state variables), and $K_j$ with it. With indicator certificates
$p_{K_j} \ge \mathbb 1_{K_j}$ and $\bar p_{K_j} \ge \mathbb 1_{[-1,1] \setminus K_j}$
(both $\ge 0$ on $[-1,1]$):

- $\ell = 1$: $1 - \bar c \cdot m \le P(z \in K) \le c \cdot m$, $m_k = E[T_k(z)]$.
- $\ell > 1$: $P(\cap_j \{z_j \in K_j\}) \le E[\prod_j p_{K_j}(z_j)]$ (the tensor
  Chebyshev moments of $Z$ against the product of coefficients), also $\le$ each
  single-constraint upper bound; and $\ge 1 - \sum_j E[\bar p_{K_j}(z_j)]$
  (a union bound over the complements).

State-dependent risk: state variables are $x_i = s_i + w_i$ with the file's
distribution for the noise $w_i$; the scaling is fixed once over the workspace, so
one certificate serves every state.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._certificate import Certificate, get_certificate
from ._chebyshev import chebvander
from ._distributions import Distribution
from ._enclosure import enclosure
from ._errors import MomriskError
from ._moments import MomentPlan, check_x64, plan_moments, rule_for
from ._problem import Problem, load_problem


@dataclasses.dataclass(frozen=True)
class Scaling:
    """The affine map $z = (P - \\mathrm{center}) / \\mathrm{halfwidth}$ of one constraint."""

    enclosure: tuple[float, float]
    center: float
    halfwidth: float
    interval: tuple[float, float]  # K in z coordinates, clipped to [-1, 1]
    trivial: float | None  # 0.0 or 1.0 when K misses or covers the enclosure: the risk is known


def scale_constraint(index: int, poly, lower: float, upper: float, box, mode: str) -> Scaling:
    """Enclose `poly` over `box` and map it, and `[lower, upper]`, into [-1, 1]."""
    where = f"constraints[{index}]"
    lo, hi = enclosure(poly, box)
    if mode == "none":
        if lo < -1.0 or hi > 1.0:
            raise MomriskError(
                f"{where}.polynomial: its range over the support box is enclosed by [{lo:.6g}, {hi:.6g}], "
                "which leaves [-1, 1]; use scaling = \"auto\" or rescale the polynomial"
            )
        for field, v in (("lower", lower), ("upper", upper)):
            if not -1.0 <= v <= 1.0:
                raise MomriskError(f"{where}.{field} = {v} is outside [-1, 1], required with scaling = \"none\"")
        return Scaling((lo, hi), 0.0, 1.0, (lower, upper), None)
    if mode != "auto":
        raise MomriskError(f"scaling must be \"auto\" or \"none\", got {mode!r}")
    if upper < lo or lower > hi:
        return Scaling((lo, hi), 0.5 * (lo + hi), 0.5 * (hi - lo), (0.0, 0.0), 0.0)
    if lower <= lo and upper >= hi:
        return Scaling((lo, hi), 0.5 * (lo + hi), 0.5 * (hi - lo), (-1.0, 1.0), 1.0)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    k = (max(-1.0, (lower - c) / h), min(1.0, (upper - c) / h))
    return Scaling((lo, hi), c, h, k, None)


class RiskModel:
    r"""Certified bounds on $P(l_j \le P_j(x, q) \le u_j \ \forall j)$ as JAX functions of the state.

    Built once (enclosures, Gauss rules, certificates: numpy and the offline cache);
    `bounds`, `lower` and `upper` are then pure functions of the planned state `s`,
    safe under `jax.jit`, `jax.vmap` and `jax.grad`.
    """

    def __init__(self, problem: Problem, degree: int | None = None, *, cache=None):
        check_x64()
        degree = problem.degree if degree is None else degree
        if degree is None:
            raise MomriskError("degree: not given; set `degree` in the problem file or pass degree=/--degree")
        if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
            raise MomriskError(f"degree must be an integer >= 1, got {degree!r}")
        self.problem = problem
        self.degree = int(degree)
        state = problem.state
        self.state_variables: tuple[str, ...] = () if state is None else tuple(state.variables)
        self.workspace = None if state is None else (np.asarray(state.low, float), np.asarray(state.high, float))
        box = {v: (d.low, d.high) for v, d in problem.variables.items()}
        for i, v in enumerate(self.state_variables):
            d = problem.variables[v]
            box[v] = (self.workspace[0][i] + d.low, self.workspace[1][i] + d.high)
        self.box = box

        self.scalings: list[Scaling] = []
        self.certificates: list[Certificate | None] = []
        for j, c in enumerate(problem.constraints):
            s = scale_constraint(j, c.polynomial, c.lower, c.upper, box, problem.scaling)
            self.scalings.append(s)
            self.certificates.append(
                None if s.trivial is not None else get_certificate(*s.interval, self.degree, cache=cache)
            )
        # Constraints known to hold everywhere drop out of the intersection; one known
        # never to hold makes the risk exactly zero.
        self._zero = any(s.trivial == 0.0 for s in self.scalings)
        self._active = tuple(j for j, s in enumerate(self.scalings) if s.trivial is None)
        self._plan: MomentPlan | None = None
        self._joint = None
        if self._zero or not self._active:
            return
        if len(self._active) == 1:
            c = problem.constraints[self._active[0]]
            self._plan = plan_moments(c.polynomial, problem.variables, self.degree, box)
        else:
            self._joint = self._joint_rule()

    @classmethod
    def from_problem(cls, problem: Problem, degree: int | None = None, *, cache=None) -> "RiskModel":
        return cls(problem, degree, cache=cache)

    @classmethod
    def from_toml(cls, path, degree: int | None = None, *, cache=None) -> "RiskModel":
        """Load a problem file (see the README for the format) and build its model."""
        return cls(load_problem(path), degree, cache=cache)

    # -- the joint rule for several constraints ---------------------------------
    def _joint_rule(self):
        polys = [self.problem.constraints[j].polynomial for j in self._active]
        names = sorted(set().union(*(p.variables for p in polys)))
        rules = [
            rule_for(self.problem.variables[v], sum(p.degree_in(v) for p in polys) * self.degree, v) for v in names
        ]
        size = math.prod(r[0].size for r in rules)
        if size > 50_000_000:
            raise MomriskError(
                f"degree {self.degree} with {len(polys)} coupled constraints needs a tensor rule of {size} nodes; "
                "lower the degree"
            )
        return names, rules

    # -- the pure functions -------------------------------------------------------
    def _shifts(self, state) -> tuple[dict[str, Array], Array]:
        if not self.state_variables:
            if state is not None:
                raise MomriskError("state: this problem has no [state] table; call bounds() without a state")
            return {}, jnp.asarray(True)
        if state is None:
            raise MomriskError(f"state: this problem needs a state for {list(self.state_variables)}")
        s = jnp.asarray(state, dtype=jnp.float64)
        if s.shape != (len(self.state_variables),):
            raise MomriskError(
                f"state must have shape ({len(self.state_variables)},) for {list(self.state_variables)}, got {s.shape}"
            )
        lo, hi = self.workspace
        if not isinstance(s, jax.core.Tracer):
            bad = ~((np.asarray(s) >= lo) & (np.asarray(s) <= hi))
            if bad.any():
                i = int(np.argmax(bad))
                raise MomriskError(
                    f"state[{i}] ({self.state_variables[i]}) = {float(s[i])} is outside the workspace "
                    f"[{lo[i]}, {hi[i]}]; widen [state] low/high"
                )
        inside = jnp.all((s >= lo) & (s <= hi))
        # Outside the workspace the scaling no longer encloses z: evaluate at the
        # clipped state (finite numbers) and report the trivial bounds instead.
        s = jnp.clip(s, lo, hi)
        return dict(zip(self.state_variables, s)), inside

    def _raw_bounds(self, shifts) -> tuple[Array, Array]:
        if self._zero:
            return jnp.asarray(0.0), jnp.asarray(0.0)
        if not self._active:
            return jnp.asarray(1.0), jnp.asarray(1.0)
        if self._plan is not None:
            j = self._active[0]
            s, cert = self.scalings[j], self.certificates[j]
            m = self._plan.moments(s.center, s.halfwidth, shifts)
            return 1.0 - jnp.asarray(cert.outside) @ m, jnp.asarray(cert.inside) @ m
        names, rules = self._joint
        grids = jnp.meshgrid(*[jnp.asarray(r[0]) + shifts.get(v, 0.0) for v, r in zip(names, rules)], indexing="ij")
        values = {v: g.ravel() for v, g in zip(names, grids)}
        w = jnp.asarray(np.prod(np.meshgrid(*[r[1] for r in rules], indexing="ij"), axis=0).ravel())
        vanders = []
        for j in self._active:
            c, s = self.problem.constraints[j], self.scalings[j]
            vanders.append(chebvander((c.polynomial.evaluate(values) - s.center) / s.halfwidth, self.degree))
        # E[prod_j p_j(z_j)] = sum_n w_n prod_j (V_j c_j)_n is the tensor-moment
        # contraction sum_{i_1..i_l} c_{1,i_1} ... c_{l,i_l} E[T_{i_1}(z_1) ... T_{i_l}(z_l)].
        inside = [v @ jnp.asarray(self.certificates[j].inside) for v, j in zip(vanders, self._active)]
        outside = [w @ (v @ jnp.asarray(self.certificates[j].outside)) for v, j in zip(vanders, self._active)]
        upper = jnp.minimum(w @ jnp.prod(jnp.stack(inside), axis=0), jnp.min(jnp.stack([w @ p for p in inside])))
        return 1.0 - sum(outside), upper

    def bounds_info(self, state: ArrayLike | None = None) -> tuple[Array, Array, Bool[Array, ""]]:
        """`(lower, upper, valid)`: as `bounds`, plus whether the state lay in the workspace.

        Under `jit` a state outside the workspace cannot raise; it gives the trivial,
        always valid bounds `(0, 1)` and `valid = False`.
        """
        check_x64()
        shifts, inside = self._shifts(state)
        lower, upper = self._raw_bounds(shifts)
        lower, upper = jnp.clip(lower, 0.0, 1.0), jnp.clip(upper, 0.0, 1.0)
        return jnp.where(inside, lower, 0.0), jnp.where(inside, upper, 1.0), inside

    def bounds(self, state: ArrayLike | None = None) -> tuple[Float[Array, ""], Float[Array, ""]]:
        r"""Certified `(lower, upper)` with lower $\le P(\text{unsafe}) \le$ upper, both in $[0, 1]$.

        **Arguments:**

        - `state`: the planned state `s`, shape `(n_state,)`, for a problem with a
          `[state]` table; `None` otherwise.

        **Returns:** two float64 scalars.
        """
        lower, upper, _ = self.bounds_info(state)
        return lower, upper

    def upper(self, state: ArrayLike | None = None) -> Float[Array, ""]:
        """The certified upper bound alone (what a chance constraint needs)."""
        return self.bounds(state)[1]

    def lower(self, state: ArrayLike | None = None) -> Float[Array, ""]:
        """The certified lower bound alone."""
        return self.bounds(state)[0]

    def moments(self, state: ArrayLike | None = None) -> Float[Array, " degree+1"]:
        """The Chebyshev moments $E[T_k(z)]$ of the single active constraint."""
        if self._plan is None:
            raise MomriskError("moments(): defined for a model with exactly one non-trivial constraint")
        shifts, _ = self._shifts(state)
        s = self.scalings[self._active[0]]
        return self._plan.moments(s.center, s.halfwidth, shifts)

    def describe(self) -> dict:
        """A JSON-serialisable summary: degree, scalings, certificate lifts."""
        out = {"degree": self.degree, "scaling": self.problem.scaling, "constraints": []}
        for j, (c, s, cert) in enumerate(zip(self.problem.constraints, self.scalings, self.certificates)):
            out["constraints"].append(
                {
                    "index": j,
                    "polynomial": str(c.polynomial),
                    "interval": [c.lower, c.upper],
                    "enclosure": list(s.enclosure),
                    "center": s.center,
                    "halfwidth": s.halfwidth,
                    "scaled_interval": list(s.interval),
                    "trivial_risk": s.trivial,
                    "lift_inside": None if cert is None else cert.lift_inside,
                    "lift_outside": None if cert is None else cert.lift_outside,
                }
            )
        if self.state_variables:
            out["state"] = {
                "variables": list(self.state_variables),
                "low": self.workspace[0].tolist(),
                "high": self.workspace[1].tolist(),
            }
        return out
