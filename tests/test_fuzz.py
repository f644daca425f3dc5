"""Fuzzing the inputs that come from outside: polynomial strings, problem files, the CLI.

The contract: `parse_polynomial` and `parse_problem` either succeed or raise
`MomriskError` (never another exception), without hanging; the CLI either
answers (exit 0) or exits 2 with exactly one line `error: ...` on stderr, never a
traceback, an internal error (exit 1) or a hang; and nothing in the package can
evaluate the text it reads.
"""

import ast
import json
import math
import os
import pathlib
import subprocess
import sys
import tempfile

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import momrisk_jax
from momrisk_jax import MomriskError, parse_polynomial
from momrisk_jax.advanced import parse_problem
from momrisk_jax._cli import main

REPO = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = pathlib.Path(momrisk_jax.__file__).resolve().parent
EXAMPLES = sorted((REPO / "examples" / "problems").glob("*.toml"))
# Hang guards, not timings (speed is benchmarked, not tested): a hang is minutes to hours,
# and the machine may be shared. pytest-timeout's thread method, as Hypothesis would catch
# the signal method's exception and replay the example to shrink it, with no timer left.
# Per test, over all its examples: the slowest of these takes ~15 s on 2 shared cores.
HANG = 600
pytestmark = pytest.mark.timeout(HANG, method="thread")
# A subprocess that should be done in a second: cut off well before the test's guard.
SUBPROCESS_LIMIT = 120.0

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
FUZZ_CLI = settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))


def parses_or_refuses(parse, text):
    """Run `parse(text)`: it returns, or raises MomriskError (with a message); the test's
    timeout guards against a hang."""
    try:
        result = parse(text)
    except MomriskError as e:
        result = e
        assert str(e), "a MomriskError must say what is wrong"
    return result


# --- polynomial strings ----------------------------------------------------------------

POLY_ALPHABET = "xyzq_019.eE+-*/^() \t\n"
poly_tokens = st.sampled_from(
    ["x", "y", "x1", "q_2", "1", "0.5", "2e3", "1e400", ".5", "5.", "+", "-", "*", "/", "^", "**", "(", ")",
     "^2", "^400", "^401", " ", "nan", "inf", "NaN", "Infinity", "0", "/0", "ξ", "１", "\x00", "\u202e"]
)


@FUZZ
@given(st.text(max_size=300))
@example("(" * 10_000 + "x" + ")" * 10_000)
@example("x^99999999")
@example("x^" + "9" * 100_000)
@example("ξ + 1")
@example("x\u0301 + 1")
@example("nan*x")
@example("inf")
@example("1e400*x")
@example("-" * 100_000 + "x")
@example("\x00")
@example("\ud800")
@example("(x + y + z + w + v + 1)^40")
def test_arbitrary_text_parses_or_raises_momrisk_error(text):
    parses_or_refuses(parse_polynomial, text)


@FUZZ
@given(st.lists(poly_tokens, max_size=80).map("".join))
def test_token_soup_parses_or_raises_momrisk_error(text):
    parses_or_refuses(parse_polynomial, text)


@FUZZ
@given(st.binary(max_size=300))
def test_random_bytes_decoded_parse_or_raise(data):
    parses_or_refuses(parse_polynomial, data.decode("utf-8", errors="surrogateescape"))
    parses_or_refuses(parse_polynomial, data.decode("latin-1"))


@pytest.mark.parametrize("bad", [None, 3, 2.5, b"x", ["x"], {"x": 1}])
def test_non_string_polynomial_is_a_momrisk_error(bad):
    with pytest.raises(MomriskError):
        parse_polynomial(bad)


def test_ten_thousand_terms_parse_within_the_limit():
    text = " + ".join(f"{(i % 97) / 7:.6f}*x{i % 1000}^{i % 5}*y^{(i // 5) % 7}" for i in range(10_000))
    p = parses_or_refuses(parse_polynomial, text)
    assert not isinstance(p, MomriskError) and 1000 < len(p.coeffs) <= 10_000
    wide = " + ".join(f"x{i}" for i in range(10_000))
    assert len(parses_or_refuses(parse_polynomial, wide).variables) == 10_000


@pytest.mark.parametrize(
    "text",
    [
        "(" * 10_000 + "x" + ")" * 10_000,
        "x^99999999",
        "x" + "*x" * 500,  # degree 501 > MAX_DEGREE
        "(x + y + z + w + v + u + 1)^30",  # expansion budget
        " + ".join(f"x{i}" for i in range(100_001)),  # more than MAX_TERMS
        "x" * 1_000_001,  # longer than MAX_TEXT_LENGTH
    ],
    ids=["deep-nesting", "huge-exponent", "degree", "expansion", "terms", "length"],
)
def test_resource_limits_are_momrisk_errors(text):
    assert isinstance(parses_or_refuses(parse_polynomial, text), MomriskError)


# --- problem files ---------------------------------------------------------------------


def toml_value(v) -> str:
    """A tiny TOML writer for generated documents (inline tables and arrays only)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON escapes are TOML basic-string escapes (bar lone surrogates)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def toml_document(doc: dict) -> str:
    return "\n".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in doc.items()) + "\n"


scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(["x", "x^2 + y", "-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q", "__import__('os')", "uniform", "beta"]),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)
names = st.sampled_from(["x", "y", "q", "x1", "ξ", "1x", "nan", "", "a b", "__class__"])
number_like = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 3), st.just(True), st.text(max_size=5),
    st.lists(st.floats(-2, 2), max_size=3),
)
distribution = st.fixed_dictionaries(
    {"distribution": st.sampled_from(["uniform", "beta", "truncated_normal", "discrete", "moments", "normal", 3])},
    optional={
        k: number_like if k not in ("values", "weights", "moments") else st.one_of(
            st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6), number_like
        )
        for k in ("low", "high", "a", "b", "mean", "std", "values", "weights", "moments", "extra")
    },
)
constraint = st.fixed_dictionaries(
    {},
    optional={
        "polynomial": st.one_of(st.sampled_from(["x", "x^2 + y", "x*q - 1", "x +", "2x", "1"]), scalars),
        "lower": number_like,
        "upper": number_like,
        "lowr": number_like,
    },
)
document = st.fixed_dictionaries(
    {},
    optional={
        "degree": st.one_of(st.integers(-2, 500), st.floats(allow_nan=True), st.text(max_size=3), st.just(2**64)),
        "scaling": st.one_of(st.sampled_from(["auto", "none", "Auto", "autoo"]), scalars),
        "constraints": st.one_of(st.lists(constraint, max_size=3), scalars),
        "variables": st.one_of(st.dictionaries(names, st.one_of(distribution, scalars), max_size=3), scalars),
        "state": st.one_of(
            st.fixed_dictionaries(
                {}, optional={"variables": st.lists(names, max_size=3) | scalars, "low": number_like, "high": number_like}
            ),
            scalars,
        ),
        "extra": values,
    },
)


@FUZZ
@given(document)
def test_valid_looking_documents_with_wrong_types_parse_or_raise(doc):
    parses_or_refuses(parse_problem, toml_document(doc))


@FUZZ
@given(st.text(max_size=400))
def test_arbitrary_text_as_a_problem_file_parses_or_raises(text):
    parses_or_refuses(parse_problem, text)


def mutate(text: str, edits) -> str:
    """Delete, insert or replace a few characters at random places."""
    for where, op, piece in edits:
        i = int(where * len(text))
        text = [text[:i] + text[i + 1 :], text[:i] + piece + text[i:], text[:i] + piece + text[i + len(piece) :]][op]
    return text


edits = st.lists(st.tuples(st.floats(0, 1), st.integers(0, 2), st.sampled_from(
    ["", "0", "-", "9", ".", "e9", "nan", "^", "x", "\"", "[", "]", "\n", "=", "#", "1e-9", "ξ"])), min_size=1, max_size=3)


@FUZZ
@given(
    st.sampled_from(EXAMPLES).map(lambda p: p.read_text()),
    st.lists(st.tuples(st.floats(0, 1), st.integers(0, 2), st.text(max_size=4)), min_size=1, max_size=6),
)
def test_mutated_example_files_parse_or_raise(text, edits):
    parses_or_refuses(parse_problem, mutate(text, edits))


@pytest.mark.parametrize(
    "text",
    [
        "degree = nan",
        "degree = inf",
        "degree = 1e400",
        "degree = 99999999999999999999999999",
        "[[constraints]]\npolynomial = 'x'\nlower = nan\nupper = 1\n[variables.x]\ndistribution = 'uniform'\nlow = 0\nhigh = 1",
        "[[constraints]]\npolynomial = 'x'\nlower = inf\nupper = 1\n[variables.x]\ndistribution = 'uniform'\nlow = 0\nhigh = 1",
        "[[constraints]]\npolynomial = 'x'\nlower = 0\nupper = 1\n[variables.x]\ndistribution = 'uniform'\nlow = -inf\nhigh = 1",
        "[[constraints]]\npolynomial = 'ξ'\nlower = 0\nupper = 1\n[variables.ξ]\ndistribution = 'uniform'\nlow = 0\nhigh = 1",
        "[[constraints]]\npolynomial = 'x'\nlower = 0\nupper = 1\n[variables.x]\ndistribution = 'discrete'\nvalues = []",
        "[[constraints]]\npolynomial = 'x'\nlower = 0\nupper = 1\n[variables.x]\ndistribution = 'discrete'\nvalues = [[1]]",
        "[[constraints]]\npolynomial = 'x'\nlower = 0\nupper = 1\n[variables.x]\ndistribution = 'moments'\nmoments = [1, 0.5, 0.1]\nlow = 0\nhigh = 1",
        "constraints = 'x'",
        "constraints = [1, 2]",
        "variables = [1]",
        "state = 3",
        "a = " + "[" * 200 + "]" * 200,
        "\ufeff" + "degree = 1",
        "\x00",
    ],
)
def test_adversarial_documents_are_momrisk_errors(text):
    assert isinstance(parses_or_refuses(parse_problem, text), MomriskError)


@pytest.mark.parametrize("text", ["a = " + "[" * 10_000 + "]" * 10_000, "a = " + "{b = " * 3000 + "1" + "}" * 3000])
def test_deeply_nested_toml_is_a_momrisk_error(text):
    assert isinstance(parses_or_refuses(parse_problem, text), MomriskError)


_DOTTED = """
import sys, time
from momrisk_jax import MomriskError
from momrisk_jax.advanced import parse_problem
text = "a" + ".a" * 40_000 + " = 1"  # an 80 kB file
try:
    parse_problem(text)
except MomriskError:
    pass
"""


def test_long_dotted_key_does_not_hang():
    # In a subprocess, so that the hang can be cut off.
    try:
        run = subprocess.run([sys.executable, "-c", _DOTTED], cwd=REPO, timeout=SUBPROCESS_LIMIT, capture_output=True)
    except subprocess.TimeoutExpired:
        pytest.fail(f"parse_problem ran longer than {SUBPROCESS_LIMIT} s: a hang")
    assert run.returncode == 0, run.stderr[-2000:]


# --- the CLI, in-process ----------------------------------------------------------------


def run_cli(capsys, argv):
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "Traceback" not in out
    if rc == 0:
        assert out.strip(), f"{argv}: exit 0 with nothing on stdout"
        assert all(line.startswith("warning: ") for line in err.splitlines()), err
    else:
        assert rc == 2, f"{argv}: exit {rc}, stderr {err!r}"
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and len(lines[0]) > len("error: "), err
        assert not out
    return rc, out, err


@FUZZ_CLI
@given(document)
def test_cli_bounds_on_generated_files_answers_or_exits_2(capsys, doc):
    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / "p.toml"
        path.write_text(toml_document(doc), encoding="utf-8", errors="surrogatepass")
        run_cli(capsys, ["bounds", path, "--degree", "3"])


@FUZZ_CLI
@given(st.sampled_from(EXAMPLES), edits, st.sampled_from([["--json"], [], ["--state", "0,-0.5"]]))
def test_cli_bounds_on_mutated_example_files_answers_or_exits_2(capsys, source, changes, extra):
    # Small edits often leave a valid problem with odd numbers: the bounds path runs too.
    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / source.name
        path.write_text(mutate(source.read_text(), changes), encoding="utf-8")
        run_cli(capsys, ["bounds", path, "--degree", "3", *extra])


@FUZZ_CLI
@given(st.binary(max_size=200))
def test_cli_on_random_bytes_exits_2(capsys, data):
    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / "p.toml"
        path.write_bytes(data)
        rc, _, _ = run_cli(capsys, ["bounds", path, "--degree", "3"])
        assert rc == 2  # no problem file is this short and valid


cli_words = st.sampled_from(
    ["bounds", "mc", "fit", "--degree", "--state", "--json", "--samples", "--seed", "--lower", "--upper", "--out",
     "--formulation", "--force", "0", "-1", "3", "1e6", "nan", "inf", "-0.5", "0.5,-0.2", "lp", "sos", "",
     "x", "--", "-", "--degree=0", "--samples=0", "--state=a,b", str(EXAMPLES[0])]
)


@FUZZ_CLI
@given(st.lists(cli_words, max_size=7))
def test_cli_random_arguments_answer_or_exit_2(capsys, argv):
    # Keep it fast: no Monte Carlo with the default million samples, no writes but to /dev/null
    # through a missing directory, no real solves beyond small degrees.
    assume("mc" not in argv or "--samples" in argv)
    assume("--out" not in argv)
    assume(not any(w in argv for w in ("1e6",)) or "mc" not in argv)
    run_cli(capsys, argv)


@pytest.mark.parametrize(
    "argv",
    [
        ["bounds", "missing.toml"],
        ["bounds", str(REPO)],
        ["bounds", str(EXAMPLES[0]), "--degree", "0"],
        ["bounds", str(EXAMPLES[0]), "--degree", "401"],
        ["bounds", str(EXAMPLES[0]), "--degree", "nan"],
        ["bounds", str(EXAMPLES[0]), "--state", "0.1"],
        ["mc", str(EXAMPLES[0]), "--samples", "0"],
        ["mc", str(EXAMPLES[0]), "--samples", "1e400"],
        ["fit", "--lower", "0.5", "--upper", "0.1", "--degree", "4", "--out", "/nonexistent/dir/c.json"],
        ["fit", "--lower", "nan", "--upper", "0.1", "--degree", "4", "--out", "c.json"],
        ["fit", "--lower", "-2", "--upper", "0.1", "--degree", "4", "--out", "/nonexistent/dir/c.json"],
        ["fit", "--lower", "0", "--upper", "0.1", "--degree", "401", "--out", "/nonexistent/dir/c.json"],
        ["nosuchcommand"],
        [],
    ],
)
def test_cli_bad_input_is_one_error_line_and_exit_2(capsys, argv):
    rc, _, _ = run_cli(capsys, argv)
    assert rc == 2


def test_cli_answers_on_a_valid_file(capsys):
    rc, out, _ = run_cli(capsys, ["bounds", REPO / "examples" / "problems" / "illustrative.toml", "--degree", "6", "--json"])
    result = json.loads(out)
    assert rc == 0 and 0.0 <= result["lower"] <= 0.70094 <= result["upper"] <= 1.0  # the file's true risk


# --- the CLI, as a program (a handful: each starts a Python) --------------------------------


@pytest.mark.parametrize(
    "content,args",
    [
        (None, ["bounds", "does-not-exist.toml"]),
        (b"\xff\xfe\x00garbage", ["bounds", "{file}"]),
        (b"[[constraints]]\npolynomial = '" + b"(" * 5000 + b"x" + b")" * 5000 + b"'\nlower = 0\nupper = 1\n", ["bounds", "{file}"]),
        (b"[[constraints]]\npolynomial = \"__import__('os').system('touch {marker}')\"\nlower = 0\nupper = 1\n",
         ["bounds", "{file}"]),
        (None, ["fit", "--lower", "0.9", "--upper", "0.1", "--degree", "4", "--out", "{dir}/c.json"]),
    ],
    ids=["missing", "binary", "deep-polynomial", "code-in-polynomial", "fit-empty-interval"],
)
def test_python_dash_m_gives_one_error_line_and_exit_2(tmp_path, content, args):
    marker = tmp_path / "pwned"
    file = tmp_path / "p.toml"
    if content is not None:
        file.write_bytes(content.replace(b"{marker}", str(marker).encode()))
    argv = [a.format(file=file, dir=tmp_path) for a in args]
    run = subprocess.run(
        [sys.executable, "-m", "momrisk_jax", *argv], cwd=REPO, capture_output=True, text=True, timeout=120,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert "Traceback" not in run.stderr
    assert run.returncode == 2, run.stderr
    lines = run.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), run.stderr
    assert not marker.exists()


# --- the parser never evaluates code ---------------------------------------------------------

CODE = [
    "__import__('os').system('touch {marker}')",
    "eval('1')",
    "exec('x = 1')",
    "x.__class__.__mro__",
    "(lambda: 1)()",
    "open('{marker}', 'w')",
    "[c for c in ().__class__.__base__.__subclasses__()]",
    "x; import os",
    "x if 1 else y",
    "f'{{x}}'",
    "x @ y",
    "x[0]",
    "x.real",
    "x == 1",
    "1 + 1j",
]


@pytest.mark.parametrize("code", CODE)
def test_code_is_never_evaluated(tmp_path, code):
    marker = tmp_path / "pwned"
    text = code.format(marker=marker)
    assert isinstance(parses_or_refuses(parse_polynomial, text), MomriskError)
    document = (
        f"[[constraints]]\npolynomial = {json.dumps(text)}\nlower = 0\nupper = 1\n"
        f"[variables.x]\ndistribution = {json.dumps(text)}\nlow = 0\nhigh = 1\n"
    )
    assert isinstance(parses_or_refuses(parse_problem, document), MomriskError)
    assert not marker.exists()


def test_names_that_are_python_builtins_are_just_variables():
    p = parse_polynomial("__import__ + eval*exec - os^2")
    assert p.variables == ("__import__", "eval", "exec", "os")


def test_the_package_source_calls_no_eval_exec_or_dynamic_import():
    forbidden = {"eval", "exec", "compile", "__import__", "execfile", "input"}
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else None
            if isinstance(f, ast.Name) and name in forbidden:
                found.append(f"{path.name}:{node.lineno} {name}()")
            elif isinstance(f, ast.Attribute) and name in ("eval", "exec", "__import__") :
                found.append(f"{path.name}:{node.lineno} {owner}.{name}()")
            elif owner in ("importlib", "pickle", "marshal", "shelve") and name in ("import_module", "load", "loads"):
                found.append(f"{path.name}:{node.lineno} {owner}.{name}()")
            elif owner == "builtins":
                found.append(f"{path.name}:{node.lineno} builtins.{name}()")
    assert found == [], found
