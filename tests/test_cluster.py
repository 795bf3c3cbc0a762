"""build-targets on Dask distributed (issue 27): a LocalCluster of 2 worker processes, shared by
the module, builds 2 sessions x 2 scenes of the wall scene; the stores must equal the process
pool's. Faults: a worker killed mid-scene, a client stopped after some parts, a damaged log, an
unreachable scheduler. Needs the cluster extra (skipped without it)."""

from __future__ import annotations

import importlib.util
import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("distributed")

import zarr
from distributed import Client
from helpers.wall_scene import CFG, OVERRIDES, assert_same_arrays, write_session

import uscenes_tools
from uscenes_tools import store
from uscenes_tools.build import build_session, discover_scenes, read_part_meta
from uscenes_tools.build.cluster import (
    TEST_DIE_DIR_ENV,
    DaskStats,
    SessionResult,
    build_sessions,
    connect,
)
from uscenes_tools.cli import main
from uscenes_tools.errors import LogReadError

ROOT = Path(__file__).resolve().parents[1]
SESSIONS = (2, 3)
SETS = [arg for item in OVERRIDES for arg in ("--set", item)]


@pytest.fixture(scope="module")
def die_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("die")


@pytest.fixture(scope="module")
def client(die_dir: Path) -> Iterator[Client]:
    """The cluster ``build-targets --executor dask`` starts by default (``connect("local:2")``:
    a LocalCluster of 2 one-thread worker processes), for the module; its workers see the test
    hook's directory (a file there makes one attempt of that scene end its worker). A local
    cluster keeps numba's default cache, which the pool's builds have filled."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(TEST_DIE_DIR_ENV, str(die_dir))
        with connect("local:2") as connection:
            yield connection.client


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Raw logs of 2 sessions x 2 scenes, and their build by the process pool."""
    root = tmp_path_factory.mktemp("cluster")
    for session in SESSIONS:
        write_session(root / "raw", session=session, scenes=2)
        build_session(session, root / "raw", root / "pool", CFG, workers=2)
    return root / "raw", root / "pool"


def _build(client: Client, raw: Path, out: Path, stats: DaskStats | None = None, **kw) -> list[SessionResult]:
    return list(build_sessions(client, SESSIONS, raw, out, CFG, "test", stats=stats, **kw))


def _assert_identical(reference: Path, out: Path) -> None:
    """Arrays, frames.parquet and attributes, except provenance.command."""
    for session in SESSIONS:
        a, b = reference / f"session_{session:02d}", out / f"session_{session:02d}"
        assert (b / store.SUCCESS_NAME).is_file() and not (b / ".parts").exists()
        assert_same_arrays(a, b)
        attrs_a, attrs_b = (dict(zarr.open_group(p / "targets.zarr", mode="r").attrs) for p in (a, b))
        for attrs in (attrs_a, attrs_b):
            attrs["provenance"] = {k: v for k, v in attrs["provenance"].items() if k != "command"}
        assert attrs_a == attrs_b


def test_a_local_cluster_builds_what_the_pool_builds(client: Client, reference: tuple[Path, Path],
                                                     tmp_path: Path) -> None:
    raw, pool = reference
    stats = DaskStats()
    results = sorted(_build(client, raw, tmp_path, stats), key=lambda r: r.session)  # as they end
    assert [r.session for r in results] == list(SESSIONS), results
    assert [r.summary.frames_written for r in results] == [80, 80]
    assert stats.submitted == 4  # one task per scene
    assert len(stats.workers) == 2  # scenes ran on both workers
    _assert_identical(pool, tmp_path)
    again = _build(client, raw, tmp_path, DaskStats())
    assert all(r.summary.up_to_date for r in again)


def test_a_worker_killed_mid_scene_is_retried_and_the_store_is_complete(
        client: Client, reference: tuple[Path, Path], die_dir: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    raw, pool = reference
    hook = die_dir / "session_03_scene_001"
    hook.touch()  # the first attempt of session 3's scene_001 ends its worker process
    main(["build-targets", "--session", "2,3", "--raw-root", str(raw), "--out", str(tmp_path),
          "--executor", "dask", "--scheduler", client.scheduler.address, *SETS])
    assert not hook.exists()  # the hook fired
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("session_03:"))
    # Session 2 may say so too: a finished scene whose result the dead worker held is run again
    # (it then finds its part), and the scheduler counts that as a retry as well.
    # Session 3 says 2 when its other scene's result was on that worker (run again likewise).
    assert re.search(r"2 scenes, 0 reused, [12] retried after a worker died\)", line), out
    _assert_identical(pool, tmp_path)


def _set_allowed_failures(client: Client, limit: int) -> None:
    def update(dask_scheduler, limit: int) -> None:
        dask_scheduler.allowed_failures = limit

    client.run_on_scheduler(update, limit=limit)


def test_a_scene_whose_worker_dies_past_the_limit_is_one_error_line_naming_it(
        client: Client, reference: tuple[Path, Path], die_dir: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    raw, _ = reference
    (die_dir / "session_02_scene_000").touch()
    _set_allowed_failures(client, 0)  # the first death is past the limit
    try:
        with pytest.raises(SystemExit) as exit_info:
            main(["build-targets", "--session", "2,3", "--raw-root", str(raw), "--out", str(tmp_path),
                  "--executor", "dask", "--scheduler", client.scheduler.address, *SETS])
    finally:
        _set_allowed_failures(client, 3)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if line.startswith("error:")]
    assert errors == ["error: session_02 scene_000: its worker died while building it, 1 time "
                      "(distributed.scheduler.allowed-failures = 0); out of memory? The workers' memory "
                      "limit must hold one scene"], captured.err
    assert "session_02: not built (ClusterError, below)" in captured.out
    assert (tmp_path / "session_03" / store.SUCCESS_NAME).is_file()  # the other session is built
    assert not (tmp_path / "session_02" / store.SUCCESS_NAME).exists()


class _Stop(Exception):
    """The client stopping (a kill or Ctrl-C) after its first finished scene."""


def _idle(client: Client, timeout_s: float = 60) -> None:
    """Wait until no worker runs a task (cancelled scenes that were running finish their parts)."""
    def executing(dask_worker) -> int:
        return len(dask_worker.state.executing)

    deadline = time.monotonic() + timeout_s
    while any(client.run(executing).values()):
        assert time.monotonic() < deadline
        time.sleep(0.1)


def test_a_stopped_client_resumes_and_resubmits_only_the_missing_scenes(
        client: Client, reference: tuple[Path, Path], tmp_path: Path) -> None:
    raw, pool = reference

    def stop(session: int, scene: str, frames: int) -> None:
        raise _Stop

    with pytest.raises(_Stop):
        _build(client, raw, tmp_path, progress=stop)
    _idle(client)
    parts = {s: sum(read_part_meta(tmp_path / f"session_{s:02d}" / ".parts", scene, CFG) is not None
                    for scene in discover_scenes(raw, s)) for s in SESSIONS}
    for session in SESSIONS:  # incomplete, no temporary file, the lock free
        directory = tmp_path / f"session_{session:02d}"
        assert not (directory / store.SUCCESS_NAME).exists()
        assert not list(directory.glob(".*.tmp*")) and not list((directory / ".parts").glob(".*.tmp-*"))
    assert 1 <= sum(parts.values()) <= 4
    stats = DaskStats()
    results = _build(client, raw, tmp_path, stats, wait=False)
    assert stats.submitted == 4 - sum(parts.values())
    assert {r.session: r.summary.scenes_reused for r in results} == parts
    _assert_identical(pool, tmp_path)


def test_a_damaged_log_ends_its_session_once_and_the_others_are_built(
        client: Client, reference: tuple[Path, Path], tmp_path: Path) -> None:
    raw, _ = reference
    damaged = tmp_path / "raw"
    for session in SESSIONS:
        (damaged / f"session_{session:02d}").mkdir(parents=True)
        for log in sorted((raw / f"session_{session:02d}").iterdir()):
            (damaged / log.parent.name / log.name).symlink_to(log)
    (damaged / "session_03" / "scene_002.mcap").write_bytes(b"not an mcap file")
    stats = DaskStats()
    results = {r.session: r for r in _build(client, damaged, tmp_path / "out", stats)}
    assert results[2].summary is not None and results[2].summary.frames_written == 80
    assert isinstance(results[3].error, LogReadError) and "scene_002.mcap" in str(results[3].error)
    assert stats.submitted == 5  # each scene once: a failure of the data is not retried
    assert not (tmp_path / "out" / "session_03" / store.SUCCESS_NAME).exists()


def test_an_unreachable_scheduler_is_one_error_line_within_10_s(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_session(tmp_path / "raw", session=2, scenes=1)
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{probe.getsockname()[1]}"
    start = time.monotonic()
    with pytest.raises(SystemExit) as exit_info:
        main(["build-targets", "--session", "2", "--raw-root", str(tmp_path / "raw"), "--out",
              str(tmp_path / "out"), "--executor", "dask", "--scheduler", address, *SETS])
    seconds = time.monotonic() - start
    assert seconds < 10, seconds
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot reach the Dask scheduler at " + address), err


def test_help_and_plain_builds_do_not_import_dask(tmp_path: Path) -> None:
    write_session(tmp_path / "raw", session=2, scenes=1)
    code = ("import sys\nfrom uscenes_tools.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            f"main(['build-targets', '--session', '2', '--raw-root', {str(tmp_path / 'raw')!r}, '--out', "
            f"{str(tmp_path / 'out')!r}, '--workers', '1', *{SETS!r}])\n"
            "print('IMPORTED', sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed'}))\n")
    package_root = str(Path(uscenes_tools.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "IMPORTED []" in result.stdout
    assert (tmp_path / "out" / "session_02" / store.SUCCESS_NAME).is_file()


def test_the_slurm_launcher_writes_a_job_script_of_one_thread_workers() -> None:
    """docs/cluster/slurm_launcher.py with dask-jobqueue: the job script SLURM would run (no
    SLURM here); the sbatch equivalent is valid bash."""
    pytest.importorskip("dask_jobqueue")
    path = ROOT / "docs" / "cluster" / "slurm_launcher.py"
    spec = importlib.util.spec_from_file_location("slurm_launcher", path)
    launcher = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launcher)
    with launcher.make_cluster(queue="cpu", account="lab", cores=16, memory="64GB", walltime="04:00:00",
                               venv="/shared/uscenes/.venv") as cluster:
        script = cluster.job_script()
    lines = script.splitlines()
    for directive in ("#SBATCH -p cpu", "#SBATCH -A lab", "#SBATCH --cpus-per-task=16", "#SBATCH --mem=60G",
                      "#SBATCH -t 04:00:00", "source /shared/uscenes/.venv/bin/activate",
                      'export NUMBA_CACHE_DIR="${TMPDIR:-/tmp}/uscenes-numba"'):
        assert directive in lines, script
    worker = lines[-1]
    assert worker.startswith("/shared/uscenes/.venv/bin/python -m distributed.cli.dask_worker tcp://"), worker
    for option in ("--nthreads 1", "--nworkers 16", "--memory-limit 3.73GiB", "--nanny", "--local-directory $TMPDIR"):
        assert option in worker, worker
    with pytest.raises(SystemExit, match="under the 1.75 GiB"):
        launcher.make_cluster(queue=None, account=None, cores=16, memory="16GB", walltime="1:00:00", venv="v")
    subprocess.run(["bash", "-n", str(ROOT / "docs" / "cluster" / "build_targets.sbatch")], check=True)


def test_every_node_gets_a_numba_cache_of_its_own(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The worker plugin of remote clusters: ``$NUMBA_CACHE_DIR/<host>`` (or ``<tmp>/uscenes-numba/
    <host>``), once, even when a restarted worker inherits the variable; it travels by value
    (unpickling it imports nothing of the toolkit, which would be too late for numba)."""
    import pickle

    from distributed.protocol.pickle import dumps

    from uscenes_tools.build.cluster import node_numba_cache

    host = socket.gethostname()
    plugin = node_numba_cache()
    code = ("import pickle, sys; pickle.loads(sys.stdin.buffer.read())\n"
            "print(sorted(m for m in sys.modules if m.startswith('uscenes_tools')))")
    unpickled = subprocess.run([sys.executable, "-c", code], input=dumps(plugin), capture_output=True, timeout=60)
    assert unpickled.stdout.decode().strip() == "[]", unpickled.stderr.decode()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    pickle.loads(dumps(plugin)).setup(None)
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / host)
    plugin.setup(None)  # a restarted worker: the same directory
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / host)
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    plugin.setup(None)
    assert os.environ["NUMBA_CACHE_DIR"].endswith(f"uscenes-numba/{host}")


def test_a_worker_of_another_version_fails_its_scenes_with_one_line(reference: tuple[Path, Path],
                                                                    tmp_path: Path) -> None:
    """A worker that joins after the check on connect, with another uscenes-tools: its scene
    comes back as a failure naming both versions (run here, in this process)."""
    from uscenes_tools.build import SceneJob
    from uscenes_tools.build.cluster import run_scene

    raw, _ = reference
    job = SceneJob(2, discover_scenes(raw, 2)[0], CFG, tmp_path)
    result = run_scene(job, "0.0.1")
    assert result.outcome is None and not list(tmp_path.iterdir())
    error = result.failure.exception()
    assert f"runs uscenes-tools {uscenes_tools.__version__}, the client 0.0.1" in str(error)
