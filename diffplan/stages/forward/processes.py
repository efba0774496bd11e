"""The forward processes (docs/theory.md#the-forward-processes), torch-free: `forward.process`
takes its choices from `PROCESSES`, and `stage.forward_sde` builds the SDE of each."""
from __future__ import annotations

from ...errors import StageError

__all__ = ["PROCESSES", "resolve_process"]

#: name -> whether `forward.process` may name it; lti only follows from train.algorithm: gramian
PROCESSES: dict[str, bool] = {"isotropic": True, "system": True, "lti": False}


def resolve_process(problem) -> str:
    """forward.process, else the process of train.algorithm's entry in `ALGORITHMS`: kl ->
    isotropic (system when train.init is score: the warm start reverses the system process);
    score, kde -> system; gramian -> lti; auto -> lti for an LTI system on R^d, system otherwise."""
    # torch-free, like this module: `status` computes the keys without importing torch
    from ..train.registry import algorithm_of

    if problem.forward.process != "auto":
        return problem.forward.process
    algo = algorithm_of(problem)
    if algo.needs_lti and not problem.dynamics.is_lti:
        raise StageError(f"train.algorithm: {algo.name} needs an LTI system (dynamics {{A, B}} or linear "
                         "expressions); try train.algorithm: score")
    return algo.forward_process(problem.train.init)
