"""`kde`: Algorithm 2's controller with the KDE score of the forward snapshots evaluated on
the fly (no network). The estimator itself is `diffplan.numerics.kde`."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ...numerics.kde import GaussianKDE
from .common import _subtracts_noise_score
from .controller import Controller

__all__ = ["KDEController", "train_kde"]


class KDEController(Controller):
    """Algorithm 2 without a network: the KDE nonholonomic score of the stored forward snapshots,
    linearly interpolated in time between the two snapshots around T - t."""

    algorithm = "kde"

    def __init__(self, system, times, particles, horizon: float, *, bandwidth, periodic, memory_mb,
                 noise_score=None, device="cpu", bandwidth_scale: float = 1.0, walls=None, groups=None,
                 first: int = 0):
        self.system, self.horizon, self.noise_score = system, float(horizon), noise_score
        # the first snapshot used: below its tau the field is its own (`score.first_snapshot`)
        self.first = int(first)
        # (lower, upper, obstacles): `common._kde_walls`
        self.walls = None if walls is None else (tuple(map(float, walls[0])), tuple(map(float, walls[1])),
                                                 tuple(walls[2]))
        self.times = np.asarray(times, dtype=np.float64)
        self.particles = particles
        self.kw = dict(bandwidth=bandwidth, periodic=periodic, memory_mb=memory_mb, scale=bandwidth_scale)
        # (N,) the particles' mixture components: each snapshot's kernel whitened within them (`score.kde_groups`)
        self.groups = None if groups is None else torch.as_tensor(np.asarray(groups))
        self.device = device
        self._kdes: dict[tuple[int, torch.dtype], GaussianKDE] = {}

    def _kde(self, k: int, dtype: torch.dtype = torch.float32) -> GaussianKDE:
        """Snapshot k's KDE, its sums in dtype (float32 for the law itself)."""
        if (k, dtype) not in self._kdes:
            pts = torch.as_tensor(np.array(self.particles[k]), dtype=dtype, device=self.device)
            self._kdes[k, dtype] = GaussianKDE(pts, **self.kw, groups=self.groups)
        return self._kdes[k, dtype]

    def score_factor(self, kde: GaussianKDE) -> float:
        """What the KDE score is multiplied by: 1 + h^2 for a rule bandwidth (the deconvolution of
        score_targets), else 1."""
        return 1.0 + kde.h ** 2 if isinstance(self.kw["bandwidth"], str) else 1.0

    def around(self, t: float) -> list[tuple[int, float]]:
        """The snapshots around tau = T - t and their weights, linear in tau between them (clamped
        to the recorded times from the `first`): [(k, 1.0)] when tau is on a snapshot, else
        [(k, 1 - w), (k + 1, w)]."""
        tau = min(max(self.horizon - t, self.times[self.first]), self.times[-1])
        i = int(np.clip(np.searchsorted(self.times, tau, side="right"), 1, len(self.times) - 1))
        t0, t1 = self.times[i - 1], self.times[i]
        w = (tau - t0) / (t1 - t0) if t1 > t0 else 0.0
        return [(i - 1, 1.0)] if w < 1e-9 else [(i, 1.0)] if w > 1 - 1e-9 else [(i - 1, 1 - w), (i, w)]

    def in_time(self, t: float, at):
        """at(k) of the two snapshots around tau = T - t (`around`), linear in tau between them
        (one evaluation when tau is on a snapshot)."""
        pairs = self.around(t)
        if len(pairs) == 1:
            return at(pairs[0][0])
        (a, wa), (b, wb) = pairs
        return wa * at(a) + wb * at(b)

    def _law(self, s: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """u = G(x)^T s - grad_c log p_n(x) for the KDE score s (B, d), in float64."""
        xd = x.to(device=s.device, dtype=torch.float64)
        u = torch.einsum("bdm,bd->bm", self.system.inputs(xd), s).to(x.device)
        return u - self.noise_score(x.to(torch.float64)) if self.noise_score is not None else u

    def evaluate(self, t, x):
        xk = x.to(device=self.device, dtype=torch.float32)
        # the score linear in tau between the snapshots, then G^T once (as the exported file does)
        s = self.in_time(t, lambda k: self._score(self._kde(k), xk))
        return self._law(s, x).to(x.dtype)

    def _score(self, kde: GaussianKDE, x: torch.Tensor) -> torch.Tensor:
        """The law's score of one snapshot at x, float64: the KDE's, renormalised at the walls with
        `walls` (docs/theory.md#kde-near-the-walls), times `score_factor`."""
        s = kde.score(x).double()
        if self.walls is not None:  # renormalised, then deconvolved (as score_targets)
            s = s - kde.wall_correction(x, *self.walls)[1].to(s.device)
        return s * self.score_factor(kde)

    def precise(self, t: float, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the law u (B, m), log phat_{T-t}(x) (B,)), both float64 and from float64 kernel sums
        (one pass per snapshot), both linear in T - t between the snapshots like `evaluate`."""
        xk = x.to(device=self.device, dtype=torch.float64)

        def at(k):
            kde = self._kde(k, torch.float64)
            lp, s = kde.log_prob_and_score(xk)
            if self.walls is not None:
                logc, grad = kde.wall_correction(xk, *self.walls)
                lp, s = lp - logc, s - grad
            s = s * self.score_factor(kde)
            return torch.cat([s, lp.unsqueeze(1)], 1)

        out = self.in_time(t, at)
        return self._law(out[:, :-1], x), out[:, -1].to(x.device)

def train_kde(problem, system, forward, out: Path, device: str, resume: Path | None) -> dict:
    return {"time_map": {"horizon": float(problem.horizon),
                         "controller": "pi(t, x) = G^T grad log phat_{T-t}(x) - grad_c log p_n(x), "
                                       "KDE of the forward snapshots, linear in time between them"},
            "noise_score": _subtracts_noise_score(problem), "history": []}
