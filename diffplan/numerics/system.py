"""The compiled control system: sympy expressions lambdified to batched torch.

    sys = compile_system(problem)
    sys.drift(x)      # (B, d)      g0(x)
    sys.inputs(x)     # (B, d, m)   G(x) = [g_1 ... g_m]
    sys.divergence(x) # (B, m)      div g_i
    sys.stratonovich_correction(x)  # (B, d)  sum_i (Dg_i) g_i

dtype and device follow `x`; constant entries are broadcast. The symbolic
pieces (`g0`, `g`, their Jacobians, divergences, the correction) are derived
once here and shared with `check`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Callable

import numpy as np
import sympy

from ..problem.model import Problem
from . import symbolic

__all__ = ["elementwise", "lambdify_torch", "CompiledSystem", "compile_system"]

# Elementwise stand-ins (undefined sympy functions, printed as plain calls) for what lambdify's
# Python printer writes as Python conditionals or operators, which fail on a tensor of more than
# one element: sign(e) -> `(0.0 if e == 0 else copysign(1, e))`, Piecewise -> `(a if c else b)`,
# And/Or/Not -> `and`/`or`/`not`. See `elementwise`.
_SIGN_NAME, _WHERE_NAME = "_elementwise_sign", "_elementwise_where"
_AND_NAME, _OR_NAME, _NOT_NAME = "_elementwise_and", "_elementwise_or", "_elementwise_not"
_SIGN, _WHERE = sympy.Function(_SIGN_NAME), sympy.Function(_WHERE_NAME)
_AND, _OR, _NOT = sympy.Function(_AND_NAME), sympy.Function(_OR_NAME), sympy.Function(_NOT_NAME)


def _elementwise_table(lib) -> dict[str, Any]:
    """The stand-ins' implementations in torch or numpy (sign is 0 at 0, like sympy's)."""
    from functools import reduce

    return {_SIGN_NAME: lib.sign, _WHERE_NAME: lib.where,
            _AND_NAME: lambda *a: reduce(lib.logical_and, a),
            _OR_NAME: lambda *a: reduce(lib.logical_or, a), _NOT_NAME: lib.logical_not}


# sympy function name (as printed by lambdify) -> torch implementation. The
# same names the expression whitelist accepts; nothing else can appear.
def _torch_namespace() -> dict[str, Any]:
    import torch

    return {
        "sin": torch.sin, "cos": torch.cos, "tan": torch.tan, "exp": torch.exp,
        "log": torch.log, "sqrt": torch.sqrt, "tanh": torch.tanh, "Abs": torch.abs,
        "sinh": torch.sinh, "cosh": torch.cosh, "atan": torch.atan, "asin": torch.asin,
        "acos": torch.acos, "atan2": torch.atan2, "sign": torch.sign,
        "Heaviside": lambda x: (x > 0).to(x.dtype), "pi": math.pi, "E": math.e,
        "Max": torch.maximum, "Min": torch.minimum, **_elementwise_table(torch),
    }


_NUMPY_NS = {"Abs": np.abs, "Heaviside": lambda x: (np.asarray(x) > 0).astype(float),
             "Max": np.maximum, "Min": np.minimum, **_elementwise_table(np)}


def _as_where(*pairs) -> sympy.Expr:
    """Piecewise((e1, c1), (e2, c2), ...) as where(c1, e1, where(c2, e2, ...)), NaN where no
    condition holds (both branches are evaluated; the one not taken is discarded)."""
    out = sympy.nan
    for e, c in reversed(pairs):
        if c == sympy.true:
            out = e
        else:
            c = c.replace(sympy.And, _AND).replace(sympy.Or, _OR).replace(sympy.Not, _NOT)
            out = _WHERE(c, e, out)
    return out


_CONDITIONAL = (sympy.sign, sympy.DiracDelta, sympy.Piecewise)


def elementwise(expr):
    """`expr` (an expression, or a nested list / Matrix of them) made safe to lambdify on batches.

    - sign(e): lambdify's Python printer writes it as `(0.0 if e == 0 else copysign(1, e))`, a
      Python conditional that bypasses the namespace and fails on a tensor of more than one
      element; it becomes a call of `_SIGN_NAME`, which both namespaces map to an elementwise
      sign (torch.sign / np.sign, 0 at 0 like sympy's sign). The divergence of a field with
      abs(...) holds sign(...).
    - Piecewise (which sympy.simplify makes of sign, e.g. Piecewise((0, Eq(x, 0)),
      (x*(0.5 + 1/Abs(x)), True))): the same problem; it becomes nested elementwise `where`s.
    - DiracDelta(e) and its derivatives (d/dx sign(x) = 2 DiracDelta(x)), which no namespace
      defines: 0, the derivative almost everywhere (the set where e = 0 has measure zero, and
      the delta has no pointwise value there anyway).

    Expressions with none of these are returned as they are (the same object), so their
    lambdified code, and everything computed from it, is unchanged.
    """
    if isinstance(expr, sympy.MatrixBase):
        return expr.applyfunc(elementwise) if expr.has(*_CONDITIONAL) else expr
    if isinstance(expr, (list, tuple)):
        return type(expr)(elementwise(e) for e in expr)
    if not isinstance(expr, sympy.Basic) or not expr.has(*_CONDITIONAL):
        return expr
    out = expr.replace(sympy.DiracDelta, lambda *args: sympy.S.Zero)
    return out.replace(sympy.sign, _SIGN).replace(sympy.Piecewise, _as_where)


def lambdify_torch(args, exprs, **kwargs) -> Callable:
    """sympy.lambdify of `exprs` (after `elementwise`) with the torch function table."""
    return sympy.lambdify(args, elementwise(exprs), modules=[_torch_namespace()], **kwargs)


def _lambdify_matrix(symbols, rows: list[list[sympy.Expr]]) -> Callable:
    """f(x: (B, d) tensor) -> (B, r, c) tensor for a nested list of expressions."""
    import torch

    n_rows, n_cols = len(rows), len(rows[0]) if rows else 0
    # evalf: constants such as sqrt(2) or log(2) would reach torch functions as Python numbers
    flat = [sympy.sympify(e).evalf() for row in rows for e in row]
    fn = lambdify_torch([list(symbols)], flat)

    def evaluate(x: "torch.Tensor") -> "torch.Tensor":
        if x.ndim != 2 or x.shape[1] != len(symbols):
            raise ValueError(f"expected states of shape (batch, {len(symbols)}), got {tuple(x.shape)}")
        batch = x.shape[0]
        values = fn(x.unbind(1)) if flat else []
        out = torch.empty(batch, n_rows * n_cols, dtype=x.dtype, device=x.device)
        for k, v in enumerate(values):
            out[:, k] = v  # python numbers and tensors both broadcast
        return out.reshape(batch, n_rows, n_cols)

    return evaluate


@dataclass(frozen=True, eq=False)
class CompiledSystem:
    """The dynamics xdot = g0(x) + G(x) u, compiled once from the problem's sympy expressions.

    Batched torch functions (`drift(x) -> (B, d)`, `inputs(x) -> (B, d, m)`, divergences, the
    Stratonovich correction) and the symbolic pieces `check` reads (`g0`, `g`, `x`);
    docs/theory.md#notation.
    """

    problem: Problem

    # ---- symbolic -----------------------------------------------------------
    @cached_property
    def x(self) -> tuple[sympy.Symbol, ...]:
        return self.problem.symbols()

    @property
    def d(self) -> int:
        return self.problem.d

    @property
    def m(self) -> int:
        return self.problem.m

    @cached_property
    def g0(self) -> sympy.Matrix:
        return symbolic.as_field(self.problem.dynamics.drift)

    @cached_property
    def g(self) -> tuple[sympy.Matrix, ...]:
        """The input vector fields g_1 ... g_m as column matrices."""
        return tuple(symbolic.as_field(f) for f in self.problem.dynamics.inputs)

    @cached_property
    def G(self) -> sympy.Matrix:
        return sympy.Matrix.hstack(*self.g) if self.g else sympy.zeros(self.d, 0)

    @cached_property
    def is_driftless(self) -> bool:
        return all(sympy.simplify(e) == 0 for e in self.g0)

    @property
    def is_lti(self) -> bool:
        return self.problem.dynamics.is_lti

    @cached_property
    def A(self) -> np.ndarray | None:
        A = self.problem.dynamics.A
        return None if A is None else np.array(A, dtype=float)

    @cached_property
    def B(self) -> np.ndarray | None:
        B = self.problem.dynamics.B
        return None if B is None else np.array(B, dtype=float)

    @cached_property
    def divergences(self) -> tuple[sympy.Expr, ...]:
        return tuple(symbolic.divergence(gi, self.x) for gi in self.g)

    @cached_property
    def correction(self) -> sympy.Matrix:
        """sum_i (Dg_i) g_i (Stratonovich -> Ito for the noise sqrt(2) sum_i g_i o dW_i)."""
        return symbolic.stratonovich_correction(self.g, self.x)

    # ---- batched torch ------------------------------------------------------
    @cached_property
    def _drift_fn(self):
        return _lambdify_matrix(self.x, [[e] for e in self.g0])

    @cached_property
    def _inputs_fn(self):
        return _lambdify_matrix(self.x, [[self.G[i, j] for j in range(self.m)] for i in range(self.d)])

    @cached_property
    def _div_fn(self):
        return _lambdify_matrix(self.x, [list(self.divergences)])

    @cached_property
    def _corr_fn(self):
        return _lambdify_matrix(self.x, [[e] for e in self.correction])

    def drift(self, x):
        """g0(x): (B, d)."""
        return self._drift_fn(x)[:, :, 0]

    def inputs(self, x):
        """G(x): (B, d, m)."""
        return self._inputs_fn(x)

    def divergence(self, x):
        """div g_i(x): (B, m)."""
        return self._div_fn(x)[:, 0, :]

    def stratonovich_correction(self, x):
        """sum_i (Dg_i) g_i (x): (B, d)."""
        return self._corr_fn(x)[:, :, 0]

    def velocity(self, x, u):
        """xdot = g0(x) + G(x) u for u of shape (B, m)."""
        return self.drift(x) + (self.inputs(x) @ u.unsqueeze(-1)).squeeze(-1)

    # ---- numpy (reference evaluation, check's sampling) ----------------------
    def numpy_fn(self, expr: sympy.Matrix | sympy.Expr) -> Callable[[np.ndarray], np.ndarray]:
        """Vectorised numpy evaluation of an expression (matrix) at points (N, d)."""
        mat = expr if isinstance(expr, sympy.MatrixBase) else sympy.Matrix([[expr]])
        fn = sympy.lambdify([list(self.x)], elementwise(mat.tolist()), modules=[_NUMPY_NS, "numpy"])

        def evaluate(pts: np.ndarray) -> np.ndarray:
            pts = np.atleast_2d(np.asarray(pts, dtype=float))
            cols = list(pts.T)
            vals = fn(cols)
            out = np.empty((pts.shape[0], mat.rows, mat.cols))
            for i, row in enumerate(vals):
                for j, v in enumerate(row):
                    out[:, i, j] = v
            return out

        return evaluate


def compile_system(problem: Problem) -> CompiledSystem:
    """The problem's dynamics as batched torch functions and the sympy pieces `check` needs.

    Args:
        problem: a loaded problem.

    Returns:
        Its `CompiledSystem` (`drift(x) -> (B, d)`, `inputs(x) -> (B, d, m)`, Lie brackets,
        divergences, the Stratonovich correction; docs/theory.md#notation).
    """
    return CompiledSystem(problem)
