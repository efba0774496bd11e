"""The package layout: a kind is branched on in one place only.

Each entry of BRANCHES names the classes and YAML kind strings that only one
package (or module) may branch on: everywhere else an `isinstance(x, Name)`,
an `== "kind"` / `!= "kind"` or an `in ("kind", ...)` is a failure. A string
tested for membership in a mapping (`"box" in entries`, a YAML key) is not a branch.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "diffplan"

# forbidden class names / kind strings -> the only place (path prefix under the repo) that may branch on them
BRANCHES: dict[tuple[str, ...], str] = {
    ("Ball", "Box", "ball", "box"): "diffplan/geometry/",
}


def _strings(node: ast.AST) -> list[str]:
    """The string constants of a constant or a literal tuple / list / set of them."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return [s for e in node.elts for s in _strings(e)]
    return []


def _name(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return node.attr
    return None


def branches(source: str, words: tuple[str, ...]) -> list[tuple[int, str]]:
    """(line, what) of each isinstance on a class in words and each comparison with a string in words."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and _name(node.func) == "isinstance" and len(node.args) == 2:
            cls = node.args[1]
            names = [_name(e) for e in cls.elts] if isinstance(cls, ast.Tuple) else [_name(cls)]
            found += [(node.lineno, f"isinstance(..., {n})") for n in names if n in words]
        elif isinstance(node, ast.Compare):
            left = node.left
            for op, right in zip(node.ops, node.comparators):
                if isinstance(op, (ast.Eq, ast.NotEq)):
                    hits = _strings(left) + _strings(right)
                elif isinstance(op, (ast.In, ast.NotIn)):
                    hits = _strings(right)  # x in ("ball", "box"); not "box" in mapping
                else:
                    hits = []
                found += [(node.lineno, f"comparison with {s!r}") for s in hits if s in words]
                left = right
    return found


def test_the_checker_finds_each_kind_of_branch():
    src = ('if isinstance(ob, Ball): pass\n'
           'if isinstance(ob, (int, shapes.Box)): pass\n'
           'if ob.kind == "ball": pass\n'
           'if "box" != kind: pass\n'
           'if kind in ("gaussian", "box"): pass\n'
           'if "box" in entries: pass\n'
           'if isinstance(ob, Ballroom) or kind == "balls": pass\n')
    assert branches(src, ("Ball", "Box", "ball", "box")) == [
        (1, "isinstance(..., Ball)"), (2, "isinstance(..., Box)"), (3, "comparison with 'ball'"),
        (4, "comparison with 'box'"), (5, "comparison with 'box'")]


@pytest.mark.parametrize("words", list(BRANCHES), ids=lambda w: BRANCHES[w])
def test_no_shape_branch_outside_geometry(words):
    allowed = BRANCHES[words]
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(allowed):
            continue
        bad += [f"{rel}:{line}: {what}" for line, what in branches(path.read_text(), words)]
    assert not bad, f"only {allowed} may branch on these kinds:\n" + "\n".join(bad)
