"""The forward processes (docs/theory.md#the-forward-processes), torch-free: `forward.process`
takes its choices from `PROCESSES`, and `stage.forward_sde` builds the SDE of each."""
from __future__ import annotations

__all__ = ["PROCESSES"]

#: name -> whether `forward.process` may name it; lti only follows from train.algorithm: gramian
PROCESSES: dict[str, bool] = {"isotropic": True, "system": True, "lti": False}
