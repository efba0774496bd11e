"""`rollout.handover`: a learned law that hands over to the KDE field where the forward
density is low.

    pi(t, x) = (1 - w) pi_learned(t, x) + w pi_kde(t, x),
    w = clamp(log C + log p_n(x) - log phat_tau(x), 0, 1),

log phat_tau the log KDE density of the forward snapshots, linear in tau = T - t between the
two snapshots around it (so w is continuous in t), p_n the noise density, C the option's
value: w = 0 where the forward marginal holds at least C times the noise density, w = 1 where
it holds less than C / e of it, linear in the log density between. pi_kde is the
`kde` controller (Algorithm 2's field evaluated from the particles, no network), at the
bandwidth `train.bandwidth` times `rollout.handover_bandwidth_scale`.

Why: a network fitted to KDE-score targets is accurate where the targets are dense and weak
where the forward particles rarely go (behind an obstacle, far from the target at small
forward times): the particles the rollout starts there drift too slowly and end far from the
target. The KDE field there is the mixture of kernels around the nearest forward particles,
which points the way they came. Where the forward density is high the network is kept: it is
smoother than the KDE field and free of its bandwidth bias.

The KDE field is evaluated only at the particles with w > 0; the density, at all of them,
once per evaluation and snapshot (a kernel sum over the snapshot's particles).
"""
from __future__ import annotations

import math

import torch

from .controller import Controller
from .kde_control import KDEController

__all__ = ["HandoverController"]


class HandoverController(Controller):
    """(1 - w) inner + w kde, w from the forward KDE density at T - t against C p_n."""

    def __init__(self, inner: Controller, kde: KDEController, noise, level: float):
        if not level > 0:
            raise ValueError("the handover level must be positive")
        self.inner, self.kde, self.noise = inner, kde, noise
        self.log_level = math.log(float(level))
        self.algorithm = inner.algorithm
        self.weight_sum = 0.0  # sum of w over the particles of every evaluation
        self.evaluations = 0  # particle evaluations counted in weight_sum

    def weight(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """w(t, x) in [0, 1]: (B,) float64."""
        xd = x.to(torch.float64)
        xk = x.to(device=self.kde.device, dtype=torch.float32)
        # the log density linear in tau between the two snapshots around it, like the KDE field:
        # w is then continuous in t (a jump at a snapshot switch is a jump in the field, which an
        # rk4 step and the obstacle guard both assume away)
        lp = self.kde.in_time(t, lambda k: self.kde._kde(k).log_prob(xk).double()).to(x.device)
        ln = self.noise.log_prob(xd)
        w = (ln + self.log_level - lp).clamp(0.0, 1.0)
        # outside p_n's support (ln = -inf) nothing is handed over
        return torch.where(torch.isfinite(ln), w, torch.zeros_like(w))

    def evaluate(self, t, x):
        u = self.inner.evaluate(t, x)
        w = self.weight(t, x)
        self.weight_sum += float(w.sum())
        self.evaluations += int(w.numel())
        sel = (w > 0).nonzero()[:, 0]
        if len(sel) == 0:
            return u
        ws = w[sel].unsqueeze(1).to(u.dtype)
        u = u.clone()
        u[sel] = (1 - ws) * u[sel] + ws * self.kde.evaluate(t, x[sel]).to(u.dtype)
        return u

    @property
    def share(self) -> float | None:
        """The mean of w over every particle evaluation so far (None before any)."""
        return self.weight_sum / self.evaluations if self.evaluations else None
