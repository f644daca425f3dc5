"""momrisk-jax: certified, differentiable moment-SOS bounds on collision risk.

The unsafe set is ``{l_j <= P_j(x, q) <= u_j}``; the risk bounds are
``1 - c̄·m <= P(unsafe) <= c·m`` with certificates ``c, c̄`` solved offline and
Chebyshev moments ``m_k = E[T_k(z)]`` computed exactly in JAX.

Build a model with ``risk_model(problem, degree)``; how it covers the state
(``Global``, ``Tiles``, ``PerState``, ``AutoCover``) and which certificates it uses
(``Canonical``, ``Fitted``, ``Paper``) are small objects. The stages underneath are in
``momrisk_jax.advanced``.

Bounds are float64 only: enable ``jax.config.update("jax_enable_x64", True)``
before building a model (the library checks and says so; it never flips it).
"""

from importlib.metadata import PackageNotFoundError as _PackageNotFoundError, version as _version

from . import advanced as advanced
from ._build import (
    AutoCover as AutoCover,
    Canonical as Canonical,
    Fitted as Fitted,
    Global as Global,
    Paper as Paper,
    PerState as PerState,
    Tiles as Tiles,
    risk_model as risk_model,
)
from ._cache import CertificateCache as CertificateCache
from ._distributions import (
    beta as beta,
    discrete as discrete,
    from_moments as from_moments,
    truncated_normal as truncated_normal,
    uniform as uniform,
)
from ._errors import MomriskError as MomriskError, MomriskWarning as MomriskWarning, SolverError as SolverError
from ._model import (
    RESULTS as RESULTS,
    AbstractRiskModel as AbstractRiskModel,
    Bounds as Bounds,
    union_bounds as union_bounds,
)
from ._montecarlo import monte_carlo as monte_carlo
from ._polynomial import Polynomial as Polynomial, parse_polynomial as parse_polynomial
from ._problem import Constraint as Constraint, Problem as Problem, StateSpec as StateSpec, load_problem as load_problem
from ._trajectory import per_step_bounds as per_step_bounds

try:
    __version__ = _version("momrisk-jax")
except _PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"

# The names of the release before, each now in `advanced` (or renamed): still reachable
# here for one release, with a DeprecationWarning, and not listed by `dir()`.
_MOVED = {
    "moments": ("momrisk_jax", "from_moments"),
    **{
        name: ("momrisk_jax.advanced", name)
        for name in (
            "Atlas", "default_references", "get_atlas", "CertificateCacheWarning", "get_certificate",
            "Certificate", "load_certificate", "save_certificate", "verify_certificate", "chebvander",
            "chebyshev_moments", "Distribution", "gaussian_tail_mass", "enclosure", "LocalModel", "ModelPlan",
            "RiskModel", "certify", "model_references", "plan", "Expectation", "MomentPlan", "plan_moments",
            "z_moments", "PolynomialFunction", "parse_problem", "ProblemScaling", "Scaling", "scale",
            "LocalSupport", "local_support", "support_weights", "MAX_TILES", "TiledModel", "tile_width",
            "MAX_DEGREE", "exact_minimum", "verify_and_lift", "stack_models",
        )
    },
}


def __getattr__(name: str):
    if name in _MOVED:
        import warnings

        module, new = _MOVED[name]
        warnings.warn(
            f"momrisk_jax.{name} is now {module}.{new}; the old name goes in the next release",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(advanced, new) if module == "momrisk_jax.advanced" else globals()[new]
    raise AttributeError(f"module 'momrisk_jax' has no attribute {name!r}")


def __dir__():
    return sorted(n for n in globals() if not n.startswith("_") or n.startswith("__"))
