"""`start:` (docs/theory.md#start-distributions): validated like the target, refused where the
first leg cannot be built (a drift, no noise density), and run as two legs whose marginals are
the forward marginals of p_start, then those of the target reversed.

The law of the flow is checked in closed form: a fully actuated plane with Gaussian noise
N(0, I) has the system forward process dX = -X ds + sqrt(2) dW, whose marginals from
N(m, a I) are N(m e^-s, (1 + (a - 1) e^-2s) I). With those exact scores the first leg must carry
p_start through exactly these marginals, and the second leg must end on the target.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diffplan.errors import NumericalError, ProblemError
from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem_text
from diffplan.stages.rollout.stage import StartLeg, load_rollout, run_rollout
from diffplan.stages.train.controller import Controller, DesignRange

pytestmark = pytest.mark.usefixtures("one_thread")

PLANE = """
states: [x, y]
controls: [u1, u2]
dynamics:
  inputs: {{u1: [1, 0], u2: [0, 1]}}
domain: {{unbounded: true}}
target: {{gaussian: {{mean: [1.5, 0], cov: 0.25}}}}
start: {start}
noise: {{gaussian: {{mean: [0, 0], cov: 1}}}}
horizon: 4.0
dt: 0.02
train: {{algorithm: score}}
rollout: {{particles: 4000, snapshots: 41, target_samples: 2000}}
"""
START = "{gaussian: {mean: [-2, 1], cov: 0.09}, horizon: 6.0}"


def _marginal(mean0, var0, s):
    """The forward marginal N(mu, v I) at forward time s from N(mean0, var0 I)."""
    return np.asarray(mean0) * math.exp(-s), 1.0 + (var0 - 1.0) * math.exp(-2.0 * s)


class _ExactLaw(Controller):
    """pi(t, x) = grad log p^f_{T-t}(x) - grad log p_n(x) for the plane's Gaussian marginals."""

    def __init__(self, problem, system, mean0, var0):
        self.design, self.horizon, self.mean0, self.var0 = DesignRange(problem, system), problem.horizon, mean0, var0

    def evaluate(self, t, x):
        mu, v = _marginal(self.mean0, self.var0, self.horizon - t)
        return -(x - torch.as_tensor(mu, dtype=x.dtype)) / v + x


def _plane(start=START, **fmt):
    return load_problem_text(PLANE.format(start=start, **fmt))


def test_the_first_leg_follows_the_forward_marginals_of_p_start_and_the_second_ends_on_the_target(tmp_path):
    p = _plane()
    system = compile_system(p)
    first = _ExactLaw(p.start_problem, system, (-2.0, 1.0), 0.09)
    second = _ExactLaw(p, system, (1.5, 0.0), 0.25)
    meta = run_rollout(p, system, second, None, tmp_path, start_leg=StartLeg(p.start_problem, first, None))
    data = load_rollout(tmp_path, meta)
    eps = p.start_problem.rollout.eps  # auto: where the forward law has added 1% of p_start's variance
    assert eps == pytest.approx(0.01 * 0.09 / 2) and p.start_problem.rollout.grid == "dense_end"
    L1 = meta["split"]
    assert L1 == pytest.approx(6.0 - eps) and meta["start"] == "start"
    times, snaps = data.snapshot_times, data.snapshots.astype(np.float64)
    checked = 0
    for t, cloud in zip(times, snaps):
        if t <= L1:  # the first leg at t: the forward marginal of p_start at s = eps + t
            mu, v = _marginal((-2.0, 1.0), 0.09, eps + t)
        else:  # the second: the target's forward marginal at s = T - (t - L1)
            mu, v = _marginal((1.5, 0.0), 0.25, 4.0 - (t - L1))
        assert np.abs(cloud.mean(0) - mu).max() < 0.05, t
        assert np.abs(cloud.var(0) / v - 1).max() < 0.08, t
        checked += 1
    assert checked == len(times) >= 40
    m = meta["metrics"]
    # the first leg ends at N((-2, 1) e^-6, 1 - 0.91 e^-12), at p_n = N(0, I) up to sampling; the end on the target
    assert m["first_leg_energy_ratio"] < 0.01
    assert m["energy_ratio"] < 0.005 and m["energy_ratio_noise"] < 0.02
    # a broken leg (the first leg not reversed: the start law run forwards from p_start) misses p_n
    class _Forwards(_ExactLaw):
        def unsaturated(self, t, x, reverse=False):
            return super().unsaturated(t, x, reverse=not reverse)
    (tmp_path / "bad").mkdir()
    bad = run_rollout(p, system, second, None, tmp_path / "bad",
                      start_leg=StartLeg(p.start_problem, _Forwards(p.start_problem, system, (-2.0, 1.0), 0.09), None))
    assert bad["metrics"]["first_leg_energy_ratio"] > 0.2


@pytest.mark.parametrize("text, message", [
    ("{gaussian: {mean: [9, 0], cov: 0.1}}", None),  # unbounded: any mean is inside
    ("{gaussian: {mean: [0, 0], cov: [[1, 2], [2, 1]]}}", "positive semi-definite"),
    ("{horizon: 2}", "expected exactly one of"),
    ("{gaussian: {mean: [0, 0], cov: 0.1}, horizon: -1}", "start.horizon"),
    ("{gaussian: {mean: [0, 0], cov: 0.1}, smoothing: 0}", "start.smoothing"),
    ("{gaussian: {mean: [0, 0], cov: 0.1}, speed: 2}", "speed"),
    ("[1, 2]", "expected a mapping"),
])
def test_start_is_validated_like_the_target_with_located_errors(text, message):
    if message is None:
        assert _plane(text).start.horizon == 4.0  # the problem's horizon by default
        return
    with pytest.raises(ProblemError) as err:
        _plane(text)
    assert message in str(err.value) and "start" in str(err.value)
    assert ":" in str(err.value).split("start")[0] or err.value.location is not None


def test_start_is_refused_with_a_drift_or_without_a_noise_density():
    drift = PLANE.replace("inputs: {{u1: [1, 0], u2: [0, 1]}}",
                          "drift: [y, 0]\n  inputs: {{u1: [1, 0], u2: [0, 1]}}")
    with pytest.raises(ProblemError, match="driftless"):
        load_problem_text(drift.format(start=START))
    with pytest.raises(ProblemError, match="noise law p_n"):
        load_problem_text(PLANE.format(start=START).replace("noise: {gaussian: {mean: [0, 0], cov: 1}}",
                                                            "noise: forward"))
    lti = PLANE.format(start=START).replace("train: {algorithm: score}", "train: {algorithm: gramian}")
    with pytest.raises(ProblemError, match="closed form"):
        load_problem_text(lti)


def test_a_dirac_or_sample_start_is_smoothed_and_keys_move_only_with_a_start(tmp_path):
    p = _plane("{mixture: [{weight: 1, mean: [-2, 1], cov: 0}], smoothing: 0.1}")
    assert np.allclose(p.start.law.covs[0], 0.01 * np.eye(2))
    assert p.start_problem.target.smoothness(p.domain)[0]
    csv = tmp_path / "robots.csv"
    csv.write_text("x,y\n-2,1\n-2.5,1.2\n")
    p = load_problem_text(PLANE.format(start="{samples: robots.csv}"), base_dir=tmp_path)
    assert p.start.law.samples.shape == (2, 2) and p.start.law.jitter == 0.05
    draws = p.start.law.law(None).sample(500, torch.Generator().manual_seed(0))
    assert 0.03 < float((draws[:, 1] - 1.1).std()) < 0.15  # rows plus N(0, 0.05^2): not the rows themselves
    csv.write_text("x,y\n-2,one\n")
    with pytest.raises(ProblemError, match="row 1 is not numbers"):
        load_problem_text(PLANE.format(start="{samples: robots.csv}"), base_dir=tmp_path)

    from diffplan.pipeline.runner import Pipeline
    plain = load_problem_text(PLANE.format(start=START).replace(f"start: {START}\n", ""))
    with_start = _plane()
    a, b = Pipeline(plain), Pipeline(with_start)
    assert a.stages() == ["check", "forward", "train", "rollout", "robustness", "report"]
    assert b.stages()[3:5] == ["start_forward", "start_train"]
    for stage in ("forward", "train"):  # the target's own stages are shared
        assert a.key(stage) == b.key(stage)
    assert a.key("rollout") != b.key("rollout")
    assert b.key("start_forward") != b.key("forward")
    assert b.needed("rollout") == ["forward", "train", "start_forward", "start_train", "rollout"]


def test_a_start_runs_end_to_end_and_the_report_shows_both_legs(tmp_path):
    """integrator2d (a kde law: nothing to fit) from a blob in its corner: the first leg ends near p_n,
    the report has the First leg row and the animation, status lists the first leg's stages; a
    first leg far too short to mix ends away from p_n, and the report says so."""
    from conftest import TEST_PROBLEMS

    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    (tmp_path / "p.yaml").write_text((TEST_PROBLEMS / "integrator2d.yaml").read_text()
                                     + "start: {gaussian: {mean: [-0.6, -0.6], cov: 0.01}}\n")
    sets = ["forward.particles=1000", "rollout.frames=8"]
    pipe = Pipeline(load_problem(tmp_path / "p.yaml", sets), cache=Cache(tmp_path / "c"))
    html = pipe.report().read_text()
    m = pipe.rollout()
    # measured 0.094 and 0.32 (from p_n, the same law reaches 0.26 at 200 particles: a tiny problem)
    assert m["first_leg_energy_ratio"] < 0.2 and m["energy_ratio_noise"] < 0.6
    assert "First leg" in html and "swarm.gif" in html and "p<sub>start</sub>" in html
    assert [r["stage"] for r in pipe.status()][3:5] == ["start_forward", "start_train"]
    assert pipe.problem.start_problem.rollout.eps > 0 and pipe.problem.start_problem.rollout.grid == "dense_end"
    short = Pipeline(load_problem(tmp_path / "p.yaml", [*sets, "start.horizon=0.05"]), cache=Cache(tmp_path / "c"))
    assert short.rollout()["first_leg_energy_ratio"] > 0.3  # measured 0.62
    from diffplan.stages.report.content import _first_leg_check

    row = _first_leg_check(short.get("rollout").meta, lambda w: w)
    assert row["status"] == "warning" and "start.horizon" in row["text"]
    # the first leg's cloud check compares with the start's forward law, and its warning says so
    from diffplan.stages.rollout.diagnose import forward_cloud_warning

    first, second = short.get("rollout").meta["start_cloud"], short.get("rollout").meta["forward_cloud"]
    assert first["snapshot"] == "the start's forward snapshot at s" and "snapshot" not in second
    assert "where the start's forward snapshot at s = " in forward_cloud_warning({**first, "left": True})
    assert "where the forward snapshot at T - t = " in forward_cloud_warning({**second, "left": True})


def test_an_effort_jump_in_the_first_leg_names_the_first_legs_settings(tmp_path, capsys):
    """A law that spikes at law time 3 of the first leg (rollout t = L1 - 3): the jump is found
    there, and the advice is the first leg's (start.smoothing, rollout.steps), not the target's
    rollout.eps and grid."""
    p = load_problem_text(PLANE.format(start=START), overrides=["rollout.particles=400", "rollout.target_samples=400"])
    system = compile_system(p)

    class _Spike(_ExactLaw):
        def evaluate(self, t, x):
            return super().evaluate(t, x) * (400.0 if 3.0 <= t < 3.1 else 1.0)

    first = _Spike(p.start_problem, system, (-2.0, 1.0), 0.09)
    second = _ExactLaw(p, system, (1.5, 0.0), 0.25)
    meta = run_rollout(p, system, second, None, tmp_path, start_leg=StartLeg(p.start_problem, first, None))
    jump = meta["effort_steps"]["jump"]
    assert jump is not None and meta["split"] - 3.2 < jump["t"] < meta["split"] - 3.0
    err = capsys.readouterr().err
    assert "the control effort jumps" in err
    assert "try a larger start.smoothing (now 0.05)" in err and "more rollout.steps (the first leg now takes" in err
    assert "rollout.eps" not in err.split("the control effort jumps")[1].split("\n\n")[0]


def test_the_first_leg_row_says_how_many_it_put_back_from_an_obstacle():
    from diffplan.stages.report.content import _first_leg_check

    meta = {"split": 12.0, "metrics": {"first_leg_energy_ratio": 0.03, "obstacle_crossed_fraction": 0.05,
                                       "obstacle_crossed_fraction_first_leg": 0.04}}
    row = _first_leg_check(meta, lambda w: w)
    assert row["status"] == "ok" and "4.0% of the particles were put back from an obstacle on this leg (5.0% in all)" \
        in row["text"]
    meta["metrics"]["obstacle_crossed_fraction"] = 0.0  # none put back: nothing to say
    assert "put back" not in _first_leg_check(meta, lambda w: w)["text"]


class _WildTails(_ExactLaw):
    """The exact law inside 3.5 standard deviations of the marginal, 30 times it outside: a fit
    that is poor where few forward particles are."""

    def evaluate(self, t, x):
        u = super().evaluate(t, x)
        mu, v = _marginal(self.mean0, self.var0, self.horizon - t)
        r = (x - torch.as_tensor(mu, dtype=x.dtype)).norm(dim=1) / math.sqrt(v)
        return torch.where((r > 3.5).unsqueeze(1), 30.0 * u, u)


def _exact_snapshots(mean0, var0, taus, n=2000, seed=0):  # ENVELOPE_PARTICLES: all of them
    gen = np.random.default_rng(seed)
    out = []
    for s in taus:
        mu, v = _marginal(mean0, var0, s)
        out.append(mu + math.sqrt(v) * gen.standard_normal((n, 2)))
    return out


def test_the_input_envelope_holds_a_first_leg_whose_fit_is_wild_in_the_tails(tmp_path):
    """`InputEnvelope` (docs/theory.md#start-distributions): its caps are twice the largest 99th
    percentile of |u| on the snapshots next to each table time, the larger of two neighbours'
    in between; a law 30 times too fast beyond 3.5 sigma of the exact marginals diverges without
    it, and with it the first leg stays near q_t (the tails somewhat wide: they still go at twice
    the cloud's pace)."""
    from diffplan.stages.train.controller import ENVELOPE_FACTOR, InputEnvelope

    p = _plane()
    system = compile_system(p)
    sp = p.start_problem
    taus = np.linspace(0.0, sp.horizon, 25)
    snaps = _exact_snapshots((-2.0, 1.0), 0.09, taus)
    exact = _ExactLaw(sp, system, (-2.0, 1.0), 0.09)
    env = InputEnvelope.fit(exact, sp.horizon, taus, snaps)
    assert len(env.taus) == 3 * 24 + 1  # ENVELOPE_SUBSTEPS per interval, and the last snapshot

    def q99(tau, k):  # the law at tau = T - t, t within the law's design (t_end = T - eps)
        u = exact.evaluate(min(sp.horizon - tau, exact.design.law_end), torch.as_tensor(snaps[k]))
        return float(torch.quantile(u.norm(dim=1), 0.99))

    for k in (0, 6, 24):  # at a snapshot: 2 x the largest 99th percentile of |u| on it and its neighbours
        j = int(np.argmin(np.abs(env.taus - taus[k])))
        near = [i for i in (k - 1, k, k + 1) if 0 <= i < 25]
        assert env.caps[j] == pytest.approx(ENVELOPE_FACTOR * max(q99(taus[k], i) for i in near), rel=1e-9)
    inner = taus[3] + (taus[4] - taus[3]) / 3  # within an interval: the law at its time on both clouds
    j = int(np.argmin(np.abs(env.taus - inner)))
    assert env.caps[j] == pytest.approx(ENVELOPE_FACTOR * max(q99(inner, 3), q99(inner, 4)), rel=1e-9)
    mid = sp.horizon - 0.5 * (env.taus[j] + env.taus[j + 1])
    assert env.cap(mid) == pytest.approx(max(env.caps[j], env.caps[j + 1]))
    u = torch.tensor([[3.0, 4.0], [0.0, 1e3]], dtype=torch.float64)
    held = env(mid, u)
    assert torch.equal(held[0], u[0]) or env.cap(mid) < 5.0
    assert float(held[1].norm()) == pytest.approx(env.cap(mid)) and held[1, 0] == 0 and held[1, 1] > 0

    second = _ExactLaw(p, system, (1.5, 0.0), 0.25)
    wild = _WildTails(sp, system, (-2.0, 1.0), 0.09)
    (tmp_path / "without").mkdir()
    with pytest.raises(NumericalError, match="diverged"):  # without it the tails are thrown out
        run_rollout(p, system, second, None, tmp_path / "without", start_leg=StartLeg(sp, wild, None))
    wild.envelope = env
    meta = run_rollout(p, system, second, None, tmp_path, start_leg=StartLeg(sp, wild, None))
    data = load_rollout(tmp_path, meta)
    eps, worst = sp.rollout.eps, [0.0, 0.0]
    for t, cloud in zip(data.snapshot_times, data.snapshots.astype(np.float64)):
        if t <= meta["split"]:  # the first leg against q_t
            mu, v = _marginal((-2.0, 1.0), 0.09, eps + t)
            worst = [max(worst[0], float(np.abs(cloud.mean(0) - mu).max())),
                     max(worst[1], float(np.abs(cloud.var(0) / v - 1).max()))]
    # measured: mean error 0.018, variance error 0.17, first leg energy ratio 0.00032
    assert worst[0] < 0.035 and worst[1] < 0.25
    assert meta["metrics"]["first_leg_energy_ratio"] < 0.001


def test_the_exported_envelope_caps_each_row_as_the_in_process_one_does():
    """`EnvelopedLaw` (the exported first leg) against `InputEnvelope`, row by row, at times
    inside the table's intervals, on its times exactly and beyond both ends."""
    from torch import nn

    from diffplan.stages.export.law import EnvelopedLaw
    from diffplan.stages.train.controller import InputEnvelope

    env = InputEnvelope([0.0, 0.5, 1.0, 2.0], [8.0, 3.0, 5.0, 1.0], horizon=2.0)

    class _Big(nn.Module):
        def forward(self, t, x):
            return x * 10.0

    law = EnvelopedLaw(_Big(), env)
    gen = torch.Generator().manual_seed(0)
    t = torch.cat([torch.rand(200, generator=gen, dtype=torch.float64) * 2.4 - 0.2,
                   torch.tensor([0.0, 1.0, 1.5, 2.0], dtype=torch.float64)])
    x = torch.randn(len(t), 3, generator=gen, dtype=torch.float64)
    got = law(t, x)
    want = torch.stack([env(float(ti), xi.unsqueeze(0) * 10.0)[0] for ti, xi in zip(t, x)])
    assert torch.allclose(got, want, rtol=1e-12, atol=1e-12)
    assert float(got.norm(dim=1).max()) <= 8.0 + 1e-12 and (got.norm(dim=1) < 10 * x.norm(dim=1) - 1e-9).any()


def test_the_first_leg_runs_without_the_handover_and_status_says_why():
    from diffplan.pipeline.runner import Pipeline

    p = load_problem_text(PLANE.format(start=START).replace("target_samples: 2000}",
                                                            "target_samples: 2000, handover: 0.1}"))
    assert p.rollout.handover == 0.1 and p.start_problem.rollout.handover == 0.0
    rows = {r["option"]: r for row in Pipeline(p).status() if row["stage"] == "rollout" for r in row["auto"]}
    assert rows["first leg: rollout.handover"]["value"] == 0.0
    assert "tails" in rows["first leg: rollout.handover"]["reason"]
    assert rows["first leg: rollout.eps"]["value"] == pytest.approx(0.01 * 0.09 / 2)
    plain = load_problem_text(PLANE.format(start=START))  # no obstacles: auto's handover is off on both legs
    assert {k: why for k, _, why in plain.start_problem.resolved}["rollout.handover"] == "no obstacles"
    assert plain.rollout.handover == 0.0
