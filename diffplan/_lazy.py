"""Lazy re-exports for package `__init__` files: a name's module is imported on first use.

So `import diffplan` (and `diffplan --help`) loads no torch, and a package can list its public
surface in one table without importing it.
"""
from __future__ import annotations

import sys
from importlib import import_module
from typing import Any, Callable

__all__ = ["lazy_exports"]


def lazy_exports(package: str, table: dict[str, tuple[str, ...]]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """A package's `__getattr__`, `__dir__` and `__all__` for the names in `table`.

    Args:
        package: the package's `__name__`.
        table: module (relative to the package, or absolute) -> the names it exports.

    Returns:
        (`__getattr__`, `__dir__`, `__all__`) to assign at the package's top level.
    """
    module_of = {name: module for module, names in table.items() for name in names}

    def __getattr__(name: str) -> Any:
        if name not in module_of:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module = module_of[name]
        value = getattr(import_module(module, package), name)
        setattr(sys.modules[package], name, value)  # the next lookup is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(module_of))

    return __getattr__, __dir__, list(module_of)
