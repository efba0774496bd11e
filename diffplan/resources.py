"""Files shipped with diffplan (Jinja2 templates)."""
from __future__ import annotations

from pathlib import Path


def template_dir(required: str) -> Path:
    """templates/ inside the package (installed) or at the repository root (checkout).

    `required` is a template file that must be there (so a stale folder is not picked).
    """
    here = Path(__file__).resolve().parent
    candidates = (here / "templates", here.parent / "templates")
    for cand in candidates:
        if (cand / required).exists():
            return cand
    raise FileNotFoundError(f"template {required} not found in {' or '.join(map(str, candidates))}")
