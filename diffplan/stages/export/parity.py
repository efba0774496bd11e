"""Does the exported file compute the law the rollout applies? Two checks (docs/export.md#parity).

1. Pointwise: PARITY_TIMES times in [0, T - eps] (half uniform in t, half uniform in log(T - t),
   where the gramian law's table is finest), PARITY_STATES_PER_TIME states each, seeded by
   rollout.seed; the states are uniform on the free set (the bounding box of the forward
   particles on R^d) and, when the law has an obstacle guard, GUARD_SHARE of them in the shell
   where the guard changes u; with the handover blend, HANDOVER_SHARE of them where its weight
   is above zero (as many as a draw of candidates finds at that time). The error is
   max |u_file - u| / max(max |u|, U_FLOOR), u the in-process controller's output. Beside it,
   the in-process law's own spread: SPREAD_ROWS states per time evaluated again one at a time,
   against their value in the batch (a float32 network moves by ~1e-7 with the BLAS kernel a
   batch size picks; the float32 `kde` law far from its kernels by ~1e-5 or more).
2. Closed loop: the exported law rolled out with the rollout's own integrator, grid, reflection
   and start particles; its energy ratio against `diffplan rollout`'s.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np
import torch

__all__ = [
    "PARITY_TIMES", "PARITY_STATES_PER_TIME", "GUARD_SHARE", "HANDOVER_SHARE", "SPREAD_ROWS", "U_FLOOR",
    "PARITY_LIMIT", "ROLLOUT_TOLERANCE",
    "parity_times", "parity_points", "parity_error", "exported_rollout",
]

PARITY_TIMES = 100
PARITY_STATES_PER_TIME = 100  # 10^4 (t, x) pairs in all
GUARD_SHARE = 0.15  # of the states per time drawn where the guard is active (at least 10% are)
HANDOVER_SHARE = 0.15  # ... and where the handover weight is above zero
SPREAD_ROWS = 5  # states per time the in-process law evaluates again one at a time
U_FLOOR = 1e-3  # the error's denominator never falls below this, for a law that is nearly zero
PARITY_LIMIT = 1e-4  # export exits 1 above this pointwise error
ROLLOUT_TOLERANCE = 0.10  # ... or when the energy ratios differ by more than this fraction


def parity_times(horizon: float, eps: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """n controlled times in [0, T - eps], float32-representable: half uniform in t, half
    uniform in log(T - t) over [max(eps, T 1e-6), T]."""
    T = float(horizon)
    lo = max(float(eps), 1e-6 * T)
    uniform = rng.uniform(0.0, T - eps, n - n // 2)
    near_end = T - np.exp(rng.uniform(math.log(lo), math.log(T), n // 2))
    t = np.clip(np.concatenate([uniform, near_end]), 0.0, T - eps).astype(np.float32)
    above = t.astype(np.float64) > T - eps  # rounded past the end: the float32 just below it
    t[above] = np.nextafter(t[above], np.float32(-np.inf))
    return t.astype(np.float64)


def _region(problem, forward) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the box the states are drawn from."""
    if problem.domain.bounded:
        return np.asarray(problem.domain.lower, float), np.asarray(problem.domain.upper, float)
    pts = np.asarray(forward.particles, dtype=np.float64).reshape(-1, problem.d)
    return pts.min(0), pts.max(0)


def _free_uniform(problem, geometry, lo, hi, n: int, rng) -> torch.Tensor:
    """n states uniform on the box (lo, hi) minus the obstacles (by rejection), float64."""
    out, have = [], 0
    while have < n:
        x = torch.as_tensor(lo + (hi - lo) * rng.random((4 * n + 16, len(lo))))
        if geometry is not None:
            x = x[geometry.contains(x)]
        out.append(x[: n - have])
        have += len(out[-1])
    return torch.cat(out)


def _guard_shell(ctrl, geometry, t: float, x: torch.Tensor, rng) -> torch.Tensor:
    """The states of x moved onto the shell where the guard acts: each pushed along the normal
    of its nearest obstacle to a distance uniform in [0, 3 margin]; only those the guard
    changes (at time t) are kept."""
    guard = ctrl.guard
    best_d = torch.full((len(x),), math.inf, dtype=torch.float64)
    best_n, best_m = torch.zeros_like(x), torch.zeros(len(x), dtype=torch.float64)
    for ob in guard.obstacles:
        dist, n = guard._distance_normal(ob, x)
        closer = dist < best_d
        best_d = torch.where(closer, dist, best_d)
        best_n = torch.where(closer.unsqueeze(1), n, best_n)
        best_m = torch.where(closer, torch.full_like(dist, guard.margin[id(ob)]), best_m)
    s = torch.as_tensor(rng.random(len(x))) * 3 * best_m
    y = geometry.wrap(x - (best_d - s).unsqueeze(1) * best_n)
    y = y[geometry.contains(y)]
    if not len(y):
        return y
    with torch.no_grad():
        return y[guard.active(y, ctrl.evaluate(t, y))]


def _handover_states(ctrl, t: float, x: torch.Tensor) -> torch.Tensor:
    """The states of x where the handover weight at time t is above zero."""
    with torch.no_grad():
        return x[ctrl.weight(t, x) > 0]


class _Leg:
    """A law at the whole law's time t, as `parity_points` reads it (`evaluate`, `guard`, `weight`):
    the law itself, or one leg of a `TwoLegs` (the first at L1 - t, its sign flipped)."""

    def __init__(self, ctrl, sign: float = 1.0, to_leg: Callable[[float], float] = lambda t: t):
        self.ctrl, self.sign, self.to_leg, self.guard = ctrl, sign, to_leg, ctrl.guard

    def raw(self, t: float, x: torch.Tensor) -> torch.Tensor:
        return self.ctrl.evaluate(self.to_leg(t), x)

    def evaluate(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """The law's u before the guard: evaluated, within its envelope (a first leg's), signed."""
        u, env = self.raw(t, x), self.ctrl.envelope
        return self.sign * (u if env is None else env(self.to_leg(t), u))

    def capped(self, t: float, x: torch.Tensor) -> torch.Tensor | None:
        """(B,) bool: where the input envelope scales u down (None without one)."""
        env = self.ctrl.envelope
        if env is None:
            return None
        return torch.linalg.vector_norm(self.raw(t, x).to(torch.float64), dim=1) > env.cap(self.to_leg(t))

    def weight(self, t: float, x: torch.Tensor) -> torch.Tensor:
        return self.ctrl.weight(self.to_leg(t), x)


def _parity_legs(problem, ctrl, rng) -> list[tuple[float, _Leg]]:
    """The parity times (float32-representable) with the leg each falls in: `PARITY_TIMES` over
    s (T - eps), or for a `start` half over each leg (each leg's own times mapped onto the whole law's)."""
    from ..train.controller import TwoLegs

    stretch = float(problem.rollout.stretch)  # the controlled times span s (T - eps)
    if not isinstance(ctrl, TwoLegs):
        return [(t, _Leg(ctrl)) for t in parity_times(stretch * problem.horizon, stretch * problem.rollout.eps,
                                                      PARITY_TIMES, rng)]
    first, L1 = problem.start_problem, ctrl.split
    own = [(L1 - parity_times(stretch * first.horizon, stretch * first.rollout.eps, PARITY_TIMES // 2, rng),
            _Leg(ctrl.first, -1.0, lambda t: L1 - t)),
           (L1 + parity_times(stretch * problem.horizon, stretch * problem.rollout.eps,
                              PARITY_TIMES - PARITY_TIMES // 2, rng), _Leg(ctrl.second, 1.0, lambda t: t - L1))]
    out = []
    for times, leg in own:  # rounded to float32 (what the file reads), kept inside [0, L1 + s (T - eps)]
        times = np.clip(times, 0.0, None).astype(np.float32).astype(np.float64)
        out += [(float(t), leg) for t in times]
    return out


def parity_points(problem, ctrl, forward) -> dict[str, Any]:
    """The seeded (t, x) pairs and the in-process law there.

    Args:
        problem: the problem.
        ctrl: the in-process controller (`load_controller`).
        forward: the forward stage's data (the region on R^d).

    Returns:
        {"t": (N,) float32, "x": (N, d) float32, "u": (N, m) float64 the controller's output,
        "guard_active": fraction of the pairs where the guard changes u (None without a guard),
        "handover_active": fraction where the handover weight is above zero (None without it),
        "envelope_active": fraction where the input envelope scales u down (None without one: a
        start's first leg has it),
        "exercised": fraction where either is (None with neither), "scale": the largest input the law
        asks for before its saturation (0 without bounds), "spread": max |u(one row) - u(in the
        batch)| / max(max |u|, scale, U_FLOOR) over SPREAD_ROWS states per time}.
    """
    from ...geometry.free_set import Geometry
    from ..train.handover import HandoverController

    rng = np.random.default_rng([int(problem.rollout.seed), 20])
    geometry = Geometry.from_problem(problem) if problem.domain.bounded or problem.obstacles else None
    lo, hi = _region(problem, forward)
    k = PARITY_STATES_PER_TIME
    none = torch.zeros(0, problem.d, dtype=torch.float64)
    ts, xs, us, active, handed, enveloped, spread, scale = [], [], [], [], [], [], 0.0, 0.0
    for t, leg in _parity_legs(problem, ctrl, rng):
        handover = isinstance(leg.ctrl, HandoverController)
        n_guard = int(round(GUARD_SHARE * k)) if leg.guard is not None else 0
        n_hand = int(round(HANDOVER_SHARE * k)) if handover else 0
        shell = (_guard_shell(leg, geometry, float(t), _free_uniform(problem, geometry, lo, hi, 40 * n_guard, rng),
                              rng)[:n_guard] if n_guard else none)
        low = (_handover_states(leg, float(t), _free_uniform(problem, geometry, lo, hi, 10 * n_hand, rng))[:n_hand]
               if n_hand else none)
        x = torch.cat([shell, low, _free_uniform(problem, geometry, lo, hi, k - len(shell) - len(low), rng)])
        x = x.to(torch.float32).to(torch.float64)  # the exported file reads float32 states
        with torch.no_grad():
            u = ctrl(float(t), x)
            if ctrl.saturation is not None:  # what the law asks for: the scale of its error
                scale = max(scale, float(ctrl.unsaturated(float(t), x).abs().max()))
            if leg.guard is not None:
                active.append(leg.guard.active(x, leg.evaluate(float(t), x)))
            if handover:
                handed.append(leg.weight(float(t), x) > 0)
            capped = leg.capped(float(t), x)
            if capped is not None:
                enveloped.append(capped)
            for i in range(min(SPREAD_ROWS, len(x))):
                spread = max(spread, float((ctrl(float(t), x[i:i + 1])[0] - u[i]).abs().max()))
        ts.append(np.full(len(x), t, dtype=np.float32))
        xs.append(x.numpy().astype(np.float32))
        us.append(u.double().numpy())
    fraction = lambda masks: float(torch.cat(masks).double().mean()) if masks else None  # noqa: E731
    either = [a | h for a, h in zip(active, handed)] if active and handed else active or handed
    return {"t": np.concatenate(ts), "x": np.concatenate(xs), "u": np.concatenate(us),
            "guard_active": fraction(active), "handover_active": fraction(handed), "exercised": fraction(either),
            "envelope_active": fraction(enveloped),
            "scale": scale, "spread": spread / max(float(np.abs(np.concatenate(us)).max()), scale, U_FLOOR)}


def parity_error(u_file: np.ndarray, u: np.ndarray, scale: float = 0.0) -> float:
    """max |u_file - u| / max(max |u|, scale, U_FLOOR) over all pairs and controls.

    `scale`: the largest input the law asks for before a saturation (`parity_points`' "scale"):
    the saturation is 1-Lipschitz, so the law's float32 error is on that scale, not the bounds'."""
    u_file, u = np.asarray(u_file, np.float64), np.asarray(u, np.float64)
    if u_file.shape != u.shape:
        raise ValueError(f"the exported law returned shape {u_file.shape}, the in-process one {u.shape}")
    return float(np.abs(u_file - u).max() / max(float(np.abs(u).max()), float(scale), U_FLOOR))


class _FileLaw:
    """The exported file as a controller: pi(t, x) = run(t repeated over the batch, x)."""

    guard = None

    def __init__(self, run: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.run = run

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        xs = x.detach().cpu().numpy().astype(np.float32)
        u = self.run(np.full(len(xs), t, dtype=np.float32), xs)
        return torch.as_tensor(np.asarray(u), dtype=x.dtype, device=x.device)


def exported_rollout(problem, system, run, forward, split: float | None = None) -> dict[str, Any]:
    """The exported law rolled out like `diffplan rollout` (same grid, integrator, reflection,
    start particles and target samples): its terminal energy ratio.

    Args:
        problem: the problem.
        system: its compiled system.
        run: the file's runner, run(t (B,), x (B, d)) -> u (B, m).
        forward: the forward stage's data (start particles of `noise: forward`).
        split: with a `start`, the first leg's length L1 (`TwoLegs.split`).

    Returns:
        {"energy_ratio": ..., "particles": N, "steps": ..., "integrator": ...}.
    """
    from ...numerics import metrics as M
    from ..rollout.stage import closed_loop, reverse_rollout, rollout_plan, two_leg_plan

    plan = rollout_plan(problem, forward)
    if problem.start is not None:  # from p_start, over both legs
        plan = two_leg_plan(problem, plan, split)
    res = reverse_rollout(closed_loop(system, _FileLaw(run)), plan.start, plan.times,
                          integrator=problem.rollout.integrator, geometry=plan.geometry,
                          label="export: rollout of the exported file")
    periodic = M.problem_periodic(problem)
    end = M.energy_distance(res.terminal.numpy(), plan.target.numpy(), periodic=periodic)
    base = M.energy_distance(plan.start.numpy(), plan.target.numpy(), periodic=periodic)
    return {"energy_ratio": M.ratio(end, base), "particles": int(len(plan.start)), "steps": len(plan.times) - 1,
            "integrator": problem.rollout.integrator}
