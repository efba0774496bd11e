"""The feedback law as a torch module of batched (t, x): what `diffplan export` traces.

    law = exportable_law(controller, problem)   # nn.Module: (t (B,), x (B, d)) -> u (B, m), float32

Each in-process `Controller` evaluates one time shared by the whole batch; the module here takes
one time per row and is built from the very same pieces (the network and its configuration, the
target-scale table, grad_c log p_n, the `ObstacleGuard`), so what the export writes is the law the
rollout applies (docs/export.md, docs/theory.md#exporting-the-law). The `gramian` law's time
dependence becomes a table over a fine grid in log(T - t), linearly interpolated: ONNX has no
matrix exponential or inverse. The `kde` law and the handover blend carry the KDE of every
forward snapshot as constants (`SnapshotKDE`): each row is summed over the kernels of the two
snapshots around its own T - t only, so a call costs what the in-process law's does.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ...errors import StageError
from ...numerics.kde import _Augmented, _log_floor, _mean_shift, _query_columns, box_log_mass, obstacle_log_mass
from ..train.controller import Controller, TwoLegs
from ..train.gramian import GramianController
from ..train.handover import SCREEN, HandoverController
from ..train.kde_control import KDEController
from ..train.kl import PolicyNetController
from ..train.score import ScoreNetController

__all__ = ["GRAMIAN_TABLE_POINTS", "KDE_BLOCK", "ScoreLaw", "PolicyLaw", "GramianTableLaw", "SnapshotKDE", "KDELaw",
           "HandoverLaw", "DesignedLaw", "SaturatedLaw", "EnvelopedLaw", "SlowedLaw", "Float32Law", "GuardedLaw",
           "NegatedLaw", "TwoLegLaw", "exportable_law"]

# Nodes of the gramian law's time table, uniform in log(T - t) over [eps, T]: the linear
# interpolation's relative error is about (9/8) h^2 for h the node spacing in log(T - t)
# (docs/theory.md#exporting-the-law), 2e-6 for lti_bistable's [5e-5, 5].
GRAMIAN_TABLE_POINTS = 8193

# Kernel centres per block of a snapshot's KDE in the exported file: a call's kernel matrices
# hold rows x min(N, KDE_BLOCK) float64 per snapshot (2000 rows of 20000 centres: 320 MB); one
# block for the shipped clouds, since every block adds operators to the graph
KDE_BLOCK = 1 << 15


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

    def _interval(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`_interval` on the table's nodes, which are uniform in log tau: the index by arithmetic
        (one floor per row, not a comparison with every node; the weight from the nodes themselves)."""
        n = self.log_tau.shape[0]
        s = s.clamp(self.log_tau[0], self.log_tau[-1])
        step = (self.log_tau[-1] - self.log_tau[0]) / (n - 1)
        i = (torch.floor((s - self.log_tau[0]) / step).to(torch.int64) + 1).clamp(1, n - 1)
        g0, g1 = self.log_tau[i - 1], self.log_tau[i]
        return i, ((s - g0) / (g1 - g0)).unsqueeze(-1)

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        s = torch.log((self.horizon - t.to(torch.float64)).clamp_min(1e-300))
        i, w = self._interval(s)
        w3, w4 = w.unsqueeze(-1), w.unsqueeze(-1).unsqueeze(-1)
        logc0 = (1 - w) * self.logc0[i - 1] + w * self.logc0[i]  # (B, K)
        mu = (1 - w3) * self.means[i - 1] + w3 * self.means[i]  # (B, K, d)
        prec = (1 - w4) * self.prec[i - 1] + w4 * self.prec[i]  # (B, K, d, d)
        r = x.to(torch.float64).unsqueeze(1) - mu
        pr = (prec * r.unsqueeze(2)).sum(-1)  # (B, K, d): P_k (x - m_k)
        resp = torch.softmax(logc0 - 0.5 * (r * pr).sum(-1), 1)
        score = -(resp.unsqueeze(-1) * pr).sum(1)  # (B, d)
        return score @ self.B


class SnapshotKDE(nn.Module):
    """The KDEs of the forward snapshots of a `KDEController` as constants, each row at its own
    tau: (log phat_tau(x) (B,), grad log phat_tau(x) (B, d)), both linear in tau between the two
    snapshots around it and clamped to the recorded times, like `KDEController.in_time`; the
    score carries the KDE controller's deconvolution factor (1 + h^2 for a rule bandwidth).

    The kernels, whitening and augmented point coordinates are those `GaussianKDE` builds from
    the same particles in the same dtype (float32 for the `kde` law and the handover's screen,
    float64 for the blend), so the sums are the in-process ones up to summation order.
    Each row has one snapshot on its left and one on its right; per snapshot and side, only the
    rows it serves are gathered (a row count known only at run time, which torch.export and ONNX
    both carry), and the centres are taken KDE_BLOCK at a time. The per-snapshot part of the
    graph is kept to the kernel sums alone (about 20 operators): tracing cost grows with it.
    """

    def __init__(self, ctrl: KDEController, dtype: torch.dtype = torch.float32, score: bool = True,
                 block: int = KDE_BLOCK):
        super().__init__()
        kdes = [ctrl._kde(k, dtype) for k in range(len(ctrl.times))]
        first = kdes[0]
        self.dtype, self.with_score = dtype, bool(score)
        self.per_idx, self.n, self.block = list(first._per_idx), first.n, int(block)
        self.lin = [i for i in range(first.d) if i not in self.per_idx]
        W, c, Pt, F, omega, kappa, const, factor, deconv = [], [], [], [], [], [], [], [], []
        for kde in kdes:
            h = torch.tensor([kde.h], dtype=kde._zp.dtype)
            aug = _Augmented(kde._zp[:, :1], kde._zp, h, kde._per_idx, kde._per_period)
            W.append(kde.W)
            c.append(aug.c[0])
            Pt.append(aug.P[0].T.contiguous())
            F.append(aug.F[0])
            if self.per_idx:
                omega.append(aug.omega[0])
                kappa.append(aug.kappa[0])
            const.append(kde.log_constant() - float(aug.log_norm[0]))  # GaussianKDE.log_prob's
            factor.append(ctrl.score_factor(kde) / kde.h ** 2)  # GaussianKDE.score's 1 / h^2 too
            deconv.append(ctrl.score_factor(kde))  # the walls' gradient is deconvolved with the score
        S = len(kdes)
        f64 = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
        self.register_buffer("times", f64(np.asarray(ctrl.times, dtype=np.float64)))
        dt = self.dtype
        self.register_buffer("W", torch.stack(W).to(dt))  # (S, d, d)
        self.register_buffer("c", torch.stack(c).to(dt))  # (S, 1, 1)
        for k in range(S):  # one buffer each: a slice of a stacked one is two more operators per snapshot
            self.register_buffer(f"Pt{k}", Pt[k].to(dt))  # (k, N)
            if self.with_score:
                self.register_buffer(f"F{k}", F[k].to(dt))  # (N, f)
        self.features = int(F[0].shape[-1])
        none = torch.zeros(S, 1, 0, dtype=dt)
        self.register_buffer("omega", torch.stack(omega).to(dt) if omega else none)  # (S, 1, p)
        self.register_buffer("kappa", torch.stack(kappa).to(dt) if kappa else none)
        self.register_buffer("const", f64(const))  # (S,)
        self.register_buffer("factor", f64(factor))  # (S,): score = factor W^T shift
        self.register_buffer("deconv", f64(deconv))  # (S,): ... - deconv grad log C at the walls
        self.floor = _log_floor(dt)
        # train.walls: each snapshot's kernel widths and the box (no wall: infinite), as `GaussianKDE.wall_correction`
        self.walls = ctrl.walls is not None
        if self.walls:
            lo = [-math.inf if i in first.periodic else v for i, v in enumerate(ctrl.walls[0])]
            hi = [math.inf if i in first.periodic else v for i, v in enumerate(ctrl.walls[1])]
            self.register_buffer("wall_lo", torch.tensor(lo, dtype=torch.float64))
            self.register_buffer("wall_hi", torch.tensor(hi, dtype=torch.float64))
            self.register_buffer("wall_sd", torch.stack([kde.kernel_sd for kde in kdes]))  # (S, d)
            # the obstacles too (`obstacle_log_mass`): each shape's `kernel_log_mass` traces as plain tensor ops
            self.wall_obstacles = ctrl.walls[2]
            self.wall_periods = dict(first.periodic)

    def _wall_terms(self, side: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log C (B,), grad log C (B, d)) of each row's snapshot `side` at x float64, with erf in
        float32 (ONNX Runtime has no float64 Erf): about 1e-7 off, on masses of at least 1/4."""
        erf = lambda z: torch.erf(z.to(torch.float32)).to(torch.float64)  # noqa: E731
        sd = self.wall_sd.index_select(0, side)
        logc, grad = box_log_mass(x, self.wall_lo, self.wall_hi, sd, erf=erf)
        if self.wall_obstacles:
            lo_o, grad_o = obstacle_log_mass(x, self.wall_obstacles, self.wall_periods, sd, erf=erf)
            logc, grad = logc + lo_o, grad + grad_o
        return logc, grad

    def _sums(self, k: int, A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(log sum_j K (R,), sum_j w_j F_j / sum_j w_j (R, f), None without the score) of snapshot
        k at the rows' augmented queries A (R, k). The shift by the row's largest logit makes the
        largest term exp(0) = 1, so the total is at least 1 (no guard against 0 or an infinite
        shift is needed)."""
        Pt, F = getattr(self, f"Pt{k}"), getattr(self, f"F{k}", None)
        lse = mean = None
        for n0 in range(0, self.n, self.block):
            logits = A @ (Pt if self.n <= self.block else Pt[:, n0:n0 + self.block])
            top = logits.amax(-1, keepdim=True)
            e = (logits - top).clamp_min(self.floor).exp()
            total = e.sum(-1, keepdim=True)
            lse_c = (torch.log(total) + top).squeeze(-1)
            mean_c = (e @ (F if self.n <= self.block else F[n0:n0 + self.block])) / total if F is not None else None
            if lse is None:
                lse, mean = lse_c, mean_c
                continue
            new = torch.logaddexp(lse, lse_c)
            if F is not None:
                mean = mean * torch.exp(lse - new).unsqueeze(-1) + mean_c * torch.exp(lse_c - new).unsqueeze(-1)
            lse = new
        return lse, mean

    def forward(self, tau: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        i, w = _interval(self.times, tau.to(torch.float64))
        B = x.shape[0]
        rows_all = torch.arange(B, device=x.device)
        zq = torch.einsum("sij,bj->sbi", self.W, x.to(self.dtype))  # every snapshot's whitening (S, B, d)
        a, A, cos_a, sin_a = _query_columns(zq, self.c, self.lin, self.per_idx, self.omega, self.kappa)
        S = self.times.shape[0]
        lp = score = None
        # the left snapshot is one of 0 .. S-2, the right one of 1 .. S-1
        for side, weight, snapshots in ((i - 1, 1 - w, range(S - 1)), (i, w, range(1, S))):
            lse = torch.zeros(B, dtype=self.dtype, device=x.device)
            mean = torch.zeros(B, self.features, dtype=self.dtype, device=x.device)
            for k in snapshots:
                rows = torch.nonzero(side == k)[:, 0]
                lse_k, mean_k = self._sums(k, A[k].index_select(0, rows))
                lse = lse.index_put((rows,), lse_k)
                if self.with_score:
                    mean = mean.index_put((rows,), mean_k)
            lk = lse.double() + self.const[side]
            if self.walls:
                logc, grad = self._wall_terms(side, x.to(torch.float64))
                lk = lk - logc
            lp = weight[:, 0] * lk if lp is None else lp + weight[:, 0] * lk
            if not self.with_score:
                continue
            # the query side of each row's snapshot, gathered per row: (B, ...)
            trig = (cos_a[side, rows_all], sin_a[side, rows_all]) if self.per_idx else (None, None)
            shift = _mean_shift(mean, a[side, rows_all], *trig, self.c[side, 0], self.lin, self.per_idx,
                               self.omega[side, 0], self.kappa[side, 0])
            s = torch.einsum("bd,bde->be", shift, self.W[side]).double() * self.factor[side].unsqueeze(1)
            if self.walls:
                s = s - grad * self.deconv[side].unsqueeze(1)
            score = weight * s if score is None else score + weight * s
        return lp, score


class KDELaw(nn.Module):
    """`kde`: u = G(x)^T grad log phat_{T-t}(x) - grad_c log p_n(x), the KDEs as constants."""

    def __init__(self, ctrl: KDEController, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.kde = SnapshotKDE(ctrl, dtype)
        self.system, self.horizon, self.noise_score = ctrl.system, ctrl.horizon, ctrl.noise_score

    def field(self, tau: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the law u (B, m), log phat_tau(x) (B,)) at x float64."""
        lp, s = self.kde(tau, x)
        u = torch.einsum("bdm,bd->bm", self.system.inputs(x), s)
        return (u - self.noise_score(x) if self.noise_score is not None else u), lp

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.field(self.horizon - t.to(torch.float64), x.to(torch.float64))[0]


class HandoverLaw(nn.Module):
    """`rollout.handover`: u = (1 - w) u_learned + w u_kde, w = clamp(log C + log p_n(x) -
    log phat_{T-t}(x), 0, 1) (0 outside p_n's support), as `HandoverController` computes it: a
    float32 log phat at every row screens out those where w = 0 for certain, and log phat and
    the field come from float64 sums at the others (the file carries both sets of constants)."""

    def __init__(self, inner: nn.Module, ctrl: HandoverController):
        super().__init__()
        self.inner, self.noise, self.log_level = inner, ctrl.noise, ctrl.log_level
        self.screen = SnapshotKDE(ctrl.kde, torch.float32, score=False)
        self.kde = KDELaw(ctrl.kde, torch.float64)
        # p_n's normaliser on the free set is a seeded Monte Carlo estimate made at the first call
        # and kept: made here, the trace sees a constant (a cached rollout never called the law)
        self.noise.log_prob(torch.zeros(1, ctrl.kde.system.d, dtype=torch.float64))

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        xd, tau = x.to(torch.float64), self.kde.horizon - t.to(torch.float64)
        u = self.inner(t, x).to(torch.float64)
        ln = self.noise.log_prob(xd)
        lp32 = self.screen(tau, x)[0]
        rows = torch.nonzero(torch.isfinite(ln) & (ln + self.log_level - lp32 > -SCREEN))[:, 0]
        u_kde, lp = self.kde.field(tau.index_select(0, rows), xd.index_select(0, rows))
        w = (ln.index_select(0, rows) + self.log_level - lp).clamp(0.0, 1.0).unsqueeze(1)
        ur = u.index_select(0, rows)
        return u.index_put((rows,), torch.where(w > 0, (1 - w) * ur + w * u_kde, ur))


class DesignedLaw(nn.Module):
    """The `DesignRange` policy per row: the law at max(t, 0) and at x projected onto the domain
    box, and u = 0 past t_end, as `Controller.__call__` does for a shared t."""

    def __init__(self, law: nn.Module, design):
        super().__init__()
        self.law, self.design = law, design
        # a float64 buffer: a Python float in a clamp reaches ONNX as a float32 constant
        # u = 0 past t_stop, and never inside the float32 ulp above t_end: the file reads float32
        # times, and a replay's last stage at t_end (a float64 grid time) may round up to it
        stop = max(design.t_stop, float(np.nextafter(np.float32(design.t_end), np.float32(np.inf))))
        self.register_buffer("t_range", torch.tensor([0.0, design.t_end, stop], dtype=torch.float64))
        self.register_buffer("stretch", torch.tensor(design.stretch, dtype=torch.float64))

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        td = t.to(torch.float64)
        # in float64, like the in-process call's time (float32 t_end is another tau, and near a
        # Dirac target the law moves fast with tau); each law casts t as it needs
        tc = torch.minimum(torch.maximum(td, self.t_range[0]), self.t_range[1])
        if self.design.stretch != 1.0:  # rollout.stretch: the law at t / s, divided by s
            tc = torch.minimum(tc / self.stretch, self.t_range[1] / self.stretch)
        u = self.law(tc, self.design.project(x)).to(torch.float64)
        return torch.where((td > self.t_range[2]).unsqueeze(1), torch.zeros_like(u), u)


class SaturatedLaw(nn.Module):
    """The actuators' bounds: u clamped into each control's interval, then onto the norm ball
    (`controller.Saturation`, in float64)."""

    def __init__(self, law: nn.Module, saturation):
        super().__init__()
        self.law, self.saturation = law, saturation

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.saturation(self.law(t, x).to(torch.float64))


class EnvelopedLaw(nn.Module):
    """`InputEnvelope`: |u| at most the cap of the law's time (the larger of the caps at the two
    table times around tau = horizon - t), direction kept; a `start`'s first leg."""

    def __init__(self, law: nn.Module, envelope):
        super().__init__()
        self.law = law
        self.horizon = float(envelope.horizon)
        f64 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
        self.register_buffer("taus", f64(envelope.taus))
        self.register_buffer("interval_caps", f64(envelope.interval_caps))

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        u = self.law(t, x).to(torch.float64)
        tau = self.horizon - t.to(torch.float64)
        # the interval as `InputEnvelope.cap` finds it (searchsorted, side "left"), by comparison with
        # the table's times (a few hundred), clamped to the first and last interval
        k = ((tau.unsqueeze(1) > self.taus.unsqueeze(0)).sum(1) - 1).clamp(0, self.interval_caps.shape[0] - 1)
        cap = self.interval_caps[k].unsqueeze(1)
        norm = torch.linalg.vector_norm(u, dim=1, keepdim=True)
        return u * (cap / norm.clamp_min(1e-300)).clamp(max=1.0)


class SlowedLaw(nn.Module):
    """`rollout.stretch` s: the law's inputs divided by s (before the guard, as in-process; the
    time is mapped by `DesignedLaw`)."""

    def __init__(self, law: nn.Module, stretch: float):
        super().__init__()
        self.law = law
        self.register_buffer("stretch", torch.tensor(float(stretch), dtype=torch.float64))

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.law(t, x).to(torch.float64) / self.stretch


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


class NegatedLaw(nn.Module):
    """-u: a law run backwards (a `start`'s first leg; the guard acts after the sign change)."""

    def __init__(self, law: nn.Module):
        super().__init__()
        self.law = law

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return -self.law(t, x).to(torch.float64)


class TwoLegLaw(nn.Module):
    """`TwoLegs` per row: for t < L1 the first leg at L1 - t, else the second at t - L1 (both
    computed for every row, each row taking its own leg's)."""

    def __init__(self, first: nn.Module, second: nn.Module, split: float):
        super().__init__()
        self.first, self.second = first, second
        self.register_buffer("split", torch.tensor(float(split), dtype=torch.float64))

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        td = t.to(torch.float64)
        u1 = self.first(self.split - td, x).to(torch.float64)
        u2 = self.second(td - self.split, x).to(torch.float64)
        return torch.where((td < self.split).unsqueeze(1), u1, u2)


def exportable_law(ctrl: Controller, problem) -> nn.Module:
    """The module of batched (t, x) for an in-process controller, guard included.

    Args:
        ctrl: the law `load_controller` gives.
        problem: its problem (rollout.eps bounds the gramian table).

    Returns:
        An `nn.Module` in eval mode: forward(t (B,) float32, x (B, d) float32) -> u (B, m) float32.

    Raises:
        StageError: the law has no exported form.
    """
    if isinstance(ctrl, TwoLegs):  # a `start`: p_start -> p_n -> p_target
        law: nn.Module = TwoLegLaw(_unsaturated(ctrl.first, problem.start_problem, reverse=True),
                                   _unsaturated(ctrl.second, problem), ctrl.split)
    else:
        law = _unsaturated(ctrl, problem)
    if ctrl.saturation is not None:
        law = SaturatedLaw(law, ctrl.saturation)
    return Float32Law(law).eval()


def _unsaturated(ctrl: Controller, problem, reverse: bool = False) -> nn.Module:
    """The module of `Controller.unsaturated`: the law, handover, input envelope (a first leg's),
    slow-down, sign (a first leg's `reverse`), guard and design range, in that order."""
    builders = {ScoreNetController: ScoreLaw, PolicyNetController: PolicyLaw, KDEController: KDELaw,
                GramianController: lambda c: GramianTableLaw(c, float(problem.rollout.eps))}
    inner = ctrl.inner if isinstance(ctrl, HandoverController) else ctrl
    build = builders.get(type(inner))
    if build is None:
        raise StageError(f"export: the {ctrl.algorithm or type(inner).__name__} law has no exported form")
    law = build(inner)
    if inner is not ctrl:
        law = HandoverLaw(law, ctrl)
    if ctrl.envelope is not None:
        law = EnvelopedLaw(law, ctrl.envelope)
    if ctrl.design is not None and ctrl.design.stretch != 1.0:
        law = SlowedLaw(law, ctrl.design.stretch)
    if reverse:
        law = NegatedLaw(law)
    if ctrl.guard is not None:
        law = GuardedLaw(law, ctrl.guard)
    if ctrl.design is not None:
        law = DesignedLaw(law, ctrl.design)
    return law
