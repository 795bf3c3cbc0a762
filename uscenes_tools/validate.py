"""``validate``: check a built session against its schemas and invariants, listing every violation.

The store is read the way ``TargetsReader`` reads it (``store.StoreArrays``): the same arrays,
the same blocks, the same ``DamagedStoreError`` for a damaged shard, listed here instead of
raised.

Checks (each failing check reports up to ``MAX_EXAMPLES`` examples and a count):

- completeness: the directory, ``_SUCCESS``, the store, ``frames.parquet`` present and
  readable;
- manifest (when ``_SUCCESS`` holds one, as every build writes): every file the build wrote is
  there with its size and sha256, and the group attributes are the ones written;
- attributes: format name and version, ``schemas/targets.schema.json``;
- arrays (every one of ``targets_format.ARRAYS``): present, dtypes, shapes and dimension names
  consistent with ``num_frames`` and the grid, every shard file the shape implies present (a
  missing one would read as zeros), every shard readable (chunks carry crc32c, so a corrupted
  shard is caught here, with its path);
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

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .align import DropReason, check_image
from .camera_checks import intrinsics_problem, rigid_transforms
from .config import GridConfig, PolarConfig
from .errors import DamagedStoreError, FormatError, rerun_build_targets
from .masks import camera_visible_mask, cell_centres, sector_mask
from .records import CameraInfo, ImageFrame
from .store import (
    INDEX_NAME,
    SUCCESS_NAME,
    ZARR_NAME,
    StoreArrays,
    attrs_problems,
    block_specs,
    check_format,
    frame_rows,
    grid_from_attrs,
    index_problems,
    manifest_problems,
    polar_from_attrs,
    read_success,
)
from .targets_format import CODES, FREE, OCCUPIED, UNKNOWN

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
    store: StoreArrays  # set by run() once the store opens; every check after that reads it

    def __init__(self, session_dir: Path, problems: _Problems) -> None:
        self.dir = session_dir
        self.p = problems
        self.num_frames = 0
        self.attrs: dict[str, Any] = {}
        self.grid = GridConfig()  # the store's, once its attributes are read
        self.polar = PolarConfig()
        self.index: pa.Table | None = None
        self._damaged_shards: set[tuple[str, str]] = set()  # (array, shard key) listed
        self._visible_cache: dict[tuple[bytes, bytes, int, int], np.ndarray] = {}

    def run(self) -> list[str]:
        ran = ["completeness"]
        if not self.dir.exists():
            self.p.add("completeness", f"{self.dir} does not exist; pass the session directory that "
                                       "build-targets wrote (OUT/session_NN)")
            return ran
        marker = self._completeness()
        store = self._open_store()
        if store is None:
            return ran
        self.store = store
        ran.append("attributes")
        if not self._attributes():
            return ran
        ran += ["arrays", "index"]
        arrays_ok = self._arrays()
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
        try:
            marker = read_success(self.dir)
        except FormatError as exc:
            self.p.add("completeness", str(exc))
            return None
        if marker is None:
            self.p.add("completeness", f"{self.dir / SUCCESS_NAME} missing: the build did not finish; "
                                       f"{rerun_build_targets()}")
        return marker

    def _open_store(self) -> StoreArrays | None:
        try:
            return StoreArrays(self.dir / ZARR_NAME)
        except FormatError as exc:
            self.p.add("completeness", str(exc))
            return None

    def _attributes(self) -> bool:
        """Format, schema, and the grid and polar sector the checks need (False: none to check)."""
        self.attrs = self.store.attrs
        try:
            check_format(self.attrs, self.store.path)
        except FormatError as exc:
            self.p.add("attributes", str(exc))
            return False
        for message in attrs_problems(self.attrs):
            self.p.add("attributes", message)
        self.num_frames = int(self.attrs.get("num_frames", 0))
        if "grid" not in self.attrs or "polar" not in self.attrs:
            return False  # the schema's problems say so
        try:
            self.grid, self.polar = grid_from_attrs(self.attrs["grid"]), polar_from_attrs(self.attrs["polar"])
        except (TypeError, ValueError) as exc:  # keys or values off the schema, listed above
            self.p.add("attributes", f"attrs.grid / attrs.polar define no grid and sector: {exc}")
            return False
        return True

    def _arrays(self) -> bool:
        missing = self.store.missing_arrays()
        for name in missing:
            self.p.add("arrays", f"array {name!r} missing")
        layout = self.store.layout_problems(self.num_frames, self.grid.shape)
        for message in layout:
            self.p.add("arrays", message)
        return not missing and not layout

    def _shard_files(self) -> None:
        """Every shard the shapes imply must exist: a missing one would read as zeros."""
        for shard in self.store.missing_shards():
            self._damage(self.store.missing(shard))

    def _damage(self, error: DamagedStoreError) -> None:
        """List a damaged shard once, however many checks run into it."""
        if (error.array, error.shard) not in self._damaged_shards:
            self._damaged_shards.add((error.array, error.shard))
            self.p.add("arrays", str(error))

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
        for start, stop in self.store.block_ranges(self.num_frames):
            block = self._block(start, stop, offsets)
            self._block_targets(start, block, sector, written)
            self._block_metadata(start, stop, block, written)
            self._block_cameras(start, stop, block, written)
            if offsets is not None:
                self._block_images(start, stop, block["rgb_bytes"], offsets, written)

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

    def _block(self, start: int, stop: int, offsets: np.ndarray | None) -> dict[str, np.ndarray | None]:
        """Frames ``[start, stop)`` of every array a block holds (the offsets, checked whole,
        excepted), read as the reader reads them; None where they cannot be read (listed) or,
        for the image bytes, when the offsets are unusable."""
        block: dict[str, np.ndarray | None] = {}
        for spec in block_specs():
            if spec.dims[0] == "frame_edge":
                continue
            if spec.dims[0] == "byte" and offsets is None:
                block[spec.name] = None
                continue
            lo, hi = frame_rows(spec, start, stop, offsets)
            block[spec.name] = self._read(spec.name, lo, hi)
        return block

    def _read(self, name: str, start: int, stop: int) -> np.ndarray | None:
        try:
            return self.store.read(name, start, stop)
        except DamagedStoreError as exc:
            self._damage(exc)
            return None

    def _read_all(self, name: str) -> np.ndarray | None:
        return self._read(name, 0, self.store.shape(name)[0])

    def _sector(self) -> np.ndarray | None:
        sector = self._read_all("sector")
        expected = sector_mask(self.grid, self.polar)
        if sector is not None and not np.array_equal(sector, expected):
            self.p.add("targets", f"sector differs from the polar definition in "
                                  f"{np.count_nonzero(sector != expected)} cells")
        return sector

    def _block_targets(self, start: int, block: dict[str, np.ndarray | None], sector: np.ndarray | None,
                       written: dict[str, np.ndarray] | None) -> None:
        grid, observed, visible = block["grid"], block["observed"], block["visible"]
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

    def _block_metadata(self, start: int, stop: int, block: dict[str, np.ndarray | None],
                        written: dict[str, np.ndarray] | None) -> None:
        T = block["T_world_ref"]
        if T is not None:
            for k in np.flatnonzero(~rigid_transforms(T)):
                self.p.add("poses", f"frame {start + k}: T_world_ref is not a rigid transform")
        if written is None:
            return
        for name in ("stamp_ns", "scene_index", "frame_index"):
            values = block[name]
            if values is None:
                continue
            mismatch = (values != written[name][start:stop]) & written["present"][start:stop]
            for k in np.flatnonzero(mismatch):
                self.p.add("index", f"frame {start + k}: {name} {values[k]} in the arrays, "
                                    f"{written[name][start + k]} in the index")

    def _coordinates(self) -> None:
        x, y = cell_centres(self.grid)
        for name, expected in (("x", x[:, 0]), ("y", y[0, :])):
            values = self._read_all(name)
            if values is not None and not np.allclose(values, expected, rtol=0, atol=1e-9):
                self.p.add("targets", f"coordinate {name} is not the cell centres of the grid")

    def _block_cameras(self, start: int, stop: int, block: dict[str, np.ndarray | None],
                       written: dict[str, np.ndarray] | None) -> None:
        """Stored geometry: finite intrinsics with positive focal lengths and the principal point
        inside the image, a rigid T_ref_camera, and each frame's visible mask equal to the mask
        its K and T give (the undistorted pinhole, ``masks.camera_visible_mask``)."""
        K, D, T, visible = block["camera_K"], block["camera_D"], block["T_ref_camera"], block["visible"]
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
            self._visible_cache[key] = camera_visible_mask(self.grid, self.polar, info, T)
        return self._visible_cache[key]

    def _offsets(self) -> np.ndarray | None:
        offsets = self._read_all("rgb_offsets")
        if offsets is None:
            return None
        total = self.store.shape("rgb_bytes")[0]
        if offsets[0] != 0 or offsets[-1] != total:
            self.p.add("images", f"rgb_offsets run {offsets[0]}..{offsets[-1]}, expected 0..{total}")
            return None
        empty = np.flatnonzero(np.diff(offsets) <= 0)
        for k in empty:
            self.p.add("images", f"frame {k}: rgb_offsets not increasing ({offsets[k]} -> {offsets[k + 1]})")
        if empty.size:
            return None
        self.store.rgb_offsets = offsets  # damaged image bytes then name their frames
        return offsets

    def _block_images(self, start: int, stop: int, data: np.ndarray | None, offsets: np.ndarray,
                      written: dict[str, np.ndarray] | None) -> None:
        if data is None or written is None:
            return
        lo = int(offsets[start])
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
