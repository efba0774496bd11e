"""The fast path of `Geometry.reflect_t`: column-major states (d, n), one contiguous row per coordinate.

The full-size tests are contiguous kernels and the few columns that need work
are gathered once (index_select along dim 1): the box faces folded back in
closed form (`fold_walls`), or face by face along the conormal
(`fold_walls_oblique`); the screen for steps that may meet an obstacle
(`near_obstacle`); and, when every obstacle is a ball over non-periodic
coordinates, the vectorised bounce (`bounce_balls`). Everything else goes to
the general path, `reflect.bounce` (docs/theory.md#reflection-at-walls-and-obstacles).
"""
from __future__ import annotations

import math

import torch

from .shapes import Ball

__all__ = [
    "MAX_BOUNCES", "OBLIQUE_BOUNCES", "balls_only", "wall_rows", "wall_bounds", "out_of_box", "near_obstacle",
    "fold_walls", "fold_walls_oblique", "bounce_balls", "conormal_columns",
]

MAX_BOUNCES = 16
# conormal reflections at a corner can cycle; after this many the step falls back to x_prev
OBLIQUE_BOUNCES = 4


def balls_only(geo) -> bool:
    """Every obstacle a ball over non-periodic coordinates (the vectorised `bounce_balls`)."""
    return all(isinstance(ob, Ball) and not any(j in geo.periodic for j in ob.dims) for ob in geo.obstacles)


def wall_rows(geo, X: torch.Tensor) -> torch.Tensor:
    """The wall coordinates of X (d, n): a view (nw, n) when they are contiguous."""
    w = geo.walls
    if w == tuple(range(w[0], w[-1] + 1)):
        return X[w[0]:w[-1] + 1]
    return X[list(w)]


def wall_bounds(geo, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    w = list(geo.walls)
    return (geo.const("lo_wc", geo.lower[w].reshape(-1, 1), like),
            geo.const("hi_wc", geo.upper[w].reshape(-1, 1), like))


def out_of_box(geo, X: torch.Tensor) -> torch.Tensor:
    """(n,) True where a wall coordinate of X (d, n) may be outside [lower, upper].

    A superset (|x - mid| > half (1 - 1e-5), row by row with scalar bounds, NaN
    included): the rows it adds are inside, and the exact passes leave them as they are.
    """
    m = None
    for j in geo.walls:
        mid = 0.5 * (float(geo.lower[j]) + float(geo.upper[j]))
        half = 0.5 * (float(geo.upper[j]) - float(geo.lower[j]))
        u = (X[j] - mid).abs_()
        o = ~(u <= half * (1 - 1e-5))
        m = o if m is None else m.logical_or_(o)
    return m


def near_obstacle(geo, A: torch.Tensor, B: torch.Tensor, walls_out: torch.Tensor | None) -> torch.Tensor:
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
            for j in range(geo.d):
                s2.addcmul_(delta(j), delta(j))
            cache["step"] = s2.sqrt_()
        return cache["step"]

    for k, ob in enumerate(geo.obstacles):
        dims = list(ob.dims)
        periodic = any(j in geo.periodic for j in dims)
        if isinstance(ob, Ball) and not periodic:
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
        near |= ob.within(A[dims].T, step(), geo.periods)
    return near


def fold_walls(geo, X: torch.Tensor) -> torch.Tensor:
    """Mirror every wall coordinate of X (d, n) back into [lower, upper]; returns X.

    Faces of different coordinates commute, so this is the exact result of the
    bounces at box faces, row by row (scalar bounds). One mirror is
    2 clamp(x, lo, hi) - x = lerp(x, clamp(x), 2) (exactly x inside); a step that
    overshoots by more than the box width needs another pass. In place unless
    autograd records X (then a new tensor).
    """
    grad = X.requires_grad
    rows = list(X.unbind(0)) if grad else None  # out of place for autograd
    for j in geo.walls:
        lo, hi = float(geo.lower[j]), float(geo.upper[j])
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


def fold_walls_oblique(geo, A0: torch.Tensor, B0: torch.Tensor, conormal) -> torch.Tensor:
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
    wl = list(geo.walls)
    lo, hi = wall_bounds(geo, B0)
    kw0 = geo.wall_index(B0.device)
    w_first = wl[0] if tuple(wl) == tuple(range(wl[0], wl[-1] + 1)) else None
    out = B0.clone()
    bad = torch.zeros(r0, dtype=torch.bool, device=B0.device)
    rows = torch.arange(r0, device=B0.device)
    a, b = A0, B0
    D = B0 - A0
    step2 = (D * D).sum(0).mul_(4.0)  # (2 |B0 - A0|)^2
    for _ in range(OBLIQUE_BOUNCES):
        s, kw, vw = _first_wall_crossing(geo, a, b, lo, hi)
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
        G = conormal_columns(conormal, p)  # (d, m, r)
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
    ow = wall_rows(geo, out)
    bad |= ~((ow >= lo) & (ow <= hi)).all(0)  # NaN fails too
    if geo.obstacles:
        bad |= geo.in_obstacle(out.T)
    if bool(bad.any()):
        bi = bad.nonzero().squeeze(1)
        out.index_copy_(1, bi, A0.index_select(1, bi))
    return out


def bounce_balls(geo, A0: torch.Tensor, B0: torch.Tensor, max_bounces: int, conormal=None):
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
    nw = len(geo.walls)
    if nw:
        lo, hi = wall_bounds(geo, B0)
        kw0 = geo.wall_index(dev)
    balls = [(list(ob.dims), [float(c) for c in ob.center], float(ob.radius)) for ob in geo.obstacles]
    for _ in range(max_bounces):
        cand = []
        if nw:
            s_w, kw, vw = _first_wall_crossing(geo, a, b, lo, hi)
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
            G = conormal_columns(conormal, p)  # (d, m, r)
            gam = (G * (G * n.unsqueeze(1)).sum(0, keepdim=True)).sum(1)  # G G^T n
            den = (gam * n).sum(0, keepdim=True)
            ok = den > 1e-9
            direction = torch.where(ok, gam / torch.where(ok, den, 1.0), n)
        a, b = p, torch.addcmul(b, over, direction, value=-2.0)
    if rows.numel():  # unresolved after max_bounces: fall back
        out.index_copy_(1, rows, A0.index_select(1, rows))
    bad = ~geo.contains(out.T)
    if bool(bad.any()):
        bi = bad.nonzero().squeeze(1)
        out.index_copy_(1, bi, A0.index_select(1, bi))
    return out, hit


def _first_wall_crossing(geo, a: torch.Tensor, b: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where each column's segment a -> b first leaves the box: (s (r,) the fraction, inf where
    it stays inside; kw (r,) which wall; vw (W, r) each wall's face value on the side crossed).
    A segment leaves a coordinate's [lo, hi] through one face at most; a on the face gives s = 0."""
    aw, bw = wall_rows(geo, a), wall_rows(geo, b)
    below, above = bw < lo, bw > hi
    vw = torch.where(below, lo, hi)
    sw = torch.where(below | above, ((vw - aw) / (bw - aw)).clamp_min_(0.0), math.inf)
    s, kw = sw.min(0)
    return s, kw, vw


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


def conormal_columns(conormal, p: torch.Tensor) -> torch.Tensor:
    """G at the points p (d, r) as (d, m, r)."""
    cols = getattr(conormal, "columns", None)
    if cols is not None:
        return cols(p)
    return conormal(p.T).permute(1, 2, 0)
