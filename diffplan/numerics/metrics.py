"""How close a particle cloud is to the target: distances, moments, target-set fractions.

Every function takes point clouds as (N, d) arrays (numpy or torch; computed in
float64). `periodic` is a tuple of (dim, period) pairs, as `kde.GaussianKDE`
takes it. How angles are handled:

- energy distance: pairwise differences of periodic coordinates are wrapped
  into [-period/2, period/2) (the distance on the flat torus), so it is exact;
- KDE KL: the KDE wraps its kernel differences the same way;
- sliced W2: it needs both clouds on one line, so both are unrolled into the
  window [c - period/2, c + period/2) around the reference cloud's circular
  mean c. Exact for a reference that is concentrated away from c +- period/2
  (every target worth reaching);
- moments (mean, covariance): where both clouds are concentrated in a periodic
  coordinate (mean resultant length >= 0.5), each is unrolled around its own
  circular mean and the mean difference wrapped into [-period/2, period/2): a
  cloud across the reference's antipode is not split; elsewhere both are
  unrolled around the reference's circular mean, one window for both (a
  near-uniform marginal has no mean of its own).

Energy distance convention (Szekely-Rizzo, no square root):

    D(X, Y) = 2 E|X - Y| - E|X - X'| - E|Y - Y'|

estimated by default with V-statistics, i.e. the energy distance between the
two empirical measures: never negative and exactly 0 for identical clouds,
biased upwards by about E|X-X'|/n + E|Y-Y'|/m; `unbiased=True` uses
U-statistics for the within-cloud terms (unbiased, may be slightly negative).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..problem.model import Domain

__all__ = [
    "Periodic", "restrict_periodic", "circular_mean", "unroll", "energy_distance", "sliced_w2",
    "is_degenerate", "kde_kl_estimate", "mean_error", "cov_error", "DISTANCES", "distribution_metrics",
    "ratio", "target_set_metrics", "problem_periodic", "inside_obstacle", "outside_domain",
    "compare_to_target", "moments", "component_labels", "component_shares", "component_stats",
]

Periodic = Sequence[tuple[int, float]]

# A cloud whose covariance has an eigenvalue below this (relative to its trace)
# has no density to estimate: KDE KL against it is reported as null.
_DEGENERATE_REL = 1e-10


def _as_np(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"expected a point cloud of shape (N, d), got shape {x.shape}")
    return x


def _periods_vector(d: int, periodic: Periodic) -> np.ndarray:
    """(d,) with the period of each periodic coordinate and 0 elsewhere."""
    p = np.zeros(d)
    for dim, period in periodic:
        p[int(dim)] = float(period)
    return p


def restrict_periodic(periodic: Periodic, dims: Sequence[int]) -> tuple[tuple[int, float], ...]:
    """The periodic pairs of a sub-cloud x[:, dims], renumbered."""
    where = {int(d): k for k, d in enumerate(dims)}
    return tuple((where[int(d)], float(p)) for d, p in periodic if int(d) in where)


def circular_mean(x: Any, period: float, lower: float = 0.0) -> float:
    """Mean of a periodic coordinate (the angle of the mean unit vector)."""
    a = 2.0 * math.pi * (_as_np(x)[:, 0] - lower) / period
    return lower + period * math.atan2(np.sin(a).mean(), np.cos(a).mean()) / (2.0 * math.pi)


def unroll(x: Any, periodic: Periodic, centres: dict[int, float]) -> np.ndarray:
    """Periodic coordinates mapped into [c - period/2, c + period/2) (see the module doc)."""
    x = _as_np(x).copy()
    for dim, period in periodic:
        c = centres[int(dim)]
        x[:, dim] = c + (x[:, dim] - c + period / 2.0) % period - period / 2.0
    return x


def _unroll_pair(x: np.ndarray, y: np.ndarray, periodic: Periodic) -> tuple[np.ndarray, np.ndarray]:
    if not periodic:
        return x, y
    centres = {int(d): circular_mean(y[:, [d]], p) for d, p in periodic}
    return unroll(x, periodic, centres), unroll(y, periodic, centres)


# ------------------------------------------------------------------ distances
def _pairwise_distance_sum(a: np.ndarray, b: np.ndarray, periods: np.ndarray,
                           chunk_elems: int) -> float:
    """sum_{i,j} |a_i - b_j| with wrapped periodic differences, in row chunks.

    Linear coordinates go through torch.cdist (exact mode: identical points give
    exactly 0); each periodic coordinate adds its wrapped squared difference.
    """
    import torch

    per = [j for j in range(a.shape[1]) if periods[j] > 0]
    lin = [j for j in range(a.shape[1]) if periods[j] <= 0]
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    a_lin, b_lin = ta[:, lin].contiguous(), tb[:, lin].contiguous()
    rows = max(1, chunk_elems // max(1, b.shape[0]))
    total = 0.0
    for s in range(0, a.shape[0], rows):
        if per:
            d2 = (torch.cdist(a_lin[s:s + rows], b_lin, compute_mode="donot_use_mm_for_euclid_dist") ** 2
                  if lin else torch.zeros(min(rows, a.shape[0] - s), b.shape[0], dtype=ta.dtype))
            for j in per:
                diff = ta[s:s + rows, j, None] - tb[None, :, j]
                d2 = d2 + (diff - periods[j] * torch.round(diff / periods[j])) ** 2
            total += float(d2.sqrt().sum())
        else:
            total += float(torch.cdist(a_lin[s:s + rows], b_lin,
                                       compute_mode="donot_use_mm_for_euclid_dist").sum())
    return total


def energy_distance(x: Any, y: Any, *, periodic: Periodic = (), unbiased: bool = False,
                    chunk_elems: int = 1 << 22) -> float:
    """2 E|X-Y| - E|X-X'| - E|Y-Y'| between two clouds (see the module doc).

    Computed in chunks of `chunk_elems` pairs, so 10^4 x 10^4 points need
    ~32 MB at a time.
    """
    x, y = _as_np(x), _as_np(y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"clouds of different dimension: {x.shape[1]} and {y.shape[1]}")
    per = _periods_vector(x.shape[1], periodic)
    n, m = len(x), len(y)
    xy = _pairwise_distance_sum(x, y, per, chunk_elems) / (n * m)
    xx = _pairwise_distance_sum(x, x, per, chunk_elems)
    yy = _pairwise_distance_sum(y, y, per, chunk_elems)
    if unbiased:
        xx, yy = xx / max(1, n * (n - 1)), yy / max(1, m * (m - 1))
    else:
        xx, yy = xx / (n * n), yy / (m * m)
    return 2.0 * xy - xx - yy


def sliced_w2(x: Any, y: Any, *, projections: int = 128, seed: int = 0,
              periodic: Periodic = ()) -> float:
    """Sliced Wasserstein-2: sqrt of the mean over random directions of W2^2 of the projections.

    The directions are uniform on the sphere, drawn from `seed`. Each 1-D W2 compares
    quantiles at the levels (k + 1/2)/K, K = max(N, M) (exact sorting when N = M).
    For a pure shift mu this is |mu| / sqrt(d).
    """
    x, y = _as_np(x), _as_np(y)
    x, y = _unroll_pair(x, y, periodic)
    d = x.shape[1]
    dirs = np.random.default_rng(seed).standard_normal((projections, d))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    px, py = x @ dirs.T, y @ dirs.T
    if len(px) == len(py):
        qx, qy = np.sort(px, axis=0), np.sort(py, axis=0)
    else:
        levels = (np.arange(max(len(px), len(py))) + 0.5) / max(len(px), len(py))
        qx = np.quantile(px, levels, axis=0)
        qy = np.quantile(py, levels, axis=0)
    return float(np.sqrt(np.mean((qx - qy) ** 2)))


def is_degenerate(y: Any) -> bool:
    """True when the cloud has (numerically) no density: a Dirac, a line, ..."""
    y = _as_np(y)
    if len(y) < y.shape[1] + 1:
        return True
    ev = np.linalg.eigvalsh(np.atleast_2d(np.cov(y, rowvar=False)))
    return bool(ev.min() <= _DEGENERATE_REL * max(ev.sum(), 1e-300))


def kde_kl_estimate(q: Any, r: Any, *, periodic: Periodic = (),
                    bandwidth: Any = "scott", nonnegative: bool = False) -> float | None:
    """The paper's KL(Q || R) estimate (1/N) sum_i log qhat_loo(z_i) - log rhat(z_i); with
    `nonnegative`, the mean of w - 1 - log w, w = rhat / qhat_loo (`kde.kde_kl`), never below 0.

    None when either cloud is degenerate (e.g. Dirac targets): the KL is then
    infinite or undefined, and a KDE of it would only measure the bandwidth.
    """
    import torch

    from .kde import kde_kl

    q, r = _as_np(q), _as_np(r)
    if is_degenerate(q) or is_degenerate(r):
        return None
    kw: dict[str, Any] = {"bandwidth": bandwidth, "nonnegative": nonnegative}
    if periodic:
        kw["periodic"] = tuple(periodic)
    value = float(kde_kl(torch.from_numpy(q), torch.from_numpy(r), **kw))
    return value if math.isfinite(value) else None


CONCENTRATED = 0.5  # mean resultant length from which a periodic marginal has a mean worth its own window


def _resultant(z: np.ndarray, period: float) -> float:
    a = 2.0 * math.pi * z / period
    return float(np.hypot(np.cos(a).mean(), np.sin(a).mean()))


def _own_windows(x: np.ndarray, y: np.ndarray, periodic: Periodic) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Both clouds unrolled for their moments, and the periodic coordinates unrolled apart. Where
    both clouds are concentrated in a periodic coordinate (mean resultant length >= CONCENTRATED),
    each is unrolled around its own circular mean: a cloud across the other's antipode (a start blob
    on the far side of a torus) is not split by the other's window. Elsewhere both are unrolled
    around the reference's circular mean, one window for both: a near-uniform marginal (the heading
    on a ring) has no mean of its own, and two windows would cut it in two places."""
    if not periodic:
        return x, y, []
    apart = [int(d) for d, p in periodic
             if min(_resultant(x[:, int(d)], p), _resultant(y[:, int(d)], p)) >= CONCENTRATED]
    ref = {int(d): circular_mean(y[:, [d]], p) for d, p in periodic}
    cx = {d: (circular_mean(x[:, [d]], p) if int(d) in apart else ref[int(d)]) for d, p in periodic}
    return unroll(x, periodic, cx), unroll(y, periodic, ref), apart


def mean_error(x: Any, y: Any, *, periodic: Periodic = ()) -> float:
    """|mean(X) - mean(Y)|, Euclidean; where both clouds are concentrated in a periodic coordinate
    its difference is that of their circular means, wrapped into [-period/2, period/2)
    (`_own_windows`)."""
    x, y, apart = _own_windows(_as_np(x), _as_np(y), periodic)
    diff = x.mean(0) - y.mean(0)
    for dim, period in periodic:
        if int(dim) in apart:
            diff[dim] = (diff[dim] + period / 2.0) % period - period / 2.0
    return float(np.linalg.norm(diff))


def cov_error(x: Any, y: Any, *, periodic: Periodic = ()) -> float | None:
    """||Cov X - Cov Y||_F / ||Cov Y||_F; None when Cov Y = 0 (a single Dirac). The clouds unrolled
    as `_own_windows` does."""
    x, y, _ = _own_windows(_as_np(x), _as_np(y), periodic)
    cx = np.atleast_2d(np.cov(x, rowvar=False))
    cy = np.atleast_2d(np.cov(y, rowvar=False))
    den = np.linalg.norm(cy)
    if den == 0.0:
        return None
    return float(np.linalg.norm(cx - cy) / den)


# Names of the distances `distribution_metrics` returns, and the key their
# controlled / uncontrolled ratio goes under (energy_distance -> energy_ratio).
DISTANCES = {
    "energy_distance": "energy_ratio",
    "sliced_w2": "sliced_w2_ratio",
    "kl": "kl_ratio",
    "mean_error": "mean_error_ratio",
    "cov_error": "cov_error_ratio",
}


def distribution_metrics(x: Any, y: Any, *, periodic: Periodic = (), seed: int = 0,
                         bandwidth: Any = "scott") -> dict[str, float | None]:
    """Every distance in `DISTANCES` between cloud x and reference cloud y."""
    x, y = _as_np(x), _as_np(y)
    return {
        "energy_distance": energy_distance(x, y, periodic=periodic),
        "sliced_w2": sliced_w2(x, y, seed=seed, periodic=periodic),
        "kl": kde_kl_estimate(x, y, periodic=periodic, bandwidth=bandwidth),
        "mean_error": mean_error(x, y, periodic=periodic),
        "cov_error": cov_error(x, y, periodic=periodic),
    }


def ratio(value: float | None, baseline: float | None) -> float | None:
    if value is None or baseline is None or baseline == 0.0:
        return None
    return float(value / baseline)


# ------------------------------------------------------------------ target set
def _wrapped_difference(x: np.ndarray, mean, periods: np.ndarray) -> np.ndarray:
    """x - mean, each periodic coordinate (period > 0 in `periods`, (d,)) its nearest image."""
    diff = x - np.asarray(mean, dtype=float)
    wrap = periods > 0
    diff[:, wrap] -= periods[wrap] * np.round(diff[:, wrap] / periods[wrap])
    return diff


def _component_membership(x: np.ndarray, mean: np.ndarray, cov: np.ndarray, level: float,
                          radius: float, periods: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside, distance) for one Gaussian component; a Dirac (cov = 0) is a ball of `radius`.

    Inside: Mahalanobis^2 <= chi2 quantile on the covariance's range, and within
    `radius` across its null space (so degenerate covariances still make sense).
    """
    diff = _wrapped_difference(x, mean, periods)
    ev, vec = np.linalg.eigh(cov)
    tol = 1e-12 * max(ev.max(initial=0.0), 1e-300)
    rng = ev > tol
    proj = diff @ vec
    null_dist = np.linalg.norm(proj[:, ~rng], axis=1)
    if rng.any():
        from scipy.stats import chi2

        maha2 = (proj[:, rng] ** 2 / ev[rng]).sum(1)
        inside = (maha2 <= chi2.ppf(level, int(rng.sum()))) & (null_dist <= radius)
    else:
        inside = null_dist <= radius
    return inside, np.linalg.norm(diff, axis=1)


def target_set_metrics(problem, x: Any, *, dirac_radius: float, level: float = 0.95) -> dict[str, Any]:
    """Fraction of a cloud inside the target set (the target kind's `target_set`).

    A Gaussian component's set is its `level` ellipsoid (chi2 quantile), a Dirac
    component's the ball of `dirac_radius`; a uniform target's is its box; a
    samples target has none (None).
    """
    x = _as_np(x)
    periods = _periods_vector(x.shape[1], problem_periodic(problem))

    def member(mean, cov):
        return _component_membership(x.copy(), np.array(mean), np.array(cov), level, dirac_radius, periods)

    return problem.target.target_set(x, member, dirac_radius)


def component_shares(problem, x: Any) -> list[float] | None:
    """The share of a cloud at each component of a mixture target of two or more Gaussian
    components (every one with a density), each point counted at the component of the largest
    weighted density, log w_k + log N(x; m_k, C_k), its periodic differences wrapped; None for any
    other target (a Dirac has no density: `dirac_fraction` counts those). A fresh target sample
    scores the weights up to the components' overlap (docs/theory.md#rollout-diagnostics)."""
    stats = component_stats(problem, x)
    return None if stats is None else stats["share"]


def _assigned(problem, x: Any) -> tuple[np.ndarray, list[np.ndarray]] | None:
    """(labels (N,), each component's wrapped differences x - m_k (N, d)), or None where the
    target has no separate modes (`separate_modes`) or the cloud is empty."""
    modes = problem.target.separate_modes()
    x = _as_np(x)
    if modes is None or len(x) == 0:
        return None
    periods = _periods_vector(x.shape[1], problem_periodic(problem))
    scores, diffs = [], []
    for w, m, c in zip(*modes):
        diff = _wrapped_difference(x, m, periods)
        chol = np.linalg.cholesky(np.array(c, dtype=float))
        z = np.linalg.solve(chol, diff.T)
        scores.append(math.log(w) - np.log(np.diag(chol)).sum() - 0.5 * (z ** 2).sum(0))
        diffs.append(diff)
    return np.argmax(np.stack(scores), 0), diffs


def component_labels(problem, x: Any) -> np.ndarray | None:
    """(N,) the component of the largest weighted density at each point (`component_shares`), or
    None where the target is not a mixture of two or more Gaussian components with densities."""
    got = _assigned(problem, x)
    return None if got is None else got[0]


def component_stats(problem, x: Any) -> dict[str, Any] | None:
    """The share of the cloud at each component (`component_shares`) and, per component, the
    variance of each coordinate of the points counted at it (periodic differences to the
    component's mean wrapped; None for a component with fewer than two points):
    {"share": (K,), "variance": (K, d)}; None where the target has no separate modes."""
    got = _assigned(problem, x)
    if got is None:
        return None
    k, diffs = got
    share = [float((k == j).mean()) for j in range(len(diffs))]
    variance = [[float(v) for v in diffs[j][k == j].var(0, ddof=1)] if (k == j).sum() >= 2 else None
                for j in range(len(diffs))]
    return {"share": share, "variance": variance}


def problem_periodic(problem) -> tuple[tuple[int, float], ...]:
    """The problem's periodic coordinates as (dim, period) pairs."""
    return Domain.periods(problem.domain)


def inside_obstacle(problem, x: Any) -> np.ndarray:
    """(N,) bool: the point lies inside some obstacle (open sets, as in `problem.py`)."""
    x = _as_np(x)
    hit = np.zeros(len(x), dtype=bool)
    for ob in problem.obstacles:
        hit |= ob.contains(x[:, list(ob.dims)])
    return hit


def outside_domain(problem, x: Any, *, tol: float = 1e-9) -> np.ndarray:
    """(N,) bool: the point lies outside the domain box (periodic coordinates exempt)."""
    x = _as_np(x)
    dom = problem.domain
    if not dom.bounded:
        return np.zeros(len(x), dtype=bool)
    keep = [i for i in range(x.shape[1]) if i not in dom.periodic]
    lo, hi = np.array(dom.lower)[keep], np.array(dom.upper)[keep]
    sub = x[:, keep]
    return np.any((sub < lo - tol) | (sub > hi + tol), axis=1)


# ------------------------------------------------------------------ all at once
def compare_to_target(problem, terminal: Any, start: Any, target: Any, *, plot_dims: Sequence[int],
                      dirac_radius: float, seed: int = 0, bandwidth: Any = "scott") -> dict[str, Any]:
    """The flat metrics dict: every distance of the terminal cloud and of the start to the target.

    Keys: for each distance D in `DISTANCES`: D, D_start and its ratio (e.g.
    energy_distance, energy_distance_start, energy_ratio); the three distances
    distances again on the plot coordinates with a `_plot` suffix
    (energy_ratio_plot, cov_error_plot, ...); the target-set fractions (in_target,
    in_target_start, dirac_*); for a mixture of Gaussians component_share (and _start),
    component_weight and component_variance; in_obstacle_final, outside_domain_final.
    """
    terminal, start, target = _as_np(terminal), _as_np(start), _as_np(target)
    periodic = problem_periodic(problem)
    out: dict[str, Any] = {}
    end = distribution_metrics(terminal, target, periodic=periodic, seed=seed, bandwidth=bandwidth)
    base = distribution_metrics(start, target, periodic=periodic, seed=seed, bandwidth=bandwidth)
    for name, ratio_name in DISTANCES.items():
        out[name] = end[name]
        out[f"{name}_start"] = base[name]
        out[ratio_name] = ratio(end[name], base[name])
    dims = list(plot_dims)
    pp = restrict_periodic(periodic, dims)
    end = distribution_metrics(terminal[:, dims], target[:, dims], periodic=pp, seed=seed, bandwidth=bandwidth)
    base = distribution_metrics(start[:, dims], target[:, dims], periodic=pp, seed=seed, bandwidth=bandwidth)
    for name, ratio_name in DISTANCES.items():
        out[f"{name}_plot"] = end[name]
        out[f"{name}_start_plot"] = base[name]
        out[f"{ratio_name}_plot"] = ratio(end[name], base[name])
    for key, value in target_set_metrics(problem, terminal, dirac_radius=dirac_radius).items():
        out[key] = value
    for key, value in target_set_metrics(problem, start, dirac_radius=dirac_radius).items():
        if key != "dirac_weight":
            out[f"{key}_start"] = value
    stats = component_stats(problem, terminal)
    if stats is not None:
        out["component_share"] = stats["share"]
        out["component_share_start"] = component_shares(problem, start)
        out["component_weight"] = [float(w) for w in problem.target.weights]
        out["component_variance"] = stats["variance"]
    out["in_obstacle_final"] = float(inside_obstacle(problem, terminal).mean())
    out["outside_domain_final"] = float(outside_domain(problem, terminal).mean())
    return out


def moments(x: Any, *, periodic: Periodic = (), centres: dict[int, float] | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """(mean (d,), covariance (d, d)); periodic coordinates unrolled around `centres`."""
    x = _as_np(x)
    if periodic:
        centres = centres or {int(d): circular_mean(x[:, [d]], p) for d, p in periodic}
        x = unroll(x, periodic, centres)
    return x.mean(0), np.atleast_2d(np.cov(x, rowvar=False))
