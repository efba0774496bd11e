"""`diffplan sweep`: the grid, the summary over seeds, and Ray runs that match sequential ones bit for bit."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from diffplan.errors import DiffplanError, ProblemError
from diffplan.pipeline.sweep import Axis, SweepResult, combinations, csv_text, markdown, parse_axis, summarise

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("sweep")

# the project's smallest problem, as a score law of a few seconds
PROBLEM = str(Path(__file__).resolve().parent / "problems" / "integrator2d.yaml")
SETS = ["train.algorithm=score", "forward.particles=300", "train.epochs=100", "train.batch_size=256",
        "train.hidden=[32, 32]", "report.animate=false"]
SET_ARGS = [a for s in SETS for a in ("--set", s)]


@pytest.mark.parametrize("spec, key, values", [
    ("train.seed=0,1,2", "train.seed", ("0", "1", "2")),
    ("train.hidden=[32, 32],[64, 64, 64]", "train.hidden", ("[32, 32]", "[64, 64, 64]")),
    ("train.lr=1e-3", "train.lr", ("1e-3",)),
    ("forward.spacing='dense_start',uniform", "forward.spacing", ("'dense_start'", "uniform")),
])
def test_a_grid_axis_splits_at_the_commas_outside_brackets(spec, key, values):
    axis = parse_axis(spec)
    assert axis == Axis(key, values)
    assert axis.is_seed == key.endswith(".seed")


@pytest.mark.parametrize("spec, says", [
    ("train.seed", "expected KEY=V1,V2"),
    ("train.seed=", "expected KEY=V1,V2"),
    ("train.seed=0,,1", "expected KEY=V1,V2"),
    ("train.seed=0,1,0", "repeated"),
    ("train..seed=0,1", "invalid key path"),
])
def test_a_bad_grid_names_the_flag(spec, says):
    with pytest.raises(ProblemError) as err:
        parse_axis(spec)
    assert "--grid train" in str(err.value) and says in str(err.value)


def test_combinations_are_the_product_first_axis_slowest():
    axes = [Axis("train.epochs", ("100", "200")), Axis("train.seed", ("0", "1", "2"))]
    combos = combinations(axes)
    assert len(combos) == 6
    assert combos[0] == ("train.epochs=100", "train.seed=0") and combos[3] == ("train.epochs=200", "train.seed=0")
    with pytest.raises(ProblemError, match="swept twice"):
        combinations([Axis("train.seed", ("0",)), Axis("train.seed", ("1",))])
    # keys joined by + move together
    tied = parse_axis("forward.seed+train.seed=0,1")
    assert tied.keys == ("forward.seed", "train.seed") and tied.is_seed
    assert combinations([Axis("train.lr", ("1e-3",)), tied]) == [("train.lr=1e-3", "forward.seed=0", "train.seed=0"),
                                                                ("train.lr=1e-3", "forward.seed=1", "train.seed=1")]
    assert not parse_axis("forward.seed+train.lr=1,2").is_seed
    with pytest.raises(ProblemError, match="swept twice"):
        combinations([tied, Axis("train.seed", ("3",))])


def test_the_summary_over_seeds_has_the_sample_std_min_and_max():
    axes = [Axis("train.epochs", ("100", "200")), Axis("train.seed", ("0", "1", "2"))]
    ratios = {("100", "0"): 0.1, ("100", "1"): 0.2, ("100", "2"): 0.6, ("200", "0"): 0.05, ("200", "1"): 0.05,
              ("200", "2"): 0.05}
    runs = [{"options": {"train.epochs": e, "train.seed": s}, "metrics": {"energy_ratio": r}}
            for (e, s), r in ratios.items()]
    groups = summarise(axes, runs)
    assert [g["options"] for g in groups] == [{"train.epochs": "100"}, {"train.epochs": "200"}]
    first = groups[0]["metrics"]["energy_ratio"]
    assert first["mean"] == pytest.approx(0.3) and first["min"] == 0.1 and first["max"] == 0.6
    assert first["std"] == pytest.approx(math.sqrt(((0.2) ** 2 + 0.1 ** 2 + 0.3 ** 2) / 2))  # n - 1
    assert groups[1]["metrics"]["energy_ratio"]["std"] == pytest.approx(0.0)
    assert groups[0]["runs"] == 3
    assert summarise([Axis("train.epochs", ("100",))], runs[:1]) == []  # no seed axis: no summary
    one = summarise([Axis("forward.seed", ("0",))], [{"options": {"forward.seed": "0"}, "metrics": {"m": 1.0}}])
    assert one[0]["metrics"]["m"]["std"] is None  # one run has no spread
    result = SweepResult(axes, runs, groups)
    table = markdown(result)
    assert "| train.epochs | train.seed | energy_ratio |" in table and "0.3 +- 0.2646 (0.1 to 0.6)" in table
    rows = csv_text(result).splitlines()
    assert rows[0] == "train.epochs,train.seed,energy_ratio" and rows[3] == "100,2,0.6"


def test_without_ray_the_sweep_says_how_to_install_it(tmp_path, monkeypatch):
    from diffplan.pipeline import sweep as sweep_mod
    from diffplan.pipeline.cache import Cache

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(DiffplanError, match=r"pip install -e '\.\[sweep\]'") as err:
        sweep_mod.run_sweep(PROBLEM, [parse_axis("train.seed=0,1")], SETS, cache=Cache(tmp_path / "c"))
    assert err.value.exit_code == 2


def _cli(*args: str, cwd: Path, **kw) -> subprocess.CompletedProcess | subprocess.Popen:
    env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "200", "RAY_ADDRESS": ""}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    cmd = [sys.executable, "-m", "diffplan", *args]
    if kw.get("background"):
        # SIGINT at its default in the child: a suite started in the background (`cmd &`) ignores it,
        # and a child inherits that
        return subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def sequential(tmp_path_factory) -> dict[str, dict]:
    """The rollout metrics of seeds 0 and 1, each a plain `diffplan rollout --threads 1`."""
    d = tmp_path_factory.mktemp("sequential")
    out = {}
    for seed in ("0", "1"):
        r = _cli("rollout", PROBLEM, *SET_ARGS, "--set", f"train.seed={seed}", "--threads", "1", "--json", cwd=d)
        assert r.returncode == 0, r.stderr
        out[seed] = json.loads(r.stdout)
    assert out["0"]["energy_ratio"] != out["1"]["energy_ratio"]  # the seed matters
    return out


def _parent(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat[stat.rindex(")") + 2:].split()[1])  # the field after the state


def _task_pids(driver: int) -> list[int]:
    """The Ray workers running a task of the sweep `driver` now (Ray titles them ray::_task): its
    local Ray's descendants only, never another sweep's on the same machine."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if not (p / "cmdline").read_bytes().startswith(b"ray::_task"):
                    continue
                up = int(p.name)
                while up > 1 and up != driver:
                    up = _parent(up)
            except (OSError, ValueError):
                continue
            if up == driver:
                pids.append(int(p.name))
    return pids


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the worker through /proc (Linux)")
def test_a_worker_killed_with_sigkill_is_retried_and_the_sweep_completes(sequential, tmp_path):
    proc = _cli("sweep", PROBLEM, *SET_ARGS, "--grid", "train.seed=1", "--json", cwd=tmp_path, background=True)
    killed, t0 = None, time.monotonic()
    while killed is None and proc.poll() is None and time.monotonic() - t0 < 120:
        pids = _task_pids(proc.pid)
        if pids:
            time.sleep(0.3)  # into the work
            os.kill(pids[0], signal.SIGKILL)
            killed = pids[0]
        time.sleep(0.02)
    out, err = proc.communicate(timeout=600)
    assert killed is not None, err
    assert proc.returncode == 0, err
    (run,) = json.loads(out)["runs"]
    assert run["metrics"] == sequential["1"]


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the workers through /proc (Linux)")
def test_a_local_ray_sweep_interrupted_and_rerun_gives_the_sequential_runs_bit_for_bit(sequential, tmp_path):
    """Three seeds on a local Ray, Ctrl-C once the first run is cached: exit 130 in one line, that
    run's artifact kept whole. The rerun says it found it, leaves it untouched, computes the
    other two, and gives the metrics of plain sequential `diffplan rollout` runs bit for bit; a
    third run computes nothing and writes the Markdown table and the report."""
    grid = ("--grid", "train.seed=0,1,2")
    proc = _cli("sweep", PROBLEM, *SET_ARGS, *grid, "--json", cwd=tmp_path, background=True)
    rollouts = tmp_path / ".diffplan" / "rollout"
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < 300 and not list(rollouts.glob("*/manifest.json")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "interrupted" and "Traceback" not in err
    assert "3 runs (1 forward stage shared, 0 cached)" in err  # the seeds share one forward stage
    done = {p.parent.name: p.stat().st_mtime_ns for p in rollouts.glob("*/manifest.json")}
    assert 1 <= len(done) < 3
    again = _cli("sweep", PROBLEM, *SET_ARGS, *grid, "--json", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert f"3 runs (0 forward stages shared, {len(done)} cached)" in again.stderr  # the forward too
    doc = json.loads(again.stdout)
    for key, mtime in done.items():  # the finished runs were found, not computed again
        assert (rollouts / key / "manifest.json").stat().st_mtime_ns == mtime
        assert key in {r["rollout_key"] for r in doc["runs"]}
    assert len(list(rollouts.glob("*/manifest.json"))) == 3
    for run in doc["runs"]:
        if run["options"]["train.seed"] in sequential:
            assert run["metrics"] == sequential[run["options"]["train.seed"]]
    assert not [p for p in (tmp_path / ".diffplan").rglob(".tmp-*")]  # no half-written artifact left
    (group,) = doc["groups"]
    e = [r["metrics"]["energy_ratio"] for r in doc["runs"]]
    assert group["metrics"]["energy_ratio"]["mean"] == pytest.approx(sum(e) / 3)
    assert group["metrics"]["energy_ratio"]["min"] == min(e)
    # once more: everything is cached; the Markdown table on stdout, and the report
    table = _cli("sweep", PROBLEM, *SET_ARGS, *grid, "--report", "sweep.html", cwd=tmp_path)
    assert table.returncode == 0, table.stderr
    assert "(0 forward stages shared, 3 cached): nothing to compute, Ray not started" in table.stderr
    assert table.stdout.startswith("| train.seed | energy_ratio |") and "Over train.seed: mean +- std" in table.stdout
    # the report: the tables and a figure per metric, written whole
    html = (tmp_path / "sweep.html").read_text()
    assert "<h2>Over the seeds</h2>" in html and html.count('src="data:image/png;base64,') == 4  # 4 metrics
    assert f"{e[0]:.4g}" in html and not list(tmp_path.glob(".*.tmp"))
    missing = _cli("sweep", PROBLEM, *SET_ARGS, "--grid", "train.seed=0", "--report", "no/such/r.html", cwd=tmp_path)
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_a_bad_value_fails_before_any_run_naming_the_option(tmp_path):
    r = _cli("sweep", PROBLEM, *SET_ARGS, "--grid", "train.seed=0,1", "--grid", "train.epochs=100,-5", cwd=tmp_path)
    assert r.returncode == 2 and "train.epochs" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / ".diffplan").exists()  # nothing ran


def _kill_under(folder: Path) -> None:
    """SIGKILL every process whose command line or open files are under `folder` (the cluster's
    temp dir): `ray stop` would stop every Ray on the machine, the other tests' too."""
    for _ in range(2):
        for p in Path("/proc").iterdir():
            if not p.name.isdigit() or int(p.name) == os.getpid():
                continue
            try:
                hit = str(folder) in (p / "cmdline").read_bytes().decode(errors="replace")
                if not hit:
                    hit = any(os.readlink(fd).startswith(str(folder)) for fd in (p / "fd").iterdir())
            except OSError:
                continue
            if hit:
                try:
                    os.kill(int(p.name), signal.SIGKILL)
                except OSError:
                    pass
        time.sleep(0.5)


@pytest.fixture
def cluster():
    """A Ray cluster of one node started with `ray start --head` on 127.0.0.1, as a user starts one."""
    import socket
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="dpray", dir="/tmp"))  # short: Ray's socket paths are limited
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_ADDRESS": ""}
    ray_cli = Path(sys.executable).parent / "ray"
    try:
        subprocess.run([str(ray_cli), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                        "--num-cpus", "2", "--temp-dir", str(folder / "r"), "--include-dashboard", "false",
                        "--disable-usage-stats"], env=env, check=True, capture_output=True, timeout=120)
        yield f"127.0.0.1:{port}"
    finally:
        _kill_under(folder)
        import shutil

        shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="stops the cluster's processes through /proc (Linux)")
def test_a_sweep_joins_a_cluster_started_with_ray_start(sequential, cluster, tmp_path):
    r = _cli("sweep", PROBLEM, *SET_ARGS, "--grid", "train.seed=0", "--address", cluster, "--cache-dir",
             str(tmp_path / "shared"), "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "on 2 CPUs" in r.stderr
    for run in json.loads(r.stdout)["runs"]:
        assert run["metrics"] == sequential[run["options"]["train.seed"]]
    assert len(list((tmp_path / "shared" / "rollout").glob("*/manifest.json"))) == 1  # the cache it was given


def test_the_results_table_of_a_run_over_seeds_shows_mean_and_std():
    """`benchmarks/run_all.py --seeds N` records each run's statistics over the seeds; its table
    renders them as mean ± std."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    try:
        import run_all
    finally:
        sys.path.pop(0)
    stats = {"energy_ratio": {"mean": 0.0123, "std": 0.0041, "min": 0.008, "max": 0.016},
             "mean_error": {"mean": 0.05, "std": None, "min": 0.05, "max": 0.05}}
    doc = {"runs": [{"label": "unicycle/score", "metrics": {"energy_ratio": 0.0123, "mean_error": 0.05},
                     "over_seeds": stats, "seeds": 3, "obstacles": 0, "wall_s": {}, "total_s": 250.0}]}
    (row,) = run_all.render_table(doc).splitlines()[2:]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0].endswith("(seeds 0-2)") and cells[1] == "0.012 ± 0.004" and cells[3] == "0.050"
    # --first-seed K: a file that extends an earlier one names its own seeds
    doc["runs"][0].update(first_seed=3, seeds=2)
    (row,) = run_all.render_table(doc).splitlines()[2:]
    assert row.split("|")[1].strip().endswith("(seeds 3-4)"), row
    assert run_all.SEED_KEYS.split("+") == ["forward.seed", "train.seed", "rollout.seed"]
    assert parse_axis(f"{run_all.SEED_KEYS}=0,1").is_seed
