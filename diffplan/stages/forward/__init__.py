"""Stage `forward`: the forward diffusion from the target, its recorded marginals."""
from __future__ import annotations

from ..._lazy import lazy_exports

_EXPORTS = {
    ".stage": ("run_forward", "load_forward", "ForwardData", "resolve_process"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
