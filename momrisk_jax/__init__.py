"""momrisk-jax: certified, differentiable moment-SOS bounds on collision risk.

The unsafe set is ``{l_j <= P_j(x, q) <= u_j}``; the risk bounds are
``1 - c̄·m <= P(unsafe) <= c·m`` with certificates ``c, c̄`` solved offline and
Chebyshev moments ``m_k = E[T_k(z)]`` computed exactly in JAX.

Bounds are float64 only: enable ``jax.config.update("jax_enable_x64", True)``
before building a model (the library checks and says so; it never flips it).
"""

from importlib.metadata import PackageNotFoundError as _PackageNotFoundError, version as _version

from ._certificate import (
    MAX_DEGREE as MAX_DEGREE,
    Certificate as Certificate,
    CertificateCache as CertificateCache,
    get_certificate as get_certificate,
    load_certificate as load_certificate,
    save_certificate as save_certificate,
)
from ._chebyshev import chebvander as chebvander, chebyshev_moments as chebyshev_moments
from ._distributions import (
    Distribution as Distribution,
    beta as beta,
    discrete as discrete,
    moments as moments,
    truncated_normal as truncated_normal,
    uniform as uniform,
)
from ._enclosure import enclosure as enclosure
from ._errors import MomriskError as MomriskError, SolverError as SolverError
from ._moments import MomentPlan as MomentPlan, plan_moments as plan_moments, z_moments as z_moments
from ._montecarlo import monte_carlo as monte_carlo
from ._polynomial import Polynomial as Polynomial, parse_polynomial as parse_polynomial
from ._problem import (
    Constraint as Constraint,
    Problem as Problem,
    StateSpec as StateSpec,
    load_problem as load_problem,
    parse_problem as parse_problem,
)
from ._risk import RiskModel as RiskModel, union_bounds as union_bounds

try:
    __version__ = _version("momrisk-jax")
except _PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"
