"""Chow-Rashevsky: Lie brackets level by level and the rank of their span.

Brackets are built symbolically (sympy, no `simplify` on the way: entries are
only `expand`ed) over a Hall basis of the free Lie algebra, the standard
bracketing of Lyndon words, so no bracket is a sign flip or a Jacobi
combination of another. Their rank is evaluated numerically (numpy) at sample
points; once full rank holds at every sample, a basis of d brackets is chosen
and the zeros of its determinant are searched for (Newton), since random
points never land on the set where the rank drops.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import sympy

from .system import CompiledSystem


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


def lie_bracket(f: sympy.Matrix, g: sympy.Matrix, x: Sequence[sympy.Symbol]) -> sympy.Matrix:
    """[f, g] = (Dg) f - (Df) g, entries expanded (cheap; cancels c*s - s*c)."""
    v = g.jacobian(list(x)) * f - f.jacobian(list(x)) * g
    return v.applyfunc(sympy.expand)


# ------------------------------------------------------------------ the check
@dataclass
class _Bracket:
    word: tuple[int, ...]
    name: str
    field: sympy.Matrix
    fn: Callable[[np.ndarray], np.ndarray]


def point_rank(vectors: np.ndarray, tol: float) -> np.ndarray:
    """Rank of the columns of (N, d, K) stacks, relative tolerance tol * max(1, s_max)."""
    if vectors.shape[2] == 0:
        return np.zeros(vectors.shape[0], dtype=int)
    v = np.nan_to_num(vectors, nan=0.0, posinf=0.0, neginf=0.0)
    s = np.linalg.svd(v, compute_uv=False)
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
    """
    x = project(np.array(x0, dtype=float))
    if x.shape[0] == 0:
        return x
    d = x.shape[1]
    for _ in range(iters):
        r = f(x)
        if np.all(np.abs(r).max(axis=1) < tol * 1e-3):
            break
        h = 1e-7 * np.maximum(1.0, np.abs(x))
        jac = np.empty((x.shape[0], r.shape[1], d))
        for j in range(d):
            xp, xm = x.copy(), x.copy()
            xp[:, j] += h[:, j]
            xm[:, j] -= h[:, j]
            jac[:, :, j] = (f(project(xp)) - f(project(xm))) / (2 * h[:, j:j + 1])
        jac = np.nan_to_num(jac)
        step = np.einsum("nij,nj->ni", np.linalg.pinv(jac, rcond=1e-12), np.nan_to_num(r))
        # damp huge steps so a far-off start does not jump across the domain
        norm = np.linalg.norm(step, axis=1, keepdims=True)
        step = step * np.minimum(1.0, 1.0 / np.maximum(norm, 1e-300))
        x = project(x - step)
    r = f(x)
    ok = np.isfinite(r).all(axis=1) & (np.abs(r).max(axis=1) < tol)
    return x[ok]


def tidy(expr: sympy.Expr) -> sympy.Expr:
    """Integral floats as integers, for display (3.0 -> 3)."""
    reps = {f: sympy.Integer(int(f)) for f in expr.atoms(sympy.Float) if float(f) == int(f)}
    return expr.xreplace(reps) if reps else expr


def show(expr: sympy.Expr) -> str:
    return sympy.sstr(tidy(expr), full_prec=False)


def _display_field(v: sympy.Matrix) -> list[str]:
    out = []
    for e in v:
        if sympy.count_ops(e) <= 60:
            e = sympy.simplify(e)
        out.append(show(e))
    return out


def _equation(factor: sympy.Expr) -> str:
    """`x1 = 0` for a factor linear in one symbol, else `factor = 0`."""
    syms = sorted(factor.free_symbols, key=lambda s: s.name)
    if len(syms) == 1 and factor.is_polynomial(syms[0]) and sympy.degree(factor, syms[0]) == 1:
        sol = sympy.solve(factor, syms[0])
        if len(sol) == 1:
            return f"{syms[0]} = {show(sol[0])}"
    return f"{show(factor)} = 0"


def lie_rank_analysis(system: CompiledSystem, points: np.ndarray, depth: int, tol: float, *,
                      project: Callable[[np.ndarray], np.ndarray],
                      valid: Callable[[np.ndarray], np.ndarray],
                      with_drift: bool) -> dict:
    """Brackets level by level up to `depth`; the rank at `points` and on the singular set."""
    d, x = system.d, system.x
    gens: list[tuple[str, sympy.Matrix]] = []
    if with_drift:
        gens.append(("g0", system.g0))
    gens += [(f"g{i + 1}", g) for i, g in enumerate(system.g)]
    words = [w for w in lyndon_words(len(gens), depth)]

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

    for level in range(1, depth + 1):
        new = 0
        for w in (w for w in words if len(w) == level):
            if level == 1:
                name, field = gens[w[0]]
            else:
                u, v = standard_factorization(w)
                if u not in brackets or v not in brackets:
                    continue  # a factor vanished identically: so does this bracket
                field = lie_bracket(brackets[u].field, brackets[v].field, x)
                name = f"[{brackets[u].name}, {brackets[v].name}]"
            if all(e == 0 for e in field):
                continue
            fn = system.numpy_fn(field)
            vals = fn(points)
            if np.all(np.abs(np.nan_to_num(vals)) < tol * 1e-3):
                continue  # vanishes at every sample: identically zero (analytic fields)
            b = _Bracket(w, name, field, fn)
            brackets[w] = b
            kept.append(b)
            values = np.concatenate([values, vals], axis=2)
            if crit.shape[0]:
                crit_values = np.concatenate([crit_values, fn(crit)], axis=2)
            new += 1
        rank = point_rank(values, tol)
        full_samples = bool(np.all(rank == d))
        if full_samples and full_at_samples_depth is None:
            full_at_samples_depth = level
        if full_samples and not searched:
            searched = True
            basis = _choose_basis(values, d, tol)
            crit, det_factors = _singular_set(system, [kept[k] for k in basis], points, tol,
                                              project=project, valid=valid)
            crit_values = np.concatenate([b.fn(crit) for b in kept], axis=2) if crit.shape[0] \
                else np.zeros((0, d, len(kept)))
        crit_rank = point_rank(crit_values, tol) if crit.shape[0] else np.zeros(0, dtype=int)
        full_crit = bool(np.all(crit_rank == d))
        levels.append({"depth": level, "new_brackets": new, "brackets": len(kept),
                       "rank_min": int(rank.min()), "rank_max": int(rank.max()),
                       "full_rank_fraction": float(np.mean(rank == d)),
                       "singular_points": int(crit.shape[0]),
                       "singular_points_full_rank": int(np.sum(crit_rank == d))})
        if full_samples and full_crit:
            full_everywhere_depth = level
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
            fv = system.numpy_fn(f)(drop_points)[:, 0, 0]
            if np.mean(np.abs(fv) < 1e-6) > 0.5:
                drop_eqs.append(_equation(f))
    if basis:
        achieving = [{"name": kept[k].name, "depth": len(kept[k].word), "field": _display_field(kept[k].field)}
                     for k in basis]
    else:
        achieving = [{"name": b.name, "depth": len(b.word), "field": _display_field(b.field)}
                     for b in kept[: d]]
    all_ranks = np.concatenate([rank, point_rank(crit_values, tol)]) if crit.shape[0] else rank
    final_rank = int(all_ranks.min()) if all_ranks.size else 0
    return {
        "generators": [n for n, _ in gens],
        "max_depth": depth,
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
    }


def _few(points: np.ndarray, k: int = 5) -> list[list[float]]:
    if points.shape[0] == 0:
        return []
    _, first = np.unique(np.round(points, 6), axis=0, return_index=True)
    return [[float(v) if abs(v) > 1e-12 else 0.0 for v in points[i]] for i in np.sort(first)[:k]]


def _singular_set(system: CompiledSystem, basis: list[_Bracket], points: np.ndarray, tol: float, *,
                  project, valid) -> tuple[np.ndarray, list[sympy.Expr]]:
    """Zeros, inside the domain, of det[basis] (found by Newton from the smallest |det| samples)."""
    d = system.d
    if len(basis) < d:
        return np.zeros((0, d)), []
    fns = [b.fn for b in basis]

    def det(p: np.ndarray) -> np.ndarray:
        return np.linalg.det(np.concatenate([f(p) for f in fns], axis=2))[:, None]

    mat = sympy.Matrix.hstack(*[b.field for b in basis])
    factors: list[sympy.Expr] = []
    if sum(sympy.count_ops(e) for e in mat) <= 400:
        sdet = mat.det(method="berkowitz")
        sdet = sympy.simplify(sdet) if sympy.count_ops(sdet) <= 200 else sympy.expand(sdet)
        if sdet.is_number:
            return np.zeros((0, d)), []  # constant nonzero determinant: full rank everywhere
        factors = [f for f, _ in sympy.factor_list(sdet)[1] if not f.is_number] or [sdet]
    vals = np.abs(det(points)[:, 0])
    order = np.argsort(vals)[: min(64, len(vals))]
    starts = points[order]
    zeros = newton_zeros(det, starts, project, tol=max(tol, 1e-10))
    zeros = zeros[valid(zeros)] if zeros.shape[0] else zeros
    return zeros, factors
