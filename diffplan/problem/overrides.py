"""`--set key.path=value` overrides: parsed, then applied to the YAML node tree before it is read.

    ov = parse_override("obstacles[0].ball.radius=0.4")   # ov.path == ("obstacles", 0, "ball", "radius")
    apply_override(root, ov)                              # root: the document's `yamlpos.Node`

The value replaces (or adds) a node that carries the override's text as its
place, so an invalid value is reported as `--set obstacles[0].ball.radius`.
"""
from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import ProblemError
from .nodes import join
from .yamlpos import Node, compose_override

__all__ = ["Override", "parse_override", "apply_override"]

_KEY_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*(\.[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*)*\Z")


@dataclass(frozen=True)
class Override:
    """One `--set key.path=value`: `path` splits the key ("obstacles[0].ball.radius" ->
    ("obstacles", 0, "ball", "radius")); `value` is the YAML-parsed value."""

    key: str
    path: tuple[str | int, ...]
    text: str
    value: Any


def parse_override(spec: str) -> Override:
    """Parse `key.path=value`; the value is read as a safe YAML scalar or flow collection."""
    key, sep, text = spec.partition("=")
    key = key.strip()
    label = f"--set {key or spec}"
    if not sep:
        raise ProblemError("expected key.path=value, e.g. train.epochs=200", file=label)
    if not _KEY_PATH.match(key):
        raise ProblemError(f"invalid key path {key!r}; write e.g. train.epochs or "
                           "obstacles[0].ball.radius", file=label)
    path: list[str | int] = []
    for part in key.split("."):
        name, *indices = part.split("[")
        path.append(name)
        path.extend(int(i.rstrip("]")) for i in indices)
    node = compose_override(text, label)
    return Override(key, tuple(path), text, _plain(node))


def _plain(node: Node) -> Any:
    if node.kind == "map":
        return {k.text: _plain(v) for k, v in node.items}
    if node.kind == "seq":
        return [_plain(v) for v in node.items]
    return node.value


def _format_path(path: Sequence[str | int]) -> str:
    out = ""
    for seg in path:
        out = f"{out}[{seg}]" if isinstance(seg, int) else join(out, seg)
    return out


def apply_override(root: Node, ov: Override) -> None:
    """Put the override's value at its key path in the document `root` (in place).

    Missing mappings on the way are created; a list index must exist.
    """
    label = f"--set {ov.key}"
    value = compose_override(ov.text, label)
    node = root
    for depth, seg in enumerate(ov.path):
        here = _format_path(ov.path[:depth]) or "the document"
        last = depth == len(ov.path) - 1
        if isinstance(seg, int):
            if node.kind != "seq":
                raise ProblemError(f"{here} is not a list; cannot index it with [{seg}]", file=label)
            if seg >= len(node.items):
                raise ProblemError(f"{here} has {len(node.items)} item(s); there is no [{seg}]",
                                   file=label)
            if last:
                node.items[seg] = value
            else:
                node = node.items[seg]
            continue
        if node.kind == "scalar" and node.tag == "null":  # `train:` left empty in the file
            node.kind, node.items = "map", []
        if node.kind != "map":
            what = "a list; index it as " + f"{here}[0]" if node.kind == "seq" else "not a mapping"
            raise ProblemError(f"{here} is {what}", file=label)
        child = node.get(seg)
        if last:
            if child is None:
                node.items.append((Node("scalar", label, seg, seg, "str"), value))
            else:
                node.items = [(k, value if k.text == seg else v) for k, v in node.items]
        elif child is None:
            if isinstance(ov.path[depth + 1], int):
                raise ProblemError(f"there is no `{_format_path(ov.path[:depth + 1])}` list to index; "
                                   "set the whole list instead", file=label)
            child = Node("map", label)
            node.items.append((Node("scalar", label, seg, seg, "str"), child))
            node = child
        else:
            node = child
