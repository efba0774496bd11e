"""A time budget: the sizes that make a run take about that long on this machine (docs/cli.md#a-time-budget).

    diffplan run problem.yaml --budget 5m        # or `budget: 5m` in the file

    plan = plan_budget(path, overrides, 300.0, cache=cache)
    plan.sets        # ["forward.particles=9100", "train.epochs=9100", ...]: `--set` strings
    plan.lines()     # what the command prints before it starts

How the sizes are chosen:

1. A probe: the problem's own stages (check, forward, train, rollout, with a `start` its first
   leg's too) run through the cache at small sizes (`PROBE_*`), so this machine's speed on this
   problem is measured, not assumed. Being cache entries, the probe's timings are found again by
   the next command, so the same budget gives the same sizes (and keys) on later runs.
2. A cost model: each stage's time is its probe time times the ratio of the work the candidate
   sizes ask for to the probe's (the work counted as `benchmarks/bench_pipeline.py` counts it:
   particle-steps, KDE kernel terms, fit steps, the validations the fit makes, its diagnostics,
   rollout particles), plus `STARTUP_S` and `REPORT_S`.
3. One factor a scales every size the budget may change (the knobs, `knobs`): forward.particles,
   train.epochs (Algorithm 1: its epochs), train.fit_particles and train.extra_queries where they
   are set, each rounded to two digits and held within [minimum, maximum]. a is the root of
   total(a) = budget, found by bisection; the kernel terms grow like a^2, the rest like a.
   Algorithm 1 from the score network (train.init = score): above the base sizes every size
   scales by a; below them its fine-tune gives way first (train.kl.epochs down to 0, where the
   law is the score fit's), and only then do the score fit's sizes shrink.

What the command line sets with `--set` is the user's and is never scaled; the file's values
(or the defaults) are the base the factor multiplies.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["STARTUP_S", "REPORT_S", "PROBE_PARTICLES", "PROBE_SNAPSHOTS", "PROBE_EPOCHS", "PROBE_KL_EPOCHS",
           "PROBE_ROLLOUT", "Knob", "Plan", "parse_duration", "format_duration", "knobs", "plan_budget"]

STARTUP_S = 3.0  # a command's imports and start, not measured by the probe
REPORT_S = 8.0  # the report's figures and animation (about 5 to 8 s on a 2-core machine)
PROBE_PARTICLES = 4000  # forward particles of the probe, whatever the problem has: below about
# this many the KDE targets run at half their speed per kernel term, and the estimate doubles
PROBE_SNAPSHOTS = 4  # its forward snapshots: the KDE targets' work is per snapshot
PROBE_EPOCHS = 300  # its score-fit steps (the first hundred run slower than the rest)
PROBE_KL_EPOCHS = 4  # its Algorithm 1 epochs (each a backpropagated rollout)
PROBE_ROLLOUT = 500  # its rollout particles where the field sums over the forward particles (else the run's)
CHECKPOINT_ROWS = 2_000  # a checkpoint costs about as much as a validation on this many rows


def parse_duration(text: Any) -> float:
    """Seconds, from a number (seconds) or a text such as 90s, 5m, 2m30s, 1.5h."""
    t = str(text).strip().lower()
    unit = {"s": 1.0, "m": 60.0, "h": 3600.0}
    if re.fullmatch(r"\d+(\.\d*)?", t):
        seconds = float(t)
    else:
        parts = re.findall(r"(\d+(?:\.\d*)?)\s*([hms])", t)
        if not parts or re.sub(r"(\d+(?:\.\d*)?)\s*([hms])", "", t).strip():
            raise ValueError(f"expected a time such as 90s, 5m, 2m30s or 1h (or seconds), got {text!r}")
        seconds = sum(float(n) * unit[u] for n, u in parts)
    if not seconds > 0:
        raise ValueError(f"expected a time above zero, got {text!r}")
    return seconds


def format_duration(seconds: float) -> str:
    """90 -> "1 min 30 s"; 42.3 -> "42 s"."""
    s = int(round(seconds))
    return f"{s // 60} min {s % 60} s" if s >= 60 else f"{s} s"


@dataclasses.dataclass(frozen=True)
class Knob:
    """A size the budget scales: `option` (a --set path), its base value and its range."""

    option: str
    base: int
    minimum: int
    maximum: int

    def at(self, a: float) -> int:
        return int(min(self.maximum, max(self.minimum, _two_digits(self.base * a))))


def _two_digits(x: float) -> int:
    if x < 100:
        return max(1, int(round(x)))
    step = 10 ** (int(math.floor(math.log10(x))) - 1)
    return int(round(x / step) * step)


def knobs(problem, fixed: set[str]) -> list[Knob]:
    """The sizes the budget may scale for this problem's algorithm, less those in `fixed` (set on
    the command line)."""
    from ..stages.train.registry import algorithm_of

    algo = algorithm_of(problem).name
    f, t = problem.forward, problem.train
    warm = problem.train_init if algo == "kl" else None  # Algorithm 1 from the score network
    out = []
    if algo in ("score", "kde") or warm is not None:
        out.append(Knob("forward.particles", f.particles, 500, 100_000))
    fit, prefix = (t, "train.") if algo == "score" else (warm, "train.score.")
    if fit is not None:  # the score fit: the score law's, or the warm start's (its options in train.score)
        out.append(Knob(f"{prefix}epochs", fit.epochs, 100, 50_000))
        if fit.fit_particles:
            out.append(Knob(f"{prefix}fit_particles", fit.fit_particles, 200, 100_000))
        if fit.extra_queries:
            out.append(Knob(f"{prefix}extra_queries", int(fit.extra_queries), 200, 50_000))
    if algo == "kl":
        out.append(Knob("train.kl.epochs", t.epochs, 10, 20_000))
    # `--set train.<option>` sets the option of every block too (the score fit's and the kl block's)
    return [k for k in out if k.option not in fixed
            and not (k.option.count(".") == 2 and f"train.{k.option.split('.')[-1]}" in fixed)]


@dataclasses.dataclass
class Plan:
    """What a budget chose: the `--set` strings, the scale, the estimate per stage, a note."""

    seconds: float
    scale: float
    values: dict[str, tuple[int, int]]  # option -> (base, chosen)
    estimate: dict[str, float]  # seconds per part of the run, as the model predicts them
    note: str = ""

    @property
    def sets(self) -> list[str]:
        return [f"{k}={v}" for k, (_, v) in self.values.items()]

    @property
    def total(self) -> float:
        return float(sum(self.estimate.values()))

    def reason(self, option: str) -> str:
        base, chosen = self.values[option]
        return (f"budget {format_duration(self.seconds)}: {base} -> {chosen}, for an estimated "
                f"{format_duration(self.total)} on this machine (docs/cli.md#a-time-budget)")

    @property
    def resolved(self) -> tuple[tuple[str, Any, str], ...]:
        return tuple((k, v, self.reason(k)) for k, (_, v) in self.values.items())

    def lines(self) -> list[str]:
        head = f"budget {format_duration(self.seconds)}: "
        if self.values:
            head += ", ".join(f"{k} {b} -> {v}" for k, (b, v) in self.values.items())
        else:
            head += "nothing to scale"
        parts = ", ".join(f"{k} {format_duration(v)}" for k, v in self.estimate.items() if v >= 0.5)
        out = [head, f"  estimated {format_duration(self.total)} ({parts})"]
        if self.note:
            out.append(f"  {self.note}")
        return out


def plan_budget(path: str | Path, overrides: Sequence[str], seconds: float, *, cache, device: str = "cpu",
                threads: int = 0, measure: bool = True) -> Plan | None:
    """The sizes for a run of `path` (with `overrides`) that takes about `seconds`.

    Args:
        path: the problem file.
        overrides: the user's `--set` strings (never scaled).
        seconds: the budget.
        cache: the `Cache` the probe's stages go through.
        device, threads: as the run's.
        measure: run the probe if it is not cached (False: None then, nothing is computed).

    Returns:
        The `Plan`, or None (measure False and no probe in the cache).
    """
    from ..problem.loader import load_problem
    from ..problem.overrides import parse_override
    from ..stages.train.registry import algorithm_of
    from .runner import Pipeline

    problem = load_problem(path, overrides)
    fixed = {parse_override(o).key for o in overrides}
    algo = algorithm_of(problem).name
    ks = knobs(problem, fixed)
    probe_sets = _probe_sets(problem, algo)
    probe = load_problem(path, [*overrides, *probe_sets])
    pipe = Pipeline(probe, cache=cache, device=device, threads=threads, overrides=[*overrides, *probe_sets])
    stages = ["check", *(s for s in pipe.needed("rollout") if s != "check")]
    missing = any(cache.get(s, pipe.key(s)) is None for s in stages)
    if missing and not measure:
        return None
    from ..progress import log

    if missing:
        log(f"budget: measuring this machine on a small run of the problem ({probe.forward.particles} particles, "
            f"{probe_sets[-1]}) ...")
    with contextlib.redirect_stderr(io.StringIO()):  # the probe's own lines and warnings are not the run's
        arts = {s: pipe.get(s) for s in stages}
    measured = {s: _times(s, arts[s]) for s in stages}
    probe_total = sum(sum(v.values()) for s, v in measured.items() if s != "check")
    fixed_s = {"start-up": STARTUP_S, "check": measured["check"]["all"], "probe": probe_total, "report": REPORT_S}

    # Algorithm 1 from the score network: below the base sizes its fine-tune gives way first (its epochs
    # down to 0, where the law is the score fit's), then the score fit's sizes shrink
    late = [k for k in ks if k.option == "train.kl.epochs" and problem.train_init is not None]

    def sizes(a: float) -> dict[str, int]:
        if not late or a >= 1.0:
            return {k.option: k.at(a) for k in ks}
        if a >= 0.5:
            return {k.option: int(round(k.base * (a - 0.5) / 0.5)) if k in late else k.at(1.0) for k in ks}
        return {k.option: 0 if k in late else k.at(2.0 * a) for k in ks}

    def estimate(a: float) -> dict[str, float]:
        values = sizes(a)
        est = dict(fixed_s)
        for s in stages:
            if s == "check":
                continue
            leg = probe.start_problem if s.startswith("start_") else probe
            real = problem.start_problem if s.startswith("start_") else problem
            name = s.removeprefix("start_")
            est[s] = sum(measured[s][part] * _work(name, part, real, values, algo)
                         / max(_work(name, part, leg, {}, algo), 1e-12) for part in measured[s])
        return est

    def total(a: float) -> float:
        return float(sum(estimate(a).values()))

    # below lo every size is at its minimum, above hi at its maximum
    lo = min([k.minimum / k.base for k in ks if k not in late] or [1.0]) / (2.0 if late else 1.0)
    hi = max([k.maximum / k.base for k in ks] or [1.0])
    note = ""
    if not ks:
        a = 1.0
        note = ("every size it scales is set with --set" if knobs(problem, set())
                else f"the {algo} law has no size the budget scales")
    elif total(lo) > seconds:
        a = lo
        note = (f"the budget is too short: at the smallest sizes the run is estimated at "
                f"{format_duration(total(lo))}")
    elif total(hi) < seconds:
        a = hi
        note = "the sizes reached their maximum before the budget"
    else:
        lo_, hi_ = math.log(lo), math.log(hi)
        for _ in range(60):
            mid = 0.5 * (lo_ + hi_)
            lo_, hi_ = (mid, hi_) if total(math.exp(mid)) < seconds else (lo_, mid)
        a = math.exp(0.5 * (lo_ + hi_))
    chosen = sizes(a)
    values = {k.option: (k.base, chosen[k.option]) for k in ks}
    return Plan(seconds=seconds, scale=a, values=values, estimate=estimate(a), note=note)


def _refusal(why: str):
    from ..errors import DiffplanError

    return DiffplanError(f"budget: not available with {why}; set the sizes by hand (--set), or drop the budget")


def _probe_sets(problem, algo: str) -> list[str]:
    """The probe's sizes: the problem's own where they are smaller."""
    f, t, r = problem.forward, problem.train, problem.rollout
    n = PROBE_PARTICLES
    sets = [f"forward.particles={n}", f"forward.snapshots={min(int(f.snapshots), PROBE_SNAPSHOTS)}"]
    if r.handover > 0 or algo == "kde":  # a rollout whose field sums over the forward particles
        sets.append(f"rollout.particles={min(r.particles, PROBE_ROLLOUT)}")
    warm = problem.train_init if algo == "kl" else None
    fit, prefix = (t, "train.") if algo != "kl" else (warm, "train.score.")
    if fit is not None and fit.fit_particles:
        sets.append(f"{prefix}fit_particles={min(fit.fit_particles, n)}")
    if fit is not None and (algo == "score" or warm is not None) and fit.extra_queries:
        sets.append(f"{prefix}extra_queries={min(int(fit.extra_queries), n)}")
    if algo == "score" or warm is not None:
        sets.append(f"{prefix}epochs={PROBE_EPOCHS}")
    if algo == "kl":
        sets.append(f"train.kl.epochs={PROBE_KL_EPOCHS}")
    elif algo != "score":
        sets.append(f"train.epochs={t.epochs}")
    return sets


def _times(stage: str, art) -> dict[str, float]:
    """The probe stage's seconds, by part (train: the KDE targets, the fit and the rest)."""
    wall = float(art.manifest.get("wall_s") or 0.0)
    timing = art.meta.get("timing", {}) if stage.removeprefix("start_") == "train" else {}
    init = (art.meta.get("init") or {}).get("timing", {}) if stage.removeprefix("start_") == "train" else {}
    if "targets_s" in init and "fit_s" in init and "fit_s" in timing:  # kl from the score network
        parts = _fit_parts(init, wall - float(timing["fit_s"]))
        return {**parts, "kl": float(timing["fit_s"])}
    if "targets_s" in timing and "fit_s" in timing:
        return _fit_parts(timing, wall)
    return {"all": wall}


def _fit_parts(timing: dict[str, Any], wall: float) -> dict[str, float]:
    """A score fit's seconds by part (the KDE targets, the steps, their warm-up, the validations, the
    rest of `wall`), from its meta's `timing`."""
    targets, fit = float(timing["targets_s"]), float(timing["fit_s"])
    evals = min(fit, float(timing.get("eval_s", 0.0)))
    steps = fit - evals
    # the marginal step time: the median over the second half of the fit of the time per step
    # between two validations. The first steps are slower (allocation, thread start), a cost the
    # real fit pays once too; the median leaves out the intervals another process slowed
    marks = [(int(e), float(s)) for e, s in timing.get("step_marks", [])]
    half = [m for m in marks if m[0] >= marks[-1][0] / 2] if marks else []
    rates = sorted((b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(half, half[1:]) if b[0] > a[0])
    marginal = min(steps, rates[len(rates) // 2] * marks[-1][0]) if rates else steps
    return {"targets": targets, "steps": marginal, "warm-up": steps - marginal, "evals": evals,
            "rest": max(0.0, wall - targets - fit)}


def _work(stage: str, part: str, problem, values: dict[str, int], algo: str) -> float:
    """The work of one part of a stage at the sizes `values` (options absent: the problem's own)."""
    f, t, r = problem.forward, problem.train, problem.rollout
    N = values.get("forward.particles", f.particles)
    if stage == "forward":
        return float(N)
    if part == "warm-up":
        return 1.0
    if stage == "rollout":  # the probe's rollout is the run's, but where its field sums over the particles
        return float(r.particles) * N if (r.handover > 0 or algo == "kde") else 1.0
    # train
    prefix = "train."
    if algo == "kl":
        if part in ("kl", "all") or problem.train_init is None:
            return float(values.get("train.kl.epochs", t.epochs))
        t, prefix = problem.train_init, "train.score."  # a part of its warm start's score fit
    elif algo != "score":
        return float(N)
    from ..stages.train.fit_quality import FLOOR_POINTS
    from ..stages.train.score import VALIDATION_ROWS, VALIDATIONS

    K = int(problem.forward.snapshots)
    n = min(values.get(f"{prefix}fit_particles", t.fit_particles) or N, N)
    M = values.get(f"{prefix}extra_queries", int(t.extra_queries))
    if part == "targets":
        return float(K) * (n + M) * N
    E = values.get(f"{prefix}epochs", t.epochs)
    if part == "steps":
        return float(E)  # at the same minibatch size
    samples = K * (n + M)
    rows = min(VALIDATION_ROWS, max(1, int(round(t.val_fraction * samples))))
    if part == "rest":  # the fit's diagnostics: the targets' noise at FLOOR_POINTS held-out rows, KDEs of N
        return float(min(FLOOR_POINTS, rows)) * N
    # evals: one before the first step and one every epochs // VALIDATIONS steps, each a forward pass over
    # the held-out rows and a checkpoint (about as much as CHECKPOINT_ROWS rows)
    return (1 + E // max(1, E // VALIDATIONS)) * (rows + CHECKPOINT_ROWS)
