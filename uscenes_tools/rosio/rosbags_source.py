"""rosbag2 directories (sqlite3 storage) and ROS 1 bags, read with rosbags' ``AnyReader``.

A rosbag2 directory without embedded message definitions (recorders before Iron) is decoded
with the ROS 2 Humble typestore; ROS 1 bags always carry their definitions.
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

import apsw
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Bag1ReaderError
from rosbags.rosbag2 import ReaderError as Bag2ReaderError
from rosbags.typesys import TypesysError

from ._ros import typestore
from .source import LogSource, RawMessage, TopicInfo, check_format

if sys.version_info >= (3, 14):
    from compression.zstd import ZstdError
else:
    from backports.zstd import ZstdError

# What rosbags (0.11: highlevel/anyreader.py, rosbag1/reader.py, rosbag2/reader.py and
# storage_sqlite3.py) and the libraries it reads with raise on damaged input. Only rosbags' code
# runs where these are caught (opening the log, advancing its message iterator), so none of them
# can be a bug of ours.
_CONTAINER_ERRORS = (
    AnyReaderError, Bag1ReaderError, Bag2ReaderError,  # what rosbags itself found wrong
    TypesysError,  # a message definition in the log that does not parse
    apsw.Error,  # a damaged sqlite3 database (rosbags reads .db3 with apsw)
    ZstdError,  # a damaged zstd-compressed rosbag2 file or message
    RuntimeError,  # a damaged lz4 chunk of a ROS 1 bag: lz4.frame raises a bare RuntimeError
    ValueError,  # a cut-off bz2 chunk of a ROS 1 bag (bz2 raises a bare ValueError); bad UTF-8
    OSError,  # the file cannot be read; a damaged bz2 chunk ("Invalid data stream")
    struct.error,  # a record cut off mid-field
    KeyError,  # a ROS 1 message record naming a connection id the bag does not have
    AssertionError,  # rosbag1's reader asserts that an index entry's time matches its record's
)


class RosbagsSource(LogSource):
    """A rosbag2 directory (``kind == "rosbag2"``) or a ROS 1 ``.bag`` (``"rosbag1"``)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.kind = "rosbag1" if self.path.suffix == ".bag" else "rosbag2"
        self._reader: AnyReader | None = None

    def open(self) -> None:
        if self.kind == "rosbag1":
            check_format(self.path, "rosbag1")  # an MCAP file named .bag says so
        try:
            reader = AnyReader([self.path], default_typestore=typestore(2))
            reader.open()
        except _CONTAINER_ERRORS as exc:
            raise self.corrupt(f"not a readable {self.kind} log", exc) from None
        self._reader = reader

    def close(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def topics(self) -> dict[str, TopicInfo]:
        reader = self._require_open()
        return {name: TopicInfo(name, info.msgtype or "", info.msgcount)
                for name, info in reader.topics.items()}

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        reader = self._require_open()
        wanted = None if topics is None else set(topics)
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        last: RawMessage | None = None
        records = reader.messages(connections=connections)
        while True:
            try:
                connection, log_time, raw = next(records)
            except StopIteration:
                return
            except _CONTAINER_ERRORS as exc:
                raise self.corrupt(f"damaged {self.kind} data", exc, last) from None
            message = self._decode(reader, connection, log_time, raw)
            if message is not None:
                last = message
                yield message

    def _decode(self, reader: AnyReader, connection: Any, log_time: int,
                raw: bytes) -> RawMessage | None:
        try:
            msg = reader.deserialize(raw, connection.msgtype)
        # One message's bytes: that costs the message only. rosbags (>= 0.11.6) turns every
        # failure to decode bytes into a SerdeError, re-raised by AnyReader as AnyReaderError.
        except AnyReaderError as exc:
            self.skip_message(connection.topic, log_time, exc)
            return None
        return RawMessage(connection.topic, connection.msgtype, log_time, msg)

    def _require_open(self) -> AnyReader:
        if self._reader is None:
            raise self.corrupt("log is not open (use open_log(...) as a context manager)")
        return self._reader
