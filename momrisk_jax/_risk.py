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
distribution for the noise $w_i$, or, with a belief (`sqrt_cov_bound`),
$x = s + L \xi$ with $\xi_i$ the state variables' distributions and $L$ a
square-root covariance passed at evaluation time, $|L_{ij}| \le \bar L_{ij}$.
The scaling is fixed once over the workspace (widened by the noise), so one
certificate serves every state.

Gaussian beliefs (`gaussian_tail=True`, $\xi_i \sim N(0, 1)$ truncated to
$[-k_i, k_i]$): with $B = \{\xi \in \prod_i [-k_i, k_i]\}$ and the truncated law
being the law of $\xi$ given $B$,
$P(B)\,\mathrm{lower} \le P(\text{hit}) \le P(B)\,\mathrm{upper} + (1 - P(B))$
for the untruncated Gaussian.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.special
from jaxtyping import Array, ArrayLike, Bool, Float

from ._certificate import Certificate, _check_degree, get_certificate
from ._chebyshev import chebvander
from ._distributions import TruncatedNormal
from ._enclosure import enclosure, proven_extremes
from ._errors import MomriskError
from ._moments import MomentPlan, Part, check_x64, plan_moments, rule_for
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
            if not (-1.0 <= v <= 1.0 or math.isinf(v)):
                raise MomriskError(f"{where}.{field} = {v} is outside [-1, 1], required with scaling = \"none\"")
        # An unbounded end (one-sided set) is clipped to the enclosure [-1, 1].
        return Scaling((lo, hi), 0.0, 1.0, (max(lower, -1.0), min(upper, 1.0)), None)
    if mode != "auto":
        raise MomriskError(f"scaling must be \"auto\" or \"none\", got {mode!r}")
    if upper < lo or lower > hi:
        return Scaling((lo, hi), 0.5 * (lo + hi), 0.5 * (hi - lo), (0.0, 0.0), 0.0)
    # An end of K at an attained extreme of P (atoms at the end of a support) would
    # leave a sliver [-1, z(lower)) of the complement inside the enclosure's rounding
    # margin; it holds no mass, but the complement's certificate must be >= 1 on it and
    # so ~1 on the atoms next to it. Where the extreme is proven, the end maps to -1 (1).
    near = 1e-6 * (hi - lo)
    pmin, pmax = proven_extremes(poly, box) if (lo < lower <= lo + near or hi - near <= upper < hi) else (lo, hi)
    if lower <= pmin and upper >= pmax:
        return Scaling((lo, hi), 0.5 * (lo + hi), 0.5 * (hi - lo), (-1.0, 1.0), 1.0)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    k = (
        -1.0 if lower <= pmin else max(-1.0, (lower - c) / h),
        1.0 if upper >= pmax else min(1.0, (upper - c) / h),
    )
    return Scaling((lo, hi), c, h, k, None)


class RiskModel:
    r"""Certified bounds on $P(l_j \le P_j(x, q) \le u_j \ \forall j)$ as JAX functions of the state.

    Built once (enclosures, Gauss rules, certificates: numpy and the offline cache);
    `bounds`, `lower` and `upper` are then pure functions of the planned state `s`,
    safe under `jax.jit`, `jax.vmap` and `jax.grad`.
    """

    def __init__(
        self,
        problem: Problem,
        degree: int | None = None,
        *,
        cache=None,
        sqrt_cov_bound: ArrayLike | None = None,
        gaussian_tail: bool = False,
    ):
        r"""**Arguments:**

        - `problem`: a `Problem` (see `load_problem` for the file format).
        - `degree`: the certificates' degree $d$; defaults to `problem.degree`.
        - `cache`: a `CertificateCache`, `None` for the default one, `False` for none.
        - `sqrt_cov_bound`: turns the state noise into $x = s + L\xi$: a bound
          $\bar L$ (scalar or `(n, n)`) on $|L_{ij}|$; zeros fix the sparsity of $L$.
        - `gaussian_tail`: the $\xi_i$ are `truncated_normal(0, 1, -k, k)` stand-ins
          for standard normals; add the truncated mass to the upper bound.
        """
        check_x64()
        degree = problem.degree if degree is None else degree
        if degree is None:
            raise MomriskError("degree: not given; set `degree` in the problem file or pass degree=/--degree")
        self.problem = problem
        # Checked here too: a problem whose constraints are all trivial asks for no certificate.
        self.degree = _check_degree(degree)
        state = problem.state
        self.state_variables: tuple[str, ...] = () if state is None else tuple(state.variables)
        self.workspace = None if state is None else (np.asarray(state.low, float), np.asarray(state.high, float))
        n = len(self.state_variables)
        self.sqrt_cov_bound = None
        self._mixing: dict[str, tuple[str, ...]] = {}
        if sqrt_cov_bound is not None:
            if not n:
                raise MomriskError("sqrt_cov_bound: needs a state ([state] table) whose noise it mixes")
            lmax = np.broadcast_to(np.asarray(sqrt_cov_bound, dtype=np.float64), (n, n)).copy()
            if not np.all(np.isfinite(lmax)) or np.any(lmax < 0):
                raise MomriskError("sqrt_cov_bound must be finite and >= 0, a scalar or an (n_state, n_state) array")
            self.sqrt_cov_bound = lmax
            self._mixing = {
                v: tuple(self.state_variables[j] for j in range(n) if lmax[i, j] > 0)
                for i, v in enumerate(self.state_variables)
            }
        self._inside_mass = 1.0
        if gaussian_tail:
            for v in self.state_variables:
                d = problem.variables[v]
                if not (isinstance(d, TruncatedNormal) and d.mean == 0.0 and d.std == 1.0 and d.low == -d.high):
                    raise MomriskError(
                        f"gaussian_tail: variables.{v} must be truncated_normal(mean=0, std=1, low=-k, high=k)"
                    )
                self._inside_mass *= float(scipy.special.erf(d.high / np.sqrt(2.0)))
        box = {v: (d.low, d.high) for v, d in problem.variables.items()}
        for i, v in enumerate(self.state_variables):
            d = problem.variables[v]
            if self.sqrt_cov_bound is None:
                spread = (d.low, d.high)
            else:
                r = sum(
                    self.sqrt_cov_bound[i, j] * max(abs(problem.variables[u].low), abs(problem.variables[u].high))
                    for j, u in enumerate(self.state_variables)
                )
                spread = (-r, r)
            box[v] = (self.workspace[0][i] + spread[0], self.workspace[1][i] + spread[1])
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
        certs = [self.certificates[j] for j in self._active]
        size = lambda c: float(np.abs(c).sum())
        self._margin_upper = len(certs) * _rounding_margin(math.prod(size(c.inside) for c in certs), self.degree)
        self._margin_lower = sum(_rounding_margin(size(c.outside), self.degree) for c in certs)
        if len(self._active) == 1:
            j = self._active[0]
            c, s, cert = problem.constraints[j], self.scalings[j], self.certificates[j]
            # The state moves its variables over the workspace; everything else is fixed.
            moving = {v: (self.workspace[0][i], self.workspace[1][i]) for i, v in enumerate(self.state_variables)}
            self._plan = plan_moments(c.polynomial, problem.variables, self.degree, box, self._mixing, moving)
            # The bounds need E[p(z)] for the two certificates only: far cheaper than the moments.
            self._expectation = self._plan.expectation(np.stack([cert.outside, cert.inside]), s.center, s.halfwidth)
        else:
            self._joint = self._joint_rule()

    @classmethod
    def from_problem(cls, problem: Problem, degree: int | None = None, **kwargs) -> "RiskModel":
        """The same as `RiskModel(problem, degree, **kwargs)`."""
        return cls(problem, degree, **kwargs)

    @classmethod
    def from_toml(cls, path, degree: int | None = None, **kwargs) -> "RiskModel":
        """Load a problem file (see the README for the format) and build its model."""
        return cls(load_problem(path), degree, **kwargs)

    # -- the joint rule for several constraints ---------------------------------
    def _joint_rule(self) -> tuple[Part, ...]:
        # One tensor rule over every input of the coupled constraints, exact for the
        # product of the certificates: degree sum_j deg_b(P_j) * d in input b.
        polys = [self.problem.constraints[j].polynomial for j in self._active]
        inputs_of = lambda u: self._mixing.get(u, (u,))
        names = sorted({b for p in polys for u in p.variables for b in inputs_of(u)})
        degs = [
            sum(max((sum(e for u, e in zip(p.variables, row) if b in inputs_of(u)) for row in p.exponents), default=0)
                for p in polys)
            for b in names
        ]
        rules = [rule_for(self.problem.variables[b], k * self.degree, b) for b, k in zip(names, degs)]
        size = math.prod(r[0].size for r in rules)
        if size > 20_000_000:
            raise MomriskError(
                f"degree {self.degree} with {len(polys)} coupled constraints needs a tensor rule of {size} nodes; "
                "lower the degree"
            )
        nodes, weights = tuple(r[0] for r in rules), tuple(r[1] for r in rules)
        return tuple(
            Part(p, tuple(names), nodes, weights, *s.enclosure, {u: self._mixing[u] for u in p.variables if u in self._mixing})
            for p, s in zip(polys, (self.scalings[j] for j in self._active))
        )

    # -- the pure functions -------------------------------------------------------
    def _inputs(self, state, sqrt_cov) -> tuple[dict[str, Array], dict[str, Array], Array]:
        """Shifts and mixing coefficients for the moments, and whether they are in range.

        Static problems (wrong shape, concrete values outside the workspace or above
        the bound on L) raise here, at trace time. Traced values cannot raise: they
        are clipped into range, so all numbers stay finite, and flagged.
        """
        names = list(self.state_variables)
        if sqrt_cov is not None and self.sqrt_cov_bound is None:
            raise MomriskError("sqrt_cov: build the model with sqrt_cov_bound= to use a square-root covariance")
        if not isinstance(state, jax.core.Tracer):
            self.problem.validate_state(state)  # the CLI's checks and messages
        if not names:
            return {}, {}, jnp.asarray(True)
        s = jnp.asarray(state, dtype=jnp.float64)
        if s.shape != (len(names),):
            raise MomriskError(f"state must have shape ({len(names)},) for {names}, got {s.shape}")
        lo, hi = self.workspace
        ok = jnp.all((s >= lo) & (s <= hi))
        shifts = dict(zip(names, _clip(s, lo, hi)))
        coefs = {}
        if self.sqrt_cov_bound is not None:
            if sqrt_cov is None:
                raise MomriskError(f"sqrt_cov: this model mixes the state noise; pass an ({len(names)}, {len(names)}) L")
            L = jnp.asarray(sqrt_cov, dtype=jnp.float64)
            if L.shape != self.sqrt_cov_bound.shape:
                raise MomriskError(f"sqrt_cov must have shape {self.sqrt_cov_bound.shape}, got {L.shape}")
            b = self.sqrt_cov_bound
            index = lambda i: ", ".join(map(str, np.unravel_index(i, b.shape)))  # plain ints, no np.int64 reprs
            _check_concrete(L, -b, b, lambda i: f"sqrt_cov[{index(i)}]", "raise sqrt_cov_bound")
            ok = ok & jnp.all(jnp.abs(L) <= b)
            L = _clip(L, -b, b)
            coefs = {v: L[i, np.flatnonzero(b[i] > 0)] for i, v in enumerate(names)}
        return shifts, coefs, ok

    def _raw_bounds(self, shifts, coefs) -> tuple[Array, Array]:
        if self._zero:
            return jnp.asarray(0.0), jnp.asarray(0.0)
        if not self._active:
            return jnp.asarray(1.0), jnp.asarray(1.0)
        if self._plan is not None:
            # Adding the bound on the expansion's dropped tail keeps both bounds certified.
            outside, inside = self._expectation(shifts, coefs) + self._expectation.truncation
            return 1.0 - outside - self._margin_lower, inside + self._margin_upper
        vanders, w = [], None
        for part, j in zip(self._joint, self._active):
            vals, w = part.points(shifts, coefs)
            s = self.scalings[j]
            vanders.append(chebvander((vals - s.center) / s.halfwidth, self.degree))
        # E[prod_j p_j(z_j)] = sum_n w_n prod_j (V_j c_j)_n is the tensor-moment
        # contraction sum_{i_1..i_l} c_{1,i_1} ... c_{l,i_l} E[T_{i_1}(z_1) ... T_{i_l}(z_l)].
        inside = [v @ jnp.asarray(self.certificates[j].inside) for v, j in zip(vanders, self._active)]
        outside = [w @ (v @ jnp.asarray(self.certificates[j].outside)) for v, j in zip(vanders, self._active)]
        upper = jnp.minimum(w @ jnp.prod(jnp.stack(inside), axis=0), jnp.min(jnp.stack([w @ p for p in inside])))
        return 1.0 - sum(outside) - self._margin_lower, upper + self._margin_upper

    def bounds_info(
        self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None
    ) -> tuple[Float[Array, ""], Float[Array, ""], Bool[Array, ""]]:
        """`(lower, upper, valid)`: as `bounds`, plus whether the inputs were in range.

        Under `jit` a state outside the workspace (or an L above its bound) cannot
        raise; it gives the trivial, always valid bounds `(0, 1)` and `valid = False`.
        """
        check_x64()
        shifts, coefs, ok = self._inputs(state, sqrt_cov)
        lower, upper = self._raw_bounds(shifts, coefs)
        p = self._inside_mass
        lower, upper = p * jnp.clip(lower, 0.0, 1.0), p * jnp.clip(upper, 0.0, 1.0) + (1.0 - p)
        return jnp.where(ok, lower, 0.0), jnp.where(ok, upper, 1.0), ok

    def bounds(
        self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None
    ) -> tuple[Float[Array, ""], Float[Array, ""]]:
        r"""Certified `(lower, upper)` with lower $\le P(\text{unsafe}) \le$ upper, both in $[0, 1]$.

        **Arguments:**

        - `state`: the planned state `s`, shape `(n_state,)`, for a problem with a
          `[state]` table; `None` otherwise.
        - `sqrt_cov`: the square-root covariance `L`, shape `(n_state, n_state)`, for a
          model built with `sqrt_cov_bound`.

        **Returns:** two float64 scalars.
        """
        lower, upper, _ = self.bounds_info(state, sqrt_cov)
        return lower, upper

    def batch_bounds(
        self, states: ArrayLike, sqrt_covs: ArrayLike | None = None, *, chunk_size: int = 4096
    ) -> tuple[Float[Array, " batch"], Float[Array, " batch"]]:
        """`bounds` over a batch of states (and L's), `chunk_size` at a time.

        `jax.vmap` over the whole batch at once holds every state's quadrature in
        memory together; this maps over chunks (`jax.lax.map(..., batch_size=)`) so a
        batch of any length runs in bounded memory. Same numbers as `vmap`.

        **Arguments:**

        - `states`: shape `(batch, n_state)`.
        - `sqrt_covs`: shape `(batch, n_state, n_state)` for a mixed-noise model.
        - `chunk_size`: states evaluated together.

        **Returns:** `(lower, upper)`, each of shape `(batch,)`.
        """
        states = jnp.asarray(states, dtype=jnp.float64)
        if sqrt_covs is None:
            return jax.lax.map(lambda s: self.bounds(s), states, batch_size=chunk_size)
        return jax.lax.map(lambda a: self.bounds(*a), (states, jnp.asarray(sqrt_covs)), batch_size=chunk_size)

    def upper(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None) -> Float[Array, ""]:
        """The certified upper bound alone (what a chance constraint needs)."""
        return self.bounds(state, sqrt_cov)[1]

    def lower(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None) -> Float[Array, ""]:
        """The certified lower bound alone."""
        return self.bounds(state, sqrt_cov)[0]

    def moments(self, state: ArrayLike | None = None, sqrt_cov: ArrayLike | None = None) -> Float[Array, " degree+1"]:
        """The Chebyshev moments $E[T_k(z)]$ of the single active constraint (truncated noise)."""
        if self._plan is None:
            raise MomriskError("moments(): defined for a model with exactly one non-trivial constraint")
        shifts, coefs, _ = self._inputs(state, sqrt_cov)
        s = self.scalings[self._active[0]]
        return self._plan.moments(s.center, s.halfwidth, shifts, coefs)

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
        out["truncated_mass"] = 1.0 - self._inside_mass
        if self.state_variables:
            out["state"] = {
                "variables": list(self.state_variables),
                "low": self.workspace[0].tolist(),
                "high": self.workspace[1].tolist(),
            }
        return out


_EPS = float(np.finfo(np.float64).eps)


def _rounding_margin(size: float, degree: int) -> float:
    r"""An outward margin for rounding in $\sum_k c_k m_k$, so a bound is never an ulp inside.

    Each moment carries an error of a few $(k + 1)\,\varepsilon$ (the recurrence
    and the quadrature sums, with $|T_k| \le 1$ and weights summing to one) and the
    dot product adds $(d + 1)\,\varepsilon \sum_k |c_k|$; 64 covers both with room.
    `size` is $\sum_k |c_k|$, or for a product of certificates the product of theirs
    (a bound on the product's sup norm); the caller multiplies by the number of factors.
    """
    return 64.0 * (degree + 1) * _EPS * size


def _clip(x: Array, lo, hi) -> Array:
    # The value of clip, the derivative of the identity: at the workspace boundary the
    # bound's gradient is the one-sided derivative from inside, not jnp.clip's half of it.
    return x + jax.lax.stop_gradient(jnp.clip(x, lo, hi) - x)


def _check_concrete(x, lo, hi, name, fix: str) -> None:
    # Only concrete values can raise; tracers are flagged by the caller instead.
    if isinstance(x, jax.core.Tracer):
        return
    v = np.asarray(x)
    bad = ~((v >= lo) & (v <= hi))
    if bad.any():
        i = int(np.argmax(bad.ravel()))
        raise MomriskError(
            f"{name(i)} = {v.ravel()[i]} is outside [{np.ravel(lo)[i]}, {np.ravel(hi)[i]}]; {fix}"
        )


def union_bounds(lowers: ArrayLike, uppers: ArrayLike, axis: int = 0) -> tuple[Array, Array]:
    r"""Bounds on the probability of a union (e.g. of hitting any of several obstacles).

    $\max_i \mathrm{lower}_i \le P(\cup_i A_i) \le \min(1, \sum_i \mathrm{upper}_i)$ (Boole).

    **Arguments:**

    - `lowers`, `uppers`: the events' bounds stacked along `axis`.

    **Returns:** `(lower, upper)` of the union.
    """
    return jnp.max(jnp.asarray(lowers), axis=axis), jnp.minimum(1.0, jnp.sum(jnp.asarray(uppers), axis=axis))
