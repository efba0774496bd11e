"""Fast versions of the paper's four experiments, end to end through the pipeline.

Each runs check, forward, train, rollout and report on a shipped problem with
fewer particles and epochs (via overrides). The thresholds are calibrated: each
test asserts within 2x of what its fast settings reach (`MEASURED`, covariance
error included), and a broken law on the same forward stage (zero control, and
the trained law's network back at random weights) must miss them, so the test can fail.
The full-size figures are measured by `benchmarks/run_all.py`.

Recalibrate (after a change that moves the figures) with
    DIFFPLAN_PRINT_METRICS=1 python -m pytest tests/test_experiments.py -s
which prints each test's metrics; the runs pin one thread, so they repeat bit
for bit on one machine.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"


# the CI machine has 2 cores; small tensors run faster on one thread (and MEASURED repeats)
pytestmark = pytest.mark.usefixtures("one_thread")


#: What each test's fast settings reach (2026-12-16, 2-core Intel Xeon CI machine, torch 2.13.0+cpu; the
#: three unicycle_* entries 2026-12-21, 2-core AMD EPYC, after FAST_UNICYCLE took batch 4096,
#: one thread; the two unicycle_obstacles_* entries 2026-12-25, 2-core AMD EPYC, with FAST_OBSTACLES
#: and the retaken steps; printed by the command in the module docstring). Each test asserts every figure
#: within 2x of these (fractions: within 0.05 of the ideal split).
#: The share of a one-pass screen's kernel terms the obstacle test's tiered handover screen sums
#: (2026-12-23, 2-core AMD EPYC; printed with the metrics)
SCREEN_SHARE = 0.4021

MEASURED: dict[str, dict] = {
    "unicycle_score": {  # 2026-12-23, 2-core AMD EPYC: the shipped file's KDE renormalised at the walls
        "energy_ratio": 0.01629, "energy_ratio_plot": 0.02156, "mean_error": 0.07893,
        "mean_error_plot": 0.07274, "cov_error": 1.021, "cov_error_plot": 1.234
    },
    # FAST_OBSTACLES, 2026-12-25, 2-core AMD EPYC: the steps that enter a disc retaken in substeps (none
    # put back; 0.5% before, when cov_error_plot was 0.289, twice the 0.1448 of 2026-12-22). The kl
    # test's 8 epochs do not beat the warm start's held-out loss, so it keeps the score network's weights
    "unicycle_obstacles_score": {
        "energy_ratio": 0.01039, "energy_ratio_plot": 0.01255, "mean_error": 0.04428,
        "mean_error_plot": 0.03236, "cov_error": 0.2727, "cov_error_plot": 0.3036
    },
    "unicycle_obstacles_kl": {
        "energy_ratio": 0.01039, "energy_ratio_plot": 0.01255, "mean_error": 0.04428,
        "mean_error_plot": 0.03236, "cov_error": 0.2727, "cov_error_plot": 0.3036
    },
    "unicycle_kl": {  # 2026-12-22, 2-core AMD EPYC: 3000 forward particles, 20 snapshots
        "energy_ratio": 0.1198, "energy_ratio_plot": 0.2039, "mean_error": 0.1665, "mean_error_plot": 0.166,
        "cov_error": 4.192, "cov_error_plot": 4.823
    },
    "five_d_bilinear_kl": {
        "energy_ratio": 0.1641, "energy_ratio_plot": 0.1246, "mean_error": 0.187, "mean_error_plot": 0.1688,
        "cov_error": 3.866, "cov_error_plot": 1.512
    },
    "lti_bistable_gramian": {
        "energy_ratio": 0.00577, "energy_ratio_plot": 0.002511, "mean_error": 0.1344,
        "mean_error_plot": 0.1344, "cov_error": 0.00217, "cov_error_plot": 0.002169,
        "dirac_fraction": [0.504, 0.496]
    },
}


def run(problem: str, overrides: list[str], cache_dir: Path, name: str) -> tuple[dict, Pipeline]:
    prob = load_problem(PROBLEMS / problem, overrides)
    pipe = Pipeline(prob, cache=Cache(cache_dir), overrides=overrides)
    for stage in pipe.needed("report"):
        pipe.get(stage)
    report = pipe.get("report")
    assert (report.path / report.meta["path"]).is_file()
    m = pipe.get("rollout").meta["metrics"]
    if os.environ.get("DIFFPLAN_PRINT_METRICS"):
        keys = ("energy_ratio", "energy_ratio_plot", "mean_error", "mean_error_plot", "cov_error",
                "cov_error_plot", "obstacle_crossed_fraction", "handover_share", "dirac_fraction", "in_target")
        print(f"\nMEASURED {name}: " + json.dumps({k: m[k] for k in keys if m.get(k) is not None}))
    return m, pipe


class _Zero:
    """A broken law: no control at all."""

    def __init__(self, m: int):
        self.m = m

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(len(x), self.m, dtype=x.dtype, device=x.device)


def _modules(obj, seen=None) -> list[torch.nn.Module]:
    """The networks inside a controller (and inside the laws it wraps)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return []
    seen.add(id(obj))
    if isinstance(obj, torch.nn.Module):
        return [obj]
    found = []
    for v in vars(obj).values() if hasattr(obj, "__dict__") else ():
        if isinstance(v, torch.nn.Module) or (hasattr(v, "__dict__") and not isinstance(v, (type, Path))):
            found += _modules(v, seen)
    return found


def _untrained(pipe: Pipeline):
    """A broken law: the trained law's own controller with its network back at random weights."""
    from diffplan.stages.train import load_controller

    art = pipe.get("train")
    law = load_controller(art.path, art.meta, pipe.problem, pipe.system, pipe.load("forward"))
    nets = _modules(law)
    assert nets, f"no network in {type(law).__name__}"
    torch.manual_seed(0)
    for net in nets:
        for mod in net.modules():
            if hasattr(mod, "reset_parameters"):
                mod.reset_parameters()
    return law


def _calibrated(name: str, m: dict, keys: tuple[str, ...]) -> list[str]:
    """The figures of `keys` that are not within 2x of what the fast settings reach."""
    want = MEASURED[name]
    return [f"{k} = {m.get(k)} (measured {want[k]:.4g})" for k in keys
            if m.get(k) is None or not m[k] <= 2.0 * want[k]]


def assert_calibrated(name: str, m: dict, pipe: Pipeline, tmp_path: Path,
                      keys: tuple[str, ...], broken: tuple[str, ...] = ("zero", "untrained")) -> None:
    """Every figure of `keys` within 2x of MEASURED[name]; and each broken law misses at least one."""
    from diffplan.stages.rollout.stage import run_rollout

    printing = bool(os.environ.get("DIFFPLAN_PRINT_METRICS"))
    if not printing:
        missed = _calibrated(name, m, keys)
        assert not missed, missed

    # the broken laws miss by far more than a smaller cloud's noise: a third of the particles
    # (the obstacle unicycle's handover costs two KDE densities per particle and step)
    ro = pipe.problem.rollout
    small = dataclasses.replace(pipe.problem, rollout=dataclasses.replace(
        ro, particles=max(200, ro.particles // 3), target_samples=max(200, ro.target_samples // 3), frames=0))
    for kind in broken:
        law = _Zero(pipe.problem.m) if kind == "zero" else _untrained(pipe)
        out = tmp_path / f"broken-{kind}"
        out.mkdir()
        bm = run_rollout(small, pipe.system, law, pipe.load("forward"), out)["metrics"]
        if printing:
            print(f"BROKEN {name} {kind}: " + json.dumps({k: bm.get(k) for k in keys}))
            continue
        assert _calibrated(name, bm, keys), (kind, {k: bm.get(k) for k in keys})


FAST_UNICYCLE = ["forward.particles=1500", "forward.snapshots=20", "train.epochs=400", "train.extra_queries=1500",
                 "train.batch_size=4096", "train.lr=3e-3",
                 "rollout.particles=600", "rollout.target_samples=600", "rollout.frames=6"]
# 200 rollout steps rather than the shipped 400: the handover's two KDE densities per particle and
# step are most of the obstacle tests' time, and the fast law lands as well (2026-12-22, energy
# ratio (x, y) 0.018 against 0.021 at 400)
FAST_OBSTACLES = [*FAST_UNICYCLE, "rollout.steps=200"]


def test_unicycle_score(tmp_path):
    m, pipe = run("unicycle.yaml", FAST_UNICYCLE, tmp_path, "unicycle_score")
    assert_calibrated("unicycle_score", m, pipe, tmp_path, ("energy_ratio", "mean_error", "cov_error"))


@pytest.fixture(scope="module")
def obstacles_cache(tmp_path_factory) -> Path:
    """One cache for the two obstacle tests (one xdist group, so one worker, in file order): the kl
    test's warm start is then the score test's cached fit, as a user's `--set train.algorithm=kl`
    after a score run; run alone, it fits it itself, to the same floats (one thread)."""
    return tmp_path_factory.mktemp("obstacles-cache")


@pytest.mark.xdist_group("obstacles")
def test_unicycle_obstacles_score(tmp_path, obstacles_cache):
    m, pipe = run("unicycle_obstacles.yaml", FAST_OBSTACLES, obstacles_cache, "unicycle_obstacles_score")
    assert m["in_obstacle_final"] == 0.0
    assert m["outside_domain_final"] == 0.0
    assert m["obstacle_crossed_fraction"] <= 0.01, m
    # the shipped rollout hands over to the KDE field in the sparse regions only
    assert 0 < m["handover_share"] < 0.2, m
    # the tiered screen sums a fraction of the kernels a one-pass screen would (two snapshots'
    # at every rk4 stage of every particle); measured 2026-12-23 at the fast settings: MEASURED
    p = pipe.problem
    one_pass = p.rollout.particles * p.rollout.steps * 4 * 2 * p.forward.particles
    if os.environ.get("DIFFPLAN_PRINT_METRICS"):
        print(f"\nMEASURED unicycle_obstacles_score screen share {m['handover_screen_terms'] / one_pass:.4g}")
    assert m["handover_screen_terms"] < 2.0 * SCREEN_SHARE * one_pass, (m["handover_screen_terms"], one_pass)
    assert_calibrated("unicycle_obstacles_score", m, pipe, tmp_path,
                      ("energy_ratio_plot", "mean_error_plot", "cov_error_plot"))
    _check_stragglers(obstacles_cache, tmp_path)


def _check_stragglers(cache_dir: Path, scratch: Path) -> None:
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
    for ov in FAST_OBSTACLES:
        args += ["--set", ov]
    with contextlib.redirect_stdout(buf):
        assert stragglers.main(args) == 0
    out = buf.getvalue()
    pipe = Pipeline(load_problem(PROBLEMS / "unicycle_obstacles.yaml", FAST_OBSTACLES), cache=Cache(cache_dir))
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
        stragglers.main([str(PROBLEMS / "unicycle_obstacles.yaml"), "--cache-dir", str(scratch / "none"),
                         "--region", "z=0:1"])
    assert not (scratch / "none").exists()


@pytest.mark.xdist_group("obstacles")
def test_unicycle_obstacles_kl_warm_start(tmp_path, obstacles_cache):
    # the shipped kl: Algorithm 1 from the score network (the score test's fit, cached), a few epochs of it here
    m, pipe = run("unicycle_obstacles.yaml", FAST_OBSTACLES + ["train.algorithm=kl", "train.kl.epochs=8",
                                                              "train.particles=300"], obstacles_cache,
                  "unicycle_obstacles_kl")
    assert m["in_obstacle_final"] == 0.0
    assert m["obstacle_crossed_fraction"] <= 0.01, m
    assert_calibrated("unicycle_obstacles_kl", m, pipe, tmp_path,
                      ("energy_ratio_plot", "mean_error_plot", "cov_error_plot"))


def test_unicycle_kl_energy(tmp_path):
    # Algorithm 1 compares with 20 forward snapshots: 3000 particles of 20 are all it reads
    m, pipe = run("unicycle.yaml", ["train.algorithm=kl", "train.loss=energy", "train.particles=300",
                                    "train.epochs=80", "train.lr=3e-3", "rollout.particles=600",
                                    "rollout.target_samples=600", "forward.particles=3000", "forward.snapshots=20"],
                  tmp_path, "unicycle_kl")
    assert_calibrated("unicycle_kl", m, pipe, tmp_path, ("energy_ratio", "mean_error", "cov_error"))


def test_five_d_bilinear(tmp_path):
    # a higher lr than shipped: at 80 epochs the shipped 2e-3 has not converged
    m, pipe = run("five_d_bilinear.yaml", ["train.particles=300", "train.epochs=80", "train.lr=5e-3",
                                           "rollout.particles=600", "rollout.target_samples=600"], tmp_path,
                  "five_d_bilinear_kl")
    assert_calibrated("five_d_bilinear_kl", m, pipe, tmp_path, ("energy_ratio", "mean_error", "cov_error"))


def test_lti_bistable_gramian(tmp_path):
    m, pipe = run("lti_bistable.yaml", ["forward.particles=500", "rollout.particles=500"], tmp_path,
                  "lti_bistable_gramian")
    # Dirac targets: nearly everyone ends on one of the two points, split evenly
    assert min(m["dirac_fraction"]) >= 0.45 and max(m["dirac_fraction"]) <= 0.55, m
    assert sum(m["dirac_fraction"]) >= 0.5 * sum(MEASURED["lti_bistable_gramian"]["dirac_fraction"]), m
    assert_calibrated("lti_bistable_gramian", m, pipe, tmp_path, ("energy_ratio", "energy_ratio_plot"),
                      broken=("zero",))  # the closed-form law has no network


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
