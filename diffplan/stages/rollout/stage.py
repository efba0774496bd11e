"""Stage `rollout`: the learned feedback applied to fresh particles, measured against the target.

    meta = run_rollout(problem, system, controller, forward, out)   # meta["metrics"]
    data = load_rollout(out, meta)                                 # RolloutData

Particles start from p_n (or, with `noise: forward`, the exact p^f_T of an LTI
system or the forward process's terminal particles) and follow the
deterministic reverse ODE xdot = g0(x) + G(x) pi(t, x) from t = 0 to T - eps
(docs/theory.md#why-the-reverse-feedback-works and
docs/theory.md#the-reverse-rollout), with the geometry's reflection at the
boundary and obstacles.

Integrators (`INTEGRATORS`) take one step of a field f(t, x) -> (xdot, u) and
return the new state and the step's control effort int |u|^2 dt by the
scheme's own quadrature; `ORDER` declares each one's order (euler 1, heun 2,
rk4 4). Time grids (`GRIDS`): `uniform`, or `dense_end`,
half its steps uniform in t and half uniform in log(T - t), because the score
of a Dirac-like target grows like 1/(T - t) (docs/theory.md#the-reverse-rollout).
A controller with a `prepare(times)` method is handed every time the
integrator will evaluate it (`stage_times`) before the rollout, so it can
precompute per-time pieces in one batch (the gramian law does).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ...pipeline.fileio import save_npy, write_json
from ...errors import NumericalError, StageError
from ...jsonutil import jsonable
from ...progress import progress

Field = Callable[[float, Any], tuple[Any, Any]]  # (t, x) -> (xdot (B, d), u (B, m))

# Stored trajectories are thinned to at most this many times (always keeping t = 0 and the end).
MAX_STORED_TIMES = 1001


# ----------------------------------------------------------------- integrators
def euler_step(f: Field, t: float, x, dt: float):
    v, u = f(t, x)
    return x + dt * v, dt * u.square().sum(-1)


def heun_step(f: Field, t: float, x, dt: float):
    v1, u1 = f(t, x)
    v2, u2 = f(t + dt, x + dt * v1)
    return x + 0.5 * dt * (v1 + v2), 0.5 * dt * (u1.square().sum(-1) + u2.square().sum(-1))


def rk4_step(f: Field, t: float, x, dt: float):
    v1, u1 = f(t, x)
    v2, u2 = f(t + 0.5 * dt, x + 0.5 * dt * v1)
    v3, u3 = f(t + 0.5 * dt, x + 0.5 * dt * v2)
    v4, u4 = f(t + dt, x + dt * v3)
    e = [u.square().sum(-1) for u in (u1, u2, u3, u4)]
    return (x + dt / 6.0 * (v1 + 2 * v2 + 2 * v3 + v4),
            dt / 6.0 * (e[0] + 2 * e[1] + 2 * e[2] + e[3]))


INTEGRATORS: dict[str, Callable] = {"euler": euler_step, "heun": heun_step, "rk4": rk4_step}
# Each scheme's declared order p: the global error at a fixed end time is O(dt^p) for a smooth
# field, for the state and for the effort quadrature alike (tests/test_solvers.py measures it).
ORDER: dict[str, int] = {"euler": 1, "heun": 2, "rk4": 4}
# The fractions c of each step at which a scheme evaluates the field, f(t + c dt, .).
STAGES: dict[str, tuple[float, ...]] = {"euler": (0.0,), "heun": (0.0, 1.0), "rk4": (0.0, 0.5, 1.0)}


def stage_times(times: np.ndarray, integrator: str) -> np.ndarray:
    """Every time the integrator passes to the field over the grid `times`, computed with the
    same float arithmetic as the steps (t + c * dt), so a controller can prepare exactly those."""
    out = []
    for k in range(len(times) - 1):
        t, dt = float(times[k]), float(times[k + 1] - times[k])
        out += [t if c == 0.0 else t + dt if c == 1.0 else t + c * dt for c in STAGES[integrator]]
    return np.unique(np.array(out, dtype=np.float64))


# ------------------------------------------------------------------ time grids
def uniform_grid(t_end: float, steps: int, horizon: float) -> np.ndarray:
    return np.linspace(0.0, t_end, steps + 1)


def dense_end_grid(t_end: float, steps: int, horizon: float) -> np.ndarray:
    """Equal steps of F(s) = s/T + log(s/eps)/log(T/eps) in s = T - t, from s = T to s = eps.

    Far from T the first term dominates (uniform steps), near T the second
    (a geometric grid, steps proportional to T - t), each taking about half the steps.
    """
    eps = horizon - t_end
    if not eps > 0:
        raise StageError(f"rollout.grid=dense_end needs rollout.eps > 0 (it refines towards T - eps), "
                         f"got eps={eps}: try --set rollout.eps=1e-3")
    T = horizon
    s = np.unique(np.concatenate([np.geomspace(eps, T, 20001), np.linspace(eps, T, 20001)]))
    F = s / T + np.log(s / eps) / np.log(T / eps)
    levels = np.linspace(F[-1], F[0], steps + 1)  # s from T down to eps
    grid = T - np.interp(levels, F, s)
    grid[0], grid[-1] = 0.0, t_end
    return grid


GRIDS: dict[str, Callable[[float, int, float], np.ndarray]] = {
    "uniform": uniform_grid, "dense_end": dense_end_grid,
}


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
                    label: str = "rollout") -> RolloutResult:
    """Integrate xdot = f(t, x) over the grid `times` from x0 (B, d), reflecting each step.

    geometry: an object with reflect(x_prev, x_new) -> (x, hit) and wrap(x), or
    None (R^d, nothing to reflect). Records the whole cloud at `snapshot_index`
    and the first `n_traj` particles at (at most MAX_STORED_TIMES) grid times.
    """
    import torch

    if integrator not in INTEGRATORS:
        raise StageError(f"unknown integrator {integrator!r}: expected one of {sorted(INTEGRATORS)}")
    step = INTEGRATORS[integrator]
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
            i = int(np.argmin(np.abs(ftimes - (T - t))))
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


def run_rollout(problem, system, controller, forward, out: Path, *, device: str = "cpu") -> dict[str, Any]:
    """The stage: integrate, store arrays, compute metrics; returns the JSON-able meta."""
    import torch

    from ...numerics import metrics as M
    from ...numerics.distributions.laws import target_distribution
    from ...geometry.free_set import Geometry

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
    if callable(prepare) and opt.integrator in STAGES:  # e.g. the gramian law's per-time pieces
        prepare(np.concatenate([[0.0], stage_times(times, opt.integrator)]))
    f = closed_loop(system, controller)
    _check_field(f, x0[: min(8, len(x0))], problem.m)
    res = reverse_rollout(f, x0, times, integrator=opt.integrator, geometry=geometry,
                          snapshot_index=snap_index, n_traj=min(opt.trajectories, opt.particles))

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
