"""The compiled system: batched torch evaluation agrees with numpy on the same expressions."""
from __future__ import annotations

import numpy as np
import pytest
import sympy
import torch

from conftest import PROBLEMS, SHIPPED, shipped_ids
from diffplan.loader import load_problem, load_problem_text
from diffplan.system import compile_system


def points(problem, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if problem.domain.bounded:
        return rng.uniform(problem.domain.lower, problem.domain.upper, size=(n, problem.d))
    return rng.normal(scale=3.0, size=(n, problem.d))


def check_agrees(system, pts: np.ndarray) -> None:
    x = torch.tensor(pts, dtype=torch.float64)
    div_row = sympy.Matrix([list(system.divergences)])
    cases = [
        (system.drift(x), system.numpy_fn(system.g0)(pts)[:, :, 0], (len(pts), system.d)),
        (system.inputs(x), system.numpy_fn(system.G)(pts), (len(pts), system.d, system.m)),
        (system.divergence(x), system.numpy_fn(div_row)(pts)[:, 0, :], (len(pts), system.m)),
        (system.stratonovich_correction(x), system.numpy_fn(system.correction)(pts)[:, :, 0],
         (len(pts), system.d)),
    ]
    for got, want, shape in cases:
        assert got.dtype == torch.float64 and tuple(got.shape) == shape
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", SHIPPED, ids=shipped_ids())
def test_torch_agrees_with_numpy(path):
    problem = load_problem(path)
    check_agrees(compile_system(problem), points(problem, 64, seed=0))


@pytest.mark.parametrize("path", SHIPPED, ids=shipped_ids())
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_x_and_constants_broadcast(path, dtype):
    problem = load_problem(path)
    system = compile_system(problem)
    x = torch.tensor(points(problem, 7, seed=1), dtype=dtype)
    for out in (system.drift(x), system.inputs(x), system.divergence(x),
                system.stratonovich_correction(x)):
        assert out.dtype == dtype and out.shape[0] == 7
    u = torch.ones(7, problem.m, dtype=dtype)
    assert system.velocity(x, u).shape == (7, problem.d)


def test_unicycle_known_fields():
    system = compile_system(load_problem(PROBLEMS / "unicycle.yaml"))
    th = torch.tensor([0.0, np.pi / 2, 1.0], dtype=torch.float64)
    x = torch.stack([torch.zeros(3), torch.ones(3), th.float()], 1).double()
    x[:, 2] = th
    G = system.inputs(x)
    expected = torch.stack([torch.stack([th.cos(), th.sin(), torch.zeros(3)], 1),
                            torch.tensor([[0.0, 0.0, 1.0]]).expand(3, 3).double()], 2)
    torch.testing.assert_close(G, expected)
    assert torch.equal(system.drift(x), torch.zeros(3, 3, dtype=torch.float64))
    assert torch.equal(system.divergence(x), torch.zeros(3, 2, dtype=torch.float64))
    assert torch.equal(system.stratonovich_correction(x), torch.zeros(3, 3, dtype=torch.float64))


def test_five_d_correction_is_0_0_0_x2_x3():
    system = compile_system(load_problem(PROBLEMS / "five_d_bilinear.yaml"))
    x1, x2, x3, x4, x5 = system.x
    assert system.correction == sympy.Matrix([0, 0, 0, x2, x3])
    x = torch.randn(16, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    want = torch.zeros_like(x)
    want[:, 3], want[:, 4] = x[:, 1], x[:, 2]
    torch.testing.assert_close(system.stratonovich_correction(x), want)


def test_lti_drift_is_A_x():
    problem = load_problem(PROBLEMS / "lti_bistable.yaml")
    system = compile_system(problem)
    x = torch.randn(9, 4, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    A = torch.tensor(problem.dynamics.A, dtype=torch.float64)
    B = torch.tensor(problem.dynamics.B, dtype=torch.float64)
    torch.testing.assert_close(system.drift(x), x @ A.T)
    torch.testing.assert_close(system.inputs(x), B.expand(9, 4, 2))


def test_constant_function_values_compile():
    # sqrt(2) and the log(2) in d/dy 2**y are sympy constants, not tensors: they must still evaluate.
    problem = load_problem_text("""
states: [x, y]
controls: [u]
dynamics: {drift: [sin(1)*x, 0], inputs: {u: [sqrt(2), 2**y]}}
domain: {box: {x: [-1, 1], y: [-1, 1]}}
target: {gaussian: {mean: [0, 0], cov: 0.1}}
horizon: 1
dt: 0.1
""")
    system = compile_system(problem)
    check_agrees(system, points(problem, 16, seed=3))
    x = torch.zeros(2, 2, dtype=torch.float64)
    torch.testing.assert_close(system.divergence(x), torch.full((2, 1), np.log(2), dtype=torch.float64))
