"""The README's Python examples run as written, and say what they claim."""

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def python_blocks(section: str) -> list[str]:
    text = (ROOT / "README.md").read_text()
    body = text.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", body, re.S)


def test_in_python_section_runs(monkeypatch):
    monkeypatch.chdir(ROOT)
    blocks = python_blocks("In Python")
    assert len(blocks) >= 3
    scope: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), scope)
    mr = scope["mr"]
    b = scope["b"]
    assert b.result == mr.RESULTS.successful and 0.0 <= float(b.lower) <= float(b.upper) <= 1.0
    # The second hypothesis ran through the same compiled function: one trace, two models.
    assert scope["chance_constraint"]._cache_size() == 1
    assert float(scope["slack"]) != float(scope["slack2"])
    # vmap over the stacked models gives each model's own bound.
    s = scope["s"]
    np.testing.assert_allclose(
        scope["per_obstacle"], [float(scope["model"].upper(s)), float(scope["other"].upper(s))], rtol=0, atol=1e-14
    )
    # The staged build is the same model as the one-call build.
    np.testing.assert_allclose(float(scope["staged"].upper(s)), float(scope["model"].upper(s)), rtol=0, atol=1e-15)
