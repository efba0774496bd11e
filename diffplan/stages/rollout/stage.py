"""Stage `rollout`: the learned feedback applied to fresh particles, measured against the target.

    meta = run_rollout(problem, system, controller, forward, out)   # meta["metrics"]
    data = load_rollout(out, meta)                                 # RolloutData

Particles start from p_n (or, with `noise: forward`, the exact p^f_T of an LTI
system or the forward process's terminal particles) and follow the
deterministic reverse ODE xdot = g0(x) + G(x) pi(t, x) from t = 0 to T - eps
(docs/theory.md#why-the-reverse-feedback-works and
docs/theory.md#the-reverse-rollout), with the geometry's reflection at the
boundary and obstacles.

The ODE scheme (`rollout.integrator`: euler, heun, rk4) and the time grid
(`rollout.grid`: uniform, dense_end) come from `diffplan.solvers`
(`solvers.ode`, `solvers.grids`). A controller with a `prepare(times)` method is
handed every time the scheme will evaluate it (`solvers.ode.evaluation_times`)
before the rollout, so it can precompute per-time pieces in one batch (the gramian law does).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ...errors import NumericalError, StageError
from ...jsonutil import jsonable
from ...pipeline.fileio import save_npy, write_json
from ...progress import log, progress
from ...solvers import INTEGRATORS, ODE_SCHEMES
from ...solvers.grids import GRIDS
from ...solvers.ode import Field, evaluation_times
from ..train.registry import algorithm_of
from .diagnose import RolloutWatch, effort_warning, forward_cloud_warning, leaving_forward_cloud, nearest_snapshot

if TYPE_CHECKING:  # annotations only
    from ...numerics.system import CompiledSystem
    from ...problem.model import Problem
    from ..forward.stage import ForwardData
    from ..train.controller import Controller

__all__ = [
    "MAX_STORED_TIMES", "RolloutResult", "closed_loop", "reverse_rollout", "start_particles", "time_resolved",
    "run_rollout", "RolloutData", "load_rollout",
]

# Stored trajectories are thinned to at most this many times (always keeping t = 0 and the end).
MAX_STORED_TIMES = 1001


# ------------------------------------------------------------------- the ODE
@dataclass
class RolloutResult:
    terminal: Any  # (N, d) tensor
    snapshots: Any  # (S, N, d) tensor at snapshot_index
    snapshot_index: np.ndarray  # (S,) grid indices
    trajectories: Any  # (n_times, n_traj, d) at stored_index
    stored_index: np.ndarray
    crossings: Any  # (N,) int: steps that entered an obstacle
    reflections: Any  # (N,) int: steps put back at the domain boundary
    effort: Any  # (N,) int |u|^2 dt


def closed_loop(system, controller) -> Field:
    """f(t, x) = (g0(x) + G(x) pi(t, x), pi(t, x)), with u computed in the controller's dtype."""

    def f(t: float, x):
        u = controller(float(t), x).to(x.dtype)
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


def reverse_rollout(f: Field, x0, times: np.ndarray, *, integrator: str = "rk4", geometry=None,
                    snapshot_index: np.ndarray | None = None, n_traj: int = 0,
                    label: str = "rollout", watch: Callable[[int, Any, Any], None] | None = None) -> RolloutResult:
    """Integrate xdot = f(t, x) over the grid `times` from x0, reflecting each step
    (docs/theory.md#the-reverse-rollout).

    Args:
        f: the closed-loop field f(t, x) -> (B, d) (`closed_loop(system, controller)`).
        x0: the start particles, a (B, d) tensor.
        times: the time grid, increasing.
        integrator: a name in `solvers.ODE_SCHEMES`.
        geometry: an object with reflect(x_prev, x_new) -> (x, hit) and wrap(x), or None
            (R^d, nothing to reflect).
        snapshot_index: grid indices where the whole cloud is recorded.
        n_traj: how many particles' trajectories are recorded (at most MAX_STORED_TIMES times).
        label: the progress bar's name.
        watch: called after each step k as watch(k, x_new, effort) with the step's end state
            (reflected) and its effort per particle; it may raise (`diagnose.RolloutWatch`).

    Returns:
        `RolloutResult`: the terminal cloud, snapshots, trajectories, control effort.
    """
    import torch

    if integrator not in ODE_SCHEMES:
        raise StageError(f"unknown integrator {integrator!r}: expected one of {sorted(ODE_SCHEMES)}")
    step = INTEGRATORS[integrator].step
    n = len(times) - 1
    snapshot_index = np.array([n] if snapshot_index is None else snapshot_index, dtype=int)
    stride = max(1, math.ceil(n / (MAX_STORED_TIMES - 1)))
    stored_index = np.unique(np.append(np.arange(0, n + 1, stride), n))
    stage_f = f
    if geometry is not None:
        def stage_f(t, x):  # intermediate stages see wrapped angles, like the particles
            return f(t, geometry.wrap(x))

    x = x0.clone()
    B = x.shape[0]
    crossings = torch.zeros(B, dtype=torch.long, device=x.device)
    reflections = torch.zeros(B, dtype=torch.long, device=x.device)
    effort = torch.zeros(B, dtype=x.dtype, device=x.device)
    snaps, traj = {}, []
    snap_set, stored_set = set(snapshot_index.tolist()), set(stored_index.tolist())
    with torch.no_grad(), progress(label, total=n) as bar:
        for k in range(n + 1):
            if k in snap_set:
                snaps[k] = x.clone()
            if k in stored_set:
                traj.append(x[:n_traj].clone())
            if k == n:
                break
            t, dt = float(times[k]), float(times[k + 1] - times[k])
            x_new, de = step(stage_f, t, x, dt)
            if not bool(torch.isfinite(x_new).all()):
                bad = int((~torch.isfinite(x_new).all(1)).sum())
                raise NumericalError(f"the rollout diverged: {bad} particles are not finite after step "
                                     f"{k + 1} (t = {times[k + 1]:.6g}); near a Dirac target try --set "
                                     f"rollout.eps=1e-3 --set rollout.grid=dense_end, or more rollout.steps")
            if geometry is not None:
                x_ref, hit = geometry.reflect(x, x_new)
                moved = (x_ref != geometry.wrap(x_new)).any(1)
                crossings += hit.to(torch.long)
                reflections += (moved & ~hit).to(torch.long)
                x_new = x_ref
            if watch is not None:
                watch(k, x_new, de)
            effort += de
            x = x_new
            bar.advance(1)
    return RolloutResult(
        terminal=x, snapshots=torch.stack([snaps[k] for k in snapshot_index]),
        snapshot_index=snapshot_index, trajectories=torch.stack(traj), stored_index=stored_index,
        crossings=crossings, reflections=reflections, effort=effort)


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
    pts = torch.as_tensor(np.asarray(forward.particles[-1]), dtype=torch.float64)
    # a seeded subsample of the forward terminal cloud (with replacement only if more are asked for)
    if n <= len(pts):
        idx = torch.randperm(len(pts), generator=gen)[:n]
        return pts[idx], "forward_terminal"
    idx = torch.randint(len(pts), (n,), generator=gen)
    return pts[idx], "forward_terminal_resampled"


def time_resolved(problem, snaps: np.ndarray, snap_times: np.ndarray, forward, *,
                  bandwidth: Any = "scott") -> dict[str, Any]:
    """KL(p^c_t || p^f_{T-t}), mean and covariance over the snapshot times.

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
            out["kl"].append(M.kde_kl_estimate(snaps[j], ref, periodic=periodic, bandwidth=bandwidth))
            fmu, fcov = M.moments(ref, periodic=periodic, centres=centres)
            out["forward_mean"].append(fmu.tolist())
            out["forward_cov"].append(fcov.tolist())
    return out


def run_rollout(problem: Problem, system: CompiledSystem, controller: Controller, forward: ForwardData, out: Path,
                *, device: str = "cpu") -> dict[str, Any]:
    """Stage `rollout`: apply the feedback to fresh particles and measure them against the target.

    Args:
        problem: the problem (options from `problem.rollout`).
        system: its compiled system.
        controller: the law `load_controller` gives.
        forward: the forward stage's `ForwardData` (the start draws of `noise: forward`).
        out: the empty folder the artifact is written into.
        device: the torch device.

    Returns:
        The JSON-able meta; `meta["metrics"]` holds the figures (docs/theory.md#metrics).

    Raises:
        NumericalError: the rollout produced non-finite states, or exploded
            (docs/theory.md#rollout-diagnostics).
    """
    import torch

    from ...geometry.free_set import Geometry
    from ...numerics import metrics as M
    from ...numerics.distributions.laws import target_distribution

    t0 = time.perf_counter()
    out = Path(out)
    opt = problem.rollout
    T = float(problem.horizon)
    if not opt.eps < T:
        raise StageError(f"rollout.eps must be below the horizon {T}, got {opt.eps}")
    t_end = T - opt.eps
    steps = opt.steps or max(1, round(T / problem.dt))
    times = GRIDS[opt.grid](t_end, steps, T)

    geometry = Geometry.from_problem(problem)
    x0, source = start_particles(problem, forward, opt.particles, opt.seed, geometry)
    x0 = x0.to(device)
    target = target_distribution(problem).sample(opt.target_samples, _generator(opt.seed, 1),
                                                 dtype=torch.float64)
    snap_times_wanted = np.linspace(0.0, t_end, opt.snapshots)
    snap_index = np.array([int(np.argmin(np.abs(times - s))) for s in snap_times_wanted])
    prepare = getattr(controller, "prepare", None)
    if callable(prepare):  # e.g. the gramian law's per-time pieces
        prepare(np.concatenate([[0.0], evaluation_times(times, INTEGRATORS[opt.integrator])]))
    f = closed_loop(system, controller)
    _check_field(f, x0[: min(8, len(x0))], problem.m)
    watch = RolloutWatch.from_problem(problem, times, x0, target)
    res = reverse_rollout(f, x0, times, integrator=opt.integrator, geometry=geometry,
                          snapshot_index=snap_index, n_traj=min(opt.trajectories, opt.particles), watch=watch)

    as_np = lambda a: a.detach().cpu().numpy().astype(np.float64)  # noqa: E731
    terminal, start, tgt = as_np(res.terminal), as_np(x0), as_np(target)
    snaps = as_np(res.snapshots)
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
    share = getattr(controller, "share", None)  # rollout.handover: the mean weight of the KDE field
    if share is not None:
        metrics["handover_share"] = float(share)
    series = time_resolved(problem, snaps, times[snap_index], forward, bandwidth=bandwidth)
    tic = time.perf_counter()
    effort_steps = watch.effort()
    cloud = leaving_forward_cloud(problem, snaps, times[snap_index], forward, bandwidth=bandwidth, seed=opt.seed,
                                  whole_path=algorithm_of(problem).follows_forward)
    diagnostics_s = time.perf_counter() - tic + watch.elapsed_s
    for warning in (effort_warning(effort_steps), forward_cloud_warning(cloud)):
        if warning:
            log(warning)

    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    save_npy(out / "terminal.npy", f32(terminal))
    save_npy(out / "start.npy", f32(start))
    save_npy(out / "target_samples.npy", f32(tgt))
    save_npy(out / "trajectories.npy", f32(as_np(res.trajectories)))
    save_npy(out / "times.npy", times[res.stored_index].astype(np.float64))
    save_npy(out / "snapshots.npy", f32(snaps))
    save_npy(out / "snapshot_times.npy", times[snap_index].astype(np.float64))
    save_npy(out / "effort.npy", f32(effort))
    save_npy(out / "crossings.npy", crossings.astype(np.int64))
    metrics = jsonable(metrics)
    write_json(out / "metrics.json", metrics, indent=2)
    meta = {
        "metrics": metrics,
        "series": jsonable(series),
        "start": source,
        "integrator": opt.integrator,
        "grid": opt.grid,
        "steps": int(steps),
        "t_end": float(t_end),
        "dt_min": float(np.diff(times).min()),
        "dt_max": float(np.diff(times).max()),
        "particles": int(opt.particles),
        "plot": [problem.states[i] for i in dims],
        "states": list(problem.states),
        "effort_steps": jsonable(effort_steps),
        "forward_cloud": jsonable(cloud),
        "diagnostics_s": diagnostics_s,
        "wall_s": time.perf_counter() - t0,
    }
    return meta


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
        metrics=dict(meta.get("metrics", {})), series=dict(meta.get("series", {})), meta=dict(meta))
