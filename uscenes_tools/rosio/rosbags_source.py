"""rosbag2 directories (sqlite3 storage) and ROS 1 bags, read with rosbags' ``AnyReader``.

A rosbag2 directory without embedded message definitions (recorders before Iron) is decoded
with the ROS 2 Humble typestore; ROS 1 bags always carry their definitions.
"""

from __future__ import annotations

import sqlite3
import struct
import zlib
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Bag1ReaderError
from rosbags.rosbag2 import ReaderError as Bag2ReaderError
from rosbags.typesys import TypesysError

from ._ros import typestore
from .source import LogSource, RawMessage, TopicInfo

# What rosbags and its storage libraries (apsw, lz4, bz2, zstd) raise on damaged input.
_CONTAINER_ERRORS = (AnyReaderError, Bag1ReaderError, Bag2ReaderError, TypesysError,
                     sqlite3.Error, struct.error, zlib.error, OSError, EOFError, ValueError,
                     KeyError, IndexError, RuntimeError)
try:  # apsw is what rosbags' sqlite3 storage reads with
    import apsw

    _CONTAINER_ERRORS = (*_CONTAINER_ERRORS, apsw.Error)
except ImportError:  # pragma: no cover - a rosbags dependency
    pass


class RosbagsSource(LogSource):
    """A rosbag2 directory (``kind == "rosbag2"``) or a ROS 1 ``.bag`` (``"rosbag1"``)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.kind = "rosbag1" if self.path.suffix == ".bag" else "rosbag2"
        self._reader: AnyReader | None = None

    def open(self) -> None:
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
        except Exception as exc:  # any failure of one message's bytes: skip that message only
            self.skip_message(connection.topic, log_time, exc)
            return None
        return RawMessage(connection.topic, connection.msgtype, log_time, msg)

    def _require_open(self) -> AnyReader:
        if self._reader is None:
            raise self.corrupt("log is not open (use open_log(...) as a context manager)")
        return self._reader
