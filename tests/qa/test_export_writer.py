"""The MCAP export's messages, read back by independent readers (mcap + mcap_ros2)."""

from __future__ import annotations

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from uscenes_tools.config import GridConfig
from uscenes_tools.geometry import make_transform, rpy_to_quat
from uscenes_tools.qa.export import (
    TOPIC_GRID,
    TOPIC_IMAGE,
    TOPIC_POINTS,
    TOPIC_TF,
    TOPIC_VISIBLE,
    ExportFrame,
    SceneMcapWriter,
    grid_from_occupancy,
    occupancy_values,
)
from uscenes_tools.records import ImageFrame
from uscenes_tools.targets_format import FREE, OCCUPIED, UNKNOWN

T0 = 1_716_815_835_840_639_990


def _frame(k: int, grid: GridConfig) -> ExportFrame:
    rng = np.random.default_rng(k)
    target = rng.choice([UNKNOWN, FREE, OCCUPIED], size=grid.shape).astype(np.uint8)
    _ok, jpeg = cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    image = ImageFrame(T0 + k, T0 + k + 30_000_000, "camera_optical_frame", "jpeg", jpeg.tobytes())
    pose = make_transform(np.array([k, 2.0, -1.0]), rpy_to_quat(0.0, 0.0, 0.1 * k))
    return ExportFrame(T0 + k * 100_000_000, T0 + k * 100_000_000 + 30_000_000, image, target,
                       target != UNKNOWN, pose, rng.random((50, 3)).astype(np.float32))


def test_occupancy_layout_round_trip():
    grid = np.zeros((3, 4), dtype=np.uint8)
    grid[2, 0] = OCCUPIED  # x index 2, y index 0: column 2 of row 0
    grid[0, 3] = FREE  # row 3, column 0
    data = occupancy_values(grid)
    assert data.dtype == np.int8 and data.shape == (12,)
    assert data[0 * 3 + 2] == 100 and data[3 * 3 + 0] == 0 and data[1] == -1
    assert np.array_equal(grid_from_occupancy(data, width=3, height=4), grid)


def test_exported_mcap_reads_back_with_the_shard_values(tmp_path):
    grid = GridConfig()
    frames = [_frame(k, grid) for k in range(3)]
    path = tmp_path / "scene.mcap"
    with SceneMcapWriter(path, grid) as out:
        for frame in frames:
            out.write_frame(frame, "odom", "base_link")
    assert not (tmp_path / "scene.mcap.partial").exists()

    by_topic: dict[str, list] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary().statistics.message_count == 5 * len(frames)
        for _schema, channel, message, ros_msg in reader.iter_decoded_messages(log_time_order=True):
            by_topic.setdefault(channel.topic, []).append((message, ros_msg))
    grids = by_topic[TOPIC_GRID]
    for frame, (message, msg) in zip(frames, grids, strict=True):
        assert message.log_time == frame.log_time_ns
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == frame.stamp_ns
        assert (msg.info.width, msg.info.height) == grid.shape
        assert (msg.info.origin.position.x, msg.info.origin.position.y) == (grid.x_min, grid.y_min)
        values = np.asarray(msg.data, dtype=np.int8)
        assert np.array_equal(grid_from_occupancy(values, msg.info.width, msg.info.height), frame.grid)
    visible = np.asarray(by_topic[TOPIC_VISIBLE][1][1].data, dtype=np.int8)
    assert np.array_equal(grid_from_occupancy(visible, *grid.shape) == OCCUPIED, frames[1].visible)
    image = by_topic[TOPIC_IMAGE][2][1]
    assert bytes(image.data) == frames[2].image.data and image.format == "jpeg"
    tf = by_topic[TOPIC_TF][1][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "base_link")
    assert tf.transform.translation.x == 1.0
    cloud = by_topic[TOPIC_POINTS][0][1]
    xyz = np.frombuffer(bytes(cloud.data), dtype=np.float32).reshape(-1, 3)
    assert np.array_equal(xyz, frames[0].points_ref)
