"""LTI systems xdot = A x + B u: Kalman rank, the forward drift -A, the Gramian Sigma_T."""
from __future__ import annotations

import numpy as np
import scipy.linalg

from ...numerics.lti import gramian

__all__ = ["kalman_matrix", "matrix_rank", "is_hurwitz", "lti_analysis", "format_complex"]


def kalman_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """[B, AB, ..., A^{d-1} B]."""
    blocks, P = [], B
    for _ in range(A.shape[0]):
        blocks.append(P)
        P = A @ P
    return np.hstack(blocks)


def matrix_rank(M: np.ndarray, tol: float) -> int:
    s = np.linalg.svd(M, compute_uv=False)
    return int(np.sum(s > tol * max(1.0, s[0] if s.size else 0.0)))


def is_hurwitz(M: np.ndarray, tol: float = 1e-10) -> bool:
    """Every eigenvalue strictly in the open left half-plane (marginal ones are not)."""
    return bool(np.all(np.linalg.eigvals(M).real < -tol))


def lti_analysis(A: np.ndarray, B: np.ndarray, horizon: float, tol: float) -> dict:
    d = A.shape[0]
    rank = matrix_rank(kalman_matrix(A, B), tol)
    eig = np.linalg.eigvals(-A)
    eig = eig[np.lexsort((eig.imag, eig.real))]
    hurwitz = is_hurwitz(-A)
    S = gramian(A, B, horizon)
    w = np.linalg.eigvalsh(S)
    invertible = bool(w[0] > tol * max(1.0, w[-1]))
    out = {
        "kalman_rank": rank,
        "controllable": rank == d,
        "eigenvalues_forward_drift": [[float(e.real), float(e.imag)] for e in eig],
        "hurwitz": hurwitz,
        "horizon": float(horizon),
        "gramian_invertible": invertible,
        "gramian_condition": float(w[-1] / w[0]) if w[0] > 0 else None,  # None: singular
        "gramian_eigenvalues": [float(v) for v in w],
        "sigma_inf": None,
    }
    if hurwitz:
        # -A S - S A^T + 2 B B^T = 0: the stationary law N(0, Sigma_inf), the paper's p_inf
        S_inf = scipy.linalg.solve_continuous_lyapunov(-A, -2.0 * B @ B.T)
        out["sigma_inf"] = [[float(v) for v in row] for row in S_inf]
    return out


def format_complex(re: float, im: float) -> str:
    re = 0.0 if abs(re) < 1e-12 else re
    if abs(im) < 1e-12:
        return f"{re:.4g}"
    return f"{re:.4g}{'+' if im > 0 else '-'}{abs(im):.4g}i"
