"""Running stages through the cache: the stage registry, the cache, artifact files, size preflight, threads."""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    ".runner": ("Pipeline",),
    ".cache": ("Cache", "CacheError"),
    ".registry": ("STAGES", "Stage"),
    ".threads": ("cpu_threads",),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
