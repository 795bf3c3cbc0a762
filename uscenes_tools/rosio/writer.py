"""Write raw logs the way ROS recorders do: ROS 2 MCAP, ROS 2 rosbag2 (sqlite3), ROS 1 bag.

``LogWriter`` turns the project's records into real ROS messages (rosbags typestores: Humble
for ROS 2, Noetic for ROS 1), serialises them (CDR / ROS 1) and stores them with the real
container libraries:

- ``mcap``: a plain ``.mcap`` file from the ``mcap`` package (profile ``ros2``, ``ros2msg``
  schemas, ``cdr`` messages, zstd chunks), as ``ros2 bag record -s mcap`` writes its data file.
- ``db3``: a rosbag2 directory (``metadata.yaml`` + ``<name>.db3``) from ``rosbags.rosbag2``
  (format version 9, message definitions stored). With ``embed_definitions=False`` the
  directory has the layout of recorders before Iron (Foxy..Humble: metadata version 5, no
  ``message_definitions`` table, no type hashes); rosbags' writer cannot produce that, so a
  small sqlite writer here does.
- ``bag``: a ROS 1 bag v2.0 from ``rosbags.rosbag1`` with lz4 chunks.

Frame ids are written as tf2 reads them (no leading ``/``); ``leading_slash=True`` writes
``/base_link`` instead, as many ROS 1 drivers still publish them (to test readers with such logs).

Output is atomic: everything is written under a hidden staging directory beside ``path`` and
renamed onto ``path`` on a successful close; on an exception the partial output is removed.
Nothing in the output depends on the wall clock or on randomness: the same calls give
byte-identical files (tested for all three formats, including the sqlite file).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sqlite3
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Protocol, Self

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapFileWriter
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.rosbag2.metadata import dump_qos_v8
from rosbags.typesys.store import Typestore

from .. import __version__
from ..errors import LogWriteError, format_stamp
from ..records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform
from ._ros import MessageBuilder
from .pointcloud2 import EncodedCloud, encode_pointcloud2

log = logging.getLogger(__name__)

LogFormat = Literal["mcap", "db3", "bag"]
LIBRARY = f"uscenes-tools/{__version__}"  # fixed: the MCAP header must not vary between runs
ROSBAG2_VERSION = 9
# /tf_static and other latched topics: what tf2's StaticTransformBroadcaster offers, so that
# `ros2 bag play` re-publishes them to late subscribers.
LATCHED_QOS = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                  QosTime(0, 0), QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False)
MCAP_CHUNK_SIZE = 1024 * 1024  # the mcap library default; small chunks bound reader memory


class _Storage(Protocol):
    """What a container backend does: channels in, serialized messages in, file out."""

    def add_topic(self, topic: str, msgtype: str) -> Any: ...

    def write(self, channel: Any, log_time_ns: int, data: bytes | memoryview) -> None: ...

    def close(self) -> None: ...


class LogWriter:
    """Context manager writing one raw log; see the module docstring for the formats.

    ``path``: ``x.mcap`` for mcap, a rosbag2 directory ``x/`` for db3, ``x.bag`` for bag.
    Raises ``LogWriteError`` when ``path`` exists (unless ``overwrite``), when its suffix does
    not fit ``fmt``, or for records that cannot become valid messages. ``leading_slash``:
    write every frame id with a leading ``/`` (``/base_link``), as older ROS 1 drivers do.
    """

    def __init__(self, path: Path, fmt: LogFormat, *, embed_definitions: bool = True,
                 overwrite: bool = False, leading_slash: bool = False) -> None:
        self.path = Path(path)
        self.fmt = fmt
        self.embed_definitions = embed_definitions
        self.overwrite = overwrite
        _check_target(self.path, fmt, embed_definitions, overwrite)
        self._builder = MessageBuilder(1 if fmt == "bag" else 2, leading_slash=leading_slash)
        self._staging: Path | None = None
        self._storage: _Storage | None = None
        self._channels: dict[tuple[str, str], Any] = {}

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> Self:
        if self._storage is not None:
            raise LogWriteError(f"{self.path}: writer is already open")
        self._staging = self.path.parent / f".{self.path.name}.partial-{os.getpid()}"
        shutil.rmtree(self._staging, ignore_errors=True)
        self._staging.mkdir(parents=True)
        target = self._staging / self.path.name
        try:
            self._storage = _open_storage(target, self.fmt, self.embed_definitions,
                                          self._builder.store)
        except Exception:
            shutil.rmtree(self._staging, ignore_errors=True)
            raise
        return self

    def close(self) -> None:
        """Finish the container and move it onto ``path``."""
        storage, self._storage = self._require_open(), None
        assert self._staging is not None
        try:
            storage.close()
            _replace(self._staging / self.path.name, self.path, self.overwrite)
        finally:
            shutil.rmtree(self._staging, ignore_errors=True)
        log.debug("wrote %s", self.path)

    def abort(self) -> None:
        """Drop everything written so far; ``path`` is left untouched."""
        storage, self._storage = self._storage, None
        if storage is not None and hasattr(storage, "abort"):
            try:
                storage.abort()
            except Exception:  # the partial output is deleted anyway
                log.debug("abort of %s failed", self.path, exc_info=True)
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- messages ----------------------------------------------------------------------------
    def write_image(self, topic: str, image: ImageFrame, log_time_ns: int) -> None:
        """``sensor_msgs/CompressedImage`` (jpeg/png) or ``sensor_msgs/Image`` (rgb8/bgr8/mono8)."""
        self._write(topic, log_time_ns, *self._builder.image(topic, image))

    def write_camera_info(self, topic: str, info: CameraInfo, log_time_ns: int) -> None:
        self._write(topic, log_time_ns, *self._builder.camera_info(topic, info))

    def write_scan(self, topic: str, scan: SonarScan, log_time_ns: int, *,
                   organized_shape: tuple[int, int] | None = None,
                   organized_points: np.ndarray | None = None) -> None:
        """``sensor_msgs/PointCloud2`` of ``scan`` (float32 x, y, z [, intensity]).

        Unorganized: height 1, width N, is_dense true. Organized: ``organized_points``
        (H, W, 3) float32 with NaN where there is no return (``scan.intensity``, if any, holds
        the values of the finite cells in row-major order, or all H*W values), is_dense false;
        ``organized_shape`` alone reshapes ``scan.points`` (needs N == H * W).
        """
        cloud = _scan_cloud(topic, scan, organized_shape, organized_points)
        self._write(topic, log_time_ns,
                    *self._builder.pointcloud2(topic, scan.stamp_ns, scan.frame_id, cloud))

    def write_pose(self, topic: str, pose: PoseSample, log_time_ns: int, *,
                   msgtype: str = "nav_msgs/msg/Odometry") -> None:
        """``nav_msgs/Odometry`` (or ``geometry_msgs/PoseStamped``) of ``T_world_base``."""
        self._write(topic, log_time_ns, *self._builder.pose(topic, pose, msgtype))

    def write_tf(self, topic: str, transforms: Sequence[Transform], log_time_ns: int) -> None:
        """``tf2_msgs/TFMessage``; each TransformStamped carries its transform's ``stamp_ns``."""
        self._write(topic, log_time_ns, *self._builder.tf(topic, transforms))

    def _write(self, topic: str, log_time_ns: int, msgtype: str, msg: Any) -> None:
        storage = self._require_open()
        if log_time_ns < 0:
            raise LogWriteError(f"{self.path}: {topic}: log time {format_stamp(log_time_ns)} "
                                "is negative")
        channel = self._channels.get((topic, msgtype))
        if channel is None:
            channel = self._channels[(topic, msgtype)] = storage.add_topic(topic, msgtype)
        store = self._builder.store
        if self.fmt == "bag":
            data = store.serialize_ros1(msg, msgtype)
        else:
            data = store.serialize_cdr(msg, msgtype)
        storage.write(channel, int(log_time_ns), data)

    def _require_open(self) -> _Storage:
        if self._storage is None:
            raise LogWriteError(f"{self.path}: writer is not open (use it as a context manager)")
        return self._storage


def _check_target(path: Path, fmt: str, embed_definitions: bool, overwrite: bool) -> None:
    suffixes = {"mcap": ".mcap", "bag": ".bag"}
    if fmt not in ("mcap", "db3", "bag"):
        raise LogWriteError(f"{path}: unknown log format {fmt!r}; expected mcap, db3 or bag")
    if fmt in suffixes and path.suffix != suffixes[fmt]:
        raise LogWriteError(f"{path}: a {fmt} log must be named *{suffixes[fmt]}")
    if fmt == "db3" and path.suffix in (".mcap", ".bag", ".db3"):
        raise LogWriteError(f"{path}: a db3 log is a rosbag2 directory; drop the suffix "
                            f"{path.suffix!r}")
    if not embed_definitions and fmt != "db3":
        raise LogWriteError(f"{path}: embed_definitions=False exists for db3 only; {fmt} logs "
                            "always carry their message definitions")
    if path.exists() and not overwrite:
        raise LogWriteError(f"{path} exists already; remove it or pass overwrite=True")


def _replace(staged: Path, path: Path, overwrite: bool) -> None:
    if path.exists():
        if not overwrite:
            raise LogWriteError(f"{path} appeared while writing; not overwriting it")
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    staged.rename(path)


def _scan_cloud(topic: str, scan: SonarScan, organized_shape: tuple[int, int] | None,
                organized_points: np.ndarray | None) -> EncodedCloud:
    """The PointCloud2 layout of one scan (see ``LogWriter.write_scan``)."""
    where = f"{topic} at t={format_stamp(scan.stamp_ns)}"
    if organized_points is None and organized_shape is None:
        return encode_pointcloud2(scan.points, scan.intensity)
    if organized_points is None:
        height, width = organized_shape  # type: ignore[misc]
        if height * width != scan.num_points:
            raise LogWriteError(f"{where}: organized_shape {organized_shape} needs "
                                f"{height * width} points, the scan has {scan.num_points}")
        grid = scan.points.reshape(height, width, 3)
        intensity = None if scan.intensity is None else scan.intensity.reshape(height, width)
        return encode_pointcloud2(grid, intensity)
    grid = np.asarray(organized_points, dtype=np.float32)
    if grid.ndim != 3 or grid.shape[2] != 3 or (
            organized_shape is not None and grid.shape[:2] != tuple(organized_shape)):
        raise LogWriteError(f"{where}: organized_points must be (H, W, 3) matching "
                            f"organized_shape {organized_shape}, got {grid.shape}")
    return encode_pointcloud2(grid, _organized_intensity(where, scan, grid))


def _organized_intensity(where: str, scan: SonarScan, grid: np.ndarray) -> np.ndarray | None:
    """(H, W) float32 intensity for an organized cloud, NaN where there is no return."""
    if scan.intensity is None:
        return None
    height, width = grid.shape[:2]
    values = np.asarray(scan.intensity, dtype=np.float32).reshape(-1)
    if values.size == height * width:
        return values.reshape(height, width)
    finite = np.isfinite(grid).all(axis=-1)
    if values.size != int(finite.sum()):
        raise LogWriteError(f"{where}: intensity has {values.size} values; expected one per "
                            f"finite cell ({int(finite.sum())}) or per cell ({height * width})")
    out = np.full((height, width), np.nan, dtype=np.float32)
    out[finite] = values
    return out


# -- container backends ----------------------------------------------------------------------
def _is_latched(topic: str) -> bool:
    return topic.endswith("_static")


def _offered_qos(topic: str) -> list[Qos]:
    """QoS recorded with a ROS 2 topic: latched for ``*_static``, the default otherwise."""
    return [LATCHED_QOS] if _is_latched(topic) else []


def _open_storage(target: Path, fmt: str, embed_definitions: bool, store: Typestore) -> _Storage:
    if fmt == "mcap":
        return _McapStorage(target, store)
    if fmt == "bag":
        return _Bag1Storage(target, store)
    if embed_definitions:
        return _Rosbag2Storage(target, store)
    return _LegacyDb3Storage(target)


class _McapStorage:
    """A ROS 2 MCAP file: one ``ros2msg`` schema per type, one ``cdr`` channel per topic."""

    def __init__(self, target: Path, store: Typestore) -> None:
        self._store = store
        self._file = target.open("wb")
        self._writer = McapFileWriter(self._file, chunk_size=MCAP_CHUNK_SIZE,
                                      compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}

    def add_topic(self, topic: str, msgtype: str) -> int:
        schema_id = self._schemas.get(msgtype)
        if schema_id is None:
            text, _ = self._store.generate_msgdef(msgtype, ros_version=2)
            schema_id = self._writer.register_schema(msgtype, "ros2msg", text.encode())
            self._schemas[msgtype] = schema_id
        metadata = {"offered_qos_profiles": dump_qos_v8(_offered_qos(topic))}
        channel_id = self._writer.register_channel(topic, "cdr", schema_id, metadata)
        self._sequence[channel_id] = 0
        return channel_id

    def write(self, channel: int, log_time_ns: int, data: bytes | memoryview) -> None:
        sequence = self._sequence[channel]
        self._sequence[channel] = sequence + 1
        self._writer.add_message(channel, log_time=log_time_ns, data=bytes(data),
                                 publish_time=log_time_ns, sequence=sequence)

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def abort(self) -> None:
        self._file.close()


class _Rosbag2Storage:
    """rosbags' rosbag2 writer, sqlite3 storage, message definitions embedded."""

    def __init__(self, target: Path, store: Typestore) -> None:
        self._store = store
        self._writer = Bag2Writer(target, version=ROSBAG2_VERSION,
                                  storage_plugin=StoragePlugin.SQLITE3)
        self._writer.open()

    def add_topic(self, topic: str, msgtype: str) -> Any:
        return self._writer.add_connection(topic, msgtype, typestore=self._store,
                                           offered_qos_profiles=_offered_qos(topic))

    def write(self, channel: Any, log_time_ns: int, data: bytes | memoryview) -> None:
        self._writer.write(channel, log_time_ns, data)

    def close(self) -> None:
        self._writer.close()

    def abort(self) -> None:
        self._writer.abort()


class _Bag1Storage:
    """rosbags' ROS 1 bag writer with lz4 chunks."""

    def __init__(self, target: Path, store: Typestore) -> None:
        self._store = store
        self._writer = Bag1Writer(target)
        self._writer.set_compression(Bag1Writer.CompressionFormat.LZ4)
        self._writer.open()

    def add_topic(self, topic: str, msgtype: str) -> Any:
        latching = 1 if _is_latched(topic) else None
        return self._writer.add_connection(topic, msgtype, typestore=self._store,
                                           latching=latching)

    def write(self, channel: Any, log_time_ns: int, data: bytes | memoryview) -> None:
        self._writer.write(channel, log_time_ns, data)

    def close(self) -> None:
        self._writer.close()

    def abort(self) -> None:
        self._writer.abort()


class _LegacyDb3Storage:
    """A rosbag2 directory as ROS 2 recorders before Iron wrote it: no message definitions.

    ``metadata.yaml`` version 5 (no ``type_description_hash``) and the sqlite3 layout with
    ``topics`` (incl. ``offered_qos_profiles``) and ``messages`` only: no ``message_definitions``
    table. Readers need a typestore (Humble) to decode it.
    """

    SCHEMA = """
    CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
                        serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
    CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
                          timestamp INTEGER NOT NULL, data BLOB NOT NULL);
    CREATE INDEX timestamp_idx ON messages (timestamp ASC);
    """
    METADATA_VERSION = 5

    def __init__(self, target: Path) -> None:
        target.mkdir()
        self._dir = target
        self._db_name = f"{target.name}.db3"
        self._conn = sqlite3.connect(target / self._db_name)
        self._conn.executescript(self.SCHEMA)
        self._topics: list[tuple[str, str]] = []
        self._counts: list[int] = []
        self._time_range = [2**63 - 1, 0]

    def add_topic(self, topic: str, msgtype: str) -> int:
        self._topics.append((topic, msgtype))
        self._counts.append(0)
        topic_id = len(self._topics)
        self._conn.execute("INSERT INTO topics VALUES (?, ?, ?, 'cdr', ?)",
                           (topic_id, topic, msgtype, dump_qos_v8(_offered_qos(topic))))
        return topic_id

    def write(self, channel: int, log_time_ns: int, data: bytes | memoryview) -> None:
        self._conn.execute("INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)",
                           (channel, log_time_ns, bytes(data)))
        self._counts[channel - 1] += 1
        self._time_range = [min(self._time_range[0], log_time_ns),
                            max(self._time_range[1], log_time_ns)]

    def close(self) -> None:
        self._conn.commit()
        self._conn.close()
        (self._dir / "metadata.yaml").write_text(self._metadata_yaml())

    def abort(self) -> None:
        self._conn.close()

    def _metadata_yaml(self) -> str:
        """``metadata.yaml`` of rosbag2 version 5, written by hand to keep it byte-stable."""
        count = sum(self._counts)
        start = self._time_range[0] if count else 0
        duration = max(0, self._time_range[1] - self._time_range[0]) if count else 0
        topics = "".join(
            f"    - topic_metadata:\n        name: {name}\n        type: {msgtype}\n"
            f"        serialization_format: cdr\n"
            # a JSON string is a valid YAML double-quoted scalar
            f"        offered_qos_profiles: {json.dumps(dump_qos_v8(_offered_qos(name)))}\n"
            f"      message_count: {n}\n"
            for (name, msgtype), n in zip(self._topics, self._counts, strict=True))
        topics = topics or "    []\n"
        return (
            "rosbag2_bagfile_information:\n"
            f"  version: {self.METADATA_VERSION}\n"
            "  storage_identifier: sqlite3\n"
            f"  duration:\n    nanoseconds: {duration}\n"
            f"  starting_time:\n    nanoseconds_since_epoch: {start}\n"
            f"  message_count: {count}\n"
            f"  topics_with_message_count:\n{topics}"
            "  compression_format: ''\n"
            "  compression_mode: ''\n"
            f"  relative_file_paths:\n    - {self._db_name}\n"
            f"  files:\n    - path: {self._db_name}\n"
            f"      starting_time:\n        nanoseconds_since_epoch: {start}\n"
            f"      duration:\n        nanoseconds: {duration}\n"
            f"      message_count: {count}\n"
        )
