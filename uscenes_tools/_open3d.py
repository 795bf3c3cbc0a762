"""Import open3d on machines that lack the system ``libusb-1.0.so.0``.

open3d 0.20's native module links against ``libusb-1.0.so.0``. Fresh machines often do not
have the Debian package, so we preload the copy shipped by the ``libusb-package`` wheel with
``RTLD_GLOBAL``: the dynamic loader then resolves open3d's dependency by its soname.

Use ``from uscenes_tools._open3d import o3d`` everywhere instead of ``import open3d``.

open3d's ``__init__`` also imports ``open3d.visualization``, which pulls in plotly and dash:
~1.4 s of CPU in every process (the simulator's and the builder's pool workers each pay
it), for a package this project never uses (it needs ``o3d.core`` and ``o3d.t`` only). It
is registered with a ``LazyLoader`` first, so it is imported on its first attribute access.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib.util
import sys
from pathlib import Path


def _preload_libusb() -> None:
    if ctypes.util.find_library("usb-1.0"):
        return  # the system has it
    try:
        import libusb_package
    except ImportError:  # pragma: no cover - it is a declared dependency
        return
    path = libusb_package.get_library_path()
    if path is not None:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


def _defer_visualization() -> None:
    """Register ``open3d.visualization`` as a module that runs its code on first use.

    (``importlib.util.LazyLoader`` does not do here: the import system reads the module's
    ``__spec__`` when open3d imports it, which would load it at once.)
    """
    name = "open3d.visualization"
    package = importlib.util.find_spec("open3d")
    if name in sys.modules or package is None or not package.submodule_search_locations:
        return
    folder = Path(package.submodule_search_locations[0]) / "visualization"
    spec = importlib.util.spec_from_file_location(name, folder / "__init__.py",
                                                  submodule_search_locations=[str(folder)])
    if spec is None or spec.loader is None:  # pragma: no cover - a different open3d layout
        return
    module = importlib.util.module_from_spec(spec)

    def load(attribute: str) -> object:
        del module.__dict__["__getattr__"]
        spec.loader.exec_module(module)
        if attribute not in module.__dict__:
            raise AttributeError(f"module {name!r} has no attribute {attribute!r}")
        return module.__dict__[attribute]

    module.__getattr__ = load  # type: ignore[method-assign]
    sys.modules[name] = module


_preload_libusb()
_defer_visualization()

import open3d as o3d  # noqa: E402

if "open3d.visualization" in sys.modules and not hasattr(o3d, "visualization"):
    o3d.visualization = sys.modules["open3d.visualization"]  # as a normal import binds it

__all__ = ["o3d"]
