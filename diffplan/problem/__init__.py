"""The problem model: the YAML reader (located errors, overrides), the options, the expressions, `init`."""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    ".loader": ("load_problem", "load_problem_text"),
    ".model": ("Problem",),
    ".writer": ("render_init",),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
