"""ROS 2 MCAP files read with the ``mcap`` package and decoded with rosbags.

Messages are deserialised by a rosbags typestore built from the schemas embedded in the file
(``get_types_from_msg`` / ``get_types_from_idl``): generated code, 1.5-4x faster than
``mcap_ros2``'s dynamic decoder (Odometry 9 vs 34 us, a 10,500-point PointCloud2 13 vs 21 us).
Chunk CRCs are checked, so a damaged chunk is reported instead of decoding into garbage.
Several files (a rosbag2 directory with mcap storage) are merged in log-time order. MCAP files
of the ``ros1`` profile (``ros1msg`` schemas, ``ros1`` messages, names like
``sensor_msgs/PointCloud2``) read too; type names are reported in the ROS 2 form
``sensor_msgs/msg/PointCloud2`` for both.
"""

from __future__ import annotations

import functools
import heapq
import struct
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import CRCValidationError
from rosbags.serde import SerdeError
from rosbags.typesys import (
    Stores,
    TypesysError,
    get_types_from_idl,
    get_types_from_msg,
    get_typestore,
)
from rosbags.typesys.store import Typestore
from zstandard import ZstdError

from ..errors import LogReadError
from .source import MAGICS, LogSource, RawMessage, TopicInfo, check_format

# What the mcap package (mcap 1.2-1.6: reader.py, stream_reader.py, data_stream.py) raises on
# damaged input. Only mcap's code runs where these are caught (opening, reading the summary,
# advancing its message iterator), so none of them can be a bug of ours.
_CONTAINER_ERRORS = (
    McapError,  # bad magic, a record longer than the file, an unexpected record, end of file
    CRCValidationError,  # a chunk whose bytes do not match its CRC
    ZstdError,  # a damaged zstd chunk
    RuntimeError,  # a damaged lz4 chunk: lz4.frame raises a bare RuntimeError
    struct.error,  # a record cut off mid-field (a short read)
    UnicodeDecodeError,  # a damaged string field (topic, schema name, encoding)
    KeyError,  # a message whose channel id, or a channel whose schema id, the summary lacks
    MemoryError,  # a damaged length under the 4 GiB record limit, read into memory
    OSError,  # the file cannot be read, or is shorter than a footer
)
_IDL_SEPARATOR = "=" * 80 + "\n"
_MCAP_MAGIC = MAGICS["mcap"]


class SchemaError(LogReadError):
    """A channel whose messages cannot be decoded: no schema, another encoding, a bad schema."""


class McapSource(LogSource):
    """One or more ROS 2 MCAP files (``profile ros2``, ``cdr`` messages)."""

    kind = "mcap"

    def __init__(self, path: Path, files: list[Path] | None = None) -> None:
        super().__init__(path)
        self.files = files or [self.path]
        self._streams: list[IO[bytes]] = []
        self._readers: list[SeekingReader] = []
        self._deserializers: dict[tuple[int, int], Callable[[bytes], Any]] = {}

    def open(self) -> None:
        try:
            for file in self.files:
                check_format(file, "mcap")
                stream = file.open("rb")
                self._streams.append(stream)
                self._readers.append(SeekingReader(stream, validate_crcs=True))
                self._check_complete(len(self._streams) - 1, stream)
        except _CONTAINER_ERRORS as exc:
            self.close()
            raise self.corrupt("not a readable MCAP file", exc) from None
        except LogReadError:
            self.close()
            raise

    def _check_complete(self, index: int, stream: IO[bytes]) -> None:
        """A recording cut off (a full disk, a killed recorder) lacks the closing magic; say so.

        mcap itself would read the last bytes as a footer and report whatever they decode to
        (typically RecordLengthLimitExceeded).
        """
        stream.seek(0, 2)
        size = stream.tell()
        stream.seek(max(size - len(_MCAP_MAGIC), 0))
        if size < 2 * len(_MCAP_MAGIC) or stream.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            name = self.files[index]
            raise self.corrupt(
                f"truncated MCAP file{'' if name == self.path else f' {name.name}'} ({size} "
                "bytes, it does not end with the MCAP magic: the recording was cut off); "
                f"`mcap recover {name} -o recovered.mcap` salvages its complete chunks")
        stream.seek(0)

    def close(self) -> None:
        for stream in self._streams:
            stream.close()
        self._streams.clear()
        self._readers.clear()

    def topics(self) -> dict[str, TopicInfo]:
        infos: dict[str, TopicInfo] = {}
        for index, reader in enumerate(self._readers):
            summary = self._summary(reader, index)
            try:  # without a statistics record the messages are counted: mcap reads them all
                counts = _channel_counts(summary, reader)
            except _CONTAINER_ERRORS as exc:
                raise self._damaged(index, exc, None) from None
            for channel in summary.channels.values():
                msgtype = normalize_msgtype(_schema_name(summary.schemas.get(channel.schema_id)))
                previous = infos.get(channel.topic)
                count = counts.get(channel.id, 0) + (previous.count if previous else 0)
                infos[channel.topic] = TopicInfo(channel.topic, msgtype, count)
        return infos

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        wanted = None if topics is None else list(topics)
        streams = [self._file_messages(i, r, wanted) for i, r in enumerate(self._readers)]
        if len(streams) == 1:
            yield from streams[0]
        else:
            yield from heapq.merge(*streams, key=lambda m: m.log_time_ns)

    def _file_messages(self, index: int, reader: SeekingReader,
                       wanted: list[str] | None) -> Iterator[RawMessage]:
        """Decoded messages of one file; container damage becomes a ``LogReadError``."""
        self._summary(reader, index)  # fails early (with the file name) when the index is bad
        last: RawMessage | None = None
        records = reader.iter_messages(topics=wanted, log_time_order=True)
        while True:
            try:
                schema, channel, message = next(records)
            except StopIteration:
                return
            except _CONTAINER_ERRORS as exc:
                raise self._damaged(index, exc, last) from None
            decoded = self._decode(index, schema, channel, message)
            if decoded is not None:
                last = decoded
                yield decoded

    def _decode(self, index: int, schema: Schema | None, channel: Channel,
                message: Message) -> RawMessage | None:
        msgtype = normalize_msgtype(_schema_name(schema))
        try:
            deserialize = self._deserializer(index, schema, channel.message_encoding)
            msg = deserialize(message.data)
        # One message's bytes or its channel's schema: that costs the message only. rosbags
        # (>= 0.11.6) raises SerdeError for any bytes that do not decode, SchemaError is ours.
        except (SerdeError, SchemaError) as exc:
            self.skip_message(channel.topic, message.log_time, exc)
            return None
        return RawMessage(channel.topic, msgtype, message.log_time, msg)

    def _deserializer(self, index: int, schema: Schema | None,
                      encoding: str) -> Callable[[bytes], Any]:
        """Deserialiser of ``schema``'s type, from a typestore of the file's schemas."""
        key = (index, schema.id if schema else 0)
        deserialize = self._deserializers.get(key)
        if deserialize is None:
            if schema is None or not schema.name:
                raise SchemaError("channel without a schema; cannot decode ROS messages")
            if encoding not in ("cdr", "ros1"):
                raise SchemaError(f"message encoding {encoding!r}; expected cdr or ros1")
            store = _schema_typestore(schema.name, schema.encoding, schema.data)
            name = normalize_msgtype(schema.name)
            method = store.deserialize_cdr if encoding == "cdr" else store.deserialize_ros1
            deserialize = self._deserializers[key] = lambda data: method(data, name)
        return deserialize

    def _summary(self, reader: SeekingReader, index: int) -> Any:
        try:
            summary = reader.get_summary()
        except _CONTAINER_ERRORS as exc:
            raise self._damaged(index, exc, None, "cannot read the MCAP summary") from None
        if summary is None:
            raise self.corrupt(f"{self.files[index].name} has no summary section (truncated "
                               "recording?); `mcap recover` can rebuild it")
        return summary

    def _damaged(self, index: int, exc: BaseException, last: RawMessage | None,
                 what: str = "damaged MCAP data") -> Exception:
        name = self.files[index]
        detail = what if name == self.path else f"{what} in {name.name}"
        return self.corrupt(detail, exc, last)


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/PointCloud2`` (ROS 1) -> ``sensor_msgs/msg/PointCloud2``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _schema_name(schema: Schema | None) -> str:
    return schema.name if schema is not None else ""


@functools.lru_cache(maxsize=256)
def _schema_typestore(name: str, encoding: str, data: bytes) -> Typestore:
    """A typestore holding type ``name`` and its dependencies, from the embedded schema text.

    Cached per schema: registering compiles code (~10 ms a type), and the scenes of a session
    carry the same schemas.
    """
    try:
        text = data.decode()
    except UnicodeDecodeError as exc:
        raise SchemaError(f"schema {name!r} is not UTF-8 text: {exc}") from None
    try:
        if encoding == "ros2idl":
            types: dict = {}
            for part in text.split(_IDL_SEPARATOR):
                if part.startswith("IDL: "):
                    part = part.split("\n", 1)[1]
                types.update(get_types_from_idl(part) if part.strip() else {})
        else:
            types = get_types_from_msg(text, normalize_msgtype(name))
    except TypesysError as exc:
        raise SchemaError(f"schema {name!r} does not parse: {exc}") from None
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    try:  # builds the decoder now: a type the schema names but does not define is a KeyError
        store.get_msgdef(normalize_msgtype(name))
    except KeyError as exc:
        raise SchemaError(f"schema {name!r} does not define type {exc}") from None
    return store


def _channel_counts(summary: Any, reader: SeekingReader) -> dict[int, int]:
    """Messages per channel id, from the statistics record (or counted when there is none)."""
    if summary.statistics is not None:
        return dict(summary.statistics.channel_message_counts)
    counts: dict[int, int] = {}
    for _, channel, _ in reader.iter_messages(log_time_order=False):
        counts[channel.id] = counts.get(channel.id, 0) + 1
    return counts
