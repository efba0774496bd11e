"""The rollout's own diagnostics (docs/theory.md#rollout-diagnostics): an exploding rollout stops
with exit 4 and says what to change, a control-effort jump and particles off the forward cloud
are warned about, and runs that trip nothing keep their numbers."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from diffplan.cli import app
from diffplan.errors import EXIT_NUMERICAL, NumericalError
from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem, load_problem_text
from diffplan.solvers.grids import dense_end_grid, uniform_grid
from diffplan.stages.rollout.diagnose import (
    EFFORT_JUMP,
    EXPLODE_SPANS,
    OUTSIDE_FRACTION,
    RolloutWatch,
    effort_jump,
    effort_warning,
    forward_cloud_warning,
)
from diffplan.stages.rollout.stage import reverse_rollout

pytestmark = pytest.mark.usefixtures("one_thread")

ROOT = Path(__file__).resolve().parents[1]

# The damped oscillator of issue 18, small: the explicit uniform grid diverges in its last step at eps 5e-5
OSCILLATOR = ROOT / "tests" / "problems" / "damped_oscillator.yaml"
SMALL = ["forward.particles=300", "rollout.particles=300", "rollout.target_samples=300", "rollout.eps=5e-5"]

# A point robot on a square, the KDE law, its target a small Gaussian in a corner.
SQUARE = """
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1, 0], v: [0, 1]}}
domain: {box: {x: [-1, 1], y: [-1, 1]}}
target: {gaussian: {mean: [0.5, 0.5], cov: %s}}
noise: {uniform: {}}
horizon: 1.0
dt: 0.05
forward: {particles: 400, snapshots: 11}
train: {algorithm: kde}
rollout: {particles: 300, target_samples: 300, steps: %d}
"""


def rollout(text: str | Path, tmp_path, overrides=()):
    problem = (load_problem(text, list(overrides)) if isinstance(text, Path)
               else load_problem_text(text, overrides=list(overrides)))
    return Pipeline(problem, cache=Cache(tmp_path / "cache"), overrides=list(overrides)).get("rollout").meta


# ------------------------------------------------------------------ exploding
def _watch(times, lower=0.0, upper=1.0):
    return RolloutWatch(lower=np.array([lower]), upper=np.array([upper]), times=times, advice="more rollout.steps")


def test_a_growing_state_is_stopped_when_it_first_lies_explode_spans_outside_the_box():
    # xdot = x from 1: x(t) = e^t leaves [0, 1] by EXPLODE_SPANS widths at t = log(1 + EXPLODE_SPANS)
    times = uniform_grid(6.0, 600, 6.0)
    with pytest.raises(NumericalError) as err:
        reverse_rollout(lambda t, x: (x, x), torch.ones(4, 1, dtype=torch.float64), times, watch=_watch(times))
    t_cross = math.log(1 + EXPLODE_SPANS)
    first = times[times > t_cross][0]
    assert f"diverged at t = {first:.6g} (step {int(round(first / 0.01))} of 600): 4 of 4 particles" in str(err.value)
    assert "try more rollout.steps" in str(err.value)


def test_a_decaying_state_is_not_stopped_and_records_its_effort():
    times = uniform_grid(4.0, 400, 4.0)
    watch = _watch(times)
    reverse_rollout(lambda t, x: (-x, -x), torch.ones(4, 1, dtype=torch.float64), times, watch=watch)
    eff = watch.effort()
    assert eff["explosion"]["max_excess"] == 0.0 and eff["jump"] is None
    # |u| = e^{-t}: the stored series is thinned to blocks of 2 steps, the max of each block its first step's
    assert eff["stride"] == 2 and len(eff["t"]) == 200
    assert eff["max_u"][:3] == pytest.approx(np.exp(-np.array([0.0, 0.02, 0.04]) - 0.005), rel=1e-3)


def test_the_oscillator_on_a_uniform_grid_exits_4_with_the_fix(tmp_path):
    with pytest.raises(NumericalError) as err:
        rollout(OSCILLATOR, tmp_path, SMALL + ["rollout.grid=uniform"])
    msg = str(err.value)
    assert "the rollout diverged at t = 4.99995 (step 500 of 500)" in msg and "spans outside" in msg
    assert "try --set rollout.grid=dense_end" in msg and "a larger rollout.eps (now 5e-05)" in msg


def test_the_oscillator_on_a_dense_end_grid_stays_inside_and_warns_of_nothing(tmp_path, capsys):
    meta = rollout(OSCILLATOR, tmp_path, SMALL)  # the auto grid: dense_end
    eff, cloud = meta["effort_steps"], meta["forward_cloud"]
    assert eff["explosion"]["max_excess"] < 0.05 and eff["worst_ratio"] < 2
    assert cloud["left"] is False and cloud["judged"] == "path"
    assert cloud["fraction"][-1] is None  # at T - eps the forward snapshot is the three Diracs: no density
    assert max(f for f in cloud["fraction"] if f is not None) < OUTSIDE_FRACTION / 2
    assert "warning: rollout" not in capsys.readouterr().err
    split = meta["metrics"]["dirac_fraction"]  # every particle on a Dirac, the split within ~3 sd of 300 draws
    assert sum(split) > 0.99 and split == pytest.approx([0.3, 0.4, 0.3], abs=0.08)


def test_cli_exit_code_4_for_the_exploding_oscillator(tmp_path):
    sets = [a for o in SMALL + ["rollout.grid=uniform"] for a in ("--set", o)]
    res = CliRunner().invoke(app, ["rollout", str(OSCILLATOR), *sets, "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == EXIT_NUMERICAL
    assert "the rollout diverged at t = 4.99995" in res.output and "Traceback" not in res.output


# --------------------------------------------------------------- effort jumps
def test_effort_jump_finds_the_first_spike_and_ignores_a_dirac_like_growth():
    times = np.linspace(0.0, 1.0, 101)
    m = np.ones(100)
    m[60] = 3 * EFFORT_JUMP  # one step 30x its neighbour and the median
    m[80] = 2 * EFFORT_JUMP
    jump = effort_jump(m, times)
    assert jump == {"step": 60, "t": 0.6, "t_end": 0.61, "max_u": 30.0, "ratio": 30.0, "count": 2}
    # |u| ~ 1 / (T - t) on the dense_end grid: grows 1000-fold, but never by much in one step
    grid = dense_end_grid(1.0 - 1e-3, 200, 1.0)
    assert effort_jump(1.0 / (1.0 - grid[:-1]), grid) is None
    assert effort_jump(np.zeros(5), times[:6]) is None  # no control at all: nothing to jump from


def test_a_coarse_last_step_into_a_tight_target_warns_of_an_effort_jump(tmp_path, capsys):
    meta = rollout(SQUARE % (0.001, 10), tmp_path)
    jump = meta["effort_steps"]["jump"]
    assert jump is not None and jump["t_end"] == pytest.approx(1.0) and jump["ratio"] > 2 * EFFORT_JUMP
    err = capsys.readouterr().err
    assert "warning: rollout: the control effort jumps at t = 0.9 (the step to 1)" in err
    assert "try --set rollout.grid=dense_end --set rollout.eps=1e-3 or more rollout.steps (now 10)" in err
    assert effort_warning(meta["effort_steps"]) in err


def test_a_wide_target_on_a_fine_grid_has_no_effort_jump(tmp_path, capsys):
    meta = rollout(SQUARE % (0.05, 20), tmp_path)
    assert meta["effort_steps"]["jump"] is None and meta["effort_steps"]["worst_ratio"] < EFFORT_JUMP / 2
    assert "effort jumps" not in capsys.readouterr().err


# ----------------------------------------------------- leaving the forward cloud
def test_particles_started_off_the_forward_cloud_are_warned_about(tmp_path, capsys):
    # the forward law after a horizon of 0.05 is still the corner blob; p_n fills the square
    meta = rollout(SQUARE % (0.01, 4), tmp_path, ["horizon=0.05", "dt=0.0125", "forward.snapshots=5"])
    cloud = meta["forward_cloud"]
    assert cloud["left"] is True and cloud["worst"] == 0 and cloud["fraction"][0] > 0.25  # 0.52 measured
    err = capsys.readouterr().err
    assert "warning: rollout: at t = 0, " in err and "raise horizon" in err
    assert forward_cloud_warning(cloud) in err


def test_a_rollout_that_follows_the_forward_law_stays_in_its_cloud(tmp_path):
    cloud = rollout(SQUARE % (0.05, 20), tmp_path)["forward_cloud"]
    assert cloud["left"] is False and max(cloud["fraction"]) < OUTSIDE_FRACTION / 2
    assert forward_cloud_warning(cloud) is None
