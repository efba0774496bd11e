"""Shared test helpers: repository paths and a fixture that loads problem text from a file."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"  # the shipped problems
TEST_PROBLEMS = ROOT / "tests" / "problems"  # small problems for tests
SHIPPED = sorted(PROBLEMS.glob("*.yaml"))


def shipped_ids() -> list[str]:
    return [p.stem for p in SHIPPED]


@pytest.fixture
def load_text(tmp_path):
    """load_text(text, overrides=(), name="problem.yaml") -> Problem, via a file in tmp_path."""
    from diffplan.loader import load_problem

    def load(text: str, overrides=(), name: str = "problem.yaml"):
        path = tmp_path / name
        path.write_text(text)
        return load_problem(path, overrides)

    return load
