"""Typed, located reading of YAML nodes: every failure a `ProblemError` naming place and key path.

    r = NodeReader()
    entries = r.mapping(node, "train", ("epochs", "lr"))
    epochs = r.integer(entries["epochs"], r.join("train", "epochs"), min=1)

`NodeReader` knows only nodes (`yamlpos.Node`), key paths and `ProblemError`;
what a problem means (states, domain, sections) is `sections.ProblemReader`'s.
The message helpers (`join`, `fmt`, `fmt_vec`, `close`, `names_list`) are
shared with the readers of the obstacle shapes and the target/noise kinds, so
every message writes paths and numbers the same way.
"""
from __future__ import annotations

import difflib
import keyword
import math
import re
from collections.abc import Sequence

from ..errors import ProblemError
from . import expr as _expr
from .yamlpos import Node

__all__ = ["IDENT", "join", "fmt", "fmt_vec", "close", "names_list", "int_or_float", "NodeReader"]

IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def join(path: str, key: str) -> str:
    """The key path `path.key` (`key` alone at the top)."""
    return f"{path}.{key}" if path else key


def fmt(x: float) -> str:
    """A number as messages show it (12 significant digits)."""
    return format(float(x), ".12g")


def fmt_vec(v: Sequence[float]) -> str:
    """A vector as messages show it: (1, 2.5)."""
    return "(" + ", ".join(fmt(x) for x in v) + ")"


def close(word: str, options: Sequence[str]) -> str:
    """A ` (did you mean `x`?)` hint for a misspelt word, or ""."""
    match = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean `{match[0]}`?)" if match else ""


def names_list(names: Sequence[str]) -> str:
    """Names as messages list them: a, b, c."""
    return ", ".join(names)


def int_or_float(v: float) -> int | float:
    """An integral float as an int (so 2.0 reads and writes as 2), any other as a float."""
    return int(v) if float(v).is_integer() and abs(v) < 2**53 else float(v)


class NodeReader:
    """Reads one typed value from a node, or raises the located error that says what was expected."""

    # message paths and numbers, for the kinds' readers (numerics/distributions/kinds.py)
    join = staticmethod(join)
    fmt = staticmethod(fmt)

    def mapping(self, node: Node, path: str, allowed: Sequence[str], required: Sequence[str] = (),
                what: str = "key") -> dict[str, Node]:
        if node.kind == "scalar" and node.tag == "null" and not required:
            return {}
        if node.kind != "map":
            raise node.error(path, f"expected a mapping with keys {names_list(allowed)}, "
                                   f"got {node.show()}")
        out: dict[str, Node] = {}
        for key, value in node.items:
            if key.text not in allowed:
                hint = close(key.text, allowed) or f"; expected one of: {names_list(allowed)}"
                raise key.error(path, f"unknown {what} `{key.text}`{hint}")
            out[key.text] = value
        for key in required:
            if key not in out:
                raise node.error(path, f"missing required key `{key}`")
        return out

    def one_of(self, node: Node, path: str, kinds: Sequence[str]) -> tuple[str, Node]:
        entries = self.mapping(node, path, kinds)
        if len(entries) != 1:
            got = " and ".join(f"`{k}`" for k in entries) or "none"
            raise node.error(path, f"expected exactly one of {names_list(kinds)}, got {got}")
        return next(iter(entries.items()))

    def seq(self, node: Node, path: str, length: int | None = None, what: str = "items",
            per: str = "") -> list[Node]:
        if node.kind != "seq":
            expect = f"a list of {length} {what}" if length is not None else f"a list of {what}"
            raise node.error(path, f"expected {expect}{per}, got {node.show()}")
        if length is not None and len(node.items) != length:
            raise node.error(path, f"expected {length} {what}{per}, got {len(node.items)}")
        return node.items

    def number(self, node: Node, path: str, *, gt: float | None = None, min: float | None = None,
               max: float | None = None) -> float:
        value: float
        if node.kind == "scalar" and node.tag in ("int", "float"):
            value = float(node.value)
            if not math.isfinite(value):
                raise node.error(path, f"must be a finite number, got {node.text}")
        elif node.kind == "scalar" and node.tag == "str":
            constants = getattr(self, "constants", None) or {}
            try:
                value = _expr.parse_constant(node.value, constants)
            except _expr.ExprError:
                names = "pi" + "".join(f", {k}" for k in constants)
                raise node.error(path, f"expected a number or a constant expression of numbers and {names}, "
                                       f"got {node.show()}") from None
        else:
            raise node.error(path, f"expected a number, got {node.show()}")
        self.bounds(node, path, value, gt=gt, min=min, max=max)
        return value

    def integer(self, node: Node, path: str, *, gt: float | None = None, min: float | None = None,
                max: float | None = None) -> int:
        if node.kind == "scalar" and node.tag == "int":
            value = int(node.value)
        elif node.kind == "scalar" and node.tag in ("float", "str") and node.text:
            try:
                as_float = self.number(node, path)
            except ProblemError:
                raise node.error(path, f"expected an integer, got {node.show()}") from None
            if not as_float.is_integer():
                raise node.error(path, f"expected an integer, got {node.show()}")
            value = int(as_float)
        else:
            raise node.error(path, f"expected an integer, got {node.show()}")
        self.bounds(node, path, value, gt=gt, min=min, max=max)
        return value

    def bounds(self, node: Node, path: str, value: float, *, gt=None, min=None, max=None) -> None:
        shown = node.text if node.kind == "scalar" else fmt(value)
        if gt is not None and not value > gt:
            raise node.error(path, f"must be > {fmt(gt)}, got {shown}")
        if min is not None and not value >= min:
            raise node.error(path, f"must be >= {fmt(min)}, got {shown}")
        if max is not None and not value <= max:
            raise node.error(path, f"must be <= {fmt(max)}, got {shown}")

    def string(self, node: Node, path: str, choices: Sequence[str] | None = None) -> str:
        if node.kind != "scalar" or node.tag != "str":
            expect = f"one of {names_list(choices)}" if choices else "a string"
            raise node.error(path, f"expected {expect}, got {node.show()}")
        if choices is not None and node.value not in choices:
            raise node.error(path, f"must be one of {names_list(choices)}; got {node.show()}"
                                   f"{close(node.value, choices)}")
        return node.value

    def boolean(self, node: Node, path: str) -> bool:
        if node.kind != "scalar" or node.tag != "bool":
            raise node.error(path, f"expected true or false, got {node.show()}")
        return bool(node.value)

    def ident(self, node: Node, path: str) -> str:
        if node.kind != "scalar" or node.tag not in ("str", "bool", "null") or not node.text:
            raise node.error(path, f"expected a name, got {node.show()}")
        name = node.text if node.style is None else node.value
        if not IDENT.match(name) or name.startswith("__"):
            raise node.error(path, f"{name!r} is not a valid name (letters, digits and _, "
                                   "not starting with a digit or __)")
        if name in _expr.RESERVED:
            raise node.error(path, f"`{name}` is reserved (a function or constant of expressions)")
        if keyword.iskeyword(name):
            raise node.error(path, f"`{name}` is a Python keyword and cannot be a name")
        return name

    def interval(self, node: Node, path: str) -> tuple[float, float]:
        items = self.seq(node, path, 2, "numbers", " [lower, upper]")
        lo, hi = (self.number(n, f"{path}[{i}]") for i, n in enumerate(items))
        if not lo < hi:
            raise node.error(path, f"lower must be < upper, got [{items[0].text}, {items[1].text}]")
        return lo, hi
