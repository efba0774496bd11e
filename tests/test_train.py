"""Stage `train`: the four algorithms, the loop's checkpoints, and closed-loop end-to-end runs.

The problems are built directly from the model (no YAML) and the forward
particles are simulated here with a few lines of Euler-Maruyama, so these
tests pin down the train package alone.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import sympy
import torch

from diffplan.errors import StageError
from diffplan.numerics.distributions.kinds import ForwardNoise, GaussianTarget, UniformNoise
from diffplan.numerics.lti import LTIForwardLaw
from diffplan.numerics.system import compile_system
from diffplan.problem.model import Domain, Dynamics, Problem
from diffplan.problem.options import CheckOptions, ForwardOptions, ReportOptions, RolloutOptions, TrainOptions
from diffplan.stages.train import (
    ALGORITHMS,
    algorithm_of,
    energy_distance,
    kl_setup,
    load_controller,
    resolve_algorithm,
    run_train,
)
from diffplan.stages.train import loop as loop_mod

TARGET_VAR = 0.1


pytestmark = pytest.mark.usefixtures("one_thread")  # deterministic floats, fast small tensors


def _problem(*, algorithm="score", lti=False, bounded=True, horizon=2.0, noise=None, **train) -> Problem:
    one, zero = sympy.Integer(1), sympy.Integer(0)
    dyn = Dynamics(drift=(zero, zero), inputs=((one, zero), (zero, one)),
                   A=((0.0, 0.0), (0.0, 0.0)) if lti else None, B=((1.0, 0.0), (0.0, 1.0)) if lti else None)
    dom = Domain(bounded=True, lower=(-2.0, -2.0), upper=(2.0, 2.0)) if bounded else Domain(bounded=False)
    return Problem(
        name="integrator2d", description="", source=None, states=("x", "y"), controls=("u", "v"),
        parameters=(), dynamics=dyn, domain=dom, obstacles=(),
        target=GaussianTarget(mean=(0.0, 0.0), cov=((TARGET_VAR, 0.0), (0.0, TARGET_VAR))),
        noise=noise if noise is not None else (UniformNoise() if bounded else ForwardNoise()),
        # the defaults before `auto` decided them for score laws (the walls too): these tests were calibrated on them
        horizon=horizon, dt=0.05, forward=ForwardOptions(substeps=1, spacing="uniform"), rollout=RolloutOptions(),
        report=ReportOptions(), check=CheckOptions(),
        train=TrainOptions(algorithm=algorithm,
                           **{"extra_queries": 0, "walls": "none", "bandwidth_scale": 1.0, **train}))


@dataclass
class FakeForward:
    times: np.ndarray
    particles: np.ndarray
    process: str = "system"
    meta: dict = field(default_factory=dict)
    law: LTIForwardLaw | None = None

    def lti_law(self):
        return self.law


def _fold(x: torch.Tensor, lo=-2.0, hi=2.0) -> torch.Tensor:
    w = hi - lo
    return lo + w - torch.abs(w - torch.remainder(x - lo, 2 * w))


def _forward(n=1000, snapshots=21, horizon=2.0, seed=0) -> FakeForward:
    """dX = sqrt(2) dW reflected in the box, from N(0, 0.1 I): the 2-D integrator's forward SDE."""
    g = torch.Generator().manual_seed(seed)
    x = math.sqrt(TARGET_VAR) * torch.randn(n, 2, generator=g, dtype=torch.float64)
    times = np.linspace(0.0, horizon, snapshots)
    sub = 10
    dt = horizon / (snapshots - 1) / sub
    snaps = [x.clone()]
    for _ in range(snapshots - 1):
        for _ in range(sub):
            x = _fold(x + math.sqrt(2 * dt) * torch.randn(n, 2, generator=g, dtype=torch.float64))
        snaps.append(x.clone())
    return FakeForward(times, torch.stack(snaps).numpy().astype(np.float32))


def _rollout(controller, system, x0: torch.Tensor, horizon=2.0, steps=80, bounded=True) -> torch.Tensor:
    """Explicit Euler of xdot = G(x) pi(t, x), reflected: enough to compare against no control."""
    x, dt = x0.clone(), horizon / steps
    for k in range(steps):
        u = controller(k * dt, x) if controller is not None else torch.zeros(x.shape[0], system.m, dtype=x.dtype)
        x = x + dt * system.velocity(x, u.to(x.dtype))
        if bounded:
            x = _fold(x)
    return x


def _distance_to_target(x: torch.Tensor, seed=5) -> float:
    y = math.sqrt(TARGET_VAR) * torch.randn(2000, 2, generator=torch.Generator().manual_seed(seed),
                                            dtype=torch.float64)
    return float(energy_distance(x[None].double(), y[None])[0])


def _uniform_start(n=1000, seed=3) -> torch.Tensor:
    return 4 * torch.rand(n, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) - 2


@pytest.fixture(scope="module")
def forward():
    return _forward()


def test_resolve_algorithm_and_registry():
    assert set(ALGORITHMS) == {"score", "kl", "gramian", "kde"}
    assert algorithm_of(_problem(algorithm="auto")).name == "score"
    assert algorithm_of(_problem(algorithm="auto", lti=True, bounded=False)).name == "gramian"
    # on a box the reflected forward law is not the closed form: auto falls back to score
    assert algorithm_of(_problem(algorithm="auto", lti=True)).name == "score"
    assert algorithm_of(_problem(algorithm="kl", lti=True)).name == "kl"
    assert resolve_algorithm("auto", True) == "gramian" and resolve_algorithm("kde", True) == "kde"


def test_kl_setup_compares_reverse_times_with_the_forward_snapshots(forward):
    s = kl_setup(_problem(algorithm="kl", loss_snapshots=5), forward.times)
    assert s.steps == 40 and s.loss_steps[-1] == 40 and s.loss_snap[-1] == 0
    for j, k in zip(s.loss_steps, s.loss_snap):  # controlled time j dt against forward time T - j dt
        assert forward.times[k] == pytest.approx(2.0 - j * s.dt)
    assert float(s.weights.sum()) == pytest.approx(1.0) and float(s.weights[-1]) == pytest.approx(10 / 14)


def test_kl_loss_snapshots_are_evenly_spaced_in_time_on_a_dense_start_grid():
    """Every n-th snapshot of a grid refined towards tau = 0 would all sit at the end of the
    rollout; Algorithm 1 takes the snapshots nearest to evenly spaced times instead (on a
    uniform grid the two agree: test_kl_setup_compares_reverse_times_with_the_forward_snapshots)."""
    from diffplan.solvers.grids import dense_start_levels
    from diffplan.stages.forward.stage import _distinct

    times = _distinct(dense_start_levels(40, 21)) * 0.05  # 21 snapshots on the 40 steps of [0, 2]
    assert np.sum(times < 0.5) == 9  # crowded at the start (uniform: 5)
    p = replace(_problem(algorithm="kl", loss_snapshots=5), forward=ForwardOptions(spacing="dense_start"))
    s = kl_setup(p, times)
    taus = sorted(float(times[k]) for k in s.loss_snap)
    assert taus[0] == 0.0 and len(taus) == 5
    assert np.allclose(taus[1:], [0.4, 0.8, 1.2, 1.6], atol=0.1), taus
    for j, k in zip(s.loss_steps, s.loss_snap):
        assert times[k] == pytest.approx(2.0 - j * s.dt)


def test_score_network_fits_its_kde_targets(forward, tmp_path):
    p = _problem(epochs=400, hidden=(64, 64), batch_size=1024, lr=3e-3)
    sysm = compile_system(p)
    meta = run_train(p, sysm, forward, tmp_path)
    json.dumps(meta)  # JSON-able
    assert meta["algorithm"] == "score" and meta["complete"] is True
    targets = np.load(tmp_path / "targets.npy", allow_pickle=False)
    assert targets.shape == (21, 1000, 2)
    rel = meta["validation"]["relative_error"]
    # the KDE targets are noisy (leave-one-out, 1000 particles): the smooth fit must beat
    # predicting zero (relative error 1) by a wide margin on held-out points
    assert rel < 0.5, rel
    h = meta["history"]
    assert h[0]["epoch"] == 0 and h[-1]["epoch"] == 400 and h[-1]["val"] < 0.5 * h[0]["val"]
    # the loaded controller reproduces the network's fitted score (t = T - tau) minus grad_c log p_n = 0
    ctrl = load_controller(tmp_path, meta, p, sysm, forward)
    x = torch.as_tensor(forward.particles[5, :200], dtype=torch.float64)
    u = ctrl(p.horizon - forward.times[5], x)
    assert u.shape == (200, 2) and u.dtype == torch.float64
    err = float((u - torch.as_tensor(targets[5, :200])).norm() / torch.as_tensor(targets[5, :200]).norm())
    assert err < 0.6, err


def test_kl_loss_decreases(forward, tmp_path):
    for loss in ("kl", "energy"):
        p = _problem(algorithm="kl", loss=loss, epochs=40, hidden=(32, 32), particles=200, lr=5e-3,
                     loss_snapshots=4)
        meta = run_train(p, compile_system(p), forward, tmp_path / loss)
        h = meta["history"]
        assert h[-1]["val"] < 0.6 * h[0]["val"], (loss, h[0], h[-1])
        assert meta["validation"]["ratio"] < 0.6


def test_gramian_controller_is_the_closed_form_score(tmp_path):
    # 2-D: A = diag(a), B = diag(b), target N(m0, s0 I): p^f_t = N(e^{-a t} m0, e^{-2at} s0 + b^2 (1 - e^{-2at}) / a)
    a, b, m0, s0, T = np.array([0.5, -0.3]), np.array([1.0, 2.0]), np.array([1.0, -2.0]), 0.2, 1.5
    one, zero = sympy.Integer(1), sympy.Integer(0)
    p = replace(_problem(algorithm="gramian", bounded=False, horizon=T),
                dynamics=Dynamics(drift=(zero, zero), inputs=((one, zero), (zero, one)),
                                  A=tuple(tuple(r) for r in np.diag(a).tolist()),
                                  B=tuple(tuple(r) for r in np.diag(b).tolist())))
    law = LTIForwardLaw(np.diag(a), np.diag(b), [1.0], [m0], [s0 * np.eye(2)])
    fwd = FakeForward(np.array([0.0, T]), np.zeros((2, 10, 2), np.float32), process="lti", law=law)
    meta = run_train(p, compile_system(p), fwd, tmp_path)
    ctrl = load_controller(tmp_path, meta, p, compile_system(p), fwd)
    x = torch.randn(50, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for t in (0.0, 0.7, 1.4):
        tau = T - t
        mean = np.exp(-a * tau) * m0
        var = np.exp(-2 * a * tau) * s0 + b ** 2 * (1 - np.exp(-2 * a * tau)) / a
        hand = b * (-(x.numpy() - mean) / var)  # B^T grad log p^f_tau
        assert np.allclose(ctrl(t, x).numpy(), hand, atol=1e-10)


@pytest.mark.parametrize("algorithm", ["score", "kl", "kde"])
def test_controller_beats_no_control_on_the_2d_integrator(forward, tmp_path, algorithm):
    settings = {"score": dict(epochs=400, hidden=(64, 64), batch_size=1024, lr=3e-3),
                "kl": dict(epochs=60, hidden=(32, 32), particles=300, lr=5e-3, loss="energy"),
                "kde": dict()}[algorithm]
    p = _problem(algorithm=algorithm, **settings)
    sysm = compile_system(p)
    meta = run_train(p, sysm, forward, tmp_path)
    ctrl = load_controller(tmp_path, meta, p, sysm, forward)
    x0 = _uniform_start()
    free = _distance_to_target(_rollout(None, sysm, x0))
    ctl = _distance_to_target(_rollout(ctrl, sysm, x0))
    assert ctl < 0.25 * free, (algorithm, ctl, free)


def test_handover_blends_into_the_kde_field_where_the_forward_density_is_low(forward, tmp_path):
    """rollout.handover: w = clamp(log C + log p_n - log phat, 0, 1), log phat the KDE log density
    of the forward snapshots, linear in T - t between two of them; the law is the network where
    w = 0, the KDE field where w = 1, and (1 - w) net + w kde between, with w computed here from
    the KDE itself."""
    from diffplan.numerics.kde import GaussianKDE
    from diffplan.stages.train.kde_control import KDEController

    p = _problem(epochs=30, hidden=(16,), batch_size=256)
    sysm = compile_system(p)
    meta = run_train(p, sysm, forward, tmp_path)
    plain = load_controller(tmp_path, meta, p, sysm, forward)
    C, scale = 0.3, 0.5
    q = replace(p, rollout=RolloutOptions(handover=C, handover_bandwidth_scale=scale))
    ctrl = load_controller(tmp_path, meta, q, sysm, forward)
    kde_law = KDEController(sysm, forward.times, forward.particles, p.horizon, bandwidth="scott",
                            periodic=(), memory_mb=64, bandwidth_scale=scale)
    t = p.horizon - 0.12  # tau = 0.12: 0.8 of snapshot 1 (tau = 0.1) and 0.2 of snapshot 2 (0.2)
    kdes = [GaussianKDE(torch.as_tensor(forward.particles[k], dtype=torch.float64), bandwidth="scott", scale=scale)
            for k in (1, 2)]
    x = torch.tensor([[0.0, 0.0], [0.05, -0.1], [1.9, 1.9], [-1.9, 0.3]]
                     + [[0.01 * k, 0.01 * k] for k in range(60, 120)], dtype=torch.float64)
    log_phat = 0.8 * kdes[0].log_prob(x) + 0.2 * kdes[1].log_prob(x)
    w = (math.log(C / 16.0) - log_phat).clamp(0, 1)  # p_n = 1 / 16 on the box
    assert w[0] == 0 and w[1] == 0 and w[2] == 1 and w[3] == 1, w  # the bulk and two far corners
    assert ((w > 0.05) & (w < 0.95)).any(), w  # the test covers the blend too
    # the KDE field (G = I here), from the same float64 KDEs, with the score's (1 + h^2)
    field = sum(c * k.score(x) * (1 + k.h ** 2) for c, k in zip((0.8, 0.2), kdes))
    assert (kde_law(t, x) - field).abs().max() < 1e-5 * field.abs().max()  # the float32 `kde` law, to its precision
    want = (1 - w[:, None]) * plain(t, x) + w[:, None] * field
    got = ctrl(t, x)
    assert torch.allclose(got, want, rtol=1e-9, atol=1e-12), (got - want).abs().max()
    assert torch.equal(got[:2], plain(t, x)[:2])  # untouched where the forward density is high
    assert not torch.allclose(got[2:4], plain(t, x)[2:4], rtol=0.1)  # the two fields differ there
    assert ctrl.share == pytest.approx(float(w.mean()), rel=1e-6)
    # w is the float64 one at every row, the float32 screen's included: a fresh draw of 4000
    # states, a third of them blended, gives it exactly, and each row alone gives its batch value
    y = torch.as_tensor(np.random.default_rng(3).uniform(-2, 2, (4000, 2)))
    ly = 0.8 * kdes[0].log_prob(y) + 0.2 * kdes[1].log_prob(y)
    wy = (math.log(C / 16.0) - ly).clamp(0, 1)
    assert 0.2 < float((wy > 0).double().mean()) < 0.8 and ((wy > 0) & (wy < 0.05)).sum() > 10
    assert torch.allclose(ctrl.weight(t, y), wy, rtol=0, atol=1e-12)
    band = [int(i) for i in torch.nonzero((wy > 0) & (wy < 1))[:20, 0]]
    assert torch.allclose(torch.cat([ctrl.weight(t, y[i:i + 1]) for i in band]), wy[band], rtol=0, atol=1e-12)
    uy, kde_only = ctrl(t, y), [int(i) for i in torch.nonzero(wy == 1)[:20, 0]]  # u is the float64 field there
    one = torch.cat([ctrl(t, y[i:i + 1]) for i in kde_only])
    assert torch.allclose(one, uy[kde_only], rtol=0, atol=1e-12 * float(uy.abs().max()))
    # the kde law is the KDE field already: nothing to hand over to
    kq = replace(q, train=TrainOptions(algorithm="kde"))
    kmeta = run_train(kq, sysm, forward, tmp_path / "kde")
    assert not hasattr(load_controller(tmp_path / "kde", kmeta, kq, sysm, forward), "share")


def test_the_handover_field_is_renormalised_at_the_walls_as_train_walls_says(forward):
    """With train.walls: renormalize the handover's KDE field (and its density, the blend's
    weight) is divided by the kernel mass inside the box and outside the obstacles, like the score
    targets; with none it is the plain KDE. Near a wall the two differ, in the middle they agree."""
    from diffplan.stages.train.stage import _handover

    sysm = compile_system(_problem())
    fields = {}
    for walls in ("none", "renormalize"):
        q = replace(_problem(walls=walls), rollout=RolloutOptions(handover=0.1))
        fields[walls] = _handover(SimpleNamespace(algorithm="score"), q, sysm, forward, "cpu").kde
    assert fields["none"].walls is None and fields["renormalize"].walls[:2] == ((-2.0, -2.0), (2.0, 2.0))
    x = torch.tensor([[-1.98, 0.0], [0.0, 0.0]], dtype=torch.float64)
    (u0, lp0), (u1, lp1) = (fields[w].precise(0.5, x) for w in ("none", "renormalize"))
    assert float(lp1[0] - lp0[0]) > 0.3 and float((u1[0] - u0[0]).abs().max()) > 0.1  # at the wall
    assert float((lp1[1] - lp0[1]).abs()) < 1e-6 and float((u1[1] - u0[1]).abs().max()) < 1e-6  # in the middle


def test_the_tiered_handover_screen_keeps_the_rows_of_the_one_pass_screen_with_fewer_kernels(forward, tmp_path):
    """The screen adds the kernels in tiers and drops a row once a partial sum (a lower bound on
    phat) clears it: every tier's bound is below the full log density, and the rows kept, hence
    w and the law, are the one-pass screen's."""
    from diffplan.stages.train.handover import tier_order

    assert [len(o) for o in tier_order(31)] == [31, 1] and tier_order(31)[1] == (31,)  # one tier: no KDE of one kernel
    order, ends = tier_order(100)
    assert sorted(order.tolist()) == list(range(100)) and ends == (7, 13, 25, 50, 100)
    assert order[:7].tolist() == list(range(0, 100, 16)) and order[50:].tolist() == list(range(1, 100, 2))

    p = _problem(epochs=10, hidden=(16,), batch_size=256)
    sysm = compile_system(p)
    meta = run_train(p, sysm, forward, tmp_path)
    q = replace(p, rollout=RolloutOptions(handover=0.3, handover_bandwidth_scale=0.5))
    ctrl = load_controller(tmp_path, meta, q, sysm, forward)
    y = torch.as_tensor(np.random.default_rng(4).uniform(-2, 2, (3000, 2)))
    full = ctrl.kde._kde(1).log_prob(y.float()).double()
    bound = torch.full_like(full, -math.inf)
    for kde, log_share in ctrl._tier_kdes(1):
        bound = torch.logaddexp(bound, kde.log_prob(y.float()).double() + log_share)
        assert bool((bound <= full + 1e-4).all())
    assert torch.allclose(bound, full, rtol=0, atol=1e-4)  # all five tiers: every kernel once
    for t in (q.horizon - 0.12, q.horizon - 0.1, 0.5):  # between two snapshots, on one, late
        bar = ctrl.noise.log_prob(y) + ctrl.log_level + 0.1
        ctrl.kernel_terms, ctrl.tiered = 0, False
        one_pass = ctrl._screen(t, y, bar)
        terms_one, w_one = ctrl.kernel_terms, ctrl.weight(t, y)
        ctrl.kernel_terms, ctrl.tiered = 0, True
        tiered = ctrl._screen(t, y, bar)
        terms = ctrl.kernel_terms
        assert torch.equal(tiered, one_pass) and 0 < len(tiered) < len(y), t
        assert torch.equal(ctrl.weight(t, y), w_one)
        assert terms < 0.8 * terms_one, (t, terms, terms_one)
    # a forward stage of 20 particles (tiers of one kernel would be no KDE) is screened in one tier
    few = _forward(n=20)
    small = load_controller(tmp_path, meta, q, sysm, few)
    assert len(small._tier_kdes(1)) == 1
    t = q.horizon - 0.12
    want = (small.noise.log_prob(y) + small.log_level - small.kde.precise(t, y)[1]).clamp(0, 1)
    assert torch.allclose(small.weight(t, y), want, rtol=0, atol=1e-12) and bool((want > 0).any())


def test_gramian_beats_no_control_on_the_unbounded_integrator(tmp_path):
    p = _problem(algorithm="auto", lti=True, bounded=False)
    law = LTIForwardLaw(np.zeros((2, 2)), np.eye(2), [1.0], [np.zeros(2)], [TARGET_VAR * np.eye(2)])
    fwd = FakeForward(np.array([0.0, 2.0]), np.zeros((2, 10, 2), np.float32), process="lti", law=law)
    sysm = compile_system(p)
    meta = run_train(p, sysm, fwd, tmp_path)
    assert meta["algorithm"] == "gramian"
    ctrl = load_controller(tmp_path, meta, p, sysm, fwd)
    x0 = law.sample(2.0, 1000, torch.Generator().manual_seed(1))
    free = _distance_to_target(_rollout(None, sysm, x0, bounded=False))
    ctl = _distance_to_target(_rollout(lambda t, x: ctrl(min(t, 1.99), x), sysm, x0, bounded=False))
    assert ctl < 0.1 * free, (ctl, free)


def test_interrupt_keeps_the_best_model_and_resume_continues(forward, tmp_path, monkeypatch):
    p = _problem(epochs=100, hidden=(16,), batch_size=256)
    sysm = compile_system(p)
    real = loop_mod._lr_at

    def interrupt_at_60(opts, epoch):
        if epoch == 60:
            raise KeyboardInterrupt
        return real(opts, epoch)

    monkeypatch.setattr(loop_mod, "_lr_at", interrupt_at_60)  # read by loop.fit
    meta = run_train(p, sysm, forward, tmp_path / "a")
    assert meta["complete"] is False and meta["epochs_run"] == 60
    load_controller(tmp_path / "a", meta, p, sysm, forward)  # the best model so far is usable
    state = torch.load(tmp_path / "a" / "weights.pt", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())

    monkeypatch.setattr(loop_mod, "_lr_at", real)
    meta2 = run_train(p, sysm, forward, tmp_path / "b", resume=tmp_path / "a")
    assert meta2["complete"] is True and meta2["epochs_run"] == 100
    epochs = [h["epoch"] for h in meta2["history"]]
    assert epochs == sorted(epochs) and epochs[0] == 0 and epochs[-1] == 100
    assert (tmp_path / "b" / "targets.npy").exists()


def _interrupt_at(monkeypatch, epoch: int, algorithm: str | None = None):
    real = loop_mod._lr_at

    def interrupt(opts, e):
        if e == epoch and (algorithm is None or opts.algorithm == algorithm):
            raise KeyboardInterrupt
        return real(opts, e)

    monkeypatch.setattr(loop_mod, "_lr_at", interrupt)
    return real


def _weights_and_history(out) -> tuple[dict, list]:
    state = torch.load(out / "weights.pt", weights_only=True)
    return state, json.loads((out / "train_state.json").read_text())["history"]


@pytest.mark.parametrize("algorithm,settings,stop", [
    # eval every 3 epochs: the interrupt at 61 falls between two evaluations
    ("score", dict(epochs=300, hidden=(16,), batch_size=256), 61),
    ("kl", dict(loss="energy", epochs=12, hidden=(16,), particles=100, loss_snapshots=4), 7),
])
def test_resume_continues_bit_for_bit(forward, tmp_path, monkeypatch, algorithm, settings, stop):
    """Interrupted at `stop` and resumed, a training ends with the weights and the history of one
    that ran straight through, bit for bit (one thread, pinned by the module fixture)."""
    assert torch.get_num_threads() == 1
    p = _problem(algorithm=algorithm, **settings)
    sysm = compile_system(p)
    straight = run_train(p, sysm, forward, tmp_path / "straight")
    real = _interrupt_at(monkeypatch, stop)
    cut = run_train(p, sysm, forward, tmp_path / "a")
    assert cut["complete"] is False and cut["epochs_run"] == stop
    steps = []

    def counting(opts, e):
        steps.append(e)
        return real(opts, e)

    monkeypatch.setattr(loop_mod, "_lr_at", counting)
    resumed = run_train(p, sysm, forward, tmp_path / "b", resume=tmp_path / "a")
    assert resumed["complete"] is True
    # it continued: only the epochs after the cut were run, none again from 0
    assert steps == list(range(stop, p.train.epochs))
    w1, h1 = _weights_and_history(tmp_path / "straight")
    w2, h2 = _weights_and_history(tmp_path / "b")
    assert h1 == h2  # every evaluation's train and validation loss, the one after the cut included
    assert w1.keys() == w2.keys() and all(torch.equal(w1[k], w2[k]) for k in w1)
    assert resumed["history"] == straight["history"]


def test_training_put_back_is_differentiable_and_lands_in_the_free_set():
    from diffplan.geometry.free_set import Geometry
    from diffplan.geometry.shapes import Ball, Box
    from diffplan.stages.train import _reflector

    p = replace(_problem(), obstacles=(Ball(dims=(0, 1), center=(-1.0, -1.0), radius=0.5),
                                       Box(dims=(0, 1), lower=(0.5, 0.5), upper=(1.0, 1.5))))
    geo = Geometry.from_problem(p)
    g = torch.Generator().manual_seed(4)
    x_prev = 4 * torch.rand(4000, 2, generator=g, dtype=torch.float64) - 2
    x_prev = x_prev[geo.contains(x_prev)]
    step = (0.2 * torch.randn(x_prev.shape, generator=g, dtype=torch.float64)).requires_grad_(True)
    x = _reflector(p)(x_prev, x_prev + step)
    assert bool(geo.contains(x.detach()).all())
    stayed = geo.contains(x_prev + step.detach())
    assert torch.allclose(x.detach()[stayed], (x_prev + step.detach())[stayed], rtol=0, atol=1e-12)  # untouched
    (grad,) = torch.autograd.grad(x.square().sum(), step)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0


def test_rollout_stepper_is_the_network():
    from diffplan.numerics.nets import MLP, NetConfig

    for per in ((), ((1, 6.0),)):
        cfg = NetConfig(d=3, out=2, hidden=(16, 8), activation="silu", time_features=5, time_scale=2.0,
                        center=(0.5, 0.0, -1.0), scale=(2.0, 3.0, 1.5), periodic=per)
        net = MLP(cfg, seed=1).double()
        x = torch.randn(7, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        ts = torch.linspace(0, 2, 4, dtype=torch.float64)
        f = net.stepper(ts)
        for k in range(4):
            assert torch.allclose(f(k, x), net(float(ts[k]), x), atol=1e-12)
        assert torch.equal(MLP(cfg, seed=1)(0.3, x.float()), MLP(cfg, seed=1)(0.3, x.float()))  # seeded


def test_extra_queries_add_kde_targets_off_the_particles(forward, tmp_path):
    """train.extra_queries: M points per snapshot from the noise distribution (uniform on the
    box here) get the KDE score of that snapshot as their target, after the particles' own."""
    from diffplan.numerics.kde import GaussianKDE
    from diffplan.stages.train.score import extra_queries

    p = _problem(epochs=20, hidden=(16,), batch_size=256, extra_queries=300)
    sysm = compile_system(p)
    meta = run_train(p, sysm, forward, tmp_path)
    targets = np.load(tmp_path / "targets.npy", allow_pickle=False)
    assert targets.shape == (21, 1300, 2) and meta["data"]["extra_queries"] == 300
    q = extra_queries(p, forward.particles, 300, p.train.seed)
    assert np.array_equal(q, extra_queries(p, forward.particles, 300, p.train.seed))  # seeded
    assert q.shape == (21, 300, 2) and np.abs(q).max() <= 2.0
    assert abs(float(q[..., 0].std()) - 4 / math.sqrt(12)) < 0.05  # uniform on [-2, 2], not the particles
    # the extra targets are the snapshot's KDE score there (scott: times the 1 + h^2 correction)
    k = 3
    kde = GaussianKDE(torch.as_tensor(forward.particles[k]))
    want = kde.score(torch.as_tensor(q[k])).double() * (1 + kde.h ** 2)
    assert np.allclose(targets[k, 1000:], want.numpy(), rtol=1e-3, atol=1e-3)


def _score_targets(forward, out, **train):
    """A two-epoch score train into out: the problem and its saved KDE targets."""
    p = _problem(epochs=2, hidden=(8,), batch_size=256, **train)
    out.mkdir()
    run_train(p, compile_system(p), forward, out)
    return p, np.load(out / "targets.npy", allow_pickle=False)


def test_renormalised_at_the_walls_the_targets_are_the_kde_score_minus_grad_log_kernel_mass(forward, tmp_path):
    from diffplan.numerics.kde import GaussianKDE
    from diffplan.stages.train.score import extra_queries

    p, got = _score_targets(forward, tmp_path / "walls", extra_queries=200, walls="renormalize")
    q = torch.as_tensor(extra_queries(p, forward.particles, 200, p.train.seed)[5])
    kde = GaussianKDE(torch.as_tensor(forward.particles[5]))
    plain = kde.score(q).double() * (1 + kde.h ** 2)
    # renormalised, then deconvolved: the factor 1 + h^2 multiplies the corrected score
    want = (kde.score(q).double() - kde.wall_correction(q, [-2.0, -2.0], [2.0, 2.0])[1]) * (1 + kde.h ** 2)
    assert np.allclose(got[5, 1000:], want.numpy(), rtol=1e-3, atol=1e-3)
    # the correction matters at the walls: the plain score there points inwards, the renormalised far less
    edge = (q.abs() > 1.9).any(1)
    inward = -(plain[edge] * torch.sign(q[edge])).clamp_min(0).sum(1).mean()
    assert float(-(want[edge] * torch.sign(q[edge])).clamp_min(0).sum(1).mean()) < 0.5 * float(inward)


def test_a_uniform_cloud_in_a_box_gets_no_inward_score_at_the_walls():
    """The mixed forward law on a box is uniform, whose score is 0 up to the walls (the reflected
    SDE's density has no normal derivative there). The renormalised KDE's score is 0 up to its
    noise; deconvolved before the renormalisation (the order until 2026-12-24) it kept h^2 grad
    log C, an inward pull of about 0.15 at the walls that shrank the whole reverse flow (a 2-D
    integrator ended with half the target's variance)."""
    from diffplan.numerics.kde import GaussianKDE
    from diffplan.stages.train.common import _kde_walls
    from diffplan.stages.train.score import score_targets

    p = _problem(walls="renormalize")
    system = compile_system(p)
    gen = torch.Generator().manual_seed(0)
    cloud = (torch.rand(1, 8000, 2, generator=gen, dtype=torch.float64) * 4 - 2).numpy()
    q = (torch.rand(1, 4000, 2, generator=gen, dtype=torch.float64) * 4 - 2).numpy().astype(np.float32)
    s = score_targets(system, np.array([1.0]), cloud, bandwidth="scott", periodic=(), memory_mb=64.0,
                      deconvolve=True, queries=q, walls=_kde_walls(p))[0, 8000:]
    qq = q[0]
    edge = np.abs(qq).max(1) > 1.7
    outward = np.sign(qq) * (np.abs(qq) > 1.7)  # the unit normal of the nearest wall(s)
    inward = -(s[edge] * outward[edge]).sum(1).mean()
    kde = GaussianKDE(torch.as_tensor(cloud[0], dtype=torch.float32))
    grad = kde.wall_correction(torch.as_tensor(qq), [-2.0, -2.0], [2.0, 2.0])[1].numpy()
    old = -((kde.h ** 2 * grad)[edge] * outward[edge]).sum(1).mean()  # what the old order added
    assert old > 0.1
    assert abs(inward) < 0.25 * old


def test_far_from_the_forward_cloud_the_extra_queries_targets_are_bounded(tmp_path):
    """At small forward times a KDE's score far from its kernels grows as the distance over h^2;
    the extra queries' targets are capped at the particles' own 99th percentile norm (in each
    snapshot's scale, itself the particles' RMS), their directions kept."""
    from diffplan.stages.train.score import EXTRA_QUANTILE, _bounded_extra

    gen = np.random.default_rng(0)
    n, M = 1000, 300
    targets = gen.normal(size=(3, n + M, 2))
    targets[:, n:] *= 50.0  # the far field: fifty times the particles' scores
    scale = np.sqrt(np.mean(targets[:, :n] ** 2, axis=1))
    out = _bounded_extra(targets, n, scale)
    assert np.array_equal(out[:, :n], targets[:, :n])
    norm = np.linalg.norm(out / scale[:, None, :], axis=2)
    cap = np.quantile(np.linalg.norm(targets[:, :n] / scale[:, None, :], axis=2), EXTRA_QUANTILE, axis=1)
    assert np.allclose(norm[:, n:], cap[:, None])
    cosine = (out[:, n:] * targets[:, n:]).sum(-1) / (np.linalg.norm(out[:, n:], axis=-1)
                                                       * np.linalg.norm(targets[:, n:], axis=-1))
    assert np.allclose(cosine, 1.0)
    small = targets.copy()
    small[:, n:] *= 0.01  # already within the cap: untouched
    assert np.array_equal(_bounded_extra(small, n, scale), small)


def test_bandwidth_scale_narrows_the_kernel_of_the_score_targets(forward, tmp_path):
    """train.bandwidth_scale: the targets are the KDE score with h times the scale (and the
    deconvolution factor 1 + h^2 of that narrower h); scale 1 is the rule itself."""
    from diffplan.numerics.kde import GaussianKDE
    from diffplan.stages.train.score import extra_queries

    got = {}
    for scale in (1.0, 0.5):
        p, got[scale] = _score_targets(forward, tmp_path / str(scale), extra_queries=200, bandwidth_scale=scale)
        q = extra_queries(p, forward.particles, 200, p.train.seed)
        k = 5
        kde = GaussianKDE(torch.as_tensor(forward.particles[k]), scale=scale)
        want = kde.score(torch.as_tensor(q[k])).double() * (1 + kde.h ** 2)
        assert np.allclose(got[scale][k, 1000:], want.numpy(), rtol=1e-3, atol=1e-3)
    # a narrower kernel gives a visibly different (rougher) field
    assert np.abs(got[0.5] - got[1.0]).mean() > 0.05 * np.abs(got[1.0]).mean()


def test_fit_particles_keeps_the_kde_of_all_particles(forward, tmp_path):
    """train.fit_particles: targets only at the first n particles of each snapshot (then the extra
    points), but of the KDE of all of them: the same numbers as those rows of the full targets."""
    got = {fit: _score_targets(forward, tmp_path / str(fit), extra_queries=100, fit_particles=fit)[1]
           for fit in (0, 300)}
    K, N = forward.particles.shape[:2]
    assert N > 300 and got[0].shape[:2] == (K, N + 100) and got[300].shape[:2] == (K, 300 + 100)
    assert np.allclose(got[300][:, :300], got[0][:, :300], rtol=1e-5, atol=1e-6)
    assert np.allclose(got[300][:, 300:], got[0][:, N:], rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------ train.init: score (Algorithm 1 warm start)
def _warm_problem(kl_epochs: int, **kl):
    score = TrainOptions(algorithm="score", epochs=200, hidden=(32, 32), batch_size=1024, lr=3e-3, extra_queries=0)
    p = _problem(algorithm="kl", init="score", epochs=kl_epochs, hidden=(32, 32), particles=300,
                 loss="energy", loss_snapshots=4, **kl)
    return replace(p, train_init=score)


def test_kl_warm_start_begins_at_the_score_network(forward, tmp_path):
    sysm = compile_system(_warm_problem(0))
    # kl with no epochs of its own is Algorithm 2's controller, exactly
    p = _warm_problem(0)
    meta = run_train(p, sysm, forward, tmp_path / "kl")
    assert meta["algorithm"] == "kl" and meta["init"]["algorithm"] == "score" and meta["epochs_run"] == 0
    s = replace(p, train=p.train_init, train_init=None)
    smeta = run_train(s, sysm, forward, tmp_path / "score")
    kl_ctrl = load_controller(tmp_path / "kl", meta, p, sysm, forward)
    sc_ctrl = load_controller(tmp_path / "score", smeta, s, sysm, forward)
    x = _uniform_start(200, seed=8)
    for t in (0.0, 0.9, 1.95):
        assert torch.equal(kl_ctrl(t, x), sc_ctrl(t, x))
    # the policy Algorithm 1 trains is that controller's formula, step by step of its rollout grid
    from diffplan.stages.train.kl import KLTrainer, _ScorePolicy

    grid = KLTrainer(p, sysm, forward, kl_ctrl.net).grid
    policy = _ScorePolicy(kl_ctrl.net, kl_ctrl.scales, p.horizon, grid)()
    xf = x.to(torch.float32)
    for k in (0, len(grid) // 2, len(grid) - 1):
        with torch.no_grad():
            assert torch.allclose(policy(k, xf).double(), kl_ctrl(float(grid[k]), x), rtol=1e-4, atol=1e-5)
    # the warm start is a good controller already; backpropagation through the rollout improves
    # the loss it starts from
    tuned = run_train(_warm_problem(30, lr=1e-3), sysm, forward, tmp_path / "tuned")
    v = tuned["validation"]
    assert v["init_loss"] == pytest.approx(meta["validation"]["val_loss"])
    assert v["val_loss"] < v["init_loss"] < 0.2 * v["uncontrolled_loss"], v
    tuned_ctrl = load_controller(tmp_path / "tuned", tuned, p, sysm, forward)
    x0 = _uniform_start()
    free = _distance_to_target(_rollout(None, sysm, x0))
    assert _distance_to_target(_rollout(tuned_ctrl, sysm, x0)) < 0.25 * free


INTEGRATOR = Path(__file__).resolve().parent / "problems" / "integrator2d.yaml"
WARM_KEYS = ["forward.particles=300", "train.epochs=60", "train.hidden=[16, 16]", "train.batch_size=256",
             "train.extra_queries=0"]
KL_KEYS = ["train.algorithm=kl", "train.init=score", "train.kl.epochs=3", "train.particles=100",
           "train.loss=energy", "train.loss_snapshots=2"]


def _weights(art_dir):
    return {f.relative_to(art_dir).as_posix(): torch.load(f, weights_only=True)
            for f in sorted(art_dir.rglob("weights.pt"))}


def test_a_kl_warm_start_reuses_the_cached_score_fit_of_its_settings(tmp_path, capsys):
    """`--set train.algorithm=kl` after a score run of the same settings: the warm start is the
    cached fit, copied, not fitted again, and the law is the one a fresh cache gives."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    def pipe(cache, keys):
        return Pipeline(load_problem(INTEGRATOR, keys), cache=Cache(cache), overrides=keys)

    fresh = pipe(tmp_path / "fresh", WARM_KEYS + KL_KEYS).get("train")
    assert "the cached score fit" not in capsys.readouterr().err
    score = pipe(tmp_path / "c", WARM_KEYS + ["train.algorithm=score"]).get("train")
    capsys.readouterr()
    kl = pipe(tmp_path / "c", WARM_KEYS + KL_KEYS).get("train")
    err = capsys.readouterr().err
    assert f"the cached score fit of the same settings ({score.path})" in err, err
    assert "running train" in err and err.count("train: the warm start") == 1  # no fit of its own
    want, got = _weights(fresh.path), _weights(kl.path)
    assert sorted(got) == ["init/weights.pt", "weights.pt"]
    for name in want:
        _same_tensors(got[name], want[name])
    _same_tensors(got["init/weights.pt"], _weights(score.path)["weights.pt"])
    assert kl.meta["init"]["validation"] == fresh.meta["init"]["validation"]
    # a score fit of other settings is not the warm start's: fitted afresh
    other = pipe(tmp_path / "c", WARM_KEYS + ["train.algorithm=score", "train.epochs=61"]).get("train")
    assert other.key != score.key
    capsys.readouterr()
    pipe(tmp_path / "c", WARM_KEYS + KL_KEYS + ["train.kl.epochs=4"]).get("train")
    assert "the cached score fit of the same settings (" + str(score.path) in capsys.readouterr().err
    pipe(tmp_path / "c2", WARM_KEYS + ["train.algorithm=score", "train.epochs=61"]).get("train")
    capsys.readouterr()
    pipe(tmp_path / "c2", WARM_KEYS + KL_KEYS).get("train")
    assert "the cached score fit" not in capsys.readouterr().err


def _same_tensors(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_a_fine_tune_that_never_beats_its_warm_start_says_so(forward, tmp_path, capsys):
    sysm = compile_system(_warm_problem(0))
    good = run_train(_warm_problem(30, lr=1e-3), sysm, forward, tmp_path / "good")
    assert good["best_epoch"] > 0 and not any("no epoch of the fine-tune" in w for w in good["warnings"])
    capsys.readouterr()
    bad = run_train(_warm_problem(6, lr=0.1), sysm, forward, tmp_path / "bad")  # every step overshoots
    assert bad["best_epoch"] == 0 and bad["epochs_run"] == 6
    (w,) = [w for w in bad["warnings"] if "no epoch of the fine-tune" in w]
    assert "train.kl.lr (now 0.1) lower" in w and "train.kl.epochs=0" in w and w in capsys.readouterr().err


def test_kl_warm_start_needs_the_system_forward_process(forward, tmp_path):
    iso = FakeForward(forward.times, forward.particles, process="isotropic")
    p = _warm_problem(5)
    with pytest.raises(StageError, match="forward.process"):
        run_train(p, compile_system(p), iso, tmp_path)


def test_kl_warm_start_interrupted_resumes_where_it_stopped(forward, tmp_path, monkeypatch):
    p = _warm_problem(10)
    sysm = compile_system(p)
    real = loop_mod._lr_at

    def interrupt_in_the_score_fit(opts, epoch):
        if opts.algorithm == "score" and epoch == 120:
            raise KeyboardInterrupt
        return real(opts, epoch)

    monkeypatch.setattr(loop_mod, "_lr_at", interrupt_in_the_score_fit)
    meta = run_train(p, sysm, forward, tmp_path / "a")
    assert meta["complete"] is False and meta["init"]["epochs_run"] == 120
    monkeypatch.setattr(loop_mod, "_lr_at", real)
    done = run_train(p, sysm, forward, tmp_path / "b", resume=tmp_path / "a")
    assert done["complete"] is True and done["epochs_run"] == 10
    assert done["init"]["epochs_run"] == 200  # continued, not restarted: its history has no second 0
    hist = json.loads((tmp_path / "b" / "init" / "train_state.json").read_text())["history"]
    assert [h["epoch"] for h in hist].count(0) == 1


def test_kde_targets_are_bit_for_bit_the_same_for_any_worker_count(forward):
    # snapshots in parallel threads, each on one torch thread: the same arithmetic as one worker
    from diffplan.stages.train.score import score_targets

    p = _problem()
    system = compile_system(p)
    q = np.random.default_rng(0).uniform(-2, 2, (len(forward.times), 50, 2)).astype(np.float32)
    kw = dict(bandwidth="scott", periodic=p.periods, memory_mb=1.0, queries=q, deconvolve=True)
    before = torch.get_num_threads()
    one = score_targets(system, forward.times, forward.particles, workers=1, **kw)
    for workers in (2, 3):
        got = score_targets(system, forward.times, forward.particles, workers=workers, **kw)
        assert np.array_equal(got, one), workers
        assert torch.get_num_threads() == before  # the pool's one-thread setting is undone
    assert np.isfinite(one).all() and np.abs(one).max() > 0


def test_an_error_in_one_snapshot_stops_the_parallel_targets(forward, monkeypatch):
    from diffplan.stages.train import score as score_mod

    p = _problem()
    calls = []

    class Broken(score_mod.GaussianKDE):
        def __init__(self, pts, **kw):
            calls.append(1)
            if len(calls) == 2:
                raise RuntimeError("snapshot 2 failed")
            super().__init__(pts, **kw)

    monkeypatch.setattr(score_mod, "GaussianKDE", Broken)
    with pytest.raises(RuntimeError, match="snapshot 2 failed"):
        score_mod.score_targets(compile_system(p), forward.times, forward.particles, bandwidth="scott",
                                periodic=p.periods, memory_mb=1.0, workers=2)


PLANE_DIRACS = """
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1, 0], v: [0, 1]}}
domain: {box: {x: [-2, 2], y: [-2, 2]}}
target: {mixture: [{weight: 0.3, mean: [-1, 0], cov: %s}, {weight: 0.7, mean: [1, 0.5], cov: %s}]}
noise: {uniform: {}}
horizon: 1.0
dt: 0.05
forward: {particles: 300, snapshots: 6, spacing: uniform, substeps: 1}
train: {epochs: 20, hidden: [16], batch_size: 256, extra_queries: 0}
"""


def test_a_dirac_targets_tau_0_snapshot_is_left_out_of_the_score_fit_and_the_kde_fields(load_text, tmp_path):
    """The tau = 0 snapshot of a Dirac target is the Diracs themselves (no density): the score fit
    leaves out its rows and the KDE law (and the handover's field) holds the first snapshot with
    tau > 0 below its tau; a Gaussian target keeps snapshot 0 (on the plane onto two Diracs the score
    law's median distance went 0.32 -> 0.15, docs/results.md#diracs-for-a-learned-law-2026-12-25)."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline

    for cov, first in (("0", 1), ("0.01", 0)):
        p = load_text(PLANE_DIRACS % (cov, cov), name=f"diracs-{first}.yaml")
        pipe = Pipeline(p, cache=Cache(tmp_path / f"cache{first}"))
        assert pipe.get("train").meta["first_snapshot"] == first
        kde = Pipeline(replace(p, train=replace(p.train, algorithm="kde")), cache=pipe.cache).load("train")
        times = np.asarray(pipe.load("forward").times)
        assert times[0] == 0.0 and kde.first == first
        assert kde.around(p.horizon) == [(first, 1.0)]  # t = T: tau = 0, held at the first snapshot used
        assert kde.around(p.horizon - times[2]) == [(2, 1.0)]
