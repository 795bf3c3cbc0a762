"""File utilities every stage shares: atomic writes, log hashing, scene names.

Writes go to a temporary file beside the target and are renamed onto it, so a reader (or a
re-run after a kill) sees either the old file or the whole new one, never a partial write.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

HASH_BLOCK = 8 * 1024 * 1024  # bytes read at a time when hashing a log
# In the name of the temporary file of an atomic write (".name.tmp-PID"): what a kill leaves
# behind, and what the build's clean-up removes (under the session's lock).
PARTIAL_MARK = ".tmp-"


@contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path``: write it in the block; it replaces ``path`` at the end.

    If the block raises, the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}{PARTIAL_MARK}{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """``data`` as sorted, indented JSON (stable bytes for the same data)."""
    write_text_atomic(path, json.dumps(data, sort_keys=True, indent=1) + "\n")


def files_of(path: Path) -> list[Path]:
    """The files of a log: itself, or a rosbag2 directory's files in name order."""
    path = Path(path)
    return sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]


def sha256_of(path: Path) -> str:
    """sha256 over the log's bytes (a directory: relative names and bytes, in name order)."""
    path = Path(path)
    digest = hashlib.sha256()
    for file in files_of(path):
        if path.is_dir():
            digest.update(str(file.relative_to(path)).encode() + b"\0")
        with file.open("rb") as fh:
            while block := fh.read(HASH_BLOCK):
                digest.update(block)
    return digest.hexdigest()


def scene_name(path: Path) -> str:
    """A log's scene name: a file's stem (``scene_000.mcap``), a rosbag2 directory's whole name.

    A directory keeps any suffix in its name (``dive_3.db3/`` is scene ``dive_3.db3``): it is
    the name the build gives the scene, and QA finds the scene's log by it.
    """
    path = Path(path)
    return path.name if path.is_dir() else path.stem
