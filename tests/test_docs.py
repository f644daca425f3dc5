"""The docs site builds with `mkdocs build --strict`: a broken link, a missing page or an unresolved API reference fails."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    run = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**__import__("os").environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-5000:]
    # The API reference was generated from the docstrings, not left empty.
    page = (tmp_path / "site" / "api" / "risk_model" / "index.html").read_text()
    assert "Arguments:" in page and "AutoCover" in page


def test_every_results_page_is_in_the_nav():
    """The results section lists each page `python -m benchmarks --write docs/results` wrote, and no other."""
    nav = set(re.findall(r"results/([\w-]+)\.md", (ROOT / "mkdocs.yml").read_text()))
    pages = {p.stem for p in (ROOT / "docs" / "results").glob("*.md")}
    assert nav == pages
    for page in pages - {"index"}:
        text = (ROOT / "docs" / "results" / f"{page}.md").read_text()
        assert text.startswith(f"<!-- momrisk-benchmarks script={page} "), page
