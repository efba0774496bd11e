"""Time grids (docs/theory.md#the-reverse-rollout): the rollout's `uniform` and `dense_end`
(refined towards T, where a Dirac-like target's score grows like 1/(T - t)), and the forward
snapshots' `dense_start` levels (the same grid, mirrored)."""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import StageError

__all__ = ["uniform_grid", "dense_end_grid", "GRIDS", "dense_start_levels"]


def uniform_grid(t_end: float, steps: int, horizon: float) -> np.ndarray:
    return np.linspace(0.0, t_end, steps + 1)


def dense_end_grid(t_end: float, steps: int, horizon: float) -> np.ndarray:
    """Equal steps of F(s) = s/T + log(s/eps)/log(T/eps) in s = T - t, from s = T to s = eps.

    Far from T the first term dominates (uniform steps), near T the second
    (a geometric grid, steps proportional to T - t), each taking about half the steps.
    """
    eps = horizon - t_end
    if not eps > 0:
        raise StageError(f"rollout.grid=dense_end needs rollout.eps > 0 (it refines towards T - eps), "
                         f"got eps={eps}: try --set rollout.eps=1e-3")
    T = horizon
    s = np.unique(np.concatenate([np.geomspace(eps, T, 20001), np.linspace(eps, T, 20001)]))
    F = s / T + np.log(s / eps) / np.log(T / eps)
    levels = np.linspace(F[-1], F[0], steps + 1)  # s from T down to eps
    grid = T - np.interp(levels, F, s)
    grid[0], grid[-1] = 0.0, t_end
    return grid


# rollout.grid -> (t_end, steps, horizon) -> the steps + 1 times from 0 to t_end
GRIDS: dict[str, Callable[[float, int, float], np.ndarray]] = {
    "uniform": uniform_grid, "dense_end": dense_end_grid,
}


def dense_start_levels(n: int, K: int) -> np.ndarray:
    """K grid levels in [0, n], 0 and n included: 0, then K - 1 at equal steps of
    F(s) = s/n + log(s)/log(n) from s = 1 to n. Far from 0 the first term dominates (uniform
    steps), near 0 the second (geometric, steps proportional to s), each taking about half:
    the rollout's `dense_end` grid, mirrored, with eps one grid step.

    The forward marginals change fastest near t = 0, where the reverse flow does its last and
    largest contraction. On the obstacle unicycle the `kde` controller's energy ratio (x, y) was
    0.034 with 50 uniform snapshots, 0.024 with 50 of these (0.020 at 4 substeps, as with 200
    uniform ones at 4 substeps).
    """
    if n <= 1 or K <= 2:
        return np.linspace(0, n, K)
    return np.concatenate([[0.0], (n - dense_end_grid(n - 1.0, K - 2, float(n)))[::-1]])
