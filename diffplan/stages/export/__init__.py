"""`diffplan export`: the feedback law as an ONNX or torch.export file, checked against the
in-process law (docs/export.md).

Modules: `law` (the law as a torch module of batched (t, x): the networks with their scaling and
time embedding, the gramian law's time table, the obstacle guard), `formats` (`FORMATS`: how a
traced law is written as onnx or a `.pt2` and run back), `parity` (the pointwise and rollout
checks) and `stage` (`export_law`, the sidecar).
"""
from __future__ import annotations

from ..._lazy import lazy_exports

_EXPORTS = {
    ".stage": ("export_law", "sidecar_path", "ParityFailed"),
    ".formats": ("FORMATS",),
    ".law": ("exportable_law",),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
