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

from .. import targets_format
from ..config import PipelineConfig, definition_from_dict
from ..errors import FormatError, rerun_build_targets
from ..targets_format import (
    FORMAT_NAME,
    FORMAT_VERSION,
)
from .arrays import StoreArrays, frame_rows
from .index import attrs_problems, grid_from_attrs, index_problems, index_schema, polar_from_attrs
from .integrity import manifest_problems
from .layout import INDEX_NAME, SUCCESS_NAME, ZARR_NAME, block_specs
from .records import FrameCamera, TargetsBlock

# What ``targets(i)`` returns, in this order.
TARGET_ARRAYS = ("grid", "observed", "visible")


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
    RGB frame, dropped ones included). The small per-frame arrays (stamps, poses, cameras,
    offsets: layout ``frame`` in ``targets_format.ARRAYS``) and the static ones (``sector``)
    are loaded at open and read as attributes (``reader.stamp_ns`` (N,) int64,
    ``reader.T_world_ref`` (N, 4, 4), ...); grids and images are read on demand.
    ``targets(i)`` / ``rgb(i)`` read one frame, or a whole shard into a small LRU when access
    is sequential; loaders should prefer ``read_block`` over whole shards (``shard_ranges()``):
    ~0.4 ms/frame instead of ~2 ms.
    """

    def __init__(self, session_dir: Path, cache_shards: int = 2) -> None:
        self.path = Path(session_dir)
        self._loaded: dict[str, np.ndarray] = {}  # arrays read at open, by name
        self._marker = self._check_complete()
        self.store = StoreArrays(self.path / ZARR_NAME)
        self.attrs: dict[str, Any] = self.store.attrs
        check_format(self.attrs, self.path / ZARR_NAME)
        problems = attrs_problems(self.attrs)
        if problems:
            raise FormatError(f"{self.path / ZARR_NAME}: attributes do not match the schema: "
                              + "; ".join(problems))
        self.session: int = int(self.attrs["session"])
        self.scenes: tuple[str, ...] = tuple(self.attrs["scenes"])
        self.grid = grid_from_attrs(self.attrs["grid"])
        self.polar = polar_from_attrs(self.attrs["polar"])
        self._check_files()
        self.frames_per_shard = self.store.frames_per_block()
        self.index_all = self._read_index()
        self.index = self._written_rows(self.index_all)
        self._load_arrays()
        self._load_index_columns()
        self._cache = _ShardCache(cache_shards)
        self._last_index = -2

    def __getattr__(self, name: str) -> np.ndarray:
        # The arrays loaded at open, by their names in targets_format.ARRAYS. ``__dict__``, not
        # ``self._loaded``: this is only called when normal lookup fails, also before __init__ ran.
        loaded = self.__dict__.get("_loaded", {})
        if name in loaded:
            return loaded[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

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

    def _check_files(self) -> None:
        """Refuse a store whose files are not what the build wrote: an array missing, or one
        whose dtype, shape or dimensions disagree with the format, ``num_frames`` and the grid
        (``StoreArrays.layout_problems``), a shard file missing (zarr would return zeros for
        it), a file missing or resized since the build (the manifest in ``_SUCCESS``, when
        present; contents are verified by the crc32c of every chunk as it is read)."""
        zarr_path = self.path / ZARR_NAME
        absent = self.store.missing_arrays()
        if absent:
            raise FormatError(f"{zarr_path}: array(s) {', '.join(absent)} missing")
        n = int(self.attrs["num_frames"])
        wrong = self.store.layout_problems(n, self.grid.shape)
        if wrong:
            raise FormatError(f"{zarr_path}: arrays disagree with the format, num_frames {n} and the grid: "
                              + "; ".join(wrong) + "; the session is inconsistent, rebuild it")
        missing = self.store.missing_shards()
        if missing:
            raise self.store.missing(missing[0], others=len(missing) - 1)
        if "manifest" in self._marker:
            problems = manifest_problems(self.path, self._marker["manifest"], content="none")
            if problems:
                raise FormatError(f"{self.path}: the store differs from what the build wrote: "
                                  + "; ".join(problems[:5]) + f"; {rerun_build_targets('to repair it')}")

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

    def _load_arrays(self) -> None:
        """Every small per-frame array (layout ``frame``) and every static one, whole."""
        for spec in targets_format.ARRAYS:
            if spec.layout in ("frame", "static"):
                self._loaded[spec.name] = self.store.read_all(spec.name)
        offsets, total = self._loaded["rgb_offsets"], self.store.shape("rgb_bytes")[0]
        if offsets[0] != 0 or offsets[-1] != total:
            raise FormatError(f"{self.path / ZARR_NAME}: rgb_offsets run {offsets[0]}..{offsets[-1]}, "
                              f"rgb_bytes holds {total} bytes; the session is inconsistent, rebuild it")
        self.store.rgb_offsets = offsets  # damaged image bytes then name their frames

    def _load_index_columns(self) -> None:
        self.rgb_encoding: tuple[str, ...] = tuple(self.index.column("rgb_encoding").to_pylist())
        self.rgb_width = self.index.column("rgb_width").to_numpy()
        self.rgb_height = self.index.column("rgb_height").to_numpy()
        self.camera_distortion_model: tuple[str, ...] = tuple(
            self.index.column("camera_distortion_model").to_pylist())

    def __len__(self) -> int:
        return int(self.attrs["num_frames"])

    def _check_row(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"{self.path}: frame {i} out of range [0, {len(self)})")
        return i

    def shard_ranges(self) -> Iterator[tuple[int, int]]:
        """``(start, stop)`` of every whole shard of the per-frame arrays, in order."""
        return self.store.block_ranges(len(self))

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
        return self.store.read("rgb_bytes", lo, hi).tobytes(), self.rgb_encoding[i]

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
        return tuple(self.store.read(name, i, i + 1)[0] for name in TARGET_ARRAYS)  # type: ignore[return-value]

    def read_block(self, start: int, stop: int) -> TargetsBlock:
        """Frames ``[start, stop)`` in one read per array (fastest when shard-aligned)."""
        if not 0 <= start <= stop <= len(self):
            raise IndexError(f"{self.path}: block [{start}, {stop}) out of range [0, {len(self)}]")
        arrays = {}
        for spec in block_specs():
            lo, hi = frame_rows(spec, start, stop, self.rgb_offsets)
            loaded = self._loaded.get(spec.name)
            arrays[spec.name] = loaded[lo:hi] if loaded is not None else self.store.read(spec.name, lo, hi)
        arrays["rgb_offsets"] = arrays["rgb_offsets"] - self.rgb_offsets[start]  # relative to the block's bytes
        return TargetsBlock(start=start, arrays=arrays, rgb_encoding=self.rgb_encoding[start:stop],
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
