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

Precision: far from its kernels a log-kernel is a difference of large numbers, and a float32
log phat there is good to ~3e-4 (measured on the shipped obstacle unicycle), which moves w by
as much and u by that times |u_kde - u_learned|. So log phat is summed in float32 at every
particle only to screen them: where log C + log p_n - log phat is below -SCREEN, w = 0 for
certain, and the learned law is kept; at the others (those with w > 0 and a thin band beyond),
log phat and the KDE field come from one float64 pass over each snapshot's kernels, and w from
that. The blend then moves with the batch BLAS sees by float64 round-off alone
(docs/export.md#parity), and the float32 sums at every particle cost what they did.
"""
from __future__ import annotations

import math

import torch

from .controller import Controller
from .kde_control import KDEController

__all__ = ["SCREEN", "HandoverController"]

# The float32 screen's margin, in log-density units: a float32 log phat was within 3e-4 of the
# float64 one wherever w is near 0 (shipped obstacle unicycle, every snapshot), so a particle
# below -SCREEN in float32 is below 0 in float64, and w = 0 there. Its size sets only how many
# particles take the float64 pass, not the law
SCREEN = 0.1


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

    def _blend(self, t: float, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rows (R,) where w may be above 0, w (R,) there, the KDE field there (R, m)): the float32
        screen at every row, then float64 log phat and field at the rows it keeps."""
        ln = self.noise.log_prob(x.to(torch.float64))
        xk = x.to(device=self.kde.device, dtype=torch.float32)
        # the log density linear in tau between the two snapshots around it, like the KDE field:
        # w is then continuous in t (a jump at a snapshot switch is a jump in the field, which an
        # rk4 step and the obstacle guard both assume away)
        lp32 = self.kde.in_time(t, lambda k: self.kde._kde(k).log_prob(xk).double()).to(x.device)
        # outside p_n's support (ln = -inf) nothing is handed over
        rows = (torch.isfinite(ln) & (ln + self.log_level - lp32 > -SCREEN)).nonzero()[:, 0]
        if len(rows) == 0:
            none = torch.zeros(0, dtype=torch.float64, device=x.device)
            return rows, none, none.reshape(0, self.kde.system.m)
        u_kde, lp = self.kde.precise(t, x[rows])
        return rows, (ln[rows] + self.log_level - lp).clamp(0.0, 1.0), u_kde

    def weight(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """w(t, x) in [0, 1]: (B,) float64."""
        rows, w, _ = self._blend(t, x)
        return torch.zeros(len(x), dtype=torch.float64, device=x.device).index_put((rows,), w)

    def evaluate(self, t, x):
        u = self.inner.evaluate(t, x)
        rows, w, u_kde = self._blend(t, x)
        self.weight_sum += float(w.sum())
        self.evaluations += len(x)
        if len(rows) == 0:
            return u
        ws = w.unsqueeze(1).to(u.dtype)
        u = u.clone()
        u[rows] = torch.where(ws > 0, (1 - ws) * u[rows] + ws * u_kde.to(u.dtype), u[rows])
        return u

    @property
    def share(self) -> float | None:
        """The mean of w over every particle evaluation so far (None before any)."""
        return self.weight_sum / self.evaluations if self.evaluations else None
