"""One-sided unsafe sets (a missing lower or upper is unbounded) against closed forms."""

import math

import numpy as np
import pytest

import momrisk_jax as mr
from momrisk_jax._problem import parse_problem

DISK = """
degree = 20
[[constraints]]
polynomial = "x1^2 + x2^2 - 0.25"
{ends}
[variables.x1]
distribution = "uniform"
low = -1.0
high = 1.0
[variables.x2]
distribution = "uniform"
low = -1.0
high = 1.0
"""


def _pair(bounds):
    return bounds.lower, bounds.upper


@pytest.mark.parametrize("ends", ["upper = 0.0", "upper = 0.0\nlower = -inf"])
def test_disk_written_as_upper_only_brackets_its_area(ends):
    # P(x1^2 + x2^2 <= 1/4) for x ~ U([-1, 1]^2) is the disk's area over 4: pi / 16.
    problem = parse_problem(DISK.format(ends=ends))
    c = problem.constraints[0]
    assert c.lower == -math.inf and c.upper == 0.0
    lower, upper = (float(b) for b in _pair(mr.advanced.RiskModel(problem).bounds()))
    assert lower <= math.pi / 16 <= upper and upper - lower < 0.25
    p, se = mr.monte_carlo(problem, 200_000, seed=0)
    assert abs(p - math.pi / 16) < 5 * se


def test_lower_only_in_python_and_scaling_none():
    # P(x >= -0.2) = 0.7 for x ~ U(-0.5, 0.5), as Constraint(p, lower=...), with both scalings.
    for scaling in ("auto", "none"):
        problem = mr.Problem({"x": mr.uniform(-0.5, 0.5)}, (mr.Constraint("x", lower=-0.2),), scaling=scaling)
        assert problem.constraints[0].upper == math.inf
        lower, upper = (float(b) for b in _pair(mr.advanced.RiskModel(problem, 20).bounds()))
        assert lower <= 0.7 <= upper and upper - lower < 0.3
    # Unbounded over the whole enclosure: the risk is exactly 1, no certificate needed.
    model = mr.advanced.RiskModel(mr.Problem({"x": mr.uniform(0.0, 1.0)}, (mr.Constraint("x", lower=-5.0),)), 20)
    assert [float(b) for b in _pair(model.bounds())] == [1.0, 1.0]


@pytest.mark.parametrize(
    "lower,upper,fragment",
    [
        (-math.inf, math.inf, "both ends are unbounded"),
        (math.inf, 1.0, "lower must be a finite number or -inf"),
        (0.0, -math.inf, "upper must be a finite number or inf"),
        (np.float64("nan"), 1.0, "got nan"),
    ],
)
def test_bad_ends_are_clear_errors(lower, upper, fragment):
    with pytest.raises(mr.MomriskError, match=fragment) as e:
        mr.Problem({"x": mr.uniform(0.0, 1.0)}, (mr.Constraint("x", lower, upper),))
    assert "np." not in str(e.value)


def test_cli_json_writes_an_unbounded_end_as_null(tmp_path, capsys):
    from momrisk_jax._cli import main
    import json

    path = tmp_path / "disk.toml"
    path.write_text(DISK.format(ends="upper = 0.0"))
    assert main(["bounds", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["constraints"][0]["interval"] == [None, 0.0]
    assert result["lower"] <= math.pi / 16 <= result["upper"]
