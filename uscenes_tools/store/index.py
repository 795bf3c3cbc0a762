"""``frames.parquet`` and the store's attributes: their schemas, and the index rows (``FrameRow``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..config import GridConfig, PolarConfig
from ..package_data import load_schema


def attrs_problems(attrs: dict[str, Any]) -> list[str]:
    """Every violation of ``schemas/targets.schema.json`` by group attributes ``attrs``."""
    import jsonschema  # here: a build never validates attributes (~0.1 s of import)

    registry = _schema_registry()
    validator = jsonschema.Draft202012Validator(load_schema("targets"), registry=registry)
    errors = sorted(validator.iter_errors(attrs), key=lambda e: list(e.absolute_path))
    return [f"attrs.{'.'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}" for e in errors]


@cache
def _schema_registry() -> Any:
    from referencing import Registry, Resource

    resources = [(load_schema(n)["$id"], Resource.from_contents(load_schema(n)))
                 for n in ("targets", "pipeline")]
    return Registry().with_resources(resources)


_ARROW_TYPES: dict[str, pa.DataType] = {
    "int32": pa.int32(), "int64": pa.int64(), "float32": pa.float32(), "float64": pa.float64(),
    "string": pa.string(), "bool": pa.bool_(), "list<string>": pa.list_(pa.string()),
}


@cache
def index_schema() -> pa.Schema:
    """The Arrow schema of ``frames.parquet``, built from ``schemas/frames.schema.json``."""
    spec = load_schema("frames")
    arrow_fields = [pa.field(f["name"], _ARROW_TYPES[f["type"]], nullable=f["nullable"])
                    for f in spec["fields"]]
    meta = {"format": spec["format"], "format_version": str(spec["format_version"])}
    return pa.schema(arrow_fields, metadata=meta)


def index_problems(table: pa.Table) -> list[str]:
    """Columns of ``table`` missing, extra, of the wrong type or with forbidden nulls."""
    problems = []
    expected = index_schema()
    have = {f.name: f for f in table.schema}
    for f in expected:
        got = have.get(f.name)
        if got is None:
            problems.append(f"index: column {f.name!r} missing")
        elif not got.type.equals(f.type):
            problems.append(f"index: column {f.name!r} is {got.type}, expected {f.type}")
        elif not f.nullable and table.column(f.name).null_count:
            problems.append(f"index: column {f.name!r} has {table.column(f.name).null_count} nulls")
    extra = sorted(set(have) - set(expected.names))
    problems += [f"index: unexpected column {name!r}" for name in extra]
    return problems


# ---------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class FrameRow:
    """One row of ``frames.parquet``: an RGB frame, written (``row`` >= 0) or dropped."""

    session: int
    scene: str
    scene_index: int
    frame_index: int
    stamp_ns: int
    log_time_ns: int
    row: int = -1
    rgb_encoding: str = ""
    rgb_width: int = 0
    rgb_height: int = 0
    camera_distortion_model: str = ""  # of the frame's camera_D (written frames)
    sonar_stamp_ns: int | None = None
    sonar_residual_ns: int | None = None  # t_sonar - t_rgb of the paired scan
    pose_gap_ns: int | None = None  # span of the two pose samples interpolated between
    scans_used: int = 0
    points_before: int = 0
    points_after: int = 0
    window_start_ns: int = 0
    window_stop_ns: int = 0
    frac_occupied: float | None = None  # fractions of the polar-sector cells
    frac_free: float | None = None
    frac_unknown: float | None = None
    drop_reason: str | None = None
    flags: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["flags"] = list(self.flags)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FrameRow:
        return cls(**{**data, "flags": tuple(data.get("flags", ()))})


def rows_to_table(rows: Sequence[FrameRow]) -> pa.Table:
    """Rows -> an Arrow table with exactly the index schema."""
    schema = index_schema()
    columns = [arrow_column([getattr(r, f.name) for r in rows], f.type) for f in schema]
    return pa.Table.from_arrays(columns, schema=schema)


_NUMPY_TYPES = {pa.int32(): np.int32, pa.int64(): np.int64, pa.float32(): np.float32,
                pa.float64(): np.float64}


def arrow_column(values: Sequence[Any], arrow_type: pa.DataType) -> pa.Array:
    """Python values (None: null) -> an Arrow array of ``arrow_type``, from numpy buffers.

    ``pa.array`` gives the same array, but where pandas is installed its first call imports
    pandas (pyarrow checks every input for pandas types): half a second of a build's start-up.
    Types: those of the index schema (ints, floats, bool, string, list<string>).
    """
    valid = np.array([v is not None for v in values], dtype=bool)
    validity = None if valid.all() else pa.py_buffer(np.packbits(valid, bitorder="little"))
    n = len(values)
    if pa.types.is_list(arrow_type):
        items = [item for v in values if v is not None for item in v]
        offsets = np.cumsum([0, *(len(v) if v is not None else 0 for v in values)], dtype=np.int32)
        child = arrow_column(items, arrow_type.value_type)
        return pa.Array.from_buffers(arrow_type, n, [validity, pa.py_buffer(offsets)], children=[child])
    if pa.types.is_string(arrow_type):
        encoded = [v.encode() if v is not None else b"" for v in values]
        offsets = np.cumsum([0, *map(len, encoded)], dtype=np.int32)
        return pa.Array.from_buffers(arrow_type, n, [validity, pa.py_buffer(offsets), pa.py_buffer(b"".join(encoded))])
    if pa.types.is_boolean(arrow_type):
        bits = np.packbits(np.array([bool(v) for v in values], dtype=bool), bitorder="little")
        return pa.Array.from_buffers(arrow_type, n, [validity, pa.py_buffer(bits)])
    data = np.array([v if v is not None else 0 for v in values], dtype=_NUMPY_TYPES[arrow_type])
    return pa.Array.from_buffers(arrow_type, n, [validity, pa.py_buffer(data)])


def write_index(path: Path, rows: Sequence[FrameRow]) -> None:
    """Write ``frames.parquet`` (zstd) at ``path``."""
    pq.write_table(rows_to_table(rows), path, compression="zstd")


def grid_attrs(grid: GridConfig) -> dict[str, Any]:
    return {"resolution": grid.resolution, "x_min": grid.x_min, "x_max": grid.x_max,
            "y_min": grid.y_min, "y_max": grid.y_max, "shape": list(grid.shape)}


def grid_from_attrs(attrs: dict[str, Any]) -> GridConfig:
    """The ``GridConfig`` of a store's ``grid`` attribute (``grid_attrs`` the other way;
    ``shape`` is derived, not a field)."""
    return GridConfig(**{k: v for k, v in attrs.items() if k != "shape"})


def polar_attrs(polar: PolarConfig) -> dict[str, Any]:
    return {"range_min": polar.range_min, "range_max": polar.range_max,
            "azimuth_max_deg": polar.azimuth_max_deg, "num_azimuth": polar.num_azimuth,
            "num_range": polar.num_range}


def polar_from_attrs(attrs: dict[str, Any]) -> PolarConfig:
    """The ``PolarConfig`` of a store's ``polar`` attribute (``polar_attrs`` the other way)."""
    return PolarConfig(**attrs)
