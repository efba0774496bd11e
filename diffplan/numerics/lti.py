"""The closed-form forward law of an LTI system (docs/theory.md#lti-systems-in-closed-form).

Forward SDE dX = -A X dt + sqrt(2) B dW, X_0 ~ sum_k w_k N(m_k, S_k) (S_k = 0: a Dirac):

    p^f_t = sum_k w_k N(e^{-At} m_k, e^{-At} S_k e^{-A^T t} + Sigma_t),
    Sigma_t = 2 int_0^t e^{-As} B B^T e^{-A^T s} ds     (the factor 2 the paper's Gramian omits)

Sigma_t comes from one matrix exponential (Van Loan). `score` is exact (a
softmax over the components of the per-component Gaussian scores).

`log_prob` / `score` need, per time t, the components' means, precisions and
normalising constants: one matrix exponential, K inversions. Those pieces are
memoised by t (exact float key), and `precompute(times)` fills the memo for a
whole time grid with one batched matrix exponential, so a rollout that
evaluates the score thousands of times computes each time's pieces once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import scipy.linalg

if TYPE_CHECKING:
    import torch

__all__ = [
    "transitions", "transition", "gramian", "psd_sqrt", "SINGULAR_RCOND", "MEMO_SIZE", "LTIForwardLaw",
]


def transitions(A: np.ndarray, B: np.ndarray, times) -> tuple[np.ndarray, np.ndarray]:
    """(e^{-At} (n, d, d), Sigma_t (n, d, d)) for times (n,), by Van Loan in one batched call:
    expm([[A, 2BB^T], [0, -A^T]] t) = [[., C12], [0, C22]], e^{-At} = C22^T, Sigma_t = C22^T C12."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    d = A.shape[0]
    M = np.zeros((2 * d, 2 * d))
    M[:d, :d], M[:d, d:], M[d:, d:] = A, 2 * B @ B.T, -A.T
    t = np.asarray(times, dtype=float).reshape(-1)
    C = scipy.linalg.expm(M[None] * t[:, None, None])  # batched: the same result as one at a time
    Phi = C[:, d:, d:].transpose(0, 2, 1)
    S = Phi @ C[:, :d, d:]
    return Phi, (S + S.transpose(0, 2, 1)) / 2


def transition(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{-At}, Sigma_t) at one time t (see `transitions`)."""
    Phi, S = transitions(A, B, [t])
    return Phi[0], S[0]


def gramian(A: np.ndarray, B: np.ndarray, t: float) -> np.ndarray:
    """Sigma_t = 2 int_0^t e^{-As} B B^T e^{-A^T s} ds."""
    return transition(A, B, t)[1]


def psd_sqrt(c: np.ndarray) -> np.ndarray:
    """Symmetric square root of a PSD matrix (eigenvalues clipped at 0: zero for a Dirac)."""
    w, v = np.linalg.eigh((c + c.T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


# A component covariance whose smallest eigenvalue is below this fraction of its largest is
# singular (no density). Relative, so that the Dirac-target law just after t = 0 (Sigma_t of the
# paper's system has condition number ~12 / t^2: 1e9 at t = 1e-4) keeps its score, while an exact
# zero (t = 0, an uncontrollable direction: round-off ~1e-16 of the largest) does not.
SINGULAR_RCOND = 1e-13
# Entries the per-time memo holds before it is emptied (a rollout needs ~3 per step).
MEMO_SIZE = 200_000


@dataclass(frozen=True)
class _Pieces:
    """What log_prob / score need at one time: per component (K of them)."""

    logc0: np.ndarray  # (K,) log w_k - log det(C_k) / 2 - d log(2 pi) / 2
    means: np.ndarray  # (K, d)
    prec: np.ndarray  # (K, d, d) C_k^{-1}


class LTIForwardLaw:
    """p^f_t of an LTI forward SDE started from a Gaussian mixture."""

    def __init__(self, A, B, weights: Sequence[float], means, covs):
        self.A = np.atleast_2d(np.asarray(A, dtype=float))
        self.B = np.asarray(B, dtype=float).reshape(self.A.shape[0], -1)
        self.weights = np.asarray(weights, dtype=float) / np.sum(weights)
        self.means = np.asarray(means, dtype=float).reshape(len(self.weights), -1)
        self.covs = np.asarray(covs, dtype=float).reshape(len(self.weights), self.d, self.d)
        self._memo: dict[float, _Pieces | str] = {}  # t -> pieces, or why there is no density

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
               dtype: torch.dtype | None = None) -> torch.Tensor:
        """n draws of p^f_t (dtype: float64 unless given)."""
        import torch  # here, not at the top: `check` reads this module's gramian without torch

        dtype = torch.float64 if dtype is None else dtype
        w, m, c = self.components(t)
        k = torch.multinomial(torch.as_tensor(w), n, replacement=True, generator=generator) \
            if len(w) > 1 else torch.zeros(n, dtype=torch.long)
        z = torch.randn(n, self.d, generator=generator, dtype=torch.float64)
        roots = torch.as_tensor(np.stack([psd_sqrt(ci) for ci in c]))[k]
        x = torch.as_tensor(m)[k] + (roots @ z.unsqueeze(-1)).squeeze(-1)
        return x.to(dtype=dtype, device=device)

    # ---- per-time pieces, memoised --------------------------------------------------
    def precompute(self, times) -> None:
        """Compute the pieces of every time in `times` not yet memoised, in one batch."""
        ts = [t for t in dict.fromkeys(float(v) for v in np.asarray(times, dtype=float).reshape(-1))
              if t not in self._memo]
        if not ts:
            return
        if len(self._memo) + len(ts) > MEMO_SIZE:
            self._memo.clear()
        Phi, S = transitions(self.A, self.B, ts)  # (n, d, d)
        means = np.einsum("nij,kj->nki", Phi, self.means)
        covs = np.einsum("nij,kjl,nml->nkim", Phi, self.covs, Phi) + S[:, None]
        covs = (covs + covs.transpose(0, 1, 3, 2)) / 2  # (n, K, d, d)
        ev = np.linalg.eigvalsh(covs)  # (n, K, d) ascending
        singular = (ev[..., -1] <= 0) | (ev[..., 0] <= SINGULAR_RCOND * ev[..., -1])  # (n, K)
        logw = np.log(self.weights)
        half_log2pi = 0.5 * self.d * math.log(2 * math.pi)
        for i, t in enumerate(ts):
            if singular[i].any():
                self._memo[t] = (f"p^f_t has a singular covariance at t = {t:g} (t = 0 with a Dirac "
                                 "target, or an uncontrollable (A, B)): no density")
                continue
            c = covs[i]
            self._memo[t] = _Pieces(logc0=logw - 0.5 * np.linalg.slogdet(c)[1] - half_log2pi,
                                    means=means[i], prec=np.linalg.inv(c))

    def table(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The per-time pieces stacked over `times` (n,): (logc0 (n, K), means (n, K, d),
        prec (n, K, d, d)), the same numbers `score` uses; ValueError where there is no density."""
        ts = [float(t) for t in np.asarray(times, dtype=float).reshape(-1)]
        self.precompute(ts)
        pieces = [self._pieces(t) for t in ts]
        return (np.stack([p.logc0 for p in pieces]), np.stack([p.means for p in pieces]),
                np.stack([p.prec for p in pieces]))

    def _pieces(self, t: float) -> _Pieces:
        t = float(t)
        if t not in self._memo:
            self.precompute([t])
        p = self._memo[t]
        if isinstance(p, str):
            raise ValueError(p)
        return p

    def _parts(self, t: float, x: torch.Tensor):
        import torch

        p = self._pieces(t)
        kw = dict(dtype=x.dtype, device=x.device)
        prec = torch.as_tensor(p.prec, **kw)
        r = x.unsqueeze(1) - torch.as_tensor(p.means, **kw)
        pr = torch.einsum("kij,bkj->bki", prec, r)
        logc = torch.as_tensor(p.logc0, **kw) - 0.5 * (r * pr).sum(-1)
        return logc, pr

    def log_prob(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """log p^f_t(x) (B,), log-sum-exp over the components."""
        import torch

        return torch.logsumexp(self._parts(t, x)[0], 1)

    def score(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """grad log p^f_t(x) (B, d), exact."""
        import torch

        if x.device.type == "cpu" and not x.requires_grad:
            # numpy: on a small CPU batch torch's threaded kernels cost more than the arithmetic
            # (several ms per op on a loaded 2-core machine); the same formula, float64
            p = self._pieces(t)
            r = x.detach().numpy().astype(np.float64)[:, None, :] - p.means  # (B, K, d)
            pr = np.einsum("kij,bkj->bki", p.prec, r)
            logc = p.logc0 - 0.5 * (r * pr).sum(-1)
            w = np.exp(logc - logc.max(1, keepdims=True))
            w /= w.sum(1, keepdims=True)
            return torch.from_numpy(-(w[..., None] * pr).sum(1)).to(x.dtype)
        logc, pr = self._parts(t, x)
        return -(torch.softmax(logc, 1).unsqueeze(-1) * pr).sum(1)

    # ---- JSON ----------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {"A": self.A.tolist(), "B": self.B.tolist(), "weights": self.weights.tolist(),
                "means": self.means.tolist(), "covs": self.covs.tolist()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "LTIForwardLaw":
        return cls(d["A"], d["B"], d["weights"], d["means"], d["covs"])
