"""Expressions of problem files: a whitelisted `ast` walk that builds sympy directly.

The text is parsed with Python's `ast` (mode="eval") and every node is checked
against a whitelist before anything is built: numbers, declared names, `pi`,
unary +/-, binary + - * / **, and calls by plain name of the functions in
`FUNCTIONS`. Nothing is ever evaluated as Python and no raw text reaches
`sympy.sympify`, so a problem file cannot run code. Numeric powers are bounded
before sympy sees them (sympy would compute `9**9**9**9` exactly).

Functions (`FUNCTIONS`): sin cos tan exp log sqrt tanh abs sinh cosh atan asin
acos atan2 sign. Constant: pi.
"""
from __future__ import annotations

import ast
import math
from collections.abc import Mapping
from typing import Callable

import sympy
from sympy.printing.str import StrPrinter

__all__ = [
    "FUNCTIONS", "CONSTANTS", "RESERVED", "MAX_LENGTH", "MAX_EXPONENT", "MAX_LOG10", "MAX_NUMBER",
    "ExprError", "number", "parse_expr", "parse_constant", "to_text",
]

# name in a problem file -> (sympy function, number of arguments).
# system.py maps each sympy function to torch; keep the two lists together.
FUNCTIONS: dict[str, tuple[Callable[..., sympy.Expr], int]] = {
    "sin": (sympy.sin, 1),
    "cos": (sympy.cos, 1),
    "tan": (sympy.tan, 1),
    "exp": (sympy.exp, 1),
    "log": (sympy.log, 1),
    "sqrt": (sympy.sqrt, 1),
    "tanh": (sympy.tanh, 1),
    "abs": (sympy.Abs, 1),
    "sinh": (sympy.sinh, 1),
    "cosh": (sympy.cosh, 1),
    "atan": (sympy.atan, 1),
    "asin": (sympy.asin, 1),
    "acos": (sympy.acos, 1),
    "atan2": (sympy.atan2, 2),
    "sign": (sympy.sign, 1),
}
CONSTANTS: dict[str, sympy.Expr] = {"pi": sympy.pi}
RESERVED = frozenset(FUNCTIONS) | frozenset(CONSTANTS)

MAX_LENGTH = 10_000  # characters of one expression
MAX_EXPONENT = 100  # |n| of a numeric exponent
MAX_LOG10 = 300  # a numeric power may not exceed ~1e300 in magnitude
MAX_NUMBER = 1e300

_FUNCTION_LIST = ", ".join(FUNCTIONS)
_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_REFUSED_BINOPS = {ast.BitXor: "`^` is not a power here; write ** for powers",
                   ast.FloorDiv: "`//` is not allowed; use /",
                   ast.Mod: "`%` is not allowed",
                   ast.MatMult: "`@` is not allowed",
                   ast.LShift: "`<<` is not allowed", ast.RShift: "`>>` is not allowed",
                   ast.BitAnd: "`&` is not allowed", ast.BitOr: "`|` is not allowed"}
_REFUSED_NODES = {
    ast.Attribute: "attribute access (`.{attr}`) is not allowed",
    ast.Subscript: "subscripts (`[...]`) are not allowed",
    ast.Lambda: "lambda is not allowed",
    ast.ListComp: "comprehensions are not allowed",
    ast.SetComp: "comprehensions are not allowed",
    ast.DictComp: "comprehensions are not allowed",
    ast.GeneratorExp: "comprehensions are not allowed",
    ast.Compare: "comparisons are not allowed",
    ast.BoolOp: "`and`/`or` are not allowed",
    ast.IfExp: "conditional expressions are not allowed",
    ast.NamedExpr: "assignment (`:=`) is not allowed",
    ast.Starred: "`*` unpacking is not allowed",
    ast.JoinedStr: "strings are not allowed in expressions",
    ast.Await: "`await` is not allowed",
    ast.Yield: "`yield` is not allowed",
    ast.YieldFrom: "`yield` is not allowed",
    ast.List: "lists are not allowed inside an expression",
    ast.Tuple: "tuples are not allowed inside an expression",
    ast.Set: "sets are not allowed inside an expression",
    ast.Dict: "dicts are not allowed inside an expression",
}


class ExprError(ValueError):
    """A refused expression; `offset` is the 0-based column in the text, if known."""

    def __init__(self, message: str, offset: int | None = None):
        super().__init__(message)
        self.message = message
        self.offset = offset


def number(value: int | float) -> sympy.Expr:
    """A YAML/Python number as sympy: integral values as Integer, others as Float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ExprError(f"expected a number, got {value!r}")
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ExprError(f"numbers must be finite, got {value!r}")
        if value.is_integer() and abs(value) < 2**53:
            return sympy.Integer(int(value))
        return sympy.Float(value)
    if abs(value) > MAX_NUMBER:
        raise ExprError(f"number too large (at most {MAX_NUMBER:g} in magnitude)")
    return sympy.Integer(value)


def parse_expr(text: str, names: Mapping[str, sympy.Expr], *, describe_names: str = "") -> sympy.Expr:
    """Parse `text` into a sympy expression over `names` (name -> symbol or value).

    Raises ExprError (with a column offset where one is known) for anything
    outside the whitelist. `describe_names` completes "undeclared symbol" errors.
    """
    if len(text) > MAX_LENGTH:
        raise ExprError(f"expression too long ({len(text)} characters, at most {MAX_LENGTH})")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        col = (exc.offset - 1) if exc.offset else None
        raise ExprError(f"invalid expression {text.strip()!r}: {exc.msg}", col) from None
    except (RecursionError, MemoryError):
        raise ExprError(f"invalid expression {text.strip()[:40]!r}: too deeply nested") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise ExprError(f"invalid expression {text.strip()[:40]!r}: {exc}") from None
    lead = len(text) - len(text.lstrip())
    try:
        result = _Builder(names, describe_names, lead).build(tree.body)
    except RecursionError:
        raise ExprError("expression too deeply nested") from None
    if result.has(sympy.zoo, sympy.oo, -sympy.oo, sympy.nan):
        raise ExprError(f"{text.strip()!r} is not finite (division by zero?)")
    if result.has(sympy.I):
        raise ExprError(f"{text.strip()!r} is not real")
    return result


def parse_constant(text: str, names: Mapping[str, sympy.Expr] | None = None) -> float:
    """A constant expression such as `2*pi`, `sqrt(2)/2` or (with `names`, the problem's
    parameters and their values) `2*r` as a float."""
    value = parse_expr(text, names or {})
    try:
        out = float(value)
    except (TypeError, OverflowError):
        raise ExprError(f"{text!r} is not a finite real number") from None
    if not math.isfinite(out):
        raise ExprError(f"{text!r} is not finite")
    return out


class _Builder:
    def __init__(self, names: Mapping[str, sympy.Expr], describe: str, lead: int):
        self.names = names
        self.describe = describe
        self.lead = lead  # leading spaces stripped before parsing

    def fail(self, message: str, node: ast.AST) -> ExprError:
        col = getattr(node, "col_offset", None)
        return ExprError(message, None if col is None else col + self.lead)

    def build(self, node: ast.AST) -> sympy.Expr:
        if isinstance(node, ast.Constant):
            return self.constant(node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.UnaryOp):
            if isinstance(node.op, ast.USub):
                return -self.build(node.operand)
            if isinstance(node.op, ast.UAdd):
                return self.build(node.operand)
            raise self.fail("only unary + and - are allowed", node)
        if isinstance(node, ast.BinOp):
            return self.binop(node)
        if isinstance(node, ast.Call):
            return self.call(node)
        for kind, message in _REFUSED_NODES.items():
            if isinstance(node, kind):
                raise self.fail(message.format(attr=getattr(node, "attr", "")), node)
        raise self.fail(f"{type(node).__name__} is not allowed in an expression; use numbers, "
                        f"declared names, pi, + - * / ** and the functions {_FUNCTION_LIST}", node)

    def constant(self, node: ast.Constant) -> sympy.Expr:
        value = node.value
        if isinstance(value, (str, bytes)):
            raise self.fail("strings are not allowed in expressions", node)
        if isinstance(value, bool) or value is None or value is Ellipsis:
            raise self.fail(f"{value!r} is not allowed in an expression", node)
        if isinstance(value, complex):
            raise self.fail("complex numbers are not allowed", node)
        try:
            return number(value)
        except ExprError as exc:
            raise self.fail(exc.message, node) from None

    def name(self, node: ast.Name) -> sympy.Expr:
        if node.id in self.names:
            return self.names[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        if node.id in FUNCTIONS:
            raise self.fail(f"`{node.id}` is a function; call it as {node.id}(...)", node)
        import difflib

        close = difflib.get_close_matches(node.id, list(self.names) + list(CONSTANTS), n=1)
        hint = f" (did you mean `{close[0]}`?)" if close else ""
        declared = f"; {self.describe}" if self.describe else ""
        raise self.fail(f"undeclared symbol `{node.id}`{hint}{declared}", node)

    def binop(self, node: ast.BinOp) -> sympy.Expr:
        op = type(node.op)
        if op in _REFUSED_BINOPS:
            raise self.fail(_REFUSED_BINOPS[op], node)
        if op not in _BINOPS:
            raise self.fail(f"operator {op.__name__} is not allowed", node)
        left = self.build(node.left)
        right = self.build(node.right)
        if op is ast.Add:
            return left + right
        if op is ast.Sub:
            return left - right
        if op is ast.Mult:
            return left * right
        if op is ast.Div:
            if right == 0:
                raise self.fail("division by zero", node)
            return left / right
        return self.power(left, right, node)

    def power(self, base: sympy.Expr, exponent: sympy.Expr, node: ast.AST) -> sympy.Expr:
        # Bound the size before sympy evaluates anything exactly.
        if exponent.is_number:
            try:
                e = float(exponent)
            except (TypeError, OverflowError):
                raise self.fail("exponent is not a finite real number", node) from None
            if abs(e) > MAX_EXPONENT:
                raise self.fail(f"exponent too large: |{_short(exponent)}| > {MAX_EXPONENT}", node)
            if base.is_number:
                try:
                    b = abs(float(base))
                except (TypeError, OverflowError):
                    raise self.fail("base is not a finite real number", node) from None
                if b == 0 and e < 0:
                    raise self.fail("division by zero (0 to a negative power)", node)
                if b > 0 and abs(e * math.log10(b)) > MAX_LOG10:
                    raise self.fail(f"number too large: {_short(base)}**{_short(exponent)} "
                                    f"exceeds 1e{MAX_LOG10}", node)
        return base ** exponent

    def call(self, node: ast.Call) -> sympy.Expr:
        if not isinstance(node.func, ast.Name):
            if isinstance(node.func, ast.Attribute):
                raise self.fail(f"attribute access (`.{node.func.attr}`) is not allowed", node.func)
            raise self.fail(f"only the functions {_FUNCTION_LIST} may be called, by plain name", node)
        fname = node.func.id
        if fname not in FUNCTIONS:
            if fname in self.names or fname in CONSTANTS:
                raise self.fail(f"`{fname}` is not a function", node)
            import difflib

            close = difflib.get_close_matches(fname, list(FUNCTIONS), n=1)
            hint = f" (did you mean `{close[0]}`?)" if close else ""
            raise self.fail(f"unknown function `{fname}`{hint}; allowed: {_FUNCTION_LIST}", node)
        if node.keywords:
            raise self.fail(f"keyword arguments are not allowed (in {fname}(...))", node)
        if any(isinstance(a, ast.Starred) for a in node.args):
            raise self.fail(f"`*` unpacking is not allowed (in {fname}(...))", node)
        fn, arity = FUNCTIONS[fname]
        if len(node.args) != arity:
            raise self.fail(f"{fname} takes {arity} argument{'s' if arity > 1 else ''}, "
                            f"got {len(node.args)}", node)
        return fn(*(self.build(a) for a in node.args))


def _short(value: sympy.Expr) -> str:
    text = str(value)
    return text if len(text) <= 20 else text[:17] + "..."


class _ProblemPrinter(StrPrinter):
    """Prints sympy back in the problem-file syntax (the whitelist's names)."""

    def _print_Abs(self, expr):
        return f"abs({self._print(expr.args[0])})"

    def _print_Exp1(self, expr):
        return "exp(1)"

    def _print_Float(self, expr):
        return repr(float(expr))


def to_text(expr: sympy.Expr) -> str:
    """An expression as problem-file text that `parse_expr` reads back to the same value."""
    return _ProblemPrinter().doprint(expr)
