"""Shared test helpers: repository paths and a fixture that loads problem text from a file."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"  # the shipped problems

# A kinematic car with steering (L = 0.5), the textbook system whose input fields span every direction
# only with Lie brackets of depth 3
CAR = """
states: [x, y, theta, phi]
controls: [v, w]
dynamics: {inputs: {v: [cos(theta), sin(theta), 2 * tan(phi), 0], w: [0, 0, 0, 1]}}
domain: {box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi], phi: [-0.6, 0.6]}, periodic: [theta]}
target: {gaussian: {mean: [0, 0, 0, 0], cov: [0.2, 0.2, 0.2, 0.02]}}
horizon: 5.0
dt: 0.05
"""
# the unicycle on the same box: depth 2
UNICYCLE = """
states: [x, y, theta]
controls: [v, w]
dynamics: {inputs: {v: [cos(theta), sin(theta), 0], w: [0, 0, 1]}}
domain: {box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}, periodic: [theta]}
target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}
horizon: 5.0
dt: 0.05
"""
TEST_PROBLEMS = ROOT / "tests" / "problems"  # small problems for tests
SHIPPED = sorted(PROBLEMS.glob("*.yaml"))


def pytest_configure(config):
    # Under pytest-xdist (`-n auto`: one worker per core) each worker computes on one thread:
    # n workers with torch's default of n threads each oversubscribe the cores, and torch's
    # spinning threads then run some tests 10x slower. The subprocesses the tests start inherit it.
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["OMP_NUM_THREADS"] = "1"
        import torch

        torch.set_num_threads(1)


def shipped_ids() -> list[str]:
    return [p.stem for p in SHIPPED]


@pytest.fixture(scope="module")
def one_thread():
    """Torch on one thread for a module: small tensors run faster, and floats repeat bit for bit.
    Use with `pytestmark = pytest.mark.usefixtures("one_thread")`."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def load_text(tmp_path):
    """load_text(text, overrides=(), name="problem.yaml") -> Problem, via a file in tmp_path."""
    from diffplan.problem.loader import load_problem

    def load(text: str, overrides=(), name: str = "problem.yaml"):
        path = tmp_path / name
        path.write_text(text)
        return load_problem(path, overrides)

    return load
