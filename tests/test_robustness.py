"""Robustness: the perturbed rollout against known answers (no perturbation is the rollout, a
zero-order hold and a gain error on xdot = u, Brownian process noise, sensor noise through a held
law, a parameter error), located errors in `robustness.combined`, and the stage's sweep: every
series from none to where it breaks, its verdicts, the CLI, the report and the export's rate.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import TEST_PROBLEMS

from diffplan.errors import ProblemError
from diffplan.problem.loader import load_problem
from diffplan.stages.robustness.perturb import Perturbation, perturbed_plant, perturbed_rollout
from diffplan.stages.train.controller import Controller

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.xdist_group("robustness")]

INTEGRATOR = TEST_PROBLEMS / "integrator2d.yaml"

LINE = """
states: [x]
controls: [u]
parameters: {{k: 2}}
dynamics: {{inputs: {{u: [k]}}}}
domain: {{unbounded: true}}
target: {{gaussian: {{mean: [0], cov: 0.1}}}}
noise: {{gaussian: {{mean: [0], cov: 1}}}}
horizon: {T}
dt: 0.05
"""


class Law(Controller):
    def __init__(self, f):
        self.f = f

    def evaluate(self, t, x):
        return self.f(t, x)


def _line(load_text, T=1.0):
    from diffplan.numerics.system import compile_system

    p = load_text(LINE.format(T=T))
    return p, compile_system(p)


def test_no_perturbation_is_the_rollout(tmp_path):
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.stages.rollout.stage import closed_loop, reverse_rollout, rollout_plan

    pipe = Pipeline(load_problem(INTEGRATOR, ["rollout.particles=100"]), cache=Cache(tmp_path / "cache"))
    ctrl = pipe.load("train")
    plan = rollout_plan(pipe.problem, pipe.load("forward"))
    ref = reverse_rollout(closed_loop(pipe.system, ctrl), plan.start, plan.times, geometry=plan.geometry)
    res = perturbed_rollout(pipe.problem, pipe.system, ctrl, plan.start, plan.times, Perturbation(), seed=0,
                            geometry=plan.geometry)
    assert torch.equal(res.terminal, ref.terminal)
    assert res.evaluations == 4 * (len(plan.times) - 1)  # rk4: four stages a step


PLANE_BOX = """
states: [x, y]
controls: [u1, u2]
dynamics: {inputs: {u1: [1, 0], u2: [0, 1]}}
domain: {box: {x: [-3, 3], y: [-3, 3]}}
obstacles:
  - {box: {lower: {x: 0.3, y: 0.3}, upper: {x: 0.6, y: 0.6}}}
target: {gaussian: {mean: [0, 1], cov: 0.1}}
noise: {uniform: {}}
horizon: 1.0
dt: 1.0
"""


def test_a_perturbed_step_round_an_obstacle_is_retaken_as_the_rollouts(load_text):
    # a quarter turn per step about the origin: rk4's chord from (1, 0) cuts the box inside the unit
    # circle, the flow does not (tests/test_rollout.py); unperturbed, the sweep's rollout is the rollout's
    from diffplan.geometry.free_set import Geometry
    from diffplan.numerics.system import compile_system
    from diffplan.stages.rollout.stage import closed_loop, reverse_rollout

    p = load_text(PLANE_BOX)
    geo = Geometry.from_problem(p)
    spin = Law(lambda t, x: (torch.pi / 2) * torch.stack([-x[:, 1], x[:, 0]], 1))
    x0 = torch.tensor([[1.0, 0.0]] + [[2.0, 0.0]] * 15, dtype=torch.float64)
    times = np.array([0.0, 1.0])
    system = compile_system(p)
    res = perturbed_rollout(p, system, spin, x0, times, Perturbation(), seed=0, geometry=geo)
    ref = reverse_rollout(closed_loop(system, spin), x0, times, geometry=geo)
    assert torch.equal(res.terminal, ref.terminal) and res.crossings.tolist() == [0] * 16
    assert res.retaken == 1 and torch.allclose(res.terminal[0], torch.tensor([0.0, 1.0], dtype=torch.float64),
                                               atol=1e-3)
    # process noise is added after the retaken step, reflected from where the step ended
    noisy = perturbed_rollout(p, system, spin, x0, times, Perturbation(process_noise=0.01), seed=0, geometry=geo)
    assert noisy.retaken == 1 and noisy.crossings.tolist() == [0] * 16
    assert 0 < float((noisy.terminal[0] - res.terminal[0]).norm()) < 0.05
    # a plant that moves at half speed (a gain error): the chord of a half-quarter turn (to 45 degrees)
    # misses the box, nothing to retake
    slow = perturbed_rollout(p, system, spin, x0, times, Perturbation(gains=(("u1", -0.5), ("u2", -0.5))), seed=0,
                             geometry=geo)
    assert slow.retaken == 0 and slow.crossings.tolist() == [0] * 16
    # a held input straight through the box: each level's substeps (of the held input, the particle's
    # own) enter too, so it is put back, as without the retake; 399 particles far off pay for the budget
    push = Law(lambda t, x: torch.tensor([[1.0, 0.0]], dtype=x.dtype).expand_as(x))
    x0 = torch.cat([torch.tensor([[0.0, 0.45]]), torch.full((399, 2), -2.5)]).double()
    held = perturbed_rollout(p, system, push, x0, times, Perturbation(control_rate=1.0), seed=0, geometry=geo)
    assert held.crossings.tolist() == [1] + [0] * 399 and held.retaken == 3  # levels of 4, 16 and 64
    assert not geo.in_obstacle(held.terminal).any()


def test_zero_order_hold_and_gain_error_on_a_line(load_text):
    """xdot = k u, u = -x held at rate r: each tick multiplies x by (1 - k / r), whatever the grid."""
    p, system = _line(load_text)
    times = np.linspace(0.0, 1.0, 21)
    x0 = torch.linspace(-2, 2, 9, dtype=torch.float64).unsqueeze(1)
    law = Law(lambda t, x: -x)
    for rate in (40.0, 20.0, 8.0):  # finer than the grid, the grid's, coarser
        res = perturbed_rollout(p, system, law, x0, times, Perturbation(control_rate=rate), seed=0)
        assert torch.allclose(res.terminal, x0 * (1 - 2 / rate) ** round(rate), atol=1e-12)
        assert res.evaluations == round(rate)
    gain = perturbed_rollout(p, system, Law(lambda t, x: torch.ones_like(x)), x0, times,
                             Perturbation(gains=(("u", -0.25),)), seed=0)
    assert torch.allclose(gain.terminal, x0 + 2 * 0.75 * 1.0, atol=1e-12)


def test_process_noise_is_brownian(load_text):
    p, system = _line(load_text, T=2.0)
    times = np.linspace(0.0, 2.0, 41)
    x0 = torch.zeros(20000, 1, dtype=torch.float64)
    res = perturbed_rollout(p, system, Law(lambda t, x: torch.zeros_like(x)), x0, times,
                            Perturbation(process_noise=0.3), seed=5)
    var = float(res.terminal.var())
    assert var == pytest.approx(0.09 * 2.0, rel=0.05)  # sigma^2 t; the estimate's sd is 1%
    again = perturbed_rollout(p, system, Law(lambda t, x: torch.zeros_like(x)), x0, times,
                              Perturbation(process_noise=0.3), seed=5)
    assert torch.equal(res.terminal, again.terminal)  # seeded


def test_sensor_noise_through_a_held_law(load_text):
    """x_{n+1} = x_n - k h (x_n + s v_n): stationary variance (k h s)^2 / (1 - (1 - k h)^2)."""
    p, system = _line(load_text, T=10.0)
    h, s = 0.05, 0.4
    times = np.linspace(0.0, 10.0, 201)
    x0 = torch.zeros(20000, 1, dtype=torch.float64)
    res = perturbed_rollout(p, system, Law(lambda t, x: -x), x0, times,
                            Perturbation(control_rate=1 / h, sensor_noise=s), seed=1)
    a = 1 - 2 * h
    assert float(res.terminal.var()) == pytest.approx((2 * h * s) ** 2 / (1 - a * a), rel=0.05)


def test_a_parameter_error_moves_the_plant_only(load_text):
    p, system = _line(load_text)
    plant = perturbed_plant(p, system, Perturbation(parameters=(("k", 0.1),)))
    x, u = torch.ones(3, 1, dtype=torch.float64), torch.full((3, 1), 0.5, dtype=torch.float64)
    assert torch.allclose(plant.velocity(x, u), torch.full((3, 1), 2.2 * 0.5, dtype=torch.float64))
    assert torch.allclose(system.velocity(x, u), torch.full((3, 1), 1.0, dtype=torch.float64))


def test_only_the_parameters_in_the_dynamics_get_a_series(load_text):
    """A parameter used as a number alone (here a bound of the domain) does not change the plant: a
    series of it was rows of one figure, each a whole perturbed rollout."""
    from diffplan.stages.robustness.perturb import dynamics_parameters
    from diffplan.stages.robustness.stage import sweep_plan

    text = LINE.format(T=1.0).replace("parameters: {k: 2}", "parameters: {k: 2, L: 3}").replace(
        "domain: {unbounded: true}", "domain: {box: {x: [-L, L]}}").replace(
        "noise: {gaussian: {mean: [0], cov: 1}}", "")
    p = load_text(text)
    assert dynamics_parameters(p) == ("k",)
    names = {(kind, name) for kind, name, _ in sweep_plan(p, np.zeros((10, 1)))}
    assert ("parameter", "k") in names and ("parameter", "L") not in names


@pytest.mark.parametrize("entry, message", [
    ("gain.w=0.1", "`gain.w`: expected gain.<name> with a name among u"),
    ("parameter.r=0.1", "`parameter.r`: expected parameter.<name> with a name among k"),
    ("wobble=3", "expected kind=size with kind one of control_rate"),
    ("process_noise=-1", "`process_noise` takes a size >= 0"),
])
def test_combined_entries_are_checked_where_written(load_text, entry, message):
    text = LINE.format(T=1.0) + f"robustness:\n  combined: [control_rate=10, {entry}]\n"
    with pytest.raises(ProblemError) as err:
        load_text(text)
    assert "robustness.combined[1]" in str(err.value) and message in str(err.value)
    assert "problem.yaml:12:" in str(err.value)


SWEEP = ["rollout.particles=200", "robustness.particles=100", "robustness.control_rates=[20, 5]",
         "robustness.process_noise=[0.05, 0.2]", "robustness.sensor_noise=[0.05]", "robustness.gain_error=[-0.2]",
         "robustness.extend=2", "robustness.combined=[control_rate=10, process_noise=0.05, gain.ux=0.1]"]


def _diffplan(*args, cwd):
    env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "200"}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    return subprocess.run([sys.executable, "-m", "diffplan", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    work = tmp_path_factory.mktemp("robust")
    sets = [a for s in SWEEP for a in ("--set", s)]
    run = _diffplan("robustness", str(INTEGRATOR), *sets, "--json", "--cache-dir", str(work / "cache"), cwd=work)
    assert run.returncode == 0, run.stderr
    return work, sets, json.loads(run.stdout)


def test_every_series_runs_from_none_to_where_it_breaks(sweep):
    _, _, out = sweep
    rows, series = out["rows"], out["series"]
    assert rows[0]["kind"] == "none"
    base = rows[0]["energy_ratio"]
    tol, breaks = out["tolerance"] * base, out["breaks"]
    kinds = [(s["kind"], s["name"]) for s in series]
    assert kinds == [("control_rate", ""), ("process_noise", ""), ("sensor_noise", ""), ("gain", "ux"),
                     ("gain", "uy")]
    for s in series:
        these = [r for r in rows if (r["kind"], r["name"]) == (s["kind"], s["name"])]
        listed = {"control_rate": 2, "process_noise": 2, "sensor_noise": 1, "gain": 1}[s["kind"]]
        # extended until it breaks, at most robustness.extend more
        assert listed <= len(these) <= listed + 2
        if len(these) < listed + 2:
            assert these[-1]["energy_ratio"] >= breaks
        first_break = next((r["size"] for r in these if r["energy_ratio"] >= breaks), None)
        assert s["breaks_at"] == first_break
        within = [r["size"] for r in these]
        ok = next((i for i, r in enumerate(these) if not (r["energy_ratio"] <= tol and r["put_back"] <= 0.01)),
                  len(these))
        assert s["tolerated"] == (within[ok - 1] if ok else None)
    sizes = [r["size"] for r in rows if r["kind"] == "process_noise"]
    assert sizes[:3] == [0.05, 0.2, 0.4]  # listed, then doubled
    rates = [r["size"] for r in rows if r["kind"] == "control_rate"]
    assert rates[:3] == [20.0, 5.0, 2.5]  # listed, then halved
    assert out["recommended_rate"] == series[0]["tolerated"]
    combined = out["combined"]
    assert combined["name"] == "10 Hz hold, process noise 0.05, gain ux +10%"
    assert all(r["put_back"] == 0 for r in rows)  # no obstacles


def test_the_sweep_is_cached_and_its_table_printed(sweep):
    work, sets, _ = sweep
    table = _diffplan("robustness", str(INTEGRATOR), *sets, "--cache-dir", str(work / "cache"), cwd=work)
    assert "robustness cached" in table.stderr  # the draws are seeded: test_process_noise_is_brownian
    assert "recommended control rate" in table.stderr and "gain error ux (-)" in table.stderr
    assert table.stdout.strip().endswith(table.stdout.strip().split("/")[-1])  # the artifact's path on stdout


def test_the_report_and_the_export_carry_the_sweep(sweep):
    work, sets, out = sweep
    run = _diffplan("report", str(INTEGRATOR), *sets, "--set", "report.robustness=true", "--cache-dir",
                    str(work / "cache"), cwd=work)
    assert run.returncode == 0, run.stderr
    page = open(run.stdout.strip().splitlines()[-1]).read()
    assert "<h2>Robustness</h2>" in page and "robustness.png" in page
    assert "running robustness" not in run.stderr  # the sweep came from the cache
    # the export's sidecar takes the rate from the cached sweep (the ONNX file itself: tests/test_bounds.py)
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.stages.export.stage import _control_rate

    pipe = Pipeline(load_problem(INTEGRATOR, SWEEP), cache=Cache(work / "cache"))
    assert _control_rate(pipe)["recommended_hz"] == out["recommended_rate"]
    fresh = Pipeline(load_problem(INTEGRATOR, SWEEP), cache=Cache(work / "empty"))
    assert _control_rate(fresh)["recommended_hz"] is None


def test_the_run_command_skips_the_sweep_unless_the_report_asks():
    from diffplan.pipeline.runner import Pipeline

    pipe = Pipeline(load_problem(INTEGRATOR))
    assert "robustness" not in pipe.needed("report")
    pipe = Pipeline(load_problem(INTEGRATOR, ["report.robustness=true"]))
    assert pipe.needed("report") == ["check", "forward", "train", "rollout", "robustness", "report"]
