"""The general path of `Geometry.reflect_t`: row-major states (B, d), any shapes, autograd-safe.

The segment a -> b is followed to its first crossing with a surface (the box
faces, or a shape's `entry`), the rest of the step is mirrored across the
tangent plane there (`mirror`), and this repeats (bounded) until the step stays
in the free set (docs/theory.md#reflection-at-walls-and-obstacles). Only the
few rows near a surface come here; `reflect_fast` handles the rest.
"""
from __future__ import annotations

import math

import torch

__all__ = ["first_crossing", "bounce", "mirror"]


def first_crossing(geo, a: torch.Tensor, b: torch.Tensor):
    """Segment parameters s in (0, 1] of the first crossing with each surface family.

    Returns (S, extra): S (B, n_surfaces) with +inf where no crossing; extra holds
    per-obstacle data the mirror step needs (image shift, entry face).
    """
    inf = torch.full((a.shape[0],), math.inf, dtype=a.dtype, device=a.device)
    delta = b - a
    cols, extra = [], []
    for j in geo.walls:
        lo, hi = float(geo.lower[j]), float(geo.upper[j])
        dj = delta[:, j]
        s_lo = torch.where(b[:, j] < lo, (lo - a[:, j]) / dj, inf)
        s_hi = torch.where(b[:, j] > hi, (hi - a[:, j]) / dj, inf)
        cols += [s_lo.clamp_min(0.0), s_hi.clamp_min(0.0)]  # a on the face: s = 0, still crossing
    for ob in geo.obstacles:
        dims = list(ob.dims)
        s, e = ob.entry(a[:, dims], delta[:, dims], geo.periods)
        cols.append(s)
        extra.append(e)
    return torch.stack(cols, 1), extra


def bounce(geo, a0: torch.Tensor, b0: torch.Tensor, max_bounces: int, conormal=None):
    """Follow the segments a0 -> b0 surface by surface (the rows are few: near a surface)."""
    a, b = a0.clone(), b0.clone()
    hit = torch.zeros(a.shape[0], dtype=torch.bool, device=a.device)
    active = torch.arange(a.shape[0], device=a.device)
    n_walls = 2 * len(geo.walls)
    for _ in range(max_bounces):
        S, extra = first_crossing(geo, a[active], b[active])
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
                j = geo.walls[q // 2]
                v = float(geo.lower[j] if q % 2 == 0 else geo.upper[j])
                pm[:, j] = v
                n[:, j] = 1.0 if q % 2 == 0 else -1.0
            else:
                k = q - n_walls
                ob = geo.obstacles[k]
                dims = list(ob.dims)
                pd, n[:, dims] = ob.land(pm[:, dims], aa[m][:, dims], bm[:, dims], _take(extra[k], m))
                pm[:, dims] = pd
                hit[active[m]] = True
            p[m], bb[m] = pm, mirror(pm, bm, n, conormal)
        a[active], b[active] = p, bb
    bad = ~geo.contains(b)
    if active.numel():
        bad[active] = True  # unresolved after max_bounces
    b[bad] = a0[bad]
    return b, hit


def mirror(p: torch.Tensor, b: torch.Tensor, n: torch.Tensor, conormal=None) -> torch.Tensor:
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
