"""What a stage will allocate, estimated before it allocates, and a refusal when the machine cannot.

The estimates are lower bounds on the dominant arrays of each stage (so a size
that fits is never refused; what is refused cannot fit):

| stage | memory | disk (the artifact) |
|---|---|---|
| forward | N x d x 32 bytes: the particles in float64 while drawn, in float32 while stepped, and a step's temporaries | K x N x d x 4 bytes (particles.npy) |
| train, `score`/`kde` | K x (n + M) x (d + m) x 8 bytes (the score targets, the training inputs) + one KDE kernel block (train.kde_memory_mb) | K x (n + M) x m x 4 bytes (targets.npy, float32) |
| train, `kl` | P x S x d x 4 x 4 bytes: every step of a rollout kept for backpropagation | - |
| rollout | R x d x 8 x (k + 4) bytes: the particles, the snapshots and temporaries | R x d x 4 x k bytes |

N = forward.particles, K = forward.snapshots, d states, m controls,
n = train.fit_particles (or N), M = train.extra_queries, P = train.particles,
S = the rollout steps, R = rollout.particles, k = rollout.snapshots.
"""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..errors import SizeError
from ..problem.model import Problem
from ..stages.train.registry import algorithm_of

__all__ = [
    "Estimate", "estimate", "kde_targets", "backprop_rollout", "available_memory", "free_disk", "preflight",
]


@dataclass(frozen=True)
class Estimate:
    memory: int  # bytes
    disk: int  # bytes
    option: str  # the option that sets the size
    formula: str  # how the figure is made, for the message


def _gb(n: float) -> str:
    return f"{n / 1e9:.3g} GB" if n >= 1e8 else f"{n / 1e6:.3g} MB"


def estimate(stage: str, problem: Problem) -> Estimate | None:
    d, f, r = problem.d, problem.forward, problem.rollout
    if stage == "forward":
        N, K = f.particles, f.snapshots
        return Estimate(N * d * 32, K * N * d * 4, "forward.particles",
                        f"{N} particles x {d} states (and {K} snapshots on disk)")
    if stage == "train":
        return algorithm_of(problem).size(problem)
    if stage == "rollout":
        R, k = r.particles, r.snapshots
        return Estimate(R * d * 8 * (k + 4), R * d * 4 * k, "rollout.particles",
                        f"{R} particles x {d} states x {k} snapshots")
    return None


def kde_targets(problem: Problem) -> Estimate:
    """score, kde: the KDE score at every snapshot, on the fitted particles and extra queries."""
    d, m = problem.d, len(problem.controls)
    f, t = problem.forward, problem.train
    N, K = f.particles, f.snapshots
    n = min(t.fit_particles or N, N)
    M = t.extra_queries
    return Estimate(K * (n + M) * (d + m) * 8 + int(t.kde_memory_mb * 1e6), K * (n + M) * m * 4,
                    "train.fit_particles" if t.fit_particles else "forward.particles",
                    f"{K} snapshots x ({n} fitted particles + {M} extra queries) and a "
                    f"{t.kde_memory_mb:g} MB KDE block (train.kde_memory_mb)")


def backprop_rollout(problem: Problem) -> Estimate:
    """kl: the rollout's states, kept for backpropagation."""
    d, t, r = problem.d, problem.train, problem.rollout
    steps = r.steps or max(1, round(problem.horizon / problem.dt))
    return Estimate(t.particles * steps * d * 16, 0, "train.particles",
                    f"{t.particles} particles x {steps} steps x {d} states, kept for backpropagation")


def available_memory() -> int | None:
    """MemAvailable on Linux (what can be allocated without swapping), else the physical pages free."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return None


def free_disk(path: Path) -> int | None:
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:  # pragma: no cover
        return None


def preflight(stage: str, problem: Problem, cache_root: Path, *,
              memory: int | None = None, disk: int | None = None) -> Estimate | None:
    """Raise `SizeError` (exit 2) when the stage's estimate exceeds the memory or disk at hand.

    `memory` / `disk`: what is available (default: measured now).
    """
    est = estimate(stage, problem)
    if est is None:
        return None
    memory = available_memory() if memory is None else memory
    disk = free_disk(cache_root) if disk is None else disk
    if memory is not None and est.memory > memory:
        raise SizeError(f"{stage}: {est.option} is too large for this machine: {est.formula} need at least "
                        f"{_gb(est.memory)} of memory, and {_gb(memory)} is available; lower {est.option}")
    if disk is not None and est.disk > disk:
        raise SizeError(f"{stage}: {est.option} is too large for the cache's disk: {est.formula} need at least "
                        f"{_gb(est.disk)} on disk, and {cache_root} has {_gb(disk)} free; lower "
                        f"{est.option}, or pass --cache-dir a folder on a larger disk")
    return est
