"""Where the particles may be: the obstacle shapes, the free set (domain minus obstacles), the reflections."""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    ".shapes": ("Ball", "Box", "SHAPES"),
    ".free_set": ("Geometry",),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
