"""``sensor_msgs/PointCloud2`` buffers <-> numpy, without a per-point Python loop.

A PointCloud2 stores ``height x width`` points; each point is ``point_step`` bytes holding the
fields named in ``fields`` (``PointField``: name, byte offset, datatype, count), each row
``row_step`` bytes (>= ``width * point_step``: drivers may pad rows). Decoding builds a numpy
view onto the message buffer with those strides, so the only copy is the one that gathers
the finite points into a contiguous ``(N, 3) float32`` array (and none at all for a dense,
packed little-endian ``x, y, z`` cloud).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..errors import LogReadError, LogWriteError

# sensor_msgs/PointField datatype constants -> numpy scalar kind and size.
POINTFIELD_DTYPES: dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}
FLOAT32 = 7


class PointCloud2Error(LogReadError):
    """A PointCloud2 whose layout or buffer is inconsistent (one bad message, not a bad file)."""


class PointFieldLike(Protocol):
    """Anything with the attributes of ``sensor_msgs/PointField`` (ROS 1 or 2 message)."""

    name: str
    offset: int
    datatype: int
    count: int


@dataclass(frozen=True, slots=True)
class PointFieldSpec:
    """One ``sensor_msgs/PointField``: ``name`` at byte ``offset`` of each point."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True, slots=True)
class EncodedCloud:
    """The fields of a ``sensor_msgs/PointCloud2`` message, minus the header."""

    height: int
    width: int
    fields: tuple[PointFieldSpec, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: np.ndarray  # (height * row_step,) uint8
    is_dense: bool


def decode_pointcloud2(
    msg_fields: Sequence[PointFieldLike],
    data: bytes | bytearray | memoryview | np.ndarray,
    *,
    height: int,
    width: int,
    point_step: int,
    row_step: int,
    is_bigendian: bool,
    fields: tuple[str, str, str] = ("x", "y", "z"),
    intensity_field: str | None = "intensity",
) -> tuple[np.ndarray, np.ndarray | None]:
    """Finite points of a PointCloud2 buffer.

    Returns ``points`` (N, 3) float32 (the ``fields`` in that order, non-finite points dropped;
    possibly a read-only view into ``data``) and ``intensity`` (N,) float32, or ``None`` when
    ``intensity_field`` is ``None`` or the cloud has no such field. Organized clouds
    (``height > 1``) are flattened row by row. Raises ``PointCloud2Error`` (a ``LogReadError``)
    for a missing field, an unknown datatype or a buffer whose size is not ``height * row_step``.
    """
    layout = _checked_layout(_fields_key(msg_fields), point_step, fields, is_bigendian)
    _check_geometry(height, width, point_step, row_step, len_bytes(data))
    buffer = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    cloud = _Cloud(layout, buffer, height, width, point_step, row_step)
    points = cloud.xyz(fields)
    keep = _finite_rows(points)
    if keep is not None:
        points = points.take(keep, axis=0)
    intensity = None
    if intensity_field is not None and intensity_field in layout.fields:
        column = cloud.column(intensity_field).reshape(-1)
        intensity = (column.astype(np.float32) if keep is None
                     else column.take(keep).astype(np.float32, copy=False))
    return points, intensity


def _finite_rows(points: np.ndarray) -> np.ndarray | None:
    """Indices (M,) int64 of the rows of (N, 3) ``points`` that are all finite; None if all are.

    ``isfinite`` on the contiguous array, then the 3 columns combined with ``&`` and a
    ``take``: numpy's ``all(axis=-1)`` and boolean indexing over an axis of length 3 are
    10-50x slower.
    """
    finite = np.isfinite(points)
    if finite.all():
        return None
    return np.flatnonzero(finite[:, 0] & finite[:, 1] & finite[:, 2])


def len_bytes(data: bytes | bytearray | memoryview | np.ndarray) -> int:
    """Size in bytes of a message's ``data`` field, whatever its Python type."""
    return int(data.nbytes) if isinstance(data, np.ndarray | memoryview) else len(data)


def _fields_key(msg_fields: Sequence[PointFieldLike]) -> tuple[tuple[str, int, int], ...]:
    """Hashable (name, offset, datatype) of each PointField (first element of a count)."""
    return tuple((f.name, int(f.offset), int(f.datatype)) for f in msg_fields)


@dataclass(frozen=True, slots=True)
class _Layout:
    """A checked point layout: ``{name: (offset, numpy dtype)}`` and whether x, y, z are packed
    native float32 at offsets 0, 4, 8 of a 12-byte point (then the buffer is the array)."""

    fields: dict[str, tuple[int, np.dtype]]
    packed_xyz: bool


@functools.lru_cache(maxsize=64)
def _checked_layout(key: tuple[tuple[str, int, int], ...], point_step: int,
                    coordinates: tuple[str, ...], is_bigendian: bool) -> _Layout:
    """Validate a layout once: a log has one or two, its messages thousands (cached)."""
    fields = {name: (offset, datatype) for name, offset, datatype in key}
    missing = [name for name in coordinates if name not in fields]
    if missing:
        available = ", ".join(fields) or "none"
        raise PointCloud2Error(f"PointCloud2: field {missing[0]!r} missing; available: {available}")
    for name, (offset, datatype) in fields.items():
        if datatype not in POINTFIELD_DTYPES:
            raise PointCloud2Error(
                f"PointCloud2: field {name!r} has unknown datatype {datatype}; expected 1..8")
        if offset < 0 or offset + int(POINTFIELD_DTYPES[datatype][1]) > point_step:
            raise PointCloud2Error(
                f"PointCloud2: field {name!r} at offset {offset} does not fit in point_step "
                f"{point_step}")
    dtypes = {name: (offset, _scalar_dtype(datatype, is_bigendian))
              for name, (offset, datatype) in fields.items()}
    packed = (point_step == 12 and [fields[n] for n in coordinates] == [(0, 7), (4, 7), (8, 7)]
              and dtypes[coordinates[0]][1].isnative)
    return _Layout(dtypes, packed)


def _check_geometry(height: int, width: int, point_step: int, row_step: int,
                    nbytes: int) -> None:
    """Raise ``PointCloud2Error`` unless steps and buffer size are consistent."""
    if height < 0 or width < 0 or row_step < width * point_step:
        raise PointCloud2Error(
            f"PointCloud2: row_step {row_step} < width {width} * point_step {point_step} "
            f"(height {height})")
    if nbytes != height * row_step:
        raise PointCloud2Error(
            f"PointCloud2: data has {nbytes} bytes, expected height {height} * row_step "
            f"{row_step} = {height * row_step}")


class _Cloud:
    """Strided numpy views onto a PointCloud2 buffer whose layout was checked."""

    def __init__(self, layout: _Layout, buffer: np.ndarray, height: int, width: int,
                 point_step: int, row_step: int) -> None:
        self.layout = layout
        self.buffer = buffer
        self.shape = (height, width)
        self.strides = (row_step, point_step)

    def xyz(self, fields: tuple[str, ...]) -> np.ndarray:
        """(N, 3) float32, C-contiguous: a view of the buffer for packed native x, y, z float32
        without row padding, else gathered field by field (one copy)."""
        height, width = self.shape
        if self.layout.packed_xyz and self.strides[0] == 12 * width and height * width > 0:
            return np.ndarray((height * width, 3), dtype=np.float32, buffer=self.buffer)
        out = np.empty((height, width, 3), dtype=np.float32)
        for axis, name in enumerate(fields):
            # 1-D strided copies: numpy copies an (N, 3) strided block ~5x slower
            out[..., axis] = self.column(name)
        return out.reshape(-1, 3)

    def column(self, name: str) -> np.ndarray:
        """(height, width) strided view of one field, in the cloud's datatype and byte order."""
        offset, dtype = self.layout.fields[name]
        if self.shape[0] * self.shape[1] == 0:
            return np.empty(self.shape, dtype=dtype)
        return np.ndarray(self.shape, dtype=dtype, buffer=self.buffer, offset=offset,
                          strides=self.strides)


@functools.cache
def _scalar_dtype(datatype: int, is_bigendian: bool) -> np.dtype:
    return np.dtype((">" if is_bigendian else "<") + POINTFIELD_DTYPES[datatype])


def encode_pointcloud2(points: np.ndarray, intensity: np.ndarray | None = None, *,
                       is_bigendian: bool = False) -> EncodedCloud:
    """PointCloud2 fields for ``points``: (N, 3) unorganized or (H, W, 3) organized float32.

    An unorganized cloud becomes height 1, width N, ``is_dense`` true (its points must be finite);
    an organized one keeps its NaN "no return" cells and has ``is_dense`` false. Fields are
    ``x, y, z`` float32 (+ ``intensity`` float32): point_step 12 (16), rows not padded.
    """
    points = np.asarray(points)
    grid = _as_grid(points, "points", 3)
    height, width = grid.shape[:2]
    organized = points.ndim == 3
    if not organized and not np.isfinite(grid).all():
        raise LogWriteError("encode_pointcloud2: an unorganized cloud must hold finite points "
                            "only; pass an organized (H, W, 3) cloud to keep NaN cells")
    columns = [grid]
    if intensity is not None:
        columns.append(_as_grid(np.asarray(intensity), "intensity", 1).reshape(height, width, 1))
    packed = np.concatenate(columns, axis=-1).astype(">f4" if is_bigendian else "<f4")
    names = ("x", "y", "z", "intensity")[: packed.shape[-1]]
    specs = tuple(PointFieldSpec(n, 4 * i, FLOAT32, 1) for i, n in enumerate(names))
    point_step = 4 * len(names)
    return EncodedCloud(height=height, width=width, fields=specs, is_bigendian=is_bigendian,
                        point_step=point_step, row_step=point_step * width,
                        data=packed.reshape(-1).view(np.uint8), is_dense=not organized)


def _as_grid(values: np.ndarray, what: str, channels: int) -> np.ndarray:
    """(N, c) or (H, W, c) -> (H, W, c) float32 (N points become one row); checks the shape."""
    if channels == 1 and values.ndim in (1, 2):
        values = values[..., None]
    if values.ndim == 2 and values.shape[1] == channels:
        return values.astype(np.float32, copy=False)[None]
    if values.ndim == 3 and values.shape[2] == channels:
        return values.astype(np.float32, copy=False)
    expected = "(N, 3) or (H, W, 3)" if channels == 3 else "(N,) or (H, W)"
    raise LogWriteError(f"encode_pointcloud2: {what} must be {expected}, got shape {values.shape}")
