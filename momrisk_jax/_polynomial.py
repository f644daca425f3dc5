r"""Sparse multivariate polynomials over named variables, and a parser for them.

A `Polynomial` is $P = \sum_t c_t \prod_v v^{e_{t,v}}$ with float64 coefficients
$c_t$ and variables addressed by name (`"x1"`, `"q"`), so the polynomials of several
constraints can share some variables and not others.

Internally a polynomial is a dict from *monomials* to coefficients, where a monomial
is a tuple of `(name, exponent)` pairs sorted by name with every exponent >= 1. This
sparse form is what the arithmetic kernels below work on: it needs no common
variable list, so the parser can combine sub-expressions without re-indexing. The
dense `exponents` / `coeffs` arrays are built on first use, in a canonical
order, for the numerical code.

`parse_polynomial` reads the text form used in problem files. It is hand-written
(no `eval`, no sympy) and iterative (shunting-yard), so deep nesting cannot
overflow the Python stack, and it charges every expansion against fixed budgets,
so no input can make it run out of memory or run for long.
"""

from __future__ import annotations

import itertools
import math
import numbers
import re
from collections.abc import Callable, Iterable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike
from jaxtyping import Array, Float

from ._errors import MomriskError, show
from ._validation import MAX_DEGREE

Monomial = tuple[tuple[str, int], ...]
Terms = dict[Monomial, float]

# Limits on what `parse_polynomial` accepts. Problem files may come from anywhere,
# so every resource the parser can be made to spend is bounded, and running into a
# bound is a clear MomriskError rather than a RecursionError, MemoryError or hang.
MAX_TEXT_LENGTH = 1_000_000
MAX_NESTING = 200
MAX_TERMS = 100_000
# Coefficient products (term pairs) one parse may spend expanding products and powers.
MAX_WORK = 1_000_000

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
# Identifiers that float() would read as non-finite numbers: as variable names they
# would only be confusing, and as numbers they are not allowed.
_NON_FINITE_NAMES = frozenset({"nan", "inf", "infinity"})


class _NonFinite(Exception):
    """Raised by the kernels when a coefficient overflows; callers add the context."""


# ---------------------------------------------------------------------------------
# Kernels on sparse terms. Shared by the `Polynomial` operators and the parser, which
# adds its resource checks around them.
# ---------------------------------------------------------------------------------


def _mul_monomials(a: Monomial, b: Monomial) -> Monomial:
    if not a:
        return b
    if not b:
        return a
    # `x*y*z` as written: disjoint and already in order.
    if a[-1][0] < b[0][0]:
        return a + b
    if b[-1][0] < a[0][0]:
        return b + a
    merged = dict(a)
    for name, e in b:
        merged[name] = merged.get(name, 0) + e
    return tuple(sorted(merged.items()))


def _add_into(acc: Terms, other: Terms, sign: float = 1.0) -> None:
    """`acc += sign * other`, in place, in time proportional to `len(other)`."""
    for m, c in other.items():
        value = acc.get(m, 0.0) + sign * c
        if not math.isfinite(value):
            raise _NonFinite
        acc[m] = value


def _mul_terms(a: Terms, b: Terms) -> Terms:
    out: Terms = {}
    for ma, ca in a.items():
        for mb, cb in b.items():
            m = _mul_monomials(ma, mb)
            out[m] = out.get(m, 0.0) + ca * cb
    if not all(math.isfinite(c) for c in out.values()):
        raise _NonFinite
    return out


def _scale_terms(a: Terms, factor: float) -> Terms:
    out = {m: c * factor for m, c in a.items()}
    if not all(math.isfinite(c) for c in out.values()):
        raise _NonFinite
    return out


def _div_terms(a: Terms, divisor: float) -> Terms:
    # True division rather than multiplying by 1/divisor: `3/10` is then the float
    # nearest 0.3, as a user writing it expects.
    out = {m: c / divisor for m, c in a.items()}
    if not all(math.isfinite(c) for c in out.values()):
        raise _NonFinite
    return out


def _pow_terms(a: Terms, n: int, mul: Callable[[Terms, Terms], Terms] = _mul_terms) -> Terms:
    """`a ** n` by repeated squaring; `mul` lets the parser meter each product."""
    if len(a) == 1:
        # One term: no expansion, so no work worth metering.
        ((m, c),) = a.items()
        try:
            coeff = c**n
        except OverflowError:
            raise _NonFinite from None
        if not math.isfinite(coeff):
            raise _NonFinite
        return {tuple((name, e * n) for name, e in m) if n else (): coeff}
    result: Terms = {(): 1.0}
    base = a
    while n:
        if n & 1:
            result = mul(result, base)
        n >>= 1
        if n:
            base = mul(base, base)
    return result


def _degree(terms: Terms) -> int:
    return max((sum(e for _, e in m) for m, c in terms.items() if c != 0.0), default=0)


def _as_scalar(value) -> float | None:
    """`value` as a float if it is a real scalar (not a bool), else `None`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    return float(value)


def _check_name(name, where: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise MomriskError(
            f"{where}: {name!r} is not a valid variable name; use ASCII letters, digits and '_', "
            "not starting with a digit"
        )
    if name.lower() in _NON_FINITE_NAMES:
        raise MomriskError(f"{where}: {name!r} cannot be a variable name (it reads as a non-finite number)")
    return name


# Sorts after every ASCII identifier; see `_descending`.
_LAST = ("\x7f", 0)


def _descending(m: Monomial) -> tuple:
    """Sort key of `m` giving lexicographically *descending* dense exponent rows.

    Rows compare at the first (sorted) variable where they differ, and the larger
    exponent there comes first. In sparse form that is: an earlier name, or the same
    name with a larger exponent, comes first; and a monomial that extends another
    one (`x*y` after `x`) comes first, which the `_LAST` sentinel arranges.
    """
    return tuple((name, -e) for name, e in m) + (_LAST,)


def _format_number(c: float) -> str:
    # Integral values print without '.0' (more readable, still exact); everything
    # else uses repr, the shortest string that reads back to the same float.
    if c.is_integer() and abs(c) < 1e15:
        return str(int(c))
    return repr(c)


def _format_monomial(m: Monomial) -> str:
    return "*".join(name if e == 1 else f"{name}^{e}" for name, e in m)


class Polynomial:
    r"""A sparse multivariate polynomial with float64 coefficients over named variables.

    Polynomials are immutable and canonical: `variables` lists, sorted, exactly the
    variables that occur with a nonzero exponent; the rows of `exponents` are unique
    and sorted (by total degree, then lexicographically descending); terms with a
    zero coefficient are dropped. Hence `==` is structural equality.

    Build them with `parse_polynomial`, `Polynomial.constant`, `Polynomial.variable`
    and the arithmetic operators, or from arrays:

    ```python
    p = parse_polynomial("-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q")
    x = Polynomial.variable("x")
    p2 = (x + 1) ** 2 / 4
    ```
    """

    __slots__ = ("_terms", "_variables", "_degree", "_dense")
    # Make numpy scalars defer to our reflected operators: `np.float64(2) * p`.
    __array_ufunc__ = None

    def __init__(self, variables: Iterable[str], exponents: ArrayLike, coeffs: ArrayLike):
        """**Arguments:**

        - `variables`: the names of the columns of `exponents`.
        - `exponents`: non-negative integers of shape `(n_terms, len(variables))`.
        - `coeffs`: the coefficients, shape `(n_terms,)`.

        Repeated rows are summed, zero terms and unused variables dropped.
        """
        names = tuple(variables)
        for name in names:
            _check_name(name, "Polynomial")
        if len(set(names)) != len(names):
            raise MomriskError(f"Polynomial: variable names must be unique, got {names}")
        exps = np.asarray(exponents)
        cs = np.asarray(coeffs, dtype=np.float64)
        if exps.size == 0:
            exps = exps.reshape(cs.shape[0] if cs.ndim == 1 else 0, len(names))
        if exps.ndim != 2 or exps.shape[1] != len(names):
            raise MomriskError(
                f"Polynomial: exponents must have shape (n_terms, {len(names)}), got {exps.shape}"
            )
        if cs.shape != (exps.shape[0],):
            raise MomriskError(f"Polynomial: coeffs must have shape ({exps.shape[0]},), got {cs.shape}")
        if exps.size and not (np.issubdtype(exps.dtype, np.integer) and exps.min() >= 0):
            raise MomriskError("Polynomial: exponents must be non-negative integers")
        terms: Terms = {}
        for row, c in zip(exps.tolist(), cs.tolist()):
            m = tuple(sorted((name, e) for name, e in zip(names, row) if e))
            terms[m] = terms.get(m, 0.0) + c
        self._init(terms)

    @classmethod
    def _from_terms(cls, terms: Terms) -> Polynomial:
        self = cls.__new__(cls)
        self._init(terms)
        return self

    def _init(self, terms: Terms) -> None:
        terms = {m: c for m, c in terms.items() if c != 0.0}
        if not all(math.isfinite(c) for c in terms.values()):
            raise MomriskError("Polynomial: coefficients must be finite (a coefficient is NaN or inf)")
        degrees = {m: sum(e for _, e in m) for m in terms}
        self._terms = {m: terms[m] for m in sorted(terms, key=lambda m: (degrees[m], _descending(m)))}
        self._variables = tuple(sorted({name for m in terms for name, _ in m}))
        self._degree = max(degrees.values(), default=0)
        # The dense arrays are built on first use: a parse of many variables stays
        # cheap, and the sparse terms are all the arithmetic needs.
        self._dense = None

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._dense is None:
            index = {name: j for j, name in enumerate(self._variables)}
            exps = np.zeros((len(self._terms), len(self._variables)), dtype=np.int64)
            for i, m in enumerate(self._terms):
                for name, e in m:
                    exps[i, index[name]] = e
            coeffs = np.fromiter(self._terms.values(), dtype=np.float64, count=len(self._terms))
            exps.setflags(write=False)
            coeffs.setflags(write=False)
            self._dense = (exps, coeffs)
        return self._dense

    @classmethod
    def constant(cls, c: float) -> Polynomial:
        """The constant polynomial `c` (finite)."""
        value = _as_scalar(c)
        if value is None or not math.isfinite(value):
            raise MomriskError(f"Polynomial.constant: c must be a finite number, got {show(c)}")
        return cls._from_terms({(): value})

    @classmethod
    def variable(cls, name: str) -> Polynomial:
        """The polynomial `name` (an ASCII identifier)."""
        return cls._from_terms({((_check_name(name, "Polynomial.variable"), 1),): 1.0})

    @property
    def variables(self) -> tuple[str, ...]:
        """The variables that occur, sorted."""
        return self._variables

    @property
    def exponents(self) -> np.ndarray:
        """Read-only int64 array of shape `(n_terms, len(variables))`, unique sorted rows."""
        return self._arrays()[0]

    @property
    def coeffs(self) -> np.ndarray:
        """Read-only float64 array of shape `(n_terms,)`, no zeros."""
        return self._arrays()[1]

    @property
    def degree(self) -> int:
        """The total degree (0 for constants, including the zero polynomial)."""
        return self._degree

    def degree_in(self, name: str) -> int:
        """The degree in the variable `name`; 0 if it does not occur."""
        return max((e for m in self._terms for v, e in m if v == name), default=0)

    def to_dict(self) -> dict[tuple[int, ...], float]:
        """`{exponent row: coefficient}`, the rows indexed like `variables`."""
        exps, coeffs = self._arrays()
        return {tuple(row): c for row, c in zip(exps.tolist(), coeffs.tolist())}

    def evaluate(self, values: Mapping[str, ArrayLike]) -> jax.Array:
        """Evaluate with JAX, broadcasting over the arrays given for the variables.

        The same as `self.function(values)`; see `PolynomialFunction`.

        **Arguments:**

        - `values`: an array (or scalar) for each variable of the polynomial; extra
            entries are ignored, so one mapping can serve several polynomials.

        **Returns:** $P$ at the broadcast points.
        """
        return self.function(values)

    @property
    def function(self) -> "PolynomialFunction":
        """This polynomial as a pytree: static monomials, the coefficients an array leaf."""
        return PolynomialFunction(tuple(self._terms), np.fromiter(self._terms.values(), np.float64, len(self._terms)))

    def substitute(self, values: Mapping[str, "Polynomial | float"]) -> "Polynomial":
        r"""The composition $P(\dots, v \mapsto q_v, \dots)$: variables replaced by polynomials or numbers.

        Exact in the sense of float arithmetic on the terms: nothing is dropped, so a
        term that cancels on paper (a rotation by 45 degrees, say) may remain as a
        coefficient of size $10^{-17}$. Variables not listed are kept.

        **Arguments:**

        - `values`: `{name: Polynomial or number}`.

        **Returns:** the composed `Polynomial`.
        """
        subs = {}
        for name, q in values.items():
            subs[name] = q._terms if isinstance(q, Polynomial) else Polynomial._coerce(q)
            if subs[name] is None:
                raise MomriskError(f"substitute: the value for {name!r} must be a Polynomial or a number, got {q!r}")
        out: Terms = {}
        for m, c in self._terms.items():
            term: Terms = {(): c}
            for name, e in m:
                term = _mul_terms(term, _pow_terms(subs[name], e) if name in subs else {((name, e),): 1.0})
            _add_into(out, term)
        return Polynomial._from_terms(out)

    def separable_parts(self) -> tuple[float, tuple[Polynomial, ...]]:
        r"""Split $P = c + \sum_g f_g$ into parts in pairwise disjoint sets of variables.

        The parts are the connected components of the graph linking two variables
        when they occur in a common monomial, so the split is the finest possible.

        **Returns:** `(c, parts)`: the constant term and the parts, none of which has
        a constant term, ordered by their first variable.
        """
        parent = {name: name for name in self._variables}

        def find(name):
            while parent[name] != name:
                parent[name] = parent[parent[name]]
                name = parent[name]
            return name

        for m in self._terms:
            for (a, _), (b, _) in zip(m, m[1:]):
                ra, rb = find(a), find(b)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
        groups: dict[str, Terms] = {}
        for m, c in self._terms.items():
            if m:
                groups.setdefault(find(m[0][0]), {})[m] = c
        parts = tuple(Polynomial._from_terms(groups[root]) for root in sorted(groups))
        return self._terms.get((), 0.0), parts

    # --- arithmetic -------------------------------------------------------------

    @staticmethod
    def _coerce(other) -> Terms | None:
        if isinstance(other, Polynomial):
            return other._terms
        value = _as_scalar(other)
        if value is None:
            return None
        if not math.isfinite(value):
            raise MomriskError(f"polynomial arithmetic: scalars must be finite, got {show(other)}")
        return {(): value}

    @staticmethod
    def _result(compute: Callable[[], Terms], op: str) -> Polynomial:
        try:
            return Polynomial._from_terms(compute())
        except _NonFinite:
            raise MomriskError(f"polynomial arithmetic: a coefficient overflowed to inf in {op}") from None

    def _sum(self, other, sign: float, reflected: bool = False):
        b = self._coerce(other)
        if b is None:
            return NotImplemented

        def compute():
            if reflected:  # other - self
                acc = dict(b)
                _add_into(acc, self._terms, -1.0)
            else:
                acc = dict(self._terms)
                _add_into(acc, b, sign)
            return acc

        return self._result(compute, "'+'" if sign > 0 else "'-'")

    def __add__(self, other):
        return self._sum(other, 1.0)

    __radd__ = __add__

    def __sub__(self, other):
        return self._sum(other, -1.0)

    def __rsub__(self, other):
        return self._sum(other, -1.0, reflected=True)

    def __mul__(self, other):
        b = self._coerce(other)
        if b is None:
            return NotImplemented
        return self._result(lambda: _mul_terms(self._terms, b), "'*'")

    __rmul__ = __mul__

    def __neg__(self):
        return Polynomial._from_terms({m: -c for m, c in self._terms.items()})

    def __pos__(self):
        return self

    def __pow__(self, n):
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
            raise MomriskError(f"polynomial power: exponent must be a non-negative integer, got {show(n)}")
        return self._result(lambda: _pow_terms(self._terms, int(n)), "'**'")

    def __truediv__(self, other):
        value = _as_scalar(other)
        if value is None:
            return NotImplemented
        if value == 0.0 or not math.isfinite(value):
            raise MomriskError(f"polynomial division: the divisor must be a nonzero finite number, got {show(other)}")
        return self._result(lambda: _div_terms(self._terms, value), "'/'")

    def __eq__(self, other):
        if not isinstance(other, Polynomial):
            return NotImplemented
        return self._terms == other._terms

    def __hash__(self):
        return hash(frozenset(self._terms.items()))

    def __str__(self):
        pieces = []
        for m, c in self._terms.items():
            magnitude = abs(c)
            if not m:
                body = _format_number(magnitude)
            elif magnitude == 1.0:
                body = _format_monomial(m)
            else:
                body = f"{_format_number(magnitude)}*{_format_monomial(m)}"
            if pieces:
                pieces.append(f" - {body}" if c < 0 else f" + {body}")
            else:
                pieces.append(f"-{body}" if c < 0 else body)
        return "".join(pieces) or "0"

    def __repr__(self):
        return f"parse_polynomial({str(self)!r})"


# ---------------------------------------------------------------------------------
# Parser
# ---------------------------------------------------------------------------------

# One token per match, after optional whitespace: a number, a name, '**', or any
# other single non-space character (an operator, or a bad character the parser reports).
# `findall` then returns plain strings, which is several times faster than match
# objects on long inputs; columns are only worked out for an error message.
_TOKEN = re.compile(
    r"[ \t\r\n]*((?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|[A-Za-z_][A-Za-z0-9_]*|\*\*|[^ \t\r\n])"
)
_NUMBER_START = frozenset("0123456789.")
_NAME_START = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_")
_OPERATORS = frozenset({"+", "-", "*", "/", "^", "**", "(", ")"})
# Binding strength of the operators on the shunting-yard stack. '^' never goes on
# the stack: its exponent is a literal, so it is applied as soon as it is read.
_PRECEDENCE = {"+": 1, "-": 1, "*": 2, "/": 2, "neg": 3}


def _kind(token: str) -> str:
    if not token:
        return "end"
    first = token[0]
    if first in _NAME_START:
        return "name"
    if first in _NUMBER_START and token != ".":
        return "number"
    return "operator" if token in _OPERATORS else "bad"


class _Operand:
    """A parsed sub-expression: its terms (owned by the parser) and a degree bound.

    The bound is exact except after a sum whose leading terms cancelled; the limit
    checks recompute it exactly before rejecting anything.
    """

    __slots__ = ("terms", "degree")

    def __init__(self, terms: Terms, degree: int):
        self.terms = terms
        self.degree = degree


class _Parser:
    """One parse of one string: its tokens, the shunting-yard stacks and the budgets.

    Positions are token indices; `error` turns one into a column.
    """

    def __init__(self, text: str):
        self.text = text
        # Two empty strings mark the end, so lookahead never runs off the list.
        self.tokens = _TOKEN.findall(text) + ["", ""]
        self.work_left = MAX_WORK

    def column(self, i: int) -> int:
        """The 1-based column of token `i` (one past the end for the end marker)."""
        if i >= len(self.tokens) - 2:
            return len(self.text) + 1
        match = next(itertools.islice(_TOKEN.finditer(self.text), i, None))
        return match.start(1) + 1

    def error(self, message: str, i: int | None = None, hint: str = "") -> MomriskError:
        where = "" if i is None else f" at column {self.column(i)}"
        return MomriskError(f"polynomial: {message}{where}{'; ' + hint if hint else ''}")

    def describe(self, i: int) -> str:
        return repr(self.tokens[i]) if self.tokens[i] else "end of input"

    def bad_character(self, i: int) -> MomriskError:
        char = self.tokens[i]
        if char in "<>=!":
            # "x1^2 + x2^2 <= 1": the bound belongs in the constraint's fields.
            hint = (
                "a polynomial is one side of the constraint: put the bound in lower/upper, "
                "e.g. polynomial = \"x1^2 + x2^2\" with upper = 1"
            )
        elif char.isalnum() or ord(char) > 127:
            hint = "variable names are ASCII letters, digits and '_'"
        else:
            hint = "expected a number, a variable or one of + - * / ^ ( )"
        return self.error(f"unexpected character {char!r}", i, hint)

    def number(self, i: int) -> float:
        value = float(self.tokens[i])
        if not math.isfinite(value):
            raise self.error(f"number {self.tokens[i]!r} overflows float64", i)
        return value

    def variable(self, i: int) -> str:
        name = self.tokens[i]
        if name.lower() in _NON_FINITE_NAMES:
            raise self.error(f"{name!r} is not allowed", i, "coefficients must be finite numbers")
        return name

    def operand(self, kind: str, i: int) -> _Operand:
        if kind == "number":
            return _Operand({(): self.number(i)}, 0)
        return _Operand({((self.variable(i), 1),): 1.0}, 1)

    def overflow(self, i: int) -> MomriskError:
        return self.error(f"a coefficient overflows float64 (inf) in the {self.tokens[i]!r}", i)

    def exponent(self, i: int) -> int:
        """The literal exponent after the '^' at token `i`."""
        text = self.tokens[i + 1]
        # A number token is ASCII, so isdigit() means a plain integer literal.
        if _kind(text) != "number" or not text.isdigit():
            raise self.error("exponent must be a non-negative integer", i + 1, f"found {self.describe(i + 1)}")
        # Compare lengths first: int() of a huge literal would itself be slow.
        if len(text.lstrip("0")) > len(str(MAX_DEGREE)) or int(text) > MAX_DEGREE:
            raise self.error(f"exponent {text} exceeds the limit {MAX_DEGREE}", i + 1)
        if self.tokens[i + 2] in ("^", "**"):
            raise self.error(f"repeated {self.tokens[i + 2]!r} is ambiguous", i + 2, "use parentheses, e.g. (x^2)^3")
        return int(text)

    def check_degree(self, degree: int, operands: tuple[_Operand, ...], i: int, factor: int = 1) -> int:
        if degree > MAX_DEGREE:
            # The bound may be loose after a cancellation: recompute before refusing.
            degree = sum(_degree(a.terms) for a in operands) * factor
            if degree > MAX_DEGREE:
                raise self.error(f"degree {degree} exceeds the limit {MAX_DEGREE}", i)
        return degree

    def spend(self, work: int, i: int) -> None:
        self.work_left -= work
        if self.work_left < 0:
            raise self.error(f"expansion too large (more than {MAX_WORK} coefficient operations)", i)

    def check_size(self, terms: Terms, i: int) -> None:
        if len(terms) > MAX_TERMS:
            raise self.error(f"more than {MAX_TERMS} terms after expansion", i)

    def mul(self, a: Terms, b: Terms, i: int) -> Terms:
        """A metered product (the degree is checked by the caller)."""
        self.spend(len(a) * len(b), i)
        out = _mul_terms(a, b)
        self.check_size(out, i)
        return out

    def product(self, i: int) -> tuple[_Operand, int]:
        """Read a product of plain factors `c * x^2 * y ...` starting at token `i`.

        A fast path for the bulk of any long polynomial: it builds the single term
        directly, with the same arithmetic in the same order as the general
        operator machinery, which is left to handle anything else (e.g. `*`
        followed by `(` or `-`). Returns the term and the next token's index.
        """
        tokens = self.tokens
        coeff, powers, degree = 1.0, {}, 0
        op = i  # the operator the next error is reported at
        while True:
            kind, start, n = _kind(tokens[i]), i, 1
            if tokens[i + 1] in ("^", "**"):
                n = self.exponent(i + 1)
                op = i + 1
                i += 2
            i += 1
            if kind == "number":
                try:
                    value = self.number(start) ** n
                except OverflowError:
                    raise self.overflow(op) from None
                coeff *= value
                if not math.isfinite(coeff):
                    raise self.overflow(op)
            else:
                name = self.variable(start)
                powers[name] = powers.get(name, 0) + n
                degree += n
                if degree > MAX_DEGREE:
                    raise self.error(f"degree {degree} exceeds the limit {MAX_DEGREE}", op)
            if tokens[i] == "*" and _kind(tokens[i + 1]) in ("number", "name"):
                op = i
                i += 1
                continue
            self.spend(1, i - 1)
            monomial = tuple(sorted((name, e) for name, e in powers.items() if e))
            return _Operand({monomial: coeff}, degree), i

    def apply(self, op: str, i: int, operands: list[_Operand]) -> None:
        """Pop the operands of `op` (token `i`), push its result."""
        try:
            if op == "neg":
                a = operands[-1]
                self.spend(len(a.terms), i)
                a.terms = _scale_terms(a.terms, -1.0)
                return
            b = operands.pop()
            a = operands[-1]
            if op == "*":
                a.degree = self.check_degree(a.degree + b.degree, (a, b), i)
                a.terms = self.mul(a.terms, b.terms, i)
            elif op == "/":
                if any(b.terms):
                    names = sorted({name for m in b.terms for name, _ in m})
                    raise self.error(
                        "division by a non-constant",
                        i,
                        f"the divisor depends on {', '.join(names)}; '/' only divides by a nonzero constant",
                    )
                divisor = b.terms.get((), 0.0)
                if divisor == 0.0:
                    raise self.error("division by zero", i)
                self.spend(len(a.terms), i)
                a.terms = _div_terms(a.terms, divisor)
            else:
                # Every operand's terms are a fresh dict owned by the parser, so merge
                # the smaller one into the larger in place: a sum of n terms then
                # costs O(n) in total, not O(n^2).
                self.spend(min(len(a.terms), len(b.terms)), i)
                if len(a.terms) >= len(b.terms):
                    _add_into(a.terms, b.terms, 1.0 if op == "+" else -1.0)
                else:
                    big = _scale_terms(b.terms, -1.0) if op == "-" else b.terms
                    _add_into(big, a.terms)
                    a.terms = big
                a.degree = max(a.degree, b.degree)
                self.check_size(a.terms, i)
        except _NonFinite:
            raise self.overflow(i) from None

    def power(self, base: _Operand, i: int) -> None:
        """Raise `base` to the exponent after the '^' at token `i`."""
        n = self.exponent(i)
        base.degree = self.check_degree(base.degree * n, (base,), i, factor=n)
        try:
            base.terms = _pow_terms(base.terms, n, mul=lambda a, b: self.mul(a, b, i))
        except _NonFinite:
            raise self.overflow(i) from None
        self.check_size(base.terms, i)

    def parse(self) -> Terms:
        tokens = self.tokens
        if not tokens[0]:
            raise MomriskError("polynomial: empty input; expected a polynomial such as 'x1^2 + 0.5*q'")
        operands: list[_Operand] = []
        ops: list[tuple[str, int]] = []  # (operator, '(' or 'neg'; its token index)
        depth = 0
        expect_operand = True
        i = 0
        while True:
            text = tokens[i]
            kind = _kind(text)
            if kind == "bad":
                raise self.bad_character(i)
            if expect_operand:
                if kind == "number" or kind == "name":
                    # Negation commutes exactly with products, so look past it.
                    left = ops[-2 if ops[-1][0] == "neg" and len(ops) > 1 else -1][0] if ops else None
                    if left == "*" or left == "/":
                        # Inside a product or quotient: keep its left-to-right order.
                        operands.append(self.operand(kind, i))
                        i += 1
                    else:
                        operand, i = self.product(i)
                        operands.append(operand)
                    expect_operand = False
                    continue
                if text == "(":
                    depth += 1
                    if depth > MAX_NESTING:
                        raise self.error(f"parentheses nested deeper than {MAX_NESTING}", i)
                    ops.append(("(", i))
                elif text == "-":
                    # Fold runs of unary minus as they are read, so `- - - ... x`
                    # costs nothing however long it is.
                    if ops and ops[-1][0] == "neg":
                        ops.pop()
                    else:
                        ops.append(("neg", i))
                elif text != "+":  # unary plus is a no-op
                    raise self.error(
                        f"unexpected {self.describe(i)}", i, "expected a number, a variable or '('"
                    )
                i += 1
                continue
            if kind == "end":
                break
            if text == "(" and _kind(tokens[i - 1]) == "name":
                raise self.error(
                    f"{tokens[i - 1]}(...) reads as a function call",
                    i - 1,
                    "only polynomials are accepted: numbers, variables, + - * / ^ and parentheses "
                    f"(for a product write {tokens[i - 1]}*(...))",
                )
            if kind == "number" or kind == "name" or text == "(":
                raise self.error(
                    f"missing operator before {text!r}", i, "implicit multiplication is not allowed, write '*'"
                )
            if text == "^" or text == "**":
                # The exponent is a literal, so '^' binds tightest and applies at once
                # to the operand just read: `-x^2` is `-(x^2)`, `2*x^2` is `2*(x^2)`.
                self.power(operands[-1], i)
                i += 2
                continue
            if text == ")":
                while ops and ops[-1][0] != "(":
                    self.apply(*ops.pop(), operands)
                if not ops:
                    raise self.error("unexpected ')'", i, "it has no matching '('")
                ops.pop()
                depth -= 1
            else:  # a binary operator; all are left-associative
                precedence = _PRECEDENCE[text]
                while ops and ops[-1][0] != "(" and _PRECEDENCE[ops[-1][0]] >= precedence:
                    self.apply(*ops.pop(), operands)
                ops.append((text, i))
                expect_operand = True
            i += 1
        while ops:
            op, i = ops.pop()
            if op == "(":
                raise self.error("unclosed '('", i, "add a matching ')'")
            self.apply(op, i, operands)
        (result,) = operands
        return result.terms


def parse_polynomial(text: str) -> Polynomial:
    """Parse a polynomial such as `"-x1^4 + 0.5*(x1^2 - x2^2) + 0.1*q"`.

    The grammar: numbers (`2`, `0.5`, `1e-3`), variables (ASCII identifiers), `+`,
    `-` (also unary), `*`, `/` by a nonzero constant, `^` or `**` with a
    non-negative integer literal exponent, and parentheses. Multiplication must be
    written: `2x` is an error. Whitespace (including newlines) is ignored.

    **Arguments:**

    - `text`: the polynomial, at most 1,000,000 characters; expanded, at most
        100,000 terms of total degree at most 400.

    **Returns:** the expanded `Polynomial`.

    **Raises:** `MomriskError` for any malformed or oversized input, with a message
    starting `polynomial:` that says what was expected and at which column.
    """
    if not isinstance(text, str):
        raise MomriskError(f"polynomial: expected a string, got {type(text).__name__}")
    if len(text) > MAX_TEXT_LENGTH:
        raise MomriskError(f"polynomial: input longer than {MAX_TEXT_LENGTH} characters")
    return Polynomial._from_terms(_Parser(text).parse())


class PolynomialFunction(eqx.Module):
    r"""A polynomial as a JAX function and a pytree: the monomials are structure, the coefficients data.

    Two polynomials with the same monomials and other coefficients have the same
    tree structure, so a function traced for one runs for the other without
    compiling again, and they can be stacked and `vmap`ped over.

    **Fields:**

    - `monomials`: static; each a tuple of `(variable, exponent)` pairs.
    - `coeffs`: float64 array of shape `(n_terms,)`.
    """

    monomials: tuple[tuple[tuple[str, int], ...], ...] = eqx.field(static=True)
    coeffs: Float[Array, " terms"] = eqx.field(converter=jnp.asarray)

    @property
    def variables(self) -> tuple[str, ...]:
        return tuple(sorted({name for m in self.monomials for name, _ in m}))

    def __call__(self, values: Mapping[str, ArrayLike]) -> jax.Array:
        r"""$\sum_k c_k \prod_v v^{e_{kv}}$ at the broadcast `values` (extra names ignored).

        Powers use `jax.lax.integer_pow`, so the result can be differentiated (with
        finite derivatives at 0) and traced under `jax.jit`.
        """
        arrays = {}
        for name in self.variables:
            try:
                arrays[name] = jnp.asarray(values[name])
            except KeyError:
                raise MomriskError(
                    f"polynomial evaluation: no value for variable {name!r}; "
                    f"pass one for each of {', '.join(self.variables)}"
                ) from None
        powers: dict[tuple[str, int], jax.Array] = {}
        total = None
        for k, m in enumerate(self.monomials):
            term = None
            for name, e in m:
                p = powers.get((name, e))
                if p is None:
                    p = powers[(name, e)] = jax.lax.integer_pow(arrays[name], e)
                term = p if term is None else term * p
            # Multiplying by c (even 1.0) also promotes integer inputs to floating point.
            c = self.coeffs[k]
            term = c if term is None else c * term
            total = term if total is None else total + term
        return jnp.zeros_like(self.coeffs, shape=()) if total is None else total

