"""Every integrator (docs/theory.md#the-reverse-rollout, docs/theory.md#the-forward-processes).

    INTEGRATORS[name] -> Integrator(name, step, order, kind, nodes)

`ode`: the rollout's fixed-step schemes (euler, heun, rk4; strong order 1, 2, 4); `embedded`: the
adaptive one, an embedded Runge-Kutta pair with error control (dopri5: order 5); `sde`: the forward
SDE's Euler-Maruyama step (weak order 1) and the exact LTI step (order EXACT); `grids`: the
time grids. tests/test_solvers.py measures every registered order. This package imports
neither torch nor the stages, so that the options can take their choices from it.
"""
from __future__ import annotations

from .embedded import DOPRI5, embedded_integrator
from .integrator import Integrator
from .lti import LTI_EXACT
from .ode import EULER, HEUN, RK4
from .sde import EULER_MARUYAMA

__all__ = ["INTEGRATORS", "ODE_SCHEMES"]

INTEGRATORS: dict[str, Integrator] = {s.name: s for s in (
    EULER, HEUN, RK4, embedded_integrator(DOPRI5), EULER_MARUYAMA, LTI_EXACT)}
# rollout.integrator's choices
ODE_SCHEMES: tuple[str, ...] = tuple(n for n, s in INTEGRATORS.items() if s.kind == "ode")
