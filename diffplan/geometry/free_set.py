"""The domain minus the obstacles: membership, wrapping, mirror reflection, surfaces.

    geo = Geometry.from_problem(problem)
    geo.contains(x)            # (B,) inside the box (closed) and outside every obstacle (open)
    geo.wrap(x)                # periodic coordinates into [lower, upper)
    geo.reflect(x_prev, x_new) # (x, hit): the step mirrored back across every surface it crossed
    geo.surfaces()             # box faces and obstacle surfaces, for `check` and `report`

Reflection is the discretisation of the zero-flux boundary condition
(docs/theory.md#reflection-at-walls-and-obstacles): the segment x_prev -> x_new
is followed to its first crossing with a surface, the rest of the step is
mirrored across the tangent plane there, and this repeats (bounded) until the
step stays in the free set. A step that cannot be resolved falls back to
x_prev, so a particle never ends outside the box or inside an obstacle.
`x_prev` must be free.
Periodic coordinates have no faces; the step is taken unwrapped and wrapped
at the end (obstacles over a periodic coordinate use its nearest image).
`reflect_t` picks the path: column-major closed forms and the ball-only bounce
in `reflect_fast`, the segment followed shape by shape in `reflect` (any
shapes, autograd). Each shape's own sums are in `shapes`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..problem.model import Obstacle, Problem
from . import reflect as general
from . import reflect_fast as fast
from .reflect_fast import MAX_BOUNCES
from .shapes import Ball

__all__ = ["Surface", "Geometry"]


@dataclass(frozen=True)
class Surface:
    """One piece of the boundary of the free set.

    kind: "face" (a face of the domain box, coordinate `dim` = `value`),
          "ball" (the sphere of obstacle `obstacle` in coordinates `dims`),
          "box_face" (a face of box obstacle `obstacle`: coordinate `dim` = `value`,
          the other obstacle coordinates within `lower`..`upper`).
    `side` is -1 for a lower face, +1 for an upper one (0 for a ball).
    """

    kind: str
    label: str
    dims: tuple[int, ...]
    obstacle: int | None = None
    dim: int | None = None
    value: float | None = None
    side: int = 0
    center: tuple[float, ...] | None = None
    radius: float | None = None
    lower: tuple[float, ...] | None = None  # box_face: the obstacle box in `dims`
    upper: tuple[float, ...] | None = None

    def normal(self, x: torch.Tensor) -> torch.Tensor:
        """Unit normal at points x (B, d) of the surface, pointing into the free set."""
        n = torch.zeros_like(x)
        if self.kind == "ball":
            c = torch.as_tensor(self.center, dtype=x.dtype, device=x.device)
            r = x[:, list(self.dims)] - c
            n[:, list(self.dims)] = r / r.norm(dim=1, keepdim=True).clamp_min(1e-300)
        elif self.kind == "face":
            n[:, self.dim] = -float(self.side)  # the domain is inside the face
        else:
            n[:, self.dim] = float(self.side)  # the obstacle is inside, the free set outside
        return n

    def sample(self, n: int, generator: torch.Generator, box_lower: Sequence[float],
               box_upper: Sequence[float], *, dtype=torch.float64) -> torch.Tensor:
        """n points on the surface, other coordinates uniform in the given box (d-vectors).

        Points may lie inside another obstacle; filter with `Geometry.contains`.
        """
        lo = torch.as_tensor(box_lower, dtype=dtype)
        hi = torch.as_tensor(box_upper, dtype=dtype)
        x = lo + (hi - lo) * torch.rand(n, lo.numel(), generator=generator, dtype=dtype)
        if self.kind == "ball":
            z = torch.randn(n, len(self.dims), generator=generator, dtype=dtype)
            z = z / z.norm(dim=1, keepdim=True)
            x[:, list(self.dims)] = torch.as_tensor(self.center, dtype=dtype) + self.radius * z
        else:
            if self.kind == "box_face":
                for k, j in enumerate(self.dims):
                    u = torch.rand(n, generator=generator, dtype=dtype)
                    x[:, j] = self.lower[k] + (self.upper[k] - self.lower[k]) * u
            x[:, self.dim] = self.value
        return x


class Geometry:
    """The free set: the domain box (or R^d) minus the open obstacles."""

    def __init__(self, d: int, lower: Sequence[float] | None, upper: Sequence[float] | None,
                 periodic: Sequence[int] = (), obstacles: Sequence[Obstacle] = (),
                 names: Sequence[str] | None = None):
        self.d = d
        self.bounded = lower is not None
        self.lower = np.array(lower, dtype=float) if self.bounded else np.full(d, -np.inf)
        self.upper = np.array(upper, dtype=float) if self.bounded else np.full(d, np.inf)
        self.periodic = tuple(sorted(periodic))
        if self.periodic and not self.bounded:
            raise ValueError("periodic coordinates need a bounded domain")
        self.period = self.upper - self.lower
        self.periods = {j: float(self.period[j]) for j in self.periodic}  # what the shapes' images take
        # the faces particles reflect at: bounded, non-periodic coordinates
        self.walls = tuple(j for j in range(d) if self.bounded and j not in self.periodic)
        self.obstacles = tuple(obstacles)
        self.names = tuple(names) if names is not None else tuple(f"x{j}" for j in range(d))
        self._cache: dict = {}

    @classmethod
    def from_problem(cls, problem: Problem) -> "Geometry":
        dom = problem.domain
        return cls(problem.d, dom.lower if dom.bounded else None, dom.upper if dom.bounded else None,
                   dom.periodic, problem.obstacles, problem.states)

    @property
    def has_boundary(self) -> bool:
        return bool(self.walls) or bool(self.obstacles)

    # ---- constants on the right device/dtype -----------------------------------
    def const(self, name: str, values, like: torch.Tensor) -> torch.Tensor:
        """values as a tensor of like's dtype and device, built once per (name, dtype, device)."""
        key = (name, like.dtype, like.device)
        if key not in self._cache:
            self._cache[key] = torch.as_tensor(np.asarray(values, dtype=float), dtype=like.dtype,
                                               device=like.device)
        return self._cache[key]

    def wall_index(self, device) -> torch.Tensor:
        """The wall coordinates as an index tensor on device, built once."""
        key = ("k_wall", device)
        if key not in self._cache:
            self._cache[key] = torch.as_tensor(list(self.walls), device=device)
        return self._cache[key]

    # ---- membership --------------------------------------------------------------
    def in_box(self, x: torch.Tensor) -> torch.Tensor:
        ok = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        if self.walls:
            w = list(self.walls)
            xs = x[:, w]
            ok = ((xs >= self.const("lo_w", self.lower[w], x)) & (xs <= self.const("hi_w", self.upper[w], x))).all(1)
        return ok

    def in_obstacle(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) True inside some (open) obstacle."""
        inside = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        for ob in self.obstacles:
            inside |= ob.contains(x[:, list(ob.dims)], self.periods)
        return inside

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) inside the domain box and outside every obstacle (periodic coordinates never leave)."""
        ok = self.in_box(x)
        if self.obstacles:
            ok &= ~self.in_obstacle(x)
        return ok

    def wrap(self, x: torch.Tensor, *, inplace: bool = False) -> torch.Tensor:
        """Periodic coordinates into [lower, upper)."""
        if not self.periodic:
            return x
        y = x if inplace else x.clone()
        for j in self.periodic:
            lo, hi, p = float(self.lower[j]), float(self.upper[j]), float(self.period[j])
            _wrap_column(y[:, j], lo, hi, p)
        return y

    # ---- reflection: the fast path (reflect_fast) and the general one (reflect) --
    def _wrap_t(self, X: torch.Tensor) -> None:
        """Periodic rows of X (d, n) into [lower, upper), in place."""
        for j in self.periodic:
            lo, hi, p = float(self.lower[j]), float(self.upper[j]), float(self.period[j])
            _wrap_column(X[j], lo, hi, p)

    def reflect(self, x_prev: torch.Tensor, x_new: torch.Tensor, *, inplace: bool = False,
                max_bounces: int = MAX_BOUNCES, conormal=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mirror the steps x_prev -> x_new back across each surface they cross; wrap.

        Returns (x, hit): x free (B, d); hit (B,) True where the step entered an obstacle.
        With inplace=True x_new is overwritten and returned. Steps that come near an
        obstacle follow the segment surface by surface; the others only meet box
        faces and are folded back in closed form. conormal(p) -> G(p) (B, d, m)
        reflects along G G^T n instead of n (see `reflect.mirror`); the steps that cross a
        box face then follow the segment face by face (vectorised, `reflect_fast.fold_walls_oblique`).
        """
        B = x_new.T.clone(memory_format=torch.contiguous_format)
        X, hit = self.reflect_t(x_prev.T.contiguous(), B, max_bounces=max_bounces, conormal=conormal)
        if inplace:
            x_new.copy_(X.T)
            return x_new, hit
        return X.T.contiguous(), hit

    def reflect_t(self, A: torch.Tensor, B: torch.Tensor, *, max_bounces: int = MAX_BOUNCES,
                  conormal=None) -> tuple[torch.Tensor, torch.Tensor]:
        """`reflect` for column-major states: A, B (d, n) (rows may be strided views).

        B is overwritten (unless autograd records it) and returned with hit (n,).
        conormal may carry `columns(p (d, r)) -> G (d, m, r)`; else conormal(p.T) is used.
        """
        n = B.shape[1]
        hit = torch.zeros(n, dtype=torch.bool, device=B.device)
        idx, near, walls_out = None, None, None
        if self.walls and (conormal is not None or self.obstacles):
            walls_out = fast.out_of_box(self, B)
        if self.obstacles:
            near = fast.near_obstacle(self, A, B, walls_out)
            idx = near.nonzero().squeeze(1)
            if idx.numel():
                if fast.balls_only(self) and not (A.requires_grad or B.requires_grad):
                    xs, hs = fast.bounce_balls(self, A.index_select(1, idx), B.index_select(1, idx), max_bounces,
                                               conormal)
                    xs = xs.T
                else:
                    xs, hs = general.bounce(self, A.index_select(1, idx).T.contiguous(),
                                            B.index_select(1, idx).T.contiguous(), max_bounces, conormal)
        if self.walls:
            if conormal is None:
                B = fast.fold_walls(self, B)
            else:
                out = walls_out if near is None else walls_out & ~near
                jdx = out.nonzero().squeeze(1)
                if jdx.numel():
                    res = fast.fold_walls_oblique(self, A.index_select(1, jdx), B.index_select(1, jdx), conormal)
                    B = B.index_copy(1, jdx, res) if B.requires_grad else B.index_copy_(1, jdx, res)
        if idx is not None and idx.numel():
            B = B.index_copy(1, idx, xs.T) if (B.requires_grad or xs.requires_grad) else B.index_copy_(1, idx, xs.T)
            hit[idx] = hs
        if self.periodic:
            if B.requires_grad:
                B = self.wrap(B.T).T
            else:
                self._wrap_t(B)
        return B, hit

    # ---- surfaces ----------------------------------------------------------------
    def surfaces(self) -> list[Surface]:
        out: list[Surface] = []
        for j in self.walls:
            for side, v in ((-1, self.lower[j]), (1, self.upper[j])):
                out.append(Surface("face", f"{self.names[j]} = {v:g}", (j,), dim=j, value=float(v), side=side))
        for k, ob in enumerate(self.obstacles):
            names = ", ".join(self.names[j] for j in ob.dims)
            if isinstance(ob, Ball):
                out.append(Surface("ball", f"obstacle {k}: ball in ({names}), radius {ob.radius:g}",
                                   tuple(ob.dims), obstacle=k, center=tuple(ob.center), radius=float(ob.radius)))
            else:
                for i, j in enumerate(ob.dims):
                    for side, v in ((-1, ob.lower[i]), (1, ob.upper[i])):
                        out.append(Surface("box_face", f"obstacle {k}: box face {self.names[j]} = {v:g}",
                                           tuple(ob.dims), obstacle=k, dim=j, value=float(v), side=side,
                                           lower=tuple(ob.lower), upper=tuple(ob.upper)))
        return out


def _wrap_column(col: torch.Tensor, lo: float, hi: float, p: float) -> None:
    """One periodic coordinate (a 1-D view) into [lo, hi), in place."""
    mn, mx = torch.aminmax(col)
    if mn >= lo and mx < hi:
        return
    if mn >= lo - p and mx < hi + p:  # the usual case: less than a period outside
        col.copy_(torch.where(col < lo, col + p, torch.where(col >= hi, col - p, col)))
    else:
        col.copy_(torch.remainder(col - lo, p).add_(lo))
    col.copy_(torch.where(col >= hi, col - p, col))  # float rounding
    col.copy_(torch.where(col < lo, torch.full_like(col, lo), col))

