"""The closed-form LTI forward law: Van Loan Gramian against the Lyapunov ODE, sampling, score."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from diffplan.lti import LTIForwardLaw, gramian, transition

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
