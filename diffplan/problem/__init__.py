"""The problem model: the YAML reader (located errors, overrides), the options, the expressions."""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    ".loader": ("load_problem", "load_problem_text", "render_init"),
    ".model": ("Problem",),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
