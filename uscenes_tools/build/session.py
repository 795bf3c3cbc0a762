"""One session: the lock, resume, the scenes' parts merged in order into the store, ``_SUCCESS``."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..clocks import MS
from ..config import PipelineConfig, load_pipeline
from ..diagnose import Diagnosis
from ..errors import (
    OutputError,
    StageError,
    UScenesError,
    format_stamp,
    rerun_build_targets,
)
from ..files import write_json_atomic
from ..locks import LOCK_NAME, exclusive_lock
from ..masks import sector_mask
from ..rosio.source import DEFAULT_OPTIONS, ReaderOptions
from ..sessions import DEFAULT_RAW_ROOT, DEFAULT_TARGETS_ROOT, session_dirname
from ..store import (
    INDEX_NAME,
    SUCCESS_NAME,
    ZARR_NAME,
    FrameRow,
    TargetsBlock,
    TargetsWriter,
    block_specs,
    make_attrs,
    make_manifest,
    manifest_problems,
    write_index,
)
from ..targets_format import FORMAT_VERSION
from .inputs import SceneInput, discover_scenes, input_fingerprint, skipped_inputs
from .parts import PARTS_DIR, PartMeta, part_paths
from .scene import with_row
from .workers import SceneJob, SceneOutcome, scene_results

log = logging.getLogger(__name__)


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
    scenes_retried: int = 0  # scenes run again after their worker died (Dask executor)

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
    build = SessionBuild(session, raw_root, out_root, cfg or load_pipeline(), reader)
    with output_errors(build.out_dir), build:
        done = build.open(wait=wait, notify=notify or log.warning)
        if done is not None:
            return done
        with scene_results(build.jobs, workers) as results:
            build.start_merge()  # after the pool has forked: see scene_results
            for outcome in results:
                build.add(outcome)  # in scene order, while later scenes still run
                if progress is not None:
                    progress(outcome.scene, len(outcome.meta.rows))
            return build.finish(command)


class SessionBuild:
    """One session's build in steps, so that an executor can hold many sessions at once
    (the Dask executor submits every session's scenes before merging any):

    ``open`` takes the lock and returns the summary of an up-to-date session (or None: build
    it; ``jobs`` are then its scenes); ``start_merge``, then ``add`` each scene's outcome in
    scene order, then ``finish``. Used as a context manager, the lock is released on exit,
    and an exception on the way removes the temporary files (parts are kept). The caller
    wraps the steps in ``output_errors(build.out_dir)``.
    """

    def __init__(self, session: int, raw_root: Path, out_root: Path, cfg: PipelineConfig,
                 reader: ReaderOptions = DEFAULT_OPTIONS) -> None:
        self.start = time.perf_counter()
        self.session = session
        self.cfg = cfg
        self.reader = reader
        self.scenes = discover_scenes(raw_root, session)  # ConfigError before anything is touched
        self.out_dir = Path(out_root) / session_dirname(session)
        self.build_key = _build_key(self.scenes, cfg)
        self.skipped = skipped_inputs(raw_root, session)
        self.jobs: list[SceneJob] = []
        self._lock = contextlib.ExitStack()
        self._locked = False
        self._merger: _Merger | None = None

    def __enter__(self) -> SessionBuild:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: object) -> None:
        if exc_type is not None:
            self.abort()
        self.close()

    def open(self, *, wait: bool = True, notify: Callable[[str], None] = log.warning) -> BuildSummary | None:
        """Take the lock; the summary of an up-to-date session, or None after preparing the
        parts directory (``jobs`` set)."""
        _make_out_dir(self.out_dir)
        self._lock.enter_context(exclusive_lock(self.out_dir / LOCK_NAME, wait=wait,
                                                on_wait=lambda m: notify(f"{self.out_dir.name}: {m}")))
        self._locked = True
        done = _up_to_date(self.out_dir, self.build_key, self.session, self.start, notify)
        if done is not None:
            return dataclasses.replace(done, skipped=self.skipped)
        parts_dir = _prepare(self.out_dir)
        self.jobs = [SceneJob(self.session, s, self.cfg, parts_dir, self.reader) for s in self.scenes]
        return None

    def start_merge(self) -> None:
        """Open the store being written (the caller holds the lock and has called ``open``)."""
        self._merger = _Merger(self.out_dir, self.cfg)

    def add(self, outcome: SceneOutcome) -> None:
        """The next scene's outcome, in scene order."""
        assert self._merger is not None, "start_merge first"
        self._merger.add(self.scenes[self.merged], outcome)

    @property
    def merged(self) -> int:
        """How many scenes are merged so far (the next ``add`` is scene ``merged``)."""
        return 0 if self._merger is None else len(self._merger.outcomes)

    def finish(self, command: str, *, retried: int = 0) -> BuildSummary:
        """Merge done: rename the store into place, write ``_SUCCESS``, remove the parts."""
        assert self._merger is not None, "start_merge first"
        summary = self._merger.finish(self.session, self.scenes, command, self.build_key)
        reused = sum(o.reused for o in self._merger.outcomes)
        summary = _finish(self.out_dir, summary, self.start, reused)
        return dataclasses.replace(summary, skipped=self.skipped, scenes_retried=retried)

    def abort(self) -> None:
        """Remove the temporary store files and leftovers of this build (parts are kept);
        only while the lock is held (never another build's files)."""
        if self._merger is not None:
            self._merger.abort()
        if self._locked:
            _remove_leftovers(self.out_dir)

    def close(self) -> None:
        """Release the lock (idempotent)."""
        self._lock.close()
        self._locked = False


def _build_key(scenes: Sequence[SceneInput], cfg: PipelineConfig) -> dict[str, Any]:
    return {"pipeline_digest": cfg.digest(), "code_version": __version__,
            "format_version": FORMAT_VERSION,
            "inputs": [{"name": s.path.name, **input_fingerprint(s.path)} for s in scenes]}


@contextlib.contextmanager
def output_errors(out_dir: Path) -> Iterator[None]:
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
    """A finished scene's frames as the block of rows from ``base`` of the session."""
    npz, _ = part_paths(parts_dir, scene.name)
    with np.load(npz) as part:
        arrays = {spec.name: part[spec.name] for spec in block_specs()}
    return TargetsBlock(start=base, arrays=arrays)


def _global_rows(metas: Sequence[PartMeta]) -> list[FrameRow]:
    """Every scene's rows with ``row`` made global (written frames numbered across scenes)."""
    rows, base = [], 0
    for meta in metas:
        rows += [with_row(row, base + row.row) if row.row >= 0 else row for row in meta.rows]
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


