"""The Dask executor of ``build-targets`` (``--executor dask``), beside the process pool of
``workers``: every scene of every requested session is one task on a Dask distributed cluster
(a ``LocalCluster`` here, or a scheduler that dask-jobqueue or dask-kubernetes started), all
submitted at once; workers write their parts to the shared output directory; the client merges
each session in scene order as its scenes finish, validates and writes ``_SUCCESS``
(``session.SessionBuild``). Setup and the storage it assumes: ``docs/cluster.md``.

Only ``console`` imports this module, and only for ``--executor dask``: ``--help`` and plain
builds never import dask.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import socket
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dask
from distributed import Client, Future, KilledWorker, LocalCluster, as_completed, get_worker
from distributed.diagnostics.plugin import WorkerPlugin
from distributed.system import MEMORY_LIMIT

from .. import __version__, errors
from ..config import PipelineConfig
from ..errors import StageError, UScenesError
from ..rosio.source import DEFAULT_OPTIONS, ReaderOptions
from ..sessions import session_dirname
from .parts import read_part_meta
from .session import BuildSummary, EmptySessionError, SessionBuild, output_errors
from .workers import SceneJob, SceneOutcome, build_scene

log = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 4  # an unreachable scheduler: one error line within 10 s, startup included
GIB = 1024**3
# A worker holds one scene's streams and targets (the demo's 350-frame scenes: ~210 MiB) on top
# of what the reader may hold at once: one decompressed chunk and one message at their limits.
SCENE_MEMORY_BYTES = 1 * GIB
# Scheduler settings for scene tasks (seconds to hours each, one thread per worker): a worker is
# sent one scene at a time (Dask's default 1.1 sends a second one to wait on it, which an idle
# worker then cannot take, and which a worker's death reschedules too). A scheduler started
# elsewhere reads them from its own Dask config (docs/cluster.md).
SCHEDULER_CONFIG = {"distributed.scheduler.worker-saturation": 1.0}
TEST_DIE_DIR_ENV = "USCENES_TOOLS_TEST_DIE_DIR"  # test hook: see _die_if_asked


class ClusterError(StageError):
    """The cluster cannot run the build: no scheduler, other code on the workers, a scene
    whose workers keep dying."""


# ---------------------------------------------------------------------------------------------
# On the workers


@dataclass(frozen=True)
class SceneFailure:
    """A scene that failed for a reason of its data (a damaged log, a TF cycle): returned as a
    value, not raised, so that it is recorded once and never retried, and so that no exception
    type of ours has to survive pickling."""

    error: str  # the class name in uscenes_tools.errors
    message: str

    def exception(self) -> UScenesError:
        cls = getattr(errors, self.error, None)
        if isinstance(cls, type) and issubclass(cls, UScenesError):
            with contextlib.suppress(TypeError):  # one whose constructor takes more than a message
                return cls(self.message)
        return StageError(self.message)


@dataclass(frozen=True)
class TaskResult:
    """What one scene task sends back to the client: small (the part's rows, not its arrays,
    which the worker wrote to the shared output directory)."""

    session: int
    index: int  # of the scene in its session
    outcome: SceneOutcome | None
    failure: SceneFailure | None
    worker: str  # address of the worker that ran it
    seconds: float
    cpu_seconds: float  # of the worker process (one task at a time: one thread per worker)


def run_scene(job: SceneJob, client_version: str) -> TaskResult:
    """The task: ``build_scene`` on a worker; errors of the data come back as a value."""
    start, cpu = time.perf_counter(), time.process_time()
    worker = _worker_address()
    _die_if_asked(job)
    outcome, failure = None, None
    if client_version != __version__:  # a worker that joined after the check on connect
        failure = SceneFailure("StageError", f"worker {worker} runs uscenes-tools {__version__}, the client "
                                             f"{client_version}: install the same version on every node")
    else:
        try:
            outcome = build_scene(job)
        except UScenesError as exc:
            failure = SceneFailure(type(exc).__name__, str(exc))
    return TaskResult(job.session, job.scene.index, outcome, failure, worker, time.perf_counter() - start,
                      time.process_time() - cpu)


def _worker_address() -> str:
    try:
        return get_worker().address
    except ValueError:  # not on a worker (called directly)
        return f"pid {os.getpid()}"


def _die_if_asked(job: SceneJob) -> None:
    """Test hook: end this worker process mid-scene, once, when the file
    ``$USCENES_TOOLS_TEST_DIE_DIR/session_NN_<scene>`` exists (the attempt that removes it
    dies, the rescheduled one runs)."""
    directory = os.environ.get(TEST_DIE_DIR_ENV)
    if not directory:
        return
    try:
        os.unlink(Path(directory) / f"{session_dirname(job.session)}_{job.scene.name}")
    except FileNotFoundError:
        return
    os._exit(1)


def node_numba_cache() -> WorkerPlugin:
    """A worker plugin that gives every worker, restarted ones included, a numba cache of its
    node's own (``$NUMBA_CACHE_DIR/<host>``, by default ``<tmp>/uscenes-numba/<host>``): many
    nodes writing one cache on a shared filesystem race, and a kernel compiled for one node's
    CPU must not load on another.

    The variable must be set before the ray caster is imported: numba picks a kernel's cache
    directory when the kernel is defined. So the plugin is a class defined here, in a function,
    which cloudpickle sends by value: unpickling it on a worker imports nothing of the toolkit
    (a class of this module would import the build package, and the ray caster with it).
    """

    class NodeNumbaCache(WorkerPlugin):
        name = "uscenes-numba-cache"

        def setup(self, worker: Any) -> None:  # what it uses of this module's globals: the stdlib
            base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(tempfile.gettempdir(), "uscenes-numba")
            if os.path.basename(base) != socket.gethostname():  # a restarted worker's env has it already
                os.environ["NUMBA_CACHE_DIR"] = os.path.join(base, socket.gethostname())
            if "uscenes_tools.raycast" in sys.modules:  # too late for its kernels: say so in the worker's log
                logging.getLogger("distributed.worker").warning(
                    "uscenes-tools: the ray caster was imported before NUMBA_CACHE_DIR was set; "
                    "its kernels use numba's default cache")

    return NodeNumbaCache()


def _toolkit_version() -> str:
    return __version__


# ---------------------------------------------------------------------------------------------
# Connecting


def worker_memory_bytes(reader: ReaderOptions = DEFAULT_OPTIONS) -> int:
    """The least memory limit a worker needs: what the reader may hold at once at its limits
    (a decompressed chunk and a message) plus one scene. Under it, Dask's nanny would restart
    a worker in the middle of a legitimate scene."""
    return reader.max_chunk_bytes + reader.max_message_bytes + SCENE_MEMORY_BYTES


@dataclass(frozen=True)
class Connection:
    client: Client
    address: str  # as the user gave it (local:N for a cluster started here)
    dashboard: str | None


@contextlib.contextmanager
def connect(scheduler: str, reader: ReaderOptions = DEFAULT_OPTIONS,
            notify: Callable[[str], None] = log.warning, *,
            node_numba_caches: bool | None = None) -> Iterator[Connection]:
    """A client of ``scheduler``: ``local:N`` starts a ``LocalCluster`` of N one-thread worker
    processes here; an address (``tcp://host:8786``) or a scheduler file (``*.json``) connects
    to a running scheduler within ``CONNECT_TIMEOUT_S``. Checks the workers' toolkit version
    and memory limits, and gives every node of a cluster its own numba cache (``local:N``, all
    on this node, keeps numba's default, warm from the process pool's builds;
    ``node_numba_caches`` says otherwise)."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(_quiet_dask_logs())
        client = stack.enter_context(_open_client(scheduler, reader))
        if node_numba_caches is None:
            node_numba_caches = not scheduler.startswith("local:")
        if node_numba_caches:  # before anything imports the ray caster on the workers
            client.register_plugin(node_numba_cache())
        info = _scheduler_info(client)  # asked once: on a large cluster the reply is not small
        _check_workers(client, info["workers"], reader, notify)
        yield Connection(client, scheduler, _dashboard(client, info))


@contextlib.contextmanager
def _quiet_dask_logs() -> Iterator[None]:
    """Dask's own INFO lines (workers starting, closing) stay out of the build's output, unless
    ``-v`` asked for INFO; a worker restarted mid-scene is reported in the summary instead."""
    logger = logging.getLogger("distributed")
    level = logger.level
    if logging.getLogger().getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


@contextlib.contextmanager
def _open_client(scheduler: str, reader: ReaderOptions) -> Iterator[Client]:
    if scheduler.startswith("local:"):
        workers = _local_workers(scheduler)
        memory = max(worker_memory_bytes(reader), int(MEMORY_LIMIT) // workers)
        # Quiet: a worker killed and restarted is reported in the summary, not as a log storm.
        with (dask.config.set(SCHEDULER_CONFIG),
              LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, memory_limit=memory,
                           dashboard_address=":0", silence_logs=logging.CRITICAL) as cluster,
              Client(cluster) as client):
            yield client
        return
    address = _scheduler_file_address(Path(scheduler)) if scheduler.endswith(".json") else scheduler
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:  # ValueError: an address of no known protocol
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        within = "" if isinstance(exc, ValueError) else f" within {CONNECT_TIMEOUT_S} s"
        raise ClusterError(f"cannot reach the Dask scheduler at {scheduler}{within} ({why}); "
                           "check --scheduler, or start a scheduler (docs/cluster.md)") from None
    with client:
        yield client


def _scheduler_file_address(path: Path) -> str:
    """The address in a scheduler file (``dask scheduler --scheduler-file``), waiting up to
    ``CONNECT_TIMEOUT_S`` for a scheduler that is starting to write it (distributed's own
    ``Client(scheduler_file=...)`` waits for the file forever)."""
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while True:
        try:
            return str(json.loads(path.read_text())["address"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            if time.monotonic() > deadline:
                why = exc.strerror if isinstance(exc, OSError) else "no scheduler address in it"
                raise ClusterError(f"cannot read the Dask scheduler file {path} within {CONNECT_TIMEOUT_S} s "
                                   f"({why}); check --scheduler, or start a scheduler (docs/cluster.md)") from None
            time.sleep(0.2)


def _local_workers(scheduler: str) -> int:
    count = scheduler.partition(":")[2]
    if not count.isdigit() or int(count) < 1:
        raise ClusterError(f"--scheduler {scheduler}: expected local:N with N >= 1 worker processes, "
                           "or a scheduler address such as tcp://host:8786")
    return int(count)


def _scheduler_info(client: Client) -> dict[str, Any]:
    """The scheduler's record with every worker in it (``scheduler_info`` lists 5 unless asked
    for all; older distributed, before ``n_workers``, lists all)."""
    try:
        return client.scheduler_info(n_workers=-1)
    except TypeError:
        return client.scheduler_info()


def _check_workers(client: Client, workers: dict[str, dict[str, Any]], reader: ReaderOptions,
                   notify: Callable[[str], None]) -> None:
    """Other toolkit versions on the workers: an error. Workers that may not hold one scene at
    the reader's limits: a warning (they would be restarted mid-scene, then KilledWorker)."""
    try:
        versions = client.run(_toolkit_version)
    except (ModuleNotFoundError, ImportError) as exc:
        raise ClusterError(f"the workers of {client.scheduler.address} cannot import uscenes_tools ({exc}); "
                           "install uscenes-tools[cluster] on every node") from None
    other = sorted(f"{address} has {version}" for address, version in versions.items() if version != __version__)
    if other:
        raise ClusterError(f"the workers run another uscenes-tools than this client ({__version__}): "
                           f"{'; '.join(other[:3])}{' ...' if len(other) > 3 else ''}; install one version on every node")
    needed = worker_memory_bytes(reader)
    small = sorted(a for a, w in workers.items() if 0 < (w.get("memory_limit") or 0) < needed)
    if small:
        notify(f"dask: {len(small)} worker(s) have a memory limit under {needed / GIB:.2f} GiB (the reader's "
               f"--max-chunk-mib + --max-message-mib + {SCENE_MEMORY_BYTES / GIB:.0f} GiB for a scene), e.g. "
               f"{small[0]}: a large scene may get its worker restarted; give workers more memory")


def _dashboard(client: Client, info: dict[str, Any]) -> str | None:
    services = info.get("services", {})
    return client.dashboard_link if "dashboard" in services else None


def workers_line(connection: Connection) -> str:
    """``dask: 2 workers (2 threads) at local:2; dashboard http://...``, for the console."""
    workers = _scheduler_info(connection.client)["workers"]  # now: workers may have joined since connect
    threads = sum(w.get("nthreads", 0) for w in workers.values())
    where = connection.address
    if not where.startswith("local:"):
        where = connection.client.scheduler.address
    line = f"dask: {len(workers)} workers ({threads} threads) at {where}"
    if not workers:
        line += "; the scenes wait for workers to join"
    if connection.dashboard:
        line += f"; dashboard {connection.dashboard}"
    return line


# ---------------------------------------------------------------------------------------------
# The build


@dataclass(frozen=True)
class SessionResult:
    """One session's end: its summary, or the error that stopped it (the others go on)."""

    session: int
    summary: BuildSummary | None = None
    error: UScenesError | None = None


@dataclass
class DaskStats:
    """What the executor did over the whole command, for tests and the benchmark."""

    submitted: int = 0  # scene tasks sent to the cluster (complete parts are not)
    workers: set[str] = field(default_factory=set)  # addresses that ran a scene
    task_seconds: float = 0.0  # sum over tasks of the time inside run_scene
    task_cpu_seconds: float = 0.0  # ... and of their worker process's CPU time
    merge_seconds: float = 0.0  # client time in merging (the part of the build that is serial)
    merge_cpu_seconds: float = 0.0  # ... and the client process's CPU time meanwhile (zarr's threads too)


@dataclass
class _Pending:
    """A session being built: the futures of its scenes and the outcomes not merged yet."""

    build: SessionBuild
    futures: dict[int, Future] = field(default_factory=dict)  # scene index -> its task
    ready: dict[int, SceneOutcome] = field(default_factory=dict)  # finished, waiting for earlier scenes
    ended: bool = False  # finished or failed: later results of its tasks are ignored

    @property
    def complete(self) -> bool:
        return self.build.merged == len(self.build.scenes)


ProgressFn = Callable[[int, str, int], None]  # (session, scene, frames) per finished scene


def build_sessions(client: Client, sessions: Sequence[int], raw_root: Path, out_root: Path,
                   cfg: PipelineConfig, command: str = "", *, wait: bool = True,
                   notify: Callable[[str], None] = log.warning, reader: ReaderOptions = DEFAULT_OPTIONS,
                   progress: ProgressFn | None = None, stats: DaskStats | None = None) -> Iterator[SessionResult]:
    """Build ``sessions`` on ``client``'s cluster; yields each session's result as it ends.

    Every session's lock is taken and its up-to-date check made first; then every scene
    without a complete part is submitted at once, so the cluster stays busy across sessions.
    Each session is merged in scene order as its scenes finish. A scene that fails for a data
    reason ends its session with that error (the other sessions go on); a scene whose workers
    died more than ``distributed.scheduler.allowed-failures`` times, likewise, with one line
    naming it. Any other error, or Ctrl-C, cancels every future and raises; finished parts
    stay for the next run.
    """
    stats = stats if stats is not None else DaskStats()
    builds = [SessionBuild(s, raw_root, out_root, cfg, reader) for s in sessions]  # ConfigError first
    with contextlib.ExitStack() as stack:
        for build in builds:
            stack.enter_context(build)  # unwinds every session not finished: temporary files, locks
        pending: list[_Pending] = []
        for build in builds:
            with output_errors(build.out_dir):
                done = build.open(wait=wait, notify=notify)
            if done is not None:
                build.close()
                yield SessionResult(build.session, summary=done)
            else:
                pending.append(_Pending(build))
        yield from _run(client, pending, command, progress, stats)


def _run(client: Client, pending: list[_Pending], command: str, progress: ProgressFn | None,
         stats: DaskStats) -> Iterator[SessionResult]:
    owner: dict[str, _Pending] = {}  # future key -> its session
    futures: list[Future] = []
    for state in pending:
        state.build.start_merge()
        for job in state.build.jobs:
            reused = read_part_meta(job.parts_dir, job.scene, job.cfg)
            if reused is not None:  # a complete part: not resubmitted
                state.ready[job.scene.index] = SceneOutcome(job.scene.name, reused, True, 0.0)
                continue
            key = f"{session_dirname(job.session)}/{job.scene.name}-{uuid.uuid4().hex[:8]}"
            future = client.submit(run_scene, job, __version__, key=key, pure=False)
            state.futures[job.scene.index] = future
            owner[future.key] = state
            futures.append(future)
    stats.submitted += len(futures)
    try:
        for state in pending:  # sessions all of whose parts were complete, and first scenes reused
            for outcome in state.ready.values():
                if progress is not None:
                    progress(state.build.session, outcome.scene, len(outcome.meta.rows))
            yield from _merge_ready(client, state, command, stats)
        for future in as_completed(futures):
            state = owner[future.key]
            if state.ended:  # its session failed already: a cancelled scene
                continue
            result = _result(client, future, state)
            if isinstance(result, UScenesError):
                yield _fail(client, state, result)
                continue
            stats.workers.add(result.worker)
            stats.task_seconds += result.seconds
            stats.task_cpu_seconds += result.cpu_seconds
            if result.failure is not None:
                yield _fail(client, state, result.failure.exception())
                continue
            assert result.outcome is not None
            # "Reused" is what was complete before this run. A worker can find its own scene's
            # part of this run: the scheduler recomputes a finished task whose result was held
            # by a worker that died.
            state.ready[result.index] = dataclasses.replace(result.outcome, reused=False)
            if progress is not None:
                progress(result.session, result.outcome.scene, len(result.outcome.meta.rows))
            yield from _merge_ready(client, state, command, stats)
    except BaseException:
        client.cancel(futures)  # running scenes finish and keep their parts
        raise


def _result(client: Client, future: Future, state: _Pending) -> TaskResult | UScenesError:
    """The task's result; a scene whose workers kept dying as an error naming it. Any other
    exception of the task is raised (an OSError writing a part as the session's OutputError)."""
    with output_errors(state.build.out_dir):
        try:
            return future.result()
        except KilledWorker:
            index = next(i for i, f in state.futures.items() if f.key == future.key)
            scene = state.build.scenes[index].name
            limit = _allowed_failures(client)
            times = f"{limit + 1} time{'s' if limit else ''}"
            return ClusterError(f"{session_dirname(state.build.session)} {scene}: its worker died while "
                                f"building it, {times} (distributed.scheduler.allowed-failures = {limit}); "
                                "out of memory? The workers' memory limit must hold one scene")


def _allowed_failures(client: Client) -> int:
    """The scheduler's own limit (its config, not this client's)."""
    def allowed(dask_scheduler: Any) -> int:  # a local function: pickled by value
        return dask_scheduler.allowed_failures

    try:
        return int(client.run_on_scheduler(allowed))
    except Exception:  # a scheduler that refuses run_on_scheduler: the client's config
        return int(dask.config.get("distributed.scheduler.allowed-failures"))


def _merge_ready(client: Client, state: _Pending, command: str, stats: DaskStats) -> Iterator[SessionResult]:
    """Merge the session's next scenes that are ready, in scene order; finish it when all are."""
    build = state.build
    start, cpu = time.perf_counter(), time.process_time()
    try:
        with output_errors(build.out_dir):
            while build.merged in state.ready:
                build.add(state.ready.pop(build.merged))
            if not state.complete:
                return
            summary = build.finish(command, retried=_retried(client, state.futures.values()))
    except EmptySessionError as exc:
        yield _fail(client, state, exc)
        return
    finally:
        stats.merge_seconds += time.perf_counter() - start
        stats.merge_cpu_seconds += time.process_time() - cpu
    build.close()
    state.ended = True
    yield SessionResult(build.session, summary=summary)


def _fail(client: Client, state: _Pending, error: UScenesError) -> SessionResult:
    """End one session with ``error``: its other scenes are cancelled, its temporary files
    removed, its lock released; its finished parts stay."""
    client.cancel(list(state.futures.values()))
    state.ended = True
    state.build.abort()
    state.build.close()
    return SessionResult(state.build.session, error=error)


def _retried(client: Client, futures: Sequence[Future] | Any) -> int:
    """How many of these tasks the scheduler ran again because the worker that held them died
    (its per-task ``suspicious`` count: a task running there, or one sent there to wait)."""
    keys = [f.key for f in futures]
    if not keys:
        return 0

    def suspicious(dask_scheduler: Any, keys: list[str]) -> int:  # a local function: pickled by
        tasks = dask_scheduler.tasks  # value, so the scheduler need not import this module
        return sum(1 for k in keys if k in tasks and tasks[k].suspicious > 0)

    try:
        return int(client.run_on_scheduler(suspicious, keys=keys))
    except Exception as exc:  # a scheduler that refuses run_on_scheduler: the count is unknown
        log.warning("dask: cannot ask the scheduler which scenes were retried (%s)", exc)
        return 0
