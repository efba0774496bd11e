"""The controller interface pi(t, x) and the obstacle guard wrapped around learned laws."""
from __future__ import annotations

import torch

__all__ = ["Controller", "ObstacleGuard"]


class Controller:
    """pi(t, x): t the controlled time in [0, T], x (B, d) -> (B, m). Inference only (no grad)."""

    algorithm: str = ""
    guard: "ObstacleGuard | None" = None  # set by load_controller when the problem has obstacles

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            u = self.evaluate(float(t), x)
            return self.guard(x, u) if self.guard is not None else u

    def evaluate(self, t: float, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class ObstacleGuard:
    """u -> u' with the closed-loop velocity's component into each obstacle limited to rate times
    the distance to it: n . (g0 + G u') >= -rate * dist (n the outward normal of the obstacle).

    The exact reverse feedback is tangent to a reflecting surface (zero normal flux), so it never
    enters an obstacle; a fitted one leaks through it. The guard adds the least-norm correction
    G^T n (n^T G G^T n)^-1 (-rate dist - n . v) where the bound is violated: the distance then
    decays at most like exp(-rate t) and stays positive (rate dt <= 1/2 keeps rk4 and Euler steps
    outside too), inside it pushes out; elsewhere u is untouched.
    """

    def __init__(self, problem, system, rate: float):
        self.system, self.rate = system, float(rate)
        self.obstacles = list(problem.obstacles)
        # the bound holds off a thin shell (1% of the obstacle's size), not the surface itself, so
        # particles the field presses against an obstacle hover outside it instead of grazing it
        self.margin = {id(ob): 0.01 * ob.size for ob in self.obstacles}
        dom = problem.domain
        self.periods = ({i: float(dom.upper[i] - dom.lower[i]) for i in dom.periodic}
                        if dom.bounded else {})

    def _distance_normal(self, ob, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(signed distance (B,), outward unit normal (B, d)) of obstacle ob at x."""
        dims = list(ob.dims)
        dist, n_ob = ob.distance_normal(x[:, dims], self.periods)
        n = torch.zeros_like(x)
        n[:, dims] = n_ob
        return dist, n

    def _corrected(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(u' in float64, (B,) True where some obstacle's bound was violated and corrected)."""
        xd = x.to(torch.float64)
        ud = u.to(torch.float64)
        G = self.system.inputs(xd)  # (B, d, m)
        active = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        for ob in self.obstacles:
            dist, n = self._distance_normal(ob, xd)
            v = self.system.velocity(xd, ud)
            gn = torch.einsum("bdm,bd->bm", G, n)  # G^T n
            need = -self.rate * (dist - self.margin[id(ob)]) - (n * v).sum(1)  # > 0: approaching too fast
            q = gn.square().sum(1)
            fix = (need > 0) & (q > 1e-12)
            ud = ud + torch.where(fix, need / q.clamp_min(1e-12), 0.0).unsqueeze(1) * gn
            active = active | fix
        return ud, active

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._corrected(x, u)[0].to(u.dtype)

    def active(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(B,) bool: where the guard changes u (some obstacle's bound is violated)."""
        return self._corrected(x, u)[1]
