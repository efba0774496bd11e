"""Numerical building blocks the stages share: the compiled system, LTI formulas, KDE, networks, metrics."""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    ".system": ("compile_system", "CompiledSystem"),
    ".kde": ("GaussianKDE", "nonholonomic_score"),
    ".lti": ("LTIForwardLaw", "gramian", "psd_sqrt"),
    ".nets": ("MLP", "NetConfig"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
