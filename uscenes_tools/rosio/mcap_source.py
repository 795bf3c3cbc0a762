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
import zlib
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import CRCValidationError
from rosbags.typesys import (
    Stores,
    TypesysError,
    get_types_from_idl,
    get_types_from_msg,
    get_typestore,
)
from rosbags.typesys.store import Typestore
from zstandard import ZstdError

from .source import LogSource, RawMessage, TopicInfo

# What the mcap package raises on damaged input, besides its own McapError (a damaged zstd
# chunk: ZstdError).
_CONTAINER_ERRORS = (McapError, CRCValidationError, ZstdError, struct.error, zlib.error, EOFError,
                     OSError, ValueError, KeyError, IndexError, MemoryError)
_IDL_SEPARATOR = "=" * 80 + "\n"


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
                stream = file.open("rb")
                self._streams.append(stream)
                self._readers.append(SeekingReader(stream, validate_crcs=True))
        except _CONTAINER_ERRORS as exc:
            self.close()
            raise self.corrupt("not a readable MCAP file", exc) from None

    def close(self) -> None:
        for stream in self._streams:
            stream.close()
        self._streams.clear()
        self._readers.clear()

    def topics(self) -> dict[str, TopicInfo]:
        infos: dict[str, TopicInfo] = {}
        for index, reader in enumerate(self._readers):
            summary = self._summary(reader, index)
            counts = _channel_counts(summary, reader)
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
        except Exception as exc:  # any failure of one message's bytes: skip that message only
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
                raise LookupError("channel without a schema; cannot decode ROS messages")
            if encoding not in ("cdr", "ros1"):
                raise LookupError(f"message encoding {encoding!r}; expected cdr or ros1")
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
    text = data.decode()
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
        raise LookupError(f"schema {name!r} does not parse: {exc}") from exc
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


def _channel_counts(summary: Any, reader: SeekingReader) -> dict[int, int]:
    """Messages per channel id, from the statistics record (or counted when there is none)."""
    if summary.statistics is not None:
        return dict(summary.statistics.channel_message_counts)
    counts: dict[int, int] = {}
    for _, channel, _ in reader.iter_messages(log_time_order=False):
        counts[channel.id] = counts.get(channel.id, 0) + 1
    return counts
