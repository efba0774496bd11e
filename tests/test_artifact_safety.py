"""Loading an artifact never unpickles arbitrary objects."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import StageError
from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem
from diffplan.stages.forward.stage import load_forward
from diffplan.stages.train import load_controller

ROOT = Path(__file__).resolve().parent.parent
MARK = "PWNED_BY_PICKLE"


class Evil:
    def __reduce__(self):
        return (os.system, (f"touch {MARK}",))


@pytest.fixture()
def trained(tmp_path):
    prob = load_problem(ROOT / "tests" / "problems" / "integrator2d.yaml",
                        ["forward.particles=200", "forward.snapshots=5", "train.epochs=2",
                         "train.algorithm=score"])
    pipe = Pipeline(prob, cache=Cache(tmp_path / "cache"))
    return pipe, pipe.get("forward"), pipe.get("train")


def test_weights_with_a_pickled_object_are_refused(trained, tmp_path, monkeypatch):
    pipe, fwd, art = trained
    monkeypatch.chdir(tmp_path)
    weights = art.path / art.meta.get("weights", "weights.pt")
    torch.save({"evil": Evil()}, weights)
    with pytest.raises(StageError, match="cannot load the network weights"):
        load_controller(art.path, art.meta, pipe.problem, pipe.system, pipe.load("forward"))
    assert not (tmp_path / MARK).exists()


def test_particles_with_pickled_objects_are_refused(trained, tmp_path, monkeypatch):
    pipe, fwd, _ = trained
    monkeypatch.chdir(tmp_path)
    np.save(fwd.path / "times.npy", np.array([Evil()] * len(fwd.meta["times"]), dtype=object),
            allow_pickle=True)
    with pytest.raises(StageError, match="unreadable"):
        load_forward(fwd.path, fwd.meta)
    assert not (tmp_path / MARK).exists()
    # and through the cache the tampered entry is not even trusted (sizes no longer match)
    assert Cache(tmp_path / "cache").get("forward", fwd.key) is None
