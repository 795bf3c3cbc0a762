"""Reading a complete store: ``TargetsReader``, its completion marker and its images."""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from ..config import PipelineConfig, PolarConfig, definition_from_dict
from ..errors import FormatError, rerun_build_targets
from ..targets_format import (
    ARRAY_NAMES,
    ARRAYS,
    FORMAT_NAME,
    FORMAT_VERSION,
)
from .index import attrs_problems, grid_from_attrs, index_problems, index_schema
from .integrity import ShardFile, manifest_problems, missing_shards, shard_files
from .layout import GRID_ARRAYS, INDEX_NAME, SUCCESS_NAME, ZARR_IO, ZARR_NAME
from .records import FrameCamera, TargetsBlock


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
            with zarr.config.set(ZARR_IO):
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
            with zarr.config.set(ZARR_IO):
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
        return tuple(self._read(name, i, i + 1)[0] for name in GRID_ARRAYS)  # type: ignore[return-value]

    def read_block(self, start: int, stop: int) -> TargetsBlock:
        """Frames ``[start, stop)`` in one read per array (fastest when shard-aligned)."""
        if not 0 <= start <= stop <= len(self):
            raise IndexError(f"{self.path}: block [{start}, {stop}) out of range [0, {len(self)}]")
        lo, hi = int(self.rgb_offsets[start]), int(self.rgb_offsets[stop])
        arrays = {name: self._read(name, start, stop) for name in GRID_ARRAYS}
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
