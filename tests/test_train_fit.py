"""Is the training good (docs/theory.md#is-the-score-fit-good): the score network's held-out error
against its KDE targets and their noise, the kl loss's convergence, the warnings and the report's
verdict; the measurement changes none of the training's numbers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import PROBLEMS
from typer.testing import CliRunner

from diffplan.cli import app
from diffplan.errors import NumericalError
from diffplan.numerics.kde import GaussianKDE
from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem_text
from diffplan.problem.options import TrainOptions
from diffplan.stages.forward.stage import load_forward, run_forward
from diffplan.stages.report.content import train_fit
from diffplan.stages.train import run_train
from diffplan.stages.train import score as score_mod
from diffplan.stages.train.fit_quality import (
    FIT_THRESHOLD,
    OVERFIT_RATIO,
    STILL_FALLING,
    convergence_warning,
    lr_time,
    measure_convergence,
    measure_score_fit,
    score_fit_warning,
    target_noise,
    time_bands,
)

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.xdist_group("train_fit")]

SQUARE = """
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1, 0], v: [0, 1]}}
domain: {box: {x: [-1, 1], y: [-1, 1]}}
target: {gaussian: {mean: [0, 0], cov: 0.05}}
noise: {uniform: {}}
horizon: 1.0
dt: 0.05
forward: {particles: 1000, snapshots: 6, substeps: 1, spacing: uniform}
train: {algorithm: score, epochs: 300, hidden: [64, 64], batch_size: 512, lr: 1.0e-2, extra_queries: 0, walls: none,
        bandwidth_scale: 1.0}
"""


@pytest.fixture(scope="module")
def square(tmp_path_factory):
    """The 2-D integrator's problem, system and forward data (1000 particles, 6 snapshots)."""
    problem = load_problem_text(SQUARE)
    system = compile_system(problem)
    out = tmp_path_factory.mktemp("forward")
    return problem, system, load_forward(out, run_forward(problem, system, out))


def train(square, tmp_path, *overrides, name="t"):
    problem, system, fwd = square
    p = load_problem_text(SQUARE, overrides=list(overrides)) if overrides else problem
    return run_train(p, system, fwd, tmp_path / name)


def test_a_fitted_score_network_is_within_the_threshold_and_says_nothing(square, tmp_path, capsys):
    meta = train(square, tmp_path)
    fit = meta["fit"]
    assert fit["verdict"] == "good" and fit["threshold"] == FIT_THRESHOLD
    # held-out error about 0.09, against a noise of about 0.11 (1000 particles): the network has
    # the targets' signal; below the noise, because the targets are a smooth function of x
    assert fit["held_out"]["overall"] < 0.2 and 0.05 < fit["floor"]["overall"] < 0.25
    assert max(fit["excess"][b] for b in ("early", "middle", "late")) < 0.5 * FIT_THRESHOLD
    assert fit["gap_ratio"] > OVERFIT_RATIO
    assert fit["points"] == {"held_out": 600, "train": 600, "floor": 600}
    assert "warning" not in capsys.readouterr().err
    assert train_fit(meta)["status"] == "good"


def test_five_epochs_underfit_and_the_warning_says_train_longer(square, tmp_path, capsys):
    meta = train(square, tmp_path, "train.epochs=5")
    fit = meta["fit"]
    assert fit["verdict"] == "underfitting"
    assert fit["held_out"]["overall"] > 0.7 and fit["train"]["overall"] > 0.7  # both: little learnt yet
    assert fit["excess"][fit["worst_band"]] > 2 * FIT_THRESHOLD
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "warning" in line or line.startswith("  ")]
    assert lines[0].startswith("warning: train: the score network fits its KDE targets poorly (underfitting)")
    assert len(lines) == 2 and "raise train.epochs (now 5)" in lines[1] and "train.hidden (now [64, 64])" in lines[1]
    report = train_fit(meta)
    assert report["status"] == "poor" and report["text"].startswith("The score network fits its KDE targets poorly")


def test_overfitting_is_a_training_error_far_below_the_held_out_one():
    """A network that reproduces the training targets and knows nothing elsewhere."""
    gen = torch.Generator().manual_seed(0)
    K, N = 6, 200
    Y = torch.randn(K * N, 2, generator=gen)
    perm = torch.randperm(K * N, generator=gen)
    val, tr = perm[:120], perm[120:]
    seen = torch.zeros(K * N, dtype=torch.bool)
    seen[tr] = True

    def predict(i):
        return torch.where(seen[i, None], Y[i], 0.1 * Y[i])

    noise = lambda i: 0.05 * Y[i].square().sum(-1).numpy()  # noqa: E731 (a twentieth of each target)
    fit = measure_score_fit(predict, Y, np.linspace(0, 1, K), N, val, tr, noise)
    assert fit["verdict"] == "overfitting" and fit["gap_ratio"] == 0.0
    # held-out error (1 - 0.1)^2 = 0.81 against a noise of 0.05: excess 0.76
    assert fit["held_out"]["overall"] == pytest.approx(0.81, rel=1e-5)
    assert fit["excess"]["overall"] == pytest.approx(0.76, rel=1e-5)
    text = score_fit_warning(fit, {"epochs": 900, "extra_queries": 0, "hidden": [64]})
    assert "(overfitting)" in text and "raise forward.particles" in text and "train.epochs (now 900)" in text
    # a kl warm start's fit names its own block: train.epochs would set the fine-tune's epochs too
    warm = score_fit_warning(fit, {"epochs": 900}, "train: the warm start", keys="train.score")
    assert "fewer train.score.epochs (now 900)" in warm and "train.score.extra_queries" in warm
    assert " train.epochs" not in warm
    # the same errors on the training points too: underfitting
    fit = measure_score_fit(lambda i: 0.1 * Y[i], Y, np.linspace(0, 1, K), N, val, tr, lambda i: np.zeros(len(i)))
    assert fit["verdict"] == "underfitting" and fit["gap_ratio"] == pytest.approx(1.0, abs=0.2)


def test_the_noise_estimate_is_the_spread_of_the_kde_score_over_independent_clouds(square):
    """E|s_A - s_B|^2 / 4 over the two halves of one cloud against the variance of the whole
    cloud's KDE score over 40 independent clouds of the same law, at the same points."""
    _, system, _ = square
    gen = torch.Generator().manual_seed(1)
    n, q = 1000, 200
    at = 0.3 * torch.randn(q, 2, generator=gen)

    def cloud():
        return (0.3 * torch.randn(n, 2, generator=gen)).float()

    kernel = GaussianKDE(cloud())  # one cloud's kernel for every estimate: the variance at fixed h
    scores = torch.stack([GaussianKDE(cloud(), kernel_of=kernel).score(at.float()) for _ in range(40)]).double()
    spread = float(scores.var(0).sum(-1).mean())
    pts = cloud().numpy()[None]
    est = target_noise(system, pts, [(0, np.zeros(0, dtype=int), at.numpy())], bandwidth="scott", periodic=(),
                       memory_mb=64, bandwidth_scale=1.0, deconvolve=False)[0]
    assert est.shape == (q, 2)
    assert float(est.sum(-1).mean()) == pytest.approx(spread, rel=0.25)


def test_the_measurement_changes_none_of_the_training_s_numbers(square, tmp_path, monkeypatch):
    a = train(square, tmp_path, "train.epochs=40", name="a")
    monkeypatch.setattr(score_mod, "measure_score_fit", lambda *args, **kw: {"verdict": None})
    b = train(square, tmp_path, "train.epochs=40", name="b")
    assert a["history"] == b["history"] and a["validation"] == b["validation"]
    wa, wb = (torch.load(tmp_path / n / "weights.pt", weights_only=True) for n in "ab")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a["fit"]["elapsed_s"] < 0.5 * a["timing"]["fit_s"]


def test_no_held_out_points_is_unknown(square, tmp_path):
    meta = train(square, tmp_path, "train.epochs=5", "train.val_fraction=0")
    assert meta["fit"]["verdict"] is None and "val_fraction" in meta["fit"]["reason"]
    assert train_fit(meta)["status"] == "unknown"


def test_the_bands_are_thirds_of_the_forward_time():
    t = np.array([0.0, 0.1, 1.0, 1.7, 2.0, 2.9, 3.0])
    assert time_bands(t).tolist() == [0, 0, 1, 1, 2, 2, 2]


def _history(vals, every=10):
    return [{"epoch": i * every, "train": None, "val": v} for i, v in enumerate(vals)]


def _opts(epochs, schedule="constant", lr=1e-3):
    return TrainOptions(algorithm="kl", epochs=epochs, lr=lr, lr_schedule=schedule)


def test_a_kl_loss_that_levelled_off_has_converged():
    conv = measure_convergence(_history(1 + 9 * np.exp(-np.arange(11) / 1.5)), _opts(100))
    assert conv["verdict"] == "converged" and conv["tail_share"] < STILL_FALLING
    assert convergence_warning(conv, {"epochs": 100}) is None


def test_a_kl_loss_still_falling_at_the_end_warns_to_raise_the_epochs():
    conv = measure_convergence(_history(10 - np.arange(11.0)), _opts(100))
    # a straight line: the last fifth of the epochs made a fifth of the improvement
    assert conv["verdict"] == "still_falling" and conv["tail_share"] == pytest.approx(0.2)
    assert conv["tail_from_epoch"] == 90
    text = convergence_warning(conv, {"epochs": 100})
    assert text.startswith("warning: train: the kl loss is still falling") and "Raise train.kl.epochs (now 100)" in text
    assert train_fit({"algorithm": "kl", "convergence": conv, "settings": {"epochs": 100}})["status"] == "poor"


def test_the_epochs_the_convergence_warning_names_set_the_fine_tune_and_leave_its_warm_start_alone():
    """Warm-started (auto's kl), `train.epochs` sets the score fit's epochs too (2000 -> 240 on the
    car): the advice of the warning, followed, starved the warm start. `train.kl.epochs` moves the
    fine-tune alone, and also where there is no warm start."""
    from diffplan.problem.loader import load_problem

    car = PROBLEMS / "car.yaml"
    base = load_problem(car)
    kl = load_problem(car, ["train.kl.epochs=240"])
    assert (kl.train.epochs, kl.train_init.epochs) == (240, base.train_init.epochs)
    assert load_problem(car, ["train.epochs=240"]).train_init.epochs == 240  # what the old advice did
    cold = load_problem(car, ["train.algorithm=kl", "train.init=none", "train.kl.epochs=240"])
    assert cold.train.epochs == 240 and cold.train.init == "none"


def test_a_kl_loss_rising_at_the_end_warns_to_lower_the_learning_rate():
    conv = measure_convergence(_history([10, 5, 2, 1, 1, 3, 6, 8]), _opts(70))
    assert conv["verdict"] == "rising" and conv["rise"] == pytest.approx(7 / 9)
    assert "Lower train.kl.lr (now 0.003)" in convergence_warning(conv, {"lr": 0.003})


def test_a_non_finite_kl_validation_loss_is_a_numerical_error():
    with pytest.raises(NumericalError, match="validation loss is nan at epoch 20"):
        measure_convergence(_history([3.0, 2.0, math.nan]), _opts(20))


def test_the_tail_is_in_learning_rate_time():
    """Under the cosine schedule the last fifth of sum lr is about the last half of the epochs:
    a loss linear in that time is still falling, though its last epochs barely move it."""
    opts = _opts(100, "cosine")
    s = lr_time(opts, np.arange(0, 101, 10))
    assert s[0] == 0 and s[-1] == pytest.approx(51.0, rel=0.01)  # (0.02 + 0.98 / 2) * 100
    assert np.sum(s > 0.8 * s[-1]) == 6  # epochs 50 to 100
    conv = measure_convergence(_history(10 - s / 10), opts)
    # counted from the last evaluation before the tail (epoch 40): (s_100 - s_40) / s_100 = 0.31
    assert conv["verdict"] == "still_falling" and conv["tail_share"] == pytest.approx((s[-1] - s[4]) / s[-1])


def test_a_short_kl_run_still_falling_warns(square, tmp_path, capsys):
    """10 epochs of the cosine schedule: the loss falls by 0.9 where 100 epochs take it down by 3.9."""
    problem, system, fwd = square
    p = load_problem_text(SQUARE, overrides=["train.algorithm=kl", "train.epochs=10", "train.hidden=[16]",
                                             "train.particles=100", "train.loss_snapshots=3", "train.lr=5e-3"])
    meta = run_train(p, system, fwd, tmp_path / "kl")
    assert meta["convergence"]["verdict"] == "still_falling"
    err = capsys.readouterr().err
    assert "warning: train: the kl loss is still falling" in err
    assert len(meta["warnings"]) == 1 and meta["warnings"][0] in err  # kept for a cached rerun


def test_laws_with_nothing_fitted_say_so():
    assert train_fit({"algorithm": "gramian"})["status"] == "none"
    assert train_fit({"algorithm": "score"})["status"] == "unknown"  # an artifact of an earlier version


def test_the_cli_warns_on_stderr_and_exits_0(tmp_path):
    path = tmp_path / "square.yaml"
    path.write_text(SQUARE)
    runner = CliRunner(env={"NO_COLOR": "1", "COLUMNS": "200", "DIFFPLAN_CACHE_DIR": None, "DIFFPLAN_THREADS": None})
    out = runner.invoke(app, ["train", str(path), "--set", "train.epochs=5", "--set", "forward.particles=300",
                              "--cache-dir", str(tmp_path / "cache")])
    assert out.exit_code == 0, out.stderr
    assert "warning: train: the score network fits its KDE targets poorly" in out.stderr
    assert "warning" not in out.stdout
    # the cached artifact warns again: a rerun must not hide why the law may be poor
    again = runner.invoke(app, ["train", str(path), "--set", "train.epochs=5", "--set", "forward.particles=300",
                                "--cache-dir", str(tmp_path / "cache")])
    assert "train cached" in again.stderr and "warning: train: the score network fits" in again.stderr
