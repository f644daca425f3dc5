"""LocalModel: z scaled over each state's own range of P, certificates for a grid of intervals.

References: the disk obstacle's risk by 1-D quadratures of CDF differences (uniform
noise) and the noncentral chi-square CDF (Gaussian belief), from
`benchmarks/bench_tightness.py`, which does not use the library; the moments in the
local scaling by numpy over the full tensor rule; central finite differences for
gradients.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import momrisk_jax as mr

from tests.disk import EPS, L0, SIGMA, STATES, TOL, belief_truth, disk_problem, pair, truth, within

D, GRID = 12, 16


@pytest.fixture(scope="module")
def uniform():
    return disk_problem("uniform")[0]


@pytest.fixture(scope="module")
def local(uniform):
    return mr.advanced.LocalModel(within(uniform, 1.0), D, grid=GRID, method="fitted")


@pytest.fixture(scope="module")
def belief():
    problem, kwargs = disk_problem("belief")
    return mr.advanced.LocalModel(within(problem, 1.0), D, grid=GRID, method="fitted", **kwargs)


@pytest.fixture(scope="module")
def default(uniform):
    # The default: canonical certificates on the 64-interval grid, from the shipped pack.
    return mr.risk_model(within(uniform, 1.0), D)


@pytest.fixture(scope="module")
def fns():
    # One compilation per model structure: the model is an argument.
    return jax.jit(lambda m, s: m.bounds(s)), jax.jit(lambda m, s, l: m.bounds(s, l))



@pytest.mark.parametrize("kind,scale", [("uniform", None), ("belief", 1.0), ("belief", 0.4), ("default", None)])
def test_bounds_bracket_the_quadrature_truth(kind, scale, local, belief, default, fns):
    # A belief with L below its bound: the model scales over that state's own, smaller box.
    rng = np.random.default_rng(3)
    states = np.concatenate([STATES, rng.uniform(-0.5, 0.5, size=(5, 2))])
    for s in states:
        if kind in ("uniform", "default"):
            t, b = truth("uniform", s), fns[0](local if kind == "uniform" else default, jnp.asarray(s))
        else:
            t = belief_truth(s, scale * SIGMA)
            b = fns[1](belief, jnp.asarray(s), jnp.asarray(scale * L0))
        assert int(b.result._value) == int(mr.RESULTS.successful._value)
        lo, up = pair(b)
        assert lo - TOL <= t <= up + TOL, (kind, s, lo, t, up)


# States inside the disk's edge (risk 0.45 ... 0.9996) and, measured at D = 12, grid 16,
# before the lower bound's squeeze (rounding K(s) inward) the truth minus the lower
# bound was 0.0039 0.077 0.146 0.277 0.209 (uniform) and 0.012 0.161 0.526 0.420 0.424
# (belief); with it 0.0015 0.034 0.100 0.168 0.169 and 0.0085 0.061 0.302 0.283 0.310.
HIGH_RISK = np.array([[0.12, 0.05], [0.15, 0.05], [0.2, 0.05], [0.25, 0.05], [0.3, 0.05]])
LOWER_GAPS = {"uniform": [0.0025, 0.05, 0.12, 0.22, 0.19], "belief": [0.01, 0.1, 0.4, 0.35, 0.36]}


@pytest.mark.parametrize("kind", ["uniform", "belief"])
def test_lower_bound_squeezes_k_onto_its_inner_interval(kind, local, belief, fns):
    # Where K(s) reaches past -1 the lower bound's inner interval [-1, g_j] is squeezed so
    # that K(s)'s end lands on g_j (`_squeezed(..., inner=True)`): valid, and closer to
    # the quadrature truth than the inward rounding alone.
    for s, gap in zip(HIGH_RISK, LOWER_GAPS[kind]):
        if kind == "uniform":
            t, b = truth("uniform", s), fns[0](local, jnp.asarray(s))
        else:
            t, b = belief_truth(s, SIGMA), fns[1](belief, jnp.asarray(s), jnp.asarray(L0))
        lo, up = pair(b)
        assert lo - TOL <= t <= up + TOL, (kind, s, lo, t, up)
        assert t - lo <= gap, (kind, s, t - lo, gap)
    if kind == "uniform":
        # The squeeze's slope depends on K(s)'s end, so on the state: its derivative too.
        f = jax.jit(lambda x: local.lower(x))
        s, h = HIGH_RISK[2], np.sqrt(EPS)
        fd = [(float(f(s + h * e)) - float(f(s - h * e))) / (2 * h) for e in np.eye(2)]
        np.testing.assert_allclose(np.asarray(jax.grad(f)(jnp.asarray(s))), fd, rtol=1e-6, atol=1e-6)


def test_a_sampling_budget_coarsens_the_samples_and_the_bounds_stay_valid(uniform, fns, monkeypatch):
    # A polynomial coupling several state variables has a tensor rule of ~(d + 1)^3 nodes
    # per state: the build's sample states are coarsened until their points fit
    # `_MAX_NODES` (here 193 states instead of the 8,108 within reach of K).
    import momrisk_jax._local as local_module

    budget = 1 << 16
    monkeypatch.setattr(local_module, "_MAX_NODES", budget)
    p = within(uniform, 1.0)
    with pytest.warns(mr.MomriskWarning, match="sample states every"):
        model = mr.advanced.LocalModel(p, D, grid=GRID, method="fitted")
    assert any("sample states every" in n for n in model.notes)
    groups, _ = model._samples(mr.advanced.scale(p))
    sampled = sum(len(group[0]) for group in groups)
    assert 0 < sampled * local_module._nodes_per_state(model.moments) <= budget
    for s in STATES:
        lo, up = pair(fns[0](model, jnp.asarray(s)))
        assert lo - TOL <= truth("uniform", s) <= up + TOL, (s, lo, up)
    # The paper's certificates need no laws: their grid intervals come from the
    # enclosure alone (no budget), the same as from the laws' own scaling.
    monkeypatch.setattr(local_module, "_MAX_NODES", 1 << 62)
    assert model._samples(mr.advanced.scale(p), laws=False)[1] == model._samples(mr.advanced.scale(p), laws=True)[1]


def test_a_failed_certificate_solve_raises_or_falls_back_to_valid_neighbours(uniform, fns, monkeypatch):
    # The narrowest grid intervals at a high degree can defeat the solver (campaign case
    # 20240611:88, d = 60). By default the build raises, naming the certificate; with
    # on_failure="warn" the model warns, records it, those intervals use solved ones
    # holding them (upper) or inside them (lower), and the bounds stay valid. If nothing
    # solves, it raises either way.
    import momrisk_jax._bulk as bulk

    real = bulk.get_certificate

    def flaky(lower, upper, degree, **kwargs):
        if kwargs.get("solve") and upper - lower < 0.3:
            raise mr.SolverError("the CLARABEL solve of the certificate failed: (simulated)")
        return real(lower, upper, degree, **kwargs)

    monkeypatch.setattr(bulk, "get_certificate", flaky)
    # No cache, no pool: every certificate is solved here, through the patched function.
    build = dict(grid=GRID, cache=False, executor=False, method="fitted")
    with pytest.raises(mr.SolverError, match="simulated"):
        mr.advanced.LocalModel(within(uniform, 1.0), D, **build)
    with pytest.warns(mr.MomriskWarning, match="failed to solve at degree 12.*still valid"):
        model = mr.advanced.LocalModel(within(uniform, 1.0), D, on_failure="warn", **build)
    assert any("failed to solve" in n for n in model.describe()["notes"])
    for s in np.concatenate([STATES, HIGH_RISK, [[0.435, 0.0], [0.4, 0.1]]]):
        lo, up = pair(fns[0](model, jnp.asarray(s)))
        assert lo - TOL <= truth("uniform", s) <= up + TOL, (s, lo, up)

    def broken(*args, **kwargs):
        if kwargs.get("solve"):
            raise mr.SolverError("the CLARABEL solve of the certificate failed: (simulated)")
        return real(*args, **kwargs)

    monkeypatch.setattr(bulk, "get_certificate", broken)
    with pytest.raises(mr.SolverError, match="simulated"):
        mr.advanced.LocalModel(within(uniform, 1.0), D, on_failure="warn", **build)


def test_local_moments_are_exact_in_a_narrow_scaling():
    # The belief's moments in the scaling of one state's own range, against numpy over
    # the full tensor rule (no compression), at a degree where a workspace-wide
    # compression would be useless: the local range is ~1/8 of the workspace's.
    problem, kwargs = disk_problem("belief")
    sc = mr.advanced.scale(problem, **kwargs)
    d = 30
    plan = mr.advanced.plan_moments(problem.constraints[0].polynomial, problem.variables, d, sc.box, sc.mixing, ("x1", "x2"))
    s, L = np.array([0.45, 0.1]), 0.7 * L0
    shifts = {"x1": jnp.asarray(s[0]), "x2": jnp.asarray(s[1])}
    loadings = {v: jnp.asarray(L[i, [i]]) for i, v in enumerate(("x1", "x2"))}
    lo, hi = -0.03, 0.35  # an enclosure of |s + L xi|^2 - r^2 for xi in [-5, 5]^2 (checked below)
    m, c, h = plan.local_moments(jnp.asarray(lo), jnp.asarray(hi), shifts, loadings)
    # numpy: the tensor rule of (xi1, xi2, r), each exact for degree 2d, no compression.
    xi = mr.truncated_normal(0.0, 1.0, -5.0, 5.0)
    from momrisk_jax._moments import rule_for

    (n1, w1), (nr, wr) = rule_for(xi, 2 * d, "xi"), rule_for(mr.uniform(0.25, 0.35), 2 * d, "r")
    x1 = s[0] + L[0, 0] * n1[:, None, None]
    x2 = s[1] + L[1, 1] * n1[None, :, None]
    p = (x1**2 + x2**2 - nr[None, None, :] ** 2).ravel()
    w = (w1[:, None, None] * w1[None, :, None] * wr[None, None, :]).ravel()
    assert lo <= p.min() and p.max() <= hi
    z = (p - float(c)) / float(h)
    expected = np.polynomial.chebyshev.chebvander(z, d).T @ w
    assert float(h) < 0.2 * float(sc.scalings[0].halfwidth)
    np.testing.assert_allclose(np.asarray(m), expected, rtol=0, atol=1e3 * EPS)


def test_far_from_the_obstacle_the_bound_is_exact(local, belief, fns):
    s = jnp.asarray([0.8, -0.7])
    assert pair(fns[0](local, s)).tolist() == [0.0, 0.0]
    lo, up = pair(fns[1](belief, s, jnp.asarray(L0)))
    assert lo == 0.0 and up == pytest.approx(float(belief.tail_mass), rel=1e-12)


def test_the_workspace_size_does_not_change_the_bounds(uniform, fns):
    # With the paper's certificates the bound at a state depends on that state's own
    # box only; a RiskModel's loosens as the workspace grows.
    small, large = (mr.advanced.LocalModel(within(uniform, h), D, grid=GRID, method="paper") for h in (1.0, 3.0))
    for s in STATES[1:6]:
        np.testing.assert_allclose(pair(fns[0](large, s)), pair(fns[0](small, s)), rtol=0, atol=1e-13)
    s = jnp.asarray([0.42, 0.0])
    plain = [float(mr.advanced.RiskModel(within(uniform, h), D, method="paper").upper(s)) for h in (1.0, 3.0)]
    assert float(fns[0](small, s).upper) < plain[0] < plain[1]


def test_the_samples_near_the_obstacle_do_not_depend_on_the_workspace(uniform, local):
    # The sample grid is the multiples of the spacing: a map three times as wide (361,201
    # grid states, past the 2^18 at which the spacing used to double) samples the same
    # states near the obstacle, so its laws, intervals and fitted certificates are the same.
    near, pairs = local._samples(mr.advanced.scale(within(uniform, 1.0)))
    wide_near, wide_pairs = local._samples(mr.advanced.scale(within(uniform, 3.0)))
    assert wide_pairs == pairs and len(wide_near) == len(near) == 1
    for a, b in zip(jax.tree_util.tree_leaves(near), jax.tree_util.tree_leaves(wide_near)):
        np.testing.assert_array_equal(a, b)


def test_fitted_is_never_looser_than_paper_and_tighter_at_low_risk(uniform, local, fns):
    paper = mr.advanced.LocalModel(within(uniform, 1.0), D, grid=GRID, method="paper")
    rng = np.random.default_rng(5)
    for s in np.concatenate([STATES, rng.uniform(-0.6, 0.6, size=(16, 2))]):
        assert float(fns[0](local, s).upper) <= float(fns[0](paper, s).upper) + 1e-15
        assert float(fns[0](local, s).lower) >= float(fns[0](paper, s).lower) - 1e-15
    s = np.array([0.435, 0.0])
    t = truth("uniform", s)
    assert 1e-6 < t < 1e-2
    plain = float(mr.advanced.RiskModel(within(uniform, 1.0), D, method="paper").upper(jnp.asarray(s)))
    assert t <= float(fns[0](local, s).upper) <= plain / 2


def test_jit_vmap_and_batches_agree_with_eager(local):
    states = jnp.asarray(STATES)
    mapped = jax.jit(jax.vmap(lambda m, s: m.bounds(s), in_axes=(None, 0)))(local, states)
    mapped = np.stack([mapped.lower, mapped.upper], 1)
    batched = local.batch_bounds(states, chunk_size=3)
    np.testing.assert_allclose(np.stack([batched.lower, batched.upper], 1), mapped, rtol=0, atol=1e-14)
    # Eagerly (op by op, about a second a call) at three of them: inside the disk, at its edge, far.
    picked = [1, 3, 6]
    eager = np.array([pair(local.bounds(states[i])) for i in picked])
    np.testing.assert_allclose(mapped[picked], eager, rtol=0, atol=1e-14)
    alone = np.array([[float(local.lower(states[i])), float(local.upper(states[i]))] for i in picked])
    np.testing.assert_allclose(alone, eager, rtol=0, atol=1e-14)


# The model and its inputs are arguments: one compilation for every state.
_UPPER = jax.jit(lambda m, x, *L: m.upper(x, *L))
_GRAD = jax.jit(jax.grad(lambda x, m, *L: m.upper(x, *L)))
_GRAD_L = jax.jit(jax.grad(lambda L, m, x: m.upper(x, L)))


# Not at x2 = 0.16, the belief's box half-width at 0.8 L0 (5 x 0.032): there the box's
# lower x2 edge is 0, the enclosure's least Bernstein coefficient changes, and the
# bound has a kink (one-sided slopes -11.6 and -22.4; differentiable almost everywhere).
@pytest.mark.parametrize("s", [[0.42, 0.03], [0.29, 0.15], [0.36, -0.05]])
def test_gradients_match_central_differences(local, belief, s):
    s = jnp.asarray(s)
    L = jnp.asarray(0.8 * L0)
    # A belief's moments are compressed over the range of their own nodes, which moves
    # by whole nodes: rounding noise of ~1e-12 in the bound, so a step 100x larger.
    for m, extra, h, tol in ((local, (), np.sqrt(EPS), 1e-6), (belief, (L,), 100 * np.sqrt(EPS), 1e-4)):
        grad = np.asarray(_GRAD(s, m, *extra))
        fd = [(float(_UPPER(m, s + h * e, *extra)) - float(_UPPER(m, s - h * e, *extra))) / (2 * h) for e in np.eye(2)]
        np.testing.assert_allclose(grad, fd, rtol=tol, atol=tol)
    # and in the square-root covariance
    h = 100 * np.sqrt(EPS)
    dL = np.asarray(_GRAD_L(L, belief, s))
    step = h * np.diag([1.0, 0])
    fd = (float(_UPPER(belief, s, L + step)) - float(_UPPER(belief, s, L - step))) / (2 * h)
    np.testing.assert_allclose(dL[0, 0], fd, rtol=1e-4, atol=1e-4)


def test_bad_arguments_are_named(uniform):
    p = within(uniform, 1.0)
    with pytest.raises(mr.MomriskError, match=r"no \[state\] table"):
        mr.advanced.LocalModel(dataclasses.replace(uniform, state=None), D)
    with pytest.raises(mr.MomriskError, match="method must be one of 'canonical', 'fitted', 'paper'"):
        mr.advanced.LocalModel(p, D, method="atlas")
    with pytest.raises(mr.MomriskError, match="grid must be an integer >= 2"):
        mr.advanced.LocalModel(p, D, grid=1)
    two = dataclasses.replace(p, constraints=p.constraints * 2)
    with pytest.raises(mr.MomriskError, match="it takes one"):
        mr.advanced.LocalModel(two, D)
    with pytest.raises(mr.MomriskError, match="state must have shape"):
        mr.advanced.LocalModel(p, 4, grid=4, method="paper").bounds(jnp.zeros(3))


def test_out_of_range_inputs_are_data(local, belief):
    b = local.bounds(jnp.asarray([1.5, 0.0]))
    assert pair(b).tolist() == [0.0, 1.0]
    assert int(b.result._value) == int(mr.RESULTS.state_outside_workspace._value)
    b = belief.bounds(jnp.zeros(2), 2 * L0)
    assert pair(b).tolist() == [0.0, 1.0]
    assert int(b.result._value) == int(mr.RESULTS.sqrt_cov_above_bound._value)


@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x=st.floats(0.15, 0.6), angle=st.floats(0.0, 2 * np.pi))
def test_bounds_bracket_the_truth_anywhere_near_the_obstacle(local, fns, x, angle):
    s = x * np.array([np.cos(angle), np.sin(angle)])
    t = truth("uniform", s)
    lo, up = pair(fns[0](local, jnp.asarray(s)))
    assert lo - TOL <= t <= up + TOL, (s, lo, t, up)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(a=st.floats(-1.5, 1.5), width=st.floats(0.0, 3.0), grid=st.sampled_from([2, 5, 16, 64]))
def test_squeezing_onto_the_grid_keeps_z_in_range_and_k_in_its_interval(a, width, grid):
    # The bounds' affine maps (`_squeezed`), checked on their defining properties for
    # K(s) = [a, b] anywhere: psi([-1, 1]) inside [-1, 1]; for the upper bound
    # psi(K(s) & [-1, 1]) inside the grid interval J it is applied with, for the lower
    # bound psi(z) in J exactly where z is in K(s); and the map exact (K(s)'s end onto
    # the grid) or the identity.
    from momrisk_jax._chebyshev import lobatto_points
    from momrisk_jax._local import _grid_intervals, _squeezed

    b = a + width
    g = lobatto_points(grid)
    upper, inner = _grid_intervals(jnp.asarray(a), jnp.asarray(b), jnp.asarray(g))
    z = np.linspace(-1.0, 1.0, 401)
    lo, hi = np.clip(a, -1, 1), np.clip(b, -1, 1)
    z = np.unique(np.concatenate([z, [lo, hi]]))
    in_k = (z >= lo) & (z <= hi)
    slack = 4 * EPS
    for is_inner, (rows, cols, _) in ((False, upper), (True, inner)):
        psi = np.asarray(_squeezed(jnp.asarray(z), jnp.asarray(a), jnp.asarray(b), rows, cols, jnp.asarray(g), is_inner))
        assert np.all(np.isfinite(psi))
        for k in range(len(rows)):
            i, j = int(rows[k]), int(cols[k])
            assert psi[k].min() >= -1 - slack and psi[k].max() <= 1 + slack
            # Affine, increasing, and a contraction.
            slope = 0.5 * (psi[k][-1] - psi[k][0])
            assert 0 < slope <= 1 + 1e-12
            np.testing.assert_allclose(psi[k], psi[k][0] + slope * (z + 1), rtol=0, atol=slack)
            in_j = (psi[k] >= g[i] - slack) & (psi[k] <= g[j] + slack)
            if not is_inner:
                assert np.all(in_j[in_k]), (k, i, j)
            elif i < j:
                # The lower bound counts z with psi(z) in J: only z in K(s) (to rounding at its ends).
                strictly_in_j = (psi[k] >= g[i] + slack) & (psi[k] <= g[j] - slack)
                assert np.all(in_k[strictly_in_j]), (k, i, j)
            # Where the interval's other end is the grid's own, K(s)'s end lands on the grid.
            if i == 0 and 0 < j < grid:
                assert psi[k][z == hi][0] == pytest.approx(g[j], abs=slack)
            if j == grid and 0 < i < grid:
                assert psi[k][z == lo][0] == pytest.approx(g[i], abs=slack)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(a=st.floats(-1.5, 1.5), width=st.floats(0.0, 3.0), grid=st.sampled_from([2, 5, 16, 64]), seed=st.integers(0, 2**16))
def test_the_upper_squeezes_are_those_of_every_interval(a, width, grid, seed):
    # `_upper_squeezed` computes four of the upper bound's eight laws and takes the
    # rest from them or from the identity: it must give what squeezing every interval
    # on its own (`_squeezed`, then the moments) gives, wherever K(s) lies.
    from momrisk_jax._chebyshev import lobatto_points

    rng = np.random.default_rng(seed)
    d = 12
    z = jnp.asarray(np.clip(rng.normal(rng.uniform(-1, 1), 0.3, 40), -1.0, 1.0))
    w = jnp.asarray(rng.dirichlet(np.ones(40)))
    g = jnp.asarray(lobatto_points(grid))
    got, every = _both_squeezes(z, w, jnp.asarray(a), jnp.asarray(a + width), g, d)
    np.testing.assert_allclose(got, every, rtol=0, atol=8 * EPS)


@functools.partial(jax.jit, static_argnums=5)
def _both_squeezes(z, w, a, b, g, d):
    from momrisk_jax._local import _grid_intervals, _squeezed, _upper_squeezed
    from momrisk_jax._moments import _weighted_moments

    (rows, cols, _), _ = _grid_intervals(a, b, g)
    moments_of = jax.vmap(lambda x: _weighted_moments(x, w, d))
    every = moments_of(_squeezed(z, a, b, rows, cols, g))
    return _upper_squeezed(_weighted_moments(z, w, d), moments_of, z, a, b, rows, cols, g), every
