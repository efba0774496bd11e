"""Stage `check`: do the paper's guarantees apply to this problem, and where do they fail?

    result = run_check(problem, system)   # JSON-able dict (cached by the CLI, shown by `report`)
    check_exit_code(result, strict)       # 0 / 1

Two checks (docs/theory.md#the-checks): controllability
(Chow-Rashevsky via Lie brackets, lie.py; Kalman rank, eigenvalues of
the forward drift -A and the Gramian for LTI systems, lti.py) and the
non-characteristic boundary (boundary.py). The verdict names the
theorem that applies, or says that none does. `render.py` shows the result:
`render_check(result, console)` (rich tables) and `check_summary(result)` (the verdict's sentence).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from ...errors import EXIT_CHECK_FAILED, EXIT_OK
from ...numerics.system import CompiledSystem
from ...problem.model import Problem
from .boundary import HOLDS, Region, _num, boundary_analysis, walls_moved_inside
from .lie import Symbolic, SymbolicFailed, lie_rank_analysis, show
from .lti import format_complex, lti_analysis

__all__ = [
    "SCHEMA", "THM_ALG2", "THM_ALG1", "THM_LTI", "NO_GUARANTEE", "default_depth", "run_check",
    "check_exit_code", "check_failure", "format_point",
]

SCHEMA = 1
THM_ALG2 = 'Theorem "Existence of deterministic reverse process"'
THM_ALG1 = 'Theorem "Deterministic realization of reverse process"'
THM_LTI = ('the LTI theorem (deterministic realization of the reverse process under Assumption '
           '"Controllable Stable Linear Time Invariant System")')
NO_GUARANTEE = "no guarantee from the paper; the method may still work"


#: the deepest Lie bracket level check builds (`check.depth`, and the default's extension)
MAX_DEPTH = 8


def default_depth(d: int) -> int:
    """Enough for the chained/bilinear systems of dimension d (the paper's 5-D needs 4), at most 8;
    `_run_check` goes on to MAX_DEPTH where only the singular set lacks rank."""
    return max(2, min(d, MAX_DEPTH))


# ---------------------------------------------------------------- sample points
def _interior_points(problem: Problem, region: Region, n: int, rng: np.random.Generator) -> np.ndarray:
    """Seeded points of Omega: uniform, plus a quarter pushed to within 1e-3 of a box face."""
    if not region.bounded:
        scale = 1.0 + problem.target.scale()
        return region.uniform(rng, n, scale=scale)
    pts = np.zeros((0, problem.d))
    for _ in range(20):  # rejection from the obstacles
        p = region.uniform(rng, 2 * n)
        near = rng.random(p.shape[0]) < 0.25
        free = [k for k in range(problem.d) if k not in region.periodic] or list(range(problem.d))
        k = rng.choice(free, size=p.shape[0])
        side = rng.random(p.shape[0]) < 0.5
        width = region.upper - region.lower
        edge = np.where(side, region.lower[k] + 1e-3 * width[k], region.upper[k] - 1e-3 * width[k])
        p[near, k[near]] = edge[near]
        pts = np.concatenate([pts, p[region.contains(p)]])
        if pts.shape[0] >= n:
            break
    return pts[:n]


# ---------------------------------------------------------------- densities
def _densities(problem: Problem) -> dict:
    """Assumption "Smoothness of Density": p_target, p_n in C^inf(closure Omega), p_n > 0."""
    target_ok, target_why = problem.target.smoothness(problem.domain)
    noise_ok, noise_why = problem.noise.smoothness()
    return {"smooth": target_ok and noise_ok, "target": target_why, "target_smooth": target_ok,
            "noise": noise_why, "noise_smooth": noise_ok}


# ---------------------------------------------------------------- run
def run_check(problem: Problem, system: CompiledSystem) -> dict[str, Any]:
    """Stage `check`: controllability and the non-characteristic boundary (docs/theory.md#the-checks).

    Never raises for a valid problem: every sympy step runs under one `Symbolic` guard, and
    where one fails (an exception, a non-polynomial determinant, too long) that part is done
    numerically and the result says so (`controllability.method`, each surface's `method`).

    Args:
        problem: the problem (options from `problem.check`).
        system: its compiled system.

    Returns:
        The whole JSON-able result, with its `verdict` (`check_exit_code` maps it to 0 / 1).
    """
    with np.errstate(all="ignore"):  # poles and branch cuts of the fields: NaN/inf, handled
        return _run_check(problem, system)


def _classify(system: CompiledSystem, points: np.ndarray, tol: float, guard: Symbolic) -> tuple[bool, str | None]:
    """Driftless? sympy's answer; numerically (g0 = 0 at every sample) when sympy fails."""
    try:
        return bool(guard("is the drift zero", lambda: system.is_driftless)), None
    except SymbolicFailed as exc:
        if all(e == 0 for e in system.g0):
            return True, None
        vals = system.numpy_fn(system.g0)(points) if points.shape[0] else np.zeros((0, system.d, 1))
        return bool(np.all(np.abs(np.nan_to_num(vals)) < tol)), str(exc)


def _finiteness(problem: Problem, system: CompiledSystem, points: np.ndarray) -> dict[str, Any]:
    """Where the drift and the input fields are finite and real at the sample points: log(x) or
    sqrt(x) on a domain with x < 0 are not (numpy gives nan there), and every other test would read
    those points as a rank drop."""
    if points.shape[0] == 0:
        return {"ok": True, "fraction_bad": 0.0, "points": [], "fields": []}
    with np.errstate(all="ignore"):
        g0 = system.numpy_fn(system.g0)(points)[:, :, 0]  # (N, d)
        G = system.numpy_fn(system.G)(points)  # (N, d, m)
    cols = [("drift", g0)] + [(u, G[:, :, j]) for j, u in enumerate(problem.controls)]
    bad = np.zeros(points.shape[0], dtype=bool)
    fields = []
    for name, vals in cols:
        for i, state in enumerate(problem.states):
            off = ~np.isfinite(vals[:, i])
            if off.any():
                bad |= off
                expr = system.g0[i] if name == "drift" else system.g[problem.controls.index(name)][i]
                fields.append(f"{name}'s {state} component {show(expr)}")
    return {"ok": not bad.any(), "fraction_bad": float(bad.mean()),
            "points": [[float(v) for v in p] for p in points[bad][:3]], "fields": fields}


def _nonsmooth(problem: Problem, system: CompiledSystem) -> list[str]:
    """The drift and input components that use abs or sign: not smooth where their argument is 0,
    while the theorems assume smooth fields (the switching set has measure zero)."""
    import sympy

    out = []
    named = [("drift", system.g0)] + [(u, g) for u, g in zip(problem.controls, system.g)]
    for name, field in named:
        for state, e in zip(problem.states, field):
            if sympy.sympify(e).has(sympy.Abs, sympy.sign):
                out.append(f"{name}'s {state} component {show(e)}")
    return out


def _finite_phrase(f: dict) -> str:
    where = ", ".join(format_point(p) for p in f["points"][:2])
    return (f"the dynamics are not finite (or not real) at {f['fraction_bad']:.0%} of the sample points "
            f"({'; '.join(f['fields'][:3])}; e.g. at {where})")


def _run_check(problem: Problem, system: CompiledSystem) -> dict:
    opts = problem.check
    timing: dict[str, float] = {}
    t_all = time.perf_counter()
    rng = np.random.default_rng(opts.seed)
    region = Region(problem)
    d, m = problem.d, problem.m
    guard = Symbolic()

    t0 = time.perf_counter()
    depth = opts.depth or default_depth(d)
    points = _interior_points(problem, region, opts.samples, rng)
    if points.shape[0] == 0:  # the obstacles cover the sampled box: rank at box points instead
        points = region.uniform(rng, opts.samples, scale=1.0 + problem.target.scale())
    driftless, classify_reason = _classify(system, points, opts.tol, guard)
    lti = system.is_lti
    cls = "driftless" if driftless else ("lti" if lti else "drift")
    timing["classify"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # a driftless system's default depth goes deeper where only the singular set lacks rank (with a
    # drift the rank is accessibility alone, and an LTI system's verdict is Kalman's); a depth the
    # file sets is kept
    lie_args = dict(project=region.wrap, valid=region.contains, with_drift=not driftless,
                    extend=MAX_DEPTH if driftless and not opts.depth else 0)
    try:
        lie = lie_rank_analysis(system, points, depth, opts.tol, guard=guard, **lie_args)
    except Exception as exc:  # a failure outside the guarded steps: redo it all numerically
        lie = lie_rank_analysis(system, points, depth, opts.tol, guard=Symbolic(per_step=0), **lie_args)
        lie["method_reasons"].insert(0, f"the symbolic route failed ({type(exc).__name__}: "
                                        f"{str(exc).splitlines()[0][:120] if str(exc) else ''})")
    drop = lie.get("rank_drop") or {}
    if drop.get("found") and not drop.get("everywhere"):  # only on walls? then they can move inside
        moved = walls_moved_inside(region, drop.get("points") or [], problem.states)
        if moved:
            drop["walls_moved_inside"] = moved
    if classify_reason:
        lie["method_reasons"].insert(0, classify_reason + " (drift tested at the samples)")
        lie["method"] = "numerical"
    lie["samples"] = int(points.shape[0])
    lie["criterion"] = ("Chow-Rashevsky (Lie algebra of g_1..g_m)" if driftless else
                        "Lie algebra rank condition with the drift (accessibility; necessary for "
                        "controllability, not sufficient)")
    lie_full = lie["rank"] == d
    timing["lie_brackets"] = time.perf_counter() - t0

    lti_res = None
    if lti:
        t0 = time.perf_counter()
        lti_res = lti_analysis(system.A, system.B, problem.horizon, opts.tol)
        timing["lti"] = time.perf_counter() - t0
    basis = "kalman" if (lti and not driftless) else "lie"
    controllable = lti_res["controllable"] if basis == "kalman" else lie_full

    t0 = time.perf_counter()
    state = rng.bit_generator.state
    try:
        boundary = boundary_analysis(problem, system, region, opts.boundary_samples, rng, opts.tol, guard)
    except Exception as exc:  # a failure outside the guarded steps: the same samples, numerically
        rng.bit_generator.state = state
        boundary = boundary_analysis(problem, system, region, opts.boundary_samples, rng, opts.tol,
                                     Symbolic(per_step=0))
        boundary["method_reason"] = f"the symbolic route failed ({type(exc).__name__})"
    timing["boundary"] = time.perf_counter() - t0

    result: dict[str, Any] = {
        "schema": SCHEMA,
        "problem": problem.name,
        "states": list(problem.states),
        "controls": list(problem.controls),
        "options": {"depth": depth, "samples": opts.samples, "boundary_samples": opts.boundary_samples,
                    "seed": opts.seed, "tol": opts.tol},
        "system": {
            "control_affine": True,  # guaranteed by the loader: xdot = g0(x) + G(x) u
            "class": cls,
            "also_lti": bool(lti and driftless),
            "d": d, "m": m,
            "drift": [show(e) for e in system.g0],
            "inputs": {f"g{i + 1}": [show(e) for e in g] for i, g in enumerate(system.g)},
        },
        "controllability": {"controllable": bool(controllable), "basis": basis,
                            # how the deciding test ran: the Kalman rank, or the Lie route taken
                            "method": "kalman" if basis == "kalman" else lie["method"],
                            "method_reasons": [] if basis == "kalman" else list(lie["method_reasons"]),
                            "lie": lie},
        "lti": lti_res,
        "boundary": boundary,
        "densities": _densities(problem),
        "finite": _finiteness(problem, system, points),
        "nonsmooth": _nonsmooth(problem, system),
    }
    result["verdict"] = _verdict(result)
    result["exit_code"] = check_exit_code(result)
    timing["total"] = time.perf_counter() - t_all
    result["timing_s"] = {k: round(v, 4) for k, v in timing.items()}
    return result


# ---------------------------------------------------------------- verdict
def _boundary_phrase(boundary: dict) -> str:
    fails = [s for s in boundary["surfaces"] if s["status"] != HOLDS]
    sets = "; ".join(s["failing_set"] or s["surface"] for s in fails)
    return f"the boundary is characteristic on {len(fails)} surface{'s' * (len(fails) != 1)} ({sets})"


def _not_controllable(lie: dict, d: int) -> str:
    drop = lie["rank_drop"]
    if lie["generic_rank"] == d and drop["found"]:
        moved = drop.get("walls_moved_inside")
        where = ("the domain's walls " + ", ".join(f"{w['state']} = {_num(c)}" for w in moved for c in w["walls"])
                 if moved else "; ".join(drop["equations"]) or
                 "the points " + ", ".join(map(format_point, drop["points"][:3])))
        return (f"the system is not controllable (the Lie bracket rank drops to {lie['rank']} < {d} on {where}, "
                f"up to depth {lie['max_depth']}; Chow-Rashevsky needs full rank everywhere)")
    return f"the system is not controllable (Lie bracket rank {lie['rank']} < {d} up to depth {lie['max_depth']})"


def _intervals(items) -> str:
    """'x: [0.05, 1], y: [-0.9, 0.9]': each {"state", "interval"} as a domain box writes it."""
    return ", ".join(f"{w['state']}: [{_num(w['interval'][0])}, {_num(w['interval'][1])}]" for w in items or ())


def _walls_inside(lie: dict) -> str:
    """The fix for a rank that drops on the domain's walls only: the intervals with them moved inside."""
    return _intervals((lie.get("rank_drop") or {}).get("walls_moved_inside"))


def _verdict(r: dict) -> dict:
    cls, d = r["system"]["class"], r["system"]["d"]
    b, dens, ctrl = r["boundary"], r["densities"], r["controllability"]
    reasons: list[str] = []
    caveats: list[str] = []
    finite = r.get("finite", {"ok": True})
    if not finite["ok"]:
        reasons.append(_finite_phrase(finite))
    if cls == "driftless":
        theorems = [THM_ALG2 + " (Algorithm 2)", THM_ALG1 + " (Algorithm 1)"]
        if not ctrl["controllable"] and finite["ok"]:  # else the rank "drops" where the fields are nan
            reasons.append(_not_controllable(ctrl["lie"], d))
        if not b["bounded"]:
            reasons.append('the domain is not compact (Assumption "Compact Domain")')
        if b["positive_measure_failures"]:
            reasons.append(_boundary_phrase(b) + " on a set of positive measure")
        if not dens["smooth"]:
            bad = [f"p_target is {dens['target']}"] * (not dens["target_smooth"]) + \
                  [f"p_n is {dens['noise']}"] * (not dens["noise_smooth"])
            reasons.append('Assumption "Smoothness of Density" fails (' + ", ".join(bad) + ")")
        if b["failures"] and not b["positive_measure_failures"]:
            caveats.append(_boundary_phrase(b) + ", a set of measure zero")
        if r.get("nonsmooth"):
            caveats.append("the fields are not smooth where abs or sign switches ("
                           + "; ".join(r["nonsmooth"][:3]) + "), which the theorems assume")
        if b.get("box_edges", b["bounded"]):
            caveats.append("a box is not a C^2 boundary (its edges and corners)")
        elif not b["c2_boundary"]:
            caveats.append("a box obstacle is not a C^2 boundary (its edges and corners)")
        if reasons:
            status = "none"
            sentence = f"{NO_GUARANTEE}: " + "; ".join(reasons) + "."
            sentence = sentence[0].upper() + sentence[1:]
        elif caveats:
            status = "up_to_measure_zero"
            sentence = (f"The paper's {THM_ALG2} (Algorithm 2; {THM_ALG1} for Algorithm 1) applies to this "
                        "controllable driftless system only up to sets of measure zero, as in the paper's own "
                        "examples: " + ", and ".join(caveats) + ".")
        else:
            status = "applies"
            sentence = (f"The paper's {THM_ALG2} (Algorithm 2; {THM_ALG1} for Algorithm 1) applies: the system "
                        "is controllable and driftless, the boundary non-characteristic and C^2, the densities "
                        "smooth.")
    elif cls == "lti":
        theorems = [THM_LTI]
        lti = r["lti"]
        if not lti["controllable"]:
            reasons.append(f"(A, B) is not controllable (Kalman rank {lti['kalman_rank']} < {d})")
        if not lti["hurwitz"]:
            eig = ", ".join(format_complex(*e) for e in lti["eigenvalues_forward_drift"])
            reasons.append(f"the forward drift -A is not Hurwitz (eigenvalues {eig}), so there is no "
                           "stationary noise law and the reverse starts from the exact forward terminal law p^f_T")
        if lti["controllable"] and not lti["gramian_invertible"]:
            reasons.append("the Gramian Sigma_T is numerically singular")
        if b["bounded"]:
            reasons.append("the LTI theorem is stated for Omega = R^d, not a bounded domain")
        if b["positive_measure_failures"]:
            reasons.append(_boundary_phrase(b) + " on a set of positive measure")
        if isinstance(dens["target"], str) and "Dirac" in dens["target"]:
            caveats.append("the theorem asks p_target in L^2; Dirac targets need a stop at T - eps")
        if reasons:
            status = "none"
            sentence = f"{NO_GUARANTEE[0].upper()}{NO_GUARANTEE[1:]}: " + "; ".join(reasons) + "."
        else:
            status = "applies"
            sentence = (f"The paper's {THM_LTI.removeprefix('the ')} applies: (A, B) is controllable and the "
                        "forward drift -A is Hurwitz, with stationary noise law N(0, Sigma_inf)"
                        + (f" ({caveats[0]})" if caveats else "") + ".")
    else:
        theorems = []
        status = "none"
        reasons.append("the system has a general drift, and the paper proves guarantees only for driftless "
                       "and LTI systems")
        if not ctrl["controllable"] and finite["ok"]:
            reasons.append(_not_controllable(ctrl["lie"], d).replace("the system is not controllable",
                                                                      "the system is not even accessible"))
        if b["positive_measure_failures"]:
            reasons.append(_boundary_phrase(b) + " on a set of positive measure")
        sentence = f"{NO_GUARANTEE[0].upper()}{NO_GUARANTEE[1:]}: " + "; ".join(reasons) + "."
    return {"status": status, "theorems": theorems, "reasons": reasons, "caveats": caveats,
            "sentence": sentence}


# ---------------------------------------------------------------- exit code
def check_failure(result: dict, strict: bool = False) -> str | None:
    """Why `check_exit_code` is 1, in one sentence with what to change; None when it is 0."""
    if check_exit_code(result, strict) == EXIT_OK:
        return None
    finite = result.get("finite", {"ok": True})
    if not finite["ok"]:
        return (_finite_phrase(finite) + ": restrict the domain to where the fields are defined (log and "
                "sqrt need a positive argument), or write fields that are defined on the whole domain")
    ctrl, b = result["controllability"], result["boundary"]
    if not ctrl["controllable"]:
        lti = result.get("lti")
        if lti is not None and not lti.get("controllable", True):
            return (f"(A, B) is not controllable (Kalman rank {lti['kalman_rank']} < {result['system']['d']}): "
                    "no feedback reaches every target; add an input that moves the missing directions")
        inside = _walls_inside(ctrl["lie"])
        return (_not_controllable(ctrl["lie"], result["system"]["d"])
                + (f": it drops only there, so move the walls inside, {inside}" if inside else
                   ": add an input field, or check the fields for a typo"))
    fails = b["positive_measure_failures"] if b["positive_measure_failures"] else b["failures"]
    kinds = {s["surface"]: s.get("kind", "face") for s in b["surfaces"]}
    walls = [f for f in fails if kinds.get(f, "face") == "face"]
    obstacles = [f for f in fails if kinds.get(f, "face") != "face"]
    parts = []
    if walls:
        insets = [s["inset"] for s in b["surfaces"] if s["surface"] in walls and s.get("inset")]
        inward = f"; the inputs do cross a parallel wall a little inside, so move it there, {_intervals(insets)}" \
            if insets else ""
        parts.append(f"the boundary is characteristic on {', '.join(walls)}: no input moves the state across "
                     f"{'it' if len(walls) == 1 else 'them'} there, so the forward noise cannot reflect off "
                     f"{'that wall' if len(walls) == 1 else 'those walls'}{inward}; where no wall is meant, make "
                     "the coordinate periodic or the domain unbounded (`domain: {unbounded: true}`)")
    if obstacles:
        moved = [x for x, row in zip(result["states"], _moved_states(result)) if row]
        parts.append(f"the boundary is characteristic on {', '.join(obstacles)}: no input moves the state "
                     f"across {'it' if len(obstacles) == 1 else 'them'} there (the inputs move "
                     f"{', '.join(moved) or 'no state'} directly), so the forward noise cannot reflect off "
                     f"{'that obstacle' if len(obstacles) == 1 else 'those obstacles'} and nothing keeps the "
                     "particles out; state an obstacle in coordinates an input moves, or leave it out")
    return "; and ".join(parts)


def _moved_states(result: dict) -> list[bool]:
    """Per state, whether some input field has a component there that is not identically 0."""
    fields = list(result["system"]["inputs"].values())
    return [any(str(g[i]) != "0" for g in fields) for i in range(result["system"]["d"])]


def check_exit_code(result: dict, strict: bool = False) -> int:
    """1 when the dynamics are not finite at some sample points, not controllable, or the boundary
    fails on positive measure; strict: any boundary failure."""
    if not result.get("finite", {"ok": True})["ok"]:
        return EXIT_CHECK_FAILED
    if not result["controllability"]["controllable"]:
        return EXIT_CHECK_FAILED
    b = result["boundary"]
    if b["positive_measure_failures"] or (strict and b["failures"]):
        return EXIT_CHECK_FAILED
    return EXIT_OK


def format_point(p: list[float]) -> str:
    """A point as "(x1, x2, ...)", 4 significant digits each."""
    return "(" + ", ".join(f"{v:.4g}" for v in p) + ")"
