"""Chow-Rashevsky: Lie brackets level by level and the rank of their span.

Brackets are built symbolically (sympy, no `simplify` on the way: entries are
only `expand`ed) over a Hall basis of the free Lie algebra, the standard
bracketing of Lyndon words, so no bracket is a sign flip or a Jacobi
combination of another. Their rank is evaluated numerically (numpy) at sample
points; once full rank holds at every sample, a basis of d brackets is chosen
and the zeros of its determinant are searched for (Newton), since random
points never land on the set where the rank drops.

Every sympy step runs under a `Symbolic` guard (a time limit per step and per
check, and any exception sympy raises). When a step fails the check takes the
numerical route instead and says so (`method: numerical` with the reasons):
a bracket sympy cannot build is evaluated by forward-mode automatic
differentiation (torch, float64) of the brackets below it, at the same seeded
points; a determinant sympy cannot factor is only searched for zeros by
Newton. The verdict does not depend on the route, only the equations shown do.
"""
from __future__ import annotations

import functools
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import sympy

from ...numerics.symbolic import lie_bracket
from ...numerics.system import CompiledSystem

__all__ = [
    "SYMBOLIC_SECONDS", "SYMBOLIC_TOTAL_SECONDS", "NUMERICAL_SECONDS", "SymbolicFailed", "Symbolic",
    "lyndon_words", "standard_factorization", "TorchField", "torch_field", "bracket_torch", "numpy_of",
    "point_rank", "newton_zeros", "newton", "tidy", "show", "zero_form", "lie_rank_analysis",
]

#: seconds one sympy step (a bracket, a determinant, a simplification) may take
SYMBOLIC_SECONDS = 5.0
#: seconds all sympy steps of one check may take together; then everything is numerical
SYMBOLIC_TOTAL_SECONDS = 20.0
#: seconds the numerical brackets of one check may take; then no deeper level is built
NUMERICAL_SECONDS = 15.0
#: `newton_zeros` retries, with steps relative to the residual, a start that ends below this
NEAR_ZERO = 1e-4
#: seconds the levels beyond the requested depth may take (`lie_rank_analysis`'s `extend`)
EXTEND_SECONDS = 10.0


# ------------------------------------------------------------------ the sympy guard
class SymbolicFailed(Exception):
    """A sympy step failed (raised, or ran out of time): take the numerical route."""


class _OutOfTime(BaseException):
    """Raised by the alarm inside sympy; a BaseException so sympy's `except Exception` lets it by."""


def _arm(seconds: float):
    """A SIGALRM in `seconds` that raises `_OutOfTime` (and again every 50 ms, in case sympy
    swallows one), on the main thread only; returns what `_disarm` needs, or None.

    Nothing is armed off the main thread, without SIGALRM, or when someone else's alarm is
    set: the step then has only the exception guard and the size limits.
    """
    if not (hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
            and signal.getitimer(signal.ITIMER_REAL)[0] == 0.0):
        return None
    state = {"on": True}

    def alarm(signum, frame):
        if state["on"]:
            signal.setitimer(signal.ITIMER_REAL, 0.05)
            raise _OutOfTime()

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, max(seconds, 1e-3))
    return state, previous


def _disarm(armed) -> None:
    """Idempotent: the handler goes quiet first, so a late alarm can no longer raise."""
    if armed is None:
        return
    state, previous = armed
    state["on"] = False
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    signal.signal(signal.SIGALRM, previous)


class Symbolic:
    """Runs sympy steps with a time limit; a failure raises `SymbolicFailed` with the reason.

    `Symbolic(per_step=0)` takes the numerical route everywhere (no sympy step runs). The
    callers record the reasons that changed their route; `attempt` keeps its own in `notes`.
    """

    def __init__(self, per_step: float | None = None, total: float | None = None):
        self.per_step = SYMBOLIC_SECONDS if per_step is None else float(per_step)
        self.left = SYMBOLIC_TOTAL_SECONDS if total is None else float(total)
        self.notes: list[str] = []  # failures of display-only steps (`attempt`)

    def __call__(self, step: str, fn: Callable, *args, **kwargs):
        limit = min(self.per_step, self.left)
        if limit <= 0:
            why = "symbolic route disabled" if self.per_step <= 0 else "the symbolic time budget is spent"
            raise SymbolicFailed(f"{step}: {why}")
        t0 = time.perf_counter()
        armed = None
        try:
            armed = _arm(limit)
            try:
                return fn(*args, **kwargs)
            finally:
                _disarm(armed)
        except _OutOfTime:
            _disarm(armed)  # again: the alarm may have interrupted the first one
            raise SymbolicFailed(f"{step}: sympy took longer than {limit:g} s") from None
        except Exception as exc:  # PolynomialError, NotImplementedError, RecursionError, ...
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            msg = msg if len(msg) <= 120 else msg[:117] + "..."
            raise SymbolicFailed(f"{step}: sympy raised {type(exc).__name__}"
                                 + (f" ({msg})" if msg else "")) from None
        finally:
            self.left -= time.perf_counter() - t0

    def attempt(self, step: str, fn: Callable, *args, default=None, **kwargs):
        """`self(step, fn, ...)`, or `default` when it fails (for display-only steps)."""
        try:
            return self(step, fn, *args, **kwargs)
        except SymbolicFailed as exc:
            self.notes.append(str(exc))
            return default


# ------------------------------------------------------------------ Hall basis
def lyndon_words(k: int, n: int) -> Iterator[tuple[int, ...]]:
    """All Lyndon words of length <= n over the alphabet 0..k-1 (Duval), by length then lex."""
    words: list[tuple[int, ...]] = []
    w = [-1]
    while w:
        w[-1] += 1
        words.append(tuple(w))
        m = len(w)
        while len(w) < n:
            w.append(w[len(w) - m])
        while w and w[-1] == k - 1:
            w.pop()
    return iter(sorted(words, key=lambda v: (len(v), v)))


def _is_lyndon(w: tuple[int, ...]) -> bool:
    return all(w < w[i:] for i in range(1, len(w)))


def standard_factorization(w: tuple[int, ...]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """w = u v with v the longest proper Lyndon suffix; the bracket of w is [b(u), b(v)]."""
    for i in range(1, len(w)):
        if _is_lyndon(w[i:]):
            return w[:i], w[i:]
    raise ValueError(f"{w} has length 1")


# ------------------------------------------------------------------ numerical brackets
TorchField = Callable[["object"], "object"]  # (N, d) float64 tensor -> (N, d)


def torch_field(system: CompiledSystem, field: sympy.Matrix) -> TorchField:
    """A field as a differentiable torch function (forward-mode AD goes through it)."""
    from ...numerics.system import lambdify_torch

    flat = [sympy.sympify(e).evalf() for e in field]
    fn = lambdify_torch([list(system.x)], flat)

    def f(X):
        import torch

        col = X[:, 0]
        out = []
        for v in fn(X.unbind(1)):
            if torch.is_tensor(v):
                v = v.real if v.is_complex() else v  # as numpy_fn: a complex constant's real part
                out.append(v if v.shape == col.shape else v.expand_as(col))
            else:  # constants as full columns: a Python number in a jvp costs a slow decomposition
                out.append(torch.full_like(col, complex(v).real))
        return torch.stack(out, dim=1)

    return f


@functools.cache
def _jvp():
    """torch.func.jvp, first called once here: that call scripts torch's jvp decompositions with
    the deprecated torch.jit.script, whose DeprecationWarning is torch's business, not the user's."""
    import torch
    from torch.func import jvp

    one = torch.ones(1, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        jvp(lambda t: t * t, (one,), (one,))
    return jvp


def bracket_torch(u: TorchField, v: TorchField) -> TorchField:
    """[u, v](x) = Dv(x) u(x) - Du(x) v(x) by two Jacobian-vector products (exact up to rounding)."""
    jvp = _jvp()

    def f(X):
        uX = u(X)
        vX, dv_u = jvp(v, (X,), (uX,))
        _, du_v = jvp(u, (X,), (vX,))
        return dv_u - du_v

    return f


def numpy_of(f: TorchField, d: int) -> Callable[[np.ndarray], np.ndarray]:
    """(N, d) numpy points -> (N, d, 1) values of a torch field, like `CompiledSystem.numpy_fn`."""
    def evaluate(pts: np.ndarray) -> np.ndarray:
        import torch

        pts = np.atleast_2d(np.asarray(pts, dtype=float))
        if pts.shape[0] == 0:
            return np.zeros((0, d, 1))
        out = f(torch.as_tensor(pts, dtype=torch.float64)).detach().cpu().numpy()
        return np.real(out).astype(float).reshape(pts.shape[0], d, 1)

    return evaluate


# ------------------------------------------------------------------ the check
@dataclass
class _Bracket:
    word: tuple[int, ...]
    name: str
    field: sympy.Matrix | None  # None: built numerically (no expression)
    fn: Callable[[np.ndarray], np.ndarray]
    tfn: TorchField | None = None  # the torch version, made when a numerical bracket needs it


def point_rank(vectors: np.ndarray, tol: float) -> np.ndarray:
    """Rank of the columns of (N, d, K) stacks, relative tolerance tol * max(1, s_max)."""
    if vectors.shape[2] == 0 or vectors.shape[0] == 0:
        return np.zeros(vectors.shape[0], dtype=int)
    v = np.nan_to_num(vectors, nan=0.0, posinf=0.0, neginf=0.0)
    try:
        s = np.linalg.svd(v, compute_uv=False)
    except np.linalg.LinAlgError:  # no convergence (wild magnitudes): rescale each stack and retry
        scale = np.maximum(np.abs(v).max(axis=(1, 2), keepdims=True), 1e-300)
        s = np.linalg.svd(v / scale, compute_uv=False) * scale[:, 0, :1]
    return (s > tol * np.maximum(1.0, s[:, :1])).sum(axis=1)


def _choose_basis(values: np.ndarray, d: int, tol: float) -> list[int]:
    """Greedy: walk the brackets in order, keep one when it raises the rank at most points."""
    chosen: list[int] = []
    current = np.zeros(values.shape[0], dtype=int)
    for k in range(values.shape[2]):
        trial = point_rank(values[:, :, chosen + [k]], tol)
        if np.mean(trial > current) >= 0.5:
            chosen.append(k)
            current = trial
            if len(chosen) == d:
                break
    return chosen


def newton_zeros(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
                 project: Callable[[np.ndarray], np.ndarray], tol: float,
                 iters: int = 40) -> np.ndarray:
    """Gauss-Newton on a residual f: (N, d) -> (N, r), minimum-norm steps, finite differences.

    Returns the points where max |f| < tol after the iterations (projected by `project`).
    A start that ends near a zero without reaching tol (|f| < NEAR_ZERO) is tried once more from
    its last iterate with difference steps relative to |f|: at a kink of f at its zero (a field
    with abs(x1) or sqrt(x1**2)), steps of 1e-7 straddle the zero and the iterate bounces about
    1e-7 from it, above tol.
    """
    x, ok = newton(f, x0, project, tol, iters)
    if x.shape[0] and not ok.all():
        idx = np.flatnonzero(~ok)
        r = np.abs(np.nan_to_num(f(x[idx]), nan=np.inf)).max(axis=1)
        idx = idx[r < NEAR_ZERO]
        if idx.size:
            x[idx], ok[idx] = newton(f, x[idx], project, tol, iters, relative_step=True)
    return x[ok]


def newton(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
           project: Callable[[np.ndarray], np.ndarray], tol: float,
           iters: int = 40, relative_step: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """`newton_zeros` keeping every point: the final iterates and where max |f| < tol.

    relative_step: difference steps of 1e-4 |f(x)| (at least 1e-13) instead of 1e-7 max(1, |x|),
    for a distance-like residual whose zero must be reached closer than 1e-7.
    """
    x = project(np.array(x0, dtype=float))
    if x.shape[0] == 0:
        return x, np.zeros(0, dtype=bool)
    n, d = x.shape
    for _ in range(iters):
        # f at x and at the 2d central-difference neighbours in one call (f is pointwise)
        if relative_step:
            r0 = np.abs(np.nan_to_num(f(x), nan=1.0, posinf=1.0, neginf=1.0)).max(axis=1, keepdims=True)
            h = np.broadcast_to(np.clip(1e-4 * r0, 1e-13, 1e-7), x.shape)
        else:
            h = 1e-7 * np.maximum(1.0, np.abs(x))
        batch = [x]
        for j in range(d):
            xp, xm = x.copy(), x.copy()
            xp[:, j] += h[:, j]
            xm[:, j] -= h[:, j]
            batch += [project(xp), project(xm)]
        vals = f(np.concatenate(batch))
        r = vals[:n]
        if np.all(np.abs(r).max(axis=1) < tol * 1e-3):
            break
        jac = np.empty((n, r.shape[1], d))
        for j in range(d):
            fp, fm = vals[(2 * j + 1) * n:(2 * j + 2) * n], vals[(2 * j + 2) * n:(2 * j + 3) * n]
            jac[:, :, j] = (fp - fm) / (2 * h[:, j:j + 1])
        jac = np.nan_to_num(jac, nan=0.0, posinf=0.0, neginf=0.0)  # a pole: no step from there
        try:
            pinv = np.linalg.pinv(jac, rcond=1e-12)
        except np.linalg.LinAlgError:
            break
        step = np.einsum("nij,nj->ni", pinv, np.nan_to_num(r, nan=0.0, posinf=0.0, neginf=0.0))
        # damp huge steps so a far-off start does not jump across the domain
        norm = np.linalg.norm(step, axis=1, keepdims=True)
        step = step * np.minimum(1.0, 1.0 / np.maximum(norm, 1e-300))
        x = project(x - step)
    r = f(x)
    ok = np.isfinite(r).all(axis=1) & (np.abs(r).max(axis=1) < tol)
    return x, ok


def tidy(expr: sympy.Expr) -> sympy.Expr:
    """Integral floats as integers, for display (3.0 -> 3)."""
    reps = {f: sympy.Integer(int(f)) for f in expr.atoms(sympy.Float)
            if f.is_finite and float(f) == int(f)}
    return expr.xreplace(reps) if reps else expr


class _FileNames(sympy.printing.str.StrPrinter):
    """sympy's string form with the function names a problem file uses (abs, not Abs)."""

    def _print_Abs(self, expr):
        return f"abs({self._print(expr.args[0])})"


_PRINTER = _FileNames({"full_prec": False})


def show(expr: sympy.Expr) -> str:
    return _PRINTER.doprint(tidy(expr))


def _display_field(v: sympy.Matrix | None, guard: Symbolic) -> list[str] | None:
    if v is None:
        return None  # a numerical bracket: no expression to show
    out = []
    for e in v:
        if sympy.count_ops(e) <= 60:
            e = guard.attempt("simplify a bracket for display", sympy.simplify, e, default=e)
        out.append(show(e))
    return out


def zero_form(expr: sympy.Expr) -> sympy.Expr:
    """f for abs(f) or f^k (k > 0), which vanish where f does (for the equation shown)."""
    while isinstance(expr, sympy.Abs) or (isinstance(expr, sympy.Pow) and expr.exp.is_positive):
        expr = expr.args[0]
    return expr


def _equation(factor: sympy.Expr) -> str:
    """`x1 = 0` for a factor linear in one symbol, else `factor = 0` (`zero_form` of it)."""
    factor = zero_form(factor)
    syms = sorted(factor.free_symbols, key=lambda s: s.name)
    if len(syms) == 1 and factor.is_polynomial(syms[0]) and sympy.degree(factor, syms[0]) == 1:
        sol = sympy.solve(factor, syms[0])
        if len(sol) == 1:
            return f"{syms[0]} = {show(sol[0])}"
    return f"{show(factor)} = 0"


def _symbolic_bracket(system: CompiledSystem, f: sympy.Matrix, g: sympy.Matrix):
    """The bracket and its numpy function (lambdify of a huge bracket is slow too: guarded)."""
    field = lie_bracket(f, g, system.x)
    zero = all(e == 0 for e in field)
    return field, (None if zero else system.numpy_fn(field))


def lie_rank_analysis(system: CompiledSystem, points: np.ndarray, depth: int, tol: float, *,
                      project: Callable[[np.ndarray], np.ndarray],
                      valid: Callable[[np.ndarray], np.ndarray],
                      with_drift: bool, guard: Symbolic | None = None, extend: int = 0) -> dict:
    """Brackets level by level up to `depth`; the rank at `points` and on the singular set.

    `guard` runs the sympy steps (default: a fresh `Symbolic()`); where one fails the bracket
    or the determinant is taken numerically and `method` is "numerical", `method_reasons` why.
    `extend`: a deeper level, up to this one, is built while the samples have full rank and
    only the singular set lacks it (g2 = (0, x1^2) in 2-D: depth 2 leaves the line x1 = 0,
    depth 3 covers it), for at most EXTEND_SECONDS.
    """
    guard = guard if guard is not None else Symbolic()
    d = system.d
    gens: list[tuple[str, sympy.Matrix]] = []
    if with_drift:
        gens.append(("g0", system.g0))
    gens += [(f"g{i + 1}", g) for i, g in enumerate(system.g)]
    top = max(depth, extend)
    words = [w for w in lyndon_words(len(gens), top)]

    brackets: dict[tuple[int, ...], _Bracket] = {}
    kept: list[_Bracket] = []  # non-vanishing, in order
    values = np.zeros((points.shape[0], d, 0))
    crit = np.zeros((0, d))  # zeros of the basis determinant inside the domain
    crit_values = np.zeros((0, d, 0))
    levels: list[dict] = []
    basis: list[int] = []
    det_factors: list[sympy.Expr] = []
    searched = False
    full_at_samples_depth = None
    full_everywhere_depth = None
    reasons: list[str] = []  # why the route left sympy
    symbolic_brackets = True  # once one bracket fails, the rest are numerical too
    numeric_time = 0.0
    numeric_brackets = 0
    depth_reached = 0
    stopped = None

    def tfn_of(b: _Bracket) -> TorchField:
        if b.tfn is None:
            b.tfn = torch_field(system, b.field)
        return b.tfn

    t_extend = None
    for level in range(1, top + 1):
        if level > depth:  # only where the samples span and the singular set does not (the break below)
            t_extend = t_extend or time.perf_counter()
            if time.perf_counter() - t_extend > EXTEND_SECONDS:
                stopped = (f"the levels beyond depth {depth} took over {EXTEND_SECONDS:g} s: "
                           f"stopped at depth {level - 1}")
                break
        new = 0
        for w in (w for w in words if len(w) == level):
            numeric = False
            if level == 1:
                name, field = gens[w[0]]
                if all(e == 0 for e in field):
                    continue
                fn = system.numpy_fn(field)
            else:
                u, v = standard_factorization(w)
                if u not in brackets or v not in brackets:
                    continue  # a factor vanished identically: so does this bracket
                bu, bv = brackets[u], brackets[v]
                name = f"[{bu.name}, {bv.name}]"
                field = None
                if symbolic_brackets and bu.field is not None and bv.field is not None:
                    try:
                        field, fn = guard(f"Lie bracket {name}", _symbolic_bracket, system, bu.field, bv.field)
                    except SymbolicFailed as exc:
                        symbolic_brackets = False
                        reasons.append(str(exc))
                    else:
                        if fn is None:
                            continue  # identically zero
                if field is None:
                    numeric = True
                    tf = bracket_torch(tfn_of(bu), tfn_of(bv))
                    fn = numpy_of(tf, d)
            t0 = time.perf_counter()
            try:
                vals = fn(points)
            except Exception as exc:  # numpy cannot evaluate sympy's expression: AD of the factors
                if level == 1 or numeric:
                    raise
                reasons.append(f"Lie bracket {name}: its expression does not evaluate in numpy "
                               f"({type(exc).__name__}), evaluated by automatic differentiation")
                numeric, field = True, None
                tf = bracket_torch(tfn_of(bu), tfn_of(bv))
                fn = numpy_of(tf, d)
                vals = fn(points)
            scale = max(1.0, float(np.abs(np.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)).max())
                        if numeric and values.size else 1.0)
            if np.all(np.abs(np.nan_to_num(vals)) < tol * 1e-3 * scale):
                if numeric:
                    numeric_time += time.perf_counter() - t0
                continue  # vanishes at every sample: identically zero (analytic fields)
            b = _Bracket(w, name, field, fn)
            if numeric:
                b.tfn = tf
                numeric_brackets += 1
            brackets[w] = b
            kept.append(b)
            values = np.concatenate([values, vals], axis=2)
            if crit.shape[0]:
                crit_values = np.concatenate([crit_values, fn(crit)], axis=2)
            if numeric:
                numeric_time += time.perf_counter() - t0
            new += 1
            if numeric_time > NUMERICAL_SECONDS:
                stopped = (f"the numerical brackets took over {NUMERICAL_SECONDS:g} s: stopped at depth "
                           f"{level} (of {depth}), after {name}")
                break
        depth_reached = level
        rank = point_rank(values, tol)
        full_samples = bool(rank.size and np.all(rank == d))
        if full_samples and full_at_samples_depth is None:
            full_at_samples_depth = level
        if full_samples and not searched:
            searched = True
            basis = _choose_basis(values, d, tol)
            crit, det_factors, det_reason = _singular_set(system, [kept[k] for k in basis], points, tol,
                                                          project=project, valid=valid, guard=guard)
            if det_reason:
                reasons.append(det_reason)
            crit_values = np.concatenate([b.fn(crit) for b in kept], axis=2) if crit.shape[0] \
                else np.zeros((0, d, len(kept)))
        crit_rank = point_rank(crit_values, tol) if crit.shape[0] else np.zeros(0, dtype=int)
        full_crit = bool(np.all(crit_rank == d))
        levels.append({"depth": level, "new_brackets": new, "brackets": len(kept),
                       "rank_min": int(rank.min()) if rank.size else 0,
                       "rank_max": int(rank.max()) if rank.size else 0,
                       "full_rank_fraction": float(np.mean(rank == d)) if rank.size else 0.0,
                       "singular_points": int(crit.shape[0]),
                       "singular_points_full_rank": int(np.sum(crit_rank == d))})
        if full_samples and full_crit:
            full_everywhere_depth = level
            break
        if stopped or (level >= depth and not (full_samples and crit.shape[0])):
            break

    # where does the rank drop, at the last level built?
    drop_points = np.zeros((0, d))
    rank = point_rank(values, tol)
    if not np.all(rank == d):
        drop_points = points[rank < d]
    if crit.shape[0]:
        crit_rank = point_rank(crit_values, tol)
        drop_points = np.concatenate([drop_points, crit[crit_rank < d]])
    drop_eqs = []
    if crit.shape[0] and drop_points.shape[0]:
        for f in det_factors:
            fv = guard.attempt("evaluate a determinant factor", lambda f=f: system.numpy_fn(f)(drop_points)[:, 0, 0])
            if fv is not None and np.mean(np.abs(fv) < 1e-6) > 0.5:
                drop_eqs.append(guard.attempt("solve a determinant factor", _equation, f,
                                              default=f"{show(f)} = 0"))
    show_brackets = [kept[k] for k in basis] if basis else kept[: d]
    achieving = [{"name": b.name, "depth": len(b.word), "field": _display_field(b.field, guard)}
                 for b in show_brackets]
    all_ranks = np.concatenate([rank, point_rank(crit_values, tol)]) if crit.shape[0] else rank
    final_rank = int(all_ranks.min()) if all_ranks.size else 0
    if stopped:
        reasons.append(stopped)
    return {
        "generators": [n for n, _ in gens],
        "max_depth": depth_reached if stopped else max(depth, depth_reached),
        "levels": levels,
        "full_rank_at_samples_depth": full_at_samples_depth,
        "full_rank_everywhere_depth": full_everywhere_depth,
        "rank": final_rank,
        "generic_rank": int(np.bincount(rank).argmax()) if rank.size else 0,
        "spanning_brackets": achieving,
        "rank_drop": {
            "found": bool(drop_points.shape[0]),
            "everywhere": bool(rank.size and np.bincount(rank).argmax() < d),
            "equations": drop_eqs,
            "points": _few(drop_points),
            "count": int(drop_points.shape[0]),
        },
        "singular_set_searched": searched,
        "brackets_built": len(kept),
        "method": "numerical" if reasons else "symbolic",
        "method_reasons": reasons,
        "numerical_brackets": numeric_brackets,
    }


def _few(points: np.ndarray, k: int = 5) -> list[list[float]]:
    if points.shape[0] == 0:
        return []
    _, first = np.unique(np.round(points, 6), axis=0, return_index=True)
    return [[float(v) if abs(v) > 1e-12 else 0.0 for v in points[i]] for i in np.sort(first)[:k]]


def _det_factors(mat: sympy.Matrix) -> list[sympy.Expr] | None:
    """The non-constant factors of det(mat), or None when it is a nonzero constant.

    A rational determinant (fields such as tan or 1/(1 + x^2)) vanishes where its numerator
    does, so the numerator is factored; `factor_list` raises on what is not a polynomial in
    some generators (fractional powers, Abs, ...), and the caller goes numerical.
    """
    sdet = mat.det(method="berkowitz")
    sdet = sympy.simplify(sdet) if sympy.count_ops(sdet) <= 200 else sympy.expand(sdet)
    if sdet.is_number:
        return None  # constant nonzero determinant: full rank everywhere
    try:
        return [f for f, _ in sympy.factor_list(sdet)[1] if not f.is_number] or [sdet]
    except sympy.PolynomialError:
        pass
    num, _ = sympy.fraction(sympy.together(sdet))
    num = sympy.expand(num)
    if num.is_number:
        return None  # det = c / den(x) with c != 0: never zero where the fields are defined
    return [f for f, _ in sympy.factor_list(num)[1] if not f.is_number] or [num]


def _singular_set(system: CompiledSystem, basis: list[_Bracket], points: np.ndarray, tol: float, *,
                  project, valid, guard: Symbolic) -> tuple[np.ndarray, list[sympy.Expr], str | None]:
    """Zeros, inside the domain, of det[basis] (found by Newton from the smallest |det| samples).

    Returns the zeros, the determinant's factors (for the equations shown; none on the numerical
    route) and the reason the route is numerical (None when sympy factored the determinant).
    """
    d = system.d
    if len(basis) < d:
        return np.zeros((0, d)), [], None
    fns = [b.fn for b in basis]

    def det(p: np.ndarray) -> np.ndarray:
        m = np.concatenate([f(p) for f in fns], axis=2)
        return np.linalg.det(np.nan_to_num(m, nan=0.0, posinf=0.0, neginf=0.0))[:, None]

    factors: list[sympy.Expr] = []
    reason = None
    if any(b.field is None for b in basis):
        reason = "determinant of the spanning brackets: some are numerical (zeros searched by Newton only)"
    else:
        mat = sympy.Matrix.hstack(*[b.field for b in basis])
        size = sum(sympy.count_ops(e) for e in mat)
        if size > 400:
            reason = (f"determinant of the spanning brackets: too large for sympy ({size} operations > 400; "
                      "zeros searched by Newton only)")
        else:
            try:
                got = guard("determinant of the spanning brackets", _det_factors, mat)
            except SymbolicFailed as exc:
                reason = f"{exc} (zeros searched by Newton only)"
            else:
                if got is None:
                    return np.zeros((0, d)), [], None
                factors = got
    vals = np.abs(det(points)[:, 0])
    order = np.argsort(vals)[: min(64, len(vals))]
    starts = points[order]
    zeros = newton_zeros(det, starts, project, tol=max(tol, 1e-10))
    zeros = zeros[valid(zeros)] if zeros.shape[0] else zeros
    if zeros.shape[0]:
        zeros = _polish(zeros, fns, project, valid, tol)
    return zeros, factors, reason


def _polish(zeros: np.ndarray, fns, project, valid, tol: float) -> np.ndarray:
    """Move zeros of det onto the set where the rank drops (smallest singular value < tol).

    |det| < tol is not rank < d where det vanishes to a higher order (x1^2 + x2^2 at the
    origin: |det| = 1e-11 three micrometres away, where both singular values are 3e-6), so
    Newton continues on the relative smallest singular value, a distance-like residual. A
    point it does not bring below tol stays as it was.
    """
    def smin(p: np.ndarray) -> np.ndarray:
        m = np.nan_to_num(np.concatenate([f(p) for f in fns], axis=2), nan=0.0, posinf=0.0, neginf=0.0)
        try:
            s = np.linalg.svd(m, compute_uv=False)
        except np.linalg.LinAlgError:
            return np.full((p.shape[0], 1), np.inf)
        return (s[:, -1] / np.maximum(1.0, s[:, 0]))[:, None]

    todo = smin(zeros)[:, 0] >= tol
    if not todo.any():
        return zeros
    moved, ok = newton(smin, zeros[todo], project, tol=tol, relative_step=True)
    ok &= valid(moved) if moved.shape[0] else ok
    out = zeros.copy()
    idx = np.flatnonzero(todo)[ok]
    out[idx] = moved[ok]
    return out
