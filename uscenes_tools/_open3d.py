"""Import open3d on machines that lack the system ``libusb-1.0.so.0``.

open3d 0.20's native module links against ``libusb-1.0.so.0``. Fresh machines often do not
have the Debian package, so we preload the copy shipped by the ``libusb-package`` wheel with
``RTLD_GLOBAL``: the dynamic loader then resolves open3d's dependency by its soname.

Use ``from uscenes_tools._open3d import o3d`` everywhere instead of ``import open3d``.
"""

from __future__ import annotations

import ctypes
import ctypes.util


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


_preload_libusb()

import open3d as o3d  # noqa: E402

__all__ = ["o3d"]
