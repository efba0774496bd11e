"""The problem sections -> a validated `Problem`: names, dynamics, domain, obstacles, target, noise, stages.

    problem = ProblemReader(file, base_dir, source, stem).problem(root)   # root: the document's node

`ProblemReader` holds what later sections depend on (the declared states,
controls and parameters, the domain); the obstacle shapes
(`geometry.shapes.SHAPES`) and the target/noise kinds
(`numerics.distributions.kinds`) read their own blocks through it.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import sympy

from ..geometry.shapes import SHAPES
from ..numerics.distributions.kinds import NOISES, TARGETS, default_noise
from . import expr as _expr
from .auto import AUTO, resolve_auto
from .canon import section_contents
from .model import ControlBounds, Domain, Dynamics, Problem, Start, closed_form_applies, has_walls
from .nodes import NodeReader, close, fmt, fmt_vec, int_or_float, join, names_list
from .options import STAGE_OPTIONS
from .stage_options import read_stages
from .yamlpos import Node

__all__ = ["TOP_KEYS", "REQUIRED_KEYS", "ProblemReader"]

TOP_KEYS = ("name", "description", "states", "controls", "control_norm", "parameters", "dynamics", "domain",
            "obstacles", "target", "start", "noise", "horizon", "dt", "budget", *STAGE_OPTIONS)
REQUIRED_KEYS = ("states", "controls", "dynamics", "domain", "target", "horizon", "dt")
_SYMMETRY_TOL = 1e-9
START_SPREAD = 0.01  # the first leg begins where the forward law has added this share of p_start's variance
START_QUERIES_REASON = ("the first leg's law is fitted at the forward particles only: at small tau the KDE score "
                        "at far query points is about distance / h^2 and sets the fit's scale, so the law is worst "
                        "where the first leg begins (docs/theory.md#start-distributions)")
START_HANDOVER_REASON = ("the first leg's particles follow the start's own forward cloud, where its law was fitted; "
                         "the KDE field the handover blends in is largest in that cloud's tails, where the first "
                         "leg runs outwards (docs/theory.md#start-distributions)")
_PSD_TOL = 1e-10


class ProblemReader(NodeReader):
    """Validates one document; holds what later sections depend on (states, domain, ...)."""

    def __init__(self, file: str, base_dir: Path, source: Path | None, stem: str):
        self.file = file
        self.base_dir = base_dir
        self.source = source
        self.stem = stem
        self.states: tuple[str, ...] = ()
        self.controls: tuple[str, ...] = ()
        self.limits: ControlBounds | None = None
        self.params: dict[str, sympy.Expr] = {}
        # the parameters' values, for numeric fields (`radius: 2*r`); kept numeric while the
        # parametric pass over the dynamics makes `params` symbols
        self.constants: dict[str, sympy.Expr] = {}
        self.domain: Domain | None = None

    # ---- values over the states ---------------------------------------------------
    def state(self, node: Node, path: str) -> int:
        name = node.text if node.kind == "scalar" else ""
        if node.kind != "scalar" or name not in self.states:
            got = f"`{name}`" if node.kind == "scalar" else node.show()
            raise node.error(path, f"unknown state {got}{close(name, self.states)}; "
                                   f"states: {names_list(self.states)}")
        return self.states.index(name)

    def named(self, node: Node, path: str) -> dict[int, tuple[Node, str]]:
        """A mapping from state names to values: {state index: (value node, path)}."""
        if node.kind != "map" or not node.items:
            raise node.error(path, f"expected a mapping from state names ({names_list(self.states)}) "
                                   f"to values, got {node.show()}")
        out: dict[int, tuple[Node, str]] = {}
        for key, value in node.items:
            if key.text not in self.states:
                raise key.error(path, f"unknown state `{key.text}`{close(key.text, self.states)}; "
                                      f"states: {names_list(self.states)}")
            out[self.states.index(key.text)] = (value, join(path, key.text))
        return dict(sorted(out.items()))

    def per_state(self) -> str:
        return f" (one per state: {names_list(self.states)})"

    def vector(self, node: Node, path: str, **bounds) -> tuple[float, ...]:
        items = self.seq(node, path, len(self.states), "numbers", self.per_state())
        return tuple(self.number(n, f"{path}[{i}]", **bounds) for i, n in enumerate(items))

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
        parts = [f"states {names_list(self.states)}"]
        if self.controls:
            parts.append(f"controls {names_list(self.controls)}")
        if self.params:
            parts.append(f"parameters {names_list(list(self.params))}")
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
        parametric = None
        if self.params:  # again with each parameter a symbol: what a perturbed plant substitutes into
            values, self.params = self.params, {k: sympy.Symbol(k, real=True) for k in self.params}
            try:
                parametric = self.dynamics(top["dynamics"], "dynamics")
            finally:
                self.params = values
        self.domain = domain = self.parse_domain(top["domain"], "domain")
        obstacles = self.obstacles(top["obstacles"], "obstacles") if "obstacles" in top else ()
        target = self.target(top["target"], "target", obstacles)
        noise = self.noise(top.get("noise"), "noise", dynamics)
        horizon = self.number(top["horizon"], "horizon", gt=0.0)
        dt = self.number(top["dt"], "dt", gt=0.0)
        if dt > horizon:
            raise top["dt"].error("dt", f"must be <= horizon ({fmt(horizon)}), got {top['dt'].text}")
        closed_form = closed_form_applies(dynamics, domain, obstacles)
        budget = self.duration(top["budget"], "budget") if "budget" in top else None
        start = self.start(top["start"], "start", obstacles, dynamics, noise, horizon) if "start" in top else None
        depth = _depth_of(dynamics, self.states, domain)
        declared, declared_init, auto_kl = read_stages(self, top, closed_form, depth)
        stages, train_init, resolved = resolve_auto(declared, declared_init, dynamics=dynamics, target=target,
                                                    horizon=horizon, dt=dt, states=self.states,
                                                    closed_form=closed_form, walls=has_walls(domain),
                                                    obstacles=tuple(obstacles), depth=depth, auto_kl=auto_kl,
                                                    noise_density=noise.has_density)
        if stages["rollout"].stretch != 1.0 and not dynamics.is_driftless:
            raise self.option_node(top, "rollout", "stretch").error(
                "rollout.stretch", "slows the law down along the same paths, which only a driftless system does "
                                   "(the drift does not slow down); use 1, or a longer horizon and train again")
        if stages["robustness"].combined:
            self.combined(top, stages["robustness"].combined)
        if stages["rollout"].handover > 0 and not noise.has_density:
            raise self.option_node(top, "rollout", "handover").error(
                "rollout.handover", "needs a noise density p_n to compare the forward density with; `noise: forward` "
                                    "has none: use noise: uniform or gaussian, or handover: 0")
        common = dict(description=description, source=self.source, states=self.states, controls=self.controls,
                      parameters=tuple((k, float(v)) for k, v in self.params.items()), dynamics=dynamics,
                      domain=domain, obstacles=obstacles, noise=noise, dt=float(dt), bounds=self.limits,
                      parametric=parametric)
        start_problem = None
        if start is not None:
            if auto_kl:  # the first leg keeps auto's choice without the bracket depth (score)
                declared, declared_init, _ = read_stages(self, top, closed_form)
            start_problem = self.first_leg(top["start"], f"{name}.start", start, declared, declared_init, common,
                                           closed_form)
        return Problem(
            name=name, target=target, horizon=float(horizon), **common, **stages, train_init=train_init,
            resolved=resolved, start=start, start_problem=start_problem, budget=budget,
            sections=section_contents(self.states, self.controls, dynamics, domain, obstacles, target,
                                      noise, horizon, dt, stages, train_init, self.limits, start),
        )

    def duration(self, node: Node, path: str) -> float:
        """A time in seconds: a number, or a text such as 90s, 5m, 2m30s, 1h."""
        from ..pipeline.budget import parse_duration

        try:
            return parse_duration(node.text if node.kind == "scalar" else "")
        except ValueError as exc:
            raise node.error(path, str(exc)) from None

    def start(self, node: Node, path: str, obstacles: Sequence, dynamics: Dynamics, noise, horizon: float) -> Start:
        """`start: {<law>: ..., horizon: T1, smoothing: s}`: the law in the target's forms, the first
        leg's horizon (default the problem's), the smoothing of a law without a density (default 0.05)."""
        if node.kind != "map":
            raise node.error(path, f"expected a mapping: a law ({names_list(tuple(TARGETS))}) with optional "
                                   f"horizon and smoothing, got {node.show()}")
        if not dynamics.is_driftless:
            raise node.error(path, "needs a driftless system: the first leg runs a law backwards (u -> -u), and "
                                   "with a drift the reversed path is not a path of the system; remove `start` "
                                   "(the rollout then starts from p_n)")
        if not noise.has_density:
            raise node.error(path, "needs a noise law p_n, where the two legs meet (the first ends at p_n, the second "
                                   "starts there); `noise: forward` has none: use noise: uniform (a bounded domain) "
                                   "or noise: {gaussian: ...}")
        entries = self.mapping(node, path, (*TARGETS, "horizon", "smoothing"))
        law_node = Node("map", node.where, items=[(k, v) for k, v in node.items if k.text in TARGETS])
        spec = self.target(law_node, path, obstacles)
        t1 = self.number(entries["horizon"], join(path, "horizon"), gt=0.0) if "horizon" in entries else horizon
        sigma = self.number(entries["smoothing"], join(path, "smoothing"), gt=0.0) if "smoothing" in entries else 0.05
        return Start(spec.smoothed(sigma), float(t1), float(sigma))

    def first_leg(self, node: Node, name: str, start: Start, declared: dict, declared_init, common: dict,
                  closed_form: bool) -> Problem:
        """The first leg's problem: the start law as its target over the start's horizon, the
        declared stage options resolved for it (its own eps; no extra queries, no handover)."""
        s_declared, eps_note = self.start_eps(declared, start, common["dynamics"])
        handover_note: tuple = ()
        if s_declared["rollout"].handover not in (AUTO, 0.0):  # set by hand: none on the first leg either
            s_declared = {**s_declared, "rollout": dataclasses.replace(s_declared["rollout"], handover=0.0)}
            handover_note = (("rollout.handover", 0.0, START_HANDOVER_REASON),)
        stages, init, resolved = resolve_auto(s_declared, declared_init, dynamics=common["dynamics"],
                                              target=start.law, horizon=start.horizon, dt=common["dt"],
                                              states=self.states, closed_form=closed_form,
                                              walls=has_walls(common["domain"]),
                                              obstacles=tuple(common.get("obstacles") or ()),
                                              no_handover=START_HANDOVER_REASON)
        resolved = (*eps_note, *handover_note, *resolved)
        if stages["train"].extra_queries:  # far-field targets at small tau swamp the first leg's start
            stages["train"] = dataclasses.replace(stages["train"], extra_queries=0)
            resolved = (*resolved, ("train.extra_queries", 0, START_QUERIES_REASON))
        problem = Problem(
            name=name, leg="start", target=start.law, horizon=float(start.horizon), **common, **stages,
            train_init=init, resolved=resolved,
            sections=section_contents(self.states, self.controls, common["dynamics"], common["domain"],
                                      common["obstacles"], start.law, common["noise"], start.horizon, common["dt"],
                                      stages, init, self.limits))
        self.start_process(node, problem)
        return problem

    def start_eps(self, declared: dict, start: Start, dynamics: Dynamics) -> tuple[dict, tuple]:
        """rollout.eps of the first leg, where it is `auto`: the forward time at which the forward
        law has added START_SPREAD of p_start's smallest variance s2 (2 eps lambda = START_SPREAD s2, lambda
        the largest eigenvalue of G G^T at its centres, at least 1). The first leg then begins
        there, on a grid refined towards it (dense_end), instead of at the start law's largest
        inputs with the problem's uniform steps (docs/theory.md#start-distributions)."""
        from .auto import AUTO, MAX_EPS_FRACTION, _two_digits, gram_eigenvalue

        ro = declared["rollout"]
        if ro.eps != AUTO:
            return declared, ()
        s2, centres = start.law.spread()
        lam = gram_eigenvalue(centres, dynamics.inputs, self.states)
        eps = _two_digits(min(START_SPREAD * s2 / (2.0 * lam), MAX_EPS_FRACTION * start.horizon))
        why = (f"the first leg begins where the forward law has added {START_SPREAD:g} of p_start's smallest "
               f"variance {s2:.3g} (lambda = {lam:.3g})")
        return {**declared, "rollout": dataclasses.replace(ro, eps=eps)}, (("rollout.eps", eps, why),)

    def start_process(self, node: Node, start_problem: Problem) -> None:
        """The first leg must carry p_start to p_n: refuse a forward process that does not drift to p_n."""
        from ..stages.forward.processes import resolve_process

        process = resolve_process(start_problem)
        if process == "lti":
            raise node.error("start", "the LTI closed form (train.algorithm gramian or auto on an LTI system) spreads "
                                      "p_start without drifting to p_n, so the legs would not meet; use "
                                      "train.algorithm: score with noise: {gaussian: ...}, or remove `start`")

    def option_node(self, top: dict[str, Node], section: str, name: str) -> Node:
        """The node of a stage option that was read (from the file or `--set`), for a located error."""
        fields_ = [f.name for f in dataclasses.fields(STAGE_OPTIONS[section])]
        return self.mapping(top[section], section, fields_, what="option")[name]

    def combined(self, top: dict[str, Node], entries: tuple[str, ...]) -> None:
        """`robustness.combined`'s entries name real controls and parameters (a located error otherwise)."""
        from ..stages.robustness.perturb import parse_combined

        try:
            parse_combined(entries, self.controls, tuple(self.params))
        except ValueError as exc:
            i, message = exc.args
            entry = self.option_node(top, "robustness", "combined").items[i]
            raise entry.error(f"robustness.combined[{i}]", message) from None

    def declare(self, top: dict[str, Node]) -> None:
        seen: dict[str, str] = {}

        def names(key: str, kind: str, items: list[Node] | None = None) -> tuple[str, ...]:
            items = self.seq(top[key], key, what="names") if items is None else items
            if not items:
                raise top[key].error(key, f"declare at least one {kind}")
            out = []
            for i, n in enumerate(items):
                where = f"{key}[{i}]" if top[key].kind == "seq" else key
                name = self.ident(n, where)
                if name in seen:
                    raise n.error(where, f"`{name}` is already declared as a {seen[name]}")
                seen[name] = kind
                out.append(name)
            return tuple(out)

        self.states = names("states", "state")
        cnode = top["controls"]
        if cnode.kind == "map":  # controls: {v: [-2, 2], omega: 4, w: null}: names with their bounds
            self.controls = names("controls", "control", [k for k, _ in cnode.items])
        else:
            self.controls = names("controls", "control")
        self.limits = self.control_bounds(cnode, top.get("control_norm"))
        pnode = top.get("parameters")
        if pnode is None or (pnode.kind == "scalar" and pnode.tag == "null"):
            return
        if pnode.kind != "map":
            raise pnode.error("parameters", f"expected a mapping from names to numbers, got {pnode.show()}")
        for key, value in pnode.items:
            path = join("parameters", key.text)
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
            self.constants[name] = e

    def control_bounds(self, cnode: Node, nnode: Node | None) -> ControlBounds | None:
        """`controls: {u: [lo, hi] | b (for [-b, b]) | null}` and `control_norm: b` -> the bounds,
        or None when nothing is bounded."""
        m = len(self.controls)
        lower, upper = [-np.inf] * m, [np.inf] * m
        if cnode.kind == "map":
            for j, (key, value) in enumerate(cnode.items):
                path = join("controls", key.text)
                if value.kind == "scalar" and value.tag == "null":
                    continue
                if value.kind == "seq":
                    lo, hi = self.interval(value, path)
                    if not lo <= 0 <= hi:  # u = 0 (a driftless system's rest) must be admissible
                        raise value.error(path, f"the interval must contain 0, got [{value.items[0].text}, "
                                                f"{value.items[1].text}]")
                elif value.kind == "scalar" and value.tag in ("int", "float", "str"):
                    hi = self.number(value, path, gt=0.0)  # b: the interval [-b, b]
                    lo = -hi
                else:
                    raise value.error(path, "expected [lower, upper] (containing 0), a bound b > 0 for "
                                            f"[-b, b], or null (unbounded), got {value.show()}")
                lower[j], upper[j] = lo, hi
        norm = None
        if nnode is not None and not (nnode.kind == "scalar" and nnode.tag == "null"):
            norm = self.number(nnode, "control_norm", gt=0.0)
        if norm is None and all(np.isinf(lower)) and all(np.isinf(upper)):
            return None
        return ControlBounds(tuple(float(v) for v in lower), tuple(float(v) for v in upper), norm)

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
            A = self.matrix(entries["A"], join(path, "A"), d, d, "state")
            B = self.matrix(entries["B"], join(path, "B"), d, len(self.controls), "control")
            x = self.names(False)
            drift = tuple(sum((_expr.number(int_or_float(A[i][j])) * x[s]
                               for j, s in enumerate(self.states)), sympy.Integer(0))
                          for i in range(d))
            inputs = tuple(tuple(_expr.number(int_or_float(B[i][j])) for i in range(d))
                           for j in range(len(self.controls)))
            return Dynamics(drift, inputs, A, B)
        if given[0] == "xdot":
            drift, inputs = self.split_xdot(entries["xdot"], join(path, "xdot"))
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
                            f" (one per {per}: {names_list(names)})")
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
            p = join(path, "drift")
            drift = no_controls(self.field(entries["drift"], p, names), p,
                                self.seq(entries["drift"], p))
        inode = entries["inputs"]
        ipath = join(path, "inputs")
        fields_ = self.mapping(inode, ipath, self.controls, what="control")
        inputs = []
        for u in self.controls:
            if u not in fields_:
                raise inode.error(ipath, f"missing the input field of control `{u}`")
            p = join(ipath, u)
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
        if "unbounded" in entries and self.boolean(entries["unbounded"], join(path, "unbounded")):
            extra = [k for k in ("box", "periodic") if k in entries]
            if extra:
                raise entries[extra[0]].error(join(path, extra[0]),
                                              "an unbounded domain has no box or periodic coordinates")
            return Domain(bounded=False)
        if "box" not in entries:
            raise node.error(path, "missing required key `box` (an interval per state), "
                                   "or use `domain: {unbounded: true}`")
        bpath = join(path, "box")
        box = self.named(entries["box"], bpath)
        for i, s in enumerate(self.states):
            if i not in box:
                raise entries["box"].error(bpath, f"state `{s}` has no interval; a bounded domain "
                                                  "needs [lower, upper] for every state "
                                                  "(or use `domain: {unbounded: true}`)")
        bounds = [self.interval(n, p) for n, p in box.values()]
        periodic: list[int] = []
        if "periodic" in entries:
            ppath = join(path, "periodic")
            for k, n in enumerate(self.seq(entries["periodic"], ppath, what="state names")):
                i = self.state(n, f"{ppath}[{k}]")
                if i in periodic:
                    raise n.error(f"{ppath}[{k}]", f"`{self.states[i]}` is listed twice")
                periodic.append(i)
        return Domain(True, tuple(b[0] for b in bounds), tuple(b[1] for b in bounds),
                      tuple(sorted(periodic)))

    def describe_domain(self, dims: Sequence[int]) -> str:
        d = self.domain
        return ", ".join(f"{self.states[i]} in [{fmt(d.lower[i])}, {fmt(d.upper[i])}]" for i in dims)

    def wrap_periodic(self, point: Sequence[float]) -> tuple[float, ...]:
        """A full state with each periodic coordinate moved into the domain's window by whole
        periods (a heading of -0.3 on [0, 2 pi] is 2 pi - 0.3): the same point of the circle."""
        d, out = self.domain, [float(v) for v in point]
        for i, P in d.periods():
            if not d.lower[i] <= out[i] <= d.upper[i]:
                out[i] = float(d.lower[i] + np.mod(out[i] - d.lower[i], P))
        return tuple(out)

    def outside(self, point: Sequence[float], dims: Sequence[int]) -> str | None:
        """Why `point` (coordinates `dims`) is outside the bounded domain, or None."""
        d = self.domain
        if not d.bounded:
            return None
        for x, i in zip(point, dims):
            if not d.lower[i] <= x <= d.upper[i]:
                return (f"{self.states[i]} = {fmt(x)} is not in "
                        f"[{fmt(d.lower[i])}, {fmt(d.upper[i])}]")
        return None

    def obstacles(self, node: Node, path: str) -> tuple:
        if node.kind == "scalar" and node.tag == "null":
            return ()
        out = []
        for k, item in enumerate(self.seq(node, path, what="obstacles")):
            p = f"{path}[{k}]"
            kind, body = self.one_of(item, p, tuple(SHAPES))
            out.append(SHAPES[kind].parse(self, body, join(p, kind)))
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
                                               f"{fmt(mat[i, j])} but {path}[{j}][{i}] = "
                                               f"{fmt(mat[j, i])}")
            eig = np.linalg.eigvalsh(mat)
            scale = max(1.0, float(np.abs(eig).max()))
            if definite and eig.min() <= _PSD_TOL * scale:
                raise node.error(path, f"must be positive definite; its smallest eigenvalue is "
                                       f"{fmt(eig.min())}")
            if eig.min() < -_PSD_TOL * scale:
                raise node.error(path, f"must be positive semi-definite; its smallest eigenvalue "
                                       f"is {fmt(eig.min())}")
        return tuple(tuple(float(v) for v in row) for row in mat)

    def mean(self, node: Node, path: str, obstacles: Sequence = ()) -> tuple[float, ...]:
        m = self.wrap_periodic(self.vector(node, path))
        why = self.outside(m, range(len(m)))
        if why:
            raise node.error(path, f"{fmt_vec(m)} lies outside the domain: {why}")
        for k, ob in enumerate(obstacles):
            if ob.contains(np.array([m])[:, list(ob.dims)])[0]:
                raise node.error(path, f"{fmt_vec(m)} lies inside obstacles[{k}]")
        return m

    def target(self, node: Node, path: str, obstacles: Sequence):
        kind, body = self.one_of(node, path, tuple(TARGETS))
        return TARGETS[kind].read(self, body, join(path, kind), obstacles)

    def noise(self, node: Node | None, path: str, dynamics: Dynamics):
        if node is None:
            return default_noise(self.domain.bounded, dynamics.is_driftless)
        if node.kind == "scalar" and node.tag == "str":
            kind = self.string(node, path, tuple(k for k, c in NOISES.items() if c.bare_word))
            body = None
        else:
            kind, body = self.one_of(node, path, tuple(NOISES))
        return NOISES[kind].read(self, node, path, body)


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


def _depth_of(dynamics: Dynamics, states, domain: Domain):
    """The bracket depth of a driftless system (`auto.bracket_depth`), computed once when first
    asked (only `train.algorithm: auto` asks); None for a system with a drift."""
    from functools import cache

    from .auto import bracket_depth

    @cache
    def depth():
        return bracket_depth(dynamics.inputs, states, domain) if dynamics.is_driftless else None

    return depth
