"""LogWriter output checked with independent readers (rosbags AnyReader, mcap + mcap_ros2)."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from uscenes_tools.errors import LogWriteError
from uscenes_tools.records import ImageFrame, PoseSample, SonarScan, Transform
from uscenes_tools.rosio import LogWriter

from .conftest import FORMATS, T0, log_path, make_rig_log, write_rig_log

EXPECTED_TYPES = {
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
    "/sonar_node/point_cloud": "sensor_msgs/msg/PointCloud2",
    "/odometry": "nav_msgs/msg/Odometry",
}


def _anyreader_messages(path: Path) -> list[tuple[str, int, object]]:
    humble = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([path], default_typestore=humble) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages()]


def _stamp(msg: object) -> int:
    stamp = msg.header.stamp  # type: ignore[attr-defined]
    return stamp.sec * 1_000_000_000 + stamp.nanosec


@pytest.mark.parametrize("fmt", ["db3", "bag"])
def test_anyreader_reads_every_message_type(tmp_path: Path, fmt: str) -> None:
    rig = make_rig_log(4)
    path = write_rig_log(log_path(tmp_path, fmt), fmt, rig)
    messages = _anyreader_messages(path)
    assert len(messages) == 2 + 3 * 4
    by_topic: dict[str, list] = {}
    for topic, _, msg in messages:
        by_topic.setdefault(topic, []).append(msg)
    clouds = by_topic["/sonar_node/point_cloud"]
    assert [_stamp(m) for m in clouds] == [s.stamp_ns for s in rig.scans]
    first = clouds[0]
    assert (first.height, first.width, first.point_step, first.is_dense) == (1, 50, 16, True)
    assert [f.name for f in first.fields] == ["x", "y", "z", "intensity"]
    xyz = np.frombuffer(first.data, dtype="<f4").reshape(-1, 4)[:, :3]
    np.testing.assert_array_equal(xyz, rig.scans[0].points)
    image = by_topic["/camera/image_raw/compressed"][2]
    assert image.format == "jpeg" and bytes(image.data) == rig.images[2].data
    odom = by_topic["/odometry"][1]
    assert odom.child_frame_id == "base_link" and odom.header.frame_id == "odom"
    assert odom.pose.pose.position.x == pytest.approx(0.1)
    info = by_topic["/camera/camera_info"][0]
    k = info.K if fmt == "bag" else info.k  # ROS 1 spells it K
    np.testing.assert_array_equal(np.asarray(k).reshape(3, 3), rig.camera_info.K)
    tf = by_topic["/tf_static"][0].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id, tf.transform.rotation.x) \
        == ("base_link", "sonar_link", 1.0)


def test_ros1_headers_are_numbered_per_topic(tmp_path: Path) -> None:
    path = write_rig_log(log_path(tmp_path, "bag"), "bag", make_rig_log(3))
    clouds = [m for t, _, m in _anyreader_messages(path) if t == "/sonar_node/point_cloud"]
    assert [m.header.seq for m in clouds] == [0, 1, 2]


def test_mcap_decodes_with_mcap_ros2(tmp_path: Path) -> None:
    rig = make_rig_log(3)
    path = write_rig_log(tmp_path / "scene.mcap", "mcap", rig)
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        decoded = list(reader.iter_decoded_messages(log_time_order=True))
        summary = reader.get_summary()
    assert header.profile == "ros2"
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert all(chunk.compression == "zstd" for chunk in summary.chunk_indexes)
    assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} \
        == EXPECTED_TYPES
    clouds = [m for _, c, _, m in decoded if c.topic == "/sonar_node/point_cloud"]
    assert [_stamp(m) for m in clouds] == [s.stamp_ns for s in rig.scans]
    xyz = np.frombuffer(bytes(clouds[1].data), dtype="<f4").reshape(-1, 4)[:, :3]
    np.testing.assert_array_equal(xyz, rig.scans[1].points)
    log_times = [m.log_time for _, _, m, _ in decoded]
    assert log_times == sorted(log_times)


def test_mcap_inside_a_rosbag2_directory_reads_with_anyreader(tmp_path: Path) -> None:
    """AnyReader needs metadata.yaml: it cannot open a bare .mcap, but the same file in a rosbag2
    directory (as ``ros2 bag record -s mcap`` leaves it) reads."""
    bag = tmp_path / "bag"
    bag.mkdir()
    write_rig_log(bag / "bag_0.mcap", "mcap", make_rig_log(2))
    (bag / "metadata.yaml").write_text(mcap_metadata_yaml(bag / "bag_0.mcap"))
    topics = [t for t, _, _ in _anyreader_messages(bag)]
    assert topics.count("/sonar_node/point_cloud") == 2


def mcap_metadata_yaml(mcap_path: Path) -> str:
    """A rosbag2 ``metadata.yaml`` (version 5, mcap storage) listing the file's channels."""
    with mcap_path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    stats = summary.statistics
    topics = "".join(
        f"    - topic_metadata:\n        name: {c.topic}\n"
        f"        type: {summary.schemas[c.schema_id].name}\n"
        f"        serialization_format: cdr\n        offered_qos_profiles: ''\n"
        f"      message_count: {stats.channel_message_counts[c.id]}\n"
        for c in summary.channels.values())
    return (
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
        f"  relative_file_paths: [{mcap_path.name}]\n"
        f"  duration: {{nanoseconds: {stats.message_end_time - stats.message_start_time}}}\n"
        f"  starting_time: {{nanoseconds_since_epoch: {stats.message_start_time}}}\n"
        f"  message_count: {stats.message_count}\n  topics_with_message_count:\n{topics}"
        "  compression_format: ''\n  compression_mode: ''\n"
    )


def test_db3_without_definitions_has_none_and_decodes_with_humble(tmp_path: Path) -> None:
    path = write_rig_log(tmp_path / "old", "db3", make_rig_log(2), embed_definitions=False)
    with sqlite3.connect(path / "old.db3") as db:
        tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master")}
    assert "message_definitions" not in tables and {"topics", "messages"} <= tables
    assert "type_description_hash" not in (path / "metadata.yaml").read_text()
    with pytest.raises(Exception, match="no type definitions"):
        with AnyReader([path]):
            pass
    assert len(_anyreader_messages(path)) == 2 + 3 * 2


def _digest(path: Path) -> dict[str, str]:
    files = [path] if path.is_file() else sorted(path.iterdir())
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


@pytest.mark.parametrize("options", [{"fmt": f} for f in FORMATS]
                         + [{"fmt": "db3", "embed_definitions": False}])
def test_same_inputs_give_identical_bytes(tmp_path: Path, options: dict) -> None:
    fmt = options.pop("fmt")
    paths = [log_path(tmp_path / run, fmt) for run in ("a", "b")]
    for path in paths:
        path.parent.mkdir()
        write_rig_log(path, fmt, make_rig_log(3), **options)
    assert _digest(paths[0]) == _digest(paths[1])


@pytest.mark.parametrize("fmt", FORMATS)
def test_exception_leaves_no_partial_output(tmp_path: Path, fmt: str) -> None:
    path = log_path(tmp_path, fmt)
    with pytest.raises(RuntimeError), LogWriter(path, fmt) as writer:  # type: ignore[arg-type]
        writer.write_pose("/odometry", make_rig_log(1).poses[0], T0)
        assert not path.exists()  # still under the staging name
        raise RuntimeError("simulator crashed")
    assert list(tmp_path.iterdir()) == []


def test_existing_output_is_refused_unless_overwrite(tmp_path: Path) -> None:
    path = write_rig_log(tmp_path / "a.mcap", "mcap", make_rig_log(1))
    with pytest.raises(LogWriteError, match=r"a\.mcap exists"):
        LogWriter(path, "mcap")
    write_rig_log(path, "mcap", make_rig_log(2), overwrite=True)
    assert path.stat().st_size > 0


@pytest.mark.parametrize(("name", "fmt", "match"), [
    ("x.bag", "mcap", r"\*\.mcap"),
    ("x.mcap", "db3", "rosbag2 directory"),
    ("x.mcap", "mcap2", "unknown log format"),
])
def test_bad_targets_are_refused(tmp_path: Path, name: str, fmt: str, match: str) -> None:
    with pytest.raises(LogWriteError, match=match):
        LogWriter(tmp_path / name, fmt)  # type: ignore[arg-type]


def test_embed_definitions_false_is_db3_only(tmp_path: Path) -> None:
    with pytest.raises(LogWriteError, match="db3 only"):
        LogWriter(tmp_path / "x.mcap", "mcap", embed_definitions=False)


def test_raw_image_of_wrong_size_names_topic_and_time(tmp_path: Path) -> None:
    image = ImageFrame(T0, T0, "cam", "rgb8", bytes(10), width=2, height=2)
    with pytest.raises(LogWriteError, match=r"/cam/raw.*1716815835\.840639990.*12"), \
            LogWriter(tmp_path / "x.mcap", "mcap") as writer:
        writer.write_image("/cam/raw", image, T0)


def test_raw_image_and_pose_stamped_round_trip(tmp_path: Path) -> None:
    pixels = np.arange(2 * 3 * 3, dtype=np.uint8).tobytes()
    pose = PoseSample(T0, T0, "odom", "base_link", np.array([1.0, 2, 3]), np.array([0, 0, 0, 1.0]))
    with LogWriter(tmp_path / "x", "db3") as writer:
        writer.write_image("/cam", ImageFrame(T0, T0, "cam", "rgb8", pixels, 3, 2), T0)
        writer.write_pose("/pose", pose, T0, msgtype="geometry_msgs/msg/PoseStamped")
    (_, _, image), (_, _, stamped) = _anyreader_messages(tmp_path / "x")
    assert (image.encoding, image.width, image.height, image.step) == ("rgb8", 3, 2, 9)
    assert bytes(image.data) == pixels
    assert stamped.pose.position.z == 3.0


def test_organized_cloud_keeps_nan_cells_and_intensity(tmp_path: Path) -> None:
    grid = np.full((2, 3, 3), np.nan, dtype=np.float32)
    grid[0, 1] = (1, 2, 3)
    grid[1, 2] = (4, 5, 6)
    scan = SonarScan(T0, T0, "sonar_link", grid[np.isfinite(grid).all(-1)],
                     np.array([0.5, 0.25], dtype=np.float32))
    with LogWriter(tmp_path / "x.bag", "bag") as writer:
        writer.write_scan("/cloud", scan, T0, organized_shape=(2, 3), organized_points=grid)
    ((_, _, msg),) = _anyreader_messages(tmp_path / "x.bag")
    assert (msg.height, msg.width, msg.is_dense, msg.row_step) == (2, 3, False, 48)
    values = np.frombuffer(msg.data, dtype="<f4").reshape(2, 3, 4)
    np.testing.assert_array_equal(values[..., :3], grid)
    assert values[1, 2, 3] == 0.25 and np.isnan(values[0, 0, 3])


def test_tf_message_carries_each_transform_stamp(tmp_path: Path) -> None:
    transforms = [Transform(T0 + k, "odom", f"b{k}", np.zeros(3), np.array([0, 0, 0, 1.0]))
                  for k in range(2)]
    with LogWriter(tmp_path / "x.mcap", "mcap") as writer:
        writer.write_tf("/tf", transforms, T0 + 99)
    with (tmp_path / "x.mcap").open("rb") as stream:
        ((_, _, message, msg),) = make_reader(
            stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
    assert message.log_time == T0 + 99
    assert [_stamp(t) - T0 for t in msg.transforms] == [0, 1]


@pytest.mark.parametrize("options", [{}, {"embed_definitions": False}])
def test_tf_static_is_recorded_latched_in_db3(tmp_path: Path, options: dict) -> None:
    path = write_rig_log(tmp_path / "bag", "db3", make_rig_log(1), **options)
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert [q.durability.name for q in qos["/tf_static"]] == ["TRANSIENT_LOCAL"]
    assert qos["/odometry"] == []


def test_tf_static_is_recorded_latched_in_mcap(tmp_path: Path) -> None:
    path = write_rig_log(tmp_path / "x.mcap", "mcap", make_rig_log(1))
    with path.open("rb") as stream:
        channels = make_reader(stream).get_summary().channels.values()
    qos = {c.topic: c.metadata["offered_qos_profiles"] for c in channels}
    assert "durability: 1" in qos["/tf_static"] and qos["/odometry"] == ""


def _written_frame_ids(path: Path) -> set[str]:
    ids = set()
    for _, _, msg in _anyreader_messages(path):
        for stamped in getattr(msg, "transforms", ()):
            ids |= {stamped.header.frame_id, stamped.child_frame_id}
        if hasattr(msg, "header"):
            ids.add(msg.header.frame_id)
        if isinstance(getattr(msg, "child_frame_id", None), str):
            ids.add(msg.child_frame_id)
    return ids


@pytest.mark.parametrize("fmt", ["db3", "bag"])
def test_frame_ids_are_written_as_tf2_reads_them(tmp_path: Path, fmt: str) -> None:
    """Slashed records come out normalised; ``leading_slash`` writes ROS 1-style ids."""
    rig = make_rig_log(2)
    rig.static[0] = Transform(0, "/base_link", "/sonar_link", *(rig.static[0].translation,
                                                                rig.static[0].rotation))
    rig.scans = [SonarScan(s.stamp_ns, s.log_time_ns, "/sonar_link", s.points, s.intensity)
                 for s in rig.scans]
    plain = write_rig_log(log_path(tmp_path, fmt, "plain"), fmt, rig)
    expected = {"base_link", "sonar_link", "camera_optical_frame", "odom"}
    assert _written_frame_ids(plain) == expected
    slashed = write_rig_log(log_path(tmp_path, fmt, "slashed"), fmt, rig, leading_slash=True)
    assert _written_frame_ids(slashed) == {f"/{f}" for f in expected}
