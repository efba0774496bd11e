"""The validated problem model: one immutable object every stage reads.

`diffplan.problem.loader.load_problem` builds it from a YAML file (plus `--set`
overrides); nothing downstream ever sees the raw YAML. Vectors are tuples in
state order (the order of `states`), matrices tuples of row tuples, so the
model is hashable and cannot be mutated by accident.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import sympy

from ..geometry.shapes import Ball, Box
from ..numerics.distributions.kinds import Noise, Target  # each kind's spec with its contract
from .options import CheckOptions, ForwardOptions, ReportOptions, RobustnessOptions, RolloutOptions, TrainOptions

__all__ = [
    "Vector", "Matrix", "Dynamics", "ControlBounds", "Start", "Domain", "Obstacle", "default_plot",
    "closed_form_applies", "has_walls", "Problem",
]

Vector = tuple[float, ...]
Matrix = tuple[tuple[float, ...], ...]


# --------------------------------------------------------------------- dynamics
@dataclass(frozen=True)
class Dynamics:
    """xdot = drift(x) + sum_i inputs[i](x) u_i, parameters already substituted.

    `drift` has one sympy expression per state; `inputs` one vector field
    (a tuple of d expressions) per control. `A`, `B` are set when the system
    is linear time-invariant (drift = A x, constant inputs = columns of B),
    whether it was written as matrices or as expressions.
    """

    drift: tuple[sympy.Expr, ...]
    inputs: tuple[tuple[sympy.Expr, ...], ...]
    A: Matrix | None = None
    B: Matrix | None = None

    @property
    def is_lti(self) -> bool:
        return self.A is not None and self.B is not None

    @property
    def is_driftless(self) -> bool:
        return all(sympy.simplify(e) == 0 for e in self.drift)


# ------------------------------------------------------------------ control bounds
@dataclass(frozen=True)
class ControlBounds:
    """What the actuators can do: an interval per control (-inf / inf where a side is free) and an
    optional bound on the Euclidean norm of u (docs/theory.md#bounded-controls).

    A law's u is saturated by clamping each control into its interval, then scaling u down onto
    the norm ball if it lies outside.
    """

    lower: Vector  # (m,)
    upper: Vector
    norm: float | None = None

    def content(self, controls: tuple[str, ...]) -> dict[str, Any]:
        """The JSON-able form (problem file order; None for a free side): cache keys, sidecars, reports."""
        side = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
        return {"controls": {u: [side(lo), side(hi)] for u, lo, hi in zip(controls, self.lower, self.upper)},
                "norm": None if self.norm is None else float(self.norm)}

    def describe(self, controls: tuple[str, ...]) -> str:
        """The bounds in words: `|v| <= 2, omega in [-1, 3], |u| <= 4`."""
        parts = []
        for u, lo, hi in zip(controls, self.lower, self.upper):
            if np.isfinite(lo) and np.isfinite(hi) and lo == -hi:
                parts.append(f"|{u}| <= {hi:g}")
            elif np.isfinite(lo) or np.isfinite(hi):
                parts.append(f"{u} in [{lo:g}, {hi:g}]")
        if self.norm is not None:
            parts.append(f"|u| <= {self.norm:g}")
        return ", ".join(parts)


# ----------------------------------------------------------------------- domain
@dataclass(frozen=True)
class Start:
    """`start:`: where the rollout starts, p_start, and its first leg (docs/theory.md#start-distributions).

    `law` is the declared law smoothed where it has no density (Dirac components and samples
    convolved with N(0, smoothing^2 I)); `horizon` the first leg's T_1.
    """

    law: Target
    horizon: float
    smoothing: float

    def content(self) -> dict[str, Any]:
        from .canon import _canon

        return {"law": _canon(self.law.cache_content(), True), "horizon": float(self.horizon),
                "smoothing": float(self.smoothing)}


@dataclass(frozen=True)
class Domain:
    """A box (every state bounded) with optional periodic coordinates, or R^d."""

    bounded: bool
    lower: Vector | None = None  # (d,) when bounded
    upper: Vector | None = None
    periodic: tuple[int, ...] = ()  # state indices that wrap around

    def periods(self) -> tuple[tuple[int, float], ...]:
        """(state index, period) of each periodic coordinate."""
        if not self.bounded:
            return ()
        return tuple((i, float(self.upper[i] - self.lower[i])) for i in self.periodic)

    def volume(self) -> float:
        if not self.bounded:
            return float("inf")
        return float(np.prod(np.subtract(self.upper, self.lower)))


# -------------------------------------------------------------------- obstacles
# the obstacles are the geometry's shapes (Ball, Box): one definition of each
Obstacle = Union[Ball, Box]


# ---------------------------------------------------------------------- problem
def default_plot(states: tuple[str, ...]) -> tuple[str, ...]:
    """The coordinates the pictures show when `report.plot` is not given: the first two states."""
    return tuple(states[:2])


def closed_form_applies(dynamics, domain, obstacles) -> bool:
    """The LTI closed form applies: linear dynamics on R^d with no obstacles (`Problem.closed_form`)."""
    return bool(dynamics.is_lti and not domain.bounded and not obstacles)


def has_walls(domain) -> bool:
    """The domain has walls the forward process reflects at: a box with a coordinate that does not wrap."""
    return bool(domain.bounded and len(domain.periodic) < len(domain.lower))


@dataclass(frozen=True, eq=False)
class Problem:
    """A validated problem, immutable: what every stage reads (never the raw YAML).

    `load_problem` builds it. `fingerprint(section)` is a section's canonical content, the
    material of the cache keys; `plot_coords()` the two coordinates the pictures show.
    """

    name: str
    description: str
    source: Path | None  # the problem file, if any
    states: tuple[str, ...]
    controls: tuple[str, ...]
    parameters: tuple[tuple[str, float], ...]
    dynamics: Dynamics
    domain: Domain
    obstacles: tuple[Obstacle, ...]
    target: Target
    noise: Noise
    horizon: float
    dt: float
    forward: ForwardOptions
    train: TrainOptions
    rollout: RolloutOptions
    report: ReportOptions
    check: CheckOptions
    # Canonical JSON-able content of each top-level section after overrides
    # and defaults (see `fingerprint`); filled by the loader.
    sections: tuple[tuple[str, Any], ...] = ()
    # train.init = score (Algorithm 1 only): the options of the Algorithm 2 fit it starts from,
    # the top-level train options with the `score` block on top; None otherwise
    train_init: TrainOptions | None = None
    # (option path, value, reason) of each stage option that was `auto` (`diffplan.problem.auto`)
    resolved: tuple[tuple[str, Any, str], ...] = ()
    # the controls' bounds (`controls: {v: [-2, 2]}`, `control_norm: 3`); None: unbounded
    bounds: ControlBounds | None = None
    # the dynamics with the parameters kept as symbols (a perturbed plant substitutes other values);
    # None when there are no parameters
    parametric: Dynamics | None = None
    robustness: RobustnessOptions = dataclasses.field(default_factory=RobustnessOptions)
    # `start:` (None: the rollout starts from p_n), and the problem of its first leg: this one with
    # the start law as its target and the start's horizon, whose forward and train stages give
    # the law that the first leg runs backwards
    start: Start | None = None
    start_problem: "Problem | None" = None
    leg: str = ""  # "start" for a start problem (its warnings name start.horizon)
    # `budget:` in seconds (None: none): `diffplan.pipeline.budget` scales the sizes to it; in no key
    # itself, the sizes it chooses are
    budget: float | None = None

    def __post_init__(self) -> None:
        """A problem built by hand (tests, the API) may still hold `auto` options: resolve them
        here with the loader's rules (`problem.auto`), so no stage ever sees `auto`."""
        from .auto import AUTO, resolve_auto

        names = ("forward", "train", "rollout", "report", "check")
        opts = [getattr(self, n) for n in names] + ([self.train_init] if self.train_init is not None else [])
        if not any(getattr(o, f.name) == AUTO for o in opts for f in dataclasses.fields(o)):
            return
        stages, init, resolved = resolve_auto(
            {n: getattr(self, n) for n in names}, self.train_init, dynamics=self.dynamics, target=self.target,
            horizon=self.horizon, dt=self.dt, states=self.states,
            closed_form=closed_form_applies(self.dynamics, self.domain, self.obstacles),
            walls=has_walls(self.domain), obstacles=tuple(self.obstacles), noise_density=self.noise.has_density)
        for n in names:
            object.__setattr__(self, n, stages[n])
        object.__setattr__(self, "train_init", init)
        object.__setattr__(self, "resolved", tuple(self.resolved) + tuple(resolved))

    @property
    def d(self) -> int:
        return len(self.states)

    @property
    def m(self) -> int:
        return len(self.controls)

    @property
    def periods(self) -> tuple[tuple[int, float], ...]:
        """(state index, period) of each periodic coordinate."""
        return self.domain.periods()

    def warm_start_problem(self) -> "Problem | None":
        """The problem whose `score` fit a `kl` law's warm start is (train.init = score): this one
        with the warm start's train options as its own, keyed as a `--set train.algorithm=score` run
        of it would be, so that a cached fit of those settings is reused rather than repeated
        (`pipeline/registry.py`). None when the law has no warm start."""
        if self.train_init is None:
            return None
        from .canon import stage_section

        sections = tuple((k, stage_section("train", self.train_init) if k == "train" else v)
                         for k, v in self.sections)
        return dataclasses.replace(self, train=self.train_init, train_init=None, sections=sections)

    @property
    def closed_form(self) -> bool:
        """The LTI closed form applies: linear dynamics on R^d with no obstacles.

        (Reflection at a boundary breaks the Gaussian-mixture forward law.)
        """
        return closed_form_applies(self.dynamics, self.domain, self.obstacles)

    def state_index(self, name: str) -> int:
        return self.states.index(name)

    def plot_coords(self) -> tuple[str, ...]:
        """The state names the pictures show: `report.plot`, or the first two states (one if d = 1)."""
        return tuple(self.report.plot) or default_plot(self.states)

    def plot_dims(self) -> list[int]:
        """The state indices of `plot_coords`."""
        return [self.state_index(s) for s in self.plot_coords()]

    def symbols(self) -> tuple[sympy.Symbol, ...]:
        return tuple(sympy.Symbol(s, real=True) for s in self.states)

    def fingerprint(self, section: str) -> Any:
        """Canonical JSON-able content of one section, for cache keys.

        Sections: states, controls, dynamics, domain, obstacles, target, noise,
        horizon, dt, forward, train, rollout, report, check. Defaults are filled
        in, so writing a default explicitly changes no key; `name` and
        `description` are not sections and invalidate nothing.
        """
        for key, value in self.sections:
            if key == section:
                return value
        raise KeyError(f"unknown problem section {section!r}")
