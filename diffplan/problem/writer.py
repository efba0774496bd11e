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


def _line(name: str, text: str, doc: str, commented: bool = False) -> tuple[str, str]:
    return (("# " if commented else "") + f"{name}: {text}").ljust(27) + " ", doc


def _stage_lines(problem: Problem, sec: str, cls: type) -> list[tuple[str, str]]:
    """One (line, doc) per option of the section, read back to the same options as `problem`'s:

    - an option `auto` decided is written `auto` (with what it decides now), so the file keeps
      adapting when it is edited into another system;
    - an option `auto` set while picking Algorithm 1 (`train.init`, `train.loss`;
      `stage_options.AUTO_KL`) is left out (commented), as the file it came from left it, and the
      top-level `epochs` are the score fit's (auto sets the fine-tune's);
    - with a warm start (train.init = score) the top of `train` is the score fit's options
      (`problem.train_init`) and a `kl` block holds the fine-tune's that differ from them."""
    from .auto import AUTO

    opts = getattr(problem, sec)
    fields = dataclasses.fields(cls)
    decided: dict[str, Any] = {}  # option name -> what auto gave it (any of train, train.init, train.kl)
    for path, value, _ in problem.resolved:
        parts = path.split(".")
        if parts[0] == sec:
            decided.setdefault(parts[-1], value)
    warm = problem.train_init if sec == "train" else None
    top = warm if warm is not None else opts
    lines, block = [], []
    for f in fields:
        doc = f.metadata["doc"]
        if f.name in decided:
            now = _yaml(decided[f.name])
            if f.default == AUTO:
                lines.append(_line(f.name, "auto", f"{doc} [auto now: {now}]"))
            elif f.name == "epochs":  # the top-level epochs are the score fit's; auto sets the fine-tune's
                lines.append(_line(f.name, _yaml(getattr(top, f.name)),
                                   f"{doc} [the score fit's; Algorithm 1's fine-tune: {now}, set by auto]"))
            else:  # set by auto's pick of Algorithm 1: left to it again
                lines.append(_line(f.name, _yaml(f.default), f"{doc} [left to auto, which sets {now} with "
                                   "Algorithm 1]", commented=True))
            continue
        value = getattr(opts, f.name) if f.name == "algorithm" else getattr(top, f.name)
        lines.append(_line(f.name, _yaml(value), doc))
        if warm is not None and f.name != "algorithm" and getattr(opts, f.name) != getattr(warm, f.name):
            block.append(f"{f.name}: {_yaml(getattr(opts, f.name))}")
    if block:
        lines.append(_line("kl", "{" + ", ".join(block) + "}", "the fine-tune's options (Algorithm 1)"))
    return lines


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
    dyn = problem.parametric if problem.parametric is not None else problem.dynamics
    states = problem.states
    stages = [(sec, _stage_lines(problem, sec, cls)) for sec, cls in STAGE_OPTIONS.items()]
    domain = problem.domain
    ctx = {
        "name": _yaml(name),
        "description": _yaml(problem.description or f"{name}: describe the problem here."),
        "states": _yaml(list(states)),
        "controls": _yaml(list(problem.controls) if problem.bounds is None else
                          {u: b if b[0] is not None else None
                           for u, b in problem.bounds.content(problem.controls)["controls"].items()}),
        "control_norm": None if problem.bounds is None or problem.bounds.norm is None else _yaml(problem.bounds.norm),
        "parameters": _yaml({k: int_or_float(v) for k, v in problem.parameters}) if problem.parameters else None,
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
