"""The domain minus the obstacles: membership, wrapping, mirror reflection, surfaces.

    geo = Geometry.from_problem(problem)
    geo.contains(x)            # (B,) inside the box (closed) and outside every obstacle (open)
    geo.wrap(x)                # periodic coordinates into [lower, upper)
    geo.reflect(x_prev, x_new) # (x, hit): the step mirrored back across every surface it crossed
    geo.surfaces()             # box faces and obstacle surfaces, for `check` and `report`

Reflection is the discretisation of the zero-flux boundary condition (method.md,
"Boundaries and obstacles"): the segment x_prev -> x_new is followed to its
first crossing with a surface, the rest of the step is mirrored across the
tangent plane there, and this repeats (bounded) until the step stays in the
free set. A step that cannot be resolved falls back to x_prev, so a particle
never ends outside the box or inside an obstacle. `x_prev` must be free.
Periodic coordinates have no faces; the step is taken unwrapped and wrapped
at the end (obstacles over a periodic coordinate use its nearest image).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from .problem import BallObstacle, Obstacle, Problem

MAX_BOUNCES = 16
# conormal reflections at a corner can cycle; after this many the step falls back to x_prev
OBLIQUE_BOUNCES = 4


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
    def _t(self, name: str, values, like: torch.Tensor) -> torch.Tensor:
        key = (name, like.dtype, like.device)
        if key not in self._cache:
            self._cache[key] = torch.as_tensor(np.asarray(values, dtype=float), dtype=like.dtype,
                                               device=like.device)
        return self._cache[key]

    def _image_shift(self, ob_dims: tuple[int, ...], ref: torch.Tensor, center: np.ndarray) -> torch.Tensor | None:
        """Shift (B, k) taking the obstacle to its periodic image nearest `ref` (B, k); None if none."""
        per = [k for k, j in enumerate(ob_dims) if j in self.periodic]
        if not per:
            return None
        shift = torch.zeros_like(ref)
        for k in per:
            p = float(self.period[ob_dims[k]])
            shift[:, k] = p * torch.round((ref[:, k] - float(center[k])) / p)
        return shift

    # ---- membership --------------------------------------------------------------
    def in_box(self, x: torch.Tensor) -> torch.Tensor:
        ok = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        if self.walls:
            w = list(self.walls)
            xs = x[:, w]
            ok = ((xs >= self._t("lo_w", self.lower[w], x)) & (xs <= self._t("hi_w", self.upper[w], x))).all(1)
        return ok

    def in_obstacle(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) True inside some (open) obstacle."""
        inside = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        for k, ob in enumerate(self.obstacles):
            xs = x[:, list(ob.dims)]
            if isinstance(ob, BallObstacle):
                c = np.asarray(ob.center, dtype=float)
                rel = xs - self._t(f"c{k}", c, x)
                shift = self._image_shift(ob.dims, xs, c)
                if shift is not None:
                    rel = rel - shift
                inside |= (rel * rel).sum(1) < ob.radius ** 2
            else:
                lo, hi = np.asarray(ob.lower, dtype=float), np.asarray(ob.upper, dtype=float)
                shift = self._image_shift(ob.dims, xs, (lo + hi) / 2)
                if shift is not None:
                    xs = xs - shift
                inside |= ((xs > self._t(f"lo{k}", lo, x)) & (xs < self._t(f"hi{k}", hi, x))).all(1)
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
            col = y[:, j]
            mn, mx = torch.aminmax(col)
            if mn >= lo and mx < hi:
                continue
            if mn >= lo - p and mx < hi + p:  # the usual case: less than a period outside
                col.copy_(torch.where(col < lo, col + p, torch.where(col >= hi, col - p, col)))
            else:
                col.copy_(torch.remainder(col - lo, p).add_(lo))
            col.copy_(torch.where(col >= hi, col - p, col))  # float rounding
            col.copy_(torch.where(col < lo, torch.full_like(col, lo), col))
        return y

    # ---- reflection --------------------------------------------------------------
    def _near_obstacle(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """(B,) steps that may meet an obstacle, straight or after mirroring at faces.

        Every point of the (mirrored) path lies within |b - a| of a, so a path that
        meets an obstacle has a within |b - a| of it: a cheap superset.
        """
        near = torch.zeros(a.shape[0], dtype=torch.bool, device=a.device)
        step = (b - a).norm(dim=1)
        for k, ob in enumerate(self.obstacles):
            As = a[:, list(ob.dims)]
            if isinstance(ob, BallObstacle):
                c = np.asarray(ob.center, dtype=float)
                rel = As - self._t(f"c{k}", c, a)
                shift = self._image_shift(ob.dims, As, c)
                if shift is not None:
                    rel = rel - shift
                near |= rel.norm(dim=1) < ob.radius + step
            else:
                lo, hi = np.asarray(ob.lower, dtype=float), np.asarray(ob.upper, dtype=float)
                shift = self._image_shift(ob.dims, As, (lo + hi) / 2)
                if shift is not None:
                    As = As - shift
                s = step.unsqueeze(1)
                near |= ((As > self._t(f"lo{k}", lo, a) - s) & (As < self._t(f"hi{k}", hi, a) + s)).all(1)
        return near

    def _fold_walls(self, x: torch.Tensor) -> None:
        """Mirror every wall coordinate back into [lower, upper], in place.

        Faces of different coordinates commute, so this is the exact result of the
        bounces at box faces. One mirror is 2 clamp(x, lo, hi) - x (exactly x inside);
        a step that overshoots by more than the box width needs another pass.
        """
        w = list(self.walls)
        contiguous = w == list(range(w[0], w[-1] + 1))
        cols = slice(w[0], w[-1] + 1) if contiguous else w
        xs = x[:, cols]
        lo, hi = self._t("lo_w", self.lower[w], x), self._t("hi_w", self.upper[w], x)
        for _ in range(MAX_BOUNCES):
            xs = torch.clamp(xs, lo, hi).mul_(2).sub_(xs)
            mn, mx = torch.aminmax(xs, dim=0)
            if bool(((mn >= lo) & (mx <= hi)).all()):
                break
        else:  # only a step longer than MAX_BOUNCES box widths gets here
            xs = torch.clamp(xs, lo, hi)
        x[:, cols] = xs

    def _first_crossing(self, a: torch.Tensor, b: torch.Tensor):
        """Segment parameters s in (0, 1] of the first crossing with each surface family.

        Returns (S, extra): S (B, n_surfaces) with +inf where no crossing; extra holds
        per-obstacle data the mirror step needs (image shift, entry face).
        """
        inf = torch.full((a.shape[0],), math.inf, dtype=a.dtype, device=a.device)
        delta = b - a
        cols, extra = [], []
        for j in self.walls:
            lo, hi = float(self.lower[j]), float(self.upper[j])
            dj = delta[:, j]
            s_lo = torch.where(b[:, j] < lo, (lo - a[:, j]) / dj, inf)
            s_hi = torch.where(b[:, j] > hi, (hi - a[:, j]) / dj, inf)
            cols += [s_lo.clamp_min(0.0), s_hi.clamp_min(0.0)]  # a on the face: s = 0, still crossing
        for k, ob in enumerate(self.obstacles):
            dims = list(ob.dims)
            As, Ds = a[:, dims], delta[:, dims]
            if isinstance(ob, BallObstacle):
                c = np.asarray(ob.center, dtype=float)
                shift = self._image_shift(ob.dims, As, c)
                f = As - self._t(f"c{k}", c, a) - (0 if shift is None else shift)
                qa = (Ds * Ds).sum(1)
                qb = 2 * (f * Ds).sum(1)
                qc = (f * f).sum(1) - ob.radius ** 2
                disc = qb * qb - 4 * qa * qc
                # entering root in the stable form 2 qc / (-qb + sqrt(disc)); needs qb < 0, qc > 0
                ok = (qb < 0) & (qc > 0) & (disc >= 0)
                s = 2 * qc / (-qb + disc.clamp_min(0).sqrt())
                cols.append(torch.where(ok & (s <= 1), s, inf))
                extra.append(shift)
            else:
                lo, hi = np.asarray(ob.lower, dtype=float), np.asarray(ob.upper, dtype=float)
                shift = self._image_shift(ob.dims, As, (lo + hi) / 2)
                if shift is not None:
                    As = As - shift
                t1 = (self._t(f"lo{k}", lo, a) - As) / Ds  # Ds = 0 gives +-inf or NaN: no entry
                t2 = (self._t(f"hi{k}", hi, a) - As) / Ds
                near, far = torch.minimum(t1, t2), torch.maximum(t1, t2)
                t_in, face = near.max(1)
                t_out = far.min(1).values
                # open box: entering needs t_in < t_out; a outside means t_in > 0 (NaN compares False)
                ok = (t_in < t_out) & (t_in > 0) & (t_in <= 1)
                cols.append(torch.where(ok, t_in, inf))
                extra.append((shift, face))
        return torch.stack(cols, 1), extra

    def reflect(self, x_prev: torch.Tensor, x_new: torch.Tensor, *, inplace: bool = False,
                max_bounces: int = MAX_BOUNCES, conormal=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mirror the steps x_prev -> x_new back across each surface they cross; wrap.

        Returns (x, hit): x free (B, d); hit (B,) True where the step entered an obstacle.
        With inplace=True x_new is overwritten and returned. Steps that come near an
        obstacle follow the segment surface by surface; the others only meet box
        faces and are folded back in closed form. conormal(p) -> G(p) (B, d, m)
        reflects along G G^T n instead of n (see `_mirror`); then every crossing
        follows the segment.
        """
        x = x_new if inplace else x_new.clone()
        hit = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        idx = None
        near = None
        if self.obstacles:
            near = self._near_obstacle(x_prev, x)
            idx = near.nonzero().squeeze(1)
            if idx.numel():
                xs, hs = self._bounce(x_prev[idx], x[idx], max_bounces, conormal)
        if self.walls:
            if conormal is None:
                self._fold_walls(x)
            else:
                out = ~self.in_box(x)
                if near is not None:
                    out &= ~near
                jdx = out.nonzero().squeeze(1)
                if jdx.numel():
                    x[jdx] = self._fold_walls_oblique(x_prev[jdx], x[jdx], conormal)
        if idx is not None and idx.numel():
            x[idx] = xs
            hit[idx] = hs
        return self.wrap(x, inplace=True), hit

    def _fold_walls_oblique(self, a0: torch.Tensor, b0: torch.Tensor, conormal) -> torch.Tensor:
        """Follow steps that only meet box faces, reflecting along the conormal at each crossing.

        A walls-only, vectorised `_bounce`: first crossing over all faces, the
        conormal G(p) G(p)^T n at the crossing point p, repeat while outside; only
        the rows still crossing are carried to the next pass.
        """
        wl = list(self.walls)
        cols = slice(wl[0], wl[-1] + 1) if wl == list(range(wl[0], wl[-1] + 1)) else wl
        w = torch.as_tensor(wl, device=b0.device)
        lo, hi = self._t("lo_w", self.lower[wl], b0), self._t("hi_w", self.upper[wl], b0)
        out = b0.clone()
        bad = torch.zeros(b0.shape[0], dtype=torch.bool, device=b0.device)
        rows = torch.arange(b0.shape[0], device=b0.device)
        a, b, step = a0, b0, (b0 - a0).norm(dim=1)
        for _ in range(OBLIQUE_BOUNCES):
            aw, bw = a[:, cols], b[:, cols]
            dw = bw - aw
            s_lo = torch.where(bw < lo, ((lo - aw) / dw).clamp_min(0.0), math.inf)
            s_hi = torch.where(bw > hi, ((hi - aw) / dw).clamp_min(0.0), math.inf)
            s_lo_min, j_lo = s_lo.min(1)
            s_hi_min, j_hi = s_hi.min(1)
            upper = s_hi_min < s_lo_min
            s = torch.where(upper, s_hi_min, s_lo_min)
            crossed = torch.isfinite(s)
            out[rows[~crossed]] = b[~crossed]
            if not bool(crossed.any()):
                rows = rows[:0]
                break
            rows, s, upper, a, b, step = rows[crossed], s[crossed], upper[crossed], a[crossed], b[crossed], step[crossed]
            k = torch.where(upper, j_hi[crossed], j_lo[crossed])
            p = a + s.unsqueeze(1) * (b - a)
            col, r = w[k], torch.arange(rows.numel(), device=b0.device)
            p[r, col] = torch.where(upper, hi[k], lo[k])
            n = torch.zeros_like(p)
            n[r, col] = torch.where(upper, -1.0, 1.0).to(p.dtype)
            a, b = p, _mirror(p, b, n, conormal)
            # oblique reflections at a corner can ping-pong with a growing remainder: give up
            grow = (b - p).norm(dim=1) > 2 * step
            if bool(grow.any()):
                bad[rows[grow]] = True
                keep = ~grow
                rows, a, b, step = rows[keep], a[keep], b[keep], step[keep]
        bad[rows] = True  # still crossing after OBLIQUE_BOUNCES
        bad |= ~self.contains(out)  # oblique steps can reach an obstacle: then fall back
        out[bad] = a0[bad]
        return out

    def _bounce(self, a0: torch.Tensor, b0: torch.Tensor, max_bounces: int, conormal=None):
        """Follow the segments a0 -> b0 surface by surface (the rows are few: near a surface)."""
        a, b = a0.clone(), b0.clone()
        hit = torch.zeros(a.shape[0], dtype=torch.bool, device=a.device)
        active = torch.arange(a.shape[0], device=a.device)
        n_walls = 2 * len(self.walls)
        for _ in range(max_bounces):
            S, extra = self._first_crossing(a[active], b[active])
            s, which = S.min(1)
            crossed = torch.isfinite(s)
            if not crossed.any():
                active = active[:0]
                break
            active, s, which = active[crossed], s[crossed], which[crossed]
            extra = [_take(e, crossed) for e in extra]
            aa, bb = a[active], b[active]
            p = aa + s.unsqueeze(1) * (bb - aa)
            for q in torch.unique(which).tolist():
                m = which == q
                pm, bm = p[m], bb[m]
                n = torch.zeros_like(pm)  # unit normal at the crossing, into the free set
                if q < n_walls:  # a face of the domain box
                    j = self.walls[q // 2]
                    v = float(self.lower[j] if q % 2 == 0 else self.upper[j])
                    pm[:, j] = v
                    n[:, j] = 1.0 if q % 2 == 0 else -1.0
                else:
                    k = q - n_walls
                    ob, e = self.obstacles[k], extra[k]
                    dims = list(ob.dims)
                    if isinstance(ob, BallObstacle):
                        c = self._t(f"c{k}", np.asarray(ob.center, dtype=float), pm)
                        if e is not None:
                            c = c + e[m]
                        r = pm[:, dims] - c
                        n[:, dims] = r / r.norm(dim=1, keepdim=True)
                    else:
                        shift, face = e
                        face = face[m]
                        lo = self._t(f"lo{k}", np.asarray(ob.lower, dtype=float), pm)
                        hi = self._t(f"hi{k}", np.asarray(ob.upper, dtype=float), pm)
                        up = (bm - aa[m])[:, dims].gather(1, face.unsqueeze(1)).squeeze(1) > 0
                        v = torch.where(up, lo[face], hi[face])  # moving up, it entered through lo
                        if shift is not None:
                            v = v + shift[m].gather(1, face.unsqueeze(1)).squeeze(1)
                        col = torch.as_tensor(dims, device=pm.device)[face]
                        rows = torch.arange(pm.shape[0], device=pm.device)
                        pm[rows, col] = v
                        n[rows, col] = torch.where(up, -1.0, 1.0).to(n.dtype)
                    hit[active[m]] = True
                p[m], bb[m] = pm, _mirror(pm, bm, n, conormal)
            a[active], b[active] = p, bb
        bad = ~self.contains(b)
        if active.numel():
            bad[active] = True  # unresolved after max_bounces
        b[bad] = a0[bad]
        return b, hit

    # ---- surfaces ----------------------------------------------------------------
    def surfaces(self) -> list[Surface]:
        out: list[Surface] = []
        for j in self.walls:
            for side, v in ((-1, self.lower[j]), (1, self.upper[j])):
                out.append(Surface("face", f"{self.names[j]} = {v:g}", (j,), dim=j, value=float(v), side=side))
        for k, ob in enumerate(self.obstacles):
            names = ", ".join(self.names[j] for j in ob.dims)
            if isinstance(ob, BallObstacle):
                out.append(Surface("ball", f"obstacle {k}: ball in ({names}), radius {ob.radius:g}",
                                   tuple(ob.dims), obstacle=k, center=tuple(ob.center), radius=float(ob.radius)))
            else:
                for i, j in enumerate(ob.dims):
                    for side, v in ((-1, ob.lower[i]), (1, ob.upper[i])):
                        out.append(Surface("box_face", f"obstacle {k}: box face {self.names[j]} = {v:g}",
                                           tuple(ob.dims), obstacle=k, dim=j, value=float(v), side=side,
                                           lower=tuple(ob.lower), upper=tuple(ob.upper)))
        return out


def _mirror(p: torch.Tensor, b: torch.Tensor, n: torch.Tensor, conormal=None) -> torch.Tensor:
    """Reflect b across the tangent plane at p (normal n, unit, into the free set).

    With conormal(p) -> G(p) (B, d, m) the reflection is along gamma = G G^T n
    instead of n: b - 2 ((b - p) . n) gamma / (gamma . n). It mirrors the normal
    component exactly like the plain mirror, and it maps the noise covariance
    G G^T to itself, so a law that is stationary for the noise stays stationary at
    the boundary (the plain mirror does this only for isotropic noise). Where
    gamma . n vanishes (a characteristic boundary point) the plain mirror is used.
    """
    over = ((b - p) * n).sum(1, keepdim=True)  # <= 0: how far b went past the surface
    if conormal is None:
        return b - 2 * over * n
    G = conormal(p)
    gam = (G @ (G.transpose(1, 2) @ n.unsqueeze(-1))).squeeze(-1)
    den = (gam * n).sum(1, keepdim=True)
    ok = den > 1e-9
    direction = torch.where(ok, gam / torch.where(ok, den, torch.ones_like(den)), n)
    return b - 2 * over * direction


def _take(e, mask):
    if e is None:
        return None
    if isinstance(e, tuple):
        return tuple(_take(t, mask) for t in e)
    return e[mask]
