"""The five stages, one subpackage each: check, forward, train, rollout, report."""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    ".check.stage": ("run_check",),
    ".forward.stage": ("run_forward", "load_forward"),
    ".train.stage": ("run_train", "load_controller"),
    ".rollout.stage": ("run_rollout", "load_rollout"),
    ".report.stage": ("build_report",),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
