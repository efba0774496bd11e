"""The compiled system: torch and numpy evaluation against values by hand (math module, hand-derived
derivatives and Lie brackets), and torch agreeing with numpy on the shipped problems."""
from __future__ import annotations

import math

import numpy as np
import pytest
import sympy
import torch
from conftest import PROBLEMS, SHIPPED, shipped_ids

from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem, load_problem_text

pytestmark = pytest.mark.usefixtures("one_thread")  # the bit-for-bit comparisons repeat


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
    # by hand at (0.5, 0.7): drift (sin(1) 0.5, 0), g = (sqrt 2, 2^0.7), div g = ln 2 2^0.7 and
    # (Dg) g = (0, ln 2 2^0.7 2^0.7)
    x = torch.tensor([[0.5, 0.7]], dtype=torch.float64)
    assert system.drift(x)[0].tolist() == pytest.approx([math.sin(1) * 0.5, 0.0], rel=1e-15)
    assert system.inputs(x)[0, :, 0].tolist() == pytest.approx([math.sqrt(2), 2 ** 0.7], rel=1e-15)
    assert system.divergence(x).item() == pytest.approx(math.log(2) * 2 ** 0.7, rel=1e-15)
    assert system.stratonovich_correction(x)[0].tolist() == pytest.approx(
        [0.0, math.log(2) * 4 ** 0.7], rel=1e-14)


# ---------------------------------------------------------------- known values, not numpy vs torch
# Each whitelisted function f by Python's math module and its x-derivative by hand, at two
# fixed points. A problem with drift (f, 0) and input fields g = (f, 0), (0, 1) then has, by hand:
# drift = (f, 0), G = [[f, 0], [0, 1]], div g = (df/dx, 0) and (Dg) g = (f df/dx, 0).
_POS = ((0.3, 0.4), (0.7, -0.2))
_SIGNED = ((-0.3, 0.4), (0.7, -0.2))
FUNCTION_POINTS = {  # name: (expression, f(x, y), df/dx(x, y), points)
    "sin": ("sin(x)", lambda x, y: math.sin(x), lambda x, y: math.cos(x), _POS),
    "cos": ("cos(x)", lambda x, y: math.cos(x), lambda x, y: -math.sin(x), _POS),
    "tan": ("tan(x)", lambda x, y: math.tan(x), lambda x, y: 1 / math.cos(x) ** 2, _POS),
    "exp": ("exp(x)", lambda x, y: math.exp(x), lambda x, y: math.exp(x), _POS),
    "log": ("log(x)", lambda x, y: math.log(x), lambda x, y: 1 / x, _POS),
    "sqrt": ("sqrt(x)", lambda x, y: math.sqrt(x), lambda x, y: 0.5 / math.sqrt(x), _POS),
    "tanh": ("tanh(x)", lambda x, y: math.tanh(x), lambda x, y: 1 - math.tanh(x) ** 2, _POS),
    "abs": ("abs(x)", lambda x, y: math.fabs(x), lambda x, y: math.copysign(1.0, x), _SIGNED),
    "sinh": ("sinh(x)", lambda x, y: math.sinh(x), lambda x, y: math.cosh(x), _POS),
    "cosh": ("cosh(x)", lambda x, y: math.cosh(x), lambda x, y: math.sinh(x), _POS),
    "atan": ("atan(x)", lambda x, y: math.atan(x), lambda x, y: 1 / (1 + x * x), _POS),
    "asin": ("asin(x)", lambda x, y: math.asin(x), lambda x, y: 1 / math.sqrt(1 - x * x), _POS),
    "acos": ("acos(x)", lambda x, y: math.acos(x), lambda x, y: -1 / math.sqrt(1 - x * x), _POS),
    # second and fourth quadrants; d/dx atan2(y, x) = -y / (x^2 + y^2)
    "atan2": ("atan2(y, x)", lambda x, y: math.atan2(y, x), lambda x, y: -y / (x * x + y * y), _SIGNED),
    "sign": ("sign(x)", lambda x, y: math.copysign(1.0, x), lambda x, y: 0.0, _SIGNED),
}


def function_problem(expr: str, *, drift: bool = True, field: bool = True):
    return load_problem_text(f"""
states: [x, y]
controls: [u, w]
dynamics:
  drift: ['{expr if drift else 0}', 0]
  inputs: {{u: ['{expr if field else 1}', 0], w: [0, 1]}}
domain: {{box: {{x: [-0.9, 0.9], y: [-0.9, 0.9]}}}}
target: {{gaussian: {{mean: [0, 0], cov: 0.1}}}}
horizon: 1
dt: 0.1
""")


def test_every_whitelisted_function_has_a_known_point():
    from diffplan.problem.expr import FUNCTIONS

    assert set(FUNCTION_POINTS) == set(FUNCTIONS)


# Regressions (once strict xfails): lambdify printed sign(e) as `(0.0 if e == 0 else
# copysign(1, e))`, bypassing the torch namespace, which broke on any batch of more than one row;
# abs in an input field has divergence sign(...), so the same; and d/dx sign(x) = 2 DiracDelta(x),
# which neither namespace defined (it now evaluates to 0, the derivative almost everywhere).
NAMES = sorted(FUNCTION_POINTS)


def _known_values(name, rows):
    expr, f, _, pts = FUNCTION_POINTS[name]
    system = compile_system(function_problem(expr, field=False))
    for pts in ([[p] for p in pts] if rows == "one" else [list(pts)]):
        want = [[f(*p), 0.0] for p in pts]
        x = torch.tensor(pts, dtype=torch.float64)
        np.testing.assert_allclose(system.drift(x).numpy(), want, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(system.numpy_fn(system.g0)(np.array(pts))[:, :, 0], want,
                                   rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(system.drift(x.float()).numpy(), want, rtol=1e-6, atol=1e-7)


def _known_derivatives(name, rows):
    expr, f, df, pts = FUNCTION_POINTS[name]
    system = compile_system(function_problem(expr, drift=False))
    for pts in ([[p] for p in pts] if rows == "one" else [list(pts)]):
        x = torch.tensor(pts, dtype=torch.float64)
        want_G = [[[f(*p), 0.0], [0.0, 1.0]] for p in pts]
        np.testing.assert_allclose(system.inputs(x).numpy(), want_G, rtol=1e-14, atol=1e-15)
        want_div = [[df(*p), 0.0] for p in pts]
        np.testing.assert_allclose(system.divergence(x).numpy(), want_div, rtol=1e-13, atol=1e-15)
        want_corr = [[f(*p) * df(*p), 0.0] for p in pts]
        np.testing.assert_allclose(system.stratonovich_correction(x).numpy(), want_corr, rtol=1e-13,
                                   atol=1e-15)


@pytest.mark.parametrize("name", NAMES)
def test_every_function_evaluates_to_its_known_value(name):
    _known_values(name, "one")  # each point a batch of one row


@pytest.mark.parametrize("name", NAMES)
def test_every_function_evaluates_to_its_known_value_on_a_batch(name):
    _known_values(name, "batch")


@pytest.mark.parametrize("name", NAMES)
def test_every_function_has_its_hand_derived_derivative(name):
    _known_derivatives(name, "one")


@pytest.mark.parametrize("name", NAMES)
def test_every_function_has_its_hand_derived_derivative_on_a_batch(name):
    _known_derivatives(name, "batch")


def test_lie_bracket_of_the_unicycle_is_sin_minus_cos_0():
    # g1 = (cos th, sin th, 0), g2 = (0, 0, 1): Dg2 = 0 and (Dg1) g2 = (-sin th, cos th, 0), so
    # with the documented [f, g] = (Dg) f - (Df) g, [g1, g2] = (sin th, -cos th, 0)
    from diffplan.numerics.symbolic import lie_bracket

    system = compile_system(load_problem(PROBLEMS / "unicycle.yaml"))
    g1, g2 = system.g
    bracket = lie_bracket(g1, g2, system.x)
    for th in (0.0, 0.3, 2.0, -1.2):
        values = [float(e.subs(system.x[2], th)) for e in bracket]
        assert values == pytest.approx([math.sin(th), -math.cos(th), 0.0], abs=1e-15)


def test_lie_bracket_sign_convention_on_linear_fields():
    # f = (y, 0), g = (0, x): (Dg) f = (0, y), (Df) g = (x, 0), so [f, g] = (-x, y) and [g, f] = (x, -y)
    from diffplan.numerics.symbolic import lie_bracket

    xs, ys = sympy.symbols("x y", real=True)
    f, g = sympy.Matrix([ys, 0]), sympy.Matrix([0, xs])
    assert lie_bracket(f, g, (xs, ys)) == sympy.Matrix([-xs, ys])
    assert lie_bracket(g, f, (xs, ys)) == sympy.Matrix([xs, -ys])
    assert lie_bracket(f, f, (xs, ys)) == sympy.zeros(2, 1)


def _unicycle_by_hand(x):
    c, s, z, o = np.cos(x[:, 2]), np.sin(x[:, 2]), np.zeros(len(x)), np.ones(len(x))
    G = np.stack([np.stack([c, s, z], 1), np.stack([z, z, o], 1)], 2)
    return np.zeros_like(x), G, np.zeros((len(x), 2)), np.zeros_like(x)


def _five_d_by_hand(x):
    n = len(x)
    g1 = np.stack([np.ones(n), np.zeros(n), x[:, 1], x[:, 2], x[:, 3]], 1)
    g2 = np.tile([0.0, 1.0, 0.0, 0.0, 0.0], (n, 1))
    corr = np.stack([np.zeros(n)] * 3 + [x[:, 1], x[:, 2]], 1)  # (Dg1) g1 = (0, 0, 0, x2, x3)
    return np.zeros_like(x), np.stack([g1, g2], 2), np.zeros((n, 2)), corr


def _lti_by_hand(x):  # the paper's (A, B), written out again
    A = np.array([[0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1]], dtype=float)
    B = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=float)
    return x @ A.T, np.broadcast_to(B, (len(x), 4, 2)), np.zeros((len(x), 2)), np.zeros_like(x)


def _oscillator_by_hand(x):  # problems/unstable_oscillator.yaml: eigenvalues 0.1 +- i, force on q
    A = np.array([[0.1, 1.0], [-1.0, 0.1]])
    B = np.array([[0.0], [1.0]])
    return x @ A.T, np.broadcast_to(B, (len(x), 2, 1)), np.zeros((len(x), 1)), np.zeros_like(x)


def _plane_by_hand(x):  # problems/plane_box.yaml: xdot = u
    return np.zeros_like(x), np.broadcast_to(np.eye(2), (len(x), 2, 2)), np.zeros((len(x), 2)), np.zeros_like(x)


def _car_by_hand(x):  # problems/car.yaml: g_v = (cos th, sin th, tan(phi) / L, 0), g_w = (0, 0, 0, 1), L = 0.5
    n, th, phi = len(x), x[:, 2], x[:, 3]
    z, o = np.zeros(n), np.ones(n)
    G = np.stack([np.stack([np.cos(th), np.sin(th), np.tan(phi) / 0.5, z], 1), np.stack([z, z, z, o], 1)], 2)
    # both fields divergence-free; (Dg_v) g_v = d g_v / d theta * tan(phi) / L, g_w constant
    corr = np.stack([-np.sin(th) * np.tan(phi) / 0.5, np.cos(th) * np.tan(phi) / 0.5, z, z], 1)
    return np.zeros_like(x), G, np.zeros((n, 2)), corr


HAND_FIELDS = {"car": _car_by_hand, "plane_box": _plane_by_hand, "room": _plane_by_hand,
               "unicycle": _unicycle_by_hand,
               "unicycle_obstacles": _unicycle_by_hand,
               "five_d_bilinear": _five_d_by_hand, "lti_bistable": _lti_by_hand,
               "unstable_oscillator": _oscillator_by_hand}


@pytest.mark.parametrize("path", SHIPPED, ids=shipped_ids())
def test_shipped_fields_match_hand_written_ones(path):
    assert path.stem in HAND_FIELDS, f"write the fields of {path.name} out by hand in HAND_FIELDS"
    problem = load_problem(path)
    system = compile_system(problem)
    pts = points(problem, 32, seed=4)
    x = torch.tensor(pts, dtype=torch.float64)
    drift, G, div, corr = HAND_FIELDS[path.stem](pts)
    for got, want in ((system.drift(x), drift), (system.inputs(x), G), (system.divergence(x), div),
                      (system.stratonovich_correction(x), corr)):
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-14, atol=1e-14)


ABS_FIELD = """
description: xdot = u on [-1, 1]^2 with abs(x) in an input field (its divergence has sign(x)).
states: [x, y]
controls: [u1, u2]
dynamics:
  inputs:
    u1: ['1 + 0.5*abs(x)', 0]
    u2: [0, 1]
domain:
  box: {x: [-1, 1], y: [-1, 1]}
target: {gaussian: {mean: [0, 0], cov: 0.05}}
horizon: 1.0
dt: 0.05
forward: {particles: 200, snapshots: 5}
train: {algorithm: kde}
rollout: {particles: 200, steps: 20}
"""


def test_forward_stage_runs_with_abs_in_an_input_field(tmp_path):
    # the system process's drift holds div g_1 = 0.5 sign(x) and (Dg_1) g_1 = 0.5 (1 + 0.5 |x|) sign(x),
    # evaluated on a batch of 100 particles (this crashed: `Boolean value of Tensor ... ambiguous`)
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline

    path = tmp_path / "abs_field.yaml"
    path.write_text(ABS_FIELD)
    problem = load_problem(path, ["forward.particles=100", "forward.snapshots=2"])
    art = Pipeline(problem, cache=Cache(tmp_path / "cache")).get("forward")
    particles = np.load(art.path / "particles.npy")
    assert particles.shape == (2, 100, 2)
    assert np.isfinite(particles).all() and (np.abs(particles) <= 1.0 + 1e-6).all()
    system = compile_system(problem)
    x = torch.tensor([[-0.5, 0.0], [0.0, 0.1], [0.5, 0.2]], dtype=torch.float64)
    torch.testing.assert_close(system.divergence(x)[:, 0], torch.tensor([-0.5, 0.0, 0.5], dtype=torch.float64))
