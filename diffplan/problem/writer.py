"""`diffplan init`: the text of a new, commented problem file, written as YAML the loader reads back.

    text = render_init("my_problem", like=load_problem("problems/unicycle.yaml"))

Every value is written as YAML flow text that reads back to the same value
(`_yaml`), so `load_problem` of the written file gives the same fingerprints
as `like`.
"""
from __future__ import annotations

import dataclasses
import json
import re
from typing import Any

import sympy

from ..resources import template_loader
from . import expr as _expr
from .loader import load_problem_text
from .model import Problem
from .nodes import IDENT, int_or_float
from .options import STAGE_OPTIONS
from .overrides import parse_override

__all__ = ["render_init"]

_TEMPLATE_NAME = "problem.yaml.j2"
_DEFAULT_PROBLEM = """
description: A unicycle carried from uniform noise to a Gaussian at the origin.
states: [x, y, theta]
controls: [v, omega]
dynamics:
  inputs: {v: [cos(theta), sin(theta), 0], omega: [0, 0, 1]}
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}
noise: {uniform: {}}
horizon: 5.0
dt: 0.05
train: {algorithm: score}
"""


def _yaml(value: Any) -> str:
    """A value as YAML flow text that the loader reads back to the same value."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        text = repr(value)
        if "e" in text and "." not in text.split("e")[0]:  # PyYAML needs 1.0e-08, not 1e-08
            mant, exp = text.split("e")
            text = f"{mant}.0e{exp}"
        return text
    if isinstance(value, str):
        plain = IDENT.match(value) or re.fullmatch(r"[A-Za-z0-9_*+/().\- ]+", value)
        # written bare only where it reads back, as a `--set` value does, to the same string
        if plain and parse_override(f"x={value}").value == value and value.strip() == value:
            return value
        return json.dumps(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_yaml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_yaml(v)}" for k, v in value.items()) + "}"
    raise TypeError(type(value).__name__)


def _expr_yaml(e: sympy.Expr) -> Any:
    """Numbers stay YAML numbers; other expressions become their text."""
    if e.is_Integer:
        return int(e)
    if e.is_Float:
        return float(e)
    return _expr.to_text(e)


def render_init(name: str, like: Problem | None = None) -> str:
    """The text of a new, commented problem file (a copy of `like`, or a unicycle example).

    Args:
        name: the problem's `name:`.
        like: the problem to copy (its sections and options); None for the unicycle example.

    Returns:
        The YAML text, every stage option listed with its documentation.
    """
    import jinja2

    problem = like if like is not None else load_problem_text(_DEFAULT_PROBLEM, file="<init>")
    dyn = problem.dynamics
    states = problem.states
    stages = []
    for sec, cls in STAGE_OPTIONS.items():
        opts = getattr(problem, sec)
        stages.append((sec, [(f"{f.name}: {_yaml(getattr(opts, f.name))}".ljust(27) + " ", f.metadata["doc"])
                             for f in dataclasses.fields(cls)]))
    domain = problem.domain
    ctx = {
        "name": _yaml(name),
        "description": _yaml(problem.description or f"{name}: describe the problem here."),
        "states": _yaml(list(states)),
        "controls": _yaml(list(problem.controls) if problem.bounds is None else
                          {u: b if b[0] is not None else None
                           for u, b in problem.bounds.content(problem.controls)["controls"].items()}),
        "control_norm": None if problem.bounds is None or problem.bounds.norm is None else _yaml(problem.bounds.norm),
        "lti": dyn.is_lti,
        "A": [_yaml([int_or_float(v) for v in row]) for row in dyn.A] if dyn.is_lti else [],
        "B": [_yaml([int_or_float(v) for v in row]) for row in dyn.B] if dyn.is_lti else [],
        "drift": None if dyn.is_driftless else _yaml([_expr_yaml(e) for e in dyn.drift]),
        "inputs": [(u, _yaml([_expr_yaml(e) for e in g])) for u, g in zip(problem.controls,
                                                                        dyn.inputs)],
        "bounded": domain.bounded,
        "box": [(s, _yaml([domain.lower[i], domain.upper[i]])) for i, s in enumerate(states)]
        if domain.bounded else [],
        "periodic": _yaml([states[i] for i in domain.periodic]) if domain.periodic else None,
        "obstacles": [_yaml(ob.to_yaml(states)) for ob in problem.obstacles],
        "target": _yaml(problem.target.init_value(states)),
        "start": None if problem.start is None else _yaml({**problem.start.law.init_value(states),
                                                           "horizon": problem.start.horizon,
                                                           "smoothing": problem.start.smoothing}),
        "noise": _yaml(problem.noise.init_value()),
        "horizon": _yaml(problem.horizon),
        "dt": _yaml(problem.dt),
        "stages": stages,
        "functions": ", ".join(_expr.FUNCTIONS),
    }
    env = jinja2.Environment(loader=template_loader(),
                             trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True,
                             undefined=jinja2.StrictUndefined, autoescape=False)
    return env.get_template(_TEMPLATE_NAME).render(**ctx)
