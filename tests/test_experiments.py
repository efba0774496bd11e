"""Fast versions of the paper's four experiments, end to end through the pipeline.

Each runs check, forward, train, rollout and report on a shipped problem with
fewer particles and epochs (via overrides) and asserts a loose version of the
experiment's target, so that a regression in any stage shows. The full-size
figures are measured by `benchmarks/run_all.py`.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from diffplan.cache import Cache
from diffplan.loader import load_problem
from diffplan.pipeline import STAGES, Pipeline

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"


@pytest.fixture(autouse=True)
def _one_thread():
    # the CI machine has 2 cores; small tensors run faster on one thread
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def run(problem: str, overrides: list[str], cache_dir: Path) -> dict:
    prob = load_problem(PROBLEMS / problem, overrides)
    pipe = Pipeline(prob, cache=Cache(cache_dir), overrides=overrides)
    for stage in STAGES:
        pipe.get(stage)
    report = pipe.get("report")
    assert (report.path / report.meta["path"]).is_file()
    return pipe.get("rollout").meta["metrics"]


FAST_UNICYCLE = ["forward.particles=1500", "forward.snapshots=20", "train.epochs=400", "train.extra_queries=1500",
                 "rollout.particles=600", "rollout.target_samples=600"]


def test_unicycle_score(tmp_path):
    m = run("unicycle.yaml", FAST_UNICYCLE, tmp_path)
    assert m["energy_ratio"] <= 0.3, m
    assert m["mean_error"] <= 0.3, m


def test_unicycle_obstacles_score(tmp_path):
    m = run("unicycle_obstacles.yaml", FAST_UNICYCLE, tmp_path)
    assert m["in_obstacle_final"] == 0.0
    assert m["outside_domain_final"] == 0.0
    assert m["obstacle_crossed_fraction"] <= 0.01, m
    assert m["energy_ratio_plot"] <= 0.4, m
    # the shipped rollout hands over to the KDE field in the sparse regions only
    assert 0 < m["handover_share"] < 0.2, m
    _check_stragglers(tmp_path)


def _check_stragglers(cache_dir: Path) -> None:
    """benchmarks/stragglers.py on the run above: its counts are the artifact's."""
    import numpy as np
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import stragglers
    finally:
        sys.path.pop(0)
    import contextlib
    import io
    buf = io.StringIO()
    args = [str(PROBLEMS / "unicycle_obstacles.yaml"), "--cache-dir", str(cache_dir), "--radius", "1.0",
            "--region", "x=-0.6:0.6", "y=2.4:3"]
    for ov in FAST_UNICYCLE:
        args += ["--set", ov]
    with contextlib.redirect_stdout(buf):
        assert stragglers.main(args) == 0
    out = buf.getvalue()
    pipe = Pipeline(load_problem(PROBLEMS / "unicycle_obstacles.yaml", FAST_UNICYCLE), cache=Cache(cache_dir))
    d = pipe.get("rollout").path
    end, start = np.load(d / "terminal.npy"), np.load(d / "start.npy")
    centre = np.load(d / "target_samples.npy")[:, :2].mean(0)
    far = np.linalg.norm(end[:, :2] - centre, axis=1) > 1.0
    assert f": {int(far.sum())} of {len(end)} particles" in out, out
    shadow = (np.abs(start[:, 0]) <= 0.6) & (start[:, 1] >= 2.4)
    assert (f"{int(shadow.sum())}, of which {int((shadow & far).sum())} stragglers; "
            f"elsewhere: {int((~shadow & far).sum())}") in out, out
    assert 0 < far.sum() < len(end)  # a map with something on it, and a covariance without them
    # a region on a state the problem does not have is refused before anything runs
    with pytest.raises(SystemExit, match="STATE=LO:HI with STATE one of x, y, theta"):
        stragglers.main([str(PROBLEMS / "unicycle_obstacles.yaml"), "--cache-dir", str(cache_dir / "none"),
                         "--region", "z=0:1"])
    assert not (cache_dir / "none").exists()


def test_unicycle_obstacles_kl_warm_start(tmp_path):
    # the shipped kl: Algorithm 1 from the score network (fitted first), a few epochs of it here
    m = run("unicycle_obstacles.yaml", FAST_UNICYCLE + ["train.algorithm=kl", "train.kl.epochs=8",
                                                        "train.particles=300"], tmp_path)
    assert m["in_obstacle_final"] == 0.0
    assert m["obstacle_crossed_fraction"] <= 0.01, m
    assert m["energy_ratio_plot"] <= 0.4, m


def test_unicycle_kl_energy(tmp_path):
    m = run("unicycle.yaml", ["train.algorithm=kl", "train.loss=energy", "train.particles=300",
                              "train.epochs=80", "rollout.particles=600", "rollout.target_samples=600"],
            tmp_path)
    assert m["energy_ratio"] <= 0.3, m


def test_five_d_bilinear(tmp_path):
    # a higher lr than shipped: at 80 epochs the shipped 2e-3 has not converged
    m = run("five_d_bilinear.yaml", ["train.particles=300", "train.epochs=80", "train.lr=5e-3",
                                     "rollout.particles=600",
                                     "rollout.target_samples=600"], tmp_path)
    assert m["energy_ratio"] <= 0.3, m


def test_lti_bistable_gramian(tmp_path):
    m = run("lti_bistable.yaml", ["forward.particles=500", "rollout.particles=500"], tmp_path)
    # Dirac targets: nearly everyone ends on one of the two points, split evenly
    assert min(m["dirac_fraction"]) >= 0.4 and max(m["dirac_fraction"]) <= 0.6, m
    assert sum(m["dirac_fraction"]) >= 0.9, m


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NO_COLOR": "1"}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    return subprocess.run([sys.executable, "-m", "diffplan", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_run_twice_does_no_work_and_report_finds_the_latest(tmp_path):
    problem = ROOT / "tests" / "problems" / "integrator2d.yaml"
    args = ["--set", "forward.particles=400", "--set", "train.epochs=50", "--set", "rollout.particles=300",
            "--set", "rollout.target_samples=300"]
    first = _cli("run", str(problem), *args, "--json", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    doc = json.loads(first.stdout)
    assert Path(doc["report"]).is_file()
    assert "running train" in first.stderr
    second = _cli("run", str(problem), *args, "--json", cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    assert "running" not in second.stderr  # every stage came from the cache
    assert json.loads(second.stdout) == doc
    # `report` with no argument reports the most recent rollout (same overrides, so cached)
    latest = _cli("report", cwd=tmp_path)
    assert latest.returncode == 0, latest.stderr
    assert latest.stdout.strip() == doc["report"]
    md = _cli("report", "--format", "md", cwd=tmp_path)
    assert md.returncode == 0 and md.stdout.strip().endswith("report.md"), md.stderr
