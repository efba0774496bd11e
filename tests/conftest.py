"""Shared test helpers: repository paths and a fixture that loads problem text from a file."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"  # the shipped problems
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
