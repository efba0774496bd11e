"""`--threads N` / `DIFFPLAN_THREADS`: reaches torch inside each stage, is restored after, keys nothing."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from diffplan.cli import app
from diffplan.errors import DiffplanError
from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline, cpu_threads
from diffplan.problem.loader import load_problem
from diffplan.stages import train as train_pkg
from diffplan.stages.forward import stage as forward_mod
from diffplan.stages.rollout import stage as rollout_mod
from diffplan.stages.train import kl as kl_mod

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "problems" / "integrator2d.yaml"  # 200 particles, 5 snapshots, train: kde
BEFORE = 2  # the count outside the stages; differs from the 1 the tests ask for


@pytest.fixture(autouse=True)
def _outside_count():
    saved = torch.get_num_threads()
    torch.set_num_threads(BEFORE)
    yield
    torch.set_num_threads(saved)


def _spy(monkeypatch, module, name: str) -> list[int]:
    """Wrap module.name so that every call records torch's thread count at that moment."""
    seen: list[int] = []
    real = getattr(module, name)

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, spy)
    return seen


def test_cpu_threads_sets_and_restores():
    with cpu_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == BEFORE
    with cpu_threads(0):  # 0: leave torch's own setting alone
        assert torch.get_num_threads() == BEFORE
    with pytest.raises(RuntimeError), cpu_threads(1):
        raise RuntimeError("a stage fails")
    assert torch.get_num_threads() == BEFORE


def test_pipeline_runs_every_stage_on_the_chosen_threads(tmp_path, monkeypatch):
    seen = {"forward": _spy(monkeypatch, forward_mod, "run_forward"),
            "train": _spy(monkeypatch, train_pkg, "run_train"),
            "rollout": _spy(monkeypatch, rollout_mod, "run_rollout")}
    pipe = Pipeline(load_problem(TINY), cache=Cache(tmp_path / "cache"), threads=1)
    pipe.get("rollout")
    assert seen == {"forward": [1], "train": [1], "rollout": [1]}
    assert torch.get_num_threads() == BEFORE  # restored after the stages


def test_kl_training_is_no_longer_pinned_to_one_thread(tmp_path, monkeypatch):
    seen = _spy(monkeypatch, kl_mod, "fit")
    prob = load_problem(TINY, ["train.algorithm=kl", "train.epochs=2", "train.hidden=[8]",
                               "train.particles=32"])
    Pipeline(prob, cache=Cache(tmp_path / "cache"), threads=2).get("train")
    assert seen == [2]


def test_threads_are_not_part_of_any_key(tmp_path):
    prob = load_problem(TINY)
    keys = [[Pipeline(prob, cache=Cache(tmp_path), threads=n).key(s) for s in ("forward", "train", "rollout")]
            for n in (0, 1, 3)]
    assert keys[0] == keys[1] == keys[2]
    with pytest.raises(DiffplanError, match="threads"):
        Pipeline(prob, cache=Cache(tmp_path), threads=-1)


def test_cli_flag_and_environment_reach_the_stage_and_a_new_count_reuses_the_cache(tmp_path, monkeypatch):
    seen = _spy(monkeypatch, forward_mod, "run_forward")
    runner = CliRunner()
    args = ["forward", str(TINY), "--json", "--cache-dir", str(tmp_path / "cache")]
    first = runner.invoke(app, args + ["--threads", "1"], env={"DIFFPLAN_THREADS": None})
    assert first.exit_code == 0, first.output
    assert seen == [1] and torch.get_num_threads() == BEFORE
    # another count, from the environment this time: the same key, nothing recomputed
    again = runner.invoke(app, args, env={"DIFFPLAN_THREADS": "3"})
    assert again.exit_code == 0, again.output
    assert seen == [1]
    assert json.loads(again.stdout)["key"] == json.loads(first.stdout)["key"]
    # --force recomputes, and the environment's count is the one used
    forced = runner.invoke(app, args + ["--force"], env={"DIFFPLAN_THREADS": "3"})
    assert forced.exit_code == 0, forced.output
    assert seen == [1, 3]


@pytest.mark.parametrize("how", ["flag", "env"])
def test_negative_threads_exit_2_with_a_message(tmp_path, how):
    args = [sys.executable, "-m", "diffplan", "train", str(TINY)] + (["--threads", "-1"] if how == "flag" else [])
    env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "200", "DIFFPLAN_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("DIFFPLAN_THREADS", None)
    if how == "env":
        env["DIFFPLAN_THREADS"] = "-1"
    out = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "--threads" in out.stderr and ("DIFFPLAN_THREADS" in out.stderr or how == "flag")
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "cache").exists()  # refused before anything ran


def test_an_explicit_thread_count_wins_over_the_measured_default(monkeypatch):
    from diffplan.pipeline import threads as th

    def no_probe(*a, **k):
        raise AssertionError("the probe ran although the user chose a count")

    before = torch.get_num_threads()
    with cpu_threads(2):
        monkeypatch.setattr(th, "_probe_seconds", no_probe)
        with th.compute_threads("cpu") as info:
            assert torch.get_num_threads() == 2 and info == {"threads": 2, "workers": 2, "probe_speedup": None}
    assert th.chosen_threads() == 0 and torch.get_num_threads() == before


@pytest.mark.parametrize("one, many, expected", [(1.0, 0.55, 2), (1.0, 0.95, 2), (1.0, 1.1, 1), (1.0, 3.0, 1)])
def test_the_default_count_is_the_one_the_probe_measures_faster(monkeypatch, one, many, expected):
    # two threads used unless they are slower than one: a busy other core makes them so
    from diffplan.pipeline import threads as th

    monkeypatch.setattr(th, "_probe_seconds", lambda n, reps=3, layer=None: one if n == 1 else many)
    torch.set_num_threads(2)
    with th.compute_threads("cpu") as info:
        assert torch.get_num_threads() == expected == info["threads"]
        assert info["probe_speedup"] == pytest.approx(one / many, rel=1e-3)
        assert info["workers"] == 2  # the KDE snapshots use every core whatever the probe says
    assert torch.get_num_threads() == 2
    with th.compute_threads("cuda") as info:  # a GPU run leaves the CPU count alone
        assert torch.get_num_threads() == 2 and info["probe_speedup"] is None and info["workers"] == 1


def test_the_probe_times_a_real_block():
    from diffplan.pipeline.threads import _probe_seconds, probe_threads

    assert 0 < _probe_seconds(1, reps=1) < 5
    assert probe_threads(1) == (1, 1.0)  # one core: nothing to measure
