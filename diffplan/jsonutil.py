"""JSON in one place: values for artifact files, the canonical form of cache keys, the CLI's output.

`jsonable` turns numpy scalars and arrays into plain Python values and NaN/inf
into None (null), so that a shell `jq` (strict JSON) reads every file the
stages write. `canonical_json` is the byte-exact text a cache key hashes.
`dumps` is what `--json` commands print. Only numpy is imported here, so that
any module may use it.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["jsonable", "canonical_json", "dumps"]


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


def canonical_json(obj: Any) -> str:
    """Sorted keys, no whitespace, ASCII: equal content gives equal text (and an equal cache key)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True)


def dumps(obj: Any) -> str:
    """Indented JSON for stdout; numpy values and paths become plain values."""
    return json.dumps(obj, indent=2, sort_keys=False, default=_plain, allow_nan=True)


def _plain(o: Any) -> Any:
    if isinstance(o, (np.generic, np.ndarray)):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
