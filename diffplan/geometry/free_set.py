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
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..problem.model import BallObstacle, Obstacle, Problem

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
            _wrap_column(y[:, j], lo, hi, p)
        return y

    # ---- reflection --------------------------------------------------------------
    # The step is handled column-major: states (d, n), one contiguous row per
    # coordinate, so that the full-size tests are contiguous kernels and the few
    # rows that need work are gathered once (index_select along dim 1).
    def _wall_rows(self, X: torch.Tensor) -> torch.Tensor:
        """The wall coordinates of X (d, n): a view (nw, n) when they are contiguous."""
        w = self.walls
        if w == tuple(range(w[0], w[-1] + 1)):
            return X[w[0]:w[-1] + 1]
        return X[list(w)]

    def _wall_bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w = list(self.walls)
        return (self._t("lo_wc", self.lower[w].reshape(-1, 1), like),
                self._t("hi_wc", self.upper[w].reshape(-1, 1), like))

    def _out_of_box_t(self, X: torch.Tensor) -> torch.Tensor:
        """(n,) True where a wall coordinate of X (d, n) may be outside [lower, upper].

        A superset (|x - mid| > half (1 - 1e-5), row by row with scalar bounds, NaN
        included): the rows it adds are inside, and the exact passes leave them as they are.
        """
        m = None
        for j in self.walls:
            mid = 0.5 * (float(self.lower[j]) + float(self.upper[j]))
            half = 0.5 * (float(self.upper[j]) - float(self.lower[j]))
            u = (X[j] - mid).abs_()
            o = ~(u <= half * (1 - 1e-5))
            m = o if m is None else m.logical_or_(o)
        return m

    def _wrap_t(self, X: torch.Tensor) -> None:
        """Periodic rows of X (d, n) into [lower, upper), in place."""
        for j in self.periodic:
            lo, hi, p = float(self.lower[j]), float(self.upper[j]), float(self.period[j])
            _wrap_column(X[j], lo, hi, p)

    def _near_obstacle_t(self, A: torch.Tensor, B: torch.Tensor, walls_out: torch.Tensor | None) -> torch.Tensor:
        """(n,) steps A -> B ((d, n) each) that may meet an obstacle.

        A straight step meets a ball only if the segment comes within its radius:
        for balls over non-periodic coordinates this is tested exactly (with a
        margin). A step that also crosses a box face (walls_out) is mirrored there,
        and every point of the mirrored path lies within |B - A| of A: for those
        rows, and for box obstacles and periodic images, the cheap superset
        |A - obstacle| < |B - A| is used.
        """
        n = A.shape[1]
        near = torch.zeros(n, dtype=torch.bool, device=A.device)
        cache: dict = {}

        def delta(j):  # row j of B - A
            if j not in cache:
                cache[j] = B[j] - A[j]
            return cache[j]

        def step():  # |B - A| (n,), from rows (a norm over dim 0 is slow)
            if "step" not in cache:
                s2 = torch.zeros(n, dtype=A.dtype, device=A.device)
                for j in range(self.d):
                    s2.addcmul_(delta(j), delta(j))
                cache["step"] = s2.sqrt_()
            return cache["step"]

        for k, ob in enumerate(self.obstacles):
            dims = list(ob.dims)
            periodic = any(j in self.periodic for j in dims)
            if isinstance(ob, BallObstacle) and not periodic:
                # closest point of the segment to the centre: t = clamp(-(f . D) / |D|^2, 0, 1)
                f = [A[j] - float(c) for j, c in zip(dims, ob.center)]
                if ("qa", tuple(dims)) not in cache:
                    qa = torch.zeros(n, dtype=A.dtype, device=A.device)
                    for j in dims:
                        qa.addcmul_(delta(j), delta(j))
                    cache[("qa", tuple(dims))] = qa.clamp_min_(1e-30)
                qa = cache[("qa", tuple(dims))]
                qb = torch.zeros(n, dtype=A.dtype, device=A.device)
                for fj, j in zip(f, dims):
                    qb.addcmul_(fj, delta(j))
                t = qb.div_(qa).neg_().clamp_(0.0, 1.0)
                dist2 = torch.zeros(n, dtype=A.dtype, device=A.device)
                f2 = torch.zeros(n, dtype=A.dtype, device=A.device) if walls_out is not None else None
                for fj, j in zip(f, dims):
                    if f2 is not None:
                        f2.addcmul_(fj, fj)
                    e = fj.addcmul_(t, delta(j))
                    dist2.addcmul_(e, e)
                r = ob.radius * (1 + 1e-4) + 1e-6  # rounding margin: a superset
                near |= dist2 < r * r
                if walls_out is not None:
                    near |= walls_out & (f2.sqrt_() < ob.radius + step())
                continue
            As = A[dims]
            Ar = As.T
            st = step()
            if isinstance(ob, BallObstacle):
                cn = np.asarray(ob.center, dtype=float)
                rel = Ar - self._t(f"c{k}", cn, A)
                shift = self._image_shift(ob.dims, Ar, cn)
                if shift is not None:
                    rel = rel - shift
                near |= (rel * rel).sum(1).sqrt_() < ob.radius + st
            else:
                lo, hi = np.asarray(ob.lower, dtype=float), np.asarray(ob.upper, dtype=float)
                shift = self._image_shift(ob.dims, Ar, (lo + hi) / 2)
                if shift is not None:
                    Ar = Ar - shift
                s = st.unsqueeze(1)
                near |= ((Ar > self._t(f"lo{k}", lo, A) - s) & (Ar < self._t(f"hi{k}", hi, A) + s)).all(1)
        return near

    def _fold_walls_t(self, X: torch.Tensor) -> torch.Tensor:
        """Mirror every wall coordinate of X (d, n) back into [lower, upper]; returns X.

        Faces of different coordinates commute, so this is the exact result of the
        bounces at box faces, row by row (scalar bounds). One mirror is
        2 clamp(x, lo, hi) - x = lerp(x, clamp(x), 2) (exactly x inside); a step that
        overshoots by more than the box width needs another pass. In place unless
        autograd records X (then a new tensor).
        """
        grad = X.requires_grad
        rows = list(X.unbind(0)) if grad else None  # out of place for autograd
        for j in self.walls:
            lo, hi = float(self.lower[j]), float(self.upper[j])
            x = X[j]
            for _ in range(MAX_BOUNCES):
                c = torch.clamp(x, lo, hi)
                if grad:
                    x = torch.lerp(x, c, 2.0)
                else:
                    torch.lerp(x, c, 2.0, out=x)
                mn, mx = torch.aminmax(x)
                if mn >= lo and mx <= hi:
                    break
            else:  # only a step longer than MAX_BOUNCES box widths gets here
                x = torch.clamp(x, lo, hi)
            if grad:
                rows[j] = x
            elif x.data_ptr() != X[j].data_ptr():
                X[j] = x
        return torch.stack(rows) if grad else X

    def reflect(self, x_prev: torch.Tensor, x_new: torch.Tensor, *, inplace: bool = False,
                max_bounces: int = MAX_BOUNCES, conormal=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mirror the steps x_prev -> x_new back across each surface they cross; wrap.

        Returns (x, hit): x free (B, d); hit (B,) True where the step entered an obstacle.
        With inplace=True x_new is overwritten and returned. Steps that come near an
        obstacle follow the segment surface by surface; the others only meet box
        faces and are folded back in closed form. conormal(p) -> G(p) (B, d, m)
        reflects along G G^T n instead of n (see `_mirror`); the steps that cross a
        box face then follow the segment face by face (vectorised, `_fold_walls_oblique_t`).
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
            walls_out = self._out_of_box_t(B)
        if self.obstacles:
            near = self._near_obstacle_t(A, B, walls_out)
            idx = near.nonzero().squeeze(1)
            if idx.numel():
                if self._balls_only and not (A.requires_grad or B.requires_grad):
                    xs, hs = self._bounce_t(A.index_select(1, idx), B.index_select(1, idx), max_bounces, conormal)
                    xs = xs.T
                else:
                    xs, hs = self._bounce(A.index_select(1, idx).T.contiguous(),
                                          B.index_select(1, idx).T.contiguous(), max_bounces, conormal)
        if self.walls:
            if conormal is None:
                B = self._fold_walls_t(B)
            else:
                out = walls_out if near is None else walls_out & ~near
                jdx = out.nonzero().squeeze(1)
                if jdx.numel():
                    res = self._fold_walls_oblique_t(A.index_select(1, jdx), B.index_select(1, jdx), conormal)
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

    def _fold_walls_oblique_t(self, A0: torch.Tensor, B0: torch.Tensor, conormal) -> torch.Tensor:
        """Follow steps A0 -> B0 ((d, r), the rows that cross a box face and meet no
        obstacle), reflecting along the conormal G(p) G(p)^T n at each crossing p.

        Box faces have constant normals n = -+e_k, so gamma / (gamma . n) is column k
        of M = G G^T divided by M_kk: the step becomes b - 2 (b_k - v) M[:, k] / M_kk
        (and exactly 2 v - b_k in coordinate k). All rows go through each pass
        together; only the rows still crossing are carried to the next one. A row
        still crossing after OBLIQUE_BOUNCES passes, one whose remainder grows
        (corner ping-pong), or one that lands in an obstacle falls back to A0.
        """
        d, r0 = B0.shape
        wl = list(self.walls)
        lo, hi = self._wall_bounds(B0)
        kw0 = self._cache.get(("k_wall", B0.device))
        if kw0 is None:
            kw0 = self._cache[("k_wall", B0.device)] = torch.as_tensor(wl, device=B0.device)
        w_first = wl[0] if tuple(wl) == tuple(range(wl[0], wl[-1] + 1)) else None
        out = B0.clone()
        bad = torch.zeros(r0, dtype=torch.bool, device=B0.device)
        rows = torch.arange(r0, device=B0.device)
        a, b = A0, B0
        D = B0 - A0
        step2 = (D * D).sum(0).mul_(4.0)  # (2 |B0 - A0|)^2
        for _ in range(OBLIQUE_BOUNCES):
            # first crossing: a segment leaves a coordinate's [lo, hi] through one face at most
            aw, bw = self._wall_rows(a), self._wall_rows(b)
            below, above = bw < lo, bw > hi
            vw = torch.where(below, lo, hi)
            sw = torch.where(below | above, ((vw - aw) / (bw - aw)).clamp_min_(0.0), math.inf)  # a on the face: 0
            s, kw = sw.min(0)
            crossed = s < math.inf
            sel = _retire_uncrossed(out, rows, crossed, b)
            if sel is not None:
                if sel.numel() == 0:
                    rows = rows[:0]
                    break
                rows, s, kw, step2 = rows[sel], s[sel], kw[sel], step2[sel]
                a, b, vw = a.index_select(1, sel), b.index_select(1, sel), vw.index_select(1, sel)
            kw = kw.unsqueeze(0)  # (1, r): which wall
            v = vw.gather(0, kw)  # (1, r): its face value
            k = kw + w_first if w_first is not None else kw0[kw]  # (1, r): its coordinate
            p = torch.addcmul(a, s.unsqueeze(0), b - a)
            p.scatter_(0, k, v)
            G = _conormal_t(conormal, p)  # (d, m, r)
            Gk = G.gather(0, k.unsqueeze(1).expand(1, G.shape[1], -1))  # (1, m, r): row k of G
            gam = (G * Gk).sum(1)  # (d, r): M[:, k]
            den = (Gk * Gk).sum(1)  # (1, r): M_kk
            bk = b.gather(0, k)
            ok = den > 1e-9  # else a characteristic point: the plain mirror
            f = torch.where(ok, (bk - v).mul_(2).div_(torch.where(ok, den, 1.0)), 0.0)
            bn = torch.addcmul(b, f, gam, value=-1.0)
            bn.scatter_(0, k, torch.lerp(bk, v, 2.0))  # exactly the mirror 2 v - b_k
            R = bn - p
            grow = (R * R).sum(0) > step2
            a, b = p, bn
            if bool(grow.any()):  # oblique reflections at a corner can ping-pong with a growing remainder
                bad[rows[grow]] = True
                keep = (~grow).nonzero().squeeze(1)
                rows, step2 = rows[keep], step2[keep]
                a, b = a.index_select(1, keep), b.index_select(1, keep)
        if rows.numel():  # after OBLIQUE_BOUNCES passes: kept only where it ended in the free set
            out.index_copy_(1, rows, b)
        ow = self._wall_rows(out)
        bad |= ~((ow >= lo) & (ow <= hi)).all(0)  # NaN fails too
        if self.obstacles:
            bad |= self.in_obstacle(out.T)
        if bool(bad.any()):
            bi = bad.nonzero().squeeze(1)
            out.index_copy_(1, bi, A0.index_select(1, bi))
        return out

    @property
    def _balls_only(self) -> bool:
        """Every obstacle a ball over non-periodic coordinates (the vectorised `_bounce_t`)."""
        return all(isinstance(ob, BallObstacle) and not any(j in self.periodic for j in ob.dims)
                   for ob in self.obstacles)

    def _bounce_t(self, A0: torch.Tensor, B0: torch.Tensor, max_bounces: int, conormal=None):
        """`_bounce` for column-major rows A0, B0 (d, r) when every obstacle is a ball over
        non-periodic coordinates: first crossing over the box faces and the spheres, the
        mirror (or conormal reflection) across the tangent plane there, repeated; the
        rows still crossing are carried to the next pass. Returns (x (d, r), hit (r,))."""
        d, r0 = B0.shape
        dev, dt = B0.device, B0.dtype
        out = B0.clone()
        hit = torch.zeros(r0, dtype=torch.bool, device=dev)
        rows = torch.arange(r0, device=dev)
        a, b = A0, B0
        nw = len(self.walls)
        if nw:
            wl = list(self.walls)
            lo, hi = self._wall_bounds(B0)
            kw0 = self._cache.get(("k_wall", dev))
            if kw0 is None:
                kw0 = self._cache[("k_wall", dev)] = torch.as_tensor(wl, device=dev)
        balls = [(list(ob.dims), [float(c) for c in ob.center], float(ob.radius)) for ob in self.obstacles]
        for _ in range(max_bounces):
            cand = []
            if nw:
                aw, bw = self._wall_rows(a), self._wall_rows(b)
                below, above = bw < lo, bw > hi
                vw = torch.where(below, lo, hi)
                sw = torch.where(below | above, ((vw - aw) / (bw - aw)).clamp_min_(0.0), math.inf)
                s_w, kw = sw.min(0)
                cand.append(s_w)
            for dims, c, rad in balls:
                f = [a[j] - cj for j, cj in zip(dims, c)]
                D = [b[j] - a[j] for j in dims]
                qa = sum(Dj * Dj for Dj in D)
                qb = 2 * sum(fj * Dj for fj, Dj in zip(f, D))
                qc = sum(fj * fj for fj in f) - rad * rad
                disc = qb * qb - 4 * qa * qc
                # entering root in the stable form 2 qc / (-qb + sqrt(disc)); needs qb < 0, qc > 0
                s = 2 * qc / (disc.clamp_min(0).sqrt() - qb)
                ok = (qb < 0) & (qc > 0) & (disc >= 0) & (s <= 1)
                cand.append(torch.where(ok, s, math.inf))
            s, which = torch.stack(cand).min(0)
            crossed = s < math.inf
            sel = _retire_uncrossed(out, rows, crossed, b)
            if sel is not None:
                if sel.numel() == 0:
                    rows = rows[:0]
                    break
                rows, s, which = rows[sel], s[sel], which[sel]
                a, b = a.index_select(1, sel), b.index_select(1, sel)
                if nw:
                    kw, vw = kw[sel], vw.index_select(1, sel)
            p = torch.addcmul(a, s.unsqueeze(0), b - a)
            n = torch.zeros_like(p)  # unit normal at the crossing, into the free set
            q0 = 0
            if nw:
                is_w = which == 0
                k = kw0[kw].unsqueeze(0)
                v = vw.gather(0, kw.unsqueeze(0))
                pk = p.gather(0, k)
                p.scatter_(0, k, torch.where(is_w.unsqueeze(0), v, pk))
                sign = torch.where(v == lo[kw].T, 1.0, -1.0).to(dt)  # lower face: +e_k
                n.scatter_(0, k, torch.where(is_w.unsqueeze(0), sign, 0.0))
                q0 = 1
            for q, (dims, c, rad) in enumerate(balls, start=q0):
                is_b = which == q
                rel = [p[j] - cj for j, cj in zip(dims, c)]
                norm = sum(x * x for x in rel).sqrt_().clamp_min_(1e-30)
                for j, x in zip(dims, rel):
                    n[j] = torch.where(is_b, x / norm, n[j])
                hit[rows[is_b]] = True
            over = ((b - p) * n).sum(0, keepdim=True)  # <= 0: how far b went past the surface
            if conormal is None:
                direction = n
            else:
                G = _conormal_t(conormal, p)  # (d, m, r)
                gam = (G * (G * n.unsqueeze(1)).sum(0, keepdim=True)).sum(1)  # G G^T n
                den = (gam * n).sum(0, keepdim=True)
                ok = den > 1e-9
                direction = torch.where(ok, gam / torch.where(ok, den, 1.0), n)
            a, b = p, torch.addcmul(b, over, direction, value=-2.0)
        if rows.numel():  # unresolved after max_bounces: fall back
            out.index_copy_(1, rows, A0.index_select(1, rows))
        bad = ~self.contains(out.T)
        if bool(bad.any()):
            bi = bad.nonzero().squeeze(1)
            out.index_copy_(1, bi, A0.index_select(1, bi))
        return out, hit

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
                ok = (qb < 0) & (qc > 0) & (disc > 0)
                one = torch.ones_like(disc)  # where-guards keep the gradients of unused branches finite
                den = -qb + torch.where(ok, disc, one).sqrt()
                s = 2 * qc / torch.where(ok, den, one)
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


def _retire_uncrossed(out: torch.Tensor, rows: torch.Tensor, crossed: torch.Tensor,
                      b: torch.Tensor) -> torch.Tensor | None:
    """Column-major bounce bookkeeping: the rows whose segment crossed nothing are final, so
    their end points b[:, j] go into out; returns the indices (into rows) of those that crossed,
    possibly empty, or None when every row crossed (nothing to drop)."""
    if bool(crossed.all()):
        return None
    done = (~crossed).nonzero().squeeze(1)
    out.index_copy_(1, rows.index_select(0, done), b.index_select(1, done))
    return crossed.nonzero().squeeze(1)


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


def _conormal_t(conormal, p: torch.Tensor) -> torch.Tensor:
    """G at the points p (d, r) as (d, m, r)."""
    cols = getattr(conormal, "columns", None)
    if cols is not None:
        return cols(p)
    return conormal(p.T).permute(1, 2, 0)


def _take(e, mask):
    if e is None:
        return None
    if isinstance(e, tuple):
        return tuple(_take(t, mask) for t in e)
    return e[mask]
