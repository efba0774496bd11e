"""Stage `check`: controllability (Lie brackets or Kalman rank) and the non-characteristic boundary."""
from __future__ import annotations

from ..._lazy import lazy_exports

_EXPORTS = {
    ".stage": ("run_check", "check_exit_code"),
    ".render": ("render_check", "check_summary"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
