"""One build at a time per session output (issue 11, points 1 and 9): an fcntl lock held for
the whole build; a second build waits for it, or fails at once with ``--no-wait``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers.wall_scene import CFG, OVERRIDES, assert_same_arrays, write_and_build

import uscenes_tools
from uscenes_tools.build import build_session
from uscenes_tools.cli import main
from uscenes_tools.errors import BuildLockedError
from uscenes_tools.locks import LOCK_NAME, exclusive_lock
from uscenes_tools.validate import validate_session

DEADLINE_S = 180  # generous: the machine may be busy; not a timing assertion


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Raw logs and an uninterrupted build of them."""
    root = tmp_path_factory.mktemp("lock")
    return root / "raw", write_and_build(root, "ref")


def _command(raw: Path, out: Path, *extra: str) -> list[str]:
    command = [sys.executable, "-m", "uscenes_tools.cli", "build-targets", "--session", "4",
               "--raw-root", str(raw), "--out", str(out), "--workers", "1", *extra]
    return command + [arg for item in OVERRIDES for arg in ("--set", item)]


def _env() -> dict[str, str]:
    """The subprocess imports the same uscenes_tools as this test."""
    package_root = str(Path(uscenes_tools.__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")])}


def _assert_complete_and_clean(session_dir: Path, reference: Path) -> None:
    assert validate_session(session_dir).ok
    assert_same_arrays(reference, session_dir)
    assert sorted(p.name for p in session_dir.iterdir()) == [".lock", "_SUCCESS", "frames.parquet", "targets.zarr"]


def test_two_builds_started_together_both_end_complete(reference: tuple[Path, Path], tmp_path: Path) -> None:
    raw, ref = reference
    processes = [subprocess.Popen(_command(raw, tmp_path), env=_env(), stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=DEADLINE_S) for p in processes]
    for process, (_, err) in zip(processes, results, strict=True):
        assert process.returncode == 0, err
        assert "Traceback" not in err and "Error" not in err, err
    summaries = sorted(_summary_line(out) for out, _ in results)
    # Whichever got the lock second either waited and found it complete, or (started late)
    # found it complete at once: never a second build over the first one's files.
    assert summaries[0].startswith("session_04: 80 of 80 frames written"), summaries
    assert summaries[1].startswith("session_04: up to date (80 frames"), summaries
    _assert_complete_and_clean(tmp_path / "session_04", ref)


def _summary_line(stdout: str) -> str:
    return next(line for line in stdout.splitlines() if line.startswith("session_04:"))


def test_a_second_build_waits_for_the_lock_then_finds_the_session_complete(
        reference: tuple[Path, Path], tmp_path: Path) -> None:
    raw, ref = reference
    session_dir = tmp_path / "session_04"
    session_dir.mkdir()
    with exclusive_lock(session_dir / LOCK_NAME):
        process = subprocess.Popen(_command(raw, tmp_path), env=_env(), stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
        waiting = _read_until(process, "waiting for the build holding")
        assert f"session_04: waiting for the build holding {session_dir / LOCK_NAME} (pid {os.getpid()}) " \
               "to finish..." in waiting
        assert process.poll() is None and not (session_dir / "_SUCCESS").exists()
    out, err = process.communicate(timeout=DEADLINE_S)  # released: now it builds
    assert process.returncode == 0, err
    assert "session_04: 80 of 80 frames written" in out
    _assert_complete_and_clean(session_dir, ref)


def _read_until(process: subprocess.Popen, text: str) -> str:
    """stderr of ``process`` up to the first line holding ``text``."""
    seen = ""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        seen += line
        if text in line or (not line and process.poll() is not None):
            break
    assert text in seen, seen
    return seen


def test_no_wait_fails_at_once_while_another_holds_the_lock(reference: tuple[Path, Path], tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    raw, _ = reference
    session_dir = tmp_path / "session_04"
    session_dir.mkdir()
    lock = session_dir / LOCK_NAME
    with exclusive_lock(lock):
        with pytest.raises(BuildLockedError) as info:
            build_session(4, raw, tmp_path, CFG, workers=1, wait=False)
        assert info.value.holder_pid == os.getpid()
        with pytest.raises(SystemExit) as exit_info:
            main(_command(raw, tmp_path, "--no-wait")[3:])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert f"error: another build-targets (pid {os.getpid()}) is building this session and holds {lock}; " \
               "wait for it to finish, or run again without --no-wait to wait for it" in err
        assert "Traceback" not in err
    assert sorted(p.name for p in session_dir.iterdir()) == [".lock"]  # nothing touched


def test_the_kernel_releases_the_lock_of_a_killed_build(tmp_path: Path) -> None:
    lock = tmp_path / LOCK_NAME
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from uscenes_tools.locks import exclusive_lock\n"
         f"with exclusive_lock(__import__('pathlib').Path({str(lock)!r})):\n"
         "    print('held', flush=True); time.sleep(600)"],
        env=_env(), stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(BuildLockedError):
        with exclusive_lock(lock, wait=False):
            pass
    holder.kill()
    assert holder.wait() == -9
    with exclusive_lock(lock, wait=False):  # no stale lock, nothing to clean up
        assert lock.read_text().strip() == str(os.getpid())
