"""The closed-form LTI forward law: Van Loan Gramian against the Lyapunov ODE, sampling, score."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from diffplan.numerics.lti import LTIForwardLaw, gramian, transition

pytestmark = pytest.mark.usefixtures("one_thread")  # the bit-for-bit comparisons repeat

A_PAPER = np.array([[0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1]], dtype=float)
B_PAPER = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=float)


def lyapunov_ode(A, B, t):
    d = A.shape[0]
    rhs = lambda _, s: (-A @ s.reshape(d, d) - s.reshape(d, d) @ A.T + 2 * B @ B.T).ravel()  # noqa: E731
    return solve_ivp(rhs, (0, t), np.zeros(d * d), rtol=1e-11, atol=1e-12).y[:, -1].reshape(d, d)


@pytest.mark.parametrize("t", [0.1, 1.0, 3.0])
def test_sigma_matches_the_lyapunov_ode(t):
    rng = np.random.default_rng(0)
    for A, B in [(A_PAPER, B_PAPER), (rng.normal(size=(3, 3)), rng.normal(size=(3, 1)))]:
        S = gramian(A, B, t)
        assert np.allclose(S, lyapunov_ode(A, B, t), rtol=1e-7, atol=1e-9)
        assert np.allclose(transition(A, B, t)[0], __import__("scipy.linalg").linalg.expm(-A * t))


def test_sigma_has_the_factor_two():
    assert np.allclose(gramian(np.zeros((2, 2)), np.eye(2), 0.7), 1.4 * np.eye(2))  # Brownian: 2 t I


def test_samples_match_closed_form_moments():
    law = LTIForwardLaw(A_PAPER, B_PAPER, [0.5, 0.5], [[-5, 0, 5, 0], [5, 0, -5, 0]], np.zeros((2, 4, 4)))
    for t in (0.0, 0.5, 2.0):
        x = law.sample(t, 40_000, torch.Generator().manual_seed(1)).numpy()
        mean, cov = law.mean(t), law.cov(t)
        scale = np.sqrt(np.diag(cov)) + 1e-12
        assert np.all(np.abs(x.mean(0) - mean) < 0.03 * scale + 1e-9)
        assert np.allclose(np.cov(x.T), cov, rtol=0.05, atol=0.05 * scale.max())


def test_score_and_log_prob_are_exact():
    law = LTIForwardLaw(A_PAPER, B_PAPER, [0.3, 0.7], [[-1, 0, 1, 0], [1, 0, -1, 0]],
                        [0.1 * np.eye(4), np.zeros((4, 4))])
    t = 0.4
    x = law.sample(t, 64, torch.Generator().manual_seed(0)).requires_grad_()
    (g,) = torch.autograd.grad(law.log_prob(t, x).sum(), x)
    assert torch.allclose(law.score(t, x.detach()), g, atol=1e-8)
    # 1-D: the density integrates to one
    one = LTIForwardLaw([[0.5]], [[1.0]], [0.5, 0.5], [[-2.0], [2.0]], [[[0.0]], [[0.1]]])
    grid = torch.linspace(-15, 15, 30001, dtype=torch.float64).unsqueeze(1)
    assert torch.trapezoid(one.log_prob(1.0, grid).exp(), grid[:, 0]).item() == pytest.approx(1.0, abs=1e-8)
    with pytest.raises(ValueError, match="singular"):
        one.log_prob(0.0, grid[:3])


def test_json_round_trip():
    law = LTIForwardLaw(A_PAPER, B_PAPER, [0.5, 0.5], [[-5, 0, 5, 0], [5, 0, -5, 0]], np.zeros((2, 4, 4)))
    back = LTIForwardLaw.from_json(law.to_json())
    assert np.allclose(back.cov(1.3), law.cov(1.3)) and np.allclose(back.mean(1.3), law.mean(1.3))


def _uncached_score(law, t, x):
    """The closed-form score straight from components(t): no memo, no batching, torch only."""
    w, m, c = law.components(t)
    prec = torch.as_tensor(np.linalg.inv(c))
    r = x.unsqueeze(1) - torch.as_tensor(m)
    pr = torch.einsum("kij,bkj->bki", prec, r)
    logc = torch.as_tensor(np.log(w)) - 0.5 * (r * pr).sum(-1) - 0.5 * torch.as_tensor(np.linalg.slogdet(c)[1])
    return -(torch.softmax(logc, 1).unsqueeze(-1) * pr).sum(1)


def test_batched_transitions_equal_one_at_a_time():
    from diffplan.numerics.lti import transitions

    ts = np.array([1e-5, 0.01, 0.7, 3.0])
    Phi, S = transitions(A_PAPER, B_PAPER, ts)
    for i, t in enumerate(ts):
        P1, S1 = transition(A_PAPER, B_PAPER, t)
        assert np.array_equal(Phi[i], P1) and np.array_equal(S[i], S1)


def test_memoised_score_equals_the_uncached_closed_form(monkeypatch):
    """The per-time pieces are computed once (one batched expm for a whole grid) and reused;
    the score they give equals the closed form computed afresh at every call."""
    import diffplan.numerics.lti as lti

    law = LTIForwardLaw(A_PAPER, B_PAPER, [0.3, 0.7], [[-5, 0, 5, 0], [5, 0, -5, 0]],
                        [np.zeros((4, 4)), 0.1 * np.eye(4)])
    ts = np.concatenate([[5e-5, 1e-4], np.linspace(0.01, 5.0, 50)])
    x = law.sample(5.0, 300, torch.Generator().manual_seed(0))
    check = [0, 1, 2, 10, 30, len(ts) - 1]
    refs = {i: _uncached_score(law, ts[i], x) for i in check}
    calls = []
    real = lti.transitions
    monkeypatch.setattr(lti, "transitions", lambda A, B, ts: calls.append(len(ts)) or real(A, B, ts))
    law.precompute(ts)
    assert calls == [len(ts)]  # one batch for the whole grid
    for i in check:
        t, ref = ts[i], refs[i]
        s = law.score(t, x)
        assert torch.allclose(s, ref, rtol=1e-10, atol=1e-10 * float(ref.abs().max()))
        # the torch path (autograd, other devices) agrees with the numpy fast path
        assert torch.allclose(s, law.score(t, x.clone().requires_grad_()).detach(), rtol=1e-12, atol=1e-9)
    assert calls == [len(ts)]  # all served from the memo
    law.score(0.123, x)  # a new time: computed once, then memoised
    law.score(0.123, x)
    assert calls == [len(ts), 1]
    monkeypatch.setattr(lti, "transitions", real)
    assert np.allclose(law.log_prob(0.5, x).numpy(),
                       LTIForwardLaw.from_json(law.to_json()).log_prob(0.5, x).numpy(), rtol=1e-12)


def test_dirac_law_has_a_score_just_after_zero_but_not_at_zero():
    # Sigma_t of the paper's system has condition number ~12 / t^2: still a density at t = 5e-5
    law = LTIForwardLaw(A_PAPER, B_PAPER, [0.5, 0.5], [[-5, 0, 5, 0], [5, 0, -5, 0]], np.zeros((2, 4, 4)))
    x = law.sample(5e-5, 100, torch.Generator().manual_seed(0))
    ref = _uncached_score(law, 5e-5, x)
    assert torch.allclose(law.score(5e-5, x), ref, rtol=1e-8, atol=1e-8 * float(ref.abs().max()))
    with pytest.raises(ValueError, match="singular"):
        law.score(0.0, x)
    with pytest.raises(ValueError, match="singular"):  # the memo keeps the failure too
        law.score(0.0, x)
    uncontrollable = LTIForwardLaw(np.zeros((2, 2)), [[1.0], [0.0]], [1.0], [[0.0, 0.0]], [np.zeros((2, 2))])
    with pytest.raises(ValueError, match="singular"):
        uncontrollable.score(1.0, torch.zeros(3, 2, dtype=torch.float64))
