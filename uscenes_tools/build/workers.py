"""Scenes built in worker processes (fork where it exists), and workers that die with their parent."""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import stat
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from ..config import PipelineConfig
from ..errors import (
    LogReadError,
)
from ..files import sha256_of
from ..raycast import raycast_bev_indexed
from ..rosio.reader import LogStreams, open_log, read_streams
from ..rosio.source import DEFAULT_OPTIONS, ReaderOptions
from .inputs import SceneInput
from .parts import PartMeta, read_part_meta, write_part
from .scene import targets_from_streams

log = logging.getLogger(__name__)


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
def scene_results(jobs: Sequence[SceneJob], workers: int) -> Iterator[Iterator[SceneOutcome]]:
    """Outcomes in job order whatever the scheduling (``workers`` <= 1: in this process).

    Fork (where the platform has it) instead of spawn saves each worker ~2 s of imports.
    Every job is submitted on entry, so the workers fork before this build opens its store;
    workers never use zarr, tqdm or any thread of the parent, so the state of threads an
    earlier build in the same process left behind (zarr's event loop) does not matter to them.

    BLAS runs on one thread in the workers and, while the build runs, here: its matrices are
    3 x 3 and 4 x 4, and its threads only spin (~10 % of a build's CPU with two workers).
    """
    if workers <= 1 or len(jobs) <= 1:
        with threadpool_limits(limits=1, user_api="blas"):
            yield map(build_scene, jobs)
        return
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    if method == "fork":
        _load_kernels(jobs[0].cfg)
        _load_decoders(jobs[0])
    context = multiprocessing.get_context(method)
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                             initializer=_init_worker, initargs=(os.getpid(),)) as pool:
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


# Messages read from the first log, at most, to meet every topic once (``_load_decoders``).
_WARM_UP_MESSAGES = 500


def _load_decoders(job: SceneJob) -> None:
    """Decode the first message of every topic of the first log in the parent, so that forked
    workers inherit the message decoders (rosbags generates each type's code: ~0.3 s CPU per
    worker otherwise). A log that fails here fails again, with its message, in a worker; one
    that is not a regular file or directory (a FIFO) is left to the worker, which may block."""
    path = job.scene.path
    try:
        if not (path.is_dir() or stat.S_ISREG(path.stat().st_mode)):
            return
    except OSError:
        return
    try:
        with open_log(path, job.reader) as source:
            unseen = set(source.topics())
            for count, message in enumerate(source.messages()):
                unseen.discard(message.topic)
                if not unseen or count >= _WARM_UP_MESSAGES:
                    break
    except Exception:  # a warm-up: the worker reports the log's problem
        log.debug("decoder warm-up on %s failed", path, exc_info=True)


def _init_worker(parent_pid: int) -> None:
    die_with_parent(parent_pid)
    threadpool_limits(limits=1, user_api="blas")


_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PARENT_POLL_S = 0.5


def die_with_parent(parent_pid: int) -> None:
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


