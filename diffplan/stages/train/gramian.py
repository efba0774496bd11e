"""LTI (`gramian`): pi(t, x) = B^T grad log p^f_{T-t}(x) from the closed-form forward law."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ...errors import StageError
from .controller import Controller

__all__ = ["GramianController", "train_gramian"]


class GramianController(Controller):
    """LTI: pi(t, x) = B^T grad log p^f_{T-t}(x), the exact closed-form score
    (docs/theory.md#lti-systems-in-closed-form).

    The law memoises its per-time pieces (e^{-A tau}, Sigma_tau, precisions) by tau = T - t;
    `prepare(times)` computes them for a whole rollout grid in one batch beforehand (the
    rollout stage calls it with every time its integrator will ask for). Either way each
    call reuses them: the values are those of the uncached closed form.
    """

    algorithm = "gramian"

    def __init__(self, law, B: np.ndarray, horizon: float):
        self.law, self.horizon = law, float(horizon)
        self.B = torch.as_tensor(np.asarray(B, dtype=np.float64))

    def prepare(self, times) -> None:
        """Precompute the law's pieces at tau = T - t for every controlled time t in `times`."""
        ts = np.asarray(times, dtype=np.float64).reshape(-1)
        if self.design is not None and self.design.stretch != 1.0:  # the law's own times
            ts = np.array([self.design.time(t) for t in ts])
        taus = [self.horizon - float(t) for t in ts]
        self.law.precompute([tau for tau in taus if tau > 0])  # tau <= 0 raises when evaluated

    def evaluate(self, t, x):
        try:
            s = torch.as_tensor(self.law.score(self.horizon - t, x.double()), dtype=torch.float64)
        except ValueError as err:  # tau = 0 with a Dirac target: the score does not exist
            raise StageError(f"gramian controller at t = {t:g}: {err}; stop short of T "
                             "(rollout.eps > 0)") from err
        return (s.to(x.device) @ self.B.to(x.device)).to(x.dtype)


def train_gramian(problem, system, forward, out: Path, device: str, resume: Path | None) -> dict:
    if not problem.dynamics.is_lti:
        raise StageError("train.algorithm: gramian needs a linear system (dynamics given by A, B or "
                         "affine expressions); try train.algorithm=score")
    law = forward.lti_law() if hasattr(forward, "lti_law") else None
    if law is None:
        raise StageError("train.algorithm: gramian needs the forward stage's closed-form LTI law "
                         "(forward.process must give it); rerun `diffplan forward`")
    return {"time_map": {"horizon": float(problem.horizon),
                         "controller": "pi(t, x) = B^T grad log p^f_{T-t}(x) (closed form)"},
            "history": []}
