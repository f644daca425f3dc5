"""The one entry point: risk_model, its covers and certificate families, like=, the protocol.

Truths are closed forms: a state s on a line with uniform noise w ~ U(-h, h) and the
unsafe set l <= s + w <= u has risk |[l - s, u - s] ∩ [-h, h]| / 2h; without a state,
P(l <= w <= u) for the same w.
"""

import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momrisk_jax as mr

D = 12
H, LO, UP = 0.2, 0.3, 0.6
EPS = float(np.finfo(np.float64).eps)


def line_problem(state: bool = True, constraints: int = 1, lower: float = LO) -> mr.Problem:
    x = mr.parse_polynomial("x")
    cons = tuple(mr.Constraint(x, lower, UP) for _ in range(constraints))
    spec = mr.StateSpec(("x",), np.array([-1.0]), np.array([1.0])) if state else None
    return mr.Problem(variables={"x": mr.uniform(-H, H)}, constraints=cons, state=spec)


def truth(s: float) -> float:
    return max(0.0, min(UP - s, H) - max(LO - s, -H)) / (2 * H)


STATES = np.array([[0.05], [0.12], [0.2], [0.45], [0.75], [0.79], [0.95]])


@pytest.fixture(scope="module")
def default_model():
    return mr.risk_model(line_problem(), D)


@pytest.mark.parametrize(
    "cover, certificates",
    [(mr.Global(), mr.Paper()), (mr.Global(), mr.Fitted()), (mr.PerState(grid=16), mr.Paper())],
)
def test_every_cover_brackets_the_closed_form(cover, certificates):
    model = mr.risk_model(line_problem(), D, cover=cover, certificates=certificates)
    assert model.strategy[1] == certificates and type(model.strategy[0]) is type(cover)
    b = jax.jit(jax.vmap(model.bounds))(jnp.asarray(STATES))
    for s, lo, up in zip(STATES[:, 0], b.lower, b.upper):
        t = truth(s)
        # The bounds' own outward margins cover their rounding; 1e-12 covers the truth's.
        assert float(lo) - 1e-12 <= t <= float(up) + 1e-12, (s, float(lo), t, float(up))


def test_the_default_is_per_state_canonical_and_says_why(default_model):
    cover, certificates = default_model.strategy
    assert isinstance(cover, mr.PerState) and isinstance(certificates, mr.Canonical)
    info = default_model.describe()
    assert info["model"] == "LocalModel" and "per-state" in info["reason"].replace("each state", "per-state")
    assert info["notes"] == []
    for s in STATES:
        lo, up = default_model.bounds(jnp.asarray(s))  # Bounds unpacks to (lower, upper)
        assert float(lo) - 1e-12 <= truth(float(s[0])) <= float(up) + 1e-12


def test_the_default_certificates_are_canonical_only_where_shipped(tmp_path):
    # d = 8 is not shipped, nor is anything with no read-only directories: the default
    # certificates are then fitted to the problem's own laws, and the reason says so.
    for degree, cache in ((8, None), (D, mr.CertificateCache(tmp_path, read_only=()))):
        model = mr.risk_model(line_problem(), degree, cache=cache)
        assert isinstance(model.strategy[1], mr.Fitted)
        assert "no pack ships the canonical ones" in model.describe()["reason"]
    assert "shipped for d = 12" in mr.risk_model(line_problem(), D).describe()["reason"]


def test_the_default_is_tighter_than_the_paper_global_model(default_model):
    paper = mr.risk_model(line_problem(), D, cover=mr.Global(), certificates=mr.Paper())
    states = jnp.asarray(STATES)
    tight = jax.vmap(default_model.upper)(states)
    loose = jax.vmap(paper.upper)(states)
    # Never looser beyond rounding, and far tighter somewhere in the tail.
    assert np.all(np.asarray(tight) <= np.asarray(loose) + 1e-9)
    some = np.asarray(loose) > 0
    assert np.min(np.asarray(tight)[some] / np.asarray(loose)[some]) < 0.5


def test_eager_jit_and_vmap_agree(default_model):
    s = jnp.asarray(STATES[1])
    eager = default_model.bounds(s)
    jitted = jax.jit(default_model.bounds)(s)
    batched = jax.vmap(default_model.bounds)(jnp.asarray(STATES))
    tol = 64 * EPS
    assert abs(float(eager.lower) - float(jitted.lower)) <= tol and abs(float(eager.upper) - float(jitted.upper)) <= tol
    assert abs(float(batched.upper[1]) - float(eager.upper)) <= tol


def test_auto_cover_rule():
    auto = mr.AutoCover()
    cover, reason = auto.select(line_problem(state=False), mr.Fitted())
    assert isinstance(cover, mr.Global) and "no state" in reason
    cover, reason = auto.select(line_problem(constraints=2), mr.Fitted())
    assert isinstance(cover, mr.Global) and "2 constraints" in reason
    cover, _ = auto.select(line_problem(), mr.Fitted())
    assert isinstance(cover, mr.PerState)


def test_no_state_default_brackets_the_closed_form():
    model = mr.risk_model(line_problem(state=False, lower=0.1), D)
    assert isinstance(model.strategy[0], mr.Global)
    lo, up = model.bounds()
    t = (H - 0.1) / (2 * H)  # P(0.1 <= w <= 0.6), w ~ U(-0.2, 0.2)
    assert float(lo) - 1e-12 <= t <= float(up) + 1e-12


def test_like_gives_the_same_structure_and_one_compilation():
    first = mr.risk_model(line_problem(), D, cover=mr.Global(), certificates=mr.Paper())
    wider = line_problem()
    (c,) = wider.constraints
    import dataclasses

    wider = dataclasses.replace(wider, constraints=(dataclasses.replace(c, lower=0.25),))
    second = mr.risk_model(wider, like=first)
    assert second.degree == D and second.strategy == first.strategy
    assert jax.tree_util.tree_structure(first) == jax.tree_util.tree_structure(second)
    traces = []

    @jax.jit
    def upper(model, s):
        traces.append(1)
        return model.upper(s)

    s = jnp.asarray([0.2])
    u1, u2 = float(upper(first, s)), float(upper(second, s))
    assert len(traces) == 1
    # The second set holds the first, so its bound is at least the first's truth.
    assert u2 >= truth(0.2) - 1e-12 and u1 >= truth(0.2) - 1e-12


def test_several_constraints_with_fitted_certificates_warn_and_say_so():
    with pytest.warns(mr.MomriskWarning, match="2 constraints"):
        model = mr.risk_model(line_problem(constraints=2), D, cover=mr.Global())
    assert any("2 constraints" in n for n in model.describe()["notes"])
    lo, up = model.bounds(jnp.asarray([0.2]))
    assert float(lo) - 1e-12 <= truth(0.2) <= float(up) + 1e-12


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"cover": "global"}, "cover must be"),
        ({"certificates": "paper"}, "certificates must be"),
        ({"cover": mr.Global(), "like": "x"}, "like= fixes cover"),
        ({"cover": mr.Global(), "certificates": mr.Canonical()}, r"Canonical\(\) goes with cover=PerState\(\)"),
    ],
)
def test_bad_strategies_name_the_argument(kwargs, match):
    with pytest.raises(mr.MomriskError, match=match):
        mr.risk_model(line_problem(), D, **kwargs)


@pytest.mark.parametrize("make, match", [
    (lambda: mr.PerState(grid=1), "grid"),
    (lambda: mr.Fitted(selection=-1), "selection"),
    (lambda: mr.Global(cells=(2.5,)), "cells"),
])
def test_bad_strategy_fields_name_the_field(make, match):
    with pytest.raises(mr.MomriskError, match=match):
        make()


def test_the_top_level_is_small_and_the_old_names_still_resolve():
    code = (
        "import warnings, momrisk_jax as mr\n"
        "names = [n for n in dir(mr) if not n.startswith('_')]\n"
        "print(len(names))\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    old = mr.RiskModel\n"
        "print(old is mr.advanced.RiskModel, any(issubclass(x.category, DeprecationWarning) for x in w))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert int(out[0]) <= 30 and out[1:] == ["True", "True"]
    with pytest.raises(AttributeError):
        mr.no_such_name  # noqa: B018


def test_bounds_unpacks_under_vmap(default_model):
    lower, upper = jax.vmap(default_model.bounds)(jnp.asarray(STATES))
    assert lower.shape == upper.shape == (len(STATES),)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.all(np.asarray(lower) <= np.asarray(upper))
