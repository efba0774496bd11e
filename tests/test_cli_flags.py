"""Every subcommand and every flag of the CLI, once, through the real command line.

Each test checks what the command prints (results on stdout, progress and messages on
stderr) and what it writes (cache entries, reports, problem files), not only its exit
code. Most commands run in-process through typer's CliRunner (the real parser, the real
error mapping, no interpreter start-up); a real subprocess is used only where a process
is the point: SIGINT (exit 130) and the traceback that `--debug` prints.

`tests/test_cli.py` covers --help, invalid problems and overrides, `check --json`,
`status --json` and staleness, `clean PROBLEM`, plain `init`, `report` on an empty cache
and a bad --device name; none of that is repeated here.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from typer.testing import CliRunner

from diffplan.cli import app

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("cli_flags")

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "problems" / "integrator2d.yaml"
#: Small enough that a whole `run` of TINY takes a few seconds.
SMALL = ["--set", "forward.particles=300", "--set", "train.epochs=30", "--set", "rollout.particles=200",
         "--set", "rollout.target_samples=200"]
#: A small score network (a real optimisation loop, unlike TINY's `kde`), reusing TINY's forward.
SCORE = ["--set", "train.algorithm=score", "--set", "train.hidden=[16]", "--set", "train.batch_size=256"]
STAGES = ("check", "forward", "train", "rollout", "report")
#: What the CLI reads from the environment is set by each test, never inherited.
BASE_ENV = {"NO_COLOR": "1", "COLUMNS": "200", "DIFFPLAN_CACHE_DIR": None, "DIFFPLAN_THREADS": None,
            "DIFFPLAN_DEBUG": None}

# g1 = (1, 0), g2 = (0, x): controllable (the bracket is (0, 1)), but on the faces y = +-1 every
# n . g_i vanishes at x = 0: the boundary fails on a set of measure zero (exit 1 only with --strict).
_TWO_STATES = """\
description: {description}
states: [x, y]
controls: [{controls}]
dynamics:
  inputs: {{{inputs}}}
domain:
  box: {{x: [-1, 1], y: [-1, 1]}}
target: {{gaussian: {{mean: [0, 0], cov: 0.05}}}}
horizon: 1.0
dt: 0.05
forward: {{particles: 200, snapshots: 5}}
train: {{algorithm: kde}}
rollout: {{particles: 200, steps: 20}}
"""
MEASURE_ZERO = _TWO_STATES.format(
    description="g1 = (1, 0), g2 = (0, x) on a box; the faces y = +-1 are characteristic at x = 0.",
    controls="u1, u2", inputs="u1: [1, 0], u2: [0, x]")
# One input field (1, 0) for two states: y cannot be steered (check exits 1).
UNCONTROLLABLE = _TWO_STATES.format(description="one input field (1, 0) for two states; y cannot be steered.",
                                    controls="u", inputs="u: [1, 0]")


def cli(*args, env: dict | None = None):
    """`diffplan ARGS` in-process; the result has .exit_code, .stdout, .stderr, .exception."""
    runner = CliRunner(env={**BASE_ENV, **(env or {})})
    return runner.invoke(app, [str(a) for a in args])


def proc_env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DIFFPLAN_")}
    env.update({"NO_COLOR": "1", "COLUMNS": "200", "PYTHONUNBUFFERED": "1"}, **extra)
    return env


def entries(cache: Path, stage: str) -> set[str]:
    """The complete-looking entries (folders with a manifest) of a stage."""
    d = cache / stage
    return {p.name for p in d.iterdir() if (p / "manifest.json").is_file()} if d.is_dir() else set()


def scratch(cache: Path) -> list[str]:
    return [str(p) for s in STAGES if (cache / s).is_dir() for p in (cache / s).iterdir()
            if p.name.startswith((".tmp-", ".trash-"))]


def status_rows(cache: Path, *extra) -> dict[str, dict]:
    res = cli("status", TINY, *SMALL, *extra, "--json", "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    return {r["stage"]: r for r in json.loads(res.stdout)}


def tree(folder: Path) -> dict[str, bytes | None]:
    """Every path under folder with its content (None for a folder)."""
    return {p.relative_to(folder).as_posix(): (None if p.is_dir() else p.read_bytes())
            for p in sorted(folder.rglob("*"))}


def manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def write_problem(folder: Path, name: str, text: str) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One `diffplan run` of TINY (check, forward, train, rollout, report) into a fresh cache.

    Tests that only read the cache use it as is; tests that change it copy it (`copy_of`)."""
    cache = tmp_path_factory.mktemp("built") / "cache"
    # one thread: on a busy machine OpenMP's waits make two slower than one
    res = cli("run", TINY, *SMALL, "--threads", "1", "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr + repr(res.exception)
    return cache, res


@pytest.fixture
def copy_of(built, tmp_path):
    def copy(name: str = "cache") -> Path:
        dst = tmp_path / name
        shutil.copytree(built[0], dst, symlinks=True)
        return dst

    return copy


# --------------------------------------------------------------------------- run
def test_run_prints_the_report_path_on_stdout_and_progress_on_stderr(built):
    cache, res = built
    out = res.stdout.splitlines()
    assert len(out) == 1, res.stdout  # stdout: the report path and nothing else
    report = Path(out[0])
    assert report.name == "report.html" and report.is_file()
    assert report.parent.parent == cache / "report"
    for stage in STAGES:
        assert f"diffplan: running {stage} (integrator2d)" in res.stderr
        assert len(entries(cache, stage)) == 1
        (key,) = entries(cache, stage)
        assert manifest(cache / stage / key)["complete"] is True
    assert "check:" in res.stderr  # the check's one-sentence summary
    assert "rollout vs target" in res.stderr and "energy_distance" in res.stderr  # the metrics, on stderr
    assert (cache / "CACHEDIR.TAG").is_file() and (cache / "diffplan-cache.json").is_file()
    assert "diffplan" not in res.stdout.replace(str(cache), "")  # no log line leaked to stdout


def test_run_json_threads_device_from_the_cache(built):
    cache, first = built
    before = {s: entries(cache, s) for s in STAGES}
    res = cli("run", TINY, *SMALL, "--json", "--threads", "1", "--device", "cpu", "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)  # exactly one JSON document
    assert doc["report"] == first.stdout.strip()
    assert math.isfinite(doc["metrics"]["energy_ratio"])
    for stage in STAGES:
        assert f"diffplan: {stage} cached" in res.stderr
        assert f"running {stage}" not in res.stderr
    assert "check:" in res.stderr
    assert "rollout vs target" not in res.stderr  # --json: no metrics table
    assert {s: entries(cache, s) for s in STAGES} == before


def test_run_stops_on_a_failing_check_and_no_check_goes_on(tmp_path):
    problem = write_problem(tmp_path, "stuck", UNCONTROLLABLE)
    cache = tmp_path / "cache"
    res = cli("run", problem, *SMALL, "--cache-dir", cache)
    assert res.exit_code == 1
    assert "check failed" in res.stderr and "--no-check" in res.stderr
    assert "is not controllable" in " ".join(res.stderr.split())  # the summary says why
    assert res.stdout == ""
    assert entries(cache, "check") and not any(entries(cache, s) for s in STAGES[1:])

    res = cli("run", problem, *SMALL, "--no-check", "--cache-dir", cache, env={"DIFFPLAN_THREADS": "1"})
    assert res.exit_code == 0, res.stderr
    report = Path(res.stdout.strip())
    assert report.is_file() and report.name == "report.html"
    assert all(len(entries(cache, s)) == 1 for s in STAGES)


def test_run_strict_fails_on_a_measure_zero_boundary_failure(tmp_path):
    problem = write_problem(tmp_path, "heis", MEASURE_ZERO)
    cache = tmp_path / "cache"
    res = cli("run", problem, *SMALL, "--strict", "--cache-dir", cache)
    assert res.exit_code == 1
    assert "check failed" in res.stderr and "measure zero" in res.stderr
    assert res.stdout == ""
    assert not any(entries(cache, s) for s in STAGES[1:])  # nothing ran after check


# ------------------------------------------------------------------------- check
def test_check_strict_force_and_json(tmp_path):
    problem = write_problem(tmp_path, "heis", MEASURE_ZERO)
    cache = tmp_path / "cache"
    res = cli("check", problem, "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr  # a failure on a set of measure zero passes ...
    assert "measure zero" in res.stdout  # the report is on stdout
    assert "running check" in res.stderr and "running check" not in res.stdout
    (key,) = entries(cache, "check")

    strict = cli("check", problem, "--strict", "--cache-dir", cache)
    assert strict.exit_code == 1  # ... and fails with --strict
    assert "check cached" in strict.stderr  # from the cache: --strict is not part of the key
    assert "measure zero" in strict.stdout

    doc = cli("check", problem, "--strict", "--json", "--cache-dir", cache)
    assert doc.exit_code == 1
    result = json.loads(doc.stdout)
    assert result["controllability"]["controllable"] is True
    assert result["boundary"]["failures"] and not result["boundary"]["positive_measure_failures"]

    forced = cli("check", problem, "--force", "--cache-dir", cache)
    assert forced.exit_code == 0
    assert "running check" in forced.stderr
    assert entries(cache, "check") == {key}  # recomputed in place

    stuck = write_problem(tmp_path, "stuck", UNCONTROLLABLE)
    res = cli("check", stuck, "--set", "check.depth=3", "--cache-dir", cache)
    assert res.exit_code == 1  # not controllable fails without --strict
    assert "depth 3" in res.stdout


# ----------------------------------------------------------------------- forward
def test_forward_json_threads_device_force(built, copy_of, monkeypatch):
    import torch

    import diffplan.pipeline.runner as pipeline

    seen: list[tuple[int, int]] = []
    real = pipeline.cpu_threads

    @contextmanager
    def spy(n):
        with real(n):
            seen.append((n, torch.get_num_threads()))
            yield

    monkeypatch.setattr(pipeline, "cpu_threads", spy)
    cache = copy_of()
    (key,) = entries(cache, "forward")
    res = cli("forward", TINY, *SMALL, "--json", "--threads", "1", "--device", "cpu", "--force",
              "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["stage"] == "forward"
    assert doc["key"] == key  # --threads and --device cpu are not part of the key
    assert Path(doc["path"]) == cache / "forward" / key and manifest(Path(doc["path"]))["complete"]
    assert "running forward" in res.stderr  # --force recomputed it
    assert seen == [(1, 1)]  # the stage ran on one torch thread

    env_threads = cli("forward", TINY, *SMALL, "--force", "--cache-dir", cache, env={"DIFFPLAN_THREADS": "1"})
    assert env_threads.exit_code == 0, env_threads.stderr
    assert seen[-1] == (1, 1)
    assert env_threads.stdout.strip() == str(cache / "forward" / key)  # the entry's path, on stdout
    assert f"forward: {key[:12]}" in env_threads.stderr  # the summary line, on stderr

    bad = cli("forward", TINY, "--threads", "-1", "--cache-dir", cache)
    assert bad.exit_code == 2 and "--threads" in bad.stderr and bad.stdout == ""
    assert entries(cache, "forward") == {key}


def test_device_cuda_without_cuda_exits_2(monkeypatch, tmp_path):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # this machine, whatever it has
    cache = tmp_path / "cache"
    for cmd in ("forward", "train", "rollout", "report", "run"):
        res = cli(cmd, TINY, *SMALL, "--device", "cuda", "--cache-dir", cache)
        assert res.exit_code == 2, (cmd, res.stderr, res.exception)
        assert "--device cuda" in res.stderr and "CUDA" in res.stderr
        assert "Traceback" not in res.stderr and res.stdout == ""
    assert not any(entries(cache, s) for s in STAGES)  # refused before any stage ran


def test_refused_size_exits_2_before_allocating(tmp_path, monkeypatch):
    import diffplan.stages.forward.stage

    def never(*args, **kwargs):  # the stage must not start: the size is refused from its estimate
        raise AssertionError("run_forward was called")

    monkeypatch.setattr(diffplan.stages.forward.stage, "run_forward", never)
    cache = tmp_path / "cache"
    res = cli("forward", TINY, "--set", "forward.particles=20000000000", "--cache-dir", cache)
    assert res.exit_code == 2, res.stderr
    assert "forward.particles" in res.stderr and "too large" in res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert not entries(cache, "forward") and not scratch(cache)


# ------------------------------------------------------------------------- train
def test_train_json_from_the_cache_and_force(built, copy_of):
    cache, _ = built
    (key,) = entries(cache, "train")
    res = cli("train", TINY, *SMALL, "--json", "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["stage"] == "train" and doc["key"] == key and doc["meta"]["algorithm"] == "kde"
    assert "train cached" in res.stderr and "running" not in res.stderr

    copy = copy_of()
    forced = cli("train", TINY, *SMALL, "--force", "--device", "cpu", "--threads", "1", "--cache-dir", copy)
    assert forced.exit_code == 0, forced.stderr
    assert "running train" in forced.stderr and "forward cached" in forced.stderr  # upstream reused
    assert forced.stdout.strip() == str(copy / "train" / key)
    assert entries(copy, "train") == {key}


def test_train_diverging_learning_rate_exits_4(copy_of):
    cache = copy_of()
    before = entries(cache, "train")
    # the default score network (the small one of SCORE stays finite even at this rate)
    diverging = ["--set", "train.algorithm=score", "--set", "train.lr=1e4"]
    res = cli("train", TINY, *SMALL, *diverging, "--cache-dir", cache)
    assert res.exit_code == 4, res.stderr + repr(res.exception)
    assert "train.lr" in res.stderr and "diverged" in res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert entries(cache, "train") == before and not scratch(cache)  # nothing written as a result
    row = status_rows(cache, *diverging)["train"]
    assert row["state"] in ("missing", "stale") and row["key"] not in entries(cache, "train")


def _wait_for(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the process ended (rc {proc.returncode}) before {what}")
        time.sleep(0.01)
    pytest.fail(f"timed out waiting for {what}")


def _epoch_in_progress(cache: Path) -> int:
    for state in (cache / "train").glob(".tmp-*/train_state.json"):
        try:
            return int(json.loads(state.read_text())["epoch"])
        except (OSError, ValueError, KeyError):
            pass
    return -1


def test_sigint_exits_130_and_train_resume_continues(copy_of):
    """Ctrl-C in a real process: exit 130, the best model kept as an incomplete entry that
    `status` shows, and `train --resume` takes it up where it stopped."""
    cache = copy_of()
    args = ["train", str(TINY), *SMALL, *SCORE, "--set", "train.epochs=2000", "--cache-dir", str(cache)]
    # SIGINT at its default in the child: a shell that starts the suite in the background (`cmd &`
    # without job control) leaves it ignored, and Python then never raises KeyboardInterrupt
    proc = subprocess.Popen([sys.executable, "-m", "diffplan", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=proc_env(DIFFPLAN_THREADS="1"),
                            cwd=cache.parent, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        _wait_for(lambda: any("running train" in line for line in err), 120, "running train", proc)
        # past the first evaluation after epoch 0, so there is something to resume
        _wait_for(lambda: _epoch_in_progress(cache) > 0, 120, "a training epoch", proc)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    stderr = "".join(err)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "--resume" in stderr
    assert "Traceback" not in stderr and out == ""

    rows = status_rows(cache, *SCORE, "--set", "train.epochs=2000")
    assert rows["train"]["state"] == "incomplete"
    assert rows["forward"]["state"] == "cached"
    entry = Path(rows["train"]["path"])
    assert manifest(entry)["complete"] is False
    stopped_at = int(json.loads((entry / "train_state.json").read_text())["epoch"])
    assert 0 < stopped_at < 2000

    res = cli("train", TINY, *SMALL, *SCORE, "--set", "train.epochs=2000", "--resume", "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr + repr(res.exception)
    m = re.search(r"resuming at epoch (\d+)", res.stderr)
    assert m and int(m.group(1)) == stopped_at > 0, res.stderr
    assert res.stdout.strip() == str(entry)
    done = manifest(entry)
    assert done["complete"] is True and done["meta"]["epochs_run"] == 2000
    assert status_rows(cache, *SCORE, "--set", "train.epochs=2000")["train"]["state"] == "cached"


# ----------------------------------------------------------------------- rollout
def test_rollout_json_is_one_document_and_progress_goes_to_stderr(copy_of):
    cache = copy_of()
    (key,) = entries(cache, "rollout")
    res = cli("rollout", TINY, *SMALL, "--json", "--force", "--device", "cpu", "--threads", "1",
              "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    metrics = json.loads(res.stdout)  # the whole of stdout is one JSON document
    assert isinstance(metrics, dict)
    for name in ("energy_ratio", "energy_distance", "sliced_w2_ratio", "kl_ratio", "in_target"):
        assert isinstance(metrics[name], (int, float)) and math.isfinite(metrics[name]), name
    assert "diffplan: running rollout" in res.stderr  # progress on stderr
    assert "running" not in res.stdout and "rollout vs target" not in res.stderr  # no table with --json
    assert entries(cache, "rollout") == {key}

    plain = cli("rollout", TINY, *SMALL, "--cache-dir", cache)
    assert plain.exit_code == 0, plain.stderr
    assert plain.stdout.strip() == str(cache / "rollout" / key)  # stdout: the entry's path
    assert "rollout vs target" in plain.stderr and "rollout cached" in plain.stderr  # the table


# ------------------------------------------------------------------------ report
def test_report_format_md_and_report_without_a_problem(built, copy_of):
    cache = copy_of()
    html = Path(built[1].stdout.strip().replace(str(built[0]), str(cache)))
    res = cli("report", TINY, *SMALL, "--format", "md", "--device", "cpu", "--threads", "1", "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    md = Path(res.stdout.strip())
    assert md.suffix == ".md" and md.is_file() and md.parent.parent == cache / "report"
    assert "running report" in res.stderr and "rollout cached" in res.stderr
    assert "energy" in md.read_text()
    assert len(entries(cache, "report")) == 2  # the html one and the md one

    latest = cli("report", "--cache-dir", cache)  # the most recent rollout's problem and settings
    assert latest.exit_code == 0, latest.stderr
    assert Path(latest.stdout.strip()) == html and html.is_file()
    assert "report cached" in latest.stderr

    doc = cli("report", "--json", "--force", "--format", "md", "--cache-dir", cache)
    assert doc.exit_code == 0, doc.stderr
    parsed = json.loads(doc.stdout)
    assert Path(parsed["report"]) == md and math.isfinite(parsed["metrics"]["energy_ratio"])
    assert "running report" in doc.stderr

    bad = cli("report", TINY, *SMALL, "--format", "pdf", "--cache-dir", cache)
    assert bad.exit_code == 2 and "--format" in bad.stderr and bad.stdout == ""


# ------------------------------------------------------------------------ status
def test_status_table_text(built, tmp_path):
    cache, _ = built
    res = cli("status", TINY, *SMALL, "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    assert res.stderr == ""
    text = res.stdout
    # the title names the problem and the cache (rich wraps a long path to the table's width)
    assert "integrator2d" in text and str(cache) in re.sub(r"\s", "", text)
    for stage in STAGES:
        line = next(l for l in text.splitlines() if re.search(rf"\b{stage}\b", l) and "cache " not in l)
        assert "cached" in line, line
    line = next(l for l in text.splitlines() if re.search(r"\brobustness\b", l))  # not run by `run`
    assert "missing" in line, line
    for col in ("stage", "state", "key", "why"):
        assert col in text

    # the cache from the environment, and a changed setting: stale, and why
    stale = cli("status", TINY, *SMALL, "--set", "rollout.particles=201", env={"DIFFPLAN_CACHE_DIR": str(cache)})
    assert stale.exit_code == 0, stale.stderr
    lines = stale.stdout.splitlines()
    rollout = next(l for l in lines if re.search(r"\brollout\b", l) and "stale" in l)
    assert "rollout.particles" in rollout
    assert any(re.search(r"\breport\b", l) and "stale" in l for l in lines)
    assert any(re.search(r"\bforward\b", l) and "cached" in l for l in lines)

    empty = cli("status", TINY, "--cache-dir", tmp_path / "none")
    assert empty.exit_code == 0 and empty.stdout.count("missing") == len(STAGES) + 1  # and robustness
    assert not (tmp_path / "none").exists()  # status writes nothing


# ------------------------------------------------------------------------- clean
def test_clean_without_a_problem_removes_every_entry(copy_of, tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    cache = copy_of("work/.diffplan")  # the default cache folder of `work`
    (cache / "keep.txt").write_text("mine")  # not diffplan's: stays
    n = sum(len(entries(cache, s)) for s in STAGES)
    assert n == len(STAGES)
    monkeypatch.chdir(work)
    res = cli("clean")
    assert res.exit_code == 0, res.stderr
    assert f"removed {n} entries from {cache}" in res.stderr and res.stdout == ""
    assert not any(entries(cache, s) for s in STAGES) and not (cache / "runs").exists()
    assert (cache / "keep.txt").read_text() == "mine"
    assert (cache / "CACHEDIR.TAG").is_file()
    assert all(r["state"] == "missing" for r in status_rows(cache).values())

    again = cli("clean")
    assert again.exit_code == 0 and "removed 0 entries" in again.stderr


def test_clean_one_problem_with_set(copy_of, tmp_path):
    cache = copy_of()
    stuck = write_problem(tmp_path, "stuck", UNCONTROLLABLE)
    assert cli("check", stuck, "--cache-dir", cache).exit_code == 1  # another problem's entry
    res = cli("clean", TINY, *SMALL, "--cache-dir", cache)
    assert res.exit_code == 0, res.stderr
    assert f"removed {len(STAGES)} entries of integrator2d" in res.stderr and res.stdout == ""
    assert not any(entries(cache, s) for s in STAGES[1:])
    assert len(entries(cache, "check")) == 1  # the other problem's check stays


def test_clean_refuses_a_folder_of_user_files(tmp_path):
    user = tmp_path / "project"
    (user / "notes").mkdir(parents=True)
    (user / "my_problem.yaml").write_text(TINY.read_text())
    (user / "notes" / "todo.md").write_text("- try a smaller dt\n")
    (user / "check").mkdir()  # looks like a stage folder, but holds the user's file
    (user / "check" / "ideas.txt").write_text("keep me")
    before = tree(user)

    for args, env in ((("clean", "--cache-dir", user), None),
                      (("clean",), {"DIFFPLAN_CACHE_DIR": str(user)}),
                      (("clean", TINY, "--cache-dir", user), None),
                      (("check", TINY, "--cache-dir", user), None)):
        res = cli(*args, env=env)
        assert res.exit_code == 2, (args, res.stderr, res.exception)
        assert "refusing" in res.stderr and "not" in res.stderr and str(user) in res.stderr
        assert "Traceback" not in res.stderr and res.stdout == ""
        assert tree(user) == before, args  # every file in place, nothing added (no tag)


# -------------------------------------------------------------------------- init
def test_init_like_output_and_force(tmp_path):
    from diffplan.problem.loader import load_problem

    out = tmp_path / "out"
    out.mkdir()
    path = out / "robot.yaml"
    res = cli("init", "robot", "--like", TINY, "--output", path)
    assert res.exit_code == 0, res.stderr
    assert res.stdout.strip() == str(path) and res.stderr == ""
    text = path.read_text()
    problem = load_problem(path)
    assert problem.name == "robot"
    assert list(problem.states) == ["x", "y"] and list(problem.controls) == ["ux", "uy"]
    assert [p.name for p in out.iterdir()] == ["robot.yaml"]  # no temporary file left

    path.write_text("# my edits\n")
    again = cli("init", "robot", "--like", TINY, "-o", path)
    assert again.exit_code == 2
    assert "exists" in again.stderr and "--force" in again.stderr and again.stdout == ""
    assert path.read_text() == "# my edits\n"

    forced = cli("init", "robot", "--like", TINY, "-o", path, "--force")
    assert forced.exit_code == 0, forced.stderr
    assert forced.stdout.strip() == str(path) and path.read_text() == text


def test_init_output_into_a_missing_folder_is_not_an_internal_error(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # a traceback file, if any, goes here
    path = tmp_path / "missing" / "robot.yaml"
    res = cli("init", "robot", "-o", path)
    assert "internal error" not in res.stderr, res.stderr
    assert res.exit_code in (0, 2), res.stderr
    if res.exit_code == 0:  # made the folder
        assert res.stdout.strip() == str(path) and path.is_file()
    else:  # or said why not
        assert str(path.parent) in res.stderr and not path.exists()


# ---------------------------------------------------------------- internal errors
def test_internal_error_is_one_line_and_debug_shows_the_traceback(monkeypatch, tmp_path):
    import diffplan.stages.check.stage

    def boom(*args, **kwargs):
        raise ZeroDivisionError("injected bug")

    monkeypatch.setattr(diffplan.stages.check.stage, "run_check", boom)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the traceback file goes
    cache = tmp_path / "cache"
    res = cli("check", TINY, "--cache-dir", cache)
    assert res.exit_code == 3, res.stderr + repr(res.exception)
    assert "Traceback" not in res.stderr and res.stdout == ""
    lines = [l for l in res.stderr.splitlines() if "internal error" in l]
    assert len(lines) == 1 and lines[0].startswith("internal error: ZeroDivisionError: injected bug")
    m = re.search(r"the traceback is in (\S+?);", lines[0])
    assert m, lines[0]
    saved = Path(m.group(1))
    assert saved.parent == tmp_path and saved.is_file()
    assert "Traceback (most recent call last)" in saved.read_text() and "boom" in saved.read_text()
    assert "--debug" in lines[0]
    assert not entries(cache, "check") and not scratch(cache)

    for args, env in ((("--debug", "check", TINY, "--cache-dir", cache), None),
                      (("check", TINY, "--cache-dir", cache), {"DIFFPLAN_DEBUG": "1"})):
        dbg = cli(*args, env=env)
        # not swallowed: re-raised (the interpreter prints it, see the next test), or printed
        assert isinstance(dbg.exception, ZeroDivisionError) or "Traceback" in dbg.stderr, (args, dbg.stderr)
        assert "internal error" not in dbg.stderr
    assert list(tmp_path.glob("diffplan-internal-error-*")) == [saved]  # --debug writes no file


def test_debug_prints_the_traceback_in_a_real_process(tmp_path):
    code = ("import sys\nimport diffplan.stages.check.stage\n"
            "def boom(*args, **kwargs):\n    raise ZeroDivisionError('injected bug')\n"
            "diffplan.stages.check.stage.run_check = boom\n"
            "from diffplan.cli import main\nsys.argv = ['diffplan', *sys.argv[1:]]\nmain()\n")
    env = proc_env(TMPDIR=str(tmp_path))
    args = ["check", str(TINY), "--cache-dir", str(tmp_path / "cache")]
    plain = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                           env=env, timeout=120)
    assert plain.returncode == 3, plain.stderr
    assert "Traceback" not in plain.stderr and "internal error: ZeroDivisionError" in plain.stderr
    dbg = subprocess.run([sys.executable, "-c", code, "--debug", *args], capture_output=True, text=True,
                         env=env, timeout=120)
    assert dbg.returncode != 0, dbg.stderr
    assert "Traceback (most recent call last)" in dbg.stderr
    assert "ZeroDivisionError: injected bug" in dbg.stderr and "internal error" not in dbg.stderr
    assert dbg.stdout == plain.stdout == ""


# ------------------------------------------------------------------------- a full disk, a read-only cache
@pytest.mark.parametrize("err", ["ENOSPC", "EROFS"])
def test_a_full_disk_or_read_only_cache_is_one_line_and_exit_2(tmp_path, monkeypatch, err):
    import errno

    import diffplan.pipeline.fileio as fileio

    cache = tmp_path / "cache"
    code = getattr(errno, err)
    real_open = fileio._open

    def failing(path):
        if Path(path).name.startswith("particles"):  # the forward stage's big array
            raise OSError(code, os.strerror(code), str(path))
        return real_open(path)

    monkeypatch.setattr(fileio, "_open", failing)
    res = cli("forward", TINY, *SMALL, "--cache-dir", cache)
    assert res.exit_code == 2, (res.stderr, res.exception)
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and os.strerror(code) in lines[0] and "--cache-dir" in lines[0], res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert not entries(cache, "forward") and not scratch(cache)
    monkeypatch.setattr(fileio, "_open", real_open)  # the disk has room again: the next run recovers
    ok = cli("forward", TINY, *SMALL, "--cache-dir", cache)
    assert ok.exit_code == 0, ok.stderr
    assert len(entries(cache, "forward")) == 1
