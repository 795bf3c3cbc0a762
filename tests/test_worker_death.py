"""Workers die with their parent (issue 11, point 8): ``kill -9`` of the build process leaves
no pool worker running. The scenes are FIFOs, so each worker blocks opening its log and the
build is certainly still running when it is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import uscenes_tools

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")


def _children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid``, from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"  # a zombie has exited; only its reaper is missing


def _wait_for(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def test_sigkill_of_the_build_leaves_no_worker(tmp_path: Path) -> None:
    session = tmp_path / "raw" / "session_04"
    session.mkdir(parents=True)
    for k in range(2):
        os.mkfifo(session / f"scene_{k:03d}.mcap")  # opening it for reading blocks: a worker hangs
    root = Path(uscenes_tools.__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    build = subprocess.Popen(
        [sys.executable, "-m", "uscenes_tools.cli", "build-targets", "--session", "4", "--raw-root",
         str(tmp_path / "raw"), "--out", str(tmp_path / "out"), "--workers", "2"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        assert _wait_for(lambda: len(_children(build.pid)) >= 2, 120), "the pool did not start"
        workers = _children(build.pid)
        os.kill(build.pid, signal.SIGKILL)
        build.wait(timeout=30)
        assert _wait_for(lambda: not any(_alive(w) for w in workers), 10), \
            f"workers {[w for w in workers if _alive(w)]} outlived the killed build"
    finally:  # never leave a process of this test behind
        for pid in [build.pid, *workers]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        build.wait(timeout=30)


# A "parent" that starts a "worker" running the initializer where prctl is not available (the
# fallback: a thread polling the parent's pid), prints the worker's pid and waits. The parent's
# pid is passed down, as the pool passes it to its initializer.
_PARENT = """
import os, subprocess, sys
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], str(os.getpid()), sys.argv[2]])
print(child.pid, flush=True)
child.wait()
"""
_WORKER = """
import pathlib, sys, time, types
from uscenes_tools.build import workers as build

def no_prctl(*args, **kwargs):
    raise OSError("no prctl here")

build.ctypes = types.SimpleNamespace(CDLL=no_prctl)  # as where prctl is missing
build.die_with_parent(int(sys.argv[1]))
pathlib.Path(sys.argv[2]).write_text("watching")
time.sleep(120)
"""


def test_the_portable_fallback_also_ends_an_orphaned_worker(tmp_path: Path) -> None:
    root = Path(uscenes_tools.__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    ready = tmp_path / "ready"
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _WORKER, str(ready)], env=env,
                              stdout=subprocess.PIPE, text=True)
    worker = -1
    try:
        assert parent.stdout is not None
        worker = int(parent.stdout.readline())
        assert _wait_for(ready.exists, 60), "the worker did not start watching"
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=30)
        assert _wait_for(lambda: not _alive(worker), 10), "the worker outlived its parent"
    finally:
        for pid in (parent.pid, worker):
            if pid > 0 and _alive(pid):
                os.kill(pid, signal.SIGKILL)
        parent.wait(timeout=30)
