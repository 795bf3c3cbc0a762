"""PointCloud2 codec on buffers built by hand: datatypes, endianness, padding, organized NaN."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from uscenes_tools.errors import LogReadError
from uscenes_tools.rosio.pointcloud2 import (
    POINTFIELD_DTYPES,
    PointCloud2Error,
    PointFieldSpec,
    decode_pointcloud2,
    encode_pointcloud2,
)

# struct format characters of the PointField datatypes 1..8
STRUCT_CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def _hand_built(points: list[tuple[float, ...]], fields: list[PointFieldSpec], point_step: int,
                row_pad: int, width: int, bigendian: bool) -> bytes:
    """Pack points with ``struct``, independently of the codec: fields at their offsets."""
    order = ">" if bigendian else "<"
    rows = []
    for start in range(0, len(points), width):
        row = bytearray()
        for values in points[start:start + width]:
            cell = bytearray(point_step)
            for spec, value in zip(fields, values, strict=True):
                struct.pack_into(order + STRUCT_CODES[spec.datatype], cell, spec.offset, value)
            row += cell
        rows.append(bytes(row) + b"\xee" * row_pad)
    return b"".join(rows)


def _decode(data: bytes, specs: list[PointFieldSpec], *, height: int, width: int,
            point_step: int, row_step: int, bigendian: bool = False, **kw):
    return decode_pointcloud2(specs, data, height=height, width=width, point_step=point_step,
                              row_step=row_step, is_bigendian=bigendian, **kw)


@pytest.mark.parametrize("bigendian", [False, True])
def test_big_endian_and_padded_rows_with_intensity(bigendian: bool) -> None:
    # x, y, z float32 at 0/4/8, 4 bytes of padding, intensity uint16 at 16; point_step 20,
    # 2 rows of 3 points with 8 bytes of row padding.
    fields = [PointFieldSpec("x", 0, 7), PointFieldSpec("y", 4, 7), PointFieldSpec("z", 8, 7),
              PointFieldSpec("intensity", 16, 4)]
    values = [(i + 0.5, -i * 2.0, i * 0.25, 100 + i) for i in range(6)]
    data = _hand_built(values, fields, 20, 8, 3, bigendian)
    points, intensity = _decode(data, fields, height=2, width=3, point_step=20, row_step=68,
                                bigendian=bigendian)
    np.testing.assert_array_equal(points, np.array([v[:3] for v in values], dtype=np.float32))
    np.testing.assert_array_equal(intensity, np.arange(100, 106, dtype=np.float32))
    assert points.dtype == np.float32 and points.flags.c_contiguous
    assert intensity.dtype == np.float32


@pytest.mark.parametrize("datatype", sorted(POINTFIELD_DTYPES))
@pytest.mark.parametrize("bigendian", [False, True])
def test_every_pointfield_datatype(datatype: int, bigendian: bool) -> None:
    size = np.dtype(POINTFIELD_DTYPES[datatype]).itemsize
    fields = [PointFieldSpec(n, 1 + i * size, datatype) for i, n in enumerate("xyz")]
    values = [(1, 2, 3), (4, 5, 6), (7, 8, 9)]
    step = 1 + 3 * size + 2  # odd offsets and a ragged step: nothing is aligned
    data = _hand_built(values, fields, step, 0, 3, bigendian)
    points, intensity = _decode(data, fields, height=1, width=3, point_step=step,
                                row_step=3 * step, bigendian=bigendian)
    np.testing.assert_array_equal(points, np.array(values, dtype=np.float32))
    assert intensity is None


def test_organized_cloud_drops_nan_and_inf_keeps_row_major_order() -> None:
    grid = np.full((2, 3, 3), np.nan, dtype=np.float32)
    grid[0, 2] = (1, 2, 3)
    grid[1, 0] = (4, 5, 6)
    grid[1, 1] = (np.inf, 0, 0)
    cloud = encode_pointcloud2(grid, np.arange(6, dtype=np.float32).reshape(2, 3))
    assert (cloud.height, cloud.width, cloud.is_dense, cloud.point_step) == (2, 3, False, 16)
    points, intensity = decode_pointcloud2(
        cloud.fields, cloud.data, height=2, width=3, point_step=16, row_step=48,
        is_bigendian=False)
    np.testing.assert_array_equal(points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(intensity, [2, 3])


def test_dense_packed_xyz_decodes_without_copy() -> None:
    xyz = np.arange(30, dtype=np.float32).reshape(10, 3)
    cloud = encode_pointcloud2(xyz)
    points, _ = decode_pointcloud2(cloud.fields, cloud.data, height=1, width=10, point_step=12,
                                   row_step=120, is_bigendian=False)
    np.testing.assert_array_equal(points, xyz)
    assert np.shares_memory(points, cloud.data)


def test_round_trip_big_endian_encoding() -> None:
    xyz = np.random.default_rng(1).normal(size=(7, 3)).astype(np.float32)
    cloud = encode_pointcloud2(xyz, np.ones(7, np.float32), is_bigendian=True)
    raw = cloud.data.tobytes()
    assert struct.unpack(">f", raw[:4])[0] == xyz[0, 0]
    points, intensity = decode_pointcloud2(cloud.fields, raw, height=1, width=7, point_step=16,
                                           row_step=112, is_bigendian=True)
    np.testing.assert_array_equal(points, xyz)
    np.testing.assert_array_equal(intensity, np.ones(7))


@pytest.mark.parametrize("shape", [(0, 3), (1, 0, 3)])
def test_empty_cloud(shape: tuple[int, ...]) -> None:
    cloud = encode_pointcloud2(np.empty(shape, np.float32))
    points, intensity = decode_pointcloud2(cloud.fields, cloud.data, height=cloud.height,
                                           width=cloud.width, point_step=12, row_step=0,
                                           is_bigendian=False)
    assert points.shape == (0, 3) and intensity is None


def test_missing_field_names_it_and_the_available_ones() -> None:
    fields = [PointFieldSpec("x", 0, 7), PointFieldSpec("y", 4, 7), PointFieldSpec("range", 8, 7)]
    with pytest.raises(PointCloud2Error, match=r"field 'z' missing; available: x, y, range"):
        _decode(bytes(12), fields, height=1, width=1, point_step=12, row_step=12)


def test_data_length_mismatch_is_a_log_read_error() -> None:
    fields = encode_pointcloud2(np.zeros((2, 3), np.float32)).fields
    with pytest.raises(LogReadError, match=r"20 bytes, expected height 1 \* row_step 24 = 24"):
        _decode(bytes(20), fields, height=1, width=2, point_step=12, row_step=24)


@pytest.mark.parametrize(("fields", "step", "row_step", "match"), [
    ([PointFieldSpec("x", 0, 9)], 12, 12, "unknown datatype 9"),
    ([PointFieldSpec("x", 10, 7)], 12, 12, "does not fit in point_step 12"),
    ([PointFieldSpec("x", 0, 7)], 12, 8, "row_step 8 < width 1"),
])
def test_inconsistent_layouts(fields, step: int, row_step: int, match: str) -> None:
    fields = [*fields, PointFieldSpec("y", 0, 7), PointFieldSpec("z", 0, 7)]
    with pytest.raises(PointCloud2Error, match=match):
        _decode(bytes(row_step), fields, height=1, width=1, point_step=step, row_step=row_step)


def test_custom_coordinate_fields_and_no_intensity() -> None:
    fields = [PointFieldSpec("a", 0, 8), PointFieldSpec("b", 8, 8), PointFieldSpec("c", 16, 8),
              PointFieldSpec("intensity", 24, 7)]
    data = _hand_built([(1.0, 2.0, 3.0, 9.0)], fields, 28, 0, 1, False)
    points, intensity = _decode(data, fields, height=1, width=1, point_step=28, row_step=28,
                                fields=("c", "b", "a"), intensity_field=None)
    np.testing.assert_array_equal(points, [[3, 2, 1]])
    assert intensity is None
