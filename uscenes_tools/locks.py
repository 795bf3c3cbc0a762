"""An exclusive lock per session output (``OUT/session_NN/.lock``), held for a whole build.

``flock`` on an open file: the kernel releases it when the holder's last descriptor closes,
so a build killed with SIGKILL never leaves a stale lock behind, and there is nothing to clean
up. Pool workers forked by the holder inherit the descriptor, so a new build also waits for
workers that outlive a killed parent. The file holds the holder's pid for the waiting message;
it is never deleted (deleting a lock file that others wait on would split the lock in two).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from .errors import BuildLockedError

LOCK_NAME = ".lock"


@contextlib.contextmanager
def exclusive_lock(path: Path, *, wait: bool = True,
                   on_wait: Callable[[str], None] | None = None) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if needed) for the ``with`` body.

    Held by another process: ``wait`` blocks until it is released (calling ``on_wait`` once
    with a message naming the lock and the holder's pid), otherwise raises
    ``BuildLockedError`` at once.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder_pid(fd)
            if not wait:
                raise BuildLockedError(str(path), holder) from None
            if on_wait is not None:
                who = f"pid {holder}" if holder is not None else "another process"
                on_wait(f"waiting for the build holding {path} ({who}) to finish...")
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock (unless a forked worker still holds the descriptor)


def _holder_pid(fd: int) -> int | None:
    """The pid the holder wrote, or None (not written yet, or not a number)."""
    try:
        return int(os.pread(fd, 32, 0).decode().strip())
    except (OSError, ValueError):
        return None
