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

from . import symbolic
from .problem import Problem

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
        "Max": torch.maximum, "Min": torch.minimum,
    }


_NUMPY_NS = {"Abs": np.abs, "Heaviside": lambda x: (np.asarray(x) > 0).astype(float),
             "Max": np.maximum, "Min": np.minimum}


def _lambdify_matrix(symbols, rows: list[list[sympy.Expr]]) -> Callable:
    """f(x: (B, d) tensor) -> (B, r, c) tensor for a nested list of expressions."""
    import torch

    n_rows, n_cols = len(rows), len(rows[0]) if rows else 0
    # evalf: constants such as sqrt(2) or log(2) would reach torch functions as Python numbers
    flat = [sympy.sympify(e).evalf() for row in rows for e in row]
    fn = sympy.lambdify([list(symbols)], flat, modules=[_torch_namespace()])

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
    def jacobians(self) -> tuple[sympy.Matrix, ...]:
        """Dg_i for each input field."""
        return tuple(symbolic.jacobian(gi, self.x) for gi in self.g)

    @cached_property
    def divergences(self) -> tuple[sympy.Expr, ...]:
        return tuple(symbolic.divergence(gi, self.x) for gi in self.g)

    @cached_property
    def correction(self) -> sympy.Matrix:
        """sum_i (Dg_i) g_i (Stratonovich -> Ito for the noise sqrt(2) sum_i g_i o dW_i)."""
        return symbolic.stratonovich_correction(self.g, self.x)

    def lie_bracket(self, f: sympy.Matrix, g: sympy.Matrix) -> sympy.Matrix:
        return symbolic.lie_bracket(f, g, self.x)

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
        fn = sympy.lambdify([list(self.x)], mat.tolist(), modules=[_NUMPY_NS, "numpy"])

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
    return CompiledSystem(problem)
