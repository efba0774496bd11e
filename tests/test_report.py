"""The report renders, references only files that exist, and its figures are real PNGs."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import PROBLEMS

from diffplan.problem.loader import load_problem_text
from diffplan.stages.report.content import algorithm_label
from diffplan.stages.report.figures import figure_loss
from diffplan.stages.report.render import summary_table
from diffplan.stages.report.stage import ReportInputs, build_report
from diffplan.stages.rollout.stage import RolloutData

# one xdist group: the module runs on one worker, so its module fixtures are built once (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("report")

PROBLEM = """
name: toy-report
description: A point in the plane pushed to a Gaussian around a disc.
states: [x, theta]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0]
    u2: [0, 1]
domain:
  box: {x: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
obstacles:
  - {ball: {center: {x: 1.5, theta: 1.5}, radius: 0.5}}
  - {box: {lower: {x: -2.5}, upper: {x: -2.0}}}
target:
  gaussian: {mean: [0, 0], cov: [0.2, 0.1]}
noise: {uniform: {}}
horizon: 2.0
dt: 0.1
"""

PNG = b"\x89PNG\r\n\x1a\n"
ROOT = Path(__file__).resolve().parent.parent


def _inputs(problem) -> ReportInputs:
    rng = np.random.default_rng(0)
    N, S = 300, 5
    start = rng.uniform(-3, 3, (N, 2))
    target = rng.multivariate_normal([0, 0], np.diag([0.2, 0.1]), N)
    snaps = np.stack([(1 - a) * start + a * target for a in np.linspace(0, 1, S)]).astype(np.float32)
    times = np.linspace(0, 2, 21)
    traj = np.stack([(1 - a) * start[:8] + a * target[:8] for a in times / 2]).astype(np.float32)
    series = {"t": np.linspace(0, 2, S).tolist(), "kl": [1.0, 0.6, 0.3, 0.1, None],
              "mean": snaps.mean(1).tolist(), "cov": [np.cov(s.T).tolist() for s in snaps],
              "forward_mean": snaps.mean(1).tolist(), "forward_cov": [np.cov(s.T).tolist() for s in snaps]}
    metrics = {"energy_distance": 0.01, "energy_distance_start": 1.0, "energy_ratio": 0.01,
               "kl": None, "kl_start": 2.0, "kl_ratio": None, "in_target": 0.9, "in_target_start": 0.05,
               "obstacle_crossed_fraction": 0.1, "effort_mean": 3.0}
    rollout = RolloutData(terminal=snaps[-1], start=snaps[0], target=target.astype(np.float32),
                          trajectories=traj, times=times, snapshots=snaps, snapshot_times=np.linspace(0, 2, S),
                          effort=np.ones(N, np.float32), metrics=metrics, series=series,
                          meta={"integrator": "rk4", "grid": "uniform", "steps": 20})
    forward = SimpleNamespace(times=np.linspace(0, 2, 11), particles=np.stack([snaps[-1]] * 11))
    train = {"algorithm": "score", "wall_s": 1.0,
             "history": {"epoch": [0, 10, 20], "train": [1.0, 0.5, 0.2], "val": [1.1, 0.6, 0.3]}}
    check = {"verdict": {"status": "applies", "sentence": "The paper's theorem applies <really>."}}
    return ReportInputs(rollout=rollout, check=check, forward=forward, train=train,
                        wall_times={"forward": 1.5, "train": None}, cache_keys={"rollout": "k" * 64},
                        settings={name: problem.fingerprint(name) for name, _ in problem.sections})


@pytest.fixture(scope="module")
def problem():
    return load_problem_text(PROBLEM, file="toy.yaml")


def test_html_report_references_existing_pngs(problem, tmp_path):
    meta = build_report(problem, _inputs(problem), tmp_path, fmt="html")
    assert meta["path"] == "report.html"
    html = (tmp_path / "report.html").read_text()
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]+)"', html)
    assert {"snapshots.png", "terminal.png", "trajectories.png", "kl.png", "loss.png"} <= set(srcs)
    for src in srcs:
        data = (tmp_path / src).read_bytes()
        assert data.startswith(PNG) and len(data) > 5000, src
    for href in re.findall(r'href="([^"#]+)"', html):
        assert (tmp_path / href).exists(), href
    assert json.loads((tmp_path / "metrics.json").read_text())["energy_ratio"] == 0.01
    assert "&lt;really&gt;" in html  # escaped, not markup
    assert "<math" in html and "toy-report" in html and "k" * 64 in html


def test_markdown_report(problem, tmp_path):
    meta = build_report(problem, _inputs(problem), tmp_path, fmt="md")
    assert meta["path"] == "report.md"
    md = (tmp_path / "report.md").read_text()
    for src in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (tmp_path / src).read_bytes().startswith(PNG)
    assert "| `energy_distance` | 0.01 | 1 | 0.01 |" in md
    assert "dθ/dt = u₂" in md


def test_loss_history_as_rows(tmp_path):
    rows = [{"epoch": 0, "train": 1.0, "val": None}, {"epoch": 5, "train": 0.4, "val": 0.5}]
    path = figure_loss({"algorithm": "score", "history": rows}, tmp_path / "loss.png")
    assert path.read_bytes().startswith(PNG)


def test_no_loss_figure_without_history(tmp_path):
    assert figure_loss({"algorithm": "gramian", "history": {}}, tmp_path / "loss.png") is None
    assert figure_loss(None, tmp_path / "loss.png") is None


def test_summary_table_renders():
    from rich.console import Console

    console = Console(record=True, width=100)
    console.print(summary_table({"energy_distance": 0.5, "energy_distance_start": 1.0, "energy_ratio": 0.5,
                                 "in_target": 0.7, "in_target_start": 0.1}))
    text = console.export_text()
    assert "energy_distance" in text and "0.5" in text and "in_target" in text


def test_the_report_names_the_network_algorithm_1_started_from():
    assert algorithm_label({"algorithm": "kl"}) == "kl"
    assert algorithm_label({"algorithm": "kl", "init": {"algorithm": "score"}}) == \
        "kl, started from the score network"


def test_what_the_page_says_is_computed_without_matplotlib_jinja2_or_rich():
    code = ("import sys\n"
            "sys.path.insert(0, 'tests')\n"
            "from test_report import PROBLEM, _inputs\n"
            "from diffplan.problem.loader import load_problem_text\n"
            "from diffplan.stages.report.content import report_context\n"
            "p = load_problem_text(PROBLEM, file='toy.yaml')\n"
            "ctx = report_context(p, _inputs(p), [])\n"
            "row = ctx['distance_rows'][0]\n"
            "assert (row['name'], row['value'], row['ratio']) == ('energy_distance', '0.01', '0.01'), row\n"
            "assert ctx['check'] == {**ctx['check'], 'status': 'applies', 'summary': "
            "\"The paper's theorem applies <really>.\"}, ctx['check']\n"
            "assert ctx['wall_times'] == [{'stage': 'forward', 'seconds': '1.5'}, {'stage': 'train', 'seconds': '—'}]\n"
            "loaded = {'matplotlib', 'jinja2', 'rich'} & set(sys.modules)\n"
            "assert not loaded, loaded\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_the_report_says_whether_the_forward_law_reached_p_n():
    from diffplan.stages.report.content import forward_mixing

    mixed = {"mixed": True, "ratio": 0.0012, "threshold": 0.1}
    assert forward_mixing(mixed, 5.0) == {"status": "mixed", "text": (
        "p^f_T reached p_n: at T = 5 its energy distance to p_n is 0.0012 of p_target's (threshold 0.1, "
        "every coordinate too).")}
    unmixed = {"mixed": False, "ratio": 0.2, "threshold": 0.1, "worst_coordinate": "x",
               "ratio_per_coordinate": {"x": 0.44, "y": 0.1},
               "suggest": {"horizon": 22.0, "at_least": False, "fit_times": [2.5, 5.0]}}
    out = forward_mixing(unmixed, 5.0)
    assert out["status"] == "not_mixed" and "raise horizon to about 22" in out["text"]
    assert "\n" not in out["text"] and not out["text"].startswith("warning")
    assert forward_mixing(None, 5.0)["status"] == "unknown"  # an artifact of an earlier version
    assert "noise: forward" in forward_mixing({"mixed": None, "reason": "noise: forward has no density"},
                                              5.0)["text"]


def test_the_page_shows_the_forward_verdict(problem, tmp_path):
    inputs = _inputs(problem)
    inputs.forward.meta = {"mixing": {"mixed": False, "ratio": 0.2, "threshold": 0.1, "worst_coordinate": None,
                                      "ratio_per_coordinate": {},
                                      "suggest": {"horizon": 9.0, "at_least": True, "fit_times": [1, 2]}}}
    build_report(problem, inputs, tmp_path, fmt="html")
    html = (tmp_path / "report.html").read_text()
    assert '<p class="verdict none">' in html and "raise horizon to at least 9" in html


def test_the_page_shows_the_training_verdict(problem, tmp_path):
    inputs = _inputs(problem)
    inputs.train = {"algorithm": "kl", "settings": {"epochs": 30},
                    "convergence": {"verdict": "still_falling", "tail": 0.2, "tail_share": 0.17,
                                    "tail_from_epoch": 16, "still_falling": 0.1}}
    build_report(problem, inputs, tmp_path, fmt="md")
    md = (tmp_path / "report.md").read_text()
    assert "## Training\n\n**poor**: The kl loss is still falling" in md and "Raise train.kl.epochs (now 30)" in md


def _rollout_diagnostics(jump=None, left=False, cov_error=0.1):
    effort = {"explosion": {"max_excess": 0.004, "spans": 10.0}, "worst_ratio": 1.6, "median_max_u": 2.5,
              "threshold": 10.0, "jump": jump, "advice": "more rollout.steps (now 20)"}
    cloud = {"t": [0.0, 1.0, 2.0], "forward_t": [2.0, 1.0, 0.0], "fraction": [0.02, 0.4 if left else 0.03, None],
             "quantile": 0.01, "threshold": 0.1, "judged": "path", "worst": 1, "left": left,
             "advice": "the rollout drifts off the forward law: try more forward.particles"}
    from diffplan.stages.rollout.diagnose import target_miss

    metrics = {"energy_ratio": 0.01, "cov_error": cov_error}
    miss = target_miss(_problem_for_advice(), metrics, {"energy_ratio": 0.001, "cov_error": 0.05}, None, horizon=2.0)
    return {"effort_steps": effort, "forward_cloud": cloud, "metrics": metrics, "target_miss": miss}


def _problem_for_advice():
    from diffplan.problem.loader import load_problem

    return load_problem(PROBLEMS / "unicycle.yaml")


def test_the_report_gives_the_rollout_checks_verdicts():
    from diffplan.stages.report.content import rollout_checks

    ok = rollout_checks(_rollout_diagnostics())
    assert [(c["name"], c["status"]) for c in ok] == [("States", "ok"), ("Control effort", "ok"),
                                                     ("Forward cloud", "ok"), ("Target", "ok")]
    assert ok[3]["text"] == ("The end meets the target: energy ratio 0.01 (threshold 0.03), covariance error 0.1 "
                             "(threshold 0.3).")
    assert "0.004 spans outside" in ok[0]["text"] and "1.6 times" in ok[1]["text"] and "3.0%" in ok[2]["text"]
    jump = {"step": 19, "t": 1.9, "t_end": 2.0, "max_u": 4800.0, "ratio": 41.0, "count": 1}
    bad = rollout_checks(_rollout_diagnostics(jump=jump, left=True, cov_error=0.5))
    assert [c["status"] for c in bad] == ["ok", "warning", "warning", "warning"]
    assert bad[3]["text"].startswith("the end misses the target: covariance error 0.5 (threshold 0.3; a fresh "
                                     "target sample scores 0.05).") and "more forward.particles (now 8000)" in bad[3]["text"]
    assert bad[1]["text"].startswith("the control effort jumps at t = 1.9 (the step to 2)")
    assert "\n" not in bad[1]["text"]
    assert "at t = 1, 40% of the rollout particles" in bad[2]["text"]
    assert {c["status"] for c in rollout_checks({})} == {"unknown"}  # an artifact of an earlier version
    nothing = rollout_checks({**_rollout_diagnostics(), "forward_cloud": {"left": None, "reason": "no forward stage"}})
    assert nothing[2] == {"name": "Forward cloud", "status": "unknown", "text": "Not measured: no forward stage."}


def test_the_page_shows_the_rollout_checks_and_the_effort(problem, tmp_path):
    inputs = _inputs(problem)
    diag = _rollout_diagnostics(left=True)
    diag["effort_steps"].update({"t": [0.0, 1.0, 1.9], "mean_u": [1.0, 1.2, 40.0], "max_u": [2.0, 2.5, 4800.0],
                                 "jump": {"step": 19, "t": 1.9, "t_end": 2.0, "max_u": 4800.0, "ratio": 41.0,
                                          "count": 1}})
    inputs.rollout.meta.update(diag)
    build_report(problem, inputs, tmp_path, fmt="md")
    md = (tmp_path / "report.md").read_text()
    assert "## Rollout checks" in md and "- Forward cloud: **warning**: at t = 1, 40% of the rollout" in md
    assert "- Control effort: **warning**: the control effort jumps at t = 1.9" in md
    assert (tmp_path / "effort.png").is_file() and "effort.png" in md
    from diffplan.stages.report.figures import figure_effort

    assert figure_effort(None, tmp_path / "none.png") is None  # an artifact of an earlier version
