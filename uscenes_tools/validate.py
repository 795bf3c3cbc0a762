"""``validate``: check a built session against its schemas and invariants, listing every violation.

Checks (each failing check reports up to ``MAX_EXAMPLES`` examples and a count):

- completeness: the directory, ``_SUCCESS``, ``targets.zarr``, ``frames.parquet`` present and
  readable;
- manifest (when ``_SUCCESS`` holds one, as every build writes): every file the build wrote is
  there with its size and sha256, and the group attributes are the ones written;
- attributes: format name and version, ``schemas/targets.schema.json``;
- arrays: present, dtypes and shapes consistent with ``num_frames`` and the grid, every shard
  file the shape implies present (zarr would read a missing one as zeros), every shard
  readable (chunks carry crc32c, so a corrupted shard is caught here, with its path);
- index: ``schemas/frames.schema.json``, written rows == ``num_frames`` == ``_SUCCESS``, rows
  0..N-1 once each, drop reasons known and present exactly for dropped frames, scene names and
  stamps equal to the arrays;
- targets: grid values in {0, 1, 2} (free and occupied disjoint by encoding), observed == free
  or occupied, visible within the sector, sector equal to the polar definition, index cell
  fractions equal to the arrays, poses rigid;
- cameras: per frame, finite intrinsics (``camera_K`` at the stored image's size) with positive
  focal lengths and the principal point inside the image, a rigid ``T_ref_camera``, and the
  visible mask equal to the one its K and T give (undistorted pinhole, as the build makes it);
  the ``x`` / ``y`` coordinates are the grid's cell centres;
- images: offsets start at 0, increase, end at the byte count; every image decodes
  (header + 1/8-scale decode) with the size the index gives.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from .align import DropReason, check_image
from .camera_checks import intrinsics_problem, rigid_transforms
from .config import GridConfig, PolarConfig
from .errors import FormatError, rerun_build_targets
from .masks import camera_visible_mask, cell_centres, sector_mask
from .records import CameraInfo, ImageFrame
from .store import (
    INDEX_NAME,
    SUCCESS_NAME,
    ZARR_NAME,
    attrs_problems,
    check_format,
    grid_from_attrs,
    index_problems,
    manifest_problems,
    missing_shards,
    shard_files,
)
from .targets_format import ARRAYS, CODES, FREE, OCCUPIED, UNKNOWN

log = logging.getLogger(__name__)

MAX_EXAMPLES = 10
FRACTION_TOLERANCE = 1e-5  # float32 storage of the index fractions


@dataclass
class _Problems:
    """Violations grouped by check; examples capped so a broken session stays readable."""

    examples: dict[str, list[str]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def add(self, check: str, message: str) -> None:
        self.counts[check] = self.counts.get(check, 0) + 1
        examples = self.examples.setdefault(check, [])
        if len(examples) < MAX_EXAMPLES:
            examples.append(message)

    def lines(self) -> list[str]:
        out = []
        for check, examples in self.examples.items():
            out += [f"{check}: {m}" for m in examples]
            if self.counts[check] > len(examples):
                out.append(f"{check}: ... and {self.counts[check] - len(examples)} more")
        return out


@dataclass(frozen=True)
class ValidationReport:
    session_dir: Path
    num_frames: int
    checks: tuple[str, ...]  # checks that ran
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


def validate_session(session_dir: Path) -> ValidationReport:
    """Run every check on ``session_dir`` (``<out>/session_NN``); never raises for bad data."""
    session_dir = Path(session_dir)
    problems = _Problems()
    checker = _Checker(session_dir, problems)
    ran = checker.run()
    return ValidationReport(session_dir, checker.num_frames, tuple(ran), tuple(problems.lines()))


class _Checker:
    def __init__(self, session_dir: Path, problems: _Problems) -> None:
        self.dir = session_dir
        self.p = problems
        self.num_frames = 0
        self.attrs: dict[str, Any] = {}
        self.arrays: dict[str, zarr.Array] = {}
        self.index: pa.Table | None = None
        self._visible_cache: dict[tuple[bytes, bytes, int, int], np.ndarray] = {}

    def run(self) -> list[str]:
        ran = ["completeness"]
        if not self.dir.exists():
            self.p.add("completeness", f"{self.dir} does not exist; pass the session directory that "
                                       "build-targets wrote (OUT/session_NN)")
            return ran
        marker = self._completeness()
        root = self._open_root()
        if root is None:
            return ran
        ran.append("attributes")
        if not self._attributes(root):
            return ran
        ran += ["arrays", "index"]
        arrays_ok = self._arrays(root)
        self._shard_files()
        index_ok = self._index(marker)
        if marker is not None and "manifest" in marker:
            ran.append("manifest")
            for message in manifest_problems(self.dir, marker["manifest"], content="all"):
                self.p.add("manifest", message)
        if arrays_ok:
            ran += ["targets", "images", "poses", "cameras"]
            self._frames(index_ok)
        return ran

    # -- structure ------------------------------------------------------------------------
    def _completeness(self) -> dict[str, Any] | None:
        path = self.dir / SUCCESS_NAME
        if not path.is_file():
            self.p.add("completeness", f"{path} missing: the build did not finish; "
                                              f"{rerun_build_targets()}")
            return None
        try:
            return json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            self.p.add("completeness", f"{path} unreadable: {exc}")
            return None

    def _open_root(self) -> zarr.Group | None:
        path = self.dir / ZARR_NAME
        try:
            return zarr.open_group(path, mode="r", zarr_format=3)
        except Exception as exc:  # zarr raises several unrelated types for a bad store
            self.p.add("completeness", f"{path} is not a readable Zarr v3 group: {exc}")
            return None

    def _attributes(self, root: zarr.Group) -> bool:
        self.attrs = dict(root.attrs)
        try:
            check_format(self.attrs, self.dir / ZARR_NAME)
        except FormatError as exc:
            self.p.add("attributes", str(exc))
            return False
        for message in attrs_problems(self.attrs):
            self.p.add("attributes", message)
        self.num_frames = int(self.attrs.get("num_frames", 0))
        return "grid" in self.attrs and "polar" in self.attrs

    def _arrays(self, root: zarr.Group) -> bool:
        grid_shape = tuple(self.attrs["grid"]["shape"])
        ok = True
        for spec in ARRAYS:
            if spec.name not in root:
                self.p.add("arrays", f"array {spec.name!r} missing")
                ok = False
                continue
            array = self.arrays[spec.name] = root[spec.name]
            if str(array.dtype) != spec.dtype:
                self.p.add("arrays", f"{spec.name}: dtype {array.dtype}, expected {spec.dtype}")
                ok = False
            expected = spec.shape(frames=self.num_frames, grid_shape=grid_shape)
            if spec.name != "rgb_bytes" and array.shape != expected:
                self.p.add("arrays", f"{spec.name}: shape {array.shape}, expected {expected}")
                ok = False
            if tuple(array.metadata.dimension_names or ()) != spec.dims:
                self.p.add("arrays", f"{spec.name}: dimension_names {array.metadata.dimension_names}, "
                                     f"expected {spec.dims}")
        return ok

    def _shard_files(self) -> None:
        """Every shard the shapes imply must exist: zarr reads a missing one as zeros."""
        for shard in missing_shards(self.dir / ZARR_NAME, self.arrays):
            self.p.add("arrays", f"{shard.array}: shard file {self.dir / ZARR_NAME / shard.array / shard.key} "
                                 f"missing ({self._rows(shard.array, shard.start, shard.stop)}); zarr would "
                                 "read it as zeros")

    def _rows(self, name: str, start: int, stop: int) -> str:
        if name == "sector":
            return "the sector mask"
        if name == "rgb_bytes":
            return f"image bytes {start}..{stop - 1}"
        return f"frames {start}..{stop - 1}"

    # -- index ----------------------------------------------------------------------------
    def _index(self, marker: dict[str, Any] | None) -> bool:
        path = self.dir / INDEX_NAME
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            self.p.add("index", f"{path} cannot be read: {exc}")
            return False
        schema_problems = index_problems(table)
        for message in schema_problems:
            self.p.add("index", message)
        if schema_problems:
            return False
        self.index = table
        self._index_rows(table, marker)
        return True

    def _index_rows(self, table: pa.Table, marker: dict[str, Any] | None) -> None:
        rows = table.column("row").to_numpy()
        written = np.sort(rows[rows >= 0])
        if written.size != self.num_frames or not np.array_equal(written, np.arange(self.num_frames)):
            self.p.add("index", f"written rows are not 0..{self.num_frames - 1} once each "
                                f"({written.size} rows >= 0, {np.unique(written).size} distinct)")
        if marker is not None and marker.get("num_frames") != self.num_frames:
            self.p.add("index", f"{SUCCESS_NAME} says {marker.get('num_frames')} frames, attrs {self.num_frames}")
        self._drop_reasons(rows, table.column("drop_reason").to_pylist())
        self._scene_names(table.column("scene_index").to_pylist(), table.column("scene").to_pylist())

    def _drop_reasons(self, rows: np.ndarray, reasons: list[str | None]) -> None:
        """A known reason exactly on dropped rows; attrs.drops equal to the index's counts."""
        counted = dict(Counter(r for r in reasons if r is not None))
        if "drops" in self.attrs and self.attrs["drops"] != counted:
            self.p.add("index", f"attrs.drops {self.attrs['drops']} but the index drops {counted}")
        known = {r.value for r in DropReason}
        for k, (row, reason) in enumerate(zip(rows, reasons, strict=True)):
            if (row >= 0) == (reason is not None):
                self.p.add("index", f"index row {k}: row {row} with drop_reason {reason!r}")
            elif reason is not None and reason not in known:
                self.p.add("index", f"index row {k}: unknown drop_reason {reason!r}")

    def _scene_names(self, scene_index: list[int], names: list[str]) -> None:
        scenes = self.attrs.get("scenes", [])
        for k, (i, name) in enumerate(zip(scene_index, names, strict=True)):
            if not 0 <= i < len(scenes) or scenes[i] != name:
                self.p.add("index", f"index row {k}: scene {name!r} at scene_index {i}, attrs.scenes {scenes}")

    # -- per frame ------------------------------------------------------------------------
    def _frames(self, index_ok: bool) -> None:
        written = self._written_index() if index_ok and self.index is not None else None
        offsets = self._offsets()
        sector = self._sector()
        self._coordinates()
        for start, stop in self._blocks():
            self._block_targets(start, stop, sector, written)
            self._block_metadata(start, stop, written)
            self._block_cameras(start, stop, written)
            if offsets is not None:
                self._block_images(start, stop, offsets, written)

    def _written_index(self) -> dict[str, np.ndarray]:
        """Index columns laid out by array row (N,); ``present`` marks rows the index has."""
        rows = self.index.column("row").to_numpy()
        keep = np.flatnonzero((rows >= 0) & (rows < self.num_frames))
        table, at = self.index.take(keep), rows[keep]
        out: dict[str, np.ndarray] = {"present": np.zeros(self.num_frames, bool)}
        out["present"][at] = True
        for name in ("stamp_ns", "scene_index", "frame_index", "rgb_width", "rgb_height"):
            out[name] = np.full(self.num_frames, -1, np.int64)
            out[name][at] = table.column(name).to_numpy()
        for name in ("frac_occupied", "frac_free", "frac_unknown"):
            out[name] = np.full(self.num_frames, np.nan)
            out[name][at] = table.column(name).to_numpy(zero_copy_only=False)
        out["rgb_encoding"] = np.full(self.num_frames, "", dtype=object)
        out["rgb_encoding"][at] = table.column("rgb_encoding").to_pylist()
        return out

    def _blocks(self) -> Iterator[tuple[int, int]]:
        step = int(self.arrays["grid"].shards[0]) if self.arrays["grid"].shards else 64
        for start in range(0, self.num_frames, step):
            yield start, min(start + step, self.num_frames)

    def _read(self, name: str, start: int, stop: int) -> np.ndarray | None:
        array = self.arrays[name]
        try:
            return array[start:stop]
        except Exception as exc:  # the codec pipeline raises ValueError, RuntimeError, ...
            shards = shard_files(name, array, start, stop)
            where = "; ".join(f"shard {self.dir / ZARR_NAME / name / f.key} ({self._rows(name, f.start, f.stop)})"
                              for f in shards[:3])
            self.p.add("arrays", f"{name}[{start}:{stop}] cannot be read (corrupted shard?): {where}: {exc}")
            return None

    def _sector(self) -> np.ndarray | None:
        sector = self._read("sector", 0, self.arrays["sector"].shape[0])
        expected = sector_mask(self._grid_config(), PolarConfig(**self.attrs["polar"]))
        if sector is not None and not np.array_equal(sector, expected):
            self.p.add("targets", f"sector differs from the polar definition in "
                                  f"{np.count_nonzero(sector != expected)} cells")
        return sector

    def _block_targets(self, start: int, stop: int, sector: np.ndarray | None,
                       written: dict[str, np.ndarray] | None) -> None:
        grid, observed, visible = (self._read(n, start, stop) for n in ("grid", "observed", "visible"))
        if grid is None:
            return
        bad = ~np.isin(grid, tuple(CODES.values()))
        for k in np.flatnonzero(bad.any(axis=(1, 2))):
            self.p.add("targets", f"frame {start + k}: grid values {np.unique(grid[k][bad[k]])} not in "
                                  + "/".join(str(c) for c in sorted(CODES.values())))
        if observed is not None:
            for k in np.flatnonzero((observed != (grid != UNKNOWN)).any(axis=(1, 2))):
                self.p.add("targets", f"frame {start + k}: observed != free | occupied in "
                                      f"{np.count_nonzero(observed[k] != (grid[k] != UNKNOWN))} cells")
        if visible is not None and sector is not None:
            for k in np.flatnonzero((visible & ~sector).any(axis=(1, 2))):
                self.p.add("targets", f"frame {start + k}: visible outside the sector in "
                                      f"{np.count_nonzero(visible[k] & ~sector)} cells")
        if written is not None and sector is not None:
            self._fractions(start, grid, sector, written)

    def _fractions(self, start: int, grid: np.ndarray, sector: np.ndarray, written: dict[str, np.ndarray]) -> None:
        cells = max(int(sector.sum()), 1)
        in_sector = grid[:, sector]
        computed = {"frac_occupied": (in_sector == OCCUPIED).sum(axis=1) / cells,
                    "frac_free": (in_sector == FREE).sum(axis=1) / cells,
                    "frac_unknown": (in_sector == UNKNOWN).sum(axis=1) / cells}
        for name, values in computed.items():
            stored = written[name][start:start + len(grid)]
            present = written["present"][start:start + len(grid)]
            for k in np.flatnonzero(present & ~(np.abs(stored - values) <= FRACTION_TOLERANCE)):
                self.p.add("index", f"frame {start + k}: index {name} {stored[k]:.6f}, arrays {values[k]:.6f}")

    def _block_metadata(self, start: int, stop: int, written: dict[str, np.ndarray] | None) -> None:
        T = self._read("T_world_ref", start, stop)
        if T is not None:
            for k in np.flatnonzero(~rigid_transforms(T)):
                self.p.add("poses", f"frame {start + k}: T_world_ref is not a rigid transform")
        if written is None:
            return
        for name in ("stamp_ns", "scene_index", "frame_index"):
            values = self._read(name, start, stop)
            if values is None:
                continue
            mismatch = (values != written[name][start:stop]) & written["present"][start:stop]
            for k in np.flatnonzero(mismatch):
                self.p.add("index", f"frame {start + k}: {name} {values[k]} in the arrays, "
                                    f"{written[name][start + k]} in the index")

    def _coordinates(self) -> None:
        x, y = cell_centres(self._grid_config())
        for name, expected in (("x", x[:, 0]), ("y", y[0, :])):
            values = self._read(name, 0, expected.shape[0])
            if values is not None and not np.allclose(values, expected, rtol=0, atol=1e-9):
                self.p.add("targets", f"coordinate {name} is not the cell centres of the grid")

    def _block_cameras(self, start: int, stop: int, written: dict[str, np.ndarray] | None) -> None:
        """Stored geometry: finite intrinsics with positive focal lengths and the principal point
        inside the image, a rigid T_ref_camera, and each frame's visible mask equal to the mask
        its K and T give (the undistorted pinhole, ``masks.camera_visible_mask``)."""
        K, D, T = (self._read(n, start, stop) for n in ("camera_K", "camera_D", "T_ref_camera"))
        visible = self._read("visible", start, stop)
        if K is None or D is None or T is None or written is None:
            return
        width, height = written["rgb_width"][start:stop], written["rgb_height"][start:stop]
        for k in range(stop - start):
            problem = intrinsics_problem(K[k], D[k], int(width[k]), int(height[k]))
            if problem:
                self.p.add("cameras", f"frame {start + k}: {problem}")
            elif not rigid_transforms(T[k:k + 1])[0]:
                self.p.add("cameras", f"frame {start + k}: T_ref_camera is not a rigid transform")
            elif visible is not None:
                expected = self._visible_of(K[k], T[k], int(width[k]), int(height[k]))
                wrong = np.count_nonzero(expected != visible[k])
                if wrong:
                    self.p.add("cameras", f"frame {start + k}: visible differs in {wrong} cells from the "
                                          "mask of its camera_K and T_ref_camera")

    def _visible_of(self, K: np.ndarray, T: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (K.tobytes(), T.tobytes(), width, height)  # one geometry per scene: compute once
        if key not in self._visible_cache:
            info = CameraInfo(stamp_ns=0, frame_id="camera", width=width, height=height, K=K,
                              D=np.zeros(5))
            self._visible_cache[key] = camera_visible_mask(self._grid_config(),
                                                           PolarConfig(**self.attrs["polar"]), info, T)
        return self._visible_cache[key]

    def _grid_config(self) -> GridConfig:
        return grid_from_attrs(self.attrs["grid"])

    def _offsets(self) -> np.ndarray | None:
        offsets = self._read("rgb_offsets", 0, self.num_frames + 1)
        if offsets is None:
            return None
        total = self.arrays["rgb_bytes"].shape[0]
        if offsets[0] != 0 or offsets[-1] != total:
            self.p.add("images", f"rgb_offsets run {offsets[0]}..{offsets[-1]}, expected 0..{total}")
            return None
        empty = np.flatnonzero(np.diff(offsets) <= 0)
        for k in empty:
            self.p.add("images", f"frame {k}: rgb_offsets not increasing ({offsets[k]} -> {offsets[k + 1]})")
        return None if empty.size else offsets

    def _block_images(self, start: int, stop: int, offsets: np.ndarray,
                      written: dict[str, np.ndarray] | None) -> None:
        lo, hi = int(offsets[start]), int(offsets[stop])
        data = self._read("rgb_bytes", lo, hi)
        if data is None or written is None:
            return
        for i in range(start, stop):
            if not written["present"][i]:
                continue
            image = ImageFrame(0, 0, "", str(written["rgb_encoding"][i]),
                               data[offsets[i] - lo:offsets[i + 1] - lo].tobytes(),
                               int(written["rgb_width"][i]), int(written["rgb_height"][i]))
            check = check_image(image)
            if not check.ok:
                self.p.add("images", f"frame {i}: image does not decode ({check.problem})")
            elif (check.width, check.height) != (image.width, image.height):
                self.p.add("images", f"frame {i}: image is {check.width}x{check.height}, "
                                     f"index says {image.width}x{image.height}")


@click.command("validate")
@click.argument("session_dir", type=click.Path(path_type=Path))
def validate_command(session_dir: Path) -> None:
    """Check a built session (OUT/session_NN) against its schema and invariants."""
    report = validate_session(session_dir)
    if report.ok:
        click.echo(f"OK {session_dir}: {report.num_frames} frames; checks: {', '.join(report.checks)}")
        return
    for line in report.problems:
        click.echo(f"  {line}", err=True)
    raise click.ClickException(f"{session_dir}: {len(report.problems)} violation(s) listed above")
