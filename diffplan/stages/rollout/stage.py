"""Stage `rollout`: the learned feedback applied to fresh particles, measured against the target.

    meta = run_rollout(problem, system, controller, forward, out)   # meta["metrics"]
    data = load_rollout(out, meta)                                 # RolloutData

Particles start from p_n (or, with `noise: forward`, the exact p^f_T of an LTI
system or the forward process's terminal particles) and follow the
deterministic reverse ODE xdot = g0(x) + G(x) pi(t, x) from t = 0 to T - eps
(docs/theory.md#why-the-reverse-feedback-works and
docs/theory.md#the-reverse-rollout), with the geometry's reflection at the
boundary and obstacles.

The ODE scheme (`rollout.integrator`: euler, heun, rk4 on the time grid
`rollout.grid`: uniform, dense_end; or dopri5, which chooses its steps by error
control and lands on the snapshot times) comes from `diffplan.solvers`
(`solvers.ode`, `solvers.grids`, `solvers.embedded`). A controller with a
`prepare(times)` method is handed every time the scheme will evaluate it
(`solvers.ode.evaluation_times`) before the rollout (dopri5: before each step,
that step's stage times), so it can precompute per-time pieces in one batch (the
gramian law does).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ...errors import NumericalError, StageError
from ...jsonutil import jsonable
from ...pipeline.fileio import save_npy, write_json
from ...progress import log, progress
from ...solvers import INTEGRATORS, ODE_SCHEMES
from ...solvers.embedded import integrate
from ...solvers.grids import GRIDS
from ...solvers.ode import Field, evaluation_times
from ..train.registry import algorithm_of
from .controls import ControlRecord, bounds_warning
from .diagnose import (
    RolloutWatch,
    effort_warning,
    forward_cloud_warning,
    leaving_forward_cloud,
    nearest_snapshot,
    put_back_warning,
    target_miss,
    target_miss_warning,
)

if TYPE_CHECKING:  # annotations only
    from ...numerics.system import CompiledSystem
    from ...problem.model import Problem
    from ..forward.stage import ForwardData
    from ..train.controller import Controller

__all__ = [
    "MAX_STORED_TIMES", "RolloutResult", "closed_loop", "reverse_rollout", "start_particles", "time_resolved",
    "rollout_grid", "RolloutPlan", "rollout_plan", "two_leg_plan", "StartLeg", "run_rollout", "RolloutData",
    "load_rollout", "RETAKE_SUBSTEPS", "RETAKE_BUDGET", "has_obstacles", "retake_budget", "budget_left", "retake_step",
]

# Stored trajectories are thinned to at most this many times (always keeping t = 0 and the end).
MAX_STORED_TIMES = 1001
FRAME_PARTICLES = 1000  # the swarm in the animation's frames: the first this many particles


# ------------------------------------------------------------------- the ODE
@dataclass
class RolloutResult:
    terminal: Any  # (N, d) tensor
    snapshots: Any  # (S, N, d) tensor at times[snapshot_index]
    snapshot_index: np.ndarray  # (S,) indices into times
    trajectories: Any  # (n_times, n_traj, d) at times[stored_index]
    stored_index: np.ndarray
    crossings: Any  # (N,) int: steps that entered an obstacle
    reflections: Any  # (N,) int: steps put back at the domain boundary
    effort: Any  # (N,) int |u|^2 dt
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the end of every step taken, and t = 0
    steps: dict[str, Any] = field(default_factory=dict)  # accepted, rejected, h_min, h_max, evaluations
    first_crossings: Any = None  # (N,) int: those of the steps before `split` (a start's first leg), or None


def closed_loop(system, controller, record: Callable[[float, Any], None] | None = None) -> Field:
    """f(t, x) = (g0(x) + G(x) pi(t, x), pi(t, x)), with u computed in the controller's dtype.

    record(t, u) is called with what the law asks for before its saturation (a `Controller`'s
    `unsaturated`), e.g. a `controls.ControlRecord`."""
    ask = getattr(controller, "unsaturated", None) if record is not None else None
    saturation = getattr(controller, "saturation", None)

    def f(t: float, x):
        if ask is None:
            u = controller(float(t), x)
        else:
            u = ask(float(t), x)
            record(float(t), u)
            if saturation is not None:
                u = saturation(u)
        u = u.to(x.dtype)
        return system.velocity(x, u), u

    return f


def _check_field(f: Field, x0, m: int) -> None:
    """Evaluate the closed loop once and say in words what is wrong with its shapes."""
    v, u = f(0.0, x0)
    B, d = x0.shape
    if tuple(u.shape) != (B, m):
        raise StageError(f"the controller must return inputs of shape (batch, controls) = ({B}, {m}), "
                         f"but got {tuple(u.shape)}")
    if tuple(v.shape) != (B, d):
        raise StageError(f"the closed-loop velocity must be of shape ({B}, {d}), but got {tuple(v.shape)}")


class _Path:
    """What the rollout keeps of each accepted step: the reflection at walls and obstacles (with its
    counts), the effort, the step's end time, the stored trajectories and the snapshots."""

    def __init__(self, x0, t0: float, geometry, n_traj: int, snap_stops: set[int], watch=None,
                 split: float | None = None):
        import torch

        B = x0.shape[0]
        self.geometry, self.n_traj, self.snap_stops, self.watch = geometry, n_traj, snap_stops, watch
        self.crossings = torch.zeros(B, dtype=torch.long, device=x0.device)
        self.split = split  # the steps that begin before it count into first_crossings too
        self.first_crossings = None if split is None else torch.zeros_like(self.crossings)
        self.reflections = torch.zeros(B, dtype=torch.long, device=x0.device)
        self.effort = torch.zeros(B, dtype=x0.dtype, device=x0.device)
        self.times, self.traj = [float(t0)], [x0[:n_traj].clone()]
        self.snaps = {0: (0, x0.clone())} if 0 in snap_stops else {}

    def step(self, stop: int, t_new: float, x, x_new, de, reflected=None):
        """The step x -> x_new (stop: the index of the stop it lands on, or -1) -> (the state the
        integration goes on from, the (B,) mask of particles the reflection moved, or None).
        reflected: the step's (reflected state, hit) where the caller has it already (`retake_step`),
        else the geometry's reflection of it."""
        moved = None
        if self.geometry is not None:
            x_ref, hit = reflected if reflected is not None else self.geometry.reflect(x, x_new)
            moved = (x_ref != self.geometry.wrap(x_new)).any(1)
            self.crossings += hit.long()
            if self.first_crossings is not None and self.times[-1] < self.split:
                self.first_crossings += hit.long()
            self.reflections += (moved & ~hit).long()
            x_new = x_ref
        if self.watch is not None:
            self.watch(self.times[-1], float(t_new), x_new, de)
        self.effort += de
        self.times.append(float(t_new))
        self.traj.append(x_new[:self.n_traj].clone())
        if stop in self.snap_stops:
            self.snaps[stop] = (len(self.times) - 1, x_new.clone())
        return x_new, moved

    def result(self, x, snap_stops: np.ndarray, steps: dict[str, Any]) -> RolloutResult:
        import torch

        n = len(self.times) - 1
        stride = max(1, math.ceil(n / (MAX_STORED_TIMES - 1)))
        stored = np.unique(np.append(np.arange(0, n + 1, stride), n))
        return RolloutResult(
            terminal=x, snapshots=torch.stack([self.snaps[k][1] for k in snap_stops]),
            snapshot_index=np.array([self.snaps[k][0] for k in snap_stops], dtype=int),
            trajectories=torch.stack([self.traj[i] for i in stored]), stored_index=stored,
            crossings=self.crossings, reflections=self.reflections, effort=self.effort,
            times=np.array(self.times, dtype=np.float64), steps=steps, first_crossings=self.first_crossings)


def reverse_rollout(f: Field, x0, times: np.ndarray, *, integrator: str = "rk4", geometry=None,
                    snapshot_index: np.ndarray | None = None, n_traj: int = 0, label: str = "rollout",
                    rtol: float = 1e-5, atol: float = 1e-6, max_step: float | None = None,
                    prepare: Callable[[np.ndarray], None] | None = None,
                    watch: Callable[[float, float, Any, Any], None] | None = None,
                    split: float | None = None, retake: Field | None = None) -> RolloutResult:
    """Integrate xdot = f(t, x) over `times` from x0, reflecting each step
    (docs/theory.md#the-reverse-rollout).

    A fixed-step scheme steps from each time of `times` to the next. An adaptive one (a scheme
    with an embedded pair: dopri5) chooses its steps by error control and lands exactly on
    each time of `times` (t = 0, the snapshot times, the end).

    Args:
        f: the closed-loop field f(t, x) -> (B, d) (`closed_loop(system, controller)`).
        x0: the start particles, a (B, d) tensor.
        times: the time grid (an adaptive scheme: the times it must pass), increasing.
        integrator: a name in `solvers.ODE_SCHEMES`.
        geometry: an object with reflect(x_prev, x_new) -> (x, hit) and wrap(x), or None
            (R^d, nothing to reflect).
        snapshot_index: indices into `times` where the whole cloud is recorded (default: the end).
        n_traj: how many particles' trajectories are recorded (at most MAX_STORED_TIMES times).
        label: the progress bar's name.
        rtol: an adaptive scheme's relative tolerance.
        atol: an adaptive scheme's absolute tolerance.
        max_step: an adaptive scheme's largest step (None: unbounded).
        prepare: called with the times the field will be evaluated at before it is (a fixed
            scheme: all of them at once; an adaptive one: each step's), e.g. the gramian law's.
        watch: called after each accepted step as watch(t, t_new, x_new, effort) with the step's end
            state (reflected) and its effort per particle; it may raise (`diagnose.RolloutWatch`).
        split: a time of `times` (a start's first leg ends there): the obstacle crossings of the
            steps before it are counted apart too (`RolloutResult.first_crossings`).
        retake: the field a fixed scheme's step that enters an obstacle is retaken with, in
            RETAKE_SUBSTEPS substeps for those particles only (None: f itself; `retake_step`).

    Returns:
        `RolloutResult`: the terminal cloud, snapshots, trajectories, control effort, the times
        of the steps taken (`snapshot_index`, `stored_index` index them) and the step counts.

    Raises:
        NumericalError: the particles are not finite after a fixed step, or an adaptive scheme's
            step size collapsed.
    """
    import torch

    if integrator not in ODE_SCHEMES:
        raise StageError(f"unknown integrator {integrator!r}: expected one of {sorted(ODE_SCHEMES)}")
    scheme = INTEGRATORS[integrator]
    n = len(times) - 1
    snap_stops = np.array([n] if snapshot_index is None else snapshot_index, dtype=int)
    evaluations = [0]

    def counted(field: Field) -> Field:  # intermediate stages see wrapped angles, like the particles
        def g(t, x):
            evaluations[0] += 1
            return field(t, x if geometry is None else geometry.wrap(x))
        return g

    stage_f = counted(f)
    retake_f = stage_f if retake is None else counted(retake)

    path = _Path(x0, float(times[0]), geometry, n_traj, set(snap_stops.tolist()), watch, split)
    x = x0.clone()
    with torch.no_grad():
        if scheme.pair is None:
            x, steps = _fixed_steps(scheme, stage_f, x, times, path, label, prepare, retake_f)
        else:
            x, steps = _adaptive_steps(scheme.pair, stage_f, x, times, path, label, prepare,
                                       rtol=rtol, atol=atol, max_step=max_step)
    return path.result(x, snap_stops, {**steps, "evaluations": evaluations[0]})


# A fixed step that enters an obstacle is retaken, for the particles it put in, in this many
# substeps (each reflected), then in the next count for those the substeps still put in; only a
# particle whose finest substeps enter is put back and counted (docs/theory.md#handover-and-obstacle-guard)
RETAKE_SUBSTEPS = (4, 16, 64)
# the substeps of a whole rollout at most this share of its particle steps, and their batches at most
# this share of its steps (plus one step's every level): past either, a step that enters is put back as
# before (where the field points into an obstacle, a characteristic face, every retake enters too, and
# 84 substeps a step would multiply the rollout's time)
RETAKE_BUDGET = 0.25


def has_obstacles(geometry) -> bool:
    """Whether `geometry` has obstacles, whose steps `retake_step` retakes."""
    return geometry is not None and bool(getattr(geometry, "obstacles", ()))


def retake_budget(steps: int, particles: int) -> list[int]:
    """`retake_step`'s budget for a rollout of `steps` steps of `particles` particles: [particle substeps,
    substep batches] (enough batches for one step's every level however short the grid)."""
    return [int(RETAKE_BUDGET * steps * particles), int(RETAKE_BUDGET * steps) + sum(RETAKE_SUBSTEPS)]


def budget_left(budget: list[int], full: list[int]) -> float:
    """The share of `full` that `budget` has left, the smaller of its two."""
    return min(left / all_ if all_ else 0.0 for left, all_ in zip(budget, full))


def retake_step(scheme, f: Field, t: float, dt: float, x, x_new, de, geometry, budget: list[int],
                rows_field: Callable[[Any], Field] | None = None) -> tuple[Any, Any, tuple[Any, Any], int]:
    """The step x -> x_new of the particles it puts into an obstacle, retaken in substeps of the
    same scheme -> (x_new, de, the step's (reflected state, hit), how many particle steps were
    retaken): a particle retaken without entering keeps its substeps' end and no hit.
    budget: [the particle substeps left, the substep batches left]; a level that would overspend
    either is not taken (nor the finer ones). rows_field(rows): the field of the particles `rows`
    alone, where f holds something per particle (a held input, a measurement error); None: f.

    The guard bounds the approach to an obstacle by the distance times a rate (1 / (2 dt)), so the
    guarded flow stays outside; a step of dt follows it only while the field changes little over
    the step. Where it does not (the far field of a narrow KDE near T sends a straggler across a
    wall within one step), the substeps follow the flow round the obstacle instead of mirroring
    the step back. The substeps see the field without the controls' record (`retake`)."""
    import torch

    x_ref, hit = geometry.reflect(x, x_new)
    rows = hit.nonzero().squeeze(1)
    if not rows.numel():
        return x_new, de, (x_ref, hit), 0
    settled = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
    retaken = 0
    x_new, de = x_new.clone(), de.clone()
    for n in RETAKE_SUBSTEPS:
        if not rows.numel() or n * int(rows.numel()) > budget[0] or n > budget[1]:
            break
        budget[0] -= n * int(rows.numel())
        budget[1] -= n
        retaken += int(rows.numel())
        h = dt / n
        f_rows = f if rows_field is None else rows_field(rows)
        y, e = x[rows], torch.zeros_like(de[rows])
        entered = torch.zeros(rows.numel(), dtype=torch.bool, device=x.device)
        for j in range(n):
            y_new, ej = scheme.step(f_rows, t + j * h, y, h)
            bad = ~(torch.isfinite(y_new).all(1) & torch.isfinite(ej))  # such a particle keeps the step of dt
            y, h_hit = geometry.reflect(y, torch.where(bad.unsqueeze(1), y, y_new))
            entered |= h_hit | bad
            e = e + ej
        ok = ~entered
        keep = rows[ok]
        x_new[keep], de[keep] = y[ok].to(x_new.dtype), e[ok].to(de.dtype)
        settled[keep] = True
        rows = rows[~ok]
    if bool(settled.any()):  # each substep was reflected already
        x_ref[settled] = geometry.wrap(x_new[settled])
        hit = hit & ~settled
    return x_new, de, (x_ref, hit), retaken


def _fixed_steps(scheme, f: Field, x, times: np.ndarray, path: _Path, label: str, prepare,
                 retake: Field | None = None) -> tuple[Any, dict]:
    """Every step of the grid `times`; with obstacles, a step that enters one is retaken in
    substeps for the particles it puts in (`retake_step`)."""
    import torch

    if prepare is not None:
        prepare(evaluation_times(times, scheme))
    n = len(times) - 1
    obstacles = has_obstacles(path.geometry)
    full = retake_budget(n, x.shape[0])
    retaken, budget = 0, list(full)
    with progress(label, total=n) as bar:
        for k in range(n):
            t, dt = float(times[k]), float(times[k + 1] - times[k])
            x_new, de = scheme.step(f, t, x, dt)
            if not bool(torch.isfinite(x_new).all()):
                bad = int((~torch.isfinite(x_new).all(1)).sum())
                raise NumericalError(f"the rollout diverged: {bad} particles are not finite after step "
                                     f"{k + 1} (t = {times[k + 1]:.6g}); near a Dirac target try --set "
                                     f"rollout.eps=1e-3 --set rollout.integrator=dopri5, or --set "
                                     f"rollout.grid=dense_end, or more rollout.steps")
            reflected = None  # with obstacles, `retake_step` reflects the step (once) and hands it on
            if obstacles:
                x_new, de, reflected, count = retake_step(scheme, retake or f, t, dt, x, x_new, de, path.geometry,
                                                      budget)
                retaken += count
            x, _ = path.step(k + 1, float(times[k + 1]), x, x_new, de, reflected)
            bar.advance(1)
    dts = np.diff(times)
    return x, {"accepted": n, "rejected": 0, "h_min": float(dts.min(initial=np.inf)),
               "h_max": float(dts.max(initial=0.0)), "retaken": retaken,
               "retake_budget_left": budget_left(budget, full)}


# the adaptive rollout's progress bar: the fraction of the time span done, in these units
PROGRESS_UNITS = 1000


def _adaptive_steps(pair, f: Field, x, times: np.ndarray, path: _Path, label: str, prepare, *,
                    rtol: float, atol: float, max_step: float | None) -> tuple[Any, dict]:
    """Steps chosen by the pair's error control, landing on every time of `times`."""
    span = float(times[-1] - times[0])
    if span <= 0:
        return x, {"accepted": 0, "rejected": 0, "h_min": 0.0, "h_max": 0.0}
    with progress(label, total=PROGRESS_UNITS) as bar:
        def on_step(stop, t_new, x, x_new, de):
            bar.advance(PROGRESS_UNITS * (t_new - path.times[-1]) / span, t=t_new)
            return path.step(stop, t_new, x, x_new, de)

        x, stats = integrate(pair, f, x, times, rtol=rtol, atol=atol, max_step=max_step or span,
                          on_step=on_step, prepare=prepare, label=label)
    return x, {"accepted": stats.accepted, "rejected": stats.rejected,
                               "h_min": stats.h_min, "h_max": stats.h_max}


# ----------------------------------------------------------------- the stage
def _generator(seed: int, stream: int):
    """Independent seeded streams (start particles, target samples) from one rollout.seed."""
    import torch

    state = np.random.SeedSequence([int(seed), int(stream)]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def start_particles(problem, forward, n: int, seed: int, geometry) -> tuple[Any, str]:
    """Fresh particles for t = 0 and where they came from (noise | lti_exact | forward_terminal)."""
    import torch

    from ...numerics.distributions.laws import noise_distribution

    gen = _generator(seed, 0)
    noise = noise_distribution(problem, geometry)
    if noise is not None:
        return noise.sample(n, gen, dtype=torch.float64), "noise"
    if forward is not None and getattr(forward, "process", None) == "lti" and forward.meta.get("lti"):
        law = forward.lti_law()  # the exact p^f_T: no stationary law to start from
        return torch.as_tensor(law.sample(problem.horizon, n, gen), dtype=torch.float64), "lti_exact"
    if forward is None:
        raise StageError("noise: forward needs the forward stage's particles, and none were given")
    # a copy: the artifact's particles are a read-only memory map, from which torch would warn
    pts = torch.as_tensor(np.array(forward.particles[-1]), dtype=torch.float64)
    # a seeded subsample of the forward terminal cloud (with replacement only if more are asked for)
    if n <= len(pts):
        idx = torch.randperm(len(pts), generator=gen)[:n]
        return pts[idx], "forward_terminal"
    idx = torch.randint(len(pts), (n,), generator=gen)
    return pts[idx], "forward_terminal_resampled"


def time_resolved(problem, snaps: np.ndarray, snap_times: np.ndarray, forward, *,
                  bandwidth: Any = "scott") -> dict[str, Any]:
    """KL(p^c_t || p^f_{T-t}) (the estimate that cannot go below zero), mean and covariance over the
    snapshot times.

    p^f_{T-t} is the forward snapshot nearest in time to T - t.
    """
    from ...numerics import metrics as M

    periodic = M.problem_periodic(problem)
    T = problem.horizon
    out: dict[str, Any] = {"t": snap_times.tolist(), "mean": [], "cov": []}
    if forward is not None:
        ftimes = np.asarray(forward.times, dtype=float)
        out.update({"forward_t": [], "kl": [], "forward_mean": [], "forward_cov": []})
    for j, t in enumerate(snap_times):
        ref = None
        if forward is not None:
            i = nearest_snapshot(ftimes, T - t)
            ref = np.asarray(forward.particles[i], dtype=np.float64)
        centres = ({d: M.circular_mean(ref[:, [d]], p) for d, p in periodic}
                   if ref is not None and periodic else None)
        mu, cov = M.moments(snaps[j], periodic=periodic, centres=centres)
        out["mean"].append(mu.tolist())
        out["cov"].append(cov.tolist())
        if ref is not None:
            out["forward_t"].append(float(ftimes[i]))
            out["kl"].append(M.kde_kl_estimate(snaps[j], ref, periodic=periodic, bandwidth=bandwidth,
                                               nonnegative=True))
            fmu, fcov = M.moments(ref, periodic=periodic, centres=centres)
            out["forward_mean"].append(fmu.tolist())
            out["forward_cov"].append(fcov.tolist())
    return out


def rollout_grid(problem) -> np.ndarray:
    """The rollout's time grid: `rollout.grid` with `rollout.steps` (default T / dt) from 0 to T - eps,
    times `rollout.stretch` (the law slowed down: docs/theory.md#bounded-controls)."""
    opt = problem.rollout
    T = float(problem.horizon)
    if not opt.eps < T:
        raise StageError(f"rollout.eps must be below the horizon {T}, got {opt.eps}")
    steps = opt.steps or max(1, round(T / problem.dt))
    times = GRIDS[opt.grid](T - opt.eps, steps, T)
    return times if opt.stretch == 1.0 else times * float(opt.stretch)


@dataclass
class RolloutPlan:
    """What a rollout starts from: its grid, the geometry it reflects at, the seeded start
    particles (and where they came from) and the seeded target samples it is measured against."""

    times: np.ndarray
    geometry: Any
    start: Any  # (N, d) float64 tensor
    source: str
    target: Any  # (M, d) float64 tensor


def rollout_plan(problem, forward, *, device: str = "cpu") -> RolloutPlan:
    """The grid, geometry, start particles and target samples of the problem's rollout: the same
    draws (from `rollout.seed`) every time, so a replay of the law starts where the stage did."""
    import torch

    from ...geometry.free_set import Geometry
    from ...numerics.distributions.laws import target_distribution

    opt = problem.rollout
    times = rollout_grid(problem)
    geometry = Geometry.from_problem(problem)
    x0, source = start_particles(problem, forward, opt.particles, opt.seed, geometry)
    target = target_distribution(problem).sample(opt.target_samples, _generator(opt.seed, 1),
                                                 dtype=torch.float64)
    return RolloutPlan(times, geometry, x0.to(device), source, target)


@dataclass
class StartLeg:
    """The first leg of a `start` (docs/theory.md#start-distributions): the start problem
    (`Problem.start_problem`), its law and its forward marginals."""

    problem: Any
    controller: Any
    forward: Any


def two_leg_plan(problem, plan: RolloutPlan, split: float) -> RolloutPlan:
    """A `start`'s rollout plan: the start problem's grid run backwards over [0, L1 = split], then
    the target's after it, and seeded draws of p_start as the start particles."""
    import torch

    from ...numerics.distributions.laws import target_distribution

    first = rollout_grid(problem.start_problem)
    times = np.concatenate([split - first[::-1], split + plan.times[1:]])
    times[0] = 0.0
    x0 = target_distribution(problem.start_problem, plan.geometry).sample(
        problem.rollout.particles, _generator(problem.rollout.seed, 2), dtype=torch.float64)
    return replace(plan, times=times, start=x0.to(plan.start.device), source="start")


def _leg_figures(problem, leg: StartLeg | None, snaps, snap_t, split, forward, *, bandwidth, seed, whole_path):
    """The time-resolved series and the forward-cloud check, leg by leg: a snapshot of the first
    leg at t is compared with the start's forward marginal at s = T1 - (L1 - t) = eps + t."""
    stretch = float(problem.rollout.stretch)
    if leg is None:
        law_t = snap_t / stretch  # the law's own times: p^f_{T - t} at t
        series = time_resolved(problem, snaps, law_t, forward, bandwidth=bandwidth)
        cloud = leaving_forward_cloud(problem, snaps, law_t, forward, bandwidth=bandwidth, seed=seed,
                                      whole_path=whole_path)
        return series, [cloud]
    first = snap_t <= split
    parts = [(leg.problem, first, (split - snap_t) / stretch, leg.forward),
             (problem, ~first, (snap_t - split) / stretch, forward)]
    series: dict[str, Any] = {}
    clouds = []
    advice = ("the first leg drifts off the forward law of p_start: try more forward.particles or train.epochs, "
              "or a start.horizon at which the start's forward stage says its law has mixed",
              "the first leg ended away from p^f_T (see the report's First leg row): try a longer start.horizon, "
              "more forward.particles or train.epochs")
    for (prob, pick, law_t, fwd), why in zip(parts, advice):
        part = time_resolved(prob, snaps[pick], law_t[pick], fwd, bandwidth=bandwidth)
        for key, values in part.items():
            series.setdefault(key, []).extend(values)
        cloud = leaving_forward_cloud(prob, snaps[pick], law_t[pick], fwd, bandwidth=bandwidth, seed=seed,
                                      whole_path=whole_path)
        if "t" in cloud:  # the whole law's times, and advice in the first leg's terms
            cloud["t"] = snap_t[pick].tolist()
            if cloud.get("advice"):
                cloud["advice"] = why
            if prob is leg.problem:  # compared with the start's forward law at s = eps + t, not with p^f_(T - t)
                cloud["snapshot"] = "the start's forward snapshot at s"
        clouds.append(cloud)
    series["split"] = float(split)
    return series, clouds


def run_rollout(problem: Problem, system: CompiledSystem, controller: Controller, forward: ForwardData, out: Path,
                *, device: str = "cpu", start_leg: StartLeg | None = None) -> dict[str, Any]:
    """Stage `rollout`: apply the feedback to fresh particles and measure them against the target.

    Args:
        problem: the problem (options from `problem.rollout`).
        system: its compiled system.
        controller: the law `load_controller` gives.
        forward: the forward stage's `ForwardData` (the start draws of `noise: forward`).
        out: the empty folder the artifact is written into.
        device: the torch device.
        start_leg: with a `start`, its first leg: the rollout then runs from p_start over [0, L1 + T].

    Returns:
        The JSON-able meta; `meta["metrics"]` holds the figures (docs/theory.md#metrics).

    Raises:
        NumericalError: the rollout produced non-finite states, or exploded
            (docs/theory.md#rollout-diagnostics).
    """
    from ...numerics import metrics as M

    t0 = time.perf_counter()
    out = Path(out)
    opt = problem.rollout
    T = float(problem.horizon) * float(opt.stretch)  # the span of the rollout
    plan = rollout_plan(problem, forward, device=device)
    times, geometry, x0, source, target = plan.times, plan.geometry, plan.start, plan.source, plan.target
    split = None
    if start_leg is not None:  # p_start -> p_n -> p_target
        from ..train.controller import TwoLegs

        controller = TwoLegs(start_leg.controller, controller)
        split = controller.split
        whole = two_leg_plan(problem, plan, split)
        times, x0, source, T = whole.times, whole.start, whole.source, T + split
    grid = times  # as planned (an adaptive scheme lands on the times below and steps as it likes)
    t_end, steps = float(times[-1]), len(times) - 1
    snap_times_wanted = np.linspace(0.0, t_end, opt.snapshots)
    if split is not None:  # the first leg's end is a snapshot
        snap_times_wanted = np.unique(np.append(snap_times_wanted, split))
    frame_times_wanted = np.linspace(0.0, t_end, opt.frames)  # the report's animation
    adaptive = INTEGRATORS[opt.integrator].pair is not None
    if adaptive:  # it lands on the snapshot and frame times exactly
        times = np.unique(np.concatenate([snap_times_wanted, frame_times_wanted, [t_end]]))
    snap_index = np.array([int(np.argmin(np.abs(times - s))) for s in snap_times_wanted])
    frame_index = np.array([int(np.argmin(np.abs(times - s))) for s in frame_times_wanted], dtype=int)
    # the obstacle guard's rate and the wall reflection assume steps of at most horizon / steps
    max_step = opt.max_step or (T / steps if geometry.has_boundary else None)
    prepare = getattr(controller, "prepare", None)  # e.g. the gramian law's per-time pieces
    prepare = prepare if callable(prepare) else None
    _check_field(closed_loop(system, controller), x0[: min(8, len(x0))], problem.m)
    record = ControlRecord(getattr(controller, "saturation", None))
    watch = RolloutWatch.from_problem(problem, grid, x0, target, forward)
    t_int = time.perf_counter()
    res = reverse_rollout(closed_loop(system, controller, record), x0, times, integrator=opt.integrator,
                          geometry=geometry, snapshot_index=np.concatenate([snap_index, frame_index]),
                          n_traj=min(opt.trajectories, opt.particles), rtol=opt.rtol, atol=opt.atol,
                          max_step=max_step, prepare=prepare, watch=watch, split=split,
                          retake=closed_loop(system, controller))
    integrate_s = time.perf_counter() - t_int

    as_np = lambda a: a.detach().cpu().numpy().astype(np.float64)  # noqa: E731
    terminal, start, tgt = as_np(res.terminal), as_np(x0), as_np(target)
    S = len(snap_index)  # the snapshots, then the frames (at most FRAME_PARTICLES of the swarm)
    snaps, frames = as_np(res.snapshots[:S]), as_np(res.snapshots[S:, :FRAME_PARTICLES])
    snap_pos, frame_pos = res.snapshot_index[:S], res.snapshot_index[S:]
    dims = problem.plot_dims()
    bandwidth = problem.train.bandwidth
    metrics = M.compare_to_target(problem, terminal, start, tgt, plot_dims=dims,
                                  dirac_radius=opt.dirac_radius, seed=opt.seed, bandwidth=bandwidth)
    crossings = res.crossings.cpu().numpy()
    effort = res.effort.cpu().numpy()
    metrics.update({
        "obstacle_crossed_fraction": float((crossings > 0).mean()),
        "obstacle_crossings": int(crossings.sum()),
        "boundary_reflections": int(res.reflections.sum()),
        "effort_mean": float(effort.mean()),
        "effort_max": float(effort.max()),
    })
    if "retaken" in res.steps and problem.obstacles:  # particle steps retaken in substeps (`retake_step`)
        metrics["obstacle_steps_retaken"] = int(res.steps["retaken"])
        # the share of RETAKE_BUDGET's particle substeps or batches the rollout left unspent, the smaller
        # (0: it ran out)
        metrics["obstacle_retake_budget_left"] = float(res.steps["retake_budget_left"])
    if res.first_crossings is not None:  # a start: how many of them the first leg put back
        metrics["obstacle_crossed_fraction_first_leg"] = float((res.first_crossings.cpu().numpy() > 0).mean())
    share = getattr(controller, "share", None)  # rollout.handover: the mean weight of the KDE field
    if share is not None:
        metrics["handover_share"] = float(share)
        # the kernel terms the handover's float32 screen summed (a fraction of 2 x the forward
        # particles per particle evaluation: docs/theory.md#handover-and-obstacle-guard)
        terms = getattr(controller, "kernel_terms", None)
        if terms is not None:
            metrics["handover_screen_terms"] = int(terms)
    controls = record.series()
    unbounded = None
    if record.saturation is not None:
        metrics["saturated_share"] = controls["saturated_share"]
        metrics["control_load_q99"] = controls["load_q99"]  # inf (None in the file): a sign the bounds rule out
        if any(controls["forbidden_share"]):
            metrics["control_forbidden_share"] = max(controls["forbidden_share"])
        if not algorithm_of(problem).trains_bounded:  # what the bounds cost: the same law unsaturated
            unbounded = _unbounded(problem, system, controller, replace(plan, start=x0), times, snap_index, max_step,
                                   prepare, dims=dims, tgt=tgt, start=start)
            metrics["energy_ratio_unbounded"] = unbounded["energy_ratio"]
    bounds_note = bounds_warning(problem, metrics, unbounded, unbounded and unbounded["control_load_q99"])
    snap_t = res.times[snap_pos]
    if split is not None:
        metrics.update(_first_leg_metrics(problem, geometry, snaps[int(np.argmin(np.abs(snap_t - split)))],
                                          start, terminal, tgt))
    tic = time.perf_counter()
    series, clouds = _leg_figures(problem, start_leg, snaps, snap_t, split, forward, bandwidth=bandwidth,
                                  seed=opt.seed, whole_path=algorithm_of(problem).follows_forward)
    series["t"] = snap_t.tolist()
    effort_steps = watch.effort()
    jump = (effort_steps or {}).get("jump")
    if split is not None and jump and jump["t"] < split:  # in the first leg: its own knobs
        first_steps = int(np.sum(np.asarray(grid) <= split)) - 1
        effort_steps["advice"] = (f"a larger start.smoothing (now {problem.start.smoothing:g}), so the first leg "
                                  f"starts from a less concentrated law, or more rollout.steps (the first leg "
                                  f"now takes {first_steps})")
    cloud = clouds[-1]
    miss = target_miss(problem, metrics, _sampling_floor(problem, tgt, metrics), _target_leg(series, split),
                       horizon=T)
    diagnostics_s = time.perf_counter() - tic + watch.elapsed_s
    warnings = [w for w in (effort_warning(effort_steps), *map(forward_cloud_warning, clouds), bounds_note,
                            put_back_warning(problem, metrics, steps), target_miss_warning(miss)) if w]
    for warning in warnings:
        log(warning)

    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    save_npy(out / "terminal.npy", f32(terminal))
    save_npy(out / "start.npy", f32(start))
    save_npy(out / "target_samples.npy", f32(tgt))
    save_npy(out / "trajectories.npy", f32(as_np(res.trajectories)))
    save_npy(out / "times.npy", res.times[res.stored_index])
    save_npy(out / "snapshots.npy", f32(snaps))
    save_npy(out / "snapshot_times.npy", snap_t)
    save_npy(out / "frames.npy", f32(frames))
    save_npy(out / "frame_times.npy", res.times[frame_pos])
    save_npy(out / "effort.npy", f32(effort))
    save_npy(out / "crossings.npy", crossings.astype(np.int64))
    metrics = jsonable(metrics)
    write_json(out / "metrics.json", metrics, indent=2)
    meta = {
        "metrics": metrics,
        "series": jsonable(series),
        "start": source,
        "integrator": opt.integrator,
        "grid": "adaptive" if adaptive else opt.grid,
        "steps": int(res.steps["accepted"]),
        "rejected_steps": int(res.steps["rejected"]),
        "evaluations": int(res.steps["evaluations"]),
        "t_end": float(t_end),
        "dt_min": float(res.steps["h_min"]),
        "dt_max": float(res.steps["h_max"]),
        **({"rtol": float(opt.rtol), "atol": float(opt.atol),
            "max_step": None if max_step is None else float(max_step)} if adaptive else {}),
        "integrate_s": integrate_s,
        "particles": int(opt.particles),
        "plot": [problem.states[i] for i in dims],
        "states": list(problem.states),
        "effort_steps": jsonable(effort_steps),
        "controls": jsonable(controls),
        **({"bounds": problem.fingerprint("bounds"), "unbounded": jsonable(unbounded), "bounds_warning": bounds_note}
           if problem.bounds is not None else {}),
        "forward_cloud": jsonable(cloud),
        "target_miss": jsonable(miss),
        **({"split": float(split), "start_cloud": jsonable(clouds[0])} if split is not None else {}),
        "diagnostics_s": diagnostics_s,
        "warnings": warnings,
        "wall_s": time.perf_counter() - t0,
    }
    return meta


def _sampling_floor(problem, tgt: np.ndarray, metrics: dict[str, Any]) -> dict[str, Any]:
    """The end's miss figures for a fresh seeded sample of the target of the rollout's size: what
    sampling alone scores (`diagnose.target_miss` counts a figure as missed only well above it)."""
    import torch

    from ...numerics import metrics as M
    from ...numerics.distributions.laws import target_distribution

    opt = problem.rollout
    fresh = target_distribution(problem).sample(opt.particles, _generator(opt.seed, 4), dtype=torch.float64)
    fresh = fresh.numpy()
    periodic = M.problem_periodic(problem)
    return {"energy_ratio": M.ratio(M.energy_distance(fresh, tgt, periodic=periodic),
                                    metrics.get("energy_distance_start")),
            "cov_error": M.cov_error(fresh, tgt, periodic=periodic),
            **{f"component_{k}": v for k, v in (M.component_stats(problem, fresh) or {}).items()}}


def _target_leg(series: dict[str, Any], split: float | None) -> dict[str, Any]:
    """The time-resolved series of the target's leg alone, its times from that leg's start."""
    if split is None:
        return series
    keep = [j for j, t in enumerate(series["t"]) if t > split]
    out = {k: [v[j] for j in keep] for k, v in series.items() if isinstance(v, list) and len(v) == len(series["t"])}
    out["t"] = [float(t) - split for t in out["t"]]
    return out


def _first_leg_metrics(problem, geometry, mid, start, terminal, tgt) -> dict[str, Any]:
    """Where the first leg ends against p_n (its energy distance, and that over the distance p_start
    starts at), and the end's energy distance to the target over that of p_n (the ratio a rollout
    from p_n would be judged by)."""
    import torch

    from ...numerics import metrics as M
    from ...numerics.distributions.laws import noise_distribution

    opt = problem.rollout
    noise = noise_distribution(problem, geometry).sample(opt.target_samples, _generator(opt.seed, 3),
                                                         dtype=torch.float64).numpy()
    per = M.problem_periodic(problem)
    ed = lambda a, b: M.energy_distance(a, b, periodic=per)  # noqa: E731
    first, first_start = ed(mid, noise), ed(start, noise)
    return {"first_leg_energy_distance": first, "first_leg_energy_distance_start": first_start,
            "first_leg_energy_ratio": M.ratio(first, first_start),
            "energy_ratio_noise": M.ratio(ed(terminal, tgt), ed(noise, tgt))}


# the metrics kept of the unsaturated comparison rollout
UNBOUNDED_METRICS = ("energy_ratio", "energy_ratio_plot", "mean_error", "cov_error", "in_target",
                     "obstacle_crossed_fraction")


def _unbounded(problem, system, controller, plan: RolloutPlan, times, snap_index, max_step, prepare, *,
               dims, tgt, start) -> dict[str, Any]:
    """The same law and start particles with the saturation off: its figures, and how far beyond the
    bounds its inputs go (`control_load_q99`); what the bounds cost is the difference."""
    import copy

    from ...numerics import metrics as M

    free = copy.copy(controller)
    free.saturation = None
    record = ControlRecord(controller.saturation)  # measures the load; saturates nothing
    tic = time.perf_counter()
    res = reverse_rollout(closed_loop(system, free, record), plan.start, times, integrator=problem.rollout.integrator,
                          geometry=plan.geometry, snapshot_index=snap_index, rtol=problem.rollout.rtol,
                          atol=problem.rollout.atol, max_step=max_step, prepare=prepare, label="unbounded",
                          retake=closed_loop(system, free))
    terminal = res.terminal.detach().cpu().numpy().astype(np.float64)
    m = M.compare_to_target(problem, terminal, start, tgt, plot_dims=dims, dirac_radius=problem.rollout.dirac_radius,
                            seed=problem.rollout.seed, bandwidth=problem.train.bandwidth)
    m["obstacle_crossed_fraction"] = float((res.crossings.cpu().numpy() > 0).mean())
    out = {k: m[k] for k in UNBOUNDED_METRICS if k in m}
    out.update({"control_load_q99": record.load_quantile(), "forbidden_share": record.forbidden_share(),
                "wall_s": time.perf_counter() - tic})
    return out


# ------------------------------------------------------------------- loading
@dataclass
class RolloutData:
    """The rollout artifact, loaded: arrays in state order, float32 (times float64)."""

    terminal: np.ndarray  # (N, d)
    start: np.ndarray  # (N, d)
    target: np.ndarray  # (M, d) fresh target samples the metrics used
    trajectories: np.ndarray  # (n_times, n_traj, d)
    times: np.ndarray  # (n_times,)
    snapshots: np.ndarray  # (S, N, d)
    snapshot_times: np.ndarray  # (S,)
    effort: np.ndarray  # (N,)
    frames: np.ndarray | None = None  # (F, n, d): the swarm at frame_times (None: an earlier version's artifact)
    frame_times: np.ndarray | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    series: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


def load_rollout(dir: Path, meta: dict[str, Any]) -> RolloutData:
    """The rollout artifact in `dir`.

    Args:
        dir: the artifact folder.
        meta: its meta, as `run_rollout` returned it.

    Returns:
        `RolloutData`: terminal, start and target samples, trajectories, snapshots, metrics.
    """
    d = Path(dir)

    def load(name: str) -> np.ndarray:
        path = d / name
        if not path.exists():
            raise StageError(f"rollout artifact {d} lacks {name}: rerun with --force")
        return np.load(path, allow_pickle=False)

    return RolloutData(
        terminal=load("terminal.npy"), start=load("start.npy"), target=load("target_samples.npy"),
        trajectories=load("trajectories.npy"), times=load("times.npy"), snapshots=load("snapshots.npy"),
        snapshot_times=load("snapshot_times.npy"), effort=load("effort.npy"),
        frames=load("frames.npy") if (d / "frames.npy").exists() else None,
        frame_times=load("frame_times.npy") if (d / "frame_times.npy").exists() else None,
        metrics=dict(meta.get("metrics", {})), series=dict(meta.get("series", {})), meta=dict(meta))
