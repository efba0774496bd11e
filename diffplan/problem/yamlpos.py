"""YAML with positions: a safe compose into a small node tree that keeps file:line:col.

`yaml.compose` with `yaml.SafeLoader` builds nodes without constructing any
Python object beyond the safe scalar types; we keep each node's start mark so
every later error can say where it is. Nodes from a `--set` override carry the
override's text (e.g. `--set train.epochs`) instead of a file position.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Union

import yaml

from ..errors import Location, ProblemError

__all__ = ["Where", "Node", "compose", "compose_override"]

Where = Union[Location, str]


@dataclass
class Node:
    """One YAML node: kind "map" (items: list of (key Node, value Node)), "seq" or "scalar"."""

    kind: str
    where: Where
    value: Any = None  # scalar: the constructed Python value (str, int, float, bool, None, ...)
    text: str = ""  # scalar: the source text
    tag: str = ""  # scalar: "str", "int", "float", "bool", "null", "timestamp", ...
    style: str | None = None  # scalar: None (plain), "'" or '"', "|", ">"
    items: list = field(default_factory=list)  # map: [(key, value)]; seq: [value]

    def error(self, path: str, message: str) -> ProblemError:
        if isinstance(self.where, Location):
            return ProblemError(message, path=path, location=self.where)
        return ProblemError(message, path=path, file=self.where)

    def at(self, col_offset: int) -> Where:
        """The position `col_offset` characters into a one-line scalar (for expression errors)."""
        if (not isinstance(self.where, Location) or "\n" in self.text
                or self.style not in (None, "'", '"')):
            return self.where
        shift = col_offset + (1 if self.style else 0)
        return Location(self.where.file, self.where.line, self.where.col + shift)

    def show(self) -> str:
        """How the node reads in a "got ..." message."""
        if self.kind == "map":
            return "a mapping"
        if self.kind == "seq":
            return f"a list of {len(self.items)}"
        if self.tag == "null":
            return "nothing (null)"
        if self.tag == "str":
            return repr(self.text)
        return self.text

    def get(self, key: str) -> "Node | None":
        for k, v in self.items:
            if k.text == key:
                return v
        return None


_TAG_PREFIX = "tag:yaml.org,2002:"


def compose(text: str, file: str) -> Node | None:
    """Parse one YAML document into a Node tree (None for an empty document)."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        message = "invalid YAML: " + " ".join(p for p in (exc.context, exc.problem) if p)
        if mark is None:
            raise ProblemError(message, file=file) from None
        raise ProblemError(message, location=_location(file, mark)) from None
    except yaml.YAMLError as exc:
        raise ProblemError(f"invalid YAML: {exc}", file=file) from None
    if root is None:
        return None
    return _convert(root, file, yaml.constructor.SafeConstructor(), {})


def compose_override(text: str, label: str) -> Node:
    """A `--set` value: YAML scalar or flow collection; every node is placed at `label`."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or str(exc)
        raise ProblemError(f"invalid YAML value {text!r}: {problem}", file=label) from None
    if root is None:
        return Node("scalar", label, None, "", "null")
    return _convert(root, label, yaml.constructor.SafeConstructor(), {})


def _location(file: str, mark: yaml.Mark) -> Location:
    return Location(file, mark.line + 1, mark.column + 1)


def _convert(node: yaml.Node, file: str, constructor, seen: dict[int, Node]) -> Node:
    where: Where = file if file.startswith("--set") else _location(file, node.start_mark)
    if id(node) in seen:  # an alias: YAML shares the node; so do we
        return seen[id(node)]
    if isinstance(node, yaml.ScalarNode):
        tag = node.tag[len(_TAG_PREFIX):] if node.tag.startswith(_TAG_PREFIX) else node.tag
        try:
            value = constructor.construct_object(node, deep=True)
        except yaml.YAMLError as exc:
            out = Node("scalar", where, None, node.value, tag, node.style)
            raise out.error("", f"invalid YAML scalar {node.value!r}: {getattr(exc, 'problem', exc)}")
        out = Node("scalar", where, value, node.value, tag, node.style)
    elif isinstance(node, yaml.SequenceNode):
        out = Node("seq", where)
        seen[id(node)] = out
        out.items = [_convert(n, file, constructor, seen) for n in node.value]
    else:
        out = Node("map", where)
        seen[id(node)] = out
        first: dict[str, Node] = {}
        for knode, vnode in node.value:
            key = _convert(knode, file, constructor, seen)
            if key.kind != "scalar":
                raise key.error("", "mapping keys must be plain names")
            if key.text in first:
                prev = first[key.text].where
                line = f" (first at line {prev.line})" if isinstance(prev, Location) else ""
                raise key.error("", f"duplicate key `{key.text}`{line}")
            first[key.text] = key
            out.items.append((key, _convert(vnode, file, constructor, seen)))
    seen[id(node)] = out
    return out
