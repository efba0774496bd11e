"""`kill -9` at any moment of any stage leaves nothing that looks complete, and the next run recovers.

Each stage of a tiny problem is run in a child process and killed with SIGKILL
at 4 seeded instants spread over its measured duration, and at the named
points of the cache's write (before the manifest, just before and just after
the rename). After every kill the cache holds either no entry for the stage or
a valid one equal to an uninterrupted run's; rerunning the stage (after the
last timed kill and after each write-point kill) then gives that same artifact
and reclaims the killed writer's temporary folder.

The children are forked from a `forkserver` that has imported torch and
diffplan once, so a kill costs milliseconds, not an interpreter start.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import random
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.pipeline.cache import Cache
from diffplan.pipeline.registry import STAGES
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("faults")

ROOT = Path(__file__).resolve().parent.parent
PROBLEM = ROOT / "tests" / "problems" / "integrator2d.yaml"
OVERRIDES = ["forward.particles=400", "forward.snapshots=10", "train.algorithm=score", "train.epochs=100",
             "train.hidden=[32, 32]", "train.batch_size=512", "rollout.particles=300", "rollout.target_samples=300",
             "report.snapshots=3", "rollout.frames=4"]  # an animation of 4 frames: the report's files, cheaply
INSTANTS = 4
SEED = 20261216

#: the points of a cache write where a kill is forced (besides the timed instants)
WRITE_POINTS = ("before-manifest", "before-rename", "after-rename")


def _pipe(cache_dir: Path) -> Pipeline:
    return Pipeline(load_problem(PROBLEM, OVERRIDES), cache=Cache(cache_dir), overrides=OVERRIDES)


def _child(cache_dir: str, stage: str, point: str) -> None:
    """Run one stage; at `point` (one of WRITE_POINTS) kill this process with SIGKILL."""
    torch.set_num_threads(1)
    import diffplan.pipeline.cache as cache_mod

    def die() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    if point == "before-manifest":
        real_write = cache_mod.write_text

        def write_text(path, text):
            if Path(path).name == cache_mod.MANIFEST:
                die()
            return real_write(path, text)

        cache_mod.write_text = write_text
    elif point in ("before-rename", "after-rename"):
        real_replace = os.replace

        def replace(src, dst):
            entry = Path(src).name.startswith(".tmp-")
            if entry and point == "before-rename":
                die()
            real_replace(src, dst)
            if entry:
                die()

        cache_mod.os.replace = replace
    _pipe(Path(cache_dir)).get(stage)


@pytest.fixture(scope="module")
def server():
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["torch", "numpy", "sympy", "matplotlib", "diffplan.pipeline.runner", "diffplan.stages.forward.stage",
                                "diffplan.stages.train", "diffplan.stages.rollout.stage", "diffplan.stages.report.stage", "diffplan.stages.check.stage"])
    warm = ctx.Process(target=time.sleep, args=(0,))  # starts the server: later forks are fast
    warm.start()
    warm.join(120)
    return ctx


#: how long each stage took in the reference run (one thread, as in the children), seconds
DURATIONS: dict[str, float] = {}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Every stage computed without interruption (one thread: bit-for-bit comparable), each
    timed into DURATIONS."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("reference")
    pipe = _pipe(root)
    for stage in pipe.needed("report"):
        t0 = time.perf_counter()
        pipe.get(stage)
        DURATIONS[stage] = time.perf_counter() - t0
    torch.set_num_threads(n)
    return root


def _upstream_only(reference: Path, stage: str, dest: Path) -> Path:
    """A copy of the reference cache holding only the stage's upstream entries."""
    pipe = _pipe(reference)
    keep = set()
    todo = list(STAGES[stage].upstream)
    while todo:
        s = todo.pop()
        keep.add(s)
        todo.extend(STAGES[s].upstream)
    shutil.copytree(reference, dest, ignore=shutil.ignore_patterns("runs"))
    for s in STAGES:
        if s not in keep:
            shutil.rmtree(dest / s, ignore_errors=True)
    assert all(Cache(dest).get(s, pipe.key(s)) is not None for s in keep)
    return dest


def _same_artifact(stage: str, got: Path, want: Path) -> None:
    """Equal to the uninterrupted run's: arrays and weights bit for bit; the report's files present."""
    names = sorted(p.relative_to(want).as_posix() for p in want.rglob("*") if p.is_file())
    assert sorted(p.relative_to(got).as_posix() for p in got.rglob("*") if p.is_file()) == names
    for name in names:
        if name.endswith(".npy"):
            np.testing.assert_array_equal(np.load(got / name, allow_pickle=False),
                                          np.load(want / name, allow_pickle=False), err_msg=name)
        elif name.endswith(".pt"):
            _same_state(torch.load(got / name, weights_only=True), torch.load(want / name, weights_only=True), name)


def _same_state(a, b, where: str) -> None:
    """Nested containers of tensors and numbers, equal bit for bit."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _same_state(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same_state(x, y, f"{where}/{i}")
    else:
        assert a == b, where


def _assert_nothing_half_written(stage: str, cache_dir: Path, reference: Path) -> None:
    key = _pipe(reference).key(stage)
    art = Cache(cache_dir).get(stage, key)
    if art is not None:  # killed after the rename: then it is the complete artifact
        _same_artifact(stage, art.path, reference / stage / key)
    # whatever else is in the stage folder is a scratch folder, never an entry that looks complete
    for p in (cache_dir / stage).iterdir() if (cache_dir / stage).exists() else ():
        assert p.name == key or p.name.startswith((".tmp-", ".trash-")), p


def _kill_and_recover(server, reference: Path, stage: str, workdir: Path, *, delay: float | None,
                      point: str = "", recover: bool = True) -> tuple[bool, float]:
    """Returns whether the child was killed (rather than finishing first), and how long it ran.
    recover False: only that the kill left nothing that looks complete (the rerun is not made)."""
    cache_dir = _upstream_only(reference, stage, workdir)
    proc = server.Process(target=_child, args=(str(cache_dir), stage, point))
    t0 = time.perf_counter()
    proc.start()
    if delay is not None:
        time.sleep(delay)
        if proc.is_alive():
            os.kill(proc.pid, signal.SIGKILL)
    proc.join(120)
    ran = time.perf_counter() - t0
    assert proc.exitcode in (0, -signal.SIGKILL), proc.exitcode
    _assert_nothing_half_written(stage, cache_dir, reference)
    if not recover:
        return proc.exitcode == -signal.SIGKILL, ran
    # the next run recovers: same artifact, and the killed writer's scratch folder reclaimed
    torch.set_num_threads(1)
    art = _pipe(cache_dir).get(stage)
    _same_artifact(stage, art.path, reference / stage / art.key)
    assert not [p for p in (cache_dir / stage).iterdir() if p.name.startswith(".tmp-")]
    return proc.exitcode == -signal.SIGKILL, ran


# robustness: a meta, like check; start_forward, start_train: the forward and train stages of a start's problem
@pytest.mark.parametrize("stage", [s for s in STAGES if s not in ("robustness", "start_forward", "start_train")])
def test_kill_9_at_seeded_instants_and_at_the_rename(server, reference, tmp_path, stage):
    n = torch.get_num_threads()
    try:
        # how long the stage takes: the reference run's time, in this process with the modules the
        # children's server preloads imported or (the first stage) imported on the way, so at most
        # a child's time (a fork from the server costs milliseconds) and the instants fall in the work
        duration = DURATIONS[stage]
        rng = random.Random(f"{SEED}-{stage}")
        # one instant in each INSTANTS-th of the duration, so a draw cannot bunch them at its end
        delays = [duration * (i + rng.random()) / INSTANTS for i in range(INSTANTS)]
        # the rerun after a kill is the same code whenever the kill fell: it is made after the last
        # timed kill and after each kill at a write point (the report's rerun is most of its time)
        killed = [_kill_and_recover(server, reference, stage, tmp_path / f"t{i}", delay=delay,
                                    recover=i == len(delays) - 1)[0]
                  for i, delay in enumerate(delays)]
        assert sum(killed) >= INSTANTS // 2, (duration, delays, killed)  # most instants hit the work
        for point in WRITE_POINTS:
            assert _kill_and_recover(server, reference, stage, tmp_path / point, delay=None, point=point)[0]
    finally:
        torch.set_num_threads(n)


@pytest.mark.parametrize("stage,name,how", [("forward", "particles.npy", "garbage"),
                                            ("forward", "times.npy", "truncated"),
                                            ("train", "weights.pt", "garbage"),
                                            ("rollout", "manifest.json", "garbage"),
                                            ("rollout", "terminal.npy", "truncated")])
def test_a_damaged_artifact_is_recomputed_with_a_warning(reference, tmp_path, capsys, stage, name, how):
    cache_dir = tmp_path / "c"
    shutil.copytree(reference, cache_dir)
    key = _pipe(reference).key(stage)
    f = cache_dir / stage / key / name
    data = f.read_bytes()
    f.write_bytes(bytes(len(data)) if how == "garbage" else data[: len(data) // 3])
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        pipe = _pipe(cache_dir)
        art = pipe.get(stage)
    finally:
        torch.set_num_threads(n)
    err = capsys.readouterr().err
    assert "corrupt cache entry" in err and f"running {stage}" in err
    _same_artifact(stage, art.path, reference / stage / key)


def test_the_size_estimates_are_the_artifacts_sizes(reference):
    """What `sizes.estimate` says a stage writes is what it writes (the arrays, without the
    .npy headers): the refusal of a size beyond the disk is made on the real figure."""
    from diffplan.pipeline.sizes import estimate

    pipe = _pipe(reference)
    for stage, name in (("forward", "particles.npy"), ("train", "targets.npy")):
        f = reference / stage / pipe.key(stage) / name
        arr = np.load(f, mmap_mode="r", allow_pickle=False)
        assert estimate(stage, pipe.problem).disk == arr.nbytes, (stage, arr.shape, arr.dtype)
