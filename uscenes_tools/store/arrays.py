"""A store's arrays as read by everyone who reads them (``TargetsReader``, ``validate``): the
Zarr v3 group opened once, the shard files each array's shape implies, and rows read with
any damage located (``DamagedStoreError``: the shard file, the array and the frames it holds).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from .. import targets_format
from ..errors import DamagedStoreError, FormatError
from ..targets_format import ArraySpec
from .layout import UNSHARDED_BLOCK_FRAMES, ZARR_IO

_MISSING = "is missing (zarr would read it as zeros)"


def open_group(zarr_path: Path) -> zarr.Group:
    """The Zarr v3 group at ``zarr_path``, opened read-only (``FormatError`` if it is none)."""
    try:
        return zarr.open_group(zarr_path, mode="r", zarr_format=3)
    except Exception as exc:  # zarr raises several unrelated types for a bad store
        raise FormatError(f"{zarr_path}: not a Zarr v3 group ({exc})") from exc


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


def describe_rows(name: str, start: int, stop: int, rgb_offsets: np.ndarray | None = None) -> str:
    """What rows ``[start, stop)`` of array ``name`` hold, in frames: ``frames 32..47``; image
    bytes name their frames too once ``rgb_offsets`` (N + 1,) are known."""
    spec = next((s for s in targets_format.ARRAYS if s.name == name), None)
    if spec is not None and spec.layout == "static":
        return f"the {name} array (the same for every frame)"
    if name == "rgb_bytes":
        where = f"image bytes {start}..{stop - 1}"
        if rgb_offsets is None:
            return where
        first = int(np.searchsorted(rgb_offsets, start, side="right")) - 1
        last = int(np.searchsorted(rgb_offsets, stop, side="left")) - 1
        return f"{where}, frames {max(first, 0)}..{min(last, len(rgb_offsets) - 2)}"
    if name == "rgb_offsets":
        return f"image offsets of frames {start}..{stop - 1}"
    return f"frames {start}..{stop - 1}"


def frame_rows(spec: ArraySpec, start: int, stop: int, rgb_offsets: np.ndarray | None) -> tuple[int, int]:
    """The rows ``[lo, hi)`` of array ``spec`` that hold frames ``[start, stop)``: the same rows
    for a per-frame array, one more for the offsets (``frame_edge``), the frames' bytes of the
    image bytes (which only ``rgb_offsets`` (N + 1,) int64 locate)."""
    if spec.dims[0] == "byte":
        if rgb_offsets is None:
            raise ValueError(f"the rows of {spec.name} that hold frames need the image offsets")
        return int(rgb_offsets[start]), int(rgb_offsets[stop])
    if spec.dims[0] == "frame_edge":
        return start, stop + 1
    return start, stop


class StoreArrays:
    """The arrays of one ``targets.zarr`` of the format (``targets_format.ARRAYS``) that exist,
    opened for reading; ``read`` raises a ``DamagedStoreError`` naming the shard file when rows
    cannot be read as the build wrote them, instead of returning zeros or garbage."""

    def __init__(self, zarr_path: Path) -> None:
        self.path = Path(zarr_path)
        self.group = open_group(self.path)
        self.attrs: dict[str, Any] = dict(self.group.attrs)
        self.arrays: dict[str, zarr.Array] = {spec.name: self.group[spec.name]
                                              for spec in targets_format.ARRAYS if spec.name in self.group}
        # Once known, damage to the image bytes names the frames whose images it holds.
        self.rgb_offsets: np.ndarray | None = None

    def missing_arrays(self) -> list[str]:
        """Arrays of the format that the store does not hold."""
        return [spec.name for spec in targets_format.ARRAYS if spec.name not in self.arrays]

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self.arrays[name].shape)

    def layout_problems(self, num_frames: int, grid_shape: tuple[int, int]) -> list[str]:
        """How the arrays present differ from the format: dtype, shape (for ``num_frames``
        frames and the grid; the image bytes' length is the offsets' to check) and Zarr
        ``dimension_names``, one line each."""
        problems = []
        for spec in targets_format.ARRAYS:
            array = self.arrays.get(spec.name)
            if array is None:
                continue
            if str(array.dtype) != spec.dtype:
                problems.append(f"{spec.name}: dtype {array.dtype}, expected {spec.dtype}")
            expected = spec.shape(frames=num_frames, grid_shape=grid_shape)
            if spec.layout != "bytes" and array.shape != expected:
                problems.append(f"{spec.name}: shape {array.shape}, expected {expected}")
            dims = tuple(array.metadata.dimension_names or ())
            if dims != spec.dims:
                problems.append(f"{spec.name}: dimension_names {dims}, expected {spec.dims}")
        return problems

    def missing_shards(self) -> list[ShardFile]:
        """Every shard file that the shapes imply and that does not exist."""
        return missing_shards(self.path, self.arrays)

    def missing(self, shard: ShardFile, others: int = 0) -> DamagedStoreError:
        """The error of a shard file that does not exist (``others``: more that do not either)."""
        return self._damaged(shard, _MISSING, others)

    def _damaged(self, shard: ShardFile, reason: str, others: int = 0) -> DamagedStoreError:
        rows = describe_rows(shard.array, shard.start, shard.stop, self.rgb_offsets)
        return DamagedStoreError(self.path, shard.array, shard.key, rows, reason, others)

    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)`` of array ``name``. A shard file missing (also one deleted since
        the store was opened) or failing its checksums raises a ``DamagedStoreError`` naming it."""
        array = self.arrays[name]
        for shard in shard_files(name, array, start, stop):
            if not (self.path / name / shard.key).is_file():
                raise self.missing(shard)
        try:
            with zarr.config.set(ZARR_IO):
                return array[start:stop]
        except Exception as exc:  # the codec pipeline raises ValueError, RuntimeError, ...
            raise self._located(name, start, stop, exc) from exc

    def read_all(self, name: str) -> np.ndarray:
        """Every row of array ``name``."""
        return self.read(name, 0, self.shape(name)[0])

    def _located(self, name: str, start: int, stop: int, exc: Exception) -> DamagedStoreError:
        """The error of the first shard of rows ``[start, stop)`` that does not decode alone (a
        read over many shards fails as a whole; the message must name the damaged one)."""
        shards = shard_files(name, self.arrays[name], start, stop)
        bad = next((f for f in shards if not self._decodes(f)), shards[0])
        return self._damaged(bad, f"does not decode ({type(exc).__name__}: {exc})")

    def _decodes(self, shard: ShardFile) -> bool:
        try:
            with zarr.config.set(ZARR_IO):
                self.arrays[shard.array][shard.start:shard.stop]
        except Exception:  # the same failure as the caller's, located
            return False
        return True

    def frames_per_block(self) -> int:
        """Frames read at once over the whole store: one shard of the grid arrays (reads of
        whole shards are the fast ones)."""
        shards = self.arrays["grid"].shards
        return int(shards[0]) if shards else UNSHARDED_BLOCK_FRAMES

    def block_ranges(self, num_frames: int) -> Iterator[tuple[int, int]]:
        """``(start, stop)`` of every block of ``frames_per_block`` frames, in order."""
        step = self.frames_per_block()
        for start in range(0, num_frames, step):
            yield start, min(start + step, num_frames)
