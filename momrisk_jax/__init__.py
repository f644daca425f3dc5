"""momrisk-jax: certified, differentiable moment-SOS bounds on collision risk.

The unsafe set is ``{l_j <= P_j(x, q) <= u_j}``; the risk bounds are
``1 - c̄·m <= P(unsafe) <= c·m`` with certificates ``c, c̄`` solved offline and
Chebyshev moments ``m_k = E[T_k(z)]`` computed exactly in JAX.

Bounds are float64 only: enable ``jax.config.update("jax_enable_x64", True)``
before building a model (the library checks and says so; it never flips it).
"""

from importlib.metadata import PackageNotFoundError as _PackageNotFoundError, version as _version

from ._atlas import Atlas as Atlas, default_references as default_references, get_atlas as get_atlas
from ._cache import (
    CertificateCache as CertificateCache,
    CertificateCacheWarning as CertificateCacheWarning,
    get_certificate as get_certificate,
)
from ._certificate import (
    Certificate as Certificate,
    load_certificate as load_certificate,
    save_certificate as save_certificate,
    verify as verify_certificate,
)
from ._verification import exact_minimum as exact_minimum, verify_and_lift as verify_and_lift
from ._chebyshev import chebvander as chebvander, chebyshev_moments as chebyshev_moments
from ._distributions import (
    Distribution as Distribution,
    gaussian_tail_mass as gaussian_tail_mass,
    beta as beta,
    discrete as discrete,
    moments as moments,
    truncated_normal as truncated_normal,
    uniform as uniform,
)
from ._enclosure import enclosure as enclosure
from ._errors import MomriskError as MomriskError, SolverError as SolverError
from ._validation import MAX_DEGREE as MAX_DEGREE
from ._moments import (
    Expectation as Expectation,
    MomentPlan as MomentPlan,
    plan_moments as plan_moments,
    z_moments as z_moments,
)
from ._montecarlo import monte_carlo as monte_carlo
from ._polynomial import (
    Polynomial as Polynomial,
    PolynomialFunction as PolynomialFunction,
    parse_polynomial as parse_polynomial,
)
from ._problem import (
    Constraint as Constraint,
    Problem as Problem,
    StateSpec as StateSpec,
    load_problem as load_problem,
    parse_problem as parse_problem,
)
from ._model import (
    RESULTS as RESULTS,
    Bounds as Bounds,
    ModelPlan as ModelPlan,
    RiskModel as RiskModel,
    certify as certify,
    model_references as model_references,
    plan as plan,
    stack_models as stack_models,
    union_bounds as union_bounds,
)
from ._scaling import ProblemScaling as ProblemScaling, Scaling as Scaling, scale as scale
from ._support import (
    LocalSupport as LocalSupport,
    local_support as local_support,
    support_weights as support_weights,
)
from ._local import LocalModel as LocalModel
from ._tiles import MAX_TILES as MAX_TILES, TiledModel as TiledModel, tile_width as tile_width
from ._trajectory import per_step_bounds as per_step_bounds

try:
    __version__ = _version("momrisk-jax")
except _PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"
