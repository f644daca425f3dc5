"""The README's Python examples run as written, and say what they claim; its commands are the ones CI runs."""

import re
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def python_blocks(section: str) -> list[str]:
    body = README.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", body, re.S)


def monte_carlo_example1(s, lower_end=-0.1, samples=400_000, seed=0):
    """P(lower_end <= -x1^4 + 0.5 (x1^2 - x2^2) + 0.1 q <= 0.2) at the state s, sampled in numpy.

    The problem of examples/problems/example1_state.toml, written out here so the check
    does not go through the library: x = s + w, w uniform on [-0.05, 0.05]^2, q ~ Beta(4, 4).
    """
    rng = np.random.default_rng(seed)
    x1 = s[0] + rng.uniform(-0.05, 0.05, samples)
    x2 = s[1] + rng.uniform(-0.05, 0.05, samples)
    q = rng.beta(4, 4, samples)
    p = -(x1**4) + 0.5 * (x1**2 - x2**2) + 0.1 * q
    hit = (p >= lower_end) & (p <= 0.2)
    mean = hit.mean()
    return mean, np.sqrt(mean * (1 - mean) / samples)


def test_sixty_second_example_runs(monkeypatch):
    monkeypatch.chdir(ROOT)
    blocks = python_blocks("A 60-second example")
    assert len(blocks) == 2
    scope: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), scope)
    mr = scope["mr"]
    model, other, s = scope["model"], scope["other"], np.asarray(scope["s"])

    # The first example's claims: what it builds, and bounds that bracket an independent truth.
    # The default: per-state scaling with the shipped canonical certificates (nothing solved).
    assert type(model).__name__ == "LocalModel" and model.degree == 20
    assert isinstance(model.strategy[1], mr.Canonical)
    b = scope["b"]
    assert b.result == mr.RESULTS.successful
    lower, upper = float(scope["lower"]), float(scope["upper"])
    assert 0.0 <= lower <= upper <= 1.0
    assert upper - lower < 0.9  # not the trivial bounds
    mc, se = monte_carlo_example1(s)
    assert lower - 5 * se <= mc <= upper + 5 * se
    # vmap gives each state's own bounds, up to rounding in the evaluation order (each
    # evaluation carries its own outward margin).
    batch = scope["batch"]
    assert batch.upper.shape == (2,) and batch.lower.shape == (2,)
    np.testing.assert_allclose(float(batch.upper[0]), upper, rtol=0, atol=1e-9)
    # Compiled once, the model an argument (both models share it): the per-state law is
    # dozens of operations, each dispatched on its own if called eagerly.
    bounds = jax.jit(lambda m, x: m.bounds(x))
    up = lambda x: bounds(model, x).upper
    np.testing.assert_allclose(float(batch.upper[1]), float(up(s + 0.05)), rtol=0, atol=1e-9)
    # grad is the derivative of the upper bound (central differences).
    grad = np.asarray(scope["grad"])
    h = 1e-5
    fd = [(float(up(s + h * e)) - float(up(s - h * e))) / (2 * h) for e in np.eye(2)]
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-7)
    assert model.describe()["cover"].startswith("PerState")

    # The second model: another problem, the first one's structure, one trace for both.
    assert jax.tree_util.tree_structure(model) == jax.tree_util.tree_structure(other)
    assert scope["chance_constraint"]._cache_size() == 1
    assert float(scope["slack"]) != float(scope["slack2"])
    # A wider interval holds more mass: the bounds still bracket its own Monte Carlo.
    mc2, se2 = monte_carlo_example1(s, lower_end=-0.12)
    lo2, up2 = bounds(other, s)
    assert float(lo2) - 5 * se2 <= mc2 <= float(up2) + 5 * se2
    # vmap over the stacked models gives each model's own bound.
    np.testing.assert_allclose(
        scope["per_obstacle"], [float(up(s)), float(bounds(other, s).upper)], rtol=0, atol=1e-9
    )


def test_commands_are_the_ones_ci_runs():
    setup = 'python3 -m venv .venv && .venv/bin/pip install -q -e ".[dev]"'
    assert f"{setup} && .venv/bin/python -m examples.paper && .venv/bin/python -m examples.trajopt --out out" in README
    assert f"{setup} && .venv/bin/python -m pytest -q" in README
    assert setup in (ROOT / ".ci" / "run").read_text()
    assert "mkdocs serve" in README


def test_readme_is_short_and_its_links_resolve():
    assert len(README.encode()) <= 15_000
    for target in re.findall(r"\]\(((?!https?://)[^)#]+)", README):
        assert (ROOT / target).exists(), target
