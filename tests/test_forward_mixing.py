"""Does the forward law reach p_n (docs/theory.md#does-the-forward-law-reach-p_n): the forward
stage measures the energy ratio of p^f_T to p_n, warns with a horizon that mixes, and is
deterministic; the warning never changes the exit code."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from diffplan.cli import app
from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem, load_problem_text
from diffplan.stages.forward.mixing import (
    MIXING_PARTICLES,
    MIXING_THRESHOLD,
    mixing_snapshots,
    mixing_threshold,
    mixing_warning,
    suggest_horizon,
)
from diffplan.stages.forward.stage import run_forward

pytestmark = pytest.mark.usefixtures("one_thread")

ROOT = Path(__file__).resolve().parents[1]
ROOM = ROOT / "tests" / "problems" / "room_walls.yaml"

SQUARE = """
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1, 0], v: [0, 1]}}
domain: {box: {x: [-1, 1], y: [-1, 1]}}
target: {gaussian: {mean: [0.5, 0.5], cov: 0.02}}
noise: {uniform: {}}
horizon: %s
dt: 0.02
forward: {particles: 500, snapshots: 6, substeps: 1, spacing: uniform}
train: {algorithm: kde}
"""


# two modes side by side in x: the target's x marginal is already spread over the box
BIMODAL = """
states: [x, y]
controls: [ux, uy]
dynamics: {inputs: {ux: [1, 0], uy: [0, 1]}}
domain: {box: {x: [-2, 2], y: [-2, 2]}}
target: {mixture: [{weight: 0.5, mean: [-1, 0], cov: 0.05}, {weight: 0.5, mean: [1, 0.5], cov: 0.05}]}
noise: {uniform: {}}
horizon: 5.0
dt: 0.05
forward: {particles: 600, snapshots: 6, substeps: 1, spacing: uniform, seed: 30}
train: {algorithm: kde}
"""


def forward(problem, tmp_path, name="f"):
    return run_forward(problem, compile_system(problem), tmp_path / name)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """The under-mixed room at horizon 5, its meta and what it printed."""
    problem = load_problem(ROOM, overrides=["forward.particles=500"])
    return problem, run_forward(problem, compile_system(problem), tmp_path_factory.mktemp("room"))


def test_the_room_behind_two_walls_is_not_mixed_at_horizon_5_and_says_so(room):
    problem, meta = room
    mix = meta["mixing"]
    assert mix["mixed"] is False and mix["threshold"] == MIXING_THRESHOLD
    # the walls split the room along x: the x marginal lags behind, y has nothing to cross
    assert mix["worst_coordinate"] == "x"
    assert mix["ratio_per_coordinate"]["x"] > 3 * MIXING_THRESHOLD > mix["ratio_per_coordinate"]["y"]
    assert mix["times"][0] == 0.0 and mix["times"][-1] == pytest.approx(5.0)
    assert mix["energy"][0] > mix["energy"][-1] > 0
    s = mix["suggest"]
    assert not s["at_least"] and s["rate"] > 0 and s["horizon"] > 2 * problem.horizon
    text = mixing_warning(mix, problem.horizon, seconds=2.0)
    assert len(text.splitlines()) == 3
    assert "coordinate x" in text and f"horizon to about {s['horizon']:g}" in text
    # how to measure it before training, and what that costs (the stage's time scaled to the horizon)
    cost = max(1.0, 2.0 * s["horizon"] / problem.horizon)
    measure = f"`diffplan forward FILE --set horizon={s['horizon']:g}`; its simulation takes about {cost:.2g} s here)"
    assert measure in text


def test_the_suggested_horizon_mixes_the_room(room, tmp_path):
    _, meta = room
    horizon = meta["mixing"]["suggest"]["horizon"]
    problem = load_problem(ROOM, overrides=["forward.particles=500", f"horizon={horizon}"])
    mix = forward(problem, tmp_path)["mixing"]
    assert mix["mixed"] is True and mix["suggest"] is None
    assert max(mix["ratio"], *mix["ratio_per_coordinate"].values()) <= mix["threshold"]


def test_a_well_mixed_forward_law_has_ratio_near_0_and_no_warning(tmp_path, capsys):
    meta = forward(load_problem_text(SQUARE % 2.0), tmp_path)
    mix = meta["mixing"]
    assert mix["mixed"] is True and mix["suggest"] is None
    assert abs(mix["ratio"]) < 0.3 * MIXING_THRESHOLD
    assert all(abs(r) < MIXING_THRESHOLD for r in mix["ratio_per_coordinate"].values())
    assert "warning" not in capsys.readouterr().err


def test_a_target_that_is_the_noise_itself_says_the_particles_start_where_they_end(tmp_path, capsys):
    """A uniform target on the whole square is p_n: E_0 is within the floor, and the forward stage
    says the rollout's energy ratio divides two sampling noises (a new user's run printed an energy
    ratio of 1.67 and no word). The square's Gaussian target is far above the floor: no such warning,
    nor in the report's words."""
    from diffplan.stages.forward.mixing import target_noise_warning
    from diffplan.stages.report.content import forward_mixing

    whole = SQUARE.replace("target: {gaussian: {mean: [0.5, 0.5], cov: 0.02}}",
                           "target: {uniform: {box: {x: [-1, 1], y: [-1, 1]}}}")
    mix = forward(load_problem_text(whole % 0.5), tmp_path, "whole")["mixing"]
    assert mix["target_is_noise"] is True and mix["energy"][0] <= mix["floor"]
    err = capsys.readouterr().err
    assert err.startswith("warning: forward: p_target is indistinguishable from p_n") and "two sampling noises" in err
    assert forward_mixing(mix, 0.5)["status"] == "target_is_noise"
    gauss = forward(load_problem_text(SQUARE % 2.0), tmp_path, "gauss")["mixing"]
    assert gauss["target_is_noise"] is False and gauss["energy"][0] > 10 * gauss["floor"]
    assert target_noise_warning(gauss) is None and "indistinguishable" not in capsys.readouterr().err
    assert forward_mixing(gauss, 2.0)["status"] == "mixed"


def test_a_coordinate_whose_target_marginal_is_near_p_ns_is_not_unmixed_on_sampling_noise(tmp_path, capsys):
    """The target's x marginal is close to uniform already, so E_0 of x is small, while the
    unbiased estimate of E_T at 500 particles spreads by about 0.005 whether or not the law has
    mixed: on this seed E_T / E_0 of x is above the threshold, and the check warned before it had a
    floor (a new user's two-mode file asked for twice the horizon). The plane has mixed by T = 5
    (its slowest mode decays like exp(-(pi/4)^2 T) = 0.046): E_T is below the floor, measured
    from fresh draws of p_n, so no warning."""
    mix = forward(load_problem_text(BIMODAL), tmp_path)["mixing"]
    assert mix["ratio_per_coordinate"]["x"] > mix["threshold"]  # the ratio alone says not mixed
    assert 0 < mix["energy_per_coordinate"]["x"][-1] < mix["floor_per_coordinate"]["x"]
    assert mix["mixed"] is True and mix["suggest"] is None and mix["worst_coordinate"] is None
    assert "warning" not in capsys.readouterr().err


def test_the_floor_is_far_below_an_unmixed_coordinates_distance(room):
    """The floor does not hide a law that has not mixed: in the room at horizon 5 the x marginal's
    E_T is many times the floor, which is of the size of the unbiased estimate's spread."""
    _, meta = room
    mix = meta["mixing"]
    assert mix["energy_per_coordinate"]["x"][-1] > 3 * mix["floor_per_coordinate"]["x"]
    assert 0 < mix["floor_per_coordinate"]["x"] < 0.1 * mix["energy_per_coordinate"]["x"][0]


def test_a_tiny_horizon_leaves_the_ratio_near_1_and_warns(tmp_path, capsys):
    problem = load_problem_text(SQUARE % 0.04, overrides=["forward.snapshots=2"])
    mix = forward(problem, tmp_path)["mixing"]
    assert mix["ratio"] > 0.7 and mix["mixed"] is False
    err = capsys.readouterr().err
    assert err.startswith("warning: forward: p^f_T has not reached p_n") and "T = 0.04" in err


def test_noise_forward_has_nothing_to_compare_and_says_why(tmp_path):
    problem = load_problem(ROOT / "problems" / "lti_bistable.yaml",
                           overrides=["forward.particles=200", "forward.snapshots=5"])
    mix = forward(problem, tmp_path)["mixing"]
    assert mix["mixed"] is None and "noise: forward" in mix["reason"]
    assert mixing_warning(mix, problem.horizon) is None


def test_the_measurement_is_deterministic_and_leaves_the_particles_alone(tmp_path):
    problem = load_problem_text(SQUARE % 0.3)
    a, b = forward(problem, tmp_path, "a"), forward(problem, tmp_path, "b")
    for m in (a, b):
        m["mixing"].pop("elapsed_s")
    assert a["mixing"] == b["mixing"]
    assert np.array_equal(np.load(tmp_path / "a" / "particles.npy"), np.load(tmp_path / "b" / "particles.npy"))
    other = forward(load_problem_text(SQUARE % 0.3, overrides=["forward.seed=1"]), tmp_path, "c")
    assert other["mixing"]["energy"] != a["mixing"]["energy"]


def test_the_extrapolation_recovers_an_exponential_decay():
    t = np.linspace(0.0, 4.0, 6)
    s = suggest_horizon(t, np.exp(-0.5 * t), threshold=0.1)
    assert s["rate"] == pytest.approx(0.5) and not s["at_least"]
    # exp(-0.5 T') = 0.05 at T' = 2 log 20 = 5.99, rounded up to two digits
    assert s["horizon"] == 6.0 and s["fit_times"] == [pytest.approx(2.4), 4.0]
    flat = suggest_horizon(t, np.full(6, 0.4), threshold=0.1)
    assert flat["at_least"] and flat["horizon"] == 8.0 and flat["rate"] is None
    # a decay that already reached the threshold still asks for a quarter more
    assert suggest_horizon(t, np.exp(-2.0 * t), threshold=0.1)["horizon"] == 5.0


def test_the_snapshots_and_the_threshold_follow_their_rules():
    times = np.concatenate([[0.0], np.geomspace(1e-3, 5.0, 49)])  # dense near t = 0
    idx = mixing_snapshots(times)
    assert idx[0] == 0 and idx[-1] == 49 and len(idx) == len(set(idx.tolist())) >= 5
    assert np.all(np.diff(times[idx][1:]) > 0.5)  # spread in time, not in index
    assert mixing_threshold(MIXING_PARTICLES) == MIXING_THRESHOLD
    assert mixing_threshold(MIXING_PARTICLES // 2) == pytest.approx(2 * MIXING_THRESHOLD)


def test_an_artifact_without_mixing_is_unknown():
    assert mixing_warning(None, 5.0) is None and mixing_warning({}, 5.0) is None


def test_the_cli_warns_on_stderr_and_exits_0(tmp_path):
    runner = CliRunner(env={"NO_COLOR": "1", "COLUMNS": "200", "DIFFPLAN_CACHE_DIR": None, "DIFFPLAN_THREADS": None})
    out = runner.invoke(app, ["forward", str(ROOM), "--set", "forward.particles=200",
                              "--cache-dir", str(tmp_path / "cache")])
    assert out.exit_code == 0, out.stderr
    assert "warning: forward: p^f_T has not reached p_n" in out.stderr
    assert "raise horizon to about" in out.stderr and "warning" not in out.stdout
    assert math.isfinite(float(out.stderr.split("raise horizon to about ")[1].split()[0]))
    # the cached artifact warns again: a rerun must not hide why the law may be poor
    again = runner.invoke(app, ["forward", str(ROOM), "--set", "forward.particles=200",
                                "--cache-dir", str(tmp_path / "cache")])
    assert "forward cached" in again.stderr and "warning: forward: p^f_T has not reached p_n" in again.stderr
