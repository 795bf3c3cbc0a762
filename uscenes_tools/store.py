"""The targets format: ``session_NN/targets.zarr`` (Zarr v3, sharded) + ``frames.parquet``.

Layout (``docs/targets_format.md`` is the prose version, ``schemas/`` the machine one):

- ``targets.zarr`` group attributes: ``format`` ("uscenes-targets"), ``format_version`` (1),
  ``session``, ``scenes``, ``num_frames``, ``grid``, ``polar``, ``pipeline``,
  ``pipeline_digest``, ``provenance``, ``codes``. Validated against
  ``schemas/targets.schema.json``.
- Arrays, N written frames, (X, Y) the grid shape. Per-frame 3-D arrays have one chunk per
  frame and ``store.frames_per_shard`` frames per shard; every chunk is zstd + crc32c, so a
  corrupted shard fails loudly on read instead of returning garbage::

      grid        (N, X, Y) uint8    three-state: 0 unknown, 1 free, 2 occupied
      observed    (N, X, Y) bool     free or occupied
      visible     (N, X, Y) bool     camera horizontal FOV wedge within the polar sector
      sector      (X, Y)    bool     polar-sector validity (same for every frame)
      rgb_bytes   (total,)  uint8    image bytes exactly as they came, concatenated
      rgb_offsets (N + 1,)  int64    frame i is rgb_bytes[rgb_offsets[i]:rgb_offsets[i + 1]]
      stamp_ns    (N,)      int64    RGB header stamp (after clock correction)
      T_world_ref (N, 4, 4) float64  reference (BEV) frame in the world frame
      scene_index (N,)      int32    index into attrs["scenes"]
      frame_index (N,)      int32    RGB frame index within its scene (dropped ones count)

- ``frames.parquet``: one row per RGB frame of the session, written (``row`` >= 0) or dropped
  (``row`` = -1, ``drop_reason`` set), columns as in ``schemas/frames.schema.json``.
- ``_SUCCESS``: JSON written last by the build, holding the manifest (``make_manifest``); a
  session directory without it is incomplete and ``TargetsReader`` refuses it. Every shard
  file is written (even one of fill values only), so the reader and ``validate`` treat a
  missing one as damage instead of reading zeros (``missing_shards``).

Writing streams shard-aligned blocks (``TargetsWriter``), so memory does not grow with the
number of frames. Reading whole shards (``TargetsReader.read_block``) is an order of magnitude
faster per frame than single-frame reads, which pay zarr's per-call overhead (~2 ms).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from ._package_data import load_schema
from .config import GridConfig, PipelineConfig, PolarConfig, StoreConfig, definition_from_dict
from .errors import FormatError, rerun_build_targets
from .files import sha256_of
from .masks import cell_centres
from .records import CameraInfo
from .targets_format import (
    ARRAY_NAMES,
    ARRAYS,
    CODES,
    FORMAT_NAME,
    FORMAT_VERSION,
    FRAME_COORDINATES,
)

log = logging.getLogger(__name__)

ZARR_NAME = "targets.zarr"
INDEX_NAME = "frames.parquet"
SUCCESS_NAME = "_SUCCESS"

# 1-D per-frame arrays and the image bytes are tiny per frame: bigger chunks keep the number
# of chunk files and index entries small.
_SMALL_SHARDS_PER_BIG = 16
_RGB_CHUNK_BYTES = 128 * 1024
_RGB_CHUNKS_PER_SHARD = 128
# The format's arrays by role (targets_format.ARRAYS is the one list of them).
_GRID_ARRAYS = tuple(a.name for a in ARRAYS if a.layout == "grid")
_STATIC_ARRAYS = tuple(a.name for a in ARRAYS if a.layout == "static")
# zarr's default codec pipeline encodes and decodes one chunk per task (batch_size 1) on a
# thread pool; our shards hold 64 one-frame chunks, so batching a whole shard into one call and
# staying on the calling thread is ~2-3x faster for both writes and reads (bench_build.py --read).
_ZARR_IO = {"codec_pipeline.batch_size": 256, "threading.max_workers": 1}
_SMALL_ARRAYS = tuple(a.name for a in ARRAYS if a.layout == "frame" and a.name != "rgb_offsets")
# The per-frame arrays a block holds, stacked along axis 0 (``rgb_offsets`` is rebased instead).
_BLOCK_ARRAYS = (*_GRID_ARRAYS, "rgb_bytes", *_SMALL_ARRAYS)
# zarr skips (and reads back as the fill value) a shard whose values all equal the fill value,
# so a deleted shard file would be indistinguishable from an all-zero one. Writing every shard
# makes "every shard the shape implies exists" a check readers can make (``missing_shards``).
_WRITE_EVERY_CHUNK = {"write_empty_chunks": True}


# ---------------------------------------------------------------------------------------------
# Schemas


def attrs_problems(attrs: dict[str, Any]) -> list[str]:
    """Every violation of ``schemas/targets.schema.json`` by group attributes ``attrs``."""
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
    columns = {name: [getattr(r, name) for r in rows] for name in schema.names}
    columns["flags"] = [list(r.flags) for r in rows]
    return pa.table(columns, schema=schema)


def write_index(path: Path, rows: Sequence[FrameRow]) -> None:
    """Write ``frames.parquet`` (zstd) at ``path``."""
    pq.write_table(rows_to_table(rows), path, compression="zstd")


@dataclass(frozen=True, kw_only=True)
class FrameCamera:
    """A written frame's camera: what projects a BEV cell into its stored image."""

    K: np.ndarray  # (3, 3) float64, pixels of the stored image
    D: np.ndarray  # (NUM_DISTORTION,) float64, zero-padded coefficients of distortion_model
    distortion_model: str  # "plumb_bob", "rational_polynomial", "equidistant", or "" (none)
    width: int
    height: int
    T_ref_camera: np.ndarray  # (4, 4) float64 camera optical frame -> BEV reference frame

    def camera_info(self) -> CameraInfo:
        """As a ``CameraInfo`` record (the visible mask's input)."""
        return CameraInfo(stamp_ns=0, frame_id="camera", width=self.width, height=self.height,
                          K=self.K, D=self.D, distortion_model=self.distortion_model)


@dataclass(frozen=True)
class TargetsBlock:
    """Frames ``[start, start + len)`` of a session, arrays stacked along axis 0.

    ``rgb_offsets`` are relative to this block's ``rgb_bytes`` (they start at 0). The
    ``rgb_encoding`` / ``rgb_width`` / ``rgb_height`` come from the index and may be empty
    when a block is built for writing (the writer does not need them).
    """

    start: int
    grid: np.ndarray  # (B, X, Y) uint8, CODES
    observed: np.ndarray  # (B, X, Y) bool
    visible: np.ndarray  # (B, X, Y) bool
    rgb_bytes: np.ndarray  # (total,) uint8
    rgb_offsets: np.ndarray  # (B + 1,) int64, rgb_offsets[0] == 0
    stamp_ns: np.ndarray  # (B,) int64
    T_world_ref: np.ndarray  # (B, 4, 4) float64
    scene_index: np.ndarray  # (B,) int32
    frame_index: np.ndarray  # (B,) int32
    camera_K: np.ndarray  # (B, 3, 3) float64, at the stored image's pixel size
    camera_D: np.ndarray  # (B, NUM_DISTORTION) float64, zero-padded
    T_ref_camera: np.ndarray  # (B, 4, 4) float64 camera optical frame -> reference frame
    rgb_encoding: tuple[str, ...] = field(default=())
    rgb_width: np.ndarray | None = None  # (B,) int32
    rgb_height: np.ndarray | None = None  # (B,) int32

    def __len__(self) -> int:
        return int(self.grid.shape[0])

    def rgb(self, k: int) -> bytes:
        """Image bytes of the block's k-th frame, as they came from the log."""
        return self.rgb_bytes[self.rgb_offsets[k]:self.rgb_offsets[k + 1]].tobytes()


def concat_blocks(blocks: Sequence[TargetsBlock]) -> TargetsBlock:
    """Blocks of consecutive rows -> one block (offsets rebased)."""
    sizes = [int(b.rgb_offsets[-1]) for b in blocks]
    bases = np.cumsum([0, *sizes[:-1]])
    offsets = np.concatenate([[0], *[b.rgb_offsets[1:] + base for b, base in zip(blocks, bases, strict=True)]])
    cat = {name: np.concatenate([getattr(b, name) for b in blocks]) for name in _BLOCK_ARRAYS}
    return TargetsBlock(start=blocks[0].start, rgb_offsets=offsets.astype(np.int64), **cat)


# ---------------------------------------------------------------------------------------------
# Writing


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


def make_attrs(*, session: int, scenes: Sequence[str], num_frames: int, cfg: PipelineConfig,
               provenance: dict[str, Any], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Group attributes of a targets store (``schemas/targets.schema.json``)."""
    return {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "session": int(session),
        "scenes": list(scenes), "num_frames": int(num_frames), "grid": grid_attrs(cfg.grid),
        "polar": polar_attrs(cfg.polar), "pipeline": cfg.to_dict(), "pipeline_digest": cfg.digest(),
        "provenance": provenance, "codes": dict(CODES), **(extra or {}),
    }


class _ShardAlignedAppender:
    """Appends rows to a zarr array in writes that cover whole shards (no read-modify-write).

    The array grows with the rows (``resize`` only rewrites its metadata). Holds at most one
    shard of pending rows plus the block being appended.
    """

    def __init__(self, array: zarr.Array, shard_len: int) -> None:
        self.array = array
        self.shard_len = shard_len
        self.written = 0
        self._pending: list[np.ndarray] = []
        self._pending_len = 0

    @property
    def rows(self) -> int:
        """Rows appended so far, written or pending."""
        return self.written + self._pending_len

    def append(self, values: np.ndarray) -> None:
        if len(values) == 0:
            return
        self._pending.append(values)
        self._pending_len += len(values)
        if self._pending_len >= self.shard_len:
            self._write_whole_shards()

    def _write(self, data: np.ndarray) -> None:
        stop = self.written + len(data)
        with zarr.config.set(_ZARR_IO):
            self.array.resize((stop, *self.array.shape[1:]))
            self.array[self.written:stop] = data
        self.written = stop

    def _write_whole_shards(self) -> None:
        data = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        whole = (len(data) // self.shard_len) * self.shard_len
        self._write(data[:whole])
        rest = data[whole:]
        self._pending = [rest] if len(rest) else []
        self._pending_len = len(rest)

    def close(self) -> None:
        if self._pending_len:
            self._write(np.concatenate(self._pending))
        self._pending, self._pending_len = [], 0


def _chunking(layout: str, shape: tuple[int, ...], frames_per_shard: int
              ) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(chunks, shards) of a growing array: ``grid`` one frame a chunk and ``frames_per_shard`` a
    shard; ``frame`` (small per-frame values) ``frames_per_shard`` a chunk, 16 chunks a shard;
    ``bytes`` 128 KiB chunks, 128 a shard."""
    rest = shape[1:]
    if layout == "grid":
        return (1, *rest), (frames_per_shard, *rest)
    if layout == "frame":
        return (frames_per_shard, *rest), (frames_per_shard * _SMALL_SHARDS_PER_BIG, *rest)
    return (_RGB_CHUNK_BYTES,), (_RGB_CHUNK_BYTES * _RGB_CHUNKS_PER_SHARD,)


class TargetsWriter:
    """Streams frames into a new ``targets.zarr`` at ``path``, in row order.

    Arrays start empty and grow by whole shards as blocks are appended, so frames can be
    written while later scenes are still being processed and memory stays at about one shard
    per array. ``close`` flushes the last partial shards and writes the group attributes
    (``make_attrs``; given here or to ``close``), whose ``num_frames`` must equal the frames
    appended. ``num_frames`` / ``rgb_total_bytes``, when declared here, are checked too.
    """

    def __init__(self, path: Path, *, grid: GridConfig, sector: np.ndarray, store_cfg: StoreConfig,
                 attrs: dict[str, Any] | None = None, num_frames: int | None = None,
                 rgb_total_bytes: int | None = None) -> None:
        self.path = Path(path)
        self._attrs = attrs
        self._declared = (num_frames, rgb_total_bytes)
        self._rgb_written = 0
        self._root = zarr.open_group(self.path, mode="w-", zarr_format=3)
        self._appenders = self._create_arrays(grid, sector, store_cfg)
        self._appenders["rgb_offsets"].append(np.zeros(1, np.int64))

    def _create_arrays(self, grid: GridConfig, sector: np.ndarray, cfg: StoreConfig
                       ) -> dict[str, _ShardAlignedAppender]:
        """Every array of ``targets_format.ARRAYS``, with its Zarr v3 ``dimension_names``; the
        static ones (sector mask, cell-centre coordinates) are written at once."""
        codecs = (ZstdCodec(level=cfg.compression_level), Crc32cCodec())
        appenders = {}
        for spec in ARRAYS:
            shape = spec.shape(frames=0, grid_shape=grid.shape)
            if spec.layout == "static":
                array = self._root.create_array(spec.name, shape=shape, chunks=shape, dtype=spec.dtype,
                                                compressors=codecs, fill_value=spec.fill_value,
                                                dimension_names=spec.dims, config=_WRITE_EVERY_CHUNK)
                array[...] = self._static_values(spec.name, grid, sector)
                continue
            chunks, shards = _chunking(spec.layout, shape, cfg.frames_per_shard)
            attributes = {"coordinates": " ".join(FRAME_COORDINATES)} if spec.layout == "grid" else {}
            array = self._root.create_array(spec.name, shape=shape, chunks=chunks, shards=shards,
                                            dtype=spec.dtype, compressors=codecs, fill_value=spec.fill_value,
                                            dimension_names=spec.dims, attributes=attributes,
                                            config=_WRITE_EVERY_CHUNK)
            appenders[spec.name] = _ShardAlignedAppender(array, shards[0])
        return appenders

    @staticmethod
    def _static_values(name: str, grid: GridConfig, sector: np.ndarray) -> np.ndarray:
        x, y = cell_centres(grid)
        return {"sector": np.asarray(sector, dtype=bool), "x": x[:, 0], "y": y[0, :]}[name]

    @property
    def num_frames(self) -> int:
        """Frames appended so far."""
        return self._appenders["grid"].rows

    def append(self, block: TargetsBlock) -> None:
        """Append the next frames (``block.start`` must equal the frames appended so far)."""
        if block.start != self.num_frames:
            raise FormatError(f"{self.path}: block starts at row {block.start}, expected {self.num_frames}")
        for name in _BLOCK_ARRAYS:
            self._appenders[name].append(np.asarray(getattr(block, name)))
        self._appenders["rgb_offsets"].append(block.rgb_offsets[1:] + self._rgb_written)
        self._rgb_written += int(block.rgb_offsets[-1])

    def close(self, attrs: dict[str, Any] | None = None) -> None:
        """Flush the last partial shards, then write the group attributes."""
        attrs = attrs if attrs is not None else self._attrs
        if attrs is None:
            raise FormatError(f"{self.path}: no attributes given to TargetsWriter or close()")
        if attrs.get("num_frames") != self.num_frames:
            raise FormatError(f"{self.path}: {self.num_frames} frames appended, attributes say "
                              f"{attrs.get('num_frames')}")
        frames, rgb = self._declared
        if (frames is not None and frames != self.num_frames) or (rgb is not None and rgb != self._rgb_written):
            raise FormatError(f"{self.path}: wrote {self.num_frames} frames / {self._rgb_written} image "
                              f"bytes, declared {frames} / {rgb}")
        for appender in self._appenders.values():
            appender.close()
        self._root.attrs.put(attrs)


# ---------------------------------------------------------------------------------------------
# Integrity: shard files and the manifest


@dataclass(frozen=True)
class ShardFile:
    """One shard (or unsharded chunk) file of an array: its key and the rows it holds."""

    array: str
    key: str  # relative to the array's directory, e.g. "c/1/0/0"
    start: int  # rows [start, stop) along axis 0
    stop: int


def shard_files(name: str, array: zarr.Array, start: int = 0, stop: int | None = None) -> list[ShardFile]:
    """The shard files that ``array``'s shape implies holding rows ``[start, stop)`` (default
    all), in row order (none for 0 rows)."""
    step = array.shards or array.chunks
    counts = [-(-size // s) for size, s in zip(array.shape, step, strict=True)]
    stop = array.shape[0] if stop is None else stop
    first, last = start // step[0], -(-stop // step[0])
    files = []
    for row in range(first, min(last, counts[0])):
        for rest in np.ndindex(*counts[1:]):
            lo = row * step[0]
            key = array.metadata.encode_chunk_key((row, *rest))
            files.append(ShardFile(name, key, lo, min(lo + step[0], array.shape[0])))
    return files


def missing_shards(zarr_path: Path, arrays: dict[str, zarr.Array]) -> list[ShardFile]:
    """Shard files of ``arrays`` (stored under ``zarr_path/<name>/``) that do not exist.

    Zarr reads a missing shard as the fill value, silently: a deleted file would read as
    all-unknown grids and all-False masks. The writer stores every shard, so a missing one is
    damage, never an empty shard.
    """
    return [f for name, array in arrays.items() for f in shard_files(name, array)
            if not (Path(zarr_path) / name / f.key).is_file()]


def attrs_digest(attrs: dict[str, Any]) -> str:
    """sha256 of the group attributes as canonical JSON."""
    return hashlib.sha256(json.dumps(attrs, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _store_files(session_dir: Path) -> list[Path]:
    zarr_files = sorted(p for p in (session_dir / ZARR_NAME).rglob("*") if p.is_file())
    return [*zarr_files, session_dir / INDEX_NAME]


def make_manifest(session_dir: Path, attrs: dict[str, Any]) -> dict[str, Any]:
    """What a complete session holds: every file of the store and the index with its size,
    mtime and sha256, and the digest of the group attributes (kept in ``_SUCCESS``)."""
    session_dir = Path(session_dir)
    files = {}
    for path in _store_files(session_dir):
        stat = path.stat()
        files[path.relative_to(session_dir).as_posix()] = {
            "size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": sha256_of(path)}
    return {"version": 1, "files": files, "attrs_digest": attrs_digest(attrs)}


def manifest_problems(session_dir: Path, manifest: Any, *, content: str = "changed") -> list[str]:
    """How ``session_dir`` differs from ``manifest`` (empty: it is what the build wrote).

    Files missing or of another size always count. ``content`` says when file bytes are
    hashed: ``"changed"`` only for files whose mtime differs from the manifest's (cheap: an
    untouched store is checked with stats alone, a copy that kept mtimes too), ``"all"``
    for every file (``validate``), ``"none"`` never (the reader, on open).
    """
    session_dir = Path(session_dir)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        return [f"{session_dir / SUCCESS_NAME} holds no manifest of the store"]
    problems = []
    for rel, expected in manifest["files"].items():
        path = session_dir / rel
        try:
            stat = path.stat()
        except OSError:
            problems.append(f"{rel} missing")
            continue
        if stat.st_size != expected.get("size"):
            problems.append(f"{rel} is {stat.st_size} bytes, the build wrote {expected.get('size')}")
        elif _hash_it(content, stat.st_mtime_ns, expected) and sha256_of(path) != expected.get("sha256"):
            problems.append(f"{rel} changed since the build (sha256 differs)")
    if not problems and content != "none":
        problems += _attrs_problem(session_dir, manifest)
    return problems


def _hash_it(content: str, mtime_ns: int, expected: dict[str, Any]) -> bool:
    return content == "all" or (content == "changed" and mtime_ns != expected.get("mtime_ns"))


def _attrs_problem(session_dir: Path, manifest: dict[str, Any]) -> list[str]:
    try:
        attrs = dict(zarr.open_group(session_dir / ZARR_NAME, mode="r", zarr_format=3).attrs)
    except Exception as exc:  # zarr raises several unrelated types for a bad store
        return [f"{ZARR_NAME} cannot be opened ({exc})"]
    if attrs_digest(attrs) != manifest.get("attrs_digest"):
        return [f"{ZARR_NAME} attributes differ from those the build wrote"]
    return []


# ---------------------------------------------------------------------------------------------
# Reading


def read_success(session_dir: Path) -> dict[str, Any] | None:
    """The completion marker's JSON, or None when the session is not complete."""
    path = Path(session_dir) / SUCCESS_NAME
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, json.JSONDecodeError) as exc:
        raise FormatError(f"{path}: unreadable completion marker ({exc}); "
                          f"{rerun_build_targets()}") from exc


def check_format(attrs: dict[str, Any], where: Path) -> None:
    """Refuse group attributes of another format or version, saying what to do."""
    name, version = attrs.get("format"), attrs.get("format_version")
    if name != FORMAT_NAME:
        raise FormatError(f"{where}: format is {name!r}, expected {FORMAT_NAME!r}; "
                          "this is not a uscenes-tools targets store")
    if version != FORMAT_VERSION:
        raise FormatError(
            f"{where}: format_version {version!r}, this reader reads {FORMAT_VERSION}; rebuild it "
            "with `uscenes-tools build-targets` or use the uscenes-tools version that wrote it "
            f"(provenance: {attrs.get('provenance', {}).get('code_version', 'unknown')})")


class _ShardCache:
    """LRU of whole-shard blocks: sequential single-frame reads cost one shard read per shard."""

    def __init__(self, max_shards: int) -> None:
        self.max_shards = max_shards
        self._blocks: OrderedDict[int, TargetsBlock] = OrderedDict()

    def get(self, shard: int) -> TargetsBlock | None:
        block = self._blocks.get(shard)
        if block is not None:
            self._blocks.move_to_end(shard)
        return block

    def put(self, shard: int, block: TargetsBlock) -> None:
        self._blocks[shard] = block
        self._blocks.move_to_end(shard)
        while len(self._blocks) > self.max_shards:
            self._blocks.popitem(last=False)


class TargetsReader:
    """Read a complete ``session_NN`` directory written by ``build-targets``.

    ``index`` holds the written rows of ``frames.parquet`` in row order (``index_all`` every
    RGB frame, dropped ones included). Per-frame metadata (stamps, poses, offsets) is loaded at
    open; grids and images are read on demand. ``targets(i)`` / ``rgb(i)`` read one frame, or
    a whole shard into a small LRU when access is sequential; loaders should prefer
    ``read_block`` over whole shards (``shard_ranges()``): ~0.4 ms/frame instead of ~2 ms.
    """

    def __init__(self, session_dir: Path, cache_shards: int = 2) -> None:
        self.path = Path(session_dir)
        self.rgb_offsets: np.ndarray | None = None  # (N + 1,) int64 once open; None names no frames
        self._marker = self._check_complete()
        self._root = self._open_group()
        self.attrs: dict[str, Any] = dict(self._root.attrs)
        self._arrays: dict[str, zarr.Array] = {}
        check_format(self.attrs, self.path / ZARR_NAME)
        problems = attrs_problems(self.attrs)
        if problems:
            raise FormatError(f"{self.path / ZARR_NAME}: attributes do not match the schema: "
                              + "; ".join(problems))
        self.session: int = int(self.attrs["session"])
        self.scenes: tuple[str, ...] = tuple(self.attrs["scenes"])
        self.grid = grid_from_attrs(self.attrs["grid"])
        self.polar = PolarConfig(**self.attrs["polar"])
        self._arrays = self._open_arrays()
        self._check_files()
        self.frames_per_shard = int(self._arrays["grid"].shards[0])
        self.index_all = self._read_index()
        self.index = self._written_rows(self.index_all)
        self._load_metadata()
        self._cache = _ShardCache(cache_shards)
        self._last_index = -2

    def _check_complete(self) -> dict[str, Any]:
        if not self.path.exists():
            raise FormatError(f"{self.path} does not exist; build it with "
                              "`uscenes-tools build-targets --session N --out DIR`")
        if not (self.path / ZARR_NAME).is_dir():
            raise FormatError(f"{self.path}: no {ZARR_NAME}; build it with "
                              "`uscenes-tools build-targets --session N --out DIR`")
        marker = read_success(self.path)
        if marker is None:
            raise FormatError(f"{self.path}: incomplete session (no {SUCCESS_NAME} marker); "
                              f"{rerun_build_targets('to resume it')}")
        return marker

    def _open_group(self) -> zarr.Group:
        try:
            return zarr.open_group(self.path / ZARR_NAME, mode="r", zarr_format=3)
        except Exception as exc:  # zarr raises several unrelated types for a bad store
            raise FormatError(f"{self.path / ZARR_NAME}: not a Zarr v3 group ({exc})") from exc

    def _open_arrays(self) -> dict[str, zarr.Array]:
        missing = [n for n in ARRAY_NAMES if n not in self._root]
        if missing:
            raise FormatError(f"{self.path / ZARR_NAME}: array(s) {', '.join(missing)} missing")
        return {name: self._root[name] for name in ARRAY_NAMES}

    def _check_files(self) -> None:
        """Refuse a store whose files are not what the build wrote: arrays whose length
        disagrees with ``num_frames``, a shard file missing (zarr would return zeros for it),
        a file missing or resized since the build (the manifest in ``_SUCCESS``, when present;
        contents are verified by the crc32c of every chunk as it is read)."""
        zarr_path = self.path / ZARR_NAME
        n = int(self.attrs["num_frames"])
        shapes = {spec.name: spec.shape(frames=n, grid_shape=self.grid.shape) for spec in ARRAYS
                  if spec.name != "rgb_bytes"}
        wrong = [f"{name} {self._arrays[name].shape}, expected {shape}" for name, shape in shapes.items()
                 if self._arrays[name].shape != shape]
        if wrong:
            raise FormatError(f"{zarr_path}: array shapes disagree with num_frames {n} and the grid: "
                              + "; ".join(wrong) + "; the session is inconsistent, rebuild it")
        missing = missing_shards(zarr_path, self._arrays)
        if missing:
            listed = ", ".join(f"{f.array}/{f.key} ({self._rows(f.array, f.start, f.stop)})" for f in missing[:5])
            more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            raise FormatError(f"{zarr_path}: {len(missing)} shard file(s) missing: {listed}{more}; zarr would "
                              f"read them as zeros; the store is damaged: {rerun_build_targets('to rebuild it')}")
        if "manifest" in self._marker:
            problems = manifest_problems(self.path, self._marker["manifest"], content="none")
            if problems:
                raise FormatError(f"{self.path}: the store differs from what the build wrote: "
                                  + "; ".join(problems[:5]) + f"; {rerun_build_targets('to repair it')}")

    def _rows(self, name: str, start: int, stop: int) -> str:
        """What rows ``[start, stop)`` of array ``name`` are, in frames."""
        if name == "sector":
            return "the sector mask"
        if name == "rgb_bytes":
            where = f"image bytes {start}..{stop - 1}"
            if self.rgb_offsets is None:
                return where
            first = int(np.searchsorted(self.rgb_offsets, start, side="right")) - 1
            last = int(np.searchsorted(self.rgb_offsets, stop, side="left")) - 1
            return f"{where}, frames {max(first, 0)}..{min(last, len(self.rgb_offsets) - 2)}"
        if name == "rgb_offsets":
            return f"image offsets of frames {start}..{stop - 1}"
        return f"frames {start}..{stop - 1}"

    def _read(self, name: str, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)`` of array ``name``; a chunk that fails its checksum (or does
        not decode) raises a ``FormatError`` naming the array, the shard file and its frames."""
        array = self._arrays[name]
        for shard in shard_files(name, array, start, stop):  # also deleted after open: not zeros
            if not (self.path / ZARR_NAME / name / shard.key).is_file():
                raise FormatError(f"{self.path / ZARR_NAME}: array {name!r}: shard file {shard.key} "
                                  f"({self._rows(name, shard.start, shard.stop)}) missing; zarr would read it "
                                  f"as zeros; the store is damaged: {rerun_build_targets('to rebuild it')}")
        try:
            with zarr.config.set(_ZARR_IO):
                return array[start:stop]
        except Exception as exc:  # the codec pipeline raises ValueError, RuntimeError, ...
            raise self._damaged(name, start, stop, exc) from exc

    def _damaged(self, name: str, start: int, stop: int, exc: Exception) -> FormatError:
        array = self._arrays[name]
        shards = shard_files(name, array, start, stop)
        bad = [f for f in shards if not self._readable(array, f)] or shards
        path = self.path / ZARR_NAME / name / bad[0].key if bad else self.path / ZARR_NAME / name
        rows = self._rows(name, bad[0].start, bad[0].stop) if bad else f"rows {start}..{stop - 1}"
        return FormatError(f"{self.path / ZARR_NAME}: array {name!r}: shard {path} ({rows}) cannot be read "
                           f"({type(exc).__name__}: {exc}); the store is damaged: "
                           f"{rerun_build_targets('to rebuild it')}")

    @staticmethod
    def _readable(array: zarr.Array, shard: ShardFile) -> bool:
        try:
            with zarr.config.set(_ZARR_IO):
                array[shard.start:shard.stop]
        except Exception:  # the same failure as the caller's, located
            return False
        return True

    def _read_index(self) -> pa.Table:
        path = self.path / INDEX_NAME
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise FormatError(f"{path}: cannot be read as Parquet ({exc})") from exc
        problems = index_problems(table)
        if problems:
            raise FormatError(f"{path}: does not match schemas/frames.schema.json: " + "; ".join(problems))
        return table.select(index_schema().names)

    def _written_rows(self, table: pa.Table) -> pa.Table:
        rows = table.column("row").to_numpy()
        written = table.take(np.flatnonzero(rows >= 0))
        written = written.take(np.argsort(written.column("row").to_numpy(), kind="stable"))
        n = int(self.attrs["num_frames"])
        if written.num_rows != n or not np.array_equal(written.column("row").to_numpy(), np.arange(n)):
            raise FormatError(f"{self.path / INDEX_NAME}: written rows are not 0..{n - 1} "
                              f"(found {written.num_rows}); the session is inconsistent, rebuild it")
        return written

    def _load_metadata(self) -> None:
        n = int(self.attrs["num_frames"])
        self.stamp_ns: np.ndarray = self._read("stamp_ns", 0, n)  # (N,) int64
        self.T_world_ref: np.ndarray = self._read("T_world_ref", 0, n)  # (N, 4, 4) float64
        self.scene_index: np.ndarray = self._read("scene_index", 0, n)  # (N,) int32
        self.frame_index: np.ndarray = self._read("frame_index", 0, n)  # (N,) int32
        self.camera_K: np.ndarray = self._read("camera_K", 0, n)  # (N, 3, 3) float64
        self.camera_D: np.ndarray = self._read("camera_D", 0, n)  # (N, NUM_DISTORTION) float64
        self.T_ref_camera: np.ndarray = self._read("T_ref_camera", 0, n)  # (N, 4, 4) float64
        self.rgb_offsets = self._read("rgb_offsets", 0, n + 1)  # (N + 1,) int64
        self.sector: np.ndarray = self._read("sector", 0, self.grid.shape[0])  # (X, Y) bool
        total = self._arrays["rgb_bytes"].shape[0]
        if self.rgb_offsets[0] != 0 or self.rgb_offsets[-1] != total:
            raise FormatError(f"{self.path / ZARR_NAME}: rgb_offsets run {self.rgb_offsets[0]}.."
                              f"{self.rgb_offsets[-1]}, rgb_bytes holds {total} bytes; the session is "
                              "inconsistent, rebuild it")
        self.rgb_encoding: tuple[str, ...] = tuple(self.index.column("rgb_encoding").to_pylist())
        self.rgb_width = self.index.column("rgb_width").to_numpy()
        self.rgb_height = self.index.column("rgb_height").to_numpy()
        self.camera_distortion_model: tuple[str, ...] = tuple(
            self.index.column("camera_distortion_model").to_pylist())

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    def _check_row(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"{self.path}: frame {i} out of range [0, {len(self)})")
        return i

    def shard_ranges(self) -> Iterator[tuple[int, int]]:
        """``(start, stop)`` of every whole shard of the per-frame arrays, in order."""
        for start in range(0, len(self), self.frames_per_shard):
            yield start, min(start + self.frames_per_shard, len(self))

    def _cached_block(self, i: int) -> TargetsBlock | None:
        """The cached shard holding frame ``i``; loads it when access looks sequential."""
        shard = i // self.frames_per_shard
        block = self._cache.get(shard)
        if block is None and i == self._last_index + 1:
            start = shard * self.frames_per_shard
            block = self.read_block(start, min(start + self.frames_per_shard, len(self)))
            self._cache.put(shard, block)
        self._last_index = i
        return block

    def rgb(self, i: int) -> tuple[bytes, str]:
        """Image bytes of frame ``i`` as they came from the log, and their encoding."""
        i = self._check_row(i)
        block = self._cached_block(i)
        if block is not None:
            return block.rgb(i - block.start), self.rgb_encoding[i]
        lo, hi = int(self.rgb_offsets[i]), int(self.rgb_offsets[i + 1])
        return self._read("rgb_bytes", lo, hi).tobytes(), self.rgb_encoding[i]

    def camera(self, i: int) -> FrameCamera:
        """The camera geometry of frame ``i``: intrinsics at the stored image's size, distortion,
        and the camera optical frame in the BEV reference frame."""
        i = self._check_row(i)
        return FrameCamera(K=self.camera_K[i], D=self.camera_D[i],
                           distortion_model=self.camera_distortion_model[i],
                           width=int(self.rgb_width[i]), height=int(self.rgb_height[i]),
                           T_ref_camera=self.T_ref_camera[i])

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` decoded to (H, W, 3) uint8 RGB (mono images are repeated to 3 channels)."""
        data, encoding = self.rgb(i)
        return decode_image(data, encoding, int(self.rgb_width[i]), int(self.rgb_height[i]))

    def targets(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """grid (X, Y) uint8, observed (X, Y) bool, visible (X, Y) bool of frame ``i``."""
        i = self._check_row(i)
        block = self._cached_block(i)
        if block is not None:
            k = i - block.start
            return block.grid[k], block.observed[k], block.visible[k]
        return tuple(self._read(name, i, i + 1)[0] for name in _GRID_ARRAYS)  # type: ignore[return-value]

    def read_block(self, start: int, stop: int) -> TargetsBlock:
        """Frames ``[start, stop)`` in one read per array (fastest when shard-aligned)."""
        if not 0 <= start <= stop <= len(self):
            raise IndexError(f"{self.path}: block [{start}, {stop}) out of range [0, {len(self)}]")
        lo, hi = int(self.rgb_offsets[start]), int(self.rgb_offsets[stop])
        arrays = {name: self._read(name, start, stop) for name in _GRID_ARRAYS}
        rgb_bytes = self._read("rgb_bytes", lo, hi)
        return TargetsBlock(
            start=start, **arrays, rgb_bytes=rgb_bytes,
            rgb_offsets=self.rgb_offsets[start:stop + 1] - lo, stamp_ns=self.stamp_ns[start:stop],
            T_world_ref=self.T_world_ref[start:stop], scene_index=self.scene_index[start:stop],
            frame_index=self.frame_index[start:stop], camera_K=self.camera_K[start:stop],
            camera_D=self.camera_D[start:stop], T_ref_camera=self.T_ref_camera[start:stop],
            rgb_encoding=self.rgb_encoding[start:stop],
            rgb_width=self.rgb_width[start:stop], rgb_height=self.rgb_height[start:stop])


def session_pipeline(reader: TargetsReader, overrides: Sequence[str] = ()) -> PipelineConfig:
    """The definition the targets were built with (from the store's attributes), with
    ``overrides``; checked as a definition file is, problems named by their override."""
    return definition_from_dict(reader.attrs["pipeline"], f"{reader.path / ZARR_NAME} attrs.pipeline",
                                list(overrides))


def decode_image(data: bytes, encoding: str, width: int = 0, height: int = 0) -> np.ndarray:
    """Image bytes (jpeg/png or raw rgb8/bgr8/mono8) -> (H, W, 3) uint8 RGB.

    Raises ``FormatError`` when the bytes do not decode or do not match ``width x height``.
    """
    import cv2

    if encoding in ("jpeg", "png"):
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FormatError(f"{encoding} image of {len(data)} bytes does not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(encoding)
    if channels is None:
        raise FormatError(f"unknown image encoding {encoding!r}; expected jpeg, png, rgb8, bgr8, mono8")
    if len(data) != width * height * channels:
        raise FormatError(f"{encoding} image of {len(data)} bytes, expected {width}x{height}x{channels}")
    pixels = np.frombuffer(data, np.uint8).reshape(height, width, channels)
    if encoding == "bgr8":
        return pixels[..., ::-1].copy()
    return np.repeat(pixels, 3, axis=2) if channels == 1 else pixels.copy()
