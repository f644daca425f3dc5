"""The certificate atlas in the model: valid against independent truths, never looser than the paper's.

References: scipy quadrature of a disk obstacle's hit probability (CDF differences in
one coordinate, quadrature over the other and the radius), closed forms for a 1-D
problem, dense numpy evaluation of every member, central finite differences.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.stats
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr

D = 14
R = (0.25, 0.35)
SIGMA = 0.04
EPS = np.finfo(np.float64).eps


def disk(noise):
    w = mr.uniform(-0.1, 0.1) if noise == "uniform" else mr.truncated_normal(0.0, SIGMA, -3 * SIGMA, 3 * SIGMA)
    return mr.Problem(
        variables={"x1": w, "x2": w, "r": mr.uniform(*R)},
        constraints=(mr.Constraint(mr.parse_polynomial("x1^2 + x2^2 - r^2"), -1.0, 0.0),),
        state=mr.StateSpec(("x1", "x2"), np.array([-1.0, -1.0]), np.array([1.0, 1.0])),
    )


def disk_truth(noise, s):
    law = scipy.stats.uniform(-0.1, 0.2) if noise == "uniform" else scipy.stats.truncnorm(-3.0, 3.0, scale=SIGMA)
    lo, hi = law.support()

    def given_r(r):
        def inner(w1):
            x1 = s[0] + w1
            if abs(x1) >= r:
                return 0.0
            h = math.sqrt(r * r - x1 * x1)
            return law.pdf(w1) * max(law.cdf(h - s[1]) - law.cdf(-h - s[1]), 0.0)

        a, b = max(lo, -r - s[0]), min(hi, r - s[0])
        return 0.0 if a >= b else scipy.integrate.quad(inner, a, b, epsabs=0, epsrel=1e-10, limit=200)[0]

    return scipy.integrate.quad(given_r, *R, epsabs=0, epsrel=1e-9, limit=100)[0] / (R[1] - R[0])


def small_atlas(problem):
    """The model with a few members of the default family (the benchmark measures all of it)."""
    scaling = mr.scale(problem)
    refs = mr.default_references(*scaling.scalings[0].interval, D, widths=(0.03, 0.1), beta_widths=(0.05,), offsets=(1.28, 3.09, 4.75))
    atlases = mr.certify(scaling, D, references=refs)
    return mr.RiskModel(mr.plan(scaling, atlases, D)), atlases


@pytest.fixture(scope="module", params=["uniform", "truncnorm"])
def models(request):
    problem = disk(request.param)
    atlas, atlases = small_atlas(problem)
    return request.param, atlas, mr.RiskModel(problem, D, method="paper"), atlases


def test_atlas_brackets_the_truth_and_beats_the_paper(models):
    noise, atlas, paper, _ = models
    assert atlas.members > 1
    f = jax.jit(lambda m, s: m.bounds(s))
    reach = 0.45 if noise == "uniform" else 0.47
    tighter = 0
    for x in np.linspace(0.2, reach, 9):
        s = np.array([x, 0.0])
        t = disk_truth(noise, s)
        a, p = f(atlas, s), f(paper, s)
        assert float(a.lower) - 1e-12 <= t <= float(a.upper) + 1e-12, (x, float(a.lower), t, float(a.upper))
        assert float(a.upper) <= float(p.upper) + 1e-15 and float(a.lower) >= float(p.lower) - 1e-15
        tighter += float(a.upper) < 0.5 * float(p.upper) and t < 1e-2
    assert tighter >= 1  # at low risk the atlas is at least twice as tight somewhere


def test_every_member_is_a_valid_certificate(models):
    # Dense numpy evaluation, independent of the exact-minimum check the fits went through.
    _, _, _, atlases = models
    (a,) = atlases
    lo, hi = a.paper.lower, a.paper.upper
    t = np.linspace(-1.0, 1.0, 20001)
    k = t[(t >= lo) & (t <= hi)]
    out = t[((t <= lo) & (lo > -1.0)) | ((t >= hi) & (hi < 1.0))]  # pieces of zero length are absent
    for inside, outside in zip(a.inside, a.outside):
        assert C.chebval(t, inside).min() >= -1e-9 and C.chebval(k, inside).min() >= 1 - 1e-9
        assert C.chebval(t, outside).min() >= -1e-9 and C.chebval(out, outside).min() >= 1 - 1e-9


def test_atlas_bounds_are_differentiable_and_batch(models):
    _, atlas, _, _ = models
    # A min over members (and the support's min and max) is differentiable almost
    # everywhere: at a kink the gradient is one of the one-sided derivatives. Atlas
    # members have large coefficients, so a value carries rounding noise of about
    # 1e-12: the step is sqrt(eps) * 100 (1.5e-6), not sqrt(eps).
    s = np.array([0.38, 0.02])
    g = np.asarray(jax.grad(atlas.upper)(jnp.asarray(s)))
    h = np.sqrt(EPS) * 100.0
    upper = jax.jit(atlas.upper)
    f0 = float(upper(s))
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        fp, fm = float(upper(s + e)), float(upper(s - e))
        sides = ((fp - fm) / (2 * h), (fp - f0) / h, (f0 - fm) / h)
        assert min(abs(fd - g[i]) for fd in sides) <= 1e-4 * max(1.0, abs(g[i])), (g[i], sides)
    states = np.stack([np.linspace(0.2, 0.45, 8), np.zeros(8)], axis=1)
    batch = jax.vmap(lambda st: atlas.bounds(st))(states)
    # Batched and single evaluations round differently; members' large coefficients make
    # that visible, but never beyond the rounding margin each bound carries.
    margin = float(atlas.row_margins.max())
    np.testing.assert_allclose(batch.upper, [float(upper(st)) for st in states], rtol=0, atol=margin)


def test_a_problem_without_state_gets_its_sharp_certificate():
    # x ~ Beta(2, 5) on [0, 1], K = [0.6, 0.7]: the truth is a Beta CDF difference.
    problem = mr.Problem(variables={"x": mr.beta(2.0, 5.0)}, constraints=(mr.Constraint(mr.parse_polynomial("x"), 0.6, 0.7),))
    truth = scipy.stats.beta(2.0, 5.0).cdf(0.7) - scipy.stats.beta(2.0, 5.0).cdf(0.6)
    atlas, paper = mr.RiskModel(problem, 12), mr.RiskModel(problem, 12, method="paper")
    assert atlas.members == 2  # the paper's and the sharp one for this law
    lower, upper = float(atlas.lower()), float(atlas.upper())
    assert lower - 1e-12 <= truth <= upper + 1e-12
    assert upper <= float(paper.upper()) and lower >= float(paper.lower())
    assert upper - lower < 0.8 * (float(paper.upper()) - float(paper.lower()))
