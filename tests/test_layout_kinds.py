"""Target and noise kinds are branched on only in `diffplan/numerics/distributions/`.

Every other module asks the spec (`problem.target.smoothness(...)`, `problem.noise.has_density`)
instead of testing which kind it is, so a new kind is one class in `kinds.py` and one
registry entry.
"""
from __future__ import annotations

import ast
import typing
from pathlib import Path

from diffplan.numerics.distributions.kinds import NOISES, TARGETS, Noise, Target

PACKAGE = Path(__file__).resolve().parent.parent / "diffplan"
OWNER = PACKAGE / "numerics" / "distributions"
SPEC_CLASSES = {c.__name__ for c in (*typing.get_args(Target), *typing.get_args(Noise))}
KIND_NAMES = set(TARGETS) | set(NOISES)


def _strings(node: ast.AST) -> set[str]:
    """The string constants of `node`, or of the tuple / list / set literal it is."""
    items = node.elts if isinstance(node, (ast.Tuple, ast.List, ast.Set)) else [node]
    return {n.value for n in items if isinstance(n, ast.Constant) and isinstance(n.value, str)}


def _names_kind(node: ast.AST) -> bool:
    """`x.kind` or a variable `kind`: what a kind string is compared with."""
    return (isinstance(node, ast.Attribute) and node.attr == "kind") or (
        isinstance(node, ast.Name) and node.id == "kind")


def _class_name(node: ast.AST) -> str | None:
    return node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None


def kind_branches(source: str) -> list[tuple[int, str]]:
    """(line, what) of every isinstance / type test against a spec class and every comparison
    of a kind with a target or noise kind's name."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "isinstance" \
                and len(node.args) == 2:
            classes = node.args[1].elts if isinstance(node.args[1], ast.Tuple) else [node.args[1]]
            hit = sorted({_class_name(c) for c in classes} & SPEC_CLASSES)
            if hit:
                found.append((node.lineno, f"isinstance(..., {', '.join(hit)})"))
        elif isinstance(node, ast.Compare):
            operands = [node.left, *node.comparators]
            named = {_class_name(o) for o in operands} & SPEC_CLASSES
            if named:
                found.append((node.lineno, f"compared with {', '.join(sorted(named))}"))
            elif any(_names_kind(o) for o in operands):
                kinds = set().union(*(_strings(o) for o in operands)) & KIND_NAMES
                if kinds:
                    found.append((node.lineno, f"kind compared with {', '.join(sorted(kinds))}"))
    return found


def test_no_kind_branch_outside_distributions():
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if OWNER in path.parents:
            continue
        for line, what in kind_branches(path.read_text()):
            offenders.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {what}")
    assert not offenders, "branch on a target/noise kind outside numerics/distributions/ " \
                          "(make it a method of the kinds):\n" + "\n".join(offenders)


def test_the_detector_sees_each_form_of_kind_branch():
    source = """
if isinstance(t, GaussianTarget): pass
if isinstance(n, (model.UniformNoise, int)): pass
if type(t) is SamplesTarget: pass
if problem.noise.kind == "forward": pass
if t.kind in ("gaussian", "mixture"): pass
if kind != "samples": pass
"""
    assert [line for line, _ in kind_branches(source)] == [2, 3, 4, 5, 6, 7]
    innocent = """
if isinstance(ob, BallObstacle): pass
if node.kind == "map": pass
if stage == "forward": pass
if ob.kind == "ball": pass
if opts.grid == "uniform": pass
"""
    assert kind_branches(innocent) == []


def test_the_registries_name_each_kind_by_its_own_kind():
    assert list(TARGETS) == ["gaussian", "mixture", "uniform", "samples"]  # the loader's message order
    assert list(NOISES) == ["uniform", "gaussian", "forward"]
    assert all(cls.kind == name for reg in (TARGETS, NOISES) for name, cls in reg.items())
    assert SPEC_CLASSES == {c.__name__ for reg in (TARGETS, NOISES) for c in reg.values()}
