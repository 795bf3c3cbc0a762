"""Simulated logs read back with independent readers: types, frames, rates, geometry, TF."""

from __future__ import annotations

import functools
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uscenes_tools._open3d import o3d
from uscenes_tools.config import load_pipeline
from uscenes_tools.sim.sonar import PIXEL_SCALE, SonarModel

from .conftest import Dataset, Message, read_mcap, read_rosbags

CFG = load_pipeline("uscenes")
TOPICS = CFG.topics
EXPECTED_TYPES = {
    TOPICS.image: "sensor_msgs/msg/CompressedImage",
    TOPICS.camera_info: "sensor_msgs/msg/CameraInfo",
    TOPICS.sonar: "sensor_msgs/msg/PointCloud2",
    TOPICS.pose: "nav_msgs/msg/Odometry",
    TOPICS.tf: "tf2_msgs/msg/TFMessage",
    TOPICS.tf_static: "tf2_msgs/msg/TFMessage",
}
STREAM_OF_TOPIC = {TOPICS.image: "image", TOPICS.camera_info: "camera_info",
                   TOPICS.sonar: "sonar", TOPICS.pose: "pose", TOPICS.tf: "tf"}


@pytest.fixture(params=["mcap", "db3", "bag"])
def dataset(request: pytest.FixtureRequest) -> Dataset:
    return request.getfixturevalue(f"{request.param}_dataset")


@functools.lru_cache(maxsize=8)
def messages(log: Path) -> tuple[Message, ...]:
    return tuple(read_rosbags(log))


def of(dataset: Dataset, topic: str) -> list[Message]:
    return [m for m in messages(dataset.log) if m.topic == topic]


def stamp(msg: object) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def cloud_points(msg: object) -> np.ndarray:
    """(N, 3) float32 from a PointCloud2, by its declared fields (no project code)."""
    names = [f.name for f in msg.fields]
    offsets = {f.name: f.offset for f in msg.fields}
    dtype = np.dtype({"names": names, "formats": ["<f4"] * len(names),
                      "offsets": [offsets[n] for n in names], "itemsize": msg.point_step})
    data = np.frombuffer(bytes(msg.data), dtype=dtype)
    return np.column_stack([data["x"], data["y"], data["z"]])


def transform_matrix(t: object) -> np.ndarray:
    T = np.eye(4)
    q = t.rotation
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [t.translation.x, t.translation.y, t.translation.z]
    return T


def test_topics_and_types(dataset: Dataset) -> None:
    types = {m.topic: m.msgtype for m in messages(dataset.log)}
    assert types == EXPECTED_TYPES


def test_mcap_decodes_with_mcap_ros2(mcap_dataset: Dataset) -> None:
    decoded = read_mcap(mcap_dataset.log)
    assert {m.topic: m.msgtype for m in decoded} == EXPECTED_TYPES
    assert Counter(m.topic for m in decoded) == Counter(m.topic for m in messages(mcap_dataset.log))
    assert dict(Counter(m.topic for m in decoded)) == mcap_dataset.manifest.scenes[0].messages
    assert [m.log_time_ns for m in decoded] == sorted(m.log_time_ns for m in decoded)


def test_message_counts_are_what_was_injected(dataset: Dataset) -> None:
    counts = Counter(m.topic for m in messages(dataset.log))
    truth = dataset.truth
    for topic, name in STREAM_OF_TOPIC.items():
        stream = truth.stream(name)
        assert counts[topic] == stream.true_ns.size - stream.dropped.size + stream.duplicated.size
    assert counts[TOPICS.tf_static] == 1


def test_frame_ids_and_static_transforms(dataset: Dataset) -> None:
    frames = CFG.frames
    assert {m.msg.header.frame_id for m in of(dataset, TOPICS.image)} == {frames.camera}
    assert {m.msg.header.frame_id for m in of(dataset, TOPICS.camera_info)} == {frames.camera}
    assert {m.msg.header.frame_id for m in of(dataset, TOPICS.sonar)} == {frames.sonar}
    odometry = of(dataset, TOPICS.pose)
    pairs = {(m.msg.header.frame_id, m.msg.child_frame_id) for m in odometry}
    assert pairs == {(frames.world, frames.base)}
    tf = {(t.header.frame_id, t.child_frame_id)
          for m in of(dataset, TOPICS.tf) for t in m.msg.transforms}
    assert tf == {(frames.world, frames.base)}
    (static,) = of(dataset, TOPICS.tf_static)
    edges = {(t.header.frame_id, t.child_frame_id): transform_matrix(t.transform)
             for t in static.msg.transforms}
    assert set(edges) == {(frames.base, frames.sonar), (frames.base, "camera_link"),
                          ("camera_link", frames.camera)}
    T_base_sonar = edges[(frames.base, frames.sonar)]
    np.testing.assert_allclose(T_base_sonar, dataset.truth.T_base_sonar, atol=1e-9)
    # The driver frame is rolled by 180 deg: its z axis points down in base_link.
    assert T_base_sonar[2, 2] < -0.9 and T_base_sonar[1, 1] < -0.9
    T_base_optical = edges[(frames.base, "camera_link")] @ edges[("camera_link", frames.camera)]
    np.testing.assert_allclose(T_base_optical, dataset.truth.T_base_optical, atol=1e-9)
    assert T_base_optical[0, 2] > 0.9  # the optical z axis looks forward


def test_sonar_cloud_layout_and_point_count(dataset: Dataset) -> None:
    scans = of(dataset, TOPICS.sonar)
    counts = []
    for m in scans:
        cloud = m.msg
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
        assert cloud.point_step == 12 and cloud.height == 1 and cloud.is_dense
        assert cloud.row_step == 12 * cloud.width == len(cloud.data)
        points = cloud_points(cloud)
        assert np.isfinite(points).all()
        ranges = np.linalg.norm(points, axis=1)
        assert ranges.min() > 0.2 and ranges.max() <= SonarModel().range_max + 1e-3
        counts.append(cloud.width)
    assert max(counts) <= 16_384
    if dataset.manifest.scenes[0].trajectory_kind == "approach":
        assert np.mean(counts) >= 7_000  # in front of a wall nearly every beam returns
    else:  # the real 3D-15 reports 10,037-10,976 of 16,384 beams looking at a hull
        assert 7_000 <= np.mean(counts) <= 13_000


def test_rates(dataset: Dataset) -> None:
    camera = sorted({stamp(m.msg) for m in of(dataset, TOPICS.image)})
    sonar = sorted({stamp(m.msg) for m in of(dataset, TOPICS.sonar)})
    assert 1e9 / np.median(np.diff(camera)) >= 10.0
    assert 5.9 <= 1e9 / np.median(np.diff(sonar)) <= 6.1  # the 3D-15's 166.6 ms
    pose = sorted({stamp(m.msg) for m in of(dataset, TOPICS.pose)})
    assert 1e9 / np.median(np.diff(pose)) >= 15.0


def test_images_and_camera_info(dataset: Dataset) -> None:
    truth = dataset.truth
    for m in of(dataset, TOPICS.image)[:5]:
        assert m.msg.format == "jpeg"
        image = cv2.imdecode(np.frombuffer(bytes(m.msg.data), np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (dataset.params.height, dataset.params.width, 3)
        assert image.std() > 5  # not a blank frame
    for m in of(dataset, TOPICS.camera_info)[:5]:
        info = m.msg
        k, d = (info.k, info.d) if hasattr(info, "k") else (info.K, info.D)  # ROS 2 / ROS 1
        assert (info.width, info.height) == (dataset.params.width, dataset.params.height)
        assert info.distortion_model == "plumb_bob"
        np.testing.assert_allclose(np.asarray(k).reshape(3, 3), truth.arrays["camera/K"])
        np.testing.assert_allclose(np.asarray(d), truth.arrays["camera/D"])


def test_log_time_is_header_stamp_plus_latency(mcap_dataset: Dataset) -> None:
    truth = mcap_dataset.truth
    offset = truth.meta["faults"]["sonar_clock_offset_ns"]
    assert offset == 2_500_000_000
    latency = {}
    for topic in (TOPICS.image, TOPICS.sonar, TOPICS.pose):
        msgs = of(mcap_dataset, topic)
        shift = offset if topic == TOPICS.sonar else 0
        latency[topic] = np.array([m.log_time_ns - (stamp(m.msg) - shift) for m in msgs]) / 1e6
        assert (latency[topic] >= 3.0).all() and (latency[topic] <= 152.0).all()
    assert np.median(latency[TOPICS.image]) > np.median(latency[TOPICS.sonar])


def test_sonar_points_lie_on_the_true_geometry(dataset: Dataset) -> None:
    """First-return ranges agree with an independent open3d ray cast of the truth mesh."""
    truth = dataset.truth
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(truth.vertices),
                        o3d.core.Tensor(truth.triangles.astype(np.uint32)))
    sonar = truth.stream("sonar")
    true_of_header = dict(zip(sonar.header_ns.tolist(), sonar.true_ns.tolist(), strict=True))
    model = SonarModel()
    checked = 0
    for m in of(dataset, TOPICS.sonar)[::3]:
        points = cloud_points(m.msg).astype(np.float64)
        T = truth.T_world_sonar_at(np.array([true_of_header[stamp(m.msg)]]))[0]
        r = np.linalg.norm(points, axis=1)
        dirs = (points / r[:, None]) @ T[:3, :3].T
        rays = np.column_stack([np.broadcast_to(T[:3, 3], dirs.shape), dirs]).astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        sigma = model.range_noise * t_hit ** model.range_noise_exponent
        tolerance = 5 * sigma + PIXEL_SCALE + 1e-3
        on_surface = np.abs(r - t_hit) <= tolerance
        # The device reports the strongest echo: its own surface, or within the footprint a
        # neighbour's (a few cm off on a smooth surface, more at an edge), or a ghost 0.35-3 m
        # behind or in front (~6 % each on the real recording). Was: > 98 % on the surface,
        # the rest in front only (a first-return model).
        assert on_surface.mean() > 0.75
        assert ((r - t_hit) > tolerance).mean() < 0.15  # behind: ghosts and footprint edges
        assert ((t_hit - r) > tolerance).mean() < 0.15  # in front: ghosts and outliers
        checked += 1
    assert checked >= 2


def test_tf_chain_and_published_pose_give_the_sensor_pose(dataset: Dataset) -> None:
    truth = dataset.truth
    (static,) = of(dataset, TOPICS.tf_static)
    T_base_sonar = next(transform_matrix(t.transform) for t in static.msg.transforms
                        if t.child_frame_id == CFG.frames.sonar)
    odometry = sorted({stamp(m.msg): m.msg.pose.pose for m in of(dataset, TOPICS.pose)}.items())
    stamps = np.array([s for s, _ in odometry])
    position = np.array([[p.position.x, p.position.y, p.position.z] for _, p in odometry])
    rotation = Rotation.from_quat([[p.orientation.x, p.orientation.y, p.orientation.z,
                                    p.orientation.w] for _, p in odometry])
    sonar = truth.stream("sonar")
    inside = (sonar.true_ns > stamps[0]) & (sonar.true_ns < stamps[-1])
    for true_ns in sonar.true_ns[inside]:
        k = int(np.searchsorted(stamps, true_ns)) - 1  # pose just before, as a tf lookup would
        w = (true_ns - stamps[k]) / (stamps[k + 1] - stamps[k])
        T_odom_base = np.eye(4)
        T_odom_base[:3, 3] = (1 - w) * position[k] + w * position[k + 1]
        T_odom_base[:3, :3] = rotation[k].as_matrix()
        T_odom_sonar = T_odom_base @ T_base_sonar
        T_world_sonar = truth.T_world_sonar_at(np.array([true_ns]))[0]
        # DVL drift over a few seconds is centimetres; the attitude error is tiny.
        assert np.linalg.norm(T_odom_sonar[:3, 3] - T_world_sonar[:3, 3]) < 0.05
        angle = Rotation.from_matrix(T_odom_sonar[:3, :3].T @ T_world_sonar[:3, :3]).magnitude()
        assert np.degrees(angle) < 1.0


def test_published_pose_matches_truth_file(dataset: Dataset) -> None:
    truth = dataset.truth
    published = dict(zip(truth.arrays["published/stamps_ns"].tolist(),
                         truth.arrays["published/T_odom_base"], strict=True))
    for m in of(dataset, TOPICS.pose)[::7]:
        p = m.msg.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], published[stamp(m.msg)][:3, 3], atol=1e-9)


def test_ros1_bag_is_ros1(bag_dataset: Dataset) -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag_dataset.log]) as reader:
        assert not reader.is2
    seqs = [m.msg.header.seq for m in of(bag_dataset, TOPICS.sonar)]
    assert seqs == list(range(len(seqs)))  # ROS 1 publishers number their messages
    assert hasattr(of(bag_dataset, TOPICS.camera_info)[0].msg, "K")


def test_db3_is_a_rosbag2_directory(db3_dataset: Dataset) -> None:
    log = db3_dataset.log
    assert log.is_dir() and (log / "metadata.yaml").is_file()
    assert (log / f"{log.name}.db3").is_file()
