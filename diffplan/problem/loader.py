"""Problem files -> validated `Problem` (YAML read safely, with positions; `--set` overrides).

    problem = load_problem("problems/unicycle.yaml", ["train.epochs=200"])

Every error is a `ProblemError` that names the place (`file:line:col`, or the
`--set` override it came from), the key path (`obstacles[0].ball.radius`)
and what was expected. Stage options are validated from the dataclasses of
`options.py` (type annotations and metadata), so a new option needs no code
here. `Problem.sections` holds the canonical JSON-able content of each
section, from which stages build cache keys.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import sympy

from ..errors import Location, ProblemError
from ..geometry.shapes import SHAPES
from ..numerics.distributions.kinds import NOISES, TARGETS, default_noise
from ..resources import template_loader
from ..stages.train.registry import ALGORITHMS, resolve_algorithm
from . import expr as _expr
from .model import Domain, Dynamics, Problem, closed_form_applies, default_plot
from .options import STAGE_OPTIONS, WARM_START_OPTIONS
from .yamlpos import Node, compose, compose_override

__all__ = [
    "TOP_KEYS", "REQUIRED_KEYS", "SECTIONS", "Override", "parse_override", "load_problem",
    "load_problem_text", "render_init",
]

TOP_KEYS = ("name", "description", "states", "controls", "parameters", "dynamics", "domain",
            "obstacles", "target", "noise", "horizon", "dt", *STAGE_OPTIONS)
REQUIRED_KEYS = ("states", "controls", "dynamics", "domain", "target", "horizon", "dt")
SECTIONS = ("states", "controls", "dynamics", "domain", "obstacles", "target", "noise",
            "horizon", "dt", *STAGE_OPTIONS)
# options whose tuple of state names has a fixed length (min(n, number of states))
_NAME_TUPLE_LENGTH = {("report", "plot"): 2}

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_KEY_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*(\.[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*)*\Z")
_SYMMETRY_TOL = 1e-9
_PSD_TOL = 1e-10
_TEMPLATE_NAME = "problem.yaml.j2"


# -------------------------------------------------------------------- overrides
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
        out = f"{out}[{seg}]" if isinstance(seg, int) else _join(out, seg)
    return out


def _apply_override(root: Node, ov: Override) -> None:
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


# ------------------------------------------------------------------------- API
def load_problem(path: str | Path, overrides: Sequence[str] = ()) -> Problem:
    """Read and validate a problem file (docs/problem-format.md).

    Args:
        path: the YAML problem file. It is parsed, never evaluated as code.
        overrides: `--set` style `key.path=value` strings applied on top of the file.

    Returns:
        The immutable `Problem`, defaults filled in.

    Raises:
        ProblemError: with file, line, column and key path, for any invalid input.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ProblemError("no such problem file", file=str(path)) from None
    except OSError as exc:
        raise ProblemError(f"cannot read the problem file: {exc.strerror}", file=str(path)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProblemError(f"not UTF-8 text (byte {exc.start})", file=str(path)) from None
    return _load(text, str(path), overrides, p.resolve().parent, p.resolve(), p.stem)


def load_problem_text(text: str, *, file: str = "<string>", overrides: Sequence[str] = (),
                      base_dir: str | Path | None = None) -> Problem:
    """Like `load_problem`, for a problem given as text.

    Args:
        text: the YAML document.
        file: the name errors give for it.
        overrides: `key.path=value` strings applied on top.
        base_dir: the folder relative `samples:` paths are read from (default: the working folder).

    Returns:
        The immutable `Problem`.
    """
    stem = Path(file).stem if file != "<string>" else "problem"
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    return _load(text, file, overrides, base, None, stem)


def _load(text: str, file: str, overrides: Sequence[str], base_dir: Path, source: Path | None,
          stem: str) -> Problem:
    parsed = [ov if isinstance(ov, Override) else parse_override(ov) for ov in overrides]
    root = compose(text, file)
    if root is None:  # an empty file: report missing keys at its start
        root = Node("map", Location(file, 1, 1))
    for ov in parsed:
        _apply_override(root, ov)
    return _Builder(file, base_dir, source, stem).problem(root)


# --------------------------------------------------------------------- helpers
def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _fmt(x: float) -> str:
    return format(float(x), ".12g")


def _fmt_vec(v: Sequence[float]) -> str:
    return "(" + ", ".join(_fmt(x) for x in v) + ")"


def _close(word: str, options: Sequence[str]) -> str:
    match = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean `{match[0]}`?)" if match else ""


def _names_list(names: Sequence[str]) -> str:
    return ", ".join(names)


def _srepr(e: sympy.Expr) -> str:
    return sympy.srepr(e)


def _canon(value: Any, floats: bool) -> Any:
    """Canonical JSON-able form: lists for tuples, floats for problem numbers."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _canon(getattr(value, f.name), floats) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_canon(v, floats) for v in value]
    if isinstance(value, dict):
        return {str(k): _canon(v, floats) for k, v in value.items()}
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value) if floats or isinstance(value, (float, np.floating)) else int(value)
    raise TypeError(f"not canonicalisable: {type(value).__name__}")


# -------------------------------------------------------------------- builder
class _Builder:
    """Validates one document; holds what later sections depend on (states, domain, ...)."""

    def __init__(self, file: str, base_dir: Path, source: Path | None, stem: str):
        self.file = file
        self.base_dir = base_dir
        self.source = source
        self.stem = stem
        self.train_init = None  # train.init = score: the options of the score fit (set by `stage`)
        self.states: tuple[str, ...] = ()
        self.controls: tuple[str, ...] = ()
        self.params: dict[str, sympy.Expr] = {}
        self.domain: Domain | None = None

    # message paths and numbers, shared with the kinds' readers (numerics/distributions/kinds.py)
    join = staticmethod(_join)
    fmt = staticmethod(_fmt)

    # ---- generic node checks ------------------------------------------------
    def mapping(self, node: Node, path: str, allowed: Sequence[str], required: Sequence[str] = (),
                what: str = "key") -> dict[str, Node]:
        if node.kind == "scalar" and node.tag == "null" and not required:
            return {}
        if node.kind != "map":
            raise node.error(path, f"expected a mapping with keys {_names_list(allowed)}, "
                                   f"got {node.show()}")
        out: dict[str, Node] = {}
        for key, value in node.items:
            if key.text not in allowed:
                hint = _close(key.text, allowed) or f"; expected one of: {_names_list(allowed)}"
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
            raise node.error(path, f"expected exactly one of {_names_list(kinds)}, got {got}")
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
            try:
                value = _expr.parse_constant(node.value)
            except _expr.ExprError:
                raise node.error(path, f"expected a number, got {node.show()}") from None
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
        shown = node.text if node.kind == "scalar" else _fmt(value)
        if gt is not None and not value > gt:
            raise node.error(path, f"must be > {_fmt(gt)}, got {shown}")
        if min is not None and not value >= min:
            raise node.error(path, f"must be >= {_fmt(min)}, got {shown}")
        if max is not None and not value <= max:
            raise node.error(path, f"must be <= {_fmt(max)}, got {shown}")

    def string(self, node: Node, path: str, choices: Sequence[str] | None = None) -> str:
        if node.kind != "scalar" or node.tag != "str":
            expect = f"one of {_names_list(choices)}" if choices else "a string"
            raise node.error(path, f"expected {expect}, got {node.show()}")
        if choices is not None and node.value not in choices:
            raise node.error(path, f"must be one of {_names_list(choices)}; got {node.show()}"
                                   f"{_close(node.value, choices)}")
        return node.value

    def boolean(self, node: Node, path: str) -> bool:
        if node.kind != "scalar" or node.tag != "bool":
            raise node.error(path, f"expected true or false, got {node.show()}")
        return bool(node.value)

    def ident(self, node: Node, path: str) -> str:
        if node.kind != "scalar" or node.tag not in ("str", "bool", "null") or not node.text:
            raise node.error(path, f"expected a name, got {node.show()}")
        name = node.text if node.style is None else node.value
        if not _IDENT.match(name) or name.startswith("__"):
            raise node.error(path, f"{name!r} is not a valid name (letters, digits and _, "
                                   "not starting with a digit or __)")
        if name in _expr.RESERVED:
            raise node.error(path, f"`{name}` is reserved (a function or constant of expressions)")
        import keyword
        if keyword.iskeyword(name):
            raise node.error(path, f"`{name}` is a Python keyword and cannot be a name")
        return name

    def state(self, node: Node, path: str) -> int:
        name = node.text if node.kind == "scalar" else ""
        if node.kind != "scalar" or name not in self.states:
            got = f"`{name}`" if node.kind == "scalar" else node.show()
            raise node.error(path, f"unknown state {got}{_close(name, self.states)}; "
                                   f"states: {_names_list(self.states)}")
        return self.states.index(name)

    def named(self, node: Node, path: str) -> dict[int, tuple[Node, str]]:
        """A mapping from state names to values: {state index: (value node, path)}."""
        if node.kind != "map" or not node.items:
            raise node.error(path, f"expected a mapping from state names ({_names_list(self.states)}) "
                                   f"to values, got {node.show()}")
        out: dict[int, tuple[Node, str]] = {}
        for key, value in node.items:
            if key.text not in self.states:
                raise key.error(path, f"unknown state `{key.text}`{_close(key.text, self.states)}; "
                                      f"states: {_names_list(self.states)}")
            out[self.states.index(key.text)] = (value, _join(path, key.text))
        return dict(sorted(out.items()))

    def per_state(self) -> str:
        return f" (one per state: {_names_list(self.states)})"

    def vector(self, node: Node, path: str, **bounds) -> tuple[float, ...]:
        items = self.seq(node, path, len(self.states), "numbers", self.per_state())
        return tuple(self.number(n, f"{path}[{i}]", **bounds) for i, n in enumerate(items))

    def interval(self, node: Node, path: str) -> tuple[float, float]:
        items = self.seq(node, path, 2, "numbers", " [lower, upper]")
        lo, hi = (self.number(n, f"{path}[{i}]") for i, n in enumerate(items))
        if not lo < hi:
            raise node.error(path, f"lower must be < upper, got [{items[0].text}, {items[1].text}]")
        return lo, hi

    # ---- expressions ----------------------------------------------------------
    def expression(self, node: Node, path: str, names: dict[str, sympy.Expr],
                   describe: str | None = None) -> sympy.Expr:
        try:
            if node.kind == "scalar" and node.tag in ("int", "float"):
                return _expr.number(node.value)
            if node.kind == "scalar" and node.tag == "str":
                return _expr.parse_expr(node.value, names,
                                        describe_names=describe or self.declared())
        except _expr.ExprError as exc:
            where = node.at(exc.offset) if exc.offset is not None else node.where
            raise Node("scalar", where).error(path, exc.message) from None
        raise node.error(path, f"expected an expression, got {node.show()}")

    def declared(self) -> str:
        parts = [f"states {_names_list(self.states)}"]
        if self.controls:
            parts.append(f"controls {_names_list(self.controls)}")
        if self.params:
            parts.append(f"parameters {_names_list(list(self.params))}")
        return "declared: " + "; ".join(parts)

    def names(self, with_controls: bool) -> dict[str, sympy.Expr]:
        out: dict[str, sympy.Expr] = {s: sympy.Symbol(s, real=True) for s in self.states}
        if with_controls:
            out.update({u: sympy.Symbol(u, real=True) for u in self.controls})
        out.update(self.params)
        return out

    # ---- sections ---------------------------------------------------------------
    def problem(self, root: Node) -> Problem:
        top = self.mapping(root, "", TOP_KEYS, REQUIRED_KEYS)
        name = self.string(top["name"], "name") if "name" in top else self.stem
        description = ""
        if "description" in top and not (top["description"].kind == "scalar"
                                          and top["description"].tag == "null"):
            description = self.string(top["description"], "description").strip()
        self.declare(top)
        dynamics = self.dynamics(top["dynamics"], "dynamics")
        self.domain = domain = self.parse_domain(top["domain"], "domain")
        obstacles = self.obstacles(top["obstacles"], "obstacles") if "obstacles" in top else ()
        target = self.target(top["target"], "target", obstacles)
        noise = self.noise(top.get("noise"), "noise", dynamics)
        horizon = self.number(top["horizon"], "horizon", gt=0.0)
        dt = self.number(top["dt"], "dt", gt=0.0)
        if dt > horizon:
            raise top["dt"].error("dt", f"must be <= horizon ({_fmt(horizon)}), got {top['dt'].text}")
        closed_form = closed_form_applies(dynamics, domain, obstacles)
        stages = {sec: self.stage(top.get(sec), sec, cls, closed_form=closed_form)
                  for sec, cls in STAGE_OPTIONS.items()}
        if stages["rollout"].handover > 0 and not noise.has_density:
            fields_ = [f.name for f in dataclasses.fields(STAGE_OPTIONS["rollout"])]
            node = self.mapping(top["rollout"], "rollout", fields_, what="option")["handover"]
            raise node.error("rollout.handover", "needs a noise density p_n to compare the forward density "
                                                 "with; `noise: forward` has none: use noise: uniform or "
                                                 "gaussian, or handover: 0")

        sections: dict[str, Any] = {
            "states": list(self.states),
            "controls": list(self.controls),
            "dynamics": {"drift": [_srepr(e) for e in dynamics.drift],
                         "inputs": [[_srepr(e) for e in g] for g in dynamics.inputs]},
            "domain": {"bounded": domain.bounded,
                       "lower": _canon(domain.lower, True), "upper": _canon(domain.upper, True),
                       "periodic": [self.states[i] for i in domain.periodic]},
            "obstacles": _canon(list(obstacles), True),
            "target": _canon(target.cache_content(), True),
            "noise": _canon(noise, True),
            "horizon": float(horizon),
            "dt": float(dt),
        }
        for sec, opts in stages.items():
            sections[sec] = _canon(opts, False)
        train_init = self.train_init
        if train_init is not None:  # the warm start's options are part of what train reads
            sections["train"]["init_options"] = _canon(train_init, False)
        return Problem(
            name=name, description=description, source=self.source,
            states=self.states, controls=self.controls,
            parameters=tuple((k, float(v)) for k, v in self.params.items()),
            dynamics=dynamics, domain=domain, obstacles=obstacles, target=target, noise=noise,
            horizon=float(horizon), dt=float(dt), **stages, train_init=train_init,
            sections=tuple((k, sections[k]) for k in SECTIONS),
        )

    def declare(self, top: dict[str, Node]) -> None:
        seen: dict[str, str] = {}

        def names(key: str, kind: str) -> tuple[str, ...]:
            items = self.seq(top[key], key, what="names")
            if not items:
                raise top[key].error(key, f"declare at least one {kind}")
            out = []
            for i, n in enumerate(items):
                name = self.ident(n, f"{key}[{i}]")
                if name in seen:
                    raise n.error(f"{key}[{i}]", f"`{name}` is already declared as a {seen[name]}")
                seen[name] = kind
                out.append(name)
            return tuple(out)

        self.states = names("states", "state")
        self.controls = names("controls", "control")
        pnode = top.get("parameters")
        if pnode is None or (pnode.kind == "scalar" and pnode.tag == "null"):
            return
        if pnode.kind != "map":
            raise pnode.error("parameters", f"expected a mapping from names to numbers, got {pnode.show()}")
        for key, value in pnode.items:
            path = _join("parameters", key.text)
            name = self.ident(key, path)
            if name in seen:
                raise key.error(path, f"`{name}` is already declared as a {seen[name]}")
            seen[name] = "parameter"
            # a number, or a constant expression of pi and earlier parameters (e.g. 2*pi*r)
            e = self.expression(value, path, dict(self.params),
                                "parameters are constants: numbers, pi and earlier parameters")
            if not e.is_number:
                raise value.error(path, "must be a number or a constant expression")
            if e.is_Float and float(e).is_integer():  # 2*r with r = 0.5 is 1, not 1.0
                e = sympy.Integer(int(e))
            self.params[name] = e

    def dynamics(self, node: Node, path: str) -> Dynamics:
        entries = self.mapping(node, path, ("drift", "inputs", "xdot", "A", "B"))
        forms = {"drift/inputs": {"drift", "inputs"} & entries.keys(),
                 "xdot": {"xdot"} & entries.keys(), "A/B": {"A", "B"} & entries.keys()}
        given = [f for f, keys in forms.items() if keys]
        if len(given) != 1:
            got = " and ".join(given) if given else "none"
            raise node.error(path, "give the dynamics in one form: drift/inputs, xdot, "
                                   f"or A/B matrices; got {got}")
        d = len(self.states)
        if given[0] == "A/B":
            for key in ("A", "B"):
                if key not in entries:
                    raise node.error(path, f"missing required key `{key}` (the matrices form needs A and B)")
            A = self.matrix(entries["A"], _join(path, "A"), d, d, "state")
            B = self.matrix(entries["B"], _join(path, "B"), d, len(self.controls), "control")
            x = self.names(False)
            drift = tuple(sum((_expr.number(_int_or_float(A[i][j])) * x[s]
                               for j, s in enumerate(self.states)), sympy.Integer(0))
                          for i in range(d))
            inputs = tuple(tuple(_expr.number(_int_or_float(B[i][j])) for i in range(d))
                           for j in range(len(self.controls)))
            return Dynamics(drift, inputs, A, B)
        if given[0] == "xdot":
            drift, inputs = self.split_xdot(entries["xdot"], _join(path, "xdot"))
        else:
            drift, inputs = self.drift_inputs(node, entries, path)
        A, B = _detect_lti(drift, inputs, self.names(False), self.states)
        return Dynamics(drift, inputs, A, B)

    def matrix(self, node: Node, path: str, rows: int, cols: int, per: str) -> tuple:
        names = self.states if per == "state" else self.controls
        items = self.seq(node, path, rows, "rows", self.per_state())
        out = []
        for i, row in enumerate(items):
            vals = self.seq(row, f"{path}[{i}]", cols, "numbers",
                            f" (one per {per}: {_names_list(names)})")
            out.append(tuple(self.number(v, f"{path}[{i}][{j}]") for j, v in enumerate(vals)))
        return tuple(out)

    def field(self, node: Node, path: str, names: dict[str, sympy.Expr]) -> tuple[sympy.Expr, ...]:
        items = self.seq(node, path, len(self.states), "expressions", self.per_state())
        return tuple(self.expression(n, f"{path}[{i}]", names) for i, n in enumerate(items))

    def drift_inputs(self, node: Node, entries: dict[str, Node], path: str):
        if "inputs" not in entries:
            raise node.error(path, "missing required key `inputs` (one vector field per control)")
        names = self.names(True)
        controls = {sympy.Symbol(u, real=True) for u in self.controls}

        def no_controls(exprs, p, nodes):
            for i, e in enumerate(exprs):
                used = sorted(str(s) for s in e.free_symbols & controls)
                if used:
                    raise nodes[i].error(f"{p}[{i}]", f"control `{used[0]}` may not appear here: "
                                         "the input fields multiply the controls (or use `xdot`)")
            return exprs

        d = len(self.states)
        drift: tuple[sympy.Expr, ...] = (sympy.Integer(0),) * d
        if "drift" in entries:
            p = _join(path, "drift")
            drift = no_controls(self.field(entries["drift"], p, names), p,
                                self.seq(entries["drift"], p))
        inode = entries["inputs"]
        ipath = _join(path, "inputs")
        fields_ = self.mapping(inode, ipath, self.controls, what="control")
        inputs = []
        for u in self.controls:
            if u not in fields_:
                raise inode.error(ipath, f"missing the input field of control `{u}`")
            p = _join(ipath, u)
            inputs.append(no_controls(self.field(fields_[u], p, names), p, self.seq(fields_[u], p)))
        return drift, tuple(inputs)

    def split_xdot(self, node: Node, path: str):
        """xdot = drift + sum_i g_i u_i: checked affine in u, split by differentiation."""
        rhs = self.field(node, path, self.names(True))
        items = node.items
        u = [sympy.Symbol(c, real=True) for c in self.controls]
        zero = {ui: 0 for ui in u}
        for i, e in enumerate(rhs):
            p = f"{path}[{i}]"
            for ui in u:
                inside = sorted((f for f in e.atoms(sympy.Function) if ui in f.free_symbols), key=str)
                if inside:
                    raise items[i].error(p, f"not affine in the controls: control `{ui}` appears "
                                            f"inside {_expr.to_text(inside[0])}")
            for a, ua in enumerate(u):
                for ub in u[a:]:
                    d2 = sympy.diff(e, ua, ub)
                    if d2 != 0 and sympy.simplify(d2) != 0:
                        which = (f"second derivative in {ua}" if ua == ub
                                 else f"mixed derivative in {ua} and {ub}")
                        raise items[i].error(p, f"not affine in the controls: the {which} of "
                                                f"{_expr.to_text(e)} is {_expr.to_text(d2)}, not 0")
        drift = tuple(e.subs(zero) for e in rhs)
        inputs = tuple(tuple(sympy.diff(e, ui).subs(zero) for e in rhs) for ui in u)
        return drift, inputs

    def parse_domain(self, node: Node, path: str) -> Domain:
        entries = self.mapping(node, path, ("box", "periodic", "unbounded"))
        if "unbounded" in entries and self.boolean(entries["unbounded"], _join(path, "unbounded")):
            extra = [k for k in ("box", "periodic") if k in entries]
            if extra:
                raise entries[extra[0]].error(_join(path, extra[0]),
                                              "an unbounded domain has no box or periodic coordinates")
            return Domain(bounded=False)
        if "box" not in entries:
            raise node.error(path, "missing required key `box` (an interval per state), "
                                   "or use `domain: {unbounded: true}`")
        bpath = _join(path, "box")
        box = self.named(entries["box"], bpath)
        for i, s in enumerate(self.states):
            if i not in box:
                raise entries["box"].error(bpath, f"state `{s}` has no interval; a bounded domain "
                                                  "needs [lower, upper] for every state "
                                                  "(or use `domain: {unbounded: true}`)")
        bounds = [self.interval(n, p) for n, p in box.values()]
        periodic: list[int] = []
        if "periodic" in entries:
            ppath = _join(path, "periodic")
            for k, n in enumerate(self.seq(entries["periodic"], ppath, what="state names")):
                i = self.state(n, f"{ppath}[{k}]")
                if i in periodic:
                    raise n.error(f"{ppath}[{k}]", f"`{self.states[i]}` is listed twice")
                periodic.append(i)
        return Domain(True, tuple(b[0] for b in bounds), tuple(b[1] for b in bounds),
                      tuple(sorted(periodic)))

    def describe_domain(self, dims: Sequence[int]) -> str:
        d = self.domain
        return ", ".join(f"{self.states[i]} in [{_fmt(d.lower[i])}, {_fmt(d.upper[i])}]" for i in dims)

    def outside(self, point: Sequence[float], dims: Sequence[int]) -> str | None:
        """Why `point` (coordinates `dims`) is outside the bounded domain, or None."""
        d = self.domain
        if not d.bounded:
            return None
        for x, i in zip(point, dims):
            if not d.lower[i] <= x <= d.upper[i]:
                return (f"{self.states[i]} = {_fmt(x)} is not in "
                        f"[{_fmt(d.lower[i])}, {_fmt(d.upper[i])}]")
        return None

    def obstacles(self, node: Node, path: str) -> tuple:
        if node.kind == "scalar" and node.tag == "null":
            return ()
        out = []
        for k, item in enumerate(self.seq(node, path, what="obstacles")):
            p = f"{path}[{k}]"
            kind, body = self.one_of(item, p, tuple(SHAPES))
            out.append(SHAPES[kind].parse(self, body, _join(p, kind)))
        return tuple(out)

    def cov(self, node: Node, path: str, definite: bool) -> tuple[tuple[float, ...], ...]:
        d = len(self.states)
        floor = {"gt": 0.0} if definite else {"min": 0.0}
        if node.kind == "scalar":
            c = self.number(node, path, **floor)
            mat = np.eye(d) * c
        elif node.kind == "seq" and node.items and all(n.kind != "seq" for n in node.items):
            diag = self.vector(node, path, **floor)
            mat = np.diag(diag)
        else:
            mat = np.array(self.matrix(node, path, d, d, "state"), dtype=float)
            for i in range(d):
                for j in range(i + 1, d):
                    if abs(mat[i, j] - mat[j, i]) > _SYMMETRY_TOL * max(1.0, abs(mat[i, j])):
                        raise node.error(path, f"must be symmetric; {path}[{i}][{j}] = "
                                               f"{_fmt(mat[i, j])} but {path}[{j}][{i}] = "
                                               f"{_fmt(mat[j, i])}")
            eig = np.linalg.eigvalsh(mat)
            scale = max(1.0, float(np.abs(eig).max()))
            if definite and eig.min() <= _PSD_TOL * scale:
                raise node.error(path, f"must be positive definite; its smallest eigenvalue is "
                                       f"{_fmt(eig.min())}")
            if eig.min() < -_PSD_TOL * scale:
                raise node.error(path, f"must be positive semi-definite; its smallest eigenvalue "
                                       f"is {_fmt(eig.min())}")
        return tuple(tuple(float(v) for v in row) for row in mat)

    def mean(self, node: Node, path: str, obstacles: Sequence = ()) -> tuple[float, ...]:
        m = self.vector(node, path)
        why = self.outside(m, range(len(m)))
        if why:
            raise node.error(path, f"{_fmt_vec(m)} lies outside the domain: {why}")
        for k, ob in enumerate(obstacles):
            if ob.contains(np.array([m])[:, list(ob.dims)])[0]:
                raise node.error(path, f"{_fmt_vec(m)} lies inside obstacles[{k}]")
        return m

    def target(self, node: Node, path: str, obstacles: Sequence):
        kind, body = self.one_of(node, path, tuple(TARGETS))
        return TARGETS[kind].read(self, body, _join(path, kind), obstacles)

    def noise(self, node: Node | None, path: str, dynamics: Dynamics):
        if node is None:
            return default_noise(self.domain.bounded, dynamics.is_driftless)
        if node.kind == "scalar" and node.tag == "str":
            kind = self.string(node, path, tuple(k for k, c in NOISES.items() if c.bare_word))
            body = None
        else:
            kind, body = self.one_of(node, path, tuple(NOISES))
        return NOISES[kind].read(self, node, path, body)

    def stage(self, node: Node | None, section: str, cls: type, *, closed_form: bool = False):
        fields_ = {f.name: f for f in dataclasses.fields(cls)}
        # `train.<algorithm>` blocks: train options that apply only when that algorithm runs
        # (`train: {epochs: 2000, kl: {epochs: 300}}`); `--set train.<option>` wins
        blocks_allowed = tuple(ALGORITHMS) if section == "train" else ()
        entries = (self.mapping(node, section, [*fields_, *blocks_allowed], what="option")
                   if node is not None else {})
        blocks = {k: entries.pop(k) for k in blocks_allowed if k in entries}
        values = {name: self.option(n, _join(section, name), section, fields_[name])
                  for name, n in entries.items()}
        parsed_blocks: dict[str, dict[str, tuple[Any, bool]]] = {}
        inner = [f for f in fields_ if f != "algorithm"]
        for name, bnode in blocks.items():  # every block is validated, whichever algorithm runs
            where = _join(section, name)
            sub = self.mapping(bnode, where, inner, what="option")
            parsed_blocks[name] = {k: (self.option(n, _join(where, k), section, fields_[k]),
                                       not isinstance(n.where, Location))  # from --set
                                   for k, n in sub.items()}

        def merged(algo: str) -> dict[str, Any]:
            """The top-level options with train.<algo>'s on top; `--set train.<k>` wins over the
            file's block, `--set train.<algo>.<k>` over both."""
            out = dict(values)
            for k, (v, from_cli) in parsed_blocks.get(algo, {}).items():
                top_node = entries.get(k)
                if not from_cli and top_node is not None and not isinstance(top_node.where, Location):
                    continue  # `--set train.<k>` given on the command line wins over the block
                out[k] = v
            return out

        if section == "train":
            algo = ALGORITHMS[resolve_algorithm(values.get("algorithm", "auto"), closed_form)]
            final = merged(algo.name)
            if algo.warm_start and final.get("init", "none") == "score":
                # Algorithm 1 warm-started from Algorithm 2: the score network is fitted with the
                # train options as the `score` algorithm would see them, except for Algorithm 2's
                # own options given in the kl block (they have no other use there)
                warm = merged("score")
                warm.update({k: final[k] for k in WARM_START_OPTIONS if k in parsed_blocks.get(algo.name, {})})
                self.train_init = cls(**{**warm, "algorithm": "score", "init": "none"})
            return cls(**final)
        if section == "report" and "plot" not in values:
            values["plot"] = default_plot(self.states)
        return cls(**values)

    def option(self, node: Node, path: str, section: str, f: dataclasses.Field) -> Any:
        md = f.metadata
        bounds = {k: md[k] for k in ("gt", "min", "max") if k in md}
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if kind == "int":
            return self.integer(node, path, **bounds)
        if kind == "float":
            return self.number(node, path, **bounds)
        if kind == "bool":
            return self.boolean(node, path)
        if kind == "str":
            return self.string(node, path, md.get("choices"))
        if kind == "Any":  # a number within bounds, or one of the choices (e.g. bandwidth)
            choices = md.get("choices", ())
            if node.kind == "scalar" and node.tag == "str" and (
                    node.value in choices or not _is_constant(node.value)):
                if node.value not in choices:
                    raise node.error(path, f"expected a number or one of {_names_list(choices)}, "
                                           f"got {node.show()}{_close(node.value, choices)}")
                return node.value
            return self.number(node, path, **bounds)
        tup = re.fullmatch(r"tuple\[(\w+), \.\.\.\]", kind)
        if tup is None:
            raise TypeError(f"options field {path} has an unsupported type {kind!r}")
        elem = tup.group(1)
        if md.get("names"):
            length = _NAME_TUPLE_LENGTH.get(tuple(path.split(".")))
            length = None if length is None else min(length, len(self.states))
            items = self.seq(node, path, length, "distinct state names")
            idx = [self.state(n, f"{path}[{i}]") for i, n in enumerate(items)]
            for i, n in enumerate(items):
                if idx.index(idx[i]) != i:
                    raise n.error(f"{path}[{i}]", f"`{self.states[idx[i]]}` is listed twice")
            return tuple(self.states[i] for i in idx)
        items = self.seq(node, path, what={"int": "integers", "float": "numbers"}.get(elem, elem + "s"))
        if elem == "int":
            return tuple(self.integer(n, f"{path}[{i}]", **bounds) for i, n in enumerate(items))
        if elem == "float":
            return tuple(self.number(n, f"{path}[{i}]", **bounds) for i, n in enumerate(items))
        if elem == "str":
            return tuple(self.string(n, f"{path}[{i}]", md.get("choices")) for i, n in enumerate(items))
        raise TypeError(f"options field {path} has an unsupported element type {elem!r}")


def _is_constant(text: str) -> bool:
    try:
        _expr.parse_constant(text)
        return True
    except _expr.ExprError:
        return False


def _int_or_float(v: float) -> int | float:
    return int(v) if float(v).is_integer() and abs(v) < 2**53 else float(v)


def _detect_lti(drift, inputs, names: dict[str, sympy.Expr], states: Sequence[str]):
    """(A, B) when drift = A x (linear, no constant) and the input fields are constant."""
    x = [names[s] for s in states]
    if not all(e.is_number for g in inputs for e in g):
        return None, None
    A = []
    zero = {xi: 0 for xi in x}
    for e in drift:
        if not e.free_symbols <= set(x) or e.subs(zero) != 0:
            return None, None
        row = [sympy.diff(e, xj) for xj in x]
        if not all(c.is_number for c in row):
            return None, None
        if sympy.simplify(e - sum(c * xj for c, xj in zip(row, x))) != 0:
            return None, None
        A.append(tuple(float(c) for c in row))
    B = tuple(tuple(float(inputs[j][i]) for j in range(len(inputs))) for i in range(len(x)))
    return tuple(A), B


# ------------------------------------------------------------------- diffplan init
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
        plain = _IDENT.match(value) or re.fullmatch(r"[A-Za-z0-9_*+/().\- ]+", value)
        if plain and _plain(compose_override(value, "--set x")) == value and value.strip() == value:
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
    """The text of a new, commented problem file (a copy of `like`, or a unicycle example)."""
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
        "controls": _yaml(list(problem.controls)),
        "lti": dyn.is_lti,
        "A": [_yaml([_int_or_float(v) for v in row]) for row in dyn.A] if dyn.is_lti else [],
        "B": [_yaml([_int_or_float(v) for v in row]) for row in dyn.B] if dyn.is_lti else [],
        "drift": None if dyn.is_driftless else _yaml([_expr_yaml(e) for e in dyn.drift]),
        "inputs": [(u, _yaml([_expr_yaml(e) for e in g])) for u, g in zip(problem.controls,
                                                                        dyn.inputs)],
        "bounded": domain.bounded,
        "box": [(s, _yaml([domain.lower[i], domain.upper[i]])) for i, s in enumerate(states)]
        if domain.bounded else [],
        "periodic": _yaml([states[i] for i in domain.periodic]) if domain.periodic else None,
        "obstacles": [_yaml(ob.to_yaml(states)) for ob in problem.obstacles],
        "target": _yaml(problem.target.init_value(states)),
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
