"""CI subset of the validity campaign (`python -m tests.campaign` runs the full one).

Fifty seeded random problems (case `i` is `draw_case(CI_SEED, i)`; reproduce one
with `python -m tests.campaign --seed 7 --only i`), with degrees kept to
{10, 20, 40} so that the certificate solves stay fast, checked exactly like the
campaign: the certified bounds must bracket the independent truth within the
truth's own error. The truth machinery itself is tested first, against closed
forms.
"""

import math

import numpy as np
import pytest
import scipy.special
import scipy.stats

from tests.campaign import (
    CHECK_SAMPLES,
    TruthDist,
    _wilson,
    check_bounds,
    draw_case,
    monte_carlo,
    prob_1d,
    run_case,
    truth,
)

CI_SEED = 7
CI_DEGREES = (10, 20, 40)
EPS = np.finfo(np.float64).eps


# --- the truth machinery against closed forms ---------------------------------------


def test_prob_1d_cubic_against_roots_by_hand():
    # x^3 - x in [0, 0.2] for x ~ U(-1.5, 1.5): pieces between the roots of x^3 - x - 0.2
    # and x^3 - x, the latter at -1, 0, 1.
    c = np.array([0.0, -1.0, 0.0, 1.0])
    r = np.sort(np.roots([1.0, 0.0, -1.0, -0.2]).real)
    pieces = [(-1.0, r[0]), (r[1], 0.0), (1.0, r[2])]
    expected = sum(b - a for a, b in pieces) / 3.0
    got = prob_1d([(c, 0.0, 0.2, 0.0)], TruthDist("uniform", -1.5, 1.5))
    assert got == pytest.approx([expected, expected], abs=1e-14)


# The support: across the mean, in either tail, and 40-79 std out (where a difference of
# plain CDFs underflows to 0 / 0).
@pytest.mark.parametrize("mean,std,lo,hi", [(0.3, 0.2, -1.0, 2.0), (3.0, 0.5, -1.0, 1.0), (-3.0, 0.4, -1.0, 1.0),
                                            (-2.0, 0.025, 0.0, 0.1), (2.0, 0.05, -2.0, -0.1)])
def test_truncnorm_cdf_and_ppf_match_scipy_stats(mean, std, lo, hi):
    t = TruthDist("truncnorm", lo, hi, mean=mean, std=std)
    ref = scipy.stats.truncnorm((lo - mean) / std, (hi - mean) / std, loc=mean, scale=std)
    x, u = np.linspace(lo, hi, 11), np.linspace(0.01, 0.99, 11)
    assert np.abs(t.cdf(x) - ref.cdf(x)).max() < 1e-12
    assert np.abs(t.ppf(u) - ref.ppf(u)).max() < 1e-12


def test_quadrature_truth_of_a_sum_of_uniforms():
    # P(x + y <= t) = t^2 / 2 for x, y ~ U(0, 1), t <= 1.
    p = {(1, 0): 1.0, (0, 1): 1.0}
    dists = [TruthDist("uniform", 0.0, 1.0)] * 2
    t = truth([(p, -1.0, 0.7, 0.0)], dists, seed=0)
    assert t["method"] == "quadrature"
    assert abs(t["strict"] - 0.245) <= t["tol"] and abs(t["loose"] - 0.245) <= t["tol"]


def test_quadrature_finds_a_narrow_window_in_the_outer_variable():
    # The mass sits where x is within 1e-5 of 0.5 (a constraint in x alone) and
    # y < 0.3: 2e-5 * 0.3.
    p1 = {(1, 0): 1.0}
    p2 = {(0, 1): 1.0, (1, 0): 0.0}
    dists = [TruthDist("uniform", 0.0, 1.0)] * 2
    t = truth([(p1, 0.5 - 1e-5, 0.5 + 1e-5, 0.0), (p2, -1.0, 0.3, 0.0)], dists, seed=0)
    assert abs(t["strict"] - 6e-6) <= t["tol"] + 1e-15


def test_quadrature_finds_a_small_blob_at_an_interior_maximum():
    # 1 - (x - 0.5)^2 - (y - 0.5)^2 >= 1 - r^2 is a disc of radius r = 1e-3 inside the unit
    # square: no constraint in one variable alone, so only the tangency points locate it.
    r = 1e-3
    p = {(0, 0): 0.5, (1, 0): 1.0, (2, 0): -1.0, (0, 1): 1.0, (0, 2): -1.0}
    dists = [TruthDist("uniform", 0.0, 1.0)] * 2
    t = truth([(p, 1.0 - r * r, 2.0, 0.0)], dists, seed=0)
    assert abs(t["strict"] - math.pi * r * r) <= t["tol"] + 1e-12


def test_exact_truth_with_a_gaussian_on_the_whole_line():
    # z^2 <= 1 for z ~ N(0, 1).
    t = prob_1d([(np.array([0.0, 0.0, 1.0]), -1.0, 1.0, 0.0)], TruthDist("normal", -math.inf, math.inf))
    assert t == pytest.approx([scipy.stats.norm.cdf(1) - scipy.stats.norm.cdf(-1)] * 2, abs=1e-15)


def test_truth_in_a_far_tail_and_for_a_one_sided_set():
    # t ~ N(0, 1) given [30, 31]: P(t <= 30.05) in closed form from log_ndtr, and the
    # one-sided constraint t <= 30.05 (lower = -inf) gives the same.
    log_s = scipy.special.log_ndtr
    truth_value = -math.expm1(log_s(-30.05) - log_s(-30.0)) / -math.expm1(log_s(-31.0) - log_s(-30.0))
    d = TruthDist("truncnorm", 30.0, 31.0, mean=0.0, std=1.0)
    c = np.array([0.0, 1.0])
    for lo in (30.0, -math.inf):
        assert prob_1d([(c, lo, 30.05, 0.0)], d) == pytest.approx([truth_value] * 2, abs=1e-12)
    # Its sampler stays on the law (the ndtr-difference form collapsed onto an end).
    x = d.sample(np.random.default_rng(0), 20_000)
    assert scipy.stats.kstest(x, scipy.stats.truncnorm(30.0, 31.0).cdf).pvalue > 1e-4


def test_special_classes_leave_the_other_cases_as_they_were():
    # The issue-11 classes are picked by a generator of their own: an ordinary index
    # draws the same problem with the classes switched off.
    from tests.campaign import SPECIAL_CLASSES, special_class

    seen = set()
    for index in range(40):
        cls = special_class(CI_SEED, index)
        seen.add(cls)
        if cls is None:
            assert draw_case(CI_SEED, index).describe() == draw_case(CI_SEED, index, special=False).describe()
    assert None in seen and len(seen) >= 3 and seen <= {None, *SPECIAL_CLASSES}


def test_wilson_interval_covers_and_is_exact_at_the_ends():
    assert _wilson(0, 1000) == (0.0, pytest.approx(25 / 1025))
    assert _wilson(1000, 1000)[1] == 1.0
    lo, hi = _wilson(500, 10_000)
    se = math.sqrt(0.05 * 0.95 / 10_000)
    assert lo < 0.05 - 4.5 * se and hi > 0.05 + 4.5 * se


def test_monte_carlo_truth_is_seeded_and_brackets_the_exact_value():
    p = {(1, 0, 0): 1.0, (0, 1, 0): 1.0, (0, 0, 1): 1.0}
    dists = [TruthDist("uniform", 0.0, 1.0)] * 3
    a = monte_carlo([(p, -1.0, 1.0, 0.0)], dists, CHECK_SAMPLES, seed=3)
    b = monte_carlo([(p, -1.0, 1.0, 0.0)], dists, CHECK_SAMPLES, seed=3)
    assert a == b
    assert a["strict"] <= 1 / 6 <= a["loose"]  # P(x + y + z <= 1) = 1/6


def test_check_bounds_flags_what_it_should():
    t = {"strict": 0.3, "loose": 0.3 + 1e-12, "tol": 1e-9, "method": "exact"}
    assert check_bounds(0.2, 0.4, t) is None
    assert check_bounds(0.3 + 5e-10, 0.3 + 5e-10, t) is None  # inside tol
    assert "lower" in check_bounds(0.31, 0.4, t)
    assert "upper" in check_bounds(0.1, 0.29, t)
    assert "not ordered" in check_bounds(0.4, 0.2, t)
    assert "non-finite" in check_bounds(math.nan, 0.5, t)


# --- the seeded cases ----------------------------------------------------------------


def assert_brackets(case, label: str, results) -> None:
    """Every evaluation built, its truth computed, the bounds bracket it, and the truth agrees with its own Monte Carlo."""
    assert results and not any(r.skipped for r in results)
    for r in results:
        where = f"{label} {case.describe()} evaluation {r.evaluation}"
        assert r.error is None, f"{where}: {r.error}"
        assert r.truth_error is None, f"{where}: the truth failed: {r.truth_error}"
        assert r.invalid is None, f"{where}: {r.invalid}"
        # The truth agrees with its own Monte Carlo cross-check (tests the truth, too).
        assert not r.truth_disagrees, f"{where}: truth {r.truth} vs check {r.check}"


# The library's default configuration (`risk_model` with no options: per-state scaling and
# the shipped canonical certificates for a state and one constraint, else one scaling with
# fitted ones), as a user gets it, on the first seeded cases at two shipped degrees; and
# the paper's global model, cheap to build, on fifty.
# Each builds in seconds at these shipped degrees (cases 1, 3 and 10 were the slow tier's
# while the default fitted its certificates: 7-14 s now, a minute or more then).
DEFAULT_DEGREES = (12, 20)
_SLOW_DEFAULT = ()


@pytest.mark.parametrize("index", [pytest.param(i, marks=pytest.mark.slow) if i in _SLOW_DEFAULT else i for i in range(12)])
def test_the_default_models_bounds_bracket_the_truth(index):
    case = draw_case(CI_SEED, index, degrees=DEFAULT_DEGREES)
    assert_brackets(case, "default model", run_case(case))


@pytest.mark.parametrize("index", range(50))
def test_random_problem_bounds_bracket_the_truth(index, monkeypatch):
    monkeypatch.setenv("MOMRISK_CAMPAIGN_MODEL", "risk")
    monkeypatch.setenv("MOMRISK_CAMPAIGN_METHOD", "paper")
    case = draw_case(CI_SEED, index, degrees=CI_DEGREES)
    assert_brackets(case, "paper global model", run_case(case))


# LocalModel on the seeded cases it takes (a state and one constraint), at low degrees:
# its own scaling, grid certificates and squeezes against the same truths.
LOCAL_DEGREES = (10, 20)
LOCAL_CASES = [
    i for i in range(120)
    if (lambda c: bool(c.state_vars) and len(c.constraints) == 1)(draw_case(CI_SEED, i, degrees=LOCAL_DEGREES))
][:6]


@pytest.mark.parametrize("index", LOCAL_CASES)
def test_local_model_bounds_bracket_the_truth(index, monkeypatch):
    # The paper's certificates: the build needs no laws.
    monkeypatch.setenv("MOMRISK_CAMPAIGN_MODEL", "local")
    monkeypatch.setenv("MOMRISK_CAMPAIGN_METHOD", "paper")
    case = draw_case(CI_SEED, index, degrees=LOCAL_DEGREES)
    assert_brackets(case, "LocalModel", run_case(case))


def test_build_warnings_are_recorded_and_counted_not_hidden(monkeypatch):
    # A build that warns (as a certificate solve that falls back to its neighbours
    # does) still has its bounds checked, and the summary says what it warned.
    import warnings

    import tests.campaign as campaign

    build = campaign.build_model

    def warning_build(case, cache=None):
        warnings.warn("grid interval (3, 9): solver failed, filled from its neighbours", UserWarning)
        return build(case, cache)

    monkeypatch.setattr(campaign, "build_model", warning_build)
    monkeypatch.setenv("MOMRISK_CAMPAIGN_MODEL", "risk")
    case = draw_case(CI_SEED, 0, degrees=CI_DEGREES)
    results = run_case(case)
    assert results[0].build_warnings == ("UserWarning: grid interval (3, 9): solver failed, filled from its neighbours",)
    assert all(r.error is None and r.invalid is None for r in results)
    said = campaign.summarise(results, 0.0)["build_warnings"]
    assert said == {"UserWarning: grid interval (3, 9): solver failed, filled from its neighbours": 1}
    assert "build warnings      1" in campaign.format_summary({**campaign.summarise(results, 0.0), "cpu_s": {}})
