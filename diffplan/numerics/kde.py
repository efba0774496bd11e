"""Gaussian kernel density estimates of particle clouds, in torch.

    kde = GaussianKDE(points, bandwidth="scott", periodic=((2, 2 * pi),), memory_mb=256)
    kde.log_prob(x)                       # (B,)    log phat(x)
    kde.score(x)                          # (B, d)  grad log phat(x)
    kde.log_prob_and_score(x)             # both, from one pass over the kernels
    nonholonomic_score(kde, system, x)    # (B, m)  G(x)^T grad log phat(x)
    kde_kl(q, r)                          # KL(Q || R) from two clouds (Algorithm 1)

The estimators are derived in docs/theory.md#kde-score-estimates, `kde_kl` in
docs/theory.md#algorithm-1-backpropagation-through-the-rollout.

The kernel is N(0, h^2 Sigma): Sigma is the cloud's covariance (the rule
bandwidths "scott" and "silverman" pick h on whitened coordinates) or the
identity (a number is h itself, in state units, like the paper's 0.1); `scale`
multiplies either.
Periodic coordinates are whitened by their circular spread alone (never mixed
with other coordinates) and their Gaussian factor exp(-u^2 / (2 h^2)) becomes
the von Mises factor exp(-(P / pi)^2 sin^2(pi u / P) / (2 h^2)) (P, u, h whitened): the squared
*chord* of the wrapped difference u, which equals u^2 for small u, is smooth
and exactly periodic, and is normalised exactly (Bessel I0).

Every log-kernel is one inner product of augmented coordinates,
[a, |a|^2, 1, kappa cos(w a), kappa sin(w a)] . [2b, -1, -|b|^2 - kappa, cos(w b), sin(w b)]
= -|a - b|^2 - kappa (1 - cos(w (a - b))), so a block of the kernel matrix is one matmul and
the score one more. The N x N matrix is never formed: queries and points are
taken in blocks of at most `memory_mb` and the blocks' log-sum-exps combined
with logaddexp, stable in float32. All of it is differentiable (Algorithm 1's
loss); `kde_kl` has a hand-written backward for its per-snapshot blocks.

`leave_one_out=True` means the queries *are* the points, in order (all of them,
or the first B): the term j = i is dropped from query i (the estimate at a
particle then does not see the particle itself).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Union

import torch

__all__ = [
    "Bandwidth", "BANDWIDTH_RULES", "bandwidth_factor", "box_log_mass", "CPU_BLOCK_ENTRIES", "GaussianKDE",
    "nonholonomic_score", "kde_kl", "obstacle_log_mass",
]

Bandwidth = Union[str, float]
BANDWIDTH_RULES = ("scott", "silverman")


def bandwidth_factor(rule: str, n: int, d: int) -> float:
    """h on whitened coordinates: Scott n^(-1/(d+4)), Silverman (4 / (n (d+2)))^(1/(d+4))."""
    if rule == "scott":
        return n ** (-1.0 / (d + 4))
    if rule == "silverman":
        return (4.0 / (n * (d + 2))) ** (1.0 / (d + 4))
    raise ValueError(f"unknown bandwidth rule {rule!r}: expected one of {BANDWIDTH_RULES} or a positive number")


def _log_floor(dtype: torch.dtype) -> float:
    """A shifted logit below this contributes < tiny * N: flooring it changes nothing measurable."""
    return math.log(torch.finfo(dtype).tiny) + 1.0


def _wrap(diff: torch.Tensor, period: torch.Tensor) -> torch.Tensor:
    """Nearest-image difference in [-period/2, period/2)."""
    return diff - period * torch.round(diff / period)


def _centred(x: torch.Tensor, periodic: dict[int, float], groups: torch.Tensor | None) -> torch.Tensor:
    """Each periodic coordinate as its wrapped difference from its circular mean; with `groups` (N,)
    labels, each group's points taken from the group's own means (circular where periodic), so
    that their covariance is the pooled one within the groups. Linear coordinates of one group are
    left as they are (the covariance subtracts their mean)."""
    out = x.clone()
    for sel in ([slice(None)] if groups is None else [groups == g for g in torch.unique(groups)]):
        xs = x[sel]
        for i in range(x.shape[1]):
            if i in periodic:
                P = periodic[i]
                ang = xs[:, i] * (2 * math.pi / P)
                centre = torch.atan2(torch.sin(ang).mean(), torch.cos(ang).mean()) * (P / (2 * math.pi))
                out[sel, i] = _wrap(xs[:, i] - centre, torch.tensor(P, dtype=x.dtype, device=x.device))
            elif groups is not None:
                out[sel, i] = xs[:, i] - xs[:, i].mean()
    return out


def _whitening(points: torch.Tensor, periodic: dict[int, float], groups: torch.Tensor | None = None) -> torch.Tensor:
    """W (d, d) with W Sigma W^T = I; periodic coordinates are scaled only (circular spread).
    With `groups` (N,) labels, Sigma is the pooled covariance within the groups: a cloud of
    several separate modes is whitened by the modes' own spread, not by the distance between
    them (docs/theory.md#kde-score-estimates)."""
    n, d = points.shape
    x = _centred(points.detach(), periodic, groups)
    per = sorted(periodic)
    rest = [i for i in range(d) if i not in periodic]
    W = torch.zeros(d, d, dtype=x.dtype, device=x.device)
    if rest:
        xr = x[:, rest]
        xc = xr - xr.mean(0)
        cov = xc.T @ xc / max(n - 1, 1)
        # a ridge keeps degenerate clouds (a Dirac snapshot, a flat coordinate) invertible
        scale = float(torch.diagonal(cov).mean().clamp_min(1e-12))
        eye = torch.eye(len(rest), dtype=x.dtype, device=x.device)
        L, info = torch.linalg.cholesky_ex(cov + (1e-10 * scale + 1e-12) * eye)
        if int(info):  # rank-deficient below the dtype's resolution (a few distinct points: Diracs, float32)
            L = torch.linalg.cholesky(cov + 1e2 * len(rest) * torch.finfo(x.dtype).eps * scale * eye)
        Winv = torch.linalg.solve_triangular(L, torch.eye(len(rest), dtype=x.dtype, device=x.device),
                                             upper=False)
        idx = torch.tensor(rest, device=x.device)
        W[idx.unsqueeze(1), idx.unsqueeze(0)] = Winv
    for i in per:  # x[:, i] is already the wrapped spread about the (group's) circular mean
        P = periodic[i]
        var = float((x[:, i] ** 2).mean().clamp_min(1e-12 * P * P))
        W[i, i] = 1.0 / math.sqrt(var)
    return W


# On a CPU a kernel block is best kept within the L2 cache (every entry is touched about six
# times: matmul, max, shift, exp, sum, matmul); on a GPU the memory bound alone sets it.
CPU_BLOCK_ENTRIES = 1 << 19


def _chunk_sizes(B: int, N: int, itemsize: int, memory_mb: float, per_elem: int,
                 cap: int | None = None) -> tuple[int, int]:
    """(query chunk, point chunk): per_elem tensors of that many entries fit memory_mb (and cap)."""
    budget = max(int(memory_mb * 2**20 / (itemsize * per_elem)), 1)
    if cap is not None:
        budget = min(budget, cap)
    if budget >= N:  # whole rows: no combining across point blocks
        return min(B, budget // N), N
    rows = min(B, 16)
    return rows, max(1, budget // rows)


class _PointSide:
    """The point side of the augmented inner product for whitened points zp (S, N, d) at
    bandwidths h (S,): P (S, N, k), its transpose Pt (S, k, N) (the layout bmm is several times
    faster on), the score's features F and the periodic dimensions' log normalisers. It depends on
    the points and the kernel alone, so a KDE whose points need no gradient builds it once
    (`GaussianKDE`), not at every evaluation: at a few hundred queries, as the handover screen's
    later tiers see, building it costs more than the kernel sums themselves."""

    def __init__(self, zp, h, per_idx, per_period):
        S, _, d = zp.shape
        self.per_idx = list(per_idx)
        self.lin = [i for i in range(d) if i not in self.per_idx]
        self.c = (1.0 / (math.sqrt(2.0) * h)).view(S, 1, 1).to(zp.dtype)  # log-kernel = -|c (zq - zp)|^2
        b = zp * self.c
        bl = b[..., self.lin]
        # the constant columns are shaped from zp itself: bl has no columns when every coordinate
        # wraps, and a ones_like of its first column would be empty too (the kernel then lost -kappa)
        one = zp.new_ones(*zp.shape[:-1], 1)
        colsP = [2 * bl, -one, -(bl * bl).sum(-1, keepdim=True)]
        self.log_norm = torch.zeros(S, dtype=zp.dtype, device=zp.device)  # periodic dims' log normalisers
        self.omega = self.kappa = None
        if self.per_idx:
            Ps = per_period.to(zp.dtype) * self.c[:, :, 0]  # periods in the scaled coordinates
            self.omega = (2 * math.pi / Ps).unsqueeze(1)  # (S, 1, p)
            self.kappa = (Ps ** 2 / (2 * math.pi ** 2)).unsqueeze(1)  # chord^2 = kappa (1 - cos(w u))
            ang_b = b[..., self.per_idx] * self.omega
            cos_b, sin_b = torch.cos(ang_b), torch.sin(ang_b)
            colsP[2] = colsP[2] - self.kappa.sum(-1, keepdim=True).expand_as(colsP[2])
            colsP += [cos_b, sin_b]
            # int over a period of exp(-kappa (1 - cos(w u))) du = P e^{-kappa} I0(kappa), in zq units
            kap = self.kappa[:, 0].double()
            self.log_norm = (torch.log(Ps.double() / self.c[:, :, 0].double())
                             + torch.log(torch.special.i0e(kap))).sum(-1).to(zp.dtype)
        self.P = torch.cat(colsP, -1)
        self.Pt = self.P.transpose(1, 2).contiguous()
        # the features the score needs: sum_j w_j [b_lin, sin(w b), cos(w b)]
        self.F = torch.cat([bl] + ([sin_b, cos_b] if self.per_idx else []), -1)


class _Augmented:
    """Whitened queries zq (S, B, d), points zp (S, N, d), bandwidths h (S,) and the periodic
    coordinates' whitened periods (S, p) -> augmented rows A (S, B, k), P (S, N, k) with
    A_b . P_j = log-kernel(b, j), and the per-dimension log normalisers. points: the points'
    `_PointSide`, when already built (then zp, h and per_period are not read)."""

    def __init__(self, zq, zp, h, per_idx, per_period, points: _PointSide | None = None):
        pts = points if points is not None else _PointSide(zp, h, per_idx, per_period)
        self.per_idx, self.lin, self.c = pts.per_idx, pts.lin, pts.c
        self.omega, self.kappa, self.log_norm = pts.omega, pts.kappa, pts.log_norm
        self.P, self.Pt, self.F = pts.P, pts.Pt, pts.F
        self.a, self.A, self.cos_a, self.sin_a = _query_columns(zq, self.c, self.lin, self.per_idx, self.omega,
                                                               self.kappa)

    def mean_to_shift(self, m: torch.Tensor, b0: int, b1: int) -> torch.Tensor:
        """sum_j w_j F_j (S, B', k) -> 'sum_j w_j (zp_j - zq)' in whitened units (`_mean_shift`)."""
        trig = (self.cos_a[:, b0:b1], self.sin_a[:, b0:b1]) if self.per_idx else (None, None)
        return _mean_shift(m, self.a[:, b0:b1], *trig, self.c, self.lin, self.per_idx, self.omega, self.kappa)


def _query_columns(zq, c, lin, per_idx, omega, kappa):
    """The query side of the augmented inner product, for whitened queries zq (S, B, d) at
    c = 1 / (sqrt(2) h) (S, 1, 1): (a = c zq, A (S, B, k), cos(w a_per), sin(w a_per)); the
    point side is `_Augmented`'s P, and A . P_j is the log-kernel of query b and point j."""
    a = zq * c
    al = a[..., lin]
    cols = [al, (al * al).sum(-1, keepdim=True), a.new_ones(*a.shape[:-1], 1)]
    cos_a = sin_a = None
    if per_idx:
        ang_a = a[..., per_idx] * omega
        cos_a, sin_a = torch.cos(ang_a), torch.sin(ang_a)
        cols += [kappa * cos_a, kappa * sin_a]
    return a, torch.cat(cols, -1), cos_a, sin_a


def _mean_shift(m, a, cos_a, sin_a, c, lin, per_idx, omega, kappa) -> torch.Tensor:
    """sum_j w_j F_j (S, B, k) -> 'sum_j w_j (zp_j - zq)' in whitened units (S, B, d): half the
    gradient of the log-kernel sum in zq, divided by c^2 (exact for the Gaussian part); a, cos_a,
    sin_a the queries' `_query_columns`."""
    d = len(lin) + len(per_idx)
    out = [None] * d
    nl = len(lin)
    for k, i in enumerate(lin):
        out[i] = m[..., k] - a[..., i]
    for k, i in enumerate(per_idx):
        S_, C_ = m[..., nl + k], m[..., nl + len(per_idx) + k]
        # half of d/da kappa cos(w (a - b)) = (kappa w / 2) (S cos(w a) - C sin(w a))
        coef = 0.5 * kappa[..., k] * omega[..., k]
        out[i] = coef * (S_ * cos_a[..., k] - C_ * sin_a[..., k])
    return torch.stack(out, -1) / c


def _kernel_sums(zq: torch.Tensor, zp: torch.Tensor, h: torch.Tensor, per_idx: Sequence[int],
                 per_period: torch.Tensor | None, *, loo: bool, want_mean: bool,
                 memory_mb: float, points: _PointSide | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """For whitened queries zq (S, B, d) and points zp (S, N, d), with bandwidths h (S,):

    lse (S, B)      = log sum_j K(zq_b, zp_j)    (log-kernel: -|.|^2 / (2 h^2), chord on per_idx)
    mean (S, B, d)  = h^2 grad_zq lse            (= sum_j w_bj (zp_j - zq_b) for a Gaussian)
    log_norm (S,)   = the periodic dimensions' log normalisers

    Blocks over B and N combined with logaddexp; j == b dropped when loo. points: the points'
    `_PointSide` when already built.
    """
    S, B, d = zq.shape
    N = zp.shape[1]
    aug = _Augmented(zq, zp, h, per_idx, per_period, points)
    A, F, Pt = aug.A, aug.F, aug.Pt
    cap = CPU_BLOCK_ENTRIES if zq.device.type == "cpu" else None
    bc, nc = _chunk_sizes(B * S, N, zq.element_size(), memory_mb, 3 if want_mean else 2, cap)
    bc = max(1, bc // S)
    lse_parts, mean_parts = [], []
    for b0 in range(0, B, bc):
        b1 = min(B, b0 + bc)
        lse = mean = None
        for n0 in range(0, N, nc):
            n1 = min(N, n0 + nc)
            logits = torch.bmm(A[:, b0:b1], Pt[:, :, n0:n1])
            if loo and b0 < n1 and n0 < b1:  # the entries with global row == global column
                logits.diagonal(offset=b0 - n0, dim1=1, dim2=2).fill_(float("-inf"))
            # log-sum-exp by hand, reusing exp(logits - top) for the weights: one exp per entry
            top = logits.detach().amax(-1, keepdim=True)  # any constant shift is exact
            top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
            # floor the shifted logits above log(tiny): exp of a denormal result is ~5x slower
            e = logits.sub_(top).clamp_min_(_log_floor(logits.dtype)).exp_()
            total = e.sum(-1, keepdim=True)
            lse_c = (torch.log(total) + top).squeeze(-1)
            if want_mean:
                mean_c = torch.bmm(e, F[:, n0:n1]) / total.clamp_min(torch.finfo(e.dtype).tiny)
            if lse is None:
                lse, mean = lse_c, (mean_c if want_mean else None)
                continue
            new = torch.logaddexp(lse, lse_c)
            if want_mean:
                safe = torch.where(torch.isfinite(new), new, torch.zeros_like(new))
                mean = mean * torch.exp(lse - safe)[..., None] + mean_c * torch.exp(lse_c - safe)[..., None]
            lse = new
        lse_parts.append(lse)
        if want_mean:
            mean_parts.append(aug.mean_to_shift(mean, b0, b1))
    lse = torch.cat(lse_parts, 1)
    out_mean = torch.cat(mean_parts, 1) if want_mean else None
    return lse, out_mean, aug.log_norm


def _parse_periodic(periodic, d: int) -> dict[int, float]:
    out = {}
    for dim, period in periodic or ():
        dim, period = int(dim), float(period)
        if not 0 <= dim < d:
            raise ValueError(f"periodic dimension {dim} out of range for {d}-dimensional points")
        if period <= 0:
            raise ValueError(f"period of dimension {dim} must be > 0, got {period}")
        out[dim] = period
    return out


class GaussianKDE:
    """Gaussian KDE of points (N, d); see the module docstring for the kernel."""

    def __init__(self, points: torch.Tensor, bandwidth: Bandwidth = "scott",
                 periodic: Sequence[tuple[int, float]] = (), memory_mb: float = 256.0,
                 scale: float = 1.0, kernel_of: GaussianKDE | None = None, groups: torch.Tensor | None = None):
        """kernel_of: another KDE whose kernel (h, whitening W, periodic coordinates) this one
        uses as it is, bandwidth and scale aside: a subsample's estimate with the full cloud's
        kernel (the score fit's noise floor, docs/theory.md#is-the-score-fit-good).
        groups: (N,) labels of the points' modes (a mixture target's components); a rule bandwidth
        then whitens by the pooled covariance within them (`_whitening`)."""
        if points.ndim != 2 or points.shape[0] < 2:
            raise ValueError(f"points must be of shape (N >= 2, d), got {tuple(points.shape)}")
        self.points = points
        self.n, self.d = points.shape
        self.memory_mb = float(memory_mb)
        if kernel_of is not None:
            self.periodic, self.h = kernel_of.periodic, kernel_of.h
            self.W = kernel_of.W.to(dtype=points.dtype, device=points.device)
            self.bandwidth, self.scale = kernel_of.bandwidth, kernel_of.scale
        else:
            self._own_kernel(points, bandwidth, periodic, scale, groups)
        self._per_idx = sorted(self.periodic)
        self._per_period = (torch.tensor([[self.periodic[i] * float(self.W[i, i]) for i in self._per_idx]],
                                         dtype=points.dtype, device=points.device)
                            if self._per_idx else None)
        self._zp = (points @ self.W.T)[None]
        self._logdetW = float(torch.log(torch.abs(torch.diagonal(self.W))).sum())

    def _own_kernel(self, points, bandwidth: Bandwidth, periodic, scale: float, groups=None) -> None:
        """h and the whitening W from the points: a rule on their covariance (pooled within
        `groups` when given), or a number (W = I)."""
        self.periodic = _parse_periodic(periodic, self.d)
        if isinstance(bandwidth, str):
            self.h = bandwidth_factor(bandwidth, self.n, self.d)
            self.W = _whitening(points, self.periodic, groups)
        else:
            if not float(bandwidth) > 0:
                raise ValueError(f"bandwidth must be 'scott', 'silverman' or a positive number, got {bandwidth!r}")
            self.h = float(bandwidth)
            self.W = torch.eye(self.d, dtype=points.dtype, device=points.device)
        if not float(scale) > 0:
            raise ValueError(f"bandwidth scale must be a positive number, got {scale!r}")
        self.h *= float(scale)
        self.bandwidth, self.scale = bandwidth, float(scale)

    def _check(self, x: torch.Tensor, leave_one_out: bool) -> torch.Tensor:
        if x.ndim != 2 or x.shape[1] != self.d:
            raise ValueError(f"queries must be of shape (batch, {self.d}), got {tuple(x.shape)}")
        if leave_one_out and x.shape[0] > self.n:
            raise ValueError(f"leave_one_out needs the queries to be the first of the {self.n} points "
                             f"themselves, in order, got {x.shape[0]} queries")
        return (x.to(self.points.dtype) @ self.W.T)[None]

    def _sums(self, x, leave_one_out, want_mean):
        zq = self._check(x, leave_one_out)
        h = torch.tensor([self.h], dtype=zq.dtype, device=zq.device)
        return _kernel_sums(zq, self._zp, h, self._per_idx, self._per_period, loo=leave_one_out,
                            want_mean=want_mean, memory_mb=self.memory_mb, points=self._point_side(h))

    def _point_side(self, h: torch.Tensor) -> _PointSide | None:
        """The points' `_PointSide`, built at the first evaluation and kept; None (built afresh at
        each evaluation) where the points carry a gradient, whose graph one backward frees."""
        if self._zp.requires_grad:
            return None
        if getattr(self, "_points_cache", None) is None:
            self._points_cache = _PointSide(self._zp, h, self._per_idx, self._per_period)
        return self._points_cache

    def log_prob(self, x: torch.Tensor, leave_one_out: bool = False) -> torch.Tensor:
        """log phat(x): (B,)."""
        lse, _, log_norm = self._sums(x, leave_one_out, False)
        return lse[0] + self.log_constant(leave_one_out) - log_norm[0]

    def log_constant(self, leave_one_out: bool = False) -> float:
        """log phat(x) - log sum_j K(x, x_j), the periodic dimensions' normalisers aside:
        -log n - (d_lin / 2) log(2 pi h^2) + log |det W|."""
        n_eff = self.n - 1 if leave_one_out else self.n
        n_lin = self.d - len(self._per_idx)
        return -math.log(n_eff) - 0.5 * n_lin * math.log(2 * math.pi * self.h ** 2) + self._logdetW

    def score(self, x: torch.Tensor, leave_one_out: bool = False) -> torch.Tensor:
        """grad log phat(x) = W^T sum_j w_j (z_j - z) / h^2 (Gaussian part): (B, d)."""
        _, mean, _ = self._sums(x, leave_one_out, True)
        return (mean[0] @ self.W) / self.h ** 2

    @property
    def kernel_sd(self) -> torch.Tensor:
        """The kernel's marginal standard deviation per coordinate, h sqrt([(W^T W)^-1]_ii): (d,) float64."""
        if getattr(self, "_kernel_sd", None) is None:
            Winv = torch.linalg.inv(self.W.to(torch.float64))
            self._kernel_sd = torch.sqrt((Winv @ Winv.T).diagonal()) * self.h
        return self._kernel_sd

    def wall_correction(self, x: torch.Tensor, lower: Sequence[float], upper: Sequence[float],
                        obstacles: Sequence = ()) -> tuple[torch.Tensor, torch.Tensor]:
        """(log C(x) (B,), grad log C(x) (B, d)) of the box [lower, upper] (`box_log_mass` with this
        kernel's marginal widths; a periodic coordinate, or an infinite bound, has no wall), times
        the mass outside each obstacle (`obstacle_log_mass`). phat(x) / C(x) is the locally
        renormalised KDE, whose score is `score(x) - grad log C(x)`
        (docs/theory.md#kde-near-the-walls). Float64."""
        x = x.detach().to(torch.float64)
        lo = torch.tensor([-math.inf if i in self.periodic else float(v) for i, v in enumerate(lower)],
                          dtype=torch.float64, device=x.device)
        hi = torch.tensor([math.inf if i in self.periodic else float(v) for i, v in enumerate(upper)],
                          dtype=torch.float64, device=x.device)
        sd = self.kernel_sd.to(x.device)
        logc, grad = box_log_mass(x, lo, hi, sd)
        if obstacles:
            lo_o, grad_o = obstacle_log_mass(x, obstacles, self.periodic, sd)
            logc, grad = logc + lo_o, grad + grad_o
        return logc, grad

    def log_prob_and_score(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log phat(x) (B,), grad log phat(x) (B, d)) from one pass over the kernels."""
        lse, mean, log_norm = self._sums(x, False, True)
        return lse[0] + self.log_constant() - log_norm[0], (mean[0] @ self.W) / self.h ** 2


def box_log_mass(x: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, sd: torch.Tensor, erf=torch.erf
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(log C(x) (B,), grad log C(x) (B, d)): C(x) the mass inside the box [lower, upper] of a Gaussian
    kernel centred at x with marginal widths sd, the product over the coordinates of each marginal's
    mass between its walls (exact at one wall, the product's approximation in a corner). lower, upper
    (d,): -inf / inf where a coordinate has no wall; sd (d,) or (B, d). Meant for x inside the box
    (inside, every factor is at least about 1/4; far outside, C underflows and is floored).
    erf: the error function to use (the exported law passes a float32 one: ONNX Runtime has no float64 Erf).
    """
    a, b = (lower - x) / sd, (upper - x) / sd
    root2 = math.sqrt(2.0)
    mass = (0.5 * (erf(b / root2) - erf(a / root2))).clamp_min(1e-300)
    phi_a, phi_b = (torch.exp(-0.5 * z * z) / math.sqrt(2 * math.pi) for z in (a, b))
    return torch.log(mass).sum(1), (phi_a - phi_b) / (sd * mass)  # d C / d x_i over C


def obstacle_log_mass(x: torch.Tensor, obstacles: Sequence, periods, sd: torch.Tensor, erf=torch.erf
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """(log C(x) (B,), grad log C(x) (B, d)): C(x) the mass outside the obstacles of a Gaussian
    kernel centred at x with marginal widths sd, the product over the obstacles of each shape's
    `kernel_log_mass` (a box's exact, one minus the product of the marginal masses in its intervals;
    a ball's the flat face at its nearest point, moved for its curvature; docs/theory.md#kde-near-the-walls).
    periods: {state index: period}. erf: as in `box_log_mass`. Float64 in, float64 out."""
    B, d = x.shape
    logc = x.new_zeros(B)
    grad = x.new_zeros(B, d)
    for ob in obstacles:
        dims = list(ob.dims)
        lo_o, g_o = ob.kernel_log_mass(x[:, dims], sd[..., dims], periods, erf=erf)
        logc = logc + lo_o
        # one-hot columns, not an index assignment: a traced export keeps its batch dynamic
        grad = grad + g_o @ torch.eye(d, dtype=x.dtype, device=x.device)[dims]
    return logc, grad


def nonholonomic_score(kde: GaussianKDE, system, x: torch.Tensor, leave_one_out: bool = False) -> torch.Tensor:
    """(Y_1 log phat, ..., Y_m log phat) = G(x)^T grad log phat(x): (B, m)
    (docs/theory.md#kde-score-estimates)."""
    s = kde.score(x, leave_one_out=leave_one_out)
    G = system.inputs(x.to(s.dtype))
    return torch.einsum("bdm,bd->bm", G, s)


class _KernelLogSumExp(torch.autograd.Function):
    """log sum_j exp(A_b . P_j) for one block A (B, k), P (N, k), with a hand-written backward.

    The gradient of a log-sum-exp is its softmax, which the forward leaves in place of the
    logits: forward and backward are a matmul each plus a few in-place passes over one
    B x N block (which stays in cache), instead of autograd's chain of temporaries.
    """

    @staticmethod
    def forward(ctx, A, P, loo: bool):
        w = A @ P.T
        if loo:
            w.fill_diagonal_(float("-inf"))
        top = w.amax(1, keepdim=True)
        top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
        w.sub_(top).clamp_min_(_log_floor(w.dtype)).exp_()
        total = w.sum(1, keepdim=True)
        w.div_(total)
        ctx.save_for_backward(A, P, w)
        return (total.log() + top).squeeze(1)

    @staticmethod
    def backward(ctx, g):
        A, P, w = ctx.saved_tensors
        gw = w * g.unsqueeze(1)
        gA = gw @ P if ctx.needs_input_grad[0] else None
        gP = gw.T @ A if ctx.needs_input_grad[1] else None
        return gA, gP, None


def _batched_log_kde(queries: torch.Tensor, points: torch.Tensor, bandwidth: Bandwidth,
                     periodic: dict[int, float], loo: bool, memory_mb: float) -> torch.Tensor:
    """log phat of clouds points (S, N, d) at queries (S, B, d); per-cloud bandwidth (detached)."""
    S, N, d = points.shape
    B = queries.shape[1]
    if isinstance(bandwidth, str):
        h = bandwidth_factor(bandwidth, N, d)
        W = torch.stack([_whitening(points[s], periodic) for s in range(S)])  # (S, d, d)
    else:
        h = float(bandwidth)
        W = torch.eye(d, dtype=points.dtype, device=points.device).expand(S, d, d)
    per_idx = sorted(periodic)
    per_period = (torch.stack([W[:, i, i] * periodic[i] for i in per_idx], -1) if per_idx else None)
    zq = torch.bmm(queries, W.transpose(1, 2))
    zp = torch.bmm(points, W.transpose(1, 2))
    hs = torch.full((S,), h, dtype=points.dtype, device=points.device)
    logdet = torch.log(torch.abs(torch.diagonal(W, dim1=1, dim2=2))).sum(-1)  # (S,)
    n_eff = N - 1 if loo else N
    n_lin = d - len(per_idx)
    const = -math.log(n_eff) - 0.5 * n_lin * math.log(2 * math.pi * h * h) + logdet[:, None]
    if 2 * B * N * queries.element_size() <= memory_mb * 2**20:
        # one snapshot at a time: each B x N block stays in cache (Algorithm 1's hot path)
        aug = _Augmented(zq, zp, hs, per_idx, per_period)
        lse = torch.stack([_KernelLogSumExp.apply(aug.A[s], aug.P[s], loo) for s in range(S)])
        return lse + const - aug.log_norm[:, None]
    lse, _, log_norm = _kernel_sums(zq, zp, hs, per_idx, per_period, loo=loo, want_mean=False,
                                    memory_mb=memory_mb)
    return lse + const - log_norm[:, None]


def kde_kl(q_points: torch.Tensor, r_points: torch.Tensor, bandwidth: Bandwidth = "scott",
           periodic: Sequence[tuple[int, float]] = (), memory_mb: float = 256.0,
           nonnegative: bool = False) -> torch.Tensor:
    """KL(Q || R) ~ (1/N) sum_i [log qhat_loo(z_i) - log rhat(z_i)], z_i the points of Q.

    With `nonnegative`, (1/N) sum_i [w_i - 1 - log w_i], w_i = rhat(z_i) / qhat_loo(z_i): each term
    is >= 0 (w - 1 >= log w), and for exact densities its mean is KL (E_Q[R/Q] = 1), so the estimate
    cannot go below zero where the plain one can (docs/theory.md#metrics).
    Clouds (N, d) give a scalar; stacks (S, N, d) and (S, M, d) give (S,), one per snapshot.
    Each cloud gets its own bandwidth (rule or number), held fixed under differentiation.
    """
    batched = q_points.ndim == 3
    q = q_points if batched else q_points[None]
    r = r_points if batched else r_points[None]
    if q.shape[0] != r.shape[0] or q.shape[2] != r.shape[2]:
        raise ValueError(f"clouds must agree in snapshots and dimension, got {tuple(q_points.shape)} "
                         f"and {tuple(r_points.shape)}")
    per = _parse_periodic(periodic, q.shape[2])
    r = r.to(q.dtype)
    log_q = _batched_log_kde(q, q, bandwidth, per, True, memory_mb)
    log_r = _batched_log_kde(q, r, bandwidth, per, False, memory_mb)
    if nonnegative:
        log_w = log_r - log_q
        kl = (torch.expm1(log_w) - log_w).mean(-1)
    else:
        kl = (log_q - log_r).mean(-1)
    return kl if batched else kl[0]
