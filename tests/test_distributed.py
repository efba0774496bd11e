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

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("distributed")

# the project's smallest problem, as a score law: 60 steps of a global batch of 255
PROBLEM = str(Path(__file__).resolve().parent / "problems" / "integrator2d.yaml")
SETS = ["train.algorithm=score", "forward.particles=300", "train.epochs=60", "train.batch_size=255",
        "train.hidden=[32, 32]", "train.extra_queries=50"]


# Algorithm 1 from random weights: 50 epochs of 255 particles (shares of 128 and 127) through 20 Euler steps
KL_SETS = ["train.algorithm=kl", "train.init=none", "forward.particles=300", "train.kl.epochs=50",
           "train.kl.particles=255", "train.hidden=[32, 32]", "train.kl.lr=3e-3"]


def _train_cmd(cache: str, *launcher: str, sets=SETS) -> tuple[list[str], dict]:
    env = {**os.environ, "NO_COLOR": "1"}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    return [*launcher, "-m", "diffplan", "train", PROBLEM, *(a for x in sets for a in ("--set", x)), "--threads", "1",
            "--cache-dir", cache], env


def _train(cwd: Path, cache: str, *launcher: str, sets=SETS) -> Path:
    cmd, env = _train_cmd(cache, *launcher, sets=sets)
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    (path,) = [ln for ln in out.stdout.splitlines() if ln.strip()]  # rank 0 alone prints the artifact
    return Path(path)


@pytest.fixture(scope="module")
def one(tmp_path_factory) -> Path:
    """The score law trained in one process."""
    return _train(tmp_path_factory.mktemp("one"), "one", sys.executable)


def test_two_gloo_ranks_train_the_one_process_model(one, tmp_path):
    """60 steps of a global batch of 255 (shares of 128 and 127), 5 snapshots of targets split 3 / 2:
    the targets are the one process's bit for bit, the weights and losses to float tolerance."""
    two = _train(tmp_path, "two", sys.executable, "-m", "torch.distributed.run", "--standalone",
                 "--nproc-per-node", "2")
    assert np.array_equal(np.load(one / "targets.npy"), np.load(two / "targets.npy"))
    ha = _same_model(one, two, 60)
    split = json.loads((two / "manifest.json").read_text())["meta"]["data_parallel"]
    assert split == {"ranks": 2, "snapshots": 3, "batch": 128}  # rank 0's part of the work
    assert "data_parallel" not in json.loads((one / "manifest.json").read_text())["meta"]
    # the 60 steps did learn something: 0.91 of the first held-out loss at 590ef24 (the extra
    # queries' targets capped and the scale the particles' since, which leaves the fit more to learn)
    assert ha[-1]["val"] < 0.95 * ha[0]["val"]
    assert not list(Path(tempfile.gettempdir()).glob("diffplan-rank1-*"))  # rank 1 left no scratch folder


def test_two_nodes_joined_by_torchruns_rendezvous_train_the_one_process_model(one, tmp_path):
    """Two torchrun launchers of one process each, as on two nodes (`--nnodes 2`, the c10d
    rendezvous on 127.0.0.1), sharing one cache folder as a cluster shares a network filesystem:
    the global rank 0, on whichever node it lands (LOCAL_RANK is 0 on both), writes the model."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    procs = []
    for node in (0, 1):
        cmd, env = _train_cmd(str(tmp_path / "shared"), sys.executable, "-m", "torch.distributed.run", "--nnodes",
                              "2", "--nproc-per-node", "1", "--node-rank", str(node), "--rdzv-backend", "c10d",
                              "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "diffplan-test")
        procs.append(subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in outs]
    (path,) = [ln for out, _ in outs for ln in out.splitlines() if ln.strip()]  # one rank 0 in all
    _same_model(one, Path(path), 60)
    assert json.loads((Path(path) / "manifest.json").read_text())["meta"]["data_parallel"]["ranks"] == 2


def _same_model(one: Path, two: Path, epochs: int) -> list:
    assert one.name == two.name  # the same key: the ranks are not part of it
    a = torch.load(one / "weights.pt", weights_only=True)
    b = torch.load(two / "weights.pt", weights_only=True)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    ha = json.loads((one / "manifest.json").read_text())["meta"]["history"]
    hb = json.loads((two / "manifest.json").read_text())["meta"]["history"]
    assert [h["epoch"] for h in ha] == [h["epoch"] for h in hb] and ha[-1]["epoch"] == epochs
    for x, y in zip(ha, hb):
        assert x["val"] == pytest.approx(y["val"], rel=1e-5)
        if x["train"] is not None:
            assert x["train"] == pytest.approx(y["train"], rel=1e-5)
    return ha


def test_two_gloo_ranks_train_the_one_process_kl_law(tmp_path):
    """Algorithm 1 split over two ranks (each rolls out its share of the 255 particles; the states
    are gathered with gradients for the energy distance, which is not a sum over particles): the
    one process's weights and losses to float tolerance after 50 epochs."""
    one = _train(tmp_path, "one", sys.executable, sets=KL_SETS)
    two = _train(tmp_path, "two", sys.executable, "-m", "torch.distributed.run", "--standalone",
                 "--nproc-per-node", "2", sets=KL_SETS)
    history = _same_model(one, two, 50)
    split = json.loads((two / "manifest.json").read_text())["meta"]["data_parallel"]
    assert split == {"ranks": 2, "particles": 128}  # rank 0 rolled out its share, not all 255
    assert min(h["val"] for h in history) < 0.9 * history[0]["val"]  # the 50 epochs did learn


def test_gather_rows_is_the_identity_in_one_process_of_a_group(tmp_path):
    """gather_rows in a group of one: the rows unchanged, the gradient passed through."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'rdv'}", rank=0, world_size=1)
    try:
        x = torch.arange(6.0).reshape(3, 2).requires_grad_()
        y = distributed.gather_rows(x * 2, [3])
        assert torch.equal(y, x.detach() * 2)
        y.sum().backward()
        assert torch.equal(x.grad, torch.full((3, 2), 2.0))
    finally:
        dist.destroy_process_group()


def test_resume_is_refused_before_the_group_forms(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert distributed.launched()
    with pytest.raises(DiffplanError, match="--resume is for one process"):
        distributed.train(Pipeline(load_problem(PROBLEM, SETS), cache=Cache(tmp_path / "c")),
                          resume=True)
    assert not torch.distributed.is_initialized()
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert not distributed.launched()
