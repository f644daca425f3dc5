"""The machinery under `risk_model`, for those who build on it: each stage, its objects, the checks.

The top level (`momrisk_jax`) keeps what a user builds and calls. This module keeps
the stages of a build and what they return (`scale` -> `certify` -> `plan` ->
`RiskModel(plan)`), the model classes themselves, certificates and their cache, the
exact moments, the local support and enclosures, and the Chebyshev algebra. Each
name is documented where it is defined; nothing here is needed to get bounds.
"""

from ._atlas import Atlas as Atlas, default_references as default_references, get_atlas as get_atlas
from ._bulk import build_pack as build_pack, get_certificates as get_certificates
from ._cache import CertificateCacheWarning as CertificateCacheWarning, get_certificate as get_certificate
from ._certificate import (
    Certificate as Certificate,
    load_certificate as load_certificate,
    save_certificate as save_certificate,
    verify as verify_certificate,
)
from ._chebyshev import chebvander as chebvander, chebyshev_moments as chebyshev_moments
from ._distributions import Distribution as Distribution, gaussian_tail_mass as gaussian_tail_mass
from ._enclosure import enclosure as enclosure
from ._local import LocalModel as LocalModel
from ._model import (
    ModelPlan as ModelPlan,
    RiskModel as RiskModel,
    certify as certify,
    model_references as model_references,
    plan as plan,
    stack_models as stack_models,
)
from ._pack import (
    BETA_SHAPES as BETA_SHAPES,
    SHIPPED_DEGREES as SHIPPED_DEGREES,
    CertificatePack as CertificatePack,
    canonical_laws as canonical_laws,
    pack_directories as pack_directories,
    write_pack as write_pack,
)
from ._moments import (
    Expectation as Expectation,
    MomentPlan as MomentPlan,
    plan_moments as plan_moments,
    z_moments as z_moments,
)
from ._polynomial import PolynomialFunction as PolynomialFunction
from ._problem import parse_problem as parse_problem
from ._scaling import ProblemScaling as ProblemScaling, Scaling as Scaling, scale as scale
from ._support import (
    LocalSupport as LocalSupport,
    local_support as local_support,
    support_weights as support_weights,
)
from ._tiles import MAX_TILES as MAX_TILES, TiledModel as TiledModel, tile_width as tile_width
from ._validation import MAX_DEGREE as MAX_DEGREE
from ._verification import exact_minimum as exact_minimum, verify_and_lift as verify_and_lift
