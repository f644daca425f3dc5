"""z-moments against closed forms and independent high-order quadrature, up to d = 200."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from numpy.polynomial import chebyshev as C

import momrisk_jax as mr
from momrisk_jax import _moments
from momrisk_jax._moments import _clenshaw, _weighted_moments

EPS = np.finfo(np.float64).eps


def _even_integrals(k):
    # (1/2) * integral of T_k over [-1, 1]: 1/(1 - k^2) for even k, 0 for odd k.
    k = np.asarray(k, dtype=float)
    return np.where(k % 2 == 0, 1.0 / np.where(k == 1, 1.0, 1.0 - k**2), 0.0)


def test_uniform_identity_closed_form():
    d = 200
    m = mr.advanced.z_moments(mr.parse_polynomial("x"), {"x": mr.uniform(-1, 1)}, d)
    np.testing.assert_allclose(m, _even_integrals(np.arange(d + 1)), atol=100 * EPS)


def test_square_closed_form():
    # T_k(2 x^2 - 1) = T_2k(x), so E[T_k(z)] = E[T_2k(x)] for x ~ U[-1, 1].
    d = 200
    m = mr.advanced.z_moments(mr.parse_polynomial("2*x^2 - 1"), {"x": mr.uniform(-1, 1)}, d)
    np.testing.assert_allclose(m, _even_integrals(2 * np.arange(d + 1)), atol=100 * EPS)


def test_folded_sum_matches_triangular_density():
    # z = (x + y)/2 with x, y ~ U[-1, 1] has density 1 - |z| on [-1, 1]. Two separable
    # parts: the folded (Lobatto-compressed) path. Reference: exact integration of the
    # Chebyshev series T_k(z) (1 - |z|) on each half with numpy.polynomial.
    d = 200
    m = mr.advanced.z_moments(mr.parse_polynomial("0.5*x + 0.5*y"), {"x": mr.uniform(-1, 1), "y": mr.uniform(-1, 1)}, d)
    ref = []
    for k in range(d + 1):
        tk = np.eye(k + 1)[k]
        right = C.chebint(C.chebmul(tk, [1.0, -1.0]), lbnd=0.0)  # (1 - z) on [0, 1]
        left = C.chebint(C.chebmul(tk, [1.0, 1.0]), lbnd=-1.0)  # (1 + z) on [-1, 0]
        ref.append(C.chebval(1.0, right) + C.chebval(0.0, left))
    np.testing.assert_allclose(m, ref, atol=1e-12)


def _example1_reference(d, c, h):
    # Full tensor rule straight from scipy, 20 more nodes per variable than needed,
    # T_k by numpy: no folding, no compression, no JAX.
    x1, w1 = scipy.special.roots_legendre(2 * d + 20)
    x2, w2 = scipy.special.roots_legendre(d + 20)
    q, wq = scipy.special.roots_jacobi(d // 2 + 20, 3.0, 3.0)
    x1, w1 = 0.5 * x1, w1 / 2
    x2, w2 = -0.65 + 0.15 * x2, w2 / 2
    q, wq = 0.5 * (q + 1), wq / wq.sum()
    ref = np.zeros(d + 1)
    for a, wa in zip(x1, w1):
        z = (-(a**4) + 0.5 * a**2 - 0.5 * x2[:, None] ** 2 + 0.1 * q[None, :] - c) / h
        ref += (wa * w2[:, None] * wq[None, :]).ravel() @ C.chebvander(z.ravel(), d)
    return ref


EX1 = "-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q"
EX1_VARS = {"x1": mr.uniform(-0.5, 0.5), "x2": mr.uniform(-0.8, -0.5), "q": mr.beta(4, 4)}


@pytest.mark.parametrize("d", [20, 88, 200])
def test_example1_against_full_tensor_reference(d):
    poly = mr.parse_polynomial(EX1)
    lo, hi = mr.advanced.enclosure(poly, {v: (x.low, x.high) for v, x in EX1_VARS.items()})
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    m = mr.advanced.z_moments(poly, EX1_VARS, d, center=c, halfwidth=h)
    np.testing.assert_allclose(m, _example1_reference(d, c, h), atol=1e-12)
    assert np.all(np.abs(m) <= 1 + 1e-12)


def test_monomial_route_is_unstable_where_ours_is_not():
    # The paper's route: monomial moments E[z^k], then the change to the Chebyshev
    # basis, whose coefficients grow like 2^k. With z scaled onto [-1, 1] it loses all
    # accuracy by d ~ 60 on Example 1 in float64; the recurrence at the nodes does not.
    d = 70
    poly = mr.parse_polynomial(EX1)
    lo, hi = mr.advanced.enclosure(poly, {v: (x.low, x.high) for v, x in EX1_VARS.items()})
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    m = np.asarray(mr.advanced.z_moments(poly, EX1_VARS, d, center=c, halfwidth=h))
    ref = _example1_reference(d, c, h)
    x1, w1 = scipy.special.roots_legendre(2 * d + 20)
    x2, w2 = scipy.special.roots_legendre(d + 20)
    q, wq = scipy.special.roots_jacobi(d // 2 + 20, 3.0, 3.0)
    a, b, r = 0.5 * x1[:, None, None], -0.65 + 0.15 * x2[None, :, None], 0.5 * (q[None, None, :] + 1)
    z = (-(a**4) + 0.5 * (a**2 - b**2) + 0.1 * r - c) / h
    w = (w1[:, None, None] / 2) * (w2[None, :, None] / 2) * (wq / wq.sum())[None, None, :]
    mono = np.array([np.sum(w * z**k) for k in range(d + 1)])
    via_monomials = np.array([C.cheb2poly(np.eye(k + 1)[k]) @ mono[: k + 1] for k in range(d + 1)])
    assert np.abs(m - ref).max() < 1e-12
    assert np.abs(via_monomials - ref).max() > 1e-2


def test_discrete_and_moments_distributions():
    # z = x * y + y with x discrete and y given by the raw moments of U[0, 1].
    k = np.arange(12)  # raw moments beyond ~12 are too ill-conditioned for any float64 rule
    y = mr.from_moments(1.0 / (k + 1), 0.0, 1.0)
    x = mr.discrete([-1.0, 0.5, 2.0], [0.2, 0.3, 0.5])
    d = 9
    poly = mr.parse_polynomial("0.25*x*y + 0.25*y")
    m = mr.advanced.z_moments(poly, {"x": x, "y": y}, d)
    yl, wl = scipy.special.roots_legendre(40)
    yl, wl = 0.5 * (yl + 1), wl / 2
    ref = sum(wx * (wl @ C.chebvander(0.25 * vx * yl + 0.25 * yl, d)) for vx, wx in zip([-1.0, 0.5, 2.0], [0.2, 0.3, 0.5]))
    np.testing.assert_allclose(m, ref, atol=1e-12)


def test_moments_distribution_too_short_is_a_clear_error():
    y = mr.from_moments([1.0, 0.5, 1 / 3, 0.25, 0.2], 0.0, 1.0)
    with pytest.raises(mr.MomriskError, match="variables.y"):
        mr.advanced.z_moments(mr.parse_polynomial("y"), {"y": y}, 10)


def test_undefined_variable_is_a_clear_error():
    with pytest.raises(mr.MomriskError, match="undefined variable"):
        mr.advanced.z_moments(mr.parse_polynomial("x + y"), {"x": mr.uniform(0, 1)}, 5)


def test_jit_vmap_and_grad_of_shifted_moments():
    # Shifted plan: x = s + w, w ~ U[-0.1, 0.1], s in [-0.4, 0.4]; compare jit, vmap,
    # the eager loop, and a central finite difference of one moment.
    d = 30
    poly = mr.parse_polynomial("x^3 - 0.5*x + 0.2*q")
    variables = {"x": mr.uniform(-0.1, 0.1), "q": mr.beta(2, 3)}
    plan = mr.advanced.plan_moments(poly, variables, d, box={"x": (-0.5, 0.5), "q": (0.0, 1.0)})
    lo, hi = plan.low, plan.high
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    f = lambda s: plan.moments(c, h, {"x": s})
    states = jnp.linspace(-0.4, 0.4, 7)
    eager = np.stack([np.asarray(f(s)) for s in states])
    np.testing.assert_allclose(jax.jit(jax.vmap(f))(states), eager, atol=1e-14)
    np.testing.assert_allclose(jax.jit(f)(states[2]), eager[2], atol=1e-14)
    # Independent truth at one state: a direct tensor rule with numpy.
    xs, ws = scipy.special.roots_legendre(60)
    qs, wq = scipy.special.roots_jacobi(40, 2.0, 1.0)
    xs, ws, qs, wq = 0.1 * xs, ws / 2, 0.5 * (qs + 1), wq / wq.sum()
    s0 = float(states[2])
    z = ((s0 + xs[:, None]) ** 3 - 0.5 * (s0 + xs[:, None]) + 0.2 * qs[None, :] - c) / h
    np.testing.assert_allclose(eager[2], (ws[:, None] * wq[None, :]).ravel() @ C.chebvander(z.ravel(), d), atol=1e-13)
    step = np.sqrt(EPS) * 0.4
    k = 7
    g = jax.grad(lambda s: f(s)[k])(0.1)
    fd = (f(0.1 + step)[k] - f(0.1 - step)[k]) / (2 * step)
    assert abs(g - fd) < 1e-6 * max(1.0, abs(g))


@pytest.mark.parametrize(("mixing", "unroll"), [("full", None), ("diag", None), ("diag", 16)])
def test_expectation_of_a_belief(mixing, unroll, monkeypatch):
    # x = s + L xi: a full L makes one mixed part in (xi1, xi2), a diagonal one two
    # parts, so `Expectation` runs its nodal path (one group) or its moments (two);
    # with two above `_UNROLL` orders (here lowered to 16) the nodal path again.
    if unroll is not None:
        monkeypatch.setattr(_moments, "_UNROLL", unroll)
    # Truth: the moments at the groups' own Gauss nodes by numpy's chebvander,
    # contracted with the tensor; and the plain moments of the whole plan.
    d = 24
    poly = mr.parse_polynomial("-x1^4 + 0.5*x1^2 - 0.5*x2^2 + 0.1*q")
    xi = mr.truncated_normal(0.0, 1.0, -4.0, 4.0)
    variables = {"xi1": xi, "xi2": xi, "q": mr.beta(4.0, 4.0)}
    mix = {"x1": ("xi1",), "x2": ("xi1", "xi2")} if mixing == "full" else {"x1": ("xi1",), "x2": ("xi2",)}
    box = {"x1": (-0.6, 0.6), "x2": (-0.9, -0.1), "q": (0.0, 1.0)}
    plan = mr.advanced.plan_moments(poly, variables, d, box, mixing=mix, moving=("x1", "x2"))
    c, h = 0.5 * (plan.low + plan.high), 0.5 * (plan.high - plan.low)
    rng = np.random.default_rng(5)
    coeffs = rng.normal(size=(2, d + 1)) / (1 + np.arange(d + 1)) ** 2
    e = plan.expectation(coeffs, c, h)
    assert e.nodal == (mixing == "full" or unroll is not None) and len(e.groups) == (1 if mixing == "full" else 2)

    def inputs(s, L):
        loadings = {"x1": L[0, :1], "x2": L[1] if mixing == "full" else L[1, 1:]}
        return {"x1": s[0], "x2": s[1]}, loadings

    def numpy_truth(s, L):
        shifts, loadings = inputs(s, L)
        out = np.asarray(e.tensor)
        for g, (cg, hg) in reversed(list(zip(e.groups, e.scalings))):
            vals, w = (np.asarray(a) for a in g.parts[0].points(shifts, loadings))
            out = out @ (w @ C.chebvander((vals - cg) / hg, g.degree))
        return out

    f = lambda s, L: e(*inputs(s, L))
    L0 = np.array([[0.04, 0.0], [0.02, 0.03]]) if mixing == "full" else np.diag([0.04, 0.03])
    states = jnp.asarray(rng.uniform([-0.5, -0.8], [0.5, -0.2], size=(5, 2)))
    values = jax.jit(jax.vmap(f, in_axes=(0, None)))(states, jnp.asarray(L0))
    for s, v in zip(states, values):
        np.testing.assert_allclose(v, numpy_truth(s, L0), rtol=0, atol=50 * EPS)
        exact = coeffs @ np.asarray(plan.moments(c, h, *inputs(s, L0)))
        assert np.abs(v - exact).max() <= e.truncation + 1e-13
    # Derivatives in the state and in L: grad (reverse), jacfwd and central differences.
    s0, L0 = states[1], jnp.asarray(L0)
    # Eagerly too (once: op by op it is slow), then compiled for the differences.
    np.testing.assert_allclose(f(s0, L0), values[1], rtol=0, atol=50 * EPS)
    fj = jax.jit(f)
    for i in range(2):
        gs, gL = jax.jit(jax.grad(lambda s, L: f(s, L)[i], argnums=(0, 1)))(s0, L0)
        fs, fL = jax.jit(jax.jacfwd(lambda s, L: f(s, L)[i], argnums=(0, 1)))(s0, L0)
        np.testing.assert_allclose(fs, gs, rtol=0, atol=1e-13)
        np.testing.assert_allclose(fL, gL, rtol=0, atol=1e-13)
        for k in range(2):
            step = np.sqrt(EPS) * 0.5
            ds = jnp.zeros(2).at[k].set(step)
            fd = (fj(s0 + ds, L0)[i] - fj(s0 - ds, L0)[i]) / (2 * step)
            assert abs(gs[k] - fd) < 1e-7 * max(1.0, abs(gs[k]))
        step = np.sqrt(EPS) * 0.02
        dL = jnp.zeros((2, 2)).at[1, 1].set(step)
        fd = (fj(s0, L0 + dL)[i] - fj(s0, L0 - dL)[i]) / (2 * step)
        assert abs(gL[1, 1] - fd) < 1e-6 * max(1.0, abs(gL[1, 1]))
    # The model's own arrays (the tensor, a rule's weights): as autodiff of the moments path.
    shifts, loadings = inputs(s0, L0)
    plain = lambda m: m.contract(m.vectors(shifts, loadings))[0]
    for where in (lambda m: m.tensor, lambda m: m.groups[0].parts[0].weights[0]):
        g_new = jax.grad(lambda a: eqx.tree_at(where, e, a)(shifts, loadings)[0])(where(e))
        g_old = jax.grad(lambda a: plain(eqx.tree_at(where, e, a)))(where(e))
        np.testing.assert_allclose(g_new, g_old, rtol=0, atol=1e-13)


@pytest.mark.parametrize("d", [0, 1, 23, 200])  # the fused reduction, and its blocks (a scan) above _UNROLL
def test_weighted_moments_against_numpy(d):
    # The moments, their derivatives (the fused path's own jvp, in both modes) and a
    # second derivative, against numpy's Vandermonde matrix and the closed forms
    # d mu_k / d z_i = w_i T_k'(z_i), d mu_k / d w_i = T_k(z_i).
    rng = np.random.default_rng(d)
    z, w = rng.uniform(-1, 1, size=47), rng.uniform(0, 1, size=47)
    size = (d + 1) * w.sum()
    V = C.chebvander(z, d)
    np.testing.assert_allclose(jax.jit(_weighted_moments, static_argnums=2)(z, w, d), w @ V, rtol=0, atol=size * EPS)
    batch = jax.jit(jax.vmap(lambda y: _weighted_moments(y, w, d)))(np.stack([z, -z]))
    np.testing.assert_allclose(batch[1], w @ C.chebvander(-z, d), rtol=0, atol=size * EPS)
    slopes = np.stack([C.chebval(z, C.chebder(np.eye(d + 1)[k])) if k else np.zeros_like(z) for k in range(d + 1)])
    c = rng.normal(size=d + 1)
    f = lambda z, w: c @ _weighted_moments(z, w, d)
    gz, gw = jax.grad(f, argnums=(0, 1))(z, w)
    tol = (d + 1) ** 3 * EPS * np.abs(c).sum()
    np.testing.assert_allclose(gz, w * (c @ slopes), rtol=0, atol=tol)
    np.testing.assert_allclose(gw, V @ c, rtol=0, atol=tol)
    np.testing.assert_allclose(jax.jacfwd(f)(z, w), gz, rtol=0, atol=tol)
    # d^2 (c . mu) / dz_i dw_i = (c . T'(z_i)): the mixed second derivative's diagonal.
    mixed = jax.jacfwd(jax.grad(f), argnums=1)(z, w)
    np.testing.assert_allclose(np.diag(mixed), c @ slopes, rtol=0, atol=tol)


@pytest.mark.parametrize("e", [20, 200])  # unrolled, and the scan above _UNROLL
def test_clenshaw_against_numpy(e):
    rng = np.random.default_rng(e)
    coeffs = rng.normal(size=(3, e + 1))
    theta = rng.uniform(0.01, np.pi - 0.01, size=(4, 50))
    x = np.cos(theta)
    t = jax.jit(_clenshaw)(x, coeffs)
    u = jax.jit(lambda x, c: _clenshaw(x, c, second_kind=True))(x, coeffs)
    assert t.shape == u.shape == (3, 4, 50)
    j = np.arange(e + 1)
    u_ref = np.einsum("rj,abj->rab", coeffs, np.sin((j + 1) * theta[..., None]) / np.sin(theta[..., None]))
    # Rounding of Clenshaw's recurrence: O(e) times sum |c| for T (every |T_j| <= 1),
    # O(e^2) times it for U (|U_j| <= j + 1).
    for i in range(3):
        size = np.abs(coeffs[i]).sum()
        np.testing.assert_allclose(t[i], C.chebval(x, coeffs[i]), rtol=0, atol=e * EPS * size)
        np.testing.assert_allclose(u[i], u_ref[i], rtol=0, atol=e**2 * EPS * size)
    # Under vmap over the points, the same.
    vmapped = jax.jit(jax.vmap(lambda y: _clenshaw(y, coeffs), out_axes=1))(x)
    np.testing.assert_allclose(vmapped, t, rtol=0, atol=e * EPS * np.abs(coeffs).sum())
