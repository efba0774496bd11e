"""Does the forward law reach p_n? (docs/theory.md#does-the-forward-law-reach-p_n)

The reverse starts from p_n, so p^f_T must be close to it. After the simulation the forward
stage draws a seeded sample of p_n (its own generator stream, so the forward particles do not
change) and measures the energy distance (`numerics.metrics.energy_distance`, unbiased, periodic
coordinates wrapped) of p^f_t to it at a few snapshot times, t = 0 (p_target) and t = T among
them, overall and per coordinate. The ratio E_T / E_0 above `MIXING_THRESHOLD`, where E_T is also
above the sampling floor (`NULL_FACTOR` times the rms of the same distance for `NULL_DRAWS` fresh
samples of p_n), is a warning that names the horizon that would mix, from the decay of the ratio
over the snapshots.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np
import torch

from ...geometry.free_set import Geometry
from ...numerics.distributions.laws import noise_distribution
from ...numerics.metrics import energy_distance, problem_periodic, restrict_periodic
from ...problem.model import Problem

__all__ = ["MIXING_THRESHOLD", "MIXING_PARTICLES", "MIXING_TIMES", "NEGLIGIBLE_COORDINATE", "NULL_DRAWS", "NULL_FACTOR",
           "mixing_threshold", "mixing_snapshots", "suggest_horizon", "measure_mixing", "mixing_warning",
           "target_noise_warning"]

MIXING_THRESHOLD = 0.1  # E_T / E_0 above this: p^f_T is not p_n (calibration: docs/theory.md)
MIXING_PARTICLES = 500  # of p^f_t and of p_n per measurement: ~0.05 s per snapshot in 3-D
MIXING_TIMES = 5  # measured snapshots, evenly in time over [0, T]: the fit gets T/2, 3T/4, T
NEGLIGIBLE_COORDINATE = 0.02  # a coordinate whose E_0 is below this share of the largest has no ratio
# the sampling floor: E_T of a law that is p_n, at the measurement's size, from this many fresh draws of p_n
NULL_DRAWS = 16
# E_T at most this many times that floor's rms is indistinguishable from p_n, whatever the ratio (the
# unbiased estimate's spread does not shrink with E_0: a coordinate whose target marginal is already
# close to p_n's, E_0 small, has a ratio of noise); its null distribution has a heavy right tail
# (500 of each, uniform on an interval: 99.9% quantile 7 times the rms), hence not 3
NULL_FACTOR = 5.0
_STREAM = 0x6D6978  # "mix": the p_n sample's generator is seeded with (forward.seed, this)


def mixing_snapshots(times: np.ndarray, count: int = MIXING_TIMES) -> np.ndarray:
    """Indices of the snapshots nearest to `count` evenly spaced times in [0, T], first and last kept."""
    times = np.asarray(times, dtype=float)
    want = np.linspace(times[0], times[-1], min(count, len(times)))
    return np.unique(np.abs(times[None, :] - want[:, None]).argmin(1))


def mixing_threshold(n: int) -> float:
    """`MIXING_THRESHOLD`, raised as 1/n below `MIXING_PARTICLES` particles: the spread of the
    estimate when p^f_T is p_n grows like 1/n (about 0.02 of E_0 at 500)."""
    return MIXING_THRESHOLD * max(1.0, MIXING_PARTICLES / n)


def suggest_horizon(times, ratios, threshold: float = MIXING_THRESHOLD) -> dict[str, Any]:
    """The horizon at which the ratio would be threshold / 2, from a least-squares fit of log
    ratio against t over the later half of the measured times (t > 0), where the slowest decay
    shows; `at_least` (and 2 T) when the ratio does not decay there."""
    t, r = np.asarray(times, dtype=float), np.asarray(ratios, dtype=float)
    T = float(t[-1])
    late = (t >= T / 2) & (t > 0)
    t, r = t[late], r[late]
    if len(t) >= 2 and (r > 0).all():
        rate, intercept = np.polyfit(t, np.log(r), 1)
        rate = -rate
        if rate * T > 1e-6:  # a flat ratio fits a slope of round-off, of either sign
            horizon = (intercept - math.log(threshold / 2)) / rate
            return {"horizon": _round_up(max(horizon, 1.25 * T)), "at_least": False, "rate": float(rate),
                    "fit_times": [float(t[0]), T]}
    return {"horizon": _round_up(2 * T), "at_least": True, "rate": None,
            "fit_times": [float(t[0]), T] if len(t) else None}


def _round_up(x: float) -> float:
    """Up to two significant digits, so the suggestion reads as a setting."""
    step = 10.0 ** (math.floor(math.log10(x)) - 1)
    return float(math.ceil(x / step - 1e-9) * step)


def measure_mixing(problem: Problem, geo: Geometry, times: np.ndarray,
                   snapshot: Callable[[int], np.ndarray]) -> dict[str, Any]:
    """The forward meta's "mixing" (docs/theory.md#does-the-forward-law-reach-p_n).

    Args:
        problem: the problem (p_n from `problem.noise`, the seed from `problem.forward.seed`).
        geo: its free set, where p_n lives.
        times: the snapshot times (K,).
        snapshot: k -> the particles of snapshot k (N, d).

    Returns:
        times, energy (overall) and energy_per_coordinate at the measured snapshots, ratio and
        ratio_per_coordinate (E_T / E_0), threshold, mixed, suggest (None when mixed), the
        particle count and elapsed_s; for `noise: forward` only mixed None and the reason.
    """
    if not problem.noise.has_density:
        return {"mixed": None, "reason": "noise: forward: the reverse starts from p^f_T itself, "
                                         "so there is no p_n to compare it with"}
    tic = time.perf_counter()
    gen = torch.Generator().manual_seed(int(np.random.SeedSequence((problem.forward.seed, _STREAM))
                                            .generate_state(1)[0]))
    n = min(MIXING_PARTICLES, problem.forward.particles)
    law = noise_distribution(problem, geo)
    noise = law.sample(n, gen, dtype=torch.float64).numpy()
    periodic = problem_periodic(problem)
    idx = mixing_snapshots(times)
    names = list(problem.states)

    def distances(x: np.ndarray) -> tuple[float, list[float]]:
        """(E overall, E per coordinate) of the states x against the p_n sample."""
        return (energy_distance(x, noise, periodic=periodic, unbiased=True),
                [energy_distance(x[:, [j]], noise[:, [j]], periodic=restrict_periodic(periodic, [j]),
                                 unbiased=True) for j in range(len(names))])

    energy, per = [], {s: [] for s in names}
    for k in idx:
        e, e_per = distances(np.asarray(snapshot(int(k))[:n], dtype=np.float64))
        energy.append(e)
        for s, v in zip(names, e_per):
            per[s].append(v)
    # the sampling floor: the same statistic for fresh draws of p_n itself (drawn after the sample
    # above, from the same stream: that sample, and every figure before 2026-12-25, unchanged)
    null = [distances(law.sample(n, gen, dtype=torch.float64).numpy()) for _ in range(NULL_DRAWS)]
    floor = NULL_FACTOR * math.sqrt(float(np.mean([e * e for e, _ in null])))
    floor_per = {s: NULL_FACTOR * math.sqrt(float(np.mean([v[j] ** 2 for _, v in null])))
                 for j, s in enumerate(names)}
    ratios = _ratios(energy)
    top = max(v[0] for v in per.values())
    per_ratios = {s: _ratios(v) for s, v in per.items() if v[0] > NEGLIGIBLE_COORDINATE * top}
    threshold = mixing_threshold(n)
    # not mixed: the ratio above the threshold and E_T above the floor, overall or in some coordinate;
    # the slowest of those decides the suggested horizon and names the coordinate
    unmixed_all = bool(ratios[-1] > threshold and energy[-1] > floor)
    unmixed = [s for s in per_ratios if per_ratios[s][-1] > threshold and per[s][-1] > floor_per[s]]
    worst = max(unmixed, key=lambda s: per_ratios[s][-1], default=None)
    mixed = not (unmixed_all or unmixed)
    series = [*([ratios] if unmixed_all else []), *(per_ratios[s] for s in unmixed)]
    slowest = np.max(series, axis=0) if series else None
    t = [float(times[k]) for k in idx]
    return {
        "times": t,
        "energy": [float(e) for e in energy],
        "energy_per_coordinate": {s: [float(e) for e in v] for s, v in per.items()},
        "ratio": float(ratios[-1]),
        "ratio_per_coordinate": {s: (float(per_ratios[s][-1]) if s in per_ratios else None) for s in names},
        "floor": float(floor),
        "floor_per_coordinate": {s: float(v) for s, v in floor_per.items()},
        "worst_coordinate": worst,
        # p_target itself within the floor of p_n: the particles start where they are to end
        "target_is_noise": bool(energy[0] <= floor),
        "threshold": threshold,
        "mixed": mixed,
        "suggest": None if mixed else suggest_horizon(t, slowest, threshold),
        "particles": n,
        "definition": (f"energy distance (unbiased, {n} particles of each) of p^f_t to a sample of p_n, "
                       "and of each coordinate's marginal; ratio: at t = T over at t = 0 (p_target); "
                       f"mixed when the ratio, overall and of every coordinate, is at most {threshold:g}, or "
                       f"E_T is at most {NULL_FACTOR:g} times the rms of the same distance for {NULL_DRAWS} "
                       "fresh samples of p_n (the floor: indistinguishable from p_n at this size)"),
        "elapsed_s": time.perf_counter() - tic,
    }


def _ratios(energy: list[float]) -> np.ndarray:
    """E_t / E_0; zeros when p_target is already indistinguishable from p_n (unbiased E_0 <= 0)."""
    e = np.array(energy)
    return e / e[0] if e[0] > 0 else np.zeros(len(e))


def target_noise_warning(mixing: dict[str, Any], leg: str = "") -> str | None:
    """The warning for a p_target that a sample of p_n cannot be told from at the measurement's size,
    None otherwise (and for a `start`'s leg: a p_start that is p_n is the default's start): the
    particles then start where they are to end, and the rollout's energy ratio divides one sampling
    noise by another."""
    if leg == "start" or not mixing or not mixing.get("target_is_noise"):
        return None
    return (f"warning: forward: p_target is indistinguishable from p_n, the noise the reverse starts from: their "
            f"energy distance is within the floor of fresh samples of p_n (unbiased estimate "
            f"{mixing['energy'][0]:.2g}, floor {mixing['floor']:.2g}, {mixing['particles']} particles of each)."
            f"\n  The particles already start "
            f"where they are to end, and the rollout's energy ratio divides two sampling noises: a narrower "
            f"target, or a `noise:` law it differs from.")


def mixing_warning(mixing: dict[str, Any], horizon: float, leg: str = "", seconds: float | None = None) -> str | None:
    """The warning for an unmixed forward law, None when mixed or unknown (leg "start": the forward
    law of a `start`, whose first leg must end at p_n: the fix is start.horizon). seconds: what this
    forward stage took, for the cost of measuring the suggested horizon with the forward stage alone."""
    if not mixing or mixing.get("mixed") is not False:
        return None
    worst = mixing.get("worst_coordinate")
    coord = f", of coordinate {worst}'s marginal {mixing['ratio_per_coordinate'][worst]:.2g}" if worst else ""
    s = mixing["suggest"]
    how = (f"at least {s['horizon']:g} (the ratio does not decay over the later snapshots)" if s["at_least"]
           else f"about {s['horizon']:g} (log ratio fitted over t in [{s['fit_times'][0]:.3g}, "
                f"{s['fit_times'][1]:.3g}])")
    key = "start.horizon" if leg == "start" else "horizon"
    cost = "" if seconds is None else \
        f"; its simulation takes about {max(1.0, seconds * s['horizon'] / max(horizon, 1e-9)):.2g} s here"
    # the fit extrapolates the last quarter's decay, which is not yet the slowest mode's: on a 40 x 40
    # plane it named 57 from T = 5, where 130 to 190 were needed (docs/theory.md#does-the-forward-law-reach-p_n)
    check = (f"\n  That is an extrapolation, which can be off by 2x either way: the forward stage alone measures it "
             f"(`diffplan forward FILE --set {key}={s['horizon']:g}`{cost}) before anything is trained.")
    if leg == "start":
        return (f"warning: forward (start): the forward law of p_start has not reached p_n: energy distance to p_n "
                f"at T1 = {horizon:g} is {mixing['ratio']:.2g} of p_start's{coord} (threshold "
                f"{mixing['threshold']:g}).\n  The first leg must end at p_n: raise start.horizon to {how}.{check}")
    return (f"warning: forward: p^f_T has not reached p_n: energy distance to p_n at T = {horizon:g} is "
            f"{mixing['ratio']:.2g} of p_target's{coord} (threshold {mixing['threshold']:g}).\n"
            f"  The reverse starts from p_n: raise horizon to {how}.{check}")
