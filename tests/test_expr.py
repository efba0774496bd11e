"""The expression whitelist: known parses, and refusals that prove nothing executes."""
from __future__ import annotations

import math
import os

import pytest
import sympy

from diffplan.problem.expr import FUNCTIONS, ExprError, parse_constant, parse_expr, to_text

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


# Each whitelisted name, written out here rather than read from FUNCTIONS: the sympy function it
# must build, and its value at a fixed point by Python's math module.
KNOWN_FUNCTIONS = {
    "sin": (sympy.sin, (0.3,), math.sin(0.3)),
    "cos": (sympy.cos, (0.3,), math.cos(0.3)),
    "tan": (sympy.tan, (0.3,), math.tan(0.3)),
    "exp": (sympy.exp, (0.3,), math.exp(0.3)),
    "log": (sympy.log, (0.3,), math.log(0.3)),
    "sqrt": (sympy.sqrt, (0.3,), math.sqrt(0.3)),
    "tanh": (sympy.tanh, (0.3,), math.tanh(0.3)),
    "abs": (sympy.Abs, (-0.3,), 0.3),
    "sinh": (sympy.sinh, (0.3,), math.sinh(0.3)),
    "cosh": (sympy.cosh, (0.3,), math.cosh(0.3)),
    "atan": (sympy.atan, (0.3,), math.atan(0.3)),
    "asin": (sympy.asin, (0.3,), math.asin(0.3)),
    "acos": (sympy.acos, (0.3,), math.acos(0.3)),
    "atan2": (sympy.atan2, (0.4, -0.3), math.atan2(0.4, -0.3)),  # second quadrant: pi - atan(4/3)
    "sign": (sympy.sign, (-0.3,), -1.0),
}


def test_the_whitelist_is_the_documented_one():
    # the module docstring and docs/problem-format.md list exactly these
    assert set(FUNCTIONS) == set(KNOWN_FUNCTIONS)
    assert {name: arity for name, (_, arity) in FUNCTIONS.items()} == {
        name: len(args) for name, (_, args, _) in KNOWN_FUNCTIONS.items()}


@pytest.mark.parametrize("name", sorted(KNOWN_FUNCTIONS))
def test_every_whitelisted_function_builds_the_right_sympy_function(name):
    fn, args, _ = KNOWN_FUNCTIONS[name]
    symbols = [x, y][:len(args)] if name != "atan2" else [y, x]
    text = f"{name}({', '.join(str(s) for s in symbols)})"
    assert parse_expr(text, NAMES) == fn(*symbols)


@pytest.mark.parametrize("name", sorted(KNOWN_FUNCTIONS))
def test_every_whitelisted_function_has_its_known_value(name):
    _, args, value = KNOWN_FUNCTIONS[name]
    text = f"{name}({', '.join(repr(a) for a in args)})"
    assert parse_constant(text) == pytest.approx(value, rel=1e-14, abs=1e-15)
    # the same through symbols, substituted afterwards
    symbols = [x, y][:len(args)]
    expr = parse_expr(f"{name}({', '.join(str(s) for s in symbols)})", NAMES)
    assert float(expr.subs(dict(zip(symbols, args)))) == pytest.approx(value, rel=1e-14, abs=1e-15)


def test_known_constant_values():
    assert parse_constant("pi") == math.pi
    assert parse_constant("-pi/2") == -math.pi / 2
    assert parse_constant("exp(1)") == pytest.approx(math.e, rel=1e-15)
    assert parse_constant("2**-3 + 3*0.5") == 1.625
    assert parse_constant("atan2(-1, -1)") == pytest.approx(-3 * math.pi / 4, rel=1e-15)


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
