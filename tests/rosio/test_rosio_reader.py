"""open_log / read_streams: round trips through LogWriter for every format and message type."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer as McapWriter
from rosbags.rosbag2 import CompressionFormat, CompressionMode
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_typestore

from uscenes_tools.config import PipelineConfig, StaticTransformConfig, TopicsConfig
from uscenes_tools.records import ImageFrame, SonarScan, Transform
from uscenes_tools.rosio import LogWriter, open_log, read_streams
from uscenes_tools.rosio._ros import MessageBuilder
from uscenes_tools.rosio.pointcloud2 import encode_pointcloud2

from .conftest import FORMATS, PERIOD, T0, log_path, make_rig_log, write_rig_log
from .test_rosio_writer import mcap_metadata_yaml

CFG = PipelineConfig()


@pytest.mark.parametrize("fmt", FORMATS)
def test_read_streams_round_trip(tmp_path: Path, fmt: str) -> None:
    rig = make_rig_log(6)
    streams = read_streams(write_rig_log(log_path(tmp_path, fmt), fmt, rig), CFG)
    assert streams.problems == []
    assert [i.data for i in streams.images] == [i.data for i in rig.images]
    assert [(i.stamp_ns, i.log_time_ns, i.encoding, i.frame_id) for i in streams.images] == [
        (i.stamp_ns, i.log_time_ns, "jpeg", i.frame_id) for i in rig.images]
    for got, want in zip(streams.scans, rig.scans, strict=True):
        assert (got.stamp_ns, got.log_time_ns, got.frame_id) == (
            want.stamp_ns, want.log_time_ns, want.frame_id)
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.intensity, want.intensity)
    for got, want in zip(streams.poses, rig.poses, strict=True):
        assert (got.stamp_ns, got.frame_id, got.child_frame_id) == (
            want.stamp_ns, "odom", "base_link")
        np.testing.assert_array_equal(got.translation, want.translation)
        np.testing.assert_array_equal(got.rotation, want.rotation)
    info = streams.camera_info
    np.testing.assert_array_equal(info.K, rig.camera_info.K)
    np.testing.assert_array_equal(info.D, rig.camera_info.D)
    np.testing.assert_array_equal(info.P, rig.camera_info.P)
    assert (info.width, info.height, info.distortion_model) == (640, 480, "plumb_bob")
    (static,) = streams.static_transforms
    assert (static.parent, static.child, static.stamp_ns) == ("base_link", "sonar_link", 0)
    np.testing.assert_array_equal(static.translation, [0.5, 0.0, -0.2])
    assert streams.topic_counts == {"/camera/camera_info": 1, "/camera/image_raw/compressed": 6,
                                    "/odometry": 6, "/sonar_node/point_cloud": 6,
                                    "/tf_static": 1}


@pytest.mark.parametrize("fmt", FORMATS)
def test_log_source_topics_and_log_time_order(tmp_path: Path, fmt: str) -> None:
    path = write_rig_log(log_path(tmp_path, fmt), fmt, make_rig_log(4))
    with open_log(path) as source:
        topics = source.topics()
        assert topics["/sonar_node/point_cloud"].msgtype == "sensor_msgs/msg/PointCloud2"
        assert topics["/odometry"].count == 4
        times = [m.log_time_ns for m in source.messages()]
        scans = list(source.messages(["/sonar_node/point_cloud"]))
    assert times == sorted(times) and len(times) == 2 + 3 * 4
    assert {m.topic for m in scans} == {"/sonar_node/point_cloud"} and len(scans) == 4


def test_db3_without_definitions_reads(tmp_path: Path) -> None:
    rig = make_rig_log(3)
    streams = read_streams(write_rig_log(tmp_path / "old", "db3", rig, embed_definitions=False),
                           CFG)
    assert len(streams.scans) == 3 and streams.problems == []
    np.testing.assert_array_equal(streams.scans[1].points, rig.scans[1].points)


def test_rosbag2_directory_with_mcap_storage_uses_the_mcap_reader(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    write_rig_log(bag / "bag_0.mcap", "mcap", make_rig_log(3))
    (bag / "metadata.yaml").write_text(mcap_metadata_yaml(bag / "bag_0.mcap"))
    assert open_log(bag).kind == "mcap"
    assert open_log(bag / "metadata.yaml").kind == "mcap"
    assert len(read_streams(bag, CFG).scans) == 3


def test_raw_images_and_pose_stamped(tmp_path: Path) -> None:
    cfg = dataclasses.replace(CFG, topics=TopicsConfig(
        image="/camera/image_raw", image_type="sensor_msgs/msg/Image", pose="/pose",
        pose_type="geometry_msgs/msg/PoseStamped"))
    pixels = np.arange(4 * 2 * 3, dtype=np.uint8).tobytes()
    with LogWriter(tmp_path / "raw.bag", "bag") as writer:
        writer.write_image("/camera/image_raw",
                           ImageFrame(T0, T0, "camera_optical_frame", "bgr8", pixels, 4, 2), T0)
        writer.write_scan("/sonar_node/point_cloud", make_rig_log(1).scans[0], T0)
        writer.write_pose("/pose", make_rig_log(1).poses[0], T0,
                          msgtype="geometry_msgs/msg/PoseStamped")
    streams = read_streams(tmp_path / "raw.bag", cfg)
    (image,) = streams.images
    assert (image.encoding, image.width, image.height, image.data) == ("bgr8", 4, 2, pixels)
    (pose,) = streams.poses
    assert (pose.frame_id, pose.child_frame_id) == ("odom", "base_link")  # child from cfg


def test_organized_cloud_keeps_finite_points_and_beam_count(tmp_path: Path) -> None:
    grid = np.full((4, 8, 3), np.nan, dtype=np.float32)
    grid[1, 3] = (1, 0, 0)
    grid[2, 5] = (2, 0, 0)
    scan = SonarScan(T0, T0, "sonar_link", grid[np.isfinite(grid).all(-1)])
    path = tmp_path / "org.mcap"
    with LogWriter(path, "mcap") as writer:
        writer.write_image(CFG.topics.image, make_rig_log(1).images[0], T0)
        writer.write_scan(CFG.topics.sonar, scan, T0, organized_points=grid)
    (got,) = read_streams(path, CFG).scans
    np.testing.assert_array_equal(got.points, [[1, 0, 0], [2, 0, 0]])
    assert got.beams_total == 32 and got.intensity is None


def test_pose_from_tf_chain(tmp_path: Path) -> None:
    """map -> odom static (from the definition), odom -> base_link dynamic on /tf."""
    cfg = dataclasses.replace(
        CFG, topics=TopicsConfig(pose_type="tf"),
        frames=dataclasses.replace(CFG.frames, world="map"),
        static_transforms=(StaticTransformConfig("map", "odom", (10.0, 0.0, 0.0)),))
    rig = make_rig_log(3)
    with LogWriter(tmp_path / "tf.mcap", "mcap") as writer:
        for image, scan, pose in zip(rig.images, rig.scans, rig.poses, strict=True):
            writer.write_image(cfg.topics.image, image, image.log_time_ns)
            writer.write_scan(cfg.topics.sonar, scan, scan.log_time_ns)
            transform = Transform(pose.stamp_ns, "odom", "base_link", pose.translation,
                                  pose.rotation)
            other = Transform(pose.stamp_ns, "odom", "buoy", np.zeros(3), np.array([0, 0, 0, 1.]))
            writer.write_tf("/tf", [transform, other], pose.log_time_ns)
    streams = read_streams(tmp_path / "tf.mcap", cfg)
    assert [p.stamp_ns for p in streams.poses] == [p.stamp_ns for p in rig.poses]
    for got, want in zip(streams.poses, rig.poses, strict=True):
        assert (got.frame_id, got.child_frame_id) == ("map", "base_link")
        np.testing.assert_allclose(got.translation, want.translation + np.array([10.0, 0, 0]))
        np.testing.assert_allclose(np.abs(got.rotation @ want.rotation), 1.0)
        assert got.log_time_ns == want.log_time_ns
    assert len(streams.dynamic_transforms) == 6
    assert streams.static_transforms[0].parent == "map"


def test_pose_from_tf_without_chain_is_a_problem(tmp_path: Path) -> None:
    cfg = dataclasses.replace(CFG, topics=TopicsConfig(pose_type="tf"))
    path = write_rig_log(tmp_path / "x.mcap", "mcap", make_rig_log(2), cfg)
    streams = read_streams(path, cfg)
    assert streams.poses == []
    assert any("no tf topic /tf" in p for p in streams.problems)
    assert any("no TF chain odom -> base_link" in p for p in streams.problems)


def test_static_transform_falls_back_to_the_definition(tmp_path: Path) -> None:
    rig = make_rig_log(2)
    rig.static = []
    cfg = dataclasses.replace(CFG, static_transforms=(
        StaticTransformConfig("base_link", "sonar_link", (0.1, 0.2, 0.3), (180.0, 0.0, 0.0)),))
    with LogWriter(tmp_path / "x.bag", "bag") as writer:
        for image, scan in zip(rig.images, rig.scans, strict=True):
            writer.write_image(cfg.topics.image, image, image.log_time_ns)
            writer.write_scan(cfg.topics.sonar, scan, scan.log_time_ns)
    (static,) = read_streams(tmp_path / "x.bag", cfg).static_transforms
    np.testing.assert_allclose(static.translation, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(static.rotation, [1, 0, 0, 0], atol=1e-12)


def test_streams_sorted_by_header_stamp_and_duplicates_dropped(tmp_path: Path) -> None:
    rig = make_rig_log(4)
    path = tmp_path / "dup"
    with LogWriter(path, "db3") as writer:
        # written in reverse header order (log times increase), and scan 1 recorded twice
        for k, (image, scan) in enumerate(zip(rig.images[::-1], rig.scans[::-1], strict=True)):
            writer.write_image(CFG.topics.image, image, T0 + k * PERIOD)
            writer.write_scan(CFG.topics.sonar, scan, T0 + k * PERIOD + 1)
        writer.write_scan(CFG.topics.sonar, rig.scans[1], T0 + 9 * PERIOD)
    streams = read_streams(path, CFG)
    assert [s.stamp_ns for s in streams.scans] == [s.stamp_ns for s in rig.scans]
    assert [i.stamp_ns for i in streams.images] == [i.stamp_ns for i in rig.images]
    assert streams.topic_counts[CFG.topics.sonar] == 5
    assert any("1 duplicate scans" in p and CFG.topics.sonar in p for p in streams.problems)


def test_frame_mismatch_is_reported(tmp_path: Path) -> None:
    rig = make_rig_log(2)
    rig.scans = [dataclasses.replace(s, frame_id="sonar") for s in rig.scans]
    streams = read_streams(write_rig_log(tmp_path / "x.mcap", "mcap", rig), CFG)
    assert any("'sonar' (2)" in p and "'sonar_link'" in p for p in streams.problems)


def test_rosbags_written_db3_with_other_layouts_reads(tmp_path: Path) -> None:
    """A bag from rosbags' own writer, version 8, with a padded raw image row."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=7),
                                      frame_id="camera_optical_frame")
    padded = np.array([1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0], dtype=np.uint8)
    image = T["sensor_msgs/msg/Image"](header=header, height=2, width=2, encoding="rgb8",
                                       is_bigendian=0, step=8, data=padded)
    cloud = T["sensor_msgs/msg/PointCloud2"](header=header, height=1, width=0, fields=[],
                                             is_bigendian=False, point_step=12, row_step=0,
                                             data=np.empty(0, np.uint8), is_dense=True)
    with Bag2Writer(tmp_path / "v8", version=8) as bag:
        for topic, msgtype, msg in [("/img", "sensor_msgs/msg/Image", image),
                                    ("/cloud", "sensor_msgs/msg/PointCloud2", cloud)]:
            connection = bag.add_connection(topic, msgtype, typestore=store)
            bag.write(connection, 5_000_000_007, store.serialize_cdr(msg, msgtype))
    cfg = dataclasses.replace(CFG, topics=TopicsConfig(
        image="/img", image_type="sensor_msgs/msg/Image", sonar="/cloud"))
    streams = read_streams(tmp_path / "v8", cfg)
    assert streams.images[0].data == bytes(range(1, 13))
    assert streams.scans[0].num_points == 0
    assert any("1 scans on /cloud with no finite points" in p for p in streams.problems)


def test_ros1_profile_mcap_reads(tmp_path: Path) -> None:
    """An MCAP of ROS 1 messages (as ``mcap convert`` makes from a .bag) reads like a ROS 2 one."""
    rig = make_rig_log(2)
    builder = MessageBuilder(1)
    path = tmp_path / "ros1.mcap"
    with path.open("wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="ros1", library="test")
        channels = {}
        for topic, msgtype in [(CFG.topics.image, "sensor_msgs/msg/CompressedImage"),
                               (CFG.topics.sonar, "sensor_msgs/msg/PointCloud2")]:
            text, _ = builder.store.generate_msgdef(msgtype)
            schema = writer.register_schema(msgtype.replace("/msg/", "/"), "ros1msg", text.encode())
            channels[topic] = writer.register_channel(topic, "ros1", schema)
        for image, scan in zip(rig.images, rig.scans, strict=True):
            for topic, (msgtype, msg) in [
                    (CFG.topics.image, builder.image(CFG.topics.image, image)),
                    (CFG.topics.sonar, builder.pointcloud2(
                        CFG.topics.sonar, scan.stamp_ns, scan.frame_id,
                        encode_pointcloud2(scan.points, scan.intensity)))]:
                data = bytes(builder.store.serialize_ros1(msg, msgtype))
                writer.add_message(channels[topic], image.stamp_ns, data, image.stamp_ns)
        writer.finish()
    streams = read_streams(path, CFG)
    np.testing.assert_array_equal(streams.scans[1].points, rig.scans[1].points)
    assert [i.data for i in streams.images] == [i.data for i in rig.images]


def test_message_compressed_rosbag2_reads(tmp_path: Path) -> None:
    """zstd per-message compression (``ros2 bag record --compression-mode message``)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    builder = MessageBuilder(2)
    rig = make_rig_log(2)
    bag = Bag2Writer(tmp_path / "zstd", version=9)
    bag.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    with bag:
        connections = {}
        for image, scan in zip(rig.images, rig.scans, strict=True):
            cloud = encode_pointcloud2(scan.points, scan.intensity)
            for topic, (msgtype, msg) in [
                    (CFG.topics.image, builder.image(CFG.topics.image, image)),
                    (CFG.topics.sonar, builder.pointcloud2(CFG.topics.sonar, scan.stamp_ns,
                                                           scan.frame_id, cloud))]:
                if topic not in connections:
                    connections[topic] = bag.add_connection(topic, msgtype, typestore=store)
                bag.write(connections[topic], scan.log_time_ns,
                          store.serialize_cdr(msg, msgtype))
    streams = read_streams(tmp_path / "zstd", CFG)
    np.testing.assert_array_equal(streams.scans[0].points, rig.scans[0].points)
    assert len(streams.images) == 2


@pytest.mark.parametrize("fmt", ["mcap", "bag"])
def test_leading_slash_frame_ids_are_read_as_tf2_does(tmp_path: Path, fmt: str) -> None:
    rig = make_rig_log(3)
    plain = read_streams(write_rig_log(log_path(tmp_path, fmt, "a"), fmt, rig), PipelineConfig())
    slashed = read_streams(write_rig_log(log_path(tmp_path, fmt, "b"), fmt, rig, leading_slash=True),
                           PipelineConfig())
    assert [s.frame_id for s in slashed.scans] == ["sonar_link"] * 3
    assert {(i.frame_id, p.frame_id, p.child_frame_id) for i, p in zip(slashed.images, slashed.poses,
                                                                       strict=True)} \
        == {("camera_optical_frame", "odom", "base_link")}
    assert slashed.camera_info is not None and slashed.camera_info.frame_id == "camera_optical_frame"
    assert [(t.parent, t.child) for t in slashed.static_transforms] == [("base_link", "sonar_link")]
    assert slashed.frame_ids == plain.frame_ids == ("base_link", "camera_optical_frame", "odom",
                                                   "sonar_link")
    assert not [p for p in slashed.problems if "frame" in p]  # no frame mismatch reported
