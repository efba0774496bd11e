"""Non-characteristic boundary (the paper's Definition; Assumption "Compact Domain").

At every boundary point some input field must cross the surface:
max_i |n(x) . g_i(x)| > 0. Per surface (box faces, obstacle surfaces), the
expressions n . g_i are restricted to the surface symbolically: all zero there
means failure on the whole surface (positive measure), a nonzero constant
means it holds, and otherwise the failing set is their common zero set,
written as equations and located by Newton from dense seeded samples (an
analytic function that is not identically zero vanishes on a set of measure
zero, so the sampled fraction within tolerance is ~0 there).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sympy

from ...geometry.shapes import Ball, Box
from ...numerics.system import CompiledSystem
from ...problem.model import Problem
from .lie import Symbolic, SymbolicFailed, _few, newton_zeros, show, tidy, zero_form

__all__ = ["Region", "Surface", "surfaces", "check_surface", "boundary_analysis", "moved_inside", "walls_moved_inside"]

HOLDS, MEASURE_ZERO, POSITIVE = "holds", "fails on a set of measure zero", "fails on a set of positive measure"
INSET = 0.05  # a face where every input vanishes: is it crossed this share of its interval inside the domain?


def _num(v: float) -> str:
    return show(sympy.Float(v)) if float(v) != int(v) else str(int(v))


# ---------------------------------------------------------------- geometry
class Region:
    """The domain box minus the obstacles, in numpy (membership, wrapping, sampling)."""

    def __init__(self, problem: Problem):
        self.d = problem.d
        dom = problem.domain
        self.bounded = dom.bounded
        self.lower = np.array(dom.lower, dtype=float) if dom.bounded else None
        self.upper = np.array(dom.upper, dtype=float) if dom.bounded else None
        self.periodic = tuple(dom.periodic)
        self.obstacles = problem.obstacles

    def wrap(self, x: np.ndarray) -> np.ndarray:
        x = np.array(x, dtype=float)
        for k in self.periodic:
            lo, hi = self.lower[k], self.upper[k]
            x[:, k] = lo + np.mod(x[:, k] - lo, hi - lo)
        return x

    def in_box(self, x: np.ndarray, slack: float = 1e-9) -> np.ndarray:
        if not self.bounded:
            return np.ones(x.shape[0], dtype=bool)
        return np.all((x >= self.lower - slack) & (x <= self.upper + slack), axis=1)

    def outside_obstacles(self, x: np.ndarray, skip: object = None, slack: float = 1e-9) -> np.ndarray:
        ok = np.ones(x.shape[0], dtype=bool)
        for ob in self.obstacles:
            if ob is not skip:
                ok &= ~ob.contains(x[:, list(ob.dims)], slack=slack)
        return ok

    def contains(self, x: np.ndarray) -> np.ndarray:
        return self.in_box(x) & self.outside_obstacles(x)

    def uniform(self, rng: np.random.Generator, n: int, scale: float = 3.0) -> np.ndarray:
        if self.bounded:
            return self.lower + (self.upper - self.lower) * rng.random((n, self.d))
        return scale * rng.standard_normal((n, self.d))


# ---------------------------------------------------------------- surfaces
@dataclass
class Surface:
    name: str  # "x = 3", "obstacle 1: |(x, y) - (0, 0)| = 0.5"
    equation: str  # the surface's own equation: "x = 3", "|(x, y) - (0, 0)| = 0.5"
    kind: str  # "face" | "ball" | "box obstacle face"
    normal_dot: list[sympy.Expr]  # n(x) . g_i(x), i = 1..m, in the state symbols
    restricted: list[sympy.Expr]  # the same restricted to the surface (substituted / parametrised)
    display: list[sympy.Expr]  # what `= 0` is printed for (original coordinates)
    sample: Callable[[np.random.Generator, int], np.ndarray]
    project: Callable[[np.ndarray], np.ndarray]
    valid: Callable[[np.ndarray], np.ndarray]  # on the part of the surface that bounds Omega
    flat: bool = True  # a face: its `n . g_i = 0` equations are worth factoring
    # a face of the domain's box: its coordinate, and that coordinate a small step inside the domain
    # (`INSET` of the interval), where `check_surface` looks whether the inputs cross a parallel wall
    axis: int | None = None
    inset: float | None = None
    inset_interval: tuple[float, float] | None = None  # the coordinate's interval with that wall moved there


def _face(region: Region, x, G: sympy.Matrix, k: int, c: float, name: str, kind: str,
          lo: np.ndarray, hi: np.ndarray, valid, sign: int = 1) -> Surface:
    exprs = [sign * G[k, i] for i in range(G.cols)]  # n = sign e_k, pointing out of Omega
    restricted = [e.subs(x[k], c) for e in exprs]
    display = [G[k, i].subs(x[k], c) for i in range(G.cols)]  # the sign is irrelevant in `= 0`

    def sample(rng, n):
        p = lo + (hi - lo) * rng.random((n, region.d))
        p[:, k] = c
        return p

    def project(p):
        p = np.array(p, dtype=float)
        p[:, k] = c
        return region.wrap(p)

    return Surface(name, f"{x[k]} = {_num(c)}", kind, exprs, restricted, display, sample, project, valid)


def moved_inside(lo: float, hi: float, lower: bool, upper: bool) -> tuple[float, float]:
    """The interval [lo, hi] with its lower and/or upper wall moved `INSET` of it inside."""
    step = INSET * (hi - lo)
    return float(lo + step * lower), float(hi - step * upper)


def walls_moved_inside(region: Region, points, states) -> list[dict] | None:
    """Where every point lies on a face of the domain's box (not a periodic coordinate's): per
    coordinate with such faces, those walls and its interval with them moved `INSET` of it inside, as
    {"state", "walls", "interval"}; None where some point is inside the box or on no face."""
    if not region.bounded or not len(points):
        return None
    lo, hi = region.lower, region.upper
    faces: dict[int, set[int]] = {}
    for p in np.asarray(points, dtype=float):
        on = [(k, side) for k in range(region.d) if k not in region.periodic
              for side, c in ((-1, lo[k]), (1, hi[k])) if abs(p[k] - c) <= 1e-9 * max(1.0, abs(c))]
        if not on:
            return None
        for k, side in on:
            faces.setdefault(k, set()).add(side)
    return [{"state": str(states[k]),
             "walls": [float(c) for side, c in ((-1, lo[k]), (1, hi[k])) if side in faces[k]],
             "interval": list(moved_inside(lo[k], hi[k], -1 in faces[k], 1 in faces[k]))} for k in sorted(faces)]


def surfaces(problem: Problem, system: CompiledSystem, region: Region) -> list[Surface]:
    """Box faces (none for periodic coordinates) and obstacle surfaces that meet the domain."""
    x, G, d = system.x, system.G, problem.d
    out: list[Surface] = []
    if region.bounded:
        lo, hi = region.lower, region.upper
        for k in range(d):
            if k in region.periodic:
                continue
            for c, sign in ((lo[k], -1), (hi[k], 1)):
                def valid(p, k=k):
                    return region.in_box(p) & region.outside_obstacles(p)
                face = _face(region, x, G, k, float(c), f"{x[k]} = {_num(c)}", "face", lo, hi, valid, sign)
                face.axis, face.inset_interval = k, moved_inside(lo[k], hi[k], sign < 0, sign > 0)
                face.inset = face.inset_interval[0 if sign < 0 else 1]
                out.append(face)
    for j, ob in enumerate(problem.obstacles, start=1):
        out += _OBSTACLE_SURFACES[ob.kind](region, x, G, j, ob)
    return out


def _box_faces(region: Region, x, G: sympy.Matrix, j: int, ob: Box) -> list[Surface]:
    """The faces of box obstacle j, sampled over the box in its coordinates and the domain elsewhere."""
    d, names = region.d, ", ".join(str(x[i]) for i in ob.dims)
    blo = region.lower.copy() if region.bounded else np.full(d, -3.0)
    bhi = region.upper.copy() if region.bounded else np.full(d, 3.0)
    blo[list(ob.dims)], bhi[list(ob.dims)] = np.array(ob.lower), np.array(ob.upper)

    def valid(p):
        return (region.in_box(p) & region.outside_obstacles(p, skip=ob)
                & ob.contains_closed(p[:, list(ob.dims)], 1e-9))

    # side -1 (lower face): n = +e_k points out of Omega, into the obstacle
    return [_face(region, x, G, k, c, f"obstacle {j} (box in {names}): {x[k]} = {_num(c)}",
                  "box obstacle face", blo, bhi, valid, -side) for _, k, c, side in ob.faces()]


def _ball(region: Region, x, G: sympy.Matrix, j: int, ob: Ball) -> list[Surface]:
    names = ", ".join(str(x[i]) for i in ob.dims)
    equation = f"|({names}) - ({', '.join(_num(c) for c in ob.center)})| = {_num(ob.radius)}"
    name = f"obstacle {j}: {equation}"
    dims, c, r = list(ob.dims), np.array(ob.center, dtype=float), float(ob.radius)
    offsets = [x[k] - tidy(sympy.Float(c[a])) for a, k in enumerate(dims)]
    display = [sympy.Add(*[offsets[a] * G[k, i] for a, k in enumerate(dims)]) for i in range(G.cols)]
    exprs = [e / r for e in display]
    if len(dims) == 2:  # parametrise the circle: the restriction is exact
        phi = sympy.Symbol("phi", real=True)
        sub = {x[dims[0]]: c[0] + r * sympy.cos(phi), x[dims[1]]: c[1] + r * sympy.sin(phi)}
        restricted = [e.subs(sub) for e in exprs]
    else:
        restricted = list(exprs)

    def sample(rng, n):
        return ob.sample_surface(rng, region.uniform(rng, n))

    def project(p):
        return region.wrap(ob.project(p))

    def valid(p):
        return region.in_box(p) & region.outside_obstacles(p, skip=ob)

    return [Surface(name, equation, "ball", exprs, restricted, display, sample, project, valid, flat=False)]


_OBSTACLE_SURFACES = {"ball": _ball, "box": _box_faces}  # kind -> the surfaces the check examines


# ---------------------------------------------------------------- the check
def _is_zero(e: sympy.Expr) -> bool:
    if e == 0:
        return True
    if sympy.count_ops(e) <= 200:
        return sympy.simplify(e) == 0
    return False


def _factored(e: sympy.Expr) -> sympy.Expr:
    return sympy.factor(e) if sympy.count_ops(e) <= 80 else e


def _symbolic_restriction(s: Surface) -> tuple[list[sympy.Expr], list[bool]]:
    """n . g_i restricted to the surface, simplified, and which of them vanish identically there."""
    restricted = [sympy.simplify(e) if sympy.count_ops(e) <= 200 else e for e in s.restricted]
    return restricted, [_is_zero(e) for e in restricted]


def _equations(s: Surface, crossing: list[int], guard: Symbolic) -> list[str]:
    """`n . g_i = 0` for the inputs i that may cross, factored where sympy can (display only)."""
    out = []
    for i in crossing:
        e = s.display[i]
        if s.flat:
            e = guard.attempt("factor n . g on a surface", _factored, e, default=e)
        out.append(f"{show(zero_form(e))} = 0")
    return out


def check_surface(s: Surface, system: CompiledSystem, n: int, rng: np.random.Generator, tol: float,
                  guard: Symbolic | None = None) -> dict:
    """One surface: symbolic where sympy can restrict n . g_i to it, else sampled + Newton.

    On the numerical route (sympy failed or ran out of time) an input counts as vanishing on the
    surface when |n . g_i| < tol at every sample; `method` says which route and why.
    """
    guard = guard if guard is not None else Symbolic()
    fn = system.numpy_fn(sympy.Matrix([s.normal_dot]))

    def residual(p):
        return fn(p)[:, 0, :]

    pts = s.sample(rng, n)
    pts = pts[s.valid(pts)]
    entry = {"surface": s.name, "kind": s.kind, "samples": int(pts.shape[0])}
    if pts.shape[0] == 0:
        entry.update(status=HOLDS, method="outside the domain", failing_set=None,
                     fraction_within_tol=0.0, points=[], crossing="")
        return entry
    try:
        restricted, zero = guard(f"restrict n . g to {s.name}", _symbolic_restriction, s)
        numerical = None
    except SymbolicFailed as exc:
        numerical = str(exc)
    per_input = np.abs(np.nan_to_num(residual(pts), nan=0.0))  # (N, m)
    mags = per_input.max(axis=1) if per_input.shape[1] else np.zeros(pts.shape[0])
    if numerical is not None:
        zero = [bool(np.all(per_input[:, i] < tol)) for i in range(per_input.shape[1])]
    frac = float(np.mean(mags < tol))
    entry["fraction_within_tol"] = frac
    entry["min_max_abs_n_dot_g"] = float(mags.min())
    entry["crossing"] = ", ".join(f"g{i + 1}" for i, z in enumerate(zero) if not z) or "none"
    prefix = "" if numerical is None else "numerical: "  # the reason is in `method_reason`
    if numerical is not None:
        entry["method_reason"] = numerical

    if all(zero):
        entry.update(status=POSITIVE, method="symbolic" if numerical is None else prefix + "sampled",
                     failing_set=f"{s.equation} (everywhere: n . g_i = 0 for every input)", points=_few(pts))
        if s.axis is not None:  # does some input cross a wall a little inside? (sqrt(x) at x = 0 does)
            inner = pts.copy()
            inner[:, s.axis] = s.inset
            crossed = np.abs(np.nan_to_num(residual(inner), nan=0.0)).max(axis=1) >= tol
            if crossed.size and np.mean(crossed) >= 0.99:
                entry["inset"] = {"state": str(system.x[s.axis]), "value": float(s.inset),
                                  "interval": [float(v) for v in s.inset_interval]}
        return entry
    if numerical is None and any(e.is_number and e != 0 for e in restricted):
        i = next(i for i, e in enumerate(restricted) if e.is_number and e != 0)
        entry.update(status=HOLDS, method="symbolic", failing_set=None, points=[],
                     reason=f"n . g{i + 1} = {show(restricted[i])} on the surface")
        return entry
    eqs = _equations(s, [i for i, z in enumerate(zero) if not z], guard)
    if frac > 0.01:  # not analytic (Abs, Heaviside, ...): a sampled positive fraction
        entry.update(status=POSITIVE, method=prefix + "sampled", failing_set=", ".join([s.equation] + eqs),
                     points=_few(pts[mags < tol]))
        return entry
    order = np.argsort(mags)[: min(128, len(mags))]
    zeros = newton_zeros(residual, pts[order], s.project, tol=tol)
    zeros = zeros[s.valid(zeros)] if zeros.shape[0] else zeros
    if zeros.shape[0] == 0:
        entry.update(status=HOLDS, method=prefix + "sampled + Newton (no zero on the surface)", failing_set=None,
                     points=[])
        return entry
    entry.update(status=MEASURE_ZERO, method=("symbolic equations, located by Newton" if numerical is None
                                              else prefix + "sampled, located by Newton"),
                 failing_set=", ".join([s.equation] + eqs), points=_few(zeros))
    return entry


def boundary_analysis(problem: Problem, system: CompiledSystem, region: Region, n: int,
                      rng: np.random.Generator, tol: float, guard: Symbolic | None = None) -> dict:
    guard = guard if guard is not None else Symbolic()
    surfs = surfaces(problem, system, region)
    results = [check_surface(s, system, n, rng, tol, guard) for s in surfs]
    fails = [r["surface"] for r in results if r["status"] != HOLDS]
    positive = [r["surface"] for r in results if r["status"] == POSITIVE]
    periodic = [problem.states[k] for k in region.periodic]
    # a box has edges and corners where two walled coordinates meet; with at most one coordinate
    # that does not wrap (a torus, or a slab S^1 x ... x [a, b]) its boundary is flat faces only
    box_edges = region.bounded and region.d - len(region.periodic) >= 2
    return {
        "bounded": region.bounded,
        "periodic": periodic,
        "surfaces": results,
        "failures": fails,
        "positive_measure_failures": positive,
        "non_characteristic": not fails,
        "box_edges": box_edges,
        "c2_boundary": not box_edges and all(o.smooth for o in problem.obstacles),
        "method": "numerical" if any("method_reason" in r for r in results) else "symbolic",
    }
