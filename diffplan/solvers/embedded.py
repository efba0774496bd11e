"""An embedded Runge-Kutta pair with step-size control (docs/theory.md#the-reverse-rollout).

    x_new, err, de, k_end = embedded_step(DOPRI5, f, t, x, h, k1)
    stats = integrate(DOPRI5, f, x0, stops, rtol=1e-5, atol=1e-6, max_step=0.01, on_step=...)

The pair (Dormand-Prince 5(4)) advances with its higher-order solution and estimates that
step's error by the difference to the embedded lower-order one. One step
size serves the whole batch of particles: the error norm is the largest over particles of
each particle's RMS over its coordinates, scaled by atol + rtol |x|. The controller takes the
standard step h_new = h * clip(SAFETY err^(-1/(q+1)), MIN_FACTOR, MAX_FACTOR), q the lower
order, rejects steps with err > 1, and clips steps to land exactly on every stop time. The
pair is FSAL: the last stage is f at the accepted point, the next step's first.

Torch is not imported: the steps use tensor methods only, like `ode`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction as Fr
from typing import Any, Callable

import numpy as np

from ..errors import NumericalError
from .integrator import Integrator
from .ode import Field, node_time

__all__ = [
    "EmbeddedPair", "DOPRI5", "PAIRS", "embedded_step", "stage_times", "fixed_step", "error_norm", "initial_step", "integrate",
    "StepStats", "embedded_integrator", "SAFETY", "MIN_FACTOR", "MAX_FACTOR", "MAX_STEPS",
]

# Step-size control (Hairer, Norsett & Wanner, Solving ODEs I, II.4): the next step is the one
# whose predicted error is SAFETY of the tolerance, changed by at least MIN_FACTOR and at most
# MAX_FACTOR per step (no growth right after a rejection); more than MAX_STEPS steps (accepted
# and rejected) end the integration with a NumericalError.
SAFETY = 0.9
MIN_FACTOR = 0.2
MAX_FACTOR = 10.0
MAX_STEPS = 100_000


@dataclass(frozen=True)
class EmbeddedPair:
    """A Butcher tableau with two weight rows: `b` (order `order`, the step taken) and `b_hat`
    (order `order_hat`, for the error estimate). `a[i]` holds stage i's coefficients on stages
    0..i-1 (a[0] is empty)."""

    name: str
    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    e: tuple[float, ...]  # b - b_hat: the error estimate's weights
    order: int
    order_hat: int

    @property
    def fsal(self) -> bool:
        """The last stage is f at (t + h, x_new): it is the next step's first."""
        return self.c[-1] == 1.0 and self.a[-1] == self.b[:-1] and self.b[-1] == 0.0

    @property
    def exponent(self) -> float:
        """The error of a step is O(h^(q+1)), q the lower order: h scales as err^(-1/(q+1))."""
        return 1.0 / (min(self.order, self.order_hat) + 1)


def _pair(name: str, c, a, b, b_hat, order: int, order_hat: int) -> EmbeddedPair:
    """From exact fractions, so that b - b_hat is exact before rounding."""
    fl = lambda row: tuple(float(v) for v in row)  # noqa: E731
    return EmbeddedPair(name, fl(c), tuple(fl(r) for r in a), fl(b), fl(p - q for p, q in zip(b, b_hat)),
                        order, order_hat)


# Dormand & Prince (1980), the pair of MATLAB's ode45 and scipy's RK45: 7 stages, 6 per step (FSAL)
DOPRI5 = _pair(
    "dopri5",
    c=(0, Fr(1, 5), Fr(3, 10), Fr(4, 5), Fr(8, 9), 1, 1),
    a=((), (Fr(1, 5),), (Fr(3, 40), Fr(9, 40)), (Fr(44, 45), Fr(-56, 15), Fr(32, 9)),
       (Fr(19372, 6561), Fr(-25360, 2187), Fr(64448, 6561), Fr(-212, 729)),
       (Fr(9017, 3168), Fr(-355, 33), Fr(46732, 5247), Fr(49, 176), Fr(-5103, 18656)),
       (Fr(35, 384), 0, Fr(500, 1113), Fr(125, 192), Fr(-2187, 6784), Fr(11, 84))),
    b=(Fr(35, 384), 0, Fr(500, 1113), Fr(125, 192), Fr(-2187, 6784), Fr(11, 84), 0),
    b_hat=(Fr(5179, 57600), 0, Fr(7571, 16695), Fr(393, 640), Fr(-92097, 339200), Fr(187, 2100), Fr(1, 40)),
    order=5, order_hat=4)

# Chosen over Bogacki-Shampine 3(2) by benchmarks/integrators.py (docs/theory.md#the-reverse-rollout)
PAIRS: dict[str, EmbeddedPair] = {p.name: p for p in (DOPRI5,)}


def _combine(x, h: float, coeffs, ks):
    """x + h sum_j coeffs[j] ks[j] (x None: without it), skipping zero coefficients."""
    acc = None
    for a, k in zip(coeffs, ks):
        if a:
            acc = a * k if acc is None else acc + a * k
    return h * acc if x is None else x + h * acc


def embedded_step(pair: EmbeddedPair, f: Field, t: float, x, h: float, k1: tuple[Any, Any],
                  *, error: bool = True, t_next: float | None = None):
    """One step of the pair from (t, x), k1 = f(t, x).

    Args:
        pair: the tableau.
        f: the field f(t, x) -> (xdot (B, d), u (B, m)).
        t: the step's start time.
        x: the state (B, d).
        h: the step size.
        k1: f(t, x), already evaluated (the previous step's last stage, for an FSAL pair).
        error: whether to compute the error estimate (the FSAL stage too); without it only the
            stages the step's own weights use are evaluated.
        t_next: the time of the stages at c = 1 (default t + h): a step that lands on a given time
            passes it, since t + (stop - t) can miss stop by an ulp in floats.

    Returns:
        (x_new (B, d), err (B, d) or None, de (B,) the step's effort int |u|^2 dt by the weights b,
        k_end: f(t + h, x_new) for an FSAL pair with `error`, else None).
    """
    n = len(pair.c) if error else max(i for i, w in enumerate(pair.b) if w) + 1
    vs, us = [k1[0]], [k1[1]]
    times = stage_times(pair, t, h, t_next)
    for i in range(1, n):
        v, u = f(times[i - 1], _combine(x, h, pair.a[i], vs))
        vs.append(v)
        us.append(u)
    x_new = _combine(x, h, pair.b, vs)
    de = h * sum(w * u.square().sum(-1) for w, u in zip(pair.b, us) if w)
    if not error:
        return x_new, None, de, None
    err = _combine(None, h, pair.e, vs)
    return x_new, err, de, (vs[-1], us[-1]) if pair.fsal else None


def stage_times(pair: EmbeddedPair, t: float, h: float, t_next: float | None = None) -> list[float]:
    """The times of stages 1.. of a step from t (`node_time`; those at c = 1: t_next if given)."""
    return [t_next if c == 1.0 and t_next is not None else node_time(t, c, h) for c in pair.c[1:]]


def fixed_step(pair: EmbeddedPair) -> Callable:
    """The pair's higher-order solution as a fixed-grid step (f, t, x, dt) -> (x_new, effort)."""

    def step(f: Field, t: float, x, dt: float):
        x_new, _, de, _ = embedded_step(pair, f, t, x, dt, f(t, x), error=False)
        return x_new, de

    step.__name__ = f"{pair.name}_step"
    return step


def error_norm(err, x, x_new, rtol: float, atol: float) -> float:
    """max over particles of sqrt(mean_i (err_i / (atol + rtol max(|x_i|, |x_new_i|)))^2): each
    particle's RMS over its coordinates, the worst particle. inf where the step is not finite."""
    scale = x.abs().maximum(x_new.abs()) * rtol + atol
    worst = float((err / scale).square().mean(-1).max()) if err.shape[0] else 0.0
    return math.sqrt(worst) if math.isfinite(worst) else math.inf


def initial_step(f: Field, t: float, x, k1, order: int, rtol: float, atol: float, h_max: float,
                 prepare: Callable[[np.ndarray], None] | None = None) -> float:
    """The starting step of Hairer, Norsett & Wanner (II.4): h0 = 0.01 |x| / |f| (norms scaled
    as the error's), one Euler probe for |f'|, then h with h^(p+1) max(|f|, h |f'|) = 0.01."""
    scale = x.abs() * rtol + atol
    norm = lambda z: math.sqrt(float((z / scale).square().mean(-1).max()))  # noqa: E731
    d0, d1 = norm(x), norm(k1[0])
    h0 = min(h_max, 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1)
    if prepare is not None:
        prepare(np.array([t + h0]))
    v1, _ = f(t + h0, x + h0 * k1[0])
    d2 = norm(v1 - k1[0]) / h0
    h1 = max(1e-6, h0 * 1e-3) if max(d1, d2) <= 1e-15 else (0.01 / max(d1, d2)) ** (1.0 / (order + 1))
    return min(100 * h0, h1, h_max) if math.isfinite(h1) else h0


@dataclass
class StepStats:
    """What one adaptive integration did: accepted and rejected steps, the smallest and largest
    accepted step."""

    accepted: int = 0
    rejected: int = 0
    h_min: float = math.inf
    h_max: float = 0.0


OnStep = Callable[[int, float, Any, Any, Any], tuple[Any, Any]]


def integrate(pair: EmbeddedPair, f: Field, x0, stops: np.ndarray, *, rtol: float, atol: float,
              max_step: float, on_step: OnStep, prepare: Callable[[np.ndarray], None] | None = None,
              label: str = "the adaptive integration") -> tuple[Any, StepStats]:
    """Integrate xdot = f(t, x) from stops[0] to stops[-1] with error control, landing exactly on
    every stop.

    Args:
        pair: the tableau (`PAIRS`).
        f: the field f(t, x) -> (xdot (B, d), u (B, m)).
        x0: the start state (B, d).
        stops: increasing times; each is the end of a step.
        rtol: relative tolerance of the error norm.
        atol: absolute tolerance of the error norm.
        max_step: the largest step.
        on_step: called after each accepted step as on_step(stop, t_new, x, x_new, de), stop the
            index of the stop reached or -1; returns (the state to go on from, a (B,) bool mask of
            the particles it changed from x_new, or None): their first stage is evaluated afresh.
        prepare: called with the times of a step's new stages before they are evaluated.
        label: how messages name the integration.

    Returns:
        (the state at stops[-1], `StepStats`).

    Raises:
        NumericalError: the step size fell below the resolution of t, or MAX_STEPS were taken.
    """
    stats = StepStats()
    t, x = float(stops[0]), x0
    if prepare is not None:
        prepare(np.array([t]))
    k1 = f(t, x)
    h = initial_step(f, t, x, k1, pair.order, rtol, atol, max_step, prepare)
    grow = MAX_FACTOR
    for j in range(1, len(stops)):
        stop = float(stops[j])
        while t < stop:
            remaining = stop - t
            h = min(h, max_step)
            # land on the stop: the last step ends there, and the one before splits what is left
            h_try, lands = ((remaining, True) if h >= remaining
                            else (min(h, remaining / 2) if 2 * h > remaining else h, False))
            if h_try <= 16 * np.spacing(max(abs(t), abs(stop))):
                raise NumericalError(f"{label} ({pair.name}) needs steps below the resolution of t at "
                                     f"t = {t:.6g}: the field is too stiff or not finite there; try a larger "
                                     f"rollout.eps, or looser rollout.rtol / rollout.atol")
            if stats.accepted + stats.rejected >= MAX_STEPS:
                raise NumericalError(f"{label} ({pair.name}) took {MAX_STEPS} steps and reached only t = "
                                     f"{t:.6g} of {float(stops[-1]):.6g} (the smallest step {stats.h_min:.3g}); "
                                     f"try a larger rollout.eps, or looser rollout.rtol / rollout.atol")
            t_new = stop if lands else node_time(t, 1.0, h_try)
            if prepare is not None:
                prepare(np.array(stage_times(pair, t, h_try, t_new)))
            x_new, err, de, k_end = embedded_step(pair, f, t, x, h_try, k1, t_next=t_new)
            e = error_norm(err, x, x_new, rtol, atol)
            factor = MAX_FACTOR if e == 0 else SAFETY * e ** -pair.exponent if math.isfinite(e) else MIN_FACTOR
            if not e <= 1.0:
                stats.rejected += 1
                h, grow = h_try * min(1.0, max(MIN_FACTOR, factor)), 1.0
                continue
            stats.accepted += 1
            stats.h_min, stats.h_max = min(stats.h_min, h_try), max(stats.h_max, h_try)
            x_next, changed = on_step(j if lands else -1, t_new, x, x_new, de)
            if k_end is None:
                k1 = f(t_new, x_next)
            elif changed is not None and bool(changed.any()):
                v, u = f(t_new, x_next[changed])
                k1 = (k_end[0].clone(), k_end[1].clone())
                k1[0][changed], k1[1][changed] = v, u
            else:
                k1 = k_end
            t, x = t_new, x_next
            h, grow = h_try * min(grow, max(MIN_FACTOR, factor)), MAX_FACTOR
    return x, stats


def embedded_integrator(pair: EmbeddedPair) -> Integrator:
    """The registry's record of a pair: its fixed step, its order and nodes, and the pair itself."""
    return Integrator(pair.name, fixed_step(pair), order=pair.order, kind="ode",
                      nodes=tuple(sorted(set(pair.c[:max(i for i, w in enumerate(pair.b) if w) + 1]))),
                      pair=pair)
