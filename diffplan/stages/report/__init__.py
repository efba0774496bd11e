"""Stage `report`: the HTML or Markdown report (figures, metrics, settings)."""
from __future__ import annotations

from ..._lazy import lazy_exports

_EXPORTS = {
    ".stage": ("build_report", "ReportInputs"),
    ".render": ("summary_table",),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
