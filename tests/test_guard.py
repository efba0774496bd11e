"""ObstacleGuard: distances and normals of discs and boxes, periodic images, and what the guard
does to a velocity that points into an obstacle, against values worked out by hand.

The contract (train/controller.py): u' makes n . (g0 + G u') >= -rate * (dist - margin), n the
outward normal, margin a share of the obstacle's size (the radius, 1% by default; a box's shortest
side, 5% by default; 1% for both in these tests); where the bound is violated
u' = u + G^T n (n^T G G^T n)^-1 (-rate (dist - margin) - n . v), elsewhere u' = u.
For the integrator xdot = u (G = I) that is u' = u + need * n: only the normal component changes,
to exactly -rate (dist - margin).
"""
from __future__ import annotations

import math

import pytest
import torch

from diffplan.geometry.free_set import Geometry
from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem_text
from diffplan.stages.train.controller import BOX_GUARD_MARGIN, GUARD_MARGIN, ObstacleGuard

pytestmark = pytest.mark.usefixtures("one_thread")  # deterministic floats, fast small tensors


def integrator(obstacles: str, *, y_box: str = "[-3, 3]", periodic: str = "") -> str:
    """xdot = u in the plane (G = I), with the given obstacles (YAML flow list)."""
    return f"""
states: [x, y]
controls: [ux, uy]
dynamics: {{inputs: {{ux: [1, 0], uy: [0, 1]}}}}
domain: {{box: {{x: [-3, 3], y: {y_box}}}{periodic}}}
obstacles: {obstacles}
target: {{gaussian: {{mean: [-2.5, -2.5], cov: 0.01}}}}
horizon: 1
dt: 0.1
"""


def guard_of(text: str, rate: float, margin: float = 0.01) -> ObstacleGuard:
    """The guard with its shell at `margin` of the obstacle's size (1%: the figures below; the
    contract does not depend on it, the default is `GUARD_MARGIN`)."""
    problem = load_problem_text(text)
    return ObstacleGuard(problem, compile_system(problem), rate=rate, margin=margin)


def T(*rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)


# ---------------------------------------------------------------------------- a disc
CX, CY, R = 0.4, -0.2, 0.5  # off the origin, so a dropped "- center" shows
DISC = integrator(f"[{{ball: {{center: {{x: {CX}, y: {CY}}}, radius: {R}}}}}]")
DISC_MARGIN = 0.01 * R


def on_ray(angle: float, radius: float) -> tuple[list[float], list[float]]:
    """The point at `radius` from the disc's centre in direction `angle`, and that direction."""
    e = [math.cos(angle), math.sin(angle)]
    return [CX + radius * e[0], CY + radius * e[1]], e


@pytest.mark.parametrize("angle", [0.0, 0.9, 2.5, -2.0])
@pytest.mark.parametrize("radius, dist", [(0.8, 0.3), (0.5 + 1e-3, 1e-3), (0.2, -0.3)])
def test_disc_distance_and_normal(angle, radius, dist):
    # a point at `radius` from the centre: signed distance radius - R (negative inside),
    # outward normal (x - c) / |x - c|, the same inside as outside
    guard = guard_of(DISC, rate=1.0)
    p, e = on_ray(angle, radius)
    got_dist, got_n = guard._distance_normal(guard.obstacles[0], T(p))
    assert got_dist.item() == pytest.approx(dist, abs=1e-12)
    assert got_n[0].tolist() == pytest.approx(e, abs=1e-12)


def test_disc_margin_is_its_share_of_the_radius():
    guard = guard_of(DISC, rate=1.0)
    assert guard.margin[id(guard.obstacles[0])] == pytest.approx(0.005, abs=1e-15)
    problem = load_problem_text(DISC)  # by default GUARD_MARGIN (1%) of the radius
    default = ObstacleGuard(problem, compile_system(problem), rate=1.0)
    assert GUARD_MARGIN == 0.01 and default.margin[id(default.obstacles[0])] == pytest.approx(0.005, abs=1e-15)


def test_disc_velocity_into_it_near_the_surface_is_cut_to_rate_times_distance():
    # 0.3 outside, heading in at speed 3 plus a tangential 1.5; rate 2: the normal component
    # becomes -2 (0.3 - 0.005) = -0.59, the tangential one stays
    rate = 2.0
    guard = guard_of(DISC, rate=rate)
    p, e = on_ray(0.9, R + 0.3)
    t = [-e[1], e[0]]
    u = T([-3 * e[0] + 1.5 * t[0], -3 * e[1] + 1.5 * t[1]])
    normal = -rate * (0.3 - DISC_MARGIN)
    want = [normal * e[0] + 1.5 * t[0], normal * e[1] + 1.5 * t[1]]
    assert normal == pytest.approx(-0.59)
    assert guard(T(p), u)[0].tolist() == pytest.approx(want, abs=1e-12)


def test_disc_velocity_into_it_far_away_is_untouched():
    # 2.0 outside, speed 3 straight at it: 3 < rate (2.0 - 0.005) = 3.99, so u is left exactly
    guard = guard_of(DISC, rate=2.0)
    p, e = on_ray(-2.0, R + 2.0)
    u = T([-3 * e[0], -3 * e[1]])
    assert torch.equal(guard(T(p), u), u)
    # the same speed 0.3 outside is cut
    p, e = on_ray(-2.0, R + 0.3)
    assert not torch.equal(guard(T(p), u), u)


def test_disc_velocity_away_from_it_is_untouched_even_at_the_surface():
    guard = guard_of(DISC, rate=2.0)
    p, e = on_ray(2.5, R + 0.01)  # just outside the 0.005 shell
    u = T([5 * e[0], 5 * e[1]], [-e[1], e[0]])  # straight out; tangential
    x = T(p, p)
    assert torch.equal(guard(x, u), u)


def test_disc_inside_the_shell_pushes_out():
    # 0.1 inside with u = 0: the bound n . u >= -2 (-0.1 - 0.005) = 0.21 pushes out along n
    guard = guard_of(DISC, rate=2.0)
    p, e = on_ray(0.3, R - 0.1)
    got = guard(T(p), T([0.0, 0.0]))[0].tolist()
    assert got == pytest.approx([0.21 * e[0], 0.21 * e[1]], abs=1e-12)


def test_disc_euler_steps_at_rate_dt_one_half_halve_the_gap_and_never_enter():
    # straight in at speed 5 with rate dt = 1/2: each Euler step moves exactly
    # rate dt (dist - margin) inwards, so dist - margin = 0.3 * 2^-k and the point stays outside
    dt, rate = 0.05, 10.0
    guard = guard_of(DISC, rate=rate)
    p, e = on_ray(0.9, R + 0.3 + DISC_MARGIN)
    x = T(p)
    for k in range(1, 41):
        u = T([-5 * e[0], -5 * e[1]])
        x = x + dt * guard(x, u)
        gap = math.hypot(x[0, 0].item() - CX, x[0, 1].item() - CY) - R - DISC_MARGIN
        assert gap == pytest.approx(0.3 * 0.5 ** k, rel=1e-9, abs=1e-15)
    assert gap > 0


def _disc_by_hand(x):
    rel = x - T([-1.0, 1.0])
    r = rel.norm(dim=1, keepdim=True)
    return r[:, 0] - 0.7, rel / r, 0.007


def _box_by_hand(x):  # outward normal of the nearest face (the largest gap; no ties at random x)
    gaps = torch.stack([0.5 - x[:, 0], x[:, 0] - 1.5, -2 - x[:, 1], x[:, 1] - 0.0], 1)
    g, k = gaps.max(1)
    normals = T([-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0])
    return g, normals[k], 0.01


@pytest.mark.parametrize("obstacle, by_hand", [
    ("{ball: {center: {x: -1, y: 1}, radius: 0.7}}", _disc_by_hand),
    ("{box: {lower: {x: 0.5, y: -2}, upper: {x: 1.5, y: 0}}}", _box_by_hand),
])
def test_guard_bound_holds_for_random_states_and_untouched_where_it_already_held(obstacle, by_hand):
    # every output meets n . u' >= -rate (dist - margin) (dist, n, margin computed here by
    # hand), rows that met it already come back bit for bit, and the others only change along n
    rate = 3.0
    guard = guard_of(integrator(f"[{obstacle}]"), rate)
    gen = torch.Generator().manual_seed(0)
    x = -3 + 6 * torch.rand(4000, 2, generator=gen, dtype=torch.float64)
    u = 4 * torch.randn(4000, 2, generator=gen, dtype=torch.float64)
    dist, n, margin = by_hand(x)
    out = guard(x, u)
    slack = (n * out).sum(1) + rate * (dist - margin)
    assert bool((slack >= -1e-12).all())
    before = (n * u).sum(1) + rate * (dist - margin) >= 0
    assert 0 < int(before.sum()) < len(x)  # both kinds of rows occur
    assert torch.equal(out[before], u[before])
    fixed = ~before
    assert slack[fixed].abs().max().item() < 1e-12  # cut to the bound exactly, not beyond
    tangent = torch.stack([-n[:, 1], n[:, 0]], 1)
    torch.testing.assert_close((tangent * out).sum(1)[fixed], (tangent * u).sum(1)[fixed],
                               rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- a unicycle
UNICYCLE = """
states: [x, y, theta]
controls: [v, omega]
dynamics: {inputs: {v: [cos(theta), sin(theta), 0], omega: [0, 0, 1]}}
domain: {box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}, periodic: [theta]}
obstacles: [{ball: {center: {x: 0, y: 1.8}, radius: 0.6}}]
target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}
horizon: 1
dt: 0.1
"""


@pytest.mark.parametrize("theta, v, want_v", [
    (math.pi / 2, 2.0, 1.94),  # straight at the disc: n . xdot = -v, limited to -10 (0.2 - 0.006)
    (math.pi / 6, 6.0, 3.88),  # obliquely: n . xdot = -v sin(pi/6), so v' = 1.94 / sin(pi/6)
    (math.pi / 6, 3.0, 3.0),   # obliquely, slowly enough: untouched
    (-math.pi / 2, 9.0, 9.0),  # away from it
    (0.0, 9.0, 9.0),           # along the surface: G^T n = 0, nothing to do and no NaN
])
def test_unicycle_only_the_speed_is_limited_and_the_turn_rate_kept(theta, v, want_v):
    # (0, 1.0) is 0.2 below the disc at (0, 1.8) of radius 0.6 (outward normal (0, -1));
    # G^T n = (-sin theta, 0), so the least-norm correction changes v alone
    guard = guard_of(UNICYCLE, rate=10.0)
    out = guard(T([0.0, 1.0, theta]), T([v, 0.7]))
    assert out[0].tolist() == pytest.approx([want_v, 0.7], abs=1e-12)


def test_unicycle_nearly_tangent_inside_the_shell_gets_no_huge_speed():
    # on the surface (inside the 0.006 shell, so the bound asks for an outward push) heading
    # 1e-7 off the tangent: |G^T n|^2 = sin^2(1e-7) = 1e-14, and dividing by it would give
    # |v'| ~ 1e5; the speed cannot push out along n, so u must stay finite and as it was
    guard = guard_of(UNICYCLE, rate=10.0)
    out = guard(T([0.0, 1.2, 1e-7]), T([9.0, 0.7]))
    assert bool(torch.isfinite(out).all())
    assert out[0].tolist() == pytest.approx([9.0, 0.7], abs=1e-6)


def test_float32_in_float32_out():
    guard = guard_of(UNICYCLE, rate=10.0)
    out = guard(torch.tensor([[0.0, 1.0, math.pi / 2]]), torch.tensor([[2.0, 0.7]]))
    assert out.dtype == torch.float32
    assert out[0].tolist() == pytest.approx([1.94, 0.7], abs=1e-6)


# ---------------------------------------------------------------------------- a box
BOX = integrator("[{box: {lower: {x: 0.5, y: -2.0}, upper: {x: 1.0, y: 0.0}}}]")
BOX_MARGIN = 0.01 * 0.5  # 1% of the shortest side


@pytest.mark.parametrize("point, dist, normal", [
    ((0.3, -1.0), 0.2, (-1.0, 0.0)),    # left of the face x = 0.5
    ((1.25, -1.5), 0.25, (1.0, 0.0)),   # right of x = 1.0
    ((0.7, 0.1), 0.1, (0.0, 1.0)),      # above y = 0
    ((0.9, -2.4), 0.4, (0.0, -1.0)),    # below y = -2
    ((0.6, -1.0), -0.1, (-1.0, 0.0)),   # inside, nearest the face x = 0.5
    ((0.75, -0.05), -0.05, (0.0, 1.0)),  # inside, nearest y = 0
    ((0.95, -1.0), -0.05, (1.0, 0.0)),  # inside, nearest x = 1.0
])
def test_box_distance_and_normal_of_the_nearest_face(point, dist, normal):
    guard = guard_of(BOX, rate=1.0)
    got_dist, got_n = guard._distance_normal(guard.obstacles[0], T(point))
    assert got_dist.item() == pytest.approx(dist, abs=1e-12)
    assert got_n[0].tolist() == list(normal)


def test_box_margin_is_its_share_of_the_shortest_side():
    guard = guard_of(BOX, rate=1.0)
    assert guard.margin[id(guard.obstacles[0])] == pytest.approx(0.005, abs=1e-15)
    problem = load_problem_text(BOX)  # by default BOX_GUARD_MARGIN (5%): a box's corners need the room
    default = ObstacleGuard(problem, compile_system(problem), rate=1.0)
    assert BOX_GUARD_MARGIN == 0.05 and default.margin[id(default.obstacles[0])] == pytest.approx(0.025, abs=1e-15)


def test_box_velocity_into_a_face_is_cut_and_the_parallel_part_kept():
    rate = 2.0
    guard = guard_of(BOX, rate=rate)
    x = T([0.3, -1.0], [0.7, 0.1], [-2.5, -1.0], [0.3, -1.0], [0.7, 0.1])
    u = T([3.0, 0.4], [0.5, -3.0], [3.0, 0.4], [-3.0, 0.4], [0.5, 3.0])
    want = [[rate * (0.2 - BOX_MARGIN), 0.4],   # near the face x = 0.5, heading +x: cut
            [0.5, -rate * (0.1 - BOX_MARGIN)],  # near y = 0, heading -y: cut
            [3.0, 0.4],                         # 3.0 from it: 3 < 2 (3 - 0.005), untouched
            [-3.0, 0.4],                        # near, heading away: untouched
            [0.5, 3.0]]
    got = guard(x, u)
    torch.testing.assert_close(got, T(*want), rtol=0, atol=1e-12)
    assert torch.equal(got[2:], u[2:])


def test_box_inside_pushes_out_through_the_nearest_face():
    guard = guard_of(BOX, rate=2.0)
    got = guard(T([0.6, -1.0]), T([0.0, 0.0]))
    assert got[0].tolist() == pytest.approx([-2.0 * (0.1 + BOX_MARGIN), 0.0], abs=1e-12)


# ---------------------------------------------------------------------------- periodic images
# y periodic on [-pi, pi): the disc at (0, 3) of radius 0.5 reaches across the seam, and a point
# at y = -2.8 is near its image at y = 3 - 2 pi
PERIODIC = dict(y_box="[-pi, pi]", periodic=", periodic: [y]")
P_DISC = "[{ball: {center: {x: 0, y: 3.0}, radius: 0.5}}]"
POINT = (0.4, -2.8)
REL = (0.4, -2.8 + 2 * math.pi - 3.0)  # the point minus the nearest image of the centre
REL_NORM = math.hypot(*REL)
TWO_PI = 2 * math.pi


@pytest.mark.parametrize("point, rel", [
    (POINT, REL),                                   # across the seam, 5.8 away unwrapped
    ((POINT[0], POINT[1] + TWO_PI), REL),           # the same point unwrapped one period up
    ((0.4, 2.5), (0.4, -0.5)),                      # directly below the centre
    ((0.4, 2.5 - TWO_PI), (0.4, -0.5)),             # ... one period down
    ((0.0, 3.0 - math.pi + 0.1), (0.0, -(math.pi - 0.1))),  # just under half a period below
    ((0.0, 3.0 - math.pi - 0.1), (0.0, math.pi - 0.1)),     # just over: nearer the image above
])
def test_periodic_disc_uses_the_nearest_image_of_the_centre(point, rel):
    guard = guard_of(integrator(P_DISC, **PERIODIC), rate=1.0)
    dist, n = guard._distance_normal(guard.obstacles[0], T(point))
    norm = math.hypot(*rel)
    assert dist.item() == pytest.approx(norm - 0.5, abs=1e-12)
    assert n[0].tolist() == pytest.approx([rel[0] / norm, rel[1] / norm], abs=1e-12)


def test_periodic_disc_is_guarded_across_the_seam_and_the_image_like_the_point():
    rate = 2.0
    guard = guard_of(integrator(P_DISC, **PERIODIC), rate=rate)
    e = (REL[0] / REL_NORM, REL[1] / REL_NORM)
    u = T([-3 * e[0], -3 * e[1]])  # straight at the image of the disc
    keep = rate * (REL_NORM - 0.5 - 0.005)
    want = [-keep * e[0], -keep * e[1]]
    # the point, and the same point unwrapped one period up and down
    for p in (POINT, (POINT[0], POINT[1] + TWO_PI), (POINT[0], POINT[1] - TWO_PI)):
        assert guard(T(p), u)[0].tolist() == pytest.approx(want, abs=1e-9)
    # without the periodic coordinate that disc is far from the point and u is left alone
    flat = guard_of(integrator(P_DISC, y_box="[-pi, pi]"), rate=rate)
    assert torch.equal(flat(T(POINT), u), u)


def test_periodic_disc_inside_through_the_seam_pushes_out():
    # (0, -3.1) is 2 pi - 6.1 = 0.1832 from the centre's image: inside, pushed along +y
    guard = guard_of(integrator(P_DISC, **PERIODIC), rate=2.0)
    depth = 0.5 - (-3.1 + 2 * math.pi - 3.0)
    got = guard(T([0.0, -3.1]), T([0.0, 0.0]))[0].tolist()
    assert got == pytest.approx([0.0, 2.0 * (depth + 0.005)], abs=1e-12)


P_BOX = "[{box: {lower: {x: -0.5, y: 2.9}, upper: {x: 0.5, y: 3.5}}}]"  # across the seam


def test_periodic_box_image_is_an_obstacle_for_the_geometry():
    # the reference the guard should agree with: (0, -3.0) lies in the box's image
    problem = load_problem_text(integrator(P_BOX, **PERIODIC))
    geo = Geometry.from_problem(problem)
    assert geo.in_obstacle(T([0.0, -3.0], [0.0, 3.0], [0.0, 0.0])).tolist() == [True, True, False]


def test_periodic_box_is_guarded_through_its_image():
    # (0, -3.0) is y = 3.283 one period up: inside the box [2.9, 3.5], 0.217 below its top face,
    # so at u = 0 the guard must push it out along +y by rate (0.217 + 0.005)
    guard = guard_of(integrator(P_BOX, **PERIODIC), rate=2.0)
    depth = 3.5 - (-3.0 + 2 * math.pi)
    got = guard(T([0.0, -3.0]), T([0.0, 0.0]))[0].tolist()
    assert got == pytest.approx([0.0, 2.0 * (depth + 0.006)], abs=1e-12)


@pytest.mark.parametrize("obstacle", ["{ball: {center: {x: 0, y: 0}, radius: 0.5}}",
                                      "{box: {lower: {x: -0.5, y: -0.5}, upper: {x: 0.5, y: 0.5}}}"])
def test_the_guard_traces_with_a_dynamic_batch_for_export(obstacle):
    # `diffplan export` traces the guard once and runs it at any batch size; a box's normal once
    # came from an index assignment over arange(len(x)), which pinned the batch to the trace's 3
    from diffplan.stages.export.formats import trace
    from diffplan.stages.export.law import GuardedLaw

    guard = guard_of(integrator(f"[{obstacle}]"), rate=2.0)

    class Towards(torch.nn.Module):  # u = -x: straight at the obstacle from every side
        def forward(self, t, x):
            return -x.to(torch.float64)

    program = trace(GuardedLaw(Towards(), guard), d=2)
    gen = torch.Generator().manual_seed(0)
    for batch in (1, 7, 50):
        x = (torch.rand(batch, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 1.5
        t = torch.zeros(batch, dtype=torch.float32)
        u = program.module()(t, x.float())
        torch.testing.assert_close(u, guard(x.float().double(), -x.float().double()), rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------- near a characteristic point
BOX_UNICYCLE = """
states: [x, y, theta]
controls: [v, omega]
dynamics: {inputs: {v: [cos(theta), sin(theta), 0], omega: [0, 0, 1]}}
domain: {box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}, periodic: [theta]}
obstacles: [{box: {lower: {x: -0.5, y: -1.5}, upper: {x: 0.5, y: 1.5}}}]
target: {gaussian: {mean: [1.5, 0.5, 0], cov: 0.2}}
horizon: 1
dt: 0.1
"""


@pytest.mark.parametrize("theta", [-math.pi / 2 + 0.0017, -math.pi / 2 + 0.05, math.pi / 2 - 0.03, -math.pi / 2 + 0.2])
def test_a_unicycle_heading_along_a_face_inside_the_shell_is_not_flung(theta):
    # 0.024 right of the box's face x = 0.5 (inside the 5% shell of its shortest side, 0.05), heading
    # nearly along the face: G^T n = (cos theta, 0). The old least-norm push, r (margin - dist) / |cos theta|,
    # was 155 at cos theta = 0.0017 (the case a box unicycle's rollout met, 2026-12-24). Now the push is
    # damped there, at most r (margin - dist) / (0.01 |G|_F^2 / m)^(1/2) = 10 r (margin - dist), and the
    # particle is still kept from approaching: n . v' >= 0
    from diffplan.stages.train.controller import GUARD_DAMPING

    rate = 10.0
    problem = load_problem_text(BOX_UNICYCLE)
    guard = ObstacleGuard(problem, compile_system(problem), rate=rate)
    dist, margin = 0.024, BOX_GUARD_MARGIN * 1.0
    x = T([0.5 + dist, -1.3, theta], [0.5 + dist, -1.3, theta])
    u = T([0.0, 0.3], [-2.0, 0.3])  # at rest; and driven towards the face (cos theta v < 0)
    out = guard(x, u)
    push = rate * (margin - dist)
    floor = GUARD_DAMPING * 2 / 2  # |G|_F^2 = cos^2 + sin^2 + 1 = 2, m = 2
    assert bool(((out - u)[:, 0].abs() <= u[:, 0].abs() + push / math.sqrt(floor) + 1e-9).all()), out
    assert torch.equal(out[:, 1], u[:, 1])  # the turn rate untouched
    normal_speed = math.cos(theta) * out[:, 0]  # n = (1, 0, 0)
    assert bool((normal_speed >= -1e-12).all()), normal_speed
    c = abs(math.cos(theta))
    if c * c >= floor:  # where the inputs move along n enough: exactly the bound, as before
        torch.testing.assert_close(normal_speed, torch.full((2,), push, dtype=torch.float64), rtol=0, atol=1e-12)
    else:  # damped: the push is c^2 / floor of the bound's, and far below the old push / c
        torch.testing.assert_close(normal_speed, torch.full((2,), push * c * c / floor, dtype=torch.float64),
                                   rtol=1e-9, atol=1e-12)
        # at rest: |dv| = push c / floor, against the old push / c (155 at c = 0.0017)
        assert float((out - u)[0, 0].abs()) == pytest.approx(push * c / floor, rel=1e-9)
