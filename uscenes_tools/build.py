"""``build-targets``: raw logs of a session -> ``targets.zarr`` + ``frames.parquet``.

Per scene (one log; scenes are independent and run in a process pool):
read -> align -> for each aligned frame: accumulate -> ray cast -> masks -> one part file.
Then, in the main process, the parts are merged in scene order into the store.

Atomicity and resume (``docs/targets_format.md``):

- ``session_NN/.parts/<scene>.npz`` + ``<scene>.json``: a finished scene, each written under a
  temporary name and renamed; the JSON, renamed last, is the part's completion marker. It is
  keyed by the input's size and mtime, the pipeline digest and the code/format version, so a
  re-run reuses finished scenes and a changed input or definition rebuilds them.
- ``targets.zarr`` and ``frames.parquet`` are written under temporary names and renamed into
  place; ``_SUCCESS`` is written last. The build removes an old ``_SUCCESS`` before touching
  anything, so a session is only ever visible as complete when it is.
- One build per session output at a time: ``session_NN/.lock`` (``flock``, released by the
  kernel if the build dies) is held for the whole build; clean-up of temporary files happens
  only under it. ``_SUCCESS`` holds a manifest of the store, which "up to date" verifies.
- Same input + definition -> identical arrays: nothing depends on scheduling, wall clock or
  unseeded randomness (subsampling seeds derive from the frame identity).

Memory does not grow with the session: a worker holds one scene, the merge one part plus one
shard of pending rows per array.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import json
import logging
import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import numpy as np

from . import __version__
from .align import AlignedFrame, DropReason, SceneAlignment, align_scene
from .clocks import MS
from .config import PipelineConfig, StoreConfig, load_pipeline
from .diagnose import Diagnosis, diagnose_scene
from .errors import (
    ConfigError,
    LogReadError,
    OutputError,
    StageError,
    UScenesError,
    format_stamp,
    rerun_build_targets,
)
from .files import atomic_output, files_of, scene_name, sha256_of, write_json_atomic
from .frame_recipe import frame_targets
from .locks import LOCK_NAME, exclusive_lock
from .masks import camera_visible_mask, sector_mask
from .raycast import raycast_bev_indexed
from .records import CameraInfo
from .rosio.reader import LogStreams, read_streams
from .rosio.rosbag2_source import storage_files
from .rosio.source import DEFAULT_OPTIONS, ReaderOptions, reader_options
from .sessions import DEFAULT_RAW_ROOT, DEFAULT_TARGETS_ROOT, parse_sessions, session_dirname
from .store import (
    INDEX_NAME,
    SUCCESS_NAME,
    ZARR_NAME,
    FrameRow,
    TargetsBlock,
    TargetsWriter,
    make_attrs,
    make_manifest,
    manifest_problems,
    write_index,
)
from .targets_format import ARRAYS as FORMAT_ARRAYS
from .targets_format import FORMAT_VERSION, FREE, NUM_DISTORTION, OCCUPIED, UNKNOWN

log = logging.getLogger(__name__)

PARTS_DIR = ".parts"
LOG_SUFFIXES = (".mcap", ".bag", ".sonar")


# ---------------------------------------------------------------------------------------------
# Inputs


@dataclass(frozen=True)
class SceneInput:
    """One scene of a session: a log file (or rosbag2 directory) and its place in the order."""

    name: str
    path: Path
    index: int


def session_raw_dir(raw_root: Path, session: int) -> Path:
    return Path(raw_root) / session_dirname(session)


def discover_scenes(raw_root: Path, session: int) -> list[SceneInput]:
    """Logs of ``raw_root/session_NN`` sorted by name: files ``*.mcap|*.bag|*.sonar`` and
    rosbag2 directories (holding ``metadata.yaml``). What is not a log is reported by
    ``skipped_inputs``."""
    directory = session_raw_dir(raw_root, session)
    if not directory.is_dir():
        raise ConfigError(
            f"no raw logs for session {session}: {directory} does not exist; write sample data "
            f"with `uscenes-tools synth --out {raw_root} --sessions {session}` or pass --raw-root")
    logs = sorted(p for p in _entries(directory) if _is_log(p))
    if not logs:
        skipped = "".join(f"; skipped {s}" for s in skipped_inputs(raw_root, session))
        raise ConfigError(f"no logs (*.mcap, *.bag, *.sonar, rosbag2 directories) in {directory}{skipped}")
    return [SceneInput(scene_name(p), p, i) for i, p in enumerate(logs)]


def skipped_inputs(raw_root: Path, session: int) -> tuple[str, ...]:
    """``"<name>: <why>"`` for every entry of the session's directory that is not built.

    Hidden entries (``.DS_Store``, ``.recording.mcap``) are listed too, since a log may be
    hidden by mistake. Not listed, as not meant to be logs: a log's companion files, named
    after it (the simulator's ``scene_000.truth.npz`` beside ``scene_000.mcap``).
    """
    directory = session_raw_dir(raw_root, session)
    if not directory.is_dir():
        return ()
    entries = sorted(directory.iterdir())
    stems = {p.stem for p in entries if _is_log(p) and p.is_file()}
    out = []
    for path in entries:
        reason = _skip_reason(path)
        companion = (_is_regular(path) and path.name.split(".")[0] in stems
                     and path.suffix not in (".db3", *LOG_SUFFIXES))
        if reason is not None and not companion:
            out.append(f"{path.name}{'/' if _is_dir(path) else ''}: {reason}")
    return tuple(out)


def _entries(directory: Path) -> list[Path]:
    return list(directory.iterdir())


def _is_log(path: Path) -> bool:
    return _skip_reason(path) is None


def _is_dir(path: Path) -> bool:
    try:
        return path.is_dir()
    except OSError:  # a symlink loop (ELOOP) or a name the filesystem cannot resolve
        return False


def _is_regular(path: Path) -> bool:
    try:
        return path.is_file()
    except OSError:
        return False


def _skip_reason(path: Path) -> str | None:
    """Why ``path`` is not built as a scene, or None for a log."""
    if path.name.startswith("."):
        return "a hidden entry (its name starts with '.'); rename it to build it"
    try:
        path.stat()
    except OSError as exc:  # a dangling link or a symlink loop: never a traceback
        return f"cannot be read ({exc.strerror or type(exc).__name__})"
    if _is_dir(path):
        if (path / "metadata.yaml").is_file():
            return None
        if storage_files(path):  # a bag whose metadata.yaml is lost: read from its storage
            return None
        return "a directory without metadata.yaml or *.db3 / *.mcap storage files"
    if path.suffix in LOG_SUFFIXES and path.stem:
        return None
    if path.suffix == ".db3":
        return "a .db3 file outside a rosbag2 directory (put it in a directory of its own)"
    if not _is_regular(path):
        return "not a regular file"
    return "not a log (expected *.mcap, *.bag, *.sonar or a rosbag2 directory)"


def input_fingerprint(path: Path) -> dict[str, int]:
    """Total size and newest mtime of a log (cheap; the resume key)."""
    stats = [p.stat() for p in files_of(path)]
    return {"size": sum(s.st_size for s in stats), "mtime_ns": max(s.st_mtime_ns for s in stats)}


# ---------------------------------------------------------------------------------------------
# One scene: aligned frames -> targets


@dataclass(frozen=True)
class SceneTargets:
    """The targets of one scene's written frames, stacked, and every frame's index row."""

    grid: np.ndarray  # (n, X, Y) uint8
    observed: np.ndarray  # (n, X, Y) bool
    visible: np.ndarray  # (n, X, Y) bool
    rgb_bytes: np.ndarray  # (total,) uint8
    rgb_offsets: np.ndarray  # (n + 1,) int64
    stamp_ns: np.ndarray  # (n,) int64
    T_world_ref: np.ndarray  # (n, 4, 4) float64
    frame_index: np.ndarray  # (n,) int32
    camera_K: np.ndarray  # (n, 3, 3) float64, at the stored image's pixel size
    camera_D: np.ndarray  # (n, NUM_DISTORTION) float64
    T_ref_camera: np.ndarray  # (n, 4, 4) float64
    rows: list[FrameRow] = field(default_factory=list)  # every RGB frame; row = local index
    clocks: list[dict[str, Any]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    diagnoses: list[Diagnosis] = field(default_factory=list)  # why most frames dropped, if so

    # The per-frame arrays of the format, but scene_index: the merge knows a scene's index.
    ARRAYS = tuple(a.name for a in FORMAT_ARRAYS if a.layout != "static" and a.name != "scene_index")

    @property
    def num_written(self) -> int:
        return int(self.grid.shape[0])


class _FrameMaker:
    """Turns aligned frames of one scene into targets; holds what is fixed for the scene."""

    def __init__(self, cfg: PipelineConfig, alignment: SceneAlignment, camera_info: CameraInfo | None,
                 session: int, scene: str, scene_index: int) -> None:
        self.cfg = cfg
        self.alignment = alignment
        self.session, self.scene, self.scene_index = session, scene, scene_index
        self.sector = sector_mask(cfg.grid, cfg.polar)
        self.sector_cells = max(int(self.sector.sum()), 1)
        self.camera_info = camera_info
        self.visible = self._visible(camera_info)
        self.scene_flags = tuple(f"clock_corrected:{c.topic}" for c in alignment.clocks if c.corrected)

    def _visible(self, camera_info: CameraInfo | None) -> np.ndarray:
        ex = self.alignment.extrinsics
        if camera_info is None or ex.T_base_sonar is None or ex.T_base_camera is None:
            return np.zeros_like(self.sector)  # every frame is dropped in this case
        return camera_visible_mask(self.cfg.grid, self.cfg.polar, camera_info, ex.T_ref_camera())

    def camera(self, frame: AlignedFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(K, D, T_ref_camera, distortion model) of a written frame: the camera_info's (a frame
        of another size than camera_info's is dropped as image_size_mismatch)."""
        info = self.camera_info
        assert info is not None  # a frame without camera_info is dropped before it gets here
        D = np.zeros(NUM_DISTORTION)
        coefficients = np.asarray(info.D, dtype=np.float64)[:NUM_DISTORTION]
        D[:coefficients.size] = coefficients
        model = info.distortion_model if np.any(coefficients) else ""
        return np.asarray(info.K, dtype=np.float64), D, self.alignment.extrinsics.T_ref_camera(), model

    def row(self, frame: AlignedFrame, **changes: Any) -> FrameRow:
        """The index row of ``frame`` from what alignment found (``changes`` override)."""
        values: dict[str, Any] = dict(
            session=self.session, scene=self.scene, scene_index=self.scene_index,
            frame_index=frame.frame_index, stamp_ns=frame.stamp_ns, log_time_ns=frame.image.log_time_ns,
            rgb_encoding=frame.image.encoding, rgb_width=frame.width, rgb_height=frame.height,
            sonar_stamp_ns=frame.sonar_stamp_ns, sonar_residual_ns=frame.sonar_residual_ns,
            pose_gap_ns=frame.pose_gap_ns, window_start_ns=frame.window_start_ns,
            window_stop_ns=frame.window_stop_ns,
            drop_reason=frame.drop_reason.value if frame.drop_reason else None,
            flags=self.scene_flags + frame.flags)
        values.update(changes)
        return FrameRow(**values)

    def targets(self, frame: AlignedFrame) -> tuple[np.ndarray | None, FrameRow]:
        """(X, Y) uint8 three-state grid of an aligned frame (None if dropped), and its row."""
        made = frame_targets(self.alignment, frame, self.cfg, self.session, self.scene)
        if made is None:  # alignment gives every frame it keeps a sonar pose
            raise StageError(f"scene {self.scene} frame {frame.frame_index}: kept without a sonar pose")
        cloud = made.cloud
        counts = dict(scans_used=cloud.num_scans, points_before=int(cloud.points_before),
                      points_after=int(cloud.points_after))
        if made.grid is None:
            return None, self.row(frame, drop_reason=DropReason.TOO_FEW_POINTS.value, **counts)
        return made.grid, self.row(frame, flags=self._flags(frame, cloud.points.shape[0]),
                                   **counts, **self._fractions(made.grid))

    def _fractions(self, grid: np.ndarray) -> dict[str, float]:
        in_sector = grid[self.sector]
        occupied = np.count_nonzero(in_sector == OCCUPIED) / self.sector_cells
        free = np.count_nonzero(in_sector == FREE) / self.sector_cells
        return {"frac_occupied": occupied, "frac_free": free, "frac_unknown": 1.0 - occupied - free}

    def _flags(self, frame: AlignedFrame, points: int) -> tuple[str, ...]:
        qa = self.cfg.qa
        flags = self.scene_flags + frame.flags
        if points < qa.min_points_warn:
            flags += ("few_points",)
        if frame.pose_gap_ns is not None and frame.pose_gap_ns > qa.max_pose_gap_warn_ms * MS:
            flags += ("pose_gap_warn",)
        return flags


def targets_from_streams(streams: LogStreams, cfg: PipelineConfig, session: int, scene: str,
                         scene_index: int) -> SceneTargets:
    """A scene's ``LogStreams`` -> its targets (every RGB frame gets a row)."""
    camera_info = streams.camera_info
    alignment = align_scene(streams.images, streams.scans, streams.poses, streams.static_transforms,
                            camera_info, cfg)
    maker = _FrameMaker(cfg, alignment, camera_info, session, scene, scene_index)
    collected = _Collector(cfg.grid.shape, len(alignment.frames))
    for frame in alignment.frames:
        if frame.drop_reason is not None:
            collected.add_row(maker.row(frame))
            continue
        grid, row = maker.targets(frame)
        if grid is None:
            collected.add_row(row)
            continue
        K, D, T_ref_camera, model = maker.camera(frame)
        collected.add(frame, grid, maker.visible, (K, D, T_ref_camera),
                      dataclasses.replace(row, camera_distortion_model=model))
    targets = collected.finish([c.to_dict() for c in alignment.clocks],
                               [*streams.problems, *alignment.problems])
    diagnoses = diagnose_scene(scene, streams, alignment, targets.rows, cfg)
    return dataclasses.replace(targets, diagnoses=diagnoses)


class _Collector:
    """Preallocated per-scene buffers (at most one per RGB frame), trimmed at the end."""

    def __init__(self, shape: tuple[int, int], capacity: int) -> None:
        self.grid = np.zeros((capacity, *shape), np.uint8)
        self.visible = np.zeros((capacity, *shape), bool)
        self.stamps = np.zeros(capacity, np.int64)
        self.T = np.zeros((capacity, 4, 4))
        self.frame_index = np.zeros(capacity, np.int32)
        self.K = np.zeros((capacity, 3, 3))
        self.D = np.zeros((capacity, NUM_DISTORTION))
        self.T_ref_camera = np.zeros((capacity, 4, 4))
        self.images: list[bytes] = []
        self.rows: list[FrameRow] = []
        self.n = 0

    def add_row(self, row: FrameRow) -> None:
        self.rows.append(row)

    def add(self, frame: AlignedFrame, grid: np.ndarray, visible: np.ndarray,
            camera: tuple[np.ndarray, np.ndarray, np.ndarray], row: FrameRow) -> None:
        k = self.n
        self.grid[k], self.visible[k] = grid, visible
        self.K[k], self.D[k], self.T_ref_camera[k] = camera
        self.stamps[k], self.T[k], self.frame_index[k] = frame.stamp_ns, frame.T_world_ref, frame.frame_index
        self.images.append(frame.image.data)
        self.rows.append(_with_row(row, k))
        self.n += 1

    def finish(self, clocks: list[dict[str, Any]], problems: list[str]) -> SceneTargets:
        n = self.n
        offsets = np.cumsum([0, *map(len, self.images)], dtype=np.int64)
        return SceneTargets(
            grid=self.grid[:n], observed=self.grid[:n] != UNKNOWN, visible=self.visible[:n],
            rgb_bytes=np.frombuffer(b"".join(self.images), np.uint8), rgb_offsets=offsets,
            stamp_ns=self.stamps[:n], T_world_ref=self.T[:n], frame_index=self.frame_index[:n],
            camera_K=self.K[:n], camera_D=self.D[:n], T_ref_camera=self.T_ref_camera[:n], rows=self.rows, clocks=clocks, problems=problems)


def _with_row(row: FrameRow, k: int) -> FrameRow:
    return dataclasses.replace(row, row=k)


# ---------------------------------------------------------------------------------------------
# Parts (resume unit)


def part_key(scene: SceneInput, cfg: PipelineConfig) -> dict[str, Any]:
    """What a finished scene part depends on; a mismatch rebuilds the scene.

    The ``store`` section (shard size, compression) only matters to the merge, so changing it
    reuses every part.
    """
    without_store = dataclasses.replace(cfg, store=StoreConfig())
    return {"input": scene.path.name, **input_fingerprint(scene.path), "index": scene.index,
            "pipeline_digest": without_store.digest(), "code_version": __version__,
            "format_version": FORMAT_VERSION}


def _part_paths(parts_dir: Path, scene: str) -> tuple[Path, Path]:
    return parts_dir / f"{scene}.npz", parts_dir / f"{scene}.json"


@dataclass(frozen=True, kw_only=True)
class PartMeta:
    """The JSON beside a finished scene part (``.parts/<scene>.json``): what the part was built
    from, and what the merge needs of it. Written last, so its presence marks the part complete."""

    key: dict[str, Any]  # part_key: a mismatch rebuilds the scene
    scene: str
    sha256: str  # of the log
    num_written: int
    rgb_bytes: int
    rows: tuple[FrameRow, ...]  # every RGB frame of the scene; row = index within the part
    clocks: tuple[dict[str, Any], ...]  # ClockReport.to_dict() per topic
    problems: tuple[str, ...]
    diagnoses: tuple[Diagnosis, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "scene": self.scene, "sha256": self.sha256,
                "num_written": self.num_written, "rgb_bytes": self.rgb_bytes,
                "rows": [r.to_dict() for r in self.rows], "clocks": list(self.clocks),
                "problems": list(self.problems), "diagnoses": [d.to_dict() for d in self.diagnoses]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PartMeta:
        return cls(key=data["key"], scene=data["scene"], sha256=data["sha256"],
                   num_written=int(data["num_written"]), rgb_bytes=int(data["rgb_bytes"]),
                   rows=tuple(FrameRow.from_dict(r) for r in data["rows"]), clocks=tuple(data["clocks"]),
                   problems=tuple(data["problems"]),
                   diagnoses=tuple(Diagnosis.from_dict(d) for d in data.get("diagnoses", ())))


def read_part_meta(parts_dir: Path, scene: SceneInput, cfg: PipelineConfig) -> PartMeta | None:
    """The metadata of a reusable part of ``scene``, or None (missing, stale or unreadable)."""
    npz, meta_path = _part_paths(parts_dir, scene.name)
    try:
        data = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if data.get("key") != part_key(scene, cfg) or not npz.is_file():
        return None
    try:
        return PartMeta.from_dict(data)
    except (KeyError, TypeError, ValueError):  # a part of another layout: rebuild the scene
        return None


def write_part(parts_dir: Path, scene: SceneInput, cfg: PipelineConfig, targets: SceneTargets,
               sha256: str) -> PartMeta:
    """Save a finished scene: arrays, then the JSON that marks the part complete."""
    npz, meta_path = _part_paths(parts_dir, scene.name)
    with atomic_output(npz) as tmp, tmp.open("wb") as fh:
        np.savez(fh, **{name: getattr(targets, name) for name in SceneTargets.ARRAYS})
    meta = PartMeta(key=part_key(scene, cfg), scene=scene.name, sha256=sha256,
                    num_written=targets.num_written, rgb_bytes=int(targets.rgb_offsets[-1]),
                    rows=tuple(targets.rows), clocks=tuple(targets.clocks), problems=tuple(targets.problems),
                    diagnoses=tuple(targets.diagnoses))
    write_json_atomic(meta_path, meta.to_dict())
    return meta


@dataclass(frozen=True)
class SceneJob:
    """What a worker needs to build (or reuse) one scene part."""

    session: int
    scene: SceneInput
    cfg: PipelineConfig
    parts_dir: Path
    reader: ReaderOptions = DEFAULT_OPTIONS  # not part of the resume key: settings of the reader


@dataclass(frozen=True)
class SceneOutcome:
    scene: str
    meta: PartMeta
    reused: bool
    seconds: float


def build_scene(job: SceneJob) -> SceneOutcome:
    """Build one scene's part unless a matching one exists (runs in a worker process)."""
    start = time.perf_counter()
    meta = read_part_meta(job.parts_dir, job.scene, job.cfg)
    if meta is not None:
        return SceneOutcome(job.scene.name, meta, True, time.perf_counter() - start)
    streams = _read(job.scene.path, job.cfg, job.reader)
    targets = targets_from_streams(streams, job.cfg, job.session, job.scene.name, job.scene.index)
    meta = write_part(job.parts_dir, job.scene, job.cfg, targets, sha256_of(job.scene.path))
    log.info("scene %s: %d of %d frames written", job.scene.name, targets.num_written, len(targets.rows))
    return SceneOutcome(job.scene.name, meta, False, time.perf_counter() - start)


def _read(path: Path, cfg: PipelineConfig, reader: ReaderOptions = DEFAULT_OPTIONS) -> LogStreams:
    """``read_streams``, with any failure of a container library reported as a LogReadError.

    Readers translate the errors they know; a decompressor or parser error they did not
    anticipate (e.g. a zstd error in a damaged chunk) must still name the file, not crash the
    build with a bare traceback from a worker process.
    """
    try:
        return read_streams(path, cfg, reader)
    except LogReadError:
        raise
    except Exception as exc:
        raise LogReadError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from exc


@contextlib.contextmanager
def _scene_results(jobs: Sequence[SceneJob], workers: int) -> Iterator[Iterator[SceneOutcome]]:
    """Outcomes in job order whatever the scheduling (``workers`` <= 1: in this process).

    Fork (where the platform has it) instead of spawn saves each worker ~2 s of imports.
    Every job is submitted on entry, so the workers fork before this build opens its store;
    workers never use zarr, tqdm or any thread of the parent, so the state of threads an
    earlier build in the same process left behind (zarr's event loop) does not matter to them.
    """
    if workers <= 1 or len(jobs) <= 1:
        yield map(build_scene, jobs)
        return
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    if method == "fork":
        _load_kernels(jobs[0].cfg)
    context = multiprocessing.get_context(method)
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                             initializer=_die_with_parent, initargs=(os.getpid(),)) as pool:
        try:
            yield pool.map(build_scene, jobs)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)  # scenes not started are not built
            raise


def _load_kernels(cfg: PipelineConfig) -> None:
    """Load the ray caster's compiled kernels (numba's on-disk cache) in the parent, once, so
    that forked workers inherit them instead of each loading them again (~0.3 s CPU apiece)."""
    ray = np.array([[1.0, 0.0]])
    raycast_bev_indexed(ray, np.zeros((1, 2)), np.zeros(1, np.int64), cfg.grid)


_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PARENT_POLL_S = 0.5


def _die_with_parent(parent_pid: int) -> None:
    """Pool worker initializer: end this worker when the build process dies, even by SIGKILL,
    which the parent cannot forward (a killed build must not leave workers running).

    On Linux the kernel does it (``prctl(PR_SET_PDEATHSIG, SIGKILL)``; the pool's processes
    are started by the thread that runs the build, which lives as long as the pool); elsewhere,
    or if prctl fails, a daemon thread polls the parent's pid.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
        if armed:
            if os.getppid() != parent_pid:  # the parent died before prctl took effect
                os._exit(1)
            return
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="watch-parent", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(_PARENT_POLL_S)
    os._exit(1)  # the build is gone: nobody will read this worker's result


# ---------------------------------------------------------------------------------------------
# Session


@dataclass(frozen=True, kw_only=True)
class BuildSummary:
    """What ``build_session`` did, for the CLI's closing lines and the demo."""

    session: int
    out_dir: Path
    scenes: int
    scenes_reused: int
    frames_total: int
    frames_written: int
    dropped: dict[str, int]
    seconds: float
    up_to_date: bool = False
    clock_corrections: tuple[str, ...] = ()
    problems: tuple[str, ...] = ()
    diagnoses: tuple[Diagnosis, ...] = ()
    skipped: tuple[str, ...] = ()  # "<entry>: <why>" for what in the session's folder is not a log
    clock_jumps: tuple[str, ...] = ()  # one line per clock jump: where, the step, the frames dropped

    @property
    def frames_per_s(self) -> float:
        return self.frames_total / self.seconds if self.seconds > 0 else 0.0

    @property
    def written_fraction(self) -> float:
        return self.frames_written / self.frames_total if self.frames_total else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"session": self.session, "scenes": self.scenes, "frames_total": self.frames_total,
                "frames_written": self.frames_written, "dropped": dict(self.dropped),
                "clock_corrections": list(self.clock_corrections), "problems": list(self.problems),
                "skipped": list(self.skipped), "clock_jumps": list(self.clock_jumps)}


class EmptySessionError(StageError):
    """A session in which no frame could be written: its store is not made complete."""

    def __init__(self, summary: BuildSummary) -> None:
        self.summary = summary
        name = session_dirname(summary.session)
        if summary.frames_total == 0:
            why = "its logs hold no RGB frame"
        else:
            why = ", ".join(f"{n} {reason}" for reason, n in summary.dropped.items())
        problems = list(dict.fromkeys(summary.problems))
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        hints = f"; {'; '.join(problems[:3])}{more}" if problems else ""
        super().__init__(f"{name}: no frame written of {summary.frames_total} ({why}){hints}; "
                         f"no {SUCCESS_NAME} written")


ProgressFn = Callable[[str, int], None]  # (scene name, frames of that scene) after each scene


def build_session(session: int, raw_root: Path = DEFAULT_RAW_ROOT, out_root: Path = DEFAULT_TARGETS_ROOT,
                  cfg: PipelineConfig | None = None, workers: int = 1,
                  progress: ProgressFn | None = None, command: str = "", *, wait: bool = True,
                  notify: Callable[[str], None] | None = None,
                  reader: ReaderOptions = DEFAULT_OPTIONS) -> BuildSummary:
    """Build ``out_root/session_NN`` from ``raw_root/session_NN``; resumable, atomic.

    The whole build holds the session's lock (``session_NN/.lock``): a second build of the
    same output waits for it (``notify`` says so; ``wait=False`` raises ``BuildLockedError``
    instead), then finds the session up to date. Returns at once (``up_to_date``) when
    ``_SUCCESS`` records the same inputs, definition and code version and the store matches
    its manifest; a store that does not (a file missing, resized or changed) is rebuilt.
    Raises ``ConfigError`` for a missing session, ``LogReadError`` (naming the file) for an
    unreadable log and ``OutputError`` for an output that cannot be written (full disk, a
    file where a directory belongs); in every case no complete-looking session and no
    temporary file is left, and finished scene parts are kept for the next run. ``reader``
    (message-size limits, ``msg_paths``) is not part of the resume key.
    """
    cfg = cfg or load_pipeline()
    notify = notify or log.warning
    start = time.perf_counter()
    scenes = discover_scenes(raw_root, session)
    out_dir = Path(out_root) / session_dirname(session)
    build_key = _build_key(scenes, cfg)
    skipped = skipped_inputs(raw_root, session)
    with _output_errors(out_dir):
        _make_out_dir(out_dir)
        with exclusive_lock(out_dir / LOCK_NAME, wait=wait, on_wait=lambda m: notify(f"{out_dir.name}: {m}")):
            done = _up_to_date(out_dir, build_key, session, start, notify)
            if done is None:
                try:
                    done = _build_locked(session, scenes, out_dir, cfg, workers, progress, command,
                                         build_key, start, reader)
                except BaseException:
                    _remove_leftovers(out_dir)  # still under the lock: nobody else's files
                    raise
    return dataclasses.replace(done, skipped=skipped)


def _build_locked(session: int, scenes: Sequence[SceneInput], out_dir: Path, cfg: PipelineConfig,
                  workers: int, progress: ProgressFn | None, command: str, build_key: dict[str, Any],
                  start: float, reader: ReaderOptions = DEFAULT_OPTIONS) -> BuildSummary:
    """The build proper; the caller holds the session's lock."""
    parts_dir = _prepare(out_dir)
    jobs = [SceneJob(session, s, cfg, parts_dir, reader) for s in scenes]
    with _scene_results(jobs, workers) as results:
        merger = _Merger(out_dir, cfg)
        try:
            for job, outcome in zip(jobs, results, strict=True):
                merger.add(job.scene, outcome)  # in scene order, while later scenes still run
                if progress is not None:
                    progress(outcome.scene, len(outcome.meta.rows))
            summary = merger.finish(session, scenes, command, build_key)
        except BaseException:
            merger.abort()
            raise
    return _finish(out_dir, summary, start, sum(o.reused for o in merger.outcomes))


def _build_key(scenes: Sequence[SceneInput], cfg: PipelineConfig) -> dict[str, Any]:
    return {"pipeline_digest": cfg.digest(), "code_version": __version__,
            "format_version": FORMAT_VERSION,
            "inputs": [{"name": s.path.name, **input_fingerprint(s.path)} for s in scenes]}


@contextlib.contextmanager
def _output_errors(out_dir: Path) -> Iterator[None]:
    """An ``OSError`` writing the output (ENOSPC, EACCES, EROFS, ...) -> one ``OutputError``
    line naming the path and what to do; a worker's error arrives here re-raised by the pool.
    Errors reading the logs are ``LogReadError`` already and pass through."""
    try:
        yield
    except UScenesError:
        raise
    except OSError as exc:
        where = Path(exc.filename) if exc.filename else out_dir
        code = errno.errorcode.get(exc.errno, "") if exc.errno else ""
        reason = f"{exc.strerror or exc}{f' ({code})' if code else ''}"
        kept = f"scenes already finished are kept in {out_dir / PARTS_DIR} and reused"
        if not where.is_relative_to(out_dir):  # e.g. a log removed while the build ran
            raise OutputError(f"cannot access {where}: {reason}; "
                              f"{rerun_build_targets('when it is readable')}; {kept}") from exc
        hint = ("free space (or pass another --out)" if exc.errno in _FULL
                else "check the permissions of --out (or pass another)")
        hint += f" and {rerun_build_targets()}"
        raise OutputError(f"cannot write {where}: {reason}; {hint}; {kept}") from exc


_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _make_out_dir(out_dir: Path) -> None:
    """Create ``out_dir`` (and parents), refusing a path through a regular file by name."""
    check_out_dir(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)


def check_out_dir(out_dir: Path) -> None:
    """Raise ``OutputError`` when ``out_dir`` or its nearest existing parent is not a directory."""
    for path in (out_dir, *out_dir.parents):
        if path.exists():
            if not path.is_dir():
                raise OutputError(f"cannot write {out_dir}: {path} is a file, not a directory; "
                                  "pass --out a directory (it is created if missing)")
            return


def _up_to_date(out_dir: Path, build_key: dict[str, Any], session: int, start: float,
                notify: Callable[[str], None]) -> BuildSummary | None:
    """The summary of a complete build of ``build_key`` whose store is what the build wrote
    (its manifest), or None. Under the lock: stale parts and temporary files of a build killed
    after ``_SUCCESS`` are removed here."""
    try:
        marker = json.loads((out_dir / SUCCESS_NAME).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(marker, dict) or marker.get("key") != build_key:
        return None
    problems = manifest_problems(out_dir, marker.get("manifest"))
    if problems:
        notify(f"{out_dir.name}: the complete store differs from what the build wrote ("
               + "; ".join(problems[:3]) + (f"; {len(problems) - 3} more" if len(problems) > 3 else "")
               + "); rebuilding it")
        return None
    _remove_leftovers(out_dir)
    shutil.rmtree(out_dir / PARTS_DIR, ignore_errors=True)
    s = marker["summary"]
    return BuildSummary(session=session, out_dir=out_dir, scenes=s["scenes"], scenes_reused=s["scenes"],
                        frames_total=s["frames_total"], frames_written=s["frames_written"],
                        dropped=s["dropped"], seconds=time.perf_counter() - start, up_to_date=True,
                        clock_corrections=tuple(s["clock_corrections"]), problems=tuple(s["problems"]),
                        clock_jumps=tuple(s.get("clock_jumps", ())))


def _prepare(out_dir: Path) -> Path:
    """Make the session visibly incomplete before changing anything, and clear leftovers
    (the caller holds the lock, so no running build owns them)."""
    (out_dir / SUCCESS_NAME).unlink(missing_ok=True)
    _remove_leftovers(out_dir)
    parts_dir = out_dir / PARTS_DIR
    parts_dir.mkdir(exist_ok=True)
    return parts_dir


def _remove_leftovers(out_dir: Path) -> None:
    """Temporary files of this or an earlier, killed build: the store and index being
    written, the store moved aside, part files not yet renamed. Finished parts are kept."""
    for leftover in (*out_dir.glob(".*.tmp*"), *(out_dir / PARTS_DIR).glob(".*.tmp-*")):
        _remove(leftover)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


class _Merger:
    """Streams finished scene parts, in scene order, into fresh store files; ``finish``
    renames them into place and writes ``_SUCCESS`` last."""

    def __init__(self, out_dir: Path, cfg: PipelineConfig) -> None:
        self.out_dir = out_dir
        self.cfg = cfg
        self.zarr_tmp = out_dir / f".{ZARR_NAME}.tmp"
        self.index_tmp = out_dir / f".{INDEX_NAME}.tmp"
        self.writer = TargetsWriter(self.zarr_tmp, grid=cfg.grid, sector=sector_mask(cfg.grid, cfg.polar),
                                    store_cfg=cfg.store)
        self.outcomes: list[SceneOutcome] = []

    def add(self, scene: SceneInput, outcome: SceneOutcome) -> None:
        self.writer.append(_part_block(self.out_dir / PARTS_DIR, scene, self.writer.num_frames))
        self.outcomes.append(outcome)

    def finish(self, session: int, scenes: Sequence[SceneInput], command: str,
               build_key: dict[str, Any]) -> BuildSummary:
        metas = [o.meta for o in self.outcomes]
        rows = _global_rows(metas)
        summary = _summary(session, self.out_dir, scenes, rows, metas)
        provenance = {"inputs": [{"path": str(s.path), "size": m.key["size"], "sha256": m.sha256}
                                 for s, m in zip(scenes, metas, strict=True)],
                      "code_version": __version__, "command": command}
        attrs = make_attrs(session=session, scenes=[s.name for s in scenes],
                           num_frames=self.writer.num_frames, cfg=self.cfg, provenance=provenance,
                           extra={"drops": summary.dropped, "clocks": [c for m in metas for c in m.clocks],
                                  "diagnoses": [d.to_dict() for d in summary.diagnoses]})
        self.writer.close(attrs)
        write_index(self.index_tmp, rows)
        _swap_in(self.zarr_tmp, self.out_dir / ZARR_NAME)
        os.replace(self.index_tmp, self.out_dir / INDEX_NAME)
        # The manifest lets the next run verify the store instead of trusting _SUCCESS.
        manifest = make_manifest(self.out_dir, attrs)
        write_json_atomic(self.out_dir / SUCCESS_NAME, {"key": build_key, "num_frames": summary.frames_written,
                                                         "summary": summary.to_dict(), "manifest": manifest})
        return summary

    def abort(self) -> None:
        """Remove the temporary store files of a build that failed (parts are kept)."""
        for path in (self.zarr_tmp, self.index_tmp):
            if path.exists():
                _remove(path)


def _part_block(parts_dir: Path, scene: SceneInput, base: int) -> TargetsBlock:
    npz, _ = _part_paths(parts_dir, scene.name)
    with np.load(npz) as part:
        arrays = {name: part[name] for name in SceneTargets.ARRAYS}
    n = arrays["grid"].shape[0]
    return TargetsBlock(start=base, scene_index=np.full(n, scene.index, np.int32), **arrays)


def _global_rows(metas: Sequence[PartMeta]) -> list[FrameRow]:
    """Every scene's rows with ``row`` made global (written frames numbered across scenes)."""
    rows, base = [], 0
    for meta in metas:
        rows += [_with_row(row, base + row.row) if row.row >= 0 else row for row in meta.rows]
        base += meta.num_written
    return rows


def _summary(session: int, out_dir: Path, scenes: Sequence[SceneInput], rows: Sequence[FrameRow],
             metas: Sequence[PartMeta]) -> BuildSummary:
    dropped: dict[str, int] = {}
    for row in rows:
        if row.drop_reason is not None:
            dropped[row.drop_reason] = dropped.get(row.drop_reason, 0) + 1
    corrections = tuple(f"{m.scene} {c['topic']}: {c['offset_ns'] / MS:+.1f} ms"
                        for m in metas for c in m.clocks if c["corrected"])
    problems = tuple(f"{m.scene}: {p}" for m in metas for p in m.problems)
    written = sum(r.row >= 0 for r in rows)
    diagnoses = tuple(d for m in metas for d in m.diagnoses)
    summary = BuildSummary(session=session, out_dir=out_dir, scenes=len(scenes), scenes_reused=0,
                           frames_total=len(rows), frames_written=written, dropped=dict(sorted(dropped.items())),
                           seconds=0.0, clock_corrections=corrections, problems=problems, diagnoses=diagnoses,
                           clock_jumps=_jump_lines(metas))
    if written == 0:  # before _SUCCESS: a session of nothing must not look complete
        raise EmptySessionError(summary)
    return summary


def _jump_lines(metas: Sequence[PartMeta]) -> tuple[str, ...]:
    """One line per clock jump alignment found (``ClockReport.steps``): the step of the header
    clock (the latency steps the other way), the correction after it, the frames dropped."""
    lines = []
    for m in metas:
        for c in m.clocks:
            segments = c.get("segments", [])
            for k, j in enumerate(c.get("steps", ())):
                after = segments[k + 1]["offset_ns"] if k + 1 < len(segments) else 0
                shift = f"; stamps after it shifted by {after / MS:+.1f} ms" if after else ""
                lines.append(f"{m.scene} {c['topic']}: header clock stepped {-j['step_ns'] / MS:+.1f} ms at "
                             f"log time {format_stamp(j['log_time_ns'])}{shift}; {j['frames_dropped']} frame(s) "
                             f"around it dropped (clock_jump)")
    return tuple(lines)


def _swap_in(new: Path, target: Path) -> None:
    """Rename directory ``new`` onto ``target`` (an old one is moved aside, then deleted)."""
    old = target.with_name(f".{target.name}.old.tmp")
    if old.exists():
        _remove(old)
    if target.exists():
        os.replace(target, old)
    os.replace(new, target)
    if old.exists():
        shutil.rmtree(old)


def _finish(out_dir: Path, summary: BuildSummary, start: float, reused: int) -> BuildSummary:
    """Remove the parts of a complete build (a kill before this leaves them; the next run's
    ``_up_to_date`` removes them then)."""
    shutil.rmtree(out_dir / PARTS_DIR, ignore_errors=True)
    return dataclasses.replace(summary, seconds=time.perf_counter() - start, scenes_reused=reused)


# ---------------------------------------------------------------------------------------------
# CLI


def _print_summary(summary: BuildSummary, min_written_fraction: float = 0.0, *, brief: bool = False) -> None:
    """The session's line, then what it needs under it. ``brief``: drops, clock notes and
    warnings are counted on the line instead of listed (the QA report lists them); the
    diagnoses, which say what to change, are still printed under it."""
    name = session_dirname(summary.session)
    low = ""
    if summary.frames_total and summary.written_fraction < min_written_fraction:
        low = (f"; warning: only {100 * summary.written_fraction:.0f} % written, under "
               f"store.min_written_fraction = {min_written_fraction:g} (the drops say why)")
    if summary.up_to_date:
        click.echo(f"{name}: up to date ({summary.frames_written} frames in {summary.out_dir}){low}")
    else:
        counts = _detail_counts(summary) if brief else ""
        click.echo(f"{name}: {summary.frames_written} of {summary.frames_total} frames written to "
                   f"{summary.out_dir} in {summary.seconds:.1f} s ({summary.frames_per_s:.0f} frames/s; "
                   f"{summary.scenes} scenes, {summary.scenes_reused} reused){counts}{low}")
    _print_details(summary, brief=brief)


def _detail_counts(summary: BuildSummary) -> str:
    """``; dropped 13 (no_sonar_in_tolerance 13); 6 warnings``: the details as counts."""
    parts = []
    if summary.dropped:
        reasons = ", ".join(f"{reason} {count}" for reason, count in summary.dropped.items())
        parts.append(f"dropped {sum(summary.dropped.values())} ({reasons})")
    for what, lines in (("clock offset(s) corrected", summary.clock_corrections),
                        ("clock jump(s)", summary.clock_jumps), ("warning(s)", summary.problems)):
        if lines:
            parts.append(f"{len(lines)} {what}")
    return "".join(f"; {part}" for part in parts)


def _print_details(summary: BuildSummary, *, brief: bool = False) -> None:
    for line in summary.skipped:
        click.echo(f"  skipped {line}")
    if summary.up_to_date:
        return
    for diagnosis in summary.diagnoses:  # the one line that says what to change, first
        click.echo(f"  {diagnosis.line()}")
    if brief:
        return
    for reason, count in summary.dropped.items():
        click.echo(f"  dropped {count:6d}  {reason}")
    for line in summary.clock_corrections:
        click.echo(f"  clock offset corrected: {line}")
    for line in summary.clock_jumps:
        click.echo(f"  clock jump: {line}")
    for line in summary.problems:
        click.echo(f"  warning: {line}")


@click.command("build-targets")
@click.option("--session", "session_spec", required=True, help="4, 2,3,5-8 or all.")
@click.option("--raw-root", type=click.Path(path_type=Path), default=DEFAULT_RAW_ROOT, show_default=True,
              help="Directory holding session_NN/ folders of raw logs.")
@click.option("--out", "out_root", type=click.Path(path_type=Path), default=DEFAULT_TARGETS_ROOT,
              show_default=True, help="Output root; writes OUT/session_NN/.")
@click.option("--pipeline", default="uscenes", show_default=True, help="Bundled name or TOML path.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a definition value, e.g. --set time.sonar_tolerance_ms=80.")
@click.option("--workers", type=click.IntRange(min=1), default=min(2, os.cpu_count() or 1),
              show_default=True, help="Scenes built in parallel.")
@click.option("--no-wait", is_flag=True,
              help="Fail at once if another build holds the session's lock, instead of waiting for it.")
@click.option("--brief", is_flag=True,
              help="One line per session: drops, clock notes and warnings counted, not listed "
                   "(diagnoses still printed; qa lists everything).")
@reader_options
def build_targets_command(session_spec: str, raw_root: Path, out_root: Path, pipeline: str,
                          overrides: tuple[str, ...], workers: int, no_wait: bool, brief: bool = False,
                          reader: ReaderOptions = DEFAULT_OPTIONS) -> None:
    """Build BEV occupancy targets (Zarr v3 shards + Parquet index) for sessions."""
    from tqdm import tqdm

    cfg = load_pipeline(pipeline, list(overrides))
    command = " ".join(["uscenes-tools", *sys.argv[1:]])
    sessions = parse_sessions(session_spec)
    scene_counts = {s: len(discover_scenes(raw_root, s)) for s in sessions}  # fail before building
    failed: list[EmptySessionError] = []
    for session in sessions:
        check_out_dir(Path(out_root) / session_dirname(session))
    for session in sessions:
        with tqdm(total=scene_counts[session], unit="scene", desc=session_dirname(session), leave=False) as bar:
            frames = 0

            def progress(scene: str, n: int, bar: tqdm = bar) -> None:
                nonlocal frames
                frames += n
                bar.set_postfix(scene=scene, frames=frames)
                bar.update(1)

            try:
                summary = build_session(session, raw_root, out_root, cfg, workers, progress, command,
                                        wait=not no_wait, notify=lambda m: tqdm.write(m, file=sys.stderr),
                                        reader=reader)
            except EmptySessionError as exc:  # the other sessions are still built
                bar.close()
                click.echo(f"{session_dirname(session)}: no frame written")
                _print_details(dataclasses.replace(exc.summary, skipped=skipped_inputs(raw_root, session)))
                failed.append(exc)
                continue
        _print_summary(summary, cfg.store.min_written_fraction, brief=brief)
    if len(failed) == 1:
        raise failed[0]
    if failed:
        raise StageError(" | ".join(str(exc) for exc in failed))
