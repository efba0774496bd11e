"""Geometry laws: reflected steps never leave the free set; known mirror images; surfaces."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from diffplan.geometry.free_set import Geometry
from diffplan.geometry.shapes import Ball, Box

pytestmark = pytest.mark.usefixtures("one_thread")  # the bit-for-bit comparisons repeat


def free_points(geo: Geometry, n: int, gen: torch.Generator) -> torch.Tensor:
    lo, hi = torch.as_tensor(geo.lower), torch.as_tensor(geo.upper)
    pts = []
    while sum(len(p) for p in pts) < n:
        x = lo + (hi - lo) * torch.rand(4 * n, geo.d, generator=gen, dtype=torch.float64)
        pts.append(x[geo.contains(x)])
    return torch.cat(pts)[:n]


@st.composite
def geometries(draw):
    d = draw(st.integers(2, 3))
    lower = [draw(st.floats(-3, -1)) for _ in range(d)]
    upper = [draw(st.floats(1, 3)) for _ in range(d)]
    periodic = (d - 1,) if d == 3 and draw(st.booleans()) else ()
    obstacles = []
    for _ in range(draw(st.integers(0, 3))):
        if draw(st.booleans()):
            c = (draw(st.floats(-1.5, 1.5)), draw(st.floats(-1.5, 1.5)))
            obstacles.append(Ball((0, 1), c, draw(st.floats(0.1, 0.8))))
        else:
            lo = (draw(st.floats(-1.5, 1.0)), draw(st.floats(-1.5, 1.0)))
            obstacles.append(Box((0, 1), lo, (lo[0] + draw(st.floats(0.1, 1.0)),
                                                      lo[1] + draw(st.floats(0.1, 1.0)))))
    return Geometry(d, lower, upper, periodic, obstacles)


@settings(max_examples=25, deadline=None)
@given(geo=geometries(), scale=st.sampled_from([0.01, 0.3, 2.0, 10.0]), seed=st.integers(0, 2**16),
       conormal=st.booleans(), dtype=st.sampled_from([torch.float64, torch.float32]))
def test_reflected_steps_never_leave_the_free_set(geo, scale, seed, conormal, dtype):
    gen = torch.Generator().manual_seed(seed)
    a = free_points(geo, 300, gen)
    b = a + scale * torch.randn(a.shape, generator=gen, dtype=torch.float64)
    a, b = a.to(dtype), b.to(dtype)
    if conormal:  # a state-dependent, oblique noise field, as the system process uses
        def G(x):
            g1 = torch.stack([torch.ones_like(x[:, 0]), 0.5 * x[:, 0]] + [x[:, 1]] * (x.shape[1] - 2), 1)
            return torch.stack([g1, torch.roll(g1, 1, 1)], 2)
    x, hit = geo.reflect(a, b, conormal=G if conormal else None)
    assert x.dtype == dtype and x.shape == a.shape
    assert bool(geo.contains(x).all())
    assert not bool(geo.in_obstacle(x).any())
    for j in geo.periodic:
        assert bool(((x[:, j] >= geo.lower[j]) & (x[:, j] < geo.upper[j])).all())
    # a step that stays free and meets nothing is untouched
    assert not bool(hit[(b - a).norm(dim=1) == 0].any())


def test_box_face_mirror_and_multiple_bounces():
    geo = Geometry(2, [-1, -1], [1, 1])
    a = torch.tensor([[0.5, 0.0], [0.0, 0.0], [0.9, 0.9]], dtype=torch.float64)
    b = torch.tensor([[1.5, 0.0], [5.3, 0.0], [1.2, -1.4]], dtype=torch.float64)
    x, hit = geo.reflect(a, b)
    # 5.3 -> (mirror at 1) -3.3 -> (at -1) 1.3 -> (at 1) 0.7
    expected = torch.tensor([[0.5, 0.0], [0.7, 0.0], [0.8, -0.6]], dtype=torch.float64)
    assert torch.allclose(x, expected, atol=1e-12)
    assert not bool(hit.any())


def test_clamping_is_not_reflecting():
    geo = Geometry(1, [0.0], [1.0])
    x, _ = geo.reflect(torch.tensor([[0.9]]), torch.tensor([[1.25]]))
    assert x.item() == pytest.approx(0.75)


def test_ball_mirror_across_the_tangent_plane():
    geo = Geometry(2, None, None, (), [Ball((0, 1), (0.0, 0.0), 1.0)])
    a = torch.tensor([[2.0, 0.5], [2.0, 0.0], [3.0, 3.0]], dtype=torch.float64)
    b = torch.tensor([[0.0, 0.5], [0.5, 0.0], [3.5, 3.0]], dtype=torch.float64)
    x, hit = geo.reflect(a, b)
    p = torch.tensor([math.sqrt(0.75), 0.5], dtype=torch.float64)  # crossing point, normal = p
    rest = b[0] - p
    assert torch.allclose(x[0], b[0] - 2 * (rest @ p) * p, atol=1e-12)
    assert float((x[0] - p).norm()) == pytest.approx(float(rest.norm()))
    assert torch.allclose(x[1], torch.tensor([1.5, 0.0], dtype=torch.float64))
    assert hit.tolist() == [True, True, False]
    assert torch.equal(x[2], b[2])


def test_a_step_through_a_disc_is_caught():
    """Both ends outside, the segment through the disc: mirrored, not tunnelled."""
    geo = Geometry(2, [-5, -5], [5, 5], (), [Ball((0, 1), (0.0, 0.0), 0.5)])
    x, hit = geo.reflect(torch.tensor([[-1.0, 0.1]]), torch.tensor([[1.0, 0.1]]))
    assert bool(hit.all()) and x[0, 0] < -0.4


def test_box_obstacle_face_mirror():
    geo = Geometry(2, [-3, -3], [3, 3], (), [Box((0, 1), (0.0, -1.0), (1.0, 1.0))])
    x, hit = geo.reflect(torch.tensor([[-0.5, 0.2]]), torch.tensor([[0.3, 0.4]]))
    assert torch.allclose(x, torch.tensor([[-0.3, 0.4]])) and bool(hit.all())


def test_periodic_wrap():
    geo = Geometry(2, [-1, -math.pi], [1, math.pi], (1,))
    a = torch.tensor([[0.0, 3.0], [0.0, -3.0]], dtype=torch.float64)
    b = torch.tensor([[0.0, 3.5], [0.0, -3.5 - 4 * math.pi]], dtype=torch.float64)
    x, _ = geo.reflect(a, b)
    assert torch.allclose(x[:, 1], torch.tensor([3.5 - 2 * math.pi, -3.5 + 2 * math.pi], dtype=torch.float64))
    w = geo.wrap(torch.tensor([[0.0, math.pi]], dtype=torch.float32))
    assert -math.pi <= w[0, 1] < math.pi


def test_periodic_obstacle_uses_the_nearest_image():
    geo = Geometry(2, [-1, -1], [1, 1], (1,), [Ball((0, 1), (0.0, 0.95), 0.2)])
    assert bool(geo.in_obstacle(torch.tensor([[0.0, -0.95]])).all())  # 0.1 away across the seam


def test_surfaces_and_normals():
    geo = Geometry(3, [-3, -3, -math.pi], [3, 3, math.pi], (2,),
                   [Ball((0, 1), (0.0, 1.8), 0.6), Box((0, 1), (1.0, -2.0), (2.0, -1.0))])
    surf = geo.surfaces()
    kinds = [s.kind for s in surf]
    assert kinds.count("face") == 4 and kinds.count("ball") == 1 and kinds.count("box_face") == 4
    gen = torch.Generator().manual_seed(0)
    for s in surf:
        pts = s.sample(64, gen, geo.lower, geo.upper)
        n = s.normal(pts)
        assert torch.allclose(n.norm(dim=1), torch.ones(64, dtype=torch.float64))
        # a small step along the normal goes into the free set (where the domain allows)
        inside = geo.in_box(pts + 1e-3 * n)
        assert bool(geo.contains((pts + 1e-3 * n)[inside]).all())


def test_reflection_is_differentiable_with_obstacles():
    """train's put_back backpropagates through reflect when there are obstacles."""
    geo = Geometry(3, [-3, -3, -math.pi], [3, 3, math.pi], (2,), [Ball((0, 1), (0.0, 1.8), 0.6)])
    gen = torch.Generator().manual_seed(0)
    a = free_points(geo, 500, gen)
    v = torch.randn(a.shape, generator=gen, dtype=torch.float64, requires_grad=True)
    x, hit = geo.reflect(a, a + 0.5 * v)
    x.sum().backward()
    assert bool(hit.any()) and bool(torch.isfinite(v.grad).all()) and bool(geo.contains(x.detach()).all())


@pytest.mark.parametrize("conormal", [False, True])
def test_column_major_reflection_matches_the_row_major_one(conormal):
    """reflect_t on (d, n) states is the same map as reflect on (n, d) ones."""
    geo = Geometry(3, [-3, -3, -math.pi], [3, 3, math.pi], (2,),
                   [Ball((0, 1), (0.0, 1.8), 0.6), Ball((0, 1), (0.0, -1.8), 0.6)])
    gen = torch.Generator().manual_seed(1)
    a = free_points(geo, 2000, gen)
    b = a + 0.6 * torch.randn(a.shape, generator=gen, dtype=torch.float64)

    def G(x):
        g1 = torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2]), torch.zeros_like(x[:, 0])], 1)
        return torch.stack([g1, torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype).expand_as(g1)], 2)

    x, hit = geo.reflect(a, b, conormal=G if conormal else None)
    xt, ht = geo.reflect_t(a.T.contiguous(), b.T.contiguous(), conormal=G if conormal else None)
    assert torch.equal(xt.T, x) and torch.equal(ht, hit)
    assert bool(geo.contains(x).all()) and bool(hit.any())
