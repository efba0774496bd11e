"""What every training algorithm shares: artifact names, seeded random streams, the network
configuration, and small problem-derived helpers."""
from __future__ import annotations

import math

import torch

from ...numerics.nets import NetConfig

__all__ = ["WEIGHTS", "CHECKPOINT", "TRAIN_STATE", "TARGETS", "FORMAT"]

WEIGHTS = "weights.pt"
CHECKPOINT = "checkpoint.pt"
TRAIN_STATE = "train_state.json"
TARGETS = "targets.npy"
FORMAT = 1


def _geometry(problem):
    from ...geometry.free_set import Geometry

    return Geometry.from_problem(problem)


def _noise(problem, geometry):
    from ...numerics.distributions.laws import noise_distribution

    return noise_distribution(problem, geometry)


def _subtracts_noise_score(problem) -> bool:
    """Algorithm 2's -grad_c log p_n term: the forward drift carries v_i = div g_i + Y_i log p_n
    whenever p_n is known (with or without g0), so the reverse subtracts Y_i log p_n back.
    With `noise: forward` there is no p_n and pi_i = Y_i log p^f_{T-t} alone
    (docs/theory.md#why-the-reverse-feedback-works)."""
    return problem.noise.has_density


def _kde_walls(problem):
    """(lower, upper, obstacles): the box and the obstacles the KDE scores are renormalised at
    (`train.walls: renormalize`; `domain`: the box alone; docs/theory.md#kde-near-the-walls; an unbounded
    domain's box is infinite), or None."""
    walls = problem.train.walls
    obstacles = tuple(problem.obstacles) if walls == "renormalize" else ()  # `domain`: the domain's walls only
    if walls not in ("renormalize", "domain") or not (problem.domain.bounded or obstacles):
        return None
    if problem.domain.bounded:
        return problem.domain.lower, problem.domain.upper, obstacles
    return [-math.inf] * problem.d, [math.inf] * problem.d, obstacles


def _generator(seed: int, stream: int, epoch: int = 0) -> torch.Generator:
    """An independent, reproducible stream per (seed, purpose, epoch): resuming needs no RNG state."""
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + stream * 7919 + epoch) % (2**63))


def _net_config(problem, opts, out: int, time_scale: float, particles) -> NetConfig:
    return NetConfig.for_problem(problem, out=out, hidden=opts.hidden, activation=opts.activation,
                                 time_features=opts.time_features, time_scale=time_scale, particles=particles)
