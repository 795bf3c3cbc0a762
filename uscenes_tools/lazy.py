"""Lazy public names of a package (PEP 562): a name's module is imported on first use.

``import uscenes_tools`` and ``import aquabev`` then cost no zarr, numba, open3d or torch
import until a name that needs them is used.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any

# public name -> its module, or (its module, its name there)
Exports = dict[str, str | tuple[str, str]]


def lazy_exports(package: str, exports: Exports) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of ``package`` for ``exports``."""

    def __getattr__(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        where = exports[name]
        module, attribute = (where, name) if isinstance(where, str) else where
        value = getattr(importlib.import_module(module), attribute)
        vars(sys.modules[package])[name] = value  # loaded once
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *exports})

    return __getattr__, __dir__
