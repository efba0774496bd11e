"""JSON-able values for artifact metadata and metrics files.

`jsonable` turns numpy scalars and arrays into plain Python values and NaN/inf
into None (null), so that a shell `jq` (strict JSON) reads every file the
stages write. Only numpy is imported here, so that any module may use it.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np


def jsonable(v: Any) -> Any:
    """Dicts (keys as str), lists, tuples and arrays recursively; floats finite or None; numpy ints int.

    Anything else (str, bool, int, None, ...) is returned as it is.
    """
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [jsonable(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, np.integer):
        return int(v)
    return v
