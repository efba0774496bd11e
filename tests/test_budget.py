"""`--budget` / `budget:`: durations, the sizes it scales, the cost model's laws, a plan that is the
same on every later command (so the keys are), and the refusals. How close a real run comes to
its budget is measured in `benchmarks/budget.py`, never here."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from diffplan.pipeline.budget import Knob, _times, _work, format_duration, knobs, parse_duration, plan_budget
from diffplan.pipeline.cache import Cache
from diffplan.problem.loader import load_problem

ROOT = Path(__file__).resolve().parent.parent

# the project's smallest problem as a score law whose sizes are the file's (the budget scales
# those, never --set ones)
_SMALLEST = (Path(__file__).resolve().parent / "problems" / "integrator2d.yaml").read_text()
_SIZES = ("forward: {particles: 200, snapshots: 5}\n"
          "# the KDE as it was before train.walls renormalised it at the walls: the tests on this file were calibrated so\n"
          "train: {algorithm: kde, walls: none}\n",
          "forward: {particles: 400, snapshots: 5}\n"
          "train: {algorithm: score, epochs: 200, batch_size: 512, hidden: [32, 32], extra_queries: 100}\n")
assert _SIZES[0] in _SMALLEST
TINY = _SMALLEST.replace(*_SIZES) + "report: {animate: false}\n"


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


@pytest.mark.parametrize("text,seconds", [("90s", 90), ("5m", 300), ("2m30s", 150), ("1h", 3600), ("300", 300),
                                          ("1.5m", 90), (" 2 m ", 120), (45, 45)])
def test_durations(text, seconds):
    assert parse_duration(text) == seconds


@pytest.mark.parametrize("text", ["5 minutes", "0", "0s", "-3m", "m", "", "3x"])
def test_bad_durations_are_refused(text):
    with pytest.raises(ValueError, match="expected a time"):
        parse_duration(text)


def test_format_duration():
    assert format_duration(42.4) == "42 s" and format_duration(90) == "1 min 30 s"
    assert format_duration(300) == "5 min 0 s"


def test_a_knob_scales_to_two_digits_within_its_range():
    k = Knob("forward.particles", 2000, 500, 100_000)
    assert k.at(1.0) == 2000 and k.at(1.37) == 2700 and k.at(4.5678) == 9100
    assert k.at(0.01) == 500 and k.at(1000.0) == 100_000


def test_the_knobs_follow_the_algorithm_and_leave_what_the_command_line_set(tiny):
    score = load_problem(tiny)
    assert [k.option for k in knobs(score, set())] == ["forward.particles", "train.epochs", "train.extra_queries"]
    assert [k.base for k in knobs(score, set())] == [400, 200, 100]
    assert [k.option for k in knobs(score, {"train.epochs"})] == ["forward.particles", "train.extra_queries"]
    kl = load_problem(tiny, ["train.algorithm=kl", "train.kl.epochs=30"])
    assert [(k.option, k.base) for k in knobs(kl, set())] == [("train.kl.epochs", 30)]
    assert knobs(kl, {"train.epochs"}) == []  # train.epochs on the command line is kl's epochs too
    # Algorithm 1 from the score network: the warm start's fit (its options in train.score) and kl's epochs
    warm = load_problem(tiny, ["train.algorithm=kl", "train.init=score", "train.kl.epochs=30"])
    assert [(k.option, k.base) for k in knobs(warm, set())] == [
        ("forward.particles", 400), ("train.score.epochs", 200), ("train.score.extra_queries", 100),
        ("train.kl.epochs", 30)]
    assert [k.option for k in knobs(warm, {"train.epochs"})] == ["forward.particles", "train.score.extra_queries"]
    assert [k.option for k in knobs(warm, {"train.score.epochs"})] == [
        "forward.particles", "train.score.extra_queries", "train.kl.epochs"]
    assert [k.option for k in knobs(load_problem(tiny, ["train.algorithm=kde"]), set())] == ["forward.particles"]
    lti = load_problem(ROOT / "problems" / "lti_bistable.yaml")
    assert knobs(lti, set()) == []  # the closed form has no size to scale


def test_the_cost_model_counts_work_as_the_stages_do():
    """KDE terms grow like particles x (fitted + extra) per snapshot; fit steps like epochs; about
    100 validations whatever the epochs; the fit's diagnostics like (at most 2000) held-out rows x
    particles; a
    rollout's work does not grow with the forward cloud unless its field sums over it (the
    handover, the kde law)."""
    p = SimpleNamespace(forward=SimpleNamespace(particles=1000, snapshots=50),
                        train=SimpleNamespace(fit_particles=0, extra_queries=500, epochs=2000, batch_size=4096,
                                              val_fraction=0.1),
                        rollout=SimpleNamespace(particles=2000, handover=0.0))
    base = _work("train", "targets", p, {}, "score")
    assert base == 50 * 1500 * 1000
    double = {"forward.particles": 2000, "train.extra_queries": 1000}
    assert _work("train", "targets", p, double, "score") == 4 * base
    assert _work("train", "steps", p, {"train.epochs": 6000}, "score") == 3 * _work("train", "steps", p, {}, "score")
    assert _work("train", "evals", p, {}, "score") == 101 * (7500 + 2000)  # 1 + 2000 // 20 validations
    assert _work("train", "evals", p, {"train.epochs": 2050}, "score") == (1 + 2050 // 20) * (7500 + 2000)
    assert _work("train", "warm-up", p, double, "score") == 1.0  # paid once
    # the fit's diagnostics: the targets' noise at 2000 of the held-out rows, each from KDEs of the particles
    assert _work("train", "rest", p, {}, "score") == 2000 * 1000
    assert _work("train", "rest", p, double, "score") == 2000 * 2000
    p.forward.snapshots = 10  # 1500 held-out rows
    assert _work("train", "rest", p, {}, "score") == 1500 * 1000
    p.forward.snapshots = 50
    assert _work("forward", "all", p, double, "score") == 2 * _work("forward", "all", p, {}, "score")
    assert _work("rollout", "all", p, double, "score") == _work("rollout", "all", p, {}, "score")
    p.rollout.handover = 0.1
    assert _work("rollout", "all", p, double, "score") == 2 * _work("rollout", "all", p, {}, "score")


def test_the_step_rate_is_the_median_of_the_second_half_and_the_rest_is_warm_up():
    """A fit of 100 steps, 10 per validation: 20 ms a step, the first ten 50 ms (warm-up) and one
    stretch in the second half at 200 ms (another process): the rate is 20 ms, the warm-up the
    excess of the first stretch and of the slowed one (the rate is not taken from either)."""
    per = [0.05] + [0.02] * 6 + [0.2] + [0.02] * 2
    marks, t = [[0, 0.0]], 0.0
    for i, rate in enumerate(per):
        t += 10 * rate
        marks.append([10 * (i + 1), t])
    art = SimpleNamespace(manifest={"wall_s": t + 3.0},
                          meta={"timing": {"targets_s": 1.0, "fit_s": t + 0.5, "eval_s": 0.5, "step_marks": marks}})
    parts = _times("train", art)
    assert parts["steps"] == pytest.approx(100 * 0.02)
    assert parts["warm-up"] == pytest.approx(t - 100 * 0.02)
    assert parts["evals"] == pytest.approx(0.5) and parts["targets"] == 1.0
    assert parts["rest"] == pytest.approx(1.5)
    assert _times("forward", SimpleNamespace(manifest={"wall_s": 2.0}, meta={})) == {"all": 2.0}


def test_a_plan_fills_its_budget_and_is_the_same_from_the_cache(tiny, tmp_path):
    cache = Cache(tmp_path / "cache")
    assert plan_budget(tiny, [], 30.0, cache=cache, measure=False) is None  # nothing measured yet ...
    assert not any((tmp_path / "cache").glob("*/*/manifest.json"))  # ... and nothing computed
    short = plan_budget(tiny, [], 30.0, cache=cache)
    assert short.note == "" and abs(short.total - 30.0) <= 0.15 * 30.0  # two-digit sizes, near the root
    longer = plan_budget(tiny, [], 60.0, cache=cache)
    assert all(longer.values[k][1] >= short.values[k][1] for k in short.values)
    assert longer.values["train.epochs"][1] > short.values["train.epochs"][1]
    again = plan_budget(tiny, [], 30.0, cache=cache, measure=False)  # the probe from the cache: same sizes
    assert again.values == short.values and again.estimate == short.estimate
    kept = plan_budget(tiny, ["train.epochs=150"], 30.0, cache=cache)
    assert "train.epochs" not in kept.values and kept.values["forward.particles"][1] > 400
    tight = plan_budget(tiny, [], 1.0, cache=cache)
    assert tight.note.startswith("the budget is too short")
    assert [v for _, v in tight.values.values()] == [500, 100, 200]  # every knob at its minimum
    assert {k for k, _, _ in tight.resolved} == set(tight.values) and all("budget 1 s" in why
                                                                         for _, _, why in tight.resolved)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "200"}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    return subprocess.run([sys.executable, "-m", "diffplan", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_the_budget_is_printed_up_front_and_a_second_command_computes_nothing(tiny, tmp_path):
    first = _cli("train", str(tiny), "--budget", "25s", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    lines = first.stderr.splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.startswith("budget 25 s: forward.particles 400 -> "))
    assert lines[i + 1].startswith("  estimated ") and "train " in lines[i + 1]
    assert i < next(j for j, ln in enumerate(lines) if "running train (tiny)" in ln)  # before the work
    assert "budget: measuring this machine" in first.stderr
    second = _cli("train", str(tiny), "--budget", "25s", cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    assert "running" not in second.stderr and "measuring" not in second.stderr and "train cached" in second.stderr
    assert lines[i] in second.stderr.splitlines()  # the same sizes, so the same keys
    # the file's `budget:` is the same budget; status shows what it chose, and why
    (tmp_path / "with_key.yaml").write_text(TINY + "budget: 25s\n")
    status = _cli("status", str(tmp_path / "with_key.yaml"), "--json", cwd=tmp_path)
    assert status.returncode == 0, status.stderr
    rows = {r["stage"]: r for r in json.loads(status.stdout)}
    assert rows["train"]["state"] == "cached"
    chosen = {a["option"]: a for r in rows.values() for a in r["auto"] if "budget 25 s" in a["reason"]}
    assert set(chosen) == {"forward.particles", "train.epochs", "train.extra_queries"}


def test_a_bad_budget_names_the_file_line_and_field(tiny, tmp_path):
    (tmp_path / "bad.yaml").write_text(TINY + "budget: soon\n")
    out = _cli("check", str(tmp_path / "bad.yaml"), cwd=tmp_path)
    assert out.returncode == 2
    assert f"bad.yaml:{TINY.count(chr(10)) + 1}" in out.stderr
    assert "budget" in out.stderr and "expected a time" in out.stderr
    assert "Traceback" not in out.stderr
    flag = _cli("train", str(tiny), "--budget", "0", cwd=tmp_path)
    assert flag.returncode == 2 and "budget" in flag.stderr and "above zero" in flag.stderr


def test_status_does_not_measure(tiny, tmp_path):
    out = _cli("status", str(tiny), "--budget", "1m", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "budget: not planned yet" in out.stderr and not (tmp_path / ".diffplan" / "train").exists()


def test_a_warm_started_kl_is_planned_from_its_two_phases(tiny, tmp_path):
    """Algorithm 1 from the score network (what auto picks for deep brackets): the probe runs both
    phases, its train time splits into the score fit's parts and kl's, and a longer budget buys
    more of each."""
    over = ["train.algorithm=kl", "train.init=score", "train.kl.epochs=30", "train.kl.particles=100",
            "train.kl.loss_snapshots=2"]
    cache = Cache(tmp_path / "c")
    short = plan_budget(tiny, over, 20.0, cache=cache, threads=1)
    assert set(short.values) == {"forward.particles", "train.score.epochs", "train.score.extra_queries"}
    assert "train.kl.epochs" not in short.values  # set on the command line: the user's
    assert short.estimate["train"] > 0 and short.estimate["probe"] > 0
    longer = plan_budget(tiny, over, 60.0, cache=cache, threads=1, measure=False)  # the probe is cached
    assert all(longer.values[k][1] >= short.values[k][1] for k in short.values)
    assert longer.total > short.total
    assert longer.values["train.score.epochs"][1] > short.values["train.score.epochs"][1]
    # with kl's epochs free: below the base sizes the fine-tune gives way first (down to 0 epochs,
    # the score law), then the score fit shrinks; above them both grow
    plans = [plan_budget(tiny, over[:2], b, cache=cache, threads=1) for b in (5.0, 15.0, 25.0, 40.0, 300.0)]
    kl = [p.values["train.kl.epochs"][1] for p in plans]
    early = [tuple(v for k, (_, v) in p.values.items() if k != "train.kl.epochs") for p in plans]
    base_kl = plans[0].values["train.kl.epochs"][0]
    assert kl == sorted(kl) and kl[0] == 0 and kl[-1] > base_kl, kl
    assert all(all(a <= b for a, b in zip(e, f)) for e, f in zip(early, early[1:])), early
    # while the fine-tune is shortened, the score fit keeps one set of sizes (its base, within the knobs' ranges)
    assert len({e for e, k in zip(early, kl) if 0 < k < base_kl}) <= 1, (early, kl)
    totals = [p.total for p in plans]
    assert totals == sorted(totals)


def test_the_parts_of_a_warm_started_kl_are_its_score_fit_and_its_epochs():
    marks = [[0, 0.0], [10, 1.0], [20, 2.0], [30, 3.0]]
    art = SimpleNamespace(manifest={"wall_s": 20.0}, meta={
        "timing": {"fit_s": 8.0, "s_per_epoch": 0.8},
        "init": {"timing": {"targets_s": 4.0, "fit_s": 3.5, "eval_s": 0.5, "step_marks": marks}}})
    parts = _times("train", art)
    assert parts["kl"] == 8.0 and parts["targets"] == 4.0 and parts["evals"] == 0.5
    assert parts["steps"] == pytest.approx(3.0) and parts["rest"] == pytest.approx(20.0 - 8.0 - 4.0 - 3.5)
    p = SimpleNamespace(forward=SimpleNamespace(particles=1000, snapshots=10),
                        train=SimpleNamespace(epochs=30, fit_particles=0, extra_queries=0),
                        train_init=SimpleNamespace(fit_particles=0, extra_queries=500, epochs=2000, val_fraction=0.1),
                        rollout=SimpleNamespace(particles=2000, handover=0.0))
    assert _work("train", "kl", p, {"train.kl.epochs": 60}, "kl") == 60
    assert _work("train", "targets", p, {}, "kl") == 10 * 1500 * 1000
    assert _work("train", "steps", p, {"train.score.epochs": 500}, "kl") == 500
    assert _work("train", "steps", p, {"train.epochs": 500}, "kl") == 2000  # not the score fit's option
