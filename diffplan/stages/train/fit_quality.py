"""Is the training good? (docs/theory.md#is-the-score-fit-good)

`score` (Algorithm 2): after the fit, the relative error E|s_theta - s|^2 / E|s|^2 of the network
against its KDE targets s, in the per-snapshot normalised units the loss uses, on the held-out
points and on as many training points, overall and per band of forward time (early, middle,
late thirds of [0, T]). Against it, the targets' own noise (`floor` in the meta): the variance
of the KDE score over the particle draw, measured on `FLOOR_POINTS` held-out points as
E|s_A - s_B|^2 / 4 over the two halves A, B of the snapshot's particles, each a KDE with the
whole cloud's kernel (a half's variance is twice the whole's). A network that learns the KDE's
mean field has about that error; it can go below it, since given the particles the targets are
a smooth function of x. The excess held-out - floor is the share of the targets' square the
network misses beyond their noise; above `FIT_THRESHOLD` in any band the fit is poor: overfitting when
the training error is below `OVERFIT_RATIO` of the held-out one, else underfitting.

`kl` (Algorithm 1): from the validation losses, the share of the whole improvement made in the
last `TAIL` of the learning-rate time (above `STILL_FALLING`: not converged) and the final
loss against the best (above the best by `RISE` of the improvement: rising); a non-finite
validation loss is a NumericalError.

Neither changes the training's numbers: they only read the fitted network and the targets.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np
import torch

from ...errors import NumericalError
from ...numerics.kde import GaussianKDE
from .loop import _lr_at

__all__ = ["FIT_THRESHOLD", "OVERFIT_RATIO", "FLOOR_POINTS", "BANDS", "TAIL", "STILL_FALLING", "RISE",
           "time_bands", "target_noise", "normalised_noise", "measure_score_fit", "score_fit_warning", "lr_time",
           "measure_convergence", "convergence_warning"]

FIT_THRESHOLD = 0.25  # held-out error minus noise above this in any band: a poor fit (calibration: docs/theory.md)
OVERFIT_RATIO = 0.5  # training error below this share of the held-out error: overfitting
FLOOR_POINTS = 2000  # held-out points where the targets' noise is measured (all of it: 1-3% of the train stage)
BANDS = ("early", "middle", "late")  # thirds of the forward time [0, T]
TAIL = 0.2  # the last fifth of the learning-rate time (cosine schedule: the last half of the epochs)
STILL_FALLING = 0.1  # more than this share of the improvement in the tail: not converged
RISE = 0.5  # the final loss above the best by this share of the improvement: the loss is rising


def time_bands(times: np.ndarray) -> np.ndarray:
    """The band (0 early, 1 middle, 2 late) of every snapshot: its third of [0, T] in forward time."""
    t = np.asarray(times, dtype=float)
    T = float(t[-1]) if t[-1] > 0 else 1.0
    return np.clip(np.floor(len(BANDS) * t / T), 0, len(BANDS) - 1).astype(int)


def _deconvolved(s: torch.Tensor, kde: GaussianKDE, deconvolve: bool) -> torch.Tensor:
    """The targets' Gaussian deconvolution factor 1 + h^2 for a rule bandwidth (score_targets)."""
    return s * (1.0 + kde.h ** 2) if deconvolve and isinstance(kde.bandwidth, str) else s


def target_noise(system, particles: np.ndarray, points: list[tuple[int, np.ndarray, np.ndarray]], *,
                 bandwidth, periodic, memory_mb: float, bandwidth_scale: float, deconvolve: bool = True,
                 device: str = "cpu", modes: np.ndarray | None = None) -> list[np.ndarray]:
    """The KDE targets' noise variance at given points: per point |s_A - s_B|^2 / 4, s_A and s_B
    the nonholonomic KDE scores of the even and odd particles of the snapshot with the whole
    cloud's kernel (a point that is a particle is left out of its own half).

    Args:
        system: the compiled system (G for the nonholonomic score).
        particles: the forward snapshots (K, N, d).
        points: per snapshot (k, indices of particles, other points (M, d)).
        bandwidth, periodic, memory_mb, bandwidth_scale: the KDE's settings (train options).
        deconvolve: multiply by 1 + h^2 as the targets do.
        device: the torch device.
        modes: (N,) the particles' mixture components, as the targets' kernel is whitened within
            them (`score.kde_groups`), or None.

    Returns:
        Per entry of `points`, the noise variance of each output (particles first, then the other
        points), (n, m).
    """
    out = []
    for k, js, extra in points:
        pts = torch.as_tensor(np.array(particles[k]), dtype=torch.float32, device=device)
        full = GaussianKDE(pts, bandwidth=bandwidth, periodic=periodic, memory_mb=memory_mb, scale=bandwidth_scale,
                           groups=None if modes is None else torch.as_tensor(modes))
        n = pts.shape[0]
        is_query = np.zeros(n, dtype=bool)
        is_query[js] = True
        diffs, at = [], []
        for parity in (0, 1):
            own = js[js % 2 == parity]  # queries in this half: first, so leave-one-out drops them
            rest = np.flatnonzero((np.arange(n) % 2 == parity) & ~is_query)
            other = np.flatnonzero(np.arange(n) % 2 != parity)
            mine = GaussianKDE(pts[np.concatenate([own, rest])], kernel_of=full, memory_mb=memory_mb)
            theirs = GaussianKDE(pts[other], kernel_of=full, memory_mb=memory_mb)
            if len(own):
                q = pts[own]
                diffs.append(mine.score(q, leave_one_out=True) - theirs.score(q))
                at.append(q)
            if parity == 0 and len(extra):
                q = torch.as_tensor(np.asarray(extra), dtype=torch.float32, device=device)
                diffs.append(mine.score(q) - theirs.score(q))
                at.append(q)
        if not at:
            out.append(np.zeros((0, system.m)))
            continue
        x = torch.cat(at).double()
        d = _deconvolved(torch.cat(diffs).double(), full, deconvolve)
        g = torch.einsum("bdm,bd->bm", system.inputs(x), d)
        out.append((g.square() / 4.0).cpu().numpy())
    return out


def normalised_noise(system, particles: np.ndarray, queries: np.ndarray | None, per_snapshot: int, fit: int,
                     scale: np.ndarray, opts, periodic, device: str = "cpu",
                     modes: np.ndarray | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """Flat sample indices -> the targets' noise variance there in the normalised units of the
    loss, sum_i var(s_i) / sigma_{k,i}^2: (n,). Sample j of snapshot k is particle j for j < fit,
    else extra query j - fit.

    Args:
        system: the compiled system.
        particles: the forward snapshots (K, N, d), all N particles (the KDE's).
        queries: the extra queries (K, M, d), or None.
        per_snapshot: fit + M.
        fit: the particles per snapshot with targets (train.fit_particles or N).
        scale: the per-snapshot, per-output target scale sigma (K, m).
        opts: the train options (bandwidth, bandwidth_scale, kde_memory_mb).
        periodic: the problem's periodic coordinates, (index, period) pairs.
        device: the torch device.
        modes: (N,) the particles' mixture components (`target_noise`), or None.

    Returns:
        The function.
    """
    def noise(flat: np.ndarray) -> np.ndarray:
        flat = np.asarray(flat)
        k_of, j_of = flat // per_snapshot, flat % per_snapshot
        groups, where = [], []
        for k in np.unique(k_of):
            pos = np.flatnonzero(k_of == k)
            part, extra = pos[j_of[pos] < fit], pos[j_of[pos] >= fit]
            q = queries[k, j_of[extra] - fit] if len(extra) else np.zeros((0, particles.shape[2]))
            groups.append((int(k), j_of[part], q))
            where.append(np.concatenate([part, extra]))
        var = target_noise(system, particles, groups, bandwidth=opts.bandwidth, periodic=periodic,
                           memory_mb=opts.kde_memory_mb, bandwidth_scale=opts.bandwidth_scale, device=device,
                           modes=modes)
        out = np.empty(len(flat))
        for (k, _, _), pos, v in zip(groups, where, var):
            out[pos] = (v / np.asarray(scale[k], dtype=np.float64) ** 2).sum(-1)
        return out

    return noise


def _ratio(num: np.ndarray, den: np.ndarray) -> float | None:
    s = float(np.sum(den))
    return float(np.sum(num) / s) if s > 0 else None


def _per_band(num: np.ndarray, den: np.ndarray, band: np.ndarray) -> dict[str, float | None]:
    return {name: (_ratio(num[band == b], den[band == b]) if np.any(band == b) else None)
            for b, name in enumerate(BANDS)}


def _excess(held_out: float | None, floor: float | None) -> float | None:
    """held-out - floor (0 when below): the share of the targets' square the network misses
    beyond their noise. Not divided by the signal's share 1 - floor: where the targets are
    mostly noise that would magnify the noise estimate's own error."""
    if held_out is None or floor is None:
        return None
    return max(0.0, held_out - floor)


def measure_score_fit(predict: Callable[[torch.Tensor], torch.Tensor], Y: torch.Tensor, times: np.ndarray,
                      per_snapshot: int, val_idx: torch.Tensor, train_idx: torch.Tensor,
                      noise: Callable[[np.ndarray], np.ndarray], *, floor_points: int = FLOOR_POINTS) -> dict[str, Any]:
    """The train meta's "fit" for `score` (docs/theory.md#is-the-score-fit-good).

    Args:
        predict: flat sample indices (n,) -> the network's normalised output there (n, m).
        Y: the normalised targets, flat (K * per_snapshot, m).
        times: the snapshot times (K,).
        per_snapshot: samples per snapshot (the flat index is k * per_snapshot + j).
        val_idx: the held-out flat indices (empty when train.val_fraction is 0).
        train_idx: the training flat indices.
        noise: flat indices (n,) -> the targets' noise variance there, normalised (n,).
        floor_points: how many held-out points measure the noise floor.

    Returns:
        held_out, train, floor, excess (overall and per band of `BANDS`), gap_ratio (train /
        held-out), threshold, the verdict (good, underfitting, overfitting; None without held-out
        points), points counted and a definition.
    """
    band_of = time_bands(times)
    held = val_idx if len(val_idx) else train_idx[:0]
    tr = train_idx[:len(held) or 50_000]  # as many training points as held-out ones

    def errors(idx):
        with torch.no_grad():
            e = (predict(idx) - Y[idx]).double().square().sum(-1).cpu().numpy()
        y = Y[idx].double().square().sum(-1).cpu().numpy()
        return e, y, band_of[(idx // per_snapshot).cpu().numpy()]

    e_tr, y_tr, b_tr = errors(tr)
    train = {"overall": _ratio(e_tr, y_tr), **_per_band(e_tr, y_tr, b_tr)}
    if not len(held):
        return {"verdict": None, "reason": "train.val_fraction is 0: no held-out points", "train": train,
                "threshold": FIT_THRESHOLD}
    e_v, y_v, b_v = errors(held)
    held_out = {"overall": _ratio(e_v, y_v), **_per_band(e_v, y_v, b_v)}
    f_idx = held[:floor_points].cpu().numpy()
    f_noise, f_y, f_band = noise(f_idx), y_v[:len(f_idx)], b_v[:len(f_idx)]
    floor = {"overall": _ratio(f_noise, f_y), **_per_band(f_noise, f_y, f_band)}
    excess = {k: _excess(held_out[k], floor[k]) for k in held_out}
    worst = max((b for b in BANDS if excess[b] is not None), key=lambda b: excess[b], default=None)
    gap_ratio = (train["overall"] / held_out["overall"]) if held_out["overall"] else None
    poor = worst is not None and excess[worst] > FIT_THRESHOLD
    overfit = gap_ratio is not None and gap_ratio < OVERFIT_RATIO
    verdict = ("overfitting" if overfit else "underfitting") if poor else "good"
    return {
        "held_out": held_out, "train": train, "floor": floor, "excess": excess, "worst_band": worst,
        "gap_ratio": gap_ratio, "threshold": FIT_THRESHOLD, "overfit_ratio": OVERFIT_RATIO, "verdict": verdict,
        "points": {"held_out": int(len(held)), "train": int(len(tr)), "floor": int(len(f_idx))},
        "definition": ("relative error E|s_theta - s|^2 / E|s|^2 against the KDE targets s (per-snapshot "
                       "normalised); floor: the targets' noise, E|s_A - s_B|^2 / 4 over two halves of the "
                       "particles; excess: held-out - floor; bands: thirds of [0, T] in "
                       f"forward time; poor when the excess of a band is above {FIT_THRESHOLD:g}, overfitting "
                       f"when the training error is then below {OVERFIT_RATIO:g} of the held-out one"),
    }


def score_fit_warning(fit: dict[str, Any] | None, settings: dict[str, Any], label: str = "train",
                      keys: str = "train") -> str | None:
    """The one- or two-line warning for a poor score fit, None when good or unknown."""
    if not fit or fit.get("verdict") not in ("underfitting", "overfitting"):
        return None
    band = fit["worst_band"]
    what = (f"{label}: the score network fits its KDE targets poorly ({fit['verdict']}): held-out error "
            f"{fit['held_out'][band]:.2g} in the {band} third of the forward time against the targets' own noise of "
            f"{fit['floor'][band]:.2g} (excess {fit['excess'][band]:.2g}, threshold {fit['threshold']:g}; "
            f"training error {fit['train'][band]:.2g}).")
    def now(key: str) -> str:  # the setting's value, where the caller knows it
        v = settings.get(key)
        return "" if v is None else f" (now {list(v) if isinstance(v, (list, tuple)) else v})"

    # keys "train.score": a kl warm start's own options (its train.epochs is the fine-tune's too); the
    # network's width is the fine-tune's network's, train.hidden either way
    if fit["verdict"] == "overfitting":
        how = (f"more data: raise forward.particles, {keys}.fit_particles or {keys}.extra_queries"
               f"{now('extra_queries')}, or fewer {keys}.epochs{now('epochs')}")
    else:
        how = f"train longer or wider: raise {keys}.epochs{now('epochs')} or widen train.hidden{now('hidden')}"
    return f"warning: {what}\n  To fit better, {how}."


def lr_time(opts, epochs: np.ndarray) -> np.ndarray:
    """sum of lr(k) / lr for k < epoch, at each epoch: the optimiser's progress, in which a
    loss falling at an even pace looks even under any schedule (the cosine one slows the
    epochs near the end to 2% of the rate)."""
    last = int(np.max(epochs)) if len(epochs) else 0
    cum = np.concatenate([[0.0], np.cumsum([_lr_at(opts, k) / opts.lr for k in range(last)])])
    return cum[np.asarray(epochs, dtype=int)]


def measure_convergence(history: list[dict[str, Any]], opts, label: str = "train") -> dict[str, Any]:
    """The train meta's "convergence" for `kl`, from the validation losses of the history.

    Args:
        history: the loop's {epoch, train, val} evaluations, the untrained loss first.
        opts: the train options (lr, lr_schedule, epochs: the schedule).
        label: what a NumericalError names.

    Returns:
        tail_share (the share of the improvement made in the last `TAIL` of the learning-rate
        time), rise (the final loss above the best, in units of the improvement), the verdict
        (converged, still_falling, rising; None when nothing improved or too short a history).

    Raises:
        NumericalError: when a validation loss is not finite.
    """
    vals = [(int(h["epoch"]), float(h["val"])) for h in history]
    bad = [(e, v) for e, v in vals if not math.isfinite(v)]
    if bad:
        raise NumericalError(f"{label}: the validation loss is {bad[0][1]} at epoch {bad[0][0]}: the rollout of the "
                             f"network diverged; try a smaller train.lr (now {opts.lr:g})")
    out: dict[str, Any] = {"tail": TAIL, "still_falling": STILL_FALLING, "rise_threshold": RISE}
    if len(vals) < 3:
        return {**out, "verdict": None, "reason": "fewer than 3 evaluations"}
    e = np.array([v[0] for v in vals])
    v = np.array([v[1] for v in vals])
    improvement = v[0] - v.min()
    if not improvement > 0:
        return {**out, "verdict": None, "reason": "the loss never fell below the untrained one"}
    s = lr_time(opts, e)
    tail = s > (1.0 - TAIL) * s[-1]
    before = v[~tail].min()
    tail_share = float(max(0.0, before - v[tail].min()) / improvement) if tail.any() else 0.0
    rise = float((v[-1] - v.min()) / improvement)
    verdict = "rising" if rise > RISE else "still_falling" if tail_share > STILL_FALLING else "converged"
    return {**out, "verdict": verdict, "tail_share": tail_share, "rise": rise, "improvement": float(improvement),
            "best": float(v.min()), "final": float(v[-1]), "tail_from_epoch": int(e[tail][0]) if tail.any() else None}


def convergence_warning(conv: dict[str, Any] | None, settings: dict[str, Any], label: str = "train") -> str | None:
    """The one- or two-line warning for a kl loss that has not converged, None when it has or unknown.
    It names the `kl` block's keys, which set Algorithm 1's own epochs and rate whether or not it is
    warm-started (warm-started, `train.epochs` and `train.lr` set the score fit's too)."""
    if not conv or conv.get("verdict") not in ("still_falling", "rising"):
        return None
    if conv["verdict"] == "still_falling":
        return (f"warning: {label}: the kl loss is still falling: the epochs from {conv['tail_from_epoch']} on (the "
                f"last {conv['tail']:.0%} of the learning-rate time) made {conv['tail_share']:.0%} of its improvement "
                f"(threshold {conv['still_falling']:.0%}).\n"
                f"  Raise train.kl.epochs (now {settings.get('epochs')}).")
    return (f"warning: {label}: the kl loss is rising at the end: the final loss is above the best by "
            f"{conv['rise']:.0%} of the improvement (threshold {conv['rise_threshold']:.0%}; the best network "
            f"is kept).\n  Lower train.kl.lr (now {settings.get('lr')}).")
