"""Stage `rollout`: the learned feedback applied to fresh particles, and the metrics against the target."""
from __future__ import annotations

from ..._lazy import lazy_exports

_EXPORTS = {
    ".stage": ("run_rollout", "load_rollout", "reverse_rollout", "RolloutData"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
