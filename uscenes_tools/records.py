"""Typed records passed between stages.

Conventions (see ARCHITECTURE.md): times are ``int`` nanoseconds; ``stamp_ns`` is the
message header stamp (sensor acquisition time as the driver reports it) and ``log_time_ns``
the time the recorder received it. Arrays carry their shape and dtype in the field comment.
Transforms are named ``T_parent_child`` (maps points in ``child`` to ``parent``);
quaternions are ``(x, y, z, w)`` as in ROS.

Records are frozen dataclasses: stages never mutate their inputs. Arrays inside them are
treated as read-only by convention (they are often numpy views into message buffers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Image encodings kept as they came from the log. Compressed formats hold encoded bytes;
# raw formats hold the pixel buffer of shape (height, width, channels).
COMPRESSED_ENCODINGS = ("jpeg", "png")
RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")


def tf2_frame_id(frame_id: str) -> str:
    """A frame id as tf2 reads it: one leading ``/`` stripped (``/base_link`` -> ``base_link``).

    ROS 1 drivers still publish ``/base_link``; tf2 (and so RViz, Foxglove and every ROS 2
    tool) treats it as ``base_link``. The readers, the pipeline definition and the writers all
    pass frame ids through this one function, so that a log and a definition that spell a
    frame differently only by that slash name the same frame.
    """
    return frame_id[1:] if frame_id.startswith("/") else frame_id


@dataclass(frozen=True, slots=True)
class ImageFrame:
    """One camera image, bytes as they came (no re-encode)."""

    stamp_ns: int
    log_time_ns: int
    frame_id: str
    encoding: str  # one of COMPRESSED_ENCODINGS or RAW_ENCODINGS
    data: bytes  # encoded bytes (jpeg/png) or the raw pixel buffer (rgb8/bgr8/mono8)
    width: int = 0  # 0 when unknown (compressed images do not carry it)
    height: int = 0
    topic: str = ""


@dataclass(frozen=True, slots=True)
class CameraInfo:
    """Pinhole intrinsics as in ``sensor_msgs/CameraInfo``."""

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: np.ndarray  # (3, 3) float64
    D: np.ndarray  # (n,) float64, plumb_bob: (k1, k2, t1, t2, k3)
    distortion_model: str = "plumb_bob"
    R: np.ndarray = field(default_factory=lambda: np.eye(3))  # (3, 3) float64
    P: np.ndarray = field(default_factory=lambda: np.zeros((3, 4)))  # (3, 4) float64

    @property
    def horizontal_fov_rad(self) -> float:
        """Full horizontal field of view of the undistorted pinhole, in radians, between the
        outer edges of the first and last columns (integer pixel centres: -0.5 and W - 0.5)."""
        fx, cx = float(self.K[0, 0]), float(self.K[0, 2])
        return float(np.arctan2(cx + 0.5, fx) + np.arctan2(self.width - 0.5 - cx, fx))


@dataclass(frozen=True, slots=True)
class SonarScan:
    """One sonar scan: valid returns in the sensor frame (driver axes)."""

    stamp_ns: int
    log_time_ns: int
    frame_id: str
    points: np.ndarray  # (N, 3) float32, finite only
    intensity: np.ndarray | None = None  # (N,) float32 or None
    beams_total: int = 0  # beams of the full scan (e.g. 16,384 = 256 x 64), 0 if unknown
    topic: str = ""

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True, slots=True)
class Transform:
    """A rigid transform ``T_parent_child`` valid at ``stamp_ns`` (0 for static)."""

    stamp_ns: int
    parent: str
    child: str
    translation: np.ndarray  # (3,) float64
    rotation: np.ndarray  # (4,) float64 quaternion (x, y, z, w)


@dataclass(frozen=True, slots=True)
class PoseSample:
    """Vehicle pose ``T_world_base`` at ``stamp_ns`` (from Odometry, PoseStamped or /tf)."""

    stamp_ns: int
    log_time_ns: int
    frame_id: str  # world frame, e.g. "odom"
    child_frame_id: str  # body frame, e.g. "base_link"
    translation: np.ndarray  # (3,) float64
    rotation: np.ndarray  # (4,) float64 quaternion (x, y, z, w)
