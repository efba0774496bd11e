"""Does the rollout stay sane? Its own diagnostics (docs/theory.md#rollout-diagnostics).

    watch = RolloutWatch.from_problem(problem, times, x0, target)   # reverse_rollout(..., watch=watch)
    watch.effort()                          # the per-step |u| series (thinned), and its jump verdict
    leaving_forward_cloud(problem, snaps, snap_times, forward)      # the forward-cloud verdict

Four checks, each with a named threshold:

- **Exploding states** (during the integration, every step): a particle more than
  `EXPLODE_SPANS` spans outside the reference box, the smallest box holding the start particles
  and the target samples (a span: its width in that coordinate), is a divergence:
  `NumericalError` (exit 4) naming the time, the particles and the change that fixes it. On a
  bounded domain whose start cloud fills it the reflection keeps every state within one span,
  so there a divergence shows as an effort jump instead.
- **Control-effort jumps** (after it): the per-step |u| of each particle, sqrt(effort / dt) (the
  scheme's quadrature mean of |u|^2 over the step), gives a mean and max over particles per step.
  A step whose max exceeds `EFFORT_JUMP` times both the previous step's and the run's median is a
  jump: a warning with its time and the fix.
- **Leaving the forward cloud** (after it, with a forward stage): at each snapshot time t, the
  fraction of rollout particles whose KDE log-density under the forward snapshot at T - t lies
  below the `OUTSIDE_QUANTILE` quantile of the forward particles' own leave-one-out
  log-densities (where p^f_{T-t} has almost no mass); above `OUTSIDE_FRACTION` at some time:
  a warning.
- **Missing the target** (after it): the end's energy ratio above `MISS_ENERGY_RATIO`, or its
  covariance error above `MISS_COV_ERROR` (a target with a covariance), each also above
  `MISS_FLOOR` times what a fresh sample of the target of the rollout's size scores (the
  sampling floor), is a miss: a warning that says where along the path the rollout's mean or
  covariance first strays from the forward law's by more than `PATH_DEVIATION` (relative), whether
  the end is wider or narrower than the target, and what to change for that stretch of the path.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ...errors import NumericalError

__all__ = [
    "EXPLODE_SPANS", "EFFORT_JUMP", "EFFORT_SERIES_POINTS", "OUTSIDE_QUANTILE", "OUTSIDE_FRACTION",
    "OUTSIDE_PARTICLES", "RolloutWatch", "nearest_snapshot", "jump_ratios", "effort_jump", "leaving_forward_cloud",
    "effort_warning", "forward_cloud_warning", "MISS_ENERGY_RATIO", "MISS_COV_ERROR", "MISS_FLOOR",
    "PATH_DEVIATION", "LATE_SHARE", "EARLY_SHARE", "COORDINATE_SPREAD", "COV_PARTS", "COV_PARTS_SHARE",
    "covariance_parts", "path_deviation", "target_miss",
    "target_miss_warning", "PUT_BACK_FRACTION", "put_back_warning",
]

EXPLODE_SPANS = 100.0  # a particle this many spans outside the box of the start and target clouds: diverged
EFFORT_JUMP = 10.0  # a step's max |u| above this times the previous step's and the run's median: a jump
EFFORT_SERIES_POINTS = 200  # the stored per-step |u| series: at most this many blocks of steps
OUTSIDE_QUANTILE = 0.01  # "almost no mass": below this quantile of the forward particles' own LOO log-densities
OUTSIDE_FRACTION = 0.1  # a snapshot with more rollout particles than this share below it: a warning
OUTSIDE_PARTICLES = 500  # seeded subsample of each cloud (forward snapshot, rollout snapshot): the cost is quadratic
PUT_BACK_FRACTION = 0.01  # more of the particles than this put back from an obstacle at least once: a warning
RETAKE_SPENT = 0.01  # the retake's budget left below this share: the warning says it ran out
MISS_ENERGY_RATIO = 0.03  # the end's energy ratio above this (and above the sampling floor): a miss
MISS_COV_ERROR = 0.3  # its covariance error above this (and above the sampling floor): a miss
MISS_FLOOR = 2.0  # a figure counts as missed only above this many times a fresh target sample's
PATH_DEVIATION = 0.15  # where the path strays: mean or covariance deviation from p^f_{T-t} above this
LATE_SHARE = 0.25  # a stray that starts in the last quarter of the path (s = T - t <= this x T): "late"
EARLY_SHARE = 0.5  # one that starts in the first half (s = T - t >= this x T): "early"; between: "middle"
SPLIT_OFF = 0.05  # a mixture miss calls the split off where a share is off a fresh sample's by more
COORDINATE_SPREAD = 1.5  # a miss names the coordinates whose end variance is this many times the target's, or 1 / this
# a covariance miss names the entries of the end's covariance that make up this share of its squared
# difference from the target's, at most COV_PARTS of them (`covariance_parts`)
COV_PARTS_SHARE = 0.8
COV_PARTS = 3
_STREAM = 0x6F7574  # "out": the subsamples' generator is seeded with (rollout.seed, this, snapshot)


# --------------------------------------------------------- during the rollout
def _advice(grid: str, steps: int, eps: float) -> str:
    """The settings that give a stiff end of the rollout a finer or a shorter path, in the order to try."""
    tips = []
    if grid != "dense_end":
        tips.append("--set rollout.grid=dense_end" + ("" if eps > 0 else " --set rollout.eps=1e-3"))
    tips.append(f"more rollout.steps (now {steps})")
    if eps > 0:
        tips.append(f"a larger rollout.eps (now {eps:g})")
    return ", ".join(tips[:-1]) + " or " + tips[-1] if len(tips) > 1 else tips[0]


@dataclass
class RolloutWatch:
    """What `reverse_rollout` calls after each step: the explosion check and the |u| recorder.

    `lower`, `upper` (d,): the reference box; `times`: the grid the rollout was planned on (an
    adaptive scheme takes its own steps: the watch records the times of the steps taken);
    `advice`: the settings to try, for the error message.
    """

    lower: np.ndarray
    upper: np.ndarray
    times: np.ndarray
    advice: str
    spans: float = EXPLODE_SPANS
    _u_mean: list = field(default_factory=list, repr=False)
    _u_max: list = field(default_factory=list, repr=False)
    _excess: list = field(default_factory=list, repr=False)
    _t: list = field(default_factory=list, repr=False)  # the times of the steps taken, t = 0 first
    elapsed_s: float = 0.0  # the time spent in the calls: the check's cost during the integration
    _box: tuple | None = field(default=None, repr=False)  # (lower, upper, span) as tensors, made at the first call

    @classmethod
    def from_problem(cls, problem, times: np.ndarray, start, target, forward=None) -> RolloutWatch:
        """The watch of a rollout of `problem` over `times` from `start`, the target sampled by `target`.

        Args:
            problem: the problem (its domain; `problem.rollout` for the advice).
            times: the time grid (steps + 1,).
            start: the start particles (N, d) tensor.
            target: target samples (M, d) tensor.
            forward: the forward stage's data, or None: the reverse path passes through its
                marginals, which may spread wider than either end (a system whose own motion grows).

        Returns:
            `RolloutWatch` with the box of the start and target clouds (and of the forward snapshots).
        """
        both = np.concatenate([start.detach().cpu().numpy(), target.detach().cpu().numpy()]).astype(np.float64)
        if forward is not None and getattr(forward, "particles", None) is not None:
            parts = np.asarray(forward.particles)
            both = np.concatenate([both, parts.min(axis=(0, 1))[None], parts.max(axis=(0, 1))[None]])
        opt = problem.rollout
        return cls(lower=both.min(0), upper=both.max(0), times=np.asarray(times, float),
                   advice=_advice(opt.grid, len(times) - 1, float(opt.eps)))

    def _span(self) -> np.ndarray:
        width = self.upper - self.lower
        return np.maximum(width, 1e-9 * max(float(width.max()), 1e-300))  # a flat coordinate: the largest's scale

    def __call__(self, t: float, t_new: float, x_new, de) -> None:
        """After the step from t to t_new: record |u|, and stop if x_new has exploded.

        Args:
            t: the step's start time.
            t_new: its end time.
            x_new: the step's end state, reflected (B, d).
            de: the step's effort per particle, int |u|^2 dt (B,).

        Raises:
            NumericalError: some particle lies more than `spans` spans outside the reference box.
        """
        import torch

        tic = time.perf_counter()
        if not self._t:
            self._t.append(float(t))
        self._t.append(float(t_new))
        k = len(self._t) - 2
        dt = max(float(t_new) - float(t), 1e-300)
        u = torch.sqrt(torch.clamp(de, min=0) / dt)
        self._u_mean.append(u.mean())
        self._u_max.append(u.max())
        if self._box is None:
            self._box = tuple(torch.as_tensor(a, dtype=x_new.dtype, device=x_new.device)
                              for a in (self.lower, self.upper, self._span()))
        lo, hi, span = self._box
        excess = (torch.clamp(torch.maximum(lo - x_new, x_new - hi), min=0) / span).amax(1)  # (B,) spans outside
        worst = float(excess.max())
        self._excess.append(worst)
        self.elapsed_s += time.perf_counter() - tic
        if worst > self.spans:
            n = len(self.times) - 1
            of = f" of {n}" if len(self._t) <= n + 1 and np.isclose(self._t[-1], self.times[k + 1]) else ""
            far = int((excess > self.spans).sum())
            size = float(x_new.abs().max())
            raise NumericalError(
                f"the rollout diverged at t = {t_new:.6g} (step {k + 1}{of}): {far} of "
                f"{len(excess)} particles are more than {self.spans:g} spans outside the box of the start and target "
                f"clouds (the farthest {worst:.3g} spans, |x| up to {size:.3g}); try {self.advice}")

    def max_excess(self) -> float:
        """The largest distance outside the reference box over the steps so far, in spans."""
        return float(max(self._excess, default=0.0))

    def effort(self) -> dict[str, Any]:
        """The rollout meta's `effort`: the per-step |u| series, thinned, and the jump verdict.

        Returns:
            t (each block's first step start), mean_u (block mean of the per-step means), max_u (block
            max of the per-step maxima), stride (steps per block), jump (`effort_jump`'s, or None),
            threshold, definition; and the explosion check's box, spans and max_excess.
        """
        import torch

        if not self._u_max:
            return {"t": [], "mean_u": [], "max_u": [], "stride": 1, "jump": None, "threshold": EFFORT_JUMP}
        mean = torch.stack(self._u_mean).double().cpu().numpy()
        mx = torch.stack(self._u_max).double().cpu().numpy()
        n = len(mx)
        times = np.asarray(self._t, dtype=float)
        stride = max(1, math.ceil(n / EFFORT_SERIES_POINTS))
        starts = np.arange(0, n, stride)
        return {
            "t": [float(v) for v in times[starts]],
            "mean_u": [float(v) for v in np.add.reduceat(mean, starts) / np.diff(np.append(starts, n))],
            "max_u": [float(v) for v in np.maximum.reduceat(mx, starts)],
            "stride": int(stride),
            "median_max_u": float(np.median(mx)),
            "worst_ratio": float(jump_ratios(mx).max()),
            "jump": effort_jump(mx, times),
            "threshold": EFFORT_JUMP,
            "advice": self.advice,
            "definition": ("per step, |u| of each particle is sqrt(effort / dt), the scheme's quadrature mean of "
                           f"|u|^2 over the step; a jump: a step whose max over particles exceeds {EFFORT_JUMP:g} "
                           "times both the previous step's and the run's median"),
            "explosion": {"lower": self.lower.tolist(), "upper": self.upper.tolist(),
                          "spans": self.spans, "max_excess": self.max_excess()},
        }


def jump_ratios(max_u: np.ndarray) -> np.ndarray:
    """Each step's max |u| over the larger of the previous step's (the first step: the next one's) and
    the run's median (0 where both are 0). A law may rightly start at its largest inputs (a `start`'s
    first leg spreads a concentrated p_start), and then falls steadily."""
    m = np.asarray(max_u, dtype=float)
    base = np.maximum(np.concatenate([m[1:2] if len(m) > 1 else [0.0], m[:-1]]), np.median(m))
    return np.divide(m, base, out=np.zeros_like(m), where=base > 0)


def effort_jump(max_u: np.ndarray, times: np.ndarray, threshold: float = EFFORT_JUMP) -> dict[str, Any] | None:
    """The first step whose max |u| exceeds `threshold` times max(the previous step's, the run's median).

    Args:
        max_u: the per-step max |u| over particles (n,).
        times: the grid (n + 1,).
        threshold: the jump factor.

    Returns:
        None when no step jumps, else step (0-based), t (its start), t_end, max_u, ratio (to the
        larger of the previous step's and the median), count (how many steps jump).
    """
    m = np.asarray(max_u, dtype=float)
    if not len(m):
        return None
    ratio = jump_ratios(m)
    over = np.flatnonzero(ratio > threshold)
    if not len(over):
        return None
    k = int(over[0])
    return {"step": k, "t": float(times[k]), "t_end": float(times[k + 1]), "max_u": float(m[k]),
            "ratio": float(ratio[k]), "count": int(len(over))}


def effort_warning(effort: dict[str, Any] | None) -> str | None:
    """The two-line warning for a control-effort jump, None when there is none (or nothing measured)."""
    jump = (effort or {}).get("jump")
    if not jump:
        return None
    more = f", {jump['count']} steps in all" if jump["count"] > 1 else ""
    return (f"warning: rollout: the control effort jumps at t = {jump['t']:.6g} (the step to {jump['t_end']:.6g}): "
            f"max |u| {jump['max_u']:.3g}, {jump['ratio']:.3g} times the previous step's and the run's median "
            f"(threshold {effort['threshold']:g}{more}).\n"
            f"  The step is too coarse for the field there: try {effort.get('advice', 'more rollout.steps')}.")


def put_back_warning(problem, metrics: dict[str, Any], steps: int,
                     threshold: float = PUT_BACK_FRACTION) -> str | None:
    """The warning when more than `threshold` of the particles had a step that crossed into an
    obstacle and was put back (`obstacle_crossed_fraction`), None otherwise or without obstacles.
    steps: the rollout grid's steps (what the advice names).
    The end's figures do not show it (every particle is outside the obstacles at T), but each
    put-back is a step the law and the guard did not keep free (docs/theory.md#rollout-diagnostics)."""
    from ..train.registry import algorithm_of

    share = float(metrics.get("obstacle_crossed_fraction") or 0.0)
    if not problem.obstacles or share <= threshold:
        return None
    handover = ""
    if problem.rollout.handover > 0 and algorithm_of(problem).handover:  # before the retake it put more back
        handover = (f" With the handover to the KDE field on (rollout.handover = {problem.rollout.handover:g}, the "
                    "default at obstacles), whose narrow kernel turns faster near an obstacle than the network: "
                    "--set rollout.handover=0 is the law without it, which fetches fewer particles from behind the "
                    "obstacles (docs/results.md#the-handover-by-default-at-obstacles-2026-12-25).")
    from .stage import RETAKE_SUBSTEPS  # here: stage imports this module

    # a fixed scheme: the steps that entered were retaken first
    if "obstacle_steps_retaken" in metrics and RETAKE_SUBSTEPS:
        budget = metrics.get("obstacle_retake_budget_left")
        spent = (" (until the retake's budget ran out: the later ones were not)"
                 if budget is not None and budget < RETAKE_SPENT else "")
        why = (f"Each such step was retaken in substeps down to 1/{RETAKE_SUBSTEPS[-1]} of it and still "
               f"entered{spent}: the law steers them into the obstacle")
    else:
        why = "The law steers them into it faster than a step resolves"
    return (f"warning: rollout: {share:.1%} of the particles stepped into an obstacle and were put back at least once "
            f"(threshold {threshold:.0%}).\n"
            f"  {why}, or no input can turn them away from its faces (`diffplan check` names characteristic faces): "
            f"more rollout.steps (now {steps}), or keep the obstacle out of the path the particles must "
            f"take.{handover}")


# ---------------------------------------------------------- after the rollout
def nearest_snapshot(forward_times, tau: float) -> int:
    """The index of the forward snapshot nearest in time to tau (the reverse at t meets p^f_{T-t})."""
    return int(np.argmin(np.abs(np.asarray(forward_times, dtype=float) - tau)))


def _subsample(x: np.ndarray, n: int, gen: np.random.Generator) -> np.ndarray:
    return x if len(x) <= n else x[np.sort(gen.choice(len(x), n, replace=False))]


def leaving_forward_cloud(problem, snaps: np.ndarray, snap_times: np.ndarray, forward, *,
                          bandwidth: Any = "scott", seed: int = 0, whole_path: bool = True) -> dict[str, Any]:
    """The rollout meta's `forward_cloud` (docs/theory.md#rollout-diagnostics).

    Args:
        problem: the problem (its horizon and periodic coordinates).
        snaps: the rollout snapshots (S, N, d).
        snap_times: their times (S,).
        forward: the forward stage's data (`times`, `particles`), or None.
        bandwidth: the KDE's bandwidth (train.bandwidth).
        seed: rollout.seed, for the subsamples.
        whole_path: judge every snapshot (a law that reverses the forward path), or only the last
            (Algorithm 1's, which fits densities at its loss's times: `Algorithm.follows_forward`).

    Returns:
        t, forward_t, fraction (None where the forward snapshot has no density: a Dirac, a line, or
        repeated points, whose tied log-densities make the quantile meaningless),
        quantile, threshold, judged ("path" or "end"), worst (the judged index into t with the largest
        fraction, or None), left (bool; None without a forward stage or a density to compare with,
        with the reason), advice, particles, definition.
    """
    import torch

    from ...numerics.kde import GaussianKDE
    from ...numerics.metrics import is_degenerate, problem_periodic

    if forward is None:
        return {"left": None, "reason": "no forward stage to compare with"}
    periodic = problem_periodic(problem)
    T = float(problem.horizon)
    ftimes = np.asarray(forward.times, dtype=float)
    out: dict[str, Any] = {"t": [float(t) for t in snap_times], "forward_t": [], "fraction": []}
    for j, t in enumerate(snap_times):
        i = nearest_snapshot(ftimes, T - float(t))
        out["forward_t"].append(float(ftimes[i]))
        gen = np.random.default_rng(np.random.SeedSequence([int(seed), _STREAM, j]))
        ref = _subsample(np.asarray(forward.particles[i], dtype=np.float64), OUTSIDE_PARTICLES, gen)
        x = _subsample(np.asarray(snaps[j], dtype=np.float64), OUTSIDE_PARTICLES, gen)
        if is_degenerate(ref) or len(np.unique(ref, axis=0)) < len(ref):  # no density, or atoms (ties)
            out["fraction"].append(None)
            continue
        kde = GaussianKDE(torch.from_numpy(ref), bandwidth=bandwidth, periodic=periodic)
        own = kde.log_prob(kde.points, leave_one_out=True).numpy()
        level = float(np.quantile(own, OUTSIDE_QUANTILE))
        lp = kde.log_prob(torch.from_numpy(x)).numpy()
        out["fraction"].append(float(np.mean(~(lp >= level))))  # a NaN log-density counts as outside
    judged = range(len(snap_times)) if whole_path else range(len(snap_times) - 1, len(snap_times))
    measured = [(out["fraction"][j], j) for j in judged if out["fraction"][j] is not None]
    worst = max(measured, key=lambda fj: (fj[0], -fj[1]))[1] if measured else None  # the first of the largest
    out.update({
        "quantile": OUTSIDE_QUANTILE, "threshold": OUTSIDE_FRACTION, "judged": "path" if whole_path else "end",
        "worst": worst,
        "left": None if worst is None else bool(out["fraction"][worst] > OUTSIDE_FRACTION),
        "particles": OUTSIDE_PARTICLES,
        "definition": (f"at each snapshot time t, the share of (at most {OUTSIDE_PARTICLES}) rollout particles whose "
                       f"KDE log-density under the forward snapshot nearest T - t is below the "
                       f"{OUTSIDE_QUANTILE:g} quantile of the forward particles' own leave-one-out log-densities; "
                       f"warned above {OUTSIDE_FRACTION:g}"),
    })
    if worst is None:
        out["reason"] = "the forward snapshots judged have no density to compare with (a Dirac, repeated points)"
    elif out["t"][worst] == 0.0 and problem.noise.has_density:
        out["advice"] = ("the start draws of p_n are not where p^f_T is: raise horizon until the forward stage's "
                         "mixing check passes")
    else:
        from ..train.registry import algorithm_of

        epochs = "train.kl.epochs" if algorithm_of(problem).name == "kl" else "train.epochs"  # kl: its own block
        out["advice"] = ("the rollout drifts off the forward law: try more forward.particles or rollout.steps; a "
                         f"score or kl law, more {epochs} or (with a noise density) the handover to the KDE "
                         "field, rollout.handover=0.1")
    return out


def forward_cloud_warning(cloud: dict[str, Any] | None) -> str | None:
    """The two-line warning for rollout particles outside the forward cloud, None when they stay in it."""
    if not cloud or not cloud.get("left"):
        return None
    j = cloud["worst"]
    frac = cloud["fraction"][j]
    snapshot = cloud.get("snapshot", "the forward snapshot at T - t")  # the first leg's: the start's, at s
    return (f"warning: rollout: at t = {cloud['t'][j]:.4g}, {frac:.0%} of the rollout particles lie where "
            f"{snapshot} = {cloud['forward_t'][j]:.4g} has almost no mass (below its particles' "
            f"{cloud['quantile']:g} log-density quantile; threshold {cloud['threshold']:.0%}).\n"
            f"  The law knows little there: {cloud['advice']}.")


# ------------------------------------------------------------- the end vs the target
def path_deviation(series: dict[str, Any]) -> dict[str, Any] | None:
    """How far the rollout's moments stray from the forward law's along the path.

    Args:
        series: `time_resolved`'s (t, mean, cov and, with a forward stage, forward_t,
            forward_mean, forward_cov per snapshot).

    Returns:
        None without a forward stage, else t, forward_t, mean (|mu_c - mu_f| / sqrt(tr Sigma_f)),
        cov (||Sigma_c - Sigma_f||_F / ||Sigma_f||_F; None where Sigma_f = 0, a Dirac), onset (the
        index of the first snapshot where either exceeds `PATH_DEVIATION`, or None), the trace
        ratio tr Sigma_c / tr Sigma_f at the last snapshot (None where Sigma_f = 0) and there, per
        coordinate, the variance ratio (Sigma_c)_ii / (Sigma_f)_ii (None where (Sigma_f)_ii = 0).
    """
    if not series or "forward_cov" not in series or not series["forward_cov"]:
        return None
    mean, cov = [], []
    for mu, c, fmu, fc in zip(series["mean"], series["cov"], series["forward_mean"], series["forward_cov"]):
        c, fc = np.atleast_2d(np.asarray(c, float)), np.atleast_2d(np.asarray(fc, float))
        scale = float(np.trace(fc))
        den = float(np.linalg.norm(fc))
        cov.append(float(np.linalg.norm(c - fc) / den) if den > 0 else None)
        mean.append(float(np.linalg.norm(np.subtract(mu, fmu)) / math.sqrt(scale)) if scale > 0 else None)
    over = [j for j, (m, c) in enumerate(zip(mean, cov))
            if (m is not None and m > PATH_DEVIATION) or (c is not None and c > PATH_DEVIATION)]
    full_f = np.atleast_2d(np.asarray(series["forward_cov"][-1], float))
    full_c = np.atleast_2d(np.asarray(series["cov"][-1], float))
    end_f, end_c = np.diag(full_f), np.diag(full_c)
    last_f, last_c = float(end_f.sum()), float(end_c.sum())
    return {"t": list(series["t"]), "forward_t": list(series["forward_t"]), "mean": mean, "cov": cov,
            "onset": over[0] if over else None, "threshold": PATH_DEVIATION,
            "trace_ratio": last_c / last_f if last_f > 0 else None,
            "variance_ratio": [float(c / f) if f > 0 else None for c, f in zip(end_c, end_f)],
            "cov_parts": covariance_parts(full_c, full_f)}


def covariance_parts(c: np.ndarray, f: np.ndarray) -> list[dict[str, Any]]:
    """Where ||C - F||_F^2 lies: each variance (i, i) and each covariance (i, j), i < j, counted twice
    as the symmetric matrix holds it twice, as a share of the total, largest first, as many as
    make up `COV_PARTS_SHARE` of it (at most `COV_PARTS`): i, j, share, value (C_ij), target (F_ij).
    [] when C = F. A covariance error read off the diagonal alone can name the wrong coordinate: a
    variance 0.3 times the target's in a coordinate whose variance is small moves the Frobenius
    norm less than a correlation the target does not have between two wide ones."""
    diff = c - f
    total = float((diff ** 2).sum())
    if not total > 0:
        return []
    d = len(c)
    parts = sorted(((float(diff[i, j] ** 2 * (1 if i == j else 2)) / total, i, j)
                    for i in range(d) for j in range(i, d)), reverse=True)
    out, covered = [], 0.0
    for share, i, j in parts[:COV_PARTS]:
        out.append({"i": i, "j": j, "share": share, "value": float(c[i, j]), "target": float(f[i, j])})
        covered += share
        if covered >= COV_PARTS_SHARE:
            break
    return out


def target_miss(problem, metrics: dict[str, Any], floor: dict[str, Any], series: dict[str, Any] | None,
                *, horizon: float) -> dict[str, Any]:
    """The rollout meta's `target_miss` (docs/theory.md#rollout-diagnostics).

    Args:
        problem: the problem (its stage options, for the advice).
        metrics: the end's metrics (`compare_to_target`).
        floor: the same figures for a fresh target sample of the rollout's size (energy_ratio,
            cov_error).
        series: the time-resolved series of the target's leg (its times from the leg's start), or None.
        horizon: that leg's span (the law's T times rollout.stretch).

    Returns:
        missed (bool), failed (one entry per figure over its threshold and the floor: name, value,
        threshold, floor), path (`path_deviation`), where ("early", "middle", "late" or None), advice, definition.
    """
    checks = (("energy_ratio", MISS_ENERGY_RATIO), ("cov_error", MISS_COV_ERROR))
    failed = []
    for name, threshold in checks:
        value, base = metrics.get(name), floor.get(name)
        if value is None or not math.isfinite(value):
            continue
        bar = max(threshold, MISS_FLOOR * (base or 0.0))
        if value > bar:
            failed.append({"name": name, "value": float(value), "threshold": threshold,
                           "floor": None if base is None else float(base)})
    path = path_deviation(series) if series else None
    where = None
    if path is not None and path["onset"] is not None:
        t_on = float(path["t"][path["onset"]])
        left = horizon - t_on  # s = T - t where it strays
        where = ("late" if left <= LATE_SHARE * horizon + 1e-12 else
                 "early" if left >= EARLY_SHARE * horizon - 1e-12 else "middle")
    if path is not None:  # the coordinates whose spread at the end is off the target's, by name
        path["states"] = list(problem.states)
        path["coordinate_spread"] = COORDINATE_SPREAD
    split = None
    share, fresh = metrics.get("component_share"), floor.get("component_share")
    if share is not None and fresh is not None:
        split = {"share": [float(v) for v in share], "fresh": [float(v) for v in fresh],
                 "weights": [float(w) for w in metrics.get("component_weight") or ()], "threshold": SPLIT_OFF,
                 "off": bool(max(abs(a - b) for a, b in zip(share, fresh)) > SPLIT_OFF),
                 "variance_ratio": _component_variance_ratio(metrics.get("component_variance"),
                                                             floor.get("component_variance"))}
    diracs = None
    if metrics.get("dirac_fraction") is not None:  # a target with Dirac components: how near the end came
        diracs = {"fraction": [float(v) for v in metrics["dirac_fraction"]],
                  "weights": [float(w) for w in metrics.get("dirac_weight") or ()],
                  "radius": float(problem.rollout.dirac_radius),
                  "median_distance": metrics.get("dirac_distance_median")}
    out = {"missed": bool(failed), "failed": failed, "path": path, "where": where, "split": split,
           "diracs": diracs, "states": list(problem.states),
           "thresholds": {name: threshold for name, threshold in checks}, "floor_factor": MISS_FLOOR,
           "definition": (f"a miss: the end's energy ratio above {MISS_ENERGY_RATIO:g} or its covariance error above "
                          f"{MISS_COV_ERROR:g}, and above {MISS_FLOOR:g} times a fresh target sample's of the "
                          f"rollout's size; the path strays where its mean or covariance deviates from the forward "
                          f"law's at T - t by more than {PATH_DEVIATION:g} (relative)")}
    if failed:
        out["advice"] = _miss_advice(problem, where, path)
    return out


def _percents(values) -> str:
    """'55.0%, 45.0%'."""
    return ", ".join(f"{v:.1%}" for v in values)


def _component_variance_ratio(end, fresh) -> list | None:
    """(K, d): each component's variance of each coordinate at the end over a fresh target sample's
    (None where either has too few points there, or a fresh variance is 0)."""
    if not end or not fresh:
        return None
    return [None if a is None or b is None else [float(u / v) if v > 0 else None for u, v in zip(a, b)]
            for a, b in zip(end, fresh)]


def _component_spread_text(split: dict[str, Any], states: Sequence[str]) -> str:
    """'component 1 (weight 67%): x 4.7, y 2 times; component 2 ...': the coordinates of each
    component whose variance at the end is off a fresh sample's by more than COORDINATE_SPREAD."""
    parts = []
    for k, (w, ratios) in enumerate(zip(split["weights"], split.get("variance_ratio") or ())):
        if ratios is None:
            continue
        off = [(n, r) for n, r in zip(states, ratios)
               if r is not None and not 1 / COORDINATE_SPREAD <= r <= COORDINATE_SPREAD]
        if off:
            parts.append(f"component {k + 1} (weight {w:.0%}) " + ", ".join(f"{n} {r:.2g}" for n, r in off))
    return "; ".join(parts)


def _miss_advice(problem, where: str | None, path: dict[str, Any] | None) -> str:
    """What to change, by the stretch of the path where the rollout first strays."""
    from ...problem.model import has_walls
    from ..train.registry import algorithm_of

    more = (f"more forward.particles (now {problem.forward.particles}), or a time for diffplan to size the run "
            f"to: --budget 10m")
    deep = _deep_brackets(problem)
    if deep:
        more = f"{deep}; or {more}"
    longer = _more_kl_epochs(problem)
    if longer:
        more = f"{longer}; or {more}"
    point = _dirac_as_gaussian(problem)
    if point:
        more = f"{point}; or {more}"
    finer = _finer_dt(problem)
    if finer:
        more = f"{finer}; or {more}"
    short = None
    if not problem.noise.has_density:  # the reverse starts from p^f_T itself: nothing mixes, its spread is undone
        short = (f"a shorter horizon (with `noise: forward` the reverse starts from the forward law at T, which need "
                 f"not mix, and undoes all of its spread): --set horizon={float(f'{problem.horizon / 2:.2g}'):g}")
        if where != "early":
            more = f"{short}; or {more}"
    if where == "late":
        why = ("the forward law narrows fastest towards the target and Algorithm 1's dt grid is coarsest "
               "against it" if algorithm_of(problem).name == "kl" else
               "the scores are sharpest and a KDE of few particles smooths them most")
        return f"the rollout follows the forward law until the last quarter of the path, where {why}: {more}"
    if where == "early":
        tips = []
        if has_walls(problem.domain) and algorithm_of(problem).score_targets and problem.train.walls == "none":
            tips.append("--set train.walls=renormalize (the KDE near the walls pulls particles inwards)")
        if problem.start is not None:  # the target's leg starts where the first leg ends, not at p_n
            tips.append("a longer start.horizon if the forward (start) stage warned that the forward law of "
                        "p_start had not reached p_n: the second leg starts where the first one ends")
        tips.append(short or "a longer horizon if the forward stage warned that its law had not mixed")
        return (f"the rollout strays from the forward law early, in the first half of the path, where the forward "
                f"law is far from the target: {'; '.join(tips)}; else {more}")
    if where == "middle":
        tips = []
        if (problem.obstacles and not problem.rollout.handover and algorithm_of(problem).handover
                and problem.noise.has_density):  # the handover needs a law it blends and a p_n density
            tips.append("with obstacles, the handover to the KDE field where the network knows little, "
                        "--set rollout.handover=0.1")
        return (f"the rollout strays from the forward law in the third quarter of the path, where the forward "
                f"cloud is still wide: {'; '.join([*tips, more])}")
    return f"the rollout's moments follow the forward law, but its end does not meet the target: {more}"


def _kl_from_score() -> str:
    """Algorithm 1's settings from the score network as `--set` flags: what `train.algorithm: auto`
    sets where it picks it (`stage_options.AUTO_KL`; measured on the untuned car,
    docs/results.md#the-kinematic-car-looked-into), so the advice and auto cannot drift apart."""
    from ...problem.stage_options import AUTO_KL

    where = {"init": "train.init", "epochs": "train.kl.epochs", "loss": "train.loss"}  # the kl block's epochs
    return " ".join(f"--set {o}" for o in ("train.algorithm=kl", *(f"{where[k]}={v}" for k, v in AUTO_KL.items())))


#: the advice's flags for Algorithm 1 from the score network
KL_FROM_SCORE = _kl_from_score()


def _deep_brackets(problem) -> str:
    """The advice for a score or kde law of a driftless system that needs brackets of depth
    `KL_DEPTH` or more (where `train.algorithm: auto` picks kl), '' otherwise."""
    from ...problem.auto import bracket_depth
    from ..train.registry import KL_DEPTH, algorithm_of

    if not algorithm_of(problem).score_targets or not problem.dynamics.is_driftless:
        return ""
    depth = bracket_depth(problem.dynamics.inputs, problem.states, problem.domain)
    if depth is None or depth < KL_DEPTH:
        return ""
    return (f"its input fields span every direction only with Lie brackets of depth {depth}, which a law "
            f"fitted to KDE scores steers weakly (the KDE smooths the correlations that drive them): Algorithm 1 "
            f"from the score network, which fits the rollout's end itself, {KL_FROM_SCORE}")


def _more_kl_epochs(problem) -> str:
    """The advice for a `kl` law: twice Algorithm 1's epochs, '' for other laws. Its loss can look
    converged (the cosine schedule's tail makes little of the improvement) while more epochs still
    narrow the end: the 5-D system's covariance error 1.04, 0.53, 0.36 at 600, 1200, 2400 epochs
    (seed 0; docs/results.md#the-5-d-system-with-more-epochs-2026-12-25)."""
    from ..train.registry import algorithm_of

    if algorithm_of(problem).name != "kl":
        return ""
    epochs = int(problem.train.epochs)
    return f"more Algorithm 1 epochs: --set train.kl.epochs={2 * epochs} (now {epochs})"


def _dirac_as_gaussian(problem) -> str:
    """The advice for a target with Dirac components under a law other than the LTI closed form,
    '' otherwise. A law fitted to KDE scores (or fine-tuned from one, or the KDE field itself) is
    no sharper than those scores, and a Dirac has none at tau = 0: the plane onto two Diracs ended
    0.32 from them (median; 0.15 once the tau = 0 snapshot was left out of its fit), and with each
    Dirac a Gaussian of std dirac_radius / 2 stopped at eps = 1e-3 at energy ratio 0.0075
    (docs/results.md#diracs-for-a-learned-law-2026-12-25)."""
    from ..train.registry import algorithm_of

    if not problem.target.atoms() or algorithm_of(problem).name == "gramian":
        return ""
    cov = (problem.rollout.dirac_radius / 2) ** 2
    return (f"the target's Diracs have no score at T, and a law fitted to KDE scores is no sharper than they "
            f"are: give each Dirac the spread the task needs, a Gaussian (for example `cov: {cov:.3g}`, a "
            f"standard deviation of half rollout.dirac_radius), and stop short of T on a grid refined there: "
            f"--set rollout.eps=1e-3")


def _finer_dt(problem) -> str:
    """The advice for a `kl` law whose target's time scale tau is below dt, '' otherwise: Algorithm 1
    fits its law on the dt grid, whose first step from the target steps over tau (the kinematic car,
    tau = 0.01: covariance error 0.32-0.38 over seeds 0-2 at dt = 0.05, 0.16-0.29 at 0.025;
    docs/results.md#the-kinematic-car-at-a-finer-dt-2026-12-25)."""
    from ...problem.auto import target_time_scale
    from ..train.registry import algorithm_of

    if algorithm_of(problem).name != "kl":
        return ""
    tau = target_time_scale(problem.target, problem.dynamics.inputs, problem.states)
    dt = float(problem.dt)
    if tau is None or tau >= dt:
        return ""
    return (f"a finer dt (Algorithm 1 fits its law on the dt grid, whose first step from the target is "
            f"{dt / tau:.2g} times the target's time scale tau = {tau:.2g}): --set dt={dt / 2:g}")


def _off_coordinates(path: dict[str, Any] | None) -> str:
    """'x, y are wider than the target's (variance 2.9, 2.3 times), phi narrower (0.35 times)': the
    coordinates whose end variance is off the target's by more than `COORDINATE_SPREAD`; '' if none."""
    if not path or not path.get("variance_ratio") or not path.get("states"):  # a meta from before them
        return ""
    spread = path["coordinate_spread"]
    pairs = [(name, r) for name, r in zip(path["states"], path["variance_ratio"]) if r is not None]
    parts = []
    for word, pick in (("wider", [(n, r) for n, r in pairs if r > spread]),
                       ("narrower", [(n, r) for n, r in pairs if r < 1.0 / spread])):
        if pick:
            names, ratios = ", ".join(n for n, _ in pick), ", ".join(f"{r:.2g}" for _, r in pick)
            parts.append(f"{names} {'is' if len(pick) == 1 else 'are'} {word} than the target's "
                         f"(variance {ratios} times)")
    return "; ".join(parts)


def _cov_parts_text(path: dict[str, Any] | None) -> str:
    """'45% is in the variance of y (0.275 against 0.19), 17% in the covariance of x and theta
    (0.064 against 0.003)': `covariance_parts` in words; '' without them (a meta from before them)."""
    if not path or not path.get("cov_parts") or not path.get("states"):
        return ""
    names = path["states"]
    words = []
    for k, p in enumerate(path["cov_parts"]):
        what = (f"the variance of {names[p['i']]}" if p["i"] == p["j"] else
                f"the covariance of {names[p['i']]} and {names[p['j']]}")
        words.append(f"{p['share']:.0%} {'is ' if k == 0 else ''}in {what} ({p['value']:.3g} against "
                     f"{p['target']:.3g})")
    return ", ".join(words)


def target_miss_warning(miss: dict[str, Any] | None) -> str | None:
    """The warning for an end that misses the target, None when it meets it (or nothing was measured)."""
    if not miss or not miss.get("missed"):
        return None
    parts = []
    for f in miss["failed"]:
        label = {"energy_ratio": "energy ratio", "cov_error": "covariance error"}[f["name"]]
        floor = f"; a fresh target sample scores {f['floor']:.2g}" if f["floor"] is not None else ""
        parts.append(f"{label} {f['value']:.3g} (threshold {f['threshold']:g}{floor})")
    text = "warning: rollout: the end misses the target: " + ", ".join(parts) + "."
    path = miss.get("path")
    if path is not None and path["onset"] is not None:
        j = path["onset"]
        dev = [v for v in (path["mean"][j], path["cov"][j]) if v is not None]
        text += (f"\n  The path strays from the forward law from t = {path['t'][j]:.4g} (T - t = "
                 f"{path['forward_t'][j]:.4g}): deviation {max(dev):.2g} (threshold {path['threshold']:g})")
        ratio = path.get("trace_ratio")
        if ratio is not None and abs(ratio - 1) > PATH_DEVIATION:
            text += f"; the end is {'wider' if ratio > 1 else 'narrower'} than the target (trace ratio {ratio:.2g})"
        text += "."
    by_state = _off_coordinates(path)
    if by_state:
        text += f"\n  At the end, {by_state}."
    split = miss.get("split")
    if split:
        verdict = ("the split between the components is off" if split["off"] else
                   f"within {split['threshold']:.0%} of it in every component")
        text += (f"\n  The end holds {_percents(split['share'])} of the particles at the target's components, "
                 f"against {_percents(split['fresh'])} for a fresh target sample (weights "
                 f"{_percents(split['weights'])}; each point "
                 f"counted at the component of the largest weighted density): {verdict}.")
        spread = _component_spread_text(split, miss.get("states") or ())
        if spread:
            text += (f"\n  Within the components the end's variances are off a fresh target sample's (times "
                     f"theirs): {spread}.")
    diracs = miss.get("diracs")
    if diracs:
        med = diracs.get("median_distance")
        text += (f"\n  At the end, {_percents(diracs['fraction'])} of the particles lie within rollout.dirac_radius = "
                 f"{diracs['radius']:g} of the target's Diracs (weights {_percents(diracs['weights'])})"
                 + (f"; the median distance to the nearest is {med:.2g}" if med is not None else "") + ".")
    if any(f["name"] == "cov_error" for f in miss["failed"]):
        parts = _cov_parts_text(path)
        if parts:
            text += f"\n  Of the covariance's difference from the target's at the end, {parts}."
    return text + f"\n  {miss['advice'][0].upper()}{miss['advice'][1:]}."
