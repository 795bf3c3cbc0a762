"""What every log reader yields: topics and decoded messages in log-time order.

A ``LogSource`` hides the container (MCAP, rosbag2, ROS 1 bag, native .sonar), like rosbags'
``AnyReader``. Corrupt containers raise ``LogReadError`` naming the file (and the topic and
time of the last good message); a single message that does not decode is skipped and
described in ``LogSource.problems`` instead, so one bad message never loses a whole log.
"""

from __future__ import annotations

import abc
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from ..errors import LogReadError, format_stamp

# What a container's first bytes are (its "magic"), to tell what a file is whatever its name.
MAGICS: dict[str, bytes] = {
    "mcap": b"\x89MCAP0\r\n",
    "rosbag1": b"#ROSBAG V2.0\n",
    "sqlite3": b"SQLite format 3\x00",
}
_FORMAT_NAMES = {"mcap": "an MCAP file", "rosbag1": "a ROS 1 bag",
                 "sqlite3": "an SQLite database (rosbag2 .db3 storage)"}
_SUFFIXES = {"mcap": ".mcap", "rosbag1": ".bag"}


def detect_format(path: Path) -> str | None:
    """The container that the first bytes of file ``path`` announce (a key of ``MAGICS``), or None."""
    try:
        with Path(path).open("rb") as stream:
            head = stream.read(max(map(len, MAGICS.values())))
    except OSError:
        return None  # the reader itself reports an unreadable file
    return next((fmt for fmt, magic in MAGICS.items() if head.startswith(magic)), None)


def check_format(path: Path, expected: str) -> None:
    """A ``LogReadError`` when file ``path`` is another known container than ``expected``.

    Without it an MCAP file named ``.bag`` is parsed as a ROS 1 bag and fails with whatever the
    bag reader trips over first (a UnicodeDecodeError).
    """
    found = detect_format(path)
    if found is None or found == expected:
        return
    fix = (f": rename it to {Path(path).stem}{_SUFFIXES[found]}" if found in _SUFFIXES
           else "; give the rosbag2 directory (with its metadata.yaml) instead")
    raise LogReadError(f"{path}: this is {_FORMAT_NAMES[found]} (its first bytes are "
                       f"{MAGICS[found]!r}), not {_FORMAT_NAMES[expected]}{fix}")


@dataclass(frozen=True, slots=True)
class TopicInfo:
    """One topic of a log: its message type and number of messages."""

    name: str
    msgtype: str
    count: int
    frame_ids: tuple[str, ...] = ()  # filled by readers that know them cheaply (else empty)


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One decoded message; ``msg`` is a rosbags message object (or a protobuf for .sonar)."""

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


class LogSource(abc.ABC):
    """A raw log opened for reading; use as a context manager."""

    kind: str = ""  # "mcap", "rosbag2", "rosbag1" or "sonar"

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.problems: list[str] = []  # non-fatal issues found so far (skipped messages)

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    @abc.abstractmethod
    def topics(self) -> dict[str, TopicInfo]:
        """``{topic: TopicInfo}`` of the whole log (from its index, no message decoding)."""

    @abc.abstractmethod
    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """Decoded messages of ``topics`` (all when ``None``) in log-time order."""

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def corrupt(self, what: str, exc: BaseException | None = None,
                last: RawMessage | None = None) -> LogReadError:
        """A ``LogReadError`` for a damaged container, naming the file and where it broke."""
        where = ""
        if last is not None:
            where = (f" after {last.topic} at log time {format_stamp(last.log_time_ns)}")
        cause = f": {type(exc).__name__}: {exc}" if exc is not None else ""
        return LogReadError(f"{self.path}: {what}{where}{cause}")

    def skip_message(self, topic: str, log_time_ns: int, exc: BaseException) -> None:
        """Record a message that does not decode (it is left out of ``messages()``)."""
        self.problems.append(
            f"skipped a message on {topic} at log time {format_stamp(log_time_ns)} that does "
            f"not decode ({type(exc).__name__}: {exc})")
