"""Damaged and unexpected inputs: a LogReadError naming the file (and topic), or a problem line
when only one message is bad."""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import SeekingReader
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Reader as Bag1Reader
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from uscenes_tools.config import PipelineConfig, TopicsConfig
from uscenes_tools.errors import LogReadError, LogWriteError
from uscenes_tools.records import SonarScan
from uscenes_tools.rosio import LogWriter, convert, open_log, read_streams
from uscenes_tools.rosio.mcap_source import McapSource
from uscenes_tools.rosio.rosbag1_source import Rosbag1Source
from uscenes_tools.rosio.rosbag2_source import Sqlite3Source

from .conftest import REAL_DATA, T0, log_path, make_rig_log, write_rig_log

CFG = PipelineConfig()


def _read_all(path: Path) -> None:
    read_streams(path, CFG)


def _big_log(tmp_path: Path, fmt: str) -> Path:
    """A log of several MCAP chunks / bag chunks (clouds of 20k points)."""
    rig = make_rig_log(12)
    rng = np.random.default_rng(3)
    rig.scans = [dataclasses.replace(s, points=rng.normal(size=(20000, 3)).astype(np.float32),
                                     intensity=None) for s in rig.scans]
    return write_rig_log(log_path(tmp_path, fmt), fmt, rig)


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.97])
def test_truncated_mcap(tmp_path: Path, fraction: float) -> None:
    path = _big_log(tmp_path, "mcap")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(LogReadError, match=str(path)) as info:
        _read_all(path)
    message = str(info.value)  # not mcap's "RecordLengthLimitExceeded" of the cut-off bytes
    assert "truncated MCAP file" in message and "RecordLengthLimitExceeded" not in message
    assert f"`mcap recover {path} -o recovered.mcap` salvages its complete chunks" in message


def test_mcap_file_named_bag_says_it_is_an_mcap_file(tmp_path: Path) -> None:
    mcap = write_rig_log(tmp_path / "scene.mcap", "mcap", make_rig_log(2))
    path = mcap.rename(tmp_path / "scene.bag")
    with pytest.raises(LogReadError) as info:
        _read_all(path)
    assert str(info.value) == (f"{path}: this is an MCAP file (its first bytes are "
                               "b'\\x89MCAP0\\r\\n'), not a ROS 1 bag: rename it to scene.mcap")


def test_bag_named_mcap_says_it_is_a_bag(tmp_path: Path) -> None:
    bag = write_rig_log(tmp_path / "scene.bag", "bag", make_rig_log(2))
    path = bag.rename(tmp_path / "scene.mcap")
    with pytest.raises(LogReadError, match=r"scene\.mcap: this is a ROS 1 bag .*, not an MCAP "
                       r"file: rename it to scene\.bag"):
        _read_all(path)


def test_corrupted_mcap_chunk_names_file_and_last_good_message(tmp_path: Path) -> None:
    path = _big_log(tmp_path, "mcap")
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    path.write_bytes(bytes(data))
    with pytest.raises(LogReadError, match=str(path)) as info:
        _read_all(path)
    assert "after /" in str(info.value) and "at log time" in str(info.value)


@pytest.mark.parametrize("fmt", ["bag", "db3"])
def test_truncated_bag_and_db3(tmp_path: Path, fmt: str) -> None:
    path = _big_log(tmp_path, fmt)
    target = path if fmt == "bag" else path / f"{path.name}.db3"
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogReadError, match=str(path)):
        _read_all(path)


@pytest.mark.parametrize("name", ["junk.mcap", "junk.bag", "junk.sonar"])
def test_garbage_file_with_a_log_suffix(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(b"this is not a log" * 50)
    with pytest.raises(LogReadError, match=str(path)):
        _read_all(path)


def test_garbage_db3(tmp_path: Path) -> None:
    path = write_rig_log(tmp_path / "bag", "db3", make_rig_log(1))
    (path / "bag.db3").write_bytes(b"SQLite format 3\x00" + bytes(2000))
    with pytest.raises(LogReadError, match=str(path)):
        _read_all(path)


@pytest.mark.parametrize("name", ["log.txt", "log", "log.db3"])
def test_unknown_or_missing_path(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    if name == "log.txt":
        path.write_text("hello")
    with pytest.raises(LogReadError, match=str(path)):
        open_log(path)


def test_directory_without_metadata(tmp_path: Path) -> None:
    with pytest.raises(LogReadError, match="without metadata.yaml"):
        open_log(tmp_path)


def test_missing_required_topic_names_file_topic_and_present_topics(tmp_path: Path) -> None:
    path = write_rig_log(tmp_path / "x.mcap", "mcap", make_rig_log(2))
    cfg = dataclasses.replace(CFG, topics=TopicsConfig(sonar="/sonar/points"))
    with pytest.raises(LogReadError) as info:
        read_streams(path, cfg)
    message = str(info.value)
    assert str(path) in message and "/sonar/points" in message
    assert "/sonar_node/point_cloud (sensor_msgs/msg/PointCloud2)" in message


def test_wrong_message_type_names_topic_found_and_expected(tmp_path: Path) -> None:
    path = write_rig_log(tmp_path / "x.bag", "bag", make_rig_log(2))
    cfg = dataclasses.replace(CFG, topics=TopicsConfig(image_type="sensor_msgs/msg/Image"))
    with pytest.raises(LogReadError, match=r"x\.bag: topic /camera/image_raw/compressed \(image\) "
                       r"has message type sensor_msgs/msg/CompressedImage, expected "
                       r"sensor_msgs/msg/Image"):
        read_streams(path, cfg)


@pytest.mark.parametrize("fmt", ["mcap", "db3"])
def test_nan_only_and_empty_clouds_are_kept_with_zero_points(tmp_path: Path, fmt: str) -> None:
    rig = make_rig_log(3)
    nan_grid = np.full((2, 4, 3), np.nan, dtype=np.float32)
    path = log_path(tmp_path, fmt)
    with LogWriter(path, fmt) as writer:  # type: ignore[arg-type]
        writer.write_image(CFG.topics.image, rig.images[0], T0)
        writer.write_scan(CFG.topics.sonar, rig.scans[0], T0)
        writer.write_scan(CFG.topics.sonar, dataclasses.replace(
            rig.scans[1], points=np.empty((0, 3), np.float32), intensity=None), T0 + 1)
        writer.write_scan(CFG.topics.sonar, dataclasses.replace(
            rig.scans[2], points=np.empty((0, 3), np.float32), intensity=None), T0 + 2,
            organized_points=nan_grid)
    streams = read_streams(path, CFG)
    assert [s.num_points for s in streams.scans] == [50, 0, 0]
    assert streams.scans[2].beams_total == 8
    assert f"2 scans on {CFG.topics.sonar} with no finite points" in streams.problems


def _hand_written_db3(path: Path, cloud_data: np.ndarray, width: int,
                      garbage: bytes | None = None) -> Path:
    """A db3 from rosbags' own writer: one image, a cloud claiming ``width`` points."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=9, nanosec=1),
                                      frame_id="sonar_link")
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
              for i, n in enumerate("xyz")]
    cloud = T["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=width, fields=fields, is_bigendian=False, point_step=12,
        row_step=12 * width, data=cloud_data, is_dense=True)
    image = T["sensor_msgs/msg/CompressedImage"](header=header, format="jpeg",
                                                 data=np.zeros(4, np.uint8))
    with Bag2Writer(path, version=9) as bag:
        img = bag.add_connection(CFG.topics.image, "sensor_msgs/msg/CompressedImage",
                                 typestore=store)
        bag.write(img, 1, store.serialize_cdr(image, "sensor_msgs/msg/CompressedImage"))
        pc = bag.add_connection(CFG.topics.sonar, "sensor_msgs/msg/PointCloud2", typestore=store)
        bag.write(pc, 2, store.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
        if garbage is not None:
            bag.write(pc, 3, garbage)
    return path


def test_cloud_with_wrong_data_length_is_kept_empty_and_reported(tmp_path: Path) -> None:
    path = _hand_written_db3(tmp_path / "bad", np.zeros(100, np.uint8), width=10)
    streams = read_streams(path, CFG)
    (scan,) = streams.scans
    assert scan.num_points == 0 and scan.stamp_ns == 9_000_000_001
    (problem,) = [p for p in streams.problems if "kept as a scan with 0 points" in p]
    assert CFG.topics.sonar in problem and "9.000000001" in problem
    assert "100 bytes, expected height 1 * row_step 120" in problem


def test_undecodable_message_is_skipped_and_reported(tmp_path: Path) -> None:
    good = np.zeros(24, np.uint8)
    path = _hand_written_db3(tmp_path / "bad", good, width=2, garbage=b"\x00\x01\x00\x00\xff")
    streams = read_streams(path, CFG)
    assert [s.num_points for s in streams.scans] == [2]
    (problem,) = [p for p in streams.problems if "do not decode" in p and p[0].isdigit()]
    assert problem.startswith("1 message(s) on /sonar_node/point_cloud skipped: they do not "
                              "decode (first at log time 0.000000003): SerdeError: ")
    (short,) = [p for p in streams.problems if p.startswith("topic /sonar_node/point_cloud")]
    assert short.startswith("topic /sonar_node/point_cloud: read 1 of 2 messages (count in "
                            "metadata.yaml: 2): 1 skipped: they do not decode")


def test_undecodable_mcap_message_is_skipped_with_its_error_type(tmp_path: Path) -> None:
    """The first cloud's bytes cut in half on their way to rosbags' decoder: SerdeError."""
    path = write_rig_log(tmp_path / "x.mcap", "mcap", make_rig_log(3))
    real = McapSource._deserializer
    cut: list[bytes] = []

    def first_cloud_cut(self: McapSource, index: int, schema, encoding: str):
        decode = real(self, index, schema, encoding)

        def decode_cut(data: bytes) -> object:
            if not cut and schema.name == "sensor_msgs/msg/PointCloud2":
                cut.append(data)
                data = data[: len(data) // 2]
            return decode(data)
        return decode_cut

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(McapSource, "_deserializer", first_cloud_cut)
        streams = read_streams(path, CFG)
    assert len(streams.scans) == 2
    (problem,) = [p for p in streams.problems if "do not decode" in p and p[0].isdigit()]
    assert "on /sonar_node/point_cloud" in problem and "SerdeError: " in problem


# -- programming errors surface: they are never reported as a damaged log or a skipped message
@pytest.mark.parametrize("fmt", ["mcap", "db3", "bag"])
def test_bug_in_a_decoder_surfaces(tmp_path: Path, fmt: str,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_rig_log(log_path(tmp_path, fmt), fmt, make_rig_log(2))

    def buggy(*args: object) -> object:
        return undefined_name  # type: ignore[name-defined]  # noqa: F821 - the bug

    source = {"mcap": McapSource, "db3": Sqlite3Source, "bag": Rosbag1Source}[fmt]
    attribute = "_deserializer" if fmt == "mcap" else "_decoder"
    monkeypatch.setattr(source, attribute, lambda *args: buggy)
    with pytest.raises(NameError, match="undefined_name"):
        _read_all(path)


@pytest.mark.parametrize("fmt", ["mcap", "db3", "bag"])
def test_bug_in_a_container_reader_surfaces(tmp_path: Path, fmt: str,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """IndexError, once in both container-error tuples, is no damage any library reports."""
    path = write_rig_log(log_path(tmp_path, fmt), fmt, make_rig_log(2))

    def buggy(*args: object, **kwargs: object) -> object:
        raise IndexError("list index out of range (a bug)")

    reader = {"mcap": SeekingReader, "db3": Sqlite3Source, "bag": Bag1Reader}[fmt]
    method = {"mcap": "iter_messages", "db3": "_file_rows", "bag": "messages"}[fmt]
    monkeypatch.setattr(reader, method, buggy)
    with pytest.raises(IndexError, match="a bug"):
        _read_all(path)


@pytest.mark.parametrize("error", [AttributeError, TypeError, ValueError])
def test_bug_in_a_converter_surfaces(tmp_path: Path, error: type[Exception],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """A standard message that our converter fails on is our bug, not a skipped message."""
    path = write_rig_log(tmp_path / "x.mcap", "mcap", make_rig_log(2))

    def buggy(*args: object) -> object:
        raise error("a bug in the converter")

    monkeypatch.setattr(convert, "camera_info", buggy)
    with pytest.raises(error, match="a bug in the converter"):
        _read_all(path)


def test_message_of_a_foreign_definition_is_skipped(tmp_path: Path) -> None:
    """A log embedding its own sensor_msgs/msg/CameraInfo (no k): that message is skipped."""
    humble = get_typestore(Stores.ROS2_HUMBLE)
    foreign = get_typestore(Stores.EMPTY)
    foreign.register({n: humble.fielddefs[n]
                      for n in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time")})
    foreign.register(get_types_from_msg("std_msgs/Header header\nuint32 height\nuint32 width\n",
                                        "sensor_msgs/msg/CameraInfo"))
    T = humble.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=9, nanosec=1),
                                      frame_id="camera_optical_frame")
    info = foreign.types["sensor_msgs/msg/CameraInfo"](header=header, height=480, width=640)
    path = _hand_written_db3(tmp_path / "foreign", np.zeros(24, np.uint8), width=2)
    with Bag2Writer(tmp_path / "with_info", version=9) as bag:
        for connection, timestamp, raw in _messages(path):
            out = bag.add_connection(connection.topic, connection.msgtype, typestore=humble)
            bag.write(out, timestamp, raw)
        conn = bag.add_connection(CFG.topics.camera_info, "sensor_msgs/msg/CameraInfo",
                                  typestore=foreign)
        bag.write(conn, 5, foreign.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
    streams = read_streams(tmp_path / "with_info", CFG)
    assert streams.camera_info is None and len(streams.scans) == 1
    (problem,) = [p for p in streams.problems if "skipped camera_info" in p]
    assert problem.startswith(f"skipped camera_info message on {CFG.topics.camera_info} at log "
                              "time 0.000000005: it does not fit the standard "
                              "sensor_msgs/msg/CameraInfo (AttributeError: ")


def _messages(path: Path) -> list:
    with AnyReader([path]) as reader:
        return list(reader.messages())


def test_truncated_sonar_file(tmp_path: Path) -> None:
    data = (REAL_DATA / "ship_short.sonar").read_bytes()
    path = tmp_path / "cut.sonar"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogReadError, match=r"cut\.sonar: broken Range Image Protocol packet"):
        read_streams(path, CFG)


def test_sonar_packet_with_bad_crc_is_skipped(tmp_path: Path) -> None:
    data = bytearray((REAL_DATA / "ship_short.sonar").read_bytes())
    (length,) = struct.unpack_from("<I", data, 4)
    data[length - 1] ^= 0xFF  # the CRC of the first packet (a RangeImage)
    path = tmp_path / "crc.sonar"
    path.write_bytes(bytes(data))
    streams = read_streams(path, CFG)
    assert len(streams.scans) == 5
    assert any("skipped a damaged packet at byte 0" in p and "CRC" in p for p in streams.problems)


def test_scan_written_as_organized_needs_matching_shape(tmp_path: Path) -> None:
    scan = SonarScan(T0, T0, "sonar_link", np.zeros((5, 3), np.float32))
    with pytest.raises(LogWriteError, match=r"organized_shape \(2, 3\) needs 6 points"), \
            LogWriter(tmp_path / "x.mcap", "mcap") as writer:
        writer.write_scan("/s", scan, T0, organized_shape=(2, 3))


def test_channel_with_a_broken_schema_costs_its_messages_only(tmp_path: Path) -> None:
    """The MCAP's odometry schema replaced by text that is no message definition (rosbags reads
    it as fields of undefined types: a KeyError when the decoder is built, once a bare one)."""
    from mcap.writer import Writer as McapWriter

    good = write_rig_log(tmp_path / "good.mcap", "mcap", make_rig_log(3))
    path = tmp_path / "bad_schema.mcap"
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    with good.open("rb") as source, path.open("wb") as target:
        writer = McapWriter(target)
        writer.start(profile="ros2", library="test")
        for schema, channel, message in SeekingReader(source).iter_messages():
            if schema.id not in schemas:
                data = b"this is { not a msg" if "Odometry" in schema.name else schema.data
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data,
                               message.publish_time)
        writer.finish()
    streams = read_streams(path, CFG)
    # a standard type whose schema does not parse is decoded with the standard definition
    assert len(streams.images) == 3 and len(streams.scans) == 3 and len(streams.poses) == 3
    (note,) = [p for p in streams.problems if "nav_msgs/msg/Odometry" in p]
    assert note == ("the definition of nav_msgs/msg/Odometry does not define type "
                    "'nav_msgs/msg/this'; messages of nav_msgs/msg/Odometry are decoded with the "
                    "standard definition")


def test_custom_type_whose_schema_does_not_parse_is_counted(tmp_path: Path) -> None:
    """A needed topic whose every message lacks a usable definition: one error naming why."""
    from mcap.writer import Writer as McapWriter

    good = write_rig_log(tmp_path / "good.mcap", "mcap", make_rig_log(2))
    path = tmp_path / "custom.mcap"
    ids: dict[tuple[str, int], int] = {}
    with good.open("rb") as source, path.open("wb") as target:
        writer = McapWriter(target)
        writer.start(profile="ros2", library="test")
        for schema, channel, message in SeekingReader(source).iter_messages():
            odometry = "Odometry" in schema.name
            name = "rig_msgs/msg/Odometry" if odometry else schema.name
            if ("s", schema.id) not in ids:
                ids["s", schema.id] = writer.register_schema(
                    name, schema.encoding, b"this is { not a msg" if odometry else schema.data)
            if ("c", channel.id) not in ids:
                ids["c", channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, ids["s", schema.id], channel.metadata)
            writer.add_message(ids["c", channel.id], message.log_time, message.data,
                               message.publish_time)
        writer.finish()
    cfg = dataclasses.replace(CFG, topics=dataclasses.replace(
        CFG.topics, pose_type="rig_msgs/msg/Odometry"))
    with pytest.raises(LogReadError, match=r"pose topic /odometry: read 0 of 2 messages .*2 not "
                                           r"decoded \(definition does not parse\)"):
        read_streams(path, cfg)


@pytest.mark.parametrize("K", [np.full((3, 3), 1e30), np.diag([0.0, 400.0, 1.0]),
                               np.array([[400.0, 0, np.nan], [0, 400, 180], [0, 0, 1]])])
def test_camera_info_that_validate_rejects_is_refused_with_topic_and_time(
        tmp_path: Path, K: np.ndarray) -> None:
    """The build refuses intrinsics that validate rejects (one check, camera_checks), naming
    the topic and the log time: its frames then drop, never reaching a store marked complete."""
    rig = make_rig_log(2)
    rig.camera_info = dataclasses.replace(rig.camera_info, K=K)
    streams = read_streams(write_rig_log(tmp_path / "k.mcap", "mcap", rig), CFG)
    assert streams.camera_info is None
    (problem,) = [p for p in streams.problems if p.startswith("skipped camera_info")]
    assert problem.startswith(f"skipped camera_info message on {CFG.topics.camera_info} at log "
                              f"time {T0 // 10**9}.")
    assert problem.endswith("its frames are dropped")
