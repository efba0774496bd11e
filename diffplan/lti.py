"""The closed-form forward law of an LTI system (method.md, "LTI systems").

Forward SDE dX = -A X dt + sqrt(2) B dW, X_0 ~ sum_k w_k N(m_k, S_k) (S_k = 0: a Dirac):

    p^f_t = sum_k w_k N(e^{-At} m_k, e^{-At} S_k e^{-A^T t} + Sigma_t),
    Sigma_t = 2 int_0^t e^{-As} B B^T e^{-A^T s} ds     (the factor 2 the paper's Gramian omits)

Sigma_t comes from one matrix exponential (Van Loan). `score` is exact (a
softmax over the components of the per-component Gaussian scores).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import scipy.linalg
import torch


def transition(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{-At}, Sigma_t) by Van Loan: expm([[A, 2BB^T], [0, -A^T]] t) = [[., C12], [0, C22]],
    e^{-At} = C22^T and Sigma_t = C22^T C12."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    d = A.shape[0]
    M = np.zeros((2 * d, 2 * d))
    M[:d, :d], M[:d, d:], M[d:, d:] = A, 2 * B @ B.T, -A.T
    C = scipy.linalg.expm(M * t)
    Phi = C[d:, d:].T
    S = Phi @ C[:d, d:]
    return Phi, (S + S.T) / 2


def gramian(A: np.ndarray, B: np.ndarray, t: float) -> np.ndarray:
    """Sigma_t = 2 int_0^t e^{-As} B B^T e^{-A^T s} ds."""
    return transition(A, B, t)[1]


def psd_sqrt(c: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((c + c.T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


class LTIForwardLaw:
    """p^f_t of an LTI forward SDE started from a Gaussian mixture."""

    def __init__(self, A, B, weights: Sequence[float], means, covs):
        self.A = np.atleast_2d(np.asarray(A, dtype=float))
        self.B = np.asarray(B, dtype=float).reshape(self.A.shape[0], -1)
        self.weights = np.asarray(weights, dtype=float) / np.sum(weights)
        self.means = np.asarray(means, dtype=float).reshape(len(self.weights), -1)
        self.covs = np.asarray(covs, dtype=float).reshape(len(self.weights), self.d, self.d)

    @property
    def d(self) -> int:
        return self.A.shape[0]

    # ---- closed form -------------------------------------------------------------
    def sigma(self, t: float) -> np.ndarray:
        return gramian(self.A, self.B, t)

    def components(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights (K,), means (K, d), covs (K, d, d)) of p^f_t."""
        Phi, S = transition(self.A, self.B, t)
        means = self.means @ Phi.T
        covs = np.einsum("ij,kjl,ml->kim", Phi, self.covs, Phi) + S
        return self.weights, means, (covs + covs.transpose(0, 2, 1)) / 2

    def mean(self, t: float) -> np.ndarray:
        """Mean (d,) of p^f_t."""
        w, m, _ = self.components(t)
        return w @ m

    def cov(self, t: float) -> np.ndarray:
        """Covariance (d, d) of p^f_t (within- plus between-component)."""
        w, m, c = self.components(t)
        mu = w @ m
        r = m - mu
        return np.einsum("k,kij->ij", w, c) + np.einsum("k,ki,kj->ij", w, r, r)

    def sample(self, t: float, n: int, generator: torch.Generator, *, device="cpu",
               dtype=torch.float64) -> torch.Tensor:
        w, m, c = self.components(t)
        k = torch.multinomial(torch.as_tensor(w), n, replacement=True, generator=generator) \
            if len(w) > 1 else torch.zeros(n, dtype=torch.long)
        z = torch.randn(n, self.d, generator=generator, dtype=torch.float64)
        roots = torch.as_tensor(np.stack([psd_sqrt(ci) for ci in c]))[k]
        x = torch.as_tensor(m)[k] + (roots @ z.unsqueeze(-1)).squeeze(-1)
        return x.to(dtype=dtype, device=device)

    def _parts(self, t: float, x: torch.Tensor):
        w, m, c = self.components(t)
        ev = np.linalg.eigvalsh(c).min(1)
        if np.any(ev <= 1e-12 * max(1.0, float(np.abs(c).max()))):
            raise ValueError(f"p^f_t has a singular covariance at t = {t:g} (t = 0 with a Dirac target, "
                             "or an uncontrollable (A, B)): no density")
        kw = dict(dtype=x.dtype, device=x.device)
        prec = torch.as_tensor(np.linalg.inv(c), **kw)
        logdet = torch.as_tensor(np.linalg.slogdet(c)[1], **kw)
        r = x.unsqueeze(1) - torch.as_tensor(m, **kw)
        pr = torch.einsum("kij,bkj->bki", prec, r)
        logc = (torch.as_tensor(np.log(w), **kw) - 0.5 * (r * pr).sum(-1) - 0.5 * logdet
                - 0.5 * self.d * math.log(2 * math.pi))
        return logc, pr

    def log_prob(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """log p^f_t(x) (B,), log-sum-exp over the components."""
        return torch.logsumexp(self._parts(t, x)[0], 1)

    def score(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """grad log p^f_t(x) (B, d), exact."""
        logc, pr = self._parts(t, x)
        return -(torch.softmax(logc, 1).unsqueeze(-1) * pr).sum(1)

    # ---- JSON ----------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {"A": self.A.tolist(), "B": self.B.tolist(), "weights": self.weights.tolist(),
                "means": self.means.tolist(), "covs": self.covs.tolist()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "LTIForwardLaw":
        return cls(d["A"], d["B"], d["weights"], d["means"], d["covs"])
