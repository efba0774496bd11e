"""`Integrator`: one scheme's step function and its declared order (docs/theory.md#the-reverse-rollout)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["EXACT", "Integrator"]

# The order of a step that samples the exact transition law: no discretisation error at any step size.
EXACT = math.inf


@dataclass(frozen=True)
class Integrator:
    """A scheme: `step`, and `order` p, the error at a fixed end time being O(h^p) for smooth
    coefficients (an ODE scheme: strong, of the state; an SDE step: weak, of E phi(X_T); EXACT:
    none). `nodes`: an ODE scheme's fractions c of a step at which it evaluates f(t + c h, .).
    `pair`: an embedded Runge-Kutta pair (`embedded.EmbeddedPair`) for a scheme that controls its
    step size (the rollout then chooses its steps; `step` is the pair's fixed step)."""

    name: str
    step: Callable
    order: float
    kind: str  # "ode" (xdot = f(t, x), the rollout) | "sde" (the forward Ito SDE)
    nodes: tuple[float, ...] = ()
    pair: Any = None
