"""Exception hierarchy of uscenes-tools.

Every message names the file, topic, time or key concerned and what was expected, e.g.
``Could not read /sonar_node/point_cloud in scene_000.mcap at t=1716815835.840639990: field 'z'
missing``. The CLI turns these into a one-line error and a non-zero exit.
"""

from __future__ import annotations

from pathlib import Path


class UScenesError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(UScenesError, ValueError):
    """A pipeline definition or command-line value is invalid (names the key)."""


class LogReadError(UScenesError):
    """A raw log cannot be read or decoded (names the file, topic and time)."""


class LogWriteError(UScenesError):
    """A raw log cannot be written."""


class FormatError(UScenesError, ValueError):
    """An output artefact (shard, index, manifest) is not of the expected format or version."""


class StageError(UScenesError):
    """A pipeline stage could not process its input (names the scene and frame)."""


def rerun_build_targets(purpose: str = "") -> str:
    """How every message tells the user to build again, in one wording:
    ``re-run `uscenes-tools build-targets` to repair it`` (``purpose`` "to repair it")."""
    return "re-run `uscenes-tools build-targets`" + (f" {purpose}" if purpose else "")


def format_stamp(stamp_ns: int) -> str:
    """``1716815835840639990`` -> ``'1716815835.840639990'``: exact, for error messages."""
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(int(stamp_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


class DamagedStoreError(FormatError):
    """A shard file of a targets store is missing or does not decode: the store is not what
    the build wrote, and zarr would read a missing shard as zeros.

    Built from fields, so that every damaged-store message, whoever finds the damage (the
    reader, ``validate``), reads the same: ``path`` the ``targets.zarr`` directory, ``array``
    the array, ``shard`` its shard file's key (``c/2/0/0``), ``rows`` what the shard holds
    (``frames 32..47``), ``reason`` what is wrong with it (``is missing``, ``does not decode
    (...)``), ``others`` how many more shard files of the store are damaged too.
    """

    def __init__(self, path: Path | str, array: str, shard: str, rows: str, reason: str,
                 others: int = 0) -> None:
        self.path, self.array, self.shard, self.rows = Path(path), array, shard, rows
        self.reason, self.others = reason, others
        also = f", and {others} other shard file(s) of the store likewise" if others else ""
        super().__init__(
            f"{self.path}: array {array!r}: shard file {self.path / array / shard} ({rows}) {reason}{also}; "
            "expected every shard file that the array's shape implies, each decoding with matching "
            f"checksums; the store is damaged: {rerun_build_targets('to rebuild it')}")

    def __reduce__(self) -> tuple[type, tuple[object, ...]]:  # pickled from its fields, not its message
        return type(self), (self.path, self.array, self.shard, self.rows, self.reason, self.others)


class OutputError(UScenesError):
    """The output directory cannot be written (full disk, a file where a directory belongs,
    no permission); names the path and what to do."""


class BuildLockedError(UScenesError):
    """Another build holds the lock of a session's output (``--no-wait``)."""

    def __init__(self, lock_path: str, holder_pid: int | None) -> None:
        self.lock_path, self.holder_pid = lock_path, holder_pid
        holder = f"pid {holder_pid}" if holder_pid is not None else "another process"
        super().__init__(f"another build-targets ({holder}) is building this session and holds {lock_path}; "
                         "wait for it to finish, or run again without --no-wait to wait for it")
