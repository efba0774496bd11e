"""The obstacle shapes: each owns its membership, distance, segment entry, mirror and surface.

    ob = SHAPES["ball"](dims=(0, 1), center=(0.0, 0.0), radius=0.5)
    ob.contains(xs)               # (N,) inside the open shape (numpy or torch, xs = x[:, ob.dims])
    ob.distance_normal(xs)        # signed distance and outward unit normal (torch)
    ob.entry(a, d)                # where the step a -> a + d first enters (torch)
    ob.land(p, a, b, extra)       # the crossing point on the surface and its normal there
    ob.mirror(xs)                 # points inside mirrored through the surface (torch, differentiable)

Every method takes the shape's own coordinates (columns `dims` of a state) and
`periods` ({state index: period}); over a periodic coordinate the nearest image
of the shape is used (docs/theory.md#reflection-at-walls-and-obstacles). The
shapes are the problem model's obstacles: frozen dataclasses whose fields (kind
included) are what cache keys hash.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:  # annotations only: a problem file is validated without importing torch
    import torch

__all__ = ["Vector", "NO_PERIODS", "Shape", "Ball", "Box", "SHAPES"]

Vector = tuple[float, ...]
NO_PERIODS: Mapping[int, float] = {}


def _is_tensor(v) -> bool:
    """A torch tensor, asked without importing torch (none can exist before it is imported)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(v, torch.Tensor)


def _const(values, like):
    """values as an array of `like`'s kind: a tensor of its dtype and device, or float64 numpy."""
    if _is_tensor(like):
        import torch

        return torch.as_tensor(np.asarray(values, dtype=float), dtype=like.dtype, device=like.device)
    return np.asarray(values, dtype=float)


def _round(v):
    return v.round() if _is_tensor(v) else np.round(v)


class Shape:
    """What every obstacle shape has: `dims` (the state coordinates it lives in) and `kind`."""

    dims: tuple[int, ...]
    kind: str
    smooth: ClassVar[bool]  # a C^2 surface (the theorems' assumption; a box has edges)
    # its `kernel_log_mass` is exact for a kernel with independent coordinates (a box's), not a flat-face
    # approximation at the nearest point (a ball's)
    kernel_mass_exact: ClassVar[bool] = False

    @property
    def anchor(self) -> Vector:
        """The point whose periodic image nearest a state picks the image of the shape."""
        raise NotImplementedError

    def kernel_log_mass(self, xs: torch.Tensor, sd: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS,
                        erf=None):
        """(log C (N,), grad log C (N, k)): C the mass outside the shape of a Gaussian kernel centred at
        xs with marginal widths sd ((k,) or (N, k)), in the shape's coordinates; the KDE's
        renormalisation at obstacles (`numerics.kde.obstacle_log_mass`, docs/theory.md#kde-near-the-walls).
        erf: the error function (torch.erf by default; the exported law passes a float32 one)."""
        raise NotImplementedError

    def image_shift(self, xs, periods: Mapping[int, float]):
        """(N, k) shift taking xs to the image nearest the shape (zero off periodic coordinates); None if none."""
        per = [k for k, j in enumerate(self.dims) if j in periods]
        if not per:
            return None
        shift = np.zeros_like(xs) if isinstance(xs, np.ndarray) else xs.new_zeros(xs.shape)
        for k in per:
            p = float(periods[self.dims[k]])
            shift[:, k] = p * _round((xs[:, k] - float(self.anchor[k])) / p)
        return shift


@dataclass(frozen=True)
class Ball(Shape):
    """{x : |x[dims] - center| < radius}, a disc/ball in the named coordinates."""

    dims: tuple[int, ...]
    center: Vector
    radius: float
    kind: str = "ball"
    smooth: ClassVar[bool] = True

    @property
    def anchor(self) -> Vector:
        return self.center

    @property
    def size(self) -> float:
        return float(self.radius)

    def offset(self, xs, periods: Mapping[int, float] = NO_PERIODS):
        """xs - center, to the nearest image of the centre (out of place: autograd may record it)."""
        rel = xs - _const(self.center, xs)
        shift = self.image_shift(xs, periods)
        return rel if shift is None else rel - shift

    def contains(self, xs, periods: Mapping[int, float] = NO_PERIODS, slack: float = 0.0):
        """(N,) inside the open ball shrunk by slack."""
        rel = self.offset(xs, periods)
        return (rel * rel).sum(1) < (self.radius - slack) ** 2

    def within(self, xs, reach, periods: Mapping[int, float] = NO_PERIODS):
        """(N,) |xs - centre| < radius + reach (reach (N,)): a step of length reach from xs may enter."""
        rel = self.offset(xs, periods)
        return (rel * rel).sum(1).sqrt_() < self.radius + reach

    def distance_normal(self, xs: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS):
        """(signed distance (N,), outward unit normal (N, k))."""
        rel = self.offset(xs, periods)
        r = rel.norm(dim=1).clamp_min(1e-12)
        return r - float(self.radius), rel / r.unsqueeze(1)

    def kernel_log_mass(self, xs: torch.Tensor, sd: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS,
                        erf=None):
        """`Shape.kernel_log_mass` with the surface taken flat at the nearest point (`distance_normal`:
        signed distance delta, outward normal n): the mass beyond a plane, Phi(delta / sigma_n) with
        sigma_n^2 = sum_i n_i^2 sd_i^2, the plane moved to delta + (k - 1) sigma_n^2 / (2 R) because the
        ball curves away from the kernel (the mean of the surface's sag over the kernel's tangential
        spread, to first order). grad log C = phi / (sigma_n Phi) n, with n and sigma_n held fixed."""
        import math

        import torch

        erf = torch.erf if erf is None else erf
        delta, n = self.distance_normal(xs, periods)
        sigma = torch.sqrt(((n * sd) ** 2).sum(1))
        delta = delta + (len(self.dims) - 1) * sigma * sigma / (2.0 * float(self.radius))
        z = delta / sigma
        mass = (0.5 * (1.0 + erf(z / math.sqrt(2.0)))).clamp_min(1e-300)
        g = torch.exp(-0.5 * z * z) / math.sqrt(2 * math.pi) / (sigma * mass)
        return torch.log(mass), g.unsqueeze(1) * n

    def entry(self, a: torch.Tensor, d: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS):
        """(s, extra): s (N,) in (0, 1] where a + s d first enters the ball (+inf if it does not);
        extra is what `land` needs (the image shift)."""
        import torch

        shift = self.image_shift(a, periods)
        f = a - _const(self.center, a) - (0 if shift is None else shift)
        qa = (d * d).sum(1)
        qb = 2 * (f * d).sum(1)
        qc = (f * f).sum(1) - self.radius ** 2
        disc = qb * qb - 4 * qa * qc
        # entering root in the stable form 2 qc / (-qb + sqrt(disc)); needs qb < 0, qc > 0
        ok = (qb < 0) & (qc > 0) & (disc > 0)
        one = torch.ones_like(disc)  # where-guards keep the gradients of unused branches finite
        den = -qb + torch.where(ok, disc, one).sqrt()
        s = 2 * qc / torch.where(ok, den, one)
        return torch.where(ok & (s <= 1), s, torch.full_like(s, float("inf"))), shift

    def land(self, p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, extra):
        """(p, n): the crossing points p (N, k) of `entry` and the unit normals there, into the free set."""
        c = _const(self.center, p)
        if extra is not None:
            c = c + extra
        r = p - c
        return p, r / r.norm(dim=1, keepdim=True)

    def mirror(self, xs: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS) -> torch.Tensor:
        """Points inside moved radially to their mirror image (radius r - e -> r + e); others unchanged."""
        import torch

        rel = self.offset(xs, periods)
        dist = rel.norm(dim=1, keepdim=True).clamp_min(1e-12)
        b = float(self.radius)
        moved = xs + rel * ((2 * b - dist) / dist - 1)
        return torch.where(dist < b, moved, xs)

    def sample_surface(self, rng: np.random.Generator, p: np.ndarray) -> np.ndarray:
        """p (N, d) with its `dims` columns moved to uniform points of the sphere, in place."""
        c, dims = np.array(self.center, dtype=float), list(self.dims)
        v = rng.standard_normal((p.shape[0], len(dims)))
        p[:, dims] = c + float(self.radius) * v / np.linalg.norm(v, axis=1, keepdims=True)
        return p

    def project(self, p: np.ndarray) -> np.ndarray:
        """The nearest points of the sphere (a copy; the other coordinates unchanged)."""
        p = np.array(p, dtype=float)
        c, dims, r = np.array(self.center, dtype=float), list(self.dims), float(self.radius)
        v = p[:, dims] - c
        p[:, dims] = c + r * v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
        return p

    def describe(self, vec, num) -> str:
        """One line for the report; vec(values, dims) formats a point, num(x) a number."""
        return f"ball: centre {vec(self.center, self.dims)}, radius {num(float(self.radius))}"

    def draw(self, ax, a: int, b: int, style: dict, limits) -> None:
        """The ball's projection on plot coordinates (a, b): a disc, or a band where it spans one of them."""
        from matplotlib.patches import Circle
        od = list(self.dims)
        if a in od and b in od:
            ax.add_patch(Circle((self.center[od.index(a)], self.center[od.index(b)]), self.radius, **style))
        elif a in od:
            c = self.center[od.index(a)]
            ax.axvspan(c - self.radius, c + self.radius, **style)
        elif b in od:
            c = self.center[od.index(b)]
            ax.axhspan(c - self.radius, c + self.radius, **style)

    def to_yaml(self, states: Sequence[str]) -> dict[str, Any]:
        return {"ball": {"center": {states[i]: c for i, c in zip(self.dims, self.center)}, "radius": self.radius}}

    @classmethod
    def parse(cls, reader, body, path: str) -> "Ball":
        """From the YAML body of `ball:` (center, radius), checked against the reader's domain."""
        from ..problem.nodes import (  # the reader's messages (lazily: geometry imports nothing of diffplan.problem)
            fmt,
            fmt_vec,
            join,
        )
        e = reader.mapping(body, path, ("center", "radius"), ("center", "radius"))
        center = reader.named(e["center"], join(path, "center"))
        dims = tuple(center)
        c = tuple(reader.number(n, q) for n, q in center.values())
        r = reader.number(e["radius"], join(path, "radius"), gt=0.0)
        if reader.domain.bounded:
            lo = np.array([reader.domain.lower[i] for i in dims])
            hi = np.array([reader.domain.upper[i] for i in dims])
            gap = float(np.linalg.norm(np.clip(c, lo, hi) - np.array(c)))
            if gap >= r:
                raise e["center"].error(join(path, "center"), f"the ball (center {fmt_vec(c)}, "
                                        f"radius {fmt(r)}) lies outside the domain "
                                        f"({reader.describe_domain(dims)})")
        return cls(dims, c, r)


@dataclass(frozen=True)
class Box(Shape):
    """{x : lower < x[dims] < upper} in the named coordinates."""

    dims: tuple[int, ...]
    lower: Vector
    upper: Vector
    kind: str = "box"
    smooth: ClassVar[bool] = False
    kernel_mass_exact: ClassVar[bool] = True

    @property
    def anchor(self) -> Vector:
        lo, hi = np.asarray(self.lower, dtype=float), np.asarray(self.upper, dtype=float)
        return tuple((lo + hi) / 2)

    @property
    def size(self) -> float:
        return min(b - a for a, b in zip(self.lower, self.upper))

    def image(self, xs, periods: Mapping[int, float] = NO_PERIODS):
        """xs moved to the image nearest the box's centre (out of place)."""
        shift = self.image_shift(xs, periods)
        return xs if shift is None else xs - shift

    def contains(self, xs, periods: Mapping[int, float] = NO_PERIODS, slack: float = 0.0):
        """(N,) inside the open box shrunk by slack."""
        xs = self.image(xs, periods)
        return ((xs > _const(self.lower, xs) + slack) & (xs < _const(self.upper, xs) - slack)).all(1)

    def contains_closed(self, xs: np.ndarray, tol: float) -> np.ndarray:
        """(N,) in the closed box grown by tol (a face point lies on the box)."""
        return np.all((xs >= np.array(self.lower) - tol) & (xs <= np.array(self.upper) + tol), axis=1)

    def within(self, xs, reach, periods: Mapping[int, float] = NO_PERIODS):
        """(N,) every coordinate within reach (N,) of the box: a step of that length may enter."""
        xs = self.image(xs, periods)
        s = reach.unsqueeze(1)
        return ((xs > _const(self.lower, xs) - s) & (xs < _const(self.upper, xs) + s)).all(1)

    def distance_normal(self, xs: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS):
        """(signed distance (N,): exact inside, a lower bound outside; outward normal (N, k) of the nearest face)."""
        import torch

        xs = self.image(xs, periods)
        gaps = torch.cat([_const(self.lower, xs) - xs, xs - _const(self.upper, xs)], 1)  # > 0: outside that face
        g, face = gaps.max(1)
        k = len(self.dims)
        # one-hot, not an index assignment over arange(len(xs)): a traced export keeps its batch dynamic
        sign = torch.where(face < k, -1.0, 1.0).to(xs.dtype)
        return g, torch.nn.functional.one_hot(face % k, k).to(xs.dtype) * sign.unsqueeze(1)

    def kernel_log_mass(self, xs: torch.Tensor, sd: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS,
                        erf=None):
        """`Shape.kernel_log_mass`: C = 1 - prod_i m_i with m_i the kernel's marginal mass in
        [lower_i, upper_i], exact for a kernel with independent coordinates, at a face, an edge or a
        corner, and for a box thinner than the kernel, whose far side gives mass back."""
        import math

        import torch

        erf = torch.erf if erf is None else erf
        xs = self.image(xs, periods)
        a, b = (_const(self.lower, xs) - xs) / sd, (_const(self.upper, xs) - xs) / sd
        root2, norm = math.sqrt(2.0), 1.0 / math.sqrt(2 * math.pi)
        m = 0.5 * (erf(b / root2) - erf(a / root2))  # (N, k)
        dm = (torch.exp(-0.5 * a * a) - torch.exp(-0.5 * b * b)) * norm / sd  # d m_i / d x_i
        k = m.shape[1]
        inside = m.prod(1)
        mass = (1.0 - inside).clamp_min(1e-300)
        # prod over j != i by explicit products (m_i may be 0), one column each: k is a shape's few coordinates
        others = torch.stack([m[:, [j for j in range(k) if j != i]].prod(1) if k > 1 else torch.ones_like(inside)
                              for i in range(k)], 1)
        return torch.log(mass), -(others * dm) / mass.unsqueeze(1)

    def entry(self, a: torch.Tensor, d: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS):
        """(s, extra): s (N,) in (0, 1] where a + s d first enters the open box (+inf if it does not);
        extra = (image shift, entry face) for `land`."""
        import torch

        shift = self.image_shift(a, periods)
        if shift is not None:
            a = a - shift
        t1 = (_const(self.lower, a) - a) / d  # d = 0 gives +-inf or NaN: no entry
        t2 = (_const(self.upper, a) - a) / d
        near, far = torch.minimum(t1, t2), torch.maximum(t1, t2)
        t_in, face = near.max(1)
        t_out = far.min(1).values
        # open box: entering needs t_in < t_out; a outside means t_in > 0 (NaN compares False)
        ok = (t_in < t_out) & (t_in > 0) & (t_in <= 1)
        return torch.where(ok, t_in, torch.full_like(t_in, float("inf"))), (shift, face)

    def land(self, p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, extra):
        """(p, n): the crossing points p (N, k) put exactly on the entry face, and its normal into the free set."""
        import torch

        shift, face = extra
        lo, hi = _const(self.lower, p), _const(self.upper, p)
        up = (b - a).gather(1, face.unsqueeze(1)).squeeze(1) > 0
        v = torch.where(up, lo[face], hi[face])  # moving up, it entered through lo
        if shift is not None:
            v = v + shift.gather(1, face.unsqueeze(1)).squeeze(1)
        rows = torch.arange(p.shape[0], device=p.device)
        p = p.clone()
        p[rows, face] = v
        n = torch.zeros_like(p)
        n[rows, face] = torch.where(up, -1.0, 1.0).to(n.dtype)
        return p, n

    def mirror(self, xs: torch.Tensor, periods: Mapping[int, float] = NO_PERIODS) -> torch.Tensor:
        """Points inside mirrored across the nearest face; others unchanged.

        No periodic image is taken here (the KL rollout's reflection never took one), so `periods` is unused.
        """
        import torch

        a, b = _const(self.lower, xs), _const(self.upper, xs)
        k = len(self.dims)
        inside = ((xs > a) & (xs < b)).all(1, keepdim=True)
        depth = torch.cat([xs - a, b - xs], 1)
        face = torch.nn.functional.one_hot(depth.argmin(1), 2 * k).bool()
        moved = torch.where(face[:, :k], 2 * a - xs, torch.where(face[:, k:], 2 * b - xs, xs))
        return torch.where(inside, moved, xs)

    def faces(self) -> list[tuple[int, int, float, int]]:
        """(position in dims, state index, value, side) of each face: side -1 lower, +1 upper."""
        return [(i, j, float(v), side) for i, j in enumerate(self.dims)
                for side, v in ((-1, self.lower[i]), (1, self.upper[i]))]

    def describe(self, vec, num) -> str:
        return f"box: {vec(self.lower, self.dims)} to {vec(self.upper, self.dims)}"

    def draw(self, ax, a: int, b: int, style: dict, limits) -> None:
        """The box's projection on plot coordinates (a, b): a rectangle, spanning the axes' limits
        ((x0, x1), (y0, y1), read before any obstacle is drawn) in a coordinate it does not name."""
        from matplotlib.patches import Rectangle
        (x0, x1), (y0, y1) = limits
        od = list(self.dims)
        lo_a, hi_a = (self.lower[od.index(a)], self.upper[od.index(a)]) if a in od else (x0 - 1e3, x1 + 1e3)
        lo_b, hi_b = (self.lower[od.index(b)], self.upper[od.index(b)]) if b in od else (y0 - 1e3, y1 + 1e3)
        if a in od or b in od:
            ax.add_patch(Rectangle((lo_a, lo_b), hi_a - lo_a, hi_b - lo_b, **style))

    def to_yaml(self, states: Sequence[str]) -> dict[str, Any]:
        return {"box": {"lower": {states[i]: v for i, v in zip(self.dims, self.lower)},
                        "upper": {states[i]: v for i, v in zip(self.dims, self.upper)}}}

    @classmethod
    def parse(cls, reader, body, path: str) -> "Box":
        """From the YAML body of `box:` (lower, upper over the same coordinates), checked against the domain."""
        from ..problem.nodes import fmt, fmt_vec, join, names_list  # the reader's messages (lazily, as above)
        e = reader.mapping(body, path, ("lower", "upper"), ("lower", "upper"))
        lower = reader.named(e["lower"], join(path, "lower"))
        upper = reader.named(e["upper"], join(path, "upper"))
        if lower.keys() != upper.keys():
            raise e["upper"].error(join(path, "upper"), "lower and upper must name the same "
                                   f"coordinates, got {names_list([reader.states[i] for i in lower])}"
                                   f" and {names_list([reader.states[i] for i in upper])}")
        dims = tuple(lower)
        lo = tuple(reader.number(n, q) for n, q in lower.values())
        hi = tuple(reader.number(n, q) for n, q in upper.values())
        for i, a, b in zip(dims, lo, hi):
            if not a < b:
                n, q = upper[i]
                raise n.error(q, f"must be > lower ({fmt(a)}), got {n.text}")
        if reader.domain.bounded and any(
                b <= reader.domain.lower[i] or a >= reader.domain.upper[i]
                for i, a, b in zip(dims, lo, hi)):
            raise e["lower"].error(path, f"the box {fmt_vec(lo)}..{fmt_vec(hi)} lies outside "
                                         f"the domain ({reader.describe_domain(dims)})")
        return cls(dims, lo, hi)


SHAPES: dict[str, type[Shape]] = {"ball": Ball, "box": Box}
