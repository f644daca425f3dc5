"""The paper's three problems: independent true risks, bracketing at every degree, Table I."""

import numpy as np
import pytest
import scipy.integrate
import scipy.stats

import momrisk_jax as mr

PROBLEMS = "examples/problems"
SQRT2 = 2**0.5


def true_risk_illustrative():
    # P(-0.8 <= x - q <= 0), x ~ U[-0.5, 0.5], q ~ Beta(3 - sqrt2, 3 + sqrt2):
    # given q, the x-probability is the length of [q - 0.8, q] within [-0.5, 0.5].
    fq = scipy.stats.beta(3 - SQRT2, 3 + SQRT2).pdf
    inner = lambda q: max(0.0, min(q, 0.5) - max(q - 0.8, -0.5))
    return scipy.integrate.quad(lambda q: fq(q) * inner(q), 0, 1, points=[0.3, 0.5], epsabs=1e-13, limit=400)[0]


def true_risk_example1():
    # E over (x1, x2) of P(-0.1 <= f + 0.1 q <= 0.2) = F_q((0.2 - f)/0.1) - F_q((-0.1 - f)/0.1).
    cdf = scipy.stats.beta(4, 4).cdf
    f = lambda x1, x2: -(x1**4) + 0.5 * (x1**2 - x2**2)
    g = lambda x2, x1: cdf((0.2 - f(x1, x2)) / 0.1) - cdf((-0.1 - f(x1, x2)) / 0.1)
    val, err = scipy.integrate.dblquad(g, -0.5, 0.5, -0.8, -0.5, epsabs=1e-11, epsrel=1e-11)
    return val / 0.3


def test_true_risks_match_the_paper():
    assert abs(true_risk_illustrative() - 0.70094) < 5e-6
    assert abs(true_risk_example1() - 0.32324) < 5e-6


@pytest.fixture(scope="module")
def illustrative():
    return mr.load_problem(f"{PROBLEMS}/illustrative.toml")


TABLE_I = {20: (0.401, 0.92), 30: (0.485, 0.879), 40: (0.511, 0.859), 50: (0.562, 0.822), 60: (0.586, 0.804), 66: (0.591, 0.798)}


@pytest.mark.parametrize("d", sorted(TABLE_I))
def test_table_one_reproduced_and_bracketing(illustrative, d):
    bounds = mr.advanced.RiskModel(illustrative, d, method="paper").bounds()
    lower, upper = bounds.lower, bounds.upper
    truth = true_risk_illustrative()
    assert lower <= truth <= upper
    pl, pu = TABLE_I[d]
    # Reproduce or beat the paper, within the precision it printed plus 0.015.
    assert lower >= pl - 0.015 and upper <= pu + 0.015


def test_example1_degree_88():
    bounds = mr.advanced.RiskModel.from_toml(f"{PROBLEMS}/example1.toml", method="paper").bounds()
    lower, upper = bounds.lower, bounds.upper
    assert lower <= true_risk_example1() <= upper
    assert lower >= 0.169 - 0.01 and upper <= 0.48 + 0.01


def test_example1_auto_scaling_is_tighter():
    p = mr.load_problem(f"{PROBLEMS}/example1.toml")
    auto = mr.Problem(variables=p.variables, constraints=p.constraints, degree=88, scaling="auto")
    bounds = mr.advanced.RiskModel(auto, method="paper").bounds()
    lower, upper = bounds.lower, bounds.upper
    truth = true_risk_example1()
    assert lower <= truth <= upper
    assert upper - lower < 0.1  # [0.291, 0.356]-like, against [0.17, 0.48] unscaled


def test_example2_degree_48():
    p = mr.load_problem(f"{PROBLEMS}/example2.toml")
    bounds = mr.advanced.RiskModel(p, method="paper").bounds()
    lower, upper = bounds.lower, bounds.upper
    # Independent truth: seeded Monte Carlo of the 4-D integral with numpy (q integrated
    # out exactly: given f(x), P(f - 1 <= q <= f - 0.84) for q ~ U[0, 0.1]).
    rng = np.random.default_rng(12345)
    n = 2_000_000
    x = {f"x{i}": rng.uniform(-0.4, 0.4, n) for i in (1, 2, 3)}
    fx = np.asarray(p.constraints[0].polynomial.evaluate({**x, "q": np.zeros(n)}))
    pq = np.clip(np.minimum(fx - 0.84, 0.1) - np.maximum(fx - 1.0, 0.0), 0.0, None) / 0.1
    est, se = pq.mean(), pq.std() / np.sqrt(n)
    assert abs(est - 0.51919) < 5 * se + 5e-5
    assert lower <= est + 5 * se and est - 5 * se <= upper
    assert lower >= 0.25 - 0.01 and upper <= 0.77 + 0.01


def test_the_quick_start_demo_brackets_the_truth():
    # `python -m examples.paper`, the quick start's first job, with a smaller Monte Carlo.
    from examples.paper import rows

    truths = {"illustrative": true_risk_illustrative(), "example1": true_risk_example1()}
    out = rows(n_samples=200_000, seed=1)
    assert [r["problem"] for r in out] == ["illustrative", "example1", "example2"]
    for r in out:
        truth = truths.get(r["problem"])
        # Example 2 has no closed form: its Monte Carlo, within 5 standard errors, stands in.
        lo_truth, hi_truth = (truth, truth) if truth is not None else (r["mc"] - 5 * r["mc_se"], r["mc"] + 5 * r["mc_se"])
        if truth is not None:
            assert abs(r["mc"] - truth) < 5 * r["mc_se"], r
        for key in ("paper", "defaults"):
            lower, upper = r[key]
            assert lower - 1e-12 <= lo_truth and hi_truth <= upper + 1e-12, (key, r)
        # The defaults (rigorous scaling, the atlas) are far tighter (2026-12-22: 0.48, 0.20 and 0.34 of the width).
        assert r["defaults"][1] - r["defaults"][0] < 0.6 * (r["paper"][1] - r["paper"][0]), r
