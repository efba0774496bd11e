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
(docs/export.md#parity).

The screen's cost: it sums every kernel of two snapshots at every particle and field
evaluation, most of a handover rollout's time. A sum over part of the kernels, divided by all
of their number, is a lower bound on phat, so where that partial sum already clears a row
(log C + log p_n - bound <= -SCREEN) the rest of its kernels cannot bring it back. The screen
therefore adds the kernels in tiers (1/16 of them, strided over the snapshot, then up to 1/8,
1/4, 1/2 and all) and drops the rows each tier clears; the rows left after all of them are the
rows a one-pass screen keeps, up to float32 round-off at the margin, where w = 0 either way
(docs/theory.md#handover-and-obstacle-guard). The law is the same; on the shipped obstacle
unicycle the screen sums 4.25 times fewer kernel terms (`benchmarks/handover_screen.py`).
"""
from __future__ import annotations

import math

import torch

from ...numerics.kde import GaussianKDE
from .controller import Controller
from .kde_control import KDEController

__all__ = ["SCREEN", "HandoverController", "tier_order"]

# The float32 screen's margin, in log-density units: a float32 log phat was within 3e-4 of the
# float64 one wherever w is near 0 (shipped obstacle unicycle, every snapshot), so a particle
# below -SCREEN in float32 is below 0 in float64, and w = 0 there. Its size sets only how many
# particles take the float64 pass, not the law
SCREEN = 0.1


def tier_order(n: int) -> tuple[torch.Tensor, tuple[int, ...]]:
    """(an order of n kernels, the tiers' ends in it): every 16th, then every 8th, 4th, 2nd and
    the rest, so each tier's kernels are spread over the whole snapshot (a snapshot stored in
    groups, one Dirac's particles after another's, is sampled evenly by every tier). Fewer than
    32 kernels are one tier: a tier of one kernel would be no KDE."""
    ar = torch.arange(n)
    if n < 32:
        return ar, (n,)
    parts = [ar[0::16], ar[8::16], ar[4::8], ar[2::4], ar[1::2]]
    ends = tuple(int(e) for e in torch.cumsum(torch.tensor([len(p) for p in parts]), 0))
    return torch.cat(parts), ends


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
        self.tiered = True  # False: the one-pass screen (the benchmark's baseline)
        self.kernel_terms = 0  # kernel terms the float32 screen summed
        self._tiers: dict[int, list[tuple[GaussianKDE, float]]] = {}

    def _tier_kdes(self, k: int) -> list[tuple[GaussianKDE, float]]:
        """Snapshot k's kernels in tiers (`tier_order`): each tier's KDE with the full one's kernel,
        and log(its count / the snapshot's count)."""
        if k not in self._tiers:
            full = self.kde._kde(k)
            order, ends = tier_order(full.n)
            order = order.to(full.points.device)
            self._tiers[k] = [(full, 0.0) if (a, b) == (0, full.n) else
                              (GaussianKDE(full.points[order[a:b]], kernel_of=full, memory_mb=full.memory_mb),
                               math.log((b - a) / full.n)) for a, b in zip((0, *ends[:-1]), ends)]
        return self._tiers[k]

    def _screen(self, t: float, x: torch.Tensor, bar: torch.Tensor) -> torch.Tensor:
        """The rows where log phat_{T-t}(x) < bar may hold (bar (B,) float64, -inf: none): the
        float32 lower bounds of phat from the tiers of kernels, a row dropped at the first tier
        whose bound reaches its bar."""
        pairs = self.kde.around(t)
        rows = torch.isfinite(bar).nonzero()[:, 0]

        def log_prob(kde: GaussianKDE, xk: torch.Tensor) -> torch.Tensor:
            self.kernel_terms += len(xk) * kde.n
            return kde.log_prob(xk).to(device=x.device, dtype=torch.float64)

        if not self.tiered:
            xk = x[rows].to(device=self.kde.device, dtype=torch.float32)
            lp = sum(w * log_prob(self.kde._kde(k), xk) for k, w in pairs)
            return rows[lp < bar[rows]]
        # the log of each snapshot's partial kernel sums, normalised by all its kernels (every
        # snapshot of a forward stage holds as many particles, so they have the same tiers)
        acc = {k: torch.full((len(rows),), -math.inf, dtype=torch.float64, device=x.device) for k, _ in pairs}
        for tier in range(len(self._tier_kdes(pairs[0][0]))):
            if len(rows) == 0:
                break
            xk = x[rows].to(device=self.kde.device, dtype=torch.float32)
            for k, _ in pairs:
                kde, log_share = self._tier_kdes(k)[tier]
                acc[k] = torch.logaddexp(acc[k], log_prob(kde, xk) + log_share)
            keep = sum(w * acc[k] for k, w in pairs) < bar[rows]
            rows, acc = rows[keep], {k: v[keep] for k, v in acc.items()}
        return rows

    def _blend(self, t: float, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rows (R,) where w may be above 0, w (R,) there, the KDE field there (R, m)): the float32
        screen at every row, then float64 log phat and field at the rows it keeps."""
        ln = self.noise.log_prob(x.to(torch.float64))
        # the log density linear in tau between the two snapshots around it, like the KDE field:
        # w is then continuous in t (a jump at a snapshot switch is a jump in the field, which an
        # rk4 step and the obstacle guard both assume away); the rows where
        # log C + log p_n - log phat > -SCREEN, outside p_n's support (ln = -inf) none
        rows = self._screen(t, x, ln + self.log_level + SCREEN)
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
