"""What every log reader yields: topics and decoded messages in log-time order.

A ``LogSource`` hides the container (MCAP, rosbag2, ROS 1 bag, native .sonar), like rosbags'
``AnyReader``. Corrupt containers raise ``LogReadError`` naming the file (and the topic and
time of the last good message); a single message that does not decode is skipped and
counted per topic and cause instead, so one bad message never loses a whole log.

No message is lost silently: every source counts, per topic, the messages it decoded and
handed on (``read_counts``) beside the container's own count (``TopicInfo.count``: the
rosbag2 metadata, the MCAP statistics, the ROS 1 index), and ``shortfalls`` names every topic
where the two differ, with why. ``ReaderOptions`` bound what one hostile message may cost.
"""

from __future__ import annotations

import abc
import functools
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import click
from rosbags.serde import SerdeError
from zstandard import ZstdError

from ..errors import LogReadError, format_stamp
from .definitions import DefinitionError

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


MIB = 1 << 20
OVER_MESSAGE_LIMIT = "skipped: larger than the reader's message limit"
# The serialisations our decoders read: CDR (rosbag2, MCAP ``cdr``) and ROS 1 (``ros1``).
SUPPORTED_ENCODINGS = ("cdr", "ros1")


@dataclass(frozen=True, slots=True)
class ReaderOptions:
    """Settings of the reader: what one message may cost it, and where to find definitions.

    The limits keep a hostile log from taking gigabytes; the defaults are far above any real
    sensor message (a 16,384-point sonar scan is 0.3 MiB, a 4K raw image 24 MiB).
    ``msg_paths`` are directories laid out as ``<package>/msg/*.msg`` and ``<package>/srv/*.srv``
    (a ROS install's ``share/``), for the custom types of bags recorded before Iron, which do
    not carry their definitions. These are settings of the reader, not of the targets: they
    are not part of the pipeline definition or its digest, so changing them never rebuilds a
    store.
    """

    max_message_bytes: int = 256 * MIB  # one message's serialised size
    max_chunk_bytes: int = 512 * MIB  # an MCAP chunk's decompressed size
    max_cloud_points: int = 8_000_000  # width x height of one PointCloud2
    msg_paths: tuple[Path, ...] = ()

    def __post_init__(self) -> None:
        for name in ("max_message_bytes", "max_chunk_bytes", "max_cloud_points"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ReaderOptions.{name} must be > 0, got {getattr(self, name)}")
        object.__setattr__(self, "msg_paths", tuple(Path(p) for p in self.msg_paths))


DEFAULT_OPTIONS = ReaderOptions()


def reader_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """The reader's settings as options of a click command, handed to it as ``reader``."""

    @click.option("--msg-path", "msg_paths", multiple=True,
                  type=click.Path(exists=True, file_okay=False, path_type=Path),
                  help="A directory of <package>/msg/*.msg and <package>/srv/*.srv files (a ROS "
                       "install's share/), for custom types of bags that do not carry their "
                       "definitions (rosbag2 before Iron). Repeatable.")
    @click.option("--max-message-mib", type=click.IntRange(min=1),
                  default=DEFAULT_OPTIONS.max_message_bytes // MIB, show_default=True,
                  help="Larger messages are skipped, counted per topic (never read into memory).")
    @click.option("--max-chunk-mib", type=click.IntRange(min=1),
                  default=DEFAULT_OPTIONS.max_chunk_bytes // MIB, show_default=True,
                  help="MCAP chunks decompressing past this are skipped, their messages counted.")
    @click.option("--max-cloud-points", type=click.IntRange(min=1),
                  default=DEFAULT_OPTIONS.max_cloud_points, show_default=True,
                  help="PointCloud2 messages of more points (width x height) are skipped.")
    @functools.wraps(command)
    def wrapped(*args: Any, msg_paths: tuple[Path, ...], max_message_mib: int, max_chunk_mib: int,
                max_cloud_points: int, **kwargs: Any) -> Any:
        reader = ReaderOptions(max_message_bytes=max_message_mib * MIB,
                               max_chunk_bytes=max_chunk_mib * MIB,
                               max_cloud_points=max_cloud_points, msg_paths=msg_paths)
        return command(*args, reader=reader, **kwargs)

    return wrapped


def container_records(records: Iterator[Any], errors: tuple[type[BaseException], ...],
                      damaged: Callable[[BaseException], LogReadError]) -> Iterator[Any]:
    """The records of a container library's iterator; an error of ``errors`` raised while the
    library reads becomes ``damaged(exc)`` (a ``LogReadError`` naming the file and the last
    message read), and decoding errors of the caller stay the caller's."""
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except errors as exc:
            raise damaged(exc) from None
        yield record


@dataclass(frozen=True, slots=True)
class TopicInfo:
    """One topic of a log: its message type and the container's count of its messages."""

    name: str
    msgtype: str
    count: int
    frame_ids: tuple[str, ...] = ()  # filled by readers that know them cheaply (else empty)
    encoding: str = "cdr"  # serialisation: "cdr", "ros1", or what the container says
    count_source: str = "index"  # where ``count`` comes from, for messages that name it


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One decoded message; ``msg`` is a rosbags message object (or a protobuf for .sonar)."""

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


@dataclass
class _Skipped:
    """Messages of one topic left out for one cause: counted, the first one described."""

    count: int = 0
    first_log_time_ns: int = 0
    detail: str = ""


@dataclass
class ReadAccount:
    """Per topic: messages decoded and handed on, and messages left out, by cause."""

    read: Counter[str] = field(default_factory=Counter)
    skipped: dict[tuple[str, str], _Skipped] = field(default_factory=dict)  # (topic, cause)
    # log times of messages without a usable definition: inspect still times those topics
    undecoded_log_times: dict[str, list[int]] = field(default_factory=dict)

    def skip(self, topic: str, cause: str, log_time_ns: int, detail: str = "", *,
             count: int = 1) -> None:
        entry = self.skipped.setdefault((topic, cause), _Skipped(0, log_time_ns, detail))
        entry.count += count

    def lines(self) -> list[str]:
        """One line per topic and cause, e.g. "4 messages on /a not decoded (no definition)"."""
        out = []
        for (topic, cause), e in sorted(self.skipped.items()):
            detail = f": {e.detail}" if e.detail else ""
            first = f"first at log time {format_stamp(e.first_log_time_ns)}"
            out.append(f"{e.count} message(s) on {topic} {cause} ({first}){detail}")
        return out

    def causes(self, topic: str) -> list[str]:
        return [f"{e.count} {cause}" for (t, cause), e in sorted(self.skipped.items()) if t == topic]


class LogSource(abc.ABC):
    """A raw log opened for reading; use as a context manager."""

    kind: str = ""  # "mcap", "rosbag2", "rosbag1" or "sonar"

    def __init__(self, path: Path, options: ReaderOptions = DEFAULT_OPTIONS) -> None:
        self.path = Path(path)
        self.options = options
        self.account = ReadAccount()
        self._problems: list[str] = []  # container-level notes (one line each)

    @property
    def problems(self) -> list[str]:
        """Non-fatal issues found so far: container notes, then skipped messages per topic."""
        return [*self._problems, *self.account.lines()]

    @property
    def read_counts(self) -> Counter[str]:
        """Messages per topic decoded and handed on by ``messages()`` so far."""
        return self.account.read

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
        """Count a message whose bytes do not decode; the first of a topic is described."""
        self.account.skip(topic, "skipped: they do not decode", log_time_ns,
                          f"{type(exc).__name__}: {exc}")

    def records_into(self, inner: LogSource) -> None:
        """Make ``inner`` (a reader this one delegates to) count and note into this one."""
        inner.account, inner._problems = self.account, self._problems

    def decode(self, topic: str, msgtype: str, log_time_ns: int,
               deserialize: Callable[[bytes], Any] | DefinitionError, data: bytes | None, *,
               size: int | None = None,
               decompress: Callable[[bytes], bytes] | None = None) -> RawMessage | None:
        """One message's bytes -> a ``RawMessage``, or None with the reason counted: no usable
        definition, over ``max_message_bytes`` (``data`` None: a reader that did not fetch it;
        ``size`` then says how large it is), bytes that do not decompress or decode."""
        if isinstance(deserialize, DefinitionError):
            self.account.skip(topic, deserialize.cause, log_time_ns, str(deserialize))
            self.account.undecoded_log_times.setdefault(topic, []).append(log_time_ns)
            return None
        size = len(data) if data is not None else size or 0
        if data is None or size > self.options.max_message_bytes:
            self.account.skip(topic, OVER_MESSAGE_LIMIT, log_time_ns,
                              f"{size / MIB:.0f} MiB, over max_message_bytes = "
                              f"{self.options.max_message_bytes / MIB:.0f} MiB")
            return None
        try:
            msg = deserialize(decompress(data) if decompress is not None else data)
        # One message's bytes: that costs the message only. rosbags (>= 0.11.6) raises
        # SerdeError for any bytes that do not decode, zstandard ZstdError for a bad frame.
        except (SerdeError, ZstdError) as exc:
            self.skip_message(topic, log_time_ns, exc)
            return None
        note = getattr(deserialize, "note", "")  # it fell back to the standard definition
        if note and note not in self._problems:
            self._problems.append(note)
        return RawMessage(topic, msgtype, log_time_ns, msg)

    def handed(self, message: RawMessage) -> RawMessage:
        """Count ``message`` as read (decoded and handed on); returns it."""
        self.account.read[message.topic] += 1
        return message

    def check_encodings(self, topics: dict[str, TopicInfo], wanted: Iterable[str]) -> None:
        """The one refusal rule: a topic to read whose serialisation is not CDR or ROS 1."""
        for name in sorted(wanted):
            info = topics.get(name)
            if info is not None and info.encoding not in SUPPORTED_ENCODINGS:
                raise LogReadError(
                    f"{self.path}: topic {name} is serialised as {info.encoding!r}; this reader "
                    f"decodes {' or '.join(SUPPORTED_ENCODINGS)} only (re-record with the default "
                    "rmw serialisation, or convert the bag with `ros2 bag convert`)")


@dataclass(frozen=True, slots=True)
class Shortfall:
    """A topic whose messages read differ from the container's count."""

    topic: str
    read: int
    expected: int
    count_source: str
    causes: tuple[str, ...]

    def line(self) -> str:
        why = f": {'; '.join(self.causes)}" if self.causes else ""
        return (f"topic {self.topic}: read {self.read} of {self.expected} messages "
                f"(count in {self.count_source}: {self.expected}){why}")


def shortfalls(source: LogSource, topics: dict[str, TopicInfo],
               wanted: Iterable[str]) -> list[Shortfall]:
    """Every topic of ``wanted`` whose decoded messages differ from the container's count."""
    out = []
    for name in sorted(wanted):
        info = topics.get(name)
        read = source.read_counts.get(name, 0)
        if info is not None and read != info.count:
            out.append(Shortfall(name, read, info.count, info.count_source,
                                 tuple(source.account.causes(name))))
    return out
