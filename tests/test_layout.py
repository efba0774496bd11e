"""The package layout: each kind of thing is branched on in the one place that owns it.

An obstacle shape (ball, box) is asked, never tested for, outside `diffplan/geometry/`; a
target or noise kind outside `diffplan/numerics/distributions/`. A new shape or kind is then
one class and one registry entry. Everywhere else an `isinstance(x, Class)`, a `type(x) is
Class`, or a comparison of a kind with a kind's name is a failure. A string tested for
membership in a mapping (`"box" in entries`, a YAML key) is not a branch.
"""
from __future__ import annotations

import ast
import typing
from dataclasses import dataclass
from pathlib import Path

import pytest

from diffplan.geometry.shapes import SHAPES
from diffplan.numerics.distributions.kinds import NOISES, TARGETS, Noise, Target

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "diffplan"


@dataclass(frozen=True)
class Owned:
    owner: str  # the only path prefix (under the repo) that may branch on these
    classes: frozenset[str]
    kinds: frozenset[str]
    # the kind names are distinctive words: any comparison with one is a branch (for common
    # words like "uniform" only a comparison with a `kind` is)
    anywhere: bool


SPEC_CLASSES = frozenset(c.__name__ for c in (*typing.get_args(Target), *typing.get_args(Noise)))
BRANCHES = [
    Owned("diffplan/geometry/", frozenset(c.__name__ for c in SHAPES.values()), frozenset(SHAPES), True),
    Owned("diffplan/numerics/distributions/", SPEC_CLASSES, frozenset(TARGETS) | frozenset(NOISES), False),
]


def _strings(node: ast.AST) -> set[str]:
    """The string constants of a constant or of a literal tuple / list / set of them."""
    items = node.elts if isinstance(node, (ast.Tuple, ast.List, ast.Set)) else [node]
    return {n.value for n in items if isinstance(n, ast.Constant) and isinstance(n.value, str)}


def _name(node: ast.AST) -> str | None:
    return node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None


def _is_kind(node: ast.AST) -> bool:
    """`x.kind` or a variable `kind`: what a kind name is compared with."""
    return _name(node) == "kind"


def branches(source: str, owned: Owned) -> list[tuple[int, str]]:
    """(line, what) of each isinstance / type test on an owned class and each comparison with an owned kind."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and _name(node.func) == "isinstance" and len(node.args) == 2:
            cls = node.args[1]
            hit = sorted({_name(c) for c in (cls.elts if isinstance(cls, ast.Tuple) else [cls])} & owned.classes)
            found += [(node.lineno, f"isinstance(..., {c})") for c in hit]
        elif isinstance(node, ast.Compare):
            operands = [node.left, *node.comparators]
            named = sorted({_name(o) for o in operands} & owned.classes)
            if named:
                found.append((node.lineno, f"compared with {', '.join(named)}"))
                continue
            words: set[str] = set()
            left = node.left
            for op, right in zip(node.ops, node.comparators):
                if isinstance(op, (ast.Eq, ast.NotEq)):
                    words |= _strings(left) | _strings(right)
                elif isinstance(op, (ast.In, ast.NotIn)):
                    words |= _strings(right)  # kind in ("ball", "box"); not "box" in mapping
                left = right
            hit = sorted(words & owned.kinds)
            if hit and (owned.anywhere or any(_is_kind(o) for o in operands)):
                found.append((node.lineno, f"comparison with {', '.join(map(repr, hit))}"))
    return found


def test_the_checker_finds_each_form_of_shape_branch():
    src = ('if isinstance(ob, Ball): pass\n'
           'if isinstance(ob, (int, shapes.Box)): pass\n'
           'if ob.kind == "ball": pass\n'
           'if "box" != side: pass\n'
           'if name in ("gaussian", "box"): pass\n'
           'if "box" in entries: pass\n'
           'if isinstance(ob, Ballroom) or kind == "balls": pass\n')
    assert branches(src, BRANCHES[0]) == [
        (1, "isinstance(..., Ball)"), (2, "isinstance(..., Box)"), (3, "comparison with 'ball'"),
        (4, "comparison with 'box'"), (5, "comparison with 'box'")]


def test_the_checker_finds_each_form_of_kind_branch_and_lets_common_words_through():
    src = ('\n'
           'if isinstance(t, GaussianTarget): pass\n'
           'if isinstance(n, (model.UniformNoise, int)): pass\n'
           'if type(t) is SamplesTarget: pass\n'
           'if problem.noise.kind == "forward": pass\n'
           'if t.kind in ("gaussian", "mixture"): pass\n'
           'if kind != "samples": pass\n')
    assert [line for line, _ in branches(src, BRANCHES[1])] == [2, 3, 4, 5, 6, 7]
    innocent = ('if isinstance(ob, Ball): pass\n'
                'if node.kind == "map": pass\n'
                'if stage == "forward": pass\n'
                'if opts.grid == "uniform": pass\n')
    assert branches(innocent, BRANCHES[1]) == []


@pytest.mark.parametrize("owned", BRANCHES, ids=lambda o: o.owner)
def test_no_branch_on_a_kind_outside_the_module_that_owns_it(owned):
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(owned.owner):
            continue
        bad += [f"{rel}:{line}: {what}" for line, what in branches(path.read_text(), owned)]
    assert not bad, f"only {owned.owner} may branch on these (ask the object instead):\n" + "\n".join(bad)


def test_the_registries_name_each_kind_by_its_own_kind():
    assert list(TARGETS) == ["gaussian", "mixture", "uniform", "samples"]  # the loader's message order
    assert list(NOISES) == ["uniform", "gaussian", "forward"]
    assert list(SHAPES) == ["ball", "box"]
    assert all(cls.kind == name for reg in (TARGETS, NOISES, SHAPES) for name, cls in reg.items())
    assert SPEC_CLASSES == {c.__name__ for reg in (TARGETS, NOISES) for c in reg.values()}
