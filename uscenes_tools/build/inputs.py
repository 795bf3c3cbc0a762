"""What a session folder holds: the logs to build as scenes, and every other entry with why it
is skipped."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from ..errors import (
    ConfigError,
)
from ..files import files_of, scene_name
from ..rosio.rosbag2_source import storage_files
from ..sessions import session_dirname

log = logging.getLogger(__name__)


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


