"""The `momrisk` command line: outputs, exit statuses, and one-line errors that name the field."""

import json
import re
import os
import pathlib
import subprocess
import sys
import textwrap
import time

import pytest

from momrisk_jax._cli import main
from momrisk_jax._errors import SolverError
from tests.test_cache import fake_entry

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples" / "problems"
ILL = str(EXAMPLES / "illustrative.toml")
STATE = str(EXAMPLES / "example1_state.toml")

# P(x + y <= 0.5) for x, y ~ U[0, 1] is 1/8; cheap to sample and to bound.
SIMPLE = """
degree = 6
[[constraints]]
polynomial = "x + y"
lower = 0
upper = 0.5
[variables.x]
distribution = "uniform"
low = 0
high = 1
[variables.y]
distribution = "uniform"
low = 0
high = 1
"""


def cli(capsys, *args):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err.splitlines()


@pytest.fixture
def write(tmp_path):
    def write(text, name="problem.toml"):
        path = tmp_path / name
        path.write_text(textwrap.dedent(text))
        return str(path)

    return write


# --- mc ----------------------------------------------------------------------------


def test_mc_json_is_deterministic(capsys, write):
    path = write(SIMPLE)
    rc, out, err = cli(capsys, "mc", path, "--samples", "20000", "--seed", "3", "--json")
    assert (rc, err) == (0, [])
    result = json.loads(out)
    assert {"estimate", "stderr", "samples", "seed"} <= set(result)
    assert (result["samples"], result["seed"]) == (20000, 3)
    assert abs(result["estimate"] - 0.125) < 4 * result["stderr"]
    assert cli(capsys, "mc", path, "--samples", "2e4", "--seed", "3", "--json")[1] == out


def test_mc_table_and_state(capsys):
    rc, out, err = cli(capsys, "mc", STATE, "--samples", "20000", "--state", "-0.1,-0.5")
    assert (rc, err) == (0, [])
    assert "estimate" in out and "samples   20000" in out and "x1 = -0.1, x2 = -0.5" in out
    rc, out, _ = cli(capsys, "mc", STATE, "--samples", "20000", "--state=-0.1,-0.5", "--json")
    assert rc == 0 and json.loads(out)["state_value"] == [-0.1, -0.5]


# --- every kind of bad input: exit 2, one `error:` line naming the field --------------


BAD_FILES = {
    "syntax": "degree = 4\nscaling = = 1\n",
    "interval": SIMPLE.replace("upper = 0.5", "upper = -0.5"),
    "typo": SIMPLE.replace("high = 1\n", "hihg = 1\n", 1),
    "moments": """
        [[constraints]]
        polynomial = "m"
        lower = 0
        upper = 1
        [variables.m]
        distribution = "moments"
        moments = [1, 0, 0.3333333333333333]
        low = -1
        high = 1
        """,
    "no-degree": SIMPLE.replace("degree = 6\n", ""),
}


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["mc", "missing.toml"], "problem file 'missing.toml' not found"),
        (["bounds", "missing.toml"], "problem file 'missing.toml' not found"),
        (["mc", "{syntax}"], "invalid TOML"),
        (["mc", "{interval}"], "constraints[0]: empty interval, lower must be <= upper"),
        (["bounds", "{typo}", "--degree", "4"], "unknown field 'hihg' in [variables.x]; did you mean 'high'?"),
        (["mc", "{moments}", "--samples", "10"], "variables.m: a 'moments' distribution has no samples"),
        (["bounds", "{no-degree}"], "degree"),
        (["bounds", ILL, "--degree", "0"], "argument --degree: must be an integer >= 1, got '0'"),
        (["bounds", ILL, "--degree", "ten"], "argument --degree"),
        (["mc", STATE, "--state", "0.1"], "--state must have 2 values"),
        (["mc", STATE, "--state", "0.1,abc"], "--state must be comma-separated numbers"),
        (["mc", STATE, "--state", "0.9,-0.5"], "--state[0] (x1) = 0.9 is outside the workspace"),
        (["bounds", STATE, "--degree", "4", "--state", "0,0"], "--state[1] (x2) = 0.0 is outside the workspace"),
        (["mc", STATE], "--state: this problem has a [state] table"),
        (["mc", ILL, "--state", "0.1"], "--state: this problem has no [state] table"),
        (["mc", ILL, "--samples", "0"], "argument --samples"),
        (["mc", ILL, "--samples", "1.5"], "argument --samples"),
        (["mc", ILL, "--seed", "x"], "argument --seed: must be an integer"),
        (["mc", ILL, "--bogus"], "unrecognized arguments: --bogus"),
        (["mc"], "the following arguments are required: file"),
        ([], "the following arguments are required"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (["fit", "--lower", "0", "--upper", "0.5", "--degree", "4"], "the following arguments are required: --out"),
        (["fit", "--lower", "nan", "--upper", "0.5", "--degree", "4", "--out", "x"], "argument --lower: must be a finite number"),
        (["fit", "--lower", "0", "--upper", "0.5", "--degree", "4", "--out", "x", "--formulation", "qp"], "argument --formulation"),
        (["fit", "--lower", "-2", "--upper", "0.5", "--degree", "4", "--out", "x"], "--lower must be >= -1"),
        (["fit", "--lower", "0.5", "--upper", "0", "--degree", "4", "--out", "x"], "empty interval"),
    ],
)
def test_bad_input(capsys, write, args, fragment):
    args = [write(BAD_FILES[a[1:-1]], f"{a[1:-1]}.toml") if a.startswith("{") else a for a in args]
    rc, out, err = cli(capsys, *args)
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert fragment in err[0]
    assert out == ""


def test_warning_lines(capsys, write):
    path = write(SIMPLE + "[variables.unused]\ndistribution = 'uniform'\nlow = 0\nhigh = 1\n")
    rc, out, err = cli(capsys, "mc", path, "--samples", "1000", "--json")
    assert rc == 0 and "estimate" in json.loads(out)
    assert err == ["warning: variable 'unused' is defined but no constraint polynomial uses it; it does not affect the risk"]


def test_internal_error_is_one_line(capsys, monkeypatch, write):
    import momrisk_jax._montecarlo

    def boom(*args, **kwargs):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr(momrisk_jax._montecarlo, "monte_carlo", boom)
    path = write(SIMPLE)
    rc, out, err = cli(capsys, "mc", path)
    assert rc == 1 and out == ""
    assert err == ["error: internal error: RuntimeError: boom second line (set MOMRISK_DEBUG=1 for a traceback)"]
    monkeypatch.setenv("MOMRISK_DEBUG", "1")
    rc, _, err = cli(capsys, "mc", path)
    assert rc == 1 and err[0].startswith("Traceback") and err[-1].startswith("error: internal error")


def test_solver_error_exits_1(capsys, monkeypatch, tmp_path):
    import momrisk_jax._cache

    def fail(*args, **kwargs):
        raise SolverError("the LP solver failed: infeasible")

    monkeypatch.setattr(momrisk_jax._cache, "get_certificate", fail)
    rc, _, err = cli(capsys, "fit", "--lower", "0", "--upper", "0.5", "--degree", "4", "--out", tmp_path / "c")
    assert (rc, err) == (1, ["error: the LP solver failed: infeasible"])


def test_help(capsys):
    assert main(["--help"]) == 0
    assert "bounds" in capsys.readouterr().out


# --- bounds and fit (these solve small certificates) -------------------------------------


def test_bounds_json_and_table(capsys, write):
    path = write(SIMPLE)
    rc, out, err = cli(capsys, "bounds", path, "--json")
    assert (rc, err) == (0, [])
    result = json.loads(out)
    assert {"lower", "upper", "degree", "constraints", "scaling", "model", "cover", "reason"} <= set(result)
    assert result["degree"] == 6
    assert 0.0 <= result["lower"] <= 0.125 <= result["upper"] <= 1.0
    rc, out, _ = cli(capsys, "bounds", path, "--degree", "8")
    assert rc == 0 and re.search(r"^degree +8$", out, re.M) and "lower" in out and "upper" in out
    # No state: one law of z, the global cover, and its default certificates, the fitted ones.
    assert re.search(r"^certificates +fitted$", out, re.M)


def test_bounds_with_state(capsys):
    rc, out, err = cli(capsys, "bounds", STATE, "--degree", "8", "--state", "0,-0.5", "--json")
    assert (rc, err) == (0, [])
    result = json.loads(out)
    assert result["state_value"] == [0.0, -0.5] and 0.0 <= result["lower"] <= result["upper"] <= 1.0


def test_fit_writes_and_refuses_to_overwrite(capsys, tmp_path):
    from momrisk_jax import load_certificate

    out = tmp_path / "cert.json"
    args = ["fit", "--lower", "-0.4", "--upper", "0", "--degree", "8", "--out", out]
    rc, stdout, err = cli(capsys, *args)
    assert (rc, err) == (0, []) and out.exists() and str(out) in stdout
    assert load_certificate(out).degree == 8
    rc, _, err = cli(capsys, *args)
    assert rc == 2 and len(err) == 1 and "--out" in err[0] and "--force" in err[0]
    assert cli(capsys, *args, "--force")[0] == 0
    other = tmp_path / "notes.txt"
    other.write_text("precious")
    rc, _, err = cli(capsys, "fit", "--lower", "-0.4", "--upper", "0", "--degree", "8", "--out", other, "--force")
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ")
    assert other.read_text() == "precious"


# --- as a program ---------------------------------------------------------------------


def test_python_dash_m(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    run = lambda *args: subprocess.run(
        [sys.executable, "-m", "momrisk_jax", *args], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120
    )
    (tmp_path / "simple.toml").write_text(SIMPLE)
    ok = run("mc", "simple.toml", "--samples", "2000", "--seed", "1", "--json")
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["samples"] == 2000
    bad = run("bounds", "missing.toml")
    assert bad.returncode == 2
    assert bad.stderr.splitlines() == ["error: problem file 'missing.toml' not found"]


def test_bounds_certificates_flag_and_its_old_name(capsys, write):
    path = write(SIMPLE)
    rc, out, err = cli(capsys, "bounds", path, "--certificates", "paper", "--json")
    assert (rc, err) == (0, []) and json.loads(out)["certificates"] == "paper"
    paper = json.loads(out)
    rc, out, err = cli(capsys, "bounds", path, "--method", "atlas", "--json")
    assert rc == 0 and json.loads(out)["certificates"] == "fitted" and "now --certificates" in " ".join(err)
    fitted = json.loads(out)
    # The fitted family holds the paper's certificate, so it is never looser (the truth is 0.125).
    assert paper["lower"] <= fitted["lower"] <= 0.125 <= fitted["upper"] <= paper["upper"]


# --- cache -------------------------------------------------------------------------


def _cache_entry(root, degree, key, size, age_days, flat=False):
    return fake_entry(root, degree, key, size, time.time() - age_days * 86400, flat=flat)


# Files that are not entries: every cache command leaves them alone.
NOT_ENTRIES = {
    ".stamp-key": b"k" * 32,
    "stats.json.bak": b"{}",
    "notes.txt": b"mine",
    "keep.json": b"{}",
    "zz/d8-lp-0123.json": b"x" * 50,
    "ab/.d8-lp-0123.json.tmp": b"x" * 50,
    "ab/readme.txt": b"x" * 50,
}


@pytest.fixture
def built_cache(tmp_path):
    """A cache made by hand: four entries (one in the old flat layout) and files that are none."""
    root = tmp_path / "cache"
    entries = {
        "a": _cache_entry(root, 8, "a", 100, 1),
        "b": _cache_entry(root, 8, "b", 200, 2),
        "c": _cache_entry(root, 12, "c", 300, 10),
        "d": _cache_entry(root, 40, "d", 400, 40, flat=True),
    }
    for name, content in NOT_ENTRIES.items():
        (root / name).parent.mkdir(exist_ok=True)
        (root / name).write_bytes(content)
        os.utime(root / name, (0, 0))  # older than anything
    return root, entries


def _walk(root):
    """Every file under root: relative path -> (size, mtime), by os.walk."""
    out = {}
    for where, _, names in os.walk(root):
        for name in names:
            st = os.stat(os.path.join(where, name))
            out[os.path.relpath(os.path.join(where, name), root).replace(os.sep, "/")] = (st.st_size, st.st_mtime)
    return out


def _walk_entries(root):
    """The entries among them, by the layout's rule: *.json in a shard (two lower-case hex digits), d<N>-*.json at the top."""
    return {
        p: v
        for p, v in _walk(root).items()
        if re.fullmatch(r"[0-9a-f]{2}/[^./][^/]*\.json", p) or re.fullmatch(r"d[0-9]+-[^/]+\.json", p)
    }


def test_cache_info_json_counts_a_hand_built_directory(capsys, built_cache):
    root, _ = built_cache
    rc, out, err = cli(capsys, "cache", "info", "--dir", root, "--json")
    assert (rc, err) == (0, [])
    result = json.loads(out)
    entries = _walk_entries(root)
    degrees = {}
    for p in entries:
        d = re.match(r"(?:.*/)?d([0-9]+)-", p).group(1)
        degrees[d] = degrees.get(d, 0) + 1
    assert result["directory"] == str(root) and result["exists"] is True
    assert result["entries"] == len(entries) == 4
    assert result["bytes"] == sum(size for size, _ in entries.values()) == 1000
    assert result["degrees"] == degrees == {"8": 2, "12": 1, "40": 1}
    assert result["flat_entries"] == sum("/" not in p for p in entries) == 1
    assert result["stats"] is None  # no stats.json in it


def test_cache_info_table_and_the_default_directory(capsys, built_cache, monkeypatch):
    root, _ = built_cache
    (root / "stats.json").write_text(json.dumps({"hits": 3, "misses": 1, "reverified": 1, "rejected": 0, "writes": 1}))
    monkeypatch.setenv("MOMRISK_CACHE_DIR", str(root))
    monkeypatch.setenv("MOMRISK_CACHE_MAX_BYTES", "1M")
    rc, out, err = cli(capsys, "cache", "info")
    assert (rc, err) == (0, [])
    rows = dict(re.split(r"\s{2,}", line, maxsplit=1) for line in out.splitlines())
    assert rows["directory"] == str(root)
    assert rows["entries"] == "4 (1 in the old flat layout)"
    assert rows["bytes"].startswith("1000 ") and rows["max bytes"].startswith(f"{2**20} ")
    assert (rows["degree 8"], rows["degree 12"], rows["degree 40"]) == ("2", "1", "1")
    assert rows["hit rate"].startswith("75.0% (3 hits, 1 misses") and rows["evicted"] == "0"
    monkeypatch.setenv("MOMRISK_CACHE_DIR", str(root / "nowhere"))
    rc, out, err = cli(capsys, "cache", "info", "--json")
    assert rc == 0 and json.loads(out)["entries"] == 0 and json.loads(out)["exists"] is False
    assert not (root / "nowhere").exists()


def test_cache_prune_dry_run_deletes_nothing(capsys, built_cache):
    root, entries = built_cache
    before = _walk(root)
    rc, out, err = cli(capsys, "cache", "prune", "--dir", root, "--all", "--dry-run")
    assert (rc, err) == (0, [])
    listed = {line.split(" ")[2] for line in out.splitlines() if line.startswith("would remove /")}
    assert listed == {str(p) for p in entries.values()}
    assert out.splitlines()[-1].startswith("would remove 4 entries (1000 B)")
    rc, out, err = cli(capsys, "cache", "prune", "--dir", root, "--older-than", "5", "--dry-run")
    assert {line.split(" ")[2] for line in out.splitlines()[:-1]} == {str(entries["c"]), str(entries["d"])}
    assert _walk(root) == before  # not a file removed, not an mtime changed


def test_cache_prune_older_than_uses_the_mtimes(capsys, built_cache):
    root, entries = built_cache
    before = _walk_entries(root)
    rc, out, err = cli(capsys, "cache", "prune", "--dir", root, "--older-than", "5")
    assert (rc, err) == (0, [])
    assert out.strip().startswith(f"removed 2 entries (700 B) from {root}; 2 entries (300 B) left")
    now = time.time()
    expected = {p for p, (_, mtime) in before.items() if now - mtime <= 5 * 86400}
    assert set(_walk_entries(root)) == expected == {str(entries[k].relative_to(root)) for k in "ab"}
    assert {p: (root / p).read_bytes() for p in NOT_ENTRIES} == NOT_ENTRIES


def test_cache_prune_max_bytes_keeps_the_most_recently_used(capsys, built_cache):
    root, entries = built_cache
    order = sorted(_walk_entries(root).items(), key=lambda item: item[1][1])  # oldest first
    total, kept = sum(size for _, (size, _) in order), list(order)
    while total > 350:
        total -= kept.pop(0)[1][0]
    rc, out, err = cli(capsys, "cache", "prune", "--dir", root, "--max-bytes", "350")
    assert (rc, err) == (0, [])
    assert set(_walk_entries(root)) == {p for p, _ in kept} == {str(entries[k].relative_to(root)) for k in "ab"}
    assert {p: (root / p).read_bytes() for p in NOT_ENTRIES} == NOT_ENTRIES


def test_cache_prune_all_keeps_what_is_not_an_entry(capsys, built_cache):
    root, _ = built_cache
    rc, out, err = cli(capsys, "cache", "prune", "--dir", root, "--all")
    assert (rc, err) == (0, [])
    assert out.strip() == f"removed 4 entries (1000 B) from {root}; 0 entries (0 B) left"
    assert {p: (root / p).read_bytes() for p in _walk(root)} == NOT_ENTRIES


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["cache"], "required"),
        (["cache", "prune", "--older-than", "-1"], "--older-than: must be a number of days >= 0"),
        (["cache", "prune", "--older-than", "soon"], "--older-than: must be a number of days"),
        (["cache", "prune", "--max-bytes", "0"], "--max-bytes: the value must be a whole number of bytes"),
        (["cache", "prune", "--all", "--older-than", "3"], "not allowed with argument"),
        (["cache", "info", "--dir", "{file}"], "--dir: '{file}' is not a directory"),
    ],
)
def test_cache_bad_input(capsys, tmp_path, args, fragment):
    file = tmp_path / "a-file"
    file.write_text("not a cache")
    rc, out, err = cli(capsys, *[a.format(file=file) for a in args])
    assert rc == 2 and out == "" and len(err) == 1 and err[0].startswith("error: ")
    assert fragment.format(file=file) in err[0]
    assert file.read_text() == "not a cache"


def test_cache_bad_size_limit_in_the_environment(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MOMRISK_CACHE_MAX_BYTES", "lots")
    rc, out, err = cli(capsys, "cache", "info", "--dir", tmp_path)
    assert rc == 2 and err == ["error: MOMRISK_CACHE_MAX_BYTES must be a whole number of bytes >= 1 such as 2147483648, 500M or 2G, got 'lots'"]


# --- certificate packs ------------------------------------------------------------------


def test_certificates_build_and_list(capsys, tmp_path, monkeypatch):
    out = tmp_path / "packs"
    args = ["certificates", "build", "--degrees", "6", "--grid", "4", "--out", out, "--workers", "1"]
    rc, stdout, err = cli(capsys, *args)
    assert (rc, err) == (0, []) and "degree 6" in stdout and "0 member(s) did not converge" in stdout
    pack = out / "d6-lp-canonical.npz"
    from momrisk_jax.advanced import CertificatePack

    # 4 one-ended intervals of a 4-interval grid with the paper's and 36 canonical members,
    # 2 more ([-1, g_1] and [g_3, 1]'s neighbours) and 3 inner ones with the paper's alone.
    assert len(CertificatePack(pack)) == 6 * 37 + 3
    rc, _, err = cli(capsys, *args)  # nothing is overwritten
    assert rc == 2 and "exists" in err[0]
    monkeypatch.setenv("MOMRISK_CERTIFICATE_PATH", str(out))
    rc, stdout, err = cli(capsys, "certificates", "list", "--verify")
    lines = stdout.splitlines()
    assert rc == 0 and str(pack) in lines[-1] and "all verified" in lines[-1]
    assert "d12-lp-canonical.npz" in lines[0]  # the package's own first
