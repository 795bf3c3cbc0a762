"""Decoded ROS messages (ROS 1 or ROS 2, rosbags objects) -> the project's records.

Each function takes the message and where it came from (topic, log time) and returns a
record. Frame ids are normalised here, once, as tf2 does (``tf2_frame_id``: leading ``/``
stripped), in headers and TF messages alike. Messages that cannot become a record raise ``MessageError`` (a ``LogReadError``) with
the topic and time; ``read_streams`` decides whether that costs the message or the log.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import LogReadError, format_stamp
from ..records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform, tf2_frame_id
from .pointcloud2 import decode_pointcloud2

_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


class MessageError(LogReadError):
    """One message that cannot become a record (names the topic and time)."""


def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (ROS 2 ``sec, nanosec``; rosbags uses the same for ROS 1)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header_stamp_ns(msg: Any) -> int:
    return stamp_ns(msg.header.stamp)


def image_frame(msg: Any, msgtype: str, topic: str, log_time_ns: int) -> ImageFrame:
    """CompressedImage (bytes as they came) or raw Image (row padding removed)."""
    stamp = header_stamp_ns(msg)
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return ImageFrame(stamp, log_time_ns, tf2_frame_id(msg.header.frame_id),
                          compressed_encoding(msg.format, topic, stamp), _bytes(msg.data),
                          topic=topic)
    encoding = str(msg.encoding)
    if encoding not in _RAW_CHANNELS:
        raise MessageError(f"{topic} at t={format_stamp(stamp)}: image encoding {encoding!r}; "
                           f"expected one of {', '.join(_RAW_CHANNELS)}")
    row = int(msg.width) * _RAW_CHANNELS[encoding]
    data = np.asarray(msg.data, dtype=np.uint8)
    if int(msg.step) < row or data.size != int(msg.step) * int(msg.height):
        raise MessageError(f"{topic} at t={format_stamp(stamp)}: {encoding} image has "
                           f"{data.size} bytes for step {msg.step} x height {msg.height}")
    if int(msg.step) != row:  # drop the row padding: ImageFrame holds (H, W, C) packed
        data = data.reshape(int(msg.height), int(msg.step))[:, :row]
    return ImageFrame(stamp, log_time_ns, tf2_frame_id(msg.header.frame_id), encoding,
                      np.ascontiguousarray(data).tobytes(), width=int(msg.width),
                      height=int(msg.height), topic=topic)


def compressed_encoding(fmt: str, topic: str, stamp: int) -> str:
    """``format`` of a CompressedImage -> "jpeg" / "png".

    image_transport writes e.g. "jpeg", "rgb8; jpeg compressed bgr8" or "png".
    """
    text = str(fmt).lower()
    if "jpeg" in text or "jpg" in text:
        return "jpeg"
    if "png" in text:
        return "png"
    raise MessageError(f"{topic} at t={format_stamp(stamp)}: CompressedImage format {fmt!r}; "
                       "expected jpeg or png")


def camera_info(msg: Any) -> CameraInfo:
    """ROS 2 ``d, k, r, p`` or ROS 1 ``D, K, R, P``."""

    def matrix(name: str, shape: tuple[int, ...]) -> np.ndarray:
        values = getattr(msg, name.lower(), None)
        if values is None:
            values = getattr(msg, name.upper())
        return np.asarray(values, dtype=np.float64).reshape(shape)

    return CameraInfo(stamp_ns=header_stamp_ns(msg), frame_id=tf2_frame_id(msg.header.frame_id),
                      width=int(msg.width), height=int(msg.height), K=matrix("K", (3, 3)),
                      D=matrix("D", (-1,)), distortion_model=str(msg.distortion_model),
                      R=matrix("R", (3, 3)), P=matrix("P", (3, 4)))


def sonar_scan(msg: Any, topic: str, log_time_ns: int) -> SonarScan:
    """PointCloud2 -> finite points; raises ``PointCloud2Error`` for an inconsistent buffer."""
    points, intensity = decode_pointcloud2(
        msg.fields, msg.data, height=int(msg.height), width=int(msg.width),
        point_step=int(msg.point_step), row_step=int(msg.row_step),
        is_bigendian=bool(msg.is_bigendian))
    organized = int(msg.height) > 1
    return SonarScan(header_stamp_ns(msg), log_time_ns, tf2_frame_id(msg.header.frame_id), points, intensity,
                     beams_total=int(msg.height) * int(msg.width) if organized else 0,
                     topic=topic)


def empty_scan(msg: Any, topic: str, log_time_ns: int) -> SonarScan:
    """The scan of a message whose cloud cannot be decoded: kept with 0 points."""
    return SonarScan(header_stamp_ns(msg), log_time_ns, tf2_frame_id(msg.header.frame_id),
                     np.empty((0, 3), dtype=np.float32), topic=topic)


def pose_sample(msg: Any, msgtype: str, log_time_ns: int, child_frame_id: str) -> PoseSample:
    """Odometry (child frame from the message) or PoseStamped (``child_frame_id`` given)."""
    pose = msg.pose.pose if msgtype == "nav_msgs/msg/Odometry" else msg.pose
    child = msg.child_frame_id if msgtype == "nav_msgs/msg/Odometry" else child_frame_id
    child = tf2_frame_id(child)
    p, q = pose.position, pose.orientation
    return PoseSample(header_stamp_ns(msg), log_time_ns, tf2_frame_id(msg.header.frame_id), child,
                      np.array([p.x, p.y, p.z], dtype=np.float64),
                      np.array([q.x, q.y, q.z, q.w], dtype=np.float64))


def transforms(msg: Any) -> list[Transform]:
    """``tf2_msgs/TFMessage`` -> one ``Transform`` per TransformStamped."""
    out = []
    for stamped in msg.transforms:
        t, q = stamped.transform.translation, stamped.transform.rotation
        out.append(Transform(header_stamp_ns(stamped), tf2_frame_id(stamped.header.frame_id),
                             tf2_frame_id(stamped.child_frame_id), np.array([t.x, t.y, t.z], dtype=np.float64),
                             np.array([q.x, q.y, q.z, q.w], dtype=np.float64)))
    return out


def _bytes(data: Any) -> bytes:
    return data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
