"""The feedback law as a torch module of batched (t, x): what `diffplan export` traces.

    law = exportable_law(controller, problem)   # nn.Module: (t (B,), x (B, d)) -> u (B, m), float32

Each in-process `Controller` evaluates one time shared by the whole batch; the module here takes
one time per row and is built from the very same pieces (the network and its configuration, the
target-scale table, grad_c log p_n, the `ObstacleGuard`), so what the export writes is the law the
rollout applies (docs/export.md, docs/theory.md#exporting-the-law). The `gramian` law's time
dependence becomes a table over a fine grid in log(T - t), linearly interpolated: ONNX has no
matrix exponential or inverse.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ...errors import StageError
from ..train.controller import Controller
from ..train.gramian import GramianController
from ..train.handover import HandoverController
from ..train.kde_control import KDEController
from ..train.kl import PolicyNetController
from ..train.score import ScoreNetController

__all__ = ["GRAMIAN_TABLE_POINTS", "ScoreLaw", "PolicyLaw", "GramianTableLaw", "Float32Law", "GuardedLaw", "exportable_law"]

# Nodes of the gramian law's time table, uniform in log(T - t) over [eps, T]: the linear
# interpolation's relative error is about (9/8) h^2 for h the node spacing in log(T - t)
# (docs/theory.md#exporting-the-law), 2e-6 for lti_bistable's [5e-5, 5].
GRAMIAN_TABLE_POINTS = 8193


def _interval(grid: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(i (B,), w (B, 1)): s lies between grid[i - 1] and grid[i] at weight w from the left
    (clamped to the ends). A count of the nodes at or below s, not searchsorted: ONNX has no
    searchsorted, and this is the same index (torch.searchsorted(right=True))."""
    s = s.clamp(grid[0], grid[-1])
    i = (grid.unsqueeze(0) <= s.unsqueeze(1)).sum(1).clamp(1, grid.shape[0] - 1)
    g0, g1 = grid[i - 1], grid[i]
    return i, ((s - g0) / (g1 - g0).clamp_min(1e-300)).unsqueeze(-1)


class ScoreLaw(nn.Module):
    """Algorithm 2 (and `kl` warm-started from it): u = sigma(T - t) s_theta(T - t, x) - grad_c log p_n(x)."""

    def __init__(self, ctrl: ScoreNetController):
        super().__init__()
        self.net, self.horizon, self.noise_score = ctrl.net, ctrl.horizon, ctrl.noise_score
        self.register_buffer("scale_times", ctrl.scales.times.clone())
        self.register_buffer("log_scale", ctrl.scales.log_scale.clone())

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        tau = self.horizon - t.to(torch.float64)
        i, w = _interval(self.scale_times, tau)  # the log-linear table of score._ScaleTable
        sigma = torch.exp((1 - w) * self.log_scale[i - 1] + w * self.log_scale[i])
        u = self.net(tau.to(torch.float32), x).to(torch.float64) * sigma
        return u - self.noise_score(x.to(torch.float64)) if self.noise_score is not None else u


class PolicyLaw(nn.Module):
    """Algorithm 1: u = pi_theta(t, x)."""

    def __init__(self, ctrl: PolicyNetController):
        super().__init__()
        self.net = ctrl.net

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.net(t, x)


class GramianTableLaw(nn.Module):
    """LTI: u = B^T grad log p^f_{T-t}(x), p^f a Gaussian mixture whose pieces per time (log
    weight and normaliser, means, precisions) are tabulated at GRAMIAN_TABLE_POINTS values of
    tau = T - t, uniform in log tau over [tau_min, T], and interpolated linearly in log tau."""

    def __init__(self, ctrl: GramianController, tau_min: float, points: int = GRAMIAN_TABLE_POINTS):
        super().__init__()
        T = ctrl.horizon
        if not 0 < tau_min < T:
            raise StageError(f"export: the gramian law's table needs 0 < rollout.eps < horizon ({T:g}), "
                             f"got eps = {tau_min:g}; the score of a Dirac target does not exist at t = T")
        taus = np.exp(np.linspace(math.log(tau_min), math.log(T), points))
        taus[0], taus[-1] = tau_min, T  # the ends exactly
        logc0, means, prec = ctrl.law.table(taus)
        f64 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
        self.horizon = T
        self.table_info = {"points": int(points), "tau_min": float(tau_min), "tau_max": T,
                           "spacing": "uniform in log(T - t)", "interpolation": "linear"}
        self.register_buffer("log_tau", f64(np.log(taus)))
        self.register_buffer("logc0", f64(logc0))  # (n, K)
        self.register_buffer("means", f64(means))  # (n, K, d)
        self.register_buffer("prec", f64(prec))  # (n, K, d, d)
        self.register_buffer("B", ctrl.B.clone())

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        s = torch.log((self.horizon - t.to(torch.float64)).clamp_min(1e-300))
        i, w = _interval(self.log_tau, s)
        w3, w4 = w.unsqueeze(-1), w.unsqueeze(-1).unsqueeze(-1)
        logc0 = (1 - w) * self.logc0[i - 1] + w * self.logc0[i]  # (B, K)
        mu = (1 - w3) * self.means[i - 1] + w3 * self.means[i]  # (B, K, d)
        prec = (1 - w4) * self.prec[i - 1] + w4 * self.prec[i]  # (B, K, d, d)
        r = x.to(torch.float64).unsqueeze(1) - mu
        pr = (prec * r.unsqueeze(2)).sum(-1)  # (B, K, d): P_k (x - m_k)
        resp = torch.softmax(logc0 - 0.5 * (r * pr).sum(-1), 1)
        score = -(resp.unsqueeze(-1) * pr).sum(1)  # (B, d)
        return score @ self.B


class Float32Law(nn.Module):
    """The export contract's dtypes: float32 in, float32 out (the law computes in its own)."""

    def __init__(self, law: nn.Module):
        super().__init__()
        self.law = law

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.law(t, x).to(torch.float32)


class GuardedLaw(nn.Module):
    """u -> the `ObstacleGuard`'s correction of u (docs/theory.md#handover-and-obstacle-guard)."""

    def __init__(self, law: nn.Module, guard):
        super().__init__()
        self.law, self.guard = law, guard

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.guard(x, self.law(t, x).to(torch.float64))


# why a law has no exported form yet, by its controller class
_REFUSED = {
    HandoverController: "the handover blend (rollout.handover > 0) evaluates a KDE of the forward snapshots "
                        "at every call and is not exportable yet: export with --set rollout.handover=0",
    KDEController: "the kde law evaluates a KDE of the forward snapshots at every call and is not exportable "
                   "yet: train a network (train.algorithm=score or kl) and export that",
}


def exportable_law(ctrl: Controller, problem) -> nn.Module:
    """The module of batched (t, x) for an in-process controller, guard included.

    Args:
        ctrl: the law `load_controller` gives.
        problem: its problem (rollout.eps bounds the gramian table).

    Returns:
        An `nn.Module` in eval mode: forward(t (B,) float32, x (B, d) float32) -> u (B, m) float32.

    Raises:
        StageError: the law has no exported form (the handover blend, `kde`).
    """
    builders = {ScoreNetController: ScoreLaw, PolicyNetController: PolicyLaw,
                GramianController: lambda c: GramianTableLaw(c, float(problem.rollout.eps))}
    build = builders.get(type(ctrl))
    if build is None:
        why = _REFUSED.get(type(ctrl), f"the {ctrl.algorithm or type(ctrl).__name__} law has no exported form")
        raise StageError(f"export: {why}")
    law = build(ctrl)
    if ctrl.guard is not None:
        law = GuardedLaw(law, ctrl.guard)
    return Float32Law(law).eval()
