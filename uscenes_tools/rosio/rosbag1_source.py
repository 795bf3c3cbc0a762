"""ROS 1 bags, read with rosbags' bag reader and decoded with each connection's own definition.

A ROS 1 bag carries every type's definition in its connection headers. rosbags' ``AnyReader``
registers them in one store and refuses the bag when a definition's MD5 differs from the one
it computes (it does for definitions with string constants, such as
``test_roscpp_serialization/Constants`` recorded by ``rostopic``); here each connection gets a
decoder from its own text (``definitions.decoder``), and a definition that does not parse
costs that topic's messages, counted, never the bag. rosbag2 directories: ``rosbag2_source``.
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import Any

from rosbags.rosbag1 import Reader as Bag1Reader
from rosbags.rosbag1 import ReaderError as Bag1ReaderError

from .definitions import Definition, DefinitionError, decoder_or_reason
from .source import (
    DEFAULT_OPTIONS,
    LogSource,
    RawMessage,
    ReaderOptions,
    TopicInfo,
    check_format,
    container_records,
)

if sys.version_info >= (3, 14):
    from compression.zstd import ZstdError
else:
    from backports.zstd import ZstdError

# What rosbags (0.11: rosbag1/reader.py) and the libraries it reads with raise on damaged
# input. Only rosbags' code runs where these are caught (opening the log, advancing its message
# iterator), so none of them can be a bug of ours.
_CONTAINER_ERRORS = (
    Bag1ReaderError,  # what rosbags itself found wrong
    ZstdError,  # a damaged zstd-compressed chunk
    RuntimeError,  # a damaged lz4 chunk of a ROS 1 bag: lz4.frame raises a bare RuntimeError
    ValueError,  # a cut-off bz2 chunk of a ROS 1 bag (bz2 raises a bare ValueError); bad UTF-8
    OSError,  # the file cannot be read; a damaged bz2 chunk ("Invalid data stream")
    struct.error,  # a record cut off mid-field
    KeyError,  # a ROS 1 message record naming a connection id the bag does not have
    AssertionError,  # rosbag1's reader asserts that an index entry's time matches its record's
)


class Rosbag1Source(LogSource):
    """A ROS 1 ``.bag`` (``kind == "rosbag1"``)."""

    kind = "rosbag1"

    def __init__(self, path: Path, options: ReaderOptions = DEFAULT_OPTIONS) -> None:
        super().__init__(path, options)
        self._reader: Bag1Reader | None = None
        self._decoders: dict[int, Callable[[bytes], Any] | DefinitionError] = {}

    def open(self) -> None:
        check_format(self.path, "rosbag1")  # an MCAP file named .bag says so
        try:
            reader = Bag1Reader(self.path)
            reader.open()
        except _CONTAINER_ERRORS as exc:
            raise self.corrupt("not a readable rosbag1 log", exc) from None
        self._reader = reader

    def close(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def topics(self) -> dict[str, TopicInfo]:
        reader = self._require_open()
        return {name: TopicInfo(name, info.msgtype or "", info.msgcount, encoding="ros1",
                                count_source="the bag index")
                for name, info in reader.topics.items()}

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        reader = self._require_open()
        wanted = None if topics is None else set(topics)
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        last: RawMessage | None = None
        records = container_records(reader.messages(connections=connections), _CONTAINER_ERRORS,
                                    lambda exc: self.corrupt(f"damaged {self.kind} data", exc, last))
        for connection, log_time, raw in records:
            message = self._decode(connection, log_time, raw)
            if message is not None:
                last = message
                yield self.handed(message)

    def _decode(self, connection: Any, log_time: int, raw: bytes) -> RawMessage | None:
        return self.decode(connection.topic, connection.msgtype, log_time,
                           self._decoder(connection), raw)

    def _decoder(self, connection: Any) -> Callable[[bytes], Any] | DefinitionError:
        deserialize = self._decoders.get(connection.id)
        if deserialize is None:
            text = getattr(connection.msgdef, "data", "") or ""
            deserialize = self._decoders[connection.id] = decoder_or_reason(
                connection.msgtype, "ros1", Definition(connection.msgtype, "ros1msg", text),
                self.options.msg_paths)
        return deserialize

    def _require_open(self) -> Bag1Reader:
        if self._reader is None:
            raise self.corrupt("log is not open (use open_log(...) as a context manager)")
        return self._reader
