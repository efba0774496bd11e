"""The registries own their plug-ins: option choices, cache folders and stage order come from them."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from diffplan.errors import ProblemError, StageError
from diffplan.numerics.kde import BANDWIDTH_RULES
from diffplan.numerics.nets import ACTIVATIONS
from diffplan.pipeline.cache import Cache
from diffplan.pipeline.registry import STAGES
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem
from diffplan.problem.options import ForwardOptions, TrainOptions
from diffplan.stages.forward.processes import PROCESSES
from diffplan.stages.forward.stage import resolve_process
from diffplan.stages.train import ALGORITHMS, load_controller

PROBLEMS = Path(__file__).resolve().parent / "problems"


def _choices(cls, name: str) -> tuple:
    return next(f.metadata["choices"] for f in dataclasses.fields(cls) if f.name == name)


@pytest.mark.parametrize("cls, name, registry, auto", [
    (TrainOptions, "algorithm", tuple(ALGORITHMS), True),
    (ForwardOptions, "process", tuple(n for n, pick in PROCESSES.items() if pick), True),
    (TrainOptions, "activation", tuple(ACTIVATIONS), False),
    (TrainOptions, "bandwidth", BANDWIDTH_RULES, False),
])
def test_option_choices_are_the_registry_keys(cls, name, registry, auto):
    assert _choices(cls, name) == (("auto",) if auto else ()) + registry


def test_every_algorithm_has_a_train_block_and_its_process_is_a_process():
    p = load_problem(PROBLEMS / "integrator2d.yaml", [f"train.{a}.epochs=7" for a in ALGORITHMS])
    assert p.train.epochs == 7  # the resolved algorithm's block applied; the others validated
    assert all(a.process in PROCESSES for a in ALGORITHMS.values())
    with pytest.raises(ProblemError, match="train.nope"):
        load_problem(PROBLEMS / "integrator2d.yaml", ["train.nope.epochs=7"])


def test_the_forward_process_follows_the_algorithm_entry():
    base = PROBLEMS / "integrator2d.yaml"
    for name, algo in ALGORITHMS.items():
        if algo.needs_lti:
            continue
        assert resolve_process(load_problem(base, [f"train.algorithm={name}"])) == algo.process
    warm = load_problem(base, ["train.algorithm=kl", "train.init=score"])
    assert resolve_process(warm) == ALGORITHMS["score"].process != ALGORITHMS["kl"].process


def test_registry_imports_without_torch():
    code = ("import sys\nimport diffplan.problem.options, diffplan.pipeline.registry\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "NO-TORCH", out.stderr


def test_stage_registry_orders_the_pipeline_and_names_the_cache_folders(tmp_path):
    assert list(STAGES) == ["check", "forward", "train", "start_forward", "start_train", "rollout", "robustness",
                            "report"]
    for name, st in STAGES.items():  # upstream stages come earlier
        assert all(list(STAGES).index(up) < list(STAGES).index(name) for up in st.upstream)
    pipe = Pipeline(load_problem(PROBLEMS / "integrator2d.yaml"), cache=Cache(tmp_path))
    # a bounded domain: the law at a stage outside the box is the projection's (DesignRange)
    assert list(pipe.material("rollout"))[-5:] == ["algorithm", "plot", "outside_domain", "kl_series", "target_miss"]
    assert list(pipe.material("forward"))[-1] == "process"
    assert pipe.upstream_keys("report").keys() == {"check", "forward", "train", "rollout"}
    (tmp_path / "somethingelse").mkdir()
    assert Cache(tmp_path).foreign_content() == "somethingelse"
    for name in STAGES:
        (tmp_path / name).mkdir()
    (tmp_path / "somethingelse").rmdir()
    assert Cache(tmp_path).foreign_content() is None


def test_unknown_algorithm_in_an_artifact_is_refused(tmp_path):
    p = load_problem(PROBLEMS / "integrator2d.yaml")
    expected = r"unknown algorithm 'nope': expected one of \['gramian', 'kde', 'kl', 'score'\]"
    with pytest.raises(StageError, match=expected):
        load_controller(tmp_path, {"algorithm": "nope"}, p, None, None)
