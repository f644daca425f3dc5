"""The certificate atlas in the model: valid against independent truths, never looser than the paper's.

References: scipy quadrature of a disk obstacle's hit probability (CDF differences in
one coordinate, quadrature over the other and the radius: `benchmarks/bench_tightness.py`'s
`truth`, which never calls the library), closed forms for a 1-D problem, dense numpy
evaluation of every member, central and one-sided finite differences.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr
from benchmarks.bench_tightness import disk_problem
from benchmarks.bench_tightness import truth as disk_truth

D = 14
EPS = np.finfo(np.float64).eps


def disk(noise):
    """The benchmark's disk of uncertain radius with this position noise (``uniform`` or ``truncnorm``)."""
    return disk_problem(noise)[0]


def small_atlas(problem, cells=None):
    """The model with a few members of the default family (the benchmark measures all of it)."""
    scaling = mr.advanced.scale(problem)
    refs = mr.advanced.default_references(*scaling.scalings[0].interval, D, widths=(0.03, 0.1), beta_widths=(0.05,), offsets=(1.28, 3.09, 4.75))
    atlases = mr.advanced.certify(scaling, D, method="atlas", references=refs)
    return mr.advanced.RiskModel(mr.advanced.plan(scaling, atlases, D, cells=cells)), atlases


# At this degree the expansion needs no cells: every member is evaluated from the
# moment vector. On cells (forced here), each cell keeps the paper's and four more.
@pytest.fixture(scope="module", params=[("uniform", None), ("truncnorm", None), ("uniform", (4, 4))], ids=str)
def models(request):
    noise, cells = request.param
    problem = disk(noise)
    atlas, atlases = small_atlas(problem, cells)
    if cells is None:
        assert atlas.cells is None and atlas.coefficients is not None
    else:
        assert atlas.cells == cells and atlas.coefficients is None and atlas.members == 5
    return noise, atlas, mr.advanced.RiskModel(problem, D, method="paper"), atlases


def test_atlas_brackets_the_truth_and_beats_the_paper(models):
    noise, atlas, paper, _ = models
    assert atlas.members > 1
    f = jax.jit(lambda m, s: m.bounds(s))
    reach = 0.45 if noise == "uniform" else 0.47
    # The atlas evaluates the paper's member on its own expansion (the moment vector's
    # cells), whose cut bound differs from the paper model's: equal up to ~1e-10.
    slack = 1e-15 if atlas.cells is None else 1e-9
    tighter = 0
    for x in np.linspace(0.2, reach, 9):
        s = np.array([x, 0.0])
        t = disk_truth(noise, s)
        a, p = f(atlas, s), f(paper, s)
        assert float(a.lower) - 1e-12 <= t <= float(a.upper) + 1e-12, (x, float(a.lower), t, float(a.upper))
        assert float(a.upper) <= float(p.upper) + slack and float(a.lower) >= float(p.lower) - slack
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
    margin = float(jnp.max(atlas.row_margins))
    np.testing.assert_allclose(batch.upper, [float(upper(st)) for st in states], rtol=0, atol=margin)


def test_a_problem_without_state_gets_its_sharp_certificate():
    # x ~ Beta(2, 5) on [0, 1], K = [0.6, 0.7]: the truth is a Beta CDF difference.
    problem = mr.Problem(variables={"x": mr.beta(2.0, 5.0)}, constraints=(mr.Constraint(mr.parse_polynomial("x"), 0.6, 0.7),))
    truth = scipy.stats.beta(2.0, 5.0).cdf(0.7) - scipy.stats.beta(2.0, 5.0).cdf(0.6)
    atlas, paper = mr.advanced.RiskModel(problem, 12, method="atlas"), mr.advanced.RiskModel(problem, 12, method="paper")
    assert atlas.members == 2  # the paper's and the sharp one for this law
    lower, upper = float(atlas.lower()), float(atlas.upper())
    assert lower - 1e-12 <= truth <= upper + 1e-12
    assert upper <= float(paper.upper()) and lower >= float(paper.lower())
    assert upper - lower < 0.8 * (float(paper.upper()) - float(paper.lower()))


def test_cells_keep_members_close_to_the_best_of_all():
    # Each cell keeps the members with the least bounds over a grid of its points. The
    # least over all members (the model without cells) bounds it from below up to the
    # margins, and at low risk it should be the member that a cell kept.
    problem = disk("uniform")
    every, atlases = small_atlas(problem)
    cells = mr.advanced.RiskModel(mr.advanced.plan(mr.advanced.scale(problem), atlases, D, cells=(4, 4)))
    states = np.stack([np.linspace(0.3, 0.47, 12), np.full(12, 0.01)], axis=1)
    f = jax.jit(jax.vmap(lambda m, s: m.upper(s), in_axes=(None, 0)))
    best, kept = np.asarray(f(every, states)), np.asarray(f(cells, states))
    margin = float(jnp.max(cells.row_margins))
    assert np.all(kept >= best - margin), (kept, best)
    low = best < 0.1
    assert low.sum() >= 4
    assert np.all(kept[low] <= 1.05 * best[low] + margin), (kept[low], best[low])
