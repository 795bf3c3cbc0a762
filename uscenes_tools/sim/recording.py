"""A simulated scene's messages in memory, in recorder order, and their trip to a log file.

``SceneRecording.messages`` is sorted by log time (ties: stream order, then index), i.e. the
order a recorder would have written them. ``write_recording`` hands them to the project's
``LogWriter`` (MCAP, rosbag2 db3 or ROS 1 bag), which writes atomically.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform

if TYPE_CHECKING:
    from ..rosio.writer import LogWriter

# Order of ties at equal log time (the recorder's subscription order).
KIND_ORDER = {"tf_static": 0, "pose": 1, "tf": 2, "sonar": 3, "image": 4, "camera_info": 5}
Record = ImageFrame | CameraInfo | SonarScan | PoseSample | tuple[Transform, ...]


@dataclass(frozen=True)
class LogMessage:
    """One message as the recorder saw it. ``index`` counts generated messages per stream."""

    log_time_ns: int
    kind: str  # image, camera_info, sonar, pose, tf, tf_static
    topic: str
    index: int
    record: Record
    organized: np.ndarray | None = None  # (64, 256, 3) float32 with NaN, organized sonar only

    @property
    def sort_key(self) -> tuple[int, int, int]:
        return self.log_time_ns, KIND_ORDER[self.kind], self.index


@dataclass(frozen=True)
class SceneRecording:
    session: int
    scene: str
    messages: tuple[LogMessage, ...]
    pose_msgtype: str  # nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped

    def counts(self) -> dict[str, int]:
        """Messages per topic, sorted by topic name."""
        return dict(sorted(Counter(m.topic for m in self.messages).items()))

    @classmethod
    def from_messages(cls, session: int, scene: str, messages: list[LogMessage],
                      pose_msgtype: str) -> SceneRecording:
        return cls(session, scene, tuple(sorted(messages, key=lambda m: m.sort_key)), pose_msgtype)


def write_recording(recording: SceneRecording, path: Path, fmt: str) -> None:
    """Write all messages to ``path`` (``.mcap``, ``.bag`` or a db3 bag directory)."""
    from ..rosio.writer import LogWriter  # imported here: the simulator itself needs no ROS

    with LogWriter(Path(path), fmt, embed_definitions=True, overwrite=True) as writer:
        for m in recording.messages:
            _write_one(writer, m, recording.pose_msgtype)


def _write_one(writer: LogWriter, m: LogMessage, pose_msgtype: str) -> None:
    if m.kind == "image":
        writer.write_image(m.topic, m.record, m.log_time_ns)
    elif m.kind == "camera_info":
        writer.write_camera_info(m.topic, m.record, m.log_time_ns)
    elif m.kind == "sonar":
        writer.write_scan(m.topic, m.record, m.log_time_ns, organized_points=m.organized)
    elif m.kind == "pose":
        writer.write_pose(m.topic, m.record, m.log_time_ns, msgtype=pose_msgtype)
    else:  # tf, tf_static
        writer.write_tf(m.topic, list(m.record), m.log_time_ns)
