"""Data-parallel training under torchrun: two gloo ranks give one process's model (same global batch)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import DiffplanError
from diffplan.pipeline import distributed
from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem

# the project's smallest problem, as a score law: 60 steps of a global batch of 255
PROBLEM = str(Path(__file__).resolve().parent / "problems" / "integrator2d.yaml")
SETS = ["train.algorithm=score", "forward.particles=300", "train.epochs=60", "train.batch_size=255",
        "train.hidden=[32, 32]", "train.extra_queries=50"]


def _train(cwd: Path, cache: str, *launcher: str) -> Path:
    env = {**os.environ, "NO_COLOR": "1"}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [*launcher, "-m", "diffplan", "train", PROBLEM, *(a for x in SETS for a in ("--set", x)), "--threads", "1",
           "--cache-dir", cache]
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    (path,) = [ln for ln in out.stdout.splitlines() if ln.strip()]  # rank 0 alone prints the artifact
    return Path(path)


def test_two_gloo_ranks_train_the_one_process_model(tmp_path):
    """60 steps of a global batch of 255 (shares of 128 and 127), 5 snapshots of targets split 3 / 2:
    the targets are the one process's bit for bit, the weights and losses to float tolerance."""
    one = _train(tmp_path, "one", sys.executable)
    two = _train(tmp_path, "two", sys.executable, "-m", "torch.distributed.run", "--standalone",
                 "--nproc-per-node", "2")
    assert one.name == two.name  # the same key: the ranks are not part of it
    assert np.array_equal(np.load(one / "targets.npy"), np.load(two / "targets.npy"))
    a = torch.load(one / "weights.pt", weights_only=True)
    b = torch.load(two / "weights.pt", weights_only=True)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    ha = json.loads((one / "manifest.json").read_text())["meta"]["history"]
    hb = json.loads((two / "manifest.json").read_text())["meta"]["history"]
    assert [h["epoch"] for h in ha] == [h["epoch"] for h in hb] and ha[-1]["epoch"] == 60
    for x, y in zip(ha, hb):
        assert x["val"] == pytest.approx(y["val"], rel=1e-5)
        assert (x["train"] is None) == (y["train"] is None)
        if x["train"] is not None:
            assert x["train"] == pytest.approx(y["train"], rel=1e-5)
    assert ha[-1]["val"] < 0.9 * ha[0]["val"]  # the 60 steps did learn something
    assert not list(Path(tempfile.gettempdir()).glob("diffplan-rank1-*"))  # rank 1 left no scratch folder


@pytest.mark.parametrize("setting, says", [("train.algorithm=kl", "kl is not split yet")])
def test_what_is_not_split_is_refused_before_the_group_forms(tmp_path, monkeypatch, setting, says):
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert distributed.launched()
    pipe = Pipeline(load_problem(PROBLEM, [*SETS, setting]), cache=Cache(tmp_path / "c"))
    with pytest.raises(DiffplanError, match=says):
        distributed.train(pipe)
    with pytest.raises(DiffplanError, match="--resume is for one process"):
        distributed.train(Pipeline(load_problem(PROBLEM, SETS), cache=Cache(tmp_path / "c")),
                          resume=True)
    assert not torch.distributed.is_initialized()
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert not distributed.launched()
