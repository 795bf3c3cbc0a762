"""Synthetic raw logs for the rosio tests, written by the project's own LogWriter."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from uscenes_tools.config import PipelineConfig
from uscenes_tools.records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform
from uscenes_tools.rosio import LogWriter

T0 = 1_716_815_835_840_639_990  # a real Sonar 3D-15 stamp (ship_short.sonar)
PERIOD = 100_000_000  # 10 Hz
REAL_DATA = Path(__file__).resolve().parents[1] / "data" / "real"  # the real recording, MIT
FORMATS = ("mcap", "db3", "bag")


@dataclass
class RigLog:
    """The records that went into a synthetic log, to compare with what comes back."""

    images: list[ImageFrame] = field(default_factory=list)
    camera_info: CameraInfo | None = None
    scans: list[SonarScan] = field(default_factory=list)
    poses: list[PoseSample] = field(default_factory=list)
    static: list[Transform] = field(default_factory=list)


def log_path(tmp_path: Path, fmt: str, name: str = "scene") -> Path:
    return tmp_path / {"mcap": f"{name}.mcap", "db3": name, "bag": f"{name}.bag"}[fmt]


def make_rig_log(n: int = 5, *, seed: int = 0, intensity: bool = True) -> RigLog:
    """n frames of the USCenes rig: jpeg image, cloud with intensity, odometry; one static TF."""
    rng = np.random.default_rng(seed)
    rig = RigLog()
    rig.camera_info = CameraInfo(
        stamp_ns=T0, frame_id="camera_optical_frame", width=640, height=480,
        K=np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]),
        D=np.array([0.1, -0.05, 0.001, 0.002, 0.01]),
        P=np.array([[500.0, 0, 320, 0], [0, 500.0, 240, 0], [0, 0, 1, 0]]))
    for i in range(n):
        stamp = T0 + i * PERIOD
        jpeg = b"\xff\xd8\xff\xe0" + rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        rig.images.append(ImageFrame(stamp, stamp + 20_000_000, "camera_optical_frame", "jpeg",
                                     jpeg, topic="/camera/image_raw/compressed"))
        points = rng.uniform(-5, 5, size=(50 + i, 3)).astype(np.float32)
        values = rng.uniform(0, 1, size=50 + i).astype(np.float32) if intensity else None
        rig.scans.append(SonarScan(stamp + 3_000_000, stamp + 33_000_000, "sonar_link", points,
                                   values, topic="/sonar_node/point_cloud"))
        rig.poses.append(PoseSample(stamp + 1_000_000, stamp + 6_000_000, "odom", "base_link",
                                    np.array([0.1 * i, 0.2, -1.0]),
                                    np.array([0.0, 0.0, np.sin(0.05 * i), np.cos(0.05 * i)])))
    rig.static.append(Transform(0, "base_link", "sonar_link", np.array([0.5, 0.0, -0.2]),
                                np.array([1.0, 0.0, 0.0, 0.0])))
    return rig


def write_rig_log(path: Path, fmt: str, rig: RigLog, cfg: PipelineConfig | None = None,
                  **writer_options: object) -> Path:
    """Write ``rig`` on the topics of ``cfg`` (USCenes defaults), in log-time order per topic."""
    topics = (cfg or PipelineConfig()).topics
    with LogWriter(path, fmt, **writer_options) as writer:  # type: ignore[arg-type]
        writer.write_tf(topics.tf_static, rig.static, T0)
        if rig.camera_info is not None:
            writer.write_camera_info(topics.camera_info, rig.camera_info, T0 + 1000)
        for image, scan, pose in zip(rig.images, rig.scans, rig.poses, strict=True):
            writer.write_image(topics.image, image, image.log_time_ns)
            writer.write_scan(topics.sonar, scan, scan.log_time_ns)
            writer.write_pose(topics.pose, pose, pose.log_time_ns)
    return path


@pytest.fixture
def rig() -> RigLog:
    return make_rig_log()
