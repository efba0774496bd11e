"""The expression whitelist: known parses, and refusals that prove nothing executes."""
from __future__ import annotations

import os

import pytest
import sympy

from diffplan.expr import FUNCTIONS, ExprError, parse_constant, parse_expr, to_text

x, y = sympy.Symbol("x", real=True), sympy.Symbol("y", real=True)
NAMES = {"x": x, "y": y, "r": sympy.Float(0.5)}


@pytest.mark.parametrize("text, expected", [
    ("x*cos(y) + 2", x * sympy.cos(y) + 2),
    ("-x**2 / 4", -x**2 / 4),
    ("+x - -y", x + y),
    ("r*x", sympy.Float(0.5) * x),
    ("pi", sympy.pi),
    ("atan2(y, x)", sympy.atan2(y, x)),
    ("abs(x) + sign(y)", sympy.Abs(x) + sympy.sign(y)),
    ("sqrt(exp(x)) * log(2)", sympy.sqrt(sympy.exp(x)) * sympy.log(2)),
    ("1.0 * x", x),  # integral floats are Integers: 1.0*x and x are the same expression
    ("2**10", sympy.Integer(1024)),
    ("  x  ", x),
])
def test_known_parses(text, expected):
    assert parse_expr(text, NAMES) == expected


def test_every_whitelisted_function_parses():
    for name, (fn, arity) in FUNCTIONS.items():
        args = ", ".join(["x", "y"][:arity])
        assert parse_expr(f"{name}({args})", NAMES) == fn(*[x, y][:arity])


def test_constants():
    assert parse_constant("2*pi") == pytest.approx(6.283185307179586)
    assert parse_constant("sqrt(2)/2") == pytest.approx(0.7071067811865476)
    with pytest.raises(ExprError):
        parse_constant("x")


ATTACKS = [
    ("__import__('os').system('touch PWNED')", "attribute access (`.system`) is not allowed"),
    ("__import__('os')", "unknown function `__import__`"),
    ("open('PWNED', 'w')", "unknown function `open`"),
    ("x.__class__", "attribute access (`.__class__`) is not allowed"),
    ("().__class__.__bases__[0].__subclasses__()", "attribute access"),
    ("x[0]", "subscripts (`[...]`) are not allowed"),
    ("(lambda: 1)()", "only the functions"),
    ("lambda: 1", "lambda is not allowed"),
    ("[i for i in range(3)]", "comprehensions are not allowed"),
    ("sum(i for i in (1, 2))", "unknown function `sum`"),
    ("sin(x=1)", "keyword arguments are not allowed (in sin(...))"),
    ("'abc'", "strings are not allowed in expressions"),
    ("x + 'a'", "strings are not allowed in expressions"),
    ("9**9**9**9", "exponent too large: |387420489| > 100"),
    ("10**400", "exponent too large: |400| > 100"),
    ("1e10**40", "number too large: 10000000000**40 exceeds 1e300"),
    ("(10**99)**4", "number too large"),
    ("x**1000", "exponent too large: |1000| > 100"),
    ("x ^ 2", "`^` is not a power here; write ** for powers"),
    ("x if y else 1", "conditional expressions are not allowed"),
    ("x < y", "comparisons are not allowed"),
    ("(y := 1)", "assignment (`:=`) is not allowed"),
    ("z + 1", "undeclared symbol `z`"),
    ("sin", "`sin` is a function; call it as sin(...)"),
    ("x(1)", "`x` is not a function"),
    ("sin(x, y)", "sin takes 1 argument, got 2"),
    ("1/0", "division by zero"),
    ("x +", "invalid expression 'x +'"),
    ("import os", "invalid expression"),
    ("x; y", "invalid expression"),
    ("1j", "complex numbers are not allowed"),
    ("True", "True is not allowed in an expression"),
    ("log(-1)", "is not real"),
    ("(" * 500 + "x" + ")" * 500, "too many nested parentheses"),
    ("-" * 100_00 + "x", "expression too long"),
    ("-" * 9000 + "x", "too deeply nested"),
]


@pytest.mark.parametrize("text, message", ATTACKS, ids=[a[0][:30] for a in ATTACKS])
def test_refused_and_nothing_executes(text, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ExprError) as info:
        parse_expr(text, NAMES)
    assert message in info.value.message
    assert os.listdir(tmp_path) == []  # no PWNED, nothing written


def test_refusal_points_at_the_offending_column():
    with pytest.raises(ExprError) as info:
        parse_expr("x + y.real", NAMES)
    assert info.value.offset == 4
    with pytest.raises(ExprError) as info:
        parse_expr("  cos(x) + z", NAMES)
    assert info.value.offset == 11


def test_huge_power_is_refused_quickly():
    import time

    start = time.perf_counter()
    with pytest.raises(ExprError):
        parse_expr("2**2**2**2**2**2**2", NAMES)
    assert time.perf_counter() - start < 1.0


def test_to_text_round_trips():
    for e in [x * sympy.cos(y) - sympy.Abs(x) / 3, sympy.Float(0.25) * x**2, sympy.exp(1) * y,
              sympy.atan2(y, x) + sympy.pi]:
        assert parse_expr(to_text(e), NAMES) == e
