"""Stage `robustness`: the law on perturbed plants, each perturbation from none to where it breaks
(docs/theory.md#robustness)."""
from __future__ import annotations

from ..._lazy import lazy_exports

_EXPORTS = {
    ".stage": ("run_robustness", "robustness_table"),
    ".perturb": ("Perturbation", "perturbed_rollout"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
