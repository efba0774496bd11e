"""Known answers for each obstacle shape's methods (diffplan.geometry.shapes)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diffplan.geometry.shapes import SHAPES, Ball, Box

T = lambda *rows: torch.tensor(rows, dtype=torch.float64)  # noqa: E731

BALL = Ball((0, 1), (0.0, 0.0), 1.0)
BOX = Box((0, 1), (0.0, 0.0), (2.0, 1.0))


def test_registry_names_the_yaml_kinds():
    assert SHAPES == {"ball": Ball, "box": Box}
    assert [cls.__dataclass_fields__["kind"].default for cls in SHAPES.values()] == list(SHAPES)


@pytest.mark.parametrize("as_array", [np.array, lambda v: torch.tensor(v, dtype=torch.float64)])
def test_contains_open_sets_numpy_and_torch(as_array):
    pts = as_array([[0.5, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 0.5], [0.0, 0.5], [3.0, 0.5]])
    assert BALL.contains(pts).tolist() == [True, False, False, False, True, False]
    assert BOX.contains(pts).tolist() == [False, False, False, True, False, False]
    # slack shrinks the set: 0.95 is inside the unit ball but not 0.1 inside its surface
    assert BALL.contains(as_array([[0.95, 0.0]]), slack=0.1).tolist() == [False]
    assert BOX.contains(as_array([[1.0, 0.05]]), slack=0.1).tolist() == [False]


def test_contains_takes_the_nearest_periodic_image():
    ball = Ball((0,), (0.9,), 0.2)
    box = Box((0,), (0.8,), (1.0,))
    x = T([-0.95], [0.0])  # -0.95 is 1.05 from 0.9 directly, 0.15 through the period 2
    assert ball.contains(x, {0: 2.0}).tolist() == [True, False]
    assert ball.contains(x).tolist() == [False, False]
    assert box.contains(T([-1.1]), {0: 2.0}).tolist() == [True]


def test_distance_and_normal():
    d, n = Ball((0, 1), (1.0, 1.0), 0.5).distance_normal(T([1.0, 3.0], [1.3, 1.4]))
    assert torch.allclose(d, T(1.5, 0.0))
    assert torch.allclose(n, T([0.0, 1.0], [0.6, 0.8]))
    d, n = BOX.distance_normal(T([1.0, 0.9], [3.0, 0.5], [-0.5, 0.5]))
    assert torch.allclose(d, T(-0.1, 1.0, 0.5))  # inside: minus the depth; outside: the largest gap
    assert n.tolist() == [[0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]]


def test_within_is_the_step_reach():
    x = T([1.5, 0.0], [1.5, 0.0])
    assert BALL.within(x, T(0.6, 0.4)).tolist() == [True, False]
    assert BOX.within(T([2.5, 0.5], [2.5, 0.5]), T(0.6, 0.4)).tolist() == [True, False]


def test_ball_entry_fraction_point_and_normal():
    a, d = T([-2.0, 0.0], [-2.0, 2.0], [-2.0, 0.0], [0.5, 0.0]), T([4.0, 0.0], [4.0, 0.0], [0.5, 0.0], [1.0, 0.0])
    s, extra = BALL.entry(a, d)
    # enters at x = -1; passes above; stops short; starts inside (leaving is no entry)
    assert s.tolist() == [0.25, math.inf, math.inf, math.inf]
    assert extra is None
    p, n = BALL.land(a[:1] + s[:1, None] * d[:1], a[:1], a[:1] + d[:1], extra)
    assert p.tolist() == [[-1.0, 0.0]] and n.tolist() == [[-1.0, 0.0]]


def test_box_entry_fraction_face_and_normal():
    a, d = T([-1.0, 0.5], [1.0, 2.0], [-1.0, 2.0]), T([2.0, 0.0], [0.0, -2.0], [2.0, 0.0])
    s, extra = BOX.entry(a, d)
    assert s.tolist() == [0.5, 0.5, math.inf]
    shift, face = extra
    assert shift is None and face[:2].tolist() == [0, 1]
    p0 = a[:2] + s[:2, None] * d[:2]
    p, n = BOX.land(p0, a[:2], a[:2] + d[:2], (None, face[:2]))
    assert p.tolist() == [[0.0, 0.5], [1.0, 1.0]]  # on the face it entered through
    assert n.tolist() == [[-1.0, 0.0], [0.0, 1.0]]  # out of the box, into the free set


def test_mirror_images():
    assert torch.allclose(BALL.mirror(T([0.8, 0.0], [2.0, 0.0], [0.0, -0.5])), T([1.2, 0.0], [2.0, 0.0], [0.0, -1.5]))
    assert torch.allclose(BOX.mirror(T([1.0, 0.9], [0.1, 0.5], [3.0, 0.5])), T([1.0, 1.1], [-0.1, 0.5], [3.0, 0.5]))


def test_mirror_is_differentiable():
    x = T([0.8, 0.0]).requires_grad_()
    BALL.mirror(x).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_surface_sampling_and_projection():
    ball = Ball((1, 2), (0.0, 1.0), 0.5)
    p = ball.sample_surface(np.random.default_rng(0), np.zeros((50, 3)))
    assert np.allclose(np.linalg.norm(p[:, 1:] - (0.0, 1.0), axis=1), 0.5) and np.all(p[:, 0] == 0)
    q = ball.project(np.array([[7.0, 0.0, 3.0]]))
    assert np.allclose(q, [[7.0, 0.0, 1.5]])
    assert Box((0, 2), (0.0, 1.0), (2.0, 3.0)).faces() == [(0, 0, 0.0, -1), (0, 0, 2.0, 1), (1, 2, 1.0, -1),
                                                          (1, 2, 3.0, 1)]
    assert BOX.contains_closed(np.array([[0.0, 1.0], [2.1, 0.5]]), 1e-9).tolist() == [True, False]


def test_size_smooth_and_yaml():
    assert BALL.size == 1.0 and BOX.size == 1.0
    assert BALL.smooth and not BOX.smooth
    assert BOX.to_yaml(("x", "y")) == {"box": {"lower": {"x": 0.0, "y": 0.0}, "upper": {"x": 2.0, "y": 1.0}}}
    assert BALL.to_yaml(("x", "y")) == {"ball": {"center": {"x": 0.0, "y": 0.0}, "radius": 1.0}}
