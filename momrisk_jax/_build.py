r"""One entry point: `risk_model(problem, degree, cover=..., certificates=...)`.

A model is two choices, each a small object, in the style of lineax's solvers and
diffrax's controllers:

- **how the state is covered** (`cover=`): `Global` (one scaling of $z$ over the whole
  workspace, `RiskModel`), `Tiles` (overlapping tiles each with its own scaling,
  `TiledModel`), `PerState` ($z$ scaled over each state's own range, `LocalModel`), or
  `AutoCover`, which picks one by a written rule (`AutoCover.select`);
- **which certificates** (`certificates=`): `Paper` (the paper's, $\min \int p$),
  `Canonical` (the paper's and ones fitted to a fixed family of laws of $z$, shipped:
  the default with `PerState`) or `Fitted` (the paper's and ones fitted to this
  problem's laws of $z$; the default otherwise). The bound is the least of a model's
  certificates; every one is verified, so every choice is valid.

Every model returned is an `AbstractRiskModel`: `bounds`, `upper`, `lower`,
`batch_bounds`, one `Bounds` (which unpacks to `(lower, upper)`), under `jit`, `vmap`
and `grad`. `like=model` builds a second model with the first one's structure (its
degree, cover, certificates, orders and cells), so that it runs the same compiled
program.

Data flows one way: this module reads the problem, picks the strategy and hands it
to the model's own module (`_model`, `_tiles`, `_local`), which owns its stage.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Sequence

import equinox as eqx
import numpy as np
from jaxtyping import ArrayLike

from ._cache import CertificateCache, Solver, _resolve_cache
from ._pack import GRID, SHIPPED_DEGREES, canonical_laws, shipped
from ._errors import MomriskError
from ._local import LocalModel
from ._model import AbstractRiskModel, RiskModel
from ._problem import Problem, load_problem
from ._tiles import TiledModel


# --- certificate families ---------------------------------------------------------------


class AbstractCertificates(eqx.Module):
    """Which indicator certificates a model uses. Every one is verified, so each choice is valid."""


class Paper(AbstractCertificates):
    r"""The paper's certificate alone: $\min \int_{-1}^{1} p$ (Jasour et al., eq. (Ind2)).

    The cheapest to build and to evaluate, and the paper's bounds: loose where the law
    of $z$ is concentrated (far from the obstacle, at low risk).
    """


class Canonical(AbstractCertificates):
    r"""The paper's certificate and ones fitted to a fixed family of laws of $z$: problem-independent, shipped.

    With `PerState` (the default there): every grid interval with an end at $\pm 1$
    holds one member per law of the canonical family ($z = 2x - 1$,
    $x \sim \mathrm{Beta}(\alpha, \beta)$, $\alpha, \beta \in \{1, 2, 4, 8, 16, 32\}$;
    see `momrisk_jax._pack`), the others the paper's; the bound is the least. Nothing
    depends on the problem, so the package ships them (for `SHIPPED_DEGREES` =
    12, 16, 20, 30, 40): a model at those degrees solves nothing and needs no cvxpy.
    On the project's benchmarks within 1.1x of `Fitted` (the problem's own laws).
    """


class Fitted(AbstractCertificates):
    r"""The paper's certificate and ones fitted to laws of $z$; the bound is the least of them.

    Each fitted member minimises $E_\mu[p]$ for a reference law $\mu$ of $z$ (with
    `Global`, the laws that the workspace's states give; with `PerState` and `Tiles`,
    the laws at sample states of each grid interval), is verified and lifted like every
    certificate, and is cached. The paper's is always a member, so it is never looser.

    **Fields:**

    - `selection`: with `Global` on cells, how many members (besides the paper's) each
      cell keeps, those least over the cell (default 4).
    """

    selection: int = eqx.field(static=True, default=4)

    def __check_init__(self):
        if isinstance(self.selection, bool) or not isinstance(self.selection, (int, np.integer)) or self.selection < 0:
            raise MomriskError(f"Fitted(selection=...) must be an integer >= 0, got {self.selection!r}")


# --- covers ------------------------------------------------------------------------------


class AbstractCover(eqx.Module):
    """How a model covers the state: the scaling(s) $z$ is mapped into $[-1, 1]$ over."""


class Global(AbstractCover):
    r"""One scaling of $z$ over the whole workspace (widened by the noise): `RiskModel`.

    Built in seconds; every state shares one series. The bigger the workspace next to
    the noise, the thinner the sliver of $[-1, 1]$ that $z$ fills at one state, and the
    looser the bound at low risk.

    **Fields:**

    - `orders`, `cells`: the online expansion's orders and cells (`None`: chosen
      automatically; `cells=False`: one series). Usually given through `like=`.
    - `local_support`: exact 0 (1) where the state's own box misses (is inside) the
      unsafe set (default on).
    """

    orders: tuple[int, ...] | None = eqx.field(static=True, default=None)
    cells: tuple[int, ...] | bool | None = eqx.field(static=True, default=None)
    local_support: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        for name in ("orders", "cells"):
            v = getattr(self, name)
            if v is None or isinstance(v, bool):
                continue
            if not isinstance(v, tuple) or not all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) for k in v):
                raise MomriskError(f"Global({name}=...) must be a tuple of integers, got {v!r}")


class Tiles(AbstractCover):
    r"""Overlapping tiles of the workspace, each with its own scaling, blended $C^2$: `TiledModel`.

    With `Fitted` each tile takes the least of a per-state grid's certificates on its
    laws of $z$ (`TiledModel(method="local")`); with `Paper` the paper's certificate per
    tile. Tight at any map size; the tiles the enclosure decides hold no certificate.

    **Fields:**

    - `width`: the tiles' half-width (a number or one per state axis); default an
      eighth of the state's own noise box (`Fitted`) or the box itself (`Paper`).
    - `local_support`: as for `Global`.
    """

    width: tuple[float, ...] | None = eqx.field(static=True, default=None)
    local_support: bool = eqx.field(static=True, default=True)

    def __init__(self, width: float | Sequence[float] | None = None, local_support: bool = True):
        # A number or one per axis, held as a tuple of floats: static, so hashable.
        if width is not None:
            try:
                width = tuple(float(w) for w in np.atleast_1d(np.asarray(width, dtype=np.float64)))
            except (TypeError, ValueError):
                raise MomriskError(f"Tiles(width=...) must be a number or one number per state axis, got {width!r}") from None
        self.width = width
        self.local_support = bool(local_support)


class PerState(AbstractCover):
    r"""$z$ scaled over each state's own range of $P$, certificates for a grid of intervals: `LocalModel`.

    The tightest, at any map size, and the bound at a state does not depend on the
    workspace; online it computes the law of $z$ at each state (hundreds of µs).

    **Fields:**

    - `grid`: the intervals of the Chebyshev–Lobatto grid of $[-1, 1]$ (default 64).
    """

    grid: int = eqx.field(static=True, default=64)

    def __check_init__(self):
        if isinstance(self.grid, bool) or not isinstance(self.grid, (int, np.integer)) or self.grid < 2:
            raise MomriskError(f"PerState(grid=...) must be an integer >= 2 (intervals of [-1, 1]), got {self.grid!r}")


class AutoCover(AbstractCover):
    r"""Picks the cover by a written rule (`select`); the model's `strategy` says which, and why."""

    def select(self, problem: Problem, certificates: AbstractCertificates) -> tuple[AbstractCover, str]:
        r"""The rule, in order:

        1. No state: `Global`. $z$ has one law, and `Fitted`'s member for it is the sharp
           certificate, so no other cover is tighter.
        2. A state and several constraints: `Global` (a per-state scaling takes one
           constraint; one model per constraint and `union_bounds` is the other way).
        3. A state and one constraint: `PerState`. $z$ fills $[-1, 1]$ at every state, so
           the bound does not depend on the map's size, is exactly 0 where the state's
           box misses the unsafe set, and is within a few times the truth down to
           risks of 1e-5 on the project's benchmarks (`Global` is 30x-1000x there,
           more on larger maps). Its cost: the law of $z$ at each state online.

        Then the certificates, unless given: with `PerState`, `Canonical` where a pack
        ships them for the degree (`SHIPPED_DEGREES` on the default grid: no solve),
        else `Fitted` (about 3 solves per grid interval against the canonical family's
        37); with `Global` and `Tiles`, `Fitted`. The model's `reason` says which and why.

        **Returns:** `(cover, reason)`.
        """
        if problem.state is None:
            return Global(), "no state: one law of z, and its fitted member is the sharp certificate"
        if len(problem.constraints) != 1:
            return Global(), (
                f"{len(problem.constraints)} constraints: a per-state scaling takes one "
                "(one model per constraint and union_bounds is the other way)"
            )
        return PerState(), "a state and one constraint: z scaled over each state's own range, tight on any map"


# --- the entry point ---------------------------------------------------------------------


def _strategy_of(model: AbstractRiskModel) -> tuple[AbstractCover, AbstractCertificates]:
    strategy = getattr(model, "strategy", None)
    if strategy is None:
        raise MomriskError(
            f"like: a {type(model).__name__} built without risk_model() records no strategy; "
            "build the first model with risk_model(...) and pass it as like="
        )
    return strategy


def risk_model(
    problem: Problem | str | os.PathLike,
    degree: int | None = None,
    *,
    cover: AbstractCover | None = None,
    certificates: AbstractCertificates | None = None,
    like: AbstractRiskModel | None = None,
    sqrt_cov_bound: ArrayLike | None = None,
    gaussian_tail: bool = False,
    cache: CertificateCache | None | bool = None,
    solve: bool | Solver = True,
    executor: concurrent.futures.Executor | None | bool = None,
) -> AbstractRiskModel:
    r"""Certified bounds on $P(l_j \le P_j(x, q) \le u_j \ \forall j)$ as JAX functions of the state.

    $1 - \bar c \cdot m \le \text{risk} \le c \cdot m$ with $m_k = E[T_k(z)]$, $z$ the
    scaled $P$, and $c$, $\bar c$ verified indicator certificates of degree $d$.

    **Arguments:**

    - `problem`: a `Problem`, or the path of a problem file (`load_problem`).
    - `degree`: the certificates' degree $d$; default `like.degree`, else `problem.degree`.
    - `cover`: `Global()`, `Tiles()`, `PerState()` or `AutoCover()` (the default: see
      `AutoCover.select`).
    - `certificates`: `Canonical()`, `Fitted()` or `Paper()`; default the cover's own:
      `Canonical()` with `PerState`, `Fitted()` with `Global` and `Tiles`.
    - `like`: a model from `risk_model` whose structure (degree, cover, certificates,
      orders and cells) this one takes, so that both run one compiled program; then
      `cover` and `certificates` must not be given.
    - `sqrt_cov_bound`: a Gaussian belief $x = s + L\xi$: a bound $\bar L$ (scalar or
      `(n, n)`) on $|L_{ij}|$; zeros fix the sparsity of $L$. Pass $L$ at evaluation
      (`model.bounds(s, sqrt_cov=L)`).
    - `gaussian_tail`: the $\xi_i$ are `truncated_normal(0, 1, -k, k)` stand-ins for
      standard normals; the truncated mass is added to the upper bound.
    - `cache`, `solve`: where certificates come from: a `CertificateCache` (default the
      user's cache directory; `False` none) and whether a miss is solved offline
      (`True`, needs the `offline` extra), raises (`False`), or a solver function.
    - `executor`: where the misses are solved: any `concurrent.futures.Executor` (a
      Dask client's `get_executor()` at cluster scale); default a process pool over
      this machine's cores (`False`: this process).

    **Returns:** an `AbstractRiskModel` (`RiskModel`, `TiledModel` or `LocalModel`),
    whose `strategy` is the `(cover, certificates)` it was built with (the automatic
    choice resolved) and whose `describe()` says what was chosen, why, and any degradation.
    """
    if isinstance(problem, (str, os.PathLike)):
        problem = load_problem(problem)
    if not isinstance(problem, Problem):
        raise MomriskError(f"problem must be a Problem or a problem file's path, got {type(problem).__name__}")
    reason = None
    if like is not None:
        if cover is not None or certificates is not None:
            raise MomriskError("risk_model: like= fixes cover and certificates; pass either like= or them, not both")
        cover, certificates = _strategy_of(like)
        degree = like.degree if degree is None else degree
        # The reason is static, so the second model keeps the first's: one compilation for both.
        reason = like.reason
    if certificates is not None and not isinstance(certificates, AbstractCertificates):
        raise MomriskError(
            f"certificates must be Canonical(), Fitted() or Paper(), got {type(certificates).__name__}; "
            "e.g. risk_model(problem, 40, certificates=mr.Paper())"
        )
    cover = AutoCover() if cover is None else cover
    if not isinstance(cover, AbstractCover):
        raise MomriskError(
            f"cover must be Global(), Tiles(), PerState() or AutoCover(), got {type(cover).__name__}; "
            "e.g. risk_model(problem, 40, cover=mr.Global())"
        )
    if isinstance(cover, AutoCover):
        cover, reason = cover.select(problem, certificates)
    elif reason is None:
        reason = "given"
    if certificates is None:
        certificates, why = _default_certificates(problem, degree, cover, cache)
        reason = f"{reason}; {why}"
    if isinstance(certificates, Canonical) and not isinstance(cover, PerState):
        raise MomriskError(
            f"certificates=Canonical() goes with cover=PerState() (its grid of intervals is what makes them "
            f"problem-independent), not {type(cover).__name__}(); use Fitted() or Paper() there"
        )
    common = dict(sqrt_cov_bound=sqrt_cov_bound, gaussian_tail=gaussian_tail, cache=cache, solve=solve,
                  executor=executor)
    fitted = isinstance(certificates, Fitted)
    if isinstance(cover, Global):
        model = RiskModel(
            problem, degree, orders=cover.orders, cells=cover.cells, local_support=cover.local_support,
            method="atlas" if fitted else "paper", selection=certificates.selection if fitted else 4, **common,
        )
        # Resolved, so that like= gives the next model the same orders and cells.
        resolved = Global(orders=model.orders, cells=False if model.cells is None else model.cells,
                          local_support=cover.local_support)
    elif isinstance(cover, Tiles):
        model = TiledModel(problem, degree, width=cover.width, local_support=cover.local_support,
                           method="local" if fitted else "paper", **common)
        resolved = Tiles(width=tuple(float(w) for w in np.asarray(model.width)), local_support=cover.local_support)
    elif isinstance(cover, PerState):
        method = "canonical" if isinstance(certificates, Canonical) else ("fitted" if fitted else "paper")
        model = LocalModel(problem, degree, grid=cover.grid, method=method, **common)
        resolved = cover
    else:
        raise MomriskError(f"cover: {type(cover).__name__} is not a cover this version knows")
    return _with_strategy(model, (resolved, certificates), reason)


def _default_certificates(problem, degree, cover, cache) -> tuple[AbstractCertificates, str]:
    """The cover's default certificates, and why: `Canonical` with `PerState` where a pack ships them, else `Fitted`."""
    if not isinstance(cover, PerState):
        return Fitted(), "fitted certificates (the problem's own laws of z)"
    d = problem.degree if degree is None else degree
    store = _resolve_cache(cache)
    where = () if store is None else store.read_only
    if cover.grid == GRID and isinstance(d, (int, np.integer)) and shipped(where, int(d)):
        return Canonical(), f"canonical certificates, shipped for d = {d} (no solve)"
    return Fitted(), (
        f"fitted certificates: no pack ships the canonical ones for d = {d} on a {cover.grid}-interval grid "
        f"(they would take {len(canonical_laws(1)) + 1} solves per interval; the problem's own laws take about 3). "
        f"Shipped: d in {SHIPPED_DEGREES} on the {GRID}-interval grid"
    )


def _with_strategy(model, strategy, reason):
    # The strategy is static (part of the structure), set once after the build.
    object.__setattr__(model, "strategy", strategy)
    object.__setattr__(model, "reason", reason)
    return model
