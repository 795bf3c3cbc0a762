"""rosbag2 directories of every distribution: sqlite3 or mcap storage, split, compressed.

Why not rosbags' ``Reader`` for the directory: it matches each storage connection to a
metadata.yaml connection on topic, type, digest *and* the parsed QoS profile, and bags that
rosbag2 itself wrote disagree on QoS (the ``topics`` table writes infinite durations as the
2147483647 s / 4294967295 ns sentinel, metadata.yaml as 0). No connection matches, and every
message is skipped without a word. QoS describes a connection; it does not identify one. So
this module reads the storage itself and matches topics by name and type:

- metadata.yaml of versions 1-9 (``Rosbag2Metadata``), or none at all (a lost file, an older
  recorder): then the storage files of the directory are read and counted themselves;
- sqlite3 storage read with the standard ``sqlite3`` module (``Sqlite3Source``): the columns
  every distribution has (Eloquent's ``topics`` table has no ``offered_qos_profiles``), the
  ``message_definitions`` table where there is one (Iron and later), the Humble store else;
- mcap storage read by ``McapSource``;
- zstd compression: ``file`` mode files inflated, streamed, into a temporary directory;
  ``message`` mode messages inflated one by one, never past ``max_message_bytes``.
"""

from __future__ import annotations

import heapq
import io
import re
import sqlite3
import tempfile
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zstandard

from ..errors import LogReadError
from .definitions import Definition, DefinitionError, decoder_or_reason
from .mcap_source import McapSource
from .source import DEFAULT_OPTIONS, MIB, LogSource, RawMessage, ReaderOptions, TopicInfo

STORAGE_SUFFIXES = {".db3": "sqlite3", ".mcap": "mcap"}
COMPRESSED_SUFFIX = ".zstd"


@dataclass(frozen=True)
class TopicEntry:
    name: str
    msgtype: str
    serialization: str
    count: int


@dataclass(frozen=True)
class Rosbag2Metadata:
    """What metadata.yaml says (versions 1-9), or what the storage files say without it."""

    version: int | None  # None: no metadata.yaml
    storage: str  # "sqlite3" or "mcap"
    files: tuple[Path, ...]
    topics: tuple[TopicEntry, ...]
    compression_format: str = ""  # "" or "zstd"
    compression_mode: str = ""  # "", "FILE" or "MESSAGE"

    @property
    def counts(self) -> dict[str, int] | None:
        return None if self.version is None else {t.name: t.count for t in self.topics}


def read_metadata(directory: Path) -> Rosbag2Metadata:
    """The bag's metadata.yaml, or the layout of its storage files when it has none."""
    path = directory / "metadata.yaml"
    if not path.is_file():
        return _metadata_from_files(directory)
    from ruamel.yaml import YAML, YAMLError  # here: only rosbag2 directories need it

    try:
        info = YAML(typ="safe").load(path.read_text())["rosbag2_bagfile_information"]
        version = int(info["version"])
        storage = str(info["storage_identifier"])
        # versions 1-3 write paths relative to the directory's parent: keep the file name only
        files = tuple(directory / Path(str(name)).name for name in info["relative_file_paths"])
        topics = tuple(_topic_entry(t) for t in info.get("topics_with_message_count") or ())
        compression = (str(info.get("compression_format") or ""),  # since version 3
                       str(info.get("compression_mode") or "").upper())
    except (YAMLError, KeyError, TypeError, ValueError, OSError, UnicodeDecodeError) as exc:
        raise LogReadError(f"{path}: not a rosbag2 metadata file ({type(exc).__name__}: "
                           f"{exc})") from None
    return Rosbag2Metadata(version, storage, files, topics, *compression)


def _topic_entry(entry: dict[str, Any]) -> TopicEntry:
    meta = entry["topic_metadata"]
    return TopicEntry(str(meta["name"]), str(meta["type"]),
                      str(meta.get("serialization_format") or "cdr"), int(entry["message_count"]))


def storage_files(directory: Path) -> list[Path]:
    """A directory's storage files (``*.db3``, ``*.mcap``, each maybe ``.zstd``), in split order."""
    def split_key(path: Path) -> tuple[str, int, str]:
        stem = path.name.split(".")[0]
        match = re.fullmatch(r"(.*?)_?(\d+)", stem)
        return (match.group(1), int(match.group(2)), path.name) if match else (stem, -1, path.name)

    found = [p for p in directory.iterdir() if p.is_file() and not p.name.startswith(".")
             and _storage_of(p) is not None]
    return sorted(found, key=split_key)


def _storage_of(path: Path) -> str | None:
    name = path.name.removesuffix(COMPRESSED_SUFFIX)
    return STORAGE_SUFFIXES.get(Path(name).suffix)


def _metadata_from_files(directory: Path) -> Rosbag2Metadata:
    files = storage_files(directory)
    storages = {_storage_of(f) for f in files}
    if not files or len(storages) > 1:
        what = "no" if not files else "mixed (.db3 and .mcap)"
        raise LogReadError(f"{directory}: a directory without metadata.yaml and with {what} "
                           "storage files is not a rosbag2 log (expected metadata.yaml, or "
                           "*.db3 or *.mcap files of one bag)")
    compressed = all(f.name.endswith(COMPRESSED_SUFFIX) for f in files)
    return Rosbag2Metadata(None, storages.pop() or "", tuple(files), (),
                           "zstd" if compressed else "", "FILE" if compressed else "")


# ---------------------------------------------------------------------------------------------
class Rosbag2Source(LogSource):
    """A rosbag2 directory (``kind``: "rosbag2" for sqlite3 storage, "mcap" for mcap)."""

    def __init__(self, directory: Path, options: ReaderOptions = DEFAULT_OPTIONS) -> None:
        super().__init__(directory, options)
        self.metadata = read_metadata(self.path)
        if self.metadata.storage not in ("sqlite3", "mcap"):
            raise LogReadError(f"{self.path}: rosbag2 storage {self.metadata.storage!r}; "
                               "expected sqlite3 or mcap")
        if self.metadata.compression_format not in ("", "zstd"):
            raise LogReadError(f"{self.path}: rosbag2 compression "
                               f"{self.metadata.compression_format!r}; expected zstd or none")
        self.kind = "rosbag2" if self.metadata.storage == "sqlite3" else "mcap"
        self._inner: LogSource | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None

    def open(self) -> None:
        try:
            self._open()
        except BaseException:  # the caller's ``with`` never reaches __exit__: clean up here
            self.close()
            raise

    def _open(self) -> None:
        files = list(self.metadata.files)
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise LogReadError(f"{self.path}: storage file(s) {', '.join(missing)} named by "
                               "metadata.yaml are missing")
        if self.metadata.compression_mode == "FILE":
            files = self._inflate(files)
        decompress = (self._inflate_message if self.metadata.compression_mode == "MESSAGE"
                      else None)
        counts, source = self.metadata.counts, "metadata.yaml"
        inner: LogSource
        if self.metadata.storage == "mcap":
            inner = McapSource(self.path, files, options=self.options, decompress=decompress,
                               counts=counts, count_source=source)
        else:
            inner = Sqlite3Source(self.path, files, options=self.options, decompress=decompress,
                                  metadata=self.metadata)
        self.records_into(inner)
        inner.open()
        self._inner = inner

    def close(self) -> None:
        inner, self._inner = self._inner, None
        if inner is not None:
            inner.close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def topics(self) -> dict[str, TopicInfo]:
        return self._require_open().topics()

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        return self._require_open().messages(topics)

    def _require_open(self) -> LogSource:
        if self._inner is None:
            raise self.corrupt("log is not open (use open_log(...) as a context manager)")
        return self._inner

    def _inflate(self, files: list[Path]) -> list[Path]:
        """Each ``*.zstd`` file decompressed, streamed, into a temporary directory."""
        self._tmp = tempfile.TemporaryDirectory(prefix="uscenes-rosbag2-")
        out = []
        for file in files:
            target = Path(self._tmp.name) / file.name.removesuffix(COMPRESSED_SUFFIX)
            try:
                with file.open("rb") as src, target.open("wb") as dst:
                    zstandard.ZstdDecompressor().copy_stream(src, dst)
            except (zstandard.ZstdError, OSError) as exc:
                raise LogReadError(f"{file}: not a readable zstd-compressed rosbag2 file "
                                   f"({type(exc).__name__}: {exc})") from None
            out.append(target)
        return out

    def _inflate_message(self, data: bytes) -> bytes:
        return inflate_bounded(data, self.options.max_message_bytes)


def inflate_bounded(data: bytes, limit: int) -> bytes:
    """A zstd frame decompressed, raising ``ZstdError`` past ``limit`` bytes (never inflated)."""
    with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) as reader:
        out = reader.read(limit + 1)
    if len(out) > limit:
        raise zstandard.ZstdError(f"the message decompresses past max_message_bytes = "
                                  f"{limit / MIB:.0f} MiB")
    return out


# ---------------------------------------------------------------------------------------------
class Sqlite3Source(LogSource):
    """The ``.db3`` files of one rosbag2 bag, read with the standard ``sqlite3`` module."""

    kind = "rosbag2"

    def __init__(self, path: Path, files: list[Path], *, options: ReaderOptions,
                 decompress: Callable[[bytes], bytes] | None, metadata: Rosbag2Metadata) -> None:
        super().__init__(path, options)
        self.files = files
        self.metadata = metadata
        self._decompress = decompress
        self._dbs: list[sqlite3.Connection] = []
        self._topics: dict[str, TopicInfo] = {}
        self._definitions: dict[str, Definition] = {}
        self._decoders: dict[str, Callable[[bytes], Any] | DefinitionError] = {}

    def open(self) -> None:
        try:
            for file in self.files:
                db = sqlite3.connect(f"{file.resolve().as_uri()}?mode=ro", uri=True)
                self._dbs.append(db)
                self._read_topics(db)
                self._read_definitions(db)
        except sqlite3.Error as exc:
            self.close()
            raise self.corrupt("not a readable rosbag2 sqlite3 database", exc) from None
        counts = self.metadata.counts
        if counts is not None:  # the container's count is metadata.yaml's, where there is one
            formats = {t.name: t.serialization for t in self.metadata.topics}
            self._topics = {n: TopicInfo(n, i.msgtype, counts.get(n, 0),
                                         encoding=formats.get(n, i.encoding),
                                         count_source="metadata.yaml")
                            for n, i in self._topics.items()}

    def close(self) -> None:
        for db in self._dbs:
            db.close()
        self._dbs.clear()

    def _read_topics(self, db: sqlite3.Connection) -> None:
        """Topics by name (QoS ignored: columns every distribution's ``topics`` table has),
        with their messages counted only where no metadata.yaml gives the count."""
        count = ("(SELECT COUNT(*) FROM messages WHERE messages.topic_id = topics.id)"
                 if self.metadata.counts is None else "0")
        rows = db.execute("SELECT topics.name, topics.type, topics.serialization_format, "
                          f"{count} FROM topics").fetchall()
        for name, msgtype, serialization, count in rows:
            previous = self._topics.get(name)
            total = count + (previous.count if previous else 0)
            self._topics[name] = TopicInfo(name, msgtype, total, encoding=serialization or "cdr",
                                           count_source="the sqlite3 messages table")

    def _read_definitions(self, db: sqlite3.Connection) -> None:
        tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "message_definitions" not in tables:  # recorders before Iron
            return
        for msgtype, encoding, text in db.execute(
                "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"):
            if text:
                self._definitions.setdefault(msgtype, Definition(msgtype, encoding, text))

    def topics(self) -> dict[str, TopicInfo]:
        return dict(self._topics)

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        wanted = set(self._topics) if topics is None else set(topics) & set(self._topics)
        self.check_encodings(self._topics, wanted)
        if not wanted:
            return
        streams = [self._file_rows(db, file, wanted) for db, file in zip(self._dbs, self.files,
                                                                        strict=True)]
        try:
            for name, log_time, size, data in heapq.merge(*streams, key=lambda row: row[1]):
                message = self._decode(name, log_time, size, data)
                if message is not None:
                    yield self.handed(message)
        finally:  # before the databases close, not whenever the collector gets to them
            for stream in streams:
                stream.close()

    def _file_rows(self, db: sqlite3.Connection, file: Path,
                   wanted: set[str]) -> Iterator[tuple[str, int, int, bytes | None]]:
        """(topic, log time, size, data) in time order; data is None past the message limit,
        so that a hostile row is never fetched into memory."""
        marks = ",".join("?" * len(wanted))
        query = ("SELECT topics.name, messages.timestamp, length(messages.data), "
                 "CASE WHEN length(messages.data) <= ? THEN messages.data END "
                 "FROM messages JOIN topics ON messages.topic_id = topics.id "
                 f"WHERE topics.name IN ({marks}) ORDER BY messages.timestamp, messages.id")
        try:
            yield from db.execute(query, (self.options.max_message_bytes, *sorted(wanted)))
        except sqlite3.Error as exc:
            raise self.corrupt(f"damaged rosbag2 sqlite3 data in {file.name}", exc) from None

    def _decode(self, topic: str, log_time: int, size: int,
                data: bytes | None) -> RawMessage | None:
        msgtype = self._topics[topic].msgtype
        return self.decode(topic, msgtype, log_time, self._decoder(msgtype), data, size=size,
                           decompress=self._decompress)

    def _decoder(self, msgtype: str) -> Callable[[bytes], Any] | DefinitionError:
        deserialize = self._decoders.get(msgtype)
        if deserialize is None:
            deserialize = self._decoders[msgtype] = decoder_or_reason(
                msgtype, "cdr", self._definitions.get(msgtype), self.options.msg_paths)
        return deserialize
