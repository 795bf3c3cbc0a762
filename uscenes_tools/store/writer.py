"""Writing a store: its attributes and the shard-aligned ``TargetsWriter``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec

from .. import targets_format
from ..config import GridConfig, PipelineConfig, StoreConfig
from ..errors import FormatError
from ..masks import cell_centres
from ..targets_format import (
    CODES,
    FORMAT_NAME,
    FORMAT_VERSION,
    FRAME_COORDINATES,
)
from .codecs import InlineZstdCodec
from .index import grid_attrs, polar_attrs
from .layout import (
    RGB_CHUNK_BYTES,
    RGB_CHUNKS_PER_SHARD,
    SMALL_SHARDS_PER_BIG,
    WRITE_EVERY_CHUNK,
    ZARR_IO,
    block_specs,
)
from .records import TargetsBlock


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
        with zarr.config.set(ZARR_IO):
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
        return (frames_per_shard, *rest), (frames_per_shard * SMALL_SHARDS_PER_BIG, *rest)
    return (RGB_CHUNK_BYTES,), (RGB_CHUNK_BYTES * RGB_CHUNKS_PER_SHARD,)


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
        codecs = (InlineZstdCodec(level=cfg.compression_level), Crc32cCodec())  # zstd's metadata and bytes
        appenders = {}
        for spec in targets_format.ARRAYS:
            shape = spec.shape(frames=0, grid_shape=grid.shape)
            if spec.layout == "static":
                array = self._root.create_array(spec.name, shape=shape, chunks=shape, dtype=spec.dtype,
                                                compressors=codecs, fill_value=spec.fill_value,
                                                dimension_names=spec.dims, config=WRITE_EVERY_CHUNK)
                array[...] = self._static_values(spec.name, grid, sector)
                continue
            chunks, shards = _chunking(spec.layout, shape, cfg.frames_per_shard)
            attributes = {"coordinates": " ".join(FRAME_COORDINATES)} if spec.layout == "grid" else {}
            array = self._root.create_array(spec.name, shape=shape, chunks=chunks, shards=shards,
                                            dtype=spec.dtype, compressors=codecs, fill_value=spec.fill_value,
                                            dimension_names=spec.dims, attributes=attributes,
                                            config=WRITE_EVERY_CHUNK)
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
        for spec in block_specs():
            values = np.asarray(block.arrays[spec.name])
            if spec.dims[0] == "frame_edge":  # the block's offsets into its bytes, made the store's
                values = values[1:] + self._rgb_written
            self._appenders[spec.name].append(values)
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


