"""One rollout of the law on a perturbed plant (docs/theory.md#robustness).

    pert = Perturbation(control_rate=10.0, process_noise=0.05, gains={"v": 0.1})
    res = perturbed_rollout(problem, system, controller, x0, times, pert, seed=0)   # res.terminal, ...

What a deployed law meets and the ideal model leaves out, each a size that is zero for none:

- `control_rate` (Hz, per unit of time): a sampled-data controller. The law is evaluated at the
  ticks k / rate only, on the state then measured, and its output held until the next tick
  (zero-order hold); the plant is integrated between with that constant input.
- `process_noise` sigma: additive Brownian noise on every state, dx += sigma dW (a standard
  deviation of sigma per square root of unit time), after each integrator step.
- `sensor_noise` sigma: the law sees x + sigma N(0, I), drawn afresh at each tick (without a hold,
  at each integrator step: the step is then the sampling period).
- `gains` {control: e}: the actuator delivers (1 + e) u_i of the saturated u_i.
- `parameters` {name: e}: the plant's parameter p is (1 + e) p; the law is the nominal one.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import NumericalError, StageError

if TYPE_CHECKING:  # annotations only
    from ...numerics.system import CompiledSystem
    from ...problem.model import Problem
    from ..train.controller import Controller

__all__ = ["KINDS", "Perturbation", "parse_combined", "PerturbedResult", "perturbed_plant", "perturbed_rollout",
           "dynamics_parameters"]

KINDS = ("control_rate", "process_noise", "sensor_noise", "gain", "parameter")


@dataclass(frozen=True)
class Perturbation:
    control_rate: float = 0.0  # Hz; 0: continuous feedback (the law at every integrator stage)
    process_noise: float = 0.0
    sensor_noise: float = 0.0
    gains: tuple[tuple[str, float], ...] = ()  # (control, relative error)
    parameters: tuple[tuple[str, float], ...] = ()  # (parameter, relative error)

    def describe(self) -> str:
        parts = []
        if self.control_rate:
            parts.append(f"{self.control_rate:g} Hz hold")
        if self.process_noise:
            parts.append(f"process noise {self.process_noise:g}")
        if self.sensor_noise:
            parts.append(f"sensor noise {self.sensor_noise:g}")
        parts += [f"gain {u} {e:+.0%}" for u, e in self.gains]
        parts += [f"parameter {p} {e:+.0%}" for p, e in self.parameters]
        return ", ".join(parts) or "none"


def parse_combined(entries, controls, parameters) -> Perturbation:
    """`robustness.combined` ["control_rate=10", "process_noise=0.05", "gain.v=0.1", "parameter.r=-0.05"]
    -> the `Perturbation`; ValueError (index, message) naming the entry that is wrong."""
    fields_: dict[str, Any] = {"gains": [], "parameters": []}
    for i, entry in enumerate(entries):
        kind, sep, text = entry.partition("=")
        kind, _, name = kind.strip().partition(".")
        try:
            size = float(text)
        except ValueError:
            size = float("nan")
        if not sep or kind not in KINDS or not np.isfinite(size):
            raise ValueError(i, f"expected kind=size with kind one of {', '.join(KINDS)} (gain.<control>, "
                                f"parameter.<name>) and a number, got {entry!r}")
        if kind in ("gain", "parameter"):
            names = controls if kind == "gain" else parameters
            if name not in names:
                raise ValueError(i, f"`{kind}.{name}`: expected {kind}.<name> with a name among "
                                    f"{', '.join(names) or 'none (no parameters declared)'}")
            if not size > -1:
                raise ValueError(i, f"a relative error must be > -1, got {size:g}")
            fields_["gains" if kind == "gain" else "parameters"].append((name, size))
        elif name or not size >= 0:
            raise ValueError(i, f"`{kind}` takes a size >= 0 and no name, got {entry!r}")
        else:
            fields_[kind] = size
    return Perturbation(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields_.items()})


@dataclass
class PerturbedResult:
    terminal: Any  # (N, d) float64 tensor
    crossings: Any  # (N,) int: steps that entered an obstacle and were put back
    steps: int
    evaluations: int  # calls of the law
    retaken: int = 0  # particle steps retaken in substeps round an obstacle (`rollout.stage.retake_step`)
    retake_budget_left: float = 1.0  # the share of the retake's budget left unspent


def dynamics_parameters(problem) -> tuple[str, ...]:
    """The declared parameters that appear in the dynamics (in declaration order): only those change
    the plant. A parameter used in a numeric field alone (an obstacle's radius, a bound) is a
    number there, and perturbing it would change nothing."""
    dyn = problem.parametric
    if dyn is None:
        return ()
    import sympy

    used = set()
    for e in (*dyn.drift, *(c for g in dyn.inputs for c in g)):
        used |= {s.name for s in sympy.sympify(e).free_symbols}
    return tuple(name for name, _ in problem.parameters if name in used)


def perturbed_plant(problem, system, pert: Perturbation):
    """The compiled system with the parameters off by the perturbation's relative errors (the
    nominal `system` when none are)."""
    if not pert.parameters:
        return system
    import sympy

    from ...numerics.system import compile_system

    if problem.parametric is None:
        raise StageError("a parameter error needs the problem's parameters; this problem declares none")
    declared, errors = dict(problem.parameters), dict(pert.parameters)
    unknown = sorted(set(errors) - set(declared))
    if unknown:
        raise StageError(f"unknown parameter `{unknown[0]}`; parameters: {', '.join(declared)}")
    values = {sympy.Symbol(name, real=True): value * (1.0 + errors.get(name, 0.0))
              for name, value in declared.items()}
    dyn = problem.parametric
    perturbed = dataclasses.replace(
        dyn, drift=tuple(sympy.sympify(e).subs(values) for e in dyn.drift),
        inputs=tuple(tuple(sympy.sympify(e).subs(values) for e in g) for g in dyn.inputs), A=None, B=None)
    return compile_system(dataclasses.replace(problem, dynamics=perturbed))


def _ticks(times: np.ndarray, rate: float) -> np.ndarray:
    """The hold's ticks k / rate within [times[0], times[-1])."""
    t0, t1 = float(times[0]), float(times[-1])
    k = np.arange(int(np.ceil(t0 * rate - 1e-9)), int(np.ceil(t1 * rate - 1e-9)))
    return k / rate


def _merged(times: np.ndarray, ticks: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The grid with the ticks in it (a grid time within 1e-9 of the span of a tick is that tick),
    and which of its times are ticks."""
    if ticks is None:
        return times, np.zeros(len(times), dtype=bool)
    close = 1e-9 * max(float(times[-1] - times[0]), 1e-300)
    near = np.abs(times[:, None] - ticks[None, :]).min(1) <= close if len(ticks) else np.zeros(len(times), bool)
    grid = np.concatenate([ticks, times[~near]])
    order = np.argsort(grid, kind="stable")
    is_tick = np.concatenate([np.ones(len(ticks), bool), np.zeros(int((~near).sum()), bool)])[order]
    return grid[order], is_tick


def _held_field(plant, held, rows=None):
    """The plant under the held input `held` (N, m), of the particles `rows` (None: all)."""
    u = held if rows is None else held[rows]
    return lambda s, z: (plant.velocity(z, u), u)


def _measured_field(plant, law, kick, rows=None):
    """The plant under the law of the measured state z + kick (N, d), of the particles `rows`."""
    e = kick if rows is None else kick[rows]

    def f(s, z):
        u = law(s, z + e)
        return plant.velocity(z, u), u
    return f


def perturbed_rollout(problem: Problem, system: CompiledSystem, controller: Controller, x0: Any, times: np.ndarray,
                      pert: Perturbation, *, seed: int, geometry: Any = None,
                      integrator: str = "rk4") -> PerturbedResult:
    """The closed loop of `controller` (the nominal law, saturated as it is) on the perturbed plant.

    Args:
        problem: the problem (its controls name the gains).
        system: the nominal compiled system.
        controller: the law, pi(t, x) -> (B, m).
        x0: the start particles (N, d), float64.
        times: the fixed step grid (the rollout's); a hold adds its ticks to it.
        pert: the perturbation.
        seed: the seed of the noise draws.
        geometry: reflects each step at walls and obstacles (None: R^d).
        integrator: a fixed-step ODE scheme (euler, heun, rk4) for the plant between noise kicks.

    Returns:
        `PerturbedResult`: the terminal cloud and the obstacle put-backs per particle.

    Raises:
        NumericalError: the particles left the finite numbers.
    """
    import torch

    from ...solvers import INTEGRATORS
    from ...solvers.ode import evaluation_times
    from ..rollout.stage import budget_left, has_obstacles, retake_budget, retake_step

    scheme = INTEGRATORS[integrator]
    if scheme.pair is not None:  # an adaptive scheme does not step a noisy or held plant: its fixed step
        scheme = INTEGRATORS["rk4"]
    plant = perturbed_plant(problem, system, pert)
    gen = torch.Generator().manual_seed(int(seed))
    gain = torch.ones(problem.m, dtype=torch.float64)
    for name, err in pert.gains:
        if name not in problem.controls:
            raise StageError(f"unknown control `{name}`; controls: {', '.join(problem.controls)}")
        gain[problem.controls.index(name)] = 1.0 + err
    gain = gain.to(x0.device)
    ticks = _ticks(times, pert.control_rate) if pert.control_rate else None
    grid, is_tick = _merged(np.asarray(times, dtype=np.float64), ticks)
    prepare = getattr(controller, "prepare", None)
    if callable(prepare):
        prepare(ticks if ticks is not None else evaluation_times(grid, scheme))
    calls = [0]

    def law(t: float, y):
        calls[0] += 1
        return controller(float(t), y).to(torch.float64) * gain

    def noisy(x, sigma: float):
        return x + sigma * torch.randn(x.shape, generator=gen, dtype=torch.float64).to(x.device) if sigma else x

    x = x0.clone().to(torch.float64)
    crossings = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    held = None
    obstacles = has_obstacles(geometry)
    full = retake_budget(len(grid) - 1, x.shape[0])
    budget, retaken = list(full), 0
    with torch.no_grad():
        for k in range(len(grid) - 1):
            t, h = float(grid[k]), float(grid[k + 1] - grid[k])
            if ticks is not None:
                if held is None or is_tick[k]:
                    held = law(t, noisy(x, pert.sensor_noise))
                rows_field = partial(_held_field, plant, held)
            else:
                kick = noisy(torch.zeros_like(x), pert.sensor_noise)  # one measurement error per step
                rows_field = partial(_measured_field, plant, law, kick)
            f = rows_field(None)
            x_new, de = scheme.step(f, t, x, h)
            if not bool(torch.isfinite(x_new).all()):
                bad = int((~torch.isfinite(x_new).all(1)).sum())
                raise NumericalError(f"the perturbed rollout ({pert.describe()}) diverged: {bad} particles are not "
                                     f"finite at t = {grid[k + 1]:.6g}")
            spread = pert.process_noise * h ** 0.5  # the step's Brownian increment's standard deviation
            if obstacles:  # as the rollout: a step into an obstacle retaken in substeps, then the noise
                _, _, (x_new, hit), count = retake_step(scheme, f, t, h, x, x_new, de, geometry, budget, rows_field)
                retaken += count
                if spread:
                    x_new, hit_noise = geometry.reflect(x_new, noisy(x_new, spread))
                    hit = hit | hit_noise
                crossings += hit.long()
            else:
                x_new = noisy(x_new, spread)
                if geometry is not None:
                    x_new, hit = geometry.reflect(x, x_new)
                    crossings += hit.long()
            x = x_new
    return PerturbedResult(terminal=x, crossings=crossings, steps=len(grid) - 1, evaluations=calls[0],
                           retaken=retaken, retake_budget_left=budget_left(budget, full) if obstacles else 1.0)
