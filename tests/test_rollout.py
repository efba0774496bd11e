"""Integrators, time grids and reflection counting of the reverse rollout."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import StageError
from diffplan.geometry.free_set import Geometry
from diffplan.geometry.shapes import Ball
from diffplan.solvers import INTEGRATORS, ODE_SCHEMES
from diffplan.solvers.grids import GRIDS, dense_end_grid, uniform_grid
from diffplan.solvers.ode import evaluation_times
from diffplan.stages.rollout.stage import reverse_rollout

pytestmark = pytest.mark.usefixtures("one_thread")  # the bit-for-bit comparisons repeat

FIXED = [n for n in ODE_SCHEMES if INTEGRATORS[n].pair is None]  # the adaptive ones: tests/test_adaptive.py


def _decay(t, x):
    return -x, -x  # xdot = u = -x


def _end_error(integrator: str, steps: int) -> float:
    x0 = torch.ones(1, 1, dtype=torch.float64)
    res = reverse_rollout(_decay, x0, uniform_grid(1.0, steps, 1.0), integrator=integrator)
    return abs(float(res.terminal) - math.exp(-1.0))


@pytest.mark.parametrize("integrator", FIXED)
def test_integrator_order(integrator):
    e1, e2 = _end_error(integrator, 16), _end_error(integrator, 32)
    assert math.log2(e1 / e2) == pytest.approx(INTEGRATORS[integrator].order, abs=0.15)


def test_registry_and_effort_quadrature():
    assert FIXED == ["euler", "heun", "rk4"] and set(GRIDS) == {"uniform", "dense_end"}
    with pytest.raises(StageError, match="unknown integrator 'euler_maruyama'"):  # an SDE step is no ODE scheme
        reverse_rollout(_decay, torch.ones(1, 1), uniform_grid(1.0, 2, 1.0), integrator="euler_maruyama")
    x0 = torch.ones(3, 1, dtype=torch.float64)
    res = reverse_rollout(_decay, x0, uniform_grid(1.0, 20, 1.0), integrator="rk4")
    # int_0^1 |u|^2 dt with u = -e^{-t}
    assert res.effort.numpy() == pytest.approx(np.full(3, (1 - math.exp(-2)) / 2), rel=1e-5)


def test_dense_end_grid_shape():
    g = dense_end_grid(0.999, 100, 1.0)
    assert len(g) == 101 and g[0] == 0.0 and g[-1] == pytest.approx(0.999)
    dt = np.diff(g)
    assert (dt > 0).all() and dt[-1] < dt[0] / 50
    with pytest.raises(StageError, match="rollout.eps"):
        dense_end_grid(1.0, 100, 1.0)


def test_dense_end_grid_resolves_a_dirac_score():
    # forward dX = sqrt(2) dW from a Dirac at 0: p^f_s = N(0, 2 s); the reverse
    # feedback xdot = grad log p^f_{T-t}(x) = -x / (2 (T - t)) gives x(t) = x0 sqrt((T - t) / T)
    T, eps, steps = 1.0, 1e-4, 60
    field = lambda t, x: (-x / (2 * (T - t)), -x / (2 * (T - t)))  # noqa: E731
    x0 = torch.ones(1, 1, dtype=torch.float64)
    exact = math.sqrt(eps / T)
    end = lambda integ, grid: float(reverse_rollout(field, x0, GRIDS[grid](T - eps, steps, T),  # noqa: E731
                                                    integrator=integ).terminal)
    assert abs(end("rk4", "dense_end") - exact) < 1e-3 * exact
    assert abs(end("euler", "uniform") - exact) > 5 * exact  # a uniform Euler grid misses it by ~sqrt(dt)


@pytest.mark.parametrize("integrator", FIXED)
def test_evaluation_times_are_exactly_the_times_the_integrator_asks_for(integrator):
    assert INTEGRATORS[integrator].nodes
    grid = dense_end_grid(1.0 - 1e-4, 40, 1.0)
    asked = []

    def f(t, x):
        asked.append(t)
        return -x, -x

    reverse_rollout(f, torch.ones(2, 1, dtype=torch.float64), grid, integrator=integrator)
    assert set(asked) == set(evaluation_times(grid, INTEGRATORS[integrator]).tolist())  # float-exact


def test_prepared_gramian_controller_equals_the_uncached_one():
    """The LTI law's per-time pieces, computed for the whole grid at once (prepare) and memoised,
    give the same feedback as recomputing the closed form (a fresh matrix exponential) per call,
    and a prepared rollout recomputes nothing."""
    from diffplan.numerics.lti import LTIForwardLaw
    from diffplan.stages.rollout.stage import closed_loop
    from diffplan.stages.train import GramianController

    A = np.array([[0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1]], dtype=float)
    B = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=float)
    T, eps = 5.0, 5e-5
    make = lambda: LTIForwardLaw(A, B, [0.5, 0.5], [[-5, 0, 5, 0], [5, 0, -5, 0]], np.zeros((2, 4, 4)))  # noqa: E731

    class Uncached(GramianController):
        def evaluate(self, t, x):
            self.law._memo.clear()  # every call recomputes e^{-A tau}, Sigma_tau and the precisions
            return super().evaluate(t, x)

    class LTI:
        def velocity(self, x, u):
            return x @ torch.as_tensor(A).T + u @ torch.as_tensor(B).T

    law = make()
    x0 = law.sample(T, 200, torch.Generator().manual_seed(0))
    grid = dense_end_grid(T - eps, 60, T)
    cached = GramianController(law, B, T)
    cached.prepare(evaluation_times(grid, INTEGRATORS["rk4"]))
    n_memo = len(law._memo)
    assert n_memo == len(evaluation_times(grid, INTEGRATORS["rk4"]))
    a = reverse_rollout(closed_loop(LTI(), cached), x0, grid, integrator="rk4")
    assert len(law._memo) == n_memo  # every call was served from the prepared pieces
    b = reverse_rollout(closed_loop(LTI(), Uncached(make(), B, T)), x0, grid, integrator="rk4")
    assert torch.allclose(a.terminal, b.terminal, rtol=0, atol=1e-12)
    for t in (0.0, 2.5, grid[-2], grid[-1]):
        assert torch.equal(cached(t, x0), Uncached(make(), B, T)(t, x0))
    # and it lands on the Diracs: the exact law at T - eps is within ~3 sqrt(2 eps) of them
    diracs = torch.tensor([[-5.0, 0, 5, 0], [5.0, 0, -5, 0]], dtype=torch.float64)
    miss = (a.terminal[:, None] - diracs[None]).norm(dim=2).min(1).values
    assert float(miss.max()) < 0.05


def test_reflection_counts_obstacle_crossings():
    geo = Geometry(2, (-3.0, -3.0), (3.0, 3.0), obstacles=(Ball(dims=(0, 1), center=(0.0, 0.0), radius=0.5),))
    # particles driven straight at a disc: those with |y| < 0.5 hit it, the others pass
    y = torch.tensor([-1.0, -0.2, 0.0, 0.3, 1.0], dtype=torch.float64)
    x0 = torch.stack([torch.full_like(y, -2.0), y], 1)
    push = lambda t, x: (torch.tensor([[1.0, 0.0]], dtype=x.dtype).expand_as(x), x[:, :1] * 0 + 1)  # noqa: E731
    res = reverse_rollout(push, x0, uniform_grid(6.0, 120, 6.0), integrator="euler", geometry=geo,
                          snapshot_index=np.arange(121), n_traj=5)
    hits = res.crossings.numpy()
    assert hits[[0, 4]].tolist() == [0, 0]
    assert (hits[1:4] > 0).all()
    assert not geo.in_obstacle(res.snapshots.reshape(-1, 2)).any()
    # the box stops the two that pass: the right wall reflects them
    assert (res.reflections.numpy()[[0, 4]] > 0).all()
    assert res.trajectories.shape == (121, 5, 2)
    assert res.first_crossings is None  # no start, no first leg
    # with a split (a start's first leg ends there) at t = 1 the particles are still left of the
    # disc: no crossing is the first leg's; at t = 3 the two that graze it have passed, and the one
    # held on it head-on (y = 0, put back at every step) has a third of its crossings behind it
    def split_at(t):
        return reverse_rollout(push, x0, uniform_grid(6.0, 120, 6.0), integrator="euler", geometry=geo, split=t)

    early, mid = split_at(1.0), split_at(3.0)
    assert early.first_crossings.sum() == 0 and torch.equal(early.crossings, res.crossings)
    first, every = mid.first_crossings.tolist(), res.crossings.tolist()
    assert first[:2] + first[3:] == every[:2] + every[3:] and first[1] > 0 and first[3] > 0
    assert 0 < first[2] < every[2]  # 30 of 90 measured


def test_a_step_whose_chord_cuts_an_obstacle_is_retaken_in_substeps_round_it():
    # a fast rotation about the origin, a quarter turn per step, past a box inside the unit circle
    # (its far corner at radius 0.85): the flow from (1, 0) never comes near the box, but rk4's chord
    # of a quarter turn passes through (0.5, 0.5), inside it
    from diffplan.geometry.shapes import Box
    from diffplan.stages.rollout.stage import RETAKE_SUBSTEPS

    geo = Geometry(2, (-3.0, -3.0), (3.0, 3.0), obstacles=(Box(dims=(0, 1), lower=(0.3, 0.3), upper=(0.6, 0.6)),))
    omega = math.pi / 2  # per unit time: a quarter turn in a step of 1

    def spin(t, x):
        v = omega * torch.stack([-x[:, 1], x[:, 0]], 1)
        return v, v

    # the others' chords miss the box; 16 particles make a budget of 4 particle substeps for the one step
    x0 = torch.tensor([[1.0, 0.0]] + [[2.0, 0.0]] * 15, dtype=torch.float64)
    res = reverse_rollout(spin, x0, uniform_grid(1.0, 1, 1.0), integrator="rk4", geometry=geo)
    assert res.crossings.tolist() == [0] * 16  # the substeps went round: nothing put back
    assert res.steps["retaken"] == 1  # only the first particle's step, at the coarsest substeps
    # it followed the rotation: a quarter turn, on the unit circle (rk4 at 4 steps of pi / 8: 3e-4 off;
    # the one step of a quarter turn ends at (0.02, 0.93), and mirrored back from the box elsewhere)
    assert torch.allclose(res.terminal[0], torch.tensor([0.0, 1.0], dtype=torch.float64), atol=1e-3)
    # the one step of the second particle is the plain rk4 step, untouched
    plain = INTEGRATORS["rk4"].step(spin, 0.0, x0[1:], 1.0)[0][0]
    assert torch.equal(res.terminal[1], plain)
    # the effort is the substeps' own: |u|^2 = omega^2 on the unit circle, over a time of 1
    assert abs(float(res.effort[0]) - omega ** 2) < 1e-2  # the one step of dt: 3.4
    # a field straight into the box is put back however fine the substeps: counted, as without them;
    # the 399 others, far from the box, pay for the retake's budget (a quarter of the particle steps)
    push = lambda t, x: (torch.tensor([[1.0, 1.0]], dtype=x.dtype).expand_as(x), x * 0 + 1)  # noqa: E731
    x0 = torch.cat([torch.tensor([[0.1, 0.1]]), torch.full((399, 2), -2.5)]).double()
    into = reverse_rollout(push, x0, uniform_grid(0.5, 1, 0.5), integrator="rk4", geometry=geo)
    assert into.crossings.tolist() == [1] + [0] * 399 and into.steps["retaken"] == len(RETAKE_SUBSTEPS)
    assert not geo.in_obstacle(into.terminal).any()
    # the three levels spent every substep batch a grid of one step has (4 + 16 + 64)
    assert into.steps["retake_budget_left"] == 0.0


def test_the_retake_stops_at_its_budget_and_a_field_into_an_obstacle_ends_as_without_it(monkeypatch):
    # pressed into a box at every step: each retake enters too, so the end and the counts are those of
    # the plain steps, and the retakes stop once they would spend more than RETAKE_BUDGET of the steps
    from diffplan.geometry.shapes import Box
    from diffplan.stages.rollout import stage

    geo = Geometry(2, (-3.0, -3.0), (3.0, 3.0), obstacles=(Box(dims=(0, 1), lower=(0.3, 0.3), upper=(0.6, 0.6)),))
    push = lambda t, x: (torch.tensor([[1.0, 1.0]], dtype=x.dtype).expand_as(x), x * 0 + 1)  # noqa: E731
    x0 = torch.cat([torch.full((5, 2), 0.1), torch.full((35, 2), -2.5)]).double()
    grid = uniform_grid(1.0, 40, 1.0)
    res = reverse_rollout(push, x0, grid, integrator="rk4", geometry=geo)
    monkeypatch.setattr(stage, "RETAKE_SUBSTEPS", ())
    plain = reverse_rollout(push, x0, grid, integrator="rk4", geometry=geo)
    assert torch.equal(res.terminal, plain.terminal) and torch.equal(res.crossings, plain.crossings)
    assert int(res.crossings[0]) >= 10 and plain.steps["retaken"] == 0  # 12 measured
    # 0.25 x 40 steps x 40 particles = 400 particle substeps; the five pressed particles hit together:
    # 5 x 4 + 5 x 16 = 100 a step (5 x 64 more would overspend it), so four steps' hits are retaken twice
    assert res.steps["retaken"] == 4 * 2 * 5 and res.steps["retake_budget_left"] == 0.0


PROBLEM = """
name: toy-rollout
states: [x, y]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0]
    u2: [0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3]}
obstacles:
  - {ball: {center: {x: -1.2, y: 0}, radius: 0.4}}
target:
  gaussian: {mean: [1, 0], cov: 0.05}
noise: {uniform: {}}
horizon: 3.0
dt: 0.05
rollout: {particles: 400, target_samples: 400, trajectories: 5, snapshots: 4}
"""


class _ToController:
    """u = 2 (m - x): contracts everything onto the target mean (a toy feedback)."""

    def __call__(self, t, x):
        return 2.0 * (torch.tensor([1.0, 0.0], dtype=x.dtype) - x)


def test_run_rollout_end_to_end(tmp_path):
    import json

    from diffplan.numerics.system import compile_system
    from diffplan.problem.loader import load_problem_text
    from diffplan.stages.rollout.stage import load_rollout, run_rollout

    p = load_problem_text(PROBLEM, file="toy.yaml")
    meta = run_rollout(p, compile_system(p), _ToController(), None, tmp_path)
    m = meta["metrics"]
    assert json.loads((tmp_path / "metrics.json").read_text()) == m
    # the feedback beats doing nothing, and particles pass the disc only around it
    assert m["energy_ratio"] < 0.2 and m["energy_ratio_plot"] < 0.2 and m["mean_error_ratio"] < 0.2
    assert m["in_target"] > m["in_target_start"]
    assert m["in_obstacle_final"] == 0.0 and m["outside_domain_final"] == 0.0
    assert m["obstacle_crossings"] > 0 and 0 < m["obstacle_crossed_fraction"] < 1
    assert m["effort_mean"] > 0 and m["effort_max"] >= m["effort_mean"]
    r = load_rollout(tmp_path, meta)
    assert r.terminal.shape == (400, 2) and r.terminal.dtype == np.float32
    assert r.trajectories.shape == (len(r.times), 5, 2) and r.times[-1] == pytest.approx(3.0)
    assert r.snapshots.shape == (4, 400, 2) and len(meta["series"]["mean"]) == 4
    # the same seed gives the same artifact
    (tmp_path / "again").mkdir()
    again = run_rollout(p, compile_system(p), _ToController(), None, tmp_path / "again")
    assert again["metrics"] == m


def test_run_rollout_adaptive_with_walls_and_an_obstacle(tmp_path):
    """dopri5 in the stage: its steps capped at horizon / steps (the box and the disc reflect), the
    snapshots at their requested times exactly, the step counts and the wall time in the meta."""
    from diffplan.numerics.system import compile_system
    from diffplan.problem.loader import load_problem_text
    from diffplan.stages.rollout.stage import load_rollout, run_rollout

    p = load_problem_text(PROBLEM, file="toy.yaml", overrides=["rollout.integrator=dopri5", "rollout.handover=0"])
    meta = run_rollout(p, compile_system(p), _ToController(), None, tmp_path)
    m = meta["metrics"]
    assert m["energy_ratio"] < 0.2 and m["in_obstacle_final"] == 0.0 and m["outside_domain_final"] == 0.0
    assert m["obstacle_crossings"] > 0
    assert meta["grid"] == "adaptive" and meta["max_step"] == pytest.approx(3.0 / 60)
    assert meta["dt_max"] <= meta["max_step"] and meta["steps"] >= 60
    assert meta["evaluations"] >= 6 * meta["steps"] and meta["integrate_s"] > 0
    r = load_rollout(tmp_path, meta)
    assert r.snapshot_times.tolist() == np.linspace(0.0, 3.0, 4).tolist() and r.times[-1] == 3.0


@pytest.mark.slow
def test_gramian_rollout_lands_on_the_diracs(tmp_path):
    """docs/theory.md, "LTI systems in closed form": RK4 on the dense_end grid reaches the exact law p^f_eps at T - eps,
    where plain Euler with dt 0.01 stopping one step early misses the Diracs by ~0.35."""
    from diffplan.numerics.system import compile_system
    from diffplan.problem.loader import load_problem
    from diffplan.stages.forward.stage import load_forward, run_forward
    from diffplan.stages.rollout.stage import run_rollout
    from diffplan.stages.train import load_controller, run_train

    root = Path(__file__).resolve().parent.parent
    small = ["forward.particles=300", "rollout.particles=300", "rollout.target_samples=300",
             "rollout.snapshots=3", "rollout.trajectories=0"]

    def median_miss(*over):
        p = load_problem(root / "problems" / "lti_bistable.yaml", small + list(over))
        s = compile_system(p)
        out = tmp_path / str(len(list(tmp_path.iterdir())))
        for d in ("f", "t", "r"):
            (out / d).mkdir(parents=True)
        fd = load_forward(out / "f", run_forward(p, s, out / "f"))
        c = load_controller(out / "t", run_train(p, s, fd, out / "t"), p, s, fd)
        return run_rollout(p, s, c, fd, out / "r")["metrics"], fd, p

    m, fd, p = median_miss("rollout.steps=150")
    # the floor: the exact p^f_eps itself has velocity spread sqrt(2 eps) around each Dirac
    x = fd.lti_law().sample(p.rollout.eps, 4000, torch.Generator().manual_seed(0)).numpy()
    diracs = np.array([[-5.0, 0, 5, 0], [5.0, 0, -5, 0]])
    floor = np.median(np.linalg.norm(x[:, None] - diracs[None], axis=2).min(1))
    assert m["dirac_distance_median"] < 1.15 * floor + 0.005
    assert m["energy_ratio"] < 0.05
    # the shipped eps: at least 99% within dirac_radius = 0.05 of a Dirac, each getting 45-55%
    assert sum(m["dirac_fraction"]) >= 0.99 and all(0.45 <= f <= 0.55 for f in m["dirac_fraction"])
    euler, _, _ = median_miss("rollout.integrator=euler", "rollout.grid=uniform", "rollout.eps=0.01")
    assert euler["dirac_distance_median"] > 0.25


def test_noise_forward_starts_from_the_read_only_forward_cloud_with_no_warning(tmp_path):
    """`noise: forward` on a system with drift: the start is a seeded subsample of the forward
    artifact's terminal cloud, a read-only memory map, taken without torch's warning about a
    non-writable array reaching the user's terminal."""
    import warnings
    from types import SimpleNamespace

    from diffplan.problem.loader import load_problem
    from diffplan.stages.rollout.stage import start_particles

    f = tmp_path / "pendulum.yaml"
    f.write_text("states: [th, w]\ncontrols: [tau]\ndynamics: {drift: [w, -sin(th)], inputs: {tau: [0, 1]}}\n"
                 "domain: {box: {th: [-pi, pi], w: [-4, 4]}, periodic: [th]}\n"
                 "target: {gaussian: {mean: [3, 0], cov: 0.05}}\nhorizon: 2.0\ndt: 0.05\n")
    problem = load_problem(f)
    assert problem.noise.law(problem.domain, None) is None  # the default with drift: noise: forward
    cloud = np.random.default_rng(0).normal(size=(3, 50, 2)).astype(np.float32)
    np.save(tmp_path / "particles.npy", cloud)
    forward = SimpleNamespace(particles=np.load(tmp_path / "particles.npy", mmap_mode="r"), process="system", meta={})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x, source = start_particles(problem, forward, 20, 0, None)
        more, source_more = start_particles(problem, forward, 80, 0, None)
    assert source == "forward_terminal" and source_more == "forward_terminal_resampled"
    last = torch.as_tensor(cloud[-1], dtype=torch.float64)
    assert x.shape == (20, 2) and all(any(torch.equal(r, c) for c in last) for r in x)
    assert len({tuple(r.tolist()) for r in x}) == 20  # without replacement
    assert more.shape == (80, 2)
