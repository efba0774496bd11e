"""Control bounds: `controls: {u: [lo, hi]}` and `control_norm` are validated with located errors,
every loaded law delivers the saturated inputs (rollout, export, kl's training rollout), the
rollout says what the bounds cost against the same law unbounded, and the time-rescaling law
(docs/theory.md#bounded-controls) holds: a driftless system stretched by its load follows the
unbounded paths within the bounds.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import TEST_PROBLEMS

from diffplan.errors import ProblemError
from diffplan.problem.loader import load_problem

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.xdist_group("bounds")]

INTEGRATOR = TEST_PROBLEMS / "integrator2d.yaml"
B = 0.1  # |u_i| <= B on integrator2d: T B = 0.1, a tenth of the way from the walls to the target
BETTER = ["forward.particles=1000"]  # a kde law that gets somewhere unbounded (energy ratio 0.23, 0.73 bounded)

UNICYCLE = """
states: [x, y, theta]
controls: {controls}
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]
domain:
  box: {{x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}}
  periodic: [theta]
target: {{gaussian: {{mean: [0, 0, 0], cov: 0.2}}}}
horizon: 5.0
dt: 0.05
"""


def test_bounds_in_every_form(load_text):
    p = load_text(UNICYCLE.format(controls="{v: 2, omega: [-1, 3]}") + "control_norm: 2.5\n")
    assert p.controls == ("v", "omega")
    assert p.bounds.lower == (-2.0, -1.0) and p.bounds.upper == (2.0, 3.0) and p.bounds.norm == 2.5
    assert p.fingerprint("bounds") == {"controls": {"v": [-2.0, 2.0], "omega": [-1.0, 3.0]}, "norm": 2.5}
    assert p.bounds.describe(p.controls) == "|v| <= 2, omega in [-1, 3], |u| <= 2.5"
    free = load_text(UNICYCLE.format(controls="{v: 1, omega: null}"))
    assert free.bounds.lower == (-1.0, -np.inf) and free.bounds.upper == (1.0, np.inf)
    assert load_text(UNICYCLE.format(controls="{v: null, omega: null}")).bounds is None
    assert load_text(UNICYCLE.format(controls="[v, omega]")).bounds is None


@pytest.mark.parametrize("controls, message", [
    ("{v: [1, 2], omega: 1}", "controls.v: the interval must contain 0, got [1, 2]"),
    ("{v: -1, omega: 1}", "controls.v: must be > 0, got -1"),
    ("{v: {a: 1}, omega: 1}", "controls.v: expected [lower, upper] (containing 0), a bound b > 0"),
    ("{v: [2, -2], omega: 1}", "controls.v: lower must be < upper"),
])
def test_bad_bounds_name_file_line_and_field(load_text, controls, message):
    with pytest.raises(ProblemError) as err:
        load_text(UNICYCLE.format(controls=controls))
    assert "problem.yaml:3:" in str(err.value) and message in str(err.value)


def test_bad_norm_is_located(load_text):
    with pytest.raises(ProblemError, match=r"problem.yaml:\d+:\d+: control_norm: must be > 0"):
        load_text(UNICYCLE.format(controls="[v, omega]") + "control_norm: 0\n")


def test_init_writes_the_bounds_back(tmp_path, load_text):
    from diffplan.problem.writer import render_init

    p = load_text(UNICYCLE.format(controls="{v: 2, omega: null}") + "control_norm: 3\n")
    q = load_text(render_init("again", p), name="again.yaml")
    assert q.bounds == p.bounds


def test_saturation_clamps_then_scales_onto_the_norm_ball(load_text):
    from diffplan.stages.train.controller import Saturation

    p = load_text(UNICYCLE.format(controls="{v: 2, omega: [-1, 3]}") + "control_norm: 2.5\n")
    sat = Saturation(p.bounds)
    u = torch.tensor([[1.0, 0.5], [5.0, -4.0], [2.0, 3.0], [0.0, 0.0]], dtype=torch.float64)
    out = sat(u)
    assert torch.allclose(out[0], u[0])  # inside: untouched
    clipped = torch.tensor([2.0, -1.0], dtype=torch.float64)  # |.| = 2.24 <= 2.5: the clamp alone
    assert torch.allclose(out[1], clipped)
    v = torch.tensor([2.0, 3.0], dtype=torch.float64)  # inside the box, |v| = 3.61: onto the ball
    assert torch.allclose(out[2], v * 2.5 / v.norm())
    assert torch.equal(out[3], u[3])
    load = sat.load(u)
    assert load.tolist() == pytest.approx([max(0.5, 0.5, 1.118 / 2.5), max(2.5, 4.0, 6.403 / 2.5),
                                           max(1.0, 1.0, 3.606 / 2.5), 0.0], rel=1e-3)


def test_bounds_change_only_the_keys_that_read_them():
    from diffplan.pipeline.runner import Pipeline

    free = Pipeline(load_problem(INTEGRATOR))
    bounded = Pipeline(load_problem(INTEGRATOR, ["controls={ux: 0.5, uy: 0.5}"]))
    for stage in ("check", "forward", "train"):  # the kde law is computed without them
        assert free.key(stage) == bounded.key(stage), stage
    assert free.key("rollout") != bounded.key("rollout")
    kl = ["train.algorithm=kl"]
    assert (Pipeline(load_problem(INTEGRATOR, kl)).key("train")
            != Pipeline(load_problem(INTEGRATOR, [*kl, "controls={ux: 0.5, uy: 0.5}"])).key("train"))


@pytest.fixture(scope="module")
def bounded(tmp_path_factory):
    """integrator2d's kde law with |u_i| <= B: tight enough that the bounds cost the target."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline

    cache = Cache(tmp_path_factory.mktemp("bounds") / "cache")
    pipe = Pipeline(load_problem(INTEGRATOR, [*BETTER, f"controls={{ux: {B}, uy: {B}}}"]), cache=cache)
    free = Pipeline(load_problem(INTEGRATOR, BETTER), cache=cache)
    return pipe, free


def test_the_rollout_delivers_the_bounds_and_says_what_they_cost(bounded):
    pipe, free = bounded
    art = pipe.get("rollout")
    meta, data = art.meta, pipe.load("rollout")
    m = meta["metrics"]
    # xdot = u: no step moves a coordinate further than the bound times the step (the wall only shortens it)
    step = np.abs(np.diff(data.trajectories.astype(np.float64), axis=0)).max()
    h = float(np.diff(data.times).max())
    assert step <= B * h + 1e-6  # float32 storage
    assert 0 < m["saturated_share"] < 1
    # the unbounded comparison is the plain problem's rollout: same law, same start particles
    assert m["energy_ratio_unbounded"] == pytest.approx(free.rollout()["energy_ratio"], rel=1e-6)
    assert m["energy_ratio"] > 2 * m["energy_ratio_unbounded"]
    load = meta["unbounded"]["control_load_q99"]
    assert load > 1
    warning = meta["bounds_warning"]
    assert "cost the target" in warning
    assert f"horizon {load * 1.0:.3g} (now 1): --set rollout.stretch={load:.3g}" in warning
    c = meta["controls"]
    q = np.asarray(c["quantiles"])
    assert q.shape[1:] == (3, 2) and len(c["t"]) == len(q) and np.all(q[:, 0] <= q[:, 2])
    assert np.asarray(c["max_abs"]).max() > B  # what the law asks: beyond the bounds


def test_the_stretched_law_follows_the_unbounded_paths_within_the_bounds(bounded, tmp_path):
    """xdot = G(x) u: the law pi(t / s, x) / s over s T (`rollout.stretch`) moves along the same paths,
    rk4 arithmetic included, so with s the largest load no input is cut and the end is the unbounded one."""
    from diffplan.pipeline.runner import Pipeline
    from diffplan.stages.rollout.stage import closed_loop, reverse_rollout, rollout_plan

    pipe, free = bounded
    plan = rollout_plan(free.problem, free.load("forward"))
    asked = []
    reverse_rollout(closed_loop(free.system, free.load("train"), lambda t, u: asked.append(float(u.abs().max()))),
                    plan.start, plan.times, geometry=plan.geometry)
    s = 1.01 * max(asked) / B
    assert s > 2  # the bounds would cut the law hard at its own speed
    slow = Pipeline(load_problem(INTEGRATOR, [*BETTER, f"controls={{ux: {B}, uy: {B}}}", f"rollout.stretch={s}"]),
                    cache=pipe.cache)
    m = slow.rollout()
    assert m["saturated_share"] == 0
    assert m["energy_ratio"] == pytest.approx(free.rollout()["energy_ratio"], rel=1e-5)
    assert np.abs(slow.load("rollout").terminal - free.load("rollout").terminal).max() < 1e-5
    assert slow.load("rollout").times[-1] == pytest.approx(s * 1.0)
    # the file maps t -> t / s, divides by s and saturates too
    import onnxruntime as ort

    side = slow.export(tmp_path / "slow.onnx")
    assert side["stretch"] == s and side["parity"]["error"] < 1e-4
    assert side["bounds"] == {"controls": {"ux": [-B, B], "uy": [-B, B]}, "norm": None}
    assert json.loads((tmp_path / "slow.onnx.json").read_text())["bounds"] == side["bounds"]
    gen = np.random.default_rng(0)
    x = gen.uniform(-1, 1, (500, 2)).astype(np.float32)
    t = gen.uniform(0, s, 500).astype(np.float32)
    u = ort.InferenceSession(str(tmp_path / "slow.onnx")).run(None, {"t": t, "x": x})[0]
    assert np.abs(u).max() <= B + 1e-6
    t[:] = np.float32(0.999 * s)  # near the end the law asks more than s B: cut to the bounds
    assert np.abs(ort.InferenceSession(str(tmp_path / "slow.onnx")).run(None, {"t": t, "x": x})[0]).max() > 0.99 * B


def test_stretch_needs_a_driftless_system(load_text):
    text = (TEST_PROBLEMS / "damped_oscillator.yaml").read_text() + "\nrollout: {stretch: 2}\n"  # xdot = A x + B u
    with pytest.raises(ProblemError, match=r"rollout.stretch: slows the law down along the same paths"):
        load_text(text)
    assert "stretch" not in load_text(UNICYCLE.format(controls="[v, omega]")).fingerprint("rollout")


def test_the_report_carries_the_bounds(bounded):
    pipe, _ = bounded
    report = pipe.report()
    html = report.read_text()
    assert "control bounds" in html and f"|ux| &lt;= {B:g}" in html and "Control bounds" in html
    assert (report.parent / "controls.png").exists()


def test_kl_trains_through_the_saturation(tmp_path):
    from diffplan.numerics.system import compile_system
    from diffplan.pipeline.runner import Pipeline
    from diffplan.stages.train.kl import KLTrainer

    problem = load_problem(INTEGRATOR, ["train.algorithm=kl", "controls={ux: 0.3, uy: [-0.1, 0.2]}"])
    pipe = Pipeline(problem)
    from diffplan.pipeline.cache import Cache

    pipe.cache = Cache(tmp_path / "cache")
    trainer = KLTrainer(problem, compile_system(problem), pipe.load("forward"), torch.nn.Linear(1, 1),
                        dtype=torch.float64)
    z0 = torch.zeros(4, 2, dtype=torch.float64)
    end = trainer.rollout(z0, policy=lambda k, z: torch.full_like(z, 100.0))[-1]
    T = trainer.setup.steps * trainer.setup.dt
    # pushed at the bounds the whole way: 0.3 T and 0.2 T (T = 1: inside the walls at 1)
    assert end[:, 0].tolist() == pytest.approx([0.3 * T] * 4)
    assert end[:, 1].tolist() == pytest.approx([0.2 * T] * 4)


def test_a_sign_the_bounds_rule_out_is_named_and_no_stretch_is_offered(bounded, load_text):
    """ux in [0, 1]: no slow-down makes a request ux < 0 deliverable, so the load there is infinite and
    the warning names the sign (and Algorithm 1) instead of a stretch, which would be wrong."""
    from diffplan.pipeline.runner import Pipeline
    from diffplan.stages.train.controller import Saturation

    sat = Saturation(load_text(UNICYCLE.format(controls="{v: [0, 1.5], omega: 3}")).bounds)
    u = torch.tensor([[-0.1, 0.0], [1.0, -1.5], [3.0, 0.0]], dtype=torch.float64)
    assert sat.load(u).tolist() == [float("inf"), pytest.approx(2 / 3), 2.0]
    assert sat.forbidden(u).tolist() == [[True, False], [False, False], [False, False]]
    _, free = bounded
    one = Pipeline(load_problem(INTEGRATOR, [*BETTER, "controls={ux: [0, 1], uy: 1}"]), cache=free.cache)
    art = one.get("rollout")
    m = art.meta["metrics"]
    assert 0.05 < m["control_forbidden_share"] < 0.95
    assert art.meta["unbounded"]["control_load_q99"] is None  # inf, written as null
    warning = art.meta["bounds_warning"]
    assert "a sign the bounds rule out (ux < 0 at" in warning and "train.algorithm=kl" in warning
    assert "rollout.stretch" not in warning
