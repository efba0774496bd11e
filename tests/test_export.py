"""`diffplan export`: the exported file computes the in-process law (parity on 10^4 seeded pairs,
guard included), its rollout lands where `diffplan rollout` does, the sidecar says what a replay
needs, the batch size is dynamic, the `.pt2` loads without diffplan, the replay example runs on
onnxruntime and numpy alone, the `kde` law and the handover blend export with the forward KDEs as
constants, and bad formats or a missing extra are refused (exit 2).

Every problem here is trained in seconds (tiny forward clouds, epochs and networks), so the laws
are poor; the checks compare the file with the law, not the law with the target.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("export")

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"
REPLAY = ROOT / "examples" / "replay_onnx.py"

TINY_SCORE = ["forward.particles=1000", "forward.snapshots=10", "forward.substeps=1", "train.epochs=30",
              "train.batch_size=512", "train.extra_queries=100", "train.fit_particles=0", "train.hidden=[32, 32]",
              "rollout.particles=200", "rollout.steps=50"]
TINY_OBSTACLES = [*TINY_SCORE, "rollout.handover=0"]
TINY_KL = ["train.algorithm=kl", "train.kl.epochs=5", "train.kl.particles=100", "train.kl.loss_snapshots=4",
           "train.kl.hidden=[16]", "forward.particles=1000", "forward.snapshots=10", "rollout.particles=200",
           "rollout.steps=50"]
TINY_LTI = ["forward.particles=500", "rollout.particles=300", "rollout.steps=200"]

# Where a run must not see diffplan: the package blocked in sys.modules, and no PYTHONPATH to it.
NO_DIFFPLAN = "import sys; sys.modules['diffplan'] = None\n"


def _sets(overrides):
    return [a for o in overrides for a in ("--set", o)]


def diffplan(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "200", **(env or {})}
    full_env.pop("DIFFPLAN_CACHE_DIR", None)
    return subprocess.run([sys.executable, "-m", "diffplan", *args], cwd=cwd, env=full_env,
                          capture_output=True, text=True, timeout=900)


def without_diffplan(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("export")


def _export(work: Path, problem: str, overrides, name: str, fmt: str = "onnx") -> tuple[Path, dict]:
    path = work / name
    out = diffplan("export", str(PROBLEMS / problem), *_sets(overrides), "--format", fmt, "-o", str(path),
                   "--cache-dir", str(work / "cache"), cwd=work)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == [str(path), str(path) + ".json"]
    return path, json.loads(Path(str(path) + ".json").read_text())


@pytest.fixture(scope="module")
def unicycle(work):
    return _export(work, "unicycle.yaml", TINY_SCORE, "policy.onnx")


@pytest.fixture(scope="module")
def obstacles(work):
    return _export(work, "unicycle_obstacles.yaml", TINY_OBSTACLES, "obstacles.onnx")


def test_score_with_obstacles_matches_the_in_process_law_where_the_guard_acts(obstacles):
    path, side = obstacles
    par = side["parity"]
    assert par["points"] == 10_000
    assert par["guard_active_fraction"] >= 0.10  # the floor; 0.154 measured
    assert par["error"] < 1.2e-5  # 4.3e-6 measured (float32 sin of the time embedding, ORT vs torch)
    assert side["guard"]["rate"] == pytest.approx(0.5 * 50 / 10.0)
    # the file's own rollout: the same start particles and grid, the same energy ratio
    ro = par["rollout"]
    assert ro["particles"] == 200 and ro["steps"] == 50
    assert ro["relative_difference"] < 1e-6  # 2e-11 measured: float32 states in, float32 u out


def test_sidecar_says_what_a_replay_needs(obstacles, unicycle):
    _, side = obstacles
    assert side["format"] == "onnx" and side["file"] == "obstacles.onnx"
    assert side["states"] == ["x", "y", "theta"] and side["controls"] == ["v", "omega"]
    assert side["horizon"] == 10.0 and side["dt"] == 0.05 and side["eps"] == 0.0
    assert side["integrator"] == "rk4" and side["grid"]["kind"] == "uniform"
    assert len(side["grid"]["times"]) == 51 and side["grid"]["times"][-1] == pytest.approx(10.0)
    assert side["domain"]["periodic"] == ["theta"]
    assert side["periodic"] == [{"state": "theta", "index": 2, "period": pytest.approx(2 * np.pi)}]
    assert [ob["radius"] for ob in side["obstacles"]] == [0.6, 0.6]
    assert "mirrored" in side["boundary"]
    assert set(side["cache_keys"]) == {"forward", "train", "rollout"}
    assert all(len(k) == 64 for k in side["cache_keys"].values())
    assert {"diffplan", "torch", "onnx", "onnxscript", "onnxruntime"} <= set(side["versions"])
    assert side["contract"]["batch"] == "dynamic"
    assert unicycle[1]["guard"] is None  # no obstacles, no guard
    assert unicycle[1]["parity"]["guard_active_fraction"] is None


def test_a_start_exports_both_legs_in_one_file_guarded_after_the_sign_change(work):
    """p_start -> p_n -> p_target in one file (docs/theory.md#start-distributions): parity at times of
    both legs, the guard exercised on each, the file's two-leg rollout where the stage's lands, and a
    sidecar whose horizon is the whole law's."""
    text = (PROBLEMS / "unicycle_obstacles.yaml").read_text() + (
        "\nstart:\n  gaussian: {mean: [-2, 0, 0], cov: [0.05, 0.05, 0.1]}\n  horizon: 4.0\n")
    (work / "obstacles_start.yaml").write_text(text)
    path = work / "start.pt2"  # the legs are the law's, not the format's: the quicker torch.export
    out = diffplan("export", str(work / "obstacles_start.yaml"), *_sets(TINY_OBSTACLES), "--format", "torch",
                   "-o", str(path), "--cache-dir", str(work / "cache"), cwd=work)
    assert out.returncode == 0, out.stderr[-3000:]
    side = json.loads(Path(str(path) + ".json").read_text())
    par = side["parity"]
    assert par["error"] < 1.5e-5 and par["guard_active_fraction"] >= 0.10  # measured 7.5e-6 and 0.157
    # the first leg's input envelope: at these tiny settings the law stays within it at the parity
    # states (measured 0), so it is exercised below with its caps cut tenfold
    assert par["envelope_active_fraction"] is not None
    L1 = 4.0 - 0.01 * 0.05 / 2  # the first leg begins at the start problem's eps (1% of p_start's variance)
    assert side["legs"]["first"]["span"] == pytest.approx(L1) and side["horizon"] == pytest.approx(L1 + 10.0)
    times = np.array(side["grid"]["times"])
    assert times[0] == 0.0 and times[-1] == pytest.approx(L1 + 10.0) and np.isclose(times, L1).any()  # both legs
    assert side["start"]["law"]["law"]["mean"] == [-2.0, 0.0, 0.0]
    assert {"start_forward", "start_train"} <= set(side["cache_keys"])
    # 0.0043 measured: the first leg spreads the swarm, which amplifies the file's float32 differences
    # (7.8e-8 on the same problem when the first leg began at eps = 0 with 50 uniform steps)
    assert par["rollout"]["relative_difference"] < 0.01 and par["rollout"]["steps"] == 100

    # the exported module keeps the envelope in its place (after the law, before the sign and the guard):
    # with its caps cut tenfold it binds at most rows of the first leg, in the file as in process
    import torch

    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem
    from diffplan.stages.export.law import exportable_law
    from diffplan.stages.train.controller import InputEnvelope, TwoLegs

    problem = load_problem(work / "obstacles_start.yaml", TINY_OBSTACLES)
    pipe = Pipeline(problem, cache=Cache(work / "cache"))
    law = TwoLegs(pipe.load("start_train"), pipe.load("train"))
    env = law.first.envelope
    law.first.envelope = InputEnvelope(env.taus, env.caps / 10, env.horizon)
    module = exportable_law(law, problem)
    gen = torch.Generator().manual_seed(0)
    x = (torch.rand(300, 3, generator=gen, dtype=torch.float64) * torch.tensor([6.0, 6.0, 6.28])
         - torch.tensor([3.0, 3.0, 3.14])).to(torch.float32)
    bound = 0
    for t in (0.5, 2.0, 3.9):  # first-leg times of the whole law
        want = law(t, x.double())
        got = module(torch.full((len(x),), t, dtype=torch.float32), x).double()
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-5 * float(want.abs().max()))
        raw = law.first.evaluate(L1 - t, x.double())
        bound += int((raw.norm(dim=1) > law.first.envelope.cap(L1 - t)).sum())
    assert bound > 300  # the cut caps bind at more than a third of the 900 rows


def test_onnx_batch_size_is_dynamic(unicycle):
    import onnxruntime

    path, _ = unicycle
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    outs = []
    for batch in (1, 7, 1000):
        t = rng.uniform(0, 5, batch).astype(np.float32)
        x = rng.uniform(-3, 3, (batch, 3)).astype(np.float32)
        u = session.run(["u"], {"t": t, "x": x})[0]
        assert u.shape == (batch, 2) and u.dtype == np.float32
        outs.append((t, x, u))
    # rows do not depend on the batch they come in
    t, x, u = outs[2]
    one = session.run(["u"], {"t": t[:1], "x": x[:1]})[0]
    np.testing.assert_allclose(one, u[:1], rtol=1e-5, atol=1e-6)


def _replay_from(path: Path, art: Path, work: Path) -> dict:
    """The replay example's --json figures, without diffplan, from a rollout artifact's own
    start particles and target samples."""
    code = NO_DIFFPLAN + f"sys.argv = ['replay', {str(path)!r}, '--json', '--start', {str(art / 'start.npy')!r}, " \
        f"'--target', {str(art / 'target_samples.npy')!r}]\nexec(open({str(REPLAY)!r}).read())"
    out = without_diffplan(["-c", code], cwd=work)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_replay_example_without_diffplan_lands_like_the_rollout(work, unicycle):
    path, side = unicycle
    roll = diffplan("rollout", str(PROBLEMS / "unicycle.yaml"), *_sets(TINY_SCORE), "--cache-dir",
                    str(work / "cache"), cwd=work)
    assert roll.returncode == 0, roll.stderr[-2000:]
    art = Path(roll.stdout.split()[-1])
    got = _replay_from(path, art, work)
    ref = side["parity"]["rollout"]["energy_ratio_rollout"]
    assert abs(got["energy_ratio"] - ref) <= 0.10 * ref  # the 10%; 1e-4 apart measured
    assert got["particles"] == 200 and len(got["mean"]) == 3
    # its own uniform starts and target draws, as a user runs it
    plain = without_diffplan([str(REPLAY), str(path), "--particles", "300"], cwd=work)
    assert plain.returncode == 0, plain.stderr[-2000:]
    assert "energy distance to the target" in plain.stdout


def test_replay_example_mirrors_out_of_the_discs_and_lands_like_the_rollout(work, obstacles):
    path, side = obstacles
    art = work / "cache" / "rollout" / side["cache_keys"]["rollout"]  # the fixture's own rollout
    got = _replay_from(path, art, work)
    ref = side["parity"]["rollout"]["energy_ratio_rollout"]
    assert abs(got["energy_ratio"] - ref) <= 1e-3 * ref  # 4e-6 apart measured
    assert got["mirrored_out_of_obstacles"] == 0  # the guard keeps the particles out, as in the rollout
    # its own starts, uniform on the box minus the discs
    plain = without_diffplan([str(REPLAY), str(path), "--particles", "300"], cwd=work)
    assert plain.returncode == 0, plain.stderr[-2000:]
    assert "steps mirrored out of an obstacle" in plain.stdout


def test_torch_format_is_a_pt2_that_loads_without_diffplan(work):
    path, side = _export(work, "unicycle.yaml", TINY_KL, "kl.pt2", fmt="torch")
    assert side["algorithm"] == "kl" and side["format"] == "torch"
    assert side["parity"]["error"] < 1e-6  # 2.0e-7 measured
    assert side["parity"]["rollout"]["relative_difference"] < 1e-6
    code = NO_DIFFPLAN + (
        "import torch\n"
        f"m = torch.export.load({str(path)!r}).module()\n"
        "for b in (1, 5, 33):\n"
        "    u = m(torch.rand(b), torch.rand(b, 3))\n"
        "    assert u.shape == (b, 2) and u.dtype == torch.float32, u.shape\n"
        "print('ok')\n")
    out = without_diffplan(["-c", code], cwd=work)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def _in_process(work: Path, problem: str, overrides):
    import diffplan

    prob = diffplan.load_problem(PROBLEMS / problem, overrides=overrides)
    return prob, diffplan.controller(prob, cache=diffplan.Cache(work / "cache"))


def _rows(ctrl, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The in-process law one row at a time (each row its own time)."""
    import torch

    return np.concatenate([ctrl(float(ti), torch.as_tensor(xi[None], dtype=torch.float64)).numpy()
                           for ti, xi in zip(t, x)])


def test_outside_its_design_the_file_holds_clamps_and_projects_like_the_law(work, unicycle):
    # the unicycle is driftless: past T, u = 0 holds every state; before 0 the law at 0; a state
    # outside the box is the one projected onto it (x, y clamped, theta wrapped)
    import onnxruntime

    path, side = unicycle
    assert side["outside"]["after_end"].startswith("t > t_end: u = 0 (a driftless") and side["outside"]["t_end"] == 5.0
    prob, ctrl = _in_process(work, "unicycle.yaml", TINY_SCORE)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    t = np.array([-1.0, 0.0, 5.001, 9.0, 2.0, 2.0, 2.0], np.float32)
    x = np.array([[0.2, 0.1, 0.3]] * 4 + [[5.0, -4.0, 0.3], [3.0, -3.0, 0.3], [0.2, 0.1, 0.3 - 4 * np.pi]], np.float32)
    u = session.run(["u"], {"t": t, "x": x})[0]
    ref = _rows(ctrl, t, x)
    scale = np.abs(ref).max()
    assert scale > 0 and np.abs(u - ref).max() <= 1e-5 * scale
    assert np.array_equal(ref[0], ref[1]) and (ref[2:4] == 0).all() and (u[2:4] == 0).all()
    assert np.array_equal(ref[4], ref[5])  # (5, -4) is (3, -3) on the box
    # theta - 4 pi is theta, up to the float32 rounding of theta - 4 pi itself
    assert np.abs(ref[6] - _rows(ctrl, t[:1] * 0 + 2, x[:1])[0]).max() <= 1e-5 * scale


def test_gramian_exports_as_a_table_whose_error_is_measured(work):
    path, side = _export(work, "lti_bistable.yaml", TINY_LTI, "lti.onnx")
    par = side["parity"]
    assert side["algorithm"] == "gramian"
    assert par["gramian_table"]["points"] == 8193 and par["gramian_table"]["tau_min"] == 7.8e-5
    assert par["error"] < 7e-7  # 3.4e-7 measured
    assert par["rollout"]["relative_difference"] < 0.02  # 0.006 measured (the table along the rollout)
    assert side["grid"]["kind"] == "dense_end" and len(side["grid"]["times"]) == 201
    # past t_end = T - eps (the law's last time: a Dirac's score does not exist at T) u = 0, and
    # the sidecar says the drift then moves the states; the file does the same
    import onnxruntime

    assert "drift" in side["outside"]["after_end"] and side["outside"]["after_end"].startswith("t > t_end: u = 0")
    _, ctrl = _in_process(work, "lti_bistable.yaml", TINY_LTI)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    t_end, T = side["outside"]["t_end"], side["horizon"]
    t = np.array([T, T + 1.0], np.float32)
    x = np.tile(np.array([[0.3, -0.2, 0.1, 0.0]], np.float32), (2, 1))
    ref, u = _rows(ctrl, t, x), session.run(["u"], {"t": t, "x": x})[0]
    at_end = _rows(ctrl, [t_end], x[:1])[0]  # the law at its last time, t_end in float64
    assert np.abs(at_end).max() > 1e6 and (ref == 0).all() and (u == 0).all()


def test_handover_blend_exports_with_the_forward_kdes_as_constants(work, obstacles):
    # the obstacles fixture's forward and train artifacts; the blend's KDE at the default kernel:
    # at the shipped file's narrower one (handover_bandwidth_scale 0.35) the tiny cloud's
    # 200-particle rollout is chaotic unless it takes 400 steps. The blend's sums are float64, so
    # the file is as far from the law as the float32 network is (a float32 blend: 2.5e-6)
    over = [o for o in TINY_SCORE if not o.startswith("rollout.steps")] + [
        "rollout.handover=0.1", "rollout.handover_bandwidth_scale=1.0", "rollout.steps=100"]
    path, side = _export(work, "unicycle_obstacles.yaml", over, "handover.pt2", fmt="torch")
    par = side["parity"]
    assert side["handover"]["level"] == pytest.approx(0.1) and side["handover"]["bandwidth_scale"] == 1.0
    assert side["handover"]["snapshots"] == 10 and side["handover"]["kernels_per_snapshot"] == 1000
    assert par["handover_active_fraction"] >= 0.10 and par["guard_active_fraction"] >= 0.10
    assert par["error"] < 1e-7  # 4.2e-8 measured
    assert 0 < par["in_process_spread"] < 2e-8  # 7.2e-9 measured: the in-process law against itself
    assert par["rollout"]["steps"] == 100
    # 5.4e-6 measured at 590ef24 (9e-8 before the score targets' fix of 2026-12-24): the per-evaluation
    # error above is unchanged, the tiny law's 100 steps amplify the round-off more
    assert par["rollout"]["relative_difference"] < 1e-5


def test_kde_law_exports_to_onnx_and_rows_at_different_times_share_a_call(work, unicycle):
    import onnxruntime

    path, side = _export(work, "unicycle.yaml", [*TINY_SCORE, "train.algorithm=kde"], "kde.onnx")
    par = side["parity"]
    assert side["algorithm"] == "kde" and side["handover"] is None and side["guard"] is None
    assert par["error"] < 5e-6  # 2.1e-6 measured
    assert par["rollout"]["relative_difference"] < 1e-3  # 1.1e-4 measured
    # each row is summed over the snapshots around its own time: a mixed batch gives row by row
    # what each row gives alone
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    t = rng.uniform(0, 5, 64).astype(np.float32)
    x = rng.uniform(-3, 3, (64, 3)).astype(np.float32)
    u = session.run(["u"], {"t": t, "x": x})[0]
    one = np.concatenate([session.run(["u"], {"t": t[i:i + 1], "x": x[i:i + 1]})[0] for i in range(64)])
    assert np.abs(u - one).max() <= 1e-5 * np.abs(u).max()


def test_bad_format_and_a_missing_extra_exit_2_before_anything_runs(work):
    bad = diffplan("export", str(PROBLEMS / "unicycle.yaml"), "--format", "tflite", cwd=work)
    assert bad.returncode == 2 and "onnx, torch" in bad.stderr
    hidden = work / "hide"
    (hidden / "onnxruntime").mkdir(parents=True)
    (hidden / "onnxruntime" / "__init__.py").write_text("raise ImportError('hidden for the test')\n")
    path = os.pathsep.join([str(hidden), os.environ.get("PYTHONPATH", str(ROOT))])
    out = diffplan("export", str(PROBLEMS / "unicycle.yaml"), "--cache-dir", str(work / "nothing"), cwd=work,
                   env={"PYTHONPATH": path})
    assert out.returncode == 2, out.stderr[-2000:]
    assert "pip install 'diffplan[export]'" in out.stderr and "onnxruntime" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not (work / "nothing").exists()  # nothing trained, nothing cached


def test_a_parity_error_above_the_limit_exits_1_and_keeps_the_files(work, monkeypatch):
    from diffplan.errors import EXIT_CHECK_FAILED
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem
    from diffplan.stages.export import stage

    monkeypatch.setattr(stage, "PARITY_LIMIT", 0.0)  # any difference at all now fails
    pipe = Pipeline(load_problem(PROBLEMS / "unicycle.yaml", TINY_KL), cache=Cache(work / "cache"))
    path = work / "strict.pt2"
    with pytest.raises(stage.ParityFailed, match="differs from the in-process one") as err:
        stage.export_law(pipe, path, fmt="torch")
    assert err.value.exit_code == EXIT_CHECK_FAILED
    side = json.loads(stage.sidecar_path(path).read_text())
    assert path.exists() and side["parity"]["error"] > 0 and side["parity"]["limit"] == 0.0


def test_the_python_api_gives_the_law_the_file_holds(work, unicycle):
    import onnxruntime
    import torch

    import diffplan

    problem = diffplan.load_problem(PROBLEMS / "unicycle.yaml", TINY_SCORE)
    pi = diffplan.controller(problem, cache=diffplan.Cache(work / "cache"))
    x = torch.tensor([[0.5, -1.0, 0.3], [2.0, 2.0, -3.0]], dtype=torch.float64)
    u = pi(1.5, x)
    assert u.shape == (2, 2)
    session = onnxruntime.InferenceSession(str(unicycle[0]), providers=["CPUExecutionProvider"])
    u_file = session.run(["u"], {"t": np.full(2, 1.5, np.float32), "x": x.numpy().astype(np.float32)})[0]
    np.testing.assert_allclose(u_file, u.numpy(), rtol=1e-4, atol=1e-5)
    assert {"export", "controller"} <= set(diffplan.__all__)


def test_gramian_table_interval_by_arithmetic_interpolates_like_the_comparison_with_every_node():
    import math
    from types import SimpleNamespace

    import torch

    from diffplan.stages.export.law import GRAMIAN_TABLE_POINTS, GramianTableLaw, _interval

    taus = np.exp(np.linspace(math.log(5e-5), math.log(5.0), GRAMIAN_TABLE_POINTS))  # as the law builds it
    grid = torch.as_tensor(np.log(taus))
    gen = torch.Generator().manual_seed(0)
    s = torch.cat([torch.rand(20000, generator=gen, dtype=torch.float64) * 16 - 12,  # beyond both ends too
                   grid, grid[:-1] + 0.5 * (grid[1:] - grid[:-1])])  # on every node and between each pair
    f = torch.sin(3 * grid) + grid ** 2  # a tabulated function
    value = lambda i, w: (1 - w[:, 0]) * f[i - 1] + w[:, 0] * f[i]  # noqa: E731
    i_cmp, w_cmp = _interval(grid, s)
    i_ar, w_ar = GramianTableLaw._interval(SimpleNamespace(log_tau=grid), s)
    assert (i_ar >= 1).all() and (i_ar <= len(grid) - 1).all()
    torch.testing.assert_close(value(i_ar, w_ar), value(i_cmp, w_cmp), rtol=0, atol=1e-12)
