"""Files shipped with diffplan: the Jinja2 templates of `init` and the report."""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

    import jinja2

__all__ = ["templates", "template_loader"]


def templates() -> Traversable:
    """The templates folder: `diffplan/templates` in an installed wheel (the build copies it there),
    else the top-level `templates/` beside the package (a checkout or an editable install)."""
    packaged = files("diffplan") / "templates"
    if packaged.is_dir():
        return packaged
    checkout = Path(__file__).resolve().parent.parent / "templates"
    if checkout.is_dir():
        return checkout
    raise FileNotFoundError(f"diffplan's templates are in neither {packaged} nor {checkout}")


def template_loader() -> jinja2.BaseLoader:
    """A Jinja2 loader reading `templates()` through importlib.resources (a zipped install works too)."""
    import jinja2

    root = templates()

    def load(name: str):
        path = root / name
        return (path.read_text(encoding="utf-8"), str(path), None) if path.is_file() else None

    return jinja2.FunctionLoader(load)
