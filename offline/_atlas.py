r"""The sharp bound and the numpy reference of an atlas's bounds (issue 9).

Any $p \ge \mathbb 1_K$, $p \ge 0$ certifies $P(z \in K) \le E[p(z)] = c \cdot m$, so
**the sharp bound** for a moment vector $m$ is $\min E[p]$ over all such $p$ (an LP
in $c$, `fit_certificate(..., reference=m)`), and $1 - \min E[\bar p]$ below: the
best any degree-$d$ certificate can do for this $z$. An atlas (`momrisk_jax.Atlas`,
`momrisk_jax.get_atlas`) keeps the sharp certificates of reference laws and takes
the least of their bounds; `atlas_bounds` is that evaluation in numpy, the
reference the runtime's is tested against.

Every certificate is verified and lifted exactly (`fit_certificate`); bounds add the
rounding margin of `momrisk_jax._model._rounding_margin` per row.
"""

from __future__ import annotations

import numpy as np

from .._errors import MomriskError
from .._model import _rounding_margin
from ._fit import fit_certificate

def atlas_bounds(inside, outside, moments) -> tuple[float, float]:
    r"""$(\max_j 1 - \bar c_j \cdot m,\ \min_j c_j \cdot m)$, each row with its rounding margin, clipped to $[0, 1]$.

    A numpy reference for what the runtime evaluates in JAX.

    **Arguments:**

    - `inside`, `outside`: `(M, d + 1)` certificate matrices (`fit_atlas`).
    - `moments`: $m_k = E[T_k(z)]$, $k = 0..d$, of the law of $z$.

    **Returns:** `(lower, upper)` floats with lower $\le P(z \in K) \le$ upper.
    """
    inside, outside = np.atleast_2d(inside), np.atleast_2d(outside)
    m = np.asarray(moments, dtype=np.float64)
    d = m.size - 1
    if inside.shape[1:] != (d + 1,) or outside.shape[1:] != (d + 1,):
        raise MomriskError(f"moments has {d + 1} entries but the certificates have {inside.shape[1]} coefficients")
    margin = lambda c: np.array([_rounding_margin(float(np.abs(row).sum()), d) for row in c])
    upper = float(np.min(inside @ m + margin(inside)))
    lower = float(np.max(1.0 - outside @ m - margin(outside)))
    return min(max(lower, 0.0), 1.0), min(max(upper, 0.0), 1.0)


def sharp_bounds(moments, lower: float, upper: float) -> tuple[float, float]:
    r"""The sharp degree-$d$ bounds on $P(z \in K)$ for this moment vector: $(1 - \min E[\bar p],\ \min E[p])$.

    Solves the weighted LP for $m$ itself (cvxpy + Clarabel, `fit_certificate` with
    `reference=moments`), verifies and lifts the result exactly, and evaluates it
    with its rounding margin (`atlas_bounds`). A yardstick, and always a valid bound;
    but an upper estimate of the best degree-$d$ certificate for this $m$, not that
    certificate: the lifted solution of the (degenerate) LP moves by up to about 12%
    when $m$ moves by $10^{-15}$ (Example 1 at d = 20, risk $10^{-2}$: 0.034 to 0.039).
    Far in the tail its resolution binds, not its gap: Clarabel stalls
    (`optimal_inaccurate`) short of an optimum whose coefficients are large, so at
    $N(0.125, 0.055)$, $K = [0.5, 1]$, d = 12 (truth $3.5 \cdot 10^{-12}$) it gives
    $5.2 \cdot 10^{-6}$ at $\sum_k |c_k| \approx 200$, where a certificate of
    $9.3 \cdot 10^{-7}$ exists at $\sum_k |c_k| \approx 7700$ (a simplex solve, lifted).
    The LP is solved for $m$ in canonical form (34 significant bits, `canonical_reference`)
    and the bound evaluated at $m$ itself; a fit that did not converge
    (`Certificate.status` `"best_iterate"`, at worst $p = 1$) still gives a valid bound.

    **Arguments:**

    - `moments`: $m_k = E[T_k(z)]$, $k = 0..d$ ($d \ge 1$, $m_0 = 1$).
    - `lower`, `upper`: $K = [l, u] \subseteq [-1, 1]$.

    **Returns:** `(lower, upper)` floats.
    """
    try:
        m = np.asarray(moments, dtype=np.float64)
    except (TypeError, ValueError):
        raise MomriskError(f"moments must be a 1-D array of Chebyshev moments, got {moments!r}") from None
    if m.ndim != 1 or m.size < 2:
        raise MomriskError(f"moments must be a 1-D array of d + 1 >= 2 Chebyshev moments, got shape {m.shape}")
    if not abs(m[0] - 1.0) <= 1e-12:
        raise MomriskError(f"moments[0] = E[T_0] must be 1 (a probability measure), got {m[0]!r}")
    cert = fit_certificate(lower, upper, m.size - 1, reference=m)
    return atlas_bounds(cert.inside, cert.outside, m)
