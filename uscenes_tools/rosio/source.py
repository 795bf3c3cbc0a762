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
