"""The training algorithms: one `Algorithm` per `train.algorithm` name, owning everything the
other stages decide per algorithm (docs/theory.md#the-forward-processes for the processes).

Torch-free: `problem/options.py` takes the option's choices and the `train.<algorithm>` blocks
from `ALGORITHMS`, so an entry names its functions as "module:function" (relative to
`diffplan`), imported when first called.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import import_module
from typing import Callable

__all__ = ["Algorithm", "ALGORITHMS", "KL_DEPTH", "resolve_algorithm", "algorithm_of"]


@lru_cache(maxsize=None)
def _function(ref: str) -> Callable:
    module, name = ref.split(":")
    return getattr(import_module(f"diffplan.{module}"), name)


@dataclass(frozen=True)
class Algorithm:
    name: str
    process: str  # the forward process it reverses, when forward.process is auto
    trainer: str  # (problem, system, forward, out, device, resume) -> meta
    loader: str  # (dir, meta, problem, system, forward, device) -> the Controller the artifact holds
    guarded: bool  # a learned law: with obstacles it comes with an ObstacleGuard
    handover: bool  # rollout.handover > 0 blends it into the KDE field where p^f is low
    estimate: str | None  # (problem) -> the train stage's `sizes.Estimate` (None: nothing large)
    needs_lti: bool = False  # the closed form: refused for a system that is not LTI
    # its law reverses the forward path, so p^c_t should stay on p^f_{T-t} at every time (the rollout's
    # forward-cloud check judges every snapshot); False: it fits densities at its loss's times (only the end judged)
    follows_forward: bool = True
    warm_start: bool = False  # train.init: score starts it from the score network (and its process)
    score_targets: bool = False  # its law comes from KDE scores of the forward snapshots (Algorithm 2)
    trains_bounded: bool = False  # its training sees the saturated inputs (bounded controls are key material)

    def train(self, problem, system, forward, out, device: str, resume, **extra) -> dict:
        return _function(self.trainer)(problem, system, forward, out, device, resume, **extra)

    def load(self, dir, meta: dict, problem, system, forward, device: str):
        return _function(self.loader)(dir, meta, problem, system, forward, device)

    def size(self, problem):
        return _function(self.estimate)(problem) if self.estimate else None

    def forward_process(self, init: str) -> str:
        """The forward process this algorithm reverses, given train.init."""
        return ALGORITHMS["score"].process if self.warm_start and init == "score" else self.process


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (
    Algorithm("score", "system", "stages.train.score:train_score", "stages.train.stage:load_network",
              guarded=True, handover=True, estimate="pipeline.sizes:kde_targets", score_targets=True),
    Algorithm("kl", "isotropic", "stages.train.kl:train_kl", "stages.train.stage:load_network",
              guarded=True, handover=True, estimate="pipeline.sizes:backprop_rollout", warm_start=True,
              follows_forward=False, trains_bounded=True),
    Algorithm("gramian", "lti", "stages.train.gramian:train_gramian", "stages.train.stage:load_gramian",
              guarded=False, handover=False, estimate=None, needs_lti=True),
    Algorithm("kde", "system", "stages.train.kde_control:train_kde", "stages.train.stage:load_kde",
              guarded=True, handover=False, estimate="pipeline.sizes:kde_targets", score_targets=True),
)}


#: `train.algorithm: auto` picks Algorithm 1 from the score network (kl, train.init score) for a driftless
#: system whose input fields span every direction only with Lie brackets of this depth or more
KL_DEPTH = 3


def resolve_algorithm(algorithm: str, closed_form: bool, depth=None) -> str:
    """train.algorithm, with auto -> gramian where the LTI closed form applies (LTI on R^d, no
    obstacles: `Problem.closed_form`); kl where `depth` (a callable giving the bracket depth of a
    driftless system, `problem.auto.bracket_depth`, or None: not asked) is `KL_DEPTH` or more;
    else score."""
    if algorithm == "auto":
        if closed_form:
            return "gramian"
        k = depth() if callable(depth) else depth
        return "kl" if k is not None and k >= KL_DEPTH else "score"
    return algorithm


def algorithm_of(problem) -> Algorithm:
    """The registry entry of the problem's (resolved) train.algorithm."""
    return ALGORITHMS[resolve_algorithm(problem.train.algorithm, problem.closed_form)]

