"""The rollout's own diagnostics (docs/theory.md#rollout-diagnostics): an exploding rollout stops
with exit 4 and says what to change, a control-effort jump and particles off the forward cloud
are warned about, and runs that trip nothing keep their numbers."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import CAR, UNICYCLE
from typer.testing import CliRunner

from diffplan.cli import app
from diffplan.errors import EXIT_NUMERICAL, NumericalError
from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem, load_problem_text
from diffplan.solvers.grids import dense_end_grid, uniform_grid
from diffplan.stages.rollout.diagnose import (
    COV_PARTS,
    EFFORT_JUMP,
    EXPLODE_SPANS,
    OUTSIDE_FRACTION,
    RolloutWatch,
    covariance_parts,
    effort_jump,
    effort_warning,
    forward_cloud_warning,
    path_deviation,
    target_miss,
    target_miss_warning,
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
    # 5.4 measured (2.3 before train.walls renormalised the KDE at the walls: the particles then reach
    # the target, where the field is strongest, in the last steps)
    assert meta["effort_steps"]["jump"] is None and meta["effort_steps"]["worst_ratio"] < 0.75 * EFFORT_JUMP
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



# ----------------------------------------------------------- missing the target
def _series(scales, means=None):
    """A time-resolved series over t = 0, 1, 2, 3 of T = 4: the forward covariance I, the rollout's
    scales[j] I, the rollout's mean means[j] e_1 (the forward mean 0)."""
    n = len(scales)
    means = means or [0.0] * n
    eye = np.eye(2)
    return {"t": [float(j) for j in range(n)], "forward_t": [float(4 - j) for j in range(n)],
            "mean": [[m, 0.0] for m in means], "cov": [(c * eye).tolist() for c in scales],
            "forward_mean": [[0.0, 0.0]] * n, "forward_cov": [eye.tolist()] * n}


def test_path_deviation_finds_where_the_moments_first_stray_and_which_way():
    path = path_deviation(_series([1.0, 1.1, 1.3, 0.6]))
    assert path["cov"] == pytest.approx([0.0, 0.1, 0.3, 0.4]) and path["onset"] == 2
    assert path["trace_ratio"] == pytest.approx(0.6)
    # the mean counts in units of the forward spread, sqrt(tr Sigma_f) = sqrt(2)
    assert path_deviation(_series([1.0] * 4, [0.0, 0.3, 0.0, 0.0]))["onset"] == 1
    assert path_deviation(_series([1.0] * 4, [0.0, 0.2, 0.0, 0.0]))["onset"] is None  # 0.2 / sqrt(2) = 0.14
    # a Dirac end (Sigma_f = 0) has no relative covariance deviation, and no trace ratio
    dirac = _series([1.0, 1.0])
    dirac["forward_cov"] = [np.eye(2).tolist(), np.zeros((2, 2)).tolist()]
    dev = path_deviation(dirac)
    assert dev["cov"][1] is None and dev["mean"][1] is None and dev["trace_ratio"] is None
    assert path_deviation({"t": [0.0], "mean": [[0.0]], "cov": [[[1.0]]]}) is None  # no forward stage


def test_a_covariance_miss_names_where_its_error_lies(load_text):
    p = load_text(SQUARE % (0.05, 20))
    floor = {"energy_ratio": 0.001, "cov_error": 0.05}
    # each variance the target's, a correlation the target does not have: the ratios name nothing
    corr = _series([1.0] * 4)
    corr["cov"][-1] = [[1.0, 0.5], [0.5, 1.0]]
    text = target_miss_warning(target_miss(p, {"energy_ratio": 0.01, "cov_error": 0.71}, floor, corr, horizon=4.0))
    assert "At the end," not in text
    assert ("Of the covariance's difference from the target's at the end, 100% is in the covariance of x and y "
            "(0.5 against 0).") in text
    # y's variance is 0.3 times its target's and named, but y is narrow: the error is x's (1.3 against 1)
    narrow = _series([1.0] * 4)
    narrow["forward_cov"] = [np.eye(2).tolist()] * 3 + [[[1.0, 0.0], [0.0, 0.1]]]
    narrow["cov"][-1] = [[1.3, 0.0], [0.0, 0.03]]
    miss = target_miss(p, {"energy_ratio": 0.01, "cov_error": 0.35}, {"energy_ratio": 0.001, "cov_error": 0.01},
                       narrow, horizon=4.0)
    assert [part["share"] for part in miss["path"]["cov_parts"]] == pytest.approx([0.09 / 0.0949])  # 80% reached
    text = target_miss_warning(miss)
    assert "y is narrower than the target's (variance 0.3 times)" in text
    assert "at the end, 95% is in the variance of x (1.3 against 1)." in text
    # a miss on the energy ratio alone says nothing of the covariance's parts
    only = target_miss(p, {"energy_ratio": 0.05, "cov_error": 0.1}, floor, corr, horizon=4.0)
    assert "Of the covariance" not in target_miss_warning(only)
    assert covariance_parts(np.eye(2), np.eye(2)) == []
    # every entry off (variances by 0.2, covariances by 0.1): the three variances, 2/9 each, and no more
    parts = covariance_parts(1.1 * np.eye(3) + 0.1, np.eye(3))
    assert len(parts) == COV_PARTS and all(q["i"] == q["j"] for q in parts)
    assert [q["share"] for q in parts] == pytest.approx([2 / 9] * 3)


def test_a_miss_needs_both_the_threshold_and_twice_the_sampling_floor(load_text):
    p = load_text(SQUARE % (0.05, 20))
    met = target_miss(p, {"energy_ratio": 0.02, "cov_error": 0.25}, {"energy_ratio": 0.001, "cov_error": 0.05},
                      _series([1.0] * 4), horizon=4.0)
    assert met["missed"] is False and target_miss_warning(met) is None
    # 0.35 is over 0.3 but under twice a floor of 0.2 (few particles): not a miss
    noisy = target_miss(p, {"energy_ratio": 0.02, "cov_error": 0.35}, {"energy_ratio": 0.001, "cov_error": 0.2},
                        None, horizon=4.0)
    assert noisy["missed"] is False
    late = target_miss(p, {"energy_ratio": 0.05, "cov_error": 0.6}, {"energy_ratio": 0.001, "cov_error": 0.05},
                       _series([1.0, 1.0, 1.05, 1.6]), horizon=4.0)
    assert [f["name"] for f in late["failed"]] == ["energy_ratio", "cov_error"] and late["where"] == "late"
    text = target_miss_warning(late)
    assert text.startswith("warning: rollout: the end misses the target: energy ratio 0.05 (threshold 0.03; a fresh "
                           "target sample scores 0.001), covariance error 0.6 (threshold 0.3; a fresh target")
    assert "strays from the forward law from t = 3 (T - t = 1): deviation 0.6" in text
    assert "the end is wider than the target (trace ratio 1.6)" in text and "more forward.particles (now 400)" in text
    assert "At the end, x, y are wider than the target's (variance 1.6, 1.6 times)." in text
    early = target_miss(p, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 0.7, 0.5, 0.4]),
                        horizon=4.0)
    assert early["where"] == "early" and "narrower than the target" in target_miss_warning(early)
    assert "in the first half of the path" in target_miss_warning(early)
    assert "start.horizon" not in early["advice"]
    # with a start, the target's leg begins where the first leg ends: its early stray names start.horizon
    started = load_text((SQUARE % (0.05, 20)).replace("noise:", "start: {gaussian: {mean: [-0.5, -0.5], cov: 0.01}}"
                                                                "\nnoise:"), ["train.algorithm=score"],
                        name="started.yaml")
    lead = target_miss(started, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 0.7, 0.5, 0.4]),
                       horizon=4.0)["advice"]
    assert "a longer start.horizon if the forward (start) stage warned" in lead
    assert lead.index("start.horizon") < lead.index("a longer horizon")
    # T = 5: a stray from t = 3 (s = 2, between a quarter and a half of T) is in the middle; with an
    # obstacle and no handover the advice of a score law names the handover, with it on it does not
    middle = target_miss(p, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.5]),
                         horizon=5.0)
    assert middle["where"] == "middle" and "in the third quarter of the path" in target_miss_warning(middle)
    assert "At the end" not in target_miss_warning(middle)  # 1.5 times: within COORDINATE_SPREAD
    # one coordinate too wide and the other too narrow: a trace ratio near 1 hides both, the names do not
    split = _series([1.0, 1.0, 1.0, 1.0])
    split["cov"][-1] = [[1.7, 0.0], [0.0, 0.4]]
    both = target_miss(p, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, split, horizon=4.0)
    assert both["path"]["variance_ratio"] == pytest.approx([1.7, 0.4])
    assert ("At the end, x is wider than the target's (variance 1.7 times); y is narrower than the "
            "target's (variance 0.4 times).") in target_miss_warning(both)
    assert "rollout.handover" not in middle["advice"]
    walled = SQUARE.replace("noise:", "obstacles: [{ball: {center: {x: -0.5, y: -0.5}, radius: 0.2}}]\nnoise:")
    # (the kde law has no network to hand over from: not named for it)
    for algorithm, handover, named in (("score", "0", True), ("score", "0.1", False), ("kde", "0", False)):
        q = load_text(walled % (0.05, 20), [f"rollout.handover={handover}", f"train.algorithm={algorithm}"],
                      name=f"walled{algorithm}{handover}.yaml")
        advice = target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.5]),
                             horizon=5.0)["advice"]
        assert ("--set rollout.handover=0.1" in advice) is named


def test_the_miss_of_a_score_law_that_needs_deep_brackets_names_algorithm_1_from_it(load_text):
    """A car with steering needs brackets of depth 3: the advice names kl from the score network
    for a score or kde law, and not for a kl law, nor for the unicycle (depth 2)."""
    from diffplan.stages.rollout.diagnose import KL_FROM_SCORE

    def advice(text, overrides=(), name="car.yaml"):
        q = load_text(text, list(overrides), name=name)
        return target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.6]),
                           horizon=5.0)["advice"]

    for algorithm in ("score", "kde"):
        got = advice(CAR, [f"train.algorithm={algorithm}"], name=f"car-{algorithm}.yaml")
        assert "Lie brackets of depth 3" in got and KL_FROM_SCORE in got, got
        assert got.index(KL_FROM_SCORE) < got.index("more forward.particles")
    assert KL_FROM_SCORE not in advice(CAR, ["train.algorithm=kl"], name="car-kl.yaml")
    assert KL_FROM_SCORE not in advice(UNICYCLE, name="unicycle.yaml")


def test_the_miss_of_a_kl_law_on_a_target_narrower_than_one_dt_names_a_finer_dt(load_text):
    """The car's steering angle (variance 0.02, one input: tau = 0.01) against dt = 0.05: Algorithm 1's
    grid steps over it, and the advice names dt / 2; not at a dt below tau, nor for a score law (whose
    forward stage `auto` refines instead), nor for the unicycle (tau = 0.1)."""
    def advice(text, overrides=(), name="car.yaml"):
        q = load_text(text, list(overrides), name=name)
        return target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.6]),
                           horizon=5.0)["advice"]

    got = advice(CAR, ["train.algorithm=kl"], name="car-kl.yaml")
    assert "a finer dt" in got and "5 times the target's time scale tau = 0.01" in got and "--set dt=0.025" in got
    q = load_text(CAR, ["train.algorithm=kl"], name="car-kl.yaml")  # a stray in the last quarter
    late = target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.6]),
                       horizon=4.0)
    assert late["where"] == "late" and "Algorithm 1's dt grid is coarsest" in late["advice"]
    assert "KDE" not in late["advice"]  # a kl law is no KDE fit
    assert got.index("--set dt=0.025") < got.index("more forward.particles")
    assert "--set dt=0.0125" in advice(CAR, ["train.algorithm=kl", "dt=0.025"], name="car-kl-fine.yaml")
    assert "finer dt" not in advice(CAR, ["train.algorithm=kl", "dt=0.005"], name="car-kl-finest.yaml")
    assert "finer dt" not in advice(CAR, ["train.algorithm=score"], name="car-score.yaml")
    assert "finer dt" not in advice(UNICYCLE, ["train.algorithm=kl"], name="unicycle-kl.yaml")


def test_the_miss_of_a_learned_law_on_diracs_names_a_gaussian_of_half_the_radius(load_text):
    """A Dirac has no score at T: for a score, kde or kl law the miss names a Gaussian of std
    dirac_radius / 2 and a stop short of T; not for the LTI closed form, nor for a Gaussian target."""
    diracs = SQUARE.replace("{gaussian: {mean: [0.5, 0.5], cov: %s}}",
                            "{mixture: [{weight: 0.5, mean: [0.5, 0.5], cov: 0}, "
                            "{weight: 0.5, mean: [-0.5, 0], cov: 0}]}")

    def advice(text, overrides, name):
        q = load_text(text, list(overrides), name=name)
        return target_miss(q, {"energy_ratio": 0.3}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.0]),
                           horizon=5.0)["advice"]

    for algorithm in ("score", "kde"):
        got = advice(diracs % 20, [f"train.algorithm={algorithm}"], name=f"diracs-{algorithm}.yaml")
        assert "`cov: 0.000625`" in got and "--set rollout.eps=1e-3" in got, got
        assert got.index("rollout.eps=1e-3") < got.index("more forward.particles")
    got = advice(diracs % 20, ["train.algorithm=score", "rollout.dirac_radius=0.1"], name="diracs-wide.yaml")
    assert "`cov: 0.0025`" in got
    assert "Diracs" not in advice(SQUARE % (0.05, 20), [], name="gaussian.yaml")
    lti = load_text(LTI_DIRACS, name="lti.yaml")
    assert "Diracs" not in target_miss(lti, {"energy_ratio": 0.3}, {"energy_ratio": 0.001},
                                       _series([1.0, 1.0, 1.0, 1.0]), horizon=5.0)["advice"]


LTI_DIRACS = """
states: [x]
controls: [u]
dynamics: {A: [[1]], B: [[1]]}
domain: {unbounded: true}
target: {mixture: [{weight: 0.5, mean: [-1], cov: 0}, {weight: 0.5, mean: [1], cov: 0}]}
noise: forward
horizon: 2.0
dt: 0.05
"""


def test_the_miss_of_a_kl_law_names_twice_its_epochs(load_text):
    """Algorithm 1's loss can look converged while more epochs still narrow the end (the 5-D system,
    seed 0: covariance error 1.04, 0.53, 0.36 at 600, 1200, 2400): a kl law's miss names twice its
    own epochs, set in the kl block, whether it starts from the score network or from random weights."""
    def advice(overrides, name):
        q = load_text(CAR, list(overrides), name=name)
        got = target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.6]),
                          horizon=5.0)["advice"]
        return q, got

    for overrides in (["train.algorithm=kl"], ["train.algorithm=kl", "train.init=none", "train.epochs=300"]):
        q, got = advice(overrides, name="car-kl.yaml")
        epochs = q.train.epochs
        assert f"more Algorithm 1 epochs: --set train.kl.epochs={2 * epochs} (now {epochs})" in got, got
        assert got.index("train.kl.epochs") < got.index("more forward.particles")
    assert epochs == 300
    assert "Algorithm 1 epochs" not in advice(["train.algorithm=score"], name="car-score.yaml")[1]


def test_the_forward_cloud_advice_names_the_epochs_of_the_laws_own_block(load_text):
    """A rollout that ends off the forward cloud is told more epochs: `train.kl.epochs` for a kl
    law (on a warm-started kl `train.epochs` also sets the score fit's), `train.epochs` otherwise."""
    from types import SimpleNamespace

    from diffplan.stages.rollout.diagnose import leaving_forward_cloud

    rng = np.random.default_rng(0)
    times = np.array([0.0, 2.5, 5.0])
    parts = rng.normal(0.0, 0.3, (3, 400, 4))
    fwd = SimpleNamespace(times=times, particles=parts)
    snaps = parts[::-1].copy()  # the rollout at t is the forward law at T - t ...
    snaps[-1] += 2.0  # ... but its end lies far off the target
    for algorithm, epochs in (("kl", "more train.kl.epochs"), ("score", "more train.epochs")):
        q = load_text(CAR, [f"train.algorithm={algorithm}"], name=f"car-{algorithm}.yaml")
        out = leaving_forward_cloud(q, snaps, times, fwd, whole_path=algorithm != "kl")
        assert out["left"] and out["t"][out["worst"]] == 5.0 and epochs in out["advice"], out["advice"]


def test_the_kde_near_the_walls_contracts_the_swarm_the_miss_says_so_and_renormalised_it_does_far_less(tmp_path,
                                                                                                         capsys):
    # the square's target spreads to the walls by T: the plain KDE's score there points inwards
    plain = rollout(SQUARE % (0.05, 20), tmp_path, ["train.walls=none"])
    miss = plain["target_miss"]
    assert miss["missed"] and miss["where"] == "early" and miss["path"]["trace_ratio"] < 0.15  # 0.07 measured
    err = capsys.readouterr().err
    assert "the end misses the target: energy ratio 0.17" in err and "--set train.walls=renormalize" in err
    fixed = rollout(SQUARE % (0.05, 20), tmp_path)  # the default: renormalize
    ratio = fixed["metrics"]["energy_ratio"] / plain["metrics"]["energy_ratio"]
    assert ratio < 0.5 and fixed["target_miss"]["path"]["trace_ratio"] > 0.3  # 0.28 and 0.52 measured


BOX_TEXT = """
states: [x, y]
controls: [ux, uy]
dynamics: {inputs: {ux: [1, 0], uy: [0, 1]}}
domain: {box: {x: [-3, 3], y: [-3, 3]}}
obstacles: [{box: {lower: {x: -0.4, y: -1.5}, upper: {x: 0.4, y: 1.5}}}]
target: {gaussian: {mean: [1.6, 0], cov: 0.1}}
horizon: 5.0
dt: 0.05
"""


def test_particles_put_back_from_an_obstacle_warn_above_one_percent(load_text):
    from diffplan.stages.rollout.diagnose import PUT_BACK_FRACTION, put_back_warning

    box = load_text(BOX_TEXT, name="box.yaml")
    assert PUT_BACK_FRACTION == 0.01
    warning = put_back_warning(box, {"obstacle_crossed_fraction": 0.3135}, steps=100)  # the double integrator's
    assert warning.startswith("warning: rollout: 31.4% of the particles stepped into an obstacle")
    assert "more rollout.steps (now 100)" in warning and "diffplan check" in warning
    assert "retaken" not in warning  # an adaptive rollout's metrics: its steps are not retaken
    # the handover (on by default at obstacles) turns faster: the warning says how to turn it off
    assert box.rollout.handover > 0 and "--set rollout.handover=0 is the law without it" in warning
    # a fixed scheme's steps that entered were retaken first; where its budget ran out, it says so
    fixed = {"obstacle_crossed_fraction": 0.3135, "obstacle_steps_retaken": 4000}
    assert "retaken in substeps down to 1/64 of it and still entered:" in put_back_warning(box, fixed, steps=100)
    spent = put_back_warning(box, {**fixed, "obstacle_retake_budget_left": 0.0}, steps=100)
    assert "still entered (until the retake's budget ran out: the later ones were not)" in spent
    assert "ran out" not in put_back_warning(box, {**fixed, "obstacle_retake_budget_left": 0.5}, steps=100)
    off = load_text(BOX_TEXT + "rollout: {handover: 0}\n", name="off.yaml")
    assert "rollout.handover" not in put_back_warning(off, {"obstacle_crossed_fraction": 0.3135}, steps=100)
    # the shipped obstacle unicycle's worst seed (0.2%) and the threshold itself do not warn
    assert put_back_warning(box, {"obstacle_crossed_fraction": 0.002}, steps=100) is None
    assert put_back_warning(box, {"obstacle_crossed_fraction": 0.01}, steps=100) is None
    free = load_text(SQUARE % (0.05, 20), name="free.yaml")  # no obstacles: nothing to put back from
    assert put_back_warning(free, {"obstacle_crossed_fraction": 0.5}, steps=100) is None


QUAD_LINE = """
states: [x, v]
controls: [u]
dynamics: {drift: [v, 0], inputs: {u: [0, 1]}}
domain: {unbounded: true}
target: {gaussian: {mean: [0, 0], cov: 0.05}}
horizon: 2.0
dt: 0.02
"""


def test_an_early_miss_from_the_forward_terminal_law_asks_for_a_shorter_horizon(load_text):
    """With `noise: forward` nothing mixes and the reverse undoes all of the forward law's spread (a
    planar quadrotor at horizon 2 ended with covariance error 141, at 0.5 0.28): an early stray gets
    a shorter horizon, not the longer one a p_n start would want."""
    def advice(text, name):
        q = load_text(text, [], name=name)
        return target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.6, 1.6, 1.6]),
                           horizon=2.0)["advice"]

    got = advice(QUAD_LINE, "line.yaml")
    assert "strays from the forward law early" in got and "--set horizon=1" in got and "shorter" in got
    assert got.count("shorter horizon") == 1
    assert "longer horizon" in advice(UNICYCLE, "unicycle.yaml")
    # a late miss too: a unicycle on the open plane ended 2.1 times too wide in y at horizon 5 (cov error
    # 0.70), 0.35 at 2.5 and 0.89 with 16000 forward particles, the advice for a late miss otherwise
    q = load_text(QUAD_LINE, [], name="late.yaml")
    late = target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001}, _series([1.0, 1.0, 1.0, 1.6]),
                       horizon=2.0)["advice"]
    assert "last quarter" in late and late.index("--set horizon=1") < late.index("more forward.particles")
    q = load_text(UNICYCLE, [], name="late-u.yaml")
    assert "shorter horizon" not in target_miss(q, {"energy_ratio": 0.05}, {"energy_ratio": 0.001},
                                                _series([1.0, 1.0, 1.0, 1.6]), horizon=2.0)["advice"]


TWO_SPOTS = """
states: [x, theta]
controls: [u, w]
dynamics: {inputs: {u: [1, 0], w: [0, 1]}}
domain: {box: {x: [-3, 3], theta: [-pi, pi]}, periodic: [theta]}
target:
  mixture:
    - {weight: 2, mean: [-1.5, 3.0], cov: [0.05, 0.05]}
    - {weight: 1, mean: [1.5, 0], cov: [0.1, 0.02]}
horizon: 1.0
dt: 0.05
"""


def test_a_mixtures_split_counts_each_point_at_its_likeliest_component(load_text):
    from diffplan.numerics.distributions.laws import target_distribution
    from diffplan.numerics.metrics import component_shares, component_stats

    p = load_text(TWO_SPOTS)
    fresh = target_distribution(p).sample(20000, torch.Generator().manual_seed(0)).numpy()
    assert component_shares(p, fresh) == pytest.approx([2 / 3, 1 / 3], abs=0.01)  # well apart: the weights
    # and each component's points have its variances, the heading's around 3.0 across the seam
    assert np.ravel(component_stats(p, fresh)["variance"]) == pytest.approx([0.05, 0.05, 0.1, 0.02], rel=0.05)
    # a point across the seam from the first component's heading (3.0) is that component's
    assert component_shares(p, np.array([[-1.5, -3.1], [1.4, 0.1], [-1.4, 3.1]])) == pytest.approx([2 / 3, 1 / 3])
    # a Gaussian target, and a mixture with a Dirac, have no split (dirac_fraction counts Diracs)
    assert component_shares(load_text(SQUARE % (0.05, 20)), fresh) is None
    assert component_shares(load_text(TWO_SPOTS.replace("cov: [0.1, 0.02]", "cov: 0")), fresh) is None
    # the rollouts cached before these figures are recomputed, where the target has them
    from diffplan.pipeline.registry import _rollout_resolved

    assert "mixture_split" in _rollout_resolved(p)
    assert "mixture_split" not in _rollout_resolved(load_text(TWO_SPOTS.replace("cov: [0.1, 0.02]", "cov: 0")))


def test_a_miss_on_a_mixture_gives_the_split_only_where_it_is_off(load_text):
    p = load_text(TWO_SPOTS)
    floor = {"energy_ratio": 0.004, "cov_error": 0.05, "component_share": [0.66, 0.34],
             "component_variance": [[0.05, 0.05], [0.1, 0.02]]}
    off = target_miss(p, {"energy_ratio": 0.046, "cov_error": 0.07, "component_share": [0.55, 0.45],
                          "component_weight": [2 / 3, 1 / 3]}, floor, None, horizon=1.0)
    assert off["split"]["off"] is True
    assert ("The end holds 55.0%, 45.0% of the particles at the target's components, against 66.0%, 34.0% for a "
            "fresh target sample (weights 66.7%, 33.3%; each point counted at the component of the largest weighted "
            "density): the split between the components is off.") in target_miss_warning(off)
    near = target_miss(p, {"energy_ratio": 0.046, "cov_error": 0.07, "component_share": [0.63, 0.37],
                           "component_weight": [2 / 3, 1 / 3], "component_variance": [[0.25, 0.06], [0.1, 0.01]]},
                       floor, None, horizon=1.0)
    assert near["split"]["off"] is False and "within 5% of it in every component." in target_miss_warning(near)
    # the whole mixture's moments can be right while each component is too wide: its variances name it
    assert ("Within the components the end's variances are off a fresh target sample's (times theirs): "
            "component 1 (weight 67%) x 5; component 2 (weight 33%) theta 0.5.") in target_miss_warning(near)
    assert "Within the components" not in target_miss_warning(off)  # no variances measured
    # a Gaussian target has no split
    assert target_miss(load_text(SQUARE % (0.05, 20)), {"energy_ratio": 0.046, "cov_error": 0.07}, floor, None,
                       horizon=1.0)["split"] is None


def test_a_rollout_onto_a_mixture_measures_the_split_beside_a_fresh_samples(tmp_path):
    text = SQUARE % (0.05, 20)
    text = text.replace("target: {gaussian: {mean: [0.5, 0.5], cov: 0.05}}",
                        "target: {mixture: [{weight: 3, mean: [0.5, 0.5], cov: 0.02},"
                        " {mean: [-0.5, -0.5], cov: 0.02}]}")
    meta = rollout(text, tmp_path)
    m, split = meta["metrics"], meta["target_miss"]["split"]
    assert len(m["component_share"]) == 2 and sum(m["component_share"]) == pytest.approx(1.0)
    assert m["component_weight"] == pytest.approx([0.75, 0.25])
    assert split["fresh"] == pytest.approx([0.75, 0.25], abs=0.06)  # 300 fresh samples
    assert len(split["variance_ratio"]) == 2 and all(len(r) == 2 for r in split["variance_ratio"])


def test_a_miss_on_diracs_says_how_near_the_end_came(load_text):
    p = load_text(TWO_SPOTS.replace("cov: [0.05, 0.05]", "cov: 0").replace("cov: [0.1, 0.02]", "cov: 0"))
    floor = {"energy_ratio": 0.004, "cov_error": 0.05}
    miss = target_miss(p, {"energy_ratio": 0.154, "cov_error": 0.1, "dirac_fraction": [0.0005, 0.0],
                           "dirac_weight": [2 / 3, 1 / 3], "dirac_distance_median": 0.496}, floor, None, horizon=1.0)
    assert ("At the end, 0.1%, 0.0% of the particles lie within rollout.dirac_radius = 0.05 of the target's "
            "Diracs (weights 66.7%, 33.3%); the median distance to the nearest is 0.5.") in target_miss_warning(miss)
    gauss = target_miss(load_text(TWO_SPOTS), {"energy_ratio": 0.154, "cov_error": 0.1}, floor, None, horizon=1.0)
    assert gauss["diracs"] is None and "Diracs" not in target_miss_warning(gauss)
    from diffplan.pipeline.registry import _rollout_resolved

    assert "dirac_miss" in _rollout_resolved(p) and "dirac_miss" not in _rollout_resolved(load_text(TWO_SPOTS))
