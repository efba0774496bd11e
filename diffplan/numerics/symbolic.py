"""Symbolic vector-field calculus with sympy (derived once, at compile time).

A vector field is a sympy column `Matrix` (d x 1) in the state symbols.
"""
from __future__ import annotations

from collections.abc import Sequence

import sympy

__all__ = ["as_field", "jacobian", "divergence", "lie_bracket", "stratonovich_correction"]


def as_field(exprs: Sequence[sympy.Expr]) -> sympy.Matrix:
    return sympy.Matrix(list(exprs))


def jacobian(f: sympy.Matrix, x: Sequence[sympy.Symbol]) -> sympy.Matrix:
    """Df, the d x d matrix of partial derivatives d f_i / d x_j."""
    return f.jacobian(list(x))


def divergence(f: sympy.Matrix, x: Sequence[sympy.Symbol]) -> sympy.Expr:
    return sympy.simplify(sum(sympy.diff(f[i], xi) for i, xi in enumerate(x)))


def lie_bracket(f: sympy.Matrix, g: sympy.Matrix, x: Sequence[sympy.Symbol]) -> sympy.Matrix:
    """[f, g] = (Dg) f - (Df) g, entries expanded: cheap, and it cancels c*s - s*c (no simplify,
    which can take minutes on deep brackets; docs/theory.md#controllability)."""
    return (jacobian(g, x) * f - jacobian(f, x) * g).applyfunc(sympy.expand)


def stratonovich_correction(fields: Sequence[sympy.Matrix], x: Sequence[sympy.Symbol]) -> sympy.Matrix:
    """sum_i (Dg_i) g_i: the Ito drift that makes sqrt(2) sum_i g_i dW_i a Stratonovich noise.

    (The factor is 1, not 1/2, because the noise carries sqrt(2); docs/theory.md#system-algorithm-2.)
    """
    d = len(x)
    total = sympy.zeros(d, 1)
    for g in fields:
        total += jacobian(g, x) * g
    return sympy.simplify(total)
