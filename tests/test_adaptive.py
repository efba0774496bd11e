"""The adaptive rollout (docs/theory.md#the-reverse-rollout): the embedded pairs' error control meets
its tolerance on closed forms, lands exactly on the requested times, honours the step cap,
restarts each step from the reflected state, prepares the field's times before asking for them,
fails with a NumericalError where the field is not finite, and carries the LTI Dirac problem to
its Diracs on a plain uniform setting. The pairs' orders are measured in tests/test_solvers.py."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

from diffplan.errors import NumericalError, ProblemError
from diffplan.geometry.free_set import Geometry
from diffplan.geometry.shapes import Ball
from diffplan.solvers import INTEGRATORS
from diffplan.solvers.embedded import PAIRS
from diffplan.stages.rollout.stage import reverse_rollout

pytestmark = pytest.mark.usefixtures("one_thread")

# x' = f(t, x) in R^3 with a closed form: (x1, x2) a damped rotation, x3' = -x3^2 cos t
A_ROT = np.array([[-1.0, 3.0], [-3.0, -1.0]])
X0 = np.array([[1.0, 0.0, 0.5], [-0.3, 0.8, -0.4], [0.6, -1.2, 0.9]])
T = 2.0
TOLS = (1e-4, 1e-5, 1e-6, 1e-7, 1e-8)


def _field(t: float, x):
    A = torch.as_tensor(A_ROT, dtype=x.dtype)
    return torch.cat([x[:, :2] @ A.T, -x[:, 2:].square() * math.cos(t)], 1), x


def _exact(t: float) -> np.ndarray:
    c = X0[:, 2:]
    return np.concatenate([X0[:, :2] @ scipy.linalg.expm(A_ROT * t).T, c / (1 + c * math.sin(t))], 1)


def _run(integrator: str, stops, **kw):
    return reverse_rollout(_field, torch.as_tensor(X0), np.asarray(stops, dtype=float), integrator=integrator,
                           snapshot_index=np.arange(len(stops)), **kw)


@pytest.mark.parametrize("integrator", list(PAIRS))
def test_error_control_meets_its_tolerance(integrator):
    """Tolerance proportionality: the global error at every stop is a fixed multiple of rtol = atol
    (0.8-1.1 x for dopri5, 0.15 x at rtol 1e-3, where the stops cap the steps), and the step count
    grows like tol^(-1/(q+1)) (q = 4 the lower order)."""
    pair = PAIRS[integrator]
    stops = np.linspace(0.0, T, 5)
    errs, steps = [], []
    for tol in TOLS:
        res = _run(integrator, stops, rtol=tol, atol=tol)
        errs.append(max(np.abs(res.snapshots[i].numpy() - _exact(t)).max() for i, t in enumerate(stops)))
        steps.append(res.steps["accepted"])
    ratio = np.array(errs) / np.array(TOLS)
    assert ratio.max() <= 2.0, ratio
    assert ratio.min() >= ratio.max() / 4, ratio  # proportional, not merely below
    grow = -np.polyfit(np.log(TOLS), np.log(steps), 1)[0]
    assert abs(grow - pair.exponent) <= 0.05, (grow, steps)


def test_snapshots_and_the_end_are_hit_exactly():
    stops = [0.0, 0.1, 0.37, 1.1, 1.1 + 1e-9, 1.9999, T]
    res = _run("dopri5", stops, rtol=1e-8, atol=1e-8)
    assert res.times[res.snapshot_index].tolist() == stops  # float-exact
    assert res.times[-1] == T and (np.diff(res.times) > 0).all()
    for i, t in enumerate(stops):
        assert np.abs(res.snapshots[i].numpy() - _exact(t)).max() < 2e-8
    assert torch.equal(res.terminal, res.snapshots[-1])
    # a step straight from 0.0754947... to 0.499995, where t + (stop - t) is no float equal to stop
    # (every such sum is a tie that rounds to even): the step ends at the stop all the same
    t_a, stop = 0.07549473194944298, 0.499995
    assert t_a + (stop - t_a) != stop
    still = lambda t, x: (0 * x, 0 * x)  # noqa: E731  (steps grow 10x each: it lands from t_a in one)
    res = reverse_rollout(still, torch.ones(2, 1, dtype=torch.float64), np.array([0.0, t_a, stop]),
                          integrator="dopri5", snapshot_index=np.arange(3))
    assert res.times[-2:].tolist() == [t_a, stop] and res.times[res.snapshot_index].tolist() == [0.0, t_a, stop]


def test_the_step_cap_is_honoured():
    free = _run("dopri5", [0.0, T], rtol=1e-4, atol=1e-4)
    assert free.steps["h_max"] > 0.1  # the smooth field allows long steps
    capped = _run("dopri5", [0.0, T], rtol=1e-4, atol=1e-4, max_step=0.01)
    assert capped.steps["h_max"] <= 0.01 and np.diff(capped.times).max() <= 0.01 * (1 + 1e-12)  # t's rounding
    assert capped.steps["accepted"] >= T / 0.01 and capped.steps["rejected"] == 0


def test_every_step_starts_from_the_field_at_the_reflected_state(monkeypatch):
    """Both pairs reuse their last stage as the next first (FSAL); where the step was reflected at
    a wall or an obstacle, that stage was taken at the unreflected point, and must be redone."""
    import diffplan.solvers.embedded as E

    geo = Geometry(2, (-3.0, -3.0), (3.0, 3.0), obstacles=(Ball(dims=(0, 1), center=(0.0, 0.0), radius=0.5),))
    y = torch.tensor([-1.0, -0.2, 0.0, 0.3, 1.0], dtype=torch.float64)
    x0 = torch.stack([torch.full_like(y, -2.0), y], 1)

    def push(t, x):  # towards the disc and on, faster off the axis
        v = torch.stack([1.0 + 0.5 * x[:, 1].square(), 0.1 * torch.sin(x[:, 0])], 1)
        return v, v

    starts = []
    real_step = E.embedded_step

    def checked_step(pair, f, t, x, h, k1, **kw):
        starts.append(bool(torch.equal(k1[0], push(t, x)[0])))
        return real_step(pair, f, t, x, h, k1, **kw)

    monkeypatch.setattr(E, "embedded_step", checked_step)
    res = reverse_rollout(push, x0, np.linspace(0.0, 6.0, 7), integrator="dopri5", geometry=geo,
                          snapshot_index=np.arange(7), max_step=0.05)
    assert len(starts) > 120 and all(starts)
    hits = res.crossings.numpy()
    assert hits[[0, 4]].tolist() == [0, 0] and (hits[1:4] > 0).all()
    assert (res.reflections.numpy()[[0, 4]] > 0).all()  # the right wall
    assert not geo.in_obstacle(res.snapshots.reshape(-1, 2)).any()
    assert res.steps["evaluations"] > 6 * res.steps["accepted"]  # the reflected particles' first stages


def test_the_field_is_prepared_before_it_is_asked():
    prepared, unprepared = set(), []

    def prepare(times):
        prepared.update(float(t) for t in times)

    def f(t, x):
        if t not in prepared:
            unprepared.append(t)
        return _field(t, x)

    res = reverse_rollout(f, torch.as_tensor(X0), np.linspace(0.0, T, 4), integrator="dopri5", prepare=prepare)
    assert res.steps["rejected"] + res.steps["accepted"] > 5 and unprepared == []


def test_a_field_that_is_not_finite_stops_the_rollout():
    def broken(t, x):  # NaN past t = 0.5: every step across it is rejected until h underflows
        v = -x if t <= 0.5 else torch.full_like(x, math.nan)
        return v, v

    with pytest.raises(NumericalError, match=r"dopri5\) needs steps below the resolution of t at t = 0\.5"):
        reverse_rollout(broken, torch.ones(4, 2, dtype=torch.float64), np.array([0.0, 1.0]), integrator="dopri5")


def test_tolerances_are_validated(load_text):
    text = (Path(__file__).resolve().parent / "problems" / "integrator2d.yaml").read_text()
    with pytest.raises(ProblemError, match="rollout.rtol"):
        load_text(text, ["rollout.rtol=0"])
    p = load_text(text, ["rollout.integrator=dopri5", "rollout.atol=1e-9", "rollout.max_step=0.01"])
    assert INTEGRATORS[p.rollout.integrator].pair is PAIRS["dopri5"] and p.rollout.atol == 1e-9
    # rollout.grid: auto says that dopri5 has no use for a grid, even for a Dirac target's eps > 0
    p = load_text(text, ["rollout.integrator=dopri5", "rollout.eps=1e-3"])
    why = {k: w for k, _, w in p.resolved}["rollout.grid"]
    assert p.rollout.grid == "uniform" and "dopri5 chooses its own steps" in why


@pytest.mark.slow
def test_dopri5_carries_the_lti_problem_to_its_diracs_on_a_uniform_setting(tmp_path):
    """problems/lti_bistable.yaml, whose rk4 needs the dense_end grid (on the uniform grid it diverges
    to an energy ratio ~2000), with `rollout.integrator=dopri5 rollout.grid=uniform`: the error control
    finds the steps near T by itself."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    over = ["rollout.integrator=dopri5", "rollout.grid=uniform"]
    prob = load_problem(Path(__file__).resolve().parents[1] / "problems" / "lti_bistable.yaml", over)
    meta = Pipeline(prob, cache=Cache(tmp_path), overrides=over).get("rollout").meta
    m = meta["metrics"]
    assert sum(m["dirac_fraction"]) >= 0.99 and all(0.45 <= f <= 0.55 for f in m["dirac_fraction"])
    assert m["energy_ratio"] < 0.02
    assert meta["grid"] == "adaptive" and meta["max_step"] is None  # R^d, no obstacle: no cap
    assert 20 <= meta["steps"] <= 200 and meta["rejected_steps"] < meta["steps"]
    assert meta["dt_min"] < 1e-3 * meta["dt_max"]  # the steps shrink towards T
    assert meta["evaluations"] < 1000 and meta["integrate_s"] > 0
