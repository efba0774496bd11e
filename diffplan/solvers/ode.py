"""The rollout's ODE schemes (docs/theory.md#the-reverse-rollout): one step of a field
f(t, x) -> (xdot (B, d), u (B, m)), returning the new state and the step's control effort
int |u|^2 dt by the scheme's own quadrature. Each declares its strong order, for the state and
the effort alike (the effort is the same scheme on the augmented ODE e' = |u|^2)."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from .integrator import Integrator

__all__ = ["Field", "euler_step", "heun_step", "rk4_step", "EULER", "HEUN", "RK4", "node_time", "evaluation_times"]

Field = Callable[[float, Any], tuple[Any, Any]]  # (t, x) -> (xdot (B, d), u (B, m))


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


EULER = Integrator("euler", euler_step, order=1, kind="ode", nodes=(0.0,))
HEUN = Integrator("heun", heun_step, order=2, kind="ode", nodes=(0.0, 1.0))
RK4 = Integrator("rk4", rk4_step, order=4, kind="ode", nodes=(0.0, 0.5, 1.0))


def node_time(t: float, c: float, dt: float) -> float:
    """The time of a stage at fraction c of the step, in the float arithmetic every step uses."""
    return t if c == 0.0 else t + dt if c == 1.0 else t + c * dt


def evaluation_times(times: np.ndarray, scheme: Integrator) -> np.ndarray:
    """Every time the scheme passes to the field over the grid `times`, computed with the
    same float arithmetic as the steps (`node_time`), so a controller can prepare exactly those."""
    out = []
    for k in range(len(times) - 1):
        t, dt = float(times[k]), float(times[k + 1] - times[k])
        out += [node_time(t, c, dt) for c in scheme.nodes]
    return np.unique(np.array(out, dtype=np.float64))
