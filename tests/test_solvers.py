"""Every registered integrator's measured order of convergence against its declared order.

One test per integrator of `diffplan.solvers.INTEGRATORS` (and per problem it is measured on),
driven from the registry, so that a scheme registered without an order test fails: the
rollout's ODE schemes, the forward SDE's Euler-Maruyama step (weak order, on both forward
processes) and the exact LTI step; and Algorithm 1's training rollout, which takes the
registry's Euler step. Each integrates a problem with a known solution, in float64, through
the code's own API at several step sizes h, and fits the slope of log(error) against log(h):
it must be within SLOPE_TOL of the declared order (the exact step: its error must be rounding
at every h).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

from diffplan.numerics.lti import psd_sqrt, transition
from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem_text
from diffplan.solvers import INTEGRATORS, ODE_SCHEMES
from diffplan.solvers.grids import uniform_grid
from diffplan.solvers.integrator import EXACT
from diffplan.solvers.sde import euler_maruyama
from diffplan.stages.forward.stage import forward_sde
from diffplan.stages.rollout.stage import reverse_rollout

pytestmark = pytest.mark.usefixtures("one_thread")  # floats repeat bit for bit, small tensors run fast

SLOPE_TOL = 0.3


def slope(h, err) -> float:
    """The least-squares slope of log(err) against log(h)."""
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


def _vec_lyapunov_gramian(A: np.ndarray, B: np.ndarray, T: float) -> np.ndarray:
    """Sigma_T = 2 int_0^T e^{-As} B B^T e^{-A^T s} ds, independently of lti.transitions (Van Loan
    on the 2d x 2d block matrix): the vectorised Lyapunov ODE Sigma' = -A Sigma - Sigma A^T + 2BB^T,
    vec(Sigma_T) = int_0^T e^{K s} ds vec(2BB^T), K = -(I (x) A + A (x) I), from one d^2 + 1 expm."""
    d = A.shape[0]
    K = -(np.kron(np.eye(d), A) + np.kron(A, np.eye(d)))
    M = np.zeros((d * d + 1, d * d + 1))
    M[:-1, :-1], M[:-1, -1] = K, (2 * B @ B.T).reshape(-1, order="F")
    S = scipy.linalg.expm(M * T)[:-1, -1].reshape(d, d, order="F")
    return (S + S.T) / 2


def test_every_integrator_declares_its_order():
    assert all(name == s.name and s.kind in ("ode", "sde") for name, s in INTEGRATORS.items())
    assert ODE_SCHEMES == ("euler", "heun", "rk4", "dopri5")
    assert all(isinstance(INTEGRATORS[n].order, int) and INTEGRATORS[n].order >= 1 and INTEGRATORS[n].nodes
               for n in ODE_SCHEMES)
    assert [n for n in ODE_SCHEMES if INTEGRATORS[n].pair is not None] == ["dopri5"]
    assert INTEGRATORS["euler_maruyama"].order == 1 and INTEGRATORS["lti_exact"].order == EXACT == math.inf


# ------------------------------------------------------------- the reverse rollout's ODE
# xdot = f(t, x), x in R^3: (x1, x2) a damped rotation (A = -I/2 + J, e^{At} = e^{-t/2} R(t)),
# x3' = -x3^2 cos t (nonlinear and time-dependent: x3(t) = x3(0) / (1 + x3(0) sin t)); the
# control u = x, so the effort is int_0^T |x(t)|^2 dt.
T_ODE = 2.0
A_ROT = np.array([[-0.5, 1.0], [-1.0, -0.5]])
X0_ODE = np.array([[1.0, 0.0, 0.5], [-0.3, 0.8, -0.4], [0.6, -1.2, 0.9]])
ODE_STEPS = (16, 32, 64, 128, 256)  # h = 1/8 .. 1/128: asymptotic for all three schemes


def _ode_field(t: float, x):
    A = torch.as_tensor(A_ROT, dtype=x.dtype)
    v = torch.cat([x[:, :2] @ A.T, -x[:, 2:].square() * math.cos(t)], 1)
    return v, x


def _ode_exact(x0: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """(x(T) (B, 3), effort (B,)) in closed form (the x3 part of the effort by quadrature)."""
    xT = np.concatenate([x0[:, :2] @ scipy.linalg.expm(A_ROT * T).T,
                         x0[:, 2:] / (1 + x0[:, 2:] * math.sin(T))], 1)
    lin = (x0[:, :2] ** 2).sum(1) * (1 - math.exp(-T))  # |e^{At} x0|^2 = e^{-t} |x0|^2
    nonlin = [scipy.integrate.quad(lambda t, c=c: (c / (1 + c * math.sin(t))) ** 2, 0, T,
                                   epsabs=1e-14, epsrel=1e-13)[0] for c in x0[:, 2]]
    return xT, lin + np.array(nonlin)


def _ode_errors(integrator: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(h, end-state error, effort error) of reverse_rollout at each of ODE_STEPS."""
    xT, effort = _ode_exact(X0_ODE, T_ODE)
    hs, ex, ee = [], [], []
    for n in ODE_STEPS:
        x0 = torch.as_tensor(X0_ODE, dtype=torch.float64)
        res = reverse_rollout(_ode_field, x0, uniform_grid(T_ODE, n, T_ODE), integrator=integrator)
        hs.append(T_ODE / n)
        ex.append(np.abs(res.terminal.numpy() - xT).max())
        ee.append(np.abs(res.effort.numpy() - effort).max())
    return np.array(hs), np.array(ex), np.array(ee)


def _check_ode(integrator: str, case, tmp_path) -> None:
    """reverse_rollout with the scheme: its end state and its effort quadrature."""
    h, err_x, err_e = _ode_errors(integrator)
    assert err_x[-1] > 1e3 * np.finfo(np.float64).eps  # the finest grid is still above rounding
    p = INTEGRATORS[integrator].order
    assert abs(slope(h, err_x) - p) <= SLOPE_TOL, (integrator, slope(h, err_x), err_x)
    # the effort int |u|^2 dt is the same scheme on the augmented ODE e' = |u|^2: the same order
    assert abs(slope(h, err_e) - p) <= SLOPE_TOL, (integrator, slope(h, err_e), err_e)


# ------------------------------------------------------- the embedded pairs: local order of both
# A faster damped rotation (x1, x2)' = A (x1, x2), A = [[-1, 3], [-3, -1]], and x3' = -x3^2 cos t as
# above: over one step from (t0, x) the closed form is e^{Ah} (x1, x2) and x3 = c / (1 + c sin t),
# c = x3 / (1 - x3 sin t0). The linear part dominates the local error (its constant is
# e^z - R(z) ~ z^(p+1) / (p+1)! - ..., the scheme's stability polynomial R), which keeps the slope
# asymptotic down to h = 0.2 / 32 for dopri5's fifth-order solution.
A_FAST = np.array([[-1.0, 3.0], [-3.0, -1.0]])
PAIR_STEPS = 0.2 / 2.0 ** np.arange(6)


def _fast_field(t: float, x):
    A = torch.as_tensor(A_FAST, dtype=x.dtype)
    return torch.cat([x[:, :2] @ A.T, -x[:, 2:].square() * math.cos(t)], 1), x


def _fast_exact(x: np.ndarray, t0: float, h: float) -> np.ndarray:
    c = x[:, 2:] / (1 - x[:, 2:] * math.sin(t0))
    return np.concatenate([x[:, :2] @ scipy.linalg.expm(A_FAST * h).T, c / (1 + c * math.sin(t0 + h))], 1)


def _check_pair(integrator: str, case, tmp_path) -> None:
    """One step of the pair from t0 = 0.3 at each h of PAIR_STEPS: the local error of the solution
    it advances with is O(h^(p+1)) and that of the embedded one O(h^(q+1)) (x_new - err); the
    registered fixed step is the first of them, bit for bit."""
    from diffplan.solvers.embedded import embedded_step

    scheme = INTEGRATORS[integrator]
    pair, t0 = scheme.pair, 0.3
    x = torch.as_tensor(X0_ODE, dtype=torch.float64)
    high, low = [], []
    for h in PAIR_STEPS:
        exact = _fast_exact(X0_ODE, t0, h)
        x_new, err, _, k_end = embedded_step(pair, _fast_field, t0, x, h, _fast_field(t0, x))
        high.append(np.abs(x_new.numpy() - exact).max())
        low.append(np.abs((x_new - err).numpy() - exact).max())
        assert torch.equal(scheme.step(_fast_field, t0, x, h)[0], x_new)
        assert torch.equal(k_end[0], _fast_field(t0 + h, x_new)[0])  # FSAL: f at the step's end
    assert high[-1] > 50 * np.finfo(np.float64).eps  # dopri5: 2.2e-14 at the smallest h, above rounding
    assert abs(slope(PAIR_STEPS, high) - (pair.order + 1)) <= SLOPE_TOL, (integrator, slope(PAIR_STEPS, high))
    assert abs(slope(PAIR_STEPS, low) - (pair.order_hat + 1)) <= SLOPE_TOL, (integrator, slope(PAIR_STEPS, low))
    assert scheme.order == pair.order


# ------------------------------------------- Algorithm 1's training rollout (the registry's Euler)
KL_PROBLEM = """
states: [x1, x2, x3]
controls: [u]
dynamics:
  xdot: [-0.5*x1 + x2, -x1 - 0.5*x2, x3**2*u]
domain: {unbounded: true}
target: {gaussian: {mean: [0, 0, 0], cov: 0.1}}
noise: forward
horizon: %r
dt: %r
train: {algorithm: kl}
"""


@dataclass
class _Forward:  # what KLTrainer reads of the forward artifact
    times: np.ndarray
    particles: np.ndarray
    process: str = "isotropic"


def test_kl_training_rollout_is_first_order():
    """The same ODE as above, as the closed loop of a system (drift A (x1, x2), input field
    x3^2 d/dx3) and the policy u = -cos(t_k), stepped by Algorithm 1's rollout (Euler)."""
    from diffplan.stages.train.kl import KLTrainer

    xT, _ = _ode_exact(X0_ODE, T_ODE)
    hs, errs = [], []
    for n in ODE_STEPS:
        p = load_problem_text(KL_PROBLEM % (T_ODE, T_ODE / n))
        fwd = _Forward(np.linspace(0.0, T_ODE, 5), np.zeros((5, 4, 3), dtype=np.float32))
        trainer = KLTrainer(p, compile_system(p), fwd, net=None)
        assert trainer.setup.steps == n and trainer.setup.loss_steps[-1] == n
        dt = trainer.setup.dt
        policy = lambda k, z: torch.full((z.shape[0], 1), -math.cos(k * dt), dtype=z.dtype)  # noqa: E731
        with torch.no_grad():
            end = trainer.rollout(torch.as_tensor(X0_ODE, dtype=torch.float64), policy)[-1]
        hs.append(dt)
        errs.append(np.abs(end.numpy() - xT).max())
    s = slope(hs, errs)
    assert abs(s - INTEGRATORS["euler"].order) <= SLOPE_TOL, (s, errs)


# --------------------------------------------------- the forward SDE: Euler-Maruyama, weak order
# A 2-D Ornstein-Uhlenbeck process, through both Euler-Maruyama processes: with a Gaussian
# p_n = N(mu, P^-1) the isotropic process (Algorithm 1) is dX = -P (X - mu) dt + sqrt(2) dW, and
# the system process of xdot = A x + u (Algorithm 2; constant input fields, no Ito correction)
# is dX = [-A X - P (X - mu)] dt + sqrt(2) dW. Both are dX = -M (X - c) dt + sqrt(2) dW, whose
# law from a Dirac at x0 is N(c + e^{-Mt} (x0 - c), Sigma_t) in closed form.
OU_PROBLEM = """
states: [x, y]
controls: [u, v]
dynamics: {A: [[0, 0.5], [-0.5, 0]], B: [[1, 0], [0, 1]]}
domain: {unbounded: true}
target: {gaussian: {mean: [2, -1], cov: 0}}
noise: {gaussian: {mean: [0.5, 0], cov: [[1, 0.3], [0.3, 0.5]]}}
horizon: 1.0
dt: 0.01
"""
OU_X0 = np.array([2.0, -1.0])
SDE_STEPS = (8, 16, 32, 64, 128)
SDE_PARTICLES = 40_000


def _ou(process: str) -> tuple[np.ndarray, np.ndarray]:
    """(M, c) of the OU process dX = -M (X - c) dt + sqrt(2) dW that `process` is here."""
    P = np.linalg.inv(np.array([[1.0, 0.3], [0.3, 0.5]]))
    mu = np.array([0.5, 0.0])
    M = P if process == "isotropic" else np.array([[0, 0.5], [-0.5, 0]]) + P
    return M, np.linalg.solve(M, P @ mu)


def _weak_error(sde, process: str, n: int, T: float, seed: int) -> float:
    """E|X_T^EM|^2 - E|X_T|^2, by Monte Carlo with common random numbers: each particle also
    takes the exact transition Y <- c + e^{-Mh} (Y - c) + Sigma_h^{1/2} w_k with the normals w_k
    Euler-Maruyama drew (read back from its steps), so Y_T has exactly the law of X_T, and
    mean(|X_T^EM|^2 - |Y_T|^2) is unbiased for the weak error with noise O(h / sqrt(N)), not
    O(1 / sqrt(N))."""
    M, c = _ou(process)
    h = T / n
    Phi = scipy.linalg.expm(-M * h)
    L = np.real(scipy.linalg.sqrtm(_vec_lyapunov_gramian(M, np.eye(2), h)))  # ~ sqrt(2h) I
    Mt, ct, Phit, Lt = (torch.as_tensor(a, dtype=torch.float64) for a in (M, c, Phi, L))
    x0 = torch.as_tensor(OU_X0, dtype=torch.float64).repeat(SDE_PARTICLES, 1)
    state = {"x": x0.clone(), "y": x0.clone()}

    def on_step(k: int, x: torch.Tensor) -> None:
        prev = state["x"]
        w = (x - prev + h * (prev - ct) @ Mt.T) / math.sqrt(2 * h)  # the step's normals
        state["y"] = ct + (state["y"] - ct) @ Phit.T + w @ Lt.T
        state["x"] = x.clone()

    x, _ = euler_maruyama(sde, x0.clone(), n, h, torch.Generator().manual_seed(seed), on_step=on_step)
    return float((x.square().sum(1) - state["y"].square().sum(1)).mean())


def _ou_weak_error_closed_form(process: str, n: int, T: float) -> float:
    """E|X_n^EM|^2 - E|X_T|^2 from the moments: Euler-Maruyama's mean and covariance obey
    m <- m - h M (m - c), C <- (I - hM) C (I - hM)^T + 2h I."""
    M, c = _ou(process)
    h = T / n
    m, C = OU_X0.copy(), np.zeros((2, 2))
    for _ in range(n):
        m, C = m - h * M @ (m - c), (np.eye(2) - h * M) @ C @ (np.eye(2) - h * M).T + 2 * h * np.eye(2)
    mT = c + scipy.linalg.expm(-M * T) @ (OU_X0 - c)
    CT = _vec_lyapunov_gramian(M, np.eye(2), T)
    return float(m @ m + np.trace(C) - mT @ mT - np.trace(CT))


def _check_euler_maruyama(integrator: str, process: str, tmp_path) -> None:
    """The forward SDE of `process` by euler_maruyama: the weak error of E|X_T|^2."""
    p = load_problem_text(OU_PROBLEM, overrides=[f"forward.process={process}"])
    sde = forward_sde(p, compile_system(p), process)
    T = float(p.horizon)
    h = np.array([T / n for n in SDE_STEPS])
    err = np.array([_weak_error(sde, process, n, T, seed=n) for n in SDE_STEPS])
    # the estimates are Euler-Maruyama's bias, not Monte Carlo noise
    bias = np.array([_ou_weak_error_closed_form(process, n, T) for n in SDE_STEPS])
    assert np.allclose(err, bias, rtol=0.1), (err, bias)
    s = slope(h, np.abs(err))
    assert abs(s - INTEGRATORS[integrator].order) <= SLOPE_TOL, (process, s, err)


# -------------------------------------------------------------------- the exact LTI step
LTI_STEPS = (1, 2, 4, 8, 16, 32, 64, 128)
LTI_A = (np.array([[0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1]], dtype=float)  # lti_bistable's
         + np.array([[0.3, 0, 0, 0], [0, 0, -0.5, 0], [0.2, 0, 0.1, 0], [0, 0.4, 0, 0]]))  # made generic
LTI_B = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=float)
LTI_T = 2.0
NOISELESS_LTI = """
states: [x1, x2, x3, x4]
controls: [u1, u2]
dynamics: {A: %s, B: [[0, 0], [0, 0], [0, 0], [0, 0]]}
domain: {unbounded: true}
target: {mixture: [{weight: 0.5, mean: [-1, 0.5, 2, 0], cov: 0}, {weight: 0.5, mean: [1, 0, -0.5, 1], cov: 0}]}
noise: forward
horizon: %r
dt: %r
forward: {particles: 16, snapshots: %d}
train: {algorithm: gramian}
"""


def _check_exact_lti(integrator: str, case, tmp_path) -> None:
    """The lti step, X <- X e^{-Ah}^T + Z psd_sqrt(Sigma_h)^T (Z standard normal), is linear: a
    start N(m, C) stays Gaussian, with m <- e^{-Ah} m and C <- e^{-Ah} C e^{-Ah}^T + L L^T.
    Composed over n = T/h steps this must be the closed form at T to rounding, whatever h: an
    exact step has no order to measure, its error does not fall with h. Then the step itself
    with the noise off (B = 0), where each particle must follow e^{-At} x0, and the stage's loop
    (run_forward) likewise."""
    assert INTEGRATORS[integrator].order == EXACT
    A, B, T = LTI_A, LTI_B, LTI_T
    m0 = np.array([-1.0, 0.5, 2.0, 0.0])
    C0 = np.diag([0.2, 0.1, 0.3, 0.05]) + 0.02
    E = scipy.linalg.expm(-A * T)
    m_ref, C_ref = E @ m0, E @ C0 @ E.T + _vec_lyapunov_gramian(A, B, T)
    errs = []
    for n in LTI_STEPS:
        Phi, S = transition(A, B, T / n)
        L = psd_sqrt(S)
        m, C = m0.copy(), C0.copy()
        for _ in range(n):
            m, C = Phi @ m, Phi @ C @ Phi.T + L @ L.T
        errs.append(max(np.abs(m - m_ref).max() / np.abs(m_ref).max(),
                        np.abs(C - C_ref).max() / np.abs(C_ref).max()))
    assert max(errs) < 1e-11, errs  # relative; a first-order step (I - Ah, 2h BB^T) is ~4e-3 at n = 128

    step = INTEGRATORS[integrator].step
    x0 = torch.as_tensor(np.array([m0, -m0, C0[0]]), dtype=torch.float64)
    errs = []
    for n in LTI_STEPS:
        x = x0.clone()
        for _ in range(n):
            step(A, np.zeros_like(B), x, T / n, torch.Generator().manual_seed(n), batch=2)
        errs.append(np.abs(x.numpy() - x0.numpy() @ E.T).max() / np.abs(x0.numpy() @ E.T).max())
    assert max(errs) < 1e-11, errs

    from diffplan.stages.forward.stage import load_forward, run_forward

    errs = []
    for n in LTI_STEPS[::2]:
        p = load_problem_text(NOISELESS_LTI % (LTI_A.tolist(), T, T / n, n + 1))
        meta = run_forward(p, compile_system(p), tmp_path / str(n), dtype=torch.float64)
        fd = load_forward(tmp_path / str(n), meta)
        assert meta["process"] == "lti" and len(fd.times) == n + 1 and fd.times[-1] == pytest.approx(T)
        x0, xT = np.asarray(fd.particles[0], np.float64), np.asarray(fd.particles[-1], np.float64)
        errs.append(np.abs(xT - x0 @ E.T).max() / np.abs(x0 @ E.T).max())
    assert max(errs) < 1e-6, errs  # the artifact is float32: its rounding, at every step size


# integrator -> (its order test, the problems it is measured on)
ORDER_TESTS = {
    "euler": (_check_ode, [None]),
    "heun": (_check_ode, [None]),
    "rk4": (_check_ode, [None]),
    "dopri5": (_check_pair, [None]),
    "euler_maruyama": (_check_euler_maruyama, ["isotropic", "system"]),  # both forward processes
    "lti_exact": (_check_exact_lti, [None]),
}
CASES = [(name, case) for name in INTEGRATORS for case in ORDER_TESTS.get(name, (None, [None]))[1]]


@pytest.mark.parametrize("integrator, case", CASES, ids=[n if c is None else f"{n}-{c}" for n, c in CASES])
def test_integrator_converges_at_its_declared_order(integrator, case, tmp_path):
    assert integrator in ORDER_TESTS, f"{integrator} is registered without an order test"
    check, _ = ORDER_TESTS[integrator]
    check(integrator, case, tmp_path)
