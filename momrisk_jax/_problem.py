r"""Risk problems: constraints, distributions and an optional workspace, from TOML or Python.

A problem asks for $P(l_j \le P_j(x, q) \le u_j\ \forall j)$ when every variable has
a known distribution. Its file form:

```toml
degree = 40                 # optional; --degree / degree= override it
scaling = "auto"            # "auto" (default) or "none"

[[constraints]]             # the unsafe set is the intersection of all constraints
polynomial = "-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q"
lower = -0.1                # a missing lower or upper (or -inf / inf) is unbounded
upper = 0.2

[variables.x1]
distribution = "uniform"    # uniform | beta | truncated_normal | discrete | moments
low = -0.5
high = 0.5

[state]                     # optional: x_i = s_i + w_i, the distribution is the noise w_i
variables = ["x1", "x2"]
low = [-0.5, -0.8]          # the workspace box for s
high = [0.5, -0.2]
```

Validation happens in one place, `Problem.__post_init__`, so a `Problem` built in
Python is checked exactly like one read from a file; the file reader only adds the
checks that belong to the file format (syntax, unknown or missing keys, parameter
types). Every error names the field, e.g. `constraints[0].lower` or
`variables.x1.std`, and says how to fix it.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import tomllib
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from . import _distributions
from ._distributions import Distribution
from ._errors import MomriskError, show
from ._validation import finite_number
from ._polynomial import Polynomial, _check_name, parse_polynomial

SCALINGS = ("auto", "none")


@dataclasses.dataclass(frozen=True)
class Constraint:
    """One constraint `lower <= polynomial <= upper` of the unsafe set.

    `polynomial` may also be given as a string, which is parsed when the
    `Problem` holding the constraint is validated. A missing end (`-inf` for
    `lower`, `inf` for `upper`, the defaults) is unbounded: `Constraint(p, upper=0)`
    is `p <= 0`. At least one end must be finite.
    """

    polynomial: Polynomial
    lower: float = -math.inf
    upper: float = math.inf


@dataclasses.dataclass(frozen=True, eq=False)
class StateSpec:
    """The state variables `x_i = s_i + w_i` and the workspace box `low <= s <= high`."""

    variables: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray

    def __eq__(self, other):
        if not isinstance(other, StateSpec):
            return NotImplemented
        return (
            tuple(self.variables) == tuple(other.variables)
            and np.array_equal(self.low, other.low)
            and np.array_equal(self.high, other.high)
        )

    __hash__ = None


@dataclasses.dataclass(frozen=True)
class Problem:
    """A validated risk problem.

    **Fields:**

    - `variables`: each variable's distribution (for a state variable: its noise).
    - `constraints`: the unsafe set is where all of them hold.
    - `degree`: the certificate degree, or `None` to require one at evaluation.
    - `scaling`: `"auto"` maps each polynomial's range onto [-1, 1]; `"none"` uses
        the polynomials as written (the paper's setting; they must map into [-1, 1]).
    - `state`: the state variables and workspace, or `None`.

    Construction validates everything (raising `MomriskError`) and normalises the
    fields: `variables` becomes a private dict (treat it as read-only),
    `constraints` a tuple of `Constraint`s with parsed polynomials and float
    bounds, `state` read-only float64 arrays. A variable that no constraint uses
    gives a `UserWarning`.
    """

    variables: Mapping[str, Distribution]
    constraints: tuple[Constraint, ...]
    degree: int | None = None
    scaling: str = "auto"
    state: StateSpec | None = None

    def __post_init__(self):
        _validate(self)

    def validate_state(self, state, *, name: str = "state") -> np.ndarray | None:
        """Check a state value against this problem's `[state]` table.

        **Arguments:**

        - `state`: one number per state variable, inside the workspace; `None` for a
            problem without a `[state]` table.
        - `name`: what to call the value in error messages (e.g. `"--state"`).

        **Returns:** the state as a float64 array of shape `(n_state,)`, or `None`.
        """
        spec = self.state
        if spec is None:
            if state is not None:
                raise MomriskError(f"{name}: this problem has no [state] table, so it takes no state")
            return None
        names = ", ".join(spec.variables)
        if state is None:
            raise MomriskError(f"{name}: this problem has a [state] table; give one value for each of {names}")
        try:
            s = np.asarray(state, dtype=np.float64)
        except (TypeError, ValueError):
            raise MomriskError(f"{name} must be a list of numbers (one for each of {names}), got {state!r}") from None
        if s.shape != (len(spec.variables),):
            raise MomriskError(
                f"{name} must have {len(spec.variables)} values (one for each of {names}), got shape {s.shape}"
            )
        for i, v in enumerate(spec.variables):
            if not math.isfinite(s[i]):
                raise MomriskError(f"{name}[{i}] ({v}) must be finite, got {s[i]}")
            if not spec.low[i] <= s[i] <= spec.high[i]:
                raise MomriskError(
                    f"{name}[{i}] ({v}) = {s[i]} is outside the workspace [{spec.low[i]}, {spec.high[i]}]; "
                    "widen [state] low/high"
                )
        return s


# ---------------------------------------------------------------------------------
# Validation of a Problem, however it was built.
# ---------------------------------------------------------------------------------


def _numbers(value, where: str) -> list[float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise MomriskError(f"{where} must be a list of numbers, got {value!r}")
    return [finite_number(v, f"{where}[{i}]") for i, v in enumerate(value)]


def _polynomial(value, where: str) -> Polynomial:
    if isinstance(value, Polynomial):
        return value
    if not isinstance(value, str):
        raise MomriskError(f"{where} must be a polynomial or a string such as \"x1^2 + 0.5*q\", got {value!r}")
    try:
        return parse_polynomial(value)
    except MomriskError as e:
        # The parser's messages start with "polynomial:"; say which one.
        raise MomriskError(f"{where}:{str(e).removeprefix('polynomial:')}") from None


def _end(value, where: str, unbounded: float) -> float:
    """An end of a constraint's interval: a finite number, or `unbounded` (-inf or inf) itself."""
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and value == unbounded:
        return unbounded
    try:
        return finite_number(value, where)
    except MomriskError:
        side = "lower" if unbounded < 0 else "upper"
        raise MomriskError(
            f"{where} must be a finite number or {unbounded} (unbounded; or leave {side} out), got {show(value)}"
        ) from None


def _constraint(c, where: str) -> Constraint:
    if not isinstance(c, Constraint):
        raise MomriskError(f"{where} must be a Constraint(polynomial, lower, upper), got {type(c).__name__}")
    poly = _polynomial(c.polynomial, f"{where}.polynomial")
    lower, upper = _end(c.lower, f"{where}.lower", -math.inf), _end(c.upper, f"{where}.upper", math.inf)
    if math.isinf(lower) and math.isinf(upper):
        raise MomriskError(
            f"{where}: both ends are unbounded, so the constraint always holds; give lower, upper or both"
        )
    if lower > upper:
        raise MomriskError(
            f"{where}: empty interval, lower must be <= upper (got lower = {lower}, upper = {upper})"
        )
    if not poly.variables:
        raise MomriskError(
            f"{where}.polynomial is constant ({poly}); a constraint must depend on at least one variable"
        )
    return Constraint(poly, lower, upper)


def _state(spec, variables: Mapping[str, Distribution]) -> StateSpec:
    if not isinstance(spec, StateSpec):
        raise MomriskError(f"state must be a StateSpec(variables, low, high), got {type(spec).__name__}")
    names = spec.variables
    if isinstance(names, str) or not isinstance(names, (Sequence, np.ndarray)):
        raise MomriskError(f"state.variables must be a list of variable names, got {names!r}")
    names = tuple(names)
    if not names:
        raise MomriskError("state.variables must not be empty; drop the [state] table for a problem without state")
    for i, v in enumerate(names):
        if not isinstance(v, str):
            raise MomriskError(f"state.variables[{i}] must be a variable name, got {v!r}")
        if v not in variables:
            raise MomriskError(
                f"state.variables[{i}]: {v!r} is not a defined variable; add a [variables.{v}] table "
                "(its distribution is the noise around the state)"
            )
        if names.index(v) != i:
            raise MomriskError(f"state.variables lists {v!r} twice")
    bounds = []
    for field in ("low", "high"):
        values = _numbers(getattr(spec, field), f"state.{field}")
        if len(values) != len(names):
            raise MomriskError(
                f"state.{field} must have one entry per state variable ({len(names)}: {', '.join(names)}), "
                f"got {len(values)}"
            )
        array = np.array(values, dtype=np.float64)
        array.setflags(write=False)
        bounds.append(array)
    low, high = bounds
    for i, v in enumerate(names):
        if low[i] > high[i]:
            raise MomriskError(
                f"state: empty workspace for {v}, state.low[{i}] = {low[i]} must be <= state.high[{i}] = {high[i]}"
            )
    return StateSpec(names, low, high)


def _suggest(word: str, choices) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _validate(problem: Problem) -> None:
    """Check every field of `problem` and replace them by their normal forms."""
    variables = problem.variables
    if not isinstance(variables, Mapping):
        raise MomriskError(f"variables must be a mapping from names to distributions, got {type(variables).__name__}")
    for name, dist in variables.items():
        _check_name(name, "variables")
        if not isinstance(dist, Distribution):
            raise MomriskError(
                f"variables.{name} must be a distribution (from uniform, beta, truncated_normal, discrete "
                f"or moments), got {type(dist).__name__}"
            )
    # A private copy, so later changes to the caller's dict cannot bypass validation.
    variables = dict(variables)

    raw = problem.constraints
    if isinstance(raw, Constraint):
        raw = (raw,)
    if not isinstance(raw, Sequence) or isinstance(raw, str):
        raise MomriskError(f"constraints must be a list of Constraint, got {type(raw).__name__}")
    if not raw:
        raise MomriskError(
            "constraints: no constraints; add at least one [[constraints]] table with polynomial, lower and upper"
        )
    constraints = tuple(_constraint(c, f"constraints[{i}]") for i, c in enumerate(raw))
    for i, c in enumerate(constraints):
        missing = [v for v in c.polynomial.variables if v not in variables]
        if missing:
            raise MomriskError(
                f"constraints[{i}].polynomial uses {', '.join(map(repr, missing))}, which "
                f"{'is' if len(missing) == 1 else 'are'} not defined; add "
                + " and ".join(f"a [variables.{v}] table" for v in missing)
            )

    degree = problem.degree
    if degree is not None:
        if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
            raise MomriskError(f"degree must be an integer >= 1, got {show(degree)}")
        degree = int(degree)

    scaling = problem.scaling
    if scaling not in SCALINGS:
        hint = _suggest(scaling, SCALINGS) if isinstance(scaling, str) else ""
        raise MomriskError(f"scaling must be \"auto\" or \"none\", got {scaling!r}{hint}")

    state = None if problem.state is None else _state(problem.state, variables)

    used = set().union(*(c.polynomial.variables for c in constraints))
    for name in variables:
        if name not in used:
            warnings.warn(
                f"variable {name!r} is defined but no constraint polynomial uses it; it does not affect the risk",
                UserWarning,
                stacklevel=4,
            )

    for field, value in (
        ("variables", variables),
        ("constraints", constraints),
        ("degree", degree),
        ("state", state),
    ):
        object.__setattr__(problem, field, value)


# ---------------------------------------------------------------------------------
# The TOML file format.
# ---------------------------------------------------------------------------------

# For each distribution: its constructor in `_distributions`, its required and
# optional parameters, and which of them are lists.
_DISTRIBUTIONS: dict[str, tuple[Any, tuple[str, ...], tuple[str, ...]]] = {
    "uniform": (_distributions.uniform, ("low", "high"), ()),
    "beta": (_distributions.beta, ("a", "b"), ("low", "high")),
    "truncated_normal": (_distributions.truncated_normal, ("mean", "std", "low", "high"), ()),
    "discrete": (_distributions.discrete, ("values",), ("weights",)),
    "moments": (_distributions.moments, ("moments", "low", "high"), ()),
}
_LIST_PARAMETERS = frozenset({"values", "weights", "moments"})
_TOP_KEYS = ("degree", "scaling", "constraints", "variables", "state")
_CONSTRAINT_KEYS = ("polynomial", "lower", "upper")
_STATE_KEYS = ("variables", "low", "high")


def _check_keys(table: dict, allowed: Sequence[str], where: str) -> None:
    """Refuse keys outside `allowed`; `where` reads like "in [state]"."""
    for key in table:
        if key not in allowed:
            raise MomriskError(
                f"unknown field {key!r} {where}{_suggest(key, allowed)} (allowed: {', '.join(allowed)})"
            )


def _require(table: dict, keys: Sequence[str], path: str, what: str) -> None:
    for key in keys:
        if key not in table:
            raise MomriskError(f"{path}: missing field {key!r} ({what} needs {', '.join(keys)})")


def _table(value, path: str, example: str) -> dict:
    if not isinstance(value, dict):
        raise MomriskError(f"{path} must be a table, e.g. {example}; got {value!r}")
    return value


def _distribution(name: str, table: dict) -> Distribution:
    path = f"variables.{name}"
    _table(table, path, f"[variables.{name}] with distribution = \"uniform\", low = ..., high = ...")
    kind = table.get("distribution")
    if kind is None:
        raise MomriskError(f"{path}: missing field 'distribution' (one of {', '.join(_DISTRIBUTIONS)})")
    if kind not in _DISTRIBUTIONS:
        hint = _suggest(kind, _DISTRIBUTIONS) if isinstance(kind, str) else ""
        raise MomriskError(
            f"{path}.distribution: unknown distribution {kind!r}{hint} (choose from {', '.join(_DISTRIBUTIONS)})"
        )
    constructor, required, optional = _DISTRIBUTIONS[kind]
    _check_keys(table, ("distribution",) + required + optional, f"in [{path}]")
    _require(table, required, path, f"a {kind} distribution")
    params = {
        key: (_numbers if key in _LIST_PARAMETERS else finite_number)(table[key], f"{path}.{key}")
        for key in required + optional
        if key in table
    }
    try:
        return constructor(**params)
    except MomriskError as e:
        # The constructors name parameters bare ("std must be > 0"); add where.
        message = str(e)
        joiner = "." if message.split(" ", 1)[0].split("[", 1)[0] in params else ": "
        raise MomriskError(f"{path}{joiner}{message}") from None


def _from_document(doc: dict) -> Problem:
    _check_keys(doc, _TOP_KEYS, "at the top level")
    raw = doc.get("constraints")
    if raw is None:
        raise MomriskError(
            "constraints: no constraints; add at least one [[constraints]] table with polynomial, lower and upper"
        )
    if not isinstance(raw, list):
        raise MomriskError("constraints must be an array of tables: write each one as [[constraints]]")
    constraints = []
    for i, table in enumerate(raw):
        path = f"constraints[{i}]"
        _table(table, path, "[[constraints]] with polynomial, lower and upper")
        _check_keys(table, _CONSTRAINT_KEYS, f"in {path}")
        _require(table, ("polynomial",), path, "a constraint")
        if "lower" not in table and "upper" not in table:
            raise MomriskError(f"{path}: give lower, upper or both (a missing end is unbounded)")
        # Types and values are checked by Problem, like for a Problem built in Python.
        constraints.append(
            Constraint(table["polynomial"], table.get("lower", -math.inf), table.get("upper", math.inf))
        )

    tables = _table(doc.get("variables", {}), "variables", "[variables.x1]")
    variables = {}
    for name, table in tables.items():
        _check_name(name, "variables")
        variables[name] = _distribution(name, table)

    state = None
    if "state" in doc:
        table = _table(doc["state"], "state", "[state] with variables, low and high")
        _check_keys(table, _STATE_KEYS, "in [state]")
        _require(table, _STATE_KEYS, "state", "[state]")
        state = StateSpec(table["variables"], table["low"], table["high"])

    return Problem(
        variables=variables,
        constraints=tuple(constraints),
        degree=doc.get("degree"),
        scaling=doc.get("scaling", "auto"),
        state=state,
    )


# A problem file is a few dozen lines; these limits only stop adversarial input
# before tomllib, whose time grows quadratically with the depth of a dotted key.
_MAX_TOML_CHARS = 10_000_000
_MAX_KEY_DEPTH = 64


def _check_toml_size(text: str, source: str) -> None:
    if len(text) > _MAX_TOML_CHARS:
        raise MomriskError(f"{source}: the file has {len(text)} characters, more than the {_MAX_TOML_CHARS} allowed")
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.lstrip()
        # The key of `key = value`, or a table header: values (numbers) hold dots too.
        key = stripped if stripped.startswith("[") else stripped.split("=", 1)[0]
        # A line of an array of numbers (a comma list) is no key, however many dots.
        if "," not in key and key.count(".") > _MAX_KEY_DEPTH:
            raise MomriskError(
                f"{source}: line {number}: a key nested more than {_MAX_KEY_DEPTH} levels deep; "
                "problem files use at most [variables.NAME]"
            )


def parse_problem(text: str, *, source: str = "<string>") -> Problem:
    """Read a problem from the text of a TOML file.

    **Arguments:**

    - `text`: the TOML document (format in the module docstring).
    - `source`: where it came from, to start error messages with.

    **Returns:** the validated `Problem`.

    **Raises:** `MomriskError` naming the source and the field.
    """
    _check_toml_size(text, source)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise MomriskError(f"{source}: invalid TOML: {e}") from None
    except RecursionError:
        # tomllib parses nested arrays and inline tables recursively.
        raise MomriskError(f"{source}: invalid TOML: arrays or tables nested too deeply") from None
    try:
        return _from_document(doc)
    except MomriskError as e:
        raise MomriskError(f"{source}: {e}") from None


def load_problem(path: str | os.PathLike) -> Problem:
    """Read a problem file (see `parse_problem`).

    **Arguments:**

    - `path`: the `.toml` file.

    **Returns:** the validated `Problem`.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise MomriskError(f"problem file '{os.fspath(path)}' not found") from None
    except IsADirectoryError:
        raise MomriskError(f"problem file '{os.fspath(path)}' is a directory, not a file") from None
    except OSError as e:
        raise MomriskError(f"problem file '{os.fspath(path)}' cannot be read: {e.strerror}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise MomriskError(f"problem file '{os.fspath(path)}' is not UTF-8 text (byte {e.start})") from None
    return parse_problem(text, source=os.fspath(path))
